"""`ctsdr bench --rig`: what the whole sim rig costs in CPU, at rest and during a trial.

    ctsdr bench --rig [--quick] [--json FILE]

Three measurements, each beside the same graph's baseline measured in the same run:

- **at rest**: `ctsdr bringup sim --quiet` (nine processes), settled, then each process's
  CPU (utime + stime of /proc/<pid>/stat, its children excluded) over a window, as a share
  of one core; their total; the load average and the machine's busy share meanwhile.
- **during a trial**: `ctsdr trial config/protocols/sim_short.yaml --yes --time-scale 5`
  (the README's command, with `--out` in a temporary folder and `--no-figures`), its
  processes sampled from a thread every 0.25 s and cut at the trial's own `trial_start`
  and `trial_end` (or `abort`) events in its bag: from the first step to the last, the
  recorder recording; the trial runner's own process apart from the nodes' total.
- **baseline**: the skeletons of `ctsdr_tools.bench_skeleton` (bare rclpy nodes with each
  node's subscriptions, publishers, services and periodic jobs, publishing messages of the
  real sizes at the real rates), one process per node on the same DDS domain, at rest and
  in the trial's configuration, over the same windows. The ratio node / skeleton is the
  node's own work plus whatever its threads cost over stock rclpy.

The phases run one after the other (never two graphs at once: the skeletons use the real
topic names). Goals printed beside the totals: all nodes at rest at most 15 % of one
core, during the trial at most 40 %. On a machine shared with other jobs the figures are
indicative; the load average is printed with them.
"""
from __future__ import annotations

import json
import math
import os
import random
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Mapping, NamedTuple, Sequence

from ctsdr_tools.bench_skeleton import (NodeSkeleton, RigParameters, payload_bytes,
                                        published_rates, rig_parameters, rig_skeletons,
                                        runner_skeleton, to_json, trial_duty)

REST_GOAL = 0.15           # all nodes at rest, share of one core
TRIAL_GOAL = 0.40          # all nodes during the sim_short trial
TIME_SCALE = 5.0           # the README's sim_short command
TRIAL_ARGS = ('--yes', '--time-scale', f'{TIME_SCALE:g}')
SAMPLE_PERIOD_S = 0.25
READY_TIMEOUT_S = 120.0
RIG_UP = re.compile(r'all \d+ processes up')

Log = Callable[[str], None]


class BenchRigError(RuntimeError):
    """The rig, a trial or a skeleton did not run as the bench needs (the message says how)."""


# -- processes and their CPU (Linux /proc) -------------------------------------------------

def process_name(argv: Sequence[str]) -> str:
    """A rig process's name from its command line: the ROS node name (`__node:=NAME`), else
    the bringup name of its module (sim_stage), else the module or program."""
    from ctsdr_tools.bringup import profile_nodes
    for arg in argv:
        if arg.startswith('__node:='):
            return arg.split(':=', 1)[1]
    if '-m' in argv[:-1]:
        module = argv[list(argv).index('-m') + 1]
        for spec in profile_nodes('sim'):
            if spec.module == module:
                return spec.name
        return module
    return Path(argv[0]).name if argv else '?'


def _cmdline(pid: int) -> list[str]:
    try:
        raw = Path(f'/proc/{pid}/cmdline').read_bytes()
    except OSError:
        return []
    return [part.decode(errors='replace') for part in raw.split(b'\0') if part]


def children(pid: int) -> dict[int, str]:
    """The live child processes of `pid`, named by `process_name`."""
    out = {}
    for entry in Path('/proc').iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / 'stat').read_text()
        except OSError:
            continue
        if int(stat.rsplit(')', 1)[1].split()[1]) == pid:
            argv = _cmdline(int(entry.name))
            if argv:
                out[int(entry.name)] = process_name(argv)
    return out


class ProcessTree:
    """`pid` and its children, named (`process_name`): a callable for `Sampler`. The
    children are listed again at most every `refresh_s` (a listing reads every
    /proc/<pid>/stat of the machine; a restarted node appears within that)."""

    def __init__(self, pid: int, name: str, refresh_s: float = 1.0) -> None:
        self.pid, self.name, self.refresh_s = pid, name, refresh_s
        self._listed_at = -math.inf
        self._children: dict[int, str] = {}

    def __call__(self) -> dict[int, str]:
        now = time.monotonic()
        if now - self._listed_at >= self.refresh_s:
            self._children, self._listed_at = children(self.pid), now
        return {self.pid: self.name, **self._children}


