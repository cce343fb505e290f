"""`ctsdr evaluate BAG... [--truth plan|radius R|centerline CSV]`, and the options it shares
with `ctsdr plot` and `ctsdr export` (the core is `ctsdr_bag.evaluate`).

Without --truth each bag's truth is resolved on its own (`evaluate.resolve_truth`): a
drilling trial's recorded drilled radius, else the plan. Below the table: per trial where
its steps came from (trial runner snapshots or stage rests), how it ended, and its truth."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Sequence

from ctsdr_bag.errors import BagError
from ctsdr_bag.evaluate import (EvaluationOptions, TrialEvaluation, Truth, markdown_table,
                                parse_truth, radius_from_label, summarize, trials_report,
                                write_summary_csv, write_trials_csv)
from ctsdr_bag.shape_params import cli_values, params_file_values
from ctsdr_bag.trial_data import load_trial
from ctsdr_shape.calibration import load_calibration
from ctsdr_shape.errors import ShapeError


def parse_params(pairs: Sequence[str], params_file: Path | None) -> dict[str, object]:
    """--params-file (shape_node's ros__parameters YAML) then --param k=v, typed as
    shape_node declares them (the same parsing as `ctsdr reprocess`)."""
    values: dict[str, object] = {}
    if params_file is not None:
        values.update(params_file_values(params_file))
    values.update(cli_values(list(pairs)))
    return values


def add_common_arguments(parser: argparse.ArgumentParser) -> None:
    """Options every bag-evaluating verb shares (evaluate, plot, export)."""
    parser.add_argument('bags', nargs='+', type=Path, metavar='BAG', help='one bag per trial')
    parser.add_argument('--tube', default='',
                        help='tube of every bag (R39, R50, R117, R-inf or a radius in m); '
                        'default: custom_data ctsdr.tube')
    parser.add_argument('--straight-mm', type=float, default=15.0,
                        help="the plan's straight run (the guide, behind its exit), mm")
    parser.add_argument('--calibration', type=Path, default=None,
                        help="calibration YAML (default: the paper's, shipped)")
    parser.add_argument('--params-file', type=Path, default=None,
                        help="shape_node parameters YAML (config/shape_node.yaml layout)")
    parser.add_argument('--param', action='append', default=[], metavar='NAME=VALUE',
                        help='a shape_node parameter, e.g. tip_s_m=0.445 (repeatable)')
    parser.add_argument('--strain-topic', default=None, help='default: strain')
    parser.add_argument('--min-rest-s', type=float, default=0.3,
                        help='a step is a rest of the stage at least this long, s')
    parser.add_argument('--settle-s', type=float, default=0.1,
                        help="frames this soon after a step's start are skipped, s "
                        '(stage rests only)')
    parser.add_argument('--window-clock', choices=('stamp', 'log'), default='stamp',
                        help='trial runner snapshot windows select frames by header stamp '
                        "(default) or by the recorder's log time")
    parser.add_argument('--steps', choices=('auto', 'rests'), default='auto',
                        help="auto: the trial runner's snapshots when the bag has them, else "
                        'the stage rests; rests: always the stage rests')


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_common_arguments(parser)
    parser.add_argument('--truth', nargs='+', default=None, metavar='KIND',
                        help="'plan', 'radius R' (e.g. radius R121) or 'centerline CSV' "
                        "(insertion_mm,x_mm,y_mm); default: per bag, a drilling trial's "
                        "recorded drilled radius (trial_start), else 'plan'")
    parser.add_argument('--paper', action='store_true',
                        help="print the paper's Table I next to the last step")
    parser.add_argument('--csv', type=Path, default=None, help='write the summary table')
    parser.add_argument('--trials-csv', type=Path, default=None,
                        help='write one row per trial and step')
    parser.add_argument('--markdown', type=Path, default=None, help='write the Markdown table')


def options_from_args(args: argparse.Namespace, truth: Truth, *,
                      require_truth: bool = True) -> EvaluationOptions:
    calibration = None
    if args.calibration is not None:
        try:
            calibration = load_calibration(args.calibration)
        except ShapeError as exc:
            raise BagError(f'{args.calibration}: {exc}') from None
    if args.tube:
        radius_from_label(args.tube)
    return EvaluationOptions(truth=truth, tube=args.tube, straight_m=args.straight_mm * 1e-3,
                             calibration=calibration,
                             overrides=parse_params(args.param, args.params_file),
                             min_rest_s=args.min_rest_s, settle_s=args.settle_s,
                             strain_topic=args.strain_topic, require_truth=require_truth,
                             window_clock=getattr(args, 'window_clock', 'stamp'),
                             use_events=getattr(args, 'steps', 'auto') == 'auto')


def evaluate_bags(bags: Sequence[Path], options: EvaluationOptions, *,
                  progress: bool = True) -> list[TrialEvaluation]:
    """One evaluation per bag, a progress line per bag on stderr."""
    from ctsdr_bag.evaluate import evaluate_trial
    out = []
    for index, bag in enumerate(bags, start=1):
        trial = load_trial(bag, strain_topic=options.strain_topic)
        out.append(evaluate_trial(trial, options))
        if progress:
            print(f'[{index}/{len(bags)}] {bag}: {len(trial.frames)} frames, '
                  f'{len(out[-1].steps)} steps from {out[-1].step_source}',
                  file=sys.stderr, flush=True)
    return out


def split_truth(args: argparse.Namespace) -> list[str]:
    """`--truth radius R121 BAG2`: argparse gives --truth everything; the rest are bags.
    No --truth: [] (resolved per bag)."""
    if args.truth is None:
        return []
    values = list(args.truth)
    take = 1 if values[:1] == ['plan'] else 2
    args.bags = list(args.bags) + [Path(v) for v in values[take:]]
    return values[:take]


def run(args: argparse.Namespace) -> int:
    try:
        words = split_truth(args)
        truth = parse_truth(words) if words else Truth('auto')
        trials = evaluate_bags(args.bags, options_from_args(args, truth))
        rows = summarize(trials)
        if not rows:
            how = '; '.join(f'{t.trial_id}: {t.step_source}, {t.status}' for t in trials)
            raise BagError('no insertion step with a deployed shape in '
                           f'{", ".join(map(str, args.bags))} (no snapshot or stage rest of '
                           f'>= {args.min_rest_s} s past the exit with frames, or the insertion '
                           f'was unknown; {how})')
        table = markdown_table(rows, with_paper=args.paper) + '\n\n' + trials_report(trials)
        print(table)
        if args.markdown:
            args.markdown.write_text(table + '\n')
        if args.csv:
            write_summary_csv(rows, args.csv)
        if args.trials_csv:
            write_trials_csv(trials, args.trials_csv)
    except (BagError, OSError) as exc:
        print(f'ctsdr evaluate: {exc}', file=sys.stderr)
        return 1
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog='ctsdr evaluate',
                                     description='tip and shape error per insertion step')
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == '__main__':
    raise SystemExit(main())
