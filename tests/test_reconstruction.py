"""Issue 7, item 1: flat fields and ``hil reconstruct`` (hil.reconstruction, itk-rtk).

A circular run goes through ``hil run`` (sim arm, simulated detector at binning 8, helix
calibration in a worker process) with the sample replaced by one PVC sphere of known centre
and radius, off-centre on all three axes; its reconstructions are checked against that truth.
The geometry helpers are checked by round trips and against each other, without RTK.
"""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from drivers.config import ReconstructionConfig, Scenario, load_scenario
from drivers.detector import ConeBeamGeometry
from drivers.robot_model import holder_frames
from hil.imaging import geometry_export as ge
from hil import reconstruction as rec
from hil.imaging.projections import flat_names, read_projection, take_flats
from sim import phantom
from sim.sim_detector import SimDetector, gain_map

ROOT = Path(__file__).resolve().parent.parent
SC = Scenario()

#: The test sphere in the SAMPLE frame (mm): off-centre on every axis by different amounts,
#: so a flipped or swapped axis moves it by at least 4 mm (more than five voxels).
SPHERE_CENTRE_MM = np.array([3.0, -2.0, 4.0])
SPHERE_RADIUS_MM = 6.0
PVC_PER_MM = phantom.MU_PER_M["pvc"] / 1000.0  # 0.16 /mm
#: The volumes of the checks: 48^3 voxels of 0.75 mm (the pixel at the isocentre at binning 8
#: is 0.76 mm), a 36 mm cube inside the tube's 50 mm bore.
SIZE, SPACING = 48, 0.75


def _sphere_phantom(original):
    """The holder's tube and helix (for the calibration) and the test sphere, no sample."""
    frames = holder_frames(SC.holder, SC.sample)
    cyl_from_sample = np.linalg.inv(frames["cylinder"]) @ frames["sample_centre"]
    centre_cyl = (cyl_from_sample @ np.r_[SPHERE_CENTRE_MM / 1000.0, 1.0])[:3]

    def solids(holder, sample):
        keep = [s for s in original(holder, sample) if s.name.startswith(("tube", "helix"))]
        return keep + [phantom._sphere(centre_cyl, SPHERE_RADIUS_MM / 1000.0, "pvc", 1, "test sphere")]

    return solids


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    """A calibrated circular run of 90 views at binning 8 (360 x 360 px) with 4 flat fields."""
    from hil.cli import main

    tmp = tmp_path_factory.mktemp("reconrun")
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(phantom, "solids", _sphere_phantom(phantom.solids))
        rc = main(["run", "--set", "trajectory.kind='circular'", "--set", "trajectory.circular_count=90",
                   "--set", "detector.binning=8", "--set", "detector.flats=4", "--set", "faults=[]",
                   "--set", "seed=3", "--set", "planning.workers=1", "--set", "calibration.workers=1",
                   "--set", f"run.output_dir='{tmp / 'runs'}'", "--set", f"planning.cache_dir='{tmp / 'cache'}'"])
    assert rc == 0
    (d,) = list((tmp / "runs").iterdir())
    return d


def _reconstruct(run_dir: Path, out: Path, **changes) -> rec.Reconstruction:
    """``reconstruct_run`` with the defaults, SIZE^3 voxels of SPACING mm, two threads and ``changes``."""
    cfg = ReconstructionConfig(**{"size": SIZE, "spacing_mm": SPACING, "threads": 2, **changes})
    return rec.reconstruct_run(run_dir, cfg, out_dir=out, log=lambda m: None, progress=False)


