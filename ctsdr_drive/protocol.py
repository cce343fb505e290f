"""The ctsdr drive serial protocol: codes table, framing, checksum and line codecs.

This module is the single source of the protocol. The firmware's
``firmware/ctsdr_drive/protocol_codes.h`` is generated from it
(``python -m ctsdr_drive.protocol --c-header``) and a test proves the checked-in
header matches; ``sim_stage`` and the host link import it directly.

Wire format (ASCII, one line per frame, ``\\n`` terminated, see docs/serial-protocol.md)::

    host -> device   N<seq> <CMD> [<int> ...]*<CS>
    device -> host   <kind> [<field> ...]*<CS>

``<CS>`` is the XOR of every byte before ``*`` as two upper-case hex digits.
Out-of-band single bytes (``?`` status, ``!`` hold, 0x18 e-stop) may arrive at any
point of the byte stream, also inside a frame, and are taken out before framing.
No ROS here: plain functions and records, every parser bounded and total (it
returns a record or raises :class:`DriveError`, never anything else).
"""
from __future__ import annotations

import argparse
import enum
import re
import sys
from dataclasses import dataclass
from typing import NamedTuple, TypeVar, Union

PROTOCOL_VERSION = 1
FIRMWARE_VERSION = '0.1.0'
BAUD_RATE = 115200
MAX_FRAME_LEN = 64
"""Longest host frame (without the newline) the device accepts; longer ones are discarded whole."""
MAX_LINE_LEN = 120
"""Longest device line (without the newline) the host accepts."""

SEQ_MODULO = 10000
"""Sequence numbers run 1..9999 and wrap to 1; 0 is reserved for HELLO, which restarts numbering."""

OOB_STATUS = 0x3F   # '?': one status line, now
OOB_HOLD = 0x21     # '!': feed hold (decelerate, keep target); only safe-direction bytes are out of band
OOB_ESTOP = 0x18    # Ctrl-X: latched e-stop
OOB_BYTES = frozenset({OOB_STATUS, OOB_HOLD, OOB_ESTOP})


class DriveError(Exception):
    """Anything that went wrong in ctsdr_drive: bad frame, refused command, lost link."""


class State(enum.IntEnum):
    """Device state; every status report leads with its name."""

    IDLE = 0
    MOVING = 1
    JOG = 2
    HOMING = 3
    HOLD = 4
    ALARM = 5
    ESTOP = 6


class ErrorCode(enum.IntEnum):
    """Codes of ``err`` replies and of ``done`` events (0 = motion finished at target)."""

    OK = 0
    BAD_FRAME = 1
    SEQUENCE = 2
    UNKNOWN_COMMAND = 3
    BAD_ARGUMENT = 4
    SOFT_LIMIT = 5
    SPEED_LIMIT = 6
    RPM_LIMIT = 7
    LOCKED = 8
    BUSY = 9
    STOPPED = 10
    ESTOPPED = 11
    LIMIT_HIT = 12
    WATCHDOG = 13
    HOMING_FAILED = 14
    NOT_HELD = 15


class Alarm(enum.IntEnum):
    """Why the device is in ALARM (motion and drill refused until HOME, ZERO or RESET)."""

    NONE = 0
    NOT_HOMED = 1        # boot: position unknown; HOME or ZERO clears it
    COMM_WATCHDOG = 2    # host went silent while moving or spinning; RESET clears it
    HARD_LIMIT = 3       # limit switch hit while moving towards it; RESET clears it
    HOMING_FAILED = 4    # no switch found within travel; HOME again or ZERO
    MCU_WATCHDOG = 5     # the AVR hardware watchdog reset the board; position lost


class ResetCause(enum.IntEnum):
    """Cause of the last MCU reset, reported in the banner."""

    POWER = 0
    EXTERNAL = 1
    BROWNOUT = 2
    WATCHDOG = 3


class Flag(enum.IntFlag):
    """Bits of the ``f=`` field of a status report."""

    HOMED = 1
    JOY_LOCKED = 2
    DRILL_ON = 4
    WATCHDOG_ARMED = 8
    JOY_ACTIVE = 16


class LimitBit(enum.IntFlag):
    """Bits of the ``l=`` field: inputs as seen by the firmware (1 = active)."""

    MIN = 1
    MAX = 2
    ESTOP_BUTTON = 4


class Command(NamedTuple):
    name: str
    n_args: int
    help: str


