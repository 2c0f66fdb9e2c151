#!/usr/bin/env python3
"""Curated mutation testing of the numerical core and the bag writer/reader.

Why not mutmut or cosmic-ray
----------------------------
mutmut 3 was tried first (on PyPI; 3.10.0): it runs, but it skips every decorated function, so the
compiled kernel (``@njit``) is never mutated, and it mutates only function bodies, so the
parameter bounds and defaults (``param(..., minimum=...)`` in class bodies, the limits of every
parameter set) are never mutated either; most of its ~2400 mutants on ``core/`` alone are
string and argument mutants. The bugs this run is for (issue "tests that catch wrong physics")
are signs, delays, indices, offsets, gains and limits, including in the kernel, so this script
generates exactly those, from the AST, and runs them against the fast test directories.

How it works
------------
1. Mutants: every source file is parsed; the operators below make one mutant each, as a textual
   replacement of one AST node (line numbers are kept). Strings, docstrings, f-strings, type
   annotations, decorators, ``raise``/``assert`` statements, logging calls and ``__all__`` are
   never mutated.

   ======== ================================================================================
   class    operators
   ======== ================================================================================
   sign     ``a + b`` <-> ``a - b``, ``+=`` <-> ``-=``, unary minus removed, numeric constant
            negated
   gain     ``*`` <-> ``/``, a float constant doubled (0.0 becomes 1.0)
   limit    comparison operators (``<`` <-> ``<=``, ``<`` -> ``>=``, ``==`` <-> ``!=`` ...),
            ``True`` <-> ``False`` (e.g. ``exclusive_minimum``)
   index    integer constant +1 and -1 (delays, indices, slice bounds, struct offsets)
   offset   ``+ 1`` on the value assigned to a name like ``offset``, ``pos``, ``start``,
            ``length``, ``size``, ``count``, ``delay``, ``index``
   minmax   ``min`` <-> ``max`` (also ``np.minimum``/``np.maximum`` and ``.min()``/``.max()``)
   branch   the condition of an ``if`` replaced by ``False`` (e.g. a sort or a check skipped)
   ======== ================================================================================

2. Baseline: the test directories run once under ``coverage`` with one context per test, in a
   forked child; this gives the tests that execute each line and each test's duration.
3. Each mutant runs in a child forked from this process (numpy, scipy, numba, pytest, mcap,
   hypothesis already imported; ``ude_piezo_control`` not): an import hook serves the mutated
   source of the one module, pytest runs the tests that cover the mutated lines (fastest first,
   stopping at the first failure), with a timeout of 3x their baseline time + 20 s. Lines of
   the ``@njit`` kernel are never seen by coverage: its mutants run the tests that cover
   ``simulate._run_compiled``, and are compiled without numba's cache. Module-level mutants (class
   bodies: parameter bounds and defaults) run every test that covers the module.
4. Outcome: *killed* (a test failed or errored, or the module no longer imports), *timeout*
   (counted as killed), *survived*, *no tests* (no test executes the line: counted as surviving).
   Kill rate = (killed + timeout) / (all that ran). Survivors are listed in the report, with the
   justification from ``tools/mutation_justified.yaml`` where one is given.

Runs one mutant at a time (the machine has 2 cores shared with other work). The order is a fixed
shuffle, so a run cut short by ``--budget-s`` is a random sample of the mutants.
"""

from __future__ import annotations

import argparse
import ast
import hashlib
import importlib.abc
import importlib.util
import json
import os
import random
import re
import signal
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = 'ude_piezo_control'
DEFAULT_FILES = [
    f'{PACKAGE}/core/{p.name}' for p in sorted((ROOT / PACKAGE / 'core').glob('*.py'))
] + [
    f'{PACKAGE}/bag/{name}'
    for name in ('writer.py', 'reader.py', 'fastread.py', 'recover.py', 'cdr.py')
]
DEFAULT_TESTS = ('test/unit', 'test/bag', 'test/oracle', 'test/property')
KERNEL = f'{PACKAGE}/core/kernel.py'
KERNEL_CALLER = (f'{PACKAGE}/core/simulate.py', '_run_compiled')
JUSTIFIED = ROOT / 'tools' / 'mutation_justified.yaml'
OFFSET_NAME = re.compile(r'(offset|pos|start|length|size|count|delay|index|idx)', re.IGNORECASE)
LOG_NAMES = {'_log', 'log', 'logger', 'logging', 'warnings'}
#: Keyword arguments whose value changes no result (dataclass field options, file flags, ...).
COSMETIC_KEYWORDS = {
    'repr',
    'compare',
    'hash',
    'eq',
    'init',
    'order',
    'kw_only',
    'copy',
    'exist_ok',
    'parents',
    'missing_ok',
    'sort_keys',
    'default_flow_style',
    'width',
    'flush',
    'stacklevel',
}
TIMEOUT_FACTOR = 3.0
TIMEOUT_EXTRA_S = 20.0
KERNEL_EXTRA_S = 40.0  # a mutated kernel is compiled without numba's cache
#: One test may take this many times its baseline time (under coverage) plus PER_TEST_EXTRA_S.
PER_TEST_FACTOR = 5.0
PER_TEST_EXTRA_S = 30.0
TEST_TIMEOUT_EXIT = 124


