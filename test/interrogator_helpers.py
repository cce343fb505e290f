"""Builders for ODiSI test streams, shared by the interrogator tests."""
from __future__ import annotations

import numpy as np

from ctsdr_interrogator.checksum import FrameFormat
from ctsdr_interrogator.encoding import (Instrument, encode_document, measurement_document,
                                         metadata_document, tare_document)
from ctsdr_interrogator.protocol import Gage, Segment, SensorConfig, SystemStatus

FMT = FrameFormat()
INSTRUMENT = Instrument()
STAMP_NS = 1_760_000_000_250_125_000   # 2025-10-09T08:53:20.250125Z


def full_sensor(count: int = 20, *, channel: int = 1, start_mm: float = 0.0,
                pitch_mm: float = 0.65) -> SensorConfig:
    return SensorConfig(channel=channel, sensor_name='fiber', sensor_type='HD65',
                        length_m=count * pitch_mm * 1e-3, gage_pitch_m=pitch_mm * 1e-3,
                        units='microstrain',
                        segments=(Segment('default', start_mm * 1e-3, count, 0),))


def gages_sensor() -> SensorConfig:
    return SensorConfig(channel=1, sensor_name='fiber', sensor_type='HD65', length_m=1.0,
                        gage_pitch_m=0.65e-3, units='microstrain',
                        gages=(Gage('g1', 0.100, 0), Gage('g2', 0.2505, 1)),
                        segments=(Segment('tip', 0.400, 5, 2), Segment('b', 0.5, 3, 3)))


def metadata_frame(status: SystemStatus = SystemStatus.MEASURING,
                   sensors: tuple[SensorConfig, ...] | None = None) -> bytes:
    sensors = (full_sensor(),) if sensors is None else sensors
    return encode_document(metadata_document(status=status, sensors=sensors, rate_hz=31.25,
                                             instrument=INSTRUMENT), FMT)


def ack_frame() -> bytes:
    return encode_document(metadata_document(status=SystemStatus.ACKNOWLEDGED, sensors=(),
                                             rate_hz=0, instrument=INSTRUMENT), FMT)


def strain_values(count: int, sequence: int) -> np.ndarray:
    values = np.round(np.sin(np.arange(count) * 0.1 + sequence) * 1000.0, 3)
    values[sequence % count] = np.nan
    return values


def measurement_frame(sequence: int, count: int = 20, *, channel: int = 1,
                      stamp_ns: int = STAMP_NS, **overrides) -> bytes:
    doc = measurement_document(sequence=sequence, stamp_ns=stamp_ns + sequence * 32_000_000,
                               channel=channel, data=strain_values(count, sequence),
                               quality=np.full(count, 0.9), instrument=INSTRUMENT)
    doc.update(overrides)
    return encode_document(doc, FMT)


def tare_frame(count: int = 20, channel: int = 1) -> bytes:
    return encode_document(tare_document(channel=channel, data=np.arange(count) * 0.5,
                                         instrument=INSTRUMENT), FMT)


def session_stream(n_measurements: int = 3, count: int = 20) -> bytes:
    """A realistic session: ack, stopped, tare, measuring, measurements."""
    parts = [ack_frame(), metadata_frame(SystemStatus.STOPPED, (full_sensor(count),)),
             tare_frame(count), metadata_frame(SystemStatus.MEASURING, (full_sensor(count),))]
    parts += [measurement_frame(i, count) for i in range(n_measurements)]
    return b''.join(parts)
