"""Drive commands in SI units -> device arguments in steps, checked before anything is sent.

Plain functions over `MotionSettings` (the limits and defaults a user may change while
running) and the device's scale. Every check mirrors the firmware's, on the value the
device would get (the rounded step), so host and firmware agree to the step; the firmware
checks everything again. No ROS and no I/O here.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from ctsdr_drive import protocol as P
from ctsdr_drive.protocol import DriveError

RPM_PER_RAD_S = 60.0 / (2.0 * math.pi)
VMIN_MPS = P.MIN_SPEED_SPS / (P.STEPS_PER_MM * 1000.0)
"""The device's start/stop speed in m/s: it never runs slower, so slower requests are refused."""


@dataclass(frozen=True)
class MotionSettings:
    """Limits and defaults of commands in SI units; may change while running."""

    soft_limit_min_m: float = 0.0
    soft_limit_max_m: float = 0.065
    max_speed_mps: float = 0.005
    insertion_speed_mps: float = 0.0015          # the paper's 1.5 mm/s
    accel_mps2: float = 0.01
    homing_speed_mps: float = 0.002
    step_m: float = 0.010                        # the paper's 10 mm step
    drill_speed_rad_s: float = 320.0 / RPM_PER_RAD_S
    max_drill_speed_rad_s: float = 400.0 / RPM_PER_RAD_S
    drill_accel_rad_s2: float = 640.0 / RPM_PER_RAD_S    # 320 rpm in 0.5 s

    def __post_init__(self) -> None:
        # Settings that contradict each other are refused here, when they are set, rather
        # than letting every later default move (or ~/drill true) fail.
        for low, high in (('soft_limit_min_m', 'soft_limit_max_m'),
                          ('insertion_speed_mps', 'max_speed_mps'),
                          ('drill_speed_rad_s', 'max_drill_speed_rad_s')):
            if getattr(self, low) > getattr(self, high):
                raise DriveError(f'{low} {getattr(self, low)} > {high} {getattr(self, high)}')


def steps_per_m(banner: P.Banner | None) -> float:
    """The device's own scale once it told us (banner), the protocol's nominal one before."""
    return (banner.steps_per_mm if banner is not None else P.STEPS_PER_MM) * 1000.0


def limits_to_steps(lo_m: float, hi_m: float, spm: float) -> tuple[int, int]:
    """Soft limits in whole steps inside them (what LIM sends), clipped to the travel."""
    lo = max(0, math.ceil(lo_m * spm - 1e-6))
    hi = min(P.TRAVEL_STEPS, math.floor(hi_m * spm + 1e-6))
    return lo, hi


def target_steps(target_m: float, motion: MotionSettings, spm: float) -> int:
    """The step the device would get for `target_m`, checked against the steps LIM sent.

    Checked on the rounded step, so node and firmware agree to the step at the edges.
    """
    lo_m, hi_m = motion.soft_limit_min_m, motion.soft_limit_max_m
    lo, hi = limits_to_steps(lo_m, hi_m, spm)
    scaled = target_m * spm          # 1e308 m is finite, its steps are not
    steps = round(scaled) if math.isfinite(scaled) else None
    if steps is None or not lo <= steps <= hi:
        raise DriveError(f'insertion target {target_m!r} m outside soft limits [{lo_m}, {hi_m}] m '
                         f'(steps {lo}..{hi})')
    return steps


def speed_args(speed_mps: float | None, motion: MotionSettings, spm: float) -> tuple[int, int]:
    """(speed steps/s, acceleration steps/s^2) of a move; None = `insertion_speed_mps`."""
    speed = motion.insertion_speed_mps if speed_mps is None else speed_mps
    vmax = motion.max_speed_mps
    vmin = P.MIN_SPEED_SPS / spm        # the device's start/stop speed: it never runs slower
    if not math.isfinite(speed) or not vmin - 1e-12 <= speed <= vmax + 1e-12:
        # below vmin: refused, never silently sped up to the device's slowest speed
        raise DriveError(f'insertion speed {speed!r} m/s outside [{vmin}, {vmax}] m/s')
    speed_sps = max(P.MIN_SPEED_SPS, round(speed * spm))
    accel = max(P.MIN_ACCEL_SPS2, min(P.MAX_ACCEL_SPS2, round(motion.accel_mps2 * spm)))
    return speed_sps, accel


def drill_args(speed_rad_s: float, motion: MotionSettings) -> tuple[int, int]:
    """(rpm, ramp rpm/s) of a DRILL command; the drill turns one way only."""
    vmax = motion.max_drill_speed_rad_s
    if not math.isfinite(speed_rad_s) or not 0 <= speed_rad_s <= vmax + 1e-9:
        raise DriveError(f'drill speed {speed_rad_s!r} rad/s outside [0, {vmax:.3f}] rad/s '
                         '(the drill turns one way only)')
    ramp = max(1, min(P.MAX_RPM_RAMP, round(motion.drill_accel_rad_s2 * RPM_PER_RAD_S)))
    return round(speed_rad_s * RPM_PER_RAD_S), ramp


def homing_speed_sps(motion: MotionSettings, spm: float) -> int:
    return max(P.MIN_SPEED_SPS, round(motion.homing_speed_mps * spm))


def is_homed(status: P.Status) -> bool:
    """The device knows where it is (HOME found the switch, or ZERO declared it)."""
    return bool(status.flags & P.Flag.HOMED)


ACTIVE_STATES = frozenset({P.State.MOVING, P.State.JOG, P.State.HOMING, P.State.HOLD})


def is_active(status: P.Status) -> bool:
    """The stage moves (or holds a move) or the drill turns or ramps: joint states change."""
    return (status.state in ACTIVE_STATES or status.speed_sps != 0 or status.rpm != 0
            or status.rpm_target != 0)


def poll_rate_hz(*, active: bool, status_rate_hz: float, idle_status_rate_hz: float) -> float:
    """The status poll (= joint_states) rate: full while the drive is active or was within
    `IDLE_AFTER_S`, `idle_status_rate_hz` (never above the full rate) while it rests."""
    return status_rate_hz if active else min(idle_status_rate_hz, status_rate_hz)


IDLE_AFTER_S = 1.0
"""The drive counts as resting this long after its last command or active status."""
