"""drive_node: the insertion stage and the drill as ROS 2 interfaces in SI units.

A thin node over `link.DriveLink`. Explicit states (`NodeState`): DISCONNECTED ->
CONNECTED -> (link lost) FAULT -> reconnect -> CONNECTED; SHUTDOWN at the end. A
supervisor thread owns connecting, heartbeats and reconnecting, so no blocking call
ever sits in the executor for long. Joint states are published only from fresh
device status while the link is up; on a lost link nothing is published and
/diagnostics says why. After a reconnect nothing is resent: the device boots locked,
and the node waits to be told. On shutdown, SIGINT/SIGTERM or an unhandled error
the drill and the stage are stopped first.
"""
from __future__ import annotations

import enum
import math
import statistics
import threading
import time
from typing import Callable

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import FloatingPointRange, ParameterDescriptor, SetParametersResult
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.publisher import Publisher
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, String
from std_srvs.srv import SetBool, Trigger

from ctsdr_drive import protocol as P
from ctsdr_drive.link import DriveLink
from ctsdr_drive.protocol import DriveError
from ctsdr_shape.ros_node import run

RPM_PER_RAD_S = 60.0 / (2.0 * math.pi)


class NodeState(enum.Enum):
    DISCONNECTED = 'DISCONNECTED'
    CONNECTED = 'CONNECTED'
    FAULT = 'FAULT'
    SHUTDOWN = 'SHUTDOWN'


