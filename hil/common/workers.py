"""Worker processes that do not outlive the process that started them.

A ``ProcessPoolExecutor``'s workers wait on their call queue for ever when the parent is
killed (SIGKILL, OOM killer, a power button on the GUI): nothing tells them, and they keep
their pybullet scenes and a core each, re-parented to PID 1. ``exit_with_parent`` runs in
each worker (as the pool's ``initializer``, or from one): a daemon thread polls the parent
PID and ends the worker with ``os._exit`` once the parent is gone (re-parenting changes
``os.getppid()``), whatever the worker's main thread is doing. Used by the planning pool
(``hil.planning.planner``) and the calibration pool (``hil.imaging.projections``). It also puts the worker
in the normal scheduling class (``normal_scheduling``).
"""

from __future__ import annotations

import os
import threading
import time

#: How often a worker checks its parent, s: a dead parent's workers are gone within about this.
PARENT_POLL_S = 0.25


def exit_with_parent(parent: int, period_s: float = PARENT_POLL_S) -> None:
    """Exit this process (``os._exit(0)``) once its parent ``parent`` (a PID) is gone.

    Call it in the worker, first thing (e.g. ``ProcessPoolExecutor(initializer=exit_with_parent,
    initargs=(os.getpid(),))``); ``parent`` is the PID of the process that made the pool, taken
    there (a worker cannot learn it afterwards: once re-parented, ``getppid`` names the reaper).
    """
    if os.getppid() != parent:  # the parent died before the worker got here
        os._exit(0)
    normal_scheduling()

    def watch() -> None:
        while True:
            time.sleep(period_s)
            if os.getppid() != parent:
                os._exit(0)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def normal_scheduling() -> None:
    """Put this thread back in the normal time-sharing class (SCHED_OTHER, priority 0) if it
    inherited a real-time one (SCHED_FIFO or SCHED_RR, e.g. from a thread libfranka raised):
    background work must never run in real time beside the arm's control loop."""
    rt = {getattr(os, n) for n in ("SCHED_FIFO", "SCHED_RR") if hasattr(os, n)}
    if hasattr(os, "sched_getscheduler") and os.sched_getscheduler(0) in rt:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
