"""Faults injected mid-trial (stage moving, drill on) into the whole sim rig, through the
trial runner: `ctsdr_tools.bringup.Rig` (every node its own process, real DDS, the mock
ODiSI on TCP, sim_stage on a pty, rosbag2 bags), `RosTrialRig` and `TrialRunner`.

One rig serves the module (a bringup costs ~20 s on the 2-core box); each test runs one
short trial (stage 0 -> 10 mm -> 0 at 3x speed), injects its fault when the stage is
moving with the drill on, asserts the outcome, and leaves the rig ready for the next
(supervisor reset, drive zeroed at 0). The tests run in file order; the serial unplug is
last because it leaves the device in its comm-watchdog alarm until the next zero.
Outcomes (docs/bringup.md, "Faults during a trial"):

  garbage on the ODiSI stream   counted drop on odisi_node's /diagnostics, stream resyncs,
                                no trip: the trial completes (one lost frame < shape timeout)
  mock ODiSI restart            trip interrogator_lost, trial aborts, link recovers, no
                                strain/shape stamp repeated or back-dated across the gap
  kill -9 of shape_node         trip shape_timeout, the device turns the drill off; with
  (on_trip: pause)              on_trip pause the operator confirms, the step is repeated
  kill -9 of bag_recorder       trial aborts; `ctsdr bag recover` makes the bag readable,
                                loss window printed (the recorder's 1 s bound is
                                docs/bags.md's), at least half the strain kept
  serial link cut (board on)    the device's comm watchdog stops drill and stage (sim_stage's
                                own output), drive_node reports FAULT, the trial aborts
"""
from __future__ import annotations

import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import time
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from bag_helpers import header_stamp_ns, read_topic
from conftest import REPO_ROOT, next_domain_id

from ctsdr_tools.bringup import Rig
from ctsdr_tools.rig_client import RigError
from ctsdr_tools.trial import Protocol, TrialAborted, TrialError, TrialRunner, parse_protocol
from ctsdr_tools.trial_ros import SIM_MAX_SPEED_MPS, RosTrialRig

pytestmark = [pytest.mark.ros, pytest.mark.slow, pytest.mark.timeout(300)]

TIME_SCALE = 3.0            # stage at 4.5 mm/s: a 10 mm step is 2.2 s of motion
# the loaded box: docs/bringup.md, "Inter-shape gaps", has the figures
SHAPE_TIMEOUT_S = 0.5
# Generous pass/fail bound; the measured figure is printed. 1.5 s was not enough: a CI run
# starved drive_node for 1.1-1.6 s while bringup restarted the killed shape_node. That the
# drill went off on the trip and not at the trial's end is proven by the order of sim_stage's
# lines (off before the repeated step moves), not by this bound.
DRILL_STOP_BOUND_S = 5.0
# The device's comm watchdog on this rig (config: 250 ms; the firmware's stop on it is
# proven under simavr with the shipped value). A clean-clone CI run on 2026-12-15 starved
# drive_node of the CPU for ~1.1-1.6 s while bringup restarted the killed shape_node: no
# heartbeat, no ~/stop answer, and at 1000 ms the device tripped COMM_WATCHDOG mid-test
# (drive_node.log: last traffic <= 795.26, supervisor's stop unanswered at 796.12, trip at
# 796.26). 3 s rides such a stall out; the link-cut test's bound scales with it.
WATCHDOG_MS = 3000
# drive_node calls the link lost after 1 + 3 retries of one frame unanswered: at 0.3 s that
# was a sim_stage stall of 1.2 s, which the loaded box produces (the trial then aborts where
# the shape_node test expects it to complete). 0.6 s makes it 2.4 s, still below the device
# watchdog (check_link_timing: heartbeat 0.1 s + 0.6 s < 3 s).
REPLY_TIMEOUT_S = 0.6


def fault_protocol(on_trip: str = 'abort') -> Protocol:
    return parse_protocol({
        'protocol': f'faults_{on_trip}', 'tubes': [{'name': 'R117', 'radius_m': 0.117}],
        'repeats': 1, 'arm': {'straight_m': 0.0}, 'stage': {'travel_m': 0.010, 'step_m': 0.010},
        'speed_mps': 0.0015, 'drill_rpm': 320, 'record_s': 1.0, 'reverse': True,
        'on_trip': on_trip}, f'faults_{on_trip}.yaml')


