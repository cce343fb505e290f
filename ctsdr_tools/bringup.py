"""Bringing up the rig's nodes as processes without `ros2 launch` (the venv has no launch).

Native ROS installs use the launch files in `launch/`; the venv path (demo, trial
automation, tests) uses `ProcessGroup`, which starts each node as its own process with
`--ros-args`, keeps one log file per node, reports a node that died with the end of its
log, and stops them in reverse order (SIGINT, then SIGTERM, then SIGKILL) so that the
drive, started first, is stopped last, after everything that could command it.
"""
from __future__ import annotations

import math
import os
import re
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Callable, Mapping, Sequence, TextIO


class BringupError(RuntimeError):
    """A node of the rig could not be started or died."""


@dataclass
class ManagedProcess:
    name: str
    popen: subprocess.Popen
    log_path: Path
    log_file: IO[bytes]

    def log_tail(self, lines: int = 15) -> str:
        self.log_file.flush()
        try:
            text = self.log_path.read_text(errors='replace')
        except OSError:
            return ''
        return '\n'.join(text.splitlines()[-lines:])

    def wait_for_log(self, pattern: str, timeout_s: float,
                     check: Callable[[], None] | None = None) -> re.Match[str]:
        """The first match of `pattern` in the process's log, waiting up to `timeout_s`.

        How a server started on port 0 tells its port (mock_odisi logs "listening on
        HOST:PORT"): nothing picks a port that another process could take first.
        """
        regex = re.compile(pattern)
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                match = regex.search(self.log_path.read_text(errors='replace'))
            except OSError:
                match = None
            if match is not None:
                return match
            code = self.popen.poll()
            if code is not None:
                raise BringupError(f'{self.name} exited with {code} before its log showed '
                                   f'{pattern!r}:\n{self.log_tail()}')
            if check is not None:
                check()
            if time.monotonic() > deadline:
                raise BringupError(f'{self.name}: no {pattern!r} in its log within '
                                   f'{timeout_s:.0f} s:\n{self.log_tail()}')
            time.sleep(0.02)


def _die_with_parent() -> None:
    """In the child: SIGTERM when the bringup process dies (its own session no longer
    gets the terminal's signals, so nothing else would end it after a kill -9 of bringup)."""
    try:
        import ctypes
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)   # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def _copy_output(stream: IO[bytes], log_file: IO[bytes], echo: TextIO, name: str) -> None:
    for line in iter(stream.readline, b''):
        try:
            log_file.write(line)
            log_file.flush()
        except ValueError:          # closed by stop(): the process is gone
            break
        echo.write(f'[{name}] {line.decode(errors="replace").rstrip()}\n')
        echo.flush()
    stream.close()


def ros_parameter_args(parameters: Mapping[str, object]) -> list[str]:
    """{'port': 5, 'ideal': True} -> ['-p', 'port:=5', '-p', 'ideal:=true']."""
    args: list[str] = []
    for name, value in parameters.items():
        if isinstance(value, bool):
            text = 'true' if value else 'false'
        elif isinstance(value, str):
            text = value if value else "''"
        else:
            text = repr(value)
        args += ['-p', f'{name}:={text}']
    return args


