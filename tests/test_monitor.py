"""The point-cloud collision monitor (safety.monitor) and its self-filter (safety.self_filter).

Clouds come from real geometry: analytic samples of capsule and box surfaces, and depth
images rendered from sim.lab's pybullet lab with ER_TINY_RENDERER through a pinhole camera
in the OpenCV convention of drivers.depth_camera, with the D435-like noise and dropout of
the scenario's cameras section.

Choices the tests make, and why:

* The self-filter runs with offset 0.015 m, scale 1.1 (``VALIDATED_*``) instead of the config
  defaults 0.03 m, 1.1: with the defaults the removed band outside a capsule is
  r * 0.1 + 0.03 = 3.15 .. 4.05 cm for the capsule radii 1.5 .. 10.5 cm, so an object 3 cm
  from the arm would be filtered away as the arm (``test_default_self_filter_*`` records
  it). 0.015 / 1.1 gives a band of 1.65 .. 2.55 cm: wider than the noise of the arm's own
  rendered points outside its capsules (measured up to 1.6 cm over 301 poses, two cameras,
  212 x 120, noise 0.002 z^2, with the arm drawn as its capsules: the worst case), and
  narrower than 3 cm.
* The arm is rendered as pybullet draws it (the Panda's visual meshes, which
  ``LINK_CAPSULES`` enclose to 1 mm), and, for the worst case of the self-filter, as its
  capsule model (mesh visuals hidden, capsule visuals in their place: every surface point
  then lies on a capsule). The holder is always drawn as itself.
* The cameras are the scenario's two (``cameras.positions_m``, inside the hutch).
"""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
from scipy.spatial.transform import Rotation

from drivers.config import HolderConfig, SampleConfig, Scenario
from sim.sim_depth_camera import render_true_depth
from drivers.depth_camera import DepthFrame, Intrinsics, camera_pose_look_at
from drivers.lab_geometry import static_boxes
from drivers.robot_model import capsule_frame, home_rad, limits_for
from hil.planning.timing import time_segment
from safety.monitor import STAGES, MonitorDecision, monitor_for
from safety.self_filter import HOLDER_LINK, RobotBody, SelfFilter, segment_distances
from sim.lab import Lab
from sim.backends import lab_for

ROOT = Path(__file__).resolve().parent.parent

#: The self-filter values these tests validate (see the module docstring).
VALIDATED_OFFSET_M = 0.015
VALIDATED_SCALE = 1.1
#: Where ER_TINY_RENDERER samples pixel (u, v) relative to its OpenCV centre, px (measured
#: on the silhouette of a face-on box: with this shift the rendered silhouette matches the
#: pinhole projection pixel for pixel, without it 81 of 1600 border pixels differ).
NEAR_M, FAR_M = 0.01, 8.0


def make_scenario(**monitor) -> Scenario:
    s = Scenario()
    mon = dict(self_filter_offset_m=VALIDATED_OFFSET_M, self_filter_scale=VALIDATED_SCALE)
    mon.update(monitor)
    return dataclasses.replace(s, monitor=dataclasses.replace(s.monitor, **mon))


# ---------------------------------------------------------------------------------------
# rendering depth frames from the pybullet lab

def render_depth(lab: Lab, pose: np.ndarray, k: Intrinsics) -> np.ndarray:
    """(H, W) true z depth, m, of the lab seen from ``pose`` (OpenCV axes); 0 = nothing."""
    return render_true_depth(lab.client, pose, k, FAR_M, NEAR_M)


