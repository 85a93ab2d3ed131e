"""Issue 5: the simulated arm's inaccuracy, the helix calibration and the run's calibrated
geometry, checked against the simulator's truth and independent models.

The spherical run here goes through ``hil run`` (sim arm, simulated detector, calibration in
two worker processes) with >= 100 views; its TIFFs and journal are reused by several tests.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from drivers.config import Scenario, load_scenario
from drivers.detector import ConeBeamGeometry
from drivers.robot_model import helix_points, holder_frames, transform
from hil.imaging.calibration import (HelixCalibrator, ImageError, pose_error, reprojection_error_px,
                             sample_volume_points, to_lab)
from hil.common.journal import read_journal
from hil.imaging.projections import _calibrate_file, read_projection, write_projection
from sim import phantom
from sim.arm_accuracy import pose_difference
from sim.backends import arm_errors_for
from sim.sim_detector import SimDetector

ROOT = Path(__file__).resolve().parent.parent
SC = Scenario()
CENTRE_Z = SC.sample.plate_height_m + SC.sample.size_m[2] / 2
POSE0 = transform((0.0, 0.0, -CENTRE_Z))  # sample centre at the isocentre, axis up


def _tilted(deg_x: float, deg_z: float, shift=(0.0, 0.0, 0.0)) -> np.ndarray:
    return transform(shift, (math.radians(deg_x), 0.0, math.radians(deg_z))) @ POSE0


# ---------------------------------------------------------------------------------------
# the simulated detector against an independent pinhole camera

def pinhole(sc: Scenario, binning: int, points: np.ndarray) -> np.ndarray:
    """(col, row) of lab points through K [R | -R C]: camera at the source looking along +x,
    image x = -lab y, image y = -lab z, focal length SDD / pitch, principal point at the
    detector centre ((n - 1) / 2 with pixel centres at integers)."""
    lab = sc.lab
    pitch = lab.detector_pixel_pitch_m * binning
    f = (lab.source_to_isocentre_m + lab.isocentre_to_detector_m) / pitch
    cols, rows = lab.detector_cols // binning, lab.detector_rows // binning
    k = np.array([[f, 0, (cols - 1) / 2], [0, f, (rows - 1) / 2], [0, 0, 1.0]])
    r = np.array([[0, -1.0, 0], [0, 0, -1.0], [1.0, 0, 0]])
    c = np.array([-lab.source_to_isocentre_m, 0, 0])
    x = (points - c) @ r.T @ k.T
    return x[:, :2] / x[:, 2:]


def test_sphere_shadows_are_centred_on_an_independent_pinhole_projection():
    pose = _tilted(35.0, 20.0, (0.004, -0.006, 0.003))
    spheres = [s for s in phantom.solids(SC.holder, SC.sample) if s.material == "aluminium"]
    # unbinned (2880 x 2880), so that a shadow spans ~10 px and point sampling hardly matters
    det = SimDetector(SC.lab, SC.payload, lambda: pose, binning=1, noise=False, gain_amplitude=0.0, solids=spheres,
                      photons=60000.0, seed=SC.seed)
    img = det.expose(0.0, pose, 1.0).image.astype(float)
    att = np.log(det.photons) - np.log(np.maximum(img, 1.0))
    centres = to_lab(pose, helix_points(SC.holder))
    expect = pinhole(SC, 1, centres)
    assert np.allclose(det.geometry.project_points(centres), expect, atol=1e-9)
    sep = np.linalg.norm(expect[:, None] - expect[None], axis=2) + np.eye(50) * 1e9
    isolated = sep.min(axis=1) > 30.0
    assert isolated.sum() >= 20
    errs = []
    for (cx, cy) in expect[isolated]:
        c0, r0 = int(round(cx)), int(round(cy))
        win = att[r0 - 14:r0 + 15, c0 - 14:c0 + 15]
        yy, xx = np.mgrid[r0 - 14:r0 + 15, c0 - 14:c0 + 15]
        w = win.sum()
        errs.append(math.hypot((win * xx).sum() / w - cx, (win * yy).sum() / w - cy))
    # the shadow's attenuation centroid is the projected centre (to the pixel sampling)
    assert max(errs) < 0.05, max(errs)  # unbinned px: 0.0125 binned px


# ---------------------------------------------------------------------------------------
# the arm's inaccuracy

@pytest.fixture(scope="module")
def kin_and_qs():
    from hil.planning.ik import kinematics_for

    rng = np.random.default_rng(3)
    home = np.radians(SC.robot.home_deg)
    qs = home + rng.uniform(-0.6, 0.6, size=(40, 7))
    return kinematics_for(SC), qs


def test_error_free_arm_is_the_nominal_kinematics(kin_and_qs):
    kin, qs = kin_and_qs
    zero = dataclasses.replace(SC, sim=dataclasses.replace(
        SC.sim, joint_offset_std_rad=0.0, link_length_std_m=0.0, mount_rotation_std_rad=0.0,
        mount_translation_std_m=0.0, joint_compliance_rad_per_nm=(0.0,) * 7))
    m = arm_errors_for(zero)
    for q in qs:  # numpy kinematics of the sim against pinocchio's of the application
        assert np.allclose(m.true_cylinder_pose(q), kin.cylinder_pose(q), atol=1e-12)


def test_reported_pose_is_off_by_about_a_millimetre_and_a_few_tenths_of_a_degree(kin_and_qs):
    kin, qs = kin_and_qs
    m = arm_errors_for(SC)
    d = np.array([pose_difference(kin.cylinder_pose(q), m.true_cylinder_pose(q)) for q in qs])
    assert 0.4e-3 < np.median(d[:, 0]) < 3e-3, np.median(d[:, 0])
    assert math.radians(0.05) < np.median(d[:, 1]) < math.radians(0.5), math.degrees(np.median(d[:, 1]))


def test_arm_errors_are_seeded_and_compliance_depends_on_the_pose(kin_and_qs):
    kin, qs = kin_and_qs
    a, b = arm_errors_for(SC), arm_errors_for(SC)
    c = arm_errors_for(dataclasses.replace(SC, seed=SC.seed + 1))
    assert np.array_equal(a.true_cylinder_pose(qs[0]), b.true_cylinder_pose(qs[0]))
    assert not np.allclose(a.true_cylinder_pose(qs[0]), c.true_cylinder_pose(qs[0]), atol=1e-6)
    sag = np.array([a.true_joint_angles(q) - q - a.joint_offsets_rad for q in qs])
    assert np.all(np.abs(sag) < 5e-3)
    assert np.ptp(sag[:, 1]) > 1e-4  # the shoulder sags differently in different poses
    # gravity torques against a finite difference of the potential energy of the same masses
    q = qs[5]
    tau = a.gravity_torque_nm(q)
    assert np.abs(tau[1]) > 1.0

    def energy(qq):
        f = a._frames(qq + a.joint_offsets_rad, a.origins)
        hosts = list(range(1, 8)) + [8, 8]
        z = [(f[h] @ np.append(cm, 1.0))[2] for h, cm in zip(hosts, a.coms_local_m, strict=True)]
        return 9.81 * float(np.dot(a.masses_kg, z))

    num = np.array([(energy(q + h) - energy(q - h)) / 2e-6 for h in np.eye(7) * 1e-6])
    assert np.allclose(tau, num, atol=1e-5)


# ---------------------------------------------------------------------------------------
# calibration of single images

@pytest.fixture(scope="module")
def calibrator():
    return HelixCalibrator.from_scenario(SC, ConeBeamGeometry.from_lab(SC.lab, 4))


def test_bad_images_get_clear_errors(calibrator):
    good = np.full((720, 720), 1000, np.uint16)
    cases = [(np.zeros((720, 720), np.uint16), "all pixels are zero"),
             (np.full((360, 720), 1000, np.uint16), "shape (360, 720), expected (720, 720)"),
             (good.astype(np.float32), "dtype float32, expected uint16"),
             (good.astype(np.int32), "dtype int32, expected uint16"),
             (good.tolist(), "expected a numpy array")]
    for image, text in cases:
        with pytest.raises(ImageError, match="image") as exc:
            calibrator.calibrate(image, POSE0)
        assert text in str(exc.value), (text, str(exc.value))
    with pytest.raises(ImageError, match="reported_pose"):
        calibrator.calibrate(good, np.eye(3))


def test_bad_tiff_in_the_pool_is_a_failed_calibration_not_a_crash(tmp_path, calibrator):
    name = write_projection(tmp_path, 7, np.zeros((720, 720), np.uint16), {"exposure": 7})
    res = _calibrate_file(str(tmp_path / name), POSE0, calibrator)
    assert res["ok"] is False and "all pixels are zero" in res["reason"] and "exp_00007.tif" in res["reason"]
    (tmp_path / "junk.tif").write_bytes(b"not a tiff")
    res = _calibrate_file(str(tmp_path / "junk.tif"), POSE0, calibrator)
    assert res["ok"] is False and res["reason"].startswith("bad image junk.tif")


def test_too_few_visible_spheres_is_reported_failed(calibrator):
    # the holder pushed to the edge of the field: only a few spheres on the detector
    g = calibrator.geometry
    half_width = g.cols / 2 * np.linalg.norm(g.u_m) * 1.36 / 2.15
    pose = transform((0.0, -(half_width + 0.035), 0.0)) @ POSE0
    seen = calibrator.expected(pose)
    inside = np.sum((seen[:, 0] > 2) & (seen[:, 0] < g.cols - 3))
    assert 1 <= inside < SC.calibration.min_spheres
    img = SimDetector(SC.lab, SC.payload, lambda: pose, seed=SC.seed).expose(0.0, pose, 1.0).image
    res = calibrator.calibrate(img, pose)
    assert not res.ok and "min_spheres" in res.reason and "projects off the detector" in res.reason
    # and a holder without its spheres
    no_helix = [s for s in phantom.solids(SC.holder, SC.sample) if s.material != "aluminium"]
    img = SimDetector(SC.lab, SC.payload, lambda: POSE0, solids=no_helix, seed=SC.seed).expose(0.0, POSE0, 1.0).image
    res = calibrator.calibrate(img, POSE0)
    assert not res.ok and res.matched < SC.calibration.min_spheres and "hidden" in res.reason


def test_single_image_recovers_a_known_offset(calibrator):
    true = _tilted(50.0, 30.0)
    reported = transform((0.0012, -0.0008, 0.0006), (0.003, -0.004, 0.002)) @ true
    img = SimDetector(SC.lab, SC.payload, lambda: true, seed=11).expose(0.0, reported, 1.0).image
    res = calibrator.calibrate(img, reported)
    assert res.ok, res.reason
    pts = sample_volume_points(SC)
    p = calibrator.geometry.projection_matrix()
    assert reprojection_error_px(p, reported, true, pts).max() > 2.0
    assert reprojection_error_px(p, res.pose, true, pts).max() < 0.15
    e = pose_error(res.pose, true, calibrator.geometry.source_m, calibrator.helix.mean(axis=0))
    assert e["across_m"] < 5e-5 and e["rotation_rad"] < math.radians(0.05)
    assert set(res.times_ms) == {"segment", "match", "optimise"}


# ---------------------------------------------------------------------------------------
# a spherical run through `hil run`

@pytest.fixture(scope="module")
def run(tmp_path_factory):
    from hil.cli import main

    tmp = tmp_path_factory.mktemp("calrun")
    args = ["run", "--set", "trajectory.n_side=4", "--set", "faults=[]", "--set", "seed=5",
            "--set", f"run.output_dir='{tmp / 'runs'}'", "--set", f"planning.cache_dir='{tmp / 'cache'}'"]
    rc = main(args)
    assert rc == 0
    (run_dir,) = list((tmp / "runs").iterdir())
    sc = load_scenario(run_dir / "scenario.toml")
    return sc, run_dir, read_journal(run_dir / "journal.jsonl")


def _views(records):
    cal = {r["exposure"]: r for r in records if r["type"] == "calibration"}
    exp = [r for r in records if r["type"] == "exposure" and r.get("use")]
    return exp, cal


@pytest.mark.slow  # the default suite's time (CI's 15 minutes); scripts/test.sh --slow runs it
def test_run_calibrates_at_least_100_views_to_a_tenth_of_a_pixel(run):
    sc, run_dir, records = run
    exp, cal = _views(records)
    assert len(exp) >= 100
    assert all(r["exposure"] in cal for r in exp)
    ok = [r for r in exp if cal[r["exposure"]]["ok"]]
    assert len(ok) >= 0.95 * len(exp), (len(ok), len(exp))
    g = ConeBeamGeometry.from_lab(sc.lab, sc.detector.binning)
    p, pts = g.projection_matrix(), sample_volume_points(sc)
    err, sensor, across, along, rot, shift = [], [], [], [], [], []
    centre = helix_points(sc.holder).mean(axis=0)
    for r in ok:
        t, c, rep = (np.asarray(r[k]) for k in ("sim_true_pose", "reported_pose", "reported_pose"))
        c = np.asarray(cal[r["exposure"]]["pose"])
        err.append(reprojection_error_px(p, c, t, pts).max())
        sensor.append(reprojection_error_px(p, rep, t, pts).max())
        e = pose_error(c, t, g.source_m, centre)
        across.append(e["across_m"])
        along.append(abs(e["along_m"]))
        rot.append(e["rotation_rad"])
        shift.append(pose_difference(rep, t)[0])
    assert 0.5e-3 < np.median(shift) < 3e-3  # the sensors were off by about a millimetre
    assert np.median(sensor) > 1.0
    assert np.median(err) < 0.1, np.median(err)
    assert np.percentile(err, 95) < 0.25, np.percentile(err, 95)
    # across the beam far better than along it (depth only changes the magnification)
    assert np.median(across) < 3e-5 and np.median(along) > 5 * np.median(across)
    assert np.median(rot) < math.radians(0.05)
    for r in exp:  # every failure says why
        c = cal[r["exposure"]]
        assert c["ok"] or c["reason"]
    # the run's report carries the numbers and the paper's three tables
    text = (run_dir / "report.txt").read_text()
    for title in ("Reachability statistics", "Trajectory execution statistics", "Calibration statistics"):
        assert title in text
    assert "spherical (paper)" in text and "946 / 965 (98.0 %)" in text
    assert f"{len(ok)} / {len(exp)}" in text
    assert "across the beam" in text and "along the beam" in text and "rotation error" in text


@pytest.mark.slow  # the default suite's time (CI's 15 minutes); scripts/test.sh --slow runs it
def test_run_writes_tiffs_and_the_calibrated_geometry(run):
    from hil.imaging.geometry_export import read_rtk_geometry

    sc, run_dir, records = run
    exp, cal = _views(records)
    usable = (run_dir / "geometry" / "usable.txt").read_text().split()
    ok = [r for r in exp if cal[r["exposure"]]["ok"]]
    assert usable == [r["image"] for r in sorted(ok, key=lambda r: r["exposure"])]
    image, meta = read_projection(run_dir / usable[0])
    assert image.dtype == np.uint16 and image.shape == (720, 720)
    first = next(r for r in ok if r["image"] == usable[0])
    assert meta["exposure"] == first["exposure"] and np.allclose(meta["reported_pose"], first["reported_pose"])
    mats = np.loadtxt(run_dir / "geometry" / "projection_matrices.txt").reshape(-1, 3, 4)
    vecs = np.loadtxt(run_dir / "geometry" / "astra_cone_vec.txt").reshape(-1, 12)
    rtk = read_rtk_geometry(run_dir / "geometry" / "rtk_geometry.xml")
    assert len(mats) == len(vecs) == len(rtk) == len(usable)
    # the exported matrix maps sample-frame mm to where the TRUE pose projects them
    frames = holder_frames(sc.holder, sc.sample)
    cyl_from_sample = np.linalg.inv(frames["cylinder"]) @ frames["sample_centre"]
    g = ConeBeamGeometry.from_lab(sc.lab, sc.detector.binning)
    pts_cyl = sample_volume_points(sc)
    pts_obj_mm = (np.c_[pts_cyl, np.ones(len(pts_cyl))] @ np.linalg.inv(cyl_from_sample).T)[:, :3] * 1e3
    errs = []
    for r, m in zip(sorted(ok, key=lambda r: r["exposure"]), mats, strict=True):
        h = np.c_[pts_obj_mm, np.ones(len(pts_obj_mm))] @ m.T
        got = h[:, :2] / h[:, 2:]
        want = g.project_points(to_lab(np.asarray(r["sim_true_pose"]), pts_cyl))
        errs.append(np.linalg.norm(got - want, axis=1).max())
    assert np.median(errs) < 0.1 and np.percentile(errs, 95) < 0.25
    # views.csv lists every exposure, homing and failures flagged
    with open(run_dir / "geometry" / "views.csv") as f:
        rows = list(csv.DictReader(f))
    n_img = sum(1 for r in records if r["type"] == "exposure" and "exposure" in r)
    assert len(rows) == n_img
    assert {row["homing"] for row in rows} <= {"0", "1"}
    for row in rows:
        assert (row["calibrated"] == "1") == (row["p00"] != "")
        assert row["calibrated"] == "1" or row["reason"]
    ET.parse(run_dir / "geometry" / "rtk_geometry.xml")


@pytest.mark.slow  # the default suite's time (CI's 15 minutes); scripts/test.sh --slow runs it
def test_false_positive_rejection_raises_the_calibrated_count(run):
    sc, run_dir, records = run
    exp, cal = _views(records)
    sample = exp[:: max(1, len(exp) // 60)]
    g = ConeBeamGeometry.from_lab(sc.lab, sc.detector.binning)
    on = HelixCalibrator.from_scenario(sc, g)
    off = HelixCalibrator.from_scenario(dataclasses.replace(
        sc, calibration=dataclasses.replace(sc.calibration, reject_false_positives=False)), g)
    n_on = n_off = 0
    rejected = []
    for r in sample:
        image, _ = read_projection(run_dir / r["image"])
        a, b = on.calibrate(image, np.asarray(r["reported_pose"])), off.calibrate(image, np.asarray(r["reported_pose"]))
        n_on += a.ok
        n_off += b.ok
        rejected.append(a.rejected)
        assert a.ok == cal[r["exposure"]]["ok"]  # the pool computed the same
    print(f"calibrated with false-positive rejection {n_on}/{len(sample)}, without {n_off}/{len(sample)}")
    assert n_on >= 0.95 * len(sample) and n_off < n_on
    assert np.median(rejected) > 0


def test_screw_heads_are_candidates_and_rejected(calibrator):
    # the steel screw heads look like (big) spheres: segmented, then rejected by the gate
    pose = _tilted(0.0, 90.0)
    img = SimDetector(SC.lab, SC.payload, lambda: pose, seed=2).expose(0.0, pose, 1.0).image
    steel = [s.transformed(pose) for s in phantom.solids(SC.holder, SC.sample) if s.material == "steel"]
    heads = calibrator.geometry.project_points(np.array([s.params["centre"] for s in steel]))
    res = calibrator.calibrate(img, pose)
    assert res.ok
    d = np.linalg.norm(res.centres[:, None] - heads[None], axis=2).min(axis=0)
    assert np.all(d < 3.0), d  # found
    used = set(res.matches[:, 0])
    near = [k for k in range(len(res.centres)) if np.linalg.norm(res.centres[k] - heads, axis=1).min() < 3.0]
    assert not used & set(near)  # and not used in the fit


def test_edge_on_views_fail_and_near_edge_on_ones_are_never_silently_wrong(calibrator):
    """With the tube's axis along the beam the two turns of the helix overlap in the image:
    such views must fail and say why; views close to that either calibrate accurately or
    fail, never calibrate with a wrong pose."""
    rng = np.random.default_rng(0)
    p, pts = calibrator.geometry.projection_matrix(), sample_volume_points(SC)
    outcomes = []
    for tilt in (90.0, 87.0, 84.0, 80.0, 75.0):
        for k in range(4):
            roll = rng.uniform(0.0, 360.0)
            true = (transform((0, 0, 0), (0.0, math.radians(-tilt), 0.0))
                    @ transform((0, 0, 0), (0.0, 0.0, math.radians(roll))) @ transform((0.0, 0.0, -CENTRE_Z)))
            rep = transform(tuple(rng.normal(0, 0.001, 3)), tuple(rng.normal(0, 0.002, 3))) @ true
            img = SimDetector(SC.lab, SC.payload, lambda true=true: true, seed=k).expose(0.0, rep, 1.0).image
            res = calibrator.calibrate(img, rep)
            err = reprojection_error_px(p, res.pose, true, pts).max()
            outcomes.append((tilt, res.ok, err, res.reason))
            if tilt == 90.0:
                assert not res.ok and "overlapping" in res.reason, res.reason
            if res.ok:
                assert err < 0.3, (tilt, err, res.predicted_px)
            else:
                assert res.reason
    assert sum(ok for t, ok, _, _ in outcomes if t == 75.0) == 4  # 15 deg off edge-on is fine


def test_pool_survives_a_killed_worker(tmp_path):
    import os
    import signal

    from hil.imaging.projections import CalibrationPool

    g = ConeBeamGeometry.from_lab(SC.lab, 4)
    poses = [_tilted(40.0 + 5 * k, 10.0 * k) for k in range(6)]
    names = [write_projection(tmp_path, k, SimDetector(SC.lab, SC.payload, lambda p=p: p, seed=k).expose(0.0, p, 1.0).image, {})
             for k, p in enumerate(poses)]
    log: list[str] = []
    with CalibrationPool(SC, g, tmp_path, log.append) as pool:
        pool.submit(0, names[0], poses[0])
        got = dict(pool.finished(wait=True))
        while pool.pending:
            got.update(pool.finished(wait=True))
        workers = list(pool._pool._processes)
        for pid in workers:  # a worker dies (OOM killer, a crash)
            os.kill(pid, signal.SIGKILL)
            break
        for k in range(1, 6):
            pool.submit(k, names[k], poses[k])
        while pool.pending:
            got.update(pool.finished(wait=True))
        got.update(pool.finished())
    assert sorted(got) == list(range(6))
    assert all(r["ok"] for r in got.values()), [r["reason"] for r in got.values()]
    assert any("calibrating in the main process" in line for line in log)
    # no sibling is left blocked on the dead worker's queue lock (Python 3.11 joins them without
    # ending them, and the interpreter would hang at exit)
    import time

    from tests.procs import alive as _alive
    deadline = time.monotonic() + 5.0
    alive = workers
    while alive and time.monotonic() < deadline:
        alive = [w for w in alive if _alive(w)]
        time.sleep(0.1)
    assert not alive, f"calibration workers {alive} still alive after the pool closed"

