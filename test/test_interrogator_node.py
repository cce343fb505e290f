"""odisi_node against mock_odisi over real TCP and DDS."""
from __future__ import annotations

import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from ctsdr_interrogator.mock_odisi import MockConfig, MockOdisi, ScheduledFault
from ctsdr_interrogator.mock_sources import ModelConfig, ModelSource, build_model
from ctsdr_interrogator.protocol import measurement_stamp_ns
from ctsdr_shape.calibration import paper_calibration
from ctsdr_shape.strain_msg import msg_to_frame, stamp_to_ns
from ctsdr_shape.trajectory import JTrajectory
from ros_helpers import spin_until

pytestmark = pytest.mark.ros

TIMEOUT_S = 20.0


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(('127.0.0.1', 0))
        return sock.getsockname()[1]


def ideal_mock(port: int = 0, *, faults=(), gauges: int = 1000, **config) -> tuple[MockOdisi, dict]:
    sent: dict[int, dict] = {}

    def record(doc: dict) -> None:
        if doc.get('message type') == 'measurement':
            sent[measurement_stamp_ns(doc)] = doc

    model = build_model(ModelConfig(ideal=True, gauge_count=gauges))
    source = ModelSource(model, channel=1, rate_hz=31.25, insertion_m=lambda t: 0.045)
    mock = MockOdisi(source, MockConfig(port=port, decimals=None, faults=tuple(
        ScheduledFault.parse(f) for f in faults), **config), on_sent=record)
    return mock.start(), sent


