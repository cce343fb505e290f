"""The drive's ROS-free core: the link's state machine, the stop sequence, health.

`DriveController` owns one `link.DriveLink` at a time and the supervisor thread that
connects, sends heartbeats and reconnects. Explicit states (`DriveState`): DISCONNECTED ->
CONNECTED -> (link lost) FAULT -> reconnect -> CONNECTED; SHUTDOWN at the end. After a
reconnect nothing is resent: the device boots locked and the controller waits to be told.
Every way of stopping goes through `stop_drill_and_stage` (drill first). Samples
(`JointSample`) are produced only from fresh device status while the link is up, and carry
no insertion position until the device is homed or zeroed. `drive_health` says what a user
should know about it in one level (the shared `ctsdr_shape.health.Level`) and one line;
`DriveController.diagnostic_values` gives the link and device figures in the shared
/diagnostics key style (`ctsdr_shape.health.KEY_PATTERN`).

Commands are converted and checked by `commands` (SI <-> steps) before anything is sent.
Nothing here imports rclpy: `drive_node` wires this to topics, services and /diagnostics,
and tests drive it directly against sim_stage over a real pty.
"""
from __future__ import annotations

import enum
import math
import threading
import time
from dataclasses import dataclass
from typing import Callable, NamedTuple

from ctsdr_drive import protocol as P
from ctsdr_drive.commands import (RPM_PER_RAD_S, MotionSettings, drill_args, homing_speed_sps, is_homed,
                                  limits_to_steps, speed_args, steps_per_m, target_steps)
from ctsdr_drive.link import DriveLink
from ctsdr_drive.protocol import DriveError
from ctsdr_shape.health import Level, summarize_ms

REJECTION_WARN_S = 10.0
"""A refused command keeps /diagnostics at WARN this long (then it ages out)."""


class DriveState(enum.Enum):
    DISCONNECTED = 'DISCONNECTED'
    CONNECTED = 'CONNECTED'
    FAULT = 'FAULT'
    SHUTDOWN = 'SHUTDOWN'


# --- settings --------------------------------------------------------------------------------------

def check_link_timing(heartbeat_period_s: float, reply_timeout_s: float, watchdog_ms: int) -> None:
    """Refuse a configuration in which one lost frame would trip the device watchdog.

    A heartbeat whose frame is lost is sent again after `reply_timeout_s`, so the device
    hears the host at most `heartbeat_period_s + reply_timeout_s` apart. If that is not
    below the watchdog time, one lost frame mid-move aborts the trial (safely, but for
    no reason).
    """
    if not P.WATCHDOG_MIN_MS <= watchdog_ms <= P.WATCHDOG_MAX_MS:
        raise DriveError(f'watchdog_ms = {watchdog_ms}: expected {P.WATCHDOG_MIN_MS}..'
                         f'{P.WATCHDOG_MAX_MS} (the device refuses other values)')
    gap_s = heartbeat_period_s + reply_timeout_s
    if gap_s >= watchdog_ms / 1000.0:
        raise DriveError(
            f'heartbeat_period_s {heartbeat_period_s} + reply_timeout_s {reply_timeout_s} = '
            f'{gap_s:.3f} s must be below watchdog_ms {watchdog_ms} ms: a '
            'single lost frame would otherwise trip the device watchdog mid-move')


@dataclass(frozen=True)
class LinkSettings:
    """How to talk to the device; fixed for the controller's life (read-only parameters)."""

    port: str
    baud: int = P.BAUD_RATE
    reply_timeout_s: float = 0.1
    retries: int = 3
    heartbeat_period_s: float = 0.1
    watchdog_ms: int = P.WATCHDOG_DEFAULT_MS
    reconnect_period_s: float = 1.0
    lock_joystick: bool = True

    def __post_init__(self) -> None:
        check_link_timing(self.heartbeat_period_s, self.reply_timeout_s, self.watchdog_ms)


# --- stopping ----------------------------------------------------------------------------------------

def stop_drill_and_stage(link: DriveLink) -> None:
    """The one stop sequence: drill off first, then the stage; the e-stop byte if either fails.

    Drill first because a spinning drill keeps cutting while the stage decelerates, and
    DSTOP is instant where STOP is a ramp. If a frame is not confirmed (or a second
    Ctrl-C interrupts) the e-stop byte goes out before the error is passed on.
    """
    try:
        link.command('DSTOP')
        link.command('STOP')
    except (DriveError, KeyboardInterrupt):
        try:
            link.send_oob(P.OOB_ESTOP)
        except DriveError:
            pass                # link gone: the device watchdog stops it
        raise


