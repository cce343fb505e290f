"""The mock's drilling mode (issue 10, section 4): the drilled path, the phantom entry, the
spin noise, and the paper's Table I evaluation of a simulated drilling trial. ROS-free."""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from ctsdr_bag.evaluate import EvaluationOptions, evaluate_trial, parse_truth
from ctsdr_bag.trial_data import load_trial
from ctsdr_interrogator.errors import InterrogatorError
from ctsdr_interrogator.mock_odisi import add_arguments, build_from_args
from ctsdr_interrogator.mock_sources import ModelConfig, ModelSource, build_model
from ctsdr_interrogator.sensing_model import (PAPER_DRILL_SPEED_RAD_S, Drilling,
                                              drilled_radius_from_text, paper_drilled_radius_m)
from evaluation_helpers import expected_errors, write_trial_bag

SPIN = PAPER_DRILL_SPEED_RAD_S          # 320 rpm in rad/s
STEPS_M = (0.010, 0.030, 0.050)


def drilling_model(tube_m: float = 0.039, **fields):
    """An ideal sensor (no sensitivity loss, ramp, noise or nulls) in the drilling mode."""
    return build_model(ModelConfig(ideal=True, tube_radius_m=tube_m, drilling=True, **fields))


def radii_of(kappa: np.ndarray) -> set[float]:
    return {round(1.0 / k, 6) for k in kappa[kappa != 0.0]}


@pytest.mark.parametrize('tube_m, drilled_m', [(0.117, 0.121), (0.050, 0.053),
                                               (0.039, 0.046), (math.inf, math.inf)])
def test_the_drilled_path_defaults_to_the_radius_the_paper_measured(tube_m, drilled_m):
    assert paper_drilled_radius_m(tube_m) == drilled_m
    model = drilling_model(tube_m)
    kappa = model.curvature_per_m(0.050)
    if math.isinf(drilled_m):
        assert np.all(kappa == 0.0)                     # straight stays straight
    else:
        assert radii_of(kappa) == {drilled_m}
    # off: the tube's own arc, as before the drilling mode existed
    free = build_model(ModelConfig(ideal=True, tube_radius_m=tube_m))
    assert free.drilling is None
    assert radii_of(free.curvature_per_m(0.050)) == (set() if math.isinf(tube_m)
                                                      else {tube_m})


def test_an_explicit_drilled_radius_overrides_the_paper():
    assert radii_of(drilling_model(drilled_radius_m=0.060).curvature_per_m(0.05)) == {0.060}
    assert np.all(drilling_model(drilled_radius_m=0.0).curvature_per_m(0.05) == 0.0)
    assert drilled_radius_from_text('R46') == pytest.approx(0.046)
    assert drilled_radius_from_text('straight') == math.inf
    assert drilled_radius_from_text('0.053') == 0.053


def test_the_phantom_entry_splits_free_bending_from_drilling():
    """Arc x from the exit was cut when the deployed length was x: before the entry the
    tube bent in air (its own radius), after it the path in bone (the drilled radius)."""
    model = drilling_model(phantom_entry_m=0.020)
    positions = model.positions_m
    # before the tip reaches the phantom: free bending only, nothing in bone
    kappa = model.curvature_per_m(0.015)
    assert radii_of(kappa) == {0.039} and not model.in_bone(0.015).any()
    # at full travel: 0..20 mm from the exit with R39, 20..50 mm with R46
    q = 0.050
    x = positions - (0.445 - q)
    kappa = model.curvature_per_m(q)
    free, bone = (x >= 0.0) & (x < 0.020 - 1e-6), (x > 0.020 + 1e-6) & (x <= 0.050)
    assert radii_of(kappa[free]) == {0.039} and radii_of(kappa[bone]) == {0.046}
    assert np.array_equal(model.in_bone(q)[free | bone], bone[free | bone])
    # an entry past the travel: the tip never reaches bone, not even a gauge on the tip
    late = drilling_model(phantom_entry_m=0.080, pitch_m=0.0005)    # gauge 890 at 0.445 m
    assert np.isclose(late.positions_m, 0.445, atol=1e-12).any()
    assert radii_of(late.curvature_per_m(q)) == {0.039} and not late.in_bone(q).any()


