"""The rosbag2 (format version 9) layout that ctsdr bags share with `ros2 bag`.

A bag is a directory: `metadata.yaml` plus one storage file per split
(`<name>_0.mcap`, `<name>_1.mcap`, ...). This module builds and parses the parts
that every tool here needs: offered QoS profiles in Jazzy's forms (a YAML sequence in
metadata.yaml, a YAML string in MCAP channel metadata; so `ros2 bag play` offers what
the original publishers offered, transient-local included), message definitions
for MCAP schemas (`ros2msg`, from rosbags' Jazzy typestore, so no ROS install is
needed), and metadata.yaml itself.
No ROS imports: the nodes convert rclpy's QoS into `Qos` at their edge.
"""
from __future__ import annotations

import io
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Mapping, Sequence

from rosbags.interfaces import (Qos, QosDurability, QosHistory, QosLiveliness, QosReliability,
                                QosTime)
from rosbags.rosbag2.metadata import dump_qos_v9, parse_qos
from rosbags.typesys import Stores, get_typestore
import yaml
from ruamel.yaml import YAML

from ctsdr_bag.errors import BagError

BAG_VERSION = 9
METADATA_FILE = 'metadata.yaml'
TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
#: The infinite duration as rmw reports it (what `ros2 bag record` writes for "no deadline").
INFINITE = QosTime(sec=9223372036, nsec=854775807)
LIBRARY = 'ctsdr_bag'

__all__ = ['BAG_VERSION', 'METADATA_FILE', 'TopicRecord', 'BagMetadata', 'make_qos',
           'qos_to_text', 'qos_for_metadata', 'qos_from_text', 'message_definition',
           'write_metadata', 'read_metadata', 'storage_file_name']


def make_qos(*, reliable: bool = True, transient_local: bool = False, depth: int = 0,
             keep_all: bool = False, history_known: bool = True) -> Qos:
    """A QoS record the way rmw reports an offered profile (infinite deadline etc.)."""
    if not history_known:
        history = QosHistory.UNKNOWN
    else:
        history = QosHistory.KEEP_ALL if keep_all else QosHistory.KEEP_LAST
    return Qos(history=history, depth=depth,
               reliability=QosReliability.RELIABLE if reliable else QosReliability.BEST_EFFORT,
               durability=(QosDurability.TRANSIENT_LOCAL if transient_local
                           else QosDurability.VOLATILE),
               deadline=INFINITE, lifespan=INFINITE, liveliness=QosLiveliness.AUTOMATIC,
               liveliness_lease_duration=INFINITE, avoid_ros_namespace_conventions=False)


def _yaml() -> YAML:
    yaml = YAML(typ='safe')
    yaml.default_flow_style = False
    return yaml


# metadata.yaml is written with PyYAML's libyaml emitter: ruamel's pure-Python one took
# 68-78 ms for a 24 KB trial metadata (custom data holds every node's parameters), once a
# second while recording and once per topic added; libyaml takes ~5 ms. PyYAML's resolver
# is YAML 1.1, the readers (ruamel here, yaml-cpp in rosbag2) are YAML 1.2: a plain string
# that 1.2 reads as something else ('1e3', '0o17', '1_000') is quoted. ruamel's 1.2 int
# pattern is `[-+]?[0-9_]+`: after a sign, underscores alone count ('-_1' is -1, '-_' fails
# in int() and the whole file with it).
_YAML12_NOT_STR = re.compile(
    r'[-+]?(?:[0-9][0-9_]*|0o[0-7_]+|0x[0-9a-fA-F_]+)|[-+][0-9_]+'
    r'|[-+]?(?:\.[0-9_]+|[0-9][0-9_]*(?:\.[0-9_]*)?)(?:[eE][-+]?[0-9]+)?'
    r'|[-+]?\.(?:inf|Inf|INF)|\.(?:nan|NaN|NAN)'
    r'|~|null|Null|NULL|true|True|TRUE|false|False|FALSE')


