"""Depth cameras: the interface helpers, the sim D435 rendered from the pybullet lab (geometry
against known objects and pybullet's own ray casts, sensor model statistics, time stamps,
fault injection), the RealSense backend's error paths, and the factory."""

from __future__ import annotations

import dataclasses
import math
import sys
import types
import warnings

import numpy as np
import pytest

from drivers.config import CamerasConfig, Scenario
from drivers.depth_camera import DepthFrame, Intrinsics, camera_pose_look_at
from drivers.errors import ConfigurationError
from drivers.registry import make_cameras
from drivers.robot_model import home_rad, limits_for
from sim.sim_depth_camera import SimDepthCamera, camera_seed
from sim.lab import Lab
from sim.backends import lab_for
from sim.backends import sim_arm

SCENARIO = Scenario()
HOME = home_rad(SCENARIO)
#: A camera inside the hutch, above the table corner, looking at the arm.
ARM_VIEW = camera_pose_look_at((0.9, -0.95, 0.6), (0.0, -0.45, -0.1))
#: Far outside the hutch, looking along +x at nothing: a place for test targets.
OPEN_SPACE = camera_pose_look_at((10.0, 0.0, 0.0), (11.0, 0.0, 0.0))
RESOLUTIONS = [(212, 120), (424, 240)]


class Clock:
    """A state source: the arm's (time s, q rad) as a test sets them."""

    def __init__(self, t: float = 0.0, q=HOME):
        self.t, self.q = t, np.array(q, dtype=float)

    def __call__(self):
        return self.t, self.q


def cfg(**kw) -> CamerasConfig:
    return dataclasses.replace(CamerasConfig(), **kw)


def cam(lab, pose, size=(212, 120), clock=None, seed=7, **kw) -> SimDepthCamera:
    c = cfg(**kw)
    intr = Intrinsics.from_fov(size[0], size[1], c.hfov_deg, c.vfov_deg)
    return SimDepthCamera("test", lab, intr, pose, c, seed, clock or Clock())


def quat_xyzw(r: np.ndarray) -> tuple[float, float, float, float]:
    """Quaternion (x, y, z, w) of a rotation matrix (for placing boxes along camera axes)."""
    w = math.sqrt(max(0.0, 1.0 + r[0, 0] + r[1, 1] + r[2, 2])) / 2
    x = math.copysign(math.sqrt(max(0.0, 1.0 + r[0, 0] - r[1, 1] - r[2, 2])) / 2, r[2, 1] - r[1, 2])
    y = math.copysign(math.sqrt(max(0.0, 1.0 - r[0, 0] + r[1, 1] - r[2, 2])) / 2, r[0, 2] - r[2, 0])
    z = math.copysign(math.sqrt(max(0.0, 1.0 - r[0, 0] - r[1, 1] + r[2, 2])) / 2, r[1, 0] - r[0, 1])
    return x, y, z, w


def add_facing_box(lab: Lab, name: str, pose: np.ndarray, centre_cam, half_cam) -> None:
    """A box with its axes along the camera's; centre and half sizes in the camera frame, m."""
    centre = pose[:3, :3] @ np.asarray(centre_cam, float) + pose[:3, 3]
    lab.add_box(name, half_cam, centre, quat_xyzw(pose[:3, :3]))


def cast_pixel_rays(lab: Lab, k: Intrinsics, pose: np.ndarray, far: float = 10.0) -> tuple[np.ndarray, np.ndarray]:
    """pybullet ray casts through every pixel centre: (hit body id (-1: none), hit z depth m)."""
    u, v = np.meshgrid(np.arange(k.width), np.arange(k.height))
    d = np.stack([(u - k.cx) / k.fx, (v - k.cy) / k.fy, np.ones(u.shape)], -1).reshape(-1, 3) @ pose[:3, :3].T
    o = np.repeat(pose[None, :3, 3], len(d), axis=0)
    hits = []
    for i in range(0, len(d), 8192):  # pybullet's batch limit
        hits += lab.client.rayTestBatch(o[i:i + 8192].tolist(), (o[i:i + 8192] + far * d[i:i + 8192]).tolist())
    body = np.array([h[0] for h in hits]).reshape(k.height, k.width)
    z = np.array([h[2] * far for h in hits]).reshape(k.height, k.width)  # the ray's z component is 1 per unit
    return body, z


