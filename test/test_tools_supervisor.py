"""The supervisor against the simulated rig: real processes, real DDS, a real pty and TCP.

sim_stage (in process, or the firmware under simavr) + drive_node + mock_odisi + odisi_node
+ shape_node + supervisor, each its own process (ctsdr_tools.bringup.ProcessGroup). The
tests kill shape_node with SIGKILL mid-move with the drill on, publish a tip error beyond
the margin, and check that the trip stops drill and stage, is latched, and is reset only
once its cause is gone. The kill test prints the stop times docs/safety.md states.
"""
from __future__ import annotations

import json
import math
import os
import signal
import time
from contextlib import contextmanager
from pathlib import Path
from collections.abc import Iterator

import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool, Float64, String
from std_srvs.srv import SetBool, Trigger

from ctsdr_drive import protocol as P
from ctsdr_tools.bringup import MOCK_ODISI_LISTENING, ProcessGroup, start_mock_odisi
from drive_backends import make_backend
from ros_helpers import ServiceClients, spin_until

pytestmark = [pytest.mark.ros, pytest.mark.slow]
SPM = P.STEPS_PER_MM * 1000.0
LATCHED = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)


class Operator:
    """The test's own node: supervisor state and events, drive services, tip_error."""

    def __init__(self, context) -> None:
        from nav_msgs.msg import Path as PathMsg
        self.node = context_node(context)
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.node)
        self.events: list[dict] = []
        self.state = ''
        self.tripped: bool | None = None
        self.joint: JointState | None = None
        self.shapes = 0
        self.node.create_subscription(String, 'supervisor/events',
                                      lambda m: self.events.append(json.loads(m.data)), LATCHED)
        self.node.create_subscription(String, 'supervisor/state',
                                      lambda m: setattr(self, 'state', m.data), LATCHED)
        self.node.create_subscription(Bool, 'supervisor/tripped',
                                      lambda m: setattr(self, 'tripped', m.data), LATCHED)
        self.node.create_subscription(JointState, 'joint_states',
                                      lambda m: setattr(self, 'joint', m), 10)
        self.node.create_subscription(PathMsg, 'shape', self._on_shape, 10, raw=True)
        self.command = self.node.create_publisher(JointState, 'drive_node/joint_command', 10)
        self.tip_error = self.node.create_publisher(Float64, 'tip_error', 10)
        self.supervisor_level: bytes | None = None
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diagnostics, 10)
        self.services = ServiceClients(self.node, self.executor, [
            (Trigger, 'drive_node/zero'), (SetBool, 'drive_node/drill'),
            (Trigger, 'supervisor/reset')])

    def _on_diagnostics(self, msg: DiagnosticArray) -> None:
        for status in msg.status:
            if status.hardware_id == 'supervisor':
                self.supervisor_level = status.level

    def _on_shape(self, _raw: bytes) -> None:
        self.shapes += 1

    def spin(self, condition, timeout_s: float, what: str, check=None, seen=None) -> None:
        def done() -> bool:
            if check is not None:
                check()
            return condition()
        assert spin_until(self.executor, done, timeout_s), (
            f'timed out waiting for {what}' + (f' (seen: {seen()})' if seen else ''))

    def call(self, name: str, value: bool | None = None, timeout_s: float = 10.0):
        srv_type = Trigger if value is None else SetBool
        return self.services.call(srv_type, name, None if value is None
                                  else SetBool.Request(data=value), ready_s=30.0,
                                  timeout_s=timeout_s)

    def trips(self) -> list[dict]:
        return [e for e in self.events if e['event'] == 'trip']

    def velocity(self, joint: str) -> float:
        msg = self.joint
        if msg is None or joint not in msg.name:
            return math.nan
        return float(msg.velocity[list(msg.name).index(joint)])

    def destroy(self) -> None:
        self.node.destroy_node()
        self.executor.shutdown()