class ProcessGroup:
    """The rig's processes; use as a context manager so they always stop."""

    def __init__(self, log_dir: Path, *, env: Mapping[str, str] | None = None) -> None:
        self.log_dir = log_dir
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.env = dict(os.environ if env is None else env)
        self.env.setdefault('PYTHONUNBUFFERED', '1')
        self.processes: list[ManagedProcess] = []
        self._starts: dict[str, int] = {}

    def start_node(self, name: str, module: str, parameters: Mapping[str, object] = {},
                   *, extra_args: list[str] | None = None) -> ManagedProcess:
        argv = [sys.executable, '-m', module, *(extra_args or []), '--ros-args',
                '-r', f'__node:={name}', *ros_parameter_args(parameters)]
        return self.start(name, argv)

    def start(self, name: str, argv: list[str], *, echo: TextIO | None = None,
              stdin_pipe: bool = False, own_session: bool = False) -> ManagedProcess:
        """Start `argv` as `name`; its output goes to LOG_DIR/name.log.

        echo: also copy every output line, prefixed '[name] ', to this stream (the console
        of `ctsdr bringup`). stdin_pipe: keep a pipe on its stdin (the simavr harness exits
        when it closes, so it never outlives us). own_session: its own process group, so a
        Ctrl-C on the terminal reaches only us and we stop the nodes in the safe order.
        """
        # A node started again (e.g. the interrogator after a tube swap) keeps the earlier
        # run's log: name.log, name.2.log, ...
        self._starts[name] = self._starts.get(name, 0) + 1
        count = self._starts[name]
        log_path = self.log_dir / (f'{name}.log' if count == 1 else f'{name}.{count}.log')
        log_file = open(log_path, 'wb')
        try:
            popen = subprocess.Popen(
                argv, env=self.env, stdout=subprocess.PIPE if echo is not None else log_file,
                stderr=subprocess.STDOUT,
                stdin=subprocess.PIPE if stdin_pipe else subprocess.DEVNULL,
                start_new_session=own_session,
                preexec_fn=_die_with_parent if own_session else None)
        except OSError as exc:
            log_file.close()
            raise BringupError(f'cannot start {name} ({argv[0]}): {exc}') from None
        process = ManagedProcess(name, popen, log_path, log_file)
        if echo is not None:
            threading.Thread(target=_copy_output, args=(popen.stdout, log_file, echo, name),
                             daemon=True, name=f'echo-{name}').start()
        self.processes.append(process)
        return process

    def check_alive(self) -> None:
        for process in self.processes:
            code = process.popen.poll()
            if code is not None:
                raise BringupError(f'{process.name} exited with {code}; end of its log '
                                   f'({process.log_path}):\n{process.log_tail()}')

    def stop(self, process: ManagedProcess, timeout_s: float = 10.0) -> int:
        """Stop one process: a stdin pipe is closed first (the simavr harness's clean exit:
        it unlinks its pty and exits 0; it has no SIGINT handler, and a SIGINT inherited as
        ignored would leave it to the SIGTERM half a timeout later), then SIGINT, SIGTERM,
        SIGKILL, each given half of `timeout_s`."""
        popen = process.popen
        if popen.stdin is not None and popen.poll() is None:
            try:
                popen.stdin.close()
                popen.wait(timeout=timeout_s / 2)
            except (OSError, subprocess.TimeoutExpired):
                pass
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
            if popen.poll() is not None:
                break
            popen.send_signal(sig)
            try:
                popen.wait(timeout=timeout_s / 2 if sig != signal.SIGKILL else None)
            except subprocess.TimeoutExpired:
                continue
        if popen.stdin is not None:
            popen.stdin.close()
        process.log_file.close()
        if process in self.processes:
            self.processes.remove(process)
        return int(popen.returncode)

    def signal_stop(self, process: ManagedProcess) -> None:
        """The first step of `stop` without waiting: stdin closed or SIGINT, so several
        processes shut down at once (their interpreter and DDS teardown overlap)."""
        popen = process.popen
        if popen.poll() is not None:
            return
        try:
            if popen.stdin is not None:
                popen.stdin.close()
            else:
                popen.send_signal(signal.SIGINT)
        except OSError:
            pass

    def stop_all(self, timeout_s: float = 10.0) -> None:
        for process in reversed(list(self.processes)):
            self.stop(process, timeout_s)

    def __enter__(self) -> 'ProcessGroup':
        return self

    def __exit__(self, *exc_info) -> None:
        self.stop_all()


MOCK_ODISI_LISTENING = r'mock ODiSI listening on [0-9.]+:(\d+)'


def start_mock_odisi(group: ProcessGroup, parameters: Mapping[str, object] = {}, *,
                     port: int = 0, name: str = 'mock_odisi',
                     timeout_s: float = 30.0,
                     argv: list[str] | None = None,
                     echo: TextIO | None = None) -> tuple[ManagedProcess, int]:
    """Start mock_odisi and return it with the port it bound (read from its log).

    Port 0 (the default) lets the kernel choose; a restart passes the port of the first
    run, so a client configured with it finds the instrument again. `argv` (from
    `node_argv`, the bringup profiles) replaces the default command line; it must end in
    the `port:=` override.
    """
    if argv is None:
        process = group.start_node(name, 'ctsdr_interrogator.mock_odisi_node',
                                   {**parameters, 'port': port})
    else:
        process = group.start(name, argv, echo=echo, own_session=True)
    match = process.wait_for_log(MOCK_ODISI_LISTENING, timeout_s, group.check_alive)
    return process, int(match.group(1))


