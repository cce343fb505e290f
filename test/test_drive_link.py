"""DriveLink against sim_stage's injected faults: lost and late replies, unplug, device-side garbage."""
from __future__ import annotations

import time
from typing import Iterator

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ctsdr_drive import protocol as P
from ctsdr_drive.link import DriveLink
from ctsdr_drive.protocol import Alarm, DriveError, ErrorCode, State
from ctsdr_drive.sim_stage import SimStage
from drive_backends import wait_for


@pytest.fixture
def sim() -> Iterator[SimStage]:
    s = SimStage()
    try:
        yield s
    finally:
        s.close()


@pytest.fixture
def link(sim: SimStage) -> Iterator[tuple[DriveLink, list]]:
    events: list = []
    lost: list[str] = []
    lk = DriveLink(sim.port, reply_timeout_s=0.1, retries=3, on_event=events.append, on_lost=lost.append)
    lk.open()
    lk.handshake()
    lk.command('ZERO')
    lk.lost_events = lost
    try:
        yield lk, events
    finally:
        lk.close()


def _assert_idle_at(lk: DriveLink, position_steps: int) -> None:
    """What the device did is over: a status asked for now (answered after everything sent
    before it) shows it standing at `position_steps`, so no second execution is running."""
    lk.command('Q')
    assert lk.last_status.state is State.IDLE and lk.last_status.speed_sps == 0
    assert lk.last_status.position_steps == position_steps


def test_lost_reply_is_retried_and_the_move_runs_once(sim: SimStage, link) -> None:
    lk, events = link
    sim.drop_replies(1)
    ack = lk.command('MOVR', 400, 2000, 40000)
    # one drop means at least one retry; a retry answered later than 0.1 s on a loaded box
    # is retried again. That the move still runs once is asserted below.
    assert lk.stats.retries >= 1
    assert wait_for(lambda: P.Done(ack.seq, ErrorCode.OK) in events, 2.0)
    _assert_idle_at(lk, 400)
    assert sim.physical.steps_emitted == 400
    assert sum(isinstance(e, P.Done) for e in events) == 1


def test_late_reply_is_retried_and_the_move_runs_once(sim: SimStage, link) -> None:
    lk, events = link
    sim.delay_replies(0.15)
    ack = lk.command('MOVR', 400, 2000, 40000)
    sim.delay_replies(0.0)
    assert lk.stats.retries >= 1
    assert wait_for(lambda: P.Done(ack.seq, ErrorCode.OK) in events, 2.0)
    lk.command('HB')                                # the late duplicate oks do not confuse it
    _assert_idle_at(lk, 400)
    assert sim.physical.steps_emitted == 400


def test_late_hello_answers_are_not_taken_for_a_reset(sim: SimStage) -> None:
    hello_answers: list[bytes] = []                 # 'ok 0': one per HELLO, after its banner
    lk = DriveLink(sim.port, reply_timeout_s=0.1,
                   on_raw=lambda line, _t: hello_answers.append(line)
                   if P.parse_device_line(line) == P.Ack(0) else None)
    lk.open()
    try:
        sim.delay_replies(0.15)                     # the first HELLO is answered too late
        lk.handshake()
        sim.delay_replies(0.0)
        hellos = lk.stats.frames_sent
        assert hellos >= 2
        assert wait_for(lambda: len(hello_answers) >= hellos, 2.0)   # every late banner has arrived
        lk.command('HB')
        assert lk.is_open and lk.stats.unexpected_banners == 0
    finally:
        lk.close()


def test_unanswered_hellos_do_not_hide_a_later_reset(sim: SimStage) -> None:
    """HELLOs lost in the bootloader are never answered; a reset banner after them still counts."""
    lk = DriveLink(sim.port, reply_timeout_s=0.1)
    lk.open()
    try:
        lk.handshake()                              # the boot banner is out of the way
        sim.drop_replies(4)                         # two HELLOs lost: banner + ok 0 each
        lk.handshake()
        assert lk.stats.frames_sent >= 4            # 1 + two lost + the answered one (+ late)
        lk.command('HB')
        sim.reset()
        assert wait_for(lambda: lk.lost_reason is not None, 1.0)    # no frame needed to see it
        assert 'reset' in lk.lost_reason and lk.stats.unexpected_banners == 1
    finally:
        lk.close()