# ------------------------------------------------------------------------------------------------
# mutants


@dataclass
class Mutant:
    """One mutation: a byte range of one file replaced by new text."""

    file: str
    qualname: str
    kind: str
    operator: str
    line: int
    end_line: int
    start: int
    end: int
    new: str
    before: str = ''
    after: str = ''
    id: str = ''
    module_level: bool = False
    status: str = 'not run'
    seconds: float = 0.0
    tests_run: int = 0
    killed_by: str = ''
    source: bytes = field(default=b'', repr=False)


def _line_starts(data: bytes) -> list[int]:
    starts = [0]
    for i, ch in enumerate(data):
        if ch == 0x0A:
            starts.append(i + 1)
    return starts


class _Collector(ast.NodeVisitor):
    """Walks one module and records the mutants of the operators in the module notes."""

    def __init__(self, rel: str, data: bytes) -> None:
        self.rel = rel
        self.data = data
        self.starts = _line_starts(data)
        self.stack: list[str] = []
        self.in_function = 0
        self.mutants: list[Mutant] = []

    # -- positions

    def _pos(self, line: int, col: int) -> int:
        return self.starts[line - 1] + col

    def _span(self, node: ast.AST) -> tuple[int, int]:
        return (
            self._pos(node.lineno, node.col_offset),  # type: ignore[attr-defined]
            self._pos(node.end_lineno, node.end_col_offset),
        )  # type: ignore[attr-defined]

    def _text(self, node: ast.AST) -> str:
        a, b = self._span(node)
        return self.data[a:b].decode('utf-8')

    def _add(
        self, kind: str, operator: str, start: int, end: int, new: str, node: ast.AST
    ) -> None:
        self.mutants.append(
            Mutant(
                self.rel,
                '.'.join(self.stack) or '<module>',
                kind,
                operator,
                node.lineno,
                node.end_lineno or node.lineno,  # type: ignore[attr-defined]
                start,
                end,
                new,
                module_level=self.in_function == 0,
            )
        )

    def _gap_token(self, left: ast.AST, right: ast.AST, token: str) -> tuple[int, int] | None:
        """Byte range of ``token`` between two nodes (the operator of a BinOp/Compare)."""
        a = self._pos(left.end_lineno, left.end_col_offset)  # type: ignore[attr-defined]
        b = self._pos(right.lineno, right.col_offset)  # type: ignore[attr-defined]
        gap = self.data[a:b].decode('utf-8')
        m = re.search(r'(?<![=<>!*/])' + re.escape(token) + r'(?![=*/])', gap)
        if m is None:
            return None
        return a + len(gap[: m.start()].encode()), a + len(gap[: m.end()].encode())

    # -- skipped regions

    def _skip_statement(self, node: ast.stmt) -> bool:
        if isinstance(node, (ast.Raise, ast.Assert, ast.Import, ast.ImportFrom, ast.Pass)):
            return True
        if isinstance(node, ast.Expr):
            value = node.value
            if isinstance(value, ast.Constant):
                return True  # docstring
            if isinstance(value, ast.Call):
                f = value.func
                while isinstance(f, ast.Attribute):
                    f = f.value  # type: ignore[assignment]
                if isinstance(f, ast.Name) and f.id in LOG_NAMES:
                    return True
        if isinstance(node, ast.Assign) and any(
            isinstance(t, ast.Name) and t.id == '__all__' for t in node.targets
        ):
            return True
        return (
            isinstance(node, ast.If)
            and isinstance(node.test, ast.Name)
            and node.test.id == 'TYPE_CHECKING'
        )

    def generic_visit(self, node: ast.AST) -> None:
        for name, value in ast.iter_fields(node):
            if name in ('annotation', 'returns', 'decorator_list', 'type_comment'):
                continue
            if isinstance(value, list):
                for item in value:
                    if isinstance(item, ast.stmt) and self._skip_statement(item):
                        continue
                    if isinstance(item, ast.AST):
                        self.visit(item)
            elif isinstance(value, ast.AST):
                self.visit(value)

    def visit_FunctionDef(self, node: ast.FunctionDef) -> None:
        self.stack.append(node.name)
        self.in_function += 1
        for default in node.args.defaults + [d for d in node.args.kw_defaults if d]:
            self.visit(default)
        for stmt in node.body:
            if not self._skip_statement(stmt):
                self.visit(stmt)
        self.in_function -= 1
        self.stack.pop()

    visit_AsyncFunctionDef = visit_FunctionDef  # type: ignore[assignment]

    def visit_ClassDef(self, node: ast.ClassDef) -> None:
        self.stack.append(node.name)
        for stmt in node.body:
            if not self._skip_statement(stmt):
                self.visit(stmt)
        self.stack.pop()

    def visit_AnnAssign(self, node: ast.AnnAssign) -> None:
        if node.value is not None:
            self.visit(node.value)

    def visit_JoinedStr(self, node: ast.JoinedStr) -> None:
        return  # f-strings: messages

    def visit_Call(self, node: ast.Call) -> None:
        f = node.func
        name = f.id if isinstance(f, ast.Name) else f.attr if isinstance(f, ast.Attribute) else ''
        swap = {'min': 'max', 'max': 'min', 'minimum': 'maximum', 'maximum': 'minimum'}
        if name in swap and (
            isinstance(f, ast.Name)
            or name in ('min', 'max')
            or (
                isinstance(f.value, ast.Name)  # type: ignore[union-attr]
                and f.value.id in ('np', 'numpy')
            )
        ):  # type: ignore[union-attr]
            _, b = self._span(f)
            self._add('minmax', f'{name} -> {swap[name]}', b - len(name), b, swap[name], node)
        # names in calls: visit the arguments (keyword values include param(minimum=...))
        self.visit(f)
        for arg in node.args:
            self.visit(arg)
        for kw in node.keywords:
            if kw.arg not in COSMETIC_KEYWORDS:
                self.visit(kw.value)

    def visit_BinOp(self, node: ast.BinOp) -> None:
        ops = {
            ast.Add: ('+', '-', 'sign'),
            ast.Sub: ('-', '+', 'sign'),
            ast.Mult: ('*', '/', 'gain'),
            ast.Div: ('/', '*', 'gain'),
        }
        entry = ops.get(type(node.op))
        if entry is not None:
            token, new, kind = entry
            span = self._gap_token(node.left, node.right, token)
            if span is not None:
                self._add(kind, f'{token} -> {new}', span[0], span[1], new, node)
        self.generic_visit(node)

    def visit_AugAssign(self, node: ast.AugAssign) -> None:
        ops = {ast.Add: ('+=', '-='), ast.Sub: ('-=', '+=')}
        entry = ops.get(type(node.op))
        if entry is not None:
            span = self._gap_token(node.target, node.value, entry[0])
            if span is not None:
                self._add('sign', f'{entry[0]} -> {entry[1]}', span[0], span[1], entry[1], node)
        self.visit(node.value)

    def visit_UnaryOp(self, node: ast.UnaryOp) -> None:
        if isinstance(node.op, ast.USub):
            a, b = self._span(node)
            self._add(
                'sign', 'unary minus removed', a, b, '(' + self._text(node.operand) + ')', node
            )
            if isinstance(node.operand, ast.Constant):
                return  # -1 etc.: the constant's own mutants would double these
        self.generic_visit(node)

    def visit_Compare(self, node: ast.Compare) -> None:
        table = {
            ast.Lt: ('<', ['<=', '>=']),
            ast.LtE: ('<=', ['<', '>']),
            ast.Gt: ('>', ['>=', '<=']),
            ast.GtE: ('>=', ['>', '<']),
            ast.Eq: ('==', ['!=']),
            ast.NotEq: ('!=', ['==']),
            ast.In: ('in', ['not in']),
            ast.NotIn: ('not in', ['in']),
            ast.Is: ('is', ['is not']),
            ast.IsNot: ('is not', ['is']),
        }
        left = node.left
        for op, right in zip(node.ops, node.comparators):
            entry = table.get(type(op))
            if entry is not None:
                token, news = entry
                if token in ('in', 'not in', 'is', 'is not'):
                    a = self._pos(left.end_lineno, left.end_col_offset)  # type: ignore
                    b = self._pos(right.lineno, right.col_offset)
                    gap = self.data[a:b].decode('utf-8')
                    m = re.search(r'\b' + token.replace(' ', r'\s+') + r'\b', gap)
                    span = None if m is None else (a + m.start(), a + m.end())
                else:
                    span = self._gap_token(left, right, token)
                if span is not None:
                    for new in news:
                        self._add('limit', f'{token} -> {new}', span[0], span[1], new, node)
            left = right
        self.generic_visit(node)

    def visit_Constant(self, node: ast.Constant) -> None:
        v = node.value
        a, b = self._span(node)
        if isinstance(v, bool):
            self._add('limit', f'{v} -> {not v}', a, b, str(not v), node)
        elif isinstance(v, int):
            self._add('index', f'{v} -> {v + 1}', a, b, str(v + 1), node)
            self._add('index', f'{v} -> {v - 1}', a, b, f'({v - 1})', node)
        elif isinstance(v, float):
            doubled = 1.0 if v == 0.0 else 2.0 * v
            self._add('gain', f'{v!r} -> {doubled!r}', a, b, repr(doubled), node)
            if v != 0.0:
                self._add('sign', f'{v!r} -> {-v!r}', a, b, f'({-v!r})', node)

    def visit_Assign(self, node: ast.Assign) -> None:
        if len(node.targets) == 1:
            t = node.targets[0]
            name = (
                t.id if isinstance(t, ast.Name) else t.attr if isinstance(t, ast.Attribute) else ''
            )
            if (
                name
                and OFFSET_NAME.search(name)
                and not name.isupper()
                and not isinstance(
                    node.value, (ast.Constant, ast.Tuple, ast.List, ast.Dict, ast.Lambda)
                )
            ):
                a, b = self._span(node.value)
                self._add(
                    'offset', f'{name} + 1', a, b, '(' + self._text(node.value) + ') + 1', node
                )
        self.generic_visit(node)

    def visit_If(self, node: ast.If) -> None:
        a, b = self._span(node.test)
        self._add('branch', 'condition -> False', a, b, 'False', node)
        self.generic_visit(node)


