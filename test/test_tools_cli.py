"""The `ctsdr` command: every registered subcommand follows the one rule of ctsdr_tools/cli.py."""
from __future__ import annotations

import ast
import importlib
import importlib.util
from pathlib import Path

import pytest

from ctsdr_tools import cli

WINGS = {'ctsdr_shape', 'ctsdr_interrogator', 'ctsdr_drive'}
# what each wing may import (README "Layout"): the shared domain, never each other
WING_MAY_IMPORT = {'ctsdr_shape': {'ctsdr_shape'},
                   'ctsdr_interrogator': {'ctsdr_interrogator', 'ctsdr_shape'},
                   'ctsdr_drive': {'ctsdr_drive', 'ctsdr_shape'}}


def _own_imports(module: str) -> set[str]:
    path = Path(importlib.util.find_spec(module).origin)
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {a.name.split('.')[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split('.')[0])
    return {n for n in names if n.startswith('ctsdr_')}


@pytest.mark.parametrize('cmd', cli.SUBCOMMANDS, ids=lambda c: c.name)
def test_each_subcommand_has_the_verb_shape_and_sits_where_the_rule_says(cmd, capsys):
    module = importlib.import_module(cmd.module)
    assert callable(module.add_arguments) and callable(module.run), cmd.module
    package = cmd.module.split('.')[0]
    imports = _own_imports(cmd.module)
    # a tool inside a wing uses that wing only (and what the wing may import); one that
    # spans wings (the demo starts nodes of all three) or writes bags sits above them
    assert package in WINGS | {'ctsdr_tools', 'ctsdr_bag'}, cmd.module
    if package in WINGS:
        assert imports <= WING_MAY_IMPORT[package], (cmd.module, imports)
    with pytest.raises(SystemExit) as info:
        cli.main([cmd.name, '--help'])
    assert info.value.code == 0
    assert f'usage: ctsdr {cmd.name}' in capsys.readouterr().out


@pytest.mark.parametrize('cmd', [c for c in cli.SUBCOMMANDS if c.module.startswith('ctsdr_bag')]
                         + [cli.Subcommand('calibrate', cli.IN_SITU_MODULE, '')],
                         ids=lambda c: c.module)
def test_bag_verbs_live_in_ctsdr_bag_verbs_and_their_cores_take_no_cli(cmd) -> None:
    # one rule for the glue: argparse in ctsdr_bag/verbs/, the cores free of it and of rclpy
    assert cmd.module.startswith('ctsdr_bag.verbs.'), cmd.module
    for path in Path(importlib.util.find_spec('ctsdr_bag').origin).parent.glob('*.py'):
        if path.stem.endswith('_node') or path.stem == 'bench':
            continue          # ROS entry points and the benchmark script have a main
        tree = ast.parse(path.read_text())
        imported = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
        defined = {n.name for n in tree.body if isinstance(n, ast.FunctionDef)}
        assert 'argparse' not in imported and not {'add_arguments', 'main'} & defined, path


def test_calibrate_in_situ_is_routed_to_the_bag_verb(capsys) -> None:
    with pytest.raises(SystemExit) as info:
        cli.main(['calibrate', '--in-situ', '--help'])
    assert info.value.code == 0
    out = capsys.readouterr().out
    assert 'usage: ctsdr calibrate' in out and '--in-situ' in out and 'BAG' in out


def test_an_unknown_command_names_the_known_ones(capsys):
    with pytest.raises(SystemExit):
        cli.main(['nonsense'])
    err = capsys.readouterr().err
    assert all(cmd.name in err for cmd in cli.SUBCOMMANDS)
