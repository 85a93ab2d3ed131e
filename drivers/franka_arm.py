"""The arm driver on pylibfranka: a real Panda / FR3 controller box, or our FCI emulator
(``sim.fci_server``), over the Franka Control Interface. Same interface, same exceptions and
flags as the in-process sim driver (``sim.sim_arm``).

``execute`` is libfranka's own pattern: ``start_joint_position_control(JointImpedance)``,
then a readOnce/writeOnce loop that sends one joint position per 1 ms state. The state's
time (its message id) says which box cycle the command is for, so a late read never
stretches the motion in time. The box fills a command that came too late by extrapolating;
``drivers.command_stream.CommandStream`` notices that from the state and returns to the
trajectory along a jerk-limited Ruckig profile instead of jumping back to it (a jump is an
acceleration_discontinuity reflex on the box).

A stop condition that fires, or ``stop()`` from another thread, ends the motion by braking:
the driver streams a Ruckig profile from the box's commanded state (q_d, dq_d, ddq_d) to
rest within the scaled limits, then sends motion_finished (so the arm always ends at rest
on its own commands).

Units: rad, rad/s, s; frames: the robot base.
"""

from __future__ import annotations

import contextlib
import gc
import os
import threading
import time
from typing import Optional

import numpy as np

from drivers.base import ArmDriver, ArmState, CollisionBehavior, MotionResult, RobotMode, StopCondition
from drivers.command_stream import CommandStream, Headroom, box_history, brake_profile, end_state
from drivers.config import DriverConfig, RobotConfig, Scenario
from drivers.errors import (ERROR_NAMES, CommandRejected, CommunicationLost, ConfigurationError, ErrorFlags,
                            MotionAborted, RecoveryFailed, UserStopped)
from drivers.robot_model import limits_for
from drivers.trajectory import JointTrajectory

DT = 0.001


def franka_errors(franka) -> tuple[type[Exception], ...]:
    """Every exception pylibfranka raises: its classes are siblings (ControlException,
    CommandException, NetworkException, ... derive from RuntimeError, not from
    FrankaException), so catching FrankaException alone misses most of them."""
    names = ("FrankaException", "ControlException", "CommandException", "NetworkException",
             "InvalidOperationException", "RealtimeException")
    return tuple(getattr(franka, n) for n in names if hasattr(franka, n))


def _flags(errors) -> ErrorFlags:
    """ErrorFlags of a pylibfranka ``Errors`` object (one bool attribute per libfranka name)."""
    return ErrorFlags(tuple(bool(getattr(errors, n, False)) for n in ERROR_NAMES))


def arm_state(s) -> ArmState:
    """Our ArmState of a pylibfranka ``RobotState``."""
    return ArmState(time_s=float(s.time.to_sec()), q=np.array(s.q, dtype=float), dq=np.array(s.dq, dtype=float),
                    q_d=np.array(s.q_d, dtype=float), tau_ext=np.array(s.tau_ext_hat_filtered, dtype=float),
                    robot_mode=RobotMode(int(s.robot_mode.value)), current_errors=_flags(s.current_errors),
                    last_motion_errors=_flags(s.last_motion_errors),
                    control_command_success_rate=float(s.control_command_success_rate))


def _sched() -> tuple[int, int]:
    """The calling thread's scheduling policy and priority."""
    return os.sched_getscheduler(0), os.sched_getparam(0).sched_priority


def _set_sched(sched: tuple[int, int]) -> None:
    if _sched() != sched:
        os.sched_setscheduler(0, sched[0], os.sched_param(sched[1]))


@contextlib.contextmanager
def _scheduling(during: tuple[int, int]):
    """Run the block in the scheduling class ``during`` (policy, priority), then put the
    calling thread back in its own. A class the process may not take is skipped (the
    control loop then runs at normal priority, as libfranka does with kIgnore)."""
    before = _sched()
    try:
        _set_sched(during)
    except PermissionError:
        pass
    try:
        yield
    finally:
        _set_sched(before)


