"""Strain -> curvature calibration of the shape sensing assembly (paper, Step III).

One model per bending direction, chosen by the sign of strain:
- power law (the paper's fit): rho[mm] = a * |eps[ue]|^b, so kappa[1/m] = 1000 / rho;
- linear beam: kappa[1/m] = eps * 1e-6 / d, d = fiber core offset from the neutral plane [m].

Sign convention: positive strain gives positive curvature (the shape turns toward +y
of the shape frame when walked from base to tip), negative strain negative curvature.
A model that would flip that sign is rejected, as is one whose curvature would not go
to zero with strain (b >= 0). NaN strain gives NaN curvature (an invalid gauge).

Calibration files are YAML with explicit units and provenance; `load_calibration`
validates every key and names the key and value it rejects.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Union

import numpy as np
import yaml

from ctsdr_shape.errors import ShapeError

FORMAT_VERSION = 1
PAPER_CALIBRATION_FILE = Path(__file__).with_name('data') / 'paper_calibration.yaml'

STRAIN_UNIT = 'microstrain'
RADIUS_UNIT = 'mm'
OFFSET_UNIT = 'm'


@dataclass(frozen=True)
class PowerLawModel:
    """rho[mm] = a_mm * |strain_ue|^b with a_mm > 0 and b < 0."""

    a_mm: float
    b: float
    kind: str = field(default='power_law', init=False)

    def __post_init__(self) -> None:
        _require_finite('a', self.a_mm)
        _require_finite('b', self.b)
        if self.a_mm <= 0.0:
            raise ShapeError(f'power_law a = {self.a_mm!r} must be > 0 (a <= 0 flips or '
                             'zeroes the radius of curvature)')
        if self.b >= 0.0:
            raise ShapeError(f'power_law b = {self.b!r} must be < 0 so that curvature goes '
                             'to 0 as strain goes to 0')

    def curvature_per_m(self, abs_strain_ue: np.ndarray) -> np.ndarray:
        # kappa = 1000 / (a |eps|^b) = (1000 / a) |eps|^(-b); -b > 0 keeps 0 -> 0 finite.
        return (1000.0 / self.a_mm) * np.power(abs_strain_ue, -self.b)

    def strain_ue(self, abs_curvature_per_m: np.ndarray) -> np.ndarray:
        return np.power(abs_curvature_per_m * self.a_mm / 1000.0, -1.0 / self.b)

    def to_yaml(self) -> dict[str, Any]:
        return {'model': self.kind, 'a': float(self.a_mm), 'b': float(self.b)}


@dataclass(frozen=True)
class LinearBeamModel:
    """kappa[1/m] = strain_ue * 1e-6 / core_offset_m with core_offset_m > 0."""

    core_offset_m: float
    kind: str = field(default='linear_beam', init=False)

    def __post_init__(self) -> None:
        _require_finite('core_offset_m', self.core_offset_m)
        if self.core_offset_m <= 0.0:
            raise ShapeError(f'linear_beam core_offset_m = {self.core_offset_m!r} must be > 0 '
                             '(a negative offset flips curvature, zero divides by zero)')

    def curvature_per_m(self, abs_strain_ue: np.ndarray) -> np.ndarray:
        return abs_strain_ue * (1e-6 / self.core_offset_m)

    def strain_ue(self, abs_curvature_per_m: np.ndarray) -> np.ndarray:
        return abs_curvature_per_m * (self.core_offset_m * 1e6)

    def to_yaml(self) -> dict[str, Any]:
        return {'model': self.kind, 'core_offset_m': float(self.core_offset_m)}


DirectionModel = Union[PowerLawModel, LinearBeamModel]


@dataclass(frozen=True)
class FitStatistics:
    """How well one direction's model fitted its jig data."""

    r_squared: float
    rmse_mm: float
    n_samples: int


@dataclass(frozen=True)
class Provenance:
    """Where a calibration came from."""

    date: str
    source: str
    source_sha256: str = ''
    notes: str = ''
    positive_fit: FitStatistics | None = None
    negative_fit: FitStatistics | None = None


@dataclass(frozen=True)
class Calibration:
    """Strain -> signed curvature, one model per bending direction."""

    positive: DirectionModel
    negative: DirectionModel
    provenance: Provenance

    def curvature_per_m(self, strain_ue: np.ndarray) -> np.ndarray:
        """Signed curvature [1/m] per gauge; NaN or infinite strain -> NaN."""
        eps = np.asarray(strain_ue, dtype=np.float64)
        eps = np.where(np.isfinite(eps), eps, np.nan)
        magnitude = np.abs(eps)
        with np.errstate(invalid='ignore'):
            kappa_pos = self.positive.curvature_per_m(magnitude)
            kappa_neg = self.negative.curvature_per_m(magnitude)
        return np.where(eps >= 0.0, kappa_pos, -kappa_neg)

    def strain_ue(self, curvature_per_m: np.ndarray) -> np.ndarray:
        """Inverse: the strain [ue] that this calibration maps to the given curvature."""
        kappa = np.asarray(curvature_per_m, dtype=np.float64)
        magnitude = np.abs(kappa)
        with np.errstate(invalid='ignore'):
            eps_pos = self.positive.strain_ue(magnitude)
            eps_neg = self.negative.strain_ue(magnitude)
        return np.where(kappa >= 0.0, eps_pos, -eps_neg)

    def to_yaml(self) -> dict[str, Any]:
        prov: dict[str, Any] = {'date': self.provenance.date, 'source': self.provenance.source,
                                'source_sha256': self.provenance.source_sha256,
                                'notes': self.provenance.notes}
        fits = {name: {'r_squared': fit.r_squared, 'rmse_mm': fit.rmse_mm,
                       'n_samples': fit.n_samples}
                for name, fit in (('positive', self.provenance.positive_fit),
                                  ('negative', self.provenance.negative_fit)) if fit}
        if fits:
            prov['fit'] = fits
        return {'ctsdr_calibration': FORMAT_VERSION,
                'units': {'strain': STRAIN_UNIT, 'radius': RADIUS_UNIT,
                          'core_offset': OFFSET_UNIT, 'curvature': '1/m'},
                'positive': self.positive.to_yaml(),
                'negative': self.negative.to_yaml(),
                'provenance': prov}


