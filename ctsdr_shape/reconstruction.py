"""Strain profile -> planar shape of the instrument (paper, Step IV, integrated exactly).

The region of interest is the stretch of fiber from the instrument's base (fiber
position `base_s_m`) over `length_m`, walked toward the tip. It is cut into one cell
per gauge: cell boundaries lie halfway between neighbouring gauges and at the two
ends of the region. Curvature is taken as constant across each cell, so the centreline
is a chain of exact circular arcs: a cell of length ds and curvature k turns the
heading by k ds and advances the position along the chord 2 sin(k ds / 2) / k at the
mid-cell heading. There is no step-size error on piecewise-constant curvature; the
paper's forward-Euler form (`integrate_forward_euler`, kept as the reference
baseline) leaves about 0.35 mm at the tip of a 45 mm arc of radius 39 mm.

Output points: the base (origin, heading 0, +x) and then the distal end of each cell,
so the last point is the tip at arc length `length_m`. Invalid (NaN) gauges are
bridged by linear interpolation of curvature when isolated; a frame with a longer gap
or too many invalid gauges is refused with a reason.
"""
from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from scipy.ndimage import uniform_filter1d

from ctsdr_shape.calibration import Calibration
from ctsdr_shape.errors import ShapeError


class TipDirection(enum.Enum):
    """Which way the tip lies along the fiber from the base."""

    INCREASING_S = 'increasing_s'
    DECREASING_S = 'decreasing_s'


class RefusalReason(enum.Enum):
    """Why a frame gave no shape; also the key of the refusal counters."""

    TOO_FEW_GAUGES = 'too_few_gauges'
    TOO_MANY_INVALID = 'too_many_invalid_gauges'
    GAP_TOO_LONG = 'invalid_gap_too_long'
    BAD_POSITIONS = 'bad_gauge_positions'
    IMPLAUSIBLE_STRAIN = 'implausible_strain'
    REGION_NOT_COVERED = 'region_not_covered'


class FrameRefused(ShapeError):
    """A strain frame that cannot be reconstructed; `reason` says why."""

    def __init__(self, reason: RefusalReason, detail: str) -> None:
        super().__init__(f'{reason.value}: {detail}')
        self.reason = reason
        self.detail = detail


@dataclass(frozen=True)
class RegionOfInterest:
    """The instrument on the fiber: base position, length and the tip's side."""

    base_s_m: float
    length_m: float
    tip_direction: TipDirection = TipDirection.INCREASING_S

    def __post_init__(self) -> None:
        if not math.isfinite(self.base_s_m):
            raise ShapeError(f'region base_s_m = {self.base_s_m!r}: expected a finite position')
        if not (math.isfinite(self.length_m) and self.length_m > 0.0):
            raise ShapeError(f'region length_m = {self.length_m!r}: expected a length > 0')


@dataclass(frozen=True)
class ReconstructionOptions:
    """Tolerances for invalid gauges and optional smoothing.

    max_bridge_gauges: longest run of consecutive invalid gauges that is bridged.
    max_invalid_fraction: a frame with a larger share of invalid gauges is refused.
    smoothing_window: moving-average width in gauges over curvature (1 = off).
    min_gauges: fewest gauges the region must hold.
    max_abs_strain_ue: plausibility bound. A silica fiber is proof-tested to 1 % (10,000
        microstrain) and breaks at a few %; the tightest bend the CT-SDR sees (R35 on
        the calibration jig) is about 4,300. A region gauge beyond 20,000 (2 %) in
        magnitude, or infinite, is a broken producer: the frame is refused, never turned
        into an absurd but finite shape.
    """

    max_bridge_gauges: int = 3
    max_invalid_fraction: float = 0.2
    smoothing_window: int = 1
    min_gauges: int = 3
    max_abs_strain_ue: float = 20_000.0

    def __post_init__(self) -> None:
        if self.max_bridge_gauges < 0:
            raise ShapeError(f'max_bridge_gauges = {self.max_bridge_gauges}: expected >= 0')
        if not 0.0 <= self.max_invalid_fraction <= 1.0:
            raise ShapeError(f'max_invalid_fraction = {self.max_invalid_fraction}: expected '
                             'a fraction in [0, 1]')
        if self.smoothing_window < 1:
            raise ShapeError(f'smoothing_window = {self.smoothing_window}: expected >= 1')
        if self.min_gauges < 1:
            raise ShapeError(f'min_gauges = {self.min_gauges}: expected >= 1')
        if not (math.isfinite(self.max_abs_strain_ue) and self.max_abs_strain_ue > 0.0):
            raise ShapeError(f'max_abs_strain_ue = {self.max_abs_strain_ue}: expected a '
                             'finite bound > 0 microstrain')


