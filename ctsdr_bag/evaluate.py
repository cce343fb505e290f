"""The paper's tip and shape error per insertion step and per trial (`ctsdr evaluate BAG...`).

Each bag is one trial. Its strain frames are reconstructed with the same code live
shape_node runs (`ShapePipeline.process_deployed`, fed by an `InsertionTracker` replaying
the recorded joint_states in receive order), so the per-frame errors equal the live
`tip_error` / `shape_error` when the calibration and parameters are the same.

Insertion steps, from one of two sources (the trial's `step_source` says which):
- `trial events`: a bag recorded by the trial runner (`ctsdr trial`) holds its
  `/trial_events`; every snapshot is one step, the frames whose header stamps (acquisition
  time; `window_clock='log'`: the recorder's log times) fall inside the snapshot's
  recording window, at the snapshot's commanded stage insertion (its arm position kept
  alongside). The window starts after the move and the drill stop, so nothing settles.
- `stage rests` (bags without snapshot events): runs of joint states whose insertion stays
  within `rest_tolerance_m` for at least `min_rest_s`; frames that arrived in the step's
  window (after `settle_s`) are averaged.
How the trial ended (complete, aborted, tripped, no trial_end) is the trial's `status`.
Ground truth (`--truth`; precedence: an explicit truth, then the bag's own trial_start, then
the plan):
- `auto` (no --truth): a drilling trial (trial_start with a `phantom` and a
  `drilled_radius_m`) is compared with the drilled radius, anything else with the plan;
- `plan`: the planned J-trajectory of the trial's tube (`--tube`, else custom_data
  `ctsdr.tube`, else trial_start's tube and `radius_m`), straight run `--straight-mm`
  behind the guide exit;
- `radius R`: the same J with a measured radius (the paper halved its phantoms and
  measured R121, R53, R46 for the R117, R50, R39 tubes);
- `centerline CSV`: digitized centerlines per step, columns `insertion_mm,x_mm,y_mm` in
  ctsdr_base (points from the exit toward the tip); each step takes the centerline of the
  nearest insertion, resampled by arc length.
Errors are normalised by the deployed length d (the paper's 45 mm at its last step).
Across trials: the mean and the sample SD (n - 1) of the per-trial step means.
ROS-free and CLI-free; the command line is `ctsdr_bag.verbs.evaluate`.
"""
from __future__ import annotations

import csv
import math
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple, Sequence

import numpy as np

from ctsdr_bag.errors import BagError
from ctsdr_bag.trial_data import InsertionReplay, TrialData
from ctsdr_bag.trial_events import Snapshot, TrialEvents
from ctsdr_interrogator.sensing_model import TUBE_RADII_M as MOCK_TUBE_RADII_M
from ctsdr_shape.calibration import Calibration, paper_calibration
from ctsdr_shape.errors import ShapeError
from ctsdr_shape.geometry import InsertionTracker, InsertionUnavailable
from ctsdr_shape.pipeline import ShapePipeline
from ctsdr_shape.reconstruction import FrameRefused, Shape
from ctsdr_shape.trajectory import JTrajectory, shape_errors

# the tubes the mock and the rig know, plus the paper's names for the straight one
TUBE_RADII_M = {**MOCK_TUBE_RADII_M, 'R-inf': math.inf, 'R0': math.inf}


class PaperRow(NamedTuple):
    section: str
    label: str
    tip_error_mm: float
    tip_error_pct: float
    shape_error_mm: float
    shape_error_pct: float


#: The paper's Table I, figures as printed (its percentages are of a 45 mm instrument
#: length but rounded its own way: 0.97 mm is printed as 2.14 %, so they are not recomputed).
PAPER_TABLE_I = (
    PaperRow('free bending', 'R117', 0.97, 2.14, 0.59, 1.31),
    PaperRow('free bending', 'R50', 0.78, 1.73, 0.67, 1.49),
    PaperRow('free bending', 'R39', 1.32, 2.92, 0.41, 0.92),
    PaperRow('Sawbones', 'R-inf', 0.20, 0.44, 0.07, 0.16),
    PaperRow('Sawbones', 'R121', 0.46, 1.02, 0.22, 0.49),
    PaperRow('Sawbones', 'R53', 1.12, 2.48, 0.38, 0.85),
    PaperRow('Sawbones', 'R46', 1.73, 3.84, 0.44, 0.98),
)
PAPER_LENGTH_MM = 45.0


