"""The supervisor node in process over real DDS, against a test-side drive that misbehaves.

The drive here is the test's own node serving `fake_drive/stop` and `fake_drive/estop`
and publishing joint_states, so that the stop can be refused or left unanswered, and the
drill can keep spinning after a stop: the cases the real drive_node rarely produces.
"""
from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from rclpy.executors import MultiThreadedExecutor, SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from std_srvs.srv import Trigger

from ctsdr_tools.interlocks import InterlockError
from ros_helpers import spin_until

pytestmark = pytest.mark.ros
REPO_ROOT = Path(__file__).resolve().parents[1]
EVENTS = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE,
                    durability=DurabilityPolicy.TRANSIENT_LOCAL)


class FakeDrive:
    def __init__(self, context, *, stop_answer: str = 'ok', drill_rad_s: float = 0.0) -> None:
        from rclpy.node import Node
        self.node = Node('fake_drive', context=context)
        self.stop_calls: list[float] = []
        self.estop_calls: list[float] = []
        self.stop_answer = stop_answer
        self.drill_rad_s = drill_rad_s
        self.events: list[dict] = []
        self.node.create_service(Trigger, '~/stop', self._stop)
        self.node.create_service(Trigger, '~/estop', self._estop)
        self._joints = self.node.create_publisher(JointState, 'joint_states', 10)
        self.node.create_timer(0.02, self._publish_joints)
        self.node.create_subscription(String, 'supervisor/events',
                                      lambda m: self.events.append(json.loads(m.data)), EVENTS)

    def _stop(self, _req, res):
        self.stop_calls.append(time.monotonic())
        if self.stop_answer == 'late' and self.drill_rad_s > 0.0:   # late once armed only
            time.sleep(3.0)           # a drive whose executor is stuck (MultiThreadedExecutor)
        res.success = self.stop_answer != 'refuse'
        res.message = 'refused by the test' if self.stop_answer == 'refuse' else 'stopped'
        return res

    def _estop(self, _req, res):
        self.estop_calls.append(time.monotonic())
        res.success, res.message = True, 'e-stop latched'
        return res

    def _publish_joints(self) -> None:
        self._joints.publish(JointState(name=['ctsdr_insertion', 'ctsdr_drill'],
                                        position=[0.0, 0.0], velocity=[0.0, self.drill_rad_s]))


def supervisor(context, **overrides):
    from ctsdr_tools.supervisor_node import SupervisorNode
    params = {'drive_node': 'fake_drive', 'interrogator_state_topic': '', **overrides}
    return SupervisorNode(context=context, parameter_overrides=[
        Parameter(k, value=v) for k, v in params.items()])


def await_round_trips(executor, node, timeout_s: float = 10.0) -> None:
    """Block until the supervisor's stop and e-stop clients each got a reply to a call."""
    for client in (node._stop_client, node._estop_client):
        assert spin_until(executor, client.service_is_ready, timeout_s), client.srv_name
        deadline = time.monotonic() + timeout_s
        while True:
            future = client.call_async(Trigger.Request())
            if spin_until(executor, future.done, 2.0):
                break
            future.cancel()                    # the request or its reply was lost: again
            assert time.monotonic() < deadline, f'no reply from {client.srv_name}'


def shutdown_and_check(executor: MultiThreadedExecutor, *nodes) -> None:
    """Wait for the callbacks still in the executor's pool, stop it, destroy the nodes, and
    fail on any exception a callback raised.

    rclpy 7.1.6's Executor.shutdown does not wait for callbacks in flight (it checks
    `_is_shutdown` right after setting it), and it destroys the executor's guard condition,
    which a pool callback still running triggers unguarded once it has taken its work
    (executors.py `handler`): InvalidHandle "cannot use Destroyable because destruction was
    requested". Hence the pool first (no one spins any more, so nothing new is submitted),
    then the executor. A pool callback's exception is fetched only by a later spin_once;
    after the last one it stayed in its Future and surfaced only as "The following
    exception was never retrieved: ..." at interpreter exit of the suite, naming no test.
    Here it fails this one."""
    executor._executor.shutdown(wait=True)
    executor.shutdown()
    errors = [repr(f.exception()) for f in executor._futures
              if f.done() and f.exception() is not None]
    executor._futures.clear()
    for node in nodes:
        node.destroy_node()
    assert errors == [], f'callbacks raised: {errors}'


