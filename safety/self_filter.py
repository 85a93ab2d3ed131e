"""The arm's own body as capsules in the lab frame, and the self-filter of a point cloud.

Frames and units: the lab frame of ``drivers.config`` (origin at the isocentre, x along the
beam, z up), lengths in m, joint angles in rad. Link ids follow ``drivers.robot_model``:
0 = base (link0), 1..7 = link1..link7, 8 = the holder on the flange (gripper part and POM
cylinder; the sample sits inside the cylinder, so the holder capsules cover it too).

No simulator here: the geometry is ``LINK_CAPSULES`` and ``holder_capsules`` placed with
``forward_kinematics``, the same capsule model the controller box and the planner use.
"""

from __future__ import annotations

import math
from typing import Optional

import numpy as np

from drivers.config import LabConfig, Payload
from drivers.robot_model import (LINK_CAPSULES, base_transform, forward_kinematics, holder_capsules,
                                 holder_frames)

#: Link id of the holder (rigidly fixed to the flange, frame 8 of forward_kinematics).
HOLDER_LINK = 8


def segment_distances(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Euclidean distance of every point to every segment, m.

    Args:
        points: (N, 3) points, m.
        a, b: (C, 3) segment end points, m (a == b is a point).
    Returns:
        (N, C) distances, float64.

    Two matrix products do the work: with d = b - a and t the clipped projection parameter,
    |p - a - t d|^2 = |p|^2 - 2 p.a + |a|^2 - 2 t (p.d - a.d) + t^2 |d|^2. In double
    precision and lab coordinates of a few metres the cancellation costs about 1e-8 m.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    a = np.asarray(a, dtype=np.float64).reshape(-1, 3)
    d = np.asarray(b, dtype=np.float64).reshape(-1, 3) - a
    dd = np.einsum("ij,ij->i", d, d)
    ad = np.einsum("ij,ij->i", a, d)
    aa = np.einsum("ij,ij->i", a, a)
    pd = p @ d.T  # (N, C)
    pa = p @ a.T
    pp = np.einsum("ij,ij->i", p, p)[:, None]
    safe = np.where(dd > 1e-18, dd, 1.0)
    t = np.clip((pd - ad) / safe, 0.0, 1.0)
    t[:, dd <= 1e-18] = 0.0
    sq = pp - 2.0 * pa + aa - 2.0 * t * (pd - ad) + t * t * dd
    return np.sqrt(np.maximum(sq, 0.0))


class RobotBody:
    """The arm's link capsules (links 0..7) and the holder's capsules (link 8) in the lab frame.

    Args:
        lab: gives the robot base pose (``robot_base_xyz_m``, ``robot_base_yaw_deg``).
        payload: the holder and sample geometry (``Scenario.payload``).
    Attributes:
        base: (4, 4) lab-from-link0 transform.
        local: (n, 2, 3) capsule end points, each in its link's frame (link 8: the flange), m.
        radii: (n,) capsule radii, m.
        links: (n,) link id of each capsule (0..8).
    Raises:
        ValueError: if the holder capsules do not enclose the sample box (then the self-filter
            would see the sample as an intruder, and the look-ahead would miss it).
    """

    def __init__(self, lab: LabConfig, payload: Payload) -> None:
        self.lab = lab
        self.payload = payload
        self.base = base_transform(lab.robot_base_xyz_m, math.radians(lab.robot_base_yaw_deg))
        ends, radii, links = [], [], []
        for k in range(8):
            for p0, p1, r in LINK_CAPSULES[k]:
                ends.append((p0, p1))
                radii.append(r)
                links.append(k)
        for p0, p1, r in holder_capsules(payload.holder, payload.sample):
            ends.append((p0, p1))
            radii.append(r)
            links.append(HOLDER_LINK)
        self.local = np.array(ends, dtype=np.float64)
        self.radii = np.array(radii, dtype=np.float64)
        self.links = np.array(links, dtype=np.int64)
        for arr in (self.local, self.radii, self.links):
            arr.setflags(write=False)
        self.sample_margin_m = self._check_sample_enclosed()

    # ------------------------------------------------------------------ geometry
    def sample_corners_flange(self) -> np.ndarray:
        """(8, 3) corners of the sample box in the flange frame, m."""
        size = np.asarray(self.payload.sample.size_m, dtype=float)
        centre = holder_frames(self.payload.holder, self.payload.sample)["sample_centre"]
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float)
        local = signs * size / 2
        return local @ centre[:3, :3].T + centre[:3, 3]

    def _check_sample_enclosed(self) -> float:
        """The smallest depth (m, > 0) of the sample box's corners inside the holder capsules.

        A capsule is convex, so a box whose eight corners lie inside one capsule lies inside it
        entirely; the sample must sit inside a single holder capsule (the cylinder's).
        """
        corners = self.sample_corners_flange()
        sel = self.links == HOLDER_LINK
        d = segment_distances(corners, self.local[sel, 0], self.local[sel, 1]) - self.radii[sel]
        depth = -d.max(axis=0)  # per capsule: the worst corner's depth inside it
        best = float(depth.max())
        if best <= 0.0:
            raise ValueError(f"the holder capsules do not enclose the sample box: its worst corner is "
                             f"{-best * 1000:.1f} mm outside the best capsule; the self-filter would see "
                             f"the sample as an obstacle")
        return best

    def link_frames(self, q: np.ndarray) -> np.ndarray:
        """Lab-frame link frames, (9, 4, 4) for q (7,) or (K, 9, 4, 4) for q (K, 7), rad."""
        return forward_kinematics(np.asarray(q, dtype=float), self.base)

    def capsules_at(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The capsules in the lab frame at one or many configurations.

        Args:
            q: (7,) or (K, 7) joint positions, rad.
        Returns:
            ends: (n, 2, 3) (or (K, n, 2, 3)) capsule axis end points, m, lab frame;
            radii: (n,) radii, m; links: (n,) link ids (0..8; 8 = holder).
        """
        frames = self.link_frames(q)
        t = frames[..., self.links, :, :]  # (..., n, 4, 4)
        rot, trans = t[..., :3, :3], t[..., :3, 3]
        ends = np.einsum("...nij,nej->...nei", rot, self.local) + trans[..., None, :]
        return ends, self.radii, self.links

    def distances(self, points: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Signed distance of each point to the nearest capsule surface at ``q``.

        Args:
            points: (N, 3) points, m, lab frame.
            q: (7,) joint positions, rad.
        Returns:
            dist: (N,) m, distance to the nearest capsule surface, negative inside a capsule
            (exact for the capsule model); link: (N,) id of that capsule's link. For N = 0 both
            are empty.
        """
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        ends, radii, links = self.capsules_at(q)
        if len(pts) == 0:
            return np.empty(0), np.empty(0, dtype=np.int64)
        d = segment_distances(pts, ends[:, 0], ends[:, 1]) - radii
        i = np.argmin(d, axis=1)
        return d[np.arange(len(pts)), i], links[i]


class SelfFilter:
    """Removes the points of the arm's own body from a cloud.

    A point is the arm's own when it is within ``radius * scale + offset_m`` of any capsule
    axis segment, i.e. within a band of ``radius * (scale - 1) + offset_m`` outside the capsule
    surface (``band_m``). The band must cover the depth noise and the voxel quantisation of
    the arm's own points, and stay narrower than the closest approach an obstacle must still be
    seen at (and narrower than ``monitor.safety_distance_m``, or nothing is ever flagged at
    the surface).

    Args:
        body: the ``RobotBody``.
        offset_m: padding added to every capsule radius, m (>= 0).
        scale: factor on every capsule radius (>= 1).
    """

    def __init__(self, body: RobotBody, offset_m: float, scale: float) -> None:
        if offset_m < 0.0 or scale < 1.0:
            raise ValueError(f"self-filter offset_m = {offset_m} must be >= 0 and scale = {scale} >= 1")
        self.body = body
        self.offset_m = float(offset_m)
        self.scale = float(scale)
        self.filter_radii = body.radii * self.scale + self.offset_m
        self.filter_radii.setflags(write=False)

    @property
    def band_m(self) -> np.ndarray:
        """(n,) width of the removed band outside each capsule surface, m."""
        return self.filter_radii - self.body.radii

    def filter(self, points: np.ndarray, q: np.ndarray, ends: Optional[np.ndarray] = None) -> np.ndarray:
        """Mask of the points to keep (True: not the arm).

        Args:
            points: (N, 3) points, m, lab frame.
            q: (7,) joint positions, rad, at the time the points were seen.
            ends: optional (n, 2, 3) capsule end points at q (from ``body.capsules_at``), to
                skip the forward kinematics.
        Returns:
            (N,) bool, True for the points to keep.
        """
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        keep = np.ones(len(pts), dtype=bool)
        if len(pts) == 0:
            return keep
        if ends is None:
            ends = self.body.capsules_at(q)[0]
        # only points in the padded bounding box of the capsules can be the arm's
        lo = np.minimum(ends[:, 0], ends[:, 1]) - self.filter_radii[:, None]
        hi = np.maximum(ends[:, 0], ends[:, 1]) + self.filter_radii[:, None]
        lo, hi = lo.min(axis=0), hi.max(axis=0)
        x, y, z = np.ascontiguousarray(pts.T)
        idx = np.flatnonzero((x >= lo[0]) & (x <= hi[0]) & (y >= lo[1]) & (y <= hi[1]) & (z >= lo[2]) & (z <= hi[2]))
        if len(idx):
            d = segment_distances(pts[idx], ends[:, 0], ends[:, 1])
            keep[idx] = ~np.any(d <= self.filter_radii, axis=1)
        return keep