def radius_from_label(value: str) -> float:
    """'R39' / 'R-inf' / 'straight' / '0.039' (m) -> radius in metres (inf = straight)."""
    text = value.strip()
    if text in TUBE_RADII_M:
        return TUBE_RADII_M[text]
    try:
        if text[:1] in 'Rr':
            radius = float(text[1:]) * 1e-3
        else:
            radius = float(text)
    except ValueError:
        raise BagError(f'radius {value!r}: expected R39 / R50 / R117 / R-inf, R<mm> or a '
                       'radius in metres') from None
    if math.isnan(radius) or radius < 0.0:
        raise BagError(f'radius {value!r}: expected a radius >= 0 (0 = straight)')
    return math.inf if radius == 0.0 else radius


def radius_label(radius_m: float) -> str:
    return 'R-inf' if math.isinf(radius_m) else f'R{radius_m * 1e3:.0f}'


# ------------------------------------------------------------------------------ truth

@dataclass(frozen=True)
class Truth:
    """What a step's deployed shape is compared with."""

    kind: str                                       # auto | plan | radius | centerline
    radius_m: float = math.nan                      # radius: the measured one
    centerlines: dict[float, np.ndarray] = field(default_factory=dict)  # insertion m -> xy m
    source: str = ''

    def describe(self, plan_radius_m: float) -> str:
        if self.kind == 'radius':
            return f'measured {radius_label(self.radius_m)}'
        if self.kind == 'centerline':
            return f'centerline {Path(self.source).name}'
        return f'plan {radius_label(plan_radius_m)}'

    def trajectory(self, plan_radius_m: float, straight_m: float) -> JTrajectory | None:
        if self.kind in ('centerline', 'auto'):    # auto: resolve_truth per trial first
            return None
        radius = self.radius_m if self.kind == 'radius' else plan_radius_m
        return JTrajectory(straight_m, radius)


def load_centerlines(path: str | Path) -> dict[float, np.ndarray]:
    """CSV `insertion_mm,x_mm,y_mm` -> {insertion m: (N, 2) points m}, in file order."""
    path = Path(path)
    try:
        with open(path, newline='') as handle:
            rows = list(csv.DictReader(handle))
    except OSError as exc:
        raise BagError(f'{path}: cannot read the centerline CSV: {exc.strerror or exc}') from None
    needed = {'insertion_mm', 'x_mm', 'y_mm'}
    if not rows or not needed <= set(rows[0]):
        raise BagError(f'{path}: a centerline CSV needs the columns insertion_mm,x_mm,y_mm '
                       f'and at least one row; got {sorted(rows[0]) if rows else "no rows"}')
    out: dict[float, list[list[float]]] = defaultdict(list)
    for number, row in enumerate(rows, start=2):
        try:
            q, x, y = (float(row[k]) for k in ('insertion_mm', 'x_mm', 'y_mm'))
        except (TypeError, ValueError):
            raise BagError(f'{path}:{number}: not a number in {row}') from None
        if not all(math.isfinite(v) for v in (q, x, y)):
            raise BagError(f'{path}:{number}: non-finite value in {row}')
        out[round(q * 1e-3, 6)].append([x * 1e-3, y * 1e-3])
    curves = {q: np.asarray(points) for q, points in out.items()}
    for q, points in curves.items():
        if len(points) < 2:
            raise BagError(f'{path}: the centerline at {q * 1e3:g} mm has {len(points)} point; '
                           'need at least 2')
    return curves


