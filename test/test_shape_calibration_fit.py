"""Fitting the calibration from jig data: the CSV reader, the fit, its checks, `ctsdr calibrate`."""
from __future__ import annotations

import hashlib
import math
import re
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from ctsdr_shape.calibration import (Calibration, PowerLawModel, Provenance, load_calibration,
                                     paper_calibration)
from ctsdr_shape.calibration_fit import fit_calibration
from ctsdr_shape.calibration_jig import (PAPER_JIG_RADII_MM, Direction, JigData, JigSample,
                                         jig_csv_text, parse_jig_csv, read_jig_csv,
                                         synthesize_jig_data, write_jig_csv)
from ctsdr_shape.errors import ShapeError
from ctsdr_tools.cli import main

HEADER = 'radius_mm,direction,trial,strain_ue\n'
POS, NEG = Direction.POSITIVE, Direction.NEGATIVE

# True parameters: the paper's, and a calibration unlike it (steeper and flatter laws).
TRUTHS = {
    'paper': paper_calibration(),
    'other': Calibration(PowerLawModel(a_mm=90000.0, b=-0.93), PowerLawModel(a_mm=420000.0, b=-1.2),
                         Provenance(date='test', source='test')),
}


def _jig(samples: tuple[JigSample, ...]) -> JigData:
    return JigData(samples, 'synthetic.csv', '0' * 64)


def _fit(samples: tuple[JigSample, ...], **options: float):
    return fit_calibration(_jig(samples), date='2026-01-01', **options)


def _mislabel(samples: tuple[JigSample, ...], calibration: Calibration, direction: Direction,
              labelled_mm: float, actual_mm: float) -> tuple[JigSample, ...]:
    """The slot labelled `labelled_mm` was really printed at `actual_mm` (same noise)."""
    strain = {r: float(calibration.strain_ue(np.array(direction.sign * 1000.0 / r)))
              for r in (labelled_mm, actual_mm)}
    shift = strain[actual_mm] - strain[labelled_mm]
    return tuple(s._replace(strain_ue=s.strain_ue + shift)
                 if s.direction is direction and s.radius_mm == labelled_mm else s
                 for s in samples)


# --------------------------------------------------------------------------- recovery


@pytest.mark.parametrize('truth_name', sorted(TRUTHS))
def test_recovers_known_parameters_within_their_confidence_intervals(truth_name: str) -> None:
    truth = TRUTHS[truth_name]
    seeds = range(20)
    covered = {(d, p): 0 for d in ('positive', 'negative') for p in ('a', 'b')}
    for seed in seeds:
        result = _fit(synthesize_jig_data(truth, noise_ue=20.0, seed=seed))
        assert result.warnings == ()
        for fit, model in ((result.positive, truth.positive), (result.negative, truth.negative)):
            name = fit.direction.value
            covered[name, 'a'] += fit.a_mm.contains(model.a_mm)
            covered[name, 'b'] += fit.b.contains(model.b)
            # The intervals must be informative, not merely wide enough to always cover
            # (at 20 ue they come out at most 0.04 wide for b and a factor 1.35 for a).
            assert fit.b.ci_high - fit.b.ci_low < 0.05
            assert fit.a_mm.ci_high / fit.a_mm.ci_low < 1.5
            assert fit.a_mm.ci_low < fit.a_mm.value < fit.a_mm.ci_high
            assert fit.statistics.n_samples == 3 * len(PAPER_JIG_RADII_MM)
            assert fit.dof == fit.statistics.n_samples - 2
            assert fit.statistics.r_squared > 0.99
    # 95 % intervals: 17 of 20 or more covering happens with probability 0.98 for an honest
    # interval; the seeds are fixed, so this is deterministic. (Over 400 seeds: 94 %.)
    for key, count in covered.items():
        assert count >= 17, f'{key}: true value inside the 95% CI for only {count}/20 seeds'


