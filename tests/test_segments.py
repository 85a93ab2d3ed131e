"""Segment planning: the straight line when it is free, a verified RRTConnect detour around an
obstacle on it, None for an unreachable goal, and the same path for the same seed."""

from __future__ import annotations

import hashlib
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import hil.planning.segments as segments
from drivers.config import Scenario
from drivers.lab_geometry import LabBox
from drivers.robot_model import home_rad
from hil.planning.scene import PlanningScene, scene_for
from hil.planning.segments import SegmentPath, path_valid, plan_segment

ROOT = Path(__file__).resolve().parent.parent
SC = Scenario()
PL = SC.planning
HOME = home_rad(SC)
#: J1 swings the arm from one side to the other: the holder sweeps along lab x in front of the robot.
QA = HOME + np.array([-0.8, 0, 0, 0, 0, 0, 0])
QB = HOME + np.array([0.8, 0, 0, 0, 0, 0, 0])
FOREARM_IN_TABLE = np.array([0.0, 1.7, 0.0, -2.0, 0.0, 1.5, 0.78])
#: Fine re-check of every edge in the tests, rad (finer than the planner's own 5e-3 rad).
FINE_STEP_RAD = 1e-3


def blocked_scene() -> PlanningScene:
    """The full scene plus a 12 cm block centred where the flange is halfway along the straight
    QA-QB line."""
    free = scene_for(SC)
    gripper = [c.name for c in free.capsules].index("holder_capsule0")  # starts at the flange origin
    flange_mid = free.capsule_segments(0.5 * (QA + QB))[gripper][0]
    return scene_for(SC, "full", extra_boxes=[LabBox("block", "test", (0.12, 0.12, 0.12), tuple(flange_mid))])


@pytest.fixture(scope="module")
def blocked() -> PlanningScene:
    return blocked_scene()


def test_free_straight_line_is_one_edge():
    scene = scene_for(SC)
    q1 = np.radians(SC.demo.waypoints_deg[0])
    path = plan_segment(scene, HOME, q1, PL, seed=1)
    assert isinstance(path, SegmentPath) and path.method == "straight"
    np.testing.assert_array_equal(path.waypoints, np.stack([HOME, q1]))
    assert path.planning_time_s > 0.0
    assert scene.segment_valid(HOME, q1, FINE_STEP_RAD)


def test_rrtconnect_goes_around_a_block_on_the_straight_line(blocked):
    assert blocked.is_valid(QA) and blocked.is_valid(QB)
    assert not blocked.segment_valid(QA, QB, PL.check_step_rad)
    assert "block" in blocked.first_collision(0.5 * (QA + QB))
    path = plan_segment(blocked, QA, QB, PL, seed=3)
    assert path is not None and path.method == "rrtconnect"
    w = path.waypoints
    assert w.ndim == 2 and w.shape[1] == 7 and len(w) >= 3  # at least one detour way-point
    np.testing.assert_array_equal(w[0], QA)
    np.testing.assert_array_equal(w[-1], QB)
    assert np.all(w >= blocked.q_min) and np.all(w <= blocked.q_max)
    for a, b in zip(w[:-1], w[1:], strict=False):  # every edge, re-checked 5x finer than the planner's verification
        assert blocked.segment_valid(a, b, FINE_STEP_RAD)
    assert path_valid(blocked, w, FINE_STEP_RAD)
    # the detour leaves the straight line: some way-point is far from it
    u = (QB - QA) / np.linalg.norm(QB - QA)
    off = [np.linalg.norm((q - QA) - np.dot(q - QA, u) * u) for q in w]
    assert max(off) > 0.05


def test_ompl_motion_validator_gives_a_verified_path_too(blocked):
    path = plan_segment(blocked, QA, QB, PL, seed=3, motion_check="ompl")
    assert path is not None and path.method == "rrtconnect"
    assert path_valid(blocked, path.waypoints, FINE_STEP_RAD)


def test_unreachable_start_or_goal_gives_none():
    scene = scene_for(SC)
    assert not scene.is_valid(FOREARM_IN_TABLE)
    assert plan_segment(scene, HOME, FOREARM_IN_TABLE, PL, seed=1) is None
    assert plan_segment(scene, FOREARM_IN_TABLE, HOME, PL, seed=1) is None
    outside = HOME.copy()
    outside[3] = 0.0  # J4 beyond the official -0.0698 rad
    assert plan_segment(scene, HOME, outside, PL, seed=1) is None


def test_same_seed_same_path(blocked):
    first = plan_segment(blocked, QA, QB, PL, seed=11)
    plan_segment(blocked, QA, QB, PL, seed=12)  # OMPL's RNGs have been used in between
    again = plan_segment(blocked, QA, QB, PL, seed=11)
    assert first is not None and again is not None
    np.testing.assert_array_equal(first.waypoints, again.waypoints)


def test_same_seed_same_path_in_a_fresh_process(blocked):
    here = plan_segment(blocked, QA, QB, PL, seed=11)
    code = (
        "import hashlib, numpy as np\n"
        "from tests.test_segments import QA, QB, PL, blocked_scene\n"
        "from hil.planning.segments import plan_segment\n"
        "p = plan_segment(blocked_scene(), QA, QB, PL, seed=11)\n"
        "print(hashlib.sha256(p.waypoints.tobytes()).hexdigest())\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == hashlib.sha256(here.waypoints.tobytes()).hexdigest()


def test_a_path_failing_the_verification_is_replanned_then_dropped(blocked, monkeypatch):
    calls = []

    def reject(scene, waypoints, step_rad):
        calls.append(step_rad)
        return False
    monkeypatch.setattr(segments, "path_valid", reject)
    assert plan_segment(blocked, QA, QB, PL, seed=3) is None
    assert calls == [PL.verify_step_rad] * segments._ATTEMPTS