class Shape(NamedTuple):
    """A reconstructed centreline in the shape frame (metres, radians, 1/m).

    Arrays have one entry per point: the base, then the distal end of each gauge cell.
    `curvature_per_m[i]` is the curvature of the cell ending at point i (the base repeats
    the first cell's). `gauge_s_m` are the fiber positions of the gauges used.
    """

    arc_length_m: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    heading_rad: np.ndarray
    curvature_per_m: np.ndarray
    gauge_s_m: np.ndarray
    bridged_gauges: int

    @property
    def xy_m(self) -> np.ndarray:
        return np.stack([self.x_m, self.y_m], axis=-1)

    @property
    def n_points(self) -> int:
        return int(self.x_m.size)


def integrate_arcs(curvature_per_m: np.ndarray, ds_m: np.ndarray, *,
                   heading0_rad: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact planar integration of piecewise-constant curvature.

    Returns x, y, heading at the start (index 0) and at the end of every cell.
    """
    kappa = np.asarray(curvature_per_m, dtype=np.float64)
    ds = np.asarray(ds_m, dtype=np.float64)
    turn = kappa * ds
    heading = np.empty(kappa.size + 1)
    heading[0] = heading0_rad
    np.cumsum(turn, out=heading[1:])
    heading[1:] += heading0_rad
    # chord = ds * sin(turn/2)/(turn/2); np.sinc(x) = sin(pi x)/(pi x) stays exact near 0.
    chord = ds * np.sinc(turn / (2.0 * np.pi))
    mid_heading = heading[:-1] + 0.5 * turn
    x = np.zeros(kappa.size + 1)
    y = np.zeros(kappa.size + 1)
    np.cumsum(chord * np.cos(mid_heading), out=x[1:])
    np.cumsum(chord * np.sin(mid_heading), out=y[1:])
    return x, y, heading


def integrate_forward_euler(curvature_per_m: np.ndarray,
                            ds_m: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The paper's Step IV as written (theta += k ds; x += cos(theta) ds ...), in a loop.

    Kept as the reference baseline for tests and benchmarks; not used for output.
    """
    n = len(curvature_per_m)
    x, y, heading = [0.0] * (n + 1), [0.0] * (n + 1), [0.0] * (n + 1)
    theta = px = py = 0.0
    for i in range(n):
        theta += float(curvature_per_m[i]) * float(ds_m[i])
        px += math.cos(theta) * float(ds_m[i])
        py += math.sin(theta) * float(ds_m[i])
        x[i + 1], y[i + 1], heading[i + 1] = px, py, theta
    return np.array(x), np.array(y), np.array(heading)


def region_gauges(s_m: np.ndarray, region: RegionOfInterest) -> tuple[slice, np.ndarray]:
    """Which gauges lie in the region (as a slice of the frame) and their arc lengths.

    Arc lengths are ordered from base to tip. `s_m` must be strictly increasing.
    """
    tolerance = 1e-9
    if region.tip_direction is TipDirection.INCREASING_S:
        lo, hi = region.base_s_m, region.base_s_m + region.length_m
    else:
        lo, hi = region.base_s_m - region.length_m, region.base_s_m
    start = int(np.searchsorted(s_m, lo - tolerance, side='left'))
    stop = int(np.searchsorted(s_m, hi + tolerance, side='right'))
    window = slice(start, stop)
    if region.tip_direction is TipDirection.INCREASING_S:
        arc = s_m[window] - region.base_s_m
    else:
        arc = (region.base_s_m - s_m[window])[::-1]
    return window, np.clip(arc, 0.0, region.length_m)


def _bridge_invalid(arc_m: np.ndarray, kappa: np.ndarray,
                    options: ReconstructionOptions) -> tuple[np.ndarray, int]:
    invalid = ~np.isfinite(kappa)
    n_invalid = int(invalid.sum())
    if n_invalid == 0:
        return kappa, 0
    if n_invalid > options.max_invalid_fraction * kappa.size or n_invalid == kappa.size:
        raise FrameRefused(RefusalReason.TOO_MANY_INVALID,
                           f'{n_invalid} of {kappa.size} gauges in the region are invalid; at '
                           f'most {options.max_invalid_fraction:.0%} are bridged')
    edges = np.diff(np.concatenate(([0], invalid.view(np.int8), [0])))
    run_lengths = np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)
    longest = int(run_lengths.max())
    if longest > options.max_bridge_gauges:
        raise FrameRefused(RefusalReason.GAP_TOO_LONG,
                           f'{longest} consecutive invalid gauges in the region; at most '
                           f'{options.max_bridge_gauges} are bridged')
    valid = ~invalid
    bridged = kappa.copy()
    bridged[invalid] = np.interp(arc_m[invalid], arc_m[valid], kappa[valid])
    return bridged, n_invalid


COVERAGE_SPACINGS = 1.5
"""A region end may lie this many (median) gauge spacings from the nearest gauge."""


def _median(values: np.ndarray) -> float:
    """np.median of a 1-D array without its generic machinery (a tenth of a frame's time)."""
    k = values.size // 2
    if values.size % 2:
        return float(np.partition(values, k)[k])
    part = np.partition(values, (k - 1, k))
    return float(0.5 * (part[k - 1] + part[k]))


