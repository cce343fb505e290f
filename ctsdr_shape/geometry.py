"""Where the drill is: the rig's fixed geometry and the insertion-aware deployed shape.

The paper's rig (Section III): the steel guide tube (85 mm, rigid, straight) is fixed to
the CT-SDR body; the robot arm inserts the body so that the guide's last 15 mm lie in the
bone, which is the J-trajectory's straight run. The stage then pushes the pre-curved NiTi
tube, with the flexible drill and the fiber inside, out of the guide's exit for up to
50 mm: the J's arc grows with the stage's insertion q. The fiber rides inside the drill
and advances with it, so a gauge stays at the same place on the instrument while the
guide's exit moves along the fiber (toward the fiber's start) as q grows.

Fiber coordinate s (metres along the fiber, tip toward larger s for `increasing_s`):

    exit(q) = exit_s_at_zero_m - q            where the guide's exit sits on the fiber
    d(q)    = tip_s_m - exit(q)               deployed length (clipped at 0)
    x       = s - exit(q)                     position from the exit (Fig. 6A's axis):
                                              x < 0 inside the rigid guide, 0..d deployed

Shape frame `ctsdr_base` (REP 103), fixed to the CT-SDR body at the guide's exit: +x along
the guide, x-y the bending plane. The deployed shape starts at the origin with heading 0
and ends at the tip, d along the arc. The plan (`JTrajectory`) is placed with its straight
run along the guide, behind the exit (x from -straight_m to 0), and its arc starting at
the exit, so the deployed shape at step d is compared with the first d of the plan past
the exit (`plan_points_in_base`).

Insertion comes from the stage's joint state (`InsertionTracker`); an unknown, stale or
out-of-travel insertion refuses the deployed shape rather than guessing one.
"""
from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import NamedTuple, Sequence

import numpy as np

from ctsdr_shape.errors import ShapeError
from ctsdr_shape.reconstruction import RegionOfInterest, TipDirection
from ctsdr_shape.trajectory import JTrajectory

#: Positions within this of the travel's ends still count as inside it (stage resolution
#: is 0.03 mm; homing and step rounding leave a few micrometres).
TRAVEL_TOLERANCE_M = 0.001
#: Deployed lengths below this are "not deployed": the tip is at the exit.
MIN_DEPLOYED_M = 1e-6


@dataclass(frozen=True)
class InsertionGeometry:
    """Fixed geometry of fiber, guide and stage (metres).

    tip_s_m: fiber position of the instrument's tip (the end of the deployed shape).
    exit_s_at_zero_m: fiber position at the guide tube's exit when the stage's insertion
        joint reads 0 (equal to tip_s_m when the tip sits at the exit at zero insertion).
    travel_m: how far the stage pushes the NiTi tube out of the guide (paper: 50 mm).
    tip_direction: which way the tip lies along the fiber.
    """

    tip_s_m: float = 0.445
    exit_s_at_zero_m: float = 0.445
    travel_m: float = 0.050
    tip_direction: TipDirection = TipDirection.INCREASING_S

    def __post_init__(self) -> None:
        for name in ('tip_s_m', 'exit_s_at_zero_m'):
            if not math.isfinite(getattr(self, name)):
                raise ShapeError(f'{name} = {getattr(self, name)!r}: expected a finite fiber '
                                 'position [m]')
        if not (math.isfinite(self.travel_m) and self.travel_m > 0.0):
            raise ShapeError(f'travel_m = {self.travel_m!r}: expected a stage travel > 0 [m]')
        if self.max_deployed_m < MIN_DEPLOYED_M:
            # Not an error a frame can report: every frame would be 'nothing deployed'.
            raise ShapeError(f'tip_s_m = {self.tip_s_m!r} and exit_s_at_zero_m = '
                             f'{self.exit_s_at_zero_m!r}: the tip never deploys past the exit '
                             f'within travel_m = {self.travel_m!r} ({self.tip_direction.value})')

    @property
    def _sign(self) -> float:
        return 1.0 if self.tip_direction is TipDirection.INCREASING_S else -1.0

    def exit_s_m(self, insertion_m: float) -> float:
        """Fiber position of the guide's exit at insertion q."""
        return self.exit_s_at_zero_m - self._sign * insertion_m

    def deployed_m(self, insertion_m: float) -> float:
        """Length of instrument past the guide's exit at insertion q (>= 0)."""
        return max(0.0, self._sign * (self.tip_s_m - self.exit_s_m(insertion_m)))

    @property
    def max_deployed_m(self) -> float:
        return self.deployed_m(self.travel_m)

    def in_travel(self, insertion_m: float) -> bool:
        return -TRAVEL_TOLERANCE_M <= insertion_m <= self.travel_m + TRAVEL_TOLERANCE_M

    def deployed_region(self, insertion_m: float) -> RegionOfInterest | None:
        """The fiber stretch from the exit to the tip; None when nothing is deployed."""
        deployed = self.deployed_m(insertion_m)
        if deployed < MIN_DEPLOYED_M:
            return None
        return RegionOfInterest(base_s_m=self.exit_s_m(insertion_m), length_m=deployed,
                                tip_direction=self.tip_direction)

    def position_from_exit_m(self, s_m: np.ndarray, insertion_m: float) -> np.ndarray:
        """Fig. 6A's axis: signed distance of each gauge from the exit, toward the tip.

        Negative inside the rigid guide; 0..d along the deployed instrument; > d past the tip.
        """
        return self._sign * (np.asarray(s_m, dtype=np.float64) - self.exit_s_m(insertion_m))


