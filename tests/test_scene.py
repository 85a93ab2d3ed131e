"""The planning scene: the right objects per variant, and validity answers a physicist would
check by hand (forward kinematics, the table surface, the beam box, the joint limits)."""

from __future__ import annotations

import dataclasses
import json

import fcl
import numpy as np
import pytest

from drivers.config import scenario_from_dict
from drivers.lab_geometry import LabBox
from drivers.robot_model import base_transform, forward_kinematics, holder_capsules, home_rad, limits_for
from hil.planning.scene import PlanningScene, scene_for, segment_box_dist2, segment_segment_dist2

#: this file tests the capsule model (planning.link_geometry = "capsules", its padding before
#: issue 12); the exact geometry (the default) is tested in test_hull_scene.py
CAPSULES = {"link_geometry": "capsules", "self_collision_padding_m": 0.02}
SC = scenario_from_dict({"planning": CAPSULES})
HOME = home_rad(SC)
LAB_BASE = base_transform(SC.lab.robot_base_xyz_m, np.radians(SC.lab.robot_base_yaw_deg))
STATIC = {"table", "source_housing", "detector_housing", "floor", "wall_x_minus", "wall_x_plus", "wall_y_minus",
          "wall_y_plus"}
#: J2 tilted fully forward, the elbow bent down: the forearm (link 5) dips into the table top.
FOREARM_IN_TABLE = np.array([0.0, 1.7, 0.0, -2.0, 0.0, 1.5, 0.78])


@pytest.fixture(scope="module")
def full() -> PlanningScene:
    return scene_for(SC, "full")


@pytest.fixture(scope="module")
def no_beam() -> PlanningScene:
    return scene_for(SC, "table_only_no_beam")


def holder_cylinder_centre(q: np.ndarray) -> np.ndarray:
    """Lab-frame centre of the holder's cylinder capsule, from drivers' forward kinematics."""
    p0, p1, _ = holder_capsules(SC.holder, SC.sample)[-1]
    flange = forward_kinematics(np.asarray(q), LAB_BASE)[..., 8, :, :]
    return (flange @ np.array([*(0.5 * (np.array(p0) + np.array(p1))), 1.0]))[..., :3]