class FaultRig(RosTrialRig):
    """RosTrialRig plus the test's eyes: a fault armed to fire (once, on the runner's thread)
    when the stage moves with the drill on, and every strain/shape stamp seen on the topics."""

    def __init__(self, rig: Rig, *, out_dir: Path) -> None:
        super().__init__(rig, out_dir=out_dir)
        from diagnostic_msgs.msg import DiagnosticArray
        from nav_msgs.msg import Path as PathMsg
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import PointCloud2
        # deep: this node is spun one callback per spin_once between the runner's checks
        # (and not at all while bringup restarts a process), so a 100-deep history (3 s of
        # strain) can overflow on a loaded box and drop stamps the recorder did keep
        reliable = QoSProfile(depth=2000, reliability=ReliabilityPolicy.RELIABLE)
        self.strain_stamps: list[int] = []
        self.shape_stamps: list[int] = []
        self.node.create_subscription(PointCloud2, 'strain',
                                      lambda raw: self.strain_stamps.append(header_stamp_ns(raw)),
                                      reliable, raw=True)
        self.node.create_subscription(PathMsg, 'shape', self._on_shape, reliable, raw=True)
        self.odisi: dict[str, str] = {}
        self.recorder_reports: list[tuple[float, str]] = []
        self.recorder_intake_ms: list[str] = []     # its `intake delay max [ms]`, per report
        self.drive: list[dict[str, str]] = []
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diag, reliable)
        self._fault: Callable[[], None] | None = None
        self.fired_at = math.nan        # UNIX time the fault was injected

    def _on_shape(self, raw: bytes) -> None:
        self.shape_stamps.append(header_stamp_ns(raw))

    def _on_diag(self, msg) -> None:
        for status in msg.status:
            values = {kv.key: kv.value for kv in status.values}
            if status.name.startswith('odisi_node'):
                self.odisi = values
            elif status.name.startswith('bag_recorder'):
                self.recorder_reports.append((time.monotonic(), values.get('state', '')))
                self.recorder_intake_ms.append(values.get('intake delay max [ms]', '?'))
            elif status.name.startswith('ctsdr_drive'):
                self.drive.append({'level': str(int.from_bytes(status.level, 'little')
                                                if isinstance(status.level, bytes)
                                                else status.level),
                                   'message': status.message, **values})

    def arm_fault(self, fault: Callable[[], None]) -> None:
        self._fault, self.fired_at = fault, math.nan

    def moving_with_drill_on(self) -> bool:
        c = self.client
        speed = c.joint_value('ctsdr_insertion', 'velocity')
        return c.drill_rad_s > 20.0 and abs(speed) > 1e-3 and c.insertion_m > 0.002

    def _check(self) -> None:
        if self._fault is not None and self.moving_with_drill_on():
            fault, self._fault = self._fault, None
            self.fired_at = time.time()
            fault()
        super()._check()

    def set_parameter(self, node: str, name: str, value: str) -> None:
        from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
        from rcl_interfaces.srv import SetParameters
        client = self.node.create_client(SetParameters, f'/{node}/set_parameters')
        try:
            self.client.spin_until(client.service_is_ready, 10.0, f'{node} parameters')
            future = client.call_async(SetParameters.Request(parameters=[Parameter(
                name=name, value=ParameterValue(type=ParameterType.PARAMETER_STRING,
                                                string_value=value))]))
            self.client.spin_until(future.done, 10.0, f'{node} to take {name}')
            assert all(r.successful for r in future.result().results), future.result()
        finally:
            self.node.destroy_client(client)

    def ready_again(self) -> None:
        """After a fault: supervisor reset (once its cause is gone), stage back at 0, zeroed.

        Retried as a whole: the move back arms the supervisor (policy `motion`), and on an
        overloaded box a shape gap may trip it again and stop the move."""
        for attempt in range(3):
            try:
                try:
                    self._call(self._drive_reset, 'drive_node/reset')
                except TrialError:
                    pass            # nothing latched
                if self.trip() is not None:
                    self.reset_trip()
                if math.isfinite(self.client.insertion_m) and abs(self.client.insertion_m) > 2e-5:
                    self.client.move_to(0.0, SIM_MAX_SPEED_MPS, self.rig.poll)
                self.home()
                return
            except (RigError, TrialError):
                if attempt == 2:
                    raise
                self.client.spin_for(1.0)


