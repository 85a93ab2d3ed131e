"""Our acquisitions in a lab's own control system: the arm as an ophyd device, and a Bluesky
plan that moves it through one of our plans and triggers and reads the lab's detector at
every way-point.

    from bluesky import RunEngine
    from hil.lab_control import acquisition_plan, lab_run

    RE = RunEngine({})
    RE.subscribe(my_catalog_writer)                       # the lab's document consumer
    with lab_run("configs/lab.toml", "runs/lab-1") as arm: # plans (or loads the cached plan)
        RE(acquisition_plan(arm, my_detector))            # any ophyd detector

``lab_run`` opens the arm driver the scenario names (sim, or franka), the planning scene
and our journal in the run directory, and yields an ``ArmDevice``. Setting the device to a
way-point index moves the arm there along the plan (or a live plan after a recovery), as
``hil run`` does: a reflex on the way is journaled, recovered from inside the device and
the arm sent home; the device's readings then say ``reached = False``, and the plan takes
no image there. The readings are the way-point, the commanded and measured joints (rad),
the sample pose the joint sensors report (4x4 lab-from-cylinder, row-major), the box's mode
and the count of reflexes.

``acquisition_plan`` emits one Bluesky run: a start document with the scenario, the plan's
ids and the run directory, one ``primary`` event per reached way-point with the detector's
reading and the arm's, and a stop document. Each event's image is also written to the run
directory (``projections/proj_NNNNN.tif``) and journaled, so the run directory holds what
``hil run`` would: our journal stays the crash-safe record, and a resumed plan
(``lab_run(..., resume=True)``) skips the way-points the journal already has. A detector
that fails or does not finish within ``detector.ophyd_timeout_s`` is journaled
(``detector_error``) and ends the Bluesky run with that error (exit status ``fail`` in its
stop document); re-running with ``resume=True`` exposes that way-point again.
"""

from __future__ import annotations

import threading
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator, Mapping, Optional

import numpy as np
from ophyd import Component as Cpt
from ophyd import Device, Signal
from ophyd.status import DeviceStatus

from drivers.config import Scenario, load_scenario
from drivers.detector import ConeBeamGeometry, Exposure
from drivers.errors import DetectorError, MotionAborted
from drivers.ophyd_detector import as_counts
from hil.common.journal import Journal, read_journal
from hil.execution.acquisition import Acquisition, NoPath, RunError, recorded_waypoints


