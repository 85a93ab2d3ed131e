"""The depth camera interface: what the application may ask of any depth camera, sim or real.

Frames and units. Poses are 4x4 homogeneous transforms *lab-from-camera*: a point p_cam in
the camera frame is ``pose @ [p_cam, 1]`` in the lab frame of ``drivers.config`` (origin at
the isocentre, x from the source to the detector, z up; metres). The camera frame follows
the OpenCV convention: origin at the optical centre, x to the right of the image, y down
the image, z forward along the optical axis.

Images. ``depth_m[v, u]`` is the z coordinate (m) of the surface seen by pixel column u,
row v, measured along the optical axis (not the distance along the ray); 0 marks an
invalid pixel (no return, out of range, dropout). The pinhole intrinsics follow OpenCV:
pixel (u, v) has its centre at integer coordinates, the point (X, Y, Z) in the camera frame
projects to u = fx X / Z + cx, v = fy Y / Z + cy, and the image spans -0.5 .. width - 0.5.

Time. ``DepthFrame.time_s`` is on the same clock as ``drivers.base.ArmState.time_s`` (the
box clock, s), so frames and arm states can be matched.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Sequence

import numpy as np


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of a depth image, OpenCV convention (no distortion).

    Attributes:
        width: image width, px.
        height: image height, px.
        fx, fy: focal lengths, px.
        cx, cy: principal point, px (pixel centres at integer coordinates: the centre of a
            width x height image is ((width - 1) / 2, (height - 1) / 2)).
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self) -> None:
        if self.width < 1 or self.height < 1:
            raise ValueError(f"image size {self.width}x{self.height} px: must be at least 1x1")
        if not (self.fx > 0 and self.fy > 0):
            raise ValueError(f"focal lengths fx={self.fx}, fy={self.fy} px: must be > 0")

    @classmethod
    def from_fov(cls, width: int, height: int, hfov_deg: float, vfov_deg: float) -> "Intrinsics":
        """Intrinsics of an ideal camera whose image edges span the given fields of view
        (full angles, deg) with the principal point at the image centre."""
        if not (0.0 < hfov_deg < 180.0 and 0.0 < vfov_deg < 180.0):
            raise ValueError(f"fields of view {hfov_deg} x {vfov_deg} deg: each must be in (0, 180)")
        fx = width / (2.0 * math.tan(math.radians(hfov_deg) / 2.0))
        fy = height / (2.0 * math.tan(math.radians(vfov_deg) / 2.0))
        return cls(int(width), int(height), fx, fy, (width - 1) / 2.0, (height - 1) / 2.0)

    @property
    def matrix(self) -> np.ndarray:
        """The 3x3 camera matrix K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], px."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def hfov_deg(self) -> float:
        """Horizontal field of view between the image edges, deg (centred principal point)."""
        return math.degrees(2.0 * math.atan(self.width / (2.0 * self.fx)))

    @property
    def vfov_deg(self) -> float:
        """Vertical field of view between the image edges, deg (centred principal point)."""
        return math.degrees(2.0 * math.atan(self.height / (2.0 * self.fy)))


@dataclass(frozen=True, eq=False)
class DepthFrame:
    """One depth image with everything needed to turn it into lab-frame points.

    Attributes:
        camera: name of the camera that took it.
        depth_m: (height, width) float32, z depth along the optical axis, m; 0 = invalid.
            Read-only.
        intrinsics: the pinhole intrinsics of ``depth_m``.
        pose: (4, 4) lab-from-camera transform (OpenCV camera axes: x right, y down,
            z forward), m. Read-only.
        time_s: capture time, s, on the arm's clock (the box clock in sim).
        index: frame counter of this camera: it grows with every new frame, and a frame
            returned again keeps its index (sim: 0, 1, 2, ... per rendered frame; RealSense:
            the device's frame number, whose gaps are frames never read).
    """

    camera: str
    depth_m: np.ndarray
    intrinsics: Intrinsics
    pose: np.ndarray
    time_s: float
    index: int

    @property
    def valid(self) -> np.ndarray:
        """(height, width) bool, True where the depth is valid (> 0)."""
        return self.depth_m > 0

    def points_camera(self) -> np.ndarray:
        """(N, 3) the valid pixels back-projected into the camera frame, m (row-major order)."""
        k = self.intrinsics
        v, u = np.nonzero(self.depth_m > 0)
        z = self.depth_m[v, u].astype(np.float64)
        return np.column_stack([(u - k.cx) / k.fx * z, (v - k.cy) / k.fy * z, z])

    def points_lab(self) -> np.ndarray:
        """(N, 3) the valid pixels back-projected into the lab frame, m (row-major order)."""
        p = self.points_camera()
        return p @ self.pose[:3, :3].T + self.pose[:3, 3]


class DepthCamera(ABC):
    """A depth camera at a fixed pose in the lab.

    Attributes:
        name: a short unique name ("camera0", ...), copied into every frame.

    Backends set ``_intrinsics`` and ``_pose`` in their constructor.
    """

    name: str
    _intrinsics: Intrinsics
    _pose: np.ndarray

    @property
    def intrinsics(self) -> Intrinsics:
        """The pinhole intrinsics of the frames this camera delivers."""
        return self._intrinsics

    @property
    def pose(self) -> np.ndarray:
        """(4, 4) lab-from-camera transform, OpenCV camera axes, m (a copy)."""
        return self._pose.copy()

    @abstractmethod
    def read(self) -> DepthFrame:
        """The newest frame. When no frame newer than the last one returned exists yet, a
        backend returns that one again (same ``index`` and ``time_s``: the sim camera within
        a frame period, or while frozen) or waits for the next (RealSense); callers tell a
        stale or stalled stream by the age of ``time_s`` against the arm clock."""

    @abstractmethod
    def close(self) -> None:
        """Release the device; idempotent. ``read`` afterwards raises RuntimeError."""

    def __enter__(self) -> "DepthCamera":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def camera_pose_look_at(position: Sequence[float], target: Sequence[float],
                        up: Sequence[float] = (0.0, 0.0, 1.0)) -> np.ndarray:
    """The lab-from-camera pose (4, 4) of a camera at ``position`` looking at ``target``.

    The optical axis (camera z) points from ``position`` to ``target``; the image x axis
    (right) is perpendicular to it and to ``up``, and the image y axis (down) points away
    from ``up``, so ``up`` appears at the top of the image. All vectors in the lab frame,
    positions in m. When the view direction is parallel to ``up`` (a camera looking
    straight down or up), lab x is used as the up hint instead: the top of the image then
    points along +x.

    Raises:
        ValueError: ``position`` and ``target`` coincide, or ``up`` is zero.
    """
    p = np.asarray(position, dtype=float).reshape(3)
    z = np.asarray(target, dtype=float).reshape(3) - p
    n = np.linalg.norm(z)
    if n < 1e-9:
        raise ValueError(f"camera at {p.tolist()} cannot look at its own position")
    z /= n
    u = np.asarray(up, dtype=float).reshape(3)
    if np.linalg.norm(u) < 1e-12:
        raise ValueError("up must not be the zero vector")
    x = np.cross(z, u)
    if np.linalg.norm(x) < 1e-9 * np.linalg.norm(u):
        x = np.cross(z, (1.0, 0.0, 0.0))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    t = np.eye(4)
    t[:3, 0], t[:3, 1], t[:3, 2], t[:3, 3] = x, y, z, p
    return t
