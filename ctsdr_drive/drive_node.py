"""drive_node: the insertion stage and the drill as ROS 2 interfaces in SI units.

A thin node over `controller.DriveController`, which owns the link and its state machine
(DISCONNECTED -> CONNECTED -> FAULT -> reconnect; SHUTDOWN), and `commands` (the SI <->
steps conversion and the command checks). This module only declares parameters and wires
topics, services and /diagnostics to it (the shared key style and health pieces of
`ctsdr_shape.health`: FrameHealth measures the joint_states stream, the controller's
`drive_health` sets the level). Joint states are published only from fresh
device status while the link is up, and without the insertion joint until the device is
homed or zeroed (its position is unknown until then). On shutdown, SIGINT/SIGTERM or an
unhandled error the drill and the stage are stopped first.
"""
from __future__ import annotations

import dataclasses
import functools
import math
import threading
import time
from typing import Any, Callable

from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.publisher import Publisher
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, String
from std_srvs.srv import SetBool, Trigger

from ctsdr_drive import protocol as P
from ctsdr_drive.commands import (IDLE_AFTER_S, RPM_PER_RAD_S, VMIN_MPS, MotionSettings,
                                  drill_args, is_active, poll_rate_hz, speed_args, target_steps)
from ctsdr_drive.controller import DriveController, DriveState, JointSample, LinkSettings
from ctsdr_drive.protocol import DriveError
from ctsdr_shape.health import FrameHealth, HealthReport, Level, worst
from ctsdr_shape.ros_node import SubscriptionServer, declare, diagnostic_status, run

MOTION_FIELDS = tuple(MotionSettings.__dataclass_fields__)
RATE_WINDOW_S = 2.0
"""joint_states rate and latency are measured over this sliding window: 20 samples at the
idle rate, so one late status on a loaded machine does not read as half the rate."""


SUPERVISOR_SPIN_RPM = 1
"""A drill reported at or above this many rpm (or targeted there) counts as on."""


def supervisor_refusal(*, require: bool, supervisor_present: bool, drill_on: bool,
                       stage_moving: bool, starts_insertion: bool, starts_drill: bool,
                       topic: str) -> str | None:
    """Why a command must be refused for want of a supervisor, or None (ROS-free, tested).

    Insertion with the drill spinning is what the supervisor's interlocks protect (shape
    lost, tip off the plan); without one on the graph that protection is silently gone, so
    the drive refuses to *start* the combination: an insertion move while the drill is on
    (or commanded on in the same joint_command), and the drill on while the stage moves.
    Stopping, the drill alone and moves with the drill off stay allowed.
    """
    if not require or supervisor_present:
        return None
    if starts_insertion and (drill_on or starts_drill):
        return (f'insertion with the drill on refused: no supervisor on the graph (nothing '
                f'publishes {topic}); start the supervisor or stop the drill')
    if starts_drill and (stage_moving or starts_insertion):
        return (f'drill on while the stage moves refused: no supervisor on the graph (nothing '
                f'publishes {topic}); start the supervisor or stop the stage')
    return None


