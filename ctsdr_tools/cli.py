"""The `ctsdr` command: one entry point, one subcommand per tool.

Where a subcommand module lives (one rule, checked by test/test_tools_cli.py): with the
code it serves. A tool that uses one wing only sits in that wing (`ctsdr calibrate` is
`ctsdr_shape/calibration_cli.py`); a tool that spans wings, or writes bags, sits in a
package above them (`ctsdr demo` and `ctsdr import-odisi` in `ctsdr_tools`; bag tools in
`ctsdr_bag/verbs/`, one module per verb, whose cores stay free of argparse and rclpy).
This module only registers them: name, module, one-line summary. `ctsdr calibrate
--in-situ` fits from trial bags, which the shape wing may not read: it is routed to
`IN_SITU_MODULE` (the jig fit stays `ctsdr_shape.calibration_cli`).

Each subcommand module exposes `add_arguments(parser)` and `run(args) -> int` (as
ros2bag's verbs do), and is imported only when used, so `ctsdr --help` stays fast and a
tool's heavy imports never slow another.
"""
from __future__ import annotations

import argparse
import importlib
import sys
from typing import NamedTuple, Sequence


class Subcommand(NamedTuple):
    name: str
    module: str
    summary: str


SUBCOMMANDS: tuple[Subcommand, ...] = (
    Subcommand('demo', 'ctsdr_tools.demo',
               'run the simulated rig end to end and print Table-I style errors'),
    Subcommand('bringup', 'ctsdr_tools.bringup',
               'start the sim or lab profile (nodes from config/*.yaml), restart by policy, '
               'Ctrl-C: drill and stage stopped first'),
    Subcommand('trial', 'ctsdr_tools.trial_ros',
               "run a protocol's trials (config/protocols/*.yaml) on the sim or lab rig, one "
               'bag per trial, then the evaluation table'),
    Subcommand('calibrate', 'ctsdr_shape.calibration_cli',
               'fit strain-to-curvature calibration from jig data (CSV) to YAML + PNG; '
               '--in-situ BAG...: correct it from free-bending trial bags'),
    Subcommand('import-odisi', 'ctsdr_tools.import_odisi',
               'convert an ODiSI export (.tsv) into a rosbag2 bag of strain messages'),
    Subcommand('bench', 'ctsdr_tools.bench',
               'measure per-stage, end-to-end (against the chain floor), rate, CPU and serial '
               'figures; Markdown table, --json FILE'),
    # ctsdr_bag verbs (docs/bags.md)
    Subcommand('bag', 'ctsdr_bag.verbs.bag', 'bag info (topics, rates, gaps, trial data) and '
               'bag recover (after a killed recorder)'),
    Subcommand('play', 'ctsdr_bag.verbs.play', 'publish a bag with its original timing and QoS'),
    Subcommand('reprocess', 'ctsdr_bag.verbs.reprocess',
               'rerun shape reconstruction on recorded strain into a new bag'),
    Subcommand('evaluate', 'ctsdr_bag.verbs.evaluate',
               "tip and shape error per insertion step and trial (the paper's Table I)"),
    Subcommand('plot', 'ctsdr_bag.verbs.plot',
               'strain per step, reconstructed vs true shapes, error per step (PNG + SVG)'),
    Subcommand('export', 'ctsdr_bag.verbs.export',
               'strain, shapes, errors and stage state of a bag as CSV or MATLAB .mat'),
)

IN_SITU_MODULE = 'ctsdr_bag.verbs.insitu'


def _build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog='ctsdr', description='CT-SDR tools (shape sensing, interrogator, drive).')
    sub = parser.add_subparsers(dest='command', metavar='COMMAND')
    for cmd in SUBCOMMANDS:
        sub.add_parser(cmd.name, help=cmd.summary, add_help=False)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = _build_parser()
    if not argv or argv[0] in ('-h', '--help'):
        parser.print_help()
        return 0 if argv else 2
    by_name = {cmd.name: cmd for cmd in SUBCOMMANDS}
    cmd = by_name.get(argv[0])
    if cmd is None:
        parser.error(f"unknown command '{argv[0]}'; expected one of: {', '.join(by_name)}")
    if cmd.name == 'calibrate' and '--in-situ' in argv:
        cmd = cmd._replace(module=IN_SITU_MODULE)   # in-situ: from trial bags, not a jig
    module = importlib.import_module(cmd.module)
    sub = argparse.ArgumentParser(prog=f'ctsdr {cmd.name}', description=cmd.summary)
    module.add_arguments(sub)
    args = sub.parse_args(argv[1:])
    try:
        return int(module.run(args) or 0)
    except KeyboardInterrupt:
        return 130


if __name__ == '__main__':
    sys.exit(main())
