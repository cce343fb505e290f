"""Fitting the strain -> radius calibration from calibration-jig data (paper, Step III).

The jig holds the sensing assembly in a straight slot and in slots of known radius
(the paper's: 35-100 mm in 5 mm steps), bent both ways, several trials each. Per
direction we fit the power law rho[mm] = a * |eps[ue]|^b of `calibration.PowerLawModel`.

The jig file format and the synthesis of jig data are in `calibration_jig`; the
printed report and the figure in `calibration_report`.

How the fit works, and why:
- The radius is the controlled quantity and strain is what is measured, so the noise is
  in strain. We therefore fit strain as a function of radius, eps(rho) = (rho / a)^(1/b),
  by nonlinear least squares on strain (parameters ln a and b), rather than regressing
  the exact radius on noisy strain, which biases b toward zero (regression dilution).
  The 95 % confidence intervals come from the covariance scaled by the residual
  variance with Student's t at n - 2 degrees of freedom; a's interval is taken on ln a
  (where the estimate is close to Gaussian), so it is asymmetric around a.
- R^2 and RMSE are reported for the radius the fit reads from each measured strain
  against the jig radius, which is what shape reconstruction relies on.
- Samples whose strain sign disagrees with their declared direction (or is exactly 0 on
  a curved slot) cannot enter the fit; they are excluded and listed.
- A radius is flagged as a bad fit when the fit of all *other* radii misses its mean
  strain by more than `outlier_sigma` standard errors AND reads it more than
  `outlier_threshold_mm` away from its nominal radius (statistically and practically
  significant). The worst such radius is excluded and the test repeated, so one bad slot
  cannot hide another. Excluded radii stay in the residual table and the warnings.
- The straight slot cannot enter a log-law fit (zero curvature); its mean strain is the
  zero-strain offset check, reported with the radius the fit would read from it.
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from datetime import datetime, timezone
from typing import NamedTuple, Sequence

import numpy as np

from ctsdr_shape.calibration import Calibration, FitStatistics, PowerLawModel, Provenance
from ctsdr_shape.calibration_jig import Direction, JigData, JigSample
from ctsdr_shape.errors import ShapeError

DEFAULT_OUTLIER_THRESHOLD_MM = 2.0
DEFAULT_OUTLIER_SIGMA = 4.0
DEFAULT_CONFIDENCE = 0.95

# A straight slot the fit reads as tighter than this multiple of the largest jig radius
# carries an offset large enough to matter for shape.
_STRAIGHT_OFFSET_RADIUS_FACTOR = 10.0


class ParameterEstimate(NamedTuple):
    """A fitted parameter with its standard error and confidence interval."""

    value: float
    std_error: float
    ci_low: float
    ci_high: float

    def contains(self, x: float) -> bool:
        return self.ci_low <= x <= self.ci_high


class RadiusResidual(NamedTuple):
    """How one jig radius of one direction sits against the final fit."""

    radius_mm: float
    n_samples: int
    mean_strain_ue: float        # signed, as measured
    strain_sd_ue: float          # spread of the trials (sample standard deviation)
    min_strain_ue: float
    max_strain_ue: float
    predicted_strain_ue: float   # signed; what the fit expects at this radius
    strain_error_ue: float       # mean - predicted
    radius_error_mm: float       # radius the fit reads from the mean strain - jig radius
    excluded: bool               # flagged as a bad fit and left out of the final fit
    outlier_z: float             # signed standardized residual against the fit of the other
                                 # radii when it was tested (NaN if not tested)


class StraightSlotCheck(NamedTuple):
    """The straight slot's reading: the zero-strain offset of one direction."""

    n_samples: int
    mean_strain_ue: float
    strain_sd_ue: float
    implied_radius_mm: float     # what the fit reads from the mean (inf for exactly 0)
    offset_too_large: bool


