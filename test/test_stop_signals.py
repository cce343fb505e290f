"""`ros_node.run`'s signal thread: SIGINT/SIGTERM act at once and a second one cannot cut a
safe stop short (a node process of its own, real rclpy, real signals)."""
from __future__ import annotations

import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.ros

# A node whose main thread is stuck in a 3 s callback when the signal comes, and whose
# safe stop takes 0.6 s: each step is written to a file with its time.
NODE = textwrap.dedent('''
    import sys, time
    from rclpy.node import Node
    from ctsdr_shape.ros_node import run
    out = open(sys.argv[1], 'a', buffering=1)

    class Slow(Node):
        def __init__(self):
            super().__init__('slow_stop')
            self.create_timer(0.05, self.busy)
            self.busy_once = False

        def busy(self):
            if not self.busy_once:
                self.busy_once = True
                out.write(f'busy {time.monotonic()}\\n')
                deadline = time.monotonic() + 3.0
                while time.monotonic() < deadline:      # the main thread holds the GIL often
                    sum(range(1000))

        def on_stop_signal(self):
            out.write(f'stop-begin {time.monotonic()}\\n')
            time.sleep(0.6)
            out.write(f'stop-end {time.monotonic()}\\n')

        def destroy_node(self):
            out.write(f'destroy {time.monotonic()}\\n')
            super().destroy_node()

    sys.exit(run(Slow, 'slow_stop', (), sys.argv[2:]))
''')


def _events(path: Path) -> dict[str, float]:
    return {k: float(v) for k, v in (line.split() for line in path.read_text().splitlines())}


def _start(tmp_path: Path, ros_env: dict[str, str]) -> tuple[subprocess.Popen, Path]:
    log = tmp_path / 'events.txt'
    log.touch()
    proc = subprocess.Popen([sys.executable, '-c', NODE, str(log)], env=ros_env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60.0
    while 'busy' not in log.read_text():
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, 'the node never ran its timer'
        time.sleep(0.02)
    return proc, log


@pytest.mark.parametrize('signum', [signal.SIGTERM, signal.SIGINT], ids=['SIGTERM', 'SIGINT'])
def test_the_stop_runs_at_once_while_the_main_thread_is_busy(tmp_path: Path, ros_env, signum) -> None:
    proc, log = _start(tmp_path, ros_env)
    sent = time.monotonic()
    proc.send_signal(signum)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    ev = _events(log)
    # the stop began while the 3 s callback still ran, not after it (generous for a loaded box)
    assert ev['stop-begin'] - sent < 1.5, ev
    assert ev['stop-begin'] < ev['busy'] + 3.0 < ev['destroy'], ev
    assert ev['stop-end'] <= ev['destroy']
    assert 'Traceback' not in err


def test_a_second_signal_does_not_cut_the_stop_short(tmp_path: Path, ros_env) -> None:
    proc, log = _start(tmp_path, ros_env)
    proc.send_signal(signal.SIGINT)
    deadline = time.monotonic() + 10.0
    while 'stop-begin' not in log.read_text():
        assert time.monotonic() < deadline
        time.sleep(0.01)
    proc.send_signal(signal.SIGINT)             # as ros2 launch -n or a parent would
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    ev = _events(log)
    assert ev['stop-begin'] < ev['stop-end'] <= ev['destroy'], ev
    assert 'slow_stop: SIGINT again: still stopping' in err
    assert 'Traceback' not in err and 'KeyboardInterrupt' not in err
