"""The planning scene's exact narrow phase (planning.link_geometry = "hulls", issue 12): the
links as the convex hulls of their meshes, the capsules only as the broad phase."""

from __future__ import annotations

import fcl
import numpy as np
import pytest

from drivers.config import load_scenario
from drivers.link_geometry import ArmHulls, placed_objects
from drivers.robot_model import forward_kinematics, limits_for
from hil.planning.ik_search import SearchGrid, ViewSearch
from hil.planning.scene import scene_for

LIM = limits_for("panda")


@pytest.fixture(scope="module")
def scenes():
    cap = scene_for(load_scenario("configs/default.toml", ("planning.link_geometry='capsules'",)))
    hull = scene_for(load_scenario("configs/default.toml", ("planning.link_geometry='hulls'",)))
    return cap, hull


def test_hulls_accept_everything_the_capsules_accept_and_more(scenes):
    cap, hull = scenes
    qs = np.random.default_rng(1).uniform(LIM.q_min, LIM.q_max, (2000, 7))
    a, b = cap.valid_many(qs), hull.valid_many(qs)
    # the capsules enclose the hulls: never stricter, except on the pair the capsules cannot
    # check (links 5 and 7: their capsules overlap where the hulls are apart), which the hulls
    # do check: every configuration only the capsules accept has those hulls within the padding
    arm = ArmHulls([5, 7])
    req = fcl.DistanceRequest(enable_signed_distance=True)
    for q in qs[a & ~b]:
        arm.place(forward_kinematics(q, hull.base))
        d = min(fcl.distance(x, y, req, fcl.DistanceResult()) for x in arm.objects_of(5) for y in arm.objects_of(7))
        assert d < hull.self_collision_padding_m + 1e-4, d
    assert (a & ~b).sum() < 0.01 * len(qs)
    assert b.sum() > a.sum() + 50  # and the hulls are tighter: the difference is real
    for q in qs[:200]:
        assert hull.is_valid(q) == hull.valid_many(q[None])[0]


def test_a_hull_valid_configuration_keeps_the_padding_from_every_obstacle(scenes):
    """Independently of the scene's code: the hull pieces placed by forward kinematics, their
    fcl distance to every obstacle box the link is checked against is at least the padding."""
    _, hull = scenes
    qs = np.random.default_rng(2).uniform(LIM.q_min, LIM.q_max, (600, 7))
    ok = hull.valid_many(qs)
    boxes = [(o, fcl.CollisionObject(fcl.Box(*o.size_m), fcl.Transform(np.eye(3), np.array(o.centre_m))))
             for o in hull.obstacles]
    req = fcl.DistanceRequest(enable_signed_distance=True)
    checked = 0
    for q in qs[ok]:
        frames = forward_kinematics(q, hull.base)
        for link, obj in placed_objects(frames, range(1, 8)):
            for o, box in boxes:
                if link in o.links:
                    d = fcl.distance(obj, box, req, fcl.DistanceResult())
                    assert d >= o.padding_m - 1e-4, (link, o.name, d)
                    checked += 1
    assert checked > 1000


def test_the_search_prefilter_stays_exact_with_hulls(scenes):
    _, hull = scenes
    sc = load_scenario("configs/default.toml", ("planning.link_geometry='hulls'",))  # hull's scenario
    grid = SearchGrid(30.0, 12.0)
    fast = ViewSearch(sc, grid, hull.valid_many, hull.links_clear)
    plain = ViewSearch(sc, grid, hull.valid_many)
    for d in np.random.default_rng(4).normal(size=(6, 3)):
        d /= np.linalg.norm(d)
        assert np.array_equal(fast.solve(d).q, plain.solve(d).q)


def test_the_hull_scene_has_its_own_environment_id(scenes):
    cap, hull = scenes
    assert [o for o in hull.describe() if o["name"] == "link_hulls"]
    assert not [o for o in cap.describe() if o["name"] == "link_hulls"]
