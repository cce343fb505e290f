"""`ctsdr bringup` and `ctsdr_tools.bringup.Rig`: the sim profile as real processes on real DDS.

Starts the whole sim profile (sim_stage on a pty, mock_odisi on TCP, every node from its
config/*.yaml), checks the safe shutdown order and exit codes, the restart policy (a
kill -9'd shape_node comes back, a dead drive_node ends the rig with exit 4), and that a bad
parameter file or override is one clear line and a non-zero exit before anything moves.
"""
from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import REPO_ROOT

from ctsdr_tools import bringup as B

# Each test brings the whole rig up (up to 90 s on a loaded 2-core box) and down (60 s):
# more than the suite's 120 s default.
pytestmark = [pytest.mark.ros, pytest.mark.slow, pytest.mark.timeout(300)]


def _bringup(args: list[str], env: dict[str, str], cwd: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, '-m', 'ctsdr_tools.cli', 'bringup', *args],
                            env=env, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)


def _read_until(proc: subprocess.Popen, needle: str, timeout_s: float) -> list[str]:
    lines: list[str] = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        lines.append(line.rstrip())
        if needle in line:
            return lines
    raise AssertionError(f'no {needle!r} within {timeout_s} s:\n' + '\n'.join(lines[-40:]))


def test_bringup_sim_starts_every_node_and_ctrl_c_stops_in_the_safe_order(ros_env,
                                                                          tmp_path) -> None:
    env = {**ros_env, 'PYTHONPATH': os.pathsep.join(sys.path)}
    proc = _bringup(['sim', '--log-dir', str(tmp_path / 'logs')], env, tmp_path)
    try:
        lines = _read_until(proc, 'all 9 processes up', 90.0)
        # the console shows each node's output behind its name
        _read_until(proc, 'running;', 10.0)
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=60.0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    lines += out.splitlines()
    assert proc.returncode == B.EXIT_OK, '\n'.join(lines[-40:])
    assert any(line.startswith('[drive_node] ') for line in lines)
    assert any(line.startswith('[mock_odisi] ') for line in lines)
    stops = [line.split()[1] for line in lines
             if line.startswith('[bringup] ') and line.endswith(' stopped')
             and len(line.split()) == 3]
    confirm = next(i for i, line in enumerate(lines) if '/drive_node/stop: ' in line)
    first_stop = next(i for i, line in enumerate(lines) if line == '[bringup] drive_node stopped')
    assert confirm < first_stop                 # drill and stage stopped before any node
    assert stops[:2] == ['drive_node', 'supervisor'] and stops[-1] == 'bag_recorder'
    assert set(stops) == {'sim_stage', 'mock_odisi', 'bag_recorder', 'supervisor', 'odisi_node',
                          'shape_node', 'shape_world', 'sim_arm', 'drive_node'}
    for name in stops:                          # one log file per node
        assert (tmp_path / 'logs' / f'{name}.log').is_file(), name


def test_a_crashed_shape_node_is_restarted_and_a_dead_drive_ends_the_rig(ros_env,
                                                                       tmp_path) -> None:
    messages: list[str] = []
    rig = B.Rig('sim', log_dir=tmp_path / 'logs', env=ros_env, log=messages.append)
    with rig:
        shape = rig.running['shape_node'].process
        shape.popen.send_signal(signal.SIGKILL)
        deadline = time.monotonic() + 30.0
        while rig.running['shape_node'].process is shape or \
                'shape_node' not in rig._ros_node().get_node_names():
            rig.poll()
            assert time.monotonic() < deadline, '\n'.join(messages)
            time.sleep(0.05)
        assert rig.restarts('shape_node') == 1
        time.sleep(2.0)
        rig.poll()
        assert rig.running['shape_node'].process.popen.poll() is None    # it stays up
        assert (tmp_path / 'logs' / 'shape_node.2.log').exists()
        # the drive: never restarted, the rig reports it with its own exit code
        rig.running['drive_node'].process.popen.send_signal(signal.SIGKILL)
        deadline = time.monotonic() + 10.0
        with pytest.raises(B.RigFailure) as failure:
            while time.monotonic() < deadline:
                rig.poll()
                time.sleep(0.05)
        assert failure.value.code == B.EXIT_DRIVE_LOST
        assert 'drive_node exited with -9: not restarted' in str(failure.value)
    assert rig.stop_order[-1] == 'bag_recorder'


