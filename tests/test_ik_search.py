"""The exhaustive grid IK of views (hil.planning.ik_search): it finds every valid grid configuration,
and a view is unreachable exactly when the scene blocks every one of them."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.config import scenario_from_dict
from drivers.robot_model import base_transform, forward_kinematics, holder_frames
from hil.planning.analytic_ik import ik_flange
from hil.planning.ik_search import SearchGrid, ViewSearch
from hil.planning.sampling import lab_from_sample_rotation, sample_waypoints
from hil.planning.scene import scene_for

GRID = SearchGrid(roll_step_deg=30.0, q7_step_deg=12.0)


@pytest.fixture(scope="module")
def setup():
    sc = scenario_from_dict({"seed": 2, "trajectory": {"kind": "spherical", "n_side": 2}})
    scene = scene_for(sc)
    return sc, scene, ViewSearch(sc, GRID, scene.valid_many)


def _sample_centre(sc, q):
    base = base_transform(sc.lab.robot_base_xyz_m, math.radians(sc.lab.robot_base_yaw_deg))
    return forward_kinematics(q, base)[8] @ holder_frames(sc.holder, sc.sample)["sample_centre"]


def test_grid_covers_roll_and_q7_at_the_stated_steps():
    g = SearchGrid(10.0, 3.0)
    assert len(g.rolls_rad()) == 36 and np.allclose(np.diff(np.degrees(g.rolls_rad())), 10.0)
    q7 = g.q7_rad()
    assert q7[0] == pytest.approx(-2.8973) and q7[-1] == pytest.approx(2.8973)
    assert np.degrees(np.diff(q7)).max() <= 3.0 + 1e-9
    with pytest.raises(ValueError, match="roll_step_deg"):
        SearchGrid(0.0, 3.0)


def test_every_solution_views_the_sample_at_the_isocentre(setup):
    sc, scene, search = setup
    d = np.array([0.3, -0.5, 0.4])
    d /= np.linalg.norm(d)
    sol = search.solve(d)
    assert sol.count > 0
    for q, roll in zip(sol.q[::7], sol.roll_rad[::7], strict=True):
        t = _sample_centre(sc, q)
        assert np.linalg.norm(t[:3, 3]) < 1e-9
        assert np.allclose(t[:3, :3] @ d, [1.0, 0.0, 0.0], atol=1e-9)  # viewed along the beam
        assert np.allclose(t[:3, :3], lab_from_sample_rotation(d, roll), atol=1e-9)  # at its roll
        assert scene.is_valid(q)


def test_finds_every_random_valid_grid_configuration(setup):
    """Random views, rolls and q7 values of the grid, random branches: every configuration
    that is valid in the scene is among the search's solutions of its view."""
    sc, scene, search = setup
    rng = np.random.default_rng(5)
    rolls, q7s = GRID.rolls_rad(), GRID.q7_rad()
    checked = 0
    while checked < 25:
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        r, q7 = rng.choice(rolls), rng.choice(q7s)
        q, ok = ik_flange(search.flange_targets(d, [r]), np.array([q7]))
        q = q[ok]
        q = q[scene.valid_many(q)] if len(q) else q
        if not len(q):
            continue
        target = q[rng.integers(len(q))]
        sol = search.solve(d)
        assert np.abs(sol.q - target).max(axis=1).min() < 1e-9, "a valid grid configuration was missed"
        checked += 1


def test_a_validity_that_rejects_one_view_marks_exactly_that_view_unreachable(setup):
    """The search only reports what the validity function lets through: rejecting every
    configuration that views along one direction makes exactly that way-point unreachable."""
    sc, scene, search = setup
    reachable = [w for w in sample_waypoints(sc.trajectory) if search.solve(w.direction).count]
    assert len(reachable) >= 10
    blocked = reachable[len(reachable) // 2]
    base = base_transform(sc.lab.robot_base_xyz_m, math.radians(sc.lab.robot_base_yaw_deg))
    f_s = holder_frames(sc.holder, sc.sample)["sample_centre"]

    def valid_but_blocked(qs):
        t = forward_kinematics(qs, base)[:, 8] @ f_s
        views = np.einsum("nij,j->ni", t[:, :3, :3], blocked.direction)
        return scene.valid_many(qs) & ~(views[:, 0] > 1 - 1e-9)

    outcome = [ViewSearch(sc, GRID, valid_but_blocked).solve(w.direction).count > 0 for w in reachable]
    assert outcome.count(False) == 1 and not outcome[reachable.index(blocked)]


def test_the_link_prefilter_drops_nothing_the_full_check_accepts(setup):
    """Rolls and (roll, q7) cells rejected by ``PlanningScene.links_clear`` (link 7 and the
    holder by the flange pose, link 6 by roll and q7) hold no valid configuration: the search
    with the prefilter returns exactly the solutions of the search without it."""
    sc, scene, plain = setup
    fast = ViewSearch(sc, GRID, scene.valid_many, scene.links_clear)
    rng = np.random.default_rng(3)
    rejected = 0
    for d in rng.normal(size=(12, 3)):
        d /= np.linalg.norm(d)
        a, b = fast.solve(d), plain.solve(d)
        assert a.count == b.count and np.array_equal(a.q, b.q) and np.array_equal(a.roll_rad, b.roll_rad)
        lab7 = fast._base @ fast.flange_targets(d) @ fast._link7_from_flange
        rejected += int((~scene.links_clear((7, 8), lab7)).sum())
    assert rejected > 0  # the prefilter did reject rolls, so the comparison means something


def test_links_clear_refuses_links_not_fixed_in_the_named_frame(setup):
    _, scene, _ = setup
    with pytest.raises(ValueError, match="not fixed"):
        scene.links_clear((6, 7), np.eye(4)[None])
