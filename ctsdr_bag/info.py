"""`ctsdr bag info`: what a bag holds, for a researcher deciding what to do with it.

Topics with type, count, rate and offered QoS; duration; the trial metadata
(custom_data); and for every strain topic the gaps in its stream. The strain
PointCloud2 has no sequence number, so gaps come from the header stamps: a step
longer than 1.5 nominal periods (the median step) is a gap, and the frames it
misses are round(step / period) - 1. Each gap is listed with where it starts; a gap
during which the interrogator client reported state changes (`odisi_node/state`:
disconnected, connected, ... measuring) is a stop of the stream, e.g. a tube change
with the instrument restarted, not frames lost in transport, and is labelled so. If the
interrogator's `~/raw` frames were recorded, their `sequence number` gives the
instrument's own count of missed measurements as well. No ROS imports.
"""
from __future__ import annotations

import re
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple, Sequence

import numpy as np

from ctsdr_bag.layout import read_metadata
from ctsdr_bag.progress import progress
from ctsdr_bag.reading import deserialize, header_stamp_ns, iter_messages, open_bag
from ctsdr_interrogator.session import SequenceTracker

POINTCLOUD2 = 'sensor_msgs/msg/PointCloud2'
STRING = 'std_msgs/msg/String'
RAW_SEQUENCE = re.compile(rb'"sequence number"\s*:\s*(\d+)')
RAW_CHANNEL = re.compile(rb'"channel"\s*:\s*(\d+)')
GAP_FACTOR = 1.5
#: String topics whose messages are the interrogator client's state (odisi_node ~/state)
INTERROGATOR_STATE = re.compile(r'odisi[^/]*/state$')
GAPS_LISTED = 10


class Gap(NamedTuple):
    """One gap of a strain stream."""

    start_s: float            # header stamp of the frame before it, from the first frame
    length_s: float           # stamp step across it
    missing: int              # round(step / period) - 1
    states: tuple[str, ...]   # interrogator states logged during it (empty: none)


@dataclass
class StreamGaps:
    """Gaps of one strain topic, from its header stamps."""

    frames: int
    period_s: float
    gaps: int
    missing_frames: int
    longest_gap_s: float
    backwards: int
    gap_list: list[Gap] = field(default_factory=list)

    @property
    def stopped_frames(self) -> int:
        """Frames 'missing' in gaps the interrogator reported a state change in."""
        return sum(g.missing for g in self.gap_list if g.states)


@dataclass
class TopicInfo:
    name: str
    msgtype: str
    count: int
    first_ns: int
    last_ns: int
    qos: str

    @property
    def rate_hz(self) -> float:
        span = (self.last_ns - self.first_ns) / 1e9
        return (self.count - 1) / span if self.count > 1 and span > 0 else 0.0


@dataclass
class BagInfo:
    path: Path
    storage: str
    files: list[str]
    start_ns: int
    end_ns: int
    topics: list[TopicInfo]
    custom_data: dict[str, str]
    strain_gaps: dict[str, StreamGaps] = field(default_factory=dict)
    raw_sequence: dict[int, SequenceTracker] = field(default_factory=dict)

    @property
    def duration_s(self) -> float:
        return max(0, self.end_ns - self.start_ns) / 1e9

    @property
    def message_count(self) -> int:
        return sum(t.count for t in self.topics)


def stamp_gaps(stamps_ns: np.ndarray, log_ns: np.ndarray | None = None,
               states: Sequence[tuple[int, str]] = ()) -> StreamGaps:
    """Gaps in a stream of acquisition stamps whose nominal period is their median step.

    `log_ns` (the frames' log times) and `states` ((log time, state) of the interrogator)
    label each gap with the states logged between the frames around it.
    """
    stamps = np.asarray(stamps_ns, dtype=np.int64)
    if stamps.size < 3:
        return StreamGaps(int(stamps.size), 0.0, 0, 0, 0.0, 0)
    steps = np.diff(stamps)
    forward = steps[steps > 0]
    period = float(np.median(forward)) if forward.size else 0.0
    if period <= 0:
        return StreamGaps(int(stamps.size), 0.0, 0, 0, 0.0, int((steps <= 0).sum()))
    long_steps = forward[forward > GAP_FACTOR * period]
    missing = int(np.sum(np.rint(long_steps / period) - 1))
    gap_list = []
    for i in np.flatnonzero(steps > GAP_FACTOR * period):
        during: tuple[str, ...] = ()
        if log_ns is not None:
            lo, hi = int(log_ns[i]), int(log_ns[i + 1])
            during = tuple(state for t, state in states if lo <= t <= hi)
        gap_list.append(Gap((int(stamps[i]) - int(stamps[0])) / 1e9, float(steps[i]) / 1e9,
                            int(np.rint(steps[i] / period) - 1), during))
    return StreamGaps(frames=int(stamps.size), period_s=period / 1e9, gaps=int(long_steps.size),
                      missing_frames=missing,
                      longest_gap_s=float(long_steps.max()) / 1e9 if long_steps.size else 0.0,
                      backwards=int((steps <= 0).sum()), gap_list=gap_list)


def _qos_summary(qos_list) -> str:
    if not qos_list:
        return ''
    q = qos_list[0]
    return f'{q.reliability.name.lower()}, {q.durability.name.lower()}'