class ArmDevice(Device):
    """Our arm as a settable ophyd device (see the module docstring). Built by ``lab_run``."""

    waypoint = Cpt(Signal, value=-1, kind="hinted")
    reached = Cpt(Signal, value=False, kind="normal")
    q_cmd = Cpt(Signal, value=np.zeros(7), kind="normal")
    q_meas = Cpt(Signal, value=np.zeros(7), kind="normal")
    reported_pose = Cpt(Signal, value=np.full(16, np.nan), kind="normal")
    robot_mode = Cpt(Signal, value="", kind="normal")
    reflexes = Cpt(Signal, value=0, kind="normal")

    def __init__(self, acquisition: Acquisition, journal: Journal, *, name: str = "arm", **kwargs: Any):
        super().__init__(name=name, **kwargs)
        self.acquisition, self.journal = acquisition, journal
        self.calibration = CalibrationReading(name="calibration")
        self._scenario_detector_of: Any = lambda: None
        self.calibrations_sent = {int(r["exposure"]) for r in read_journal(journal.path) if r["type"] == "calibration"}
        self._lock = threading.Lock()
        self._refresh(-1, False, np.full(7, np.nan))

    def scenario_detector(self, name: str = "xray") -> "ScenarioDetector":
        """The scenario's own detector backend (``detector.backend``, e.g. "sim") as an ophyd
        detector that exposes at this arm's pose."""
        det = self._scenario_detector_of()
        if det is None:
            raise ValueError("detector.backend = 'none': the scenario has no detector to wrap")
        return ScenarioDetector(det, self, name=name)

    # -------------------------------------------------------------- what is left
    def remaining(self) -> list[int]:
        """The plan's way-points (in its order) the journal does not have yet."""
        done = recorded_waypoints(read_journal(self.journal.path))
        return [int(i) for i in self.acquisition.plan.order if int(i) not in done]

    # -------------------------------------------------------------- moving
    def set(self, value: Any) -> DeviceStatus:
        """Move to way-point ``value`` (an int index of the plan) or to a joint configuration
        (7 values, rad, along a live plan). The status finishes when the arm is at rest:
        there, or home after a recovery (``reached`` False); it fails on anything else."""
        status = DeviceStatus(self)

        def go() -> None:
            try:
                with self._lock:
                    self._go(value)
            except Exception as exc:  # noqa: BLE001 - the status carries it to the RunEngine
                status.set_exception(exc)
            else:
                status.set_finished()

        threading.Thread(target=go, name=f"{self.name}-move", daemon=True).start()
        return status

    def _go(self, value: Any) -> None:
        acq, journal = self.acquisition, self.journal
        if np.ndim(value) == 0:
            wp = int(value)
            if not 0 <= wp < len(acq.plan.q):
                raise ValueError(f"way-point {wp}: the plan has way-points 0..{len(acq.plan.q) - 1}")
            target = np.asarray(acq.plan.q[wp], dtype=float)
        else:
            wp, target = -1, np.asarray(value, dtype=float).reshape(7)
        try:
            acq._move_to(journal, wp, target, None)
        except NoPath:
            if wp >= 0:
                journal.write("failed", waypoint=wp, reason="no path from the current pose")
            self._refresh(wp, False, target)
            return
        except MotionAborted as exc:
            acq._journal_reflex(journal, wp, exc)
            self.reflexes.put(int(self.reflexes.get()) + 1)
            acq._return_home(journal, wp)  # recovers, goes home, journals the way-point failed
            self._refresh(wp, False, target)
            return
        self._refresh(wp, True, target)

    def _refresh(self, wp: int, reached: bool, q_cmd: np.ndarray) -> None:
        st = self.acquisition.arm.read_state()
        self.waypoint.put(wp)
        self.reached.put(bool(reached))
        self.q_cmd.put(np.asarray(q_cmd, dtype=float))
        self.q_meas.put(np.asarray(st.q, dtype=float))
        self.reported_pose.put(self.acquisition.kin.cylinder_pose(st.q).reshape(16))
        self.robot_mode.put(st.robot_mode.name)

    # -------------------------------------------------------------- the record
    def record_image(self, wp: int, image: np.ndarray, metadata: dict) -> dict:
        """Write and journal the image the plan read at way-point ``wp`` (as ``hil run``
        does); returns the journal record."""
        acq = self.acquisition
        fields = acq.exposure_fields(wp, homing=False)
        st = acq.arm.read_state()
        exp = Exposure(as_counts(image, f"the image read at way-point {wp}"), st.time_s, acq.scenario.detector.binning,
                       acq.scenario.run.exposure_s, acq.kin.cylinder_pose(st.q), acq._next_exposure, metadata)
        return acq.record_exposure(self.journal, fields, exp)

    def record_detector_error(self, wp: int, exc: BaseException) -> None:
        acq = self.acquisition
        self.journal.write("detector_error", waypoint=wp, homing=False, exposure=acq._next_exposure,
                           time_s=acq.arm.read_state().time_s, error=f"{type(exc).__name__}: {exc}",
                           policy="stop", motions=acq._motions)


class ScenarioDetector(Device):
    """The scenario's own detector backend (``detector.backend``, e.g. the simulated flat
    panel) as an ophyd detector, so a RunEngine can run against the whole simulated lab:
    a trigger exposes at the arm's current pose (``ArmDevice``), ``image`` holds the image.
    Built by ``lab_run(..., detector=True)``."""

    image = Cpt(Signal, value=np.zeros((0, 0), dtype=np.uint16), kind="normal")
    exposure = Cpt(Signal, value=-1, kind="normal")

    def __init__(self, detector: Any, arm: "ArmDevice", *, name: str = "xray", **kwargs: Any):
        super().__init__(name=name, **kwargs)
        self.detector, self.arm = detector, arm

    def trigger(self) -> DeviceStatus:
        status = DeviceStatus(self)
        acq = self.arm.acquisition
        try:
            st = acq.arm.read_state()
            exp = self.detector.expose(st.time_s, acq.kin.cylinder_pose(st.q), acq.scenario.run.exposure_s,
                                       index=acq._next_exposure)
            self.image.put(exp.image)
            self.exposure.put(exp.index)
        except Exception as exc:  # noqa: BLE001 - the status carries it to the RunEngine
            status.set_exception(exc)
        else:
            status.set_finished()
        return status


