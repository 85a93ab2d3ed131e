"""The FCI emulator as a test bench (issue 17): the arm's compliance in contact and the way
out of a contact reflex, through the unmodified pylibfranka client; the readiness probe
against a running emulator, against nothing and against a stalled server; and the pytest
plugin's fixture used from a scratch project that has nothing but it."""

from __future__ import annotations

import gc
import socket
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from fci_server_process import REPO, ServerProcess

pl = pytest.importorskip("pylibfranka")

#: The box's default joint stiffness (box.joint_stiffness_nm_per_rad), Nm/rad.
K_DEFAULT = np.array([3000, 3000, 3000, 2500, 2500, 2000, 2000], dtype=float)


def _block_scenario(tmp: Path) -> tuple[Path, np.ndarray]:
    """The default scenario plus a 6 cm cube that stays in the lab, 14 cm from the flange in
    the direction the flange moves when joint 1 turns positive from home (found with the
    lab's own kinematics); and that direction (lab frame)."""
    from drivers.config import load_scenario
    from drivers.robot_model import home_rad
    from sim.backends import lab_for

    sc = load_scenario(REPO / "configs" / "default.toml", ("faults=[]",))
    home = home_rad(sc)
    lab = lab_for(sc, gui=False)
    try:
        p0 = lab.link_frames(home)[8][:3, 3]
        q1 = home.copy()
        q1[0] += 0.05
        d = lab.link_frames(q1)[8][:3, 3] - p0
    finally:
        lab.close()
    d /= np.linalg.norm(d)
    centre = p0 + 0.14 * d
    text = (REPO / "configs" / "default.toml").read_text()
    text = "\n".join(ln for ln in text.splitlines() if not ln.startswith("faults"))  # the block is our one fault
    path = tmp / "block.toml"
    path.write_text(text + textwrap.dedent(f"""

        [[faults]]
        kind = "obstacle"
        at_s = 0.0
        duration_s = 0.0
        shape = "box"
        size_m = [0.06, 0.06, 0.06]
        position_m = [{centre[0]:.6f}, {centre[1]:.6f}, {centre[2]:.6f}]
        """))
    return path, d


def _move_j1(robot, delta: float, duration_s: float = 3.0):
    """Turn joint 1 by ``delta`` rad from the box's desired position q_d (where Franka says a
    motion must start) along a quintic; the other joints hold. Returns None when the motion
    completed, else the exception's text."""
    from drivers.command_stream import CommandStream, Headroom
    from drivers.robot_model import limits_for

    ctrl = robot.start_joint_position_control(pl.ControllerMode.JointImpedance)
    stream = None
    try:
        while True:
            st, _ = ctrl.readOnce()
            tick = int(round(st.time.to_sec() * 1000))
            if stream is None:
                q0 = np.array(st.q_d)
                s = np.minimum(np.arange(int(duration_s * 1000) + 1) * 1e-3 / duration_s, 1.0)
                path = np.repeat(q0[None], len(s), axis=0)
                path[:, 0] += delta * s ** 3 * (10 - 15 * s + 6 * s * s)
                stream = CommandStream(path, Headroom.of(limits_for("panda"), 0.5))
            cmd, done = stream.command(tick, st.q_d, st.dq_d, st.ddq_d)
            jp = pl.JointPositions(list(cmd))
            jp.motion_finished = bool(done)
            ctrl.writeOnce(jp)
            if done:
                return None
    except Exception as exc:  # noqa: BLE001 - the test reads it
        return f"{type(exc).__name__}: {exc}"
    finally:
        del ctrl


def _fresh(robot):
    robot.read_once()
    return robot.read_once()


