"""``colcon build`` and ``colcon test`` of the package in a scratch workspace, and its executables.

One test, about 10 s on 2 cores (colcon build ~1 s, colcon test ~2 s, the nodes ~5 s):

- copies the package sources (package.xml, setup.py, setup.cfg, resource/, config/,
  ude_piezo_control/, test/) into ``<tmp>/ws/src/ude_piezo_control`` and runs the venv's
  ``colcon build --base-paths src`` there (colcon-common-extensions is pinned in
  requirements.txt, so ``make`` installs it; a missing colcon is a failure, not a skip);
- checks the installed layout: the four executables in ``lib/ude_piezo_control``, package.xml,
  the config YAML files and the ament index resource under ``share``;
- runs ``colcon test`` on two quick unit-test files only (``UNIT_TESTS``: the whole suite would
  be slow and would run this test again) and ``colcon test-result --all --verbose``: some
  tests, no errors, no failures;
- starts the built executables: ``controller_node`` with a zero model gain, and
  ``plant_node`` / ``reference_node`` with an unknown ``mode``, must each end with status 2 and
  a one-line "invalid parameter" reason on stderr; ``plant_node`` and ``recorder_node`` started
  validly are up once a probe gets an answer from their parameter services (so the executor
  spins), and after SIGINT they exit with status 0 and write their final report.

Which copy runs: the executables' shebang is the venv's python, and the environment is the
one ``install/setup.bash`` would give (PYTHONPATH = the workspace's site-packages,
AMENT_PREFIX_PATH = the install prefix and the venv). PYTHONPATH comes before the venv's
site-packages on sys.path and setuptools' editable finder is appended to sys.meta_path after the
path finder, so the *built* copy in ``<tmp>/ws/install`` is what runs, not the venv's
(editable or regular) install of the same package; ``_check_built_copy_is_imported`` asserts
that by resolving the entry points exactly as the generated scripts do.
(``colcon test`` itself runs ``python -m pytest`` in ``src/ude_piezo_control``, so there the
source copy in the scratch workspace is imported, which is the same code.)

Every ROS process gets ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST and the first domain of this run's
block (``ude_test_domains``): the ``colcon test`` run inside then derives the same block.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import ude_test_domains

REPO = Path(__file__).resolve().parents[2]
PKG = 'ude_piezo_control'
VENV = Path(sys.prefix)
VENV_BIN = VENV / 'bin'
COLCON = VENV_BIN / 'colcon'
EXECUTABLES = ('plant_node', 'reference_node', 'controller_node', 'recorder_node')
SOURCES = ('package.xml', 'setup.py', 'setup.cfg', 'resource', 'config', PKG, 'test')
DOMAIN_ID = ude_test_domains.run_block()[0]
PY = f'python{sys.version_info.major}.{sys.version_info.minor}'
START_TIMEOUT_S = 20.0
# What colcon test runs: quick unit tests (under a second) that read the package's config
# files; the whole suite would be slow, and would run this test again.
UNIT_TESTS = ('test/unit/test_params.py', 'test/unit/test_hysteresis.py')

# Answers once every node named on the command line ("name:parameter") has answered a
# GetParameters request, printing "<name> <parameter>=<value>"; exits 1 at the deadline.
PROBE = r"""
import sys, time
import rclpy
from rcl_interfaces.srv import GetParameters

deadline = time.monotonic() + float(sys.argv[1])
rclpy.init()
node = rclpy.create_node('colcon_test_probe')
try:
    for spec in sys.argv[2:]:
        name, param = spec.split(':')
        client = node.create_client(GetParameters, f'/{name}/get_parameters')
        while True:
            if time.monotonic() > deadline:
                print(f'{name}: no answer from /{name}/get_parameters', file=sys.stderr)
                sys.exit(1)
            if not client.wait_for_service(timeout_sec=0.2):
                continue
            future = client.call_async(GetParameters.Request(names=[param]))
            rclpy.spin_until_future_complete(node, future, timeout_sec=1.0)
            if future.done():
                value = future.result().values[0]
                print(f'{name} {param}={value.string_value!r}', flush=True)
                break
finally:
    node.destroy_node()
    rclpy.shutdown()
