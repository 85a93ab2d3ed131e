"""Tests of hil.planning.timing: straight joint-space segments timed rest to rest by 1-DoF Ruckig.

Units: rad, rad/s, rad/s^2, rad/s^3, s; joint space J1..J7 of the Panda.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from ruckig import InputParameter, Ruckig, Trajectory

from drivers.robot_model import limits_for
from drivers.trajectory import CYCLE_S, JointTrajectory
from hil.planning.timing import TimedSegment, time_path, time_path_segments, time_segment

LIM = limits_for("panda")
DT = CYCLE_S
SPEED_FACTORS = (1.0, 0.5, 0.25, 0.1)

#: Straight-line tolerance, rad: positions are q0 + s u in double precision (|q| < 4 rad,
#: error ~1e-15); 1e-9 rad would still be far below the arm's repeatability (1e-4 m).
LINE_TOL_RAD = 1e-9
#: Relative tolerance on the finite-difference limits: a backward difference of order k of
#: the samples is the mean of the k-th derivative against a non-negative kernel of unit
#: weight (a B-spline), so it cannot exceed the bound of that derivative except by roundoff.
FD_REL_TOL = 1e-6
#: Relative tolerance on Ruckig's durations (it solves the phases to ~1e-12 s).
DURATION_REL_TOL = 1e-9


def _random_segments(seed: int, n: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """n (q0, q1) pairs within the Panda position limits: large, small and single-joint moves."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        q0 = rng.uniform(LIM.q_min, LIM.q_max)
        if k % 5 == 3:  # a small move, a few ms long
            q1 = np.clip(q0 + rng.uniform(-1e-3, 1e-3, 7), LIM.q_min, LIM.q_max)
        elif k % 5 == 4:  # a single joint moves
            q1 = q0.copy()
            j = rng.integers(7)
            q1[j] = rng.uniform(LIM.q_min[j], LIM.q_max[j])
        else:
            q1 = rng.uniform(LIM.q_min, LIM.q_max)
        out.append((q0, q1))
    return out