def _check_coverage(s_window: np.ndarray, arc: np.ndarray, region: RegionOfInterest) -> None:
    """The end cells reach the region's ends, so the gauges must reach them too.

    A region end between two gauges is normal (up to a spacing); one far beyond the last
    gauge (a fiber shorter than the region, or a misplaced tip or exit) would stretch
    one gauge's curvature over the uncovered length and publish an absurd shape.
    """
    spacing = _median(np.diff(s_window)) if s_window.size > 1 else 0.0
    allowed = COVERAGE_SPACINGS * spacing + 1e-9
    before, after = float(arc[0]), float(region.length_m - arc[-1])
    if before > allowed or after > allowed:
        raise FrameRefused(RefusalReason.REGION_NOT_COVERED,
                           f'{max(before, after):.6g} m of the region '
                           f"{'before its first' if before > allowed else 'past its last'} "
                           f'gauge is not covered (gauge spacing {spacing:.6g} m); the region '
                           'must lie on the gauged fiber')


class RegionLayout(NamedTuple):
    """What a frame's gauge positions and a region decide, before any strain is read.

    Consecutive frames of one sensor share their positions, so `ShapePipeline` keeps the
    last layout per view and reuses it while the positions and region are unchanged.
    """

    window: slice            # the region's gauges, as a slice of the frame
    arc_m: np.ndarray        # their arc lengths from the region's base, base to tip
    bounds_m: np.ndarray     # cell boundaries: 0, midpoints between gauges, length
    ds_m: np.ndarray         # cell lengths
    gauge_s_m: np.ndarray    # the gauges' fiber positions, base to tip


def region_layout(s_m: np.ndarray, region: RegionOfInterest, *,
                  options: ReconstructionOptions = ReconstructionOptions()) -> RegionLayout:
    """The region's gauges and cells on this fiber; FrameRefused when it cannot be shaped."""
    s = np.asarray(s_m, dtype=np.float64)
    if s.size and not (np.isfinite(s).all() and (np.diff(s) > 0.0).all()):
        raise FrameRefused(RefusalReason.BAD_POSITIONS,
                           'gauge positions must be finite and strictly increasing')
    window, arc = region_gauges(s, region)
    if arc.size < options.min_gauges:
        raise FrameRefused(RefusalReason.TOO_FEW_GAUGES,
                           f'{arc.size} gauges in [{region.base_s_m}, +{region.length_m}] m '
                           f'({region.tip_direction.value}); need at least {options.min_gauges}')
    _check_coverage(s[window], arc, region)
    bounds = np.empty(arc.size + 1)
    bounds[0], bounds[-1] = 0.0, region.length_m
    bounds[1:-1] = 0.5 * (arc[1:] + arc[:-1])
    gauge_s = s[window] if region.tip_direction is TipDirection.INCREASING_S \
        else s[window][::-1]
    for array in (arc, bounds, gauge_s):
        array.flags.writeable = False      # shared by every frame that reuses the layout
    ds = np.diff(bounds)
    ds.flags.writeable = False
    return RegionLayout(window, arc, bounds, ds, gauge_s)


def reconstruct(s_m: np.ndarray, strain_ue: np.ndarray, calibration: Calibration,
                region: RegionOfInterest, *,
                options: ReconstructionOptions = ReconstructionOptions(),
                layout: RegionLayout | None = None) -> Shape:
    """One strain profile -> the shape of the region. Raises FrameRefused on bad input.

    `layout`: `region_layout(s_m, region, options=options)` computed before (the caller
    vouches it is for these positions and this region); None computes it here.
    """
    if layout is None:
        layout = region_layout(s_m, region, options=options)
    window, arc = layout.window, layout.arc_m
    strain = np.asarray(strain_ue, dtype=np.float64)[window]
    implausible = np.abs(strain) > options.max_abs_strain_ue   # NaN (invalid) compares False
    if implausible.any():
        worst = float(strain[implausible][np.argmax(np.abs(strain[implausible]))])
        raise FrameRefused(RefusalReason.IMPLAUSIBLE_STRAIN,
                           f'{int(implausible.sum())} gauges in the region read beyond '
                           f'max_abs_strain_ue = {options.max_abs_strain_ue:g} microstrain '
                           f'(largest {worst:.3g}); a fiber breaks long before that')
    if region.tip_direction is TipDirection.DECREASING_S:
        strain = strain[::-1]
    kappa, n_bridged = _bridge_invalid(arc, calibration.curvature_per_m(strain), options)
    if options.smoothing_window > 1:
        kappa = uniform_filter1d(kappa, size=options.smoothing_window, mode='nearest')
    x, y, heading = integrate_arcs(kappa, layout.ds_m)
    return Shape(arc_length_m=layout.bounds_m, x_m=x, y_m=y, heading_rad=heading,
                 curvature_per_m=np.concatenate((kappa[:1], kappa)),
                 gauge_s_m=layout.gauge_s_m, bridged_gauges=n_bridged)
