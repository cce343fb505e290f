"""`ctsdr bench --trips`: the gap figures, a run's row and the summary from made-up bags,
the busy loops, and the options (no trial is run here: each takes 20-60 s)."""
from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import pytest

from ctsdr_tools import bench
from ctsdr_tools.bench_rig import TrialBag
from ctsdr_tools.bench_trips import (Gap, busy_loops, count_inside, gaps_over, largest_gap,
                                     markdown_trips, summarize, trip_run)

MS = 1_000_000


def test_largest_gap_is_the_longest_step_between_neighbours():
    assert largest_gap([0, 10, 35, 40]) == Gap(25, 10, 35)
    assert largest_gap([5, 5]) == Gap(0, 5, 5)
    assert largest_gap([7]) is None and largest_gap([]) is None


def test_gaps_over_a_limit_and_times_inside_a_gap():
    times = [0, 30, 60, 200, 230, 400]
    assert gaps_over(times, 100) == 2 and gaps_over(times, 170) == 0
    assert count_inside(times, 60, 200) == 0
    assert count_inside([50, 60, 100, 199, 200], 60, 200) == 2      # strictly inside


def _bag(*, shape_ms, strain_ms, complete=True, trips=(), abort_reason=None) -> TrialBag:
    return TrialBag(Path('b'), status='complete (8 snapshots)' if complete else 'ABORTED',
                    complete=complete, abort_reason=abort_reason, start_s=100.0, end_s=120.0,
                    trips=list(trips),
                    shape_log_ns=[int(100e9) + t * MS for t in shape_ms],
                    shape_stamp_ns=[int(100e9) + i * 32 * MS for i in range(len(shape_ms))],
                    strain_log_ns=[int(100e9) + t * MS for t in strain_ms],
                    strain_stamp_ns=[int(100e9) + i * 32 * MS for i in range(len(strain_ms))])


def test_a_late_shape_node_shows_as_strain_inside_the_shape_gap():
    """Shapes stop for 316 ms at 2.048 s while strain keeps arriving: 9 strain frames in
    the gap; the stamps have no gap (nothing missing upstream)."""
    shape = [i * 32 for i in range(65)] + [2048 + 316 + i * 32 for i in range(10)]
    strain = [i * 32 for i in range(85)]
    row = trip_run(2, 1, 0, _bag(shape_ms=shape, strain_ms=strain), shape_timeout_s=0.1,
                   load_average=3.5)
    assert row.completed and row.cause == ''
    assert row.shape_gap_ms == pytest.approx(316.0)
    assert row.shape_gap_at_s == pytest.approx(2.048)
    assert row.shape_stamp_gap_ms == pytest.approx(32.0)
    assert row.shape_gaps_over_timeout == 1
    assert row.strain_gap_ms == pytest.approx(32.0)
    assert row.strain_in_shape_gap == 9
    assert row.shapes == 75 and row.trial_s == pytest.approx(20.0) and row.load_average == 3.5


def test_the_cause_comes_from_the_trip_event_then_the_log_then_the_abort():
    trip = {'event': 'trip', 'cause': 'shape_timeout', 'detail': 'no shape for 0.142 s'}
    row = trip_run(0, 1, 3, _bag(shape_ms=[0, 32], strain_ms=[0, 32], complete=False,
                                 trips=[trip], abort_reason='sim_short_R117_r1: tripped'))
    assert not row.completed and (row.cause, row.detail) == ('shape_timeout', 'no shape for 0.142 s')
    log = ('[ERROR] [supervisor]: TRIPPED: strain_refused: 4 frames without a shape in 1 s; '
           'drill and stage stopped, reset with ~/reset\n')
    row = trip_run(0, 1, 3, _bag(shape_ms=[0], strain_ms=[], complete=False), supervisor_log=log)
    assert (row.cause, row.detail) == ('strain_refused', '4 frames without a shape in 1 s')
    assert math.isnan(row.shape_gap_ms) and row.strain_in_shape_gap == 0
    row = trip_run(0, 1, 1, _bag(shape_ms=[0], strain_ms=[], complete=False,
                                 abort_reason='drive in ALARM (COMM_WATCHDOG)'))
    assert (row.cause, row.detail) == ('aborted', 'drive in ALARM (COMM_WATCHDOG)')
    # a complete bag but a failed exit (the evaluation after it) is not a completed run
    assert not trip_run(0, 1, 1, _bag(shape_ms=[0, 1], strain_ms=[0])).completed


