"""`ctsdr bench`: the suite's speed in one run, as a Markdown table (and JSON).

    ctsdr bench [--quick] [--json FILE] [--repeat N] [--soak MINUTES]
                [--rt-priority PRIO [--rt-load N]]
    ctsdr bench --rig [--quick] [--json FILE]        # the whole sim rig (ctsdr_tools.bench_rig)
    ctsdr bench --trips N [--load L ...] [--keep DIR]   # ctsdr_tools.bench_trips

Measures, on this machine, each figure next to a baseline measured in the same run
(absolute times on a shared machine are not stable; ratios are):

- per-stage costs at 70, 460 and 25,800 gauges (ctsdr_shape.bench, ctsdr_interrogator.bench):
  reconstruction (exact arcs vs the paper's forward-Euler loop), Path publishing (numpy CDR
  bytes vs one PoseStamped per pose), the JSON parse (orjson vs the stdlib json),
  decode_message (the simdjson fast path vs orjson) and the whole receive path (the fast
  path vs the stdlib json);
- end to end (ctsdr_tools.bench_chain): an independent ODiSI peer -> odisi_node -> shape_node
  -> a subscriber in another process, p50 / p99 / max, against the chain floor (the same
  processes and transports doing no processing), at 460 and 25,800 gauges, 31.25 Hz;
  `--repeat N` runs that comparison N times and reads the p99 goals on the median ratio;
- the highest rate at 460 gauges with no frame lost (250, 500, 1000 Hz);
- CPU per node (share of one core, /proc/<pid>/stat) at 31.25 Hz;
- the serial round trip of one framed command against sim_stage, and against the firmware
  under simavr when the AVR toolchain and simavr are installed;
- `--soak MINUTES`: 25,800 gauges at 31.25 Hz for that long with bag_recorder recording the
  run (its bag in a temporary folder, deleted after): drops, memory growth per node,
  p99 of the first and the last minute.

`--quick` (under a minute, small samples: the figures are rough) is the test suite's smoke
test; the full run takes about seven minutes.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ctsdr_tools.bench_chain import OdisiPeer, cpu_s, rss_bytes

POSES = 70                       # 45 mm deployed at 0.65 mm pitch, as in the issue
INSERTION_M = 0.045
CHAIN_GOALS = {460: 1.5, 25_800: 2.0}   # p99 end-to-end / p99 floor


@dataclass
class Phase:
    rate_hz: float
    seconds: float
    sent: int = 0
    achieved_hz: float = 0.0
    latencies_ms: list[float] = field(default_factory=list)
    stamps_ns: list[int] = field(default_factory=list)
    cpu_share: dict[str, float] = field(default_factory=dict)
    rss_start: dict[str, int] = field(default_factory=dict)
    rss_end: dict[str, int] = field(default_factory=dict)
    window_ns: tuple[int, int] = (0, 0)
    measurements_total: int = 0          # every measurement the peer sent in the run
    peer_late_ms: list[float] = field(default_factory=list)   # send time - scheduled time
    received_ns: list[int] = field(default_factory=list)

    def peer_late_p99_ms(self) -> float:
        """How late the bench's own peer sent: a chain cannot be faster than its input."""
        return float(np.percentile(self.peer_late_ms, 99)) if self.peer_late_ms else math.nan

    def longest_gap_ms(self) -> float:
        """The longest time between two shapes arriving: the chain's longest stall."""
        if len(self.received_ns) < 2:
            return math.nan
        return float(np.diff(np.sort(np.asarray(self.received_ns))).max() * 1e-6)

    def depth_needed(self) -> int:
        """Frames in flight when the chain was furthest behind (its largest latency x rate):
        the keep-last depth that rides that moment out. A stall alone undercounts it: a
        chain a little slower than the rate for a few seconds falls behind with no gap."""
        if not self.latencies_ms:
            return 0
        return math.ceil(max(self.latencies_ms) * 1e-3 * self.rate_hz)

    @property
    def received(self) -> int:
        return len(self.latencies_ms)

    @property
    def lost(self) -> int:
        return self.sent - self.received

    def percentiles(self) -> dict[str, float]:
        if not self.latencies_ms:
            return {'p50_ms': math.nan, 'p99_ms': math.nan, 'max_ms': math.nan}
        a = np.asarray(self.latencies_ms)
        return {'p50_ms': float(np.percentile(a, 50)), 'p99_ms': float(np.percentile(a, 99)),
                'max_ms': float(a.max())}


