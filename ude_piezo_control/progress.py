"""The package's one progress bar: tqdm on stderr, or nothing at all.

Every command that shows progress uses :class:`ProgressBar`: the study's worker pool and
``compare`` (runs done, counted up with :meth:`ProgressBar.advance`) and ``ude-piezo analyze``
(messages read out of a total known only while reading, set with :meth:`ProgressBar.update`,
the signature of the bag reader's progress callback). A disabled bar writes nothing and does
not import tqdm. Bars go to stderr and are cleared when closed (``leave=False``), so they
never mix into a table or ``--json`` on stdout.
"""

from __future__ import annotations

import sys
from types import TracebackType
from typing import Any

__all__ = ['ProgressBar']


class ProgressBar:
    """A tqdm bar on stderr, or a bar that does nothing (``enabled=False``).

    Parameters
    ----------
    desc : str
        Text in front of the bar.
    total : int, optional
        Number of units expected (0: not known yet; :meth:`update` may set it later).
    unit : str, optional
        Name of one unit (``'run'``, ``'msg'``).
    unit_scale : bool, optional
        Show large counts with SI prefixes (12.3k).
    enabled : bool, optional
        False: nothing is shown and tqdm is not imported.
    """

    def __init__(
        self,
        desc: str,
        *,
        total: int = 0,
        unit: str = 'it',
        unit_scale: bool = False,
        enabled: bool = True,
    ) -> None:
        self._tqdm: Any = None
        if enabled:
            from tqdm import tqdm

            self._tqdm = tqdm(
                total=total,
                desc=desc,
                unit=unit,
                unit_scale=unit_scale,
                leave=False,
                file=sys.stderr,
            )

    @property
    def enabled(self) -> bool:
        """Whether the bar is shown."""
        return self._tqdm is not None

    @property
    def done(self) -> int:
        """Units done so far (0 for a disabled bar)."""
        return int(self._tqdm.n) if self._tqdm is not None else 0

    @property
    def total(self) -> int:
        """Units expected (0: not known; 0 for a disabled bar)."""
        return int(self._tqdm.total or 0) if self._tqdm is not None else 0

    def advance(self, n: int = 1) -> None:
        """Count ``n`` more units done."""
        if self._tqdm is not None:
            self._tqdm.update(n)

    def update(self, done: int, total: int) -> None:
        """Set the bar to ``done`` of ``total`` units (a reader's progress callback)."""
        t = self._tqdm
        if t is None:
            return
        if t.total != total:
            t.total = total
        t.n = done
        t.refresh()

    def close(self) -> None:
        """Remove the bar from the terminal (idempotent)."""
        if self._tqdm is not None:
            self._tqdm.close()

    def __enter__(self) -> ProgressBar:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
