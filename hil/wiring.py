"""One run's devices, wired from its scenario: the arm driver, the collision monitor over the
depth cameras, the X-ray detector and the calibration pool.

This is the one builder of a run (with the CLI and the acquisition, the only code that sees
the whole scenario), and ``execute_run`` runs one: plan, execute, report. Devices are found by name through ``drivers.registry`` (entry points:
``driver.arm``, ``cameras.backend``, ``detector.backend``); each backend builds its device
from the config sections the device uses.
"""

from __future__ import annotations

import sys
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator, Optional

from drivers.base import ArmDriver
from drivers.config import Scenario
from drivers.registry import LOOPBACK, make_arm, make_cameras, make_detector
from hil.execution.acquisition import Acquisition, RunError, RunSummary
from hil.execution.guard import MonitorGuard
from hil.imaging.projections import CalibrationPool, imaging
from hil.planning.plan_store import PlanFileError, load_plan_file, save_plan_file
from hil.planning.planner import plan_acquisition
from hil.reporting.results import write_run_report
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


def execute_run(scenario: Scenario, run_dir: Path, resume: bool = False) -> Optional[RunSummary]:
    """Plan (or load the cached plan), execute the acquisition into ``run_dir`` and write its
    report; the RunSummary, or None if the run stopped (the report is written either way).
    A usage error (a resume whose overrides change the plan, a device that cannot be built as
    configured) is a RunError with exit code 2."""
    print(f"scenario {scenario.name!r}: {scenario.trajectory.kind} trajectory, {scenario.holder.gripper} gripper, "
          f"driver {scenario.driver.arm}, run directory {run_dir}")
    res = plan_acquisition(scenario)  # the cached plan (verified) or a new one: what is executed
    plan = res.plan
    run_plan = run_dir / "plan.json"
    if resume and run_plan.exists():
        try:
            old = load_plan_file(run_plan)
        except PlanFileError as exc:  # e.g. cut off by a full disk: never executed, replaced below
            print(f"--resume: {run_plan} is damaged and not used ({exc.reason}); "
                  + ("restored it from the plan cache" if res.cached
                     else "no usable cached plan: replanned and rewrote it"))
            old = None
        if old is not None and (old.env_id, old.request_id) != (plan.env_id, plan.request_id):
            raise RunError(f"--resume {run_dir}: the overrides change the plan (environment or request id "
                           f"differs from the run's plan.json); resume with the run's own settings", exit_code=2)
    # the run's copy of the executed plan, written atomically: a full disk leaves the old copy
    # (or none), never a truncated file
    save_plan_file(plan, run_plan)
    planned = sum(s == "planned" for s in plan.status)
    print(f"{'cached' if res.cached else 'new'} plan: {planned}/{len(plan.status)} way-points planned, "
          f"motion {sum(sum(x.durations_s) for x in plan.pieces):.1f} s")
    if planned == 0:  # nothing to execute: say why instead of an empty run that exits 0
        statuses = [str(s) for s in plan.status]
        why = ", ".join(f"{statuses.count(s)} {s}" for s in sorted(set(statuses))) or "the trajectory has no way-points"
        print(f"run stopped: 0 of {len(plan.status)} way-points planned ({why}): the home pose "
              f"(robot.home_deg = {list(scenario.robot.home_deg)}) or the lab makes every way-point unreachable "
              f"(unreachable_ik: no collision-free arm configuration views the sample; unreachable_path: no "
              f"collision-free path, e.g. from a home pose in collision); nothing executed", file=sys.stderr)
        return None
    box_log: list[str] = []
    try:
        with run_devices(scenario, run_dir) as dev:
            try:
                summary = Acquisition(scenario, plan, dev.arm, run_dir, guard=dev.guard, detector=dev.detector,
                                      pool=dev.pool).run(resume=resume)
            finally:
                box_log = dev.arm.event_log()
    except RunError as exc:  # the devices are closed (the calibration pool drained): report what was done
        if exc.exit_code == 2:
            raise
        print(f"run stopped: {exc}", file=sys.stderr)
        write_run_report(run_dir, scenario, plan)
        return None
    finally:
        if box_log:
            with open(run_dir / "box.log", "a") as f:
                f.write("\n".join(box_log) + "\n")
    text = write_run_report(run_dir, scenario, plan)
    print("\n" + text)
    print(f"executed {summary.executed}/{summary.planned} planned way-points, {summary.failed} failed, "
          f"{summary.reflexes} reflex(es); wrote {run_dir}/ (journal.jsonl, plan.json, report.txt, stats.csv, "
          f"coverage.png, box.log)")
    return summary
