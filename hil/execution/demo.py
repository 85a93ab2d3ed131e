"""The demo motion: a timed multi-segment joint motion streamed through the arm driver.

The arm visits ``demo.waypoints_deg`` one straight, Ruckig-timed segment at a time and holds
still for ``demo.exposure_s`` at each way-point. When the box raises a reflex, the demo
calls automatic error recovery (which leaves the arm slightly off its path), re-times the
interrupted segment from where the arm now is, and completes the remainder.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from drivers.base import ArmDriver
from drivers.config import Scenario
from drivers.errors import MotionAborted
from drivers.robot_model import limits_for
from hil.planning.timing import time_segment

MAX_ATTEMPTS = 3  # tries per segment before the demo gives up


@dataclass(frozen=True)
class DemoReport:
    """What the demo did: way-points reached, reflexes met, and the motion time (s)."""

    segments: int
    reached: int
    reflexes: tuple[str, ...]
    motion_time_s: float
    final_error_rad: float


def run_demo(scenario: Scenario, arm: ArmDriver, out: Callable[[str], None] = print) -> DemoReport:
    """Stream the demo way-points through ``arm``; returns a report, prints progress to ``out``."""
    limits = limits_for(scenario.robot.model)
    waypoints = [np.radians(np.array(w, dtype=float)) for w in scenario.demo.waypoints_deg]
    reflexes: list[str] = []
    reached = 0
    motion_time = 0.0
    for i, target in enumerate(waypoints):
        for attempt in range(1, MAX_ATTEMPTS + 1):
            q = arm.read_state().q
            seg = time_segment(q, target, limits, scenario.speed_factor)
            traj = seg.sample()
            out(f"segment {i + 1}/{len(waypoints)}: {seg.duration_s:.3f} s, "
                f"{traj.n_cycles} cycles, largest joint move {np.abs(target - q).max():.3f} rad"
                + (f" (attempt {attempt})" if attempt > 1 else ""))
            try:
                result = arm.execute(traj)
            except MotionAborted as exc:
                reflexes.append(f"segment {i + 1}: {exc.errors}")
                out(f"  reflex: {exc}")
                # where the arm came to rest, from its state: every driver has one, while the
                # exception's cycle log is the sim box's only (the franka driver gives None)
                rest = arm.read_state().q
                arm.automatic_error_recovery()
                off = float(np.abs(arm.read_state().q - rest).max())
                out(f"  recovered; the arm is {off:.4f} rad (largest joint) from where it came to rest")
                continue
            motion_time += traj.duration_s
            if not result.completed:
                out(f"  stopped: {result.stop_reason}")
                continue
            reached += 1
            arm.wait(scenario.demo.exposure_s)
            break
        else:
            out(f"segment {i + 1}: giving up after {MAX_ATTEMPTS} attempts")
    final_error = float(np.abs(arm.read_state().q - waypoints[-1]).max())
    return DemoReport(len(waypoints), reached, tuple(reflexes), motion_time, final_error)
