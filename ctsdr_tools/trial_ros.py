"""The trial runner on the ROS graph: `ctsdr trial PROTOCOL.yaml...`, `RosTrialRig` and
`run_trial_set` (which `ctsdr demo` calls too: one code path for the lab and the demo).

RosTrialRig is the thin ROS side of `ctsdr_tools.trial.TrialRunner`: it talks only to the
public interfaces of the nodes a bringup profile starts (drive_node's ~/home, ~/drill,
~/joint_command; the arm interface of docs/arm-interface.md, under the names of
config/arm_interface.yaml; bag_recorder's parameters and ~/start, ~/stop; supervisor's
~/tripped, ~/events, ~/reset) and publishes the trial's events on /trial_events. The rig
itself comes from `ctsdr_tools.bringup.Rig` (the same profile code as `ctsdr bringup`): a
tube change restarts mock_odisi (sim: the simulated tube, and for a protocol with a
phantom its drilling mode with the tube's drilled radius) and sets shape_node's planned
trajectory on the running node (`Protocol.plan_radius_m`, the drilled radius in a
drilling trial; kept by the rig for a crash restart). After the trials, `evaluate_table`
evaluates every bag against its own truth (drilling: the drilled radius; free bending:
the plan), prints the Table-I style table beside the paper's figures and `write_figures`
draws ctsdr_bag.plot's figures.
"""
from __future__ import annotations

import argparse
import json
import math
import re
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ctsdr_tools.bringup import EXIT_CONFIG, BringupError, ConfigError, Rig, RigFailure, config_dir
from ctsdr_tools.trial import (
    Protocol,
    TrialAborted,
    TrialError,
    TrialResult,
    TrialRunner,
    Tube,
    load_protocol,
    read_yaml,
)

PARAMETER_RESEND_S = 3.0        # a SetParameters left unanswered this long is sent again
SIM_MAX_SPEED_MPS = 0.01        # drive_node's and sim_arm's ceiling for a sped-up sim
SIM_MAX_ACCEL_MPS2 = 0.1        # drive_node's ceiling (accel_mps2)
SIM_MAX_DRILL_ACCEL_RAD_S2 = 2000.0 * 2.0 * math.pi / 60.0   # the device's 2000 rpm/s
DRIVE_ACCEL_MPS2 = 0.01         # config/drive_node.yaml: accel_mps2
DRIVE_DRILL_ACCEL_RAD_S2 = 640.0 * 2.0 * math.pi / 60.0      # ... drill_accel_rad_s2


@dataclass(frozen=True)
class ArmInterface:
    """The full names under which the arm serves docs/arm-interface.md.

    Read from config/arm_interface.yaml (`ArmInterface.load`): `node` (default sim_arm)
    gives /NODE/tool_command, /NODE/tool_state, /NODE/state and /NODE/stop; each can be
    named outright instead, so a lab adapter serves the interface under its own names."""

    tool_command: str = '/sim_arm/tool_command'
    tool_state: str = '/sim_arm/tool_state'
    state: str = '/sim_arm/state'
    stop: str = '/sim_arm/stop'

    @classmethod
    def from_mapping(cls, data: Any, where: str = 'arm_interface') -> 'ArmInterface':
        if not isinstance(data, dict):
            raise TrialError(f'{where}: expected a mapping with node and optional names')
        known = ('node', 'tool_command', 'tool_state', 'state', 'stop')
        unknown = set(data) - set(known)
        if unknown:
            raise TrialError(f'{where}: unknown keys {sorted(unknown)} (known: {list(known)})')
        for key in known:
            if not isinstance(data.get(key, ''), str):
                raise TrialError(f'{where}: {key} must be a string, got {data[key]!r}')
        node = data.get('node') or 'sim_arm'
        if not _ros_name(node.lstrip('/')):
            raise TrialError(f'{where}: node {node!r} is not a valid ROS name')
        names = {}
        for key in known[1:]:
            name = data.get(key) or f'/{node.strip("/")}/{key}'
            if not name.startswith('/') or not _ros_name(name[1:]):
                raise TrialError(f'{where}: {key} {name!r}: expected an absolute ROS name '
                                 '(/adapter/tool_command)')
            names[key] = name
        return cls(**names)

    @classmethod
    def load(cls, path: Path) -> 'ArmInterface':
        """The names in `path` (top-level key arm_interface); a missing file is an error."""
        data = read_yaml(path)
        if not isinstance(data, dict) or 'arm_interface' not in data:
            raise TrialError(f'{path}: expected a top-level key arm_interface')
        return cls.from_mapping(data['arm_interface'], f'{path}: arm_interface')


