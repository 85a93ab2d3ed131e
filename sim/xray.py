"""A small, exact cone-beam X-ray projector (numpy only, no pybullet).

Frames and units. Lab frame as in ``drivers.config``: origin at the isocentre, x along the
central ray from the source to the detector, z up; lengths in m.

Detector convention (chosen here). Seen from the source looking along +x with z up, the
column index grows to the right and the row index grows downwards, as in an image:

* ``u_m`` (one column step) points along lab **-y** (times the binned pixel pitch),
* ``v_m`` (one row step) points along lab **-z** (times the binned pixel pitch),
* pixel (col, row) = (0, 0) is the *centre* of the first pixel; pixel centres are at
  ``detector_centre + (col - (cols-1)/2) u + (row - (rows-1)/2) v``, so the principal point
  (foot of the perpendicular from the source) of the static lab geometry is at
  ((cols-1)/2, (rows-1)/2), e.g. (359.5, 359.5) for 720 x 720 binned pixels.

Path lengths are exact line integrals (m) along the segment from the source to each pixel
centre (a point-sampled detector: no pixel-area integration, no focal-spot blur). Everything
beyond the detector or behind the source does not count.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Optional

import numpy as np

from drivers.config import LabConfig

#: Approximate linear attenuation coefficients (1/m) at an effective energy of about 30 keV
#: (a plausible effective energy of a ~45 kV tungsten spectrum behind a little filtration).
#: Each is a mass attenuation coefficient (with coherent scattering) read from NIST
#: XCOM-like tables, mixed by weight fraction for the compounds, times a nominal density:
#: aluminium ~1.13 cm^2/g x 2.70 g/cm^3; POM (CH2O)n ~0.33 cm^2/g x 1.41 g/cm^3;
#: PVC (C2H3Cl)n ~1.1 cm^2/g x 1.38 g/cm^3. Treat them as good to roughly 10-20 %: they are
#: monochromatic stand-ins (no beam hardening) and depend strongly on the assumed energy.
MU_PER_M: dict[str, float] = {
    "aluminium": 300.0,
    "pom": 47.0,
    "pvc": 160.0,
}


def _vec3(x, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=float).reshape(-1)
    if a.shape != (3,):
        raise ValueError(f"{name} must have 3 components, got shape {np.shape(x)}")
    return a


@dataclass(frozen=True)
class ConeBeamGeometry:
    """A point source and a flat detector of ``rows`` x ``cols`` pixels.

    ``u_m``/``v_m`` are the lab vectors of one column/row step (direction times pitch);
    ``detector_centre_m`` is the centre of the active area (see the module docstring for
    the pixel-index convention). u and v need not be orthogonal to the source direction,
    but must not be parallel to each other.
    """

    source_m: np.ndarray
    detector_centre_m: np.ndarray
    u_m: np.ndarray
    v_m: np.ndarray
    cols: int
    rows: int

    def __post_init__(self):
        for name in ("source_m", "detector_centre_m", "u_m", "v_m"):
            object.__setattr__(self, name, _vec3(getattr(self, name), name))
        if int(self.cols) < 1 or int(self.rows) < 1:
            raise ValueError("cols and rows must be >= 1")
        object.__setattr__(self, "cols", int(self.cols))
        object.__setattr__(self, "rows", int(self.rows))
        if np.linalg.norm(np.cross(self.u_m, self.v_m)) == 0.0:
            raise ValueError("u_m and v_m must not be parallel")

    @classmethod
    def from_lab(cls, lab: LabConfig, binning: int = 4) -> "ConeBeamGeometry":
        """The lab's static geometry: source at (-SID, 0, 0), detector centre at
        (+isocentre-to-detector, 0, 0), u along -y, v along -z, pitch x binning,
        ``detector_cols // binning`` x ``detector_rows // binning`` pixels."""
        if int(binning) < 1:
            raise ValueError("binning must be >= 1")
        b = int(binning)
        pitch = lab.detector_pixel_pitch_m * b
        return cls(source_m=np.array([-lab.source_to_isocentre_m, 0.0, 0.0]),
                   detector_centre_m=np.array([lab.isocentre_to_detector_m, 0.0, 0.0]),
                   u_m=np.array([0.0, -pitch, 0.0]), v_m=np.array([0.0, 0.0, -pitch]),
                   cols=lab.detector_cols // b, rows=lab.detector_rows // b)

    # -- pixels ---------------------------------------------------------------------------

    @property
    def first_pixel_m(self) -> np.ndarray:
        """Lab position of the centre of pixel (col, row) = (0, 0)."""
        return (self.detector_centre_m - 0.5 * (self.cols - 1) * self.u_m
                - 0.5 * (self.rows - 1) * self.v_m)

    @property
    def principal_point(self) -> np.ndarray:
        """(col, row) of the foot of the perpendicular from the source onto the detector."""
        n = np.cross(self.u_m, self.v_m)
        n = n / np.linalg.norm(n)
        foot = self.source_m + np.dot(self.detector_centre_m - self.source_m, n) * n
        return self._plane_coords(foot[None, :])[0]

    def pixel_centres(self) -> np.ndarray:
        """(rows, cols, 3) lab positions of the pixel centres, m."""
        c = np.arange(self.cols, dtype=float)
        r = np.arange(self.rows, dtype=float)
        return (self.first_pixel_m[None, None, :] + c[None, :, None] * self.u_m[None, None, :]
                + r[:, None, None] * self.v_m[None, None, :])

    def _plane_coords(self, p: np.ndarray) -> np.ndarray:
        """(col, row) of points lying in the detector plane (least squares in (u, v))."""
        a = np.stack([self.u_m, self.v_m], axis=1)  # 3x2
        sol, *_ = np.linalg.lstsq(a, (p - self.first_pixel_m).T, rcond=None)
        return sol.T

    # -- projection -----------------------------------------------------------------------

    def project_points(self, points) -> np.ndarray:
        """(N, 2) pixel coordinates (col, row) of lab points (N, 3), by intersecting the
        ray from the source through each point with the detector plane. Points in the
        plane through the source parallel to the detector give inf/nan."""
        p = np.atleast_2d(np.asarray(points, dtype=float))
        n = np.cross(self.u_m, self.v_m)
        d = p - self.source_m
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.dot(self.detector_centre_m - self.source_m, n) / (d @ n)
        hit = self.source_m + t[:, None] * d
        return self._plane_coords(hit)

    def projection_matrix(self) -> np.ndarray:
        """3x4 matrix P with P @ (x, y, z, 1) proportional to (col, row, 1), lab in m.

        With A = [u, v, first_pixel - source] (columns), a point X and its pixel (c, r)
        satisfy X - S = lambda * A (c, r, 1), hence P = A^-1 [I | -S]; the third
        homogeneous coordinate is positive for points in front of the source.
        """
        a = np.stack([self.u_m, self.v_m, self.first_pixel_m - self.source_m], axis=1)
        ainv = np.linalg.inv(a)
        return np.hstack([ainv, -(ainv @ self.source_m)[:, None]])

    def rays(self, row_slice: slice = slice(None), col_slice: slice = slice(None)):
        """Unit directions (r, c, 3) and lengths (r, c) from the source to the pixel centres
        of a window."""
        c = np.arange(self.cols, dtype=float)[col_slice]
        r = np.arange(self.rows, dtype=float)[row_slice]
        p = (self.first_pixel_m[None, None, :] + c[None, :, None] * self.u_m[None, None, :]
             + r[:, None, None] * self.v_m[None, None, :])
        d = p - self.source_m
        length = np.linalg.norm(d, axis=-1)
        return d / length[..., None], length


# ---------------------------------------------------------------------------------------
# exact path lengths

def _clip_interval(t0: np.ndarray, t1: np.ndarray, length: np.ndarray) -> np.ndarray:
    """Length of [t0, t1] intersected with [0, length] (0 where empty or nan)."""
    lo = np.maximum(t0, 0.0)
    hi = np.minimum(t1, length)
    out = hi - lo
    return np.where(np.isfinite(out) & (out > 0.0), out, 0.0)


def pixel_window(geometry: ConeBeamGeometry, points: np.ndarray):
    """(row slice, col slice) of the pixels that can see a convex body lying inside the convex
    hull of ``points`` (lab, m): the bounding box of their projections (the shadow of a convex
    body lies in the hull of its hull's shadow), padded by one pixel. The whole detector if
    any point is not in front of the source; None if the body misses the detector."""
    points = np.asarray(points, dtype=float)
    h = np.hstack([points, np.ones((len(points), 1))]) @ geometry.projection_matrix().T
    if np.any(h[:, 2] <= 0.0):
        return slice(0, geometry.rows), slice(0, geometry.cols)
    cr = h[:, :2] / h[:, 2:3]
    c0 = max(int(np.floor(cr[:, 0].min())) - 1, 0)
    c1 = min(int(np.ceil(cr[:, 0].max())) + 2, geometry.cols)
    r0 = max(int(np.floor(cr[:, 1].min())) - 1, 0)
    r1 = min(int(np.ceil(cr[:, 1].max())) + 2, geometry.rows)
    if c0 >= c1 or r0 >= r1:
        return None
    return slice(r0, r1), slice(c0, c1)


_CUBE = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], dtype=float)


