"""The fault-injection matrix (issue 11): every fault kind at every position of an acquisition,
run in-process through the sim arm driver and its emulated box (detector off).

Kinds: an injected reflex of each flag family (limits, discontinuity, self-collision,
Cartesian reflex, joint reflex, communication), lost commands beyond the bridge, a joint
offset, an external force above the reflex threshold, and a user stop.
Positions: before the first motion, the first cycle of a motion, mid-motion, during braking
(after another reflex), during automatic error recovery, during the homing move, and on the
way to the last way-point. The braking, recovery and homing times come from a probe run of
the same seed with only the preceding reflex (the box is deterministic up to the new fault).

Each cell must end recovered and complete, or stopped cleanly with a message and then
complete on resume; the journal holds every way-point exactly once; the tested fault acted
exactly once over all sessions, its first box-log line stamped with its own due time.
"""

from __future__ import annotations

import pytest

from sim.backends import sim_arm
from hil.planning.planner import plan_acquisition
from tests.fault_cells import assert_every_waypoint_once, first_log_time, run_to_completion, small_scenario

KINDS = {
    "limits": {"kind": "reflex", "reflex": "joint_position_limits_violation"},
    "discontinuity": {"kind": "reflex", "reflex": "joint_motion_generator_acceleration_discontinuity"},
    "self_collision": {"kind": "reflex", "reflex": "self_collision_avoidance_violation"},
    "cartesian_reflex": {"kind": "reflex", "reflex": "cartesian_reflex"},
    "joint_reflex": {"kind": "reflex", "reflex": "joint_reflex"},
    "communication": {"kind": "reflex", "reflex": "communication_constraints_violation"},
    "lost_commands": {"kind": "lost_commands", "cycles": 40},
    "joint_offset": {"kind": "joint_offset", "joint": 4, "offset_rad": 0.004},
    "external_force": {"kind": "external_force", "link": 7, "force_n": [0.0, 0.0, -80.0], "duration_s": 0.1},
    "user_stop": {"kind": "user_stop", "duration_s": 0.5},
}
POSITIONS = ("before_first_motion", "first_cycle", "mid_motion", "braking", "recovery", "homing", "last_leg")
#: the reflex that precedes the braking, recovery and homing cells (motion 1, mid-way)
CARRIER = {"kind": "reflex", "reflex": "cartesian_reflex", "motion": 1, "after_s": 0.3}


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("matrix")
    sc = small_scenario(tmp, [], count=5)
    plan = plan_acquisition(sc, progress=False, log=lambda s: None).plan
    clean = run_to_completion(sc, plan, tmp / "probe-clean")
    carried = run_to_completion(small_scenario(tmp, [CARRIER], count=5), plan, tmp / "probe-carrier")
    return tmp, plan, clean, carried


def _motions(phases):
    return [p for p in phases if p[0] == "motion"]


def _timing(position: str, clean, carried) -> tuple[dict, list[dict]]:
    """The trigger keys for ``position`` and the faults that go before it."""
    if position == "before_first_motion":
        return {"at_s": 0.0}, []
    if position == "first_cycle":
        return {"motion": 2, "after_s": 0.0}, []
    if position == "mid_motion":
        _, a, b, _ = _motions(clean.phases)[2]
        return {"motion": 2, "after_s": round((b - a) * 1e-3 / 2, 3)}, []
    if position == "last_leg":
        _, a, b, m = _motions(clean.phases)[-1]
        return {"motion": m, "after_s": round((b - a) * 1e-3 / 2, 3)}, []
    braking = [p for p in carried.phases if p[0] == "braking"][0]
    recovery = [p for p in carried.phases if p[0] == "recovery"][0]
    if position == "braking":
        return {"at_s": (braking[1] + 1) * 1e-3}, [CARRIER]
    if position == "recovery":
        return {"at_s": (recovery[1] + 100) * 1e-3}, [CARRIER]
    # homing: the first motion after the carrier's recovery
    _, a, b, m = [p for p in _motions(carried.phases) if p[1] > recovery[2]][0]
    return {"motion": m, "after_s": round((b - a) * 1e-3 / 2, 3)}, [CARRIER]