@dataclass
class Harness:
    rig: Rig
    ros: FaultRig
    out: Path
    messages: list[str]
    gaps: Path          # GAP_LISTENER's record

    def runner(self, on_trip: str = 'abort', confirm: Callable[[str], bool] = lambda _t: True,
               *, interactive: bool = False) -> TrialRunner:
        return TrialRunner(self.ros, fault_protocol(on_trip), time_scale=TIME_SCALE,
                           confirm=confirm, interactive=interactive, log=self.messages.append)

    def process(self, name: str):
        return self.rig.running[name].process

    def bag_events(self, bag: Path) -> list[dict]:
        from ctsdr_bag.reading import deserialize, iter_messages, open_bag
        with open_bag(bag) as reader:
            return [json.loads(deserialize(m.data, m.msgtype).data)
                    for m in iter_messages(reader, topics=['/trial_events'])]

    def last_bag(self) -> Path:
        bags = sorted((p for p in (self.out / 'bags').iterdir() if p.is_dir()),
                      key=lambda p: p.stat().st_mtime)
        return bags[-1]


@pytest.fixture(scope='module')
def harness(tmp_path_factory) -> Iterator[Harness]:
    out = tmp_path_factory.mktemp('trial_faults')
    env = {**os.environ, 'ROS_DOMAIN_ID': str(next_domain_id()),
           'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST', 'PYTHONUNBUFFERED': '1'}
    messages: list[str] = []
    overrides = [f'bag_recorder.output_folder={out / "bags"}',
                 f'drive_node.max_speed_mps={SIM_MAX_SPEED_MPS}',
                 f'sim_arm.max_speed_mps={SIM_MAX_SPEED_MPS}',
                 f'supervisor.shape_timeout_s={SHAPE_TIMEOUT_S}',
                 # the loaded box starves sim_stage or drive_node for > 1 s at times: the
                 # host would call the link lost, the device its host (WATCHDOG_MS above)
                 f'drive_node.watchdog_ms={WATCHDOG_MS}',
                 f'drive_node.reply_timeout_s={REPLY_TIMEOUT_S}']
    with Rig('sim', log_dir=out / 'logs', overrides=overrides, env=env,
             log=messages.append) as rig:
        rig.group.start('gap_listener', [sys.executable, '-c', GAP_LISTENER,
                                         str(out / 'gaps.txt')])
        ros = FaultRig(rig, out_dir=out)
        try:
            protocol = fault_protocol()
            ros.home()
            ros.prepare_tube(protocol, protocol.tubes[0])
            if ros.trip() is not None:      # tripped at start-up (no shape yet): at rest
                ros.reset_trip()
            yield Harness(rig, ros, out, messages, out / 'gaps.txt')
        finally:
            ros.close()


@pytest.fixture
def rig_ready(harness: Harness) -> Harness:
    """Each fault starts from a ready rig (supervisor reset, drive zeroed at 0), whatever the
    test before it left behind."""
    harness.ros.ready_again()
    return harness


ESTOP_ONLY = frozenset({'ESTOP'})


def strictly_increasing(stamps: list[int]) -> bool:
    return all(b > a for a, b in zip(stamps, stamps[1:]))


# A listener process that only spins: shape and strain arrival times as a supervisor gets
# them (the test's own node is not spun while the runner blocks in a call).
GAP_LISTENER = r'''
import struct, sys, time
import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.qos import QoSProfile, ReliabilityPolicy
from nav_msgs.msg import Path
from sensor_msgs.msg import PointCloud2
rclpy.init()
node = rclpy.create_node('gap_listener')
out = open(sys.argv[1], 'w', buffering=1)
def callback(kind):
    def on(raw):
        sec, nanosec = struct.unpack_from('<iI', raw, 4)
        out.write(f'{kind} {time.time_ns()} {sec * 1_000_000_000 + nanosec}\n')
    return on
qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
node.create_subscription(Path, 'shape', callback('shape'), qos, raw=True)
node.create_subscription(PointCloud2, 'strain', callback('strain'), qos, raw=True)
try:
    rclpy.spin(node)
except (KeyboardInterrupt, ExternalShutdownException):
    pass
'''


