"""One health rule for every ctsdr node: rate, latency and outcome of recent frames, ROS-free.

Shaped like diagnostic_updater's FrequencyStatus: the node calls `accepted()` or
`refused()` once per input frame (from any thread), and `report()` on its /diagnostics
timer. The report's level tells the truth about what the node does *now*:

- ERROR when every frame of the last `window_s` seconds was refused (a node that
  receives and publishes nothing is the worst failure in a lab: it looks alive);
- WARN when some were refused, naming the last reason, or when no frame came for
  `stale_timeout_s` (None: silence is normal for this input, e.g. a stopped instrument);
- OK otherwise.

Refusals older than `window_s` age out, so a node that recovered reports OK again.
ROS-free so it is tested without DDS; `ctsdr_shape.ros_node.diagnostic_status` turns a
report into a diagnostic_msgs/DiagnosticStatus.

Key style, for every node's /diagnostics values: lowercase words, the unit in square
brackets (`rate [Hz]`, `latency p95 [ms]`), counts without a unit, one counter per
reason as `<counter> <reason>` (`refused implausible_strain`, `drop bad_stamp`).
The keys this task writes:

| key | meaning |
|---|---|
| `rate [Hz]` | frames (accepted + refused) per second over the window |
| `accepted in window`, `refused in window` | counts over the last `window [s]` |
| `window [s]` | the window length |
| `accepted total`, `refused total` | since start |
| `last refusal` | reason and detail of the latest refusal, or `none` |
| `latency mean [ms]`, `latency p95 [ms]`, `latency max [ms]` | accepted frames of the window |
| `age mean [ms]`, `age p95 [ms]`, `age max [ms]` | accepted frames of the window that said their age |
| `age clock` | `agrees`, or `disagrees` when an age is below -`AGE_FUTURE_S` or above `AGE_PLAUSIBLE_S` |

Latency is the node's own processing time (input to output). Age is how old the data is
when the node publishes it: the node's wall clock at publish minus the header stamp, which
is the instrument's acquisition time. That needs the instrument's clock and the node's
to agree (NTP/PTP on the lab network); when an age is negative (data from the future) or
older than any live chain could make it (a replayed bag, an unsynchronised instrument),
`age clock` says `disagrees` and the age figures measure the clock offset, not the chain.
"""
from __future__ import annotations

import collections
import enum
import math
import re
import threading
import time
from dataclasses import dataclass
from typing import Callable, Iterable, NamedTuple


# Lowercase words (a reason after the first word keeps its underscores), then optionally a
# unit in brackets. The first word has no underscore, so an identifier-style key with its
# unit glued on (`shape_age_s`, `trip_cause`) does not pass.
KEY_PATTERN = re.compile(r'^[a-z0-9./-]+( [a-z0-9_./-]+)*( \[[^\]]+\])?$')


class Level(enum.IntEnum):
    """Same numbers as diagnostic_msgs/DiagnosticStatus levels."""

    OK = 0
    WARN = 1
    ERROR = 2
    STALE = 3


@dataclass(frozen=True)
class HealthReport:
    """What a node puts on /diagnostics: a level, one line saying why, and key/values."""

    level: Level
    message: str
    values: dict[str, str]


class LatencySummary(NamedTuple):
    """Milliseconds; every figure is NaN when there were no samples."""

    count: int  # type: ignore[assignment]  # shadows tuple.count; kept for its readers
    mean_ms: float
    median_ms: float
    p95_ms: float
    max_ms: float


def summarize_ms(samples_s: Iterable[float]) -> LatencySummary:
    """Mean, median, p95 (nearest rank below) and max of durations in seconds, in ms.

    The one place benchmarks and nodes compute these figures, so they agree.
    """
    ordered = sorted(float(s) for s in samples_s)
    if not ordered:
        return LatencySummary(0, math.nan, math.nan, math.nan, math.nan)
    n = len(ordered)
    middle = n // 2
    median = ordered[middle] if n % 2 else 0.5 * (ordered[middle - 1] + ordered[middle])
    p95 = ordered[int(0.95 * (n - 1))]
    return LatencySummary(n, 1e3 * sum(ordered) / n, 1e3 * median, 1e3 * p95, 1e3 * ordered[-1])


def worst(*levels: Level) -> Level:
    return Level(max(levels))


AGE_FUTURE_S = 0.002      # a stamp this far ahead of the node's clock: the clocks disagree
AGE_PLAUSIBLE_S = 10.0    # older than this at publish: replayed or unsynchronised, not live


class _Event(NamedTuple):
    t_s: float
    refused: bool
    latency_s: float
    age_s: float = math.nan


