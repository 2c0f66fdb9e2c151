"""Fixtures of the bag tests; the helpers live in bag_samples (a name no other test dir uses:
every test directory's conftest is a module called ``conftest``)."""

from __future__ import annotations

from pathlib import Path

import pytest
from bag_samples import write_sample_bag


@pytest.fixture
def sample_bag(tmp_path: Path) -> Path:
    return write_sample_bag(tmp_path / 'run')
