"""`ctsdr bench --trips N [--load L ...]`: does the sim_short trial complete under load, and
how long do its shapes stall?

    ctsdr bench --trips 3 --load 0 2 4 [--keep DIR] [--json FILE]

For each load L (default 0), L busy loops (`sh -c 'while :; do :; done'`, started by the
bench and ended by their pids) run beside N trials in a row, each the README's
`ctsdr trial config/protocols/sim_short.yaml --yes --time-scale 5` with the shipped
settings (`--out` in a temporary folder, deleted after unless `--keep DIR`;
`--no-figures`). Per trial, from its output and its bag:

- completed or aborted, and the trip's cause and detail (the supervisor's `trip` event in
  the bag; without one, the trial's own abort reason);
- the largest gap between consecutive `/shape` messages by their log (receive) times, and
  by their header stamps (a gap in the stamps is frames missing upstream; one in the log
  times only is a late chain or recorder), where it fell in the trial, and the gaps longer
  than the supervisor's `shape_timeout_s`;
- the largest gap in `/strain` (log times and stamps) and how many strain frames the
  recorder received inside the largest shape gap (strain flowing while shapes did not:
  shape_node was late, not the interrogator).

Then per load: trials completed of N, the largest shape gap over all runs and the median
of the runs' largest.
"""
from __future__ import annotations

import math
import shutil
import statistics
import subprocess
import tempfile
import time
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Iterator, Mapping, NamedTuple, Sequence

from ctsdr_tools.bench_rig import (BenchRigError, Log, Sampler, TrialBag, read_trial_bag,
                                   rig_env, run_trial)

BUSY_LOOP = ['sh', '-c', 'while :; do :; done']


class Gap(NamedTuple):
    """The largest step between consecutive times."""

    length_ns: int
    after_ns: int           # the time before the gap
    before_ns: int          # the time after it


def largest_gap(times_ns: Sequence[int]) -> Gap | None:
    """The largest step between consecutive times (in the order given), or None for
    fewer than two."""
    best: Gap | None = None
    for a, b in zip(times_ns, times_ns[1:]):
        if best is None or b - a > best.length_ns:
            best = Gap(b - a, a, b)
    return best


def gaps_over(times_ns: Sequence[int], limit_ns: int) -> int:
    """How many consecutive steps are longer than `limit_ns`."""
    return sum(1 for a, b in zip(times_ns, times_ns[1:]) if b - a > limit_ns)


def count_inside(times_ns: Sequence[int], after_ns: int, before_ns: int) -> int:
    """Times strictly between `after_ns` and `before_ns`."""
    return sum(1 for t in times_ns if after_ns < t < before_ns)


@dataclass
class TripRun:
    """One trial of `--trips`: its outcome and its stalls (milliseconds, seconds)."""

    load: int
    run: int
    completed: bool
    exit_code: int
    status: str                   # the bag's trial events, one line
    cause: str                    # the trip's cause, or what aborted it ('' if completed)
    detail: str
    shape_gap_ms: float           # largest step of /shape log (receive) times
    shape_gap_at_s: float         # where it began, from trial_start
    shape_stamp_gap_ms: float     # largest step of /shape header stamps
    shape_gaps_over_timeout: int  # log-time steps longer than the supervisor's shape_timeout_s
    strain_gap_ms: float
    strain_stamp_gap_ms: float
    strain_in_shape_gap: int      # strain frames received inside the largest shape gap
    shapes: int
    trial_s: float                # trial_start to trial_end / abort
    load_average: float           # 1 min, mean over the run


def _ms(gap: Gap | None) -> float:
    return gap.length_ns / 1e6 if gap is not None else math.nan


