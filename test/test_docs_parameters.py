"""The parameter tables of docs/ name every parameter a node declares, with its default.

Clients and launch files are written from these tables alone; a parameter added, renamed
or re-defaulted in code but not in its table is a silent lie. Checked: shape_node
(docs/shape.md, against the ROS-free table `SHAPE_PARAMETERS` and config/shape_node.yaml),
bag_recorder (docs/bags.md) and the supervisor (docs/safety.md, and its config), against
the parameters the node declares.
"""
from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import yaml

REPO_ROOT = Path(__file__).resolve().parents[1]
ROS_OWN = {'use_sim_time', 'start_type_description_service'}


def doc_table(doc: str, heading: str) -> dict[str, Any]:
    """name -> default of the first `| parameter | default | ... |` table after `heading`.

    A row may list several names with as many comma-separated defaults, or one for all."""
    text = (REPO_ROOT / 'docs' / doc).read_text()
    start = text.index(heading)
    rows = text[text.index('| parameter | default |', start):].split('\n\n', 1)[0]
    table: dict[str, Any] = {}
    for row in rows.splitlines()[2:]:
        cells = [c.strip() for c in row.strip('|').split('|')]
        names = re.findall(r'`([^`]+)`', cells[0])
        default = cells[1]
        values = [v.strip() for v in default.split(',')] if len(names) > 1 else [default]
        if len(values) == 1:
            values *= len(names)            # one default shared by every name of the row
        assert len(values) == len(names), row
        for name, value in zip(names, values):
            table[name] = value
    return table


def as_value(text: str) -> Any:
    value = yaml.safe_load(text.strip('`'))
    if isinstance(value, str):
        try:
            return float(value)         # YAML 1.1 reads '1e-5' (no dot) as a string
        except ValueError:
            pass
    return value


def test_shape_node_table_matches_the_code_and_config() -> None:
    from ctsdr_shape.shape_config import SHAPE_PARAMETERS
    documented = {name: as_value(v) for name, v in
                  doc_table('shape.md', '## Shape reconstruction').items()}
    declared = {name: default for name, default, _ in SHAPE_PARAMETERS}
    assert documented == declared
    config = yaml.safe_load((REPO_ROOT / 'config' / 'shape_node.yaml').read_text())
    assert config['shape_node']['ros__parameters'] == declared


def test_bag_recorder_table_matches_the_node() -> None:
    import rclpy

    from ctsdr_bag.recorder_node import BagRecorderNode
    raw = doc_table('bags.md', '## bag_recorder')
    documented: dict[str, Any] = {}
    for name, text in raw.items():
        if name == 'topics':        # "the suite's: `strain tare ...`"
            documented[name] = re.search(r'`([^`]+)`', text).group(1).split()
        else:
            documented[name] = as_value(text)
    context = rclpy.Context()
    rclpy.init(context=context)
    try:
        node = BagRecorderNode(context=context, parameter_overrides=[
            rclpy.parameter.Parameter('autostart', value=False)])
        try:
            declared = {name: p.value for name, p in node._parameters.items()
                        if name not in ROS_OWN}
        finally:
            node.destroy_node()
    finally:
        rclpy.shutdown(context=context)
    declared['autostart'] = True        # overridden above so no bag is written
    assert {k: list(v) if isinstance(v, (list, tuple)) else v for k, v in declared.items()} \
        == documented


def test_supervisor_table_matches_the_node_and_config() -> None:
    import rclpy

    from ctsdr_tools.supervisor_node import SupervisorNode
    documented = {name: as_value(v) for name, v in
                  doc_table('safety.md', '## Supervisor').items()}
    context = rclpy.Context()
    rclpy.init(context=context)
    try:
        node = SupervisorNode(context=context)
        try:
            declared = {name: p.value for name, p in node._parameters.items()
                        if name not in ROS_OWN}
        finally:
            node.destroy_node()
    finally:
        rclpy.shutdown(context=context)
    assert declared == documented
    config = yaml.safe_load((REPO_ROOT / 'config' / 'supervisor.yaml').read_text())
    assert config['supervisor']['ros__parameters'] == declared
