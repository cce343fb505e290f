"""`ctsdr evaluate` on bags that hold the trial runner's /trial_events.

The bags are what `ctsdr trial` records: strain, joint_states and /trial_events (JSON
std_msgs/String, the contract in ctsdr_tools/trial.py), written by
`evaluation_helpers.write_trial_bag`. Steps come from the snapshot windows, the truth of a
drilling trial from its trial_start, and an aborted trial is reported as aborted.
"""
from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from ctsdr_bag.evaluate import (STEP_SOURCE_EVENTS, STEP_SOURCE_RESTS, EvaluationOptions,
                                Truth, evaluate_trial)
from ctsdr_bag.trial_data import load_trial
from ctsdr_bag.trial_events import parse_trial_events
from ctsdr_bag.verbs.evaluate import main
from evaluation_helpers import (STRAIN_PERIOD_NS, T0_NS, expected_errors, model, rest_windows,
                                runner_events, write_trial_bag)

STEPS_M = (0.010, 0.030, 0.050)


def _frames_in(window: tuple[float, int, int]) -> int:
    """Strain frames (stamped T0 + 5 ms + k * period) with stamps inside [start, end]."""
    _, start, end = window
    k = np.arange(0, 10_000)
    stamps = T0_NS + 5_000_000 + k * STRAIN_PERIOD_NS
    return int(((stamps >= start) & (stamps <= end)).sum())


def test_snapshot_windows_are_the_steps(tmp_path: Path) -> None:
    # encoder noise of +-30 um: the stage never "rests" within the 20 um rest tolerance,
    # so without the events there is no step at all; the snapshots still give every one
    bag = write_trial_bag(tmp_path / 'bag', radius_m=0.039, sensitivity=0.9,
                          trial_events=runner_events(STEPS_M), joint_noise_m=3e-5)
    trial = load_trial(bag)
    assert evaluate_trial(trial, EvaluationOptions(use_events=False)).steps == []
    result = evaluate_trial(trial, EvaluationOptions())
    assert result.step_source == STEP_SOURCE_EVENTS
    assert result.status == 'complete (3 snapshots)' and not result.aborted
    windows = rest_windows(STEPS_M)
    assert [s.step.insertion_m for s in result.steps] == list(STEPS_M)
    positions = model(0.039).positions_m
    for step, window in zip(result.steps, windows):
        assert step.step.snapshot is not None and step.step.snapshot.arm_m == 0.015
        assert step.frames == _frames_in(window)          # exactly the window's frames
        d = step.step.insertion_m
        tip, shape = expected_errors(0.039, 0.9, d, positions, 0.445 - d)
        assert step.tip_error_m == pytest.approx(tip, abs=2e-5)   # 30 um of encoder noise
        assert step.shape_error_m == pytest.approx(shape, abs=2e-5)


def test_windows_select_by_stamp_or_log_time(tmp_path: Path) -> None:
    # an interrogator whose clock runs 100 s behind the PC: stamps miss every window, the
    # recorder's log times (the PC's clock) still fall inside; the report says so
    bag = write_trial_bag(tmp_path / 'bag', radius_m=0.039, trial_events=runner_events(STEPS_M),
                          stamp_offset_ns=-100 * 10**9)
    by_stamp = evaluate_trial(load_trial(bag), EvaluationOptions())
    assert by_stamp.steps == [] and any('3 snapshot windows hold no frame by stamp' in n
                                        for n in by_stamp.notes)
    by_log = evaluate_trial(load_trial(bag), EvaluationOptions(window_clock='log'))
    assert [s.frames for s in by_log.steps] == [_frames_in(w) for w in rest_windows(STEPS_M)]