def trip_run(load: int, run: int, exit_code: int, bag: TrialBag, *, printed_reason: str = '',
             supervisor_log: str = '', shape_timeout_s: float = 0.1,
             load_average: float = math.nan) -> TripRun:
    """A run's row from its bag (and, for the cause, what the trial printed and the
    supervisor's log when the bag has no trip event)."""
    cause = detail = ''
    if bag.trips:
        cause = str(bag.trips[0].get('cause', ''))
        detail = str(bag.trips[0].get('detail', ''))
    elif not bag.complete:
        tripped = [line for line in supervisor_log.splitlines() if 'TRIPPED: ' in line]
        if tripped:
            cause, _, detail = tripped[0].split('TRIPPED: ', 1)[1].partition(': ')
            detail = detail.split('; drill and stage stopped', 1)[0]
        else:
            cause = 'aborted' if bag.abort_reason else 'ended early'
            detail = bag.abort_reason or printed_reason or bag.status
    shape = largest_gap(bag.shape_log_ns)
    start_ns = int(bag.start_s * 1e9) if bag.start_s is not None else None
    return TripRun(
        load=load, run=run, completed=bag.complete and exit_code == 0, exit_code=exit_code,
        status=bag.status, cause=cause, detail=detail, shape_gap_ms=_ms(shape),
        shape_gap_at_s=((shape.after_ns - start_ns) / 1e9 if shape is not None
                        and start_ns is not None else math.nan),
        shape_stamp_gap_ms=_ms(largest_gap(bag.shape_stamp_ns)),
        shape_gaps_over_timeout=gaps_over(bag.shape_log_ns, int(shape_timeout_s * 1e9)),
        strain_gap_ms=_ms(largest_gap(bag.strain_log_ns)),
        strain_stamp_gap_ms=_ms(largest_gap(bag.strain_stamp_ns)),
        strain_in_shape_gap=(count_inside(bag.strain_log_ns, shape.after_ns, shape.before_ns)
                             if shape is not None else 0),
        shapes=len(bag.shape_log_ns),
        trial_s=(bag.end_s - bag.start_s if bag.start_s is not None and bag.end_s is not None
                 else math.nan),
        load_average=load_average)


class LoadSummary(NamedTuple):
    load: int
    runs: int
    completed: int
    largest_shape_gap_ms: float
    median_shape_gap_ms: float        # of the runs' largest
    largest_strain_gap_ms: float
    load_average: float               # mean over the runs


def _finite(values: Sequence[float]) -> list[float]:
    return [v for v in values if math.isfinite(v)]


def summarize(rows: Sequence[TripRun]) -> list[LoadSummary]:
    out = []
    for load in dict.fromkeys(r.load for r in rows):
        mine = [r for r in rows if r.load == load]
        shape = _finite([r.shape_gap_ms for r in mine])
        strain = _finite([r.strain_gap_ms for r in mine])
        loads = _finite([r.load_average for r in mine])
        out.append(LoadSummary(
            load, len(mine), sum(r.completed for r in mine),
            max(shape) if shape else math.nan,
            statistics.median(shape) if shape else math.nan,
            max(strain) if strain else math.nan,
            statistics.fmean(loads) if loads else math.nan))
    return out


@contextmanager
def busy_loops(count: int) -> Iterator[list[subprocess.Popen]]:
    """`count` shell busy loops for the duration; each ended by its pid."""
    procs: list[subprocess.Popen] = []
    try:
        for _ in range(count):
            procs.append(subprocess.Popen(BUSY_LOOP, stdin=subprocess.DEVNULL,
                                          stdout=subprocess.DEVNULL))
        yield procs
    finally:
        for proc in procs:
            proc.kill()
        for proc in procs:
            proc.wait()


def _shape_timeout_s() -> float:
    from ctsdr_tools.bench_skeleton import rig_parameters
    return float(rig_parameters().get('supervisor', 'shape_timeout_s', 0.1))


