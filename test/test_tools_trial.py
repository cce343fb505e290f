"""The trial runner: protocol parsing and planning, tube changes, arm names and time scale
(ROS-free); the trial set on the sim rig (real processes, DDS, TCP, pty, rosbag2) is
test/test_demo.py, the README's main job."""
from __future__ import annotations

import math

import pytest
from conftest import REPO_ROOT

from ctsdr_tools.trial import TrialError, load_protocol, parse_protocol, plan_steps
from ctsdr_tools.trial_ros import (ArmInterface, TrialJob, sim_time_scale_overrides,
                                   tube_parameters)

PROTOCOLS = REPO_ROOT / 'config' / 'protocols'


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


def test_a_drilling_trial_plans_and_drills_the_drilled_radius() -> None:
    """Sawbones: shape_node's plan (so the supervisor's 2 mm margin) and the mock's drilled
    path are the drilled radius; a free-bending tube after it bends freely again."""
    drilling = load_protocol(PROTOCOLS / 'sawbones_drilling.yaml')
    free = load_protocol(PROTOCOLS / 'free_bending.yaml')
    r39 = next(t for t in drilling.tubes if t.name == 'R39')
    assert drilling.plan_radius_m(r39) == 0.046 and free.plan_radius_m(free.tubes[2]) == 0.039
    mock, shape = tube_parameters(drilling, r39)
    assert mock == {'tube_radius_m': '0.039', 'drilling': 'true', 'drilled_radius_m': '0.046'}
    assert shape == {'planned_enabled': 'true', 'planned_radius_m': '0.046',
                     'planned_straight_m': '0.015'}
    mock, shape = tube_parameters(free, free.tubes[2])
    assert mock == {'tube_radius_m': '0.039', 'drilling': 'false', 'drilled_radius_m': '-1.0'}
    assert shape['planned_radius_m'] == '0.039'
    straight = next(t for t in drilling.tubes if t.name == 'R-inf')
    assert tube_parameters(drilling, straight)[0]['drilled_radius_m'] == '0.0'   # straight
    with pytest.raises(TrialError, match=r"tubes \['R50'\] need drilled_radius_m"):
        parse_protocol({'phantom': 'Sawbones', 'tubes': [{'name': 'R50', 'radius_m': 0.05}]})


def test_the_arm_interface_names_come_from_configuration(tmp_path) -> None:
    shipped = ArmInterface.load(REPO_ROOT / 'config' / 'arm_interface.yaml')
    assert shipped == ArmInterface() == ArmInterface(
        '/sim_arm/tool_command', '/sim_arm/tool_state', '/sim_arm/state', '/sim_arm/stop')
    adapter = ArmInterface.from_mapping({'node': 'lbr_ctsdr', 'stop': '/lbr/halt'})
    assert adapter == ArmInterface('/lbr_ctsdr/tool_command', '/lbr_ctsdr/tool_state',
                                   '/lbr_ctsdr/state', '/lbr/halt')
    for bad, message in (({'node': 'a b'}, 'not a valid ROS name'),
                         ({'stop': 'relative/stop'}, 'expected an absolute ROS name'),
                         ({'nod': 'x'}, 'unknown keys'), ({'node': 3}, 'must be a string')):
        with pytest.raises(TrialError, match=message):
            ArmInterface.from_mapping(bad)
    (tmp_path / 'arm.yaml').write_text('arm: {}\n')
    with pytest.raises(TrialError, match='top-level key arm_interface'):
        ArmInterface.load(tmp_path / 'arm.yaml')


def test_the_time_scale_divides_the_drives_ramps_too() -> None:
    jobs = [TrialJob(load_protocol(PROTOCOLS / 'free_bending.yaml'))]
    caps = ['drive_node.max_speed_mps=0.01', 'sim_arm.max_speed_mps=0.01']
    assert sim_time_scale_overrides(jobs, 1.0) == caps
    over = dict(item.split('=') for item in sim_time_scale_overrides(jobs, 2.0)[2:])
    assert math.isclose(float(over['drive_node.accel_mps2']), 0.04)         # 0.01 x 2^2
    assert math.isclose(float(over['drive_node.drill_accel_rad_s2']), 1280 / 60 * 2 * math.pi)
    over = dict(item.split('=') for item in sim_time_scale_overrides(jobs, 6.0)[2:])
    assert float(over['drive_node.accel_mps2']) == 0.1                      # drive_node's cap
    assert math.isclose(float(over['drive_node.drill_accel_rad_s2']), 2000 / 60 * 2 * math.pi)
    with pytest.raises(TrialError, match='above 10 mm/s'):
        sim_time_scale_overrides(jobs, 7.0)


def test_the_trial_verb_refuses_bad_input_before_starting_anything(tmp_path, capsys) -> None:
    """Exit 2 and one line, before any process starts (the whole trial set runs in
    test/test_demo.py: `ctsdr demo` is `ctsdr trial` with demo defaults, one code path)."""
    from ctsdr_tools import cli
    bad = tmp_path / 'bad.yaml'
    bad.write_text('tubes: []\n')
    cases = [([str(bad)], 'at least one tube'),
             ([str(PROTOCOLS / 'free_bending.yaml'), '--tubes', 'R-inf'],
              'free_bending has no tube R-inf'),
             ([str(PROTOCOLS / 'free_bending.yaml'), '--time-scale', '8'], 'above 10 mm/s'),
             ([str(PROTOCOLS / 'free_bending.yaml'), '--profile', 'lab', '--time-scale', '2'],
              'sim profile only'),
             ([str(PROTOCOLS / 'free_bending.yaml'), '--arm-config', str(bad)],
              'top-level key arm_interface')]
    for argv, message in cases:
        assert cli.main(['trial', *argv, '--out', str(tmp_path / 'out')]) == 2, argv
        assert message in capsys.readouterr().err, argv
    assert not (tmp_path / 'out').exists()


def test_end_of_input_at_a_prompt_is_a_decline(capsys):
    """`ctsdr trial ... < /dev/null` died with an EOFError traceback (exit 1) at the first
    prompt; a closed stdin is no confirmation: declined, so the trial aborts (exit 3)."""
    from ctsdr_tools.trial_ros import operator_confirm

    def closed(prompt: str) -> str:
        raise EOFError
    assert operator_confirm('mount the R117 tube', yes=False, read=closed) is False
    assert 'end of input' in capsys.readouterr().out
    assert operator_confirm('mount', yes=False, read=lambda _: ' Y ') is True
    assert operator_confirm('mount', yes=False, read=lambda _: 'sure') is False
    assert operator_confirm('mount', yes=True, read=closed) is True
