"""sim_stage: a simulated drive Arduino behind a real pseudo-terminal.

The drive node opens the pty exactly as it would open /dev/ttyUSB0. The device
behaviour is `device_model.DeviceModel` (the firmware's rules in Python), run in
real time by one thread; faults are injected on demand: unplug (the pty closes),
a cut data link (the pty closes, the board keeps running), garbage bytes, dropped or
delayed replies, a spontaneous reset. Runnable without ROS::

    sim_stage [--link /tmp/ctsdr-stage]   # prints the port path, serves until Ctrl-C

The thread sleeps until there is something to do: bytes from the host, the model's next
event (`DeviceModel.next_event_s`: the comm watchdog's deadline, an owed status line, a
pin that changed), a delayed reply falling due, or a call from another thread. While the
stage moves or the drill ramps it also runs every `BUSY_PERIOD_S`; the steps themselves
fall on the model's own 1 ms grid however seldom it runs, and `physical` and `outputs()`
bring the model up to the present before they answer. With no host it never wakes; at rest
it wakes once per request of its host (`wakeups` counts how often the thread ran).

As a process (the bringup sim profile), SIGUSR1 cuts the link and SIGUSR2 restores it
(`cut_link` / `restore_link`), and every change of the device's outputs is one line on
stdout, `sim_stage: device t=<UNIX s> drill_rpm=<PWM output> moving=<0|1> state=<S>
alarm=<A>`: what the board did, seen from the board, not from drive_node.
"""
from __future__ import annotations

import argparse
import math
import os
import select
import signal
import sys
import tempfile
import threading
import time
import tty
from pathlib import Path
from typing import Any, Callable, NamedTuple

from ctsdr_drive.device_model import DeviceModel, Physical
from ctsdr_drive.protocol import DriveError, ResetCause

BUSY_PERIOD_S = 0.01
"""While the stage moves or the drill ramps, the thread runs at least this often, so a move's
`done` (or a limit's `alarm`) reaches the host at most this late and the output lines follow a
drill ramp in the firmware's 10 ms ramp steps. The steps' own times do not depend on it."""


class Outputs(NamedTuple):
    """What the board drives: drill PWM output (rpm), STEP generator running, state, alarm."""

    drill_rpm: float
    moving: bool
    state: str
    alarm: str


OutputsCallback = Callable[[float, Outputs], None]


