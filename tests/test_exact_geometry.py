"""The exact planning geometry (issue 12, item 1): the numpy decisions of ``hil.planning.hull_check``
against python-fcl, the link 5 - link 7 table, the pairs left out, the holder's primitives,
and a plan checked against the link *meshes* (not the hulls the planner used)."""

from __future__ import annotations

import math

import fcl
import numpy as np
import pytest

from drivers.config import load_scenario, scenario_from_dict
from drivers.link_bounds import coarse_vertices, link7_in_link5, pair_table
from drivers.link_geometry import ArmHulls, hulls_fingerprint, hulls_of, link_mesh, link_reach
from drivers.robot_model import (JOINT_ORIGINS, forward_kinematics, holder_capsules, holder_primitives, limits_for,
                                 transform)
from hil.planning.scene import PlanningScene, scene_for

LIM = limits_for("panda")
REQ = fcl.DistanceRequest(enable_signed_distance=True)


@pytest.fixture(scope="module")
def scene() -> PlanningScene:
    return scene_for(load_scenario("configs/default.toml"))


def _dist(a: list, b: list) -> float:
    return min(fcl.distance(x, y, REQ, fcl.DistanceResult()) for x in a for y in b)


def _pose_near(rng, box_lo, box_hi, spread: float) -> np.ndarray:
    """A random rigid pose whose origin is within ``spread`` (m) of the box's surface."""
    t = np.eye(4)
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    t[:3, :3] = [[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                 [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                 [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]]
    t[:3, 3] = rng.uniform(box_lo - spread, box_hi + spread)
    return t


def test_box_decisions_equal_fcl(scene):
    """Every link and the holder at random poses around the beam box and the table: the
    narrow phase says clear exactly when fcl's signed distance is at least the padding
    (apart from cases within fcl's accuracy of it); both sides occur."""
    hp = scene.hulls
    rng = np.random.default_rng(3)
    names = [o.name for o in scene.obstacles]
    seen = {True: 0, False: 0}
    for box in (names.index("beam"), names.index("table")):
        lo, hi = hp.lo[box], hp.hi[box]
        if box == names.index("table"):  # the table top only
            lo = np.array([lo[0], lo[1], hi[2] - 0.05])
        for link in (*range(1, 8), 8):
            frames = np.array([_pose_near(rng, lo, hi, 0.15) for _ in range(150)])
            pad = np.full(len(frames), 0.01)
            got = hp.clear_of_boxes(frames, np.full(len(frames), link), np.full(len(frames), box), pad)
            for f, g in zip(frames, got, strict=True):
                d = _dist(hp._place(link, f), [hp.boxes[box]])
                if abs(d - 0.01) > 2e-4:
                    assert g == (d >= 0.01), (link, names[box], d)
                seen[bool(g)] += 1
    assert min(seen.values()) > 300


def test_pair_decisions_equal_fcl(scene):
    """Pairs of parts at random relative poses: ``pairs_clear`` agrees with fcl."""
    hp = scene.hulls
    rng = np.random.default_rng(5)
    seen = {True: 0, False: 0}
    for a, b in ((1, 5), (2, 6), (0, 7), (3, 8), (5, 8)):
        fa = np.array([_pose_near(rng, np.zeros(3), np.zeros(3), 0.0) for _ in range(120)])
        fb = np.array([_pose_near(rng, np.zeros(3), np.zeros(3), 0.2) for _ in range(120)])
        got = hp.pairs_clear(fa, np.full(120, a), fb, np.full(120, b), 0.01)
        for x, y, g in zip(fa, fb, got, strict=True):
            d = _dist(hp._place(a, x), list(hp._place(b, y)))
            if abs(d - 0.01) > 2e-4:
                assert g == (d >= 0.01), (a, b, d)
            seen[bool(g)] += 1
    assert min(seen.values()) > 60


def test_the_link57_table_is_these_hulls_and_decides_like_fcl(scene):
    t = pair_table()
    assert t.fingerprint == hulls_fingerprint(), "stale table: run drivers.link_bounds.write_pair_table()"
    a, b = ArmHulls([5]).objects, ArmHulls([7]).objects
    rng = np.random.default_rng(6)
    for i, j in zip(rng.integers(0, len(t.q6), 20), rng.integers(0, len(t.q7), 20), strict=True):  # nodes
        tf = link7_in_link5(float(t.q6[i]), float(t.q7[j]))
        for o in b:
            o.setTransform(fcl.Transform(tf[:3, :3], tf[:3, 3]))
        assert abs(_dist(a, b) - t.dist[i, j]) < 1e-6
    qs = rng.uniform(LIM.q_min, LIM.q_max, (400, 7))
    frames = np.array([forward_kinematics(q, scene.base) for q in qs])
    for pad in (0.005, 0.01, 0.02):
        got = scene.hulls.links57_clear(qs[:, 5], qs[:, 6], frames[:, 5], frames[:, 7], pad)
        arm = ArmHulls([5, 7])
        for f, g in zip(frames, got, strict=True):
            arm.place(f)
            d = _dist(arm.objects_of(5), arm.objects_of(7))
            if abs(d - pad) > 2e-4:
                assert g == (d >= pad), (pad, d)


def test_the_pairs_two_apart_left_out_stay_apart():
    """Links i and i + 2 (i = 0..4) on a 6 degree grid of the two joints between them, over
    the official limits of both models: their hulls never come within 50 mm (measured minimum
    59.7 mm, links 3 and 5), so the exact check leaves them out as the capsule model did."""
    q_lo = np.minimum(limits_for("panda").q_min, limits_for("fr3").q_min)
    q_hi = np.maximum(limits_for("panda").q_max, limits_for("fr3").q_max)

    def rz(q: float) -> np.ndarray:
        t = np.eye(4)
        t[:2, :2] = [[math.cos(q), -math.sin(q)], [math.sin(q), math.cos(q)]]
        return t
    for i in range(5):
        a, b = ArmHulls([i]).objects, ArmHulls([i + 2]).objects
        lowest = math.inf
        for x in np.arange(q_lo[i], q_hi[i] + 1e-9, math.radians(6.0)):  # joint i + 1
            for y in np.arange(q_lo[i + 1], q_hi[i + 1] + 1e-9, math.radians(6.0)):  # joint i + 2
                tf = transform(*JOINT_ORIGINS[i]) @ rz(x) @ transform(*JOINT_ORIGINS[i + 1]) @ rz(y)
                for o in b:
                    o.setTransform(fcl.Transform(tf[:3, :3], tf[:3, 3]))
                lowest = min(lowest, _dist(a, b))
        assert lowest > 0.05, (i, i + 2, lowest)


def test_the_coarse_vertices_bound_the_link():
    """Every mesh vertex of a link lies within ``delta`` of the hull of its coarse vertices:
    along 500 random directions its extent exceeds theirs by at most delta."""
    u = np.random.default_rng(7).normal(size=(500, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    for link in range(8):
        cv, delta = coarse_vertices(link)
        mesh = link_mesh(link)[0]
        assert (mesh @ u.T).max(axis=0).max() > 0  # a real mesh
        assert ((mesh @ u.T).max(axis=0) - (cv @ u.T).max(axis=0)).max() <= delta
        assert len(cv) < sum(len(h.vertices) for h in hulls_of(link)) or len(cv) < 250


@pytest.mark.parametrize("holder", [{"gripper": "straight"}, {"gripper": "curved"},
                                    {"gripper": "curved", "curved_leg1_m": 0.12, "curved_leg2_m": 0.05,
                                     "curved_bend_deg": 120.0}])
def test_holder_primitives_are_the_labs_and_inside_the_capsules(holder):
    from sim.lab_urdf import _holder_parts

    gripper = holder["gripper"]
    sc = scenario_from_dict({"holder": holder})
    prims = holder_primitives(sc.holder, sc.sample)
    lab = {p.name: p for p in _holder_parts(sc.holder, sc.sample)}
    names = ["holder_gripper"] if gripper == "straight" else ["holder_gripper_leg1", "holder_gripper_leg2"]
    for (name, r, ln, pose), lab_name in zip(prims, [*names, "holder_cylinder"], strict=True):
        kind, dims, origin = lab[lab_name].shapes[0]
        assert kind == "cylinder" and dims["radius"] == pytest.approx(r) and dims["length"] == pytest.approx(ln)
        assert np.allclose(lab[lab_name].frame @ origin, pose, atol=1e-12), name
    # points on every primitive's surface lie in one of the holder's capsules
    caps = holder_capsules(sc.holder, sc.sample)
    rng = np.random.default_rng(8)
    for _, r, ln, pose in prims:
        a = rng.uniform(0, 2 * math.pi, 400)
        z = rng.uniform(-ln / 2, ln / 2, 400)
        rho = np.where(rng.random(400) < 0.5, r, rng.uniform(0, r, 400))
        z = np.where(rho < r, rng.choice([-ln / 2, ln / 2], 400), z)
        p = (pose @ np.stack([rho * np.cos(a), rho * np.sin(a), z, np.ones(400)]))[:3].T
        inside = np.zeros(400, dtype=bool)
        for p0, p1, rc in caps:
            p0, p1 = np.asarray(p0), np.asarray(p1)
            s = np.clip(((p - p0) @ (p1 - p0)) / max((p1 - p0) @ (p1 - p0), 1e-18), 0, 1)
            inside |= np.linalg.norm(p - (p0 + s[:, None] * (p1 - p0)), axis=1) <= rc + 1e-9
        assert inside.all()


def test_a_plan_keeps_the_padding_from_every_object_measured_on_the_meshes(tmp_path):
    """A small spherical plan on the default (exact) geometry: at every way-point and along
    every path (5 mm joint steps), each link's triangle *mesh* (python-fcl BVH, not the hull the
    planner used) keeps at least the padding from the beam box and every lab object."""
    from hil.planning.planner import plan_acquisition

    sc = load_scenario("configs/default.toml", ("trajectory.n_side=2", "planning.workers=1",
                                                f"planning.cache_dir='{tmp_path}'"))
    plan = plan_acquisition(sc, use_cache=False, progress=False, log=lambda s: None).plan
    scene = scene_for(sc)
    meshes = {}
    for link in range(1, 8):
        v, f = link_mesh(link)
        m = fcl.BVHModel()
        m.beginModel(len(v), len(f))
        m.addSubModel(v, f)
        m.endModel()
        meshes[link] = fcl.CollisionObject(m, fcl.Transform())
    boxes = [(o, fcl.CollisionObject(fcl.Box(*o.size_m), fcl.Transform(np.eye(3), np.array(o.centre_m))))
             for o in scene.obstacles]
    qs = []
    for piece in plan.pieces:
        w = piece.waypoints
        for a, b in zip(w[:-1], w[1:], strict=True):
            n = max(1, math.ceil(np.abs(b - a).max() / 0.005))
            qs += [a + s * (b - a) for s in np.linspace(0, 1, n + 1)]
    assert len(qs) > 200
    reach = link_reach()  # each mesh lies within this of its frame's origin: farther boxes are skipped
    worst, checked = math.inf, 0
    pick = np.random.default_rng(9).choice(len(qs), size=min(len(qs), 400), replace=False)
    for q in np.asarray(qs)[pick]:
        frames = forward_kinematics(q, scene.base)
        for link, obj in meshes.items():
            obj.setTransform(fcl.Transform(frames[link][:3, :3], frames[link][:3, 3]))
            for o, box in boxes:
                far = np.linalg.norm(np.maximum(np.maximum(o.lo - frames[link][:3, 3], frames[link][:3, 3] - o.hi), 0))
                if link in o.links and far - reach[link] < o.padding_m + 0.01:
                    d = fcl.distance(obj, box, fcl.DistanceRequest(), fcl.DistanceResult())
                    worst = min(worst, d - o.padding_m)
                    checked += 1
    assert checked > 300
    assert worst >= -1e-4, worst


def test_blockers_name_what_keeps_a_configuration_invalid(scene):
    home = np.radians(np.array(scene.robot.home_deg, dtype=float))
    forearm_in_table = np.array([0.0, 1.7, 0.0, -2.0, 0.0, 1.5, 0.78])
    beyond = home.copy()
    beyond[0] = LIM.q_max[0] + 0.1
    rng = np.random.default_rng(12)
    qs = np.vstack([home, forearm_in_table, beyond, rng.uniform(LIM.q_min, LIM.q_max, (300, 7))])
    from hil.studies.reachability import blockers

    got = blockers(scene, qs)
    assert got[0] == set() and scene.is_valid(home)
    assert "link 5 / table" in got[1]
    assert "joint limits" in got[2]
    valid = scene.valid_many(qs)
    for b, v in zip(got, valid, strict=True):  # no blocker exactly when valid
        assert (not b) == bool(v), b


def test_the_why_report_names_what_blocks_the_unreachable_way_points(tmp_path):
    """``unreachable_report`` on a small plan: one row per unreachable way-point; a way-point
    the complete search marked unreachable has no valid configuration among those drawn, and
    every row that drew some names its blockers."""
    from hil.planning.planner import plan_acquisition
    from hil.studies.reachability import unreachable_report, unreachable_summary

    sc = load_scenario("configs/default.toml", ("trajectory.n_side=2", "planning.workers=1",
                                                f"planning.cache_dir='{tmp_path}'"))
    plan = plan_acquisition(sc, progress=False, log=lambda s: None).plan
    rows = unreachable_report(sc, plan, tmp_path / "why", sample=40)
    assert [r["index"] for r in rows] == [i for i, s in enumerate(plan.status) if s != "planned"]
    assert rows, "this plan has unreachable way-points"
    for r in rows:
        if r["status"] == "unreachable_ik":
            assert r["valid"] == 0
        if r["checked"]:
            assert r["blockers"]
    assert (tmp_path / "why" / "unreachable.csv").is_file()
    assert "| latitude" in unreachable_summary(rows)
