"""Closed-form Panda IK with q7 given (hil.planning.analytic_ik): completeness, soundness, unreachable
targets, shapes. Poses are flange (link8) poses in the base frame (link0), m and rad; the
reference forward kinematics is drivers.robot_model.forward_kinematics (frame 8)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from drivers.robot_model import forward_kinematics, limits_for
from hil.planning import analytic_ik as aik

LIM = limits_for("panda")
POS_TOL_M = 1e-9
ROT_TOL_RAD = 1e-9


def random_configurations(count: int, seed: int) -> np.ndarray:
    """(count, 7) joint positions uniform within the official limits, rad."""
    return np.random.default_rng(seed).uniform(LIM.q_min, LIM.q_max, size=(count, 7))


def flange_poses(q: np.ndarray) -> np.ndarray:
    """(N, 4, 4) flange poses of q (N, 7) by the reference forward kinematics."""
    return forward_kinematics(q)[:, 8]


def reference_errors(q: np.ndarray, targets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Position (m) and rotation (rad) errors of the reference FK of q (K, 7) against
    targets (K, 4, 4); the rotation error is the angle of R_fk^T R_target, as
    atan2(|axis part|, cos part), accurate at small and large angles."""
    t = flange_poses(q)
    dp = np.linalg.norm(t[:, :3, 3] - targets[:, :3, 3], axis=1)
    rel = np.einsum("kji,kjl->kil", t[:, :3, :3], targets[:, :3, :3])
    skew = np.stack([rel[:, 2, 1] - rel[:, 1, 2], rel[:, 0, 2] - rel[:, 2, 0], rel[:, 1, 0] - rel[:, 0, 1]], axis=1)
    angle = np.arctan2(0.5 * np.linalg.norm(skew, axis=1), 0.5 * (np.trace(rel, axis1=1, axis2=2) - 1.0))
    return dp, angle


