"""The pylibfranka arm driver (drivers.franka_arm) against our FCI emulator, and a short
acquisition through it compared with the in-process sim run of the same plan.

Each server is ``python -m sim.fci_server`` on its own random loopback address
(tests/fci_server_process.py). The client is the unmodified pylibfranka.
"""

from __future__ import annotations

import gc
import os
import re
import threading
from pathlib import Path

import numpy as np
import pytest

from drivers.config import load_scenario
from drivers.errors import CommandRejected, MotionAborted
from drivers.robot_model import home_rad, limits_for
from drivers.franka_arm import franka_arm
from sim.backends import sim_arm
from fci_server_process import ServerProcess  # noqa: E402  (tests/fci_server_process.py)
from hil.planning.timing import time_path


REPO = Path(__file__).resolve().parents[1]
LIM = limits_for("panda")
STEP = np.array([0.15, -0.1, 0.1, 0.12, 0.0, 0.1, 0.2])


def scenario(host: str, config: Path = REPO / "configs" / "default.toml", *extra: str):
    return load_scenario(config, ("driver.arm='franka'", f"driver.host='{host}'", "driver.realtime='ignore'",
                                  "faults=[]") + extra)


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    srv = ServerProcess(tmp_path_factory.mktemp("fci"), ("faults=[]",)).start()
    yield srv
    assert srv.stop() == 0, srv.stderr()


@pytest.fixture
def arm(server):
    from drivers.franka_arm import franka_arm

    a = franka_arm(scenario(server.host))
    yield a
    # one test's reflex must not fail the next ones on this module's shared box: leave it Idle
    if a.read_state().robot_mode.name != "IDLE":
        a.automatic_error_recovery()
    a.close()
    del a
    gc.collect()  # the connection closes before the next test connects


def move(arm, sign: float = 1.0, speed: float = 0.5):
    q0 = arm.read_state().q
    return time_path(np.array([q0, q0 + sign * STEP]), LIM, speed)


def tolerating_stalls(arm, motion, tries: int = 3):
    """Run ``motion()`` (one or more motions from the arm's present pose) and return its result.

    The tests that use this check the driver's logic (braking, stopping), not real time. On the
    2-core CI machine the client is sometimes stalled beyond the box's 20-cycle bridge; the box
    then ends the motion in communication_constraints_violation, as a real box would. Only that
    reflex, and only that reflex alone, is recovered from and the whole motion retried; any
    other error fails the test.
    """
    for attempt in range(tries):
        try:
            return motion()
        except MotionAborted as exc:
            if exc.errors.names != ("communication_constraints_violation",) or attempt == tries - 1:
                raise
            arm.automatic_error_recovery()
            assert arm.read_state().robot_mode.name == "IDLE"
    raise AssertionError("unreachable")


def test_driver_reads_state_and_executes_a_timed_motion(arm):
    st = arm.read_state()
    assert st.robot_mode.name == "IDLE" and not st.current_errors
    assert np.allclose(st.q, home_rad(scenario("x")), atol=0.05)
    traj = move(arm)
    res = arm.execute(traj)
    assert res.completed and res.stop_reason is None
    assert abs(res.cycles - len(traj.positions)) <= 2
    end = arm.read_state()
    assert np.abs(end.q - traj.positions[-1]).max() < 1e-5  # float32 on the wire
    assert np.abs(end.dq).max() < 1e-6 and end.robot_mode.name == "IDLE"
    assert arm.execute(move(arm, -1.0)).completed


def test_the_control_loops_real_time_class_ends_with_the_motion(arm):
    """libfranka raises the thread that builds its Robot to SCHED_FIFO 99 when the process may
    (here: root). The driver keeps that class for the control loop only: after building the
    Robot (the fixture, in this thread) and after each motion the thread is in its own class,
    so nothing started later inherits real time."""
    before = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
    assert before == (os.SCHED_OTHER, 0)  # pytest's own class, kept through the Robot's construction
    during = []

    def look(st):
        during.append((os.sched_getscheduler(0), os.sched_getparam(0).sched_priority))
        return None

    res = tolerating_stalls(arm, lambda: arm.execute(move(arm), look))
    assert res.completed and during
    if os.geteuid() == 0:  # allowed to: libfranka did raise it (what the restore is for)
        assert during[0] == (os.SCHED_FIFO, 99), during[0]
    assert (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority) == before
    assert tolerating_stalls(arm, lambda: arm.execute(move(arm, -1.0))).completed


