"""For every test directory: this run's ROS domains (``ude_test_domains``) and their guards.

Being the top-level conftest, this file also puts ``test/`` on ``sys.path``, so any test dir
can ``import ude_test_domains``. Before the first test: ``ROS_DOMAIN_ID`` is checked (a bad
value stops the run with one line), set to its documented default when missing (so every child
and every rclpy context without an explicit domain uses the block), and the guards are
installed. After every test: no process started by the test may be left; after every test module:
no rclpy context it made may still be up (a leftover participant keeps its nodes visible in its
domain, where a later test's gate would count its subscriptions as the ones it waits for).
"""

from __future__ import annotations

import os

import pytest
import ude_test_domains as domains

_MARK = domains.run_mark()


def pytest_configure(config: pytest.Config) -> None:
    try:
        block = domains.run_block()
    except domains.DomainError as exc:
        raise pytest.UsageError(str(exc)) from None
    os.environ[domains.ENV] = str(block[0])
    os.environ[domains.RUN_MARK_ENV] = _MARK
    domains.clean_zombie_shared_memory()  # left by SIGKILLed nodes of earlier runs
    domains.install_guards()


def pytest_unconfigure(config: pytest.Config) -> None:
    domains.remove_guards()


def pytest_report_header(config: pytest.Config) -> str:
    block = domains.run_block()
    return f'ROS domains of this run: {block[0]}..{block[-1]} ({domains.ENV}={block[0]})'


@pytest.fixture
def domain_id() -> int:
    """A ROS domain of this test's own: the next one of the run's block."""
    return domains.next_domain()


@pytest.fixture
def fresh_domain_id():
    """Call for one more domain of the block (another than the previous call's)."""
    return domains.next_domain


@pytest.fixture(autouse=True)
def _no_process_left_behind():
    yield
    left = domains.reap_leftovers(_MARK)
    if left:
        pytest.fail(
            'processes started by this test were still running after it (killed: '
            + '; '.join(f'{pid} {cmd[:120]}' for pid, cmd in left.items())
            + ')',
            pytrace=False,
        )


@pytest.fixture(autouse=True, scope='module')
def _no_ros_context_left_behind(request: pytest.FixtureRequest):
    yield
    left = domains.live_contexts()
    if left:
        where = ', '.join(f'domain {c.get_domain_id()}' for c in left)
        for c in left:
            c.try_shutdown()
        pytest.fail(
            f'{request.module.__name__} left {len(left)} rclpy context(s) up ({where}); '
            'shut down now',
            pytrace=False,
        )
