"""ctsdr_drive.protocol and device_model: codecs, framing and device rules, no transport."""
from __future__ import annotations

import re

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ctsdr_drive import protocol as P
from ctsdr_drive.device_model import DeviceModel
from ctsdr_drive.protocol import Alarm, DriveError, ErrorCode, State
from drive_backends import FIRMWARE_DIR

ints32 = st.integers(min_value=-(2**31) + 1, max_value=2**31 - 1)


def test_checked_in_c_header_matches_the_python_table() -> None:
    header = (FIRMWARE_DIR / 'protocol_codes.h').read_text()
    assert header == P.c_header(), 'regenerate with python -m ctsdr_drive.protocol --c-header'
    defines = dict(re.findall(r'#define (\w+) (\S+)', header))
    for cls, prefix in ((State, 'ST'), (ErrorCode, 'E'), (Alarm, 'AL')):
        for member in cls:
            assert int(defines[f'{prefix}_{member.name}']) == int(member)
    names = re.search(r'STATE_NAMES\[\] = \{(.*)\};', header).group(1)
    assert [n.strip(' "') for n in names.split(',')] == [s.name for s in State]


def test_firmware_uses_only_codes_from_the_header() -> None:
    """The sketch names every code through the generated header, never as a bare number."""
    sketch = (FIRMWARE_DIR / 'ctsdr_drive.ino').read_text()
    commands = re.findall(r'\{"(\w+)", (\d)\}', sketch)
    assert dict((name, int(n)) for name, n in commands) == P.COMMAND_ARGS
    assert '#include "protocol_codes.h"' in sketch
    bare = re.findall(r'return [0-9]+;|\b(?:state|alarm|cause|code) ?[!=]?= ?[0-9]+\b|'
                      r'send_code\([^)]*, [0-9]+\)|raise_alarm\([0-9]+\)', sketch)
    assert bare == [], f'codes as bare numbers in the sketch: {bare}'


@given(seq=st.integers(0, P.SEQ_MODULO - 1), command=st.sampled_from(P.COMMANDS), data=st.data())
def test_frame_round_trip(seq: int, command: P.Command, data: st.DataObject) -> None:
    args = tuple(data.draw(st.lists(st.integers(-99999, 99999), min_size=command.n_args,
                                    max_size=command.n_args)))
    frame = P.encode_frame(seq, command.name, *args)
    assert frame.endswith(b'\n') and len(frame) - 1 <= P.MAX_FRAME_LEN
    assert P.parse_frame_payload(P.unseal(frame, P.MAX_FRAME_LEN)) == P.HostFrame(seq, command.name, args)


@given(payload=st.text(st.characters(min_codepoint=0x20, max_codepoint=0x7E), max_size=60),
       position=st.integers(0, 200), flip=st.integers(1, 255))
def test_any_corrupted_byte_is_caught(payload: str, position: int, flip: int) -> None:
    line = bytearray(P.seal(payload)[:-1])
    i = position % len(line)
    line[i] ^= flip
    try:
        text = P.unseal(bytes(line))
    except DriveError:
        return
    # XOR checksum cannot see a change in the checksum digits that keeps the value (case);
    # anything that passes must be the original payload.
    assert text == payload


@given(st.binary(max_size=200))
def test_device_line_parser_is_total(data: bytes) -> None:
    try:
        P.parse_device_line(data)
    except DriveError:
        pass


@given(st.builds(P.Status, st.sampled_from(State), ints32, st.integers(-5000, 5000), st.integers(0, 1000),
                 st.integers(0, 1000), st.builds(P.LimitBit, st.integers(0, 7)),
                 st.builds(P.Flag, st.integers(0, 31)), st.sampled_from(Alarm)))
def test_status_round_trip(status: P.Status) -> None:
    assert P.parse_device_line(P.format_status(status)) == status


def test_banner_round_trip() -> None:
    b = DeviceModel().banner()
    parsed = P.parse_device_line(b)
    assert isinstance(parsed, P.Banner)
    assert (parsed.protocol, parsed.steps_per_mm, parsed.travel_steps) == (
        P.PROTOCOL_VERSION, P.STEPS_PER_MM, P.TRAVEL_STEPS)


@given(st.lists(st.binary(min_size=0, max_size=30), max_size=20), st.data())
def test_line_assembler_ignores_chunking(lines: list[bytes], data: st.DataObject) -> None:
    clean = [bytes(b for b in ln if b not in (0x0A, 0x0D) and b not in P.OOB_BYTES) for ln in lines]
    stream = b''.join(ln + b'\n' for ln in clean)
    cuts = sorted(data.draw(st.lists(st.integers(0, len(stream)), max_size=10)))
    asm = P.LineAssembler(take_oob=True, max_len=P.MAX_FRAME_LEN)
    out: list = []
    prev = 0
    for cut in cuts + [len(stream)]:
        out += asm.feed(stream[prev:cut])
        prev = cut
    assert out == clean


