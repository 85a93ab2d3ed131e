"""Closed-form inverse kinematics of the Franka Panda with the redundancy parameter q7 given.

Frames and units. Everything is in the robot base frame (``link0`` of
``drivers.robot_model``); a target is the 4x4 pose of the flange (``link8``, 0.107 m past
joint 7 along its axis) in that frame. Lengths in m, angles in rad, joint vectors ordered
J1..J7. The geometry is read from ``drivers.robot_model.JOINT_ORIGINS`` (Franka's URDF
origins: d1 = 0.333, d3 = 0.316, a4 = 0.0825, a5 = -0.0825, d5 = 0.384, a7 = 0.088, flange
0.107); the import fails loudly if their rotation pattern is not the Panda's.

Derivation (our own, from the joint origins). With Rx(a), Ry(a), Rz(a) the elementary
rotations, the URDF gives R1 = Rz(q1), R3 = Rz(q1) Ry(q2) Rz(q3), R4 = R3 Rx(pi/2) Rz(q4),
R6 = R4 Ry(q5) Rz(q6) and R7 = R6 Rx(pi/2) Rz(q7) (since Rx(-pi/2) Rz(a) Rx(pi/2) = Ry(a));
joints 1 and 2 meet in the shoulder S = (0, 0, d1) and joints 5 and 6 in the wrist point W.

1. q7 given: link 7 is the flange pulled back by 0.107 along its z, and
   R6 = R7 Rz(-q7) Rx(-pi/2), so link 6 is fully known; W is its origin, W = O7 - a7 x6.
2. Elbow, q4: S, the elbow (joint 4 origin) and W lie in the plane normal to joint 4's axis,
   and in link 4 coordinates S - W = s4(q4) = (-d3 sin q4 - a4 cos q4 - a5,
   -d3 cos q4 + a4 sin q4 - d5, 0). Its length |S - W| is known, so
   |s4|^2 = k0 + B sin q4 + C cos q4 is a law of cosines with the offsets:
   q4 = phi4 +- acos((|S - W|^2 - k0) / hypot(B, C)), phi4 = atan2(B, C) = -0.4670 rad (the
   stretched arm, S, elbow and W in line). TWO branches: the "-" one covers q4 in
   [-pi + phi4, phi4] = [-3.6086, -0.4670], the "+" one [phi4, pi + phi4]; both meet q4's
   range [-3.0718, -0.0698], the "+" one in [-0.4670, -0.0698] (arm nearly stretched, about
   13 % of the range). So there is not always one q4 inside the limits: near the stretched
   arm there are two.
3. Wrist, q6 and q5: s4 = Ry(q5) Rz(q6) s6 with s6 = R6^T (S - W) known. Ry keeps the y
   component, so (Rz(q6) s6)_y = rho sin(q6 + phi6) = s4_y (rho, phi6: polar form of
   s6's x, y): TWO branches q6 = asin(s4_y / rho) - phi6 and pi - asin(s4_y / rho) - phi6.
   q5 then turns the x-z part of Rz(q6) s6 onto (s4_x, 0): unique.
4. Shoulder, q1..q3: R4 = R6 Rz(-q6) Ry(-q5) and R3 = R4 Rz(-q4) Rx(-pi/2) are now known,
   and R3 = Rz(q1) Ry(q2) Rz(q3) is a z-y-z Euler decomposition: TWO branches (q1, q2, q3)
   and (q1 + pi, -q2, q3 + pi). The positions agree by construction: S - W has the right
   length and link-4 coordinates, so the upper arm ends in S for every branch.

Hence ``BRANCHES`` = 2 x 2 x 2 = 8 solutions per (pose, q7) at most; branch index
b = 4 * elbow + 2 * wrist + shoulder (each 0 or 1, in the order listed above).

Singular and degenerate cases:

* sin q2 = 0 (joint 3's axis along joint 1's): only q1 + q3 (q2 = 0) is defined, a
  one-parameter family. Both shoulder branches still return an exact member (q1 from the
  rounding-level residual, q3 computed from q1 so that R3 is matched); other members are
  (q1 + t, q2, q3 - t). Near it q1 and q3 are ill-conditioned: their error is about
  1e-13 rad / |sin q2| (1e-6 rad at |q2| = 1e-7), while the pose stays exact.
* Double roots, where two branches merge: the stretched elbow (acos argument +-1, both q4
  branches equal) and the wrist tangency |s4_y| = rho (both q6 branches equal). The argument
  is clipped into [-1, 1] within 1e-9 and the result verified (below); duplicates are kept.
  At a double root the angle is fixed only to about the square root of the rounding error
  (q4 within a few 1e-6 rad of ``Q4_STRETCHED``), again with the pose exact.
* The wrist singularity q6 = 0 or pi (joint 5's axis along joint 7's) does not arise here:
  with q7 given, q5 follows from the S - W vector, not from the orientation alone. The joint
  6 axis through S (rho = 0) would leave q6 free, but it needs s4_y = 0, which no q4 in the
  limits gives (|s4_y| >= 0.0745 m); likewise q5 is free only for s4_x = 0, i.e. q4 = 0 (in
  the limits s4_x >= 0.022 m).
* Unreachable (|S - W| outside the elbow's annulus, |s4_y| > rho): that branch is NaN.

Every branch is finally checked by forward kinematics (``flange_fk``, of the returned
angles): a branch whose flange position differs from the target by more than ``tol_m`` or
whose rotation differs by an angle above ``tol_rad`` (defaults 1e-10 m, 1e-10 rad) is NaN
with ``ok`` False, so a returned solution always reproduces the target. Joint limits are NOT
applied (use ``within_limits``); each angle is given in the 2 pi window centred on its
joint's range, so a solution inside the limits is always reported inside them. q7 is
returned as given.

API: ``ik_flange(T, q7)`` solves every pose for every q7 value (a grid, (N, M, BRANCHES, 7));
``ik_flange_pairs(T, q7)`` pose i with q7 value i ((P, BRANCHES, 7)); ``q7_grid(step_rad)``
the q7 values to sweep; ``within_limits(q, margin_rad)`` the official-limit test. The work
is elementwise numpy in blocks of ``_CHUNK`` pairs: 1200 poses x 97 q7 values x 8 branches,
the check included, take about 0.45 s on one core here (benchmarks/ik_speed.py).
"""

