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
    response only to readers matched by then. Seen in CI on a loaded box: a service that
    was ready did not answer in 20 s. So each client is made once, and once it first sees
    the service the caller spins `settle_s` more (both sides finish matching) before its
    first request; later calls reuse it. The settle delays that first request by
    `settle_s`: where a test's first call must land at a given moment (e.g. while the stage
    still moves), make that call once earlier or use settle_s=0.
    """

    def __init__(self, node, executor, *, settle_s: float = 1.0) -> None:
        self.node, self.executor, self.settle_s = node, executor, settle_s
        self._clients: dict[str, object] = {}

    def call(self, srv_type, name: str, request=None, *, ready_s: float = 20.0,
             timeout_s: float = 20.0):
        """The response of `name` to `request` (default: an empty request).

        AssertionError when the service never appears or never answers."""
        client = self._clients.get(name)
        if client is None or client.srv_type is not srv_type:
            client = self.node.create_client(srv_type, name)
            assert spin_until(self.executor, client.service_is_ready, ready_s), \
                f'{name}: service not ready'
            spin_until(self.executor, lambda: False, self.settle_s)
            self._clients[name] = client
        future = client.call_async(srv_type.Request() if request is None else request)
        if not spin_until(self.executor, future.done, timeout_s):
            client.remove_pending_request(future)
            raise AssertionError(f'{name}: no answer within {timeout_s} s')
        return future.result()