class DriveNode(Node):
    def __init__(self, **kwargs: object) -> None:
        super().__init__('drive_node', **kwargs)
        self._declare_parameters()
        self._check_link_timing()
        gp = self.get_parameter
        self.port: str = gp('port').value
        self._joint_names = [gp('insertion_joint').value, gp('drill_joint').value]
        self._state = NodeState.DISCONNECTED
        self._state_lock = threading.Lock()
        self._last_error = ''
        self._rejected = 0
        self._connects = 0
        self._drill_angle = 0.0
        self._last_status_t = math.nan
        self._published = 0
        self._rate_mark = (time.monotonic(), 0)
        self._device_status: P.Status | None = None
        self._banner: P.Banner | None = None
        self._stop_event = threading.Event()
        self.link: DriveLink | None = None

        reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self._joint_pub = self.create_publisher(JointState, 'joint_states', reliable)
        self._diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self._state_pub = self.create_publisher(String, '~/state', reliable)
        # Raw device lines (checksums included) so a bag can be re-parsed; loss is acceptable.
        self._raw_pub = self.create_publisher(String, '~/raw_rx', qos_profile_sensor_data)
        self.create_subscription(JointState, '~/joint_command', self._on_joint_command, reliable)
        self.create_subscription(Float64, '~/insertion_position_cmd', self._on_position_cmd, reliable)
        for name, srv_type, handler in (
                ('~/stop', Trigger, self._srv_stop), ('~/estop', Trigger, self._srv_estop),
                ('~/reset', Trigger, self._srv_reset), ('~/home', Trigger, self._srv_home),
                ('~/zero', Trigger, self._srv_zero), ('~/step_forward', Trigger, self._srv_step_forward),
                ('~/step_backward', Trigger, self._srv_step_backward), ('~/drill', SetBool, self._srv_drill),
                ('~/hold', SetBool, self._srv_hold)):
            self.create_service(srv_type, name, handler)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.create_timer(1.0 / gp('status_rate_hz').value, self._poll_status)
        self.create_timer(1.0, self._publish_diagnostics)
        self._supervisor = threading.Thread(target=self._supervise, name='drive_supervisor', daemon=True)
        self._supervisor.start()

    # --- parameters --------------------------------------------------------------------------------
    def _declare_parameters(self) -> None:
        def d(name: str, default: str | int | float | bool, description: str, *, read_only: bool = False,
              lo: float | None = None, hi: float | None = None) -> None:
            desc = ParameterDescriptor(description=description, read_only=read_only)
            if lo is not None:
                desc.floating_point_range = [FloatingPointRange(from_value=lo, to_value=hi)]
            self.declare_parameter(name, default, desc)

        d('port', '/dev/ttyUSB0', 'serial device of the drive Arduino', read_only=True)
        d('baud', P.BAUD_RATE, 'serial baud rate', read_only=True)
        d('reply_timeout_s', 0.1, 'time to wait for one reply before a retry, s (heartbeat '
          'period + this must stay below watchdog_ms)', read_only=True,
          lo=0.01, hi=5.0)
        d('retries', 3, 'retries of one frame before the link counts as lost', read_only=True)
        d('heartbeat_period_s', 0.1, 'heartbeat period, s (well below watchdog_ms)', read_only=True,
          lo=0.01, hi=2.0)
        d('watchdog_ms', P.WATCHDOG_DEFAULT_MS, 'device comm watchdog, ms', read_only=True)
        d('status_rate_hz', 50.0, 'status poll and joint_states rate, Hz', read_only=True, lo=1.0, hi=100.0)
        d('reconnect_period_s', 1.0, 'time between reconnect attempts, s', read_only=True, lo=0.1, hi=60.0)
        d('insertion_joint', 'ctsdr_insertion', 'joint name of the insertion stage (m)', read_only=True)
        d('drill_joint', 'ctsdr_drill', 'joint name of the drill (rad, rad/s)', read_only=True)
        d('lock_joystick', True, 'lock the joystick out while the node drives', read_only=True)
        d('soft_limit_min_m', 0.0, 'lowest insertion the node accepts, m', lo=0.0, hi=0.08)
        d('soft_limit_max_m', 0.065, 'highest insertion the node accepts, m', lo=0.0, hi=0.08)
        vmin = P.MIN_SPEED_SPS / (P.STEPS_PER_MM * 1000.0)   # the device's slowest speed, m/s
        d('max_speed_mps', 0.005, 'fastest insertion speed accepted, m/s', lo=vmin, hi=0.01)
        d('insertion_speed_mps', 0.0015, 'default insertion speed, m/s (paper: 1.5 mm/s)', lo=vmin, hi=0.01)
        d('accel_mps2', 0.01, 'insertion acceleration, m/s^2', lo=0.0005, hi=0.1)
        d('homing_speed_mps', 0.002, 'homing speed, m/s', lo=0.0005, hi=0.01)
        d('step_m', 0.010, 'travel of step_forward / step_backward, m (paper: 10 mm)', lo=0.0, hi=0.08)
        d('drill_speed_rad_s', 320.0 / RPM_PER_RAD_S, 'drill speed of ~/drill true, rad/s (320 rpm)',
          lo=0.0, hi=P.MAX_RPM / RPM_PER_RAD_S)
        d('max_drill_speed_rad_s', 400.0 / RPM_PER_RAD_S, 'fastest drill speed accepted, rad/s',
          lo=0.0, hi=P.MAX_RPM / RPM_PER_RAD_S)
        d('drill_accel_rad_s2', 640.0 / RPM_PER_RAD_S, 'drill ramp, rad/s^2 (320 rpm in 0.5 s)',
          lo=0.1, hi=P.MAX_RPM_RAMP / RPM_PER_RAD_S)

    def _check_link_timing(self) -> None:
        """Refuse a configuration in which one lost frame would trip the device watchdog.

        A heartbeat whose frame is lost is sent again after `reply_timeout_s`, so the device
        hears the host at most `heartbeat_period_s + reply_timeout_s` apart. If that is not
        below the watchdog time, one lost frame mid-move aborts the trial (safely, but for
        no reason).
        """
        heartbeat_s, reply_s = self._p('heartbeat_period_s'), self._p('reply_timeout_s')
        watchdog_ms = int(self.get_parameter('watchdog_ms').value)
        if not P.WATCHDOG_MIN_MS <= watchdog_ms <= P.WATCHDOG_MAX_MS:
            raise DriveError(f'watchdog_ms = {watchdog_ms}: expected {P.WATCHDOG_MIN_MS}..'
                             f'{P.WATCHDOG_MAX_MS} (the device refuses other values)')
        if heartbeat_s + reply_s >= watchdog_ms / 1000.0:
            raise DriveError(
                f'heartbeat_period_s {heartbeat_s} + reply_timeout_s {reply_s} = '
                f'{heartbeat_s + reply_s:.3f} s must be below watchdog_ms {watchdog_ms} ms: a '
                'single lost frame would otherwise trip the device watchdog mid-move')

    def _on_set_parameters(self, params: list[Parameter]) -> SetParametersResult:
        values = {p.name: p.value for p in params}
        lo = values.get('soft_limit_min_m', self.get_parameter('soft_limit_min_m').value)
        hi = values.get('soft_limit_max_m', self.get_parameter('soft_limit_max_m').value)
        if lo > hi:
            return SetParametersResult(successful=False,
                                       reason=f'soft_limit_min_m {lo} > soft_limit_max_m {hi}')
        if ('soft_limit_min_m' in values or 'soft_limit_max_m' in values) and self.link is not None \
                and self._state is NodeState.CONNECTED:
            try:                            # the firmware checks the same limits again
                self.link.command('LIM', *self._limits_to_steps(lo, hi))
            except DriveError as exc:
                return SetParametersResult(successful=False, reason=f'device refused the limits: {exc}')
        return SetParametersResult(successful=True)

    def _p(self, name: str) -> float:
        return float(self.get_parameter(name).value)

    # --- state ---------------------------------------------------------------------------------
    @property
    def state(self) -> NodeState:
        return self._state

    def _set_state(self, state: NodeState, reason: str = '') -> None:
        with self._state_lock:
            if state is not NodeState.CONNECTED:
                self._device_status = None      # whatever it said is no longer known to hold
            if state is self._state:
                return
            self._state = state
        if reason:
            self._last_error = reason
        text = f'{state.value}{": " + reason if reason else ""}'
        if state is NodeState.FAULT:
            self.get_logger().error(text)
        else:
            self.get_logger().info(text)
        self._safe_publish(self._state_pub, String(data=state.value))
        self._publish_diagnostics()

    def _safe_publish(self, pub: Publisher, msg: object) -> None:
        # Called from the link's threads too; after SIGTERM the context may already be gone.
        try:
            pub.publish(msg)
        except Exception:  # noqa: BLE001 - rclpy raises several types once shut down
            pass

    def _on_lost(self, reason: str) -> None:
        self._set_state(NodeState.FAULT, f'link lost: {reason}')

    # --- supervisor thread: connect, heartbeat, reconnect ---------------------------------------------
    def _connect(self) -> None:
        link = DriveLink(self.port, baud=self.get_parameter('baud').value,
                         reply_timeout_s=self._p('reply_timeout_s'), retries=self.get_parameter('retries').value,
                         on_status=self._on_status, on_event=self._on_event, on_lost=self._on_lost,
                         on_raw=self._on_raw)
        link.open()
        try:
            self._banner = link.handshake()
            # Safe state before anything else: after a lost link the host has lost track of
            # what the device did meanwhile (the handshake itself fed its watchdog).
            link.command('DSTOP')
            link.command('STOP')
            link.command('WDT', int(self.get_parameter('watchdog_ms').value))
            link.command('JOYLOCK', int(bool(self.get_parameter('lock_joystick').value)))
            try:
                link.command('LIM', *self._soft_limits_steps())
            except DriveError as exc:       # busy (the joystick moves it) or out of travel
                self.get_logger().warning(f'soft limits not sent: {exc}')
        except DriveError:
            link.close()
            raise
        if self._stop_event.is_set():
            # close() gave up waiting for this connect: nobody would heartbeat or close it
            link.close()
            return
        self.link = link
        self._connects += 1
        self._set_state(NodeState.CONNECTED)

    def _supervise(self) -> None:
        period = self._p('heartbeat_period_s')
        while not self._stop_event.is_set():
            try:
                self._supervise_once(period)
            except Exception as exc:  # noqa: BLE001 - a bug here must not leave the rig running
                self.get_logger().error(f'drive supervisor failed: {exc!r}; stopping drill and stage')
                self._emergency_stop()
                self._set_state(NodeState.FAULT, f'internal error: {exc!r}')
                self._stop_event.wait(self._p('reconnect_period_s'))

    def _emergency_stop(self) -> None:
        link = self.link
        if link is None:
            return
        try:
            link.send_oob(P.OOB_ESTOP)
        except DriveError:
            pass                # link gone: the device watchdog stops it
        link.close()
        self.link = None

    def _supervise_once(self, period: float) -> None:
        """One round: (re)connect, or one heartbeat."""
        link = self.link
        if link is None or link.lost_reason is not None:
            if link is not None:
                link.close()
                self.link = None
            try:
                self._connect()
                return
            except DriveError as exc:
                if self._state is NodeState.CONNECTED or self._connects > 0:
                    self._set_state(NodeState.FAULT, str(exc))
                self._last_error = str(exc)
                self._stop_event.wait(self._p('reconnect_period_s'))
                return
        if link.stats.callback_errors:
            # A bug in a callback on the reader thread: the node no longer tracks the device
            # although the link is up and the heartbeats would keep it going.
            raise RuntimeError(f'callback failed on the link reader: {link.stats.last_callback_error}')
        try:
            link.command('HB')
        except DriveError as exc:
            self._last_error = str(exc)
        self._stop_event.wait(period)

    # --- device -> ROS -------------------------------------------------------------------------------
    def _steps_per_m(self) -> float:
        spm = self._banner.steps_per_mm if self._banner is not None else P.STEPS_PER_MM
        return spm * 1000.0

    def _soft_limits_steps(self) -> tuple[int, int]:
        return self._limits_to_steps(self._p('soft_limit_min_m'), self._p('soft_limit_max_m'))

    def _limits_to_steps(self, lo_m: float, hi_m: float) -> tuple[int, int]:
        spm = self._steps_per_m()
        lo = max(0, math.ceil(lo_m * spm - 1e-6))
        hi = min(P.TRAVEL_STEPS, math.floor(hi_m * spm + 1e-6))
        return lo, hi

    def _poll_status(self) -> None:
        link = self.link
        if self._state is not NodeState.CONNECTED or link is None or not link.is_open:
            return
        try:
            link.send_oob(P.OOB_STATUS)
        except DriveError:
            pass            # the supervisor notices and reconnects

    def _on_status(self, status: P.Status, t_mono: float) -> None:
        with self._state_lock:      # a FAULT set by another thread wins over this line
            if self._state is not NodeState.CONNECTED:
                return          # no stale or half-synchronised positions
            prev = self._device_status
            self._device_status = status
        dt = t_mono - self._last_status_t if math.isfinite(self._last_status_t) else 0.0
        self._last_status_t = t_mono
        drill_rad_s = status.rpm / RPM_PER_RAD_S
        self._drill_angle += drill_rad_s * min(dt, 0.5)     # accumulated angle of a continuous joint
        msg = JointState()
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.name = list(self._joint_names)
        spm = self._steps_per_m()
        msg.position = [status.position_steps / spm, self._drill_angle]
        msg.velocity = [status.speed_sps / spm, drill_rad_s]
        self._safe_publish(self._joint_pub, msg)
        self._published += 1
        if prev is not None and (prev.state, prev.alarm) != (status.state, status.alarm):
            self.get_logger().info(f'device {status.state.name} alarm {status.alarm.name}')
            if status.alarm is not P.Alarm.NONE:
                self._publish_diagnostics()

    def _on_raw(self, line: bytes, _t_mono: float) -> None:
        self._safe_publish(self._raw_pub, String(data=line.decode('ascii', 'backslashreplace')))

    def _on_event(self, item: P.DeviceLine) -> None:
        if isinstance(item, P.Done) and item.code is not P.ErrorCode.OK:
            self.get_logger().warning(f'motion {item.seq} ended: {item.code.name}')
        elif isinstance(item, P.AlarmRaised):
            self._last_error = f'device alarm {item.alarm.name}'
            self.get_logger().error(self._last_error)

    def _publish_diagnostics(self) -> None:
        link, status = self.link, self._device_status
        d = DiagnosticStatus(name='ctsdr_drive: stage and drill link',
                             hardware_id=f'{self.port}' + (f' fw {self._banner.firmware}' if self._banner else ''))
        if self._state is NodeState.CONNECTED and status is not None and status.state not in (
                P.State.ALARM, P.State.ESTOP):
            d.level, d.message = DiagnosticStatus.OK, f'{status.state.name}'
        elif self._state is NodeState.CONNECTED:
            d.level = DiagnosticStatus.WARN
            d.message = f'device {status.state.name} {status.alarm.name}' if status else 'connected, no status yet'
        else:
            d.level, d.message = DiagnosticStatus.ERROR, f'{self._state.value}: {self._last_error}'
        now = time.monotonic()
        rate_hz = (self._published - self._rate_mark[1]) / max(now - self._rate_mark[0], 1e-3)
        self._rate_mark = (now, self._published)
        values = {'node_state': self._state.value, 'rejected_commands': self._rejected,
                  'joint_states_rate_hz': round(rate_hz, 1),
                  'connects': self._connects, 'joint_states_published': self._published,
                  'last_error': self._last_error}
        if status is not None:
            values.update(device_state=status.state.name, alarm=status.alarm.name,
                          position_m=status.position_steps / self._steps_per_m(), rpm=status.rpm)
        if link is not None:
            s = link.stats
            values.update(frames_sent=s.frames_sent, retries=s.retries, bad_lines=s.bad_lines,
                          resends_requested=s.resends_requested)
            if s.round_trip_s:
                values['round_trip_median_ms'] = round(1000 * statistics.median(s.round_trip_s), 3)
        d.values = [KeyValue(key=k, value=str(v)) for k, v in values.items()]
        arr = DiagnosticArray(status=[d])
        arr.header.stamp = self.get_clock().now().to_msg()
        self._safe_publish(self._diag_pub, arr)

    # --- ROS -> device (validated first; the firmware checks again) ---------------------------------------
    def _command(self, name: str, *args: int) -> None:
        link = self.link
        if self._state is not NodeState.CONNECTED or link is None:
            raise DriveError(f'{name} refused: node is {self._state.value} ({self._last_error})')
        link.command(name, *args)

    def _check_target(self, target_m: float) -> int:
        # Checked on the step the device will get, against the steps sent with LIM, so the
        # node and the firmware agree to the step at the edges.
        lo_m, hi_m = self._p('soft_limit_min_m'), self._p('soft_limit_max_m')
        lo, hi = self._soft_limits_steps()
        steps = round(target_m * self._steps_per_m()) if math.isfinite(target_m) else None
        if steps is None or not lo <= steps <= hi:
            raise DriveError(f'insertion target {target_m!r} m outside soft limits [{lo_m}, {hi_m}] m '
                             f'(steps {lo}..{hi})')
        return steps

    def _speed_args(self, speed_mps: float | None) -> tuple[int, int]:
        speed = self._p('insertion_speed_mps') if speed_mps is None else speed_mps
        vmax = self._p('max_speed_mps')
        spm = self._steps_per_m()
        vmin = P.MIN_SPEED_SPS / spm        # the device's start/stop speed: it never runs slower
        if not math.isfinite(speed) or not vmin - 1e-12 <= speed <= vmax + 1e-12:
            # below vmin: refused, never silently sped up to the device's slowest speed
            raise DriveError(f'insertion speed {speed!r} m/s outside [{vmin}, {vmax}] m/s')
        speed_sps = max(P.MIN_SPEED_SPS, round(speed * spm))
        return speed_sps, max(P.MIN_ACCEL_SPS2, min(P.MAX_ACCEL_SPS2, round(self._p('accel_mps2') * spm)))

    def move_to(self, target_m: float, speed_mps: float | None = None) -> None:
        steps = self._check_target(target_m)
        self._command('MOVA', steps, *self._speed_args(speed_mps))

    def move_by(self, delta_m: float, speed_mps: float | None = None) -> None:
        status = self._device_status
        if status is None:
            raise DriveError('no device status yet: position unknown')
        delta = round(delta_m * self._steps_per_m()) if math.isfinite(delta_m) else 0
        self._check_target((status.position_steps + delta) / self._steps_per_m())
        self._command('MOVR', delta, *self._speed_args(speed_mps))

    def set_drill(self, speed_rad_s: float) -> None:
        vmax = self._p('max_drill_speed_rad_s')
        if not math.isfinite(speed_rad_s) or not 0 <= speed_rad_s <= vmax + 1e-9:
            raise DriveError(f'drill speed {speed_rad_s!r} rad/s outside [0, {vmax:.3f}] rad/s '
                             '(the drill turns one way only)')
        ramp = max(1, min(P.MAX_RPM_RAMP, round(self._p('drill_accel_rad_s2') * RPM_PER_RAD_S)))
        self._command('DRILL', round(speed_rad_s * RPM_PER_RAD_S), ramp)

    def _reject(self, what: str, exc: Exception) -> None:
        self._rejected += 1
        self._last_error = f'{what}: {exc}'
        self.get_logger().warning(self._last_error, throttle_duration_sec=1.0)

    def _on_joint_command(self, msg: JointState) -> None:
        try:
            if len(msg.position) not in (0, len(msg.name)) or len(msg.velocity) not in (0, len(msg.name)):
                raise DriveError('joint_command: position/velocity must be empty or match name')
            for i, name in enumerate(msg.name):
                pos = msg.position[i] if msg.position else math.nan
                vel = msg.velocity[i] if msg.velocity else math.nan
                if name == self._joint_names[0]:
                    if not math.isfinite(pos):
                        raise DriveError(f'{name}: needs a finite position (m), got {pos!r}')
                    self.move_to(pos, vel if math.isfinite(vel) and vel > 0 else None)
                elif name == self._joint_names[1]:
                    self.set_drill(vel)
                else:
                    raise DriveError(f'unknown joint {name!r}; expected {self._joint_names}')
        except DriveError as exc:
            self._reject('joint_command', exc)

    def _on_position_cmd(self, msg: Float64) -> None:
        try:
            self.move_to(msg.data)
        except DriveError as exc:
            self._reject('insertion_position_cmd', exc)

    def _trigger(self, response: Trigger.Response | SetBool.Response, action: Callable[[], None],
                 what: str) -> Trigger.Response | SetBool.Response:
        try:
            action()
            response.success, response.message = True, what
        except DriveError as exc:
            self._reject(what, exc)
            response.success, response.message = False, str(exc)
        return response

    def _srv_stop(self, _req: Trigger.Request, res: Trigger.Response) -> Trigger.Response:
        def stop() -> None:
            self._command('STOP')
            self._command('DSTOP')
        return self._trigger(res, stop, 'stage and drill stopped')

    def _srv_estop(self, _req: Trigger.Request, res: Trigger.Response) -> Trigger.Response:
        def estop() -> None:
            link = self.link
            if link is None or not link.is_open:
                raise DriveError('no link: the device watchdog stops it')
            link.send_oob(P.OOB_ESTOP)
            link.command('ESTOP')
        return self._trigger(res, estop, 'e-stop latched')

    def _srv_reset(self, _req: Trigger.Request, res: Trigger.Response) -> Trigger.Response:
        return self._trigger(res, lambda: self._command('RESET'), 'alarm reset')

    def _srv_home(self, _req: Trigger.Request, res: Trigger.Response) -> Trigger.Response:
        speed = max(P.MIN_SPEED_SPS, round(self._p('homing_speed_mps') * self._steps_per_m()))
        return self._trigger(res, lambda: self._command('HOME', speed), 'homing started')

    def _srv_zero(self, _req: Trigger.Request, res: Trigger.Response) -> Trigger.Response:
        return self._trigger(res, lambda: self._command('ZERO'), 'present position is now 0 m')

    def _srv_step_forward(self, _req: Trigger.Request, res: Trigger.Response) -> Trigger.Response:
        return self._trigger(res, lambda: self.move_by(self._p('step_m')), 'step forward started')

    def _srv_step_backward(self, _req: Trigger.Request, res: Trigger.Response) -> Trigger.Response:
        return self._trigger(res, lambda: self.move_by(-self._p('step_m')), 'step backward started')

    def _srv_drill(self, req: SetBool.Request, res: SetBool.Response) -> SetBool.Response:
        speed = self._p('drill_speed_rad_s') if req.data else 0.0
        return self._trigger(res, lambda: self.set_drill(speed), f'drill ramping to {speed:.2f} rad/s')

    def _srv_hold(self, req: SetBool.Request, res: SetBool.Response) -> SetBool.Response:
        def hold() -> None:
            if req.data:
                self._command('HOLD')
            else:
                self._command('RESUME')
        return self._trigger(res, hold, 'held' if req.data else 'resumed')

    # --- shutdown ----------------------------------------------------------------------------------
    def safe_stop(self) -> None:
        """Drill off and stage stopped before anything else; e-stop byte if the frames fail."""
        self._stop_event.set()
        link = self.link
        if link is None or not link.is_open:
            return
        try:
            link.command('DSTOP')
            link.command('STOP')
        except (DriveError, KeyboardInterrupt) as exc:
            # KeyboardInterrupt: a second Ctrl-C while stopping; the e-stop byte goes out first
            try:
                link.send_oob(P.OOB_ESTOP)
            except DriveError:
                pass        # link gone: the device watchdog stops it
            if isinstance(exc, KeyboardInterrupt):
                raise
        self._set_state(NodeState.SHUTDOWN)

    def close(self) -> None:
        self._stop_event.set()
        self._supervisor.join(timeout=3.0)
        if self.link is not None:
            self.link.close()
            self.link = None

    def destroy_node(self) -> None:
        # Every way out of main() ends here: the drill and the stage stop first.
        try:
            self.safe_stop()
        finally:
            self.close()
            super().destroy_node()


def main(args: list[str] | None = None) -> int:
    return run(DriveNode, 'drive_node', (DriveError,), args)


if __name__ == '__main__':
    raise SystemExit(main())