def sphere_path_length(geometry: ConeBeamGeometry, centres, radius: float) -> np.ndarray:
    """(rows, cols) summed chord lengths (m) of solid spheres of one ``radius`` with
    ``centres`` (N, 3) (lab, m). Chord 2 sqrt(r^2 - d^2) for a ray passing at distance d < r,
    clipped to the source-to-pixel segment. Each sphere only touches the window of pixels
    its projected bounding cube covers."""
    c = np.atleast_2d(np.asarray(centres, dtype=float))
    if c.size == 0:
        return np.zeros((geometry.rows, geometry.cols))
    if c.shape[1] != 3:
        raise ValueError("centres must be (N, 3)")
    out = np.zeros((geometry.rows, geometry.cols))
    r2 = float(radius) ** 2
    for centre in c:
        win = pixel_window(geometry, centre + float(radius) * _CUBE)
        if win is None:
            continue
        rs, cs = win
        e, length = geometry.rays(rs, cs)
        w = centre - geometry.source_m
        tc = e @ w  # parameter of the closest approach
        d2 = np.dot(w, w) - tc * tc
        half = np.sqrt(np.maximum(r2 - d2, 0.0))
        chord = _clip_interval(tc - half, tc + half, length)
        out[rs, cs] += np.where(d2 < r2, chord, 0.0)
    return out


