"""What every ctsdr node shares: typed parameter declaration, /diagnostics status, main idiom.

It lives in ctsdr_shape because every wing may import ctsdr_shape (never each other).
A node that drives hardware puts it into a safe state in `destroy_node`, which `run`
calls on every way out: normal shutdown, SIGINT/SIGTERM, a configuration error and an
unhandled exception; and, if it has one, in `on_stop_signal`, which `run` calls the moment
a SIGINT or SIGTERM arrives, before anything else.
"""
from __future__ import annotations

import gc
import math
import os
import signal
import sys
import threading
import time
from contextlib import ExitStack
from typing import Any, Callable, Iterable, Mapping, NamedTuple

import rclpy
from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.exceptions import (InvalidParameterTypeException, InvalidParameterValueException,
                              ParameterImmutableException)
from rclpy.callback_groups import CallbackGroup
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.guard_condition import GuardCondition
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile
from rclpy.signals import SignalHandlerOptions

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


class _Entry(NamedTuple):
    subscription: Any
    msg_type: Any
    callback: Callable[..., None]
    with_info: bool
    raw: bool
    depth: int          # keep-last depth, 0 for keep-all


class ServedTimer:
    """A periodic job of a `SubscriptionServer` (see `SubscriptionServer.every`)."""

    def __init__(self, server: 'SubscriptionServer', period_s: float,
                 callback: Callable[[], None]) -> None:
        self._server = server
        self.callback = callback
        self.period_s = float(period_s)
        self.due_s = time.monotonic() + self.period_s
        self.cancelled = False
        # set_period / run_soon come from other threads too, while the serving thread moves
        # due_s on: each change of due_s is under this lock, so none is lost
        self.lock = threading.Lock()

    def set_period(self, period_s: float) -> None:
        """A new period from now on (the next run is at most `period_s` away)."""
        if not (math.isfinite(period_s) and period_s > 0.0):
            raise ValueError(f'period_s = {period_s!r}: expected a finite number > 0')
        with self.lock:
            self.period_s = float(period_s)
            self.due_s = min(self.due_s, time.monotonic() + self.period_s)
        self._server.wake()

    def run_soon(self) -> None:
        """Run at the next turn of the loop instead of waiting for the period."""
        with self.lock:
            self.due_s = time.monotonic()
        self._server.wake()

    def take_due(self, now: float) -> bool:
        """True (and the next time set) if the job is due at `now` (the serving thread)."""
        with self.lock:
            if self.cancelled or now < self.due_s:
                return False
            self.due_s += self.period_s
            if self.due_s <= now:       # late by more than a period: no burst to catch up
                self.due_s = now + self.period_s
            return True

    def cancel(self) -> None:
        self.cancelled = True
        self._server.wake()