def _require_finite(key: str, value: float) -> None:
    if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
        raise ShapeError(f"calibration key '{key}' = {value!r}: expected a finite number")


def _get(mapping: Mapping[str, Any], key: str, where: str) -> Any:
    if not isinstance(mapping, Mapping):
        raise ShapeError(f"calibration '{where}' = {mapping!r}: expected a mapping")
    if key not in mapping:
        raise ShapeError(f"calibration is missing key '{where}.{key}'" if where
                         else f"calibration is missing key '{key}'")
    return mapping[key]


def _number(mapping: Mapping[str, Any], key: str, where: str) -> float:
    value = _get(mapping, key, where)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ShapeError(f"calibration key '{where}.{key}' = {value!r}: expected a finite number")
    return float(value)


def _model_from_yaml(node: Any, direction: str, units: Mapping[str, Any]) -> DirectionModel:
    kind = _get(node, 'model', direction)
    try:
        if kind == 'power_law':
            _expect_unit(units, 'radius', RADIUS_UNIT)
            return PowerLawModel(a_mm=_number(node, 'a', direction),
                                 b=_number(node, 'b', direction))
        if kind == 'linear_beam':
            _expect_unit(units, 'core_offset', OFFSET_UNIT)
            return LinearBeamModel(core_offset_m=_number(node, 'core_offset_m', direction))
    except ShapeError as exc:
        raise ShapeError(f'{direction}: {exc}') from None
    raise ShapeError(f"calibration key '{direction}.model' = {kind!r}: expected "
                     "'power_law' or 'linear_beam'")


def _expect_unit(units: Mapping[str, Any], key: str, expected: str) -> None:
    value = _get(units, key, 'units')
    if value != expected:
        raise ShapeError(f"calibration key 'units.{key}' = {value!r}: expected {expected!r}")


def _fit_from_yaml(node: Any, where: str) -> FitStatistics | None:
    if node is None:
        return None
    return FitStatistics(r_squared=_number(node, 'r_squared', where),
                         rmse_mm=_number(node, 'rmse_mm', where),
                         n_samples=int(_number(node, 'n_samples', where)))


def calibration_from_yaml(doc: Any) -> Calibration:
    """Validate a parsed YAML document and build the Calibration it describes."""
    if not isinstance(doc, Mapping):
        raise ShapeError(f'calibration file holds {type(doc).__name__}; expected a mapping')
    version = _get(doc, 'ctsdr_calibration', '')
    if version != FORMAT_VERSION:
        raise ShapeError(f"calibration key 'ctsdr_calibration' = {version!r}: expected "
                         f'{FORMAT_VERSION}')
    units = _get(doc, 'units', '')
    _expect_unit(units, 'strain', STRAIN_UNIT)
    positive = _model_from_yaml(_get(doc, 'positive', ''), 'positive', units)
    negative = _model_from_yaml(_get(doc, 'negative', ''), 'negative', units)
    prov = _get(doc, 'provenance', '')
    fits = prov.get('fit') or {} if isinstance(prov, Mapping) else {}
    provenance = Provenance(
        date=str(_get(prov, 'date', 'provenance')),
        source=str(_get(prov, 'source', 'provenance')),
        source_sha256=str(prov.get('source_sha256') or ''),
        notes=str(prov.get('notes') or ''),
        positive_fit=_fit_from_yaml(fits.get('positive'), 'provenance.fit.positive'),
        negative_fit=_fit_from_yaml(fits.get('negative'), 'provenance.fit.negative'))
    return Calibration(positive=positive, negative=negative, provenance=provenance)


def load_calibration(path: str | Path) -> Calibration:
    """Read and validate a calibration YAML file. Raises ShapeError naming what is wrong."""
    path = Path(path)
    try:
        text = path.read_text(encoding='utf-8')
    except (OSError, UnicodeDecodeError) as exc:
        raise ShapeError(f'cannot read calibration file {str(path)!r}: {exc}') from None
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ShapeError(f'calibration file {str(path)!r} is not valid YAML: {exc}') from None
    try:
        return calibration_from_yaml(doc)
    except ShapeError as exc:
        raise ShapeError(f'{path}: {exc}') from None


def save_calibration(calibration: Calibration, path: str | Path) -> None:
    """Write a calibration file that `load_calibration` reads back unchanged."""
    header = ('# ctsdr strain -> curvature calibration.\n'
              '# power_law: rho[mm] = a * |strain[microstrain]|^b; '
              'linear_beam: kappa[1/m] = strain * 1e-6 / core_offset_m.\n'
              '# positive strain -> positive curvature (toward +y of the shape frame).\n')
    body = yaml.safe_dump(calibration.to_yaml(), sort_keys=False)
    Path(path).write_text(header + body, encoding='utf-8')


def paper_calibration() -> Calibration:
    """The calibration published in the paper (Step III), shipped with the package."""
    return load_calibration(PAPER_CALIBRATION_FILE)