# --- profiles: `ctsdr bringup sim|lab` ------------------------------------------------------------
#
# One implementation for the console command, the trial runner, the demo and the tests; the
# launch files (launch/rig.launch.py profile:=sim|lab) start the same nodes from the same
# config/*.yaml files.

class ConfigError(BringupError):
    """A profile, a --set override or a parameter file is wrong (exit code 2)."""


class RigFailure(BringupError):
    """The running rig failed; `code` is the exit code `ctsdr bringup` returns."""

    def __init__(self, code: int, message: str) -> None:
        super().__init__(message)
        self.code = code


EXIT_OK = 0
EXIT_CONFIG = 2             # bad profile, --set or parameter file
EXIT_STARTUP = 3            # a node exited or did not appear while starting
EXIT_DRIVE_LOST = 4         # drive_node or the (simulated) device died: never restarted
EXIT_CRASH_LOOP = 5         # a restartable node crashed more than its budget
EXIT_STOP_UNCONFIRMED = 6   # at shutdown drive_node/stop failed (the e-stop was sent instead)
# stop_drive's order: the controlled stop, the e-stop if that is not confirmed
DRIVE_STOP_SERVICES = ('/drive_node/stop', '/drive_node/estop')

PROFILES = ('sim', 'lab')

# Restart policies (docs/bringup.md):
#   never   the drive and the device: a drive_node that died has stopped drill and stage
#           itself (or, after kill -9, the device watchdog did within watchdog_ms); a
#           silent restart would reopen the port and obey whoever was commanding it, hiding a
#           fault somebody must look at. The whole rig stops in the safe order, exit 4.
#   backoff restarted after 0.5, 1, 2, 4, 8 s; more than RESTART_BUDGET crashes within
#           RESTART_WINDOW_S is exit 5. While odisi_node or shape_node is down the
#           supervisor trips on the missing shape; the supervisor's own crash stops the
#           drive first (nothing watches it until the new supervisor is up).
RESTART_BACKOFF_S = (0.5, 1.0, 2.0, 4.0, 8.0)
RESTART_BUDGET = 5
RESTART_WINDOW_S = 60.0


@dataclass(frozen=True)
class NodeSpec:
    name: str                       # node name = config/<name>.yaml = log file name
    module: str                     # python -m module
    restart: str                    # 'never' | 'backoff'
    ros: bool = True                # a ROS node (has a params file, appears on the graph)
    stop_drive_on_crash: bool = False


SIM_STAGE = NodeSpec('sim_stage', 'ctsdr_drive.sim_stage', 'never', ros=False)
FIRMWARE = NodeSpec('firmware', 'firmware/sim harness', 'never', ros=False)
MOCK_ODISI = NodeSpec('mock_odisi', 'ctsdr_interrogator.mock_odisi_node', 'backoff')
BAG_RECORDER = NodeSpec('bag_recorder', 'ctsdr_bag.recorder_node', 'backoff')
SUPERVISOR = NodeSpec('supervisor', 'ctsdr_tools.supervisor_node', 'backoff',
                      stop_drive_on_crash=True)
ODISI_NODE = NodeSpec('odisi_node', 'ctsdr_interrogator.odisi_node', 'backoff')
SHAPE_NODE = NodeSpec('shape_node', 'ctsdr_shape.shape_node', 'backoff')
SHAPE_WORLD = NodeSpec('shape_world', 'ctsdr_tools.world_shape_node', 'backoff')
SIM_ARM = NodeSpec('sim_arm', 'ctsdr_tools.sim_arm', 'backoff')
DRIVE_NODE = NodeSpec('drive_node', 'ctsdr_drive.drive_node', 'never')