def test_noise_free_data_gives_the_calibration_back_exactly() -> None:
    truth = paper_calibration()
    result = _fit(synthesize_jig_data(truth, noise_ue=0.0))
    for fit, model in ((result.positive, truth.positive), (result.negative, truth.negative)):
        assert fit.model.a_mm == pytest.approx(model.a_mm, rel=1e-8)
        assert fit.model.b == pytest.approx(model.b, rel=1e-10)
        assert fit.statistics.rmse_mm == pytest.approx(0.0, abs=1e-8)
        assert all(abs(r.radius_error_mm) < 1e-8 for r in fit.residuals)


def test_result_carries_calibration_with_provenance_and_residual_table() -> None:
    truth = paper_calibration()
    result = _fit(synthesize_jig_data(truth, noise_ue=20.0, seed=3))
    cal = result.calibration
    assert cal.positive == result.positive.model and cal.negative == result.negative.model
    assert cal.provenance.source == 'synthetic.csv'
    assert cal.provenance.source_sha256 == '0' * 64
    assert cal.provenance.date == '2026-01-01'
    assert cal.provenance.positive_fit == result.positive.statistics
    assert '95% CI' in cal.provenance.notes
    table = result.negative.residuals
    assert [r.radius_mm for r in table] == list(PAPER_JIG_RADII_MM)
    for row in table:
        assert row.n_samples == 3 and not row.excluded
        assert row.mean_strain_ue < 0 and row.predicted_strain_ue < 0  # signed, as measured
        assert row.min_strain_ue <= row.mean_strain_ue <= row.max_strain_ue
        assert row.strain_error_ue == pytest.approx(row.mean_strain_ue - row.predicted_strain_ue)
        # The radius error is what the fit reads from the mean strain, minus the jig radius.
        read = result.negative.model.a_mm * abs(row.mean_strain_ue) ** result.negative.model.b
        assert row.radius_error_mm == pytest.approx(read - row.radius_mm)
    assert result.positive.straight is not None and result.positive.straight.n_samples == 3


# --------------------------------------------------------------------------- checks


def test_wrong_sign_samples_are_reported_and_excluded() -> None:
    clean = synthesize_jig_data(paper_calibration(), noise_ue=20.0, seed=5)
    text = jig_csv_text(clean)
    lines = text.splitlines()
    # Flip one positive sample (R50 trial 2) and one negative sample (R80 trial 1).
    flipped_lines = []
    for number, line in enumerate(lines, start=1):
        if line.startswith(('50.0,positive,2,', '80.0,negative,1,')):
            head, value = line.rsplit(',', 1)
            line = f'{head},{-float(value)!r}'
            flipped_lines.append(number)
        lines[number - 1] = line
    samples = parse_jig_csv('\n'.join(lines) + '\n', source='jig.csv')
    result = _fit(samples)
    for fit, line in zip(result.directions, flipped_lines):
        assert [s.line for s in fit.wrong_sign] == [line]
        assert fit.statistics.n_samples == 3 * len(PAPER_JIG_RADII_MM) - 1
    assert any('positive: 1 sample(s) whose strain sign disagrees' in w
               and f'line {flipped_lines[0]}' in w for w in result.warnings)
    # Excluded means excluded: the fit equals the fit of the data without them.
    without = _fit(tuple(s for s in samples if s.line not in flipped_lines))
    assert result.positive.model == without.positive.model
    assert result.negative.model == without.negative.model


def test_zero_strain_on_a_curved_slot_counts_as_wrong_sign() -> None:
    samples = synthesize_jig_data(paper_calibration(), noise_ue=20.0, seed=6)
    samples += (JigSample(70.0, NEG, 4, 0.0),)
    result = _fit(samples)
    assert [s.strain_ue for s in result.negative.wrong_sign] == [0.0]


