"""The geometry of reconstruction: FDK's frame and the virtual detectors it needs, binned
and rotated views, the voxel grid and the holder's box. Units mm, frames as in the
package docstring."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, cast

import numpy as np

from drivers.config import Scenario
from drivers.detector import ConeBeamGeometry
from hil.imaging.geometry_export import MM_PER_M
from hil.reconstruction.run import ReconstructionError

Log = Callable[[str], None]


#: Reconstruction-from-sample rotation of FDK: x -> x, sample z (the circular run's rotation
#: axis) -> y (RTK's FDK axis), sample y -> -z. A proper rotation and a signed permutation.
FDK_FRAME = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])

#: Sources farther than this (deg) from FDK's orbit plane get a warning: FDK is then approximate.
FDK_MAX_ELEVATION_DEG = 5.0

# ---------------------------------------------------------------------------------------
# FDK's frame and virtual detectors

def rotate_view(view: ConeBeamGeometry, rotation: np.ndarray) -> ConeBeamGeometry:
    """The view with all its points and vectors turned by ``rotation`` (3x3, new-from-old)."""
    q = np.asarray(rotation, dtype=float)
    return ConeBeamGeometry(q @ view.source_m, q @ view.detector_centre_m, q @ view.u_m, q @ view.v_m,
                            view.cols, view.rows)


def upright_view(view: ConeBeamGeometry, axis=(0.0, 1.0, 0.0)) -> ConeBeamGeometry:
    """A virtual detector in the view's plane (same centre, pitch and size) whose columns run
    along ``axis`` projected onto the plane: RTK's y' (up the image) along the axis, x'
    (along a row) = normal x y', so that the ramp filter runs across the axis."""
    a = np.asarray(axis, dtype=float)
    n = np.cross(view.u_m, view.v_m)
    n = n / np.linalg.norm(n)  # from the source towards the detector
    up = a - np.dot(a, n) * n
    if np.linalg.norm(up) < 1e-6:
        raise ReconstructionError("a view looks along the rotation axis: FDK needs a circular trajectory (use cg)")
    up = up / np.linalg.norm(up)
    x = np.cross(n, up)
    return ConeBeamGeometry(view.source_m, view.detector_centre_m, np.linalg.norm(view.u_m) * x,
                            -np.linalg.norm(view.v_m) * up, view.cols, view.rows)


def resample_to(image: np.ndarray, src: ConeBeamGeometry, dst: ConeBeamGeometry) -> np.ndarray:
    """``image`` (on ``src``'s pixels) resampled bilinearly at the pixel centres of ``dst``, a
    detector in the same plane (0 outside ``src``'s pixel centres)."""
    from scipy.ndimage import map_coordinates

    d = dst.pixel_centres() - src.first_pixel_m
    col = d @ src.u_m / float(np.dot(src.u_m, src.u_m))
    row = d @ src.v_m / float(np.dot(src.v_m, src.v_m))
    return map_coordinates(image, [row, col], order=1, mode="constant", cval=0.0)


def to_sample_frame(volume: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """A cubic volume ``[z, y, x]`` on a grid centred on the origin in the frame
    ``rotation @ sample`` (a signed permutation matrix) as the same grid in the sample frame."""
    q = np.rint(np.asarray(rotation, dtype=float)).astype(int)
    if not (np.allclose(q, rotation) and np.all(np.abs(q).sum(axis=0) == 1) and np.all(np.abs(q).sum(axis=1) == 1)):
        raise ValueError("rotation must be a signed permutation matrix")
    # recon coordinate j = sign * sample coordinate i, with j = argmax |q[:, i]|
    src_axis = [int(np.argmax(np.abs(q[:, i]))) for i in range(3)]  # per sample coordinate i
    sign = [int(q[src_axis[i], i]) for i in range(3)]
    perm = [2 - src_axis[2 - d] for d in range(3)]  # array dim d of the output is coordinate 2 - d
    out = np.transpose(volume, perm)
    for d in range(3):
        if sign[2 - d] < 0:
            out = np.flip(out, axis=d)
    return np.ascontiguousarray(out)


@dataclass(frozen=True)
class Grid:
    """A box of cubic voxels in the reconstruction frame.

    Attributes:
        size: voxels (nx, ny, nz).
        spacing_mm: voxel size, mm.
        origin_mm: centre of voxel (0, 0, 0), (x, y, z) mm.
    """

    size: tuple[int, int, int]
    spacing_mm: float
    origin_mm: tuple[float, float, float]

    @classmethod
    def cube(cls, n: int, spacing_mm: float) -> "Grid":
        """n^3 voxels of ``spacing_mm`` centred on the origin."""
        o = -0.5 * (int(n) - 1) * float(spacing_mm)
        return cls((int(n),) * 3, float(spacing_mm), (o, o, o))

    @classmethod
    def around(cls, lo_mm, hi_mm, longest: int) -> "Grid":
        """The smallest grid of ``longest`` voxels along the longest side of the box
        [lo, hi] (mm) that covers it, centred on the box."""
        lo, hi = np.asarray(lo_mm, float), np.asarray(hi_mm, float)
        s = float(np.max(hi - lo)) / int(longest)
        n = np.maximum(np.ceil((hi - lo) / s - 1e-9).astype(int), 1)
        origin = 0.5 * (lo + hi) - 0.5 * (n - 1) * s
        return cls(cast("tuple[int, int, int]", tuple(int(k) for k in n)), s,
                   cast("tuple[float, float, float]", tuple(float(o) for o in origin)))

    def axis_mm(self, i: int) -> np.ndarray:
        """Voxel centres (mm) along axis i (0: x, 1: y, 2: z)."""
        return self.origin_mm[i] + self.spacing_mm * np.arange(self.size[i])

    def contains(self, other: "Grid") -> bool:
        """Whether this grid's box covers the other's."""
        h, ho = 0.5 * self.spacing_mm, 0.5 * other.spacing_mm
        return all(self.axis_mm(i)[0] - h <= other.axis_mm(i)[0] - ho and
                   self.axis_mm(i)[-1] + h >= other.axis_mm(i)[-1] + ho for i in range(3))


def holder_box_mm(scenario: Scenario, margin_mm: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) corners (mm, sample frame) of the box around the holder's POM cylinder (the
    whole phantom: tube, helix, plate and sample lie inside it), plus ``margin_mm``."""
    h = scenario.holder
    zc = scenario.sample.plate_height_m + scenario.sample.size_m[2] / 2  # sample centre above the tube bottom
    r = 0.5 * h.cylinder_outer_diameter_m
    lo = MM_PER_M * np.array([-r, -r, -zc]) - margin_mm
    hi = MM_PER_M * np.array([r, r, h.cylinder_height_m - zc]) + margin_mm
    return lo, hi


