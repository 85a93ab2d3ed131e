"""A simulated D435-like depth camera rendered from the pybullet lab.

Each frame is rendered with pybullet's software renderer (ER_TINY_RENDERER) on the lab's own
client, with the arm set to the joint positions the arm driver reports at that moment. The
OpenGL depth buffer is converted to metric z depth along the optical axis, and the image is
laid out so that pixel (u, v) is what the reported OpenCV intrinsics put there (see
``drivers.depth_camera`` for the frames and conventions).

Sensor model (D435-like, parameters from ``drivers.config.CamerasConfig``):

* frame rate: the camera captures a new frame when the arm clock reaches the next multiple
  of 1 / ``fps``; ``read`` in between returns the last frame again, as a real camera would.
  The frame is rendered at the arm state of that moment and stamped with its time.
* depth noise: z + N(0, (noise_per_m2 * z^2)^2), independently per pixel.
* range: pixels whose (noisy) depth is below ``min_range_m`` or above ``max_range_m``, or
  that see nothing, are invalid (0).
* dropout: each pixel is independently invalid (0) with probability ``dropout``.
* randomness: frame ``index`` of a camera with seed s draws from
  ``numpy.random.default_rng(SeedSequence(s, spawn_key=(index,)))``, so a run is
  reproducible from ``scenario.seed`` whatever the timing of the reads.

The camera renders the lab's visual shapes (the Panda's visual meshes, not the box's
collision capsules), as a real camera sees them.

Not thread-safe: the lab's pybullet client is shared with the arm driver, so call ``read``
from the thread that drives the arm (e.g. from a motion's stop condition).
"""

from __future__ import annotations

import math
import time
from typing import Callable, Optional

import numpy as np
import pybullet

from drivers.config import CamerasConfig
from drivers.depth_camera import DepthCamera, DepthFrame, Intrinsics

#: (time s, joint positions rad (7,)) of the arm right now.
StateSource = Callable[[], "tuple[float, np.ndarray]"]

#: Near clipping plane of the renderer, m: surfaces closer than this to the lens are not drawn.
NEAR_PLANE_M = 0.01

#: Where ER_TINY_RENDERER samples pixel (u, v) of the image pybullet returns, relative to
#: the OpenCV pixel centre implied by the projection matrix, px (measured: the renderer
#: samples columns at the pixel's left edge and rows at the bottom edge of the row). The
#: projection's principal point is shifted by the same amount, so the returned image follows
#: the reported intrinsics to about 0.05 px (tests check a box's silhouette and ray casts).
TINY_RENDERER_SAMPLE_OFFSET_PX = (-0.5, 0.5)

#: Tag mixed into the seed of every camera (keeps the cameras' random streams apart from
#: other users of scenario.seed).
_CAMERA_SEED_TAG = 0x44343335  # "D435"


def camera_seed(scenario_seed: int, camera_index: int) -> int:
    """The noise seed of camera ``camera_index`` (0, 1, ...) of a scenario with ``scenario_seed``."""
    ss = np.random.SeedSequence([int(scenario_seed), _CAMERA_SEED_TAG, int(camera_index)])
    return int(ss.generate_state(1, np.uint64)[0])


