"""The trial runner's `/trial_events` as recorded in a bag: snapshots, trips, abort, the end.

`ctsdr trial` (ctsdr_tools/trial.py, contract in its docstring and the README "Bringup and
trial runner") publishes one JSON object per std_msgs/String. A snapshot says which frames
belong to one insertion step (its recording window, system-clock ns) and where the arm and
the stage were commanded; `trial_start` carries the tube, its planned radius and, for a
drilling trial, the phantom and the measured drilled radius. Evaluation reads them here
instead of guessing steps from the stage's rests, and reports how the trial ended, so an
aborted trial never looks like a complete one.

The topic is transient local (depth 100): a recorder that subscribes anew for each bag can
be handed the previous trial's last events, and a reconnect can repeat one. So only the
events of the bag's own trial are kept (custom_data `ctsdr.trial_id`, else the last
`trial_start`), once per `seq`. Malformed events (not JSON, not an object, a snapshot with a
missing or non-finite field or an empty window) are counted, never fatal. ROS-free.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from typing import Any, Iterable, NamedTuple

STRING = 'std_msgs/msg/String'
EVENTS_TOPIC = 'trial_events'


class Snapshot(NamedTuple):
    """One recorded insertion step of the trial runner."""

    step: int                   # index in the trial's step plan
    phase: str                  # insert | retract
    actuator: str               # arm | stage
    arm_m: float                # commanded positions after the step
    stage_m: float
    window_start_ns: int        # system clock (UNIX ns): the frames of this snapshot
    window_end_ns: int


class Trip(NamedTuple):
    step: int | None
    cause: str


@dataclass
class TrialEvents:
    """The events of one trial, in seq order."""

    trial_id: str = ''
    start: dict[str, Any] | None = None       # the trial_start event as published
    snapshots: list[Snapshot] = field(default_factory=list)
    trips: list[Trip] = field(default_factory=list)
    abort_reason: str | None = None
    end_snapshots: int | None = None          # trial_end's count; None = no trial_end
    malformed: int = 0
    other_trials: int = 0                     # events of another trial_id, left out

    @property
    def phantom(self) -> str:
        return str((self.start or {}).get('phantom') or '')

    @property
    def drilled_radius_m(self) -> float | None:
        """The measured drilled radius from trial_start (inf for 0 = straight), or None."""
        return _radius((self.start or {}).get('drilled_radius_m'))

    @property
    def radius_m(self) -> float | None:
        """The tube's planned radius from trial_start (inf for 0 = straight), or None."""
        return _radius((self.start or {}).get('radius_m'))

    @property
    def tube(self) -> str:
        return str((self.start or {}).get('tube') or '')

    @property
    def complete(self) -> bool:
        return (self.abort_reason is None and self.end_snapshots is not None
                and self.end_snapshots == len(self.snapshots))

    def status(self) -> str:
        """One line: complete, aborted (why), or ended without trial_end; trips noted."""
        trips = '; '.join(f'trip at step {t.step}: {t.cause}' if t.step is not None
                          else f'trip: {t.cause}' for t in self.trips)
        if self.abort_reason is not None:
            text = f'ABORTED after {len(self.snapshots)} snapshots: {self.abort_reason}'
        elif self.end_snapshots is None:
            text = (f'INCOMPLETE: no trial_end event ({len(self.snapshots)} snapshots; the run '
                    'or the recording stopped early)')
        elif self.end_snapshots != len(self.snapshots):
            text = (f'INCOMPLETE: trial_end counts {self.end_snapshots} snapshots, the bag '
                    f'holds {len(self.snapshots)}')
        else:
            text = f'complete ({len(self.snapshots)} snapshots)'
        if trips and self.abort_reason is None:
            text += f'; {trips} (step repeated)'
        if self.malformed:
            text += f'; {self.malformed} malformed events skipped'
        return text


def _radius(value: Any) -> float | None:
    """A radius as the protocols give it (m, 0 = straight) -> m (inf = straight), or None."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) \
            or not math.isfinite(value) or value < 0:
        return None
    return math.inf if value == 0 else float(value)


def _snapshot(event: dict[str, Any]) -> Snapshot | None:
    try:
        start, end = event['window_start_ns'], event['window_end_ns']
        arm, stage = event['arm_m'], event['stage_m']
        step = event.get('step', -1)
        if not all(isinstance(v, int) and not isinstance(v, bool) for v in (start, end, step)):
            return None
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                   for v in (arm, stage)):
            return None
        if end <= start:
            return None
        return Snapshot(step, str(event.get('phase', '')), str(event.get('actuator', '')),
                        float(arm), float(stage), start, end)
    except KeyError:
        return None


def parse_trial_events(texts: Iterable[str], trial_id: str = '') -> TrialEvents:
    """The JSON texts of a bag's /trial_events (log order) -> that trial's events."""
    events: list[dict[str, Any]] = []
    malformed = 0
    for text in texts:
        try:
            event = json.loads(text)
        except ValueError:
            malformed += 1
            continue
        if not isinstance(event, dict) or not isinstance(event.get('event'), str):
            malformed += 1
            continue
        events.append(event)
    if not trial_id:
        starts = [e for e in events if e['event'] == 'trial_start']
        trial_id = str(starts[-1].get('trial_id', '')) if starts else ''
    ids = {str(e.get('trial_id', '')) for e in events}
    mine = ([e for e in events if str(e.get('trial_id', '')) == trial_id]
            if trial_id in ids else events)
    out = TrialEvents(trial_id=trial_id, malformed=malformed,
                      other_trials=len(events) - len(mine))
    seen: set[Any] = set()
    ordered = sorted(mine, key=lambda e: e['seq'] if isinstance(e.get('seq'), int) else 0)
    for event in ordered:
        seq = event.get('seq')
        if isinstance(seq, int):
            if seq in seen:
                continue                    # a repeated delivery
            seen.add(seq)
        kind = event['event']
        if kind == 'trial_start':
            out.start = event
        elif kind == 'snapshot':
            snapshot = _snapshot(event)
            if snapshot is None:
                out.malformed += 1
            else:
                out.snapshots.append(snapshot)
        elif kind == 'trip':
            step = event.get('step')
            out.trips.append(Trip(step if isinstance(step, int) else None,
                                  str(event.get('cause', ''))))
        elif kind == 'abort':
            out.abort_reason = str(event.get('reason') or 'no reason given')
        elif kind == 'trial_end':
            count = event.get('snapshots')
            out.end_snapshots = count if isinstance(count, int) else len(out.snapshots)
    return out
