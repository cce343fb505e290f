"""Opening any rosbag2 bag for reading, with one clear error line for every way it can be bad.

Reads what `ros2 bag record` writes (MCAP and sqlite3, format versions up to 9), what
our recorder writes and what `ctsdr import-odisi` writes, through rosbags' Reader.
Every failure becomes a BagError that names the bag and says what to do (most often:
`ctsdr bag recover`). `deserialize` decodes a stored message with rosbags' Jazzy typestore,
tolerating the alignment padding rmw_fastrtps leaves after the last field. This is the one
reading path of ctsdr_bag: info, player, reprocess and `trial_data` (evaluate, plot,
export, in-situ) all read through it. No ROS imports.
"""
from __future__ import annotations

import struct
from contextlib import contextmanager
from pathlib import Path
from typing import Iterable, Iterator, NamedTuple

from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_typestore

from ctsdr_bag.errors import BagError
from ctsdr_bag.layout import METADATA_FILE


TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
#: rmw_fastrtps pads a serialized message to a multiple of 8 bytes
MAX_TRAILING_PADDING = 7


class BagMessage(NamedTuple):
    topic: str
    msgtype: str
    log_time_ns: int
    data: bytes


def _diagnose(path: Path, exc: Exception) -> str:
    text = (str(exc) or type(exc).__name__).strip().splitlines()[0]
    if 'yaml' in text.lower():
        return f'{path}: {METADATA_FILE} is not valid rosbag2 metadata ({text})'
    if 'end magic' in text or 'summary' in text.lower() or 'footer' in text.lower():
        return (f'{path}: a storage file is incomplete (its writer was killed or the disk '
                f'filled): run `ctsdr bag recover {path}`')
    if 'File magic is invalid' in text:
        return f'{path}: a storage file is not MCAP ({text})'
    if 'seems to be empty' in text:
        return f'{path}: a storage file is empty (0 bytes); nothing was recorded'
    if 'files are missing' in text:
        # rosbags words it 'Some database files are missing' for MCAP files too
        missing = text.split(':', 1)[1].strip() if ':' in text else text
        return (f'{path}: a storage file that {METADATA_FILE} lists is not there: {missing} '
                '(deleted or not copied with the bag)')
    if 'database' in text.lower() or 'sqlite' in text.lower():
        return f'{path}: the sqlite3 storage file is damaged or not a database ({text})'
    return f'{path}: cannot read the bag: {text}'


@contextmanager
def open_bag(path: str | Path) -> Iterator[Reader]:
    """A rosbags Reader on an open bag; BagError (one line) instead of any traceback."""
    path = Path(path)
    if not path.exists():
        raise BagError(f'{path}: no such bag')
    if path.is_file():
        raise BagError(f'{path}: is a file; a bag is the directory that holds {METADATA_FILE} '
                       'and the storage files')
    if not (path / METADATA_FILE).exists():
        raise BagError(f'{path}: not a rosbag2 bag (no {METADATA_FILE}); if its recorder '
                       f'died, run `ctsdr bag recover {path}`')
    try:
        reader = Reader(path)
        reader.open()
    except Exception as exc:  # noqa: BLE001 - rosbags raises several types for a bad bag
        raise BagError(_diagnose(path, exc)) from None
    try:
        yield reader
    finally:
        try:
            reader.close()
        except Exception:  # noqa: BLE001 - closing a damaged bag must not mask the first error
            pass


def iter_messages(reader: Reader, *, topics: Iterable[str] | None = None,
                  start_ns: int | None = None, stop_ns: int | None = None,
                  where: str = '') -> Iterator[BagMessage]:
    """Messages in bag-time order; a read error mid-way becomes a BagError naming the bag."""
    wanted = set(topics) if topics is not None else None
    connections = [c for c in reader.connections if wanted is None or c.topic in wanted]
    if not connections:
        return
    try:
        for connection, stamp, raw in reader.messages(connections=connections, start=start_ns,
                                                      stop=stop_ns):
            yield BagMessage(connection.topic, connection.msgtype, stamp, bytes(raw))
    except BagError:
        raise
    except Exception as exc:  # noqa: BLE001
        raise BagError(_diagnose(Path(where or str(reader.path)), exc)) from None


def header_stamp_ns(raw: bytes) -> int | None:
    """header.stamp of a CDR message that starts with a std_msgs/Header (None if too short)."""
    if len(raw) < 12:
        return None
    order = '<' if raw[1] in (1, 3) else '>'   # encapsulation id: CDR_LE = 1, PL_CDR_LE = 3
    sec, nanosec = struct.unpack_from(order + 'iI', raw, 4)
    return sec * 1_000_000_000 + nanosec


def deserialize(raw: bytes | memoryview, msgtype: str):
    """CDR bytes -> rosbags message, accepting the rmw's trailing alignment padding.

    rmw_fastrtps (Jazzy) pads a serialized message to 8 bytes, so `ros2 bag record` stores
    up to 7 bytes past the last field; rosbags' `deserialize_cdr` refuses more than 3
    (measured: a JointState of one joint serialized by rclpy is 4 bytes longer than
    rosbags' own encoding). Same decoder, tolerance 7. Raises ValueError (or rosbags'
    SerdeError) for bytes that are not a `msgtype`.
    """
    if len(raw) < 4 or bytes(raw[:2]) not in (b'\x00\x00', b'\x00\x01'):
        raise ValueError('invalid or unsupported CDR encapsulation')
    msgdef = TYPESTORE.get_msgdef(msgtype)
    decode = msgdef.deserialize_cdr_le if raw[1] else msgdef.deserialize_cdr_be
    message, pos = decode(memoryview(raw)[4:], 0, msgdef.cls, TYPESTORE)
    if pos + 4 + MAX_TRAILING_PADDING < len(raw):
        raise ValueError(f'{len(raw) - pos - 4} bytes after the end of a {msgtype}')
    return message
