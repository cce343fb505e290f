"""ctsdr_shape.ros_node.run, the main idiom of every node: how it ends.

The signal race (ros2/rclpy#398) is provoked deterministically with a real signal and
rclpy's own signal handler: a callback group whose `can_execute`, which the executor
calls while gathering entities (after spin checked `context.ok()`, before it builds
the wait set), sends SIGTERM to its own process and waits until the handler has shut
the context down. The executor then builds its wait set on a dead context. (SIGINT is
not used: rclpy chains it to Python's handler, whose KeyboardInterrupt would leave the
gathering before the wait set is built; `run` treats that as a normal shutdown anyway.)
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
            deadline = time.monotonic() + 20.0
            while context.ok() and time.monotonic() < deadline:
                time.sleep(0.005)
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
    assert 'context ok after the signal: False' in output, output      # the race was hit
    assert code == 0 and 'Traceback' not in output and 'RCLError' not in output, output
    assert 'destroy_node ran' in output, output


def test_an_rcl_error_while_the_context_is_valid_is_still_raised(ros_env) -> None:
    code, output = _run_probe('error', ros_env)
    assert code == 1 and 'RCLError: injected while the context is valid' in output, output
    assert 'destroy_node ran' in output, output