def _njit_ranges(tree: ast.Module) -> list[tuple[int, int]]:
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.FunctionDef) and any(
            'njit' in ast.unparse(d) or 'jit' in ast.unparse(d) for d in node.decorator_list
        ):
            out.append((node.lineno, node.end_lineno or node.lineno))
    return out


def collect_mutants(files: list[str]) -> list[Mutant]:
    """All mutants of the files, each checked to parse and to change the AST."""
    out: list[Mutant] = []
    for rel in files:
        data = (ROOT / rel).read_bytes()
        tree = ast.parse(data)
        original_dump = ast.dump(tree)
        col = _Collector(rel, data)
        col.visit(tree)
        lines = data.decode('utf-8').splitlines()
        seen: dict[str, int] = {}
        for m in col.mutants:
            new_data = data[: m.start] + m.new.encode() + data[m.end :]
            try:
                new_tree = ast.parse(new_data)
            except SyntaxError:
                continue
            if ast.dump(new_tree) == original_dump:
                continue
            new_lines = new_data.decode('utf-8').splitlines()
            m.before = ' '.join(x.strip() for x in lines[m.line - 1 : m.end_line])
            shift = len(new_lines) - len(lines)
            m.after = ' '.join(x.strip() for x in new_lines[m.line - 1 : m.end_line + shift])
            key = f'{rel}:{m.qualname}:{m.operator}:{m.before}->{m.after}'
            seen[key] = seen.get(key, 0) + 1
            digest = hashlib.sha1(f'{key}#{seen[key]}'.encode()).hexdigest()[:10]
            m.id = f'{Path(rel).stem}-{digest}'
            m.source = new_data
            out.append(m)
    return out


