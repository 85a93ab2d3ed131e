"""Acquisition planning and execution, checked against independent models.

Planned poses are checked with drivers.robot_model's own forward kinematics (not
pinocchio) and with the pybullet lab's mesh geometry (not the planner's capsules); runs go
through the sim arm driver and its emulated box.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from drivers.config import scenario_from_dict
from drivers.lab_geometry import LabBox
from drivers.robot_model import base_transform, forward_kinematics, holder_frames, limits_for
from sim.backends import lab_for
from sim.backends import sim_arm
from hil.execution.acquisition import Acquisition, recorded_waypoints
from hil.common.journal import read_journal
from hil.planning.plan_store import plan_path
from hil.planning.planner import chain_segments, plan_acquisition
from hil.planning.scene import scene_for
from tests.procs import alive as _alive
from tests.procs import children as _children

ROOT = Path(__file__).resolve().parent.parent
LIM = limits_for("panda")


def small(tmp_path: Path, **extra) -> "object":
    data = {"seed": 4, "trajectory": {"kind": "spherical", "n_side": 3},
            "planning": {"workers": 1, "cache_dir": str(tmp_path / "cache")},
            "run": {"output_dir": str(tmp_path / "runs")}}
    for k, v in extra.items():
        data.setdefault(k, {}).update(v) if isinstance(v, dict) else data.__setitem__(k, v)
    return scenario_from_dict(data)


@pytest.fixture(scope="module")
def planned(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("plan")
    sc = small(tmp)
    return sc, plan_acquisition(sc, progress=False, log=lambda s: None).plan


def test_planned_poses_are_exact_clear_of_the_beam_and_collision_free(planned):
    from sim.self_collision import SelfCollisionModel

    sc, plan = planned
    base = base_transform(sc.lab.robot_base_xyz_m, math.radians(sc.lab.robot_base_yaw_deg))
    centre = holder_frames(sc.holder, sc.sample)["sample_centre"]
    lab = lab_for(sc, gui=False)
    try:
        length = sc.lab.source_to_isocentre_m + sc.lab.isocentre_to_detector_m
        lab.add_box("beam", (length / 2, sc.planning.beam_size_m[0] / 2, sc.planning.beam_size_m[1] / 2),
                    ((sc.lab.isocentre_to_detector_m - sc.lab.source_to_isocentre_m) / 2, 0.0, 0.0))
        selfcol = SelfCollisionModel(sc.holder, sc.sample, 0.0)
        planned_idx = [i for i, s in enumerate(plan.status) if s == "planned"]
        assert len(planned_idx) >= 0.3 * len(plan.status)
        for i in planned_idx:
            q = plan.q[i]
            assert np.all(q >= LIM.q_min) and np.all(q <= LIM.q_max)
            t = forward_kinematics(q, base)[8] @ centre
            assert np.linalg.norm(t[:3, 3]) < 1e-4  # sample centre within 0.1 mm of the isocentre
            beam_dir = t[:3, :3] @ plan.directions[i]
            assert math.degrees(math.acos(min(1.0, beam_dir[0]))) < 0.05  # view direction within 0.05 deg
        # every configuration along every executed path, at 0.01 rad: no contact, no link in the beam
        for piece in plan.pieces:
            w = piece.waypoints
            for a, b in zip(w[:-1], w[1:], strict=True):
                n = max(2, int(np.ceil(np.abs(b - a).max() / 0.01)) + 1)
                for s in np.linspace(0, 1, n):
                    q = a + s * (b - a)
                    d = lab.arm_obstacle_distances(q, 0.05)
                    assert np.all(d[1:8] > 0), f"arm link in an obstacle or the beam at {q}"
                    assert d[8] > 0 or not any(c.obstacle != "beam" for c in lab.arm_contacts(q) if c.link == 8)
                    assert selfcol.min_distance(q)[0] > 0
    finally:
        lab.close()


def test_plan_is_cached_and_a_corrupted_file_is_replanned(tmp_path):
    sc = small(tmp_path, trajectory={"kind": "circular", "circular_count": 12})
    first = plan_acquisition(sc, progress=False, log=lambda s: None)
    assert not first.cached
    again = plan_acquisition(sc, progress=False, log=lambda s: None)
    assert again.cached and again.plan == first.plan
    path = plan_path(Path(sc.planning.cache_dir), first.plan.env_id, first.plan.request_id)
    doc = json.loads(path.read_text())
    doc["data"]["q"][int(first.plan.order[0])][0] += 0.01  # an edited joint value
    path.write_text(json.dumps(doc))
    third = plan_acquisition(sc, progress=False, log=lambda s: None)
    assert not third.cached and third.plan.q.tobytes() == first.plan.q.tobytes()
    path.write_text(path.read_text()[:1000])  # truncated
    assert not plan_acquisition(sc, progress=False, log=lambda s: None).cached


def test_unreachable_next_waypoint_is_skipped_i_to_i_plus_2(tmp_path):
    sc = small(tmp_path)
    scene0 = scene_for(sc)
    home = np.radians(sc.robot.home_deg)
    qa, qc = home, home + np.array([0.4, 0.1, 0, 0.1, 0, 0, 0.2])
    # an obstacle appears where way-point b's arm would be: b is blocked, a -> c stays free
    blocked, qb = None, None
    for delta in ([-1.3, 0.5, 0, 0.5, 0, -0.3, 0], [-1.0, 0.6, 0.3, 0.6, 0, 0, 0], [1.5, 0.4, 0, 0.4, 0, 0, 0]):
        q = home + np.array(delta)
        segs = scene0.capsule_segments(q)
        for k, cap in enumerate(scene0.capsules):
            if cap.link not in (3, 4, 5):
                continue
            box = LabBox("intruder", "test", (0.05, 0.05, 0.05), tuple(segs[k].mean(axis=0)))
            sc_b = scene_for(sc, extra_boxes=[box])
            if scene0.is_valid(q) and not sc_b.is_valid(q) and sc_b.segment_valid(qa, qc, 0.005):
                blocked, qb = sc_b, q
                break
        if blocked is not None:
            break
    assert blocked is not None, "no test geometry found"
    status = np.array(["planned"] * 3, dtype=object)
    pieces = chain_segments(sc, blocked, [0, 1, 2], [qa[None], qb[None], qc[None]], {0: qa, 1: qb, 2: qc},
                            home, status, log=lambda s: None)
    assert list(status) == ["planned", "unreachable_path", "planned"]
    assert [(p.from_index, p.to_index) for p in pieces] == [(-1, 0), (0, 2)]
    np.testing.assert_allclose(pieces[1].waypoints[0], qa)
    np.testing.assert_allclose(pieces[1].waypoints[-1], qc)


def _fd_limits_ok(log) -> None:
    """Every executed 1 ms sample within position limits, and its finite differences within
    the velocity, acceleration and jerk limits (1e-6 relative: roundoff)."""
    from drivers.base import RobotMode

    q = log.q_c
    move = log.mode == int(RobotMode.MOVE)
    assert np.all(q >= LIM.q_min - 1e-12) and np.all(q <= LIM.q_max + 1e-12)
    # contiguous runs of Move cycles are motions; check each
    edges = np.flatnonzero(np.diff(np.concatenate([[0], move.astype(int), [0]])))
    for s, e in zip(edges[::2], edges[1::2], strict=True):
        seg = np.vstack([q[s - 1:s].repeat(3, axis=0) if s > 0 else q[s:s + 1].repeat(3, axis=0), q[s:e]])
        v = np.diff(seg, axis=0) / 1e-3
        a = np.diff(v, axis=0) / 1e-3
        j = np.diff(a, axis=0) / 1e-3
        assert np.all(np.abs(v) <= LIM.dq_max * (1 + 1e-6))
        assert np.all(np.abs(a) <= LIM.ddq_max * (1 + 1e-6))
        assert np.all(np.abs(j) <= LIM.dddq_max * (1 + 1e-6))


def test_run_with_reflex_recovers_via_homing_and_resumes_at_the_next_waypoint(tmp_path):
    sc = small(tmp_path, faults=[{"kind": "reflex", "reflex": "joint_reflex", "motion": 3, "after_s": 0.05}])
    plan = plan_acquisition(sc, progress=False, log=lambda s: None).plan
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    drv = sim_arm(sc, record=True)
    try:
        summary = Acquisition(sc, plan, drv, run_dir, log=lambda s: None, progress=False).run()
        _fd_limits_ok(drv.box.cycle_log)
    finally:
        drv.close()
    recs = read_journal(run_dir / "journal.jsonl")
    kinds = [r["type"] for r in recs]
    order = [int(i) for i in plan.order]
    i_reflex = kinds.index("reflex")
    assert recs[i_reflex]["errors"] == ["joint_reflex"] and recs[i_reflex]["waypoint"] == order[3]
    assert kinds[i_reflex + 1] == "recovery"
    homing = recs[i_reflex + 2]
    assert homing["type"] == "exposure" and homing["homing"] and not homing["use"]
    np.testing.assert_allclose(homing["q_meas"], np.radians(sc.robot.home_deg), atol=1e-9)
    assert {k: recs[i_reflex + 3][k] for k in ("type", "waypoint", "reason")} == {
        "type": "failed", "waypoint": order[3], "reason": "reflex"}
    (fault,) = [r for r in recs if r["type"] == "fault"]  # the injected reflex, journaled once
    assert fault["index"] == 0 and fault["kind"] == "reflex" and kinds.index("fault") == i_reflex - 1
    nxt = recs[i_reflex + 4]
    assert nxt["type"] == "exposure" and nxt["waypoint"] == order[4] and nxt["use"]
    np.testing.assert_allclose(nxt["q_meas"], plan.q[order[4]], atol=1e-9)  # back on the original plan
    exposed = [r["waypoint"] for r in recs if r["type"] == "exposure" and r["use"]]
    failed = [r["waypoint"] for r in recs if r["type"] == "failed"]
    assert sorted(exposed + failed) == sorted(order) and len(set(exposed)) == len(exposed)
    # every other reflex is the box's own self-collision check on Franka's published volumes,
    # where the planner's model (its own capsules) disagrees with it: the failure the paper's
    # real box produced, rehearsed here (issue 12)
    others = [r for r in recs if r["type"] == "reflex" and r is not recs[i_reflex]]
    assert all(r["errors"] == ["self_collision_avoidance_violation"] and "links" in r["detail"] for r in others)
    assert sorted(failed) == sorted([order[3]] + [r["waypoint"] for r in others])
    assert len(others) <= 0.05 * len(order), f"{len(others)} box self-collision reflexes in {len(order)} way-points"
    assert summary.complete and summary.executed == len(order) - 1 - len(others) and summary.reflexes == 1 + len(others)


def test_killed_run_resumes_and_records_every_waypoint_once(tmp_path):
    cfg = tmp_path / "scenario.toml"
    cfg.write_text(f"""