from __future__ import annotations

import math

import numpy as np

from drivers.robot_model import JOINT_ORIGINS, limits_for

#: Solutions per (pose, q7): 2 elbow (q4) x 2 wrist (q6) x 2 shoulder (q2 sign) branches.
BRANCHES = 8

_HALF_PI = math.pi / 2


def _geometry() -> tuple[float, float, float, float, float, float, float]:
    """(d1, d3, a4, a5, d5, a7, d_flange), m, from JOINT_ORIGINS; checks the Panda pattern."""
    xyz = [np.array(o[0]) for o in JOINT_ORIGINS]
    rpy = np.array([o[1] for o in JOINT_ORIGINS])
    want_rpy = np.array([[0, 0, 0], [-_HALF_PI, 0, 0], [_HALF_PI, 0, 0], [_HALF_PI, 0, 0],
                         [-_HALF_PI, 0, 0], [_HALF_PI, 0, 0], [_HALF_PI, 0, 0], [0, 0, 0]])
    zero = [(0, (0, 1)), (1, (0, 1, 2)), (2, (0, 2)), (3, (1, 2)), (4, (2,)), (5, (0, 1, 2)),
            (6, (1, 2)), (7, (0, 1))]
    if not np.allclose(rpy, want_rpy, atol=1e-12, rtol=0.0) or any(
            np.any(xyz[k][list(idx)] != 0.0) for k, idx in zero):
        raise RuntimeError("drivers.robot_model.JOINT_ORIGINS no longer has the Panda's structure; "
                           "hil.planning.analytic_ik must be re-derived")
    return (float(xyz[0][2]), float(-xyz[2][1]), float(xyz[3][0]), float(xyz[4][0]), float(xyz[4][1]),
            float(xyz[6][0]), float(xyz[7][2]))


D1, D3, A4, A5, D5, A7, D_FLANGE = _geometry()

