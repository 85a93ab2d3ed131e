"""The holder and the sample as primitive solids for the X-ray simulator (numpy only).

Everything is given in the holder's CYLINDER frame (``drivers.robot_model.holder_frames``
``'cylinder'``): origin at the bottom centre of the POM tube, z along the tube axis towards
its open top, metres. ``Solid.transformed(lab_from_cylinder)`` moves a solid to the lab.

A ray's path length through the phantom in one material is the sum over the solids of
that material of ``sign * length``: a solid with ``sign = -1`` subtracts material (a bore,
a void). Negative solids must lie inside positive ones of the same material.

What is modelled (after Pekel et al.):

* the POM tube: cylinder(outer) - cylinder(inner), full ``cylinder_height_m``;
* the aluminium helix spheres (``helix_points``), each in a POM-free hole (a negative POM
  sphere of the same size);
* the mounting plate: a POM disc of the bore diameter, top at ``sample.plate_height_m``;
* the sample like the paper's: a plastic toy brick (ABS) of ``sample.size_m`` standing on
  the plate, centred on the axis, with an inner void (negative ABS box) holding an inner
  ABS tube like a toy brick's; a 4 mm PVC absorber plate beside it (+y), tilted by 15 deg
  about x (not orthogonal to the mounting plate); two steel screw heads (spheres of 4 mm
  diameter) on the mounting plate on the other side (-y).

Attenuation coefficients (1/m, monochromatic ~30 keV, like ``sim.xray.MU_PER_M``) added
here, rough to 10-20 %:

* ``abs``: ABS (C, H, N; ~0.27 cm^2/g) x 1.05 g/cm^3 = ~28 /m;
* ``steel``: iron ~8.2 cm^2/g x 7.87 g/cm^3 = ~6400 /m (a 4 mm head is opaque).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from drivers.config import HolderConfig, SampleConfig
from drivers.robot_model import helix_points
from sim.xray import MU_PER_M as _XRAY_MU

#: All materials the phantom uses (1/m): sim.xray's plus ``abs`` and ``steel`` (see above).
MU_PER_M: dict[str, float] = {**_XRAY_MU, "abs": 28.0, "steel": 6400.0}

#: Sample details (m, rad) not in SampleConfig.
PVC_THICKNESS_M = 0.004
PVC_SIZE_M = (0.020, 0.025)  # along x, along its own (tilted) height
PVC_TILT_RAD = math.radians(15.0)
SCREW_DIAMETER_M = 0.004
BRICK_WALL_M = 0.003  # wall thickness around the inner void (top: 2 x this)
INNER_TUBE_DIAMETERS_M = (0.0065, 0.0048)  # outer, inner of the toy brick's inner tube


def _rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


@dataclass(frozen=True)
class Solid:
    """One primitive solid.

    ``kind`` and ``params`` (cylinder frame unless transformed; m):

    * ``'sphere'``: ``centre`` (3,), ``radius``;
    * ``'cylinder'``: ``base`` (3,) centre of the bottom disc, ``axis`` (3,) unit,
      ``radius``, ``height``;
    * ``'box'``: ``centre`` (3,), ``rotation`` 3x3 (columns: the box axes), ``half_extents`` (3,).

    ``sign`` is +1 (material) or -1 (subtracted from the same material).
    """

    kind: str
    material: str
    params: dict[str, Any]
    sign: int = 1
    name: str = ""

    def __post_init__(self) -> None:
        if self.kind not in ("sphere", "cylinder", "box"):
            raise ValueError(f"unknown solid kind {self.kind!r}")
        if self.sign not in (1, -1):
            raise ValueError(f"sign must be +1 or -1, got {self.sign}")

    def transformed(self, pose: np.ndarray) -> "Solid":
        """The same solid with its parameters mapped by the 4x4 transform ``pose``
        (new-frame-from-current-frame, rigid)."""
        t = np.asarray(pose, dtype=float)
        r, p = t[:3, :3], t[:3, 3]
        q = dict(self.params)
        if self.kind == "sphere":
            q["centre"] = r @ np.asarray(q["centre"], float) + p
        elif self.kind == "cylinder":
            q["base"] = r @ np.asarray(q["base"], float) + p
            q["axis"] = r @ np.asarray(q["axis"], float)
        else:
            q["centre"] = r @ np.asarray(q["centre"], float) + p
            q["rotation"] = r @ np.asarray(q["rotation"], float)
        return Solid(self.kind, self.material, q, self.sign, self.name)

    def bounding_points(self) -> np.ndarray:
        """(8, 3) corners of a box enclosing the solid (for projection windows)."""
        signs = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], float)
        q = self.params
        if self.kind == "sphere":
            return np.asarray(q["centre"], float) + float(q["radius"]) * signs
        if self.kind == "box":
            return (np.asarray(q["centre"], float)
                    + (signs * np.asarray(q["half_extents"], float)) @ np.asarray(q["rotation"], float).T)
        a = np.asarray(q["axis"], float)
        a = a / np.linalg.norm(a)
        e1 = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(a, e1)
        rad, h = float(q["radius"]), float(q["height"])
        mid = np.asarray(q["base"], float) + 0.5 * h * a
        return mid + signs[:, :1] * rad * e1 + signs[:, 1:2] * rad * e2 + signs[:, 2:3] * 0.5 * h * a


def _sphere(c, r, material, sign=1, name=""):
    return Solid("sphere", material, {"centre": np.asarray(c, float), "radius": float(r)}, sign, name)


def _cyl(base, r, h, material, sign=1, name="", axis=(0.0, 0.0, 1.0)):
    return Solid("cylinder", material, {"base": np.asarray(base, float), "axis": np.asarray(axis, float),
                                        "radius": float(r), "height": float(h)}, sign, name)


def _box(centre, half, material, sign=1, name="", rotation=None):
    rot = np.eye(3) if rotation is None else np.asarray(rotation, float)
    return Solid("box", material, {"centre": np.asarray(centre, float), "rotation": rot,
                                   "half_extents": np.asarray(half, float)}, sign, name)


def solids(holder: HolderConfig, sample: SampleConfig) -> list[Solid]:
    """The holder and the paper-like sample as solids in the cylinder frame."""
    out: list[Solid] = []
    h = holder.cylinder_height_m
    ro, ri = holder.cylinder_outer_diameter_m / 2, holder.cylinder_inner_diameter_m / 2
    out.append(_cyl((0, 0, 0), ro, h, "pom", +1, "tube outer"))
    out.append(_cyl((0, 0, 0), ri, h, "pom", -1, "tube bore"))
    rs = holder.sphere_diameter_m / 2
    for i, c in enumerate(helix_points(holder)):
        out.append(_sphere(c, rs, "aluminium", +1, f"helix sphere {i}"))
        out.append(_sphere(c, rs, "pom", -1, f"helix hole {i}"))
    top, thick = sample.plate_height_m, sample.plate_thickness_m
    out.append(_cyl((0, 0, top - thick), ri, thick, "pom", +1, "mounting plate"))

    sx, sy, sz = (float(v) for v in sample.size_m)
    centre = np.array([0.0, 0.0, top + sz / 2])  # = holder_frames(...)['sample_centre'] origin
    out.append(_box(centre, (sx / 2, sy / 2, sz / 2), "abs", +1, "brick"))
    w = BRICK_WALL_M
    void_half = np.array([sx / 2 - w, sy / 2 - w, sz / 2 - 1.5 * w])
    if np.all(void_half > 0):
        void_centre = centre - np.array([0.0, 0.0, 0.5 * w])  # 2w roof, w floor
        out.append(_box(void_centre, void_half, "abs", -1, "brick void"))
        ro_t, ri_t = (d / 2 for d in INNER_TUBE_DIAMETERS_M)
        if ro_t < min(void_half[:2]):
            base = void_centre - np.array([0.0, 0.0, void_half[2]])
            out.append(_cyl(base, ro_t, 2 * void_half[2], "abs", +1, "brick inner tube"))
            out.append(_cyl(base, ri_t, 2 * void_half[2], "abs", -1, "brick inner tube bore"))

    # PVC absorber plate beside the brick (+y), tilted about x; its bottom edge just above
    # the mounting plate.
    a, hh = PVC_TILT_RAD, PVC_SIZE_M[1] / 2
    half = np.array([PVC_SIZE_M[0] / 2, PVC_THICKNESS_M / 2, hh])
    rot = _rot_x(a)
    lift = hh * math.cos(a) + half[1] * math.sin(a) + 0.0005
    y = sy / 2 + hh * math.sin(a) + half[1] * math.cos(a) + 0.0005
    out.append(_box((0.0, y, top + lift), half, "pvc", +1, "pvc plate", rot))

    # two steel screw heads on the mounting plate, on the -y side
    r = SCREW_DIAMETER_M / 2
    ys = -(sy / 2 + r + 0.002)
    for k, xs in enumerate((-0.008, 0.008)):
        out.append(_sphere((xs, ys, top + r), r, "steel", +1, f"screw head {k}"))
    return out


def inside(solid: Solid, points: np.ndarray) -> np.ndarray:
    """(n,) bool: which points (n, 3), in the solid's frame (m), lie inside ``solid``."""
    p = np.asarray(points, dtype=float)
    q = solid.params
    if solid.kind == "sphere":
        return np.sum((p - np.asarray(q["centre"], float)) ** 2, axis=1) <= float(q["radius"]) ** 2
    if solid.kind == "box":
        local = (p - np.asarray(q["centre"], float)) @ np.asarray(q["rotation"], float)
        return np.all(np.abs(local) <= np.asarray(q["half_extents"], float), axis=1)
    a = np.asarray(q["axis"], float)
    a = a / np.linalg.norm(a)
    d = p - np.asarray(q["base"], float)
    t = d @ a
    radial = np.sum(d * d, axis=1) - t * t
    return (t >= 0.0) & (t <= float(q["height"])) & (radial <= float(q["radius"]) ** 2)


def attenuation_at(solid_list: list[Solid], mu_per_m: dict[str, float], points: np.ndarray) -> np.ndarray:
    """Ground truth: the linear attenuation coefficient (1/m) at points (n, 3) in the solids'
    frame (m), summing every solid's signed contribution as the projector does (a hole is a
    negative solid of the material it is cut from)."""
    p = np.asarray(points, dtype=float).reshape(-1, 3)
    out = np.zeros(len(p))
    for s in solid_list:
        if s.material not in mu_per_m:
            raise KeyError(f"no attenuation coefficient for material {s.material!r}; known: {sorted(mu_per_m)}")
        corners = s.bounding_points()
        lo, hi = corners.min(axis=0), corners.max(axis=0)
        near = np.flatnonzero(np.all((p >= lo) & (p <= hi), axis=1))
        if len(near):
            out[near[inside(s, p[near])]] += s.sign * float(mu_per_m[s.material])
    return out
