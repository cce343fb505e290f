"""`ctsdr calibrate --in-situ BAG... --tube R39 -o OUT.yaml` (the fit is `ctsdr_bag.insitu`).

`ctsdr calibrate` without `--in-situ` is the jig fit of `ctsdr_shape.calibration_cli`; a
wing cannot import the bag tools, so `ctsdr_tools.cli` routes `calibrate --in-situ` here.
"""
from __future__ import annotations

import argparse
import datetime as dt
import math
import sys
from pathlib import Path
from typing import Sequence

from ctsdr_bag.errors import BagError
from ctsdr_bag.evaluate import EvaluationOptions, Truth, radius_from_label, shape_values
from ctsdr_bag.insitu import Trial, bags_digest, corrected, report, run_in_situ
from ctsdr_bag.trial_data import TrialData, load_trial
from ctsdr_bag.verbs.evaluate import parse_params
from ctsdr_shape.calibration import (Provenance, load_calibration, paper_calibration,
                                     save_calibration)
from ctsdr_shape.errors import ShapeError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('--in-situ', action='store_true', required=True,
                        help='fit from trial bags (this mode); without it, ctsdr calibrate '
                        'fits jig data')
    parser.add_argument('bags', nargs='+', type=Path, metavar='BAG',
                        help='free-bending trials with known tubes, one bag per trial')
    parser.add_argument('--tube', action='append', default=[],
                        help='tube of the bags: once for all, or once per bag in order '
                        '(default: custom_data ctsdr.tube)')
    parser.add_argument('--calibration', type=Path, default=None,
                        help="the jig calibration to correct (default: the paper's)")
    parser.add_argument('-o', '--output', type=Path, required=True,
                        help='where to write the corrected calibration YAML')
    parser.add_argument('--margin-mm', type=float, default=6.0,
                        help='gauges this close to the exit or the tip are left out, mm')
    parser.add_argument('--straight-mm', type=float, default=15.0)
    parser.add_argument('--params-file', type=Path, default=None)
    parser.add_argument('--param', action='append', default=[], metavar='NAME=VALUE')
    parser.add_argument('--report', type=Path, default=None, help='also write the report here')


def _tubes(args: argparse.Namespace, datas: Sequence[TrialData]) -> list[str]:
    if len(args.tube) not in (0, 1, len(datas)):
        raise BagError(f'--tube given {len(args.tube)} times for {len(datas)} bags; give it '
                       'once (all bags) or once per bag')
    tubes = []
    for index, data in enumerate(datas):
        tube = (args.tube[index] if len(args.tube) == len(datas) and len(datas) > 1
                else args.tube[0] if args.tube else data.tube)
        if not tube:
            raise BagError(f'{data.path}: which tube? no custom_data ctsdr.tube; pass --tube')
        radius_from_label(tube)
        tubes.append(tube)
    return tubes


def run(args: argparse.Namespace) -> int:
    try:
        base = load_calibration(args.calibration) if args.calibration else paper_calibration()
        datas = [load_trial(bag) for bag in args.bags]
        trials = [Trial(d, t) for d, t in zip(datas, _tubes(args, datas))]
        overrides = parse_params(args.param, args.params_file)
        shape_values(overrides)
        # the fit takes the tube's nominal radius as the truth; errors against the same
        options = EvaluationOptions(truth=Truth('plan'), straight_m=args.straight_mm * 1e-3,
                                    overrides=overrides)
        overall, per_tube, rows = run_in_situ(trials, base, options,
                                              margin_m=args.margin_mm * 1e-3)
        if not any(math.isfinite(f.gain) for f in overall):
            raise BagError('no curved tube at rest past the margin in these bags: nothing to '
                           'fit (straight tubes carry no sensitivity information)')
        source = str(args.calibration) if args.calibration else 'paper (shipped)'
        provenance = Provenance(
            date=dt.date.today().isoformat(),
            source='in-situ: ' + ', '.join(f'{t.data.path.name} ({t.tube})' for t in trials),
            source_sha256=bags_digest(trials),
            notes=(f'ctsdr calibrate --in-situ: jig calibration {source} scaled per direction '
                   f'by kappa_true/kappa_jig = {overall.positive.gain:.5f} (positive, '
                   f'{overall.positive.n_gauges} samples), {overall.negative.gain:.5f} '
                   f'(negative, {overall.negative.n_gauges} samples; nan = unchanged); '
                   f'gauges > {args.margin_mm:g} mm inside the deployed arc; jig provenance: '
                   f'{base.provenance.source} {base.provenance.date}'))
        save_calibration(corrected(base, overall, provenance), args.output)
        text = report(overall, per_tube, rows)
        print(text)
        print(f'\nwrote {args.output}')
        if args.report:
            args.report.write_text(text + '\n')
    except (BagError, ShapeError, OSError) as exc:
        print(f'ctsdr calibrate --in-situ: {exc}', file=sys.stderr)
        return 1
    return 0