# ------------------------------------------------------------------------------------------------
# running tests in forked children


class _MutantFinder(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Serves one module's mutated source in place of the file on disk."""

    def __init__(self, fullname: str, path: Path, source: bytes) -> None:
        self.fullname = fullname
        self.path = path
        self.source = source

    def find_spec(self, fullname: str, path: Any, target: Any = None) -> Any:
        if fullname != self.fullname:
            return None
        return importlib.util.spec_from_file_location(fullname, self.path, loader=self)

    def create_module(self, spec: Any) -> None:
        return None

    def exec_module(self, module: Any) -> None:
        code = compile(self.source, str(self.path), 'exec', dont_inherit=True)
        exec(code, module.__dict__)  # noqa: S102 - the mutated module's own source


class _Recorder:
    """pytest plugin: outcome and duration of every test, first failure."""

    def __init__(self, coverage: Any = None) -> None:
        self.coverage = coverage
        self.durations: dict[str, float] = {}
        self.failed: list[str] = []

    def pytest_runtest_logreport(self, report: Any) -> None:
        self.durations[report.nodeid] = self.durations.get(report.nodeid, 0.0) + report.duration
        if report.failed and report.nodeid not in self.failed:
            self.failed.append(report.nodeid)

    def pytest_collectreport(self, report: Any) -> None:
        if report.failed:
            self.failed.append(report.nodeid or '<collection>')

    def pytest_runtest_setup(self, item: Any) -> None:
        if self.coverage is not None:
            self.coverage.switch_context(item.nodeid)

    def pytest_runtest_teardown(self, item: Any) -> None:
        if self.coverage is not None:
            self.coverage.switch_context(item.nodeid)


def _pytest_args(targets: list[str], stop_first: bool) -> list[str]:
    args = [
        '-q',
        '-p',
        'no:cacheprovider',
        '--rootdir',
        str(ROOT),
        '--no-header',
        '-W',
        'ignore::DeprecationWarning',
    ]
    if stop_first:
        args.append('-x')
    return args + targets


def _child(run: Any, result_path: Path, log_path: Path) -> None:
    """Body of a forked child: own process group, output to a log, result as JSON."""
    os.setpgid(0, 0)
    fd = os.open(str(log_path), os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    code = 3
    try:
        os.chdir(ROOT)
        sys.path.insert(0, str(ROOT))
        code, payload = run()
        result_path.write_text(json.dumps(payload))
    except BaseException as exc:  # noqa: BLE001 - anything in the child is a result
        result_path.write_text(json.dumps({'error': f'{type(exc).__name__}: {exc}'}))
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(int(code) if isinstance(code, int) else 3)


def _fork(run: Any, timeout_s: float, log_path: Path) -> tuple[str, int | None, dict[str, Any]]:
    """Run ``run()`` in a forked child; ('done', exit code, payload) or ('timeout', None, {})."""
    fd, name = tempfile.mkstemp(prefix='mutant-', suffix='.json')
    os.close(fd)
    result_path = Path(name)
    pid = os.fork()
    if pid == 0:
        _child(run, result_path, log_path)
    deadline = time.monotonic() + timeout_s
    status = None
    while True:
        done, st = os.waitpid(pid, os.WNOHANG)
        if done:
            status = st
            break
        if time.monotonic() > deadline:
            try:
                os.killpg(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            os.waitpid(pid, 0)
            break
        time.sleep(0.02)
    try:
        payload = json.loads(result_path.read_text() or '{}')
    except ValueError:
        payload = {}
    result_path.unlink(missing_ok=True)
    if status is None:
        return 'timeout', None, payload
    code = os.waitstatus_to_exitcode(status)
    return 'done', code, payload


def _preload() -> None:
    """Import the heavy libraries once, so that every child starts with them."""
    import coverage  # noqa: F401
    import mcap.reader  # noqa: F401
    import numba  # noqa: F401
    import numpy  # noqa: F401
    import pytest  # noqa: F401
    import scipy.linalg
    import scipy.optimize
    import scipy.signal  # noqa: F401
    import yaml  # noqa: F401
    import zstandard  # noqa: F401

    for optional in (
        'hypothesis',
        'rosbags.rosbag2',
        'rosbags.typesys',
        'control',
        'mcap_ros2.decoder',
        'matplotlib.pyplot',
    ):
        try:
            __import__(optional)
        except ImportError:
            pass


def baseline(
    test_dirs: list[str], files: list[str], out_dir: Path
) -> tuple[dict[str, float], list[str], dict[str, dict[int, set[str]]]]:
    """Run the tests once under coverage: durations, failures, tests per line per file."""
    data_file = out_dir / 'baseline.coverage'
    data_file.unlink(missing_ok=True)

    def run() -> tuple[int, dict[str, Any]]:
        import coverage
        import pytest

        cov = coverage.Coverage(
            data_file=str(data_file), source=[str(ROOT / PACKAGE)], branch=False
        )
        cov.start()
        rec = _Recorder(cov)
        code = pytest.main(_pytest_args(test_dirs, stop_first=False), plugins=[rec])
        cov.stop()
        cov.save()
        return 0, {'code': int(code), 'durations': rec.durations, 'failed': rec.failed}

    state, _, payload = _fork(run, 3600.0, out_dir / 'baseline.log')
    if state != 'done' or 'durations' not in payload:
        raise SystemExit(
            f'baseline run failed ({state}, {payload}); see {out_dir / "baseline.log"}'
        )
    import coverage

    data = coverage.CoverageData(basename=str(data_file))
    data.read()
    by_file: dict[str, dict[int, set[str]]] = {}
    for rel in files:
        path = str(ROOT / rel)
        lines: dict[int, set[str]] = {}
        contexts = data.contexts_by_lineno(path) if path in data.measured_files() else {}
        for line, ctxs in contexts.items():
            tests = {c for c in ctxs if c}
            if tests:
                lines[line] = tests
        by_file[rel] = lines
    return payload['durations'], payload['failed'], by_file


def _function_lines(rel: str, qualname: str) -> tuple[int, int] | None:
    tree = ast.parse((ROOT / rel).read_bytes())
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and node.name == qualname:
            return node.lineno, node.end_lineno or node.lineno
    return None


def select_tests(
    m: Mutant, by_file: dict[str, dict[int, set[str]]], njit: dict[str, list[tuple[int, int]]]
) -> set[str]:
    """Tests that execute the mutated code (see the module notes)."""
    lines = by_file.get(m.file, {})
    if any(a <= m.line <= b for a, b in njit.get(m.file, [])):
        caller = _function_lines(*KERNEL_CALLER)
        if caller is None:
            return set()
        lines = by_file.get(KERNEL_CALLER[0], {})
        return set().union(*[t for ln, t in lines.items() if caller[0] <= ln <= caller[1]])
    if m.module_level:
        return set().union(*lines.values()) if lines else set()
    found: set[str] = set()
    for ln in range(m.line, m.end_line + 1):
        found |= lines.get(ln, set())
    return found


class _TestWatchdog:
    """pytest plugin of a mutant's child: a test running far beyond its baseline time ends the
    child with a timeout (a mutant that loops forever is caught at its first test, not after
    the whole selection's time)."""

    def __init__(self, limits: dict[str, float], result_path: Path | None) -> None:
        import threading

        self.limits = limits
        self.current: tuple[str, float] | None = None
        self.lock = threading.Lock()
        thread = threading.Thread(target=self._watch, daemon=True)
        thread.start()

    def pytest_runtest_setup(self, item: Any) -> None:
        with self.lock:
            self.current = (
                item.nodeid,
                time.monotonic() + self.limits.get(item.nodeid, PER_TEST_EXTRA_S),
            )

    def pytest_runtest_teardown(self, item: Any) -> None:
        with self.lock:
            self.current = None

    def _watch(self) -> None:
        while True:
            time.sleep(0.5)
            with self.lock:
                current = self.current
            if current is not None and time.monotonic() > current[1]:
                os._exit(TEST_TIMEOUT_EXIT)


def run_mutant(
    m: Mutant,
    tests: list[str],
    timeout_s: float,
    log_path: Path,
    limits: dict[str, float] | None = None,
) -> None:
    """Run one mutant's tests in a child; sets ``status``, ``killed_by``, ``seconds``."""
    source = m.source  # mutated when collected: edits made to the file since then don't shift it
    if m.file == KERNEL:
        source = source.replace(b'cache=True', b'cache=False')
    fullname = m.file[:-3].replace('/', '.')

    def run() -> tuple[int, dict[str, Any]]:
        import pytest

        sys.meta_path.insert(0, _MutantFinder(fullname, ROOT / m.file, source))
        sys.dont_write_bytecode = True
        rec = _Recorder()
        watchdog = _TestWatchdog(limits or {}, None)
        code = pytest.main(_pytest_args(tests, stop_first=True), plugins=[rec, watchdog])
        return 0, {'code': int(code), 'failed': rec.failed[:1]}

    t0 = time.monotonic()
    state, exit_code, payload = _fork(run, timeout_s, log_path)
    m.seconds = round(time.monotonic() - t0, 2)
    m.tests_run = len(tests)
    if state == 'timeout' or exit_code == TEST_TIMEOUT_EXIT:
        m.status = 'timeout'
        return
    code = payload.get('code')
    if code == 0:
        m.status = 'survived'
    elif code in (1, 2, 3, 4):
        m.status = 'killed'
        m.killed_by = (payload.get('failed') or [f'pytest exit {code}'])[0]
    else:
        m.status = 'error'
        m.killed_by = str(payload.get('error') or f'pytest exit {code}')


# ------------------------------------------------------------------------------------------------
# report


def load_justified() -> dict[str, str]:
    """Mutant id -> one line saying why the survivor is acceptable."""
    if not JUSTIFIED.exists():
        return {}
    import yaml

    loaded = yaml.safe_load(JUSTIFIED.read_text(encoding='utf-8')) or {}
    return {str(k): str(v) for k, v in loaded.items()}


def _rate(killed: int, ran: int) -> str:
    return f'{100.0 * killed / ran:.1f} %' if ran else '-'


def write_report(path: Path, mutants: list[Mutant], meta: dict[str, Any]) -> None:
    """The Markdown report: totals, per file and class, every surviving mutant."""
    justified = load_justified()
    ran = [m for m in mutants if m.status not in ('not run',)]
    dead = [m for m in ran if m.status in ('killed', 'timeout')]
    lines = [
        '# Mutation testing',
        '',
        (
            'Generated by `make mutation` (`tools/mutation.py`; operators, test selection and '
            'outcomes are described in its docstring). Do not edit by hand: justifications of '
            'surviving mutants live in `tools/mutation_justified.yaml`.'
        ),
        '',
        f'- command: `{meta["command"]}`',
        (
            f'- date: {meta["date"]}; wall time {meta["wall_s"] / 60:.1f} min (baseline '
            f'{meta["baseline_s"]:.0f} s), one mutant at a time, 2 cores shared with other work'
        ),
        (
            f'- tests: {", ".join(meta["test_dirs"])} ({meta["tests"]} tests; baseline failures '
            f'excluded from selection: {len(meta["baseline_failed"])})'
        ),
        f'- mutants: {len(mutants)} generated, {len(ran)} run'
        + (
            f' (time budget {meta["budget_s"]:.0f} s reached: the rest not run)'
            if len(ran) < len(mutants)
            else ''
        ),
        (
            f'- **kill rate {_rate(len(dead), len(ran))}** ({len(dead)} of {len(ran)}: killed '
            f'{sum(m.status == "killed" for m in ran)}, timeout '
            f'{sum(m.status == "timeout" for m in ran)}, survived '
            f'{sum(m.status == "survived" for m in ran)}, no test covers the line '
            f'{sum(m.status == "no tests" for m in ran)}, error '
            f'{sum(m.status == "error" for m in ran)})'
        ),
        *(
            [
                (
                    f'- re-run after new tests: {meta["rerun"]["ids"]} mutants on '
                    f'{meta["rerun"]["date"]} with `{meta["rerun"]["command"]}` '
                    f'({meta["rerun"]["wall_s"] / 60:.1f} min)'
                )
            ]
            if 'rerun' in meta
            else []
        ),
        (
            f'- kill rate of the mutants some fast test executes: '
            f'{_rate(len(dead), len([m for m in ran if m.status != "no tests"]))} (a line no '
            'fast test executes may be covered by test/graph, test/cli, test/net)'
        ),
        (
            f'- surviving mutants justified below: '
            f'{sum(m.id in justified for m in ran if m.status in ("survived", "no tests"))}'
        ),
        '',
        '## Per file',
        '',
        '| file | mutants run | killed | timeout | survived | no tests | kill rate |',
        '|---|---|---|---|---|---|---|',
    ]
    for rel in meta['files']:
        sub = [m for m in ran if m.file == rel]
        k = sum(m.status == 'killed' for m in sub)
        t = sum(m.status == 'timeout' for m in sub)
        lines.append(
            f'| {rel} | {len(sub)} | {k} | {t} | '
            f'{sum(m.status == "survived" for m in sub)} | '
            f'{sum(m.status == "no tests" for m in sub)} | {_rate(k + t, len(sub))} |'
        )
    lines += [
        '',
        '## Per class',
        '',
        '| class | mutants run | killed or timeout | kill rate |',
        '|---|---|---|---|',
    ]
    for kind in ('sign', 'gain', 'limit', 'index', 'offset', 'minmax', 'branch'):
        sub = [m for m in ran if m.kind == kind]
        d = sum(m.status in ('killed', 'timeout') for m in sub)
        lines.append(f'| {kind} | {len(sub)} | {d} | {_rate(d, len(sub))} |')
    survivors = [m for m in ran if m.status in ('survived', 'no tests', 'error')]
    lines += [
        '',
        '## Surviving mutants',
        '',
        (
            'Id, place, class and operator, the line before and after, and the justification '
            '(empty: not yet justified).'
        ),
        '',
    ]
    for m in sorted(survivors, key=lambda x: (x.file, x.line, x.operator)):
        why = justified.get(m.id, '')
        lines.append(
            f'- `{m.id}` {m.file}:{m.line} `{m.qualname}` {m.kind}: {m.operator} '
            f'({m.status}{", " + str(m.tests_run) + " tests" if m.tests_run else ""})'
        )
        lines.append(f'  - before: `{m.before[:160]}`')
        lines.append(f'  - after: `{m.after[:160]}`')
        if why:
            lines.append(f'  - justified: {why}')
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text('\n'.join(lines) + '\n', encoding='utf-8')


# ------------------------------------------------------------------------------------------------


def _short_argv(argv: list[str]) -> list[str]:
    """The arguments with a list of mutant ids replaced by its length."""
    out: list[str] = []
    in_ids = False
    count = 0
    for arg in [*argv, '--']:
        if in_ids and not arg.startswith('--'):
            count += 1
            continue
        if in_ids:
            out.append(f'<{count} ids>')
            in_ids = False
        in_ids = arg == '--ids'
        count = 0
        out.append(arg)
    return out[:-1]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument(
        '--files',
        nargs='*',
        default=DEFAULT_FILES,
        help='source files to mutate (default: core/ and the bag writer/reader)',
    )
    parser.add_argument(
        '--tests',
        nargs='*',
        default=list(DEFAULT_TESTS),
        help='test directories (missing ones are skipped)',
    )
    parser.add_argument(
        '--match', default='', help='only mutants whose id/qualname/line contains this text'
    )
    parser.add_argument('--kinds', nargs='*', default=None, help='only these classes')
    parser.add_argument(
        '--budget-s',
        type=float,
        default=5400.0,
        help='stop starting mutants after this many seconds (default 90 min)',
    )
    parser.add_argument('--max-mutants', type=int, default=0, help='run at most this many')
    parser.add_argument('--report', type=Path, default=ROOT / 'docs' / 'mutation.md')
    parser.add_argument('--out', type=Path, default=ROOT / 'runs' / 'mutation')
    parser.add_argument('--list', action='store_true', help='only list the mutants')
    parser.add_argument('--ids', nargs='*', default=None, help='run only these mutant ids')
    parser.add_argument(
        '--extra-tests',
        nargs='*',
        default=[],
        help="test files added to every mutant's selection (new kill tests, "
        'not in the reused coverage map)',
    )
    parser.add_argument(
        '--only-extra-tests',
        action='store_true',
        help='run only --extra-tests (re-running survivors of a full run against new tests)',
    )
    parser.add_argument(
        '--update',
        action='store_true',
        help="merge the results into the last run's results.json and report "
        '(with --ids: re-run some mutants after adding tests)',
    )
    parser.add_argument(
        '--reuse-baseline',
        action='store_true',
        help='reuse the coverage map of the last run (while developing tests '
        'a new test is not in it)',
    )
    parser.add_argument(
        '--resume-log',
        type=Path,
        default=None,
        help='take the outcomes of mutants already run from the log of an '
        'interrupted run of the same tree (no need to run them again)',
    )
    parser.add_argument(
        '--report-only',
        action='store_true',
        help='write the report from the last results.json (e.g. after adding justifications)',
    )
    args = parser.parse_args(argv)
    if args.report_only:
        saved = json.loads((args.out / 'results.json').read_text())
        write_report(args.report, [Mutant(**m) for m in saved['mutants']], saved['meta'])
        print(f'mutation: report {args.report}')
        return 0
    t_start = time.monotonic()
    os.environ.setdefault('MPLBACKEND', 'Agg')
    mutants = collect_mutants(list(args.files))
    if args.kinds:
        mutants = [m for m in mutants if m.kind in args.kinds]
    if args.match:
        mutants = [m for m in mutants if args.match in f'{m.id} {m.qualname} {m.before}']
    if args.ids is not None:
        wanted = set(args.ids)
        mutants = [m for m in mutants if m.id in wanted]
    if args.list:
        for m in mutants:
            print(f'{m.id}\t{m.file}:{m.line}\t{m.kind}\t{m.operator}\t{m.after[:100]}')
        counts: dict[str, int] = {}
        for m in mutants:
            counts[m.kind] = counts.get(m.kind, 0) + 1
        print(f'{len(mutants)} mutants', counts)
        return 0
    random.Random(0).shuffle(mutants)
    if args.max_mutants:
        mutants = mutants[: args.max_mutants]
    test_dirs = [d for d in args.tests if (ROOT / d).is_dir()]
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    _preload()
    print(
        f'mutation: {len(mutants)} mutants; baseline run of {" ".join(test_dirs)} under '
        'coverage...',
        flush=True,
    )
    t0 = time.monotonic()
    cached = out / 'baseline.json'
    if args.reuse_baseline and cached.exists():
        saved = json.loads(cached.read_text())
        durations, failed, baseline_s = saved['durations'], saved['failed'], saved['seconds']
        by_file = {
            rel: {int(k): set(v) for k, v in lines.items()}
            for rel, lines in saved['by_file'].items()
        }
    else:
        durations, failed, by_file = baseline(
            test_dirs, sorted(set(args.files) | {KERNEL_CALLER[0]}), out
        )
        baseline_s = time.monotonic() - t0
        cached.write_text(
            json.dumps(
                {
                    'durations': durations,
                    'failed': failed,
                    'seconds': baseline_s,
                    'by_file': {
                        rel: {str(k): sorted(v) for k, v in lines.items()}
                        for rel, lines in by_file.items()
                    },
                }
            )
        )
    print(
        f'mutation: baseline {baseline_s:.0f} s, {len(durations)} tests, '
        f'{len(failed)} failing (excluded)',
        flush=True,
    )
    njit = {rel: _njit_ranges(ast.parse((ROOT / rel).read_bytes())) for rel in args.files}
    bad = set(failed)
    resumed: dict[str, tuple[str, float, int, str]] = {}
    if args.resume_log is not None:
        pattern = re.compile(r'^\[\d+/\d+\] (killed|survived|timeout|error)\s+([\d.]+)s (\S+) ')
        for line in args.resume_log.read_text().splitlines():
            hit = pattern.match(line)
            if hit:
                resumed[hit.group(3)] = (hit.group(1), float(hit.group(2)), 0, '(earlier run)')
    deadline = t_start + args.budget_s
    for i, m in enumerate(mutants):
        if time.monotonic() > deadline:
            break
        tests = sorted(
            select_tests(m, by_file, njit) - bad, key=lambda t: (durations.get(t, 0.0), t)
        ) + list(args.extra_tests)
        if args.only_extra_tests:
            tests = list(args.extra_tests)  # the mutant survived the others already
        if not tests:
            m.status = 'no tests'
            print(
                f'[{i + 1}/{len(mutants)}] no tests         {m.id} {m.file}:{m.line} {m.operator}',
                flush=True,
            )
            continue
        if m.id in resumed:
            m.status, m.seconds, m.tests_run, m.killed_by = resumed[m.id]
            continue
        budget = TIMEOUT_FACTOR * sum(durations.get(t, 1.0) for t in tests) + TIMEOUT_EXTRA_S
        if m.file == KERNEL:
            budget += KERNEL_EXTRA_S
        budget += 30.0 * len(args.extra_tests)
        limits = {
            t: PER_TEST_FACTOR * durations.get(t, 1.0)
            + PER_TEST_EXTRA_S
            + (KERNEL_EXTRA_S if m.file == KERNEL else 0.0)
            for t in tests
        }
        run_mutant(m, tests, budget, out / 'last-mutant.log', limits)
        print(
            f'[{i + 1}/{len(mutants)}] {m.status:8s} {m.seconds:6.1f}s {m.id} {m.file}:{m.line}'
            f' {m.operator}',
            flush=True,
        )
    meta = {
        'command': (
            f'make mutation MUTATION_BUDGET_S={args.budget_s:.0f}'
            if os.environ.get('MAKELEVEL') and not args.ids
            else 'tools/mutation.py ' + ' '.join(_short_argv(argv or []))
        ),
        'date': time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime()),
        'wall_s': time.monotonic() - t_start,
        'baseline_s': baseline_s,
        'test_dirs': test_dirs,
        'tests': len(durations),
        'baseline_failed': failed,
        'budget_s': args.budget_s,
        'files': list(args.files),
    }
    if args.update:
        previous = json.loads((out / 'results.json').read_text())
        rerun = {m.id: m for m in mutants if m.status != 'not run'}
        rerun_count = len(rerun)
        merged = []
        for old in previous['mutants']:
            old.setdefault('source', b'')
            merged.append(rerun.pop(old['id'], None) or Mutant(**{**old, 'source': b''}))
        merged.extend(rerun.values())  # not in the earlier run (e.g. a line changed since)
        meta = {
            **previous['meta'],
            'rerun': {
                'command': meta['command'],
                'date': meta['date'],
                'ids': rerun_count,
                'extra_tests': list(args.extra_tests),
                'wall_s': meta['wall_s'],
            },
        }
        mutants = merged
    (out / 'results.json').write_text(
        json.dumps(
            {
                'meta': meta,
                'mutants': [
                    {k: v for k, v in asdict(m).items() if k != 'source'} for m in mutants
                ],
            },
            indent=1,
        )
    )
    write_report(args.report, mutants, meta)
    ran = [m for m in mutants if m.status != 'not run']
    dead = sum(m.status in ('killed', 'timeout') for m in ran)
    print(
        f'mutation: kill rate {_rate(dead, len(ran))} ({dead}/{len(ran)}); report '
        f'{args.report}; {meta["wall_s"] / 60:.1f} min'
    )
    return 0


if __name__ == '__main__':
    sys.exit(main(sys.argv[1:] if len(sys.argv) > 1 else None))
