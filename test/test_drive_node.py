"""drive_node over real DDS: in process against sim_stage, and as a process that gets killed.

The kill -9 and SIGTERM tests run against both sim_stage and the firmware in simavr and
measure, from the STEP edges and the drill output, how fast everything stops.
"""
from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from typing import Iterator

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from diagnostic_msgs.msg import DiagnosticStatus
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_srvs.srv import SetBool, Trigger

from ctsdr_drive import protocol as P
from ctsdr_drive.controller import DriveState
from ctsdr_drive.protocol import DriveError
from ctsdr_shape.health import KEY_PATTERN
from drive_backends import make_backend, wait_for
from ros_helpers import ServiceClients, spin_until

pytestmark = pytest.mark.ros
SPM = P.STEPS_PER_MM * 1000.0     # steps per metre
GENEROUS_S = 1.5                  # a stop time bound that only a real regression exceeds


class Client:
    """A test-side node: joint_states, services, joint_command."""

    def __init__(self, context, executor, namespace_node: str = '/drive_node') -> None:
        from rclpy.node import Node
        from diagnostic_msgs.msg import DiagnosticArray
        self.node = Node('drive_test_client', context=context)
        self.executor = executor
        executor.add_node(self.node)
        self.joints: list[tuple[float, JointState]] = []
        self.diags: list = []
        self.node.create_subscription(JointState, 'joint_states',
                                      lambda m: self.joints.append((time.monotonic(), m)), 10)
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self.diags.append, 10)
        from rclpy.qos import qos_profile_sensor_data
        from std_msgs.msg import String
        self.raw: list = []
        self.node.create_subscription(String, f'{namespace_node}/raw_rx', self.raw.append,
                                      qos_profile_sensor_data)
        self.cmd_pub = self.node.create_publisher(JointState, f'{namespace_node}/joint_command', 10)
        self.ns = namespace_node
        self.services = ServiceClients(self.node, executor, [
            *((Trigger, f'{namespace_node}/{name}')
              for name in ('zero', 'stop', 'step_forward', 'step_backward')),
            (SetBool, f'{namespace_node}/drill')])

    def call(self, name: str, value: bool | None = None, timeout_s: float = 5.0):
        srv_type = Trigger if value is None else SetBool
        req = srv_type.Request() if value is None else SetBool.Request(data=value)
        return self.services.call(srv_type, f'{self.ns}/{name}', req,
                                  ready_s=max(timeout_s, 10.0), timeout_s=timeout_s)

    def latest(self) -> JointState | None:
        return self.joints[-1][1] if self.joints else None

    def spin(self, condition, timeout_s: float) -> bool:
        return spin_until(self.executor, condition, timeout_s)

    def diag_values(self, index: int = -1) -> dict[str, str]:
        return {kv.key: kv.value for kv in self.diags[index].status[0].values}

    def caught_up(self, node, *, frames: int = 2, joints: int = 5, timeout_s: float = 5.0) -> bool:
        """'Nothing else happened', observed: the node's link sent `frames` more frames (one is
        outstanding at a time, so everything sent before them was answered) and `joints` more
        joint_states arrived (the device reported its state after that)."""
        link = node.controller.link
        f0, n0 = link.stats.frames_sent, len(self.joints)
        return self.spin(lambda: link.stats.frames_sent >= f0 + frames and len(self.joints) >= n0 + joints,
                         timeout_s)


def stamp_s(stamp) -> float:
    return stamp.sec + 1e-9 * stamp.nanosec


def start_insertion(c: Client, backend, *, target_m: float, speed_mps: float | None, drill: bool = False,
                    min_steps: int = 100, timeout_s: float = 10.0) -> None:
    """Wait for drive_node, zero it, (drill on,) and start an insertion; returns once it moves."""
    assert c.spin(lambda: c.latest() is not None, timeout_s), 'drive_node never published joint_states'
    assert c.call('zero').success
    if drill:
        assert c.call('drill', True).success
    c.cmd_pub.publish(JointState(name=['ctsdr_insertion'], position=[target_m],
                                 velocity=[] if speed_mps is None else [speed_mps]))
    assert c.spin(lambda: backend.probe().steps > min_steps, 5.0)


@pytest.fixture
def sim_backend() -> Iterator[object]:
    b = make_backend('sim')
    try:
        yield b
    finally:
        b.close()


@pytest.fixture
def in_process(rclpy_context, sim_backend) -> Iterator[tuple[object, Client, object]]:
    from ctsdr_drive.drive_node import DriveNode
    executor = SingleThreadedExecutor(context=rclpy_context)
    node = DriveNode(context=rclpy_context, parameter_overrides=[
        Parameter('port', value=sim_backend.port), Parameter('reconnect_period_s', value=0.2),
        Parameter('reply_timeout_s', value=0.1), Parameter('watchdog_ms', value=1000)])
    executor.add_node(node)
    client = Client(rclpy_context, executor)
    try:
        yield node, client, sim_backend
    finally:
        node.safe_stop()
        node.close()
        executor.remove_node(node)
        node.destroy_node()
        client.node.destroy_node()
        executor.shutdown()