class Scene:
    """The lab with the arm, two cameras and a noise model, rendering ``DepthFrame``s.

    Args:
        capsule_arm: draw links 0..7 as their capsules (the monitor's model) instead of the
            Panda meshes (the default, as pybullet and the sim camera draw them); the holder is
            always drawn as itself.
    """

    def __init__(self, scenario: Scenario, capsule_arm: bool = False, size=(212, 120)):
        self.scenario = scenario
        self.lab = lab_for(scenario, gui=False)
        self.body = RobotBody(scenario.lab, scenario.payload)
        cams = scenario.cameras
        self.k = Intrinsics.from_fov(size[0], size[1], cams.hfov_deg, cams.vfov_deg)
        self.poses = [camera_pose_look_at(p, t) for p, t in zip(cams.positions_m, cams.look_at_m, strict=True)]
        self.capsule_ids: list = []
        c = self.lab.client
        if capsule_arm:
            for k in range(8):
                c.changeVisualShape(self.lab.arm_id, self.lab.link_index[k], rgbaColor=[0, 0, 0, 0])
            for i, link in enumerate(self.body.links):
                if link == HOLDER_LINK:
                    continue
                p0, p1 = self.body.local[i]
                vis = c.createVisualShape(c.GEOM_CAPSULE, radius=float(self.body.radii[i]),
                                          length=float(np.linalg.norm(p1 - p0)), rgbaColor=[0.9, 0.9, 0.9, 1])
                self.capsule_ids.append((i, c.createMultiBody(baseMass=0, baseCollisionShapeIndex=-1,
                                                              baseVisualShapeIndex=vis)))
        self.q = home_rad(scenario)
        self.set_arm(self.q)

    def set_arm(self, q) -> None:
        self.q = np.asarray(q, dtype=float)
        self.lab.set_joint_positions(self.q)
        if self.capsule_ids:
            ends = self.body.capsules_at(self.q)[0]
            for i, bid in self.capsule_ids:
                t = capsule_frame(ends[i, 0], ends[i, 1])
                self.lab.client.resetBasePositionAndOrientation(bid, t[:3, 3].tolist(),
                                                                Rotation.from_matrix(t[:3, :3]).as_quat().tolist())

    def depth(self, cam: int, rng=None) -> np.ndarray:
        """float32 depth of camera ``cam`` with the scenario's noise and dropout (rng None: exact)."""
        z = render_depth(self.lab, self.poses[cam], self.k)
        cfg = self.scenario.cameras
        if rng is not None:
            hit = z > 0
            z = z + rng.standard_normal(z.shape) * cfg.noise_per_m2 * z * z
            z[~hit | (rng.random(z.shape) < cfg.dropout)] = 0.0
        z[(z < cfg.min_range_m) | (z > cfg.max_range_m)] = 0.0
        return z.astype(np.float32)

    def frames(self, t: float, rng=None, q=None) -> list[DepthFrame]:
        """One frame per camera at time ``t`` (s), the arm at ``q`` (default: as it is)."""
        if q is not None:
            self.set_arm(q)
        return [DepthFrame(f"camera{i}", self.depth(i, rng), self.k, self.poses[i], float(t), 0)
                for i in range(len(self.poses))]

    def add_box(self, name: str, centre, half) -> None:
        self.lab.add_box(name, list(half), list(centre), rgba=(0.9, 0.2, 0.2, 1.0))

    def add_rod(self, name: str, centre, radius: float, length: float, axis=(0.0, 0.0, 1.0)) -> None:
        rot, _ = Rotation.align_vectors([axis], [[0.0, 0.0, 1.0]])
        self.lab.add_cylinder(name, radius, length, list(centre), rot.as_quat().tolist(), rgba=(0.9, 0.2, 0.2, 1.0))

    def close(self) -> None:
        self.lab.close()


@pytest.fixture(scope="module")
def scenario():
    return make_scenario()


@pytest.fixture(scope="module")
def scene(scenario):
    s = Scene(scenario)
    yield s
    s.close()


@pytest.fixture(scope="module")
def capsule_scene(scenario):
    s = Scene(scenario, capsule_arm=True)
    yield s
    s.close()


@pytest.fixture
def clean_scene(scene):
    """The shared scene, the arm back at home and every added obstacle removed afterwards."""
    static = set(scene.lab.obstacles)
    scene.set_arm(home_rad(scene.scenario))
    yield scene
    for name in list(scene.lab.obstacles):
        if name not in static:
            scene.lab.remove_body(name)
    scene.set_arm(home_rad(scene.scenario))


@pytest.fixture(scope="module")
def monitor(scenario):
    return monitor_for(scenario)


# ---------------------------------------------------------------------------------------
# geometry helpers

def capsule_surface(ends: np.ndarray, radii: np.ndarray, spacing: float = 0.004) -> np.ndarray:
    """Points on the surface of each capsule (cylinder and both hemispheres), about
    ``spacing`` apart, m."""
    out = []
    for (a, b), r in zip(ends, radii, strict=True):
        axis = b - a
        length = float(np.linalg.norm(axis))
        t = capsule_frame(a, b) if length > 1e-9 else np.eye(4)
        if length <= 1e-9:
            t[:3, 3] = a
        n_phi = max(8, int(2 * math.pi * r / spacing))
        phi = np.linspace(0, 2 * math.pi, n_phi, endpoint=False)
        zs = np.linspace(-length / 2, length / 2, max(2, int(length / spacing) + 1))
        zz, pp = np.meshgrid(zs, phi)
        local = [np.stack([r * np.cos(pp).ravel(), r * np.sin(pp).ravel(), zz.ravel()], 1)]
        n_th = max(4, int(math.pi / 2 * r / spacing))
        for sign in (-1.0, 1.0):
            th, pp2 = np.meshgrid(np.linspace(0, math.pi / 2, n_th), phi)
            local.append(np.stack([r * np.cos(th).ravel() * np.cos(pp2).ravel(),
                                   r * np.cos(th).ravel() * np.sin(pp2).ravel(),
                                   sign * (length / 2 + r * np.sin(th).ravel())], 1))
        p = np.concatenate(local)
        out.append(p @ t[:3, :3].T + t[:3, 3])
    return np.concatenate(out)