def _cpu_s(pid: int) -> float | None:
    from ctsdr_tools.bench_chain import cpu_s
    try:
        return cpu_s(pid)
    except (OSError, IndexError, ValueError):
        return None                  # gone between the listing and the read


def _machine_jiffies() -> tuple[int, int]:
    """(busy, total) jiffies of all cores: total minus idle and iowait is busy."""
    fields = [int(x) for x in Path('/proc/stat').read_text().split('\n', 1)[0].split()[1:]]
    total = sum(fields[:8])
    return total - fields[3] - fields[4], total


class Sample(NamedTuple):
    time_s: float                 # wall clock (the trial's events are in it)
    cpu_s: dict[int, float]       # pid -> utime + stime so far
    names: dict[int, str]
    load1: float                  # /proc/loadavg, 1 min
    busy_jiffies: int
    total_jiffies: int


class Window(NamedTuple):
    """CPU of named processes over [start_s, end_s]."""

    start_s: float
    end_s: float
    cpu_s: dict[str, float]       # name -> CPU seconds in the window (all its pids)
    load_average: float           # mean 1-min load average of the samples in the window
    machine_busy: float           # share of all cores busy (anything on the machine)

    @property
    def seconds(self) -> float:
        return self.end_s - self.start_s

    def share(self, name: str) -> float:
        """CPU of `name` as a share of one core (NaN when it did not run)."""
        if name not in self.cpu_s or not self.seconds > 0:
            return math.nan
        return self.cpu_s[name] / self.seconds


def _at(points: list[tuple[float, float]], t: float) -> float:
    """Linear interpolation in (time, value) points, clamped to the first and last."""
    if t <= points[0][0]:
        return points[0][1]
    for (t0, v0), (t1, v1) in zip(points, points[1:]):
        if t <= t1:
            return v0 + (v1 - v0) * (t - t0) / (t1 - t0) if t1 > t0 else v1
    return points[-1][1]


def window_of(samples: Sequence[Sample], start_s: float, end_s: float) -> Window:
    """Each name's CPU between `start_s` and `end_s`, from periodic samples.

    A pid's CPU at the window's edges is interpolated between the samples around them. A
    pid first seen inside the window started there: all its CPU counts (a restart's cost
    is the rig's). One that ended inside counts up to its last sample."""
    if len(samples) < 2 or not end_s > start_s:
        raise BenchRigError(f'{len(samples)} samples for a window of '
                            f'{end_s - start_s:.2f} s: nothing to measure')
    series: dict[int, list[tuple[float, float]]] = {}
    names: dict[int, str] = {}
    for s in samples:
        for pid, so_far in s.cpu_s.items():
            series.setdefault(pid, []).append((s.time_s, so_far))
            names[pid] = s.names[pid]
    cpu: dict[str, float] = {}
    for pid, points in series.items():
        first_t = points[0][0]
        if points[-1][0] < start_s or first_t > end_s:
            continue
        before = _at(points, start_s) if first_t <= start_s else 0.0
        used = _at(points, end_s) - before
        cpu[names[pid]] = cpu.get(names[pid], 0.0) + max(0.0, used)
    inside = [s for s in samples if start_s <= s.time_s <= end_s] or list(samples)
    busy = [(s.time_s, float(s.busy_jiffies)) for s in samples]
    total = [(s.time_s, float(s.total_jiffies)) for s in samples]
    d_total = _at(total, end_s) - _at(total, start_s)
    machine = (_at(busy, end_s) - _at(busy, start_s)) / d_total if d_total > 0 else math.nan
    return Window(start_s, end_s, cpu, sum(s.load1 for s in inside) / len(inside), machine)


