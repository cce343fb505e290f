"""Benchmark (not a test): how far above the lab's rates the recorder keeps up; what it costs
idle; what it loses at a start; reprocess speed.

    python -m ctsdr_bag.bench recorder [--seconds 5] [--factors 1,2,4,8]
    python -m ctsdr_bag.bench idle [--seconds 30]
    python -m ctsdr_bag.bench startup [--rounds 3]
    python -m ctsdr_bag.bench reprocess [--frames 300]

recorder: a bag_recorder process records what this process publishes over real DDS
(reliable, as odisi_node and shape_node publish), in two scenarios at `factor` times
the nominal rate: (a) 25,800-gauge strain at 31.25 Hz plus the suite's other topics
(joint_states 50 Hz, shape/tip/tip_error/shape_error 31.25 Hz, drive raw_rx 50 Hz,
/diagnostics 5 Hz); (b) 460-gauge strain at 250 Hz. For each it prints the rate the
publisher achieved, how many messages reached the bag, the recorder's own dropped
counter and its largest queue. The margin is the highest factor with nothing lost.
idle: the CPU share of an idle bag_recorder (default topics, never started) while another
process publishes what the simulated rig publishes at rest (`rig_at_rest_streams`), from
/proc utime + stime over the window.
startup: messages published after `~/start` answered that are missing from the bag, at
460 gauges (250 Hz) and 25,800 gauges (31.25 Hz), for a publisher that existed long before
the start and for one made just before it.
reprocess: frames per second of `ctsdr reprocess` at 460 and 25,800 gauges.
"""
from __future__ import annotations

import argparse
import math
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from ctsdr_shape.strain import StrainFrame

BENCH_DIAG = 'bench: synthetic status'


def _frame(gauges: int, stamp_ns: int) -> StrainFrame:
    s_m = 0.38 + np.arange(gauges) * 0.00065
    strain = 400.0 * np.sin(np.linspace(0.0, 3.0, gauges))
    return StrainFrame.create(stamp_ns=stamp_ns, frame_id='ctsdr_fiber', s_m=s_m,
                              strain_ue=strain)


