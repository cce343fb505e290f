"""sim_stage and the firmware answer every frame alike (differential test, hypothesis).

Both back-ends get the same byte stream: valid and invalid commands, duplicated and skipped
sequence numbers, corrupted checksums, out-of-band bytes. Every reply and every status line
must be the same. Motion is kept out (speeds below the minimum are always refused), so the
comparison does not depend on timing; motion is compared by the protocol suite.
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
step = st.tuples(command, st.sampled_from(['next'] * 6 + ['same', 'skip', 'corrupt', 'oob_status', 'oob_estop']))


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


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(steps=st.lists(step, min_size=1, max_size=10))
def test_sim_stage_and_firmware_answer_alike(pair, steps) -> None:
    for port in pair:
        port.hello()
        for i, cmd in enumerate(SETUP, start=1):
            port.send(P.encode_frame(i, *cmd))
            port.wait(lambda x: isinstance(x, (P.Ack, P.Rejected)) and x.seq == i, 2.0)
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
