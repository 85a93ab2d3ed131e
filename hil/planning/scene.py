"""The planning scene: the arm's capsules against the lab boxes and the X-ray beam (python-fcl).

Frames and units. Lab frame: origin at the isocentre, x along the central ray from the source
to the detector, z up; lengths in m, joint positions in rad, order J1..J7. Link k's capsules
are given in link k's frame (``drivers.robot_model.LINK_CAPSULES``); the holder is "link 8"
on the flange frame (``holder_capsules``). The sample sits inside the holder's cylinder (the
config validation keeps it in the bore and below the rim), so the cylinder capsule covers it.

What is checked (the paper's "passive collision detection", with the beam as a box):

- obstacles, every capsule inflated by ``planning.link_padding_m``:
  ``full``: the table, the source and detector housings, the hutch floor and walls, and the
  beam box; ``table_only``: the table and the beam box; ``table_only_no_beam``: the table.
  Extra boxes (``extra_boxes``) are added to every variant.
- the beam box runs from the focal spot (x = -source_to_isocentre_m) to the detector face
  (x = +isocentre_to_detector_m) with the cross-section ``planning.beam_size_m`` (y, z) about
  the central ray. Only arm links 1..7 may not enter it: the holder and the sample are meant
  to be in the beam.
- link 0 (the base) stands on the table and is never checked against it; it does not move,
  so its other obstacle pairs are decided once, at construction.
- self-collision on ``self_collision_pairs()``, every capsule inflated by
  ``planning.self_collision_padding_m`` (so two capsules must keep 2 x that padding apart).
- the official joint limits of ``limits_for(robot.model)``, bounds included.

Speed. ``is_valid`` runs a numpy forward kinematics (a prefix-product scan: few numpy calls),
then a broad phase that is exact along the box axes (the capsule's padded bounding box
against each box: a separating-axis test) and a bounding-sphere test for the self pairs; only
the pairs it cannot clear go to ``fcl.collide``. Obstacle pairs that can never meet (the box
is farther from the shoulder than the capsule can reach, a triangle-inequality bound over the
joint offsets) are dropped at construction. About 31-36 us a call on the 2-core development
machine (target 50 us). ``valid_many`` does the same for many configurations at once, with an
exact numpy narrow phase (segment-segment and segment-box distances) instead of one fcl call
per flagged pair: about 6 us a configuration in batches of 256. ``segment_valid`` uses it.

Exactness. fcl's boolean ``collide`` of a capsule and a box is right to 1e-6 m (measured),
its GJK *distance* only to about 1e-4 m; the numpy distances are exact (tested against a brute
force). ``first_collision`` uses fcl on every pair (also the ones the broad phase drops);
``clearance`` uses the exact distances, and fcl's signed distance only where a capsule's axis
enters a box. Tests check that ``is_valid``, ``valid_many`` and ``first_collision`` agree.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Iterable, Sequence

import fcl
import numpy as np

from drivers.config import LabConfig, Payload, PlanningConfig, RobotConfig, Scenario
from drivers.lab_geometry import LabBox, static_boxes
from hil.planning.box_model import BoxModelCheck
from hil.planning.distances import segment_box_dist2, segment_segment_dist2
from hil.planning.scene_objects import (ALL_LINKS, BEAM_LINKS, HOLDER_LINK, HULL_EXTRA_PAIRS, TABLE_LINKS, VARIANTS,
                                        ArmCapsule, Obstacle, unique_triples, as_xyz)
from drivers.robot_model import (JOINT_ORIGINS, LINK_CAPSULES, base_transform, capsule_frame, holder_capsules,
                                 holder_primitives, limits_for, self_collision_pairs, transform)

if TYPE_CHECKING:
    from hil.planning.hull_check import HullNarrowPhase

__all__ = ["PlanningScene", "scene_for", "Obstacle", "ArmCapsule", "VARIANTS", "HOLDER_LINK", "BEAM_LINKS"]

_CHUNK = 256  # configurations per valid_many batch in segment_valid
_EPS = 1e-12


def _link_name(link: int) -> str:
    return "holder" if link == HOLDER_LINK else f"link {link}"


def _fcl_tf(t: np.ndarray) -> fcl.Transform:
    return fcl.Transform(t[:3, :3], t[:3, 3])


# ---------------------------------------------------------------------------------------

class PlanningScene:
    """Collision-checking scene of the arm (capsules) in the lab for one scenario.

    Args:
        planning: the paddings, the beam size, the link geometry, the box-model check and the
            default variant (``planning.scene``).
        lab: the lab geometry and the robot base pose.
        robot: the robot model (its official joint limits).
        payload: the holder and sample (the holder's capsules).
        variant: "full", "table_only" or "table_only_no_beam"; default ``planning.scene``.
        extra_boxes: further axis-aligned obstacle boxes (lab frame, e.g. a fixture or a test
            obstacle), added to every variant and checked against every link, the base included.
        beam: False leaves the beam box out of the obstacles (the physical objects only: what
            a retreat after a reflex must not touch).

    Attributes: ``variant``; ``obstacles`` (``Obstacle``, the beam included when the variant
    has it); ``beam`` (the beam box, also for the variant without it); ``capsules``
    (``ArmCapsule``); ``q_min``, ``q_max`` (official limits, rad); ``base`` (lab-from-base 4x4).
    Not thread-safe (the fcl objects are moved in place): one scene per thread or process.
    """

    def __init__(self, planning: PlanningConfig, lab: LabConfig, robot: RobotConfig, payload: Payload,
                 variant: str | None = None, extra_boxes: Sequence[LabBox] = (), beam: bool = True):
        variant = planning.scene if variant is None else variant
        if variant not in VARIANTS:
            raise ValueError(f"planning scene variant {variant!r}: unknown, allowed: {', '.join(VARIANTS)}")
        self.variant = variant
        self.planning, self.lab, self.robot, self.payload = planning, lab, robot, payload
        #: the extra obstacle boxes it was built with
        self.extra_boxes: tuple[LabBox, ...] = tuple(extra_boxes)
        pl = planning
        self.link_padding_m = float(pl.link_padding_m)
        #: the box's own self-collision model, also kept clear (planning.box_model_check), or None
        self.box_model = (BoxModelCheck(lab, payload, pl.box_model_distance_m)
                          if pl.box_model_check else None)
        self.self_collision_padding_m = float(pl.self_collision_padding_m)
        self.robot_model = robot.model
        lim = limits_for(robot.model)
        self.q_min = np.array(lim.q_min, dtype=float)
        self.q_max = np.array(lim.q_max, dtype=float)
        self.base = base_transform(lab.robot_base_xyz_m, math.radians(lab.robot_base_yaw_deg))

        # -- obstacles -----------------------------------------------------------------
        x0, x1 = -lab.source_to_isocentre_m, lab.isocentre_to_detector_m
        by, bz = pl.beam_size_m
        pad = self.link_padding_m
        #: The beam box (also for the variant without it: ``in_beam`` still answers).
        self.beam = Obstacle("beam", "beam", (x1 - x0, float(by), float(bz)), (0.5 * (x0 + x1), 0.0, 0.0),
                             BEAM_LINKS, pad)
        obstacles: list[Obstacle] = []
        for b in static_boxes(lab):
            if variant == "full" or b.kind == "table":
                links = TABLE_LINKS if b.kind == "table" else ALL_LINKS
                obstacles.append(Obstacle(b.name, b.kind, as_xyz(b.size_m), as_xyz(b.centre_m), links, pad))
        if variant in ("full", "table_only") and beam:
            obstacles.append(self.beam)
        names = {o.name for o in obstacles}
        for b in extra_boxes:
            if b.name in names:
                raise ValueError(f"extra box {b.name!r}: the scene already has an object of that name")
            names.add(b.name)
            obstacles.append(Obstacle(b.name, b.kind, as_xyz(b.size_m), as_xyz(b.centre_m), ALL_LINKS, pad))
        self.obstacles: tuple[Obstacle, ...] = tuple(obstacles)

        # -- the arm -------------------------------------------------------------------
        caps: list[ArmCapsule] = []
        for link in sorted(LINK_CAPSULES):
            items = LINK_CAPSULES[link]
            for i, (p0, p1, r) in enumerate(items):
                caps.append(ArmCapsule(f"link{link}_capsule{i}", link, as_xyz(p0), as_xyz(p1), float(r)))
        for i, (p0, p1, r) in enumerate(holder_capsules(payload.holder, payload.sample)):
            caps.append(ArmCapsule(f"holder_capsule{i}", HOLDER_LINK, as_xyz(p0), as_xyz(p1), float(r)))
        self.capsules: tuple[ArmCapsule, ...] = tuple(caps)
        n = len(caps)
        self._cap_link = np.array([c.link for c in caps])
        p0s = np.array([c.p0_m for c in caps])
        p1s = np.array([c.p1_m for c in caps])
        pts = np.ones((n, 4, 3))  # homogeneous p0, p1, midpoint per capsule, in the link frame
        pts[:, :3, 0], pts[:, :3, 1], pts[:, :3, 2] = p0s, p1s, 0.5 * (p0s + p1s)
        self._cap_pts = pts
        self._cap_local = np.array([capsule_frame(a, b) for a, b in zip(p0s, p1s, strict=True)])  # (n, 4, 4)
        radius = np.array([c.radius_m for c in caps])
        self._r_obs = radius + pad
        hulls = pl.link_geometry == "hulls"
        # capsules: each inflated by the padding (2 x padding apart); with hulls the capsules are
        # the broad phase of a padding between the parts: half of it on each
        self._r_self = radius + (0.5 if hulls else 1.0) * self.self_collision_padding_m
        half_len = 0.5 * np.linalg.norm(p1s - p0s, axis=1)

        # kinematics: origins with the base folded into joint 1's origin. O_k Rz(q) is linear in
        # (cos q, sin q): O_k Rz(q) = K0_k + cos q K1_k + sin q K2_k.
        origins = np.array([transform(x, r) for x, r in JOINT_ORIGINS])
        origins[0] = self.base @ origins[0]
        self._o01 = origins[:7, :, :2].copy()  # columns rotated by the joint angle
        self._o23 = origins[:7, :, 2:].copy()
        self._o_flange = origins[7].copy()
        rz_c, rz_s = np.diag([1.0, 1.0, 0.0, 0.0]), np.zeros((4, 4))
        rz_s[0, 1], rz_s[1, 0] = -1.0, 1.0
        self._k0 = origins[:7] @ np.diag([0.0, 0.0, 1.0, 1.0])
        self._k12 = np.stack([(origins[:7] @ rz_c).reshape(7, 16), (origins[:7] @ rz_s).reshape(7, 16)], axis=1)
        self._phase = np.array([0.0, math.pi / 2])  # cos(q - pi/2) = sin q
        self._p_init = np.empty((9, 4, 4))
        self._p_init[0] = np.eye(4)  # link 0's capsule points are stored in the lab frame
        self._p_init[8] = self._o_flange
        link0 = self._cap_link == 0
        self._cap_pts[link0] = self.base @ self._cap_pts[link0]
        self._cap_local[link0] = self.base @ self._cap_local[link0]

        # fcl objects: three capsule sets (obstacle padding, self padding, none) and the boxes
        def capsule_objects(radii: np.ndarray) -> list[fcl.CollisionObject]:
            return [fcl.CollisionObject(fcl.Capsule(float(r), float(2 * h)), fcl.Transform())
                    for r, h in zip(radii, half_len, strict=True)]
        self._fc_obs = capsule_objects(self._r_obs)
        self._fc_self = capsule_objects(self._r_self)
        self._fc_bare = capsule_objects(radius)
        self._fc_box = [self._box_object(o) for o in self.obstacles]
        #: the exact narrow phase (planning.link_geometry = "hulls"), or None (capsules only)
        self.hulls: HullNarrowPhase | None = None
        if hulls:
            from hil.planning.hull_check import HullNarrowPhase

            self.hulls = HullNarrowPhase(np.array([o.lo for o in self.obstacles]).reshape(-1, 3),
                                         np.array([o.hi for o in self.obstacles]).reshape(-1, 3),
                                         holder_primitives(payload.holder, payload.sample))
        self._fc_beam = self._box_object(self.beam)
        self._creq = fcl.CollisionRequest()
        self._dreq = fcl.DistanceRequest(enable_signed_distance=True)

        # obstacle pairs: every (capsule, box) the rules ask for
        shoulder = (self.base @ np.array([*JOINT_ORIGINS[0][0], 1.0]))[:3]
        reach = self._capsule_reach(p0s, p1s) + self._r_obs
        all_pairs, hot_pairs = [], []
        for k, o in enumerate(self.obstacles):
            d_box = float(np.linalg.norm(np.maximum(np.maximum(o.lo - shoulder, shoulder - o.hi), 0.0)))
            for c, cap in enumerate(caps):
                if cap.link not in o.links:
                    continue
                all_pairs.append((c, k))
                if cap.link != 0 and d_box <= reach[c] + 1e-9:
                    hot_pairs.append((c, k))
        self._obs_pairs = np.array(all_pairs, dtype=int).reshape(-1, 2)
        hp = np.array(hot_pairs, dtype=int).reshape(-1, 2)
        self._hot_c, self._hot_k = hp[:, 0].copy(), hp[:, 1].copy()
        lo_b = np.array([o.lo for o in self.obstacles]).reshape(-1, 3)
        hi_b = np.array([o.hi for o in self.obstacles]).reshape(-1, 3)
        self._hot_lo = lo_b[self._hot_k]
        self._hot_hi = hi_b[self._hot_k]
        self._hot_lo_inf = self._hot_lo - self._r_obs[self._hot_c, None]  # boxes grown by the padded radius
        self._hot_hi_inf = self._hot_hi + self._r_obs[self._hot_c, None]
        self._hot_r2 = self._r_obs[self._hot_c] ** 2

        # self pairs
        link_pairs = set(self_collision_pairs()) | (set(HULL_EXTRA_PAIRS) if hulls else set())
        #: the link pairs checked for self-collision (8 = holder)
        self.self_pairs: tuple[tuple[int, int], ...] = tuple(sorted(link_pairs))
        sp = [(i, j) for i in range(n) for j in range(i + 1, n)
              if (min(caps[i].link, caps[j].link), max(caps[i].link, caps[j].link)) in link_pairs]
        spa = np.array(sp, dtype=int).reshape(-1, 2)
        self._self_i, self._self_j = spa[:, 0].copy(), spa[:, 1].copy()
        rsum = self._r_self[self._self_i] + self._r_self[self._self_j]
        self._self_r2 = rsum ** 2
        self._self_diff = np.zeros((len(spa), n))  # midpoint differences of the pairs, as one product
        self._self_diff[np.arange(len(spa)), self._self_i] = 1.0
        self._self_diff[np.arange(len(spa)), self._self_j] = -1.0
        self._self_bound2 = (rsum + half_len[self._self_i] + half_len[self._self_j]) ** 2

        # the base does not move: its obstacle pairs are decided once
        frames0 = self._frames1(np.zeros(7))
        self._place(self._fc_obs, frames0, [c for c in range(n) if caps[c].link == 0])
        self._static_hits = [f"{_link_name(0)} ({caps[c].name}) vs {self.obstacles[k].name}"
                             for c, k in all_pairs if caps[c].link == 0
                             and fcl.collide(self._fc_obs[c], self._fc_box[k], self._creq) > 0]

    # -- construction helpers --------------------------------------------------------------
    @staticmethod
    def _box_object(o: Obstacle) -> fcl.CollisionObject:
        return fcl.CollisionObject(fcl.Box(*o.size_m), fcl.Transform(np.eye(3), np.array(o.centre_m, dtype=float)))

    def _capsule_reach(self, p0s: np.ndarray, p1s: np.ndarray) -> np.ndarray:
        """Per capsule, a bound (m) on the distance of its axis from the shoulder (frame 1's
        origin) over all configurations: the chain of joint-origin offsets from the shoulder to
        the capsule's frame plus its farther end point (triangle inequality)."""
        lengths = [float(np.linalg.norm(xyz)) for xyz, _ in JOINT_ORIGINS]  # frame m+1's origin in frame m
        out = np.empty(len(p0s))
        for c, (a, b) in enumerate(zip(p0s, p1s, strict=True)):
            k = int(self._cap_link[c])
            chain = lengths[0] if k == 0 else sum(lengths[1:k])
            out[c] = chain + max(float(np.linalg.norm(a)), float(np.linalg.norm(b)))
        return out

    # -- kinematics ------------------------------------------------------------------------
    def _frames(self, qs: np.ndarray) -> np.ndarray:
        """(N, 9, 4, 4) lab-frame transforms of link1..link7 and the flange (index 1..8) for
        (N, 7) joint positions, rad; index 0 is the identity (link 0's capsules are stored in
        the lab frame, the base does not move)."""
        n = qs.shape[0]
        c = np.cos(qs)[..., None]
        s = np.sin(qs)[..., None]
        loc = np.empty((n, 7, 4, 4))
        loc[..., 0] = self._o01[..., 0] * c + self._o01[..., 1] * s
        loc[..., 1] = self._o01[..., 1] * c - self._o01[..., 0] * s
        loc[..., 2:] = self._o23
        out = np.empty((n, 9, 4, 4))
        out[:, 0] = np.eye(4)
        f = loc[:, 0]
        out[:, 1] = f
        for k in range(1, 7):
            f = f @ loc[:, k]
            out[:, k + 1] = f
        out[:, 8] = f @ self._o_flange
        return out

    def _frames1(self, q: np.ndarray) -> np.ndarray:
        """``_frames`` for one configuration (7,) rad -> (9, 4, 4), as a prefix-product scan
        (3 batched products instead of 7 sequential ones: fewer numpy calls)."""
        cs = np.cos(q[:, None] - self._phase)
        p = self._p_init.copy()
        chain = p[1:]
        chain[:7] = self._k0 + (cs[:, None, :] @ self._k12).reshape(7, 4, 4)
        chain[1:] = chain[:-1] @ chain[1:]
        chain[2:] = chain[:-2] @ chain[2:]
        chain[4:] = chain[:-4] @ chain[4:]
        return p

    def _place(self, objects: list, frames: np.ndarray, caps: Iterable[int]) -> None:
        for c in caps:
            objects[c].setTransform(_fcl_tf(frames[self._cap_link[c]] @ self._cap_local[c]))

    def _check_q(self, q) -> np.ndarray:
        q = np.asarray(q, dtype=float)
        if q.shape != (7,):
            raise ValueError(f"a configuration is 7 joint positions (rad), got shape {q.shape}")
        return q

    # -- validity ------------------------------------------------------------------------
    def within_limits(self, q) -> bool:
        """Whether every joint of q (rad) is within the official limits, bounds included."""
        q = self._check_q(q)
        return bool(((q >= self.q_min) & (q <= self.q_max)).all())  # NaN fails

    def is_valid(self, q) -> bool:
        """Whether q (7 joint positions, rad) is within the official limits and collision-free
        (padded capsules against the obstacles, padded self-collision pairs)."""
        q = np.asarray(q, dtype=float)
        if q.shape != (7,):
            raise ValueError(f"a configuration is 7 joint positions (rad), got shape {q.shape}")
        if not ((q >= self.q_min) & (q <= self.q_max)).all() or self._static_hits:
            return False
        if self.box_model is not None and not self.box_model.valid_many(q[None])[0]:
            return False
        # with hulls the capsules enclose them: what the capsules clear is clear, the rest is
        # decided exactly (same rules as valid_many)
        return self._capsules_clear(q) or (self.hulls is not None and bool(self.valid_many(q[None])[0]))

    def _capsules_clear(self, q: np.ndarray) -> bool:
        """Whether the padded capsules at q (rad, within limits) are clear of the obstacles and
        of each other (every self pair of the scene)."""
        frames = self._frames1(q)
        pts = frames[self._cap_link] @ self._cap_pts  # (n, 4, 3): p0, p1, mid
        a, b = pts[:, :3, 0], pts[:, :3, 1]
        hc = self._hot_c
        flag = ((np.minimum(a, b)[hc] < self._hot_hi_inf) & (np.maximum(a, b)[hc] > self._hot_lo_inf)).all(1)
        if flag.any():
            for i in np.flatnonzero(flag):
                c = hc[i]
                obj = self._fc_obs[c]
                obj.setTransform(_fcl_tf(frames[self._cap_link[c]] @ self._cap_local[c]))
                if fcl.collide(obj, self._fc_box[self._hot_k[i]], self._creq) > 0:
                    return False
        d = self._self_diff @ pts[:, :3, 2]
        flag = (d * d).sum(1) < self._self_bound2
        if flag.any():
            placed = set()
            for p in np.flatnonzero(flag):
                i, j = self._self_i[p], self._self_j[p]
                for c in (i, j):
                    if c not in placed:
                        self._fc_self[c].setTransform(_fcl_tf(frames[self._cap_link[c]] @ self._cap_local[c]))
                        placed.add(c)
                if fcl.collide(self._fc_self[i], self._fc_self[j], self._creq) > 0:
                    return False
        return True

    def _hull_phase(self) -> HullNarrowPhase:
        """The exact narrow phase; only called with link hulls (the capsules-only scene never needs it)."""
        if self.hulls is None:
            raise RuntimeError("PlanningScene: an exact hull check without link hulls (planning.link_geometry "
                               "is not 'hulls')")
        return self.hulls

    def _exact_obstacles(self, frames: np.ndarray, rows, caps, boxes, bad: np.ndarray) -> None:
        """Exact checks of the (row, capsule, box) entries the capsules could not clear:
        ``bad[row]`` where the link's hulls (the holder's primitives) come closer to the box
        than its padding."""
        hulls = self._hull_phase()
        r, lk, k = unique_triples(rows, self._cap_link[caps], boxes)
        pad = np.array([o.padding_m for o in self.obstacles])[k]
        ok = hulls.clear_of_boxes(frames[r, lk], lk, k, pad)
        bad[r[~ok]] = True

    def _exact_self(self, frames: np.ndarray, qs: np.ndarray, rows, caps_i, caps_j, bad: np.ndarray) -> None:
        """Exact checks of the self pairs the capsules could not clear: ``bad[row]`` where two
        parts (link hulls, the holder's primitives) come closer than the self-collision padding
        (``qs``: the rows' configurations, rad)."""
        hulls = self._hull_phase()
        rows, li, lj = unique_triples(rows, self._cap_link[caps_i], self._cap_link[caps_j])
        pad = self.self_collision_padding_m
        p57 = (li == 5) & (lj == 7)
        r = rows[p57]
        ok = hulls.links57_clear(qs[r, 5], qs[r, 6], frames[r, 5], frames[r, 7], pad)
        bad[r[~ok]] = True
        r, li, lj = rows[~p57], li[~p57], lj[~p57]
        fi, fj = frames[r, li], frames[r, lj]
        fi[li == 0] = self.base  # link 0's frame slot holds the identity (its capsules are lab-frame)
        ok = hulls.pairs_clear(fi, li, fj, lj, pad)
        bad[r[~ok]] = True

    def _hot(self, skip_obstacle_links: Sequence[int]) -> tuple:
        """The obstacle pairs to check (capsule, box, box bounds, grown bounds, squared
        radius), without those of the links in ``skip_obstacle_links``; remembered per set."""
        key = tuple(sorted(set(int(k) for k in skip_obstacle_links)))
        cache = self.__dict__.setdefault("_hot_cache", {})
        if key not in cache:
            keep = ~np.isin(self._cap_link[self._hot_c], key)
            cache[key] = (self._hot_c[keep], self._hot_k[keep], self._hot_lo[keep], self._hot_hi[keep],
                          self._hot_lo_inf[keep], self._hot_hi_inf[keep], self._hot_r2[keep])
        return cache[key]

    def valid_many(self, qs, skip_obstacle_links: Sequence[int] = ()) -> np.ndarray:
        """``is_valid`` for many configurations at once: (N, 7) rad -> (N,) bool.

        Same rules and broad phase as ``is_valid``; the pairs the broad phase cannot clear are
        decided by the exact numpy distances (``segment_box_dist2``, ``segment_segment_dist2``)
        and, with hulls, by ``HullNarrowPhase``. ``skip_obstacle_links``: links (8 = holder)
        whose clearance of the lab objects and beam the caller has already decided for these
        configurations with ``links_clear`` (the same rules); they are still checked for
        self-collision. Used by the complete IK search, whose candidates all passed
        ``links_clear`` for links 6, 7 and the holder.
        """
        qs = np.asarray(qs, dtype=float)
        if qs.ndim != 2 or qs.shape[1] != 7:
            raise ValueError(f"configurations are (N, 7) joint positions (rad), got shape {qs.shape}")
        ok = ((qs >= self.q_min) & (qs <= self.q_max)).all(axis=1)
        if self._static_hits or not ok.any():
            return np.zeros(len(qs), dtype=bool)
        idx = np.flatnonzero(ok)
        frames = self._frames(qs[idx])
        pts = frames[:, self._cap_link] @ self._cap_pts  # (N, n, 4, 3)
        a, b = pts[..., :3, 0], pts[..., :3, 1]
        hc, hk, h_lo, h_hi, h_lo_inf, h_hi_inf, h_r2 = self._hot(skip_obstacle_links)
        flag = ((np.minimum(a, b)[:, hc] < h_hi_inf) & (np.maximum(a, b)[:, hc] > h_lo_inf)).all(2)
        ni, qi = np.nonzero(flag)
        bad = np.zeros(len(idx), dtype=bool)
        if len(ni):
            c = hc[qi]
            d2 = segment_box_dist2(a[ni, c], b[ni, c], h_lo[qi], h_hi[qi])
            hit = d2 <= h_r2[qi]
            if self.hulls is None:
                bad[ni[hit]] = True
            else:  # the capsule cannot clear it: the link's hull decides
                self._exact_obstacles(frames, ni[hit], c[hit], hk[qi[hit]], bad)
        d = self._self_diff @ pts[..., :3, 2]  # (N, P, 3)
        flag = np.einsum("npj,npj->np", d, d) < self._self_bound2
        flag[bad] = False
        ni, pi = np.nonzero(flag)
        if len(ni):
            i, j = self._self_i[pi], self._self_j[pi]
            d2 = segment_segment_dist2(a[ni, i], b[ni, i], a[ni, j], b[ni, j])
            hit = d2 <= self._self_r2[pi]
            if self.hulls is None:
                bad[ni[hit]] = True
            else:
                self._exact_self(frames, qs[idx], ni[hit], i[hit], j[hit], bad)
        ok[idx[bad]] = False
        if self.box_model is not None and ok.any():
            keep = np.flatnonzero(ok)
            ok[keep[~self.box_model.valid_many(qs[keep])]] = False
        return ok

    def links_clear(self, links: Sequence[int], lab_from_link: np.ndarray) -> np.ndarray:
        """Whether the capsules of ``links`` (all fixed in one link frame, e.g. (7, 8): link 7
        and the holder, both on the flange's link), placed by that frame alone, are clear of
        the obstacles they are checked against: lab_from_link (R, 4, 4) -> (R,) bool.

        ``links[0]`` names the frame: for (7, 8) the poses are link 7's. A pose that fails
        fails ``valid_many`` for every configuration that puts the link there (the complete
        IK search drops such rolls and q7 values before solving). Same rules and exact numpy
        distances as ``valid_many``; self-collision is not part of it."""
        t = np.asarray(lab_from_link, dtype=float).reshape(-1, 4, 4)
        key = tuple(links)
        cache = self.__dict__.setdefault("_links_clear", {})
        if key not in cache:
            sel = np.isin(self._cap_link[self._obs_pairs[:, 0]], key)
            pairs = self._obs_pairs[sel]
            lo = np.array([o.lo for o in self.obstacles]).reshape(-1, 3)
            hi = np.array([o.hi for o in self.obstacles]).reshape(-1, 3)
            frame = key[0]
            # the holder's capsule points are given in the flange frame: link 7 @ O_flange
            to_frame = {frame: np.eye(4)}
            if frame == 7:
                to_frame[HOLDER_LINK] = self._o_flange
            bad = [c for c in pairs[:, 0] if int(self._cap_link[c]) not in to_frame]
            if bad:
                raise ValueError(f"links {key}: capsules of link {int(self._cap_link[bad[0]])} are not fixed in "
                                 f"link {frame}'s frame")
            caps, cap_of_pair = np.unique(pairs[:, 0], return_inverse=True)
            local = np.array([(to_frame[int(self._cap_link[c])] @ self._cap_pts[c])[:3, :2] for c in caps])
            r = self._r_obs[pairs[:, 0]]
            cache[key] = (local.reshape(-1, 3, 2), cap_of_pair.reshape(-1), lo[pairs[:, 1]], hi[pairs[:, 1]],
                          r ** 2, lo[pairs[:, 1]] - r[:, None], hi[pairs[:, 1]] + r[:, None],
                          self._cap_link[pairs[:, 0]], pairs[:, 1], frame)
        local, cap_of_pair, lo, hi, r2, lo_inf, hi_inf, pair_link, pair_box, frame = cache[key]
        ok = np.ones(len(t), dtype=bool)
        if len(local) == 0:
            return ok
        pts = t[:, None, :3, :3] @ local[None] + t[:, None, :3, 3:]  # (R, C, 3, 2): p0, p1 per capsule
        a, b = pts[..., 0][:, cap_of_pair], pts[..., 1][:, cap_of_pair]  # (R, P, 3)
        # broad phase: the segment's bounding box against the box grown by the padded radius
        near = ((np.minimum(a, b) < hi_inf) & (np.maximum(a, b) > lo_inf)).all(axis=2)  # (R, P)
        ri, pi = np.nonzero(near)
        if len(ri):
            d2 = segment_box_dist2(a[ri, pi], b[ri, pi], lo[pi], hi[pi])
            hit = d2 <= r2[pi]
            if self.hulls is None:
                ok[ri[hit]] = False
            else:  # the link's hulls (the holder's primitives) decide what its capsule cannot clear
                r_, lk, k = unique_triples(ri[hit], pair_link[pi[hit]], pair_box[pi[hit]])
                fr = t[r_] @ np.where((lk == HOLDER_LINK)[:, None, None], self._o_flange, np.eye(4))
                pad = np.array([o.padding_m for o in self.obstacles])[k]
                ok[r_[~self.hulls.clear_of_boxes(fr, lk, k, pad)]] = False
        return ok

    def segment_valid(self, q0, q1, step_rad: float) -> bool:
        """Whether the straight joint line from q0 to q1 (rad) is valid at configurations no
        more than ``step_rad`` apart in the max-norm (rad), both end points included.

        A coarse, evenly spread subset of the configurations is checked first (most invalid
        lines fail there), then the rest in batches.
        """
        q0, q1 = self._check_q(q0), self._check_q(q1)
        if not step_rad > 0.0:
            raise ValueError(f"step_rad must be > 0 rad, got {step_rad!r}")
        span = float(np.max(np.abs(q1 - q0)))
        n = max(1, math.ceil(span / step_rad))  # intervals
        s = np.arange(n + 1) / n
        stride = max(1, n // 32)
        first = np.zeros(n + 1, dtype=bool)
        first[::stride] = True
        first[-1] = True
        for part in (np.flatnonzero(first), np.flatnonzero(~first)):
            for k in range(0, len(part), _CHUNK):
                sk = s[part[k:k + _CHUNK]]
                if not self.valid_many(q0 + sk[:, None] * (q1 - q0)).all():
                    return False
        return True

    def in_beam(self, q) -> bool:
        """Whether any arm link 1..7 (unpadded capsules) intersects the beam box at q (rad).

        Answers for every variant, also the one without the beam as an obstacle."""
        q = self._check_q(q)
        frames = self._frames1(q)
        for c, cap in enumerate(self.capsules):
            if cap.link in BEAM_LINKS:
                self._place(self._fc_bare, frames, (c,))
                if fcl.collide(self._fc_bare[c], self._fc_beam, self._creq) > 0:
                    return True
        return False

    # -- diagnostics -----------------------------------------------------------------------
    def first_collision(self, q) -> str | None:
        """A readable reason why q (rad) is invalid, or None when ``is_valid(q)``: the joint out
        of limits, or the first link (capsule) against the object or link it touches (with link
        hulls: the first capsule pair that the hulls do not clear either)."""
        q = self._check_q(q)
        if self.hulls is not None and self.is_valid(q):
            return None
        for i in range(7):
            if not self.q_min[i] <= q[i] <= self.q_max[i]:
                return (f"J{i + 1} = {q[i]:.4f} rad outside the official {self.robot_model} limits "
                        f"[{self.q_min[i]:.4f}, {self.q_max[i]:.4f}] rad")
        if self._static_hits:
            return self._static_hits[0] + " (the base does not move: every configuration is invalid)"
        frames = self._frames1(q)
        n = len(self.capsules)
        self._place(self._fc_obs, frames, range(n))
        self._place(self._fc_self, frames, range(n))
        for c, k in self._obs_pairs:
            if self._cap_link[c] != 0 and fcl.collide(self._fc_obs[c], self._fc_box[k], self._creq) > 0:
                cap, o = self.capsules[c], self.obstacles[k]
                what = "the X-ray beam box" if o.kind == "beam" else o.kind
                return f"{_link_name(cap.link)} ({cap.name}) vs {o.name} ({what}, padding {o.padding_m:g} m)"
        for i, j in zip(self._self_i, self._self_j, strict=True):
            if fcl.collide(self._fc_self[i], self._fc_self[j], self._creq) > 0:
                ci, cj = self.capsules[i], self.capsules[j]
                return (f"{_link_name(ci.link)} ({ci.name}) vs {_link_name(cj.link)} ({cj.name}): self-collision "
                        f"(padding {self.self_collision_padding_m:g} m each)")
        return None

    def clearance(self, q) -> float:
        """Smallest signed distance (m) at q (rad) between the padded capsules and the obstacles
        they are checked against, and between the padded capsules of every self pair;
        negative: penetration depth. Joint limits are not part of it. With link hulls
        (``planning.link_geometry``) it is still the capsules' value: a lower bound.

        Exact (numpy) wherever a capsule's axis is outside the other shape, where the signed
        distance is the axis distance minus the radii; fcl's signed distance (EPA) only where
        an axis enters a box. (fcl's GJK distance between a capsule and a box is only good to
        about 1e-4 m, its boolean collide to 1e-6 m.)"""
        q = self._check_q(q)
        frames = self._frames1(q)
        pts = frames[self._cap_link] @ self._cap_pts
        a, b = pts[:, :3, 0], pts[:, :3, 1]
        oc, ok = self._obs_pairs[:, 0], self._obs_pairs[:, 1]
        lo = np.array([o.lo for o in self.obstacles]).reshape(-1, 3)
        hi = np.array([o.hi for o in self.obstacles]).reshape(-1, 3)
        d_obs = np.sqrt(segment_box_dist2(a[oc], b[oc], lo[ok], hi[ok])) - self._r_obs[oc]
        for p in np.flatnonzero(d_obs <= -self._r_obs[oc] + _EPS):  # the axis is inside the box
            c, k = oc[p], ok[p]
            self._place(self._fc_obs, frames, (c,))
            d_obs[p] = min(fcl.distance(self._fc_obs[c], self._fc_box[k], self._dreq, fcl.DistanceResult()),
                           -self._r_obs[c])
        i, j = self._self_i, self._self_j
        d_self = np.sqrt(segment_segment_dist2(a[i], b[i], a[j], b[j])) - self._r_self[i] - self._r_self[j]
        return float(min(d_obs.min(initial=math.inf), d_self.min(initial=math.inf)))

    def capsule_segments(self, q) -> np.ndarray:
        """(n, 2, 3) end points in the lab frame (m) of every capsule (order of ``capsules``) at q (rad)."""
        q = self._check_q(q)
        pts = self._frames1(q)[self._cap_link] @ self._cap_pts
        return np.stack([pts[:, :3, 0], pts[:, :3, 1]], axis=1)

    # -- identity --------------------------------------------------------------------------
    def describe(self) -> list[dict]:
        """Canonical, JSON-serialisable description of the scene: every obstacle (name, kind,
        shape, dimensions, pose in the lab frame, padding, the links it is checked against),
        every arm capsule (in its link frame) and the robot (model, limits, base pose in the
        lab frame, self-collision pairs). Floats are rounded to 1e-9 (m, rad) so the list can be
        hashed; the order is fixed."""
        def r(v) -> list | float:
            a = np.asarray(v, dtype=float)
            return [round(float(x), 9) + 0.0 for x in a.ravel()] if a.ndim else round(float(a), 9) + 0.0
        out: list[dict] = [{
            "name": "robot", "kind": "robot", "shape": "chain", "model": self.robot_model,
            "dimensions": {"joint_origins": [{"xyz_m": r(x), "rpy_rad": r(rp)} for x, rp in JOINT_ORIGINS]},
            "pose": {"frame": "lab", "matrix": r(self.base)},
            "q_min_rad": r(self.q_min), "q_max_rad": r(self.q_max),
            "self_collision_pairs": [list(p) for p in self.self_pairs],
            "self_collision_padding_m": r(self.self_collision_padding_m),
            "variant": self.variant,
        }]
        for o in self.obstacles:
            out.append({"name": o.name, "kind": o.kind, "shape": "box", "dimensions": {"size_m": r(o.size_m)},
                        "pose": {"frame": "lab", "xyz_m": r(o.centre_m), "rotation": r(np.eye(3))},
                        "padding_m": r(o.padding_m), "links": list(o.links)})
        for c in self.capsules:
            out.append({"name": c.name, "kind": "arm", "shape": "capsule", "link": c.link,
                        "dimensions": {"radius_m": r(c.radius_m), "length_m": r(c.length_m)},
                        "pose": {"frame": "flange" if c.link == HOLDER_LINK else f"link{c.link}",
                                 "p0_m": r(c.p0_m), "p1_m": r(c.p1_m)},
                        "padding_m": r(self.link_padding_m),
                        "self_collision_padding_m": r(self.self_collision_padding_m)})
        if self.hulls is not None:  # the exact narrow phase decides: its geometry is part of the scene
            out.append({"name": "link_hulls", "kind": "arm", "shape": "convex_hulls",
                        "fingerprint": self.hulls.fingerprint,
                        "holder": [{"name": nm, "shape": "cylinder", "radius_m": r(rad), "length_m": r(ln),
                                    "pose": {"frame": "flange", "matrix": r(pose)}}
                                   for nm, rad, ln, pose in self.hulls.holder]})
        return out

    def __repr__(self) -> str:
        return (f"PlanningScene(variant={self.variant!r}, obstacles={[o.name for o in self.obstacles]}, "
                f"capsules={len(self.capsules)})")


def scene_for(scenario: Scenario, variant: str | None = None, extra_boxes: Sequence[LabBox] = (),
              beam: bool = True) -> PlanningScene:
    """The ``PlanningScene`` of a whole scenario: its ``planning``, ``lab``, ``robot`` and
    ``payload``; ``variant``, ``extra_boxes`` and ``beam`` as ``PlanningScene``."""
    return PlanningScene(scenario.planning, scenario.lab, scenario.robot, scenario.payload, variant,
                         extra_boxes, beam)
