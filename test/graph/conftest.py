"""Graph tests: each gets its own ROS domain and loopback-only discovery."""

import itertools
import os

import pytest

os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
_ids = itertools.count()


@pytest.fixture
def domain_id():
    """A domain of this test's own (10..79, offset by the process id between runs)."""
    return 10 + (os.getpid() + 3 * next(_ids)) % 70
