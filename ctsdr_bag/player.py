"""The player's core without ROS: options, remaps, QoS overrides and the timing loop.

`Playback` walks a bag in bag-time order and calls `publish(topic, bytes)` when each
message is due: wall time since start = (bag time - first bag time) / rate, with time
spent paused left out, as `ros2 bag play` does. It runs on its own thread so the node's
executor keeps serving pause/resume and /clock. No ROS imports.

A stored message of 0 bytes is never published (counted in `skipped_empty`): with
rmw_fastrtps_cpp 8.4 / Fast DDS 2.14 an empty sample on a reliable topic stalls that
writer's stream for good in every other process, so nothing after it arrives (measured:
5 of 16 messages, the rest lost). A sample of 2 or 4 bytes does not.
"""
from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping

from ruamel.yaml import YAML

from ctsdr_bag.errors import BagError
from ctsdr_bag.reading import BagMessage, iter_messages, open_bag

QOS_KEYS = {'history': ('keep_last', 'keep_all'), 'depth': None,
            'reliability': ('reliable', 'best_effort'),
            'durability': ('volatile', 'transient_local')}


@dataclass(frozen=True)
class QosOverride:
    """One topic's entry of a QoS override file (any field may be left out)."""

    history: str | None = None
    depth: int | None = None
    reliability: str | None = None
    durability: str | None = None


@dataclass(frozen=True)
class PlayOptions:
    bag: Path
    rate: float = 1.0
    start_offset_s: float = 0.0
    duration_s: float | None = None
    loop: bool = False
    topics: tuple[str, ...] = ()
    remaps: Mapping[str, str] = field(default_factory=dict)
    clock_hz: float = 0.0
    qos_overrides: Mapping[str, QosOverride] = field(default_factory=dict)
    start_paused: bool = False
    wait_for_subscribers_s: float = 0.0

    def __post_init__(self) -> None:
        for name, value in (('start offset', self.start_offset_s),
                            ('duration', self.duration_s)):
            if value is not None and not math.isfinite(value):
                raise BagError(f'{name} {value} s: expected a finite number')
        if not 0.0 < self.rate <= 1000.0:
            raise BagError(f'rate {self.rate}: expected 0 < rate <= 1000')
        if self.start_offset_s < 0.0:
            raise BagError(f'start offset {self.start_offset_s} s: expected >= 0')
        if self.duration_s is not None and self.duration_s <= 0.0:
            raise BagError(f'duration {self.duration_s} s: expected > 0')
        if not (math.isfinite(self.clock_hz) and self.clock_hz >= 0.0):
            raise BagError(f'clock rate {self.clock_hz} Hz: expected >= 0 (0 = no /clock)')


def parse_remaps(items: list[str] | tuple[str, ...]) -> dict[str, str]:
    """['old:=new', ...] -> {old: new}; BagError for anything else."""
    remaps: dict[str, str] = {}
    for item in items:
        old, sep, new = item.partition(':=')
        if not sep or not old or not new:
            raise BagError(f'remap {item!r}: expected OLD:=NEW')
        remaps[old] = new
    return remaps


def load_qos_overrides(path: str | Path) -> dict[str, QosOverride]:
    """The `ros2 bag play --qos-profile-overrides-path` format: {topic: {policy: value}}."""
    try:
        data = YAML(typ='safe').load(Path(path).read_text(encoding='utf-8'))
    except OSError as exc:
        raise BagError(f'{path}: cannot read the QoS override file: {exc.strerror}') from None
    except Exception as exc:  # noqa: BLE001 - ruamel raises several types
        raise BagError(f'{path}: not YAML: {str(exc).splitlines()[0]}') from None
    if not isinstance(data, dict):
        raise BagError(f'{path}: expected a mapping of topic -> QoS policies')
    out: dict[str, QosOverride] = {}
    for topic, entry in data.items():
        if not isinstance(entry, dict):
            raise BagError(f'{path}: {topic}: expected a mapping of QoS policies')
        values: dict[str, Any] = {}
        for key, value in entry.items():
            if key not in QOS_KEYS:
                raise BagError(f'{path}: {topic}: unknown QoS policy {key!r}; expected one of '
                               f'{sorted(QOS_KEYS)}')
            allowed = QOS_KEYS[key]
            if allowed is None:
                if not isinstance(value, int) or value < 0:
                    raise BagError(f'{path}: {topic}: depth {value!r}: expected an integer >= 0')
            elif str(value).lower() not in allowed:
                raise BagError(f'{path}: {topic}: {key} {value!r}: expected one of {allowed}')
            values[key] = value if allowed is None else str(value).lower()
        out[str(topic)] = QosOverride(**values)
    return out


def normalized(topic: str) -> str:
    return topic if topic.startswith('/') else '/' + topic


def lookup(mapping: Mapping[str, object], topic: str):
    """A per-topic setting given as 'strain' or '/strain' matches either spelling."""
    if topic in mapping:
        return mapping[topic]
    for key, value in mapping.items():
        if normalized(key) == normalized(topic):
            return value
    return None