def context_node(context):
    from rclpy.node import Node
    return Node('supervisor_test_operator', context=context)


SHAPE_NODE = ('shape_node', 'ctsdr_shape.shape_node', {'planned_enabled': False})


MOCK_PARAMS = {'tube_radius_m': 0.05}
# The shipped 0.1 s (config/supervisor.yaml's): the chain keeps it on a loaded box now
# (docs/bringup.md, "One participant for the rig's clients": the operator's participant
# exists before the rig's nodes start).
SHAPE_TIMEOUT_S = 0.1


@contextmanager
def simulated_rig(backend, env: dict[str, str], log_dir: Path,
                  supervisor: dict | None = None) -> Iterator[ProcessGroup]:
    with ProcessGroup(log_dir, env=env) as group:
        group.start_node('drive_node', 'ctsdr_drive.drive_node', {'port': backend.port})
        _, port = start_mock_odisi(group, MOCK_PARAMS)
        group.start_node('odisi_node', 'ctsdr_interrogator.odisi_node',
                         {'host': '127.0.0.1', 'port': port})
        group.start_node(*SHAPE_NODE)
        group.start_node('supervisor', 'ctsdr_tools.supervisor_node',
                         {'shape_timeout_s': SHAPE_TIMEOUT_S, **(supervisor or {})})
        yield group


def process_named(group: ProcessGroup, name: str):
    return next(p for p in group.processes if p.name == name)


def start_drilling_insertion(op: Operator, group: ProcessGroup, backend, *,
                             target_m: float = 0.04) -> None:
    check = group.check_alive
    op.spin(lambda: op.joint is not None, 60.0, 'joint_states', check)
    # shape_node publishes the deployed shape only once the stage knows its position
    assert op.call('drive_node/zero').success
    op.spin(lambda: op.shapes > 10, 60.0, 'shapes flowing', check)
    # the supervisor is ready once it sees shapes itself (its subscriptions are matched)
    op.spin(lambda: op.state == 'DISARMED' and op.supervisor_level == DiagnosticStatus.OK,
            30.0, 'supervisor DISARMED and all clear', check)
    assert op.call('drive_node/drill', True).success
    # a command published before drive_node's subscription matched is lost (a loaded box
    # discovers slowly)
    op.spin(lambda: op.command.get_subscription_count() > 0, 30.0,
            "drive_node's joint_command subscription", check)
    op.command.publish(JointState(name=['ctsdr_insertion'], position=[target_m],
                                  velocity=[0.0015]))
    op.spin(lambda: backend.probe().steps > 200 and op.state == 'ARMED', 30.0,
            'insertion under way and supervisor ARMED', check,
            seen=lambda: f'{backend.probe().steps} steps, supervisor {op.state}, '
                         f'trips {op.trips()}')
    assert op.trips() == [], f'tripped before the fault: {op.trips()}'


@pytest.fixture(params=['sim', pytest.param('firmware', marks=pytest.mark.firmware)])
def backend(request):
    b = make_backend(request.param)
    try:
        yield b
    finally:
        b.close()