@dataclass(frozen=True)
class DirectionFit:
    """The fit of one bending direction and everything the report needs about it."""

    direction: Direction
    model: PowerLawModel
    a_mm: ParameterEstimate
    b: ParameterEstimate
    confidence: float
    dof: int
    statistics: FitStatistics    # radius space, fitted samples only
    strain_rmse_ue: float
    residuals: tuple[RadiusResidual, ...]
    wrong_sign: tuple[JigSample, ...]
    straight: StraightSlotCheck | None
    outlier_test_skipped: bool

    @property
    def excluded_radii_mm(self) -> tuple[float, ...]:
        return tuple(r.radius_mm for r in self.residuals if r.excluded)

    @property
    def warnings(self) -> tuple[str, ...]:
        name = self.direction.value
        out = []
        if self.wrong_sign:
            listed = ', '.join(f'line {s.line} (R{s.radius_mm:g} trial {s.trial}: '
                               f'{s.strain_ue:+g} ue)' if s.line else
                               f'R{s.radius_mm:g} trial {s.trial}: {s.strain_ue:+g} ue'
                               for s in self.wrong_sign)
            out.append(f'{name}: {len(self.wrong_sign)} sample(s) whose strain sign disagrees '
                       f'with the direction, excluded from the fit: {listed}')
        for r in self.residuals:
            if r.excluded:
                out.append(f'{name}: R{r.radius_mm:g} fits badly: mean strain '
                           f'{r.mean_strain_ue:+.1f} ue where the fit of the other radii expects '
                           f'{r.predicted_strain_ue:+.1f} ue ({r.outlier_z:+.1f} sigma), read as '
                           f'R{r.radius_mm + r.radius_error_mm:.1f} mm; excluded from the fit')
        if self.outlier_test_skipped:
            out.append(f'{name}: fewer than 4 radii, so no radius could be checked against '
                       'the others')
        if self.straight is None:
            out.append(f'{name}: no straight-slot rows; zero-strain offset not checked')
        elif self.straight.offset_too_large:
            out.append(f'{name}: straight slot reads {self.straight.mean_strain_ue:+.1f} ue, '
                       f'which the fit reads as R{self.straight.implied_radius_mm:.0f} mm: '
                       'zero-strain offset too large (re-zero the interrogator reference)')
        return tuple(out)


@dataclass(frozen=True)
class CalibrationFit:
    """Both directions' fits and the Calibration built from them."""

    positive: DirectionFit
    negative: DirectionFit
    calibration: Calibration
    source: str
    source_sha256: str
    n_samples: int

    @property
    def directions(self) -> tuple[DirectionFit, DirectionFit]:
        return (self.positive, self.negative)

    @property
    def warnings(self) -> tuple[str, ...]:
        return self.positive.warnings + self.negative.warnings


class _Fit(NamedTuple):
    ln_a: float
    b: float
    covariance: np.ndarray   # of (ln a, b)
    sigma_ue: float          # residual standard deviation of one strain sample (dof-corrected)
    rmse_ue: float
    dof: int


def _strain_magnitude(radius_mm: np.ndarray, ln_a: float, b: float) -> np.ndarray:
    return np.exp((np.log(radius_mm) - ln_a) / b)


def _strain_jacobian(radius_mm: np.ndarray, ln_a: float, b: float) -> np.ndarray:
    eps = _strain_magnitude(radius_mm, ln_a, b)
    return np.column_stack((-eps / b, -eps * (np.log(radius_mm) - ln_a) / b ** 2))


def _least_squares(radius_mm: np.ndarray, strain_ue: np.ndarray, where: str) -> _Fit:
    """Nonlinear least squares of |strain| on radius; strain and radius > 0."""
    from scipy.optimize import curve_fit

    if np.unique(radius_mm).size < 3:
        raise ShapeError(f'{where}: {np.unique(radius_mm).size} distinct radii with usable '
                         'strain; a power law needs at least 3 to be fitted and checked')
    # Start from the log-log line, exact for noise-free data.
    slope, intercept = np.polyfit(np.log(radius_mm), np.log(strain_ue), 1)
    if not slope < 0.0:
        raise ShapeError(f'{where}: strain does not fall as the radius grows (log-log slope '
                         f'{slope:+.3g}); check the radius_mm and direction columns')
    b0 = 1.0 / slope
    with warnings.catch_warnings():
        warnings.simplefilter('error')
        try:
            params, cov = curve_fit(
                lambda r, ln_a, b: _strain_magnitude(r, ln_a, b), radius_mm, strain_ue,
                p0=(-intercept * b0, b0), jac=lambda r, ln_a, b: _strain_jacobian(r, ln_a, b),
                method='lm')
        except (RuntimeError, ValueError, Warning) as exc:
            raise ShapeError(f'{where}: the power-law fit failed: {exc}') from None
    ln_a, b = float(params[0]), float(params[1])
    dof = radius_mm.size - 2
    residual = strain_ue - _strain_magnitude(radius_mm, ln_a, b)
    if not (np.all(np.isfinite(cov)) and b < 0.0):
        raise ShapeError(f'{where}: the power-law fit gave b = {b:g} and no usable covariance')
    ssr = float(residual @ residual)
    return _Fit(ln_a, b, np.asarray(cov), math.sqrt(ssr / dof), math.sqrt(ssr / residual.size),
                dof)


