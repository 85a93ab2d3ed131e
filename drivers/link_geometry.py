"""The Panda's links as exact convex geometry: the convex hulls of their meshes.

One shared description of the arm's shape for the planner, the box, the pybullet lab and
the monitor. Link k (0 = base .. 7) is the mesh that pybullet_data's
``franka_panda/panda.urdf`` draws for ``panda_link{k}`` (its ``<visual>``), expressed in
the link's own frame, the frames of ``drivers.robot_model.forward_kinematics``, and
replaced by its convex hull, or by the hulls of 2-3 pieces where a single hull bridges a
deep concave corner (see "Decomposition").

**Use.** ``link_hulls()`` gives every piece (``Hull``: link, piece, vertices, outward
triangles, volume) in link frames; ``hulls_of(k)`` the pieces of link k; ``hull_fcl(k)``
their ``fcl.Convex`` geometries (built once per process and shared). For collision
checks at configurations q: ``ArmHulls()`` holds one ``fcl.CollisionObject`` per piece and
``place(forward_kinematics(q, base))`` (or ``at(q, base)``) moves them all, so many
configurations cost one transform update per piece each; ``placed_objects(frames)`` builds
fresh objects for one or N configurations when they must coexist. ``link_reach()`` bounds
how far a point of each link is from its frame origin (for lever-arm bounds);
``placed_vertices`` gives the vertices in the lab frame (numpy, batched).

**Meshes.** pybullet_data has no ``meshes/visual/link0.obj`` nor ``link7.obj``: its URDF
draws link 0 and link 7 with ``meshes/collision/link0.obj`` and ``link7.obj``, so those are
used (the simplified shapes; both are convex). Links 1..6 use ``meshes/visual/linkK.obj``.
Every ``<visual>`` of the URDF has the identity origin and no scale (a test checks that
the transform applied here is the URDF's, whatever it is).

**Hulls.** ``scipy.spatial.ConvexHull`` (Qhull) of the mesh vertices: the hull's vertices
are mesh vertices, its triangles face outward (counter-clockwise seen from outside). The
hulls are computed by ``compute_hulls`` (about 2 s, mostly parsing 9 MB of OBJ text) and
cached in ``link_hulls.npz`` next to this module, with a fingerprint of the URDF, the
meshes and the split planes; ``write_cache`` regenerates it, and a test checks that the
file equals a fresh computation. Without the file ``link_hulls`` computes the hulls.
Reading the cache needs neither scipy nor pybullet_data (the application may use this
module without importing the simulator's packages).

**Decomposition.** A single hull bridges every concave corner of a link: links 1..4 are
L shapes (two joint housings at right angles; the hull stands up to 35 mm off the mesh in
the inner corner), link 5 (the forearm) is a C shape whose hull fills the pocket between the
joint-6 housing and the elbow end, where link 6's arm and link 7 go when the wrist folds
(70 mm off the mesh there). Such links are split by planes (``SPLIT_PLANES``, link frame)
into at most three pieces, each piece hulled. A triangle that crosses a plane goes to both
sides, so every mesh triangle lies in one piece's hull, the union of the piece hulls contains
the mesh, and the hull vertices are still mesh vertices. The planes were chosen by a small
search (normals along the axes and the (1, 1), (1, 2), (2, 1) diagonals of each coordinate
plane, offsets every 5 mm, the 25 splits of least hull volume compared by coarseness,
offsets then rounded to 1 mm), except link 5's first plane, set by inspection to cut off
the joint-6 housing (z >= -0.055 m), and a link is split again only if that lowers its
coarseness by more than 3 mm: links 1..4 in two pieces, link 5 in three (the housing, the
neck, the elbow end), link 6 stays whole (no plane improves it), links 0 and 7 are convex
already.

**Measured** (``measure_link``; hull volume = the sum over pieces; mesh volume by the
divergence theorem where the mesh is closed, i.e. every edge shared by exactly two
oppositely oriented triangles; coarseness = the largest distance from a point on the
boundary of the union of the link's piece hulls to the mesh surface, at random surface
points about 2 mm apart, exact at those points; "one hull" = without ``SPLIT_PLANES``):

====  ===================  ======  ==============  =================  ==============  ==========  ================
link  mesh                 pieces  hull vertices   hull volume (cm3)  mesh (cm3)      hull/mesh   coarseness (mm)
                                                   one hull -> used                   volume      one hull -> used
====  ===================  ======  ==============  =================  ==============  ==========  ================
0     collision/link0.obj  1       102             2996.5             closed, 2996.5  1.000       0.1
1     visual/link1.obj     2       796 + 1500      2987.5 -> 2594.6   closed, 2293.3  1.131       34.8 -> 11.3
2     visual/link2.obj     2       1549 + 817      3014.4 -> 2592.8   closed, 2312.3  1.121       35.0 -> 11.5
3     visual/link3.obj     2       751 + 1206      2340.1 -> 2192.9   open            --          33.4 -> 23.3
4     visual/link4.obj     2       777 + 1331      2384.8 -> 2173.4   open            --          33.9 -> 22.4
5     visual/link5.obj     3       936+107+1987    3411.9 -> 2138.2   open            --          70.0 -> 11.0
6     visual/link6.obj     1       2183            1447.6             open            --          18.6
7     collision/link7.obj  1       102             446.1              closed, 446.0   1.000       0.1
====  ===================  ======  ==============  =================  ==============  ==========  ================

(One hull of links 1, 2: 1.303, 1.304 times the mesh volume.) The meshes of links 3..6 are
open CAD shells (boundary edges, several shells, in link 6 shells inside others), so a
divergence-theorem volume means nothing for them. The 0.1 mm of links 0 and 7 is the hull
triangulating some faces of a convex mesh differently. Links 3 and 4 keep about 22 mm:
each of their pieces holds one saddle of the junction of two perpendicular cylinders, which
no further plane removes (the best third piece leaves 20 mm); link 6's 18.6 mm lie next to
the joint-6 axis, inside the housing of link 5.

**Against the old capsules** (``drivers.robot_model.LINK_CAPSULES``): every hull lies
strictly inside its link's capsule, by at least 0.94 mm (link 7) to 1.66 mm (link 3): each
capsule is convex and encloses every vertex of the visual and the collision mesh plus
1 mm, so it encloses their hull. The capsules are 1.7 (links 3, 4) to 2.6 (link 0) times
the hull volume; link 7's capsule reaches 20 mm past the flange face (the plane z = 0.107 m
of link 7's frame), its hull ends 0.16 mm short of it. The stock collision meshes are not inside the visual hulls: their vertices stand
up to 0.5..1.0 mm (links 1..4, 6) and 5.6 mm (link 5) outside the hull's face planes.

Frames and units: link frames as ``forward_kinematics`` (link k = frame k), m, m^3.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.util
import math
import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from typing import Any, Iterable, Sequence

import numpy as np

from drivers.robot_model import forward_kinematics, rpy_matrix

#: Number of arm links described here (link0 = the base .. link7).
LINK_COUNT = 8

_R5 = math.sqrt(5.0)

#: Planes splitting a link's mesh into pieces, in that link's frame: each entry
#: (piece, unit normal, offset) splits piece ``piece`` of the pieces so far into the part with
#: normal . x >= offset (keeps the index) and the rest (appended). Offsets in m.
SPLIT_PLANES: dict[int, tuple[tuple[int, tuple[float, float, float], float], ...]] = {
    1: ((0, (0.0, 1.0 / _R5, -2.0 / _R5), 0.051),),
    2: ((0, (0.0, 2.0 / _R5, 1.0 / _R5), -0.053),),
    3: ((0, (2.0 / _R5, 0.0, 1.0 / _R5), 0.017),),
    4: ((0, (2.0 / _R5, -1.0 / _R5, 0.0), -0.058),),
    5: ((0, (0.0, 0.0, 1.0), -0.055), (1, (0.0, 1.0 / _R5, 2.0 / _R5), -0.086)),
}

#: The cached hulls (generated by ``write_cache``).
CACHE_PATH = os.path.join(os.path.dirname(os.path.abspath(__file__)), "link_hulls.npz")
_FORMAT = 1


@dataclass(frozen=True, eq=False)
class Hull:
    """One convex piece of a link: the convex hull of (part of) its mesh.

    Attributes:
        link: link index 0..7 (frame ``link`` of ``forward_kinematics``).
        piece: index of this piece among the link's pieces (0 if the link is one hull).
        vertices: (n, 3) hull vertices in the link frame, m (a subset of the mesh vertices).
        faces: (m, 3) vertex indices of the hull's triangles, outward (counter-clockwise seen
            from outside).
        volume: enclosed volume, m^3.
    """

    link: int
    piece: int
    vertices: np.ndarray
    faces: np.ndarray
    volume: float


# ---------------------------------------------------------------------------------------
# the source: pybullet_data's URDF and meshes (located without importing pybullet_data)

def franka_panda_dir() -> str:
    """pybullet_data's ``franka_panda`` directory (found without importing the package)."""
    spec = importlib.util.find_spec("pybullet_data")
    if spec is None or not spec.submodule_search_locations:  # pragma: no cover
        raise RuntimeError("pybullet_data is not installed: the Panda meshes are in it")
    return os.path.join(list(spec.submodule_search_locations)[0], "franka_panda")


