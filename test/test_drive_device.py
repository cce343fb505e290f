"""The protocol test-suite over real pseudo-terminals, against sim_stage AND the firmware in simavr.

Every assertion about motion or the drill is made on what the back-end physically did (STEP
edges, drill output), not on what the device reports.
"""
from __future__ import annotations

import math
import time
from typing import Iterator

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ctsdr_drive import protocol as P
from ctsdr_drive.link import DriveLink
from ctsdr_drive.protocol import Alarm, DriveError, ErrorCode, State
from drive_backends import RawPort, make_backend, wait_for

BACKENDS = ['sim', pytest.param('firmware', marks=pytest.mark.firmware)]
# Extra time a device-side stop may take on the back-end's clock when the host is loaded.
# The firmware's times are simavr's simulated time: host load cannot stretch them. sim_stage
# runs on the wall clock in a thread of this process, and its 1 ms tick (which checks the
# watchdog) can be starved for a few hundred ms on a loaded 2-core box.
TICK_SLACK_S = {'sim': 0.25, 'firmware': 0.0}


@pytest.fixture(params=BACKENDS)
def backend(request: pytest.FixtureRequest) -> Iterator[object]:
    b = make_backend(request.param)
    try:
        yield b
    finally:
        b.close()


class Events(list):
    def done(self, seq: int) -> P.Done | None:
        return next((e for e in self if isinstance(e, P.Done) and e.seq == seq), None)


@pytest.fixture
def link(backend) -> Iterator[tuple[DriveLink, Events]]:
    events = Events()
    lk = DriveLink(backend.port, on_event=events.append)
    lk.open()
    lk.handshake()
    try:
        yield lk, events
    finally:
        lk.close()


def status(lk: DriveLink) -> P.Status:
    lk.command('Q')
    assert lk.last_status is not None
    return lk.last_status


