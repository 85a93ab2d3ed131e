"""hil.imaging.geometry_export: object-frame view geometry for our pixels, ASTRA cone_vec and RTK.

Each exporter is checked against ``ConeBeamGeometry.project_points`` of the lab-mapped points,
through an independent re-implementation of the toolbox's documented convention here. The
last tests run the real itk-rtk (a project dependency).
"""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path
from xml.etree import ElementTree

import numpy as np
import pytest

from drivers.config import load_scenario
from hil.imaging import geometry_export as ge
from sim.xray import ConeBeamGeometry

ROOT = Path(__file__).resolve().parent.parent


# ---------------------------------------------------------------------------------------
# geometries, poses and points

@pytest.fixture(scope="module")
def lab_geometry() -> ConeBeamGeometry:
    return ConeBeamGeometry.from_lab(load_scenario(ROOT / "configs" / "default.toml").lab, 4)


def _axis_angle(axis, angle: float) -> np.ndarray:
    """Rotation (3, 3) by angle (rad) about axis (Rodrigues)."""
    a = np.asarray(axis, dtype=float)
    a = a / np.linalg.norm(a)
    k = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + math.sin(angle) * k + (1.0 - math.cos(angle)) * (k @ k)


def skewed_geometry() -> ConeBeamGeometry:
    """Not the lab's: odd x even pixels, unequal pitches, a detector tilted about z and y and
    shifted off the central ray, a source off the axis. u and v stay orthogonal."""
    tilt = _axis_angle((0, 0, 1), 0.15) @ _axis_angle((0, 1, 0), -0.1)
    return ConeBeamGeometry(source_m=(-0.52, 0.004, -0.003), detector_centre_m=(0.41, 0.012, -0.007),
                            u_m=tilt @ (0.0, -0.0005, 0.0), v_m=tilt @ (0.0, 0.0, -0.0007),
                            cols=301, rows=200)


