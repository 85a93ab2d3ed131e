"""The FCI server against the unmodified pylibfranka client, over loopback.

Each server runs as its own process (``python -m sim.fci_server``), as it must: pylibfranka
holds the GIL in its blocking calls. libfranka always connects to TCP port 1337, so every
server here binds its own random loopback address (127.x.y.z) instead of a free port; a
taken address is retried. Most tests share one module-scoped server and leave it Idle.

Tolerances: the state carries float32, so positions read back agree with float64 values to
about 3e-7 rad (|q| < 3 rad times float32's 1.2e-7 relative step); 1e-5 rad is used where a
motion's end is compared with its target.
"""

from __future__ import annotations

import gc
import json
import random
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional

import numpy as np
import pytest

from drivers.config import load_scenario
from drivers.robot_model import forward_kinematics, home_rad, limits_for
from fci_server_process import ServerProcess  # noqa: E402  (tests/fci_server_process.py)
from sim import fci_protocol as fp

import pylibfranka as pl  # noqa: E402  (a project dependency)

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "configs" / "default.toml"
#: The shared server bridges 100 missing cycles (not the default 20): the machine running
#: the tests is shared, and a Python client on it can stall for tens of ms. The timing
#: tests below use pauses well above it.
BRIDGE = 100


# ---------------------------------------------------------------------------------------
# the protocol module on its own


def test_datagram_sizes_match_the_protocol():
    assert fp.ROBOT_STATE_SIZE == fp.ROBOT_STATE_DTYPE.itemsize == 1377
    assert fp.ROBOT_COMMAND_SIZE == fp.ROBOT_COMMAND_DTYPE.itemsize == 371
    assert len(fp.pack_robot_state(fp.new_robot_state())) == 1377
    assert fp.REQUEST_PAYLOAD_SIZES[fp.Command.MOVE] == 4 + 4 + 48 + 1 + 56
    assert fp.REQUEST_PAYLOAD_SIZES[fp.Command.SET_COLLISION_BEHAVIOR] == 52 * 8


def test_requests_and_datagrams_round_trip():
    reqs = {
        fp.Command.CONNECT: fp.ConnectRequest(10, 40000),
        fp.Command.MOVE: fp.MoveRequest(0, 1, (0.1, 0.2, 0.3), (0.4, 0.5, 0.6), True, tuple(range(7))),
        fp.Command.SET_COLLISION_BEHAVIOR: fp.SetCollisionBehaviorRequest(
            *(tuple(float(i + k) for i in range(7)) for k in range(4)),
            *(tuple(float(i + k) for i in range(6)) for k in range(4))),
        fp.Command.SET_GUIDING_MODE: fp.SetGuidingModeRequest((True, False, True, False, True, False), True),
        fp.Command.SET_LOAD: fp.SetLoadRequest(0.5, (0.0, 0.0, 0.05), tuple(float(i) for i in range(9))),
        fp.Command.STOP_MOVE: fp.EmptyRequest(),
    }
    for cmd, req in reqs.items():
        data = fp.pack_request(cmd, 7, req)
        hdr = fp.parse_header(data)
        assert (hdr.command, hdr.command_id, hdr.size) == (cmd, 7, len(data))
        assert fp.parse_request(hdr, data[fp.HEADER_SIZE:]) == req
    cmd = fp.RobotCommand(42, np.arange(7.0), -np.arange(7.0), motion_generation_finished=True)
    back = fp.parse_robot_command(fp.pack_robot_command(cmd))
    assert back.message_id == 42 and back.motion_generation_finished and not back.valid_elbow
    assert np.array_equal(back.q_c, cmd.q_c) and np.array_equal(back.dq_c, cmd.dq_c)
    st = fp.new_robot_state()
    st["message_id"], st["q"], st["robot_mode"] = 99, np.linspace(-1, 1, 7), 4
    st["errors"][7] = True
    parsed = fp.parse_robot_state(fp.pack_robot_state(st))
    assert parsed["message_id"] == 99 and parsed["robot_mode"] == 4 and parsed["errors"][7]
    assert np.allclose(parsed["q"], np.linspace(-1, 1, 7), atol=1e-7)  # float32 on the wire