@pytest.mark.parametrize('direction, bad', [
    (POS, {60.0: 55.0}),                 # one slot printed 5 mm tight
    (NEG, {35.0: 40.0, 100.0: 94.0}),    # two at the ends: one must not hide the other
])
def test_badly_fitting_radius_is_reported_and_excluded(direction: Direction,
                                                       bad: dict[float, float]) -> None:
    truth = paper_calibration()
    samples = synthesize_jig_data(truth, noise_ue=20.0, seed=11)
    for labelled, actual in bad.items():
        samples = _mislabel(samples, truth, direction, labelled, actual)
    result = _fit(samples)
    fit = result.negative if direction is NEG else result.positive
    other = result.positive if direction is NEG else result.negative
    assert sorted(fit.excluded_radii_mm) == sorted(bad)
    assert other.excluded_radii_mm == ()
    assert fit.statistics.n_samples == 3 * (len(PAPER_JIG_RADII_MM) - len(bad))
    for labelled, actual in bad.items():
        row = next(r for r in fit.residuals if r.radius_mm == labelled)
        assert row.excluded and abs(row.outlier_z) > 4.0
        assert row.radius_mm + row.radius_error_mm == pytest.approx(actual, abs=1.0)
        assert any(f'{direction.value}: R{labelled:g} fits badly' in w and 'excluded' in w
                   for w in result.warnings)
    # With the bad slots out, the fit still brackets the truth.
    model = truth.negative if direction is NEG else truth.positive
    assert fit.b.contains(model.b) and fit.a_mm.contains(model.a_mm)


def test_outlier_threshold_in_mm_is_honoured() -> None:
    truth = paper_calibration()
    samples = _mislabel(synthesize_jig_data(truth, noise_ue=20.0, seed=11), truth, POS,
                        60.0, 55.0)
    assert _fit(samples, outlier_threshold_mm=10.0).positive.excluded_radii_mm == ()
    assert _fit(samples, outlier_threshold_mm=2.0).positive.excluded_radii_mm == (60.0,)


def test_straight_slot_offset_and_its_absence_are_reported() -> None:
    samples = synthesize_jig_data(paper_calibration(), noise_ue=5.0, seed=2)
    offset = tuple(s._replace(strain_ue=s.strain_ue + 400.0)
                   if s.is_straight and s.direction is POS else s for s in samples)
    result = _fit(offset)
    assert result.positive.straight is not None and result.positive.straight.offset_too_large
    assert result.positive.straight.mean_strain_ue == pytest.approx(400.0, abs=10.0)
    assert any(re.match(r'positive: straight slot reads \+\d+.* ue, which the fit reads as '
                        r'R\d+ mm: zero-strain offset too large', w) for w in result.warnings)
    no_straight = _fit(tuple(s for s in samples if not s.is_straight))
    assert no_straight.negative.straight is None
    assert any('negative: no straight-slot rows' in w for w in no_straight.warnings)


@pytest.mark.parametrize('samples, match', [
    (synthesize_jig_data(paper_calibration(), directions=(POS,)),
     'negative: no curved-slot samples'),
    (synthesize_jig_data(paper_calibration(), radii_mm=(40.0, 80.0)), 'at least 3'),
    (tuple(s._replace(radius_mm=1e4 / s.radius_mm) if not s.is_straight else s
           for s in synthesize_jig_data(paper_calibration())), 'does not fall'),
])
def test_data_that_cannot_be_fitted_is_refused(samples: tuple[JigSample, ...], match: str) -> None:
    with pytest.raises(ShapeError, match=match):
        _fit(samples)


# --------------------------------------------------------------------------- CSV