def _pose(rot: np.ndarray, t_m) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = rot
    m[:3, 3] = t_m
    return m


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """Uniformly random rotation (3, 3) from a normalised Gaussian quaternion."""
    w, x, y, z = rng.normal(size=4) / 1.0
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def spherical_pose(direction, roll: float, t_m) -> np.ndarray:
    """lab_from_obj of a spherical trajectory's view: the beam (+x lab) along ``direction`` in
    the object frame, rolled by ``roll`` (rad) about the beam, object origin at t_m."""
    d = np.asarray(direction, dtype=float)
    d = d / np.linalg.norm(d)
    helper = np.array([0.0, 0.0, 1.0]) if abs(d[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    e1 = np.cross(helper, d)
    e1 /= np.linalg.norm(e1)
    basis = np.stack([d, e1, np.cross(d, e1)])  # maps d -> e_x, det +1
    return _pose(_axis_angle((1, 0, 0), roll) @ basis, t_m)


def random_poses(seed: int, count: int) -> list[np.ndarray]:
    """Random rigid poses (object origin within 40 mm of the isocentre) and spherical-like
    views on a Fibonacci sphere with random rolls, plus the identity."""
    rng = np.random.default_rng(seed)
    poses = [np.eye(4)]
    for _ in range(count // 2):
        poses.append(_pose(random_rotation(rng), rng.uniform(-0.04, 0.04, 3)))
    k = count - len(poses)
    for i in range(k):
        z = 1.0 - 2.0 * (i + 0.5) / k
        phi = i * math.pi * (3.0 - math.sqrt(5.0))
        rxy = math.sqrt(1.0 - z * z)
        poses.append(spherical_pose((rxy * math.cos(phi), rxy * math.sin(phi), z),
                                    rng.uniform(-math.pi, math.pi), rng.uniform(-0.01, 0.01, 3)))
    return poses


def gimbal_poses() -> list[np.ndarray]:
    """Views whose source lies on the object's +y or -y axis (RTK's Euler-angle gimbal lock),
    exactly and nearly."""
    out = []
    for sign in (1.0, -1.0):
        for eps in (0.0, 1e-9, 1e-5):
            d = np.array([eps, -sign, 0.5 * eps])  # source on +sign*y: beam along -sign*y
            out.append(spherical_pose(d, 0.7 * sign, (0.002, -0.001, 0.003)))
    return out


def object_points(rng: np.random.Generator, count: int = 200, half_mm: float = 40.0) -> np.ndarray:
    return rng.uniform(-half_mm, half_mm, size=(count, 3))


def reference_pixels(geometry, lab_from_obj, points_mm) -> np.ndarray:
    """What the simulator's own projector says: object mm -> lab m -> (col, row)."""
    p_lab = (np.hstack([points_mm / 1000.0, np.ones((len(points_mm), 1))]) @ lab_from_obj.T)[:, :3]
    return geometry.project_points(p_lab)


def all_cases(lab_geometry):
    cases = [(lab_geometry, m) for m in random_poses(7, 30) + gimbal_poses()]
    cases += [(skewed_geometry(), m) for m in random_poses(8, 20) + gimbal_poses()]
    return cases


# ---------------------------------------------------------------------------------------
# object-frame vectors and the projection matrix

def test_view_vectors_are_the_lab_geometry_in_object_millimetres(lab_geometry):
    vv = ge.view_vectors(lab_geometry, np.eye(4))
    assert np.allclose(vv["source_mm"], (-1360.0, 0, 0)) and np.allclose(vv["detector_centre_mm"], (790.0, 0, 0))
    assert np.allclose(vv["u_mm"], (0, -0.6, 0)) and np.allclose(vv["v_mm"], (0, 0, -0.6))
    m = random_poses(1, 4)[1]
    vv = ge.view_vectors(lab_geometry, m)
    back = lambda p_mm: m[:3, :3] @ (p_mm / 1000.0) + m[:3, 3]  # noqa: E731
    assert np.allclose(back(vv["source_mm"]), lab_geometry.source_m, atol=1e-12)
    assert np.allclose(back(vv["detector_centre_mm"]), lab_geometry.detector_centre_m, atol=1e-12)
    assert np.allclose(m[:3, :3] @ vv["u_mm"] / 1000.0, lab_geometry.u_m, atol=1e-15)
    assert np.allclose(m[:3, :3] @ vv["v_mm"] / 1000.0, lab_geometry.v_m, atol=1e-15)


def test_non_rigid_poses_are_refused(lab_geometry):
    with pytest.raises(ValueError):
        ge.view_vectors(lab_geometry, np.eye(3))
    with pytest.raises(ValueError):
        ge.view_vectors(lab_geometry, np.diag([1.0, 1.0, -1.0, 1.0]))  # a reflection
    with pytest.raises(ValueError):
        ge.view_vectors(lab_geometry, np.diag([1.1, 1.0, 1.0, 1.0]))
    bad = np.eye(4)
    bad[3, 0] = 0.1
    with pytest.raises(ValueError):
        ge.view_vectors(lab_geometry, bad)


def test_projection_matrix_matches_project_points(lab_geometry):
    rng = np.random.default_rng(11)
    worst = 0.0
    for geometry, m in all_cases(lab_geometry):
        pts = object_points(rng)
        p = ge.projection_matrix(geometry, m)
        worst = max(worst, float(np.max(np.abs(ge.project(p, pts) - reference_pixels(geometry, m, pts)))))
        # normalisation: unit third row, w = distance from the source along the principal ray
        assert np.linalg.norm(p[2, :3]) == pytest.approx(1.0, abs=1e-14)
        vv = ge.view_vectors(geometry, m)
        n = np.cross(vv["u_mm"], vv["v_mm"])
        n /= np.linalg.norm(n)
        w = np.hstack([pts, np.ones((len(pts), 1))]) @ p[2]
        assert np.allclose(w, (pts - vv["source_mm"]) @ n, atol=1e-9)
        assert np.all(w > 0)
    assert worst < 1e-9, worst


def test_projection_matrix_of_the_static_lab(lab_geometry):
    p = ge.projection_matrix(lab_geometry, np.eye(4))
    # the isocentre projects onto the principal point, 1360 mm in front of the source
    h = p @ (0.0, 0.0, 0.0, 1.0)
    assert h[2] == pytest.approx(1360.0)
    assert np.allclose(h[:2] / h[2], (359.5, 359.5))
    # +y (mm) goes to smaller columns, +z to smaller rows, magnified 2150/1360 over 0.6 mm
    c, r = ge.project(p, [(0.0, 6.0, -3.0)])[0]
    assert c == pytest.approx(359.5 - 6.0 * 2150 / 1360 / 0.6)
    assert r == pytest.approx(359.5 + 3.0 * 2150 / 1360 / 0.6)


# ---------------------------------------------------------------------------------------
# ASTRA

def astra_pixels(vec: np.ndarray, rows: int, cols: int, points_mm: np.ndarray) -> np.ndarray:
    """ASTRA's cone_vec convention, implemented here: the ray from src through the point meets
    the plane d + a u + b v; ASTRA's detector corner is d - cols/2 u - rows/2 v and pixel
    (row i, col j) spans [j, j+1] x [i, i+1] from it, so its centre is at a = j - (cols-1)/2."""
    src, d, u, v = vec[0:3], vec[3:6], vec[6:9], vec[9:12]
    out = []
    for x in points_mm:
        # src + t (x - src) = d + a u + b v
        t, a, b = np.linalg.solve(np.stack([x - src, -u, -v], axis=1), d - src)
        out.append((a + cols / 2.0 - 0.5, b + rows / 2.0 - 0.5))
    return np.array(out)


def test_astra_vectors_reproduce_the_pixels(lab_geometry):
    rng = np.random.default_rng(12)
    worst = 0.0
    for geometry, m in all_cases(lab_geometry):
        pts = object_points(rng, 50)
        vec = ge.astra_cone_vec(geometry, m)
        assert vec.shape == (12,)
        got = astra_pixels(vec, geometry.rows, geometry.cols, pts)
        worst = max(worst, float(np.max(np.abs(got - reference_pixels(geometry, m, pts)))))
    assert worst < 1e-9, worst
    stack = ge.astra_cone_vecs([(lab_geometry, m) for m in random_poses(3, 5)])
    assert stack.shape == (5, 12)
    assert np.array_equal(stack[2], ge.astra_cone_vec(lab_geometry, random_poses(3, 5)[2]))


def test_astra_detector_centre_is_between_the_middle_pixels(lab_geometry):
    vec = ge.astra_cone_vec(lab_geometry, np.eye(4))
    # 720 columns: the centre is midway between columns 359 and 360 (ASTRA's d)
    centres = lab_geometry.pixel_centres()
    mid = 0.5 * (centres[359, 359] + centres[360, 360]) * 1000.0
    assert np.allclose(vec[3:6], mid)
    assert np.allclose(vec[6:9], 1000.0 * (centres[0, 1] - centres[0, 0]))  # u: (0,0) -> (0,1)
    assert np.allclose(vec[9:12], 1000.0 * (centres[1, 0] - centres[0, 0]))  # v: (0,0) -> (1,0)


def test_astra_volume_geometry_arguments():
    args = ge.astra_vol_geom_args(n_x=100, n_y=80, n_z=60, voxel_mm=0.25)
    assert args == (80, 100, 60, -12.5, 12.5, -10.0, 10.0, -7.5, 7.5)


# ---------------------------------------------------------------------------------------
# RTK

def _rx(a):
    return np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])


def _ry(a):
    return np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])


