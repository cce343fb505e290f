"""Helpers for tests that spin real nodes: wait on conditions with timeouts, never bare sleeps."""
from __future__ import annotations

import time
from typing import Callable


def spin_until(executor, condition: Callable[[], bool], timeout_s: float) -> bool:
    """Spin `executor` until `condition()` holds or `timeout_s` passes; returns the condition."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        executor.spin_once(timeout_sec=0.05)
    return condition()


class ServiceClients:
    """Service calls from a test's node: one client per service for the whole test.

    A fresh client can lose its first response: it sees the service (`service_is_ready`)
    before the server has matched the client's response reader, and Fast DDS sends a
    response only to readers matched by then (the server logs `failed to send response
    (timeout)`). Seen in CI on a loaded box: a service that was ready did not answer in
    20 s. So each client is made once and its first request waits until the service has
    been visible for `settle_s` (both sides finish matching); later calls reuse it.

    `services` ((type, name) pairs) are made at once and watched by a timer on `node`, so
    their settle time passes while the test waits for other things: a first call that must
    land at a given moment (the drill while the stage moves) is not delayed by it.
    """

    def __init__(self, node, executor, services=(), *, settle_s: float = 1.0) -> None:
        self.node, self.executor, self.settle_s = node, executor, settle_s
        self._clients: dict[str, object] = {}
        self._visible_since: dict[str, float] = {}
        for srv_type, name in services:
            self._clients[name] = node.create_client(srv_type, name)
        if services:
            self._watch = node.create_timer(0.05, self._note_visible)

    def _note_visible(self) -> None:
        for name, client in self._clients.items():
            if not client.service_is_ready():
                self._visible_since.pop(name, None)     # gone (a restart): settle again
            elif name not in self._visible_since:
                self._visible_since[name] = time.monotonic()

    def call(self, srv_type, name: str, request=None, *, ready_s: float = 20.0,
             timeout_s: float = 20.0):
        """The response of `name` to `request` (default: an empty request).

        AssertionError when the service never appears or never answers."""
        client = self._clients.get(name)
        if client is None or client.srv_type is not srv_type:
            client = self._clients[name] = self.node.create_client(srv_type, name)
            self._visible_since.pop(name, None)
        assert spin_until(self.executor, client.service_is_ready, ready_s), \
            f'{name}: service not ready'
        since = self._visible_since.setdefault(name, time.monotonic())
        spin_until(self.executor, lambda: time.monotonic() - since >= self.settle_s,
                   self.settle_s)
        future = client.call_async(srv_type.Request() if request is None else request)
        if not spin_until(self.executor, future.done, timeout_s):
            client.remove_pending_request(future)
            raise AssertionError(f'{name}: no answer within {timeout_s} s')
        return future.result()
