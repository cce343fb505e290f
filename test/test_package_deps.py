"""Every import the package makes is declared: package.xml (rosdep) and requirements.txt (pip).

A native install resolves dependencies from package.xml alone (`rosdep install`), the
venv from requirements.txt alone. orjson was imported unconditionally but declared in
neither place rosdep reads, so odisi_node died with ModuleNotFoundError on the README's
rosdep + colcon route. This test walks the source with `ast` and fails on any import
that is not in DEPENDENCIES below, or whose key is missing from package.xml or
requirements*.txt. Our own packages are found, not listed: any top-level directory
with an `__init__.py` (a future `ctsdr_bag/` included).
"""
from __future__ import annotations

import ast
import re
import sys
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import NamedTuple

from conftest import REPO_ROOT

COMMON_INTERFACES = 'ros-jazzy-common-interfaces'
NATIVE_ONLY = None   # no PyPI wheel; only `ros2 launch` on a native install imports it


class Dependency(NamedTuple):
    rosdep: str | None     # exec_depend (or test_depend) key; None = optional, see `optional`
    pip: str | None        # requirement name; None = NATIVE_ONLY
    optional: bool = False  # imported under `try/except ImportError` with a fallback


# top-level module -> where it comes from. Keys checked against rosdistro's rosdep yaml.
DEPENDENCIES: dict[str, Dependency] = {
    'numpy': Dependency('python3-numpy', 'numpy'),
    'scipy': Dependency('python3-scipy', 'scipy'),
    'serial': Dependency('python3-serial', 'pyserial'),
    'yaml': Dependency('python3-yaml', 'PyYAML'),
    'matplotlib': Dependency('python3-matplotlib', 'matplotlib'),
    'orjson': Dependency('python3-orjson', 'orjson'),
    # protocol.py's fast measurement path; without it the orjson path decodes (slower)
    'simdjson': Dependency('python3-pysimdjson-pip', 'pysimdjson', optional=True),
    'rosbags': Dependency('python3-rosbags-pip', 'rosbags'),
    'mcap': Dependency('python3-mcap-pip', 'mcap'),
    # ctsdr_bag.layout writes metadata.yaml as rosbags does (rosbags depends on it too)
    'ruamel': Dependency('python3-ruamel.yaml', 'ruamel.yaml'),
    # no rosdep key exists; checksum.py falls back to its table CRC (slower, same result)
    'fastcrc': Dependency(None, 'fastcrc', optional=True),
    # ctsdr_bag.progress draws a tqdm bar when tqdm is installed, a plain line otherwise
    'tqdm': Dependency(None, None, optional=True),
    'rclpy': Dependency('rclpy', 'ros-jazzy-rclpy'),
    'rcl_interfaces': Dependency('rcl_interfaces', 'ros-jazzy-rclpy'),
    'builtin_interfaces': Dependency('builtin_interfaces', 'ros-jazzy-rclpy'),
    'rosgraph_msgs': Dependency('rosgraph_msgs', 'ros-jazzy-rclpy'),   # bag_player's /clock
    'std_msgs': Dependency('std_msgs', COMMON_INTERFACES),
    'geometry_msgs': Dependency('geometry_msgs', COMMON_INTERFACES),
    'nav_msgs': Dependency('nav_msgs', COMMON_INTERFACES),
    'sensor_msgs': Dependency('sensor_msgs', COMMON_INTERFACES),
    'std_srvs': Dependency('std_srvs', COMMON_INTERFACES),
    'diagnostic_msgs': Dependency('diagnostic_msgs', COMMON_INTERFACES),
    'visualization_msgs': Dependency('visualization_msgs', COMMON_INTERFACES),
    'trajectory_msgs': Dependency('trajectory_msgs', COMMON_INTERFACES),
    'launch': Dependency('launch', NATIVE_ONLY),
    'launch_ros': Dependency('launch_ros', NATIVE_ONLY),
    'ament_index_python': Dependency('ament_index_python', NATIVE_ONLY),
    'tf2_ros': Dependency('tf2_ros', NATIVE_ONLY),
}
TEST_DEPENDENCIES: dict[str, Dependency] = {
    'pytest': Dependency('python3-pytest', 'pytest'),
    'hypothesis': Dependency('python3-hypothesis', 'hypothesis'),
}


class Import(NamedTuple):
    module: str
    where: str
    optional: bool


def own_packages() -> set[str]:
    return {p.parent.name for p in REPO_ROOT.glob('*/__init__.py')} - {'test'}


def _optional_lines(tree: ast.AST) -> set[int]:
    """Line numbers of imports inside a `try` that catches ImportError."""
    lines: set[int] = set()
    for node in ast.walk(tree):
        if not isinstance(node, ast.Try):
            continue
        caught = set()
        for handler in node.handlers:
            kinds = handler.type.elts if isinstance(handler.type, ast.Tuple) else [handler.type]
            caught |= {k.id for k in kinds if isinstance(k, ast.Name)}
        if caught & {'ImportError', 'ModuleNotFoundError'}:
            for stmt in node.body:
                lines |= {n.lineno for n in ast.walk(stmt)
                          if isinstance(n, (ast.Import, ast.ImportFrom))}
    return lines


def imports_of(paths: list[Path]) -> list[Import]:
    found: list[Import] = []
    for path in paths:
        tree = ast.parse(path.read_text(), filename=str(path))
        optional = _optional_lines(tree)
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            else:
                continue
            for name in names:
                found.append(Import(name.split('.')[0],
                                    f'{path.relative_to(REPO_ROOT)}:{node.lineno}',
                                    node.lineno in optional))
    return found