def bag_info(path: str | Path, *, show_progress: bool = False) -> BagInfo:
    """Read the whole bag once (stamps only are kept). Raises BagError for a bad bag."""
    path = Path(path)
    with open_bag(path) as reader:
        counts: dict[str, int] = defaultdict(int)
        first: dict[str, int] = {}
        last: dict[str, int] = {}
        stamps: dict[str, list[int]] = defaultdict(list)
        logs: dict[str, list[int]] = defaultdict(list)
        states: list[tuple[int, str]] = []
        trackers: dict[int, SequenceTracker] = {}
        types = {c.topic: c.msgtype for c in reader.connections}
        qos = {c.topic: _qos_summary(getattr(c.ext, 'offered_qos_profiles', [])) for c in
               reader.connections}
        strain_topics = {t for t, m in types.items() if m == POINTCLOUD2
                         and t.rstrip('/').split('/')[-1] == 'strain'}
        raw_topics = {t for t, m in types.items() if m == 'std_msgs/msg/UInt8MultiArray'
                      and t.endswith('/raw')}
        state_topics = {t for t, m in types.items() if m == 'std_msgs/msg/String'
                        and INTERROGATOR_STATE.search(t)}
        total = reader.message_count
        for msg in progress(iter_messages(reader, where=str(path)), total=total,
                            desc='reading', enabled=show_progress):
            counts[msg.topic] += 1
            first.setdefault(msg.topic, msg.log_time_ns)
            last[msg.topic] = msg.log_time_ns
            if msg.topic in strain_topics:
                stamp = header_stamp_ns(msg.data)
                if stamp is not None:
                    stamps[msg.topic].append(stamp)
                    logs[msg.topic].append(msg.log_time_ns)
            elif msg.topic in state_topics:
                try:
                    states.append((msg.log_time_ns, str(deserialize(msg.data, STRING).data)))
                except Exception:  # noqa: BLE001 - a damaged record labels nothing
                    pass
            elif msg.topic in raw_topics:
                seq = RAW_SEQUENCE.search(msg.data)
                if seq:
                    chan = RAW_CHANNEL.search(msg.data)
                    channel = int(chan.group(1)) if chan else 1
                    trackers.setdefault(channel, SequenceTracker()).update(int(seq.group(1)))
        start_ns = min(first.values()) if first else 0
        end_ns = max(last.values()) if last else 0
    meta = read_metadata(path)
    topics = [TopicInfo(name=t, msgtype=types[t], count=counts.get(t, 0),
                        first_ns=first.get(t, 0), last_ns=last.get(t, 0), qos=qos.get(t, ''))
              for t in types]
    return BagInfo(path=path, storage=meta.storage, files=[f.path for f in meta.files],
                   start_ns=start_ns, end_ns=end_ns, topics=topics,
                   custom_data=dict(meta.custom_data),
                   strain_gaps={t: stamp_gaps(np.array(s), np.array(logs[t]), states)
                                for t, s in stamps.items()},
                   raw_sequence=trackers)


def format_info(info: BagInfo) -> str:
    """The text `ctsdr bag info` prints."""
    lines = [f'bag:        {info.path}',
             f'storage:    {info.storage} ({", ".join(info.files)})',
             f'duration:   {info.duration_s:.3f} s',
             f'messages:   {info.message_count}',
             '', f'{"topic":32} {"type":34} {"count":>8} {"rate Hz":>9}  qos']
    for t in sorted(info.topics, key=lambda t: t.name):
        lines.append(f'{t.name:32} {t.msgtype:34} {t.count:8d} {t.rate_hz:9.2f}  {t.qos}')
    if info.custom_data:
        lines += ['', 'trial metadata (custom_data):']
        for key, value in sorted(info.custom_data.items()):
            value_lines = str(value).splitlines() or ['']
            lines.append(f'  {key}: {value_lines[0]}')
            lines += [f'      {v}' for v in value_lines[1:]]
    for topic, gaps in sorted(info.strain_gaps.items()):
        lines += ['', f'strain stream {topic}: {gaps.frames} frames, period '
                  f'{gaps.period_s * 1e3:.3f} ms (median of header-stamp steps)']
        if gaps.gaps:
            stopped = gaps.stopped_frames
            lines.append(f'  {gaps.gaps} gap(s), ~{gaps.missing_frames} frame(s) missing, '
                         f'longest {gaps.longest_gap_s * 1e3:.1f} ms'
                         + (f'; ~{stopped} of them while the interrogator stopped (below)'
                            if stopped else ''))
            for gap in gaps.gap_list[:GAPS_LISTED]:
                note = (f'; interrogator meanwhile: {", ".join(gap.states)} (stream stopped, '
                        'not lost)' if gap.states else '')
                lines.append(f'    at {gap.start_s:.3f} s: {gap.length_s * 1e3:.1f} ms, '
                             f'~{gap.missing} frame(s){note}')
            if len(gaps.gap_list) > GAPS_LISTED:
                lines.append(f'    ... {len(gaps.gap_list) - GAPS_LISTED} more')
        else:
            lines.append('  no gaps')
        if gaps.backwards:
            lines.append(f'  {gaps.backwards} stamp(s) not after the previous one')
    for channel, tracker in sorted(info.raw_sequence.items()):
        lines.append(f'interrogator ~/raw channel {channel}: {tracker.gaps} sequence gap(s), '
                     f'{tracker.missing} measurement(s) missing, {tracker.restarts} restart(s)')
    return '\n'.join(lines)