def kinds(events: list[dict]) -> list[str]:
    return [e['event'] for e in events]


@pytest.mark.parametrize('answer', ['refuse', 'late'])
def test_a_failed_or_late_stop_is_escalated_to_the_estop(rclpy_context, answer) -> None:
    drive = FakeDrive(rclpy_context, stop_answer=answer, drill_rad_s=0.0)   # not armed yet
    # 'refuse': a stop timeout no loaded CI box reaches, so the refusal itself escalates;
    # 'late': the 0.3 s default against a drive that answers after 3 s
    node = supervisor(rclpy_context, restop_after_s=30.0,     # restops are tested below
                      stop_timeout_s=5.0 if answer == 'refuse' else 0.3)
    executor = MultiThreadedExecutor(num_threads=3, context=rclpy_context)
    executor.add_node(drive.node)
    executor.add_node(node)
    try:
        # Arm only once both of the supervisor's own clients have had an answer back: a
        # server being discovered (service_is_ready) does not mean its reply reaches this
        # client yet, and a reply lost then turns 'refuse' into a timeout.
        await_round_trips(executor, node)
        drive.stop_calls.clear()
        drive.estop_calls.clear()
        drive.drill_rad_s = 30.0
        # the drill spins and no shape ever comes: armed, then shape_timeout
        assert spin_until(executor, lambda: drive.estop_calls, 10.0), kinds(drive.events)
        assert len(drive.stop_calls) == 1
        assert spin_until(executor, lambda: 'stopped' in kinds(drive.events), 5.0)
        trip = next(e for e in drive.events if e['event'] == 'trip')
        stopped = next(e for e in drive.events if e['event'] == 'stopped')
        assert trip['cause'] == 'shape_timeout' and trip['value'] == 'never'
        assert stopped['action'] == 'estop' and stopped['ok']
        assert ('refused by the test' if answer == 'refuse' else 'within 0.3 s') in \
            stopped['reason']
        if answer == 'late':
            # after the 0.3 s timeout, and without waiting for the stop: 'within 0.3 s' above
            # is the reason given only while the stop's call is still open, and the drive
            # answers after 3 s (a loaded box may be late on the timeout, not by that much)
            assert 0.3 <= stopped['escalated_after_s'] < 3.0, stopped
    finally:
        shutdown_and_check(executor, node, drive.node)


def test_no_drive_services_is_reported_not_raised(rclpy_context) -> None:
    from rclpy.node import Node
    node = supervisor(rclpy_context, arming='always', drive_node='absent_drive')
    listener = Node('listener', context=rclpy_context)
    events: list[dict] = []
    listener.create_subscription(String, 'supervisor/events',
                                 lambda m: events.append(json.loads(m.data)), EVENTS)
    from diagnostic_msgs.msg import DiagnosticArray
    tripped: list[dict[str, str]] = []        # the supervisor's /diagnostics values once tripped
    listener.create_subscription(DiagnosticArray, '/diagnostics', lambda m: tripped.extend(
        {kv.key: kv.value for kv in st.values} for st in m.status
        if st.hardware_id == 'supervisor' and st.message.startswith('TRIPPED')), 10)
    executor = SingleThreadedExecutor(context=rclpy_context)
    executor.add_node(node)
    executor.add_node(listener)
    try:
        assert spin_until(executor, lambda: 'stopped' in kinds(events), 10.0)
        stopped = next(e for e in events if e['event'] == 'stopped')
        assert stopped['action'] == 'none' and not stopped['ok']
        assert 'watchdog' in stopped['message']
        assert node.interlocks.tripped is not None
        # the trip comes first, as with a drive (review rv10b: 'stopped' had seq 1, 'trip' 2)
        assert spin_until(executor, lambda: 'trip' in kinds(events), 5.0)
        trip = next(e for e in events if e['event'] == 'trip')
        assert trip['seq'] < stopped['seq'], events
        # /diagnostics in the key style of every node (lowercase words, unit in brackets)
        assert spin_until(executor, lambda: tripped, 10.0)
        from ctsdr_shape.health import KEY_PATTERN
        values = tripped[-1]
        assert [k for k in values if not KEY_PATTERN.match(k)] == []
        assert values['trip cause'] == 'shape_timeout' and values['shape age [s]'] == 'never'
        assert {'tip error [m]', 'insertion speed [m/s]', 'drill speed [rad/s]'} <= set(values)
    finally:
        executor.shutdown()
        node.destroy_node()
        listener.destroy_node()


