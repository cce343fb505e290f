"""One trial as plain tables for other tools (`ctsdr export BAG --csv DIR | --mat FILE`).

What is written (SI units, named in every column / variable):
- the recorded strain (one row per frame, one column per gauge) and gauge positions;
- the stage's joint states (insertion, its velocity, the drill's velocity);
- per frame, the deployed shape's insertion, length, tip and errors, recomputed with the
  live code path (`evaluate.evaluate_frames`), and every deployed shape point by point;
- per insertion step, the evaluation (`evaluate`'s per-trial rows);
- any recorded nav_msgs/Path topic (shape, shape_fiber, planned_shape) point by point.
CSV through the csv module (pandas is not a dependency); .mat through scipy.io (v5).
ROS-free and CLI-free; the command line is `ctsdr_bag.verbs.export`.
"""
from __future__ import annotations

import csv
import os
import shutil
import tempfile
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from ctsdr_bag.errors import BagError
from ctsdr_bag.evaluate import TRIAL_COLUMNS, TrialEvaluation, trial_rows
from ctsdr_bag.trial_data import TrialData

FRAME_COLUMNS = ('log_time_s', 'stamp_s', 'insertion_m', 'deployed_m', 'tip_x_m', 'tip_y_m',
                 'tip_error_m', 'shape_error_m')
JOINT_COLUMNS = ('log_time_s', 'insertion_m', 'insertion_velocity_mps', 'drill_velocity_rad_s')


class ExportTables:
    """Everything an export writes, as arrays (shared by CSV and .mat)."""

    def __init__(self, trial: TrialData, evaluation: TrialEvaluation) -> None:
        self.trial, self.evaluation = trial, evaluation
        self.s_m, self.strain_ue = trial.strain_matrix()
        same = [i for i, f in enumerate(trial.frames) if f.s_m.shape == self.s_m.shape]
        self.strain_rows = np.asarray(same, dtype=np.int64)
        self.skipped_layout = len(trial.frames) - len(same)
        joint = str(evaluation.values['insertion_joint'])
        self.joint = np.column_stack([
            trial.joints.log_time_ns * 1e-9, trial.joints.joint(joint),
            trial.joints.joint(joint, 'velocity'), trial.joints.joint('ctsdr_drill', 'velocity')
        ]) if trial.joints.log_time_ns.size else np.zeros((0, 4))
        f = evaluation.frames
        self.frames = np.column_stack([f.log_ns * 1e-9, f.stamp_ns * 1e-9, f.insertion_m,
                                       f.deployed_m, f.tip_xy_m[:, 0], f.tip_xy_m[:, 1],
                                       f.tip_error_m, f.shape_error_m])


def _write_csv(path: Path, header: Sequence[str], rows: Iterable[Sequence[object]]) -> None:
    with open(path, 'w', newline='') as handle:
        writer = csv.writer(handle)
        writer.writerow(header)
        writer.writerows(rows)


def _num(value: float) -> str:
    return repr(float(value)) if np.isfinite(value) else 'nan'


def write_csv(tables: ExportTables, folder: Path) -> list[Path]:
    """All CSV files, or none: they are written into a scratch folder beside `folder` and
    moved in only once every one is complete, so a full disk leaves no half table."""
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise BagError(f'{folder}: exists and is not a folder')
    folder.parent.mkdir(parents=True, exist_ok=True)
    scratch = Path(tempfile.mkdtemp(prefix=f'.{folder.name}.', suffix='.partial',
                                    dir=folder.parent))
    try:
        names = _write_csv_files(tables, scratch)
        folder.mkdir(exist_ok=True)
        for name in names:
            os.replace(scratch / name, folder / name)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    return [folder / name for name in names]


