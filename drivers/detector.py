"""The X-ray flat-panel detector interface: what the application may ask of any detector,
sim or real. This module imports neither pybullet nor ``sim``.

Frames and units. Lab frame of ``drivers.config``: origin at the isocentre, x along the
central ray from the source to the detector, z up; metres. ``reported_pose`` is a 4x4
homogeneous transform *lab-from-cylinder*: the holder's cylinder frame
(``drivers.robot_model.holder_frames(...)['cylinder']``: bottom centre of the POM tube, z
along its axis) as the joint sensors report it at exposure time. It is what the
application believes; the true pose may differ (that is what the helix calibration finds).

Images. ``Exposure.image[row, col]`` is uint16 detector counts of the *binned* image
(flat-field uncorrected). Pixel indices follow ``geometry`` (see below).

Geometry. ``Detector.geometry`` returns the static cone-beam geometry of the binned image,
a ``ConeBeamGeometry`` (below) or an object with at least its attributes and methods:

* ``source_m``, ``detector_centre_m`` (lab, m, shape (3,)),
* ``u_m``, ``v_m``: lab vectors of one column / one row step (direction times binned pitch),
* ``cols``, ``rows``: binned image size (``image.shape == (rows, cols)``),
* ``project_points(points (N, 3) lab m) -> (N, 2) (col, row)`` with pixel centres at
  integer coordinates,
* ``projection_matrix() -> 3x4`` (pixels from lab metres, homogeneous).

Detector convention (chosen here). Seen from the source looking along +x with z up, the
column index grows to the right and the row index grows downwards, as in an image:

* ``u_m`` (one column step) points along lab **-y** (times the binned pixel pitch),
* ``v_m`` (one row step) points along lab **-z** (times the binned pixel pitch),
* pixel (col, row) = (0, 0) is the *centre* of the first pixel; pixel centres are at
  ``detector_centre + (col - (cols-1)/2) u + (row - (rows-1)/2) v``, so the principal point
  (foot of the perpendicular from the source) of the static lab geometry is at
  ((cols-1)/2, (rows-1)/2), e.g. (359.5, 359.5) for 720 x 720 binned pixels.

Time. ``Exposure.time_s`` is on the box clock (``drivers.base.ArmState.time_s``).

Flat fields. ``Detector.expose_flat`` takes an image with nothing in the beam (the same
source, gain and exposure; the caller makes sure the beam is empty, e.g. with the holder at
homing, which is outside the beam). A reconstruction divides the exposures by the mean of
such flats: ``I / I_flat`` is the transmission, free of the detector's gain pattern.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any, Optional

import numpy as np

from drivers.config import LabConfig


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


@dataclass(frozen=True)
class Exposure:
    """One detector image and what was known when it was taken.

    Attributes:
        image: (rows, cols) uint16 binned counts.
        time_s: box-clock time of the exposure (its middle), s.
        binning: binning factor (n x n unbinned pixels per image pixel).
        exposure_s: exposure (integration) time, s.
        reported_pose: 4x4 lab-from-cylinder pose from the joint sensors (what the
            application knows; not necessarily the truth).
        index: 0-based running number of the exposure on this detector.
        metadata: backend-specific extras (a simulator may add e.g. ``true_pose``; real
            detectors must not be expected to provide it).
    """

    image: np.ndarray
    time_s: float
    binning: int
    exposure_s: float
    reported_pose: np.ndarray
    index: int
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        img = np.asarray(self.image)
        if img.ndim != 2 or img.dtype != np.uint16:
            raise ValueError(f"image must be a 2-D uint16 array, got {img.dtype} of shape {img.shape}")
        pose = np.asarray(self.reported_pose, dtype=float)
        if pose.shape != (4, 4):
            raise ValueError(f"reported_pose must be 4x4, got shape {pose.shape}")
        if int(self.binning) < 1:
            raise ValueError(f"binning must be >= 1, got {self.binning}")
        if not self.exposure_s >= 0.0:
            raise ValueError(f"exposure_s must be >= 0, got {self.exposure_s}")
        object.__setattr__(self, "reported_pose", pose)


class Detector(ABC):
    """An X-ray flat-panel detector (and its source) that takes one image on request."""

    @property
    @abstractmethod
    def geometry(self) -> Any:
        """The static cone-beam geometry of the binned images (a ``ConeBeamGeometry``)."""

    @abstractmethod
    def expose(self, time_s: float, reported_pose: np.ndarray, exposure_s: float,
               index: Optional[int] = None) -> Exposure:
        """Take one image now. ``time_s`` (box clock) and ``reported_pose`` (4x4
        lab-from-cylinder from the joint sensors) are recorded in the Exposure; the
        detector does not move anything. ``index`` numbers the exposure (default: one more
        than the last); a resumed run passes it so that numbering (and a simulator's noise)
        continues where it stopped."""

    def expose_flat(self, time_s: float, exposure_s: float, index: int = 0) -> Exposure:
        """Take one flat-field image now: the beam with nothing in it, ``exposure_s`` s.

        ``index`` numbers the flats (0-based, their own sequence: a flat does not advance the
        exposure numbering of ``expose``). The returned Exposure has ``metadata["flat"] =
        True`` and a ``reported_pose`` of NaNs (no object). The caller must make sure nothing
        is in the beam. Backends that cannot take flats raise NotImplementedError (this
        default), and a run then has none (the reconstruction falls back to nominal counts).
        """
        raise NotImplementedError(f"{type(self).__name__} cannot take flat-field images")

    @abstractmethod
    def close(self) -> None:
        """Release the device. Further ``expose`` calls may raise."""

    def __enter__(self) -> "Detector":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
