"""`ctsdr evaluate` on synthetic trial bags with known errors, and on bad bags."""
from __future__ import annotations

import csv
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ctsdr_bag.errors import BagError
from ctsdr_bag.evaluate import (EvaluationOptions, Truth, evaluate_trial, find_rest_steps,
                                load_centerlines, radius_from_label)
from ctsdr_bag.verbs.evaluate import main
from ctsdr_bag.trial_data import load_trial
from evaluation_helpers import arc_points, expected_errors, model, write_trial_bag

STEPS_M = (0.010, 0.030, 0.050)


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_evaluate_reproduces_known_errors_per_step(tmp_path: Path, storage: str) -> None:
    bag = write_trial_bag(tmp_path / 'bag', radius_m=0.039, sensitivity=0.9, storage=storage)
    result = evaluate_trial(load_trial(bag), EvaluationOptions())
    assert [round(s.step.insertion_m, 6) for s in result.steps] == list(STEPS_M)
    positions = model(0.039).positions_m
    for step in result.steps:
        d = step.step.insertion_m
        tip, shape = expected_errors(0.039, 0.9, d, positions, 0.445 - d)
        assert step.deployed_m == pytest.approx(d)
        assert step.frames >= 25                          # ~0.9 s of 31.25 Hz at rest
        assert step.tip_error_m == pytest.approx(tip, abs=2e-7)
        assert step.shape_error_m == pytest.approx(shape, abs=2e-7)
        assert step.tip_error_sd_m < 1e-9                 # a noise-free rest: every frame equal
    assert result.truth == 'plan R39' and result.tube == 'R39'
    # tip error grows with insertion: 0.13, 1.14, 3.07 mm for 10 % sensitivity loss
    assert [round(s.tip_error_m * 1e3, 2) for s in result.steps] == [0.13, 1.14, 3.07]


def test_truth_radius_and_centerline(tmp_path: Path) -> None:
    bag = write_trial_bag(tmp_path / 'bag', radius_m=0.039, sensitivity=0.9)
    trial = load_trial(bag)
    # the drilled radius really was R / g: measured against it, no error left
    measured = evaluate_trial(trial, EvaluationOptions(truth=Truth('radius', radius_m=0.039 / 0.9)))
    assert measured.truth == 'measured R43'
    assert max(s.tip_error_m for s in measured.steps) < 1e-6
    # digitized centerlines, only for two of the three steps: the third is skipped
    csv_path = tmp_path / 'centerline.csv'
    with open(csv_path, 'w') as handle:
        handle.write('insertion_mm,x_mm,y_mm\n')
        for d in (0.010, 0.050):
            for xy in arc_points(0.039 / 0.9, np.linspace(0.0, d, 400)) * 1e3:
                handle.write(f'{d * 1e3},{xy[0]},{xy[1]}\n')
    truth = Truth('centerline', centerlines=load_centerlines(csv_path), source=str(csv_path))
    result = evaluate_trial(trial, EvaluationOptions(truth=truth))
    assert [round(s.step.insertion_m, 3) for s in result.steps] == [0.010, 0.050]
    assert max(s.tip_error_m for s in result.steps) < 2e-6   # polyline chord error only