def test_kill_9_of_shape_node_mid_move_trips_and_stops_drill_and_stage(
        backend, rclpy_context, ros_env, tmp_path) -> None:
    op = Operator(rclpy_context)
    try:
        with simulated_rig(backend, ros_env, tmp_path / 'logs') as group:
            start_drilling_insertion(op, group, backend)
            shape_node = process_named(group, 'shape_node')
            t_kill_wall, t_kill_dev = time.time(), backend.probe().t
            os.kill(shape_node.popen.pid, signal.SIGKILL)
            shape_node.popen.wait(timeout=5)
            group.processes.remove(shape_node)
            shape_node.log_file.close()

            op.spin(lambda: op.trips() and any(e['event'] == 'stopped' for e in op.events),
                    10.0, 'trip and stop events')
            trip = op.trips()[0]
            stopped = next(e for e in op.events if e['event'] == 'stopped')
            assert trip['cause'] == 'shape_timeout', trip
            assert trip['limit'] == pytest.approx(SHAPE_TIMEOUT_S)
            # a stop that does not answer in time is escalated to the e-stop (a loaded box)
            assert stopped['ok'] and (stopped['action'] == 'stop' or 'within' in
                                      stopped.get('reason', '')), json.dumps(op.events)
            op.spin(lambda: op.tripped is True and op.state == 'TRIPPED', 5.0, 'tripped latched')

            def still() -> bool:
                p = backend.probe()
                return not p.drill_on and math.isfinite(p.last_step_t) and p.t - p.last_step_t > 0.3
            op.spin(still, 10.0, 'drill off and no STEP edge for 0.3 s')
            p = backend.probe()
            detect_s = trip['time'] - t_kill_wall
            command_s = stopped['requested_time'] - t_kill_wall
            answered_s = command_s + stopped['latency_s']
            drill_s, step_s = p.drill_off_t - t_kill_dev, p.last_step_t - t_kill_dev
            print(f'\n[{backend.name}] kill -9 of shape_node -> trip {1e3 * detect_s:.0f} ms, '
                  f'stop service called {1e3 * command_s:.0f} ms, answered (STOP+DSTOP acked) '
                  f'{1e3 * answered_s:.0f} ms, drill off {1e3 * drill_s:.0f} ms, last STEP edge '
                  f'{1e3 * step_s:.0f} ms after the kill')
            # After the kill, never before it: the timeout runs from the last shape the
            # supervisor saw, which a loaded box may have delivered well before the kill, so
            # no tighter lower bound holds. Upper: timeout + confirmation 20 ms + a loaded
            # machine, generously.
            limit_s = SHAPE_TIMEOUT_S + 1.5
            assert 0.0 < detect_s < limit_s and 0.0 < command_s < limit_s
            assert 0.0 < step_s < limit_s + 0.5 and 0.0 < drill_s < limit_s + 0.5
            assert p.steps < 0.04 * SPM                              # stopped short of 40 mm

            # latched: shape_node still gone -> reset refused, naming the cause
            res = op.call('supervisor/reset')
            assert not res.success and 'shape_timeout' in res.message
            group.start_node(*SHAPE_NODE)
            shapes = op.shapes
            op.spin(lambda: op.shapes > shapes + 10, 60.0, 'shapes again', group.check_alive)
            assert op.tripped is True and op.state == 'TRIPPED'      # no reset by itself
            # The supervisor's own subscription matches the new shape_node independently of
            # ours (DDS discovery per pair): seconds apart at times. Until its shapes arrive
            # a reset is refused for the same cause; the operator asks again.
            deadline = time.monotonic() + 15.0
            while not (res := op.call('supervisor/reset')).success:
                assert 'shape_timeout' in res.message, res.message
                assert time.monotonic() < deadline, res.message
                spin_until(op.executor, lambda: False, 0.5)
            op.spin(lambda: op.tripped is False and op.state == 'DISARMED', 5.0, 'reset state')
            resets = [e['event'] for e in op.events if e['event'].startswith('reset')]
            assert resets[-1] == 'reset' and len(resets) >= 2 and \
                set(resets[:-1]) == {'reset_refused'}, resets
            assert len(op.trips()) == 1
    finally:
        op.destroy()