def test_malformed_input_raises_protocol_error():
    with pytest.raises(fp.ProtocolError, match="truncated header"):
        fp.parse_header(b"\x00" * 5)
    with pytest.raises(fp.ProtocolError, match="below the header"):
        fp.parse_header(fp.pack_header(1, 0, 4))
    with pytest.raises(fp.ProtocolError, match="exceeds"):
        fp.parse_header(fp.pack_header(1, 0, 0xFFFFFFF0))
    with pytest.raises(fp.ProtocolError, match="unknown command id 99"):
        fp.command_of(fp.Header(99, 0, 12))
    with pytest.raises(fp.ProtocolError, match="MOVE request: payload of 3 bytes, expected 113"):
        fp.parse_request(fp.Header(1, 0, 15), b"abc")
    with pytest.raises(fp.ProtocolError, match="370 bytes, expected 371"):
        fp.parse_robot_command(b"\x00" * 370)
    with pytest.raises(fp.ProtocolError, match="expected 1377"):
        fp.parse_robot_state(b"\x00" * 1378)
    framer = fp.TcpFramer()
    msg = fp.pack_request(fp.Command.STOP_MOVE, 3, fp.EmptyRequest())
    assert framer.feed(msg[:5]) == [] and framer.pending == 5
    assert "truncated header" in framer.describe_pending()
    (hdr, payload), = framer.feed(msg[5:])
    assert hdr.command == fp.Command.STOP_MOVE and payload == b""
    with pytest.raises(fp.ProtocolError):
        framer.feed(fp.pack_header(0, 0, 1 << 30))
    assert framer.broken


# ---------------------------------------------------------------------------------------
# server processes


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    srv = ServerProcess(tmp_path_factory.mktemp("fci"), ("faults=[]", f"box.bridge_cycles={BRIDGE}")).start()
    yield srv
    rc = srv.stop()
    assert rc == 0, f"exit code {rc}\n{srv.stderr()}"


class RawClient:
    """A hand-written FCI client on plain sockets (for what pylibfranka never sends)."""

    def __init__(self, host: str, timeout_s: float = 2.0):
        self.tcp = socket.create_connection((host, fp.COMMAND_PORT), timeout=timeout_s)
        self.tcp.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.udp.bind(("0.0.0.0", 0))
        self.udp.settimeout(timeout_s)
        self.framer = fp.TcpFramer(max_size=1 << 20)
        self.responses: list[fp.Response] = []
        self.next_id = 0
        self.server_udp: Optional[tuple[str, int]] = None

    def request(self, cmd: fp.Command, req: fp.Request) -> int:
        cid = self.next_id
        self.next_id += 1
        self.tcp.sendall(fp.pack_request(cmd, cid, req))
        return cid

    def response(self, command_id: int, timeout_s: float = 2.0) -> fp.Response:
        t0 = time.monotonic()
        while True:
            for i, r in enumerate(self.responses):
                if r.header.command_id == command_id:
                    return self.responses.pop(i)
            left = timeout_s - (time.monotonic() - t0)
            if left <= 0:
                raise TimeoutError(f"no response to command id {command_id} in {timeout_s} s")
            self.tcp.settimeout(left)
            data = self.tcp.recv(65536)
            if not data:
                raise ConnectionError("server closed the connection")
            self.responses += [fp.parse_response(h, p) for h, p in self.framer.feed(data)]

    def connect(self, version: int = fp.VERSION) -> fp.Response:
        return self.response(self.request(fp.Command.CONNECT, fp.ConnectRequest(version, self.udp.getsockname()[1])))

    def state(self) -> np.ndarray:
        """The newest state datagram (waits for one, then drains the socket)."""
        data, self.server_udp = self.udp.recvfrom(4096)
        self.udp.setblocking(False)
        try:
            while True:
                data, self.server_udp = self.udp.recvfrom(4096)
        except BlockingIOError:
            pass
        finally:
            self.udp.setblocking(True)
            self.udp.settimeout(2.0)
        return fp.parse_robot_state(data)

    def fresh_state(self) -> np.ndarray:
        """A state sent after this call (the queue may hold only old ones after a pause)."""
        self.udp.setblocking(False)
        try:
            while True:
                self.udp.recvfrom(4096)
        except BlockingIOError:
            pass
        finally:
            self.udp.setblocking(True)
            self.udp.settimeout(2.0)
        data, self.server_udp = self.udp.recvfrom(4096)
        return fp.parse_robot_state(data)

    def command(self, message_id: int, q: np.ndarray, finished: bool = False) -> None:
        self.udp.sendto(fp.pack_robot_command(fp.RobotCommand(message_id, np.asarray(q, float), np.zeros(7),
                                                              motion_generation_finished=finished)),
                        self.server_udp)

    def closed_by_server(self, timeout_s: float = 2.0) -> bool:
        self.tcp.settimeout(timeout_s)
        try:
            while True:
                data = self.tcp.recv(65536)
                if not data:
                    return True
        except (socket.timeout, TimeoutError):
            return False
        except ConnectionResetError:
            return True

    def close(self) -> None:
        self.tcp.close()
        self.udp.close()