@pytest.mark.parametrize('text, match', [
    ('', 'no header row'),
    ('radius_mm,direction,trial\n35,positive,1\n', r'lacks column\(s\) strain_ue'),
    ('radius_mm,direction,trial,strain_ue,trial\n', "column 'trial' appears twice"),
    (HEADER, 'no measurements'),
    (HEADER + '35,positive,1,abc\n', r"line 2: strain_ue = 'abc': expected a finite strain"),
    (HEADER + '35,positive,1,nan\n', r"line 2: strain_ue = 'nan'"),
    (HEADER + '35,positive,1,-inf\n', r"line 2: strain_ue = '-inf'"),
    (HEADER + '35,positive,1,\n', r"line 2: strain_ue = ''"),
    (HEADER + '-35,positive,1,10\n', r"line 2: radius_mm = '-35': expected a finite radius > 0"),
    (HEADER + '0,positive,1,10\n', r"radius_mm = '0'"),
    (HEADER + 'nan,positive,1,10\n', r"radius_mm = 'nan'"),
    (HEADER + '35,up,1,10\n', r"line 2: direction = 'up': expected 'positive' or 'negative'"),
    (HEADER + '35,positive,1.5,10\n', r"line 2: trial = '1.5': expected an integer"),
    (HEADER + '35,positive,1,10\n40,positive,1\n', 'line 3: 3 cells, expected 4'),
    (HEADER + '35,positive,1,"10\n', 'line 2: not readable as CSV'),
    # Line numbers are physical lines, counting comments, blanks and multi-line cells.
    ('# jig 2026-01\n\n' + HEADER + '35,positive,"1\n",10\n40,positive,1,x\n',
     r"jig.csv: line 6: strain_ue = 'x'"),
])
def test_malformed_csv_is_rejected_naming_line_and_value(text: str, match: str) -> None:
    with pytest.raises(ShapeError, match=match):
        parse_jig_csv(text, source='jig.csv')


def test_csv_layout_is_flexible_where_it_is_harmless() -> None:
    text = ('\ufeff# exported by the jig logger\n'
            'Trial, Strain_ue ,direction,radius_mm,operator\n'
            '1,2.5,positive,,ana\n'
            '2,-3.0,Negative,inf,ana\n'
            '3,4100.5,positive,35,ana\n')
    samples = parse_jig_csv(text.lstrip('\ufeff'), source='jig.csv')
    assert [(s.radius_mm, s.direction, s.trial, s.strain_ue, s.line) for s in samples] == [
        (math.inf, POS, 1, 2.5, 3), (math.inf, NEG, 2, -3.0, 4), (35.0, POS, 3, 4100.5, 5)]


def test_read_jig_csv_hashes_the_file_and_names_it_in_errors(tmp_path: Path) -> None:
    path = tmp_path / 'jig.csv'
    samples = synthesize_jig_data(paper_calibration(), seed=1)
    write_jig_csv(samples, path)
    jig = read_jig_csv(path)
    assert jig.source == 'jig.csv'
    assert jig.source_sha256 == hashlib.sha256(path.read_bytes()).hexdigest()
    assert [s[:4] for s in jig.samples] == [s[:4] for s in samples]
    path.write_bytes(b'\xef\xbb\xbf' + path.read_bytes())  # a BOM is fine
    assert len(read_jig_csv(path).samples) == len(samples)
    path.write_bytes(HEADER.encode() + b'35,positive,1,\xff\n')
    with pytest.raises(ShapeError, match=r'jig.csv: not UTF-8'):
        read_jig_csv(path)
    with pytest.raises(ShapeError, match=r"cannot read jig data '.*missing.csv'"):
        read_jig_csv(tmp_path / 'missing.csv')


_finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
_samples = st.lists(st.builds(
    JigSample,
    radius_mm=st.one_of(st.just(math.inf), st.floats(min_value=1e-3, max_value=1e6)),
    direction=st.sampled_from(Direction), trial=st.integers(-5, 10 ** 6), strain_ue=_finite),
    min_size=1, max_size=20)


@settings(max_examples=150, deadline=None)
@given(_samples)
def test_csv_round_trip(samples: list[JigSample]) -> None:
    parsed = parse_jig_csv(jig_csv_text(samples))
    assert [s[:4] for s in parsed] == [s[:4] for s in samples]
    assert [s.line for s in parsed] == list(range(2, len(samples) + 2))


@settings(max_examples=300, deadline=None)
@given(st.one_of(
    st.text(max_size=200),
    st.lists(st.lists(st.sampled_from(['35', 'inf', '', 'positive', 'negative', '1', '-2.5',
                                       'nan', '"', 'x', ' ', '#', '1e400']),
                      max_size=5).map(','.join), max_size=6).map(
        lambda rows: HEADER + '\n'.join(rows))))
