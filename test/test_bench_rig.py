"""`ctsdr bench --rig`: the CPU windows and the tables without a rig, then one short run of
the rest phase (rig and skeletons) as a smoke test.

No timing thresholds: the figures belong to the benchmark's output. What can fail here: a
window that counts CPU outside itself or misses a restarted process, a table whose total
or verdict is wrong, a rig node or a skeleton that measures nothing.
"""
from __future__ import annotations

import math
from pathlib import Path

import pytest

from ctsdr_tools import bench_rig
from ctsdr_tools.bench_rig import Sample, TopicStats, TrialBag, window_of
from ctsdr_tools.bench_skeleton import rig_parameters, rig_skeletons
from ctsdr_tools.bringup import profile_nodes


def test_process_names_come_from_the_command_line():
    assert bench_rig.process_name(['python', '-m', 'ctsdr_shape.shape_node', '--ros-args', '-r',
                                   '__node:=shape_node', '--params-file', 'x']) == 'shape_node'
    assert bench_rig.process_name(['python', '-m', 'ctsdr_drive.sim_stage', '--config',
                                   'c']) == 'sim_stage'
    assert bench_rig.process_name(['/v/bin/python', '-m', 'ctsdr_tools.cli']) == 'ctsdr_tools.cli'
    assert bench_rig.process_name(['/usr/bin/simavr']) == 'simavr'


def test_a_process_tree_names_the_process_and_its_children():
    import os
    import subprocess
    import sys
    child = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(30)', '--ros-args',
                              '-r', '__node:=some_node'])
    try:
        tree = bench_rig.ProcessTree(os.getpid(), 'the bench')
        named = tree()
        assert named[os.getpid()] == 'the bench' and named[child.pid] == 'some_node'
        sampler = bench_rig.Sampler(tree)
        sampler.sample()
        sampler.sample()
        assert set(sampler.samples[-1].cpu_s) >= {os.getpid(), child.pid}
    finally:
        child.kill()
        child.wait()


def _sample(t: float, cpu: dict[int, float], names: dict[int, str], busy: int = 0,
            total: int = 0, load: float = 1.0) -> Sample:
    return Sample(t, cpu, {p: names[p] for p in cpu}, load, busy, total)


NAMES = {1: 'odisi_node', 2: 'shape_node', 3: 'shape_node'}


def test_a_window_counts_only_its_own_cpu_interpolated_at_the_edges():
    samples = [_sample(0.0, {1: 0.0, 2: 1.0}, NAMES, 0, 0, 1.0),
               _sample(1.0, {1: 0.5, 2: 1.0}, NAMES, 100, 200, 2.0),
               _sample(2.0, {1: 1.0, 2: 1.2}, NAMES, 300, 400, 3.0)]
    w = window_of(samples, 0.5, 1.5)
    assert w.seconds == 1.0
    assert w.cpu_s['odisi_node'] == pytest.approx(0.5)
    assert w.cpu_s['shape_node'] == pytest.approx(0.1)     # 1.0 before the window: not its
    assert w.share('odisi_node') == pytest.approx(0.5)
    assert math.isnan(w.share('drive_node'))
    assert w.machine_busy == pytest.approx(0.75)            # (200 - 50) / (300 - 100)
    assert w.load_average == pytest.approx(2.0)             # the one sample inside


def test_a_restart_inside_the_window_adds_both_processes_under_one_name():
    """pid 2 dies at 1.0 s, pid 3 (same node) starts after: the window holds both, and all
    of the new process's CPU (its start-up is the rig's cost too)."""
    samples = [_sample(0.0, {2: 5.0}, NAMES), _sample(1.0, {2: 5.4}, NAMES),
               _sample(2.0, {3: 0.3}, NAMES), _sample(3.0, {3: 0.5}, NAMES)]
    w = window_of(samples, 0.0, 3.0)
    assert w.cpu_s['shape_node'] == pytest.approx(0.4 + 0.5)


def test_a_window_needs_samples():
    with pytest.raises(bench_rig.BenchRigError, match='nothing to measure'):
        window_of([_sample(0.0, {}, NAMES)], 0.0, 1.0)


def _phase(rig: dict[str, float], base: dict[str, float], runner: str) -> dict:
    window = {'seconds': 10.0, 'load_average': 1.5, 'machine_busy': 0.4}
    return {'rig': {**window, 'share': rig}, 'baseline': {**window, 'share': base},
            'runner': runner, 'runner_baseline': 'ctsdr_bringup'}


ORDER = [spec.name for spec in profile_nodes('sim')]


