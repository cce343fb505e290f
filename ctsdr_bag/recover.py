"""`ctsdr bag recover`: make a bag whose writer died readable again, and say what was rebuilt.

A recorder killed with SIGKILL (or a full disk) leaves MCAP files without a summary
or footer, ending in a half-written chunk. Every complete chunk before the damage is
intact (the writer flushes whole chunks), so recovery streams the file with the
official `mcap` StreamReader up to the first incomplete record, writes those
records into a fresh, complete MCAP file (summary, indexes, footer), keeps the
damaged original next to it as `<file>.orig`, and rebuilds metadata.yaml from what
the files really hold, keeping the trial data (custom_data) and the offered QoS of
the metadata.yaml that was there. Intact files are left untouched.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from ctsdr_bag.errors import BagError
from ctsdr_bag.layout import (LIBRARY, METADATA_FILE, BagMetadata, FileRecord, TopicRecord,
                              parse_metadata, qos_from_text, storage_files, write_metadata)

MCAP_MAGIC = b'\x89MCAP0\r\n'


@dataclass
class FileContent:
    """What one storage file holds, read without trusting its summary."""

    path: Path
    intact: bool
    channels: dict[int, Channel] = field(default_factory=dict)
    schemas: dict[int, Schema] = field(default_factory=dict)
    counts: dict[int, int] = field(default_factory=dict)
    start_ns: int = 0
    end_ns: int = 0
    problem: str = ''

    @property
    def message_count(self) -> int:
        return sum(self.counts.values())

    def count(self, message: Message) -> None:
        if not self.counts or not any(self.counts.values()):
            self.start_ns = self.end_ns = message.log_time
        self.counts[message.channel_id] = self.counts.get(message.channel_id, 0) + 1
        self.start_ns = min(self.start_ns, message.log_time)
        self.end_ns = max(self.end_ns, message.log_time)


def _check_magic(path: Path) -> None:
    with open(path, 'rb') as handle:
        head = handle.read(8)
    if not head:
        raise BagError(f'{path}: empty file (0 bytes); nothing to recover')
    if head != MCAP_MAGIC:
        raise BagError(f'{path}: not an MCAP file (starts with {head[:8]!r})')


def _intact_content(path: Path) -> FileContent | None:
    """The summary's view of a file that closed properly, or None if it did not."""
    try:
        with open(path, 'rb') as handle:
            handle.seek(-8, os.SEEK_END)
            if handle.read(8) != MCAP_MAGIC:
                return None
            handle.seek(0)
            summary = make_reader(handle).get_summary()
    except (McapError, OSError, ValueError, KeyError, EOFError):
        return None
    if summary is None or summary.statistics is None:
        return None
    stats = summary.statistics
    content = FileContent(path=path, intact=True, channels=dict(summary.channels),
                          schemas=dict(summary.schemas), counts=dict(stats.channel_message_counts),
                          start_ns=stats.message_start_time, end_ns=stats.message_end_time)
    return content


def scan_file(path: Path, *, keep_messages: list | None = None) -> FileContent:
    """Stream a file up to the first damage; `keep_messages` collects (record) in order."""
    _check_magic(path)
    content = FileContent(path=path, intact=False)
    try:
        with open(path, 'rb') as handle:
            for record in StreamReader(handle, validate_crcs=True).records:
                if isinstance(record, Schema):
                    content.schemas[record.id] = record
                elif isinstance(record, Channel):
                    content.channels[record.id] = record
                elif isinstance(record, Message):
                    content.count(record)
                if keep_messages is not None and isinstance(record, (Schema, Channel, Message,
                                                                     Metadata)):
                    keep_messages.append(record)
            content.intact = True
    except (McapError, OSError, ValueError, KeyError, EOFError) as exc:
        content.problem = f'{type(exc).__name__}: {exc}' if str(exc) else type(exc).__name__
    except Exception as exc:  # noqa: BLE001 - a damaged record can fail anywhere in the parser
        content.problem = f'{type(exc).__name__}: {exc}'
    return content


def _rewrite(path: Path, records: list) -> None:
    """Write the surviving records as a complete MCAP file next to `path`, then swap."""
    tmp = path.with_name(path.name + '.recovering')
    with open(tmp, 'wb') as handle:
        writer = Writer(handle, compression=CompressionType.NONE)
        writer.start(profile='ros2', library=f'{LIBRARY} recover')
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}
        for record in records:
            if isinstance(record, Schema):
                if record.id not in schema_ids:
                    schema_ids[record.id] = writer.register_schema(record.name, record.encoding,
                                                                   record.data)
            elif isinstance(record, Channel):
                if record.id not in channel_ids:
                    channel_ids[record.id] = writer.register_channel(
                        record.topic, record.message_encoding,
                        schema_ids.get(record.schema_id, 0), dict(record.metadata))
            elif isinstance(record, Message) and record.channel_id in channel_ids:
                writer.add_message(channel_ids[record.channel_id], log_time=record.log_time,
                                   data=record.data, publish_time=record.publish_time,
                                   sequence=record.sequence)
        writer.finish()
        handle.flush()
        os.fsync(handle.fileno())
    original = path.with_name(path.name + '.orig')
    os.replace(path, original)
    os.replace(tmp, path)


