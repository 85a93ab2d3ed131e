"""A small, exact cone-beam X-ray projector (numpy only, no pybullet).

Frames and units. Lab frame as in ``drivers.config``: origin at the isocentre, x along the
central ray from the source to the detector, z up; lengths in m.

The detector geometry and its pixel convention are ``drivers.detector.ConeBeamGeometry``
(re-exported here).

Path lengths are exact line integrals (m) along the segment from the source to each pixel
centre (a point-sampled detector: no pixel-area integration, no focal-spot blur). Everything
beyond the detector or behind the source does not count.
"""

from __future__ import annotations

from typing import Mapping, Optional

import numpy as np

from drivers.detector import ConeBeamGeometry, _vec3  # noqa: F401  (re-exported: the geometry is an interface)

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
    for centre in c:
        hit = sphere_chords_window(geometry, centre, radius)
        if hit is not None:
            rs, cs, chord = hit
            out[rs, cs] += chord
    return out


def sphere_chords_window(geometry: ConeBeamGeometry, centre, radius: float):
    """(row slice, col slice, chords (m)) of one sphere in the window of pixels its projected
    bounding cube covers, or None if it misses the detector."""
    centre = _vec3(centre, "centre")
    win = pixel_window(geometry, centre + float(radius) * _CUBE)
    if win is None:
        return None
    rs, cs = win
    e, length = geometry.rays(rs, cs)
    w = centre - geometry.source_m
    tc = e @ w  # parameter of the closest approach
    d2 = np.dot(w, w) - tc * tc
    r2 = float(radius) ** 2
    half = np.sqrt(np.maximum(r2 - d2, 0.0))
    chord = _clip_interval(tc - half, tc + half, length)
    return rs, cs, np.where(d2 < r2, chord, 0.0)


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
    if line is None:  # not reached: the mapping is not empty (checked above)
        raise ValueError("path_lengths_by_material is empty: the image shape is unknown")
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
    return counts_to_image(expected_counts(path_lengths_by_material, mu_per_m, photons, gain), rng)


def counts_to_image(counts: np.ndarray, rng: Optional[np.random.Generator] = None) -> np.ndarray:
    """uint16 image of expected counts: Poisson noise drawn from ``rng`` (None: rounded),
    clipped to [0, 65535]."""
    img = np.rint(counts) if rng is None else rng.poisson(counts).astype(float)
    return np.clip(img, 0, np.iinfo(np.uint16).max).astype(np.uint16)
