"""Safety interlocks of the supervisor: when to stop the drill and the stage (no ROS here).

The node (`ctsdr_tools.supervisor_node`) feeds `Interlocks` with what arrives and when
(monotonic seconds): shapes, strain frames, tip errors, the interrogator link state and
the drive's joint states. `Interlocks.check(now_s)` says whether to trip; a trip is
latched until `reset(now_s)`, which refuses while any interlock condition still holds.

Why each piece:
- A condition must hold at two consecutive checks before it trips. A timer that fires
  late (the process was not scheduled for a while) runs before the shape messages that
  queued up meanwhile; the second check comes after the executor delivered them, so a
  starved supervisor does not trip on shapes it simply had not read yet.
- Strain frames are matched to shapes by header stamp (shape_node stamps each shape
  with its strain frame's stamp). A frame is refused when a newer shape arrives while it
  is still unmatched; shapes that arrive before their frame (two independent DDS paths)
  are remembered, so they do not count as refusals. Before the first shape, and for one
  `refused_window_s` after shapes resume from a gap longer than the shape timeout
  (shape_node restarting and catching up), unmatched frames are counted apart: that gap
  is the shape timeout's.
- Arming (`Arming.MOTION`): the interlocks act only while the drive moves the stage or
  spins the drill (from `joint_states`), and for `disarm_delay_s` after; a drive that
  stopped publishing keeps its last state, so a lost drive link never disarms them.
"""
from __future__ import annotations

import enum
import math
import struct
from collections import deque
from dataclasses import dataclass, field
from typing import NamedTuple


class InterlockError(ValueError):
    """A supervisor configuration value is out of range (the message names it)."""


class Cause(str, enum.Enum):
    """Why the supervisor tripped (the `cause` of a trip event)."""

    INTERROGATOR_LOST = 'interrogator_lost'
    SHAPE_TIMEOUT = 'shape_timeout'
    STRAIN_REFUSED = 'strain_refused'
    TIP_DEVIATION = 'tip_deviation'


# Judged on silence (what has not arrived): a checker that was itself held up sees silence
# that may be its own stall. The other causes are judged on messages that did arrive.
SILENCE_CAUSES = frozenset({Cause.SHAPE_TIMEOUT, Cause.STRAIN_REFUSED})
# Late checks in a row that may excuse a silence: a checker starved longer than this judges
# silence again, so a dead shape_node still trips (at most this many checks later).
EXCUSED_LATE_CHECKS = 3


class Arming(str, enum.Enum):
    MOTION = 'motion'       # armed while the stage moves or the drill spins
    ALWAYS = 'always'       # armed from start (trips until shapes flow; reset then)


@dataclass(frozen=True)
class InterlockConfig:
    shape_timeout_s: float = 0.100
    tip_error_margin_m: float = 0.002
    tip_error_frames: int = 3
    tip_error_max_age_s: float = 0.5
    max_refused_frames: int = 3
    refused_window_s: float = 1.0
    interrogator_lost_states: tuple[str, ...] = ('disconnected',)
    arming: Arming = Arming.MOTION
    arm_insertion_speed_mps: float = 1e-5
    arm_drill_speed_rad_s: float = 0.5
    disarm_delay_s: float = 0.5
    restop_after_s: float = 1.0

    def __post_init__(self) -> None:
        positive = ('shape_timeout_s', 'tip_error_margin_m', 'tip_error_max_age_s',
                    'refused_window_s', 'arm_insertion_speed_mps', 'arm_drill_speed_rad_s',
                    'restop_after_s')
        for name in positive:
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise InterlockError(f'{name} = {value!r}: expected a finite number > 0')
        if not (math.isfinite(self.disarm_delay_s) and self.disarm_delay_s >= 0.0):
            raise InterlockError(f'disarm_delay_s = {self.disarm_delay_s!r}: expected >= 0')
        for name in ('tip_error_frames', 'max_refused_frames'):
            if getattr(self, name) < 1:
                raise InterlockError(f'{name} = {getattr(self, name)!r}: expected >= 1')
        if not isinstance(self.arming, Arming):
            raise InterlockError(f'arming = {self.arming!r}: expected one of '
                                 f'{[a.value for a in Arming]}')


def parse_arming(text: str) -> Arming:
    try:
        return Arming(text)
    except ValueError:
        raise InterlockError(f"arming = {text!r}: expected 'motion' or 'always'") from None


class Condition(NamedTuple):
    """One interlock condition that holds now: what, how much, against what limit."""

    cause: Cause
    value: float | str
    limit: float | str
    detail: str


class Trip(NamedTuple):
    cause: Cause
    value: float | str
    limit: float | str
    detail: str
    monotonic_s: float
    conditions: tuple[Condition, ...]      # every condition that held at the trip


Stamp = tuple[int, int]     # (sec, nanosec) of a std_msgs/Header