def test_parser_never_fails_with_anything_but_shape_error(text: str) -> None:
    try:
        samples = parse_jig_csv(text)
    except ShapeError:
        return
    for s in samples:
        assert (math.isinf(s.radius_mm) and s.radius_mm > 0) or (math.isfinite(s.radius_mm)
                                                                 and s.radius_mm > 0)
        assert math.isfinite(s.strain_ue) and isinstance(s.direction, Direction)


# --------------------------------------------------------------------------- CLI


def test_cli_writes_a_loadable_calibration_and_a_png(tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    truth = paper_calibration()
    jig = tmp_path / 'jig.csv'
    write_jig_csv(synthesize_jig_data(truth, noise_ue=20.0, seed=7), jig)
    out = tmp_path / 'cal' / 'calibration.yaml'
    out.parent.mkdir()
    assert main(['calibrate', str(jig), '-o', str(out)]) == 0
    report = capsys.readouterr().out
    for text in ('positive (42 samples fitted, 40 dof)', 'negative (42', 'a = ', 'b = ',
                 '95% CI [', 'R^2 = ', 'straight slot: mean', 'warnings: none'):
        assert text in report
    assert report.count(' ok') == 2 * len(PAPER_JIG_RADII_MM)

    cal = load_calibration(out)
    fitted = fit_calibration(read_jig_csv(jig))
    assert cal.positive == fitted.positive.model and cal.negative == fitted.negative.model
    assert fitted.positive.b.contains(truth.positive.b)
    assert cal.provenance.source == 'jig.csv'
    assert cal.provenance.source_sha256 == hashlib.sha256(jig.read_bytes()).hexdigest()
    assert cal.provenance.positive_fit == fitted.positive.statistics
    png = out.with_suffix('.png')
    assert png.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n' and png.stat().st_size > 10_000


def test_cli_reports_excluded_data_and_strict_refuses_it(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    truth = paper_calibration()
    samples = _mislabel(synthesize_jig_data(truth, noise_ue=20.0, seed=11), truth, POS, 60.0, 55.0)
    jig = tmp_path / 'jig.csv'
    write_jig_csv(samples, jig)
    out, png = tmp_path / 'c.yaml', tmp_path / 'figure.png'
    assert main(['calibrate', str(jig), '-o', str(out), '--strict']) == 3
    captured = capsys.readouterr()
    assert 'EXCLUDED (bad fit)' in captured.out and 'positive: R60 fits badly' in captured.out
    assert '--strict: nothing written' in captured.err and not out.exists()

    assert main(['calibrate', str(jig), '-o', str(out), '--png', str(png),
                 '--outlier-threshold-mm', '10']) == 0
    assert 'warnings: none' in capsys.readouterr().out
    assert load_calibration(out).provenance.positive_fit.n_samples == 42
    assert png.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'


@pytest.mark.parametrize('content, match', [
    (HEADER + '35,positive,1,abc\n', r"jig.csv: line 2: strain_ue = 'abc'"),
    (None, 'cannot read jig data'),
])
def test_cli_bad_input_is_one_clear_message(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                            content: str | None, match: str) -> None:
    jig = tmp_path / 'jig.csv'
    if content is not None:
        jig.write_text(content, encoding='utf-8')
    out = tmp_path / 'c.yaml'
    assert main(['calibrate', str(jig), '-o', str(out)]) == 1
    err = capsys.readouterr().err
    assert err.startswith('ctsdr calibrate: ') and 'Traceback' not in err
    assert re.search(match, err)
    assert not out.exists()


def test_cli_unwritable_output_is_one_clear_message(tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    jig = tmp_path / 'jig.csv'
    write_jig_csv(synthesize_jig_data(paper_calibration(), seed=1), jig)
    assert main(['calibrate', str(jig), '-o', str(tmp_path / 'no' / 'c.yaml')]) == 1
    err = capsys.readouterr().err
    assert 'cannot write' in err and 'c.yaml' in err and 'Traceback' not in err