def run_recorder(folder: Path, env: dict[str, str], streams, seconds: float, *,
                 depth: int = 100, drain_timeout_s: float = 20.0) -> dict:
    """Publish `streams` for `seconds`, then wait until the recorder has taken all of it
    (its /diagnostics `received`, at most `drain_timeout_s`) before SIGINT, so what is
    missing from the bag was lost, not cut off. `depth` is the keep-last depth of the
    publishers and of the recorder's subscriptions (the recorder's default, 100, is what
    the bench measures; the suite's pass/fail test may pass a deeper one)."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rclpy.serialization import serialize_message

    from ctsdr_bag.reading import iter_messages, open_bag
    context = Context()
    rclpy.init(context=context, domain_id=int(env['ROS_DOMAIN_ID']))
    node = rclpy.create_node('bench_publisher', context=context)
    qos = QoSProfile(depth=depth, reliability=ReliabilityPolicy.RELIABLE)
    pubs = [(node.create_publisher(cls, topic, qos), serialize_message(msg), rate, topic)
            for topic, cls, msg, rate in streams]
    # The recorder's reports, in arrival order; deep, as it is not spun while publishing and
    # this bench's own synthetic /diagnostics arrive on it too (a lost report would make the
    # drain check below stop early).
    reports: list[dict[str, str]] = []

    def on_report(msg: Any) -> None:
        reports.extend({kv.key: kv.value for kv in s.values} for s in msg.status
                       if s.name.startswith('bag_recorder'))
    node.create_subscription(DiagnosticArray, '/diagnostics', on_report, QoSProfile(
        depth=5000, reliability=ReliabilityPolicy.RELIABLE))
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    proc = subprocess.Popen([sys.executable, '-m', 'ctsdr_bag.recorder_node', '--ros-args',
                             '-p', f'output_folder:={folder}', '-p', 'discovery_period_s:=0.2',
                             '-p', f'subscription_depth:={depth}',
                             '-p', "parameter_nodes:=['none']"], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 20.0
        while time.monotonic() < deadline and not all(p.get_subscription_count() for p, *_ in
                                                       pubs):
            time.sleep(0.05)
        time.sleep(1.0)
        # a report from before the first message: the drain check below counts from it
        deadline = time.monotonic() + 5.0
        while not reports and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.1)
        base_n, base_received = len(reports) - 1, int(reports[-1]['received']) if reports else 0
        sent = {topic: 0 for *_, topic in pubs}
        cpu_start = _cpu_s(proc.pid)
        start = time.monotonic()
        next_due = [start] * len(pubs)
        while time.monotonic() - start < seconds:
            now = time.monotonic()
            index = int(np.argmin(next_due))
            if next_due[index] > now:
                time.sleep(next_due[index] - now)
            pub, data, rate, topic = pubs[index]
            pub.publish(data)
            sent[topic] += 1
            next_due[index] += 1.0 / rate
        elapsed = time.monotonic() - start
        cpu_share = (_cpu_s(proc.pid) - cpu_start) / elapsed
        total = sum(sent.values())

        def drained() -> bool:
            # `received` also counts the recorder's own reports (it records /diagnostics):
            # since the base report it has taken at most one per report published since
            return any(int(r['received']) - base_received - (n - base_n) >= total
                       for n, r in enumerate(reports) if n > base_n)
        drain_start = time.monotonic()
        while not drained() and time.monotonic() < drain_start + drain_timeout_s:
            executor.spin_once(timeout_sec=0.1)
        drain_s = time.monotonic() - drain_start if drained() else math.inf
        # what was taken is in the queue; SIGINT closes the bag after writing all of it
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(30)
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=context)
    bag = next(p for p in folder.iterdir() if p.is_dir())
    got = {topic: 0 for topic in sent}
    diag_values: dict[str, str] = {}
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.serialization import deserialize_message
    with open_bag(bag) as reader:
        for msg in iter_messages(reader):
            name = msg.topic.lstrip('/')
            if msg.topic == '/diagnostics':
                statuses = deserialize_message(msg.data, DiagnosticArray).status
                for status in statuses:
                    if status.name.startswith('bag_recorder'):
                        diag_values = {kv.key: kv.value for kv in status.values}
                if not any(s.name == BENCH_DIAG for s in statuses):
                    continue     # the recorder's own report, not one this bench sent
            if name in got:
                got[name] += 1
    shutil.rmtree(folder)
    return {'sent': sent, 'got': got, 'elapsed': elapsed, 'diag': diag_values,
            'cpu_share': cpu_share, 'drain_s': drain_s}


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process so far (Linux /proc)."""
    fields = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def _path_msg() -> Any:
    from nav_msgs.msg import Path as PathMsg
    from rclpy.serialization import deserialize_message

    from ctsdr_shape.path_cdr import serialize_planar_path
    return deserialize_message(serialize_planar_path(
        stamp_ns=1, frame_id='ctsdr_base', x_m=np.linspace(0, 0.045, 71), y_m=np.zeros(71),
        heading_rad=np.zeros(71)), PathMsg)


def _joint_state_msg() -> Any:
    from sensor_msgs.msg import JointState
    return JointState(name=['ctsdr_insertion', 'ctsdr_drill'], position=[0.01, 0.0],
                      velocity=[0.0015, 33.5], effort=[])


def _status_msg() -> Any:
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    return DiagnosticArray(status=[DiagnosticStatus(name=BENCH_DIAG, values=[
        KeyValue(key=f'k{i}', value='v' * 10) for i in range(12)])])


def suite_streams(factor: float) -> list:
    """(topic, class, message, rate Hz): 25,800-gauge strain and the suite's other topics."""
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PoseStamped
    from nav_msgs.msg import Path as PathMsg
    from sensor_msgs.msg import JointState, PointCloud2
    from std_msgs.msg import Float64, String

    from ctsdr_shape.strain_msg import frame_to_msg
    path = _path_msg()
    f = factor
    return [('strain', PointCloud2, frame_to_msg(_frame(25_800, 1)), 31.25 * f),
            ('joint_states', JointState, _joint_state_msg(), 50.0 * f),
            ('shape', PathMsg, path, 31.25 * f),
            ('tip', PoseStamped, PoseStamped(), 31.25 * f),
            ('tip_error', Float64, Float64(data=0.001), 31.25 * f),
            ('shape_error', Float64, Float64(data=0.001), 31.25 * f),
            ('drive_node/raw_rx', String, String(data='<Idle|MPos:0.000|FS:0,0>'), 50.0 * f),
            ('diagnostics', DiagnosticArray, _status_msg(), 5.0 * f)]


