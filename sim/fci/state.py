"""The FCI server's UDP side: the RobotState datagram sent every tick (the box's state, the
client's settings and the served model's kinematics) and the RobotCommand datagrams received."""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

import numpy as np

from drivers.base import RobotMode
from drivers.errors import ErrorFlags
from sim import fci_protocol as fp
from sim.fci.common import _recv_stamped

if TYPE_CHECKING:  # the type checker sees the server's other parts (sim.fci.interface)
    from sim.fci.interface import ServerParts
else:
    ServerParts = object

#: Standard gravity, m/s^2 (the state's O_ddP_O at rest; pinocchio's default too).
GRAVITY_M_S2 = 9.81


class _StateStream(ServerParts):
    """The state datagram (out) and the command datagrams (in) of ``FciServer``.

    A part of ``FciServer`` (``sim.fci.server``), not used alone: it works on the server's
    attributes, set in ``FciServer.__init__``.
    """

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
        o_t_ee, o_t_k, j_ee, j_k = kin.poses_and_jacobians(q)
        o_t_ee_d = o_t_ee if np.array_equal(q, q_d) else kin.poses(q_d)[0]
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
        if m is not None and shown:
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
        self._state_wall = time.time()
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
                data, addr, arrived = _recv_stamped(self._udp, self._udp_stamped)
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
                    self.motion.answer_delays.append(arrived - self._state_wall)
