"""The controller box's own self-collision model, as the planner can check it.

The box checks Franka's published self-collision volumes (``drivers.franka_volumes``) plus
the holder, not the planner's link geometry, so a plan valid for the planner can trip the
box where the two models disagree (the paper lost 4.6 % and 1.4 % of its way-points to that).
With ``planning.box_model_check`` the planning scene also keeps every configuration clear on
the box's model: each volume's radius plus ``planning.box_model_distance_m`` (the box's own
safety distance plus a margin for the command extrapolation the box looks at; the default
15 mm is the box's 10 mm plus 5 mm, about what 5 ms at full joint speed moves a link).

Lengths in m, configurations (7,) or (N, 7) rad.
"""

from __future__ import annotations

import math

import numpy as np

from drivers.config import LabConfig, Payload
from drivers.franka_volumes import BOX_SELF_COLLISION_PAIRS, franka_sc_segments
from drivers.robot_model import base_transform, forward_kinematics, holder_capsules
from hil.planning.distances import segment_segment_dist2

HOLDER_LINK = 8


class BoxModelCheck:
    """Whether configurations keep the box's self-collision volumes apart.

    Args:
        lab: the lab config (robot base pose).
        payload: the holder and sample (the holder's capsules are checked as the box does).
        distance_m: added to every radius, m (two volumes closer than twice it fail).
    """

    def __init__(self, lab: LabConfig, payload: Payload, distance_m: float):
        if not distance_m >= 0.0:
            raise ValueError(f"distance_m = {distance_m!r}: must be >= 0 m")
        self.base = base_transform(lab.robot_base_xyz_m, math.radians(lab.robot_base_yaw_deg))
        caps = [(link, p0, p1, r) for link, p0, p1, r, _ in franka_sc_segments(distance_m)]
        caps += [(HOLDER_LINK, np.asarray(p0, float), np.asarray(p1, float), r + distance_m)
                 for p0, p1, r in holder_capsules(payload.holder, payload.sample)]
        self.links = np.array([c[0] for c in caps])
        pts = np.ones((len(caps), 4, 2))
        pts[:, :3, 0] = [c[1] for c in caps]
        pts[:, :3, 1] = [c[2] for c in caps]
        self._pts = pts
        radius = np.array([c[3] for c in caps])
        pairs = set(BOX_SELF_COLLISION_PAIRS)
        ij = [(i, j) for i in range(len(caps)) for j in range(i + 1, len(caps))
              if (min(self.links[i], self.links[j]), max(self.links[i], self.links[j])) in pairs]
        self._i = np.array([p[0] for p in ij])
        self._j = np.array([p[1] for p in ij])
        self._r2 = (radius[self._i] + radius[self._j]) ** 2
        self.distance_m = float(distance_m)

    def valid_many(self, qs: np.ndarray) -> np.ndarray:
        """(N, 7) rad -> (N,) bool: no checked pair of the box's volumes closer than the sum of
        their grown radii."""
        qs = np.asarray(qs, dtype=float).reshape(-1, 7)
        if len(qs) == 0:
            return np.zeros(0, dtype=bool)
        frames = forward_kinematics(qs, self.base)[:, self.links]  # (N, C, 4, 4)
        ends = frames @ self._pts  # (N, C, 4, 2)
        a, b = ends[..., :3, 0], ends[..., :3, 1]
        n, p = len(qs), len(self._i)
        d2 = segment_segment_dist2(a[:, self._i].reshape(-1, 3), b[:, self._i].reshape(-1, 3),
                                   a[:, self._j].reshape(-1, 3), b[:, self._j].reshape(-1, 3)).reshape(n, p)
        return ~(d2 < self._r2).any(axis=1)
