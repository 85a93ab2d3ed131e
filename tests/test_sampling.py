"""Way-point sampling (hil.planning.sampling): HEALPix pixel centres, even subsets, the circle, and
the lab-from-sample rotation of a view direction.

Directions are unit vectors in the sample frame (z = holder axis); angles in rad.
"""

from __future__ import annotations

import math

import healpy
import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from drivers.config import TrajectoryConfig
from hil.planning.sampling import (Waypoint, effective_n_side, fibonacci_directions, lab_from_sample_rotation,
                          sample_waypoints, view_direction)

E_X = np.array([1.0, 0.0, 0.0])


def _dirs(wps) -> np.ndarray:
    return np.array([w.direction for w in wps])


def _nn_angles(dirs: np.ndarray) -> np.ndarray:
    """Angle (rad) from each direction to its nearest neighbour in the set."""
    chord, _ = cKDTree(dirs).query(dirs, k=2)
    return 2.0 * np.arcsin(chord[:, 1] / 2.0)


def _spherical_triangle_area(a, b, c) -> np.ndarray:
    """Areas (sr) of spherical triangles with unit-vector corners (rows), van Oosterom-Strackee."""
    num = np.abs(np.einsum("ij,ij->i", a, np.cross(b, c)))
    den = 1.0 + np.einsum("ij,ij->i", a, b) + np.einsum("ij,ij->i", b, c) + np.einsum("ij,ij->i", c, a)
    return 2.0 * np.arctan2(num, den)


# ---------------------------------------------------------------------------------------
# HEALPix

@pytest.mark.parametrize("n_side", [1, 2, 10])
def test_spherical_waypoints_are_the_healpix_pixel_centres_in_ring_order(n_side):
    wps = sample_waypoints(TrajectoryConfig(kind="spherical", n_side=n_side))
    n_pix = 12 * n_side ** 2
    assert len(wps) == n_pix
    assert [w.index for w in wps] == list(range(n_pix))
    assert [w.pixel for w in wps] == list(range(n_pix))  # ring order, every pixel once
    # the centres from the pixel angles (an independent route through healpy): 1e-12 is
    # round-off of the trigonometry
    theta, phi = healpy.pix2ang(n_side, np.arange(n_pix), nest=False)
    expected = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], axis=1)
    np.testing.assert_allclose(_dirs(wps), expected, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(_dirs(wps), axis=1), 1.0, atol=1e-12)
    # ring order runs from the north pole to the south pole: z never increases
    assert np.all(np.diff(_dirs(wps)[:, 2]) <= 1e-12)


def test_longitude_and_latitude_follow_the_map_convention():
    wps = sample_waypoints(TrajectoryConfig(n_side=4))
    lon, lat = healpy.pix2ang(4, [w.pixel for w in wps], nest=False, lonlat=True)  # deg, lon in [0, 360)
    got_lon = np.degrees([w.lon_rad for w in wps]) % 360.0
    np.testing.assert_allclose(np.degrees([w.lat_rad for w in wps]), lat, atol=1e-9)
    np.testing.assert_allclose(np.minimum(np.abs(got_lon - lon), 360.0 - np.abs(got_lon - lon)), 0.0, atol=1e-9)


@pytest.mark.parametrize("n_side", [1, 4, 10])
def test_every_pixel_has_the_same_area(n_side):
    """The area of each pixel, measured from its boundary, is 4 pi / N_pix (healpy.nside2pixarea).

    The boundary is a polygon of 16 great-circle chords per curved pixel edge, triangulated
    around the centre; replacing the edges by chords changes an area by under 5e-4 of it
    (measured; it falls with the square of the number of chords), hence rtol 1e-3.
    """
    wps = sample_waypoints(TrajectoryConfig(n_side=n_side))
    pixarea = healpy.nside2pixarea(n_side)
    assert pixarea * len(wps) == pytest.approx(4.0 * math.pi, rel=1e-12)
    bounds = healpy.boundaries(n_side, np.array([w.pixel for w in wps]), step=16, nest=False)
    if bounds.ndim == 2:
        bounds = bounds[None]
    areas = []
    for w, b in zip(wps, bounds, strict=False):
        v = b.T
        centre = np.repeat(w.direction[None], len(v), axis=0)
        areas.append(_spherical_triangle_area(centre, v, np.roll(v, -1, axis=0)).sum())
    np.testing.assert_allclose(areas, pixarea, rtol=1e-3)


