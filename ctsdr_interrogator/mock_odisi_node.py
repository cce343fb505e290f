"""mock_odisi: the mock ODiSI server as a ROS 2 node (thin wrapper of mock_odisi.MockOdisi).

Its one ROS input is the insertion: sensor_msgs/JointState on `joint_states`,
joint `joint_name` (default `ctsdr_insertion`), position in metres, as the drive
node publishes it; subscribed best effort, so reliable and best-effort
publishers both match. Without a fresh joint state (`joint_states_timeout_s`) the
insertion comes from the `insertion_m` parameter, or from a scripted triangle
profile when `profile_period_s` > 0. The drill speed comes from the same joint_states,
joint `drill_joint_name` (default `ctsdr_drill`), velocity in rad/s (else the
`drill_speed_rad_s` parameter); it matters only in the drilling mode (`drilling: true`,
see sensing_model.Drilling), whose parameters can change at run time. Faults: the
`faults` parameter schedules `kind@N`; setting `inject_fault` to a kind applies it at the next measurement.
Without ROS: `python -m ctsdr_interrogator.mock_odisi`.

/diagnostics: WARN while no client is connected; the measurements sent (rate, count)
and the joint states heard, under the one FrameHealth rule: every joint state of the
last 5 s refused (wrong joint name, no or non-finite position) is an ERROR, because the
mock then silently ignores the drive.
"""
from __future__ import annotations

import dataclasses
import functools
import math
import sys
import threading
import time
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import JointState

from ctsdr_interrogator.errors import InterrogatorError
from ctsdr_interrogator.mock_odisi import Fault, MockConfig, MockOdisi, ScheduledFault
from ctsdr_interrogator.mock_sources import (DataSource, ExportSource, ModelConfig, ModelSource,
                                             build_model)
from ctsdr_interrogator.sensing_model import scripted_insertion_m
from ctsdr_shape.errors import ShapeError
from ctsdr_shape.health import FrameHealth, HealthReport, Level, worst
from ctsdr_shape.ros_node import SubscriptionServer, declare, diagnostic_status, run


