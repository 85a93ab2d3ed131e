"""The in-process sim arm driver: the emulated box on a simulated clock, with the pybullet lab."""

from __future__ import annotations

import time
from typing import Optional

import numpy as np

from drivers.base import (ArmDriver, ArmState, CollisionBehavior, FaultProgress, MotionResult, RobotMode,
                          StopCondition)
from drivers.errors import CommandRejected, MotionAborted, RecoveryFailed, UserStopped
from drivers.trajectory import JointTrajectory


class SimArmDriver(ArmDriver):
    """Drives ``sim.box.ControllerBox`` in-process; time advances only as commands are fed.

    Args:
        box: the emulated controller box (``sim.box.ControllerBox``) this driver commands.
        lab: the ``sim.lab.Lab`` the box's contacts and the cameras see; the driver keeps its
            arm at the box's measured joints.
        errors: the arm's true kinematics (``sim.arm_accuracy.ArmErrorModel``), for the
            simulated detector's ground truth.
        realtime: pace the simulated clock to wall time (``sim.realtime``).
        own_lab: close ``lab`` with the driver (the builder made it for this driver).

    ``sim.backends.sim_arm`` wires one from a scenario.
    """

    def __init__(self, box, lab, errors, realtime: bool = False, own_lab: bool = False):
        self._own_lab = bool(own_lab)
        self.lab = lab
        self.box = box
        self.lab.set_joint_positions(self.box.q)
        self.realtime = bool(realtime)
        self._live: Optional[ArmState] = None  # the cycle a stop condition is looking at
        self._wall0, self._sim0 = time.monotonic(), self.box.time_s
        self.errors = errors

    def true_cylinder_pose(self) -> "np.ndarray":
        """SIMULATION ONLY: the 4x4 lab-from-cylinder pose where the holder truly is now (the
        arm's true kinematics, ``sim.arm_accuracy``) while the sensors report ``box.q``."""
        return self.errors.true_cylinder_pose(self.box.q)

    def _pace(self) -> None:
        """With sim.realtime, sleep until wall time has caught up with the simulated clock."""
        if self.realtime:
            lag = (self.box.time_s - self._sim0) - (time.monotonic() - self._wall0)
            if lag > 0:
                time.sleep(lag)

    def read_state(self) -> ArmState:
        return self.box.state()

    def live_state(self) -> tuple[float, "np.ndarray"]:
        """(time s, joint positions rad) of the cycle being evaluated: during ``execute``
        with a stop condition, the cycle the condition is called for (the box commits
        cycles in blocks); otherwise the box's committed state. Sim cameras render this."""
        st = self._live if self._live is not None else self.box.state()
        return st.time_s, st.q

    def set_collision_behavior(self, behavior: CollisionBehavior) -> None:
        self.box.set_collision_behavior(behavior)

    def execute(self, trajectory: JointTrajectory,
                stop_condition: Optional[StopCondition] = None) -> MotionResult:
        wrapped = None
        if stop_condition is not None:
            def wrapped(st: ArmState) -> Optional[str]:
                self._live = st
                return stop_condition(st)
        self.box.start_motion()
        try:
            out = self.box.stream(trajectory.positions, finished=True, stop_condition=wrapped)
        finally:
            self._live = None
            self.lab.set_joint_positions(self.box.q)
            self._pace()
        state = self.box.state()
        if out.status == "finished":
            return MotionResult(True, None, out.consumed, state)
        if out.status == "stopped":
            return MotionResult(False, out.stop_reason, out.consumed, state)
        if out.status == "user_stopped":
            raise UserStopped(out.errors, out.time_s, out.cycle, out.tail, out.detail)
        raise MotionAborted(out.errors, out.time_s, out.cycle, out.tail, out.detail)

    def stop(self) -> None:
        if self.box.mode == RobotMode.MOVE:
            self.box.stop_motion("stop() called")
            self.lab.set_joint_positions(self.box.q)

    def automatic_error_recovery(self) -> None:
        try:
            self.box.automatic_error_recovery()
        except CommandRejected as exc:
            raise RecoveryFailed(str(exc)) from exc
        self.lab.set_joint_positions(self.box.q)
        self._pace()
        st = self.box.state()
        if st.robot_mode != RobotMode.IDLE or st.current_errors:
            raise RecoveryFailed(f"box still in {st.robot_mode.name} with {st.current_errors}")

    def wait(self, duration_s: float) -> None:
        self.box.idle(duration_s)
        self._pace()

    def event_log(self) -> list[str]:
        return list(self.box.events)

    def fault_progress(self) -> FaultProgress:
        return FaultProgress(self.box.time_s, self.box.motion_index + 1,
                             tuple(self.box.restored + self.box.fired))

    def restore_faults(self, progress: FaultProgress) -> None:
        self.box.restore(progress.time_s, progress.motions, list(progress.fired))
        self.lab.set_joint_positions(self.box.q)
        self._wall0, self._sim0 = time.monotonic(), self.box.time_s

    def close(self) -> None:
        if self._own_lab:
            self.lab.close()
