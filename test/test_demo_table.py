"""The trial set's table and figures: every bag against its own truth, beside the paper.

A drilling trial is evaluated against its drilled radius (the paper's Sawbones rows), a
free-bending trial against its plan, in one table: synthetic bags of the mock's sensing
model without effects, so every error is known to be zero against the right truth and
millimetres against the wrong one.
"""
from __future__ import annotations

from pathlib import Path

from evaluation_helpers import model, write_trial_bag

from ctsdr_interrogator.sensing_model import Drilling, SensingModel
from ctsdr_tools.trial import Protocol, Tube
from ctsdr_tools.trial_ros import TrialBag, evaluate_table, write_figures

FREE = Protocol('free_bending', '', (Tube('R39', 0.039),), repeats=1)
DRILL = Protocol('sawbones_drilling', '', (Tube('R39', 0.039, 0.046),), repeats=1,
                 phantom='Sawbones')


def drilled_model(radius_m: float, drilled_m: float) -> SensingModel:
    base = model(radius_m)
    return SensingModel(layout=base.layout, trajectory=base.trajectory,
                        calibration=base.calibration, effects=base.effects,
                        geometry=base.geometry, drilling=Drilling(drilled_radius_m=drilled_m))


def test_every_bag_is_evaluated_against_its_own_truth(tmp_path: Path) -> None:
    steps = (0.02, 0.04)
    free = write_trial_bag(tmp_path / 'free', radius_m=0.039, steps_m=steps, tube='R39',
                           trial_id='free_bending_R39_r1', rest_s=0.6)
    drilled = write_trial_bag(tmp_path / 'drilled', radius_m=0.039, steps_m=steps, tube='R39',
                              trial_id='sawbones_drilling_R39_r1', rest_s=0.6,
                              sensing=drilled_model(0.039, 0.046))
    lines: list[str] = []
    trials = evaluate_table([TrialBag(free, FREE, FREE.tubes[0]),
                             TrialBag(drilled, DRILL, DRILL.tubes[0])], tmp_path / 'out',
                            log=lines.append)
    rows = [[c.strip() for c in line.split('|')[1:-1]] for line in lines[-1].splitlines()[2:]
            if line.startswith('|')]
    # below the table, one line per trial as `ctsdr evaluate` prints it (rest-found steps:
    # these synthetic bags hold no trial events)
    assert 'Trials (steps from; status; truth):' in lines[-1]
    assert lines[-1].count('\n- ') == 2, lines[-1]
    assert [(r[0], r[1], r[2]) for r in rows] == [
        ('R39', 'measured R46', '20.0'), ('R39', 'measured R46', '40.0'),
        ('R39', 'plan R39', '20.0'), ('R39', 'plan R39', '40.0')]
    for r in rows:
        # exact against its own truth; R39 against R46 would be 1.6 mm off at d = 40 mm
        assert float(r[6].split()[0]) < 0.02 and float(r[7].split()[0]) < 0.02, r
    # the paper's figures as printed, beside the last step of each: Sawbones R46, free R39
    assert rows[1][8:] == ['1.73 [3.84 %]', '0.44 [0.98 %]'] and rows[0][8:] == ['', '']
    assert rows[3][8:] == ['1.32 [2.92 %]', '0.41 [0.92 %]'] and rows[2][8:] == ['', '']
    assert (tmp_path / 'out' / 'table.md').read_text().strip() == lines[-1]
    assert (tmp_path / 'out' / 'table.csv').read_text().count('\n') == 5
    assert 'sawbones_drilling_R39_r1' in (tmp_path / 'out' / 'trials.csv').read_text()
    paths = write_figures(trials, [], tmp_path / 'figures')
    assert sorted(p.name for p in paths) == sorted(
        f'{name}.{ext}' for name in ('strain_steps', 'shapes', 'errors') for ext in ('png', 'svg'))
    assert all(p.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n' for p in paths if p.suffix == '.png')
