"""sim_stage: a simulated drive Arduino behind a real pseudo-terminal.

The drive node opens the pty exactly as it would open /dev/ttyUSB0. The device
behaviour is `device_model.DeviceModel` (the firmware's rules in Python), run in
real time by one thread; faults are injected on demand: unplug (the pty closes),
a cut data link (the pty closes, the board keeps running), garbage bytes, dropped or
delayed replies, a spontaneous reset. Runnable without ROS::

    sim_stage [--link /tmp/ctsdr-stage]   # prints the port path, serves until Ctrl-C

As a process (the bringup sim profile), SIGUSR1 cuts the link and SIGUSR2 restores it
(`cut_link` / `restore_link`), and every change of the device's outputs is one line on
stdout, `sim_stage: device t=<UNIX s> drill_rpm=<PWM output> moving=<0|1> state=<S>
alarm=<A>`: what the board did, seen from the board, not from drive_node.
"""
from __future__ import annotations

import argparse
import os
import select
import signal
import sys
import tempfile
import threading
import time
import tty
from pathlib import Path
from typing import Any

from ctsdr_drive.device_model import DeviceModel, Physical
from ctsdr_drive.protocol import DriveError, ResetCause

TICK_S = 0.001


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
        self._stop = threading.Event()
        self._plugged = threading.Event()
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
        self._plugged.set()

    def _close_pty(self) -> None:
        self._plugged.clear()
        for fd in (self._master, self._slave):
            if fd >= 0:
                os.close(fd)
        self._master = self._slave = -1

    def now(self) -> float:
        """Simulation clock, seconds (wall clock since start)."""
        return time.monotonic() - self._t0

    @property
    def physical(self) -> Physical:
        return self.model.physical

    # --- fault injection -----------------------------------------------------------------------
    def unplug(self) -> None:
        """The USB cable is pulled: the pty goes away; the board loses power (outputs off)."""
        with self._lock:
            self._close_pty()
            if os.path.lexists(self.port):
                os.unlink(self.port)
            self.model.reset(self.now(), ResetCause.POWER)   # banner goes nowhere

    def cut_link(self) -> None:
        """The data link goes away while the board keeps running (a broken USB data pair,
        an externally powered board): the pty and its symlink vanish, the device model keeps
        its state and time, so its comm watchdog must stop drill and stage by itself."""
        with self._lock:
            self._close_pty()
            if os.path.lexists(self.port):
                os.unlink(self.port)

    def restore_link(self) -> None:
        """After `cut_link`: a new pty under the same path, no reboot (no banner)."""
        with self._lock:
            if self._master < 0:
                self._open_pty()

    def outputs(self) -> tuple[float, bool, str, str]:
        """(drill PWM output rpm, carriage moving, device state, alarm) as the board has them."""
        with self._lock:
            m = self.model
            return (m.physical.drill_output_rpm, bool(m.motion.running), m.state.name,
                    m.alarm.name)

    def replug(self) -> None:
        """A new pty appears under the same port path; the board boots (banner)."""
        with self._lock:
            if self._master >= 0:
                return
            self._open_pty()

    def reset(self) -> None:
        """A spontaneous reset (brown-out, DTR): outputs off, banner, position unknown."""
        with self._lock:
            self._write(self.model.reset(self.now(), ResetCause.EXTERNAL))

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
            self._write(self.model.set_estop_button(pressed, self.now()))

    def set_joystick(self, x: float) -> None:
        with self._lock:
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
            return
        try:
            os.write(self._master, data)
        except (BlockingIOError, OSError):
            pass    # nobody reading and the pty buffer is full: the bytes are lost, like on a UART

    def _run(self) -> None:
        last = self.now()
        while not self._stop.is_set():
            master = self._master
            if master < 0:
                self._plugged.wait(0.05)
                with self._lock:
                    now = self.now()
                    self.model.advance(now, now - last)
                    last = now
                continue
            try:
                ready, _, _ = select.select([master], [], [], TICK_S)
            except (OSError, ValueError):
                continue
            with self._lock:
                if master != self._master:
                    continue
                now = self.now()
                out = bytearray()
                if ready:
                    try:
                        data = os.read(master, 4096)
                    except (BlockingIOError, InterruptedError):
                        data = b''
                    except OSError:
                        data = b''      # EIO: no process has the slave open; keep serving
                    # Input first: if this thread was starved (a loaded host), the frames
                    # waiting in the pty arrived in time, as a UART interrupt would have
                    # taken them; advancing first would trip the watchdog on a live host.
                    out += self.model.receive(data, now)
                out += self.model.advance(now, now - last)
                last = now
                self._write(bytes(out))
                due = [d for d in self._delayed if d[0] <= now]
                if due:
                    self._delayed = [d for d in self._delayed if d[0] > now]
                    for _, data in due:
                        self._write(data, raw=True)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        with self._lock:
            self._close_pty()
            if os.path.lexists(self.port):
                os.unlink(self.port)
        if self._tmpdir is not None:
            self._tmpdir.cleanup()

    def __enter__(self) -> SimStage:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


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
    try:
        sim = SimStage(link=link, physical=Physical(start_steps=round(start_mm * STEPS_PER_MM)))
    except (OSError, DriveError) as exc:
        print(f'sim_stage: {exc}', file=sys.stderr)
        return 1
    print(sim.port, flush=True)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    # the link cut a test (or an operator) injects from outside: the board keeps running.
    # The handlers only record the request (a print inside a handler can re-enter the
    # main loop's print); the loop below applies it within 10 ms.
    requests: list[str] = []
    signal.signal(signal.SIGUSR1, lambda *_: requests.append('cut'))
    signal.signal(signal.SIGUSR2, lambda *_: requests.append('restore'))
    last: tuple[float, bool, str, str] | None = None
    try:
        while not stop.wait(0.01):
            while requests:
                if requests.pop(0) == 'cut':
                    sim.cut_link()
                    print(f'sim_stage: link cut t={time.time():.3f}', flush=True)
                else:
                    sim.restore_link()
                    print(f'sim_stage: link restored t={time.time():.3f}', flush=True)
            now = sim.outputs()
            if now != last:
                last = now
                print(f'sim_stage: device t={time.time():.3f} drill_rpm={now[0]:.0f} '
                      f'moving={int(now[1])} state={now[2]} alarm={now[3]}', flush=True)
    except KeyboardInterrupt:
        pass
    finally:
        sim.close()
    return 0


if __name__ == '__main__':
    sys.exit(main())
