"""The collision monitor as a per-cycle stop condition of the arm driver.

The driver calls the guard every 1 ms cycle with the arm state; the guard keeps a short
history of joint states (so the self-filter can use the state at each image's timestamp) and,
at the cameras' frame rate, reads the cameras and runs the monitor on the current state and
the part of the timed trajectory still ahead within the look-ahead horizon. When the monitor
says stop, or anything in it fails (a camera error, a stale frame, an exception), the guard
returns a reason and the driver brakes the arm to rest: it fails closed.
"""

from __future__ import annotations

from collections import deque
from typing import Any, Optional, Sequence

import numpy as np

from drivers.base import ArmState, StopCondition
from drivers.trajectory import JointTrajectory


class MonitorGuard:
    """Runs ``monitor`` (a ``safety.monitor.CollisionMonitor``) on ``cameras`` at ``fps``.

    Args:
        horizon_s: look-ahead along the remaining trajectory, s.
        history_s: how much joint-state history is kept for the self-filter, s.
    """

    def __init__(self, monitor, cameras: Sequence, fps: float, horizon_s: float, history_s: float = 1.0):
        self.monitor, self.cameras = monitor, list(cameras)
        self.period_s = 1.0 / fps
        self.horizon_s = horizon_s
        self._hist: deque = deque(maxlen=max(2, int(history_s * 1000)))
        self.last_decision = None
        self.updates = 0

    # -- joint state lookup for the self-filter ---------------------------------------
    def q_at(self, t: float) -> np.ndarray:
        """Joint positions (rad) at box time ``t`` (s), linearly interpolated in the history."""
        if not self._hist:
            raise LookupError("no joint state recorded yet")
        times = np.fromiter((h[0] for h in self._hist), float, len(self._hist))
        k = int(np.searchsorted(times, t))
        if k <= 0:
            return self._hist[0][1]
        if k >= len(times):
            return self._hist[-1][1]
        (t0, q0), (t1, q1) = self._hist[k - 1], self._hist[k]
        w = 0.0 if t1 <= t0 else (t - t0) / (t1 - t0)
        return q0 + w * (q1 - q0)

    def record(self, state: ArmState) -> None:
        self._hist.append((state.time_s, np.asarray(state.q, dtype=float).copy()))

    # -- one check ----------------------------------------------------------------------
    def check(self, state: ArmState, future_qs: np.ndarray):
        """Read the cameras and run the monitor once; returns its decision."""
        frames = [cam.read() for cam in self.cameras]
        self.updates += 1
        dec = self.monitor.update(frames, self.q_at, state.q, future_qs, state.time_s)
        self.last_decision = dec
        return dec

    def condition(self, trajectory: JointTrajectory) -> StopCondition:
        """The stop condition for one motion along ``trajectory`` (one call per cycle)."""
        rows = trajectory.positions
        step = max(1, int(round(0.01 / trajectory.dt)))  # future configurations every 10 ms
        ahead = int(round(self.horizon_s / trajectory.dt))
        count: dict[str, Any] = {"k": -1, "next": None}

        def stop(state: ArmState) -> Optional[str]:
            count["k"] += 1
            self.record(state)
            if count["next"] is not None and state.time_s < count["next"]:
                return None
            count["next"] = state.time_s + self.period_s
            k = min(count["k"], len(rows) - 1)
            future = rows[k:k + ahead + 1:step]
            try:
                dec = self.check(state, future)
            except Exception as exc:  # fail closed: anything wrong in the monitor stops the arm
                return f"monitor failed ({type(exc).__name__}: {exc})"
            return dec.reason if dec.stop else None

        return stop
