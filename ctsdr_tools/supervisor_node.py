"""supervisor: stops the drill and the stage when shape sensing can no longer be trusted.

Thin node over `ctsdr_tools.interlocks`. It only watches topics and calls drive_node's
services, so the interlocks hold whoever commands the stage (the trial runner, a
teleoperation GUI, `ros2 service call`). Topics (relative, so namespaces work):
  in   shape             nav_msgs/Path (raw: only arrival time and stamp are read)
  in   strain            sensor_msgs/PointCloud2 (raw, best effort: only the stamp)
  in   tip_error         std_msgs/Float64 [m]
  in   odisi_node/state  std_msgs/String (transient local)
  in   joint_states      sensor_msgs/JointState (arming)
  out  ~/tripped         std_msgs/Bool (transient local)
  out  ~/state           std_msgs/String (transient local): DISARMED | ARMED | TRIPPED
  out  ~/events          std_msgs/String JSON per trip, stop outcome, restop and reset
  out  /diagnostics      ERROR while tripped, naming the cause
Service ~/reset (std_srvs/Trigger) clears a trip unless a condition still holds.
On a trip it calls `<drive_node>/stop` (drive_node sends STOP and DSTOP: stage and drill
stopped in one round trip) and `<drive_node>/estop` when the stop fails or does not
answer within `stop_timeout_s`.
"""
from __future__ import annotations

import json
import math
import threading
import time
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from nav_msgs.msg import Path
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from sensor_msgs.msg import JointState, PointCloud2
from std_msgs.msg import Bool, Float64, String
from std_srvs.srv import Trigger

from ctsdr_shape.ros_node import SubscriptionServer, Throttle, declare, run
from ctsdr_tools.interlocks import (Arming, InterlockConfig, InterlockError, Interlocks, Trip,
                                    header_stamp_from_cdr, parse_arming)

LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
# A recorder that starts after a trip still gets it; `seq` tells duplicates apart.
EVENTS_QOS = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.TRANSIENT_LOCAL)


def _joint_velocity(msg: JointState, name: str) -> float:
    if name not in msg.name:
        return math.nan
    index = list(msg.name).index(name)
    return float(msg.velocity[index]) if index < len(msg.velocity) else math.nan


