"""Correct the jig calibration from trials (`ctsdr calibrate --in-situ BAG... --tube R39`).

The paper's jig calibration was made with the sensor in a slot; in the drill the loose fit
lowers the measured curvature (its Discussion), which caused most of its tip error. From
free-bending trials with known tubes this fits, per bending direction (the sign of the
strain), one gain g so that

    kappa_true = g * kappa_jig(strain)

by least squares through the origin over every gauge that sits well inside the deployed
arc at a rest of the stage (more than `--margin-mm` past the guide exit and before the
tip, so the transition ramps are left out), with kappa_true = bend_sign / R of the tube.
The corrected calibration keeps the jig's models and scales them: a power law's a becomes
a / g, a linear beam's core offset d becomes d / g. A direction no trial bent is kept as
it was, and the report says so.

Reported: the gain per direction (fitted on all tubes, and on each tube alone: a gain that
changes with the radius is a sign the model is too simple), and the tip and shape error
per step before and after, cross-validated: for each tube, the gain is fitted on the other
tubes only and evaluated on that tube.

Limits: one gain per direction models a uniform sensitivity loss only. It cannot fix a
strain-dependent error (the power law's exponent), the ramps at curvature changes, a
twist of the bending plane, or a loss that depends on the tube (e.g. the torque coil
pulling the sensor toward the outer wall more in tight bends); it assumes the tube's
nominal radius is the true one (free bending; in bone use the measured radius) and needs
at least one curved tube per direction it corrects.
"""
from __future__ import annotations

import hashlib
import math
from dataclasses import replace
from typing import NamedTuple, Sequence

import numpy as np

from ctsdr_bag.errors import BagError
from ctsdr_bag.evaluate import (EvaluationOptions, TrialEvaluation, evaluate_trial,
                                radius_from_label)
from ctsdr_bag.trial_data import TrialData
from ctsdr_shape.calibration import (Calibration, LinearBeamModel, PowerLawModel, Provenance)
from ctsdr_shape.errors import ShapeError


class DirectionFit(NamedTuple):
    gain: float            # kappa_true / kappa_jig; NaN = no data in this direction
    n_gauges: int


class InSituFit(NamedTuple):
    positive: DirectionFit
    negative: DirectionFit


class Trial(NamedTuple):
    data: TrialData
    tube: str