def test_tip_error_beyond_the_margin_trips_until_it_is_back(rclpy_context, ros_env,
                                                             tmp_path) -> None:
    backend = make_backend('sim')
    op = Operator(rclpy_context)
    try:
        with simulated_rig(backend, ros_env, tmp_path / 'logs') as group:
            start_drilling_insertion(op, group, backend)
            for _ in range(10):                                 # within the margin: no trip
                op.tip_error.publish(Float64(data=0.0015))
                spin_until(op.executor, lambda: False, 0.03)
            assert op.trips() == [], op.trips()
            t0 = time.time()
            deadline = time.monotonic() + 10.0
            while not op.trips() and time.monotonic() < deadline:
                op.tip_error.publish(Float64(data=0.0031))
                spin_until(op.executor, lambda: bool(op.trips()), 0.03)
            assert op.trips(), 'no trip on a 3.1 mm tip error'
            trip = op.trips()[0]
            assert trip['cause'] == 'tip_deviation' and trip['value'] == pytest.approx(0.0031)
            assert trip['limit'] == pytest.approx(0.002) and trip['time'] - t0 < 2.0
            op.spin(lambda: not backend.probe().drill_on
                    and backend.probe().t - backend.probe().last_step_t > 0.3, 10.0,
                    'drill and stage stopped')
            for _ in range(5):                                  # still off the plan
                op.tip_error.publish(Float64(data=0.0031))
                spin_until(op.executor, lambda: False, 0.03)
            res = op.call('supervisor/reset')
            assert not res.success and 'tip_deviation' in res.message
            for _ in range(5):
                op.tip_error.publish(Float64(data=0.0005))
                spin_until(op.executor, lambda: False, 0.03)
            res = op.call('supervisor/reset')
            assert res.success, res.message
            assert op.call('drive_node/drill', True).success     # the rig works after reset
            assert len(op.trips()) == 1
    finally:
        op.destroy()
        backend.close()


def test_interrogator_loss_trips_and_reset_waits_for_the_link(rclpy_context, ros_env,
                                                               tmp_path) -> None:
    """kill -9 of the mock ODiSI mid-move: odisi_node reports the link down at once."""
    backend = make_backend('sim')
    op = Operator(rclpy_context)
    try:
        with simulated_rig(backend, ros_env, tmp_path / 'logs') as group:
            start_drilling_insertion(op, group, backend)
            mock = process_named(group, 'mock_odisi')
            port = int(mock.wait_for_log(MOCK_ODISI_LISTENING, 5.0).group(1))
            os.kill(mock.popen.pid, signal.SIGKILL)
            mock.popen.wait(timeout=5)
            group.processes.remove(mock)
            mock.log_file.close()
            op.spin(lambda: op.trips(), 10.0, 'a trip')
            trip = op.trips()[0]
            # the link state arrives within ms of the FIN; shapes stop at the same moment, so
            # the shape timeout is second unless the box stalls odisi_node past it (as
            # test_trial_faults accepts); the refused reset below names the link either way
            assert trip['cause'] in ('interrogator_lost', 'shape_timeout'), trip
            if trip['cause'] == 'interrogator_lost':
                assert trip['value'] == 'disconnected', trip
            op.spin(lambda: not backend.probe().drill_on
                    and backend.probe().t - backend.probe().last_step_t > 0.3, 10.0,
                    'drill and stage stopped')
            # odisi_node says 'disconnected' once it has read the FIN: on a loaded box that
            # may come after the shape timeout and the stop, so a reset refused for the
            # timeout alone is asked again until the refusal names the link (it must, within
            # a generous bound; never a success while the link is down)
            deadline = time.monotonic() + 10.0
            while True:
                res = op.call('supervisor/reset')
                assert not res.success, res.message
                if 'interrogator_lost' in res.message or time.monotonic() > deadline:
                    break
                spin_until(op.executor, lambda: False, 0.2)     # events meanwhile
            assert 'interrogator_lost' in res.message, res.message
            start_mock_odisi(group, MOCK_PARAMS, port=port)   # the instrument is back
            shapes = op.shapes
            # odisi_node holds frames until the next periodic metadata (<= 5 s)
            op.spin(lambda: op.shapes > shapes + 10, 60.0, 'shapes again', group.check_alive)
            res = op.call('supervisor/reset')
            assert res.success, res.message
            assert len(op.trips()) == 1
    finally:
        op.destroy()
        backend.close()
