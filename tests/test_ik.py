"""The kinematic URDF (drivers.urdf.arm_urdf) and the way-point IK (hil.planning.ik).

Every IK result is checked with drivers.robot_model.forward_kinematics, an implementation
independent of pinocchio: the sample centre must sit at the isocentre and the beam must
cross the sample along the way-point's direction. Lengths in m, angles in rad.
"""

from __future__ import annotations

import dataclasses
import math
import xml.etree.ElementTree as ET

import numpy as np
import pinocchio as pin
import pytest

from drivers.config import Scenario, TrajectoryConfig
from drivers.robot_model import base_transform, forward_kinematics, holder_frames, limits_for
from drivers.urdf import arm_urdf
from hil.planning.ik import DUPLICATE_RAD, ArmKinematics, kinematics_for
from hil.planning.sampling import lab_from_sample_rotation, sample_waypoints

E_X = np.array([1.0, 0.0, 0.0])

#: Accuracy asked of a way-point: 0.1 mm and 0.05 deg (far above the solver's 1e-6 m / 1e-6
#: rad tolerance; the tighter bound is checked too).
POS_TOL_M = 1e-4
DIR_TOL_RAD = math.radians(0.05)
#: The solver converges to 1e-6 m and 1e-6 rad in pinocchio; the independent forward
#: kinematics agrees with it to ~1e-15 m, so 1.01e-6 bounds the error it measures.
SOLVER_TOL = 1.01e-6


def _curved() -> Scenario:
    s = Scenario()
    return dataclasses.replace(s, holder=dataclasses.replace(s.holder, gripper="curved"))


def _moved_base() -> Scenario:
    s = Scenario()
    return dataclasses.replace(s, lab=dataclasses.replace(s.lab, robot_base_xyz_m=(0.1, -0.5, -0.4),
                                                          robot_base_yaw_deg=75.0))


@pytest.fixture(scope="module")
def arm() -> ArmKinematics:
    return kinematics_for(Scenario())


def _random_directions(n: int, seed: int) -> np.ndarray:
    v = np.random.default_rng(seed).normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _independent_view_error(scenario: Scenario, q: np.ndarray, direction: np.ndarray) -> tuple[float, float]:
    """(distance of the sample centre from the isocentre, m; angle of R d from e_x, rad) from
    drivers.robot_model.forward_kinematics, not pinocchio."""
    lab = scenario.lab
    base = base_transform(lab.robot_base_xyz_m, math.radians(lab.robot_base_yaw_deg))
    t = forward_kinematics(q, base)[8] @ holder_frames(scenario.holder, scenario.sample)["sample_centre"]
    beam = t[:3, :3] @ direction
    return float(np.linalg.norm(t[:3, 3])), float(math.acos(min(1.0, beam @ E_X)))


# ---------------------------------------------------------------------------------------
# the URDF

@pytest.mark.parametrize("model", ["panda", "fr3"])
def test_kinematic_urdf_parses_with_seven_joints_and_the_official_limits(model):
    s = dataclasses.replace(Scenario(), robot=dataclasses.replace(Scenario().robot, model=model))
    text = arm_urdf(s.robot.model, s.payload)
    root = ET.fromstring(text)
    assert [l.get("name") for l in root.iter("link")][:9] == [f"panda_link{k}" for k in range(9)]
    assert not list(root.iter("mesh"))
    m = pin.buildModelFromXML(text)
    lim = limits_for(model)
    assert m.nq == 7 and m.nv == 7
    assert list(m.names)[1:] == [f"panda_joint{k}" for k in range(1, 8)]
    # official values written with full precision: equal, not merely close
    np.testing.assert_array_equal(m.lowerPositionLimit, lim.q_min)
    np.testing.assert_array_equal(m.upperPositionLimit, lim.q_max)
    np.testing.assert_array_equal(m.velocityLimit, lim.dq_max)
    np.testing.assert_array_equal(m.effortLimit, lim.tau_max)
    for name in ("panda_link8", "holder_cylinder", "sample_centre"):
        assert m.existFrame(name)


@pytest.mark.parametrize("scenario", [Scenario(), _curved()], ids=["straight", "curved"])
def test_kinematic_urdf_holder_frames_equal_holder_frames(scenario):
    """The fixed frames on the flange reproduce holder_frames (the curved gripper's
    cylinder is turned by pitch pi/2, the gimbal case of URDF rpy); 1e-12 is round-off."""
    m = pin.buildModelFromXML(arm_urdf(scenario.robot.model, scenario.payload))
    d = m.createData()
    pin.framesForwardKinematics(m, d, np.zeros(7))
    flange = d.oMf[m.getFrameId("panda_link8")]
    frames = holder_frames(scenario.holder, scenario.sample)
    for name, key in (("holder_cylinder", "cylinder"), ("sample_centre", "sample_centre")):
        rel = flange.actInv(d.oMf[m.getFrameId(name)]).homogeneous
        np.testing.assert_allclose(rel, frames[key], atol=1e-12)