def _floats(text: str | None, default: tuple[float, ...]) -> tuple[float, ...]:
    return default if text is None else tuple(float(v) for v in text.split())


@dataclass(frozen=True)
class LinkVisual:
    """What panda.urdf draws for one link: ``path`` (absolute), ``relpath`` (relative to the
    franka_panda directory), ``origin`` (4x4 link-from-mesh transform) and ``scale`` (3,)."""

    path: str
    relpath: str
    origin: np.ndarray
    scale: tuple[float, float, float]


def link_visuals(link: int) -> tuple[LinkVisual, ...]:
    """The ``<visual>`` meshes of ``panda_link{link}`` in pybullet_data's panda.urdf."""
    root_dir = franka_panda_dir()
    root = ET.parse(os.path.join(root_dir, "panda.urdf")).getroot()
    el = next((e for e in root.iter("link") if e.get("name") == f"panda_link{link}"), None)
    if el is None:  # pragma: no cover - a changed pybullet_data
        raise RuntimeError(f"panda.urdf has no panda_link{link}")
    out = []
    for vis in el.findall("visual"):
        mesh = vis.find("geometry/mesh")
        if mesh is None:  # pragma: no cover
            continue
        rel = mesh.get("filename", "")
        if rel.startswith("package://"):
            rel = rel[len("package://"):]
        org = vis.find("origin")
        t = np.eye(4)
        if org is not None:
            t[:3, :3] = rpy_matrix(*_floats(org.get("rpy"), (0.0, 0.0, 0.0)))
            t[:3, 3] = _floats(org.get("xyz"), (0.0, 0.0, 0.0))
        scale = _floats(mesh.get("scale"), (1.0, 1.0, 1.0))
        path = os.path.normpath(os.path.join(root_dir, rel))
        if not os.path.isfile(path):  # pragma: no cover - a changed pybullet_data
            raise RuntimeError(f"panda.urdf draws panda_link{link} with {rel}, which does not exist")
        out.append(LinkVisual(path, os.path.relpath(path, root_dir), t, scale))  # type: ignore[arg-type]
    if not out:  # pragma: no cover
        raise RuntimeError(f"panda.urdf has no mesh for panda_link{link}")
    return tuple(out)