def header_stamp_from_cdr(data: bytes) -> Stamp:
    """The header stamp of a serialized message that starts with std_msgs/Header.

    CDR: a 4-byte encapsulation header (byte 1: 0 = big, 1 = little endian), then
    int32 sec and uint32 nanosec. Lets the node read only the stamp of a large message.
    """
    if len(data) < 12:
        raise InterlockError(f'serialized message of {len(data)} bytes: too short for a header')
    order = '<' if data[1] & 1 else '>'
    sec, nanosec = struct.unpack_from(order + 'iI', data, 4)
    return int(sec), int(nanosec)


@dataclass
class _Track:
    """Arrival bookkeeping, separate so conditions() stays a pure read of it."""

    last_shape_s: float = -math.inf
    resumed_s: float = -math.inf
    unmatched_after_outage: int = 0
    shapes: int = 0
    pending_strain: deque[Stamp] = field(default_factory=lambda: deque(maxlen=512))
    recent_shapes: deque[Stamp] = field(default_factory=lambda: deque(maxlen=64))
    strain_since_shape: int = 0
    refused_s: deque[float] = field(default_factory=lambda: deque(maxlen=1024))
    refused_total: int = 0
    tip_errors: deque[tuple[float, float]] = field(default_factory=lambda: deque(maxlen=64))
    interrogator_state: str = ''
    interrogator_seen: bool = False
    interrogator_publishers: int = -1
    last_active_s: float = -math.inf
    active: bool = False
    insertion_speed_mps: float = 0.0
    drill_speed_rad_s: float = 0.0


