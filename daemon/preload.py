"""Imported by the job forkserver (``daemon.worker``) before it forks a child:
loads the optimizer's compiled kernels once, so that every job's child starts
with them (a child loading them itself would pay ~0.5 s a job, and memory for
its own copy). On the first run after an install this compiles them (~30 s).

:data:`STATE` records what happened, for the children to report
(:meth:`daemon.worker.Worker.warm_up`): ``seconds`` it took, ``compiled``
(numba found no cached code for some kernel and compiled it), or ``error``.
"""

import time

STATE: dict = {}


def _compiled_kernels() -> int:
    """How many of the kernels numba compiled in this process (no cache hit)."""
    from gcode import kernels

    count = 0
    for value in vars(kernels).values():
        stats = getattr(value, "stats", None)
        misses = getattr(stats, "cache_misses", None)
        if misses:
            count += sum(misses.values())
    return count


def _preload() -> None:
    started = time.perf_counter()
    try:
        from gcode.pipeline import load_kernels

        load_kernels()
        STATE.update(seconds=time.perf_counter() - started, compiled=_compiled_kernels() > 0)
    except Exception as exc:  # noqa: BLE001 - a child then loads them itself, and fails visibly
        STATE.update(seconds=time.perf_counter() - started, error=f"{type(exc).__name__}: {exc}")


_preload()
