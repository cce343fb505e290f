"""TCP client transport for the ODiSI stream: a reader thread that reconnects forever.

The instrument is the server and only sends. The thread connects with a timeout,
reads with a short timeout (so stop() is prompt), hands every chunk with its
receive time to `on_bytes`, and after any failure waits a capped exponential
backoff before the next attempt. The backoff resets only once a link carried
data, so a server that accepts and drops at once is treated as absent. It never
exits on a failed connect, and the callbacks run on this thread, never on the
ROS executor.
"""
from __future__ import annotations

import socket
import threading
import time
from dataclasses import dataclass
from typing import Callable

from ctsdr_interrogator.errors import InterrogatorError


@dataclass(frozen=True)
class TcpClientConfig:
    host: str = '127.0.0.1'
    port: int = 50000
    connect_timeout_s: float = 1.0
    recv_timeout_s: float = 0.2
    backoff_initial_s: float = 0.1
    backoff_max_s: float = 1.0
    stale_timeout_s: float = 0.0      # > 0: reconnect after this long without a byte
    # TCP keepalive: a dead peer (cable pulled, PC crashed: no FIN) is found after
    # idle + interval * count = 5 s even while a stopped instrument sends nothing.
    keepalive_idle_s: int = 2
    keepalive_interval_s: int = 1
    keepalive_count: int = 3
    recv_bytes: int = 1 << 18

    def __post_init__(self) -> None:
        if not 0 < self.port < 65536:
            raise InterrogatorError(f'port = {self.port}: expected 1..65535')
        if not (0 < self.backoff_initial_s <= self.backoff_max_s):
            raise InterrogatorError(f'backoff {self.backoff_initial_s}..{self.backoff_max_s} s: '
                                    'expected 0 < initial <= max')
        if self.connect_timeout_s <= 0 or self.recv_timeout_s <= 0:
            raise InterrogatorError('connect_timeout_s and recv_timeout_s must be > 0')


class TcpClient:
    """Reader thread around one TCP client socket."""

    def __init__(self, config: TcpClientConfig, *, on_connect: Callable[[], None],
                 on_bytes: Callable[[bytes, int], None],
                 on_disconnect: Callable[[str], None]) -> None:
        self.config = config
        self._on_connect = on_connect
        self._on_bytes = on_bytes
        self._on_disconnect = on_disconnect
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name='odisi-tcp', daemon=True)
        self.connected = False
        self._got_data = False
        self.attempts = 0
        self.last_error = ''

    def start(self) -> None:
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout_s)

    def _run(self) -> None:
        backoff = self.config.backoff_initial_s
        while not self._stop.is_set():
            self.attempts += 1
            try:
                sock = socket.create_connection((self.config.host, self.config.port),
                                                timeout=self.config.connect_timeout_s)
            except OSError as exc:
                self.last_error = f'connect to {self.config.host}:{self.config.port}: {exc}'
                self._stop.wait(backoff)
                backoff = min(backoff * 2.0, self.config.backoff_max_s)
                continue
            self._got_data = False
            try:
                reason = self._serve(sock)
            except Exception as exc:  # noqa: BLE001 - a callback bug must not end the link
                reason = f'internal error: {exc!r}'
            self.last_error = reason
            if self._got_data:
                backoff = self.config.backoff_initial_s
            self._stop.wait(backoff)
            if not self._got_data:
                backoff = min(backoff * 2.0, self.config.backoff_max_s)

    def _serve(self, sock: socket.socket) -> str:
        with sock:
            sock.settimeout(self.config.recv_timeout_s)
            _enable_keepalive(sock, self.config)
            self.connected = True
            reason = 'stopped'
            try:
                # inside the try: if on_connect raises, on_disconnect still runs, so the
                # session never stays CONNECTED while this thread reconnects
                self._on_connect()
                last_data = time.monotonic()
                while not self._stop.is_set():
                    try:
                        data = sock.recv(self.config.recv_bytes)
                    except socket.timeout:
                        stale = self.config.stale_timeout_s
                        if stale > 0 and time.monotonic() - last_data > stale:
                            reason = f'no data for {stale} s'
                            break
                        continue
                    except OSError as exc:
                        reason = f'receive failed: {exc}'
                        break
                    if not data:
                        reason = 'closed by the instrument'
                        break
                    last_data = time.monotonic()
                    self._got_data = True
                    self._on_bytes(data, time.time_ns())
            except Exception as exc:
                reason = f'internal error: {exc!r}'
                raise
            finally:
                self.connected = False
                self._on_disconnect(reason)
            return reason


def _enable_keepalive(sock: socket.socket, config: TcpClientConfig) -> None:
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_KEEPALIVE, 1)
    for name, value in (('TCP_KEEPIDLE', config.keepalive_idle_s),
                        ('TCP_KEEPINTVL', config.keepalive_interval_s),
                        ('TCP_KEEPCNT', config.keepalive_count)):
        option = getattr(socket, name, None)   # Linux names; elsewhere the OS default
        if option is not None:
            sock.setsockopt(socket.IPPROTO_TCP, option, value)