def third_party(imports: list[Import], local: set[str]) -> list[Import]:
    return [i for i in imports if i.module not in sys.stdlib_module_names
            and i.module not in local and i.module != '__future__']


def package_xml_keys() -> dict[str, set[str]]:
    root = ET.parse(REPO_ROOT / 'package.xml').getroot()
    keys: dict[str, set[str]] = {}
    for tag in ('depend', 'exec_depend', 'test_depend', 'build_depend'):
        keys[tag] = {e.text.strip() for e in root.findall(tag) if e.text}
    return keys


def requirement_names(*files: str) -> set[str]:
    names: set[str] = set()
    for name in files:
        for line in (REPO_ROOT / name).read_text().splitlines():
            line = line.split('#')[0].strip()
            if line and not line.startswith('-'):
                names.add(re.split(r'[<>=!~;\[ ]', line, maxsplit=1)[0].lower())
    return names


def source_files() -> list[Path]:
    files = [p for pkg in sorted(own_packages()) for p in (REPO_ROOT / pkg).rglob('*.py')]
    return files + sorted((REPO_ROOT / 'launch').glob('*.py')) + [REPO_ROOT / 'setup.py']


def _problems(imports: list[Import], table: dict[str, Dependency], xml_keys: set[str],
              pip_names: set[str]) -> list[str]:
    problems = []
    for imp in imports:
        dep = table.get(imp.module)
        if dep is None:
            problems.append(f'{imp.where}: imports {imp.module!r}, which is not declared: add '
                            'its rosdep key to package.xml, its pin to requirements.txt, and '
                            'a row to DEPENDENCIES in this test')
            continue
        if dep.rosdep is None and not (dep.optional and imp.optional):
            problems.append(f'{imp.where}: {imp.module!r} has no rosdep key, so it may only be '
                            'imported under try/except ImportError with a fallback')
        if dep.rosdep is not None and dep.rosdep not in xml_keys:
            problems.append(f'{imp.where}: imports {imp.module!r}; package.xml lacks '
                            f'<exec_depend>{dep.rosdep}</exec_depend>')
        if dep.pip is not None and dep.pip.lower() not in pip_names:
            problems.append(f'{imp.where}: imports {imp.module!r}; requirements lack '
                            f'{dep.pip}')
    return sorted(set(problems))


def test_every_runtime_import_is_declared_for_rosdep_and_pip() -> None:
    local = own_packages()
    assert {'ctsdr_shape', 'ctsdr_interrogator', 'ctsdr_drive', 'ctsdr_tools'} <= local
    keys = package_xml_keys()
    imports = [i for i in third_party(imports_of(source_files()), local)
               if i.module != 'setuptools']     # build tool, ament_python brings it
    assert _problems(imports, DEPENDENCIES, keys['exec_depend'] | keys['depend'],
                     requirement_names('requirements.txt')) == []


def test_every_test_import_is_declared() -> None:
    local = own_packages() | {p.stem for p in (REPO_ROOT / 'test').glob('*.py')}
    keys = package_xml_keys()
    imports = third_party(imports_of(sorted((REPO_ROOT / 'test').glob('*.py'))), local)
    assert _problems(imports, {**DEPENDENCIES, **TEST_DEPENDENCIES},
                     keys['exec_depend'] | keys['depend'] | keys['test_depend'],
                     requirement_names('requirements.txt', 'requirements-test.txt')) == []


def test_the_check_catches_an_undeclared_import(tmp_path: Path) -> None:
    """The failure this test exists for: an import nobody declared."""
    path = REPO_ROOT / 'ctsdr_shape' / 'x.py'     # where a new module would sit
    text = ('import orjson\nimport polars\ntry:\n    import fastcrc\nexcept ImportError:\n'
            '    fastcrc = None\nimport fastcrc as again\n')
    tree = ast.parse(text)
    optional = _optional_lines(tree)
    imports = [Import(a.name, f'{path.name}:{n.lineno}', n.lineno in optional)
               for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
    problems = _problems(imports, DEPENDENCIES, {'python3-numpy'}, {'numpy', 'fastcrc'})
    assert any("'polars', which is not declared" in p for p in problems)
    assert any('<exec_depend>python3-orjson</exec_depend>' in p for p in problems)
    assert any('requirements lack orjson' in p for p in problems)
    # fastcrc under try/except ImportError is fine; the bare second import is not
    assert [p for p in problems if 'fastcrc' in p] == [
        "x.py:7: 'fastcrc' has no rosdep key, so it may only be imported under try/except "
        'ImportError with a fallback']


# Keys of package.xml that rosdistro's rosdep/python.yaml did not list when last checked
# (2026-08-22): the project's own rosdep source, rosdep/ctsdr.yaml, defines them.
NOT_IN_ROSDISTRO = {'python3-mcap-pip', 'python3-pysimdjson-pip'}


def test_keys_rosdistro_lacks_are_defined_by_the_projects_rosdep_source():
    """`rosdep install` stops at the first key it cannot resolve: without our source a
    native install failed on python3-mcap-pip before building anything."""
    import yaml

    source = yaml.safe_load((REPO_ROOT / 'rosdep' / 'ctsdr.yaml').read_text())
    keys = set().union(*package_xml_keys().values())
    assert NOT_IN_ROSDISTRO <= keys
    assert set(source) == NOT_IN_ROSDISTRO
    pins = requirement_names('requirements.txt')
    by_key = {d.rosdep: d.pip for d in DEPENDENCIES.values() if d.rosdep}
    for key, platforms in source.items():
        assert set(platforms) == {'debian', 'ubuntu'}, key
        for platform, how in platforms.items():
            assert how == {'pip': {'packages': [by_key[key]]}}, (key, platform)
        assert by_key[key] in pins, key