name = "killtest"
seed = 5
[trajectory]
kind = "circular"
circular_count = 40
[planning]
workers = 1
cache_dir = "{tmp_path / 'cache'}"
[run]
output_dir = "{tmp_path / 'runs'}"
exposure_s = 0.05
[sim]
realtime = true
[[faults]]
kind = "reflex"
reflex = "joint_reflex"
motion = 2
after_s = 0.2
[[faults]]
kind = "reflex"
reflex = "cartesian_reflex"
motion = 30
after_s = 0.1
""")
    cmd = [sys.executable, "-m", "hil.cli", "run", "--config", str(cfg)]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    journal = None
    deadline = time.monotonic() + 240
    killed_after = 0
    workers: list[int] = []
    while time.monotonic() < deadline and proc.poll() is None:
        runs = list((tmp_path / "runs").glob("killtest-*/journal.jsonl"))
        if runs:
            journal = runs[0]
            killed_after = sum(1 for r in read_journal(journal) if r["type"] == "exposure")
            if killed_after >= 8:
                workers = _children(proc.pid)
                os.kill(proc.pid, signal.SIGKILL)  # no cleanup, as a crash or a power cut
                break
        time.sleep(0.02)
    proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL, "the run finished before it could be killed"
    # the killed run's calibration workers follow it within a few seconds
    assert len(workers) >= 2, workers
    t_end = time.monotonic() + 15
    while workers and time.monotonic() < t_end:
        workers = [w for w in workers if _alive(w)]
        time.sleep(0.2)
    assert not workers, f"calibration workers {workers} outlived the killed run"
    before = recorded_waypoints(read_journal(journal))
    assert len(before) >= 8
    res = subprocess.run(cmd + ["--resume", str(journal.parent), "--set", "sim.realtime=false"], cwd=ROOT,
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    recs = read_journal(journal)
    plan = json.loads((journal.parent / "plan.json").read_text())
    order = plan["data"]["order"]
    exposed = [r["waypoint"] for r in recs if r["type"] == "exposure" and r["use"]]
    failed = [r["waypoint"] for r in recs if r["type"] == "failed"]
    assert sorted(exposed + failed) == sorted(order)  # every way-point exactly once
    assert len(exposed) == len(set(exposed))
    assert sum(1 for r in recs if r["type"] == "start") == 2 and recs[-1]["type"] == "done"
    # each scheduled fault fired once: the first before the kill (not repeated by the resumed
    # session, whose box goes on from the journal's clock and motion count), the second after it
    faults = [r for r in recs if r["type"] == "fault"]
    assert sorted(r["index"] for r in faults) == [0, 1], faults
    start2 = [i for i, r in enumerate(recs) if r["type"] == "start"][1]
    assert recs.index(faults[0]) < start2 < recs.index(faults[1])
    assert sum(1 for r in recs if r["type"] == "reflex") == 2 and len(failed) == 2
    assert (journal.parent / "coverage.png").stat().st_size > 10_000
    # images: numbered 0..n-1 across the kill, each on disk and calibrated (the resumed run
    # calibrates what the killed one did not get to)
    numbers = [r["exposure"] for r in recs if r["type"] == "exposure"]
    assert sorted(numbers) == list(range(len(numbers)))
    assert all((journal.parent / r["image"]).exists() for r in recs if r["type"] == "exposure")
    calibrated = {r["exposure"] for r in recs if r["type"] == "calibration"}
    assert calibrated == set(numbers)
    assert not list((journal.parent / "projections").glob("*.part"))


def test_camera_error_while_waiting_after_a_monitor_stop_is_journaled_and_fails_closed(tmp_path):
    """After a monitor stop the workspace must be seen clear before the run resumes; a camera that
    raises counts as not clear (fail closed), and its exception is journaled, not lost: once per
    distinct error in a ``monitor_camera_error`` record, and the last one on the ``aborted`` record
    and in the RunError after monitor.max_wait_s (issue 11)."""
    import types

    from hil.execution.acquisition import MonitorStopped, RunError
    from hil.common.journal import Journal

    sc = scenario_from_dict({"monitor": {"max_wait_s": 1.0, "clear_wait_s": 0.1}})

    class Clock:
        t = 0.0

    def state():
        return types.SimpleNamespace(time_s=Clock.t, q=np.zeros(7))

    def wait(dt):
        Clock.t += dt

    class DeadCamera:
        def read(self):
            raise RuntimeError("frame didn't arrive within 5000 ms")

    monitor = types.SimpleNamespace(workspace_clear=lambda frames, q, t: True)
    guard = types.SimpleNamespace(period_s=0.05, cameras=[DeadCamera()], monitor=monitor,
                                  check=lambda st, q: (_ for _ in ()).throw(RuntimeError("camera down")))
    acq = Acquisition.__new__(Acquisition)
    acq.scenario, acq.run_dir, acq.guard, acq.stops, acq.log = sc, tmp_path, guard, 0, lambda s: None
    acq.arm = types.SimpleNamespace(read_state=state, wait=wait)
    with Journal(tmp_path / "journal.jsonl") as journal, pytest.raises(RunError) as exc:
        acq._after_stop(journal, 3, MonitorStopped("camera0: no frame for 0.2 s", None))
    assert "RuntimeError: frame didn't arrive within 5000 ms" in str(exc.value)
    recs = read_journal(tmp_path / "journal.jsonl")
    assert [r["type"] for r in recs] == ["monitor_stop", "monitor_camera_error", "aborted"], recs
    err = recs[1]
    assert err["waypoint"] == 3 and err["error"] == "RuntimeError: frame didn't arrive within 5000 ms"
    assert recs[2]["camera_error"] == err["error"] and recs[2]["camera_errors"] >= 20  # every read failed
    assert "monitor_clear" not in [r["type"] for r in recs]  # never resumed on a missing picture


def test_the_path_home_backs_out_of_the_padding_the_recovery_moved_into(planned, tmp_path):
    """After a reflex the recovery may move the arm into the planner's padding, where no plan
    may start: the path home then first goes straight back to the stop pose (clear on the exact
    geometry without padding), and plans home from there. A pose that actually collides has
    no path home (NoPath: the run stops)."""
    from hil.execution.acquisition import NoPath

    sc, plan = planned
    scene = scene_for(sc)
    drv = sim_arm(sc)
    try:
        acq = Acquisition(sc, plan, drv, tmp_path / "run", scene=scene, log=lambda s: None, progress=False)
        rng = np.random.default_rng(11)
        found = None
        for i in rng.permutation(np.flatnonzero(plan.status == "planned")):
            q_stop = plan.q[i]
            for _ in range(40):
                q_now = q_stop + rng.uniform(-0.01, 0.01, 7)
                if not scene.is_valid(q_now) and acq._scene_with(beam=False, link_padding_m=0.0, self_collision_padding_m=0.0, box_model_check=False).segment_valid(q_now, q_stop, 0.005):
                    found = (q_now, q_stop)
                    break
            if found:
                break
        assert found, "no recovery offset of the plan's poses lands in the padding"
        q_now, q_stop = found
        acq._last_path = None  # no motion to retrace: the way out is the stop pose
        path = acq._home_path(q_now, q_stop)
        assert np.array_equal(path[0], q_now) and np.array_equal(path[1], q_stop)
        assert np.allclose(path[-1], acq.home)
        assert all(scene.segment_valid(a, b, 0.005) for a, b in zip(path[1:-1], path[2:], strict=True))
        inside = np.array([0.0, 1.7, 0.0, -2.0, 0.0, 1.5, 0.78])  # the forearm in the table top
        assert not acq._scene_with(beam=False, link_padding_m=0.0, self_collision_padding_m=0.0, box_model_check=False).is_valid(inside)
        with pytest.raises(NoPath):
            acq._home_path(inside, q_stop)
    finally:
        drv.close()


def test_the_way_back_retraces_the_stopped_motion(planned, tmp_path):
    sc, plan = planned
    acq = Acquisition(sc, plan, None, tmp_path / "run", scene=scene_for(sc), log=lambda s: None, progress=False)
    path = np.array([np.zeros(7), np.full(7, 0.1), np.full(7, 0.2), np.full(7, 0.4)])
    assert len(acq._way_back(np.full(7, 0.15))) == 1  # no motion executed yet: only the stop pose
    acq._last_path = path
    back = acq._way_back(np.full(7, 0.3))  # stopped between the third and the fourth way-point
    assert np.allclose(back, [np.full(7, 0.3), path[2], path[1], path[0]])
    assert len(acq._way_back(np.full(7, 0.3) + [0.01, 0, 0, 0, 0, 0, 0])) == 4  # braked off the line a little
    assert len(acq._way_back(np.full(7, 0.3) + [0.2, 0, 0, 0, 0, 0, 0])) == 1  # not on that motion
