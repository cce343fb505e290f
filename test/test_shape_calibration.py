"""Calibration models and calibration files."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import given, strategies as st

from ctsdr_shape.calibration import (PAPER_CALIBRATION_FILE, Calibration, LinearBeamModel,
                                     PowerLawModel, Provenance, calibration_from_yaml, load_calibration,
                                     paper_calibration, save_calibration)
from ctsdr_shape.errors import ShapeError


def test_paper_calibration_matches_published_equations() -> None:
    cal = paper_calibration()
    strain = np.array([900.0, 2400.0, -900.0, -2400.0])
    kappa = cal.curvature_per_m(strain)
    # rho[mm] = 284000 * eps^-1.08 (positive), 150000 * |eps|^-0.999 (negative)
    expected_rho_mm = np.array([284000 * 900 ** -1.08, 284000 * 2400 ** -1.08,
                                150000 * 900 ** -0.999, 150000 * 2400 ** -0.999])
    np.testing.assert_allclose(1000.0 / np.abs(kappa), expected_rho_mm, rtol=1e-12)
    assert (np.sign(kappa) == np.sign(strain)).all()


def test_linear_beam_model() -> None:
    model = LinearBeamModel(core_offset_m=1.5e-4)
    cal = Calibration(model, model, Provenance(date='today', source='test'))
    # kappa = eps / d: 1500 ue over 0.15 mm -> 10 1/m
    np.testing.assert_allclose(cal.curvature_per_m(np.array([1500.0, -1500.0])), [10.0, -10.0])


@pytest.mark.parametrize('calibration', [
    paper_calibration(),
    Calibration(LinearBeamModel(2e-4), LinearBeamModel(1e-4), Provenance('d', 's')),
])
def test_curvature_is_finite_and_goes_smoothly_to_zero(calibration: Calibration) -> None:
    strain = np.linspace(-50.0, 50.0, 20001)
    kappa = calibration.curvature_per_m(strain)
    assert np.isfinite(kappa).all()
    assert calibration.curvature_per_m(np.array([0.0]))[0] == 0.0
    small = calibration.curvature_per_m(np.array([1e-6, -1e-6]))
    assert np.abs(small).max() < 1e-7
    # continuous: no jump between neighbouring samples anywhere, including at 0
    assert np.abs(np.diff(kappa)).max() < 1e-3


def test_invalid_strain_gives_nan_curvature() -> None:
    kappa = paper_calibration().curvature_per_m(np.array([np.nan, np.inf, -np.inf, 100.0]))
    assert np.isnan(kappa[:3]).all() and np.isfinite(kappa[3])


@given(st.floats(min_value=-1e4, max_value=1e4, allow_nan=False))
def test_inverse_round_trips(strain_ue: float) -> None:
    cal = paper_calibration()
    back = cal.strain_ue(cal.curvature_per_m(np.array([strain_ue])))[0]
    assert back == pytest.approx(strain_ue, rel=1e-9, abs=1e-9)


def test_save_then_load_round_trips(tmp_path: Path) -> None:
    cal = Calibration(PowerLawModel(200000.0, -1.02), LinearBeamModel(1.2e-4),
                      Provenance(date='2026-12-13', source='jig.csv', source_sha256='ab' * 32))
    save_calibration(cal, tmp_path / 'c.yaml')
    assert load_calibration(tmp_path / 'c.yaml') == cal


def _paper_doc() -> dict:
    return yaml.safe_load(PAPER_CALIBRATION_FILE.read_text())


def _edit(doc: dict, dotted: str, value: object) -> dict:
    node = doc
    *parents, last = dotted.split('.')
    for key in parents:
        node = node[key]
    if value is _DELETE:
        del node[last]
    else:
        node[last] = value
    return doc


_DELETE = object()


@pytest.mark.parametrize(('key', 'value', 'message'), [
    ('positive.a', _DELETE, r"missing key 'positive\.a'"),
    ('negative', _DELETE, r"missing key 'negative'"),
    ('units.strain', 'strain', r"'units\.strain' = 'strain': expected 'microstrain'"),
    ('units.radius', 'm', r"'units\.radius' = 'm': expected 'mm'"),
    ('positive.a', float('nan'), r"'positive\.a' = nan: expected a finite number"),
    ('negative.b', float('inf'), r"'negative\.b' = inf: expected a finite number"),
    ('positive.a', 'big', r"'positive\.a' = 'big': expected a finite number"),
    ('positive.a', -284000.0, r'a = -284000\.0 must be > 0'),
    ('negative.b', 0.999, r'b = 0\.999 must be < 0'),
    ('positive.model', 'spline', r"'positive\.model' = 'spline'"),
    ('ctsdr_calibration', 2, r"'ctsdr_calibration' = 2: expected 1"),
    ('provenance.date', _DELETE, r"missing key 'provenance\.date'"),
])
def test_bad_calibration_is_rejected_naming_key_and_value(tmp_path: Path, key: str,
                                                          value: object, message: str) -> None:
    path = tmp_path / 'bad.yaml'
    path.write_text(yaml.safe_dump(_edit(_paper_doc(), key, value)))
    with pytest.raises(ShapeError, match=message):
        load_calibration(path)


def test_negative_core_offset_would_flip_curvature() -> None:
    doc = _paper_doc()
    doc['negative'] = {'model': 'linear_beam', 'core_offset_m': -1e-4}
    with pytest.raises(ShapeError, match=r'core_offset_m = -0\.0001 must be > 0 .*flips'):
        calibration_from_yaml(doc)


@pytest.mark.parametrize(('content', 'message'), [
    (b'positive: [1, 2', 'not valid YAML'),
    (b'- 1\n- 2\n', 'holds list; expected a mapping'),
    (b'\xff\xfe\x00bad', 'cannot read calibration file'),
])
def test_unreadable_files_are_rejected(tmp_path: Path, content: bytes, message: str) -> None:
    path = tmp_path / 'broken.yaml'
    path.write_bytes(content)
    with pytest.raises(ShapeError, match=message):
        load_calibration(path)


def test_missing_file_is_rejected(tmp_path: Path) -> None:
    with pytest.raises(ShapeError, match='cannot read calibration file'):
        load_calibration(tmp_path / 'nope.yaml')


def test_power_law_inverse_matches_radius() -> None:
    model = PowerLawModel(284000.0, -1.08)
    strain = model.strain_ue(np.array([1.0 / 0.039]))[0]
    assert 284000.0 * strain ** -1.08 == pytest.approx(39.0, rel=1e-12)
    assert math.isfinite(strain)
