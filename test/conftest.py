"""Shared test fixtures: DDS isolation for every test that starts ROS nodes.

Each test gets its own ROS_DOMAIN_ID (from a per-run base, so concurrent runs
on one machine rarely meet) and discovery stays on localhost. Subprocess nodes
get the same isolation through `ros_env`.
"""
from __future__ import annotations

import itertools
import os
import sys
from pathlib import Path
from typing import Iterator

import pytest
from hypothesis import HealthCheck, settings

os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
os.environ.setdefault('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp')

REPO_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))

# Hypothesis on a loaded 2-core CI box: a single example can take longer than the default
# 200 ms deadline and data generation can trip too_slow, failing a test that found nothing.
# No deadline and no too_slow check for every test; a test that passes its own
# suppress_health_check list replaces this one, so such lists name too_slow as well.
settings.register_profile('ctsdr', deadline=None, suppress_health_check=[HealthCheck.too_slow])
settings.load_profile('ctsdr')

# Linux leaves domain ids 1..101 clear of the ephemeral port range. Each pytest-xdist
# worker counts through a range of its own (worker w of n: the w-th of n equal slices), so
# two tests running at once never share a domain. The first id of a worker's range (offset
# by the run's base, so concurrent runs rarely meet) is its process's ROS_DOMAIN_ID, for
# anything that reads the environment; next_domain_id() hands out the others.
_RUN_BASE = int(os.environ.get('ROS_DOMAIN_ID', str(os.getpid() % 100)))
_WORKERS = max(1, int(os.environ.get('PYTEST_XDIST_WORKER_COUNT', '1')))
_WORKER = int(os.environ.get('PYTEST_XDIST_WORKER', 'gw0')[2:] or 0)
_SLICE = 101 // _WORKERS
assert _SLICE >= 2, f'{_WORKERS} workers leave fewer than 2 domain ids each'
_FIRST = 1 + _WORKER * _SLICE
os.environ['ROS_DOMAIN_ID'] = str(_FIRST + _RUN_BASE % _SLICE)
_domain_counter = itertools.count(1)


def next_domain_id() -> int:
    return _FIRST + (_RUN_BASE + next(_domain_counter)) % _SLICE


@pytest.fixture
def ros_domain_id() -> int:
    return next_domain_id()


@pytest.fixture
def ros_env(ros_domain_id: int) -> dict[str, str]:
    """Environment for node subprocesses, isolated like the in-process context."""
    env = dict(os.environ)
    env['ROS_DOMAIN_ID'] = str(ros_domain_id)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env['PYTHONUNBUFFERED'] = '1'
    return env


@pytest.fixture
def rclpy_context(ros_domain_id: int) -> Iterator[object]:
    """A private rclpy Context on the test's own domain."""
    import rclpy
    from rclpy.context import Context

    context = Context()
    rclpy.init(context=context, domain_id=ros_domain_id)
    try:
        yield context
    finally:
        rclpy.try_shutdown(context=context)



# --- rclpy Futures whose exception nobody fetched ---------------------------------------------
# rclpy prints "The following exception was never retrieved: ..." from Future.__del__, at
# whatever moment the Future is collected (often interpreter exit), naming no test. Each such
# exception is recorded with the test that was running (or had just run) and listed in the
# terminal summary. No per-test cost: one attribute store per test, one gc.collect at the end.
_current_test = ['(before any test)']
_unretrieved: list[tuple[str, str]] = []


def _record_unretrieved_rclpy_exceptions() -> None:
    try:
        from rclpy.task import Future
    except ImportError:
        return
    original = Future.__del__

    def __del__(self) -> None:
        if self._exception is not None and not self._exception_fetched:
            _unretrieved.append((_current_test[0], repr(self._exception)))
            # a future freed at interpreter exit comes after the summary: name it here too,
            # right above rclpy's own line, which names no test
            try:
                print(f'[conftest] the next rclpy line comes from {_current_test[0]}',
                      file=sys.stderr)
            except (OSError, ValueError, AttributeError):   # stderr closed or gone at exit
                pass
        original(self)
    Future.__del__ = __del__


