"""The emulated controller box: every check fires on a command made to break it and stays
quiet on a valid timed trajectory; Reflex mode, recovery, braking and determinism."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from drivers.base import CollisionBehavior, RobotMode
from drivers.config import FaultConfig, Scenario, scenario_from_dict
from drivers.errors import CommandRejected, MotionAborted, RecoveryFailed, UserStopped
from drivers.robot_model import JointLimits, limits_for
from hil.planning.timing import time_path, time_segment
from sim.box import DT, ControllerBox
from sim.box_records import CycleLog, CycleRing
from sim.backends import box_for
from sim.backends import sim_arm

LIM = limits_for("panda")
HOME = np.radians([0.0, -45.0, 0.0, -135.0, 0.0, 90.0, 45.0])


def scenario(**box) -> Scenario:
    return scenario_from_dict({"seed": 3, "box": box} if box else {"seed": 3})


def loosened(**factors) -> JointLimits:
    """Panda limits with some of dq/ddq/dddq multiplied (to build commands that break them)."""
    return dataclasses.replace(LIM, **{k: getattr(LIM, k) * f for k, f in factors.items()})


def segment(q0, q1, limits=LIM, f=1.0) -> np.ndarray:
    return time_segment(q0, q1, limits, f).sample().positions


def run(box: ControllerBox, commands: np.ndarray, **kw):
    box.start_motion()
    return box.stream(commands, **kw)


def fd(rows: np.ndarray, q0: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    h = np.vstack([q0, q0, q0, rows])
    v = np.diff(h, axis=0) / DT
    a = np.diff(v, axis=0) / DT
    return v[2:], a[1:], np.diff(a, axis=0) / DT


@pytest.fixture(scope="module")
def demo_path() -> np.ndarray:
    s = Scenario()
    wps = np.vstack([HOME] + [np.radians(w) for w in s.demo.waypoints_deg])
    return time_path(wps, LIM, 1.0).positions


# ---------------------------------------------------------------------------------------
# valid motions

def test_valid_timed_trajectory_passes_every_check(demo_path):
    drv = sim_arm(scenario(), record=True)
    try:
        res = drv.execute(_traj(demo_path))
        assert res.completed
        st = drv.read_state()
        assert st.robot_mode == RobotMode.IDLE and not st.current_errors
        np.testing.assert_allclose(st.q, demo_path[-1], atol=1e-12)
        log = drv.box.cycle_log
        # the finite differences the box saw stayed within the official limits
        assert np.all(np.abs(log.dq) <= LIM.dq_max * (1 + 1e-6))
        assert np.all(log.mode == RobotMode.MOVE)
    finally:
        drv.close()


def _traj(rows):
    from drivers.trajectory import JointTrajectory
    return JointTrajectory(rows)


# ---------------------------------------------------------------------------------------
# one test per error kind

def test_command_position_limit():
    q1 = HOME.copy()
    q1[0] = LIM.q_max[0] + 0.05
    wide = dataclasses.replace(LIM, q_max=LIM.q_max + 0.1)  # a planner with the URDF's wider limits
    rows = segment(HOME, q1, wide, f=0.3)
    box = box_for(scenario())
    out = run(box, rows)
    assert out.status == "aborted"
    assert out.errors.names == ("joint_motion_generator_position_limits_violation",)
    first_bad = int(np.flatnonzero(rows[:, 0] > LIM.q_max[0])[0])
    assert out.consumed == first_bad  # the first command beyond the limit is not executed
    assert box.q_c[0] - LIM.q_max[0] < 0.05  # it brakes right at the limit, short of the target


def test_measured_position_limit_from_joint_offset():
    q1 = HOME.copy()
    q1[3] = LIM.q_max[3] - 0.01
    s = scenario_from_dict({"seed": 3, "faults": [{"kind": "joint_offset", "joint": 4, "offset_rad": 0.02,
                                                    "motion": 0, "after_s": 0.9}]})
    box = box_for(s)
    rows = segment(HOME, q1, f=0.3)
    out = run(box, np.vstack([rows, np.repeat(rows[-1:], 500, axis=0)]))
    assert out.status == "aborted"
    assert out.errors.names == ("joint_position_limits_violation",)
    # the offset (at cycle 899) pushes the measured joint 4 past its limit later, while the command is still valid
    first = int(np.flatnonzero(rows[:, 3] + 0.02 > LIM.q_max[3])[0])
    assert first > 899 and out.cycle == first


@pytest.mark.parametrize("factors, flag", [
    ({"dq_max": 1.15}, "joint_motion_generator_velocity_limits_violation"),
    ({"ddq_max": 1.3}, "joint_motion_generator_velocity_discontinuity"),
    ({"dddq_max": 1.6}, "joint_motion_generator_acceleration_discontinuity"),
])
def test_motion_generator_limits(factors, flag):
    q1 = HOME.copy()
    q1[0] = 2.5  # a long move of joint 1 reaches every limit of its profile
    rows = segment(HOME, q1, loosened(**factors))
    box = box_for(scenario())
    out = run(box, rows)
    assert out.status == "aborted"
    assert out.errors.names == (flag,), out.detail
    # it fired on the first cycle whose finite difference breaks the limit
    v, a, j = fd(rows, HOME)
    value = {"dq_max": v, "ddq_max": a, "dddq_max": j}[next(iter(factors))]
    bound = getattr(LIM, next(iter(factors)))
    assert out.consumed == int(np.flatnonzero((np.abs(value) > bound * (1 + 1e-6)).any(axis=1))[0])


def test_start_pose():
    box = box_for(scenario())
    start = HOME + np.array([0, 0, 0, 0, 0, 0.01, 0])
    rows = segment(start, start + 0.1, f=0.5)
    out = run(box, rows)
    assert out.status == "aborted" and out.consumed == 0
    assert out.errors.names == ("joint_position_motion_generator_start_pose_invalid",)


def _self_colliding_target(box: ControllerBox) -> np.ndarray:
    """A configuration in self-collision on the box's model, reached from HOME by a
    straight line that is collision-free for its first half."""
    rng = np.random.default_rng(11)
    for _ in range(5000):
        q = rng.uniform(LIM.q_min, LIM.q_max)
        if box.self_collision.min_distance(q)[0] < -0.01 and box.self_collision.min_distance(0.5 * (HOME + q))[0] > 0:
            return q
    raise AssertionError("no self-colliding target found")


def test_self_collision():
    box = box_for(scenario())
    q1 = _self_colliding_target(box)
    rows = segment(HOME, q1, f=0.5)
    out = run(box, rows)
    assert out.status == "aborted"
    assert out.errors.names == ("self_collision_avoidance_violation",), out.detail
    # brute force: the first row whose extrapolated command collides
    v, a, _ = fd(rows, HOME)
    h = box.cfg.self_collision_lookahead_s
    ext = rows + v * h + 0.5 * a * h * h  # no offsets here: measured = commanded
    ref = box_for(scenario())
    first = next(k for k in range(len(rows)) if ref.self_collision.pair_distances(ext[k]).min() <= 0)
    assert out.consumed == first


def test_self_collision_check_off_lets_it_pass():
    box = box_for(scenario(self_collision_check=False))
    q1 = _self_colliding_target(box)
    out = run(box, segment(HOME, q1, f=0.5))
    assert out.status == "finished"


def test_contact_threshold_stops_before_deep_penetration():
    drv = sim_arm(scenario())
    try:
        lab = drv.lab
        q1 = HOME.copy()
        q1[0] += 0.9  # joint 1 swings the holder sideways
        path = segment(HOME, q1, f=0.3)
        centre = lab.link_frames(path[int(0.7 * len(path))])[8][:3, 3]
        lab.add_box("intruder", (0.03, 0.03, 0.03), tuple(centre))  # a hand-sized box in the way
        assert not lab.arm_contacts(HOME)  # nothing touches at the start
        with pytest.raises(MotionAborted) as exc:
            drv.execute(_traj(path))
        flags = set(exc.value.errors.names)
        assert flags and flags <= {"joint_reflex", "cartesian_reflex"}, exc.value
        # at the threshold the spring model allows at most F/k of penetration (+ braking travel)
        st = drv.read_state()
        assert st.robot_mode == RobotMode.REFLEX
        depth = max((c.penetration_m for c in lab.arm_contacts(st.q)), default=0.0)
        assert depth < 0.01
        with pytest.raises(CommandRejected):
            drv.execute(_traj(segment(st.q, HOME, f=0.3)))
    finally:
        drv.close()


def test_external_force_fault_raises_reflex():
    s = scenario_from_dict({"seed": 3, "faults": [{"kind": "external_force", "link": 7, "force_n": [0, 0, -80],
                                                    "motion": 0, "after_s": 0.2, "duration_s": 0.1}]})
    box = box_for(s)
    q1 = HOME + 0.3
    out = run(box, segment(HOME, q1, f=0.3))
    assert out.status == "aborted"
    assert set(out.errors.names) & {"joint_reflex", "cartesian_reflex"}
    assert out.cycle == 199  # the command due 0.2 s into the motion


def test_communication_loss_beyond_bridge():
    bridge = 20
    s = scenario_from_dict({"seed": 3, "box": {"bridge_cycles": bridge},
                            "faults": [{"kind": "lost_commands", "cycles": 40, "motion": 0, "after_s": 0.3}]})
    box = box_for(s)
    out = run(box, segment(HOME, HOME + 0.3, f=0.3))
    assert out.status == "aborted"
    assert out.errors.names == ("communication_constraints_violation",)
    assert out.cycle == 299 + bridge  # the 21st missing command (the loss starts 0.3 s in)


def test_short_loss_at_rest_is_bridged():
    box = box_for(scenario())
    rows = np.repeat(HOME[None], 200, axis=0)
    missing = np.zeros(200, dtype=bool)
    missing[150:160] = True  # 10 cycles < 20 bridged, within the last 100 cycles
    out = run(box, rows, missing=missing)
    assert out.status == "finished"
    assert box.state().control_command_success_rate == pytest.approx(0.9)


def test_injected_reflex_and_recovery():
    s = scenario_from_dict({"seed": 3, "faults": [{"kind": "reflex", "reflex": "joint_reflex", "motion": 0,
                                                    "after_s": 0.25}]})
    drv = sim_arm(s, record=True)
    try:
        path = segment(HOME, HOME + 0.4, f=0.5)
        with pytest.raises(MotionAborted) as exc:
            drv.execute(_traj(path))
        err = exc.value
        assert err.errors.names == ("joint_reflex",) and err.cycle == 249
        assert len(err.log) == 50  # the last 50 cycles of state come with the error
        st = drv.read_state()
        assert st.robot_mode == RobotMode.REFLEX and "joint_reflex" in st.current_errors
        # braking: within the official acceleration and jerk limits, ending at rest
        _, a, j = _fd_from(drv.box.cycle_log)
        assert np.all(np.abs(a) <= LIM.ddq_max * (1 + 1e-6)) and np.all(np.abs(j) <= LIM.dddq_max * (1 + 1e-6))
        assert np.allclose(st.dq, 0)
        with pytest.raises(CommandRejected):
            drv.execute(_traj(segment(st.q, HOME, f=0.5)))
        rest = st.q.copy()
        drv.automatic_error_recovery()
        st2 = drv.read_state()
        assert st2.robot_mode == RobotMode.IDLE and not st2.current_errors
        assert "joint_reflex" in st2.last_motion_errors  # libfranka keeps reflex_reason until the next motion
        off = np.abs(st2.q - rest)
        assert 0 < off.max() <= s.box.recovery_max_offset_rad + 1e-12  # off the path, by a small bounded amount
        # the remainder runs after recovery, from where the arm now is
        res = drv.execute(_traj(segment(st2.q, path[-1], f=0.5)))
        assert res.completed and not drv.read_state().last_motion_errors
    finally:
        drv.close()


def _fd_from(log):
    """Finite differences of the commanded positions over the move and braking cycles."""
    q = log.q_c[np.isin(log.mode, (RobotMode.MOVE, RobotMode.REFLEX))]
    v = np.diff(q, axis=0) / DT
    a = np.diff(v, axis=0) / DT
    return v, a, np.diff(a, axis=0) / DT


def test_recovery_without_error_is_a_noop_and_user_stop_refuses():
    s = scenario_from_dict({"seed": 3, "faults": [{"kind": "user_stop", "motion": 0, "after_s": 0.1,
                                                    "duration_s": 2.0}]})
    drv = sim_arm(s)
    try:
        with pytest.raises(UserStopped):
            drv.execute(_traj(segment(HOME, HOME + 0.2, f=0.5)))
        assert drv.read_state().robot_mode == RobotMode.USER_STOPPED
        with pytest.raises(RecoveryFailed):
            drv.automatic_error_recovery()
        with pytest.raises(CommandRejected):
            drv.execute(_traj(segment(drv.read_state().q, HOME, f=0.5)))
        drv.wait(2.5)  # the user releases the stop
        assert drv.read_state().robot_mode == RobotMode.IDLE
        assert drv.execute(_traj(segment(drv.read_state().q, HOME, f=0.5))).completed
    finally:
        drv.close()


def test_stop_condition_brakes_and_reports():
    box = box_for(scenario(), record=True)
    rows = segment(HOME, HOME + 0.5, f=0.5)
    out = run(box, rows, stop_condition=lambda st: "too far" if st.q[0] > HOME[0] + 0.2 else None)
    assert out.status == "stopped" and out.stop_reason == "too far"
    assert box.mode == RobotMode.IDLE and not box.errors
    assert box.q[0] < HOME[0] + 0.35 and np.allclose(box.dq, 0)


def test_set_collision_behavior_lower_threshold_triggers_reflex():
    s = scenario_from_dict({"seed": 3, "faults": [{"kind": "external_force", "link": 7, "force_n": [0, 0, -8],
                                                    "motion": 0, "after_s": 0.2, "duration_s": 0.1}]})
    box = box_for(s)
    assert run(box, segment(HOME, HOME + 0.3, f=0.3)).status == "finished"  # 8 N is below 20 N
    box.set_collision_behavior(CollisionBehavior.uniform((2.0,) * 7, (3.0,) * 6))
    box.inject(FaultConfig(kind="external_force", link=7, force_n=(0, 0, -8), motion=1, after_s=0.2))
    out = run(box, segment(box.q, HOME, f=0.3))
    assert out.status == "aborted" and set(out.errors.names) & {"joint_reflex", "cartesian_reflex"}


# ---------------------------------------------------------------------------------------
# determinism and chunking

def _feed(box: ControllerBox, rows: np.ndarray, step_by_step: bool):
    """One motion: the rows in one call, or one command per call (the block evaluation must
    not tell the difference)."""
    box.start_motion()
    if not step_by_step:
        return box.stream(rows)
    out = None
    for k in range(len(rows)):
        out = box.stream(rows[k:k + 1], finished=k == len(rows) - 1)
        if out.status not in ("running", "finished"):
            break
    return out


def _scripted_run(seed: int, step_by_step: bool = False) -> tuple[str, list[str]]:
    s = scenario_from_dict({"seed": seed, "faults": [{"kind": "reflex", "reflex": "cartesian_reflex", "motion": 1,
                                                       "after_s": 0.3}]})
    box = box_for(s)
    for target in (HOME + 0.3, HOME - 0.2, HOME + 0.1):
        for _ in range(2):
            out = _feed(box, segment(box.q, target, f=0.7), step_by_step)
            if out.status == "finished":
                box.idle(1.0)
                break
            box.automatic_error_recovery()
    return box.log_digest(), box.events


def test_same_seed_same_log_and_chunking_is_exact():
    d1, e1 = _scripted_run(5)
    d2, e2 = _scripted_run(5)
    assert d1 == d2 and e1 == e2
    d3, e3 = _scripted_run(5, step_by_step=True)
    assert d3 == d1 and e3 == e1  # one command at a time gives bit-identical state
    d4, _ = _scripted_run(6)
    assert d4 != d1  # the seed drives the recovery displacement


def test_random_valid_full_speed_segments_never_trip_the_box():
    """Ruckig-timed straight segments at the full limits (speed factor 1), clear of
    self-collision along the line, pass every check: the box has no false positives."""
    rng = np.random.default_rng(21)
    box = box_for(scenario())
    probe = box_for(scenario())
    done = 0
    while done < 25:
        target = np.clip(box.q + rng.uniform(-1.2, 1.2, 7), LIM.q_min + 0.02, LIM.q_max - 0.02)
        line = [box.q + t * (target - box.q) for t in np.linspace(0, 1, 40)]
        if min(probe.self_collision.min_distance(c)[0] for c in line) < 0.03:
            continue  # the look-ahead may legitimately see a near miss
        out = run(box, segment(box.q, target, f=1.0))
        assert out.status == "finished", out.detail
        done += 1


# ---------------------------------------------------------------------------------------
# scheduled faults inside a block (issue 11): every fault acts exactly once, at its own time

def _fault_box(faults, record=False):
    return box_for(scenario_from_dict({"seed": 3, "faults": faults}), record=record)


def _fired(box):
    return {f.index: f for f in box.fired}


def test_fault_after_an_early_stop_in_the_same_block_still_happens():
    """The reproduction: a joint offset due at 0.5 s, the motion stopped at 0.1 s by the stop
    condition, then idle(1): the offset happens, at 0.5 s, and the log says so there."""
    box = _fault_box([{"kind": "joint_offset", "joint": 3, "offset_rad": 0.02, "at_s": 0.5}])
    out = run(box, segment(HOME, HOME + 0.5, f=0.3), stop_condition=lambda st: "stop" if st.time_s >= 0.1 else None)
    assert out.status == "stopped"
    assert box.offset[2] == 0.0  # not yet due
    box.idle(1.0)
    assert box.offset[2] == pytest.approx(0.02)
    (f,) = box.fired
    assert f.fired_s == pytest.approx(0.5) and f.due_s == pytest.approx(0.5)
    assert any(line.startswith("[t=    0.500 s] fault #0 joint_offset") for line in box.events), box.events


def test_reflex_early_in_a_block_keeps_the_later_faults_of_that_block():
    faults = [{"kind": "reflex", "reflex": "joint_reflex", "at_s": 0.2},
              {"kind": "joint_offset", "joint": 2, "offset_rad": -0.01, "at_s": 0.25},  # during braking
              {"kind": "reflex", "reflex": "cartesian_reflex", "at_s": 0.3},  # after braking: next motion
              {"kind": "joint_offset", "joint": 5, "offset_rad": 0.01, "at_s": 0.9}]  # while idle
    box = _fault_box(faults)
    out = run(box, segment(HOME, HOME + 0.5, f=0.3))
    assert out.status == "aborted" and out.errors.names == ("joint_reflex",) and out.cycle == 199
    fired = _fired(box)
    assert set(fired) == {0, 1}  # the reflex and the offset during braking
    assert fired[1].fired_s == pytest.approx(0.25)
    box.automatic_error_recovery()
    box.idle(1.0)
    assert set(_fired(box)) == {0, 1, 3} and _fired(box)[3].fired_s == pytest.approx(0.9)
    assert box.offset[1] == pytest.approx(-0.01) and box.offset[4] == pytest.approx(0.01)
    # the reflex due at 0.3 s fell into braking/recovery: it aborts the next motion at its first command
    out = run(box, segment(box.q, box.q + 0.1, f=0.3))
    assert out.status == "aborted" and out.errors.names == ("cartesian_reflex",) and out.cycle == 0
    f2 = _fired(box)[2]
    assert f2.due_s == pytest.approx(0.3) and f2.fired_s > 1.0
    assert any("fault #2 reflex due during" in line and line.startswith("[t=    0.300 s]") for line in box.events)


def _block_run(step_by_step: bool):
    """A 3 s motion (three blocks) with faults at the first, a middle and the last cycle of a
    block, before and after a failing cycle, then recovery and a second motion."""
    faults = [{"kind": "joint_offset", "joint": 1, "offset_rad": 0.001, "at_s": 0.001},  # first cycle, block 1
              {"kind": "external_force", "link": 7, "force_n": [0, 0, -5], "at_s": 0.5, "duration_s": 0.05},
              {"kind": "joint_offset", "joint": 2, "offset_rad": 0.001, "at_s": 1.0},  # last cycle, block 1
              {"kind": "lost_commands", "cycles": 10, "at_s": 1.001},  # first cycle, block 2
              {"kind": "joint_offset", "joint": 3, "offset_rad": 0.001, "at_s": 1.3},  # before the failing cycle
              {"kind": "reflex", "reflex": "joint_reflex", "at_s": 1.5},  # the failing cycle, mid-block
              {"kind": "joint_offset", "joint": 4, "offset_rad": 0.001, "at_s": 1.51},  # after it (braking)
              {"kind": "joint_offset", "joint": 5, "offset_rad": 0.001, "at_s": 2.0},  # last cycle of block 2
              {"kind": "reflex", "reflex": "cartesian_reflex", "motion": 1, "after_s": 0.2}]
    box = _fault_box(faults, record=True)
    target = HOME + np.array([0.6, 0.3, -0.5, 0.4, 0.6, 0.5, -0.6])
    for _ in range(3):
        out = _feed(box, segment(box.q, target, f=0.1), step_by_step)
        if out.status == "finished":
            break
        box.automatic_error_recovery()
        box.idle(0.3)
    return box


def test_block_evaluation_equals_one_command_at_a_time_with_faults_anywhere_in_a_block():
    chunked, single = _block_run(False), _block_run(True)
    assert chunked.phases[0][2] - chunked.phases[0][1] > 1000  # motion 0 spans two blocks before its reflex
    assert chunked.log_digest() == single.log_digest()
    assert chunked.events == single.events
    assert chunked.fired == single.fired
    fired = _fired(chunked)
    assert sorted(fired) == list(range(9))  # every fault acted exactly once
    assert len(chunked.fired) == 9
    for i in range(8):  # the at_s faults acted at their own time (the braking offset too)
        assert fired[i].fired_s == pytest.approx(fired[i].due_s, abs=1e-9), fired[i]
    assert fired[5].fired_s == pytest.approx(1.5)
    q = chunked.cycle_log
    recovered = chunked.phases[2][2] * DT  # end of the first recovery
    after = (q.time_s >= 1.51 - 1e-9) & (q.time_s <= recovered + 1e-9)
    before = (q.time_s >= 1.3) & (q.time_s < 1.51 - 1e-9)
    assert after.sum() > 400 and before.sum() > 100
    assert np.allclose(q.q[after, 3] - q.q_c[after, 3], 0.001)  # the offset during braking is in the log
    assert np.allclose(q.q[before, 3] - q.q_c[before, 3], 0.0)


def test_cycle_ring_keeps_the_newest_rows_in_order():
    """The box's log tail (a ring of fixed arrays) holds exactly what concatenating every part
    and keeping the last rows would: parts of 1 row (the FCI tick), several, and more than
    the ring at once, across many wraps."""
    rng = np.random.default_rng(3)
    ring = CycleRing(50)
    parts: list[CycleLog] = []
    t = 0
    for n in [1] * 130 + [7, 49, 50, 51, 3, 120, 1, 1, 64, 0, 2] + [1] * 40:
        times = np.arange(t, t + n, dtype=float)
        t += n
        part = CycleLog(times, rng.normal(size=(n, 7)), rng.normal(size=(n, 7)), rng.normal(size=(n, 7)),
                        rng.normal(size=(n, 7)), rng.integers(0, 5, size=n).astype(np.int8))
        parts.append(part)
        ring.append(part)
        want = CycleLog.concat(parts).tail(50)
        got = ring.log()
        for f in ("time_s", "q", "dq", "q_c", "tau_ext", "mode"):
            np.testing.assert_array_equal(getattr(got, f), getattr(want, f), err_msg=f"after {t} rows: {f}")
    assert len(ring.log()) == 50
    with pytest.raises(ValueError, match="ring size 0"):
        CycleRing(0)
