"""sim_arm's motion core without ROS: goals, limits, stop, zero, the mount pose."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from ctsdr_tools.arm_motion import (ArmLimits, ArmState, ToolAxisMotion, mount_pose_along_axis,
                                    unit_axis)
from ctsdr_tools.frames import FramesError, RigidTransform


def run_until_arrived(m: ToolAxisMotion, dt: float = 0.02, limit_s: float = 100.0) -> float:
    t = 0.0
    while not m.step(dt):
        t += dt
        assert t < limit_s, 'never arrived'
    return t + dt


def test_goal_is_reached_at_the_commanded_speed() -> None:
    m = ToolAxisMotion(ArmLimits())
    assert m.command(0.010, 0.0015) == (True, '')
    assert m.state is ArmState.MOVING and m.velocity_mps == 0.0015
    t = run_until_arrived(m)
    assert m.position_m == 0.010 and m.state is ArmState.ARRIVED and m.velocity_mps == 0.0
    assert t == pytest.approx(0.010 / 0.0015, abs=0.021)


@given(st.floats(-0.02, 0.06), st.floats(5e-4, 0.005))
def test_any_valid_goal_arrives_exactly_and_never_overshoots(goal, speed) -> None:
    m = ToolAxisMotion(ArmLimits())
    assert m.command(goal, speed)[0]
    low, high = min(0.0, goal), max(0.0, goal)
    while not m.step(0.2) and m.state is ArmState.MOVING:
        assert low <= m.position_m <= high
    assert m.position_m == goal


def test_an_increment_that_rounds_onto_the_goal_is_an_arrival() -> None:
    # found by hypothesis: position + travel == goal although travel < goal - position
    goal = 0.004924693058181278
    m = ToolAxisMotion(ArmLimits())
    m.command(goal, goal)
    steps = 0
    while m.state is ArmState.MOVING and steps < 100:
        m.step(0.2)
        steps += 1
    assert m.state is ArmState.ARRIVED and m.position_m == goal and steps == 5


@pytest.mark.parametrize(('goal', 'speed', 'message'), [
    (0.07, 0.001, r'goal 0\.070000 m outside the travel \[-0\.02, 0\.06\] m'),
    (math.nan, 0.001, r'goal nan m: expected a finite number'),
    (0.01, 0.02, r'speed 0\.02 m/s: expected > 0 and <= 0\.005 m/s'),
    (0.01, 0.0, r'speed 0\.0 m/s'),
])
def test_bad_goal_is_refused_and_leaves_the_motion_alone(goal, speed, message) -> None:
    m = ToolAxisMotion(ArmLimits())
    m.command(0.01, 0.001)
    m.step(1.0)
    ok, why = m.command(goal, speed)
    assert not ok and m.refusals == 1 and m.last_refusal == why
    import re
    assert re.search(message, why)
    assert m.state is ArmState.MOVING and m.goal_m == 0.01 and m.goal_id == 1


def test_stop_and_zero() -> None:
    m = ToolAxisMotion(ArmLimits())
    m.command(0.01, 0.001)
    m.step(2.0)
    m.stop()
    assert m.state is ArmState.STOPPED and m.position_m == pytest.approx(0.002)
    assert not m.step(1.0) and m.position_m == pytest.approx(0.002)
    m.zero()
    assert m.position_m == 0.0 and m.state is ArmState.IDLE


def test_limits_and_axis_are_checked() -> None:
    with pytest.raises(FramesError, match='arm limits'):
        ArmLimits(min_position_m=0.01)
    with pytest.raises(FramesError, match='tool axis'):
        unit_axis([0.0, 0.0, 0.0])
    np.testing.assert_allclose(unit_axis([0.0, 0.0, 2.0]), [0.0, 0.0, 1.0])


def test_mount_moves_along_its_own_tool_axis() -> None:
    reference = RigidTransform.from_xyz_quat((0.6, 0.0, 0.3), Rotation.from_euler(
        'y', 90, degrees=True).as_quat())            # mount z along world +x
    moved = mount_pose_along_axis(reference, np.array([0.0, 0.0, 1.0]), 0.01)
    np.testing.assert_allclose(moved.translation_m, [0.61, 0.0, 0.3], atol=1e-12)
    assert (moved.rotation.inv() * reference.rotation).magnitude() < 1e-12


def test_config_file_loads_with_the_declared_types(rclpy_context) -> None:
    import yaml

    from conftest import REPO_ROOT
    from ctsdr_tools.sim_arm import SimArmNode
    config = REPO_ROOT / 'config' / 'sim_arm.yaml'
    values = yaml.safe_load(config.read_text())['sim_arm']['ros__parameters']
    node = SimArmNode(context=rclpy_context, cli_args=['--ros-args', '--params-file', str(config)])
    try:
        for name, value in values.items():
            assert node.get_parameter(name).value == pytest.approx(value), name
    finally:
        node.destroy_node()