def test_handshake_waits_out_a_booting_board(sim: SimStage) -> None:
    """A real Nano resets when the port opens and says nothing for about 1.5 s (bootloader)."""
    import threading
    sim.drop_replies(10**6)
    spoke: list[float] = []

    def boot_done() -> None:
        spoke.append(time.monotonic())     # first: the handshake may end right after the next
        sim.drop_replies(0)
    threading.Timer(1.0, boot_done).start()
    lk = DriveLink(sim.port)
    lk.open()
    try:
        t0 = time.monotonic()
        # 5 s, not just above the 1.5 s boot: a loaded box may fire the 1 s timer late
        assert lk.handshake(timeout_s=5.0).protocol == P.PROTOCOL_VERSION
        t_done = time.monotonic()
        # waited the silence out, and was done soon after the board spoke (from when it
        # did, not from t0: the timer's own lateness is not the link's)
        assert t_done - t0 >= 1.0 and spoke and t_done - spoke[0] < 1.5 and lk.is_open
        lk.command('HB')
    finally:
        lk.close()


def test_a_failing_callback_does_not_stop_the_reader(sim: SimStage) -> None:
    def broken(_status, _t) -> None:
        raise RuntimeError('bug in a status callback')
    lk = DriveLink(sim.port, on_status=broken)
    lk.open()
    try:
        lk.handshake()
        for _ in range(3):
            lk.command('Q')
        assert lk.stats.callback_errors == 3 and 'bug in a status callback' in lk.stats.last_callback_error
        assert lk.is_open
    finally:
        lk.close()


def test_silent_device_is_a_lost_link(sim: SimStage, link) -> None:
    lk, _ = link
    sim.drop_replies(100)
    with pytest.raises(DriveError, match='no reply to HB .* after 4 attempts'):
        lk.command('HB')
    assert lk.lost_reason is not None and lk.lost_events


def test_reset_with_lost_banner_is_caught_by_the_sequence_check(sim: SimStage, link) -> None:
    lk, _ = link
    lk.command('MOVR', 8000, 2000, 20000)
    assert wait_for(lambda: sim.physical.steps_emitted > 100, 2.0)
    sim.drop_replies(1)
    sim.reset()                                     # the banner is lost on the way
    with pytest.raises(DriveError, match='SEQUENCE'):
        lk.command('HB')
    assert lk.lost_reason is not None and 'sequence' in lk.lost_reason
    steps = sim.physical.steps_emitted
    assert not sim.model.motion.running             # the reset stopped it: no step can follow
    assert sim.physical.steps_emitted == steps


def test_reset_that_cuts_a_line_is_still_seen_by_its_banner(sim: SimStage, link) -> None:
    """The board resets while a status line is half sent: the banner must not be glued to it."""
    lk, _ = link
    sim.inject_garbage(b'st MOVING p=12')           # the first half of a line, then the reset
    sim.reset()
    assert wait_for(lambda: lk.lost_reason is not None, 2.0)
    assert 'reset' in lk.lost_reason and lk.stats.unexpected_banners == 1


def test_unplug_mid_move_stops_and_reconnect_finds_a_fresh_board(sim: SimStage, link) -> None:
    lk, _ = link
    lk.command('DRILL', 320, 2000)
    lk.command('MOVR', 8000, 2000, 20000)
    assert wait_for(lambda: sim.physical.steps_emitted > 100, 2.0)
    sim.unplug()
    assert wait_for(lambda: lk.lost_reason is not None, 2.0)
    stopped = sim.physical.steps_emitted
    assert not sim.model.motion.running             # power lost: no step can follow
    assert sim.physical.steps_emitted == stopped < 8000 and sim.physical.drill_output_rpm == 0
    lk.close()
    with pytest.raises(DriveError, match='cannot open'):
        lk.open()
    sim.replug()
    lk.open()
    lk.handshake()
    lk.command('Q')
    assert (lk.last_status.state, lk.last_status.alarm) == (State.ALARM, Alarm.NOT_HOMED)


@settings(max_examples=40, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(st.binary(min_size=1, max_size=200))
def test_garbage_from_the_device_is_counted_never_obeyed(sim: SimStage, link, garbage: bytes) -> None:
    lk, events = link
    n_events = len(events)
    sim.inject_garbage(garbage + b'\n')
    lk.command('Q')
    assert lk.is_open and lk.last_status.state is State.IDLE
    assert all(not isinstance(e, P.Done) for e in events[n_events:])
