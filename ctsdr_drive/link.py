"""Host side of the drive serial link: pyserial transport, request/reply, retries, events.

One frame is outstanding at a time; a reply is matched by its sequence number. A
frame that gets no reply within `reply_timeout_s` is sent again *with the same
sequence number*, so the device answers the retry from its cache and never executes
it twice. A banner the host did not ask for means the board reset: the link reports
it, drops its numbering and refuses to go on until `handshake()` is called again.
ROS-free; the drive node wraps it.
"""
from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field
from typing import Callable

import serial

from ctsdr_drive import protocol as P
from ctsdr_drive.protocol import DriveError


@dataclass
class LinkStats:
    frames_sent: int = 0
    retries: int = 0
    resends_requested: int = 0
    bad_lines: int = 0
    unexpected_banners: int = 0
    callback_errors: int = 0
    last_callback_error: str = ''
    round_trip_s: list[float] = field(default_factory=list)


class DriveLink:
    """A serial connection to the drive controller (real Nano, simavr firmware or sim_stage)."""

    def __init__(self, port: str, *, baud: int = P.BAUD_RATE, reply_timeout_s: float = 0.25,
                 retries: int = 3,
                 on_status: Callable[[P.Status, float], None] | None = None,
                 on_event: Callable[[P.DeviceLine], None] | None = None,
                 on_lost: Callable[[str], None] | None = None,
                 on_raw: Callable[[bytes, float], None] | None = None) -> None:
        self.port = port
        self.baud = baud
        self.reply_timeout_s = reply_timeout_s
        self.retries = retries
        self.stats = LinkStats()
        self.banner: P.Banner | None = None
        self.last_status: P.Status | None = None
        self.last_status_t = math.nan
        self._on_status = on_status
        self._on_event = on_event
        self._on_lost = on_lost
        self._on_raw = on_raw       # every received line as it came, for bags that can be re-parsed
        self._serial: serial.Serial | None = None
        self._seq = 0
        self._request_lock = threading.Lock()     # one outstanding frame
        self._cond = threading.Condition()
        self._reply: P.DeviceLine | None = None
        self._waiting_seq: int | None = None
        self._synced = False      # until the handshake, a banner is expected (the Nano resets on open)
        self._stale_hellos = 0
        self._lost: str | None = None
        self._reader: threading.Thread | None = None
        self._write_lock = threading.Lock()
        self._closing = False

    # --- connection ----------------------------------------------------------------------------
    @property
    def lost_reason(self) -> str | None:
        return self._lost

    @property
    def is_open(self) -> bool:
        return self._serial is not None and self._lost is None

    def open(self) -> None:
        try:
            self._serial = serial.Serial(self.port, self.baud, timeout=0.02, write_timeout=0.5,
                                         exclusive=True)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise DriveError(f'cannot open {self.port}: {exc}') from None
        self._lost = None
        self._closing = False
        self._synced = False
        self._reader = threading.Thread(target=self._read_loop, name=f'drive-link {self.port}', daemon=True)
        self._reader.start()

    def close(self) -> None:
        self._closing = True
        ser, self._serial = self._serial, None
        if ser is not None:
            try:
                ser.close()
            except (serial.SerialException, OSError):
                pass
        if self._reader is not None and self._reader is not threading.current_thread():
            self._reader.join(timeout=1.0)
        self._reader = None

    def handshake(self, timeout_s: float = 3.0) -> P.Banner:
        """Synchronise after open: pyserial dropped whatever came before, so ask for the banner.

        A real Nano resets when the port opens and needs its bootloader time; HELLO is
        repeated until the sketch answers or `timeout_s` passes.
        """
        deadline = time.monotonic() + timeout_s
        last_error: DriveError | None = None
        self._synced = False
        hellos = 0
        while time.monotonic() < deadline:
            self.banner = None
            hellos += 1
            try:
                self._transact(0, 'HELLO', (), retries=0, lose_link=False)
            except DriveError as exc:
                last_error = exc
                if self._lost is not None:
                    raise
                continue
            if self.banner is None:
                raise DriveError('HELLO acknowledged without a banner')
            if self.banner.protocol != P.PROTOCOL_VERSION:
                raise DriveError(f'device speaks protocol {self.banner.protocol}, '
                                 f'this host speaks {P.PROTOCOL_VERSION}')
            self._seq = 0
            # HELLOs that timed out may still be answered (banner + ok 0) on a slow machine;
            # those banners are not resets. A real reset is still caught by the sequence check.
            self._stale_hellos = hellos - 1
            self._synced = True
            return self.banner
        raise DriveError(f'no banner from {self.port} within {timeout_s} s ({last_error})')

    # --- sending -------------------------------------------------------------------------------
    def _write(self, data: bytes) -> None:
        ser = self._serial
        if ser is None or self._lost is not None:
            raise DriveError(f'link to {self.port} is down ({self._lost or "not open"})')
        try:
            with self._write_lock:
                ser.write(data)
        except (serial.SerialException, OSError) as exc:
            self._mark_lost(f'write failed: {exc}')
            raise DriveError(f'write to {self.port} failed: {exc}') from None

    def send_oob(self, byte: int) -> None:
        """An out-of-band byte (status, hold, e-stop): no frame, no reply, handled at once."""
        if byte not in P.OOB_BYTES:
            raise DriveError(f'0x{byte:02X} is not an out-of-band byte')
        self._write(bytes([byte]))

    def command(self, name: str, *args: int) -> P.Ack:
        """Send one command and wait for its ack; raises DriveError for err or no reply."""
        with self._request_lock:
            self._seq = P.next_seq(self._seq)
            return self._transact(self._seq, name, args, retries=self.retries)

    def _transact(self, seq: int, name: str, args: tuple[int, ...], *, retries: int,
                  lose_link: bool = True) -> P.Ack:
        frame = P.encode_frame(seq, name, *args)
        attempts = 0
        while True:
            with self._cond:
                self._reply = None
                self._waiting_seq = seq
            t0 = time.monotonic()
            self._write(frame)
            self.stats.frames_sent += 1
            with self._cond:
                self._cond.wait_for(lambda: self._reply is not None or self._lost is not None,
                                    timeout=self.reply_timeout_s)
                reply, self._waiting_seq = self._reply, None
            if self._lost is not None:
                raise DriveError(f'{name} not confirmed: link to {self.port} lost ({self._lost})')
            if isinstance(reply, P.Ack):
                self.stats.round_trip_s.append(time.monotonic() - t0)
                del self.stats.round_trip_s[:-1000]
                return reply
            if isinstance(reply, P.Rejected):
                if reply.code is P.ErrorCode.SEQUENCE:
                    # Our numbering and the device's disagree: it reset (banner lost) or
                    # another host talks to it. Either way we have lost track of it.
                    self._mark_lost(f'sequence mismatch on {name} (device reset without banner?)')
                raise DriveError(f'{name} {" ".join(map(str, args))} rejected by the device: '
                                 f'{reply.code.name}')
            if isinstance(reply, P.Resend):
                self.stats.resends_requested += 1
            attempts += 1
            if attempts > retries:
                if lose_link:
                    self._mark_lost(f'no reply to {name} after {attempts} attempts')
                raise DriveError(f'no reply to {name} from {self.port} after {attempts} attempts '
                                 f'of {self.reply_timeout_s} s')
            self.stats.retries += 1

    # --- receiving -----------------------------------------------------------------------------
    def _mark_lost(self, reason: str) -> None:
        if self._lost is not None or self._closing:
            return
        self._lost = reason
        with self._cond:
            self._cond.notify_all()
        if self._on_lost is not None:
            self._on_lost(reason)

    def _read_loop(self) -> None:
        assembler = P.LineAssembler(take_oob=False, max_len=P.MAX_LINE_LEN)
        while not self._closing and self._lost is None:
            ser = self._serial
            if ser is None:
                return
            try:
                data = ser.read(ser.in_waiting or 1)
            except (serial.SerialException, OSError, TypeError, AttributeError) as exc:
                self._mark_lost(f'read failed: {exc}')
                return
            if not data:
                continue
            now = time.monotonic()
            for line in assembler.feed(data):
                if not isinstance(line, bytes) or not line:   # take_oob=False: no int bytes
                    if line is None:
                        self.stats.bad_lines += 1
                    continue
                try:
                    item = P.parse_device_line(line)
                except DriveError:
                    item = None
                    self.stats.bad_lines += 1
                try:
                    if self._on_raw is not None:
                        self._on_raw(line, now)
                    if item is not None:
                        self._dispatch(item, now)
                except Exception as exc:  # noqa: BLE001 - a user callback must not kill the reader
                    self.stats.callback_errors += 1
                    self.stats.last_callback_error = repr(exc)

    def _dispatch(self, item: P.DeviceLine, now: float) -> None:
        if isinstance(item, (P.Ack, P.Rejected, P.Resend)):
            if not isinstance(item, P.Resend) and item.seq != 0:
                # The device answers in order: once a numbered frame sent after the handshake
                # is answered, every late HELLO answer has arrived; a banner now is a reset.
                self._stale_hellos = 0
            with self._cond:
                waiting = self._waiting_seq
                matches = waiting is not None and (
                    isinstance(item, P.Resend) or item.seq == waiting)
                if matches:
                    self._reply = item
                    self._cond.notify_all()
            return
        if isinstance(item, P.Status):
            self.last_status, self.last_status_t = item, now
            if self._on_status is not None:
                self._on_status(item, now)
            return
        if isinstance(item, P.Banner):
            if not self._synced or self._stale_hellos > 0:
                self._stale_hellos = max(0, self._stale_hellos - 1) if self._synced else 0
                self.banner = item
                return
            self.stats.unexpected_banners += 1
            self.banner = item
            self._mark_lost(f'device reset (banner, reset cause {item.reset_cause.name})')
            return
        if self._on_event is not None:
            self._on_event(item)
