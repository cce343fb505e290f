"""shape_node's parameters from text: the bag's recorded values, a parameter YAML, --param.

One parsing for every offline verb that runs shape_node's code (`ctsdr reprocess`,
`ctsdr evaluate`, `plot`, `export`, `calibrate --in-situ`): names must be shape_node's,
values are converted to the type shape_node declares (a wrong one is a BagError naming
it), so an offline run holds exactly the values a live node would accept.
"""
from __future__ import annotations

import ast
from pathlib import Path

import yaml

from ctsdr_bag.errors import BagError
from ctsdr_shape.shape_config import default_values

__all__ = ['cli_values', 'default_values', 'params_file_values', 'recorded_values']


def _typed(name: str, text: object, like: object) -> object:
    """A value from text, of the type shape_node declares for `name`."""
    if not isinstance(text, str):
        value = text
    elif isinstance(like, bool):
        if text.lower() not in ('true', 'false'):
            raise BagError(f'parameter {name}={text!r}: expected true or false')
        value = text.lower() == 'true'
    elif isinstance(like, str):
        value = text
    else:
        try:
            value = float(text) if isinstance(like, float) else int(text)
        except ValueError:
            raise BagError(f'parameter {name}={text!r}: expected {type(like).__name__}') from None
    if isinstance(like, float) and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if type(value) is not type(like):
        raise BagError(f'parameter {name}={value!r}: expected {type(like).__name__}')
    return value


def recorded_values(text: str) -> dict[str, object]:
    """The recorder's 'name: repr' lines -> values (unknown names are ignored)."""
    defaults = default_values()
    values: dict[str, object] = {}
    for line in text.splitlines():
        name, sep, value = line.partition(': ')
        if not sep or name not in defaults:
            continue
        try:
            values[name] = _typed(name, ast.literal_eval(value), defaults[name])
        except (ValueError, SyntaxError, BagError):
            continue
    return values


def params_file_values(path: str | Path) -> dict[str, object]:
    """shape_node's keys from a ROS parameter YAML (`<node>: ros__parameters: ...`)."""
    try:
        data = yaml.safe_load(Path(path).read_text(encoding='utf-8'))
    except OSError as exc:
        raise BagError(f'{path}: cannot read: {exc.strerror}') from None
    except yaml.YAMLError as exc:
        raise BagError(f'{path}: not YAML: {str(exc).splitlines()[0]}') from None
    defaults = default_values()
    found: dict[str, object] = {}
    if isinstance(data, dict):
        for node in data.values():
            params = node.get('ros__parameters') if isinstance(node, dict) else None
            if isinstance(params, dict):
                for name, value in params.items():
                    if name not in defaults:
                        raise BagError(f'{path}: {name!r} is not a shape_node parameter')
                    found[name] = _typed(name, value, defaults[name])
    if not found:
        raise BagError(f'{path}: no `<node>: ros__parameters:` mapping with shape_node keys')
    return found


def cli_values(items: list[str]) -> dict[str, object]:
    defaults = default_values()
    values: dict[str, object] = {}
    for item in items:
        name, sep, text = item.partition('=')
        if not sep:
            raise BagError(f'--param {item!r}: expected NAME=VALUE')
        if name not in defaults:
            raise BagError(f'--param {name!r}: not a shape_node parameter; expected one of '
                           f'{", ".join(sorted(defaults))}')
        values[name] = _typed(name, text, defaults[name])
    return values
