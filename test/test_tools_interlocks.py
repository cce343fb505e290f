"""The supervisor's trip logic without ROS: fed with explicit arrival times."""
from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from ctsdr_tools.interlocks import (Arming, Cause, InterlockConfig, InterlockError, Interlocks,
                                    header_stamp_from_cdr, parse_arming)

PERIOD = 0.032      # the interrogator's 31.25 Hz


def make(**overrides) -> Interlocks:
    return Interlocks(InterlockConfig(**overrides))


def stream(il: Interlocks, t0: float, t1: float, *, refuse: set[int] = frozenset(),
           moving: bool = True, tip_error_m: float | None = None) -> float:
    """Strain + shape (unless refused) + joint states every PERIOD; checks every 20 ms."""
    t, k = t0, 0
    next_check = t0
    while t < t1:
        stamp = (1000 + k, 0)
        il.on_strain(t, stamp)
        il.on_joint_state(t, 0.0015 if moving else 0.0, 33.5 if moving else 0.0)
        if k not in refuse:
            il.on_shape(t + 0.002, stamp)
            if tip_error_m is not None:
                il.on_tip_error(t + 0.002, tip_error_m)
        while next_check <= t + PERIOD:
            assert il.check(next_check) is None or il.tripped is not None
            next_check += 0.02
        t += PERIOD
        k += 1
    return t


def test_steady_stream_never_trips() -> None:
    il = make()
    stream(il, 0.0, 10.0, tip_error_m=0.0005)
    assert il.tripped is None and il.trips == 0 and il.track.refused_total == 0


def test_shape_timeout_trips_after_two_checks_only_while_armed() -> None:
    il = make()
    t = stream(il, 0.0, 1.0)
    last = il.track.last_shape_s
    assert il.check(last + 0.099) is None
    assert il.check(last + 0.105) is None            # first sighting: confirm at the next check
    trip = il.check(last + 0.125)
    assert trip is not None and trip.cause is Cause.SHAPE_TIMEOUT
    assert trip.value == pytest.approx(0.125) and trip.limit == 0.1
    assert il.check(t + 1.0) is None and il.trips == 1       # latched: no second trip


def test_a_late_check_neither_trips_nor_counts_as_the_first_of_two() -> None:
    """The supervisor's own stall must not read as the chain's: a check that ran late (its
    thread was held up, shapes may still sit in DDS) cannot confirm, nor start, a trip."""
    il = make()
    stream(il, 0.0, 1.0)
    last = il.track.last_shape_s
    assert il.check(last + 0.105) is None                     # on time: first sighting
    assert il.check(last + 0.300, confirm=False) is None       # late: no trip
    assert il.tripped is None
    il.on_shape(last + 0.301, (5000, 0))                       # what the stall had held back
    assert il.check(last + 0.310) is None and il.tripped is None
    # a late first sighting is not the first of two either
    assert il.check(last + 0.500, confirm=False) is None
    trip_at = last + 0.520
    assert il.check(trip_at) is None                          # the first on-time sighting
    trip = il.check(trip_at + 0.02)
    assert trip is not None and trip.cause is Cause.SHAPE_TIMEOUT


def test_a_checker_starved_for_good_still_trips_on_a_dead_chain() -> None:
    """Late checks excuse a silence only EXCUSED_LATE_CHECKS times in a row: a supervisor
    whose every check runs late would otherwise never trip on a dead shape_node."""
    from ctsdr_tools.interlocks import EXCUSED_LATE_CHECKS
    il = make()
    stream(il, 0.0, 1.0)
    t = il.track.last_shape_s + 0.2                              # shape_node dead since
    for _ in range(EXCUSED_LATE_CHECKS):
        assert il.check(t, confirm=False) is None
        t += 0.05
    assert il.check(t, confirm=False) is None                    # judged again: first sighting
    trip = il.check(t + 0.05, confirm=False)
    assert trip is not None and trip.cause is Cause.SHAPE_TIMEOUT


def test_a_late_check_trips_on_what_did_arrive() -> None:
    """A tip deviation or a faulted interrogator is judged on messages received, which a
    stall of the checker cannot fake: late checks confirm those as any check does."""
    il = make(tip_error_frames=3)
    t = stream(il, 0.0, 1.0, tip_error_m=0.0005)
    for k in range(3):
        il.on_shape(t + 0.001 * k, (5000 + k, 0))
        il.on_tip_error(t + 0.001 * k, 0.0035)
    assert il.check(t + 0.01, confirm=False) is None              # first sighting, late
    trip = il.check(t + 0.02, confirm=False)
    assert trip is not None and trip.cause is Cause.TIP_DEVIATION
    il2 = make()
    t = stream(il2, 0.0, 1.0)
    il2.on_interrogator_state(t, 'disconnected')
    il2.on_shape(t + 0.005, (9000, 0))
    assert il2.check(t + 0.01, confirm=False) is None
    trip = il2.check(t + 0.02, confirm=False)
    assert trip is not None and trip.cause is Cause.INTERROGATOR_LOST


