"""The ROS 2 domains a test run may use, derived from ``ROS_DOMAIN_ID`` (one place for all dirs).

A test run uses the block of ``BLOCK_SIZE`` = 4 domains ``ROS_DOMAIN_ID .. ROS_DOMAIN_ID + 3``
and no other domain: two runs on one machine whose ``ROS_DOMAIN_ID`` values are at least 4
apart never hear each other. ``ROS_DOMAIN_ID`` unset or empty means ``DEFAULT_DOMAIN_ID`` (42,
as in the Makefile), never a number made from the process id. The whole block must lie in
``0..100``: a domain d owns the 250 UDP ports 7400 + 250 d .. 7649 + 250 d (the RTPS port
mapping, Fast DDS defaults), and for d <= 100 all of them lie below Linux's ephemeral port range
(32768..60999), where other programs' sockets would collide with them and where the network
tests (``test/net``), which tell DDS packets apart by these ports, would count foreign traffic.
(The ROS 2 documentation calls 0..101 safe, counting only the ports of the first participants;
232 is the last domain whose ports fit in 16 bits.) Any other value stops the run before the
first test with one line naming the variable, its value and the bound.

Tests take their domains from the ``domain_id`` / ``fresh_domain_id`` fixtures
(``test/conftest.py``) or from :func:`next_domain`: consecutive requests go round the block, so
consecutive graphs get different domains; a process or context given no domain uses the block's
first (``test/conftest.py`` puts it in ``ROS_DOMAIN_ID`` when that is unset). The graphs of one
run do not run at the same time, and ``test/conftest.py`` checks after every test that no process
it started is left (:func:`reap_leftovers`).

``test/conftest.py`` also guards the rule for the whole run (:func:`install_guards`): a ROS
context initialised in this process and a child process whose environment sets
``ROS_DOMAIN_ID`` must use a domain of the block, or the call raises :class:`DomainError`.

The module has a name no other test directory uses: every directory's ``conftest`` is a module
called ``conftest``, so helpers imported from one would come from whichever directory ran first.
"""

from __future__ import annotations

import contextlib
import itertools
import os
import signal
import subprocess
import time
import weakref
from pathlib import Path
from typing import Any, Iterator

ENV = 'ROS_DOMAIN_ID'
BLOCK_SIZE = 4
DEFAULT_DOMAIN_ID = 42
#: Domains whose whole RTPS port range lies below Linux's ephemeral ports (inclusive).
LOWEST_DOMAIN_ID, HIGHEST_DOMAIN_ID = 0, 100
#: Set in os.environ by test/conftest.py; every process this run starts inherits it.
RUN_MARK_ENV = 'UDE_PIEZO_TEST_RUN'


class DomainError(ValueError):
    """A domain outside this run's block, or a ROS_DOMAIN_ID no block can be made from."""


def domain_block(value: str | None) -> range:
    """The block of domains a test run with ``ROS_DOMAIN_ID=value`` uses (None: unset).

    Raises :class:`DomainError` (one line naming the variable, value and bound) when the value
    is not an integer or the block would leave ``0..100``.
    """
    if value is None or not value.strip():
        base = DEFAULT_DOMAIN_ID
    else:
        try:
            base = int(value, 10)
        except ValueError:
            raise DomainError(
                f'{ENV}={value!r} is not an integer (the tests use the domains '
                f'{ENV} .. {ENV}+{BLOCK_SIZE - 1})'
            ) from None
    top = HIGHEST_DOMAIN_ID - (BLOCK_SIZE - 1)
    if not LOWEST_DOMAIN_ID <= base <= top:
        raise DomainError(
            f'{ENV}={value}: the tests use the {BLOCK_SIZE} domains {base}..'
            f'{base + BLOCK_SIZE - 1}, which must lie within {LOWEST_DOMAIN_ID}..'
            f'{HIGHEST_DOMAIN_ID} (DDS ports below the ephemeral range): use {ENV} in '
            f'{LOWEST_DOMAIN_ID}..{top}'
        )
    return range(base, base + BLOCK_SIZE)


def run_block() -> range:
    """This run's block (from the environment)."""
    return domain_block(os.environ.get(ENV))


_counter = itertools.count()


def next_domain() -> int:
    """The next domain of the block, round the block (a test's own, unlike its neighbours')."""
    block = run_block()
    return block[next(_counter) % len(block)]


def check_domain(domain: int, what: str) -> None:
    """Raise :class:`DomainError` unless ``domain`` is in this run's block."""
    block = run_block()
    if domain not in block:
        raise DomainError(
            f"{what} uses ROS domain {domain}, outside this test run's block {block[0]}.."
            f'{block[-1]} ({ENV}={os.environ.get(ENV)}; {BLOCK_SIZE} domains): take domains '
            'from the domain_id / fresh_domain_id fixtures or ude_test_domains.next_domain()'
        )


# -- guards for the whole run ---------------------------------------------------------------

