"""The exact narrow phase of the planning scene: the arm's links as the convex hulls of their
meshes (``drivers.link_geometry``), the holder as its primitives (``holder_primitives``:
solid cylinders), decided exactly, with python-fcl where numpy cannot decide.

The scene's capsules enclose every vertex of every link mesh and the holder's primitives, so
a capsule that keeps its padding from an obstacle proves the part does too; only the pairs
the capsules cannot clear come here. A part is valid against a lab object or the beam box
when its signed distance is at least the padding, two parts of the arm (a link, the
holder) when their distance is at least the self-collision padding.

How a batch is decided, cheapest first, every step exact in what it decides:

1. separating axis: the part's extent along a direction (the box's three axes; for two
   parts the line between their centres), from its hull vertices or, for a cylinder, its
   exact support function. A gap of at least the padding along any direction proves the
   Euclidean distance is at least the padding: clear.
2. a hull vertex within the padding of a box (or inside it) proves the hull comes closer:
   not clear.
3. the rest: python-fcl's signed distance (GJK/EPA on the hull pieces, the cylinders),
   good to about 1e-4 m (the tests compare it with pybullet's closest points); the paddings
   are millimetres. Box results are remembered per part pose (the complete IK search asks
   for the same link 7 pose for every q7 and branch of a roll).

Lengths in m; frames are lab-frame 4x4 transforms of the part's link (8: the flange).
"""

from __future__ import annotations

import hashlib

import fcl
import numpy as np

from drivers.link_bounds import PAIR_TABLE_STEP, coarse_vertices, inner_planes, pair_table
from drivers.link_geometry import hull_fcl, hulls_fingerprint, hulls_of

HOLDER_LINK = 8
_CHUNK = 256  # poses per numpy batch


def _tf(t: np.ndarray) -> fcl.Transform:
    return fcl.Transform(np.ascontiguousarray(t[:3, :3]), np.ascontiguousarray(t[:3, 3]))


