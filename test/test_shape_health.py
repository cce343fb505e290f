"""FrameHealth: the one health rule of every node's /diagnostics, on a fake clock."""
from __future__ import annotations

import math
import threading

import pytest

from ctsdr_shape.health import (KEY_PATTERN, DiagnosticsSchedule, FrameHealth, Level,
                                summarize_ms, worst)


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def health(**kwargs) -> tuple[FrameHealth, Clock]:
    clock = Clock()
    return FrameHealth(clock=clock, **kwargs), clock


def test_all_recent_frames_refused_is_an_error_naming_the_reason():
    h, clock = health(what='strain frames')
    for _ in range(20):
        clock.t += 0.032
        h.refused('too_few_gauges', '0 gauges in [0.9, +0.045] m')
    report = h.report()
    assert report.level is Level.ERROR
    assert report.message.startswith('all 20 strain frames of the last 5 s refused')
    assert 'too_few_gauges' in report.message
    assert report.values['refused in window'] == '20'
    assert report.values['accepted in window'] == '0'


def test_some_refused_is_a_warning_and_old_refusals_age_out():
    h, clock = health(window_s=5.0)
    h.refused('implausible_strain')
    for _ in range(10):
        clock.t += 0.1
        h.accepted(0.002)
    report = h.report()
    assert report.level is Level.WARN and report.message.startswith('1 of 11 frames')
    assert 'implausible_strain' in report.message
    for _ in range(60):            # 6 s of good frames: the refusal leaves the window
        clock.t += 0.1
        h.accepted(0.002)
    report = h.report()
    assert report.level is Level.OK
    assert report.values['refused in window'] == '0' and report.values['refused total'] == '1'
    assert report.values['last refusal'] == 'implausible_strain'


def test_silence_past_the_stale_timeout_warns_and_none_disables_it():
    h, clock = health(stale_timeout_s=1.0)
    assert h.report().level is Level.WARN and h.report().message == 'no frames yet'
    h.accepted()
    clock.t += 0.5
    assert h.report().level is Level.OK
    clock.t += 1.0
    report = h.report()
    assert report.level is Level.WARN and report.message == 'no frames for 1.5 s'
    quiet, _ = health(stale_timeout_s=None)
    assert quiet.report().level is Level.OK


def test_rate_and_latency_over_the_window():
    h, clock = health(window_s=2.0)
    clock.t += 10.0                       # long since start: the window is the span
    for i in range(64):                   # 32 Hz for 2 s
        clock.t += 1 / 32
        h.accepted(0.001 * (1 + i % 4))
    v = h.report().values
    assert float(v['rate [Hz]']) == pytest.approx(32.0, abs=0.6)
    assert float(v['latency max [ms]']) == pytest.approx(4.0)
    assert float(v['latency mean [ms]']) == pytest.approx(2.5)
    assert v['window [s]'] == '2'


def test_age_of_published_data_and_whether_the_clocks_agree():
    h, clock = health(window_s=2.0)
    h.accepted(0.001)                     # a node that does not know the age: no age keys
    assert 'age p95 [ms]' not in h.report().values
    for i in range(20):
        clock.t += 0.03
        h.accepted(0.001, age_s=0.002 + 0.001 * (i % 5))
    v = h.report().values
    assert float(v['age max [ms]']) == pytest.approx(6.0)
    assert float(v['age mean [ms]']) == pytest.approx(4.0)
    assert v['age clock'] == 'agrees'
    for key in v:
        assert KEY_PATTERN.match(key), key
    h.accepted(0.001, age_s=-0.5)         # a stamp from the future: clocks disagree
    assert h.report().values['age clock'] == 'disagrees'
    clock.t += 5.0                        # aged out; a replayed bag's hour-old stamp
    h.accepted(0.001, age_s=3600.0)
    v = h.report().values
    assert v['age clock'] == 'disagrees'
    assert float(v['age max [ms]']) == pytest.approx(3.6e6)


def test_the_rate_counts_from_start_until_a_full_window_passed():
    h, clock = health(window_s=5.0)
    for _ in range(10):
        clock.t += 0.1
        h.accepted()
    assert float(h.report().values['rate [Hz]']) == pytest.approx(10.0)