COMMANDS: tuple[Command, ...] = (
    Command('HELLO', 0, 'banner line then ok; only with N0, restarts numbering'),
    Command('HB', 0, 'heartbeat: feeds the communication watchdog'),
    Command('Q', 0, 'status line then ok'),
    Command('MOVA', 3, 'move absolute: target_steps speed_sps accel_sps2'),
    Command('MOVR', 3, 'move relative: delta_steps speed_sps accel_sps2'),
    Command('JOG', 2, 'jog towards the soft limit: signed speed_sps accel_sps2'),
    Command('STOP', 0, 'controlled stop of the stage, target dropped'),
    Command('HOLD', 0, 'feed hold: decelerate and keep the target'),
    Command('RESUME', 0, 'continue a held move'),
    Command('HOME', 1, 'seek the min limit switch at speed_sps, set zero there'),
    Command('ZERO', 0, 'declare the present position zero (unlocks NOT_HOMED)'),
    Command('DRILL', 2, 'drill target rpm with ramp rpm_per_s'),
    Command('DSTOP', 0, 'drill off now'),
    Command('ESTOP', 0, 'latched e-stop: stage stopped now, drill off'),
    Command('RESET', 0, 'leave ESTOP / clear COMM_WATCHDOG and HARD_LIMIT alarms'),
    Command('LIM', 2, 'soft limits lo_steps hi_steps (within travel)'),
    Command('WDT', 1, 'communication watchdog time in ms'),
    Command('JOYLOCK', 1, '1 locks the joystick out, 0 lets it move the stage'),
)
COMMAND_ARGS: dict[str, int] = {c.name: c.n_args for c in COMMANDS}

# Device limits shared by firmware and simulator (the firmware header is generated from these).
STEPS_PER_MM = 400
"""R86 at 800 pulses/rev on a 2 mm lead screw: 2.5 um per step, well below the stage's 0.030 mm resolution."""
TRAVEL_STEPS = 32000          # 80 mm of stage travel above the min switch
MAX_SPEED_SPS = 4000          # 10 mm/s
MIN_SPEED_SPS = 100           # start/stop speed of the ramp, 0.25 mm/s
MAX_ACCEL_SPS2 = 40000        # 100 mm/s^2
MIN_ACCEL_SPS2 = 100
MAX_RPM = 1000                # drill speed at full PWM duty (255)
MAX_RPM_RAMP = 2000           # rpm per second
WATCHDOG_DEFAULT_MS = 250
WATCHDOG_MIN_MS = 50
WATCHDOG_MAX_MS = 5000
STEP_TICK_HZ = 10000          # firmware step-timer interrupt rate


def checksum(payload: bytes) -> int:
    """XOR of all bytes of ``payload``."""
    cs = 0
    for b in payload:
        cs ^= b
    return cs


def seal(payload: str) -> bytes:
    """``payload`` as a complete line: checksum appended, newline terminated."""
    raw = payload.encode('ascii')
    return raw + b'*%02X\n' % checksum(raw)


def unseal(line: bytes, max_len: int = MAX_LINE_LEN) -> str:
    """Payload of one received line (without newline); raises DriveError on a bad checksum."""
    line = line.rstrip(b'\r\n')
    if len(line) > max_len:
        raise DriveError(f'line of {len(line)} bytes, longer than {max_len}')
    star = line.rfind(b'*')
    if star < 0 or len(line) - star != 3:
        raise DriveError(f'no *XX checksum at the end of {line!r}')
    payload, cs_text = line[:star], line[star + 1:]
    try:
        cs = int(cs_text, 16)
    except ValueError:
        raise DriveError(f'checksum {cs_text!r} is not two hex digits') from None
    if not all(0x20 <= b < 0x7F for b in payload) or cs_text.upper() != cs_text:
        raise DriveError(f'non-printable or lower-case bytes in {line!r}')
    if cs != checksum(payload):
        raise DriveError(f'checksum {cs:02X} != computed {checksum(payload):02X} for {payload!r}')
    return payload.decode('ascii')


def next_seq(seq: int) -> int:
    """The sequence number after ``seq`` (1..9999, wrapping, never 0)."""
    return seq % (SEQ_MODULO - 1) + 1


# --- host -> device ---------------------------------------------------------------------------

class HostFrame(NamedTuple):
    seq: int
    command: str
    args: tuple[int, ...]


_INT_RE = re.compile(r'-?[0-9]{1,10}\Z')


def encode_frame(seq: int, command: str, *args: int) -> bytes:
    """One host frame; raises DriveError for an unknown command, wrong arity or bad seq."""
    if command not in COMMAND_ARGS:
        raise DriveError(f'unknown command {command!r}; expected one of {sorted(COMMAND_ARGS)}')
    if len(args) != COMMAND_ARGS[command]:
        raise DriveError(f'{command} takes {COMMAND_ARGS[command]} arguments, got {len(args)}')
    if not 0 <= seq < SEQ_MODULO:
        raise DriveError(f'sequence number {seq} outside 0..{SEQ_MODULO - 1}')
    if any(not isinstance(a, int) or abs(a) >= 2**31 for a in args):
        raise DriveError(f'arguments of {command} must be 32-bit integers, got {args}')
    frame = seal(' '.join([f'N{seq}', command, *map(str, args)]))
    if len(frame) - 1 > MAX_FRAME_LEN:
        raise DriveError(f'frame {frame!r} longer than {MAX_FRAME_LEN}')
    return frame


