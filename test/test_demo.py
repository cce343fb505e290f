"""The README's main job: a short simulated trial set through the trial runner, reporting
what the paper reports (the table beside Table I, the figures, one bag per trial)."""
from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

pytestmark = [pytest.mark.ros, pytest.mark.slow]
TIP_TOLERANCE_MM = 1.0      # R117 and R39-in-R46 at <= 20 mm deployed: ~0.2 and ~0.5 mm


def _bag_events(bag: Path) -> tuple[list[dict], list[str]]:
    """The bag's /trial_events and the mock's drilling state on /diagnostics."""
    from ctsdr_bag.reading import deserialize, iter_messages, open_bag
    events, drilling = [], []
    with open_bag(bag) as reader:
        for m in iter_messages(reader, topics=['/trial_events', '/diagnostics']):
            msg = deserialize(m.data, m.msgtype)
            if m.topic == '/trial_events':
                events.append(json.loads(msg.data))
            else:
                drilling += [kv.value for st in msg.status if st.name.startswith('mock_odisi')
                             for kv in st.values if kv.key == 'drilling']
    return events, drilling


# ~1.5 min alone, several on a loaded 2-core box; the subprocess itself may take 300 s
@pytest.mark.timeout(420)
def test_the_main_job_runs_a_trial_set_through_the_trial_runner(ros_env: dict[str, str],
                                                                 tmp_path: Path) -> None:
    """`ctsdr demo`, reduced: one free-bending tube and the drilling tube, one repeat, 20 mm
    of stage travel; the same code as `ctsdr trial` (bringup.Rig, TrialRunner, RosTrialRig)."""
    out = tmp_path / 'demo'
    result = subprocess.run(
        [sys.executable, '-m', 'ctsdr_tools.cli', 'demo', '--tubes', 'R117', '--drill-tubes',
         'R39', '--travel-mm', '20', '--out', str(out)],
        env=dict(ros_env, PYTHONPATH=os.pathsep.join(sys.path)), capture_output=True,
        text=True, timeout=300, cwd=tmp_path)
    assert result.returncode == 0, result.stdout[-4000:] + result.stderr[-4000:]
    # one bag per trial, named by trial; the printed paths are where the files are
    bags = sorted((out / 'bags').iterdir())
    assert [b.name.rsplit('_', 2)[0] for b in bags] == ['free_bending_R117_r1',
                                                        'sawbones_drilling_R39_r1']
    printed = dict(re.findall(r'^\[trial\] (bags|table|figures|logs): +(\S+)', result.stdout,
                              re.MULTILINE))
    assert Path(printed['bags']) == (out / 'bags').resolve()
    assert Path(printed['table']) == out / 'table.md'
    assert Path(printed['figures'].rstrip(',')) == out / 'figures' / 'strain_steps.png'
    assert Path(printed['logs']) == out / 'logs'
    for name in ('strain_steps', 'shapes', 'errors'):
        assert (out / 'figures' / f'{name}.png').read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
        assert (out / 'figures' / f'{name}.svg').stat().st_size > 1000
    # the table, printed and in table.md: free bending against the plan, drilling against
    # the drilled radius, each with the paper's Table I row beside its last step
    table = (out / 'table.md').read_text().strip()
    assert table in result.stdout
    lines = table.splitlines()
    rows = [[c.strip() for c in line.split('|')[1:-1]] for line in lines[2:]
            if line.startswith('|')]
    # below it, one line per trial: steps from the runner's snapshots, complete
    for trial in ('free_bending_R117_r1', 'sawbones_drilling_R39_r1'):
        assert any(line.startswith(f'- {trial} (') and 'steps from trial events; '
                   'complete (8 snapshots)' in line for line in lines), lines
    assert [(r[0], r[1], r[2]) for r in rows] == [
        ('R117', 'plan R117', '10.0'), ('R117', 'plan R117', '20.0'),
        ('R39', 'measured R46', '10.0'), ('R39', 'measured R46', '20.0')]
    assert rows[1][8:] == ['0.97 [2.14 %]', '0.59 [1.31 %]']
    assert rows[3][8:] == ['1.73 [3.84 %]', '0.44 [0.98 %]']
    for r in rows:
        tip_mm, shape_mm = float(r[6].split()[0]), float(r[7].split()[0])
        # the mock's 10 mm strain ramp: errors of the paper's order, neither zero nor wild
        assert 0.05 < tip_mm < TIP_TOLERANCE_MM and 0.01 < shape_mm < tip_mm, r
    # every trial is the paper's cycle, recorded as snapshots; drilling really drilled
    for bag, phantom in zip(bags, ('', 'Sawbones')):
        events, drilling = _bag_events(bag)
        assert events[0]['event'] == 'trial_start' and events[0]['phantom'] == phantom
        assert events[-1]['event'] == 'trial_end'
        snapshots = [e for e in events if e['event'] == 'snapshot']
        assert [(s['actuator'], round(s['stage_m'] * 1e3)) for s in snapshots] == [
            ('arm', 0), ('arm', 0), ('stage', 10), ('stage', 20), ('stage', 10), ('stage', 0),
            ('arm', 0), ('arm', 0)]
        deployed = [s for s in snapshots if s['stage_m'] > 0]
        # live (shape_node against its plan) agrees with the evaluation (against the
        # truth): in the drilling trial shape_node's plan is the drilled R46, not R39
        # (against R39 the live error at 20 mm would be 1.3 mm instead of 0.5 mm)
        evaluated = {float(r[2]): float(r[6].split()[0]) for r in rows
                     if r[0] == events[0]['tube']}
        for s in deployed:
            live_mm = s['live']['tip_error_m'] * 1e3
            assert s['live']['frames'] > 0 and live_mm < TIP_TOLERANCE_MM, s
            assert abs(live_mm - evaluated[round(s['stage_m'] * 1e3, 1)]) < 0.3, (s, evaluated)
        # what the README says the rig ran under is in the bag: the demo's one setting and
        # the rig's shipped supervisor and drive values
        custom = yaml.safe_load((bag / 'metadata.yaml').read_text())[
            'rosbag2_bagfile_information']['custom_data']
        for node, setting in (('supervisor', 'shape_timeout_s: 0.1'),
                              ('supervisor', 'max_refused_frames: 3'),
                              ('supervisor', 'tip_error_frames: 3'),
                              ('mock_odisi', 'sensitivity: 1.0'),
                              ('drive_node', 'watchdog_ms: 250')):
            assert setting in custom.get(f'ctsdr.parameters.{node}', '').splitlines(), (
                node, setting, sorted(custom))
        if phantom:
            assert drilling and all(d.startswith('on: drilled R46') for d in drilling), drilling
        else:
            assert drilling and all(d.startswith('off') for d in drilling), drilling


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
    assert 'usage: ctsdr demo' in result.stdout and '--drill-tubes' in result.stdout
    assert 'installing' not in result.stderr, result.stderr
    assert elapsed_s < 30.0, elapsed_s        # a pip run takes about 28 s on this machine
    assert sorted(p.name for p in venv.iterdir()) == ['.ctsdr-stamp-test', 'bin']
    after = subprocess.run(['git', 'status', '--porcelain', '--ignored'], cwd=REPO_ROOT,
                           capture_output=True, text=True).stdout
    assert after == before