def test_node_publishes_si_joint_states_and_runs_services(in_process) -> None:
    node, c, backend = in_process
    assert c.spin(lambda: c.latest() is not None, 10.0), 'no joint_states'
    assert list(c.latest().name) == ['ctsdr_drill']       # not homed: no insertion position
    assert c.call('zero').success
    assert c.spin(lambda: list(c.latest().name) == ['ctsdr_insertion', 'ctsdr_drill'], 3.0)
    assert c.call('drill', True).success
    assert c.spin(lambda: abs(c.latest().velocity[1] - 320 * 2 * math.pi / 60) < 0.05, 3.0)
    node.set_parameters([Parameter('step_m', value=0.002)])
    assert c.call('step_forward').success
    assert c.spin(lambda: round(c.latest().position[0] * SPM) == 800 and c.latest().velocity[0] == 0, 5.0)
    assert backend.probe().steps == 800
    c.cmd_pub.publish(JointState(name=['ctsdr_insertion'], position=[0.001], velocity=[0.004]))
    assert c.spin(lambda: round(c.latest().position[0] * SPM) == 400 and c.latest().velocity[0] == 0, 5.0)
    assert backend.probe().steps == 1200
    # ~50 Hz while the drill turns, read from the messages' own stamps (the status lines'
    # arrival): the median gap, which a stall of this process for hundreds of ms on a loaded
    # box shifts little
    stamps = [m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec for _, m in c.joints[-60:]]
    assert len(stamps) == 60 and 0.0 < float(np.median(np.diff(stamps))) < 0.04, np.diff(stamps)
    # ~50 Hz; a loaded box can hold a window's rate down for a while, so 15 s to see it
    assert c.spin(lambda: bool(c.diags) and float(c.diag_values()['rate [Hz]']) > 25, 15.0)
    assert c.call('stop').success
    assert c.spin(lambda: c.latest().velocity[1] == 0.0, 2.0)
    assert c.spin(lambda: any(s.level == DiagnosticStatus.OK for d in c.diags for s in d.status), 3.0)
    ok = [s for d in c.diags for s in d.status if s.level == DiagnosticStatus.OK][-1]
    values = {kv.key: kv.value for kv in ok.values}
    assert values['device state'] in P.State.__members__ and ok.hardware_id.startswith(backend.port)
    # one key style for every node, in every state the node went through
    assert [kv.key for d in c.diags for kv in d.status[0].values if not KEY_PATTERN.match(kv.key)] == []
    # joint_states latency: from the status line's arrival to the publish (generous bound:
    # typically well below 1 ms, a starved thread some 100 ms; a stale or wrong timestamp
    # would read seconds)
    assert 0.0 <= float(values['latency p95 [ms]']) < 1000.0
    assert int(values['accepted total']) >= 20 and values['refused total'] == '0'
    assert c.raw and all(isinstance(P.parse_device_line(m.data.encode()), (P.Status, P.Ack, P.Done,
                                                                           P.Banner, P.Rejected))
                         for m in c.raw[-50:])


def test_joint_states_rate_follows_the_activity(in_process) -> None:
    """Full rate (50 Hz) while the drill turns and for a second after a command; the idle
    rate (10 Hz) while the drive rests, without a rate WARN; a command brings the full rate
    back at once, before the device has even reported any motion."""
    node, c, backend = in_process
    assert c.call('zero').success
    after = len(c.diags)

    def poll_hz() -> float:     # reported after the command
        return float(c.diag_values()['poll rate [Hz]']) if len(c.diags) > after else math.nan

    assert c.spin(lambda: poll_hz() == 10.0, 10.0), c.diag_values()
    resting = len(c.joints)
    assert c.spin(lambda: len(c.joints) >= resting + 12, 10.0)
    stamps = [m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec for _, m in c.joints[-10:]]
    assert 0.07 < float(np.median(np.diff(stamps))) < 0.2, np.diff(stamps)
    # at rest for a whole rate window: the level does not complain about the lower rate
    assert c.spin(lambda: any(s.level == DiagnosticStatus.OK and 'Hz' not in s.message
                              for s in c.diags[-1].status), 5.0), c.diags[-1].status[0].message
    asked = time.monotonic()
    assert c.call('drill', True).success
    before = len(c.joints)
    assert c.spin(lambda: len(c.joints) >= before + 20, 5.0)
    stamps = [m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec for _, m in c.joints[-15:]]
    assert float(np.median(np.diff(stamps))) < 0.04, np.diff(stamps)
    assert time.monotonic() - asked < 5.0
    assert c.call('drill', False).success
    assert c.spin(lambda: c.latest().velocity[1] == 0.0, 5.0)
    after = len(c.diags)
    assert c.spin(lambda: poll_hz() == 10.0, 10.0)


def test_node_validates_before_sending(in_process) -> None:
    node, c, backend = in_process
    assert c.spin(lambda: c.latest() is not None, 10.0)
    assert c.call('zero').success
    sent: list[str] = []
    link_command = node.controller.link.command
    node.controller.link.command = lambda name, *args: (sent.append(name), link_command(name, *args))[1]
    node.set_parameters([Parameter('step_m', value=0.070)])
    res = c.call('step_forward')
    assert not res.success and 'outside soft limits' in res.message
    res = c.call('step_backward')
    assert not res.success and 'outside soft limits' in res.message
    for cmd in (JointState(name=['ctsdr_insertion'], position=[0.07]),
                JointState(name=['ctsdr_insertion'], position=[math.nan]),
                JointState(name=['ctsdr_insertion'], position=[0.01], velocity=[0.5]),
                # slower than the device's 0.25 mm/s start speed: refused, not sped up
                JointState(name=['ctsdr_insertion'], position=[0.01], velocity=[0.0001]),
                JointState(name=['ctsdr_drill'], velocity=[-1.0]),
                JointState(name=['ctsdr_drill'], velocity=[100.0]),
                JointState(name=['elbow'], position=[0.0])):
        c.cmd_pub.publish(cmd)
    assert c.spin(lambda: node.controller.rejected >= 9, 3.0)
    assert c.caught_up(node)
    assert backend.probe().steps == 0 and not backend.probe().drill_on
    assert set(sent) == {'HB'}          # nothing but heartbeats went out for the rejected commands
    assert 'rpm' not in node.controller.last_error and node.controller.last_error.startswith('joint_command')


