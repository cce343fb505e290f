"""Synthetic trial bags in the layout `ros2 bag record` writes, with known errors.

A bag holds what the live rig records: strain (sensor_msgs/PointCloud2, the strain
contract) from the mock's sensing model and joint_states (sensor_msgs/JointState) of a
stage that moves between insertion steps and rests at each, with the offered QoS
profiles rosbag2 stores and custom_data trial metadata. With `sensitivity` g and no
other effects the reconstructed arc has radius R / g exactly, so the errors are known.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Sequence

import numpy as np
from rosbags.interfaces import (Qos, QosDurability, QosHistory, QosLiveliness, QosReliability,
                                QosTime)
from rosbags.rosbag2 import StoragePlugin, Writer

from ctsdr_bag.trial_data import JOINT_STATE, POINTCLOUD2, TYPESTORE
from ctsdr_interrogator.mock_odisi import ModelConfig, build_model
from ctsdr_interrogator.sensing_model import Effects, SensingModel
from ctsdr_shape.strain import StrainFrame
from ctsdr_tools.strain_bag import frame_to_bag_msg

STRAIN_PERIOD_NS = 32_000_000       # 31.25 Hz
JOINT_PERIOD_NS = 20_000_000        # 50 Hz
T0_NS = 1_765_000_000_000_000_000


def qos(reliability: QosReliability, depth: int = 10) -> Qos:
    zero = QosTime(sec=0, nsec=0)
    return Qos(history=QosHistory.KEEP_LAST, depth=depth, reliability=reliability,
               durability=QosDurability.VOLATILE, deadline=zero, lifespan=zero,
               liveliness=QosLiveliness.AUTOMATIC, liveliness_lease_duration=zero,
               avoid_ros_namespace_conventions=False)


def model(radius_m: float, sensitivity: float = 1.0, noise_ue: float = 0.0,
          seed: int = 0, transition_m: float = 0.0) -> SensingModel:
    base = build_model(ModelConfig(ideal=True, tube_radius_m=radius_m, seed=seed))
    effects = Effects(sensitivity=sensitivity, transition_m=transition_m, noise_ue=noise_ue,
                      null_probability=0.0)
    return SensingModel(layout=base.layout, trajectory=base.trajectory,
                        calibration=base.calibration, effects=effects, geometry=base.geometry,
                        seed=seed)


def stage_profile(steps_m: Sequence[float], *, rest_s: float = 1.0,
                  speed_mps: float = 0.005) -> tuple[np.ndarray, np.ndarray]:
    """(t ns from start, insertion m) at 50 Hz: rest at 0, then move/rest per step."""
    times, positions = [], []
    t, q = 0, 0.0

    def rest(duration_s: float) -> None:
        nonlocal t
        for _ in range(int(duration_s * 1e9 / JOINT_PERIOD_NS)):
            times.append(t), positions.append(q)
            t += JOINT_PERIOD_NS

    rest(rest_s)
    for target in steps_m:
        while abs(target - q) > 1e-12:
            step = speed_mps * JOINT_PERIOD_NS * 1e-9
            q = target if abs(target - q) <= step else q + math.copysign(step, target - q)
            times.append(t), positions.append(q)
            t += JOINT_PERIOD_NS
        rest(rest_s)
    return np.asarray(times, dtype=np.int64), np.asarray(positions)


def write_trial_bag(path: Path, *, radius_m: float, steps_m: Sequence[float] = (0.01, 0.03, 0.05),
                    sensitivity: float = 1.0, noise_ue: float = 0.0, seed: int = 0,
                    storage: str = 'mcap', tube: str | None = 'R39', rest_s: float = 1.0,
                    trial_id: str = 'trial-1', extra_joint_nan_at_s: float | None = None,
                    transition_m: float = 0.0, rmw_padding: bool = False,
                    sensing: SensingModel | None = None, drill_rad_s: float = 0.0,
                    drill_at_rest: bool = False) -> Path:
    """Write one trial. The strain frame at t senses the insertion of the latest joint state.

    sensing: a model to measure with instead of the one built from the arguments (e.g. the
    drilling mode). drill_rad_s: the `ctsdr_drill` velocity while the stage moves (the
    paper's cycle: spin, insert, stop, record), also at rest with drill_at_rest.

    rmw_padding: store every message as `ros2 bag record` does with rmw_fastrtps: padded
    past its last field to a multiple of 8 bytes, with undefined (here 0xAA) bytes.
    """
    if sensing is None:
        sensing = model(radius_m, sensitivity, noise_ue, seed, transition_m)
    joint_t, joint_q = stage_profile(steps_m, rest_s=rest_s)
    # spinning from the first sample that moves to the one that arrives; still at rest
    moving = np.concatenate(([False], joint_q[1:] != joint_q[:-1]))
    joint_drill = np.where(moving | drill_at_rest, drill_rad_s, 0.0)
    plugin = StoragePlugin.MCAP if storage == 'mcap' else StoragePlugin.SQLITE3
    types = TYPESTORE.types
    with Writer(path, version=9, storage_plugin=plugin) as writer:
        if tube is not None:
            writer.set_custom_data('ctsdr.tube', tube)
            writer.set_custom_data('ctsdr.trial_id', trial_id)
        strain_conn = writer.add_connection('/strain', POINTCLOUD2, typestore=TYPESTORE,
                                            offered_qos_profiles=[qos(QosReliability.RELIABLE)])
        joint_conn = writer.add_connection(
            '/joint_states', JOINT_STATE, typestore=TYPESTORE,
            offered_qos_profiles=[qos(QosReliability.RELIABLE)])
        events: list[tuple[int, int, object]] = []
        for t, q, w in zip(joint_t, joint_q, joint_drill):
            position = q
            if extra_joint_nan_at_s is not None and abs(t * 1e-9 - extra_joint_nan_at_s) < 0.01:
                position = math.nan
            stamp = T0_NS + int(t)
            msg = types[JOINT_STATE](
                header=types['std_msgs/msg/Header'](
                    stamp=types['builtin_interfaces/msg/Time'](sec=stamp // 10**9,
                                                               nanosec=stamp % 10**9),
                    frame_id=''),
                name=['ctsdr_insertion', 'ctsdr_drill'],
                position=np.array([position, 0.0]), velocity=np.array([0.0, w]),
                effort=np.array([], dtype=np.float64))
            events.append((stamp, 0, msg))
        # strain 5 ms after its period starts, so it never ties with a joint state
        for t in range(5_000_000, int(joint_t[-1]), STRAIN_PERIOD_NS):
            latest = np.searchsorted(joint_t, t, side='right') - 1
            strain, quality = sensing.measure(float(joint_q[latest]),
                                              drill_rad_s=float(joint_drill[latest]),
                                              t_s=t * 1e-9)
            frame = StrainFrame.create(stamp_ns=T0_NS + t, frame_id='ctsdr_fiber_ch1',
                                       s_m=sensing.positions_m, strain_ue=strain,
                                       quality=quality)
            events.append((T0_NS + t, 1, frame_to_bag_msg(frame)))
        for stamp, kind, msg in sorted(events, key=lambda e: (e[0], e[1])):
            msgtype, conn = (JOINT_STATE, joint_conn) if kind == 0 else (POINTCLOUD2, strain_conn)
            raw = bytes(TYPESTORE.serialize_cdr(msg, msgtype))
            writer.write(conn, stamp, rmw_padded(raw) if rmw_padding else raw)
    return path


def rmw_padded(raw: bytes) -> bytes:
    """CDR as rmw_fastrtps serializes it: the payload padded to a multiple of 8 bytes."""
    return raw + b'\xaa' * ((-(len(raw) - 4)) % 8)


def arc_points(radius_m: float, arc_m: np.ndarray) -> np.ndarray:
    if math.isinf(radius_m):
        return np.stack([arc_m, np.zeros_like(arc_m)], axis=-1)
    theta = arc_m / radius_m
    return np.stack([radius_m * np.sin(theta), radius_m * (1 - np.cos(theta))], axis=-1)


def expected_errors(radius_m: float, sensitivity: float, deployed_m: float,
                    positions_m: np.ndarray, exit_s_m: float) -> tuple[float, float]:
    """Tip and mean shape error of an arc R / g against the arc R, at the pipeline's cell
    ends (midpoints between the deployed gauges, and the tip)."""
    s = positions_m[(positions_m >= exit_s_m - 1e-9) & (positions_m <= exit_s_m + deployed_m
                                                          + 1e-9)]
    arc = np.clip(s - exit_s_m, 0.0, deployed_m)
    ends = np.concatenate((0.5 * (arc[1:] + arc[:-1]), [deployed_m]))
    measured = arc_points(radius_m / sensitivity, ends)
    truth = arc_points(radius_m, ends)
    distances = np.hypot(*(measured - truth).T)
    return float(distances[-1]), float(distances.mean())
