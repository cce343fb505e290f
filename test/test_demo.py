"""The README's main job: the whole simulated rig end to end, reporting what the paper reports."""
from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = [pytest.mark.ros, pytest.mark.slow]


def test_demo_runs_the_rig_and_reports_table_one(ros_env: dict[str, str],
                                                  tmp_path: Path) -> None:
    result = subprocess.run(
        [sys.executable, '-m', 'ctsdr_tools.cli', 'demo', '--tubes', 'R39',
         '--speed-mps', '0.005', '--steps-mm', '20,50', '--record-s', '0.5',
         '--out', str(tmp_path)], env=ros_env, capture_output=True, text=True, timeout=110)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    # the stage really moved: the tip progression shows both insertion steps
    steps = re.findall(r'\[demo\] R39: insertion\s+([\d.]+) mm, tip at \(\s*([-\d.]+),\s*([-\d.]+)\)',
                       result.stdout)
    assert [float(s[0]) for s in steps] == [20.0, 50.0]
    # the tip advances with the insertion and bends further along the arc
    assert float(steps[1][1]) > float(steps[0][1]) + 5.0
    assert float(steps[1][2]) > float(steps[0][2]) + 5.0
    rows = [(m.group(1), float(m.group(2)), int(m.group(3)), float(m.group(4)),
             float(m.group(5)))
            for m in re.finditer(r'^(R\S+)\s+([\d.]+)\s+(\d+)\s+([\d.]+) \[.*?\]\s+([\d.]+) \[',
                                 result.stdout, re.MULTILINE)]
    assert [(r[0], r[1]) for r in rows] == [('R39', 20.0), ('R39', 50.0)]
    for _, _, frames, tip_mm, shape_mm in rows:
        assert frames >= 5
        # every step is meaningful: the mock's sensitivity loss makes the arc wider, so
        # errors are of the paper's order (1.32 / 0.41 mm), neither zero nor wild
        assert 0.05 < tip_mm < 5.0 and 0.01 < shape_mm < tip_mm
    # deeper into the arc, the same sensitivity loss accumulates more error
    assert rows[1][3] > rows[0][3]
    assert (tmp_path / 'shapes.png').read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
    assert {p.name for p in (tmp_path / 'logs').iterdir()} >= {
        'sim_stage.log', 'drive_node.log', 'mock_odisi.log', 'odisi_node.log', 'shape_node.log'}


def _fake_venv(tmp_path: Path, stamps: dict[str, str]) -> Path:
    """A venv dir whose python and ctsdr are this test run's, with the given stamp files."""
    import os

    venv = tmp_path / 'venv'
    (venv / 'bin').mkdir(parents=True)
    (venv / 'bin' / 'python').symlink_to(sys.executable)
    ctsdr = venv / 'bin' / 'ctsdr'
    ctsdr.write_text(f'#!/bin/sh\nexec {sys.executable} -m ctsdr_tools.cli "$@"\n')
    os.chmod(ctsdr, 0o755)
    for name, digest in stamps.items():
        (venv / name).write_text(digest + '\n')
    return venv


def test_readme_main_command_sets_itself_up(ros_env: dict[str, str], tmp_path: Path) -> None:
    """The README's main command, as a newcomer types it (help only: the rig run is above).

    Against a venv that scripts/test.sh set up (only the test stamp): the demo must not
    re-run pip for it (it took 28 s), and the run writes nothing into the checkout.
    """
    import time

    from conftest import REPO_ROOT

    script = REPO_ROOT / 'scripts'
    digests = dict(line.split() for line in subprocess.run(
        [str(script / 'bootstrap.sh'), '--print-digests'], capture_output=True, text=True,
        check=True).stdout.splitlines())
    venv = _fake_venv(tmp_path, {'.ctsdr-stamp-test': digests['test']})
    before = subprocess.run(['git', 'status', '--porcelain', '--ignored'], cwd=REPO_ROOT,
                            capture_output=True, text=True).stdout
    started = time.monotonic()
    result = subprocess.run([str(script / 'demo.sh'), '--help'],
                            env=dict(ros_env, CTSDR_VENV=str(venv)), capture_output=True,
                            text=True, timeout=120, cwd=REPO_ROOT)
    elapsed_s = time.monotonic() - started
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-2000:]
    assert 'usage: ctsdr demo' in result.stdout and '--tubes' in result.stdout
    assert 'installing' not in result.stderr, result.stderr
    assert elapsed_s < 30.0, elapsed_s        # a pip run takes about 28 s on this machine
    assert sorted(p.name for p in venv.iterdir()) == ['.ctsdr-stamp-test', 'bin']
    after = subprocess.run(['git', 'status', '--porcelain', '--ignored'], cwd=REPO_ROOT,
                           capture_output=True, text=True).stdout
    assert after == before