@pytest.mark.parametrize("n_side", [2, 10])
def test_pixel_centres_are_spread_uniformly(n_side):
    """Mean nearest-neighbour angle ~ the pixel size sqrt(pixel area) (healpy.nside2resol).

    Measured 0.97 of it for n_side 2..16; 10 % allows for the pattern of the grid. No two
    centres are closer than 0.75 of it (measured 0.82 at n_side 10, near the poles)."""
    nn = _nn_angles(_dirs(sample_waypoints(TrajectoryConfig(n_side=n_side))))
    resol = healpy.nside2resol(n_side)
    assert 0.9 * resol < nn.mean() < 1.1 * resol
    assert nn.min() > 0.75 * resol


# ---------------------------------------------------------------------------------------
# even subsets (trajectory.count)

def test_effective_n_side_is_the_smallest_grid_with_enough_pixels():
    assert effective_n_side(TrajectoryConfig(n_side=10, count=0)) == 10
    assert effective_n_side(TrajectoryConfig(n_side=10, count=100)) == 10
    assert effective_n_side(TrajectoryConfig(n_side=10, count=1200)) == 10
    assert effective_n_side(TrajectoryConfig(n_side=10, count=1201)) == 11
    assert effective_n_side(TrajectoryConfig(n_side=1, count=5000)) == 21  # 12*20^2 = 4800 < 5000


def test_count_equal_to_the_grid_gives_every_pixel():
    assert [w.pixel for w in sample_waypoints(TrajectoryConfig(n_side=4, count=192))] == list(range(192))


@pytest.mark.parametrize("n_side, count", [(10, 100), (10, 500), (10, 1000), (10, 1300), (4, 150)])
def test_count_subset_has_the_requested_size_in_ring_order(n_side, count):
    traj = TrajectoryConfig(n_side=n_side, count=count)
    wps = sample_waypoints(traj)
    ns = effective_n_side(traj)
    pixels = [w.pixel for w in wps]
    assert len(wps) == count
    assert [w.index for w in wps] == list(range(count))
    assert pixels == sorted(set(pixels))  # distinct, in ring order
    assert 0 <= pixels[0] and pixels[-1] < 12 * ns ** 2
    np.testing.assert_allclose(_dirs(wps), np.stack(healpy.pix2vec(ns, pixels), axis=1), atol=1e-12)


@pytest.mark.parametrize("n_side, count", [(10, 100), (10, 500), (10, 1000), (16, 2000)])
def test_count_subset_covers_equal_areas_equally_and_is_not_clustered(n_side, count):
    """Equal areas get equal numbers of way-points, and no two are much closer than the
    spacing of count equal-area cells.

    Each of the 12 HEALPix base pixels (1/12 of the sphere each) holds count/12 of them
    within 10 % (or 2 way-points for small sets; measured at most 8 %, from the matching of
    the Fibonacci lattice to a grid only a little finer than it). The smallest
    nearest-neighbour angle is at least half of sqrt(4 pi / count) (measured 0.6 .. 0.75;
    every k-th pixel in ring order gives 0.3 at count 100, clustering within rings)."""
    wps = sample_waypoints(TrajectoryConfig(n_side=n_side, count=count))
    dirs = _dirs(wps)
    per_base = np.bincount(healpy.vec2pix(1, *dirs.T), minlength=12)
    assert np.all(np.abs(per_base - count / 12) <= max(2.0, 0.1 * count / 12)), per_base
    assert _nn_angles(dirs).min() >= 0.5 * math.sqrt(4.0 * math.pi / count)


def test_fibonacci_lattice_is_equal_area_in_z():
    """Equal z steps are equal areas (Archimedes): every point owns a band of 2/count in z."""
    d = fibonacci_directions(300)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.diff(d[:, 2]), -2.0 / 300, atol=1e-12)


# ---------------------------------------------------------------------------------------
# circular

