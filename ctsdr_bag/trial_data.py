"""One trial's bag as numpy: strain frames, the stage's joint states, recorded shapes.

Reads any rosbag2 bag through `ctsdr_bag.reading` (the one reading path: MCAP or sqlite3;
`ros2 bag record`, our recorder, `ctsdr import-odisi`; rmw padding tolerated) and
deserializes only the topics evaluation needs (no ROS installation, no DDS). Times are
the bag's receive (log) times in nanoseconds, which stand in for live shape_node's clock:
when a frame arrived, which joint state was the latest (`InsertionReplay`, shared with
`ctsdr reprocess`). The trial runner's `/trial_events`, when recorded, are parsed by
`ctsdr_bag.trial_events` (`TrialData.events`). Every way a bag can be unusable is one
BagError line.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

import numpy as np

from ctsdr_bag.errors import BagError
from ctsdr_bag.layout import read_metadata
from ctsdr_bag.reading import TYPESTORE, deserialize, iter_messages, open_bag
from ctsdr_bag.trial_events import EVENTS_TOPIC, STRING, TrialEvents, parse_trial_events
from ctsdr_shape.errors import ShapeError
from ctsdr_shape.geometry import InsertionTracker
from ctsdr_shape.strain import StrainFrame
from ctsdr_shape.strain_msg import msg_to_frame, stamp_to_ns

POINTCLOUD2 = 'sensor_msgs/msg/PointCloud2'
JOINT_STATE = 'sensor_msgs/msg/JointState'
PATH = 'nav_msgs/msg/Path'
FLOAT64 = 'std_msgs/msg/Float64'
__all__ = ['TYPESTORE', 'deserialize', 'InsertionReplay', 'JointSeries', 'PathSeries',
           'TrialData', 'load_trial', 'read_joint_series']


@dataclass
class JointSeries:
    """Every joint state on the joint_states topic, in bag order (names per message)."""

    log_time_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    names: list[list[str]] = field(default_factory=list)
    positions: list[list[float]] = field(default_factory=list)
    velocities: list[list[float]] = field(default_factory=list)

    def joint(self, name: str, what: str = 'position') -> np.ndarray:
        """One joint's position (or velocity) per message; NaN where it is missing."""
        values = self.positions if what == 'position' else self.velocities
        out = np.full(len(self.names), np.nan)
        for i, (names, vals) in enumerate(zip(self.names, values)):
            if name in names:
                j = names.index(name)
                if j < len(vals):
                    out[i] = vals[j]
        return out

    def append(self, log: list[int], log_ns: int, msg) -> None:
        """Add one deserialized sensor_msgs/JointState logged at `log_ns`; its time goes
        to `log` (set `log_time_ns` from it once all are in)."""
        log.append(int(log_ns))
        self.names.append(list(msg.name))
        self.positions.append([float(v) for v in msg.position])
        self.velocities.append([float(v) for v in msg.velocity])


class InsertionReplay:
    """Feeds an InsertionTracker the recorded joint states as the live node received them.

    The rule (one for `ctsdr evaluate` and `ctsdr reprocess`): before the strain frame
    logged at t, every joint state logged at or before t, in log-time order, each with
    its own log time as the reception time; the tracker is then asked at t. The bag's log
    time (the recorder's reception clock) stands in for shape_node's clock, on which live
    both reception and the staleness check happen.
    """

    def __init__(self, joints: JointSeries, tracker: InsertionTracker) -> None:
        self.joints = joints
        self.tracker = tracker
        self._order = np.argsort(joints.log_time_ns, kind='stable')
        self._next = 0

    def advance_to(self, now_ns: int) -> None:
        joints, order = self.joints, self._order
        while (self._next < order.size
               and joints.log_time_ns[order[self._next]] <= now_ns):
            k = int(order[self._next])
            self.tracker.update(joints.names[k], joints.positions[k],
                                int(joints.log_time_ns[k]))
            self._next += 1


