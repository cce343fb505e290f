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

Drilling (`Drilling`, off unless given): the paper drilled PCF 5 Sawbones phantoms and
measured the drilled paths after halving them: R121, R53, R46 for the R117, R50, R39
tubes (`PAPER_DRILLED_RADII_M`). The tip enters the phantom at stage insertion
`entry_m`; the arc the tip cut before that (0 .. deployed(entry) from the exit) is free
bending with the tube's radius, the arc cut after it follows the drilled radius (the
path in bone is fixed in space, so arc x from the exit was cut when d was x). While the
drill spins (|speed| > `spin_threshold_rad_s`) the instrument's gauges (CT-SDR entry to
tip) carry a vibration at the rotation frequency, amplitude `vibration_ue` scaled by
speed / 320 rpm, and the gauges in bone a tool-tissue Gaussian noise `tissue_noise_ue`;
a stopped drill adds nothing (the paper recorded with the drill at 0 rpm).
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
#: The paper's drilled radii (halved phantoms, SolidWorks): tube radius -> drilled radius.
PAPER_DRILLED_RADII_M = {0.117: 0.121, 0.050: 0.053, 0.039: 0.046, math.inf: math.inf}
PAPER_DRILL_SPEED_RAD_S = 320.0 * 2.0 * math.pi / 60.0     # 320 rpm, both protocols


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


def paper_drilled_radius_m(tube_radius_m: float) -> float:
    """The drilled radius the paper measured for a tube; other tubes: the tube's own."""
    for tube, drilled in PAPER_DRILLED_RADII_M.items():
        if tube == tube_radius_m or (math.isfinite(tube) and math.isfinite(tube_radius_m)
                                     and abs(tube - tube_radius_m) < 1e-6):
            return drilled
    return tube_radius_m


@dataclass(frozen=True)
class Drilling:
    """The drilling mode: phantom entry, drilled radius, spin vibration and tissue noise.

    `entry_m`: stage insertion at which the tip enters the phantom (0: before the stage
    moves, as in the paper, where the arm drilled the straight run into the phantom);
    `drilled_radius_m`: radius of the path cut in bone (inf = straight);
    `vibration_ue`: vibration amplitude at `reference_rad_s`, scaled linearly with the
    speed; its frequency is the rotation frequency; `tissue_noise_ue`: SD of the tool-tissue
    noise on the gauges in bone while spinning.
    """

    drilled_radius_m: float
    entry_m: float = 0.0
    vibration_ue: float = 20.0
    tissue_noise_ue: float = 10.0
    reference_rad_s: float = PAPER_DRILL_SPEED_RAD_S
    spin_threshold_rad_s: float = 0.5

    def __post_init__(self) -> None:
        checks = (
            ('drilled_radius_m', self.drilled_radius_m,
             not math.isnan(self.drilled_radius_m) and self.drilled_radius_m > 0.0,
             '> 0 (inf = straight)'),
            ('phantom_entry_m', self.entry_m, math.isfinite(self.entry_m)
             and self.entry_m >= 0.0, 'a finite stage insertion >= 0'),
            ('vibration_ue', self.vibration_ue, math.isfinite(self.vibration_ue)
             and self.vibration_ue >= 0.0, 'finite and >= 0'),
            ('tissue_noise_ue', self.tissue_noise_ue, math.isfinite(self.tissue_noise_ue)
             and self.tissue_noise_ue >= 0.0, 'finite and >= 0'),
            ('reference_rad_s', self.reference_rad_s, math.isfinite(self.reference_rad_s)
             and self.reference_rad_s > 0.0, 'finite and > 0'),
            ('drill_spin_threshold_rad_s', self.spin_threshold_rad_s,
             math.isfinite(self.spin_threshold_rad_s) and self.spin_threshold_rad_s >= 0.0,
             'finite and >= 0'),
        )
        for name, value, ok, expected in checks:
            if not ok:
                raise InterrogatorError(f'drilling: {name} = {value}: expected {expected}')

    def spinning(self, drill_rad_s: float) -> bool:
        return math.isfinite(drill_rad_s) and abs(drill_rad_s) > self.spin_threshold_rad_s