def opengl_projection(intrinsics: Intrinsics, near_m: float, far_m: float,
                      sample_offset_px: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    """The OpenGL projection matrix (4, 4, row-major) of OpenCV pinhole ``intrinsics``.

    Maps the OpenGL eye frame (x right, y up, looking along -z) to clip coordinates so that
    a point at OpenCV pixel (u, v) lands at NDC x = 2 (u + 0.5) / width - 1 and
    y = 1 - 2 (v + 0.5) / height, with depth in [near_m, far_m] mapped to NDC z in [-1, 1].
    ``sample_offset_px`` (du, dv) compensates a renderer that samples pixel (u, v) at
    (u + du, v + dv) instead of its centre: the principal point of the projection is
    shifted by (du, dv), so the point that belongs at (u, v) lands where that pixel samples.
    """
    k = intrinsics
    w, h = k.width, k.height
    cx = k.cx + sample_offset_px[0]
    cy = k.cy + sample_offset_px[1]
    n, f = float(near_m), float(far_m)
    p = np.zeros((4, 4))
    p[0, 0] = 2.0 * k.fx / w
    p[0, 2] = 1.0 - 2.0 * (cx + 0.5) / w
    p[1, 1] = 2.0 * k.fy / h
    p[1, 2] = 2.0 * (cy + 0.5) / h - 1.0
    p[2, 2] = -(f + n) / (f - n)
    p[2, 3] = -2.0 * f * n / (f - n)
    p[3, 2] = -1.0
    return p


def opengl_view(pose: np.ndarray) -> np.ndarray:
    """The OpenGL view matrix (4, 4, row-major: eye-from-lab) of a lab-from-camera ``pose``
    in OpenCV axes (the OpenGL eye frame has y and z flipped)."""
    return np.diag([1.0, -1.0, -1.0, 1.0]) @ np.linalg.inv(pose)


def depth_buffer_to_z(buffer: np.ndarray, near_m: float, far_m: float) -> np.ndarray:
    """Metric z depth (m, float64) along the optical axis from an OpenGL depth buffer in
    [0, 1] of a perspective projection with clip planes ``near_m`` and ``far_m``."""
    d = np.asarray(buffer, dtype=np.float64)
    return far_m * near_m / (far_m - (far_m - near_m) * d)


def render_true_depth(client, pose: np.ndarray, intrinsics: Intrinsics, far_m: float = 8.0,
                      near_m: float = NEAR_PLANE_M) -> np.ndarray:
    """(H, W) float64 true z depth (m) of what pybullet ``client`` holds, seen by a pinhole
    camera at ``pose`` (lab-from-camera, OpenCV axes) with ``intrinsics``; 0 where nothing is
    drawn. TinyRenderer's half-pixel sampling offset is compensated."""
    k = intrinsics
    view = opengl_view(pose).T.reshape(-1).tolist()
    proj = opengl_projection(k, near_m, far_m, TINY_RENDERER_SAMPLE_OFFSET_PX).T.reshape(-1).tolist()
    img = client.getCameraImage(k.width, k.height, viewMatrix=view, projectionMatrix=proj, shadow=0,
                                renderer=pybullet.ER_TINY_RENDERER, flags=pybullet.ER_NO_SEGMENTATION_MASK)
    buf = np.reshape(np.asarray(img[3], dtype=np.float64), (k.height, k.width))
    z = depth_buffer_to_z(buf, near_m, far_m)
    z[buf >= 1.0 - 1e-7] = 0.0
    return z


class SimDepthCamera(DepthCamera):
    """A D435-like depth camera rendered from ``lab`` (see the module docstring).

    Args:
        name: camera name, copied into every frame.
        lab: the ``sim.lab.Lab`` to render (the arm driver's own lab).
        intrinsics: the pinhole intrinsics of the rendered image (any principal point).
        pose: (4, 4) lab-from-camera transform, OpenCV camera axes, m.
        cfg: the cameras section: fps, min_range_m, max_range_m, noise_per_m2, dropout.
        seed: noise seed (``camera_seed(scenario.seed, index)`` for camera ``index``).
        state_source: returns (time s on the arm clock, joint positions rad (7,)) of the arm
            at this moment; ``read`` puts the lab's arm there before rendering (and leaves it
            there).

    Attributes:
        render_times_s: wall time of each render (pybullet call and conversion), s.
    """

    def __init__(self, name: str, lab, intrinsics: Intrinsics, pose: np.ndarray, cfg: CamerasConfig,
                 seed: int, state_source: StateSource):
        self.name = str(name)
        self.lab = lab
        self._intrinsics = intrinsics
        pose = np.array(pose, dtype=float)
        if pose.shape != (4, 4) or not np.allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-6) \
                or np.linalg.det(pose[:3, :3]) < 0:
            raise ValueError(f"camera {name}: pose must be a 4x4 rigid transform, got\n{pose}")
        pose.setflags(write=False)
        self._pose = pose
        self.cfg = cfg
        self.seed = int(seed)
        self.state_source = state_source
        self.near_m = NEAR_PLANE_M
        self.far_m = max(2.0 * cfg.max_range_m, cfg.max_range_m + 1.0)
        self._view = opengl_view(pose).T.reshape(-1).tolist()  # pybullet wants column-major
        self._proj = opengl_projection(intrinsics, self.near_m, self.far_m,
                                       TINY_RENDERER_SAMPLE_OFFSET_PX).T.reshape(-1).tolist()
        self._last: Optional[DepthFrame] = None
        self._last_tick: Optional[int] = None
        self._frozen = False
        self._closed = False
        self.render_times_s: list[float] = []

    # ------------------------------------------------------------------ DepthCamera
    def read(self) -> DepthFrame:
        """The newest frame: a new one is rendered when the arm clock has reached the next
        frame time (a multiple of 1 / fps) since the last; otherwise, and while frozen, the
        last frame is returned again."""
        if self._closed:
            raise RuntimeError(f"camera {self.name} is closed")
        if self._frozen and self._last is not None:
            return self._last
        t, q = self.state_source()
        t = float(t)
        tick = math.floor(t * self.cfg.fps + 1e-6)
        if self._last is not None and tick == self._last_tick:
            return self._last
        self.lab.set_joint_positions(q)
        index = 0 if self._last is None else self._last.index + 1
        depth = self._measure(self.render_z(), index)
        depth.setflags(write=False)
        self._last = DepthFrame(self.name, depth, self._intrinsics, self._pose, t, index)
        self._last_tick = tick
        return self._last

    def close(self) -> None:
        """Stop the camera (the lab belongs to the arm driver and stays open)."""
        self._closed = True

    # ------------------------------------------------------------------ fault injection
    def freeze(self) -> None:
        """Fault injection: ``read`` keeps returning the last frame (same ``time_s`` and
        ``index``), as a camera whose stream has stalled."""
        self._frozen = True

    def unfreeze(self) -> None:
        """End ``freeze``: the next ``read`` delivers a new frame again."""
        self._frozen = False

    @property
    def frozen(self) -> bool:
        return self._frozen

    # ------------------------------------------------------------------ rendering
    def render_z(self) -> np.ndarray:
        """Render the lab as it is now: (height, width) float64 true z depth, m, along the
        optical axis; ``inf`` where a pixel sees nothing up to the far plane. No noise, no
        range limits, no change to the arm."""
        k = self._intrinsics
        t0 = time.perf_counter()
        img = self.lab.client.getCameraImage(
            k.width, k.height, viewMatrix=self._view, projectionMatrix=self._proj, shadow=0,
            renderer=pybullet.ER_TINY_RENDERER, flags=pybullet.ER_NO_SEGMENTATION_MASK)
        buf = np.reshape(np.asarray(img[3], dtype=np.float32), (k.height, k.width))
        z = depth_buffer_to_z(buf, self.near_m, self.far_m)
        z[buf >= 1.0] = np.inf  # the background: nothing drawn there
        self.render_times_s.append(time.perf_counter() - t0)
        return z

    def _measure(self, z: np.ndarray, index: int) -> np.ndarray:
        """The sensor model on true depth ``z`` (m): noise, range limits, dropout -> float32."""
        cfg = self.cfg
        rng = np.random.default_rng(np.random.SeedSequence(self.seed, spawn_key=(index,)))
        hit = np.isfinite(z)
        zz = np.where(hit, z, 0.0)
        if cfg.noise_per_m2 > 0:
            zz = zz + rng.standard_normal(z.shape) * (cfg.noise_per_m2 * zz * zz)
        ok = hit & (zz >= cfg.min_range_m) & (zz <= cfg.max_range_m)
        if cfg.dropout > 0:
            ok &= rng.random(z.shape) >= cfg.dropout
        return np.where(ok, zz, 0.0).astype(np.float32)
