"""What the emulated box records and returns: its per-cycle state log and the outcome of a
motion. Time in s, joint positions in rad, torques in Nm."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from drivers.errors import NO_ERRORS, ErrorFlags

#: The box's control period, s (1 kHz).
DT = 1e-3


@dataclass(frozen=True)
class CycleLog:
    """Per-cycle state, one row per cycle: box time (s), measured q (rad), dq (rad/s),
    commanded q_c (rad), estimated external torque (Nm), robot mode (RobotMode value)."""

    time_s: np.ndarray
    q: np.ndarray
    dq: np.ndarray
    q_c: np.ndarray
    tau_ext: np.ndarray
    mode: np.ndarray

    def __len__(self) -> int:
        return len(self.time_s)

    @staticmethod
    def empty() -> "CycleLog":
        z7 = np.zeros((0, 7))
        return CycleLog(np.zeros(0), z7, z7, z7, z7, np.zeros(0, dtype=np.int8))

    @staticmethod
    def concat(logs: "list[CycleLog]") -> "CycleLog":
        logs = [lg for lg in logs if len(lg)]
        if not logs:
            return CycleLog.empty()
        return CycleLog(*(np.concatenate([getattr(lg, f) for lg in logs])
                          for f in ("time_s", "q", "dq", "q_c", "tau_ext", "mode")))

    def tail(self, n: int) -> "CycleLog":
        return CycleLog(*(getattr(self, f)[-n:] for f in ("time_s", "q", "dq", "q_c", "tau_ext", "mode")))


class CycleRing:
    """The last ``size`` cycles of a ``CycleLog``, in fixed arrays: appending a part writes
    its rows in place (no allocation at the 1 kHz tick), ``log()`` returns them in order."""

    _FIELDS = ("time_s", "q", "dq", "q_c", "tau_ext", "mode")

    def __init__(self, size: int):
        if size < 1:
            raise ValueError(f"ring size {size}: must be >= 1")
        self.size = size
        self._arrays: dict[str, np.ndarray] = {"time_s": np.zeros(size), "q": np.zeros((size, 7)), "dq": np.zeros((size, 7)),
                        "q_c": np.zeros((size, 7)), "tau_ext": np.zeros((size, 7)),
                        "mode": np.zeros(size, dtype=np.int8)}
        self._next = 0  # where the next row goes
        self._count = 0  # rows held, <= size

    def append(self, part: CycleLog) -> None:
        n = len(part)
        if n == 0:
            return
        if n >= self.size:  # only the newest rows stay
            for f in self._FIELDS:
                self._arrays[f][:] = getattr(part, f)[-self.size:]
            self._next, self._count = 0, self.size
            return
        end = self._next + n
        first = min(end, self.size) - self._next  # rows before the wrap
        for f in self._FIELDS:
            a, v = self._arrays[f], getattr(part, f)
            a[self._next:self._next + first] = v[:first]
            if first < n:
                a[:n - first] = v[first:]
        self._next = end % self.size
        self._count = min(self._count + n, self.size)

    def log(self) -> CycleLog:
        """The rows held, oldest first (copies)."""
        if self._count < self.size:
            idx = np.arange(self._count)
        else:
            idx = (np.arange(self.size) + self._next) % self.size
        return CycleLog(*(self._arrays[f][idx] for f in self._FIELDS))


@dataclass(frozen=True)
class MotionOutcome:
    """How a call to ``ControllerBox.stream`` ended.

    status: "running" (more commands expected), "finished" (at rest at the last command,
    Idle), "stopped" (braked on request, Idle), "aborted" (a check fired; Reflex mode) or
    "user_stopped". ``errors``/``detail``/``cycle`` describe an abort; ``consumed`` is the
    number of commands taken from the call; ``tail`` the last cycles of state (empty while
    "running").
    """

    status: str
    consumed: int
    errors: ErrorFlags = NO_ERRORS
    cycle: int = -1
    time_s: float = float("nan")
    detail: str = ""
    stop_reason: Optional[str] = None
    tail: CycleLog = field(default_factory=CycleLog.empty)