# |S - W|^2 = K0 + B sin q4 + C cos q4 (step 2 of the derivation)
_K0 = D3 ** 2 + A4 ** 2 + A5 ** 2 + D5 ** 2
_B = 2.0 * (A5 * D3 - D5 * A4)
_C = 2.0 * (A5 * A4 + D5 * D3)
_R4 = math.hypot(_B, _C)
#: q4 of the stretched arm (shoulder, elbow and wrist point in line), rad.
Q4_STRETCHED = math.atan2(_B, _C)
_C_PHI4, _S_PHI4 = _C / _R4, _B / _R4
_SIGN2 = np.array([[-1.0], [1.0]])   # the two elbow branches: phi4 - acos, phi4 + acos

_LIM = limits_for("panda")
_WIN_LO = 0.5 * (np.asarray(_LIM.q_min) + np.asarray(_LIM.q_max)) - math.pi  # (7,) start of each 2 pi window
_TWO_PI = 2.0 * math.pi
#: Clip tolerance of the acos / asin arguments (double roots); results are verified anyway.
_CLIP = 1e-9
#: Pairs handled per block (keeps the temporaries in cache).
_CHUNK = 2048


def _as_poses(t: np.ndarray) -> np.ndarray:
    t = np.asarray(t, dtype=float)
    if t.shape == (4, 4):
        t = t[None]
    if t.ndim != 3 or t.shape[1:] != (4, 4):
        raise ValueError(f"T must be (4, 4) or (N, 4, 4), got shape {t.shape}")
    return t


# Array layout of the core: vector components (and joints) first, the batch last, so that
# every step is an elementwise numpy operation on contiguous rows.

def _wrap(a: np.ndarray, joint: int) -> np.ndarray:
    """a (rad) in the 2 pi window centred on the range of joint ``joint`` (0-based)."""
    return a - _TWO_PI * np.floor((a - _WIN_LO[joint]) / _TWO_PI)


