"""Calibration-jig data: the jig CSV (read, write) and synthetic jig data, ROS-free.

The jig holds the sensing assembly in a straight slot and in slots of known radius
(the paper's: 35-100 mm in 5 mm steps), bent both ways, several trials each
(paper, Step III). `calibration_fit` fits the calibration from these samples.

Jig CSV layout (one row per measurement, a header row first, columns in any order,
extra columns ignored, blank lines and lines starting with '#' skipped):

    radius_mm,direction,trial,strain_ue
    inf,positive,1,2.4
    35,positive,1,4183.9
    35,negative,1,-4281.0

- radius_mm: the slot's radius of curvature in mm, > 0; empty or `inf` for the straight slot;
- direction: `positive` or `negative` (the bending direction the slot was loaded in);
- trial: integer trial number;
- strain_ue: measured strain in microstrain, signed (positive direction -> positive strain).
"""
from __future__ import annotations

import csv
import enum
import hashlib
import io
import math
from pathlib import Path
from typing import Iterable, NamedTuple, Sequence

import numpy as np

from ctsdr_shape.calibration import Calibration
from ctsdr_shape.errors import ShapeError

# The paper's jig: radii 35-100 mm in 5 mm steps (plus the straight slot).
PAPER_JIG_RADII_MM: tuple[float, ...] = tuple(float(r) for r in range(35, 101, 5))

JIG_COLUMNS: tuple[str, ...] = ('radius_mm', 'direction', 'trial', 'strain_ue')

_STRAIGHT_WORDS = ('', 'inf', '+inf', 'infinity', 'straight')


class Direction(str, enum.Enum):
    """Bending direction of a jig slot; selects the model by the sign of strain."""

    POSITIVE = 'positive'
    NEGATIVE = 'negative'

    @property
    def sign(self) -> float:
        return 1.0 if self is Direction.POSITIVE else -1.0


class JigSample(NamedTuple):
    """One jig measurement. radius_mm is math.inf for the straight slot."""

    radius_mm: float
    direction: Direction
    trial: int
    strain_ue: float
    line: int = 0  # line in the source CSV (0 = not from a file)

    @property
    def is_straight(self) -> bool:
        return math.isinf(self.radius_mm)


class JigData(NamedTuple):
    """The measurements of one jig CSV and where they came from."""

    samples: tuple[JigSample, ...]
    source: str
    source_sha256: str


def parse_jig_csv(text: str, *, source: str = '<string>') -> tuple[JigSample, ...]:
    """Parse jig CSV text (layout in the module docstring).

    Raises ShapeError naming the source, the line and the offending value.
    """
    rows = list(_numbered_rows(text, source))
    if not rows:
        raise ShapeError(f'{source}: no header row; expected columns {", ".join(JIG_COLUMNS)}')
    header_line, header = rows[0]
    names = [cell.strip().lower() for cell in header]
    for name in set(names):
        if name and names.count(name) > 1:
            raise ShapeError(f'{source}: line {header_line}: column {name!r} appears twice')
    missing = [col for col in JIG_COLUMNS if col not in names]
    if missing:
        raise ShapeError(f'{source}: line {header_line}: header {",".join(header)!r} lacks '
                         f'column(s) {", ".join(missing)}; expected {", ".join(JIG_COLUMNS)}')
    index = {col: names.index(col) for col in JIG_COLUMNS}
    samples = []
    for line, cells in rows[1:]:
        if len(cells) != len(names):
            raise ShapeError(f'{source}: line {line}: {len(cells)} cells, expected '
                             f'{len(names)} as in the header')
        samples.append(_parse_row(cells, index, line, source))
    if not samples:
        raise ShapeError(f'{source}: no measurements after the header')
    return tuple(samples)


def _numbered_rows(text: str, source: str) -> Iterable[tuple[int, list[str]]]:
    """(first physical line, cells) of each row that is not blank or a '#' comment."""
    reader = csv.reader(io.StringIO(text, newline=''), strict=True)
    start = 1
    while True:
        try:
            cells = next(reader)
        except StopIteration:
            return
        except csv.Error as exc:
            raise ShapeError(f'{source}: line {reader.line_num}: not readable as CSV: '
                             f'{exc}') from None
        # line_num counts physical lines read so far (a quoted cell may span several).
        line, start = start, reader.line_num + 1
        if not cells or all(not c.strip() for c in cells) or cells[0].lstrip().startswith('#'):
            continue
        yield line, cells