def recover_if_needed(srv: ServerProcess) -> None:
    """Bring the shared server back to Idle without errors (raw AutomaticErrorRecovery)."""
    st = srv.wait_for(lambda s: s["client"] is None)
    assert st["client"] is None, f"a client is still connected: {st}"
    if st["mode"] == "IDLE" and not st["errors"]:
        return
    raw = RawClient(srv.host)
    try:
        assert raw.connect().status == fp.ConnectStatus.SUCCESS
        cid = raw.request(fp.Command.AUTOMATIC_ERROR_RECOVERY, fp.EmptyRequest())
        assert raw.response(cid, 5.0).status == fp.AutomaticErrorRecoveryStatus.SUCCESS
    finally:
        raw.close()
    assert srv.wait_for(lambda s: s["client"] is None)["mode"] == "IDLE"


@pytest.fixture
def idle_server(server):
    recover_if_needed(server)
    yield server
    gc.collect()  # drop any pylibfranka object, so the connection closes before the next test


class Client:
    """A pylibfranka Robot; ``close()`` drops the only reference, which closes the connection."""

    def __init__(self, host: str):
        self.robot = pl.Robot(host, pl.RealtimeConfig.kIgnore)

    def close(self) -> None:
        self.robot = None
        gc.collect()


def fresh_state(c: Client):
    """A current state: libfranka's read_once returns the newest datagram *queued*, and after
    a pause of more than ~0.1 s the socket buffer holds only old ones (newer were dropped);
    the second read waits for a new one."""
    c.robot.read_once()
    return c.robot.read_once()


@pytest.fixture
def client(idle_server):
    c = Client(idle_server.host)
    yield c
    c.close()
    idle_server.wait_for(lambda s: s["client"] is None)


@dataclass
class MotionRun:
    """How a client-side timed motion went: ``error`` is "Type: message" or None; q0 and
    target in rad; ``box_time_s`` the motion's duration by the state's clock; ``ticks`` the
    readOnce calls."""

    error: Optional[str]
    q0: Optional[np.ndarray]
    target: Optional[np.ndarray]
    box_time_s: float
    ticks: int


def quintic_motion(c: Client, delta, duration_s: float, velocity: bool = False,
                   hook: Optional[Callable[[int], None]] = None) -> MotionRun:
    """Move by ``delta`` (rad, J1..J7) from the current position along a quintic (rest to
    rest, zero acceleration at both ends) in ``duration_s``, by the state's clock, with
    pylibfranka's readOnce/writeOnce loop; joint positions, or with ``velocity`` the
    quintic's derivative as joint velocities. ``hook(tick)`` runs after every readOnce.

    Joint positions go through ``drivers.command_stream.CommandStream``, as our driver sends
    them: a Python client on this VM now and then misses states, and re-joining the path
    with a jump after the box bridged them would be a discontinuity reflex of the client's
    making, which these tests of the emulator do not test (tests/test_command_stream.py
    shows that the box does raise it)."""
    from drivers.command_stream import CommandStream, Headroom
    from drivers.robot_model import limits_for

    delta = np.asarray(delta, dtype=float)
    q0 = target = stream = None
    t, n = 0.0, 0
    try:
        if velocity:
            ctrl = c.robot.start_joint_velocity_control(pl.ControllerMode.JointImpedance)
        else:
            ctrl = c.robot.start_joint_position_control(pl.ControllerMode.JointImpedance)
    except Exception as exc:  # noqa: BLE001 - reported to the test
        return MotionRun(f"{type(exc).__name__}: {exc}", None, None, 0.0, 0)
    try:
        while True:
            st, dur = ctrl.readOnce()
            n += 1
            if q0 is None:
                q0 = np.array(st.q)
                target = q0 + delta
                s_rows = np.minimum(np.arange(int(round(duration_s * 1000)) + 1) * 1e-3 / duration_s, 1.0)
                path = q0 + delta * (s_rows ** 3 * (10 - 15 * s_rows + 6 * s_rows ** 2))[:, None]
                stream = CommandStream(path, Headroom.of(limits_for("panda"), 0.5))
            t += dur.to_sec()
            if hook is not None:
                hook(n)
            s = min(t / duration_s, 1.0)
            done = t >= duration_s
            if velocity:
                cmd = pl.JointVelocities(list(delta * 30 * s * s * (1 - s) ** 2 / duration_s if not done else
                                              np.zeros(7)))
            else:
                tick = int(round(st.time.to_sec() * 1000))
                u, done = stream.command(tick, st.q_d, st.dq_d, st.ddq_d)
                cmd = pl.JointPositions(list(u))
            cmd.motion_finished = done
            ctrl.writeOnce(cmd)
            if done:
                return MotionRun(None, q0, target, t, n)
    except Exception as exc:  # noqa: BLE001 - reported to the test
        return MotionRun(f"{type(exc).__name__}: {exc}", q0, target, t, n)
    finally:
        del ctrl