class Interlocks:
    """Trip logic, fed with arrival times in monotonic seconds."""

    def __init__(self, config: InterlockConfig) -> None:
        self.config = config
        self.track = _Track()
        self.tripped: Trip | None = None
        self.trips = 0
        self._previous: set[Cause] = set()
        self.late_in_a_row = 0

    # -- inputs -------------------------------------------------------------------------------
    def on_shape(self, now_s: float, stamp: Stamp) -> None:
        t = self.track
        # Frames left unmatched across a gap longer than the shape timeout belong to that
        # gap (shape_node gone or restarting), which shape_timeout covers; not refusals.
        # A shape_node that (re)starts is slow for its first frames and its keep-last queue
        # drops some: no refusals are counted for one refused_window_s after shapes resume.
        if now_s - t.last_shape_s > self.config.shape_timeout_s:
            t.resumed_s = now_s
        outage = now_s - t.resumed_s <= self.config.refused_window_s
        t.last_shape_s = now_s
        t.shapes += 1
        t.strain_since_shape = 0
        matched = False
        while t.pending_strain and t.pending_strain[0] <= stamp:
            if t.pending_strain.popleft() == stamp:
                matched = True
            elif outage:
                t.unmatched_after_outage += 1
            else:
                t.refused_s.append(now_s)
                t.refused_total += 1
        if not matched:
            t.recent_shapes.append(stamp)

    def on_strain(self, now_s: float, stamp: Stamp) -> None:
        t = self.track
        t.strain_since_shape += 1
        if t.shapes == 0:
            return      # before the first shape our shape subscription may not be matched yet
        if stamp in t.recent_shapes:
            t.recent_shapes.remove(stamp)
            return
        if t.pending_strain and stamp < t.pending_strain[-1]:
            return      # out-of-order delivery; cannot be matched in order, ignore it
        t.pending_strain.append(stamp)

    def on_tip_error(self, now_s: float, error_m: float) -> None:
        self.track.tip_errors.append((now_s, float(error_m)))

    def on_interrogator_state(self, now_s: float, state: str) -> None:
        self.track.interrogator_state = state
        self.track.interrogator_seen = True

    def on_interrogator_publishers(self, now_s: float, count: int) -> None:
        self.track.interrogator_publishers = count

    def on_joint_state(self, now_s: float, insertion_speed_mps: float,
                       drill_speed_rad_s: float, *, stage_not_homed: bool = False) -> None:
        """One joint_states sample. NaN (a joint missing from the message) counts as moving:
        unknown is not safe. Except `stage_not_homed`: drive_node leaves the insertion joint
        out (and reports the drill) until the stage is homed or zeroed. Its position is then
        unknown, so no deployed shape can exist and the stage can only home or be zeroed;
        counting that as motion tripped the shape timeout at every start-up and e-stopped
        the homing. The drill still arms the interlocks."""
        t, c = self.track, self.config
        if stage_not_homed and math.isnan(insertion_speed_mps):
            insertion_speed_mps = 0.0
        t.insertion_speed_mps, t.drill_speed_rad_s = insertion_speed_mps, drill_speed_rad_s
        was_active = t.active
        t.active = not (abs(insertion_speed_mps) <= c.arm_insertion_speed_mps
                        and abs(drill_speed_rad_s) <= c.arm_drill_speed_rad_s)
        if t.active or was_active:      # the disarm delay runs from the first still sample
            t.last_active_s = now_s

    # -- state --------------------------------------------------------------------------------
    def armed(self, now_s: float) -> bool:
        if self.config.arming is Arming.ALWAYS:
            return True
        t = self.track
        return t.active or now_s - t.last_active_s <= self.config.disarm_delay_s

    def shape_age_s(self, now_s: float) -> float:
        return now_s - self.track.last_shape_s

    def refused_in_window(self, now_s: float) -> int:
        window = self.config.refused_window_s
        return sum(1 for t in self.track.refused_s if now_s - t <= window)

    def conditions(self, now_s: float) -> list[Condition]:
        """Every interlock condition that holds now, most specific cause first."""
        c, t = self.config, self.track
        found: list[Condition] = []
        if t.interrogator_seen and t.interrogator_state in c.interrogator_lost_states:
            found.append(Condition(Cause.INTERROGATOR_LOST, t.interrogator_state,
                                   'measuring', f'interrogator link {t.interrogator_state}'))
        elif t.interrogator_seen and t.interrogator_publishers == 0:
            found.append(Condition(Cause.INTERROGATOR_LOST, 'no publisher', 'odisi_node',
                                   'the interrogator node is gone (its state has no publisher)'))
        age = self.shape_age_s(now_s)
        if age > c.shape_timeout_s:
            detail = ('no shape ever received' if t.shapes == 0 else
                      f'no shape for {age:.3f} s')
            found.append(Condition(Cause.SHAPE_TIMEOUT, round(age, 6) if math.isfinite(age)
                                   else 'never', c.shape_timeout_s,
                                   f'{detail}; {t.strain_since_shape} strain frames since'))
        refused = self.refused_in_window(now_s)
        if refused >= c.max_refused_frames:
            found.append(Condition(Cause.STRAIN_REFUSED, refused, c.max_refused_frames,
                                   f'{refused} strain frames without a shape in the last '
                                   f'{c.refused_window_s:g} s'))
        fresh = [e for s, e in list(t.tip_errors)[-c.tip_error_frames:]
                 if now_s - s <= c.tip_error_max_age_s]
        if len(fresh) == c.tip_error_frames and all(e > c.tip_error_margin_m for e in fresh):
            found.append(Condition(Cause.TIP_DEVIATION, fresh[-1], c.tip_error_margin_m,
                                   f'tip {fresh[-1] * 1e3:.2f} mm from the plan in '
                                   f'{c.tip_error_frames} frames (margin '
                                   f'{c.tip_error_margin_m * 1e3:.2f} mm)'))
        elif any(not math.isfinite(e) for e in fresh):
            found.append(Condition(Cause.TIP_DEVIATION, 'non-finite', c.tip_error_margin_m,
                                   'tip error is not a finite number'))
        return found

    def check(self, now_s: float, *, confirm: bool = True) -> Trip | None:
        """A new trip, when armed, not tripped and a condition held at this and the last check.

        `confirm=False`: a check that ran late after the checker itself was held up. The
        silence it sees (`SILENCE_CAUSES`: no shape, refused frames) may be its own stall
        (messages not handed over yet), so a silence neither trips nor counts as the first
        of two there; the last on-time check's silences stay for the next. Causes judged on
        what did arrive (interrogator lost, tip deviation) trip as at any check. After
        `EXCUSED_LATE_CHECKS` late checks in a row, silence is judged again: a checker
        starved for good still trips on a dead chain.
        """
        present = self.conditions(now_s)
        self.late_in_a_row = 0 if confirm else self.late_in_a_row + 1
        excused = 0 < self.late_in_a_row <= EXCUSED_LATE_CHECKS
        judged = [cond for cond in present
                  if not (excused and cond.cause in SILENCE_CAUSES)]
        causes = {cond.cause for cond in judged}
        if excused:
            causes |= self._previous & SILENCE_CAUSES
        confirmed = [cond for cond in judged if cond.cause in self._previous]
        self._previous = causes
        if self.tripped is not None or not confirmed or not self.armed(now_s):
            return None
        first = confirmed[0]
        self.tripped = Trip(first.cause, first.value, first.limit, first.detail, now_s,
                            tuple(present))
        self.trips += 1
        return self.tripped

    def restop_due(self, now_s: float, last_stop_s: float) -> bool:
        """Tripped, yet the drive is active again long after the last stop: stop again."""
        return (self.tripped is not None and self.track.active
                and now_s - last_stop_s >= self.config.restop_after_s)

    def reset(self, now_s: float) -> tuple[bool, str]:
        """Clear the latched trip unless a condition still holds (then say which)."""
        if self.tripped is None:
            return True, 'not tripped'
        present = self.conditions(now_s)
        if present:
            return False, 'refused, still: ' + '; '.join(f'{c.cause.value} ({c.detail})'
                                                          for c in present)
        cause = self.tripped.cause
        self.tripped = None
        self._previous = set()
        return True, f'reset (was {cause.value})'