def resample_by_arc(polyline_m: np.ndarray, arc_m: np.ndarray) -> np.ndarray:
    """Points of a polyline at arc lengths from its first point (clipped to its length)."""
    seg = np.hypot(*np.diff(polyline_m, axis=0).T)
    cumulative = np.concatenate(([0.0], np.cumsum(seg)))
    a = np.clip(arc_m, 0.0, cumulative[-1])
    return np.stack([np.interp(a, cumulative, polyline_m[:, 0]),
                     np.interp(a, cumulative, polyline_m[:, 1])], axis=-1)


def resolve_truth(truth: Truth, events: TrialEvents | None) -> tuple[Truth, str]:
    """The truth one trial is compared with, and where it came from.

    Precedence: an explicit truth (anything but `auto`) wins; else a drilling trial's own
    trial_start (a phantom and a drilled radius) gives `radius`; else the plan."""
    if truth.kind != 'auto':
        return truth, '--truth'
    if events is not None and events.phantom and events.drilled_radius_m is not None:
        return (Truth('radius', radius_m=events.drilled_radius_m),
                f'trial_start: phantom {events.phantom}, drilled radius '
                f'{radius_label(events.drilled_radius_m)}')
    return Truth('plan'), 'no --truth, no drilled radius in the bag'


def parse_truth(values: Sequence[str] | None) -> Truth:
    """--truth's words -> Truth; none at all is the plan (`Truth('auto')` is the CLI's
    default when --truth is not given)."""
    if not values or values[0] == 'plan':
        if values and len(values) > 1:
            raise BagError(f"--truth plan takes no value; got {' '.join(values)}")
        return Truth('plan')
    kind = values[0]
    if kind in ('radius', 'centerline') and len(values) != 2:
        raise BagError(f'--truth {kind} needs one value (a radius / a CSV file)')
    if kind == 'radius':
        return Truth('radius', radius_m=radius_from_label(values[1]))
    if kind == 'centerline':
        return Truth('centerline', centerlines=load_centerlines(values[1]), source=values[1])
    raise BagError(f"--truth {kind!r}: expected 'plan', 'radius R' or 'centerline CSV'")


# ------------------------------------------------------------------------------ steps

class Step(NamedTuple):
    """One insertion step: a rest of the stage (from its first joint state at rest to the
    first one that is not, exclusive; log times) or a trial runner snapshot (its recording
    window; `snapshot` set, times on the window's clock)."""

    insertion_m: float
    start_ns: int
    end_ns: int
    snapshot: Snapshot | None = None


def snapshot_steps(events: TrialEvents) -> list[Step]:
    """One step per snapshot, at its commanded stage insertion, over its window."""
    return [Step(s.stage_m, s.window_start_ns, s.window_end_ns + 1, s)
            for s in events.snapshots]


def find_rest_steps(log_ns: np.ndarray, insertion_m: np.ndarray, *,
                    rest_tolerance_m: float = 2e-5, min_rest_s: float = 0.3) -> list[Step]:
    """Runs where the insertion stays within the tolerance for at least min_rest_s.

    NaN samples (unknown insertion) end a run. Consecutive runs at the same insertion
    (within the tolerance) are one step.
    """
    t = np.asarray(log_ns, dtype=np.int64)
    q = np.asarray(insertion_m, dtype=np.float64)
    steps: list[Step] = []
    i, n = 0, q.size
    while i < n:
        if not math.isfinite(q[i]):
            i += 1
            continue
        j = i
        while j + 1 < n and math.isfinite(q[j + 1]) and abs(q[j + 1] - q[i]) <= rest_tolerance_m:
            j += 1
        if (t[j] - t[i]) * 1e-9 >= min_rest_s:
            value = float(np.median(q[i:j + 1]))
            # the rest holds until the next joint state says otherwise (or one period on)
            end = int(t[j + 1]) if j + 1 < n else int(t[j] + (t[j] - t[j - 1] if j else 0))
            if steps and abs(steps[-1].insertion_m - value) <= rest_tolerance_m:
                steps[-1] = steps[-1]._replace(end_ns=end)
            else:
                steps.append(Step(value, int(t[i]), end))
        i = j + 1
    return steps


# ------------------------------------------------------------------------------ frames