@dataclass
class PathSeries:
    """A recorded nav_msgs/Path topic: stamp, frame and (N, 2) points per message."""

    log_time_ns: np.ndarray
    stamp_ns: np.ndarray
    frame_id: list[str]
    xy_m: list[np.ndarray]


@dataclass
class TrialData:
    """What evaluation, plots and exports read from one bag."""

    path: Path
    custom_data: dict[str, str]
    strain_topic: str
    strain_log_ns: np.ndarray
    frames: list[StrainFrame]
    joints: JointSeries
    paths: dict[str, PathSeries]
    scalars: dict[str, tuple[np.ndarray, np.ndarray]]   # topic -> (log ns, value)
    malformed_strain: int = 0
    events: TrialEvents | None = None     # the trial runner's /trial_events, if recorded

    @property
    def trial_id(self) -> str:
        return self.custom_data.get('ctsdr.trial_id') or self.path.name

    @property
    def tube(self) -> str:
        """custom_data ctsdr.tube, else the trial runner's trial_start tube, else ''."""
        return self.custom_data.get('ctsdr.tube', '') or (self.events.tube if self.events else '')

    def strain_matrix(self) -> tuple[np.ndarray, np.ndarray]:
        """(s_m of the first frame, (N, G) strain [ue]) for frames with that layout."""
        s_m = self.frames[0].s_m
        rows = [f.strain_ue for f in self.frames if f.s_m.shape == s_m.shape]
        return s_m, np.vstack(rows)


def _pick_topic(connections, wanted: str | None, msgtype: str, default_name: str,
                path: Path, *, required: bool) -> str | None:
    by_topic = {c.topic: c.msgtype for c in connections}
    if wanted is not None:
        name = wanted if wanted in by_topic else '/' + wanted.lstrip('/')
        if name not in by_topic:
            raise BagError(f'{path}: no topic {wanted!r}; the bag has '
                           f'{sorted(by_topic) or "no topics"}')
        if by_topic[name] != msgtype:
            raise BagError(f'{path}: topic {name} has type {by_topic[name]}; expected {msgtype}')
        return name
    for name in (default_name, '/' + default_name):
        if name in by_topic:
            if by_topic[name] != msgtype:
                if not required:
                    return None
                raise BagError(f'{path}: topic {name} has type {by_topic[name]}; expected '
                               f'{msgtype}')
            return name
    candidates = [t for t, m in by_topic.items() if m == msgtype]
    if len(candidates) == 1:
        return candidates[0]
    if required:
        what = (f'{len(candidates)} {msgtype} topics {sorted(candidates)}: choose one'
                if candidates else f'no {msgtype} topic; topics are '
                f'{sorted(by_topic) or "none"}')
        raise BagError(f'{path}: no strain topic found ({what})')
    return None


def load_trial(path: str | Path, *, strain_topic: str | None = None,
               joint_topic: str = 'joint_states',
               path_topics: Iterable[str] = ('shape', 'shape_fiber', 'planned_shape'),
               scalar_topics: Iterable[str] = ('tip_error', 'shape_error')) -> TrialData:
    """Read one bag; BagError (one line) when it is missing, damaged, empty or mistyped."""
    path = Path(path)
    with open_bag(path) as reader:
        return _read(reader, path, strain_topic, joint_topic, tuple(path_topics),
                     tuple(scalar_topics))


def joint_topic_of(connections, path: Path, joint_topic: str = 'joint_states') -> str | None:
    """The bag's joint_states topic (by name, else its only JointState topic), or None."""
    return _pick_topic(connections, None, JOINT_STATE, joint_topic.lstrip('/'), path,
                       required=False)


def read_joint_series(reader, path: Path, joint_topic: str = 'joint_states') -> JointSeries:
    """Every joint state of the bag's joint_states topic (empty when it has none)."""
    joints, log = JointSeries(), list[int]()
    name = joint_topic_of(reader.connections, path, joint_topic)
    if name is None:
        return joints
    for record in iter_messages(reader, topics=[name], where=str(path)):
        try:
            msg = deserialize(record.data, JOINT_STATE)
        except Exception:  # noqa: BLE001 - a damaged record is skipped, as live DDS would
            continue
        joints.append(log, record.log_time_ns, msg)
    joints.log_time_ns = np.asarray(log, dtype=np.int64)
    return joints