def _write_csv_files(tables: ExportTables, folder: Path) -> list[str]:
    written = []
    trial, evaluation = tables.trial, tables.evaluation

    def out(name: str) -> Path:
        written.append(name)
        return folder / name

    _write_csv(out('gauges.csv'), ('gauge', 's_m'),
               ((i, _num(s)) for i, s in enumerate(tables.s_m)))
    header = ['log_time_s', 'stamp_s'] + [f'g{i:05d}_strain_ue' for i in range(tables.s_m.size)]
    _write_csv(out('strain.csv'), header,
               ([_num(trial.strain_log_ns[i] * 1e-9), _num(trial.frames[i].stamp_ns * 1e-9)]
                + [f'{v:.9g}' for v in row]   # float32 round-trips
                for i, row in zip(tables.strain_rows, tables.strain_ue)))
    _write_csv(out('joint_states.csv'), JOINT_COLUMNS,
               ([_num(v) for v in row] for row in tables.joint))
    _write_csv(out('frames.csv'), FRAME_COLUMNS,
               ([_num(v) for v in row] for row in tables.frames))

    def shape_rows():
        for i, shape in enumerate(evaluation.frames.shapes):
            if shape is None:
                continue
            for p in range(shape.n_points):
                yield (i, _num(evaluation.frames.log_ns[i] * 1e-9), p,
                       _num(shape.arc_length_m[p]), _num(shape.x_m[p]), _num(shape.y_m[p]),
                       _num(shape.heading_rad[p]))
    _write_csv(out('deployed_shapes.csv'), ('frame', 'log_time_s', 'point', 'arc_length_m',
                                            'x_m', 'y_m', 'heading_rad'), shape_rows())
    _write_csv(out('steps.csv'), TRIAL_COLUMNS, trial_rows([evaluation]))
    for topic, series in trial.paths.items():
        rows = ((n, _num(series.log_time_ns[n] * 1e-9), _num(series.stamp_ns[n] * 1e-9),
                 series.frame_id[n], p, _num(xy[0]), _num(xy[1]))
                for n, points in enumerate(series.xy_m) for p, xy in enumerate(points))
        _write_csv(out(f"recorded_{topic.replace('/', '_')}.csv"),
                   ('message', 'log_time_s', 'stamp_s', 'frame_id', 'point', 'x_m', 'y_m'), rows)
    return written


def write_mat(tables: ExportTables, path: Path) -> None:
    from scipy.io import savemat
    trial, evaluation = tables.trial, tables.evaluation
    steps = evaluation.steps
    shapes = np.empty(len(evaluation.frames.shapes), dtype=object)
    for i, shape in enumerate(evaluation.frames.shapes):
        shapes[i] = shape.xy_m if shape is not None else np.zeros((0, 2))
    data = {
        'trial_id': trial.trial_id, 'tube': evaluation.tube, 'truth': evaluation.truth,
        'bag': str(trial.path),
        'units': 'SI: m, s, rad, m/s, rad/s; strain in microstrain (ue)',
        's_m': tables.s_m, 'strain_ue': tables.strain_ue,
        'strain_log_time_s': trial.strain_log_ns[tables.strain_rows] * 1e-9,
        'strain_stamp_s': np.array([trial.frames[i].stamp_ns for i in tables.strain_rows]) * 1e-9,
        'joint_log_time_s': tables.joint[:, 0], 'insertion_m': tables.joint[:, 1],
        'insertion_velocity_mps': tables.joint[:, 2], 'drill_velocity_rad_s': tables.joint[:, 3],
        'frame_log_time_s': tables.frames[:, 0], 'frame_insertion_m': tables.frames[:, 2],
        'frame_deployed_m': tables.frames[:, 3], 'frame_tip_xy_m': tables.frames[:, 4:6],
        'frame_tip_error_m': tables.frames[:, 6], 'frame_shape_error_m': tables.frames[:, 7],
        'frame_deployed_shape_xy_m': shapes,
        'step_insertion_m': np.array([s.step.insertion_m for s in steps]),
        'step_deployed_m': np.array([s.deployed_m for s in steps]),
        'step_frames': np.array([s.frames for s in steps], dtype=np.float64),
        'step_tip_error_m': np.array([s.tip_error_m for s in steps]),
        'step_shape_error_m': np.array([s.shape_error_m for s in steps]),
        'custom_data': {k.replace('.', '_'): v for k, v in trial.custom_data.items()} or 'none',
    }
    path = Path(path)
    if path.is_dir():
        raise BagError(f'{path}: is a folder; --mat takes a file name (e.g. trial.mat)')
    # Written beside the target and renamed into place: a full disk leaves the old file
    # (or none), never half a .mat.
    handle, scratch = tempfile.mkstemp(prefix=f'.{path.name}.', suffix='.partial',
                                       dir=path.parent if str(path.parent) else '.')
    try:
        with os.fdopen(handle, 'wb') as stream:
            savemat(stream, data, do_compression=True, long_field_names=True)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(scratch, 0o666 & ~umask)           # as open() would have made it
        os.replace(scratch, path)
    except BaseException:
        Path(scratch).unlink(missing_ok=True)
        raise
