"""What the mock ODiSI measures: its data sources, ROS-free.

A `DataSource` gives the sensor layout the mock announces in its metadata and the strain
of each measurement tick. Two exist: `ModelSource`, the physical model of the CT-SDR's
sensing assembly (`sensing_model.SensingModel`, built by `build_model` from a
`ModelConfig`) with the insertion from a callback, and `ExportSource`, an ODiSI export
file replayed row by row. The server (`mock_odisi.MockOdisi`) only streams what a source
gives, so neither source knows about sockets and the server knows no physics.
"""
from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, NamedTuple

import numpy as np

from ctsdr_interrogator.errors import InterrogatorError
from ctsdr_interrogator.export_file import ExportFile, read_export
from ctsdr_interrogator.protocol import Gage, Segment, SensorConfig
from ctsdr_interrogator.sensing_model import (Drilling, Effects, FiberLayout, SensingModel,
                                              paper_drilled_radius_m, tube_radius_m)
from ctsdr_shape.calibration import load_calibration, paper_calibration
from ctsdr_shape.errors import ShapeError
from ctsdr_shape.geometry import InsertionGeometry
from ctsdr_shape.trajectory import JTrajectory


class Frame(NamedTuple):
    """What the data source gives for one measurement tick."""

    strain_ue: np.ndarray
    quality: np.ndarray
    stamp_ns: int | None = None   # None: the mock's clock


class DataSource:
    """Sensor layout and per-tick data of the mocked channel."""

    sensor: SensorConfig
    rate_hz: float

    def frame(self, t_s: float) -> Frame | None:   # None: source exhausted
        raise NotImplementedError

    def tare(self) -> np.ndarray:
        return np.zeros(self.sensor.gauge_count)

    def shortened(self, drop: int) -> 'DataSource':
        """The source after a layout change (fault); sources that cannot change stay as are."""
        return self


class ModelSource(DataSource):
    """The physical model, with insertion from a callback (joint_states, parameter, profile)."""

    def __init__(self, model: SensingModel, *, channel: int, rate_hz: float,
                 insertion_m: Callable[[float], float], sensor_name: str = 'ctsdr_ssa',
                 drill_rad_s: Callable[[float], float] = lambda t_s: 0.0) -> None:
        self.model = model
        self.rate_hz = rate_hz
        self.insertion_m = insertion_m
        self.drill_rad_s = drill_rad_s
        layout = model.layout
        self._count = layout.gauge_count
        self.sensor = SensorConfig(
            channel=channel, sensor_name=sensor_name, sensor_type='HD65',
            length_m=round(layout.gauge_count * layout.pitch_m, 9),
            gage_pitch_m=layout.pitch_m, units='microstrain',
            segments=(Segment('default', layout.first_gauge_s_m, layout.gauge_count, 0),))

    def frame(self, t_s: float) -> Frame:
        strain, quality = self.model.measure(self.insertion_m(t_s),
                                             drill_rad_s=self.drill_rad_s(t_s), t_s=t_s)
        return Frame(strain[:self._count], quality[:self._count])

    def shortened(self, drop: int) -> 'ModelSource':
        """The same fiber with its last `drop` gauges no longer configured."""
        out = copy.copy(self)
        out._count = max(1, self._count - drop)
        segment = dataclasses.replace(self.sensor.segments[0], size=out._count)
        out.sensor = dataclasses.replace(
            self.sensor, sensor_name=self.sensor.sensor_name + '_changed',
            length_m=round(out._count * self.sensor.gage_pitch_m, 9), segments=(segment,))
        return out