def _ros_name(name: str) -> bool:
    return re.fullmatch(r'[A-Za-z_][A-Za-z0-9_]*(/[A-Za-z_][A-Za-z0-9_]*)*', name) is not None


def tube_parameters(protocol: Protocol, tube: Tube) -> tuple[dict[str, str], dict[str, str]]:
    """(mock_odisi, shape_node) parameters for a tube change, as `-p` values.

    shape_node's plan is `protocol.plan_radius_m(tube)` (drilling: the drilled radius), so
    its live tip_error and the supervisor's margin watch the path the tube follows. The
    mock (sim) bends along the tube and, with a phantom, drills: its drilling mode with
    the tube's drilled radius. Every drilling parameter is given, so a free-bending tube
    after a drilling one bends freely again (a restart keeps earlier `-p` values)."""
    drilling = bool(protocol.phantom)
    drilled = tube.drilled_radius_m if drilling and tube.drilled_radius_m is not None else -1.0
    mock = {'tube_radius_m': repr(tube.radius_m), 'drilling': 'true' if drilling else 'false',
            'drilled_radius_m': repr(drilled)}
    shape = {'planned_enabled': 'true', 'planned_radius_m': repr(protocol.plan_radius_m(tube)),
             'planned_straight_m': repr(protocol.arm_straight_m)}
    return mock, shape


def _typed(text: str) -> float | bool:
    """A tube parameter as tube_parameters() gives it ('true', '0.046') as its ROS type."""
    if text in ('true', 'false'):
        return text == 'true'
    return float(text)


