"""Crash-safe rosbag2 MCAP writing: time-bounded chunks on disk, metadata.yaml from the start.

Why not rosbags' Writer: it keeps a 1 MiB chunk in memory and writes metadata.yaml
and the MCAP summary only in close(), so a recorder killed mid-run loses its last
chunk (~6 s of 460-gauge strain) and leaves a bag nothing reads. Here the official
`mcap` Writer closes the chunk in progress and flushes it to the OS at least every
`flush_period_s` (and whenever it passes `chunk_size_bytes`), so a `kill -9` loses
at most that much plus what was still queued; the page cache survives the process.
metadata.yaml is written (atomically) when the bag opens, whenever a topic is added
and about once a second while writing, so even a killed bag names its topics, QoS and
trial data with counts at most a second old; `ctsdr bag recover` then rebuilds the
MCAP summary and the exact counts.

Memory: the summary written at close needs one chunk index per chunk, and a time-bounded
chunk every 0.2 s is ~4-5 chunks/s (~16,000 an hour). mcap's Writer keeps each as a
ChunkIndex object with a dict of offsets (0.6-0.9 KiB at 2-8 channels, 10-15 MB an hour
of recording); `_PackedChunkIndexes` keeps the same records serialized instead (73 B + 10 B
per channel in the chunk), and the file written is byte for byte the same.

No ROS imports. Raises BagError (an OSError underneath: full disk, unwritable folder).
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO, Mapping, Sequence

from mcap.data_stream import RecordBuilder
from mcap.records import ChunkIndex
from mcap.writer import CompressionType, Writer
from rosbags.interfaces import Qos

from ctsdr_bag.errors import BagError
from ctsdr_bag.layout import (LIBRARY, BagMetadata, FileRecord, TopicRecord, message_definition,
                              qos_to_text, storage_file_name, write_metadata)

COMPRESSIONS = {'none': CompressionType.NONE, 'lz4': CompressionType.LZ4,
                'zstd': CompressionType.ZSTD}


@dataclass(frozen=True)
class WriterOptions:
    """How often data reaches the disk, and in what form."""

    flush_period_s: float = 0.2
    chunk_size_bytes: int = 4 * 1024 * 1024
    compression: str = 'none'
    #: metadata.yaml is refreshed (counts, times) at most this often while writing [s]
    metadata_period_s: float = 1.0

    def __post_init__(self) -> None:
        if not 0.0 < self.flush_period_s <= 10.0:
            raise BagError(f'flush_period_s = {self.flush_period_s}; expected 0 < s <= 10')
        if self.chunk_size_bytes < 1024:
            raise BagError(f'chunk_size_bytes = {self.chunk_size_bytes}; expected >= 1024')
        if self.compression not in COMPRESSIONS:
            raise BagError(f'compression = {self.compression!r}; expected one of '
                           f'{sorted(COMPRESSIONS)}')


class _SerializedRecords:
    """Stands in for the ChunkIndex objects in Writer.finish(): writes their bytes as they are."""

    def __init__(self, data: bytes) -> None:
        self.data = data

    def write(self, stream: RecordBuilder) -> None:
        stream.write(self.data)


class _PackedChunkIndexes:
    """The chunk-index list of mcap's Writer, kept as serialized records in one bytearray.

    The Writer only appends to the list (once per chunk) and iterates it once in finish(),
    calling `write(builder)` on each entry; serializing at append time writes exactly the
    bytes it would have written at the end, without keeping a Python object per chunk.
    """

    def __init__(self) -> None:
        self._records = bytearray()
        self._count = 0

    def append(self, index: ChunkIndex) -> None:
        builder = RecordBuilder()
        index.write(builder)
        self._records += builder.end()
        self._count += 1

    def __len__(self) -> int:
        return self._count

    @property
    def nbytes(self) -> int:
        return len(self._records)

    def __iter__(self):
        if self._records:
            yield _SerializedRecords(bytes(self._records))


def _pack_chunk_indexes(mcap: Writer) -> _PackedChunkIndexes | None:
    """Swap the Writer's chunk-index list (mcap 1.6's private `__chunk_indices`) for the
    packed one; None if this mcap version keeps them elsewhere (then nothing changes)."""
    attribute = '_Writer__chunk_indices'
    if not isinstance(getattr(mcap, attribute, None), list) or getattr(mcap, attribute):
        return None
    packed = _PackedChunkIndexes()
    setattr(mcap, attribute, packed)
    return packed


class _File:
    """One storage file of the bag and its running statistics."""

    def __init__(self, path: Path, options: WriterOptions) -> None:
        try:
            self.stream: BinaryIO = open(path, 'xb')
        except OSError as exc:
            raise BagError(f'{path}: cannot create: {exc.strerror or exc}') from None
        self.path = path
        self.mcap = Writer(self.stream, chunk_size=options.chunk_size_bytes,
                           compression=COMPRESSIONS[options.compression])
        self.chunk_indexes = _pack_chunk_indexes(self.mcap)
        self.record = FileRecord(path=path.name)
        self.end_ns = 0
        self.channels: dict[str, int] = {}
        self.schemas: dict[str, int] = {}
        self.mcap.start(profile='ros2', library=LIBRARY)

    def count(self, log_time_ns: int) -> None:
        rec = self.record
        if rec.message_count == 0:
            rec.start_ns = self.end_ns = log_time_ns
        rec.start_ns = min(rec.start_ns, log_time_ns)
        self.end_ns = max(self.end_ns, log_time_ns)
        rec.duration_ns = self.end_ns - rec.start_ns
        rec.message_count += 1


class BagWriter:
    """Writes one bag directory; `split()` starts its next storage file."""

    def __init__(self, bag_dir: str | Path, *, custom_data: Mapping[str, str] = {},
                 options: WriterOptions = WriterOptions(), clock=time.monotonic) -> None:
        self.bag_dir = Path(bag_dir)
        self.options = options
        self._clock = clock
        try:
            self.bag_dir.mkdir(parents=True, exist_ok=False)
        except FileExistsError:
            raise BagError(f'{self.bag_dir}: exists; a bag is never overwritten') from None
        except OSError as exc:
            raise BagError(f'{self.bag_dir}: cannot create the bag folder: '
                           f'{exc.strerror or exc}') from None
        self.metadata = BagMetadata(storage='mcap', custom_data=dict(custom_data))
        self._done: list[FileRecord] = []
        self._file = _File(self.bag_dir / storage_file_name(self.bag_dir, 0), options)
        self._oldest_unflushed: float | None = None
        self.closed = False
        self._write_metadata()
        self._metadata_written = clock()

    # -- topics -----------------------------------------------------------------------------
    def add_topic(self, topic: str, msgtype: str, offered_qos: Sequence[Qos] = ()) -> None:
        """Declare a topic (once) before its first message; metadata.yaml follows at once."""
        if topic in self.metadata.topics:
            return
        _, type_hash = message_definition(msgtype)
        self.metadata.topics[topic] = TopicRecord(name=topic, msgtype=msgtype,
                                                  offered_qos=list(offered_qos),
                                                  type_hash=type_hash)
        self._register(self._file, self.metadata.topics[topic])
        self._write_metadata(fsync=False)

    def _register(self, file: _File, topic: TopicRecord) -> None:
        try:
            schema = file.schemas.get(topic.msgtype)
            if schema is None:
                text, _ = message_definition(topic.msgtype)
                schema = file.mcap.register_schema(topic.msgtype, 'ros2msg',
                                                   text.encode('utf-8'))
                file.schemas[topic.msgtype] = schema
            file.channels[topic.name] = file.mcap.register_channel(
                topic.name, 'cdr', schema,
                {'offered_qos_profiles': qos_to_text(topic.offered_qos),
                 'topic_type_hash': topic.type_hash})
        except OSError as exc:
            raise self._io_error(exc) from None

    def set_custom_data(self, key: str, value: str) -> None:
        self.metadata.custom_data[str(key)] = str(value)
        self._write_metadata(fsync=False)

    # -- messages ---------------------------------------------------------------------------
    def write(self, topic: str, log_time_ns: int, data: bytes, *,
              publish_time_ns: int | None = None) -> None:
        """Append one serialized message; flushes when the time bound asks for it."""
        if self.closed:
            raise BagError(f'{self.bag_dir}: closed; cannot write {topic}')
        channel = self._file.channels.get(topic)
        if channel is None:
            raise BagError(f'{self.bag_dir}: topic {topic!r} was not added before writing')
        try:
            self._file.mcap.add_message(channel, log_time=log_time_ns, data=data,
                                        publish_time=(log_time_ns if publish_time_ns is None
                                                      else publish_time_ns))
        except OSError as exc:
            raise self._io_error(exc) from None
        self._file.count(log_time_ns)
        self.metadata.topics[topic].message_count += 1
        if self._oldest_unflushed is None:
            self._oldest_unflushed = self._clock()
        self.flush_if_due()

    def flush_if_due(self) -> bool:
        """Flush when the oldest unflushed message is `flush_period_s` old (call it when idle)."""
        if (self._oldest_unflushed is not None
                and self._clock() - self._oldest_unflushed >= self.options.flush_period_s):
            self.flush()
            return True
        return False

    def flush(self) -> None:
        """Finish the chunk in progress and hand it to the OS (a killed process keeps it)."""
        if self.closed:
            return
        try:
            self._file.mcap.flush()
        except OSError as exc:
            raise self._io_error(exc) from None
        self._oldest_unflushed = None
        # Keep a killed bag's metadata.yaml within a second of what its chunks hold.
        if self._clock() - self._metadata_written >= self.options.metadata_period_s:
            self._write_metadata(fsync=False)

    # -- files ------------------------------------------------------------------------------
    def split(self) -> Path:
        """Finish the current storage file and continue in the next; returns the new file."""
        self._finish_file()
        index = len(self._done)
        self._file = _File(self.bag_dir / storage_file_name(self.bag_dir, index), self.options)
        for topic in self.metadata.topics.values():
            self._register(self._file, topic)
        self._write_metadata()
        return self._file.path

    def _finish_file(self) -> None:
        file = self._file
        try:
            file.mcap.add_metadata('rosbag2', {'serialized_metadata': self._metadata(
                final_file=file).to_text(inner=True)})
            file.mcap.finish()
            file.stream.flush()
            file.stream.close()
        except OSError as exc:
            raise self._io_error(exc) from None
        self._done.append(file.record)
        self._oldest_unflushed = None

    def close(self) -> None:
        """Write the MCAP summary and the final metadata.yaml (SIGINT/SIGTERM path)."""
        if self.closed:
            return
        self.closed = True
        self._finish_file()
        self._write_metadata()

    def abandon(self) -> None:
        """After a write error: close the handle without writing more (recover later)."""
        self.closed = True
        try:
            self._file.stream.close()
        except OSError:
            pass

    # -- metadata ---------------------------------------------------------------------------
    def _metadata(self, final_file: _File | None = None) -> BagMetadata:
        meta = self.metadata
        files = list(self._done)
        if not self.closed or final_file is not None:
            files.append(self._file.record)
        return BagMetadata(storage=meta.storage, topics=meta.topics, files=files,
                           custom_data=meta.custom_data)

    def _write_metadata(self, *, fsync: bool = True) -> None:
        write_metadata(self.bag_dir, self._metadata(), fsync=fsync)
        self._metadata_written = self._clock()

    def _io_error(self, exc: OSError) -> BagError:
        return BagError(f'{self._file.path}: write failed: {exc.strerror or exc}')

    @property
    def current_file(self) -> Path:
        return self._file.path

    @property
    def message_count(self) -> int:
        return sum(f.message_count for f in self._done) + (
            0 if self.closed else self._file.record.message_count)
