"""An ODiSI export file as the mock's data source: the file streamed through the protocol."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ctsdr_interrogator.errors import InterrogatorError
from ctsdr_interrogator.export_file import ExportFile, read_export
from ctsdr_interrogator.mock_odisi import DataSource, Frame
from ctsdr_interrogator.protocol import Gage, Segment, SensorConfig


def sensor_from_export(export: ExportFile) -> SensorConfig:
    """One evenly pitched segment when the positions allow it, else one gage per column."""
    x = export.x_m
    pitch = export.pitch_m
    if not np.isfinite(pitch) or pitch <= 0.0:
        pitch = float(np.median(np.diff(x))) if x.size > 1 else 0.65e-3
    even = x.size > 0 and np.allclose(x, x[0] + np.arange(x.size) * pitch, atol=1e-7)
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