class _MetadataDumper(getattr(yaml, 'CSafeDumper', yaml.SafeDumper)):  # type: ignore[misc]
    pass


def _represent_str(dumper: yaml.SafeDumper, value: str) -> yaml.Node:
    if _YAML12_NOT_STR.fullmatch(value):
        return dumper.represent_scalar('tag:yaml.org,2002:str', value, style="'")
    return dumper.represent_str(value)


_MetadataDumper.add_representer(str, _represent_str)


def _without_surrogates(data: object) -> object:
    """Lone surrogates (a non-UTF-8 file name decoded with surrogateescape, e.g. the source
    bag of `ctsdr reprocess`) as backslash text ('\\udce9'): libyaml takes UTF-8 only, and a
    YAML escape of one ("\\uDCE9", what ruamel wrote) makes yaml-cpp, so rosbag2, refuse the
    whole file ('invalid unicode')."""
    if isinstance(data, str):
        return data.encode('utf-8', 'backslashreplace').decode('utf-8')
    if isinstance(data, dict):
        return {_without_surrogates(k): _without_surrogates(v) for k, v in data.items()}
    if isinstance(data, list):
        return [_without_surrogates(v) for v in data]
    return data


def dump_yaml(data: object) -> str:
    """Block-style YAML of plain data, in dict order, that YAML 1.2 readers read back equal
    (a string with a lone surrogate comes back with it as backslash text)."""
    options = dict(default_flow_style=False, sort_keys=False, allow_unicode=True, width=1000)
    try:
        return yaml.dump(data, Dumper=_MetadataDumper, **options)
    except UnicodeEncodeError:
        return yaml.dump(_without_surrogates(data), Dumper=_MetadataDumper, **options)


def qos_to_text(profiles: Sequence[Qos]) -> str:
    """offered_qos_profiles as Jazzy's storage plugins write it: a YAML list in one string."""
    if not profiles:
        return ''
    stream = io.StringIO()
    _yaml().dump(dump_qos_v9(list(profiles)), stream)
    return stream.getvalue().strip()


def qos_for_metadata(profiles: Sequence[Qos], version: int = BAG_VERSION) -> list | str:
    """offered_qos_profiles as metadata.yaml holds it.

    From version 9 rosbag2 writes (and its reader requires) a YAML sequence of profiles
    in metadata.yaml; only the storage files (MCAP channel metadata, the sqlite3 topics
    table) keep the profiles as one YAML string (`qos_to_text`). Version 8 and older used
    the string in metadata.yaml too.
    """
    if version >= 9:
        return dump_qos_v9(list(profiles))
    return qos_to_text(profiles)


def qos_from_text(text: str | list) -> list[Qos]:
    """Parse offered_qos_profiles in any form rosbag2 has written (v8 lists, v9 strings)."""
    try:
        return parse_qos(text)
    except Exception as exc:  # noqa: BLE001 - rosbags raises its own error type; one type here
        raise BagError(f'offered_qos_profiles cannot be parsed: {exc}') from None


def message_definition(msgtype: str) -> tuple[str, str]:
    """(ros2msg text with its dependencies, RIHS01 hash) for an MCAP schema.

    An unknown type (a message package rosbags does not ship) gets an empty
    definition, which rosbag2 also writes when it has none: the bytes still record
    and replay, only schema-driven viewers cannot decode them.
    """
    try:
        text, _ = TYPESTORE.generate_msgdef(msgtype, ros_version=2)
        return text, TYPESTORE.hash_rihs01(msgtype)
    except Exception:  # noqa: BLE001 - any typestore failure means "unknown type"
        return '', ''


def storage_file_name(bag_dir: Path, index: int, extension: str = 'mcap') -> str:
    """rosbag2's split naming: `<bag name>_<index>.<ext>`."""
    return f'{bag_dir.name}_{index}.{extension}'


