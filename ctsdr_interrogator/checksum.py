"""CRC-16 candidates for the ODiSI frame checksum (4 hex digits after the CRLF).

The vendor guide names "CRC-16-ANSI (0x8005)" but states neither the initial
value nor the reflection, and its examples were hand-edited, so no variant is
confirmed. The default candidate is CRC-16/ARC (poly 0x8005, reflected, init 0,
the usual meaning of CRC-16-ANSI); CRC-16/UMTS (a.k.a. BUYPASS: not reflected,
init 0) and CRC-16/MODBUS (reflected, init 0xFFFF) are the other plausible
readings. What bytes are covered is also unsure (measurement: JSON + CRLF; tare:
JSON only), hence `Coverage`. When the true variant is known it is one entry in
`VARIANTS` and one parameter value.

fastcrc (Rust) computes the named variants; the table implementation here is the
reference the tests hold it to, and serves any variant fastcrc lacks.
"""
from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Callable, NamedTuple

from ctsdr_interrogator.errors import InterrogatorError
from ctsdr_interrogator.framer import CHECKSUM_SEPARATOR, TERMINATOR

try:  # a missing wheel must not stop the node; the table version is just slower
    from fastcrc import crc16 as _fast
except ImportError:  # pragma: no cover
    _fast = None  # type: ignore[assignment]

POLY_ANSI = 0x8005


class Crc16Variant(NamedTuple):
    name: str
    init: int
    reflected: bool
    xorout: int = 0x0000
    fastcrc_name: str = ''


VARIANTS: dict[str, Crc16Variant] = {v.name: v for v in (
    Crc16Variant('arc', 0x0000, True, 0x0000, 'arc'),
    Crc16Variant('umts', 0x0000, False, 0x0000, 'umts'),
    Crc16Variant('modbus', 0xFFFF, True, 0x0000, 'modbus'),
)}
DEFAULT_VARIANT = 'arc'


class Coverage(enum.Enum):
    """Which bytes of a frame the checksum covers."""

    JSON = 'json'              # the JSON text only
    JSON_CRLF = 'json_crlf'    # from '{' through the CRLF


class ChecksumMode(enum.Enum):
    """What the receiver does with the checksum."""

    OFF = 'off'        # not computed
    COUNT = 'count'    # computed, mismatches counted, message kept
    DROP = 'drop'      # computed, mismatching messages dropped


def _reflect(value: int, width: int) -> int:
    out = 0
    for _ in range(width):
        out = (out << 1) | (value & 1)
        value >>= 1
    return out


def _table(reflected: bool) -> list[int]:
    table = []
    for byte in range(256):
        if reflected:
            crc = byte
            poly = _reflect(POLY_ANSI, 16)
            for _ in range(8):
                crc = (crc >> 1) ^ poly if crc & 1 else crc >> 1
        else:
            crc = byte << 8
            for _ in range(8):
                crc = ((crc << 1) ^ POLY_ANSI) if crc & 0x8000 else crc << 1
        table.append(crc & 0xFFFF)
    return table


_TABLES = {True: _table(True), False: _table(False)}


def crc16_reference(data: bytes, variant: Crc16Variant) -> int:
    """Table-driven CRC-16 over poly 0x8005: slow, obviously right, any init/reflection."""
    table = _TABLES[variant.reflected]
    crc = variant.init
    if variant.reflected:
        for byte in data:
            crc = (crc >> 8) ^ table[(crc ^ byte) & 0xFF]
    else:
        for byte in data:
            crc = ((crc << 8) & 0xFFFF) ^ table[((crc >> 8) ^ byte) & 0xFF]
    return crc ^ variant.xorout


def crc16_function(name: str) -> Callable[[bytes], int]:
    """The fastest implementation of the named variant. Raises InterrogatorError if unknown."""
    variant = VARIANTS.get(name)
    if variant is None:
        raise InterrogatorError(f"checksum variant {name!r} is unknown; expected one of "
                                f'{sorted(VARIANTS)}')
    fast = getattr(_fast, variant.fastcrc_name, None) if _fast and variant.fastcrc_name else None
    if fast is not None:
        return fast
    return lambda data: crc16_reference(data, variant)


def format_checksum(value: int) -> bytes:
    """Four upper-case hex digits, as in the guide's examples."""
    return b'%04X' % (value & 0xFFFF)


def covered_bytes(json_text: bytes, coverage: Coverage) -> bytes:
    return json_text + b'\r\n' if coverage is Coverage.JSON_CRLF else json_text


@dataclass(frozen=True)
class FrameFormat:
    """How frames are checksummed (both ends must agree until the variant is known)."""

    variant: str = 'arc'
    coverage: Coverage = Coverage.JSON_CRLF
    _crc: Callable[[bytes], int] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, '_crc', crc16_function(self.variant))

    def checksum(self, json_text: bytes) -> int:
        return self._crc(covered_bytes(json_text, self.coverage))

    def encode(self, json_text: bytes, *, checksum: int | None = None) -> bytes:
        """JSON + CRLF + 4 hex + NUL; `checksum` overrides the computed one (fault injection)."""
        value = self.checksum(json_text) if checksum is None else checksum
        return json_text + CHECKSUM_SEPARATOR + format_checksum(value) + TERMINATOR


def parse_checksum(digits: bytes) -> int:
    try:
        return int(digits, 16)
    except ValueError:
        raise InterrogatorError(f'checksum {digits!r} is not hexadecimal') from None
