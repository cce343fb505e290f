"""The receiving end of one ODiSI link, ROS-free: bytes in, strain frames and events out.

`OdisiSession` owns the framer, the checksum policy, the latest metadata, the
per-channel sequence trackers, the policy for measurements that arrive while
the instrument does not report `measuring`, and every counter the node puts on
/diagnostics. Nothing here raises on bad input: each bad frame is dropped and
counted by `DropReason`. Transport and ROS wiring live elsewhere (transport.py,
odisi_node.py), so all of this is tested without sockets or DDS.

Policy for measurements while not `measuring` (`NotMeasuringPolicy`):
- `publish`: publish everything (the instrument's View mode data too);
- `drop`: publish only while the latest metadata says `measuring`;
- `hold` (default): keep them as received, bounded by `hold_s` and
  `hold_max_frames`; a `measuring` metadata releases them on the layout it
  describes (a real run whose first measurements came before its metadata, a
  reported quirk, also when no metadata was seen yet on this link or the
  set-up changed while it was down); `stopped`, an acknowledgement, the
  link dropping or age beyond `hold_s` discards them as `not_measuring` (View
  mode: disarmed, no `measuring` metadata ever comes; Arm sends `stopped`).
"""
from __future__ import annotations

import collections
import enum
import time
from dataclasses import dataclass, field
from typing import Callable, Iterable, NamedTuple, Union

import numpy as np

from ctsdr_interrogator.checksum import (VARIANTS, ChecksumMode, Coverage, DEFAULT_VARIANT,
                                         FrameFormat, parse_checksum)
from ctsdr_interrogator.errors import InterrogatorError
from ctsdr_interrogator.framer import DEFAULT_MAX_BUFFER_BYTES, Framer, split_frame
from ctsdr_interrogator.protocol import (Acknowledgement, DecodeError, DropReason, JsonLoads,
                                         Measurement, Metadata, SensorConfig, SystemStatus, Tare,
                                         UINT32_MODULUS, decode_with_path,
                                         fast_path_available)
from ctsdr_shape.strain import StrainFrame, position_order


class LinkState(enum.Enum):
    """What the node knows about the instrument (published on ~/state)."""

    DISCONNECTED = 'disconnected'
    CONNECTED = 'connected'          # TCP up, nothing received yet
    ACKNOWLEDGED = 'acknowledged'
    STOPPED = 'stopped'
    MEASURING = 'measuring'
    OTHER = 'other'                  # a status word we do not know


_STATE_OF_STATUS = {SystemStatus.ACKNOWLEDGED: LinkState.ACKNOWLEDGED,
                    SystemStatus.STOPPED: LinkState.STOPPED,
                    SystemStatus.MEASURING: LinkState.MEASURING,
                    SystemStatus.OTHER: LinkState.OTHER}


class NotMeasuringPolicy(enum.Enum):
    PUBLISH = 'publish'
    DROP = 'drop'
    HOLD = 'hold'