# ---------------------------------------------------------------------------------------
# connecting, the state and the model


def test_read_once_and_load_model(client, idle_server):
    st = fresh_state(client)
    scen = load_scenario(CONFIG, ("faults=[]",))
    assert st.robot_mode == pl.RobotMode.Idle
    assert not st.current_errors
    assert st.time.to_sec() > 0.0
    q = np.array(st.q)
    assert np.abs(q - home_rad(scen)).max() < 0.02  # home, or near it after earlier recoveries (<= 0.01 rad each)
    # O_T_EE is forward kinematics of q with F_T_EE, both in the state (float32: 1e-6)
    f_t_ee = fp.from_column_major(st.F_T_EE)
    o_t_ee = fp.from_column_major(st.O_T_EE)
    assert np.allclose(o_t_ee, forward_kinematics(q)[8] @ f_t_ee, atol=1e-6)
    assert st.m_ee == pytest.approx(scen.holder.mass_kg, rel=1e-6)

    model = client.robot.load_model()
    g = np.asarray(model.gravity(st), dtype=float).reshape(-1)
    mass = np.asarray(model.mass(st), dtype=float).reshape(7, 7, order="F")
    jac = np.asarray(model.zero_jacobian(st), dtype=float).reshape(6, 7, order="F")
    cor = np.asarray(model.coriolis(st), dtype=float).reshape(-1)
    for v in (g, mass, jac, cor):
        assert np.all(np.isfinite(v))
    assert np.abs(g).max() > 1.0  # the arm and holder weigh something: gravity torques of Nm
    assert g[0] == pytest.approx(0.0, abs=1e-6)  # J1 is vertical: gravity never loads it
    assert np.allclose(mass, mass.T, atol=1e-9) and np.linalg.eigvalsh(mass).min() > 0.0
    # the client's end-effector Jacobian is the derivative of our forward kinematics
    # (central differences, h = 1e-6 rad: error ~h^2, well below 1e-6 m/rad)
    h = 1e-6
    num = np.empty((3, 7))
    for j in range(7):
        dq = np.zeros(7)
        dq[j] = h
        num[:, j] = ((forward_kinematics(q + dq)[8] @ f_t_ee)[:3, 3]
                     - (forward_kinematics(q - dq)[8] @ f_t_ee)[:3, 3]) / (2 * h)
    assert np.allclose(jac[:3], num, atol=1e-6)
    # the state's own gravity torque (tau_J at rest, no contact) agrees with the client's model
    assert np.allclose(np.array(st.tau_J), g, atol=1e-3)


def test_served_urdf_has_what_libfranka_needs():
    from sim.fci_server import franka_urdf

    scen = load_scenario(CONFIG, ("faults=[]",))
    import xml.etree.ElementTree as ET

    root = ET.fromstring(franka_urdf(scen))
    assert not root.get("name").startswith("tmr")
    assert {ln.get("name") for ln in root.iter("link")} >= {f"link{k}" for k in range(9)}
    lim = limits_for(scen.robot.model)
    for k in range(1, 8):
        joint = next(j for j in root.iter("joint") if j.get("name") == f"joint{k}")
        limit, pbv = joint.find("limit"), joint.find("position_based_velocity_limits")
        assert float(limit.get("lower")) == lim.q_min[k - 1] and float(limit.get("upper")) == lim.q_max[k - 1]
        assert float(limit.get("velocity")) == lim.dq_max[k - 1]
        assert float(pbv.get("deceleration_limit")) == lim.ddq_max[k - 1]
        assert float(pbv.get("velocity_offset")) == 0.0


# ---------------------------------------------------------------------------------------
# motions


def test_timed_joint_position_motion_reaches_its_target(client, idle_server):
    before = idle_server.status()["motion_index"]
    run = quintic_motion(client, [0.25, -0.15, 0.0, 0.2, 0.0, 0.1, -0.3], 2.0)
    assert run.error is None, run.error
    st = fresh_state(client)
    assert st.robot_mode == pl.RobotMode.Idle and not st.current_errors
    assert np.abs(np.array(st.q) - run.target).max() < 1e-5  # float32 state, see the module docstring
    assert np.abs(np.array(st.dq)).max() < 1e-9  # at rest
    assert 2.0 - 1e-9 <= run.box_time_s < 2.0 + 0.01  # the motion took 2 s of box time
    assert st.control_command_success_rate > 0.95
    status = idle_server.status()
    assert status["motion_index"] == before + 1 and status["mode"] == "IDLE"