def _radius_read(fit: _Fit, strain_magnitude_ue: float) -> float:
    return math.exp(fit.ln_a) * strain_magnitude_ue ** fit.b


def _leave_out_check(radius_mm: np.ndarray, strain_ue: np.ndarray, left_out: float,
                     where: str) -> tuple[float, float]:
    """(standardized residual, radius error mm) of one radius against the fit of the others."""
    keep = radius_mm != left_out
    fit = _least_squares(radius_mm[keep], strain_ue[keep], where)
    mine = strain_ue[~keep]
    r = np.array([left_out])
    predicted = float(_strain_magnitude(r, fit.ln_a, fit.b)[0])
    grad = _strain_jacobian(r, fit.ln_a, fit.b)[0]
    variance = fit.sigma_ue ** 2 / mine.size + float(grad @ fit.covariance @ grad)
    mean = float(mine.mean())
    z = (mean - predicted) / math.sqrt(variance) if variance > 0 else math.inf
    return z, _radius_read(fit, mean) - left_out


def fit_direction(samples: Sequence[JigSample], direction: Direction, *,
                  outlier_threshold_mm: float = DEFAULT_OUTLIER_THRESHOLD_MM,
                  outlier_sigma: float = DEFAULT_OUTLIER_SIGMA,
                  confidence: float = DEFAULT_CONFIDENCE) -> DirectionFit:
    """Fit one direction's power law from the jig samples of that direction."""
    from scipy.stats import t as student_t

    where = direction.value
    mine = [s for s in samples if s.direction is direction]
    straight = [s for s in mine if s.is_straight]
    curved = [s for s in mine if not s.is_straight]
    wrong_sign = tuple(s for s in curved if not direction.sign * s.strain_ue > 0.0)
    usable = [s for s in curved if direction.sign * s.strain_ue > 0.0]
    radius = np.array([s.radius_mm for s in usable], dtype=np.float64)
    strain = np.array([abs(s.strain_ue) for s in usable], dtype=np.float64)
    if radius.size == 0:
        raise ShapeError(f'{where}: no curved-slot samples with {where} strain to fit')

    included = sorted(set(radius.tolist()))
    tested_z: dict[float, float] = {}
    outlier_test_skipped = len(included) < 4
    while len(included) >= 4:
        keep = np.isin(radius, included)
        checks = {r: _leave_out_check(radius[keep], strain[keep], r, where) for r in included}
        for r, (z, _) in checks.items():
            tested_z.setdefault(r, direction.sign * z)
        bad = [(abs(z), r) for r, (z, err) in checks.items()
               if abs(z) > outlier_sigma and abs(err) > outlier_threshold_mm]
        if not bad:
            break
        worst = max(bad)[1]
        tested_z[worst] = direction.sign * checks[worst][0]
        included.remove(worst)

    keep = np.isin(radius, included)
    fit = _least_squares(radius[keep], strain[keep], where)
    t_crit = float(student_t.ppf(0.5 + confidence / 2.0, fit.dof))
    se_ln_a, se_b = (math.sqrt(fit.covariance[i, i]) for i in (0, 1))
    a = math.exp(fit.ln_a)
    a_est = ParameterEstimate(a, a * se_ln_a, math.exp(fit.ln_a - t_crit * se_ln_a),
                              math.exp(fit.ln_a + t_crit * se_ln_a))
    b_est = ParameterEstimate(fit.b, se_b, fit.b - t_crit * se_b, fit.b + t_crit * se_b)
    model = PowerLawModel(a_mm=a, b=fit.b)

    radius_read = a * strain[keep] ** fit.b
    radius_error = radius_read - radius[keep]
    total = float(np.sum((radius[keep] - radius[keep].mean()) ** 2))
    r_squared = 1.0 - float(radius_error @ radius_error) / total if total > 0 else math.nan
    statistics = FitStatistics(r_squared=r_squared,
                               rmse_mm=float(np.sqrt(np.mean(radius_error ** 2))),
                               n_samples=int(keep.sum()))

    sign = direction.sign
    residuals = []
    for r in sorted(set(radius.tolist())):
        values = strain[radius == r]
        mean = float(values.mean())
        predicted = float(_strain_magnitude(np.array([r]), fit.ln_a, fit.b)[0])
        residuals.append(RadiusResidual(
            radius_mm=r, n_samples=int(values.size), mean_strain_ue=sign * mean,
            strain_sd_ue=float(values.std(ddof=1)) if values.size > 1 else math.nan,
            min_strain_ue=float((sign * values).min()),
            max_strain_ue=float((sign * values).max()),
            predicted_strain_ue=sign * predicted, strain_error_ue=sign * (mean - predicted),
            radius_error_mm=a * mean ** fit.b - r, excluded=r not in included,
            outlier_z=tested_z.get(r, math.nan)))

    straight_check = None
    if straight:
        values = np.array([s.strain_ue for s in straight])
        mean = float(values.mean())
        implied = a * abs(mean) ** fit.b if mean != 0.0 else math.inf
        straight_check = StraightSlotCheck(
            n_samples=int(values.size), mean_strain_ue=mean,
            strain_sd_ue=float(values.std(ddof=1)) if values.size > 1 else math.nan,
            implied_radius_mm=implied,
            offset_too_large=bool(implied < _STRAIGHT_OFFSET_RADIUS_FACTOR * radius.max()))

    return DirectionFit(
        direction=direction, model=model, a_mm=a_est, b=b_est, confidence=confidence,
        dof=fit.dof, statistics=statistics, strain_rmse_ue=fit.rmse_ue,
        residuals=tuple(residuals), wrong_sign=wrong_sign, straight=straight_check,
        outlier_test_skipped=outlier_test_skipped)