class MockOdisiNode(Node):
    def __init__(self, **kwargs) -> None:
        super().__init__('mock_odisi', **kwargs)
        d = ModelConfig()
        p = functools.partial(declare, self)
        ro = functools.partial(declare, self, read_only=True)   # fixed once the node runs
        host = ro('host', '127.0.0.1', 'address to bind (loopback by default)')
        port = ro('port', 50000, 'TCP port to serve the stream on (0 = any free port)',
                  int_range=(0, 65535))
        model_cfg = ModelConfig(
            channel=ro('channel', d.channel, 'ODiSI channel 1..8', int_range=(1, 8)),
            rate_hz=ro('rate_hz', d.rate_hz, 'measurement rate [Hz]'),
            gauge_count=ro('gauge_count', d.gauge_count, 'gauges, 1..38500 (25800 = 16.8 m '
                           'ODiSI 6104 sensor)', int_range=(1, 38_500)),
            pitch_m=ro('gauge_pitch_m', d.pitch_m, 'gauge pitch [m]'),
            first_gauge_s_m=ro('first_gauge_s_m', d.first_gauge_s_m, 'position of gauge 0 '
                               '[m]'),
            lead_in_m=ro('lead_in_m', d.lead_in_m, 'fiber from connector to CT-SDR entry [m]'),
            tip_s_m=ro('tip_s_m', d.tip_s_m, 'fiber position of the instrument tip [m]'),
            exit_s_at_zero_m=ro('exit_s_at_zero_m', d.exit_s_at_zero_m, 'fiber position of '
                                'the steel guide tube exit at zero stage insertion [m]'),
            travel_m=ro('travel_m', d.travel_m, 'stage travel: how far the NiTi tube leaves '
                        'the guide [m]'),
            straight_m=ro('straight_m', d.straight_m, 'straight run of the J-trajectory [m]: '
                          'the guide, behind its exit'),
            tube_radius_m=p('tube_radius_m', d.tube_radius_m, 'NiTi tube radius [m] (R39 '
                            '0.039, R50 0.050, R117 0.117; 0 = straight); settable: the '
                            'mounted tube changes'),
            bend_sign=ro('bend_sign', d.bend_sign, '+1 bends toward +y, -1 toward -y'),
            calibration_file=ro('calibration_file', '', 'calibration YAML; empty = paper'),
            ideal=ro('ideal', False, 'switch all paper effects and noise off'),
            sensitivity=ro('sensitivity', d.sensitivity, 'measured/true curvature (loose fit)'),
            transition_m=ro('transition_m', d.transition_m, 'length of the linear strain ramp '
                            'at a curvature step [m]'),
            noise_ue=ro('noise_ue', d.noise_ue, 'strain noise, standard deviation [ue]'),
            null_probability=ro('null_probability', d.null_probability, 'chance a gauge reads '
                                'null per measurement'),
            seed=ro('seed', d.seed, 'noise seed'),
            drilling=p('drilling', d.drilling, 'drilling mode: drilled path past the phantom '
                       'entry, vibration and tissue noise while the drill spins'),
            phantom_entry_m=p('phantom_entry_m', d.phantom_entry_m, 'stage insertion at '
                              'which the tip enters the phantom [m]; 0 = before the stage '
                              'moves (the paper)'),
            drilled_radius_m=p('drilled_radius_m', d.drilled_radius_m, 'radius of the '
                               "drilled path [m]; < 0 = the paper's for the tube (R117->R121, "
                               'R50->R53, R39->R46, straight->straight); 0 = straight'),
            vibration_ue=p('vibration_ue', d.vibration_ue, 'vibration amplitude at 320 rpm '
                           '[ue], at the rotation frequency, scaled with the speed'),
            tissue_noise_ue=p('tissue_noise_ue', d.tissue_noise_ue, 'tool-tissue noise SD '
                              'on the gauges in bone while spinning [ue]'),
            drill_spin_threshold_rad_s=p('drill_spin_threshold_rad_s',
                                         d.drill_spin_threshold_rad_s, 'the drill spins '
                                         'above this |speed| [rad/s]'))
        self._joint_name = ro('joint_name', 'ctsdr_insertion', 'insertion joint in '
                              'joint_states')
        self._drill_joint_name = ro('drill_joint_name', 'ctsdr_drill', 'drill joint in '
                                    'joint_states (velocity, rad/s)')
        self._drill_fixed_rad_s = p('drill_speed_rad_s', 0.0, 'drill speed without '
                                    'joint_states [rad/s]')
        self._joint_timeout_s = ro('joint_states_timeout_s', 1.0, 'joint state older than '
                                   'this is ignored [s]')
        self._insertion_m = p('insertion_m', model_cfg.travel_m,
                              'insertion without joint_states [m]; default full travel')
        self._profile_period_s = p('profile_period_s', 0.0, '> 0: scripted triangle insertion '
                                   'with this period [s] when no joint_states')
        faults = ro('faults', [''], 'scheduled faults kind@N; kinds: '
                    + ', '.join(f.value for f in Fault))
        p('inject_fault', '', 'set to a fault kind to apply it at the next measurement')
        sequence_start = ro('sequence_start', -1, '-1: sequence = periods since the epoch')
        decimals = ro('decimals', 2, 'strain decimals on the wire; -1 = full precision')
        export_file = ro('export_file', '', 'stream this ODiSI export (.tsv) instead of the '
                         'model')
        replay_speed = ro('replay_speed', 1.0, 'export replay rate / file rate')
        diagnostics_period_s = ro('diagnostics_period_s', 1.0, '/diagnostics period [s]',
                                  float_range=(0.05, 60.0))

        self._lock = threading.Lock()
        self._joint: tuple[float, float] | None = None  # (position m, monotonic s)
        self._drill: tuple[float, float] | None = None  # (velocity rad/s, monotonic s)
        self._full_m = model_cfg.travel_m
        self._model_cfg = model_cfg
        self._model = None
        if export_file:
            source: DataSource = ExportSource.from_file(export_file, speed=replay_speed)
        else:
            self._model = build_model(model_cfg)
            source = ModelSource(self._model, channel=model_cfg.channel,
                                 rate_hz=model_cfg.rate_hz, insertion_m=self._insertion,
                                 drill_rad_s=self._drill_speed)
        config = MockConfig(host=host, port=port, sequence_start=sequence_start,
                            decimals=None if decimals < 0 else decimals,
                            faults=tuple(ScheduledFault.parse(f) for f in faults or () if f))
        # Stale after 1 s: a client that connects and never reads fills the TCP window and
        # stalls the stream; that is not OK, though a client is connected.
        self._sent_health = FrameHealth(what='measurements sent', stale_timeout_s=1.0)
        self._joint_health = FrameHealth(what='joint states', stale_timeout_s=None)
        self._pending: dict[str, Any] = {}
        self.mock = MockOdisi(source, config, on_sent=self._on_sent).start()
        # best effort matches reliable and best-effort publishers alike; a stale joint
        # state times out anyway (joint_states_timeout_s)
        # (on a thread of its own, SubscriptionServer: on the executor the 50 Hz joint
        # states were half of the mock's CPU)
        self._served = SubscriptionServer(self, name='mock_odisi-inputs')
        self._served.add(JointState, 'joint_states', self._on_joint_states,
                         qos_profile_sensor_data, raw=False)
        # ros2/demos set_parameters_callback: validate the whole set, then apply it
        self.add_on_set_parameters_callback(self._validate_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)
        self._diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self._served.every(diagnostics_period_s, self._publish_diagnostics)
        self._served.start()
        self._endpoint = f'{host}:{self.mock.port}'
        self.get_logger().info(f'mock ODiSI listening on {self._endpoint}')

    def _on_sent(self, doc: dict) -> None:
        if doc.get('message type') == 'measurement':
            self._sent_health.accepted()

    def _on_joint_states(self, msg: JointState) -> None:
        if self._drill_joint_name in msg.name:
            j = msg.name.index(self._drill_joint_name)
            if j < len(msg.velocity) and math.isfinite(msg.velocity[j]):
                with self._lock:
                    self._drill = (float(msg.velocity[j]), time.monotonic())
        if self._joint_name not in msg.name:
            self._joint_health.refused('no_joint', f'{self._joint_name!r} not in '
                                       f'{list(msg.name)[:4]}')
            return
        i = msg.name.index(self._joint_name)
        if i >= len(msg.position) or not math.isfinite(msg.position[i]):
            self._joint_health.refused('bad_position', f'{self._joint_name} has no finite '
                                       'position')
            return
        with self._lock:
            self._joint = (float(msg.position[i]), time.monotonic())
        self._joint_health.accepted()

    def _insertion(self, t_s: float) -> float:
        with self._lock:
            joint = self._joint
            fixed, period = self._insertion_m, self._profile_period_s
        if joint is not None and time.monotonic() - joint[1] <= self._joint_timeout_s:
            return joint[0]
        if period > 0.0:
            return scripted_insertion_m(t_s, full_m=self._full_m, period_s=period)
        return fixed

    def _drill_speed(self, t_s: float) -> float:
        with self._lock:
            drill, fixed = self._drill, self._drill_fixed_rad_s
        if drill is not None and time.monotonic() - drill[1] <= self._joint_timeout_s:
            return drill[0]
        return fixed

    def _validate_parameters(self, params) -> SetParametersResult:
        """Phase 1: check the whole set and change nothing."""
        pending: dict[str, Any] = {}
        drilling_fields = {f.name for f in dataclasses.fields(ModelConfig)} & {
            'drilling', 'phantom_entry_m', 'drilled_radius_m', 'vibration_ue',
            'tissue_noise_ue', 'drill_spin_threshold_rad_s'}
        changes = {p.name: p.value for p in params
                   if p.name in drilling_fields or p.name == 'tube_radius_m'}
        if changes:
            try:
                candidate = dataclasses.replace(self._model_cfg, **changes)
                pending['drilling_mode'] = (candidate, candidate.drilling_mode)
                if 'tube_radius_m' in changes and self._model is not None:
                    # another tube: a model of its own, built here so a bad value is refused
                    pending['model'] = build_model(candidate)
            except (InterrogatorError, ShapeError, TypeError, ValueError) as exc:
                self._pending = {}
                return SetParametersResult(successful=False, reason=str(exc))
        for param in params:
            if param.name == 'inject_fault' and param.value:
                try:
                    pending['inject_fault'] = Fault(param.value)
                except ValueError:
                    self._pending = {}
                    return SetParametersResult(successful=False, reason=(
                        f'inject_fault {param.value!r}: expected one of '
                        f'{[f.value for f in Fault]}'))
            elif param.name in ('insertion_m', 'profile_period_s', 'drill_speed_rad_s'):
                value = float(param.value)
                if not math.isfinite(value) or (param.name == 'profile_period_s'
                                                and value < 0.0):
                    self._pending = {}
                    return SetParametersResult(successful=False, reason=(
                        f'{param.name} = {value}: expected a finite number'
                        + (' >= 0' if param.name == 'profile_period_s' else '')))
                pending[param.name] = value
        self._pending = pending
        return SetParametersResult(successful=True)

    def _apply_parameters(self, params) -> None:
        """Phase 2: the set was accepted; apply what phase 1 checked."""
        pending, self._pending = self._pending, {}
        with self._lock:
            self._insertion_m = pending.get('insertion_m', self._insertion_m)
            self._profile_period_s = pending.get('profile_period_s', self._profile_period_s)
            self._drill_fixed_rad_s = pending.get('drill_speed_rad_s',
                                                  self._drill_fixed_rad_s)
        if 'model' in pending:
            # one reference swap: the streaming thread's next measurement uses the new tube
            self._model = pending['model']
            assert isinstance(self.mock.source, ModelSource)
            self.mock.source.model = self._model
        if 'drilling_mode' in pending:
            self._model_cfg, mode = pending['drilling_mode']
            if self._model is not None:   # an export replay has no model to drill with
                self._model.drilling = mode
        fault = pending.get('inject_fault')
        if fault is not None:
            self.mock.inject(fault)

    def _publish_diagnostics(self) -> None:
        stats = self.mock.stats
        sent = self._sent_health.report()
        joints = self._joint_health.report()
        with self._lock:
            joint = self._joint
        fresh = joint is not None and time.monotonic() - joint[1] <= self._joint_timeout_s
        source = ('joint_states' if fresh
                  else 'profile' if self._profile_period_s > 0.0 else 'parameter')
        if stats.connected and sent.level > Level.OK:
            level = Level.WARN
            message = (f'client connected but {sent.message}: it is not reading (TCP '
                       'backpressure), or the source has ended')
        elif stats.connected:
            level, message = Level.OK, f'streaming at {float(sent.values["rate [Hz]"]):.1f} Hz'
        else:
            level, message = Level.WARN, 'no client connected'
        if joints.level > Level.OK:
            message = f'{message}; {joints.message}'
        values: dict[str, object] = {
            'endpoint': self._endpoint, 'client connected': stats.connected,
            'clients': stats.clients, 'measurements sent': stats.measurements_sent,
            'faults done': ', '.join(stats.faults_done) or 'none',
            'insertion source': source,
            'insertion [m]': f'{self._insertion(0.0):.6f}' if source != 'profile' else 'profile',
            'drill speed [rad/s]': f'{self._drill_speed(0.0):.3f}',
            'drilling': self._describe_drilling(),
        }
        values.update({f'joint states {k}': v for k, v in joints.values.items()})
        report = HealthReport(worst(level, joints.level), message, sent.values)
        array = DiagnosticArray(status=[diagnostic_status(
            report, name=f'{self.get_name()}: mock ODiSI',
            hardware_id=f'mock {self.mock.config.instrument.product} s/n '
                        f'{self.mock.config.instrument.serial_number}', values=values)])
        array.header.stamp = self.get_clock().now().to_msg()
        self._diag_pub.publish(array)

    def _describe_drilling(self) -> str:
        mode = None if self._model is None else self._model.drilling
        if mode is None:
            return 'off'
        radius = 'straight' if math.isinf(mode.drilled_radius_m) \
            else f'R{mode.drilled_radius_m * 1e3:.0f}'
        return f'on: drilled {radius}, phantom entry at {mode.entry_m * 1e3:.1f} mm'

    def destroy_node(self) -> None:
        self._served.stop()
        self.mock.stop()
        super().destroy_node()


def main(args=None) -> int:
    # ShapeError: a bad calibration_file, told in one line like any configuration error
    return run(MockOdisiNode, 'mock_odisi', (InterrogatorError, ShapeError, OSError), args)


if __name__ == '__main__':
    sys.exit(main())