def sphere_stats(volume: np.ndarray, spacing: float) -> dict:
    """Centre (mm, attenuation-weighted over the voxels above half the sphere's interior
    value near the true sphere), radius (mm, of a ball of the same volume), interior value
    (median within half the radius, 1/mm), RMSE against the partial-volume truth within 1.5
    radii (1/mm) and the mean gradient magnitude over the sphere's surface (1/mm^2)."""
    n = volume.shape[0]
    ax = (np.arange(n) - 0.5 * (n - 1)) * spacing
    z, y, x = np.meshgrid(ax, ax, ax, indexing="ij")
    c = SPHERE_CENTRE_MM
    d = np.sqrt((x - c[0]) ** 2 + (y - c[1]) ** 2 + (z - c[2]) ** 2)
    sub = (np.arange(4) - 1.5) / 4 * spacing
    truth = np.zeros_like(volume, dtype=float)
    for dz in sub:
        for dy in sub:
            for dx in sub:
                truth += (x + dx - c[0]) ** 2 + (y + dy - c[1]) ** 2 + (z + dz - c[2]) ** 2 <= SPHERE_RADIUS_MM ** 2
    truth *= PVC_PER_MM / 64
    v = volume.astype(float)
    roi = d <= 1.5 * SPHERE_RADIUS_MM
    interior = float(np.median(v[d <= 0.5 * SPHERE_RADIUS_MM]))
    m = roi & (v > 0.5 * interior)
    w = v[m]
    centre = np.array([np.sum(x[m] * w), np.sum(y[m] * w), np.sum(z[m] * w)]) / w.sum()
    grad = np.linalg.norm(np.gradient(v, spacing), axis=0)
    return {"centre": centre, "centre_error": float(np.linalg.norm(centre - c)),
            "radius": float((m.sum() * spacing ** 3 * 3 / (4 * math.pi)) ** (1 / 3)), "interior": interior,
            "rmse": float(np.sqrt(np.mean((v - truth)[roi] ** 2))),
            "edge_gradient": float(grad[np.abs(d - SPHERE_RADIUS_MM) < spacing].mean())}


