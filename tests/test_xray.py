"""sim.xray: the cone-beam geometry, exact path lengths and Beer-Lambert images."""

from __future__ import annotations

import time

import numpy as np
import pytest

from drivers.config import HolderConfig, LabConfig
from drivers.robot_model import helix_points
from sim.xray import (MU_PER_M, ConeBeamGeometry, beer_lambert, box_path_length, cylinder_path_length,
                      expected_counts, sphere_path_length)

LAB = LabConfig()
SID = LAB.source_to_isocentre_m
SDD = LAB.source_to_isocentre_m + LAB.isocentre_to_detector_m


@pytest.fixture(scope="module")
def geo():
    return ConeBeamGeometry.from_lab(LAB, binning=4)


def odd_geometry(n: int = 101, pitch: float = 600e-6) -> ConeBeamGeometry:
    """The lab distances with an odd pixel count, so one pixel sits on the central ray."""
    return ConeBeamGeometry(source_m=(-SID, 0, 0), detector_centre_m=(LAB.isocentre_to_detector_m, 0, 0),
                            u_m=(0, -pitch, 0), v_m=(0, 0, -pitch), cols=n, rows=n)


def test_from_lab_geometry(geo):
    assert (geo.cols, geo.rows) == (720, 720)
    assert np.allclose(geo.source_m, (-1.36, 0, 0)) and np.allclose(geo.detector_centre_m, (0.79, 0, 0))
    assert np.allclose(geo.u_m, (0, -600e-6, 0)) and np.allclose(geo.v_m, (0, 0, -600e-6))
    assert np.allclose(geo.principal_point, (359.5, 359.5))
    pc = geo.pixel_centres()
    assert pc.shape == (720, 720, 3)
    assert np.allclose(pc.mean(axis=(0, 1)), geo.detector_centre_m)
    # column grows towards -y, row grows downwards (-z)
    assert pc[0, 1, 1] < pc[0, 0, 1] and pc[1, 0, 2] < pc[0, 0, 2]


def test_project_points_matches_matrix_and_pixel_centres(geo):
    rng = np.random.default_rng(1)
    pts = rng.uniform(-0.1, 0.1, (200, 3))
    cr = geo.project_points(pts)
    h = np.hstack([pts, np.ones((len(pts), 1))]) @ geo.projection_matrix().T
    assert np.all(h[:, 2] > 0)
    assert np.max(np.abs(cr - h[:, :2] / h[:, 2:3])) < 1e-9
    # pixel centres project onto their own indices; the isocentre onto the principal point
    pc = geo.pixel_centres()
    assert np.allclose(geo.project_points(pc[[0, 10, 719], [0, 500, 719]]), [[0, 0], [500, 10], [719, 719]],
                       atol=1e-9)
    assert np.allclose(geo.project_points([[0, 0, 0]]), [[359.5, 359.5]], atol=1e-9)
    # magnification: a point 1 mm along +z at the isocentre moves up (row decreases) by SDD/SID mm
    d = geo.project_points([[0, 0, 1e-3]])[0] - (359.5, 359.5)
    assert np.allclose(d, (0, -1e-3 * SDD / SID / 600e-6), atol=1e-9)


def test_matrix_for_a_tilted_detector():
    g = ConeBeamGeometry(source_m=(-1.0, 0.1, -0.05), detector_centre_m=(0.7, 0.02, 0.03),
                         u_m=(0.0001, -0.0005, 0.00002), v_m=(0.00003, 0.00001, -0.0005), cols=300, rows=200)
    pts = np.random.default_rng(2).uniform(-0.05, 0.05, (50, 3))
    h = np.hstack([pts, np.ones((50, 1))]) @ g.projection_matrix().T
    assert np.max(np.abs(g.project_points(pts) - h[:, :2] / h[:, 2:3])) < 1e-9