def load_obj(path: str) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (n, 3) and triangles (m, 3) of a Wavefront OBJ file (polygons fanned into
    triangles; every ``v`` line is a vertex, texture and normal indices are ignored)."""
    vs: list[list[str]] = []
    faces: list[list[int]] = []
    with open(path, encoding="utf-8", errors="replace") as fh:
        for line in fh:
            if line.startswith("v "):
                vs.append(line.split()[1:4])
            elif line.startswith("f "):
                idx = [int(tok.split("/", 1)[0]) for tok in line[2:].split()]
                n = len(vs)
                idx = [i - 1 if i > 0 else n + i for i in idx]
                faces.extend([idx[0], idx[j], idx[j + 1]] for j in range(1, len(idx) - 1))
    return np.array(vs, dtype=float).reshape(-1, 3), np.array(faces, dtype=np.int64).reshape(-1, 3)


def link_mesh(link: int) -> tuple[np.ndarray, np.ndarray]:
    """The mesh panda.urdf draws for ``link``, in the link frame: (n, 3) vertices, m, and
    (m, 3) triangles (several ``<visual>`` meshes would be concatenated)."""
    verts, faces, offset = [], [], 0
    for vis in link_visuals(link):
        v, f = load_obj(vis.path)
        v = (v * np.asarray(vis.scale)) @ vis.origin[:3, :3].T + vis.origin[:3, 3]
        if np.prod(vis.scale) < 0:  # a mirroring scale turns the triangles inside out
            f = f[:, ::-1]
        verts.append(v)
        faces.append(f + offset)
        offset += len(v)
    return np.concatenate(verts), np.concatenate(faces)


# ---------------------------------------------------------------------------------------
# hulls

def convex_hull(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Convex hull of ``points`` (n, 3): (vertices (k, 3), outward triangles (m, 3), volume).

    The vertices are a subset of the points, in the order of their indices in ``points``.
    """
    from scipy.spatial import ConvexHull  # only when hulls are computed

    points = np.asarray(points, dtype=float)
    h = ConvexHull(points)
    idx = np.sort(h.vertices)
    remap = np.full(len(points), -1, dtype=np.int64)
    remap[idx] = np.arange(len(idx))
    faces = remap[h.simplices]
    v = points[idx]
    normal = np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])
    flip = np.einsum("ij,ij->i", normal, h.equations[:, :3]) < 0.0
    faces[flip] = faces[flip][:, ::-1]
    return v, faces, float(h.volume)


