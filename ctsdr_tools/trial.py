"""The trial runner's core: the paper's protocols (Section III) as YAML, planned and executed.

A protocol (config/protocols/*.yaml) names tubes, repeats and the insertion cycle. One
trial (one tube, one repeat, one bag) is:

  prompts (mount the tube, fix the phantom, align the arm)      operator, confirmed
  arm:   the straight run in `arm.step_m` steps up to `arm.straight_m` (paper: 10 + 5 mm)
  stage: the NiTi tube out in `stage.step_m` steps up to `stage.travel_m` (paper: 5 x 10 mm)
  then the whole procedure in reverse (stage back to 0, then the arm back to 0)

and every step is the same cycle: drill up to `drill_rpm`, move at `speed_mps`, drill down
to 0, record for `record_s` (a *snapshot* event on `trial_events`). This module is
ROS-free: `TrialRunner` drives a `TrialRig` (the ROS implementation is
`ctsdr_tools.trial_ros.RosTrialRig`; tests may give another). `--time-scale K` divides
every duration and multiplies every speed by K (simulation only: the lab runs at 1).

The event contract (README "Bringup and trial runner"): std_msgs/String on `/trial_events`,
reliable, transient local, depth 100, one JSON object per event with `event` in
trial_start | snapshot | trial_end | trip | abort, `seq`, `time` (UNIX s), `trial_id`,
`protocol`, `tube`, `repeat`; snapshots add `step` (index in the trial), `phase` (insert |
retract), `actuator` (arm | stage), `arm_m`, `stage_m` (the commanded positions after the
step, m), `window_start_ns`, `window_end_ns` (system-clock ns of the recording window:
the frames to evaluate for this snapshot), and `live` (mean live tip_error_m /
shape_error_m over the window, NaN-free: null when none arrived).
"""
from __future__ import annotations

import math
import re
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from typing import Protocol as TypingProtocol


class TrialError(RuntimeError):
    """A protocol is malformed, or a trial could not run (the message says which and why)."""


class TrialAborted(TrialError):
    """The trial stopped early by policy (supervisor trip) or by the operator."""


RPM_PER_RAD_S = 60.0 / (2.0 * math.pi)


@dataclass(frozen=True)
class Tube:
    name: str                   # 'R50'; goes into the bag (custom_data ctsdr.tube)
    radius_m: float             # 0 = straight (R-infinity)
    drilled_radius_m: float | None = None   # Sawbones: the measured drilled radius (paper)


@dataclass(frozen=True)
class Protocol:
    name: str
    description: str
    tubes: tuple[Tube, ...]
    repeats: int = 3
    arm_straight_m: float = 0.015
    arm_step_m: float = 0.010
    stage_travel_m: float = 0.050
    stage_step_m: float = 0.010
    speed_mps: float = 0.0015
    drill_rpm: float = 320.0
    record_s: float = 2.0
    reverse: bool = True
    on_trip: str = 'abort'      # abort | pause
    prompts: tuple[str, ...] = ()
    phantom: str = ''           # '' = free bending; else e.g. 'Sawbones'

    @property
    def drill_rad_s(self) -> float:
        return self.drill_rpm / RPM_PER_RAD_S

    def plan_radius_m(self, tube: Tube) -> float:
        """The radius of the trial's planned J (0 = straight): what shape_node's live
        tip_error, hence the supervisor's 2 mm margin, and the evaluation's truth use.

        Free bending: the tube's own radius. Drilling (a phantom): the drilled radius,
        because in bone the tube follows the path the drill cuts, not its own J (the
        paper measured R121, R53, R46 for the R117, R50, R39 tubes): against the tube's
        radius a correct R39 trial would leave the plan by more than 2 mm and trip. A
        drilling protocol therefore names every tube's drilled radius (parse_protocol)."""
        if self.phantom and tube.drilled_radius_m is not None:
            return tube.drilled_radius_m
        return tube.radius_m


def _number(data: dict, key: str, default: float, path: str, *, lo: float, hi: float) -> float:
    value = data.get(key, default)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise TrialError(f'{path}: {key} must be a number, got {value!r}')
    if not lo <= value <= hi:
        raise TrialError(f'{path}: {key} = {value} outside [{lo}, {hi}]')
    return float(value)