class Sampler:
    """Samples the CPU of the processes `pids()` names, from a thread, every `period_s`."""

    def __init__(self, pids: Callable[[], Mapping[int, str]],
                 period_s: float = SAMPLE_PERIOD_S) -> None:
        self._pids = pids
        self.period_s = period_s
        self.samples: list[Sample] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name='bench-sampler', daemon=True)

    def sample(self) -> None:
        names = dict(self._pids())
        cpu = {}
        for pid in list(names):
            value = _cpu_s(pid)
            if value is not None:
                cpu[pid] = value
        busy, total = _machine_jiffies()
        load1 = float(Path('/proc/loadavg').read_text().split()[0])
        self.samples.append(Sample(time.time(), cpu, {p: names[p] for p in cpu}, load1,
                                   busy, total))

    def _run(self) -> None:
        while not self._stop.is_set():
            self.sample()
            self._stop.wait(self.period_s)

    def __enter__(self) -> 'Sampler':
        self._thread.start()
        return self

    def __exit__(self, *exc_info) -> None:
        self._stop.set()
        self._thread.join(5.0)
        self.sample()

    def window(self, start_s: float, end_s: float) -> Window:
        return window_of(self.samples, start_s, end_s)


# -- the environment, the rig and the trial -------------------------------------------------

def rig_env(base: Mapping[str, str] | None = None) -> dict[str, str]:
    """Local discovery only; the caller's ROS_DOMAIN_ID, else one of our own (children
    inherit it, so the rig, the trial and the skeletons share it and no other run)."""
    env = dict(os.environ if base is None else base)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env.setdefault('ROS_DOMAIN_ID', str(random.randint(1, 100)))
    env['PYTHONUNBUFFERED'] = '1'
    return env


class Line(NamedTuple):
    time_s: float
    text: str


def _read_lines(stream, into: list[Line], echo: Log | None) -> None:
    for text in iter(stream.readline, ''):
        into.append(Line(time.time(), text.rstrip('\n')))
        if echo is not None:
            echo(text.rstrip('\n'))
    stream.close()


