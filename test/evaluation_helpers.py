"""Synthetic trial bags in the layout `ros2 bag record` writes, with known errors.

A bag holds what the live rig records: strain (sensor_msgs/PointCloud2, the strain
contract) from the mock's sensing model and joint_states (sensor_msgs/JointState) of a
stage that moves between insertion steps and rests at each, with the offered QoS
profiles rosbag2 stores and custom_data trial metadata. With `sensitivity` g and no
other effects the reconstructed arc has radius R / g exactly, so the errors are known.
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Sequence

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


def qos(reliability: QosReliability, depth: int = 10,
        durability: QosDurability = QosDurability.VOLATILE) -> Qos:
    zero = QosTime(sec=0, nsec=0)
    return Qos(history=QosHistory.KEEP_LAST, depth=depth, reliability=reliability,
               durability=durability, deadline=zero, lifespan=zero,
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
                    drill_at_rest: bool = False,
                    trial_events: Sequence[dict[str, Any]] | None = None,
                    joint_noise_m: float = 0.0, stamp_offset_ns: int = 0) -> Path:
    """Write one trial. The strain frame at t senses the insertion of the latest joint state.

    sensing: a model to measure with instead of the one built from the arguments (e.g. the
    drilling mode). drill_rad_s: the `ctsdr_drill` velocity while the stage moves (the
    paper's cycle: spin, insert, stop, record), also at rest with drill_at_rest.

    rmw_padding: store every message as `ros2 bag record` does with rmw_fastrtps: padded
    past its last field to a multiple of 8 bytes, with undefined (here 0xAA) bytes.

    trial_events: the trial runner's /trial_events (std_msgs/String JSON, reliable, transient
    local, depth 100), each logged at its 'log_ns' key (popped; see `runner_events`).
    joint_noise_m: encoder noise on the recorded insertion (uniform +-), not on what the
    strain senses. stamp_offset_ns: the interrogator's clock minus the PC's (strain header
    stamps; log times stay on the PC's clock).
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
        events_conn = None
        if trial_events is not None:
            latched = qos(QosReliability.RELIABLE, 100, QosDurability.TRANSIENT_LOCAL)
            events_conn = writer.add_connection('/trial_events', STRING, typestore=TYPESTORE,
                                                offered_qos_profiles=[latched])
            for event in trial_events:
                event = dict(event)
                log_ns = int(event.pop('log_ns'))
                events.append((log_ns, 2, types[STRING](data=json.dumps(event))))
        noise = np.random.default_rng(seed + 1).uniform(-joint_noise_m, joint_noise_m,
                                                        joint_q.size)
        for t, q, w, n in zip(joint_t, joint_q, joint_drill, noise):
            position = q + n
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
            frame = StrainFrame.create(stamp_ns=T0_NS + t + stamp_offset_ns,
                                       frame_id='ctsdr_fiber_ch1',
                                       s_m=sensing.positions_m, strain_ue=strain,
                                       quality=quality)
            events.append((T0_NS + t, 1, frame_to_bag_msg(frame)))
        for stamp, kind, msg in sorted(events, key=lambda e: (e[0], e[1])):
            msgtype, conn = {0: (JOINT_STATE, joint_conn), 1: (POINTCLOUD2, strain_conn),
                             2: (STRING, events_conn)}[kind]
            raw = bytes(TYPESTORE.serialize_cdr(msg, msgtype))
            writer.write(conn, stamp, rmw_padded(raw) if rmw_padding else raw)
    return path


STRING = 'std_msgs/msg/String'


def rest_windows(steps_m: Sequence[float], *, rest_s: float = 1.0, lead_s: float = 0.2,
                 tail_s: float = 0.1) -> list[tuple[float, int, int]]:
    """(insertion, window start ns, window end ns) per step of `stage_profile`, on the bag's
    clock: the rest at each step, less lead_s after arriving and tail_s before leaving."""
    joint_t, joint_q = stage_profile(steps_m, rest_s=rest_s)
    out, i = [], int(rest_s * 1e9 / JOINT_PERIOD_NS)        # past the first rest at 0
    for target in steps_m:
        while abs(joint_q[i] - target) > 1e-12:
            i += 1
        j = i
        while j + 1 < joint_q.size and joint_q[j + 1] == joint_q[i]:
            j += 1
        out.append((float(target), T0_NS + int(joint_t[i]) + int(lead_s * 1e9),
                    T0_NS + int(joint_t[j]) - int(tail_s * 1e9)))
        i = j + 1
    return out


def runner_events(steps_m: Sequence[float], *, rest_s: float = 1.0, trial_id: str = 'trial-1',
                  tube: str = 'R39', radius_m: float = 0.039, phantom: str = '',
                  drilled_radius_m: float | None = None, abort_after: int | None = None,
                  lead_s: float = 0.2, tail_s: float = 0.1) -> list[dict[str, Any]]:
    """What `ctsdr trial` publishes for the stage steps of `stage_profile` (contract:
    ctsdr_tools/trial.py), with a 'log_ns' each. abort_after=N: a supervisor trip after
    N snapshots, then trip and abort, no trial_end (as TrialRunner.run_trial does)."""
    base = {'trial_id': trial_id, 'protocol': 'test', 'tube': tube, 'repeat': 1}
    seq = iter(range(1, 1000))
    events: list[dict[str, Any]] = [{
        'event': 'trial_start', 'seq': next(seq), 'time': T0_NS * 1e-9, 'log_ns': T0_NS, **base,
        'time_scale': 1.0, 'phantom': phantom, 'radius_m': radius_m,
        'drilled_radius_m': drilled_radius_m}]
    windows = rest_windows(steps_m, rest_s=rest_s, lead_s=lead_s, tail_s=tail_s)
    for index, (q, start, end) in enumerate(windows):
        if abort_after is not None and index == abort_after:
            events.append({'event': 'trip', 'seq': next(seq), 'time': start * 1e-9,
                           'log_ns': start, **base, 'step': index,
                           'cause': 'tip_deviation'})
            events.append({'event': 'abort', 'seq': next(seq), 'time': start * 1e-9,
                           'log_ns': start + 1000, **base,
                           'reason': f'{trial_id}: supervisor tripped (tip_deviation) at step '
                           f'{index}'})
            return events
        events.append({'event': 'snapshot', 'seq': next(seq), 'time': end * 1e-9,
                       'log_ns': end + 1_000_000, **base, 'step': index, 'phase': 'insert',
                       'actuator': 'stage', 'arm_m': 0.015, 'stage_m': q,
                       'window_start_ns': start, 'window_end_ns': end,
                       'live': {'tip_error_m': None, 'shape_error_m': None, 'frames': 0}})
    events.append({'event': 'trial_end', 'seq': next(seq), 'time': windows[-1][2] * 1e-9,
                   'log_ns': windows[-1][2] + 2_000_000, **base, 'snapshots': len(windows)})
    return events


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