def test_noise_only_while_the_drill_spins():
    model = drilling_model(phantom_entry_m=0.020, vibration_ue=20.0, tissue_noise_ue=0.0)
    clean = model.clean_strain_ue(0.050)
    stopped, _ = model.measure(0.050, drill_rad_s=0.0, t_s=1.234)
    below, _ = model.measure(0.050, drill_rad_s=0.4, t_s=1.234)    # under the 0.5 rad/s
    assert np.array_equal(stopped, clean) and np.array_equal(below, clean)
    # vibration: one value along the whole rotating instrument (CT-SDR entry .. tip)
    t_s = 0.3
    spinning, _ = model.measure(0.050, drill_rad_s=SPIN, t_s=t_s)
    delta = spinning - clean
    instrument = (model.positions_m >= model.layout.lead_in_m) & (model.positions_m <= 0.445)
    np.testing.assert_allclose(delta[instrument], 20.0 * math.sin(SPIN * t_s), atol=1e-9)
    assert np.all(delta[~instrument] == 0.0)
    # the amplitude scales with the speed: half speed, half amplitude
    half, _ = model.measure(0.050, drill_rad_s=SPIN / 2, t_s=math.pi / SPIN)   # sin = 1
    np.testing.assert_allclose((half - clean)[instrument], 10.0, atol=1e-9)
    # tool-tissue noise: only on the gauges in bone
    tissue = drilling_model(phantom_entry_m=0.020, vibration_ue=0.0, tissue_noise_ue=10.0)
    deltas = np.array([tissue.measure(0.050, drill_rad_s=SPIN, t_s=t)[0] - clean
                       for t in np.arange(50) / 31.25])
    bone = tissue.in_bone(0.050)
    assert np.all(deltas[:, ~bone] == 0.0)
    assert 9.0 < deltas[:, bone].std() < 11.0
    # the drilling mode off: a spinning drill changes nothing
    free = build_model(ModelConfig(ideal=True, tube_radius_m=0.039))
    assert np.array_equal(free.measure(0.05, drill_rad_s=SPIN, t_s=0.3)[0],
                          free.clean_strain_ue(0.05))


def test_the_source_passes_the_drill_speed_to_the_model():
    model = drilling_model(tissue_noise_ue=0.0)
    speed = {'now': 0.0}
    source = ModelSource(model, channel=1, rate_hz=31.25, insertion_m=lambda t: 0.05,
                         drill_rad_s=lambda t: speed['now'])
    t_s = 0.25
    assert np.array_equal(source.frame(t_s).strain_ue, model.clean_strain_ue(0.05))
    speed['now'] = SPIN
    assert not np.array_equal(source.frame(t_s).strain_ue, model.clean_strain_ue(0.05))


def test_the_sensitivity_and_transition_effects_apply_on_the_drilled_path():
    """The paper's loose fit acts on the drilled path as on the free one: R46 reads R46/g."""
    model = build_model(ModelConfig(tube_radius_m=0.039, drilling=True, sensitivity=0.9,
                                    transition_m=0.010, noise_ue=0.0, null_probability=0.0))
    strain = model.clean_strain_ue(0.05)
    kappa = model.calibration.curvature_per_m(strain)
    x = model.positions_m - (0.445 - 0.05)
    middle = (x > 0.010) & (x < 0.040)              # clear of the two 10 mm ramps
    np.testing.assert_allclose(np.abs(kappa[middle]), 0.9 / 0.046, rtol=1e-9)
    ramp = np.abs(kappa[(x > -0.004) & (x < 0.004)])
    assert 0.0 < ramp.min() < ramp.max() < 0.9 / 0.046   # a ramp, not a step


@pytest.mark.parametrize('change, match', [
    ({'phantom_entry_m': -0.001}, 'phantom_entry_m = -0.001'),
    ({'phantom_entry_m': math.nan}, 'phantom_entry_m'),
    ({'drilled_radius_m': math.nan}, 'drilled_radius_m'),
    ({'vibration_ue': -1.0}, 'vibration_ue = -1.0'),
    ({'tissue_noise_ue': math.inf}, 'tissue_noise_ue'),
    ({'drill_spin_threshold_rad_s': -0.1}, 'drill_spin_threshold_rad_s'),
])
def test_bad_drilling_parameters_are_refused_with_their_name(change, match):
    cfg = dataclasses.replace(ModelConfig(tube_radius_m=0.039, drilling=True), **change)
    with pytest.raises(InterrogatorError, match=match):
        build_model(cfg)
    # refused while the mode is off too: a bad value never waits to be switched on
    with pytest.raises(InterrogatorError, match=match):
        _ = dataclasses.replace(cfg, drilling=False).drilling_mode
    with pytest.raises(InterrogatorError, match='drilled radius'):
        drilled_radius_from_text('Rx')
    with pytest.raises(InterrogatorError, match='drilled_radius_m'):
        Drilling(drilled_radius_m=0.0)