def test_the_summary_per_load_keeps_the_order_and_reads_max_and_median():
    rows = [trip_run(load, n, 0 if gap < 500 else 3,
                     _bag(shape_ms=[0, gap], strain_ms=[0, 40], complete=gap < 500),
                     load_average=float(load))
            for load, n, gap in ((2, 1, 100), (2, 2, 700), (2, 3, 120), (0, 1, 40))]
    two, zero = summarize(rows)
    assert (two.load, two.runs, two.completed) == (2, 3, 2)
    assert two.largest_shape_gap_ms == 700 and two.median_shape_gap_ms == 120
    assert two.largest_strain_gap_ms == 40 and two.load_average == 2.0
    assert (zero.load, zero.completed, zero.median_shape_gap_ms) == (0, 1, 40)
    from dataclasses import asdict
    text = markdown_trips({'date_utc': 'd', 'domain_id': '84', 'shape_timeout_s': 0.1,
                           'kept_in': None, 'runs': [asdict(r) for r in rows],
                           'summary': [s._asdict() for s in summarize(rows)]})
    assert '| 2 | 3/3 |' not in text and '| 2 | 2/3 | 700 | 120 | 40 | 2.0 |' in text
    assert '| 2 | 2 | aborted (exit 3) | ended early |' in text
    assert 'shape gaps > 100 ms' in text


def test_busy_loops_burn_cpu_and_end_by_pid():
    with busy_loops(2) as procs:
        time.sleep(0.3)
        assert len(procs) == 2 and all(p.poll() is None for p in procs)
    assert all(p.returncode is not None for p in procs)
    with busy_loops(0) as none:
        assert none == []


def _args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    bench.add_arguments(parser)
    return parser.parse_args(list(argv))


@pytest.mark.parametrize('argv, problem', [
    (['--rig'], None),
    (['--trips', '3', '--load', '0', '2', '4', '--keep', 'out/trips'], None),
    (['--rig', '--trips', '1', '--quick'], None),
    (['--load', '2'], '--load and --keep go with --trips N'),
    (['--keep', 'x'], '--load and --keep go with --trips N'),
    (['--trips', '-1'], '--trips -1: expected 1 or more'),
    (['--trips', '2', '--load', '-2'], '--load -2: expected 0 or more busy loops each'),
    (['--rig', '--soak', '10'], 'no --soak, --rt-priority or --repeat'),
    ([], None),
])
def test_rig_and_trips_options(argv, problem):
    error = bench.rig_options_error(_args(*argv))
    assert (error is None) if problem is None else (problem in error)


def test_a_bad_option_ends_the_bench_before_anything_runs(capsys):
    started = time.monotonic()
    assert bench.run(_args('--load', '3')) == 2
    assert time.monotonic() - started < 5.0
    assert '--load and --keep go with --trips N' in capsys.readouterr().err


@pytest.mark.parametrize('mode', [['--trips', '1'], ['--rig']])
def test_a_bad_parameter_file_ends_the_bench_before_anything_runs(mode, tmp_path, monkeypatch,
                                                                  capsys):
    """As bringup's exit 2: one line naming the file, no rig or trial started."""
    import shutil

    from conftest import REPO_ROOT
    for path in (REPO_ROOT / 'config').glob('*.yaml'):
        shutil.copy(path, tmp_path)
    (tmp_path / 'supervisor.yaml').write_text('supervisor: [\n')
    monkeypatch.setenv('CTSDR_CONFIG_DIR', str(tmp_path))
    started = time.monotonic()
    assert bench.run(_args(*mode)) == 2
    assert time.monotonic() - started < 5.0
    assert f'{tmp_path / "supervisor.yaml"}: not valid YAML' in capsys.readouterr().err
