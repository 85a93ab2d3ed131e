"""The depth-camera point-cloud collision monitor: stop the arm when something unexpected
comes too close to it, now or along the next part of its trajectory.

Frames and units: the lab frame of ``drivers.config`` (origin at the isocentre, x along the
beam, z up), lengths in m, joint angles in rad, times in s on the clock of the frames'
``time_s``. Link ids as ``safety.self_filter``: 0 = base, 1..7, 8 = holder (with the sample).

The monitor sees only depth frames and joint states, never the simulator. A frame is
duck-typed after ``drivers.depth_camera.DepthFrame``: ``camera`` (name), ``depth_m`` ((H, W)
float32, m along the optical axis, 0 = invalid), ``intrinsics`` (``width``, ``height``,
``fx``, ``fy``, ``cx``, ``cy``, px), ``pose`` (4x4 lab-from-camera, OpenCV axes: x right,
y down, z forward), ``time_s`` and ``index``.

Pipeline of one ``update`` (each stage timed, ``MonitorDecision.stage_ms``):

freshness
    every expected camera has one frame, none is older than ``monitor.max_frame_age_s`` (or
    from the future by as much), and the joint-state history covers every frame time;
    otherwise stop (fail closed).
cloud
    a blind frame (fewer valid pixels than ``min_valid_fraction``) stops too; otherwise
    each depth image to a point cloud in the lab frame with Open3D
    (``PointCloud.create_from_depth_image``, extrinsic = inverse pose, depth_scale 1,
    depth_trunc = ``cameras.max_range_m``), cropped to the workspace box
    (``monitor.workspace_min_m``/``max_m``).
static
    points within ``monitor.static_margin_m`` of a static lab box the planner knows
    (``drivers.lab_geometry.static_boxes``: table, housings, floor, walls) are the lab.
self
    points of the arm's own body (``SelfFilter``, the capsules widened by
    ``self_filter_scale`` and ``self_filter_offset_m``) are removed per frame, with the joint
    state interpolated at that frame's time.
fuse
    the cameras' remaining points are fused and voxel-downsampled (Open3D, ``voxel_m``).
    The static and self filters run on each frame's full-resolution points before the
    fusion, because each frame needs the arm pose of its own time stamp and a voxel would
    mix points of both cameras; the fused voxel grid then counts an object seen by both
    cameras once.
check
    the capsules at ``q_now`` and along ``future_qs`` (re-sampled so that no capsule end
    moves more than ``lookahead_step_m`` between two checked configurations, and the
    threshold raised by that step, so the swept volume is covered conservatively); a point
    closer than ``monitor.safety_distance_m`` to a capsule surface (links 1..8; the fixed
    base is only self-filtered) is flagged.
cluster
    noise rejection: a flagged point counts only when at least ``monitor.min_cluster_points``
    flagged points (itself included) lie within 2 voxels of it (scipy cKDTree).

Limits: an object inside the self-filter band (closer to a capsule surface than
``SelfFilter.band_m``) is invisible, being indistinguishable from the arm; the capsule model
must enclose the real links, or the arm's own points outside it are seen as intruders.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Optional, Sequence, Union, cast

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from drivers.config import CamerasConfig, LabConfig, MonitorConfig, Payload, Scenario
from drivers.lab_geometry import static_boxes
from safety.self_filter import RobotBody, SelfFilter, segment_distances

if TYPE_CHECKING:
    from typing_extensions import Buffer  # numpy's stubs declare ndarray.__buffer__ only for Python >= 3.12

#: Stage names of ``MonitorDecision.stage_ms``, in pipeline order ("total" is the whole update).
STAGES = ("freshness", "cloud", "static", "self", "fuse", "check", "cluster")

StateHistory = Union[Callable[[float], np.ndarray], np.ndarray, Sequence]


@dataclass(frozen=True, eq=False)
class MonitorDecision:
    """What one monitor update decided, and what it saw.

    Attributes:
        stop: True when the arm must stop (an intruder, or the monitor cannot see: fail closed).
        reason: one line for the log ("" when clear).
        distance_m: distance of the closest confirmed point to a capsule surface, m (inf if none).
        link: link id of that capsule (0..8, 8 = holder), -1 if none.
        point: (3,) that point, m, lab frame (NaN if none).
        time_s: the update's time (``now_s``), s.
        n_points: points in ``cloud``.
        stage_ms: wall time of each stage of ``STAGES`` and ``total``, ms.
        flagged: (M, 3) confirmed flagged points (closer than the threshold, clustered), m.
        cloud: (N, 3) the filtered, fused cloud the check looked at, m.
        config_index: configuration of the closest approach: 0 = ``q_now``, k >= 1 = the
            k-th checked configuration of the look-ahead; -1 if none.
        lookahead: True when the closest approach is on the look-ahead, not at ``q_now``.
        counts: number of points after each stage (``raw``, ``cropped``, ``static``, ``self``,
            ``fused``, ``flagged``, ``confirmed``) and ``configs`` checked.
        capsules: (n, 2, 3) capsule end points at the closest approach's configuration (for
            the debug image), or None.
    """

    stop: bool
    reason: str
    distance_m: float
    link: int
    point: np.ndarray
    time_s: float
    n_points: int
    stage_ms: dict
    flagged: np.ndarray
    cloud: np.ndarray
    config_index: int = -1
    lookahead: bool = False
    counts: dict = field(default_factory=dict)
    capsules: Optional[np.ndarray] = None

    def summary(self) -> str:
        """One log line: the decision, distance, link and point."""
        if not self.stop:
            return f"clear ({self.n_points} points, {self.stage_ms.get('total', float('nan')):.1f} ms)"
        if not math.isfinite(self.distance_m):
            return f"stop: {self.reason}"
        x, y, z = self.point
        return (f"stop: {self.reason} (point {x:+.3f} {y:+.3f} {z:+.3f} m, {len(self.flagged)} flagged points)")


def _capsule_outline(a: np.ndarray, b: np.ndarray, r: float, n: int = 16) -> np.ndarray:
    """(2n + 1, 2) closed outline of a capsule's projection: segment a-b (2D, m) grown by r."""
    d = b - a
    ang = math.atan2(d[1], d[0]) if np.linalg.norm(d) > 1e-12 else 0.0
    t1 = ang + np.linspace(-math.pi / 2, math.pi / 2, n)  # the cap around b
    t0 = ang + np.linspace(math.pi / 2, 3 * math.pi / 2, n)  # the cap around a
    pts = np.vstack([b + r * np.column_stack([np.cos(t1), np.sin(t1)]),
                     a + r * np.column_stack([np.cos(t0), np.sin(t0)])])
    return np.vstack([pts, pts[:1]])