@pytest.mark.parametrize("n", [2, 7, 900])
def test_circular_waypoints_lie_on_the_equator_equally_spaced(n):
    wps = sample_waypoints(TrajectoryConfig(kind="circular", circular_count=n))
    dirs = _dirs(wps)
    assert len(wps) == n
    assert [w.pixel for w in wps] == list(range(n))
    np.testing.assert_allclose(dirs[:, 2], 0.0, atol=1e-15)  # the beam sweeps the sample's equator
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=1), 1.0, atol=1e-12)
    steps = np.diff(np.unwrap([w.lon_rad for w in wps] + [wps[0].lon_rad + 2 * math.pi]))
    np.testing.assert_allclose(steps, 2.0 * math.pi / n, atol=1e-12)
    assert wps[0].lon_rad == 0.0 and wps[0].lat_rad == 0.0


def test_waypoint_is_frozen_and_its_direction_read_only():
    w = sample_waypoints(TrajectoryConfig(n_side=1))[3]
    assert isinstance(w, Waypoint)
    with pytest.raises(AttributeError):  # dataclasses.FrozenInstanceError
        w.index = 5  # type: ignore[misc]
    with pytest.raises(ValueError):
        w.direction[0] = 2.0
    same = Waypoint(3, 3, w.direction.copy())
    assert w == same and hash(w) == hash(same)
    assert w != Waypoint(3, 3, -w.direction) and w != Waypoint(4, 3, w.direction)


# ---------------------------------------------------------------------------------------
# the lab-from-sample rotation

def _random_directions(n: int, seed: int) -> np.ndarray:
    v = np.random.default_rng(seed).normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def test_rotation_is_proper_and_maps_the_view_direction_to_the_beam():
    """R R^T = I, det R = 1, R d = e_x for random d and rolls; 1e-12 is round-off."""
    rng = np.random.default_rng(1)
    for d in _random_directions(200, 2):
        roll = rng.uniform(-4.0, 4.0)
        r = lab_from_sample_rotation(d * rng.uniform(0.5, 2.0), roll)  # any length: normalised
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(r) == pytest.approx(1.0, abs=1e-12)
        np.testing.assert_allclose(r @ d, E_X, atol=1e-12)
        np.testing.assert_allclose(view_direction(r), d, atol=1e-12)


def test_roll_rotates_the_sample_about_the_beam_axis():
    rng = np.random.default_rng(3)
    for d in _random_directions(50, 4):
        roll = rng.uniform(-math.pi, math.pi)
        r0, r = lab_from_sample_rotation(d, 0.0), lab_from_sample_rotation(d, roll)
        rx = Rotation.from_rotvec([roll, 0.0, 0.0]).as_matrix()
        np.testing.assert_allclose(r, rx @ r0, atol=1e-12)
        np.testing.assert_allclose(lab_from_sample_rotation(d, roll + 2 * math.pi), r, atol=1e-12)


@pytest.mark.slow  # the default suite's time (CI's 15 minutes); scripts/test.sh --slow runs it
def test_roll_zero_keeps_the_sample_axis_closest_to_lab_up():
    """At roll 0 the holder axis (sample z) points as high as any roll allows: compared with
    a sweep of 3600 rolls, and it is in the vertical plane of the beam (no lab y part)."""
    rolls = np.linspace(-math.pi, math.pi, 3600, endpoint=False)
    for d in _random_directions(30, 5):
        r0 = lab_from_sample_rotation(d, 0.0)
        heights = [lab_from_sample_rotation(d, a)[2, 2] for a in rolls]
        assert r0[2, 2] >= max(heights) - 1e-12
        assert r0[2, 2] == pytest.approx(math.sqrt(1.0 - d[2] ** 2), abs=1e-12)
        assert r0[1, 2] == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_rotation_along_the_sample_axis_is_the_limit_along_longitude_zero(sign):
    d = np.array([0.0, 0.0, sign])
    r = lab_from_sample_rotation(d, 0.0)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-15)
    np.testing.assert_allclose(r @ d, E_X, atol=1e-15)
    eps = 1e-7  # approach the pole along longitude 0: the rotation converges to r (error ~ eps)
    near = np.array([math.sin(eps), 0.0, sign * math.cos(eps)])
    np.testing.assert_allclose(lab_from_sample_rotation(near, 0.0), r, atol=1e-6)