def _padded_fd(q: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Backward finite differences as the box computes them, from rest to rest.

    Two copies of the first row are put before and two of the last row after the samples (the
    arm rests there), then velocity, acceleration and jerk are the 1st, 2nd, 3rd backward
    differences over dt, dt^2, dt^3.
    """
    p = np.vstack([q[:1], q[:1], q, q[-1:], q[-1:]])
    v = np.diff(p, 1, axis=0) / dt
    a = np.diff(p, 2, axis=0) / dt**2
    j = np.diff(p, 3, axis=0) / dt**3
    return v, a, j


def _line_deviation(q: np.ndarray, q0: np.ndarray, q1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(s, deviation rad) of each row: s of its projection on the line, deviation (max-norm)."""
    u = q1 - q0
    s = (q - q0) @ u / (u @ u)
    dev = np.max(np.abs(q - (q0 + s[:, None] * u)), axis=1)
    return s, dev


def _one_dof_duration(distance: float, v: float, a: float, j: float) -> float:
    """Independent check: Ruckig's time-optimal rest-to-rest duration for one joint, s."""
    inp = InputParameter(1)
    inp.current_position, inp.target_position = [0.0], [distance]
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = [v], [a], [j]
    tr = Trajectory(1)
    Ruckig(1).calculate(inp, tr)
    return tr.duration


# ---------------------------------------------------------------------------------------
# segments

@pytest.mark.parametrize("speed_factor", SPEED_FACTORS)
def test_random_segments_stay_on_line_and_within_limits(speed_factor):
    lim = LIM.scaled(speed_factor)
    for q0, q1 in _random_segments(seed=1234, n=50):
        seg = time_segment(q0, q1, LIM, speed_factor)
        traj = seg.sample(DT)
        q = traj.positions
        assert traj.dt == DT
        assert q.shape == (math.ceil(seg.duration_s / DT) + 1, 7)
        assert np.array_equal(q[0], q0) and np.array_equal(q[-1], q1)

        # on the straight line, between the ends, never going back (rest-to-rest, no overshoot)
        s, dev = _line_deviation(q, q0, q1)
        assert dev.max() < LINE_TOL_RAD
        assert s.min() >= -1e-12 and s.max() <= 1 + 1e-12
        assert np.all(np.diff(s) >= -1e-12)
        assert np.all(q >= LIM.q_min) and np.all(q <= LIM.q_max)

        # what the box sees: backward differences from rest to rest within the scaled limits
        v, a, j = _padded_fd(q, DT)
        assert np.all(np.abs(v) <= lim.dq_max * (1 + FD_REL_TOL))
        assert np.all(np.abs(a) <= lim.ddq_max * (1 + FD_REL_TOL))
        assert np.all(np.abs(j) <= lim.dddq_max * (1 + FD_REL_TOL))

        # rest at both ends. The padded first/last FD velocities are exactly zero (the first
        # and last rows are exactly q0, q1). The first and last real steps move at most
        # J dt^3 / 6 (|jerk| <= J from rest), so their FD velocity is below J dt^2 / 6.
        assert np.all(v[:2] == 0.0) and np.all(v[-2:] == 0.0)
        rest_v = lim.dddq_max * DT**2 / 6 * (1 + FD_REL_TOL)
        assert np.all(np.abs(v[2]) <= rest_v)
        assert np.all(np.abs(v[-3]) <= rest_v)

        # analytic start and end states are rest; analytic limits hold too
        p, dq, ddq = seg.sample_derivatives(DT)
        assert np.array_equal(p, q)
        for row in (0, -1):
            assert np.all(dq[row] == 0.0) and np.all(ddq[row] == 0.0)
        assert np.all(np.abs(dq) <= lim.dq_max * (1 + FD_REL_TOL))
        assert np.all(np.abs(ddq) <= lim.ddq_max * (1 + FD_REL_TOL))


def test_analytic_derivatives_match_positions():
    """Central differences of the positions agree with the analytic velocity and acceleration
    to the truncation error of a jerk-bounded motion: |dv| <= J dt^2 / 6, |da| <= J dt / 3."""
    lim = LIM.scaled(0.5)
    for q0, q1 in _random_segments(seed=7, n=10):
        q, dq, ddq = time_segment(q0, q1, LIM, 0.5).sample_derivatives(DT)
        if q.shape[0] < 3:
            continue
        v_c = (q[2:] - q[:-2]) / (2 * DT)
        a_c = (q[2:] - 2 * q[1:-1] + q[:-2]) / DT**2
        assert np.all(np.abs(v_c - dq[1:-1]) <= lim.dddq_max * DT**2 / 6 + 1e-9)
        assert np.all(np.abs(a_c - ddq[1:-1]) <= lim.dddq_max * DT / 3 + 1e-6)


def test_binding_joint_is_used_to_its_limit():
    """Time-optimal: some joint reaches its velocity limit on a long move (within 1e-9)."""
    q0, q1 = LIM.q_min + 0.1, LIM.q_max - 0.1
    for f in SPEED_FACTORS:
        _, dq, _ = time_segment(q0, q1, LIM, f).sample_derivatives(DT)
        ratio = np.abs(dq).max(axis=0) / (LIM.dq_max * f)
        assert ratio.max() == pytest.approx(1.0, rel=1e-9)


def test_single_joint_move_equals_one_dof_optimum():
    """With one joint moving, the segment is that joint's own 1-DoF time-optimal profile."""
    q0 = np.clip(np.zeros(7), LIM.q_min, LIM.q_max)
    q0[3], q0[5] = -1.5, 1.5
    for j, d in ((0, 2.0), (1, -1.0), (4, 0.01), (6, 0.3)):
        q1 = q0.copy()
        q1[j] += d
        for f in (1.0, 0.3):
            t = time_segment(q0, q1, LIM, f).duration_s
            t_ref = _one_dof_duration(abs(d), LIM.dq_max[j] * f, LIM.ddq_max[j] * f, LIM.dddq_max[j] * f)
            assert t == pytest.approx(t_ref, rel=DURATION_REL_TOL)


def test_line_is_no_faster_than_its_slowest_joint():
    """A straight line cannot beat the slowest joint moving alone with its own limits."""
    for q0, q1 in _random_segments(seed=99, n=20):
        seg = time_segment(q0, q1, LIM)
        u = np.abs(q1 - q0)
        t_joint = max(_one_dof_duration(u[i], LIM.dq_max[i], LIM.ddq_max[i], LIM.dddq_max[i])
                      for i in range(7) if u[i] > 0)
        assert seg.duration_s >= t_joint * (1 - DURATION_REL_TOL)


def test_lower_speed_factor_takes_longer_and_scales_sensibly():
    """With v, a, j all scaled by f <= 1, time-scaling arguments bound the optimum:
    T(1) / f^(1/3) <= T(f) <= T(1) / f (the first slowing a profile for f by t -> t f^(1/3)
    keeps it within the unscaled limits, the second slowing the f = 1 profile by t -> t / f
    keeps it within the scaled ones). A long move is velocity-bound, so T(f) -> T(1) / f."""
    for q0, q1 in _random_segments(seed=5, n=15) + [(LIM.q_min + 0.1, LIM.q_max - 0.1)]:
        t1 = time_segment(q0, q1, LIM, 1.0).duration_s
        t_quarter = time_segment(q0, q1, LIM, 0.25).duration_s
        assert t_quarter > t1
        assert t1 / 0.25 ** (1 / 3) * (1 - DURATION_REL_TOL) <= t_quarter <= t1 / 0.25 * (1 + DURATION_REL_TOL)
        durations = [time_segment(q0, q1, LIM, f).duration_s for f in (1.0, 0.8, 0.5, 0.25, 0.1)]
        assert all(b > a for a, b in zip(durations, durations[1:]))
    # the full-range move cruises most of the time: T(0.25) within 10 % of 4 T(1)
    t1 = time_segment(LIM.q_min + 0.1, LIM.q_max - 0.1, LIM, 1.0).duration_s
    t_quarter = time_segment(LIM.q_min + 0.1, LIM.q_max - 0.1, LIM, 0.25).duration_s
    assert t_quarter / t1 == pytest.approx(4.0, rel=0.1)


def test_large_multi_joint_move_stays_on_line():
    """The move where multi-DoF phase synchronisation fails most: every joint near end to end."""
    q0, q1 = LIM.q_min + 0.1, LIM.q_max - 0.1
    for f in (1.0, 0.25):
        seg = time_segment(q0, q1, LIM, f)
        q = seg.sample(DT).positions
        s, dev = _line_deviation(q, q0, q1)
        assert dev.max() < LINE_TOL_RAD
        assert np.all(np.diff(s) >= -1e-12)
        v, a, j = _padded_fd(q, DT)
        lim = LIM.scaled(f)
        assert np.all(np.abs(v) <= lim.dq_max * (1 + FD_REL_TOL))
        assert np.all(np.abs(a) <= lim.ddq_max * (1 + FD_REL_TOL))
        assert np.all(np.abs(j) <= lim.dddq_max * (1 + FD_REL_TOL))
    # and the reverse move takes the same time (the limits are symmetric)
    assert time_segment(q1, q0, LIM).duration_s == pytest.approx(time_segment(q0, q1, LIM).duration_s,
                                                                   rel=DURATION_REL_TOL)


def test_zero_and_tiny_segments():
    q0 = np.clip(np.zeros(7), LIM.q_min, LIM.q_max)
    seg = time_segment(q0, q0, LIM)
    assert isinstance(seg, TimedSegment)
    assert seg.duration_s == 0.0
    traj = seg.sample(DT)
    assert traj.n_cycles == 1 and np.array_equal(traj.positions[0], q0)
    p, dq, ddq = seg.sample_derivatives(DT)
    assert p.shape == dq.shape == ddq.shape == (1, 7) and not dq.any() and not ddq.any()

    # moves far too small for the raw path-parameter limits (1e-15 rad) still time cleanly
    for d in (1e-15, 1e-12, 1e-6):
        q1 = q0.copy()
        q1[2] += d
        seg = time_segment(q0, q1, LIM)
        assert 0.0 <= seg.duration_s < 0.01
        q = seg.sample(DT).positions
        assert q.shape[0] >= 2
        assert np.array_equal(q[0], q0) and np.array_equal(q[-1], q1)


def test_sample_period_other_than_1ms():
    q0, q1 = LIM.q_min + 0.5, LIM.q_max - 0.5
    seg = time_segment(q0, q1, LIM, 0.5)
    traj = seg.sample(4e-3)
    assert traj.dt == 4e-3
    assert traj.n_cycles == math.ceil(seg.duration_s / 4e-3) + 1
    assert traj.duration_s >= seg.duration_s > traj.duration_s - 4e-3


# ---------------------------------------------------------------------------------------
# paths

def test_three_piece_path():
    w = np.array([LIM.q_min + 0.2, LIM.q_max - 0.3, (LIM.q_min + LIM.q_max) / 2, LIM.q_min + 0.4])
    f = 0.5
    segs = time_path_segments(w, LIM, f)
    traj = time_path(w, LIM, f)
    assert len(segs) == 3
    n = [math.ceil(s.duration_s / DT) for s in segs]  # cycles of each piece
    assert traj.piece_ends == (1 + n[0], 1 + n[0] + n[1], 1 + n[0] + n[1] + n[2])
    assert traj.n_cycles == traj.piece_ends[-1]
    assert np.array_equal(traj.positions[0], w[0])
    for k, end in enumerate(traj.piece_ends):
        assert np.array_equal(traj.positions[end - 1], w[k + 1])
    # the path is exactly its sampled pieces joined at the via points
    assert np.array_equal(traj.positions, JointTrajectory.concatenate([s.sample(DT) for s in segs]).positions)

    # each piece on its own line, and the whole path within the scaled limits
    starts = (0,) + tuple(e - 1 for e in traj.piece_ends[:-1])
    for k, (a, b) in enumerate(zip(starts, traj.piece_ends)):
        _, dev = _line_deviation(traj.positions[a:b], w[k], w[k + 1])
        assert dev.max() < LINE_TOL_RAD
    lim = LIM.scaled(f)
    v, acc, j = _padded_fd(traj.positions, DT)
    assert np.all(np.abs(v) <= lim.dq_max * (1 + FD_REL_TOL))
    assert np.all(np.abs(acc) <= lim.ddq_max * (1 + FD_REL_TOL))
    assert np.all(np.abs(j) <= lim.dddq_max * (1 + FD_REL_TOL))

    # at rest at every via point: analytically zero velocity and acceleration, and the FD
    # velocities of the steps into and out of it within J dt^2 / 6 (the most a jerk-bounded
    # motion moves in one cycle from rest), i.e. ~1e-3 rad/s at f = 0.5 against 1-2.6 rad/s.
    v_box = traj.velocities()
    rest_v = lim.dddq_max * DT**2 / 6 * (1 + FD_REL_TOL)
    for end in traj.piece_ends[:-1]:
        assert np.all(np.abs(v_box[end - 1]) <= rest_v)  # step into the via point
        assert np.all(np.abs(v_box[end]) <= rest_v)      # step out of it
    for s in segs:
        _, dq, ddq = s.sample_derivatives(DT)
        assert not dq[0].any() and not dq[-1].any() and not ddq[0].any() and not ddq[-1].any()


def test_path_with_repeated_waypoints():
    """A repeated waypoint is a zero-length piece: it adds no cycle and repeats an end."""
    q = (LIM.q_min + LIM.q_max) / 2
    w = np.array([q, q, q + 0.1, q + 0.1, q + 0.1, q])
    segs = time_path_segments(w, LIM)
    n = [math.ceil(s.duration_s / DT) for s in segs]
    assert n[0] == n[2] == n[3] == 0
    traj = time_path(w, LIM)
    assert traj.piece_ends == (1, 1 + n[1], 1 + n[1], 1 + n[1], 1 + n[1] + n[4])
    for k, end in enumerate(traj.piece_ends):
        assert np.array_equal(traj.positions[end - 1], w[k + 1])
    assert traj.n_cycles == traj.piece_ends[-1]
    # the same as the path without the repeats
    assert np.array_equal(traj.positions, time_path(w[[0, 2, 5]], LIM).positions)
    # all pieces of zero length: a single row at rest
    still = time_path([q, q, q], LIM)
    assert still.n_cycles == 1 and still.piece_ends == (1, 1)


def test_sixty_second_path_is_fast(capsys):
    """Compute and sample a ~60 s path; print the time (not asserted beyond a loose bound)."""
    rng = np.random.default_rng(60)
    w = rng.uniform(LIM.q_min, LIM.q_max, size=(5, 7))  # 4 pieces, ~62 s at f = 0.1
    f = 0.1
    t0 = time.perf_counter()
    segs = time_path_segments(w, LIM, f)
    t1 = time.perf_counter()
    traj = JointTrajectory.concatenate([s.sample(DT) for s in segs])
    t2 = time.perf_counter()
    traj2 = time_path(w, LIM, f)
    t3 = time.perf_counter()
    assert np.array_equal(traj.positions, traj2.positions)
    assert 55.0 < traj.duration_s < 70.0
    with capsys.disabled():
        print(f"\n[timing] {traj.duration_s:.1f} s path, {len(segs)} pieces, {traj.n_cycles} cycles: "
              f"Ruckig timing {1e3 * (t1 - t0):.2f} ms, sampling {1e3 * (t2 - t1):.1f} ms, "
              f"time_path total {1e3 * (t3 - t2):.1f} ms")
    assert t3 - t2 < 5.0  # a loose guard against a pathological slowdown, not a benchmark


# ---------------------------------------------------------------------------------------
# invalid inputs

GOOD = (LIM.q_min + LIM.q_max) / 2  # mid-range, so GOOD + 0.01 is valid too


@pytest.mark.parametrize("bad, pattern", [
    (np.zeros(6), r"q0 must have shape \(7,\).*\(6,\)"),
    (np.zeros((7, 1)), r"q0 must have shape \(7,\).*\(7, 1\)"),
    ("abc", r"q0 must"),
    (np.r_[GOOD[:6], np.nan], r"q0 must be finite.*nan"),
    (np.r_[np.inf, GOOD[1:]], r"q0 must be finite.*inf"),
    (np.r_[GOOD[:3], 0.1, GOOD[4:]], r"q0 = .* outside the position limits: J4 = 0\.1 rad"),
])
def test_bad_q0(bad, pattern):
    with pytest.raises(ValueError, match=pattern):
        time_segment(bad, GOOD, LIM)


def test_bad_q1():
    with pytest.raises(ValueError, match=r"q1 = .* outside the position limits: J1 = 3\.0 rad"):
        time_segment(GOOD, np.r_[3.0, GOOD[1:]], LIM)
    with pytest.raises(ValueError, match=r"q1 must have shape \(7,\)"):
        time_segment(GOOD, [0.0] * 8, LIM)


@pytest.mark.parametrize("f", [0.0, -0.5, 1.5, float("nan"), float("inf")])
def test_bad_speed_factor(f):
    with pytest.raises(ValueError, match=rf"speed_factor must be in \(0, 1\], got {f}"):
        time_segment(GOOD, GOOD + 0.01, LIM, f)
    with pytest.raises(ValueError, match=r"speed_factor"):
        time_path([GOOD, GOOD + 0.01], LIM, f)


def test_bad_waypoints():
    with pytest.raises(ValueError, match=r"waypoints must have shape \(M>=2, 7\).*\(1, 7\)"):
        time_path([GOOD], LIM)
    with pytest.raises(ValueError, match=r"waypoints must have shape.*\(3, 6\)"):
        time_path(np.zeros((3, 6)), LIM)
    with pytest.raises(ValueError, match=r"waypoints\[2\] = .* outside the position limits: J2"):
        time_path([GOOD, GOOD + 0.01, np.r_[GOOD[0], 2.0, GOOD[2:]]], LIM)
    with pytest.raises(ValueError, match=r"waypoints\[1\] must be finite"):
        time_path_segments([GOOD, np.full(7, np.nan)], LIM)


@pytest.mark.parametrize("dt", [0.0, -1e-3, float("nan")])
def test_bad_dt(dt):
    seg = time_segment(GOOD, GOOD + 0.01, LIM)
    with pytest.raises(ValueError, match=r"dt must be"):
        seg.sample(dt)
    with pytest.raises(ValueError, match=r"dt must be"):
        seg.sample_derivatives(dt)
