"""TcpClient: the reader thread's reconnect backoff, against real loopback sockets."""
from __future__ import annotations

import socket
import threading
import time

from ctsdr_interrogator.transport import TcpClient, TcpClientConfig


class Server:
    """Accepts, optionally sends `payload`, closes; records when each client came."""

    def __init__(self, payload: bytes = b'') -> None:
        self.payload = payload
        self.accepted: list[float] = []
        self._sock = socket.socket()
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._sock.bind(('127.0.0.1', 0))
        self._sock.listen(8)
        self._sock.settimeout(0.1)
        self.port = self._sock.getsockname()[1]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self._sock.accept()
            except socket.timeout:
                continue
            self.accepted.append(time.monotonic())
            with conn:
                if self.payload:
                    conn.sendall(self.payload)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self._sock.close()


def wait_for(condition, timeout_s: float = 20.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.01)
    return False


def client(port: int, received: list | None = None) -> TcpClient:
    return TcpClient(TcpClientConfig(port=port, backoff_initial_s=0.1, backoff_max_s=1.0),
                     on_connect=lambda: None,
                     on_bytes=lambda data, _: received.append(data) if received is not None
                     else None,
                     on_disconnect=lambda reason: None)


def test_a_server_that_accepts_and_drops_at_once_gets_the_growing_backoff():
    """Accept-then-close is as absent as a refused connect: no 10 Hz reconnect forever."""
    server = Server()
    tcp = client(server.port)
    try:
        tcp.start()
        assert wait_for(lambda: len(server.accepted) >= 5)
        # 0.1 + 0.2 + 0.4 + 0.8 s of backoff between the first and the fifth connect
        assert server.accepted[4] - server.accepted[0] >= 1.2, server.accepted
    finally:
        tcp.stop()
        server.close()


def test_a_link_that_carried_data_reconnects_at_once():
    server = Server(payload=b'{}\r\n0000\x00')
    received: list[bytes] = []
    tcp = client(server.port, received)
    try:
        tcp.start()
        assert wait_for(lambda: len(server.accepted) >= 8)
        # data came every time: each reconnect waits only the initial 0.1 s, 0.7 s for 7;
        # a backoff that kept growing would take 0.1+0.2+0.4+0.8+1+1+1 = 4.5 s
        gaps = [b - a for a, b in zip(server.accepted, server.accepted[1:8])]
        assert sum(gaps) < 3.0, gaps
        assert received
    finally:
        tcp.stop()
        server.close()


def test_stop_is_prompt_while_backing_off():
    with socket.socket() as sock:
        sock.bind(('127.0.0.1', 0))
        port = sock.getsockname()[1]        # nothing listens here
    # a 10 s backoff: a stop that waited it out could not pass the generous 3 s bound
    tcp = TcpClient(TcpClientConfig(port=port, backoff_initial_s=10.0, backoff_max_s=10.0),
                    on_connect=lambda: None, on_bytes=lambda data, _: None,
                    on_disconnect=lambda reason: None)
    tcp.start()
    assert wait_for(lambda: tcp.attempts >= 1 and 'connect to' in tcp.last_error)
    started = time.monotonic()
    tcp.stop()
    assert time.monotonic() - started < 3.0
    assert 'connect to 127.0.0.1' in tcp.last_error


def test_a_dead_peer_is_noticed_in_seconds_by_tcp_keepalive(monkeypatch):
    """A pulled cable sends no FIN and the instrument may be silent while stopped:
    keepalive probes must find the dead link in seconds, not the kernel's 2 hours."""
    import pytest

    if not hasattr(socket, 'TCP_KEEPIDLE'):
        pytest.skip('no per-socket keepalive timing on this platform')
    made: list[socket.socket] = []
    real = socket.create_connection

    def capture(*args, **kwargs):
        sock = real(*args, **kwargs)
        made.append(sock)
        return sock

    monkeypatch.setattr(socket, 'create_connection', capture)
    server = Server(payload=b'x')
    opts: list[tuple[int, int, int, int]] = []
    tcp = TcpClient(TcpClientConfig(port=server.port), on_connect=lambda: opts.append((
        made[-1].getsockopt(socket.SOL_SOCKET, socket.SO_KEEPALIVE),
        made[-1].getsockopt(socket.IPPROTO_TCP, socket.TCP_KEEPIDLE),
        made[-1].getsockopt(socket.IPPROTO_TCP, socket.TCP_KEEPINTVL),
        made[-1].getsockopt(socket.IPPROTO_TCP, socket.TCP_KEEPCNT))),
        on_bytes=lambda data, _: None, on_disconnect=lambda reason: None)
    try:
        tcp.start()
        assert wait_for(lambda: bool(opts))
    finally:
        tcp.stop()
        server.close()
    keepalive, idle_s, interval_s, count = opts[0]
    assert keepalive and idle_s + interval_s * count <= 10


def test_an_on_connect_that_raises_still_reports_the_disconnect():
    """Otherwise the session stays CONNECTED while the thread reconnects."""
    server = Server(b'x')
    calls: list[str] = []

    def on_connect() -> None:
        calls.append('connect')
        if calls.count('connect') == 1:
            raise RuntimeError('simulated bug')

    tcp = TcpClient(TcpClientConfig(port=server.port, backoff_initial_s=0.05),
                    on_connect=on_connect, on_bytes=lambda data, _: None,
                    on_disconnect=lambda reason: calls.append(f'disconnect {reason}'))
    tcp.start()
    try:
        assert wait_for(lambda: calls.count('connect') >= 2)
    finally:
        tcp.stop()
        server.close()
    assert calls[0] == 'connect'
    assert calls[1].startswith('disconnect internal error') and 'simulated bug' in calls[1]
    assert tcp.connected is False