def test_over_long_line_is_reported_whole() -> None:
    asm = P.LineAssembler(take_oob=True, max_len=P.MAX_FRAME_LEN)
    assert asm.feed(b'x' * 100 + b'\nN1 HB*00\n') == [None, b'N1 HB*00']


@pytest.mark.parametrize('command, args, message', [
    ('MOVE', (), 'unknown command'),
    ('MOVR', (1, 2), 'takes 3 arguments'),
    ('MOVR', (1, 2, 2**31), '32-bit'),
])
def test_encode_refuses_bad_commands(command: str, args: tuple[int, ...], message: str) -> None:
    with pytest.raises(DriveError, match=message):
        P.encode_frame(1, command, *args)


def test_sequence_wraps_and_skips_zero() -> None:
    assert P.next_seq(0) == 1
    assert P.next_seq(P.SEQ_MODULO - 1) == 1


# --- device model with an explicit clock ---------------------------------------------------------

def _lines(out: bytes) -> list[P.DeviceLine]:
    return [P.parse_device_line(ln) for ln in out.split(b'\n') if ln]


def _run(model: DeviceModel, t0: float, seconds: float, dt: float = 0.001) -> tuple[float, bytes]:
    out = bytearray()
    t = t0
    for _ in range(round(seconds / dt)):
        t += dt
        out += model.advance(t, dt)
    return t, bytes(out)


def test_model_move_is_exact_and_takes_the_trapezoid_time() -> None:
    m = DeviceModel()
    assert isinstance(_lines(m.advance(0.0, 0.0))[0], P.Banner)     # boot banner
    assert _lines(m.receive(P.encode_frame(1, 'ZERO'), 0.0)) == [P.Ack(1)]
    assert _lines(m.receive(P.encode_frame(2, 'WDT', 5000), 0.0)) == [P.Ack(2)]
    m.receive(P.encode_frame(3, 'MOVR', 4000, 600, 4000), 0.0)
    t, seq, ticks = 0.0, 3, 0
    out = bytearray()
    while P.Done(3, ErrorCode.OK) not in _lines(bytes(out)) and t < 10:
        t += 0.001
        ticks += 1
        out += m.advance(t, 0.001)
        if ticks % 100 == 0:
            seq = P.next_seq(seq)
            assert _lines(m.receive(P.encode_frame(seq, 'HB'), t)) == [P.Ack(seq)]
    assert m.physical.steps_emitted == 4000 and m.position == 4000
    assert t == pytest.approx(4000 / 600 + 600 / 4000, abs=0.05)


@settings(max_examples=200)
@given(st.binary(max_size=300))
def test_model_garbage_never_moves(garbage: bytes) -> None:
    m = DeviceModel()
    m.receive(P.encode_frame(1, 'ZERO'), 0.0)
    m.receive(garbage, 0.0)
    _run(m, 0.0, 0.05, dt=0.005)
    assert m.physical.steps_emitted == 0 and m.rpm_target == 0 and m.physical.drill_output_rpm == 0


def test_model_failed_homing_stays_locked_through_estop_and_reset() -> None:
    """No switch found: the position is not trusted, and ESTOP + RESET is no way round that."""
    from ctsdr_drive.device_model import Physical
    m = DeviceModel(physical=Physical(start_steps=60000))     # the min switch is out of reach
    frames = [('ZERO',), ('WDT', 5000), ('HOME', 4000)]
    for seq, (cmd, *args) in enumerate(frames, 1):
        assert _lines(m.receive(P.encode_frame(seq, cmd, *args), 0.0))[-1] == P.Ack(seq)
    t, out, seq = 0.0, bytearray(), len(frames)
    while P.Done(3, ErrorCode.HOMING_FAILED) not in _lines(bytes(out)) and t < 15:
        t += 0.001
        out += m.advance(t, 0.001)
        if round(t * 1000) % 1000 == 0:
            seq = P.next_seq(seq)
            m.receive(P.encode_frame(seq, 'HB'), t)
    assert (m.state, m.alarm) == (State.ALARM, Alarm.HOMING_FAILED)
    for cmd in ('ESTOP', 'RESET'):
        seq = P.next_seq(seq)
        m.receive(P.encode_frame(seq, cmd), t)
    assert m.state is State.ALARM and not m.homed
    seq = P.next_seq(seq)
    assert (_lines(m.receive(P.encode_frame(seq, 'MOVR', 400, 1000, 4000), t))
            == [P.Rejected(seq, ErrorCode.LOCKED)])
