"""The FCI server's request handlers: Connect, Move, StopMove, the setters (collision
behaviour, impedances, guiding mode, EE/K frames, load), AutomaticErrorRecovery and
GetRobotModel; and the values the client set (``_Settings``)."""

from __future__ import annotations

import math
import socket
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from drivers.base import CollisionBehavior, RobotMode
from drivers.errors import CommandRejected
from sim import fci_protocol as fp
from sim.box import MotionOutcome
from sim.fci.motion import _Motion
from sim.fci.sessions import _Session

if TYPE_CHECKING:  # the type checker sees the server's other parts (sim.fci.interface)
    from sim.fci.interface import ServerParts
else:
    ServerParts = object


@dataclass
class _Settings:
    """Values the client set (stored; the box uses the collision behaviour and the joint
    stiffness K_theta; the server sets K_theta from ``box.joint_stiffness_nm_per_rad``)."""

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


class _CommandHandlers(ServerParts):
    """The request handlers of ``FciServer``.

    A part of ``FciServer`` (``sim.fci.server``), not used alone: it works on the server's
    attributes, set in ``FciServer.__init__``.
    """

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
            try:
                self.box.set_joint_impedance(req.K_theta)  # the arm's compliance in contact
                st.K_theta = tuple(req.K_theta)
            except ValueError:
                problem = f"K_theta {list(req.K_theta)} must be 7 finite values > 0 Nm/rad"
            except CommandRejected as exc:  # the box in Move without a motion here: not expected
                self.warn(f"SetJointImpedance rejected: {exc}")
                self._send_tcp(fp.pack_response(cmd, hdr.command_id, fp.GetterSetterStatus.COMMAND_NOT_POSSIBLE_REJECTED))
                return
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
