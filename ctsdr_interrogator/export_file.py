"""Reader and writer of ODiSI export files (.tsv), ROS-free.

Layout (docs/odisi-streaming.md, "Export files"): a header block
of `Key:<TAB>value` lines ended by a line of dashes; then label rows - `Gage/
Segment Name` (gages files), `Tare`, `x-axis` (positions) - and one row per
measurement: timestamp, `measurement`, sensor type, values. Columns 0-2 are
labels, values start at column 3; empty cells and `nan` are NaN. Header keys
are matched case-insensitively (spelling varies between software versions);
row labels too.

Timestamps are read as wall time in the header's `Timezone` when that is an
offset (`UTC-05:00`, `+02:00`), else as UTC (named zones are not resolved; the
reader says so in `warnings`).

python-odisi (PyPI) reads these files too, but pulls in polars; this reader
needs only numpy and is tested against files written in the documented layout
by `write_export`.
"""
from __future__ import annotations

import dataclasses
import datetime as _dt
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Iterator, Mapping, NamedTuple, Sequence

import numpy as np

from ctsdr_interrogator.errors import InterrogatorError
from ctsdr_interrogator.protocol import FLOAT32_MAX, utc_offset_s
from ctsdr_shape.strain import StrainFrame, position_order

_DASHES = re.compile(r'^\s*-{3,}\s*$')
_NAN_CELLS = ('', 'nan', 'NaN', 'NAN')
_TIME_FORMATS = ('%Y-%m-%d %H:%M:%S.%f', '%Y-%m-%d %H:%M:%S', '%Y/%m/%d %H:%M:%S.%f',
                 '%m/%d/%Y %H:%M:%S.%f', '%m/%d/%Y %H:%M:%S')


@dataclass(frozen=True)
class ExportFile:
    path: Path
    header: Mapping[str, str]        # keys lower-cased, stripped
    x_m: np.ndarray                  # gauge positions [m]
    names: tuple[str, ...]           # gage/segment column names ('' for full files)
    tare_ue: np.ndarray | None
    stamps_ns: np.ndarray            # int64, UTC ns since the epoch
    strain_ue: np.ndarray            # (measurements, gauges), NaN = invalid
    warnings: tuple[str, ...] = field(default=())

    def get(self, key: str, default: str = '') -> str:
        return self.header.get(key.strip().lower(), default)

    @property
    def channel(self) -> int:
        try:
            return int(self.get('channel', '1'))
        except ValueError:
            return 1

    @property
    def rate_hz(self) -> float:
        return _number(self.get('measurement rate per channel'), 'measurement rate per channel')

    @property
    def pitch_m(self) -> float:
        return _number(self.get('gage pitch (mm)'), 'gage pitch (mm)') * 1e-3

    @property
    def units(self) -> str:
        return self.get('units')

    @property
    def is_gages_file(self) -> bool:
        return bool(self.names)

    def frames(self, frame_id: str) -> Iterator[StrainFrame]:
        """One strain frame per measurement row, columns sorted by position."""
        return _frames(self.x_m, zip(self.stamps_ns, self.strain_ue), frame_id)


def _number(text: str, key: str) -> float:
    match = re.match(r'^\s*([-+0-9.eE]+)', text or '')
    if not match:
        return math.nan
    try:
        return float(match.group(1))
    except ValueError:
        return math.nan


def _values(cells: Sequence[str], where: str) -> np.ndarray:
    try:
        values = np.array([c if c.strip() not in _NAN_CELLS else 'nan' for c in cells],
                          dtype=np.float64)
    except ValueError as exc:
        raise InterrogatorError(f'{where}: {exc}; expected numbers, empty or nan') from None
    if (np.abs(values) > FLOAT32_MAX).any():   # inf too: the strain message is float32
        raise InterrogatorError(f'{where}: a value beyond +-{FLOAT32_MAX:.3g}; expected a '
                                'float32 number, empty or nan')
    return values