def _image_of(reading: Mapping[str, Any]) -> tuple[str, np.ndarray]:
    for key, val in reading.items():
        if np.ndim(val.get("value")) == 2:
            return key, np.asarray(val["value"])
    raise DetectorError(f"the detector's reading has no 2-D image (keys: {', '.join(reading)})")


class CalibrationReading(Device):
    """One image's calibrated geometry, the event of stream ``calibration``: the exposure and
    its way-point, whether the helix calibration succeeded (and why not), the calibrated pose
    (4x4 lab-from-cylinder, row-major; the reported one where it failed) and its reprojection
    RMS, px. With the detector's static geometry in the start document, it is the image's
    projection geometry."""

    exposure = Cpt(Signal, value=-1, kind="hinted")
    waypoint = Cpt(Signal, value=-1, kind="normal")
    ok = Cpt(Signal, value=False, kind="normal")
    reason = Cpt(Signal, value="", kind="normal")
    pose = Cpt(Signal, value=np.full(16, np.nan), kind="normal")
    rms_px = Cpt(Signal, value=float("nan"), kind="normal")

    def put_record(self, rec: dict, waypoint: int) -> None:
        self.exposure.put(int(rec["exposure"]))
        self.waypoint.put(int(waypoint))
        self.ok.put(bool(rec["ok"]))
        self.reason.put(str(rec.get("reason") or ""))
        self.pose.put(np.asarray(rec["pose"], dtype=float).reshape(16))
        rms = rec.get("rms_px")
        self.rms_px.put(float("nan") if rms is None else float(rms))


def acquisition_plan(arm: ArmDevice, detector: Any, *, timeout_s: Optional[float] = None,
                     md: Optional[dict] = None) -> Any:
    """The Bluesky plan of one acquisition (see the module docstring): every way-point the
    journal does not have yet, in the plan's order. ``timeout_s``: how long a trigger may take
    (default ``detector.ophyd_timeout_s``)."""
    import bluesky.plan_stubs as bps
    import bluesky.preprocessors as bpp

    acq = arm.acquisition
    timeout = acq.scenario.detector.ophyd_timeout_s if timeout_s is None else float(timeout_s)
    todo = arm.remaining()
    meta = {"plan_name": "hil_acquisition", "scenario": acq.scenario.name, "trajectory": acq.scenario.trajectory.kind,
            "env_id": acq.plan.env_id, "request_id": acq.plan.request_id, "run_dir": str(acq.run_dir),
            "planned": len(acq.plan.order), "remaining": len(todo), "detectors": [detector.name],
            "motors": [arm.name], "hints": {"dimensions": [([arm.waypoint.name], "primary")]}}
    g = ConeBeamGeometry.from_lab(acq.scenario.lab, acq.scenario.detector.binning)
    meta["detector_geometry"] = {"frame": "lab, m", "source_m": g.source_m.tolist(),
                                 "detector_centre_m": g.detector_centre_m.tolist(), "u_m": g.u_m.tolist(),
                                 "v_m": g.v_m.tolist(), "cols": g.cols, "rows": g.rows}
    meta.update(md or {})

    @bpp.run_decorator(md=meta)
    def inner() -> Any:
        for wp in todo:
            yield from bps.mv(arm, wp)
            if not arm.reached.get():
                continue
            yield from bps.trigger(detector, group="detector")
            try:
                yield from bps.wait("detector", timeout=timeout)
            except Exception as exc:
                arm.record_detector_error(wp, exc)
                raise DetectorError(f"detector {detector.name!r} at way-point {wp}: {type(exc).__name__}: {exc} "
                                    f"(timeout {timeout:g} s); re-run with resume=True to continue") from exc
            yield from bps.create("primary")
            reading = yield from bps.read(detector)
            yield from bps.read(arm)
            yield from bps.save()
            key, image = _image_of(reading)
            arm.record_image(wp, image, {"device": detector.name, "image_key": key})
        if acq.pool is not None:  # the calibrated geometry of every image, as stream "calibration"
            while acq.pool.pending:
                acq._journal_calibrations(arm.journal, wait=True)
            acq._journal_calibrations(arm.journal)
            cal, records = arm.calibration, read_journal(arm.journal.path)
            waypoint_of = {int(r["exposure"]): int(r["waypoint"]) for r in records
                           if r["type"] == "exposure" and "exposure" in r}
            for rec in records:
                if rec["type"] == "calibration" and int(rec["exposure"]) not in arm.calibrations_sent:
                    cal.put_record(rec, waypoint_of.get(int(rec["exposure"]), -1))
                    yield from bps.create("calibration")
                    yield from bps.read(cal)
                    yield from bps.save()
                    arm.calibrations_sent.add(int(rec["exposure"]))
        arm.journal.write("done", planned=len(acq.plan.order), executed=sum(
            1 for r in read_journal(arm.journal.path) if r["type"] == "exposure" and r.get("use")), source="bluesky")

    return (yield from inner())


