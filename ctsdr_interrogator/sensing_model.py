"""Physical model of the CT-SDR sensing assembly: what the mock ODiSI measures.

Fiber layout, along the fiber coordinate s (metres from the first gauge's
origin at the interrogator end; tip toward larger s), with the rig geometry of
`ctsdr_shape.geometry.InsertionGeometry` (the same object shape_node uses):

    0 ............ lead-in: connector to the CT-SDR entry, free, straight
    .............. inside the body and the rigid steel guide tube: straight
    exit(q) ...... the guide's exit: exit_s_at_zero_m - q (0.445 - q by default)
    exit..tip .... deployed NiTi section: the J-trajectory's arc, d = tip - exit(q)
    > tip ........ fiber beyond the instrument tip (tip_s_m = 0.445): free, straight

The paper's rig: the arm inserts the straight guide (the J's 15 mm straight run, so
it is behind the exit and never bends the fiber); the stage pushes the pre-curved
NiTi tube out of the guide by q = 0 .. travel_m (50 mm). The fiber rides inside
the drill, so the gauges move with the instrument: a gauge at s with
0 <= s - exit(q) <= d bends with the tube's arc, everything behind the exit is
straight. The insertion is clipped to the travel (the stage cannot leave it).

Strain from curvature is the inverse of the configured calibration, with the
paper's effects (Discussion), each switchable off (`Effects.ideal()`):
- `sensitivity` < 1: the loose fit in the instrument lowers measured curvature
  to sensitivity * kappa, so reconstructed radii come out R / sensitivity;
- `transition_m`: strain rises linearly over this length instead of a step
  (a moving average of that width over the strain profile);
- `noise_ue`: Gaussian noise; `null_probability`: gauges reported as null.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ctsdr_interrogator.errors import InterrogatorError
from ctsdr_shape.calibration import Calibration
from ctsdr_shape.geometry import InsertionGeometry
from ctsdr_shape.trajectory import JTrajectory

MAX_GAUGES = 38_500
TUBE_RADII_M = {'R39': 0.039, 'R50': 0.050, 'R117': 0.117, 'straight': math.inf}


@dataclass(frozen=True)
class FiberLayout:
    gauge_count: int = 1000
    pitch_m: float = 0.65e-3
    first_gauge_s_m: float = 0.0
    lead_in_m: float = 0.250

    def __post_init__(self) -> None:
        if not 1 <= self.gauge_count <= MAX_GAUGES:
            raise InterrogatorError(f'gauge_count = {self.gauge_count}: expected 1..{MAX_GAUGES}')
        if not self.pitch_m > 0.0:
            raise InterrogatorError(f'pitch_m = {self.pitch_m}: expected > 0')
        if not self.lead_in_m >= 0.0:
            raise InterrogatorError(f'lead_in_m = {self.lead_in_m}: expected >= 0')

    def positions_m(self) -> np.ndarray:
        return self.first_gauge_s_m + np.arange(self.gauge_count) * self.pitch_m


@dataclass(frozen=True)
class Effects:
    sensitivity: float = 0.9
    transition_m: float = 0.010
    noise_ue: float = 3.0
    null_probability: float = 0.001

    def __post_init__(self) -> None:
        if not 0.0 < self.sensitivity <= 1.5:
            raise InterrogatorError(f'sensitivity = {self.sensitivity}: expected 0 < s <= 1.5')
        if self.transition_m < 0 or self.noise_ue < 0 or not 0 <= self.null_probability <= 1:
            raise InterrogatorError('transition_m and noise_ue must be >= 0 and '
                                    'null_probability within 0..1')

    @classmethod
    def ideal(cls) -> 'Effects':
        return cls(sensitivity=1.0, transition_m=0.0, noise_ue=0.0, null_probability=0.0)


def tube_radius_m(value: str | float) -> float:
    """'R50' / 'straight' / 0.05 / 0 or inf (straight) -> radius in metres."""
    if isinstance(value, str):
        if value in TUBE_RADII_M:
            return TUBE_RADII_M[value]
        try:
            value = float(value)
        except ValueError:
            raise InterrogatorError(f'tube {value!r}: expected one of {sorted(TUBE_RADII_M)} '
                                    'or a radius in metres') from None
    radius = float(value)
    return math.inf if radius == 0.0 or math.isinf(radius) else radius


class SensingModel:
    """Strain along the fiber for a given insertion."""

    def __init__(self, *, layout: FiberLayout, trajectory: JTrajectory,
                 calibration: Calibration, effects: Effects,
                 geometry: InsertionGeometry = InsertionGeometry(), seed: int = 0) -> None:
        exit_full = geometry.exit_s_m(geometry.travel_m)
        if geometry.tip_direction.value != 'increasing_s' or layout.lead_in_m > exit_full:
            raise InterrogatorError(
                f'the mock models the tip toward larger s with the lead-in ({layout.lead_in_m} '
                f'm) before the exit at full travel ({exit_full} m); got '
                f'{geometry.tip_direction.value}')
        self.layout = layout
        self.trajectory = trajectory
        self.calibration = calibration
        self.effects = effects
        self.geometry = geometry
        self.positions_m = layout.positions_m()
        self._rng = np.random.default_rng(seed)
        window = int(round(effects.transition_m / layout.pitch_m))
        self._window = window | 1 if window > 1 else 0   # odd, so the ramp stays centred

    def stage_m(self, insertion_m: float) -> float:
        """The insertion the stage can physically have: clipped to 0 .. travel."""
        return float(np.clip(insertion_m, 0.0, self.geometry.travel_m))

    def deployed_m(self, insertion_m: float) -> float:
        return self.geometry.deployed_m(self.stage_m(insertion_m))

    def curvature_per_m(self, insertion_m: float) -> np.ndarray:
        """True curvature of the fiber at each gauge."""
        q = self.stage_m(insertion_m)
        x = self.geometry.position_from_exit_m(self.positions_m, q)
        deployed = self.geometry.deployed_m(q)
        # a nanometre of slack so float round-off never moves a gauge off the tip
        inside = (x >= -1e-9) & (x <= deployed + 1e-9)
        # the plan's straight run is the guide, behind the exit: deployed = the arc
        return np.where(inside, self.trajectory.curvature_per_m(
            self.trajectory.straight_m + np.maximum(x, 1e-12)), 0.0)

    def clean_strain_ue(self, insertion_m: float) -> np.ndarray:
        """Strain with the systematic effects (sensitivity, transition), without noise."""
        kappa = self.curvature_per_m(insertion_m) * self.effects.sensitivity
        strain = self.calibration.strain_ue(kappa)
        if self._window:
            padded = np.pad(strain, self._window // 2, mode='edge')
            strain = np.convolve(padded, np.ones(self._window) / self._window, mode='valid')
        return strain

    def measure(self, insertion_m: float) -> tuple[np.ndarray, np.ndarray]:
        """One measurement: (strain_ue with NaN for null gauges, quality factor)."""
        strain = self.clean_strain_ue(insertion_m)
        n = strain.size
        quality = np.ones(n)
        if self.effects.noise_ue > 0.0:
            strain = strain + self._rng.normal(0.0, self.effects.noise_ue, n)
            quality = 1.0 - 0.02 * self._rng.random(n)
        if self.effects.null_probability > 0.0:
            nulls = self._rng.random(n) < self.effects.null_probability
            strain = np.where(nulls, np.nan, strain)
            quality = np.where(nulls, 0.0, quality)
        return strain, quality


def scripted_insertion_m(t_s: float, *, full_m: float, period_s: float) -> float:
    """Triangle profile: 0 -> full in period/2, back in period/2, repeating."""
    if period_s <= 0.0:
        return full_m
    phase = (t_s % period_s) / period_s
    return full_m * (2.0 * phase if phase < 0.5 else 2.0 * (1.0 - phase))