class FrankaArmDriver(ArmDriver):
    """pylibfranka's ``Robot`` behind the ArmDriver interface.

    Args:
        driver: the ``[driver]`` section: ``host`` (the box's address), ``realtime``
            ("enforce": a real-time kernel is required, as for a real robot; "ignore": for
            the emulator).
        robot: the ``[robot]`` section: ``model`` (limits for braking).
        speed_factor: the fraction of the limits the run's trajectories use.

    ``franka_arm`` (backend ``driver.arm = "franka"``) builds one from a scenario.
    """

    def __init__(self, driver: DriverConfig, robot: RobotConfig, speed_factor: float):
        try:
            import pylibfranka as franka
        except ImportError as exc:  # pragma: no cover - a dependency of the project
            raise ConfigurationError(f"driver.arm = 'franka' needs pylibfranka: {exc}") from exc
        self._franka = franka
        self._errors = franka_errors(franka)
        cfg = driver
        rt = {"enforce": franka.RealtimeConfig.kEnforce, "ignore": franka.RealtimeConfig.kIgnore}[cfg.realtime]
        own = _sched()
        try:
            # libfranka raises this thread to SCHED_FIFO 99 here when the process may (also with
            # kIgnore; as root it may). That class is kept for the control loops only
            # (``execute``); a thread left in it would run the rest of the application in real
            # time, and every process started afterwards (planning and calibration workers, an
            # emulator) would inherit it and could starve the machine.
            try:
                self.robot = franka.Robot(cfg.host, rt)
            finally:
                self._control_sched = _sched()
                _set_sched(own)
        except franka.NetworkException as exc:
            raise CommunicationLost(f"cannot connect to the controller box at {cfg.host}: {exc}") from exc
        except franka.RealtimeException as exc:
            raise ConfigurationError(f"driver.realtime = 'enforce' needs a real-time kernel ({exc}); for the "
                                     f"emulator use driver.realtime = 'ignore'") from exc
        except franka_errors(franka) as exc:
            raise CommunicationLost(f"controller box at {cfg.host}: {type(exc).__name__}: {exc}") from exc
        self.host = cfg.host
        box_limits = limits_for(robot.model)
        self.limits = box_limits.scaled(max(speed_factor, 0.1))
        self.headroom = Headroom.of(box_limits, speed_factor)
        self._stop = threading.Event()
        self._moving = threading.Event()
        self._events: list[str] = []

    # ------------------------------------------------------------------ helpers
    def _note(self, text: str, t: Optional[float] = None) -> None:
        stamp = f"[t={t:9.3f} s] " if t is not None else ""
        self._events.append(stamp + text)

    def _error(self, exc: Exception, cycle: int, last: Optional[ArmState]) -> Exception:
        """The driver exception for a pylibfranka exception raised during a motion."""
        f = self._franka
        st: Optional[ArmState]
        try:
            st = arm_state(self.robot.read_once())
        except self._errors:
            st = last
        msg = str(exc)
        t = st.time_s if st is not None else float("nan")
        if isinstance(exc, f.NetworkException):
            return CommunicationLost(f"lost the controller box at {self.host}: {msg}")
        errors = (st.last_motion_errors | st.current_errors) if st is not None else ErrorFlags()
        if st is not None and st.robot_mode == RobotMode.USER_STOPPED:
            return UserStopped(errors, t, cycle, None, msg)
        return MotionAborted(errors, t, cycle, None, msg)

    # ------------------------------------------------------------------ the interface
    def read_state(self) -> ArmState:
        """The current state. Between motions the client's socket buffer fills with old
        states (read_once returns the oldest at once), so this reads until a read had to
        wait for a new datagram: that one is current."""
        try:
            for _ in range(4096):
                t0 = time.perf_counter()
                s = self.robot.read_once()
                if time.perf_counter() - t0 > 0.0003:
                    break
            return arm_state(s)
        except self._errors as exc:
            raise CommunicationLost(f"read_once: {type(exc).__name__}: {exc}") from exc

    def set_collision_behavior(self, behavior: CollisionBehavior) -> None:
        try:
            self.robot.set_collision_behavior(list(behavior.lower_torque_nominal), list(behavior.upper_torque_nominal),
                                              list(behavior.lower_force_nominal), list(behavior.upper_force_nominal))
        except self._franka.CommandException as exc:
            raise CommandRejected(f"set_collision_behavior: {exc}", self.read_state().robot_mode.name) from exc

    def execute(self, trajectory: JointTrajectory,
                stop_condition: Optional[StopCondition] = None) -> MotionResult:
        # the control loop in the class libfranka chose at construction, and only it
        with _scheduling(self._control_sched):
            return self._execute(trajectory, stop_condition)

    def _execute(self, trajectory: JointTrajectory, stop_condition: Optional[StopCondition]) -> MotionResult:
        f = self._franka
        pos = np.asarray(trajectory.positions, dtype=float)
        self._stop.clear()
        try:
            ctrl = self.robot.start_joint_position_control(f.ControllerMode.JointImpedance)
        except f.CommandException as exc:
            st = self.read_state()
            raise CommandRejected(f"cannot start a motion: {exc}", st.robot_mode.name,
                                  st.current_errors) from exc
        except self._errors as exc:
            raise self._error(exc, 0, None) from exc
        self._moving.set()
        # no garbage-collector pauses inside the 1 kHz loop (a late answer is a missing command)
        gc_was_on = gc.isenabled()
        gc.disable()
        stream = CommandStream(pos, self.headroom)
        cycles, tick0 = 0, None
        last: Optional[ArmState] = None
        reason: Optional[str] = None
        braking = False
        try:
            while True:
                s, _ = ctrl.readOnce()
                tick = int(round(s.time.to_sec() / DT))
                tick0 = tick if tick0 is None else tick0
                cycles = tick - tick0 + 1
                if stop_condition is not None or self._stop.is_set():
                    last = arm_state(s)
                if not braking:
                    if reason is None and self._stop.is_set():
                        reason = "stop() called"
                    if reason is None and stop_condition is not None and last is not None:  # last: set above
                        reason = stop_condition(last)
                    if reason is not None:  # brake from what the box commands now
                        hist = box_history(s.q_d, s.dq_d, s.ddq_d)
                        stream.retarget(brake_profile(*end_state(hist), self.limits), tick, hist)
                        braking = True
                cmd, finished = stream.command(tick, s.q_d, s.dq_d, s.ddq_d)
                jp = f.JointPositions(list(map(float, cmd)))
                jp.motion_finished = bool(finished)
                ctrl.writeOnce(jp)  # with motion_finished, pylibfranka waits for the box's Idle
                if finished:
                    break
        except self._errors as exc:
            failure: Optional[Exception] = exc
        else:
            failure = None
        finally:
            self._moving.clear()
            if gc_was_on:
                gc.enable()
        del ctrl  # release the client's control lock before anything else talks to the box
        if stream.rejoins:
            self._note(f"the box filled missing commands {stream.rejoins} time(s) in this motion; the commands "
                       f"returned to the trajectory jerk-limited", last.time_s if last is not None else None)
        if failure is not None:
            if isinstance(failure, f.ControlException) and "preempted" in str(failure).lower():
                return MotionResult(False, "stop() called", cycles, self.read_state())
            raise self._error(failure, cycles, last) from failure
        final = self.read_state()
        if reason is not None:
            return MotionResult(False, reason, cycles, final)
        return MotionResult(True, None, cycles, final)

    def stop(self) -> None:
        """Brake a running ``execute`` (from another thread) to rest; a no-op otherwise."""
        if self._moving.is_set():
            self._stop.set()

    def automatic_error_recovery(self) -> None:
        try:
            self.robot.automatic_error_recovery()
        except self._errors as exc:
            raise RecoveryFailed(f"automatic_error_recovery: {type(exc).__name__}: {exc}") from exc
        st = self.read_state()
        if st.robot_mode != RobotMode.IDLE or st.current_errors:
            raise RecoveryFailed(f"box still in {st.robot_mode.name} with {st.current_errors}")
        self._note("AutomaticErrorRecovery: recovered", st.time_s)

    def wait(self, duration_s: float) -> None:
        if duration_s < 0:
            raise ValueError(f"duration_s = {duration_s}: must be >= 0")
        time.sleep(duration_s)

    def event_log(self) -> list[str]:
        return list(self._events)

    def close(self) -> None:
        self.robot = None  # type: ignore[assignment]  # the connection released: the driver is done


def franka_arm(scenario: Scenario) -> FrankaArmDriver:
    """Backend ``driver.arm = "franka"``: pylibfranka connected to ``driver.host``."""
    return FrankaArmDriver(scenario.driver, scenario.robot, scenario.speed_factor)
