"""sim_stage and the firmware answer every frame alike (differential test, hypothesis).

Both back-ends get the same byte stream: valid and invalid commands, duplicated and skipped
sequence numbers, corrupted checksums, out-of-band bytes. Every reply and every status line
must be the same. Motion is kept out (speeds below the minimum are always refused), so the
comparison does not depend on timing; motion is compared by the protocol suite. Then bursts
(sent without waiting for replies, as a hostile or hurried host would): the same replies and
events, the same final state, and status requests coalesced by both.
"""
from __future__ import annotations

from typing import Iterator

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ctsdr_drive import protocol as P
from drive_backends import RawPort, make_backend

pytestmark = pytest.mark.firmware

SETUP = (('RESET',), ('ZERO',), ('LIM', 0, P.TRAVEL_STEPS), ('WDT', 5000), ('JOYLOCK', 0), ('DSTOP',))
STATUS_FLAGS = P.Flag.HOMED | P.Flag.JOY_LOCKED      # the others follow the drill ramp in time


@pytest.fixture(scope='module')
def pair() -> Iterator[tuple[RawPort, RawPort]]:
    backends = [make_backend('sim'), make_backend('firmware')]
    ports = [RawPort(b.port) for b in backends]
    try:
        yield ports[0], ports[1]
    finally:
        for port in ports:
            port.close()
        for b in backends:
            b.close()


slow_speed = st.integers(-5, P.MIN_SPEED_SPS - 1)       # always SPEED_LIMIT: nothing moves
any_int = st.one_of(st.integers(-40000, 40000), st.sampled_from([0, 1, -1, 2**31 - 1, -(2**31) + 1]))
command = st.one_of(
    st.tuples(st.sampled_from(['HB', 'Q', 'STOP', 'HOLD', 'RESUME', 'ZERO', 'DSTOP', 'ESTOP', 'RESET'])),
    st.tuples(st.just('LIM'), any_int, any_int),
    st.tuples(st.just('WDT'), any_int),
    st.tuples(st.just('JOYLOCK'), st.integers(-1, 2)),
    st.tuples(st.just('DRILL'), st.integers(-10, P.MAX_RPM + 10), st.integers(-1, P.MAX_RPM_RAMP + 1)),
    st.tuples(st.sampled_from(['MOVA', 'MOVR']), any_int, slow_speed, any_int),
    st.tuples(st.sampled_from(['MOVA', 'MOVR']), any_int, any_int, st.integers(-5, P.MIN_ACCEL_SPS2 - 1)),
    st.tuples(st.just('JOG'), slow_speed, any_int),
    st.tuples(st.just('HOME'), slow_speed),
    st.tuples(st.sampled_from(['FOO', 'mova', 'HELLO', ''])),
    st.tuples(st.just('MOVR'), any_int),                         # wrong arity
)
step = st.tuples(command, st.sampled_from(['next'] * 6 + ['same', 'skip', 'corrupt', 'oob_status',
                                                          'oob_estop']))


def _exchange(port: RawPort, data: bytes, seq: int | None) -> list:
    """Send `data`; return what came back up to its reply (or up to a status line), normalised."""
    port.send(data)
    if seq is not None:
        last = port.wait(lambda x: isinstance(x, P.Resend) or (
            isinstance(x, (P.Ack, P.Rejected)) and x.seq == seq), 2.0)
    else:
        last = port.wait(lambda x: isinstance(x, P.Status), 2.0)
    lines = port.got + [last]
    port.got = []
    return [_normal(x) for x in lines]


def _normal(line):
    if isinstance(line, P.Status):
        return ('st', line.state, line.position_steps, line.rpm_target, line.alarm, line.limits,
                line.flags & STATUS_FLAGS)
    return line


def _frame(seq: int, cmd: tuple) -> bytes:
    payload = ' '.join([f'N{seq}', *map(str, cmd)]).rstrip(' ') if cmd[0] else f'N{seq}'
    return P.seal(payload)


