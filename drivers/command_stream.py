"""Joint position commands for a controller box that fills missing commands itself.

When a command does not reach the box in time, the box bridges the cycle by extrapolating
its last three commands with constant acceleration (FCI_PROTOCOL.md). The reference
trajectory meanwhile has jerk, so after a gap of k cycles the box's command is off the
reference by about jerk * (k * 1 ms)^3 / 6. Re-joining the reference at once turns that
offset into a third finite difference of offset / (1 ms)^3 (2e-5 rad gives 2e4 rad/s^3,
above every joint's jerk limit): the box raises acceleration_discontinuity, and the
acquisition loses a way-point to a reflex no real fault caused.

``CommandStream`` avoids that. It compares every state's desired position with the command
it sent for that cycle. When they differ (the box bridged, or a command came too late), it
reconstructs the box's last three commands from the state (q_d, dq_d, ddq_d are the box's
own finite differences), takes the error e = box command - reference over those cycles, and
plans with Ruckig a jerk-limited return of e to zero (position, velocity and acceleration)
within the limit headroom the reference leaves (limits * (1 - speed_factor), less a
margin). The commands are then reference + e(t). Why this keeps every finite difference
within the limits: the quadratic through the last three box commands continues C2 into the
Ruckig profile, and a finite difference of samples of a C2 function with bounded jerk is a
weighted mean of that jerk (a B-spline kernel), so |third difference| <= max jerk * dt^3;
the reference's own differences add at most speed_factor * limits. A gap during the return
simply re-plans from the box's new state; the return never accumulates error.

Units: rad, rad/s, rad/s^2, rad/s^3, s; ticks are box cycles (1 ms, the state's message id).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Optional

import numpy as np

DT = 0.001

#: A state's q_d counts as the command we sent when it agrees to this, rad. Commands travel
#: as float64 but states as float32 (FCI protocol 10), whose rounding is up to 1.2e-7 rad
#: for |q| < 4 rad. A gap the box bridged closer than this to the reference is left alone:
#: re-joining it costs at most about 3 * 3e-7 rad / (1 ms)^3 = 900 rad/s^3 of jerk, inside
#: the margin ``Headroom.of`` keeps (a tenth of the smallest jerk limit, 3750 rad/s^3).
MATCH_TOL_RAD = 3e-7


@dataclass(frozen=True)
class Headroom:
    """Per-joint limits (7,) available to the return to the reference: rad/s, rad/s^2, rad/s^3."""

    dq_max: np.ndarray
    ddq_max: np.ndarray
    dddq_max: np.ndarray

    @staticmethod
    def of(limits, speed_factor: float, margin: float = 0.1, floor: float = 0.05) -> "Headroom":
        """What ``limits`` (the box's, unscaled ``JointLimits``) leave beside a reference
        planned at ``speed_factor`` of them: ``max(1 - speed_factor - margin, floor)`` of each."""
        f = max(1.0 - float(speed_factor) - margin, floor)
        return Headroom(np.asarray(limits.dq_max) * f, np.asarray(limits.ddq_max) * f,
                        np.asarray(limits.dddq_max) * f)


def box_history(q_d, dq_d, ddq_d, dt: float = DT) -> np.ndarray:
    """The box's last three commands (3, 7), oldest first, from a state's desired position
    and its backward finite differences (velocity rad/s, acceleration rad/s^2). The state's
    float32 rounding shifts all three rows alike (up to 1.2e-7 rad), which leaves the
    differences, and so the velocity and acceleration of ``end_state``, nearly exact."""
    q_d, dq_d, ddq_d = (np.asarray(x, dtype=float) for x in (q_d, dq_d, ddq_d))
    q1 = q_d - dq_d * dt
    q2 = q1 - (dq_d - ddq_d * dt) * dt
    return np.stack([q2, q1, q_d])


def end_state(hist: np.ndarray, dt: float = DT) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Position, velocity and acceleration at the newest row of the quadratic through three
    rows ``hist`` (oldest first) sampled ``dt`` apart."""
    h0, h1, h2 = hist
    return h2.copy(), (3.0 * h2 - 4.0 * h1 + h0) / (2.0 * dt), (h2 - 2.0 * h1 + h0) / dt ** 2


def brake_profile(q: np.ndarray, dq: np.ndarray, ddq: np.ndarray, limits, dt: float = DT) -> np.ndarray:
    """(n, 7) positions, one per cycle, from the state (q rad, dq rad/s, ddq rad/s^2) to rest
    within ``limits`` (``JointLimits``: dq_max, ddq_max, dddq_max) by Ruckig's velocity
    interface; the last row is at rest."""
    from ruckig import ControlInterface, InputParameter, OutputParameter, Result, Ruckig

    otg = Ruckig(7, dt)
    inp, out = InputParameter(7), OutputParameter(7)
    inp.control_interface = ControlInterface.Velocity
    inp.current_position, inp.current_velocity = list(q), list(dq)
    inp.current_acceleration = list(np.clip(ddq, -limits.ddq_max, limits.ddq_max))
    inp.target_velocity, inp.target_acceleration = [0.0] * 7, [0.0] * 7
    inp.max_velocity, inp.max_acceleration = list(limits.dq_max), list(limits.ddq_max)
    inp.max_jerk = list(limits.dddq_max)
    rows: list[list[float]] = []
    res = Result.Working
    while res == Result.Working and len(rows) < 20000:
        res = otg.update(inp, out)
        rows.append(list(out.new_position))
        out.pass_to_input(inp)
    return np.array(rows) if rows else np.asarray(q, dtype=float)[None, :]


class CommandStream:
    """The command for each state of one motion: the reference rows, bridged back smoothly
    after the box has filled missing commands.

    Args:
        reference: (n, 7) joint positions, one per cycle; row 0 is sent first.
        headroom: limits available for the return to the reference (``Headroom.of``).
        dt: cycle, s.
    """

    def __init__(self, reference: np.ndarray, headroom: Headroom, dt: float = DT):
        ref = np.asarray(reference, dtype=float)
        if ref.ndim != 2 or ref.shape[1] != 7 or len(ref) < 1:
            raise ValueError(f"reference must have shape (n>=1, 7), got {ref.shape}")
        self.ref = ref
        self.headroom = headroom
        self.dt = dt
        self.tick0: Optional[int] = None  # the box cycle that executes reference row 0
        self._last: Optional[tuple[int, np.ndarray]] = None  # (state tick answered, command)
        self._err: Optional[tuple[Any, int]] = None  # (ruckig Trajectory, tick where it starts)
        self.rejoins = 0  # how many times the stream re-planned after a gap
        self._otg: Any = None  # ruckig.Ruckig, made on first use

    # ------------------------------------------------------------------ helpers
    def ref_at(self, tick: int) -> np.ndarray:
        """The reference for box cycle ``tick`` (held at its ends)."""
        assert self.tick0 is not None
        return self.ref[min(max(tick - self.tick0, 0), len(self.ref) - 1)]

    def _ref_rows(self, ticks: range) -> np.ndarray:
        return np.stack([self.ref_at(t) for t in ticks])

    def _error_at(self, tick: int) -> Optional[np.ndarray]:
        if self._err is None:
            return None
        traj, start = self._err
        t = (tick - start) * self.dt
        if t >= traj.duration:
            self._err = None
            return None
        return np.asarray(traj.at_time(t)[0], dtype=float)

    def _plan_return(self, tick: int, hist: np.ndarray) -> None:
        """Plan e -> 0 from the error of the box's three commands up to ``tick``."""
        from ruckig import InputParameter, Result, Ruckig, Synchronization, Trajectory

        p, v, a = end_state(hist - self._ref_rows(range(tick - 2, tick + 1)), self.dt)
        if self._otg is None:
            self._otg = Ruckig(7)
        inp = InputParameter(7)
        inp.current_position, inp.current_velocity, inp.current_acceleration = list(p), list(v), list(a)
        inp.target_position, inp.target_velocity, inp.target_acceleration = [0.0] * 7, [0.0] * 7, [0.0] * 7
        inp.max_velocity = list(self.headroom.dq_max)  # Ruckig brings a larger error back within
        inp.max_acceleration = list(self.headroom.ddq_max)
        inp.max_jerk = list(self.headroom.dddq_max)
        inp.synchronization = Synchronization.No  # each joint returns as fast as it can
        traj = Trajectory(7)
        res = self._otg.calculate(inp, traj)
        if res not in (Result.Working, Result.Finished):
            raise RuntimeError(f"Ruckig cannot plan the return to the reference: {res} "
                               f"(error {p.tolist()} rad, {v.tolist()} rad/s, {a.tolist()} rad/s^2)")
        self._err = (traj, tick)
        self.rejoins += 1

    # ------------------------------------------------------------------ the interface
    def retarget(self, reference: np.ndarray, tick: int, hist: np.ndarray) -> None:
        """Follow a new reference whose row 0 is for cycle ``tick + 1``, after the box's three
        commands ``hist`` up to ``tick`` (braking: the new reference starts from them)."""
        ref = np.asarray(reference, dtype=float)
        self.ref = np.vstack([hist, ref])
        self.tick0 = tick - 2
        self._err = None
        self._last = (tick - 1, hist[-1].copy())  # the history is what the box has: no gap

    def command(self, tick: int, q_d, dq_d, ddq_d) -> tuple[np.ndarray, bool]:
        """The command answering the state of box cycle ``tick`` (the box executes it at
        ``tick + 1``), from the state's desired position, velocity and acceleration; and
        whether it is the last one (the reference's last row, with no return in progress)."""
        if self.tick0 is None:  # the first command of the motion: row 0
            self.tick0 = tick + 1
            if float(np.max(np.abs(np.asarray(q_d, dtype=float) - self.ref[0]))) > MATCH_TOL_RAD:
                # the reference starts off the box's desired position (planned from the measured
                # q of an arm that yields to a contact): start at q_d, as the box requires, and
                # return to the reference jerk-limited
                self._plan_return(tick, box_history(q_d, dq_d, ddq_d, self.dt))
        elif not self._box_has_our_command(tick, q_d):
            self._plan_return(tick, box_history(q_d, dq_d, ddq_d, self.dt))
        nxt = tick + 1
        u = self.ref_at(nxt)
        e = self._error_at(nxt)
        if e is not None:
            u = u + e
        self._last = (tick, u)
        return u, (e is None and nxt - self.tick0 >= len(self.ref) - 1)

    def _box_has_our_command(self, tick: int, q_d) -> bool:
        if self._last is None:
            return True
        t_prev, u_prev = self._last
        return t_prev == tick - 1 and float(np.max(np.abs(np.asarray(q_d, dtype=float) - u_prev))) <= MATCH_TOL_RAD