def _env() -> dict[str, str]:
    return dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
                ROS_DOMAIN_ID=str(random.randint(1, 100)))


def _commands(kind: str, port: int, gauges: int, rt_priority: int = 0) -> dict[str, list[str]]:
    # chrt -f: SCHED_FIFO for every thread of the node (rclpy executor, TCP reader, DDS)
    py = (['chrt', '-f', str(rt_priority)] if rt_priority else []) + [sys.executable, '-m']
    if kind == 'chain':
        return {
            'odisi_node': py + ['ctsdr_interrogator.odisi_node', '--ros-args',
                                '-p', f'port:={port}', '--log-level', 'warn'],
            'shape_node': py + ['ctsdr_shape.shape_node', '--ros-args',
                                '-p', 'insertion_source:=fixed',
                                '-p', f'fixed_insertion_m:={INSERTION_M}',
                                '--log-level', 'warn']}
    return {'floor_odisi': py + ['ctsdr_tools.bench_chain', 'floor-odisi', '--port', str(port),
                                 '--gauges', str(gauges)],
            'floor_shape': py + ['ctsdr_tools.bench_chain', 'floor-shape',
                                 '--poses', str(POSES)]}


def run_chain(kind: str, gauges: int, phases: list[Phase], *, warmup_s: float,
              rt_priority: int = 0, load: int = 0, record_dir: Path | None = None) -> list[Phase]:
    """One set of processes (`chain` or `floor`), then each phase streamed in turn.

    With `record_dir`, bag_recorder runs alongside with its default topics and writes its
    bag there (the soak: a trial is recorded while it runs).

    Latencies come from the subscriber's (stamp, receive time) pairs; a phase owns the
    frames whose send time falls inside it, so phases share processes without mixing.
    """
    env = _env()
    peer = OdisiPeer(gauges)
    procs: dict[str, subprocess.Popen] = {}
    with tempfile.TemporaryDirectory(prefix='ctsdr-bench-') as tmp:
        out = Path(tmp) / 'sub.json'
        try:
            procs['subscriber'] = subprocess.Popen(
                [sys.executable, '-m', 'ctsdr_tools.bench_chain', 'sub', '--topic', 'shape',
                 '--out', str(out)], env=env, stdout=subprocess.DEVNULL)
            commands = _commands(kind, peer.port, gauges, rt_priority)
            if record_dir is not None:
                commands['bag_recorder'] = [sys.executable, '-m', 'ctsdr_bag.recorder_node',
                                            '--ros-args', '-p', f'output_folder:={record_dir}',
                                            '-p', 'trial_id:=bench-soak',
                                            '--log-level', 'warn']
            for name, cmd in commands.items():
                procs[name] = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL)
            for i in range(load):       # busy loops competing for the cores
                procs[f'load{i}'] = subprocess.Popen(
                    [sys.executable, '-c', 'while True: pass'], stdout=subprocess.DEVNULL)
            if not peer.wait_connected(60.0):
                raise RuntimeError(f'{kind}: the relay never connected to the ODiSI peer')
            # stream until the first shape arrives (discovery, imports), then warm up
            deadline = time.monotonic() + 60.0
            while not out.with_suffix('.ready').exists():
                if time.monotonic() > deadline:
                    raise RuntimeError(f'{kind}: no shape reached the subscriber in 60 s')
                peer.stream(phases[0].rate_hz, 0.5)
            peer.stream(phases[0].rate_hz, warmup_s)
            nodes = [n for n in procs if n != 'subscriber' and not n.startswith('load')]
            for phase in phases:
                time.sleep(0.3)
                cpu0 = {n: cpu_s(procs[n].pid) for n in nodes}
                phase.rss_start = {n: rss_bytes(procs[n].pid) for n in nodes}
                first = len(peer.sent_ns)
                first_late = len(peer.late_ns)
                t0 = time.monotonic()
                phase.sent, phase.achieved_hz = peer.stream(phase.rate_hz, phase.seconds)
                phase.peer_late_ms = [t * 1e-6 for t in peer.late_ns[first_late:]]
                elapsed = time.monotonic() - t0
                phase.cpu_share = {n: (cpu_s(procs[n].pid) - cpu0[n]) / elapsed for n in nodes}
                phase.rss_end = {n: rss_bytes(procs[n].pid) for n in nodes}
                stamps = [t for t in peer.sent_ns[first:] if t is not None]   # None: metadata
                phase.window_ns = (stamps[0], stamps[-1]) if stamps else (0, 0)
            for i in range(load):
                procs[f'load{i}'].kill()
            time.sleep(1.0)          # in flight
            procs['subscriber'].send_signal(signal.SIGINT)
            procs['subscriber'].wait(30)
            rows = json.loads(out.read_text()) if out.exists() else []
        finally:
            for proc in procs.values():
                if proc.poll() is None:
                    proc.send_signal(signal.SIGINT)
            for proc in procs.values():
                try:
                    proc.wait(15)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
            peer.close()
    sent = peer.sent_ns
    for phase in phases:
        phase.measurements_total = sum(t is not None for t in sent)
    for stamp, received_ns in rows:
        if kind == 'floor':            # the relay stamped its n-th frame n
            stamp = sent[stamp] if stamp < len(sent) else None
            if stamp is None:
                continue               # a metadata frame relayed
        for phase in phases:
            if phase.window_ns[0] <= stamp <= phase.window_ns[1]:
                phase.latencies_ms.append((received_ns - stamp) * 1e-6)
                phase.stamps_ns.append(stamp)
                phase.received_ns.append(received_ns)
                break
    return phases