def _parse_row(cells: list[str], index: dict[str, int], line: int, source: str) -> JigSample:
    def bad(column: str, expected: str) -> ShapeError:
        return ShapeError(f'{source}: line {line}: {column} = {cells[index[column]]!r}: '
                          f'expected {expected}')

    raw_radius = cells[index['radius_mm']].strip()
    if raw_radius.lower() in _STRAIGHT_WORDS:
        radius = math.inf
    else:
        radius = _float_or_nan(raw_radius)
        if not (math.isfinite(radius) and radius > 0.0):
            raise bad('radius_mm', 'a finite radius > 0 in mm, or empty/inf for the straight slot')
    raw_direction = cells[index['direction']].strip().lower()
    try:
        direction = Direction(raw_direction)
    except ValueError:
        raise bad('direction', "'positive' or 'negative'") from None
    raw_trial = cells[index['trial']].strip()
    try:
        trial = int(raw_trial)
    except ValueError:
        raise bad('trial', 'an integer trial number') from None
    strain = _float_or_nan(cells[index['strain_ue']].strip())
    if not math.isfinite(strain):
        raise bad('strain_ue', 'a finite strain in microstrain')
    return JigSample(radius, direction, trial, strain, line)


def _float_or_nan(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        return math.nan


def read_jig_csv(path: str | Path) -> JigData:
    """Read a jig CSV file; its SHA-256 goes into the calibration's provenance."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise ShapeError(f'cannot read jig data {str(path)!r}: {exc.strerror or exc}') from None
    try:
        text = raw.decode('utf-8-sig')  # spreadsheets like to prepend a BOM
    except UnicodeDecodeError as exc:
        raise ShapeError(f'{path}: not UTF-8 text ({exc.reason} at byte {exc.start})') from None
    return JigData(parse_jig_csv(text, source=str(path)), path.name,
                   hashlib.sha256(raw).hexdigest())


def jig_csv_text(samples: Iterable[JigSample]) -> str:
    """The CSV form of `samples`; `parse_jig_csv` reads it back exactly."""
    out = io.StringIO(newline='')
    writer = csv.writer(out, lineterminator='\n')
    writer.writerow(JIG_COLUMNS)
    for s in samples:
        writer.writerow(('inf' if s.is_straight else repr(float(s.radius_mm)),
                         s.direction.value, int(s.trial), repr(float(s.strain_ue))))
    return out.getvalue()


def write_jig_csv(samples: Iterable[JigSample], path: str | Path) -> None:
    Path(path).write_text(jig_csv_text(samples), encoding='utf-8')


def synthesize_jig_data(calibration: Calibration,
                        radii_mm: Sequence[float] = PAPER_JIG_RADII_MM, *,
                        trials: int = 3, noise_ue: float = 20.0, seed: int = 0,
                        straight_slot: bool = True,
                        directions: Sequence[Direction] = (Direction.POSITIVE,
                                                           Direction.NEGATIVE),
                        ) -> tuple[JigSample, ...]:
    """Jig measurements a sensor obeying `calibration` would give, with Gaussian strain noise.

    noise_ue is the standard deviation of one measurement (trial-to-trial seating plus
    interrogator noise). The straight slot reads pure noise around zero.
    """
    rng = np.random.default_rng(seed)
    samples = []
    slots = ([math.inf] if straight_slot else []) + [float(r) for r in radii_mm]
    for direction in directions:
        for radius in slots:
            kappa = 0.0 if math.isinf(radius) else direction.sign * 1000.0 / radius
            clean = float(calibration.strain_ue(np.array(kappa)))
            for trial in range(1, trials + 1):
                samples.append(JigSample(radius, direction, trial,
                                         clean + float(rng.normal(0.0, noise_ue))))
    return tuple(samples)