def test_not_armed_while_the_drive_is_still() -> None:
    il = make(disarm_delay_s=0.5)
    stream(il, 0.0, 1.0, moving=False)
    last = il.track.last_shape_s
    for dt in (0.2, 0.3, 0.4, 2.0):
        assert il.check(last + dt) is None
    assert [c.cause for c in il.conditions(last + 2.0)] == [Cause.SHAPE_TIMEOUT]
    il.on_joint_state(last + 2.0, 0.0, 10.0)         # the drill starts on stale shapes:
    assert il.check(last + 2.01).cause is Cause.SHAPE_TIMEOUT    # confirmed while disarmed


def test_stays_armed_after_the_drive_stops_publishing() -> None:
    il = make()
    il.on_joint_state(0.0, 0.0015, 0.0)
    assert il.armed(100.0)                           # last state was moving: still armed
    il.on_joint_state(100.0, 0.0, 0.0)
    assert il.armed(100.4) and not il.armed(100.6)


def test_unknown_joint_velocity_arms() -> None:
    il = make()
    il.on_joint_state(0.0, math.nan, 0.0)
    assert il.track.active


def test_a_not_homed_stage_does_not_arm_but_its_drill_does() -> None:
    # Before homing drive_node publishes the drill joint only. Counting the missing
    # insertion as motion tripped the shape timeout at start-up and e-stopped the homing
    # (no shape can exist before the position is known).
    il = make()
    il.on_joint_state(0.0, math.nan, 0.0, stage_not_homed=True)
    assert not il.track.active
    il.check(0.0)
    assert il.check(0.05) is None
    il.on_joint_state(0.1, math.nan, 33.5, stage_not_homed=True)
    assert il.track.active                       # the drill spinning arms it all the same


def test_always_armed_trips_before_any_shape() -> None:
    il = make(arming=Arming.ALWAYS)
    il.check(0.0)
    trip = il.check(0.02)
    assert trip.cause is Cause.SHAPE_TIMEOUT and trip.value == 'never'


def test_reset_refused_while_the_cause_persists_then_accepted() -> None:
    il = make()
    t = stream(il, 0.0, 1.0)
    il.check(t + 0.2)
    assert il.check(t + 0.22) is not None
    ok, message = il.reset(t + 0.3)
    assert not ok and 'shape_timeout' in message and il.tripped is not None
    t2 = stream(il, t + 1.0, t + 2.0)                # shapes flow again
    ok, message = il.reset(t2)
    assert ok and 'was shape_timeout' in message and il.tripped is None
    assert il.reset(t2) == (True, 'not tripped')


def test_tip_deviation_needs_consecutive_frames_above_the_margin() -> None:
    il = make(tip_error_frames=3)
    t = stream(il, 0.0, 0.5, tip_error_m=0.001)
    for k, error in enumerate((0.0025, 0.0025, 0.001, 0.0025, 0.0025)):
        il.on_shape(t + k * PERIOD, (5000 + k, 0))
        il.on_tip_error(t + k * PERIOD, error)
        il.on_joint_state(t + k * PERIOD, 0.0015, 0.0)
        assert il.check(t + k * PERIOD) is None
    il.on_tip_error(t + 5 * PERIOD, 0.0031)
    il.on_shape(t + 5 * PERIOD, (5005, 0))
    il.check(t + 5 * PERIOD)
    trip = il.check(t + 5 * PERIOD + 0.01)
    assert trip.cause is Cause.TIP_DEVIATION and trip.value == pytest.approx(0.0031)
    assert trip.limit == 0.002


def test_stale_tip_error_neither_trips_nor_blocks_reset() -> None:
    il = make(tip_error_frames=1)
    il.on_tip_error(0.0, 0.01)
    assert [c.cause for c in il.conditions(0.1) if c.cause is Cause.TIP_DEVIATION]
    assert not [c.cause for c in il.conditions(0.6) if c.cause is Cause.TIP_DEVIATION]


def test_nan_tip_error_is_a_deviation() -> None:
    il = make(tip_error_frames=1)
    il.on_tip_error(0.0, math.nan)
    assert [c.value for c in il.conditions(0.01) if c.cause is Cause.TIP_DEVIATION] == \
        ['non-finite']