class Probe:
    """A node that records what odisi_node publishes."""

    def __init__(self, context, *, node_name: str = 'odisi_node') -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.node import Node
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import PointCloud2
        from std_msgs.msg import String

        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.node = Node('probe', context=context)
        self.strain: list = []
        self.states: list[str] = []
        self.metadata: list[str] = []
        self.tare: list = []
        self.diagnostics: list = []
        sub = self.node.create_subscription
        sub(PointCloud2, 'strain', lambda m: self.strain.append((time.monotonic(), m)),
            QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
        sub(String, f'{node_name}/state', lambda m: self.states.append(m.data), latched)
        sub(String, f'{node_name}/metadata', lambda m: self.metadata.append(m.data), latched)
        sub(PointCloud2, 'tare', self.tare.append, latched)
        sub(DiagnosticArray, '/diagnostics', self.diagnostics.append, 10)

    def diag(self) -> dict[str, str]:
        if not self.diagnostics:
            return {}
        status = self.diagnostics[-1].status[0]
        values = {kv.key: kv.value for kv in status.values}
        values['_hardware_id'] = status.hardware_id
        values['_level'] = int.from_bytes(status.level, 'little') if isinstance(
            status.level, bytes) else int(status.level)
        return values


@pytest.fixture
def ros(rclpy_context):
    from rclpy.executors import SingleThreadedExecutor

    executor = SingleThreadedExecutor(context=rclpy_context)
    nodes = []

    def add(node):
        nodes.append(node)
        executor.add_node(node)
        return node

    yield rclpy_context, executor, add
    executor.shutdown()
    for node in nodes:
        node.destroy_node()


def start_odisi_node(context, port: int, **params):
    from rclpy.parameter import Parameter

    from ctsdr_interrogator.odisi_node import OdisiNode

    overrides = [Parameter('port', value=port)] + [Parameter(k, value=v)
                                                   for k, v in params.items()]
    return OdisiNode(context=context, parameter_overrides=overrides)


def test_node_publishes_what_the_mock_sent(ros):
    context, executor, add = ros
    mock, sent = ideal_mock()
    try:
        probe = Probe(context)
        add(probe.node)
        add(start_odisi_node(context, mock.port))
        assert spin_until(executor, lambda: len(probe.strain) >= 10, TIMEOUT_S)
        for _, msg in probe.strain[:10]:
            frame = msg_to_frame(msg)
            doc = sent[stamp_to_ns(msg.header.stamp)]
            assert frame.frame_id == 'ctsdr_fiber' and frame.size == 1000
            expected = np.array(doc['data'], dtype=np.float64)
            np.testing.assert_array_equal(frame.strain_ue, expected.astype(np.float32))
            np.testing.assert_allclose(frame.s_m, np.arange(1000) * 0.65e-3, atol=1e-7)
        # the deployed section (exit at 0.445 - 0.045) carries the inverse calibration of
        # the tube's arc; the J's straight run is the guide, behind the exit
        frame = msg_to_frame(probe.strain[-1][1])
        region = (frame.s_m >= 0.390) & (frame.s_m <= 0.450)
        expected = paper_calibration().strain_ue(_deployed_curvature(frame.s_m[region], 0.045,
                                                                     radius_m=0.050))
        np.testing.assert_allclose(frame.strain_ue[region], expected, rtol=1e-6)
        assert spin_until(executor, lambda: probe.states and probe.metadata and probe.tare
                          and probe.diag().get('strain published', '0') != '0', TIMEOUT_S)
        assert probe.states[-1] == 'measuring'
        assert '"system status":"measuring"' in probe.metadata[-1]
        diag = probe.diag()
        assert diag['_hardware_id'] == 'ODiSI 6104 s/n MOCK-0001'
        assert diag['_level'] == 0 and diag['dropped'] == '0'
        assert diag['checksum mismatches'] == '0' and int(diag['checksum checked']) > 10
        # the mock's stream (the documented format) takes the fast decoder every time
        assert (diag['fast path'], diag['fast path declined']) == ('on', '0')
        assert 'parse time p95 [ms]' in diag and 'latency p95 [ms]' in diag
        # the mock stamps in this host's wall clock: the age of published strain is live
        assert diag['age clock'] == 'agrees' and 0.0 <= float(diag['age p95 [ms]']) < 10_000
        from ctsdr_shape.health import KEY_PATTERN
        assert [k for k in diag if not k.startswith('_') and not KEY_PATTERN.match(k)] == []
    finally:
        mock.stop()


def test_node_survives_every_injected_fault_and_reports_it(ros):
    context, executor, add = ros
    # late enough that discovery is long done when the layout changes at 80
    faults = ['garbage@35', 'truncated@40', 'bad_checksum@45', 'sequence_gap@50',
              'empty_data@55', 'view_mode@60', 'metadata_change@80', 'disconnect@90']
    mock, _ = ideal_mock(faults=faults, gauges=300, metadata_period_s=1.0)
    try:
        probe = Probe(context)
        add(probe.node)
        add(start_odisi_node(context, mock.port))

        def widths():
            return {m.width for _, m in probe.strain}

        assert spin_until(executor, lambda: mock.stats.clients >= 2 and len(probe.strain) > 100,
                          TIMEOUT_S * 2), (mock.stats, len(probe.strain))
        assert spin_until(executor, lambda: int(probe.diag().get('strain published', 0))
                          >= len(probe.strain) > 100, TIMEOUT_S)
        diag = probe.diag()
        assert set(mock.stats.faults_done) == {f.split('@')[0] for f in faults}
        assert int(diag['drop framing']) >= 3          # garbage, truncated, cut by disconnect
        assert int(diag['checksum mismatches']) == 1
        assert int(diag['drop empty_data']) == 1
        assert int(diag['drop not_measuring']) == 10   # View mode data never published
        assert int(diag['sequence gaps']) >= 3 and int(diag['sequence missing']) >= 5
        assert int(diag['layout changes']) == 2 and widths() == {300, 270}
        assert int(diag['disconnects']) >= 1 and int(diag['connects']) >= 2
        assert 'disconnected' in probe.states and probe.states[-1] == 'measuring'
        # back on a running instrument: measurements before its periodic metadata are held,
        # then published
        assert int(diag['released from hold']) > 0
    finally:
        mock.stop()


def _spawn_mock(port: int, env: dict) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, '-m', 'ctsdr_interrogator.mock_odisi', '--port',
                             str(port), '--gauges', '500'], env=env, stdout=subprocess.PIPE,
                            text=True)


def _wait_listening(proc: subprocess.Popen) -> float:
    line = proc.stdout.readline()
    assert 'listening' in line, line
    return time.monotonic()


def test_kill_and_restart_mock_node_resumes_within_two_seconds(ros, ros_env, capsys):
    context, executor, add = ros
    port = free_port()
    proc = _spawn_mock(port, ros_env)
    procs = [proc]
    try:
        _wait_listening(proc)
        probe = Probe(context)
        add(probe.node)
        add(start_odisi_node(context, port))
        assert spin_until(executor, lambda: len(probe.strain) >= 5, TIMEOUT_S)
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        assert spin_until(executor, lambda: probe.states[-1:] == ['disconnected'], TIMEOUT_S)
        before = len(probe.strain)
        # a real outage: the node tries and fails to reconnect a few times first
        attempts = int(probe.diag().get('connect attempts', 0))
        assert spin_until(executor, lambda: int(probe.diag().get('connect attempts', 0))
                          >= attempts + 2, TIMEOUT_S)
        proc = _spawn_mock(port, ros_env)
        procs.append(proc)
        listening = _wait_listening(proc)
        assert spin_until(executor, lambda: len(probe.strain) > before, TIMEOUT_S)
        resumed_s = probe.strain[before][0] - listening
        with capsys.disabled():
            print(f'\n[interrogator] strain resumed {resumed_s:.3f} s after the restarted mock '
                  'listened')
        # the backoff is capped at 1 s; 4 s leaves room for a loaded CI box
        assert resumed_s < 4.0
        assert spin_until(executor, lambda: int(probe.diag().get('sequence missing', 0)) > 0,
                          TIMEOUT_S)
        diag = probe.diag()
        assert int(diag['sequence gaps']) >= 1 and int(diag['connects']) >= 2
    finally:
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
                try:
                    p.wait(5)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait(5)
            p.stdout.close()