def test_joint_command_is_checked_whole_before_anything_is_sent(in_process) -> None:
    """A joint_command with one bad part sends nothing, not its good parts; a negative or
    infinite speed is refused, never replaced by the default speed (found by a hostile
    publisher: the stage moved and the drill started on commands that were 'refused')."""
    node, c, backend = in_process
    assert c.spin(lambda: c.latest() is not None, 10.0)
    assert c.call('zero').success
    sent: list[str] = []
    link_command = node.controller.link.command
    node.controller.link.command = lambda name, *args: (sent.append(name), link_command(name, *args))[1]
    before = node.controller.rejected
    hostile = (
        JointState(name=['ctsdr_insertion', 'elbow'], position=[0.01, 0.0]),
        JointState(name=['ctsdr_drill', 'ctsdr_insertion'], position=[0.0, 0.07],
                   velocity=[30.0, 0.0]),
        JointState(name=['ctsdr_drill', 'ctsdr_drill'], velocity=[30.0, 1e9]),
        JointState(name=['ctsdr_insertion', 'ctsdr_insertion'], position=[0.01, 0.02]),
        JointState(name=['ctsdr_insertion'], position=[0.01], velocity=[-0.002]),
        JointState(name=['ctsdr_insertion'], position=[0.01], velocity=[math.inf]),
        JointState(name=['ctsdr_insertion'], position=[0.01], velocity=[-math.inf]),
        JointState(name=['ctsdr_insertion'], position=[0.01], velocity=[math.nan]),
    )
    from std_msgs.msg import Float64
    position_pub = c.node.create_publisher(Float64, f'{c.ns}/insertion_position_cmd', 10)
    assert c.spin(lambda: position_pub.get_subscription_count() > 0, 5.0)
    for value in (1e308, -1e308, math.inf, math.nan):     # 1e308 m overflowed the steps
        position_pub.publish(Float64(data=value))
    hostile += (JointState(name=['ctsdr_insertion'], position=[1e308]),) * 4
    for cmd in hostile:         # a few at a time: the subscription keeps the last 10
        count = node.controller.rejected
        c.cmd_pub.publish(cmd)
        c.spin(lambda count=count: node.controller.rejected > count, 1.0)
    assert c.spin(lambda: node.controller.rejected >= before + len(hostile) + 4, 3.0), \
        f'{node.controller.rejected - before} of {len(hostile) + 4} refused'
    assert c.caught_up(node)
    assert set(sent) == {'HB'}, sent
    assert backend.probe().steps == 0 and not backend.probe().drill_on


def _levels(c: Client, start: int) -> list[tuple[int, str]]:
    return [(ord(x.status[0].level), x.status[0].message) for x in c.diags[start:]]


def test_joint_states_leave_out_the_insertion_until_homed_or_zeroed(in_process) -> None:
    """Before HOME or ZERO the position is unknown: no insertion joint, WARN on /diagnostics."""
    node, c, backend = in_process
    assert c.spin(lambda: len(c.joints) > 5, 10.0)
    assert all(list(m.name) == ['ctsdr_drill'] and len(m.position) == len(m.velocity) == 1
               for _, m in c.joints)
    d = len(c.diags)
    assert c.spin(lambda: any(level == 1 and 'not homed: position unknown' in text
                              for level, text in _levels(c, d)), 3.0)
    assert all(level != 0 for level, _ in _levels(c, 0)), 'OK while the position is unknown'
    assert c.diag_values()['homed'] == 'false'
    assert c.call('zero').success
    assert c.spin(lambda: list(c.latest().name) == ['ctsdr_insertion', 'ctsdr_drill'], 3.0)
    assert c.latest().position[0] == 0.0
    d = len(c.diags)
    assert c.spin(lambda: any(level == 0 for level, _ in _levels(c, d)), 3.0)
    assert c.diag_values()['homed'] == 'true'


def test_mock_odisi_takes_no_insertion_from_a_drive_that_is_not_homed(in_process, rclpy_context) -> None:
    """The mock ODiSI (our one joint_states consumer) falls back, never takes 0 m or NaN."""
    from ctsdr_interrogator.mock_odisi_node import MockOdisiNode
    node, c, backend = in_process
    mock = MockOdisiNode(context=rclpy_context, parameter_overrides=[
        Parameter('port', value=0), Parameter('insertion_m', value=0.03)])
    try:
        assert c.spin(lambda: len(c.joints) > 3, 10.0)
        for _, msg in list(c.joints):                   # what drive_node publishes before ZERO
            mock._on_joint_states(msg)
        assert mock._insertion(0.0) == 0.03             # no fresh insertion: its fallback
        mock._on_joint_states(JointState(name=['ctsdr_insertion', 'ctsdr_drill'],
                                         position=[math.nan, 0.0], velocity=[0.0, 0.0]))
        assert mock._insertion(0.0) == 0.03
        assert c.call('zero').success
        assert c.spin(lambda: 'ctsdr_insertion' in c.latest().name, 3.0)
        mock._on_joint_states(c.latest())
        assert mock._insertion(0.0) == 0.0
    finally:
        mock.destroy_node()


