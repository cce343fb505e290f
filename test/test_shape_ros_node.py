"""ctsdr_shape.ros_node.run, the main idiom of every node: how it ends.

The moment of rclpy's signal race (ros2/rclpy#398: a handler that shut the context down
between spin's `context.ok()` and the executor building its wait set) is provoked
deterministically with a real signal: a callback group whose `can_execute`, which the
executor calls while gathering entities, sends SIGTERM to its own process and gives the
signal thread time to act. `run` shuts the context down only after its spin loop, so the
wait set is built on a live context and the node ends normally.
"""
from __future__ import annotations

import subprocess
import sys

import pytest

pytestmark = pytest.mark.ros

PROBE = '''
import os, signal, sys, time
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from ctsdr_shape.ros_node import run

MODE = sys.argv[1]


class InterruptsTheGathering(MutuallyExclusiveCallbackGroup):
    """Fires once, inside the executor's wait-set construction."""

    def __init__(self) -> None:
        super().__init__()
        self.context = None

    def can_execute(self, entity) -> bool:
        if self.context is not None:
            context, self.context = self.context, None
            if MODE == 'error':
                raise _rclpy.RCLError('injected while the context is valid')
            os.kill(os.getpid(), getattr(signal, MODE))
            time.sleep(0.5)         # the signal thread takes it meanwhile
            print('context ok after the signal:', context.ok(), flush=True)
        return super().can_execute(entity)


class Probe(Node):
    def __init__(self) -> None:
        super().__init__('ros_node_race_probe')
        group = InterruptsTheGathering()
        self.create_timer(30.0, lambda: None, callback_group=group)
        group.context = self.context

    def destroy_node(self) -> None:
        print('destroy_node ran', flush=True)
        super().destroy_node()


sys.exit(run(Probe, 'ros_node_race_probe', ()))
'''


def _run_probe(mode: str, ros_env: dict[str, str]) -> tuple[int, str]:
    result = subprocess.run([sys.executable, '-c', PROBE, mode], env=ros_env,
                            capture_output=True, text=True, timeout=120)
    return result.returncode, result.stdout + result.stderr


def test_sigterm_between_ok_and_the_wait_set_is_a_normal_shutdown(ros_env) -> None:
    code, output = _run_probe('SIGTERM', ros_env)
    assert 'context ok after the signal: True' in output, output    # shut down after spin
    assert code == 0 and 'Traceback' not in output and 'RCLError' not in output, output
    assert 'destroy_node ran' in output, output


def test_an_rcl_error_while_the_context_is_valid_is_still_raised(ros_env) -> None:
    code, output = _run_probe('error', ros_env)
    assert code == 1 and 'RCLError: injected while the context is valid' in output, output
    assert 'destroy_node ran' in output, output


NODES = ['ctsdr_shape.shape_node', 'ctsdr_interrogator.odisi_node',
         'ctsdr_interrogator.mock_odisi_node', 'ctsdr_drive.drive_node']


@pytest.mark.parametrize('module', NODES)
@pytest.mark.parametrize('case', ['wrong_type', 'out_of_range', 'unparsable_file', 'missing_file'])
def test_bad_parameters_end_every_node_with_one_line(module: str, case: str, ros_env,
                                                     tmp_path) -> None:
    """A user's params file or -p override that rclpy refuses is a configuration error like
    any other: exit 1 and one line naming it, no traceback (found from outside: each of
    these printed rclpy's traceback)."""
    node = module.rsplit('.', 1)[1].removesuffix('_node') + '_node'
    node = {'mock_odisi_node': 'mock_odisi'}.get(node, node)
    bad_file = tmp_path / 'params.yaml'
    bad_file.write_text(f'{node}: [\n')
    double, out_of_range = {'shape_node': ('tip_s_m', 'length_m:=-1.0'),
                            'odisi_node': ('hold_s', 'port:=99999'),
                            'mock_odisi': ('insertion_m', 'channel:=9'),
                            'drive_node': ('reconnect_period_s', 'reconnect_period_s:=0.0')}[node]
    args = {'wrong_type': ['-p', f'{double}:=abc'],
            'out_of_range': ['-p', out_of_range],
            'unparsable_file': ['--params-file', str(bad_file)],
            'missing_file': ['--params-file', str(tmp_path / 'missing.yaml')]}[case]
    result = subprocess.run([sys.executable, '-m', module, '--ros-args', *args], env=ros_env,
                            capture_output=True, text=True, timeout=60)
    # rcl logs its own '[ERROR] [rcl]: Failed to parse global arguments' before we can act
    lines = [line for line in result.stderr.splitlines()
             if line.strip() and not line.startswith('[ERROR] [')]
    assert result.returncode == 1, result.stderr
    assert 'Traceback' not in result.stderr, result.stderr
    assert len(lines) == 1 and lines[0].startswith(f'{node}: '), result.stderr


