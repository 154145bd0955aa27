"""Imported by the job forkserver (``daemon.worker``) before it forks a child:
loads the optimizer's compiled kernels once, so that every job's child starts
with them (a child loading them itself would pay ~0.5 s a job, and memory for
its own copy). On the first run after an install this compiles them (~25 s).
"""

try:
    from gcode.pipeline import load_kernels

    load_kernels()
except Exception:       # noqa: BLE001 - a child then loads them itself, and fails visibly
    pass