def serial_round_trip(count: int) -> list[dict]:
    """HB frame -> ok against sim_stage, and the firmware under simavr if it can run here."""
    from ctsdr_drive.device_model import Physical
    from ctsdr_drive.link import DriveLink
    from ctsdr_drive.sim_stage import SimStage

    def measure(port: str) -> list[float]:
        link = DriveLink(port, on_event=lambda e: None)
        link.open()
        try:
            link.handshake()
            out = []
            for _ in range(count):
                t0 = time.perf_counter()
                link.command('HB')
                out.append((time.perf_counter() - t0) * 1e3)
            return out
        finally:
            link.close()

    def row(name: str, times: list[float] | None, note: str = '') -> dict:
        if not times:
            return {'backend': name, 'median_ms': math.nan, 'p95_ms': math.nan,
                    'max_ms': math.nan, 'samples': 0, 'note': note}
        a = np.asarray(times)
        return {'backend': name, 'median_ms': float(np.median(a)),
                'p95_ms': float(np.percentile(a, 95)), 'max_ms': float(a.max()),
                'samples': len(times), 'note': note}

    sim = SimStage(physical=Physical(start_steps=2000))
    try:
        rows = [row('sim_stage (pty)', measure(sim.port))]
    finally:
        sim.close()
    # The sketch and its simavr harness, built as `ctsdr bringup sim --firmware` builds them
    # (ctsdr_tools.firmware_sim); skipped when the AVR toolchain or simavr is absent.
    from ctsdr_tools.firmware_sim import FirmwareBuildError, build_firmware, firmware_missing
    reason = firmware_missing()
    if reason:
        rows.append(row('firmware under simavr', None, f'skipped: {reason}'))
        return rows
    with tempfile.TemporaryDirectory(prefix='ctsdr-bench-fw-') as tmp:
        try:
            build = build_firmware(Path(tmp))
        except FirmwareBuildError as exc:
            rows.append(row('firmware under simavr', None,
                            f'skipped: {str(exc).splitlines()[0]}'))
            return rows
        port = str(Path(tmp) / 'ttyFIL')
        # the harness links the sketch's UART at `port`, prints 'pty NAME' and exits when
        # its stdin closes, so it never outlives the bench
        harness = subprocess.Popen(build.argv(port), stdin=subprocess.PIPE,
                                   stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        try:
            assert harness.stdout is not None
            line = harness.stdout.readline()
            while line and not line.startswith('pty '):   # simavr's own lines first
                line = harness.stdout.readline()
            if not line:
                rows.append(row('firmware under simavr', None,
                                'skipped: the simavr harness did not start'))
                return rows
            rows.append(row('firmware under simavr', measure(port),
                            'wall clock; simavr runs slower than real time'))
        finally:
            assert harness.stdin is not None
            harness.stdin.close()
            try:
                harness.wait(5)
            except subprocess.TimeoutExpired:
                harness.kill()
                harness.wait()
    return rows


# -- the run ---------------------------------------------------------------------------------

def _end_to_end_row(gauges: int, runs: list[tuple[Phase, Phase]]) -> dict:
    """One gauge count's end-to-end figures: the first run's in full, and with repeats the
    p99 and p50 ratio of every run (floor and chain measured back to back), their medians
    and ranges. The goal's verdict is read on the median: a 30 s phase holds 937 frames, so
    its p99 is the tenth-slowest frame, and one run moves it by 2x on a shared machine."""
    floor, mine = runs[0]
    stats = [(f.percentiles(), c.percentiles()) for f, c in runs]
    p99_ratios = [c['p99_ms'] / f['p99_ms'] for f, c in stats]
    p50_ratios = [c['p50_ms'] / f['p50_ms'] for f, c in stats]
    return {
        'gauges': gauges, 'rate_hz': 31.25, 'chain': stats[0][1], 'floor': stats[0][0],
        'chain_lost': mine.lost, 'floor_lost': floor.lost,
        'sent': mine.sent, 'goal_ratio': CHAIN_GOALS[gauges],
        'peer_late_p99_ms': {'chain': mine.peer_late_p99_ms(),
                             'floor': floor.peer_late_p99_ms()},
        'cpu_share': {**mine.cpu_share, **floor.cpu_share},
        'runs': [{'chain': cs, 'floor': fs, 'p99_ratio': r99, 'p50_ratio': r50,
                  'chain_lost': c.lost, 'floor_lost': f.lost}
                 for (f, c), (fs, cs), r99, r50 in zip(runs, stats, p99_ratios, p50_ratios)],
        'p99_ratio_median': float(np.median(p99_ratios)),
        'p99_ratio_range': [min(p99_ratios), max(p99_ratios)],
        'p50_ratio_median': float(np.median(p50_ratios))}


def measure_all(quick: bool, soak_minutes: float, log, rt_priority: int = 0,
                rt_load: int = 2, repeat: int = 1) -> dict:
    from ctsdr_interrogator import bench as ibench
    from ctsdr_shape import bench as sbench
    result: dict = {'date_utc': time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime()),
                    'machine': _machine(), 'quick': quick}
    log('per-stage costs ...')
    result['stages'] = sbench.measure(repeat=5 if quick else 50)
    result['receive'] = [ibench.measure(g, 1 if quick else 5, 5 if quick else 20)
                         for g in (70, 460, 25_800)]
    seconds = 3.0 if quick else 30.0
    rate_s = 2.0 if quick else 10.0
    rates = (250.0, 1000.0) if quick else (250.0, 500.0, 1000.0)
    runs: dict[int, list[tuple[Phase, Phase]]] = {460: [], 25_800: []}
    rate_phases: list[Phase] = []
    for n in range(repeat):
        for gauges in (460, 25_800):
            pair = []
            for kind in ('floor', 'chain'):
                log(f'end to end: {kind}, {gauges} gauges'
                    f'{f" (run {n + 1} of {repeat})" if repeat > 1 else ""} ...')
                phases = [Phase(31.25, seconds)]
                if gauges == 460 and kind == 'chain' and n == 0:
                    # issue 11's goal: 1000 Hz sustained for 60 s with no frame lost
                    phases += [Phase(r, 60.0 if r == 1000.0 and not quick else rate_s)
                               for r in rates]
                run_chain(kind, gauges, phases, warmup_s=2.0 if quick else 3.0)
                pair.append(phases[0])
                if len(phases) > 1:
                    rate_phases = phases[1:]
            runs[gauges].append((pair[0], pair[1]))
    result['end_to_end'] = [_end_to_end_row(g, runs[g]) for g in (460, 25_800)]
    result['rates'] = [{'gauges': 460, 'rate_hz': p.rate_hz, 'seconds': p.seconds,
                        'achieved_hz': p.achieved_hz, 'sent': p.sent, 'received': p.received,
                        'lost': p.lost, **p.percentiles(), 'cpu_share': p.cpu_share,
                        'peer_late_p99_ms': p.peer_late_p99_ms(),
                        'longest_gap_ms': p.longest_gap_ms(), 'depth_needed': p.depth_needed()}
                       for p in rate_phases]
    log('serial round trip ...')
    result['serial'] = serial_round_trip(50 if quick else 300)
    if rt_priority:
        log(f'real-time priority under load: {rt_load} busy loops ...')
        result['rt_effect'] = rt_effect(rt_priority, rt_load, 5.0 if quick else 20.0)
    if soak_minutes > 0:
        log(f'soak: {soak_minutes} min at 25,800 gauges, 31.25 Hz ...')
        result['soak'] = soak(soak_minutes)
    return result