_guards: dict[str, Any] = {}
_disabled = [0]
#: Every rclpy context initialised in this process (see `live_contexts`).
_contexts: weakref.WeakSet[Any] = weakref.WeakSet()


@contextlib.contextmanager
def unguarded() -> Iterator[None]:
    """Let a test start a child with a domain outside the block (a child that runs no ROS)."""
    _disabled[0] += 1
    try:
        yield
    finally:
        _disabled[0] -= 1


def _check_child_env(env: Any) -> None:
    value = (os.environ if env is None else env).get(ENV)
    if value is None or _disabled[0]:
        return
    try:
        domain = int(value)
    except ValueError:
        raise DomainError(f'a child process gets {ENV}={value!r}, not an integer') from None
    check_domain(domain, f'a child process ({ENV}={value})')


def install_guards() -> None:
    """Refuse ROS contexts and child processes outside the block for the rest of the run."""
    if _guards:
        return
    original_popen = subprocess.Popen.__init__

    def popen_init(self: Any, *args: Any, **kwargs: Any) -> None:
        _check_child_env(kwargs.get('env'))
        original_popen(self, *args, **kwargs)

    subprocess.Popen.__init__ = popen_init  # type: ignore[method-assign]
    _guards['popen'] = original_popen
    try:
        from rclpy.context import Context
    except ImportError:  # an install without ROS: no context can be made anyway
        return
    original_init = Context.init

    def context_init(self: Any, *args: Any, **kwargs: Any) -> None:
        original_init(self, *args, **kwargs)
        _contexts.add(self)
        domain = self.get_domain_id()
        if domain not in run_block() and not _disabled[0]:
            self.try_shutdown()
            check_domain(domain, 'an rclpy context')

    Context.init = context_init  # type: ignore[method-assign]
    _guards['context'] = (Context, original_init)


def live_contexts() -> list[Any]:
    """rclpy contexts of this process that are still up (their DDS participants too)."""
    return [c for c in list(_contexts) if c.ok()]


def remove_guards() -> None:
    """Undo :func:`install_guards`."""
    if 'popen' in _guards:
        subprocess.Popen.__init__ = _guards.pop('popen')  # type: ignore[method-assign]
    if 'context' in _guards:
        cls, original = _guards.pop('context')
        cls.init = original


# -- leftover processes -----------------------------------------------------------------------


def run_mark() -> str:
    """A token unique to this run (pid and start time), inherited by every child."""
    return f'{os.getpid()}-{time.time_ns()}'


def leftover_processes(mark: str) -> dict[int, str]:
    """{pid: command line} of the running processes whose environment carries ``mark``.

    Those were started by this run (directly or by a child); zombies and this process are not
    listed, nor multiprocessing's helper processes (they live as long as the run by design).
    """
    needle = f'{RUN_MARK_ENV}={mark}'.encode()
    found = {}
    for entry in Path('/proc').iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            if needle not in (entry / 'environ').read_bytes().split(b'\0'):
                continue
            cmd = (
                (entry / 'cmdline')
                .read_bytes()
                .replace(b'\0', b' ')
                .decode(errors='replace')
                .strip()
            )
            state = (entry / 'stat').read_text().rsplit(')', 1)[1].split()[0]
        except OSError:  # gone, or not ours to read
            continue
        if state != 'Z' and cmd and 'multiprocessing' not in cmd:
            found[int(entry.name)] = cmd
    return found


def reap_leftovers(mark: str, grace_s: float = 5.0) -> dict[int, str]:
    """Wait ``grace_s`` for this run's leftover processes to end, then SIGKILL them by pid.

    Returns what was left after the grace time (empty: nothing was left).
    """
    deadline = time.monotonic() + grace_s
    left = leftover_processes(mark)
    while left and time.monotonic() < deadline:
        time.sleep(0.05)  # polling the condition "no process of ours is left"
        left = leftover_processes(mark)
    for pid in left:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)  # started by this run (it carries the run's mark)
    return left


def clean_zombie_shared_memory() -> str:
    """Remove Fast DDS shared-memory segments and ports whose owners are gone (``fastdds shm
    clean``, the tool the venv's Fast DDS ships); returns its report, '' if it is not there.

    SIGKILLed nodes (the fault tests kill some on purpose) leave their segments in /dev/shm.
    Three clean-clone CI runs on one machine: with 1042 such files left over from a day of
    runs, two runs in a row lost the first 247 and 841 ``/reference`` samples of a
    process-mode graph to the recorder (reported as lost messages; the test failed); after the
    tool removed 346 zombie segments the next run passed. Only zombies are removed: a segment
    a live process holds stays.
    """
    import sys

    tool = Path(sys.prefix) / 'tools' / 'fastdds' / 'fastdds.py'
    if not tool.exists():
        return ''
    run = subprocess.run(
        [sys.executable, str(tool), 'shm', 'clean'], capture_output=True, text=True, timeout=60
    )
    return run.stdout.strip()