def test_pool_workers_leave_an_inherited_real_time_class():
    from concurrent.futures import ProcessPoolExecutor

    from hil.common.workers import exit_with_parent

    if os.geteuid() != 0:
        pytest.skip("setting SCHED_FIFO needs root or CAP_SYS_NICE")
    before = (os.sched_getscheduler(0), os.sched_getparam(0))
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
    try:
        with ProcessPoolExecutor(1, initializer=exit_with_parent, initargs=(os.getpid(),)) as pool:
            policy = pool.submit(os.sched_getscheduler, 0).result(timeout=60)
    finally:
        os.sched_setscheduler(0, *before)
    assert policy == os.SCHED_OTHER


def test_injected_reflex_arrives_as_motion_aborted_then_recovery(arm, server):
    reply = server.side({"kind": "reflex", "reflex": "cartesian_reflex", "motion": "next", "after_s": 0.1})
    assert reply["ok"], reply
    with pytest.raises(MotionAborted) as exc:
        arm.execute(move(arm))
    assert "cartesian_reflex" in exc.value.errors.names
    assert "reflex" in str(exc.value).lower()
    st = arm.read_state()
    assert st.robot_mode.name == "REFLEX" and "cartesian_reflex" in st.last_motion_errors.names
    with pytest.raises(CommandRejected):  # no motion starts in Reflex mode
        arm.execute(time_path(np.array([st.q, st.q + 0.01]), LIM, 0.5))
    arm.automatic_error_recovery()
    st = arm.read_state()
    assert st.robot_mode.name == "IDLE" and not st.current_errors
    q0 = st.q
    assert arm.execute(time_path(np.array([q0, home_rad(scenario("x"))]), LIM, 0.5)).completed


def test_stop_condition_and_stop_from_another_thread_brake_to_rest(arm):
    def by_condition():
        seen = []

        def cond(st):
            seen.append(st.control_command_success_rate)
            return "test: stop here" if len(seen) == 200 else None

        q0 = arm.read_state().q
        traj = time_path(np.array([q0, q0 + 3 * STEP]), LIM, 0.5)
        return traj, arm.execute(traj, cond), seen

    traj, res, seen = tolerating_stalls(arm, by_condition)
    assert not res.completed and res.stop_reason == "test: stop here"
    assert res.cycles < len(traj.positions)
    assert np.abs(arm.read_state().dq).max() < 1e-6
    assert min(seen) > 0.9

    def by_stop():
        q0 = arm.read_state().q
        traj = time_path(np.array([q0, home_rad(scenario("x")) - 4 * STEP]), LIM, 0.5)
        assert len(traj.positions) > 800  # the 0.4 s timer fires well inside the motion, even on a loaded machine
        timer = threading.Timer(0.4, arm.stop)
        timer.start()
        try:
            return traj, arm.execute(traj)
        finally:
            timer.join()

    traj, res = tolerating_stalls(arm, by_stop)
    assert not res.completed and res.stop_reason == "stop() called"
    assert res.cycles < len(traj.positions)  # cut short: the box took fewer commands than the motion has
    st = arm.read_state()
    assert st.robot_mode.name == "IDLE" and np.abs(st.dq).max() < 1e-6
    assert tolerating_stalls(arm, lambda: arm.execute(time_path(np.array([arm.read_state().q,
                                                                          home_rad(scenario("x"))]),
                                                                LIM, 0.5))).completed