def read_yaml(path: Path) -> Any:
    """The YAML document in `path`; an unreadable or invalid file is a TrialError naming it."""
    import yaml
    try:
        return yaml.safe_load(path.read_text())
    except OSError as exc:
        raise TrialError(f'{path}: cannot read ({exc.strerror})') from None
    except yaml.YAMLError as exc:
        raise TrialError(f'{path}: not valid YAML: {" ".join(str(exc).split())}') from None


def load_protocol(path: str | Path) -> Protocol:
    """Read and check a protocol YAML; every problem is a TrialError naming file and key."""
    path = Path(path)
    return parse_protocol(read_yaml(path), str(path))


def parse_protocol(data: Any, path: str = '<protocol>') -> Protocol:
    if not isinstance(data, dict):
        raise TrialError(f'{path}: expected a mapping at the top')
    known = {'protocol', 'description', 'tubes', 'repeats', 'arm', 'stage', 'speed_mps',
             'drill_rpm', 'record_s', 'reverse', 'on_trip', 'prompts', 'phantom'}
    unknown = set(data) - known
    if unknown:
        raise TrialError(f'{path}: unknown keys {sorted(unknown)} (known: {sorted(known)})')
    tubes = []
    for i, item in enumerate(data.get('tubes') or []):
        where = f'{path}: tubes[{i}]'
        if not isinstance(item, dict) or not isinstance(item.get('name'), str):
            raise TrialError(f'{where}: expected {{name: R50, radius_m: 0.050}}')
        radius = _number(item, 'radius_m', math.nan, where, lo=0.0, hi=10.0)
        drilled = item.get('drilled_radius_m')
        if drilled is not None:
            drilled = _number(item, 'drilled_radius_m', 0.0, where, lo=0.0, hi=10.0)
        tubes.append(Tube(item['name'], radius, drilled))
    if not tubes:
        raise TrialError(f'{path}: tubes: at least one tube is needed')
    arm = data.get('arm') or {}
    stage = data.get('stage') or {}
    if not isinstance(arm, dict) or not isinstance(stage, dict):
        raise TrialError(f'{path}: arm and stage must be mappings')
    repeats = data.get('repeats', 3)
    if isinstance(repeats, bool) or not isinstance(repeats, int) or repeats < 1:
        raise TrialError(f'{path}: repeats must be an integer >= 1, got {repeats!r}')
    on_trip = data.get('on_trip', 'abort')
    if on_trip not in ('abort', 'pause'):
        raise TrialError(f'{path}: on_trip must be abort or pause, got {on_trip!r}')
    prompts = data.get('prompts') or []
    if not isinstance(prompts, list) or not all(isinstance(p, str) for p in prompts):
        raise TrialError(f'{path}: prompts must be a list of strings')
    phantom = str(data.get('phantom', ''))
    if phantom:
        missing = [t.name for t in tubes if t.drilled_radius_m is None]
        if missing:
            raise TrialError(f'{path}: phantom {phantom!r}: tubes {missing} need '
                             'drilled_radius_m (the path drilled in the phantom is the plan '
                             'and the truth; give the tube radius when it is not measured)')
    protocol = Protocol(
        name=str(data.get('protocol') or Path(path).stem), description=str(data.get('description', '')),
        tubes=tuple(tubes), repeats=repeats,
        arm_straight_m=_number(arm, 'straight_m', 0.015, f'{path}: arm', lo=0.0, hi=0.06),
        arm_step_m=_number(arm, 'step_m', 0.010, f'{path}: arm', lo=1e-4, hi=0.06),
        stage_travel_m=_number(stage, 'travel_m', 0.050, f'{path}: stage', lo=0.0, hi=0.065),
        stage_step_m=_number(stage, 'step_m', 0.010, f'{path}: stage', lo=1e-4, hi=0.065),
        speed_mps=_number(data, 'speed_mps', 0.0015, path, lo=1e-5, hi=0.01),
        drill_rpm=_number(data, 'drill_rpm', 320.0, path, lo=0.0, hi=400.0),
        record_s=_number(data, 'record_s', 2.0, path, lo=0.0, hi=600.0),
        reverse=bool(data.get('reverse', True)), on_trip=on_trip, prompts=tuple(prompts),
        phantom=phantom)
    return protocol


@dataclass(frozen=True)
class StepPlan:
    index: int
    phase: str          # insert | retract
    actuator: str       # arm | stage
    arm_m: float        # commanded positions after the step
    stage_m: float


