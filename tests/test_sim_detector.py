"""drivers.detector, sim.phantom and sim.sim_detector: simulated X-ray exposures."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from drivers.config import Scenario
from drivers.detector import Exposure
from drivers.robot_model import helix_points, transform
from sim import phantom
from sim.sim_detector import SimDetector, path_lengths

ROOT = Path(__file__).resolve().parent.parent
SC = Scenario()
CENTRE_Z = SC.sample.plate_height_m + SC.sample.size_m[2] / 2
#: sample centre at the isocentre, tube axis along lab z
POSE0 = transform((0.0, 0.0, -CENTRE_Z))
#: another true pose: shifted 3 mm / 1.5 mm and turned 6 deg about the axis, 3 deg tilted
POSE1 = transform((0.0, 0.003, 0.0015), (np.radians(3.0), 0.0, np.radians(6.0))) @ POSE0
PHOTONS = 60000.0
HOLES = {f"helix sphere {i}" for i in range(50)} | {f"helix hole {i}" for i in range(50)}


def det(pose, binning=8, noise=False, **kw) -> SimDetector:
    return SimDetector(SC.lab, SC.payload, lambda: pose, binning=binning, photons=kw.pop("photons", PHOTONS), noise=noise, **{"seed": SC.seed, **kw})


def projected_helix(d: SimDetector, pose) -> np.ndarray:
    p = (pose @ np.c_[helix_points(SC.holder), np.ones(50)].T).T[:, :3]
    return d.geometry.project_points(p)


def local_minima(img: np.ndarray, ref: np.ndarray, dark: float = 0.8) -> np.ndarray:
    """(M, 2) (col, row) of the pixels of img / ref that are <= all 8 neighbours and darker
    than ``dark``; ref is the same scene without the helix spheres (local background)."""
    ratio = np.where(ref > 0, img / np.maximum(ref, 1), np.inf)
    pad = np.pad(ratio, 1, constant_values=np.inf)
    h, w = ratio.shape
    nb = np.min([pad[1 + dr:1 + dr + h, 1 + dc:1 + dc + w] for dr in (-1, 0, 1) for dc in (-1, 0, 1)
                 if (dr, dc) != (0, 0)], axis=0)
    r, c = np.nonzero((ratio <= nb) & (ratio < dark))
    return np.stack([c, r], axis=1).astype(float)


def nearest(minima: np.ndarray, proj: np.ndarray):
    """Per projected centre: the nearest local minimum and its distance (px)."""
    d = np.hypot(*(proj[:, None, :] - minima[None, :, :]).transpose(2, 0, 1))
    k = np.argmin(d, axis=1)
    return minima[k], d[np.arange(len(proj)), k]


def occluded(d: SimDetector, pose, proj: np.ndarray) -> np.ndarray:
    """Helix spheres whose centre ray passes through a steel screw head (opaque)."""
    steel = path_lengths(d.geometry, [s.transformed(pose) for s in d.solids if s.material == "steel"])["steel"]
    c, r = np.rint(proj).astype(int).T
    return steel[r, c] > 0


def background(pose, binning=8):
    return det(pose, binning, solids=[s for s in phantom.solids(SC.holder, SC.sample) if s.name not in HOLES])


@pytest.fixture(scope="module")
def images():
    d = det(POSE0)
    out = {"d": d}
    for key, pose in (("0", POSE0), ("1", POSE1)):
        out[key] = det(pose).expose(1.0, POSE0, 0.5)
        out["ref" + key] = background(pose).expose(1.0, POSE0, 0.5).image.astype(float)
    return out


def test_exposure_fields_and_defaults(images):
    e = images["0"]
    assert isinstance(e, Exposure) and e.image.dtype == np.uint16
    assert e.image.shape == (360, 360) and e.binning == 8 and e.index == 0
    assert e.time_s == 1.0 and e.exposure_s == 0.5
    assert np.allclose(e.reported_pose, POSE0) and np.allclose(e.metadata["true_pose"], POSE0)
    assert np.allclose(images["1"].metadata["true_pose"], POSE1)
    assert np.allclose(images["1"].reported_pose, POSE0)  # reported != true
    g = SimDetector(SC.lab, SC.payload, lambda: POSE0, seed=SC.seed).geometry  # the lab default: 4x4 binning
    assert (g.rows, g.cols) == (720, 720)
    with pytest.raises(ValueError):
        Exposure(np.zeros((2, 2)), 0.0, 4, 1.0, np.eye(4), 0)


def test_fifty_spots_at_projected_helix_centres(images):
    d = images["d"]
    proj = projected_helix(d, POSE0)
    assert np.all((proj > 5) & (proj < 355))
    assert not occluded(d, POSE0, proj).any()
    img = images["0"].image.astype(float)
    found, err = nearest(local_minima(img, images["ref0"]), proj)
    assert np.all(err <= 1.0), (err.max(), np.argmax(err))
    assert len({tuple(f) for f in found}) == 50  # 50 distinct dark spots
    # minima of the raw image (no background division): most are there too; the others are
    # pulled off by the tube-wall, brick and screw edges
    _, raw_err = nearest(local_minima(img, np.full_like(img, PHOTONS), dark=1.1), proj)
    assert np.mean(raw_err <= 1.0) >= 0.8


def test_other_true_pose_moves_spots_by_projected_displacement(images):
    d = images["d"]
    p0, p1 = projected_helix(d, POSE0), projected_helix(d, POSE1)
    assert np.median(np.hypot(*(p1 - p0).T)) > 2.0  # a real move
    # spots behind a steel screw head, or merged with a neighbour's (< 3 px apart, near the
    # tube's silhouette) are not single minima in this view
    sep = np.hypot(*(p1[:, None, :] - p1[None, :, :]).transpose(2, 0, 1)) + np.eye(50) * 1e9
    hidden = occluded(d, POSE1, p1) | (sep.min(axis=1) < 3.0)
    assert hidden.sum() <= 10, hidden.sum()
    f0, _ = nearest(local_minima(images["0"].image.astype(float), images["ref0"]), p0)
    f1, e1 = nearest(local_minima(images["1"].image.astype(float), images["ref1"]), p1)
    assert np.all(e1[~hidden] <= 1.0), e1[~hidden].max()
    moved = np.hypot(*((f1 - f0) - (p1 - p0)).T)[~hidden]
    assert np.all(moved <= 2.0) and np.median(moved) <= 1.0
    assert not np.array_equal(images["0"].image, images["1"].image)


def test_noise_reproducible_from_seed_and_index():
    a = det(POSE0, noise=True, photons=20000.0, seed=7)
    b = det(POSE0, noise=True, photons=20000.0, seed=7)
    ea, eb = a.expose(0.0, POSE0, 1.0), b.expose(0.0, POSE0, 1.0)
    assert ea.image.dtype == np.uint16 and np.array_equal(ea.image, eb.image)
    assert not np.array_equal(ea.image, a.expose(0.1, POSE0, 1.0).image)  # next index: new noise
    c = det(POSE0, noise=True, photons=20000.0, seed=8)
    assert not np.array_equal(ea.image, c.expose(0.0, POSE0, 1.0).image)
    assert np.array_equal(a.render(POSE0, 1), b.expose(0.1, POSE0, 1.0).image)


def test_empty_field_is_photons_times_gain():
    n = 20000.0
    d = det(POSE0, noise=True, photons=n, seed=3)
    img = d.expose(0.0, POSE0, 1.0).image.astype(float)
    g = d.gain
    assert 0.98 <= g.min() < 0.99 and 1.01 < g.max() <= 1.02  # +-2 %, smooth
    assert np.abs(np.diff(g, axis=1)).max() < 0.01
    win = (slice(0, 40), slice(0, 40))  # a corner far from the holder
    expected = n * g[win]
    z = (img[win] - expected) / np.sqrt(expected)
    assert abs(z.mean()) < 5 / 40 and 0.9 < z.std() < 1.1
    assert np.abs(z).max() < 5.5
    # the noise-free image there is photons * gain, rounded
    assert np.array_equal(det(POSE0, photons=n, seed=3).expose(0, POSE0, 1).image[win],
                          np.rint(n * g[win]).astype(np.uint16))


def test_pvc_attenuates_more_than_brick_per_length():
    allsol = phantom.solids(SC.holder, SC.sample)
    mu = {}
    for name, material in (("pvc plate", "pvc"), ("brick", "abs")):
        sol = [s for s in allsol if s.name.startswith(name)]
        d = det(POSE0, solids=sol, gain_amplitude=0.0)
        length = path_lengths(d.geometry, [s.transformed(POSE0) for s in sol])[material]
        sel = (length > 0.004) & (length < 0.035)  # comparable path lengths, 4 to 35 mm
        assert sel.sum() > 10
        img = d.expose(0.0, POSE0, 1.0).image.astype(float)
        mu[material] = np.median(-np.log(img[sel] / PHOTONS) / length[sel])
    assert mu["pvc"] > 3 * mu["abs"]
    assert mu["pvc"] == pytest.approx(phantom.MU_PER_M["pvc"], rel=0.02)
    assert mu["abs"] == pytest.approx(phantom.MU_PER_M["abs"], rel=0.05)


def test_phantom_layout():
    sol = phantom.solids(SC.holder, SC.sample)
    names = [s.name for s in sol]
    assert sum(n.startswith("helix sphere") for n in names) == 50
    assert sum(n.startswith("screw head") for n in names) == 2
    ri = SC.holder.cylinder_inner_diameter_m / 2
    for s in sol:
        if s.name.startswith(("brick", "pvc", "screw")):
            pts = s.bounding_points()
            assert np.all(np.hypot(pts[:, 0], pts[:, 1]) < ri + 1e-9), s.name  # inside the bore
            assert np.all(pts[:, 2] >= SC.sample.plate_height_m - 1e-9), s.name  # on the plate
    pvc = next(s for s in sol if s.name == "pvc plate")
    normal = pvc.params["rotation"][:, 1]
    assert 0.05 < abs(normal[2]) < 0.95  # tilted: neither parallel nor normal to the plate


def test_detector_interface_imports_no_sim_or_pybullet():
    code = ("import sys, drivers.detector\n"
            "bad = [m for m in sys.modules if m.split('.')[0] in ('pybullet', 'pybullet_data', 'sim')]\n"
            "assert not bad, bad")
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