# --- samples and health --------------------------------------------------------------------------------

class JointSample(NamedTuple):
    """One device status in SI units, as the node publishes it."""

    t_mono: float
    insertion_m: float | None       # None until homed or zeroed: position unknown
    insertion_mps: float
    drill_angle_rad: float          # accumulated angle of a continuous joint
    drill_rad_s: float
    status: P.Status
    device_changed: bool            # state or alarm differs from the previous status


class Health(NamedTuple):
    level: Level
    message: str


def drive_health(state: DriveState, status: P.Status | None, *, status_age_s: float,
                 connected_s: float, stale_after_s: float, last_error: str,
                 rate_hz: float | None = None, expected_rate_hz: float | None = None,
                 last_rejection: str = '', rejection_age_s: float = math.inf) -> Health:
    """What /diagnostics says: a driver that publishes nothing useful is never OK.

    ERROR: link down, no fresh device status, e-stop latched, an alarm other than
    NOT_HOMED. WARN: not homed (no insertion position is published), status only just
    expected, joint_states below half the expected rate, a command refused recently.
    """
    if state is not DriveState.CONNECTED:
        return Health(Level.ERROR, f'{state.value}: {last_error}')
    if status is None:
        if connected_s <= stale_after_s:
            return Health(Level.WARN, 'connected, no device status yet')
        return Health(Level.ERROR, f'connected {connected_s:.1f} s, no device status')
    if status_age_s > stale_after_s:
        return Health(Level.ERROR, f'no fresh device status for {status_age_s:.1f} s')
    if status.state is P.State.ESTOP:
        return Health(Level.ERROR, 'e-stop latched (~/reset)')
    if status.state is P.State.ALARM and status.alarm is not P.Alarm.NOT_HOMED:
        return Health(Level.ERROR, f'device ALARM {status.alarm.name}')
    if not is_homed(status):
        return Health(Level.WARN, f'not homed: position unknown ({status.state.name}; '
                                        '~/home or ~/zero)')
    if rate_hz is not None and expected_rate_hz and rate_hz < 0.5 * expected_rate_hz:
        return Health(Level.WARN, f'joint_states at {rate_hz:.1f} Hz, expected '
                                        f'{expected_rate_hz:.1f} Hz')
    if rejection_age_s <= REJECTION_WARN_S:
        return Health(Level.WARN, f'{status.state.name}; command refused '
                                        f'{rejection_age_s:.0f} s ago: {last_rejection}')
    return Health(Level.OK, status.state.name)


# --- the controller ------------------------------------------------------------------------------------

LogFn = Callable[[str, str], None]      # (level 'info' | 'warning' | 'error', text)


