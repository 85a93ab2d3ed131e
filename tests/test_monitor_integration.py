"""The collision monitor guarding real motions in the simulated lab: objects injected into the
hutch (rendered by the sim D435s), the box braking, and runs that must not stop."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.config import FaultConfig, scenario_from_dict
from drivers.registry import make_cameras
from drivers.robot_model import limits_for
from sim.backends import sim_arm
from hil.execution.guard import MonitorGuard
from hil.planning.timing import time_segment
from safety.monitor import monitor_for

LIM = limits_for("panda")


def rig(**extra):
    data = {"seed": 3, "cameras": {"backend": "sim"}, **extra}
    sc = scenario_from_dict(data)
    drv = sim_arm(sc)
    cams = make_cameras(sc, drv)
    guard = MonitorGuard(monitor_for(sc), cams, sc.cameras.fps, sc.monitor.horizon_s)
    return sc, drv, guard


def swing(drv, dq0=0.9, f=0.3):
    home = drv.read_state().q
    q1 = home.copy()
    q1[0] += dq0  # joint 1 swings the whole arm sideways
    return time_segment(home, q1, LIM, f).sample()


def clearance(drv, name: str) -> float:
    """Smallest distance (m) between the arm (links 1..7 and holder) and obstacle ``name``,
    from pybullet's geometry: independent of the monitor."""
    lab = drv.lab
    body = lab.obstacles[name]
    pts = lab.client.getClosestPoints(lab.arm_id, body, 1.0)
    return min((p[8] for p in pts if p[3] != -1), default=1.0)


@pytest.mark.parametrize("shape, size", [("box", (0.08, 0.08, 0.08)), ("rod", (0.01, 0.6, 0.0))])
def test_object_moved_into_the_path_stops_the_arm_before_contact(shape, size):
    sc, drv, guard = rig()
    try:
        traj = swing(drv)
        # where the flange will be at 70 % of the motion; the object slides in there
        target = drv.lab.link_frames(traj.positions[int(0.7 * traj.n_cycles)])[8][:3, 3]
        # it slides in from the side over 0.1 s (a hand moving at 1.5 m/s), then stays in the path
        side = np.array([0.0, 0.0, 0.15]) if shape == "box" else np.array([0.0, -0.15, 0.0])
        start = target + side
        vel = -side / 0.1
        drv.box.inject(FaultConfig(kind="obstacle", shape=shape, size_m=size, motion=0, after_s=0.05,
                                   position_m=tuple(start), velocity_m_s=tuple(vel), move_s=0.1, duration_s=0.0))
        res = drv.execute(traj, guard.condition(traj))
        assert not res.completed, "the monitor did not stop the arm"
        st = drv.read_state()
        assert np.allclose(st.dq, 0.0)
        name = [n for n in drv.lab.obstacles if n.startswith("intruder")][0]
        dec = guard.last_decision
        assert dec.stop and dec.distance_m < sc.monitor.safety_distance_m
        # at rest (the object has stopped too): no contact, and clear of it by at least the
        # margin the planner keeps to obstacles (measured: 3.4 cm for the box, 4.7 cm for the rod)
        drv.wait(0.5)
        rest = clearance(drv, name)
        assert rest >= sc.planning.link_padding_m, f"clearance at rest {rest:.3f} m"
        assert not drv.lab.arm_contacts(st.q)
    finally:
        drv.close()


