"""`ctsdr import-odisi`: ODiSI export files (.tsv) -> a rosbag2 bag of strain messages.

Each file (full-fiber `_full.tsv` or gages/segments `_gages.tsv`) becomes
strain messages (PointCloud2, strain contract) stamped with the file's
timestamps, bag time = stamp, so recorded lab data replays through the same
pipeline as live data: `strain` for one file; `ch<N>/strain` when the files
cover several channels (the same names odisi_node uses).
"""
from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

from rosbags.rosbag2 import WriterError

from ctsdr_interrogator.errors import InterrogatorError
from ctsdr_interrogator.export_file import open_export
from ctsdr_interrogator.topics import channel_frame_id, channel_topic
from ctsdr_shape.errors import ShapeError
from ctsdr_tools.strain_bag import STORAGES, write_strain_bag


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('files', nargs='+', type=Path, metavar='FILE.tsv',
                        help='ODiSI export file(s); one per channel')
    parser.add_argument('-o', '--output', type=Path, required=True, metavar='BAG',
                        help='bag directory to create')
    parser.add_argument('--topic', default='strain', help='strain topic (default: strain)')
    parser.add_argument('--frame-id', default='ctsdr_fiber', help='header.frame_id')
    parser.add_argument('--storage', choices=sorted(STORAGES), default='sqlite3')
    parser.add_argument('--force', action='store_true', help='replace an existing BAG')


def run(args: argparse.Namespace) -> int:
    # Streamed row by row: a lab export can be larger than memory.
    try:
        exports = [open_export(path) for path in args.files]
    except InterrogatorError as exc:
        print(f'import-odisi: {exc}', file=sys.stderr)
        return 1
    channels = [e.info.channel for e in exports]
    if len(set(channels)) != len(channels):
        print(f'import-odisi: the files cover channels {channels}; expected one file per '
              'channel', file=sys.stderr)
        return 1
    for info in (e.info for e in exports):
        if info.units and info.units.strip().lower() != 'microstrain':
            print(f"import-odisi: {info.path.name}: units {info.units!r}, not "
                  'microstrain; values are written as they are', file=sys.stderr)
    if args.output.exists():
        if not args.force:
            print(f'import-odisi: {args.output} exists; pass --force to replace it',
                  file=sys.stderr)
            return 1
        shutil.rmtree(args.output)
    counts = {e.info.path: 0 for e in exports}

    def counted(export):
        channel = export.info.channel
        for frame in export.frames(channel_frame_id(args.frame_id, channel, channels)):
            counts[export.info.path] += 1
            yield frame

    streams = {channel_topic(args.topic, e.info.channel, channels): counted(e)
               for e in exports}
    try:
        count = write_strain_bag(args.output, streams, storage=args.storage)
    except (InterrogatorError, ShapeError, OSError, WriterError) as exc:
        # a bad row deep in a file (InterrogatorError), a row the strain message cannot
        # carry (ShapeError: a stamp past 2038), an unwritable output or a full disk:
        # one line, and no half bag left behind
        shutil.rmtree(args.output, ignore_errors=True)
        print(f'import-odisi: {exc}; no bag written', file=sys.stderr)
        return 1
    for topic, export in zip(streams, exports):
        for warning in export.warnings:
            print(f'import-odisi: {export.info.path.name}: {warning}', file=sys.stderr)
        print(f'{export.info.path.name}: {counts[export.info.path]} measurements x '
              f'{export.info.x_m.size} gauges -> {topic}')
    print(f'wrote {count} strain messages to {args.output} ({args.storage})')
    return 0