# ---------------------------------------------------------------------------------------
# forward kinematics

@pytest.mark.parametrize("scenario", [Scenario(), _curved(), _moved_base()], ids=["default", "curved", "base"])
def test_sample_pose_matches_the_independent_forward_kinematics(scenario):
    """Lab-frame flange and sample_centre poses equal forward_kinematics(q, base)[8] (and
    @ holder_frames) on random q within the limits, to 1e-9 (measured ~1e-15)."""
    arm = kinematics_for(scenario)
    lim = limits_for(scenario.robot.model)
    rng = np.random.default_rng(7)
    centre = holder_frames(scenario.holder, scenario.sample)["sample_centre"]
    base = base_transform(scenario.lab.robot_base_xyz_m, math.radians(scenario.lab.robot_base_yaw_deg))
    np.testing.assert_allclose(arm.base, base, atol=1e-15)
    for _ in range(50):
        q = rng.uniform(lim.q_min, lim.q_max)
        flange = forward_kinematics(q, base)[8]
        np.testing.assert_allclose(arm.flange_pose(q), flange, atol=1e-9)
        np.testing.assert_allclose(arm.sample_pose(q), flange @ centre, atol=1e-9)
        # every joint frame too: pinocchio's joint k frame is link k
        pin.forwardKinematics(arm.model, arm.data, q)
        links = forward_kinematics(q, base)
        for k in range(1, 8):
            np.testing.assert_allclose(arm.data.oMi[k].homogeneous, links[k], atol=1e-9)


def test_view_error_measures_distance_and_beam_angle(arm):
    rng = np.random.default_rng(8)
    for _ in range(10):
        q = rng.uniform(arm.q_lo, arm.q_hi)
        d = _random_directions(1, int(rng.integers(1000)))[0]
        pos, ang = arm.view_error(q, d)
        ipos, iang = _independent_view_error(Scenario(), q, d)  # the arm fixture's scenario
        assert pos == pytest.approx(ipos, abs=1e-12)
        assert ang == pytest.approx(iang, abs=1e-7)  # acos near 0 loses ~1e-8


# ---------------------------------------------------------------------------------------
# IK

def test_solve_reaches_the_pose_exactly_including_the_roll(arm):
    d = np.array([0.3, -0.5, 0.2])
    d /= np.linalg.norm(d)
    for roll in (0.0, 1.0, -2.5):
        q = None
        for seed in arm.reference_seeds():
            q = arm.solve(d, roll, seed)
            if q is not None:
                break
        assert q is not None
        t = arm.sample_pose(q)
        np.testing.assert_allclose(t[:3, 3], 0.0, atol=SOLVER_TOL)
        np.testing.assert_allclose(t[:3, :3], lab_from_sample_rotation(d, roll), atol=2 * SOLVER_TOL)
        assert arm.roll_of(q, d) == pytest.approx(math.remainder(roll, 2 * math.pi), abs=2 * SOLVER_TOL)


def test_solve_from_a_near_seed_stays_near_it(arm):
    """Seeded 0.02 rad per joint off a solution, the solver returns (close to) it: damped
    least squares takes the smallest joint motion, so continuation along a path works."""
    d = _random_directions(1, 11)[0]
    q0 = arm.candidates(d, 4, 1, arm.reference_seeds())[0]
    rng = np.random.default_rng(12)
    for _ in range(5):
        seed = np.clip(q0 + rng.uniform(-0.02, 0.02, 7), arm.q_lo, arm.q_hi)
        q = arm.solve(d, arm.roll_of(q0, d), seed)
        assert q is not None
        assert np.linalg.norm(q - q0) < 0.1


def test_solve_returns_none_when_the_isocentre_is_out_of_reach():
    """A base 2 m from the isocentre: the arm (reach 0.855 m from the shoulder) cannot."""
    s = Scenario()
    far = kinematics_for(dataclasses.replace(s, lab=dataclasses.replace(s.lab, robot_base_xyz_m=(0.0, -2.0, -0.4))))
    for seed in far.reference_seeds():
        assert far.solve(E_X, 0.0, seed) is None
    assert far.candidates(E_X, 4, 3, far.reference_seeds()) == []


