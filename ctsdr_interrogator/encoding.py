"""ODiSI messages as the instrument writes them: the encoding side, for the mock, tests, bench.

The receiving side (records, decoding) is `protocol.py`; both follow
docs/odisi-streaming.md, so the mock and the client speak the same bytes. Records carry
metres and microstrain; the wire carries mm (locations, pitch), m (length), microstrain.
"""
from __future__ import annotations

import datetime as _dt
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np
import orjson

from ctsdr_interrogator.checksum import FrameFormat
from ctsdr_interrogator.protocol import (MEASUREMENT_VERSION, UINT32_MODULUS, SensorConfig,
                                         SystemStatus)
from ctsdr_shape.strain import NS_PER_S

@dataclass(frozen=True)
class Instrument:
    """Identity fields the instrument puts in its messages."""

    product: str = 'ODiSI 6104'
    serial_number: str = 'MOCK-0001'
    software_version: str = '2.4.2'
    hardware_version: str = '1'
    time_zone: str = 'UTC'


def sensor_document(sensor: SensorConfig) -> dict[str, Any]:
    doc: dict[str, Any] = {
        'channel': sensor.channel, 'sensor name': sensor.sensor_name,
        'sensor type': sensor.sensor_type, 'length (m)': sensor.length_m,
        'gage pitch (mm)': round(sensor.gage_pitch_m * 1e3, 6), 'units': sensor.units}
    if sensor.gages:
        doc['gages'] = [{'gage name': g.name, 'location (mm)': round(g.location_m * 1e3, 6),
                         'index': g.index} for g in sensor.gages]
    if sensor.segments:
        doc['segments'] = [{'segment name': s.name, 'location (mm)': round(s.location_m * 1e3, 6),
                            'size': s.size, 'index': s.index} for s in sensor.segments]
    return doc


def metadata_document(*, status: SystemStatus, sensors: Sequence[SensorConfig],
                      rate_hz: float, instrument: Instrument, test_name: str = '',
                      notes: str = '') -> dict[str, Any]:
    if status is SystemStatus.ACKNOWLEDGED:  # what the instrument sends on connect
        return {'message type': 'metadata', 'system status': '', 'measurement rate': 0,
                'sensors': [], 'test name': '', 'notes': '', 'product': '', 'file type': '',
                'software version': '', 'hardware version': ''}
    return {'message type': 'metadata', 'system status': status.value,
            'measurement rate': rate_hz, 'sensors': [sensor_document(s) for s in sensors],
            'test name': test_name, 'notes': notes, 'product': instrument.product,
            'file type': 'ODiSI 6xxx streaming', 'software version': instrument.software_version,
            'hardware version': instrument.hardware_version}


def time_fields(stamp_ns: int) -> dict[str, int]:
    # Any date the wire can write (tests send 2100 on purpose), not only ROS-time ones.
    seconds, sub_ns = divmod(int(stamp_ns), NS_PER_S)
    t = _dt.datetime.fromtimestamp(seconds, tz=_dt.timezone.utc)
    micros = sub_ns // 1000
    return {'year': t.year, 'month': t.month, 'day': t.day, 'hours': t.hour,
            'minutes': t.minute, 'seconds': t.second, 'milliseconds': micros // 1000,
            'microseconds': micros}


def measurement_document(*, sequence: int, stamp_ns: int, channel: int, data: Sequence[Any] | np.ndarray,
                         quality: Sequence[Any] | np.ndarray, instrument: Instrument,
                         gauge_count: int | None = None) -> dict[str, Any]:
    doc: dict[str, Any] = {'message type': 'measurement', 'message version': MEASUREMENT_VERSION,
                           'product': instrument.product,
                           'system serial number': instrument.serial_number,
                           'sequence number': int(sequence) % UINT32_MODULUS}
    doc.update(time_fields(stamp_ns))
    doc.update({'time zone': instrument.time_zone, 'channel': channel,
                'number of gages': len(data) if gauge_count is None else gauge_count,
                'data': data, 'quality factor': quality})
    return doc


def tare_document(*, channel: int, data: Sequence[Any] | np.ndarray,
                  instrument: Instrument) -> dict[str, Any]:
    return {'message type': 'tare', 'message version': MEASUREMENT_VERSION,
            'product': instrument.product, 'system serial number': instrument.serial_number,
            'channel': channel, 'number of gages': len(data), 'data': data}


def values_for_json(values: np.ndarray, decimals: int | None) -> np.ndarray:
    """Round for the wire; NaN stays NaN (orjson writes it as null)."""
    arr = np.asarray(values, dtype=np.float64)
    return arr if decimals is None else np.round(arr, decimals)


def dumps(doc: Mapping[str, Any]) -> bytes:
    """JSON text as the instrument writes it: numpy arrays as lists, NaN as null."""
    return orjson.dumps(doc, option=orjson.OPT_SERIALIZE_NUMPY)


def encode_document(doc: Mapping[str, Any], fmt: FrameFormat) -> bytes:
    return fmt.encode(dumps(doc))
