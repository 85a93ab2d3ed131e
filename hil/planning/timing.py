"""Time-optimal, jerk-limited timing of straight joint-space segments and piecewise paths.

All positions are joint positions in joint space, order J1..J7, in rad; velocities rad/s,
accelerations rad/s^2, jerks rad/s^3, times s.

A segment is the straight joint line ``q(s) = q0 + s (q1 - q0)``, ``s`` in [0, 1]. Timing the
seven joints with multi-DoF Ruckig would not keep the arm on that line (phase
synchronisation silently falls back to time synchronisation for many large moves, see
PANDA_FACTS.md), so only the path parameter ``s`` is timed, by 1-DoF Ruckig, rest to rest.
With ``u = q1 - q0`` a joint's velocity, acceleration and jerk are ``u_i`` times those of
``s``, so the limits of ``s`` are taken per joint as

    v_s = min_i dq_max_i / |u_i|,  a_s = min_i ddq_max_i / |u_i|,  j_s = min_i dddq_max_i / |u_i|

over the joints that move (with the limits scaled by the speed factor), and every joint
stays within its limits while the arm never leaves the line.

Numerically Ruckig is given ``sigma = L s`` with ``L = max_i |u_i|`` (rad) and the limits
``L v_s``, ``L a_s``, ``L j_s``. The rest-to-rest time-optimal profile is equivariant under
this rescaling, so the timing is that of ``s``; the rescaled limits stay of the order of the
joint limits, whereas the limits of ``s`` itself overflow Ruckig for moves of ~1e-15 rad.
"""

from __future__ import annotations

import math
from itertools import chain
from dataclasses import dataclass, field

import numpy as np
from ruckig import InputParameter, Result, Ruckig, RuckigError, Trajectory

from drivers.robot_model import JointLimits
from drivers.trajectory import CYCLE_S, JointTrajectory

__all__ = ["TimedSegment", "time_segment", "time_path_segments", "time_path"]

_N_JOINTS = 7


# ---------------------------------------------------------------------------------------
# input checks

def _check_speed_factor(speed_factor) -> float:
    try:
        f = float(speed_factor)
    except (TypeError, ValueError):
        raise ValueError(f"speed_factor must be a number in (0, 1], got {speed_factor!r}") from None
    if not 0.0 < f <= 1.0:  # also rejects NaN
        raise ValueError(f"speed_factor must be in (0, 1], got {speed_factor!r}")
    return f


