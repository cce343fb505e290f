"""A client of the rig's drive and shape chain, for the trial runner and the tests.

`RigClient` is one rclpy node that talks to the other nodes only through their public
interfaces (drive_node's `~/joint_command`, `~/home`, `~/drill`, `~/stop`,
`joint_states` and its /diagnostics device state; shape_node's `shape`, `tip_error`,
`shape_error`; mock_odisi's bound port on /diagnostics), exactly as trial automation on
the real rig does. `ctsdr_tools.trial_ros.RosTrialRig` is built on it; the arm and the
recorder are the trial rig's own business.
"""
from __future__ import annotations

import math
import time
from collections import deque
from typing import Callable

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Path
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64
from std_srvs.srv import SetBool, Trigger

from ctsdr_shape.strain_msg import stamp_to_ns

INSERTION_JOINT = 'ctsdr_insertion'
DRILL_JOINT = 'ctsdr_drill'


class RigError(RuntimeError):
    """The rig did not do what it was asked in time (or its drive is in ALARM/ESTOP)."""


class RigClient:
    def __init__(self, context, *, drive_node: str = '/drive_node') -> None:
        self.node = rclpy.create_node('ctsdr_trial', context=context)
        reliable = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
        self.joint: JointState | None = None
        # shapes received: counted, and only the last stamps kept (a Path is ~80 KB as
        # Python objects; a trial set of four minutes would hold half a gigabyte)
        self.shape_count = 0
        self.shape_stamps_ns: deque[int] = deque(maxlen=16)
        self.tip_errors: list[float] = []
        self.shape_errors: list[float] = []
        self.node.create_subscription(JointState, 'joint_states', self._on_joint, reliable)
        # drive_node reports the device state (IDLE, HOMING, ...) on /diagnostics
        self._device: tuple[float, dict[str, str]] = (-math.inf, {})
        # mock_odisi reports the endpoint it bound (it starts on port 0): (stamp ns, values)
        self._mock: tuple[int, dict[str, str]] = (-1, {})
        # the supervisor's interlock report: (stamp ns, values)
        self._supervisor: tuple[int, dict[str, str]] = (-1, {})
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diagnostics,
                                      reliable)
        self.node.create_subscription(Path, 'shape', self._on_shape, reliable)
        # rclpy types the callback's message by msg_type, and std_msgs has no stubs
        self.node.create_subscription(Float64, 'tip_error',
                                      lambda m: self.tip_errors.append(m.data),  # type: ignore[attr-defined]
                                      reliable)
        self.node.create_subscription(Float64, 'shape_error',
                                      lambda m: self.shape_errors.append(m.data),  # type: ignore[attr-defined]
                                      reliable)
        self._command_pub = self.node.create_publisher(JointState, f'{drive_node}/joint_command',
                                                       reliable)
        self._home = self.node.create_client(Trigger, f'{drive_node}/home')
        self._stop = self.node.create_client(Trigger, f'{drive_node}/stop')
        self._drill = self.node.create_client(SetBool, f'{drive_node}/drill')
        self._executor = SingleThreadedExecutor(context=context)
        self._executor.add_node(self.node)
        self._joint_monotonic = -math.inf

    def _on_joint(self, msg: JointState) -> None:
        self.joint = msg
        self._joint_monotonic = time.monotonic()

    def _on_shape(self, msg: Path) -> None:
        self.shape_count += 1
        self.shape_stamps_ns.append(stamp_to_ns(msg.header.stamp))

    def _on_diagnostics(self, msg: DiagnosticArray) -> None:
        for status in msg.status:
            if status.name.startswith('ctsdr_drive'):
                self._device = (time.monotonic(), {kv.key: kv.value for kv in status.values})
            elif status.name.startswith('ctsdr supervisor'):
                self._supervisor = (stamp_to_ns(msg.header.stamp),
                                    {kv.key: kv.value for kv in status.values})
            elif status.name.startswith('mock_odisi'):
                self._mock = (stamp_to_ns(msg.header.stamp),
                              {kv.key: kv.value for kv in status.values})

    def wait_for_mock_port(self, started_ns: int, check: Callable[[], None]) -> int:
        """The port a mock_odisi started at wall time `started_ns` reports having bound.

        The stamp, not the arrival, tells a new mock from the one stopped before it, whose
        last diagnostics may still be queued.
        """
        self.spin_until(lambda: self._mock[0] >= started_ns and 'endpoint' in self._mock[1],
                        30.0, 'mock_odisi to report its port', check)
        return int(self._mock[1]['endpoint'].rsplit(':', 1)[1])

    def device_state_since(self, since_monotonic: float) -> str:
        received, values = self._device
        return values.get('device state', '') if received > since_monotonic else ''

    # -- waiting ----------------------------------------------------------------------------
    def spin_until(self, condition: Callable[[], bool], timeout_s: float, what: str,
                   check: Callable[[], None] | None = None, *,
                   expected_alarm: str | None = None,
                   tolerate: frozenset[str] = frozenset()) -> None:
        """Spin until `condition()`; RigError on timeout, or as soon as the drive reports
        ALARM or ESTOP during the wait (other than ALARM `expected_alarm`, or a state in
        `tolerate`)."""
        started = time.monotonic()
        deadline = started + timeout_s
        while not condition():
            if time.monotonic() > deadline:
                raise RigError(f'timed out after {timeout_s:.0f} s waiting for {what}')
            if check is not None:
                check()
            # only a report made during this wait counts: the one before it may still show
            # the boot alarm that the command being waited on clears
            state = self.device_state_since(started)
            if state in tolerate:
                pass
            elif state == 'ALARM' and self._device[1].get('alarm') == expected_alarm:
                pass    # the alarm the command being waited on clears (NOT_HOMED for HOME)
            elif state in ('ALARM', 'ESTOP'):
                raise RigError(f"drive in {state} ({self._device[1].get('alarm')}) while "
                               f'waiting for {what}')
            self._executor.spin_once(timeout_sec=0.02)

    def spin_for(self, duration_s: float) -> None:
        end = time.monotonic() + duration_s
        while time.monotonic() < end:
            self._executor.spin_once(timeout_sec=0.02)

    def joint_value(self, name: str, field: str) -> float:
        msg = self.joint
        if msg is None or name not in msg.name:
            return math.nan
        values = getattr(msg, field)
        index = msg.name.index(name)
        return float(values[index]) if index < len(values) else math.nan

    @property
    def insertion_m(self) -> float:
        return self.joint_value(INSERTION_JOINT, 'position')

    @property
    def drill_rad_s(self) -> float:
        return self.joint_value(DRILL_JOINT, 'velocity')

    # -- commands ---------------------------------------------------------------------------
    def _call(self, client, request, what: str, check=None):
        self.spin_until(client.service_is_ready, 30.0, f'{client.srv_name}', check)
        future = client.call_async(request)
        self.spin_until(future.done, 10.0, f'{what} to answer', check)
        response = future.result()
        if not response.success:
            raise RigError(f'{what} refused: {response.message}')
        return response

    def wait_for_drive(self, check=None, *, booting: bool = False) -> None:
        """Until joint_states arrive. `booting`: the drive was just started and is not homed
        yet, so its ALARM NOT_HOMED (its /diagnostics may come before the first joint_states
        match) is the state being waited out; otherwise that alarm fails the wait."""
        self.spin_until(lambda: time.monotonic() - self._joint_monotonic < 0.5, 30.0,
                        'joint_states from drive_node', check,
                        expected_alarm='NOT_HOMED' if booting else None)

    def home(self, check=None) -> None:
        self._call(self._home, Trigger.Request(), 'homing', check)
        accepted = time.monotonic()
        self.spin_until(lambda: self.device_state_since(accepted) == 'IDLE', 120.0,
                        'homing to finish (device IDLE)', check, expected_alarm='NOT_HOMED')
        self.wait_motion_done(0.0, 10.0, check)

    def stop(self) -> None:
        if self._stop.service_is_ready():
            self._call(self._stop, Trigger.Request(), 'stop')

    def set_drill(self, on: bool, check=None) -> None:
        self._call(self._drill, SetBool.Request(data=on), 'drill on' if on else 'drill off',
                   check)

    def wait_drill(self, target_rad_s: float, check=None) -> None:
        tolerance = max(0.5, 0.02 * target_rad_s)
        self.spin_until(lambda: abs(self.drill_rad_s - target_rad_s) <= tolerance, 30.0,
                        f'drill at {target_rad_s:.1f} rad/s', check)

    def move_to(self, target_m: float, speed_mps: float, check=None) -> None:
        # drive_node's subscription must be matched first, or the command is lost
        self.spin_until(lambda: self._command_pub.get_subscription_count() > 0, 30.0,
                        f'a subscriber on {self._command_pub.topic_name}', check)
        self._command_pub.publish(JointState(name=[INSERTION_JOINT], position=[target_m],
                                             velocity=[speed_mps]))
        distance = abs(target_m - self.insertion_m) if math.isfinite(self.insertion_m) else 0.08
        self.wait_motion_done(target_m, 10.0 + 2.0 * distance / speed_mps, check)

    def wait_motion_done(self, target_m: float, timeout_s: float, check=None) -> None:
        def arrived() -> bool:
            speed = self.joint_value(INSERTION_JOINT, 'velocity')
            return abs(self.insertion_m - target_m) < 2e-5 and abs(speed) < 1e-6
        self.spin_until(arrived, timeout_s, f'the stage at {target_m * 1e3:.2f} mm', check)

    # -- shape ------------------------------------------------------------------------------
    def wait_for_shapes(self, check=None) -> None:
        """Until 4 shapes of measurements taken after this call have arrived.

        By stamp, not by count: shapes queued before a restart of the chain (the executor
        not spun while the nodes restart) would otherwise pass for a working new chain."""
        since_ns, arrived = time.time_ns(), self.shape_count

        def fresh() -> bool:
            if self.shape_count - arrived < 4:
                return False
            if abs(self.shape_stamps_ns[-1] - since_ns) > 60e9:
                return True     # a replayed export keeps its own clock: arrivals only
            return sum(1 for t in self.shape_stamps_ns if t > since_ns) > 3
        self.spin_until(fresh, 30.0, 'shapes from shape_node', check)

    def wait_for_supervisor_shapes(self, check=None, timeout_s: float = 30.0) -> None:
        """Until the supervisor reports, after this call, a shape and no `shape_timeout`.

        Shapes reaching this client say nothing of the supervisor's own subscription: DDS
        matches each publisher-subscriber pair on its own, so after a shape_node restart
        the supervisor can see the new node a second or more later than we do. A trial
        that spins the drill in that gap trips `shape_timeout` at step 0.
        """
        since_ns = time.time_ns()

        def seen() -> bool:
            stamp_ns, values = self._supervisor
            return (stamp_ns > since_ns and values.get('shape age [s]', 'never') != 'never'
                    and 'shape_timeout' not in values.get('conditions', ''))
        self.spin_until(seen, timeout_s, 'the supervisor to see shapes', check)

    def destroy(self) -> None:
        self.node.destroy_node()