def _stop(proc: subprocess.Popen, timeout_s: float = 30.0) -> int:
    """SIGINT (bringup's safe stop order), SIGKILL if it does not end in `timeout_s`."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return int(proc.returncode)


def cli(*args: str) -> list[str]:
    return [sys.executable, '-m', 'ctsdr_tools.cli', *args]


def measure_rest(env: Mapping[str, str], workdir: Path, *, settle_s: float, window_s: float,
                 log: Log) -> Window:
    """`ctsdr bringup sim --quiet`, settled, then its processes over `window_s`."""
    lines: list[Line] = []
    proc = subprocess.Popen(cli('bringup', 'sim', '--quiet', '--log-dir', str(workdir / 'rest-logs')),
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    threading.Thread(target=_read_lines, args=(proc.stdout, lines, None), daemon=True).start()
    try:
        deadline = time.monotonic() + READY_TIMEOUT_S
        while not any(RIG_UP.search(line.text) for line in lines):
            if proc.poll() is not None or time.monotonic() > deadline:
                tail = '\n'.join(line.text for line in lines[-15:])
                raise BenchRigError(f'ctsdr bringup sim did not come up (exit {proc.poll()}):\n{tail}')
            time.sleep(0.1)
        log(f'rig up; settling {settle_s:g} s, then measuring {window_s:g} s')
        with Sampler(ProcessTree(proc.pid, 'ctsdr bringup')) as sampler:
            time.sleep(settle_s)
            start = time.time()
            time.sleep(window_s)
            end = time.time()
        return sampler.window(start, end)
    finally:
        _stop(proc)


def measure_skeletons(nodes: Sequence[NodeSkeleton], env: Mapping[str, str], workdir: Path,
                      *, settle_s: float, window_s: float, log: Log) -> Window:
    """One process per skeleton, all up, settled, then measured over `window_s`."""
    from ctsdr_tools.bench_skeleton import SKELETON_MODULE
    procs: dict[str, subprocess.Popen] = {}
    ready = {}
    folder = Path(tempfile.mkdtemp(prefix='skeletons-', dir=workdir))
    try:
        for spec in nodes:
            ready[spec.name] = folder / f'{spec.name}.ready'
            with open(folder / f'{spec.name}.log', 'wb') as out:
                procs[spec.name] = subprocess.Popen(
                    [sys.executable, '-m', SKELETON_MODULE, to_json(spec), str(ready[spec.name])],
                    env=env, stdout=out, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + READY_TIMEOUT_S
        while not all(path.exists() for path in ready.values()):
            dead = [n for n, p in procs.items() if p.poll() is not None]
            if dead or time.monotonic() > deadline:
                name = (dead or [n for n, path in ready.items() if not path.exists()])[0]
                tail = (folder / f'{name}.log').read_text(errors='replace')[-2000:]
                raise BenchRigError(f'skeleton {name} did not come up:\n{tail}')
            time.sleep(0.1)
        log(f'{len(procs)} skeletons up; settling {settle_s:g} s, then measuring {window_s:g} s')
        pids = {p.pid: name for name, p in procs.items()}
        with Sampler(lambda: pids) as sampler:
            time.sleep(settle_s)
            start = time.time()
            time.sleep(window_s)
            end = time.time()
        return sampler.window(start, end)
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


@dataclass
class TrialRun:
    """One `ctsdr trial` process: its exit, its output lines, its bag."""

    code: int
    lines: list[Line]
    out: Path
    started_s: float
    ended_s: float
    bag: Path | None = None

    @property
    def abort_reason(self) -> str:
        """What the trial printed as its abort (`ctsdr trial: aborted: ...`), or ''."""
        for line in self.lines:
            if ': aborted: ' in line.text:
                return line.text.split(': aborted: ', 1)[1]
        return ''

    def error_tail(self, lines: int = 8) -> str:
        return '\n'.join(line.text for line in self.lines[-lines:])


def trial_command(out: Path, extra: Sequence[str] = ()) -> list[str]:
    """The README's `ctsdr trial config/protocols/sim_short.yaml --yes --time-scale 5`,
    writing to `out`, without the figures (drawn after the trial, outside every window)."""
    return cli('trial', str(trial_protocol()), *TRIAL_ARGS, '--out', str(out), '--no-figures',
               *extra)


def trial_protocol() -> Path:
    from ctsdr_tools.bringup import config_dir
    return config_dir() / 'protocols' / 'sim_short.yaml'


def run_trial(out: Path, env: Mapping[str, str], *, log: Log | None = None,
              on_start: Callable[[subprocess.Popen], None] | None = None,
              timeout_s: float = 600.0) -> TrialRun:
    """Run the sim_short trial to its end (exit code kept, never raised)."""
    lines: list[Line] = []
    started = time.time()
    proc = subprocess.Popen(trial_command(out), env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    reader = threading.Thread(target=_read_lines, args=(proc.stdout, lines, log), daemon=True)
    reader.start()
    if on_start is not None:
        on_start(proc)
    try:
        proc.wait(timeout_s)
    except subprocess.TimeoutExpired:
        _stop(proc)
        lines.append(Line(time.time(), f'(the bench stopped the trial after {timeout_s:.0f} s)'))
    reader.join(5.0)
    bags = sorted(p for p in (out / 'bags').iterdir() if p.is_dir()) if (out / 'bags').is_dir() else []
    return TrialRun(int(proc.returncode), lines, out, started, time.time(),
                    bags[-1] if bags else None)


# -- what the trial's bag says --------------------------------------------------------------

class TopicStats(NamedTuple):
    messages: int
    bytes_total: int


@dataclass
class TrialBag:
    """The trial's own account (events) and the streams the gap figures need."""

    path: Path
    status: str = ''                          # ctsdr_bag.trial_events' one line
    complete: bool = False
    abort_reason: str | None = None           # the abort event's reason
    start_s: float | None = None              # trial_start's time (UNIX s)
    end_s: float | None = None                # trial_end's or abort's time
    trips: list[dict] = field(default_factory=list)   # supervisor/events 'trip' records
    shape_log_ns: list[int] = field(default_factory=list)
    shape_stamp_ns: list[int] = field(default_factory=list)
    strain_log_ns: list[int] = field(default_factory=list)
    strain_stamp_ns: list[int] = field(default_factory=list)
    in_window: dict[str, TopicStats] = field(default_factory=dict)   # topic -> in [start, end]
    topics: set[str] = field(default_factory=set)                    # recorded topics