class Playback:
    """Timing and control of one playback; thread-safe pause/resume/stop."""

    def __init__(self, options: PlayOptions, publish: Callable[[str, bytes], None], *,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.options = options
        self._publish = publish
        self._clock = clock
        self._cond = threading.Condition()
        self._paused = options.start_paused
        self._stopped = False
        self._paused_at: float | None = clock() if self._paused else None
        self._paused_total = 0.0
        self.published = 0
        self.skipped_empty = 0      # 0-byte messages left out (they stall Fast DDS)
        self.loops_done = 0
        self.bag_time_ns = 0
        self.error = ''
        self._timebase: tuple[int, float] | None = None   # (window start ns, wall zero)
        self._final_ns: int | None = None    # where the clock stopped after the last message

    # -- control ----------------------------------------------------------------------------
    def pause(self) -> bool:
        with self._cond:
            if self._paused:
                return False
            self._paused, self._paused_at = True, self._clock()
            return True

    def resume(self) -> bool:
        with self._cond:
            if not self._paused:
                return False
            self._paused_total += self._clock() - (self._paused_at or self._clock())
            self._paused, self._paused_at = False, None
            self._cond.notify_all()
            return True

    @property
    def paused(self) -> bool:
        return self._paused

    def current_bag_time_ns(self) -> int | None:
        """Bag time the playback stands at now (for /clock), None before it started.

        Advances with wall time times the rate between messages and stands still while
        paused, as `ros2 bag play`'s clock does.
        """
        with self._cond:
            if self._timebase is None:
                return None
            if self._final_ns is not None:
                return self._final_ns
            return self._interpolated_ns()

    def _interpolated_ns(self) -> int:
        """Caller holds the lock and has a timebase."""
        assert self._timebase is not None
        first, wall_zero = self._timebase
        now = self._paused_at if self._paused and self._paused_at is not None else self._clock()
        elapsed = max(0.0, now - wall_zero - self._paused_total)
        return first + int(elapsed * self.options.rate * 1e9)

    @property
    def stopped(self) -> bool:
        """True once stop() was called (shutdown), not when the window was simply played."""
        return self._stopped

    def stop(self) -> None:
        with self._cond:
            self._stopped = True
            self._cond.notify_all()

    # -- playing ----------------------------------------------------------------------------
    def window(self, start_ns: int) -> tuple[int, int | None]:
        return play_window(self.options, start_ns)

    def _wait_until(self, bag_ns: int, bag_zero_ns: int, wall_zero: float) -> bool:
        """Sleep until `bag_ns` is due; False when stopped."""
        with self._cond:
            while True:
                if self._stopped:
                    return False
                if self._paused:
                    self._cond.wait(0.1)
                    continue
                due = wall_zero + self._paused_total + (bag_ns - bag_zero_ns) / 1e9 / \
                    self.options.rate
                delay = due - self._clock()
                if delay <= 0:
                    return True
                self._cond.wait(min(delay, 0.1))

    def run(self, messages: Callable[[int, int | None], Iterator[BagMessage]],
            start_ns: int) -> None:
        """Play the window once (or until stopped; again and again with loop)."""
        first, last = self.window(start_ns)
        while True:
            wall_zero = self._clock()
            with self._cond:
                self._paused_total = 0.0
                if self._paused:
                    self._paused_at = wall_zero
                self._timebase = (first, wall_zero)
            for msg in messages(first, last):
                if not self._wait_until(msg.log_time_ns, first, wall_zero):
                    return
                self.bag_time_ns = msg.log_time_ns
                if not len(msg.data):
                    self.skipped_empty += 1
                    continue
                self._publish(msg.topic, msg.data)
                self.published += 1
            self.loops_done += 1
            if not self.options.loop or self._stopped:
                with self._cond:          # the clock stops here, never going back
                    self._final_ns = max(self.bag_time_ns, self._interpolated_ns())
                return


def play_window(options: PlayOptions, start_ns: int) -> tuple[int, int | None]:
    """(first, last) bag time played, last inclusive (None = to the end)."""
    first = start_ns + int(round(options.start_offset_s * 1e9))
    last = (None if options.duration_s is None
            else first + int(round(options.duration_s * 1e9)))
    return first, last


def check_window(options: PlayOptions, reader, topics: list[str]) -> None:
    """BagError when the window to play holds no message of `topics`.

    A start offset past the end (or a window between two messages) would otherwise play
    nothing and exit 0 without a word, and with --loop spin on an empty window for ever.
    Reads at most one message.
    """
    first, last = play_window(options, reader.start_time)
    found = next(iter(iter_messages(reader, topics=topics, start_ns=first,
                                    stop_ns=None if last is None else last + 1,
                                    where=str(options.bag))), None)
    if found is not None:
        return
    last_ns = reader.end_time - 1          # rosbags: end_time is one past the last message
    length_s = max(0, last_ns - reader.start_time) / 1e9
    if first > last_ns:
        raise BagError(f'{options.bag}: start offset {options.start_offset_s:g} s is past the '
                       f'end of the bag ({length_s:.3f} s of bag time): nothing would play')
    until = ('the end' if options.duration_s is None
             else f'{options.start_offset_s + options.duration_s:g} s')
    raise BagError(f'{options.bag}: no message of {topics} between '
                   f'{options.start_offset_s:g} s and {until} of bag time '
                   f'({length_s:.3f} s long): nothing would play')


def bag_source(options: PlayOptions, reader) -> Callable[[int, int | None],
                                                         Iterator[BagMessage]]:
    """Messages of the selected topics between two bag times (stop exclusive)."""
    topics = [c.topic for c in reader.connections
              if not options.topics or lookup({t: True for t in options.topics}, c.topic)]
    path = str(options.bag)

    def messages(first: int, last: int | None) -> Iterator[BagMessage]:
        yield from iter_messages(reader, topics=topics, start_ns=first,
                                 stop_ns=None if last is None else last + 1, where=path)
    return messages


__all__ = ['PlayOptions', 'QosOverride', 'Playback', 'parse_remaps', 'load_qos_overrides',
           'bag_source', 'check_window', 'play_window', 'open_bag', 'lookup', 'normalized']