class _StateLookup:
    """Joint state at a time from a callable or a (time, q) history, by linear interpolation."""

    def __init__(self, history: StateHistory, tolerance_s: float) -> None:
        self.tolerance_s = tolerance_s
        self.fn: Optional[Callable[[float], np.ndarray]] = None
        if callable(history):
            self.fn = history
            return
        if isinstance(history, tuple) and len(history) == 2 and np.ndim(history[0]) == 1 \
                and np.ndim(history[1]) == 2:  # (times, qs)
            times, qs = np.asarray(history[0], float), np.asarray(history[1], float)
        else:
            try:  # (T, 8) rows of (time_s, q1..q7)
                a = np.asarray(history, dtype=float)
                if a.ndim != 2 or a.shape[1] != 8:
                    raise ValueError
                times, qs = a[:, 0], a[:, 1:]
            except ValueError:  # a sequence of (time_s, q) pairs
                times = np.array([float(t) for t, _ in history])
                qs = np.array([np.asarray(q, dtype=float).reshape(7) for _, q in history]).reshape(-1, 7)
        if qs.shape != (len(times), 7):
            raise ValueError(f"joint-state history: {len(times)} times but q of shape {qs.shape}")
        if len(times) == 0:
            raise ValueError("empty joint-state history")
        order = np.argsort(times, kind="stable")
        self.times, self.qs = times[order], qs[order]

    def __call__(self, t: float) -> np.ndarray:
        """q (7,) at time t; ValueError if t is outside the history by more than the tolerance."""
        if self.fn is not None:
            return np.asarray(self.fn(t), dtype=float).reshape(7)
        times, qs = self.times, self.qs
        if t < times[0] - self.tolerance_s or t > times[-1] + self.tolerance_s:
            raise ValueError(f"no joint state at t = {t:.3f} s (history covers {times[0]:.3f} .. {times[-1]:.3f} s)")
        i = int(np.searchsorted(times, t))
        if i <= 0:
            return qs[0].copy()
        if i >= len(times):
            return qs[-1].copy()
        t0, t1 = times[i - 1], times[i]
        w = 0.0 if t1 <= t0 else (t - t0) / (t1 - t0)
        return (1.0 - w) * qs[i - 1] + w * qs[i]


