"""The arm driver interface: what the application may ask of any arm, sim or real.

Its shape follows libfranka: ``execute`` is one ``start_joint_position_control`` plus a
readOnce/writeOnce loop that streams one joint position command per 1 ms cycle; failures
raise ``drivers.errors`` exceptions carrying the box's flags, never a bare bool.
"""

from __future__ import annotations

import enum
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np

from drivers.errors import NO_ERRORS, ErrorFlags
from drivers.trajectory import JointTrajectory


class RobotMode(enum.IntEnum):
    """The box's robot mode, numbered as in the FCI state datagram."""

    OTHER = 0
    IDLE = 1
    MOVE = 2
    GUIDING = 3
    REFLEX = 4
    USER_STOPPED = 5
    AUTOMATIC_ERROR_RECOVERY = 6


@dataclass(frozen=True)
class ArmState:
    """One reading of the arm.

    Attributes:
        time_s: box time, s (the box's 1 kHz tick / 1000; the same clock as images).
        q: measured joint positions, rad, J1..J7.
        dq: measured joint velocities, rad/s.
        q_d: last commanded (desired) joint positions, rad.
        tau_ext: estimated external joint torques, Nm.
        robot_mode: the box's mode.
        current_errors: flags set now (cleared by automatic error recovery).
        last_motion_errors: flags that ended the last motion (libfranka's reflex_reason).
        control_command_success_rate: fraction of the last 100 cycles with a command.
    """

    time_s: float
    q: np.ndarray
    dq: np.ndarray
    q_d: np.ndarray
    tau_ext: np.ndarray
    robot_mode: RobotMode
    current_errors: ErrorFlags = NO_ERRORS
    last_motion_errors: ErrorFlags = NO_ERRORS
    control_command_success_rate: float = 1.0


#: A per-cycle stop condition: given the state after a cycle, return a reason (str) to
#: brake to a stop, or None to continue.
StopCondition = Callable[[ArmState], Optional[str]]


@dataclass(frozen=True)
class MotionResult:
    """How a motion that raised no error ended.

    Attributes:
        completed: True if every command was sent and the arm came to rest at the last one.
        stop_reason: the stop condition's reason, or "stop() called", when not completed.
        cycles: commands consumed, including the braking cycles.
        final_state: the state at rest after the motion.
    """

    completed: bool
    stop_reason: Optional[str]
    cycles: int
    final_state: ArmState


@dataclass(frozen=True)
class CollisionBehavior:
    """Contact and collision thresholds, as libfranka's set_collision_behavior.

    Above a ``lower`` threshold the box flags contact; above an ``upper`` one it raises a
    reflex. Torques in Nm (7, J1..J7), forces and moments in N and Nm (6: x, y, z, rx,
    ry, rz in the base frame). The ``acceleration`` thresholds apply while the
    commanded motion accelerates, the ``nominal`` ones otherwise.
    """

    lower_torque_acceleration: tuple[float, ...]
    upper_torque_acceleration: tuple[float, ...]
    lower_torque_nominal: tuple[float, ...]
    upper_torque_nominal: tuple[float, ...]
    lower_force_acceleration: tuple[float, ...]
    upper_force_acceleration: tuple[float, ...]
    lower_force_nominal: tuple[float, ...]
    upper_force_nominal: tuple[float, ...]

    def __post_init__(self) -> None:
        for name in ("lower_torque_acceleration", "upper_torque_acceleration",
                     "lower_torque_nominal", "upper_torque_nominal"):
            v = getattr(self, name)
            if len(v) != 7 or any(not np.isfinite(x) or x <= 0 for x in v):
                raise ValueError(f"{name} must be 7 positive Nm values, got {v}")
        for name in ("lower_force_acceleration", "upper_force_acceleration",
                     "lower_force_nominal", "upper_force_nominal"):
            v = getattr(self, name)
            if len(v) != 6 or any(not np.isfinite(x) or x <= 0 for x in v):
                raise ValueError(f"{name} must be 6 positive N/Nm values, got {v}")

    @classmethod
    def uniform(cls, torque_nm: "tuple[float, ...]", force: "tuple[float, ...]") -> "CollisionBehavior":
        """The same thresholds for lower/upper and acceleration/nominal (libfranka's short form)."""
        t, f = tuple(float(x) for x in torque_nm), tuple(float(x) for x in force)
        return cls(t, t, t, t, f, f, f, f)


@dataclass(frozen=True)
class FiredFault:
    """A scheduled fault that took effect: its schedule index, kind, the box time it was due
    and the box time it acted (s; later than due when it fell where it cannot act), and what
    it did."""

    index: int
    kind: str
    due_s: float
    fired_s: float
    detail: str


@dataclass(frozen=True)
class FaultProgress:
    """Where a simulated box's fault schedule stands: its clock (s), the motions it has
    started, and the faults that have fired. A resumed run hands it back, so no fault acts
    twice and the schedule goes on from the same clock and motion count."""

    time_s: float
    motions: int
    fired: "tuple[FiredFault, ...]" = ()


class ArmDriver(ABC):
    """A 7-joint arm streamed at 1 kHz through a Franka-like controller box."""

    @abstractmethod
    def read_state(self) -> ArmState:
        """The current state of the arm."""

    @abstractmethod
    def set_collision_behavior(self, behavior: CollisionBehavior) -> None:
        """Set the contact and reflex thresholds. Raises CommandRejected while moving."""

    @abstractmethod
    def execute(self, trajectory: JointTrajectory,
                stop_condition: Optional[StopCondition] = None) -> MotionResult:
        """Stream ``trajectory`` one row per 1 ms cycle and wait until the arm is at rest.

        Row 0 must equal the current joint positions (the box checks the start pose).
        ``stop_condition`` is called with the state after every cycle; when it returns a
        reason the arm brakes to rest and the result says why. Raises MotionAborted (with
        the box's flags and the last cycles of state) when the box ends the motion, and
        CommandRejected when the motion cannot start (Reflex mode, errors set).
        """

    @abstractmethod
    def stop(self) -> None:
        """Brake the arm to rest within its limits; a no-op when it is not moving."""

    @abstractmethod
    def automatic_error_recovery(self) -> None:
        """Clear the box's errors and return to Idle (the arm moves slightly, as on a real box).

        Raises RecoveryFailed if the box cannot recover.
        """

    @abstractmethod
    def wait(self, duration_s: float) -> None:
        """Hold still for ``duration_s`` seconds (an exposure). Simulated clocks skip it."""

    def event_log(self) -> list[str]:
        """Time-stamped lines of what the box did (modes, reflexes, recoveries), where the
        backend can see them; the default has none."""
        return []

    def fault_progress(self) -> "Optional[FaultProgress]":
        """A simulated box's scheduled faults (``[[faults]]``): clock, motions started and the
        faults that fired, for the journal. None where nothing is scheduled (a real box)."""
        return None

    def restore_faults(self, progress: FaultProgress) -> None:
        """Continue a killed run's fault schedule (``hil run --resume``): the clock and motion
        count go on from ``progress`` and its fired faults do not act again. A backend with
        no schedule ignores it."""
        return None

    def close(self) -> None:
        """Release the connection; the default does nothing."""
        return None

    def __enter__(self) -> "ArmDriver":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
