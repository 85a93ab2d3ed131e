"""Error flags of the Franka controller box and the exceptions every arm driver raises.

The 41 flag names and their order follow the box's error enum (research_interface/robot/error.h in
libfranka-common), so a flag index here is the index in the FCI state datagram's
``errors`` and ``reflex_reason`` arrays.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable

import numpy as np

#: libfranka's error names in wire order (index = position in the 41 bools).
ERROR_NAMES: tuple[str, ...] = (
    "joint_position_limits_violation",
    "cartesian_position_limits_violation",
    "self_collision_avoidance_violation",
    "joint_velocity_violation",
    "cartesian_velocity_violation",
    "force_control_safety_violation",
    "joint_reflex",
    "cartesian_reflex",
    "max_goal_pose_deviation_violation",
    "max_path_pose_deviation_violation",
    "cartesian_velocity_profile_safety_violation",
    "joint_position_motion_generator_start_pose_invalid",
    "joint_motion_generator_position_limits_violation",
    "joint_motion_generator_velocity_limits_violation",
    "joint_motion_generator_velocity_discontinuity",
    "joint_motion_generator_acceleration_discontinuity",
    "cartesian_position_motion_generator_start_pose_invalid",
    "cartesian_motion_generator_elbow_limit_violation",
    "cartesian_motion_generator_velocity_limits_violation",
    "cartesian_motion_generator_velocity_discontinuity",
    "cartesian_motion_generator_acceleration_discontinuity",
    "cartesian_motion_generator_elbow_sign_inconsistent",
    "cartesian_motion_generator_start_elbow_invalid",
    "force_controller_desired_force_tolerance_violation",
    "start_elbow_sign_inconsistent",
    "communication_constraints_violation",
    "power_limit_violation",
    "cartesian_motion_generator_joint_position_limits_violation",
    "cartesian_motion_generator_joint_velocity_limits_violation",
    "cartesian_motion_generator_joint_velocity_discontinuity",
    "cartesian_motion_generator_joint_acceleration_discontinuity",
    "cartesian_position_motion_generator_invalid_frame",
    "controller_torque_discontinuity",
    "joint_p2p_insufficient_torque_for_planning",
    "tau_j_range_violation",
    "instability_detected",
    "joint_move_in_wrong_direction",
    "cartesian_spline_motion_generator_violation",
    "joint_via_motion_generator_planning_joint_limit_violation",
    "base_acceleration_initialization_timeout",
    "base_acceleration_invalid_reading",
)
assert len(ERROR_NAMES) == 41
ERROR_INDEX: dict[str, int] = {name: i for i, name in enumerate(ERROR_NAMES)}


@dataclass(frozen=True)
class ErrorFlags:
    """An immutable set of the box's error flags (libfranka names)."""

    bits: tuple[bool, ...] = (False,) * 41

    @classmethod
    def of(cls, names: Iterable[str]) -> "ErrorFlags":
        """Flags with exactly ``names`` set; an unknown name raises ValueError."""
        bits = [False] * 41
        for name in names:
            if name not in ERROR_INDEX:
                raise ValueError(f"unknown error flag {name!r}; allowed: {', '.join(ERROR_NAMES)}")
            bits[ERROR_INDEX[name]] = True
        return cls(tuple(bits))

    @classmethod
    def from_array(cls, values: "np.ndarray | Iterable[bool]") -> "ErrorFlags":
        bits = tuple(bool(v) for v in values)
        if len(bits) != 41:
            raise ValueError(f"error flags need 41 values, got {len(bits)}")
        return cls(bits)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(n for n, b in zip(ERROR_NAMES, self.bits, strict=True) if b)

    def __bool__(self) -> bool:
        return any(self.bits)

    def __contains__(self, name: str) -> bool:
        return self.bits[ERROR_INDEX[name]]

    def __or__(self, other: "ErrorFlags") -> "ErrorFlags":
        return ErrorFlags(tuple(a or b for a, b in zip(self.bits, other.bits, strict=True)))

    def __str__(self) -> str:
        return "[" + ", ".join(self.names) + "]" if self else "[]"


NO_ERRORS = ErrorFlags()


class ArmError(Exception):
    """Base of every error an arm driver raises."""


class ConfigurationError(ArmError):
    """A driver cannot be built from the given settings (unknown name, missing host, ...)."""


class CommandRejected(ArmError):
    """The box refused a command, e.g. a motion while in Reflex mode or with errors set.

    ``robot_mode`` is the mode name at the time, ``errors`` the box's current errors.
    """

    def __init__(self, message: str, robot_mode: str, errors: ErrorFlags = NO_ERRORS):
        super().__init__(f"{message} (robot mode {robot_mode}, errors {errors})")
        self.robot_mode = robot_mode
        self.errors = errors


class MotionAborted(ArmError):
    """A motion ended early with an error; libfranka's ControlException.

    Attributes:
        errors: the flags that ended the motion (libfranka's reflex_reason).
        time_s: box time of the first violating cycle, in s.
        cycle: index of that cycle within the motion (0 = first command).
        log: the last cycles of state before the abort where the backend has them (the sim
            box's ``sim.box.CycleLog``), or None (the franka driver): consumers must
            work without it.
        detail: a human-readable explanation (which joint, which value, which limit).
    """

    def __init__(self, errors: ErrorFlags, time_s: float, cycle: int, log: object, detail: str = ""):
        msg = f"motion aborted by reflex! {errors} at t={time_s:.3f} s (cycle {cycle})"
        if detail:
            msg += f": {detail}"
        super().__init__(msg)
        self.errors = errors
        self.time_s = time_s
        self.cycle = cycle
        self.log = log
        self.detail = detail


class UserStopped(MotionAborted):
    """The external activation device (user stop) ended the motion."""


class CommunicationLost(ArmError):
    """The connection to the box is gone (libfranka's NetworkException)."""


class RecoveryFailed(ArmError):
    """Automatic error recovery did not bring the box back to Idle."""


class DetectorError(Exception):
    """An X-ray detector did not deliver an image: its trigger failed or timed out, or what it
    returned is not an image of the expected shape and type. The acquisition journals it and
    stops or goes on as ``run.on_detector_error`` says."""
