"""launch/rig.launch.py and config/ctsdr.rviz agree with `ctsdr bringup` (parsed here: the
venv has no `launch`; where it is importable the description is also built)."""
from __future__ import annotations

import ast
import importlib.util

import pytest
import yaml
from conftest import REPO_ROOT

from ctsdr_tools.bringup import profile_nodes

LAUNCH = REPO_ROOT / 'launch' / 'rig.launch.py'


def _launched_nodes() -> dict[str, str]:
    """name -> 'sim' (conditional on the sim profile) or 'all', from the node(...) calls."""
    tree = ast.parse(LAUNCH.read_text())
    out: dict[str, str] = {}
    for call in ast.walk(tree):
        if isinstance(call, ast.Call) and getattr(call.func, 'id', '') == 'node':
            name = call.args[0].value
            sim_only = any(k.arg == 'condition' and getattr(k.value, 'id', '') == 'is_sim'
                           for k in call.keywords)
            out[name] = 'sim' if sim_only else 'all'
    return out


def test_rig_launch_starts_the_bringup_profiles_from_the_same_yaml() -> None:
    launched = _launched_nodes()
    lab = {spec.name for spec in profile_nodes('lab')}
    sim = {spec.name for spec in profile_nodes('sim') if spec.ros}
    assert {n for n, where in launched.items() if where == 'all'} == lab
    assert set(launched) == sim
    for name in launched:
        assert (REPO_ROOT / 'config' / f'{name}.yaml').is_file(), name
    text = LAUNCH.read_text()
    assert "'profile'" in text and 'ctsdr.rviz' in text and "'sim_stage'" in text


def test_rviz_config_shows_every_shape_topic() -> None:
    config = yaml.safe_load((REPO_ROOT / 'config' / 'ctsdr.rviz').read_text())
    manager = config['Visualization Manager']
    topics = {d['Topic']['Value'] for d in manager['Displays'] if 'Topic' in d}
    assert topics == {'/shape', '/planned_shape', '/tip', '/shape_markers', '/shape_world',
                      '/tip_world'}
    assert manager['Global Options']['Fixed Frame'] == 'world'


@pytest.mark.skipif(importlib.util.find_spec('launch_ros') is None,
                    reason='launch is importable only on a native ROS 2 install')
def test_rig_launch_builds_a_description() -> None:    # pragma: no cover - native only
    spec = importlib.util.spec_from_file_location('rig_launch', LAUNCH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert module.generate_launch_description().entities