@dataclass
class RecoveryReport:
    bag_dir: Path
    lines: list[str] = field(default_factory=list)
    rebuilt: bool = False


def _old_metadata(bag_dir: Path) -> BagMetadata | None:
    try:
        return parse_metadata((bag_dir / METADATA_FILE).read_text(encoding='utf-8'),
                              str(bag_dir / METADATA_FILE))
    except (OSError, UnicodeDecodeError, BagError):
        return None


def recover_bag(bag_dir: str | Path, *, dry_run: bool = False) -> RecoveryReport:
    """Repair `bag_dir` in place; returns what was found and rebuilt (one line per fact)."""
    bag_dir = Path(bag_dir)
    if not bag_dir.is_dir():
        raise BagError(f'{bag_dir}: not a bag directory')
    report = RecoveryReport(bag_dir)
    files = storage_files(bag_dir, ('.mcap',))
    if not files:
        if storage_files(bag_dir, ('.db3',)):
            raise BagError(f'{bag_dir}: a sqlite3 bag; recover handles MCAP bags (sqlite3 is '
                           'transactional and needs no recovery)')
        raise BagError(f'{bag_dir}: no .mcap file; nothing to recover')
    old = _old_metadata(bag_dir)
    contents: list[FileContent] = []
    for path in files:
        content = _intact_content(path)
        if content is not None:
            report.lines.append(f'{path.name}: intact ({content.message_count} messages)')
            contents.append(content)
            continue
        records: list = []
        content = scan_file(path, keep_messages=records)
        size = path.stat().st_size
        what = content.problem or 'no summary or footer'
        report.lines.append(
            f'{path.name}: damaged ({what}); {content.message_count} messages in complete '
            f'chunks survive')
        if not dry_run:
            _rewrite(path, records)
            report.lines.append(f'{path.name}: rebuilt with summary and indexes; the damaged '
                                f'original ({size} bytes) is kept as {path.name}.orig')
            report.rebuilt = True
        contents.append(content)
    meta = _rebuild_metadata(contents, old)
    if old is None:
        report.lines.append(f'{METADATA_FILE}: missing or unreadable; rebuilt from the files')
    elif _summary(old) != _summary(meta):
        report.lines.append(f'{METADATA_FILE}: rebuilt: {_summary(old)} -> {_summary(meta)}')
    else:
        report.lines.append(f'{METADATA_FILE}: agrees with the files ({_summary(meta)})')
        return report
    if not dry_run:
        write_metadata(bag_dir, meta)
        report.rebuilt = True
    return report


def _summary(meta: BagMetadata) -> str:
    counts = ', '.join(f'{t.name} {t.message_count}' for t in meta.topics.values())
    return f'{meta.message_count} messages in {len(meta.files)} file(s) [{counts}]'


def _rebuild_metadata(contents: list[FileContent], old: BagMetadata | None) -> BagMetadata:
    meta = BagMetadata(storage='mcap', custom_data=dict(old.custom_data) if old else {})
    for content in contents:
        meta.files.append(FileRecord(path=content.path.name, start_ns=content.start_ns,
                                     duration_ns=max(0, content.end_ns - content.start_ns),
                                     message_count=content.message_count))
        for channel_id, channel in content.channels.items():
            schema = content.schemas.get(channel.schema_id)
            record = meta.topics.get(channel.topic)
            if record is None:
                previous = old.topics.get(channel.topic) if old else None
                qos_text = channel.metadata.get('offered_qos_profiles', '')
                record = TopicRecord(
                    name=channel.topic, msgtype=schema.name if schema else '',
                    offered_qos=(previous.offered_qos if previous and previous.offered_qos
                                 else qos_from_text(qos_text)),
                    type_hash=channel.metadata.get('topic_type_hash', '')
                    or (previous.type_hash if previous else ''),
                    serialization_format=channel.message_encoding or 'cdr')
                meta.topics[channel.topic] = record
            record.message_count += content.counts.get(channel_id, 0)
    if old:   # topics that never got a message still belong in the bag's description
        for name, topic in old.topics.items():
            if name not in meta.topics:
                meta.topics[name] = TopicRecord(topic.name, topic.msgtype, topic.offered_qos,
                                                topic.type_hash, topic.serialization_format, 0)
    return meta


__all__ = ['recover_bag', 'RecoveryReport', 'scan_file', 'FileContent', 'Chunk']