def test_the_command_line_mock_drills():
    import argparse

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(['--port', '0', '--tube', 'R39', '--ideal', '--drilling',
                              '--phantom-entry-m', '0.01', '--drill-rpm', '320'])
    mock = build_from_args(args)
    model = mock.source.model
    assert model.drilling.drilled_radius_m == 0.046 and model.drilling.entry_m == 0.01
    assert mock.source.drill_rad_s(0.0) == pytest.approx(SPIN)
    args = parser.parse_args(['--port', '0', '--drilling', '--drilled-radius', 'R60'])
    assert build_from_args(args).source.model.drilling.drilled_radius_m == pytest.approx(0.06)


def test_a_drilling_trial_evaluates_against_the_measured_radius(tmp_path: Path):
    """The paper's cycle (spin while inserting, stop, record) on the R39 tube in the drilling
    mode with an ideal sensor: against the measured R46 no error; against the plan R39 the
    arc-to-arc difference of R46 and R39 (4.69 mm at the tip at 50 mm)."""
    sensing = drilling_model(0.039, seed=3)
    bag = write_trial_bag(tmp_path / 'drill', radius_m=0.039, steps_m=STEPS_M, tube='R39',
                          sensing=sensing, drill_rad_s=SPIN)
    trial = load_trial(bag)
    drill = trial.joints.joint('ctsdr_drill', 'velocity')
    assert np.nanmax(drill) == pytest.approx(SPIN) and np.nanmin(drill) == 0.0
    measured = evaluate_trial(trial, EvaluationOptions(truth=parse_truth(['radius', 'R46'])))
    assert measured.truth == 'measured R46' and measured.tube == 'R39'
    assert [round(s.step.insertion_m, 6) for s in measured.steps] == list(STEPS_M)
    for step in measured.steps:
        assert step.frames >= 25
        assert step.tip_error_m < 1e-6 and step.shape_error_m < 1e-6
        assert step.tip_error_sd_m < 1e-9            # recorded with the drill stopped: clean
    planned = evaluate_trial(trial, EvaluationOptions())
    assert planned.truth == 'plan R39'
    for step in planned.steps:
        d = step.step.insertion_m
        tip, shape = expected_errors(0.039, 0.039 / 0.046, d, sensing.positions_m, 0.445 - d)
        assert step.tip_error_m == pytest.approx(tip, abs=2e-7)
        assert step.shape_error_m == pytest.approx(shape, abs=2e-7)
    assert round(planned.steps[-1].tip_error_m * 1e3, 2) == 4.69


def test_a_trial_recorded_while_spinning_is_noisy_but_unbiased(tmp_path: Path):
    """Recording with the drill spinning (not the paper's protocol): the spin noise reaches
    the reconstruction as a scatter between frames, centred on the drilled path."""
    sensing = drilling_model(0.039, seed=4)
    bag = write_trial_bag(tmp_path / 'spin', radius_m=0.039, steps_m=(0.050,), tube='R39',
                          sensing=sensing, drill_rad_s=SPIN, drill_at_rest=True)
    result = evaluate_trial(load_trial(bag),
                            EvaluationOptions(truth=parse_truth(['radius', 'R46'])))
    step, = result.steps
    assert 1e-5 < step.tip_error_sd_m < 1e-3        # 20 ue vibration + 10 ue tissue noise
    assert step.tip_error_m < 1e-3


# ------------------------------------------------------------------------ the node, over DDS

def _drilling_node(context, **params):
    from rclpy.parameter import Parameter

    from ctsdr_interrogator.mock_odisi_node import MockOdisiNode

    overrides = {'port': 0, 'ideal': True, 'decimals': -1, 'tube_radius_m': 0.039,
                 'drilling': True, 'diagnostics_period_s': 0.2, **params}
    return MockOdisiNode(context=context, parameter_overrides=[
        Parameter(k, value=v) for k, v in overrides.items()])


