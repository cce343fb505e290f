"""Drive test back-ends: the same protocol suite runs against sim_stage and the real firmware.

`SimBackend` wraps `ctsdr_drive.sim_stage.SimStage` (in process). `FirmwareBackend` runs the
compiled sketch under simavr through firmware/sim/ctsdr_fil.c, which counts STEP edges and
reads the drill output. Both expose `port` and `probe()` with the same fields, so a test
asserts what the motor and the drill really did. Also used by test/bench_drive.py.
"""
from __future__ import annotations

import math
import os
import subprocess
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import serial

from ctsdr_drive import protocol as P
from ctsdr_drive.protocol import DriveError

from ctsdr_tools.firmware_sim import (ARDUINO_CORE, ARDUINO_MK, FIRMWARE_DIR,  # noqa: F401
                                      HARNESS_SRC, SIMAVR_INCLUDE, FirmwareBuild,
                                      build_firmware, firmware_missing)

REPO_ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Probe:
    """What the stage and drill physically did; times in the back-end's clock (s), NaN = never."""

    t: float
    steps: int              # STEP pulses
    position_steps: int     # carriage position (switch frame)
    first_step_t: float
    last_step_t: float
    drill_on: bool          # drill enabled or PWM duty > 0
    drill_off_t: float      # last time the drill output went off
    last_rx_t: float        # last byte the device received from the host
    last_line_t: float      # last newline it received: the end of the host's last frame
    last_estop_byte_t: float = math.nan     # last 0x18 byte it received
    last_hold_byte_t: float = math.nan      # last '!' byte it received
    estop_press_t: float = math.nan         # last press of the e-stop button
    steps_at_hold: int = -1                 # STEP pulses counted when that '!' arrived
    last_tx_t: float = math.nan             # last byte the device sent (firmware only)


def _nan(x: float) -> float:
    return math.nan if x < 0 else x


class FirmwareBackend:
    """The compiled firmware in simavr behind a pty; simulated time paced to the wall clock."""

    name = 'firmware'

    def __init__(self, build: FirmwareBuild, *, start_steps: int = 2000) -> None:
        self._tmp = tempfile.TemporaryDirectory(prefix='ctsdr-fil-')
        self._elf = build.elf
        self.port = str(Path(self._tmp.name) / 'ttyFIL')
        self._proc = subprocess.Popen(
            [str(build.harness), str(build.elf), self.port, '--start-steps', str(start_steps)],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, bufsize=1)
        self._lock = threading.Lock()
        deadline = time.monotonic() + 10.0
        while True:
            line = self._proc.stdout.readline()
            if line.startswith('pty '):
                break
            if not line or time.monotonic() > deadline:
                raise RuntimeError(f'harness did not start: {self._proc.stderr.read()}')
        # The sketch prints its banner right after reset; give it its boot time so that a
        # test never races the boot banner (the host synchronises with HELLO anyway).
        self._wait_sim(0.3)

    def _ask(self, line: str) -> str:
        with self._lock:
            self._proc.stdin.write(line + '\n')
            self._proc.stdin.flush()
            while True:
                reply = self._proc.stdout.readline()
                if not reply:
                    raise RuntimeError('harness exited')
                if reply.startswith(('stat ', 'ok', 'error')):
                    return reply.strip()

    def _wait_sim(self, seconds: float) -> None:
        t_end = self.probe().t + seconds
        while self.probe().t < t_end:
            time.sleep(0.02)

    def probe(self) -> Probe:
        fields = dict(kv.split('=', 1) for kv in self._ask('stat').split()[1:])
        f = {k: float(v) for k, v in fields.items()}
        duty_on = f['duty'] > 0
        drill_off = max(f['en_fall'], f['duty_off'])
        return Probe(f['t'], int(f['steps']), int(f['pos']), _nan(f['first']), _nan(f['last']),
                     bool(f['en']) or duty_on, _nan(drill_off), _nan(f['rx']), _nan(f['nl']),
                     _nan(f['x18']), _nan(f['hold']), _nan(f['press']), int(f['hold_steps']),
                     _nan(f['tx']))

    def now(self) -> float:
        return self.probe().t

    def register(self, name: str) -> int:
        """An MCU register the harness reports (e.g. 'wdtcsr')."""
        fields = dict(kv.split('=', 1) for kv in self._ask('stat').split()[1:])
        return int(fields[name])

    def clear(self) -> None:
        self._ask('clear')

    def poke(self, symbol: str, value: int, size: int) -> None:
        """Set a firmware variable (little-endian, `size` bytes) at the address avr-nm gives."""
        out = subprocess.run(['avr-nm', str(self._elf)], capture_output=True, text=True, check=True).stdout
        addr = next((int(a, 16) & 0xFFFF for a, _, name in (ln.split() for ln in out.splitlines()
                                                           if len(ln.split()) == 3) if name == symbol), None)
        if addr is None:
            raise RuntimeError(f'no symbol {symbol} in {self._elf}')
        for i in range(size):
            reply = self._ask(f'poke {addr + i} {(value >> (8 * i)) & 0xFF}')
            if reply != 'ok':
                raise RuntimeError(f'poke {symbol}: {reply}')

    def reset(self) -> None:
        self._ask('reset')

    def set_estop_button(self, pressed: bool) -> None:
        self._ask(f'estop {int(pressed)}')

    def pulse_estop_button(self) -> None:
        """Pressed and released within one simulated instant: gone before any interrupt runs."""
        with self._lock:
            self._proc.stdin.write('estop 1\nestop 0\n')     # read and handled in the same cycle
            self._proc.stdin.flush()
            replies = 0
            while replies < 2:
                line = self._proc.stdout.readline()
                if not line:
                    raise RuntimeError('harness exited')
                replies += line.startswith('ok')

    def unplug(self) -> None:
        """The USB cable is pulled: the board loses power and its port disappears."""
        self._proc.kill()
        self._proc.wait()
        if os.path.lexists(self.port):
            os.unlink(self.port)

    def set_joystick(self, x: float) -> None:
        self._ask(f'adc {round(2500 + 2500 * max(-1.0, min(1.0, x)))}')

    def cut_link(self) -> None:
        """The data link goes away while the MCU runs on (the harness's `cut`)."""
        assert self._ask('cut').startswith('ok')

    def restore_link(self) -> None:
        assert self._ask('restore').startswith('ok')

    def close(self) -> None:
        if self._proc.poll() is None:
            try:
                self._proc.stdin.write('quit\n')
                self._proc.stdin.flush()
                self._proc.wait(timeout=2.0)
            except (OSError, subprocess.TimeoutExpired):
                self._proc.kill()
                self._proc.wait()
        for stream in (self._proc.stdin, self._proc.stdout, self._proc.stderr):
            stream.close()
        self._tmp.cleanup()