def split_pieces(verts: np.ndarray, faces: np.ndarray, planes) -> list[np.ndarray]:
    """Split a mesh's triangles by ``planes`` ((piece, normal, offset), as ``SPLIT_PLANES``):
    a list of (m_i, 3) triangle arrays; a triangle crossing a plane goes to both sides."""
    pieces = [faces]
    for piece, normal, offset in planes:
        f = pieces[piece]
        above = (verts @ np.asarray(normal, dtype=float) - offset) >= 0.0
        tri = above[f]
        cross = tri.any(axis=1) & ~tri.all(axis=1)
        pieces[piece] = f[tri.all(axis=1) | cross]
        pieces.append(f[~tri.any(axis=1) | cross])
    return pieces


def link_hulls_from_mesh(link: int, verts: np.ndarray, faces: np.ndarray) -> tuple[Hull, ...]:
    """The hull pieces of ``link`` from its mesh (link frame) and ``SPLIT_PLANES``."""
    out = []
    for i, f in enumerate(split_pieces(verts, faces, SPLIT_PLANES.get(link, ()))):
        v, tri, vol = convex_hull(verts[np.unique(f)])
        out.append(Hull(link, i, v, tri, vol))
    return tuple(out)


def compute_hulls() -> tuple[Hull, ...]:
    """The hull pieces of links 0..7 computed from pybullet_data's meshes (about 2 s)."""
    return tuple(h for k in range(LINK_COUNT) for h in link_hulls_from_mesh(k, *link_mesh(k)))


def source_fingerprint() -> str:
    """sha256 over panda.urdf, the link meshes and ``SPLIT_PLANES`` (what the hulls depend on)."""
    d = hashlib.sha256()
    root = franka_panda_dir()
    with open(os.path.join(root, "panda.urdf"), "rb") as fh:
        d.update(fh.read())
    for k in range(LINK_COUNT):
        for vis in link_visuals(k):
            d.update(vis.relpath.encode())
            with open(vis.path, "rb") as fh:
                d.update(fh.read())
    d.update(repr(sorted(SPLIT_PLANES.items())).encode())
    return d.hexdigest()


def write_cache(path: str = CACHE_PATH) -> tuple[Hull, ...]:
    """Compute the hulls from the meshes and write them to ``path`` (npz); returns them."""
    hulls = compute_hulls()
    # Any, not np.ndarray: savez_compressed's stub types **kwds like its allow_pickle: bool
    arrays: dict[str, Any] = {"format": np.array(_FORMAT), "fingerprint": np.array(source_fingerprint()),
                              "count": np.array(len(hulls))}
    for i, h in enumerate(hulls):
        arrays[f"h{i}_link"] = np.array(h.link)
        arrays[f"h{i}_piece"] = np.array(h.piece)
        arrays[f"h{i}_vertices"] = h.vertices
        arrays[f"h{i}_faces"] = h.faces.astype(np.int32)
        arrays[f"h{i}_volume"] = np.array(h.volume)
    tmp = path + ".tmp.npz"
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, path)
    return hulls


