"""The drive core without ROS: conversions and checks (commands), health, and the controller's
state machine on a real pty.

The controller runs against sim_stage behind a pseudo-terminal exactly as drive_node
runs it; no rclpy is imported here (a subprocess proves the module does not need it).
"""
from __future__ import annotations

import math
import subprocess
import sys
import threading
from typing import Iterator

import pytest

from ctsdr_drive import protocol as P
from ctsdr_drive.commands import (MotionSettings, drill_args, limits_to_steps, speed_args, steps_per_m,
                                  target_steps)
from ctsdr_drive.controller import DriveController, DriveState, JointSample, LinkSettings, drive_health
from ctsdr_drive.link import DriveLink
from ctsdr_drive.protocol import DriveError
from ctsdr_shape.health import KEY_PATTERN, Level
from drive_backends import SimBackend, wait_for

SPM = P.STEPS_PER_MM * 1000.0


def test_controller_imports_without_rclpy() -> None:
    code = 'import sys, ctsdr_drive.controller, ctsdr_drive.commands; sys.exit(int("rclpy" in sys.modules))'
    assert subprocess.run([sys.executable, '-c', code], timeout=60).returncode == 0


# --- conversions and checks -------------------------------------------------------------------------

def test_soft_limits_are_whole_steps_inside_the_limits() -> None:
    assert limits_to_steps(0.0, 0.0200013, SPM) == (0, 8000)          # 8000.52 steps -> 8000
    assert limits_to_steps(0.0000013, 0.02, SPM) == (1, 8000)
    assert limits_to_steps(0.0, 1.0, SPM) == (0, P.TRAVEL_STEPS)       # clipped to the travel
    assert steps_per_m(None) == SPM


# 1e308 and -1e308: finite in metres, infinite in steps (found from outside: one such
# Float64 on ~/insertion_position_cmd ended drive_node with an OverflowError)
@pytest.mark.parametrize('target_m', [0.0200013, 0.0200013 + 1e-9, -0.001, math.nan, math.inf,
                                      1e308, -1e308, 1e300])
def test_targets_the_firmware_would_refuse_are_refused(target_m: float) -> None:
    motion = MotionSettings(soft_limit_max_m=0.0200013)
    with pytest.raises(DriveError, match='outside soft limits'):
        target_steps(target_m, motion, SPM)


def test_targets_inside_the_limits_round_to_the_step() -> None:
    motion = MotionSettings(soft_limit_max_m=0.0200013)
    assert target_steps(0.02, motion, SPM) == 8000
    assert target_steps(0.0012501, motion, SPM) == 500


def test_speeds_outside_the_device_range_are_refused_not_clamped() -> None:
    motion = MotionSettings()
    assert speed_args(None, motion, SPM) == (600, 4000)                 # 1.5 mm/s, 10 mm/s^2
    assert speed_args(0.00025, motion, SPM)[0] == P.MIN_SPEED_SPS
    for speed in (0.0001, 0.0051, -0.002, math.nan):
        with pytest.raises(DriveError, match='insertion speed'):
            speed_args(speed, motion, SPM)


def test_drill_turns_one_way_only_and_not_too_fast() -> None:
    motion = MotionSettings()
    assert drill_args(motion.drill_speed_rad_s, motion) == (320, 640)
    for speed in (-1.0, 100.0, math.nan):
        with pytest.raises(DriveError, match='drill speed'):
            drill_args(speed, motion)


def test_settings_refuse_what_cannot_work() -> None:
    with pytest.raises(DriveError, match='soft_limit_min_m 0.07 > soft_limit_max_m'):
        MotionSettings(soft_limit_min_m=0.07)
    with pytest.raises(DriveError, match=r'0\.350 s must be below watchdog_ms 250 ms'):
        LinkSettings(port='/dev/null', reply_timeout_s=0.25)


# --- health ------------------------------------------------------------------------------------------

def _status(state: P.State = P.State.IDLE, alarm: P.Alarm = P.Alarm.NONE,
            flags: P.Flag = P.Flag.HOMED) -> P.Status:
    return P.Status(state, 0, 0, 0, 0, P.LimitBit(0), flags, alarm)