@settings(max_examples=25, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(steps=st.lists(step, min_size=1, max_size=10))
def test_sim_stage_and_firmware_answer_alike(pair, steps) -> None:
    for port in pair:
        port.hello()
        for i, cmd in enumerate(SETUP, start=1):
            port.send(P.encode_frame(i, *cmd))
            port.wait(lambda x, i=i: isinstance(x, (P.Ack, P.Rejected)) and x.seq == i, 2.0)
        port.got.clear()
    seq = len(SETUP)
    for cmd, mode in steps:
        if mode == 'oob_status':
            data, n = bytes([P.OOB_STATUS]), None
        elif mode == 'oob_estop':
            data, n = bytes([P.OOB_ESTOP, P.OOB_STATUS]), None
        else:
            n = {'next': P.next_seq(seq), 'same': seq, 'skip': P.next_seq(P.next_seq(seq)),
                 'corrupt': P.next_seq(seq)}[mode]
            data = _frame(n, cmd)
            if mode == 'corrupt':
                data = data[:-3] + (b'00' if data[-3:-1] != b'00' else b'FF') + b'\n'
        answers = [_exchange(port, data, n) for port in pair]
        assert answers[0] == answers[1], f'{data!r}: sim {answers[0]} != firmware {answers[1]}'
        last = answers[0][-1] if answers[0] else None
        if isinstance(last, (P.Ack, P.Rejected)) and not (
                isinstance(last, P.Rejected) and last.code is P.ErrorCode.SEQUENCE):
            seq = last.seq
    final = [_exchange(port, bytes([P.OOB_STATUS]), None) for port in pair]
    assert final[0] == final[1], f'final state: sim {final[0]} != firmware {final[1]}'


# --- bursts: what a host sends without waiting for replies ----------------------------------------
# The firmware answers bursts in its own time (its TX ring drains at 115200 baud, a frame waits
# until its reply fits, status lines for '?' are coalesced); sim_stage models the same ring. The
# two must give the same replies, done and alarm lines in the same order, the same final status,
# and both must coalesce a status burst. `{n}` is replaced by the next sequence numbers in turn.
X18, HOLD = bytes([P.OOB_ESTOP]), bytes([P.OOB_HOLD])


def _frames(first: int, *commands: tuple) -> bytes:
    out, seq = b'', first
    for cmd in commands:
        out += P.encode_frame(seq, *cmd)
        seq = P.next_seq(seq)
    return out


BURSTS = {
    'status burst then e-stop at idle': lambda s: (b'?' * 100 + X18 + b'?' * 5, s, False),
    'frames back to back with status requests': lambda s: (
        b'?'.join(P.encode_frame(s + i, 'HB') for i in range(10)) + b'?' * 20, s + 10, False),
    'stop bytes inside frames': lambda s: (
        P.encode_frame(s, 'HB')[:3] + b'?' + HOLD + P.encode_frame(s, 'HB')[3:]
        + P.encode_frame(s + 1, 'MOVR', 400, 1000, 4000)[:5] + X18
        + P.encode_frame(s + 1, 'MOVR', 400, 1000, 4000)[5:]
        + P.encode_frame(s + 2, 'RESUME'), s + 3, False),
    'framed estop with the last seq and with a stale one': lambda s: (
        P.encode_frame(s - 1, 'ESTOP') + P.encode_frame(s, 'RESET') + P.encode_frame(s - 5, 'ESTOP'),
        s + 1, False),
    'status burst mid-move then e-stop': lambda s: (
        _frames(s, ('DRILL', 320, 2000), ('MOVR', 20000, 2000, 20000)) + b'?' * 50 + X18, s + 2, True),
    'moves of no length: ok before done': lambda s: (
        _frames(s, ('MOVR', 0, 1000, 1000), ('MOVA', 0, 1000, 1000), ('JOG', -1000, 1000)), s + 3, False),
    'a long line without a newline, NUL and high-bit bytes, then frames': lambda s: (
        b'A' * 700 + b'\n' + b'N1 H\x00B*00\n' + bytes(range(0x80, 0x100)) + b'\n'
        + P.encode_frame(s, 'HB'), s + 1, False),
    # (no RESUME in the burst: whether the hold's ramp has ended by then is a matter of timing)
    'hold under a status burst, then e-stop': lambda s: (
        P.encode_frame(s, 'MOVR', 20000, 2000, 20000) + b'?' * 30 + HOLD + b'?' * 30 + X18, s + 1, True),
}


def _burst_answer(port: RawPort, data: bytes, q_seq: int, moved: bool) -> tuple[list, tuple, int]:
    """Send the burst, then a Q; the non-status lines, the final status and the status count."""
    port.send(data)
    port.send(P.encode_frame(q_seq, 'Q'))
    last = port.wait(lambda x: x == P.Ack(q_seq), 5.0)
    lines = port.got + [last]
    port.got = []
    statuses = [x for x in lines if isinstance(x, P.Status)]
    final = statuses[-1]
    norm = (final.state, final.alarm, final.rpm_target, final.limits, final.flags & STATUS_FLAGS)
    if not moved:
        norm += (final.position_steps, final.speed_sps)
    return [x for x in lines if not isinstance(x, P.Status)], norm, len(statuses)


@pytest.mark.parametrize('name', list(BURSTS))
def test_sim_stage_and_firmware_answer_bursts_alike(pair, name: str) -> None:
    answers = []
    for port in pair:
        port.hello()
        for i, cmd in enumerate(SETUP, start=1):
            port.send(P.encode_frame(i, *cmd))
            port.wait(lambda x, i=i: isinstance(x, (P.Ack, P.Rejected)) and x.seq == i, 2.0)
        port.got.clear()
        data, q_seq, moved = BURSTS[name](len(SETUP) + 1)
        answers.append(_burst_answer(port, data, q_seq, moved))
        port.send(X18)                      # whatever moves stops before the next case
    (sim_lines, sim_final, sim_n), (fw_lines, fw_final, fw_n) = answers
    assert sim_lines == fw_lines, f'{name}: sim {sim_lines} != firmware {fw_lines}'
    assert sim_final == fw_final, f'{name}: final status sim {sim_final} != firmware {fw_final}'
    requested = BURSTS[name](len(SETUP) + 1)[0].count(b'?') + 1
    if requested > 50:                      # a burst longer than the TX ring holds: coalesced
        assert sim_n < requested / 2 and fw_n < requested / 2, (sim_n, fw_n)
    assert sim_n >= 1 and fw_n >= 1