def test_drilled_radius_from_trial_start_unless_truth_is_given(tmp_path: Path) -> None:
    # the drilled channel really has radius R / 0.9: against it, no error left
    drilled = 0.039 / 0.9
    bag = write_trial_bag(tmp_path / 'bag', radius_m=0.039, sensitivity=0.9,
                          trial_events=runner_events(STEPS_M, phantom='Sawbones',
                                                     drilled_radius_m=drilled))
    trial = load_trial(bag)
    auto = evaluate_trial(trial, EvaluationOptions())
    assert auto.truth == 'measured R43' and auto.truth_source.startswith('trial_start')
    assert max(s.tip_error_m for s in auto.steps) < 1e-6
    plan = evaluate_trial(trial, EvaluationOptions(truth=Truth('plan')))   # explicit wins
    assert plan.truth == 'plan R39' and plan.truth_source == '--truth'
    assert plan.steps[-1].tip_error_m > 1e-3
    # free bending (no phantom): the plan, even with a drilled radius in the protocol
    free = write_trial_bag(tmp_path / 'free', radius_m=0.039, sensitivity=0.9,
                           trial_events=runner_events(STEPS_M, drilled_radius_m=drilled))
    assert evaluate_trial(load_trial(free), EvaluationOptions()).truth == 'plan R39'
    # the straight tube in Sawbones: drilled_radius_m 0 is straight, the paper's R-inf row
    straight = write_trial_bag(tmp_path / 'straight', radius_m=float('inf'), tube='R-inf',
                               trial_events=runner_events(STEPS_M, tube='R-inf', radius_m=0.0,
                                                          phantom='Sawbones',
                                                          drilled_radius_m=0.0))
    result = evaluate_trial(load_trial(straight), EvaluationOptions())
    assert result.truth == 'measured R-inf' and result.plan_radius_m == float('inf')
    assert max(s.tip_error_m for s in result.steps) < 1e-6


def test_aborted_trial_is_reported_and_counted(tmp_path: Path, capsys) -> None:
    whole = write_trial_bag(tmp_path / 'whole', radius_m=0.039, trial_id='t-1',
                            trial_events=runner_events(STEPS_M, trial_id='t-1'))
    cut = write_trial_bag(tmp_path / 'cut', radius_m=0.039, trial_id='t-2',
                          trial_events=runner_events(STEPS_M, trial_id='t-2', abort_after=2))
    old = write_trial_bag(tmp_path / 'old', radius_m=0.039, trial_id='t-3')   # no events
    trials_csv = tmp_path / 'trials.csv'
    assert main([str(whole), str(cut), str(old), '--trials-csv', str(trials_csv)]) == 0
    captured = capsys.readouterr()
    out = captured.out
    # 10 and 30 mm: three trials, one aborted; 50 mm: the aborted trial never got there
    assert '| R39 | plan R39 | 10.0 | 10.0 | 3 (1 aborted) |' in out
    assert '| R39 | plan R39 | 50.0 | 50.0 | 2 |' in out
    assert f't-1 (whole): 3 steps from {STEP_SOURCE_EVENTS}; complete (3 snapshots)' in out
    assert (f't-2 (cut): 2 steps from {STEP_SOURCE_EVENTS}; ABORTED after 2 snapshots: '
            't-2: supervisor tripped (tip_deviation) at step 2') in out
    assert f't-3 (old): 3 steps from {STEP_SOURCE_RESTS}; no trial events' in out
    assert 'NOT COMPLETE: t-2' in out
    assert f'steps from {STEP_SOURCE_EVENTS}' in captured.err      # the progress lines
    with open(trials_csv) as handle:
        rows = list(csv.DictReader(handle))
    cut_rows = [r for r in rows if r['trial_id'] == 't-2']
    assert [r['snapshot_step'] for r in cut_rows] == ['0', '1']
    assert all(r['trial_status'].startswith('ABORTED') for r in cut_rows)
    assert {r['step_source'] for r in rows if r['trial_id'] == 't-3'} == {STEP_SOURCE_RESTS}


def test_events_of_another_trial_and_repeats_are_left_out() -> None:
    mine = runner_events(STEPS_M, trial_id='b')
    theirs = runner_events(STEPS_M[:1], trial_id='a', abort_after=0)
    texts = [json.dumps(e) for e in theirs + mine + mine[1:3]] + ['not json', '[1]']
    bad = dict(mine[1], seq=99, window_end_ns=mine[1]['window_start_ns'])   # empty window
    events = parse_trial_events(texts + [json.dumps(bad)], trial_id='b')
    assert len(events.snapshots) == 3 and events.complete and events.abort_reason is None
    assert events.other_trials == len(theirs) and events.malformed == 3
    # without custom_data: the last trial_start's trial
    assert parse_trial_events(texts).trial_id == 'b'
    assert 'INCOMPLETE' in parse_trial_events([json.dumps(e) for e in mine[:-1]]).status()