def read_trial_bag(path: Path) -> TrialBag:
    """One pass over a trial bag (ctsdr_bag's reader): events, shapes, strain, topic sizes."""
    from ctsdr_bag.reading import header_stamp_ns, iter_messages, open_bag
    from ctsdr_bag.trial_events import parse_trial_events
    from ctsdr_bag.layout import read_metadata
    bag = TrialBag(path)
    events: list[str] = []
    per_topic: list[tuple[str, int, int]] = []        # (topic, log ns, bytes)
    with open_bag(path) as reader:
        bag.topics = {c.topic for c in reader.connections}
        for msg in iter_messages(reader, where=str(path)):
            per_topic.append((msg.topic, msg.log_time_ns, len(msg.data)))
            if msg.topic in ('/shape', '/strain'):
                stamp = header_stamp_ns(msg.data)
                if stamp is None:
                    continue
                logs, stamps = ((bag.shape_log_ns, bag.shape_stamp_ns) if msg.topic == '/shape'
                                else (bag.strain_log_ns, bag.strain_stamp_ns))
                logs.append(msg.log_time_ns)
                stamps.append(stamp)
            elif msg.topic in ('/trial_events', '/supervisor/events'):
                text = _string_data(msg.data)
                if msg.topic == '/trial_events':
                    events.append(text)
                else:
                    record = _json_object(text)
                    if record.get('event') == 'trip':
                        bag.trips.append(record)
    trial_id = read_metadata(path).custom_data.get('ctsdr.trial_id', '')
    parsed = parse_trial_events(events, trial_id)
    bag.status, bag.complete = parsed.status(), parsed.complete
    bag.abort_reason = parsed.abort_reason
    for text in events:
        record = _json_object(text)
        if trial_id and record.get('trial_id') not in (trial_id, None):
            continue
        if record.get('event') == 'trial_start':
            bag.start_s = float(record.get('time', math.nan))
        elif record.get('event') in ('trial_end', 'abort') and bag.start_s is not None:
            bag.end_s = float(record.get('time', math.nan))
    if bag.start_s is not None and bag.end_s is not None:
        lo, hi = int(bag.start_s * 1e9), int(bag.end_s * 1e9)
        for topic, log_ns, size in per_topic:
            if lo <= log_ns <= hi:
                count, total = bag.in_window.get(topic, TopicStats(0, 0))
                bag.in_window[topic] = TopicStats(count + 1, total + size)
    return bag


def _string_data(raw: bytes) -> str:
    from ctsdr_bag.reading import deserialize
    try:
        return str(deserialize(raw, 'std_msgs/msg/String').data)
    except Exception:  # noqa: BLE001 - a damaged record is skipped, as the evaluation does
        return ''


def _json_object(text: str) -> dict:
    try:
        value = json.loads(text)
    except ValueError:
        return {}
    return value if isinstance(value, dict) else {}


# -- the run --------------------------------------------------------------------------------

@dataclass(frozen=True)
class RigOptions:
    settle_s: float = 10.0
    window_s: float = 30.0

    @classmethod
    def quick(cls) -> 'RigOptions':
        return cls(settle_s=3.0, window_s=8.0)


def _shares(window: Window) -> dict[str, float]:
    return {name: cpu / window.seconds for name, cpu in window.cpu_s.items()}


def _window_json(window: Window) -> dict:
    return {'seconds': window.seconds, 'share': _shares(window),
            'load_average': window.load_average, 'machine_busy': window.machine_busy}


def measure_rig(options: RigOptions, log: Log, *, env: Mapping[str, str] | None = None,
                rig: RigParameters | None = None, trial: bool = True) -> dict:
    """Rest, its skeleton, then (with `trial`) the trial and its skeleton over the trial's
    window. Returns the JSON-able result `markdown_rig` prints."""
    env = rig_env(env)
    rig = rig or rig_parameters()
    result: dict = {'date_utc': time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime()),
                    'settle_s': options.settle_s, 'window_s': options.window_s,
                    'domain_id': env['ROS_DOMAIN_ID'], 'goals': {'rest': REST_GOAL,
                                                                 'trial': TRIAL_GOAL}}
    with tempfile.TemporaryDirectory(prefix='ctsdr-bench-rig-') as tmp:
        work = Path(tmp)
        log('at rest: ctsdr bringup sim ...')
        rest = measure_rest(env, work, settle_s=options.settle_s, window_s=options.window_s,
                            log=log)
        log('at rest: skeletons ...')
        rest_nodes = [*rig_skeletons(rig, 'rest'), runner_skeleton('rest')]
        rest_base = measure_skeletons(rest_nodes, env, work, settle_s=options.settle_s,
                                      window_s=options.window_s, log=log)
        result['rest'] = {'rig': _window_json(rest), 'baseline': _window_json(rest_base),
                          'runner': 'ctsdr bringup', 'runner_baseline': 'ctsdr_bringup'}
        if trial:
            result['trial'] = _trial_phase(env, work, rig, options, log)
    return result