def box_surface(centre, half, spacing: float = 0.005) -> np.ndarray:
    """Points on the six faces of an axis-aligned box, about ``spacing`` apart, m."""
    c, h = np.asarray(centre, float), np.asarray(half, float)
    pts = []
    for ax in range(3):
        o1, o2 = [i for i in range(3) if i != ax]
        g1 = np.linspace(-h[o1], h[o1], max(2, int(2 * h[o1] / spacing) + 1))
        g2 = np.linspace(-h[o2], h[o2], max(2, int(2 * h[o2] / spacing) + 1))
        a, b = np.meshgrid(g1, g2)
        for sign in (-1, 1):
            p = np.zeros((a.size, 3))
            p[:, o1], p[:, o2], p[:, ax] = a.ravel(), b.ravel(), sign * h[ax]
            pts.append(p + c)
    return np.concatenate(pts)


def place_at_distance(dist_fn, start, direction, target: float, lo=0.0, hi=1.0) -> np.ndarray:
    """The position ``start + t * direction`` (t in [lo, hi], m) at which ``dist_fn(position)``
    equals ``target`` (m), by bisection (dist_fn increasing in t)."""
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    start = np.asarray(start, float)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if dist_fn(start + mid * d) < target:
            lo = mid
        else:
            hi = mid
    return start + 0.5 * (lo + hi) * d


def static_distance(points: np.ndarray, lab) -> np.ndarray:
    """Distance of each point to the nearest static lab box (0 inside), m."""
    d = np.full(len(points), np.inf)
    for b in static_boxes(lab):
        out = np.maximum(np.abs(points - np.array(b.centre_m)) - np.array(b.size_m) / 2, 0.0)
        d = np.minimum(d, np.linalg.norm(out, axis=1))
    return d


def random_poses(n: int, seed: int) -> np.ndarray:
    lim = limits_for("panda")
    return np.random.default_rng(seed).uniform(lim.q_min, lim.q_max, (n, 7))


# ---------------------------------------------------------------------------------------
# distances and capsules

def test_segment_distances_match_dense_sampling():
    rng = np.random.default_rng(0)
    a, b = rng.uniform(-1, 1, (5, 3)), rng.uniform(-1, 1, (5, 3))
    b[0] = a[0]  # a degenerate segment (a point)
    p = rng.uniform(-1.5, 1.5, (200, 3))
    t = np.linspace(0, 1, 20001)
    brute = np.stack([np.linalg.norm(p[:, None] - (a[i] + t[:, None] * (b[i] - a[i]))[None], axis=2).min(1)
                      for i in range(5)], 1)
    # dense sampling overestimates by at most half a sample step (segment length <= 3.5 m)
    assert np.allclose(segment_distances(p, a, b), brute, atol=1e-4)
    assert np.all(segment_distances(p, a, b) <= brute + 1e-9)


def test_capsules_at_many_configurations_equal_one_at_a_time(scenario):
    body = RobotBody(scenario.lab, scenario.payload)
    qs = random_poses(5, 1)
    many = body.capsules_at(qs)[0]
    for q, ends in zip(qs, many, strict=True):
        assert np.allclose(body.capsules_at(q)[0], ends, atol=1e-12)


def test_signed_distances_are_conservative_against_the_lab_arm(scenario):
    """The monitor's model of links 1..7 (LINK_CAPSULES, which enclose every mesh vertex) is
    never farther from a point than pybullet's lab arm, which collides as the exact link hulls
    (drivers.link_geometry): our distance is at most the lab's (0.5 mm: pybullet works in single
    precision, its GJK stops early) and within 10 cm of it (a point deep in a capsule can lie outside the hull)."""
    body = RobotBody(scenario.lab, scenario.payload)
    with lab_for(scenario, gui=False) as lab:
        c = lab.client
        probe = c.createMultiBody(baseMass=0, baseCollisionShapeIndex=c.createCollisionShape(c.GEOM_SPHERE, radius=1e-4))
        rng = np.random.default_rng(2)
        n = 0
        for q in random_poses(3, 3):
            lab.set_joint_positions(q)
            ends, radii, links = body.capsules_at(q)
            for _ in range(40):
                i = rng.integers(len(links))
                if links[i] in (0, HOLDER_LINK):
                    continue
                p = ends[i, 0] + rng.random() * (ends[i, 1] - ends[i, 0]) + rng.normal(0, 0.06, 3)
                c.resetBasePositionAndOrientation(probe, p.tolist(), [0, 0, 0, 1])
                k = int(links[i])
                sel = links == k
                ours = float((segment_distances(p[None], ends[sel, 0], ends[sel, 1]) - radii[sel]).min())
                pts = c.getClosestPoints(lab.arm_id, probe, distance=1.0, linkIndexA=lab.link_index[k])
                theirs = min(pt[8] for pt in pts) + 1e-4
                assert ours <= theirs + 5e-4 and theirs - ours < 0.1, (k, p, ours, theirs)
                n += 1
        assert n > 60


