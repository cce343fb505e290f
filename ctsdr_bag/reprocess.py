"""`ctsdr reprocess`: rerun shape reconstruction on recorded strain, as shape_node would live.

The per-frame work is shape_node's own: the same parameter table,
`config_from_values`/`tracker_from_values`/`calibration_from_value`, `msg_to_frame`, and
`ctsdr_shape.frame_output.shape_frame`, the one function that makes the bytes shape_node
publishes on shape_fiber, shape, tip, tip_error and shape_error. So the bytes written
here are the bytes shape_node would have published for the same frames, joint states
and calibration (a test compares them with a live node's).

The deployed shape needs the insertion: the bag's joint_states are fed to the
InsertionTracker in log-time order, each joint state logged at or before a strain
frame's log time before that frame (`trial_data.InsertionReplay`, the rule `ctsdr
evaluate` uses). The tracker's clock is the bag's log time (the recorder's reception
time), standing in for the node's clock at reception live; so staleness
(`joint_states_timeout_s`) is judged on the recorded arrival times.

Parameters come, later ones winning, from: shape_node's defaults; the shape_node
parameters the recorder stored in the bag (`ctsdr.parameters.shape_node`); a
`--params-file` (shape_node YAML); `--param name=value`. The calibration is
`--calibration` when given, else the `calibration_file` those parameters name (so a
bag recorded with a lab calibration reprocesses with it, not with the shipped one).
Needs the ROS message packages (for rclpy's serializer) but no DDS and no running node.
"""
from __future__ import annotations

import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping

from ctsdr_bag.errors import BagError
from ctsdr_bag.layout import make_qos, read_metadata
from ctsdr_bag.progress import progress
from ctsdr_bag.provenance import code_version, file_sha256
from ctsdr_bag.reading import deserialize, iter_messages, open_bag
from ctsdr_bag.shape_params import default_values, params_file_values, recorded_values
from ctsdr_bag.trial_data import InsertionReplay, read_joint_series
from ctsdr_bag.writer import BagWriter, WriterOptions
from ctsdr_shape.errors import ShapeError
from ctsdr_shape.frame_output import OUTPUT_TOPICS, shape_frame
from ctsdr_shape.pipeline import ShapePipeline
from ctsdr_shape.shape_config import calibration_from_value, config_from_values, tracker_from_values
from ctsdr_shape.strain_msg import msg_to_frame

POINTCLOUD2 = 'sensor_msgs/msg/PointCloud2'
RECORDED_PARAMETERS_KEY = 'ctsdr.parameters.shape_node'
MALFORMED = 'malformed_message'
#: what reprocess writes per frame: shape_node's per-frame topics, the same bytes
NEW_TOPICS = OUTPUT_TOPICS


@dataclass
class ReprocessReport:
    frames: int = 0
    shapes: int = 0                 # deployed shapes (on `shape`)
    fiber_shapes: int = 0           # fiber-fixed views (on `shape_fiber`)
    joint_states: int = 0           # joint states fed to the insertion tracker
    refused: dict[str, int] = field(default_factory=dict)   # frames, by first reason
    copied: int = 0
    seconds: float = 0.0
    parameters: dict[str, object] = field(default_factory=dict)
    parameter_sources: list[str] = field(default_factory=list)
    strain_topic: str = ''
    calibration_file: str = ''
    output: Path = Path()

    @property
    def frames_per_s(self) -> float:
        return self.frames / self.seconds if self.seconds > 0 else 0.0


def _strain_topic(connections, wanted: str | None, bag: Path) -> str:
    # One name once: a topic may come as several connections (metadata.yaml listing it
    # twice, one per storage file); evaluate and export count topics by name too.
    strain = list(dict.fromkeys(c.topic for c in connections if c.msgtype == POINTCLOUD2
                                and c.topic.rstrip('/').split('/')[-1] == 'strain'))
    if wanted:
        names = {c.topic for c in connections}
        for name in (wanted, '/' + wanted.lstrip('/'), wanted.lstrip('/')):
            if name in names:
                return name
        raise BagError(f'{bag}: no topic {wanted!r}; topics: {sorted(names)}')
    if len(strain) != 1:
        raise BagError(f'{bag}: {"no" if not strain else "several"} strain topic(s) '
                       f'{strain}; name one with --strain-topic')
    return strain[0]


def _topic_name(namespace: str, name: str) -> str:
    namespace = '/' + namespace.strip('/') if namespace.strip('/') else ''
    return f'{namespace}/{name}'


