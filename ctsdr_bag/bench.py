"""Benchmark (not a test): how far above the lab's rates the recorder keeps up; reprocess speed.

    python -m ctsdr_bag.bench recorder [--seconds 5] [--factors 1,2,4,8]
    python -m ctsdr_bag.bench reprocess [--frames 300]

recorder: a bag_recorder process records what this process publishes over real DDS
(reliable, as odisi_node and shape_node publish), in two scenarios at `factor` times
the nominal rate: (a) 25,800-gauge strain at 31.25 Hz plus the suite's other topics
(joint_states 50 Hz, shape/tip/tip_error/shape_error 31.25 Hz, drive raw_rx 50 Hz,
/diagnostics 5 Hz); (b) 460-gauge strain at 250 Hz. For each it prints the rate the
publisher achieved, how many messages reached the bag, the recorder's own dropped
counter and its largest queue. The margin is the highest factor with nothing lost.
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


def suite_streams(factor: float) -> list:
    """(topic, class, message, rate Hz): 25,800-gauge strain and the suite's other topics."""
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from geometry_msgs.msg import PoseStamped
    from nav_msgs.msg import Path as PathMsg
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import JointState, PointCloud2
    from std_msgs.msg import Float64, String

    from ctsdr_shape.path_cdr import serialize_planar_path
    from ctsdr_shape.strain_msg import frame_to_msg
    path = deserialize_message(serialize_planar_path(
        stamp_ns=1, frame_id='ctsdr_base', x_m=np.linspace(0, 0.045, 71), y_m=np.zeros(71),
        heading_rad=np.zeros(71)), PathMsg)
    joints = JointState(name=['ctsdr_insertion', 'ctsdr_drill'], position=[0.01, 0.0],
                        velocity=[0.0015, 33.5], effort=[])
    status = DiagnosticArray(status=[DiagnosticStatus(name=BENCH_DIAG, values=[
        KeyValue(key=f'k{i}', value='v' * 10) for i in range(12)])])
    f = factor
    return [('strain', PointCloud2, frame_to_msg(_frame(25_800, 1)), 31.25 * f),
            ('joint_states', JointState, joints, 50.0 * f),
            ('shape', PathMsg, path, 31.25 * f),
            ('tip', PoseStamped, PoseStamped(), 31.25 * f),
            ('tip_error', Float64, Float64(data=0.001), 31.25 * f),
            ('shape_error', Float64, Float64(data=0.001), 31.25 * f),
            ('drive_node/raw_rx', String, String(data='<Idle|MPos:0.000|FS:0,0>'), 50.0 * f),
            ('diagnostics', DiagnosticArray, status, 5.0 * f)]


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
    rep = sub.add_parser('reprocess')
    rep.add_argument('--frames', type=int, default=300)
    args = parser.parse_args()
    if args.what == 'recorder':
        bench_recorder(args.seconds, [float(f) for f in args.factors.split(',')])
    else:
        bench_reprocess(args.frames)


if __name__ == '__main__':
    main()