class SimStage:
    """One simulated controller on a pty; `port` is a stable symlink to the current pty."""

    def __init__(self, *, link: str | os.PathLike[str] | None = None,
                 physical: Physical | None = None) -> None:
        self._tmpdir: tempfile.TemporaryDirectory[str] | None = None
        if link is None:
            self._tmpdir = tempfile.TemporaryDirectory(prefix='ctsdr-sim-')
            link = Path(self._tmpdir.name) / 'ttyCTSDR'
        self.port = str(link)
        self._lock = threading.RLock()
        self.model = DeviceModel(physical=physical or Physical())
        self._t0 = time.monotonic()
        self._master = -1
        self._slave = -1
        self._drop_replies = 0
        self._delay_s = 0.0
        self._delayed: list[tuple[float, bytes]] = []
        self._outputs = self._read_outputs()
        self._on_outputs: OutputsCallback | None = None
        self._changes: list[tuple[float, Outputs]] = []
        self._wakeups = 0
        self._stop = threading.Event()
        # another thread that changes what the loop waits for writes a byte here
        self._wake_r, self._wake_w = os.pipe2(os.O_NONBLOCK | os.O_CLOEXEC)
        self._open_pty()
        self._thread = threading.Thread(target=self._run, name='sim_stage', daemon=True)
        self._thread.start()

    # --- pty -----------------------------------------------------------------------------------
    def _open_pty(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)       # no echo, no line discipline: what a USB CDC port gives
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        tmp = self.port + '.new'
        if os.path.lexists(tmp):
            os.unlink(tmp)
        os.symlink(os.ttyname(slave), tmp)
        os.replace(tmp, self.port)

    def _close_pty(self) -> None:
        for fd in (self._master, self._slave):
            if fd >= 0:
                os.close(fd)
        self._master = self._slave = -1

    def now(self) -> float:
        """Simulation clock, seconds (wall clock since start)."""
        return time.monotonic() - self._t0

    @property
    def physical(self) -> Physical:
        """What motor and drill have done up to now (the model is brought up to the present)."""
        with self._lock:
            self._sync_from_caller()
            return self.model.physical

    @property
    def wakeups(self) -> int:
        """How many times the loop thread has woken since start."""
        return self._wakeups

    # --- fault injection -----------------------------------------------------------------------
    def unplug(self) -> None:
        """The USB cable is pulled: the pty goes away; the board loses power (outputs off)."""
        with self._lock:
            self._sync_from_caller()
            self._close_pty()
            if os.path.lexists(self.port):
                os.unlink(self.port)
            self.model.reset(self.now(), ResetCause.POWER)   # banner goes nowhere
            self._note_outputs()

    def cut_link(self) -> None:
        """The data link goes away while the board keeps running (a broken USB data pair,
        an externally powered board): the pty and its symlink vanish, the device model keeps
        its state and time, so its comm watchdog must stop drill and stage by itself."""
        with self._lock:
            self._sync_from_caller()
            self._close_pty()
            if os.path.lexists(self.port):
                os.unlink(self.port)

    def restore_link(self) -> None:
        """After `cut_link`: a new pty under the same path, no reboot (no banner)."""
        with self._lock:
            if self._master < 0:
                self._open_pty()
            self._wake()

    def outputs(self) -> Outputs:
        """(drill PWM output rpm, carriage moving, device state, alarm) as the board has them now."""
        with self._lock:
            self._sync_from_caller()
            return self._outputs

    def watch_outputs(self, callback: OutputsCallback) -> None:
        """Call `callback(unix_time_s, outputs)` on the loop thread: once with the present
        outputs, then on each change, as seen each time the model runs (a drill ramp's steps
        between two runs, BUSY_PERIOD_S apart, are one change)."""
        with self._lock:
            self._on_outputs = callback
            self._changes.append((time.time(), self._outputs))
            self._wake()

    def replug(self) -> None:
        """A new pty appears under the same port path; the board boots (banner)."""
        with self._lock:
            if self._master >= 0:
                return
            self._open_pty()
            self._wake()

    def reset(self) -> None:
        """A spontaneous reset (brown-out, DTR): outputs off, banner, position unknown."""
        with self._lock:
            self._sync_from_caller()
            self._write(self.model.reset(self.now(), ResetCause.EXTERNAL))
            self._note_outputs()

    def inject_garbage(self, data: bytes) -> None:
        """Bytes on the line towards the host, as from a noisy cable."""
        with self._lock:
            self._write(data, raw=True)

    def drop_replies(self, count: int) -> None:
        """The next `count` output chunks (lines) from the device are lost."""
        with self._lock:
            self._drop_replies = count

    def delay_replies(self, delay_s: float) -> None:
        """Everything the device says arrives `delay_s` late (0 turns it off)."""
        with self._lock:
            self._delay_s = delay_s

    def set_estop_button(self, pressed: bool) -> None:
        with self._lock:
            self._sync_from_caller()
            self._write(self.model.set_estop_button(pressed, self.now()))
            self._note_outputs()

    def set_joystick(self, x: float) -> None:
        with self._lock:
            self._sync_from_caller()
            self.model.physical.joystick = max(-1.0, min(1.0, x))

    # --- loop ----------------------------------------------------------------------------------
    def _write(self, data: bytes, *, raw: bool = False) -> None:
        if not data or self._master < 0:
            return
        if not raw and self._drop_replies > 0:
            kept = []
            for line in data.split(b'\n')[:-1]:
                if line and self._drop_replies > 0:      # empty lines (before a banner) are no reply
                    self._drop_replies -= 1
                else:
                    kept.append(line)
            data = b''.join(line + b'\n' for line in kept)
            if not data:
                return
        if not raw and self._delay_s > 0:
            self._delayed.append((self.now() + self._delay_s, data))
            self._wake()
            return
        try:
            os.write(self._master, data)
        except (BlockingIOError, OSError):
            pass    # nobody reading and the pty buffer is full: the bytes are lost, like on a UART

    def _wake(self) -> None:
        """Make the loop thread look again (a no-op on the loop thread itself)."""
        if threading.current_thread() is self._thread:
            return
        try:
            os.write(self._wake_w, b'\0')
        except BlockingIOError:
            pass    # the pipe is full: the loop has wake-ups enough waiting

    def _read_outputs(self) -> Outputs:
        m = self.model
        return Outputs(m.physical.drill_output_rpm, bool(m.motion.running), m.state.name, m.alarm.name)

    def _note_outputs(self) -> None:
        outputs = self._read_outputs()
        if outputs != self._outputs:
            self._outputs = outputs
            if self._on_outputs is not None:
                self._changes.append((time.time(), outputs))
                self._wake()

    def _sync(self) -> None:
        """Run the board up to the present (lock held): the host's bytes, then the ticks due."""
        now = self.now()
        out = bytearray()
        data = b''
        if self._master >= 0:
            try:
                data = os.read(self._master, 4096)
            except (BlockingIOError, InterruptedError):
                pass
            except OSError:
                pass        # EIO: no process has the slave open; keep serving
        if data:
            # Input first: if this thread was starved (a loaded host), the frames waiting in
            # the pty arrived in time, as a UART interrupt would have taken them; the model
            # runs the ticks before them without the watchdog's check.
            out += self.model.receive(data, now)
        out += self.model.advance(now)
        self._write(bytes(out))
        if self._delayed:
            due = [d for d in self._delayed if d[0] <= now]
            if due:
                self._delayed = [d for d in self._delayed if d[0] > now]
                for _, chunk in due:
                    self._write(chunk, raw=True)
        self._note_outputs()

    def _sync_from_caller(self) -> None:
        """`_sync` for a call from another thread: the loop must then work out its sleep again
        (the bytes read here may have started a move; a pin may have changed)."""
        self._sync()
        self._wake()

    def _sleep_s(self) -> float | None:
        """How long the loop may sleep before the board has something to do (None: until woken)."""
        now = self.now()
        due = self.model.next_event_s()
        if self.model.busy:
            due = min(due, now + BUSY_PERIOD_S)
        if self._delayed:
            due = min(due, min(t for t, _ in self._delayed))
        return None if math.isinf(due) else max(0.0, due - now)

    def _run(self) -> None:
        while not self._stop.is_set():
            with self._lock:
                self._sync()
                changes, self._changes = self._changes, []
                callback = self._on_outputs
                timeout = self._sleep_s()
                master = self._master
            if callback is not None:
                try:
                    for t, outputs in changes:
                        callback(t, outputs)
                except Exception as exc:  # noqa: BLE001 - the board runs on whatever its watcher does
                    print(f'sim_stage: outputs callback failed, no more calls: {exc!r}', file=sys.stderr)
                    with self._lock:
                        self._on_outputs = None
            fds = [self._wake_r] if master < 0 else [self._wake_r, master]
            try:
                ready, _, _ = select.select(fds, [], [], timeout)
            except (OSError, ValueError):
                ready = []      # the pty was closed meanwhile; the next run sees the new one
            self._wakeups += 1
            if self._wake_r in ready:
                try:
                    while os.read(self._wake_r, 4096):
                        pass
                except BlockingIOError:
                    pass

    def close(self) -> None:
        self._stop.set()
        self._wake()
        self._thread.join(timeout=2.0)
        with self._lock:
            self._close_pty()
            if os.path.lexists(self.port):
                os.unlink(self.port)
        if not self._thread.is_alive():
            os.close(self._wake_r)
            os.close(self._wake_w)
        if self._tmpdir is not None:
            self._tmpdir.cleanup()

    def __enter__(self) -> SimStage:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def format_outputs(unix_t: float, outputs: Outputs) -> str:
    return (f'sim_stage: device t={unix_t:.3f} drill_rpm={outputs.drill_rpm:.0f} '
            f'moving={int(outputs.moving)} state={outputs.state} alarm={outputs.alarm}')


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description='Simulated ctsdr drive Arduino on a pseudo-terminal.')
    parser.add_argument('--config', help='YAML with link / start_mm (config/sim_stage.yaml)')
    parser.add_argument('--link', help='path of the symlink to the pty (default: a temporary one)')
    parser.add_argument('--start-mm', type=float, default=None,
                        help='carriage position above the min switch at power-up, mm (default 5)')
    args = parser.parse_args(argv)
    options: dict[str, Any] = {}
    if args.config:
        import yaml
        try:
            options = yaml.safe_load(Path(args.config).read_text()) or {}
        except (OSError, yaml.YAMLError) as exc:
            print(f'sim_stage: cannot read {args.config}: {exc}', file=sys.stderr)
            return 1
    link = args.link or options.get('link')
    start_mm = args.start_mm if args.start_mm is not None else float(options.get('start_mm', 5.0))
    from ctsdr_drive.protocol import STEPS_PER_MM
    # This thread takes the signals itself (sigwait), blocked before the loop thread starts
    # so that it inherits the mask: no handler interrupts a print, and SIGUSR1 (the link
    # cut a test or an operator injects; the board keeps running) acts at once, while the
    # loop sleeps. A signal sent during start-up waits instead of killing the process.
    signals = {signal.SIGTERM, signal.SIGUSR1, signal.SIGUSR2}
    if signal.getsignal(signal.SIGINT) is not signal.SIG_IGN:
        signals.add(signal.SIGINT)      # Ctrl-C; one that the parent made ignored stays so
    signal.pthread_sigmask(signal.SIG_BLOCK, signals)
    try:
        sim = SimStage(link=link, physical=Physical(start_steps=round(start_mm * STEPS_PER_MM)))
    except (OSError, DriveError) as exc:
        print(f'sim_stage: {exc}', file=sys.stderr)
        return 1
    stdout_lock = threading.Lock()      # one whole line at a time from either thread

    def say(line: str) -> None:
        with stdout_lock:
            try:
                sys.stdout.write(line + '\n')
                sys.stdout.flush()
            except (OSError, ValueError):
                pass        # stdout closed under us: the board runs on without its log
    say(sim.port)
    sim.watch_outputs(lambda t, outputs: say(format_outputs(t, outputs)))
    try:
        while True:
            signum = signal.sigwait(signals)
            if signum == signal.SIGUSR1:
                sim.cut_link()
                say(f'sim_stage: link cut t={time.time():.3f}')
            elif signum == signal.SIGUSR2:
                sim.restore_link()
                say(f'sim_stage: link restored t={time.time():.3f}')
            else:
                break
    finally:
        sim.close()
    return 0


if __name__ == '__main__':
    sys.exit(main())