def parse_frame_payload(payload: str) -> HostFrame:
    """Parse a host frame payload (checksum already checked); raises DriveError with an ErrorCode."""
    tokens = payload.split(' ')
    if not tokens[0].startswith('N') or not tokens[0][1:].isdigit() or len(tokens[0]) > 5:
        raise FrameError(ErrorCode.BAD_FRAME, f'no N<seq> at the start of {payload!r}')
    seq = int(tokens[0][1:])
    if len(tokens) < 2 or not tokens[1]:
        raise FrameError(ErrorCode.BAD_FRAME, f'no command after N{seq} in {payload!r}', seq)
    command = tokens[1]
    if command not in COMMAND_ARGS:
        raise FrameError(ErrorCode.UNKNOWN_COMMAND, f'unknown command {command!r}', seq)
    if len(tokens) - 2 != COMMAND_ARGS[command] or not all(_INT_RE.match(t) for t in tokens[2:]):
        raise FrameError(ErrorCode.BAD_ARGUMENT, f'{command} needs {COMMAND_ARGS[command]} integers', seq)
    args = tuple(int(t) for t in tokens[2:])
    if any(abs(a) >= 2**31 for a in args):
        raise FrameError(ErrorCode.BAD_ARGUMENT, f'argument out of 32-bit range in {payload!r}', seq)
    return HostFrame(seq, command, args)


class FrameError(DriveError):
    """A host frame that passed the checksum but cannot be executed (carries the reply code)."""

    def __init__(self, code: ErrorCode, message: str, seq: int | None = None) -> None:
        super().__init__(message)
        self.code = code
        self.seq = seq


# --- device -> host ---------------------------------------------------------------------------

class Ack(NamedTuple):
    seq: int


class Rejected(NamedTuple):
    seq: int
    code: ErrorCode


class Resend(NamedTuple):
    expected_seq: int


class Done(NamedTuple):
    seq: int
    code: ErrorCode


class AlarmRaised(NamedTuple):
    alarm: Alarm


@dataclass(frozen=True)
class Status:
    state: State
    position_steps: int
    speed_sps: int
    rpm: int
    rpm_target: int
    limits: LimitBit
    flags: Flag
    alarm: Alarm


@dataclass(frozen=True)
class Banner:
    protocol: int
    firmware: str
    steps_per_mm: int
    max_speed_sps: int
    max_accel_sps2: int
    max_rpm: int
    travel_steps: int
    reset_cause: ResetCause


DeviceLine = Union[Ack, Rejected, Resend, Done, AlarmRaised, Status, Banner]


def format_status(s: Status) -> bytes:
    return seal(f'st {s.state.name} p={s.position_steps} v={s.speed_sps} r={s.rpm} '
                f't={s.rpm_target} l={int(s.limits)} f={int(s.flags)} a={int(s.alarm)}')


def format_banner(b: Banner) -> bytes:
    return seal(f'ctsdr proto={b.protocol} fw={b.firmware} spm={b.steps_per_mm} '
                f'vmax={b.max_speed_sps} amax={b.max_accel_sps2} rpmmax={b.max_rpm} '
                f'travel={b.travel_steps} reset={b.reset_cause.name}')


def _fields(tokens: list[str], keys: tuple[str, ...]) -> dict[str, str]:
    if len(tokens) != len(keys):
        raise DriveError(f'expected fields {keys}, got {tokens}')
    out: dict[str, str] = {}
    for tok, key in zip(tokens, keys):
        k, sep, v = tok.partition('=')
        if k != key or not sep or not v:
            raise DriveError(f'expected {key}=<value>, got {tok!r}')
        out[k] = v
    return out


def _int(text: str) -> int:
    if not _INT_RE.match(text):
        raise DriveError(f'{text!r} is not an integer')
    return int(text)


_E = TypeVar('_E', bound=enum.IntEnum)


def _enum(cls: type[_E], value: int | str) -> _E:
    try:
        return cls[value] if isinstance(value, str) else cls(value)
    except (KeyError, ValueError):
        raise DriveError(f'{value!r} is not a {cls.__name__}') from None