def _solve_core(x7: np.ndarray, y7: np.ndarray, z7: np.ndarray, p8: np.ndarray, q7: np.ndarray) -> list[np.ndarray]:
    """Unverified solutions for P pairs: columns x7, y7, z7 (3, P) of the flange rotation and
    its position p8 (3, P) (base frame, m), q7 (P,) rad.

    Returns the joints J1..J7 (rad) as 7 arrays broadcastable to (2, 2, 2, P) [elbow, wrist,
    shoulder, pair]: q1..q3 (2, 2, 2, P), q4 (2, 1, 1, P), q5 and q6 (2, 2, 1, P), q7 (P,).
    NaN where a branch does not exist.
    """
    c7, s7 = np.cos(q7), np.sin(q7)
    # step 1: link 6 (R6 = R7 Rz(-q7) Rx(-pi/2)) and the wrist point W; sw = S - W
    x6 = c7 * x7 - s7 * y7
    y6 = -z7
    z6 = s7 * x7 + c7 * y7
    sw = -(p8 - D_FLANGE * z7 - A7 * x6)
    sw[2] += D1
    s6x, s6y, s6z = (np.sum(v * sw, axis=0) for v in (x6, y6, z6))     # R6^T (S - W)
    # step 2: elbow, q4 = phi4 -+ acos(arg4) (2, P); cosines and sines by the sum formulas
    arg4 = (np.sum(sw * sw, axis=0) - _K0) / _R4
    ch4 = np.where(np.abs(arg4) <= 1.0 + _CLIP, np.clip(arg4, -1.0, 1.0), np.nan)
    sh4 = _SIGN2 * np.sqrt(1.0 - ch4 * ch4)
    c4 = _C_PHI4 * ch4 - _S_PHI4 * sh4
    s4 = _S_PHI4 * ch4 + _C_PHI4 * sh4
    s4x = -D3 * s4 - A4 * c4 - A5
    s4y = -D3 * c4 + A4 * s4 - D5
    # step 3: wrist, q6 = asin(arg6) - phi6 or pi - asin(arg6) - phi6, then q5 (2, 2, P)
    rho = np.sqrt(s6x * s6x + s6y * s6y)
    cphi, sphi = s6x / rho, s6y / rho
    sh6 = np.where(np.abs(s4y) <= rho * (1.0 + _CLIP), np.clip(s4y / rho, -1.0, 1.0), np.nan)
    ch6 = np.sqrt(1.0 - sh6 * sh6)
    c6 = np.stack([ch6 * cphi + sh6 * sphi, sh6 * sphi - ch6 * cphi], axis=1)
    s6 = np.stack([sh6 * cphi - ch6 * sphi, sh6 * cphi + ch6 * sphi], axis=1)
    y5 = s6z * s4x[:, None]
    x5 = (c6 * s6x - s6 * s6y) * s4x[:, None]
    h5 = np.sqrt(x5 * x5 + y5 * y5)
    c5, s5 = x5 / h5, y5 / h5
    # step 4: shoulder. Columns of R3 = R6 Rz(-q6) Ry(-q5) Rz(-q4) Rx(-pi/2), (3, 2, 2, P)
    x6b, y6b, z6b = x6[:, None, None], y6[:, None, None], z6[:, None, None]
    a0 = c6 * x6b - s6 * y6b                      # R6 Rz(-q6)
    a1 = s6 * x6b + c6 * y6b
    b0 = c5 * a0 + s5 * z6b                       # .. Ry(-q5)
    b2 = c5 * z6b - s5 * a0
    c4b, s4b = c4[:, None], s4[:, None]
    r3x = c4b * b0 - s4b * a1                     # .. Rz(-q4) Rx(-pi/2): x3, y3 = -b2, z3
    z3 = s4b * b0 + c4b * a1
    h1 = np.sqrt(z3[0] ** 2 + z3[1] ** 2)         # sin q2 >= 0 on the first shoulder branch
    sing = h1 == 0.0                              # q2 = 0 or pi exactly: q1 free, take 0
    h1s = np.where(sing, 1.0, h1)
    c1, s1 = np.where(sing, 1.0, z3[0] / h1s), np.where(sing, 0.0, z3[1] / h1s)
    q1 = np.arctan2(s1, c1)
    q2 = np.arctan2(h1, z3[2])
    q3 = np.arctan2(c1 * r3x[1] - s1 * r3x[0], s1 * b2[0] - c1 * b2[1])
    # the second shoulder branch: (q1 + pi, -q2, q3 + pi)
    q1 = _wrap(np.stack([q1, q1 + math.pi], axis=2), 0)
    q2 = _wrap(np.stack([q2, -q2], axis=2), 1)
    q3 = _wrap(np.stack([q3, q3 + math.pi], axis=2), 2)
    q4 = _wrap(np.arctan2(s4, c4), 3)
    q5 = _wrap(np.arctan2(s5, c5), 4)
    q6 = _wrap(np.arctan2(s6, c6), 5)
    return [q1, q2, q3, q4[:, None, None], q5[:, :, None], q6[:, :, None], q7]


def _origin_steps() -> tuple[tuple[int, tuple[tuple[int, float], ...]], ...]:
    """Per joint origin (8): its rotation kind (0: none, +1: Rx(pi/2), -1: Rx(-pi/2)) and
    its nonzero translation components (index, m)."""
    steps = []
    for xyz, rpy in JOINT_ORIGINS:
        kind = 0 if rpy[0] == 0.0 else (1 if rpy[0] > 0 else -1)
        steps.append((kind, tuple((i, float(v)) for i, v in enumerate(xyz) if v != 0.0)))
    return tuple(steps)


_STEPS = _origin_steps()