@dataclass
class TopicRecord:
    """One topic of a bag as metadata.yaml describes it."""

    name: str
    msgtype: str
    offered_qos: list[Qos] = field(default_factory=list)
    type_hash: str = ''
    serialization_format: str = 'cdr'
    message_count: int = 0


@dataclass
class FileRecord:
    path: str
    start_ns: int = 0
    duration_ns: int = 0
    message_count: int = 0


@dataclass
class BagMetadata:
    """metadata.yaml in memory: what `ros2 bag info` prints, plus our trial data."""

    storage: str = 'mcap'
    topics: dict[str, TopicRecord] = field(default_factory=dict)
    files: list[FileRecord] = field(default_factory=list)
    custom_data: dict[str, str] = field(default_factory=dict)
    ros_distro: str = 'jazzy'
    version: int = BAG_VERSION
    compression_format: str = ''
    compression_mode: str = ''

    @property
    def message_count(self) -> int:
        return sum(f.message_count for f in self.files)

    @property
    def start_ns(self) -> int:
        starts = [f.start_ns for f in self.files if f.message_count]
        return min(starts) if starts else 0

    @property
    def end_ns(self) -> int:
        ends = [f.start_ns + f.duration_ns for f in self.files if f.message_count]
        return max(ends) if ends else 0

    def to_dict(self) -> dict:
        start = self.start_ns
        return {'rosbag2_bagfile_information': {
            'version': self.version,
            'storage_identifier': self.storage,
            'relative_file_paths': [f.path for f in self.files],
            'duration': {'nanoseconds': max(0, self.end_ns - start)},
            'starting_time': {'nanoseconds_since_epoch': start},
            'message_count': self.message_count,
            'topics_with_message_count': [
                {'topic_metadata': {'name': t.name, 'type': t.msgtype,
                                    'serialization_format': t.serialization_format,
                                    'offered_qos_profiles': qos_for_metadata(t.offered_qos,
                                                                             self.version),
                                    'type_description_hash': t.type_hash},
                 'message_count': t.message_count}
                for t in self.topics.values()],
            'compression_format': self.compression_format,
            'compression_mode': self.compression_mode,
            'files': [{'path': f.path, 'starting_time': {'nanoseconds_since_epoch': f.start_ns},
                       'duration': {'nanoseconds': f.duration_ns},
                       'message_count': f.message_count} for f in self.files],
            # rosbag2 decodes custom_data as a map (a null fails); {} when there is none.
            'custom_data': dict(self.custom_data),
            'ros_distro': self.ros_distro,
        }}

    def to_text(self, *, inner: bool = False) -> str:
        data = self.to_dict()
        return dump_yaml(data['rosbag2_bagfile_information'] if inner else data)


def write_metadata(bag_dir: Path, metadata: BagMetadata, *, fsync: bool = True) -> None:
    """Replace metadata.yaml atomically: a crash leaves the old or the new file, never half.

    `fsync=False` for the recorder's updates while it writes (periodic refresh, a topic
    added, trial data arriving): a killed process loses nothing from the page cache, and
    an fsync there could stall the writer behind the data.
    """
    target = bag_dir / METADATA_FILE
    tmp = bag_dir / (METADATA_FILE + '.tmp')
    try:
        with open(tmp, 'w', encoding='utf-8') as handle:
            handle.write(metadata.to_text())
            handle.flush()
            if fsync:
                os.fsync(handle.fileno())
        os.replace(tmp, target)
    except OSError as exc:
        raise BagError(f'{target}: cannot write metadata: {exc.strerror or exc}') from None
    except (yaml.YAMLError, UnicodeError) as exc:
        # a value YAML cannot hold: the recorder's callers catch BagError (its writer thread
        # would otherwise end and the queue fill up unreported)
        raise BagError(f'{target}: cannot write metadata: {exc}') from None


def _get(mapping: Mapping, key: str, kind: type, where: str):
    value = mapping.get(key)
    if not isinstance(value, kind):
        raise BagError(f'{where}: {key!r} is {value!r}; expected {kind.__name__}')
    return value