@pytest.fixture(scope="module")
def fdk_both(run_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("fdk")
    cal = _reconstruct(run_dir, out / "calibrated", method="fdk", geometry="calibrated")
    rep = _reconstruct(run_dir, out / "reported", method="fdk", geometry="reported")
    return cal, rep


# ---------------------------------------------------------------------------------------
# the run: flats, rolls

def test_run_writes_seeded_flat_fields(run_dir):
    names = flat_names(run_dir)
    assert names == [f"projections/flat_{k:03d}.tif" for k in range(4)]
    image, meta = read_projection(run_dir / names[0])
    assert image.dtype == np.uint16 and image.shape == (360, 360) and meta["flat"] is True and meta["index"] == 0
    sc = load_scenario(run_dir / "scenario.toml")
    det = SimDetector(sc.lab, sc.payload, lambda: np.eye(4), binning=8, photons=sc.detector.photons,
                      gain_amplitude=sc.detector.gain_amplitude, seed=sc.seed)
    assert np.array_equal(det.expose_flat(0.0, 1.0, index=0).image, image)  # reproducible from the seed
    # the mean of the four flats is photons x the gain map, to the Poisson noise of four
    # flats (0.35 % a pixel): the gain map's 2 % pattern is there, not uniform counts
    flats = np.mean([read_projection(run_dir / n)[0].astype(float) for n in names], axis=0)
    gain = gain_map(360, 360, sc.seed, sc.detector.gain_amplitude)
    ratio = flats / (sc.detector.photons * gain)
    assert abs(ratio.mean() - 1.0) < 1e-3 and ratio.std() < 0.005
    # the gain pattern (std ~0.6 %) against that noise: correlation ~0.85 (0 for uniform counts)
    assert np.corrcoef(flats.ravel(), gain.ravel())[0, 1] > 0.7


def test_flats_have_their_own_noise_and_leave_the_exposures_alone(tmp_path):
    a = SimDetector(SC.lab, SC.payload, lambda: np.eye(4), binning=16, seed=7)
    b = SimDetector(SC.lab, SC.payload, lambda: np.eye(4), binning=16, seed=7)
    f0, f1 = a.expose_flat(0.0, 1.0, 0), a.expose_flat(0.0, 1.0, 1)
    assert f0.metadata["flat"] and f0.index == 0 and not np.array_equal(f0.image, f1.image)
    assert np.isnan(f0.reported_pose).all()  # no object
    # taking flats does not advance or change the exposures' numbering and noise
    pose = np.eye(4)
    assert np.array_equal(a.expose(0.0, pose, 1.0).image, b.expose(0.0, pose, 1.0).image)
    # a flat's noise is not any exposure's: flat k and exposure k of an empty scene differ
    empty = SimDetector(SC.lab, SC.payload, lambda: pose, binning=16, seed=7, solids=[])
    assert not np.array_equal(empty.render(pose, 0), f0.image)
    # a resumed run takes only the flats it is missing
    assert take_flats(a, tmp_path, 3, 1.0, log=lambda m: None) == 3
    (tmp_path / "projections" / "flat_001.tif").unlink()
    assert take_flats(a, tmp_path, 3, 1.0, log=lambda m: None) == 1
    assert flat_names(tmp_path) == [f"projections/flat_{k:03d}.tif" for k in range(3)]
    # a detector without flat fields: none taken, said so, the run goes on
    from drivers.detector import Detector

    class NoFlats(Detector):
        geometry = a.geometry
        expose = a.expose
        close = a.close

    said = []
    assert take_flats(NoFlats(), tmp_path / "other", 2, 1.0, log=said.append) == 0
    assert said and "cannot take flat-field images" in said[0] and not flat_names(tmp_path / "other")


def test_flats_need_the_holder_out_of_the_beam():
    from drivers.robot_model import home_rad, transform
    from hil.planning.ik import kinematics_for
    from hil.imaging.projections import holder_in_beam

    g = ConeBeamGeometry.from_lab(SC.lab, 4)
    at_home = kinematics_for(SC).cylinder_pose(home_rad(SC))
    assert not holder_in_beam(SC, g, at_home)  # where every run starts: the flats are taken
    centre_z = SC.sample.plate_height_m + SC.sample.size_m[2] / 2
    assert holder_in_beam(SC, g, transform((0.0, 0.0, -centre_z)))  # the sample at the isocentre
    assert holder_in_beam(SC, g, transform((0.0, 0.15, -centre_z)))  # 15 cm aside: still in the cone


def test_flats_remove_the_gain_pattern_from_the_line_integrals(run_dir):
    sc = load_scenario(run_dir / "scenario.toml")
    g = ConeBeamGeometry.from_lab(sc.lab, 8)
    flat, n, how = rec.flat_field(run_dir, sc, g)
    assert n == 4 and "mean of 4" in how
    det = SimDetector(sc.lab, sc.payload, lambda: np.eye(4), binning=8, photons=sc.detector.photons,
                      gain_amplitude=sc.detector.gain_amplitude, seed=sc.seed)
    air = det.expose_flat(0.0, 1.0, index=99).image  # an exposure of air: its line integrals should be 0
    nominal = np.full_like(flat, sc.detector.photons)
    # 8 x 8 binning averages the Poisson noise down (to ~0.1 %) and keeps the smooth gain pattern
    with_flats = rec.bin_image(rec.line_integrals(air, flat)[0], 8)
    without = rec.bin_image(rec.line_integrals(air, nominal)[0], 8)
    assert without.std() > 0.005  # the +-2 % gain map, uncorrected
    assert with_flats.std() < 0.3 * without.std() and abs(with_flats.mean()) < 1e-3
    p, w = rec.line_integrals(np.zeros((2, 2)), np.full((2, 2), 100.0))  # zero counts: finite, weight 0
    assert np.all(np.isfinite(p)) and np.allclose(p, math.log(200.0)) and np.all(w == 0)


def test_the_circular_run_turns_the_holder_axis_on_the_detector(run_dir):
    # the planner's free roll tilts the sample axis on the detector (so FDK must resample)
    recs = [json.loads(line) for line in (run_dir / "journal.jsonl").read_text().splitlines()]
    axes = [np.asarray(r["reported_pose"])[:3, 2] for r in recs if r["type"] == "exposure"]
    rolls = {round(math.degrees(math.atan2(-a[1], a[2]))) % 360 for a in axes}
    assert all(abs(a[0]) < 1e-6 for a in axes)  # the axis stays normal to the beam: a circle
    assert len(rolls) >= 2, rolls


# ---------------------------------------------------------------------------------------
# reconstructions of the sphere

def test_fdk_puts_the_sphere_at_its_place_and_size(fdk_both):
    cal, _ = fdk_both
    st = sphere_stats(cal.volume, SPACING)
    print("fdk calibrated:", st)
    # acceptance: place and size within one voxel (measured: ~0.03 mm and ~0.07 mm)
    assert st["centre_error"] < SPACING, st
    assert abs(st["radius"] - SPHERE_RADIUS_MM) < SPACING, st
    # and the physics: PVC's attenuation from raw counts and flats, to 5 %
    assert abs(st["interior"] - PVC_PER_MM) < 0.05 * PVC_PER_MM, st
    assert cal.summary["flats"] == 4 and cal.summary["method"] == "fdk" and cal.summary["views"] >= 85
    assert cal.summary["orbit_elevation_max_deg"] < 1.0


def test_reported_geometry_is_measurably_worse(fdk_both):
    cal, rep = fdk_both
    a, b = sphere_stats(cal.volume, SPACING), sphere_stats(rep.volume, SPACING)
    print("calibrated:", a, "\nreported:", b)
    assert rep.summary["geometry"] == "reported" and "journal" in rep.summary["geometry_source"]
    # the sensors are off by ~1 mm: the sphere moves and blurs (measured RMSE x2.8, edge / 2.2)
    assert b["rmse"] > 1.5 * a["rmse"], (a["rmse"], b["rmse"])
    assert a["edge_gradient"] > 1.5 * b["edge_gradient"], (a["edge_gradient"], b["edge_gradient"])
    assert b["centre_error"] > 2 * a["centre_error"] and b["centre_error"] > 0.5, (a, b)


def test_volume_files_have_the_sample_frame_spacing_and_origin(fdk_both):
    cal, _ = fdk_both
    out = cal.out_dir
    for name in ("volume.mha", "slice_xy.png", "slice_xz.png", "slice_yz.png", "summary.json", "geometry.xml"):
        assert (out / name).is_file(), name
    vol, spacing, origin = rec.read_volume(out / "volume.mha")
    assert vol.shape == (SIZE,) * 3 and np.allclose(spacing, SPACING)
    assert np.allclose(origin, -0.5 * (SIZE - 1) * SPACING)
    assert np.array_equal(vol, cal.volume)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["spacing_mm"] == SPACING and summary["peak_rss_mib"] > 0 and summary["times_s"]["total"] > 0


@pytest.mark.slow  # the default suite's time (CI's 15 minutes); scripts/test.sh --slow runs it
def test_cg_reconstructs_the_sphere_and_the_outer_pass_keeps_the_holder_out(run_dir, tmp_path):
    # binning 2 (180 x 180 px): a fast CG; 30 iterations as the paper
    cg = _reconstruct(run_dir, tmp_path / "cg", method="cg", binning=2)
    st = sphere_stats(cg.volume, SPACING)
    print("cg:", st)
    assert st["centre_error"] < SPACING and abs(st["radius"] - SPHERE_RADIUS_MM) < SPACING, st
    assert abs(st["interior"] - PVC_PER_MM) < 0.1 * PVC_PER_MM, st
    assert cg.summary["iterations"] == 30 and cg.summary["outer_grid"]["size"][2] > cg.summary["outer_grid"]["size"][0]
    # without the outer pass the POM tube (outside the 36 mm volume) leaks in (measured RMSE x5)
    bare = _reconstruct(run_dir, tmp_path / "bare", method="cg", binning=2, iterations=10, outer_size=0)
    worse = sphere_stats(bare.volume, SPACING)
    assert worse["rmse"] > 2 * st["rmse"], (st["rmse"], worse["rmse"])


# ---------------------------------------------------------------------------------------
# bad run directories

def _copy(run_dir: Path, dst: Path) -> Path:
    shutil.copytree(run_dir, dst, ignore=shutil.ignore_patterns("reconstruction-*"))
    return dst


def _break_usable_missing(d: Path) -> None:
    p = d / "geometry" / "usable.txt"
    names = p.read_text().split()
    (d / names[3]).unlink()


def _break_image_size(d: Path) -> None:
    import tifffile

    name = (d / "geometry" / "usable.txt").read_text().split()[0]
    tifffile.imwrite(d / name, np.zeros((100, 120), np.uint16))


def _break_xml_count(d: Path) -> None:
    p = d / "geometry" / "rtk_geometry.xml"
    text = p.read_text()
    start = text.index("  <Projection>")
    p.write_text(text[:start] + text[text.index("</Projection>", start) + len("</Projection>\n"):])


def _break_matrix_rows(d: Path) -> None:
    p = d / "geometry" / "projection_matrices.txt"
    lines = p.read_text().splitlines()
    p.write_text("\n".join(lines[:-1]) + "\n")


def _break_matrix_values(d: Path) -> None:
    p = d / "geometry" / "projection_matrices.txt"
    lines = p.read_text().splitlines()
    k = next(i for i, line in enumerate(lines) if not line.startswith("#"))
    lines[k], lines[k + 1] = lines[k + 1], lines[k]  # two views swapped
    p.write_text("\n".join(lines) + "\n")


def _break_homing(d: Path) -> None:
    first = (d / "geometry" / "usable.txt").read_text().split()[0]
    lines = []
    for line in (d / "journal.jsonl").read_text().splitlines():
        r = json.loads(line)
        if r.get("type") == "exposure" and r.get("image") == first:
            r["homing"], r["use"] = True, False
        lines.append(json.dumps(r))
    (d / "journal.jsonl").write_text("\n".join(lines) + "\n")


def _break_detector_json(d: Path) -> None:
    p = d / "geometry" / "detector.json"
    data = json.loads(p.read_text())
    data["cols"] = "many"
    p.write_text(json.dumps(data))


BROKEN = {
    "no geometry": (lambda d: shutil.rmtree(d / "geometry"), ["geometry", "missing", "hil report"]),
    "no scenario": (lambda d: (d / "scenario.toml").unlink(), ["scenario.toml", "not a run directory"]),
    "image missing": (_break_usable_missing, ["usable.txt line 4", "exp_", "does not exist"]),
    "image size": (_break_image_size, ["120 x 100 px", "360 x 360", "detector.json"]),
    "xml count": (_break_xml_count, ["rtk_geometry.xml", "projections, but", "usable.txt names"]),
    "matrix rows": (_break_matrix_rows, ["projection_matrices.txt", "rows of 12", "expected"]),
    "matrix values": (_break_matrix_values, ["projection_matrices.txt row 1 disagrees", "px"]),
    "homing listed": (_break_homing, ["usable.txt line 1", "homing exposure"]),
    "detector field": (_break_detector_json, ["detector.json", "'cols' = 'many'", "positive integer"]),
    "xml garbage": (lambda d: (d / "geometry" / "rtk_geometry.xml").write_text("<oops"),
                    ["rtk_geometry.xml", "not an RTK geometry file"]),
    "usable empty": (lambda d: (d / "geometry" / "usable.txt").write_text(""), ["usable.txt", "empty"]),
}


@pytest.mark.parametrize("case", sorted(BROKEN), ids=lambda c: c.replace(" ", "_"))
def test_missing_or_inconsistent_geometry_gets_a_clear_error(run_dir, tmp_path, case):
    d = _copy(run_dir, tmp_path / "run")
    breaker, expected = BROKEN[case]
    breaker(d)
    with pytest.raises(rec.ReconstructionError) as exc:
        _reconstruct(d, tmp_path / "out", method="fdk", size=16, spacing_mm=2.0)
    msg = str(exc.value)
    assert exc.value.exit_code == 2
    for part in expected:
        assert part in msg, (part, msg)


def test_reported_geometry_needs_the_journal(run_dir, tmp_path):
    d = _copy(run_dir, tmp_path / "run")
    (d / "journal.jsonl").unlink()
    with pytest.raises(rec.ReconstructionError, match=r"journal\.jsonl: missing; the reported"):
        rec.load_run(d, "reported")
    run = rec.load_run(d, "calibrated")  # the calibrated geometry does not need it, and says so
    assert any("journal.jsonl" in n for n in run.notes)


# ---------------------------------------------------------------------------------------
# the command line

def test_cli_reconstructs_a_tiny_run_end_to_end(run_dir, tmp_path, capsys):
    from hil.cli import main

    d = _copy(run_dir, tmp_path / "run")
    for name in flat_names(d):  # an older run without flats: the nominal counts, said so
        (d / name).unlink()
    out = tmp_path / "out"
    rc = main(["reconstruct", str(d), "--method", "fdk", "--size", "16", "--spacing", "2", "--threads", "1",
               "--out", str(out)])
    text = capsys.readouterr().out
    assert rc == 0, text
    assert "no flat fields" in text and "nominal detector.photons = 20000" in text
    vol, spacing, origin = rec.read_volume(out / "volume.mha")
    assert vol.shape == (16, 16, 16) and np.allclose(spacing, 2.0) and np.allclose(origin, -15.0)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["flats"] == 0 and summary["threads"] == 1 and summary["binning"] == 2  # auto: 2 mm / 0.76 mm
    assert all((out / f).is_file() for f in summary["files"])
    # the sphere is there even at 2 mm voxels: the brightest voxel lies inside it
    iz, iy, ix = np.unravel_index(np.argmax(vol), vol.shape)
    peak_mm = origin + 2.0 * np.array([ix, iy, iz])
    assert np.linalg.norm(peak_mm - SPHERE_CENTRE_MM) < SPHERE_RADIUS_MM
    # cg from the sensors' geometry, into the default directory under the run
    rc = main(["reconstruct", str(d), "--method", "cg", "--geometry", "reported", "--iterations", "2",
               "--size", "16", "--spacing", "2", "--set", "reconstruction.outer_size=16"])
    assert rc == 0
    summary = json.loads((d / "reconstruction-cg-reported" / "summary.json").read_text())
    assert summary["iterations"] == 2 and summary["geometry"] == "reported" and summary["outer_size"] == 16
    # a flag out of range: exit code 2, the key, the value and the range
    rc = main(["reconstruct", str(d), "--size", "5"])
    err = capsys.readouterr().err
    assert rc == 2 and "reconstruction.size = 5: out of range, allowed [8, 1024]" in err


def test_cli_bad_run_directory_exits_2_without_traceback(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "hil.cli", "reconstruct", str(tmp_path / "nope")], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr and proc.stderr.startswith("error: ")
    assert "not a directory" in proc.stderr and "nope" in proc.stderr


# ---------------------------------------------------------------------------------------
# geometry helpers, without RTK

def _random_views(rng, n=8):
    g = ConeBeamGeometry.from_lab(SC.lab, 8)
    out = []
    for _ in range(n):
        a = rng.normal(size=3)
        a /= np.linalg.norm(a)
        ang = rng.uniform(-math.pi, math.pi)
        k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
        pose = np.eye(4)
        pose[:3, :3] = np.eye(3) + math.sin(ang) * k + (1 - math.cos(ang)) * k @ k
        pose[:3, 3] = rng.uniform(-0.003, 0.003, 3)
        out.append((g, pose))
    return out


def test_view_vectors_from_rtk_round_trip():
    rng = np.random.default_rng(5)
    for g, pose in _random_views(rng, 20):
        vv = ge.view_vectors(g, pose)
        back = ge.view_vectors_from_rtk(ge.rtk_parameters(g, pose), 1e3 * np.linalg.norm(g.u_m),
                                        1e3 * np.linalg.norm(g.v_m))
        for key in vv:
            assert np.allclose(back[key], vv[key], atol=1e-9), key


def test_to_sample_frame_turns_a_hot_voxel_back():
    n, s = 9, 1.0
    ax = (np.arange(n) - 4) * s
    sample_pt = np.array([2.0, -3.0, 1.0])  # x, y, z mm
    f = rec.FDK_FRAME @ sample_pt
    vol = np.zeros((n, n, n))
    vol[np.searchsorted(ax, f[2]), np.searchsorted(ax, f[1]), np.searchsorted(ax, f[0])] = 1.0
    back = rec.to_sample_frame(vol, rec.FDK_FRAME)
    iz, iy, ix = np.unravel_index(np.argmax(back), back.shape)
    assert np.allclose([ax[ix], ax[iy], ax[iz]], sample_pt)
    assert np.array_equal(rec.to_sample_frame(vol, np.eye(3)), vol)
    with pytest.raises(ValueError):
        rec.to_sample_frame(vol, np.full((3, 3), 0.5))


def test_binned_geometry_matches_binned_pixels():
    g = ConeBeamGeometry.from_lab(SC.lab, 8)  # 360 px
    pts = np.random.default_rng(2).uniform(-0.02, 0.02, (20, 3))
    for b in (2, 3, 7):  # 7 leaves a remainder, cut from the end
        gb = rec.binned_geometry(g, b)
        assert gb.cols == 360 // b
        # binned pixel j covers pixels j b .. j b + b - 1: its centre is j b + (b - 1) / 2
        assert np.allclose(gb.project_points(pts), (g.project_points(pts) - 0.5 * (b - 1)) / b, atol=1e-9)
    img = np.arange(36.0).reshape(6, 6)
    assert np.allclose(rec.bin_image(img, 2)[0, 0], np.mean([0, 1, 6, 7]))


def test_upright_view_and_resampling_keep_the_geometry():
    rng = np.random.default_rng(8)
    for g, pose in _random_views(rng, 4):
        vv = ge.view_vectors(g, pose)  # an object-frame view, binned to 90 x 90 px
        view = rec.binned_geometry(ConeBeamGeometry(vv["source_mm"] / 1e3, vv["detector_centre_mm"] / 1e3,
                                                    vv["u_mm"] / 1e3, vv["v_mm"] / 1e3, g.cols, g.rows), 4)
        axis = np.array([0.0, 0.0, 1.0])
        up = rec.upright_view(view, axis)
        # same plane, centre, pitch; -v' (up the image) along the projected axis
        assert np.allclose(up.detector_centre_m, view.detector_centre_m)
        n0 = np.cross(view.u_m, view.v_m)
        assert np.allclose(np.cross(up.u_m, up.v_m), n0)
        a_plane = axis - np.dot(axis, n0) * n0 / np.dot(n0, n0)
        assert np.dot(-up.v_m, a_plane) > 0 and abs(np.dot(up.u_m, a_plane)) < 1e-12
        # a blob resampled onto the upright detector is where that detector projects its centre
        pt = rng.uniform(-0.01, 0.01, 3)
        c0, r0 = view.project_points(pt[None])[0]
        rr, cc = np.mgrid[0:view.rows, 0:view.cols]
        blob = np.exp(-((cc - c0) ** 2 + (rr - r0) ** 2) / (2 * 2.0 ** 2))
        out = rec.resample_to(blob, view, up)
        rr, cc = np.mgrid[0:up.rows, 0:up.cols]
        got = np.array([np.sum(out * cc), np.sum(out * rr)]) / out.sum()
        assert np.allclose(got, up.project_points(pt[None])[0], atol=0.05)


def test_auto_binning_and_method():
    g = ConeBeamGeometry.from_lab(SC.lab, 4)  # 0.379 mm at the isocentre
    assert rec.pixel_at_isocentre_mm(g) == pytest.approx(0.6 * 1360 / 2150, rel=1e-9)
    assert rec.auto_binning(g, 0.4) == 1 and rec.auto_binning(g, 0.8) == 2 and rec.auto_binning(g, 1e3) == 720 // 8
    assert rec.resolve_method("auto", "circular") == "fdk" and rec.resolve_method("auto", "spherical") == "cg"
    lo, hi = rec.holder_box_mm(SC)
    assert np.allclose(hi[:2], 47.0) and lo[2] == pytest.approx(-60.5 - 2.0) and hi[2] == pytest.approx(57.5 + 2.0)
    grid = rec.Grid.around(lo, hi, 48)
    assert grid.size[2] == 48 and grid.contains(rec.Grid.cube(48, 0.75)) and not rec.Grid.cube(48, 0.75).contains(grid)
