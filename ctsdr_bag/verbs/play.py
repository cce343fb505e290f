"""`ctsdr play BAG`: the bag_player node with `ros2 bag play`-like options."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ctsdr_bag.verbs import guarded


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('bag', type=Path, metavar='BAG', help='bag directory')
    parser.add_argument('-r', '--rate', type=float, default=1.0, help='speed factor (1 = as '
                        'recorded)')
    parser.add_argument('--start-offset', type=float, default=0.0, metavar='S',
                        help='skip the first S seconds of bag time')
    parser.add_argument('--duration', type=float, default=None, metavar='S',
                        help='play S seconds of bag time')
    parser.add_argument('-l', '--loop', action='store_true', help='play again and again')
    parser.add_argument('--topics', nargs='+', default=[], metavar='TOPIC',
                        help='play only these topics')
    parser.add_argument('--remap', nargs='+', default=[], metavar='OLD:=NEW',
                        help='publish topic OLD as NEW')
    parser.add_argument('--clock', type=float, nargs='?', const=40.0, default=0.0, metavar='HZ',
                        help='publish /clock with bag time (default 40 Hz) for use_sim_time')
    parser.add_argument('--qos-profile-overrides-path', type=Path, default=None, metavar='YAML',
                        help='per-topic QoS overrides (ros2 bag play format)')
    parser.add_argument('--start-paused', action='store_true',
                        help='wait for the ~/resume service before playing')
    parser.add_argument('--wait-for-subscribers', type=float, default=0.0, metavar='S',
                        help='wait up to S seconds until every topic has a subscriber')


def options_from_args(args: argparse.Namespace):
    from ctsdr_bag.player import PlayOptions, load_qos_overrides, parse_remaps
    return PlayOptions(
        bag=args.bag, rate=args.rate, start_offset_s=args.start_offset,
        duration_s=args.duration, loop=args.loop, topics=tuple(args.topics),
        remaps=parse_remaps(args.remap), clock_hz=args.clock,
        qos_overrides=(load_qos_overrides(args.qos_profile_overrides_path)
                       if args.qos_profile_overrides_path else {}),
        start_paused=args.start_paused, wait_for_subscribers_s=args.wait_for_subscribers)


def run(args: argparse.Namespace) -> int:
    def body() -> int:
        options = options_from_args(args)
        from ctsdr_bag.reading import open_bag
        with open_bag(options.bag):   # a bad bag fails here, before DDS starts
            pass
        from ctsdr_bag.player_node import play
        return play(options, [])
    return guarded('ctsdr play', body)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog='ctsdr play')
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == '__main__':
    sys.exit(main())