@pytest.mark.parametrize(('state', 'status', 'kwargs', 'level', 'text'), [
    (DriveState.DISCONNECTED, None, {}, Level.ERROR, 'DISCONNECTED: cannot open'),
    (DriveState.FAULT, None, {}, Level.ERROR, 'FAULT'),
    (DriveState.CONNECTED, None, {'connected_s': 0.1}, Level.WARN, 'no device status yet'),
    (DriveState.CONNECTED, None, {'connected_s': 3.0}, Level.ERROR, 'no device status'),
    (DriveState.CONNECTED, _status(), {'status_age_s': 2.0}, Level.ERROR, 'no fresh device status'),
    (DriveState.CONNECTED, _status(P.State.ESTOP), {}, Level.ERROR, 'e-stop latched'),
    (DriveState.CONNECTED, _status(P.State.ALARM, P.Alarm.COMM_WATCHDOG), {}, Level.ERROR,
     'COMM_WATCHDOG'),
    (DriveState.CONNECTED, _status(P.State.ALARM, P.Alarm.NOT_HOMED, P.Flag(0)), {}, Level.WARN,
     'not homed: position unknown'),
    (DriveState.CONNECTED, _status(P.State.HOMING, flags=P.Flag(0)), {}, Level.WARN, 'not homed'),
    (DriveState.CONNECTED, _status(), {'rate_hz': 10.0, 'expected_rate_hz': 50.0}, Level.WARN,
     'joint_states at 10.0 Hz'),
    (DriveState.CONNECTED, _status(), {'last_rejection': 'joint_command: x', 'rejection_age_s': 2.0},
     Level.WARN, 'command refused 2 s ago: joint_command: x'),
    (DriveState.CONNECTED, _status(), {'last_rejection': 'joint_command: x', 'rejection_age_s': 60.0},
     Level.OK, 'IDLE'),
    (DriveState.CONNECTED, _status(P.State.MOVING), {'rate_hz': 49.0, 'expected_rate_hz': 50.0},
     Level.OK, 'MOVING'),
])
def test_health_is_never_ok_when_nothing_useful_comes_out(state, status, kwargs, level, text) -> None:
    args = {'status_age_s': 0.02, 'connected_s': 5.0, 'stale_after_s': 0.5,
            'last_error': 'cannot open /dev/ttyUSB0', **kwargs}
    health = drive_health(state, status, **args)
    assert health.level is level and text in health.message, health


# --- the state machine against sim_stage over a pty ------------------------------------------------------

class Recorder:
    """What the controller reported, and every command its links sent (in order)."""

    def __init__(self) -> None:
        self.samples: list[JointSample] = []
        self.states: list[DriveState] = []
        self.sent: list[str] = []
        self.lock = threading.Lock()

    def on_sample(self, sample: JointSample) -> None:
        with self.lock:
            self.samples.append(sample)

    def on_state(self, state: DriveState, _reason: str) -> None:
        self.states.append(state)


@pytest.fixture
def rig(monkeypatch) -> Iterator[tuple[DriveController, Recorder, SimBackend]]:
    backend = SimBackend()
    rec = Recorder()
    command = DriveLink.command

    def recording(link: DriveLink, name: str, *args: int) -> P.Ack:
        rec.sent.append(name)
        return command(link, name, *args)
    monkeypatch.setattr(DriveLink, 'command', recording)
    ctl = DriveController(LinkSettings(port=backend.port, watchdog_ms=1000, reconnect_period_s=0.2),
                          on_sample=rec.on_sample, on_state=rec.on_state)
    stop_polling = threading.Event()

    def poll() -> None:                       # drive_node's 50 Hz status timer
        while not stop_polling.wait(0.02):
            ctl.request_status()
    poller = threading.Thread(target=poll, daemon=True)
    ctl.start()
    poller.start()
    try:
        assert wait_for(lambda: ctl.state is DriveState.CONNECTED, 10.0)
        yield ctl, rec, backend
    finally:
        stop_polling.set()
        poller.join()
        ctl.safe_stop()
        ctl.close()
        backend.close()


def _more_samples(rec: Recorder, n: int = 5, timeout_s: float = 5.0) -> list[JointSample]:
    n0 = len(rec.samples)
    assert wait_for(lambda: len(rec.samples) >= n0 + n, timeout_s)
    return rec.samples[n0:]


def test_connect_stops_drill_then_stage_before_anything_else(rig) -> None:
    ctl, rec, _backend = rig
    assert rec.sent[:5] == ['DSTOP', 'STOP', 'WDT', 'JOYLOCK', 'LIM']     # after the handshake
    assert ctl.connects == 1 and ctl.banner is not None


def test_diagnostic_values_use_the_shared_key_style() -> None:
    """Before any link: what is known, keyed like every node's /diagnostics."""
    ctl = DriveController(LinkSettings(port='/nonexistent/ttyCTSDR'))
    values = ctl.diagnostic_values()
    assert values['node state'] == 'DISCONNECTED' and values['commands refused'] == '0'
    assert 'device state' not in values and 'frames sent' not in values
    assert [k for k in values if not KEY_PATTERN.match(k)] == []


