"""Bringing up the rig's nodes as processes without `ros2 launch` (the venv has no launch).

Native ROS installs use the launch files in `launch/`; the venv path (demo, trial
automation, tests) uses `ProcessGroup`, which starts each node as its own process with
`--ros-args`, keeps one log file per node, reports a node that died with the end of its
log, and stops them in reverse order (SIGINT, then SIGTERM, then SIGKILL) so that the
drive, started first, is stopped last, after everything that could command it.
"""
from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Callable, Mapping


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

    def start(self, name: str, argv: list[str]) -> ManagedProcess:
        # A node started again (e.g. the interrogator after a tube swap) keeps the earlier
        # run's log: name.log, name.2.log, ...
        self._starts[name] = self._starts.get(name, 0) + 1
        count = self._starts[name]
        log_path = self.log_dir / (f'{name}.log' if count == 1 else f'{name}.{count}.log')
        log_file = open(log_path, 'wb')
        try:
            popen = subprocess.Popen(argv, env=self.env, stdout=log_file,
                                     stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        except OSError as exc:
            log_file.close()
            raise BringupError(f'cannot start {name} ({argv[0]}): {exc}') from None
        process = ManagedProcess(name, popen, log_path, log_file)
        self.processes.append(process)
        return process

    def check_alive(self) -> None:
        for process in self.processes:
            code = process.popen.poll()
            if code is not None:
                raise BringupError(f'{process.name} exited with {code}; end of its log '
                                   f'({process.log_path}):\n{process.log_tail()}')

    def stop(self, process: ManagedProcess, timeout_s: float = 10.0) -> int:
        popen = process.popen
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
            if popen.poll() is not None:
                break
            popen.send_signal(sig)
            try:
                popen.wait(timeout=timeout_s / 2 if sig != signal.SIGKILL else None)
            except subprocess.TimeoutExpired:
                continue
        process.log_file.close()
        if process in self.processes:
            self.processes.remove(process)
        return int(popen.returncode)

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
                     timeout_s: float = 30.0) -> tuple[ManagedProcess, int]:
    """Start mock_odisi and return it with the port it bound (read from its log).

    Port 0 (the default) lets the kernel choose; a restart passes the port of the first
    run, so a client configured with it finds the instrument again.
    """
    process = group.start_node(name, 'ctsdr_interrogator.mock_odisi_node',
                               {**parameters, 'port': port})
    match = process.wait_for_log(MOCK_ODISI_LISTENING, timeout_s, group.check_alive)
    return process, int(match.group(1))
