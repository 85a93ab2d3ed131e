"""A run's statistics, coverage map and calibrated geometry, from its plan and journal.

Calibrated geometry (``geometry/`` in the run directory), for the views fit for
reconstruction: way-point exposures (not homing) whose calibration succeeded, in exposure
order. The reconstruction (object) frame is the SAMPLE frame: the holder's cylinder frame
moved along its axis to the sample centre (``holder_frames(...)['sample_centre']``), so the
sample's reconstruction is centred on the origin; millimetres.

* ``views.csv``: every exposure, one row: exposure, image, waypoint, homing, use,
  calibrated, reason, detected, rejected, matched, rms_px, predicted_px, and the 3x4 projection matrix
  (p00..p23, row-major; object mm -> homogeneous (col, row) pixels; empty if not calibrated).
* ``usable.txt``: the image names of the views fit for reconstruction, one a line; the rows
  of the next three files follow this order.
* ``projection_matrices.txt``: one 3x4 matrix a line (12 numbers, row-major).
* ``astra_cone_vec.txt``: ASTRA ``cone_vec`` rows (12 numbers, object mm).
* ``rtk_geometry.xml``: RTK ThreeDCircularProjectionGeometry.

Conventions of the three forms: ``hil.imaging.geometry_export``.

Every file here (and report.txt, stats.csv, coverage.png) is written atomically
(``hil.common.atomic``): a kill or a full disk leaves the previous version, never half a file.
Journal numbers that are ``null`` (non-finite when written) are read as NaN.
"""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Optional

import numpy as np

from drivers.config import Scenario
from hil.common.atomic import atomic_open, atomic_path, atomic_write_text
from hil.common.journal import read_journal
from hil.imaging.geometry_export import astra_cone_vec, projection_matrix, write_rtk_geometry
from hil.imaging.projections import load_geometry
from hil.imaging.records import calibrated_count, calibrations, image_exposures, lab_from_object, usable_exposures
from hil.planning.plan_store import Plan
from hil.reporting.report import PAPER_ROWS, StatsRow, coverage_map, reachability_table, write_csv


def _num(x) -> float:
    """A journal number as float: NaN for a missing one or ``null`` (the journal writes
    non-finite numbers as null)."""
    return float("nan") if x is None else float(x)


def waypoint_outcomes(plan: Plan, records: list[dict]) -> np.ndarray:
    """Per way-point: "executed" (imaged), "failed" (planned, lost to a reflex),
    "pending" (planned, not yet visited), "not_selected" (reachable, not chosen by view
    selection) or "unreachable" (no plan)."""
    out = np.array([{"planned": "pending", "not_selected": "not_selected"}.get(s, "unreachable") for s in plan.status],
                   dtype=object)
    for r in records:
        if r["type"] == "exposure" and r.get("use") and not r.get("homing"):
            out[int(r["waypoint"])] = "executed"
        elif r["type"] == "failed":
            out[int(r["waypoint"])] = "failed"
    return out


def stats_row(scenario: Scenario, plan: Plan, outcomes: "np.ndarray | None",
              calibrated: Optional[int] = None) -> StatsRow:
    planned = int(sum(s == "planned" for s in plan.status))
    executed = None if outcomes is None else int(np.sum(outcomes == "executed"))
    return StatsRow(gripper=scenario.holder.gripper, trajectory=scenario.trajectory.kind,
                    variant=scenario.planning.scene, potential=len(plan.status), planned=planned,
                    executed=executed, calibrated=calibrated if executed is not None else None)