class SupervisorNode(Node):
    def __init__(self, **kwargs: Any) -> None:
        super().__init__('supervisor', **kwargs)
        self.config = InterlockConfig(
            shape_timeout_s=declare(self, 'shape_timeout_s', 0.100,
                                    'trip when no shape arrived for this long, s', read_only=True),
            tip_error_margin_m=declare(self, 'tip_error_margin_m', 0.002,
                                       'trip when tip_error exceeds this, m (paper: 2 mm)', read_only=True),
            tip_error_frames=declare(self, 'tip_error_frames', 3,
                                     'consecutive tip_error samples above the margin to trip',
                                     read_only=True, int_range=(1, 100)),
            tip_error_max_age_s=declare(self, 'tip_error_max_age_s', 0.5,
                                        'tip_error samples older than this are ignored, s', read_only=True),
            max_refused_frames=declare(self, 'max_refused_frames', 3,
                                       'refused strain frames within refused_window_s to trip',
                                       read_only=True, int_range=(1, 1000)),
            refused_window_s=declare(self, 'refused_window_s', 1.0,
                                     'window for counting refused strain frames, s', read_only=True),
            arming=parse_arming(declare(self, 'arming', 'motion',
                                        "'motion': armed while the stage moves or the drill "
                                        "spins (joint_states); 'always'", read_only=True)),
            arm_insertion_speed_mps=declare(self, 'arm_insertion_speed_mps', 1e-5,
                                            'insertion speed above which it arms, m/s', read_only=True),
            arm_drill_speed_rad_s=declare(self, 'arm_drill_speed_rad_s', 0.5,
                                          'drill speed above which it arms, rad/s', read_only=True),
            disarm_delay_s=declare(self, 'disarm_delay_s', 0.5,
                                   'stays armed this long after the drive went still, s', read_only=True),
            restop_after_s=declare(self, 'restop_after_s', 1.0,
                                   'tripped and the drive active again this long after the '
                                   'last stop: stop again, s', read_only=True))
        self.interlocks = Interlocks(self.config)
        drive = declare(self, 'drive_node', 'drive_node',
                        'name (relative or absolute) of the drive node whose services stop it',
                        read_only=True)
        self._stop_timeout_s = declare(self, 'stop_timeout_s', 0.3,
                                       'the stop service must answer within this, else e-stop, s',
                                       read_only=True)
        self._insertion_joint = declare(self, 'insertion_joint', 'ctsdr_insertion',
                                        'joint_states name of the insertion stage', read_only=True)
        self._drill_joint = declare(self, 'drill_joint', 'ctsdr_drill',
                                    'joint_states name of the drill', read_only=True)
        state_topic = declare(self, 'interrogator_state_topic', 'odisi_node/state',
                              "odisi_node's link state topic; '' = not watched", read_only=True)
        strain_topic = declare(self, 'strain_topic', 'strain',
                               "strain topic matched against shapes; '' = not watched", read_only=True)
        check_period_s = declare(self, 'check_period_s', 0.02, 'interlock check period, s',
                                 read_only=True)
        diagnostics_period_s = declare(self, 'diagnostics_period_s', 1.0,
                                       '/diagnostics period, s', read_only=True)
        for name, value in (('stop_timeout_s', self._stop_timeout_s),
                            ('check_period_s', check_period_s),
                            ('diagnostics_period_s', diagnostics_period_s)):
            if not (math.isfinite(value) and value > 0.0):
                raise InterlockError(f'{name} = {value!r}: expected a finite number > 0')

        reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        # Deep enough for shape_node's catch-up burst after a stall (3.2 s at 31.25 Hz):
        # with depth 10 a starved supervisor lost shapes from its own queue and counted
        # their strain frames as refused (strain_refused trips in the loaded demo).
        shapes = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
        # Every input and the interlock check run on one thread of their own, not on the
        # executor (SubscriptionServer: about a tenth of the executor's CPU per message); the
        # check runs after the messages that had arrived when it woke. The executor keeps
        # ~/reset and the stop clients' answers; `_lock` guards what they share.
        self._lock = threading.RLock()
        self._served = SubscriptionServer(self, name='supervisor-interlocks')
        self._served.add(Path, 'shape', self._on_shape, shapes)
        if strain_topic:
            self._served.add(PointCloud2, strain_topic, self._on_strain, qos_profile_sensor_data)
        self._served.add(Float64, 'tip_error', self._on_tip_error, reliable, raw=False)
        self._state_topic = state_topic
        if state_topic:
            self._served.add(String, state_topic, self._on_interrogator_state, LATCHED,
                             raw=False)
        self._served.add(JointState, 'joint_states', self._on_joint_state,
                         qos_profile_sensor_data, raw=False)
        self._tripped_pub = self.create_publisher(Bool, '~/tripped', LATCHED)
        self._state_pub = self.create_publisher(String, '~/state', LATCHED)
        self._events_pub = self.create_publisher(String, '~/events', EVENTS_QOS)
        self._diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self.create_service(Trigger, '~/reset', self._on_reset)
        self._stop_client = self.create_client(Trigger, f'{drive}/stop')
        self._estop_client = self.create_client(Trigger, f'{drive}/estop')

        self._seq = 0
        self._held_events: list[tuple[str, dict[str, Any]]] | None = None   # see _on_trip
        self._bad_messages = 0
        self._bad_throttle = Throttle(5.0)
        self._restops = 0
        self._stop_in_flight: tuple[float, float, Any] | None = None   # (mono, wall, future)
        self._last_stop_s = -math.inf
        self._last_stop_result = ''
        self._published_state = ''
        self._publishers_checked_s = -math.inf
        self._state_topic_resolved = self.resolve_topic_name(state_topic) if state_topic else ''
        self._check_period_s = check_period_s
        self._last_check_s = -math.inf
        self._last_period_s = check_period_s
        self.late_checks = 0
        self._publish_state()
        # Disarmed, nothing can trip: the check runs at a tenth of its rate (conditions for
        # /diagnostics and reset); a joint state that arms the interlocks runs it at once and
        # at check_period_s from then on.
        self._check_job = self._served.every(self._disarmed_period_s(), self._check)
        self._served.every(diagnostics_period_s, self._publish_diagnostics)
        self._served.start()
        self.get_logger().info(
            f'supervisor ready: shape timeout {self.config.shape_timeout_s * 1e3:.0f} ms, tip '
            f'margin {self.config.tip_error_margin_m * 1e3:.1f} mm, arming '
            f'{self.config.arming.value}, stopping {self._stop_client.srv_name}')

    def _disarmed_period_s(self) -> float:
        if self.config.arming is Arming.ALWAYS:
            return self._check_period_s
        return min(10.0 * self._check_period_s, 0.2)

    def destroy_node(self) -> None:
        self._served.stop()     # no check in flight while the entities go
        super().destroy_node()

    # -- inputs (the served thread) -------------------------------------------------------------
    def _stamp(self, raw: bytes) -> tuple[int, int] | None:
        try:
            return header_stamp_from_cdr(raw)
        except InterlockError as exc:
            self._bad_messages += 1
            if self._bad_throttle.due():
                self.get_logger().warning(f'message dropped: {exc}')
            return None

    def _on_shape(self, raw: bytes) -> None:
        stamp = self._stamp(raw)
        if stamp is not None:
            with self._lock:
                self.interlocks.on_shape(time.monotonic(), stamp)

    def _on_strain(self, raw: bytes) -> None:
        stamp = self._stamp(raw)
        if stamp is not None:
            with self._lock:
                self.interlocks.on_strain(time.monotonic(), stamp)

    def _on_tip_error(self, msg: Float64) -> None:
        with self._lock:
            self.interlocks.on_tip_error(time.monotonic(), msg.data)

    def _on_interrogator_state(self, msg: String) -> None:
        with self._lock:
            self.interlocks.on_interrogator_state(time.monotonic(), msg.data)

    def _on_joint_state(self, msg: JointState) -> None:
        # drive_node's way of saying "not homed": the drill joint without the insertion joint
        not_homed = self._insertion_joint not in msg.name and self._drill_joint in msg.name
        now = time.monotonic()
        with self._lock:
            was_armed = self.interlocks.armed(now)
            self.interlocks.on_joint_state(now, _joint_velocity(msg, self._insertion_joint),
                                           _joint_velocity(msg, self._drill_joint),
                                           stage_not_homed=not_homed)
            armed = self.interlocks.armed(now)
        if armed and not was_armed:
            self._check_job.set_period(self._check_period_s)
            self._check_job.run_soon()

    # -- checking and stopping ----------------------------------------------------------------
    def _check(self) -> None:
        now = time.monotonic()
        # A check far behind its period ran after this thread itself was held up: what it
        # sees may be the supervisor's stall (messages DDS had not handed over yet), not the
        # chain's, so it cannot confirm a trip; the next check on time can.
        on_time = now - self._last_check_s <= 2.0 * max(self._last_period_s,
                                                        self._check_job.period_s)
        if not on_time and math.isfinite(self._last_check_s):
            self.late_checks += 1
        self._last_check_s, self._last_period_s = now, self._check_job.period_s
        with self._lock:
            # A graph query is costly next to the check itself, and DDS notices a dead
            # publisher only after its lease anyway (seconds): a few times a second is enough.
            if self._state_topic and now - self._publishers_checked_s >= 0.25:
                self._publishers_checked_s = now
                self.interlocks.on_interrogator_publishers(now, self.count_publishers(
                    self._state_topic_resolved))
            trip = self.interlocks.check(now, confirm=on_time)
            if trip is not None:
                self._on_trip(trip, now)
            elif (self.interlocks.restop_due(now, self._last_stop_s)
                  and self._stop_in_flight is None):
                self._restops += 1
                self._event('restop', detail='drive active while tripped: stopping it again')
                self._request_stop(now)
            self._watch_stop(now)
            self._publish_state()
            armed = self.interlocks.armed(now) or self.interlocks.tripped is not None
        period = self._check_period_s if armed else self._disarmed_period_s()
        if period != self._check_job.period_s:
            self._check_job.set_period(period)

    def _on_trip(self, trip: Trip, now: float) -> None:
        # Stop first, report after: the service call goes out before any logging. Events
        # the stop emits at once (no drive service: `stopped` action none) wait for the
        # trip's, so `seq` orders them trip -> stopped as the documented stream does.
        self._held_events = []
        try:
            self._request_stop(now)
        finally:
            held, self._held_events = self._held_events, None
        self._event('trip', cause=trip.cause.value, value=trip.value, limit=trip.limit,
                    detail=trip.detail,
                    conditions=[{'cause': c.cause.value, 'value': c.value, 'detail': c.detail}
                                for c in trip.conditions])
        for kind, fields in held:
            self._event(kind, **fields)
        self.get_logger().error(f'TRIPPED: {trip.cause.value}: {trip.detail}; drill and stage '
                                'stopped, reset with ~/reset')
        self._publish_state()
        self._publish_diagnostics()

    def _request_stop(self, now: float) -> None:
        self._last_stop_s = now
        if self._stop_client.service_is_ready():
            future = self._stop_client.call_async(Trigger.Request())
            self._stop_in_flight = (now, time.time(), future)
        else:
            self._escalate(now, time.time(), 'stop service not available')

    def _watch_stop(self, now: float) -> None:
        if self._stop_in_flight is None:
            return
        sent_mono, sent_wall, future = self._stop_in_flight
        if future.done():
            self._stop_in_flight = None
            response = future.result()
            if response is not None and response.success:
                self._last_stop_result = 'stop ok'
                self._event('stopped', action='stop', ok=True, message=response.message,
                            requested_time=sent_wall, latency_s=round(now - sent_mono, 6))
            else:
                why = response.message if response is not None else 'no response'
                self._escalate(sent_mono, sent_wall, f'stop refused: {why}')
        elif now - sent_mono > self._stop_timeout_s:
            future.cancel()
            self._stop_in_flight = None
            self._escalate(sent_mono, sent_wall,
                           f'stop did not answer within {self._stop_timeout_s:g} s')

    def _escalate(self, sent_mono: float, sent_wall: float, why: str) -> None:
        """The controlled stop failed: latch the drive's e-stop (byte 0x18 and frame)."""
        if self._estop_client.service_is_ready():
            escalated_after_s = round(time.monotonic() - sent_mono, 6)
            future = self._estop_client.call_async(Trigger.Request())
            future.add_done_callback(lambda f: self._event(
                'stopped', action='estop', ok=bool(f.result() and f.result().success),
                message=f.result().message if f.result() else 'no response', reason=why,
                requested_time=sent_wall, escalated_after_s=escalated_after_s,
                latency_s=round(time.monotonic() - sent_mono, 6)))
            self._last_stop_result = f'{why}; e-stop requested'
        else:
            self._last_stop_result = (f'{why}; e-stop service not available either: the '
                                      "device's communication watchdog is the last stop")
            self._event('stopped', action='none', ok=False, message=self._last_stop_result,
                        requested_time=sent_wall, latency_s=0.0)
        self.get_logger().error(self._last_stop_result)

    # -- reset, state, events, diagnostics ----------------------------------------------------
    def _on_reset(self, _req: Trigger.Request, res: Trigger.Response) -> Trigger.Response:
        with self._lock:
            was = self.interlocks.tripped
            res.success, res.message = self.interlocks.reset(time.monotonic())
            if was is not None:
                self._event('reset' if res.success else 'reset_refused', cause=was.cause.value,
                            detail=res.message)
            self._publish_state()
            self._publish_diagnostics()
        return res

    def _state_name(self) -> str:
        if self.interlocks.tripped is not None:
            return 'TRIPPED'
        return 'ARMED' if self.interlocks.armed(time.monotonic()) else 'DISARMED'

    def _publish_state(self) -> None:
        name = self._state_name()
        if name == self._published_state:
            return
        self._published_state = name
        self._state_pub.publish(String(data=name))
        self._tripped_pub.publish(Bool(data=name == 'TRIPPED'))

    def _event(self, kind: str, **fields: Any) -> None:
        with self._lock:
            if self._held_events is not None:
                self._held_events.append((kind, fields))
                return
            self._seq += 1
            record = {'event': kind, 'seq': self._seq, 'time': time.time(), 'node':
                      self.get_fully_qualified_name(), **fields}
            self._events_pub.publish(String(data=json.dumps(record, allow_nan=False,
                                                            default=str)))

    def _publish_diagnostics(self) -> None:
        with self._lock:
            self._publish_diagnostics_locked()

    def _publish_diagnostics_locked(self) -> None:
        now = time.monotonic()
        il, track = self.interlocks, self.interlocks.track
        trip = il.tripped
        present = il.conditions(now)
        if trip is not None:
            level = DiagnosticStatus.ERROR
            message = f'TRIPPED: {trip.cause.value} ({trip.detail}); reset with ~/reset'
        elif present and il.armed(now):
            level, message = DiagnosticStatus.WARN, 'armed, confirming: ' + ', '.join(
                c.cause.value for c in present)
        elif present:
            level, message = DiagnosticStatus.WARN, 'not armed; would trip: ' + ', '.join(
                c.cause.value for c in present)
        else:
            level = DiagnosticStatus.OK
            message = 'armed, all clear' if il.armed(now) else 'not armed, all clear'
        age = il.shape_age_s(now)
        values = {
            'state': self._state_name(), 'arming': self.config.arming.value,
            'trip cause': trip.cause.value if trip else '',
            'trip value': str(trip.value) if trip else '',
            'trip detail': trip.detail if trip else '',
            'trips': str(il.trips), 'restops': str(self._restops),
            'conditions': '; '.join(f'{c.cause.value}: {c.detail}' for c in present),
            'shape age [s]': f'{age:.3f}' if math.isfinite(age) else 'never',
            'shapes': str(track.shapes),
            'strain refused total': str(track.refused_total),
            'strain refused in window': str(il.refused_in_window(now)),
            'strain unmatched after outage': str(track.unmatched_after_outage),
            'tip error [m]': f'{track.tip_errors[-1][1]:.6f}' if track.tip_errors else '',
            'interrogator state': track.interrogator_state or 'unknown',
            'insertion speed [m/s]': f'{track.insertion_speed_mps:.6f}',
            'drill speed [rad/s]': f'{track.drill_speed_rad_s:.3f}',
            'last stop': self._last_stop_result, 'bad messages': str(self._bad_messages),
            'late checks': str(self.late_checks),
            'check period [s]': f'{self._check_job.period_s:g}',
        }
        status = DiagnosticStatus(level=level, name='ctsdr supervisor: interlocks',
                                  message=message, hardware_id='supervisor',
                                  values=[KeyValue(key=k, value=v) for k, v in values.items()])
        array = DiagnosticArray(status=[status])
        array.header.stamp = self.get_clock().now().to_msg()
        self._diag_pub.publish(array)


def main(args: list[str] | None = None) -> int:
    return run(SupervisorNode, 'supervisor', (InterlockError,), args)


if __name__ == '__main__':
    raise SystemExit(main())
