"""Motion of the arm's mount along the tool axis, as plain maths (the core of `sim_arm`).

The interface the trial runner uses for the arm (docs/arm-interface.md) is one axis: the
position of `ctsdr_mount` along its tool axis, measured from a reference pose, in metres.
`ToolAxisMotion` validates a goal (finite, inside the travel limits, speed within
(0, max]) and moves toward it at constant speed when stepped with explicit times, so
tests drive it without a clock. A goal refused leaves the motion as it was (state, goal
and goal_id unchanged); it is counted in `refusals` with the reason in `last_refusal`.
"""
from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from ctsdr_tools.frames import FramesError, RigidTransform


class ArmState(str, enum.Enum):
    IDLE = 'idle'           # never commanded since start / zero
    MOVING = 'moving'
    ARRIVED = 'arrived'     # reached the last accepted goal
    STOPPED = 'stopped'     # stopped short of the goal by ~/stop


@dataclass(frozen=True)
class ArmLimits:
    min_position_m: float = -0.020
    max_position_m: float = 0.060
    max_speed_mps: float = 0.005

    def __post_init__(self) -> None:
        values = (self.min_position_m, self.max_position_m, self.max_speed_mps)
        if not all(math.isfinite(v) for v in values) or self.min_position_m > 0.0 \
                or self.max_position_m < 0.0 or self.max_speed_mps <= 0.0:
            raise FramesError(f'arm limits {self}: expected finite min <= 0 <= max and a '
                              'max speed > 0')


class ToolAxisMotion:
    """Constant-speed motion of one tool-axis coordinate toward an accepted goal."""

    def __init__(self, limits: ArmLimits) -> None:
        self.limits = limits
        self.position_m = 0.0
        self.goal_m = 0.0
        self.speed_mps = 0.0
        self.state = ArmState.IDLE
        self.goal_id = 0
        self.refusals = 0
        self.last_refusal = ''

    @property
    def velocity_mps(self) -> float:
        remaining = self.goal_m - self.position_m
        return math.copysign(self.speed_mps, remaining) if remaining != 0.0 else 0.0

    def command(self, goal_m: float, speed_mps: float) -> tuple[bool, str]:
        """Accept (True, '') or refuse (False, why) a goal position along the tool axis."""
        lim = self.limits
        why = ''
        if not math.isfinite(goal_m):
            why = f'goal {goal_m!r} m: expected a finite number'
        elif not lim.min_position_m <= goal_m <= lim.max_position_m:
            why = (f'goal {goal_m:.6f} m outside the travel [{lim.min_position_m}, '
                   f'{lim.max_position_m}] m')
        elif not (math.isfinite(speed_mps) and 0.0 < speed_mps <= lim.max_speed_mps):
            why = f'speed {speed_mps!r} m/s: expected > 0 and <= {lim.max_speed_mps} m/s'
        if why:
            self.refusals += 1
            self.last_refusal = why
            return False, why
        self.goal_id += 1
        self.goal_m, self.speed_mps = float(goal_m), float(speed_mps)
        self.state = ArmState.MOVING if goal_m != self.position_m else ArmState.ARRIVED
        return True, ''

    def stop(self) -> None:
        if self.goal_m != self.position_m:
            self.goal_m = self.position_m
            self.state = ArmState.STOPPED

    def zero(self) -> None:
        """The present pose becomes the reference: position 0."""
        self.position_m = self.goal_m = 0.0
        self.state = ArmState.IDLE

    def step(self, dt_s: float) -> bool:
        """Advance by dt_s; True when this step arrived at the goal."""
        remaining = self.goal_m - self.position_m
        if dt_s <= 0.0 or (remaining == 0.0 and self.state is not ArmState.MOVING):
            return False
        travel = self.speed_mps * dt_s
        if travel < abs(remaining):
            self.position_m += math.copysign(travel, remaining)
        if travel >= abs(remaining) or self.position_m == self.goal_m:
            # the second test: a last increment that rounds onto the goal is an arrival too
            self.position_m = self.goal_m
            self.state = ArmState.ARRIVED
            return True
        return False


def mount_pose_along_axis(reference: RigidTransform, tool_axis_in_mount: np.ndarray,
                          position_m: float) -> RigidTransform:
    """The mount moved by position_m along its own tool axis from the reference pose."""
    offset = reference.rotation.apply(tool_axis_in_mount) * position_m
    return RigidTransform(reference.translation_m + offset, reference.rotation)


class MountAlongAxis(NamedTuple):
    """`mount_pose_along_axis` for one reference, with the rotation worked out once: the
    position is origin + q * axis, the orientation the reference's (sim_arm's 50 Hz tick)."""

    origin_m: np.ndarray
    axis_m: np.ndarray              # the tool axis in the reference's parent frame
    quat_xyzw: np.ndarray

    @classmethod
    def of(cls, reference: RigidTransform, tool_axis_in_mount: np.ndarray) -> MountAlongAxis:
        return cls(np.asarray(reference.translation_m, dtype=np.float64),
                   reference.rotation.apply(tool_axis_in_mount), reference.quat_xyzw())

    def position_m(self, position_m: float) -> np.ndarray:
        return self.origin_m + self.axis_m * position_m


def unit_axis(axis: list[float] | np.ndarray) -> np.ndarray:
    a = np.asarray(axis, dtype=np.float64).reshape(-1)
    norm = float(np.linalg.norm(a)) if a.size == 3 and np.all(np.isfinite(a)) else 0.0
    if norm < 1e-9:
        raise FramesError(f'tool axis {a.tolist()}: expected 3 finite numbers, not all zero')
    return a / norm