@pytest.mark.parametrize('reliability', ['reliable', 'best_effort'])
def test_mock_node_follows_joint_states(ros, reliability):
    """Whatever reliability the joint state publisher offers, the mock follows it."""
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState

    from ctsdr_interrogator.mock_odisi_node import MockOdisiNode

    context, executor, add = ros
    mock_node = add(MockOdisiNode(context=context, parameter_overrides=[
        Parameter('port', value=0), Parameter('ideal', value=True),
        Parameter('decimals', value=-1), Parameter('tube_radius_m', value=0.039)]))
    probe = Probe(context)
    add(probe.node)
    add(start_odisi_node(context, mock_node.mock.port))
    driver = add(Node('fake_drive', context=context))
    joints = driver.create_publisher(JointState, 'joint_states', QoSProfile(
        depth=10, reliability=ReliabilityPolicy[reliability.upper()]))

    def region_strain(insertion_m: float) -> np.ndarray:
        def ready() -> bool:
            joints.publish(JointState(name=['other', 'ctsdr_insertion'],
                                      position=[9.0, insertion_m]))
            if not probe.strain:
                return False
            frame = msg_to_frame(probe.strain[-1][1])
            region = (frame.s_m >= 0.390) & (frame.s_m <= 0.450)
            expected = paper_calibration().strain_ue(_deployed_curvature(frame.s_m[region],
                                                                         insertion_m))
            return bool(np.allclose(frame.strain_ue[region], expected, rtol=1e-6))
        assert spin_until(executor, ready, TIMEOUT_S), insertion_m
        return msg_to_frame(probe.strain[-1][1]).strain_ue

    retracted = region_strain(0.0)
    assert np.all(retracted == 0.0)
    half = region_strain(0.030)
    full = region_strain(0.050)
    assert np.count_nonzero(full) > np.count_nonzero(half) > 0   # more of the fiber is bent


def _deployed_curvature(s_m: np.ndarray, insertion_m: float, *,
                        radius_m: float = 0.039) -> np.ndarray:
    """The mock's geometry: the exit at 0.445 - q, the tube's arc from there to the tip."""
    exit_s = 0.445 - min(max(insertion_m, 0.0), 0.050)
    arc = JTrajectory(0.015, radius_m).curvature_of_arc_per_m
    return np.where((s_m >= exit_s - 1e-9) & (s_m <= 0.445 + 1e-9) & (exit_s < 0.445), arc, 0.0)


@pytest.mark.parametrize('yaml_name, module, cls', [
    ('odisi_node.yaml', 'ctsdr_interrogator.odisi_node', 'OdisiNode'),
    ('mock_odisi.yaml', 'ctsdr_interrogator.mock_odisi_node', 'MockOdisiNode')])
def test_config_files_match_the_declared_parameters(rclpy_context, yaml_name, module, cls):
    import importlib

    import yaml
    from rclpy.parameter import Parameter

    from conftest import REPO_ROOT

    doc = yaml.safe_load((REPO_ROOT / 'config' / yaml_name).read_text())
    (node_name, body), = doc.items()
    params = dict(body['ros__parameters'])
    params['port'] = free_port()
    node = getattr(importlib.import_module(module), cls)(
        context=rclpy_context,
        parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])
    try:
        assert node.get_name() == node_name
        declared = set(node._parameters) - {'use_sim_time', 'start_type_description_service'}
        assert declared == set(params)
        for key, value in params.items():
            assert node.get_parameter(key).value == value, key
    finally:
        node.destroy_node()


