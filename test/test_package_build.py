"""Native ROS users must be able to `colcon build` the package: build it and check the tree."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import REPO_ROOT

pytestmark = pytest.mark.slow

EXECUTABLES = ('ctsdr', 'shape_node', 'odisi_node', 'mock_odisi', 'drive_node', 'sim_stage',
               'bag_recorder', 'bag_player')


def test_colcon_build_install_tree(tmp_path: Path) -> None:
    colcon = Path(sys.executable).with_name('colcon')
    if not colcon.exists():
        pytest.fail('colcon is not installed in the venv: run scripts/bootstrap.sh --test')
    src = tmp_path / 'ws' / 'src' / 'ctsdr'
    shutil.copytree(REPO_ROOT, src, ignore=shutil.ignore_patterns(
        '.venv', '.git', 'build', 'install', 'log', '__pycache__', '*.egg-info', '.hypothesis',
        '.pytest_cache'))
    env = dict(os.environ, PATH=f'{colcon.parent}{os.pathsep}{os.environ["PATH"]}')
    result = subprocess.run([str(colcon), 'build', '--event-handlers', 'console_direct-'],
                            cwd=tmp_path / 'ws', env=env, capture_output=True, text=True,
                            timeout=300)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    install = tmp_path / 'ws' / 'install' / 'ctsdr'
    for name in EXECUTABLES:
        exe = install / 'lib' / 'ctsdr' / name
        assert exe.is_file() and os.access(exe, os.X_OK), f'missing executable {exe}'
    share = install / 'share'
    assert (share / 'ament_index' / 'resource_index' / 'packages' / 'ctsdr').is_file()
    assert (share / 'ctsdr' / 'package.xml').is_file()
    configs = {p.name for p in (share / 'ctsdr' / 'config').glob('*.yaml')}
    assert 'shape_node.yaml' in configs
    for launch_file in ('shape', 'drive', 'interrogator', 'rig'):
        assert (share / 'ctsdr' / 'launch' / f'{launch_file}.launch.py').is_file()
    site = next((install / 'lib').glob('python3*/site-packages'))
    assert (site / 'ctsdr_shape' / 'data' / 'paper_calibration.yaml').is_file()
    # the installed entry point runs from the install tree, not from this checkout
    run = subprocess.run([str(install / 'lib' / 'ctsdr' / 'ctsdr'), '--help'],
                         env=dict(env, PYTHONPATH=str(site)), capture_output=True, text=True,
                         timeout=60, cwd=tmp_path)
    assert run.returncode == 0 and 'calibrate' in run.stdout, run.stderr


def test_launch_files_are_valid_python_with_a_description() -> None:
    # `launch` is not on PyPI, so the files cannot run here; at least they must parse and
    # define the entry point ros2 launch calls.
    import ast
    for path in sorted((REPO_ROOT / 'launch').glob('*.launch.py')):
        tree = ast.parse(path.read_text(), filename=str(path))
        names = {node.name for node in tree.body if isinstance(node, ast.FunctionDef)}
        assert 'generate_launch_description' in names, path.name