def read_cache(path: str = CACHE_PATH) -> tuple[tuple[Hull, ...], str]:
    """The hulls stored in ``path`` and the source fingerprint they were computed from."""
    with np.load(path) as z:
        if int(z["format"]) != _FORMAT:
            raise ValueError(f"{path}: format {int(z['format'])}, expected {_FORMAT}")
        hulls = []
        for i in range(int(z["count"])):
            v = np.array(z[f"h{i}_vertices"], dtype=float)
            f = np.array(z[f"h{i}_faces"], dtype=np.int64)
            v.setflags(write=False)
            f.setflags(write=False)
            hulls.append(Hull(int(z[f"h{i}_link"]), int(z[f"h{i}_piece"]), v, f, float(z[f"h{i}_volume"])))
        return tuple(hulls), str(z["fingerprint"])


@functools.lru_cache(maxsize=1)
def link_hulls() -> tuple[Hull, ...]:
    """The convex pieces of links 0..7 (link order, then piece order): from the cache file
    if present, else computed from the meshes. Arrays are read-only."""
    if os.path.isfile(CACHE_PATH):
        return read_cache(CACHE_PATH)[0]
    hulls = compute_hulls()
    for h in hulls:
        h.vertices.setflags(write=False)
        h.faces.setflags(write=False)
    return hulls


def hulls_of(link: int) -> tuple[Hull, ...]:
    """The convex pieces of ``link`` (0..7)."""
    out = tuple(h for h in link_hulls() if h.link == link)
    if not out:
        raise ValueError(f"no link {link}: links are 0..{LINK_COUNT - 1}")
    return out


def hulls_fingerprint() -> str:
    """sha256 (hex) over every piece's vertices and faces (``link_hulls`` order)."""
    d = hashlib.sha256()
    for h in link_hulls():
        d.update(np.ascontiguousarray(h.vertices, dtype=np.float64).tobytes())
        d.update(np.ascontiguousarray(h.faces, dtype=np.int64).tobytes())
    return d.hexdigest()


@functools.lru_cache(maxsize=1)
def link_reach() -> np.ndarray:
    """(8,) largest distance of any point of link k from the origin of its frame, m."""
    r = np.zeros(LINK_COUNT)
    for h in link_hulls():
        r[h.link] = max(r[h.link], float(np.linalg.norm(h.vertices, axis=1).max()))
    r.setflags(write=False)
    return r


def placed_vertices(frames: np.ndarray) -> list[np.ndarray]:
    """Hull vertices of every piece (``link_hulls`` order) in the frame the ``frames`` are
    given in: frames (9, 4, 4) of ``forward_kinematics`` (or (N, 9, 4, 4): each array is then
    (N, n, 3))."""
    frames = np.asarray(frames, dtype=float)
    out = []
    for h in link_hulls():
        t = frames[..., h.link, :, :]
        out.append(np.einsum("...ij,nj->...ni", t[..., :3, :3], h.vertices) + t[..., None, :3, 3])
    return out


def obj_text(hull: Hull) -> str:
    """The hull as Wavefront OBJ text (vertices with 17 significant digits: exact doubles)."""
    v = np.asarray(hull.vertices, dtype=float)
    f = np.asarray(hull.faces, dtype=np.int64) + 1
    return (f"# panda link {hull.link} piece {hull.piece}: convex hull, link frame, m\n"
            + ("v %.17g %.17g %.17g\n" * len(v)) % tuple(v.ravel().tolist())
            + ("f %d %d %d\n" * len(f)) % tuple(f.ravel().tolist()))


# ---------------------------------------------------------------------------------------
# python-fcl

@functools.lru_cache(maxsize=None)
def _convex(index: int):
    import fcl

    h = link_hulls()[index]
    faces = np.hstack([np.full((len(h.faces), 1), 3, dtype=np.int64), h.faces]).ravel()
    return fcl.Convex(np.asarray(h.vertices, dtype=float), len(h.faces), faces)


def hull_fcl(link: int) -> tuple:
    """The ``fcl.Convex`` geometries of ``link``'s pieces (shared: built once per process;
    a geometry can be put in any number of ``fcl.CollisionObject`` s)."""
    pieces = [i for i, h in enumerate(link_hulls()) if h.link == link]
    if not pieces:
        raise ValueError(f"no link {link}: links are 0..{LINK_COUNT - 1}")
    return tuple(_convex(i) for i in pieces)


def _fcl_transform(t: np.ndarray):
    import fcl

    return fcl.Transform(np.ascontiguousarray(t[:3, :3]), np.ascontiguousarray(t[:3, 3]))