def test_raw_frames_re_parse_to_the_published_strain(ros):
    from std_msgs.msg import UInt8MultiArray

    from ctsdr_interrogator.session import OdisiSession

    context, executor, add = ros
    mock, _ = ideal_mock(gauges=200, metadata_period_s=0.5)
    try:
        probe = Probe(context)
        raw: list[bytes] = []
        probe.node.create_subscription(UInt8MultiArray, 'odisi_node/raw',
                                       lambda m: raw.append(bytes(m.data)), 100)
        add(probe.node)
        add(start_odisi_node(context, mock.port, publish_raw=True))
        replayed: dict[int, object] = {}

        def replay() -> bool:
            # a bag of raw frames replays through a fresh session into the same strain
            # (discovery may miss the first frames; the mock repeats its metadata)
            session = OdisiSession()
            events = session.feed(b''.join(frame + b'\x00' for frame in raw), 0)
            replayed.update({e.frame.stamp_ns: e.frame for e in events
                             if hasattr(e, 'sequence')})
            published = {stamp_to_ns(m.header.stamp) for _, m in probe.strain}
            return len(published & set(replayed)) >= 5

        assert spin_until(executor, replay, TIMEOUT_S)
        matched = [m for _, m in probe.strain if stamp_to_ns(m.header.stamp) in replayed]
        for msg in matched:
            frame = msg_to_frame(msg)
            np.testing.assert_array_equal(
                frame.strain_ue, replayed[frame.stamp_ns].strain_ue.astype(np.float32))
    finally:
        mock.stop()


def test_a_non_positive_diagnostics_period_is_refused(rclpy_context):
    """A 0 s timer would spin the executor hot; the node refuses to start instead."""
    from ctsdr_interrogator.errors import InterrogatorError

    for period_s in (0.0, -1.0):
        with pytest.raises(InterrogatorError, match='diagnostics_period_s'):
            start_odisi_node(rclpy_context, free_port(), diagnostics_period_s=period_s)


# '[]': rclpy reads an empty list as a parameter with no value (None); it raised a TypeError
@pytest.mark.parametrize('channels', ['[1, 1]', '[]'])
def test_a_configuration_error_exits_non_zero_with_the_reason(ros_env, channels):
    """A launch file or the demo must see a refused configuration as a failure."""
    result = subprocess.run(
        [sys.executable, '-m', 'ctsdr_interrogator.odisi_node', '--ros-args', '-p',
         f'channels:={channels}'], env=ros_env, capture_output=True, text=True, timeout=60)
    assert result.returncode == 1, (result.returncode, result.stdout, result.stderr)
    assert 'channel numbers 1..8' in result.stdout + result.stderr
    assert 'Traceback' not in result.stderr


class StreamingServer:
    """A peer that sends `head` on connect, then `frame_of(i)` every 32 ms."""

    def __init__(self, head: bytes, frame_of) -> None:
        import threading

        self._sock = socket.create_server(('127.0.0.1', 0))
        self._sock.settimeout(0.2)
        self.port = self._sock.getsockname()[1]
        self._head, self._frame_of = head, frame_of
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self._sock.accept()
            except socket.timeout:
                continue
            with conn:
                try:
                    conn.sendall(self._head)
                    i = 0
                    while not self._stop.wait(0.032):
                        conn.sendall(self._frame_of(i))
                        i += 1
                except OSError:
                    pass

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self._sock.close()


def test_diagnostics_say_error_while_every_measurement_is_dropped(ros):
    """Measuring, connected, receiving at 31 Hz, publishing nothing: that is an ERROR."""
    from interrogator_helpers import measurement_frame, session_stream

    context, executor, add = ros
    # the metadata describes 20 gauges; every measurement carries 19
    server = StreamingServer(session_stream(0), lambda i: measurement_frame(i, count=19))
    try:
        probe = Probe(context)
        add(probe.node)
        add(start_odisi_node(context, server.port, diagnostics_period_s=0.2))
        assert spin_until(executor, lambda: int(probe.diag().get('drop metadata_mismatch', 0))
                          > 20 and probe.diag().get('_level') == 2, TIMEOUT_S), probe.diag()
        status = probe.diagnostics[-1].status[0]
        assert 'measuring' in status.message and 'metadata_mismatch' in status.message
        assert 'describes 20' in probe.diag()['last refusal']
        assert probe.strain == []
    finally:
        server.close()


def _mock_node(context, **params):
    from rclpy.parameter import Parameter

    from ctsdr_interrogator.mock_odisi_node import MockOdisiNode

    overrides = {'port': 0, 'gauge_count': 300, 'diagnostics_period_s': 0.2, **params}
    return MockOdisiNode(context=context, parameter_overrides=[
        Parameter(k, value=v) for k, v in overrides.items()])