def _samples(trial: Trial, evaluation: TrialEvaluation, calibration: Calibration,
             margin_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(kappa_jig, kappa_true) of the gauges well inside the deployed arc, at every step."""
    from ctsdr_shape.shape_config import config_from_values
    radius = radius_from_label(trial.tube)
    if math.isinf(radius):
        return np.zeros(0), np.zeros(0)
    config = config_from_values(evaluation.values)
    kappa_true = int(evaluation.values['planned_bend_sign']) / radius
    jig, true = [], []
    for step in evaluation.steps:
        x = config.geometry.position_from_exit_m(step.s_m, step.step.insertion_m)
        inside = (x > margin_m) & (x < step.deployed_m - margin_m) & np.isfinite(step.strain_mean_ue)
        if not inside.any():
            continue
        kappa = calibration.curvature_per_m(step.strain_mean_ue[inside])
        jig.append(kappa)
        true.append(np.full(kappa.size, kappa_true))
    if not jig:
        return np.zeros(0), np.zeros(0)
    return np.concatenate(jig), np.concatenate(true)


def fit_gains(samples: Sequence[tuple[np.ndarray, np.ndarray]]) -> InSituFit:
    jig = np.concatenate([s[0] for s in samples]) if samples else np.zeros(0)
    true = np.concatenate([s[1] for s in samples]) if samples else np.zeros(0)
    fits = []
    for positive in (True, False):
        pick = (jig > 0) if positive else (jig < 0)
        pick &= np.sign(true) == np.sign(jig)
        n = int(pick.sum())
        gain = float(np.dot(jig[pick], true[pick]) / np.dot(jig[pick], jig[pick])) if n else math.nan
        fits.append(DirectionFit(gain, n))
    return InSituFit(*fits)


def _scaled(model, gain: float):
    if not math.isfinite(gain):
        return model
    if isinstance(model, PowerLawModel):
        return PowerLawModel(a_mm=model.a_mm / gain, b=model.b)
    if isinstance(model, LinearBeamModel):
        return LinearBeamModel(core_offset_m=model.core_offset_m / gain)
    raise BagError(f'cannot scale a {type(model).__name__}')


def corrected(calibration: Calibration, fit: InSituFit, provenance: Provenance) -> Calibration:
    try:
        return Calibration(_scaled(calibration.positive, fit.positive.gain),
                           _scaled(calibration.negative, fit.negative.gain), provenance)
    except ShapeError as exc:
        raise BagError(f'the fitted gains give an invalid calibration: {exc}') from None


def bags_digest(trials: Sequence[Trial]) -> str:
    digest = hashlib.sha256()
    for trial in trials:
        digest.update(trial.data.path.name.encode())
        for file in sorted(trial.data.path.iterdir()):
            if file.is_file():
                digest.update(file.read_bytes())
    return digest.hexdigest()


class ErrorRow(NamedTuple):
    tube: str
    step_mm: float
    fitted_on: str
    tip_before_mm: float
    tip_after_mm: float
    shape_before_mm: float
    shape_after_mm: float


def _step_errors(evaluations: Sequence[TrialEvaluation]) -> dict[float, tuple[float, float]]:
    by_step: dict[float, list[tuple[float, float]]] = {}
    for evaluation in evaluations:
        for step in evaluation.steps:
            by_step.setdefault(round(step.step.insertion_m * 1e3, 1), []).append(
                (step.tip_error_m * 1e3, step.shape_error_m * 1e3))
    return {q: (float(np.mean([v[0] for v in vals])), float(np.mean([v[1] for v in vals])))
            for q, vals in sorted(by_step.items())}


def run_in_situ(trials: Sequence[Trial], base: Calibration, options: EvaluationOptions, *,
                margin_m: float) -> tuple[InSituFit, dict[str, InSituFit], list[ErrorRow]]:
    """Fit on all tubes, on each tube alone, and cross-validate (leave one tube out)."""
    def evaluate(trial: Trial, calibration: Calibration) -> TrialEvaluation:
        return evaluate_trial(trial.data, replace(options, tube=trial.tube,
                                                  calibration=calibration))

    before = [evaluate(t, base) for t in trials]
    samples = [_samples(t, e, base, margin_m) for t, e in zip(trials, before)]
    overall = fit_gains(samples)
    tubes = sorted({t.tube for t in trials})
    per_tube = {tube: fit_gains([s for s, t in zip(samples, trials) if t.tube == tube])
                for tube in tubes}
    rows: list[ErrorRow] = []
    for tube in tubes:
        others = [s for s, t in zip(samples, trials) if t.tube != tube]
        fitted_on = ', '.join(x for x in tubes if x != tube) if len(tubes) > 1 else ''
        if not fitted_on:   # one tube only: no held-out estimate, say so in the table
            others, fitted_on = [s for s, t in zip(samples, trials) if t.tube == tube], \
                f'{tube} (in-sample: a single tube cannot be cross-validated)'
        fold = corrected(base, fit_gains(others), base.provenance)
        held = [(t, e) for t, e in zip(trials, before) if t.tube == tube]
        after = _step_errors([evaluate(t, fold) for t, _ in held])
        for step_mm, (tip_b, shape_b) in _step_errors([e for _, e in held]).items():
            tip_a, shape_a = after.get(step_mm, (math.nan, math.nan))
            rows.append(ErrorRow(tube, step_mm, fitted_on, tip_b, tip_a, shape_b, shape_a))
    return overall, per_tube, rows


def report(overall: InSituFit, per_tube: dict[str, InSituFit], rows: list[ErrorRow]) -> str:
    def gain(fit: DirectionFit) -> str:
        return (f'{fit.gain:.4f} ({fit.n_gauges} gauge samples)' if math.isfinite(fit.gain)
                else 'no data: kept the jig calibration')
    lines = ['In-situ gain kappa_true / kappa_jig per direction', '',
             '| fitted on | positive strain | negative strain |', '|---|---|---|',
             f'| all tubes | {gain(overall.positive)} | {gain(overall.negative)} |']
    lines += [f'| {tube} alone | {gain(f.positive)} | {gain(f.negative)} |'
              for tube, f in per_tube.items()]
    lines += ['', 'Error per step before (jig) and after (in-situ), cross-validated: each '
              'tube evaluated with the gain fitted on the others', '',
              '| tube | step (mm) | gain fitted on | tip before (mm) | tip after (mm) | '
              'shape before (mm) | shape after (mm) |', '|---|---|---|---|---|---|---|']
    lines += [f'| {r.tube} | {r.step_mm:.1f} | {r.fitted_on} | {r.tip_before_mm:.3f} | '
              f'{r.tip_after_mm:.3f} | {r.shape_before_mm:.3f} | {r.shape_after_mm:.3f} |'
              for r in rows]
    return '\n'.join(lines)