class DriveNode(Node):
    def __init__(self, **kwargs: Any) -> None:
        super().__init__('drive_node', **kwargs)
        self._declare_parameters()
        gp = self.get_parameter
        self.port: str = gp('port').value
        self._joint_names = [gp('insertion_joint').value, gp('drill_joint').value]
        self._status_rate_hz = float(gp('status_rate_hz').value)
        self._idle_rate_hz = min(float(gp('idle_status_rate_hz').value), self._status_rate_hz)
        # A status older than five polls (at least 0.5 s) no longer counts as fresh.
        self._stale_after_s = max(0.5, 5.0 / self._idle_rate_hz)
        # Polled at the full rate until this monotonic time (a command or an active status
        # moves it IDLE_AFTER_S ahead), at the idle rate after; since when the rate in force
        # holds (the joint_states rate check waits a window after a change)
        self._active_until = time.monotonic() + IDLE_AFTER_S
        self._rate_since = time.monotonic()
        # One device status in, one joint_states out. No staleness rule here: a missing
        # status is the controller's ERROR (`drive_health`), stronger than FrameHealth's WARN.
        self._joint_health = FrameHealth(what='joint states', window_s=RATE_WINDOW_S,
                                         stale_timeout_s=None)
        # /diagnostics goes out from the timer, the supervisor and the link reader threads.
        self._diag_lock = threading.Lock()
        self._require_supervisor = bool(gp('require_supervisor').value)
        self._supervisor_topic = str(gp('supervisor_state_topic').value)
        # (monotonic time, rad/s) of the last accepted drill command: it counts as the drill's
        # state until a device status newer than it reports the drill itself
        self._drill_cmd: tuple[float, float] = (-math.inf, 0.0)
        self.controller = DriveController(
            LinkSettings(port=self.port, baud=gp('baud').value, reply_timeout_s=self._p('reply_timeout_s'),
                         retries=gp('retries').value, heartbeat_period_s=self._p('heartbeat_period_s'),
                         watchdog_ms=int(gp('watchdog_ms').value),
                         reconnect_period_s=self._p('reconnect_period_s'),
                         lock_joystick=bool(gp('lock_joystick').value)),
            MotionSettings(**{name: self._p(name) for name in MOTION_FIELDS}),
            on_state=self._on_state, on_sample=self._on_sample, on_raw=self._on_raw, on_log=self._log)

        reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self._joint_pub = self.create_publisher(JointState, 'joint_states', reliable)
        self._diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        # latched: a late subscriber (a restarted bag_recorder) gets the current state
        self._state_pub = self.create_publisher(String, '~/state', QoSProfile(
            depth=10, reliability=ReliabilityPolicy.RELIABLE,
            durability=DurabilityPolicy.TRANSIENT_LOCAL))
        # Raw device lines (checksums included) so a bag can be re-parsed; loss is acceptable.
        self._raw_pub = self.create_publisher(String, '~/raw_rx', qos_profile_sensor_data)
        self.create_subscription(JointState, '~/joint_command', self._on_joint_command, reliable)
        self.create_subscription(Float64, '~/insertion_position_cmd', self._on_position_cmd, reliable)
        c = self.controller
        for name, srv_type, action, what in (
                ('~/stop', Trigger, c.stop, 'stage and drill stopped'),
                ('~/estop', Trigger, c.estop, 'e-stop latched'),
                ('~/reset', Trigger, c.reset, 'alarm reset'),
                ('~/home', Trigger, self._guarded(c.home), 'homing started'),
                ('~/zero', Trigger, c.zero, 'present position is now 0 m'),
                ('~/step_forward', Trigger, self._guarded(lambda: c.step(True)),
                 'step forward started'),
                ('~/step_backward', Trigger, self._guarded(lambda: c.step(False)),
                 'step backward started')):
            self.create_service(srv_type, name, self._trigger_service(action, what, name))
        self.create_service(SetBool, '~/drill', self._srv_drill)
        self.create_service(SetBool, '~/hold', self._srv_hold)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)
        # The status poll and /diagnostics run on a thread of their own (SubscriptionServer:
        # a 50 Hz job there costs a fifth of an executor timer); commands and services stay
        # on the executor, the device's answers arrive on the link's reader thread.
        self._served = SubscriptionServer(self, name='drive_node-poll')
        self._poll_job = self._served.every(1.0 / self._status_rate_hz, self._poll)
        self._served.every(1.0, self._publish_diagnostics)
        c.start()
        self._served.start()

    # --- parameters --------------------------------------------------------------------------------
    def _declare_parameters(self) -> None:
        d = functools.partial(declare, self)
        ro = functools.partial(declare, self, read_only=True)      # fixed once the link is up
        m = MotionSettings()
        max_rad_s = P.MAX_RPM / RPM_PER_RAD_S
        ro('port', '/dev/ttyUSB0', 'serial device of the drive Arduino')
        ro('baud', P.BAUD_RATE, 'serial baud rate')
        ro('reply_timeout_s', 0.1, 'time to wait for one reply before a retry, s (heartbeat '
           'period + this must stay below watchdog_ms)', float_range=(0.01, 5.0))
        ro('retries', 3, 'retries of one frame before the link counts as lost')
        ro('heartbeat_period_s', 0.1, 'heartbeat period, s (well below watchdog_ms)',
           float_range=(0.01, 2.0))
        ro('watchdog_ms', P.WATCHDOG_DEFAULT_MS, 'device comm watchdog, ms')
        ro('status_rate_hz', 50.0, 'status poll and joint_states rate while the stage moves or '
           'the drill turns (and 1 s after, or after a command), Hz', float_range=(1.0, 100.0))
        ro('idle_status_rate_hz', 10.0, 'status poll and joint_states rate while the drive '
           'rests, Hz (at most status_rate_hz)', float_range=(1.0, 100.0))
        ro('reconnect_period_s', 1.0, 'time between reconnect attempts, s', float_range=(0.1, 60.0))
        ro('insertion_joint', 'ctsdr_insertion', 'joint name of the insertion stage (m)')
        ro('drill_joint', 'ctsdr_drill', 'joint name of the drill (rad, rad/s)')
        ro('lock_joystick', True, 'lock the joystick out while the node drives')
        ro('require_supervisor', False, 'refuse insertion with the drill on (and the drill on '
           'while inserting) when nothing publishes supervisor_state_topic; '
           'config/drive_node.yaml sets true')
        ro('supervisor_state_topic', '/supervisor/state',
           "the supervisor's latched state topic whose publisher proves it runs")
        d('soft_limit_min_m', m.soft_limit_min_m, 'lowest insertion the node accepts, m',
          float_range=(0.0, 0.08))
        d('soft_limit_max_m', m.soft_limit_max_m, 'highest insertion the node accepts, m',
          float_range=(0.0, 0.08))
        d('max_speed_mps', m.max_speed_mps, 'fastest insertion speed accepted, m/s',
          float_range=(VMIN_MPS, 0.01))
        d('insertion_speed_mps', m.insertion_speed_mps,
          'default insertion speed, m/s (paper: 1.5 mm/s)', float_range=(VMIN_MPS, 0.01))
        d('accel_mps2', m.accel_mps2, 'insertion acceleration, m/s^2', float_range=(0.0005, 0.1))
        d('homing_speed_mps', m.homing_speed_mps, 'homing speed, m/s', float_range=(0.0005, 0.01))
        d('step_m', m.step_m, 'travel of step_forward / step_backward, m (paper: 10 mm)',
          float_range=(0.0, 0.08))
        d('drill_speed_rad_s', m.drill_speed_rad_s, 'drill speed of ~/drill true, rad/s (320 rpm)',
          float_range=(0.0, max_rad_s))
        d('max_drill_speed_rad_s', m.max_drill_speed_rad_s, 'fastest drill speed accepted, rad/s',
          float_range=(0.0, max_rad_s))
        d('drill_accel_rad_s2', m.drill_accel_rad_s2, 'drill ramp, rad/s^2 (320 rpm in 0.5 s)',
          float_range=(0.1, P.MAX_RPM_RAMP / RPM_PER_RAD_S))

    def _on_set_parameters(self, params: list[Parameter]) -> SetParametersResult:
        """Validate the whole batch (the device checks new soft limits too); applied in post-set."""
        values = {p.name: p.value for p in params}
        try:
            dataclasses.replace(self.controller.motion, **{name: float(value) for name, value
                                                           in values.items() if name in MOTION_FIELDS})
        except DriveError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        if 'soft_limit_min_m' in values or 'soft_limit_max_m' in values:
            motion = self.controller.motion
            try:
                self.controller.set_soft_limits(values.get('soft_limit_min_m', motion.soft_limit_min_m),
                                                values.get('soft_limit_max_m', motion.soft_limit_max_m))
            except DriveError as exc:
                return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    def _apply_parameters(self, params: list[Parameter]) -> None:
        changes = {p.name: float(p.value) for p in params if p.name in MOTION_FIELDS}
        if changes:
            self.controller.motion = dataclasses.replace(self.controller.motion, **changes)

    def _p(self, name: str) -> float:
        return float(self.get_parameter(name).value)

    # --- controller -> ROS ---------------------------------------------------------------------------
    @property
    def state(self) -> DriveState:
        return self.controller.state

    def _poll(self) -> None:
        """The status poll (served thread): full rate while active, idle rate at rest."""
        self.controller.request_status()
        now = time.monotonic()
        rate = poll_rate_hz(active=now < self._active_until, status_rate_hz=self._status_rate_hz,
                            idle_status_rate_hz=self._idle_rate_hz)
        if abs(1.0 / rate - self._poll_job.period_s) > 1e-9:
            self._poll_job.set_period(1.0 / rate)
            self._rate_since = now

    def _mark_active(self, now: float) -> None:
        """A command or an active status: poll at the full rate from now on (at once)."""
        was_idle = now >= self._active_until
        self._active_until = now + IDLE_AFTER_S
        if was_idle:
            self._poll_job.run_soon()

    def _log(self, level: str, text: str) -> None:
        # rclpy ties a severity to the calling line: one call site per level.
        logger = self.get_logger()
        if level == 'error':
            logger.error(text)
        elif level == 'warning':
            logger.warning(text)
        else:
            logger.info(text)

    def _safe_publish(self, pub: Publisher, msg: object) -> None:
        # Called from the link's threads too; after SIGTERM the context may already be gone.
        try:
            pub.publish(msg)
        except Exception:  # noqa: BLE001 - rclpy raises several types once shut down
            pass

    def _on_state(self, state: DriveState, _reason: str) -> None:
        self._safe_publish(self._state_pub, String(data=state.value))
        self._publish_diagnostics()

    def _on_sample(self, sample: JointSample) -> None:
        if is_active(sample.status):
            self._mark_active(sample.t_mono)
        msg = JointState()
        msg.header.stamp = self.get_clock().now().to_msg()
        if sample.insertion_m is None:
            # Not homed or zeroed: the position is unknown, so the joint is left out (a NaN
            # would become a NaN transform in robot_state_publisher and every tf listener).
            msg.name = [self._joint_names[1]]
            msg.position = [sample.drill_angle_rad]
            msg.velocity = [sample.drill_rad_s]
        else:
            msg.name = list(self._joint_names)
            msg.position = [sample.insertion_m, sample.drill_angle_rad]
            msg.velocity = [sample.insertion_mps, sample.drill_rad_s]
        self._safe_publish(self._joint_pub, msg)
        # latency: from the status line's arrival to its joint_states being published
        self._joint_health.accepted(time.monotonic() - sample.t_mono)
        if sample.device_changed and sample.status.alarm is not P.Alarm.NONE:
            self._publish_diagnostics()

    def _on_raw(self, line: bytes, _t_mono: float) -> None:
        self._safe_publish(self._raw_pub, String(data=line.decode('ascii', 'backslashreplace')))

    def _publish_diagnostics(self) -> None:
        with self._diag_lock:
            c = self.controller
            now = time.monotonic()
            # a sliding window: an on-change report a few ms after the last one reads the same
            stream = self._joint_health.report(now=now)
            # the rate in force, or the lower one within a window of a change of rate
            expected = 1.0 / self._poll_job.period_s
            if now - self._rate_since < RATE_WINDOW_S:
                expected = min(expected, self._idle_rate_hz)
            health = c.health(stale_after_s=self._stale_after_s,
                              rate_hz=float(stream.values['rate [Hz]']),
                              expected_rate_hz=expected, now=now)
            message = health.message
            if stream.level > Level.OK:
                message = f'{message}; {stream.message}'
            banner = c.banner
            status = diagnostic_status(
                HealthReport(worst(health.level, stream.level), message, stream.values),
                name='ctsdr_drive: stage and drill link',
                hardware_id=self.port + (f' fw {banner.firmware}' if banner else ''),
                values={**c.diagnostic_values(),
                        'poll rate [Hz]': f'{1.0 / self._poll_job.period_s:g}'})
            arr = DiagnosticArray(status=[status])
            arr.header.stamp = self.get_clock().now().to_msg()
            self._safe_publish(self._diag_pub, arr)

    # --- ROS -> controller ---------------------------------------------------------------------------
    def _reject(self, what: str, exc: Exception) -> None:
        self.get_logger().warning(self.controller.record_rejection(what, exc), throttle_duration_sec=1.0)

    def _drill_on(self) -> bool:
        status = self.controller.device_status
        if status is not None and (abs(status.rpm) >= SUPERVISOR_SPIN_RPM
                                   or abs(status.rpm_target) >= SUPERVISOR_SPIN_RPM):
            return True
        t_cmd, target = self._drill_cmd
        return target != 0.0 and not self.controller.last_status_t > t_cmd    # nan: none yet

    def _stage_moving(self) -> bool:
        status = self.controller.device_status
        return status is not None and (status.speed_sps != 0 or status.state in (
            P.State.MOVING, P.State.JOG, P.State.HOMING))

    def _check_supervisor(self, *, starts_insertion: bool, starts_drill: bool) -> None:
        if not self._require_supervisor:
            return
        reason = supervisor_refusal(
            require=True, supervisor_present=self.count_publishers(self._supervisor_topic) > 0,
            drill_on=self._drill_on(), stage_moving=self._stage_moving(),
            starts_insertion=starts_insertion, starts_drill=starts_drill,
            topic=self._supervisor_topic)
        if reason is not None:
            raise DriveError(reason)

    def _drill_commanded(self, speed_rad_s: float) -> None:
        self._drill_cmd = (time.monotonic(), float(speed_rad_s))

    def _on_joint_command(self, msg: JointState) -> None:
        self._mark_active(time.monotonic())
        try:
            actions = self._joint_command_actions(msg)
        except DriveError as exc:
            self._reject('joint_command', exc)
            return
        except Exception as exc:  # noqa: BLE001 - nothing a publisher sends may end the node
            self._reject('joint_command', DriveError(f'internal error: {exc!r}'))
            return
        try:
            for action in actions:
                action()
        except DriveError as exc:
            self._reject('joint_command', exc)
        except Exception as exc:  # noqa: BLE001 - nothing a publisher sends may end the node
            self._reject('joint_command', DriveError(f'internal error: {exc!r}'))

    def _joint_command_actions(self, msg: JointState) -> list[Callable[[], None]]:
        """Check the whole command before any of it is sent: one bad joint, duplicate or speed
        refuses all of it (a refused command must not have started the drill or a move).
        Speed: an absent velocity or 0 is `insertion_speed_mps`; anything else (negative,
        infinite, NaN) must pass the speed check, never silently become the default."""
        names = list(msg.name)
        if len(msg.position) not in (0, len(names)) or len(msg.velocity) not in (0, len(names)):
            raise DriveError('position/velocity must be empty or match name')
        if len(set(names)) != len(names):
            raise DriveError(f'a joint is named twice in {names}')
        c = self.controller
        motion, spm = c.motion, c.steps_per_m
        actions: list[Callable[[], None]] = []
        moves = drills = False
        for i, name in enumerate(names):
            pos = msg.position[i] if msg.position else math.nan
            vel = msg.velocity[i] if msg.velocity else 0.0
            if name == self._joint_names[0]:
                if not math.isfinite(pos):
                    raise DriveError(f'{name}: needs a finite position (m), got {pos!r}')
                speed = None if vel == 0.0 else vel
                target_steps(pos, motion, spm)          # raises before anything is sent
                speed_args(speed, motion, spm)
                actions.append(functools.partial(c.move_to, pos, speed))
                moves = True
            elif name == self._joint_names[1]:
                drill_speed = msg.velocity[i] if msg.velocity else math.nan
                drill_args(drill_speed, motion)
                actions.append(functools.partial(c.set_drill, drill_speed))
                actions.append(functools.partial(self._drill_commanded, drill_speed))
                drills = drills or drill_speed != 0.0
            else:
                raise DriveError(f'unknown joint {name!r}; expected {self._joint_names}')
        self._check_supervisor(starts_insertion=moves, starts_drill=drills)
        return actions

    def _on_position_cmd(self, msg: Float64) -> None:
        self._mark_active(time.monotonic())
        try:
            self._check_supervisor(starts_insertion=True, starts_drill=False)
            self.controller.move_to(msg.data)
        except DriveError as exc:
            self._reject('insertion_position_cmd', exc)
        except Exception as exc:  # noqa: BLE001 - nothing a publisher sends may end the node
            self._reject('insertion_position_cmd', DriveError(f'internal error: {exc!r}'))

    def _trigger(self, response: Trigger.Response | SetBool.Response, action: Callable[[], object],
                 what: str, service: str) -> Trigger.Response | SetBool.Response:
        # A refusal is labelled by the service, never by `what` (the success text: a refused
        # ~/stop read 'stage and drill stopped: stop refused ...' on /diagnostics).
        self._mark_active(time.monotonic())
        try:
            action()
            response.success, response.message = True, what
        except DriveError as exc:
            self._reject(service, exc)
            response.success, response.message = False, str(exc)
        return response

    def _trigger_service(self, action: Callable[[], object], what: str, service: str
                         ) -> Callable[[Trigger.Request, Trigger.Response], Trigger.Response]:
        return lambda _req, res: self._trigger(res, action, what, service)

    def _guarded(self, move: Callable[[], object]) -> Callable[[], object]:
        """`move` (a stage motion) behind the no-supervisor interlock."""
        def guarded() -> object:
            self._check_supervisor(starts_insertion=True, starts_drill=False)
            return move()
        return guarded

    def _srv_drill(self, req: SetBool.Request, res: SetBool.Response) -> SetBool.Response:
        speed = self.controller.motion.drill_speed_rad_s if req.data else 0.0

        def drill() -> None:
            if req.data:
                self._check_supervisor(starts_insertion=False, starts_drill=speed != 0.0)
            self.controller.drill(req.data)
            self._drill_commanded(speed)
        return self._trigger(res, drill, f'drill ramping to {speed:.2f} rad/s', '~/drill')

    def _srv_hold(self, req: SetBool.Request, res: SetBool.Response) -> SetBool.Response:
        return self._trigger(res, lambda: self.controller.hold(req.data), 'held' if req.data else 'resumed',
                             '~/hold')

    # --- shutdown ----------------------------------------------------------------------------------
    def safe_stop(self) -> None:
        """Drill off and stage stopped before anything else; e-stop byte if the frames fail."""
        self.controller.safe_stop()

    def on_stop_signal(self) -> None:
        """SIGINT/SIGTERM (`run`'s signal thread): drill and stage stop at once, before the
        executor is even woken; `destroy_node` then stops them again and closes the link."""
        self.safe_stop()

    def close(self) -> None:
        self.controller.close()

    def destroy_node(self) -> None:
        # Every way out of main() ends here: the drill and the stage stop first.
        try:
            self.safe_stop()
        finally:
            self._served.stop()
            self.close()
            super().destroy_node()


def main(args: list[str] | None = None) -> int:
    return run(DriveNode, 'drive_node', (DriveError,), args)


if __name__ == '__main__':
    raise SystemExit(main())