def in_box(p: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    return np.all((p > lo) & (p < hi), axis=-1)


# ---------------------------------------------------------------------------------------
# the objects

def test_variants_hold_the_right_objects():
    names = {v: {o.name for o in scene_for(SC, v).obstacles} for v in ("full", "table_only", "table_only_no_beam")}
    assert names["full"] == STATIC | {"beam"}
    assert names["table_only"] == {"table", "beam"}
    assert names["table_only_no_beam"] == {"table"}
    # the default is the scenario's planning.scene
    sc = dataclasses.replace(SC, planning=dataclasses.replace(SC.planning, scene="table_only"))
    assert scene_for(sc).variant == "table_only"
    assert scene_for(SC).variant == SC.planning.scene == "full"
    with pytest.raises(ValueError, match="variant"):
        scene_for(SC, "no_table")


def test_beam_box_runs_from_focal_spot_to_detector_and_only_arm_links_may_not_enter(full):
    beam = next(o for o in full.obstacles if o.name == "beam")
    hy, hz = (0.5 * w for w in SC.planning.beam_size_m)
    np.testing.assert_allclose(beam.lo, [-SC.lab.source_to_isocentre_m, -hy, -hz], atol=1e-12)
    np.testing.assert_allclose(beam.hi, [SC.lab.isocentre_to_detector_m, hy, hz], atol=1e-12)
    assert beam.links == (1, 2, 3, 4, 5, 6, 7)  # not the base, not the holder (8)
    table = next(o for o in full.obstacles if o.name == "table")
    assert 0 not in table.links and 8 in table.links  # the base stands on the table
    assert all(o.padding_m == SC.planning.link_padding_m for o in full.obstacles)


def test_describe_is_canonical_json_and_tracks_the_environment(full):
    d = full.describe()
    text = json.dumps(d, sort_keys=True)
    assert json.loads(text) == d
    assert text == json.dumps(scene_for(SC, "full").describe(), sort_keys=True)  # same scenario, same text
    kinds = {e["name"]: e for e in d}
    assert {"robot", "beam", "table", "holder_capsule0"} <= set(kinds)
    assert kinds["beam"]["shape"] == "box" and kinds["holder_capsule0"]["shape"] == "capsule"
    assert sum(e["kind"] == "arm" for e in d) == len(full.capsules)
    padded = dataclasses.replace(SC, planning=dataclasses.replace(SC.planning, link_padding_m=0.02))
    extra = [LabBox("probe", "test", (0.1, 0.1, 0.1), (0.3, 0.3, 0.3))]
    for other in (scene_for(padded), scene_for(SC, "table_only"), scene_for(SC, extra_boxes=extra)):
        assert json.dumps(other.describe(), sort_keys=True) != text


def test_capsules_follow_the_shared_forward_kinematics(full):
    rng = np.random.default_rng(0)
    for q in rng.uniform(full.q_min, full.q_max, (20, 7)):
        frames = forward_kinematics(q, LAB_BASE)
        segs = full.capsule_segments(q)
        for cap, seg in zip(full.capsules, segs, strict=True):
            t = frames[cap.link]
            expect = [(t @ np.array([*p, 1.0]))[:3] for p in (cap.p0_m, cap.p1_m)]
            np.testing.assert_allclose(seg, expect, atol=1e-12)


# ---------------------------------------------------------------------------------------
# validity

def test_home_is_valid_and_clear(full):
    assert full.is_valid(HOME)
    assert full.first_collision(HOME) is None
    assert full.clearance(HOME) > 0.0
    assert not full.in_beam(HOME)


def test_forearm_through_the_table_is_invalid(full):
    # independent check: the forearm capsule's lowest point is below the table top, over the table
    cap = next(i for i, c in enumerate(full.capsules) if c.name == "link5_capsule0")
    seg = full.capsule_segments(FOREARM_IN_TABLE)[cap]
    r = full.capsules[cap].radius_m
    table = next(o for o in full.obstacles if o.name == "table")
    assert seg[:, 2].min() - r < SC.lab.table_top_z_m - 0.02  # 2 cm into the top
    assert in_box(seg[:, :2], table.lo[:2], table.hi[:2]).all()
    assert not full.is_valid(FOREARM_IN_TABLE)
    why = full.first_collision(FOREARM_IN_TABLE)
    assert "link 5" in why and "table" in why, why
    assert full.clearance(FOREARM_IN_TABLE) < -0.02


def test_base_is_not_checked_against_the_table_it_stands_on(full):
    # the base capsule reaches below the table top (it is bolted on), yet home is valid
    base_seg = full.capsule_segments(HOME)[0]
    assert base_seg[:, 2].min() - full.capsules[0].radius_m < SC.lab.table_top_z_m
    assert full.is_valid(HOME)


def test_an_arm_link_in_the_beam_is_invalid_the_holder_in_the_beam_is_valid(full, no_beam):
    rng = np.random.default_rng(7)
    qs = rng.uniform(full.q_min, full.q_max, (20000, 7))
    beam = full.beam
    # 1) an arm link in the beam: otherwise collision-free (valid without the beam box)
    free = qs[:3000][no_beam.valid_many(qs[:3000])]
    arm_in_beam = next(q for q in free if no_beam.in_beam(q))
    assert not full.is_valid(arm_in_beam)
    assert "beam" in full.first_collision(arm_in_beam)
    assert not scene_for(SC, "table_only").is_valid(arm_in_beam)
    # 2) the holder in the beam (its cylinder's centre inside the box, by forward kinematics)
    centres = holder_cylinder_centre(qs)
    holder_in = qs[in_box(centres, beam.lo, beam.hi)]
    assert len(holder_in) > 20
    ok = full.valid_many(holder_in)
    assert ok.sum() >= 5
    for q in holder_in[ok][:5]:
        assert in_box(holder_cylinder_centre(q), beam.lo, beam.hi)
        assert full.is_valid(q) and not full.in_beam(q)
        # fcl agrees that the holder's cylinder intersects the beam box
        p0, p1 = full.capsule_segments(q)[-1]
        assert segment_box_dist2(p0[None], p1[None], beam.lo[None], beam.hi[None])[0] == 0.0


def test_in_beam_ignores_padding_that_is_valid_checks(full):
    # a link just outside the beam, closer than the padding: invalid, but not in the beam
    rng = np.random.default_rng(11)
    padded = dataclasses.replace(SC, planning=dataclasses.replace(SC.planning, link_padding_m=0.05))
    wide = scene_for(padded, "table_only")
    no_pad_beam = scene_for(dataclasses.replace(SC, planning=dataclasses.replace(SC.planning, link_padding_m=0.0)),
                                "table_only")
    qs = rng.uniform(full.q_min, full.q_max, (4000, 7))
    near = [q for q in qs[no_pad_beam.valid_many(qs)] if not wide.is_valid(q)
            and "beam" in wide.first_collision(q)]
    assert near
    assert not any(wide.in_beam(q) for q in near[:10])


def test_folded_arm_collides_with_itself(no_beam):
    folded = np.array([0.0, 0.0, 0.0, -3.0, 0.0, 0.5, 0.0])  # elbow fully bent: wrist onto the shoulder
    assert not no_beam.is_valid(folded)
    why = no_beam.first_collision(folded)
    assert "self-collision" in why, why  # obstacle pairs are reported first: none is touched
    assert no_beam.clearance(folded) < 0.0


def test_joint_limits_are_the_official_ones(full):
    lim = limits_for("panda")
    q = HOME.copy()
    q[3] = -0.05  # inside pybullet's wider URDF limit (0.0), outside the official -0.0698
    assert not full.is_valid(q) and "J4" in full.first_collision(q)
    for i in range(7):
        for bound, off in ((lim.q_max, 1e-6), (lim.q_min, -1e-6)):
            q = HOME.copy()
            q[i] = bound[i] + off
            assert not full.is_valid(q) and not full.within_limits(q)
            q[i] = bound[i]
            assert full.within_limits(q)  # the bounds themselves are allowed
    assert not full.is_valid(np.where(np.arange(7) == 2, np.nan, HOME))
    # FR3: J6 must be >= 0.4398 rad (the Panda allows -0.0175)
    fr3 = scene_for(scenario_from_dict({"robot": {"model": "fr3"}, "planning": CAPSULES}))
    q = HOME.copy()
    q[5] = 0.3
    assert full.within_limits(q) and not fr3.within_limits(q) and not fr3.is_valid(q)
    assert not full.valid_many(np.array([HOME + 3.0 * np.eye(7)[3]]))[0]  # J4 = 0.64 rad


def test_valid_many_and_first_collision_agree_with_is_valid(full):
    rng = np.random.default_rng(5)
    qs = rng.uniform(full.q_min, full.q_max, (1500, 7))
    single = np.array([full.is_valid(q) for q in qs])
    assert 0.2 < single.mean() < 0.8  # both outcomes are exercised
    np.testing.assert_array_equal(full.valid_many(qs), single)
    np.testing.assert_array_equal([full.first_collision(q) is None for q in qs[:400]], single[:400])
    # the clearance's sign is the validity (within limits; fcl's boolean test is good to 1e-6 m)
    for q, v in zip(qs[:300], single[:300], strict=True):
        c = full.clearance(q)
        if abs(c) > 1e-6:
            assert (c > 0) == v, (c, v)


def test_exact_numpy_distances_match_brute_force_and_fcl():
    rng = np.random.default_rng(2)
    req = fcl.DistanceRequest()
    t = np.linspace(0.0, 1.0, 20001)[:, None]
    for _ in range(200):
        p0, p1, q0, q1 = rng.uniform(-0.5, 0.5, (4, 3))
        lo = rng.uniform(-0.3, 0.0, 3)
        hi = lo + rng.uniform(0.01, 0.4, 3)
        d_box = np.sqrt(segment_box_dist2(p0[None], p1[None], lo[None], hi[None])[0])
        d_seg = np.sqrt(segment_segment_dist2(p0, p1, q0, q1))
        # brute force on a fine grid of the first segment (grid error < 0.5 * 1e-4 * |p1 - p0| m)
        x = p0 + t * (p1 - p0)
        gap = np.maximum(np.maximum(lo - x, x - hi), 0.0)
        bf_box = np.sqrt((gap * gap).sum(1)).min()
        # every grid point of the first segment against the second (a point is a degenerate segment)
        bf_seg = np.sqrt(segment_segment_dist2(x, x, q0[None], q1[None]).min())
        assert d_box <= bf_box + 1e-12 and d_box == pytest.approx(bf_box, abs=1e-4)
        assert d_seg <= bf_seg + 1e-12 and d_seg == pytest.approx(bf_seg, abs=1e-4)
        # fcl (GJK) agrees to its own tolerance, about 1e-4 m for capsule-box distances
        def capsule(a, b):
            axis = b - a
            z = axis / np.linalg.norm(axis)
            xx = np.cross([1.0, 0.0, 0.0] if abs(z[0]) < 0.9 else [0.0, 1.0, 0.0], z)
            xx /= np.linalg.norm(xx)
            rot = np.stack([xx, np.cross(z, xx), z], axis=1)
            return fcl.CollisionObject(fcl.Capsule(1e-3, float(np.linalg.norm(axis))),
                                       fcl.Transform(rot, 0.5 * (a + b)))
        box = fcl.CollisionObject(fcl.Box(*(hi - lo)), fcl.Transform(np.eye(3), 0.5 * (lo + hi)))
        f_box = fcl.distance(capsule(p0, p1), box, req, fcl.DistanceResult()) + 1e-3
        f_seg = fcl.distance(capsule(p0, p1), capsule(q0, q1), req, fcl.DistanceResult()) + 2e-3
        if f_box > 2e-3:
            assert d_box == pytest.approx(f_box, abs=2e-4)
        if f_seg > 3e-3:
            assert d_seg == pytest.approx(f_seg, abs=1e-6)
    # parallel and degenerate segments
    a, b = np.array([0.0, 0.0, 0.0]), np.array([1.0, 0.0, 0.0])
    assert segment_segment_dist2(a, b, a + [0.5, 0.2, 0.0], b + [0.5, 0.2, 0.0]) == pytest.approx(0.04)
    assert segment_segment_dist2(a, b, a + [2.0, 0.0, 0.0], b + [2.0, 0.0, 0.0]) == pytest.approx(1.0)
    assert segment_segment_dist2(a, a, b, b) == pytest.approx(1.0)
    lo, hi = np.zeros((1, 3)), np.ones((1, 3))
    assert segment_box_dist2(np.array([[0.5, 0.5, 2.0]]), np.array([[0.5, 0.5, 3.0]]), lo, hi)[0] == pytest.approx(1.0)
    assert segment_box_dist2(np.array([[-1.0, 0.5, 0.5]]), np.array([[2.0, 0.5, 0.5]]), lo, hi)[0] == 0.0


# ---------------------------------------------------------------------------------------
# straight segments

def test_segment_valid_catches_a_thin_wall_a_coarse_step_misses():
    qa, qb = HOME.copy(), HOME.copy()
    qa[0], qb[0] = -0.6, 0.6  # J1 sweeps the holder sideways (along lab x) in front of the robot
    q_wall = qa + 0.25 * (qb - qa)
    wall = LabBox("thin_wall", "test", (0.002, 0.06, 0.06), tuple(holder_cylinder_centre(q_wall)))
    scene = scene_for(SC, "full", extra_boxes=[wall])
    assert scene.is_valid(qa) and scene.is_valid(qb)
    assert not scene.is_valid(q_wall) and "thin_wall" in scene.first_collision(q_wall)
    # a 0.6 rad step checks s = 0, 0.5, 1 only: all clear of the 2 mm wall
    assert scene.segment_valid(qa, qb, 0.6)
    assert not scene.segment_valid(qa, qb, SC.planning.check_step_rad)
    assert scene_for(SC, "full").segment_valid(qa, qb, SC.planning.check_step_rad)  # the wall is the cause


def test_segment_valid_includes_the_end_points(full):
    assert not full.segment_valid(HOME, FOREARM_IN_TABLE, 10.0)
    assert not full.segment_valid(FOREARM_IN_TABLE, HOME, 10.0)
    assert full.segment_valid(HOME, HOME, 0.01)
    with pytest.raises(ValueError):
        full.segment_valid(HOME, HOME, 0.0)