def test_drive_active_again_while_tripped_is_stopped_again(rclpy_context) -> None:
    drive = FakeDrive(rclpy_context, drill_rad_s=30.0)       # ignores the stop: keeps spinning
    node = supervisor(rclpy_context, restop_after_s=0.3)
    executor = SingleThreadedExecutor(context=rclpy_context)
    executor.add_node(drive.node)
    executor.add_node(node)
    try:
        assert spin_until(executor, lambda: len(drive.stop_calls) >= 3, 10.0)
        assert kinds(drive.events).count('restop') >= 2 and kinds(drive.events).count('trip') == 1
        gaps = [b - a for a, b in zip(drive.stop_calls, drive.stop_calls[1:], strict=False)]
        # not a storm of stops (the 50 Hz check would call every 20 ms): restop_after_s is
        # 0.3 s at the supervisor; measured here, where the calls arrive, DDS delays
        # shorten single gaps
        assert all(g >= 0.1 for g in gaps), gaps
        drive.drill_rad_s = 0.0
        count = len(drive.stop_calls)
        spin_until(executor, lambda: False, 1.0)
        assert len(drive.stop_calls) == count                 # still: no more stops
    finally:
        executor.shutdown()
        node.destroy_node()
        drive.node.destroy_node()


def test_config_file_loads_with_the_declared_types(rclpy_context) -> None:
    from ctsdr_tools.supervisor_node import SupervisorNode
    config = REPO_ROOT / 'config' / 'supervisor.yaml'
    values = yaml.safe_load(config.read_text())['supervisor']['ros__parameters']
    node = SupervisorNode(context=rclpy_context,
                          cli_args=['--ros-args', '--params-file', str(config)])
    try:
        for name, value in values.items():
            assert node.get_parameter(name).value == pytest.approx(value), name
        assert node.config.shape_timeout_s == 0.1 and node.config.tip_error_margin_m == 0.002
    finally:
        node.destroy_node()


@pytest.mark.parametrize(('overrides', 'message'), [
    ({'shape_timeout_s': -0.1}, r'shape_timeout_s = -0\.1: expected a finite number > 0'),
    ({'arming': 'later'}, r"arming = 'later': expected 'motion' or 'always'"),
    ({'stop_timeout_s': 0.0}, r'stop_timeout_s = 0\.0'),
])
def test_bad_parameters_are_refused_by_name(rclpy_context, overrides, message) -> None:
    with pytest.raises(InterlockError, match=message):
        supervisor(rclpy_context, **overrides)


def test_bad_parameter_exits_1_with_the_reason(ros_env) -> None:
    result = subprocess.run([sys.executable, '-m', 'ctsdr_tools.supervisor_node', '--ros-args',
                             '-p', 'tip_error_margin_m:=-1.0'], env=ros_env,
                            capture_output=True, text=True, timeout=60, check=False)
    assert result.returncode == 1
    assert 'supervisor: tip_error_margin_m = -1.0: expected a finite number > 0' in \
        result.stderr


def test_console_scripts_point_at_importable_mains() -> None:
    import importlib
    import re
    text = (REPO_ROOT / 'setup.py').read_text()
    for name, module, func in re.findall(r"'(\w+) = (ctsdr_tools\.\w+):(\w+)'", text):
        assert callable(getattr(importlib.import_module(module), func)), name