@pytest.mark.parametrize("position", POSITIONS)
@pytest.mark.parametrize("kind", list(KINDS))
def test_fault_cell(lab, kind, position):
    tmp, plan, clean, carried = lab
    trigger, before = _timing(position, clean, carried)
    fault = {**KINDS[kind], **trigger}
    sc = small_scenario(tmp, before + [fault], count=5)
    index = len(before)
    out = run_to_completion(sc, plan, tmp / f"{kind}-{position}", first=sim_arm(sc))
    assert out.summary is not None and out.summary.complete, out.stops
    assert_every_waypoint_once(plan, out.records)
    # the fault acted exactly once over every session, and the journal says so once
    acted = [f for f in out.fired if f.index == index]
    assert len(acted) == 1, (acted, out.box_events)
    journaled = [r for r in out.records if r["type"] == "fault" and r["index"] == index]
    assert len(journaled) == 1
    f = acted[0]
    if "at_s" in trigger:
        assert f.due_s == pytest.approx(trigger["at_s"], abs=1e-9)
    else:  # the command due after_s into motion m (the motion's first command for after_s = 0)
        first = [p for p in out.phases if p[0] == "motion" and p[3] == trigger["motion"]][0][1]
        assert f.due_s == pytest.approx((first - 1 + max(1, round(trigger["after_s"] * 1e3))) * 1e-3, abs=1e-9)
    assert f.fired_s >= f.due_s - 1e-9
    # the box log shows the fault first at its own time
    assert first_log_time(out.box_events, index) == pytest.approx(f.due_s, abs=6e-4)
    if position in ("braking", "recovery") and fault["kind"] in ("reflex", "lost_commands", "external_force"):
        assert f.fired_s > f.due_s  # no motion ran then: it acted at the next motion's first command
    else:
        assert f.fired_s == pytest.approx(f.due_s, abs=1e-9) or position == "before_first_motion"
    if fault["kind"] == "reflex":
        assert any(r["type"] == "reflex" and fault["reflex"] in r["errors"] for r in out.records)


def test_user_stop_held_too_long_stops_cleanly_and_the_resumed_run_completes(lab):
    tmp, plan, _, _ = lab
    sc = small_scenario(tmp, [{"kind": "user_stop", "motion": 2, "after_s": 0.2, "duration_s": 30.0}], count=5)
    out = run_to_completion(sc, plan, tmp / "held-stop")
    assert len(out.stops) == 1 and "run.user_stop_wait_s = 5 s" in out.stops[0] and "--resume" in out.stops[0]
    assert out.summary.complete
    assert_every_waypoint_once(plan, out.records)
    assert [r["type"] for r in out.records].count("aborted") == 1
    assert len([f for f in out.fired if f.index == 0]) == 1


def test_too_many_reflexes_stop_cleanly_and_the_resumed_run_completes(lab):
    tmp, plan, _, _ = lab
    sc = small_scenario(tmp, [{"kind": "reflex", "reflex": "joint_reflex", "motion": 1, "after_s": 0.2},
                              {"kind": "reflex", "reflex": "cartesian_reflex", "motion": 4, "after_s": 0.2}],
                        count=5)
    import dataclasses
    sc = dataclasses.replace(sc, run=dataclasses.replace(sc.run, max_recoveries=1))
    out = run_to_completion(sc, plan, tmp / "max-recoveries")
    assert len(out.stops) == 1 and "run.max_recoveries = 1" in out.stops[0], out.stops
    assert out.summary.complete
    assert_every_waypoint_once(plan, out.records)
    assert sorted(f.index for f in out.fired) == [0, 1]  # neither reflex repeated by the resumed session
    assert out.summary.reflexes == 2 and out.summary.failed == 2  # the stopping reflex's way-point too