class ArmHulls:
    """fcl collision objects of the link pieces, placed by ``forward_kinematics`` frames.

    The geometries are shared (``hull_fcl``); each ``ArmHulls`` has its own objects, so
    several can be placed at different configurations at once.

    Args:
        links: the links to include (default 0..7).

    Attributes:
        hulls: the included pieces (``link_hulls`` order).
        links: (P,) link index of each piece (its frame index in ``forward_kinematics``).
        objects: the P ``fcl.CollisionObject`` s, in the same order.
    """

    def __init__(self, links: Iterable[int] = range(LINK_COUNT)) -> None:
        import fcl

        wanted = set(int(k) for k in links)
        index = [i for i, h in enumerate(link_hulls()) if h.link in wanted]
        self.hulls: tuple[Hull, ...] = tuple(link_hulls()[i] for i in index)
        self.links = np.array([h.link for h in self.hulls], dtype=int)
        self.objects = [fcl.CollisionObject(_convex(i), fcl.Transform()) for i in index]

    def place(self, frames: np.ndarray) -> list:
        """Put every piece at its link's frame in ``frames`` ((9, 4, 4) from
        ``forward_kinematics``, any common base); returns ``objects``."""
        for obj, k in zip(self.objects, self.links, strict=True):
            obj.setTransform(_fcl_transform(frames[k]))
        return self.objects

    def at(self, q: Sequence[float], base: np.ndarray | None = None) -> list:
        """Place the pieces at configuration ``q`` (7,), rad (``base``: lab-from-base 4x4)."""
        return self.place(forward_kinematics(np.asarray(q, dtype=float), base))

    def objects_of(self, link: int) -> list:
        """The objects of ``link``'s pieces."""
        return [o for o, k in zip(self.objects, self.links, strict=True) if k == link]


def placed_objects(frames: np.ndarray, links: Iterable[int] = range(LINK_COUNT)) -> list:
    """New ``fcl.CollisionObject`` s of the pieces of ``links``, placed at ``frames``.

    Args:
        frames: (9, 4, 4) or (N, 9, 4, 4) ``forward_kinematics`` frames.
    Returns:
        a list of (link, object) pairs in ``link_hulls`` order, or N such lists.
    """
    import fcl

    frames = np.asarray(frames, dtype=float)
    wanted = set(int(k) for k in links)
    index = [i for i, h in enumerate(link_hulls()) if h.link in wanted]
    hulls = link_hulls()

    def one(fr: np.ndarray) -> list:
        return [(hulls[i].link, fcl.CollisionObject(_convex(i), _fcl_transform(fr[hulls[i].link]))) for i in index]

    return one(frames) if frames.ndim == 3 else [one(fr) for fr in frames]


# ---------------------------------------------------------------------------------------
# measurements (for the table above and the tests)

def mesh_is_closed(verts: np.ndarray, faces: np.ndarray) -> bool:
    """True if, after merging identical vertices and dropping degenerate triangles, every
    edge is shared by exactly two triangles that run through it in opposite directions."""
    _, inv = np.unique(verts, axis=0, return_inverse=True)
    f = inv.reshape(-1)[faces].astype(np.int64)
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
    n = int(f.max()) + 1 if len(f) else 1
    tail = f.ravel()
    head = f[:, [1, 2, 0]].ravel()
    _, dcount = np.unique(tail * n + head, return_counts=True)
    _, ucount = np.unique(np.minimum(tail, head) * n + np.maximum(tail, head), return_counts=True)
    return bool(np.all(dcount == 1) and np.all(ucount == 2))


def mesh_volume(verts: np.ndarray, faces: np.ndarray) -> float:
    """Signed volume enclosed by the triangles (divergence theorem), m^3: the volume for a
    closed outward mesh, meaningless for an open one."""
    a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def _planes(hull: Hull) -> np.ndarray:
    """(4, m) outward unit face planes of a hull as columns (n, -offset): p . n - offset."""
    v, f = hull.vertices, hull.faces
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    norm = np.linalg.norm(n, axis=1)
    ok = norm > 1e-14 * max(1e-300, float(norm.max()))  # degenerate slivers carry no plane
    n = n[ok] / norm[ok, None]
    return np.vstack([n.T, -np.einsum("ij,ij->i", n, v[f[ok, 0]])])