def test_cli_means_and_sd_over_trials_with_paper_and_csv(tmp_path: Path, capsys) -> None:
    bags = [write_trial_bag(tmp_path / f't{i}', radius_m=0.050, sensitivity=s, tube='R50',
                            trial_id=f'R50-{i}')
            for i, s in enumerate((0.88, 0.90, 0.92))]
    summary, trials = tmp_path / 'summary.csv', tmp_path / 'trials.csv'
    code = main([*map(str, bags), '--paper', '--csv', str(summary), '--trials-csv', str(trials)])
    out = capsys.readouterr().out
    assert code == 0
    assert '| R50 | plan R50 | 50.0 | 50.0 | 3 |' in out and '0.78 [1.73 %]' in out
    with open(trials) as handle:
        per_trial = list(csv.DictReader(handle))
    assert len(per_trial) == 9 and {r['trial_id'] for r in per_trial} == {'R50-0', 'R50-1',
                                                                          'R50-2'}
    with open(summary) as handle:
        rows = list(csv.DictReader(handle))
    assert list(rows[0]) == ['tube', 'truth', 'insertion_mm', 'deployed_mm', 'trials', 'frames',
                             'tip_error_mean_mm', 'tip_error_sd_mm', 'tip_error_pct_of_deployed',
                             'shape_error_mean_mm', 'shape_error_sd_mm',
                             'shape_error_pct_of_deployed', 'paper_tip_error_mm',
                             'paper_shape_error_mm']
    full = [r for r in rows if float(r['insertion_mm']) == 50.0][0]
    tips = [float(r['tip_error_mm']) for r in per_trial if float(r['insertion_mm']) == 50.0]
    assert float(full['tip_error_mean_mm']) == pytest.approx(np.mean(tips), abs=1e-6)
    assert float(full['tip_error_sd_mm']) == pytest.approx(np.std(tips, ddof=1), abs=1e-6)
    assert float(full['tip_error_sd_mm']) > 0.1          # sensitivity 0.88 .. 0.92 differ
    assert full['paper_tip_error_mm'] == '0.78'
    positions = model(0.050).positions_m
    expected = [expected_errors(0.050, s, 0.050, positions, 0.395)[0] * 1e3
                for s in (0.88, 0.90, 0.92)]
    assert float(full['tip_error_mean_mm']) == pytest.approx(np.mean(expected), abs=1e-3)


def test_steps_from_rests_and_unknown_insertion(tmp_path: Path) -> None:
    t = np.arange(0, 300) * 20_000_000
    q = np.concatenate([np.zeros(100), np.linspace(0, 0.01, 50), np.full(150, 0.01)])
    q[250] = math.nan          # unknown for a moment: the rest around it is still one step
    steps = find_rest_steps(t, q, min_rest_s=0.3)
    assert [round(s.insertion_m, 4) for s in steps] == [0.0, 0.01]
    assert steps[0].end_ns == t[101]                  # the first sample that moved
    assert steps[1].start_ns == t[149] and steps[1].end_ns == t[-1] + 20_000_000
    assert find_rest_steps(t, q, min_rest_s=4.0) == []
    # in a bag: the frames right after a NaN joint state get no deployed shape
    bag = write_trial_bag(tmp_path / 'bag', radius_m=0.039, steps_m=(0.02,),
                          extra_joint_nan_at_s=2.5)
    result = evaluate_trial(load_trial(bag), EvaluationOptions())
    assert result.frames.problems['insertion_unknown'] >= 1
    assert all(s.tip_error_m < 1e-6 for s in result.steps)


def test_option_errors_are_bag_errors(tmp_path: Path) -> None:
    with pytest.raises(BagError, match="radius 'R3x'"):
        radius_from_label('R3x')
    bag = write_trial_bag(tmp_path / 'bag', radius_m=0.039, tube=None, steps_m=(0.01,))
    with pytest.raises(BagError, match='which tube'):
        evaluate_trial(load_trial(bag), EvaluationOptions())
    with pytest.raises(BagError, match="shape parameter 'nope'"):
        evaluate_trial(load_trial(bag), EvaluationOptions(tube='R39', overrides={'nope': 1}))
    bad_csv = tmp_path / 'c.csv'
    bad_csv.write_text('insertion,x\n1,2\n')
    with pytest.raises(BagError, match='insertion_mm,x_mm,y_mm'):
        load_centerlines(bad_csv)


