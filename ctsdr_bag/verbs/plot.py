"""`ctsdr plot BAG... [--truth ...] [--out DIR]` (the figures are `ctsdr_bag.plot`)."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ctsdr_bag.errors import BagError
from ctsdr_bag.evaluate import Truth, parse_truth
from ctsdr_bag.plot import make_figures
from ctsdr_bag.verbs.evaluate import (add_common_arguments, evaluate_bags, options_from_args,
                                      split_truth)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_common_arguments(parser)
    parser.add_argument('--truth', nargs='+', default=None, metavar='KIND',
                        help="'plan', 'radius R' or 'centerline CSV'; default: per bag, a "
                        "drilling trial's recorded drilled radius, else 'plan'")
    parser.add_argument('--out', type=Path, default=Path('out/plot'),
                        help='folder for the PNG and SVG files')


def run(args: argparse.Namespace) -> int:
    try:
        words = split_truth(args)
        truth = parse_truth(words) if words else Truth('auto')
        options = options_from_args(args, truth)
        trials = evaluate_bags(args.bags, options)
        paths = make_figures(trials, args.out, truth, options.straight_m)
    except (BagError, OSError) as exc:
        print(f'ctsdr plot: {exc}', file=sys.stderr)
        return 1
    for path in paths:
        print(path)
    return 0