class RosTrialRig:
    def __init__(self, rig: Rig, *, out_dir: Path, arm: ArmInterface = ArmInterface()) -> None:
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Bool, String
        from std_srvs.srv import Trigger

        from ctsdr_tools.rig_client import RigClient
        self.rig, self.out_dir, self.arm = rig, out_dir, arm
        # the rig's own participant, which every node met while it started: a participant
        # of our own would join the running rig (Rig.start says why that stalls the nodes)
        self.context = rig.context
        self.client = RigClient(self.context)
        node = self.node = self.client.node
        reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        events = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                            durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self._events_pub = node.create_publisher(String, '/trial_events', events)
        self._arm_pub = node.create_publisher(JointState, arm.tool_command, reliable)
        self._JointState = JointState
        self.arm_q = math.nan
        self.arm_state: dict[str, Any] = {}
        node.create_subscription(JointState, arm.tool_state, self._on_tool, reliable)
        node.create_subscription(String, arm.state,
                                 lambda m: setattr(self, 'arm_state', json.loads(m.data)),  # type: ignore[attr-defined]
                                 latched)
        self.tripped = False
        self.trip_cause = ''
        self.parameter_resends = 0      # SetParameters requests sent again (no answer came)
        node.create_subscription(Bool, '/supervisor/tripped',
                                 lambda m: setattr(self, 'tripped', bool(m.data)),  # type: ignore[attr-defined]
                                 latched)
        node.create_subscription(String, '/supervisor/events', self._on_supervisor_event, events)
        from rcl_interfaces.srv import SetParameters
        # made once, here: a client made per trial waits for DDS discovery every time
        # (seconds on a loaded machine); this one is matched while the rig homes
        self._bag_params = node.create_client(SetParameters, '/bag_recorder/set_parameters')
        self._shape_params = node.create_client(SetParameters, '/shape_node/set_parameters')
        self._mock_params = node.create_client(SetParameters, '/mock_odisi/set_parameters')
        self._bag_start = node.create_client(Trigger, '/bag_recorder/start')
        self._bag_stop = node.create_client(Trigger, '/bag_recorder/stop')
        self._sup_reset = node.create_client(Trigger, '/supervisor/reset')
        self._arm_stop = node.create_client(Trigger, arm.stop)
        self._zero = node.create_client(Trigger, '/drive_node/zero')
        self._drive_reset = node.create_client(Trigger, '/drive_node/reset')
        self._Trigger = Trigger
        self.bags: list[Path] = []
        self._recorder_restarts = 0

    # -- callbacks ------------------------------------------------------------------------------
    def _on_tool(self, msg) -> None:
        if msg.position:
            self.arm_q = float(msg.position[0])

    def _on_supervisor_event(self, msg) -> None:
        try:
            event = json.loads(msg.data)
        except ValueError:
            return
        if event.get('event') == 'trip':
            self.trip_cause = str(event.get('cause') or event.get('detail') or 'trip')

    def _check(self) -> None:
        self.rig.poll()
        if self.tripped:
            raise TrialAborted(f'supervisor tripped ({self.trip_cause or "see /diagnostics"})')
        # Faults the supervisor does not watch, but that end a trial all the same: the
        # drive's link lost (the device's comm watchdog stops drill and stage; the trial
        # must not wait out a move that no longer happens), and a recorder that died and
        # was restarted (the trial's bag is cut short: `ctsdr bag recover` it).
        values = self.client._device[1]
        if values.get('node state') in ('FAULT', 'DISCONNECTED'):
            raise TrialAborted(f"drive link lost ({values.get('node state')}: "
                               f"{values.get('last error', '')})")
        if self.rig.restarts('bag_recorder') > self._recorder_restarts:
            raise TrialAborted('bag_recorder died mid-trial; recover the bag with '
                               '`ctsdr bag recover`')

    def _call(self, client, what: str, timeout_s: float = 10.0, *,
              expected_alarm: str | None = None):
        c = self.client
        c.spin_until(client.service_is_ready, 30.0, client.srv_name, self.rig.poll,
                     expected_alarm=expected_alarm)
        future = client.call_async(self._Trigger.Request())
        c.spin_until(future.done, timeout_s, f'{what} to answer', self.rig.poll,
                     expected_alarm=expected_alarm)
        response = future.result()
        if not response.success:
            raise TrialError(f'{what} refused: {response.message}')
        return response.message

    # -- TrialRig -------------------------------------------------------------------------------
    def prepare_tube(self, protocol: Protocol, tube: Tube) -> None:
        mock, shape = tube_parameters(protocol, tube)
        # shape_node's plan is set on the running node, not by a restart: a freshly started
        # shape_node stalls for more than the 100 ms shape timeout in its first seconds on
        # a loaded box, which tripped the first step. The rig keeps the values too, so a
        # crashed shape_node restarted by bringup comes back with this tube's plan.
        self.rig.remember_parameters('shape_node', shape)
        self._set_parameters('_shape_params', 'shape_node',
                             {k: _typed(v) for k, v in shape.items()})
        if 'mock_odisi' in self.rig.running:
            # sim: the mounted tube changes, on the running mock (a restarted one would be a
            # new participant joining the rig: Rig.start says why that stalls the nodes)
            self.rig.remember_parameters('mock_odisi', mock)
            self._set_parameters('_mock_params', 'mock_odisi',
                                 {k: _typed(v) for k, v in mock.items()})
        self.client.wait_for_drive(self.rig.poll)
        self.client.wait_for_shapes(self.rig.poll)
        if 'supervisor' in self.rig.running:
            # the step after this spins the drill: the supervisor must see the new chain too
            self.client.wait_for_supervisor_shapes(self.rig.poll)

    def home(self) -> None:
        if self.rig.profile == 'sim':
            # sim_stage's carriage position is known (start_mm): zero there. The drive boots
            # in ALARM NOT_HOMED, which the zero clears; a latched e-stop (an earlier trip)
            # is cleared by the reset first.
            for attempt in range(5):
                try:
                    try:
                        self._call(self._drive_reset, 'drive_node/reset',
                                   expected_alarm='NOT_HOMED')
                    except TrialError:
                        pass            # nothing latched
                    zeroed = time.monotonic()
                    self._call(self._zero, 'drive_node/zero', expected_alarm='NOT_HOMED')
                    # a status report sent before the zero may still arrive after it and
                    # show the boot alarm: wait for one that shows the drive IDLE
                    self.client.spin_until(
                        lambda: self.client.device_state_since(zeroed) == 'IDLE', 10.0,  # noqa: B023
                        'the drive IDLE after the zero', self.rig.poll,
                        expected_alarm='NOT_HOMED')
                    break
                except TrialError:
                    if attempt == 4:
                        raise
                    self.client.spin_for(0.5)
        else:
            self.client.home(self.rig.poll)
        if not math.isfinite(self.arm_q):
            self.client.spin_until(lambda: math.isfinite(self.arm_q), 30.0, self.arm.tool_state,
                                   self.rig.poll)
        self.move_arm(0.0, 0.005, check=self.rig.poll)   # at rest, drill off: no trip check

    def _set_parameters(self, client_attr: str, node: str,
                        values: dict[str, str | float | bool]) -> None:
        """One SetParameters call (all values at once) through the client `self.<client_attr>`;
        a refusal is a TrialError."""
        from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
        from rcl_interfaces.srv import SetParameters

        def value(v: str | float | bool) -> ParameterValue:
            if isinstance(v, bool):
                return ParameterValue(type=ParameterType.PARAMETER_BOOL, bool_value=v)
            if isinstance(v, float):
                return ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=v)
            return ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=v)
        client = getattr(self, client_attr)
        self.client.spin_until(client.service_is_ready, 30.0, f'{node} parameters',
                               self.rig.poll)
        request = SetParameters.Request(parameters=[
            Parameter(name=k, value=value(v)) for k, v in values.items()])
        # Setting the same values again is harmless, so a request left unanswered is sent
        # again: Fast DDS can drop the answer to a client's first request to a node that has
        # just (re)started (docs/drive.md, "Calling these services"). From the third resend
        # on they go through a new client (endpoints matched afresh): a defence kept from
        # when a restarted bag_recorder answered none for 30 s (that was the recorder dying
        # in ~/start, since fixed in ctsdr_bag/recorder.py).
        sent = [client.call_async(request), time.monotonic(), 0]

        def answered() -> bool:
            if sent[0].done():
                return True
            if time.monotonic() - sent[1] > PARAMETER_RESEND_S:
                current = getattr(self, client_attr)
                current.remove_pending_request(sent[0])
                if sent[2] == 2:
                    self.node.destroy_client(current)
                    current = self.node.create_client(SetParameters, current.srv_name)
                    setattr(self, client_attr, current)
                sent[:] = [current.call_async(request), time.monotonic(), sent[2] + 1]
                self.parameter_resends += 1
            return False
        self.client.spin_until(answered, 30.0, f'{node} parameters', self.rig.poll)
        refused = [r.reason for r in sent[0].result().results if not r.successful]
        if refused:
            raise TrialError(f'{node} refused {sorted(values)}: {refused}')

    def start_bag(self, metadata: dict[str, str]) -> str:
        self._set_parameters('_bag_params', 'bag_recorder', dict(metadata))
        # the recorder answers between its subscriptions' callbacks: slow on a loaded box
        message = self._call(self._bag_start, 'bag_recorder/start', timeout_s=30.0)
        self._recorder_restarts = self.rig.restarts('bag_recorder')
        # The trial's events must be in its bag. ~/start answers once the recorder matched
        # every publisher its graph shows (docs/bags.md, "What ~/start guarantees"); a
        # recorder just restarted may not have seen ours yet, and events sent before the
        # match would be missing from the bag: so wait until it is a reader of ours.
        self.client.spin_until(self._recorder_hears_events, 30.0,
                               'bag_recorder to subscribe to /trial_events', self.rig.poll)
        return message

    def _recorder_hears_events(self) -> bool:
        if self._events_pub.get_subscription_count() == 0:
            return False
        return any(info.node_name == 'bag_recorder'
                   for info in self.node.get_subscriptions_info_by_topic('/trial_events'))

    def stop_bag(self) -> str:
        from rclpy.duration import Duration as _Duration
        if self.rig.restarts('bag_recorder') > self._recorder_restarts:
            # the recorder that held this trial's bag is gone; its successor has none open
            raise TrialError('bag_recorder died during the trial: its bag was not closed '
                             '(`ctsdr bag recover BAG` makes it readable)')
        # The last events (trial_end) must be in the bag: the events topic is reliable, so
        # wait until every subscriber (the recorder) acknowledged them before closing it.
        self._events_pub.wait_for_all_acked(_Duration(seconds=2.0))
        message = self._call(self._bag_stop, 'bag_recorder/stop', timeout_s=30.0)
        if message.startswith('closed '):
            self.bags.append(Path(message[len('closed '):]))
        return message

    def set_drill(self, rad_s: float) -> None:
        self.client.set_drill(rad_s != 0.0, self._check)
        self.client.wait_drill(rad_s if rad_s else 0.0, self._check)

    def move_arm(self, q_m: float, speed_mps: float, check=None) -> None:
        from ctsdr_tools.rig_client import RigError
        check = check or self._check
        c = self.client
        # a goal published before discovery matched the arm would be lost: wait for the
        # arm's subscription and its latched state first
        c.spin_until(lambda: self._arm_pub.get_subscription_count() > 0
                     and 'goal_id' in self.arm_state,
                     30.0, f'the arm to subscribe to {self.arm.tool_command}', check)
        goal = self.arm_state.get('goal_id', 0)
        refusals = self.arm_state.get('refusals', 0)
        distance = abs(q_m - self.arm_q) if math.isfinite(self.arm_q) else 0.05

        def taken() -> bool:
            return (self.arm_state.get('goal_id', 0) > goal
                    or self.arm_state.get('refusals', 0) > refusals)
        # a goal is an absolute position (docs/arm-interface.md), so sending it again is
        # harmless: resent every 2 s until taken, 10 s in all
        for attempt in range(5):
            self._arm_pub.publish(self._JointState(name=['tool_axis'], position=[q_m],
                                                   velocity=[speed_mps]))
            try:
                c.spin_until(taken, 2.0, f'the arm ({self.arm.state}) to take the goal', check)
                break
            except RigError:
                if attempt == 4:
                    raise
        if self.arm_state.get('refusals', 0) > refusals:
            raise TrialError(f"arm refused the goal: {self.arm_state.get('last_refusal')}")
        c.spin_until(lambda: self.arm_state.get('state') == 'arrived', 10.0 + 2 * distance / speed_mps,
                     f'the arm at {q_m * 1e3:.1f} mm', check)

    def move_stage(self, q_m: float, speed_mps: float) -> None:
        self.client.move_to(q_m, speed_mps, self._check)

    def record(self, duration_s: float) -> dict[str, Any]:
        c = self.client
        t0, e0 = len(c.tip_errors), len(c.shape_errors)
        end = time.monotonic() + duration_s
        while time.monotonic() < end:
            self._check()
            c.spin_for(min(0.05, max(0.0, end - time.monotonic())))
        tips, shapes = c.tip_errors[t0:], c.shape_errors[e0:]
        def mean(values: list[float]) -> float | None:
            return float(sum(values) / len(values)) if values else None
        return {'tip_error_m': mean(tips), 'shape_error_m': mean(shapes), 'frames': len(tips)}

    def emit(self, event: dict[str, Any]) -> None:
        from std_msgs.msg import String
        self._events_pub.publish(String(data=json.dumps(event, allow_nan=False)))
        self.client.spin_for(0.0)

    def trip(self) -> str | None:
        self.client.spin_for(0.0)
        if self.tripped and not self.trip_cause:
            # ~/tripped and ~/events are two topics: the latched flag may come first; the
            # event naming the cause follows within ms (the bag's trip event names it)
            deadline = time.monotonic() + 1.0
            while not self.trip_cause and time.monotonic() < deadline:
                self.client.spin_for(0.02)
        return (self.trip_cause or 'tripped') if self.tripped else None

    def reset_trip(self) -> None:
        # refused while a cause still holds; a just-restarted shape_node may take the
        # supervisor's subscription a few seconds to match (DDS discovery)
        deadline = time.monotonic() + 20.0
        while True:
            try:
                self._call(self._sup_reset, 'supervisor/reset')
                break
            except TrialError:
                if time.monotonic() > deadline:
                    raise
                self.client.spin_for(0.5)
        self.client.spin_until(lambda: not self.tripped, 5.0, 'the supervisor to reset',
                               self.rig.poll)
        self.trip_cause = ''

    def stop_all(self) -> None:
        try:
            self.rig.stop_drive()
        finally:
            if self._arm_stop.service_is_ready():
                self._arm_stop.call_async(self._Trigger.Request())
                self.client.spin_for(0.1)

    def close(self) -> None:
        self.client.destroy()          # the context is the rig's: it ends with the rig


