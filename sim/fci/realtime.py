"""The FCI server's process set-up for its 1 kHz loop: a real-time scheduling class and a
pinned core where the process may, a 1 ns timer slack, and the garbage collector kept out of
the ticks. Each step that the process may not take is said, not fatal: the emulator then
runs in the normal class, and its tick timing shows it (``benchmarks/emulator_timing.py``)."""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os

_PR_SET_TIMERSLACK = 29  # linux/prctl.h


def set_up(enabled: bool, priority: int, cpu: int) -> str:
    """Apply what the process may of: pin to ``cpu`` (-1: the last core allowed), SCHED_FIFO at
    ``priority``, timer slack 1 ns. Returns one line saying what took effect and what not."""
    if not enabled:
        return "normal scheduling, not pinned (emulator.realtime = false)"
    said = []
    try:
        allowed = sorted(os.sched_getaffinity(0))
        core = allowed[-1] if cpu < 0 else cpu
        if core not in allowed:
            said.append(f"not pinned: emulator.cpu = {cpu} is not among the cores this process may use {allowed}")
        else:
            os.sched_setaffinity(0, {core})
            said.append(f"pinned to CPU {core} of {allowed}")
    except (AttributeError, OSError) as exc:
        said.append(f"not pinned ({exc})")
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        said.append(f"SCHED_FIFO priority {priority}")
    except (AttributeError, PermissionError, OSError) as exc:
        said.append(f"normal scheduling: SCHED_FIFO not permitted ({exc}; run as root, give the interpreter "
                    "CAP_SYS_NICE, or allow an rtprio in /etc/security/limits.conf)")
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        if libc.prctl(_PR_SET_TIMERSLACK, 1, 0, 0, 0) == 0:
            said.append("timer slack 1 ns")
    except (OSError, AttributeError):
        pass
    return ", ".join(said)


def quiet_gc() -> None:
    """Move everything built so far (the lab, the models) out of the collector's sight and
    switch automatic collection off: the loop collects itself between motions (``collect``)."""
    gc.collect()
    gc.freeze()
    gc.disable()


def collect() -> None:
    """A collection of the young generations (fast: the set-up is frozen)."""
    gc.collect(1)
