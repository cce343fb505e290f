"""sim_stage itself: its loop sleeps unless the board has something to do, and as a process
it takes SIGUSR1 / SIGUSR2 at once and prints one line per change of the board's outputs.

The wake-up counts are the loop's own (`SimStage.wakeups`), not CPU time: a loop that went
back to ticking every millisecond shows 1000 a second whatever the machine's load, while the
bounds here are several times what the loop needs. The figures are printed (`-s`); the CPU
the process costs is in `test/bench_drive.py --cpu`.
"""
from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Iterator

import pytest

from ctsdr_drive import protocol as P
from ctsdr_drive.link import DriveLink
from ctsdr_drive.protocol import State
from ctsdr_drive.sim_stage import SimStage
from drive_backends import REPO_ROOT, wait_for


@pytest.fixture
def sim() -> Iterator[SimStage]:
    s = SimStage()
    try:
        yield s
    finally:
        s.close()


def wakeups_per_s(sim: SimStage, seconds: float) -> float:
    w0, t0 = sim.wakeups, time.monotonic()
    time.sleep(seconds)
    return (sim.wakeups - w0) / (time.monotonic() - t0)


def test_with_no_host_the_loop_sleeps(sim: SimStage) -> None:
    time.sleep(0.2)
    rate = wakeups_per_s(sim, 2.0)
    print(f'\nsim_stage with no host: {rate:.1f} wake-ups/s')
    assert rate < 5, f'{rate:.0f} wake-ups/s with nothing to do: the loop ticks'


def _drive_node_traffic(lk: DriveLink, stop: threading.Event) -> None:
    """What drive_node sends at rest: '?' at 50 Hz, HB at 10 Hz."""
    n = 0
    while not stop.wait(0.02):
        lk.send_oob(P.OOB_STATUS)
        n += 1
        if n % 5 == 0:
            lk.command('HB')


@pytest.fixture
def host(sim: SimStage) -> Iterator[DriveLink]:
    lk = DriveLink(sim.port, on_event=lambda _item: None)
    lk.open()
    lk.handshake()
    lk.command('ZERO')
    lk.command('WDT', 2000)         # the test's own pauses must not trip it on a loaded box
    stop = threading.Event()
    traffic = threading.Thread(target=_drive_node_traffic, args=(lk, stop), daemon=True)
    traffic.start()
    try:
        yield lk
    finally:
        stop.set()
        traffic.join(timeout=2.0)
        lk.close()


def test_at_rest_with_a_host_the_loop_wakes_for_its_bytes(sim: SimStage, host: DriveLink) -> None:
    """60 requests a second at rest (the drill on, so the watchdog is armed too): about one
    wake-up for each, not a tick."""
    host.command('DRILL', 320, 2000)
    assert wait_for(lambda: sim.outputs().drill_rpm > 300, 2.0)
    time.sleep(0.2)
    rate = wakeups_per_s(sim, 2.0)
    print(f'\nsim_stage at rest, drill on, HB 10 Hz + "?" 50 Hz: {rate:.1f} wake-ups/s')
    assert rate < 250, f'{rate:.0f} wake-ups/s for 60 requests a second: the loop ticks'
    assert host.last_status is not None and host.last_status.state is State.IDLE


def test_while_moving_the_loop_runs_at_its_busy_period(sim: SimStage, host: DriveLink) -> None:
    """A move at 2000 steps/s: the steps fall on the model's 1 ms grid, the loop runs every
    10 ms (BUSY_PERIOD_S) and for the host's bytes, not once per step or per tick."""
    steps_before = sim.physical.steps_emitted
    host.command('MOVR', 20000, 2000, 20000)
    assert wait_for(lambda: sim.physical.steps_emitted > steps_before + 400, 2.0)
    rate = wakeups_per_s(sim, 2.0)
    moved = sim.physical.steps_emitted - steps_before
    print(f'\nsim_stage moving at 2000 steps/s with HB 10 Hz + "?" 50 Hz: {rate:.1f} wake-ups/s')
    assert rate < 500, f'{rate:.0f} wake-ups/s while moving: the loop ticks'
    assert moved > 4000          # and it did move: about 2 s at 2000 steps/s
    host.command('STOP')


# --- the process -----------------------------------------------------------------------------------