def print_chain_gaps(path: Path, t0_ns: int, t1_ns: int, what: str) -> None:
    """Inter-shape gaps as a listener process saw them between t0 and t1, and where each
    gap > 100 ms came from: a frame missing upstream (the stamps gap too), or the chain
    late (stamps regular) while strain kept arriving (shape_node late), or both late at
    once (the listener itself, i.e. the whole box, starved). README figures."""
    rows: dict[str, list[tuple[int, int]]] = {'shape': [], 'strain': []}
    for line in listener_lines(path):
        kind, arrival, stamp = line.split()
        if t0_ns <= int(arrival) <= t1_ns:
            rows[kind].append((int(arrival), int(stamp)))
    shapes, strains = rows['shape'], rows['strain']
    if len(shapes) < 2:
        print(f'\n{what}: {len(shapes)} shapes')
        return
    gaps = [((b[0] - a[0]) / 1e6, (b[1] - a[1]) / 1e6, a[0], b[0])
            for a, b in zip(shapes, shapes[1:])]
    big = [g for g in gaps if g[0] > 100]
    upstream = sum(g[1] > 100 for g in big)
    both = sum(1 for g in big if g[1] <= 100 and not any(g[2] < t < g[3] for t, _ in strains))
    ages = sorted((a - st) / 1e6 for a, st in shapes)
    arrival = sorted(g[0] for g in gaps)
    print(f'\n{what} (load average {os.getloadavg()[0]:.1f}): {len(shapes)} shapes, arrival gap '
          f'median {arrival[len(arrival) // 2]:.0f} ms, max {arrival[-1]:.0f} ms; {len(big)} gaps '
          f'> 100 ms: {upstream} with a frame missing upstream, {both} with strain starved too '
          f'(the box), {len(big) - upstream - both} shape_node alone; shape age at arrival '
          f'median {ages[len(ages) // 2]:.0f} ms, p99 {ages[int(0.99 * (len(ages) - 1))]:.0f} ms, '
          f'max {ages[-1]:.0f} ms')


def listener_strain_stamps(path: Path) -> set[int]:
    """Every strain stamp GAP_LISTENER saw: a second witness of what the rig published, from
    a process that does nothing but spin (the test's node may fall behind)."""
    stamps = set()
    for line in listener_lines(path):
        fields = line.split()
        if len(fields) == 3 and fields[0] == 'strain':
            stamps.add(int(fields[2]))
    return stamps


def listener_lines(path: Path) -> list[str]:
    """GAP_LISTENER's whole lines: it is still writing, so its last line may be cut short."""
    text = path.read_text()
    return text[:text.rfind('\n') + 1].splitlines()


def device_lines(log: Path, since: float) -> list[dict[str, str]]:
    """sim_stage's own record of its outputs (README: sim_stage), after UNIX time `since`."""
    out = []
    for line in log.read_text(errors='replace').splitlines():
        m = re.match(r'sim_stage: device t=(\S+) (.*)', line)
        if m and float(m.group(1)) >= since:
            out.append({'t': m.group(1), **dict(kv.split('=') for kv in m.group(2).split())})
    return out


def _participants_in_this_process() -> int:
    """Fast DDS runs one event thread per participant: 'dds.ev.0', 'dds.ev.1', ..."""
    tasks = Path('/proc/self/task')
    return sum(1 for task in tasks.iterdir()
               if (task / 'comm').read_text().strip().startswith('dds.ev.'))


def test_the_trial_runner_is_no_participant_of_its_own(harness: Harness, tmp_path) -> None:
    """A participant joining the running rig stalls every node for up to a third of a second
    on a loaded machine (docs/bringup.md, "One participant for the rig's clients"): the
    trial runner's node lives in the rig's participant, made before the first node."""
    before = _participants_in_this_process()
    assert before >= 1                              # the rig's own participant is counted
    extra = RosTrialRig(harness.rig, out_dir=tmp_path)
    try:
        assert _participants_in_this_process() == before
        assert extra.context is harness.rig.context
    finally:
        extra.close()