# --- a trial set: protocols run on one rig, then the table and the figures ----------------------

@dataclass(frozen=True)
class TrialJob:
    """One protocol of a trial set: which of its tubes (all when empty), how many repeats
    (the protocol's when None)."""

    protocol: Protocol
    tubes: tuple[str, ...] = ()
    repeats: int | None = None


@dataclass(frozen=True)
class TrialBag:
    """A closed trial bag and what it is to be evaluated against."""

    bag: Path
    protocol: Protocol
    tube: Tube

    def truth(self):
        """Drilling: the drilled radius (the paper's Table I, Sawbones rows); free
        bending: the plan (the tube's J)."""
        from ctsdr_bag.evaluate import Truth
        if self.protocol.phantom:
            radius = self.protocol.plan_radius_m(self.tube)
            return Truth('radius', radius_m=math.inf if radius == 0.0 else radius)
        return Truth('plan')


def sim_time_scale_overrides(jobs: Sequence[TrialJob], time_scale: float,
                             config: Path | None = None) -> list[str]:
    """--time-scale K on the sim: speeds x K (capped at SIM_MAX_SPEED_MPS), the stage's
    acceleration x K^2 and the drill's ramp x K (capped at what drive_node accepts), so
    every duration of a cycle is divided by K. TrialError when a speed goes over the cap."""
    for job in jobs:
        speed = job.protocol.speed_mps * time_scale
        if speed > SIM_MAX_SPEED_MPS:
            raise TrialError(f'--time-scale {time_scale:g} gives {speed * 1e3:.1f} mm/s for '
                             f'{job.protocol.name}, above {SIM_MAX_SPEED_MPS * 1e3:.0f} mm/s')
    out = [f'drive_node.max_speed_mps={SIM_MAX_SPEED_MPS}',
           f'sim_arm.max_speed_mps={SIM_MAX_SPEED_MPS}']
    if time_scale != 1.0:
        from ctsdr_tools.bringup import load_params_file
        drive = load_params_file((config or config_dir()) / 'drive_node.yaml', 'drive_node')
        accel = float(drive.get('accel_mps2', DRIVE_ACCEL_MPS2))                   # type: ignore[arg-type]
        drill = float(drive.get('drill_accel_rad_s2', DRIVE_DRILL_ACCEL_RAD_S2))   # type: ignore[arg-type]
        out += [f'drive_node.accel_mps2={min(SIM_MAX_ACCEL_MPS2, accel * time_scale ** 2)!r}',
                f'drive_node.drill_accel_rad_s2='
                f'{min(SIM_MAX_DRILL_ACCEL_RAD_S2, drill * time_scale)!r}']
    return out