TRIAL_ATTEMPTS = 3          # an aborted trial measures a fraction of one: try again


def _sampled_trial(out: Path, env: Mapping[str, str]) -> tuple[TrialRun, Sampler | None]:
    """One trial with its processes (the runner and its children) sampled throughout."""
    sampler: Sampler | None = None

    def started(proc: subprocess.Popen) -> None:
        nonlocal sampler
        sampler = Sampler(ProcessTree(proc.pid, 'trial runner'))
        sampler.__enter__()

    try:
        return run_trial(out, env, on_start=started), sampler
    finally:
        if sampler is not None:
            sampler.__exit__(None, None, None)


def _trial_phase(env: Mapping[str, str], work: Path, rig: RigParameters, options: RigOptions,
                 log: Log) -> dict:
    aborted: list[str] = []
    for attempt in range(1, TRIAL_ATTEMPTS + 1):
        log(f'trial: ctsdr trial config/protocols/sim_short.yaml {" ".join(TRIAL_ARGS)} '
            f'(attempt {attempt}) ...')
        run, sampler = _sampled_trial(work / f'trial-{attempt}', env)
        if run.bag is None:
            raise BenchRigError(f'the trial wrote no bag (exit {run.code}):\n{run.error_tail()}')
        bag = read_trial_bag(run.bag)
        if bag.start_s is None or bag.end_s is None or sampler is None:
            raise BenchRigError(f'{run.bag}: no trial_start and trial_end/abort events '
                                f'({bag.status}); exit {run.code}:\n{run.error_tail()}')
        window = sampler.window(bag.start_s, bag.end_s)
        if bag.complete or attempt == TRIAL_ATTEMPTS:
            break
        aborted.append(bag.status)
        log(f'trial: {bag.status}; once more')
    log(f'trial: {window.seconds:.1f} s from trial_start to its end ({bag.status}); '
        'skeletons for as long ...')
    from ctsdr_tools.trial import load_protocol
    duty = trial_duty(load_protocol(trial_protocol()), TIME_SCALE)
    trial_nodes = [*rig_skeletons(rig, 'trial', duty), runner_skeleton('trial')]
    baseline = measure_skeletons(trial_nodes, env, work, settle_s=options.settle_s,
                                 window_s=window.seconds, log=log)
    return {'rig': _window_json(window), 'baseline': _window_json(baseline),
            'runner': 'trial runner', 'runner_baseline': 'ctsdr_trial',
            'exit_code': run.code, 'status': bag.status, 'aborted_before': aborted,
            'spec_check': spec_check(trial_nodes, bag, window.seconds)}


def spec_check(nodes: Sequence[NodeSkeleton], bag: TrialBag, seconds: float) -> list[dict]:
    """Every topic the skeletons publish at a rate, or the bag holds in the trial window:
    rate and message size of each, so a spec that fell behind the nodes shows. `bag_hz`
    is None for a topic the recorder does not record."""
    rates = published_rates(list(nodes))
    weighted: dict[str, tuple[float, float]] = {}       # topic -> (sum rate x bytes, sum rate)
    for node in nodes:
        for pub in node.publishers:
            if pub.rate_hz > 0 or pub.once:
                weight = pub.rate_hz or 1e-9            # once-only: a plain mean among them
                nbytes = len(payload_bytes(pub.payload, pub.msg_type))
                total, rate = weighted.get(pub.topic, (0.0, 0.0))
                weighted[pub.topic] = (total + weight * nbytes, rate + weight)
    rows = []
    for topic in sorted(set(t for t, r in rates.items() if r > 0) | set(bag.in_window)):
        stats = bag.in_window.get(topic, TopicStats(0, 0))
        recorded = topic in bag.topics
        mean = weighted.get(topic)
        rows.append({'topic': topic, 'skeleton_hz': rates.get(topic, 0.0),
                     'bag_hz': stats.messages / seconds if recorded and seconds > 0 else None,
                     'skeleton_bytes': mean[0] / mean[1] if mean else None,
                     'bag_bytes': stats.bytes_total / stats.messages if stats.messages else None})
    return rows


# -- the tables -----------------------------------------------------------------------------