class Process:
    """sim_stage as the bringup runs it; its stdout lines are collected by a thread."""

    def __init__(self, link: Path) -> None:
        self.popen = subprocess.Popen(
            [sys.executable, '-m', 'ctsdr_drive.sim_stage', '--link', str(link)], cwd=REPO_ROOT,
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, bufsize=1)
        self.lines: list[tuple[float, str]] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.popen.stdout is not None
        for line in self.popen.stdout:
            self.lines.append((time.time(), line.rstrip('\n')))

    def wait_line(self, pattern: str, timeout_s: float = 5.0, *, since: int = 0) -> tuple[float, str]:
        def found() -> tuple[float, str] | None:
            return next(((t, ln) for t, ln in self.lines[since:] if re.search(pattern, ln)), None)
        assert wait_for(lambda: found() is not None, timeout_s), \
            f'no line matching {pattern!r}: {[ln for _, ln in self.lines]}'
        hit = found()
        assert hit is not None
        return hit

    def close(self) -> int:
        if self.popen.poll() is None:
            self.popen.terminate()
        try:
            return self.popen.wait(timeout=10)
        finally:
            self._reader.join(timeout=2.0)


def test_the_process_prints_its_outputs_and_takes_the_link_signals(tmp_path: Path) -> None:
    link = tmp_path / 'ttySIM'
    proc = Process(link)
    try:
        _, first = proc.wait_line(r'.', 10.0)
        assert first == str(link)                                   # the port, before anything else
        proc.wait_line(r'^sim_stage: device t=\S+ drill_rpm=0 moving=0 state=ALARM alarm=NOT_HOMED$')
        lk = DriveLink(str(link), on_event=lambda _item: None)
        lk.open()
        lk.handshake()
        mark = len(proc.lines)
        lk.command('ZERO')
        proc.wait_line(r'device .* state=IDLE alarm=NONE$', since=mark)
        lk.command('WDT', 1000)
        lk.command('DRILL', 320, 2000)
        proc.wait_line(r'device .* drill_rpm=322 ', since=mark)       # duty 82 of 255
        # the link cut acts at once although the loop sleeps: the pty and its symlink go
        mark = len(proc.lines)
        t_signal = time.time()
        os.kill(proc.popen.pid, signal.SIGUSR1)
        t_cut, _ = proc.wait_line(r'^sim_stage: link cut t=', since=mark)
        assert not os.path.lexists(link)
        print(f'\nsim_stage: SIGUSR1 to "link cut" line {1e3 * (t_cut - t_signal):.1f} ms')
        assert t_cut - t_signal < 2.0
        # the board runs on: its own watchdog turns the drill off, one line for that change
        proc.wait_line(r'device .* drill_rpm=0 moving=0 state=ALARM alarm=COMM_WATCHDOG$', since=mark)
        lk.close()
        mark = len(proc.lines)
        os.kill(proc.popen.pid, signal.SIGUSR2)
        proc.wait_line(r'^sim_stage: link restored t=', since=mark)
        assert wait_for(lambda: os.path.lexists(link), 2.0)
        lk = DriveLink(str(link), on_event=lambda _item: None)
        lk.open()
        lk.handshake()                                              # no reboot: the same board
        lk.command('Q')
        assert lk.last_status is not None and lk.last_status.state is State.ALARM
        assert P.Flag.HOMED in lk.last_status.flags
        lk.close()
        outputs = [ln.split(' ', 3)[3] for _, ln in proc.lines if ln.startswith('sim_stage: device ')]
        assert all(a != b for a, b in zip(outputs, outputs[1:])), f'a line for no change: {outputs}'
    finally:
        code = proc.close()
    assert code == 0
    assert proc.popen.stderr is not None and proc.popen.stderr.read() == ''


@pytest.mark.parametrize('sigint', ['default', 'ignored'])
def test_sigint_ends_the_process_unless_its_parent_made_it_ignored(tmp_path: Path, sigint: str) -> None:
    """Ctrl-C ends it with 0, as SIGTERM does; a SIGINT the parent set to be ignored (a job
    started in the background) stays ignored, as for any Python program."""
    link = tmp_path / 'ttySIM'

    def ignore_sigint() -> None:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    popen = subprocess.Popen([sys.executable, '-m', 'ctsdr_drive.sim_stage', '--link', str(link)],
                             cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                             preexec_fn=ignore_sigint if sigint == 'ignored' else None)
    try:
        assert popen.stdout is not None and popen.stdout.readline().strip() == str(link)
        popen.send_signal(signal.SIGINT)
        if sigint == 'ignored':
            with pytest.raises(subprocess.TimeoutExpired):
                popen.wait(timeout=0.5)
            popen.terminate()
        assert popen.wait(timeout=10) == 0
        assert not os.path.lexists(link)
    finally:
        if popen.poll() is None:
            popen.kill()
            popen.wait()
        if popen.stdout is not None:
            popen.stdout.close()