def inside_hull(hull: Hull, points: np.ndarray, tol: float = 0.0) -> np.ndarray:
    """(N,) True where a point (link frame, m) is inside ``hull`` or at most ``tol`` outside
    each of its face planes (exact in double precision; a single-precision pass first
    clears the points more than 10 um inside, far beyond its rounding)."""
    planes = _planes(hull)
    pts = np.asarray(points, dtype=float).reshape(-1, 3)
    homo = np.hstack([pts, np.ones((len(pts), 1))])
    rough = np.empty(len(pts), dtype=np.float32)
    p32 = planes.astype(np.float32)
    for s in range(0, len(pts), 2048):
        rough[s:s + 2048] = (homo[s:s + 2048].astype(np.float32) @ p32).max(axis=1)
    out = rough < -1e-5
    rest = np.flatnonzero(~out)
    for s in range(0, len(rest), 2048):
        idx = rest[s:s + 2048]
        out[idx] = (homo[idx] @ planes).max(axis=1) <= tol
    return out


def surface_samples(verts: np.ndarray, faces: np.ndarray, step: float, seed: int = 0) -> np.ndarray:
    """Points on the triangles, about one per ``step``^2 of area (uniform, seeded), plus the
    vertices."""
    a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    rng = np.random.default_rng(seed)
    n = int(math.ceil(area.sum() / step ** 2))
    tri = rng.choice(len(faces), size=n, p=area / area.sum())
    u, w = rng.random(n), rng.random(n)
    flip = u + w > 1.0
    u[flip], w[flip] = 1.0 - u[flip], 1.0 - w[flip]
    pts = a[tri] + u[:, None] * (b - a)[tri] + w[:, None] * (c - a)[tri]
    return np.concatenate([verts, pts])


def measure_link(link: int, step: float = 0.002) -> dict:
    """Numbers of the table above for ``link``: mesh file, pieces, hull vertices, hull
    volume, whether the mesh is closed and its volume, and the coarseness (largest distance
    from a point of the union of the piece hulls' boundaries to the mesh surface, m,
    sampled every ``step`` m, exact at the samples) with the point where it is."""
    import fcl
    from scipy.spatial import cKDTree

    verts, faces = link_mesh(link)
    hulls = hulls_of(link)
    samples = []
    for h in hulls:
        s = surface_samples(h.vertices, h.faces, step)
        for g in hulls:  # points inside another piece are inside the union, not on its boundary
            if g is not h:
                s = s[~inside_hull(g, s, -1e-6)]
        samples.append(s)
    pts = np.concatenate(samples)
    # exact point-to-mesh distances, largest first: an upper bound from the nearest vertex
    # of densely sampled mesh triangles prunes the points that cannot beat the best so far
    dense = surface_samples(verts, faces, 0.001)
    ub = cKDTree(dense).query(pts)[0] + 0.001
    bvh = fcl.BVHModel()
    bvh.beginModel(len(verts), len(faces))
    bvh.addSubModel(verts, faces)
    bvh.endModel()
    mesh = fcl.CollisionObject(bvh, fcl.Transform())
    probe = fcl.CollisionObject(fcl.Sphere(1e-12), fcl.Transform())
    best, where = 0.0, pts[0]
    for i in np.argsort(-ub):
        if ub[i] <= best:
            break
        probe.setTranslation(pts[i])
        d = fcl.distance(probe, mesh, fcl.DistanceRequest(), fcl.DistanceResult())
        if d > best:
            best, where = d, pts[i]
    closed = mesh_is_closed(verts, faces)
    return {"link": link, "mesh": ", ".join(v.relpath for v in link_visuals(link)), "pieces": len(hulls),
            "hull_vertices": [len(h.vertices) for h in hulls], "hull_volume": sum(h.volume for h in hulls),
            "mesh_closed": closed, "mesh_volume": mesh_volume(verts, faces) if closed else None,
            "mesh_vertices": len(verts), "coarseness": best, "coarseness_at": where}


def main() -> None:  # pragma: no cover - prints the table of the docstring
    for k in range(LINK_COUNT):
        m = measure_link(k)
        ratio = f"{m['hull_volume'] / m['mesh_volume']:.3f}" if m["mesh_closed"] else "open"
        print(f"{k}  {m['mesh']:<22} {m['pieces']}  {'+'.join(map(str, m['hull_vertices'])):<14} "
              f"{m['hull_volume'] * 1e6:8.1f}  {ratio:<6} {m['coarseness'] * 1e3:6.1f}  at {np.round(m['coarseness_at'], 4)}")


if __name__ == "__main__":  # pragma: no cover
    main()