def parse_device_line(line: bytes) -> DeviceLine:
    """Parse one line from the device into its record; raises DriveError for anything else."""
    tokens = unseal(line).split(' ')
    kind, rest = tokens[0], tokens[1:]
    if kind == 'ok' and len(rest) == 1:
        return Ack(_int(rest[0]))
    if kind == 'err' and len(rest) == 2:
        return Rejected(_int(rest[0]), _enum(ErrorCode, _int(rest[1])))
    if kind == 'rs' and len(rest) == 1:
        return Resend(_int(rest[0]))
    if kind == 'done' and len(rest) == 2:
        return Done(_int(rest[0]), _enum(ErrorCode, _int(rest[1])))
    if kind == 'alarm' and len(rest) == 1:
        return AlarmRaised(_enum(Alarm, _int(rest[0])))
    if kind == 'st' and rest:
        f = _fields(rest[1:], ('p', 'v', 'r', 't', 'l', 'f', 'a'))
        return Status(_enum(State, rest[0]), _int(f['p']), _int(f['v']), _int(f['r']), _int(f['t']),
                      LimitBit(_int(f['l']) & 7), Flag(_int(f['f']) & 31), _enum(Alarm, _int(f['a'])))
    if kind == 'ctsdr':
        f = _fields(rest, ('proto', 'fw', 'spm', 'vmax', 'amax', 'rpmmax', 'travel', 'reset'))
        return Banner(_int(f['proto']), f['fw'], _int(f['spm']), _int(f['vmax']), _int(f['amax']),
                      _int(f['rpmmax']), _int(f['travel']), _enum(ResetCause, f['reset']))
    raise DriveError(f'unknown device line {line!r}')


class LineAssembler:
    """Splits a byte stream into lines and out-of-band bytes, bounded like the firmware's buffer.

    ``feed`` returns the completed lines and the OOB bytes in arrival order; an over-long line
    is returned as ``None`` once its newline arrives (the receiver answers it like a bad frame).
    """

    def __init__(self, *, take_oob: bool, max_len: int) -> None:
        self._buf = bytearray()
        self._overflow = False
        self._take_oob = take_oob
        self._max_len = max_len

    def feed(self, data: bytes) -> list[bytes | int | None]:
        out: list[bytes | int | None] = []
        for b in data:
            if self._take_oob and b in OOB_BYTES:
                out.append(b)
            elif b == 0x0A:
                out.append(None if self._overflow else bytes(self._buf))
                self._buf.clear()
                self._overflow = False
            elif b == 0x0D:
                continue
            elif len(self._buf) >= self._max_len:
                self._overflow = True
            else:
                self._buf.append(b)
        return out


# --- C header ---------------------------------------------------------------------------------

def c_header() -> str:
    """The firmware's protocol_codes.h, generated from the tables above."""
    lines = [
        '/* protocol_codes.h: GENERATED by `python -m ctsdr_drive.protocol --c-header`. Do not edit;',
        ' * change ctsdr_drive/protocol.py and regenerate (test_drive_protocol checks they agree). */',
        '#pragma once',
        '',
        f'#define PROTOCOL_VERSION {PROTOCOL_VERSION}',
        f'#define FIRMWARE_VERSION "{FIRMWARE_VERSION}"',
        f'#define BAUD_RATE {BAUD_RATE}UL',
        f'#define MAX_FRAME_LEN {MAX_FRAME_LEN}',
        f'#define SEQ_MODULO {SEQ_MODULO}',
        f'#define OOB_STATUS 0x{OOB_STATUS:02X}',
        f'#define OOB_HOLD 0x{OOB_HOLD:02X}',
        f'#define OOB_ESTOP 0x{OOB_ESTOP:02X}',
    ]
    for name in ('STEPS_PER_MM', 'TRAVEL_STEPS', 'MAX_SPEED_SPS', 'MIN_SPEED_SPS', 'MAX_ACCEL_SPS2',
                 'MIN_ACCEL_SPS2', 'MAX_RPM', 'MAX_RPM_RAMP', 'WATCHDOG_DEFAULT_MS', 'WATCHDOG_MIN_MS',
                 'WATCHDOG_MAX_MS', 'STEP_TICK_HZ'):
        lines.append(f'#define {name} {globals()[name]}L')
    for cls, prefix in ((State, 'ST'), (ErrorCode, 'E'), (Alarm, 'AL'), (ResetCause, 'RC'),
                        (Flag, 'F'), (LimitBit, 'LIM')):
        lines.append('')
        for member in cls:
            lines.append(f'#define {prefix}_{member.name} {int(member)}')
    for cls, var in ((State, 'STATE_NAMES'), (ResetCause, 'RESET_NAMES')):
        names = ', '.join(f'"{m.name}"' for m in cls)
        lines += ['', f'static const char *const {var}[] = {{{names}}};']
    lines.append('')
    return '\n'.join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--c-header', action='store_true', help='print firmware/.../protocol_codes.h')
    args = parser.parse_args(argv)
    if args.c_header:
        sys.stdout.write(c_header())
        return 0
    for c in COMMANDS:
        print(f'{c.name:8} {c.n_args}  {c.help}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
