"""Braking to rest and automatic error recovery of the emulated box: after a reflex or a
stop the arm brakes within its acceleration and jerk limits (Ruckig, velocity interface);
recovery clears the errors and moves the joints slightly, clear of self-collision and, in
contact, not pressing harder. A mixin of ``sim.box.ControllerBox``, which holds the state
named below. Positions in rad, times in s, cycles of 1 ms."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from ruckig import ControlInterface, InputParameter, Result, Ruckig, Synchronization, Trajectory

from drivers.base import CollisionBehavior, RobotMode
from drivers.errors import NO_ERRORS, CommandRejected
from drivers.robot_model import JointLimits
from sim.box_records import DT, CycleLog


class BrakeAndRecover:
    """Braking and recovery of the controller box (see the module docstring)."""

    # state of ``sim.box.ControllerBox`` these methods use
    cfg: Any
    limits: JointLimits
    rng: np.random.Generator
    cycle: int
    mode: RobotMode
    errors: Any
    motion_index: int
    phases: list[tuple[str, int, int, int]]
    q_c: np.ndarray
    dq: np.ndarray
    ddq: np.ndarray
    deflection: np.ndarray
    joint_stiffness: np.ndarray
    tau_ext: np.ndarray
    behavior: CollisionBehavior
    contact_enabled: bool
    contacts: Any
    lab: Any
    self_collision: Any
    _hist: np.ndarray

    def log(self, text: str) -> None:  # pragma: no cover - ControllerBox's
        raise NotImplementedError

    def _refresh_mode(self) -> None:  # pragma: no cover - ControllerBox's
        raise NotImplementedError

    def _settle_at_rest(self) -> None:  # pragma: no cover - ControllerBox's
        raise NotImplementedError

    def _append_log(self, part: CycleLog) -> None:  # pragma: no cover - ControllerBox's
        raise NotImplementedError

    def _pass_time(self, first: int, last: int, phase: str, rows: bool = True) -> np.ndarray:  # pragma: no cover
        raise NotImplementedError  # FaultSchedule's

    def _apply_lab_events(self, upto_cycle: int) -> None:  # pragma: no cover - FaultSchedule's
        raise NotImplementedError

    def _settle_user_stop(self) -> None:  # pragma: no cover - FaultSchedule's
        raise NotImplementedError

    # ------------------------------------------------------------------ braking
    def _brake(self, mode: RobotMode) -> int:
        """Bring the arm from its current velocity to rest within its acceleration and jerk
        limits; logs the braking cycles under ``mode``. Returns the number of cycles."""
        if not np.any(np.abs(self.dq) > 1e-12) and not np.any(np.abs(self.ddq) > 1e-12):
            self.self_collision.reset()
            self._settle_at_rest()
            return 0
        lim = self.limits
        inp = InputParameter(7)
        inp.control_interface = ControlInterface.Velocity
        inp.synchronization = Synchronization.No
        inp.current_position = list(self.q_c)
        inp.current_velocity = list(np.clip(self.dq, -lim.dq_max, lim.dq_max))
        inp.current_acceleration = list(np.clip(self.ddq, -lim.ddq_max, lim.ddq_max))
        inp.target_velocity = [0.0] * 7
        inp.target_acceleration = [0.0] * 7
        inp.max_velocity = list(lim.dq_max)
        inp.max_acceleration = list(lim.ddq_max)
        inp.max_jerk = list(lim.dddq_max)
        traj = Trajectory(7)
        res = Ruckig(7).calculate(inp, traj)
        if res not in (Result.Working, Result.Finished):
            raise RuntimeError(f"braking could not be computed: {res}")  # a box bug, not user input
        steps = max(1, int(math.ceil(traj.duration / DT)))
        rows = np.array([traj.at_time(min((k + 1) * DT, traj.duration))[0] for k in range(steps)])
        vel = np.diff(np.vstack([self.q_c, rows]), axis=0) / DT
        vel[-1] = 0.0
        cyc = np.arange(self.cycle + 1, self.cycle + 1 + steps)
        # the deflection of the last cycle is carried through the braking (no contact is
        # evaluated while the arm brakes; it settles against the lab at rest, below)
        meas = rows + self._pass_time(int(cyc[0]), int(cyc[-1]), "braking") + self.deflection
        self.phases.append(("braking", int(cyc[0]), int(cyc[-1]), self.motion_index))
        self._append_log(CycleLog(cyc * DT, meas, vel, rows, np.tile(self.tau_ext, (steps, 1)),
                                  np.full(steps, int(mode), dtype=np.int8)))
        self.q_c = rows[-1].copy()
        self._hist = np.tile(self.q_c, (3, 1))
        self.dq[:] = 0.0
        self.ddq[:] = 0.0
        self.cycle = int(cyc[-1])
        self._apply_lab_events(self.cycle)  # lab changes during braking take effect at rest
        self.self_collision.reset()
        self._settle_at_rest()
        return steps

    # ------------------------------------------------------------------ recovery
    def automatic_error_recovery(self) -> None:
        """Clear the errors and return to Idle, moving every joint slightly (as the real
        routine does): at most ``box.recovery_max_offset_rad`` per joint, within the
        position limits, to a configuration clear of self-collision on the box's model."""
        self._refresh_mode()
        if self.mode == RobotMode.MOVE:
            raise CommandRejected("automatic error recovery during a motion", self.mode.name, self.errors)
        if self.mode == RobotMode.USER_STOPPED:
            raise CommandRejected("automatic error recovery while the user stop is pressed", self.mode.name,
                                  self.errors)
        if not self.errors and self.mode == RobotMode.IDLE:
            self.log("automatic error recovery: nothing to recover")
            return
        lim = self.limits
        cap = self.cfg.recovery_max_offset_rad
        # the controller takes up where the arm is: a deflection in contact becomes the new
        # desired position, so the contact force relaxes to what the impedance holds there
        start = self.q_c + self.deflection
        self.deflection = np.zeros(7)
        best, best_d = start, -np.inf
        in_contact = self.contact_enabled and self.contacts is not None and bool(self.lab.arm_contacts(start))
        lower = np.asarray(self.behavior.lower_torque_nominal)
        for _ in range(20):
            delta = self.rng.uniform(-cap, cap, size=7)
            target = np.clip(start + delta, lim.q_min + 1e-4, lim.q_max - 1e-4)
            d, _ = self.self_collision.min_distance(target)
            if in_contact and d > 0:  # in contact, the displacement must not press harder
                tau = self.contacts.settle(target, self.joint_stiffness)[0]
                if np.any(np.abs(tau) > lower):
                    continue
            if d > best_d:
                best, best_d = target, d
            if d > 0:
                break
        self.mode = RobotMode.AUTOMATIC_ERROR_RECOVERY
        self.log(f"AutomaticErrorRecovery: clearing {self.errors}, moving joints by up to "
                 f"{np.abs(best - start).max():.4f} rad")
        steps = max(2, int(round(self.cfg.recovery_duration_s / DT)))
        s = np.arange(1, steps + 1) / steps
        blend = s ** 3 * (10 - 15 * s + 6 * s * s)  # quintic: rest to rest
        rows = start + blend[:, None] * (best - start)
        vel = np.diff(np.vstack([start, rows]), axis=0) / DT
        vel[-1] = 0.0
        cyc = np.arange(self.cycle + 1, self.cycle + 1 + steps)
        meas = rows + self._pass_time(int(cyc[0]), int(cyc[-1]), "recovery")
        self.phases.append(("recovery", int(cyc[0]), int(cyc[-1]), self.motion_index))
        self._append_log(CycleLog(cyc * DT, meas, vel, rows, np.zeros((steps, 7)),
                                  np.full(steps, int(RobotMode.AUTOMATIC_ERROR_RECOVERY), dtype=np.int8)))
        self.cycle = int(cyc[-1])
        self.q_c = rows[-1].copy()
        self._hist = np.tile(self.q_c, (3, 1))
        self.errors = NO_ERRORS
        self._settle_at_rest()
        self.mode = RobotMode.IDLE
        self.log("Idle: recovered" + (f"; in contact at rest, external torque {np.round(self.tau_ext, 2).tolist()} Nm"
                                      if np.any(self.tau_ext) else ""))
        self._settle_user_stop()
