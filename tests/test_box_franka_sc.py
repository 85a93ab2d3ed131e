"""The box checks self-collision on Franka's published self-collision volumes (issue 12,
item 3), not on the planner's capsules: the table, the holder's bounds, the checked pairs,
the closed-form distance against python-fcl, the conservative-advancement bounds, and the
box firing exactly at the first cycle that comes within the safety distance."""

from __future__ import annotations

import dataclasses
import math

import fcl
import numpy as np
import pytest

from drivers.config import HolderConfig, Scenario, scenario_from_dict
from drivers.robot_model import (capsule_frame, forward_kinematics, holder_capsules, holder_frames, limits_for,
                                 self_collision_pairs)
from hil.planning.timing import time_segment
from sim.box import DT, ControllerBox
from sim.backends import box_for
from drivers.franka_volumes import BOX_SELF_COLLISION_PAIRS, FRANKA_SC_VOLUMES
from sim.franka_sc import (box_capsules, box_self_collision_model,
                           franka_sc_capsules)
from sim.phantom import solids
from sim.self_collision import HOLDER_LINK, SelfCollisionModel, planner_capsules, segment_distance, segment_distances

LIM = limits_for("panda")
HOME = np.radians([0.0, -45.0, 0.0, -135.0, 0.0, 90.0, 45.0])
SC = Scenario()
MARGIN = SC.box.self_collision_margin_m


def scenario(**box) -> Scenario:
    return scenario_from_dict({"seed": 3, "box": box} if box else {"seed": 3})


def run(box: ControllerBox, rows: np.ndarray):
    box.start_motion()
    return box.stream(rows)


def extrapolated(rows: np.ndarray, q0: np.ndarray, horizon_s: float) -> np.ndarray:
    """The box's look-ahead state per row (measured = commanded here: no offsets)."""
    h = np.vstack([q0, q0, rows])
    v = np.diff(h, axis=0) / DT
    a = np.diff(v, axis=0) / DT
    return rows + v[1:] * horizon_s + 0.5 * a * horizon_s * horizon_s


# ---------------------------------------------------------------------------------------
# an independent reference: fcl capsules placed straight from the table

