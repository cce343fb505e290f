"""Physical model of the CT-SDR sensing assembly: what the mock ODiSI measures.

Fiber layout, along the fiber coordinate s (metres from the first gauge's
origin at the interrogator end; tip toward larger s), defaults matching the
shape node:

    0 ........ lead-in: connector to the CT-SDR entry (fixed to the body), free, straight
    .......... inside the body and the straight steel tube: straight
    tip - d .. exit of the steel tube: arc length 0 of the deployed instrument
    tip ...... instrument tip = base_s_m + length_m (0.400 + 0.045 = 0.445 m)
    > tip .... fiber beyond the tip: free, straight

The fiber rides inside the flexible drill, so the gauges move with the
instrument. At insertion q the deployed length is d = clip(q - insertion_zero_m,
0, length_m); the gauge at s, when tip - d <= s <= tip, sits at arc length
a = s - (tip - d) of the planned J-trajectory and bends with its curvature.
At full insertion (d = length_m) the exit is at base_s_m, so the strain over
[base_s_m, base_s_m + length_m] is the planned trajectory seen from its base,
which is what the shape node reconstructs.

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
from ctsdr_shape.trajectory import JTrajectory

MAX_GAUGES = 38_500
TUBE_RADII_M = {'R39': 0.039, 'R50': 0.050, 'R117': 0.117, 'straight': math.inf}


@dataclass(frozen=True)
class FiberLayout:
    gauge_count: int = 1000
    pitch_m: float = 0.65e-3
    first_gauge_s_m: float = 0.0
    lead_in_m: float = 0.250
    base_s_m: float = 0.400
    length_m: float = 0.045

    def __post_init__(self) -> None:
        if not 1 <= self.gauge_count <= MAX_GAUGES:
            raise InterrogatorError(f'gauge_count = {self.gauge_count}: expected 1..{MAX_GAUGES}')
        if not self.pitch_m > 0.0:
            raise InterrogatorError(f'pitch_m = {self.pitch_m}: expected > 0')
        if not 0.0 <= self.lead_in_m <= self.base_s_m or not self.length_m > 0.0:
            raise InterrogatorError(f'lead_in_m {self.lead_in_m}, base_s_m {self.base_s_m}, '
                                    f'length_m {self.length_m}: expected 0 <= lead_in <= base '
                                    'and length > 0')

    @property
    def tip_s_m(self) -> float:
        return self.base_s_m + self.length_m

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
                 calibration: Calibration, effects: Effects, insertion_zero_m: float = 0.0,
                 seed: int = 0) -> None:
        self.layout = layout
        self.trajectory = trajectory
        self.calibration = calibration
        self.effects = effects
        self.insertion_zero_m = insertion_zero_m
        self.positions_m = layout.positions_m()
        self._rng = np.random.default_rng(seed)
        window = int(round(effects.transition_m / layout.pitch_m))
        self._window = window | 1 if window > 1 else 0   # odd, so the ramp stays centred

    def deployed_m(self, insertion_m: float) -> float:
        return float(np.clip(insertion_m - self.insertion_zero_m, 0.0, self.layout.length_m))

    def curvature_per_m(self, insertion_m: float) -> np.ndarray:
        """True curvature of the fiber at each gauge."""
        tip = self.layout.tip_s_m
        exit_s = tip - self.deployed_m(insertion_m)
        s = self.positions_m
        # half a pitch of slack so float round-off never moves a gauge off the tip
        inside = (s >= exit_s - 1e-9) & (s <= tip + 1e-9)
        return np.where(inside, self.trajectory.curvature_per_m(s - exit_s), 0.0)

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