def test_distances_are_signed_and_name_the_link(scenario):
    body = RobotBody(scenario.lab, scenario.payload)
    q = home_rad(scenario)
    ends, radii, links = body.capsules_at(q)
    i = int(np.flatnonzero(links == 4)[0])
    mid = ends[i].mean(axis=0)
    d, link = body.distances(mid[None], q)
    assert link[0] == 4 and d[0] < -0.04  # on the axis: about -radius (another capsule may be closer)
    assert body.distances(np.empty((0, 3)), q)[0].shape == (0,)


@pytest.mark.parametrize("gripper", ["straight", "curved"])
def test_holder_capsules_enclose_the_sample(gripper):
    s = dataclasses.replace(Scenario(), holder=HolderConfig(gripper=gripper))
    body = RobotBody(s.lab, s.payload)
    assert body.sample_margin_m > 0.005  # the sample sits well inside the cylinder's capsule
    corners = body.sample_corners_flange()
    sel = body.links == HOLDER_LINK
    d = segment_distances(corners, body.local[sel, 0], body.local[sel, 1]) - body.radii[sel]
    assert np.all(d.min(axis=1) < 0)


def test_a_sample_sticking_out_of_the_holder_is_refused():
    s = dataclasses.replace(Scenario(), sample=SampleConfig(size_m=(0.2, 0.2, 0.2)))
    with pytest.raises(ValueError, match="do not enclose the sample"):
        RobotBody(s.lab, s.payload)


# ---------------------------------------------------------------------------------------
# the self-filter

def _object_3cm_away(body: RobotBody, q: np.ndarray, rng) -> np.ndarray:
    """Surface points of a 4 cm box whose closest point is exactly 3 cm from the capsules."""
    ends, radii, links = body.capsules_at(q)
    half = np.full(3, 0.02)
    i = rng.integers(len(links))
    start = ends[i].mean(axis=0)
    direction = rng.normal(size=3)
    centre = place_at_distance(lambda c: body.distances(box_surface(c, half, spacing=0.003), q)[0].min(), start,
                               direction, 0.03, hi=2.0)
    pts = box_surface(centre, half, spacing=0.003)
    assert body.distances(pts, q)[0].min() == pytest.approx(0.03, abs=1e-6)
    return pts


def test_self_filter_removes_the_whole_arm_and_keeps_an_object_3cm_away(scenario):
    """20 random poses within the official limits: every point of a dense sampling (4 mm) of
    all capsule surfaces (arm and holder) is removed; every point of a box whose nearest point
    is 3 cm from the arm survives."""
    body = RobotBody(scenario.lab, scenario.payload)
    filt = SelfFilter(body, VALIDATED_OFFSET_M, VALIDATED_SCALE)
    assert filt.band_m.min() > 0.0145 and filt.band_m.max() < 0.03
    rng = np.random.default_rng(4)
    for q in random_poses(20, 5):
        ends, radii, _ = body.capsules_at(q)
        own = capsule_surface(ends, radii)
        assert len(own) > 20000
        assert not filt.filter(own, q).any()
        obj = _object_3cm_away(body, q, rng)
        assert filt.filter(obj, q).all()


def test_default_self_filter_keeps_an_object_3cm_away():
    body = RobotBody(Scenario().lab, Scenario().payload)
    mc = Scenario().monitor
    filt = SelfFilter(body, mc.self_filter_offset_m, mc.self_filter_scale)
    rng = np.random.default_rng(6)
    for q in random_poses(5, 7):
        assert filt.filter(_object_3cm_away(body, q, rng), q).all()


@pytest.mark.parametrize("drawn", ["capsules", "meshes"])
def test_self_filter_removes_the_rendered_arm_with_sensor_noise(request, monitor, drawn):
    """21 poses (home and 20 random ones within the official limits), both cameras, D435-like
    noise and dropout: the arm seen by the cameras (drawn as its capsules, the worst case, or
    as the Panda meshes) leaves no point near itself after the monitor's filters: no stop."""
    scene = request.getfixturevalue("capsule_scene" if drawn == "capsules" else "scene")
    rng = np.random.default_rng(8)
    worst = -np.inf
    try:
        for q in np.vstack([home_rad(scene.scenario)[None], random_poses(20, 9)]):
            frames = scene.frames(1.0, rng, q=q)
            pts = np.concatenate([f.points_lab() for f in frames])
            pts = pts[static_distance(pts, scene.scenario.lab) > scene.scenario.monitor.static_margin_m]
            d, _ = scene.body.distances(pts, q)
            assert np.count_nonzero(d < 0.005) > 300  # the cameras do see the arm
            worst = max(worst, float(d[d < 0.1].max(initial=-1)))
            dec = monitor.update(frames, lambda t, q=q: q, q, None, 1.01)
            assert not dec.stop, dec.reason
            assert dec.counts["flagged"] == 0
            if dec.n_points:
                assert np.all(scene.body.distances(dec.cloud, q)[0] > monitor.self_filter.band_m.min())
    finally:
        scene.set_arm(home_rad(scene.scenario))
    # the noise puts the arm's own points up to ~1.6 cm outside the capsules; the band is wider
    assert 0.005 < worst < monitor.self_filter.band_m.min()