@dataclass(frozen=True)
class SessionConfig:
    channels: tuple[int, ...] = (1,)
    frame_ids: tuple[str, ...] = ('ctsdr_fiber',)
    checksum_mode: ChecksumMode = ChecksumMode.COUNT
    checksum_variant: str = DEFAULT_VARIANT
    checksum_coverage: Coverage = Coverage.JSON_CRLF
    not_measuring_policy: NotMeasuringPolicy = NotMeasuringPolicy.HOLD
    hold_s: float = 6.0
    hold_max_frames: int = 400
    # strain + quality as float64 = 16 B per gauge: 6 s of the 25,800-gauge sensor at
    # 31.25 Hz is 78 MB, so 96 MiB holds a whole `hold_s` of the largest real sensor.
    hold_max_bytes: int = 96 * 1024 * 1024
    max_buffer_bytes: int = DEFAULT_MAX_BUFFER_BYTES
    honor_time_zone: bool = False
    emit_raw: bool = False
    # None: protocol.decode_message's own decoders (the fast measurement path, then
    # orjson); a function here (the benchmark's stdlib json) decodes every message alone.
    loads: JsonLoads | None = None

    def __post_init__(self) -> None:
        if not self.channels or len(set(self.channels)) != len(self.channels) \
                or any(not 1 <= c <= 8 for c in self.channels):
            raise InterrogatorError(f'channels = {list(self.channels)}: expected distinct '
                                    'channel numbers 1..8')
        if len(self.frame_ids) != len(self.channels):
            raise InterrogatorError(f'{len(self.frame_ids)} frame ids for '
                                    f'{len(self.channels)} channels; expected one per channel')
        if not self.hold_s > 0.0 or self.hold_max_frames < 1:
            raise InterrogatorError(f'hold_s = {self.hold_s}, hold_max_frames = '
                                    f'{self.hold_max_frames}: expected > 0 and >= 1')
        if self.hold_max_bytes < 1:
            raise InterrogatorError(f'hold_max_bytes = {self.hold_max_bytes}: expected >= 1')


# ---------------------------------------------------------------------------- events

class StrainEvent(NamedTuple):
    channel: int
    sequence: int
    frame: StrainFrame
    received_ns: int


class TareEvent(NamedTuple):
    channel: int
    frame: StrainFrame


class MetadataEvent(NamedTuple):
    metadata: Metadata
    layout_changed: bool


class StateEvent(NamedTuple):
    state: LinkState


class RawFrameEvent(NamedTuple):
    frame: bytes
    received_ns: int


class IdentityEvent(NamedTuple):
    product: str
    serial_number: str


Event = Union[StrainEvent, TareEvent, MetadataEvent, StateEvent, RawFrameEvent, IdentityEvent]


# ---------------------------------------------------------------------------- counters

class SequenceTracker:
    """Per-channel sequence numbers: gaps and missing counts across the uint32 wrap."""

    def __init__(self) -> None:
        self.last: int | None = None
        self.gaps = 0
        self.missing = 0
        self.restarts = 0   # went backwards: duplicate, reorder or an instrument restart

    def update(self, sequence: int) -> int:
        """Record `sequence`; return how many numbers were skipped before it."""
        if self.last is None:
            self.last = sequence
            return 0
        skipped = (sequence - self.last - 1) % UINT32_MODULUS
        self.last = sequence
        if skipped == 0:
            return 0
        if skipped >= UINT32_MODULUS // 2:
            self.restarts += 1
            return 0
        self.gaps += 1
        self.missing += skipped
        return skipped


@dataclass
class SessionStats:
    bytes_received: int = 0
    frames: int = 0
    messages: collections.Counter = field(default_factory=collections.Counter)
    drops: collections.Counter = field(default_factory=collections.Counter)
    checksum_checked: int = 0
    checksum_mismatches: int = 0
    # on a mismatch, which other (variant, coverage) candidates would have matched
    checksum_candidates: collections.Counter = field(default_factory=collections.Counter)
    leading_garbage_bytes: int = 0
    published: collections.Counter = field(default_factory=collections.Counter)
    released_from_hold: int = 0
    layout_changes: int = 0
    connects: int = 0
    disconnects: int = 0
    parse_times_s: collections.deque = field(
        default_factory=lambda: collections.deque(maxlen=512))
    last_drop: str = ''      # '<reason>: <detail>' of the latest drop that had a detail
    # measurements the fast path could not vouch for (decoded by orjson: same record, slower)
    fast_path_declined: int = 0

    def drop(self, reason: DropReason, detail: str = '') -> None:
        self.drops[reason.value] += 1
        if detail:
            self.last_drop = f'{reason.value}: {detail}'

    @property
    def dropped(self) -> int:
        return sum(self.drops.values())


