"""`ctsdr bench --quick` as a smoke test: every row is there and every figure is a number.

No timing thresholds (a loaded 2-core CI box): the figures themselves belong to the
benchmark's output, not to pass/fail. What can fail here: a stage, the chain, the floor,
a rate phase or the serial link that measures nothing (NaN, zero, a missing row).
"""
from __future__ import annotations

import json
import math
import subprocess
import sys

import pytest

pytestmark = pytest.mark.timeout(240)


def _positive(x) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x) and x > 0


@pytest.fixture(scope='module')
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp('bench') / 'bench.json'
    proc = subprocess.run([sys.executable, '-m', 'ctsdr_tools.cli', 'bench', '--quick',
                           '--json', str(out)], capture_output=True, text=True, timeout=230)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc.stdout, json.loads(out.read_text())


def test_table_has_every_section_and_row(quick):
    table, _ = quick
    for heading in ('### Per-stage costs', '### End to end at 31.25 Hz', '### CPU per node',
                    '### Sustained rate at 460 gauges', '### Serial round trip'):
        assert heading in table
    for gauges in ('| 70 |', '| 460 |', '| 25,800 |'):
        rows = [line for line in table.splitlines() if line.startswith(gauges)]
        stages = {line.split('|')[2].strip().split(' (')[0] for line in rows}
        assert {'reconstruction', 'Path publish', 'JSON parse', 'receive path'} <= stages
    assert '| 250 Hz |' in table and '| 1000 Hz |' in table
    assert '| sim_stage (pty) |' in table and '| firmware under simavr |' in table


def test_figures_are_finite_and_positive(quick):
    _, r = quick
    assert len(r['stages']) == 6   # 3 sizes x (reconstruction, Path publish)
    for s in r['stages']:
        for key in ('ours_median_ms', 'ours_p95_ms', 'baseline_median_ms', 'baseline_p95_ms'):
            assert _positive(s[key]), (s, key)
    for m in r['receive']:
        for parser in ('json (stdlib)', 'orjson'):
            assert all(_positive(v) for v in m[parser].values()), m
    assert [e['gauges'] for e in r['end_to_end']] == [460, 25_800]
    for e in r['end_to_end']:
        for side in ('chain', 'floor'):
            assert all(_positive(v) for v in e[side].values()), e
        assert e['sent'] > 0
        assert set(e['cpu_share']) == {'odisi_node', 'shape_node', 'floor_odisi',
                                       'floor_shape'}
        assert all(_positive(v) for v in e['cpu_share'].values()), e
    for p in r['rates']:
        assert p['sent'] > 0 and p['received'] > 0 and _positive(p['achieved_hz']), p
        assert _positive(p['p99_ms']), p
    sim = r['serial'][0]
    assert sim['backend'].startswith('sim_stage') and _positive(sim['median_ms'])
    firmware = r['serial'][1]
    if not firmware['note'].startswith('skipped'):
        assert _positive(firmware['median_ms']), firmware


def test_serial_round_trip_uses_the_product_firmware_harness():
    """The bench builds the firmware through ctsdr_tools.firmware_sim, never test/ code."""
    code = ('import sys, json; from ctsdr_tools import bench; rows = bench.serial_round_trip(5); '
            'print(json.dumps([rows, "drive_backends" in sys.modules]))')
    proc = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                          timeout=200)
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows, imported_test_code = json.loads(proc.stdout.strip().splitlines()[-1])
    assert not imported_test_code
    from ctsdr_tools.firmware_sim import firmware_missing
    firmware = rows[1]
    if firmware_missing() is None:
        assert _positive(firmware['median_ms']), firmware
    else:
        assert firmware['note'].startswith('skipped'), firmware


def test_a_real_time_priority_chrt_refuses_ends_the_bench_at_once(capsys):
    """Before, a refused chrt ended the nodes at once and the bench minutes later with
    nothing printed; now it says so before measuring anything."""
    import argparse
    import time

    from ctsdr_tools import bench
    parser = argparse.ArgumentParser()
    bench.add_arguments(parser)
    args = parser.parse_args(['--quick', '--rt-priority', '1000'])   # SCHED_FIFO is 1..99
    started = time.monotonic()
    assert bench.run(args) == 1
    assert time.monotonic() - started < 10.0
    err = capsys.readouterr().err
    assert '--rt-priority 1000: chrt -f cannot run here' in err and 'per-stage' not in err


def _phase(p50_ms: float, p99_ms: float):
    from ctsdr_tools.bench import Phase
    # 100 frames: 98 at p50, two at p99 (numpy's p99 of that is the p99 value)
    phase = Phase(31.25, 3.0, sent=100)
    phase.latencies_ms = [p50_ms] * 98 + [p99_ms] * 2
    phase.cpu_share = dict.fromkeys(('odisi_node', 'shape_node', 'floor_odisi', 'floor_shape'),
                                    0.1)
    return phase


def test_repeated_runs_read_the_goal_on_the_median_ratio():
    """`--repeat N`: one run's p99 ratio varies by 2x here, so the verdict is the median's;
    the table shows every run. Ratios 1.2x, 3.0x, 1.4x: median 1.4x meets 460's 1.5x goal
    although the first run alone (1.2x) and the worst (3.0x) would each say otherwise."""
    from ctsdr_tools.bench import _end_to_end_row, markdown
    runs = [(_phase(1.0, 2.0), _phase(2.0, 2.4)), (_phase(1.0, 2.0), _phase(2.0, 6.0)),
            (_phase(1.0, 2.0), _phase(2.0, 2.8))]
    row = _end_to_end_row(460, runs)
    assert [round(r['p99_ratio'], 6) for r in row['runs']] == [1.2, 3.0, 1.4]
    assert math.isclose(row['p99_ratio_median'], 1.4)
    assert row['p99_ratio_range'] == [pytest.approx(1.2), pytest.approx(3.0)]
    assert math.isclose(row['p50_ratio_median'], 2.0)
    table = markdown({'quick': False, 'date_utc': 'd', 'machine': 'm', 'stages': [],
                      'receive': [], 'end_to_end': [row], 'rates': [], 'serial': []})
    line = next(x for x in table.splitlines() if x.startswith('| 460 | 2.00 / 2.40'))
    assert 'median of 3 runs 1.40x (1.20x-3.00x; p50 ratio 2.00x)' in line
    assert '<= 1.5x (met)' in line
    assert '| 460 | 2 | 2.00 / 6.00 | 1.00 / 2.00 | 2.00x | 3.00x |' in table
    single = _end_to_end_row(460, runs[1:2])
    table = markdown({'quick': False, 'date_utc': 'd', 'machine': 'm', 'stages': [],
                      'receive': [], 'end_to_end': [single], 'rates': [], 'serial': []})
    assert '| 3.00x | <= 1.5x (missed) |' in table and 'median of' not in table


def test_repeat_must_be_positive():
    proc = subprocess.run([sys.executable, '-m', 'ctsdr_tools.cli', 'bench', '--repeat', '0'],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and '--repeat 0: expected 1 or more' in proc.stderr