def pytest_configure(config: pytest.Config) -> None:
    _record_unretrieved_rclpy_exceptions()


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item: pytest.Item, nextitem: pytest.Item | None):
    _current_test[0] = item.nodeid
    yield
    _current_test[0] = f'after {item.nodeid}'


def pytest_terminal_summary(terminalreporter) -> None:
    import gc
    gc.collect()
    if _unretrieved:
        terminalreporter.section('rclpy exceptions never retrieved')
        for test, exc in _unretrieved:
            terminalreporter.write_line(f'{test}: {exc}')



# --- how many workers (setup.cfg: -n auto) --------------------------------------------------
# One more worker than cores when the box is idle: the suite's processes leave a 2-core box a
# quarter idle with two (433 s against 313 s with three, measured idle). On a box already
# busy with other work an extra worker only adds contention, and the rig's timing (the
# device watchdog, the supervisor's 0.1 s shape timeout) is what then suffers: there, two
# (one on a single core). Never more than three: the rigs' own processes fill the cores.
# The box's busy share over half a second decides, for the cores this process may use;
# PYTEST_XDIST_AUTO_NUM_WORKERS or -n N override it.
IDLE_WORKERS, BUSY_WORKERS = 3, 2
BUSY_ABOVE = 0.25               # other work using more than this share of the cores: busy
_workers_why: list[str] = []


def _usable_cpus() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def _busy_share(window_s: float = 0.5) -> float:
    """The share of the machine's CPU time in use over `window_s` (from /proc/stat)."""
    import time

    def sample() -> tuple[int, int]:
        with open('/proc/stat') as stat:
            fields = [int(v) for v in stat.readline().split()[1:]]
        idle = fields[3] + fields[4]          # idle + iowait
        return sum(fields[:8]) - idle, sum(fields[:8])
    busy0, total0 = sample()
    time.sleep(window_s)
    busy1, total1 = sample()
    return (busy1 - busy0) / max(1, total1 - total0)


@pytest.hookimpl(optionalhook=True)     # xdist absent or -p no:xdist: not called
def pytest_xdist_auto_num_workers(config: pytest.Config) -> int | None:
    forced = os.environ.get('PYTEST_XDIST_AUTO_NUM_WORKERS', '')
    if forced.strip().isdigit():
        _workers_why.append(f'{int(forced)} (PYTEST_XDIST_AUTO_NUM_WORKERS)')
        return int(forced)
    cpus = _usable_cpus()
    try:
        share = _busy_share()
    except (OSError, ValueError, IndexError):
        share = 0.0             # no /proc/stat: as on an idle box
    busy = share > BUSY_ABOVE
    workers = min(BUSY_WORKERS, cpus) if busy else min(IDLE_WORKERS, cpus + 1)
    _workers_why.append(f'{workers} (the machine {100 * share:.0f} % busy: '
                        f'{"busy, over" if busy else "idle, at most"} {100 * BUSY_ABOVE:.0f} %; '
                        f'{cpus} usable cores)')
    return workers


def pytest_report_header(config: pytest.Config) -> list[str]:
    return [f'xdist workers (-n auto): {why}' for why in _workers_why]


# --- order for the workers (pytest-xdist, --dist loadfile) --------------------------------------
# Files go to the workers in collection order, whole. The few that take most of the time are
# put first, so the workers end together instead of one finishing a long file alone at the
# end. Longest first, from the suite's --durations (seconds of one file on a loaded box); a
# file missing here runs after these, in its usual order.
HEAVY_FIRST = (
    'test_bag_recorder.py',         # ~85 s
    'test_drive_node.py',           # ~75
    'test_trial_faults.py',         # ~70
    'test_bench_quick.py',          # ~60 (ctsdr bench --quick)
    'test_demo.py',                 # ~60 (the main job)
    'test_tools_supervisor.py',     # ~60
    'test_drive_device.py',         # ~55
    'test_bag_trial.py',            # ~45
    'test_bag_recorder_start.py',   # ~40
    'test_drive_load.py',           # ~40
    'test_tools_bringup.py',        # ~35
    'test_bag_player.py',           # ~35
    'test_bag_core.py',             # ~30
    'test_bag_review.py',           # ~30
)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    rank = {name: i for i, name in enumerate(HEAVY_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))    # stable: keeps the rest
