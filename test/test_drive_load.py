"""Stops act at once whatever the link is doing: the firmware in simavr (and sim_stage alike).

Issue 7: the e-stop byte, the hold byte and the button were handled in the main loop, which
blocked on a full TX buffer, so a burst of `?` delayed a stop by 70 ms and a longer one tripped
the AVR watchdog. Each case is asserted on what the stage and the drill physically did, timed
in the back-end's clock: simulated time for the firmware (deterministic, so its bound is the
protocol's 1 ms), the wall clock for sim_stage (a loaded machine: generous bounds).
"""
from __future__ import annotations

import time
from typing import Iterator

import pytest

from ctsdr_drive import protocol as P
from ctsdr_drive.protocol import Alarm, ErrorCode, State
from drive_backends import RawPort, make_backend, wait_for

BACKENDS = ['sim', pytest.param('firmware', marks=pytest.mark.firmware)]
# How late a stop may act after its byte or press: the protocol's 1 ms in simulated time;
# sim_stage runs on the wall clock of a thread that a loaded 2-core machine can delay.
LATENCY_S = {'firmware': 0.001, 'sim': 0.05}


@pytest.fixture(params=BACKENDS)
def backend(request: pytest.FixtureRequest) -> Iterator[object]:
    b = make_backend(request.param)
    try:
        yield b
    finally:
        b.close()


@pytest.fixture
def raw(backend) -> Iterator[RawPort]:
    r = RawPort(backend.port)
    r.hello()
    try:
        yield r
    finally:
        r.close()


def frames(raw: RawPort, *commands: tuple, first_seq: int = 1) -> int:
    """Send each frame and wait for its ok; returns the last seq used."""
    seq = first_seq - 1
    for cmd in commands:
        seq = P.next_seq(seq)
        raw.send(P.encode_frame(seq, *cmd))
        raw.wait(lambda x, s=seq: x == P.Ack(s), 3.0)
    return seq


def moving(backend, raw: RawPort, *, drill: bool = True, steps: int = 20000, speed: int = 2000,
           accel: int = 20000, first_seq: int = 1) -> int:
    """Zeroed, watchdog long enough for a silent host, drill on, a move under way; returns its seq."""
    setup = [('ZERO',), ('WDT', 5000)] + ([('DRILL', 320, 2000)] if drill else [])
    seq = frames(raw, *setup, ('MOVR', steps, speed, accel), first_seq=first_seq)
    assert wait_for(lambda: backend.probe().steps > 600, 3.0)     # past the ramp: cruising
    return seq


def fresh_status(raw: RawPort) -> P.Status:
    """A status line asked for now (older ones, e.g. from a burst, are dropped first)."""
    time.sleep(0.05)
    raw.pump()
    raw.got = [x for x in raw.got if not isinstance(x, P.Status)]
    raw.send(bytes([P.OOB_STATUS]))
    return raw.wait(lambda x: isinstance(x, P.Status), 3.0)


def no_reset_since_hello(raw: RawPort) -> None:
    """Still the same boot: homed and not in an MCU_WATCHDOG alarm (the board reset otherwise)."""
    s = fresh_status(raw)
    assert P.Flag.HOMED in s.flags and s.alarm is not Alarm.MCU_WATCHDOG, s


@pytest.mark.parametrize('burst', [16, 100, 2000])
def test_estop_byte_behind_a_status_burst_stops_at_once(backend, raw, burst: int) -> None:
    seq = moving(backend, raw)
    raw.send(b'?' * burst + bytes([P.OOB_ESTOP]))
    assert raw.wait(lambda x: isinstance(x, P.Done), 5.0) == P.Done(seq, ErrorCode.ESTOPPED)
    time.sleep(0.1)
    p = backend.probe()
    bound = LATENCY_S[backend.name]
    assert p.last_step_t - p.last_estop_byte_t <= bound, 'the stage ran on after the e-stop byte'
    assert p.drill_off_t - p.last_estop_byte_t <= bound and not p.drill_on
    assert p.steps < 20000
    no_reset_since_hello(raw)
    assert fresh_status(raw).state is State.ESTOP


