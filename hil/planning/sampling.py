"""Way-points of an acquisition: view directions sampled on the sphere or on a circle.

Frames and units. A way-point is a *view direction* ``d``: a unit vector in the sample
frame (``sample_centre`` of ``drivers.robot_model.holder_frames``, z along the holder /
cylinder axis) that gives the direction of the X-ray beam (lab +x, from the source to the
detector) as seen from the sample. With ``R`` the lab-from-sample rotation, ``R @ d = e_x``.
The roll about the beam axis is free: rotating the sample about lab x does not change the
ray it is crossed by. For maps, longitude = ``atan2(d_y, d_x)`` and latitude = ``asin(d_z)``,
both in rad.

Spherical sets are the centres of the HEALPix pixels (Gorski et al. 2005) in ring order, as
in Pekel et al.: N_pix = 12 n_side^2 pixels of equal area 4 pi / N_pix sr each. Circular
sets are the rotations of a rotation stage: the sample turns about its own axis, so the beam
sweeps the sample's equator.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import healpy
import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import min_weight_full_bipartite_matching
from scipy.spatial import cKDTree

from drivers.config import TrajectoryConfig

_GOLDEN_ANGLE_RAD = math.pi * (3.0 - math.sqrt(5.0))


@dataclass(frozen=True, eq=False)
class Waypoint:
    """One acquisition way-point.

    Attributes:
        index: position in the sampled set (0-based, in the order listed).
        pixel: HEALPix pixel number in ring order (spherical; of the grid of
            ``effective_n_side``), or the step k of the circle (circular).
        direction: (3,) unit view direction in the sample frame (a read-only array).

    Equal when index, pixel and every component of direction are equal; hashable.
    """

    index: int
    pixel: int
    direction: np.ndarray

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Waypoint):
            return NotImplemented
        return (self.index == other.index and self.pixel == other.pixel
                and bool(np.array_equal(self.direction, other.direction)))

    def __hash__(self) -> int:
        return hash((self.index, self.pixel, tuple(float(v) for v in self.direction)))

    @property
    def lon_rad(self) -> float:
        """Longitude of the view direction, ``atan2(d_y, d_x)``, rad in (-pi, pi]."""
        return math.atan2(float(self.direction[1]), float(self.direction[0]))

    @property
    def lat_rad(self) -> float:
        """Latitude of the view direction, ``asin(d_z)`` (z = holder axis), rad in [-pi/2, pi/2]."""
        return math.asin(max(-1.0, min(1.0, float(self.direction[2]))))


def effective_n_side(traj: TrajectoryConfig) -> int:
    """The HEALPix resolution the spherical way-points are taken from.

    ``traj.n_side`` if ``traj.count`` is 0, else the smallest n_side' >= traj.n_side with
    12 n_side'^2 >= traj.count.
    """
    n = traj.n_side
    while traj.count > 0 and 12 * n * n < traj.count:
        n += 1
    return n


def sample_waypoints(traj: TrajectoryConfig) -> tuple[Waypoint, ...]:
    """The way-points of ``traj``, in their sampled order.

    spherical, ``count == 0``: the centres of all 12 n_side^2 HEALPix pixels
    (``healpy.pix2vec(n_side, ipix, nest=False)``), in ring order.

    spherical, ``count > 0``: ``count`` pixels of the grid of ``effective_n_side(traj)``,
    listed in ring order. They are the pixels nearest to a Fibonacci (golden-spiral) lattice
    of ``count`` points, ``z_k = 1 - (2k+1)/count``, ``lon_k = k * pi (3 - sqrt 5)``, which is
    equal-area by construction (each point stands for 4 pi / count sr: equal z steps are
    equal areas). Each lattice point gets its own pixel by a minimum-weight one-to-one
    matching on the squared distances to its nearest pixels, so the subset keeps the
    lattice's equal area coverage (every HEALPix base pixel holds count/12 of them, within a
    few) and its near-uniform spacing. (Every k-th pixel in ring order is equal-area in z but
    clusters within a ring; greedy farthest-point selection spaces the points but leaves
    areas of different densities on the grid.)

    circular: ``circular_count`` directions ``(cos t, sin t, 0)``, ``t = 2 pi k / N``.

    selected: the spherical set, as the candidates the planner selects from.
    """
    if traj.kind == "circular":
        n = traj.circular_count
        t = 2.0 * np.pi * np.arange(n) / n
        dirs = np.stack([np.cos(t), np.sin(t), np.zeros(n)], axis=1)
        pixels = np.arange(n)
    elif traj.kind in ("spherical", "selected"):  # selected: the candidates are the spherical set
        n_side = effective_n_side(traj)
        n_pix = healpy.nside2npix(n_side)
        all_dirs = np.stack(healpy.pix2vec(n_side, np.arange(n_pix), nest=False), axis=1)
        if traj.count > 0 and traj.count < n_pix:
            pixels = fibonacci_subset(all_dirs, traj.count)
        else:
            pixels = np.arange(n_pix)
        dirs = all_dirs[pixels]
    else:
        raise ValueError(f"trajectory.kind = {traj.kind!r}: allowed 'spherical', 'circular', 'selected'")
    out = []
    for i, (p, d) in enumerate(zip(pixels, dirs, strict=True)):
        d = np.array(d, dtype=float)
        d /= np.linalg.norm(d)
        d.setflags(write=False)
        out.append(Waypoint(index=i, pixel=int(p), direction=d))
    return tuple(out)


def fibonacci_directions(count: int) -> np.ndarray:
    """(count, 3) unit vectors of the Fibonacci (golden-spiral) lattice, equal-area in z."""
    k = np.arange(count)
    z = 1.0 - (2.0 * k + 1.0) / count
    lon = k * _GOLDEN_ANGLE_RAD
    r = np.sqrt(np.clip(1.0 - z * z, 0.0, None))
    return np.stack([r * np.cos(lon), r * np.sin(lon), z], axis=1)


def fibonacci_subset(pixel_dirs: np.ndarray, count: int) -> np.ndarray:
    """Indices (sorted) of ``count`` of the unit vectors ``pixel_dirs`` (N, 3) matched one-to-one to a
    Fibonacci lattice of ``count`` points (min-weight matching on squared distances)."""
    targets = fibonacci_directions(count)
    tree = cKDTree(pixel_dirs)
    k = 12
    rows = np.arange(count)
    while True:
        kk = min(k, len(pixel_dirs))
        dist, idx = tree.query(targets, k=kk)
        # +1e-12: an exact hit is still an edge (a sparse matrix has no explicit zeros)
        weights = csr_matrix(((dist ** 2 + 1e-12).ravel(), (np.repeat(rows, kk), idx.ravel())),
                             shape=(count, len(pixel_dirs)))
        try:
            _, cols = min_weight_full_bipartite_matching(weights)
            break
        except ValueError:  # no one-to-one matching among the k nearest: widen
            if kk == len(pixel_dirs):
                raise
            k *= 2
    return np.sort(cols)


def lab_from_sample_rotation(direction: np.ndarray, roll_rad: float = 0.0) -> np.ndarray:
    """The lab-from-sample rotation (3, 3) that views the sample along ``direction``.

    ``R @ direction = e_x``: the beam (lab +x) runs along ``direction`` through the sample.

    Roll 0: of all such rotations, the one that brings the sample axis z closest to lab +z
    (``R[2, 2]`` largest): lab z seen from the sample is the part of sample z normal to
    ``direction``, normalised. For ``direction = +-z`` (sample axis along the beam) that part
    vanishes and lab z is taken along ``-+`` sample x, the limit approached along longitude 0.
    ``roll_rad`` then rotates the sample about lab x by that angle (right-handed, rad):
    ``R = Rx(roll_rad) @ R_0``.

    Args:
        direction: (3,) view direction in the sample frame (normalised here).
        roll_rad: roll about the beam axis, rad.
    """
    d = np.asarray(direction, dtype=float)
    d = d / np.linalg.norm(d)
    z_perp = np.array([0.0, 0.0, 1.0]) - d[2] * d
    n = np.linalg.norm(z_perp)
    if n < 1e-9:
        z_perp = np.array([-math.copysign(1.0, d[2]), 0.0, 0.0])
        z_perp -= (z_perp @ d) * d
        n = np.linalg.norm(z_perp)
    r3 = z_perp / n          # lab z in the sample frame
    r2 = np.cross(r3, d)     # lab y in the sample frame
    r0 = np.stack([d, r2, r3])
    c, s = math.cos(roll_rad), math.sin(roll_rad)
    rx = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
    return rx @ r0


def view_direction(lab_from_sample: np.ndarray) -> np.ndarray:
    """The view direction (3,) in the sample frame of a lab-from-sample rotation: R^T e_x."""
    return np.asarray(lab_from_sample, dtype=float)[0, :3].copy()
