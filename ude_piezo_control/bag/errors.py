"""Exceptions of the bag layer."""

from __future__ import annotations

from pathlib import Path

__all__ = ['BagError']


class BagError(ValueError):
    """A bag file or directory (``path``, which starts the message) is missing, unfinished,
    truncated or corrupt: ``problem``."""

    def __init__(self, path: str | Path, problem: str) -> None:
        self.path = Path(path)
        self.problem = problem
        super().__init__(f'{self.path}: {problem}')
