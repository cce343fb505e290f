"""bag_player: publish a bag's stored bytes with the original timing (like `ros2 bag play`).

Thin node around `ctsdr_bag.player.Playback` (docs/bags.md).
  out  every selected topic of the bag (remappable), with the QoS its publishers offered
       (from metadata.yaml, or an override file); the bytes as stored, never re-encoded
  out  /clock  rosgraph_msgs/Clock at `clock_hz` when > 0 (bag time; use_sim_time nodes)
Services (std_srvs/Trigger): ~/pause, ~/resume. The node exits when the bag is played
(unless `loop`). `ctsdr play BAG` runs this node with command-line options.
"""
from __future__ import annotations

import sys
import threading
import time
from dataclasses import replace

import rclpy
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.duration import Duration
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.publisher import Publisher
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from std_srvs.srv import Trigger

from ctsdr_bag.errors import BagError
from ctsdr_bag.player import (PlayOptions, Playback, bag_source, load_qos_overrides, lookup,
                              parse_remaps)
from ctsdr_bag.reading import open_bag
from ctsdr_bag.ros_types import message_class, playback_qos
from ctsdr_shape.strain_msg import set_stamp_ns


class BagPlayerNode(Node):
    def __init__(self, options: PlayOptions | None = None, **kwargs) -> None:
        super().__init__('bag_player', **kwargs)
        self.options = options or self._options_from_parameters()
        self._reader_cm = open_bag(self.options.bag)
        reader = self._reader_cm.__enter__()
        self._reader = reader
        self._publishers_by_topic: dict[str, Publisher] = {}
        skipped: list[str] = []
        try:
            for conn in reader.connections:
                if conn.topic in self._publishers_by_topic:
                    continue
                if self.options.topics and not lookup({t: True for t in self.options.topics},
                                                      conn.topic):
                    continue
                name = lookup(self.options.remaps, conn.topic) or conn.topic
                offered = list(getattr(conn.ext, 'offered_qos_profiles', []) or [])
                qos = playback_qos(offered, lookup(self.options.qos_overrides, conn.topic))
                try:
                    kind = message_class(conn.msgtype)
                except BagError as exc:
                    # As `ros2 bag play`: a topic of a type not installed here is skipped
                    # with a warning; the others still play.
                    skipped.append(conn.topic)
                    self.get_logger().warning(f'{conn.topic} not played: {exc}')
                    continue
                self._publishers_by_topic[conn.topic] = self.create_publisher(kind, name, qos)
        except BagError:
            self._reader_cm.__exit__(None, None, None)
            raise
        if not self._publishers_by_topic:
            in_bag = sorted({c.topic for c in reader.connections})   # before the reader closes
            self._reader_cm.__exit__(None, None, None)
            if skipped:
                raise BagError(f'{self.options.bag}: nothing to play: the message types of '
                               f'{skipped} are not installed here')
            raise BagError(f'{self.options.bag}: none of the topics {list(self.options.topics)}'
                           f' is in the bag ({in_bag})')
        if skipped:
            self.options = replace(self.options, topics=tuple(self._publishers_by_topic))
        self.playback = Playback(self.options, self._publish)
        self._clock_pub = None
        if self.options.clock_hz > 0:
            self._clock_pub = self.create_publisher(
                Clock, '/clock', QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE))
            self.create_timer(1.0 / self.options.clock_hz, self._publish_clock)
        self.create_service(Trigger, '~/pause', self._on_pause)
        self.create_service(Trigger, '~/resume', self._on_resume)
        self.done = threading.Event()
        self._thread = threading.Thread(target=self._play, name='bag-player', daemon=True)
        self._thread.start()

    def _options_from_parameters(self) -> PlayOptions:
        def p(name, default, text):
            return self.declare_parameter(
                name, default, ParameterDescriptor(description=text, read_only=True)).value
        bag = p('bag', '', 'bag directory to play')
        if not bag:
            raise BagError("parameter 'bag' is empty; give the bag directory to play")
        duration = p('duration_s', 0.0, 'play this much bag time [s] (0 = to the end)')
        overrides = p('qos_overrides_file', '', 'QoS override YAML (ros2 bag play format)')
        from pathlib import Path
        return PlayOptions(
            bag=Path(bag), rate=p('rate', 1.0, 'playback speed factor'),
            start_offset_s=p('start_offset_s', 0.0, 'skip this much bag time first [s]'),
            duration_s=duration or None, loop=p('loop', False, 'play again and again'),
            topics=tuple(t for t in p('topics', [''], 'topics to play (empty = all)') if t),
            remaps=parse_remaps([r for r in p('remaps', [''], "'old:=new' topic remaps")
                                 if r]),
            clock_hz=p('clock_hz', 0.0, 'publish /clock at this rate [Hz] (0 = off)'),
            qos_overrides=load_qos_overrides(overrides) if overrides else {},
            start_paused=p('start_paused', False, 'wait for ~/resume before playing'),
            wait_for_subscribers_s=p('wait_for_subscribers_s', 0.0,
                                     'wait up to this long for a subscriber on every topic '
                                     'before playing [s]'))

    def _publish(self, topic: str, data: bytes) -> None:
        self._publishers_by_topic[topic].publish(data)

    def _play(self) -> None:
        try:
            deadline = time.monotonic() + self.options.wait_for_subscribers_s
            while time.monotonic() < deadline and not all(
                    p.get_subscription_count() > 0 for p in self._publishers_by_topic.values()):
                time.sleep(0.05)
            start_ns = self._reader.start_time
            self.playback.run(bag_source(self.options, self._reader), start_ns)
            # Reliable readers still receiving the last messages would lose them if the
            # process ended now. Not after a stop (Ctrl-C): the context is gone then.
            if not self.playback.stopped:
                for publisher in self._publishers_by_topic.values():
                    publisher.wait_for_all_acked(Duration(seconds=5.0))
        except BagError as exc:
            self.playback.error = str(exc)
            self.get_logger().error(str(exc))
        except Exception:  # rclpy's RCLError and InvalidHandle share no base
            # Ctrl-C / SIGTERM shut the context down before destroy_node() stops this
            # thread: a publish or ack wait in between fails, and that is the shutdown.
            if self.context.ok():
                raise
        finally:
            self.done.set()

    def _publish_clock(self) -> None:
        now_ns = self.playback.current_bag_time_ns()
        if now_ns is not None and self._clock_pub is not None:
            msg = Clock()
            set_stamp_ns(msg.clock, now_ns)
            self._clock_pub.publish(msg)

    def _on_pause(self, request, response):
        response.success = self.playback.pause()
        response.message = 'paused' if response.success else 'already paused'
        return response

    def _on_resume(self, request, response):
        response.success = self.playback.resume()
        response.message = 'playing' if response.success else 'not paused'
        return response

    def destroy_node(self) -> None:
        self.playback.stop()
        self._thread.join(timeout=5.0)
        self._reader_cm.__exit__(None, None, None)
        super().destroy_node()


def play(options: PlayOptions | None, args: list[str] | None = None) -> int:
    """Spin a player until its bag is played (or Ctrl-C); the exit code for main()."""
    rclpy.init(args=args)
    node = None
    code = 0
    try:
        node = BagPlayerNode(options)
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        while rclpy.ok() and not node.done.is_set():
            executor.spin_once(timeout_sec=0.05)
        if node.playback.error:
            print(f'bag_player: {node.playback.error}', file=sys.stderr)
            code = 1
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except BagError as exc:
        print(f'bag_player: {exc}', file=sys.stderr)
        code = 1
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return code


def main(args: list[str] | None = None) -> int:
    return play(None, args)


if __name__ == '__main__':
    raise SystemExit(main())