def _ladder(total_m: float, step_m: float) -> list[float]:
    """0 -> total in step_m steps, the last one short if needed: 15 mm by 10 -> [10, 15]."""
    out, q = [], 0.0
    while q < total_m - 1e-9:
        q = min(total_m, q + step_m)
        out.append(round(q, 9))
    return out


def plan_steps(protocol: Protocol) -> list[StepPlan]:
    """The steps of one trial: arm in, stage out, then (reverse) stage back, arm back."""
    steps: list[StepPlan] = []
    arm_targets = _ladder(protocol.arm_straight_m, protocol.arm_step_m)
    stage_targets = _ladder(protocol.stage_travel_m, protocol.stage_step_m)
    arm_end = arm_targets[-1] if arm_targets else 0.0
    for q in arm_targets:
        steps.append(StepPlan(len(steps), 'insert', 'arm', q, 0.0))
    for q in stage_targets:
        steps.append(StepPlan(len(steps), 'insert', 'stage', arm_end, q))
    if protocol.reverse:
        for q in ([0.0] + stage_targets)[-2::-1]:
            steps.append(StepPlan(len(steps), 'retract', 'stage', arm_end, q))
        for q in ([0.0] + arm_targets)[-2::-1]:
            steps.append(StepPlan(len(steps), 'retract', 'arm', q, 0.0))
    return steps


def trial_id(protocol: Protocol, tube: Tube, repeat: int) -> str:
    return re.sub(r'[^A-Za-z0-9_.-]', '_', f'{protocol.name}_{tube.name}_r{repeat}')


class TrialRig(TypingProtocol):
    """What the runner needs from the rig (ROS: ctsdr_tools.trial_ros.RosTrialRig)."""

    def prepare_tube(self, protocol: Protocol, tube: Tube) -> None: ...
    def home(self) -> None: ...
    def start_bag(self, metadata: dict[str, str]) -> str: ...
    def stop_bag(self) -> str: ...
    def set_drill(self, rad_s: float) -> None: ...
    def move_arm(self, q_m: float, speed_mps: float) -> None: ...
    def move_stage(self, q_m: float, speed_mps: float) -> None: ...
    def record(self, duration_s: float) -> dict[str, Any]: ...
    def emit(self, event: dict[str, Any]) -> None: ...
    def trip(self) -> str | None: ...          # the supervisor's trip cause, or None
    def reset_trip(self) -> None: ...
    def stop_all(self) -> None: ...


@dataclass
class TrialResult:
    trial_id: str
    tube: Tube
    repeat: int
    bag: str
    snapshots: list[dict[str, Any]] = field(default_factory=list)
    aborted: str = ''