@pytest.mark.slow  # the default suite's time (CI's 15 minutes); scripts/test.sh --slow runs it
def test_short_acquisition_through_pylibfranka_matches_the_in_process_run(tmp_path):
    """configs/emulator.toml (48 way-points, one injected reflex) through pylibfranka against
    the emulator in real time, then the same plan in-process: the same way-points imaged and
    failed, the same joint states at every exposure within tracking tolerance."""
    from hil.execution.acquisition import Acquisition
    from hil.common.journal import read_journal
    from hil.planning.planner import plan_acquisition

    cfg = REPO / "configs" / "emulator.toml"
    srv = ServerProcess(tmp_path, (f"planning.cache_dir='{tmp_path / 'cache'}'",), config=cfg).start()
    try:
        common = (f"driver.host='{srv.host}'", f"planning.cache_dir='{tmp_path / 'cache'}'",
                  "detector.backend='none'")
        sc = load_scenario(cfg, common)
        assert sc.faults, "the emulator scenario injects a reflex"
        plan = plan_acquisition(sc, progress=False, log=lambda s: None).plan
        runs = {}
        with franka_arm(sc) as arm:
            runs["fci"] = Acquisition(sc, plan, arm, tmp_path / "fci", progress=False, log=lambda s: None).run()
        sim_sc = load_scenario(cfg, common + ("driver.arm='sim'",))
        with sim_arm(sim_sc) as arm:
            runs["sim"] = Acquisition(sim_sc, plan, arm, tmp_path / "sim", progress=False, log=lambda s: None).run()
    finally:
        assert srv.stop() == 0, srv.stderr()
    # The client misses states on this VM now and then; the box bridges them and the driver
    # returns to the trajectory smoothly (drivers/command_stream.py), so the only reflex of
    # the run is the injected one. A client stalled beyond the box's bridge (20 ms) would be
    # a communication_constraints_violation, not a spurious discontinuity: allowed once, as a
    # real box would raise it too.
    aborted = re.findall(r"motion \d+ ended aborted -> Move status REFLEX_ABORTED: [^\n]*", srv.stderr())
    stalls = [a for a in aborted if "communication_constraints_violation" in a]
    others = [a for a in aborted if a not in stalls]
    assert len(others) == 1 and "injected fault" in others[0], aborted
    assert len(stalls) <= 1, stalls
    assert runs["sim"].complete and runs["sim"].reflexes == 1, runs["sim"]
    assert runs["fci"].complete and runs["fci"].reflexes == 1 + len(stalls), (runs["fci"], srv.stderr()[-3000:])
    recs = {k: read_journal(tmp_path / k / "journal.jsonl") for k in runs}
    exp = {k: {r["waypoint"]: r for r in v if r["type"] == "exposure" and r["use"]} for k, v in recs.items()}
    failed = {k: sorted(r["waypoint"] for r in v if r["type"] == "failed") for k, v in recs.items()}
    assert len(failed["sim"]) == 1 and set(failed["sim"]) <= set(failed["fci"])
    assert set(exp["fci"]) | set(failed["fci"]) == set(exp["sim"]) | set(failed["sim"])
    assert len(failed["fci"]) == 1 + len(stalls)
    worst = max(np.abs(np.subtract(exp["fci"][w]["q_meas"], exp["sim"][w]["q_meas"])).max() for w in exp["fci"])
    assert worst < 1e-4, worst  # both at their commanded way-points; float32 on the wire
    homing = [r for r in recs["fci"] if r["type"] == "exposure" and r["homing"]]
    assert len(homing) == 1 and not homing[0]["use"]


def test_real_robot_scenario_differs_from_the_emulator_one_only_in_the_driver():
    import dataclasses

    em = load_scenario(REPO / "configs" / "emulator.toml")
    real = load_scenario(REPO / "configs" / "franka.toml")
    assert (em.driver.arm, em.driver.host, em.driver.realtime) == ("franka", "127.0.0.1", "ignore")
    assert real.driver.arm == "franka" and real.driver.realtime == "enforce" and real.driver.host != em.driver.host
    same = lambda s: dataclasses.replace(s, name="", driver=em.driver, faults=())  # noqa: E731
    assert same(em) == same(real)  # faults are the emulator's only


def test_no_simulated_images_of_a_real_arm(tmp_path):
    from hil.imaging.projections import imaging
    from hil.wiring import open_detector

    sc = load_scenario(REPO / "configs" / "franka.toml")
    lines: list[str] = []
    arm = object()
    with imaging(sc, arm, open_detector(sc, arm, lines.append), tmp_path, lines.append) as (detector, pool):
        assert detector is None and pool is None
    assert "images only the simulated arm" in lines[0]


def test_no_box_at_the_address_is_communication_lost():
    from drivers.errors import CommunicationLost

    with pytest.raises(CommunicationLost, match="127.0.0.99"):
        franka_arm(scenario("127.0.0.99"))  # nothing listens there
