"""The trial runner: protocol parsing and planning (ROS-free), and one short simulated trial
through `ctsdr trial` on the bringup sim rig (real processes, DDS, TCP, pty, rosbag2)."""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import pytest
from conftest import REPO_ROOT

from ctsdr_tools.trial import TrialError, load_protocol, parse_protocol, plan_steps

PROTOCOLS = REPO_ROOT / 'config' / 'protocols'
TIP_TOLERANCE_M = 0.001     # simulated R117, 20 mm deployed: the model's error is ~0.4 mm


def test_the_paper_cycle_is_planned_arm_in_stage_out_then_reverse() -> None:
    protocol = load_protocol(PROTOCOLS / 'free_bending.yaml')
    steps = plan_steps(protocol)
    moves = [(s.phase, s.actuator, round(s.arm_m * 1e3, 3), round(s.stage_m * 1e3, 3))
             for s in steps]
    assert moves == [('insert', 'arm', 10.0, 0.0), ('insert', 'arm', 15.0, 0.0)] + [
        ('insert', 'stage', 15.0, q) for q in (10.0, 20.0, 30.0, 40.0, 50.0)] + [
        ('retract', 'stage', 15.0, q) for q in (40.0, 30.0, 20.0, 10.0, 0.0)] + [
        ('retract', 'arm', 10.0, 0.0), ('retract', 'arm', 0.0, 0.0)]
    assert [t.name for t in protocol.tubes] == ['R117', 'R50', 'R39']
    assert protocol.repeats == 3 and math.isclose(protocol.drill_rad_s, 320 / 60 * 2 * math.pi)
    drilling = load_protocol(PROTOCOLS / 'sawbones_drilling.yaml')
    assert [t.drilled_radius_m for t in drilling.tubes] == [0.0, 0.121, 0.053, 0.046]


@pytest.mark.parametrize(('data', 'message'), [
    ({'tubes': []}, 'at least one tube'),
    ({'tubes': [{'name': 'R50', 'radius_m': 'big'}]}, 'radius_m must be a number'),
    ({'tubes': [{'name': 'R50', 'radius_m': 0.05}], 'speed_mps': 0.5}, r'speed_mps = 0.5 outside'),
    ({'tubes': [{'name': 'R50', 'radius_m': 0.05}], 'repeats': 0}, 'repeats must be'),
    ({'tubes': [{'name': 'R50', 'radius_m': 0.05}], 'on_trip': 'ignore'}, 'on_trip must be'),
    ({'tubes': [{'name': 'R50', 'radius_m': 0.05}], 'sped_mps': 1}, 'unknown keys'),
])
def test_a_bad_protocol_is_refused_with_the_key_named(data, message) -> None:
    with pytest.raises(TrialError, match=message):
        parse_protocol(data, 'p.yaml')


@pytest.mark.ros
@pytest.mark.slow
def test_a_short_simulated_trial_records_snapshots_and_stays_on_the_plan(ros_env,
                                                                        tmp_path) -> None:
    from ctsdr_bag.reading import deserialize, iter_messages, open_bag
    env = {**ros_env, 'PYTHONPATH': os.pathsep.join(sys.path)}
    out = tmp_path / 'trial'
    result = subprocess.run(
        [sys.executable, '-m', 'ctsdr_tools.cli', 'trial', str(PROTOCOLS / 'sim_short.yaml'),
         '--yes', '--time-scale', '5', '--out', str(out),
         # the shared 2-core CI box starves the shape chain for > 100 ms at times; the
         # interlock itself is tested in test_tools_supervisor.py
         '--set', 'supervisor.shape_timeout_s=0.5'],
        env=env, cwd=tmp_path, capture_output=True, text=True, timeout=400)
    assert result.returncode == 0, result.stdout[-4000:] + result.stderr[-4000:]
    bags = sorted((out / 'bags').iterdir())
    assert len(bags) == 1 and bags[0].name.startswith('sim_short_R117_r1_')
    with open_bag(bags[0]) as reader:
        events = [json.loads(deserialize(m.data, m.msgtype).data)
                  for m in iter_messages(reader, topics=['/trial_events'])]
    kinds = [e['event'] for e in events]
    assert kinds[0] == 'trial_start' and kinds[-1] == 'trial_end'
    snapshots = [e for e in events if e['event'] == 'snapshot']
    assert [(s['actuator'], round(s['stage_m'] * 1e3)) for s in snapshots] == [
        ('arm', 0), ('arm', 0), ('stage', 10), ('stage', 20), ('stage', 10), ('stage', 0),
        ('arm', 0), ('arm', 0)]
    assert all(s['trial_id'] == 'sim_short_R117_r1' and s['tube'] == 'R117' for s in snapshots)
    assert all(s['window_start_ns'] < s['window_end_ns'] for s in snapshots)
    for s in snapshots:                         # live tip error at every deployed snapshot
        if s['stage_m'] > 0:
            assert s['live']['frames'] > 0, s
            assert s['live']['tip_error_m'] < TIP_TOLERANCE_M, s
    # the evaluation table (ctsdr evaluate over the bag): every step within the tolerance
    table = (out / 'table.md').read_text().splitlines()
    rows = [line.split('|') for line in table if line.startswith('| R117')]
    assert [float(r[3]) for r in rows] == [10.0, 20.0]
    for r in rows:
        assert float(r[7].split()[0]) < TIP_TOLERANCE_M * 1e3, r
    assert 'ctsdr trial' not in result.stderr       # no error line
    # evaluate took the steps from the runner's snapshots: 8, of which the 4 arm steps
    # (stage at 0) deploy nothing
    assert any(line.startswith('- sim_short_R117_r1 (') and 'steps from trial events; '
               'complete (8 snapshots)' in line for line in table), table
