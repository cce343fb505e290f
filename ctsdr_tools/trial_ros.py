"""The trial runner on the ROS graph: `ctsdr trial PROTOCOL.yaml` and `RosTrialRig`.

RosTrialRig is the thin ROS side of `ctsdr_tools.trial.TrialRunner`: it talks only to the
public interfaces of the nodes a bringup profile starts (drive_node's ~/home, ~/drill,
~/joint_command; the arm interface of docs/arm-interface.md; bag_recorder's parameters and
~/start, ~/stop; supervisor's ~/tripped, ~/events, ~/reset) and publishes the trial's
events on /trial_events. The rig itself comes from `ctsdr_tools.bringup.Rig` (the same
profile code as `ctsdr bringup`): a tube change restarts mock_odisi (sim: the simulated
tube) and shape_node (its planned trajectory) with the tube's parameters.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

from ctsdr_tools.bringup import EXIT_CONFIG, BringupError, ConfigError, Rig, RigFailure
from ctsdr_tools.demo_rig import RigError
from ctsdr_tools.trial import (
    Protocol,
    TrialAborted,
    TrialError,
    TrialRunner,
    Tube,
    load_protocol,
)

SIM_MAX_SPEED_MPS = 0.01        # drive_node's and sim_arm's ceiling for a sped-up sim


class RosTrialRig:
    def __init__(self, rig: Rig, *, out_dir: Path) -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from rclpy.signals import SignalHandlerOptions
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Bool, String
        from std_srvs.srv import Trigger

        from ctsdr_tools.demo_rig import RigClient
        self.rig, self.out_dir = rig, out_dir
        self.context = Context()
        domain = rig.group.env.get('ROS_DOMAIN_ID')
        rclpy.init(context=self.context, args=[], domain_id=int(domain) if domain else None,
                   signal_handler_options=SignalHandlerOptions.NO)
        self.client = RigClient(self.context)
        node = self.node = self.client.node
        reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        events = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                            durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self._events_pub = node.create_publisher(String, '/trial_events', events)
        self._arm_pub = node.create_publisher(JointState, '/sim_arm/tool_command', reliable)
        self._JointState = JointState
        self.arm_q = math.nan
        self.arm_state: dict[str, Any] = {}
        node.create_subscription(JointState, '/sim_arm/tool_state', self._on_tool, reliable)
        node.create_subscription(String, '/sim_arm/state',
                                 lambda m: setattr(self, 'arm_state', json.loads(m.data)),  # type: ignore[attr-defined]
                                 latched)
        self.tripped = False
        self.trip_cause = ''
        node.create_subscription(Bool, '/supervisor/tripped',
                                 lambda m: setattr(self, 'tripped', bool(m.data)),  # type: ignore[attr-defined]
                                 latched)
        node.create_subscription(String, '/supervisor/events', self._on_supervisor_event, events)
        self._bag_start = node.create_client(Trigger, '/bag_recorder/start')
        self._bag_stop = node.create_client(Trigger, '/bag_recorder/stop')
        self._sup_reset = node.create_client(Trigger, '/supervisor/reset')
        self._arm_stop = node.create_client(Trigger, '/sim_arm/stop')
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
        shape = {'planned_enabled': 'true', 'planned_radius_m': repr(tube.radius_m),
                 'planned_straight_m': repr(protocol.arm_straight_m)}
        if 'mock_odisi' in self.rig.running:
            self.rig.reconfigure('mock_odisi', {'tube_radius_m': repr(tube.radius_m)})
        self.rig.reconfigure('shape_node', shape)
        self.client.wait_for_drive(self.rig.poll)
        self.client.wait_for_shapes(self.rig.poll)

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
            self.client.spin_until(lambda: math.isfinite(self.arm_q), 30.0, 'sim_arm/tool_state',
                                   self.rig.poll)
        self.move_arm(0.0, 0.005, check=self.rig.poll)   # at rest, drill off: no trip check

    def start_bag(self, metadata: dict[str, str]) -> str:
        from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
        from rcl_interfaces.srv import SetParameters
        client = self.node.create_client(SetParameters, '/bag_recorder/set_parameters')
        try:
            self.client.spin_until(client.service_is_ready, 30.0, 'bag_recorder parameters',
                                   self.rig.poll)
            request = SetParameters.Request(parameters=[
                Parameter(name=k, value=ParameterValue(type=ParameterType.PARAMETER_STRING,
                                                       string_value=v))
                for k, v in metadata.items()])
            future = client.call_async(request)
            self.client.spin_until(future.done, 10.0, 'bag_recorder parameters', self.rig.poll)
            refused = [r.reason for r in future.result().results if not r.successful]
            if refused:
                raise TrialError(f'bag_recorder refused the trial metadata: {refused}')
        finally:
            self.node.destroy_client(client)
        # the recorder's one executor also takes every recorded topic: on a loaded box its
        # answer waits behind them (seen > 10 s at load average 24 on 2 cores)
        message = self._call(self._bag_start, 'bag_recorder/start', timeout_s=30.0)
        self._recorder_restarts = self.rig.restarts('bag_recorder')
        return message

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
        check = check or self._check
        c = self.client
        # a goal published before discovery matched the arm would be lost: wait for the
        # arm's subscription and its latched state first
        c.spin_until(lambda: self._arm_pub.get_subscription_count() > 0 and 'goal_id' in self.arm_state,
                     30.0, 'the arm to subscribe to its tool_command', check)
        goal = self.arm_state.get('goal_id', 0)
        refusals = self.arm_state.get('refusals', 0)
        command = self._JointState(name=['tool_axis'], position=[q_m], velocity=[speed_mps])
        self._arm_pub.publish(command)
        distance = abs(q_m - self.arm_q) if math.isfinite(self.arm_q) else 0.05
        c.spin_until(lambda: self.arm_state.get('goal_id', 0) > goal or
                     self.arm_state.get('refusals', 0) > refusals, 10.0, 'sim_arm to take the goal',
                     check)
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
        self.client.destroy()
        self.context.try_shutdown()


# --- the `ctsdr trial` verb -----------------------------------------------------------------------

def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('protocol', type=Path, help='protocol YAML (config/protocols/)')
    parser.add_argument('--profile', choices=('sim', 'lab'), default='sim')
    parser.add_argument('--firmware', action='store_true', help='sim: the sketch under simavr')
    parser.add_argument('--yes', action='store_true',
                        help='non-interactive: every operator prompt is confirmed, but never '
                             'the reset of a supervisor trip (on_trip: pause then aborts)')
    parser.add_argument('--time-scale', type=float, default=1.0,
                        help='sim only: speeds x K, durations / K (speed capped at 10 mm/s)')
    parser.add_argument('--tubes', nargs='*', default=[], help='only these tubes (names)')
    parser.add_argument('--repeats', type=int, default=None, help='override the protocol')
    parser.add_argument('--set', dest='overrides', action='append', default=[],
                        metavar='NODE.PARAM=VALUE', help='as for ctsdr bringup')
    parser.add_argument('--out', type=Path, default=None,
                        help='bags, logs and the table (default out/trial-TIME)')


def run(args: argparse.Namespace) -> int:
    try:
        protocol = load_protocol(args.protocol)
    except TrialError as exc:
        print(f'ctsdr trial: {exc}', file=sys.stderr)
        return 2
    if args.profile == 'lab' and args.time_scale != 1.0:
        print('ctsdr trial: --time-scale is for the sim profile only', file=sys.stderr)
        return 2
    out = args.out or Path('out') / f'trial-{time.strftime("%Y%m%d-%H%M%S")}'
    bags_dir = (out / 'bags').resolve()
    overrides = [f'bag_recorder.output_folder={bags_dir}']
    if args.profile == 'sim':
        speed = protocol.speed_mps * args.time_scale
        if speed > SIM_MAX_SPEED_MPS:
            print(f'ctsdr trial: --time-scale {args.time_scale:g} gives {speed * 1e3:.1f} mm/s, '
                  f'above {SIM_MAX_SPEED_MPS * 1e3:.0f} mm/s', file=sys.stderr)
            return 2
        overrides += [f'drive_node.max_speed_mps={SIM_MAX_SPEED_MPS}',
                      f'sim_arm.max_speed_mps={SIM_MAX_SPEED_MPS}']
    overrides += args.overrides

    def confirm(text: str) -> bool:
        if args.yes:
            print(f'[trial] operator: {text} -- confirmed (--yes)', flush=True)
            return True
        answer = input(f'[trial] operator: {text}. Done? [y/N] ')
        return answer.strip().lower() in ('y', 'yes')

    code = 0
    try:
        with Rig(args.profile, log_dir=out / 'logs', overrides=overrides,
                 firmware=args.firmware) as rig:
            ros = RosTrialRig(rig, out_dir=out)
            try:
                runner = TrialRunner(ros, protocol, time_scale=args.time_scale, confirm=confirm,
                                     interactive=not args.yes)
                runner.run(tubes=args.tubes, repeats=args.repeats)
            except TrialAborted as exc:
                print(f'ctsdr trial: aborted: {exc}', file=sys.stderr)
                code = 3
            finally:
                ros.close()
    except RigFailure as exc:
        print(f'ctsdr trial: {exc}', file=sys.stderr)
        return exc.code
    except ConfigError as exc:        # a bad parameter file or --set: as `ctsdr bringup`
        print(f'ctsdr trial: {exc}', file=sys.stderr)
        return EXIT_CONFIG
    except (BringupError, TrialError, RigError) as exc:
        print(f'ctsdr trial: {exc}', file=sys.stderr)
        return 1
    bags = sorted(p for p in bags_dir.iterdir() if p.is_dir()) if bags_dir.is_dir() else []
    print(f'[trial] bags in {bags_dir}: {len(bags)}', flush=True)
    if bags and code == 0:
        return evaluate_table(protocol, bags, out)
    return code


def evaluate_table(protocol: Protocol, bags: list[Path], out: Path) -> int:
    """`ctsdr evaluate` over the trial bags (drilled radius as truth where the protocol has it)."""
    from ctsdr_bag.verbs import evaluate as verb
    parser = argparse.ArgumentParser()
    verb.add_arguments(parser)
    drilled = {t.drilled_radius_m for t in protocol.tubes if t.drilled_radius_m}
    truth = ['--truth', 'radius', repr(drilled.pop())] if len(drilled) == 1 else []
    args = parser.parse_args([*map(str, bags), *truth, '--paper',
                              '--markdown', str(out / 'table.md'),
                              '--trials-csv', str(out / 'trials.csv')])
    return verb.run(args)
