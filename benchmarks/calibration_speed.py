"""Per-image helix calibration time (hil.imaging.calibration) at 720 x 720 binned pixels, one core.

A seeded random subset of ``--images`` planned way-points of the scenario's acquisition
(default: the spherical N_side = 10 plan, made once and then read from the plan cache) is
imaged ONCE by the simulated detector (sim.sim_detector: the phantom at the arm's TRUE
pose from sim.arm_accuracy, Poisson noise, flat-field gain), each image paired with the pose
the joint sensors report (hil.planning.ik forward kinematics). Then, pinned to one core (one CPU,
one OpenCV / BLAS thread), every image is calibrated ``--runs`` times over
(``HelixCalibrator.calibrate``), one warm-up calibration first, not counted.

Prints the machine, a table of the median and 95th percentile per stage (segment, match,
optimise from ``CalibrationResult.times_ms``; total = wall time of the ``calibrate`` call)
over the images, each the median over the runs; the accuracy against the simulator's truth
(worst reprojection error over the 27 points of the sample box per view, calibrated pose and
sensor pose; helix-centre error across / along the beam and rotation error); the calibrated
counts with the false-positive rejection on and off; the extrapolation to two cores; and a
last line ``ms_per_image=... reproj_px_median=... reproj_px_p95=... calibrated=.../...
calibrated_without_rejection=.../... segment_ms=... match_ms=... optimise_ms=...``.

    .venv/bin/python benchmarks/calibration_speed.py [--images 100] [--runs 3] [--seed 0] [--set KEY=VALUE ...]

The rejection-off counts come from a second calibrator with the same settings but
``calibration.reject_false_positives = false`` (one untimed pass); the rejection-on one
forces it true, whatever ``--set`` says.
"""

from __future__ import annotations

import os

os.environ["OMP_NUM_THREADS"] = "1"  # one core, before numpy / OpenCV load
os.environ["OPENBLAS_NUM_THREADS"] = "1"
os.environ["MKL_NUM_THREADS"] = "1"

import argparse
import dataclasses
import statistics
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import scipy

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from machine import describe  # noqa: E402  (benchmarks/machine.py)
from drivers.config import load_scenario  # noqa: E402
from hil.imaging.calibration import (HelixCalibrator, failure_kind, pose_error, reprojection_error_px,  # noqa: E402
                             sample_volume_points)
from hil.planning.ik import kinematics_for  # noqa: E402
from hil.planning.planner import plan_acquisition  # noqa: E402
from hil.common.progress import Progress  # noqa: E402
from sim.backends import arm_errors_for
from sim.sim_detector import SimDetector  # noqa: E402

STAGES = ("segment", "match", "optimise", "total")
TARGET_MS = 50.0  # 1200 images in under a minute on two cores


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def machine(pinned) -> str:
    return describe(f"timing pinned to {pinned}", f"numpy {np.__version__}, scipy {scipy.__version__}, opencv "
                    f"{cv2.__version__} ({cv2.getNumThreads()} thread)")


def render_views(scenario, indices, q) -> tuple[SimDetector, list]:
    """(detector, [(way-point, image, reported pose, true pose)]) for the way-points."""
    kin = kinematics_for(scenario)
    truth = arm_errors_for(scenario)
    current = {"pose": np.eye(4)}
    cfg = scenario.detector
    det = SimDetector(scenario.lab, scenario.payload, true_pose_source=lambda: current["pose"], binning=cfg.binning,
                      photons=cfg.photons, gain_amplitude=cfg.gain_amplitude, noise=cfg.noise, seed=scenario.seed)
    views = []
    with Progress("render", len(indices)) as bar:
        for i in indices:
            reported = kin.cylinder_pose(q[i])
            current["pose"] = truth.true_cylinder_pose(q[i])
            exp = det.expose(0.0, reported, scenario.run.exposure_s, index=int(i))
            views.append((int(i), exp.image, reported, np.asarray(exp.metadata["true_pose"])))
            bar.update()
    return det, views


