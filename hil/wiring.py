"""One run's devices, wired from its scenario: the arm driver, the collision monitor over the
depth cameras, the X-ray detector and the calibration pool.

This is the one builder of a run (with the CLI and the acquisition, the only code that sees
the whole scenario). Devices are found by name through ``drivers.registry`` (entry points:
``driver.arm``, ``cameras.backend``, ``detector.backend``); each backend builds its device
from the config sections the device uses.
"""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator, Optional

from drivers.base import ArmDriver
from drivers.config import Scenario
from drivers.registry import LOOPBACK, make_arm, make_cameras, make_detector
from hil.execution.guard import MonitorGuard
from hil.imaging.projections import CalibrationPool, imaging
from safety.monitor import monitor_for

Log = Callable[[str], None]


@dataclass
class RunDevices:
    """What one run drives: ``arm``; ``guard`` (the collision monitor, or None);
    ``detector`` (None: no images); ``pool`` (the calibration workers, or None)."""

    arm: ArmDriver
    guard: Optional[MonitorGuard]
    detector: Any
    pool: Optional[CalibrationPool]


def monitor_guard(scenario: Scenario, arm: ArmDriver, log: Log = print) -> Optional[MonitorGuard]:
    """The collision monitor over the configured depth cameras, or None (no cameras, or
    monitor.enabled = false)."""
    if not scenario.monitor.enabled or scenario.cameras.backend == "none":
        log("collision monitor: off" + ("" if scenario.monitor.enabled else " (monitor.enabled = false)"))
        return None
    cams = make_cameras(scenario, arm)
    log(f"collision monitor: on, {len(cams)} {scenario.cameras.backend} camera(s) at {scenario.cameras.fps:g} fps, "
        f"safety distance {scenario.monitor.safety_distance_m} m")
    return MonitorGuard(monitor_for(scenario), cams, scenario.cameras.fps, scenario.monitor.horizon_s)


def open_detector(scenario: Scenario, arm: ArmDriver, log: Log = print) -> Any:
    """The X-ray detector of ``detector.backend`` (None for "none"). With a real controller
    (``driver.arm = 'franka'`` not on loopback), the simulated detector would image a
    simulated arm, not this one: none is used, and the log says so."""
    cfg = scenario.driver
    if scenario.detector.backend == "sim" and cfg.arm == "franka" and cfg.host not in LOOPBACK:
        log(f"X-ray detector: none (detector.backend = 'sim' images only the simulated arm, and driver.host = "
            f"{cfg.host!r} is a real controller)")
        return None
    return make_detector(scenario, arm)


@contextmanager
def run_devices(scenario: Scenario, run_dir: Path, log: Log = print, monitor: bool = True) -> Iterator[RunDevices]:
    """Open the run's devices (arm, monitor when ``monitor``, detector with its flat fields
    and calibration pool) and close them all at the end, the arm last."""
    with make_arm(scenario) as arm:
        guard = monitor_guard(scenario, arm, log) if monitor else None
        with imaging(scenario, arm, open_detector(scenario, arm, log), run_dir, log) as (detector, pool):
            yield RunDevices(arm, guard, detector, pool)