class FrameHealth:
    """Sliding-window health of one input stream. Thread-safe; all times are `clock()` s."""

    def __init__(self, *, what: str = 'frames', window_s: float = 5.0,
                 stale_timeout_s: float | None = 1.0,
                 clock: Callable[[], float] = time.monotonic,
                 max_events: int = 100_000) -> None:
        if not (math.isfinite(window_s) and window_s > 0.0):
            raise ValueError(f'window_s = {window_s}: expected > 0')
        if stale_timeout_s is not None and not stale_timeout_s > 0.0:
            raise ValueError(f'stale_timeout_s = {stale_timeout_s}: expected > 0 or None')
        self.what = what
        self.window_s = float(window_s)
        self.stale_timeout_s = stale_timeout_s
        self._clock = clock
        self._lock = threading.Lock()
        # bounded: a flood of frames cannot grow memory; the rate then reads low, not wrong
        self._events: collections.deque[_Event] = collections.deque(maxlen=max_events)
        self._started_s = clock()
        self._last_s: float | None = None
        self.accepted_total = 0
        self.refused_total = 0
        self._last_refusal = ''

    def accepted(self, latency_s: float | None = None, *, age_s: float | None = None,
                 now: float | None = None) -> None:
        """One frame went through; `latency_s` is how long it took (input to output),
        `age_s` how old its data was at publish (wall clock minus header stamp)."""
        t = self._clock() if now is None else now
        with self._lock:
            self._events.append(_Event(t, False, math.nan if latency_s is None else latency_s,
                                       math.nan if age_s is None else float(age_s)))
            self._last_s = t
            self.accepted_total += 1

    def refused(self, reason: str, detail: str = '', *, now: float | None = None) -> None:
        """One frame was refused (dropped, counted) for `reason`."""
        t = self._clock() if now is None else now
        with self._lock:
            self._events.append(_Event(t, True, math.nan))
            self._last_s = t
            self.refused_total += 1
            self._last_refusal = f'{reason}: {detail}' if detail else reason

    def report(self, *, now: float | None = None) -> HealthReport:
        t = self._clock() if now is None else now
        with self._lock:
            horizon = t - self.window_s
            while self._events and self._events[0].t_s < horizon:
                self._events.popleft()
            events = list(self._events)
            last_s, last_refusal = self._last_s, self._last_refusal
            accepted_total, refused_total = self.accepted_total, self.refused_total
        refused = sum(1 for e in events if e.refused)
        span = max(min(self.window_s, t - self._started_s), 1e-9)
        rate_hz = len(events) / span
        latency = summarize_ms(e.latency_s for e in events
                               if not e.refused and not math.isnan(e.latency_s))
        window = f'{self.window_s:g} s'
        if (self.stale_timeout_s is not None
                and (last_s is None or t - last_s > self.stale_timeout_s)):
            level = Level.WARN
            message = (f'no {self.what} yet' if last_s is None
                       else f'no {self.what} for {t - last_s:.1f} s')
        elif events and refused == len(events):
            level = Level.ERROR
            message = f'all {refused} {self.what} of the last {window} refused ({last_refusal})'
        elif refused:
            level = Level.WARN
            message = (f'{refused} of {len(events)} {self.what} of the last {window} refused '
                       f'({last_refusal})')
        else:
            level = Level.OK
            message = f'{rate_hz:.1f} Hz' if events else f'no {self.what}'
        values = {
            'rate [Hz]': f'{rate_hz:.2f}',
            'accepted in window': str(len(events) - refused),
            'refused in window': str(refused),
            'window [s]': f'{self.window_s:g}',
            'accepted total': str(accepted_total),
            'refused total': str(refused_total),
            'last refusal': last_refusal or 'none',
        }
        if latency.count:
            values['latency mean [ms]'] = f'{latency.mean_ms:.3f}'
            values['latency p95 [ms]'] = f'{latency.p95_ms:.3f}'
            values['latency max [ms]'] = f'{latency.max_ms:.3f}'
        ages = [e.age_s for e in events if not e.refused and not math.isnan(e.age_s)]
        if ages:
            # summarize_ms sorts, so negative ages (clock disagreement) summarise too
            age = summarize_ms(ages)
            values['age mean [ms]'] = f'{age.mean_ms:.3f}'
            values['age p95 [ms]'] = f'{age.p95_ms:.3f}'
            values['age max [ms]'] = f'{age.max_ms:.3f}'
            agrees = min(ages) >= -AGE_FUTURE_S and max(ages) <= AGE_PLAUSIBLE_S
            values['age clock'] = 'agrees' if agrees else 'disagrees'
        return HealthReport(level, message, values)
