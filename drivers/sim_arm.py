"""The in-process sim arm driver: the emulated box on a simulated clock, with the pybullet lab."""

from __future__ import annotations

import time
from typing import Optional

import numpy as np

from drivers.base import (ArmDriver, ArmState, CollisionBehavior, FaultProgress, MotionResult, RobotMode,
                          StopCondition)
from drivers.config import Scenario
from drivers.errors import CommandRejected, MotionAborted, RecoveryFailed, UserStopped
from drivers.trajectory import JointTrajectory


class SimArmDriver(ArmDriver):
    """Drives ``sim.box.ControllerBox`` in-process; time advances only as commands are fed.

    Args:
        scenario: the run's scenario.
        lab: an existing ``sim.lab.Lab``; by default one is built from the scenario.
        record: keep the box's full per-cycle log (tests, short runs).
    """

    def __init__(self, scenario: Scenario, lab=None, record: bool = False):
        from sim.box import ControllerBox
        from sim.lab import Lab

        self._own_lab = lab is None
        self.lab = Lab(scenario) if lab is None else lab
        self.box = ControllerBox(scenario, self.lab, record=record)
        self.lab.set_joint_positions(self.box.q)
        self.realtime = scenario.sim.realtime
        self._live: Optional[ArmState] = None  # the cycle a stop condition is looking at
        self._wall0, self._sim0 = time.monotonic(), self.box.time_s
        from sim.arm_accuracy import ArmErrorModel
        self.errors = ArmErrorModel.from_scenario(scenario)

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