def _bags_of(results: list[TrialResult], closed: list[Path], protocol: Protocol) -> list[TrialBag]:
    """Each trial's bag among the closed ones (named <trial_id>_<UTC time> by the recorder)."""
    out = []
    for result in results:
        mine = [bag for bag in closed if bag.name.startswith(result.trial_id + '_')]
        if not mine:
            raise TrialError(f'{result.trial_id}: the recorder closed no bag for it '
                             f'(closed: {", ".join(b.name for b in closed) or "none"})')
        out.append(TrialBag(mine[-1], protocol, result.tube))
    return out


def operator_confirm(text: str, *, yes: bool, read: Callable[[str], str] = input) -> bool:
    """The operator's answer to one prompt: only `y`/`yes` confirms.

    End of input (stdin closed or not a terminal, e.g. `ctsdr trial ... < /dev/null` or a
    pipe that ran dry) is a decline, so the trial aborts cleanly (exit 3, drill and stage
    stopped) instead of an EOFError traceback (exit 1)."""
    if yes:
        print(f'[trial] operator: {text} -- confirmed (--yes)', flush=True)
        return True
    try:
        answer = read(f'[trial] operator: {text}. Done? [y/N] ')
    except EOFError:
        print('\n[trial] operator: no answer (end of input): declined', flush=True)
        return False
    return answer.strip().lower() in ('y', 'yes')