def fast_strain_streams(factor: float) -> list:
    """460-gauge strain at 250 Hz times `factor`."""
    from sensor_msgs.msg import PointCloud2

    from ctsdr_shape.strain_msg import frame_to_msg
    return [('strain', PointCloud2, frame_to_msg(_frame(460, 1)), 250.0 * factor)]


def bench_recorder(seconds: float, factors: list[float]) -> None:
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
               ROS_DOMAIN_ID=str(random.randint(1, 100)))
    scenario_a, scenario_b = suite_streams, fast_strain_streams
    for label, scenario in (('25,800 gauges @ 31.25 Hz + other topics', scenario_a),
                            ('460 gauges @ 250 Hz', scenario_b)):
        print(f'\n{label}')
        print(f'{"factor":>6} {"strain Hz asked":>15} {"achieved":>9} {"sent":>7} '
              f'{"in bag":>7} {"lost":>5} {"rec dropped":>11} {"max queue MB":>12} '
              f'{"recorder CPU":>12}')
        for factor in factors:
            with tempfile.TemporaryDirectory(prefix='ctsdr-bench-') as tmp:
                result = run_recorder(Path(tmp) / 'bags', env, scenario(factor), seconds)
            sent, got = result['sent'], result['got']
            lost = sum(sent.values()) - sum(got.values())
            asked = scenario(factor)[0][3]
            counters = result['diag']
            print(f'{factor:6.1f} {asked:15.1f} {sent["strain"] / result["elapsed"]:9.1f} '
                  f'{sum(sent.values()):7d} {sum(got.values()):7d} {lost:5d} '
                  f'{counters.get("dropped", "?"):>11} '
                  f'{int(counters.get("queued max [bytes]", 0)) / 1e6:12.2f} '
                  f'{100 * result["cpu_share"]:11.0f}%')


def rig_at_rest_streams() -> list:
    """(topic, class, message, rate Hz, reliable): what `ctsdr bringup sim` publishes at rest
    (measured on its graph, before homing: no shapes yet): 460-gauge strain, joint states,
    the drive's raw lines (best effort, as drive_node sends them) and /diagnostics."""
    from diagnostic_msgs.msg import DiagnosticArray
    from sensor_msgs.msg import JointState, PointCloud2
    from std_msgs.msg import String

    from ctsdr_shape.strain_msg import frame_to_msg
    return [('strain', PointCloud2, frame_to_msg(_frame(460, 1)), 31.25, True),
            ('joint_states', JointState, _joint_state_msg(), 50.0, True),
            ('drive_node/raw_rx', String, String(data='<Idle|MPos:0.000|FS:0,0>'), 60.0, False),
            ('diagnostics', DiagnosticArray, _status_msg(), 7.0, True)]


def latched_state() -> list:
    """(topic, class, message): the rig's latched state topics, each published once."""
    from nav_msgs.msg import Path as PathMsg
    from sensor_msgs.msg import PointCloud2
    from std_msgs.msg import String

    from ctsdr_shape.strain_msg import frame_to_msg
    return [('tare', PointCloud2, frame_to_msg(_frame(460, 1))),
            ('odisi_node/state', String, String(data='measuring')),
            ('odisi_node/metadata', String, String(data='{"gauges": 460}')),
            ('planned_shape', PathMsg, _path_msg())]


class _Peer:
    """This process on the bench's DDS domain: publishers, a client per recorder service."""

    def __init__(self, env: dict[str, str], name: str) -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        self.context = Context()
        rclpy.init(context=self.context, domain_id=int(env['ROS_DOMAIN_ID']))
        self.node = rclpy.create_node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._clients: dict[str, Any] = {}

    def publisher(self, topic: str, cls: Any, *, reliable: bool = True, latched: bool = False,
                  depth: int = 100) -> Any:
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        return self.node.create_publisher(cls, topic, QoSProfile(
            depth=1 if latched else depth,
            reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
            durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE))

    def spin_until(self, condition, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while not condition() and time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=0.05)
        return bool(condition())

    def trigger(self, service: str, timeout_s: float = 30.0) -> tuple[bool, str]:
        """Call a std_srvs/Trigger service; the first call to a service waits 1 s after it
        is seen (a response to a client the server has not matched yet is dropped)."""
        from std_srvs.srv import Trigger
        client = self._clients.get(service)
        if client is None:
            client = self._clients[service] = self.node.create_client(Trigger, service)
            if not self.spin_until(client.service_is_ready, 30.0):
                raise RuntimeError(f'{service}: not ready')
            end = time.monotonic() + 1.0
            self.spin_until(lambda: time.monotonic() >= end, 1.0)
        future = client.call_async(Trigger.Request())
        if not self.spin_until(future.done, timeout_s):
            raise RuntimeError(f'{service}: no answer in {timeout_s} s')
        return future.result().success, future.result().message

    def close(self) -> None:
        import rclpy
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