class SubscriptionServer:
    """Raw subscriptions and periodic jobs of `node`, served by one thread of their own.

    Why: rclpy's executor rebuilds its wait set in Python over every entity of the node
    (subscriptions, timers, the six parameter services, guard conditions) on each wake and
    wraps each callback in a task. On the 2-core lab-like box that is about 1 ms of CPU per
    callback: a 50 Hz timer alone costs 3 % of a core on the executor and 0.6 % here; one
    50 Hz subscription 5.2 % against 1.7 % (docs/benchmarks.md, "What a node costs at
    rest"). This thread waits on a wait set of just its subscriptions and a wake guard (as
    rclpy's own `wait_for_message` does), with a timeout until the next job is due; it then
    takes every queued message of each ready subscription and calls its callback for each,
    in the order DDS received them (across subscriptions too), and then runs the jobs that
    are due. Messages first:
    a job that checks for silence (the supervisor's interlocks) sees everything that had
    arrived when it runs, however late the thread woke.

    `add()`, `every()`, `remove()`, `park()` and `serve()` may be called before or after
    `start()`, from any thread: the next wait includes the change. Each subscription is a normal entity of the
    node (its topic, remapping, QoS and graph presence are the node's), in a callback group
    that executors skip, so exactly one thread takes its messages. Callbacks and jobs run on
    this thread: state they share with the node's other callbacks (services, parameters on
    the executor) needs a lock. An exception from a callback or job is logged (throttled)
    and counted in `failures`; the thread goes on. Should the wait itself fail while the
    context is valid, the thread ends, says why on the log and in `error`, and the node's
    health goes stale. Call `stop()` before destroying the node (a node's `destroy_node`
    should).

    `full_takes` counts takes that emptied a full keep-last history (depth messages or
    more in one go): the thread was at least depth x the message period behind, and DDS
    may have overwritten older messages before they were taken. No delay measured on the
    messages taken can show that loss, since none of them is older than the history.

    A subscription can be *parked* (`add(..., parked=True)`, `park()`): it stays a matched
    DDS reader, DDS keeps its keep-last history, but it is in no wait set, so Python never
    wakes for it (a parked 50 Hz JointState cost 0.55 % of a core on the lab-like box,
    served here 1.3-1.7 %). `serve()` puts it back; its next take gets the history DDS
    kept meanwhile, oldest first, and is not counted in `full_takes` (a full history is
    expected after a park, not a sign of a thread behind).
    """

    WAIT_S = 0.25      # a stop() also wakes the wait at once; this bounds a missed wake

    def __init__(self, node: Node, *, name: str) -> None:
        self._node = node
        # replaced, never mutated, so the thread reads a consistent tuple without a lock
        self._entries: tuple[_Entry, ...] = ()
        self._parked: tuple[_Entry, ...] = ()
        # served again after a park: their first take may empty a full history on purpose
        self._unparked: set[Any] = set()
        self._timers: tuple[ServedTimer, ...] = ()
        self._add_lock = threading.Lock()
        self._wake = GuardCondition(None, None, node.context)
        self._stop = threading.Event()
        self._turn = 0                          # loop turns done (flush waits on them)
        self._turns = threading.Condition()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self.name = name
        self.failures = 0
        self.full_takes = 0
        self.error = ''        # why the thread ended early; '' while it serves

    def add(self, msg_type: Any, topic: str, callback: Callable[..., None], qos: QoSProfile,
            *, with_info: bool = False, raw: bool = True, parked: bool = False) -> Any:
        """Subscribe and serve it here: `callback(message)`, or with `with_info`
        `callback(message, message_info)` (rclpy's MessageInfo dict: `source_timestamp`,
        `received_timestamp`, ... in ns). The message is its CDR bytes (raw, the default)
        or, with `raw=False`, the deserialized message. With `parked` it starts parked
        (see the class). Returns the subscription."""
        subscription = self._node.create_subscription(
            msg_type, topic, self._never_called, qos, raw=True,
            callback_group=_ServedByOwnThread())
        depth = qos.depth if qos.history != HistoryPolicy.KEEP_ALL else 0
        entry = _Entry(subscription, msg_type, callback, with_info, raw, depth)
        with self._add_lock:
            if parked:
                self._parked = (*self._parked, entry)
            else:
                self._entries = (*self._entries, entry)
        self.wake()
        return subscription

    def remove(self, subscription: Any) -> None:
        """Stop serving `subscription` and destroy it (after the thread let go of it)."""
        with self._add_lock:
            self._entries = tuple(e for e in self._entries if e.subscription is not subscription)
            self._parked = tuple(e for e in self._parked if e.subscription is not subscription)
            self._unparked.discard(subscription)
        self.wake()
        # rclpy defers the destruction of a handle the thread still holds until it lets go
        self._node.destroy_subscription(subscription)

    def park(self, subscriptions: Iterable[Any]) -> None:
        """Take these out of the wait set; DDS goes on keeping their history."""
        chosen = set(subscriptions)
        with self._add_lock:
            moving = tuple(e for e in self._entries if e.subscription in chosen)
            self._entries = tuple(e for e in self._entries if e.subscription not in chosen)
            self._parked = (*self._parked, *moving)
            self._unparked -= chosen
        self.wake()

    def serve(self, subscriptions: Iterable[Any]) -> None:
        """Put parked subscriptions back into the wait set (one wake for all of them)."""
        chosen = set(subscriptions)
        with self._add_lock:
            moving = tuple(e for e in self._parked if e.subscription in chosen)
            self._parked = tuple(e for e in self._parked if e.subscription not in chosen)
            self._entries = (*self._entries, *moving)
            self._unparked |= {e.subscription for e in moving}
        self.wake()

    def is_parked(self, subscription: Any) -> bool:
        return any(e.subscription is subscription for e in self._parked)

    def every(self, period_s: float, callback: Callable[[], None]) -> ServedTimer:
        """Run `callback()` on this thread every `period_s` seconds (monotonic clock). A job
        that is late by more than a period runs once, then keeps the period from then on."""
        if not (math.isfinite(period_s) and period_s > 0.0):
            raise ValueError(f'period_s = {period_s!r}: expected a finite number > 0')
        timer = ServedTimer(self, period_s, callback)
        with self._add_lock:
            self._timers = (*self._timers, timer)
        self.wake()
        return timer

    @staticmethod
    def _never_called(_: bytes) -> None:   # executors skip the group; kept for rclpy's API
        raise AssertionError('a SubscriptionServer subscription was run by an executor')

    def flush(self, timeout_s: float = 2.0) -> bool:
        """Return once the thread has served everything that arrived before the call (a
        turn of its loop that began after it); False on timeout or if it is not running.
        For a `~/stop` that must not leave received messages behind."""
        if not self._thread.is_alive() or threading.current_thread() is self._thread:
            return False
        deadline = time.monotonic() + timeout_s
        with self._turns:
            # two turns: the one under way may have taken its messages before the call
            first = self._turn
            for target in (first + 1, first + 2):
                self.wake()
                while self._turn < target and not self._stop.is_set():
                    left = deadline - time.monotonic()
                    if left <= 0.0:
                        return False
                    self._turns.wait(left)
            return not self._stop.is_set()

    def wake(self) -> None:
        if not self._stop.is_set():
            try:
                self._wake.trigger()
            except Exception:  # noqa: BLE001 - the context may be gone: the wait ends anyway
                pass

    def start(self) -> None:
        self._thread.start()

    @property
    def running(self) -> bool:
        return self._thread.is_alive()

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
            self._node.get_logger().error(f'{self.name} ended: {self.error}')

    def _serve(self) -> None:
        context = self._node.context
        context_handle = context.handle
        assert context_handle is not None, 'the node has a context'
        entries: tuple[_Entry, ...] = ()
        handles: list[Any] = []
        wait_set = None
        # The handles are held (entered) as long as the wait set names them, not entered and
        # left around every wait: with 22 subscriptions that bookkeeping was most of the
        # recorder's idle cost. rclpy defers destroying a held handle until it is let go.
        held = ExitStack()
        try:
            while not self._stop.is_set():
                if wait_set is None or entries is not self._entries:
                    entries = self._entries
                    holding = ExitStack()
                    holding.enter_context(context_handle)
                    holding.enter_context(self._wake.handle)
                    handles = [e.subscription.handle for e in entries]
                    for handle in handles:
                        holding.enter_context(handle)
                    held.close()        # let go of the previous set (a removed subscription)
                    held = holding
                    wait_set = _rclpy.WaitSet(len(entries), 1, 0, 0, 0, 0, context_handle)
                try:
                    wait_set.clear_entities()
                    for handle in handles:
                        wait_set.add_subscription(handle)
                    wait_set.add_guard_condition(self._wake.handle)
                    wait_set.wait(self._timeout_ns())
                    ready = wait_set.get_ready_entities('subscription')
                except Exception:
                    if self._stop.is_set() or not context.ok():
                        return
                    raise
                if ready:
                    due = [(entry, handle) for entry, handle in zip(entries, handles)
                           if handle.pointer in ready]
                    if not (self._take_all(*due[0], context) if len(due) == 1
                            else self._take_in_arrival_order(due, context)):
                        return
                if not self._run_due_timers(context):
                    return
                with self._turns:
                    self._turn += 1
                    self._turns.notify_all()
        finally:
            held.close()
            with self._turns:
                self._turns.notify_all()

    def _timeout_ns(self) -> int:
        timeout_s = self.WAIT_S
        if self._timers:
            now = time.monotonic()
            for timer in self._timers:
                if not timer.cancelled:
                    timeout_s = min(timeout_s, timer.due_s - now)
        return max(0, int(timeout_s * 1e9))

    def _run_due_timers(self, context: Any) -> bool:
        if not self._timers:
            return True
        if any(t.cancelled for t in self._timers):
            with self._add_lock:
                self._timers = tuple(t for t in self._timers if not t.cancelled)
        for timer in self._timers:
            if not timer.take_due(time.monotonic()):
                continue
            if not self._call(timer.callback, (), context):
                return False
        return True

    def _call(self, callback: Callable[..., None], args: tuple, context: Any) -> bool:
        """One callback; False once the thread must end (the context is shutting down)."""
        try:
            callback(*args)
        except Exception as exc:  # noqa: BLE001 - one message or job must not end the thread
            if not context.ok():
                return False        # a publish after shutdown began
            self.failures += 1
            self._node.get_logger().error(
                f'{self.name}: callback failed: {exc!r}', throttle_duration_sec=5.0)
        return True

    def _take_in_arrival_order(self, due: list[tuple[_Entry, Any]], context: Any) -> bool:
        """Several subscriptions ready at once: every queued message of each, then the
        callbacks in the order DDS received them (shape_node places a strain frame at the
        joint state that had arrived before it, as ctsdr reprocess does from the bag)."""
        batch: list[tuple[int, int, _Entry, tuple]] = []
        for entry, handle in due:
            taken_here = 0
            while not self._stop.is_set():
                try:
                    taken = handle.take_message(entry.msg_type, entry.raw)
                except Exception:
                    if self._stop.is_set() or not context.ok():
                        return False
                    raise
                if taken is None:
                    break
                taken_here += 1
                batch.append((taken[1].get('received_timestamp', 0), len(batch), entry, taken))
            if self._unparked and entry.subscription in self._unparked:
                self._unparked.discard(entry.subscription)   # the history of its park
            elif entry.depth and taken_here >= entry.depth:
                self.full_takes += 1
        batch.sort(key=lambda item: (item[0], item[1]))
        for _, _, entry, taken in batch:
            if self._stop.is_set():
                return False
            if not self._call(entry.callback, taken if entry.with_info else (taken[0],), context):
                return False
        return not self._stop.is_set()

    def _take_all(self, entry: _Entry, handle: Any, context: Any) -> bool:
        """Every queued message of one subscription; False once the thread must end."""
        taken_here = 0
        msg_type, raw, with_info = entry.msg_type, entry.raw, entry.with_info
        while not self._stop.is_set():
            try:
                taken = handle.take_message(msg_type, raw)
            except Exception:
                if self._stop.is_set() or not context.ok():
                    return False
                raise
            if taken is None:
                if self._unparked and entry.subscription in self._unparked:
                    self._unparked.discard(entry.subscription)   # the history of its park
                elif entry.depth and taken_here >= entry.depth:
                    self.full_takes += 1
                return True
            taken_here += 1
            if not self._call(entry.callback, taken if with_info else (taken[0],), context):
                return False
        return False


