"""mock_odisi: the mock ODiSI server as a ROS 2 node (thin wrapper of mock_odisi.MockOdisi).

Its one ROS input is the insertion: sensor_msgs/JointState on `joint_states`,
joint `joint_name` (default `ctsdr_insertion`), position in metres, as the drive
node publishes it; subscribed best effort, so reliable and best-effort
publishers both match. Without a fresh joint state (`joint_states_timeout_s`) the
insertion comes from the `insertion_m` parameter, or from a scripted triangle
profile when `profile_period_s` > 0. Faults: the `faults` parameter schedules
`kind@N`; setting `inject_fault` to a kind applies it at the next measurement.
Without ROS: `python -m ctsdr_interrogator.mock_odisi`.
"""
from __future__ import annotations

import functools
import math
import sys
import threading
import time

from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import JointState

from ctsdr_interrogator.errors import InterrogatorError
from ctsdr_interrogator.mock_odisi import (DataSource, Fault, MockConfig, MockOdisi, ModelConfig,
                                          ModelSource, ScheduledFault, build_model)
from ctsdr_shape.ros_node import declare, run
from ctsdr_interrogator.sensing_model import scripted_insertion_m


class MockOdisiNode(Node):
    def __init__(self, **kwargs) -> None:
        super().__init__('mock_odisi', **kwargs)
        d = ModelConfig()
        p = functools.partial(declare, self)
        host = p('host', '127.0.0.1', 'address to bind (loopback by default)', True)
        port = p('port', 50000, 'TCP port to serve the stream on (0 = any free port)', True,
                 int_range=(0, 65535))
        model_cfg = ModelConfig(
            channel=p('channel', d.channel, 'ODiSI channel 1..8', True, int_range=(1, 8)),
            rate_hz=p('rate_hz', d.rate_hz, 'measurement rate [Hz]', True),
            gauge_count=p('gauge_count', d.gauge_count, 'gauges, 1..38500 (25800 = 16.8 m '
                          'ODiSI 6104 sensor)', True, int_range=(1, 38_500)),
            pitch_m=p('gauge_pitch_m', d.pitch_m, 'gauge pitch [m]', True),
            first_gauge_s_m=p('first_gauge_s_m', d.first_gauge_s_m, 'position of gauge 0 '
                              '[m]', True),
            lead_in_m=p('lead_in_m', d.lead_in_m, 'fiber from connector to CT-SDR entry [m]',
                        True),
            tip_s_m=p('tip_s_m', d.tip_s_m, 'fiber position of the instrument tip [m]', True),
            exit_s_at_zero_m=p('exit_s_at_zero_m', d.exit_s_at_zero_m, 'fiber position of the '
                               'steel guide tube exit at zero stage insertion [m]', True),
            travel_m=p('travel_m', d.travel_m, 'stage travel: how far the NiTi tube leaves '
                       'the guide [m]', True),
            straight_m=p('straight_m', d.straight_m, 'straight run of the J-trajectory [m]: '
                         'the guide, behind its exit', True),
            tube_radius_m=p('tube_radius_m', d.tube_radius_m, 'NiTi tube radius [m] (R39 '
                            '0.039, R50 0.050, R117 0.117; 0 = straight)', True),
            bend_sign=p('bend_sign', d.bend_sign, '+1 bends toward +y, -1 toward -y', True),
            calibration_file=p('calibration_file', '', 'calibration YAML; empty = paper', True),
            ideal=p('ideal', False, 'switch all paper effects and noise off', True),
            sensitivity=p('sensitivity', d.sensitivity, 'measured/true curvature (loose fit)',
                          True),
            transition_m=p('transition_m', d.transition_m, 'length of the linear strain ramp '
                           'at a curvature step [m]', True),
            noise_ue=p('noise_ue', d.noise_ue, 'strain noise, standard deviation [ue]', True),
            null_probability=p('null_probability', d.null_probability, 'chance a gauge reads '
                               'null per measurement', True),
            seed=p('seed', d.seed, 'noise seed', True))
        self._joint_name = p('joint_name', 'ctsdr_insertion', 'insertion joint in '
                             'joint_states', True)
        self._joint_timeout_s = p('joint_states_timeout_s', 1.0, 'joint state older than '
                                  'this is ignored [s]', True)
        self._insertion_m = p('insertion_m', model_cfg.travel_m,
                              'insertion without joint_states [m]; default full travel')
        self._profile_period_s = p('profile_period_s', 0.0, '> 0: scripted triangle insertion '
                                   'with this period [s] when no joint_states')
        faults = p('faults', [''], 'scheduled faults kind@N; kinds: '
                   + ', '.join(f.value for f in Fault), True)
        p('inject_fault', '', 'set to a fault kind to apply it at the next measurement')
        sequence_start = p('sequence_start', -1, '-1: sequence = periods since the epoch', True)
        decimals = p('decimals', 2, 'strain decimals on the wire; -1 = full precision', True)
        export_file = p('export_file', '', 'stream this ODiSI export (.tsv) instead of the '
                        'model', True)
        replay_speed = p('replay_speed', 1.0, 'export replay rate / file rate', True)

        self._lock = threading.Lock()
        self._joint: tuple[float, float] | None = None  # (position m, monotonic s)
        self._full_m = model_cfg.travel_m
        if export_file:
            from ctsdr_interrogator.export_replay import ExportSource
            source: DataSource = ExportSource.from_file(export_file, speed=replay_speed)
        else:
            source = ModelSource(build_model(model_cfg), channel=model_cfg.channel,
                                 rate_hz=model_cfg.rate_hz, insertion_m=self._insertion)
        config = MockConfig(host=host, port=port, sequence_start=sequence_start,
                            decimals=None if decimals < 0 else decimals,
                            faults=tuple(ScheduledFault.parse(f) for f in faults if f))
        self.mock = MockOdisi(source, config).start()
        # best effort matches reliable and best-effort publishers alike; a stale joint
        # state times out anyway (joint_states_timeout_s)
        self.create_subscription(JointState, 'joint_states', self._on_joint_states,
                                 qos_profile_sensor_data)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.get_logger().info(f'mock ODiSI listening on {host}:{self.mock.port}')

    def _on_joint_states(self, msg: JointState) -> None:
        if self._joint_name in msg.name:
            i = msg.name.index(self._joint_name)
            if i < len(msg.position) and math.isfinite(msg.position[i]):
                with self._lock:
                    self._joint = (float(msg.position[i]), time.monotonic())

    def _insertion(self, t_s: float) -> float:
        with self._lock:
            joint = self._joint
            fixed, period = self._insertion_m, self._profile_period_s
        if joint is not None and time.monotonic() - joint[1] <= self._joint_timeout_s:
            return joint[0]
        if period > 0.0:
            return scripted_insertion_m(t_s, full_m=self._full_m, period_s=period)
        return fixed

    def _on_set_parameters(self, params) -> SetParametersResult:
        for param in params:
            if param.name == 'inject_fault' and param.value:
                try:
                    self.mock.inject(Fault(param.value))
                except ValueError:
                    return SetParametersResult(successful=False, reason=(
                        f'inject_fault {param.value!r}: expected one of '
                        f'{[f.value for f in Fault]}'))
            elif param.name == 'insertion_m':
                with self._lock:
                    self._insertion_m = float(param.value)
            elif param.name == 'profile_period_s':
                with self._lock:
                    self._profile_period_s = float(param.value)
        return SetParametersResult(successful=True)

    def destroy_node(self) -> None:
        self.mock.stop()
        super().destroy_node()


def main(args=None) -> int:
    return run(MockOdisiNode, 'mock_odisi', (InterrogatorError, OSError), args)


if __name__ == '__main__':
    sys.exit(main())