def test_contact_reflex_then_a_motion_away_completes_and_one_further_in_reflexes(tmp_path):
    config, _ = _block_scenario(tmp_path)
    server = ServerProcess(tmp_path, config=config).start()
    robot = None
    try:
        robot = pl.Robot(server.host, pl.RealtimeConfig.kIgnore)
        home = np.array(_fresh(robot).q)

        # into the block: the box stops the arm with a contact reflex, the arm left against it
        err = _move_j1(robot, +0.4)
        assert err is not None and "reflex" in err, err
        st = _fresh(robot)
        assert st.robot_mode == pl.RobotMode.Reflex
        q, q_d, tau = np.array(st.q), np.array(st.q_d), np.array(st.tau_ext_hat_filtered)
        travelled = q[0] - home[0]
        assert 0.05 < travelled < 0.4, travelled  # it got to the block, not through it
        # compliance: the arm yields to the block under the joint impedance, so the external
        # torque is what the impedance spring holds, K (q - q_d), and the arm is off q_d
        assert np.abs(q - q_d).max() > 1e-3
        assert np.abs(tau).max() > 5.0
        np.testing.assert_allclose(tau, K_DEFAULT * (q - q_d), rtol=0.02, atol=0.05)

        # automatic error recovery: the controller takes up where the arm is; the contact relaxes
        robot.automatic_error_recovery()
        st = _fresh(robot)
        assert st.robot_mode == pl.RobotMode.Idle and not st.current_errors
        upper = np.array([20, 20, 18, 18, 16, 14, 12], dtype=float)  # the box's reflex thresholds
        assert np.all(np.abs(np.array(st.tau_ext_hat_filtered)) < upper), list(st.tau_ext_hat_filtered)

        # away from the block: starts and completes, no reflex, out of contact
        assert _move_j1(robot, -0.2) is None
        st = _fresh(robot)
        assert st.robot_mode == pl.RobotMode.Idle and not st.current_errors
        assert np.abs(np.array(st.tau_ext_hat_filtered)).max() < 1e-3
        np.testing.assert_allclose(st.q, st.q_d, atol=1e-6)  # free: no deflection

        # and further in than before: a reflex again
        err = _move_j1(robot, +0.5)
        assert err is not None and "reflex" in err, err
    finally:
        robot = None
        gc.collect()
        server.stop()
    log = server.err.read_text()
    assert "Traceback" not in log
    assert log.count("Reflex: motion") == 2, log


def test_joint_impedance_sets_how_far_the_arm_yields(tmp_path):
    """Held against the (rigid) block at the same commanded pose, half the stiffness gives
    about half the contact torque: the block fixes where the arm is, the impedance sets how
    hard it presses; the torque balance holds with the new K."""
    config, _ = _block_scenario(tmp_path)
    server = ServerProcess(tmp_path, config=config).start()
    robot = None
    try:
        robot = pl.Robot(server.host, pl.RealtimeConfig.kIgnore)
        assert _move_j1(robot, +0.4) is not None  # into the block, reflex
        st = _fresh(robot)
        tau_full = np.array(st.tau_ext_hat_filtered)
        assert np.abs(tau_full).max() > 5.0
        k_half = K_DEFAULT / 2
        robot.set_joint_impedance(list(k_half))  # the arm settles anew at rest
        st = _fresh(robot)
        q, q_d, tau = np.array(st.q), np.array(st.q_d), np.array(st.tau_ext_hat_filtered)
        np.testing.assert_allclose(tau, k_half * (q - q_d), rtol=0.02, atol=0.05)
        big = np.abs(tau_full) > 1.0
        ratio = tau[big] / tau_full[big]
        assert np.all((ratio > 0.4) & (ratio < 0.6)), ratio
    finally:
        robot = None
        gc.collect()
        server.stop()


def test_one_command_per_call_equals_the_block_evaluation_in_contact(tmp_path):
    """The FCI server feeds the box one command per tick, through its one-cycle path
    (``ControllerBox._step_one``); streamed in one call the same motion goes through the block
    evaluation. Into the block, a reflex, recovery and away again: the same state log to the
    bit (sha256), the same events, the same resting deflection."""
    from drivers.config import load_scenario
    from drivers.robot_model import limits_for
    from hil.planning.timing import time_path
    from sim.backends import box_for, lab_for

    config, _ = _block_scenario(tmp_path)
    sc = load_scenario(config)
    lim = limits_for(sc.robot.model)
    runs = []
    for one_by_one in (False, True):
        lab = lab_for(sc, gui=False)
        try:
            box = box_for(sc, lab)
            for delta in (+0.4, -0.2, +0.5):
                target = box.q_desired.copy()
                target[0] += delta
                rows = time_path(np.array([box.q_desired, target]), lim, sc.speed_factor).positions
                box.start_motion()
                if one_by_one:
                    for k in range(len(rows)):
                        out = box.stream(rows[k:k + 1], finished=k == len(rows) - 1)
                        if out.status != "running":
                            break
                else:
                    out = box.stream(rows)
                if out.status == "aborted":
                    box.automatic_error_recovery()
            runs.append((box.log_digest(), list(box.events), box.deflection.copy(), box.tau_ext.copy()))
        finally:
            lab.close()
    (d1, e1, x1, t1), (d2, e2, x2, t2) = runs
    assert sum("Reflex: motion" in e for e in e1) == 2  # into the block, and further in
    assert e1 == e2
    assert d1 == d2
    np.testing.assert_array_equal(x1, x2)
    np.testing.assert_array_equal(t1, t2)


# ---------------------------------------------------------------------------------------
# the probe


def _check(*args: str, timeout_s: float = 30.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "sim.fci_server", "--check", *args], cwd=REPO,
                          capture_output=True, text=True, timeout=timeout_s)