def _read(reader, path: Path, strain_topic: str | None, joint_topic: str,
          path_topics: tuple[str, ...], scalar_topics: tuple[str, ...]) -> TrialData:
    connections = list(reader.connections)
    strain_name = _pick_topic(connections, strain_topic, POINTCLOUD2, 'strain', path,
                              required=True)
    assert strain_name is not None          # required=True raises instead
    joint_name = joint_topic_of(connections, path, joint_topic)
    by_topic = {c.topic: c.msgtype for c in connections}
    wanted_paths = {t for name in path_topics for t in (name, '/' + name)
                    if by_topic.get(t) == PATH}
    wanted_scalars = {t for name in scalar_topics for t in (name, '/' + name)
                      if by_topic.get(t) == FLOAT64}
    events_name = next((t for t in (EVENTS_TOPIC, '/' + EVENTS_TOPIC)
                        if by_topic.get(t) == STRING), None)
    keep = ({t for t in (strain_name, joint_name, events_name) if t is not None}
            | wanted_paths | wanted_scalars)
    event_texts: list[str] = []
    bad_events = 0

    strain_log: list[int] = []
    frames: list[StrainFrame] = []
    malformed = 0
    joint_log: list[int] = []
    joints = JointSeries()
    paths: dict[str, tuple[list, list, list, list]] = {t: ([], [], [], []) for t in wanted_paths}
    scalars: dict[str, tuple[list, list]] = {t: ([], []) for t in wanted_scalars}
    for record in iter_messages(reader, topics=keep, where=str(path)):
        topic, log_ns = record.topic, record.log_time_ns
        try:
            msg = deserialize(record.data, record.msgtype)
        except Exception:  # noqa: BLE001 - a damaged record is counted, not fatal
            if topic == strain_name:
                malformed += 1
            elif topic == events_name:
                bad_events += 1
            continue
        if topic == strain_name:
            try:
                frames.append(msg_to_frame(msg))
            except (ShapeError, ValueError, TypeError):
                malformed += 1
                continue
            strain_log.append(int(log_ns))
        elif topic == joint_name:
            joints.append(joint_log, log_ns, msg)
        elif topic == events_name:
            event_texts.append(str(msg.data))
        elif topic in paths:
            log, stamp, frame_ids, xys = paths[topic]
            log.append(int(log_ns))
            stamp.append(stamp_to_ns(msg.header.stamp))
            frame_ids.append(msg.header.frame_id)
            xys.append(np.array([[p.pose.position.x, p.pose.position.y] for p in msg.poses],
                                dtype=np.float64).reshape(-1, 2))
        elif topic in scalars:
            scalars[topic][0].append(int(log_ns))
            scalars[topic][1].append(float(msg.data))
    if not frames:
        detail = f' ({malformed} malformed)' if malformed else ''
        raise BagError(f'{path}: no readable strain messages on {strain_name}{detail}')
    order = np.argsort(np.asarray(strain_log, dtype=np.int64), kind='stable')
    joints.log_time_ns = np.asarray(joint_log, dtype=np.int64)
    custom_data = dict(read_metadata(path).custom_data)
    events = None
    if events_name is not None:
        events = parse_trial_events(event_texts, custom_data.get('ctsdr.trial_id', ''))
        events.malformed += bad_events
    return TrialData(
        path=path, custom_data=custom_data, strain_topic=strain_name, events=events,
        strain_log_ns=np.asarray(strain_log, dtype=np.int64)[order],
        frames=[frames[i] for i in order], joints=joints,
        paths={t.lstrip('/'): PathSeries(np.asarray(v[0], np.int64), np.asarray(v[1], np.int64),
                                         v[2], v[3]) for t, v in paths.items()},
        scalars={t.lstrip('/'): (np.asarray(v[0], np.int64), np.asarray(v[1], np.float64))
                 for t, v in scalars.items()},
        malformed_strain=malformed)