def fit_calibration(jig: JigData, *,
                    outlier_threshold_mm: float = DEFAULT_OUTLIER_THRESHOLD_MM,
                    outlier_sigma: float = DEFAULT_OUTLIER_SIGMA,
                    confidence: float = DEFAULT_CONFIDENCE,
                    date: str | None = None) -> CalibrationFit:
    """Fit both directions and build the Calibration, with provenance, from jig data."""
    if not (math.isfinite(outlier_threshold_mm) and outlier_threshold_mm >= 0.0):
        raise ShapeError(f'outlier threshold = {outlier_threshold_mm!r} mm: expected >= 0')
    if not (math.isfinite(outlier_sigma) and outlier_sigma > 0.0):
        raise ShapeError(f'outlier sigma = {outlier_sigma!r}: expected > 0')
    if not 0.0 < confidence < 1.0:
        raise ShapeError(f'confidence = {confidence!r}: expected between 0 and 1')
    positive, negative = (fit_direction(jig.samples, d, outlier_threshold_mm=outlier_threshold_mm,
                                        outlier_sigma=outlier_sigma, confidence=confidence)
                          for d in (Direction.POSITIVE, Direction.NEGATIVE))
    provenance = Provenance(
        date=date or datetime.now(timezone.utc).strftime('%Y-%m-%dT%H:%M:%SZ'),
        source=jig.source, source_sha256=jig.source_sha256,
        notes=_provenance_notes(positive, negative),
        positive_fit=positive.statistics, negative_fit=negative.statistics)
    calibration = Calibration(positive=positive.model, negative=negative.model,
                              provenance=provenance)
    return CalibrationFit(positive, negative, calibration, jig.source, jig.source_sha256,
                          len(jig.samples))


def _provenance_notes(*fits: DirectionFit) -> str:
    parts = ['ctsdr calibrate: nonlinear least squares of strain on jig radius, '
             'rho[mm] = a*|strain[ue]|^b per direction']
    for f in fits:
        pct = f'{f.confidence * 100:g}%'
        text = (f'{f.direction.value}: a {pct} CI [{f.a_mm.ci_low:.6g}, {f.a_mm.ci_high:.6g}], '
                f'b {pct} CI [{f.b.ci_low:.5g}, {f.b.ci_high:.5g}]')
        if f.excluded_radii_mm:
            text += ', excluded bad radii ' + ', '.join(f'R{r:g}' for r in f.excluded_radii_mm)
        if f.wrong_sign:
            text += f', excluded {len(f.wrong_sign)} wrong-sign sample(s)'
        if f.straight is not None:
            text += f', straight slot mean {f.straight.mean_strain_ue:+.1f} ue'
        parts.append(text)
    return '; '.join(parts)