def test_joint_velocity_motion_integrates_the_commands(client):
    delta = np.array([0.0, 0.1, 0.0, 0.0, -0.2, 0.0, 0.2])
    run = quintic_motion(client, delta, 1.0, velocity=True)
    assert run.error is None, run.error
    st = fresh_state(client)
    assert st.robot_mode == pl.RobotMode.Idle
    # the box integrates dq_c over 1 ms; the sampled quintic velocity integrates to delta
    # within the rectangle rule's error (~1e-4 rad for 1000 samples)
    assert np.abs(np.array(st.q) - run.target).max() < 5e-4


def test_injected_reflex_start_refused_recovery_then_motion_again(client, idle_server):
    reply = idle_server.side({"kind": "reflex", "reflex": "cartesian_reflex", "motion": "next", "after_s": 0.3})
    assert reply["ok"], reply
    run = quintic_motion(client, [0.3, 0, 0, 0, 0, 0, 0], 2.0)
    assert run.error is not None and run.error.startswith("ControlException")
    assert "motion aborted by reflex" in run.error and "cartesian_reflex" in run.error
    assert 0.29 < run.box_time_s < 0.32  # the fault hit 0.3 s into the motion
    st = fresh_state(client)
    assert st.robot_mode == pl.RobotMode.Reflex
    assert "cartesian_reflex" in str(st.current_errors) and "cartesian_reflex" in str(st.last_motion_errors)
    assert np.abs(np.array(st.dq)).max() < 1e-9  # braked to rest

    refused = quintic_motion(client, [0.1, 0, 0, 0, 0, 0, 0], 1.0)
    assert refused.error is not None and "not possible in the current mode" in refused.error
    assert "Reflex" in refused.error

    q_reflex = np.array(st.q)
    client.robot.automatic_error_recovery()
    st = fresh_state(client)
    assert st.robot_mode == pl.RobotMode.Idle and not st.current_errors
    assert "cartesian_reflex" in str(st.last_motion_errors)  # kept until the next motion
    moved = np.abs(np.array(st.q) - q_reflex).max()
    assert 0.0 < moved <= 0.01 + 1e-6  # recovery moves the joints slightly (box.recovery_max_offset_rad)

    again = quintic_motion(client, [-0.2, 0, 0, 0, 0, 0, 0], 1.0)
    assert again.error is None, again.error
    st = fresh_state(client)
    assert np.abs(np.array(st.q) - again.target).max() < 1e-5
    assert not st.last_motion_errors


def test_stop_from_another_thread_preempts_the_motion(client):
    timer = threading.Timer(1.0, client.robot.stop)  # mid-way through the 2 s motion, even if it starts late
    timer.start()
    try:
        run = quintic_motion(client, [0.0, 0.0, 0.3, 0.0, 0.0, 0.0, 0.0], 2.0)
    finally:
        timer.join()
        del timer
    assert run.error is not None and "preempted" in run.error, run.error
    st = fresh_state(client)
    assert st.robot_mode == pl.RobotMode.Idle and not st.current_errors
    assert np.abs(np.array(st.dq)).max() < 1e-9  # braked to rest
    assert abs(st.q[2] - run.q0[2]) > 0.01 and abs(st.q[2] - run.target[2]) > 0.01  # stopped on the way


def test_unsupported_modes_are_rejected_not_ignored(client):
    attempts = {
        "cartesian impedance": lambda r: r.start_joint_position_control(pl.ControllerMode.CartesianImpedance),
        "torque control": lambda r: r.start_torque_control(),
        "cartesian pose": lambda r: r.start_cartesian_pose_control(pl.ControllerMode.JointImpedance),
        "cartesian velocity": lambda r: r.start_cartesian_velocity_control(pl.ControllerMode.JointImpedance),
    }
    for what, start in attempts.items():
        with pytest.raises(Exception, match="command not possible") as info:
            ctrl = start(client.robot)
            del ctrl
        del info
    assert fresh_state(client).robot_mode == pl.RobotMode.Idle


