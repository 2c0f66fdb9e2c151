"""Exceptions of the bag layer."""

from __future__ import annotations

from pathlib import Path

__all__ = ['BagError']


class BagError(ValueError):
    """A bag file or directory is missing, unfinished, truncated or corrupt.

    Parameters
    ----------
    path : str or Path
        The file (or directory) concerned; it starts the message.
    problem : str
        What is wrong with it.
    """

    def __init__(self, path: str | Path, problem: str) -> None:
        self.path = Path(path)
        self.problem = problem
        super().__init__(f'{self.path}: {problem}')