class TrialRunner:
    """Runs a protocol's trials on a TrialRig.

    confirm(text) -> bool asks the operator (False = abort); `--yes` answers yes. A
    supervisor trip during a step: `on_trip: abort` stops drill and stage, closes the bag
    (it holds the trip) and raises TrialAborted; `pause` asks the operator, resets the
    supervisor and repeats the step. Non-interactive runs (`--yes`) abort on a trip under
    either policy: a blanket yes given before the run is no judgement that the cause of
    this trip is gone, and a reset restarts a spinning drill next to tissue."""

    def __init__(self, rig: TrialRig, protocol: Protocol, *, time_scale: float = 1.0,
                 confirm: Callable[[str], bool] = lambda _text: True, interactive: bool = False,
                 log: Callable[[str], None] = print) -> None:
        if not time_scale > 0:
            raise TrialError(f'time scale must be > 0, got {time_scale}')
        self.rig, self.protocol, self.k = rig, protocol, float(time_scale)
        self.confirm, self.interactive, self.log = confirm, interactive, log
        self._seq = 0

    def _event(self, kind: str, base: dict[str, Any], **fields: Any) -> dict[str, Any]:
        self._seq += 1
        event = {'event': kind, 'seq': self._seq, 'time': time.time(), **base, **fields}
        self.rig.emit(event)
        return event

    def _ask(self, text: str) -> None:
        if not self.confirm(text):
            raise TrialAborted(f'operator declined: {text}')

    def run(self, *, tubes: Sequence[str] = (), repeats: int | None = None) -> list[TrialResult]:
        p = self.protocol
        chosen = [t for t in p.tubes if not tubes or t.name in tubes]
        if not chosen:
            raise TrialError(f'no tube of {[t.name for t in p.tubes]} matches {list(tubes)}')
        results = []
        self.rig.home()
        for tube in chosen:
            self._ask(f'mount the {tube.name} tube (radius {tube.radius_m * 1e3:.0f} mm)')
            self.rig.prepare_tube(p, tube)
            cause = self.rig.trip()
            if cause is not None:
                # e.g. tripped at start-up, before the insertion was known (no shape can
                # exist then): reset only at rest, drill off, by an explicit confirmation
                self._ask(f'the supervisor is tripped ({cause}) with drill and stage at rest; '
                          'reset it')
                self.rig.reset_trip()
            for repeat in range(1, (repeats or p.repeats) + 1):
                results.append(self.run_trial(tube, repeat))
        return results

    def run_trial(self, tube: Tube, repeat: int) -> TrialResult:
        p = self.protocol
        for text in p.prompts:
            self._ask(text)
        tid = trial_id(p, tube, repeat)
        base = {'trial_id': tid, 'protocol': p.name, 'tube': tube.name, 'repeat': repeat}
        bag = self.rig.start_bag({'trial_id': tid, 'tube': tube.name, 'protocol': p.name,
                                  'notes': f'repeat {repeat}; time scale {self.k:g}'
                                           + (f'; phantom {p.phantom}' if p.phantom else '')})
        result = TrialResult(tid, tube, repeat, bag)
        self.log(f'[trial] {tid}: bag {bag}')
        self._event('trial_start', base, time_scale=self.k, phantom=p.phantom,
                    radius_m=tube.radius_m, drilled_radius_m=tube.drilled_radius_m)
        try:
            steps = plan_steps(p)
            i = 0
            while i < len(steps):
                step = steps[i]
                try:
                    result.snapshots.append(self._cycle(step, base))
                    i += 1
                except TrialAborted as exc:
                    cause = self.rig.trip()
                    if cause is None:
                        raise
                    self._event('trip', base, step=step.index, cause=cause)
                    if p.on_trip == 'pause' and self.interactive and self.confirm(
                            f'supervisor tripped ({cause}); fix the cause, then confirm to '
                            f'reset it and repeat step {step.index}'):
                        self.rig.reset_trip()
                        continue
                    raise TrialAborted(f'{tid}: supervisor tripped ({cause}) at step '
                                       f'{step.index}: {exc}') from None
        except Exception as exc:       # whatever ends a trial: drill and stage stopped, bag closed
            result.aborted = str(exc)
            self.rig.stop_all()
            self._event('abort', base, reason=str(exc))
            try:
                self.rig.stop_bag()
            except TrialError as stop_exc:   # e.g. the recorder died: its bag is recovered
                self.log(f'[trial] {tid}: the bag was not closed: {stop_exc}')
            raise
        self._event('trial_end', base, snapshots=len(result.snapshots))
        self.rig.stop_bag()
        return result

    def _cycle(self, step: StepPlan, base: dict[str, Any]) -> dict[str, Any]:
        p, k = self.protocol, self.k
        speed = p.speed_mps * k
        self._check_trip()
        if p.drill_rpm > 0:
            self.rig.set_drill(p.drill_rad_s)
        if step.actuator == 'arm':
            self.rig.move_arm(step.arm_m, speed)
        else:
            self.rig.move_stage(step.stage_m, speed)
        self._check_trip()
        if p.drill_rpm > 0:
            self.rig.set_drill(0.0)
        start_ns = time.time_ns()
        live = self.rig.record(p.record_s / k)
        end_ns = time.time_ns()
        self._check_trip()
        event = self._event('snapshot', base, step=step.index, phase=step.phase,
                            actuator=step.actuator, arm_m=step.arm_m, stage_m=step.stage_m,
                            window_start_ns=start_ns, window_end_ns=end_ns, live=live)
        self.log(f'[trial] {base["trial_id"]} step {step.index:2d} {step.phase:7s} '
                 f'{step.actuator:5s} arm {step.arm_m * 1e3:5.1f} mm stage '
                 f'{step.stage_m * 1e3:5.1f} mm  tip error {_mm(live.get("tip_error_m"))}')
        return event

    def _check_trip(self) -> None:
        cause = self.rig.trip()
        if cause is not None:
            raise TrialAborted(f'supervisor tripped: {cause}')


def _mm(value: float | None) -> str:
    return 'n/a' if value is None else f'{value * 1e3:.3f} mm'