def test_estop_button_during_a_status_burst_stops_at_once(backend, raw) -> None:
    seq = moving(backend, raw)
    raw.send(b'?' * 15)
    assert wait_for(lambda: raw.ser.in_waiting > 0, 2.0)          # the board is answering them
    backend.set_estop_button(True)
    assert raw.wait(lambda x: isinstance(x, P.Done), 5.0) == P.Done(seq, ErrorCode.ESTOPPED)
    time.sleep(0.1)
    p = backend.probe()
    bound = LATENCY_S[backend.name]
    assert p.last_step_t - p.estop_press_t <= bound and p.drill_off_t - p.estop_press_t <= bound
    assert not p.drill_on


def test_a_press_shorter_than_a_tick_still_latches_the_estop(backend, raw) -> None:
    """Pressed and released before anything looked at the pin: the firmware's pin-change
    interrupt read a released pin and did nothing, sim_stage looked at the level once per 1 ms
    tick; both missed the press and the move went on. Any change from released now latches."""
    seq = moving(backend, raw)
    backend.pulse_estop_button()
    assert raw.wait(lambda x: isinstance(x, P.Done), 2.0) == P.Done(seq, ErrorCode.ESTOPPED)
    time.sleep(0.05)
    p = backend.probe()
    bound = LATENCY_S[backend.name]
    assert p.last_step_t - p.estop_press_t <= bound and p.drill_off_t - p.estop_press_t <= bound
    assert not p.drill_on
    assert fresh_status(raw).state is State.ESTOP                   # latched, button released


def test_a_board_that_boots_with_the_button_pressed_is_in_estop(backend, raw) -> None:
    """No press edge at boot, yet the button is pressed: ESTOP (not a NOT_HOMED that ZERO
    would unlock with the button still pressed); RESET once released, then NOT_HOMED."""
    backend.set_estop_button(True)
    backend.reset()
    time.sleep(0.3)
    raw.hello()
    s = fresh_status(raw)
    assert s.state is State.ESTOP and s.alarm is Alarm.NOT_HOMED, s
    raw.send(P.encode_frame(1, 'ZERO'))
    assert raw.wait(lambda x: isinstance(x, (P.Ack, P.Rejected))) == P.Rejected(1, ErrorCode.LOCKED)
    backend.set_estop_button(False)
    frames(raw, ('RESET',), first_seq=2)
    s = fresh_status(raw)
    assert s.state is State.ALARM and s.alarm is Alarm.NOT_HOMED, s


def test_hold_byte_behind_a_status_burst_decelerates_at_once(backend, raw) -> None:
    speed, accel, steps = 2000, 20000, 2400
    seq = moving(backend, raw, drill=False, steps=steps, speed=speed, accel=accel)
    raw.send(b'?' * 16 + bytes([P.OOB_HOLD]))
    assert wait_for(lambda: backend.probe().t - backend.probe().last_step_t > 0.15, 3.0)
    p = backend.probe()
    # from the byte on: the ramp down from v to the 100 steps/s start speed, no more
    ramp_s = (speed - P.MIN_SPEED_SPS) / accel
    ramp_steps = (speed ** 2 - P.MIN_SPEED_SPS ** 2) / (2 * accel)
    late_s = LATENCY_S[backend.name]
    assert p.last_step_t - p.last_hold_byte_t <= ramp_s + late_s
    assert p.steps - p.steps_at_hold <= ramp_steps + speed * late_s + 5
    assert fresh_status(raw).state is State.HOLD
    assert not [x for x in raw.got if isinstance(x, P.Done)]       # held, not ended
    frames(raw, ('RESUME',), first_seq=seq + 1)
    assert raw.wait(lambda x: isinstance(x, P.Done), 5.0) == P.Done(seq, ErrorCode.OK)
    assert backend.probe().steps == steps