def test_sphere_disc_at_isocentre(geo):
    r = 0.010
    L = sphere_path_length(geo, [[0, 0, 0]], r)
    disc = L > 0
    cols, rows = np.meshgrid(np.arange(geo.cols), np.arange(geo.rows))
    assert abs(np.average(cols, weights=L) - 359.5) < 1e-6
    assert abs(np.average(rows, weights=L) - 359.5) < 1e-6
    expected_radius = r * SDD / SID / 600e-6  # ~26.3 px
    assert abs(np.sqrt(disc.sum() / np.pi) - expected_radius) < 0.5
    # the shadow edge: the farthest lit pixel centre from the principal point
    dist = np.hypot(cols - 359.5, rows - 359.5)
    assert abs(dist[disc].max() - expected_radius) < 0.5
    assert L.max() <= 2 * r + 1e-15 and L.max() > 2 * r * 0.999


def test_sphere_max_chord_equals_diameter_on_the_central_ray():
    g = odd_geometry()
    L = sphere_path_length(g, [[0, 0, 0]], 0.004)
    assert L[50, 50] == pytest.approx(0.008, abs=1e-12)
    assert L.max() == pytest.approx(0.008, abs=1e-12)


def test_two_mm_sphere_is_about_2p6_binned_pixels(geo):
    r = HolderConfig().sphere_diameter_m / 2
    L = sphere_path_length(geo, [[0, 0, 0]], r)
    radius_px = np.sqrt((L > 0).sum() / np.pi)
    assert r * SDD / SID / 600e-6 == pytest.approx(2.6, abs=0.05)
    assert radius_px == pytest.approx(2.6, abs=0.3)
    # volume conservation: the sum of chord x pixel area at the isocentre is the sphere volume
    pix_area_iso = (600e-6 * SID / SDD) ** 2
    assert L.sum() * pix_area_iso == pytest.approx(4 / 3 * np.pi * r ** 3, rel=0.05)


def test_sphere_prefilter_matches_brute_force():
    g = odd_geometry(61, pitch=2e-3)
    rng = np.random.default_rng(3)
    centres = rng.uniform(-0.03, 0.03, (8, 3))
    r = 0.004
    e, length = g.rays()
    brute = np.zeros((g.rows, g.cols))
    for c in centres:
        w = c - g.source_m
        tc = e @ w
        d2 = w @ w - tc ** 2
        brute += np.where(d2 < r * r, 2 * np.sqrt(np.maximum(r * r - d2, 0)), 0)
    assert np.allclose(sphere_path_length(g, centres, r), brute, atol=1e-15)
    # a sphere off the detector contributes nothing
    assert not sphere_path_length(g, [[0, 1.0, 0]], r).any()


def test_fifty_helix_spheres_full_detector_are_fast(geo):
    holder = HolderConfig()
    centres = helix_points(holder) - (0, 0, 0.05)
    r = holder.sphere_diameter_m / 2
    sphere_path_length(geo, centres, r)  # warm-up
    t = time.perf_counter()
    L = sphere_path_length(geo, centres, r)
    elapsed = time.perf_counter() - t
    assert elapsed < 1.0, elapsed
    assert L.max() <= 2 * r * 3 + 1e-12 and L.max() > 0
    # every sphere projects where its centre does
    cr = np.rint(geo.project_points(centres)).astype(int)
    assert np.all(L[cr[:, 1], cr[:, 0]] > 0)


def test_cylinder_chord_perpendicular_to_axis():
    g = odd_geometry()
    R, h = 0.045, 0.118
    L = cylinder_path_length(g, (0, 0, -h / 2), (0, 0, 1), R, h)
    # row 50 lies in the plane z = 0, perpendicular to the axis; the ray's distance from the
    # axis is SID * sin(angle) for the fan angle of each column
    e, _ = g.rays()
    d = SID * np.linalg.norm(np.cross(e[50], (1.0, 0, 0)), axis=-1)
    expected = np.where(d < R, 2 * np.sqrt(np.maximum(R * R - d * d, 0)), 0)
    assert np.allclose(L[50], expected, atol=1e-12)
    assert L[50, 50] == pytest.approx(2 * R, abs=1e-12)
    # a tube is outer minus inner: through the axis, the two walls
    tube = L - cylinder_path_length(g, (0, 0, -h / 2), (0, 0, 1), 0.025, h)
    assert tube[50, 50] == pytest.approx(2 * (0.045 - 0.025), abs=1e-12)