def soak(minutes: float) -> dict:
    """25,800 gauges at 31.25 Hz for `minutes` with bag_recorder recording the run."""
    from ctsdr_bag.info import bag_info
    with tempfile.TemporaryDirectory(prefix='ctsdr-bench-soak-') as tmp:
        phase = run_chain('chain', 25_800, [Phase(31.25, minutes * 60.0)], warmup_s=3.0,
                          record_dir=Path(tmp))[0]
        bags = sorted(p for p in Path(tmp).iterdir() if p.is_dir())
        recorded: dict[str, int] = {}
        bag_mb = math.nan
        if bags:
            info = bag_info(bags[-1])
            recorded = {t.name: t.count for t in info.topics}
            bag_mb = sum(f.stat().st_size for f in bags[-1].rglob('*') if f.is_file()) / 1e6
    stamps = np.asarray(phase.stamps_ns)
    lat = np.asarray(phase.latencies_ms)
    start = phase.window_ns[0]
    minute = ((stamps - start) // 60_000_000_000).astype(int) if len(stamps) else stamps
    per_minute = [float(np.percentile(lat[minute == m], 99))
                  for m in range(int(minute.max()) + 1 if len(minute) else 0)
                  if np.any(minute == m)]
    return {'minutes': minutes, 'sent': phase.sent, 'lost': phase.lost,
            'p99_per_minute_ms': per_minute,
            'last_over_first_p99': per_minute[-1] / per_minute[0] if per_minute else math.nan,
            'rss_growth_mb': {n: (phase.rss_end[n] - phase.rss_start[n]) / 1e6
                              for n in phase.rss_end},
            # the recorder's bag: every strain measurement the peer sent (warm-up included)
            # should be in it once
            'measurements_sent_total': phase.measurements_total,
            'recorded': recorded, 'bag_mb': bag_mb,
            'peer_late_p99_ms': phase.peer_late_p99_ms(),
            'cpu_share': phase.cpu_share, **phase.percentiles()}


def rt_effect(priority: int, load: int, seconds: float) -> list[dict]:
    """460 gauges at 31.25 Hz with `load` busy loops: nodes at normal priority vs SCHED_FIFO."""
    rows = []
    for label, prio in (('SCHED_OTHER (default)', 0), (f'SCHED_FIFO {priority} (chrt -f)',
                                                       priority)):
        phase = run_chain('chain', 460, [Phase(31.25, seconds)], warmup_s=2.0,
                          rt_priority=prio, load=load)[0]
        rows.append({'policy': label, 'load': load, 'sent': phase.sent, 'lost': phase.lost,
                     **phase.percentiles()})
    return rows


def _machine() -> str:
    model = ''
    try:
        for line in Path('/proc/cpuinfo').read_text().splitlines():
            if line.startswith('model name'):
                model = line.split(':', 1)[1].strip()
                break
    except OSError:
        pass
    return f'{model or "unknown CPU"}, {os.cpu_count()} cores visible, Python ' \
           f'{sys.version.split()[0]}'


# -- the table -------------------------------------------------------------------------------

def _f(x: float, digits: int = 2) -> str:
    return 'n/a' if x is None or (isinstance(x, float) and math.isnan(x)) else f'{x:.{digits}f}'


def markdown(r: dict) -> str:
    from ctsdr_interrogator.bench import FAST_PATH
    out = [f'ctsdr bench{" --quick (rough figures)" if r["quick"] else ""}: {r["date_utc"]}, '
           f'{r["machine"]}', '', '### Per-stage costs (median / p95 ms, baseline in the same run)',
           '', '| gauges | stage | ours | ours ms | baseline | baseline ms | speed-up |',
           '|---|---|---|---|---|---|---|']
    rows = [(s['gauges'], s['stage'], s['ours'], s['ours_median_ms'], s['ours_p95_ms'],
             s['baseline'], s['baseline_median_ms'], s['baseline_p95_ms'])
            for s in r['stages']]
    for m in r['receive']:
        std, fast = m['json (stdlib)'], m['orjson']
        rows.append((m['gauges'], f'JSON parse ({m["message_bytes"] / 1024:.0f} KiB)', 'orjson',
                     fast['parse_median_ms'], fast['parse_p95_ms'], 'json (stdlib)',
                     std['parse_median_ms'], std['parse_p95_ms']))
        # odisi_node's default decoder (the fast path) against the orjson path it falls back to
        default, name = (m[FAST_PATH], FAST_PATH) if FAST_PATH in m else (fast, 'orjson')
        if FAST_PATH in m:
            rows.append((m['gauges'], 'decode_message (parse, checks, record)', name,
                         default['decode_median_ms'], default['decode_p95_ms'], 'orjson',
                         fast['decode_median_ms'], fast['decode_p95_ms']))
        rows.append((m['gauges'], 'receive path (frame, CRC, parse, PointCloud2)', name,
                     default['receive_median_ms'], default['receive_p95_ms'], 'json (stdlib)',
                     std['receive_median_ms'], std['receive_p95_ms']))
    for g, stage, ours, om, op, base, bm, bp in sorted(rows, key=lambda x: x[0]):
        out.append(f'| {g:,} | {stage} | {ours} | {_f(om, 3)} / {_f(op, 3)} | {base} | '
                   f'{_f(bm, 3)} / {_f(bp, 3)} | {_f(bm / om, 1)}x |')
    out += ['', '### End to end at 31.25 Hz: ODiSI peer -> odisi_node -> shape_node -> '
            'subscriber (ms)', '',
            '| gauges | chain p50 / p99 / max | chain floor p50 / p99 / max | p99 ratio | goal | '
            'frames sent / lost (chain, floor) | peer late p99 ms (chain, floor) |',
            '|---|---|---|---|---|---|---|']
    for e in r['end_to_end']:
        c, f = e['chain'], e['floor']
        ratio = e['p99_ratio_median']
        verdict = 'met' if ratio <= e['goal_ratio'] else 'missed'
        shown = _f(ratio) + 'x'
        if len(e['runs']) > 1:
            low, high = e['p99_ratio_range']
            shown = (f'median of {len(e["runs"])} runs {shown} ({_f(low)}x-{_f(high)}x; '
                     f'p50 ratio {_f(e["p50_ratio_median"])}x)')
        out.append(f'| {e["gauges"]:,} | {_f(c["p50_ms"])} / {_f(c["p99_ms"])} / '
                   f'{_f(c["max_ms"])} | {_f(f["p50_ms"])} / {_f(f["p99_ms"])} / '
                   f'{_f(f["max_ms"])} | {shown} | <= {e["goal_ratio"]}x ({verdict}) | '
                   f'{e["sent"]} / {e["chain_lost"]}, {e["floor_lost"]} | '
                   f'{_f(e["peer_late_p99_ms"]["chain"])}, '
                   f'{_f(e["peer_late_p99_ms"]["floor"])} |')
    if any(len(e['runs']) > 1 for e in r['end_to_end']):
        out += ['', '(p50 / p99 / max are the first run\'s; every run, floor and chain back '
                'to back:)', '', '| gauges | run | chain p50 / p99 | floor p50 / p99 | '
                'p50 ratio | p99 ratio |', '|---|---|---|---|---|---|']
        for e in r['end_to_end']:
            for i, run in enumerate(e['runs'], 1):
                c, f = run['chain'], run['floor']
                out.append(f'| {e["gauges"]:,} | {i} | {_f(c["p50_ms"])} / {_f(c["p99_ms"])} | '
                           f'{_f(f["p50_ms"])} / {_f(f["p99_ms"])} | {_f(run["p50_ratio"])}x | '
                           f'{_f(run["p99_ratio"])}x |')
    out += ['', '### CPU per node at 31.25 Hz (share of one core)', '',
            '| gauges | odisi_node | shape_node | floor: odisi relay | floor: shape relay | '
            'goal |', '|---|---|---|---|---|---|']
    for e in r['end_to_end']:
        cpu = e['cpu_share']
        goal = ('odisi_node < 25 %, shape_node < 10 %' if e['gauges'] == 25_800 else '')
        out.append(f'| {e["gauges"]:,} | {_f(100 * cpu["odisi_node"], 1)} % | '
                   f'{_f(100 * cpu["shape_node"], 1)} % | {_f(100 * cpu["floor_odisi"], 1)} % | '
                   f'{_f(100 * cpu["floor_shape"], 1)} % | {goal} |')
    out += ['', '### Sustained rate at 460 gauges (end to end, no frame may be lost)', '',
            '| rate asked | achieved | seconds | sent | received | lost | p50 / p99 ms | '
            'CPU odisi_node / shape_node | longest stall ms | depth it needs (max latency x rate) | '
            'peer late p99 ms |', '|---|---|---|---|---|---|---|---|---|---|---|']
    for p in r['rates']:
        out.append(f'| {p["rate_hz"]:.0f} Hz | {p["achieved_hz"]:.0f} Hz | {p["seconds"]:.0f} | '
                   f'{p["sent"]} | {p["received"]} | {p["lost"]} | {_f(p["p50_ms"])} / '
                   f'{_f(p["p99_ms"])} | {_f(100 * p["cpu_share"]["odisi_node"], 0)} % / '
                   f'{_f(100 * p["cpu_share"]["shape_node"], 0)} % | '
                   f'{_f(p["longest_gap_ms"], 1)} | {p["depth_needed"]} | '
                   f'{_f(p["peer_late_p99_ms"])} |')
    out += ['', '### Serial round trip (one HB frame -> ok, ms)', '',
            '| back end | median | p95 | max | samples | note |', '|---|---|---|---|---|---|']
    for s in r['serial']:
        out.append(f'| {s["backend"]} | {_f(s["median_ms"])} | {_f(s["p95_ms"])} | '
                   f'{_f(s["max_ms"])} | {s["samples"]} | {s["note"]} |')
    if 'rt_effect' in r:
        out += ['', f'### Real-time priority under load (460 gauges, 31.25 Hz, '
                f'{r["rt_effect"][0]["load"]} busy loops; ms)', '',
                '| node scheduling | p50 / p99 / max | sent / lost |', '|---|---|---|']
        for e in r['rt_effect']:
            out.append(f'| {e["policy"]} | {_f(e["p50_ms"])} / {_f(e["p99_ms"])} / '
                       f'{_f(e["max_ms"])} | {e["sent"]} / {e["lost"]} |')
    if 'soak' in r:
        s = r['soak']
        rss, cpu = s['rss_growth_mb'], s['cpu_share']
        nodes = [n for n in ('odisi_node', 'shape_node', 'bag_recorder') if n in rss]
        out += ['', f'### Soak: 25,800 gauges at 31.25 Hz for {s["minutes"]:g} min, '
                'bag_recorder on', '',
                '| sent | lost | p50 / p99 / max ms | p99 per minute ms | p99 last / first | '
                f'RSS growth MB ({" / ".join(nodes)}) | CPU ({" / ".join(nodes)}) | '
                'recorded strain / shape (of measurements sent) | bag MB | peer late p99 ms |',
                '|---|---|---|---|---|---|---|---|---|---|',
                f'| {s["sent"]} | {s["lost"]} | {_f(s["p50_ms"])} / {_f(s["p99_ms"])} / '
                f'{_f(s["max_ms"])} | {", ".join(_f(x, 1) for x in s["p99_per_minute_ms"])} | '
                f'{_f(s["last_over_first_p99"])}x | '
                f'{" / ".join(_f(rss[n], 1) for n in nodes)} | '
                f'{" / ".join(_f(100 * cpu[n], 1) + " %" for n in nodes)} | '
                f'{s["recorded"].get("/strain", 0)} / {s["recorded"].get("/shape", 0)} '
                f'({s["measurements_sent_total"]}) | {_f(s["bag_mb"], 0)} | '
                f'{_f(s["peer_late_p99_ms"])} |']
    return '\n'.join(out) + '\n'


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('--quick', action='store_true',
                        help='under a minute, small samples (the smoke test; rough figures)')
    parser.add_argument('--json', type=Path, metavar='FILE', help='also write the figures as JSON')
    parser.add_argument('--soak', type=float, default=0.0, metavar='MINUTES',
                        help='also run 25,800 gauges at 31.25 Hz for this long, bag_recorder on')
    parser.add_argument('--rt-priority', type=int, default=0, metavar='PRIO',
                        help='also run 460 gauges under load with the nodes at SCHED_FIFO PRIO '
                             '(chrt -f; needs root or an rtprio limit) against the default')
    parser.add_argument('--rt-load', type=int, default=2, metavar='N',
                        help='busy loops competing with the nodes in the --rt-priority run')
    parser.add_argument('--repeat', type=int, default=1, metavar='N',
                        help='run the 31.25 Hz end-to-end comparison N times (floor and chain '
                             'back to back each time); the p99 goals are read on the median '
                             '(5 recommended: one run\'s p99 ratio varies by 2x)')
    rig = parser.add_argument_group('the whole sim rig (instead of the measurements above)')
    rig.add_argument('--rig', action='store_true',
                     help='CPU per node of `ctsdr bringup sim` at rest and during the sim_short '
                          'trial, beside bare rclpy skeletons of the same graph (--quick: '
                          'shorter windows)')
    rig.add_argument('--trips', type=int, default=0, metavar='N',
                     help='run the sim_short trial N times per --load: completed or tripped, '
                          'the largest gaps between shapes and strain frames')
    rig.add_argument('--load', type=int, nargs='+', default=[0], metavar='L',
                     help='busy loops beside the --trips trials, one set of N trials per value '
                          '(default 0), e.g. --load 0 2 4')
    rig.add_argument('--keep', type=Path, metavar='DIR',
                     help='keep the --trips trial folders (bags, node logs) in DIR')


def rig_options_error(args: argparse.Namespace) -> str | None:
    """What is wrong with the --rig / --trips options, or None."""
    rig_mode = args.rig or args.trips
    if args.trips < 0:
        return f'--trips {args.trips}: expected 1 or more'
    if any(load < 0 for load in args.load):
        return f'--load {" ".join(map(str, args.load))}: expected 0 or more busy loops each'
    if not args.trips and (args.load != [0] or args.keep is not None):
        return '--load and --keep go with --trips N'
    if rig_mode and (args.soak or args.rt_priority or args.repeat != 1):
        return '--rig and --trips replace the chain measurements: no --soak, --rt-priority or --repeat'
    return None


def run_rig(args: argparse.Namespace, log) -> int:
    """`--rig` and/or `--trips`: the tables printed, the figures in --json."""
    from ctsdr_tools import bench_rig, bench_trips
    from ctsdr_tools.bringup import ConfigError
    result: dict = {}
    tables = []
    try:
        if args.rig:
            options = bench_rig.RigOptions.quick() if args.quick else bench_rig.RigOptions()
            result['rig'] = bench_rig.measure_rig(options, log)
            tables.append(bench_rig.markdown_rig(result['rig']))
        if args.trips:
            result['trips'] = bench_trips.measure_trips(args.trips, args.load, log, keep=args.keep)
            tables.append(bench_trips.markdown_trips(result['trips']))
    except bench_rig.BenchRigError as exc:
        log(f'ctsdr bench: {exc}')
        return 1
    except ConfigError as exc:        # a parameter file the skeletons read (as bringup's exit 2)
        log(f'ctsdr bench: {exc}')
        return 2
    print('\n'.join(tables), end='')
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=1))
    return 0


