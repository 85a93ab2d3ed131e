"""The in-process sim arm driver: the emulated box on a simulated clock, with the pybullet lab."""

from __future__ import annotations

import time
from typing import Optional

from drivers.base import ArmDriver, ArmState, CollisionBehavior, MotionResult, RobotMode, StopCondition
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
        self._wall0, self._sim0 = time.monotonic(), self.box.time_s

    def _pace(self) -> None:
        """With sim.realtime, sleep until wall time has caught up with the simulated clock."""
        if self.realtime:
            lag = (self.box.time_s - self._sim0) - (time.monotonic() - self._wall0)
            if lag > 0:
                time.sleep(lag)

    def read_state(self) -> ArmState:
        return self.box.state()

    def set_collision_behavior(self, behavior: CollisionBehavior) -> None:
        self.box.set_collision_behavior(behavior)

    def execute(self, trajectory: JointTrajectory,
                stop_condition: Optional[StopCondition] = None) -> MotionResult:
        self.box.start_motion()
        try:
            out = self.box.stream(trajectory.positions, finished=True, stop_condition=stop_condition)
        finally:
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

    def close(self) -> None:
        if self._own_lab:
            self.lab.close()