class HullNarrowPhase:
    """Exact checks of the arm's parts against boxes and against each other.

    Args:
        box_lo, box_hi: (K, 3) corners of the scene's axis-aligned boxes (lab frame, m), in
            the order of its obstacles.
        holder: ``holder_primitives`` (name, radius m, length m, flange-frame 4x4 of the
            cylinder centre, z along the axis).
    """

    def __init__(self, box_lo: np.ndarray, box_hi: np.ndarray, holder) -> None:
        self.lo = np.asarray(box_lo, dtype=float).reshape(-1, 3)
        self.hi = np.asarray(box_hi, dtype=float).reshape(-1, 3)
        self.boxes = [fcl.CollisionObject(fcl.Box(*(h - lo)), fcl.Transform(np.eye(3), 0.5 * (h + lo)))
                      for lo, h in zip(self.lo, self.hi, strict=True)]
        self.pieces = {link: [fcl.CollisionObject(g, fcl.Transform()) for g in hull_fcl(link)] for link in range(8)}
        self.verts = {link: np.concatenate([h.vertices for h in hulls_of(link)]) for link in range(8)}
        self.centre = {link: v.mean(axis=0) for link, v in self.verts.items()}
        #: per link: a few hull vertices and how far the link can reach beyond their hull, m
        self.coarse = {link: coarse_vertices(link) for link in range(8)}
        #: per link: facet planes of inner hulls of its pieces (link frame)
        self.inner = {link: inner_planes(link) for link in range(8)}
        # per box: its core segment (the mid-line of its longest axis, face to face), lab, m
        long = (self.hi - self.lo).argmax(axis=1)
        mid = 0.5 * (self.lo + self.hi)
        self._core_a, self._core_b = mid.copy(), mid.copy()
        r = np.arange(len(mid))
        self._core_a[r, long], self._core_b[r, long] = self.lo[r, long], self.hi[r, long]
        self.holder = tuple(holder)
        self._cyl_local = np.array([p[3] for p in self.holder])  # (H, 4, 4)
        self._cyl_r = np.array([p[1] for p in self.holder])
        self._cyl_hl = np.array([0.5 * p[2] for p in self.holder])
        self.pieces[HOLDER_LINK] = [fcl.CollisionObject(fcl.Cylinder(float(r), float(ln)), fcl.Transform())
                                    for _, r, ln, _ in self.holder]
        self.centre[HOLDER_LINK] = self._cyl_local[:, :3, 3].mean(axis=0)
        self._req = fcl.DistanceRequest(enable_signed_distance=True)
        self._memo: dict = {}
        #: the link 5 - link 7 distance table (q6, q7)
        self.table57 = pair_table()
        #: sha256 of every hull's vertices and faces and the holder's primitives
        self.fingerprint = hull_fingerprint(self.holder)

    # -- placing --------------------------------------------------------------------------
    def _place(self, link: int, frame: np.ndarray) -> list:
        objs = self.pieces[link]
        if link == HOLDER_LINK:
            for obj, local in zip(objs, self._cyl_local, strict=True):
                obj.setTransform(_tf(frame @ local))
        else:
            tf = _tf(frame)
            for obj in objs:
                obj.setTransform(tf)
        return objs

    def _points(self, link: int, frames: np.ndarray, verts: np.ndarray | None = None) -> np.ndarray:
        """(m, n, 3) lab positions of a hull link's vertices (or of ``verts``, link frame) at
        ``frames`` (m, 4, 4)."""
        v = self.verts[link] if verts is None else verts
        return v @ frames[:, :3, :3].transpose(0, 2, 1) + frames[:, None, :3, 3]

    def _interval(self, link: int, frames: np.ndarray, u: np.ndarray):
        """Extent (lo, hi) of the part along directions ``u`` (m, 3), m: the support function
        of the hull vertices, or of the holder's cylinders (exact: centre +- half length
        |a.u| +- radius sqrt(|u|^2 - (a.u)^2))."""
        if link != HOLDER_LINK:
            s = (self._points(link, frames) @ u[:, :, None])[..., 0]
            return s.min(axis=1), s.max(axis=1)
        world = frames[:, None] @ self._cyl_local[None]  # (m, H, 4, 4)
        c = np.einsum("mhi,mi->mh", world[..., :3, 3], u)
        au = np.einsum("mhi,mi->mh", world[..., :3, 2], u)
        ext = self._cyl_hl * np.abs(au) + self._cyl_r * np.sqrt(np.maximum((u * u).sum(1)[:, None] - au * au, 0.0))
        return (c - ext).min(axis=1), (c + ext).max(axis=1)

    def distance(self, a: list, b: list) -> float:
        """Smallest signed distance between two lists of placed fcl objects, m."""
        return min(fcl.distance(x, y, self._req, fcl.DistanceResult()) for x in a for y in b)

    # -- against boxes ---------------------------------------------------------------------
    def box_distance(self, frame: np.ndarray, link: int, box: int) -> float:
        """Signed distance (m) of part ``link`` (its link frame ``frame``, lab) from box ``box``
        (fcl). Remembered per pose rounded to 1e-9 (m and rotation entries), far below fcl's
        accuracy."""
        key = (link, box, np.round(frame[:3], 9).tobytes())
        d = self._memo.get(key)
        if d is None:
            if len(self._memo) > 200_000:
                self._memo.clear()
            d = self._memo[key] = self.distance(self._place(link, frame), [self.boxes[box]])
        return d

    def clear_of_boxes(self, frames: np.ndarray, links: np.ndarray, boxes: np.ndarray,
                       padding_m: np.ndarray) -> np.ndarray:
        """Whether each part ``links[i]`` at ``frames[i]`` (lab 4x4 of its link frame; the
        flange's for the holder) keeps ``padding_m[i]`` (m) from box ``boxes[i]``: (M,) bool."""
        links, boxes = np.asarray(links, dtype=int), np.asarray(boxes, dtype=int)
        pad = np.broadcast_to(np.asarray(padding_m, dtype=float), links.shape)
        out = np.zeros(len(links), dtype=bool)
        eye = np.eye(3)
        for link in np.unique(links).tolist():
            sel = np.flatnonzero(links == link)
            for s in np.array_split(sel, max(1, -(-len(sel) // _CHUNK))):
                lo, hi, p, fr = self.lo[boxes[s]], self.hi[boxes[s]], pad[s], frames[s]
                if link == HOLDER_LINK:  # exact extents of the cylinders along the box axes
                    ext = [self._interval(link, fr, np.broadcast_to(eye[ax], (len(s), 3))) for ax in range(3)]
                    a_lo, a_hi = np.stack([e[0] for e in ext], axis=1), np.stack([e[1] for e in ext], axis=1)
                    clear = np.maximum(lo - a_hi, a_lo - hi).max(axis=1) >= p
                    hit = np.zeros_like(clear)
                else:  # the coarse vertices (their extent + delta bounds the link's)
                    cv, delta = self.coarse[link]
                    gap, near = self._box_gap(self._points(link, fr, cv), lo, hi, with_near=True)
                    clear = gap >= p + delta
                    # the coarse points are hull vertices: one within the padding decides too
                    hit = ~clear & ((near < p * p) | (near == 0.0))
                    o = np.flatnonzero(~clear & ~hit)
                    if len(o):  # the box's core segment through the link: they intersect
                        hit[o[self._core_inside(link, fr[o], boxes[s[o]])]] = True
                out[s[clear]] = True
                # the rest: fcl (cheaper than all vertices of a 2000-vertex link)
                for i in s[~clear & ~hit].tolist():
                    out[i] = self.box_distance(frames[i], link, int(boxes[i])) >= pad[i]
        return out

    def _core_inside(self, link: int, frames: np.ndarray, boxes: np.ndarray) -> np.ndarray:
        """Whether box ``boxes[i]``'s core segment passes through an inner hull of one of the
        link's pieces at ``frames[i]``: (m,) bool (then the link meets the box)."""
        rt = frames[:, :3, :3].transpose(0, 2, 1)
        a = (rt @ (self._core_a[boxes] - frames[:, :3, 3])[:, :, None])[..., 0]  # link frame
        b = (rt @ (self._core_b[boxes] - frames[:, :3, 3])[:, :, None])[..., 0]
        out = np.zeros(len(a), dtype=bool)
        for eq in self.inner[link]:
            na = a @ eq[:, :3].T + eq[:, 3]  # (m, F) > 0: outside that face
            nb = b @ eq[:, :3].T + eq[:, 3]
            with np.errstate(divide="ignore", invalid="ignore"):
                t = na / (na - nb)
            t_in = np.where((na > 0) & (nb <= 0), t, 0.0).max(axis=1)
            t_out = np.where((na <= 0) & (nb > 0), t, 1.0).min(axis=1)
            out |= ~((na > 0) & (nb > 0)).any(axis=1) & (t_in <= t_out)
        return out

    @staticmethod
    def _box_gap(pts: np.ndarray, lo: np.ndarray, hi: np.ndarray, with_near: bool = False):
        """Lower bound (m) of the distance between the convex hull of ``pts`` (m, n, 3) and
        the boxes [lo, hi] (m, 3): the largest gap along the box axes and along the line from
        the box to the vertex nearest to it (both separating-axis bounds). With ``with_near``
        also the squared distance (m^2) of that nearest vertex (an upper bound's square)."""
        a_lo, a_hi = pts.min(axis=1), pts.max(axis=1)
        gap = np.maximum(lo - a_hi, a_lo - hi).max(axis=1)
        off = np.maximum(lo[:, None] - pts, 0.0) - np.maximum(pts - hi[:, None], 0.0)  # box -> vertex, negated
        d2 = (off * off).sum(axis=2)
        k = d2.argmin(axis=1)
        near = d2[np.arange(len(k)), k]
        u = -off[np.arange(len(k)), k]
        n = np.sqrt(near)
        ok = n > 1e-12
        if ok.any():
            u = u[ok] / n[ok, None]
            centre, half = 0.5 * (lo[ok] + hi[ok]), 0.5 * (hi[ok] - lo[ok])
            box_hi = (u * centre).sum(1) + (np.abs(u) * half).sum(1)
            hull_lo = (pts[ok] @ u[:, :, None])[..., 0].min(axis=1)
            gap[ok] = np.maximum(gap[ok], hull_lo - box_hi)
        return (gap, near) if with_near else gap

    # -- between parts ---------------------------------------------------------------------
    def links57_clear(self, q6: np.ndarray, q7: np.ndarray, frames5: np.ndarray, frames7: np.ndarray,
                      padding_m: float) -> np.ndarray:
        """Whether links 5 and 7 are at least ``padding_m`` (m) apart at joint positions q6, q7
        (rad; ``frames5``/``frames7`` their lab frames for the undecided ones): (M,) bool.

        Their distance depends on q6 and q7 alone: the nearest node of the shipped table
        (``drivers.link_bounds.pair_table``, 1 degree) decides when it is farther from the
        padding than the distance can change between node and query (plus 2e-4 m for fcl's
        accuracy); fcl decides the rest."""
        t = self.table57
        i = np.clip(np.rint((q6 - t.q6[0]) / PAIR_TABLE_STEP).astype(int), 0, len(t.q6) - 1)
        j = np.clip(np.rint((q7 - t.q7[0]) / PAIR_TABLE_STEP).astype(int), 0, len(t.q7) - 1)
        d = t.dist[i, j]
        band = t.rho6 * np.abs(q6 - t.q6[i]) + t.rho7 * np.abs(q7 - t.q7[j]) + 2e-4
        out = d - band >= padding_m
        open_ = ~out & (d + band >= padding_m)
        for k in np.flatnonzero(open_).tolist():
            out[k] = self.distance(self._place(5, frames5[k]), list(self._place(7, frames7[k]))) >= padding_m
        return out

    def pairs_clear(self, frames_a: np.ndarray, links_a: np.ndarray, frames_b: np.ndarray, links_b: np.ndarray,
                    padding_m: float) -> np.ndarray:
        """Whether part ``links_a[i]`` at ``frames_a[i]`` and part ``links_b[i]`` at
        ``frames_b[i]`` (lab 4x4 of their link frames) are at least ``padding_m`` (m) apart:
        (M,) bool. Separating axes: the line between the parts' centres, then the line between
        their support points along it (coarse vertices); fcl decides the rest."""
        la, lb = np.asarray(links_a, dtype=int), np.asarray(links_b, dtype=int)
        out = np.zeros(len(la), dtype=bool)
        keys = la * 16 + lb
        for key in np.unique(keys).tolist():
            a, b = divmod(key, 16)
            s = np.flatnonzero(keys == key)
            fa, fb = frames_a[s], frames_b[s]
            u = (fb[:, :3, :3] @ self.centre[b] + fb[:, :3, 3]) - (fa[:, :3, :3] @ self.centre[a] + fa[:, :3, 3])
            clear = self._pair_gap(a, fa, b, fb, u, True) >= padding_m
            out[s[clear]] = True
            s = s[~clear]
            for i in s.tolist():
                out[i] = self.distance(self._place(a, frames_a[i]), list(self._place(b, frames_b[i]))) >= padding_m
        return out

    def _support_points(self, link: int, frames: np.ndarray, u: np.ndarray, coarse: bool):
        """Extent (lo, hi) of a part along ``u`` (m, 3; unit) in m, the point of it farthest
        along ``+u`` and along ``-u`` (lab, m), and how much the part may exceed that extent."""
        if link == HOLDER_LINK:
            lo, hi = self._interval(link, frames, u)
            c = frames[:, :3, :3] @ self.centre[link] + frames[:, :3, 3]
            return lo, hi, c, c, 0.0
        cv, delta = self.coarse[link] if coarse else (None, 0.0)
        pts = self._points(link, frames, cv)
        proj = (pts @ u[:, :, None])[..., 0]
        r = np.arange(len(u))
        return proj.min(1), proj.max(1), pts[r, proj.argmax(1)], pts[r, proj.argmin(1)], delta

    def _pair_gap(self, a: int, fa: np.ndarray, b: int, fb: np.ndarray, u: np.ndarray, coarse: bool) -> np.ndarray:
        """Lower bound (m) of the distance between parts a and b: the larger of the gaps along
        ``u`` (from a to b) and along the line between their support points on it."""
        best = np.full(len(u), -np.inf)
        for _ in range(2):
            u = u / np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-12)
            _, a_hi, a_top, _, da = self._support_points(a, fa, u, coarse)
            b_lo, _, _, b_bottom, db = self._support_points(b, fb, u, coarse)
            best = np.maximum(best, b_lo - a_hi - da - db)
            u = b_bottom - a_top
        return best


def hull_fingerprint(holder=()) -> str:
    """sha256 (hex) over every link piece's vertices and faces and the holder's primitives
    (radius, length, pose)."""
    d = hashlib.sha256(hulls_fingerprint().encode())
    for name, r, ln, pose in holder:
        d.update(name.encode())
        d.update(np.array([r, ln, *np.asarray(pose, dtype=float).ravel()]).tobytes())
    return d.hexdigest()
