"""`ctsdr export BAG --csv DIR | --mat FILE` (the tables are `ctsdr_bag.export`)."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ctsdr_bag.errors import BagError
from ctsdr_bag.evaluate import Truth, evaluate_trial
from ctsdr_bag.export import ExportTables, write_csv, write_mat
from ctsdr_bag.trial_data import load_trial
from ctsdr_bag.verbs.evaluate import add_common_arguments, options_from_args


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_common_arguments(parser)
    target = parser.add_mutually_exclusive_group(required=True)
    target.add_argument('--csv', type=Path, metavar='DIR', help='write CSV files into DIR')
    target.add_argument('--mat', type=Path, metavar='FILE', help='write a MATLAB .mat file')


def run(args: argparse.Namespace) -> int:
    try:
        if len(args.bags) != 1:
            raise BagError(f'export takes one bag; got {len(args.bags)}')
        # the bag's own truth: a drilling trial's recorded drilled radius, else the plan
        options = options_from_args(args, Truth('auto'), require_truth=False)
        trial = load_trial(args.bags[0], strain_topic=options.strain_topic)
        tables = ExportTables(trial, evaluate_trial(trial, options))
        if args.csv is not None:
            files = write_csv(tables, args.csv)
            print(f'ctsdr export: {len(files)} CSV files in {args.csv}')
        else:
            write_mat(tables, args.mat)
            print(f'ctsdr export: {args.mat}')
        if tables.skipped_layout:
            print(f'ctsdr export: {tables.skipped_layout} strain frames with another gauge '
                  'layout were left out of the strain table', file=sys.stderr)
    except (BagError, OSError) as exc:
        print(f'ctsdr export: {exc}', file=sys.stderr)
        return 1
    return 0