def test_keys_follow_the_one_style():
    h, _ = health()
    h.accepted(0.001)
    for key in h.report().values:
        assert KEY_PATTERN.match(key), key
    for bad in ('input rate (Hz)', 'joint_states_rate_hz ', 'joint_states_rate_hz', 'Rate [Hz]',
                'shape_age_s', 'trip_cause', 'write rate (msg/s)', 'dropped: queue_full'):
        assert not KEY_PATTERN.match(bad)


def test_ticks_from_many_threads_are_all_counted():
    h, _ = health(window_s=1e6)
    threads = [threading.Thread(target=lambda: [h.accepted() for _ in range(1000)])
               for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert h.report().values['accepted total'] == '4000'


def test_bad_options_are_refused():
    with pytest.raises(ValueError, match='window_s'):
        FrameHealth(window_s=0.0)
    with pytest.raises(ValueError, match='stale_timeout_s'):
        FrameHealth(stale_timeout_s=0.0)


def test_summarize_ms():
    s = summarize_ms([0.004, 0.001, 0.002, 0.003])
    assert (s.count, s.mean_ms, s.median_ms, s.max_ms) == (4, 2.5, 2.5, 4.0)
    assert s.p95_ms == 3.0           # nearest rank below: index int(0.95 * 3) = 2
    assert math.isnan(summarize_ms([]).median_ms)
    assert worst(Level.OK, Level.ERROR, Level.WARN) is Level.ERROR


def _simulate(schedule_clock, schedule, *, seconds, frame_hz, stop_frames_at=None,
              timer_phase_s=0.37):
    """Frames at frame_hz (until stop_frames_at) and a fixed-phase 1 s timer that ticks
    up to 2 ms early; returns who published each report, in time order."""
    events = [(timer_phase_s + k - 0.002 * (k % 2), 'timer') for k in range(int(seconds))]
    if frame_hz:
        end = seconds if stop_frames_at is None else stop_frames_at
        events += [(n / frame_hz, 'frame') for n in range(int(end * frame_hz))]
    who = []
    for t, kind in sorted(events):
        schedule_clock[0] = t
        due = schedule.due_after_frame() if kind == 'frame' else schedule.due_on_timer()
        if due:
            who.append((t, kind))
    return who


def test_while_frames_flow_the_data_thread_publishes_every_report():
    """The timer must not win the race it was meant to leave (reviewer: with a 10 % slack
    on the timer alone, it claimed 599 of 600 reports at 31.25 Hz)."""
    now = [0.0]
    schedule = DiagnosticsSchedule(1.0, clock=lambda: now[0])
    who = _simulate(now, schedule, seconds=600, frame_hz=31.25)
    assert [kind for _, kind in who].count('frame') == len(who) >= 580   # 1 s + a frame
    gaps = [b - a for (a, _), (b, _) in zip(who, who[1:])]
    assert 1.0 <= min(gaps) and max(gaps) < 1.0 + 1 / 31.25 + 1e-9   # the period kept


def test_without_frames_the_timer_keeps_the_period_and_takes_over_when_they_stop():
    now = [0.0]
    idle = DiagnosticsSchedule(1.0, clock=lambda: now[0])
    who = _simulate(now, idle, seconds=30, frame_hz=0)
    assert len(who) == 30 and {kind for _, kind in who} == {'timer'}   # early ticks count
    now = [0.0]
    stops = DiagnosticsSchedule(1.0, clock=lambda: now[0])
    who = _simulate(now, stops, seconds=30, frame_hz=31.25, stop_frames_at=10.0)
    frames = [t for t, kind in who if kind == 'frame']
    timers = [t for t, kind in who if kind == 'timer']
    assert max(frames) < 10.0 and min(timers) < 12.0 and len(timers) >= 18


def test_only_one_of_many_threads_asking_at_once_gets_the_report():
    schedule = DiagnosticsSchedule(60.0)
    results: list[bool] = []
    barrier = threading.Barrier(8)

    def ask() -> None:
        barrier.wait()
        results.append(schedule.due_after_frame())

    threads = [threading.Thread(target=ask) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(results) == [False] * 7 + [True]


def test_a_schedule_needs_a_positive_period():
    with pytest.raises(ValueError, match='period_s'):
        DiagnosticsSchedule(0.0)
