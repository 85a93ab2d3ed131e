"""The exact link geometry (drivers.link_geometry): the hulls against their meshes, the cache
against a fresh computation, fcl against pybullet's lab, and against the old capsules."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import fcl
import numpy as np
import pytest

from drivers import link_geometry as lg
from drivers.config import Scenario
from drivers.robot_model import LINK_CAPSULES, capsule_frame, forward_kinematics, limits_for
from tests.labs import lab_base

ROOT = Path(__file__).resolve().parent.parent
LIM = limits_for("panda")


@pytest.fixture(scope="module")
def meshes():
    """link -> (vertices, triangles) in the link frame, parsed once."""
    return {k: lg.link_mesh(k) for k in range(lg.LINK_COUNT)}




def _min_distance(a: list, b: list, req=None) -> float:
    req = req or fcl.DistanceRequest(enable_signed_distance=True)
    return min(fcl.distance(x, y, req, fcl.DistanceResult()) for x in a for y in b)


# ---------------------------------------------------------------------------------------
# the source meshes

def test_meshes_are_what_the_urdf_draws():
    """Links 1..6 have visual meshes; pybullet_data has none for links 0 and 7 and its URDF
    draws them with the collision meshes. Every visual has the identity origin and scale."""
    for k in range(lg.LINK_COUNT):
        (vis,) = lg.link_visuals(k)
        kind = "collision" if k in (0, 7) else "visual"
        assert vis.relpath == f"meshes/{kind}/link{k}.obj"
        assert np.array_equal(vis.origin, np.eye(4)) and vis.scale == (1.0, 1.0, 1.0)
    root = Path(lg.franka_panda_dir())
    assert not (root / "meshes/visual/link0.obj").exists()
    assert not (root / "meshes/visual/link7.obj").exists()


def test_cache_equals_a_fresh_computation(meshes):
    cached, fingerprint = lg.read_cache(lg.CACHE_PATH)
    assert fingerprint == lg.source_fingerprint(), "stale cache: run drivers.link_geometry.write_cache()"
    fresh = tuple(h for k in range(lg.LINK_COUNT) for h in lg.link_hulls_from_mesh(k, *meshes[k]))
    assert len(cached) == len(fresh)
    for c, f in zip(cached, fresh, strict=True):
        assert (c.link, c.piece) == (f.link, f.piece)
        assert np.array_equal(c.vertices, f.vertices)
        assert np.array_equal(c.faces, f.faces)
        assert c.volume == f.volume
    assert all(np.array_equal(a.vertices, b.vertices) for a, b in zip(lg.link_hulls(), cached, strict=True))


def test_pieces_per_link():
    assert [len(lg.hulls_of(k)) for k in range(lg.LINK_COUNT)] == [1, 2, 2, 2, 2, 3, 1, 1]
    assert [h.link for h in lg.link_hulls()] == sorted(h.link for h in lg.link_hulls())
    with pytest.raises(ValueError):
        lg.hulls_of(8)


# ---------------------------------------------------------------------------------------
# hulls against meshes

def test_every_mesh_triangle_lies_in_one_piece(meshes):
    """Every mesh vertex is inside or on its hull (1e-9 m); with pieces, every triangle is
    given to a piece whose hull holds its three vertices, so the pieces' union holds the
    whole surface."""
    for k, (v, f) in meshes.items():
        pieces = lg.split_pieces(v, f, lg.SPLIT_PLANES.get(k, ()))
        assert len(pieces) == len(lg.hulls_of(k))
        n = len(v)
        covered = np.zeros(len(f), dtype=bool)
        code = (f[:, 0] * n + f[:, 1]) * n + f[:, 2]
        for tri, h in zip(pieces, lg.hulls_of(k), strict=True):
            assert lg.inside_hull(h, v[np.unique(tri)], 1e-9).all(), (k, h.piece)
            covered |= np.isin(code, (tri[:, 0] * n + tri[:, 1]) * n + tri[:, 2])
        assert covered.all(), k


def test_hull_vertices_are_mesh_vertices(meshes):
    for k, (v, _) in meshes.items():
        mesh_rows = {tuple(r) for r in v}
        for h in lg.hulls_of(k):
            assert all(tuple(r) in mesh_rows for r in h.vertices), (k, h.piece)


def test_hull_faces_are_closed_and_outward():
    for h in lg.link_hulls():
        assert h.faces.min() >= 0 and h.faces.max() == len(h.vertices) - 1
        assert lg.mesh_is_closed(h.vertices, h.faces)
        assert lg.mesh_volume(h.vertices, h.faces) == pytest.approx(h.volume, rel=1e-9)  # > 0: outward
        assert lg.inside_hull(h, h.vertices.mean(axis=0)[None])[0]


def test_hull_volume_is_at_least_the_mesh_volume(meshes):
    """Where the mesh is closed (links 0, 1, 2, 7); links 3..6 are open CAD shells."""
    closed = {k for k, (v, f) in meshes.items() if lg.mesh_is_closed(v, f)}
    assert closed == {0, 1, 2, 7}
    for k in closed:
        mesh = lg.mesh_volume(*meshes[k])
        assert mesh > 0
        assert sum(h.volume for h in lg.hulls_of(k)) >= mesh * (1 - 1e-9), k
        assert max(h.volume for h in lg.hulls_of(k)) <= sum(h.volume for h in lg.hulls_of(k))


def test_split_pieces_give_crossing_triangles_to_both_sides():
    v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [3, 0, 0], [3, 1, 0]])
    f = np.array([[0, 1, 2], [1, 3, 4], [3, 4, 1]])
    a, b = lg.split_pieces(v, f, [(0, (1.0, 0.0, 0.0), 2.0)])
    assert {tuple(t) for t in a} == {(1, 3, 4), (3, 4, 1)}
    assert {tuple(t) for t in b} == {(0, 1, 2), (1, 3, 4), (3, 4, 1)}


def test_hulls_lie_inside_the_old_capsules():
    """Each capsule encloses every visual and collision mesh vertex plus 1 mm and is convex,
    so it encloses the hull; by at least 0.9 mm."""
    for h in lg.link_hulls():
        depth = []
        for p0, p1, r in LINK_CAPSULES[h.link]:
            p0, p1 = np.asarray(p0), np.asarray(p1)
            t = np.clip((h.vertices - p0) @ (p1 - p0) / ((p1 - p0) @ (p1 - p0)), 0.0, 1.0)
            depth.append(r - np.linalg.norm(h.vertices - (p0 + t[:, None] * (p1 - p0)), axis=1))
        assert np.max(depth, axis=0).min() > 0.0009, h.link


def test_link7_ends_at_the_flange_face():
    top = max(h.vertices[:, 2].max() for h in lg.hulls_of(7))
    assert 0.1065 < top <= 0.107  # the flange face is 0.107 m along link 7's z axis
    caps_top = max(max(p0[2], p1[2]) + r for p0, p1, r in LINK_CAPSULES[7])
    assert caps_top - 0.107 > 0.019  # the old capsule reached 20 mm past it


def test_link_reach():
    reach = lg.link_reach()
    for k in range(lg.LINK_COUNT):
        assert reach[k] == max(np.linalg.norm(h.vertices, axis=1).max() for h in lg.hulls_of(k))
        old = max(max(np.linalg.norm(p0), np.linalg.norm(p1)) + r for p0, p1, r in LINK_CAPSULES[k])
        assert reach[k] < old


# ---------------------------------------------------------------------------------------
# fcl

def test_arm_hulls_follow_forward_kinematics():
    rng = np.random.default_rng(3)
    q = rng.uniform(LIM.q_min, LIM.q_max)
    base = lab_base(Scenario())
    frames = forward_kinematics(q, base)
    arm = lg.ArmHulls()
    assert len(arm.objects) == len(lg.link_hulls()) and list(arm.links) == [h.link for h in lg.link_hulls()]
    arm.at(q, base)
    for obj, k in zip(arm.objects, arm.links, strict=True):
        assert np.allclose(obj.getTranslation(), frames[k][:3, 3], atol=1e-12)
        assert np.allclose(obj.getRotation(), frames[k][:3, :3], atol=1e-12)
    assert [len(lg.hull_fcl(k)) for k in range(8)] == [len(lg.hulls_of(k)) for k in range(8)]
    assert lg.hull_fcl(5)[0] is lg.hull_fcl(5)[0]  # built once, shared
    # fresh objects for many configurations at once, same geometry
    qs = rng.uniform(LIM.q_min, LIM.q_max, size=(3, 7))
    many = lg.placed_objects(forward_kinematics(qs, base), links=(5, 7))
    assert len(many) == 3 and [k for k, _ in many[0]] == [5, 5, 5, 7]
    for qi, objs in zip(qs, many, strict=True):
        arm.at(qi, base)
        d = _min_distance([o for k, o in objs if k == 5], [o for k, o in objs if k == 7])
        assert d == pytest.approx(_min_distance(arm.objects_of(5), arm.objects_of(7)), abs=1e-12)
    # placed vertices: the hull vertices in the lab frame
    verts = lg.placed_vertices(frames)
    h = lg.link_hulls()[-1]
    assert np.allclose(verts[-1], h.vertices @ frames[7][:3, :3].T + frames[7][:3, 3], atol=1e-12)
    batched = lg.placed_vertices(forward_kinematics(qs, base))
    assert batched[-1].shape == (3, len(h.vertices), 3)


def _certified_distance(a, b, hull_a: lg.Hull, hull_b: lg.Hull, frame_a, frame_b) -> float:
    """fcl's distance between two placed separated pieces, checked: its nearest points lie in
    the hulls (an upper bound) and the plane between them separates all vertices (a lower
    bound)."""
    res = fcl.DistanceResult()
    d = fcl.distance(a, b, fcl.DistanceRequest(enable_nearest_points=True), res)
    pa, pb = (np.asarray(p, dtype=float) for p in res.nearest_points)
    local_a = np.linalg.solve(frame_a, np.r_[pa, 1.0])[:3]
    local_b = np.linalg.solve(frame_b, np.r_[pb, 1.0])[:3]
    assert lg.inside_hull(hull_a, local_a[None], 1e-9)[0] and lg.inside_hull(hull_b, local_b[None], 1e-9)[0]
    n = (pb - pa) / np.linalg.norm(pb - pa)
    va = hull_a.vertices @ frame_a[:3, :3].T + frame_a[:3, 3]
    vb = hull_b.vertices @ frame_b[:3, :3].T + frame_b[:3, 3]
    assert (vb @ n).min() - (va @ n).max() >= d - 1e-9
    assert np.linalg.norm(pb - pa) == pytest.approx(d, abs=1e-12)
    return d


def test_fcl_distance_matches_the_lab_between_links(lab):
    """fcl between placed hulls against pybullet's closest points between the same links of
    the lab's arm (after its collision margin), at random configurations: they agree to
    1e-4 m for at least 98 % of the link pairs and to 5e-4 m for all; where they differ by
    more than 1e-4 m, fcl's distance is certified exact (Bullet's GJK stops early)."""
    c = lab.client
    base = lab.base_frame
    rng = np.random.default_rng(11)
    arm = lg.ArmHulls()
    pairs = [(a, b) for a in range(8) for b in range(a + 2, 8)]
    errors = []
    for _ in range(10):
        q = rng.uniform(LIM.q_min, LIM.q_max)
        lab.set_joint_positions(q)
        frames = forward_kinematics(q, base)
        arm.place(frames)
        for a, b in pairs:
            ours = _min_distance(arm.objects_of(a), arm.objects_of(b))
            pts = c.getClosestPoints(lab.arm_id, lab.arm_id, 2.0, linkIndexA=lab.link_index[a],
                                     linkIndexB=lab.link_index[b])
            pad = lab._pad[lab.link_index[a]] + lab._pad[lab.link_index[b]]
            theirs = min(p[8] for p in pts) + pad
            errors.append(abs(ours - theirs))
            assert errors[-1] <= 5e-4, (a, b, q, ours, theirs)
            if errors[-1] > 1e-4 and ours > 0:
                exact = min(_certified_distance(x, y, hx, hy, frames[a], frames[b])
                            for x, hx in zip(arm.objects_of(a), lg.hulls_of(a), strict=True)
                            for y, hy in zip(arm.objects_of(b), lg.hulls_of(b), strict=True))
                assert exact == pytest.approx(ours, abs=1e-12)
    errors = np.array(errors)
    assert np.mean(errors <= 1e-4) >= 0.98, np.sort(errors)[-5:]


def test_lab_distances_and_contacts_are_the_hulls(fresh_lab):
    """The lab's arm_obstacle_distances and arm_contacts against a sphere probe equal fcl's
    signed distance to the placed hulls, separated (1e-4 m) and penetrating (2e-4 m, EPA)."""
    lab = fresh_lab
    for name in list(lab.obstacles):
        lab.remove_body(name)
    r = 0.02
    c = lab.client
    # a sphere: the one pybullet shape without a margin (boxes and cylinders have 1 mm
    # rounded edges), so the comparison is exact; put in the obstacle table directly
    probe_id = c.createMultiBody(baseMass=0.0, baseCollisionShapeIndex=c.createCollisionShape(c.GEOM_SPHERE,
                                                                                                radius=r))
    lab.obstacles["probe"] = probe_id
    probe = fcl.CollisionObject(fcl.Sphere(r), fcl.Transform())
    arm = lg.ArmHulls(links=range(1, 8))
    rng = np.random.default_rng(5)
    seen = {"in": 0, "out": 0}
    for _ in range(30):
        q = rng.uniform(LIM.q_min, LIM.q_max)
        frames = forward_kinematics(q, lab.base_frame)
        arm.place(frames)
        k = int(rng.integers(1, 8))
        h = lg.hulls_of(k)[0]
        p = frames[k] @ np.r_[h.vertices[rng.integers(len(h.vertices))] + rng.normal(0.0, 0.015, 3), 1.0]
        c.resetBasePositionAndOrientation(probe_id, p[:3].tolist(), [0, 0, 0, 1])
        probe.setTranslation(p[:3])
        ours = np.full(9, 0.5)
        for obj, link in zip(arm.objects, arm.links, strict=True):
            ours[link] = min(ours[link], _min_distance([obj], [probe]))
        theirs = lab.arm_obstacle_distances(q, 0.5)
        for link in range(1, 8):
            if ours[link] < 0.05:
                tol = 1e-4 if ours[link] >= 0 else 2e-4
                assert theirs[link] == pytest.approx(ours[link], abs=tol), (link, q)
        if ours[k] < 0:
            seen["in"] += 1
            deepest = max((ct for ct in lab.arm_contacts(q) if ct.link == k), key=lambda ct: ct.penetration_m)
            assert deepest.penetration_m == pytest.approx(-ours[k], abs=2e-4)
            # the contact point is on the hull's surface (not on pybullet's padded one)
            tiny = fcl.CollisionObject(fcl.Sphere(1e-9), fcl.Transform(np.eye(3), deepest.point_on_arm_m))
            on = min(abs(_min_distance([o], [tiny])) for o in arm.objects_of(k))
            assert on < 2e-4
        else:
            seen["out"] += 1
    assert seen["in"] >= 5 and seen["out"] >= 5


def test_lab_collides_the_arm_as_the_hull_pieces(lab):
    c = lab.client
    for k in range(8):
        shapes = c.getCollisionShapeData(lab.arm_id, lab.link_index[k])
        assert len(shapes) == len(lg.hulls_of(k))
        for shape, h in zip(shapes, lg.hulls_of(k), strict=True):
            fn = shape[4].decode()
            assert fn.endswith(f"panda_link{k}_hull{h.piece}.obj")
            assert Path(fn).read_text() == lg.obj_text(h)


# ---------------------------------------------------------------------------------------
# against the capsules

def test_capsules_of_links_5_and_7_overlap_where_the_hulls_are_apart():
    """The issue's case: the old capsules of links 5 and 7 overlap while the hulls stay
    more than 15 mm apart (the first such configuration of a seeded search)."""
    caps = {k: [(fcl.CollisionObject(fcl.Capsule(r, float(np.linalg.norm(np.subtract(p1, p0)))), fcl.Transform()),
                 capsule_frame(p0, p1)) for p0, p1, r in LINK_CAPSULES[k]] for k in (5, 7)}
    arm = lg.ArmHulls(links=(5, 7))
    rng = np.random.default_rng(2024)
    found = None
    overlapping = 0
    for i in range(200):
        q = rng.uniform(LIM.q_min, LIM.q_max)
        frames = forward_kinematics(q)
        for k, items in caps.items():
            for obj, local in items:
                t = frames[k] @ local
                obj.setTransform(fcl.Transform(t[:3, :3], t[:3, 3]))
        d_caps = _min_distance([o for o, _ in caps[5]], [o for o, _ in caps[7]])
        if d_caps < 0:
            overlapping += 1
            arm.at(q)
            d_hulls = _min_distance(arm.objects_of(5), arm.objects_of(7))
            if d_hulls > 0.015 and found is None:
                found = (i, q, d_caps, d_hulls)
    assert found is not None
    assert overlapping > 20  # a good part of the configurations
    i, q, d_caps, d_hulls = found
    # the hulls' distance agrees with the meshes' own closest vertices (no hull artefact)
    v5, v7 = (np.concatenate([h.vertices for h in lg.hulls_of(k)]) for k in (5, 7))
    frames = forward_kinematics(q)
    w5 = v5 @ frames[5][:3, :3].T + frames[5][:3, 3]
    w7 = v7 @ frames[7][:3, :3].T + frames[7][:3, 3]
    vertex_gap = np.sqrt(((w5[:, None] - w7[None]) ** 2).sum(-1)).min()
    assert d_hulls <= vertex_gap + 1e-12 and vertex_gap < d_hulls + 0.01


# ---------------------------------------------------------------------------------------
# layering

def test_reading_the_geometry_needs_no_simulator_packages():
    """The application can use the module: the cache is read without scipy, pybullet or
    pybullet_data (hil must not import pybullet_data, tests/test_layering.py)."""
    code = ("import sys, numpy as np\n"
            "from drivers import link_geometry as lg\n"
            "arm = lg.ArmHulls(); arm.at(np.zeros(7))\n"
            "assert len(lg.link_hulls()) == 14 and lg.link_reach().shape == (8,)\n"
            "bad = [m for m in sys.modules if m.split('.')[0] in ('pybullet', 'pybullet_data', 'scipy', 'sim')]\n"
            "assert not bad, bad")
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