def test_no_insertion_position_until_zeroed(rig) -> None:
    ctl, rec, backend = rig
    assert all(s.insertion_m is None for s in _more_samples(rec))
    assert ctl.health(stale_after_s=0.5).message.startswith('not homed: position unknown')
    values = ctl.diagnostic_values()
    assert values['homed'] == 'false' and values['position [m]'] == 'unknown'
    ctl.zero()
    assert wait_for(lambda: rec.samples[-1].insertion_m == 0.0, 3.0)
    ctl.move_to(0.001, 0.005)
    assert wait_for(lambda: rec.samples[-1].insertion_m == pytest.approx(0.001)
                    and rec.samples[-1].insertion_mps == 0.0, 5.0)
    assert backend.probe().steps == 400
    assert ctl.health(stale_after_s=0.5).level is Level.OK
    values = ctl.diagnostic_values()
    assert values['homed'] == 'true' and float(values['position [m]']) == pytest.approx(0.001)
    assert int(values['frames sent']) > 5 and float(values['round trip median [ms]']) > 0.0
    assert [k for k in values if not KEY_PATTERN.match(k)] == []


def test_every_stop_turns_the_drill_off_first(rig) -> None:
    ctl, rec, backend = rig
    ctl.zero()
    ctl.drill(True)
    ctl.move_to(0.02, 0.002)
    assert wait_for(lambda: backend.probe().steps > 100 and backend.probe().drill_on, 5.0)
    rec.sent.clear()
    ctl.stop()
    assert [x for x in rec.sent if x != 'HB'] == ['DSTOP', 'STOP']
    assert wait_for(lambda: not backend.probe().drill_on and rec.samples[-1].insertion_mps == 0.0, 3.0)
    rec.sent.clear()
    ctl.safe_stop()
    assert [x for x in rec.sent if x != 'HB'] == ['DSTOP', 'STOP']
    assert ctl.state is DriveState.SHUTDOWN


def test_a_command_on_its_way_when_the_stop_goes_out_is_stopped_too(rig, monkeypatch) -> None:
    """A signal's stop runs beside the executor: a MOVA that passed its checks and reaches
    the wire only after the stop frames gets a second stop after it; nothing after that."""
    ctl, rec, backend = rig
    ctl.zero()
    command = DriveLink.command
    held, release = threading.Event(), threading.Event()

    def slow_mova(link: DriveLink, name: str, *args: int) -> P.Ack:
        if name == 'MOVA':
            held.set()
            release.wait(5.0)           # the stop's frames go out meanwhile
        return command(link, name, *args)
    monkeypatch.setattr(DriveLink, 'command', slow_mova)
    mover = threading.Thread(target=lambda: ctl.move_to(0.02, 0.005), daemon=True)
    mover.start()
    assert held.wait(5.0)
    rec.sent.clear()
    stopper = threading.Thread(target=ctl.safe_stop, daemon=True)
    stopper.start()
    assert wait_for(lambda: rec.sent.count('STOP') >= 1, 5.0)
    release.set()
    mover.join(5.0)
    stopper.join(5.0)
    sent = [x for x in rec.sent if x not in ('HB', '?')]
    assert sent == ['DSTOP', 'STOP', 'MOVA', 'DSTOP', 'STOP'], sent
    # the stage at rest on the device's own record (no samples come after the node's stop)
    assert wait_for(lambda: (lambda p: not p.drill_on and (math.isnan(p.last_step_t)
                                                          or p.t - p.last_step_t > 0.2))(
        backend.probe()), 5.0)
    assert backend.probe().steps < 0.005 * SPM        # stopped at once, not after 5 mm
    with pytest.raises(DriveError, match='stopping'):
        ctl.move_to(0.01, 0.005)


def test_refused_commands_never_reach_the_device(rig) -> None:
    ctl, rec, backend = rig
    ctl.zero()
    rec.sent.clear()
    for bad in (lambda: ctl.move_to(0.07), lambda: ctl.move_to(0.01, 0.0001), lambda: ctl.set_drill(-1.0),
                lambda: ctl.move_by(-0.01)):
        with pytest.raises(DriveError):
            bad()
    _more_samples(rec)
    assert set(rec.sent) <= {'HB'} and backend.probe().steps == 0


def test_lost_link_publishes_nothing_and_reconnects_without_resending(rig) -> None:
    ctl, rec, backend = rig
    ctl.zero()
    ctl.move_to(0.02, 0.005)
    assert wait_for(lambda: backend.probe().steps > 100, 5.0)
    backend.sim.unplug()
    assert wait_for(lambda: ctl.state is DriveState.FAULT, 3.0)
    assert ctl.device_status is None and ctl.health(stale_after_s=0.5).level is Level.ERROR
    n, stopped = len(rec.samples), backend.probe().steps
    # a reconnect attempt fails (the port is gone), and no sample came meanwhile
    assert wait_for(lambda: 'cannot open' in ctl.last_error, 5.0), ctl.last_error
    assert len(rec.samples) - n <= 1
    backend.sim.replug()
    assert wait_for(lambda: ctl.state is DriveState.CONNECTED, 5.0)
    after = _more_samples(rec, 10)
    assert backend.probe().steps == stopped                  # the move was not resent
    assert all(s.insertion_m is None for s in after)         # a fresh board does not know where it is
    assert rec.states[-3:] == [DriveState.CONNECTED, DriveState.FAULT, DriveState.CONNECTED]
