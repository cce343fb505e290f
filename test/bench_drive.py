"""Drive link figures (not a test): round-trip latency, watchdog stop time, step accuracy.

    .venv/bin/python test/bench_drive.py [--backend sim|firmware|both] [--no-node]

For each back-end (sim_stage, the firmware under simavr): the round trip of one framed
command (median / p95 / max over 300 HB frames), the move of 10.00 mm at 1.5 mm/s
(STEP edges counted and the duration against the trapezoid model), and the time from the
host's last frame until the last STEP edge and the drill output going off when the host
goes silent mid-move (the comm watchdog). Then the stops under load (issue 7), each on a
fresh back-end, in the back-end's clock (simulated time for the firmware): the 0x18 byte behind
a burst of `?`, the e-stop button pressed while a burst is answered, the `!` byte behind a
burst, and how many status lines a 2000-`?` burst gets. Then what sim_stage as a process costs
the host (`--cpu`: share of one core from /proc utime + stime) with a drive_node-like client
(`DriveController`: heartbeats at 10 Hz, `?` at 50 Hz): at rest, moving at 1.5 and 5 mm/s,
and with the drill on. Then drive_node as a process,
mid-insertion with the drill on (5 mm/s, 50 mm/s^2, watchdog 250 ms): kill -9 (the device
watchdog stops everything) and SIGTERM (the node stops drill and stage itself). The
pass/fail tests in test_drive_node.py and test_drive_load.py assert these with generous
bounds; the tight figures live here.
"""
from __future__ import annotations

import argparse
import os
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from ctsdr_drive import protocol as P
from ctsdr_drive.link import DriveLink
from drive_backends import (FirmwareBackend, RawPort, SimBackend, cached_firmware_build,
                            firmware_missing, wait_for)


def _open(backend) -> tuple[DriveLink, list]:
    events: list = []
    lk = DriveLink(backend.port, on_event=events.append)
    lk.open()
    lk.handshake()
    lk.command('ZERO')
    return lk, events


def bench(backend) -> None:
    name = backend.name
    lk, events = _open(backend)
    rtt = []
    for _ in range(300):
        t0 = time.perf_counter()
        lk.command('HB')
        rtt.append(time.perf_counter() - t0)
    rtt.sort()
    print(f'[{name}] round trip (HB frame -> ok): median {1000 * statistics.median(rtt):.2f} ms, '
          f'p95 {1000 * rtt[int(0.95 * len(rtt))]:.2f} ms, max {1000 * rtt[-1]:.2f} ms')

    steps, speed, accel = 4000, 600, 4000
    backend.clear()
    ack = lk.command('MOVR', steps, speed, accel)
    while not any(isinstance(e, P.Done) and e.seq == ack.seq for e in events):
        lk.command('HB')
        time.sleep(0.05)
    p = backend.probe()
    model = steps / speed + (speed - P.MIN_SPEED_SPS) ** 2 / (accel * speed)
    duration = p.last_step_t - p.first_step_t
    print(f'[{name}] 10.00 mm at 1.5 mm/s, 10 mm/s^2: {p.steps} STEP edges (expected {steps}, error '
          f'{p.steps - steps}); first-to-last edge {duration:.4f} s vs model {model:.4f} s '
          f'({100 * (duration - model) / model:+.2f} %)')

    lk.command('WDT', 250)
    lk.command('DRILL', 320, 2000)
    base = backend.probe().steps
    lk.command('MOVR', 8000, 2000, 20000)                          # the host's last frame
    wait_for(lambda: backend.probe().steps > base + 100, 3.0, 0.005)
    wait_for(lambda: not backend.probe().drill_on and backend.probe().t - backend.probe().last_step_t > 0.3,
             3.0)
    p = backend.probe()
    print(f'[{name}] host silent mid-move (2000 steps/s, 20000 steps/s^2, watchdog 250 ms): last STEP '
          f'{1000 * (p.last_step_t - p.last_line_t):.1f} ms, drill off {1000 * (p.drill_off_t - p.last_line_t):.1f} ms '
          f'after the last frame (model 250 + v/a {1000 * 2000 / 20000:.0f} ms)')
    lk.close()