def test_stop_bytes_behind_a_frame_flood_that_fills_the_receive_buffer(backend, raw) -> None:
    """40 Q frames sent at once take 5 ms of replies each: the firmware's 128-byte receive ring
    fills, its reserve for stop bytes too (20 of them), and they still act at once."""
    speed, accel = 2000, 20000
    seq = moving(backend, raw, drill=False, steps=20000, speed=speed, accel=accel)
    flood = b''.join(P.encode_frame(seq + i, 'Q') for i in range(1, 41))
    raw.send(flood + bytes([P.OOB_HOLD]) * 20)
    assert wait_for(lambda: backend.probe().t - backend.probe().last_step_t > 0.15, 3.0)
    p = backend.probe()
    ramp_steps = (speed ** 2 - P.MIN_SPEED_SPS ** 2) / (2 * accel)
    first_hold_steps = p.steps_at_hold     # (the harness keeps the last '!'; all came at once)
    assert p.steps - first_hold_steps <= ramp_steps + speed * LATENCY_S[backend.name] + 5
    assert wait_for(lambda: fresh_status(raw).state is State.HOLD, 2.0)
    raw.hello()
    frames(raw, ('DRILL', 320, 2000), ('RESUME',))
    assert wait_for(lambda: backend.probe().t - backend.probe().last_step_t < 0.01, 2.0)
    raw.send(flood + bytes([P.OOB_ESTOP]) * 20)
    assert raw.wait(lambda x: isinstance(x, P.Done), 5.0) == P.Done(seq, ErrorCode.ESTOPPED)
    time.sleep(0.1)
    p = backend.probe()
    first_x18 = p.last_estop_byte_t - 19 * 10 / P.BAUD_RATE       # 20 bytes back to back
    assert p.last_step_t - first_x18 <= LATENCY_S[backend.name] and not p.drill_on
    assert wait_for(lambda: fresh_status(raw).state is State.ESTOP, 2.0)
    no_reset_since_hello(raw)


@pytest.mark.parametrize('burst', [64, 2000])
def test_status_bursts_mid_move_neither_reset_the_board_nor_lose_a_step(backend, raw, burst: int) -> None:
    seq = moving(backend, raw, drill=False, steps=3000, speed=4000, accel=40000)
    raw.send(b'?' * burst)                                          # 2000: 0.17 s of bytes
    assert raw.wait(lambda x: isinstance(x, P.Done), 5.0) == P.Done(seq, ErrorCode.OK)
    statuses = [x for x in raw.got if isinstance(x, P.Status)]
    assert 1 <= len(statuses) <= burst                              # coalesced, never none
    assert backend.probe().steps == 3000
    no_reset_since_hello(raw)


def test_any_flood_of_input_keeps_the_board_running(backend, raw) -> None:
    """Garbage lines, over-long lines, frames out of sequence, full-length frames, at full rate."""
    seq = moving(backend, raw, drill=False, steps=4500, speed=4000, accel=40000)   # outlasts the flood
    import random
    rng = random.Random(7)
    safe = [b for b in range(256) if b not in (P.OOB_ESTOP, P.OOB_HOLD)]
    flood = bytearray()
    for i in range(120):
        kind = i % 4
        if kind == 0:
            flood += bytes(rng.choice(safe) for _ in range(rng.randint(1, 90))) + b'\n'
        elif kind == 1:
            flood += P.encode_frame(9000 + i, 'HB')                # out of sequence: err 2
        elif kind == 2:
            flood += P.seal('N9 MOVA 12345678 1234567 1234567 ' + '0' * 10) + b'?' * 8
        else:
            flood += b'x' * 200 + b'\n'                              # over-long: rs
    raw.send(bytes(flood))
    assert raw.wait(lambda x: isinstance(x, P.Done), 8.0) == P.Done(seq, ErrorCode.OK)
    assert backend.probe().steps == 4500
    raw.got.clear()
    no_reset_since_hello(raw)
    nxt = P.next_seq(seq)
    raw.send(P.encode_frame(nxt, 'HB'))                             # and frames still work
    raw.wait(lambda x: x == P.Ack(nxt), 3.0)