def keep_alive_until(lk: DriveLink, condition, timeout_s: float) -> bool:
    """Heartbeats every 50 ms while waiting (the comm watchdog is armed during motion)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        lk.command('HB')
        time.sleep(0.05)
    return bool(condition())


def unlocked(lk: DriveLink) -> None:
    lk.command('ZERO')
    # Tests that are not about the watchdog must not trip it when the machine is loaded.
    lk.command('WDT', 1000)
    assert status(lk).state is State.IDLE


@pytest.fixture
def raw(backend) -> Iterator[RawPort]:
    r = RawPort(backend.port)
    r.hello()
    try:
        yield r
    finally:
        r.close()


# --- handshake and lock-out -----------------------------------------------------------------------

def test_banner_and_boots_locked(backend, link) -> None:
    lk, _ = link
    assert lk.banner.protocol == P.PROTOCOL_VERSION and lk.banner.steps_per_mm == P.STEPS_PER_MM
    s = status(lk)
    assert (s.state, s.alarm) == (State.ALARM, Alarm.NOT_HOMED)
    for cmd, args in (('MOVR', (400, 1000, 4000)), ('JOG', (1000, 4000)), ('DRILL', (320, 640))):
        with pytest.raises(DriveError, match='LOCKED'):
            lk.command(cmd, *args)
    time.sleep(0.1)
    p = backend.probe()
    assert p.steps == 0 and not p.drill_on


# --- framing: checksum, sequence, duplicates -------------------------------------------------------

def test_checksum_error_gets_resend_and_executes_nothing(backend, raw) -> None:
    good = P.encode_frame(1, 'ZERO')
    bad = good[:-3] + (b'00' if good[-3:-1] != b'00' else b'11') + b'\n'
    raw.send(bad)
    assert raw.wait(lambda x: isinstance(x, (P.Resend, P.Ack, P.Rejected))) == P.Resend(1)
    raw.send(b'N1 ' + b'9' * 80 + b'\n')             # over-long line: discarded whole
    assert raw.wait(lambda x: isinstance(x, (P.Resend, P.Ack, P.Rejected))) == P.Resend(1)
    raw.send(P.encode_frame(1, 'Q'))
    raw.wait(lambda x: x == P.Ack(1))
    statuses = [x for x in raw.got if isinstance(x, P.Status)]
    assert statuses and statuses[-1].state is State.ALARM       # the corrupted ZERO did not run
    assert backend.probe().steps == 0


def test_sequence_errors_are_refused(backend, raw) -> None:
    raw.send(P.encode_frame(5, 'ZERO'))
    assert (raw.wait(lambda x: isinstance(x, (P.Ack, P.Rejected, P.Resend)))
            == P.Rejected(5, ErrorCode.SEQUENCE))
    raw.send(P.encode_frame(1, 'HB'))
    assert raw.wait(lambda x: isinstance(x, (P.Ack, P.Rejected))) == P.Ack(1)
    raw.send(P.encode_frame(3, 'HB'))
    assert raw.wait(lambda x: isinstance(x, (P.Ack, P.Rejected))) == P.Rejected(3, ErrorCode.SEQUENCE)


def test_retried_frame_is_answered_again_but_executed_once(backend, raw) -> None:
    raw.send(P.encode_frame(1, 'ZERO'))
    raw.wait(lambda x: x == P.Ack(1))
    raw.send(P.encode_frame(2, 'WDT', 2000))
    raw.wait(lambda x: x == P.Ack(2))
    move = P.encode_frame(3, 'MOVR', 400, 2000, 40000)
    raw.send(move)
    raw.wait(lambda x: x == P.Ack(3))
    raw.send(move)                                  # the host's retry after a "lost" ok
    raw.wait(lambda x: x == P.Ack(3))
    raw.wait(lambda x: x == P.Done(3, ErrorCode.OK), 3.0)
    raw.send(move)                                  # even after the move finished
    raw.wait(lambda x: x == P.Ack(3))
    time.sleep(0.2)
    raw.pump()
    assert not [x for x in raw.got if isinstance(x, P.Done)]
    assert backend.probe().steps == 400
    bad = P.encode_frame(4, 'MOVR', 1, 1, 1)       # a rejected frame is replayed as rejected
    raw.send(bad)
    assert raw.wait(lambda x: isinstance(x, (P.Ack, P.Rejected))) == P.Rejected(4, ErrorCode.SPEED_LIMIT)
    raw.send(bad)
    assert raw.wait(lambda x: isinstance(x, (P.Ack, P.Rejected))) == P.Rejected(4, ErrorCode.SPEED_LIMIT)


@pytest.mark.parametrize('payload, code', [
    ('N1 MOVE 1 2 3', ErrorCode.UNKNOWN_COMMAND),
    ('N1 MOVR 1 2', ErrorCode.BAD_ARGUMENT),
    ('N1 MOVR 1 2 x', ErrorCode.BAD_ARGUMENT),
    ('N1 MOVR 1  2 3', ErrorCode.BAD_ARGUMENT),
    ('N1 MOVR 2147483648 600 4000', ErrorCode.BAD_ARGUMENT),
    ('N1 WDT 10', ErrorCode.BAD_ARGUMENT),
    ('N1 JOYLOCK 2', ErrorCode.BAD_ARGUMENT),
    ('N1 RESUME', ErrorCode.NOT_HELD),
])
def test_bad_commands_get_their_error_code(backend, raw, payload: str, code: ErrorCode) -> None:
    raw.send(P.seal(payload))
    assert raw.wait(lambda x: isinstance(x, (P.Ack, P.Rejected, P.Resend))) == P.Rejected(1, code)


# --- limits ----------------------------------------------------------------------------------------

def test_soft_speed_and_rpm_limits_enforced_by_device(backend, link) -> None:
    lk, _ = link
    unlocked(lk)
    lk.command('LIM', 0, 4000)
    for args, code in (((4001, 1000, 4000), 'SOFT_LIMIT'), ((-1, 1000, 4000), 'SOFT_LIMIT'),
                       ((100, P.MAX_SPEED_SPS + 1, 4000), 'SPEED_LIMIT'),
                       ((100, 1000, P.MAX_ACCEL_SPS2 + 1), 'SPEED_LIMIT'),
                       ((100, P.MIN_SPEED_SPS - 1, 4000), 'SPEED_LIMIT')):
        with pytest.raises(DriveError, match=code):
            lk.command('MOVA', *args)
    with pytest.raises(DriveError, match='SOFT_LIMIT'):
        lk.command('MOVR', -1, 1000, 4000)
    with pytest.raises(DriveError, match='SOFT_LIMIT'):
        lk.command('LIM', 0, P.TRAVEL_STEPS + 1)
    with pytest.raises(DriveError, match='RPM_LIMIT'):
        lk.command('DRILL', P.MAX_RPM + 1, 100)
    with pytest.raises(DriveError, match='RPM_LIMIT'):
        lk.command('DRILL', 320, 0)
    time.sleep(0.1)
    p = backend.probe()
    assert p.steps == 0 and not p.drill_on
    lk.command('JOG', 4000, 40000)                  # a jog stops at the soft limit
    assert keep_alive_until(lk, lambda: lk.last_status is not None and status(lk).state is State.IDLE, 5.0)
    assert backend.probe().steps == 4000 and status(lk).position_steps == 4000


@pytest.mark.slow
def test_move_10mm_at_1_5mm_s_is_exact_and_takes_the_trapezoid_time(backend, link) -> None:
    lk, events = link
    unlocked(lk)
    steps = round(10.00 * P.STEPS_PER_MM)
    speed, accel = round(1.5 * P.STEPS_PER_MM), 4000          # 1.5 mm/s, 10 mm/s^2
    t0 = backend.probe().t
    ack = lk.command('MOVR', steps, speed, accel)
    assert keep_alive_until(lk, lambda: events.done(ack.seq) is not None, 12.0)
    assert events.done(ack.seq).code is ErrorCode.OK
    p = backend.probe()
    assert p.steps == steps and p.position_steps == 2000 + steps
    assert status(lk).position_steps == steps
    # Trapezoid from the ramp's start speed: T = d/v + (v - v0)^2 / (a v)
    v0 = P.MIN_SPEED_SPS
    model_s = steps / speed + (speed - v0) ** 2 / (accel * speed)
    measured_s = p.last_step_t - p.first_step_t
    assert measured_s == pytest.approx(model_s, rel=0.01, abs=0.02)
    # t0 is read before the host sends the command: the host's scheduling is in it
    assert p.first_step_t - t0 < 1.0


# --- stop, hold, resume, home, drill --------------------------------------------------------------

def test_a_move_of_no_length_is_answered_ok_before_its_done(backend, raw) -> None:
    """MOVR 0, MOVA to where the stage is, JOG at the limit it runs towards: finished at once,
    yet `ok` (accepted) comes first and `done` (finished) after it, as for every move."""
    raw.send(P.encode_frame(1, 'ZERO'))
    raw.wait(lambda x: x == P.Ack(1))
    for seq, cmd in ((2, ('MOVR', 0, 1000, 1000)), (3, ('MOVA', 0, 1000, 1000)),
                     (4, ('JOG', -1000, 1000))):
        raw.send(P.encode_frame(seq, *cmd))
        done = P.Done(seq, ErrorCode.OK)
        assert wait_for(lambda done=done: raw.pump() or done in raw.got, 2.0), raw.got
        assert P.Ack(seq) in raw.got[:raw.got.index(done)], f'{cmd}: done before ok: {raw.got}'
        raw.got.clear()


def test_stop_hold_resume(backend, link) -> None:
    lk, events = link
    unlocked(lk)
    ack = lk.command('MOVR', 2000, 2000, 20000)
    assert keep_alive_until(lk, lambda: backend.probe().steps > 200, 2.0)
    lk.send_oob(P.OOB_HOLD)
    assert keep_alive_until(lk, lambda: status(lk).state is State.HOLD and status(lk).speed_sps == 0, 2.0)
    held_at = backend.probe().steps
    time.sleep(0.2)
    assert backend.probe().steps == held_at < 2000 and events.done(ack.seq) is None
    lk.command('RESUME')
    assert keep_alive_until(lk, lambda: events.done(ack.seq) is not None, 3.0)
    assert events.done(ack.seq).code is ErrorCode.OK and backend.probe().steps == 2000
    ack = lk.command('JOG', -2000, 20000)
    assert keep_alive_until(lk, lambda: backend.probe().steps > 2200, 2.0)
    lk.command('STOP')
    assert keep_alive_until(lk, lambda: events.done(ack.seq) is not None, 2.0)
    assert events.done(ack.seq).code is ErrorCode.STOPPED
    s = status(lk)
    assert s.state is State.IDLE and 0 < s.position_steps < 2000
    assert backend.probe().position_steps == 2000 + s.position_steps


def test_framed_mova_hold_and_estop(backend, link) -> None:
    lk, events = link
    unlocked(lk)
    ack = lk.command('MOVA', 1200, 4000, 40000)
    assert keep_alive_until(lk, lambda: events.done(ack.seq) is not None, 2.0)
    assert events.done(ack.seq).code is ErrorCode.OK
    assert status(lk).position_steps == 1200 and backend.probe().steps == 1200
    ack = lk.command('MOVA', 200, 2000, 20000)
    assert keep_alive_until(lk, lambda: backend.probe().steps > 1400, 2.0)
    lk.command('HOLD')
    assert keep_alive_until(lk, lambda: status(lk).state is State.HOLD and status(lk).speed_sps == 0, 2.0)
    with pytest.raises(DriveError, match='BUSY'):
        lk.command('MOVA', 0, 2000, 20000)
    lk.command('ESTOP')
    assert wait_for(lambda: events.done(ack.seq) is not None, 1.0)
    assert events.done(ack.seq).code is ErrorCode.ESTOPPED and status(lk).state is State.ESTOP
    held_at = backend.probe().steps
    with pytest.raises(DriveError, match='LOCKED'):
        lk.command('RESUME')
    lk.command('RESET')
    ack = lk.command('MOVA', 200, 4000, 40000)      # nothing was remembered: a fresh move
    assert keep_alive_until(lk, lambda: events.done(ack.seq) is not None, 2.0)
    assert status(lk).position_steps == 200
    assert backend.probe().steps == held_at + (1200 - (held_at - 1200)) - 200


def test_home_finds_the_min_switch(backend, link) -> None:
    lk, events = link
    lk.command('WDT', 1000)
    ack = lk.command('HOME', 4000)                  # allowed while locked: it is the way out
    assert keep_alive_until(lk, lambda: events.done(ack.seq) is not None, 3.0)
    assert events.done(ack.seq).code is ErrorCode.OK
    s = status(lk)
    assert (s.state, s.alarm, s.position_steps) == (State.IDLE, Alarm.NONE, 0)
    assert P.Flag.HOMED in s.flags and P.LimitBit.MIN in s.limits
    assert backend.probe().position_steps == 0     # stopped at the switch: no overtravel
    lk.command('MOVR', 400, 2000, 20000)           # and it may now move away from it


def test_drill_ramps_and_stops(backend, link) -> None:
    lk, _ = link
    unlocked(lk)
    lk.command('DRILL', 320, 1600)
    assert keep_alive_until(lk, lambda: status(lk).rpm == 320, 2.0)
    assert backend.probe().drill_on
    lk.command('DSTOP')
    time.sleep(0.05)
    assert not backend.probe().drill_on and status(lk).rpm == 0


# --- e-stop, watchdog, reset -----------------------------------------------------------------------

def test_estop_byte_mid_move_latches(backend, link) -> None:
    lk, events = link
    unlocked(lk)
    lk.command('DRILL', 320, 2000)
    ack = lk.command('MOVR', 8000, 2000, 20000)
    assert keep_alive_until(lk, lambda: backend.probe().steps > 400, 2.0)
    lk.send_oob(P.OOB_ESTOP)
    assert wait_for(lambda: events.done(ack.seq) is not None, 1.0)
    assert events.done(ack.seq).code is ErrorCode.ESTOPPED
    stopped_at = backend.probe()
    # at once: a controlled stop would take v/a = 100 ms. Measured from when the device got
    # the byte (its own clock), not from a host time read before sending it, which would
    # count the host's write and scheduling (test_drive_load does the same)
    t_estop = stopped_at.last_estop_byte_t
    assert math.isfinite(t_estop), 'the device never saw the e-stop byte'
    assert stopped_at.last_step_t - t_estop < 0.05
    assert stopped_at.drill_off_t - t_estop < 0.05
    time.sleep(0.2)
    after = backend.probe()
    assert after.steps == stopped_at.steps < 8000 and not after.drill_on
    assert status(lk).state is State.ESTOP
    for cmd, args in (('MOVR', (100, 1000, 4000)), ('DRILL', (100, 100)), ('RESUME', ())):
        with pytest.raises(DriveError, match='LOCKED'):
            lk.command(cmd, *args)
    lk.command('RESET')
    assert status(lk).state is State.IDLE           # homed before: position kept
    lk.command('MOVR', 100, 1000, 4000)


def test_estop_button_latches_until_released_and_reset(backend, link) -> None:
    lk, _ = link
    unlocked(lk)
    backend.set_estop_button(True)
    assert keep_alive_until(lk, lambda: status(lk).state is State.ESTOP, 1.0)
    with pytest.raises(DriveError, match='LOCKED'):
        lk.command('RESET')
    backend.set_estop_button(False)
    time.sleep(0.05)
    assert status(lk).state is State.ESTOP          # latched
    lk.command('RESET')
    assert status(lk).state is State.IDLE


def test_watchdog_stops_stage_and_drill_when_host_goes_silent(backend, link) -> None:
    lk, events = link
    unlocked(lk)
    lk.command('WDT', 250)
    lk.command('DRILL', 320, 2000)
    speed, accel = 2000, 20000
    ack = lk.command('MOVR', 20000, speed, accel)
    assert keep_alive_until(lk, lambda: backend.probe().steps > 400, 2.0)
    # silence: nothing more from the host
    assert wait_for(lambda: events.done(ack.seq) is not None, 2.0)
    assert events.done(ack.seq).code is ErrorCode.WATCHDOG
    assert wait_for(lambda: AlarmRaisedSeen(events), 0.5)
    time.sleep(0.1)
    p = backend.probe()
    stop_s = p.last_step_t - p.last_line_t
    drill_s = p.drill_off_t - p.last_line_t
    assert not p.drill_on and p.steps < 20000
    # watchdog time + the controlled stop's ramp ((v - 100)/a, the document) + a loop / tick of
    # slack (+ a starved tick on sim_stage); the lower bound fails an abrupt stop (0.25 s),
    # which the document rules out
    slack = TICK_SLACK_S[backend.name]
    assert 0.25 + 0.8 * (speed - P.MIN_SPEED_SPS) / accel <= stop_s \
        <= 0.25 + speed / accel + 0.05 + slack, stop_s
    assert 0.25 <= drill_s <= 0.30 + slack, drill_s
    s = status(lk)
    assert (s.state, s.alarm) == (State.ALARM, Alarm.COMM_WATCHDOG)
    lk.command('RESET')
    assert status(lk).state is State.IDLE


def test_a_cut_link_mid_move_the_board_stops_itself_and_keeps_its_state(backend, link) -> None:
    """The data link goes away while the board runs on (sim_stage SIGUSR1 / the harness's
    `cut`): no host can stop it, its comm watchdog must; after `restore` it did not reboot."""
    lk, events = link
    unlocked(lk)
    lk.command('WDT', 250)
    lk.command('DRILL', 320, 2000)
    speed, accel = 2000, 20000
    lk.command('MOVR', 20000, speed, accel)
    assert keep_alive_until(lk, lambda: backend.probe().steps > 400, 2.0)
    backend.cut_link()
    assert wait_for(lambda: lk.lost_reason is not None, 2.0)
    lk.close()
    assert wait_for(lambda: not backend.probe().drill_on, 1.0)
    slack = TICK_SLACK_S[backend.name]
    time.sleep(0.05 + speed / accel + slack)
    p = backend.probe()
    stop_s, drill_s = p.last_step_t - p.last_line_t, p.drill_off_t - p.last_line_t
    assert 0.25 <= drill_s <= 0.30 + slack and stop_s <= 0.25 + speed / accel + 0.05 + slack, \
        (drill_s, stop_s)
    assert p.steps < 20000
    backend.restore_link()
    lk.open()
    lk.handshake()
    s = status(lk)
    # the same board: alarm raised by its watchdog, position kept (a power loss would boot
    # into NOT_HOMED with the position unknown)
    assert (s.state, s.alarm) == (State.ALARM, Alarm.COMM_WATCHDOG)
    assert s.position_steps == p.steps
    lk.command('RESET')
    assert status(lk).state is State.IDLE


def test_hellos_alone_do_not_feed_the_watchdog(backend, link) -> None:
    """A host that lost track and only re-handshakes must not keep the stage and drill going."""
    lk, events = link
    unlocked(lk)
    lk.command('WDT', 250)
    lk.command('DRILL', 320, 2000)
    lk.command('MOVR', 20000, 2000, 20000)
    assert keep_alive_until(lk, lambda: backend.probe().steps > 400, 2.0)
    deadline = time.monotonic() + 1.2
    while time.monotonic() < deadline:
        lk.handshake()
        time.sleep(0.05)
    p = backend.probe()
    assert not p.drill_on and p.t - p.last_step_t > 0.3 and p.steps < 20000
    s = status(lk)
    assert (s.state, s.alarm) == (State.ALARM, Alarm.COMM_WATCHDOG)


def test_no_zero_while_the_stage_still_stops_after_a_watchdog_alarm(backend, link) -> None:
    """In ALARM but still decelerating: ZERO would redefine a position that is still changing."""
    lk, events = link
    unlocked(lk)
    lk.command('WDT', 250)
    ack = lk.command('MOVR', 20000, 2000, 2000)      # gentle ramp: most of a second to stop
    assert keep_alive_until(lk, lambda: backend.probe().steps > 800, 3.0)
    assert wait_for(lambda: AlarmRaisedSeen(events), 1.0)
    for cmd, args in (('ZERO', ()), ('LIM', (0, 30000)), ('HOME', (1000,))):
        with pytest.raises(DriveError, match='BUSY'):
            lk.command(cmd, *args)
    assert events.done(ack.seq) is None                 # all refused while it was still stopping


def test_jog_beyond_its_soft_limit_never_runs_the_other_way(backend, link) -> None:
    lk, events = link
    unlocked(lk)
    ack = lk.command('MOVR', 800, 4000, 40000)
    assert keep_alive_until(lk, lambda: events.done(ack.seq) is not None, 3.0)
    lk.command('LIM', 0, 400)                           # the stage is now above soft_hi
    steps = backend.probe().steps
    with pytest.raises(DriveError, match='SOFT_LIMIT'):
        lk.command('JOG', 1000, 4000)                   # + towards soft_hi would mean going down
    time.sleep(0.1)
    assert backend.probe().steps == steps
    assert status(lk).state is State.IDLE


def AlarmRaisedSeen(events: Events) -> bool:
    return P.AlarmRaised(Alarm.COMM_WATCHDOG) in events


def test_reset_mid_move_is_seen_and_nothing_is_resent(backend, link) -> None:
    lk, events = link
    unlocked(lk)
    lk.command('DRILL', 320, 2000)
    lk.command('MOVR', 8000, 2000, 20000)
    assert keep_alive_until(lk, lambda: backend.probe().steps > 200, 2.0)
    backend.reset()
    assert wait_for(lambda: lk.lost_reason is not None, 2.0)
    assert 'reset' in lk.lost_reason
    with pytest.raises(DriveError, match='down'):
        lk.command('HB')
    at_reset = backend.probe().steps
    time.sleep(0.3)
    p = backend.probe()
    assert p.steps == at_reset and not p.drill_on
    lk.close()
    lk.open()
    lk.handshake()
    s = status(lk)
    assert (s.state, s.alarm, s.speed_sps) == (State.ALARM, Alarm.NOT_HOMED, 0)
    time.sleep(0.2)
    assert backend.probe().steps == at_reset


@pytest.fixture(params=BACKENDS)
def near_max_switch(request: pytest.FixtureRequest) -> Iterator[object]:
    # carriage 1400 steps (3.5 mm) below the max switch at power-up
    b = make_backend(request.param, start_steps=P.TRAVEL_STEPS + 400 - 1400)
    try:
        yield b
    finally:
        b.close()


def test_hard_limit_stops_at_the_switch(near_max_switch) -> None:
    backend = near_max_switch
    events = Events()
    lk = DriveLink(backend.port, on_event=events.append)
    lk.open()
    try:
        lk.handshake()
        unlocked(lk)
        lk.command('DRILL', 320, 2000)
        ack = lk.command('MOVR', 4000, 4000, 40000)
        assert keep_alive_until(lk, lambda: events.done(ack.seq) is not None, 3.0)
        assert events.done(ack.seq).code is ErrorCode.LIMIT_HIT
        p = backend.probe()
        assert p.steps == 1400 and p.position_steps == P.TRAVEL_STEPS + 400    # not one step past it
        assert not p.drill_on
        s = status(lk)
        assert (s.state, s.alarm, s.position_steps) == (State.ALARM, Alarm.HARD_LIMIT, 1400)
        assert P.LimitBit.MAX in s.limits
        with pytest.raises(DriveError, match='LOCKED'):
            lk.command('MOVR', -100, 1000, 4000)
        lk.command('RESET')
        ack = lk.command('MOVR', 10, 1000, 4000)        # further into the switch: stopped at once
        assert keep_alive_until(lk, lambda: events.done(ack.seq) is not None, 2.0)
        assert events.done(ack.seq).code is ErrorCode.LIMIT_HIT and backend.probe().steps == 1400
        lk.command('RESET')
        ack = lk.command('MOVR', -400, 2000, 20000)     # away from it: allowed
        assert keep_alive_until(lk, lambda: events.done(ack.seq) is not None, 2.0)
        assert events.done(ack.seq).code is ErrorCode.OK and backend.probe().steps == 1800
    finally:
        lk.close()


def test_unplug_mid_move_is_a_lost_link(backend, link) -> None:
    lk, _ = link
    unlocked(lk)
    lk.command('MOVR', 8000, 2000, 20000)
    assert keep_alive_until(lk, lambda: backend.probe().steps > 200, 2.0)
    backend.unplug()
    assert wait_for(lambda: lk.lost_reason is not None, 2.0)
    with pytest.raises(DriveError, match='down'):
        lk.command('HB')
    lk.close()
    with pytest.raises(DriveError, match='cannot open'):
        lk.open()


def test_joystick_moves_only_when_not_locked(backend, link) -> None:
    lk, _ = link
    unlocked(lk)
    lk.command('JOYLOCK', 1)
    backend.set_joystick(1.0)
    time.sleep(0.2)
    assert backend.probe().steps == 0 and P.Flag.JOY_LOCKED in status(lk).flags
    backend.set_joystick(0.0)
    time.sleep(0.05)
    lk.command('JOYLOCK', 0)
    backend.set_joystick(1.0)
    assert wait_for(lambda: backend.probe().steps > 20, 2.0)
    assert status(lk).state is State.MOVING
    lk.command('STOP')
    assert wait_for(lambda: status(lk).state is State.IDLE, 2.0)


# --- garbage ---------------------------------------------------------------------------------------

@settings(max_examples=12, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(garbage=st.lists(st.binary(min_size=1, max_size=40), min_size=1, max_size=4))
def test_garbage_on_the_line_never_moves_anything(backend, link, garbage: list[bytes]) -> None:
    lk, _ = link
    lk.command('ZERO')                              # unlocked: a valid motion frame would move
    before = backend.probe()
    ser = lk._serial
    for chunk in garbage:
        ser.write(chunk)
    ser.write(b'\n')
    time.sleep(0.05)
    p = backend.probe()
    assert p.steps == before.steps and not p.drill_on
    lk.close()
    lk.open()
    lk.handshake()                                  # and the device still talks
    s = status(lk)
    assert s.speed_sps == 0 and s.rpm == 0
    if s.state is State.ESTOP:                      # 0x18 in the garbage latched an e-stop
        lk.command('RESET')


def test_missing_firmware_tools_are_named(monkeypatch: pytest.MonkeyPatch, tmp_path) -> None:
    """On a developer machine without the Debian packages the skip says what to install."""
    from ctsdr_tools import firmware_sim    # the build lives there; drive_backends re-exports it
    monkeypatch.setattr(firmware_sim, 'ARDUINO_MK', tmp_path / 'Arduino.mk')
    monkeypatch.setattr(firmware_sim, 'SIMAVR_INCLUDE', tmp_path / 'simavr')
    reason = firmware_sim.firmware_missing()
    assert reason is not None
    assert 'arduino-mk' in reason and 'libsimavr-dev' in reason and 'scripts/apt-packages.txt' in reason


@pytest.mark.firmware
def test_firmware_arms_the_avr_watchdog_at_250_ms() -> None:
    backend = make_backend('firmware')
    try:
        wdtcsr = backend.register('wdtcsr')
        wde, wdp = 1 << 3, (wdtcsr & 0b111) | ((wdtcsr >> 2) & 0b1000)
        assert wdtcsr & wde and wdp == 0b0100, f'WDTCSR=0x{wdtcsr:02X}: expected WDE and 250 ms'
    finally:
        backend.close()


def test_documented_edge_cases(backend, raw) -> None:
    """Each rule docs/serial-protocol.md states for the corner cases, on both back-ends."""
    def reply(payload: bytes | str):
        raw.send(payload if isinstance(payload, bytes) else P.seal(payload))
        return raw.wait(lambda x: isinstance(x, (P.Ack, P.Rejected, P.Resend)))
    raw.send(b'\n\r\n')                                         # empty lines: no reply at all
    E = ErrorCode
    cases = [
        ('N1', P.Rejected(1, E.BAD_FRAME)),                     # no command
        ('N2 ', P.Rejected(2, E.BAD_FRAME)),
        ('N3 HB ', P.Rejected(3, E.BAD_ARGUMENT)),              # trailing space: an empty argument
        ('N004 HB', P.Ack(4)),                                  # leading zeros: N004 is N4
        ('N00005 HB', P.Resend(5)),                             # five digits: not a frame
        ('N5 FOO 1', P.Rejected(5, E.UNKNOWN_COMMAND)),         # command before arguments
        ('N6 HB 1', P.Rejected(6, E.BAD_ARGUMENT)),
        ('N7 WDT 49', P.Rejected(7, E.BAD_ARGUMENT)),
        ('N8 WDT 5001', P.Rejected(8, E.BAD_ARGUMENT)),
        ('N9 JOYLOCK -1', P.Rejected(9, E.BAD_ARGUMENT)),
        ('N10 LIM 0 32001', P.Rejected(10, E.SOFT_LIMIT)),
        ('N11 LIM 100 50', P.Rejected(11, E.SOFT_LIMIT)),
        ('N12 LIM 0 30000', P.Ack(12)),                         # LIM is allowed in every alarm
        ('N13 MOVA 100 1 1', P.Rejected(13, E.LOCKED)),         # state before arguments
        ('N14 DRILL 5000 1', P.Rejected(14, E.LOCKED)),
        ('N15 HOME 1', P.Rejected(15, E.SPEED_LIMIT)),          # HOME is allowed in NOT_HOMED
        ('N16 ZERO', P.Ack(16)),
        ('N17 MOVA 00000000000 1000 4000', P.Rejected(17, E.BAD_ARGUMENT)),   # 11 digits
        ('N18 MOVA 99999 1 1', P.Rejected(18, E.SPEED_LIMIT)),  # speed before position
        ('N19 MOVA 99999 01000 04000', P.Rejected(19, E.SOFT_LIMIT)),
        ('N20 HOLD', P.Ack(20)),                                # nothing moves: nothing to hold
        ('N21 ESTOP', P.Ack(21)),
        ('N22 RESUME', P.Rejected(22, E.LOCKED)),               # ESTOP refuses before NOT_HELD
        ('N23 DRILL 100 100', P.Rejected(23, E.LOCKED)),
        ('N24 HOLD', P.Rejected(24, E.LOCKED)),
        ('N25 WDT 50', P.Ack(25)),                              # settings are taken in ESTOP
    ]
    for payload, expected in cases:
        assert reply(payload) == expected, payload
    backend.set_estop_button(True)
    assert reply('N26 RESET') == P.Rejected(26, E.LOCKED)       # button still pressed
    backend.set_estop_button(False)
    assert wait_for(lambda: not (status_raw(raw).limits & P.LimitBit.ESTOP_BUTTON), 1.0)
    assert reply('N27 RESET') == P.Ack(27)
    # the comm watchdog (50 ms): drill on, then silence
    assert reply('N28 DRILL 100 1000') == P.Ack(28)
    assert raw.wait(lambda x: x == P.AlarmRaised(Alarm.COMM_WATCHDOG), 2.0)
    for payload, expected in (('N29 HOME 1', P.Rejected(29, E.LOCKED)),   # not in this alarm
                              ('N30 DRILL 0 1', P.Rejected(30, E.LOCKED)),
                              ('N31 LIM 0 32000', P.Ack(31)),
                              ('N32 ZERO', P.Ack(32))):
        assert reply(payload) == expected, payload
    s = status_raw(raw)
    assert (s.state, s.alarm) == (State.ALARM, Alarm.COMM_WATCHDOG)     # ZERO did not clear it
    assert reply('N33 RESET') == P.Ack(33)
    assert status_raw(raw).state is State.IDLE


def test_n0_hello_ignores_what_follows_the_word(backend, raw) -> None:
    """Rule 2 comes before the argument checks: a handshake with a trailing space, arguments or
    leading zeros is still a handshake (banner, ok 0, numbering restarts)."""
    for payload in ('N0 HELLO 5', 'N0 HELLO ', 'N000 HELLO'):
        for seq in (1, 2):
            raw.send(P.encode_frame(seq, 'HB'))
            raw.wait(lambda x, s=seq: x == P.Ack(s))
        raw._in_hello = True                                        # let its ok 0 through
        try:
            raw.send(P.seal(payload))
            raw.wait(lambda x: x == P.Ack(0))
        finally:
            raw._in_hello = False
        raw.send(P.encode_frame(1, 'HB'))                           # N1 is next again, not stale
        assert raw.wait(lambda x: isinstance(x, (P.Ack, P.Rejected))) == P.Ack(1), payload
        raw.send(P.encode_frame(0, 'HELLO'))
        raw._in_hello = True
        try:
            raw.wait(lambda x: x == P.Ack(0))
        finally:
            raw._in_hello = False
        raw.got.clear()


def status_raw(raw: RawPort) -> P.Status:
    raw.got = [x for x in raw.got if not isinstance(x, P.Status)]
    raw.send(bytes([P.OOB_STATUS]))
    return raw.wait(lambda x: isinstance(x, P.Status))
