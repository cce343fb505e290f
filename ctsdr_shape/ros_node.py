"""What every ctsdr node shares: typed parameter declaration, /diagnostics status, main idiom.

It lives in ctsdr_shape because every wing may import ctsdr_shape (never each other).
A node that drives hardware puts it into a safe state in `destroy_node`, which `run`
calls on every way out: normal shutdown, SIGINT/SIGTERM, a configuration error and an
unhandled exception.
"""
from __future__ import annotations

import gc
import sys
import threading
from contextlib import ExitStack
from typing import Any, Callable, Mapping

import rclpy
from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.exceptions import (InvalidParameterTypeException, InvalidParameterValueException,
                              ParameterImmutableException)
from rclpy.callback_groups import CallbackGroup
from rclpy.executors import ExternalShutdownException
from rclpy.guard_condition import GuardCondition
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile

from ctsdr_shape.health import HealthReport


def describe(description: str, *, read_only: bool = False,
             float_range: tuple[float, float] | None = None,
             int_range: tuple[int, int] | None = None) -> ParameterDescriptor:
    """A ParameterDescriptor: description (with units), read_only, optional closed range.

    A range is enforced by rclpy on every set, so a value outside it never reaches the
    node's own validation.
    """
    descriptor = ParameterDescriptor(description=description, read_only=read_only)
    if float_range is not None:
        descriptor.floating_point_range = [FloatingPointRange(
            from_value=float(float_range[0]), to_value=float(float_range[1]), step=0.0)]
    if int_range is not None:
        descriptor.integer_range = [IntegerRange(from_value=int(int_range[0]),
                                                 to_value=int(int_range[1]), step=1)]
    return descriptor


def declare(node: Node, name: str, default: Any, description: str, *, read_only: bool = False,
            float_range: tuple[float, float] | None = None,
            int_range: tuple[int, int] | None = None) -> Any:
    """Declare `name` with a typed default and its descriptor; returns the value in force."""
    descriptor = describe(description, read_only=read_only, float_range=float_range,
                          int_range=int_range)
    return node.declare_parameter(name, default, descriptor).value


def diagnostic_status(report: HealthReport, *, name: str, hardware_id: str,
                      values: Mapping[str, object] | None = None) -> DiagnosticStatus:
    """A FrameHealth report (plus the node's own `values`, same key style) as a status."""
    merged = dict(report.values)
    merged.update({k: str(v) for k, v in (values or {}).items()})
    return DiagnosticStatus(level=bytes([int(report.level)]), name=name,
                            message=report.message, hardware_id=hardware_id,
                            values=[KeyValue(key=k, value=v) for k, v in merged.items()])


PARAMETER_ERRORS = (InvalidParameterTypeException, InvalidParameterValueException,
                    ParameterImmutableException)
"""What rclpy raises while declaring a parameter whose configured value it refuses."""


def _one_line(exc: BaseException) -> str:
    """rcl's messages span lines and end in C source locations (', at /project/src/...')."""
    text = ' '.join(str(exc).split())
    return text.split(', at /', 1)[0]



class _ServedByOwnThread(CallbackGroup):
    """A callback group no executor runs: a `SubscriptionServer` serves its subscriptions."""

    def can_execute(self, entity: Any) -> bool:
        return False

    def beginning_execution(self, entity: Any) -> bool:
        return False

    def ending_execution(self, entity: Any) -> None:
        pass