def timed_pass(calibrator: HelixCalibrator, views):
    """One pass over the views: (results, {stage: [ms per image]})."""
    results, ms = [], {s: [] for s in STAGES}
    for _, image, reported, _ in views:
        t0 = time.perf_counter()
        res = calibrator.calibrate(image, reported)
        total = (time.perf_counter() - t0) * 1e3
        results.append(res)
        for s in STAGES[:-1]:
            ms[s].append(res.times_ms[s])
        ms["total"].append(total)
    return results, ms


def reasons(results) -> str:
    out: dict[str, int] = {}
    for r in results:
        if not r.ok:
            key = failure_kind(r.reason)
            out[key] = out.get(key, 0) + 1
    return ", ".join(f"{n} x {k}" for k, n in sorted(out.items(), key=lambda kv: -kv[1])) or "none"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--images", type=int, default=100, help="planned way-points imaged and calibrated")
    ap.add_argument("--runs", type=int, default=3, help="timed repeats of the whole set")
    ap.add_argument("--seed", type=int, default=0, help="seed of the way-point subset")
    ap.add_argument("--config", default=str(Path(__file__).resolve().parent.parent / "configs" / "default.toml"))
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    args = ap.parse_args(argv)
    if args.images < 1 or args.runs < 1:
        ap.error("--images and --runs must be >= 1")

    scenario = load_scenario(args.config, tuple(args.overrides))
    t = time.perf_counter()
    res = plan_acquisition(scenario, progress=True, log=log)
    log(f"plan: {'cached' if res.cached else 'planned'} in {time.perf_counter() - t:.1f} s")
    plan = res.plan
    planned = [i for i, s in enumerate(plan.status) if s == "planned"]
    if not planned:
        raise SystemExit("the plan has no planned way-points")
    n = min(args.images, len(planned))
    rng = np.random.default_rng(args.seed)
    indices = sorted(int(i) for i in rng.choice(planned, size=n, replace=False))

    t = time.perf_counter()
    det, views = render_views(scenario, indices, plan.q)
    render_s = time.perf_counter() - t
    geometry = det.geometry
    settings = scenario.calibration
    on = HelixCalibrator.from_scenario(dataclasses.replace(
        scenario, calibration=dataclasses.replace(settings, reject_false_positives=True)), geometry)
    off = HelixCalibrator.from_scenario(dataclasses.replace(
        scenario, calibration=dataclasses.replace(settings, reject_false_positives=False)), geometry)

    # one core for the timing
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    cv2.setNumThreads(1)
    pinned = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else "n/a"

    print(f"machine: {machine(pinned)}")
    print(f"scenario: {scenario.trajectory.kind} trajectory, {len(planned)} of {len(plan.status)} way-points planned; "
          f"{n} imaged (subset seed {args.seed}) at {geometry.cols} x {geometry.rows} px (binning "
          f"{det.binning}), {det.photons:g} photons, noise {'on' if det.noise else 'off'}; rendered in "
          f"{render_s:.1f} s ({1e3 * render_s / n:.0f} ms per image)")
    print(f"calibration: min_contrast {settings.min_contrast}, search margin {settings.search_margin_px} px, gate "
          f"{settings.match_threshold_px} px, re-match gates {list(settings.gates_px)} px, soft-L1 scale "
          f"{settings.robust_scale_px} px, min {settings.min_spheres} spheres, max RMS {settings.max_rms_px} px; "
          f"projected sphere radius {on.radius_px:.2f} px; {args.runs} timed runs")

    on.calibrate(views[0][1], views[0][2])  # warm-up (imports, lazy constants, caches)
    per_run = []  # [{stage: (median, p95)}]
    results_on = None
    for k in range(args.runs):
        results, ms = timed_pass(on, views)
        if results_on is None:
            results_on = results
        stats = {s: (float(np.median(v)), float(np.percentile(v, 95))) for s, v in ms.items()}
        per_run.append(stats)
        log(f"  run {k + 1}/{args.runs}: total median {stats['total'][0]:.2f} ms, p95 {stats['total'][1]:.2f} ms, "
            f"{sum(r.ok for r in results)}/{n} calibrated")
    results_off, ms_off = timed_pass(off, views)
    log(f"  rejection off: {sum(r.ok for r in results_off)}/{n} calibrated")
    table = {s: (statistics.median(r[s][0] for r in per_run), statistics.median(r[s][1] for r in per_run))
             for s in STAGES}

    print("\n| stage | median (ms/image) | p95 (ms/image) |\n|---|---|---|")
    for s in STAGES:
        print(f"| {s} | {table[s][0]:.2f} | {table[s][1]:.2f} |")
    print(f"(over {n} images, each the median of {args.runs} runs; total = wall time of calibrate(), one core; "
          f"runs' total medians: {', '.join('%.2f' % r['total'][0] for r in per_run)} ms)")

    # accuracy against the simulator's truth, calibrated views (rejection on)
    p = geometry.projection_matrix()
    pts = sample_volume_points(scenario)
    centre = on.helix.mean(axis=0)
    acc = {key: [] for key in ("reproj", "reproj0", "across", "along", "rot", "across0", "along0", "rot0")}
    for (_, _, reported, true), r in zip(views, results_on, strict=True):
        if not r.ok:
            continue
        acc["reproj"].append(reprojection_error_px(p, r.pose, true, pts).max())
        acc["reproj0"].append(reprojection_error_px(p, reported, true, pts).max())
        for suffix, est in (("", r.pose), ("0", reported)):
            e = pose_error(est, true, geometry.source_m, centre)
            acc["across" + suffix].append(e["across_m"] * 1e3)
            acc["along" + suffix].append(abs(e["along_m"]) * 1e3)
            acc["rot" + suffix].append(np.degrees(e["rotation_rad"]))
    ok_on = sum(r.ok for r in results_on)
    ok_off = sum(r.ok for r in results_off)
    nan = float("nan")
    q = lambda a: (float(np.median(a)), float(np.percentile(a, 95))) if a else (nan, nan)  # noqa: E731
    print(f"\naccuracy against the simulator's true pose ({ok_on} calibrated views; median / p95 over views):")
    print("| error | calibrated pose | sensor pose |\n|---|---|---|")
    for label, key in (("reprojection, worst of 27 sample-box points (px)", "reproj"),
                       ("helix centre across the beam (mm)", "across"),
                       ("helix centre along the beam (mm, weakly observable)", "along"),
                       ("rotation (deg)", "rot")):
        a, b = q(acc[key]), q(acc[key + "0"])
        print(f"| {label} | {a[0]:.3f} / {a[1]:.3f} | {b[0]:.3f} / {b[1]:.3f} |")

    print(f"\ncalibrated: {ok_off} and {ok_on} of {n} (without and with false-positive rejection; the paper: "
          f"912 and 946 of 965)")
    print(f"  with rejection, failed: {reasons(results_on)}; median {np.median([r.detected for r in results_on]):.0f} "
          f"candidates, {np.median([r.rejected for r in results_on]):.0f} rejected, "
          f"{np.median([r.matched for r in results_on]):.0f} spheres matched")
    print(f"  without rejection, failed: {reasons(results_off)}; median "
          f"{np.median([r.matched for r in results_off]):.0f} spheres matched, total "
          f"{np.median(ms_off['total']):.2f} ms/image (one pass, not in the table)")

    ms = table["total"][0]
    per_min = 2 * 60000.0 / ms
    t1200 = 1200 * ms / 2 / 1000.0
    verdict = "yes" if ms < TARGET_MS else "NO"
    print(f"\ntwo cores (two calibration workers, ideal scaling): {per_min:.0f} images per minute; 1200 images in "
          f"{t1200:.1f} s: under a minute {verdict} (target < {TARGET_MS:.0f} ms per image, measured {ms:.1f} ms)")
    r_med, r_p95 = q(acc["reproj"])
    print(f"ms_per_image={ms:.1f} reproj_px_median={r_med:.3f} reproj_px_p95={r_p95:.3f} calibrated={ok_on}/{n} "
          f"calibrated_without_rejection={ok_off}/{n} segment_ms={table['segment'][0]:.2f} "
          f"match_ms={table['match'][0]:.2f} optimise_ms={table['optimise'][0]:.2f}")
    det.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