def _fk_core(q: list[np.ndarray], shape: tuple[int, ...]) -> tuple[list[np.ndarray], np.ndarray]:
    """Flange pose for joint arrays q (7 arrays broadcastable to ``shape``), rad.

    Returns ([x, y, z], p): the rotation's columns and the position, each (3,) + shape, base
    frame, m. The chain is the URDF's: origin translation, origin rotation (identity or
    Rx(+-pi/2), a signed swap of columns), then Rz(q_k); in place, with the column signs
    tracked instead of negating arrays.
    """
    c1, s1 = np.broadcast_to(np.cos(q[0]), shape), np.broadcast_to(np.sin(q[0]), shape)
    # joint 1 (its origin is a pure translation, checked by _geometry): R = Rz(q1)
    x = np.zeros((3,) + shape)
    y = np.zeros((3,) + shape)
    z = np.zeros((3,) + shape)
    x[0], x[1], y[0], y[1], z[2] = c1, s1, -s1, c1, 1.0
    p = np.zeros((3,) + shape)
    for i, v in _STEPS[0][1]:
        p[i] += v
    cols, signs = [x, y, z], [1.0, 1.0, 1.0]
    t1, t2 = np.empty_like(x), np.empty_like(x)
    for k in range(1, 8):
        kind, trans = _STEPS[k]
        for i, v in trans:
            np.multiply(cols[i], v * signs[i], out=t1)
            p += t1
        if kind == 1:      # R Rx(pi/2): columns (x, z, -y)
            cols, signs = [cols[0], cols[2], cols[1]], [signs[0], signs[2], -signs[1]]
        elif kind == -1:   # R Rx(-pi/2): columns (x, -z, y)
            cols, signs = [cols[0], cols[2], cols[1]], [signs[0], -signs[2], signs[1]]
        if k < 7:          # R Rz(q): x' = c x + s y, y' = c y - s x (stored columns: sign folded)
            c, s = np.cos(q[k]), np.sin(q[k])
            sig = signs[0] * signs[1]
            xs, ys = cols[0], cols[1]
            np.multiply(xs, s, out=t1)
            np.multiply(ys, s, out=t2)
            xs *= c
            ys *= c
            if sig > 0:
                xs += t2
                ys -= t1
            else:
                xs -= t2
                ys += t1
    for j in range(3):
        if signs[j] < 0:
            np.negative(cols[j], out=cols[j])
    return cols, p