def test_object_beside_the_path_does_not_stop_it():
    sc, drv, guard = rig()
    try:
        traj = swing(drv)
        # above the forearm's start: beside the path of a sideways swing at constant height
        far = drv.lab.link_frames(traj.positions[0])[5][:3, 3] + np.array([0.0, 0.0, 0.3])
        drv.box.inject(FaultConfig(kind="obstacle", shape="box", size_m=(0.08, 0.08, 0.08), motion=0, after_s=0.1,
                                   position_m=tuple(far), duration_s=0.0))
        # the object is beside the path: over the whole motion at least 2 safety distances away
        drv.lab.add_box("probe", (0.04, 0.04, 0.04), tuple(far))
        gaps = [min(d for d in drv.lab.arm_obstacle_distances(q, 1.0)[1:]) for q in traj.positions[::50]]
        drv.lab.remove_body("probe")
        drv.lab.set_joint_positions(traj.positions[0])
        assert min(gaps) > 2 * sc.monitor.safety_distance_m
        res = drv.execute(traj, guard.condition(traj))
        assert res.completed, res.stop_reason
        assert guard.updates >= int(traj.duration_s * sc.cameras.fps) - 1  # it kept looking all along
    finally:
        drv.close()


def test_a_frozen_camera_stops_the_arm():
    sc, drv, guard = rig()
    try:
        traj = swing(drv)
        guard.cameras[1].read()
        guard.cameras[1].freeze()
        res = drv.execute(traj, guard.condition(traj))
        assert not res.completed and "stale" in res.stop_reason
        # it stops once the frozen frame is older than the limit (plus braking)
        assert drv.read_state().time_s < sc.monitor.max_frame_age_s + 1.0 / sc.cameras.fps + 0.3
    finally:
        drv.close()


@pytest.mark.slow  # the default suite's time (CI's 15 minutes); scripts/test.sh --slow runs it
def test_small_spherical_run_with_an_empty_hutch_has_no_stops(tmp_path):
    from hil.execution.acquisition import Acquisition
    from hil.common.journal import read_journal
    from hil.planning.planner import plan_acquisition

    # N_side = 1: the 12 HEALPix base pixels, spread over the whole sphere (the full 1200-view
    # run is the slow test below)
    sc = scenario_from_dict({"seed": 3, "cameras": {"backend": "sim"}, "trajectory": {"n_side": 1},
                             "planning": {"workers": 1, "cache_dir": str(tmp_path / "cache")}})
    plan = plan_acquisition(sc, progress=False, log=lambda s: None).plan
    assert plan.planned.sum() >= 6
    drv = sim_arm(sc)
    try:
        guard = MonitorGuard(monitor_for(sc), make_cameras(sc, drv), sc.cameras.fps, sc.monitor.horizon_s)
        summary = Acquisition(sc, plan, drv, tmp_path, log=lambda s: None, progress=False, guard=guard).run()
    finally:
        drv.close()
    recs = read_journal(tmp_path / "journal.jsonl")
    assert not [r for r in recs if r["type"] == "monitor_stop"]
    assert summary.complete and summary.executed == summary.planned and guard.updates > 50


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["circular", "spherical"])
def test_full_runs_with_an_empty_hutch_have_no_stops(tmp_path, kind):
    """The whole 900-view circle and 1200-view sphere under the monitor: the self-filter
    removes the arm, holder and sample in every pose (slow: about 10 min each)."""
    from hil.execution.acquisition import Acquisition
    from hil.common.journal import read_journal
    from hil.planning.planner import plan_acquisition

    sc = scenario_from_dict({"seed": 3, "cameras": {"backend": "sim"}, "trajectory": {"kind": kind},
                             "planning": {"cache_dir": str(tmp_path / "cache")}})
    plan = plan_acquisition(sc, progress=False, log=lambda s: None).plan
    drv = sim_arm(sc)
    try:
        guard = MonitorGuard(monitor_for(sc), make_cameras(sc, drv), sc.cameras.fps, sc.monitor.horizon_s)
        summary = Acquisition(sc, plan, drv, tmp_path, log=lambda s: None, progress=False, guard=guard).run()
    finally:
        drv.close()
    records = read_journal(tmp_path / "journal.jsonl")
    stops = [r for r in records if r["type"] == "monitor_stop"]
    assert not stops, stops[:3]
    # no faults are injected: the only reflexes are the box's own self-collision check on
    # Franka's volumes where the planner's model disagrees with it (issue 12), each costing
    # its way-point
    reflexes = [r for r in records if r["type"] == "reflex"]
    assert all(r["errors"] == ["self_collision_avoidance_violation"] for r in reflexes), reflexes[:3]
    lost = [r for r in records if r["type"] == "failed"]
    assert len(lost) <= 0.02 * summary.planned
    assert summary.complete and summary.executed == summary.planned - len(lost)


