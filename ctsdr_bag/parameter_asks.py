"""When bag_recorder asks which node for its parameters (ROS-free; the node makes the calls).

Every bag stores the parameters of every node of the rig (`ctsdr.parameters.<node>` in
custom_data). The nodes are the ones whose parameter services are on the graph, so a node
started per tube is asked too, and one that restarts during a bag (its services leave the
graph and come back, or it announces `new_parameters` on /parameter_events as it declares
them) is asked again: its new parameters replace the old ones.

A node is asked only once its services have been ready for `settle_s`: Fast DDS drops a
response when the server has not yet matched the client's response reader (rmw_fastrtps
waits 100 ms, then logs `failed to send response (timeout)`), which is likely right after a
(re)start. An answer lost all the same is waited for `timeout_s`, then asked again, up to
`attempts` times per round, with the wait before each retry doubled (1, 2, 4 s ...).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from enum import Enum
from typing import Callable, Iterable, NamedTuple


class _Phase(Enum):
    WAITING = 'waiting'      # due at `due_s` (settle, debounce or retry back-off)
    ASKING = 'asking'        # a request is out since `sent_s`
    DONE = 'done'            # answered; asked again only after a restart or announcement
    FAILED = 'failed'        # `attempts` requests in a row went unanswered


@dataclass
class _Node:
    phase: _Phase
    due_s: float
    attempt: int = 0         # requests sent in this round
    sent_s: float = 0.0
    again: bool = False      # announced while a request was out: ask once more after it
    token: int = 0           # tells the current request's answer from a late one


class Step(NamedTuple):
    """What the node does now: send these requests (node, token), drop these pending ones
    (their answers would be ignored anyway), and these nodes never answered."""

    ask: list[tuple[str, int]]
    abandon: list[str]
    failed: list[str]


@dataclass(frozen=True)
class AskOptions:
    settle_s: float = 0.5
    timeout_s: float = 2.0
    attempts: int = 5
    retry_s: float = 1.0        # the first retry's wait; doubled for each further one
    debounce_s: float = 0.5     # a starting node declares its parameters one by one


@dataclass
class ParameterAsks:
    """One bag's parameter requests. `ready()` with the nodes whose services are ready now,
    `announced()` for a node's `new_parameters`, `step()` for what to send, `answered()`
    when a node's parameters are stored."""

    options: AskOptions = AskOptions()
    clock: Callable[[], float] = time.monotonic
    _nodes: dict[str, _Node] = field(default_factory=dict)
    _tokens: int = 0

    def begin(self) -> list[str]:
        """A new bag: every node is asked again, after the settle time (while idle nobody
        watched: a node may have restarted just now). Returns the nodes whose pending
        request is to be dropped."""
        due = self.clock() + self.options.settle_s
        pending = [name for name, n in self._nodes.items() if n.phase is _Phase.ASKING]
        for node in self._nodes.values():
            node.phase, node.due_s, node.attempt, node.again = _Phase.WAITING, due, 0, False
        return pending

    def ready(self, names: Iterable[str]) -> list[str]:
        """The nodes whose parameter services are ready now. A new one is asked after the
        settle time; one that is gone is forgotten, so its return counts as a restart.
        Returns the nodes that left while a request was out (drop it)."""
        now = self.clock()
        present = set(names)
        gone = [name for name in self._nodes if name not in present]
        dropped = [name for name in gone if self._nodes[name].phase is _Phase.ASKING]
        for name in gone:
            del self._nodes[name]
        for name in present:
            if name not in self._nodes:
                self._nodes[name] = _Node(_Phase.WAITING, now + self.options.settle_s)
        return dropped

    def announced(self, name: str) -> None:
        """`name` announced new parameters (it is starting, or declared one later)."""
        node = self._nodes.get(name)
        if node is None:
            return          # asked once its services are ready (`ready`)
        due = self.clock() + self.options.debounce_s
        if node.phase is _Phase.ASKING:
            node.again = True
        else:
            node.phase, node.due_s, node.attempt = _Phase.WAITING, due, 0

    def step(self) -> Step:
        now = self.clock()
        ask: list[tuple[str, int]] = []
        abandon: list[str] = []
        failed: list[str] = []
        for name, node in sorted(self._nodes.items()):
            if node.phase is _Phase.ASKING and now - node.sent_s >= self.options.timeout_s:
                abandon.append(name)
                if node.attempt >= self.options.attempts:
                    node.phase = _Phase.FAILED
                    failed.append(name)
                    continue
                node.phase = _Phase.WAITING
                node.due_s = now + self.options.retry_s * 2 ** (node.attempt - 1)
            if node.phase is _Phase.WAITING and now >= node.due_s:
                self._tokens += 1
                node.phase, node.sent_s, node.token = _Phase.ASKING, now, self._tokens
                node.attempt += 1
                ask.append((name, node.token))
        return Step(ask, abandon, failed)

    def answered(self, name: str, token: int) -> bool:
        """The answer to request `token` of `name` came; False if it is a late one (the
        request was dropped or a newer one is out): do not store it."""
        node = self._nodes.get(name)
        if node is None or node.phase is not _Phase.ASKING or node.token != token:
            return False
        if node.again:
            node.phase, node.due_s, node.attempt, node.again = (
                _Phase.WAITING, self.clock() + self.options.debounce_s, 0, False)
        else:
            node.phase = _Phase.DONE
        return True

    @property
    def unanswered(self) -> list[str]:
        """Nodes that did not answer in `attempts` requests (asked again after a restart)."""
        return sorted(name for name, n in self._nodes.items() if n.phase is _Phase.FAILED)

    @property
    def pending(self) -> list[str]:
        """Nodes still to be asked or answering."""
        return sorted(name for name, n in self._nodes.items()
                      if n.phase in (_Phase.WAITING, _Phase.ASKING))