def test_rendered_panda_meshes_are_inside_the_capsules(scene, scenario):
    """Noise-free renders of the Panda meshes at 21 poses: every point of the arm lies inside
    the capsule model, to 1.5 mm (the capsules enclose the mesh vertices with 1 mm to spare;
    the rest is depth-buffer precision)."""
    try:
        for q in np.vstack([home_rad(scenario)[None], random_poses(20, 10)]):
            pts = np.concatenate([f.points_lab() for f in scene.frames(1.0, None, q=q)])
            pts = pts[static_distance(pts, scenario.lab) > 0.03]
            d, _ = scene.body.distances(pts, q)
            own = d < 0.1
            assert own.sum() > 300
            assert d[own].max() < 1.5e-3
    finally:
        scene.set_arm(home_rad(scenario))


# ---------------------------------------------------------------------------------------
# the monitor: stops and non-stops

def test_open3d_back_projection_is_the_pinhole_model(clean_scene, monitor):
    f = clean_scene.frames(1.0, np.random.default_rng(10))[0]
    ours = monitor._frame_points(f)
    exact = f.points_lab()  # drivers.depth_camera's numpy back-projection
    assert ours.shape == exact.shape
    assert np.allclose(np.sort(ours, axis=0), np.sort(exact, axis=0), atol=1e-6)


def test_rendered_box_is_where_it_was_put(clean_scene):
    """The renderer and the back-projection agree with the geometry: the faces of a box seen
    by camera 0 lie on the box, to the pixel footprint (1.2 cm at 1.3 m, 212 px)."""
    scene = clean_scene
    centre, half = np.array([0.25, -0.75, 0.1]), np.array([0.04, 0.04, 0.04])
    scene.add_box("probe_box", centre, half)
    pts = scene.frames(1.0, None)[0].points_lab()
    near = pts[np.all(np.abs(pts - centre) < half + 0.02, axis=1)]
    assert len(near) > 30
    out = np.maximum(np.abs(near - centre) - half, 0).max(axis=1)
    inside = np.abs(near - centre).max(axis=1) < half[0] - 0.002
    assert out.max() < 1e-3 and not inside.any()  # on the surface, not inside or beside it


def _hand_box(scene: Scene, q: np.ndarray, link: int, distance: float) -> tuple[np.ndarray, np.ndarray]:
    """Centre and half size of an 8 cm box at ``distance`` (m) from the arm, beside ``link``,
    on the side facing camera 0."""
    body = scene.body
    ends, radii, links = body.capsules_at(q)
    i = int(np.flatnonzero(links == link)[-1])
    start = ends[i].mean(axis=0)
    axis = ends[i, 1] - ends[i, 0]
    towards = np.asarray(scene.scenario.cameras.positions_m[0]) - start
    if np.linalg.norm(axis) > 1e-6:
        axis /= np.linalg.norm(axis)
        towards -= towards.dot(axis) * axis
    towards[2] = 0.0
    half = np.full(3, 0.04)
    centre = place_at_distance(lambda c: body.distances(box_surface(c, half), q)[0].min(), start, towards,
                               distance, hi=1.0)
    return centre, half


def test_hand_2cm_from_a_link_stops_with_that_link(clean_scene, monitor, tmp_path):
    """An 8 cm box 2 cm from link 4 (the elbow) at rest: stop, link 4, distance about 2 cm.
    Tolerance: the self-filter removes the points within its band (2.2 cm at link 4), the
    voxels are 1 cm and the noise about 3 mm at 1.3 m, so the closest surviving point lies
    between 1.5 and 3.5 cm."""
    scene = clean_scene
    q = home_rad(scene.scenario)
    centre, half = _hand_box(scene, q, 4, 0.02)
    pts = box_surface(centre, half)
    d, link = scene.body.distances(pts, q)
    assert d.min() == pytest.approx(0.02, abs=1e-6) and link[np.argmin(d)] == 4
    scene.add_box("hand", centre, half)
    dec = monitor.update(scene.frames(2.0, np.random.default_rng(11)), lambda t: q, q, None, 2.03)
    assert dec.stop, dec.counts
    assert dec.link == 4
    assert 0.015 <= dec.distance_m <= 0.035
    assert not dec.lookahead and dec.config_index == 0
    assert np.abs(dec.point - centre).max() < half[0] + 0.02  # the closest point is on the box
    assert len(dec.flagged) >= scene.scenario.monitor.min_cluster_points
    assert "link 4" in dec.reason and "current pose" in dec.reason
    assert set(STAGES) | {"total"} <= set(dec.stage_ms)
    assert not monitor.workspace_clear(scene.frames(2.0, np.random.default_rng(12)), q, 2.01)

    ply, png = monitor.write_debug(dec, tmp_path, "stop001")
    cloud = o3d.io.read_point_cloud(str(ply))
    assert len(cloud.points) == dec.n_points
    red = np.all(np.isclose(np.asarray(cloud.colors), (1.0, 0.0, 0.0)), axis=1)
    assert red.sum() == len(dec.flagged)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10000