@pytest.mark.ros
def test_the_node_drills_with_the_drill_speed_from_joint_states(rclpy_context):
    """mock_odisi -> TCP -> odisi_node -> /strain, with a fake drive publishing the insertion
    and the drill speed: the drilled R46 at rest, a disturbed strain while spinning."""
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from sensor_msgs.msg import JointState

    from ctsdr_shape.calibration import paper_calibration
    from ctsdr_shape.strain_msg import msg_to_frame
    from ros_helpers import spin_until
    from test_interrogator_node import Probe, start_odisi_node

    executor = SingleThreadedExecutor(context=rclpy_context)
    mock_node = _drilling_node(rclpy_context)
    probe = Probe(rclpy_context)
    odisi = start_odisi_node(rclpy_context, mock_node.mock.port)
    driver = Node('fake_drive', context=rclpy_context)
    joints = driver.create_publisher(JointState, 'joint_states', 10)
    nodes = [mock_node, probe.node, odisi, driver]
    for node in nodes:
        executor.add_node(node)
    try:
        x = mock_node._model.positions_m - (0.445 - 0.050)
        deployed = (x >= -1e-9) & (x <= 0.050 + 1e-9)
        expected = paper_calibration().strain_ue(np.where(deployed, 1.0 / 0.046, 0.0))

        seen = [0]

        def latest(drill_rad_s: float):
            """Publish the drive's state; the newest strain frame if one came since."""
            joints.publish(JointState(name=['ctsdr_insertion', 'ctsdr_drill'],
                                      position=[0.050, 0.0], velocity=[0.0, drill_rad_s]))
            if len(probe.strain) == seen[0]:
                return None
            seen[0] = len(probe.strain)
            return msg_to_frame(probe.strain[-1][1])

        def clean() -> bool:
            frame = latest(0.0)
            return frame is not None and np.allclose(frame.strain_ue, expected, atol=1e-9)
        assert spin_until(executor, clean, 30.0), 'never the drilled R46 with the drill stopped'

        disturbed: list[float] = []

        def spinning() -> bool:
            frame = latest(SPIN)
            if frame is not None:
                disturbed.append(float(np.abs(frame.strain_ue - expected)[deployed].max()))
            return len(disturbed) >= 5 and min(disturbed[-3:]) > 1.0
        assert spin_until(executor, spinning, 30.0), disturbed
        assert max(disturbed) < 100.0          # 20 ue vibration + 10 ue SD tissue noise

        def diag_says_drilling() -> bool:
            values = {}
            for array in reversed(probe.diagnostics):
                for status in array.status:
                    if status.name.startswith('mock_odisi'):
                        values = {kv.key: kv.value for kv in status.values}
                        break
                if values:
                    break
            return values.get('drilling', '').startswith('on: drilled R46')
        assert spin_until(executor, diag_says_drilling, 10.0)
        # stopped again: the noise goes with the spin
        assert spin_until(executor, clean, 30.0)
    finally:
        executor.shutdown()
        for node in nodes:
            node.destroy_node()


@pytest.mark.ros
def test_the_node_validates_drilling_parameters_in_two_phases(rclpy_context):
    from rclpy.parameter import Parameter

    node = _drilling_node(rclpy_context, phantom_entry_m=0.010)
    try:
        assert node._model.drilling.entry_m == 0.010
        # one bad value refuses the whole batch, with its name, and changes nothing
        result = node.set_parameters_atomically([Parameter('phantom_entry_m', value=0.020),
                                                 Parameter('vibration_ue', value=-5.0)])
        assert not result.successful and 'vibration_ue = -5.0' in result.reason
        assert node.get_parameter('phantom_entry_m').value == 0.010
        assert node._model.drilling.entry_m == 0.010
        result = node.set_parameters_atomically([Parameter('drill_speed_rad_s',
                                                           value=math.nan)])
        assert not result.successful and 'drill_speed_rad_s' in result.reason
        # a good batch applies together
        result = node.set_parameters_atomically([Parameter('phantom_entry_m', value=0.020),
                                                 Parameter('drilled_radius_m', value=0.060)])
        assert result.successful
        assert node._model.drilling.entry_m == 0.020
        assert node._model.drilling.drilled_radius_m == 0.060
        # switched off at run time: free bending of the tube again
        assert node.set_parameters([Parameter('drilling', value=False)])[0].successful
        assert node._model.drilling is None
        kappa = node._model.curvature_per_m(0.050)
        assert radii_of(kappa) == {0.039}
        # and a bad value is refused while off too
        assert not node.set_parameters([Parameter('phantom_entry_m',
                                                  value=-1.0)])[0].successful
    finally:
        node.destroy_node()


@pytest.mark.ros
def test_a_bad_drilling_parameter_at_start_exits_non_zero_with_the_reason(ros_env):
    import subprocess
    import sys

    result = subprocess.run(
        [sys.executable, '-m', 'ctsdr_interrogator.mock_odisi_node', '--ros-args',
         '-p', 'port:=0', '-p', 'drilling:=true', '-p', 'phantom_entry_m:=-0.01'],
        env=ros_env, capture_output=True, text=True, timeout=60)
    assert result.returncode != 0
    assert 'phantom_entry_m = -0.01' in result.stderr + result.stdout