@dataclass
class ModelConfig:
    """Everything the mock's model is built from; layout and effect defaults are theirs."""

    channel: int = 1
    rate_hz: float = 31.25
    gauge_count: int = FiberLayout.gauge_count
    pitch_m: float = FiberLayout.pitch_m
    first_gauge_s_m: float = FiberLayout.first_gauge_s_m
    lead_in_m: float = FiberLayout.lead_in_m
    tip_s_m: float = InsertionGeometry.tip_s_m
    exit_s_at_zero_m: float = InsertionGeometry.exit_s_at_zero_m
    travel_m: float = InsertionGeometry.travel_m
    straight_m: float = 0.015
    tube_radius_m: float = 0.050
    bend_sign: int = 1
    calibration_file: str = ''
    ideal: bool = False
    sensitivity: float = Effects.sensitivity
    transition_m: float = Effects.transition_m
    noise_ue: float = Effects.noise_ue
    null_probability: float = Effects.null_probability
    seed: int = 0
    # drilling mode (sensing_model.Drilling); drilled_radius_m < 0: the paper's for the tube
    drilling: bool = False
    phantom_entry_m: float = 0.0
    drilled_radius_m: float = -1.0
    vibration_ue: float = Drilling.vibration_ue
    tissue_noise_ue: float = Drilling.tissue_noise_ue
    drill_spin_threshold_rad_s: float = Drilling.spin_threshold_rad_s

    @property
    def drilling_mode(self) -> Drilling | None:
        """The Drilling these fields describe (None when off); raises on bad values."""
        drilled = (paper_drilled_radius_m(tube_radius_m(self.tube_radius_m))
                   if self.drilled_radius_m < 0.0 else tube_radius_m(self.drilled_radius_m))
        # checked while off too, so a bad value is refused when set, not when switched on
        mode = Drilling(drilled_radius_m=drilled, entry_m=self.phantom_entry_m,
                        vibration_ue=self.vibration_ue, tissue_noise_ue=self.tissue_noise_ue,
                        spin_threshold_rad_s=self.drill_spin_threshold_rad_s)
        return mode if self.drilling else None

    @property
    def geometry(self) -> InsertionGeometry:
        try:
            return InsertionGeometry(tip_s_m=self.tip_s_m, exit_s_at_zero_m=self.exit_s_at_zero_m,
                                     travel_m=self.travel_m)
        except ShapeError as exc:
            raise InterrogatorError(str(exc)) from None


def build_model(cfg: ModelConfig) -> SensingModel:
    calibration = load_calibration(cfg.calibration_file) if cfg.calibration_file \
        else paper_calibration()
    effects = Effects.ideal() if cfg.ideal else Effects(
        sensitivity=cfg.sensitivity, transition_m=cfg.transition_m, noise_ue=cfg.noise_ue,
        null_probability=cfg.null_probability)
    layout = FiberLayout(gauge_count=cfg.gauge_count, pitch_m=cfg.pitch_m,
                         first_gauge_s_m=cfg.first_gauge_s_m, lead_in_m=cfg.lead_in_m)
    trajectory = JTrajectory(cfg.straight_m, tube_radius_m(cfg.tube_radius_m), cfg.bend_sign)
    return SensingModel(layout=layout, trajectory=trajectory, calibration=calibration,
                        effects=effects, geometry=cfg.geometry, seed=cfg.seed,
                        drilling=cfg.drilling_mode)


def sensor_from_export(export: ExportFile) -> SensorConfig:
    """One evenly pitched segment when the positions allow it, else one gage per column."""
    x = export.x_m
    pitch = export.pitch_m
    if not np.isfinite(pitch) or pitch <= 0.0:
        pitch = float(np.median(np.diff(x))) if x.size > 1 else 0.65e-3
    even = x.size > 0 and np.allclose(x, x[0] + np.arange(x.size) * pitch, atol=1e-7)
    gages: tuple[Gage, ...]
    segments: tuple[Segment, ...]
    if even:
        gages, segments = (), (Segment('default', float(x[0]), int(x.size), 0),)
    else:
        names = export.names or tuple(f'g{i}' for i in range(x.size))
        gages = tuple(Gage(str(n), float(loc), i) for i, (n, loc) in enumerate(zip(names, x)))
        segments = ()
    return SensorConfig(channel=export.channel, sensor_name=export.get('sensor name'),
                        sensor_type=export.get('sensor type'),
                        length_m=float(x[-1] - x[0]) if x.size else 0.0, gage_pitch_m=pitch,
                        units=export.units, gages=gages, segments=segments)


class ExportSource(DataSource):
    """Rows of an export in order, with the file's timestamps, at `speed` x the file rate."""

    def __init__(self, export: ExportFile, *, speed: float = 1.0) -> None:
        if not speed > 0.0:
            raise InterrogatorError(f'replay speed = {speed}: expected > 0')
        rate = export.rate_hz
        if not np.isfinite(rate) or rate <= 0.0:
            rate = 31.25
        self.export = export
        self.rate_hz = rate * speed
        self.sensor = sensor_from_export(export)
        self._next = 0

    @classmethod
    def from_file(cls, path: str | Path, *, speed: float = 1.0) -> 'ExportSource':
        return cls(read_export(path), speed=speed)

    def frame(self, t_s: float) -> Frame | None:
        if self._next >= self.export.strain_ue.shape[0]:
            return None
        i = self._next
        self._next += 1
        strain = self.export.strain_ue[i]
        quality = np.where(np.isfinite(strain), 1.0, 0.0)
        return Frame(strain, quality, int(self.export.stamps_ns[i]))

    def tare(self) -> np.ndarray:
        tare = self.export.tare_ue
        return np.zeros(self.export.x_m.size) if tare is None else tare