def test_a_long_line_the_device_does_not_answer_yet_never_stalls_its_input(backend, raw) -> None:
    """1000 bytes and no newline: the device says nothing until the line ends, and must still
    take every byte that follows (simavr's uart_pty stopped feeding the UART when its buffer
    held bytes and the firmware had nothing to send: the board went deaf, and any test that
    sent a long line checked a deaf board)."""
    raw.send(b'A' * 1000)
    time.sleep(0.3)                                                 # 87 ms of bytes, and silence
    raw.send(b'\n' + P.encode_frame(1, 'HB'))
    assert raw.wait(lambda x: isinstance(x, (P.Ack, P.Resend)), 3.0) == P.Resend(1)
    raw.wait(lambda x: x == P.Ack(1), 3.0)


@pytest.mark.parametrize('flood', [b'?' * 40, b'N9 HB*00\n' * 4, b'A' * 40, P.seal('N12345 HB') * 3],
                         ids=['status', 'bad checksum', 'endless line', 'five-digit seq'])
def test_a_flood_that_is_no_valid_frame_never_keeps_a_move_alive(backend, raw, flood: bytes) -> None:
    """Status requests, lines failing their checksum, an endless line, a five-digit seq: none of
    them is a frame from a live host, so none feeds the communication watchdog."""
    seq = frames(raw, ('ZERO',), ('WDT', 250), ('DRILL', 320, 2000), ('MOVR', 20000, 2000, 20000))
    t_last = backend.probe().last_line_t
    deadline = time.monotonic() + 0.8                               # 3 x the watchdog time
    while time.monotonic() < deadline:                               # about line rate
        raw.send(flood)
        time.sleep(len(flood) / 11520)
        raw.pump()
    assert raw.wait(lambda x: isinstance(x, P.Done), 3.0) == P.Done(seq, ErrorCode.WATCHDOG)
    p = backend.probe()
    assert not p.drill_on
    assert 0.2 < p.drill_off_t - t_last < 0.6                       # the 250 ms, not the flood
    assert p.steps < 20000


def test_framed_estop_acts_whatever_its_seq(backend, raw) -> None:
    seq = moving(backend, raw)
    raw.send(P.encode_frame(seq, 'ESTOP'))                          # the seq of the MOVR: a "retry"
    assert raw.wait(lambda x: isinstance(x, P.Done), 2.0) == P.Done(seq, ErrorCode.ESTOPPED)
    assert raw.wait(lambda x: isinstance(x, (P.Ack, P.Rejected))) == P.Ack(seq)   # the cached reply
    time.sleep(0.05)
    p = backend.probe()
    assert not p.drill_on and backend.probe().steps == p.steps < 20000
    backend.clear()
    seq = moving(backend, raw, first_seq=frames(raw, ('RESET',), first_seq=seq + 1) + 1)
    raw.send(P.encode_frame(P.next_seq(seq + 5), 'ESTOP'))         # out of sequence
    assert raw.wait(lambda x: isinstance(x, P.Done), 2.0) == P.Done(seq, ErrorCode.ESTOPPED)
    assert raw.wait(lambda x: isinstance(x, (P.Ack, P.Rejected))).code is ErrorCode.SEQUENCE
    assert not backend.probe().drill_on


