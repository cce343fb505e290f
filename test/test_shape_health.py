"""FrameHealth: the one health rule of every node's /diagnostics, on a fake clock."""
from __future__ import annotations

import math
import threading

import pytest

from ctsdr_shape.health import KEY_PATTERN, FrameHealth, Level, summarize_ms, worst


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