def measure_trips(runs: int, loads: Sequence[int], log: Log, *, keep: Path | None = None,
                  env: Mapping[str, str] | None = None) -> dict:
    """N trials at each load in turn; the rows and the summary as JSON-able data."""
    env = rig_env(env)
    timeout_s = _shape_timeout_s()
    rows: list[TripRun] = []
    tmp = None
    if keep is None:
        tmp = tempfile.mkdtemp(prefix='ctsdr-bench-trips-')
        folder = Path(tmp)
    else:
        folder = keep
        folder.mkdir(parents=True, exist_ok=True)
    try:
        for load in loads:
            with busy_loops(load):
                for n in range(1, runs + 1):
                    out = folder / f'load{load}-run{n}'
                    log(f'trips: load {load}, run {n} of {runs} ({out.name}) ...')
                    with Sampler(lambda: {}) as sampler:     # the load average
                        trial = run_trial(out, env)
                    if trial.bag is None:
                        raise BenchRigError(f'load {load}, run {n}: the trial wrote no bag '
                                            f'(exit {trial.code}):\n{trial.error_tail()}')
                    bag = read_trial_bag(trial.bag)
                    start = bag.start_s if bag.start_s is not None else trial.started_s
                    end = bag.end_s if bag.end_s is not None else trial.ended_s
                    try:
                        load_average = sampler.window(start, end).load_average
                    except BenchRigError:      # a trial that ended at once
                        load_average = math.nan
                    supervisor_log = out / 'logs' / 'supervisor.log'
                    row = trip_run(load, n, trial.code, bag, printed_reason=trial.abort_reason,
                                   supervisor_log=(supervisor_log.read_text(errors='replace')
                                                   if supervisor_log.exists() else ''),
                                   shape_timeout_s=timeout_s, load_average=load_average)
                    rows.append(row)
                    log(f'trips: {"completed" if row.completed else "ABORTED"}'
                        f'{f" ({row.cause}: {row.detail})" if row.cause else ""}; largest shape '
                        f'gap {row.shape_gap_ms:.0f} ms')
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    return {'date_utc': time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime()),
            'domain_id': env['ROS_DOMAIN_ID'], 'shape_timeout_s': timeout_s,
            'kept_in': str(keep) if keep is not None else None,
            'runs': [asdict(r) for r in rows], 'summary': [s._asdict() for s in summarize(rows)]}


def _f(x: float, digits: int = 0) -> str:
    return 'n/a' if not math.isfinite(x) else f'{x:.{digits}f}'


def markdown_trips(result: Mapping) -> str:
    timeout_ms = result['shape_timeout_s'] * 1e3
    out = [f'ctsdr bench --trips: {result["date_utc"]}, ROS_DOMAIN_ID {result["domain_id"]}',
           '', '### sim_short trials beside busy loops (ms; gaps over the whole bag)', '',
           '| load | run | outcome | trip cause | detail | largest shape gap (log / stamps) | '
           f'at s | shape gaps > {timeout_ms:.0f} ms | largest strain gap (log / stamps) | '
           'strain frames in the shape gap | trial s | load average |',
           '|---|---|---|---|---|---|---|---|---|---|---|---|']
    for r in result['runs']:
        outcome = 'completed' if r['completed'] else f'aborted (exit {r["exit_code"]})'
        detail = ' '.join(str(r['detail']).split()).replace('|', '/')
        out.append(f'| {r["load"]} | {r["run"]} | {outcome} | {r["cause"]} | {detail} | '
                   f'{_f(r["shape_gap_ms"])} / {_f(r["shape_stamp_gap_ms"])} | '
                   f'{_f(r["shape_gap_at_s"], 1)} | {r["shape_gaps_over_timeout"]} | '
                   f'{_f(r["strain_gap_ms"])} / {_f(r["strain_stamp_gap_ms"])} | '
                   f'{r["strain_in_shape_gap"]} | {_f(r["trial_s"], 1)} | '
                   f'{_f(r["load_average"], 1)} |')
    out += ['', '### Per load', '',
            '| busy loops | completed | largest shape gap ms | median of the runs\' largest ms | '
            'largest strain gap ms | load average |', '|---|---|---|---|---|---|']
    for s in result['summary']:
        out.append(f'| {s["load"]} | {s["completed"]}/{s["runs"]} | '
                   f'{_f(s["largest_shape_gap_ms"])} | {_f(s["median_shape_gap_ms"])} | '
                   f'{_f(s["largest_strain_gap_ms"])} | {_f(s["load_average"], 1)} |')
    if result.get('kept_in'):
        out += ['', f'Trial folders (bags, node logs) kept in {result["kept_in"]}.']
    return '\n'.join(out) + '\n'