def reprocess(bag: str | Path, output: str | Path, *, calibration_file: str | None = None,
              params: Mapping[str, object] = {}, params_file: str | None = None,
              use_recorded_params: bool = True, namespace: str = 'reprocessed',
              only_new: bool = False, strain_topic: str | None = None,
              show_progress: bool = False) -> ReprocessReport:
    bag, output = Path(bag), Path(output)
    report = ReprocessReport(output=output)
    with open_bag(bag) as reader:
        meta = read_metadata(bag)
        values = default_values()
        report.parameter_sources.append('shape_node defaults')
        recorded = meta.custom_data.get(RECORDED_PARAMETERS_KEY)
        if use_recorded_params and recorded:
            values.update(recorded_values(recorded))
            report.parameter_sources.append('shape_node parameters recorded in the bag')
        if params_file:
            values.update(params_file_values(params_file))
            report.parameter_sources.append(str(params_file))
        if params:
            values.update(params)
            report.parameter_sources.append('--param')
        if calibration_file is not None:
            values['calibration_file'] = calibration_file
        # None: the calibration the parameters name (the recorded shape_node's, or shipped)
        calibration_file = str(values['calibration_file'])
        report.calibration_file = calibration_file
        try:
            pipeline = ShapePipeline(calibration_from_value(calibration_file),
                                     config_from_values(values))
            tracker = tracker_from_values(values)
        except ShapeError as exc:
            raise BagError(f'reprocess: {exc}') from None
        report.parameters = values
        frame_id, fiber_frame_id = str(values['frame_id']), str(values['fiber_frame_id'])
        joints = read_joint_series(reader, bag)   # first pass: joint states are small
        report.joint_states = len(joints.names)
        replay = InsertionReplay(joints, tracker)
        topic = report.strain_topic = _strain_topic(reader.connections, strain_topic, bag)
        new_names = {name: _topic_name(namespace, name) for name in NEW_TOPICS}
        existing = {c.topic for c in reader.connections}
        clash = sorted(n for n in new_names.values() if n in existing and not only_new)
        if clash:
            raise BagError(f'{bag}: already has {clash}; choose another --namespace or '
                           '--only-new')
        custom = dict(meta.custom_data)
        custom.update({'ctsdr.reprocess.source_bag': str(bag.resolve()),
                       'ctsdr.reprocess.calibration_file': calibration_file or 'paper (shipped)',
                       'ctsdr.reprocess.calibration_sha256': file_sha256(
                           calibration_file or _shipped()),
                       'ctsdr.reprocess.parameters': '\n'.join(
                           f'{k}: {v!r}' for k, v in sorted(values.items())),
                       'ctsdr.reprocess.code_version': code_version()})
        writer = BagWriter(output, custom_data=custom, options=WriterOptions(flush_period_s=5.0))
        try:
            if not only_new:
                for conn in reader.connections:
                    writer.add_topic(conn.topic, conn.msgtype,
                                     list(getattr(conn.ext, 'offered_qos_profiles', []) or []))
            for name, msgtype in NEW_TOPICS.items():
                writer.add_topic(new_names[name], msgtype, [make_qos(reliable=True, depth=10)])
            wanted = None if not only_new else [topic]
            total = (sum(c.msgcount for c in reader.connections) if not only_new else
                     sum(c.msgcount for c in reader.connections if c.topic == topic))
            started = time.perf_counter()
            for msg in progress(iter_messages(reader, topics=wanted, where=str(bag)),
                                total=total, desc='reprocess', enabled=show_progress):
                if not only_new:
                    writer.write(msg.topic, msg.log_time_ns, msg.data)
                    report.copied += 1
                if msg.topic != topic:
                    continue
                report.frames += 1
                try:
                    frame = msg_to_frame(deserialize(msg.data, POINTCLOUD2))
                except Exception:  # noqa: BLE001 - bytes that are no PointCloud2, a broken
                    # contract (ShapeError): counted, as shape_node counts them
                    pipeline.count_refusal(MALFORMED)
                    report.refused[MALFORMED] = report.refused.get(MALFORMED, 0) + 1
                    continue
                replay.advance_to(msg.log_time_ns)
                # not `output`: that is the folder the cleanup below removes
                result = shape_frame(pipeline, tracker, frame, msg.log_time_ns,
                                     frame_id=frame_id, fiber_frame_id=fiber_frame_id)
                for name, data in result.messages.items():
                    writer.write(new_names[name], msg.log_time_ns, data)
                report.shapes += result.deployed is not None
                report.fiber_shapes += result.fiber is not None
                if result.refusal is not None:
                    key = result.refusal[0]
                    report.refused[key] = report.refused.get(key, 0) + 1
            report.seconds = time.perf_counter() - started
            writer.close()
        except BaseException:
            # A half-written output is no result: leave nothing behind (as import-odisi).
            writer.abandon()
            shutil.rmtree(output, ignore_errors=True)
            raise
    return report


def _shipped() -> Path:
    from ctsdr_shape.calibration import PAPER_CALIBRATION_FILE
    return PAPER_CALIBRATION_FILE
