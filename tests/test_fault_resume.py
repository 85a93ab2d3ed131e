"""A resumed run does not repeat the scenario's faults (issue 11, item 4): faults that fired are
journaled, handed back to the box on resume, and the resumed run reports what the
uninterrupted run reports for the same seed."""

from __future__ import annotations

import pytest

from drivers.config import FaultConfig
from sim.backends import sim_arm
from hil.planning.planner import plan_acquisition
from tests.fault_cells import (KillAtMotion, assert_every_waypoint_once, run_to_completion, small_scenario)

FAULTS = [{"kind": "reflex", "reflex": "cartesian_reflex", "motion": 2, "after_s": 0.3},
          {"kind": "joint_offset", "joint": 2, "offset_rad": 0.003, "motion": 4, "after_s": 0.2}]


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("resume")
    sc = small_scenario(tmp, FAULTS)
    plan = plan_acquisition(sc, progress=False, log=lambda s: None).plan
    reference = run_to_completion(sc, plan, tmp / "reference")
    return tmp, sc, plan, reference


def _report(out):
    s = out.summary
    faults = sorted((r["index"], r["kind"]) for r in out.records if r["type"] == "fault")
    failed = sorted(r["waypoint"] for r in out.records if r["type"] == "failed")
    return s.planned, s.executed, s.failed, s.reflexes, faults, failed


def test_uninterrupted_run_fires_each_fault_once(setup):
    _, _, plan, ref = setup
    assert ref.summary.complete and not ref.stops
    assert_every_waypoint_once(plan, ref.records)
    assert sorted(f.index for f in ref.fired) == [0, 1]
    assert ref.summary.reflexes == 1 and ref.summary.failed == 1


@pytest.mark.parametrize("kill_at", [1, 3, 6])
def test_killed_and_resumed_run_reports_what_the_uninterrupted_run_reports(setup, kill_at):
    """Killed before the reflex's motion (1), between the two faults (3) and after both (6)."""
    tmp, sc, plan, ref = setup
    out = run_to_completion(sc, plan, tmp / f"killed-{kill_at}", first=KillAtMotion.build(sc, kill_at))
    assert out.stops == ["killed"], out.stops
    assert sum(1 for r in out.records if r["type"] == "start") == 2
    assert_every_waypoint_once(plan, out.records)
    assert sorted(f.index for f in out.fired) == [0, 1]  # each fault acted once over both sessions
    assert _report(out) == _report(ref)


def test_restore_rejects_a_fault_the_schedule_does_not_have(setup):
    _, sc, _, _ = setup
    from drivers.base import FaultProgress, FiredFault

    drv = sim_arm(sc)
    try:
        with pytest.raises(ValueError, match="fault #7"):
            drv.restore_faults(FaultProgress(1.0, 2, (FiredFault(7, "reflex", 0.5, 0.5, ""),)))
    finally:
        drv.close()


def test_restored_box_continues_clock_and_motion_count(setup):
    _, sc, _, _ = setup
    from drivers.base import FaultProgress, FiredFault

    drv = sim_arm(sc)
    try:
        drv.box.inject(FaultConfig(kind="joint_offset", joint=1, offset_rad=0.002, at_s=30.0))
        drv.restore_faults(FaultProgress(12.5, 2, (FiredFault(0, "reflex", 4.0, 4.0, "x"),)))
        assert drv.box.time_s == pytest.approx(12.5) and drv.box.motion_index == 1
        assert drv.fault_progress().motions == 2
        drv.wait(20.0)  # the at_s fault at 30 s still comes, on the continued clock
        assert [f.index for f in drv.box.restored] == [0] and [f.index for f in drv.box.fired] == [2]
        assert drv.box.fired[-1].fired_s == pytest.approx(30.0)
    finally:
        drv.close()