def test_stop_service_turns_the_drill_off_first(in_process) -> None:
    """~/stop, shutdown and connect share one stop order: DSTOP, then STOP."""
    node, c, backend = in_process
    start_insertion(c, backend, target_m=0.05, speed_mps=0.002, drill=True)
    link = node.controller.link
    sent: list[str] = []
    link_command = link.command
    link.command = lambda name, *args: (sent.append(name), link_command(name, *args))[1]
    assert c.call('stop').success
    assert [x for x in sent if x != 'HB'] == ['DSTOP', 'STOP']
    assert c.spin(lambda: not backend.probe().drill_on and c.latest().velocity[0] == 0.0, 3.0)
    sent.clear()
    node.safe_stop()
    assert [x for x in sent if x != 'HB'] == ['DSTOP', 'STOP']


def test_diagnostics_from_several_threads_are_serialised(in_process, monkeypatch) -> None:
    """Timer, supervisor and link reader all publish /diagnostics: one at a time, one rate window."""
    import threading
    node, c, backend = in_process
    assert c.spin(lambda: c.latest() is not None, 10.0)
    assert c.call('zero').success
    assert c.spin(lambda: bool(c.diags) and float(c.diag_values()['rate [Hz]']) > 5, 5.0)
    inside, overlaps = [0], [0]
    publish = node._diag_pub.publish

    def slow_publish(msg) -> None:
        inside[0] += 1
        overlaps[0] = max(overlaps[0], inside[0])
        time.sleep(0.02)
        inside[0] -= 1
        publish(msg)
    monkeypatch.setattr(node._diag_pub, 'publish', slow_publish)
    d = len(c.diags)
    threads = [threading.Thread(target=node._publish_diagnostics) for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(5.0)
    assert overlaps[0] == 1
    # on-change reports a few ms apart do not shrink the rate window to nothing
    assert c.spin(lambda: len(c.diags) >= d + 3, 3.0)
    rates = [float(c.diag_values(i)['rate [Hz]']) for i in range(d, d + 3)]
    assert all(5 < r < 200 for r in rates), rates        # the bug read 0 Hz (or 1000s)


def test_connected_without_fresh_device_status_is_an_error(in_process, monkeypatch) -> None:
    """The link is up and heartbeats go through, but no status comes: nothing useful, so ERROR."""
    node, c, backend = in_process
    assert c.spin(lambda: c.latest() is not None, 10.0)
    assert c.call('zero').success
    d = len(c.diags)
    assert c.spin(lambda: any(level == 0 for level, _ in _levels(c, d)), 3.0)
    link = node.controller.link
    send_oob = link.send_oob
    monkeypatch.setattr(link, 'send_oob', lambda byte: None if byte == P.OOB_STATUS else send_oob(byte))
    d = len(c.diags)
    assert c.spin(lambda: any(level == 2 and 'no fresh device status' in text
                              for level, text in _levels(c, d)), 4.0), _levels(c, d)
    assert node.state.value == 'CONNECTED'
    monkeypatch.undo()
    d = len(c.diags)
    assert c.spin(lambda: any(level == 0 for level, _ in _levels(c, d)), 3.0)


def test_node_stops_publishing_on_lost_link_and_never_resends(in_process) -> None:
    node, c, backend = in_process
    start_insertion(c, backend, target_m=0.02, speed_mps=0.005)
    backend.sim.unplug()
    assert c.spin(lambda: node.state.value == 'FAULT', 3.0)
    t_fault = stamp_s(node.get_clock().now().to_msg())     # FAULT by now (the node's clock)
    stopped = backend.probe().steps
    n, d = len(c.joints), len(c.diags)
    # the node lives on: its 1 Hz /diagnostics keep coming (at ERROR), its joint_states do not
    assert c.spin(lambda: sum(c.diag_values(i)['node state'] == 'FAULT'
                              for i in range(d, len(c.diags))) >= 2, 5.0)
    # joint_states still queued when FAULT was seen may arrive later (a starved executor:
    # up to the subscription's depth); none may have been published after the fault
    late = [stamp_s(m.header.stamp) - t_fault for _, m in c.joints[n:]
            if stamp_s(m.header.stamp) > t_fault]
    assert late == [], f'joint_states published {late} s after the FAULT'
    # every report from the first FAULT one on is an ERROR (one already queued before it
    # may still say otherwise)
    first = next(i for i in range(d, len(c.diags)) if c.diag_values(i)['node state'] == 'FAULT')
    assert all(x.status[0].level == DiagnosticStatus.ERROR for x in c.diags[first:])
    faulted = c.diag_values()
    assert 'device state' not in faulted and faulted['last error'] != 'none'
    assert [k for k in faulted if not KEY_PATTERN.match(k)] == []
    backend.sim.replug()
    assert c.spin(lambda: node.state.value == 'CONNECTED', 5.0)
    assert c.spin(lambda: len(c.joints) > n + 10, 3.0)
    assert c.caught_up(node)
    assert backend.probe().steps == stopped < 8000        # the move was not resent
    assert list(c.latest().name) == ['ctsdr_drill']       # fresh board: position unknown, left out
    res = c.call('step_forward')
    assert not res.success and 'LOCKED' in res.message


def test_device_reset_mid_move_is_a_fault_and_nothing_is_resent(in_process) -> None:
    node, c, backend = in_process
    start_insertion(c, backend, target_m=0.02, speed_mps=0.005)
    backend.reset()
    assert c.spin(lambda: node.state.value == 'FAULT' and 'reset' in node.controller.last_error, 3.0)
    stopped = backend.probe().steps
    assert c.spin(lambda: node.state.value == 'CONNECTED', 5.0)
    assert c.caught_up(node)
    assert backend.probe().steps == stopped
    assert node.controller.device_status.alarm is P.Alarm.NOT_HOMED


def test_internal_error_in_the_supervisor_stops_drill_and_stage(in_process, monkeypatch) -> None:
    node, c, backend = in_process
    start_insertion(c, backend, target_m=0.05, speed_mps=0.002, drill=True)

    def bug(_period: float) -> None:
        monkeypatch.undo()                          # fail once, then supervise normally again
        raise RuntimeError('injected bug')
    monkeypatch.setattr(node.controller, '_supervise_once', bug)
    assert c.spin(lambda: node.state.value == 'FAULT' and 'injected bug' in node.controller.last_error, 3.0)
    assert c.spin(lambda: backend.probe().t - backend.probe().last_step_t > 0.2, 3.0)
    p = backend.probe()
    assert not p.drill_on and p.steps < 0.05 * SPM
    assert backend.sim.model.state is P.State.ESTOP
    assert c.spin(lambda: node.state.value == 'CONNECTED', 5.0)


def test_failing_status_callback_stops_drill_and_stage(in_process, monkeypatch) -> None:
    """A bug on the link's reader thread: the node no longer tracks the device, so it stops it."""
    node, c, backend = in_process
    start_insertion(c, backend, target_m=0.05, speed_mps=0.002, drill=True)
    monkeypatch.setattr(node, '_joint_names', None)        # _on_status now raises
    assert c.spin(lambda: node.state.value == 'FAULT' and 'callback' in node.controller.last_error, 3.0)
    assert node.controller.device_status is None
    assert c.spin(lambda: backend.probe().t - backend.probe().last_step_t > 0.2, 3.0)
    p = backend.probe()
    assert not p.drill_on and p.steps < 0.05 * SPM
    assert backend.sim.model.state is P.State.ESTOP
    monkeypatch.undo()
    assert c.spin(lambda: node.state.value == 'CONNECTED', 5.0)


def test_second_ctrl_c_while_stopping_still_stops_drill_and_stage(in_process, monkeypatch) -> None:
    """Ctrl-C again while destroy_node sends DSTOP/STOP: the e-stop byte still goes out."""
    node, c, backend = in_process
    start_insertion(c, backend, target_m=0.05, speed_mps=0.002, drill=True)

    def interrupted(*_args: object) -> None:
        raise KeyboardInterrupt
    monkeypatch.setattr(node.controller.link, 'command', interrupted)
    with pytest.raises(KeyboardInterrupt):
        node.safe_stop()
    monkeypatch.undo()
    assert wait_for(lambda: backend.sim.model.state is P.State.ESTOP, 1.0)
    assert wait_for(lambda: not backend.probe().drill_on, 1.0)


def test_a_connect_that_ends_after_close_leaves_no_link(in_process) -> None:
    """close() waits 3 s for the supervisor; a handshake can take longer. What it opens then is closed."""
    node, c, backend = in_process
    assert c.spin(lambda: node.state.value == 'CONNECTED', 10.0)
    node.safe_stop()
    node.close()
    node.controller._connect()                                     # the supervisor finishing late
    assert node.controller.link is None and node.state is not DriveState.CONNECTED


def test_an_unexpected_error_in_a_command_callback_does_not_end_the_node(in_process,
                                                                        monkeypatch) -> None:
    """Nothing a publisher sends ends the node: a bug reached by a command is refused and
    reported, not raised out of the executor (that would end drive_node for everyone)."""
    node, c, backend = in_process
    assert c.spin(lambda: c.latest() is not None, 10.0)
    assert c.call('zero').success

    def bug(*_args, **_kwargs):
        raise ValueError('a bug reached by a command')
    monkeypatch.setattr(node.controller, 'move_to', bug)
    from std_msgs.msg import Float64
    position_pub = c.node.create_publisher(Float64, f'{c.ns}/insertion_position_cmd', 10)
    assert c.spin(lambda: position_pub.get_subscription_count() > 0, 5.0)
    before = node.controller.rejected
    position_pub.publish(Float64(data=0.01))
    assert c.spin(lambda before=before: node.controller.rejected > before, 3.0)
    c.cmd_pub.publish(JointState(name=['ctsdr_insertion'], position=[0.01]))
    assert c.spin(lambda: node.controller.rejected > before + 1, 3.0)
    assert 'a bug reached by a command' in node.controller.last_error
    assert c.call('stop').success            # still serving


def test_a_refused_service_call_is_reported_by_its_name_not_its_success_text(in_process) -> None:
    """/diagnostics read 'stage and drill stopped: stop refused: node is FAULT' for a ~/stop
    that did not stop anything: the refusal was labelled with the success message."""
    node, c, backend = in_process
    assert c.spin(lambda: c.latest() is not None, 10.0)
    assert c.call('zero').success
    node.set_parameters([Parameter('step_m', value=0.070)])
    res = c.call('step_forward')
    assert not res.success
    assert node.controller.last_rejection.startswith('~/step_forward: '), node.controller.last_rejection
    assert 'started' not in node.controller.last_rejection


def test_motion_parameters_that_contradict_each_other_are_refused(in_process) -> None:
    """A default speed above the speed limit (or a drill speed above the drill limit) would
    make every default move (or ~/drill true) fail later; the set is refused now, whole."""
    node, c, backend = in_process
    motion = node.controller.motion
    for batch in ([Parameter('max_speed_mps', value=0.001)],              # default 0.0015 above it
                  [Parameter('insertion_speed_mps', value=0.008)],        # above max 0.005
                  [Parameter('max_drill_speed_rad_s', value=10.0)],      # default 33.5 above it
                  [Parameter('step_m', value=0.002), Parameter('drill_speed_rad_s', value=41.0),
                   Parameter('max_drill_speed_rad_s', value=40.0)]):
        result = node.set_parameters_atomically(batch)
        assert not result.successful, batch
        assert node.controller.motion == motion
        assert all(node.get_parameter(p.name).value == getattr(motion, p.name) for p in batch)
    ok = node.set_parameters_atomically([Parameter('max_speed_mps', value=0.001),
                                         Parameter('insertion_speed_mps', value=0.001)])
    assert ok.successful and node.controller.motion.max_speed_mps == 0.001


def test_soft_limits_agree_with_the_device_to_the_step(in_process) -> None:
    """A limit between two steps: the node refuses what the firmware would, before sending it."""
    node, c, backend = in_process
    assert c.spin(lambda: node.state.value == 'CONNECTED' and c.latest() is not None, 10.0)
    assert c.call('zero').success
    assert node.set_parameters([Parameter('soft_limit_max_m', value=0.0200013)])[0].successful
    for target in (0.0200013, 0.0200013 + 1e-9):          # 8000.52 steps: the device allows 8000
        before = node.controller.rejected
        c.cmd_pub.publish(JointState(name=['ctsdr_insertion'], position=[target]))
        assert c.spin(lambda before=before: node.controller.rejected > before, 3.0)
        assert 'outside soft limits' in node.controller.last_error, node.controller.last_error
    assert c.caught_up(node)
    assert backend.probe().steps == 0


def test_silent_device_is_stopped_after_reconnect(in_process) -> None:
    """Replies lost while the device still obeys: on reconnect the node stops it first."""
    node, c, backend = in_process
    start_insertion(c, backend, target_m=0.05, speed_mps=0.002, drill=True)
    backend.sim.drop_replies(10**6)
    assert c.spin(lambda: node.state.value == 'FAULT', 3.0)
    backend.sim.drop_replies(0)
    assert c.spin(lambda: node.state.value == 'CONNECTED', 5.0)
    assert c.spin(lambda: backend.probe().t - backend.probe().last_step_t > 0.3, 3.0)
    p = backend.probe()
    assert not p.drill_on and p.steps < 0.05 * SPM
    assert c.spin(lambda: list(c.latest().velocity) == [0.0, 0.0], 2.0)


@settings(max_examples=15, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(garbage=st.binary(min_size=1, max_size=120))
def test_garbage_from_the_device_never_moves_or_breaks_the_node(in_process, garbage: bytes) -> None:
    node, c, backend = in_process
    assert c.spin(lambda: node.state.value == 'CONNECTED' and c.latest() is not None, 10.0)
    if not node.controller.device_status or node.controller.device_status.state is not P.State.IDLE:
        assert c.call('zero').success
    steps = backend.probe().steps
    bad_before = node.controller.link.stats.bad_lines
    backend.sim.inject_garbage(garbage + b'\n')
    n = len(c.joints)
    assert c.spin(lambda: len(c.joints) > n + 5, 2.0)          # still publishing
    assert node.state.value == 'CONNECTED'
    if any(b not in (0x0A, 0x0D) for b in garbage):        # a non-empty line: counted, not obeyed
        assert node.controller.link.stats.bad_lines > bad_before
    js = c.latest()
    assert all(math.isfinite(x) for x in (*js.position, *js.velocity))
    assert backend.probe().steps == steps and not backend.probe().drill_on


# --- the node as a process --------------------------------------------------------------------

@pytest.fixture(params=['sim', pytest.param('firmware', marks=pytest.mark.firmware)])
def any_backend(request) -> Iterator[object]:
    b = make_backend(request.param)
    try:
        yield b
    finally:
        b.close()


def _drive_until_moving(c: Client, backend) -> None:
    start_insertion(c, backend, target_m=0.05, speed_mps=None, drill=True, min_steps=400, timeout_s=20.0)


@pytest.fixture
def watchdog_ms() -> int:
    """drive_node's device watchdog; a test parametrizes its own to override it."""
    return 250


@pytest.fixture
def node_process(any_backend, rclpy_context, ros_env,
                 watchdog_ms: int) -> Iterator[tuple[subprocess.Popen, Client, object]]:
    """drive_node as its own process on the back-end's port, and a test client."""
    executor = SingleThreadedExecutor(context=rclpy_context)
    c = Client(rclpy_context, executor)
    proc = subprocess.Popen(
        [sys.executable, '-m', 'ctsdr_drive.drive_node', '--ros-args', '-p', f'port:={any_backend.port}',
         '-p', f'watchdog_ms:={watchdog_ms}', '-p', 'insertion_speed_mps:=0.005', '-p', 'accel_mps2:=0.05',
         '--log-level', 'warn'],
        env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        yield proc, c, any_backend
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()
        proc.stdout.close()
        c.node.destroy_node()
        executor.shutdown()


@pytest.mark.slow
def test_kill_9_of_the_node_trips_the_device_watchdog(node_process) -> None:
    proc, c, any_backend = node_process
    _drive_until_moving(c, any_backend)
    t_kill = any_backend.probe().t
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=5)
    assert wait_for(lambda: (lambda p: not p.drill_on and math.isfinite(p.last_step_t)
                             and any_backend.probe().t - p.last_step_t > 0.2)(any_backend.probe()), 3.0)
    p = any_backend.probe()
    stop_s, drill_s = p.last_step_t - p.last_line_t, p.drill_off_t - p.last_line_t
    speed, accel = 0.005 * SPM, 0.05 * SPM
    print(f'\n[{any_backend.name}] kill -9: last STEP {1000 * stop_s:.1f} ms, drill off '
          f'{1000 * drill_s:.1f} ms after the last frame from the host '
          f'({1000 * (p.last_step_t - t_kill):.1f} / {1000 * (p.drill_off_t - t_kill):.1f} ms '
          'after the kill)')
    # The safety property: the device watchdog (never before its 250 ms) turns the drill off and
    # stops the stage well short of the target. The bound is generous for a loaded CI box; the
    # tight figures (250 ms + the v/a = 100 ms controlled stop) are test/bench_drive.py's.
    assert 0.25 <= stop_s <= GENEROUS_S + speed / accel
    assert 0.25 <= drill_s <= GENEROUS_S
    assert p.last_step_t - t_kill <= GENEROUS_S + speed / accel
    assert p.steps < 0.05 * SPM


@pytest.mark.slow
@pytest.mark.parametrize('signum', [signal.SIGTERM, signal.SIGINT], ids=['SIGTERM', 'SIGINT'])
# A loaded box can starve drive_node's heartbeat for more than 250 ms while it drives; that
# would raise COMM_WATCHDOG before the signal and fail the NONE below for the wrong reason.
# 1 s keeps the watchdog out of the way (the kill -9 test keeps 250 ms: it is about it).
@pytest.mark.parametrize('watchdog_ms', [1000])
def test_signal_stops_drill_and_stage_first(node_process, signum) -> None:
    from ctsdr_drive.link import DriveLink
    proc, c, any_backend = node_process
    _drive_until_moving(c, any_backend)
    t_term = any_backend.probe().t
    proc.send_signal(signum)
    assert proc.wait(timeout=10) == 0, proc.stdout.read()
    assert wait_for(lambda: (lambda p: not p.drill_on and
                             any_backend.probe().t - p.last_step_t > 0.2)(any_backend.probe()), 3.0)
    p = any_backend.probe()
    # generous bounds (figures: test/bench_drive.py); that the node, not the watchdog, stopped
    # it is asserted below from the device's state
    assert p.drill_off_t - t_term < GENEROUS_S and p.last_step_t - t_term < GENEROUS_S + 0.1
    lk = DriveLink(any_backend.port)
    lk.open()
    try:
        lk.handshake()
        lk.command('Q')
        assert lk.last_status.state is P.State.IDLE     # stopped by the node, not by the watchdog
        assert lk.last_status.alarm is P.Alarm.NONE
    finally:
        lk.close()


def test_config_file_declares_only_known_parameters(rclpy_context) -> None:
    """config/drive_node.yaml loads into the node with the types it declares."""
    import yaml
    from ctsdr_drive.drive_node import DriveNode
    from drive_backends import REPO_ROOT
    config = REPO_ROOT / 'config' / 'drive_node.yaml'
    values = yaml.safe_load(config.read_text())['drive_node']['ros__parameters']
    node = DriveNode(context=rclpy_context, cli_args=['--ros-args', '--params-file', str(config),
                                                      '-p', 'port:=/nonexistent/ttyCTSDR'])
    try:
        for name, value in values.items():
            if name != 'port':
                assert node.get_parameter(name).value == pytest.approx(value), name
        assert node.get_parameter('port').value == '/nonexistent/ttyCTSDR'
        assert node.state.value == 'DISCONNECTED'
        res = node.set_parameters([Parameter('port', value='/dev/other')])[0]
        assert not res.successful                       # read-only
        res = node.set_parameters([Parameter('soft_limit_min_m', value=0.07)])[0]
        assert not res.successful and 'soft_limit_min_m' in res.reason
    finally:
        node.safe_stop()
        node.close()
        node.destroy_node()


@pytest.mark.parametrize(('overrides', 'message'), [
    ({'reply_timeout_s': 0.25}, r'0\.350 s must be below watchdog_ms 250 ms'),
    ({'heartbeat_period_s': 0.2, 'watchdog_ms': 300}, r'must be below watchdog_ms 300 ms'),
    ({'watchdog_ms': 20}, r'watchdog_ms = 20: expected 50\.\.5000'),
])
def test_link_timing_that_would_trip_the_watchdog_is_refused(rclpy_context, overrides,
                                                             message) -> None:
    from ctsdr_drive.drive_node import DriveNode
    params = [Parameter('port', value='/nonexistent/ttyCTSDR')] + [
        Parameter(name, value=value) for name, value in overrides.items()]
    with pytest.raises(DriveError, match=message):
        DriveNode(context=rclpy_context, parameter_overrides=params)


def test_default_link_timing_survives_one_lost_frame(rclpy_context) -> None:
    from ctsdr_drive.drive_node import DriveNode
    node = DriveNode(context=rclpy_context,
                     parameter_overrides=[Parameter('port', value='/nonexistent/ttyCTSDR')])
    try:
        gap_s = node.get_parameter('heartbeat_period_s').value \
            + node.get_parameter('reply_timeout_s').value
        assert gap_s < node.get_parameter('watchdog_ms').value / 1000.0
    finally:
        node.destroy_node()


# --- the no-supervisor interlock (require_supervisor) ---------------------------------------------

def test_supervisor_refusal_rules() -> None:
    from ctsdr_drive.drive_node import supervisor_refusal
    base = dict(require=True, supervisor_present=False, drill_on=False, stage_moving=False,
                starts_insertion=False, starts_drill=False, topic='/supervisor/state')
    assert supervisor_refusal(**base) is None
    assert supervisor_refusal(**{**base, 'starts_insertion': True}) is None      # drill off
    assert supervisor_refusal(**{**base, 'starts_drill': True}) is None          # stage still
    assert 'insertion with the drill on' in supervisor_refusal(
        **{**base, 'starts_insertion': True, 'drill_on': True})
    assert 'insertion with the drill on' in supervisor_refusal(
        **{**base, 'starts_insertion': True, 'starts_drill': True})
    assert 'drill on while the stage moves' in supervisor_refusal(
        **{**base, 'starts_drill': True, 'stage_moving': True})
    assert supervisor_refusal(**{**base, 'starts_insertion': True, 'drill_on': True,
                                 'supervisor_present': True}) is None
    assert supervisor_refusal(**{**base, 'starts_insertion': True, 'drill_on': True,
                                 'require': False}) is None


@pytest.fixture
def guarded_node(rclpy_context, sim_backend) -> Iterator[tuple[object, Client, object]]:
    """drive_node with require_supervisor true (as config/drive_node.yaml sets it)."""
    from ctsdr_drive.drive_node import DriveNode
    executor = SingleThreadedExecutor(context=rclpy_context)
    node = DriveNode(context=rclpy_context, parameter_overrides=[
        Parameter('port', value=sim_backend.port), Parameter('reconnect_period_s', value=0.2),
        Parameter('watchdog_ms', value=1000), Parameter('require_supervisor', value=True)])
    executor.add_node(node)
    client = Client(rclpy_context, executor)
    try:
        yield node, client, sim_backend
    finally:
        node.safe_stop()
        node.close()
        executor.remove_node(node)
        node.destroy_node()
        client.node.destroy_node()
        executor.shutdown()


def test_without_a_supervisor_insertion_with_the_drill_on_is_refused(guarded_node) -> None:
    """No publisher of /supervisor/state: drill alone and insertion alone are allowed, the two
    together are refused with the reason; once a supervisor's state publisher is on the graph
    the same commands are accepted."""
    from std_msgs.msg import String
    from rclpy.qos import DurabilityPolicy, QoSProfile
    node, c, backend = guarded_node
    assert c.spin(lambda: c.latest() is not None, 10.0)
    assert c.call('zero').success
    # insertion with the drill off: allowed
    c.cmd_pub.publish(JointState(name=['ctsdr_insertion'], position=[0.002], velocity=[0.005]))
    assert c.spin(lambda: backend.probe().steps > 50, 5.0)
    # the drill on while the stage moves: refused, the drill stays off
    res = c.call('drill', True)
    assert not res.success and 'no supervisor' in res.message and '/supervisor/state' in res.message
    assert not backend.probe().drill_on
    assert c.spin(lambda: abs(node.controller.device_status.speed_sps) == 0
                  and node.controller.device_status.state is P.State.IDLE, 10.0)
    # the drill alone at rest: allowed; then any insertion move is refused, nothing moves
    assert c.call('drill', True).success
    assert c.spin(lambda: backend.probe().drill_on, 5.0)
    steps = backend.probe().steps
    res = c.call('step_forward')
    assert not res.success and 'insertion with the drill on refused' in res.message
    rejected = node.controller.rejected
    c.cmd_pub.publish(JointState(name=['ctsdr_insertion'], position=[0.01], velocity=[0.005]))
    assert c.spin(lambda: node.controller.rejected > rejected, 5.0)
    assert 'no supervisor' in node.controller.last_rejection
    assert c.caught_up(node) and backend.probe().steps == steps
    # a supervisor on the graph (its latched state publisher): the insertion is accepted
    latched = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    import rclpy
    supervisor = rclpy.create_node('supervisor', context=c.node.context)
    try:
        pub = supervisor.create_publisher(String, '/supervisor/state', latched)
        pub.publish(String(data='ok'))
        assert c.spin(lambda: node.count_publishers('/supervisor/state') > 0, 10.0)
        assert c.call('step_forward').success
        assert c.spin(lambda: backend.probe().steps > steps + 50, 5.0)
    finally:
        supervisor.destroy_node()
