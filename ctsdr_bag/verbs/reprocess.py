"""`ctsdr reprocess BAG --calibration FILE [--param k=v] -o OUT`."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ctsdr_bag.verbs import guarded


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('bag', type=Path, metavar='BAG', help='bag with recorded strain')
    parser.add_argument('--calibration', default=None, metavar='FILE',
                        help="calibration YAML (default: the calibration_file of the recorded "
                        "shape_node parameters, else the paper's shipped with ctsdr; '' = "
                        'the shipped one)')
    parser.add_argument('--param', action='append', default=[], metavar='NAME=VALUE',
                        help='a shape_node parameter (repeatable); wins over --params-file')
    parser.add_argument('--params-file', default=None, metavar='YAML',
                        help='shape_node parameter file (config/shape_node.yaml format)')
    parser.add_argument('--ignore-recorded-params', action='store_true',
                        help="do not start from the shape_node parameters stored in the bag")
    parser.add_argument('-o', '--output', type=Path, required=True, metavar='OUT',
                        help='bag directory to create')
    parser.add_argument('--namespace', default='reprocessed',
                        help="namespace of the new topics (default 'reprocessed' -> "
                        "/reprocessed/shape ...; '/' with --only-new -> /shape ...)")
    parser.add_argument('--only-new', action='store_true',
                        help='write only the new shape topics (shape_fiber, shape, tip, '
                        'tip_error, shape_error), not the original ones')
    parser.add_argument('--strain-topic', default=None, help='strain topic (default: the '
                        "bag's only PointCloud2 topic named strain)")


def run(args: argparse.Namespace) -> int:
    def body() -> int:
        from ctsdr_bag.reprocess import reprocess
        from ctsdr_bag.shape_params import cli_values
        report = reprocess(args.bag, args.output, calibration_file=args.calibration,
                           params=cli_values(args.param), params_file=args.params_file,
                           use_recorded_params=not args.ignore_recorded_params,
                           namespace=args.namespace, only_new=args.only_new,
                           strain_topic=args.strain_topic, show_progress=True)
        refused = ', '.join(f'{k} {v}' for k, v in sorted(report.refused.items())) or 'none'
        print(f'parameters from: {"; ".join(report.parameter_sources)}')
        print(f'calibration: {report.calibration_file or "paper (shipped)"}')
        print(f'{report.strain_topic}: {report.frames} frames, {report.joint_states} joint '
              f'states -> {report.shapes} deployed shapes, {report.fiber_shapes} fiber views '
              f'(frames refused: {refused}) in {report.seconds:.2f} s '
              f'({report.frames_per_s:.0f} frames/s)')
        print(f'wrote {args.output}' + ('' if args.only_new else
                                        f' ({report.copied} original messages copied)'))
        return 0
    return guarded('ctsdr reprocess', body)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog='ctsdr reprocess')
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == '__main__':
    sys.exit(main())