def profile_nodes(profile: str, *, firmware: bool = False) -> list[NodeSpec]:
    """The nodes of `profile` in start order (the drive last: everything that watches it
    is up before it can move; it is stopped first)."""
    if profile == 'sim':
        return [FIRMWARE if firmware else SIM_STAGE, MOCK_ODISI, BAG_RECORDER, SUPERVISOR,
                ODISI_NODE, SHAPE_NODE, SHAPE_WORLD, SIM_ARM, DRIVE_NODE]
    if profile == 'lab':
        if firmware:
            raise ConfigError('--firmware is for the sim profile (lab drives the real Nano)')
        return [BAG_RECORDER, SUPERVISOR, ODISI_NODE, SHAPE_NODE, SHAPE_WORLD, DRIVE_NODE]
    raise ConfigError(f'unknown profile {profile!r}; expected one of {", ".join(PROFILES)}')


def config_dir() -> Path:
    """config/ of this checkout, else the installed share/ctsdr/config
    (CTSDR_CONFIG_DIR overrides both)."""
    if os.environ.get('CTSDR_CONFIG_DIR'):
        return Path(os.environ['CTSDR_CONFIG_DIR'])
    here = Path(__file__).resolve().parents[1] / 'config'
    if here.is_dir():
        return here
    try:
        from ament_index_python.packages import get_package_share_directory
        return Path(get_package_share_directory('ctsdr')) / 'config'
    except Exception:   # noqa: BLE001 - no ament index in the venv: say where we looked
        raise ConfigError(f'no config directory: {here} is missing and the ctsdr package '
                          'is not installed; set CTSDR_CONFIG_DIR') from None


def load_params_file(path: Path, node: str) -> dict[str, object]:
    """The ros__parameters of `node` in `path`, checked before any process starts, so a bad
    file is one clear line instead of an rcl traceback in a node's log."""
    import yaml
    try:
        data = yaml.safe_load(path.read_text())
    except OSError as exc:
        raise ConfigError(f'{path}: cannot read ({exc.strerror})') from None
    except yaml.YAMLError as exc:
        raise ConfigError(f'{path}: not valid YAML: {" ".join(str(exc).split())}') from None
    if not isinstance(data, dict) or node not in data:
        raise ConfigError(f'{path}: expected a top-level key {node!r} (the node name)')
    params = data[node].get('ros__parameters') if isinstance(data[node], dict) else None
    if not isinstance(params, dict):
        raise ConfigError(f'{path}: {node}: expected a ros__parameters mapping')
    return params


def parse_overrides(items: list[str], nodes: list[NodeSpec]) -> dict[str, dict[str, str]]:
    """['drive_node.port=/dev/ttyACM0', ...] -> {'drive_node': {'port': '/dev/ttyACM0'}}.

    Values keep ROS's YAML typing (`-p name:=value`). A node outside the profile or a
    parameter its config file does not name is refused (a typo must not be ignored)."""
    known = {spec.name: spec for spec in nodes}
    out: dict[str, dict[str, str]] = {}
    for item in items:
        match = re.fullmatch(r'([A-Za-z_]\w*)\.([A-Za-z_][\w.]*)=(.*)', item, re.S)
        if match is None:
            raise ConfigError(f'--set {item!r}: expected NODE.PARAM=VALUE')
        node, param, value = match.groups()
        if node not in known:
            raise ConfigError(f'--set {item!r}: no node {node!r} in this profile '
                              f'({", ".join(known)})')
        out.setdefault(node, {})[param] = value
    return out


def node_argv(spec: NodeSpec, config: Path, overrides: Mapping[str, str],
              extra: Mapping[str, object] = {}) -> list[str]:
    """python -m MODULE --ros-args -r __node:=NAME --params-file config/NAME.yaml -p ..."""
    args = [sys.executable, '-m', spec.module, '--ros-args', '-r', f'__node:={spec.name}',
            '--params-file', str(config)]
    args += ros_parameter_args(extra)
    for name, value in overrides.items():
        args += ['-p', f'{name}:={value}']
    return args


@dataclass
class _Running:
    spec: NodeSpec
    argv: list[str]
    process: ManagedProcess
    crashes: list[float] = field(default_factory=list)
    restart_at: float = math.inf