def best_match(q_sol: np.ndarray, ok: np.ndarray, q_ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For solutions q_sol (N, B, 7) with ok (N, B) and references q_ref (N, 7): the largest
    joint difference (rad, no wrapping) of the closest valid branch, and that branch (N,)."""
    diff = np.abs(q_sol - q_ref[:, None, :]).max(axis=2)
    diff = np.where(ok, diff, np.inf)
    branch = np.argmin(diff, axis=1)
    return diff[np.arange(len(q_ref)), branch], branch


def test_complete_every_random_configuration_is_found():
    """Completeness: 2000 configurations uniform within the official limits (seed 12) ->
    reference FK -> ik_flange(T, q7 = q[6]); one branch equals the original configuration
    within 1e-6 rad in every joint (compared without wrapping, so the angle window matters
    too) and is reported within the limits. No configuration is excluded: the singular set
    (sin q2 = 0 exactly, the stretched elbow q4 = Q4_STRETCHED exactly) has measure zero and
    is tested separately below (test_shoulder_singularity_q2_zero, test_stretched_elbow)."""
    q = random_configurations(2000, seed=12)
    t = flange_poses(q)
    worst = np.empty(len(q))
    branch = np.empty(len(q), dtype=int)
    in_limits = np.empty(len(q), dtype=bool)
    for i in range(len(q)):
        q_sol, ok = aik.ik_flange(t[i], q[i, 6])
        assert q_sol.shape == (1, 1, aik.BRANCHES, 7) and ok.shape == (1, 1, aik.BRANCHES)
        d, b = best_match(q_sol[0], ok[0], q[i:i + 1])
        worst[i], branch[i] = d[0], b[0]
        in_limits[i] = bool(aik.within_limits(q_sol[0, 0, b[0]]))
    missed = np.flatnonzero(worst > 1e-6)
    assert missed.size == 0, (f"{missed.size} of {len(q)} configurations not found, e.g. "
                              f"q = {q[missed[:3]].tolist()}, best differences {worst[missed[:3]].tolist()} rad")
    assert in_limits.all(), f"{np.count_nonzero(~in_limits)} found solutions reported outside the limits"
    # the solutions are accurate far beyond the 1e-6 rad asked for
    assert np.max(worst) < 1e-8, np.max(worst)
    # every branch family is needed: both elbow branches (4 * elbow + ...), both wrist and
    # both shoulder branches each recover some configurations
    counts = np.bincount(branch, minlength=aik.BRANCHES)
    assert counts.reshape(2, 2, 2).sum(axis=(1, 2)).min() > 100, counts
    assert counts.reshape(2, 2, 2).sum(axis=(0, 2)).min() > 500, counts
    assert counts.reshape(2, 2, 2).sum(axis=(0, 1)).min() > 500, counts


def test_two_elbow_branches_exist_within_the_limits():
    """Near the stretched arm q4 has two values in its range: q4 = Q4_STRETCHED -+ 0.2 rad
    give the same |S - W|. Poses reached with the "-" value always come back with it; for
    some of them (where the wrist equation has a root for the other q4 too) the "+" value
    also solves the same pose and q7, both configurations within the limits."""
    q = random_configurations(50, seed=3)
    q[:, 3] = aik.Q4_STRETCHED - 0.2
    q_sol, ok = aik.ik_flange_pairs(flange_poses(q), q[:, 6])
    inside = ok & aik.within_limits(q_sol)
    q4 = q_sol[..., 3]
    minus = (np.abs(q4 - (aik.Q4_STRETCHED - 0.2)) < 1e-9) & inside
    plus = (np.abs(q4 - (aik.Q4_STRETCHED + 0.2)) < 1e-9) & inside
    assert minus.any(axis=1).all()
    both = minus.any(axis=1) & plus.any(axis=1)
    assert both.sum() >= 3, both.sum()
    assert not plus[:, :4].any()   # the "+" q4 is elbow branch 1: b = 4..7


def _assert_sound(q_sol: np.ndarray, ok: np.ndarray, targets: np.ndarray) -> int:
    """Every ok solution of q_sol (..., B, 7) reproduces its target (..., 4, 4) (broadcast
    over the branch axis); NaN exactly where not ok. Returns the number of solutions."""
    assert np.array_equal(np.isnan(q_sol).any(axis=-1), ~ok)
    assert np.all(np.isnan(q_sol[~ok]))
    tgt = np.broadcast_to(targets[..., None, :, :], ok.shape + (4, 4))[ok]
    dp, dr = reference_errors(q_sol[ok], tgt)
    assert dp.size == 0 or dp.max() <= POS_TOL_M, dp.max()
    assert dr.size == 0 or dr.max() <= ROT_TOL_RAD, dr.max()
    return int(ok.sum())


def test_sound_on_random_poses():
    """Soundness: random flange poses (uniform rotations, positions uniform in a 0.9 m cube
    around the shoulder, most of them reachable for some q7) over a 15-value q7 grid: every
    ok solution reproduces the pose by the reference FK (1e-9 m, 1e-9 rad)."""
    rng = np.random.default_rng(7)
    n = 400
    t = np.tile(np.eye(4), (n, 1, 1))
    t[:, :3, :3] = Rotation.random(n, random_state=rng).as_matrix()
    t[:, :3, 3] = np.array([0.0, 0.0, 0.333]) + rng.uniform(-0.9, 0.9, size=(n, 3))
    q_sol, ok = aik.ik_flange(t, aik.q7_grid(math.radians(24.0)))
    assert ok.shape == (n, 15, aik.BRANCHES)
    found = _assert_sound(q_sol, ok, np.broadcast_to(t[:, None], (n, 15, 4, 4)))
    assert found > 5000, found                       # the check is not vacuous
    assert 0 < np.count_nonzero(ok.any(axis=(1, 2))) < n   # some poses reachable, some not


def test_sound_for_other_q7_values():
    """Soundness: targets of random configurations, solved with q7 on a grid that does not
    contain the original q7: the solutions have the grid's q7 and the target's flange pose."""
    q = random_configurations(300, seed=21)
    t = flange_poses(q)
    grid = aik.q7_grid(math.radians(10.0))
    q_sol, ok = aik.ik_flange(t, grid)
    assert np.min(np.abs(q[:, 6, None] - grid[None])) > 1e-6
    found = _assert_sound(q_sol, ok, np.broadcast_to(t[:, None], ok.shape[:2] + (4, 4)))
    assert found > 0.2 * ok.size, found
    assert np.array_equal(q_sol[..., 6][ok], np.broadcast_to(grid[None, :, None], ok.shape)[ok])
    # every target has solutions at q7 values other than its own
    assert ok.any(axis=(1, 2)).all()


def test_shoulder_singularity_q2_zero():
    """q2 = 0 exactly: q1 and q3 form a one-parameter family (only q1 + q3 is defined). The
    solutions returned are exact members: they reproduce the pose, have q2 = 0 and
    q1 + q3 equal to the original's (mod 2 pi), the other joints equal."""
    q = random_configurations(200, seed=5)
    q[:, 1] = 0.0
    t = flange_poses(q)
    q_sol, ok = aik.ik_flange_pairs(t, q[:, 6])
    _assert_sound(q_sol, ok, t)
    assert ok.any(axis=1).all()
    qs = np.where(ok[..., None], q_sol, np.nan)
    s_err = np.abs(np.angle(np.exp(1j * (qs[..., 0] + qs[..., 2] - (q[:, 0] + q[:, 2])[:, None]))))
    rest = np.abs(qs[..., 3:] - q[:, None, 3:]).max(axis=-1)
    member = (np.abs(qs[..., 1]) < 1e-9) & (s_err < 1e-6) & (rest < 1e-6)
    assert member.any(axis=1).all()


def test_stretched_elbow_and_wrist_configurations():
    """Degenerate but regular configurations: the stretched elbow (q4 = Q4_STRETCHED, the
    two q4 branches merge: only about sqrt(eps) accuracy in q4 is possible there) and the
    wrist at q6 = 0 / pi (joints 5 and 7 aligned). All solutions are sound; q6 = 0 / pi is
    no singularity here (found to 1e-9 rad); the stretched elbow is found to 1e-4 rad."""
    base = random_configurations(200, seed=8)
    for joint, value, tol in ((5, 0.0, 1e-9), (5, math.pi, 1e-9), (3, aik.Q4_STRETCHED, 1e-4)):
        q = base.copy()
        q[:, joint] = value
        t = flange_poses(q)
        q_sol, ok = aik.ik_flange_pairs(t, q[:, 6])
        _assert_sound(q_sol, ok, t)
        worst, _ = best_match(q_sol, ok, q)
        assert worst.max() < tol, (joint, value, worst.max())


def test_unreachable_pose_has_no_solution():
    """A flange 2 m from the base, and one just past the arm's reach along +x at shoulder
    height: no branch, whatever q7."""
    grid = aik.q7_grid(math.radians(3.0))
    far = np.eye(4)
    far[:3, 3] = (2.0, 0.0, 0.5)
    edge = np.eye(4)
    edge[:3, :3] = Rotation.from_euler("y", 90, degrees=True).as_matrix()  # flange z along +x
    edge[:3, 3] = (0.316 + math.hypot(0.0825, 0.384) + math.hypot(0.088, 0.107) + 0.01, 0.0, 0.333)
    q_sol, ok = aik.ik_flange(np.stack([far, edge]), grid)
    assert ok.shape == (2, len(grid), aik.BRANCHES)
    assert not ok.any()
    assert np.isnan(q_sol).all()
    # 15 cm closer the same orientation is reachable, for some q7
    edge[0, 3] -= 0.15
    assert aik.ik_flange(edge, grid)[1].any()


def test_shapes_and_batch_agree_with_single_calls():
    q = random_configurations(6, seed=9)
    t = flange_poses(q)
    grid = np.array([-2.0, -0.5, 0.3, 1.7])
    q_all, ok_all = aik.ik_flange(t, grid)
    assert q_all.shape == (6, 4, aik.BRANCHES, 7) and ok_all.shape == (6, 4, aik.BRANCHES)
    assert ok_all.dtype == bool
    for i in range(6):
        for j, q7 in enumerate(grid):
            q1, ok1 = aik.ik_flange(t[i], q7)
            assert q1.shape == (1, 1, aik.BRANCHES, 7)
            np.testing.assert_array_equal(ok1[0, 0], ok_all[i, j])
            np.testing.assert_allclose(q1[0, 0], q_all[i, j], rtol=0, atol=1e-12)
    # scalar q7 against a one-element array, paired calls against the grid's diagonal
    qa, oka = aik.ik_flange(t, 0.3)
    qb, okb = aik.ik_flange(t, np.array([0.3]))
    np.testing.assert_array_equal(qa, qb)
    np.testing.assert_array_equal(oka, okb)
    qp, okp = aik.ik_flange_pairs(t[:4], grid)
    assert qp.shape == (4, aik.BRANCHES, 7)
    np.testing.assert_array_equal(okp, ok_all[np.arange(4), np.arange(4)])
    np.testing.assert_allclose(qp, q_all[np.arange(4), np.arange(4)], rtol=0, atol=1e-12)
    # a batch longer than one internal block gives the same as its parts
    many = np.repeat(t, 700, axis=0)
    qm, okm = aik.ik_flange_pairs(many, np.full(len(many), 0.3))
    np.testing.assert_array_equal(okm, np.repeat(oka[:, 0], 700, axis=0))
    np.testing.assert_allclose(qm, np.repeat(qa[:, 0], 700, axis=0), rtol=0, atol=1e-12)
    with pytest.raises(ValueError):
        aik.ik_flange(t[:, :3], 0.0)
    with pytest.raises(ValueError):
        aik.ik_flange(t, np.zeros((2, 2)))
    with pytest.raises(ValueError):
        aik.ik_flange_pairs(t, np.zeros(5))


def test_verification_rejects_what_misses_the_tolerance():
    """The forward-kinematics check is live: with a tolerance below the rounding error
    (1e-20 m) almost every branch is rejected and reported NaN / not ok."""
    q = random_configurations(100, seed=4)
    t = flange_poses(q)
    _, ok = aik.ik_flange_pairs(t, q[:, 6])
    q_strict, ok_strict = aik.ik_flange_pairs(t, q[:, 6], tol_m=1e-20)
    assert ok.sum() >= 400 and ok_strict.sum() < 0.1 * ok.sum()
    assert np.isnan(q_strict[~ok_strict]).all()


def test_flange_fk_matches_the_reference():
    q = random_configurations(500, seed=2).reshape(50, 10, 7)
    r, p = aik.flange_fk(q)
    ref = flange_poses(q.reshape(-1, 7)).reshape(50, 10, 4, 4)
    np.testing.assert_allclose(r, ref[..., :3, :3], rtol=0, atol=1e-14)
    np.testing.assert_allclose(p, ref[..., :3, 3], rtol=0, atol=1e-14)


def test_within_limits_and_q7_grid():
    mid = 0.5 * (LIM.q_min + LIM.q_max)
    assert aik.within_limits(mid) and aik.within_limits(np.asarray(LIM.q_max))
    assert not aik.within_limits(np.asarray(LIM.q_max), margin_rad=1e-3)
    q = np.tile(mid, (3, 7, 1))
    q[1, 2, 5] = LIM.q_max[5] + 1e-6
    q[2, 4, 0] = np.nan
    inside = aik.within_limits(q)
    assert inside.shape == (3, 7) and inside.sum() == 19 and not inside[1, 2] and not inside[2, 4]
    step = math.radians(3.0)
    grid = aik.q7_grid(step)
    assert grid[0] == LIM.q_min[6] and grid[-1] == LIM.q_max[6]
    assert np.all(np.diff(grid) <= step + 1e-15) and np.all(np.diff(grid) > 0.95 * step)
    assert len(grid) == math.ceil((LIM.q_max[6] - LIM.q_min[6]) / step) + 1 == 112
    assert len(aik.q7_grid(10.0)) == 2
    with pytest.raises(ValueError):
        aik.q7_grid(0.0)