def cylinder_path_length(geometry: ConeBeamGeometry, base_point, axis_unit, radius: float,
                         height: float) -> np.ndarray:
    """(rows, cols) path lengths (m) through a finite solid cylinder: the disc of ``radius``
    at ``base_point`` swept a distance ``height`` along ``axis_unit`` (normalised here).
    A tube is ``cylinder(outer) - cylinder(inner)`` with the same base, axis and height."""
    b = _vec3(base_point, "base_point")
    a = _vec3(axis_unit, "axis_unit")
    a = a / np.linalg.norm(a)
    e, length = geometry.rays()
    w = geometry.source_m - b
    wa = float(np.dot(w, a))
    ea = e @ a
    wp = w - wa * a
    ep = e - ea[..., None] * a
    qa = np.einsum("...i,...i->...", ep, ep)
    qb = ep @ wp
    qc = float(np.dot(wp, wp)) - float(radius) ** 2
    disc = qb * qb - qa * qc
    with np.errstate(divide="ignore", invalid="ignore"):
        sq = np.sqrt(np.maximum(disc, 0.0))
        parallel = qa < 1e-15
        t0 = np.where(parallel, np.where(qc <= 0.0, -np.inf, np.nan), (-qb - sq) / qa)
        t1 = np.where(parallel, np.where(qc <= 0.0, np.inf, np.nan), (-qb + sq) / qa)
        t0 = np.where(~parallel & (disc < 0.0), np.nan, t0)
        # the two caps: 0 <= wa + t ea <= height
        s0 = (0.0 - wa) / ea
        s1 = (float(height) - wa) / ea
        flat = np.abs(ea) < 1e-15
        inside = (wa >= 0.0) & (wa <= float(height))
        c0 = np.where(flat, -np.inf if inside else np.nan, np.minimum(s0, s1))
        c1 = np.where(flat, np.inf if inside else np.nan, np.maximum(s0, s1))
        return _clip_interval(np.maximum(t0, c0), np.minimum(t1, c1), length)