class Rig:
    """A profile's nodes as processes: start, watch (restart policy), safe shutdown.

    with Rig('sim', log_dir=...) as rig:   # started, every ROS node on the graph
        rig.poll()                          # raises RigFailure when the policy says stop
    """

    def __init__(self, profile: str, *, log_dir: Path, overrides: Sequence[str] = (),
                 firmware: bool = False, echo: TextIO | None = None,
                 env: Mapping[str, str] | None = None, config: Path | None = None,
                 ready_timeout_s: float = 60.0, firmware_build_dir: Path | None = None,
                 log: Callable[[str], None] | None = None) -> None:
        self.profile = profile
        self.nodes = profile_nodes(profile, firmware=firmware)
        self.overrides = parse_overrides(list(overrides), self.nodes)
        self.config = config or config_dir()
        self.log_dir = log_dir
        self.echo = echo
        self.ready_timeout_s = ready_timeout_s
        self.firmware_build_dir = firmware_build_dir or (log_dir / 'firmware-build')
        self._log = log or (lambda text: print(f'[bringup] {text}', file=echo or sys.stderr,
                                               flush=True))
        self.params: dict[str, dict[str, object]] = {}
        for spec in self.nodes:           # every file checked before anything starts
            if spec.ros:
                path = self.config / f'{spec.name}.yaml'
                self.params[spec.name] = load_params_file(path, spec.name)
                for name in self.overrides.get(spec.name, {}):
                    if name not in self.params[spec.name]:
                        raise ConfigError(f'--set {spec.name}.{name}: {path} has no parameter '
                                          f'{name!r} (known: {", ".join(self.params[spec.name])})')
        self.group = ProcessGroup(log_dir, env=env)
        self.running: dict[str, _Running] = {}
        self.mock_port: int | None = None
        self.stage_port: str | None = None
        self.stopped_drive_for: list[str] = []
        self._context = None
        self._ros = None
        self._drive_clients: dict = {}
        self._diagnostics_seen: dict[str, float] = {}     # status name -> when last heard

    # -- start ----------------------------------------------------------------------------------
    def _params_path(self, spec: NodeSpec) -> Path:
        return self.config / f'{spec.name}.yaml'

    def _start(self, spec: NodeSpec, argv: list[str], **kwargs) -> ManagedProcess:
        process = self.group.start(spec.name, argv, echo=self.echo, own_session=True, **kwargs)
        self.running[spec.name] = _Running(spec, argv, process)
        return process

    def start(self) -> None:
        try:
            # Our own participant exists before any node, so each node meets it while it
            # starts: a participant that joins a running rig makes every node's DDS open a
            # shared-memory port to it, which on a loaded machine holds that node's sends
            # (and, through rclpy, its whole interpreter) for up to a third of a second
            # (docs/bringup.md, "One participant for the rig's clients").
            self._ros_node()
            for spec in self.nodes:
                self._start_one(spec)
            self._wait_ready()
        except RigFailure:
            raise
        except BringupError as exc:
            raise RigFailure(EXIT_CONFIG if isinstance(exc, ConfigError) else EXIT_STARTUP,
                             str(exc)) from None

    def _start_one(self, spec: NodeSpec) -> None:
        over = dict(self.overrides.get(spec.name, {}))
        if spec is SIM_STAGE:
            self.stage_port = str(over.get('link', self.log_dir / 'ttyCTSDR'))
            argv = [sys.executable, '-m', spec.module, '--config',
                    str(self.config / 'sim_stage.yaml'), '--link', self.stage_port]
            if 'start_mm' in over:
                argv += ['--start-mm', str(over['start_mm'])]
            self._start(spec, argv)
            self._wait_path(Path(self.stage_port), spec.name)
        elif spec is FIRMWARE:
            from ctsdr_tools.firmware_sim import build_firmware, firmware_missing
            missing = firmware_missing()
            if missing:
                raise ConfigError(f'--firmware: {missing}')
            self._log(f'building the sketch and the simavr harness in {self.firmware_build_dir}')
            build = build_firmware(self.firmware_build_dir)
            self.stage_port = str(self.log_dir / 'ttyFIL')
            self._start(spec, build.argv(self.stage_port), stdin_pipe=True)
            self._wait_path(Path(self.stage_port), spec.name)
        elif spec is MOCK_ODISI:
            port = int(over.pop('port', 0))
            argv = node_argv(spec, self._params_path(spec), over, {'port': port})
            process, self.mock_port = start_mock_odisi(self.group, argv=argv, echo=self.echo,
                                                       timeout_s=self.ready_timeout_s)
            # a restart binds the same port, so odisi_node finds the instrument again
            argv = node_argv(spec, self._params_path(spec), over, {'port': self.mock_port})
            self.running[spec.name] = _Running(spec, argv, process)
            self._log(f'mock_odisi listening on port {self.mock_port}')
        else:
            extra: dict[str, object] = {}
            if spec is ODISI_NODE and self.mock_port is not None:
                extra = {'host': '127.0.0.1', 'port': self.mock_port}
            if spec is DRIVE_NODE and self.stage_port is not None:
                extra = {'port': self.stage_port}
            for name in list(extra):
                if name in over:
                    del extra[name]
            self._start(spec, node_argv(spec, self._params_path(spec), over, extra))

    def _wait_path(self, path: Path, name: str, timeout_s: float = 20.0) -> None:
        deadline = time.monotonic() + timeout_s
        while not path.exists():
            self._check_startup()
            if time.monotonic() > deadline:
                raise BringupError(f'{name}: {path} did not appear within {timeout_s:.0f} s')
            time.sleep(0.05)

    def _check_startup(self) -> None:
        for run in self.running.values():
            code = run.process.popen.poll()
            if code is not None:
                raise RigFailure(EXIT_STARTUP, f'{run.spec.name} exited with {code} while '
                                 f'starting; end of its log ({run.process.log_path}):\n'
                                 f'{run.process.log_tail()}')

    def _ros_node(self):
        if self._ros is None:
            import rclpy
            from rclpy.context import Context
            self._context = Context()
            from rclpy.signals import SignalHandlerOptions
            # our own SIGINT handling: a Ctrl-C must still reach the safe shutdown
            domain = self.group.env.get('ROS_DOMAIN_ID')    # the nodes' domain, not ours
            rclpy.init(context=self._context, args=[],
                       domain_id=int(domain) if domain else None,
                       signal_handler_options=SignalHandlerOptions.NO)
            self._ros = rclpy.create_node('ctsdr_bringup', context=self._context,
                                          start_parameter_services=False)
            from rclpy.executors import SingleThreadedExecutor
            self._executor = SingleThreadedExecutor(context=self._context)
            self._executor.add_node(self._ros)
            # The stop clients exist from start-up on, so DDS has matched them with
            # drive_node's services long before a shutdown or a crash needs them: a client
            # made at that moment races its first contact against stop_drive's timeout.
            from std_srvs.srv import Trigger
            self._drive_clients = {service: self._ros.create_client(Trigger, service)
                                   for service in DRIVE_STOP_SERVICES}
            # Every node's /diagnostics, on a thread of their own: who reports, and with it
            # that every node has sent to this participant (its port is open).
            from diagnostic_msgs.msg import DiagnosticArray
            from rclpy.qos import QoSProfile, ReliabilityPolicy

            from ctsdr_shape.ros_node import SubscriptionServer
            self._diagnostics = SubscriptionServer(self._ros, name='bringup-diagnostics')
            self._diagnostics.add(DiagnosticArray, '/diagnostics', self._on_diagnostics,
                                  QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE),
                                  raw=False)
            self._diagnostics.start()
        return self._ros

    @property
    def context(self):
        """The rig's rclpy Context (one DDS participant for bringup and the trial runner)."""
        self._ros_node()
        return self._context

    def _on_diagnostics(self, msg) -> None:
        now = time.monotonic()
        for status in msg.status:
            self._diagnostics_seen[status.name] = now

    def _heard_from_every_node(self) -> bool:
        """A /diagnostics status from as many sources as /diagnostics has publishers."""
        assert self._ros is not None
        publishers = self._ros.count_publishers('/diagnostics')
        return publishers > 0 and len(self._diagnostics_seen) >= publishers

    def _wait_ready(self) -> None:
        """Until every ROS node of the profile is on the graph (or one died)."""
        node = self._ros_node()
        wanted = {spec.name for spec in self.nodes if spec.ros}
        deadline = time.monotonic() + self.ready_timeout_s
        while True:
            self._check_startup()
            missing = wanted - set(node.get_node_names())
            if not missing and self._heard_from_every_node():
                self._log(f'{self.profile}: all {len(self.nodes)} processes up '
                          f'(logs in {self.log_dir})')
                return
            if time.monotonic() > deadline:
                if missing:
                    raise RigFailure(EXIT_STARTUP, f'not on the ROS graph within '
                                     f'{self.ready_timeout_s:.0f} s: {", ".join(sorted(missing))}')
                raise RigFailure(EXIT_STARTUP, f'no /diagnostics within '
                                 f'{self.ready_timeout_s:.0f} s from every node (heard: '
                                 f'{", ".join(sorted(self._diagnostics_seen)) or "none"})')
            time.sleep(0.1)

    # -- watch ----------------------------------------------------------------------------------
    def poll(self) -> None:
        """Apply the restart policy to processes that exited; RigFailure when it says stop."""
        now = time.monotonic()
        for run in list(self.running.values()):
            code = run.process.popen.poll()
            if code is None:
                continue
            if run.restart_at == math.inf:          # just found dead
                tail = run.process.log_tail()
                if run.spec.restart == 'never':
                    raise RigFailure(EXIT_DRIVE_LOST, f'{run.spec.name} exited with {code}: not '
                                     f'restarted (policy: a dead drive must be looked at); end '
                                     f'of its log ({run.process.log_path}):\n{tail}')
                if run.spec.stop_drive_on_crash:
                    self._log(f'{run.spec.name} died: drill and stage stopped before it restarts')
                    self.stopped_drive_for.append(run.spec.name)
                    self.stop_drive()
                run.crashes = [t for t in run.crashes if now - t < RESTART_WINDOW_S] + [now]
                if len(run.crashes) > RESTART_BUDGET:
                    raise RigFailure(EXIT_CRASH_LOOP, f'{run.spec.name} crashed '
                                     f'{len(run.crashes)} times within {RESTART_WINDOW_S:.0f} s; '
                                     f'end of its log:\n{tail}')
                delay = RESTART_BACKOFF_S[min(len(run.crashes), len(RESTART_BACKOFF_S)) - 1]
                run.restart_at = now + delay
                self._log(f'{run.spec.name} exited with {code}; restart {len(run.crashes)} in '
                          f'{delay:.1f} s (log {run.process.log_path})')
                continue
            if now < run.restart_at:
                continue
            # due: restart with the same command line
            self.group.stop(run.process)
            run.process = self.group.start(run.spec.name, run.argv, echo=self.echo,
                                           own_session=True)
            run.restart_at = math.inf
            self._log(f'{run.spec.name} restarted (log {run.process.log_path})')

    def remember_parameters(self, name: str, parameters: Mapping[str, str]) -> None:
        """Keep these parameters (already set on the running node) for its next start: a
        node restarted after a crash comes back with them, not with its file's values."""
        run = self.running[name]
        for key, value in parameters.items():
            run.argv += ['-p', f'{key}:={value}']

    def restarts(self, name: str) -> int:
        return len(self.running[name].crashes) if name in self.running else 0

    # -- stop -----------------------------------------------------------------------------------
    def stop_drive(self, timeout_s: float = 3.0) -> bool:
        """drive_node/stop (drill off, stage stopped); the e-stop if that is not confirmed.
        True when the stop was confirmed."""
        run = self.running.get('drive_node')
        if run is None or run.process.popen.poll() is not None:
            return False
        from std_srvs.srv import Trigger
        self._ros_node()
        for service in DRIVE_STOP_SERVICES:
            client = self._drive_clients[service]
            if not client.wait_for_service(timeout_sec=timeout_s):
                self._log(f'{service}: not available')
                continue
            future = client.call_async(Trigger.Request())
            self._executor.spin_until_future_complete(future, timeout_sec=timeout_s)
            result = future.result() if future.done() else None
            if not future.done():
                client.remove_pending_request(future)
            if result is not None and result.success:
                self._log(f'{service}: {result.message}')
                return service.endswith('/stop')
            self._log(f'{service}: {result.message if result else "no answer"}')
        return False

    def shutdown(self) -> int:
        """The safe order: drive_node/stop, drive_node, supervisor, the others (signalled
        together, waited for in reverse start order), the recorder last (it records the
        stop). Returns EXIT_OK or EXIT_STOP_UNCONFIRMED."""
        code = EXIT_OK
        if 'drive_node' in self.running:
            try:
                confirmed = self.stop_drive()
            except Exception as exc:   # noqa: BLE001 - the nodes must still be stopped
                self._log(f'drive_node/stop failed: {exc!r}')
                confirmed = False
            if not confirmed and self._drive_alive():
                code = EXIT_STOP_UNCONFIRMED
        order = [name for name in reversed(list(self.running)) if name != 'bag_recorder']
        # the drive first (stopped, then its process); then the supervisor, whose job ended
        # with the drive and which would otherwise trip on the sensing chain going down
        for first in ('supervisor', 'drive_node'):
            if first in order:
                order.remove(first)
                order.insert(0, first)
        if 'bag_recorder' in self.running:
            order.append('bag_recorder')
        self.stop_order = order
        # once the drive and the supervisor are down, the others have nothing left to stop
        # safely: they get their SIGINT together, then are waited for (and escalated) in
        # order; their shutdowns overlap instead of adding up
        others = [name for name in order if name not in ('drive_node', 'supervisor',
                                                          'bag_recorder')]
        for name in order:
            if others and name == others[0]:
                for other in others:
                    self.group.signal_stop(self.running[other].process)
            run = self.running.pop(name)
            try:
                self.group.stop(run.process)
                self._log(f'{name} stopped')
            except Exception as exc:   # noqa: BLE001 - every other node must still stop
                self._log(f'{name}: stop failed: {exc!r}')
        self.group.stop_all()
        if self._ros is not None:
            self._diagnostics.stop()
            self._executor.shutdown()
            self._ros.destroy_node()
            self._context.try_shutdown()
            self._ros = None
        return code

    def _drive_alive(self) -> bool:
        run = self.running.get('drive_node')
        return run is not None and run.process.popen.poll() is None

    def __enter__(self) -> 'Rig':
        try:
            self.start()
        except BaseException:
            self.shutdown()
            raise
        return self

    def __exit__(self, *exc_info) -> None:
        self.shutdown()