def test_garbage_on_the_odisi_stream_is_a_counted_drop_and_the_trial_completes(
        rig_ready: Harness) -> None:
    harness = rig_ready
    ros = harness.ros
    dropped0 = int(ros.odisi.get('dropped', '0'))
    shots = []

    def garbage() -> None:
        shots.append(time.time())
        ros.set_parameter('mock_odisi', 'inject_fault', 'garbage')
    ros.arm_fault(garbage)
    t0 = time.time_ns()
    result = harness.runner().run_trial(fault_protocol().tubes[0], 1)
    print_chain_gaps(harness.gaps, t0, time.time_ns(), 'a complete trial (one garbage burst)')
    assert shots, 'the fault never fired (no move with the drill on?)'
    assert not result.aborted and len(result.snapshots) == 2
    # the drop is counted on /diagnostics (published once a second)
    ros.client.spin_until(lambda: int(ros.odisi.get('dropped', '0')) > dropped0, 5.0,
                          'the drop on /diagnostics')
    assert int(ros.odisi['garbage bytes']) > 0 or any(
        k.startswith('drop ') and int(v) > 0 for k, v in ros.odisi.items()), ros.odisi
    # resynchronised: strain after the garbage, one frame lost at most per burst
    after = [s for s in ros.strain_stamps if s > shots[0] * 1e9]
    assert len(after) > 30, len(after)
    events = harness.bag_events(harness.last_bag())
    assert [e['event'] for e in events][-1] == 'trial_end'
    assert not [e for e in events if e['event'] == 'trip']


def test_mock_odisi_restart_mid_trial_trips_and_the_link_recovers_without_invented_frames(
        rig_ready: Harness) -> None:
    harness = rig_ready
    ros, rig = harness.ros, harness.rig
    strain0, shape0 = len(ros.strain_stamps), len(ros.shape_stamps)
    mock = harness.process('mock_odisi')
    ros.arm_fault(lambda: os.kill(mock.popen.pid, signal.SIGKILL))
    # on_trip pause without an operator (`ctsdr trial --yes`): a blanket yes never resets
    # a safety trip, the trial aborts as with on_trip abort
    disconnects = int(ros.odisi.get('disconnects', '0'))
    with pytest.raises(TrialAborted, match='supervisor tripped'):
        harness.runner('pause', interactive=False).run_trial(fault_protocol().tubes[0], 1)
    fired = ros.fired_at
    assert math.isfinite(fired)
    bag = harness.last_bag()
    events = harness.bag_events(bag)
    trip = next(e for e in events if e['event'] == 'trip')
    # interrogator_lost (odisi_node's link state, ms after the FIN) or shape_timeout; on an
    # overloaded box strain_refused (stale joint states) may name the trip first
    assert trip['cause'] in ('interrogator_lost', 'shape_timeout', 'strain_refused'), trip
    assert [e['event'] for e in events][-2:] == ['trip', 'abort']
    # the rig restarts the mock (policy: backoff) on the same port; odisi_node reconnects
    ros.client.spin_until(lambda: harness.process('mock_odisi') is not mock, 10.0,
                          'the mock restarted', rig.poll)
    gap_end = len(ros.strain_stamps)
    ros.client.spin_until(lambda: len(ros.strain_stamps) > gap_end + 20, 30.0,
                          'strain after the restart', rig.poll)
    ros.client.wait_for_shapes(rig.poll)
    ros.client.spin_until(lambda: int(ros.odisi.get('disconnects', '0')) > disconnects, 5.0,
                          "the link loss on odisi_node's /diagnostics", rig.poll)
    # no frame invented: across the gap every stamp is new and later than the one before,
    # on the topics and in the bag (the instrument's clock, not the mock's start time)
    strain, shape = ros.strain_stamps[strain0:], ros.shape_stamps[shape0:]
    assert strictly_increasing(strain) and strictly_increasing(shape)
    gap_start, gap_end = max(zip(strain, strain[1:]), key=lambda ab: ab[1] - ab[0])
    gap = (gap_end - gap_start) / 1e9
    assert gap > 0.3, f'no gap in the strain stamps ({gap:.3f} s) across a mock restart'
    # the outage in the stamps is where the kill was: nothing stamped between the last frame
    # before the kill (0.2 s slack) and the restarted stream's first one
    assert gap_start <= fired * 1e9 + 0.2e9 < gap_end, (gap_start / 1e9, fired, gap_end / 1e9)
    bag_strain = [header_stamp_ns(raw) for _, raw in read_topic(bag, '/strain')]
    bag_shape = [header_stamp_ns(raw) for _, raw in read_topic(bag, '/shape')]
    assert bag_strain and strictly_increasing(bag_strain) and strictly_increasing(bag_shape)
    # nothing made up in the bag either: every strain stamp in it is one the rig published
    # (the bag may or may not reach into the restarted stream: the trial's bag stops at the
    # abort, and on a loaded box the stream may be back before that)
    published = set(ros.strain_stamps) | listener_strain_stamps(harness.gaps)
    assert set(bag_strain) <= published, sorted(set(bag_strain) - published)[:5]
    assert not [s for s in bag_strain if gap_start < s < gap_end]
    print(f'\nmock ODiSI restart mid-trial: strain gap {gap:.2f} s on the topic')