def test_cylinder_along_the_beam_and_caps():
    g = odd_geometry()
    L = cylinder_path_length(g, (-0.03, 0, 0), (1, 0, 0), 0.01, 0.06)
    assert L[50, 50] == pytest.approx(0.06, abs=1e-12)  # along the axis: the height
    # a cylinder whose axis misses the isocentre, short: caps cut the chord
    L2 = cylinder_path_length(g, (0, 0, -0.001), (0, 0, 1), 0.02, 0.002)
    assert L2[50, 50] == pytest.approx(0.04, abs=1e-12)
    assert L2[0, 50] == 0.0  # rays far above the thin disc miss it


def test_box_path_lengths():
    g = odd_geometry()
    half = (0.015, 0.010, 0.020)
    L = box_path_length(g, (0, 0, 0), np.eye(3), half)
    assert L[50, 50] == pytest.approx(0.030, abs=1e-12)
    rz = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])  # box x along lab y
    L = box_path_length(g, (0, 0, 0), rz, half)
    assert L[50, 50] == pytest.approx(0.020, abs=1e-12)
    # a cube rotated 45 deg about z: the central ray crosses its diagonal
    c, s = np.cos(np.pi / 4), np.sin(np.pi / 4)
    L = box_path_length(g, (0, 0, 0), [[c, -s, 0], [s, c, 0], [0, 0, 1]], (0.01, 0.01, 0.01))
    assert L[50, 50] == pytest.approx(0.02 * np.sqrt(2), abs=1e-12)
    # shadow of the unrotated box: its width in columns matches the magnified extent
    L = box_path_length(g, (0, 0, 0), np.eye(3), (0.001, 0.010, 0.020))
    assert 0 < L[50, 50 + int(0.0099 * SDD / SID / 600e-6)] and L[50, 50 + int(0.0101 * SDD / SID / 600e-6) + 1] == 0


def test_beer_lambert_noise_free_and_poisson():
    shape = (64, 64)
    L = {"aluminium": np.full(shape, 0.002), "pom": np.full(shape, 0.02)}
    mu = MU_PER_M
    expected = 20000 * np.exp(-(mu["aluminium"] * 0.002 + mu["pom"] * 0.02))
    assert np.allclose(expected_counts(L, mu, 20000), expected, rtol=1e-14)
    img = beer_lambert(L, mu, 20000, None, None)
    assert img.dtype == np.uint16 and np.all(img == np.rint(expected))
    gain = np.full(shape, 0.5)
    assert np.all(beer_lambert(L, mu, 20000, gain, None) == np.rint(expected * 0.5))
    noisy = beer_lambert(L, mu, 20000, None, np.random.default_rng(7))
    se = np.sqrt(expected / noisy.size)
    assert abs(noisy.mean() - expected) < 3 * se
    assert noisy.std() == pytest.approx(np.sqrt(expected), rel=0.05)
    again = beer_lambert(L, mu, 20000, None, np.random.default_rng(7))
    assert np.array_equal(noisy, again)
    # clipping to uint16
    assert beer_lambert({"pom": np.zeros(shape)}, mu, 1e6).max() == 65535
    with pytest.raises(KeyError):
        beer_lambert({"lead": np.zeros(shape)}, mu, 1000)


def test_attenuation_constants_are_plausible():
    assert set(MU_PER_M) == {"aluminium", "pom", "pvc"}
    assert MU_PER_M["aluminium"] > MU_PER_M["pvc"] > MU_PER_M["pom"] > 0


def test_sphere_image_through_beer_lambert(geo):
    holder = HolderConfig()
    centres = helix_points(holder) - (0, 0, 0.05)
    Ls = sphere_path_length(geo, centres, holder.sphere_diameter_m / 2)
    img = beer_lambert({"aluminium": Ls}, MU_PER_M, 10000, None, None)
    assert img.max() == 10000 and img.min() == np.rint(10000 * np.exp(-MU_PER_M["aluminium"] * Ls.max()))