def _node_stop(backend, signum: int) -> None:
    """drive_node as a process mid-insertion with the drill on, then `signum`; prints the stop times."""
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import JointState
    from std_srvs.srv import SetBool, Trigger

    from ros_helpers import spin_until

    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    proc = subprocess.Popen(
        [sys.executable, '-m', 'ctsdr_drive.drive_node', '--ros-args', '-p', f'port:={backend.port}',
         '-p', 'watchdog_ms:=250', '-p', 'insertion_speed_mps:=0.005', '-p', 'accel_mps2:=0.05',
         '--log-level', 'warn'], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    context = Context()
    rclpy.init(context=context)
    node = rclpy.create_node('bench_drive_client', context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    joints: list[JointState] = []
    node.create_subscription(JointState, 'joint_states', joints.append, 10)
    cmd = node.create_publisher(JointState, '/drive_node/joint_command', 10)

    def call(name: str, value: bool | None = None) -> None:
        srv_type = Trigger if value is None else SetBool
        client = node.create_client(srv_type, f'/drive_node/{name}')
        if not spin_until(executor, client.service_is_ready, 20.0):
            raise RuntimeError(f'{name} not ready')
        future = client.call_async(srv_type.Request() if value is None else SetBool.Request(data=value))
        if not spin_until(executor, future.done, 5.0) or not future.result().success:
            raise RuntimeError(f'{name} failed')
        node.destroy_client(client)
    try:
        if not spin_until(executor, lambda: bool(joints), 20.0):
            raise RuntimeError('drive_node never published joint_states')
        call('zero')
        call('drill', True)
        cmd.publish(JointState(name=['ctsdr_insertion'], position=[0.05]))
        if not spin_until(executor, lambda: backend.probe().steps > 400, 10.0):
            raise RuntimeError('the stage did not move')
        t_signal = backend.probe().t
        os.kill(proc.pid, signum)
        proc.wait(timeout=10)
        wait_for(lambda: (lambda p: not p.drill_on and backend.probe().t - p.last_step_t > 0.3)(backend.probe()),
                 5.0)
        p = backend.probe()
        if signum == signal.SIGKILL:
            print(f'[{backend.name}] drive_node kill -9 mid-insertion: last STEP {1000 * (p.last_step_t - p.last_line_t):.1f}'
                  f' ms, drill off {1000 * (p.drill_off_t - p.last_line_t):.1f} ms after the last frame '
                  f'({1000 * (p.last_step_t - t_signal):.1f} / {1000 * (p.drill_off_t - t_signal):.1f} ms after '
                  'the kill; model 250 + v/a 100 ms)')
        else:
            print(f'[{backend.name}] drive_node SIGTERM mid-insertion: drill off {1000 * (p.drill_off_t - t_signal):.1f} ms,'
                  f' last STEP {1000 * (p.last_step_t - t_signal):.1f} ms after the signal (exit code {proc.returncode})')
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        node.destroy_node()
        executor.shutdown()
        rclpy.try_shutdown(context=context)


def bench_node(make) -> None:
    for signum in (signal.SIGKILL, signal.SIGTERM):
        backend = make()
        try:
            _node_stop(backend, signum)
        finally:
            backend.close()


def _sim_stage_cpu_share(pid: int, seconds: float) -> float:
    from ctsdr_tools.bench_chain import cpu_s
    c0, t0 = cpu_s(pid), time.monotonic()
    time.sleep(seconds)
    return (cpu_s(pid) - c0) / (time.monotonic() - t0)


def bench_sim_cpu(rest_s: float = 30.0, move_s: float = 10.0) -> None:
    """sim_stage as a process (as the rig runs it) with drive_node's traffic, ROS-free."""
    import tempfile
    import threading

    from ctsdr_drive.controller import DriveController, DriveState, LinkSettings
    with tempfile.TemporaryDirectory(prefix='ctsdr-bench-') as tmp:
        link = str(Path(tmp) / 'ttySIM')
        proc = subprocess.Popen([sys.executable, '-m', 'ctsdr_drive.sim_stage', '--link', link],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        controller = DriveController(LinkSettings(port=link))
        polling = threading.Event()

        def poll() -> None:                 # drive_node's status timer
            while not polling.wait(0.02):
                controller.request_status()
        poller = threading.Thread(target=poll, daemon=True)
        try:
            if not wait_for(lambda: os.path.exists(link), 10.0):
                raise RuntimeError('sim_stage did not start')
            idle = _sim_stage_cpu_share(proc.pid, min(rest_s, 10.0))
            controller.start()
            if not wait_for(lambda: controller.state is DriveState.CONNECTED, 10.0):
                raise RuntimeError('no connection to sim_stage')
            poller.start()
            controller.zero()
            time.sleep(1.0)
            rest = _sim_stage_cpu_share(proc.pid, rest_s)
            print(f'[sim] sim_stage process CPU, share of one core: no host {100 * idle:.2f} %; '
                  f'at rest with HB 10 Hz + "?" 50 Hz {100 * rest:.2f} % ({rest_s:.0f} s)')
            # 0 -> 60 mm at 5 mm/s (12 s), then back at 1.5 mm/s (40 s): each window inside its move
            for speed_mps, target_m, seconds in ((0.005, 0.06, min(move_s, 8.0)), (0.0015, 0.0, move_s)):
                controller.move_to(target_m, speed_mps)
                time.sleep(1.0)
                share = _sim_stage_cpu_share(proc.pid, seconds)
                print(f'[sim] sim_stage process CPU while moving at {1000 * speed_mps:.1f} mm/s: '
                      f'{100 * share:.2f} % ({seconds:.0f} s)')
                controller.stop()
                time.sleep(0.5)
            controller.drill(True)
            time.sleep(1.0)
            share = _sim_stage_cpu_share(proc.pid, move_s)
            print(f'[sim] sim_stage process CPU at rest with the drill on: {100 * share:.2f} % ({move_s:.0f} s)')
            controller.drill(False)
        finally:
            polling.set()
            controller.safe_stop()
            controller.close()
            proc.terminate()
            proc.wait(timeout=5)


def _moving(backend, drill: bool = True) -> RawPort:
    raw = RawPort(backend.port)
    raw.hello()
    cmds = [('ZERO',), ('WDT', 5000)] + ([('DRILL', 320, 2000)] if drill else []) + [('MOVR', 20000, 2000, 20000)]
    for seq, cmd in enumerate(cmds, 1):
        raw.send(P.encode_frame(seq, *cmd))
        raw.wait(lambda x, s=seq: x == P.Ack(s), 3.0)
    wait_for(lambda: backend.probe().steps > 600, 3.0)
    return raw


def _ms(x: float) -> str:
    return f'{1000 * x:.3f} ms'


def bench_stops(make) -> None:
    """Stop latencies under load; `make()` gives a fresh back-end."""
    for burst in (0, 16, 100, 2000):
        b = make()
        try:
            raw = _moving(b)
            raw.send(b'?' * burst + bytes([P.OOB_ESTOP]))
            raw.wait(lambda x: isinstance(x, P.Done), 5.0)
            time.sleep(0.1)
            p = b.probe()
            print(f'[{b.name}] 0x18 behind {burst} "?" at 2000 steps/s: last STEP {_ms(p.last_step_t - p.last_estop_byte_t)} '
                  f'after the byte (negative: none after it), drill off {_ms(p.drill_off_t - p.last_estop_byte_t)}')
            raw.close()
        finally:
            b.close()
    b = make()
    try:
        raw = _moving(b)
        raw.send(b'?' * 15)
        wait_for(lambda: raw.ser.in_waiting > 0, 2.0)
        b.set_estop_button(True)
        raw.wait(lambda x: isinstance(x, P.Done), 5.0)
        time.sleep(0.1)
        p = b.probe()
        print(f'[{b.name}] button pressed while 15 "?" are answered: last STEP {_ms(p.last_step_t - p.estop_press_t)}, '
              f'drill off {_ms(p.drill_off_t - p.estop_press_t)} after the press')
        raw.close()
    finally:
        b.close()
    b = make()
    try:
        raw = _moving(b, drill=False)
        raw.send(b'?' * 16 + bytes([P.OOB_HOLD]))
        wait_for(lambda: b.probe().t - b.probe().last_step_t > 0.15, 3.0)
        p = b.probe()
        ideal_steps = (2000 ** 2 - P.MIN_SPEED_SPS ** 2) / (2 * 20000)
        print(f'[{b.name}] "!" behind 16 "?": {p.steps - p.steps_at_hold} steps after the byte (ramp from the byte: '
              f'{ideal_steps:.0f}), last STEP {_ms(p.last_step_t - p.last_hold_byte_t)} after it (ramp '
              f'{_ms((2000 - P.MIN_SPEED_SPS) / 20000)})')
        raw.close()
    finally:
        b.close()
    b = make()
    try:
        raw = _moving(b, drill=False)
        raw.send(b'?' * 2000)
        time.sleep(0.5)
        raw.pump()
        n = sum(isinstance(x, P.Status) for x in raw.got)
        raw.got.clear()
        raw.send(bytes([P.OOB_STATUS]))
        s = raw.wait(lambda x: isinstance(x, P.Status), 2.0)
        print(f'[{b.name}] 2000 "?" mid-move: {n} status lines; afterwards {s.state.name}, alarm {s.alarm.name} '
              f'(MCU_WATCHDOG would mean the board reset)')
        raw.close()
    finally:
        b.close()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--backend', choices=('sim', 'firmware', 'both'), default='both')
    parser.add_argument('--no-node', action='store_true', help='skip the drive_node process figures')
    parser.add_argument('--cpu', action='store_true', help='only the CPU figures of sim_stage as a process')
    parser.add_argument('--cpu-rest-s', type=float, default=30.0, help='at-rest measurement, s')
    args = parser.parse_args()
    if args.cpu:
        bench_sim_cpu(args.cpu_rest_s)
        return 0
    if args.backend in ('sim', 'both'):
        b = SimBackend()
        try:
            bench(b)
        finally:
            b.close()
        bench_stops(SimBackend)
        bench_sim_cpu(args.cpu_rest_s)
        if not args.no_node:
            bench_node(SimBackend)
    if args.backend in ('firmware', 'both'):
        reason = firmware_missing()
        if reason:
            print(f'[firmware] skipped: {reason}')
            return 0
        b = FirmwareBackend(cached_firmware_build())
        try:
            bench(b)
        finally:
            b.close()
        bench_stops(lambda: FirmwareBackend(cached_firmware_build()))
        if not args.no_node:
            bench_node(lambda: FirmwareBackend(cached_firmware_build()))
    return 0


if __name__ == '__main__':
    sys.exit(main())
