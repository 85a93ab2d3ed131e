"""The FCI server: the emulated controller box behind the real Franka Control Interface
protocol (version 10), so the unmodified pylibfranka 0.21.x drives the simulated arm.

Run it as its own process (pylibfranka holds the Python GIL in its blocking calls, so a
server thread beside a client in one interpreter deadlocks)::

    python -m sim.fci_server --config configs/default.toml [--set key=value ...]
        [--host 127.0.0.1] [--port 1337] [--fault-port 1338]

and connect with ``pylibfranka.Robot("127.0.0.1", RealtimeConfig.kIgnore)``. libfranka
always connects to TCP port 1337; to run several servers on one machine give each its own
loopback address (``--host 127.0.0.2``: all of 127.0.0.0/8 is the loopback interface).

What it does. One single-threaded loop multiplexes the sockets (``select``) and runs the
box at 1 kHz: every tick advances the box (``sim.box.ControllerBox``) by one 1 ms cycle and
sends one RobotState datagram whose ``message_id`` is the box's cycle counter. During a
motion each tick feeds the box the client's command for the previous state (joint
positions; joint velocities are integrated over 1 ms from the last desired position).

Timing rules (checks are keyed to message ids, never to wall time):

* A tick is due 1 ms after the previous one. A tick that starts more than 0.25 ms late
  restarts the schedule from itself (no burst of catch-up ticks), so the emulator's own
  lateness never shortens the time a client has to answer and never causes a reflex; box
  time then simply falls behind wall time.
* A motion starts in the box at the client's first command (libfranka sends it only for
  the second state that shows the motion); the box waits up to ``box.bridge_cycles`` ticks
  for it. Fault times (``after_s``) count from that first command.
* The command for tick c+1 must answer state c: its ``message_id`` must equal the id of the
  latest state sent (or be at most ``max_command_lag`` ids older, and newer than the last
  command used). ASSUMPTION (``command_window_s``, default 0.9 ms): the client has at least
  that long after state c was sent; a tick whose command has not come yet waits for it up
  to then (the real box computes a cycle in microseconds, this one needs a few hundred of
  Python, which must not be charged to the client). A tick without such a command is
  *missing*: the box bridges missing cycles by constant-acceleration extrapolation and raises
  communication_constraints_violation after ``box.bridge_cycles`` consecutive ones (and, if
  ``box.min_success_rate`` > 0, when the success rate over the last 100 cycles falls below
  it). These are stated assumptions: the real box's thresholds are not documented.
* When the box's clock jumps (braking to rest after a reflex or a stop, automatic error
  recovery, the three hold cycles after motion_generation_finished) the server sends the
  new state at once and then pauses the stream for as long as the jump (resending the last
  state every 0.1 s so the client's 1 s receive timeout never fires), so box time keeps pace
  with wall time. The response of AutomaticErrorRecovery is sent when its motion has
  elapsed, as on the real box.

Sessions. One client at a time. A new connection holds nothing until its Connect request
has arrived: until then it is only read (every connection still in its handshake is served
by the loop beside the session, so one that stalls blocks nobody), and one that has not sent
a complete Connect within ``HANDSHAKE_TIMEOUT_S`` (2 s) is logged and closed. A client whose
Connect arrives while another one is served waits up to ``busy_grace_s`` for the first to
leave (this absorbs the race of a client reconnecting right after closing), then is refused:
its Connect is answered with status 2 (not in the protocol; libfranka reports "Protocol error
during connection attempt") and the connection is closed. A client that
vanishes mid-motion (TCP closed) makes the box brake to rest (Idle); one that stops sending
UDP commands ends in communication_constraints_violation (Reflex), exactly as the box rules
say. Malformed TCP data (bad header, huge size field, truncated message, commands before
Connect) is logged and ends that connection; unknown command ids are logged and skipped;
wrong-size requests of known commands are rejected with the command's rejection status.
Nothing a client sends crashes the server, and the next client is served.

Fault injection side channel: a UDP port on the loopback interface (``--fault-port``,
default 1338; 0 picks a free port, -1 disables it) takes one JSON object per datagram and
answers with one JSON object:

* a fault, with the keys of a ``[[faults]]`` entry (``drivers.config.FaultConfig``), e.g.
  ``{"kind": "reflex", "reflex": "cartesian_reflex", "motion": 2, "after_s": 0.1}``;
  ``"motion"`` may also be ``"next"`` (the next motion to start) or ``"current"`` (the
  running one). It goes to ``ControllerBox.inject``; the scenario's own ``[[faults]]`` apply too.
* ``{"cmd": "status"}``: the box's time, mode, errors, motion index and joint positions.

The answer is ``{"ok": true, ...}`` or ``{"ok": false, "error": "..."}``.

Logging goes to stderr, every line stamped with the box time. When the sockets are bound
the server prints ``fci_server: listening on HOST:PORT ...`` on stdout.

Frames on the wire: O is the robot base (link0; the lab's base pose is not applied), F the
flange (link8), NE the nominal end effector = the holder's ``sample_centre`` frame
(``drivers.robot_model.holder_frames``), EE = NE @ NE_T_EE (SetNEToEE), K = EE @ EE_T_K
(SetEEToK). m_ee is the holder mass (``holder.mass_kg``), centred in the POM cylinder.
The box models no dynamics: tau_J is the gravity torque of the model (pinocchio, on the
URDF served to the client plus the holder) plus the box's external torque estimate.
"""

from __future__ import annotations

import argparse
import dataclasses
import ipaddress
import json
import logging
import math
import os
import select
import signal
import socket
import sys
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from typing import Any, Callable, Optional, Sequence

import numpy as np

from drivers.base import CollisionBehavior, RobotMode
from drivers.config import ConfigError, EmulatorConfig, FaultConfig, Scenario, load_scenario, scenario_from_dict
from drivers.errors import CommandRejected, ErrorFlags
from drivers.robot_model import JOINT_ORIGINS, holder_frames, limits_for
from sim import fci_protocol as fp
from sim.box import DT, ControllerBox, MotionOutcome

LOG = logging.getLogger("sim.fci_server")

#: Defaults of the command line (and of the config keys the server would need).
_EM = EmulatorConfig()  # the defaults live in the config schema (the [emulator] section)
DEFAULT_HOST = _EM.host
DEFAULT_PORT = _EM.port
DEFAULT_FAULT_PORT = _EM.fault_port
DEFAULT_MAX_COMMAND_LAG = _EM.max_command_lag
DEFAULT_COMMAND_WINDOW_S = _EM.command_window_s
DEFAULT_BUSY_GRACE_S = _EM.busy_grace_s
#: A new connection must complete its Connect request (header and payload) within this, s,
#: or it is logged and closed. libfranka sends Connect right after the TCP connect, so a real
#: client needs well under a millisecond (tens of ms when this machine is loaded); 2 s is a
#: wide margin above that. A connection in its handshake blocks no other client, so the
#: timeout only bounds how long a stalled one keeps its socket.
HANDSHAKE_TIMEOUT_S = 2.0
#: At most this many connections may be in their handshake at once; a new one beyond it
#: closes the oldest (a flood of idle connections cannot exhaust the server's sockets, and
#: their descriptors stay below select()'s limit of 1024).
MAX_HANDSHAKES = 256
#: Backlog of the listening socket (the kernel caps it at net.core.somaxconn, 4096 by
#: default): a burst of connects while this process waits for a core must not overflow it,
#: or the client's SYN is dropped and retried only 1 s later.
LISTEN_BACKLOG = socket.SOMAXCONN
#: At most this many connections are accepted per pass of the loop (the rest at the next).
ACCEPT_BATCH = 64
#: A tick that starts later than this after its due time restarts the 1 ms schedule from
#: itself (s); smaller lateness (the loop's wake-up jitter) is absorbed by the next tick.
LATE_RESTART_S = 0.25e-3
#: During a pause of the stream the last state is resent this often, s.
KEEPALIVE_S = 0.1
#: Connect status sent to a refused second client (not a protocol value; libfranka
#: raises "Protocol error during connection attempt").
CONNECT_STATUS_BUSY = 2

#: Standard gravity, m/s^2 (the state's O_ddP_O at rest; pinocchio's default too).
GRAVITY_M_S2 = 9.81

#: Exit codes of main().
EXIT_OK, EXIT_CONFIG, EXIT_BIND = 0, 2, 3


# ---------------------------------------------------------------------------------------
# the robot description served by GetRobotModel


def _stock_inertials() -> dict[int, tuple[float, tuple[float, ...], tuple[float, ...]]]:
    """Mass (kg), centre of mass (m, link frame) and inertia (ixx iyy izz ixy ixz iyz, kg m^2)
    of link0..link7 from pybullet_data's Panda URDF, the arm the simulated lab uses. Links
    without data get 0.1 kg and 1e-3 kg m^2 (a placeholder, as in kinematic_urdf)."""
    out: dict[int, tuple[float, tuple[float, ...], tuple[float, ...]]] = {}
    try:
        import pybullet_data

        root = ET.parse(os.path.join(pybullet_data.getDataPath(), "franka_panda", "panda.urdf")).getroot()
        for link in root.iter("link"):
            name = link.get("name", "")
            inertial = link.find("inertial")
            if not name.startswith("panda_link") or inertial is None:
                continue
            k = int(name[len("panda_link"):])
            if not 0 <= k <= 7:
                continue
            mass = float(inertial.find("mass").get("value"))
            org = inertial.find("origin")
            xyz = tuple(float(v) for v in (org.get("xyz", "0 0 0") if org is not None else "0 0 0").split())
            ine = inertial.find("inertia")
            vals = tuple(float(ine.get(a, "0")) for a in ("ixx", "iyy", "izz", "ixy", "ixz", "iyz"))
            out[k] = (mass, xyz, vals)
    except (ImportError, OSError, ET.ParseError, AttributeError, ValueError, TypeError):
        pass
    for k in range(8):
        out.setdefault(k, (0.1, (0.0, 0.0, 0.0), (1e-3, 1e-3, 1e-3, 0.0, 0.0, 0.0)))
    return out