def test_hand_30cm_away_is_seen_but_no_stop(clean_scene, monitor):
    scene = clean_scene
    q = home_rad(scene.scenario)
    centre, half = _hand_box(scene, q, 4, 0.30)
    scene.add_box("hand", centre, half)
    frames = scene.frames(2.0, np.random.default_rng(13))
    dec = monitor.update(frames, lambda t: q, q, None, 2.03)
    assert not dec.stop, dec.reason
    on_box = np.all(np.abs(dec.cloud - centre) < half + 0.015, axis=1)
    assert on_box.sum() > 30  # the box is in the cloud the check looked at
    assert monitor.workspace_clear(frames, q, 2.01)


def _moving_arm():
    """A timed J1 + J4 motion from home (speed factor 0.5, 1 ms samples) and a mid-motion index."""
    s = Scenario()
    q0 = home_rad(s)
    q1 = q0 + np.array([0.8, 0.0, 0.0, 0.4, 0.0, 0.0, 0.0])
    traj = time_segment(q0, q1, limits_for("panda"), s.speed_factor).sample().positions
    return traj, len(traj) // 2


def test_thin_rod_in_the_path_stops_from_the_look_ahead(clean_scene, monitor):
    """A 1 cm rod 1.5 cm from where the holder will be 0.3 s ahead, but more than 8 cm from
    the arm now: stop from the look-ahead; the same frames without the look-ahead: no stop."""
    scene = clean_scene
    traj, i = _moving_arm()
    horizon = int(round(scene.scenario.monitor.horizon_s / 0.001))
    q_now = traj[i]
    future = traj[i:i + horizon + 1:10]  # every 10 ms, as hil.execution.guard passes it
    body = scene.body
    ends_end = body.capsules_at(future[-1])[0]
    hold = np.flatnonzero(body.links == HOLDER_LINK)[-1]
    c_end = ends_end[hold].mean(axis=0)
    motion = c_end - body.capsules_at(q_now)[0][hold].mean(axis=0)

    def rod_points(p):  # the rod's surface, 5 mm radius, 30 cm long, vertical
        a, t = np.meshgrid(np.linspace(0, 2 * math.pi, 12, endpoint=False), np.linspace(-0.15, 0.15, 61))
        return p + np.stack([0.005 * np.cos(a).ravel(), 0.005 * np.sin(a).ravel(), t.ravel()], axis=1)

    def future_distance(p):
        return min(body.distances(rod_points(p), qf)[0].min() for qf in future[-5:])

    p = place_at_distance(future_distance, c_end, motion, 0.015, hi=0.5)
    assert body.distances(rod_points(p), q_now)[0].min() > 0.08
    scene.set_arm(q_now)
    scene.add_rod("rod", p, 0.005, 0.3)
    history = np.column_stack([np.arange(len(traj)) * 0.001, traj])
    t_now = i * 0.001
    frames = scene.frames(t_now - 0.01, np.random.default_rng(14), q=traj[i - 10])
    dec = monitor.update(frames, history, q_now, future, t_now)
    assert dec.stop, dec.counts
    assert dec.lookahead and dec.config_index > 0
    assert dec.link in (7, HOLDER_LINK)
    assert np.hypot(*(dec.point - p)[:2]) < 0.02  # the flagged point is on the rod
    assert "look-ahead" in dec.reason
    still = monitor.update(frames, history, q_now, None, t_now)
    assert not still.stop, still.reason


