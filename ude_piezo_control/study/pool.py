"""Many cases on a pool of worker processes (2 by default: both cores), in task order.

The compiled kernels are compiled (or loaded from numba's cache) once in the parent before the
workers are forked, so each worker starts with them in memory. Progress goes to the package's
:class:`~ude_piezo_control.progress.ProgressBar` on stderr.
"""

from __future__ import annotations

from typing import Any, Callable, Sequence

from ..core.errors import ParameterError
from ..progress import ProgressBar

__all__ = ['run_pool']


def _warm_up() -> None:
    """Compile (or load from cache) every kernel before the workers are forked."""
    from ..baselines import inverse_pi_baseline, simulate_baseline
    from ..core.plant import preset
    from ..core.reference import Sine
    from ..core.simulate import simulate
    from ..core.ude import ControllerParameters

    p = preset('default')
    simulate(p, ControllerParameters(), Sine(1100.0), steps=8)
    simulate_baseline(p, inverse_pi_baseline(p), Sine(1100.0), steps=8)


def run_pool(
    func: Callable[[Any], Any],
    tasks: Sequence[Any],
    *,
    workers: int = 2,
    desc: str = 'runs',
    progress: bool = True,
) -> list[Any]:
    """``[func(t) for t in tasks]`` on ``workers`` processes, results in task order.

    ``func`` and the tasks must be picklable when ``workers > 1`` (a module-level function).
    With one worker or one task everything runs in this process. ``progress``: a bar of the
    runs done on stderr.
    """
    if workers < 1:
        raise ParameterError('workers', workers, 'must be >= 1')
    out: list[Any] = [None] * len(tasks)
    with ProgressBar(desc, total=len(tasks), unit='run', enabled=progress) as bar:
        if workers == 1 or len(tasks) <= 1:
            for i, t in enumerate(tasks):
                out[i] = func(t)
                bar.advance()
            return out
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed

        _warm_up()
        methods = mp.get_all_start_methods()
        ctx = mp.get_context('fork' if 'fork' in methods else 'spawn')
        with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as ex:
            futures = {ex.submit(func, t): i for i, t in enumerate(tasks)}
            for fut in as_completed(futures):
                out[futures[fut]] = fut.result()
                bar.advance()
        return out