def _rot_z(a: float) -> np.ndarray:
    t = np.eye(4)
    t[:2, :2] = [[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]
    return t


class FclReference:
    """Franka's bare volumes (and the holder's capsules) as fcl objects, placed from the
    PANDA_FACTS table by their own transforms (centre, axis turned onto z, link 7's +45 deg)."""

    def __init__(self, holder, sample):
        self.items = []  # (link, local 4x4, fcl object)
        for v in FRANKA_SC_VOLUMES:
            local = _rot_z(math.pi / 4 if v.link == 7 else 0.0)
            local[:3, 3] = local[:3, :3] @ np.array(v.centre)
            if v.axis == "x":  # fcl's capsule runs along its z: turn z onto x (+90 deg about y)
                local[:3, :3] = local[:3, :3] @ np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
            self.items.append((v.link, local, fcl.CollisionObject(fcl.Capsule(v.radius, v.length), fcl.Transform())))
        for p0, p1, r in holder_capsules(holder, sample):
            length = float(np.linalg.norm(np.subtract(p1, p0)))
            self.items.append((HOLDER_LINK, capsule_frame(p0, p1),
                               fcl.CollisionObject(fcl.Capsule(r, length), fcl.Transform())))
        self.pairs = [(i, j) for i in range(len(self.items)) for j in range(i + 1, len(self.items))
                      if tuple(sorted((self.items[i][0], self.items[j][0]))) in set(BOX_SELF_COLLISION_PAIRS)]
        self.req, self.res = fcl.DistanceRequest(), fcl.DistanceResult()

    def gap(self, q: np.ndarray) -> tuple[float, tuple[int, int]]:
        """Smallest distance (m) between the bare volumes of the checked pairs at q, and its links."""
        frames = forward_kinematics(q)
        for link, local, obj in self.items:
            t = frames[link] @ local
            obj.setTransform(fcl.Transform(t[:3, :3], t[:3, 3]))
        best = (math.inf, (-1, -1))
        for i, j in self.pairs:
            d = fcl.distance(self.items[i][2], self.items[j][2], self.req, self.res)
            if d < best[0]:
                best = (d, (self.items[i][0], self.items[j][0]))
        return best


@pytest.fixture(scope="module")
def ref() -> FclReference:
    return FclReference(SC.holder, SC.sample)


# ---------------------------------------------------------------------------------------
# the model

def test_the_table_is_franka_s_volumes_with_link7_turned():
    caps = franka_sc_capsules(0.0)
    assert [c.link for c in caps] == [0, 1, 2, 3, 4, 5, 5, 6, 7, 7]
    assert [c.radius for c in caps] == [0.06, 0.06, 0.06, 0.06, 0.06, 0.06, 0.025, 0.05, 0.04, 0.03]
    lengths = [float(np.linalg.norm(c.p1 - c.p0)) for c in caps]
    np.testing.assert_allclose(lengths, [0.03, 0.283, 0.12, 0.15, 0.12, 0.10, 0.14, 0.08, 0.14, 0.01], atol=1e-12)
    np.testing.assert_allclose(caps[0].p0, (-0.09, 0.0, 0.06), atol=1e-12)  # link 0 along x
    np.testing.assert_allclose(caps[1].p0, (0.0, 0.0, -0.333), atol=1e-12)  # link 1 from the base
    c45 = math.cos(math.pi / 4)
    np.testing.assert_allclose(caps[9].p0, (0.055 * c45, 0.055 * c45, 0.082), atol=1e-12)  # link 7's bump at +45 deg
    np.testing.assert_allclose(caps[9].p1, (0.065 * c45, 0.065 * c45, 0.082), atol=1e-12)
    inflated = franka_sc_capsules(0.01)
    np.testing.assert_allclose([c.radius - d.radius for c, d in zip(inflated, caps, strict=True)], 0.01, atol=1e-15)


@pytest.mark.parametrize("gripper", ["straight", "curved"])
def test_holder_capsules_bound_the_holder_primitives(gripper):
    """Every solid of the holder and sample lies inside the holder's capsules, the gripper's
    capsule has the gripper cylinder's radius and the POM cylinder's rims touch its capsule."""
    s = dataclasses.replace(Scenario(), holder=HolderConfig(gripper=gripper))
    h = s.holder
    caps = [c for c in box_capsules(h, s.sample, 0.0) if c.link == HOLDER_LINK]
    cyl = holder_frames(h, s.sample)["cylinder"]

    def depth(points: np.ndarray) -> np.ndarray:  # per point: how far inside the best capsule (m)
        d = np.array([segment_distances(points, points, c.p0[None], c.p1[None]) - c.radius for c in caps])
        return -d.min(axis=0)

    def circle(base, axis, r, n=720):
        axis = np.asarray(axis, float)
        u = np.cross(axis, [1.0, 0.0, 0.0] if abs(axis[0]) < 0.9 else [0.0, 1.0, 0.0])
        u /= np.linalg.norm(u)
        w = np.cross(axis, u)
        a = np.linspace(0, 2 * np.pi, n, endpoint=False)
        return np.asarray(base) + r * (np.cos(a)[:, None] * u + np.sin(a)[:, None] * w)

    def to_flange(p):
        return p @ cyl[:3, :3].T + cyl[:3, 3]

    worst_rim = []
    for sol in solids(h, s.sample):
        if sol.sign < 0:
            continue
        p = sol.params
        if sol.kind == "cylinder":
            ends = [p["base"], p["base"] + p["height"] * p["axis"]]
            pts = to_flange(np.vstack([circle(e, p["axis"], p["radius"]) for e in ends]))
            if sol.name == "tube outer":
                worst_rim.append(depth(pts))
        elif sol.kind == "box":
            signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
            pts = to_flange(p["centre"] + (signs * p["half_extents"]) @ p["rotation"].T)
        else:
            pts = to_flange(p["centre"][None])
        margin = p["radius"] if sol.kind == "sphere" else 0.0
        assert depth(pts).min() >= margin - 1e-12, sol.name
    # the tube's rims lie on its capsule (a tight bound)
    assert abs(np.concatenate(worst_rim)).max() < 1e-12
    # the gripper: a cylinder of the gripper's diameter on the flange axis (straight), or two legs
    rg = h.gripper_diameter_m / 2
    legs = ([((0, 0, 0), (0, 0, h.gripper_length_m))] if gripper == "straight" else
            [((0, 0, 0), (0, 0, h.curved_leg1_m)),
             ((0, 0, h.curved_leg1_m), (h.curved_leg2_m * math.cos(math.radians(h.curved_bend_deg)),
                                        h.curved_leg2_m * math.sin(math.radians(h.curved_bend_deg)), h.curved_leg1_m))])
    for (a, b), cap in zip(legs, caps, strict=False):
        assert cap.radius == rg
        axis = np.subtract(b, a) / np.linalg.norm(np.subtract(b, a))
        pts = np.vstack([circle(a, axis, rg), circle(b, axis, rg)])
        assert depth(pts).min() >= -1e-12


def test_checked_pairs():
    pairs = set(BOX_SELF_COLLISION_PAIRS)
    assert not any(b - a == 1 for a, b in pairs)  # adjacent links (and holder / link 7) never
    assert (1, 3) not in pairs
    assert pairs == {(a, b) for a in range(9) for b in range(a + 2, 9)} - {(1, 3)}
    assert {(3, 5), (5, 7), (6, 8)} <= pairs and not {(3, 5), (5, 7), (6, 8)} & set(self_collision_pairs())
    model = box_self_collision_model(SC.holder, SC.sample, MARGIN)
    assert model.min_distance(HOME)[0] > 0.03  # home is well clear
    # why link 1 / link 3 is left out: Franka's own volumes overlap at ordinary postures
    l13 = SelfCollisionModel(box_capsules(SC.holder, SC.sample, 0.0), [(1, 3)])
    for q2_deg, gap_mm in ((90.0, -11.76), (-90.0, -11.76), (101.0, -20.58)):
        q = HOME.copy()
        q[1] = math.radians(q2_deg)
        assert l13.min_distance(q)[0] * 1000 == pytest.approx(gap_mm, abs=0.01)


def test_capsule_distance_agrees_with_fcl():
    """Closed-form capsule distances (scalar and vectorised) against python-fcl on random
    pairs: general, parallel, nearly point-like and penetrating ones."""
    rng = np.random.default_rng(7)
    req, res = fcl.DistanceRequest(), fcl.DistanceResult()

    def obj(p0, p1, r):
        t = capsule_frame(p0, p1)
        return fcl.CollisionObject(fcl.Capsule(r, float(np.linalg.norm(p1 - p0))), fcl.Transform(t[:3, :3], t[:3, 3]))

    rows, ref_d, mine = [], [], []
    for k in range(2000):
        a0 = rng.uniform(-0.3, 0.3, 3)
        a1 = a0 + rng.normal(0.0, 0.1, 3)
        b0 = rng.uniform(-0.3, 0.3, 3)
        kind = k % 4
        if kind == 1:  # parallel (or anti-parallel)
            b1 = b0 + (a1 - a0) * rng.uniform(-2.0, 2.0)
        elif kind == 2:  # nearly a sphere
            b1 = b0 + rng.normal(0.0, 1e-4, 3)
        else:
            b1 = b0 + rng.normal(0.0, 0.1, 3)
        ra, rb = rng.uniform(0.01, 0.08, 2)
        ref_d.append(fcl.distance(obj(a0, a1, ra), obj(b0, b1, rb), req, res))
        mine.append(segment_distance(a0.tolist(), a1.tolist(), b0.tolist(), b1.tolist()) - ra - rb)
        rows.append((a0, a1, b0, b1, ra, rb))
    ref_d, mine = np.array(ref_d), np.array(mine)
    a0, a1, b0, b1, ra, rb = (np.array(x) for x in zip(*rows, strict=True))
    vec = segment_distances(a0, a1, b0, b1) - ra - rb
    assert (ref_d > 0).sum() > 1500 and (ref_d <= 0).sum() > 20  # both cases covered
    np.testing.assert_allclose(mine, ref_d, atol=1e-6, rtol=0)  # also the penetration depths
    np.testing.assert_allclose(vec, ref_d, atol=1e-6, rtol=0)


def test_model_distances_agree_with_the_fcl_reference(ref):
    """The box's model (table -> capsules -> forward kinematics -> distances) against fcl
    objects placed independently from the table, at random configurations."""
    model = box_self_collision_model(SC.holder, SC.sample, 0.0)
    rng = np.random.default_rng(3)
    for q in rng.uniform(LIM.q_min, LIM.q_max, (200, 7)):
        d, pair = model.min_distance(q)
        d_ref, pair_ref = ref.gap(q)
        assert d == pytest.approx(d_ref, abs=1e-6)
        if d_ref > 0:
            assert pair == pair_ref


@pytest.mark.parametrize("gripper", ["straight", "curved"])
def test_conservative_advancement_bounds_hold(gripper):
    """For every checked capsule pair, no joint step changes the distance by more than the
    lever-arm bound sum_j |dq_j| W_j: the cycles the box skips are provably free."""
    s = dataclasses.replace(Scenario(), holder=HolderConfig(gripper=gripper))
    model = box_self_collision_model(s.holder, s.sample, MARGIN)
    rng = np.random.default_rng(5)
    worst = 0.0
    for k in range(400):
        q = rng.uniform(LIM.q_min, LIM.q_max)
        dq = rng.normal(0.0, 0.02 if k % 2 else 0.3, 7)
        if k % 3 == 0:  # one joint alone
            dq = np.where(np.arange(7) == k % 7, dq, 0.0)
        change = np.abs(model.pair_distances(q + dq) - model.pair_distances(q))
        bound = np.abs(dq) @ model._weights
        assert np.all(change <= bound + 1e-12)
        worst = max(worst, float((change / np.maximum(bound, 1e-15)).max()))
    assert worst > 0.5  # the bounds are not vacuous


# ---------------------------------------------------------------------------------------
# the box

def _fold_wrist(q6: float) -> np.ndarray:
    """Home with joint 6 turned to ``q6``: towards its upper limit link 7 folds onto link 5."""
    q = HOME.copy()
    q[5] = q6
    return q


def _q6_at_gap(ref: FclReference, gap_m: float) -> float:
    """The q6 (between home and the limit) at which the bare volumes are ``gap_m`` apart."""
    lo, hi = HOME[5], LIM.q_max[5] - 1e-4
    assert ref.gap(_fold_wrist(hi))[0] < gap_m < ref.gap(_fold_wrist(lo))[0]
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if ref.gap(_fold_wrist(mid))[0] > gap_m else (lo, mid)
    return lo


def test_folding_link7_onto_link5_fires_at_the_first_cycle_within_the_safety_distance(ref):
    target = _fold_wrist(_q6_at_gap(ref, 2 * MARGIN - 0.002))  # 2 mm inside twice the safety distance
    assert ref.gap(target)[1] == (5, 7)
    rows = time_segment(HOME, target, LIM, 0.5).sample().positions
    box = box_for(scenario())
    out = run(box, rows)
    assert out.status == "aborted"
    assert out.errors.names == ("self_collision_avoidance_violation",), out.detail
    assert "links 5 and 7" in out.detail and "link5_sc[0]" in out.detail and "link7_sc[0]" in out.detail
    ext = extrapolated(rows, HOME, box.cfg.self_collision_lookahead_s)
    gaps = [ref.gap(q) for q in ext]
    first = next(k for k, (g, _) in enumerate(gaps) if g <= 2 * MARGIN)
    assert gaps[first][1] == (5, 7) and gaps[first - 1][0] > 2 * MARGIN
    assert out.consumed == first  # the command of that cycle is the first one refused
    # with the whole motion sent one command at a time the box stops at the same cycle
    box1 = box_for(scenario())
    box1.start_motion()
    for k, row in enumerate(rows):
        o = box1.stream(row[None], finished=k == len(rows) - 1)
        if o.status == "aborted":
            break
    assert o.status == "aborted" and box1.cycle == box.cycle and box1.log_digest() == box.log_digest()


def test_stopping_just_outside_the_safety_distance_passes(ref):
    target = _fold_wrist(_q6_at_gap(ref, 2 * MARGIN + 0.001))  # 1 mm outside
    rows = time_segment(HOME, target, LIM, 0.5).sample().positions
    box = box_for(scenario())
    ext = extrapolated(rows, HOME, box.cfg.self_collision_lookahead_s)
    closest = min(ref.gap(q)[0] for q in ext)
    assert 2 * MARGIN < closest < 2 * MARGIN + 0.0012  # just outside along the whole motion
    out = run(box, rows)
    assert out.status == "finished", out.detail
    # the same motion with a safety distance 1 mm larger is refused
    out2 = run(box_for(scenario(self_collision_margin_m=MARGIN + 0.001)), rows)
    assert out2.errors.names == ("self_collision_avoidance_violation",)


def test_where_the_planner_capsules_overlap_franka_s_volumes_can_be_clear(ref):
    """The models differ: (1) home with joint 7 at 0 puts the planner's capsules of links 5
    and 7 7 mm into each other (the planner cannot check that pair at all) while Franka's are
    ~10 cm apart; (2) a folded elbow posture where the old box model (planner capsules plus the
    margin) fires while Franka's volumes stay clear: the box lets both motions through."""
    q1 = HOME.copy()
    q1[6] = 0.0
    p57 = SelfCollisionModel(planner_capsules(SC.holder, SC.sample, 0.0), [(5, 7)])
    f57 = SelfCollisionModel(box_capsules(SC.holder, SC.sample, 0.0), [(5, 7)])
    assert p57.min_distance(q1)[0] < -0.005
    assert f57.min_distance(q1)[0] > 0.09
    assert ref.gap(q1)[0] > 2 * MARGIN
    out = run(box_for(scenario()), time_segment(HOME, q1, LIM, 1.0).sample().positions)
    assert out.status == "finished", out.detail

    q2 = np.array([-0.972, -1.713, -1.319, -3.022, -0.247, 1.876, 2.228])
    rows = time_segment(HOME, q2, LIM, 0.5).sample().positions
    old_model = SelfCollisionModel(planner_capsules(SC.holder, SC.sample, MARGIN), self_collision_pairs(), MARGIN)
    d_old, pair_old = old_model.min_distance(q2)
    assert d_old < -0.01 and pair_old == (1, 5)  # the planner's capsules of links 1 and 5, inflated, overlap
    ext = extrapolated(rows, HOME, SC.box.self_collision_lookahead_s)
    assert min(ref.gap(q)[0] for q in ext) > 2 * MARGIN + 0.02
    out = run(box_for(scenario()), rows)
    assert out.status == "finished", out.detail
    old_box = box_for(scenario())
    old_box.self_collision = old_model  # the box as it was, on the planner's capsules
    out_old = run(old_box, rows)
    assert out_old.errors.names == ("self_collision_avoidance_violation",)