class SubscriptionServer:
    """Raw subscriptions of `node`, served by one thread of their own instead of the executor.

    Why: rclpy's executor rebuilds its wait set in Python over every entity of the node
    (subscriptions, timers, the six parameter services, guard conditions) on each wake and
    wraps each callback in a task: shape_node at 460 gauges and 500 Hz used 1.5 ms of CPU
    per frame on the executor and 0.8 ms on this thread (in one process with its
    publisher; docs/benchmarks.md), and the executor's share lost frames at 1000 Hz;
    bag_recorder, with 22 subscriptions, used 43 % of a core for ~220 messages/s on the
    executor in the simulated rig (docs/bags.md). This thread waits on a wait set of just
    its subscriptions and a wake guard (as rclpy's own `wait_for_message` does), then
    takes every queued message of each ready subscription and calls its callback for each,
    in arrival order per subscription.

    `add()` may be called before or after `start()`, from any thread: the next wait
    includes the new subscription. Each subscription is a normal entity of the node (its
    topic, remapping, QoS and graph presence are the node's), in a callback group that
    executors skip, so exactly one thread takes its messages. Callbacks run on this thread:
    state they share with the node's other callbacks needs a lock. An exception from a
    callback is logged (throttled) and counted in `failures`; the thread goes on with the
    next message. Should the wait itself fail while the context is valid, the thread ends,
    says why on the log and in `error`, and the node's health goes stale. Call `stop()`
    before destroying the node. There is no remove(): destroying a subscription it serves
    (`node.destroy_subscription`) while it runs ends the thread for all of them
    (`error` = 'InvalidHandle: ...').

    `full_takes` counts takes that emptied a full keep-last history (depth messages or
    more in one go): the thread was at least depth x the message period behind, and DDS
    may have overwritten older messages before they were taken. No delay measured on the
    messages taken can show that loss, since none of them is older than the history.
    """

    WAIT_S = 0.25      # a stop() also wakes the wait at once; this bounds a missed wake

    def __init__(self, node: Node, *, name: str) -> None:
        self._node = node
        # (subscription, message type, callback, pass MessageInfo, keep-last depth or 0);
        # replaced, never mutated, so the thread reads a consistent tuple without a lock
        self._entries: tuple[tuple[Any, Any, Callable[..., None], bool, int], ...] = ()
        self._add_lock = threading.Lock()
        self._wake = GuardCondition(None, None, node.context)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self.failures = 0
        self.full_takes = 0
        self.error = ''        # why the thread ended early; '' while it serves

    def add(self, msg_type: Any, topic: str, callback: Callable[..., None], qos: QoSProfile,
            *, with_info: bool = False) -> Any:
        """Subscribe (raw=True) and serve it here: `callback(raw_bytes)`, or with
        `with_info` `callback(raw_bytes, message_info)` (rclpy's MessageInfo dict:
        `source_timestamp`, `received_timestamp`, ... in ns). Returns the subscription."""
        subscription = self._node.create_subscription(
            msg_type, topic, self._never_called, qos, raw=True,
            callback_group=_ServedByOwnThread())
        depth = qos.depth if qos.history != HistoryPolicy.KEEP_ALL else 0
        with self._add_lock:
            self._entries = (*self._entries,
                             (subscription, msg_type, callback, with_info, depth))
        if not self._stop.is_set():
            self._wake.trigger()
        return subscription

    @staticmethod
    def _never_called(_: bytes) -> None:   # executors skip the group; kept for rclpy's API
        raise AssertionError('a SubscriptionServer subscription was run by an executor')

    def start(self) -> None:
        self._thread.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        """Wake and end the thread; returns once it has finished its current message.
        A second call does nothing."""
        if self._stop.is_set():
            return
        self._stop.set()
        try:
            self._wake.trigger()
        except Exception:  # noqa: BLE001 - the context may be gone already: the wait ends
            pass
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout_s)
        self._wake.destroy()

    def _run(self) -> None:
        try:
            self._serve()
        except Exception as exc:  # noqa: BLE001 - said on the log and on /diagnostics
            self.error = f'{type(exc).__name__}: {exc}'
            self._node.get_logger().error(f'{self._thread.name} ended: {self.error}')

    def _serve(self) -> None:
        context = self._node.context
        context_handle = context.handle
        assert context_handle is not None, 'the node has a context'
        timeout_ns = int(self.WAIT_S * 1e9)
        entries: tuple = ()
        wait_set = None
        while not self._stop.is_set():
            if wait_set is None or entries is not self._entries:
                entries = self._entries
                wait_set = _rclpy.WaitSet(len(entries), 1, 0, 0, 0, 0, context_handle)
            try:
                with ExitStack() as held:
                    held.enter_context(context_handle)
                    held.enter_context(self._wake.handle)
                    for subscription, *_ in entries:
                        held.enter_context(subscription.handle)
                    wait_set.clear_entities()
                    for subscription, *_ in entries:
                        wait_set.add_subscription(subscription.handle)
                    wait_set.add_guard_condition(self._wake.handle)
                    wait_set.wait(timeout_ns)
                    ready = wait_set.get_ready_entities('subscription')
            except Exception:
                if self._stop.is_set() or not context.ok():
                    return
                raise
            for subscription, msg_type, callback, with_info, depth in entries:
                if ready and subscription.handle.pointer in ready:
                    if not self._take_all(subscription.handle, msg_type, callback, with_info,
                                          depth, context):
                        return

    def _take_all(self, handle: Any, msg_type: Any, callback: Callable[..., None],
                  with_info: bool, depth: int, context: Any) -> bool:
        """Every queued message of one subscription; False once the thread must end."""
        taken_here = 0
        while not self._stop.is_set():
            try:
                with handle:
                    taken = handle.take_message(msg_type, True)
            except Exception:
                if self._stop.is_set() or not context.ok():
                    return False
                raise
            if taken is None:
                if depth and taken_here >= depth:
                    self.full_takes += 1
                return True
            taken_here += 1
            try:
                if with_info:
                    callback(taken[0], taken[1])
                else:
                    callback(taken[0])
            except Exception as exc:  # noqa: BLE001 - one message must not end the thread
                if not context.ok():
                    return False        # a publish after shutdown began
                self.failures += 1
                self._node.get_logger().error(
                    f'{self._thread.name}: callback failed: {exc!r}',
                    throttle_duration_sec=5.0)
        return False