def test_probe_against_a_running_emulator_exits_0(tmp_path):
    server = ServerProcess(tmp_path).start()
    try:
        res = _check(server.host)
        assert res.returncode == 0, res.stderr
        assert f"FCI server at {server.host}:1337 ready" in res.stdout
        # the hil verb is the same probe; the server served both and is free again
        res = subprocess.run([sys.executable, "-m", "hil.cli", "emulator", "--check", server.host, "--timeout", "5"],
                             cwd=REPO, capture_output=True, text=True, timeout=60)
        assert res.returncode == 0, res.stdout + res.stderr
        robot = pl.Robot(server.host, pl.RealtimeConfig.kIgnore)  # a real client right after the probes
        assert robot.read_once().robot_mode == pl.RobotMode.Idle
        robot = None
        gc.collect()
    finally:
        server.stop()


def test_probe_against_nothing_exits_1_with_a_clear_message():
    t0 = time.monotonic()
    res = _check("127.0.0.253", "--timeout", "3")
    assert res.returncode == 1
    assert "no FCI server at 127.0.0.253:1337: connection refused" in res.stderr
    assert "Traceback" not in res.stderr
    assert time.monotonic() - t0 < 20


def test_probe_against_a_stalled_server_gives_up_within_its_timeout():
    """A server that accepts the TCP connection and never answers (a hung emulator)."""
    ls = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    ls.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    ls.bind(("127.0.0.252", 1337))
    ls.listen(4)
    held: list[socket.socket] = []

    def accept() -> None:
        try:
            while True:
                conn, _ = ls.accept()
                held.append(conn)  # read nothing, answer nothing
        except OSError:
            pass

    threading.Thread(target=accept, daemon=True).start()
    try:
        t0 = time.perf_counter()
        res = _check("127.0.0.252", "--timeout", "1.5")
        took = time.perf_counter() - t0
    finally:
        ls.close()
        for c in held:
            c.close()
    assert res.returncode == 1
    assert "accepted the connection but did not answer Connect within 1.5 s" in res.stderr, res.stderr
    assert took < 1.5 + 5.0, took  # the timeout plus the interpreter's start-up
    bad = _check("127.0.0.252", "--timeout", "0")
    assert bad.returncode == 2 and "--timeout 0.0: must be > 0 s" in bad.stderr


# ---------------------------------------------------------------------------------------
# the pytest plugin, from a project of its own


def test_the_fixture_alone_runs_a_pylibfranka_motion_in_a_scratch_project(tmp_path):
    """A scratch directory with one test file and no conftest: the installed plugin's
    ``franka_emulator`` fixture starts the emulator and the test moves the arm with
    pylibfranka; a second emulator from the factory beside it gets an address of its own."""
    (tmp_path / "test_my_arm.py").write_text(textwrap.dedent('''
        import math
        import pylibfranka as pl
        import pytest

        def test_my_motion(franka_emulator):
            robot = pl.Robot(franka_emulator.host, pl.RealtimeConfig.kIgnore)
            ctrl = robot.start_joint_position_control(pl.ControllerMode.JointImpedance)
            t, q0 = 0.0, None
            while True:
                st, period = ctrl.readOnce()
                if q0 is None:
                    q0 = list(st.q_d)
                t += period.to_sec()
                s = min(t / 1.0, 1.0)
                q = list(q0)
                q[3] += 0.1 * (1 - math.cos(math.pi * s)) / 2
                cmd = pl.JointPositions(q)
                cmd.motion_finished = s >= 1.0
                ctrl.writeOnce(cmd)
                if s >= 1.0:
                    break
            del ctrl
            st = robot.read_once()
            assert abs(st.q[3] - q0[3] - 0.1) < 1e-3
            assert franka_emulator.status()["mode"] == "IDLE"

        @pytest.mark.franka_emulator(overrides=["faults=[]", "emulator.lab=false"])
        def test_two_at_once(franka_emulator, franka_emulator_factory):
            other = franka_emulator_factory.start(overrides=["faults=[]", "emulator.lab=false"])
            assert other.host != franka_emulator.host
            for emu in (franka_emulator, other):
                robot = pl.Robot(emu.host, pl.RealtimeConfig.kIgnore)
                assert robot.read_once().robot_mode == pl.RobotMode.Idle
    '''))
    res = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "test_my_arm.py"],
                         cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout[-4000:] + res.stderr[-2000:]
    assert "2 passed" in res.stdout


def test_the_plugin_is_registered_as_a_pytest11_entry_point():
    from importlib.metadata import entry_points

    names = {ep.name: ep.value for ep in entry_points(group="pytest11")}
    assert names.get("franka_emulator") == "sim.fci.pytest_plugin"