def test_each_frame_is_self_filtered_with_the_state_at_its_own_time(clean_scene, monitor):
    """Camera 0 sees the arm 0.13 s before camera 1 while it moves at full speed (speed factor 0.5): with the
    history each frame is filtered at its own pose (no stop); filtering both at the current
    pose leaves camera 0's view of the arm as an intruder (stop)."""
    scene = clean_scene
    traj, i = _moving_arm()
    history = np.column_stack([np.arange(len(traj)) * 0.001, traj])
    rng = np.random.default_rng(15)
    i0, i1 = i - 130, i
    f0 = scene.frames(i0 * 0.001, rng, q=traj[i0])[0]
    f1 = scene.frames(i1 * 0.001, rng, q=traj[i1])[1]
    now = i1 * 0.001 + 0.005
    q_now = traj[i1 + 5]
    moved = np.abs(scene.body.capsules_at(traj[i0])[0] - scene.body.capsules_at(q_now)[0]).max()
    assert moved > 0.04
    dec = monitor.update([f0, f1], history, q_now, None, now)
    assert not dec.stop, dec.reason
    pairs = [(t, q) for t, q in zip(history[:, 0], traj, strict=True)]  # the other history forms
    assert not monitor.update([f0, f1], pairs, q_now, None, now).stop
    assert not monitor.update([f0, f1], (history[:, 0], traj), q_now, None, now).stop
    wrong = monitor.update([f0, f1], lambda t: q_now, q_now, None, now)
    assert wrong.stop


def test_static_lab_next_to_the_arm_is_not_an_intruder(scenario, clean_scene, monitor):
    """The arm 1.5 to 3 cm above the table: the table points within the safety distance of the arm
    are the lab (no stop); without the static filter (margin 0) the same frames stop."""
    scene = clean_scene
    body = scene.body
    boxes = static_boxes(scenario.lab)
    w = np.linspace(0, 1, 15)[:, None, None]

    def clearance(cand, which):  # capsule surface to box, sampled along each axis (links 1..8), m
        ends, radii, links = body.capsules_at(cand)
        sel = links != 0
        along = (ends[sel, 0] + w * (ends[sel, 1] - ends[sel, 0])).reshape(-1, 3)
        d = np.full(len(along), np.inf)
        for b in which:
            out = np.maximum(np.abs(along - np.array(b.centre_m)) - np.array(b.size_m) / 2, 0.0)
            d = np.minimum(d, np.linalg.norm(out, axis=1))
        return (d.reshape(len(w), -1) - radii[sel]).min()

    table = [b for b in boxes if b.name == "table"]
    others = [b for b in boxes if b.name != "table"]
    q = next((c for c in random_poses(3000, 16) if 0.015 < clearance(c, table) < 0.03 and clearance(c, others) > 0.1),
             None)
    assert q is not None
    frames = scene.frames(3.0, np.random.default_rng(17), q=q)
    pts = np.concatenate([f.points_lab() for f in frames])
    d, _ = body.distances(pts, q)
    lab_near = (d < scenario.monitor.safety_distance_m) & (static_distance(pts, scenario.lab) < 0.01)
    assert lab_near.sum() > 20  # the cameras do see the table right below the arm
    dec = monitor.update(frames, lambda t: q, q, None, 3.0)
    assert not dec.stop, dec.reason
    bare = monitor_for(make_scenario(static_margin_m=0.0))
    assert bare.update(frames, lambda t: q, q, None, 3.0).stop


def test_isolated_noise_points_do_not_stop(clean_scene, monitor):
    """40 single-pixel spikes, each 3 to 4.5 cm from the arm and at least 6 cm from each other:
    all flagged, none confirmed (cluster rule), no stop; with min_cluster_points = 1, stop."""
    scene = clean_scene
    q = home_rad(scene.scenario)
    body = scene.body
    rng = np.random.default_rng(18)
    frames = scene.frames(4.0, rng)
    ends, radii, links = body.capsules_at(q)
    pose, k = frames[0].pose, frames[0].intrinsics
    depth = frames[0].depth_m.copy()
    spikes: list[np.ndarray] = []
    while len(spikes) < 40:
        i = rng.integers(len(links))
        if links[i] == 0:
            continue
        p = ends[i, 0] + rng.random() * (ends[i, 1] - ends[i, 0]) + rng.normal(size=3) * 0.1
        if not 0.03 < body.distances(p[None], q)[0][0] < 0.045:
            continue
        if spikes and np.linalg.norm(np.array(spikes) - p, axis=1).min() < 0.06:
            continue
        pc = np.linalg.inv(pose) @ np.r_[p, 1.0]
        u, v = int(round(k.fx * pc[0] / pc[2] + k.cx)), int(round(k.fy * pc[1] / pc[2] + k.cy))
        if not (0 <= u < k.width and 0 <= v < k.height):
            continue
        depth[v, u] = pc[2]  # the spike: a point on this pixel's ray at depth pc[2]
        spikes.append(pose[:3, :3] @ (np.array([(u - k.cx) / k.fx, (v - k.cy) / k.fy, 1.0]) * pc[2]) + pose[:3, 3])
    spikes_arr = np.array(spikes)
    assert np.all(body.distances(spikes_arr, q)[0] < 0.05)
    noisy = [dataclasses.replace(frames[0], depth_m=depth), frames[1]]
    dec = monitor.update(noisy, lambda t: q, q, None, 4.0)
    assert not dec.stop, dec.reason
    assert dec.counts["flagged"] >= 35 and dec.counts["confirmed"] == 0
    trusting = monitor_for(make_scenario(min_cluster_points=1))
    assert trusting.update(noisy, lambda t: q, q, None, 4.0).stop


