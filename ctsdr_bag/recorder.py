"""The recorder's core without ROS: a bounded queue, one writer thread, counters, trials.

Subscription callbacks only `offer()` bytes (a deque append under a lock), so the
executor never waits on the disk; the writer thread drains the queue into a
`BagWriter`, which puts a complete chunk on disk at least every `flush_period_s`.
What a SIGKILL can lose is therefore bounded by the flush period plus what is
still queued (the queue is reported on /diagnostics; it stays near empty while
the disk keeps up). A write error (full disk, folder gone) stops the bag without
touching what is already on disk, is kept as `error` for /diagnostics and the
log, and every later message is counted as dropped until a new start succeeds.

Latched topics (state published once and kept by DDS for late joiners: the tare, the
interrogator's metadata and state, the plan) would otherwise be in a bag only if they
happened to change while it was open. The recorder keeps the latest message of each, in
any state, and writes them first into every bag and into every new storage file after a
split: log time = the moment the bag or file starts, publish time = the original one.
"""
from __future__ import annotations

import collections
import re
import threading
import time
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import Callable, Mapping, NamedTuple, Sequence

from rosbags.interfaces import Qos

from ctsdr_bag.errors import BagError
from ctsdr_bag.writer import BagWriter, WriterOptions

#: Longest a file's latched messages wait for its first other message (whose receive time
#: may precede the file's start): the recorder's intake WARNs at 1 s behind the topics.
OPENING_WAIT_NS = 1_000_000_000


class RecorderState(Enum):
    IDLE = 'idle'
    RECORDING = 'recording'
    FAILED = 'failed'


class _Item(NamedTuple):
    topic: str
    log_time_ns: int
    publish_time_ns: int
    data: bytes


class _Cut(NamedTuple):
    items: list[_Item]
    latest: dict[str, _Item]
    at_ns: int


@dataclass
class RecorderCounters:
    """Per topic and in total; `dropped` is by reason."""

    received: collections.Counter = field(default_factory=collections.Counter)
    written: collections.Counter = field(default_factory=collections.Counter)
    dropped: collections.Counter = field(default_factory=collections.Counter)
    ignored_while_idle: int = 0
    max_queue_bytes: int = 0
    #: latched messages written again at the start of a bag or of a split's new file
    latched_repeated: int = 0


def bag_name(trial_id: str, now_s: float) -> str:
    """`<trial>_<UTC yyyymmdd_hhmmss>`; unsafe characters of a trial id become '_'."""
    stamp = time.strftime('%Y%m%d_%H%M%S', time.gmtime(now_s))
    safe = re.sub(r'[^A-Za-z0-9._-]+', '_', trial_id).strip('._') if trial_id else ''
    return f'{safe}_{stamp}' if safe else f'ctsdr_{stamp}'


def _failure_text(exc: Exception) -> str:
    """The writer thread's reason for FAILED. Anything but a BagError is a bug, named with
    its type: it fails the bag like a write error (reported, later messages counted as
    `write_failed`) instead of ending the thread while the queue fills unreported."""
    if isinstance(exc, BagError):
        return str(exc)
    return f'unexpected {type(exc).__name__} in the writer: {exc}'