# --- the `ctsdr bringup` verb ---------------------------------------------------------------------

def add_arguments(parser) -> None:
    parser.add_argument('profile', choices=PROFILES, help='sim: simulated stage, mock ODiSI and '
                        'arm; lab: the ODiSI PC and the drive Nano')
    parser.add_argument('--firmware', action='store_true',
                        help='sim: the real sketch under simavr instead of sim_stage')
    parser.add_argument('--set', dest='overrides', action='append', default=[],
                        metavar='NODE.PARAM=VALUE', help='override a parameter of '
                        'config/NODE.yaml (repeatable), e.g. drive_node.port=/dev/ttyACM0')
    parser.add_argument('--log-dir', type=Path, default=None,
                        help='one log file per node (default out/bringup-PROFILE-TIME)')
    parser.add_argument('--quiet', action='store_true',
                        help='node output only in the log files, not on the console')


def run(args) -> int:
    log_dir = args.log_dir or Path('out') / f'bringup-{args.profile}-{time.strftime("%Y%m%d-%H%M%S")}'
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        rig = Rig(args.profile, log_dir=log_dir, overrides=args.overrides,
                  firmware=args.firmware, echo=None if args.quiet else sys.stdout)
    except ConfigError as exc:
        print(f'ctsdr bringup: {exc}', file=sys.stderr)
        return EXIT_CONFIG
    code = EXIT_OK
    try:
        rig.start()
        rig._log('running; Ctrl-C stops drill and stage first, then the nodes')
        while not stop.wait(0.1):
            rig.poll()
    except RigFailure as exc:
        print(f'ctsdr bringup: {exc}', file=sys.stderr, flush=True)
        code = exc.code
    finally:
        stop_code = rig.shutdown()
    return code or stop_code