def test_the_total_is_the_nodes_and_the_runner_is_apart():
    rest = _phase({'sim_stage': 0.02, 'odisi_node': 0.05, 'shape_node': 0.06,
                   'ctsdr bringup': 0.5},
                  {'odisi_node': 0.025, 'shape_node': 0.03, 'ctsdr_bringup': 0.01},
                  'ctsdr bringup')
    lines = bench_rig.cpu_table(rest, ORDER, 0.15)
    assert '| sim_stage | 2.0 % | (no ROS node) |  |' in lines
    assert '| odisi_node | 5.0 % | 2.5 % | 2.0x |' in lines
    assert '| **all nodes** | **13.0 %** | 5.5 % | 2.4x |' in lines
    assert '| goal: all nodes <= 15 % of one core | met | | |' in lines
    assert '| ctsdr bringup (not in the total) | 50.0 % | 1.0 % | 50.0x |' in lines
    assert any('missed' in line for line in bench_rig.cpu_table(rest, ORDER, 0.10))
    names = [line.split(' | ')[0].lstrip('| ') for line in lines[2:5]]
    assert names == ['sim_stage', 'odisi_node', 'shape_node']      # start order


def test_the_markdown_has_both_phases_and_the_spec_check():
    rest = _phase({'odisi_node': 0.05}, {'odisi_node': 0.02}, 'ctsdr bringup')
    trial = {**_phase({'odisi_node': 0.1, 'trial runner': 0.2}, {'odisi_node': 0.05},
                      'trial runner'),
             'runner_baseline': 'ctsdr_trial', 'status': 'complete (8 snapshots)',
             'aborted_before': ['ABORTED after 0 snapshots: x'],
             'spec_check': [{'topic': '/strain', 'skeleton_hz': 31.25, 'bag_hz': 31.3,
                             'skeleton_bytes': 12125.0, 'bag_bytes': 12128.0},
                            {'topic': '/sim_arm/tool_state', 'skeleton_hz': 29.0, 'bag_hz': None,
                             'skeleton_bytes': 84.0, 'bag_bytes': None}]}
    text = bench_rig.markdown_rig({'date_utc': 'd', 'domain_id': '83', 'settle_s': 10.0,
                                   'goals': {'rest': 0.15, 'trial': 0.40}, 'rest': rest,
                                   'trial': trial})
    assert '### CPU per node at rest' in text and '### CPU per node during the sim_short' in text
    assert '| goal: all nodes <= 40 % of one core | met | | |' in text
    assert '| /strain | 31.2 | 31.3 | 12125 | 12128 |' in text
    assert '| /sim_arm/tool_state | 29.0 | not recorded | 84 |  |' in text
    assert 'Aborted before this one (not measured): ABORTED after 0 snapshots: x.' in text


def test_the_spec_check_lists_skeleton_and_bag_topics():
    nodes = rig_skeletons(rig_parameters(), 'trial')
    bag = TrialBag(Path('bag'), topics={'/strain', '/tare_not_published'},
                   in_window={'/strain': TopicStats(313, 313 * 12128),
                              '/tare_not_published': TopicStats(1, 10)})
    rows = {row['topic']: row for row in bench_rig.spec_check(nodes, bag, 10.0)}
    assert rows['/strain']['bag_hz'] == pytest.approx(31.3)
    assert rows['/strain']['bag_bytes'] == 12128
    assert rows['/shape']['bag_hz'] is None                  # not in this bag's topics
    assert rows['/tare_not_published']['skeleton_hz'] == 0.0
    # /diagnostics: one size for the topic, weighted by each publisher's rate
    assert rows['/diagnostics']['skeleton_hz'] == pytest.approx(7.0)


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.timeout(180)
def test_the_rest_phase_measures_every_node_and_every_skeleton(ros_env, capsys):
    """The rest phase end to end (the trial phase adds a 20-60 s trial): every process of
    `ctsdr bringup sim` and every skeleton has a figure, and the tables print."""
    result = bench_rig.measure_rig(bench_rig.RigOptions(settle_s=1.0, window_s=3.0),
                                   lambda text: None, env=ros_env, trial=False)
    rig, base = result['rest']['rig']['share'], result['rest']['baseline']['share']
    assert set(rig) == {*ORDER, 'ctsdr bringup'}
    assert set(base) == {*(n for n in ORDER if n != 'sim_stage'), 'ctsdr_bringup'}
    for share in (*rig.values(), *base.values()):
        assert math.isfinite(share) and share >= 0.0
    assert sum(rig.values()) > 0 and sum(base.values()) > 0
    assert result['domain_id'] == ros_env['ROS_DOMAIN_ID']
    text = bench_rig.markdown_rig(result)
    assert '| **all nodes** |' in text and '### CPU per node during' not in text