class Recorder:
    """Thread-safe: `offer` from any callback, `start`/`stop`/`split` from services."""

    def __init__(self, folder: str | Path, *, options: WriterOptions = WriterOptions(),
                 queue_limit_bytes: int = 512 * 1024 * 1024,
                 log: Callable[[str], None] = lambda text: None) -> None:
        self.folder = Path(folder)
        self.options = options
        self.queue_limit_bytes = queue_limit_bytes
        self.counters = RecorderCounters()
        self.state = RecorderState.IDLE
        self.error = ''
        self.bag_dir: Path | None = None
        self.bags: list[Path] = []
        self._log = log
        self._topics: dict[str, tuple[str, list[Qos]]] = {}
        self._latched: set[str] = set()
        self._latest: dict[str, _Item] = {}      # latched topic -> its latest message
        # latched messages that open the current file, with its start (_write_latched_locked)
        self._opening: tuple[dict[str, _Item], int] | None = None
        #: when the recording began (idle -> recording; a switch to the next bag keeps it),
        #: and when the open bag began [ns, time.time_ns]
        self.recording_since_ns = 0
        self.bag_started_ns = 0
        self._queue: collections.deque[_Item] = collections.deque()
        self._queue_bytes = 0
        self._lock = threading.Lock()            # queue, counters, state
        self._write_lock = threading.Lock()      # the writer object
        self._wake = threading.Condition(self._lock)
        self._writer: BagWriter | None = None
        self._stop_thread = False
        self._thread = threading.Thread(target=self._run, name='bag-writer', daemon=True)
        self._thread.start()

    # -- control ----------------------------------------------------------------------------
    def start(self, custom_data: Mapping[str, str], *, name: str | None = None) -> Path:
        """Open a new bag (closing one in progress first). Raises BagError.

        A switch from one bag to the next keeps recording: what was queued before the call
        goes into the old bag, what arrives while it switches into the new one. The new bag
        begins with the latest message of every latched topic."""
        trial = custom_data.get('ctsdr.trial_id', '')
        with self._write_lock:
            with self._lock:
                switching = self.state is RecorderState.RECORDING
            latest: Mapping[str, _Item] = {}
            switched_ns = 0
            if switching:
                items, latest, switched_ns = self._cut()
                self._write_locked(items)
                old, self._writer = self._writer, None   # offers keep queuing meanwhile
                if old is not None:
                    self._close_writer(old)
            bag_dir = self.folder / (name or self._free_name(bag_name(trial, time.time())))
            try:
                writer = BagWriter(bag_dir, custom_data=custom_data, options=self.options)
            except BagError as exc:
                self._fail_locked(str(exc))
                raise
            try:
                for topic, (msgtype, qos) in self._topics.items():
                    writer.add_topic(topic, msgtype, qos)
            except BagError as exc:
                writer.abandon()
                self._fail_locked(str(exc))
                raise
            self._writer = writer
            with self._lock:
                if not switching:
                    # the moment it records: what was offered before is idle, what comes
                    # after is queued; the latched ones kept until now open the bag
                    latest, switched_ns = dict(self._latest), time.time_ns()
                    self.recording_since_ns = switched_ns
                self.state, self.error, self.bag_dir = RecorderState.RECORDING, '', bag_dir
                self.bag_started_ns = switched_ns
                self.bags.append(bag_dir)
            self._write_latched_locked(latest, switched_ns)
        self._log(f'recording to {bag_dir}')
        return bag_dir

    def _free_name(self, base: str) -> str:
        """`base`, or `base_1`, `base_2`, ... when a bag of that name exists: names are to the
        second, and a second `~/start` of one trial within it must not fail the recorder."""
        name, n = base, 0
        while (self.folder / name).exists():
            n += 1
            name = f'{base}_{n}'
        return name

    def _close_writer(self, writer: BagWriter) -> None:
        """Caller holds _write_lock. Summary + metadata; FAILED when that fails."""
        try:
            writer.close()
        except BagError as exc:
            # we hold _write_lock: _fail() would take it again and hang ~/stop forever
            self._fail_locked(str(exc))
            writer.abandon()
            return
        self._log(f'closed {writer.bag_dir} ({writer.message_count} messages)')

    def stop(self) -> Path | None:
        """Write what is queued, close the bag (summary + metadata). Returns the bag or None.

        A failed close leaves the state FAILED with the reason in `error`."""
        with self._write_lock:
            with self._lock:
                if self.state is not RecorderState.RECORDING:
                    return None
                self.state = RecorderState.IDLE
            self._write_locked(self._take_now())
            writer, self._writer = self._writer, None
            if writer is None:
                return None
            self._close_writer(writer)
            return writer.bag_dir

    def split(self) -> Path:
        """Continue the bag in its next storage file (e.g. per insertion step); the new file
        begins with the latest message of every latched topic."""
        with self._write_lock:
            items, latest, split_ns = self._cut()
            self._write_locked(items)
            if self._writer is None:
                raise BagError('not recording; nothing to split')
            try:
                path = self._writer.split()
            except BagError as exc:
                self._fail_locked(str(exc))
                raise
            self._write_latched_locked(latest, split_ns)
            return path

    def add_topic(self, topic: str, msgtype: str, offered_qos: Sequence[Qos], *,
                  latched: bool = False) -> None:
        """A topic the node subscribed to; it goes into the open bag and every later one.
        Of a `latched` one the latest message is kept, also while idle, and opens every
        bag and every file after a split."""
        if latched:
            self._latched.add(topic)
        # under the write lock: start() goes through the topics under it (the discovery
        # thread adds them while a service opens a bag)
        with self._write_lock:
            self._topics[topic] = (msgtype, list(offered_qos))
            if self._writer is not None:
                try:
                    self._writer.add_topic(topic, msgtype, offered_qos)
                except BagError as exc:
                    self._fail_locked(str(exc))

    def set_custom_data(self, key: str, value: str) -> None:
        """Add trial data to the open bag (e.g. node parameters that arrive after start)."""
        with self._write_lock:
            if self._writer is not None:
                try:
                    self._writer.set_custom_data(key, value)
                except BagError as exc:
                    self._fail_locked(str(exc))

    def close(self) -> None:
        """Stop recording and end the writer thread (node shutdown)."""
        self.stop()
        with self._lock:
            self._stop_thread = True
            self._wake.notify()
        self._thread.join(timeout=10.0)

    @property
    def latched_kept(self) -> list[str]:
        """The latched topics whose latest message is kept (they open the next bag)."""
        with self._lock:
            return sorted(self._latest)

    # -- data path --------------------------------------------------------------------------
    def offer(self, topic: str, data: bytes, log_time_ns: int,
              publish_time_ns: int | None = None, *, received_ns: int | None = None) -> None:
        """From a subscription callback: count and queue, never block on the disk.

        `received_ns` (when DDS received it, time.time_ns clock) tells a subscription's
        history from before the recording began apart from what came after: such a
        message is ignored like one offered while idle, except a latched topic's, which
        is recorded at the bag's start."""
        publish = log_time_ns if publish_time_ns is None else publish_time_ns
        with self._lock:
            idle = self.state is RecorderState.IDLE
            early = received_ns is not None and received_ns < self.recording_since_ns
            if topic in self._latched:
                if early and not idle:
                    # kept before the bag began, taken after: it belongs at the bag's start
                    log_time_ns = self.recording_since_ns
                self._latest[topic] = _Item(topic, log_time_ns, publish, data)
                if idle:
                    return
            elif idle or early:
                self.counters.ignored_while_idle += 1
                return
            self.counters.received[topic] += 1
            if self.state is RecorderState.FAILED:
                self.counters.dropped['write_failed'] += 1
                return
            if self._queue_bytes + len(data) > self.queue_limit_bytes:
                self.counters.dropped['queue_full'] += 1
                return
            self._queue.append(_Item(topic, log_time_ns, publish, data))
            self._queue_bytes += len(data)
            self.counters.max_queue_bytes = max(self.counters.max_queue_bytes, self._queue_bytes)
            self._wake.notify()

    @property
    def queue_bytes(self) -> int:
        return self._queue_bytes

    def _wait_for_items(self, timeout_s: float) -> None:
        with self._lock:
            if not self._queue and not self._stop_thread:
                self._wake.wait(timeout_s)

    def _take_now(self) -> list[_Item]:
        """Everything queued. Taken only under _write_lock, so that stop(), start() and
        split() (which hold it) write every message offered before them, and the writer
        thread never holds messages outside the lock while a bag closes."""
        return self._cut().items

    def _cut(self) -> _Cut:
        """Everything queued, the latched topics' latest messages and the time, of one
        moment: each latched message is then either queued (the file that ends) or repeated
        at the start of the next one, never both, never neither."""
        with self._lock:
            items = list(self._queue)
            self._queue.clear()
            self._queue_bytes = 0
            return _Cut(items, dict(self._latest), time.time_ns())

    def _write_latched_locked(self, latest: Mapping[str, _Item], start_ns: int) -> None:
        """Caller holds _write_lock: the latched messages open the current file, written
        with its first batch: their log time is the file's start, or the receive time of the
        file's earliest message when that is earlier (one DDS received before the cut and
        this thread took after it), so no message of a file is logged before them."""
        self._opening = (dict(latest), start_ns)

    def _write_locked(self, items: list[_Item], *, batch: bool = False) -> None:
        """Caller holds _write_lock. `batch`: the writer thread's periodic batch, which may
        be empty before a late message of the file arrives: the latched messages then wait
        for it, up to OPENING_WAIT_NS."""
        if self._opening is not None and self._writer is not None and not (
                batch and not items and time.time_ns() - self._opening[1] < OPENING_WAIT_NS):
            latest, start_ns = self._opening
            self._opening = None
            if items:
                start_ns = min(start_ns, min(item.log_time_ns for item in items))
            items = [_Item(topic, start_ns, item.publish_time_ns, item.data)
                     for topic, item in sorted(latest.items())] + items
            with self._lock:
                self.counters.latched_repeated += len(latest)
        if not items:
            return
        writer = self._writer
        if writer is None:
            with self._lock:
                self.counters.dropped['not_recording'] += len(items)
            return
        for index, item in enumerate(items):
            try:
                writer.write(item.topic, item.log_time_ns, item.data,
                             publish_time_ns=item.publish_time_ns)
            except Exception as exc:  # noqa: BLE001 - BagError, or a bug: both FAILED
                with self._lock:
                    self.counters.dropped['write_failed'] += len(items) - index
                self._fail_locked(_failure_text(exc))
                return
            with self._lock:
                self.counters.written[item.topic] += 1

    def _run(self) -> None:
        # Wake at least every half flush period so an idle topic's last chunk still reaches
        # the disk in time.
        period = self.options.flush_period_s / 2
        while True:
            self._wait_for_items(period)
            with self._write_lock:
                self._write_locked(self._take_now(), batch=True)
                if self._writer is not None:
                    try:
                        self._writer.flush_if_due()
                    except Exception as exc:  # noqa: BLE001 - as in _write_locked
                        self._fail_locked(_failure_text(exc))
            with self._lock:
                if self._stop_thread and not self._queue:
                    return

    # -- errors -----------------------------------------------------------------------------
    def _fail(self, text: str) -> None:
        with self._write_lock:
            self._fail_locked(text)

    def _fail_locked(self, text: str) -> None:
        """Caller holds _write_lock. Keep what is on disk; stop writing into this bag."""
        if self._writer is not None:
            self._writer.abandon()
            self._writer = None
        with self._lock:
            self.state, self.error = RecorderState.FAILED, text
        self._log(f'recording stopped: {text}; what was written before stays on disk '
                  '(`ctsdr bag recover` completes it)')
