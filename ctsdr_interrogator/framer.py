"""Incremental, bounded framer for the ODiSI stream: bytes in, complete frames out.

A frame is everything before a NUL byte: JSON text, CRLF, four hex digits. The
stream may split anywhere (one byte per recv, many frames per recv, one frame
over many segments). The buffer of the unterminated tail is bounded: once it
would exceed `max_buffer_bytes`, the framer discards it and everything up to
the next NUL, counts that, and resynchronises on the frame after it, so a peer
that never sends a terminator cannot grow memory.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

from ctsdr_interrogator.errors import InterrogatorError

TERMINATOR = b'\x00'
CHECKSUM_SEPARATOR = b'\r\n'
CHECKSUM_DIGITS = 4
# Largest legal message: about 38,500 gauges (50 m at 1.3 mm) with data and quality,
# ~16 characters per gauge, ~620 KB. A few times that:
DEFAULT_MAX_BUFFER_BYTES = 4 * 1024 * 1024


@dataclass
class FramerStats:
    frames: int = 0
    overflows: int = 0            # times the bound was hit (one per run of junk)
    overflow_bytes: int = 0       # bytes thrown away because of the bound
    empty_frames: int = 0         # NUL with nothing before it (ignored)
    reset_bytes: int = 0          # unterminated tail dropped by reset() (link lost)


class Framer:
    """Split a byte stream on NUL with a bounded buffer."""

    def __init__(self, *, max_buffer_bytes: int = DEFAULT_MAX_BUFFER_BYTES) -> None:
        if max_buffer_bytes < 16:
            raise InterrogatorError(f'framer max_buffer_bytes = {max_buffer_bytes}: expected '
                                    '>= 16')
        self.max_buffer_bytes = int(max_buffer_bytes)
        self.stats = FramerStats()
        self._buffer = bytearray()
        self._discarding = False

    @property
    def buffered_bytes(self) -> int:
        return len(self._buffer)

    def feed(self, data: bytes) -> list[bytes]:
        """Consume `data`; return the frames it completed, in order (without the NUL)."""
        frames: list[bytes] = []
        view = memoryview(data)
        start = 0
        end = len(data)
        while start < end:
            nul = data.find(TERMINATOR, start)
            if nul < 0:
                self._append(view[start:end])
                break
            if self._discarding:
                self.stats.overflow_bytes += nul - start
                self._discarding = False
            elif len(self._buffer) + (nul - start) > self.max_buffer_bytes:
                self._overflow(nul - start)
                self._discarding = False
            elif self._buffer:
                self._buffer += view[start:nul]
                frames.append(bytes(self._buffer))
                self._buffer.clear()
            elif nul > start:
                frames.append(bytes(view[start:nul]))
            else:
                self.stats.empty_frames += 1
                start = nul + 1
                continue
            start = nul + 1
        self.stats.frames += len(frames)
        return frames

    def reset(self) -> int:
        """Forget the unterminated tail (the link was lost); returns the bytes dropped."""
        dropped = len(self._buffer)
        self.stats.reset_bytes += dropped
        self._buffer.clear()
        self._discarding = False
        return dropped

    def _append(self, chunk: memoryview) -> None:
        if self._discarding:
            self.stats.overflow_bytes += len(chunk)
        elif len(self._buffer) + len(chunk) > self.max_buffer_bytes:
            self._overflow(len(chunk))
            self._discarding = True
        else:
            self._buffer += chunk

    def _overflow(self, incoming: int) -> None:
        self.stats.overflows += 1
        self.stats.overflow_bytes += len(self._buffer) + incoming
        self._buffer.clear()


class SplitFrame(NamedTuple):
    """A frame cut into its JSON text and checksum digits."""

    json_text: bytes
    checksum_hex: bytes
    leading_bytes: int   # bytes before the first '{' (garbage glued to the frame), skipped


def split_frame(frame: bytes) -> SplitFrame:
    """JSON + CRLF + 4 hex digits -> parts. Raises InterrogatorError if the layout is wrong."""
    sep = frame.rfind(CHECKSUM_SEPARATOR)
    if sep < 0:
        raise InterrogatorError(f'frame of {len(frame)} bytes has no CRLF before its checksum')
    digits = frame[sep + 2:]
    if len(digits) != CHECKSUM_DIGITS or not _is_hex(digits):
        raise InterrogatorError(f'frame checksum {digits[:16]!r}: expected {CHECKSUM_DIGITS} '
                                'hex digits after the CRLF')
    brace = frame.find(b'{', 0, sep)
    if brace < 0:
        raise InterrogatorError(f'frame of {len(frame)} bytes holds no JSON object')
    return SplitFrame(frame[brace:sep], digits, brace)


_HEX = frozenset(b'0123456789abcdefABCDEF')


def _is_hex(digits: bytes) -> bool:
    return all(c in _HEX for c in digits)