def parse_metadata(text: str, where: str) -> BagMetadata:
    """metadata.yaml text -> BagMetadata; BagError names what is missing or wrong.

    A field of the wrong kind (`version: nine`, a list where a mapping belongs) is a
    BagError too, never a ValueError or AttributeError out of a conversion: recover reads
    the old metadata of a damaged bag, where anything may be found.
    """
    try:
        data = YAML(typ='safe').load(text)
    except Exception as exc:  # noqa: BLE001 - ruamel raises several types
        raise BagError(f'{where}: not YAML ({str(exc).splitlines()[0]})') from None
    try:
        return _parse_metadata(data, where)
    except (ValueError, TypeError, AttributeError, KeyError) as exc:
        raise BagError(f'{where}: not rosbag2 metadata (a field of the wrong kind: '
                       f'{type(exc).__name__}: {exc})') from None


def _parse_metadata(data, where: str) -> BagMetadata:
    if not isinstance(data, dict) or 'rosbag2_bagfile_information' not in data:
        raise BagError(f'{where}: no rosbag2_bagfile_information; not a rosbag2 metadata file')
    info = data['rosbag2_bagfile_information']
    if not isinstance(info, dict):
        raise BagError(f'{where}: rosbag2_bagfile_information is not a mapping')
    meta = BagMetadata(storage=str(info.get('storage_identifier', '')),
                       version=int(info.get('version', 0) or 0),
                       ros_distro=str(info.get('ros_distro', '') or ''),
                       compression_format=str(info.get('compression_format', '') or ''),
                       compression_mode=str(info.get('compression_mode', '') or ''),
                       custom_data={str(k): str(v)
                                    for k, v in (info.get('custom_data') or {}).items()})
    for entry in info.get('topics_with_message_count') or []:
        topic = _get(entry, 'topic_metadata', dict, where)
        record = TopicRecord(name=_get(topic, 'name', str, where),
                             msgtype=_get(topic, 'type', str, where),
                             offered_qos=qos_from_text(topic.get('offered_qos_profiles') or ''),
                             type_hash=str(topic.get('type_description_hash', '') or ''),
                             serialization_format=str(topic.get('serialization_format', 'cdr')),
                             message_count=int(entry.get('message_count', 0) or 0))
        meta.topics[record.name] = record
    files = info.get('files')
    if files:
        for entry in files:
            meta.files.append(FileRecord(
                path=str(entry['path']),
                start_ns=int(entry.get('starting_time', {}).get('nanoseconds_since_epoch', 0)),
                duration_ns=int(entry.get('duration', {}).get('nanoseconds', 0)),
                message_count=int(entry.get('message_count', 0) or 0)))
    else:
        meta.files = [FileRecord(path=str(p)) for p in info.get('relative_file_paths') or []]
    return meta


def read_metadata(bag_dir: Path) -> BagMetadata:
    path = Path(bag_dir) / METADATA_FILE
    try:
        text = path.read_text(encoding='utf-8')
    except FileNotFoundError:
        raise BagError(f'{bag_dir}: no {METADATA_FILE}; run `ctsdr bag recover {bag_dir}` '
                       'if this is a bag whose recorder died') from None
    except (OSError, UnicodeDecodeError) as exc:
        raise BagError(f'{path}: cannot read: {exc}') from None
    return parse_metadata(text, str(path))


def storage_files(bag_dir: Path, extensions: Iterable[str] = ('.mcap', '.db3')) -> list[Path]:
    """Storage files in a bag directory, in split order."""
    def index(path: Path) -> tuple[int, str]:
        stem = path.stem.rsplit('_', 1)
        return (int(stem[1]) if len(stem) == 2 and stem[1].isdigit() else 0, path.name)
    return sorted((p for p in Path(bag_dir).iterdir() if p.suffix in tuple(extensions)),
                  key=index)
