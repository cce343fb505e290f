"""`ctsdr reprocess`: rerun shape reconstruction on recorded strain, as shape_node would live.

The per-frame work is shape_node's own: the same parameter table and
`config_from_values`/`calibration_from_value`, rclpy's `deserialize_message` then
`msg_to_frame`, `ShapePipeline.process`, `serialize_planar_path` for the Path, and the
tip and error messages built field by field as the node builds them and serialized by
rclpy as its publishers do. So the bytes written here are the bytes shape_node would
have published for the same frames and calibration (a test compares them).

Parameters come, later ones winning, from: shape_node's defaults; the shape_node
parameters the recorder stored in the bag (`ctsdr.parameters.shape_node`); a
`--params-file` (shape_node YAML); `--param name=value`. The calibration is
`--calibration` when given, else the `calibration_file` those parameters name (so a
bag recorded with a lab calibration reprocesses with it, not with the shipped one).
Needs the ROS message packages (for rclpy's serializer) but no DDS and no running node.
"""
from __future__ import annotations

import ast
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping

import yaml
from geometry_msgs.msg import PoseStamped
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Float64

from ctsdr_bag.errors import BagError
from ctsdr_bag.layout import make_qos, read_metadata
from ctsdr_bag.progress import progress
from ctsdr_bag.provenance import code_version, file_sha256
from ctsdr_bag.reading import iter_messages, open_bag
from ctsdr_bag.writer import BagWriter, WriterOptions
from ctsdr_shape.errors import ShapeError
from ctsdr_shape.path_cdr import heading_to_quaternion_z_w, serialize_planar_path
from ctsdr_shape.pipeline import ShapePipeline
from ctsdr_shape.reconstruction import FrameRefused
from ctsdr_shape.shape_node import PARAMETERS, calibration_from_value, config_from_values
from ctsdr_shape.strain_msg import msg_to_frame, set_stamp_ns

POINTCLOUD2 = 'sensor_msgs/msg/PointCloud2'
RECORDED_PARAMETERS_KEY = 'ctsdr.parameters.shape_node'
NEW_TOPICS = {'shape': 'nav_msgs/msg/Path', 'tip': 'geometry_msgs/msg/PoseStamped',
              'tip_error': 'std_msgs/msg/Float64', 'shape_error': 'std_msgs/msg/Float64'}


def default_values() -> dict[str, object]:
    return {name: default for name, default, _ in PARAMETERS}


def _typed(name: str, text: object, like: object) -> object:
    """A value from text, of the type shape_node declares for `name`."""
    if not isinstance(text, str):
        value = text
    elif isinstance(like, bool):
        if text.lower() not in ('true', 'false'):
            raise BagError(f'parameter {name}={text!r}: expected true or false')
        value = text.lower() == 'true'
    elif isinstance(like, str):
        value = text
    else:
        try:
            value = float(text) if isinstance(like, float) else int(text)
        except ValueError:
            raise BagError(f'parameter {name}={text!r}: expected {type(like).__name__}') from None
    if isinstance(like, float) and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if type(value) is not type(like):
        raise BagError(f'parameter {name}={value!r}: expected {type(like).__name__}')
    return value


def recorded_values(text: str) -> dict[str, object]:
    """The recorder's 'name: repr' lines -> values (unknown names are ignored)."""
    defaults = default_values()
    values: dict[str, object] = {}
    for line in text.splitlines():
        name, sep, value = line.partition(': ')
        if not sep or name not in defaults:
            continue
        try:
            values[name] = _typed(name, ast.literal_eval(value), defaults[name])
        except (ValueError, SyntaxError, BagError):
            continue
    return values


def params_file_values(path: str | Path) -> dict[str, object]:
    """shape_node's keys from a ROS parameter YAML (`<node>: ros__parameters: ...`)."""
    try:
        data = yaml.safe_load(Path(path).read_text(encoding='utf-8'))
    except OSError as exc:
        raise BagError(f'{path}: cannot read: {exc.strerror}') from None
    except yaml.YAMLError as exc:
        raise BagError(f'{path}: not YAML: {str(exc).splitlines()[0]}') from None
    defaults = default_values()
    found: dict[str, object] = {}
    if isinstance(data, dict):
        for node in data.values():
            params = node.get('ros__parameters') if isinstance(node, dict) else None
            if isinstance(params, dict):
                for name, value in params.items():
                    if name not in defaults:
                        raise BagError(f'{path}: {name!r} is not a shape_node parameter')
                    found[name] = _typed(name, value, defaults[name])
    if not found:
        raise BagError(f'{path}: no `<node>: ros__parameters:` mapping with shape_node keys')
    return found


def cli_values(items: list[str]) -> dict[str, object]:
    defaults = default_values()
    values: dict[str, object] = {}
    for item in items:
        name, sep, text = item.partition('=')
        if not sep:
            raise BagError(f'--param {item!r}: expected NAME=VALUE')
        if name not in defaults:
            raise BagError(f'--param {name!r}: not a shape_node parameter; expected one of '
                           f'{", ".join(sorted(defaults))}')
        values[name] = _typed(name, text, defaults[name])
    return values


@dataclass
class ShapeOutput:
    """What shape_node publishes for one frame, as serialized bytes per topic name."""

    messages: list[tuple[str, bytes]]


def shape_messages(pipeline: ShapePipeline, frame_id: str, raw_strain: bytes) -> ShapeOutput:
    """One strain message -> shape_node's outputs; raises FrameRefused/ShapeError like it."""
    frame = msg_to_frame(deserialize_message(raw_strain, PointCloud2))
    result = pipeline.process(frame)
    shape = result.shape
    out = [('shape', serialize_planar_path(stamp_ns=frame.stamp_ns, frame_id=frame_id,
                                           x_m=shape.x_m, y_m=shape.y_m,
                                           heading_rad=shape.heading_rad))]
    tip = PoseStamped()
    set_stamp_ns(tip.header.stamp, frame.stamp_ns)
    tip.header.frame_id = frame_id
    tip.pose.position.x, tip.pose.position.y = float(shape.x_m[-1]), float(shape.y_m[-1])
    qz, qw = heading_to_quaternion_z_w(shape.heading_rad[-1])
    tip.pose.orientation.z, tip.pose.orientation.w = float(qz), float(qw)
    out.append(('tip', serialize_message(tip)))
    if result.errors is not None:
        out.append(('tip_error', serialize_message(Float64(data=result.errors.tip_error_m))))
        out.append(('shape_error', serialize_message(Float64(data=result.errors.shape_error_m))))
    return ShapeOutput(out)


@dataclass
class ReprocessReport:
    frames: int = 0
    shapes: int = 0
    refused: dict[str, int] = field(default_factory=dict)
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
    strain = [c.topic for c in connections if c.msgtype == POINTCLOUD2
              and c.topic.rstrip('/').split('/')[-1] == 'strain']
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
        except ShapeError as exc:
            raise BagError(f'reprocess: {exc}') from None
        report.parameters = values
        frame_id = str(values['frame_id'])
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
                    shaped = shape_messages(pipeline, frame_id, msg.data)
                except FrameRefused as exc:
                    key = exc.reason.value
                    report.refused[key] = report.refused.get(key, 0) + 1
                    continue
                except Exception:  # noqa: BLE001 - bytes that are no PointCloud2 (rclpy's
                    # RMWError), a broken contract (ShapeError): counted, as shape_node does
                    report.refused['malformed_message'] = report.refused.get(
                        'malformed_message', 0) + 1
                    continue
                for name, data in shaped.messages:
                    writer.write(new_names[name], msg.log_time_ns, data)
                report.shapes += 1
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
