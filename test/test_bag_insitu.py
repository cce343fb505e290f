"""`ctsdr calibrate --in-situ`: a per-direction gain from free-bending bags, cross-validated."""
from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from ctsdr_shape.calibration import load_calibration, paper_calibration
from evaluation_helpers import write_trial_bag

TUBES = (('R39', 0.039), ('R50', 0.050), ('R117', 0.117))


@pytest.fixture(scope='module')
def bags(tmp_path_factory) -> list[Path]:
    # the paper's effects as the mock has them: 10 % sensitivity loss, a 10 mm strain
    # ramp at the exit and the tip, 3 ue noise
    base = tmp_path_factory.mktemp('insitu')
    return [write_trial_bag(base / tube, radius_m=radius, sensitivity=0.9, noise_ue=3.0,
                            transition_m=0.010, tube=tube, trial_id=tube,
                            steps_m=(0.01, 0.03, 0.05))
            for tube, radius in TUBES]


def test_in_situ_fit_recovers_the_sensitivity_and_lowers_the_error(bags, tmp_path: Path) -> None:
    out = tmp_path / 'insitu.yaml'
    result = subprocess.run([sys.executable, '-m', 'ctsdr_tools.cli', 'calibrate', '--in-situ',
                             *map(str, bags), '-o', str(out)], capture_output=True, text=True,
                            timeout=300)
    assert result.returncode == 0, result.stderr
    gain = float(re.search(r'\| all tubes \| ([\d.]+) ', result.stdout).group(1))
    assert gain == pytest.approx(1 / 0.9, rel=0.01)
    assert 'no data: kept the jig calibration' in result.stdout   # nothing bent the other way
    calibration = load_calibration(out)
    paper = paper_calibration()
    assert calibration.positive.a_mm == pytest.approx(paper.positive.a_mm / gain, rel=1e-4)
    assert calibration.negative == paper.negative
    assert 'in-situ' in calibration.provenance.source and 'R39' in calibration.provenance.source
    assert len(calibration.provenance.source_sha256) == 64
    assert 'kappa_true/kappa_jig' in calibration.provenance.notes
    rows = re.findall(r'^\| (R\d+) \| ([\d.]+) \| ([^|]+) \| ([\d.]+) \| ([\d.]+) \|',
                      result.stdout, re.MULTILINE)
    assert {r[0] for r in rows} == {'R39', 'R50', 'R117'} and len(rows) == 9
    for tube, step, fitted_on, before, after in rows:
        assert tube not in fitted_on                         # cross-validated: held out
        assert float(after) < float(before), (tube, step, before, after)
        if float(step) == 50.0:
            # the gain is exact; what is left is the 10 mm ramp at the exit, which a gain
            # cannot model (README: limits): measured 4.40 -> 1.48 mm for R39
            assert float(after) < 0.4 * float(before), (tube, before, after)


def test_in_situ_refuses_what_it_cannot_fit(tmp_path: Path) -> None:
    straight = write_trial_bag(tmp_path / 'straight', radius_m=float('inf'), tube='R-inf',
                               steps_m=(0.03,))
    result = subprocess.run([sys.executable, '-m', 'ctsdr_tools.cli', 'calibrate', '--in-situ',
                             str(straight), '-o', str(tmp_path / 'x.yaml')],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 1 and 'Traceback' not in result.stderr
    assert result.stderr.strip() == ('ctsdr calibrate --in-situ: no curved tube at rest past '
                                     'the margin in these bags: nothing to fit (straight tubes '
                                     'carry no sensitivity information)')
    assert not (tmp_path / 'x.yaml').exists()
    result = subprocess.run([sys.executable, '-m', 'ctsdr_tools.cli', 'calibrate', '--in-situ',
                             str(straight), str(straight), '--tube', 'R39', '--tube', 'R50',
                             '--tube', 'R117', '-o', str(tmp_path / 'x.yaml')],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 1 and 'given 3 times for 2 bags' in result.stderr