NO_ROS = {'sim_stage'}        # not a ROS node: no skeleton


def _pct(x: float | None, digits: int = 1) -> str:
    return 'n/a' if x is None or not math.isfinite(x) else f'{100 * x:.{digits}f} %'


def _ratio(a: float | None, b: float | None) -> str:
    if a is None or b is None or not (math.isfinite(a) and math.isfinite(b)) or b <= 0:
        return ''
    return f'{a / b:.1f}x'


def cpu_table(phase: Mapping, node_order: Iterable[str], goal: float) -> list[str]:
    """One phase's rows: each node beside its skeleton, the total against the goal, the
    runner's process apart."""
    rig, base = phase['rig']['share'], phase['baseline']['share']
    runner, runner_base = phase['runner'], phase['runner_baseline']
    nodes = [n for n in node_order if n in rig or n in base]
    nodes += sorted(n for n in rig if n not in nodes and n != runner)
    out = ['| process | rig | bare rclpy skeleton | rig / skeleton |', '|---|---|---|---|']
    for name in nodes:
        shown_base = '(no ROS node)' if name in NO_ROS else _pct(base.get(name))
        out.append(f'| {name} | {_pct(rig.get(name))} | {shown_base} | '
                   f'{_ratio(rig.get(name), base.get(name))} |')
    total = sum(rig.get(n, 0.0) for n in nodes)
    total_base = sum(base.get(n, 0.0) for n in nodes)
    verdict = 'met' if total <= goal else 'missed'
    out.append(f'| **all nodes** | **{_pct(total)}** | {_pct(total_base)} | '
               f'{_ratio(total, total_base)} |')
    out.append(f'| goal: all nodes <= {_pct(goal, 0)} of one core | {verdict} | | |')
    out.append(f'| {runner} (not in the total) | {_pct(rig.get(runner))} | '
               f'{_pct(base.get(runner_base))} | {_ratio(rig.get(runner), base.get(runner_base))} |')
    return out


def _load_line(phase: Mapping, cores: int | None) -> str:
    r, b = phase['rig'], phase['baseline']
    return (f'Load average (1 min, mean over the window) {r["load_average"]:.2f} during the rig, '
            f'{b["load_average"]:.2f} during the skeletons; the machine busy '
            f'{_pct(r["machine_busy"], 0)} and {_pct(b["machine_busy"], 0)} of its '
            f'{cores or "?"} cores.')


def markdown_rig(result: Mapping, node_order: Iterable[str] | None = None) -> str:
    """The `--rig` tables."""
    from ctsdr_tools.bringup import profile_nodes
    order = list(node_order or [spec.name for spec in profile_nodes('sim')])
    cores = os.cpu_count()
    rest = result['rest']
    out = [f'ctsdr bench --rig: {result["date_utc"]}, ROS_DOMAIN_ID {result["domain_id"]}', '',
           f'### CPU per node at rest (share of one core; {rest["rig"]["seconds"]:.0f} s after '
           f'{result["settle_s"]:g} s settled)', '', *cpu_table(rest, order, result['goals']['rest']),
           '', _load_line(rest, cores)]
    if 'trial' in result:
        trial = result['trial']
        out += ['', f'### CPU per node during the sim_short trial (share of one core; '
                f'{trial["rig"]["seconds"]:.1f} s from trial_start to the end: '
                f'{trial["status"]})', '', *cpu_table(trial, order, result['goals']['trial']),
                *([''] + [f'Aborted before this one (not measured): {"; ".join(trial["aborted_before"])}.']
                  if trial.get('aborted_before') else []),
                '', _load_line(trial, cores), '',
                '### The skeletons against the trial bag (in the trial window)', '',
                '| topic | skeleton Hz | bag Hz | skeleton bytes | bag bytes (mean) |',
                '|---|---|---|---|---|']
        for row in trial['spec_check']:
            sizes = ['' if row[key] is None else f'{row[key]:.0f}'
                     for key in ('skeleton_bytes', 'bag_bytes')]
            bag_hz = 'not recorded' if row['bag_hz'] is None else f'{row["bag_hz"]:.1f}'
            out.append(f'| {row["topic"]} | {row["skeleton_hz"]:.1f} | {bag_hz} | '
                       f'{sizes[0]} | {sizes[1]} |')
    return '\n'.join(out) + '\n'