def test_setters_are_stored_and_collision_behavior_reaches_the_box(client, idle_server):
    client.robot.set_joint_impedance([3000.0, 3000.0, 3000.0, 2500.0, 2500.0, 2000.0, 2000.0])
    client.robot.set_cartesian_impedance([3000.0, 3000.0, 3000.0, 300.0, 300.0, 300.0])
    client.robot.set_K(list(fp.column_major(np.eye(4))))
    ne_t_ee = np.eye(4)
    ne_t_ee[2, 3] = 0.01
    client.robot.set_EE(list(fp.column_major(ne_t_ee)))
    client.robot.set_load(0.2, [0.0, 0.0, 0.03], [1e-4, 0, 0, 0, 1e-4, 0, 0, 0, 1e-4])
    st = fresh_state(client)
    assert np.allclose(fp.from_column_major(st.NE_T_EE), ne_t_ee, atol=1e-7)
    assert np.allclose(fp.from_column_major(st.F_T_EE), fp.from_column_major(st.F_T_NE) @ ne_t_ee, atol=1e-6)
    assert st.m_load == pytest.approx(0.2, rel=1e-6) and np.allclose(st.F_x_Cload, [0, 0, 0.03], atol=1e-7)
    with pytest.raises(Exception, match="invalid argument"):
        client.robot.set_collision_behavior([-1.0] * 7, [20.0] * 7, [20.0] * 6, [20.0] * 6)
    bad = np.eye(4)
    bad[0, 0] = 2.0
    with pytest.raises(Exception, match="invalid argument"):
        client.robot.set_EE(list(fp.column_major(bad)))
    try:
        # low thresholds (5 N) and a 10 N push on link 7 during the next motion: a contact reflex
        client.robot.set_collision_behavior([5.0] * 7, [5.0] * 7, [5.0] * 6, [5.0] * 6)
        reply = idle_server.side({"kind": "external_force", "motion": "next", "after_s": 0.2, "link": 7,
                                  "force_n": [10.0, 0.0, 0.0], "duration_s": 0.2})
        assert reply["ok"], reply
        run = quintic_motion(client, [0.1, 0, 0, 0, 0, 0, 0], 1.0)
        assert run.error is not None and "reflex" in run.error, run.error
        assert "joint_reflex" in run.error or "cartesian_reflex" in run.error
        assert 0.19 < run.box_time_s < 0.22  # when the push came
        client.robot.automatic_error_recovery()
    finally:
        client.robot.set_collision_behavior([20, 20, 18, 18, 16, 14, 12], [20, 20, 18, 18, 16, 14, 12],
                                            [20, 20, 20, 25, 25, 25], [20, 20, 20, 25, 25, 25])
        client.robot.set_EE(list(fp.column_major(np.eye(4))))
        client.robot.set_load(0.0, [0.0, 0.0, 0.0], [0.0] * 9)


# ---------------------------------------------------------------------------------------
# timing: checks are keyed to message ids, not to wall time


def test_emulator_lateness_never_causes_a_reflex(client, idle_server):
    """The server process is frozen for 0.3 s (3x the bridge) mid-motion: it just sends later."""
    pid = idle_server.proc.pid
    freezer: list[subprocess.Popen] = []

    def freeze(tick: int) -> None:
        if tick == 300:
            freezer.append(subprocess.Popen(["sh", "-c", f"kill -STOP {pid}; sleep 0.3; kill -CONT {pid}"]))

    t0 = time.monotonic()
    run = quintic_motion(client, [0.2, 0, 0, 0, 0, 0, 0], 1.0, hook=freeze)
    wall = time.monotonic() - t0
    freezer[0].wait(5)
    assert run.error is None, run.error
    assert wall > 1.25  # the freeze really happened inside the motion
    assert abs(run.box_time_s - 1.0) < 0.01  # box time did not jump over the freeze
    assert fresh_state(client).robot_mode == pl.RobotMode.Idle


def test_a_late_client_ends_in_communication_constraints_violation(client):
    """The client stops answering for 0.3 s: more than box.bridge_cycles (100) missing commands."""
    def nap(tick: int) -> None:
        if tick == 200:
            time.sleep(0.3)

    run = quintic_motion(client, [0.2, 0, 0, 0, 0, 0, 0], 1.0, hook=nap)
    assert run.error is not None and "communication_constraints_violation" in run.error, run.error
    st = fresh_state(client)
    assert st.robot_mode == pl.RobotMode.Reflex
    assert st.control_command_success_rate < 0.5  # most of the last 100 cycles had no command
    client.robot.automatic_error_recovery()


# ---------------------------------------------------------------------------------------
# robustness: sessions and malformed input