def test_kill_9_of_shape_node_with_on_trip_pause_stops_the_drill_and_repeats_the_step(
        rig_ready: Harness) -> None:
    harness = rig_ready
    ros, rig = harness.ros, harness.rig
    shape = harness.process('shape_node')
    asked: list[str] = []

    def confirm(text: str) -> bool:
        asked.append(text)
        return True
    ros.arm_fault(lambda: os.kill(shape.popen.pid, signal.SIGKILL))
    result = harness.runner('pause', confirm, interactive=True).run_trial(
        fault_protocol().tubes[0], 1)
    fired = ros.fired_at
    assert math.isfinite(fired) and not result.aborted
    assert rig.restarts('shape_node') >= 1
    assert any('supervisor tripped (shape_timeout)' in a for a in asked), asked
    # the device turned the drill off, seen from sim_stage (not drive_node's word)
    lines = device_lines(harness.rig.log_dir / 'sim_stage.log', fired)
    off = next(float(d['t']) for d in lines if d['drill_rpm'] == '0')
    stopped = next(float(d['t']) for d in lines if d['moving'] == '0')
    print(f'\nkill -9 of shape_node mid-move (shape timeout {SHAPE_TIMEOUT_S} s): drill off '
          f'{1e3 * (off - fired):.0f} ms, stage stopped {1e3 * (stopped - fired):.0f} ms '
          f'after the kill')
    assert off - fired < SHAPE_TIMEOUT_S + DRILL_STOP_BOUND_S
    assert stopped - fired < SHAPE_TIMEOUT_S + DRILL_STOP_BOUND_S
    # on the trip, not at the trial's end: the drill was off before the stage moved again for
    # the repeated step
    moved_again = next((float(d['t']) for d in lines
                        if float(d['t']) > stopped and d['moving'] == '1'), math.inf)
    assert off <= moved_again, (off, stopped, moved_again)
    # the bag holds the trip, then the repeated step's snapshot, and the trial's end
    events = harness.bag_events(harness.last_bag())
    kinds = [e['event'] for e in events]
    trip = events[kinds.index('trip')]
    assert trip['cause'] == 'shape_timeout'
    repeated = [e for e in events[kinds.index('trip'):] if e['event'] == 'snapshot'
                and e['step'] == trip['step']]
    assert repeated, kinds
    assert kinds[-1] == 'trial_end' and kinds.count('snapshot') == 2
    assert len(result.snapshots) == 2
    # the restarted shape_node has the tube's plan (the trial set it on the running node;
    # the rig restarts a crashed one with it), so tip_error and its interlock are live
    assert shape_parameters(ros, ['planned_enabled', 'planned_radius_m']) == [
        True, fault_protocol().tubes[0].radius_m]