def write_geometry(run_dir: Path, scenario: Scenario, records: list[dict], geometry) -> list[dict]:
    """Write ``geometry/`` (see the module docstring); returns the usable exposure records."""
    out = Path(run_dir) / "geometry"
    out.mkdir(parents=True, exist_ok=True)
    cal = calibrations(records)
    usable, mats, vecs, views = usable_exposures(records), [], [], []
    usable_ids = {int(r["exposure"]) for r in usable}
    header = ["exposure", "image", "waypoint", "homing", "use", "calibrated", "reason", "detected", "rejected",
              "matched", "rms_px", "predicted_px"] + [f"p{i}{j}" for i in range(3) for j in range(4)]
    rows = [header]
    for r in image_exposures(records):
        c = cal.get(int(r["exposure"]))
        ok = bool(c and c["ok"])
        p = None
        if ok and c is not None:
            obj = lab_from_object(scenario.payload, np.asarray(c["pose"]))
            p = projection_matrix(geometry, obj)
            if int(r["exposure"]) in usable_ids:
                mats.append(p.ravel())
                vecs.append(astra_cone_vec(geometry, obj))
                views.append((geometry, obj))
        rows.append([r["exposure"], r["image"], r["waypoint"], int(bool(r.get("homing"))), int(bool(r.get("use"))),
                     int(ok), "" if c is None else ("" if ok else c["reason"]),
                     "" if c is None else c["detected"], "" if c is None else c["rejected"],
                     "" if c is None else c["matched"], "" if c is None else f"{_num(c.get('rms_px')):.4f}",
                     "" if c is None else f"{_num(c.get('predicted_px')):.4f}"]
                    + ([f"{v:.10g}" for v in p.ravel()] if p is not None else [""] * 12))
    # every file atomically (hil.common.atomic): a full disk or a kill never leaves half a file
    with atomic_open(out / "views.csv", "w", newline="") as f:
        csv.writer(f).writerows(rows)
    atomic_write_text(out / "usable.txt", "".join(f"{r['image']}\n" for r in usable))
    with atomic_path(out / "projection_matrices.txt") as tmp:
        np.savetxt(tmp, np.array(mats).reshape(-1, 12), fmt="%.10g",
                   header="3x4 projection matrices (row-major), object (sample) frame mm -> homogeneous (col, row) "
                          "px; one view per line, in the order of usable.txt")
    with atomic_path(out / "astra_cone_vec.txt") as tmp:
        np.savetxt(tmp, np.array(vecs).reshape(-1, 12), fmt="%.10g",
                   header="ASTRA cone_vec: srcX srcY srcZ dX dY dZ uX uY uZ vX vY vZ, object (sample) frame mm; "
                          "order of usable.txt")
    if views:  # RTK cannot read an empty geometry: none without a calibrated view
        with atomic_path(out / "rtk_geometry.xml") as tmp:
            write_rtk_geometry(tmp, views)
    else:
        (out / "rtk_geometry.xml").unlink(missing_ok=True)  # a stale one would contradict usable.txt
    return usable