def test_repeated_refusals_trip_even_though_shapes_keep_coming() -> None:
    il = make(max_refused_frames=3, refused_window_s=1.0)
    stream(il, 0.0, 4.0, refuse={40, 75, 110})        # sparse: never 3 within 1 s
    assert il.tripped is None and il.track.refused_total == 3
    il2 = make(max_refused_frames=3, refused_window_s=1.0)
    stream(il2, 0.0, 2.0, refuse={40, 42, 44})        # every other frame, shapes still flow
    assert il2.tripped is not None and il2.tripped.cause is Cause.STRAIN_REFUSED
    assert il2.track.refused_total == 3


def test_shape_before_its_strain_frame_is_no_refusal() -> None:
    il = make()
    for k in range(20):
        il.on_shape(k * PERIOD, (k, 0))               # shape path delivered first
        il.on_strain(k * PERIOD + 0.001, (k, 0))
    assert il.track.refused_total == 0 and not il.track.pending_strain


def test_frames_before_the_first_shape_or_across_an_outage_are_no_refusals() -> None:
    il = make()
    for k in range(10):                               # shape subscription not matched yet
        il.on_strain(k * PERIOD, (k, 0))
    t = 10 * PERIOD
    il.on_shape(t, (10, 0))
    for k in range(11, 40):                           # shape_node killed: strain goes on
        il.on_strain(k * PERIOD, (k, 0))
    for k in range(40, 50):
        il.on_strain(k * PERIOD, (k, 0))
    il.on_shape(40 * PERIOD + 0.002, (40, 0))          # restarted shape_node's first shape
    il.on_shape(49 * PERIOD + 0.002, (49, 0))          # ... dropped 41..48 catching up
    assert il.track.refused_total == 0 and not il.track.pending_strain
    assert il.track.unmatched_after_outage == 29 + 8
    stream(il, 50 * PERIOD, 4.0, refuse={40, 42, 44})  # a second later refusals count again
    assert il.track.refused_total == 3 and il.tripped.cause is Cause.STRAIN_REFUSED


def test_interrogator_link_lost_and_node_gone() -> None:
    il = make()
    il.on_joint_state(0.0, 0.0015, 0.0)
    il.on_shape(0.0, (1, 0))
    il.on_interrogator_state(0.0, 'measuring')
    il.on_interrogator_publishers(0.0, 1)
    assert il.conditions(0.01) == []
    il.on_interrogator_state(0.02, 'disconnected')
    il.check(0.03)
    trip = il.check(0.05)
    assert trip.cause is Cause.INTERROGATOR_LOST and trip.value == 'disconnected'
    il2 = make()
    il2.on_interrogator_state(0.0, 'measuring')
    il2.on_interrogator_publishers(0.0, 0)
    assert il2.conditions(0.0)[0].value == 'no publisher'


def test_restop_only_when_active_again_well_after_the_stop() -> None:
    il = make(restop_after_s=1.0)
    stream(il, 0.0, 0.5)
    il.check(1.0)
    assert il.check(1.02) is not None
    il.on_joint_state(1.5, 0.0, 20.0)                  # drill still ramping down
    assert not il.restop_due(1.5, last_stop_s=1.02)
    il.on_joint_state(2.5, 0.0, 20.0)                  # someone spun it up again
    assert il.restop_due(2.5, last_stop_s=1.02)
    il.on_joint_state(2.6, 0.0, 0.0)
    assert not il.restop_due(2.6, last_stop_s=1.02)


@pytest.mark.parametrize(('overrides', 'message'), [
    ({'shape_timeout_s': 0.0}, r'shape_timeout_s = 0\.0: expected a finite number > 0'),
    ({'tip_error_margin_m': math.nan}, r'tip_error_margin_m = nan'),
    ({'tip_error_frames': 0}, r'tip_error_frames = 0: expected >= 1'),
    ({'disarm_delay_s': -1.0}, r'disarm_delay_s = -1\.0'),
])
def test_bad_configuration_is_refused_by_name(overrides, message) -> None:
    with pytest.raises(InterlockError, match=message):
        InterlockConfig(**overrides)


def test_bad_arming_is_refused() -> None:
    with pytest.raises(InterlockError, match=r"arming = 'sometimes'"):
        parse_arming('sometimes')
    assert parse_arming('always') is Arming.ALWAYS


@given(sec=st.integers(-2**31, 2**31 - 1), nanosec=st.integers(0, 999_999_999),
       frame_id=st.text(max_size=20))
def test_header_stamp_read_from_serialized_messages(sec, nanosec, frame_id) -> None:
    from nav_msgs.msg import Path
    from rclpy.serialization import serialize_message
    msg = Path()
    msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nanosec
    msg.header.frame_id = frame_id
    assert header_stamp_from_cdr(serialize_message(msg)) == (sec, nanosec)


def test_short_message_is_a_clear_error() -> None:
    with pytest.raises(InterlockError, match='7 bytes: too short'):
        header_stamp_from_cdr(b'\x00\x01\x00\x00abc')