def drilled_radius_from_text(text: str) -> float:
    """'R46' (mm, as the paper names the drilled paths) / 'straight' / '0.046' (m) / '0'."""
    value = text.strip()
    if value[:1] in 'Rr' and value not in TUBE_RADII_M:
        try:
            return tube_radius_m(float(value[1:]) * 1e-3)
        except ValueError:
            raise InterrogatorError(f'drilled radius {text!r}: expected R<mm>, straight or '
                                    'a radius in metres') from None
    return tube_radius_m(value)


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
                 geometry: InsertionGeometry = InsertionGeometry(), seed: int = 0,
                 drilling: Drilling | None = None) -> None:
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
        self._clean_cache: tuple[tuple[float, int], np.ndarray, tuple] | None = None
        self.drilling = drilling

    @property
    def drilling(self) -> Drilling | None:
        return self._drilling[0]

    @drilling.setter
    def drilling(self, drilling: Drilling | None) -> None:
        """Switch the mode at run time; one reference swap, so a measurement on another
        thread sees the old mode or the new one, never half of each."""
        drilled = None if drilling is None else JTrajectory(
            self.trajectory.straight_m, drilling.drilled_radius_m, self.trajectory.bend_sign)
        self._drilling = (drilling, drilled)

    def stage_m(self, insertion_m: float) -> float:
        """The insertion the stage can physically have: clipped to 0 .. travel."""
        return float(np.clip(insertion_m, 0.0, self.geometry.travel_m))

    def deployed_m(self, insertion_m: float) -> float:
        return self.geometry.deployed_m(self.stage_m(insertion_m))

    def curvature_per_m(self, insertion_m: float, *, _mode: tuple | None = None) -> np.ndarray:
        """True curvature of the fiber at each gauge."""
        q = self.stage_m(insertion_m)
        x = self.geometry.position_from_exit_m(self.positions_m, q)
        deployed = self.geometry.deployed_m(q)
        # a nanometre of slack so float round-off never moves a gauge off the tip
        inside = (x >= -1e-9) & (x <= deployed + 1e-9)
        # the plan's straight run is the guide, behind the exit: deployed = the arc
        arc = self.trajectory.straight_m + np.maximum(x, 1e-12)
        kappa = self.trajectory.curvature_per_m(arc)
        drilling, drilled = _mode or self._drilling
        if drilling is not None and drilled is not None:
            in_bone = x >= self.geometry.deployed_m(drilling.entry_m) - 1e-9
            kappa = np.where(in_bone, drilled.curvature_per_m(arc), kappa)
        return np.where(inside, kappa, 0.0)

    def in_bone(self, insertion_m: float, *, _mode: tuple | None = None) -> np.ndarray:
        """Gauges along the path cut in the phantom (all False without drilling)."""
        drilling = (_mode or self._drilling)[0]
        if drilling is None:
            return np.zeros(self.positions_m.size, dtype=bool)
        q = self.stage_m(insertion_m)
        x = self.geometry.position_from_exit_m(self.positions_m, q)
        entry = self.geometry.deployed_m(drilling.entry_m)
        return (x >= entry - 1e-9) & (x <= self.geometry.deployed_m(q) + 1e-9)

    def drilling_strain_ue(self, insertion_m: float, drill_rad_s: float, t_s: float, *,
                           _mode: tuple | None = None) -> np.ndarray:
        """Vibration and tool-tissue noise while the drill spins; zeros otherwise."""
        mode = _mode or self._drilling
        drilling = mode[0]
        out = np.zeros(self.positions_m.size)
        if drilling is None or not drilling.spinning(drill_rad_s):
            return out
        x = self.geometry.position_from_exit_m(self.positions_m, self.stage_m(insertion_m))
        tip_x = self.geometry.deployed_m(self.stage_m(insertion_m))
        # the rotating instrument: from the CT-SDR entry (end of the lead-in) to the tip
        instrument = (self.positions_m >= self.layout.lead_in_m) & (x <= tip_x + 1e-9)
        amplitude = drilling.vibration_ue * abs(drill_rad_s) / drilling.reference_rad_s
        out[instrument] = amplitude * math.sin(drill_rad_s * t_s)
        bone = self.in_bone(insertion_m, _mode=mode)
        if drilling.tissue_noise_ue > 0.0 and bone.any():
            out[bone] += self._rng.normal(0.0, drilling.tissue_noise_ue, int(bone.sum()))
        return out

    def clean_strain_ue(self, insertion_m: float, *, _mode: tuple | None = None) -> np.ndarray:
        """Strain with the systematic effects (sensitivity, transition), without noise."""
        kappa = self.curvature_per_m(insertion_m, _mode=_mode) * self.effects.sensitivity
        strain = self.calibration.strain_ue(kappa)
        if self._window:
            padded = np.pad(strain, self._window // 2, mode='edge')
            strain = np.convolve(padded, np.ones(self._window) / self._window, mode='valid')
        return strain

    def measure(self, insertion_m: float, *, drill_rad_s: float = 0.0,
                t_s: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """One measurement: (strain_ue with NaN for null gauges, quality factor).

        drill_rad_s and t_s matter only in the drilling mode (the vibration's phase is
        drill_rad_s * t_s: the instrument's angle at a constant speed).
        """
        mode = self._drilling   # one mode for the whole frame, even if swapped meanwhile
        # The clean strain depends on the insertion and the mode only: a stage at rest (most
        # frames of a trial, all of them at rest) reuses the last one instead of recomputing.
        key = (float(insertion_m), id(mode))
        cached = self._clean_cache
        if cached is None or cached[0] != key or cached[2] is not mode:
            cached = self._clean_cache = (key, self.clean_strain_ue(insertion_m, _mode=mode),
                                          mode)
        strain = cached[1] + self.drilling_strain_ue(insertion_m, drill_rad_s, t_s, _mode=mode)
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