def test_solutions_respect_the_official_limits_not_the_wider_urdf_ones():
    """A margin makes the solver keep inside official limits minus the margin, even when
    seeded outside (seeds are clipped in)."""
    arm = kinematics_for(Scenario(), limit_margin_rad=0.05)
    lim = limits_for("panda")
    np.testing.assert_allclose(arm.q_lo, np.array(lim.q_min) + 0.05)
    seed = np.array(lim.q_max) + 0.0698  # the stock URDF's upper limits
    for d in _random_directions(10, 13):
        for q in arm.candidates(d, 6, 6, [seed, *arm.reference_seeds()]):
            assert np.all(q >= arm.q_lo) and np.all(q <= arm.q_hi)


@pytest.mark.parametrize("scenario", [Scenario(), _curved()], ids=["straight", "curved"])
def test_candidates_view_random_directions_accurately(scenario):
    """For 30 random view directions every solution puts the sample centre within 0.1 mm of
    the isocentre (in fact within the solver's 1e-6 m) and the beam within 0.05 deg (in fact
    1e-6 rad) of the direction, by the independent forward kinematics; solutions are inside
    the official limits and pairwise distinct; most directions are reached (collisions are
    not checked here; the Panda reaches every direction for some roll in this lab)."""
    arm = kinematics_for(scenario)
    lim = limits_for(scenario.robot.model)
    reached = 0
    for d in _random_directions(30, 21):
        sols = arm.candidates(d, rolls=12, keep=6, seeds=arm.reference_seeds())
        reached += bool(sols)
        assert len(sols) <= 6
        for q in sols:
            pos, ang = _independent_view_error(scenario, q, d)
            assert pos < POS_TOL_M and ang < DIR_TOL_RAD
            assert pos < SOLVER_TOL and ang < 2 * SOLVER_TOL
            assert np.all(q > lim.q_min) and np.all(q < lim.q_max)  # strictly inside
        for i in range(len(sols)):
            for j in range(i):
                assert np.linalg.norm(sols[i] - sols[j]) > DUPLICATE_RAD
    assert reached >= 27  # measured 30 of 30


def test_candidates_are_diverse_and_start_near_the_first_seed(arm):
    d = np.array([0.0, 1.0, 0.0])
    all_sols = arm.candidates(d, 12, 64, arm.reference_seeds())
    assert len(all_sols) >= 6
    prev = all_sols[3]
    sols = arm.candidates(d, 12, 6, [prev, *arm.reference_seeds()])
    assert len(sols) == 6
    assert np.linalg.norm(sols[0] - prev) < DUPLICATE_RAD + 0.05  # continuation from the previous way-point
    # farthest-point selection: the kept ones are spread, no two closer than 0.3 rad
    dmin = min(np.linalg.norm(a - b) for i, a in enumerate(sols) for b in sols[:i])
    assert dmin > 0.3


def test_candidates_apply_the_validity_check(arm):
    d = np.array([0.0, -1.0, 0.0])
    assert arm.candidates(d, 12, 6, arm.reference_seeds(), is_valid=lambda q: False) == []
    sols = arm.candidates(d, 12, 6, arm.reference_seeds(), is_valid=lambda q: q[0] < 0.0)
    assert sols and all(q[0] < 0.0 for q in sols)
    assert len(arm.candidates(d, 4, 2, [])) == 2  # no seeds given: the reference seeds


def test_reference_seeds_are_inside_the_limits_and_at_the_isocentre(arm):
    seeds = arm.reference_seeds()
    assert 1 <= len(seeds) <= 4
    for q in seeds:
        assert arm.within_limits(q)
        assert arm.view_error(q, E_X)[0] < SOLVER_TOL


def test_most_healpix_waypoints_have_solutions(arm):
    """Every 10th of the paper's 1200 HEALPix way-points (n_side 10), rolls 12, seeded by the
    previous way-point's solutions as in planning: at least 90 % reached (measured 100 %,
    collisions not checked)."""
    wps = sample_waypoints(TrajectoryConfig(n_side=10))[::10]
    prev: list[np.ndarray] = []
    reached = 0
    for w in wps:
        sols = arm.candidates(w.direction, 12, 6, [*prev, *arm.reference_seeds()])
        reached += bool(sols)
        prev = sols[:2] if sols else prev
    assert reached >= 0.9 * len(wps)


@pytest.mark.slow
def test_all_1200_healpix_waypoints_have_solutions(arm):
    """All 1200 way-points of n_side 10 with rolls 12 (slow: ~20 s)."""
    prev: list[np.ndarray] = []
    reached = 0
    wps = sample_waypoints(TrajectoryConfig(n_side=10))
    for w in wps:
        sols = arm.candidates(w.direction, 12, 6, [*prev, *arm.reference_seeds()])
        reached += bool(sols)
        prev = sols[:2] if sols else prev
    assert reached >= 0.95 * len(wps)