class _FailClosed(Exception):
    """An update that cannot see: stop with this reason."""


class CollisionMonitor:
    """The point-cloud collision monitor of one scenario.

    Args:
        monitor: every threshold.
        cameras: the depth range and the number of cameras expected.
        lab: the static boxes and the robot base.
        payload: the holder and sample (the holder capsules).
        expected_cameras: camera names that must each deliver a frame, or their number
            (default: one per row of ``cameras.positions_m``).
        min_valid_fraction: a frame with a smaller fraction of valid pixels is blind (a
            covered lens, everything closer than the minimum range): stop. 0 disables.
        clear_margin_m: ``workspace_clear`` wants no point within ``safety_distance_m`` plus
            this, m.
        lookahead_step_m: largest capsule-end motion between two checked configurations of
            the look-ahead, m; the threshold is raised by it (default: half a voxel).
        state_tolerance_s: how far a frame time may lie outside the joint-state history, s.
        self_filter: optional ``SelfFilter`` to use (default: from ``monitor.self_filter_*``).
        check_base: also flag points near the fixed base (link 0); default False.
    """

    def __init__(self, monitor: MonitorConfig, cameras: CamerasConfig, lab: LabConfig, payload: Payload, *,
                 expected_cameras: Union[int, Sequence[str], None] = None,
                 min_valid_fraction: float = 0.05, clear_margin_m: float = 0.05,
                 lookahead_step_m: Optional[float] = None, state_tolerance_s: float = 0.02,
                 self_filter: Optional[SelfFilter] = None, check_base: bool = False) -> None:
        self.config = cfg = monitor
        self.cameras, self.lab, self.payload = cameras, lab, payload
        self.body = RobotBody(lab, payload) if self_filter is None else self_filter.body
        self.self_filter = self_filter or SelfFilter(self.body, cfg.self_filter_offset_m, cfg.self_filter_scale)
        if expected_cameras is None:
            expected_cameras = len(cameras.positions_m)
        if isinstance(expected_cameras, int):
            self.expected_names: tuple[str, ...] = ()
            self.expected_count = expected_cameras
        else:
            self.expected_names = tuple(expected_cameras)
            self.expected_count = len(self.expected_names)
        self.min_valid_fraction = float(min_valid_fraction)
        self.clear_margin_m = float(clear_margin_m)
        self.lookahead_step_m = float(cfg.voxel_m / 2 if lookahead_step_m is None else lookahead_step_m)
        if self.lookahead_step_m <= 0:
            raise ValueError(f"lookahead_step_m = {self.lookahead_step_m} must be > 0")
        self.state_tolerance_s = float(state_tolerance_s)
        self.ws_min = np.asarray(cfg.workspace_min_m, dtype=float)
        self.ws_max = np.asarray(cfg.workspace_max_m, dtype=float)
        self.max_range_m = float(cameras.max_range_m)
        self.min_range_m = float(cameras.min_range_m)
        self.check_mask = np.ones(len(self.body.links), dtype=bool) if check_base else self.body.links != 0
        # static boxes that can matter: those whose margin-inflated box meets the workspace
        lo, hi = [], []
        for b in static_boxes(lab):
            c, h = np.asarray(b.centre_m, float), np.asarray(b.size_m, float) / 2
            if np.all(c + h + cfg.static_margin_m >= self.ws_min) and np.all(c - h - cfg.static_margin_m <= self.ws_max):
                lo.append(c - h)
                hi.append(c + h)
        self.static_lo = np.array(lo).reshape(-1, 3)
        self.static_hi = np.array(hi).reshape(-1, 3)
        self._intrinsics: dict[tuple, o3d.camera.PinholeCameraIntrinsic] = {}
        self.last_clear: Optional[MonitorDecision] = None

    # ------------------------------------------------------------------ public API
    def update(self, frames: Sequence[Any], state_history: StateHistory, q_now: np.ndarray,
               future_qs: Optional[np.ndarray], now_s: float) -> MonitorDecision:
        """One monitor cycle: should the arm stop now?

        Args:
            frames: the latest frame of each camera (``DepthFrame``-like; None = missing).
            state_history: joint state at a time: a callable ``t -> q (7,)`` (rad), an
                (T, 8) array of rows (time_s, q1..q7), a sequence of (time_s, q) pairs, or a
                tuple (times (T,), qs (T, 7)); linearly interpolated at each frame's time.
            q_now: (7,) the current joint positions, rad.
            future_qs: (K, 7) joint positions of the remaining timed trajectory over the
                horizon (``monitor.horizon_s``), in time order, rad; None or K = 0 when still.
            now_s: the current time, s, same clock as the frames.
        Returns:
            the ``MonitorDecision``.
        """
        return self._run(frames, state_history, q_now, future_qs, now_s, self.config.safety_distance_m)

    def workspace_clear(self, frames: Sequence[Any], q: np.ndarray, now_s: float) -> bool:
        """True when no unexpected point is within ``safety_distance_m + clear_margin_m`` of
        the arm standing at ``q`` (rad) and every camera is fresh; the decision behind the
        answer is kept in ``last_clear``. For the wait-until-clear logic after a stop."""
        q = np.asarray(q, dtype=float).reshape(7)
        dec = self._run(frames, lambda t: q, q, None, now_s, self.config.safety_distance_m + self.clear_margin_m)
        self.last_clear = dec
        return not dec.stop

    # ------------------------------------------------------------------ the pipeline
    def _run(self, frames, state_history, q_now, future_qs, now_s, threshold) -> MonitorDecision:
        t_start = time.perf_counter()
        stage_ms = {s: 0.0 for s in STAGES}
        counts = {k: 0 for k in ("raw", "cropped", "static", "self", "fused", "flagged", "confirmed", "configs")}
        empty = np.empty((0, 3))

        def fail(reason: str, cloud: np.ndarray = empty) -> MonitorDecision:
            stage_ms["total"] = (time.perf_counter() - t_start) * 1e3
            return MonitorDecision(True, reason, math.inf, -1, np.full(3, np.nan), float(now_s), len(cloud),
                                   stage_ms, empty, cloud, counts=counts)

        # (a) freshness, fail closed
        t0 = time.perf_counter()
        try:
            frames = self._check_frames(frames, now_s)
            lookup = _StateLookup(state_history, self.state_tolerance_s)
            q_frames = [lookup(float(f.time_s)) for f in frames]
        except _FailClosed as e:
            stage_ms["freshness"] = (time.perf_counter() - t0) * 1e3
            return fail(str(e))
        except (ValueError, LookupError) as e:  # no joint state for a frame's time
            stage_ms["freshness"] = (time.perf_counter() - t0) * 1e3
            return fail(f"joint state: {e}")
        q_now = np.asarray(q_now, dtype=float).reshape(7)
        stage_ms["freshness"] = (time.perf_counter() - t0) * 1e3

        # (b)..(e) per frame: cloud, static, self
        kept = []
        for f, qf in zip(frames, q_frames, strict=True):
            t0 = time.perf_counter()
            try:
                pts = self._frame_points(f)
            except _FailClosed as e:
                stage_ms["cloud"] += (time.perf_counter() - t0) * 1e3
                return fail(str(e))
            counts["raw"] += len(pts)
            cols = np.ascontiguousarray(pts.T)  # (3, N): contiguous coordinate rows compare ~4x faster
            cols = np.compress(self._in_workspace(cols), cols, axis=1)  # stays C-contiguous (cols[:, m] would not)
            counts["cropped"] += cols.shape[1]
            t1 = time.perf_counter()
            stage_ms["cloud"] += (t1 - t0) * 1e3
            cols = np.compress(self._not_static(cols), cols, axis=1)
            counts["static"] += cols.shape[1]
            t2 = time.perf_counter()
            stage_ms["static"] += (t2 - t1) * 1e3
            pts = cols.T
            pts = pts[self.self_filter.filter(pts, qf)]
            counts["self"] += len(pts)
            stage_ms["self"] += (time.perf_counter() - t2) * 1e3
            kept.append(pts)

        # fuse and voxel-downsample
        t0 = time.perf_counter()
        cloud = np.concatenate(kept) if kept else empty
        if len(cloud):
            pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud))
            cloud = np.asarray(pcd.voxel_down_sample(self.config.voxel_m).points)
        counts["fused"] = len(cloud)
        stage_ms["fuse"] = (time.perf_counter() - t0) * 1e3

        # (f) check against the capsules now and along the look-ahead
        t0 = time.perf_counter()
        radii = self.body.radii[self.check_mask]
        links = self.body.links[self.check_mask]
        if len(cloud):
            configs, ends_all = self._lookahead_configs(q_now, future_qs)
            counts["configs"] = len(configs)
            inflate = self.lookahead_step_m if len(configs) > 1 else 0.0
            dist, cap, conf = self._closest(cloud, ends_all[:, self.check_mask], radii, threshold + inflate)
            flagged = dist < threshold + inflate
        else:  # nothing left to check
            configs, flagged = q_now[None], np.zeros(0, dtype=bool)
        counts["flagged"] = int(flagged.sum())
        stage_ms["check"] = (time.perf_counter() - t0) * 1e3

        # noise rejection: enough flagged points close together
        t0 = time.perf_counter()
        confirmed = np.zeros(len(cloud), dtype=bool)
        idx = np.flatnonzero(flagged)
        if len(idx) >= self.config.min_cluster_points:
            fp = cloud[idx]
            n_near = cKDTree(fp).query_ball_point(fp, r=2.0 * self.config.voxel_m, return_length=True)
            confirmed[idx[n_near >= self.config.min_cluster_points]] = True
        counts["confirmed"] = int(confirmed.sum())
        stage_ms["cluster"] = (time.perf_counter() - t0) * 1e3

        stage_ms["total"] = (time.perf_counter() - t_start) * 1e3
        if not confirmed.any():
            return MonitorDecision(False, "", math.inf, -1, np.full(3, np.nan), float(now_s), len(cloud), stage_ms,
                                   empty, cloud, counts=counts)
        ci = np.flatnonzero(confirmed)
        best = ci[np.argmin(dist[ci])]
        k, c = int(conf[best]), int(cap[best])
        link = int(links[c])
        where = "at the current pose" if k == 0 else f"on the look-ahead (configuration {k} of {len(configs) - 1})"
        reason = (f"{int(confirmed.sum())} points within {threshold:.3f} m of the arm: closest "
                  f"{dist[best]:.3f} m from link {link} {where}")
        return MonitorDecision(True, reason, float(dist[best]), link, cloud[best].copy(), float(now_s), len(cloud),
                               stage_ms, cloud[confirmed], cloud, config_index=k, lookahead=k > 0, counts=counts,
                               capsules=self.body.capsules_at(configs[k])[0])

    def _check_frames(self, frames: Sequence[Any], now_s: float) -> list:
        """The frames, or _FailClosed naming the first missing, stale or future one."""
        frames = list(frames) if frames is not None else []
        max_age = self.config.max_frame_age_s
        for i, f in enumerate(frames):
            if f is None:
                raise _FailClosed(f"camera {i} missing: no frame")
        names = [str(f.camera) for f in frames]
        for name in set(names):
            if names.count(name) > 1:
                raise _FailClosed(f"camera {name}: {names.count(name)} frames in one update (another camera missing?)")
        for name in self.expected_names:
            if name not in names:
                raise _FailClosed(f"camera {name} missing: no frame")
        if len(frames) < max(self.expected_count, 1):
            raise _FailClosed(f"camera missing: {len(frames)} frame(s), expected {max(self.expected_count, 1)}")
        for f in frames:
            age = float(now_s) - float(f.time_s)
            if age > max_age:
                raise _FailClosed(f"camera {f.camera} stale: frame age {age:.3f} s > {max_age:.3f} s")
            if age < -max_age:
                raise _FailClosed(f"camera {f.camera} frame from the future: time {float(f.time_s):.3f} s, "
                                  f"now {float(now_s):.3f} s (clock offset?)")
        return frames

    def _frame_points(self, f) -> np.ndarray:
        """(N, 3) lab-frame points of one frame (Open3D back-projection), m."""
        depth = np.asarray(f.depth_m, dtype=np.float32)
        k = f.intrinsics
        if depth.shape != (int(k.height), int(k.width)):
            raise _FailClosed(f"camera {f.camera}: depth image {depth.shape} does not match intrinsics "
                              f"{int(k.width)}x{int(k.height)}")
        bad = ~np.isfinite(depth) | (depth < self.min_range_m) | (depth > self.max_range_m)
        if bad.any():
            depth = np.where(bad, np.float32(0.0), depth)
        valid = depth.size - int(np.count_nonzero(bad))
        if valid < self.min_valid_fraction * depth.size:
            raise _FailClosed(f"camera {f.camera} blind: {valid / max(depth.size, 1):.1%} valid pixels "
                              f"< {self.min_valid_fraction:.0%}")
        key = (int(k.width), int(k.height), float(k.fx), float(k.fy), float(k.cx), float(k.cy))
        intr = self._intrinsics.get(key)
        if intr is None:
            intr = self._intrinsics[key] = o3d.camera.PinholeCameraIntrinsic(*key)
        extrinsic = np.linalg.inv(np.asarray(f.pose, dtype=np.float64))
        pcd = o3d.geometry.PointCloud.create_from_depth_image(
            o3d.geometry.Image(cast("Buffer", np.ascontiguousarray(depth))), intr, extrinsic, depth_scale=1.0,
            depth_trunc=self.max_range_m, stride=1, project_valid_depth_only=True)
        return np.asarray(pcd.points)

    def _in_workspace(self, cols: np.ndarray) -> np.ndarray:
        """Mask of the points (columns of a (3, N) array, m) inside the workspace crop box."""
        lo, hi = self.ws_min, self.ws_max
        x, y, z = cols
        return (x >= lo[0]) & (x <= hi[0]) & (y >= lo[1]) & (y <= hi[1]) & (z >= lo[2]) & (z <= hi[2])

    def _not_static(self, cols: np.ndarray) -> np.ndarray:
        """Mask of the points (columns of a (3, N) array, m) farther than ``static_margin_m``
        from every static lab box."""
        keep = np.ones(cols.shape[1], dtype=bool)
        m = self.config.static_margin_m
        x, y, z = cols
        for lo, hi in zip(self.static_lo, self.static_hi, strict=True):
            cand = np.flatnonzero((z >= lo[2] - m) & (z <= hi[2] + m) & (x >= lo[0] - m) & (x <= hi[0] + m)
                                  & (y >= lo[1] - m) & (y <= hi[1] + m))
            if len(cand) == 0:
                continue
            sq = np.zeros(len(cand))
            for axis in range(3):
                c = cols[axis, cand]
                out = np.maximum(np.maximum(lo[axis] - c, c - hi[axis]), 0.0)  # distance outside, this axis
                sq += out * out
            keep[cand[sq < m * m]] = False
        return keep

    def _lookahead_configs(self, q_now: np.ndarray, future_qs: Optional[np.ndarray]):
        """(M, 7) configurations to check and (M, n, 2, 3) their capsule ends: q_now first, then the look-ahead, so that every
        configuration along the path (joint-linear between the given samples) has each capsule
        end within ``lookahead_step_m`` of the last checked configuration before it.

        With h = lookahead_step_m / 2: intermediate configurations are inserted until no capsule
        end moves more than h between two samples; then a sample is checked when the path
        length (the sum of the largest end motions) since the last checked one reaches h. A
        configuration between two samples is then within h of the sample before it, which is
        within h of a checked one (triangle inequality)."""
        if future_qs is None or len(future_qs) == 0:
            return q_now[None], self.body.capsules_at(q_now[None])[0]
        qs = np.vstack([q_now[None], np.asarray(future_qs, dtype=float).reshape(-1, 7)])
        h = self.lookahead_step_m / 2
        ends = self.body.capsules_at(qs)[0]  # (K, n, 2, 3)
        move = np.linalg.norm(np.diff(ends, axis=0), axis=-1).max(axis=(1, 2))  # (K-1,)
        if np.any(move > h):  # too coarse: insert joint-linear intermediate configurations
            n = np.maximum(1, np.ceil(move / h * 1.05).astype(np.int64))  # 5 %: the arc is a bit longer
            seg = np.repeat(np.arange(len(move)), n)
            w = (np.arange(len(seg)) - np.repeat(np.cumsum(n) - n, n)) / n[seg]
            qs = np.vstack([qs[seg] + w[:, None] * (qs[seg + 1] - qs[seg]), qs[-1:]])
            ends = self.body.capsules_at(qs)[0]
            move = np.linalg.norm(np.diff(ends, axis=0), axis=-1).max(axis=(1, 2))
        s = np.concatenate([[0.0], np.cumsum(move)])
        _, first = np.unique(np.floor(s / h), return_index=True)
        keep = np.sort(first)
        return qs[keep], ends[keep]

    def _closest(self, cloud: np.ndarray, ends: np.ndarray, radii: np.ndarray, reach: float):
        """Distance of each point to the nearest capsule surface over all configurations.

        Args:
            cloud: (N, 3) points, m; ends: (M, n, 2, 3) capsule end points of M configurations;
            radii: (n,) m; reach: only distances below this are needed, m.
        Returns:
            (dist (N,), capsule index (N,) into n, configuration index (N,) into M); +inf and -1
            for points farther than ``reach`` from every capsule (a point that far may still
            get its exact distance).

        Each capsule's sweep over the M configurations lies in a ball around the mean of its
        end points; only the points within that ball grown by ``reach`` get exact distances
        to that capsule at every configuration.
        """
        n_pts = len(cloud)
        dist = np.full(n_pts, np.inf)
        cap = np.full(n_pts, -1, dtype=np.int64)
        conf = np.full(n_pts, -1, dtype=np.int64)
        if n_pts == 0:
            return dist, cap, conf
        m, n = ends.shape[:2]
        centre = ends.reshape(m, n, 2, 3).mean(axis=(0, 2))  # (n, 3)
        ball = np.linalg.norm(ends - centre[None, :, None, :], axis=-1).max(axis=(0, 2)) + radii + reach
        d2 = (np.einsum("ij,ij->i", cloud, cloud)[:, None] - 2.0 * cloud @ centre.T
              + np.einsum("ij,ij->i", centre, centre)[None, :])  # (N, n) squared distance to each ball centre
        inside = d2 <= ball * ball
        for c in np.flatnonzero(inside.any(axis=0)):
            sel = np.flatnonzero(inside[:, c])
            d = segment_distances(cloud[sel], ends[:, c, 0], ends[:, c, 1]) - radii[c]  # (len(sel), M)
            k = np.argmin(d, axis=1)
            dk = d[np.arange(len(sel)), k]
            better = dk < dist[sel]
            sb = sel[better]
            dist[sb], cap[sb], conf[sb] = dk[better], c, k[better]
        return dist, cap, conf

    # ------------------------------------------------------------------ debugging
    def write_debug(self, decision: MonitorDecision, directory: Union[str, Path], stem: str) -> tuple[Path, Path]:
        """Write what the monitor saw: ``<stem>.ply`` (the filtered cloud, flagged points red,
        the others grey) and ``<stem>.png`` (top and side views of the cloud, the flagged
        points, the closest one and the capsules at its configuration), with matplotlib's Agg
        canvas (no pyplot, no window).

        Returns:
            (ply path, png path).
        """
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        out = Path(directory)
        out.mkdir(parents=True, exist_ok=True)
        ply, png = out / f"{stem}.ply", out / f"{stem}.png"
        cloud = np.asarray(decision.cloud, dtype=float).reshape(-1, 3)
        flagged = np.asarray(decision.flagged, dtype=float).reshape(-1, 3)
        colours = np.full((len(cloud), 3), 0.6)
        if len(cloud) and len(flagged):
            d, i = cKDTree(cloud).query(flagged)
            colours[i[d < 1e-9]] = (1.0, 0.0, 0.0)
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud))
        pcd.colors = o3d.utility.Vector3dVector(colours)
        if not o3d.io.write_point_cloud(ply, pcd, write_ascii=False):
            raise OSError(f"could not write {ply}")

        fig = Figure(figsize=(10, 5), dpi=100)
        FigureCanvasAgg(fig)
        for col, (ax_i, ax_j, name) in enumerate(((0, 1, "top (x, y)"), (0, 2, "side (x, z)"))):
            ax = fig.add_subplot(1, 2, col + 1)
            if len(cloud):
                ax.scatter(cloud[:, ax_i], cloud[:, ax_j], s=1, c="0.6", linewidths=0)
            if decision.capsules is not None:
                for (p0, p1), r in zip(decision.capsules, self.body.radii, strict=True):
                    outline = _capsule_outline(p0[[ax_i, ax_j]], p1[[ax_i, ax_j]], r)
                    ax.fill(outline[:, 0], outline[:, 1], color="tab:blue", alpha=0.15, lw=0)
                    ax.plot(outline[:, 0], outline[:, 1], "-", color="tab:blue", lw=0.8, alpha=0.6)
            if len(flagged):
                ax.scatter(flagged[:, ax_i], flagged[:, ax_j], s=6, c="red", linewidths=0, label="flagged")
            if np.all(np.isfinite(decision.point)):
                ax.plot(decision.point[ax_i], decision.point[ax_j], "kx", ms=10, label="closest")
            ax.set_xlabel("xyz"[ax_i] + " (m)")
            ax.set_ylabel("xyz"[ax_j] + " (m)")
            ax.set_title(name)
            ax.set_aspect("equal", adjustable="datalim")
        fig.suptitle((decision.summary() if decision.stop else "clear")[:140], fontsize=8)
        fig.savefig(str(png))
        return ply, png


def monitor_for(scenario: Scenario, **kwargs: Any) -> CollisionMonitor:
    """The ``CollisionMonitor`` of a whole scenario: its ``monitor``, ``cameras``, ``lab`` and
    ``payload``; ``kwargs`` are the monitor's keyword-only options."""
    return CollisionMonitor(scenario.monitor, scenario.cameras, scenario.lab, scenario.payload, **kwargs)