def run_trial_set(jobs: Sequence[TrialJob], *, out: Path, profile: str = 'sim',
                  firmware: bool = False, yes: bool = False, time_scale: float = 1.0,
                  overrides: Sequence[str] = (), arm: ArmInterface | None = None,
                  prog: str = 'ctsdr trial', figures: bool = True) -> int:
    """Bring the rig up once, run every job's trials (one bag each), bring it down, then
    evaluate every bag against its own truth: the table (printed, OUT/table.md,
    OUT/table.csv, OUT/trials.csv) and the figures (OUT/figures). Exit code: 0; 1 rig,
    protocol or evaluation error; 2 bad options; 3 a trial aborted (no table); or the
    RigFailure's code (README "Bringup and trial runner")."""
    from ctsdr_bag.errors import BagError
    from ctsdr_tools.rig_client import RigError
    if profile == 'lab' and time_scale != 1.0:
        print(f'{prog}: --time-scale is for the sim profile only', file=sys.stderr)
        return 2
    for job in jobs:
        names = [t.name for t in job.protocol.tubes]
        if job.tubes and not set(job.tubes) & set(names):
            print(f'{prog}: {job.protocol.name} has no tube {" or ".join(job.tubes)} '
                  f'(its tubes: {", ".join(names)})', file=sys.stderr)
            return 2
    bags_dir = (out / 'bags').resolve()
    rig_overrides = [f'bag_recorder.output_folder={bags_dir}']
    try:
        if arm is None:
            arm = ArmInterface.load(config_dir() / 'arm_interface.yaml')
        if profile == 'sim':
            rig_overrides += sim_time_scale_overrides(jobs, time_scale)
    except (TrialError, BringupError) as exc:
        print(f'{prog}: {exc}', file=sys.stderr)
        return 2
    rig_overrides += list(overrides)

    def confirm(text: str) -> bool:
        return operator_confirm(text, yes=yes)

    started = time.monotonic()
    trial_bags: list[TrialBag] = []
    code = 0
    try:
        with Rig(profile, log_dir=out / 'logs', overrides=rig_overrides,
                 firmware=firmware) as rig:
            ros = RosTrialRig(rig, out_dir=out, arm=arm)
            try:
                for job in jobs:
                    runner = TrialRunner(ros, job.protocol, time_scale=time_scale,
                                         confirm=confirm, interactive=not yes)
                    results = runner.run(tubes=job.tubes, repeats=job.repeats)
                    trial_bags += _bags_of(results, ros.bags, job.protocol)
            except TrialAborted as exc:
                print(f'{prog}: aborted: {exc}', file=sys.stderr)
                code = 3
            finally:
                ros.close()
    except RigFailure as exc:
        print(f'{prog}: {exc}', file=sys.stderr)
        return exc.code
    except ConfigError as exc:        # a bad parameter file or --set: as `ctsdr bringup`
        print(f'{prog}: {exc}', file=sys.stderr)
        return EXIT_CONFIG
    except (BringupError, TrialError, RigError) as exc:
        print(f'{prog}: {exc}', file=sys.stderr)
        return 1
    bags = sorted(p for p in bags_dir.iterdir() if p.is_dir()) if bags_dir.is_dir() else []
    if code != 0 or not trial_bags:
        print(f'[trial] no table: bags in {bags_dir}: {len(bags)}; node logs in '
              f'{out / "logs"}', flush=True)
        return code
    print(f'[trial] {len(trial_bags)} trials in {time.monotonic() - started:.0f} s '
          '(bringup to shutdown); evaluating', flush=True)
    try:
        trials = evaluate_table(trial_bags, out)
        paths = write_figures(trials, trial_bags, out / 'figures') if figures else []
    except (BagError, OSError) as exc:
        print(f'{prog}: evaluation: {exc}', file=sys.stderr)
        return 1
    print(f'[trial] bags:    {bags_dir} ({len(trial_bags)}, one per trial)')
    print(f'[trial] table:   {out / "table.md"} (summary CSV {out / "table.csv"}, per trial and '
          f'step {out / "trials.csv"})')
    if paths:
        print(f'[trial] figures: {", ".join(str(p) for p in paths if p.suffix == ".png")} '
              '(and .svg)')
    print(f'[trial] logs:    {out / "logs"} (one per node)', flush=True)
    return 0