def _banner_after_reset(backend, raw: RawPort) -> tuple[bytes, bytes]:
    """Reset while the board is sending: the raw bytes before the banner and the banner line."""
    raw.send(b'?' * 20)
    data = bytearray()
    deadline = time.monotonic() + 2.0
    while b'st ' not in data and time.monotonic() < deadline:     # a status line is on its way
        data += raw.ser.read(raw.ser.in_waiting or 1)
    backend.reset()
    deadline = time.monotonic() + 3.0
    while time.monotonic() < deadline:
        data += raw.ser.read(raw.ser.in_waiting or 1)
        if b'ctsdr proto' in data and b'\n' in data[data.index(b'ctsdr proto'):]:
            break
    start = data.index(b'ctsdr proto')
    return bytes(data[:start]), bytes(data[start:data.index(b'\n', start) + 1])


def test_boot_banner_starts_on_a_fresh_line_after_a_cut_one(backend, raw) -> None:
    cut_seen = False
    for _ in range(3):
        before, banner = _banner_after_reset(backend, raw)
        assert before.endswith(b'\n'), f'banner glued to {before[-40:]!r}'
        assert isinstance(P.parse_device_line(banner), P.Banner)
        cut_seen = cut_seen or not before.endswith(b'\n\n')
        if cut_seen or backend.name == 'sim':      # sim_stage never cuts a line
            break
        raw.hello()
    assert cut_seen or backend.name == 'sim', 'the reset never cut a line: nothing was proven'


@pytest.mark.firmware
def test_firmware_uart_runs_at_115200_baud() -> None:
    """A reply leaves at 11,520 bytes/s (simavr takes the rate when UBRR0 is written, so the
    sketch must set U2X first, as the core does; the other order halved it)."""
    backend = make_backend('firmware')
    raw = RawPort(backend.port)
    try:
        raw.hello()
        for seq in range(1, 4):
            raw.send(P.encode_frame(seq, 'HB'))
            raw.wait(lambda x, s=seq: x == P.Ack(s))
            time.sleep(0.02)
            p = backend.probe()
            # last_line_t is when the newline entered simavr's UART FIFO, from where the UART
            # delivers the frame at the baud rate: frame and reply at 10 bits a byte, + handling
            wire_s = (len(P.encode_frame(seq, 'HB')) + len(P.seal(f'ok {seq}'))) * 10 / P.BAUD_RATE
            assert p.last_tx_t - p.last_line_t <= wire_s + 0.0005
    finally:
        raw.close()
        backend.close()


@pytest.mark.firmware
def test_firmware_sequence_wraps_from_9999_to_1() -> None:
    """On the firmware itself (issue 8, review finding 9). Sending 9997 frames first would take
    10 s of simulated time, so the harness sets the firmware's last_seq to 9997, as those frames
    would have left it; everything after that is ordinary frames."""
    backend = make_backend('firmware')
    raw = RawPort(backend.port)
    try:
        raw.hello()
        frames(raw, ('HB',))                                        # a reply cached for seq 1
        backend.poke('last_seq', 9997, 2)
        assert frames(raw, ('HB',), ('ZERO',), first_seq=9998) == 9999
        raw.send(P.encode_frame(9999, 'ZERO'))                      # a retry across the wrap point
        assert raw.wait(lambda x: isinstance(x, (P.Ack, P.Rejected, P.Resend))) == P.Ack(9999)
        raw.send(P.seal('N10000 HB'))                               # five digits: not a frame
        assert raw.wait(lambda x: isinstance(x, (P.Ack, P.Rejected, P.Resend))) == P.Resend(1)
        raw.send(P.encode_frame(0, 'HB'))                           # 0 is HELLO's alone
        assert raw.wait(lambda x: isinstance(x, (P.Ack, P.Rejected))) == P.Rejected(0, ErrorCode.SEQUENCE)
        assert frames(raw, ('Q',), first_seq=1) == 1                # 9999 -> 1
        raw.send(P.encode_frame(9999, 'HB'))                        # the old number is stale now
        assert raw.wait(lambda x: isinstance(x, (P.Ack, P.Rejected))) == P.Rejected(9999, ErrorCode.SEQUENCE)
        assert frames(raw, ('HB',), first_seq=2) == 2
    finally:
        raw.close()
        backend.close()
