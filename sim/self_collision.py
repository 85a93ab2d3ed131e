"""The controller box's own self-collision model: inflated capsules in python-fcl.

Like the real box, this model is separate from the lab simulation: capsules around the
Panda links (``drivers.robot_model.LINK_CAPSULES``) and the holder, each inflated by a
margin. To check every 1 ms cycle cheaply it uses conservative advancement per link pair:
after an exact fcl distance d at one configuration, the next check of that pair is due only
once the joints between the two links have moved enough that some point of the distal
capsule could have travelled d (a bound from the lever arms). Every skipped cycle is thus
provably collision-free, and the first colliding cycle is found exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

import fcl
import numpy as np

from drivers.robot_model import (JOINT_ORIGINS, LINK_CAPSULES, capsule_frame, forward_kinematics,
                                 holder_capsules, self_collision_pairs)

HOLDER_LINK = 8
_BLOCK = 16  # rows of forward kinematics computed together


@dataclass(frozen=True)
class Capsule:
    """A capsule on link ``link`` (8 = holder, on the flange frame): end points in the link
    frame (m) and radius (m, inflated)."""

    link: int
    p0: np.ndarray
    p1: np.ndarray
    radius: float


class SelfCollisionModel:
    """Inflated capsule model of the arm and holder with per-pair conservative advancement.

    Args:
        holder, sample: the scenario's holder and sample config (the holder is link 8).
        margin_m: inflation of every capsule radius, m.
    """

    def __init__(self, holder, sample, margin_m: float):
        self.margin_m = float(margin_m)
        caps: list[Capsule] = []
        for link, items in LINK_CAPSULES.items():
            for p0, p1, r in items:
                caps.append(Capsule(link, np.array(p0), np.array(p1), r + margin_m))
        for p0, p1, r in holder_capsules(holder, sample):
            caps.append(Capsule(HOLDER_LINK, np.array(p0), np.array(p1), r + margin_m))
        self.capsules = tuple(caps)
        self._local = np.array([capsule_frame(c.p0, c.p1) for c in caps])  # (C, 4, 4)
        self._objects = [fcl.CollisionObject(fcl.Capsule(c.radius, float(np.linalg.norm(c.p1 - c.p0))),
                                             fcl.Transform()) for c in caps]
        # FK frame index of each capsule: link k -> frame k, holder -> flange frame 8
        self._frame = np.array([c.link for c in caps])
        link_pairs = set(self_collision_pairs())
        pairs = [(i, j) for i in range(len(caps)) for j in range(i + 1, len(caps))
                 if (min(caps[i].link, caps[j].link), max(caps[i].link, caps[j].link)) in link_pairs]
        self.pairs = np.array(pairs, dtype=int)
        self._weights = self._lever_weights()  # (7, P)
        self._req = fcl.DistanceRequest()
        self._res = fcl.DistanceResult()
        self.reset()

    # -- bounds ------------------------------------------------------------------------
    def _lever_weights(self) -> np.ndarray:
        """W[i, p]: bound on how far (m) a point of pair p's distal capsule moves relative to
        the proximal link per rad of joint i+1; zero for joints that move both links alike."""
        # distance along the chain from joint i's origin (frame i) to frame k, bounded by the
        # sum of the origin translations in between (triangle inequality)
        lengths = [float(np.linalg.norm(xyz)) for xyz, _ in JOINT_ORIGINS]  # origin of frame k+1 in frame k
        def chain(i: int, k: int) -> float:  # frame i (joint i axis) to frame k, i <= k
            return sum(lengths[m] for m in range(i, k))
        w = np.zeros((7, len(self.pairs)))
        for p, (ci, cj) in enumerate(self.pairs):
            a, b = sorted((self.capsules[ci], self.capsules[cj]), key=lambda c: c.link)
            frame_b = 8 if b.link == HOLDER_LINK else b.link
            reach_b = max(np.linalg.norm(b.p0), np.linalg.norm(b.p1)) + b.radius
            for joint in range(a.link + 1, min(b.link, 7) + 1):  # joints between the two links
                w[joint - 1, p] = chain(joint, frame_b) + reach_b
        return w

    def reset(self) -> None:
        """Forget all distances (after a jump in configuration): check every pair next cycle."""
        self._slack = np.zeros(len(self.pairs))  # remaining guaranteed clearance per pair, m
        self._prev_q: np.ndarray | None = None

    # -- exact distances ---------------------------------------------------------------
    def _place(self, frames: np.ndarray, caps: np.ndarray) -> None:
        for c in caps:
            t = frames[self._frame[c]] @ self._local[c]
            self._objects[c].setTransform(fcl.Transform(t[:3, :3], t[:3, 3]))

    def pair_distances(self, q: np.ndarray) -> np.ndarray:
        """Signed fcl distance (m, <= 0 when in collision) of every checked pair at q (rad)."""
        frames = forward_kinematics(np.asarray(q, dtype=float))
        self._place(frames, np.arange(len(self.capsules)))
        return np.array([fcl.distance(self._objects[i], self._objects[j], self._req, self._res)
                         for i, j in self.pairs])

    def min_distance(self, q: np.ndarray) -> tuple[float, tuple[int, int]]:
        """Smallest pair distance at q, m, and the link pair it belongs to."""
        d = self.pair_distances(q)
        k = int(np.argmin(d))
        i, j = self.pairs[k]
        return float(d[k]), (self.capsules[i].link, self.capsules[j].link)

    # -- streaming check ---------------------------------------------------------------
    def first_collision(self, q_rows: np.ndarray) -> tuple[int, float, tuple[int, int]]:
        """Scan configurations row by row (one per cycle) and return the first colliding row.

        The model keeps the clearance it has proven across calls, so consecutive calls
        must pass consecutive cycles; call ``reset`` after any jump. Returns
        (row, distance m, link pair), or (-1, nan, (-1, -1)) when no row collides; rows
        after a collision are not consumed (the caller rescans them if it goes on).
        """
        q_rows = np.asarray(q_rows, dtype=float)
        n = len(q_rows)
        if n == 0:
            return -1, float("nan"), (-1, -1)
        prev = q_rows[:1] if self._prev_q is None else self._prev_q[None]
        dq = np.abs(np.diff(np.vstack([prev, q_rows]), axis=0))  # (n, 7)
        cum = np.cumsum(dq @ self._weights, axis=0)  # (n, P), bound on travel since chunk start
        start_slack = self._slack.copy()
        base = np.zeros(len(self.pairs))  # cum value at each pair's last exact check
        limit = n
        found = (-1, float("nan"), (-1, -1))
        blocks: dict[int, np.ndarray] = {}  # FK computed lazily in batches of _BLOCK rows

        def frames_at(r: int) -> np.ndarray:
            k = r // _BLOCK
            if k not in blocks:
                blocks[k] = forward_kinematics(q_rows[k * _BLOCK:(k + 1) * _BLOCK])
            return blocks[k][r - k * _BLOCK]
        for p in range(len(self.pairs)):
            slack = start_slack[p]
            b = 0.0
            row = int(np.searchsorted(cum[:, p], slack, side="left")) if slack > 0 else 0
            while row < limit:
                i, j = self.pairs[p]
                self._place(frames_at(row), (i, j))
                d = fcl.distance(self._objects[i], self._objects[j], self._req, self._res)
                if d <= 0.0:
                    limit = row
                    found = (row, float(d), (self.capsules[i].link, self.capsules[j].link))
                    break
                b = cum[row, p]
                slack = d
                row = int(np.searchsorted(cum[:, p], b + slack, side="left"))
            base[p] = b
            self._slack[p] = slack
        if found[0] >= 0:
            self.reset()  # the motion ends here; the next one starts from scratch
            return found
        # clearance still proven at the end of the chunk
        self._slack = np.maximum(self._slack - (cum[-1] - base), 0.0)
        self._prev_q = q_rows[-1].copy()
        return found