def evaluate_table(trial_bags: Sequence[TrialBag], out: Path, *,
                   log: Callable[[str], None] = print) -> list:
    """`ctsdr evaluate`'s evaluation of every bag against its own truth (TrialBag.truth),
    the summary with the paper's Table I beside the last step of every tube and truth,
    printed and written to OUT/table.md, OUT/table.csv and OUT/trials.csv."""
    from ctsdr_bag.evaluate import (EvaluationOptions, markdown_table, summarize,
                                    trials_report, write_summary_csv, write_trials_csv)
    from ctsdr_bag.errors import BagError
    from ctsdr_bag.verbs.evaluate import evaluate_bags
    trials = []
    for item in trial_bags:
        options = EvaluationOptions(truth=item.truth(), straight_m=item.protocol.arm_straight_m)
        trials += evaluate_bags([item.bag], options)
    rows = summarize(trials)
    if not rows:
        raise BagError('no insertion step with a deployed shape in the trial bags')
    # below the table, as `ctsdr evaluate` prints it: per trial, where its steps came from,
    # whether it is complete, its truth
    table = markdown_table(rows, with_paper=True) + '\n\n' + trials_report(trials)
    log('\nTip and shape error per insertion step (mean over the step\'s frames and the '
        'trials; [% of the deployed length d]); the paper\'s Table I beside the last step '
        '(figures as printed, [% of its 45 mm])')
    log(table)
    out.mkdir(parents=True, exist_ok=True)
    (out / 'table.md').write_text(table + '\n')
    write_summary_csv(rows, out / 'table.csv')
    write_trials_csv(trials, out / 'trials.csv')
    return trials


