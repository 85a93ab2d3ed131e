"""How completely a set of X-ray source positions samples the sample: a discrete Tuy/Radon score.

Tuy's condition: a cone-beam trajectory reconstructs a point exactly when every plane through
the point meets the trajectory (the source path). A plane through a point ``v`` with unit
normal ``n`` is *measured* by a source at ``s`` when ``s`` lies on it, here within an angle
``eps`` seen from ``v``::

    |n . (s - v)| <= |s - v| sin(eps)

The score discretises Tuy's condition over a region (the sample's box):

* the *elements* are pairs (point, plane): the ``region_points``^3 points of a grid over the
  region, and through each point the planes whose normals are the ``6 n^2`` HEALPix pixel
  centres of one hemisphere (``n = plane_n_side``; a plane's normal and its opposite are
  the same plane), turned by a fixed pseudo-random rotation per point (seed 0), so that
  the elements together sample plane orientations ``region_points^3`` times more densely
  than one set of normals would;
* ``eps = atan(resolution / (2 D))`` with ``D`` the region's diagonal: half of the angular
  step at which views of an object ``D`` across resolve ``resolution`` (Crowther's
  criterion), so a plane counts as measured when a source lies within half a step of it;
* an element's weight is 1, or ``1 + face_weight`` when the plane's normal is within
  ``face_angle_deg`` of one of ``face_normals`` (the task weight: the planes that hold a
  face of interest are where its edge is measured sharply);
* a source set's *completeness* is ``sum_e w_e min(c_e, r) / r / sum_e w_e``, with ``c_e``
  the number of its sources that measure element ``e`` and ``r = redundancy``. With
  ``r = 1`` it is the weighted fraction of (point, plane) pairs that meet the trajectory.

The completeness is in [0, 1]; it is monotone and submodular in the set (a sum of concave
functions of counts), which is what makes greedy selection (``hil.planning.selection``)
come within ``1 - 1/e`` of the best set. Known cases (tests/test_view_selection.py): a dense
full sphere of sources around the region measures every plane (1.0); a dense circle
measures every plane through a point of its own plane, and through a point at height ``h``
above it the planes with ``|n_z| <= R / sqrt(R^2 + h^2)`` (so a fraction ``R / sqrt(R^2 + h^2)``
of uniformly spread normals, ``eps -> 0``).

Frames and units: the sample frame (``sample_centre`` of ``drivers.robot_model.holder_frames``,
the isocentre at every view), m. A view direction ``d`` (``hil.planning.sampling``) has its
source at ``-source_to_isocentre_m * d``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Sequence

import healpy
import numpy as np
from scipy.sparse import csr_matrix

from drivers.config import LabConfig, SelectionConfig

#: Fixed seed of the per-point rotations of the plane normals: part of the score's definition.
NORMALS_SEED = 0


@dataclass(frozen=True)
class Coverage:
    """Which candidate sources measure which elements.

    Attributes:
        cover: (S, E) sparse 0/1 matrix: source i measures element e.
        weights: (E,) element weights, summing to 1.
        redundancy: sources an element needs to count fully (r).
        tolerance_rad: the plane tolerance eps, rad.
    """

    cover: csr_matrix
    weights: np.ndarray
    redundancy: int
    tolerance_rad: float

    @property
    def n_sources(self) -> int:
        return int(self.cover.shape[0])

    def counts(self, selected: Sequence[int]) -> np.ndarray:
        """(E,) how many of the ``selected`` sources measure each element."""
        idx = np.asarray(list(selected), dtype=int)
        if not idx.size:
            return np.zeros(self.cover.shape[1])
        return np.asarray(self.cover[idx].sum(axis=0)).ravel()

    def score(self, selected: Sequence[int]) -> float:
        """The completeness of the ``selected`` sources (indices into the candidates), in [0, 1]."""
        c = self.counts(selected)
        return float(self.weights @ np.minimum(c, self.redundancy)) / self.redundancy

    def best(self) -> float:
        """The completeness of every candidate together: what no subset can exceed."""
        return self.score(range(self.n_sources))


def grid_points(lo_m: Sequence[float], hi_m: Sequence[float], n: int) -> np.ndarray:
    """(n^3, 3) points of an n x n x n grid spanning the box [lo, hi] (m), corners included
    (n = 1: its centre)."""
    lo, hi = np.asarray(lo_m, float), np.asarray(hi_m, float)
    axes = [np.array([(a + b) / 2]) if n == 1 else np.linspace(a, b, n) for a, b in zip(lo, hi, strict=True)]
    x, y, z = np.meshgrid(*axes, indexing="ij")
    return np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)


def hemisphere_normals(n_side: int) -> np.ndarray:
    """(6 n_side^2, 3) unit normals: the HEALPix pixel centres of one hemisphere (z > 0, and of
    the equator's ring the half with longitude in [0, pi))."""
    v = np.stack(healpy.pix2vec(n_side, np.arange(healpy.nside2npix(n_side))), axis=1)
    lon = np.arctan2(v[:, 1], v[:, 0]) % (2 * math.pi)
    keep = (v[:, 2] > 1e-12) | ((np.abs(v[:, 2]) <= 1e-12) & (lon < math.pi - 1e-12))
    return v[keep]


def point_rotations(count: int, seed: int = NORMALS_SEED) -> np.ndarray:
    """(count, 3, 3) rotations, uniformly random (normalised Gaussian quaternions), seeded."""
    q = np.random.default_rng(seed).standard_normal((count, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], axis=-1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], axis=-1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], axis=-1)], axis=1)