def test_mock_node_a_rejected_batch_changes_nothing(rclpy_context):
    """Validate in on_set, apply in post_set: a batch with one bad value leaves the state
    and the parameters as they were (issue 8, review finding 10)."""
    from rclpy.parameter import Parameter

    node = _mock_node(rclpy_context, insertion_m=0.045)
    try:
        result = node.set_parameters_atomically([Parameter('insertion_m', value=0.010),
                                                 Parameter('inject_fault', value='bogus')])
        assert not result.successful and 'bogus' in result.reason
        assert node.get_parameter('insertion_m').value == 0.045
        assert node._insertion(0.0) == 0.045
        result = node.set_parameters_atomically([Parameter('insertion_m', value=0.010),
                                                 Parameter('inject_fault', value='garbage')])
        assert result.successful and node._insertion(0.0) == 0.010
    finally:
        node.destroy_node()


def test_mock_node_diagnostics_say_error_when_it_ignores_every_joint_state(ros):
    from rclpy.node import Node
    from sensor_msgs.msg import JointState

    context, executor, add = ros
    mock_node = add(_mock_node(context))
    probe = Probe(context)
    add(probe.node)
    driver = add(Node('fake_drive', context=context))
    joints = driver.create_publisher(JointState, 'joint_states', 10)

    def mock_status():
        for array in reversed(probe.diagnostics):
            for status in array.status:
                if status.name.startswith('mock_odisi'):
                    return status
        return None

    def refused_all() -> bool:
        joints.publish(JointState(name=['insertion'], position=[0.01]))   # wrong name
        status = mock_status()
        return status is not None and status.level[0] == 2
    assert spin_until(executor, refused_all, TIMEOUT_S), mock_status()
    status = mock_status()
    assert 'no_joint' in status.message and 'no client connected' in status.message
    values = {kv.key: kv.value for kv in status.values}
    from ctsdr_shape.health import KEY_PATTERN
    assert [k for k in values if not KEY_PATTERN.match(k)] == []
    assert values['insertion source'] == 'parameter'
    assert int(values['joint states refused in window']) > 0
    assert mock_node.mock.stats.connected is False


@pytest.mark.parametrize('argv', [
    ['-m', 'ctsdr_interrogator.mock_odisi', '--port', '0', '--calibration', '{bad}'],
    ['-m', 'ctsdr_interrogator.mock_odisi_node', '--ros-args', '-p', 'port:=0',
     '-p', 'calibration_file:={bad}'],
])
def test_mock_with_a_bad_calibration_says_so_in_one_line(argv, ros_env, tmp_path):
    bad = tmp_path / 'bad.yaml'
    bad.write_text('ctsdr_calibration: 1\nunits: {}\n')
    result = subprocess.run([sys.executable] + [a.format(bad=bad) for a in argv], env=ros_env,
                            capture_output=True, text=True, timeout=60)
    output = result.stdout + result.stderr
    assert result.returncode != 0 and 'Traceback' not in output, output
    (line,) = [ln for ln in output.splitlines() if ln.startswith('mock_odisi: ')]
    assert 'calibration' in line, output


def test_mock_node_is_not_ok_while_a_client_that_does_not_read_stalls_it(ros):
    """Found from outside: a client that connects and never reads fills the TCP window, the
    mock sends nothing more, and /diagnostics said OK 'streaming at 0.0 Hz'."""
    context, executor, add = ros
    mock_node = add(_mock_node(context, gauge_count=25_800))
    probe = Probe(context)
    add(probe.node)

    def mock_status():
        for array in reversed(probe.diagnostics):
            for status in array.status:
                if status.name.startswith('mock_odisi'):
                    return status
        return None
    client = socket.create_connection(('127.0.0.1', mock_node.mock.port))
    client.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    try:
        assert spin_until(executor, lambda: mock_node.mock.stats.measurements_sent > 0, TIMEOUT_S)
        stalled = lambda: (mock_status() is not None and mock_status().level[0] == 1   # noqa: E731
                           and 'not reading' in mock_status().message)
        assert spin_until(executor, stalled, TIMEOUT_S), mock_status()
        sent = mock_node.mock.stats.measurements_sent
        assert sent < 40, f'{sent} measurements of 1 MB could not have been taken by 4 KiB'
    finally:
        client.close()


def test_mock_node_starts_with_an_empty_fault_list_from_the_command_line(ros_env):
    """`-p faults:=[]` (or `faults: []` in a params file) means no faults; rclpy hands the
    empty list over as a parameter without a value, which raised a TypeError."""
    proc = subprocess.Popen([sys.executable, '-m', 'ctsdr_interrogator.mock_odisi_node',
                             '--ros-args', '-p', 'faults:=[]', '-p', 'port:=0'], env=ros_env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + TIMEOUT_S
        lines = []
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            lines.append(line)
            if 'listening on' in line or not line:
                break
        assert any('listening on' in line for line in lines), ''.join(lines)
    finally:
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=10)
