"""`ctsdr export` (CSV, .mat) and `ctsdr plot` (PNG, SVG) on synthetic trial bags: content."""
from __future__ import annotations

import csv
import math
import struct
from pathlib import Path

import numpy as np
import pytest

from ctsdr_bag.evaluate import EvaluationOptions, evaluate_trial
from ctsdr_bag.trial_data import load_trial
from ctsdr_tools.cli import main as ctsdr
from evaluation_helpers import write_trial_bag


@pytest.fixture(scope='module')
def bags(tmp_path_factory) -> list[Path]:
    base = tmp_path_factory.mktemp('bags')
    return [write_trial_bag(base / f'R39-{i}', radius_m=0.039, sensitivity=0.9, noise_ue=3.0,
                            seed=i, steps_m=(0.01, 0.03), trial_id=f'R39-{i}')
            for i in range(2)]


def read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline='') as handle:
        return list(csv.DictReader(handle))


def test_export_csv_holds_strain_stage_shapes_and_errors(bags, tmp_path: Path) -> None:
    out = tmp_path / 'csv'
    assert ctsdr(['export', str(bags[0]), '--csv', str(out)]) == 0
    trial = load_trial(bags[0])
    evaluation = evaluate_trial(trial, EvaluationOptions())
    gauges = read_csv(out / 'gauges.csv')
    assert len(gauges) == 1000 and float(gauges[10]['s_m']) == pytest.approx(trial.frames[0].s_m[10])
    with open(out / 'strain.csv') as handle:
        header = handle.readline().strip().split(',')
        first = np.array(handle.readline().strip().split(','), dtype=float)
    assert header[:3] == ['log_time_s', 'stamp_s', 'g00000_strain_ue'] and len(header) == 1002
    np.testing.assert_array_equal(first[2:].astype(np.float32),   # float32 round-trips
                                  trial.frames[0].strain_ue.astype(np.float32))
    joints = read_csv(out / 'joint_states.csv')
    assert list(joints[0]) == ['log_time_s', 'insertion_m', 'insertion_velocity_mps',
                               'drill_velocity_rad_s']
    assert max(float(r['insertion_m']) for r in joints) == pytest.approx(0.03)
    frames = read_csv(out / 'frames.csv')
    assert len(frames) == len(trial.frames)
    errors = np.array([float(r['tip_error_m']) for r in frames])
    np.testing.assert_allclose(errors, evaluation.frames.tip_error_m, equal_nan=True)
    assert np.isfinite(errors).sum() > 50
    steps = read_csv(out / 'steps.csv')
    assert [round(float(r['insertion_mm']), 3) for r in steps] == [10.0, 30.0]
    assert float(steps[1]['tip_error_mm']) == pytest.approx(evaluation.steps[1].tip_error_m * 1e3)
    shapes = read_csv(out / 'deployed_shapes.csv')
    assert list(shapes[0]) == ['frame', 'log_time_s', 'point', 'arc_length_m', 'x_m', 'y_m',
                               'heading_rad']
    last = [r for r in shapes if r['frame'] == shapes[-1]['frame']]
    assert float(last[-1]['arc_length_m']) == pytest.approx(0.03)


def test_export_mat_keys_and_values(bags, tmp_path: Path) -> None:
    from scipy.io import loadmat
    mat = tmp_path / 'trial.mat'
    assert ctsdr(['export', str(bags[1]), '--mat', str(mat)]) == 0
    data = loadmat(mat)
    trial = load_trial(bags[1])
    assert data['strain_ue'].shape == (len(trial.frames), 1000)
    assert data['s_m'].size == 1000 and str(data['trial_id'][0]) == 'R39-1'
    assert str(data['tube'][0]) == 'R39'
    np.testing.assert_allclose(data['step_insertion_m'].ravel(), [0.01, 0.03])
    assert data['step_tip_error_m'].ravel()[1] > data['step_tip_error_m'].ravel()[0] > 0
    assert data['frame_deployed_shape_xy_m'].size == len(trial.frames)
    assert 'microstrain' in str(data['units'][0])
    assert {'insertion_m', 'frame_tip_error_m', 'joint_log_time_s', 'custom_data'} <= set(data)


def test_export_without_a_tube_still_exports_shapes(tmp_path: Path) -> None:
    bag = write_trial_bag(tmp_path / 'bag', radius_m=0.039, tube=None, steps_m=(0.02,))
    assert ctsdr(['export', str(bag), '--csv', str(tmp_path / 'out')]) == 0
    frames = read_csv(tmp_path / 'out' / 'frames.csv')
    assert all(math.isnan(float(r['tip_error_m'])) for r in frames)
    assert max(float(r['deployed_m']) for r in frames if r['deployed_m'] != 'nan') == \
        pytest.approx(0.02)


def png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == b'\x89PNG\r\n\x1a\n'
    return struct.unpack('>II', data[16:24])


def test_plot_writes_png_and_svg_figures(bags, tmp_path: Path, capsys) -> None:
    out = tmp_path / 'fig'
    assert ctsdr(['plot', *map(str, bags), '--out', str(out)]) == 0
    for name in ('strain_steps', 'shapes', 'errors'):
        width, height = png_size(out / f'{name}.png')
        assert width >= 800 and height >= 400, (name, width, height)
        svg = (out / f'{name}.svg').read_text()
        assert svg.lstrip().startswith('<?xml') and '<svg' in svg
    strain_svg = (out / 'strain_steps.svg').read_text()
    assert 'position from the guide exit' in strain_svg and '10 mm (n=2)' in strain_svg
    assert 'reconstructed' in (out / 'shapes.svg').read_text()


def test_plot_and_export_refuse_bad_input_in_one_line(tmp_path: Path, capsys) -> None:
    assert ctsdr(['plot', str(tmp_path / 'none'), '--tube', 'R39', '--out',
                  str(tmp_path / 'f')]) == 1
    assert ctsdr(['export', str(tmp_path / 'none'), '--mat', str(tmp_path / 'x.mat')]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f'ctsdr plot: {tmp_path / "none"}: no such bag',
                   f'ctsdr export: {tmp_path / "none"}: no such bag']
