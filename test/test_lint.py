"""Lint and type gate: `ruff check` and `mypy` must be clean, configured in pyproject.toml.

A `# noqa` for a linter that never runs is noise, and a type error nobody runs mypy on is
found in the field: `_enum()` returned a bare IntEnum, so every decoded Status carried an
untyped state. Both tools run here as subprocesses with the executables of the venv that
runs pytest (next to sys.executable), on the whole checkout, so a finding fails the suite
and prints where it is. mypy keeps its cache in the checkout's .mypy_cache (git-ignored),
so a re-run with few changes takes a couple of seconds.
"""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from conftest import REPO_ROOT


def _tool(name: str) -> Path:
    exe = Path(sys.executable).with_name(name)
    if not exe.exists():
        pytest.skip(f'{name} is not installed next to {sys.executable}: '
                    'pip install -r requirements-test.txt')
    return exe


def _run(args: list[str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run(args, cwd=REPO_ROOT, capture_output=True, text=True, timeout=300)


def test_ruff_check_is_clean() -> None:
    result = _run([str(_tool('ruff')), 'check', '--no-fix', '--output-format', 'concise', '.'])
    print(result.stdout, result.stderr)
    assert result.returncode == 0, f'ruff findings:\n{result.stdout}{result.stderr}'


@pytest.mark.timeout(600)    # a cold cache on a loaded 2-core box: minutes, not the usual 10 s
def test_mypy_is_clean() -> None:
    # packages, cache dir and per-module options come from pyproject.toml
    result = _run([str(_tool('mypy')), '--config-file', 'pyproject.toml'])
    print(result.stdout, result.stderr)
    assert result.returncode == 0, f'mypy findings:\n{result.stdout}{result.stderr}'