@pytest.mark.parametrize("policy", [pytest.param("resume", marks=pytest.mark.slow), "abort"])  # resume: 30 s, slow
def test_run_stop_is_journaled_then_resumed_or_aborted(tmp_path, policy):
    from drivers.robot_model import base_transform, forward_kinematics
    from hil.execution.acquisition import Acquisition, RunError
    from hil.common.journal import read_journal
    from hil.planning.planner import plan_acquisition
    import math

    base = {"seed": 3, "cameras": {"backend": "sim"}, "trajectory": {"kind": "circular", "circular_count": 12},
            "planning": {"workers": 1, "cache_dir": str(tmp_path / "cache")},
            "monitor": {"on_stop": policy, "clear_wait_s": 0.5}}
    sc0 = scenario_from_dict(base)
    plan = plan_acquisition(sc0, progress=False, log=lambda s: None).plan
    # a hand-sized box appears early in the run's second motion, 3 cm beside the middle of the
    # forearm where that motion starts, and is taken away again after 1.5 s
    from drivers.robot_model import LINK_CAPSULES
    q_start = plan.q[int(plan.order[0])]
    fk = forward_kinematics(q_start, base_transform(sc0.lab.robot_base_xyz_m, math.radians(sc0.lab.robot_base_yaw_deg)))
    (a, b, r), = LINK_CAPSULES[5]
    pa, pb = (fk[5] @ np.append(a, 1))[:3], (fk[5] @ np.append(b, 1))[:3]
    side = np.cross(pb - pa, [0.0, 0.0, 1.0])
    side /= np.linalg.norm(side)
    spot = 0.5 * (pa + pb) + side * (r + 0.04 + 0.03)
    sc = scenario_from_dict({**base, "faults": [{"kind": "obstacle", "motion": 1, "after_s": 0.02, "shape": "box",
                                                 "size_m": [0.08, 0.08, 0.08], "position_m": spot.tolist(),
                                                 "duration_s": 1.5}]})
    drv = sim_arm(sc)
    try:
        guard = MonitorGuard(monitor_for(sc), make_cameras(sc, drv), sc.cameras.fps, sc.monitor.horizon_s)
        acq = Acquisition(sc, plan, drv, tmp_path, log=lambda s: None, progress=False, guard=guard)
        if policy == "abort":
            with pytest.raises(RunError, match="on_stop"):
                acq.run()
        else:
            summary = acq.run()
    finally:
        drv.close()
    recs = read_journal(tmp_path / "journal.jsonl")
    stops = [r for r in recs if r["type"] == "monitor_stop"]
    assert len(stops) == 1
    stop = stops[0]
    assert stop["distance_m"] < sc.monitor.safety_distance_m and 1 <= stop["link"] <= 8
    assert stop["clearance_at_rest_m"] is not None
    assert list((tmp_path / "monitor").glob("stop001*.ply")) and list((tmp_path / "monitor").glob("stop001*.png"))
    order = [int(i) for i in plan.order]
    exposed = [r["waypoint"] for r in recs if r["type"] == "exposure" and r["use"]]
    assert len(exposed) == len(set(exposed))  # nothing recorded twice
    if policy == "abort":
        assert recs[-1]["type"] == "aborted" and stop["waypoint"] not in exposed
    else:
        kinds = [r["type"] for r in recs]
        assert kinds.index("monitor_clear") > kinds.index("monitor_stop")
        assert sorted(exposed) == sorted(order) and summary.complete  # resumed at the same way-point