"""


def _base_env() -> dict[str, str]:
    # No AMENT_PREFIX_PATH (make exports the venv, which colcon-ros warns has no
    # local_setup.*): colcon's package hooks add the install prefix for colcon test.
    env = {
        k: v
        for k, v in os.environ.items()
        if not k.startswith(('COLCON', 'PYTEST_')) and k not in ('PYTHONPATH', 'AMENT_PREFIX_PATH')
    }
    env['PATH'] = f'{VENV_BIN}{os.pathsep}{env.get("PATH", "")}'
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env['ROS_DOMAIN_ID'] = str(DOMAIN_ID)
    return env


def _run(cmd: list[str], cwd: Path, env: dict[str, str], timeout: float = 180.0):
    t0 = time.monotonic()
    proc = subprocess.run(
        cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout, check=False
    )
    return proc, time.monotonic() - t0


def _show(proc: subprocess.CompletedProcess) -> str:
    return (
        f'$ {" ".join(map(str, proc.args))}\n--- exit {proc.returncode}\n'
        f'--- stdout\n{proc.stdout[-6000:]}\n--- stderr\n{proc.stderr[-6000:]}'
    )


def _copy_sources(dest: Path) -> None:
    dest.mkdir(parents=True)
    ignore = shutil.ignore_patterns('__pycache__', '*.pyc', '.pytest_cache', '*.egg-info')
    for name in SOURCES:
        src = REPO / name
        if src.is_dir():
            shutil.copytree(src, dest / name, ignore=ignore)
        else:
            shutil.copy2(src, dest / name)


def _check_installed_layout(prefix: Path) -> None:
    for name in EXECUTABLES:
        exe = prefix / 'lib' / PKG / name
        assert exe.is_file(), f'{exe} not installed'
        assert os.access(exe, os.X_OK), f'{exe} is not executable'
        first = exe.read_text().splitlines()[0]
        assert first.startswith(f'#!{VENV_BIN}/python'), f'{exe}: {first}'
    share = prefix / 'share' / PKG
    assert (share / 'package.xml').read_text() == (REPO / 'package.xml').read_text()
    wanted = sorted(p.name for p in (REPO / 'config').glob('*.yaml'))
    assert wanted, 'no config/*.yaml in the repository'
    assert sorted(p.name for p in (share / 'config').glob('*.yaml')) == wanted
    assert (prefix / 'share' / 'ament_index' / 'resource_index' / 'packages' / PKG).is_file()
    assert (prefix / 'lib' / PY / 'site-packages' / PKG / '__init__.py').is_file()


def _run_env(base: dict[str, str], prefix: Path) -> dict[str, str]:
    """What sourcing install/setup.bash would add (colcon's setup.sh may point at /opt/ros)."""
    env = dict(base)
    env['PYTHONPATH'] = str(prefix / 'lib' / PY / 'site-packages')
    env['AMENT_PREFIX_PATH'] = f'{prefix}{os.pathsep}{VENV}'
    return env


def _check_built_copy_is_imported(prefix: Path, env: dict[str, str], cwd: Path) -> None:
    code = (
        'import importlib.metadata as md, sys\n'
        f'eps = {{e.name: e for e in md.distribution({PKG!r}).entry_points'
        ' if e.group == "console_scripts"}\n'
        f'for name in {EXECUTABLES!r}:\n'
        '    fn = eps[name].load()\n'
        '    print(name, sys.modules[fn.__module__].__file__)\n'
        'from ament_index_python.packages import get_package_share_directory\n'
        f'print("share", get_package_share_directory({PKG!r}))\n'
    )
    proc, _ = _run([str(VENV_BIN / 'python3'), '-c', code], cwd, env, timeout=60)
    assert proc.returncode == 0, _show(proc)
    lines = dict(line.split(' ', 1) for line in proc.stdout.splitlines())
    site = prefix / 'lib' / PY / 'site-packages' / PKG
    for name in EXECUTABLES:
        assert Path(lines[name]).resolve().is_relative_to(site.resolve()), (
            f'{name} would run {lines[name]}, not the built copy under {site}'
        )
    assert Path(lines['share']).resolve() == (prefix / 'share' / PKG).resolve(), lines['share']


def _check_invalid_parameters_exit_2(lib: Path, env: dict[str, str], cwd: Path) -> None:
    cases = {
        'controller_node': (
            'design_model.first_order_gain_m_per_v_s:=0.0',
            'design_model.first_order_gain_m_per_v_s',
        ),
        'plant_node': ('mode:=bogus', 'mode'),
        'reference_node': ('mode:=bogus', 'mode'),
    }
    procs = {
        name: subprocess.Popen(
            [str(lib / name), '--ros-args', '-p', arg],
            cwd=cwd,
            env=env,
            text=True,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
        )
        for name, (arg, _) in cases.items()
    }
    try:
        for name, proc in procs.items():
            out, err = proc.communicate(timeout=30)
            field = cases[name][1]
            assert proc.returncode == 2, f'{name}: exit {proc.returncode}\n{out}\n{err}'
            lines = [line for line in err.splitlines() if line.strip()]
            assert len(lines) == 1, f'{name}: expected a one-line reason on stderr, got:\n{err}'
            assert 'error: invalid parameter:' in lines[0] and field in lines[0], lines[0]
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                proc.kill()
                proc.wait()


def _check_valid_start_and_sigint(lib: Path, env: dict[str, str], cwd: Path) -> None:
    bag = cwd / 'bag'
    nodes = {
        'plant_node': ('colcon_plant', 'mode', []),
        'recorder_node': ('colcon_recorder', 'bag_directory', ['-p', f'bag_directory:={bag}']),
    }
    procs = {
        exe: subprocess.Popen(
            [str(lib / exe), '--ros-args', '-r', f'__node:={name}', *extra],
            cwd=cwd,
            env=env,
            text=True,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
        )
        for exe, (name, _, extra) in nodes.items()
    }
    try:
        probe = subprocess.Popen(
            [
                str(VENV_BIN / 'python3'),
                '-c',
                PROBE,
                str(START_TIMEOUT_S),
                *(f'{name}:{param}' for name, param, _ in nodes.values()),
            ],
            cwd=cwd,
            env=_base_env(),
            text=True,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
        )
        deadline = time.monotonic() + START_TIMEOUT_S + 15
        early: dict[str, int] = {}
        while probe.poll() is None and not early and time.monotonic() < deadline:
            early = {exe: p.returncode for exe, p in procs.items() if p.poll() is not None}
            time.sleep(0.05)
        if probe.poll() is None:
            probe.kill()
        out, err = probe.communicate()
        probe = subprocess.CompletedProcess(probe.args, probe.returncode, out, err)
        assert probe.returncode == 0 and not early, (
            f'nodes not up (exited early: {early})\n{_show(probe)}'
            + ''.join(f'\n--- {exe} stderr\n{procs[exe].communicate()[1]}' for exe in early)
        )
        assert "colcon_plant mode='lockstep'" in probe.stdout, probe.stdout
        assert f'colcon_recorder bag_directory={str(bag)!r}' in probe.stdout, probe.stdout
        for proc in procs.values():
            proc.send_signal(signal.SIGINT)
        for exe, proc in procs.items():
            out, err = proc.communicate(timeout=20)
            name = nodes[exe][0]
            assert proc.returncode == 0, (
                f'{exe}: exit {proc.returncode} after SIGINT\n{out}\n{err}'
            )
            assert 'Traceback' not in err, f'{exe}:\n{err}'
            assert re.search(rf'^{name}: ', err, re.M), f'{exe}: no final report\n{err}'
        assert (bag / 'metadata.yaml').is_file(), sorted(p.name for p in bag.glob('*'))
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                proc.kill()
                proc.wait()


def test_colcon_build_test_and_executables(tmp_path: Path) -> None:
    assert COLCON.is_file(), (
        f'{COLCON} missing: colcon-common-extensions is pinned in requirements.txt '
        '(make venv / pip install -r requirements.txt)'
    )
    ws = tmp_path / 'ws'
    _copy_sources(ws / 'src' / PKG)
    env = _base_env()
    env['COLCON_HOME'] = str(tmp_path / 'colcon_home')  # no user defaults or mixins
    timings = {}

    proc, timings['build'] = _run(
        [
            str(COLCON),
            'build',
            '--base-paths',
            'src',
            '--event-handlers',
            'console_cohesion+',
            'desktop_notification-',
        ],
        ws,
        env,
    )
    assert proc.returncode == 0, _show(proc)
    assert re.search(r'Summary: 1 package finished', proc.stdout), _show(proc)

    prefix = ws / 'install' / PKG
    _check_installed_layout(prefix)

    # colcon passes --pytest-args to pytest through PYTEST_ADDOPTS and runs
    # `python -m pytest` in the package's source directory; arguments that start with a dash
    # must be written with a leading space (colcon strips it) or argparse takes them for its own.
    proc, timings['test'] = _run(
        [
            str(COLCON),
            'test',
            '--base-paths',
            'src',
            '--return-code-on-test-failure',
            '--event-handlers',
            'console_cohesion+',
            'desktop_notification-',
            '--pytest-args',
            *UNIT_TESTS,
            ' -q',
        ],
        ws,
        env,
    )
    assert proc.returncode == 0, _show(proc)
    result, _ = _run([str(COLCON), 'test-result', '--all', '--verbose'], ws, env, timeout=60)
    assert result.returncode == 0, _show(result)
    m = re.search(r'^Summary: (\d+) tests, (\d+) errors, (\d+) failures', result.stdout, re.M)
    assert m, _show(result)
    assert int(m[1]) > 0 and m[2] == '0' and m[3] == '0', _show(result)

    run_env = _run_env(env, prefix)
    run_env.pop('COLCON_HOME')
    lib = prefix / 'lib' / PKG
    t0 = time.monotonic()
    _check_built_copy_is_imported(prefix, run_env, tmp_path)
    _check_invalid_parameters_exit_2(lib, run_env, tmp_path)
    _check_valid_start_and_sigint(lib, run_env, tmp_path)
    timings['nodes'] = time.monotonic() - t0
    print('colcon timings (s): ' + ', '.join(f'{k} {v:.1f}' for k, v in timings.items()))


if __name__ == '__main__':
    sys.exit(pytest.main([__file__, '-q', '-s']))