class _Layout(NamedTuple):
    """A channel's gauge positions, sorted: the strain contract wants s increasing.

    The wire orders values gages first, then each segment, and gages may lie beyond
    the segments; `order` (None when the wire order already increases) puts each
    message's values into the order of `positions_m`.
    """

    sensor: SensorConfig
    positions_m: np.ndarray
    order: np.ndarray | None

    @classmethod
    def of(cls, sensor: SensorConfig) -> '_Layout':
        positions = sensor.positions_m()
        order = position_order(positions)
        return cls(sensor, positions if order is None else positions[order], order)

    def arrange(self, values: np.ndarray) -> np.ndarray:
        return values if self.order is None else values[self.order]


def _held_size(m: Measurement) -> int:
    return int(m.strain_ue.nbytes + m.quality.nbytes)


# ---------------------------------------------------------------------------- session

class OdisiSession:
    """Stateful decoder of one instrument link. Feed bytes with their receive time."""

    def __init__(self, config: SessionConfig | None = None, *,
                 clock_ns: Callable[[], int] = time.time_ns) -> None:
        self.config = config or SessionConfig()
        self._clock_ns = clock_ns
        self.framer = Framer(max_buffer_bytes=self.config.max_buffer_bytes)
        self.format = FrameFormat(self.config.checksum_variant, self.config.checksum_coverage)
        self.stats = SessionStats()
        #: measurements try the fast path (pysimdjson installed, no `loads` given)
        self.fast_path = self.config.loads is None and fast_path_available()
        self.state = LinkState.DISCONNECTED
        self.metadata: Metadata | None = None
        self.product = ''
        self.serial_number = ''
        self.sequences = {c: SequenceTracker() for c in self.config.channels}
        self._frame_ids = dict(zip(self.config.channels, self.config.frame_ids))
        self._layouts: dict[int, _Layout] = {}
        self._held: collections.deque[Measurement] = collections.deque()
        self._held_bytes = 0
        # channels whose layout came from a metadata received on this link: only those
        # bound what may be held (a layout from before a reconnect may be out of date)
        self._layouts_this_link: set[int] = set()
        self._overflows_seen = 0
        self._candidate_formats = [FrameFormat(v, c) for v in sorted(VARIANTS) for c in Coverage
                                   if (v, c) != (self.config.checksum_variant,
                                                 self.config.checksum_coverage)]
        self._candidate_budget = 50

    # -- link events -----------------------------------------------------------------
    def on_connect(self) -> list[Event]:
        self.stats.connects += 1
        self.framer.reset()
        self._layouts_this_link.clear()
        return self._set_state(LinkState.CONNECTED)

    def on_disconnect(self) -> list[Event]:
        self.stats.disconnects += 1
        if self.framer.reset():
            self.stats.drop(DropReason.FRAMING)   # a message cut by the link
        self._discard_held()
        return self._set_state(LinkState.DISCONNECTED)

    # -- data ------------------------------------------------------------------------
    def feed(self, data: bytes, received_ns: int | None = None) -> list[Event]:
        """Consume received bytes; return the events they produced, in order."""
        now = self._clock_ns() if received_ns is None else received_ns
        self.stats.bytes_received += len(data)
        events: list[Event] = []
        frames = self.framer.feed(data)
        overflows = self.framer.stats.overflows
        for _ in range(overflows - self._overflows_seen):
            self.stats.drop(DropReason.BUFFER_OVERFLOW)
        self._overflows_seen = overflows
        for frame in frames:
            self.stats.frames += 1
            if self.config.emit_raw:
                events.append(RawFrameEvent(frame, now))
            events.extend(self._frame(frame, now))
        self._expire_held(now)
        return events

    def _frame(self, frame: bytes, now: int) -> list[Event]:
        started = time.perf_counter()
        try:
            parts = split_frame(frame)
        except InterrogatorError:
            self.stats.drop(DropReason.FRAMING)
            return []
        self.stats.leading_garbage_bytes += parts.leading_bytes
        if self.config.checksum_mode is not ChecksumMode.OFF:
            self.stats.checksum_checked += 1
            received = parse_checksum(parts.checksum_hex)
            if self.format.checksum(parts.json_text) != received:
                self.stats.checksum_mismatches += 1
                self._probe_candidates(parts.json_text, received)
                if self.config.checksum_mode is ChecksumMode.DROP:
                    self.stats.drop(DropReason.CHECKSUM)
                    return []
        try:
            message, fast = decode_with_path(parts.json_text, received_ns=now,
                                             loads=self.config.loads,
                                             honor_time_zone=self.config.honor_time_zone)
            self.stats.messages[type(message).__name__.lower()] += 1
            if isinstance(message, Measurement):
                if not fast and self.fast_path:
                    self.stats.fast_path_declined += 1
                events = self._measurement(message)
                self.stats.parse_times_s.append(time.perf_counter() - started)
                return events
            if isinstance(message, Metadata):
                return self._metadata(message)
            if isinstance(message, Tare):
                return self._tare(message)
            return self._acknowledgement(message)
        except DecodeError as exc:
            self.stats.drop(exc.reason, exc.detail)
            return []
        except Exception as exc:  # noqa: BLE001 - one frame's bug must not lose the rest of the read
            self.stats.drop(DropReason.INTERNAL_ERROR, repr(exc))
            return []

    def _probe_candidates(self, json_text: bytes, received: int) -> None:
        """Tell which other CRC reading the instrument uses (the guide leaves it open)."""
        if self._candidate_budget <= 0:
            return
        self._candidate_budget -= 1
        for fmt in self._candidate_formats:
            if fmt.checksum(json_text) == received:
                self.stats.checksum_candidates[f'{fmt.variant}/{fmt.coverage.value}'] += 1

    def _acknowledgement(self, _: Acknowledgement) -> list[Event]:
        self._discard_held()
        return self._set_state(LinkState.ACKNOWLEDGED)

    def _metadata(self, metadata: Metadata) -> list[Event]:
        changed_text = self.metadata is None or metadata.json_text != self.metadata.json_text
        layout_changed = False
        for channel in self.config.channels:
            sensor = metadata.sensor(channel)
            old = self._layouts.get(channel)
            if sensor is None:
                layout_changed |= old is not None
                self._layouts.pop(channel, None)
                continue
            if old is None or old.sensor != sensor:
                layout_changed = True
                self._layouts[channel] = _Layout.of(sensor)
            self._layouts_this_link.add(channel)
        if layout_changed:
            self.stats.layout_changes += 1
        self.metadata = metadata
        events: list[Event] = []
        if changed_text:
            events.append(MetadataEvent(metadata, layout_changed))
        events.extend(self._set_state(_STATE_OF_STATUS[metadata.status]))
        if metadata.status is SystemStatus.MEASURING:
            events.extend(self._release_held(metadata.received_ns))
        else:
            self._discard_held()
        return events

    def _identity(self, product: str, serial: str) -> list[Event]:
        if (product, serial) == (self.product, self.serial_number):
            return []
        self.product, self.serial_number = product, serial
        return [IdentityEvent(product, serial)]

    def _layout_for(self, channel: int, count: int) -> _Layout:
        layout = self._layouts.get(channel)
        if layout is None:
            raise DecodeError(DropReason.NO_METADATA, f'no metadata describes channel {channel}')
        if layout.positions_m.size != count:
            raise DecodeError(DropReason.METADATA_MISMATCH, f'channel {channel} carries {count} '
                              f'gauges; its metadata describes {layout.positions_m.size}')
        return layout

    def _measurement(self, m: Measurement) -> list[Event]:
        tracker = self.sequences.get(m.channel)
        if tracker is None:
            raise DecodeError(DropReason.OTHER_CHANNEL, f'channel {m.channel} not configured')
        tracker.update(m.sequence)
        policy = self.config.not_measuring_policy
        if self.state is LinkState.MEASURING or policy is NotMeasuringPolicy.PUBLISH:
            return self._strain(m)
        if policy is NotMeasuringPolicy.DROP:
            self.stats.drop(DropReason.NOT_MEASURING)
            return []
        # Held as received: the metadata that releases it may be the first to describe
        # its layout (connected to a running instrument) or a new one (reconnected).
        # A layout this link's metadata describes is the instrument's present one: a
        # measurement that disagrees with it could never be released, so it is not held.
        if m.channel in self._layouts_this_link:
            self._layout_for(m.channel, m.gauge_count)
        self._held.append(m)
        self._held_bytes += _held_size(m)
        while (len(self._held) > self.config.hold_max_frames
               or self._held_bytes > self.config.hold_max_bytes):
            self._pop_held()
            self.stats.drop(DropReason.NOT_MEASURING)
        return []

    def _strain(self, m: Measurement) -> list[Event]:
        """The strain event of `m` on its channel's current layout; DecodeError if none fits."""
        layout = self._layout_for(m.channel, m.gauge_count)
        events = self._identity(m.product, m.serial_number)
        frame = StrainFrame(stamp_ns=m.stamp_ns, frame_id=self._frame_ids[m.channel],
                            s_m=layout.positions_m, strain_ue=layout.arrange(m.strain_ue),
                            quality=layout.arrange(m.quality))
        self.stats.published[m.channel] += 1
        events.append(StrainEvent(m.channel, m.sequence, frame, m.received_ns))
        return events

    def _tare(self, tare: Tare) -> list[Event]:
        if tare.channel not in self._frame_ids:
            raise DecodeError(DropReason.OTHER_CHANNEL, f'channel {tare.channel} not configured')
        layout = self._layout_for(tare.channel, tare.gauge_count)
        events = self._identity(tare.product, tare.serial_number)
        frame = StrainFrame(stamp_ns=tare.received_ns, frame_id=self._frame_ids[tare.channel],
                            s_m=layout.positions_m, strain_ue=layout.arrange(tare.strain_ue),
                            quality=np.full(tare.gauge_count, np.nan))
        events.append(TareEvent(tare.channel, frame))
        return events

    # -- hold policy -----------------------------------------------------------------
    def _release_held(self, now: int) -> Iterable[Event]:
        released: list[Event] = []
        horizon = now - int(self.config.hold_s * 1e9)
        while self._held:
            m = self._pop_held()
            if m.received_ns < horizon:
                self.stats.drop(DropReason.NOT_MEASURING)
                continue
            try:
                released.extend(self._strain(m))
            except DecodeError as exc:   # the releasing metadata does not describe it
                self.stats.drop(exc.reason, exc.detail)
                continue
            self.stats.released_from_hold += 1
        return released

    def _expire_held(self, now: int) -> None:
        horizon = now - int(self.config.hold_s * 1e9)
        while self._held and self._held[0].received_ns < horizon:
            self._pop_held()
            self.stats.drop(DropReason.NOT_MEASURING)

    def _discard_held(self) -> None:
        for _ in range(len(self._held)):
            self.stats.drop(DropReason.NOT_MEASURING)
        self._held.clear()
        self._held_bytes = 0

    def _pop_held(self) -> Measurement:
        m = self._held.popleft()
        self._held_bytes -= _held_size(m)
        return m

    @property
    def held(self) -> int:
        return len(self._held)

    @property
    def held_bytes(self) -> int:
        """Bytes of strain and quality the held measurements keep."""
        return self._held_bytes

    def _set_state(self, state: LinkState) -> list[Event]:
        if state is self.state:
            return []
        self.state = state
        return [StateEvent(state)]

    # -- summaries -------------------------------------------------------------------
    @property
    def gaps(self) -> int:
        return sum(t.gaps for t in self.sequences.values())

    @property
    def missing(self) -> int:
        return sum(t.missing for t in self.sequences.values())