def _recorder_process(folder: Path, env: dict[str, str], **params: str) -> subprocess.Popen:
    argv = [sys.executable, '-m', 'ctsdr_bag.recorder_node', '--ros-args',
            '-p', f'output_folder:={folder}', '-p', "parameter_nodes:=['none']"]
    for name, value in params.items():
        argv += ['-p', f'{name}:={value}']
    return subprocess.Popen(argv, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)


def publish_for(streams: list, publishers: list, seconds: float) -> None:
    """Publish each (serialized) stream at its rate for `seconds`."""
    from rclpy.serialization import serialize_message
    data = [serialize_message(msg) for _, _, msg, *_ in streams]
    rates = [rate for _, _, _, rate, *_ in streams]
    start = time.monotonic()
    next_due = [start] * len(streams)
    while time.monotonic() - start < seconds:
        index = int(np.argmin(next_due))
        delay = next_due[index] - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        publishers[index].publish(data[index])
        next_due[index] += 1.0 / rates[index]


def idle_cost(env: dict[str, str], seconds: float) -> float:
    """CPU share of an idle recorder (default topics) while this process publishes the rig's
    traffic at rest and its latched state."""
    peer = _Peer(env, 'bench_rig_at_rest')
    streams = rig_at_rest_streams()
    publishers = [peer.publisher(topic, cls, reliable=reliable)
                  for topic, cls, _, _, reliable in streams]
    for topic, cls, msg in latched_state():
        peer.publisher(topic, cls, latched=True).publish(msg)
    with tempfile.TemporaryDirectory(prefix='ctsdr-bench-') as tmp:
        proc = _recorder_process(Path(tmp) / 'bags', env, autostart='false')
        try:
            publish_for(streams, publishers, 5.0)       # the recorder starts and settles
            before = _cpu_s(proc.pid)
            started = time.monotonic()
            publish_for(streams, publishers, seconds)
            share = (_cpu_s(proc.pid) - before) / (time.monotonic() - started)
        finally:
            proc.send_signal(signal.SIGINT)
            proc.wait(30)
            peer.close()
    return share


def startup_loss(env: dict[str, str], gauges: int, rate_hz: float, *, fresh: bool,
                 seconds: float = 2.0) -> tuple[int, int]:
    """(missing, published) of the strain messages published after `~/start` answered. The
    publisher publishes all along, from long before the start (`fresh` False) or from just
    before it: made, then the start asked at once."""
    import struct
    import threading

    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import PointCloud2

    from ctsdr_bag.reading import iter_messages, open_bag
    from ctsdr_shape.strain_msg import frame_to_msg, set_stamp_ns
    peer = _Peer(env, 'bench_startup')
    msg = frame_to_msg(_frame(gauges, 1))
    sent: list[int] = []
    done = threading.Event()

    def publish(pub: Any) -> None:
        period, start, i = 1.0 / rate_hz, time.monotonic(), 0
        while not done.is_set():
            delay = start + i * period - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            stamp = time.time_ns()
            set_stamp_ns(msg.header.stamp, stamp)
            pub.publish(serialize_message(msg))
            sent.append(stamp)
            i += 1

    with tempfile.TemporaryDirectory(prefix='ctsdr-bench-') as tmp:
        folder = Path(tmp) / 'bags'
        proc = _recorder_process(folder, env, autostart='false', topics="['strain']",
                                 discovery_period_s='0.5')
        thread = None
        try:
            peer.trigger('/bag_recorder/stop')          # the service is up and settled
            pub = peer.publisher('strain', PointCloud2)
            thread = threading.Thread(target=publish, args=(pub,), daemon=True)
            thread.start()
            if not fresh:
                end = time.monotonic() + 2.0
                peer.spin_until(lambda: time.monotonic() >= end, 2.0)
            ok, text = peer.trigger('/bag_recorder/start')
            answered = time.time_ns()
            if not ok:
                raise RuntimeError(text)
            end = time.monotonic() + seconds
            peer.spin_until(lambda: time.monotonic() >= end, seconds)
            done.set()
            thread.join()
            pub.wait_for_all_acked()
            peer.trigger('/bag_recorder/stop')
        finally:
            done.set()
            if thread is not None:
                thread.join()
            proc.send_signal(signal.SIGINT)
            proc.wait(30)
            peer.close()
        got = set()
        with open_bag(next(p for p in folder.iterdir() if p.is_dir())) as reader:
            for message in iter_messages(reader):
                sec, nanosec = struct.unpack_from('<iI', message.data, 4)
                got.add(sec * 1_000_000_000 + nanosec)
    after = [stamp for stamp in sent if stamp > answered]
    return sum(1 for stamp in after if stamp not in got), len(after)