def _rz(a):
    return np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])


def rtk_documented_uv(params: dict, points_mm: np.ndarray) -> np.ndarray:
    """RTK's documented geometry (docs/Geometry.md), written out here as a ray construction
    rather than its matrix product: rotate the object by Rz(-in) Rx(-out) Ry(-gantry); the
    source is at (sx, sy, SID) and the detector is the plane z = SID - SDD; (u, v) of a point
    of that plane are its (x, y) minus the projection offsets."""
    deg = math.radians
    rot = (_rz(-deg(params["InPlaneAngle"])) @ _rx(-deg(params["OutOfPlaneAngle"]))
           @ _ry(-deg(params["GantryAngle"])))
    sid, sdd = params["SourceToIsocenterDistance"], params["SourceToDetectorDistance"]
    src = np.array([params["SourceOffsetX"], params["SourceOffsetY"], sid])
    q = points_mm @ rot.T
    t = sdd / (src[2] - q[:, 2])  # fraction of the way from the source to the detector plane
    hit = src[None, :2] + t[:, None] * (q[:, :2] - src[None, :2])
    return hit - np.array([params["ProjectionOffsetX"], params["ProjectionOffsetY"]])


def rtk_documented_matrix(params: dict) -> np.ndarray:
    """The matrix M_P of RTK's docs/Geometry.md ("Final Matrix"), term by term."""
    deg = math.radians
    m_r = np.eye(4)
    m_r[:3, :3] = (_rz(-deg(params["InPlaneAngle"])) @ _rx(-deg(params["OutOfPlaneAngle"]))
                   @ _ry(-deg(params["GantryAngle"])))
    sx, sy = params["SourceOffsetX"], params["SourceOffsetY"]
    px, py = params["ProjectionOffsetX"], params["ProjectionOffsetY"]
    sid, sdd = params["SourceToIsocenterDistance"], params["SourceToDetectorDistance"]
    a = np.array([[1, 0, sx - px], [0, 1, sy - py], [0, 0, 1]], dtype=float)
    b = np.array([[-sdd, 0, 0, 0], [0, -sdd, 0, 0], [0, 0, 1, -sid]], dtype=float)
    c = np.array([[1, 0, 0, -sx], [0, 1, 0, -sy], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=float)
    return a @ b @ c @ m_r


def pixels_from_rtk_uv(geometry, uv: np.ndarray) -> np.ndarray:
    """Our (col, row) of RTK (u, v) mm through the documented projection-image layout
    (origin, spacing, identity direction, flipped rows), written out independently."""
    info = ge.rtk_projection_image_info(geometry)
    assert info["flip_rows"] and np.array_equal(info["direction"], np.eye(3))
    i = (uv[:, 0] - info["origin_mm"][0]) / info["spacing_mm"][0]
    j = (uv[:, 1] - info["origin_mm"][1]) / info["spacing_mm"][1]
    return np.stack([i, geometry.rows - 1 - j], axis=1)


def test_rtk_parameters_of_the_static_lab(lab_geometry):
    p = ge.rtk_parameters(lab_geometry, np.eye(4))
    assert set(p) == set(ge.RTK_PARAMETER_NAMES)
    assert p["SourceToIsocenterDistance"] == pytest.approx(1360.0)
    assert p["SourceToDetectorDistance"] == pytest.approx(2150.0)
    for name in ("SourceOffsetX", "SourceOffsetY", "ProjectionOffsetX", "ProjectionOffsetY"):
        assert p[name] == pytest.approx(0.0, abs=1e-12)
    # RTK's frame: x' = -y lab (columns), y' = +z lab (up), z' = -x lab (towards the source)
    assert p["GantryAngle"] == pytest.approx(270.0)
    assert p["OutOfPlaneAngle"] == pytest.approx(0.0, abs=1e-12)
    assert p["InPlaneAngle"] == pytest.approx(270.0)
    info = ge.rtk_projection_image_info(lab_geometry)
    assert info["size"] == (720, 720)
    assert np.allclose(info["spacing_mm"], (0.6, 0.6, 1.0))
    assert np.allclose(info["origin_mm"], (-359.5 * 0.6, -359.5 * 0.6, 0.0))


def test_rtk_parameters_reproduce_the_pixels(lab_geometry):
    rng = np.random.default_rng(13)
    worst_ray = worst_matrix = 0.0
    for geometry, m in all_cases(lab_geometry):
        pts = object_points(rng)
        params = ge.rtk_parameters(geometry, m)
        for name in ("GantryAngle", "OutOfPlaneAngle", "InPlaneAngle"):
            assert 0.0 <= params[name] < 360.0
        assert params["SourceToDetectorDistance"] > 0 and params["SourceToIsocenterDistance"] > 0
        ref = reference_pixels(geometry, m, pts)
        got = pixels_from_rtk_uv(geometry, rtk_documented_uv(params, pts))
        worst_ray = max(worst_ray, float(np.max(np.abs(got - ref))))
        h = np.hstack([pts, np.ones((len(pts), 1))]) @ rtk_documented_matrix(params).T
        got = pixels_from_rtk_uv(geometry, h[:, :2] / h[:, 2:3])
        worst_matrix = max(worst_matrix, float(np.max(np.abs(got - ref))))
        # the module's own RTK matrix is the documented one
        assert np.allclose(ge.rtk_matrix(params), rtk_documented_matrix(params), rtol=1e-13, atol=1e-9)
    assert worst_ray < 1e-9, worst_ray
    assert worst_matrix < 1e-9, worst_matrix


def test_rtk_gimbal_lock_views(lab_geometry):
    for m in gimbal_poses()[:3]:  # source on +y: OutOfPlaneAngle -90 (270)
        p = ge.rtk_parameters(lab_geometry, m)
        assert p["OutOfPlaneAngle"] == pytest.approx(270.0, abs=1e-2)
    for m in gimbal_poses()[3:]:
        p = ge.rtk_parameters(lab_geometry, m)
        assert p["OutOfPlaneAngle"] == pytest.approx(90.0, abs=1e-2)
    exact = ge.rtk_parameters(lab_geometry, gimbal_poses()[0])
    assert exact["InPlaneAngle"] == 0.0


def test_rtk_pixel_helpers(lab_geometry):
    g = skewed_geometry()
    rng = np.random.default_rng(14)
    cr = rng.uniform(-5, 305, size=(50, 2))
    uv = ge.rtk_physical_from_pixel(g, cr)
    assert np.allclose(ge.rtk_pixel_from_physical(g, uv), cr, atol=1e-12)
    assert np.allclose(ge.rtk_physical_from_pixel(g, [(150.0, 99.5)]), 0.0)  # detector centre
    # row 0 is at the top: largest v
    assert ge.rtk_physical_from_pixel(g, [(0.0, 0.0)])[0, 1] == pytest.approx(99.5 * 0.7)
    for geometry, m in all_cases(lab_geometry)[::7]:
        k_p = ge.rtk_pixel_matrix(geometry) @ ge.rtk_matrix(ge.rtk_parameters(geometry, m))
        ours = ge.projection_matrix(geometry, m)
        assert np.allclose(k_p / np.linalg.norm(k_p[2, :3]) * np.sign(k_p[2] @ ours[2]), ours,
                           rtol=1e-9, atol=1e-9)
    images = rng.normal(size=(3, 4, 5))
    stack = ge.rtk_projection_stack(images)
    assert stack.shape == (3, 4, 5) and stack.flags.c_contiguous
    assert np.array_equal(stack[1, 0], images[1, 3]) and np.array_equal(stack[2, 3], images[2, 0])
    assert ge.rtk_projection_stack(images[0]).shape == (1, 4, 5)


def test_rtk_refuses_what_it_cannot_represent():
    g = ConeBeamGeometry(source_m=(-0.5, 0, 0), detector_centre_m=(0.4, 0, 0), u_m=(0, -1e-3, 0),
                         v_m=(0, 0.2e-3, -1e-3), cols=10, rows=10)
    with pytest.raises(ValueError, match="orthogonal"):
        ge.rtk_parameters(g, np.eye(4))
    mirrored = ConeBeamGeometry(source_m=(-0.5, 0, 0), detector_centre_m=(0.4, 0, 0), u_m=(0, 1e-3, 0),
                                v_m=(0, 0, -1e-3), cols=10, rows=10)
    with pytest.raises(ValueError, match="mirrored"):
        ge.rtk_parameters(mirrored, np.eye(4))
    # the toolbox-neutral exports still work for both
    assert ge.projection_matrix(g, np.eye(4)).shape == (3, 4)
    assert ge.astra_cone_vec(mirrored, np.eye(4)).shape == (12,)


def test_write_rtk_geometry_round_trips(lab_geometry, tmp_path):
    views = [(lab_geometry, m) for m in random_poses(15, 12)] + [(skewed_geometry(), m) for m in gimbal_poses()]
    path = ge.write_rtk_geometry(tmp_path / "geometry.xml", views)
    text = path.read_text()
    assert text.startswith('<?xml version="1.0"?>') and "<!DOCTYPE RTKGEOMETRY>" in text
    root = ElementTree.parse(path).getroot()
    assert root.tag == "RTKThreeDCircularGeometry" and root.get("version") == "3"
    projections = root.findall("Projection")
    assert len(projections) == len(views)
    for element, (geometry, m) in zip(projections, views, strict=True):
        params = ge.rtk_parameters(geometry, m)
        for name in ge.RTK_PARAMETER_NAMES:
            assert float(element.findtext(name)) == params[name]  # exact: repr round-trips
        matrix = np.array(element.findtext("Matrix").split(), dtype=float).reshape(3, 4)
        # RTK's reader refuses a file whose matrix differs from its own by more than 0.001
        assert np.max(np.abs(matrix - rtk_documented_matrix(params))) < 1e-6
    back = ge.read_rtk_geometry(path)
    assert len(back) == len(views)
    for got, (geometry, m) in zip(back, views, strict=True):
        params = ge.rtk_parameters(geometry, m)
        assert {k: got[k] for k in ge.RTK_PARAMETER_NAMES} == params
        assert np.array_equal(got["Matrix"], ge.rtk_matrix(params))
    with pytest.raises(ValueError):
        ge.write_rtk_geometry(tmp_path / "empty.xml", [])


def test_module_imports_neither_pybullet_nor_sim():
    code = ("import sys, hil.imaging.geometry_export\n"
            "bad = [m for m in sys.modules if m.split('.')[0] in ('pybullet', 'pybullet_data', 'sim')]\n"
            "assert not bad, bad")
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr


# ---------------------------------------------------------------------------------------
# the real itk-rtk

@pytest.fixture(scope="module")
def rtk():
    import itk  # itk-rtk is a project dependency: a missing one is a failure, not a skip
    from itk import RTK

    return itk, RTK


def _read_with_rtk(rtk_module, path):
    reader = rtk_module.ThreeDCircularProjectionGeometryXMLFileReader.New()
    reader.SetFilename(str(path))
    reader.GenerateOutputInformation()
    return reader.GetOutputObject()


def _spherical_views(lab_geometry):
    rng = np.random.default_rng(21)
    poses = []
    for _ in range(20):
        d = rng.normal(size=3)
        poses.append(spherical_pose(d, rng.uniform(-math.pi, math.pi), rng.uniform(-0.01, 0.01, 3)))
    return [(lab_geometry, m) for m in poses + gimbal_poses()] + [(skewed_geometry(), m) for m in poses[:5]]


@pytest.mark.slow  # the default suite's time (CI's 15 minutes); scripts/test.sh --slow runs it
def test_real_rtk_reads_our_xml_and_its_matrices_give_our_pixels(rtk, lab_geometry, tmp_path):
    itk, RTK = rtk
    views = _spherical_views(lab_geometry)
    path = ge.write_rtk_geometry(tmp_path / "geometry.xml", views)
    geo = _read_with_rtk(RTK, path)  # raises if <Matrix> disagrees with RTK's own
    assert len(geo.GetGantryAngles()) == len(views)
    rng = np.random.default_rng(22)
    worst_px = worst_rel = 0.0
    for k, (geometry, m) in enumerate(views):
        theirs = np.asarray(itk.array_from_matrix(geo.GetMatrix(k)), dtype=float)
        ours = ge.rtk_matrix(ge.rtk_parameters(geometry, m))
        worst_rel = max(worst_rel, float(np.max(np.abs(theirs - ours)) / np.max(np.abs(ours))))
        pts = object_points(rng, 100)
        h = np.hstack([pts, np.ones((len(pts), 1))]) @ theirs.T
        got = pixels_from_rtk_uv(geometry, h[:, :2] / h[:, 2:3])
        worst_px = max(worst_px, float(np.max(np.abs(got - reference_pixels(geometry, m, pts)))))
    assert worst_rel < 1e-12, worst_rel
    assert worst_px < 1e-8, worst_px


def test_real_rtk_add_projection_from_vectors_agrees(rtk, lab_geometry):
    itk, RTK = rtk
    views = _spherical_views(lab_geometry)
    geo = RTK.ThreeDCircularProjectionGeometry.New()
    point, vector = itk.Point[itk.D, 3], itk.Vector[itk.D, 3]
    for geometry, m in views:
        vv = ge.view_vectors(geometry, m)
        row_dir = vv["u_mm"] / np.linalg.norm(vv["u_mm"])   # RTK x': our column direction
        col_dir = -vv["v_mm"] / np.linalg.norm(vv["v_mm"])  # RTK y': up, against our rows
        assert geo.AddProjection(point(vv["source_mm"].tolist()), point(vv["detector_centre_mm"].tolist()),
                                 vector(row_dir.tolist()), vector(col_dir.tolist()))
    rng = np.random.default_rng(24)
    for k, (geometry, m) in enumerate(views):
        theirs = np.asarray(itk.array_from_matrix(geo.GetMatrix(k)), dtype=float)
        ours = ge.rtk_matrix(ge.rtk_parameters(geometry, m))
        pts = object_points(rng, 50)
        h = np.hstack([pts, np.ones((len(pts), 1))]) @ theirs.T
        err_px = np.max(np.abs(pixels_from_rtk_uv(geometry, h[:, :2] / h[:, 2:3])
                               - reference_pixels(geometry, m, pts)))
        # RTK extracts the Euler angles itself here; within ~1e-5 rad of the gimbal lock
        # (source on the object's y axis) its tolerances (1e-6 to snap, 1e-4 to accept)
        # cost up to ~1e-3 px, which is why write_rtk_geometry computes the angles itself
        near_gimbal = abs(ge.view_vectors(geometry, m)["source_mm"][1]) > 0.999 * np.linalg.norm(
            ge.view_vectors(geometry, m)["source_mm"])
        if near_gimbal:
            assert err_px < 5e-3
        else:
            assert np.max(np.abs(theirs - ours)) / np.max(np.abs(ours)) < 1e-12
            assert err_px < 1e-9
        p = ge.rtk_parameters(geometry, m)
        assert geo.GetSourceToIsocenterDistances()[k] == pytest.approx(p["SourceToIsocenterDistance"], rel=1e-12)
        assert geo.GetProjectionOffsetsX()[k] == pytest.approx(p["ProjectionOffsetX"], abs=1e-9)


def test_real_rtk_forward_projection_lands_on_our_pixels(rtk, tmp_path):
    """RTK's Joseph projector through our XML and projection-image layout puts a single hot
    voxel where projection_matrix says (intensity centroid, well under a pixel)."""
    itk, RTK = rtk
    geometry = skewed_geometry()
    rng = np.random.default_rng(23)
    views = [(geometry, _pose(random_rotation(rng), rng.uniform(-0.003, 0.003, 3))) for _ in range(4)]
    geo = _read_with_rtk(RTK, ge.write_rtk_geometry(tmp_path / "geometry.xml", views))
    n, spacing = 25, 1.0
    origin = -0.5 * (n - 1) * spacing
    volume = np.zeros((n, n, n), np.float32)
    iz, iy, ix = 17, 6, 15
    volume[iz, iy, ix] = 1.0
    hot_mm = np.array([origin + ix * spacing, origin + iy * spacing, origin + iz * spacing])
    vol = itk.image_from_array(volume)
    vol.SetSpacing([spacing] * 3)
    vol.SetOrigin([origin] * 3)
    info = ge.rtk_projection_image_info(geometry)
    proj = itk.image_from_array(np.zeros((len(views), geometry.rows, geometry.cols), np.float32))
    proj.SetSpacing(info["spacing_mm"].tolist())
    proj.SetOrigin(info["origin_mm"].tolist())
    image_type = itk.Image[itk.F, 3]
    fp = RTK.JosephForwardProjectionImageFilter[image_type, image_type].New()
    fp.SetInput(0, proj)
    fp.SetInput(1, vol)
    fp.SetGeometry(geo)
    fp.Update()
    images = ge.rtk_projection_stack(itk.array_from_image(fp.GetOutput()))  # unflip: our rows
    rows, cols = np.mgrid[0:geometry.rows, 0:geometry.cols]
    for k, (g, m) in enumerate(views):
        img = images[k].astype(float)
        assert img.sum() > 0.5  # the hot voxel is seen (about 1 mm of path)
        centroid = np.array([np.sum(img * cols), np.sum(img * rows)]) / img.sum()
        expected = ge.project(ge.projection_matrix(g, m), hot_mm)[0]
        assert np.max(np.abs(centroid - expected)) < 0.1, (k, centroid, expected)


# ---------------------------------------------------------------------------------------
# malformed geometry files (issue 11): a clear ValueError naming the file and the element

_HEAD = '<?xml version="1.0"?>\n<RTKThreeDCircularGeometry version="3">\n'


@pytest.mark.parametrize("body, names", [
    ("<Projection><GantryAngle>10</GantryAngle><Matrix/></Projection>",
     ["projection 0", "<Matrix>", "empty", "3 x 4"]),
    ("<Projection><Matrix>1 2 3</Matrix></Projection>", ["projection 0", "<Matrix>", "3 numbers", "12"]),
    ("<Projection><Matrix>1 2 3 4 5 6 7 8 9 10 11 x</Matrix></Projection>", ["projection 0", "<Matrix>", "'x'"]),
    ("<Projection><Matrix>" + " ".join(["1"] * 12) + "</Matrix></Projection><Projection><GantryAngle/></Projection>",
     ["projection 1", "<GantryAngle>", "empty", "a number"]),
    ("<SourceToIsocenterDistance>far</SourceToIsocenterDistance><Projection/>",
     ["<SourceToIsocenterDistance>", "'far'", "a number"]),
], ids=["empty-matrix", "short-matrix", "word-in-matrix", "empty-parameter", "word-parameter"])
def test_malformed_rtk_geometry_is_a_clear_error_naming_file_and_element(tmp_path, body: str, names: list[str]):
    path = tmp_path / "rtk_geometry.xml"
    path.write_text(_HEAD + body + "\n</RTKThreeDCircularGeometry>\n")
    with pytest.raises(ValueError) as exc:
        ge.read_rtk_geometry(path)
    text = str(exc.value)
    assert str(path) in text, text
    for name in names:
        assert name in text, (name, text)