class SubscriptionThread(SubscriptionServer):
    """One raw subscription served by a thread of its own (`SubscriptionServer` with one
    entry): `callback(raw_bytes)` for each message, in arrival order. Call `start()` once
    the node is built and `stop()` before destroying the node."""

    def __init__(self, node: Node, msg_type: Any, topic: str,
                 callback: Callable[[bytes], None], qos: QoSProfile, *, name: str) -> None:
        super().__init__(node, name=name)
        self.subscription = self.add(msg_type, topic, callback, qos)


def run(make_node: Callable[[], Node], prog: str, errors: tuple[type[BaseException], ...],
        args: list[str] | None = None) -> int:
    """Spin the node until shutdown; returns the exit code.

    A configuration error in `errors` is printed, not raised, and exits with 1 so a
    launch file or the demo sees the node fail.

    A SIGINT/SIGTERM shuts the context down from rclpy's signal handler; when that lands
    between spin's `context.ok()` and the executor building its wait set, spin raises
    RCLError ("failed to initialize wait set: the given context is not valid",
    ros2/rclpy#398). That is still a normal shutdown (exit 0); an RCLError while the
    context is still valid is a real failure and is raised.
    """
    try:
        rclpy.init(args=args)
    except _rclpy.RCLError as exc:
        # rcl refuses the command line itself: a params file it cannot open or parse.
        print(f'{prog}: {_one_line(exc)}', file=sys.stderr)
        return 1
    node = None
    code = 0
    refused: tuple[type[BaseException], ...] = (*errors, *PARAMETER_ERRORS)
    try:
        node = make_node()
        # Everything built so far (numpy, rclpy, scipy, the node) lives as long as the
        # process: move it out of the collector's reach, so that a full (gen 2) collection
        # mid-run scans only what was made since, not the ~10^5 import-time objects
        # (docs/bringup.md, "Inter-shape gaps": full collections were 27-82 ms mid-run per node).
        gc.freeze()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except _rclpy.RCLError:
        if rclpy.ok():
            raise
    except refused as exc:
        # PARAMETER_ERRORS: a value of the wrong type or out of its declared range, from a
        # params file or -p: the user's configuration, not a bug, so one line too.
        print(f'{prog}: {_one_line(exc)}', file=sys.stderr)
        code = 1
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return code