class DriveController:
    """One device: connect, heartbeat, reconnect; validated commands in SI units.

    Callbacks run on the supervisor thread (`on_state`) or the link's reader thread
    (`on_sample`, `on_raw`); an exception in a reader callback makes the supervisor stop
    the drill and the stage and report FAULT (the controller no longer tracks the device).
    """

    def __init__(self, link_settings: LinkSettings, motion: MotionSettings | None = None, *,
                 on_state: Callable[[DriveState, str], None] | None = None,
                 on_sample: Callable[[JointSample], None] | None = None,
                 on_raw: Callable[[bytes, float], None] | None = None,
                 on_log: LogFn | None = None) -> None:
        self.settings = link_settings
        self._motion = motion if motion is not None else MotionSettings()
        self._on_state = on_state
        self._on_sample = on_sample
        self._on_raw = on_raw
        self._log: LogFn = on_log if on_log is not None else (lambda _level, _text: None)
        self._state = DriveState.DISCONNECTED
        self._lock = threading.Lock()       # state, device status and the drill angle
        self.last_error = ''
        self.last_rejection = ''
        self.last_rejection_t = -math.inf
        self.rejected = 0
        self.connects = 0
        self.samples = 0
        self.connected_t = math.nan
        self._drill_angle = 0.0
        self._last_status_t = math.nan
        self.device_status: P.Status | None = None
        self.banner: P.Banner | None = None
        self._stop_event = threading.Event()
        self._stopping = False                  # safe_stop() began: no more commands
        self._command_lock = threading.Lock()   # a command's check and send, as one
        self.link: DriveLink | None = None
        self._supervisor: threading.Thread | None = None

    # --- lifecycle -----------------------------------------------------------------------------
    def start(self) -> None:
        """Start the supervisor thread (connects in the background, never blocks the caller)."""
        self._supervisor = threading.Thread(target=self._supervise, name='drive_supervisor', daemon=True)
        self._supervisor.start()

    def safe_stop(self) -> None:
        """Drill off and stage stopped before anything else; e-stop byte if the frames fail.

        Safe to call from any thread while commands come from others (a signal's stop runs
        beside the executor): from here on no command is sent, and one that was already on
        its way when the stop went out is followed by a second stop sequence."""
        self._stopping = True           # latched: `_command` refuses from here on
        self._stop_event.set()
        link = self.link
        if link is None or not link.is_open:
            return
        try:
            # A command holds the lock from its check to its answer (a few ms): with the lock,
            # none can follow the stop; without it within 20 ms, the stop goes out at once
            # and again once that command has gone.
            free = self._command_lock.acquire(timeout=0.02)
            try:
                stop_drill_and_stage(link)
            finally:
                if free:
                    self._command_lock.release()
            if not free:
                with self._command_lock:
                    stop_drill_and_stage(link)
        except DriveError:
            pass                # the e-stop byte went out (or the link is gone: watchdog)
        self._set_state(DriveState.SHUTDOWN)

    def close(self) -> None:
        self._stop_event.set()
        if self._supervisor is not None:
            self._supervisor.join(timeout=3.0)
        if self.link is not None:
            self.link.close()
            self.link = None

    # --- state ---------------------------------------------------------------------------------
    @property
    def state(self) -> DriveState:
        return self._state

    @property
    def motion(self) -> MotionSettings:
        return self._motion

    @motion.setter
    def motion(self, motion: MotionSettings) -> None:
        self._motion = motion

    @property
    def steps_per_m(self) -> float:
        return steps_per_m(self.banner)

    @property
    def last_status_t(self) -> float:
        return self._last_status_t

    def _set_state(self, state: DriveState, reason: str = '') -> None:
        with self._lock:
            if state is not DriveState.CONNECTED:
                self.device_status = None      # whatever it said is no longer known to hold
            if state is self._state:
                return
            self._state = state
            if state is DriveState.CONNECTED:
                self.connected_t = time.monotonic()
        if reason:
            self.last_error = reason
        self._log('error' if state is DriveState.FAULT else 'info',
                  f'{state.value}{": " + reason if reason else ""}')
        if self._on_state is not None:
            self._on_state(state, reason)

    def _on_lost(self, reason: str) -> None:
        self._set_state(DriveState.FAULT, f'link lost: {reason}')

    def health(self, *, stale_after_s: float, rate_hz: float | None = None,
               expected_rate_hz: float | None = None, now: float | None = None) -> Health:
        now = time.monotonic() if now is None else now
        with self._lock:
            state, status, status_t = self._state, self.device_status, self._last_status_t
        return drive_health(
            state, status, status_age_s=now - status_t if math.isfinite(status_t) else math.inf,
            connected_s=now - self.connected_t if math.isfinite(self.connected_t) else 0.0,
            stale_after_s=stale_after_s, last_error=self.last_error, rate_hz=rate_hz,
            expected_rate_hz=expected_rate_hz, last_rejection=self.last_rejection,
            rejection_age_s=now - self.last_rejection_t)

    def diagnostic_values(self) -> dict[str, str]:
        """Link and device figures for /diagnostics, in the shared key style.

        The position is `unknown` until the device is homed or zeroed, as in joint_states.
        """
        with self._lock:
            state, status = self._state, self.device_status
        values = {
            'node state': state.value,
            'connects': str(self.connects),
            'commands refused': str(self.rejected),
            'last command refusal': self.last_rejection or 'none',
            'last error': self.last_error or 'none',
        }
        if status is not None:
            homed = is_homed(status)
            values.update({
                'device state': status.state.name,
                'alarm': status.alarm.name,
                'homed': str(homed).lower(),
                'position [m]': (f'{status.position_steps / self.steps_per_m:.6f}' if homed
                                 else 'unknown'),
                'drill speed [rpm]': str(status.rpm),
            })
        link = self.link
        if link is not None:
            s = link.stats
            values.update({'frames sent': str(s.frames_sent), 'retries': str(s.retries),
                           'bad lines': str(s.bad_lines),
                           'resends requested': str(s.resends_requested)})
            round_trip = summarize_ms(list(s.round_trip_s))     # the reader thread appends
            if round_trip.count:
                values['round trip median [ms]'] = f'{round_trip.median_ms:.3f}'
                values['round trip p95 [ms]'] = f'{round_trip.p95_ms:.3f}'
                values['round trip max [ms]'] = f'{round_trip.max_ms:.3f}'
        return values

    # --- supervisor thread: connect, heartbeat, reconnect ---------------------------------------------
    def _connect(self) -> None:
        s = self.settings
        link = DriveLink(s.port, baud=s.baud, reply_timeout_s=s.reply_timeout_s, retries=s.retries,
                         on_status=self._handle_status, on_event=self._handle_event,
                         on_lost=self._on_lost, on_raw=self._on_raw)
        link.open()
        try:
            self.banner = link.handshake()
            # Safe state before anything else: after a lost link the host has lost track of
            # what the device did meanwhile (the handshake itself fed its watchdog).
            stop_drill_and_stage(link)
            link.command('WDT', s.watchdog_ms)
            link.command('JOYLOCK', int(s.lock_joystick))
            motion = self._motion
            try:
                link.command('LIM', *limits_to_steps(motion.soft_limit_min_m, motion.soft_limit_max_m,
                                                     self.steps_per_m))
            except DriveError as exc:       # busy (the joystick moves it) or out of travel
                self._log('warning', f'soft limits not sent: {exc}')
        except DriveError:
            link.close()
            raise
        if self._stop_event.is_set():
            # close() gave up waiting for this connect: nobody would heartbeat or close it
            link.close()
            return
        self.link = link
        self.connects += 1
        self._set_state(DriveState.CONNECTED)

    def _supervise(self) -> None:
        period = self.settings.heartbeat_period_s
        while not self._stop_event.is_set():
            try:
                self._supervise_once(period)
            except Exception as exc:  # noqa: BLE001 - a bug here must not leave the rig running
                self._log('error', f'drive supervisor failed: {exc!r}; stopping drill and stage')
                self._emergency_stop()
                self._set_state(DriveState.FAULT, f'internal error: {exc!r}')
                self._stop_event.wait(self.settings.reconnect_period_s)

    def _emergency_stop(self) -> None:
        link = self.link
        if link is None:
            return
        try:
            link.send_oob(P.OOB_ESTOP)
        except DriveError:
            pass                # link gone: the device watchdog stops it
        link.close()
        self.link = None

    def _supervise_once(self, period: float) -> None:
        """One round: (re)connect, or one heartbeat."""
        link = self.link
        if link is None or link.lost_reason is not None:
            if link is not None:
                link.close()
                self.link = None
            try:
                self._connect()
                return
            except DriveError as exc:
                if self._state is DriveState.CONNECTED or self.connects > 0:
                    self._set_state(DriveState.FAULT, str(exc))
                self.last_error = str(exc)
                self._stop_event.wait(self.settings.reconnect_period_s)
                return
        if link.stats.callback_errors:
            # A bug in a callback on the reader thread: the controller no longer tracks the
            # device although the link is up and the heartbeats would keep it going.
            raise RuntimeError(f'callback failed on the link reader: {link.stats.last_callback_error}')
        try:
            link.command('HB')
        except DriveError as exc:
            self.last_error = str(exc)
        self._stop_event.wait(period)

    # --- device -> host --------------------------------------------------------------------------
    def request_status(self) -> None:
        """Ask for one status line (out of band); the answer arrives as a JointSample."""
        link = self.link
        if self._state is not DriveState.CONNECTED or link is None or not link.is_open:
            return
        try:
            link.send_oob(P.OOB_STATUS)
        except DriveError:
            pass            # the supervisor notices and reconnects

    def _handle_status(self, status: P.Status, t_mono: float) -> None:
        with self._lock:      # a FAULT set by another thread wins over this line
            if self._state is not DriveState.CONNECTED:
                return          # no stale or half-synchronised positions
            prev = self.device_status
            self.device_status = status
            dt = t_mono - self._last_status_t if math.isfinite(self._last_status_t) else 0.0
            self._last_status_t = t_mono
            drill_rad_s = status.rpm / RPM_PER_RAD_S
            self._drill_angle += drill_rad_s * min(dt, 0.5)
            angle = self._drill_angle
        spm = self.steps_per_m
        changed = prev is not None and (prev.state, prev.alarm) != (status.state, status.alarm)
        sample = JointSample(t_mono, status.position_steps / spm if is_homed(status) else None,
                             status.speed_sps / spm, angle, drill_rad_s, status, changed)
        self.samples += 1
        if changed:
            self._log('info', f'device {status.state.name} alarm {status.alarm.name}')
        if self._on_sample is not None:
            self._on_sample(sample)

    def _handle_event(self, item: P.DeviceLine) -> None:
        if isinstance(item, P.Done) and item.code is not P.ErrorCode.OK:
            self._log('warning', f'motion {item.seq} ended: {item.code.name}')
        elif isinstance(item, P.AlarmRaised):
            self.last_error = f'device alarm {item.alarm.name}'
            self._log('error', self.last_error)

    # --- host -> device (validated first; the firmware checks again) ------------------------------------
    def _require_link(self, name: str) -> DriveLink:
        link = self.link
        if self._state is not DriveState.CONNECTED or link is None:
            raise DriveError(f'{name} refused: node is {self._state.value} ({self.last_error})')
        return link

    def _command(self, name: str, *args: int) -> None:
        with self._command_lock:
            if self._stopping:
                raise DriveError(f'{name} refused: the node is stopping')
            self._require_link(name).command(name, *args)

    def record_rejection(self, what: str, exc: Exception) -> str:
        """Count a refused command; returns the line to log. It shows on health for a while."""
        self.rejected += 1
        self.last_error = self.last_rejection = f'{what}: {exc}'
        self.last_rejection_t = time.monotonic()
        return self.last_error

    def set_soft_limits(self, lo_m: float, hi_m: float) -> None:
        """Check new soft limits and, while connected, give them to the device (it checks too)."""
        if lo_m > hi_m:
            raise DriveError(f'soft_limit_min_m {lo_m} > soft_limit_max_m {hi_m}')
        link = self.link
        if link is not None and self._state is DriveState.CONNECTED:
            try:
                link.command('LIM', *limits_to_steps(lo_m, hi_m, self.steps_per_m))
            except DriveError as exc:
                raise DriveError(f'device refused the limits: {exc}') from None

    def move_to(self, target_m: float, speed_mps: float | None = None) -> None:
        steps = target_steps(target_m, self._motion, self.steps_per_m)
        self._command('MOVA', steps, *speed_args(speed_mps, self._motion, self.steps_per_m))

    def move_by(self, delta_m: float, speed_mps: float | None = None) -> None:
        status = self.device_status
        if status is None:
            raise DriveError('no device status yet: position unknown')
        spm = self.steps_per_m
        delta = round(delta_m * spm) if math.isfinite(delta_m) else 0
        target_steps((status.position_steps + delta) / spm, self._motion, spm)
        self._command('MOVR', delta, *speed_args(speed_mps, self._motion, spm))

    def step(self, forward: bool) -> None:
        """One `step_m` forward (insertion) or backward at the default speed."""
        self.move_by(self._motion.step_m if forward else -self._motion.step_m)

    def set_drill(self, speed_rad_s: float) -> None:
        self._command('DRILL', *drill_args(speed_rad_s, self._motion))

    def drill(self, on: bool) -> float:
        """Ramp to `drill_speed_rad_s` or to 0; returns the target in rad/s."""
        speed = self._motion.drill_speed_rad_s if on else 0.0
        self.set_drill(speed)
        return speed

    def stop(self) -> None:
        """Drill off and a controlled stop of the stage (the e-stop byte if not confirmed)."""
        link = self._require_link('stop')
        try:
            stop_drill_and_stage(link)
        except DriveError as exc:
            raise DriveError(f'stop not confirmed ({exc}): e-stop byte sent') from None

    def estop(self) -> None:
        link = self.link
        if link is None or not link.is_open:
            raise DriveError('no link: the device watchdog stops it')
        link.send_oob(P.OOB_ESTOP)
        link.command('ESTOP')

    def reset(self) -> None:
        self._command('RESET')

    def home(self) -> None:
        self._command('HOME', homing_speed_sps(self._motion, self.steps_per_m))

    def zero(self) -> None:
        self._command('ZERO')

    def hold(self, on: bool) -> None:
        self._command('HOLD' if on else 'RESUME')
