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

Geometry (duck-typed). ``Detector.geometry`` returns an object describing the static
cone-beam geometry of the binned image, with at least the attributes and methods of
``sim.xray.ConeBeamGeometry``:

* ``source_m``, ``detector_centre_m`` (lab, m, shape (3,)),
* ``u_m``, ``v_m``: lab vectors of one column / one row step (direction times binned pitch),
* ``cols``, ``rows``: binned image size (``image.shape == (rows, cols)``),
* ``project_points(points (N, 3) lab m) -> (N, 2) (col, row)`` with pixel centres at
  integer coordinates,
* ``projection_matrix() -> 3x4`` (pixels from lab metres, homogeneous).

Time. ``Exposure.time_s`` is on the box clock (``drivers.base.ArmState.time_s``).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any

import numpy as np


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
        """The static cone-beam geometry of the binned images (duck-typed, see the module
        docstring: ``sim.xray.ConeBeamGeometry``-like)."""

    @abstractmethod
    def expose(self, time_s: float, reported_pose: np.ndarray, exposure_s: float) -> Exposure:
        """Take one image now. ``time_s`` (box clock) and ``reported_pose`` (4x4
        lab-from-cylinder from the joint sensors) are recorded in the Exposure; the
        detector does not move anything."""

    @abstractmethod
    def close(self) -> None:
        """Release the device. Further ``expose`` calls may raise."""

    def __enter__(self) -> "Detector":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