def _raw_motion(raw: RawClient, ticks: int, delta: float = 0.1, duration_s: float = 0.5) -> np.ndarray:
    """Move J1 by ``delta`` rad along a quintic over ``duration_s`` (timed by the states'
    message ids, as libfranka does) for ``ticks`` commands, each answering the newest state;
    returns the last state's q."""
    cid = raw.request(fp.Command.MOVE, fp.MoveRequest(fp.MoveControllerMode.JOINT_IMPEDANCE,
                                                      fp.MoveMotionGeneratorMode.JOINT_POSITION))
    assert raw.response(cid).status == fp.MoveStatus.MOTION_STARTED
    raw.move_id = cid
    first, q0 = None, None
    for k in range(ticks):
        st = raw.state()
        waited = 0
        while st["motion_generator_mode"] != fp.StateMotionGeneratorMode.JOINT_POSITION:
            assert first is None and waited < 100, f"the motion ended: robot mode {st['robot_mode']}"
            st = raw.state()
            waited += 1
        if first is None:
            first, q0 = int(st["message_id"]), st["q"].astype(float)
        s = min((int(st["message_id"]) - first) * 1e-3 / duration_s, 1.0)
        q = q0.copy()
        q[0] += delta * s ** 3 * (10 - 15 * s + 6 * s * s)
        raw.command(int(st["message_id"]), q)
    return st["q"].astype(float)


def test_client_closing_mid_motion_brakes_the_arm(idle_server):
    raw = RawClient(idle_server.host)
    assert raw.connect().status == fp.ConnectStatus.SUCCESS
    _raw_motion(raw, 250)  # half way, at speed
    raw.close()
    st = idle_server.wait_for(lambda s: not s["moving"] and s["client"] is None)
    assert st["mode"] == "IDLE" and not st["errors"] and not st["moving"]
    assert "left during a motion: the arm braked to rest" in idle_server.stderr()


def test_udp_silence_mid_motion_is_a_communication_reflex(idle_server):
    raw = RawClient(idle_server.host)
    try:
        assert raw.connect().status == fp.ConnectStatus.SUCCESS
        _raw_motion(raw, 250)
        # no more commands; the TCP connection stays open and gets the final status
        final = raw.response(raw.move_id, timeout_s=3.0)
        assert final.status == fp.MoveStatus.REFLEX_ABORTED
        st = raw.fresh_state()
        assert st["robot_mode"] == 4 and st["motion_generator_mode"] == 0  # Reflex, no generator
        assert st["reflex_reason"][25] and st["errors"][25]  # communication_constraints_violation
        cid = raw.request(fp.Command.AUTOMATIC_ERROR_RECOVERY, fp.EmptyRequest())
        t0 = time.monotonic()
        assert raw.response(cid, 5.0).status == fp.AutomaticErrorRecoveryStatus.SUCCESS
        assert time.monotonic() - t0 > 0.3  # answered after the recovery motion (0.5 s) took its time
        assert raw.fresh_state()["robot_mode"] == 1
    finally:
        raw.close()


def test_malformed_tcp_input_is_survived(idle_server):
    host = idle_server.host
    cases = {
        "garbage": random.Random(1).randbytes(64),  # its size field: 3.7e9
        "huge size field": fp.pack_header(fp.Command.CONNECT, 0, 0xFFFFFFF0),
        "command before Connect": fp.pack_request(fp.Command.STOP_MOVE, 0, fp.EmptyRequest()),
        "bad Connect size": fp.pack_header(fp.Command.CONNECT, 0, 14) + b"\x0a\x00",
    }
    for what, data in cases.items():
        raw = RawClient(host)
        raw.tcp.sendall(data)
        assert raw.closed_by_server(), f"{what}: the server kept the connection"
        raw.close()
    raw = RawClient(host)  # a truncated header, then the client leaves
    raw.tcp.sendall(b"\x01\x00\x00")
    raw.close()
    # inside a session: unknown command ids are skipped, wrong-size requests rejected
    raw = RawClient(host)
    try:
        assert raw.connect().status == fp.ConnectStatus.SUCCESS
        raw.tcp.sendall(fp.pack_header(99, 50, 12) + fp.pack_header(77, 51, 20) + b"\x00" * 8)
        cid = raw.next_id
        raw.tcp.sendall(fp.pack_header(fp.Command.MOVE, cid, 12 + 10) + b"\x00" * 10)
        assert raw.response(cid).status == fp.MoveStatus.INVALID_ARGUMENT_REJECTED
        raw.next_id += 1
        raw.state()
        raw.udp.sendto(b"\x00" * 100, raw.server_udp)  # a truncated command datagram
        cid = raw.request(fp.Command.STOP_MOVE, fp.EmptyRequest())  # the framing is intact
        assert raw.response(cid).status == fp.StopMoveStatus.SUCCESS
        model = raw.response(raw.request(fp.Command.GET_ROBOT_MODEL, fp.EmptyRequest()))
        assert model.status == 0 and "<position_based_velocity_limits" in model.text
    finally:
        raw.close()
    # an old client: incompatible version, answered with ours, then closed
    raw = RawClient(host)
    reply = raw.connect(version=9)
    assert reply.status == fp.ConnectStatus.INCOMPATIBLE_LIBRARY_VERSION and reply.version == fp.VERSION
    assert raw.closed_by_server()
    raw.close()
    log = idle_server.stderr()
    for text in ("malformed message", "exceeds the 65536-byte limit", "before Connect", "truncated header",
                 "unknown command id 99", "unknown command id 77", "MOVE request: payload of 10 bytes",
                 "protocol version 9"):
        assert text in log, text
    # and the real client still works
    idle_server.wait_for(lambda s: s["client"] is None)
    c = Client(host)
    try:
        assert c.robot.read_once().robot_mode == pl.RobotMode.Idle
    finally:
        c.close()