def flange_fk(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Flange pose in the base frame for joint positions q (..., 7), rad.

    The same chain as ``drivers.robot_model.forward_kinematics`` (its frame 8), computed for
    the flange only and for any batch shape. Returns (R (..., 3, 3), p (..., 3) in m).
    """
    q = np.asarray(q, dtype=float)
    shape = q.shape[:-1]
    cols, p = _fk_core(list(np.moveaxis(q, -1, 0)), shape)
    return np.stack([np.moveaxis(v, 0, -1) for v in cols], axis=-1), np.moveaxis(p, 0, -1)


def _solve_verified(t: np.ndarray, q7: np.ndarray, tol_m: float, tol_rad: float) -> tuple[np.ndarray, np.ndarray]:
    """Verified solutions (P, BRANCHES, 7) and ok (P, BRANCHES) for poses t (P, 4, 4), q7 (P,)."""
    n = q7.shape[0]
    q = np.empty((n, BRANCHES, 7))
    ok = np.empty((n, BRANCHES), dtype=bool)
    if not (tol_m > 0.0 and tol_rad > 0.0):
        raise ValueError(f"tol_m and tol_rad must be > 0, got {tol_m}, {tol_rad}")
    # rotation angle of R_a^T R_b <= tol_rad  <=>  |R_a - R_b|_F <= 2 sqrt(2) sin(tol_rad / 2)
    fro_tol = 2.0 * math.sqrt(2.0) * math.sin(0.5 * min(tol_rad, math.pi))
    for a in range(0, n, _CHUNK):
        b = min(n, a + _CHUNK)
        shape = (2, 2, 2, b - a)
        tc = t[a:b, :3].transpose(1, 2, 0)                      # (3 rows, 4 cols, P)
        x7, y7, z7, p8 = (np.ascontiguousarray(tc[:, j]) for j in range(4))
        with np.errstate(invalid="ignore", divide="ignore"):
            qc = _solve_core(x7, y7, z7, p8, q7[a:b])
            cols, p = _fk_core(qc, shape)
            for col, want in zip(cols + [p], (x7, y7, z7, p8), strict=True):
                col -= want[:, None, None, None]
                np.square(col, out=col)
            err_p = p.sum(axis=0)
            err_r = cols[0].sum(axis=0) + cols[1].sum(axis=0) + cols[2].sum(axis=0)
        good = (err_p <= tol_m ** 2) & (err_r <= fro_tol ** 2)   # NaN compares False
        qall = np.empty((7,) + shape)
        for j in range(7):
            qall[j] = qc[j]
        qall[:, ~good] = np.nan
        q[a:b] = qall.reshape(7, BRANCHES, b - a).transpose(2, 1, 0)
        ok[a:b] = good.reshape(BRANCHES, b - a).T
    return q, ok


def ik_flange_pairs(T: np.ndarray, q7: np.ndarray | float, *, tol_m: float = 1e-10,
                    tol_rad: float = 1e-10) -> tuple[np.ndarray, np.ndarray]:
    """All closed-form solutions for pose i with q7 value i (paired, not a grid).

    Args:
        T: (4, 4) or (P, 4, 4) flange pose(s) in the base frame (link0), m.
        q7: scalar or (P,) joint 7 position(s), rad (a scalar is used for every pose).
        tol_m, tol_rad: a branch is kept only if its forward kinematics reproduce the target
            within these (m, rad).
    Returns:
        q (P, BRANCHES, 7), rad, NaN where a branch has no solution; ok (P, BRANCHES) bool.
    """
    t = _as_poses(T)
    q7 = np.asarray(q7, dtype=float)
    q7 = np.broadcast_to(q7, (t.shape[0],)) if q7.ndim == 0 else q7
    if q7.shape != (t.shape[0],):
        raise ValueError(f"q7 must be a scalar or ({t.shape[0]},), got shape {q7.shape}")
    return _solve_verified(t, np.ascontiguousarray(q7), tol_m, tol_rad)


def ik_flange(T: np.ndarray, q7: np.ndarray | float, *, tol_m: float = 1e-10,
              tol_rad: float = 1e-10) -> tuple[np.ndarray, np.ndarray]:
    """All closed-form solutions for every pose and every q7 value (a grid).

    Args:
        T: (4, 4) or (N, 4, 4) flange pose(s) in the base frame (link0), m (a single pose
            counts as N = 1).
        q7: scalar or (M,) joint 7 positions, rad (a scalar counts as M = 1).
        tol_m, tol_rad: a branch is kept only if its forward kinematics reproduce the target
            within these (m, rad).
    Returns:
        q (N, M, BRANCHES, 7), rad: branch b = 4 * elbow + 2 * wrist + shoulder (see the
        module docstring), NaN where it has no solution; ok (N, M, BRANCHES) bool. Joint
        limits are not applied (``within_limits``).
    """
    t = _as_poses(T)
    q7 = np.atleast_1d(np.asarray(q7, dtype=float))
    if q7.ndim != 1:
        raise ValueError(f"q7 must be a scalar or 1-D, got shape {q7.shape}")
    n, m = t.shape[0], q7.shape[0]
    q, ok = _solve_verified(np.repeat(t, m, axis=0), np.tile(q7, n), tol_m, tol_rad)
    return q.reshape(n, m, BRANCHES, 7), ok.reshape(n, m, BRANCHES)


def within_limits(q: np.ndarray, margin_rad: float = 0.0) -> np.ndarray:
    """True where q (..., 7), rad, lies within the official Panda limits shrunk by
    ``margin_rad`` on both sides (NaN: False). Returns a bool array of shape q.shape[:-1]."""
    q = np.asarray(q, dtype=float)
    lo = np.asarray(_LIM.q_min) + margin_rad
    hi = np.asarray(_LIM.q_max) - margin_rad
    return np.all((q >= lo) & (q <= hi), axis=-1)


def q7_grid(step_rad: float) -> np.ndarray:
    """q7 values (rad) covering the official range [q_min7, q_max7], both ends included,
    evenly spaced at most ``step_rad`` apart (exactly step_rad when it divides the range)."""
    if not step_rad > 0.0:
        raise ValueError(f"step_rad must be > 0, got {step_rad}")
    lo, hi = float(_LIM.q_min[6]), float(_LIM.q_max[6])
    count = int(math.ceil((hi - lo) / step_rad - 1e-9)) + 1
    return np.linspace(lo, hi, max(count, 2))
