"""The libraries the package imports at run time are the ones setup.py and package.xml declare.

The imports are found by parsing every module of ``ude_piezo_control`` (function-level imports
included); which distribution provides each module comes from the installed environment
(``importlib.metadata.packages_distributions``), not from a list of ours. A ROS package (a
module provided by a ``ros-jazzy-*`` wheel) must be an ``exec_depend`` of package.xml under its
own name; any other library must be in setup.py's ``install_requires`` and pinned in
requirements.txt, and package.xml must name it by its rosdep key (`ROSDEP_KEYS`).

Rosdep keys (ros/rosdistro ``rosdep/python.yaml``): a library Debian/Ubuntu package as
``python3-<name>`` has the ``python3-`` key; one that exists only on PyPI has a ``-pip`` key.
Checked against the stored ros/rosdistro copy (commit 000730dc) and its merged pull requests:
python3-numpy, -scipy, -yaml, -matplotlib, -tqdm, -lz4 are system keys; python3-numba is a
system key (all Ubuntu releases since ros/rosdistro#36477); python3-rosbags-pip was added by
ros/rosdistro#37795; python-control-pip is an old key with the ``python-`` prefix (#18040);
python3-mcap-pip and python3-zstandard follow the convention but were not found in the stored
copy (README: dependencies).
"""

from __future__ import annotations

import ast
import re
import sys
import xml.etree.ElementTree as ET
from importlib.metadata import packages_distributions
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
PACKAGE = REPO / 'ude_piezo_control'

#: PyPI distribution -> rosdep key (see the module notes).
ROSDEP_KEYS = {
    'numpy': 'python3-numpy',
    'scipy': 'python3-scipy',
    'pyyaml': 'python3-yaml',
    'numba': 'python3-numba',
    'matplotlib': 'python3-matplotlib',
    'tqdm': 'python3-tqdm',
    'lz4': 'python3-lz4',
    'mcap': 'python3-mcap-pip',
    'rosbags': 'python3-rosbags-pip',
    'control': 'python-control-pip',
    'zstandard': 'python3-zstandard',
}


def _norm(name: str) -> str:
    return re.sub(r'[-_.]+', '-', name).lower()


def imported_modules() -> set[str]:
    """Top-level names of every absolute import in the package's modules."""
    found = set()
    for path in PACKAGE.rglob('*.py'):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                found.update(a.name.split('.')[0] for a in node.names)
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                found.add(node.module.split('.')[0])
    return found - set(sys.stdlib_module_names) - {'ude_piezo_control'}


def install_requires() -> set[str]:
    tree = ast.parse((REPO / 'setup.py').read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.keyword) and node.arg == 'install_requires':
            specs = [ast.literal_eval(v) for v in node.value.elts]
            return {_norm(re.split(r'[<>=!~ ;\[]', spec)[0]) for spec in specs}
    raise AssertionError('setup.py has no install_requires')


def exec_depends() -> set[str]:
    root = ET.parse(REPO / 'package.xml').getroot()
    return {e.text.strip() for e in root if e.tag in ('exec_depend', 'depend') and e.text}


def pinned() -> set[str]:
    names = set()
    for line in (REPO / 'requirements.txt').read_text().splitlines():
        line = line.split('#')[0].strip()
        if line:
            names.add(_norm(re.split(r'[<>=!~ ;\[]', line)[0]))
    return names


def classify() -> tuple[set[str], set[str]]:
    """(ROS packages, PyPI distributions) the package imports."""
    dists = packages_distributions()
    ros, libs = set(), set()
    for module in imported_modules():
        provided = dists.get(module)
        assert provided, f'{module}: imported by ude_piezo_control but not installed'
        if any(_norm(d).startswith('ros-') for d in provided):
            ros.add(module)
        else:
            libs.update(_norm(d) for d in provided)
    return ros, libs


def test_the_parser_sees_function_level_imports():
    # design/ imports python-control inside functions only; rclpy is imported lazily too.
    mods = imported_modules()
    assert {'control', 'rclpy', 'numpy'} <= mods


def test_every_imported_library_is_in_install_requires_and_pinned():
    _, libs = classify()
    declared = install_requires()
    assert sorted(libs - declared) == [], 'imported but not in setup.py install_requires'
    assert sorted(libs - pinned()) == [], 'imported but not pinned in requirements.txt'


def test_install_requires_lists_nothing_that_is_not_imported():
    _, libs = classify()
    assert sorted(install_requires() - libs) == []


def test_package_xml_declares_every_ros_package_and_library_by_its_rosdep_key():
    ros, libs = classify()
    deps = exec_depends()
    assert sorted(ros - deps) == [], 'ROS packages imported but not exec_depend'
    unknown = sorted(libs - set(ROSDEP_KEYS))
    assert unknown == [], f'no rosdep key known for {unknown}: add it to ROSDEP_KEYS'
    keys = {ROSDEP_KEYS[d] for d in libs}
    assert sorted(keys - deps) == [], 'libraries imported but not exec_depend (rosdep key)'
    assert sorted(deps - keys - ros) == [], 'exec_depend that nothing imports'