def test_a_new_package_folder_makes_the_next_run_reinstall(tmp_path: Path) -> None:
    """setup.py finds the package folders, and the editable install maps only those that
    existed when it ran: after a pull that adds one (ctsdr_bag did), the stamps must no
    longer hold, or `ctsdr` fails with ModuleNotFoundError (found on a venv made before)."""
    import shutil

    from conftest import REPO_ROOT

    (tmp_path / 'scripts').mkdir()
    shutil.copy(REPO_ROOT / 'scripts' / 'bootstrap.sh', tmp_path / 'scripts')
    for name in ('requirements.txt', 'requirements-test.txt', 'setup.py', 'setup.cfg'):
        shutil.copy(REPO_ROOT / name, tmp_path)
    (tmp_path / 'ctsdr_shape').mkdir()
    (tmp_path / 'ctsdr_shape' / '__init__.py').write_text('')

    def digests() -> str:
        return subprocess.run([str(tmp_path / 'scripts' / 'bootstrap.sh'), '--print-digests'],
                              capture_output=True, text=True, check=True).stdout

    before = digests()
    (tmp_path / 'ctsdr_new').mkdir()
    (tmp_path / 'ctsdr_new' / '__init__.py').write_text('')
    after = digests()
    assert before.count('runtime ') == 1 and after.count('test ') == 1
    assert set(before.split()) & set(after.split()) == {'runtime', 'test'}