def _check_pose(name: str, q, limits: JointLimits) -> np.ndarray:
    """``q`` as a read-only (7,) float array in [q_min, q_max], rad; ValueError otherwise."""
    try:
        a = np.array(q, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be 7 joint positions (rad), got {q!r}") from None
    if a.shape != (_N_JOINTS,):
        raise ValueError(f"{name} must have shape (7,) (J1..J7, rad), got shape {a.shape}: {q!r}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite, got {a.tolist()}")
    bad = np.flatnonzero((a < limits.q_min) | (a > limits.q_max))
    if bad.size:
        i = int(bad[0])
        raise ValueError(
            f"{name} = {a.tolist()} is outside the position limits: J{i + 1} = {float(a[i])!r} rad "
            f"not in [{float(limits.q_min[i])!r}, {float(limits.q_max[i])!r}]")
    a.setflags(write=False)
    return a


def _check_dt(dt) -> float:
    try:
        d = float(dt)
    except (TypeError, ValueError):
        raise ValueError(f"dt must be a positive number of seconds, got {dt!r}") from None
    if not (math.isfinite(d) and d > 0.0):
        raise ValueError(f"dt must be a positive finite number of seconds, got {dt!r}")
    return d


# ---------------------------------------------------------------------------------------
# a timed segment

@dataclass(frozen=True, eq=False)  # array fields: compare by identity
class TimedSegment:
    """A straight joint-space segment from ``q0`` to ``q1`` (J1..J7, rad), timed rest to rest.

    Attributes:
        q0: (7,) start joint positions, rad.
        q1: (7,) end joint positions, rad.
        duration_s: time from rest at ``q0`` to rest at ``q1``, s (0 for a zero-length segment).

    Build it with :func:`time_segment`.
    """

    q0: np.ndarray
    q1: np.ndarray
    duration_s: float
    #: The 1-DoF Ruckig trajectory of sigma = scale * s (None for a zero-length segment).
    _profile: Trajectory | None = field(default=None, repr=False, compare=False)
    #: L = max_i |q1_i - q0_i|, rad (0 for a zero-length segment).
    _scale: float = field(default=0.0, repr=False, compare=False)

    def _times(self, dt: float) -> np.ndarray:
        """Sample times k dt, k = 0..ceil(duration/dt), s (at least two for a real move)."""
        n = math.ceil(self.duration_s / dt)
        if n == 0 and self._scale > 0.0:  # a move too short for Ruckig to give it any time
            n = 1
        return np.arange(n + 1) * dt

    def _path_parameter(self, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """s, ds/dt (1/s) and d2s/dt2 (1/s^2) at the sample times."""
        t = self._times(dt)
        if self._profile is None:
            z = np.zeros(t.size)
            return z, z.copy(), z.copy()
        at = self._profile.at_time
        # Ruckig's Python binding has no vectorised sampling; one at_time call costs ~0.3 us.
        flat = chain.from_iterable(chain.from_iterable(map(at, t.tolist())))  # p, v, a per time
        vals = np.fromiter(flat, dtype=float, count=3 * t.size).reshape(t.size, 3)
        vals /= self._scale
        s, ds, dds = vals[:, 0].copy(), vals[:, 1].copy(), vals[:, 2].copy()
        np.clip(s, 0.0, 1.0, out=s)
        s[0], ds[0], dds[0] = 0.0, 0.0, 0.0
        # the last sample is at t >= duration, where the segment is at rest at q1
        s[-1], ds[-1], dds[-1] = 1.0, 0.0, 0.0
        return s, ds, dds

    def _positions(self, s: np.ndarray) -> np.ndarray:
        u = self.q1 - self.q0
        q = self.q0 + s[:, None] * u
        # stay inside the segment's box despite roundoff (so inside the position limits)
        np.clip(q, np.minimum(self.q0, self.q1), np.maximum(self.q0, self.q1), out=q)
        q[0] = self.q0
        q[-1] = self.q1
        return q

    def sample(self, dt: float = CYCLE_S) -> JointTrajectory:
        """Joint positions (J1..J7, rad) at t = k dt, k = 0..ceil(duration_s / dt).

        Row 0 is exactly ``q0`` and the last row exactly ``q1`` (there the arm is at rest);
        a zero-length segment gives the single row ``q0``. ``dt`` in s, 1 ms by default.
        """
        dt = _check_dt(dt)
        s, _, _ = self._path_parameter(dt)
        q = self._positions(s)
        return JointTrajectory(q, dt, (q.shape[0],))

    def sample_derivatives(self, dt: float = CYCLE_S) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Analytic joint states at the rows of :meth:`sample`.

        Returns:
            (positions rad, velocities rad/s, accelerations rad/s^2), each (N, 7), J1..J7,
            from Ruckig's ``at_time`` on the path parameter times ``q1 - q0``. The first and
            last rows have zero velocity and acceleration.
        """
        dt = _check_dt(dt)
        s, ds, dds = self._path_parameter(dt)
        u = self.q1 - self.q0
        return self._positions(s), ds[:, None] * u, dds[:, None] * u


def _path_limits(u: np.ndarray, limits: JointLimits) -> tuple[float, float, float]:
    """(v_s 1/s, a_s 1/s^2, j_s 1/s^3): the limits of s that keep every moving joint in ``limits``."""
    moving = u != 0.0
    au = np.abs(u[moving])
    out = []
    for name, lim in (("dq_max", limits.dq_max), ("ddq_max", limits.ddq_max), ("dddq_max", limits.dddq_max)):
        lim = np.asarray(lim, dtype=float)
        if lim.shape != (_N_JOINTS,) or not np.all(lim > 0.0) or not np.all(np.isfinite(lim)):
            raise ValueError(f"limits.{name} must be 7 positive finite values, got {lim.tolist()}")
        out.append(float(np.min(lim[moving] / au)))
    return out[0], out[1], out[2]


def time_segment(q0, q1, limits: JointLimits, speed_factor: float = 1.0) -> TimedSegment:
    """Time the straight joint-space segment q0 -> q1 rest to rest, time-optimally.

    Args:
        q0: (7,) start joint positions, J1..J7, rad, within ``limits`` q_min..q_max.
        q1: (7,) end joint positions, J1..J7, rad, within the position limits.
        limits: the arm's joint limits (rad, rad/s, rad/s^2, rad/s^3).
        speed_factor: in (0, 1]; velocity, acceleration and jerk limits are multiplied by it.
    Returns:
        The timed segment: on the line q0 + s (q1 - q0), 0 <= s <= 1, with every joint within
        ``limits.scaled(speed_factor)``; its duration in s (0 when q0 == q1).
    Raises:
        ValueError: naming the argument, for a bad shape, a non-finite value, a position
            outside the limits or a speed factor outside (0, 1].
        RuntimeError: if Ruckig fails to time the segment.
    """
    f = _check_speed_factor(speed_factor)
    a = _check_pose("q0", q0, limits)
    b = _check_pose("q1", q1, limits)
    scaled = limits.scaled(f)
    u = b - a
    scale = float(np.max(np.abs(u)))
    if scale == 0.0:
        return TimedSegment(a, b, 0.0)
    v_s, a_s, j_s = _path_limits(u, scaled)

    inp = InputParameter(1)
    inp.current_position = [0.0]
    inp.current_velocity = [0.0]
    inp.current_acceleration = [0.0]
    inp.target_position = [scale]
    inp.target_velocity = [0.0]
    inp.target_acceleration = [0.0]
    inp.max_velocity = [scale * v_s]
    inp.max_acceleration = [scale * a_s]
    inp.max_jerk = [scale * j_s]
    traj = Trajectory(1)
    try:
        result = Ruckig(1).calculate(inp, traj)
    except RuckigError as e:
        raise RuntimeError(f"Ruckig could not time the segment {a.tolist()} -> {b.tolist()}: {e}") from e
    if result not in (Result.Working, Result.Finished):
        raise RuntimeError(f"Ruckig could not time the segment {a.tolist()} -> {b.tolist()}: {result}")
    return TimedSegment(a, b, float(traj.duration), traj, scale)


# ---------------------------------------------------------------------------------------
# piecewise paths

def _check_waypoints(waypoints, limits: JointLimits) -> np.ndarray:
    try:
        w = np.array(waypoints, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"waypoints must be an (M>=2, 7) array of joint positions (rad), got {waypoints!r}") from None
    if w.ndim != 2 or w.shape[1] != _N_JOINTS or w.shape[0] < 2:
        raise ValueError(f"waypoints must have shape (M>=2, 7) (J1..J7, rad), got shape {w.shape}")
    for k in range(w.shape[0]):
        _check_pose(f"waypoints[{k}]", w[k], limits)
    return w


def time_path_segments(waypoints, limits: JointLimits, speed_factor: float = 1.0) -> list[TimedSegment]:
    """Time each straight piece waypoints[k] -> waypoints[k+1] rest to rest.

    Args:
        waypoints: (M>=2, 7) joint positions, J1..J7, rad, each within the position limits.
        limits: the arm's joint limits.
        speed_factor: in (0, 1], as for :func:`time_segment`.
    Returns:
        M - 1 timed segments; the arm stops at every waypoint.
    """
    f = _check_speed_factor(speed_factor)
    w = _check_waypoints(waypoints, limits)
    return [time_segment(w[k], w[k + 1], limits, f) for k in range(w.shape[0] - 1)]


def time_path(waypoints, limits: JointLimits, speed_factor: float = 1.0, dt: float = CYCLE_S) -> JointTrajectory:
    """Sample a piecewise-straight joint path, each piece timed rest to rest, every ``dt`` s.

    Args:
        waypoints: (M>=2, 7) joint positions, J1..J7, rad.
        limits: the arm's joint limits.
        speed_factor: in (0, 1], as for :func:`time_segment`.
        dt: sample period, s (the box's 1 ms by default).
    Returns:
        The joined samples of the pieces (:meth:`TimedSegment.sample`, each via point once);
        ``piece_ends[k]`` is the exclusive end index of piece k, so row ``piece_ends[k] - 1``
        is exactly ``waypoints[k + 1]`` (a zero-length piece repeats the previous end).
    """
    dt = _check_dt(dt)
    segments = time_path_segments(waypoints, limits, speed_factor)
    # JointTrajectory.concatenate cannot take a one-row part (a zero-length piece) after the
    # first, so such a piece is recorded as a repeated end of its neighbour instead.
    parts: list[JointTrajectory] = []
    leading = 0  # zero-length pieces before the first real one
    for seg in segments:
        part = seg.sample(dt)
        if part.n_cycles == 1:
            if parts:
                prev = parts[-1]
                parts[-1] = JointTrajectory(prev.positions, dt, prev.piece_ends + (prev.n_cycles,))
            else:
                leading += 1
            continue
        if not parts and leading:
            part = JointTrajectory(part.positions, dt, (1,) * leading + part.piece_ends)
        parts.append(part)
    if not parts:  # every piece has zero length
        return JointTrajectory(segments[0].q0[None, :], dt, (1,) * len(segments))
    return JointTrajectory.concatenate(parts)
