"""The drive controller's behaviour in Python: what the Nano firmware does, step by step.

`DeviceModel` is fed received bytes and the passing of time (an explicit clock, so tests
can drive it deterministically) and returns the bytes the device sends. It follows
firmware/ctsdr_drive/ctsdr_drive.ino rule for rule (sequence handling, states, limits,
watchdog, ramps); the same protocol test-suite runs against both. `sim_stage` puts it
behind a real pseudo-terminal. ROS-free.

Time runs in ticks of `TICK_S` on the model's own clock, whenever the caller looks
(`advance`, `receive`): the steps, the drill ramp and the watchdog land on that grid
whether the caller comes every millisecond or once a second. Ticks in which nothing can
happen are skipped, and `next_event_s` says when the next thing will, so a caller can
sleep until then.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

from ctsdr_drive import protocol as P
from ctsdr_drive.protocol import Alarm, ErrorCode, Flag, LimitBit, ResetCause, State

JOY_MOVE_STEPS = 10 * P.STEPS_PER_MM    # one joystick push = 10 mm (paper, section II-B)
JOY_SPEED_SPS = 600                     # 1.5 mm/s
JOY_ACCEL_SPS2 = 4000

TICK_S = 0.001
"""The model's time step: motion, drill ramp, switches and the comm watchdog are looked at once
a tick. (The firmware's step timer runs at 10 kHz; at full speed a model tick holds up to 4
steps, all stamped with the tick's time.)"""
_GRID_EPS = 1e-6        # of a tick: a caller's clock summed from the same steps may land a rounding short

# The firmware's transmit ring (ctsdr_drive.ino, "output"): a status line for '?' is sent only with
# TX_EVENT_RESERVE bytes to spare, else it is owed (one line answers every request made meanwhile)
# and sent once there is room; the UART drains the ring at 10 bits a byte. The firmware delays a
# frame until its reply fits; the model answers at once (same lines, same order, earlier).
TX_RING_BYTES = 255
TX_EVENT_RESERVE = 48
STATUS_MAX = 72
UART_BYTES_PER_S = P.BAUD_RATE / 10


@dataclass
class Physical:
    """What the motor and drill really do (the test probe reads this, the device never does)."""

    start_steps: int = 2000                 # where the carriage is at power-up, above the min switch
    max_switch_steps: int = P.TRAVEL_STEPS + 400
    steps_emitted: int = 0                  # STEP pulses sent to the driver
    net_steps: int = 0                      # signed, with DIR
    first_step_t: float = math.nan
    last_step_t: float = math.nan
    drill_output_rpm: float = 0.0           # what the PWM output commands the drill to do
    drill_off_t: float = math.nan           # when the drill output last went to 0
    last_rx_t: float = math.nan             # when the last byte from the host arrived
    last_line_t: float = math.nan           # when the last newline (end of a frame) arrived
    last_estop_byte_t: float = math.nan     # when the last 0x18 byte arrived
    last_hold_byte_t: float = math.nan      # when the last '!' byte arrived
    estop_press_t: float = math.nan         # when the e-stop button was last pressed
    steps_at_hold: int = -1                 # steps_emitted when that '!' arrived
    estop_button: bool = False
    joystick: float = 0.0                   # -1..1, 0 = centre

    @property
    def position_steps(self) -> int:
        return self.start_steps + self.net_steps

    def reset_counters(self) -> None:
        self.steps_emitted = 0
        self.first_step_t = self.last_step_t = math.nan


@dataclass
class _Motion:
    target: int = 0
    speed_max: float = 0.0
    accel: float = 0.0
    direction: int = 0
    speed: float = 0.0
    frac: float = 0.0
    stopping: bool = False
    abrupt: bool = False
    seq: int = 0
    host: bool = False          # host-commanded (the comm watchdog guards it) or joystick
    homing: bool = False
    running: bool = False


@dataclass
class DeviceModel:
    physical: Physical = field(default_factory=Physical)
    reset_cause: ResetCause = ResetCause.POWER

    def __post_init__(self) -> None:
        self._boot(0.0, self.reset_cause)

    # --- lifecycle -----------------------------------------------------------------------------
    def _boot(self, now: float, cause: ResetCause) -> None:
        self.state = State.ALARM
        self.alarm = Alarm.MCU_WATCHDOG if cause is ResetCause.WATCHDOG else Alarm.NOT_HOMED
        self.homed = False
        self.position = 0
        self.soft_lo, self.soft_hi = 0, P.TRAVEL_STEPS
        self.watchdog_ms = P.WATCHDOG_DEFAULT_MS
        self.joy_locked = False
        self.joy_was_pushed = False
        self.last_seq = 0
        self.cached_reply: bytes | None = None
        self.last_frame_t = now
        self.rpm = 0.0
        self.rpm_target = 0.0
        self.rpm_ramp = 0.0
        self.motion = _Motion()
        self.held: _Motion | None = None
        self._done_code: ErrorCode | None = None
        self._done_after_reply: int | None = None      # a move of no length, finished at once
        self._assembler = P.LineAssembler(take_oob=True, max_len=P.MAX_FRAME_LEN)
        self._set_drill_output(now)
        self._now = now
        self._tick_t = now          # the last tick run; the grid restarts at boot
        self._tx_level, self._tx_t = 0.0, now
        self._status_owed = False
        # the newline ends whatever line a reset cut, so the banner starts a line of its own
        self._out = bytearray(b'\n' + self.banner())
        self._tx_level = float(len(self._out))

    def reset(self, now: float, cause: ResetCause = ResetCause.EXTERNAL) -> bytes:
        """The MCU resets: outputs off, state lost, banner sent."""
        self._run_ticks(now, watchdog=True)     # what the board did until then (steps) stands
        self.motion.running = False
        self._boot(now, cause)
        return self._take()

    def banner(self) -> bytes:
        return P.format_banner(P.Banner(P.PROTOCOL_VERSION, P.FIRMWARE_VERSION, P.STEPS_PER_MM,
                                        P.MAX_SPEED_SPS, P.MAX_ACCEL_SPS2, P.MAX_RPM,
                                        P.TRAVEL_STEPS, self.reset_cause))

    # --- output: the firmware's transmit ring ----------------------------------------------------
    def _tx_free(self) -> float:
        drained = (self._now - self._tx_t) * UART_BYTES_PER_S
        self._tx_level, self._tx_t = max(0.0, self._tx_level - drained), self._now
        return TX_RING_BYTES - self._tx_level

    def _emit(self, line: bytes) -> None:
        self._tx_free()
        self._out += line
        self._tx_level += len(line)

    def _send_status(self, *, owed_ok: bool = True) -> None:
        """A status line; for '?' (owed_ok) it may be owed, for Q it is part of the reply."""
        if owed_ok and self._tx_free() < STATUS_MAX + TX_EVENT_RESERVE:
            self._status_owed = True
            return
        self._status_owed = False
        self._emit(P.format_status(self.status()))

    def _take(self) -> bytes:
        out = bytes(self._out)
        self._out.clear()
        return out

    # --- inputs --------------------------------------------------------------------------------
    def limits(self) -> LimitBit:
        bits = LimitBit(0)
        if self.physical.position_steps <= 0:
            bits |= LimitBit.MIN
        if self.physical.position_steps >= self.physical.max_switch_steps:
            bits |= LimitBit.MAX
        if self.physical.estop_button:
            bits |= LimitBit.ESTOP_BUTTON
        return bits

    def status(self) -> P.Status:
        flags = Flag(0)
        if self.homed:
            flags |= Flag.HOMED
        if self.joy_locked:
            flags |= Flag.JOY_LOCKED
        if self.rpm > 0 or self.rpm_target > 0:
            flags |= Flag.DRILL_ON
        if self._watchdog_armed():
            flags |= Flag.WATCHDOG_ARMED
        if abs(self.physical.joystick) > 0.5:
            flags |= Flag.JOY_ACTIVE
        speed = round(self.motion.speed) * self.motion.direction if self.motion.running else 0
        return P.Status(self.state, self.position, speed,
                        round(self.rpm), round(self.rpm_target), self.limits(), flags, self.alarm)

    def receive(self, data: bytes, now: float) -> bytes:
        """Bytes from the host; returns what the device answers.

        The ticks since the caller last looked run first, so the bytes meet the device as it
        is at `now`, but without the comm watchdog's check: the bytes came at some moment in
        that time, when a UART interrupt would have taken them, so a frame among them was in
        time (a caller that was held up must not trip the watchdog on a live host). A
        watchdog that did expire without them trips on the next tick.
        """
        self._run_ticks(now, watchdog=False)
        self._now = now
        if data:
            self.physical.last_rx_t = now
            if b'\n' in data:
                self.physical.last_line_t = now
            if P.OOB_ESTOP in data:
                self.physical.last_estop_byte_t = now
            if P.OOB_HOLD in data:
                self.physical.last_hold_byte_t = now
                self.physical.steps_at_hold = self.physical.steps_emitted
        for item in self._assembler.feed(data):
            if item == P.OOB_STATUS:
                self._send_status()
            elif item == P.OOB_HOLD:
                self._hold(now)
            elif item == P.OOB_ESTOP:
                self._estop(now)
            elif item is None:
                self._emit(P.seal(f'rs {P.next_seq(self.last_seq)}'))
            elif isinstance(item, bytes) and item:
                self._line(item, now)
        return self._take()

    def _line(self, line: bytes, now: float) -> None:
        try:
            payload = P.unseal(line, P.MAX_FRAME_LEN)
        except P.DriveError:
            self._emit(P.seal(f'rs {P.next_seq(self.last_seq)}'))
            return
        tokens = payload.split(' ', 2)
        head = tokens[0]
        if len(head) < 2 or len(head) > 5 or head[0] != 'N' or not head[1:].isdigit():
            self._emit(P.seal(f'rs {P.next_seq(self.last_seq)}'))
            return
        seq = int(head[1:])
        command = tokens[1] if len(tokens) > 1 else ''
        if command == 'HELLO' and seq == 0:     # does not feed the watchdog (see the firmware)
            self.last_seq = 0
            self.cached_reply = None
            self._emit(self.banner() + P.seal('ok 0'))
            return
        if command == 'ESTOP':      # a stop is never refused nor taken for a retry
            self._estop(now)
        self.last_frame_t = now
        if seq == self.last_seq and self.cached_reply is not None:
            self._emit(self.cached_reply)      # a retry: answer again, never execute twice
            return
        if seq != P.next_seq(self.last_seq):
            self._emit(P.seal(f'err {seq} {int(ErrorCode.SEQUENCE)}'))
            return
        try:
            frame = P.parse_frame_payload(payload)
            code = self._execute(frame, now)
        except P.FrameError as exc:
            code = exc.code
        reply = P.seal(f'ok {seq}') if code is ErrorCode.OK else P.seal(f'err {seq} {int(code)}')
        self.last_seq = seq
        self.cached_reply = reply
        self._emit(reply)
        if self._done_after_reply is not None:
            self._done(self._done_after_reply, ErrorCode.OK)
            self._done_after_reply = None

    def set_estop_button(self, pressed: bool, now: float) -> bytes:
        """The button's pin changed: a press latches the e-stop at once, as the firmware's
        pin-change interrupt does (a press shorter than a tick is never missed)."""
        self._run_ticks(now, watchdog=True)
        self._now = now
        if pressed and not self.physical.estop_button:
            self.physical.estop_press_t = now
            if self.state is not State.ESTOP:
                self._estop(now)
        self.physical.estop_button = pressed
        return self._take()

    # --- commands ------------------------------------------------------------------------------
    def _moving(self) -> bool:
        return self.state in (State.MOVING, State.JOG, State.HOMING, State.HOLD)

    def _execute(self, f: P.HostFrame, now: float) -> ErrorCode:
        c, a = f.command, f.args
        if c in ('HB', 'HELLO'):
            return ErrorCode.OK
        if c == 'Q':
            self._send_status(owed_ok=False)
            return ErrorCode.OK
        if c == 'ESTOP':
            self._estop(now)
            return ErrorCode.OK
        if c == 'DSTOP':
            self.rpm = self.rpm_target = 0.0
            self._set_drill_output(now)
            return ErrorCode.OK
        if c == 'STOP':
            self.held = None
            if self.motion.running:
                self.motion.stopping = True
            elif self.state is State.HOLD:
                self._done(self.motion.seq, ErrorCode.STOPPED)
                self.state = State.IDLE
            return ErrorCode.OK
        if c == 'RESET':
            if self.state is State.ESTOP:
                if self.physical.estop_button:
                    return ErrorCode.LOCKED
                self.state, self.alarm = ((State.IDLE, Alarm.NONE) if self.homed
                                          else (State.ALARM, Alarm.NOT_HOMED))
                return ErrorCode.OK
            if self.state is State.ALARM:
                if not self.homed or self.alarm in (Alarm.NOT_HOMED, Alarm.HOMING_FAILED, Alarm.MCU_WATCHDOG):
                    return ErrorCode.LOCKED
                if self.motion.running:
                    return ErrorCode.BUSY
                self.state, self.alarm = State.IDLE, Alarm.NONE
            return ErrorCode.OK
        if c == 'WDT':
            if not P.WATCHDOG_MIN_MS <= a[0] <= P.WATCHDOG_MAX_MS:
                return ErrorCode.BAD_ARGUMENT
            self.watchdog_ms = a[0]
            return ErrorCode.OK
        if c == 'JOYLOCK':
            if a[0] not in (0, 1):
                return ErrorCode.BAD_ARGUMENT
            self.joy_locked = bool(a[0])
            return ErrorCode.OK
        if self.state is State.ESTOP:
            return ErrorCode.LOCKED
        if c == 'HOLD':
            self._hold(now)
            return ErrorCode.OK
        if c == 'DRILL':
            if self.state is State.ALARM:
                return ErrorCode.LOCKED
            if not (0 <= a[0] <= P.MAX_RPM and 1 <= a[1] <= P.MAX_RPM_RAMP):
                return ErrorCode.RPM_LIMIT
            self.rpm_target, self.rpm_ramp = float(a[0]), float(a[1])
            return ErrorCode.OK
        if c == 'RESUME':
            if self.state is not State.HOLD or self.motion.running or self.held is None:
                return ErrorCode.NOT_HELD
            held, self.held = self.held, None
            self._start(held.target, held.speed_max, held.accel, held.seq, host=held.host,
                        state=State.MOVING)
            return ErrorCode.OK
        if self._moving() or self.motion.running:     # running: the stop after a watchdog alarm
            return ErrorCode.BUSY
        if c == 'ZERO':
            self.position, self.homed = 0, True
            if self.state is State.ALARM and self.alarm in (Alarm.NOT_HOMED, Alarm.HOMING_FAILED,
                                                             Alarm.MCU_WATCHDOG):
                self.state, self.alarm = State.IDLE, Alarm.NONE
            return ErrorCode.OK
        if c == 'HOME':             # state before arguments, as for every command
            if self.state is State.ALARM and self.alarm not in (Alarm.NOT_HOMED, Alarm.HOMING_FAILED,
                                                                 Alarm.MCU_WATCHDOG):
                return ErrorCode.LOCKED
            if not P.MIN_SPEED_SPS <= a[0] <= P.MAX_SPEED_SPS:
                return ErrorCode.SPEED_LIMIT
            self._start(self.position - (P.TRAVEL_STEPS * 5) // 4, a[0], P.MAX_ACCEL_SPS2, f.seq,
                        host=True, state=State.HOMING, homing=True)
            return ErrorCode.OK
        if c == 'LIM':
            if not 0 <= a[0] <= a[1] <= P.TRAVEL_STEPS:
                return ErrorCode.SOFT_LIMIT
            self.soft_lo, self.soft_hi = a
            return ErrorCode.OK
        if c in ('MOVA', 'MOVR', 'JOG'):
            if self.state is State.ALARM:
                return ErrorCode.LOCKED
            if c == 'JOG':
                speed, accel = abs(a[0]), a[1]
                target = self.soft_hi if a[0] > 0 else self.soft_lo
            else:
                speed, accel = a[1], a[2]
                target = a[0] if c == 'MOVA' else self.position + a[0]
            if not (P.MIN_SPEED_SPS <= speed <= P.MAX_SPEED_SPS
                    and P.MIN_ACCEL_SPS2 <= accel <= P.MAX_ACCEL_SPS2):
                return ErrorCode.SPEED_LIMIT
            if not self.soft_lo <= target <= self.soft_hi:
                return ErrorCode.SOFT_LIMIT
            if c == 'JOG' and (target < self.position if a[0] > 0 else target > self.position):
                return ErrorCode.SOFT_LIMIT     # beyond that limit already: never the other way
            self._start(target, speed, accel, f.seq, host=True,
                        state=State.JOG if c == 'JOG' else State.MOVING)
            return ErrorCode.OK
        return ErrorCode.UNKNOWN_COMMAND

    def _start(self, target: int, speed: float, accel: float, seq: int, *, host: bool,
               state: State, homing: bool = False) -> None:
        if target == self.position:
            # finished at once; a host frame's done follows its ok (accepted, then finished)
            if host:
                self._done_after_reply = seq
            else:
                self._done(seq, ErrorCode.OK)
            self.state = State.IDLE
            return
        self.motion = _Motion(target=target, speed_max=float(speed), accel=float(accel),
                              direction=1 if target > self.position else -1,
                              speed=float(P.MIN_SPEED_SPS), seq=seq, host=host, homing=homing,
                              running=True)
        self.state = state

    def _hold(self, now: float) -> None:
        if self.state in (State.MOVING, State.JOG) and self.motion.running:
            self.held = self.motion
            self.motion.stopping = True
            self.state = State.HOLD
        elif self.state is State.HOMING:
            self.motion.stopping = True

    def _estop(self, now: float) -> None:
        if self.motion.running or self.state is State.HOLD:
            self._done(self.motion.seq, ErrorCode.ESTOPPED)
        self.motion.running = False
        self.motion.speed = 0.0
        self.held = None
        self.rpm = self.rpm_target = 0.0
        self._set_drill_output(now)
        self.state = State.ESTOP

    def _done(self, seq: int, code: ErrorCode) -> None:
        self._emit(P.seal(f'done {seq} {int(code)}'))

    def _raise_alarm(self, alarm: Alarm, now: float) -> None:
        # Every alarm also turns the drill off: nothing spins while the device is locked.
        self.rpm = self.rpm_target = 0.0
        self._set_drill_output(now)
        self.alarm = alarm
        self.state = State.ALARM
        self._emit(P.seal(f'alarm {int(alarm)}'))

    # --- time ----------------------------------------------------------------------------------
    def _watchdog_armed(self) -> bool:
        return (self.motion.running and self.motion.host) or self.rpm > 0 or self.rpm_target > 0

    def _set_drill_output(self, now: float) -> None:
        # The PWM duty has 8 bits: the drill gets what the firmware's analogWrite would give it.
        duty = min(255, round(self.rpm * 255 / P.MAX_RPM))
        rpm_out = duty * P.MAX_RPM / 255
        if rpm_out == 0 and self.physical.drill_output_rpm != 0:
            self.physical.drill_off_t = now
        self.physical.drill_output_rpm = rpm_out

    def advance(self, now: float, dt: float | None = None) -> bytes:
        """Run the device up to `now` (every tick due); returns unsolicited device output.

        `dt` is not needed, the model counts its own time; callers that step a clock of
        their own may still pass their step.
        """
        self._run_ticks(now, watchdog=True)
        self._now = now
        return self._take()

    @property
    def busy(self) -> bool:
        """The stage moves or the drill ramps: every tick changes the outputs."""
        return self.motion.running or self.rpm != self.rpm_target

    def next_event_s(self) -> float:
        """When the device will next act by itself, on its clock; inf: not without input.

        Besides this, while `busy`, it works every tick. At rest the ticks until then do
        nothing: the comm watchdog's deadline, a status owed until the transmit ring has
        room, a pin that changed (joystick pushed or released, e-stop button held) are the
        only things that make it act.
        """
        next_tick = self._tick_t + TICK_S
        if ((abs(self.physical.joystick) > 0.5) != self.joy_was_pushed
                or (self.physical.estop_button and self.state is not State.ESTOP)):
            return next_tick
        due = math.inf
        if self._watchdog_armed() and self.state is not State.ESTOP \
                and self.alarm is not Alarm.COMM_WATCHDOG:
            due = self.last_frame_t + self.watchdog_ms / 1000.0     # trips the tick after it
        if self._status_owed:
            self._tx_free()
            backlog = self._tx_level - (TX_RING_BYTES - STATUS_MAX - TX_EVENT_RESERVE)
            due = min(due, self._tx_t + max(0.0, backlog) / UART_BYTES_PER_S)
        return max(next_tick, due)

    def _run_ticks(self, now: float, *, watchdog: bool) -> None:
        """Every tick up to `now`; the clock jumps over ticks in which nothing can happen."""
        limit = now + _GRID_EPS * TICK_S
        while True:
            due = min(self._tick_t + TICK_S if self.busy else self.next_event_s(), limit)
            idle = math.ceil((due - self._tick_t) / TICK_S - _GRID_EPS) - 1
            if idle > 0:
                self._tick_t += idle * TICK_S
            if self._tick_t + TICK_S > limit:
                return
            self._tick_t += TICK_S
            self._tick(self._tick_t, watchdog=watchdog)

    def _tick(self, now: float, *, watchdog: bool) -> None:
        self._now = now
        if self.physical.estop_button and self.state is not State.ESTOP:
            self._estop(now)
        if watchdog and self._watchdog_armed() and (now - self.last_frame_t) * 1000.0 > self.watchdog_ms \
                and self.state is not State.ESTOP and self.alarm is not Alarm.COMM_WATCHDOG:
            if self.motion.running:
                self.motion.stopping = True
                self._done_code = ErrorCode.WATCHDOG
            elif self.state is State.HOLD:
                self._done(self.motion.seq, ErrorCode.WATCHDOG)
            self.held = None
            self._raise_alarm(Alarm.COMM_WATCHDOG, now)
        self._joystick(now)
        self._drill(TICK_S, now)
        self._step(now, TICK_S)
        if self._status_owed and self._tx_free() >= STATUS_MAX + TX_EVENT_RESERVE:
            self._send_status()

    def _drill(self, dt: float, now: float) -> None:
        if self.rpm != self.rpm_target:
            delta = self.rpm_ramp * dt
            if abs(self.rpm_target - self.rpm) <= delta:
                self.rpm = self.rpm_target
            else:
                self.rpm += math.copysign(delta, self.rpm_target - self.rpm)
        self._set_drill_output(now)

    def _joystick(self, now: float) -> None:
        pushed = abs(self.physical.joystick) > 0.5
        if pushed and not self.joy_was_pushed and not self.joy_locked and self.state is State.IDLE:
            direction = 1 if self.physical.joystick > 0 else -1
            target = min(self.soft_hi, max(self.soft_lo, self.position + direction * JOY_MOVE_STEPS))
            self._start(target, JOY_SPEED_SPS, JOY_ACCEL_SPS2, 0, host=False, state=State.MOVING)
        self.joy_was_pushed = pushed

    def _limit_stop(self, now: float) -> bool:
        """Like the firmware's step interrupt: switches are looked at before every step."""
        m = self.motion
        # what limits() says of the two switches, without building its flags on every step
        at = self.physical.position_steps
        at_min, at_max = at <= 0, at >= self.physical.max_switch_steps
        if m.homing and at_min:
            self.position, self.homed = 0, True
            self.alarm, self.state = Alarm.NONE, State.IDLE
            self._finish(ErrorCode.OK, keep_state=True)
            return True
        if (m.direction < 0 and at_min) or (m.direction > 0 and at_max):
            self._finish(ErrorCode.LIMIT_HIT, keep_state=True)
            self._raise_alarm(Alarm.HARD_LIMIT, now)
            return True
        return False

    def _step(self, now: float, dt: float) -> None:
        m = self.motion
        if not m.running or self._limit_stop(now):
            return
        remaining = (m.target - self.position) * m.direction
        if m.stopping or remaining <= m.speed * m.speed / (2.0 * m.accel):
            m.speed = max(m.speed - m.accel * dt, float(P.MIN_SPEED_SPS))
            if m.stopping and m.speed <= P.MIN_SPEED_SPS:
                self._finish(self._stop_code())
                return
        else:
            m.speed = min(m.speed + m.accel * dt, m.speed_max)
        m.frac += m.speed * dt
        phys = self.physical
        while m.frac >= 1.0:
            m.frac -= 1.0
            self.position += m.direction
            phys.net_steps += m.direction
            phys.steps_emitted += 1
            if math.isnan(phys.first_step_t):
                phys.first_step_t = now
            phys.last_step_t = now
            if self.position == m.target:
                if m.homing:            # position not trusted: ESTOP + RESET must not unlock it
                    self.homed = False
                    self._finish(ErrorCode.HOMING_FAILED, keep_state=True)
                    self._raise_alarm(Alarm.HOMING_FAILED, now)
                else:
                    self._finish(ErrorCode.OK)
                return
            if self._limit_stop(now):
                return

    def _stop_code(self) -> ErrorCode:
        return self._done_code if self._done_code is not None else ErrorCode.STOPPED

    def _finish(self, code: ErrorCode, *, keep_state: bool = False) -> None:
        m = self.motion
        m.running = False
        m.speed = 0.0
        self._done_code = None
        if self.state is State.HOLD and code is ErrorCode.STOPPED and self.held is not None:
            return      # held: target kept, no done until RESUME finishes or STOP drops it
        self._done(m.seq, code)
        if code is ErrorCode.OK:
            self.held = None
        if not keep_state and self.state in (State.MOVING, State.JOG, State.HOMING, State.HOLD):
            self.state = State.IDLE if self.alarm is Alarm.NONE else State.ALARM