def box_path_length(geometry: ConeBeamGeometry, centre, rotation, half_extents) -> np.ndarray:
    """(rows, cols) path lengths (m) through a solid box with ``centre`` (lab), axes given
    by the columns of ``rotation`` (lab from box) and ``half_extents`` along them (slabs)."""
    c = _vec3(centre, "centre")
    rot = np.asarray(rotation, dtype=float).reshape(3, 3)
    h = _vec3(half_extents, "half_extents")
    e, length = geometry.rays()
    o = rot.T @ (geometry.source_m - c)
    d = e @ rot  # ray directions in the box frame
    t0 = np.full(length.shape, -np.inf)
    t1 = np.full(length.shape, np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        for k in range(3):
            dk = d[..., k]
            flat = np.abs(dk) < 1e-15
            lo = (-h[k] - o[k]) / dk
            hi = (h[k] - o[k]) / dk
            inside = abs(o[k]) <= h[k]
            t0 = np.where(flat, t0 if inside else np.nan, np.maximum(t0, np.minimum(lo, hi)))
            t1 = np.where(flat, t1 if inside else np.nan, np.minimum(t1, np.maximum(lo, hi)))
    return _clip_interval(t0, t1, length)


# ---------------------------------------------------------------------------------------
# intensities

def expected_counts(path_lengths_by_material: Mapping[str, np.ndarray], mu_per_m: Mapping[str, float],
                    photons: float, gain: Optional[np.ndarray] = None) -> np.ndarray:
    """Noise-free float image photons * exp(-sum_i mu_i L_i) * gain."""
    if not path_lengths_by_material:
        raise ValueError("path_lengths_by_material is empty: the image shape is unknown")
    line = None
    for name, lengths in path_lengths_by_material.items():
        if name not in mu_per_m:
            raise KeyError(f"no attenuation coefficient for material {name!r}; known: {sorted(mu_per_m)}")
        term = float(mu_per_m[name]) * np.asarray(lengths, dtype=float)
        if line is not None and term.shape != line.shape:
            raise ValueError(f"path lengths of {name!r} have shape {term.shape}, expected {line.shape}")
        line = term if line is None else line + term
    counts = float(photons) * np.exp(-line)
    if gain is not None:
        g = np.asarray(gain, dtype=float)
        if g.shape != counts.shape:
            raise ValueError(f"gain has shape {g.shape}, expected {counts.shape}")
        counts = counts * g
    return counts


def beer_lambert(path_lengths_by_material: Mapping[str, np.ndarray], mu_per_m: Mapping[str, float],
                 photons: float, gain: Optional[np.ndarray] = None,
                 rng: Optional[np.random.Generator] = None) -> np.ndarray:
    """uint16 detector image: I = photons * exp(-sum_i mu_i L_i) * gain (per pixel), then
    Poisson noise drawn from ``rng`` (no noise when ``rng`` is None: I is rounded to the
    nearest integer), clipped to [0, 65535]. Monochromatic: no beam hardening or scatter."""
    counts = expected_counts(path_lengths_by_material, mu_per_m, photons, gain)
    if rng is None:
        img = np.rint(counts)
    else:
        img = rng.poisson(counts).astype(float)
    return np.clip(img, 0, np.iinfo(np.uint16).max).astype(np.uint16)