def _placed(index: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """The indices of a row whose column has a position; cells past the x-axis row stay."""
    n = min(index.size, keep.size)
    return np.concatenate([index[:n][keep[:n]], index[keep.size:]]).astype(np.intp)


def parse_timestamp_ns(text: str, offset_s: int = 0) -> int:
    """Export timestamp (wall time `offset_s` east of UTC) -> UTC ns since the epoch."""
    text = text.strip()
    stamp = None
    try:
        stamp = _dt.datetime.fromisoformat(text)
    except ValueError:
        for fmt in _TIME_FORMATS:
            try:
                stamp = _dt.datetime.strptime(text, fmt)
                break
            except ValueError:
                continue
    if stamp is None:
        raise InterrogatorError(f'timestamp {text!r}: expected e.g. 2025-10-09 08:53:20.250125')
    offset = stamp.utcoffset()
    if offset is not None:                 # an aware stamp: its own offset wins
        offset_s = int(offset.total_seconds())
        stamp = stamp.replace(tzinfo=None)
    delta = stamp - _dt.datetime(1970, 1, 1)
    micros = (delta.days * 86_400 + delta.seconds) * 1_000_000 + delta.microseconds
    return (micros - offset_s * 1_000_000) * 1000


class ExportStream(NamedTuple):
    """An export opened for reading row by row: lab files run to gigabytes.

    `info` has the header, positions, names and tare, and no rows; `rows` yields
    (stamp_ns, strain_ue) per measurement in file order, reading the file as it
    goes (the file closes when the rows are exhausted); `warnings` grows while
    they are read.
    """

    info: ExportFile
    rows: Iterator[tuple[int, np.ndarray]]
    warnings: list[str]

    def frames(self, frame_id: str) -> Iterator[StrainFrame]:
        return _frames(self.info.x_m, self.rows, frame_id)


def _frames(x_m: np.ndarray, rows: Iterable[tuple[int, np.ndarray]],
            frame_id: str) -> Iterator[StrainFrame]:
    # A gages file lists its gages before its segments, wherever they lie; the strain
    # contract wants s increasing.
    order = position_order(x_m)
    s_m = x_m if order is None else x_m[order]
    for stamp, row in rows:
        yield StrainFrame.create(stamp_ns=int(stamp), frame_id=frame_id, s_m=s_m,
                                 strain_ue=row if order is None else row[order])


def open_export(path: str | Path) -> ExportStream:
    """Read the header and label rows of an export; its measurements stream from `rows`.

    Raises InterrogatorError naming the line at fault (for rows: when they are read).
    """
    path = Path(path)
    try:
        handle = path.open(encoding='utf-8', errors='replace')
    except OSError as exc:
        raise InterrogatorError(f'cannot read ODiSI export {str(path)!r}: {exc}') from None
    lines = enumerate((line.rstrip('\r\n') for line in handle), start=1)
    try:
        return _open_body(path, handle, lines)
    except BaseException:
        handle.close()
        raise


def _open_body(path: Path, handle, lines: Iterator[tuple[int, str]]) -> ExportStream:
    header: dict[str, str] = {}
    for _, line in lines:
        if _DASHES.match(line):
            break
        key, sep, value = line.partition(':')
        if sep and key.strip():
            header[key.strip().lower()] = value.strip()
    else:
        raise InterrogatorError(f'{path}: no line of dashes ends the header block')
    warnings: list[str] = []
    zone = header.get('timezone', '')
    offset_s = utc_offset_s(zone)
    if zone and offset_s == 0 and not re.match(r'^\s*(UTC|GMT|Z)?\s*([+-]0+(:?0+)?)?\s*$',
                                               zone, re.IGNORECASE):
        warnings.append(f'timezone {zone!r} is not an offset; timestamps read as UTC')
    x_unit_scale = 1e-3 if header.get('x-axis units', 'm').strip().lower() == 'mm' else 1.0

    names: tuple[str, ...] = ()
    tare = x = None
    first: tuple[int, list[str]] | None = None     # the first measurement row
    for number, line in lines:
        if not line.strip():
            continue
        cells = line.split('\t')
        label = cells[0].strip().lower()
        where = f'{path}:{number}'
        if label == 'gage/segment name':
            names = tuple(c.strip() for c in cells[3:])
        elif label == 'tare':
            tare = _values(cells[3:], where)
        elif label == 'x-axis':
            x = _values(cells[3:], where) * x_unit_scale
        elif _is_measurement(cells):
            first = (number, cells)
            break
        else:
            warnings.append(f'{where}: row {cells[0][:30]!r} not understood; skipped')
    if x is None:
        raise InterrogatorError(f"{path}: no 'x-axis' row before the measurements; gauge "
                                'positions are unknown')
    # A column without a position (a trailing tab, most often) is no gauge.
    keep = np.isfinite(x)
    if not keep.all():
        unplaced = np.flatnonzero(~keep)
        if unplaced[0] < x.size - unplaced.size:
            warnings.append(f'{unplaced.size} columns have no x-axis value; dropped')
        x = x[keep]
        names = tuple(np.array(names, dtype=object)[_placed(np.arange(len(names)), keep)])
        tare = None if tare is None else tare[_placed(np.arange(tare.size), keep)]
    width = x.size
    if names and len(names) != width:
        raise InterrogatorError(f'{path}: {len(names)} gage/segment names for {width} x-axis '
                                'values')

    def row_of(number: int, cells: list[str], index: int) -> tuple[int, np.ndarray]:
        where = f'{path}:{number}'
        row = _values(cells[3:], where)
        if not keep.all():
            row = row[_placed(np.arange(row.size), keep)]
        if row.size < width:   # trailing tabs trimmed by an editor, or a live file's last line
            row = np.concatenate([row, np.full(width - row.size, np.nan)])
        elif row.size > width:
            raise InterrogatorError(f'{path}: measurement {index} has {row.size} values; the '
                                    f'x-axis row has {width}')
        return parse_timestamp_ns(cells[0], offset_s), row

    def rows() -> Iterator[tuple[int, np.ndarray]]:
        with handle:
            if first is None:
                return
            index = 0
            yield row_of(*first, index)
            for number, line in lines:
                if not line.strip():
                    continue
                cells = line.split('\t')
                if _is_measurement(cells):
                    index += 1
                    yield row_of(number, cells, index)
                else:
                    warnings.append(f'{path}:{number}: row {cells[0][:30]!r} not understood; '
                                    'skipped')

    info = ExportFile(path=path, header=header, x_m=x, names=names, tare_ue=tare,
                      stamps_ns=np.empty(0, dtype=np.int64), strain_ue=np.empty((0, width)),
                      warnings=())
    return ExportStream(info, rows(), warnings)


def _is_measurement(cells: Sequence[str]) -> bool:
    return len(cells) > 1 and cells[1].strip().lower() == 'measurement'


def read_export(path: str | Path) -> ExportFile:
    """Read a full-fiber or gages export whole. Raises InterrogatorError naming the line at fault."""
    stream = open_export(path)
    stamps: list[int] = []
    rows: list[np.ndarray] = []
    for stamp, row in stream.rows:
        stamps.append(stamp)
        rows.append(row)
    width = stream.info.x_m.size
    return dataclasses.replace(
        stream.info, stamps_ns=np.array(stamps, dtype=np.int64),
        strain_ue=np.vstack(rows) if rows else np.empty((0, width)),
        warnings=tuple(stream.warnings))


def format_timestamp(stamp_ns: int) -> str:
    t = _dt.datetime(1970, 1, 1) + _dt.timedelta(microseconds=int(stamp_ns) // 1000)
    return t.strftime('%Y-%m-%d %H:%M:%S.%f')


def _cell(value: float) -> str:
    return '' if not math.isfinite(value) else repr(float(value))


def write_export(path: str | Path, *, header: Mapping[str, str], x_m: np.ndarray,
                 stamps_ns: Sequence[int], strain_ue: np.ndarray,
                 names: Sequence[str] | None = None, tare_ue: np.ndarray | None = None,
                 sensor_type: str = 'strain') -> Path:
    """Write an export in the documented layout (timestamps in UTC). NaN -> empty cell."""
    path = Path(path)
    out = [f'{key}:\t{value}' for key, value in header.items()]
    out.append('-' * 40)
    if names is not None:
        out.append('\t'.join(['Gage/Segment Name', '', '', *names]))
    tare = np.zeros(len(x_m)) if tare_ue is None else tare_ue
    out.append('\t'.join(['Tare', '', '', *(_cell(v) for v in tare)]))
    out.append('\t'.join(['x-axis', '', '', *(repr(float(v)) for v in x_m)]))
    for stamp, row in zip(stamps_ns, strain_ue):
        out.append('\t'.join([format_timestamp(stamp), 'measurement', sensor_type,
                              *(_cell(v) for v in row)]))
    path.write_text('\n'.join(out) + '\n', encoding='utf-8')
    return path


def default_header(*, channel: int = 1, rate_hz: float = 31.25, pitch_mm: float = 0.65,
                   length_m: float = 1.0, file_type: str = 'ODiSI 6xxx Gages',
                   when: str = '2025-10-09') -> dict[str, str]:
    """A header as the ODiSI software writes it (for tests and generated files)."""
    return {'Test Name': 'ctsdr', 'Product': 'ODiSI 6104', 'Date': when, 'Timezone': 'UTC',
            'File Type': file_type, 'File Version': '7', 'System Serial Number': 'MOCK-0001',
            'Software Version': '2.4.2', 'Measurement Rate per Channel': f'{rate_hz} Hz',
            'Gage Pitch (mm)': str(pitch_mm), 'Channel': str(channel), 'Sensor Name': 'fiber',
            'Sensor Type': 'HD65', 'Units': 'microstrain', 'X-Axis Units': 'm',
            'Length (m)': str(length_m), 'Tare Name': 'tare'}