class SimBackend:
    """sim_stage in process."""

    name = 'sim'

    def __init__(self, *, start_steps: int = 2000) -> None:
        from ctsdr_drive.device_model import Physical
        from ctsdr_drive.sim_stage import SimStage
        self.sim = SimStage(physical=Physical(start_steps=start_steps))
        self.port = self.sim.port

    def probe(self) -> Probe:
        with self.sim._lock:
            p = self.sim.physical
            return Probe(self.sim.now(), p.steps_emitted, p.position_steps, p.first_step_t, p.last_step_t,
                         p.drill_output_rpm > 0 or self.sim.model.rpm_target > 0, p.drill_off_t, p.last_rx_t,
                         p.last_line_t, p.last_estop_byte_t, p.last_hold_byte_t, p.estop_press_t,
                         p.steps_at_hold)

    def now(self) -> float:
        return self.sim.now()

    def clear(self) -> None:
        with self.sim._lock:
            self.sim.physical.reset_counters()

    def reset(self) -> None:
        self.sim.reset()

    def set_estop_button(self, pressed: bool) -> None:
        self.sim.set_estop_button(pressed)

    def pulse_estop_button(self) -> None:
        """Pressed and released between two ticks of sim_stage."""
        with self.sim._lock:
            self.sim.set_estop_button(True)
            self.sim.set_estop_button(False)

    def unplug(self) -> None:
        self.sim.unplug()

    def cut_link(self) -> None:
        self.sim.cut_link()

    def restore_link(self) -> None:
        self.sim.restore_link()

    def set_joystick(self, x: float) -> None:
        self.sim.set_joystick(x)

    def close(self) -> None:
        self.sim.close()


def wait_for(condition, timeout_s: float, poll_s: float = 0.01) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(poll_s)
    return bool(condition())




_BUILD: FirmwareBuild | None = None
_WARNED = False
_BUILD_DIR: tempfile.TemporaryDirectory[str] | None = None


def cached_firmware_build() -> FirmwareBuild:
    """Build firmware and harness once per process (every test module shares it)."""
    global _BUILD, _BUILD_DIR
    if _BUILD is None:
        _BUILD_DIR = tempfile.TemporaryDirectory(prefix='ctsdr-fw-build-')
        _BUILD = build_firmware(Path(_BUILD_DIR.name))
    return _BUILD


def make_backend(name: str, *, start_steps: int = 2000):
    """'sim' or 'firmware'; skips the test (pytest) when the firmware tools are absent."""
    if name == 'sim':
        return SimBackend(start_steps=start_steps)
    import warnings

    import pytest
    reason = firmware_missing()
    if reason is not None:
        global _WARNED
        if not _WARNED:         # shows in pytest's warnings summary, not only with -rs
            warnings.warn(f'firmware-in-the-loop tests SKIPPED: {reason}', stacklevel=2)
            _WARNED = True
        pytest.skip(reason)
    return FirmwareBackend(cached_firmware_build(), start_steps=start_steps)


class RawPort:
    """Bytes in, parsed lines out: for checksum, sequence and duplicate tests.

    Banners and the answers to repeated HELLOs (a HELLO that was answered late on a loaded
    machine is sent again) are dropped, so that they can never pass for another reply.
    """

    def __init__(self, port: str) -> None:
        self.ser = serial.Serial(port, P.BAUD_RATE, timeout=0.02)
        self.asm = P.LineAssembler(take_oob=False, max_len=P.MAX_LINE_LEN)
        self.got: list[P.DeviceLine] = []
        self._in_hello = False

    def send(self, data: bytes) -> None:
        self.ser.write(data)

    def pump(self) -> None:
        for line in self.asm.feed(self.ser.read(self.ser.in_waiting or 1)):
            if line:
                try:
                    item = P.parse_device_line(line)
                except DriveError:
                    continue
                if isinstance(item, P.Banner) or (item == P.Ack(0) and not self._in_hello):
                    continue
                self.got.append(item)

    def wait(self, predicate, timeout_s: float = 2.0) -> P.DeviceLine:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.pump()
            for i, item in enumerate(self.got):
                if predicate(item):
                    return self.got.pop(i)
        raise AssertionError(f'no matching line within {timeout_s} s; got {self.got}')

    def hello(self) -> None:
        deadline = time.monotonic() + 5.0
        self._in_hello = True
        try:
            while time.monotonic() < deadline:
                self.send(P.encode_frame(0, 'HELLO'))
                try:
                    self.wait(lambda x: x == P.Ack(0), 1.0)
                    self.got.clear()
                    return
                except AssertionError:
                    continue
        finally:
            self._in_hello = False
        raise AssertionError('no HELLO ack')

    def close(self) -> None:
        self.ser.close()