def test_second_client_is_refused_and_the_first_keeps_working(client, idle_server):
    t0 = time.monotonic()
    with pytest.raises(Exception, match="Protocol error during connection attempt"):
        pl.Robot(idle_server.host, pl.RealtimeConfig.kIgnore)
    assert time.monotonic() - t0 < 5.0
    assert fresh_state(client).robot_mode == pl.RobotMode.Idle
    assert "refused" in idle_server.stderr()


def test_fault_side_channel_validates_its_input(idle_server):
    bad = idle_server.side({"kind": "reflex", "reflex": "cartesian_reflx", "motion": 3})
    assert not bad["ok"] and "did you mean 'cartesian_reflex'" in bad["error"]
    assert not idle_server.side({"kind": "reflex", "motion": "current"})["ok"]  # nothing is running
    assert not idle_server.side({"cmd": "explode"})["ok"]
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.settimeout(3.0)
        s.sendto(b"{not json", (idle_server.host, idle_server.fault_port))
        assert not json.loads(s.recv(65536))["ok"]
    assert idle_server.status()["mode"] == "IDLE"


def test_scenario_faults_apply(tmp_path):
    """The default scenario's [[faults]] entry (a cartesian_reflex in motion 2, 0.4 s in)."""
    scen = load_scenario(CONFIG)
    (fault,) = scen.faults
    srv = ServerProcess(tmp_path, (), ("--no-lab",)).start()
    c = None
    try:
        c = Client(srv.host)
        for k in range(fault.motion):
            assert quintic_motion(c, [0.05 * (-1) ** k, 0, 0, 0, 0, 0, 0], 0.3).error is None
        run = quintic_motion(c, [0.1, 0, 0, 0, 0, 0, 0], 1.0)
        assert run.error is not None and fault.reflex in run.error, run.error
        assert abs(run.box_time_s - fault.after_s) < 0.01
    finally:
        if c is not None:
            c.close()
        assert srv.stop() == 0, srv.stderr()


# ---------------------------------------------------------------------------------------
# process life


def test_command_line_errors_and_address_in_use(server, tmp_path):
    bad = subprocess.run([sys.executable, "-m", "sim.fci_server", "--config", str(CONFIG), "--set", "box.bogus=1"],
                         cwd=REPO, capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "box.bogus" in bad.stderr
    taken = subprocess.run([sys.executable, "-m", "sim.fci_server", "--config", str(CONFIG), "--no-lab",
                            "--host", server.host, "--fault-port", "-1"],
                           cwd=REPO, capture_output=True, text=True, timeout=60)
    assert taken.returncode == 3
    assert "Address already in use" in taken.stderr and "--host 127.0.0.2" in taken.stderr


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_mid_motion_shuts_down_cleanly(tmp_path, sig):
    srv = ServerProcess(tmp_path, ("faults=[]",), ("--no-lab",)).start()
    raw = RawClient(srv.host)
    try:
        assert raw.connect().status == fp.ConnectStatus.SUCCESS
        _raw_motion(raw, 200)
        rc = srv.stop(sig, timeout_s=10.0)
        assert rc == 0, srv.stderr()
        assert raw.response(raw.move_id).status == fp.MoveStatus.ABORTED  # told before the server left
    finally:
        raw.close()
        srv.stop(signal.SIGKILL)
    log = srv.stderr()
    assert f"{signal.Signals(sig).name}: shutting down" in log and "stopped (server shutting down)" in log
