"""The exact narrow phase of the planning scene: the arm's links as the convex hulls of their
meshes (``drivers.link_geometry``), checked with python-fcl.

The scene's capsules enclose every vertex of every link mesh, so they enclose the hulls: a
capsule that keeps its padding from an obstacle proves the link does too, and only the
pairs the capsules cannot clear come here. A link is valid against a lab object or the
beam box when the signed distance of every one of its convex pieces is at least the
padding; two links (or a link and the holder) when their distance is at least the
self-collision padding. The holder and sample are checked as their capsules (which bound
their primitives). python-fcl's GJK distance between convex shapes is good to about 1e-4 m
(the tests compare it with pybullet's closest points); the paddings are millimetres.

Lengths in m; ``frames`` are the scene's lab-frame link frames (9, 4, 4), 8 = flange.
"""

from __future__ import annotations

import hashlib

import fcl
import numpy as np

from drivers.link_geometry import hull_fcl, link_hulls

HOLDER_LINK = 8


def _tf(t: np.ndarray) -> fcl.Transform:
    return fcl.Transform(np.ascontiguousarray(t[:3, :3]), np.ascontiguousarray(t[:3, 3]))


class HullNarrowPhase:
    """Exact checks of link hulls against boxes and against each other.

    Args:
        boxes: the scene's fcl box objects (lab frame), indexed like its obstacles.
        holder_objects: capsule index -> fcl object of that holder capsule (bare radius), and
            ``holder_local`` its pose in the flange frame.
    """

    def __init__(self, boxes: list, holder_objects: dict, holder_local: dict):
        self.boxes = boxes
        self.pieces = {link: [fcl.CollisionObject(g, fcl.Transform()) for g in hull_fcl(link)] for link in range(8)}
        self.holder_objects, self.holder_local = holder_objects, holder_local
        self._req = fcl.DistanceRequest(enable_signed_distance=True)
        self._memo: dict = {}
        #: sha256 of every hull's vertices and faces: what the plans planned with them depend on
        self.fingerprint = hull_fingerprint()

    def _place_link(self, link: int, frame: np.ndarray) -> list:
        tf = _tf(frame)
        for obj in self.pieces[link]:
            obj.setTransform(tf)
        return self.pieces[link]

    def _objects(self, frames: np.ndarray, link: int, cap: int) -> list:
        """The placed objects of arm link ``link`` (its hull pieces) or of holder capsule ``cap``."""
        if link == HOLDER_LINK:
            obj = self.holder_objects[cap]
            obj.setTransform(_tf(frames[HOLDER_LINK] @ self.holder_local[cap]))
            return [obj]
        return self._place_link(link, frames[link])

    def distance(self, a: list, b: list) -> float:
        """Smallest signed distance between two lists of placed objects, m."""
        return min(fcl.distance(x, y, self._req, fcl.DistanceResult()) for x in a for y in b)

    def link_clear_of_box(self, frame: np.ndarray, link: int, box: int, padding_m: float) -> bool:
        """Whether arm link ``link`` at ``frame`` (lab) keeps ``padding_m`` (m) from box ``box``."""
        return self.link_box_distance(frame, link, box) >= padding_m

    def link_box_distance(self, frame: np.ndarray, link: int, box: int) -> float:
        """Signed distance (m) of arm link ``link`` placed at ``frame`` (lab) from box ``box``.

        Remembered per pose rounded to 1e-9 (m and rotation entries), far below fcl's accuracy:
        the complete IK search asks for the same link 7 pose for every q7 and branch of a roll,
        and the same link 6 pose for every branch of a (roll, q7) cell."""
        key = (link, box, np.round(frame[:3], 9).tobytes())
        d = self._memo.get(key)
        if d is None:
            if len(self._memo) > 200_000:
                self._memo.clear()
            d = self._memo[key] = self.distance(self._place_link(link, frame), [self.boxes[box]])
        return d

    def pair_distance(self, frames: np.ndarray, link_i: int, cap_i: int, link_j: int, cap_j: int) -> float:
        """Signed distance (m) between two parts of the arm at ``frames``: arm links as their
        hulls, the holder as capsule ``cap_*``."""
        if link_i == link_j:
            raise ValueError(f"link {link_i} against itself")
        return self.distance(self._objects(frames, link_i, cap_i), self._objects(frames, link_j, cap_j))


def hull_fingerprint() -> str:
    """sha256 (hex) over every link piece's vertices and faces (``link_hulls`` order)."""
    d = hashlib.sha256()
    for h in link_hulls():
        d.update(np.ascontiguousarray(h.vertices, dtype=np.float64).tobytes())
        d.update(np.ascontiguousarray(h.faces, dtype=np.int64).tobytes())
    return d.hexdigest()