def run(args: argparse.Namespace) -> int:
    def log(text: str) -> None:
        print(text, file=sys.stderr, flush=True)

    problem = rig_options_error(args)
    if problem:
        log(f'ctsdr bench: {problem}')
        return 2
    if args.rig or args.trips:
        return run_rig(args, log)
    if args.rt_priority:
        # a refused chrt would end the nodes at once and the run minutes later, with nothing
        probe = subprocess.run(['chrt', '-f', str(args.rt_priority), 'true'],
                               capture_output=True, text=True)
        if probe.returncode != 0:
            reason = (probe.stderr.strip().splitlines() or ['refused'])[-1]
            log(f'ctsdr bench: --rt-priority {args.rt_priority}: chrt -f cannot run here '
                f'({reason}); allow real-time priority first (docs/benchmarks.md, '
                '"Real-time priority on a lab PC")')
            return 1
    if args.repeat < 1:
        log(f'ctsdr bench: --repeat {args.repeat}: expected 1 or more')
        return 2
    result = measure_all(args.quick, args.soak, log, args.rt_priority, args.rt_load,
                         args.repeat)
    print(markdown(result), end='')
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=1, allow_nan=False
                                        if _finite(result) else True))
    return 0


def _finite(obj) -> bool:
    if isinstance(obj, float):
        return math.isfinite(obj)
    if isinstance(obj, dict):
        return all(_finite(v) for v in obj.values())
    if isinstance(obj, (list, tuple)):
        return all(_finite(v) for v in obj)
    return True