def _broken_bags(tmp_path: Path) -> dict[str, tuple[Path, str]]:
    from rosbags.rosbag2 import StoragePlugin, Writer

    from ctsdr_bag.trial_data import TYPESTORE
    cases: dict[str, tuple[Path, str]] = {}
    cases['missing'] = (tmp_path / 'nope', 'no such bag')
    plain = tmp_path / 'plain'
    plain.mkdir()
    cases['not a bag'] = (plain, 'not a rosbag2 bag')
    good = write_trial_bag(tmp_path / 'good', radius_m=0.039, steps_m=(0.01,))
    truncated = tmp_path / 'truncated'
    truncated.mkdir()
    (truncated / 'metadata.yaml').write_text((good / 'metadata.yaml').read_text())
    data = next(good.glob('*.mcap')).read_bytes()
    (truncated / next(good.glob('*.mcap')).name).write_bytes(data[:len(data) // 2])
    cases['truncated'] = (truncated, 'ctsdr bag recover')   # the one reading path's hint
    empty = tmp_path / 'empty'
    with Writer(empty, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        writer.add_connection('/strain', 'sensor_msgs/msg/PointCloud2', typestore=TYPESTORE)
    cases['empty'] = (empty, 'no readable strain messages')
    wrong = tmp_path / 'wrong'
    with Writer(wrong, version=9, storage_plugin=StoragePlugin.SQLITE3) as writer:
        conn = writer.add_connection('/strain', 'std_msgs/msg/String', typestore=TYPESTORE)
        msg = TYPESTORE.types['std_msgs/msg/String'](data='hello')
        writer.write(conn, 1, TYPESTORE.serialize_cdr(msg, 'std_msgs/msg/String'))
    cases['wrong type'] = (wrong, 'has type std_msgs/msg/String; expected sensor_msgs/msg/PointCloud2')
    return cases


def test_bad_bags_give_one_line_and_exit_nonzero(tmp_path: Path) -> None:
    for name, (bag, message) in _broken_bags(tmp_path).items():
        result = subprocess.run([sys.executable, '-m', 'ctsdr_tools.cli', 'evaluate', str(bag),
                                 '--tube', 'R39'], capture_output=True, text=True, timeout=120)
        assert result.returncode == 1, (name, result.stdout, result.stderr)
        lines = [line for line in result.stderr.splitlines() if not line.startswith('[')]
        assert len(lines) == 1 and 'Traceback' not in result.stderr, (name, result.stderr)
        assert lines[0].startswith('ctsdr evaluate: ') and message in lines[0], (name, lines)


def test_rmw_padding_after_the_last_field_is_accepted() -> None:
    # what `ros2 bag record` stores: rclpy/rmw_fastrtps bytes, padded past the last field
    from rclpy.serialization import serialize_message
    from rosbags.serde import SerdeError
    from sensor_msgs.msg import JointState

    from ctsdr_bag.reading import TYPESTORE, deserialize
    from ctsdr_bag.trial_data import JOINT_STATE
    raw = serialize_message(JointState(name=['ctsdr_insertion'], position=[0.02],
                                       velocity=[0.0]))
    with pytest.raises(SerdeError, match='size mismatch'):
        TYPESTORE.deserialize_cdr(raw, JOINT_STATE)       # rosbags alone refuses it
    msg = deserialize(raw, JOINT_STATE)
    assert list(msg.name) == ['ctsdr_insertion'] and float(msg.position[0]) == 0.02
    with pytest.raises(ValueError, match='bytes after the end'):
        deserialize(bytes(raw) + b'\0' * 8, JOINT_STATE)


def test_bag_without_joint_states_evaluates_at_a_fixed_insertion(tmp_path: Path, capsys) -> None:
    # e.g. from `ctsdr import-odisi`: strain only; the insertion is given, not guessed
    from ctsdr_shape.strain import StrainFrame
    from ctsdr_tools.strain_bag import write_strain_bag
    sensing = model(0.050, sensitivity=0.9)
    strain, _ = sensing.measure(0.040)
    frames = [StrainFrame.create(stamp_ns=10**18 + i * 32_000_000, frame_id='f',
                                 s_m=sensing.positions_m, strain_ue=strain) for i in range(20)]
    bag = tmp_path / 'strain_only'
    write_strain_bag(bag, {'/strain': frames})
    assert main([str(bag), '--tube', 'R50']) == 1
    assert 'no insertion step' in capsys.readouterr().err
    assert main([str(bag), '--tube', 'R50', '--param', 'insertion_source=fixed',
                 '--param', 'fixed_insertion_m=0.04']) == 0
    out = capsys.readouterr().out
    tip, _ = expected_errors(0.050, 0.9, 0.040, sensing.positions_m, 0.405)
    assert f'| R50 | plan R50 | 40.0 | 40.0 | 1 | 20 | {tip * 1e3:.2f} [' in out