def test_a_bad_parameter_file_is_a_clear_error_and_a_nonzero_exit(ros_env, tmp_path) -> None:
    config = tmp_path / 'config'
    shutil.copytree(REPO_ROOT / 'config', config)
    (config / 'shape_node.yaml').write_text('shape_node:\n  ros__parameters:\n    length_m: [\n')
    env = {**ros_env, 'PYTHONPATH': os.pathsep.join(sys.path), 'CTSDR_CONFIG_DIR': str(config)}
    result = subprocess.run([sys.executable, '-m', 'ctsdr_tools.cli', 'bringup', 'sim',
                             '--log-dir', str(tmp_path / 'logs')], env=env, cwd=tmp_path,
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == B.EXIT_CONFIG
    assert 'shape_node.yaml: not valid YAML' in result.stderr
    assert not (tmp_path / 'logs' / 'drive_node.log').exists()     # nothing was started
    # a typo in --set is refused too
    with pytest.raises(B.ConfigError, match="has no parameter 'lenght_m'"):
        B.Rig('sim', log_dir=tmp_path / 'l2', overrides=['shape_node.lenght_m=0.04'])
    with pytest.raises(B.ConfigError, match='no node'):
        B.Rig('lab', log_dir=tmp_path / 'l3', overrides=['sim_arm.rate_hz=10'])
    # a value the node refuses (wrong type): the node exits at start, exit 3 with its log
    env.pop('CTSDR_CONFIG_DIR')
    result = subprocess.run([sys.executable, '-m', 'ctsdr_tools.cli', 'bringup', 'sim',
                             '--quiet', '--set', 'shape_node.length_m=long',
                             '--log-dir', str(tmp_path / 'logs4')], env=env, cwd=tmp_path,
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == B.EXIT_STARTUP, result.stderr
    assert 'shape_node exited with 1 while starting' in result.stderr
    assert 'length_m' in result.stderr


@pytest.mark.firmware
def test_bringup_sim_firmware_runs_the_sketch_under_simavr(ros_env, tmp_path) -> None:
    from ctsdr_tools.firmware_sim import firmware_missing
    reason = firmware_missing()
    if reason is not None:
        pytest.skip(reason)
    from drive_backends import cached_firmware_build
    build = cached_firmware_build()          # the suite's one build: only checked up to date
    built = (build.elf.stat().st_mtime_ns, build.harness.stat().st_mtime_ns)
    messages: list[str] = []
    rig = B.Rig('sim', firmware=True, log_dir=tmp_path / 'logs', env=ros_env,
                log=messages.append, firmware_build_dir=build.harness.parent)
    with rig:
        assert (build.elf.stat().st_mtime_ns, build.harness.stat().st_mtime_ns) == built
        assert rig.stage_port == str(tmp_path / 'logs' / 'ttyFIL')
        harness = rig.running['firmware'].process.popen
        assert harness.poll() is None
        deadline = time.monotonic() + 30.0
        while 'CONNECTED' not in (tmp_path / 'logs' / 'drive_node.log').read_text():
            rig.poll()
            assert time.monotonic() < deadline, rig.running['drive_node'].process.log_tail()
            time.sleep(0.1)
    assert rig.stop_order[0] == 'drive_node' and rig.stop_order[-1] == 'bag_recorder'
    # its clean exit (stdin closed: pty unlinked, 0), not a signal half a timeout later
    assert harness.returncode == 0 and not Path(rig.stage_port).exists()
    assert any(m.startswith('/drive_node/stop: ') or m.startswith('/drive_node/estop: ')
               for m in messages), messages