class SubscriptionThread(SubscriptionServer):
    """One raw subscription served by a thread of its own (`SubscriptionServer` with one
    entry): `callback(raw_bytes)` for each message, in arrival order. Call `start()` once
    the node is built and `stop()` before destroying the node."""

    def __init__(self, node: Node, msg_type: Any, topic: str,
                 callback: Callable[[bytes], None], qos: QoSProfile, *, name: str) -> None:
        super().__init__(node, name=name)
        self.subscription = self.add(msg_type, topic, callback, qos)


class Throttle:
    """Says when a throttled message is due, cheaply (ROS-free).

    rclpy's `throttle_duration_sec` finds its caller in the Python stack on every call, due
    or not: on a 31.25 Hz path that refuses every frame (shape_node before homing) that was
    a fifth of the node's CPU. `Throttle(5.0).due()` is True at most once per period.
    """

    def __init__(self, period_s: float, clock: Callable[[], float] = time.monotonic) -> None:
        self.period_s = float(period_s)
        self._clock = clock
        self._last: dict[str, float] = {}

    def due(self, key: str = '') -> bool:
        now = self._clock()
        last = self._last.get(key)
        if last is not None and now - last < self.period_s:
            return False
        self._last[key] = now
        return True


STOP_SIGNALS = frozenset({signal.SIGINT, signal.SIGTERM})