def plane_tolerance_rad(selection: SelectionConfig) -> float:
    """eps = atan(resolution / (2 D)), D the region's diagonal (m): rad."""
    diag = float(np.linalg.norm(np.subtract(selection.region_hi_m, selection.region_lo_m)))
    return math.atan(selection.resolution_m / (2.0 * max(diag, 1e-9)))


def coverage(sources_m: np.ndarray, points_m: np.ndarray, normals: np.ndarray, tolerance_rad: float,
             redundancy: int = 1, rotations: Optional[np.ndarray] = None,
             face_normals: Sequence[Sequence[float]] = (), face_weight: float = 0.0,
             face_angle_rad: float = 0.0) -> Coverage:
    """The coverage of the elements (point, plane) by the candidate sources.

    Args:
        sources_m: (S, 3) candidate source positions, m.
        points_m: (M, 3) the region's points, m.
        normals: (P, 3) unit plane normals, the same set through every point before rotation.
        tolerance_rad: eps, rad.
        redundancy: r.
        rotations: (M, 3, 3) the rotation of the normals at each point (None: no rotation).
        face_normals, face_weight, face_angle_rad: the task weight (module docstring).

    Element ``m * P + p`` is plane ``p`` through point ``m``.
    """
    src = np.asarray(sources_m, float).reshape(-1, 3)
    pts = np.asarray(points_m, float).reshape(-1, 3)
    nrm = np.asarray(normals, float).reshape(-1, 3)
    m_count, p_count = len(pts), len(nrm)
    sin_eps = math.sin(tolerance_rad)
    faces = np.asarray(face_normals, float).reshape(-1, 3)
    if len(faces):
        faces = faces / np.linalg.norm(faces, axis=1, keepdims=True)
    cos_face = math.cos(face_angle_rad)
    rows: list[np.ndarray] = []
    cols: list[np.ndarray] = []
    weights = np.ones(m_count * p_count)
    for m, v in enumerate(pts):
        n_v = nrm if rotations is None else nrm @ np.asarray(rotations[m]).T
        u = src - v
        u /= np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-12)
        hit_p, hit_s = np.nonzero(np.abs(n_v @ u.T) <= sin_eps)
        rows.append(hit_s)
        cols.append(m * p_count + hit_p)
        if face_weight > 0 and len(faces):
            near = (np.abs(n_v @ faces.T) >= cos_face).any(axis=1)
            weights[m * p_count:(m + 1) * p_count] += face_weight * near
    r = np.concatenate(rows) if rows else np.zeros(0, int)
    c = np.concatenate(cols) if cols else np.zeros(0, int)
    cover = csr_matrix((np.ones(len(r)), (r, c)), shape=(len(src), m_count * p_count))
    return Coverage(cover=cover, weights=weights / weights.sum(), redundancy=int(redundancy),
                    tolerance_rad=float(tolerance_rad))


def source_positions(directions: np.ndarray, lab: LabConfig) -> np.ndarray:
    """(N, 3) source positions (m, sample frame) of view directions (N, 3): ``-SOD * d``."""
    d = np.asarray(directions, float).reshape(-1, 3)
    return -lab.source_to_isocentre_m * d / np.linalg.norm(d, axis=1, keepdims=True)


def coverage_for(selection: SelectionConfig, lab: LabConfig, directions: np.ndarray) -> Coverage:
    """The coverage of the ``[selection]`` score by the views ``directions`` (N, 3), sample frame."""
    pts = grid_points(selection.region_lo_m, selection.region_hi_m, selection.region_points)
    return coverage(source_positions(directions, lab), pts, hemisphere_normals(selection.plane_n_side),
                    plane_tolerance_rad(selection), selection.redundancy, point_rotations(len(pts)),
                    selection.face_normals, selection.face_weight, math.radians(selection.face_angle_deg))