@contextmanager
def lab_run(scenario: "Scenario | str | Path", run_dir: "str | Path", *, resume: bool = False,
            overrides: tuple[str, ...] = ()) -> Iterator[ArmDevice]:
    """Open one acquisition for a RunEngine (see the module docstring): plan it (or load the
    cached plan), open the scenario's arm, the run directory and its journal, and the
    calibration pool (``calibration.enabled``; the lab's static detector geometry at
    ``detector.binning``); yield the arm device; close everything at the end. ``resume``:
    continue the run in ``run_dir``. ``arm.scenario_detector()`` gives the scenario's own
    detector backend as an ophyd device."""
    from drivers.registry import make_arm, make_detector
    from hil.imaging.projections import CalibrationPool, save_geometry
    from hil.planning.planner import plan_acquisition
    from hil.planning.plan_store import save_plan_file

    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario, overrides)
    run_dir = Path(run_dir)
    records = read_journal(run_dir / "journal.jsonl")
    if records and not resume:
        raise RunError(f"{run_dir} already holds a run (journal.jsonl): pass resume=True to continue it, "
                       "or give a new run directory", exit_code=2)
    plan = plan_acquisition(sc).plan
    for r in records:
        if r["type"] == "start" and (r.get("env_id"), r.get("request_id")) != (plan.env_id, plan.request_id):
            raise RunError(f"{run_dir} belongs to another plan: it cannot be resumed with this scenario", exit_code=2)
    run_dir.mkdir(parents=True, exist_ok=True)
    save_plan_file(plan, run_dir / "plan.json")
    with make_arm(sc) as arm_driver:
        acq = Acquisition(sc, plan, arm_driver, run_dir, progress=False)
        acq._next_exposure = 1 + max((int(r["exposure"]) for r in records if r["type"] == "exposure"
                                      and "exposure" in r), default=-1)
        geometry = ConeBeamGeometry.from_lab(sc.lab, sc.detector.binning)
        save_geometry(run_dir, geometry)
        pool = CalibrationPool(sc, geometry, run_dir) if sc.calibration.enabled else None
        acq.pool = pool
        try:
            with Journal(run_dir / "journal.jsonl") as journal:
                journal.write("start", scenario=sc.name, env_id=plan.env_id, request_id=plan.request_id,
                              resumed=resume, remaining=None, time_s=arm_driver.read_state().time_s,
                              motions=0, source="bluesky")
                dev = ArmDevice(acq, journal)
                dev._scenario_detector_of = lambda: make_detector(sc, arm_driver)
                yield dev
        finally:
            if pool is not None:
                pool.close()