class StopSignals:
    """SIGINT and SIGTERM served by a thread of their own, not by rclpy's handler.

    `install()` (main thread) gives both signals a Python handler that does nothing and
    sets the interpreter's wakeup fd: whichever thread the kernel hands a signal to, its C
    handler writes the signal's number to that pipe, and this thread, blocked reading it,
    acts at once, whatever the main thread is doing. On the first signal it calls
    `on_signal` (a hardware node's safe stop: before anything else), then `stop` (`run`'s:
    the spin loop ends; the main thread destroys the node and shuts the context down). A
    second signal while the node cleans up is said on stderr and changes nothing, so a
    parent that signals twice (ros2 launch, systemd) cannot cut a safe stop short. Both are
    taken even where the parent left SIGINT ignored: a node is stopped by SIGINT under
    launch.

    Why not rclpy's handler: under load, drive_node (rclpy 7.1.6) now and then went on
    spinning after a SIGTERM for 10 s and more, its context never shut down.
    """

    def __init__(self, prog: str) -> None:
        self.prog = prog
        self.received: list[int] = []
        self.failed = False         # on_signal raised (run() then exits 1)
        self._on_signal: Callable[[], None] | None = None
        self._stop: Callable[[], None] = lambda: None
        self._thread: threading.Thread | None = None
        self._pipe: tuple[int, int] | None = None
        self._previous: dict[int, Any] = {}
        self._previous_fd = -1

    def install(self) -> None:
        read_fd, write_fd = os.pipe()
        os.set_blocking(write_fd, False)
        self._pipe = (read_fd, write_fd)
        for signum in STOP_SIGNALS:
            self._previous[signum] = signal.signal(signum, self._noted)
        self._previous_fd = signal.set_wakeup_fd(write_fd, warn_on_full_buffer=False)

    @staticmethod
    def _noted(_signum: int, _frame: Any) -> None:
        """The main thread's part: nothing (the signal thread has it from the pipe)."""

    def start(self, on_signal: Callable[[], None] | None, stop: Callable[[], None]) -> None:
        self._on_signal, self._stop = on_signal, stop
        self._thread = threading.Thread(target=self._serve, name=f'{self.prog}-signals',
                                        daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        assert self._pipe is not None
        while True:
            try:
                data = os.read(self._pipe[0], 64)
            except OSError:
                return
            for signum in data:
                if signum == 0:
                    return          # close()'s byte
                if signum in STOP_SIGNALS:
                    self._act(signum)

    def _act(self, signum: int) -> None:
        self.received.append(signum)
        name = signal.Signals(signum).name
        if len(self.received) > 1:
            print(f'{self.prog}: {name} again: still stopping', file=sys.stderr, flush=True)
            return
        try:
            if self._on_signal is not None:
                self._on_signal()
        except Exception as exc:  # noqa: BLE001 - the spin loop must still end
            self.failed = True
            print(f'{self.prog}: stop on {name} failed: {exc!r}', file=sys.stderr, flush=True)
        finally:
            self._stop()

    def close(self) -> None:
        """End the thread and give the signals back (a process that goes on, as a test does)."""
        if self._pipe is None:
            return
        read_fd, write_fd = self._pipe
        if threading.current_thread() is threading.main_thread():
            signal.set_wakeup_fd(self._previous_fd)
            for signum, previous in self._previous.items():
                signal.signal(signum, previous if previous is not None else signal.SIG_DFL)
        if self._thread is not None and self._thread is not threading.current_thread():
            try:
                os.write(write_fd, bytes([0]))
            except OSError:
                pass
            self._thread.join(2.0)
        os.close(write_fd)
        if self._thread is None or not self._thread.is_alive():
            os.close(read_fd)
        self._pipe = None


def run(make_node: Callable[[], Node], prog: str, errors: tuple[type[BaseException], ...],
        args: list[str] | None = None) -> int:
    """Spin the node until shutdown; returns the exit code.

    A configuration error in `errors` is printed, not raised, and exits with 1 so a
    launch file or the demo sees the node fail.

    SIGINT/SIGTERM are taken by `StopSignals`: the node's `on_stop_signal()` (if it has
    one) at once, then the spin loop is told to end and woken; `destroy_node` and the
    context's shutdown follow on the main thread (exit 0). The context is shut down only
    there, after spin, so no executor ever builds a wait set on a dead context (the race of
    ros2/rclpy#398 with rclpy's own handler); an RCLError while the context is still valid is
    a real failure and is raised.
    """
    signals = StopSignals(prog)
    signals.install()
    try:
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    except _rclpy.RCLError as exc:
        # rcl refuses the command line itself: a params file it cannot open or parse.
        print(f'{prog}: {_one_line(exc)}', file=sys.stderr)
        signals.close()
        return 1
    node = None
    code = 0
    refused: tuple[type[BaseException], ...] = (*errors, *PARAMETER_ERRORS)
    executor = SingleThreadedExecutor()
    stopping = threading.Event()
    wake: list[Any] = []

    def stop_spinning() -> None:
        # a guard condition of the node: its (empty) callback is work, so spin_once returns
        # (the executor's own wake() only rebuilds the wait set and waits on)
        stopping.set()
        for guard in wake:
            try:
                guard.trigger()
            except Exception:  # noqa: BLE001 - destroyed with the node: spin has ended
                pass

    try:
        node = make_node()
        wake.append(node.create_guard_condition(lambda: None))
        executor.add_node(node)
        signals.start(getattr(node, 'on_stop_signal', None), stop_spinning)
        # Everything built so far (numpy, rclpy, scipy, the node) lives as long as the
        # process: move it out of the collector's reach, so that a full (gen 2) collection
        # mid-run scans only what was made since, not the ~10^5 import-time objects
        # (docs/bringup.md, "Inter-shape gaps": full collections were 27-82 ms mid-run per node).
        gc.freeze()
        while not stopping.is_set() and rclpy.ok():
            executor.spin_once()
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
        try:
            if node is not None:
                node.destroy_node()         # first: a hardware node's safe stop
            executor.shutdown()
            rclpy.try_shutdown()
        finally:
            signals.close()
    if signals.failed:
        code = code or 1
    return code