def back_project(depth: np.ndarray, k: Intrinsics, pose: np.ndarray, v: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Lab points (N, 3) of pixels (v, u) from the pinhole model, written out independently."""
    z = depth[v, u].astype(float)
    p = np.column_stack([(u - k.cx) * z / k.fx, (v - k.cy) * z / k.fy, z])
    return p @ pose[:3, :3].T + pose[:3, 3]


@pytest.fixture(scope="module")
def lab():
    """A lab whose obstacles no test changes."""
    with lab_for(SCENARIO, gui=False) as lab:
        yield lab


@pytest.fixture
def fresh_lab():
    with lab_for(SCENARIO, gui=False) as lab:
        yield lab


# ---------------------------------------------------------------------------------------
# interface helpers

def test_intrinsics_from_fov_are_the_d435_depth_fov():
    k = Intrinsics.from_fov(212, 120, 87.0, 58.0)
    assert (k.width, k.height, k.cx, k.cy) == (212, 120, 105.5, 59.5)
    assert k.fx == pytest.approx(106 / math.tan(math.radians(43.5)))
    assert k.fy == pytest.approx(60 / math.tan(math.radians(29.0)))
    assert (k.hfov_deg, k.vfov_deg) == (pytest.approx(87.0), pytest.approx(58.0))
    np.testing.assert_allclose(k.matrix, [[k.fx, 0, k.cx], [0, k.fy, k.cy], [0, 0, 1]])


def test_look_at_pose_is_opencv_axes():
    pos, target = np.array([0.9, -1.1, 0.7]), np.array([0.0, -0.45, 0.0])
    t = camera_pose_look_at(pos, target)
    r = t[:3, :3]
    np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0)
    np.testing.assert_allclose(t[:3, 3], pos)
    np.testing.assert_allclose(r[:, 2], (target - pos) / np.linalg.norm(target - pos))  # z: forward
    assert abs(r[2, 0]) < 1e-12  # x (image right) is horizontal
    assert r[2, 1] < 0  # y (image down) points down in the lab
    # the target projects to the optical axis
    p = np.linalg.inv(t) @ np.append(target, 1.0)
    np.testing.assert_allclose(p[:2], 0.0, atol=1e-12)
    # looking along +x with z up: right is -y, down is -z
    np.testing.assert_allclose(camera_pose_look_at((0, 0, 0), (1, 0, 0))[:3, :3], [[0, 0, 1], [-1, 0, 0], [0, -1, 0]],
                               atol=1e-12)
    # straight down: lab x at the top of the image
    down = camera_pose_look_at((0, 0, 2), (0, 0, 0))
    np.testing.assert_allclose(down[:3, 2], (0, 0, -1))
    np.testing.assert_allclose(down[:3, 1], (-1, 0, 0), atol=1e-12)
    with pytest.raises(ValueError, match="own position"):
        camera_pose_look_at((1, 2, 3), (1, 2, 3))


# ---------------------------------------------------------------------------------------
# the sim camera: geometry

@pytest.mark.parametrize("size", RESOLUTIONS)
def test_frame_has_configured_size_and_valid_depth_in_range(lab, size):
    clock = Clock(t=1.25)
    c = cam(lab, ARM_VIEW, size, clock)
    f = c.read()
    assert isinstance(f, DepthFrame)
    assert f.camera == "test" and f.index == 0 and f.time_s == 1.25
    assert f.depth_m.shape == (size[1], size[0]) and f.depth_m.dtype == np.float32
    assert (f.intrinsics.width, f.intrinsics.height) == size
    np.testing.assert_array_equal(f.pose, ARM_VIEW)
    valid = f.depth_m[f.depth_m > 0]
    assert valid.size > 0.7 * f.depth_m.size  # the hutch is closed: almost every pixel sees something
    assert valid.min() >= c.cfg.min_range_m and valid.max() <= c.cfg.max_range_m
    assert not f.depth_m.flags.writeable and not f.pose.flags.writeable


@pytest.mark.parametrize("size", RESOLUTIONS)
def test_back_projected_box_pixels_lie_on_its_front_face(fresh_lab, size):
    """A box 0.6 m in front of a tilted camera, its front face square to the optical axis and
    rolled 20 deg about it (so its edges cross the pixel grid at every sub-pixel phase):
    pixels whose centres fall inside the image of the face see it, back-projected within
    1 cm (+ noise) of the face; pixels just outside do not, so the footprint matches the
    reported intrinsics to a quarter pixel."""
    pose = camera_pose_look_at((-1.3, -0.9, 0.4), (-1.0, 0.0, 0.1))
    c = cam(fresh_lab, pose, size)  # default noise and dropout
    k = c.intrinsics
    before = c.render_z()
    z_face, half = 0.6, np.array([0.15, 0.10, 0.05])
    centre = np.array([0.04, -0.03, z_face])  # face centre, camera frame, off the optical axis
    roll = math.radians(20.0)
    r_cam_box = np.array([[math.cos(roll), -math.sin(roll), 0.0], [math.sin(roll), math.cos(roll), 0.0], [0, 0, 1]])
    r_lab_box = pose[:3, :3] @ r_cam_box
    box_centre = pose[:3, :3] @ (centre + r_cam_box @ [0.0, 0.0, half[2]]) + pose[:3, 3]
    fresh_lab.add_box("target", half, box_centre, quat_xyzw(r_lab_box))
    f = c.read()

    # where each pixel centre's ray meets the face plane, in face coordinates (m)
    u, v = np.meshgrid(np.arange(k.width), np.arange(k.height))
    on_plane = np.stack([(u - k.cx) / k.fx * z_face, (v - k.cy) / k.fy * z_face, np.full(u.shape, z_face)], -1)
    face_xy = ((on_plane - centre) @ r_cam_box)[..., :2]
    # signed distance to the face's border (m; > 0 inside); d m on the face plane are at
    # least d / m_per_px pixels in the image
    inner_m = np.min(half[:2] - np.abs(face_xy), axis=-1)
    m_per_px = z_face / min(k.fx, k.fy)
    margin = 0.25  # px
    inside = inner_m > margin * m_per_px
    outside = (inner_m < -margin * m_per_px) & (inner_m > -4 * m_per_px)  # a band about 4 px wide
    assert inside.sum() > 0.05 * inside.size and outside.sum() > 100
    assert np.all(before[inside | outside] > z_face + 0.1)  # the background around it is well behind

    sigma = c.cfg.noise_per_m2 * z_face ** 2
    tol = 0.01 + 4 * sigma
    seen = inside & (f.depth_m > 0)
    assert seen.sum() >= (1 - c.cfg.dropout - 0.02) * inside.sum()  # only dropouts are missing
    vv, uu = np.nonzero(seen)
    pts = back_project(f.depth_m, k, pose, vv, uu)
    local = (pts - (pose[:3, :3] @ centre + pose[:3, 3])) @ r_lab_box  # face frame: origin at its centre
    assert np.abs(local[:, 2]).max() < tol  # on the plane of the front face
    assert np.all(np.abs(local[:, :2]) <= half[:2] + 0.002)  # and within its edges
    np.testing.assert_allclose(f.points_lab()[np.flatnonzero(seen[f.depth_m > 0])], pts, atol=1e-9)
    # just outside the face the camera sees the background, not the face
    assert not np.any(np.abs(f.depth_m[outside] - z_face) < 0.01)


def test_rendered_depth_agrees_with_pybullet_ray_casts(lab):
    """Independent check of projection, orientation and depth conversion on the whole lab:
    the depth of every pixel equals the hit distance of a pybullet ray through the pixel
    centre (exact for the static boxes; the arm's visual meshes differ from its collision
    shapes, which the rays hit, so arm pixels and their edges are excluded)."""
    pose = camera_pose_look_at((-1.0, -0.9, 0.7), (0.3, -0.2, -0.4))
    c = cam(lab, pose, (212, 120))
    k = c.intrinsics
    z = c.render_z()
    body, z_ray = cast_pixel_rays(lab, k, pose)
    arm = body == lab.arm_id
    near_arm = arm.copy()
    for du, dv in ((1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (-1, -1), (1, -1), (-1, 1)):
        near_arm |= np.roll(np.roll(arm, du, axis=1), dv, axis=0)
    static = (body >= 0) & ~near_arm
    assert static.sum() > 0.7 * static.size
    err = np.abs(z[static] - z_ray[static])
    assert np.median(err) < 1e-4
    # silhouette edges between boxes at different depths can flip by the rasteriser's rule
    assert np.mean(err < 1e-3) > 0.97


def test_arm_moved_by_state_source_shows_up_where_it_moves(fresh_lab):
    clock = Clock(t=0.0, q=HOME)
    c = cam(fresh_lab, ARM_VIEW, (212, 120), clock, noise_per_m2=0.0, dropout=0.0)
    f1 = c.read()
    q2 = HOME + np.radians([35.0, 20.0, 0.0, 25.0, 0.0, -20.0, 0.0])
    clock.t, clock.q = 0.1, q2
    f2 = c.read()
    assert (f1.time_s, f2.time_s, f2.index) == (0.0, 0.1, 1)
    np.testing.assert_allclose(fresh_lab.joint_positions(), q2, atol=1e-9)  # read() set the lab arm

    k = c.intrinsics
    z1, z2 = f1.depth_m.astype(float), f2.depth_m.astype(float)
    changed = np.abs(z2 - z1) > 0.02
    assert changed.sum() > 200

    # which pixels see the arm (pybullet rays against its collision shapes) at q1 and q2
    def arm_mask(q):
        fresh_lab.set_joint_positions(q)
        return cast_pixel_rays(fresh_lab, k, ARM_VIEW)[0] == fresh_lab.arm_id

    arm1, arm2 = arm_mask(HOME), arm_mask(q2)
    closer, farther = changed & (z2 < z1), changed & (z2 > z1)
    assert closer.sum() > 50 and farther.sum() > 50
    assert np.mean(arm2[closer]) > 0.9  # what came closer is the arm in its new place
    assert np.mean(arm1[farther]) > 0.9  # what went away is where the arm was
    # away from the arm nothing changes
    assert np.all(~changed[~(arm1 | arm2)] | _dilate(arm1 | arm2)[~(arm1 | arm2)])


def _dilate(m: np.ndarray, r: int = 2) -> np.ndarray:
    out = m.copy()
    for du in range(-r, r + 1):
        for dv in range(-r, r + 1):
            out |= np.roll(np.roll(m, du, axis=1), dv, axis=0)
    return out


# ---------------------------------------------------------------------------------------
# the sim camera: sensor model

@pytest.mark.parametrize("z", [1.0, 2.0, 3.0])
def test_noise_std_at_a_flat_wall_is_noise_per_m2_times_z_squared(fresh_lab, z):
    add_facing_box(fresh_lab, "wall", OPEN_SPACE, (0.0, 0.0, z + 0.01), (3 * z, 3 * z, 0.01))
    c = cam(fresh_lab, OPEN_SPACE, (212, 120))
    f = c.read()
    d = f.depth_m[f.depth_m > 0].astype(float)
    expected = c.cfg.noise_per_m2 * z * z
    assert np.std(d - z) == pytest.approx(expected, rel=0.2)
    assert abs(np.mean(d) - z) < 0.1 * expected  # unbiased
    drop = 1.0 - d.size / f.depth_m.size
    n = f.depth_m.size
    assert abs(drop - c.cfg.dropout) < 4 * math.sqrt(c.cfg.dropout * (1 - c.cfg.dropout) / n)


def test_noise_is_reproducible_from_the_seed(fresh_lab):
    clock = Clock()
    a = cam(fresh_lab, ARM_VIEW, clock=clock, seed=camera_seed(3, 0))
    b = cam(fresh_lab, ARM_VIEW, clock=clock, seed=camera_seed(3, 0))
    other = cam(fresh_lab, ARM_VIEW, clock=clock, seed=camera_seed(3, 1))
    frames = []
    for t in (0.0, 0.05, 0.1):
        clock.t = t
        frames.append((a.read().depth_m, b.read().depth_m, other.read().depth_m))
    for fa, fb, fo in frames:
        np.testing.assert_array_equal(fa, fb)
        assert np.mean(fa != fo) > 0.5
    assert np.mean(frames[0][0] != frames[1][0]) > 0.5  # new noise every frame
    assert camera_seed(3, 0) == camera_seed(3, 0) != camera_seed(4, 0)


def test_min_and_max_range_give_zeros(fresh_lab):
    add_facing_box(fresh_lab, "near", OPEN_SPACE, (-0.08, 0.0, 0.2 + 0.005), (0.03, 0.03, 0.005))  # 0.2 m
    add_facing_box(fresh_lab, "ok", OPEN_SPACE, (0.12, 0.0, 0.3 + 0.005), (0.03, 0.03, 0.005))  # 0.3 m
    add_facing_box(fresh_lab, "back", OPEN_SPACE, (0.0, 3.9, 3.9 + 0.01), (20.0, 2.0, 0.01))  # lower half, 3.9 m
    add_facing_box(fresh_lab, "far", OPEN_SPACE, (0.0, -4.5, 4.5 + 0.01), (20.0, 4.0, 0.01))  # upper half, 4.5 m
    c = cam(fresh_lab, OPEN_SPACE, (212, 120), noise_per_m2=0.0, dropout=0.0)
    k = c.intrinsics
    f = c.read()
    truth = c.render_z()
    assert (c.cfg.min_range_m, c.cfg.max_range_m) == (0.28, 4.0)

    def px(x, y, zc):
        return int(round(k.fy * y / zc + k.cy)), int(round(k.fx * x / zc + k.cx))

    assert truth[px(-0.08, 0.0, 0.2)] == pytest.approx(0.2, abs=1e-4) and f.depth_m[px(-0.08, 0.0, 0.2)] == 0
    assert f.depth_m[px(0.12, 0.0, 0.3)] == pytest.approx(0.3, abs=1e-4)
    assert f.depth_m[k.height - 5, 5] == pytest.approx(3.9, abs=1e-3)
    assert truth[5, 5] == pytest.approx(4.5, abs=1e-3) and f.depth_m[5, 5] == 0
    # every pixel is valid exactly when its true depth is in range
    np.testing.assert_array_equal(f.depth_m > 0, (truth >= 0.28) & (truth <= 4.0))


# ---------------------------------------------------------------------------------------
# the sim camera: time

def test_frames_come_at_the_frame_rate_of_the_arm_clock(lab):
    clock = Clock(t=10.0)
    c = cam(lab, ARM_VIEW, clock=clock, fps=30.0)
    f0 = c.read()
    clock.t = 10.02  # within the same 1/30 s frame period
    assert c.read() is f0
    clock.t = 10.0 + 1 / 30 + 1e-3
    f1 = c.read()
    assert (f1.index, f1.time_s) == (1, clock.t)
    assert len(c.render_times_s) == 2


def test_freeze_keeps_returning_the_last_frame(lab):
    clock = Clock(t=0.0)
    c = cam(lab, ARM_VIEW, clock=clock)
    c.read()
    clock.t = 0.1
    f = c.read()
    c.freeze()
    for t in (0.2, 0.5, 3.0):
        clock.t = t
        g = c.read()
        assert (g.time_s, g.index) == (0.1, 1) and g is f
    c.unfreeze()
    g = c.read()
    assert (g.time_s, g.index) == (3.0, 2)
    c.close()
    with pytest.raises(RuntimeError, match="closed"):
        c.read()


# ---------------------------------------------------------------------------------------
# the RealSense backend without a camera

def _fake_pyrealsense2(serials):
    """A stand-in for the third-party SDK module with ``serials`` connected (no streams)."""
    rs = types.ModuleType("pyrealsense2")
    rs.camera_info = types.SimpleNamespace(serial_number="serial_number")

    class Device:
        def __init__(self, serial):
            self.serial = serial

        def get_info(self, what):
            assert what == "serial_number"
            return self.serial

    class Context:
        def query_devices(self):
            return [Device(s) for s in serials]

    rs.context = Context
    return rs


def test_realsense_without_the_package_says_how_to_install_it(monkeypatch):
    from drivers.realsense_camera import RealSenseCamera
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)  # makes `import pyrealsense2` fail
    with pytest.raises(ConfigurationError, match="pip install pyrealsense2"):
        RealSenseCamera("camera0", None, np.eye(4), CamerasConfig())
    scen = dataclasses.replace(SCENARIO, cameras=cfg(backend="realsense"))
    with pytest.raises(ConfigurationError, match="pip install pyrealsense2"):
        make_cameras(scen)


def test_realsense_without_a_device_names_the_serial(monkeypatch):
    from drivers.realsense_camera import RealSenseCamera
    monkeypatch.setitem(sys.modules, "pyrealsense2", _fake_pyrealsense2([]))
    with pytest.raises(ConfigurationError, match=r"no RealSense device found \(wanted serial '123456789012'"):
        RealSenseCamera("camera0", "123456789012", np.eye(4), CamerasConfig())
    with pytest.raises(ConfigurationError, match="0 RealSense device"):
        make_cameras(dataclasses.replace(SCENARIO, cameras=cfg(backend="realsense")))


def test_realsense_unknown_serial_lists_the_serials_found(monkeypatch):
    from drivers.realsense_camera import RealSenseCamera
    monkeypatch.setitem(sys.modules, "pyrealsense2", _fake_pyrealsense2(["111", "222"]))
    with pytest.raises(ConfigurationError, match=r"serial '999' not found; serials found: 111, 222"):
        RealSenseCamera("camera1", "999", np.eye(4), CamerasConfig())


def test_realsense_sdk_if_installed_reports_an_absent_serial():
    """With the real SDK (skipped where it is not installed) and no such device."""
    pytest.importorskip("pyrealsense2")
    from drivers.realsense_camera import RealSenseCamera
    with pytest.raises(ConfigurationError, match="'000000000000'"):
        RealSenseCamera("camera0", "000000000000", np.eye(4), CamerasConfig())


# ---------------------------------------------------------------------------------------
# the factory

def test_make_cameras_none_and_unknown_backends():
    assert make_cameras(SCENARIO) == []  # the default backend is none
    bad = dataclasses.replace(SCENARIO, cameras=cfg(backend="kinect"))
    with pytest.raises(ConfigurationError, match="unknown depth camera backend"):
        make_cameras(bad)
    with pytest.raises(ConfigurationError, match="pass the SimArmDriver"):
        make_cameras(dataclasses.replace(SCENARIO, cameras=cfg(backend="sim")))


def test_make_cameras_builds_two_sim_cameras_from_the_default_positions():
    scen = dataclasses.replace(SCENARIO, cameras=cfg(backend="sim"))
    arm = sim_arm(scen)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the defaults may sit outside the hutch (tested below)
            cams = make_cameras(scen, arm)
        assert [c.name for c in cams] == ["camera0", "camera1"]
        c0 = scen.cameras
        for c, pos, at in zip(cams, c0.positions_m, c0.look_at_m, strict=False):
            assert isinstance(c, SimDepthCamera) and c.lab is arm.lab
            np.testing.assert_allclose(c.pose[:3, 3], pos)
            axis = np.subtract(at, pos) / np.linalg.norm(np.subtract(at, pos))
            np.testing.assert_allclose(c.pose[:3, 2], axis, atol=1e-12)
            assert c.intrinsics == Intrinsics.from_fov(c0.width_px, c0.height_px, c0.hfov_deg, c0.vfov_deg)
            f = c.read()
            assert f.depth_m.shape == (c0.height_px, c0.width_px)
            assert f.time_s == arm.box.time_s
        assert cams[0].seed != cams[1].seed
        assert cams[0].seed == camera_seed(scen.seed, 0)
    finally:
        arm.close()


def test_make_cameras_warns_about_a_sim_camera_outside_the_hutch():
    scen = dataclasses.replace(SCENARIO, cameras=cfg(backend="sim", positions_m=((0.9, -0.95, 0.6), (0.9, -1.1, 0.6)),
                                                     look_at_m=((0.0, -0.45, 0.0), (0.0, -0.45, 0.0))))
    arm = sim_arm(scen)
    try:
        with pytest.warns(UserWarning, match=r"cameras.positions_m\[1\] .* outside the hutch") as rec:
            make_cameras(scen, arm)
        assert len(rec) == 1
    finally:
        arm.close()


def test_sim_cameras_render_the_cycle_a_stop_condition_sees():
    """During a motion, a camera read from the stop condition renders the arm at that very
    cycle (the driver's live_state) and stamps the frame with its time, at the frame rate."""
    from hil.planning.timing import time_path
    scen = dataclasses.replace(SCENARIO, cameras=cfg(backend="sim", positions_m=((0.9, -0.95, 0.6),),
                                                     look_at_m=((0.0, -0.45, 0.0),)))
    arm = sim_arm(scen)
    try:
        (c,) = make_cameras(scen, arm)
        c.read()
        q1 = HOME + np.radians([20.0, 10.0, 0.0, 10.0, 0.0, 0.0, 0.0])
        traj = time_path(np.vstack([HOME, q1]), limits_for(scen.robot.model), 1.0)
        seen = []

        def stop(st):
            f = c.read()
            if f.time_s == st.time_s:  # a new frame was taken at this cycle
                np.testing.assert_allclose(arm.lab.joint_positions(), st.q, atol=1e-12)
            seen.append((st.time_s, f.time_s, f.index))
            return None

        res = arm.execute(traj, stop)
        assert res.completed
        times = np.array(seen)
        fresh = np.flatnonzero(np.diff(times[:, 2]) > 0) + 1
        np.testing.assert_array_equal(times[fresh, 1], times[fresh, 0])  # stamped with the cycle's time
        assert np.all(times[:, 0] - times[:, 1] < 1 / scen.cameras.fps + 1e-9)  # never older than a frame
        duration = times[-1, 0] - times[0, 0]
        assert abs(len(fresh) - duration * scen.cameras.fps) <= 2
    finally:
        arm.close()