def franka_urdf(scenario: Scenario) -> str:
    """The URDF text the server sends in GetRobotModel, in the shape libfranka needs.

    libfranka 0.21 (Robot constructor and ``load_model``) requires: a ``<robot>`` whose name
    does not start with "tmr" (that marks a mobile robot); links named ``link0`` ..
    ``link8`` (its model looks the flange up as "link8" and does not check the lookup);
    revolute joints whose names contain ``joint1`` .. ``joint7``, each with ``<limit lower
    upper velocity effort>`` and Franka's ``<position_based_velocity_limits velocity_offset
    deceleration_limit>`` (the constructor raises "Missing <position_based_velocity_limits>"
    otherwise). The arm is ours: ``JOINT_ORIGINS``; ``<limit>`` = the official limits of
    ``limits_for(scenario.robot.model)`` (rad, rad/s, Nm). ASSUMPTION: the position based
    velocity limit has velocity_offset 0 and deceleration_limit = the joint's acceleration
    limit (rad/s^2), i.e. the joint may move only as fast as it can still stop before its
    position limit. Inertials are pybullet_data's Panda values (the simulated lab's arm);
    link8 carries none (libfranka adds m_ee + m_load of the state there). Fixed child links
    ``holder_cylinder`` and ``sample_centre`` of link8 mark the holder frames. Lengths in m,
    angles in rad.
    """
    lim = limits_for(scenario.robot.model)
    inertials = _stock_inertials()
    frames = holder_frames(scenario.holder, scenario.sample)

    def num(v: float) -> str:
        return repr(float(v)) if v != 0.0 else "0"

    def vec(vs: Sequence[float]) -> str:
        return " ".join(num(v) for v in vs)

    def link(k: int) -> str:
        if k == 8:
            return '  <link name="link8"/>'
        mass, com, (ixx, iyy, izz, ixy, ixz, iyz) = inertials[k]
        return (f'  <link name="link{k}">\n'
                f'    <inertial><origin xyz="{vec(com)}" rpy="0 0 0"/><mass value="{num(mass)}"/>'
                f'<inertia ixx="{num(ixx)}" ixy="{num(ixy)}" ixz="{num(ixz)}" iyy="{num(iyy)}" '
                f'iyz="{num(iyz)}" izz="{num(izz)}"/></inertial>\n'
                '  </link>')

    out = ['<?xml version="1.0"?>', f'<robot name="panda_ct_{scenario.robot.model}">']
    out += [link(k) for k in range(9)]
    for k in range(7):
        xyz, rpy = JOINT_ORIGINS[k]
        out.append(
            f'  <joint name="joint{k + 1}" type="revolute">\n'
            f'    <parent link="link{k}"/><child link="link{k + 1}"/>\n'
            f'    <origin xyz="{vec(xyz)}" rpy="{vec(rpy)}"/><axis xyz="0 0 1"/>\n'
            f'    <limit lower="{num(lim.q_min[k])}" upper="{num(lim.q_max[k])}" '
            f'velocity="{num(lim.dq_max[k])}" effort="{num(lim.tau_max[k])}"/>\n'
            f'    <position_based_velocity_limits velocity_offset="0" '
            f'deceleration_limit="{num(lim.ddq_max[k])}"/>\n'
            '  </joint>')
    xyz, rpy = JOINT_ORIGINS[7]
    out.append('  <joint name="joint8" type="fixed">\n'
               '    <parent link="link7"/><child link="link8"/>\n'
               f'    <origin xyz="{vec(xyz)}" rpy="{vec(rpy)}"/>\n  </joint>')
    for name, key in (("holder_cylinder", "cylinder"), ("sample_centre", "sample_centre")):
        t = frames[key]
        out.append(f'  <link name="{name}"/>')
        out.append(f'  <joint name="{name}_fixed" type="fixed">\n'
                   f'    <parent link="link8"/><child link="{name}"/>\n'
                   f'    <origin xyz="{vec(t[:3, 3])}" rpy="{vec(_rpy(t[:3, :3]))}"/>\n  </joint>')
    out.append("</robot>")
    return "\n".join(out) + "\n"


def _rpy(r: np.ndarray) -> tuple[float, float, float]:
    """URDF roll, pitch, yaw of a rotation matrix (R = Rz(yaw) Ry(pitch) Rx(roll))."""
    if abs(r[2, 0]) < 1.0 - 1e-12:
        return (math.atan2(r[2, 1], r[2, 2]), math.asin(-r[2, 0]), math.atan2(r[1, 0], r[0, 0]))
    if r[2, 0] < 0.0:
        return (math.atan2(r[0, 1], r[1, 1]), math.pi / 2, 0.0)
    return (math.atan2(-r[0, 1], r[1, 1]), -math.pi / 2, 0.0)


@dataclass(frozen=True)
class EndEffector:
    """The holder as the box's end effector: F_T_NE (4x4, flange to the sample centre, m),
    mass m_ee (kg), centre of mass F_x_Cee (m, flange frame), inertia I_ee about it (3x3,
    kg m^2, flange axes): the POM cylinder as a hollow cylinder carrying all the mass."""

    F_T_NE: np.ndarray
    m_ee: float
    F_x_Cee: np.ndarray
    I_ee: np.ndarray

    @classmethod
    def of(cls, scenario: Scenario) -> "EndEffector":
        h = scenario.holder
        fr = holder_frames(h, scenario.sample)
        cyl = fr["cylinder"]
        com = (cyl @ np.array([0.0, 0.0, h.cylinder_height_m / 2, 1.0]))[:3]
        m = h.mass_kg
        ro, ri = h.cylinder_outer_diameter_m / 2, h.cylinder_inner_diameter_m / 2
        izz = 0.5 * m * (ro * ro + ri * ri)
        ixx = m / 12.0 * (3 * (ro * ro + ri * ri) + h.cylinder_height_m ** 2)
        r = cyl[:3, :3]
        inertia = r @ np.diag([ixx, ixx, izz]) @ r.T
        return cls(fr["sample_centre"].copy(), float(m), com, inertia)


# ---------------------------------------------------------------------------------------
# the state datagram