# ---------------------------------------------------------------------------------------
# fail closed

@pytest.fixture(scope="module")
def still_frames(scene):
    scene.set_arm(home_rad(scene.scenario))
    return scene.frames(5.0, np.random.default_rng(19))


def test_fresh_frames_of_the_still_arm_pass(still_frames, monitor):
    q = home_rad(Scenario())
    dec = monitor.update(still_frames, lambda t: q, q, None, 5.1)
    assert not dec.stop and dec.reason == ""
    assert isinstance(dec, MonitorDecision) and dec.time_s == 5.1


def test_a_stale_frame_stops(still_frames, monitor):
    q = home_rad(Scenario())
    old = [still_frames[0], dataclasses.replace(still_frames[1], time_s=4.8)]
    dec = monitor.update(old, lambda t: q, q, None, 5.0)
    assert dec.stop and dec.reason.startswith("camera camera1 stale: frame age 0.200 s")
    dec = monitor.update(still_frames, lambda t: q, q, None, 5.0 + 0.151)  # both stalled
    assert dec.stop and "stale" in dec.reason
    assert not monitor.workspace_clear(still_frames, q, 5.2)


@pytest.mark.parametrize("case", ["missing", "none", "empty", "future", "blind", "history"])
def test_the_monitor_fails_closed(still_frames, monitor, case):
    q = home_rad(Scenario())
    frames, history, expect = list(still_frames), (lambda t: q), ""
    if case == "missing":
        frames, expect = frames[:1], "camera missing"
    elif case == "none":
        frames[1], expect = None, "camera 1 missing"
    elif case == "empty":
        frames, expect = [], "camera missing"
    elif case == "future":
        frames[0], expect = dataclasses.replace(frames[0], time_s=5.5), "from the future"
    elif case == "blind":
        frames[0] = dataclasses.replace(frames[0], depth_m=np.zeros_like(frames[0].depth_m))
        expect = "camera camera0 blind"
    elif case == "history":
        history, expect = np.array([[3.0, *q], [4.0, *q]]), "joint state"
    dec = monitor.update(frames, history, q, None, 5.0)
    assert dec.stop and expect in dec.reason, dec.reason


# ---------------------------------------------------------------------------------------
# the look-ahead sampling, and the layering

def test_look_ahead_covers_the_swept_motion(scenario, monitor):
    """Three coarse future samples 0.3 rad apart: the checked configurations are dense enough
    that every configuration of the joint-linear path has each capsule end within
    ``lookahead_step_m`` of the last checked one before it."""
    q0 = home_rad(scenario)
    future = q0 + np.outer([0.1, 0.4, 0.7], [1.0, 0.5, 0.0, 0.3, 0.0, 0.0, 0.0])
    configs, ends = monitor._lookahead_configs(q0, future)
    assert np.allclose(ends, monitor.body.capsules_at(configs)[0])
    assert np.allclose(configs[0], q0)
    knots = np.vstack([q0, future])
    w = np.linspace(0, 1, 400)[:, None]
    dense = np.vstack([a + w * (b - a) for a, b in zip(knots[:-1], knots[1:], strict=True)])
    # the checked configurations lie on the path, in order; map each dense one to the last checked
    # configuration at or before it along the path
    path_pos = np.concatenate([i + w.ravel() for i in range(len(knots) - 1)])
    checked_pos = []
    for c in configs:
        j = np.argmin(np.linalg.norm(dense - c, axis=1))
        assert np.linalg.norm(dense[j] - c) < 2e-3
        checked_pos.append(path_pos[j])
    assert np.all(np.diff(checked_pos) > 0)
    e_dense, e_conf = monitor.body.capsules_at(dense)[0], monitor.body.capsules_at(configs)[0]
    owner = np.searchsorted(np.array(checked_pos) - 1e-9, path_pos, side="right") - 1
    move = np.linalg.norm(e_dense - e_conf[owner], axis=-1).max(axis=(1, 2))
    assert move.max() <= monitor.lookahead_step_m + 2e-4  # 0.2 mm: arc versus chord between samples
    assert move.max() > 0.5 * monitor.lookahead_step_m  # and not much denser than needed


def test_safety_imports_neither_pybullet_nor_the_simulator():
    code = ("import sys, safety.monitor, safety.self_filter\n"
            "bad = [m for m in sys.modules if m.split('.')[0] in ('pybullet', 'pybullet_data', 'sim')]\n"
            "assert not bad, bad\n"
            "assert 'matplotlib.pyplot' not in sys.modules")
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
