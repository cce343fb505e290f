"""supervisor, shape_world and sim_arm start from their config/*.yaml through ProcessGroup.

This is how a bringup profile starts them: its own process, `--params-file` of the node's
YAML (keyed by node name). Each must come up, publish, and exit 0 on SIGINT.
"""
from __future__ import annotations

import sys

import pytest
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.executors import SingleThreadedExecutor

from conftest import REPO_ROOT
from ctsdr_tools.bringup import ProcessGroup
from ros_helpers import spin_until

pytestmark = [pytest.mark.ros, pytest.mark.slow]


NODES = {'supervisor': 'ctsdr_tools.supervisor_node',
         'shape_world': 'ctsdr_tools.world_shape_node',
         'sim_arm': 'ctsdr_tools.sim_arm'}


def test_nodes_start_from_their_config_and_stop_cleanly(rclpy_context, ros_env,
                                                        tmp_path) -> None:
    """All three at once (as bringup starts them): their start-ups overlap, and each
    must still come up on its own evidence and exit 0 on its own SIGINT."""
    from rclpy.node import Node
    listener = Node('config_test_listener', context=rclpy_context)
    seen: set[str] = set()
    listener.create_subscription(DiagnosticArray, '/diagnostics', lambda m: seen.update(
        s.hardware_id for s in m.status), 10)
    executor = SingleThreadedExecutor(context=rclpy_context)
    executor.add_node(listener)
    try:
        with ProcessGroup(tmp_path / 'logs', env=ros_env) as group:
            processes = {name: group.start(name, [
                sys.executable, '-m', module, '--ros-args', '-r', f'__node:={name}',
                '--params-file', str(REPO_ROOT / 'config' / f'{name}.yaml')])
                for name, module in NODES.items()}

            def up(name: str) -> bool:
                group.check_alive()
                if name == 'sim_arm':
                    return listener.count_publishers('/arm_pose') > 0 and \
                        f'/{name}/tool_command' in dict(listener.get_topic_names_and_types())
                return name in seen
            for name, process in processes.items():
                assert spin_until(executor, lambda name=name: up(name), 60.0), \
                    f'{name}:\n{process.log_tail()}'
            for name, process in processes.items():
                assert group.stop(process) == 0, f'{name}:\n{process.log_tail()}'
    finally:
        executor.shutdown()
        listener.destroy_node()