def write_figures(trials: list, trial_bags: Sequence[TrialBag], folder: Path) -> list[Path]:
    """ctsdr_bag.plot's figures; every trial's truth curve is its own (drilled or plan)."""
    from ctsdr_bag.evaluate import Truth
    from ctsdr_bag.plot import make_figures
    straight = trial_bags[0].protocol.arm_straight_m if trial_bags else 0.015
    return make_figures(trials, folder, Truth('plan'), straight)


# --- the `ctsdr trial` verb -----------------------------------------------------------------------

def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('protocols', type=Path, nargs='+', metavar='PROTOCOL',
                        help='protocol YAML (config/protocols/); several run in turn on one rig')
    parser.add_argument('--profile', choices=('sim', 'lab'), default='sim')
    parser.add_argument('--firmware', action='store_true', help='sim: the sketch under simavr')
    parser.add_argument('--yes', action='store_true',
                        help='non-interactive: every operator prompt is confirmed, but never '
                             'the reset of a supervisor trip (on_trip: pause then aborts)')
    parser.add_argument('--time-scale', type=float, default=1.0,
                        help='sim only: speeds x K, durations / K (speed capped at 10 mm/s)')
    parser.add_argument('--tubes', nargs='*', default=[],
                        help='only these tubes (names) of every protocol')
    parser.add_argument('--repeats', type=int, default=None, help='override the protocols')
    parser.add_argument('--set', dest='overrides', action='append', default=[],
                        metavar='NODE.PARAM=VALUE', help='as for ctsdr bringup')
    parser.add_argument('--arm-config', type=Path, default=None,
                        help='the arm interface names (default config/arm_interface.yaml)')
    parser.add_argument('--no-figures', action='store_true', help='the table only')
    parser.add_argument('--out', type=Path, default=None,
                        help='bags, logs, table and figures (default out/trial-TIME)')


def run(args: argparse.Namespace) -> int:
    try:
        jobs = [TrialJob(load_protocol(path), tuple(args.tubes), args.repeats)
                for path in args.protocols]
        arm = ArmInterface.load(args.arm_config) if args.arm_config else None
    except TrialError as exc:
        print(f'ctsdr trial: {exc}', file=sys.stderr)
        return 2
    if args.repeats is not None and args.repeats < 1:
        print(f'ctsdr trial: --repeats must be >= 1, got {args.repeats}', file=sys.stderr)
        return 2
    out = args.out or Path('out') / f'trial-{time.strftime("%Y%m%d-%H%M%S")}'
    return run_trial_set(jobs, out=out, profile=args.profile, firmware=args.firmware,
                         yes=args.yes, time_scale=args.time_scale, overrides=args.overrides,
                         arm=arm, figures=not args.no_figures)
