"""The planned J-trajectory of a CT-SDR and the paper's accuracy metrics.

A J-trajectory is a straight run of `straight_m` followed by a circular arc of
radius `radius_m` (the pre-curved NiTi tube; `math.inf` = straight, the paper's
R-infinity). Shape frame (REP 103): the base is the origin, the initial insertion
direction is +x, the bending plane is x-y; `bend_sign` +1 bends toward +y.

Metrics (paper, Evaluation Metrics): tip error = |p_L - g_L|, shape error = the mean
of |p_i - g_i| over the L samples along the instrument, both in metres here and as a
percentage of the instrument length; points are matched by arc length.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from ctsdr_shape.errors import ShapeError


@dataclass(frozen=True)
class JTrajectory:
    """Straight run then a circular arc, parametrised by arc length from the base."""

    straight_m: float
    radius_m: float = math.inf
    bend_sign: int = 1

    def __post_init__(self) -> None:
        if not math.isfinite(self.straight_m) or self.straight_m < 0.0:
            raise ShapeError(f'trajectory straight_m = {self.straight_m!r}: expected a finite '
                             'length >= 0')
        if math.isnan(self.radius_m) or self.radius_m <= 0.0:
            raise ShapeError(f'trajectory radius_m = {self.radius_m!r}: expected > 0 '
                             '(math.inf for a straight trajectory)')
        if self.bend_sign not in (1, -1):
            raise ShapeError(f'trajectory bend_sign = {self.bend_sign!r}: expected +1 or -1')

    @property
    def curvature_of_arc_per_m(self) -> float:
        return 0.0 if math.isinf(self.radius_m) else self.bend_sign / self.radius_m

    def curvature_per_m(self, s_m: np.ndarray) -> np.ndarray:
        """Signed planned curvature at arc lengths s_m (0 on the straight run)."""
        s = np.asarray(s_m, dtype=np.float64)
        return np.where(s > self.straight_m, self.curvature_of_arc_per_m, 0.0)

    def heading_rad(self, s_m: np.ndarray) -> np.ndarray:
        s = np.asarray(s_m, dtype=np.float64)
        return np.maximum(s - self.straight_m, 0.0) * self.curvature_of_arc_per_m

    def points_m(self, s_m: np.ndarray) -> np.ndarray:
        """(N, 2) x, y in metres of the centreline at arc lengths s_m (exact)."""
        s = np.asarray(s_m, dtype=np.float64)
        along = np.maximum(s - self.straight_m, 0.0)
        kappa = self.curvature_of_arc_per_m
        x = np.minimum(s, self.straight_m)
        if kappa == 0.0:
            return np.stack([x + along, np.zeros_like(s)], axis=-1)
        theta = along * kappa
        x = x + np.sin(theta) / kappa
        y = (1.0 - np.cos(theta)) / kappa
        return np.stack([x, y], axis=-1)


class ShapeErrors(NamedTuple):
    """Tip and mean shape error of one reconstruction against ground truth."""

    tip_error_m: float
    shape_error_m: float
    length_m: float
    n_samples: int

    @property
    def tip_error_pct(self) -> float:
        return 100.0 * self.tip_error_m / self.length_m

    @property
    def shape_error_pct(self) -> float:
        return 100.0 * self.shape_error_m / self.length_m


def shape_errors(measured_xy_m: np.ndarray, truth_xy_m: np.ndarray, *,
                 length_m: float) -> ShapeErrors:
    """Paper's metrics for matched (N, 2) point sets; the last point is the tip."""
    measured = np.asarray(measured_xy_m, dtype=np.float64)
    truth = np.asarray(truth_xy_m, dtype=np.float64)
    if measured.shape != truth.shape or measured.ndim != 2 or measured.shape[1] != 2 \
            or measured.shape[0] == 0:
        raise ShapeError(f'shape error needs two matching non-empty (N, 2) arrays; got '
                         f'{measured.shape} and {truth.shape}')
    if not (math.isfinite(length_m) and length_m > 0.0):
        raise ShapeError(f'instrument length_m = {length_m!r}: expected > 0')
    distances = np.hypot(*(measured - truth).T)
    return ShapeErrors(tip_error_m=float(distances[-1]), shape_error_m=float(distances.mean()),
                       length_m=float(length_m), n_samples=int(distances.size))