@pytest.mark.ros
def test_a_bag_recorded_by_bag_recorder_evaluates_per_snapshot(tmp_path: Path, ros_env,
                                                               rclpy_context) -> None:
    """Real DDS, real bag_recorder: a peer plays the stage, the interrogator and the trial
    runner (its event QoS and JSON), the recorder writes the bag, evaluate reads it back."""
    import time

    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState, PointCloud2
    from std_msgs.msg import String

    from bag_helpers import only_bag, start_recorder, stop, wait_for, wait_received
    from ctsdr_shape.strain import StrainFrame
    from ctsdr_shape.strain_msg import frame_to_msg

    node = rclpy.create_node('trial_peer', context=rclpy_context)
    executor = SingleThreadedExecutor(context=rclpy_context)
    executor.add_node(node)
    reliable = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
    events_qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                            durability=DurabilityPolicy.TRANSIENT_LOCAL)
    strain_pub = node.create_publisher(PointCloud2, 'strain', reliable)
    joint_pub = node.create_publisher(JointState, 'joint_states', reliable)
    events_pub = node.create_publisher(String, '/trial_events', events_qos)
    base = {'trial_id': 'rec-1', 'protocol': 'test', 'tube': 'R39', 'repeat': 1}
    seq = iter(range(1, 100))
    published = [0]     # messages on the recorded topics, to wait for the recorder to take

    def emit(kind: str, **fields) -> None:
        published[0] += 1
        events_pub.publish(String(data=json.dumps({'event': kind, 'seq': next(seq),
                                                   'time': time.time(), **base, **fields})))

    # before the recorder exists, as the runner does: transient local hands it over
    emit('trial_start', time_scale=1.0, phantom='', radius_m=0.039, drilled_radius_m=None)
    # only the peer's topics: the recorder's /diagnostics `received` then counts exactly
    # what the peer published (with the default topics it also counts its own reports)
    proc = start_recorder(ros_env, tmp_path / 'bags', log=tmp_path / 'recorder.log',
                          extra={'trial_id': 'rec-1', 'tube': 'R39',
                                 'topics': "['strain', 'joint_states', '/trial_events']"})
    sensing = model(0.039, sensitivity=0.9)
    sent_per_step = []
    try:
        assert wait_for(lambda: all(p.get_subscription_count() > 0
                                    for p in (strain_pub, joint_pub, events_pub)), 30.0,
                        spin=lambda t: executor.spin_once(timeout_sec=t)), \
            (tmp_path / 'recorder.log').read_text()
        time.sleep(0.5)                            # reliable matching on both sides
        for index, q in enumerate((0.0, 0.020, 0.040)):
            for _ in range(15):                     # the stage arrives and stands
                joint_pub.publish(JointState(name=['ctsdr_insertion'], position=[q],
                                             velocity=[0.0]))
                published[0] += 1
                time.sleep(0.02)
            start_ns = time.time_ns()
            frames = 0
            while time.time_ns() - start_ns < 400_000_000:  # record: 0.4 s at ~30 Hz
                joint_pub.publish(JointState(name=['ctsdr_insertion'], position=[q],
                                             velocity=[0.0]))
                strain, _ = sensing.measure(q)
                strain_pub.publish(frame_to_msg(StrainFrame.create(
                    stamp_ns=time.time_ns(), frame_id='ctsdr_fiber_ch1',
                    s_m=sensing.positions_m, strain_ue=strain)))
                published[0] += 2
                frames += 1
                time.sleep(0.03)
            end_ns = time.time_ns()
            sent_per_step.append(frames)
            emit('snapshot', step=index, phase='insert', actuator='stage' if q else 'arm',
                 arm_m=0.015, stage_m=q, window_start_ns=start_ns, window_end_ns=end_ns,
                 live={'tip_error_m': None, 'shape_error_m': None, 'frames': 0})
            executor.spin_once(timeout_sec=0.0)
        emit('trial_end', snapshots=3)
        # the recorder has taken all of it before SIGINT (which writes what it took): a
        # lagging one would otherwise miss the last frames or trial_end
        wait_received(node, executor, published[0])
    finally:
        assert stop(proc) == 0, (tmp_path / 'recorder.log').read_text()
        node.destroy_node()
    bag = only_bag(tmp_path / 'bags')
    result = evaluate_trial(load_trial(bag), EvaluationOptions())
    assert result.step_source == STEP_SOURCE_EVENTS, result.notes
    assert result.status == 'complete (3 snapshots)' and result.trial_id == 'rec-1'
    # the arm snapshot at stage 0 has nothing deployed; the two stage snapshots are the steps,
    # each with exactly the frames published inside its window
    assert [round(s.step.insertion_m, 3) for s in result.steps] == [0.020, 0.040]
    assert [s.frames for s in result.steps] == sent_per_step[1:]
    assert any('1 of 3 snapshots left out' in n for n in result.notes)
    positions = model(0.039).positions_m
    for step in result.steps:
        d = step.step.insertion_m
        tip, _ = expected_errors(0.039, 0.9, d, positions, 0.445 - d)
        assert step.tip_error_m == pytest.approx(tip, abs=1e-6)