@dataclass
class FrameEvaluation:
    """Per strain frame, what live shape_node would have published (NaN where it would not)."""

    log_ns: np.ndarray
    stamp_ns: np.ndarray
    insertion_m: np.ndarray
    deployed_m: np.ndarray
    tip_error_m: np.ndarray
    shape_error_m: np.ndarray
    tip_xy_m: np.ndarray
    shapes: list[Shape | None]
    problems: Counter


def shape_values(overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """shape_node's parameter defaults with overrides, as the live node would hold them."""
    from ctsdr_shape.shape_config import default_values   # the node's own table
    values: dict[str, Any] = default_values()
    for key, value in (overrides or {}).items():
        if key not in values:
            raise BagError(f'shape parameter {key!r} does not exist; shape_node has '
                           f'{", ".join(sorted(values))}')
        values[key] = value
    return values


def build_pipeline(values: dict[str, Any], calibration: Calibration
                   ) -> tuple[ShapePipeline, InsertionTracker]:
    from ctsdr_shape.shape_config import config_from_values, tracker_from_values
    try:
        return ShapePipeline(calibration, config_from_values(values)), tracker_from_values(values)
    except (ShapeError, TypeError, ValueError) as exc:
        raise BagError(f'shape parameters: {exc}') from None


def evaluate_frames(trial: TrialData, pipeline: ShapePipeline,
                    tracker: InsertionTracker) -> FrameEvaluation:
    """Replay joint states and strain in receive order through the live code path."""
    n = len(trial.frames)
    nan = np.full(n, np.nan)
    out = FrameEvaluation(trial.strain_log_ns.copy(),
                          np.array([f.stamp_ns for f in trial.frames], dtype=np.int64),
                          nan.copy(), nan.copy(), nan.copy(), nan.copy(), np.full((n, 2), np.nan),
                          [None] * n, Counter())
    replay = InsertionReplay(trial.joints, tracker)   # the same rule as `ctsdr reprocess`
    for i, frame in enumerate(trial.frames):
        now = int(trial.strain_log_ns[i])
        replay.advance_to(now)
        try:
            insertion = tracker.insertion_m(now)
            result = pipeline.process_deployed(frame, insertion)
        except InsertionUnavailable as exc:
            out.problems[exc.problem.value] += 1
            continue
        except FrameRefused as exc:
            out.problems[exc.reason.value] += 1
            continue
        out.insertion_m[i], out.deployed_m[i] = result.insertion_m, result.deployed_m
        out.tip_xy_m[i] = result.shape.xy_m[-1]
        out.shapes[i] = result.shape
        if result.errors is not None:
            out.tip_error_m[i] = result.errors.tip_error_m
            out.shape_error_m[i] = result.errors.shape_error_m
    return out


# ------------------------------------------------------------------------------ trial

class StepEvaluation(NamedTuple):
    step: Step
    deployed_m: float
    frames: int
    tip_error_m: float
    tip_error_sd_m: float            # across the step's frames
    shape_error_m: float
    shape_error_sd_m: float
    tip_xy_m: np.ndarray
    shape_xy_m: np.ndarray           # the step's last deployed shape
    strain_mean_ue: np.ndarray       # mean strain profile over the step's frames
    s_m: np.ndarray


STEP_SOURCE_EVENTS = 'trial events'
STEP_SOURCE_RESTS = 'stage rests'
STEP_SOURCE_FIXED = 'fixed insertion'


@dataclass
class TrialEvaluation:
    trial_id: str
    bag: Path
    tube: str
    truth: str
    plan_radius_m: float
    steps: list[StepEvaluation]
    frames: FrameEvaluation
    values: dict[str, Any]
    step_source: str = STEP_SOURCE_RESTS
    status: str = 'no trial events'       # how the trial runner's trial ended
    aborted: bool = False                 # aborted or incomplete: not a complete trial
    truth_source: str = ''                # --truth, trial_start or the plan
    truth_used: Truth = Truth('plan')     # resolved (never auto)
    notes: list[str] = field(default_factory=list)

    def describe(self) -> str:
        """One line for the report: steps from where, how the trial ended, the truth."""
        line = (f'{self.trial_id} ({self.bag.name}): {len(self.steps)} steps from '
                f'{self.step_source}; {self.status}; truth {self.truth} '
                f'({self.truth_source})')
        return line + ''.join(f'; {n}' for n in self.notes)


@dataclass(frozen=True)
class EvaluationOptions:
    truth: Truth = Truth('auto')    # auto: trial_start's drilled radius, else the plan
    tube: str = ''                  # overrides custom_data ctsdr.tube
    straight_m: float = 0.015
    calibration: Calibration | None = None
    overrides: dict[str, Any] = field(default_factory=dict)
    rest_tolerance_m: float = 2e-5
    min_rest_s: float = 0.3
    settle_s: float = 0.1
    min_deployed_m: float = 5e-4
    strain_topic: str | None = None
    require_truth: bool = True      # False: without a known tube, shapes but no errors
    window_clock: str = 'stamp'     # snapshot windows against frame stamps | log times
    use_events: bool = True         # False: stage rests even when the bag has snapshots


def _centerline_errors(shape: Shape, curve: np.ndarray) -> tuple[float, float]:
    truth = resample_by_arc(curve, shape.arc_length_m[1:])
    errors = shape_errors(shape.xy_m[1:], truth, length_m=float(shape.arc_length_m[-1]))
    return errors.tip_error_m, errors.shape_error_m


def _plan_radius(options: EvaluationOptions, trial: TrialData, tube: str) -> float:
    """--tube's radius; else trial_start's radius_m; else the bag's tube label; else inf."""
    if not options.tube and trial.events is not None and trial.events.radius_m is not None:
        return trial.events.radius_m
    return radius_from_label(tube) if tube else math.inf


def _steps(trial: TrialData, options: EvaluationOptions, values: dict[str, Any],
           notes: list[str]) -> tuple[list[Step], int, str]:
    """(steps, settle ns, source): snapshots when the bag has them, else the stage's rests."""
    events = trial.events
    if options.use_events and events is not None and events.snapshots:
        return snapshot_steps(events), 0, STEP_SOURCE_EVENTS
    if events is not None and options.use_events:
        notes.append('the bag has /trial_events but no snapshot: steps from the stage rests')
    if str(values['insertion_source']) == 'fixed':
        first, last = int(trial.strain_log_ns[0]), int(trial.strain_log_ns[-1])
        # nothing moves: no settling to wait for; every frame is the one step
        return [Step(float(values['fixed_insertion_m']), first, last + 1)], 0, \
            STEP_SOURCE_FIXED
    insertion = trial.joints.joint(str(values['insertion_joint']))
    return (find_rest_steps(trial.joints.log_time_ns, insertion,
                            rest_tolerance_m=options.rest_tolerance_m,
                            min_rest_s=options.min_rest_s),
            int(options.settle_s * 1e9), STEP_SOURCE_RESTS)


def evaluate_trial(trial: TrialData, options: EvaluationOptions) -> TrialEvaluation:
    if options.window_clock not in ('stamp', 'log'):
        raise BagError(f"window clock {options.window_clock!r}: expected 'stamp' or 'log'")
    truth, truth_source = resolve_truth(options.truth, trial.events)
    tube = options.tube or trial.tube
    unknown_tube = truth.kind == 'plan' and not tube
    if unknown_tube and options.require_truth:
        raise BagError(f'{trial.path}: which tube? the bag has no custom_data ctsdr.tube; '
                       'pass --tube R39 (or R50, R117, R-inf, a radius in m)')
    plan_radius = _plan_radius(options, trial, tube)
    values = shape_values(options.overrides)
    trajectory = None if unknown_tube else truth.trajectory(plan_radius, options.straight_m)
    values['planned_enabled'] = trajectory is not None
    if trajectory is not None:
        values['planned_straight_m'] = trajectory.straight_m
        values['planned_radius_m'] = 0.0 if math.isinf(trajectory.radius_m) \
            else trajectory.radius_m
    pipeline, tracker = build_pipeline(values, options.calibration or paper_calibration())
    frames = evaluate_frames(trial, pipeline, tracker)
    notes: list[str] = []
    steps, settle_ns, source = _steps(trial, options, values, notes)
    s_ref = trial.frames[0].s_m
    evaluations = []
    empty_windows = skipped = 0
    for step in steps:
        if step.snapshot is not None:
            clock = frames.stamp_ns if options.window_clock == 'stamp' else frames.log_ns
            in_window = (clock >= step.start_ns) & (clock < step.end_ns)
            if not in_window.any():
                empty_windows += 1
        else:
            in_window = (frames.log_ns >= step.start_ns + settle_ns) & (frames.log_ns < step.end_ns)
        picked = [i for i in np.flatnonzero(in_window) if frames.shapes[i] is not None]
        if not picked:
            skipped += 1
            continue
        picked_shapes = [s for s in (frames.shapes[i] for i in picked) if s is not None]
        deployed = float(np.median(frames.deployed_m[picked]))
        if deployed < options.min_deployed_m:
            skipped += 1
            continue
        if truth.kind == 'centerline':
            curves = truth.centerlines
            nearest = min(curves, key=lambda q: abs(q - step.insertion_m))
            if abs(nearest - step.insertion_m) > 5e-4:
                skipped += 1
                continue                  # no centerline digitized at this step
            pairs = np.array([_centerline_errors(shape_i, curves[nearest])
                              for shape_i in picked_shapes])
            tip, shape = pairs[:, 0], pairs[:, 1]
        else:
            tip, shape = frames.tip_error_m[picked], frames.shape_error_m[picked]
        same_layout = [i for i in picked if trial.frames[i].s_m.shape == s_ref.shape]
        strain = (np.nanmean(np.vstack([trial.frames[i].strain_ue for i in same_layout]), axis=0)
                  if same_layout else np.full(s_ref.shape, np.nan))
        evaluations.append(StepEvaluation(
            step=step, deployed_m=deployed, frames=len(picked),
            tip_error_m=float(np.mean(tip)), tip_error_sd_m=float(np.std(tip)),
            shape_error_m=float(np.mean(shape)), shape_error_sd_m=float(np.std(shape)),
            tip_xy_m=np.mean(frames.tip_xy_m[picked], axis=0),
            shape_xy_m=picked_shapes[-1].xy_m, strain_mean_ue=strain, s_m=s_ref))
    events = trial.events
    if source == STEP_SOURCE_EVENTS:
        if skipped:
            notes.append(f'{skipped} of {len(steps)} snapshots left out (nothing deployed, '
                         'or no frame with a deployed shape)')
        if empty_windows:
            notes.append(f'{empty_windows} snapshot windows hold no frame by '
                         f'{options.window_clock} (interrogator clock off? try '
                         '--window-clock log)' if options.window_clock == 'stamp' else
                         f'{empty_windows} snapshot windows hold no frame by log time')
    if events is not None and events.other_trials:
        notes.append(f'{events.other_trials} events of another trial left out')
    return TrialEvaluation(trial_id=trial.trial_id, bag=trial.path, tube=tube or 'unknown',
                           truth='none' if unknown_tube else truth.describe(plan_radius),
                           plan_radius_m=plan_radius,
                           steps=evaluations, frames=frames, values=values,
                           step_source=source,
                           status=events.status() if events is not None else 'no trial events',
                           aborted=events is not None and not events.complete,
                           truth_source=truth_source, truth_used=truth, notes=notes)


# ------------------------------------------------------------------------------ tables

class SummaryRow(NamedTuple):
    """One (tube, truth, step) across trials."""

    tube: str
    truth: str
    insertion_mm: float
    deployed_mm: float
    trials: int
    frames: int
    tip_error_mm: float
    tip_error_sd_mm: float
    shape_error_mm: float
    shape_error_sd_mm: float
    paper: PaperRow | None
    aborted_trials: int = 0          # of `trials`: aborted or incomplete trial runner trials

    @property
    def tip_error_pct(self) -> float:
        return 100.0 * self.tip_error_mm / self.deployed_mm

    @property
    def shape_error_pct(self) -> float:
        return 100.0 * self.shape_error_mm / self.deployed_mm


def _sd(values: list[float]) -> float:
    return float(np.std(values, ddof=1)) if len(values) > 1 else math.nan


def paper_row(tube: str, truth: str) -> PaperRow | None:
    labels = {row.label: row for row in PAPER_TABLE_I}
    if truth.startswith('measured '):
        label = truth.split(' ', 1)[1]
        return labels.get(label) if label in ('R121', 'R53', 'R46', 'R-inf') else None
    return labels.get(tube) if tube in ('R117', 'R50', 'R39') else None


def summarize(trials: list[TrialEvaluation], *, step_round_mm: float = 0.1) -> list[SummaryRow]:
    groups: dict[tuple[str, str, float], list[StepEvaluation]] = defaultdict(list)
    aborted: Counter = Counter()
    for trial in trials:
        seen: dict[tuple[str, str, float], list[StepEvaluation]] = defaultdict(list)
        for step in trial.steps:
            key = (trial.tube, trial.truth,
                   round(round(step.step.insertion_m * 1e3 / step_round_mm) * step_round_mm, 6))
            seen[key].append(step)
        for key, steps in seen.items():
            aborted[key] += trial.aborted
            # forward and reverse passes at one insertion are one measurement of the trial
            groups[key].append(StepEvaluation(
                steps[0].step, float(np.mean([s.deployed_m for s in steps])),
                sum(s.frames for s in steps),
                float(np.average([s.tip_error_m for s in steps], weights=[s.frames for s in steps])),
                0.0,
                float(np.average([s.shape_error_m for s in steps],
                                 weights=[s.frames for s in steps])),
                0.0, steps[0].tip_xy_m, steps[-1].shape_xy_m, steps[-1].strain_mean_ue,
                steps[-1].s_m))
    rows = []
    last_step: dict[tuple[str, str], float] = {}
    for tube, truth, q in groups:
        last_step[(tube, truth)] = max(q, last_step.get((tube, truth), -math.inf))
    for (tube, truth, q), steps in sorted(groups.items(), key=lambda kv: (kv[0][0], kv[0][1],
                                                                          kv[0][2])):
        tips = [s.tip_error_m * 1e3 for s in steps]
        shapes = [s.shape_error_m * 1e3 for s in steps]
        rows.append(SummaryRow(
            tube=tube, truth=truth, insertion_mm=q,
            deployed_mm=float(np.mean([s.deployed_m for s in steps])) * 1e3,
            trials=len(steps), frames=sum(s.frames for s in steps),
            tip_error_mm=float(np.mean(tips)), tip_error_sd_mm=_sd(tips),
            shape_error_mm=float(np.mean(shapes)), shape_error_sd_mm=_sd(shapes),
            paper=paper_row(tube, truth) if q == last_step[(tube, truth)] else None,
            aborted_trials=aborted[(tube, truth, q)]))
    return rows


def _pm(mean: float, sd: float, pct: float) -> str:
    spread = f' ± {sd:.2f}' if math.isfinite(sd) else ''
    return f'{mean:.2f}{spread} [{pct:.2f} %]'


def markdown_table(rows: list[SummaryRow], *, with_paper: bool) -> str:
    head = ['tube', 'truth', 'step (mm)', 'deployed (mm)', 'trials', 'frames',
            'tip error (mm) [% of d]', 'shape error (mm) [% of d]']
    if with_paper:
        head += ["paper tip (mm) [% of 45 mm]", "paper shape (mm) [% of 45 mm]"]
    lines = ['| ' + ' | '.join(head) + ' |', '|' + '---|' * len(head)]
    for r in rows:
        trials = f'{r.trials} ({r.aborted_trials} aborted)' if r.aborted_trials else str(r.trials)
        cells = [r.tube, r.truth, f'{r.insertion_mm:.1f}', f'{r.deployed_mm:.1f}', trials,
                 str(r.frames), _pm(r.tip_error_mm, r.tip_error_sd_mm, r.tip_error_pct),
                 _pm(r.shape_error_mm, r.shape_error_sd_mm, r.shape_error_pct)]
        if with_paper:
            p = r.paper
            cells += ([f'{p.tip_error_mm:.2f} [{p.tip_error_pct:.2f} %]',
                       f'{p.shape_error_mm:.2f} [{p.shape_error_pct:.2f} %]']
                      if p else ['', ''])
        lines.append('| ' + ' | '.join(cells) + ' |')
    return '\n'.join(lines)


def trials_report(trials: list[TrialEvaluation]) -> str:
    """Below the table: per trial, where its steps came from, how it ended, its truth."""
    lines = ['Trials (steps from; status; truth):']
    lines += [f'- {t.describe()}' for t in trials]
    aborted = [t.trial_id for t in trials if t.aborted]
    if aborted:
        lines.append(f'NOT COMPLETE: {", ".join(aborted)} (their steps up to the stop are in '
                     'the table; the trials column counts them as aborted)')
    return '\n'.join(lines)


SUMMARY_COLUMNS = ('tube', 'truth', 'insertion_mm', 'deployed_mm', 'trials', 'frames',
                   'tip_error_mean_mm', 'tip_error_sd_mm', 'tip_error_pct_of_deployed',
                   'shape_error_mean_mm', 'shape_error_sd_mm', 'shape_error_pct_of_deployed',
                   'paper_tip_error_mm', 'paper_shape_error_mm')
TRIAL_COLUMNS = ('trial_id', 'bag', 'tube', 'truth', 'step', 'insertion_mm', 'deployed_mm',
                 'step_start_s', 'step_end_s', 'frames', 'tip_error_mm', 'tip_error_sd_mm',
                 'shape_error_mm', 'shape_error_sd_mm', 'tip_x_mm', 'tip_y_mm',
                 'step_source', 'trial_status', 'snapshot_step', 'phase', 'actuator', 'arm_mm',
                 'stage_mm')


def write_summary_csv(rows: list[SummaryRow], path: Path) -> None:
    with open(path, 'w', newline='') as handle:
        writer = csv.writer(handle)
        writer.writerow(SUMMARY_COLUMNS)
        for r in rows:
            writer.writerow([r.tube, r.truth, f'{r.insertion_mm:.3f}', f'{r.deployed_mm:.4f}',
                             r.trials, r.frames, f'{r.tip_error_mm:.6f}', f'{r.tip_error_sd_mm:.6f}',
                             f'{r.tip_error_pct:.4f}', f'{r.shape_error_mm:.6f}',
                             f'{r.shape_error_sd_mm:.6f}', f'{r.shape_error_pct:.4f}',
                             r.paper.tip_error_mm if r.paper else '',
                             r.paper.shape_error_mm if r.paper else ''])


def trial_rows(trials: list[TrialEvaluation]) -> list[list[object]]:
    rows = []
    for trial in trials:
        for index, s in enumerate(trial.steps):
            snap = s.step.snapshot
            rows.append([trial.trial_id, str(trial.bag), trial.tube, trial.truth, index,
                         round(s.step.insertion_m * 1e3, 4), round(s.deployed_m * 1e3, 4),
                         s.step.start_ns * 1e-9, s.step.end_ns * 1e-9, s.frames,
                         s.tip_error_m * 1e3, s.tip_error_sd_m * 1e3, s.shape_error_m * 1e3,
                         s.shape_error_sd_m * 1e3, s.tip_xy_m[0] * 1e3, s.tip_xy_m[1] * 1e3,
                         trial.step_source, trial.status,
                         *((snap.step, snap.phase, snap.actuator, round(snap.arm_m * 1e3, 4),
                            round(snap.stage_m * 1e3, 4)) if snap else ('',) * 5)])
    return rows


def write_trials_csv(trials: list[TrialEvaluation], path: Path) -> None:
    with open(path, 'w', newline='') as handle:
        writer = csv.writer(handle)
        writer.writerow(TRIAL_COLUMNS)
        writer.writerows(trial_rows(trials))