def bench_idle(seconds: float) -> None:
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
               ROS_DOMAIN_ID=os.environ.get('ROS_DOMAIN_ID', str(random.randint(1, 100))))
    traffic = sum(rate for _, _, _, rate, _ in rig_at_rest_streams())
    share = idle_cost(env, seconds)
    print(f'idle bag_recorder, {traffic:.0f} msg/s of the rig at rest on its topics: '
          f'{100 * share:.2f} % of a core over {seconds:.0f} s')


def bench_startup(rounds: int) -> None:
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
               ROS_DOMAIN_ID=os.environ.get('ROS_DOMAIN_ID', str(random.randint(1, 100))))
    print(f'{"gauges":>7} {"Hz":>6} {"publisher":>22} {"missing after ~/start answered":>32}')
    for gauges, rate in ((460, 250.0), (25_800, 31.25)):
        for fresh in (False, True):
            results = [startup_loss(env, gauges, rate, fresh=fresh) for _ in range(rounds)]
            text = ', '.join(f'{missing} of {sent}' for missing, sent in results)
            print(f'{gauges:7d} {rate:6.2f} {"made just before" if fresh else "there long before":>22}'
                  f' {text:>32}')


def bench_reprocess(frames: int) -> None:
    from ctsdr_bag.layout import make_qos
    from ctsdr_bag.reprocess import reprocess
    from ctsdr_bag.writer import BagWriter
    from ctsdr_tools.strain_bag import TYPESTORE, frame_to_bag_msg
    print(f'\n{"gauges":>7} {"frames":>7} {"seconds":>8} {"frames/s":>9}')
    for gauges in (460, 25_800):
        with tempfile.TemporaryDirectory(prefix='ctsdr-bench-') as tmp:
            bag = Path(tmp) / 'in'
            writer = BagWriter(bag)
            writer.add_topic('/strain', 'sensor_msgs/msg/PointCloud2', [make_qos()])
            for i in range(frames):
                stamp = 1_000_000_000 + i * 32_000_000
                writer.write('/strain', stamp, bytes(TYPESTORE.serialize_cdr(
                    frame_to_bag_msg(_frame(gauges, stamp)), 'sensor_msgs/msg/PointCloud2')))
            writer.close()
            started = time.perf_counter()
            # both views per frame, as shape_node at 45 mm of insertion
            report = reprocess(bag, Path(tmp) / 'out', params={
                'planned_enabled': True, 'insertion_source': 'fixed', 'fixed_insertion_m': 0.045})
            total = time.perf_counter() - started
        print(f'{gauges:7d} {report.frames:7d} {total:8.2f} {report.frames / total:9.0f}'
              f'   (pipeline loop alone {report.frames_per_s:.0f} frames/s; '
              f'{report.fiber_shapes} fiber views, {report.shapes} deployed shapes)')


def main() -> None:
    parser = argparse.ArgumentParser(prog='python -m ctsdr_bag.bench')
    sub = parser.add_subparsers(dest='what', required=True)
    rec = sub.add_parser('recorder')
    rec.add_argument('--seconds', type=float, default=5.0)
    rec.add_argument('--factors', default='1,2,4,8')
    idle = sub.add_parser('idle')
    idle.add_argument('--seconds', type=float, default=30.0)
    startup = sub.add_parser('startup')
    startup.add_argument('--rounds', type=int, default=3)
    rep = sub.add_parser('reprocess')
    rep.add_argument('--frames', type=int, default=300)
    args = parser.parse_args()
    if args.what == 'recorder':
        bench_recorder(args.seconds, [float(f) for f in args.factors.split(',')])
    elif args.what == 'idle':
        bench_idle(args.seconds)
    elif args.what == 'startup':
        bench_startup(args.rounds)
    else:
        bench_reprocess(args.frames)


if __name__ == '__main__':
    main()