class _Kinematics:
    """Pinocchio model of the served URDF (plus the holder's inertia) for the state's
    Cartesian fields and the gravity torque. Frames: O = link0 (base)."""

    def __init__(self, urdf: str, ee: EndEffector):
        import pinocchio as pin

        self.pin = pin
        model = pin.buildModelFromXML(urdf)
        f8 = model.getFrameId("link8")
        if f8 >= model.nframes:
            raise RuntimeError("served URDF has no link8")  # a bug in franka_urdf
        parent = int(model.frames[f8].parentJoint)
        place8 = pin.SE3(model.frames[f8].placement)  # a copy: addFrame reallocates model.frames
        holder = pin.Inertia(ee.m_ee, ee.F_x_Cee, ee.I_ee)
        model.inertias[parent] = model.inertias[parent] + place8.act(holder)
        self.f8 = f8
        self.ee = model.addFrame(pin.Frame("fci_ee", parent, f8, place8, pin.FrameType.OP_FRAME))
        self.k = model.addFrame(pin.Frame("fci_k", parent, f8, place8, pin.FrameType.OP_FRAME))
        self.model = model
        self.data = model.createData()
        self.place8 = place8

    def set_frames(self, F_T_EE: np.ndarray, EE_T_K: np.ndarray) -> None:
        """Place the EE and K frames (4x4 transforms from the flange and from EE, m)."""
        pin = self.pin
        self.model.frames[self.ee].placement = self.place8 * pin.SE3(F_T_EE)
        self.model.frames[self.k].placement = self.place8 * pin.SE3(F_T_EE @ EE_T_K)

    def poses(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(O_T_EE, O_T_K), 4x4, at joint positions q (rad)."""
        pin = self.pin
        pin.framesForwardKinematics(self.model, self.data, q)
        return self.data.oMf[self.ee].homogeneous.copy(), self.data.oMf[self.k].homogeneous.copy()

    def jacobians(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(J_EE, J_K): 6x7 Jacobians of the EE and K frames in base-aligned axes (linear
        m/rad first, then angular)."""
        pin = self.pin
        pin.computeJointJacobians(self.model, self.data, q)
        pin.updateFramePlacements(self.model, self.data)
        rf = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        return (pin.getFrameJacobian(self.model, self.data, self.ee, rf).copy(),
                pin.getFrameJacobian(self.model, self.data, self.k, rf).copy())

    def gravity(self, q: np.ndarray) -> np.ndarray:
        """Gravity torque (Nm) of arm and holder at q (rad), gravity -9.81 m/s^2 along O's z."""
        return np.array(self.pin.computeGeneralizedGravity(self.model, self.data, q))


@dataclass
class _Settings:
    """Values the client set (stored; the box itself uses only the collision behaviour)."""

    K_theta: tuple[float, ...] = (3000.0, 3000.0, 3000.0, 2500.0, 2500.0, 2000.0, 2000.0)  # Nm/rad
    K_x: tuple[float, ...] = (3000.0, 3000.0, 3000.0, 300.0, 300.0, 300.0)  # N/m, Nm/rad
    guiding_mode: tuple[bool, ...] = (True,) * 6
    guiding_nullspace: bool = True
    NE_T_EE: np.ndarray = field(default_factory=lambda: np.eye(4))
    EE_T_K: np.ndarray = field(default_factory=lambda: np.eye(4))
    m_load: float = 0.0  # kg
    F_x_Cload: np.ndarray = field(default_factory=lambda: np.zeros(3))  # m, flange frame
    I_load: np.ndarray = field(default_factory=lambda: np.zeros((3, 3)))  # kg m^2
    version: int = 0


def _is_transform(t: np.ndarray) -> bool:
    """A finite 4x4 with an orthonormal right-handed rotation and last row (0, 0, 0, 1)."""
    if not np.all(np.isfinite(t)) or not np.allclose(t[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        return False
    r = t[:3, :3]
    return bool(np.allclose(r.T @ r, np.eye(3), atol=1e-4) and np.linalg.det(r) > 0.0)


# ---------------------------------------------------------------------------------------
# sessions and motions


@dataclass
class _Session:
    sock: socket.socket
    peer: tuple[str, int]
    opened: float  # time.monotonic() of accept
    framer: fp.TcpFramer = field(default_factory=fp.TcpFramer)
    inbox: list = field(default_factory=list)  # (Header, payload) received before it was served, Connect first
    waiting_since: float = 0.0  # time.monotonic() when its Connect arrived
    queued: bool = False  # its Connect arrived while another client was served
    udp_addr: Optional[tuple[str, int]] = None  # where states go, after Connect
    serial: int = 0

    @property
    def name(self) -> str:
        return f"client #{self.serial} ({self.peer[0]}:{self.peer[1]})"


@dataclass
class _Motion:
    command_id: int  # the Move request's id, for its final response
    generator: fp.MoveMotionGeneratorMode
    # "pending": MotionStarted sent, the state still shows the old modes (until the next tick);
    # "waiting": the state shows the motion, the box waits for the client's first command;
    # "running": the box is in Move and takes one command per tick
    phase: str = "pending"
    wait_ticks: int = 0
    ticks: int = 0
    missing: int = 0
    max_missing_run: int = 0
    run: int = 0
    answer_delays: list = field(default_factory=list)  # s from sending a state to its command's arrival


_OUTCOME_STATUS = {
    "finished": fp.MoveStatus.SUCCESS,
    "aborted": fp.MoveStatus.REFLEX_ABORTED,
    "user_stopped": fp.MoveStatus.EMERGENCY_ABORTED,
    "stopped": fp.MoveStatus.PREEMPTED,
}


# ---------------------------------------------------------------------------------------
# the server


class FciServer:
    """The emulated controller box served over FCI (TCP + UDP) on ``host``.

    Args:
        scenario: the run's scenario (the box's limits, checks, faults, seed).
        host: address to bind, default 127.0.0.1 (keep it on loopback: there is no
            authentication).
        port: TCP command port (libfranka always uses 1337).
        fault_port: UDP fault-injection port on the loopback interface; 0 picks a free one,
            -1 disables the side channel.
        max_command_lag: a command answering a state at most this many ids older than the
            latest still counts (default 0: only an answer to the latest state counts).
        command_window_s: a client always has at least this long after a state was sent to
            answer it (s): a tick whose command has not arrived yet waits for it up to then.
            The real box needs microseconds per cycle and gives its client nearly the whole
            millisecond; this box needs a few hundred microseconds of Python, and the window
            keeps that from being charged to the client.
        busy_grace_s: how long a second client waits for the first to leave before it is
            refused, s.
        handshake_timeout_s: a new connection must send a complete Connect within this, s, or
            it is closed.
        lab: build the pybullet lab (contact reflexes, obstacle faults), as the in-process
            sim driver does; False runs the box without contacts.

    Use ``open()`` (binds; raises OSError), then ``serve()`` (returns after ``request_stop()``,
    e.g. from a signal handler), then ``close()``.
    """

    def __init__(self, scenario: Scenario, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT,
                 fault_port: int = DEFAULT_FAULT_PORT, max_command_lag: int = DEFAULT_MAX_COMMAND_LAG,
                 command_window_s: float = DEFAULT_COMMAND_WINDOW_S, busy_grace_s: float = DEFAULT_BUSY_GRACE_S,
                 handshake_timeout_s: float = HANDSHAKE_TIMEOUT_S, lab: bool = True):
        if not 0 <= port <= 65535:
            raise ValueError(f"port = {port}: must be in 0..65535")
        if not -1 <= fault_port <= 65535:
            raise ValueError(f"fault_port = {fault_port}: must be -1 (off) or in 0..65535")
        if max_command_lag < 0:
            raise ValueError(f"max_command_lag = {max_command_lag}: must be >= 0")
        if not 0.0 <= command_window_s <= 0.01:
            raise ValueError(f"command_window_s = {command_window_s}: must be in [0, 0.01] s")
        self.scenario = scenario
        self.host, self.port, self.fault_port = host, port, fault_port
        self.max_command_lag = int(max_command_lag)
        self.command_window_s = float(command_window_s)
        self.busy_grace_s, self.handshake_timeout_s = float(busy_grace_s), float(handshake_timeout_s)
        self._lab = None
        if lab:
            from sim.lab import Lab

            self._lab = Lab(scenario)
        self.box = ControllerBox(scenario, self._lab)
        if self._lab is not None:
            self._lab.set_joint_positions(self.box.q)
        self.urdf = franka_urdf(scenario)
        self.ee = EndEffector.of(scenario)
        self.kin = _Kinematics(self.urdf, self.ee)
        self.settings = _Settings()
        self.kin.set_frames(self.ee.F_T_NE @ self.settings.NE_T_EE, self.settings.EE_T_K)
        scenario_from_dict({})  # warm the config machinery: the first validation is slow

        self._listen: Optional[socket.socket] = None
        self._udp: Optional[socket.socket] = None
        self._fault: Optional[socket.socket] = None
        self.session: Optional[_Session] = None
        self._handshaking: dict[socket.socket, _Session] = {}  # accepted, no complete Connect yet (oldest first)
        self._waiting: list[_Session] = []  # sent Connect, wait for control (oldest first)
        self._serial = 0
        self.motion: Optional[_Motion] = None
        self._latest_cmd: Optional[fp.RobotCommand] = None
        self._last_used_cmd_id = -1
        self._last_state_id = -1
        self._last_state_bytes: Optional[bytes] = None
        self._last_state_sent = 0.0  # time.monotonic() of the last datagram (state or keepalive)
        self._state_time = 0.0  # time.monotonic() when the state _last_state_id was sent
        self._deferred: list[tuple[int, bytes]] = []  # (box cycle, TCP bytes) sent when that cycle is due
        self._anchor = 0.0
        self._stop = False
        self._events_seen = 0
        self._udp_problems = 0
        self._rec = fp.new_robot_state()
        self._kin_key: Optional[tuple] = None
        self._kin_vals: dict[str, np.ndarray] = {}
        self._flags_cache: dict[tuple[bool, ...], np.ndarray] = {}
        # tick timing and missing commands for status(), kept by _count_tick
        self._timing = {scope: {"ticks": 0, "late_ticks": 0, "max_late_s": 0.0, "overdue_ticks": 0,
                                "max_sent_late_s": 0.0} for scope in ("all", "motion")}
        self._timed_motion: Optional[_Motion] = None  # the latest motion that ran
        self._timed_motion_ticks = 0  # its ticks when last counted
        self._missing_before = {"motions": 0, "ticks": 0, "missing": 0, "longest_run": 0}  # of earlier motions
        self._fill_static()

    # ------------------------------------------------------------------ logging
    def _log(self, level: int, msg: str) -> None:
        LOG.log(level, "[box t=%10.3f s] %s", self.box.time_s, msg)

    def info(self, msg: str) -> None:
        self._log(logging.INFO, msg)

    def warn(self, msg: str) -> None:
        self._log(logging.WARNING, msg)

    def _relay_box_events(self) -> None:
        ev = self.box.events
        while self._events_seen < len(ev):
            LOG.info("box %s", ev[self._events_seen])
            self._events_seen += 1

    # ------------------------------------------------------------------ sockets
    def open(self) -> None:
        """Bind the TCP command port, the UDP state socket and the fault port.

        Raises:
            OSError: a port is taken or the address is not local; the message says which.
        """
        try:
            ls = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            ls.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                ls.bind((self.host, self.port))
            except OSError as exc:
                ls.close()
                raise OSError(exc.errno, f"cannot listen on TCP {self.host}:{self.port}: {exc.strerror}"
                              + (" (another FCI server or robot emulator is running there; libfranka always "
                                 "uses port 1337, so give this server its own loopback address, e.g. "
                                 "--host 127.0.0.2)" if exc.errno == 98 else "")) from None
            ls.listen(LISTEN_BACKLOG)
            ls.setblocking(False)
            self._listen = ls
            self.port = ls.getsockname()[1]
            us = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            us.bind((self.host, 0))
            us.setblocking(False)
            self._udp = us
            if self.fault_port >= 0:
                fhost = self.host if _is_loopback(self.host) else "127.0.0.1"
                fs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                try:
                    fs.bind((fhost, self.fault_port))
                except OSError as exc:
                    fs.close()
                    raise OSError(exc.errno, f"cannot bind the fault port UDP {fhost}:{self.fault_port}: "
                                  f"{exc.strerror} (choose another with --fault-port, 0 for any free one, "
                                  "-1 to disable)") from None
                fs.setblocking(False)
                self._fault = fs
                self.fault_port = fs.getsockname()[1]
        except OSError:
            self.close()
            raise

    @property
    def fault_address(self) -> Optional[tuple[str, int]]:
        """(host, port) of the fault side channel, or None when it is off."""
        return self._fault.getsockname() if self._fault is not None else None

    def ready_line(self) -> str:
        """The line printed when the server is ready."""
        fault = (f"fault injection on udp {self.fault_address[0]}:{self.fault_address[1]}"
                 if self.fault_address else "fault injection off")
        return (f"fci_server: listening on {self.host}:{self.port} (FCI protocol version {fp.VERSION}, "
                f"state udp {self._udp.getsockname()[0]}:{self._udp.getsockname()[1]}, {fault})")

    def request_stop(self) -> None:
        """Make ``serve()`` return after the current iteration (signal-handler safe)."""
        self._stop = True

    def close(self) -> None:
        """Brake a running motion, close every socket and the lab. Idempotent."""
        if self.motion is not None:
            out = (self.box.stop_motion("server shutting down") if self.motion.phase == "running"
                   else MotionOutcome("stopped", 0))
            self._send_move_final(out, fp.MoveStatus.ABORTED)
        self.motion = None
        for s in [self.session] + self._waiting + list(self._handshaking.values()):
            if s is not None:
                _close_quietly(s.sock)
        self.session, self._waiting, self._handshaking = None, [], {}
        for sock in (self._listen, self._udp, self._fault):
            if sock is not None:
                _close_quietly(sock)
        self._listen = self._udp = self._fault = None
        self._relay_box_events()
        if self._lab is not None:
            self._lab.close()
            self._lab = None

    # ------------------------------------------------------------------ main loop
    def serve(self, should_stop: Optional[Callable[[], bool]] = None) -> None:
        """Run until ``request_stop()`` (or ``should_stop()`` returns True)."""
        if self._listen is None:
            raise RuntimeError("call open() before serve()")
        self._anchor = time.monotonic() - self.box.cycle * DT
        while not self._stop and not (should_stop is not None and should_stop()):
            # the sockets are served between every two ticks, also when ticks are overdue
            due = self._anchor + (self.box.cycle + 1) * DT
            timeout = min(max(due - time.monotonic(), 0.0), 0.05)
            rlist = [s.sock for s in ([self.session] if self.session else [])] + list(self._handshaking)
            rlist += [sock for sock in (self._udp, self._fault, self._listen) if sock is not None]
            try:
                readable, _, _ = select.select(rlist, [], [], timeout)
            except InterruptedError:
                readable = []
            for sock in readable:
                try:
                    self._dispatch(sock)
                except Exception as exc:  # noqa: BLE001 - the server must outlive any client
                    LOG.exception("[box t=%10.3f s] internal error handling a socket: %s", self.box.time_s, exc)
                    if self.session is not None and sock is self.session.sock:
                        self._end_session(f"internal error: {exc}")
                    elif sock in self._handshaking:
                        self._drop_handshake(self._handshaking[sock], f"internal error: {exc}")
            self._housekeeping()
            now = time.monotonic()
            due = self._anchor + (self.box.cycle + 1) * DT  # a handler may have moved the box's clock
            if now >= due:
                late = now - due
                if late > LATE_RESTART_S:  # this tick starts the schedule anew: no burst of catch-up ticks
                    self._anchor += late
                try:
                    self._tick()
                except Exception as exc:  # noqa: BLE001 - a box bug must not take the server down
                    self._tick_failed(exc)
                self._count_tick(due, now)

    def _dispatch(self, sock: socket.socket) -> None:
        if self.session is not None and sock is self.session.sock:
            self._read_session()
        elif sock is self._udp:
            self._read_udp()
        elif sock is self._fault:
            self._read_fault()
        elif sock is self._listen:
            self._accept()
        elif sock in self._handshaking:
            self._read_handshake(self._handshaking[sock])

    def _housekeeping(self) -> None:
        now = time.monotonic()
        for h in list(self._handshaking.values()):
            if now - h.opened > self.handshake_timeout_s:
                self.warn(f"{h.name} sent no complete Connect within {self.handshake_timeout_s:g} s "
                          f"(received {h.framer.describe_pending()}); closing the connection")
                self._drop_handshake(h, "handshake timeout")
        if self.session is None:
            self._promote_waiting()
        now = time.monotonic()
        for w in list(self._waiting):
            if now - w.waiting_since > self.busy_grace_s:
                self._waiting.remove(w)
                self._refuse(w)
        while self._deferred and self._anchor + self._deferred[0][0] * DT <= now:
            _, data = self._deferred.pop(0)
            self._send_tcp(data)
        if self._last_state_bytes is not None and now - self._last_state_sent > KEEPALIVE_S:
            self._send_udp(self._last_state_bytes)

    # ------------------------------------------------------------------ the 1 kHz tick
    def _tick(self) -> None:
        """Advance the box one cycle (feeding it the client's command during a motion) and
        send the state."""
        m = self.motion
        cmd = self._await_command() if m is not None and m.phase != "pending" else None
        if m is not None and m.phase == "running":
            self._motion_tick(m, cmd)
        elif m is not None and m.phase == "waiting":
            if cmd is not None:
                if self._start_motion(m):
                    self._motion_tick(m, cmd)
            else:
                self.box.idle(DT)
                m.wait_ticks += 1
                if m.wait_ticks > self.box.cfg.bridge_cycles:
                    self.warn(f"no command {m.wait_ticks} ticks after the motion showed: the box starts it "
                              "without one (missing commands from here on)")
                    self._start_motion(m)
        else:
            self.box.idle(DT)
            if m is not None:  # pending: from this state on the client sees the motion
                m.phase = "waiting"
                self._latest_cmd = None
        self._relay_box_events()
        self._send_state()

    def _tick_failed(self, exc: Exception) -> None:
        """An exception inside a tick (a bug): log it, end a motion safely, keep serving."""
        LOG.exception("[box t=%10.3f s] internal error in a tick: %s", self.box.time_s, exc)
        m = self.motion
        if m is not None:
            if m.phase == "running" and self.box.mode == RobotMode.MOVE:
                try:
                    self.box.stop_motion("internal error")
                except Exception:  # noqa: BLE001
                    LOG.exception("[box t=%10.3f s] braking failed too", self.box.time_s)
            self.motion = None
            self._send_tcp(fp.pack_response(fp.Command.MOVE, m.command_id, fp.MoveStatus.ABORTED))
        if self.box.cycle == self._last_state_id:
            try:
                self.box.idle(DT)  # keep the clock moving, so the stream goes on
            except Exception:  # noqa: BLE001
                pass
        try:
            self._send_state_if_new()
        except Exception:  # noqa: BLE001
            LOG.exception("[box t=%10.3f s] cannot build the state", self.box.time_s)

    def _await_command(self) -> Optional[fp.RobotCommand]:
        """The command answering the latest state, waiting for it until ``command_window_s``
        after that state was sent; None if it has not come by then."""
        while True:
            if self._udp is not None:
                self._read_udp()  # also a command that came while this (late) tick was waiting
            cmd = self._take_fresh_command()
            left = self._state_time + self.command_window_s - time.monotonic()
            if cmd is not None or left <= 0 or self._udp is None:
                return cmd
            try:
                select.select([self._udp], [], [], left)
            except InterruptedError:
                pass

    def _start_motion(self, m: _Motion) -> bool:
        """Put the box in Move (at the client's first command); False if it refuses."""
        try:
            self.box.start_motion()
        except CommandRejected as exc:
            self.warn(f"motion could not start after MotionStarted: {exc}")
            self.motion = None
            self._send_tcp(fp.pack_response(fp.Command.MOVE, m.command_id, fp.MoveStatus.ABORTED))
            return False
        m.phase = "running"
        return True

    def _take_fresh_command(self) -> Optional[fp.RobotCommand]:
        c = self._latest_cmd
        if c is None:
            return None
        if self._last_state_id - self.max_command_lag <= c.message_id <= self._last_state_id \
                and c.message_id > self._last_used_cmd_id:
            self._last_used_cmd_id = c.message_id
            return c
        return None

    def _motion_tick(self, m: _Motion, cmd: Optional[fp.RobotCommand]) -> None:
        box = self.box
        if cmd is not None:
            values = cmd.q_c if m.generator == fp.MoveMotionGeneratorMode.JOINT_POSITION else cmd.dq_c
            if not np.all(np.isfinite(values)):
                self.warn(f"non-finite command for state {cmd.message_id} counted as missing: {values.tolist()}")
                cmd = None
        missing = cmd is None
        if missing:
            if LOG.isEnabledFor(logging.DEBUG):
                lc = self._latest_cmd
                self._log(logging.DEBUG, f"cycle {box.cycle + 1}: no command for state {self._last_state_id} "
                                         f"(latest command answers state {lc.message_id if lc else None})")
            row = box.q_c.copy()  # ignored: the box extrapolates a missing cycle
            m.missing += 1
            m.run += 1
            m.max_missing_run = max(m.max_missing_run, m.run)
        else:
            m.run = 0
            row = (cmd.q_c.copy() if m.generator == fp.MoveMotionGeneratorMode.JOINT_POSITION
                   else box.q_c + cmd.dq_c * DT)
        m.ticks += 1
        finished = (not missing) and cmd.motion_generation_finished
        out = box.stream(row[None, :], missing=np.array([missing]), finished=finished)
        if out.status == "running":
            return
        self._end_motion(out)

    def _end_motion(self, out: MotionOutcome) -> None:
        m = self.motion
        assert m is not None
        status = _OUTCOME_STATUS.get(out.status, fp.MoveStatus.ABORTED)
        d = np.array(m.answer_delays) * 1e3
        answers = (f"; client answered in median {np.median(d):.2f} ms, p99 {np.percentile(d, 99):.2f} ms, "
                   f"max {d.max():.2f} ms" if len(d) else "")
        self.info(f"motion {self.box.motion_index} ended {out.status} -> Move status {status.name}: "
                  f"{m.ticks} ticks, {m.missing} missing commands (longest run {m.max_missing_run}){answers}"
                  + (f"; {out.detail}" if out.detail else ""))
        self._send_move_final(out, status)
        if self._lab is not None:
            self._lab.set_joint_positions(self.box.q)

    def _send_move_final(self, out: MotionOutcome, status: fp.MoveStatus) -> None:
        m = self.motion
        self.motion = None
        if m is not None:
            self._send_tcp(fp.pack_response(fp.Command.MOVE, m.command_id, status))

    # ------------------------------------------------------------------ the state datagram
    def _fill_static(self) -> None:
        """Fields that change only with the client's settings."""
        r, st, ee = self._rec, self.settings, self.ee
        F_T_EE = ee.F_T_NE @ st.NE_T_EE
        r["F_T_NE"] = fp.column_major(ee.F_T_NE)
        r["NE_T_EE"] = fp.column_major(st.NE_T_EE)
        r["F_T_EE"] = fp.column_major(F_T_EE)
        r["EE_T_K"] = fp.column_major(st.EE_T_K)
        r["m_ee"], r["F_x_Cee"], r["I_ee"] = ee.m_ee, ee.F_x_Cee, ee.I_ee.T.reshape(9)
        r["m_load"], r["F_x_Cload"], r["I_load"] = st.m_load, st.F_x_Cload, st.I_load.T.reshape(9)
        r["accelerometer_top"] = r["accelerometer_bottom"] = 0.0
        # the base's acceleration w.r.t. gravity: libfranka's Model.gravity(state) uses it as the
        # gravity vector, so a resting base reports -9.81 m/s^2 along O's z
        r["O_ddP_O"] = (0.0, 0.0, -GRAVITY_M_S2)
        self.kin.set_frames(F_T_EE, st.EE_T_K)
        self._kin_key = None

    def _flags(self, flags: ErrorFlags) -> np.ndarray:
        """The 41 bools of ``flags`` as an array (cached: the same few sets recur every tick)."""
        arr = self._flags_cache.get(flags.bits)
        if arr is None:
            if len(self._flags_cache) > 64:
                self._flags_cache.clear()
            arr = np.array(flags.bits, dtype=bool)
            self._flags_cache[flags.bits] = arr
        return arr

    def _kinematic_fields(self, q: np.ndarray, q_d: np.ndarray, dq: np.ndarray, tau: np.ndarray) -> dict:
        key = (q.tobytes(), q_d.tobytes(), dq.tobytes(), tau.tobytes(), self.settings.version)
        if key == self._kin_key:
            return self._kin_vals
        kin = self.kin
        o_t_ee_d, _ = kin.poses(q_d)
        o_t_ee, o_t_k = kin.poses(q)
        j_ee, j_k = kin.jacobians(q)
        g = kin.gravity(q)
        if np.any(tau):
            wrench, *_ = np.linalg.lstsq(j_k.T, tau, rcond=1e-6)  # O_F_ext_hat_K, at K in base axes
        else:
            wrench = np.zeros(6)
        rk = o_t_k[:3, :3]
        k_wrench = np.concatenate([rk.T @ wrench[:3], rk.T @ wrench[3:]])
        self._kin_vals = {"O_T_EE": fp.column_major(o_t_ee), "O_T_EE_d": fp.column_major(o_t_ee_d),
                          "O_dP_EE_d": j_ee @ dq, "g": g, "O_F": wrench, "K_F": k_wrench}
        self._kin_key = key
        return self._kin_vals

    def _build_state(self) -> bytes:
        box = self.box
        st = box.state()
        r = self._rec
        q, q_d, dq, tau = st.q, st.q_d, st.dq, st.tau_ext
        kv = self._kinematic_fields(q, q_d, dq, tau)
        r["message_id"] = box.cycle
        r["O_T_EE"] = kv["O_T_EE"]
        r["O_T_EE_d"] = r["O_T_EE_c"] = kv["O_T_EE_d"]
        r["elbow"] = (q[2], -1.0 if q[3] < 0 else 1.0)
        r["elbow_d"] = r["elbow_c"] = (q_d[2], -1.0 if q_d[3] < 0 else 1.0)
        r["q"], r["q_d"], r["dq"], r["dq_d"], r["ddq_d"] = q, q_d, dq, dq, box.ddq
        r["theta"], r["dtheta"] = q, dq
        r["tau_J"] = kv["g"] + tau
        r["tau_ext_hat_filtered"] = tau
        r["O_F_ext_hat_K"], r["K_F_ext_hat_K"] = kv["O_F"], kv["K_F"]
        r["O_dP_EE_d"] = r["O_dP_EE_c"] = kv["O_dP_EE_d"]
        b = box.behavior
        at = np.abs(tau)
        r["joint_contact"] = at > np.asarray(b.lower_torque_nominal)
        r["joint_collision"] = at > np.asarray(b.upper_torque_nominal)
        af = np.abs(kv["O_F"])
        r["cartesian_contact"] = af > np.asarray(b.lower_force_nominal)
        r["cartesian_collision"] = af > np.asarray(b.upper_force_nominal)
        m = self.motion
        shown = m is not None and m.phase in ("waiting", "running")
        if shown:
            r["motion_generator_mode"] = (fp.StateMotionGeneratorMode.JOINT_POSITION
                                          if m.generator == fp.MoveMotionGeneratorMode.JOINT_POSITION
                                          else fp.StateMotionGeneratorMode.JOINT_VELOCITY)
        else:
            r["motion_generator_mode"] = fp.StateMotionGeneratorMode.IDLE
        r["controller_mode"] = fp.StateControllerMode.JOINT_IMPEDANCE
        r["errors"] = self._flags(st.current_errors)
        r["reflex_reason"] = self._flags(st.last_motion_errors)
        r["robot_mode"] = int(RobotMode.MOVE if shown else st.robot_mode)
        r["control_command_success_rate"] = st.control_command_success_rate
        return fp.pack_robot_state(r)

    def _send_state(self) -> None:
        data = self._build_state()
        self._last_state_id = self.box.cycle
        self._last_state_bytes = data
        self._send_udp(data)
        self._state_time = self._last_state_sent

    def _send_state_if_new(self) -> None:
        """Send the state at once when the box's clock moved outside a tick (a brake or a
        recovery), so the client sees the new mode without waiting for the pause to end."""
        if self.box.cycle != self._last_state_id:
            self._send_state()

    def _send_udp(self, data: bytes) -> None:
        s = self.session
        self._last_state_sent = time.monotonic()
        if s is None or s.udp_addr is None or self._udp is None:
            return
        try:
            self._udp.sendto(data, s.udp_addr)
        except OSError as exc:
            self._udp_problem(f"cannot send the state to {s.udp_addr}: {exc}")

    def _udp_problem(self, msg: str) -> None:
        self._udp_problems += 1
        if self._udp_problems <= 10 or self._udp_problems % 1000 == 0:
            self.warn(f"{msg} (UDP problem #{self._udp_problems})")

    # ------------------------------------------------------------------ UDP commands
    def _read_udp(self) -> None:
        assert self._udp is not None
        while True:
            try:
                data, addr = self._udp.recvfrom(4096)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                self._udp_problem(f"UDP receive: {exc}")
                return
            s = self.session
            if s is None or s.udp_addr is None or addr[1] != s.udp_addr[1]:
                self._udp_problem(f"datagram of {len(data)} bytes from {addr[0]}:{addr[1]} ignored: "
                                  "not from the connected client's UDP port")
                continue
            try:
                cmd = fp.parse_robot_command(data)
            except fp.ProtocolError as exc:
                self._udp_problem(f"bad command datagram from {s.name}: {exc}")
                continue
            if self.motion is None or self.motion.phase == "pending":
                continue  # e.g. finished commands after the motion ended
            if cmd.message_id > self._last_state_id:
                self._udp_problem(f"command for state {cmd.message_id} ignored: newest state sent is "
                                  f"{self._last_state_id}")
                continue
            if self._latest_cmd is None or cmd.message_id >= self._latest_cmd.message_id:
                self._latest_cmd = cmd
                if cmd.message_id == self._last_state_id and len(self.motion.answer_delays) < 1_000_000:
                    self.motion.answer_delays.append(time.monotonic() - self._state_time)

    # ------------------------------------------------------------------ TCP sessions
    def _accept(self) -> None:
        """Accept the connections the listening socket holds (up to ACCEPT_BATCH, the rest at the
        next pass); each one is in its handshake until its Connect arrives (``_read_handshake``)."""
        assert self._listen is not None
        for _ in range(ACCEPT_BATCH):
            try:
                sock, peer = self._listen.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                self.warn(f"accept failed: {exc}")
                return
            try:
                sock.setblocking(True)
                sock.settimeout(1.0)
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            except OSError as exc:  # e.g. the peer reset it already
                self.warn(f"cannot set up the connection from {peer[0]}:{peer[1]}: {exc}")
                _close_quietly(sock)
                continue
            self._serial += 1
            s = _Session(sock, peer[:2], time.monotonic(), serial=self._serial)
            if len(self._handshaking) >= MAX_HANDSHAKES:
                old = next(iter(self._handshaking.values()))
                self.warn(f"{MAX_HANDSHAKES} connections without a complete Connect: closing the oldest, "
                          f"{old.name}")
                self._drop_handshake(old, "too many connections in their handshake")
            self._handshaking[sock] = s
            self.info(f"{s.name} connected")

    def _drop_handshake(self, s: _Session, reason: str) -> None:
        """Close a connection that has not sent its Connect yet."""
        self._handshaking.pop(s.sock, None)
        self.info(f"{s.name} disconnected: {reason}")
        _close_quietly(s.sock)

    def _read_handshake(self, s: _Session) -> None:
        """Read a connection in its handshake. When its first message is complete and is a
        Connect, it (with anything sent after it) goes to the queue of clients waiting for
        control (``_promote_waiting`` serves it at once when no client is connected)."""
        try:
            data = s.sock.recv(65536)
        except (BlockingIOError, InterruptedError, socket.timeout):
            return
        except OSError as exc:
            self._drop_handshake(s, f"TCP receive failed: {exc}")
            return
        if not data:
            rest = s.framer.describe_pending()
            if rest != "nothing":
                self.warn(f"{s.name} closed the connection after sending {rest}")
            self._drop_handshake(s, "connection closed by the client before Connect")
            return
        try:
            messages = s.framer.feed(data)
        except fp.ProtocolError as exc:
            self.warn(f"{s.name} sent a malformed message: {exc}; closing the connection")
            self._drop_handshake(s, "protocol error")
            return
        if not messages:
            return
        hdr = messages[0][0]
        if hdr.command != fp.Command.CONNECT:
            name = fp.Command(hdr.command).name if hdr.command in fp.Command._value2member_map_ else \
                f"command id {hdr.command}"
            self.warn(f"{s.name} sent {name} before Connect; closing the connection")
            self._drop_handshake(s, "command before Connect")
            return
        del self._handshaking[s.sock]
        s.inbox = messages
        s.waiting_since = time.monotonic()
        self._waiting.append(s)
        if self.session is not None or len(self._waiting) > 1:
            s.queued = True
            busy = self.session.name if self.session is not None else "another client"
            self.warn(f"{s.name} sent Connect while {busy} is being served: it waits up to "
                      f"{self.busy_grace_s:g} s, then is refused")

    def _promote_waiting(self) -> None:
        """Serve the oldest waiting client (none is connected): handle its Connect and what
        came with it; repeat if that ended it at once (e.g. an incompatible version)."""
        while self.session is None and self._waiting:
            s = self._waiting.pop(0)
            self.session = s
            if s.queued:
                self.info(f"{s.name} (waiting) is now served")
            inbox, s.inbox = s.inbox, []
            try:
                for hdr, payload in inbox:
                    if self.session is not s:
                        break
                    self._handle_message(s, hdr, payload)
            except Exception as exc:  # noqa: BLE001 - the server must outlive any client
                LOG.exception("[box t=%10.3f s] internal error serving %s: %s", self.box.time_s, s.name, exc)
                if self.session is s:
                    self._end_session(f"internal error: {exc}")

    def _refuse(self, s: _Session) -> None:
        """Answer a waiting client's Connect with the busy status and close it."""
        hdr = s.inbox[0][0] if s.inbox else None
        if hdr is not None and hdr.command == fp.Command.CONNECT:
            try:
                s.sock.sendall(fp.pack_header(fp.Command.CONNECT, hdr.command_id, fp.HEADER_SIZE + 3)
                               + bytes([CONNECT_STATUS_BUSY]) + fp.VERSION.to_bytes(2, "little"))
            except OSError:  # gone
                pass
        self.warn(f"{s.name} refused: {self.session.name if self.session else 'another client'} is connected "
                  "(one client at a time)")
        _close_quietly(s.sock)

    def _end_session(self, reason: str) -> None:
        s = self.session
        if s is None:
            return
        self.session = None
        m = self.motion
        if m is not None:
            if m.phase == "running":
                self.box.stop_motion(f"{s.name} gone")
                if self._lab is not None:
                    self._lab.set_joint_positions(self.box.q)
            self.motion = None
            self.warn(f"{s.name} left during a motion: the arm braked to rest, mode {self.box.state().robot_mode.name}")
        self._latest_cmd = None
        self._deferred.clear()
        self._relay_box_events()
        self.info(f"{s.name} disconnected: {reason}")
        _close_quietly(s.sock)  # a waiting client is served by the next _housekeeping

    def _read_session(self) -> None:
        s = self.session
        assert s is not None
        try:
            data = s.sock.recv(65536)
        except (BlockingIOError, InterruptedError, socket.timeout):
            return
        except OSError as exc:
            self._end_session(f"TCP receive failed: {exc}")
            return
        if not data:
            rest = s.framer.describe_pending()
            if rest != "nothing":
                self.warn(f"{s.name} closed the connection after sending {rest}")
            self._end_session("connection closed by the client")
            return
        try:
            messages = s.framer.feed(data)
        except fp.ProtocolError as exc:
            self.warn(f"{s.name} sent a malformed message: {exc}; closing the connection")
            self._end_session("protocol error")
            return
        for hdr, payload in messages:
            if self.session is not s:
                return
            self._handle_message(s, hdr, payload)

    def _send_tcp(self, data: bytes, session: Optional[_Session] = None) -> None:
        s = session or self.session
        if s is None:
            return
        try:
            s.sock.sendall(data)
        except OSError as exc:
            self.warn(f"cannot send to {s.name}: {exc}")
            if s is self.session:
                self._end_session(f"TCP send failed: {exc}")

    def _handle_message(self, s: _Session, hdr: fp.Header, payload: bytes) -> None:
        if s.udp_addr is None and hdr.command != fp.Command.CONNECT:
            name = fp.Command(hdr.command).name if hdr.command in fp.Command._value2member_map_ else \
                f"command id {hdr.command}"
            self.warn(f"{s.name} sent {name} before Connect; closing the connection")
            self._end_session("command before Connect")
            return
        try:
            cmd = fp.command_of(hdr)
        except fp.ProtocolError as exc:
            self.warn(f"{s.name}: {exc}; message skipped")
            return
        try:
            req = fp.parse_request(hdr, payload)
        except fp.ProtocolError as exc:
            self.warn(f"{s.name}: {exc}")
            if cmd == fp.Command.CONNECT:
                self._end_session("malformed Connect")
            else:
                self._reject(cmd, hdr.command_id)
            return
        handler = {
            fp.Command.CONNECT: self._on_connect,
            fp.Command.MOVE: self._on_move,
            fp.Command.STOP_MOVE: self._on_stop_move,
            fp.Command.SET_COLLISION_BEHAVIOR: self._on_set_collision_behavior,
            fp.Command.SET_JOINT_IMPEDANCE: self._on_setter,
            fp.Command.SET_CARTESIAN_IMPEDANCE: self._on_setter,
            fp.Command.SET_GUIDING_MODE: self._on_setter,
            fp.Command.SET_EE_TO_K: self._on_setter,
            fp.Command.SET_NE_TO_EE: self._on_setter,
            fp.Command.SET_LOAD: self._on_setter,
            fp.Command.AUTOMATIC_ERROR_RECOVERY: self._on_recovery,
            fp.Command.GET_ROBOT_MODEL: self._on_get_robot_model,
        }[cmd]
        handler(s, hdr, req)

    def _reject(self, cmd: fp.Command, command_id: int) -> None:
        """Answer a request that could not be parsed with the command's rejection status."""
        status = {fp.Command.MOVE: fp.MoveStatus.INVALID_ARGUMENT_REJECTED,
                  fp.Command.STOP_MOVE: fp.StopMoveStatus.COMMAND_NOT_POSSIBLE_REJECTED,
                  fp.Command.AUTOMATIC_ERROR_RECOVERY: fp.AutomaticErrorRecoveryStatus.COMMAND_NOT_POSSIBLE_REJECTED,
                  }.get(cmd, fp.GetterSetterStatus.INVALID_ARGUMENT_REJECTED)
        if cmd == fp.Command.GET_ROBOT_MODEL:
            rejected = fp.GetRobotModelStatus.COMMAND_NOT_POSSIBLE_REJECTED
            self._send_tcp(fp.pack_robot_model_response(command_id, rejected, ""))
        else:
            self._send_tcp(fp.pack_response(cmd, command_id, int(status)))

    # ------------------------------------------------------------------ command handlers
    def _on_connect(self, s: _Session, hdr: fp.Header, req: fp.ConnectRequest) -> None:
        if s.udp_addr is not None:
            self.warn(f"{s.name} sent a second Connect; ignored")
            return
        if req.version != fp.VERSION:
            self.warn(f"{s.name} speaks protocol version {req.version}, this server {fp.VERSION}: refused")
            self._send_tcp(fp.pack_connect_response(hdr.command_id, fp.ConnectStatus.INCOMPATIBLE_LIBRARY_VERSION))
            if self.session is s:
                try:
                    s.sock.shutdown(socket.SHUT_WR)
                except OSError:
                    pass
                self._end_session("incompatible protocol version")
            return
        if req.udp_port == 0:
            self.warn(f"{s.name} sent Connect with UDP port 0; closing")
            self._end_session("invalid UDP port")
            return
        s.udp_addr = (s.peer[0], req.udp_port)
        self._send_tcp(fp.pack_connect_response(hdr.command_id, fp.ConnectStatus.SUCCESS))
        self.info(f"{s.name}: Connect (version {req.version}), states go to udp {s.udp_addr[0]}:{s.udp_addr[1]}")
        self._send_state()

    def _on_move(self, s: _Session, hdr: fp.Header, req: fp.MoveRequest) -> None:
        """Move: answer MotionStarted at once (or a rejection); the states show the motion from
        the next tick on; the box starts it at the client's first command; one final status
        follows when it ends.

        libfranka reads MotionStarted (blocking) before it looks at the states, then waits
        for a state with the requested modes, and sends its first command only after the
        next readOnce, i.e. for the state after the one that showed the motion. So the box
        waits for that first command instead of counting the states before it as missing
        (at most ``box.bridge_cycles`` ticks; then the motion starts without it).
        """
        reply = lambda status: self._send_tcp(fp.pack_response(fp.Command.MOVE, hdr.command_id, status))  # noqa: E731
        try:
            ctrl = fp.MoveControllerMode(req.controller_mode).name
        except ValueError:
            ctrl = f"unknown controller mode {req.controller_mode}"
        try:
            gen = fp.MoveMotionGeneratorMode(req.motion_generator_mode).name
        except ValueError:
            gen = f"unknown motion generator mode {req.motion_generator_mode}"
        supported = (req.controller_mode == fp.MoveControllerMode.JOINT_IMPEDANCE
                     and req.motion_generator_mode in (fp.MoveMotionGeneratorMode.JOINT_POSITION,
                                                      fp.MoveMotionGeneratorMode.JOINT_VELOCITY)
                     and not req.use_async_motion_generator)
        if not supported:
            self.warn(f"Move ({ctrl}, {gen}{', async' if req.use_async_motion_generator else ''}) rejected: "
                      "this box runs JOINT_POSITION or JOINT_VELOCITY generators with the JOINT_IMPEDANCE "
                      "controller only")
            reply(fp.MoveStatus.COMMAND_NOT_POSSIBLE_REJECTED)
            return
        if self.motion is not None:
            self.warn("Move rejected: a motion is already running")
            reply(fp.MoveStatus.COMMAND_NOT_POSSIBLE_REJECTED)
            return
        st = self.box.state()
        if st.robot_mode != RobotMode.IDLE or st.current_errors:
            self.warn(f"Move rejected: robot mode {st.robot_mode.name}, errors {st.current_errors}")
            reply(fp.MoveStatus.COMMAND_NOT_POSSIBLE_REJECTED)
            return
        self.motion = _Motion(hdr.command_id, fp.MoveMotionGeneratorMode(req.motion_generator_mode))
        reply(fp.MoveStatus.MOTION_STARTED)
        self.info(f"Move ({gen}, {ctrl}): MotionStarted; motion {self.box.motion_index + 1} starts at the "
                  "first command")

    def _on_stop_move(self, s: _Session, hdr: fp.Header, req: fp.EmptyRequest) -> None:
        m = self.motion
        if m is not None:
            if m.phase == "running":
                out = self.box.stop_motion("StopMove")
                if self._lab is not None:
                    self._lab.set_joint_positions(self.box.q)
            else:
                out = MotionOutcome("stopped", 0, stop_reason="StopMove")
            self.info("StopMove: motion preempted")
            self._send_move_final(out, fp.MoveStatus.PREEMPTED)
        self._send_tcp(fp.pack_response(fp.Command.STOP_MOVE, hdr.command_id, fp.StopMoveStatus.SUCCESS))
        self._relay_box_events()
        self._send_state_if_new()

    def _setter_blocked(self, cmd: fp.Command, hdr: fp.Header) -> bool:
        if self.motion is not None:
            self.warn(f"{cmd.name} rejected during a motion")
            self._send_tcp(fp.pack_response(cmd, hdr.command_id, fp.GetterSetterStatus.COMMAND_NOT_POSSIBLE_REJECTED))
            return True
        return False

    def _on_set_collision_behavior(self, s: _Session, hdr: fp.Header, req: fp.SetCollisionBehaviorRequest) -> None:
        cmd = fp.Command.SET_COLLISION_BEHAVIOR
        if self._setter_blocked(cmd, hdr):
            return
        try:
            behavior = CollisionBehavior(
                req.lower_torque_thresholds_acceleration, req.upper_torque_thresholds_acceleration,
                req.lower_torque_thresholds_nominal, req.upper_torque_thresholds_nominal,
                req.lower_force_thresholds_acceleration, req.upper_force_thresholds_acceleration,
                req.lower_force_thresholds_nominal, req.upper_force_thresholds_nominal)
            self.box.set_collision_behavior(behavior)
        except ValueError as exc:
            self.warn(f"SetCollisionBehavior rejected: {exc}")
            self._send_tcp(fp.pack_response(cmd, hdr.command_id, fp.GetterSetterStatus.INVALID_ARGUMENT_REJECTED))
            return
        except CommandRejected as exc:
            self.warn(f"SetCollisionBehavior rejected: {exc}")
            self._send_tcp(fp.pack_response(cmd, hdr.command_id, fp.GetterSetterStatus.COMMAND_NOT_POSSIBLE_REJECTED))
            return
        self._relay_box_events()
        self._send_tcp(fp.pack_response(cmd, hdr.command_id, fp.GetterSetterStatus.SUCCESS))

    def _on_setter(self, s: _Session, hdr: fp.Header, req: Any) -> None:
        """SetJointImpedance, SetCartesianImpedance, SetGuidingMode, SetEEToK, SetNEToEE,
        SetLoad: validate, store, acknowledge."""
        cmd = fp.Command(hdr.command)
        if self._setter_blocked(cmd, hdr):
            return
        st = self.settings
        problem = None
        if isinstance(req, fp.SetJointImpedanceRequest):
            if all(math.isfinite(v) and v >= 0 for v in req.K_theta):
                st.K_theta = tuple(req.K_theta)
            else:
                problem = f"K_theta {list(req.K_theta)} must be finite and >= 0 Nm/rad"
        elif isinstance(req, fp.SetCartesianImpedanceRequest):
            if all(math.isfinite(v) and v >= 0 for v in req.K_x):
                st.K_x = tuple(req.K_x)
            else:
                problem = f"K_x {list(req.K_x)} must be finite and >= 0"
        elif isinstance(req, fp.SetGuidingModeRequest):
            st.guiding_mode, st.guiding_nullspace = tuple(req.guiding_mode), req.nullspace
        elif isinstance(req, (fp.SetEEToKRequest, fp.SetNEToEERequest)):
            t = fp.from_column_major(req.EE_T_K if isinstance(req, fp.SetEEToKRequest) else req.NE_T_EE)
            if not _is_transform(t):
                problem = f"{cmd.name}: not a homogeneous transform: {t.tolist()}"
            elif isinstance(req, fp.SetEEToKRequest):
                st.EE_T_K = t
            else:
                st.NE_T_EE = t
        elif isinstance(req, fp.SetLoadRequest):
            vals = (req.m_load,) + tuple(req.F_x_Cload) + tuple(req.I_load)
            if not all(math.isfinite(v) for v in vals) or req.m_load < 0:
                problem = f"SetLoad: mass {req.m_load} kg must be >= 0 and every value finite"
            else:
                st.m_load = float(req.m_load)
                st.F_x_Cload = np.array(req.F_x_Cload, dtype=float)
                st.I_load = np.asarray(req.I_load, dtype=float).reshape(3, 3).T  # column-major
        if problem:
            self.warn(f"{cmd.name} rejected: {problem}")
            self._send_tcp(fp.pack_response(cmd, hdr.command_id, fp.GetterSetterStatus.INVALID_ARGUMENT_REJECTED))
            return
        st.version += 1
        self._fill_static()
        self.info(f"{cmd.name} acknowledged")
        self._send_tcp(fp.pack_response(cmd, hdr.command_id, fp.GetterSetterStatus.SUCCESS))

    def _on_recovery(self, s: _Session, hdr: fp.Header, req: fp.EmptyRequest) -> None:
        cmd = fp.Command.AUTOMATIC_ERROR_RECOVERY
        if self.motion is not None:
            self.warn("AutomaticErrorRecovery rejected during a motion")
            self._send_tcp(fp.pack_response(cmd, hdr.command_id,
                                            fp.AutomaticErrorRecoveryStatus.COMMAND_NOT_POSSIBLE_REJECTED))
            return
        start = self.box.cycle
        try:
            self.box.automatic_error_recovery()
        except CommandRejected as exc:
            self._relay_box_events()
            self.warn(f"AutomaticErrorRecovery rejected: {exc}")
            self._send_tcp(fp.pack_response(cmd, hdr.command_id,
                                            fp.AutomaticErrorRecoveryStatus.COMMAND_NOT_POSSIBLE_REJECTED))
            return
        if self._lab is not None:
            self._lab.set_joint_positions(self.box.q)
        self._relay_box_events()
        data = fp.pack_response(cmd, hdr.command_id, fp.AutomaticErrorRecoveryStatus.SUCCESS)
        if self.box.cycle > start:  # answer when the recovery motion has taken its time
            self._deferred.append((self.box.cycle, data))
        else:
            self._send_tcp(data)
        self._send_state_if_new()

    def _on_get_robot_model(self, s: _Session, hdr: fp.Header, req: fp.EmptyRequest) -> None:
        self._send_tcp(fp.pack_robot_model_response(hdr.command_id, fp.GetRobotModelStatus.SUCCESS, self.urdf))
        self.info(f"GetRobotModel: sent {len(self.urdf)} bytes of URDF")

    # ------------------------------------------------------------------ fault side channel
    def _read_fault(self) -> None:
        assert self._fault is not None
        while True:
            try:
                data, addr = self._fault.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                self.warn(f"fault port receive: {exc}")
                return
            if not _is_loopback(addr[0]):
                self.warn(f"fault datagram from non-loopback {addr[0]} ignored")
                continue
            reply = self.handle_fault_message(data)
            try:
                self._fault.sendto(json.dumps(reply).encode(), addr)
            except OSError as exc:
                self.warn(f"cannot answer the fault datagram from {addr}: {exc}")

    def _count_tick(self, due: float, start: float) -> None:
        """Count one tick for status(): ``due`` is when it was due on the 1 ms schedule,
        ``start`` when it started (time.monotonic(), s). A motion tick is one that fed the box
        a cycle of a running motion (its ``_Motion.ticks`` moved)."""
        m = self.motion if self.motion is not None and self.motion.phase == "running" else self._timed_motion
        if m is not self._timed_motion:  # a new motion: add the previous one to the totals
            old, tot = self._timed_motion, self._missing_before
            if old is not None:
                tot["motions"] += 1
                tot["ticks"] += old.ticks
                tot["missing"] += old.missing
                tot["longest_run"] = max(tot["longest_run"], old.max_missing_run)
            self._timed_motion, self._timed_motion_ticks = m, 0
        in_motion = m is not None and m.ticks != self._timed_motion_ticks
        if m is not None:
            self._timed_motion_ticks = m.ticks
        late = start - due
        sent_late = self._state_time - due if self._state_time >= start else None  # None: no state sent
        for scope in ("all", "motion") if in_motion else ("all",):
            c = self._timing[scope]
            c["ticks"] += 1
            if late > LATE_RESTART_S:
                c["late_ticks"] += 1
            c["max_late_s"] = max(c["max_late_s"], late)
            if sent_late is not None:
                if sent_late > DT:
                    c["overdue_ticks"] += 1
                c["max_sent_late_s"] = max(c["max_sent_late_s"], sent_late)

    def status(self) -> dict:
        """The box's state for the side channel: time (s), cycle, mode, errors, motion index,
        joint positions (rad), whether a client is connected and a motion running; and the
        server's timing since it started:

        * ``timing``: over all ticks (``all``) and over the ticks of running motions
          (``motion``): ``ticks``; ``late_ticks``, ticks that started more than
          ``late_after_ms`` (LATE_RESTART_S, 0.25 ms) after their due time on the 1 ms schedule
          (each restarted the schedule), and ``max_late_ms``, the largest start lateness;
          ``max_sent_late_ms``, the largest time from a tick's due time to sending its state
          datagram (this includes the tick's wait for the client's command, up to
          ``command_window_s`` after the previous state, and its computation, a few hundred
          microseconds), and ``overdue_ticks``, ticks whose state left more than 1 ms after
          their due time, i.e. after the next tick was due.
        * ``commands``: over all motions so far (the running one included): ``motions``,
          ``ticks`` (motion ticks), ``missing`` commands (ticks without a fresh command, which
          the box bridged) and ``longest_missing_run`` (most consecutive missing ones).
        """
        st = self.box.state()
        tot, m = self._missing_before, self._timed_motion
        timing: dict[str, Any] = {"late_after_ms": LATE_RESTART_S * 1e3}
        for scope, c in self._timing.items():
            timing[scope] = {"ticks": c["ticks"], "late_ticks": c["late_ticks"], "max_late_ms": c["max_late_s"] * 1e3,
                             "overdue_ticks": c["overdue_ticks"], "max_sent_late_ms": c["max_sent_late_s"] * 1e3}
        commands = {"motions": tot["motions"] + (m is not None), "ticks": tot["ticks"] + (m.ticks if m else 0),
                    "missing": tot["missing"] + (m.missing if m else 0),
                    "longest_missing_run": max(tot["longest_run"], m.max_missing_run if m else 0)}
        return {"time_s": st.time_s, "cycle": self.box.cycle, "mode": st.robot_mode.name,
                "errors": list(st.current_errors.names), "last_motion_errors": list(st.last_motion_errors.names),
                "motion_index": self.box.motion_index, "moving": self.motion is not None,
                "q": [float(v) for v in st.q],
                "client": self.session.name if self.session is not None else None,
                "timing": timing, "commands": commands}

    def handle_fault_message(self, data: bytes) -> dict:
        """Decode one side-channel datagram and act on it; returns the JSON-able answer."""
        try:
            msg = json.loads(data.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            self.warn(f"fault port: not JSON: {exc}")
            return {"ok": False, "error": f"not a JSON object: {exc}"}
        if not isinstance(msg, dict):
            return {"ok": False, "error": f"expected a JSON object, got {type(msg).__name__}"}
        if msg.get("cmd") == "status":
            return {"ok": True, "status": self.status()}
        if "cmd" in msg:
            return {"ok": False, "error": f"unknown cmd {msg['cmd']!r}; allowed: status (or send a fault object)"}
        spec = dict(msg)
        if spec.get("motion") in ("next", "current"):
            running = self.motion is not None and self.motion.phase == "running"
            if spec["motion"] == "current":
                if not running:
                    return {"ok": False, "error": "motion = 'current' but no motion is running"}
                spec["motion"] = self.box.motion_index
            else:
                spec["motion"] = self.box.motion_index + 1
        try:
            fault = scenario_from_dict({"faults": [spec]}, source="fault").faults[0]
        except ConfigError as exc:
            self.warn(f"fault port: invalid fault {spec}: {'; '.join(exc.problems)}")
            return {"ok": False, "error": "; ".join(exc.problems)}
        self.box.inject(fault)
        desc = {k: v for k, v in dataclasses.asdict(fault).items() if v != getattr(FaultConfig(), k)}
        self.info(f"fault injected via the side channel: {desc}")
        return {"ok": True, "fault": dataclasses.asdict(fault), "status": self.status()}


def _is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return host == "localhost"


def _close_quietly(sock: socket.socket) -> None:
    try:
        sock.close()
    except OSError:
        pass


# ---------------------------------------------------------------------------------------
# command line


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m sim.fci_server",
        description="Serve the emulated Franka controller box over the FCI protocol (version "
                    f"{fp.VERSION}) so pylibfranka can drive the simulated arm.")
    p.add_argument("--config", required=True, help="scenario TOML file")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scenario key (TOML value), repeatable, e.g. --set 'faults=[]'")
    p.add_argument("--host", default=None,
                   help="address to bind (default: emulator.host, 127.0.0.1; another loopback address such as "
                        "127.0.0.2 runs a second server, since libfranka always uses port 1337)")
    p.add_argument("--port", type=int, default=None, help="TCP command port (default: emulator.port, 1337)")
    p.add_argument("--fault-port", type=int, default=None,
                   help="UDP fault-injection port on loopback (default: emulator.fault_port, 1338; 0 any free "
                        "port, -1 off)")
    p.add_argument("--max-command-lag", type=int, default=None,
                   help="ASSUMPTION: a command answering a state up to this many ids older than the latest "
                        "still counts as received (default: emulator.max_command_lag, 0)")
    p.add_argument("--command-window", type=float, default=None, metavar="MS",
                   help="ASSUMPTION: ms a client has after a state was sent to answer it; a tick waits for "
                        "a late command up to then (default: emulator.command_window_s, 0.9 ms)")
    p.add_argument("--busy-grace", type=float, default=None,
                   help="s a second client waits for the first to leave before it is refused "
                        "(default: emulator.busy_grace_s, 1 s)")
    p.add_argument("--no-lab", action="store_true",
                   help="run the box without the pybullet lab (no contact reflexes, no obstacle faults; "
                        "default: emulator.lab)")
    p.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    return p


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run the server until SIGINT/SIGTERM. Returns 0, 2 (bad config) or 3 (cannot bind)."""
    args = _parser().parse_args(argv)
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(levelname).1s %(message)s"))
    LOG.addHandler(handler)
    LOG.setLevel(args.log_level)
    LOG.propagate = False
    try:
        try:
            scenario = load_scenario(args.config, tuple(args.overrides))
        except ConfigError as exc:
            print(f"fci_server: {exc}", file=sys.stderr)
            return EXIT_CONFIG
        em = scenario.emulator  # the command line overrides the scenario's [emulator] section

        def pick(value, default):
            return default if value is None else value

        try:
            server = FciServer(scenario, pick(args.host, em.host), pick(args.port, em.port),
                               pick(args.fault_port, em.fault_port), pick(args.max_command_lag, em.max_command_lag),
                               em.command_window_s if args.command_window is None else args.command_window * 1e-3,
                               pick(args.busy_grace, em.busy_grace_s), lab=em.lab and not args.no_lab)
        except ValueError as exc:
            print(f"fci_server: {exc}", file=sys.stderr)
            return EXIT_CONFIG
        try:
            server.open()
        except OSError as exc:
            print(f"fci_server: {exc.strerror or exc}", file=sys.stderr)
            server.close()
            return EXIT_BIND

        def on_signal(signum: int, _frame: Any) -> None:
            LOG.info("[box t=%10.3f s] %s: shutting down", server.box.time_s, signal.Signals(signum).name)
            server.request_stop()

        old = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
        try:
            server.info(f"box: model {scenario.robot.model}, seed {scenario.seed}, bridge {scenario.box.bridge_cycles} "
                        f"cycles, min success rate {scenario.box.min_success_rate}, max command lag "
                        f"{server.max_command_lag}, command window {server.command_window_s * 1e3:g} ms, "
                        f"{len(scenario.faults)} scheduled fault(s)")
            line = server.ready_line()
            server.info(line)
            print(line, flush=True)
            server.serve()
        finally:
            server.close()
            for sig, h in old.items():
                signal.signal(sig, h)
        server.info("stopped")
        return EXIT_OK
    finally:
        LOG.removeHandler(handler)


if __name__ == "__main__":
    sys.exit(main())