def calibration_text(scenario: Scenario, records: list[dict], geometry) -> str:
    """Calibration statistics of the run's images: counts, reasons of failures, segmentation
    and fit numbers, times; and, where the simulator recorded the truth, the accuracy."""
    # local: cv2 only for a run with images (every `hil run` and `hil report` loads this module)
    from hil.imaging.calibration import (HelixCalibrator, failure_kind, pose_error, reprojection_error_px,
                                 sample_volume_points)

    cal = calibrations(records)
    exps = image_exposures(records)
    if not exps:
        return ""
    done = [(r, cal[int(r["exposure"])]) for r in exps if int(r["exposure"]) in cal]
    ok = [(r, c) for r, c in done if c["ok"]]
    homing = [c for r, c in done if r.get("homing")]
    lines = [f"calibration: {len(ok) - sum(c['ok'] for c in homing)} of {len(done) - len(homing)} way-point images "
             f"and {sum(c['ok'] for c in homing)} of {len(homing)} homing images calibrated"
             + (f", {len(exps) - len(done)} not calibrated yet" if len(exps) > len(done) else "")
             + f"; false-positive rejection {'on' if scenario.calibration.reject_false_positives else 'OFF'}"]
    if done:
        med = lambda key: float(np.median([c[key] for _, c in done]))  # noqa: E731
        lines.append(f"  per image (median): {med('detected'):.0f} circle candidates, {med('rejected'):.0f} rejected "
                     f"as false positives, {med('matched'):.0f} spheres matched")
        if ok:
            pred = [_num(c.get("predicted_px")) for _, c in ok]
            rms = [_num(c["rms_px"]) for _, c in ok]
            lines.append(f"  RMS residual of the calibrated: median {np.median(rms):.3f} px; "
                         f"their predicted reprojection error of the sample volume: median {np.nanmedian(pred):.3f} px")
        ms = [sum(c["times_ms"].values()) for _, c in done if c["times_ms"]]
        if ms:
            lines.append(f"  time per image: median {np.median(ms):.1f} ms (segment + match + optimise, one core)")
        reasons: dict[str, int] = {}
        for _, c in done:
            if not c["ok"]:
                key = failure_kind(c["reason"])
                key = "RMS residual above calibration.max_rms_px" if "max_rms_px" in key else key
                reasons[key] = reasons.get(key, 0) + 1
        for k, n in sorted(reasons.items(), key=lambda kv: -kv[1]):
            lines.append(f"  failed: {n} x {k}")
    truth = [(r, c) for r, c in ok if "sim_true_pose" in r]
    if truth and geometry is not None:
        calib = HelixCalibrator.from_scenario(scenario, geometry)
        p = geometry.projection_matrix()
        pts = sample_volume_points(scenario)
        centre = calib.helix.mean(axis=0)
        err, err0, across, along, rot = [], [], [], [], []
        for r, c in truth:
            t = np.asarray(r["sim_true_pose"])
            err.append(reprojection_error_px(p, np.asarray(c["pose"]), t, pts).max())
            err0.append(reprojection_error_px(p, np.asarray(r["reported_pose"]), t, pts).max())
            e = pose_error(np.asarray(c["pose"]), t, geometry.source_m, centre)
            across.append(e["across_m"] * 1e3)
            along.append(abs(e["along_m"]) * 1e3)
            rot.append(np.degrees(e["rotation_rad"]))
        q = lambda a: f"median {np.median(a):.3f}, p95 {np.percentile(a, 95):.3f}"  # noqa: E731
        lines += ["  accuracy against the simulator's true pose (calibrated images):",
                  f"    reprojection of the sample volume, worst of 27 points per view (px): {q(err)}"
                  f"  [sensor pose: {q(err0)}]",
                  f"    helix-centre error across the beam (mm): {q(across)}",
                  f"    helix-centre error along the beam (mm, weakly observable in one view): {q(along)}",
                  f"    rotation error (deg): {q(rot)}"]
    return "\n".join(lines) + "\n"


def lon_lat(directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    d = np.asarray(directions, dtype=float)
    return np.arctan2(d[:, 1], d[:, 0]), np.arcsin(np.clip(d[:, 2], -1.0, 1.0))


def write_run_report(run_dir: Path, scenario: Scenario, plan: Plan) -> str:
    """Write report.txt, stats.csv and coverage.png into ``run_dir``; returns the text."""
    run_dir = Path(run_dir)
    records = read_journal(run_dir / "journal.jsonl")
    outcomes = waypoint_outcomes(plan, records)
    geometry = load_geometry(run_dir)
    if geometry is not None and image_exposures(records):
        write_geometry(run_dir, scenario, records, geometry)
    row = stats_row(scenario, plan, outcomes, calibrated_count(records))
    reflexes = sum(1 for r in records if r["type"] == "reflex")
    homing = sum(1 for r in records if r["type"] == "exposure" and r.get("homing"))
    text = ("This run, next to the paper's four experiments (Pekel et al.; column '(paper)'):\n\n"
            + reachability_table([row, *PAPER_ROWS]))
    text += (f"\n\nreflexes: {reflexes}, homing exposures (not for use): {homing}, "
             f"pending way-points: {int(np.sum(outcomes == 'pending'))}\n")
    if geometry is not None:
        text += "\n" + calibration_text(scenario, records, geometry)
    atomic_write_text(run_dir / "report.txt", text)  # these three atomically (hil.common.atomic)
    write_csv(run_dir / "stats.csv", [row])
    lon, lat = lon_lat(plan.directions)
    status = np.where(outcomes == "pending", "failed", outcomes)  # not imaged (yet): shown like a failure
    coverage_map(run_dir / "coverage.png", lon, lat, status,
                 f"{scenario.holder.gripper} gripper, {scenario.trajectory.kind} ({scenario.planning.scene} scene)")
    return text