def shape_parameters(ros, names: list[str]) -> list:
    from rcl_interfaces.srv import GetParameters
    client = ros.node.create_client(GetParameters, '/shape_node/get_parameters')
    try:
        ros.client.spin_until(client.service_is_ready, 30.0, 'shape_node parameters')
        future = client.call_async(GetParameters.Request(names=names))
        ros.client.spin_until(future.done, 30.0, 'shape_node parameters')
        values = future.result().values
        return [v.bool_value if v.type == 1 else v.double_value for v in values]
    finally:
        ros.node.destroy_client(client)


def test_kill_9_of_the_recorder_mid_trial_leaves_a_recoverable_bag(rig_ready: Harness) -> None:
    harness = rig_ready
    ros = harness.ros
    recorder = harness.process('bag_recorder')
    ros.arm_fault(lambda: os.kill(recorder.popen.pid, signal.SIGKILL))
    strain0 = len(ros.strain_stamps)
    with pytest.raises(TrialAborted, match='bag_recorder died'):
        harness.runner().run_trial(fault_protocol().tubes[0], 1)
    fired = ros.fired_at
    bag = harness.last_bag()
    result = subprocess.run([sys.executable, '-m', 'ctsdr_tools.cli', 'bag', 'recover',
                             str(bag)], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stdout + result.stderr
    recorded = [header_stamp_ns(raw) for _, raw in read_topic(bag, '/strain')]
    assert recorded and strictly_increasing(recorded)
    seen = [s for s in ros.strain_stamps[strain0:] if s <= fired * 1e9]
    published = set(ros.strain_stamps) | listener_strain_stamps(harness.gaps)
    assert set(recorded) <= published, sorted(set(recorded) - published)[:5]
    loss_s = fired - recorded[-1] / 1e9
    first_s = fired - recorded[0] / 1e9
    print(f'\nkill -9 of bag_recorder mid-trial: {len(recorded)} strain messages recovered '
          f'(first {first_s:.2f} s before the kill), '
          f'{len([s for s in seen if s > recorded[-1]])} lost, loss window {loss_s:.3f} s '
          f'(load average {os.getloadavg()[0]:.1f}; the recorder\'s last intake delays '
          f'{", ".join(ros.recorder_intake_ms[-4:])} ms)')
    # The recorder's stated bound is 1 s from a message's arrival at the recorder to disk;
    # on the whole rig a message also waits in DDS and for the recorder's subscription
    # thread (its intake delay), which lag on a loaded box: a generous pass/fail bound, the
    # figure is printed (docs/bringup.md has the measured windows, 0.04-0.23 s). A recorder
    # that kept only the bag's first few messages fails the second check: the bag holds at
    # least half of what the rig published from the bag's first strain message to the kill.
    assert loss_s <= 5.0
    window = [s for s in published if recorded[0] <= s <= fired * 1e9]
    assert len(recorded) >= len(window) / 2, (len(recorded), len(window))
    events = harness.bag_events(bag)
    assert events[0]['event'] == 'trial_start'
    # the rig restarted the recorder (policy: backoff); wait until the new one reports (the
    # dead one's service endpoints linger in DDS until their lease ends)
    restarted = time.monotonic()
    # The abort's stop may have escalated to the e-stop on a loaded box (drive_node/stop
    # not confirmed within 3 s): the drill and stage are stopped either way and the next
    # test's ready_again resets it, so an ESTOP does not fail these waits (an ALARM does),
    # but it is said, with the rig's word on the stop.
    ros.client.spin_until(lambda: harness.process('bag_recorder') is not recorder, 10.0,
                          'the recorder restarted', harness.rig.poll, tolerate=ESTOP_ONLY)
    ros.client.spin_until(lambda: any(t > restarted and state == 'idle'
                                      for t, state in ros.recorder_reports), 30.0,
                          'the new recorder reporting idle', harness.rig.poll,
                          tolerate=ESTOP_ONLY)
    if ros.client.device_state_since(restarted) == 'ESTOP':
        warnings.warn('the abort\'s stop escalated to the e-stop: '
                      + '; '.join(m for m in harness.messages if 'drive_node/' in m)[-600:],
                      stacklevel=1)


def test_serial_link_cut_mid_trial_stops_drill_and_stage_by_the_device_watchdog(
        rig_ready: Harness) -> None:
    harness = rig_ready
    ros, rig = harness.ros, harness.rig
    stage = harness.process('sim_stage')
    ros.arm_fault(lambda: os.kill(stage.popen.pid, signal.SIGUSR1))
    drive0 = len(ros.drive)
    try:
        # the trial sees the link lost; on an overloaded box the supervisor may trip first
        # (strain_refused: shape_node gets no fresh joint states without the drive)
        with pytest.raises(TrialAborted, match='drive link lost|supervisor tripped'):
            harness.runner().run_trial(fault_protocol().tubes[0], 1)
        fired = ros.fired_at

        def faults() -> list[dict[str, str]]:
            return [d for d in ros.drive[drive0:]
                    if d.get('node state') in ('FAULT', 'DISCONNECTED')]
        # drive_node's /diagnostics (1 Hz) reporting the fault
        ros.client.spin_until(lambda: bool(faults()), 15.0, 'drive_node reporting the fault',
                              rig.poll, expected_alarm='COMM_WATCHDOG')

        def device_stopped() -> bool:
            lines = device_lines(rig.log_dir / 'sim_stage.log', fired)
            return (any(d['alarm'] == 'COMM_WATCHDOG' for d in lines)
                    and any(d['drill_rpm'] == '0' for d in lines)
                    and any(d['moving'] == '0' for d in lines))
        # the trial aborts when drive_node calls the link lost (~2.4 s), before the device's
        # watchdog (3 s) has fired: wait for sim_stage's lines, the bound below is the check
        ros.client.spin_until(device_stopped, WATCHDOG_MS / 1e3 + 15.0, 'the device watchdog',
                              rig.poll, expected_alarm='COMM_WATCHDOG')
        lines = device_lines(rig.log_dir / 'sim_stage.log', fired)
        watchdog = next(d for d in lines if d['alarm'] == 'COMM_WATCHDOG')
        off = next(float(d['t']) for d in lines if d['drill_rpm'] == '0')
        stopped = next(float(d['t']) for d in lines if d['moving'] == '0')
        print(f'\nserial link cut mid-move: comm watchdog {1e3 * (float(watchdog["t"]) - fired):.0f}'
              f' ms, drill off {1e3 * (off - fired):.0f} ms, stage stopped '
              f'{1e3 * (stopped - fired):.0f} ms after the cut')
        bound = WATCHDOG_MS / 1e3 + DRILL_STOP_BOUND_S
        assert off - fired < bound and stopped - fired < bound
        fault = faults()[0]
        assert fault['level'] == '2' and 'link lost' in fault['message'], ros.drive[drive0:]
        events = harness.bag_events(harness.last_bag())
        assert events[-1]['event'] == 'abort'
        assert re.search('drive link lost|supervisor tripped', events[-1]['reason']), events[-1]
    finally:
        os.kill(stage.popen.pid, signal.SIGUSR2)
    ros.client.spin_until(lambda: ros.client._device[1].get('node state') == 'CONNECTED', 30.0,
                          'drive_node reconnected', rig.poll)


def test_a_bad_parameter_file_is_one_line_and_a_nonzero_exit_from_ctsdr_trial(
        tmp_path: Path) -> None:
    config = tmp_path / 'config'
    shutil.copytree(REPO_ROOT / 'config', config)
    (config / 'supervisor.yaml').write_text('supervisor:\n  ros__parameters: [1, 2\n')
    env = {**os.environ, 'CTSDR_CONFIG_DIR': str(config)}
    for verb in (['trial', str(REPO_ROOT / 'config' / 'protocols' / 'sim_short.yaml'), '--yes',
                  '--out', str(tmp_path / 'out')],
                 ['bringup', 'sim', '--log-dir', str(tmp_path / 'logs')]):
        result = subprocess.run([sys.executable, '-m', 'ctsdr_tools.cli', *verb], env=env,
                                cwd=tmp_path, capture_output=True, text=True, timeout=60)
        assert result.returncode == 2, (verb, result.stderr)
        lines = result.stderr.strip().splitlines()
        assert len(lines) == 1 and 'supervisor.yaml: not valid YAML' in lines[0], lines
        assert lines[0].startswith(f'ctsdr {verb[0]}: ')
    assert not (tmp_path / 'logs').exists() and not (tmp_path / 'out' / 'logs').exists()
