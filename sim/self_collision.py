"""Capsule self-collision for the controller box, exact in every 1 ms cycle, and cheap.

``SelfCollisionModel`` takes the capsules it checks (on links 0..7 and the holder, link 8,
radii already grown by any margin) and the link pairs to check. The box builds it from
Franka's published self-collision volumes (``sim.franka_sc.box_self_collision_model``);
``planner_capsules`` gives the planner's capsule model (``drivers.robot_model``
``LINK_CAPSULES`` and ``holder_capsules`` on ``self_collision_pairs()``) for comparison
and for tests that check plans against it.

Distances are closed form: the distance of two capsules is the distance of their axis
segments minus both radii (negative: penetration depth), the segment distance by the clamped
closest-point parameters (Ericson, Real-Time Collision Detection, 5.1.9); a test checks it
against python-fcl.

*Conservative advancement.* After an exact distance d > 0 of a capsule pair, the next check
of that pair is due only once the joints between the two links have moved enough that the
pair could have closed d: every skipped cycle is provably free, and the first colliding
cycle is found exactly. The bound: while joint j turns at rate w_j, any two points pa, pb
(pa on the proximal capsule's axis segment, pb on the distal one's) change their distance
at the rate n . sum_j w_j u_j x (pb - c_j), n = (pb - pa)/|pb - pa|, u_j and c_j the axis
direction and a point of joint j. Because n . (u_j x (pb - pa)) = 0, each term equals
n . w_j u_j x (pa - c_j) as well, so the segment distance (and the capsule distance, which
differs by the constant radii) changes by at most sum_j |dq_j| W_j with
W_j = min(dist(pb, axis j), dist(pa, axis j)) bounded over the two segments
(``_lever_weights``): for a segment fixed to frame f, the distance to joint j's axis is
bounded by the endpoint norms plus the chain length between frame f and frame j (triangle
inequality over the joint origins), and taken exactly when the axis is fixed in frame f
(joint f itself, or joint f+1). Only joints between the two links count; the others move
both alike.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from drivers.config import HolderConfig
from drivers.robot_model import (JOINT_ORIGINS, LINK_CAPSULES, forward_kinematics, holder_capsules,
                                 self_collision_pairs, transform)

HOLDER_LINK = 8
_BLOCK = 16  # rows of forward kinematics computed together
_PARALLEL = 1e-12  # segments with sin^2 of their angle below this are treated as parallel


@dataclass(frozen=True)
class Capsule:
    """A capsule on link ``link`` (8 = holder, on the flange frame): axis end points in the
    link frame (m), radius (m, margin included) and a name for reports."""

    link: int
    p0: np.ndarray
    p1: np.ndarray
    radius: float
    name: str = ""


def planner_capsules(holder, sample, margin_m: float) -> tuple[Capsule, ...]:
    """The planner's capsule model (``LINK_CAPSULES`` and ``holder_capsules``), every radius
    plus ``margin_m``; check it on ``drivers.robot_model.self_collision_pairs()``."""
    caps = [Capsule(link, np.array(p0, dtype=float), np.array(p1, dtype=float), r + margin_m, f"link{link}[{k}]")
            for link, items in LINK_CAPSULES.items() for k, (p0, p1, r) in enumerate(items)]
    caps += [Capsule(HOLDER_LINK, np.array(p0, dtype=float), np.array(p1, dtype=float), r + margin_m, f"holder[{k}]")
             for k, (p0, p1, r) in enumerate(holder_capsules(holder, sample))]
    return tuple(caps)


# ---------------------------------------------------------------------------------------
# closed-form distances

def segment_distance(p0, p1, q0, q1) -> float:
    """Distance (m) between the segments p0-p1 and q0-q1 (3-sequences of floats)."""
    d1x, d1y, d1z = p1[0] - p0[0], p1[1] - p0[1], p1[2] - p0[2]
    d2x, d2y, d2z = q1[0] - q0[0], q1[1] - q0[1], q1[2] - q0[2]
    rx, ry, rz = p0[0] - q0[0], p0[1] - q0[1], p0[2] - q0[2]
    a = d1x * d1x + d1y * d1y + d1z * d1z
    e = d2x * d2x + d2y * d2y + d2z * d2z
    f = d2x * rx + d2y * ry + d2z * rz
    if a <= 1e-24:
        s = 0.0
        t = min(max(f / e, 0.0), 1.0) if e > 1e-24 else 0.0
    else:
        c = d1x * rx + d1y * ry + d1z * rz
        if e <= 1e-24:
            t = 0.0
            s = min(max(-c / a, 0.0), 1.0)
        else:
            b = d1x * d2x + d1y * d2y + d1z * d2z
            den = a * e - b * b
            s = min(max((b * f - c * e) / den, 0.0), 1.0) if den > _PARALLEL * a * e else 0.0
            t = (b * s + f) / e
            if t < 0.0:
                t = 0.0
                s = min(max(-c / a, 0.0), 1.0)
            elif t > 1.0:
                t = 1.0
                s = min(max((b - c) / a, 0.0), 1.0)
    dx = rx + d1x * s - d2x * t
    dy = ry + d1y * s - d2y * t
    dz = rz + d1z * s - d2z * t
    return math.sqrt(dx * dx + dy * dy + dz * dz)


def segment_distances(p0: np.ndarray, p1: np.ndarray, q0: np.ndarray, q1: np.ndarray) -> np.ndarray:
    """Vectorised ``segment_distance``: arrays (..., 3) broadcast together, result (...), m."""
    d1, d2, r = p1 - p0, q1 - q0, p0 - q0
    a = np.einsum("...i,...i->...", d1, d1)
    e = np.einsum("...i,...i->...", d2, d2)
    b = np.einsum("...i,...i->...", d1, d2)
    c = np.einsum("...i,...i->...", d1, r)
    f = np.einsum("...i,...i->...", d2, r)
    a_ok, e_ok = a > 1e-24, e > 1e-24
    a_s, e_s = np.where(a_ok, a, 1.0), np.where(e_ok, e, 1.0)
    den = a * e - b * b
    gen = den > _PARALLEL * a * e
    s = np.where(gen, np.clip((b * f - c * e) / np.where(gen, den, 1.0), 0.0, 1.0), 0.0)
    t = (b * s + f) / e_s
    s = np.where(t < 0.0, np.clip(-c / a_s, 0.0, 1.0), np.where(t > 1.0, np.clip((b - c) / a_s, 0.0, 1.0), s))
    t = np.clip(t, 0.0, 1.0)
    # degenerate segments (points)
    s = np.where(e_ok, s, np.clip(-c / a_s, 0.0, 1.0))
    t = np.where(e_ok, t, 0.0)
    s = np.where(a_ok, s, 0.0)
    t = np.where(a_ok, t, np.where(e_ok, np.clip(f / e_s, 0.0, 1.0), 0.0))
    d = r + d1 * s[..., None] - d2 * t[..., None]
    return np.sqrt(np.einsum("...i,...i->...", d, d))


# ---------------------------------------------------------------------------------------

class SelfCollisionModel:
    """Capsule self-collision model of the arm and holder with per-pair conservative
    advancement.

    Args:
        capsules: the capsules checked (``Capsule``; radii include any margin).
        pairs: link pairs (a < b, 8 = holder) checked; every capsule pair of such a link
            pair is checked.
        margin_m: the margin already in the radii (m), for reports only.

    ``SelfCollisionModel(holder, sample, margin_m)`` (the former signature) still builds the
    planner's capsule model: ``planner_capsules`` on ``self_collision_pairs()``.
    """

    def __init__(self, capsules: Sequence[Capsule] | HolderConfig, pairs=None, margin_m: float = 0.0):
        if isinstance(capsules, HolderConfig):  # the former (holder, sample, margin_m)
            capsules, pairs = planner_capsules(capsules, pairs, margin_m), self_collision_pairs()
        if pairs is None:
            raise TypeError("SelfCollisionModel needs the link pairs to check")
        self.margin_m = float(margin_m)
        caps = tuple(capsules)
        self.capsules = caps
        self.link_pairs = tuple(sorted({(min(a, b), max(a, b)) for a, b in pairs}))
        link_pairs = set(self.link_pairs)
        pair_list = [(i, j) for i in range(len(caps)) for j in range(i + 1, len(caps))
                     if (min(caps[i].link, caps[j].link), max(caps[i].link, caps[j].link)) in link_pairs]
        # the proximal capsule first
        pair_list = [(i, j) if caps[i].link <= caps[j].link else (j, i) for i, j in pair_list]
        self.pairs = np.array(pair_list, dtype=int).reshape(-1, 2)
        self._frame = np.array([c.link for c in caps], dtype=int)  # FK frame: link k -> k, holder -> 8
        # (C, 4, 2) homogeneous end points in the link frames
        self._ends = np.array([[np.append(c.p0, 1.0), np.append(c.p1, 1.0)] for c in caps]).transpose(0, 2, 1)
        self._radii = np.array([c.radius for c in caps])
        self._pair_list = [(int(i), int(j)) for i, j in self.pairs]
        self._rsum = [float(caps[i].radius + caps[j].radius) for i, j in self._pair_list]
        self._rsum_arr = np.array(self._rsum)
        self._weights = self._lever_weights()  # (7, P)
        self.last_pair_names = ("", "")  # capsules of the last collision found
        self.reset()

    # -- bounds ------------------------------------------------------------------------
    def _lever_weights(self) -> np.ndarray:
        """W[j-1, p]: bound (m per rad of joint j) on how fast pair p's segment distance
        changes; zero for joints that move both links alike (see the module docstring)."""
        lengths = [float(np.linalg.norm(xyz)) for xyz, _ in JOINT_ORIGINS]  # frame k+1's origin in frame k

        def chain(i: int, k: int) -> float:  # bound on |origin of frame k - origin of frame i|
            lo, hi = min(i, k), max(i, k)
            return sum(lengths[m] for m in range(lo, hi))

        def axis_distance(c: Capsule, joint: int) -> float:
            """Bound on the distance of c's axis segment from joint ``joint``'s axis."""
            frame = c.link
            ends = (np.asarray(c.p0, dtype=float), np.asarray(c.p1, dtype=float))
            if joint == min(frame, 7) or joint == frame + 1:
                # the axis is fixed in c's frame: z of frame ``frame`` (the flange's z is
                # joint 7's axis), or the child joint's axis placed by its origin
                if joint == min(frame, 7):
                    point, direction = np.zeros(3), np.array([0.0, 0.0, 1.0])
                else:
                    t = transform(*JOINT_ORIGINS[frame])
                    point, direction = t[:3, 3], t[:3, 2]
                return max(float(np.linalg.norm(np.cross(p - point, direction))) for p in ends)
            return max(float(np.linalg.norm(p)) for p in ends) + chain(joint, frame)

        w = np.zeros((7, len(self.pairs)))
        for p, (ci, cj) in enumerate(self.pairs):
            a, b = self.capsules[ci], self.capsules[cj]
            for joint in range(a.link + 1, min(b.link, 7) + 1):  # joints between the two links
                w[joint - 1, p] = min(axis_distance(a, joint), axis_distance(b, joint))
        return w

    def reset(self) -> None:
        """Forget all distances (after a jump in configuration): check every pair next cycle."""
        self._slack = np.zeros(len(self.pairs))  # remaining guaranteed clearance per pair, m
        self._prev_q: np.ndarray | None = None

    # -- exact distances ---------------------------------------------------------------
    def _world_ends(self, frames: np.ndarray) -> np.ndarray:
        """(..., C, 2, 3) capsule end points from frames (..., 9, 4, 4)."""
        f = frames[..., self._frame, :, :]  # (..., C, 4, 4)
        return np.einsum("...cij,cjk->...cki", f[..., :3, :], self._ends)

    def pair_distances(self, q: np.ndarray) -> np.ndarray:
        """Signed distance (m, <= 0 when in collision) of every checked capsule pair at q (rad)."""
        ends = self._world_ends(forward_kinematics(np.asarray(q, dtype=float)))
        i, j = self.pairs[:, 0], self.pairs[:, 1]
        d = segment_distances(ends[i, 0], ends[i, 1], ends[j, 0], ends[j, 1])
        return d - self._radii[i] - self._radii[j]

    def min_distance(self, q: np.ndarray) -> tuple[float, tuple[int, int]]:
        """Smallest pair distance at q, m, and the link pair it belongs to."""
        d = self.pair_distances(q)
        k = int(np.argmin(d))
        i, j = self.pairs[k]
        return float(d[k]), (self.capsules[i].link, self.capsules[j].link)

    def closest_pair(self, q: np.ndarray) -> tuple[float, str, str]:
        """Smallest pair distance at q, m, and the names of its two capsules."""
        d = self.pair_distances(q)
        k = int(np.argmin(d))
        i, j = self.pairs[k]
        return float(d[k]), self.capsules[i].name, self.capsules[j].name

    # -- streaming check ---------------------------------------------------------------
    def _first_collision_one(self, q: np.ndarray) -> tuple[int, float, tuple[int, int]]:
        """``first_collision`` for one row (the FCI server's 1 kHz tick), vectorised over the
        pairs: the same pairs are checked exactly (those whose proven clearance the motion
        since the last cycle may have used up), with the same outcome."""
        closed = np.abs(q - (q if self._prev_q is None else self._prev_q)) @ self._weights  # (P,)
        due = (self._slack <= 0.0) | (closed >= self._slack)
        if due.any():
            idx = np.flatnonzero(due)
            ends = self._world_ends(forward_kinematics(q))
            i, j = self.pairs[idx, 0], self.pairs[idx, 1]
            d = segment_distances(ends[i, 0], ends[i, 1], ends[j, 0], ends[j, 1]) - self._rsum_arr[idx]
            hit = np.flatnonzero(d <= 0.0)
            if len(hit):
                k = int(idx[hit[0]])
                ci, cj = self._pair_list[k]
                self.last_pair_names = (self.capsules[ci].name, self.capsules[cj].name)
                found = (0, float(d[hit[0]]), (self.capsules[ci].link, self.capsules[cj].link))
                self.reset()
                return found
            slack = np.maximum(self._slack - closed, 0.0)
            slack[idx] = d
            self._slack = slack
        else:
            self._slack = np.maximum(self._slack - closed, 0.0)
        self._prev_q = q.copy()
        return -1, float("nan"), (-1, -1)

    def first_collision(self, q_rows: np.ndarray) -> tuple[int, float, tuple[int, int]]:
        """Scan configurations row by row (one per cycle) and return the first colliding row.

        The model keeps the clearance it has proven across calls, so consecutive calls
        must pass consecutive cycles; call ``reset`` after any jump. Returns
        (row, distance m, link pair), or (-1, nan, (-1, -1)) when no row collides; rows
        after a collision are not consumed (the caller rescans them if it goes on).
        ``last_pair_names`` holds the names of the colliding capsules.
        """
        q_rows = np.asarray(q_rows, dtype=float)
        n = len(q_rows)
        self.last_pair_names = ("", "")
        if n == 0:
            return -1, float("nan"), (-1, -1)
        if n == 1:
            return self._first_collision_one(q_rows[0])
        prev = q_rows[:1] if self._prev_q is None else self._prev_q[None]
        dq = np.abs(np.diff(np.vstack([prev, q_rows]), axis=0))  # (n, 7)
        # (P, n): bound on how far each pair can have closed since the chunk start
        cum = np.ascontiguousarray(np.cumsum(dq @ self._weights, axis=0).T)
        start_slack = self._slack.copy()
        base = np.zeros(len(self.pairs))  # cum value at each pair's last exact check
        limit = n
        found = (-1, float("nan"), (-1, -1))
        blocks: dict[int, np.ndarray] = {}  # capsule end points, computed lazily in batches of _BLOCK rows
        rows: dict[int, list] = {}  # the same for one row as Python floats (C, 2, 3)

        def ends_at(r: int) -> list:
            e = rows.get(r)
            if e is None:
                k = r // _BLOCK
                blk = blocks.get(k)
                if blk is None:
                    blk = blocks[k] = self._world_ends(forward_kinematics(q_rows[k * _BLOCK:(k + 1) * _BLOCK]))
                e = rows[r] = blk[r - k * _BLOCK].tolist()
            return e

        searchsorted = np.searchsorted
        for p in range(len(self.pairs)):
            i, j = self._pair_list[p]
            rsum = self._rsum[p]
            cp = cum[p]
            slack = start_slack[p]
            b = 0.0
            row = int(searchsorted(cp, slack, side="left")) if slack > 0 else 0
            while row < limit:
                ends = ends_at(row)
                ei, ej = ends[i], ends[j]
                d = segment_distance(ei[0], ei[1], ej[0], ej[1]) - rsum
                if d <= 0.0:
                    limit = row
                    found = (row, d, (self.capsules[i].link, self.capsules[j].link))
                    self.last_pair_names = (self.capsules[i].name, self.capsules[j].name)
                    break
                b = float(cp[row])
                slack = d
                row = int(searchsorted(cp, b + slack, side="left"))
            base[p] = b
            self._slack[p] = slack
        if found[0] >= 0:
            self.reset()  # the motion ends here; the next one starts from scratch
            return found
        # clearance still proven at the end of the chunk
        self._slack = np.maximum(self._slack - (cum[:, -1] - base), 0.0)
        self._prev_q = q_rows[-1].copy()
        return found