FREEZE_PROBE = '''
import gc
from rclpy.node import Node
from ctsdr_shape.ros_node import run


class Probe(Node):
    def __init__(self) -> None:
        super().__init__('ros_node_freeze_probe')
        self.create_timer(0.05, self.tick)

    def tick(self) -> None:
        print('frozen', gc.get_freeze_count(), 'collectable', len(gc.get_objects()), flush=True)
        self.context.try_shutdown()


raise SystemExit(run(Probe, 'ros_node_freeze_probe', ()))
'''


def test_spin_starts_with_the_import_time_objects_frozen(ros_env) -> None:
    """A full collection mid-run must not scan numpy's and rclpy's ~10^5 objects (they live
    as long as the process): 27-82 ms gen-2 pauses per node on the 2-core box before."""
    result = subprocess.run([sys.executable, '-c', FREEZE_PROBE], env=ros_env,
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stdout + result.stderr
    words = next(line for line in result.stdout.splitlines() if line.startswith('frozen')).split()
    frozen, collectable = int(words[1]), int(words[3])
    assert frozen > 10_000 and collectable < frozen / 10, result.stdout


SERVER_PROBE = '''
import threading, time
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_msgs.msg import String
from ctsdr_shape.ros_node import SubscriptionServer

rclpy.init()
node = rclpy.create_node('server_probe')
qos = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
got = {'a': [], 'b': []}
threads = set()

def on_a(raw):
    threads.add(threading.current_thread().name)
    got['a'].append(raw)
    if len(got['a']) == 2:
        raise ValueError('the second message of a')

def on_b(raw, info):
    threads.add(threading.current_thread().name)
    got['b'].append((raw, info['received_timestamp'] > 0, info['source_timestamp'] > 0))

server = SubscriptionServer(node, name='probe-subscriptions')
server.add(String, 'a', on_a, qos)          # before start
server.start()
server.add(String, 'b', on_b, qos, with_info=True)   # while it serves
pub_a, pub_b = node.create_publisher(String, 'a', qos), node.create_publisher(String, 'b', qos)
executor = SingleThreadedExecutor()
executor.add_node(node)              # the executor must never run the served subscriptions
deadline = time.monotonic() + 20
while (pub_a.get_subscription_count() < 1 or pub_b.get_subscription_count() < 1) \\
        and time.monotonic() < deadline:
    executor.spin_once(timeout_sec=0.05)
for i in range(5):
    pub_a.publish(String(data=f'a{i}'))
    pub_b.publish(String(data=f'b{i}'))
while (len(got['a']) < 5 or len(got['b']) < 5) and time.monotonic() < deadline:
    executor.spin_once(timeout_sec=0.05)
server.stop()
server.stop()                        # a second stop does nothing
print('a', len(got['a']), 'b', len(got['b']), 'failures', server.failures,
      'error', repr(server.error), 'threads', sorted(threads),
      'info', all(r and s for _, r, s in got['b']), 'raw', type(got['b'][0][0]).__name__)
node.destroy_node()
rclpy.shutdown()
'''


def test_subscription_server_serves_subscriptions_added_before_and_after_start(ros_env) -> None:
    """What bag_recorder and shape_node rely on: every message of each subscription reaches
    its callback on the server's thread (never the executor's), a subscription added while
    it serves is included, the MessageInfo is passed on request, and a callback that raises
    is counted without ending the thread."""
    result = subprocess.run([sys.executable, '-c', SERVER_PROBE], env=ros_env,
                            capture_output=True, text=True, timeout=120)
    output = result.stdout + result.stderr
    assert result.returncode == 0, output
    assert ("a 5 b 5 failures 1 error '' threads ['probe-subscriptions'] info True raw bytes"
            in output), output


FULL_HISTORY_PROBE = '''
import time
import rclpy
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_msgs.msg import String
from ctsdr_shape.ros_node import SubscriptionServer

rclpy.init()
node = rclpy.create_node('full_history_probe')
qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
got = []

def on_message(raw):
    if not got:
        time.sleep(1.0)              # the thread falls behind; DDS keeps only the last 10
    got.append(raw)

server = SubscriptionServer(node, name='probe-subscriptions')
server.add(String, 'slow', on_message, qos)
server.start()
pub = node.create_publisher(String, 'slow', qos)
deadline = time.monotonic() + 20
while pub.get_subscription_count() < 1 and time.monotonic() < deadline:
    time.sleep(0.05)
time.sleep(0.5)
for i in range(5):                   # one at a time: never a full history
    pub.publish(String(data=str(i)))
    time.sleep(0.3 if i == 0 else 0.05)
calm = server.full_takes
time.sleep(1.0)
for i in range(60):                  # while the callback sleeps: more than the depth
    pub.publish(String(data=str(i)))
got.clear()
for i in range(60):
    pub.publish(String(data=str(i)))
    time.sleep(0.002)
time.sleep(2.0)
server.stop()
print('calm', calm, 'full', server.full_takes, 'got', len(got))
node.destroy_node()
rclpy.shutdown()
'''


def test_subscription_server_counts_takes_that_found_the_history_full(ros_env) -> None:
    """A thread behind by more than keep-last depth x message period loses messages in DDS
    before it takes them, and no delay it measures on what it does take can show that
    (what arrives is at most depth messages old): a take that empties a full history is
    counted, so the node can say it may have lost messages."""
    result = subprocess.run([sys.executable, '-c', FULL_HISTORY_PROBE], env=ros_env,
                            capture_output=True, text=True, timeout=120)
    output = result.stdout + result.stderr
    assert result.returncode == 0, output
    words = next(line for line in result.stdout.splitlines() if line.startswith('calm')).split()
    calm, full = int(words[1]), int(words[3])
    assert calm == 0 and full >= 1, output


JOBS_PROBE = '''
import threading, time
import rclpy
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_msgs.msg import String
from ctsdr_shape.ros_node import SubscriptionServer

rclpy.init()
node = rclpy.create_node('jobs_probe')
qos = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
runs, order, got = [], [], {'typed': [], 'gone': []}
server = SubscriptionServer(node, name='probe-loop')

def job():
    runs.append((time.monotonic(), threading.current_thread().name))
    if len(runs) == 3:
        raise ValueError('the third run')

def on_typed(msg):
    got['typed'].append(msg.data)
    order.append('message')

server.every(0.05, job)
server.add(String, 'typed', on_typed, qos, raw=False)
gone = server.add(String, 'gone', lambda raw: got['gone'].append(raw), qos)
server.start()
pub, pub_gone = node.create_publisher(String, 'typed', qos), node.create_publisher(String, 'gone', qos)
deadline = time.monotonic() + 20
while (pub.get_subscription_count() < 1 or pub_gone.get_subscription_count() < 1) \\
        and time.monotonic() < deadline:
    time.sleep(0.02)
pub.publish(String(data='one'))
pub_gone.publish(String(data='before'))
while (not got['typed'] or not got['gone']) and time.monotonic() < deadline:
    time.sleep(0.02)
server.remove(gone)
while pub_gone.get_subscription_count() > 0 and time.monotonic() < deadline:
    time.sleep(0.02)
pub_gone.publish(String(data='after'))
late = server.every(10.0, lambda: order.append('late job'))
late.run_soon()
slow = server.every(10.0, lambda: order.append('fast job'))
slow.set_period(0.05)
time.sleep(0.5)
slow.cancel()
count_at_cancel = order.count('fast job')
time.sleep(0.3)
server.stop()
gaps = sorted(b[0] - a[0] for a, b in zip(runs, runs[1:]))
# the median: a late run is followed by an early one (the period keeps its phase)
print('runs', len(runs) >= 8, 'threads', sorted({t for _, t in runs}),
      'gap', 0.03 <= gaps[len(gaps) // 2] <= 0.2, 'failures', server.failures,
      'typed', got['typed'], 'gone', len(got['gone']),
      'late', order.count('late job'), 'fast', count_at_cancel >= 3,
      'cancelled', order.count('fast job') == count_at_cancel, 'error', repr(server.error))
node.destroy_node()
rclpy.shutdown()
'''


def test_subscription_server_runs_jobs_typed_messages_and_removes(ros_env) -> None:
    """What the lean nodes rely on: periodic jobs on the server's thread at their period (a
    job that raises is counted, the next run still comes), `run_soon`, `set_period` and
    `cancel`; a subscription served deserialized (`raw=False`); a removed subscription
    unmatched and no longer served."""
    result = subprocess.run([sys.executable, '-c', JOBS_PROBE], env=ros_env,
                            capture_output=True, text=True, timeout=120)
    output = result.stdout + result.stderr
    assert result.returncode == 0, output
    assert ("runs True threads ['probe-loop'] gap True failures 1 typed ['one'] gone 1 "
            "late 1 fast True cancelled True error ''" in output), output


PARK_PROBE = '''
import time
import rclpy
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_msgs.msg import String
from ctsdr_shape.ros_node import SubscriptionServer

rclpy.init()
node = rclpy.create_node('park_probe')
qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
got = []
server = SubscriptionServer(node, name='probe-park')
sub = server.add(String, 'parked', lambda raw: got.append(raw), qos, parked=True)
server.start()
pub = node.create_publisher(String, 'parked', qos)
deadline = time.monotonic() + 20
while pub.get_subscription_count() < 1 and time.monotonic() < deadline:
    time.sleep(0.02)                 # parked: still a matched reader
for i in range(30):                  # more than the depth, all while parked
    pub.publish(String(data=str(i)))
time.sleep(0.5)
while_parked = len(got)
server.serve([sub])
while len(got) < 10 and time.monotonic() < deadline:
    time.sleep(0.02)
time.sleep(0.2)
after_serve = len(got)
server.park([sub])
time.sleep(0.3)
pub.publish(String(data='late'))
time.sleep(0.5)
parked_again = len(got)
server.stop()
print('parked', while_parked, 'served', after_serve, 'again', parked_again,
      'is_parked', server.is_parked(sub), 'full', server.full_takes, 'failures', server.failures)
node.destroy_node()
rclpy.shutdown()
'''


def test_subscription_server_parks_subscriptions_and_serves_their_history(ros_env) -> None:
    """What the idle recorder relies on: a parked subscription stays matched and DDS keeps
    its keep-last history, but its callback never runs; served again, it gets that history
    (the newest `depth` messages), which is not counted as a thread behind."""
    result = subprocess.run([sys.executable, '-c', PARK_PROBE], env=ros_env,
                            capture_output=True, text=True, timeout=120)
    output = result.stdout + result.stderr
    assert result.returncode == 0, output
    assert 'parked 0 served 10 again 10 is_parked True full 0 failures 0' in output, output