def plan_points_in_base(plan: JTrajectory, arc_from_exit_m: np.ndarray) -> np.ndarray:
    """(N, 2) points of the plan in `ctsdr_base`, by arc length from the guide's exit.

    The plan's straight run is the guide (negative arc lengths, down to -straight_m, lie
    on the -x axis); its arc starts at the exit.
    """
    a = np.asarray(arc_from_exit_m, dtype=np.float64)
    xy = plan.points_m(a + plan.straight_m)
    xy[..., 0] -= plan.straight_m
    return xy


def plan_heading_in_base(plan: JTrajectory, arc_from_exit_m: np.ndarray) -> np.ndarray:
    return plan.heading_rad(np.asarray(arc_from_exit_m, dtype=np.float64) + plan.straight_m)


class InsertionProblem(enum.Enum):
    """Why no insertion is known for a frame; also a refusal-counter key."""

    UNKNOWN = 'insertion_unknown'          # no joint state yet, or the joint was missing/NaN
    STALE = 'insertion_stale'              # the last joint state is older than the limit
    OUT_OF_TRAVEL = 'insertion_out_of_travel'


class InsertionUnavailable(ShapeError):
    """No trustworthy insertion for this frame; `problem` says why."""

    def __init__(self, problem: InsertionProblem, detail: str) -> None:
        super().__init__(f'{problem.value}: {detail}')
        self.problem = problem
        self.detail = detail


class InsertionSample(NamedTuple):
    insertion_m: float
    received_ns: int


class InsertionTracker:
    """The stage's insertion as shape_node and offline evaluation both see it.

    Fed with joint states in arrival order (live: the node's clock at reception; offline:
    the bag's receive timestamps), asked for the insertion at a strain frame's arrival.
    A joint state that lacks the joint or carries NaN makes the insertion unknown until
    the next good one: a guess would put a confident shape in the wrong place.
    `fixed_insertion_m` (not None) replaces joint states altogether.
    """

    def __init__(self, *, joint_name: str = 'ctsdr_insertion', stale_after_s: float = 0.5,
                 fixed_insertion_m: float | None = None) -> None:
        if not (math.isfinite(stale_after_s) and stale_after_s > 0.0):
            raise ShapeError(f'joint_states staleness limit {stale_after_s!r} s: expected > 0')
        if fixed_insertion_m is not None and not math.isfinite(fixed_insertion_m):
            raise ShapeError(f'fixed insertion {fixed_insertion_m!r} m: expected a finite '
                             'position')
        self.joint_name = joint_name
        self.stale_after_ns = int(stale_after_s * 1e9)
        self.fixed_insertion_m = fixed_insertion_m
        self._last: InsertionSample | None = None
        self._bad_detail = 'no joint state received yet'

    def reconfigured(self, *, joint_name: str, stale_after_s: float,
                     fixed_insertion_m: float | None) -> 'InsertionTracker':
        """A tracker with new settings that keeps what this one has seen."""
        new = InsertionTracker(joint_name=joint_name, stale_after_s=stale_after_s,
                               fixed_insertion_m=fixed_insertion_m)
        if joint_name == self.joint_name:
            new._last, new._bad_detail = self._last, self._bad_detail
        return new

    def update(self, names: Sequence[str], positions: Sequence[float],
               received_ns: int) -> bool:
        """Take one joint state; returns whether it carried a usable insertion.

        Joint states without the joint are ignored (another publisher's joints); the
        joint with a missing or non-finite position makes the insertion unknown.
        """
        names = list(names)
        if self.joint_name not in names:
            return False
        index = names.index(self.joint_name)
        value = float(positions[index]) if index < len(positions) else math.nan
        if not math.isfinite(value):
            self._last = None
            self._bad_detail = (f'joint {self.joint_name!r} position is '
                                f"{'missing' if index >= len(positions) else value}")
            return False
        self._last = InsertionSample(value, int(received_ns))
        return True

    def insertion_m(self, now_ns: int) -> float:
        """The insertion at `now_ns`; raises InsertionUnavailable with the reason."""
        if self.fixed_insertion_m is not None:
            return self.fixed_insertion_m
        last = self._last
        if last is None:
            raise InsertionUnavailable(InsertionProblem.UNKNOWN, self._bad_detail)
        age_ns = int(now_ns) - last.received_ns
        if age_ns > self.stale_after_ns:
            raise InsertionUnavailable(
                InsertionProblem.STALE,
                f'last {self.joint_name!r} joint state is {age_ns * 1e-9:.2f} s old; limit '
                f'{self.stale_after_ns * 1e-9:.2f} s')
        return last.insertion_m
