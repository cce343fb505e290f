"""`ctsdr bag info BAG` and `ctsdr bag recover BAG`."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ctsdr_bag.verbs import guarded


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest='bag_verb', metavar='VERB', required=True)
    info = sub.add_parser('info', help='topics, counts, rates, duration, trial metadata, '
                          'gaps in the strain stream')
    info.add_argument('bag', type=Path, metavar='BAG', help='bag directory')
    recover = sub.add_parser('recover', help='make a bag whose recorder died readable again '
                             '(rebuilds MCAP summaries and metadata.yaml; says what it did)')
    recover.add_argument('bag', type=Path, metavar='BAG', help='bag directory')
    recover.add_argument('--dry-run', action='store_true', help='only say what is wrong')


def run(args: argparse.Namespace) -> int:
    if args.bag_verb == 'info':
        def body() -> int:
            from ctsdr_bag.info import bag_info, format_info
            print(format_info(bag_info(args.bag, show_progress=True)))
            return 0
        return guarded('ctsdr bag info', body)

    def recover() -> int:
        from ctsdr_bag.recover import recover_bag
        report = recover_bag(args.bag, dry_run=args.dry_run)
        for line in report.lines:
            print(line)
        print(f'{args.bag}: ' + ('rebuilt; readable by rosbags and ros2 bag' if report.rebuilt
                                 else 'nothing to rebuild' if not args.dry_run
                                 else 'dry run, nothing changed'))
        return 0
    return guarded('ctsdr bag recover', recover)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog='ctsdr bag')
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == '__main__':
    sys.exit(main())
