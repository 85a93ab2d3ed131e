"""Per-view cone-beam geometry in the reconstruction (object) frame, for ASTRA and RTK.

numpy only: the detector geometry is a ``drivers.detector.ConeBeamGeometry`` (or anything with
its ``source_m``, ``detector_centre_m``, ``u_m``, ``v_m``, ``cols`` and ``rows``), so nothing
here imports pybullet or the simulator.

Frames and units
----------------
Inputs. The geometry is in the lab frame (``drivers.config``: origin at the isocentre, x along
the central ray from the source to the detector, z up), lengths in m: ``source_m``,
``detector_centre_m`` (centre of the active area), ``u_m`` (lab vector of one column step,
direction times binned pitch) and ``v_m`` (one row step). Pixel (col, row) = (0, 0) is the
centre of the first pixel; pixel centres lie at
``detector_centre + (col - (cols-1)/2) u + (row - (rows-1)/2) v``, and an image is an array
``image[row, col]``. ``lab_from_obj`` (4, 4) is the rigid pose of the object (reconstruction
volume) frame in the lab at the exposure, translation in m.

Outputs. Everything is in the object frame, in **millimetres**: the object is fixed and the
source and detector move, ``x_obj = inv(lab_from_obj) @ x_lab`` (points) and
``R.T @ vector`` (directions), times 1000.

``projection_matrix`` (3, 4) maps homogeneous object points (mm) to homogeneous pixel
coordinates (col, row, w) with the pixel convention above (so it is independent of any
toolbox); it is scaled so that its third row has a unit-norm 3-vector and w > 0 on the
detector side of the source: w is the distance (mm) of the point from the source along the
principal ray (the detector normal).

ASTRA (``cone_vec``)
--------------------
``astra_cone_vec`` is one row ``(srcX, srcY, srcZ, dX, dY, dZ, uX, uY, uZ, vX, vY, vZ)`` of
``astra.create_proj_geom('cone_vec', rows, cols, vectors)``, object frame, mm. ASTRA's ``src``
is the source; ``d`` is the centre of the detector, which ASTRA turns into the corner
``d - cols/2 u - rows/2 v`` and then puts the centre of detector pixel (row i, col j) at
``d + (j - (cols-1)/2) u + (i - (rows-1)/2) v``, i.e. midway between the two middle pixels for
an even count, exactly our convention, so ``d`` is our detector centre; ``u`` is the step from
pixel (0, 0) to (0, 1) (ASTRA indexes pixels (row, col)), i.e. our column step, and ``v`` the
step from (0, 0) to (1, 0), our row step. No axis is flipped: the projection data of
``astra.data3d`` has the shape (rows, views, cols), ``np.stack(images, axis=1)`` of our
``image[row, col]`` arrays in view order. ASTRA measures everything in the units of the
volume window, and its x, y, z are our object x, y, z: create the volume centred at the
object origin in mm with ``astra.create_vol_geom(n_y, n_x, n_z, -n_x*s/2, n_x*s/2,
-n_y*s/2, n_y*s/2, -n_z*s/2, n_z*s/2)`` for a voxel size s mm (``astra_vol_geom_args``); its
array has the shape (n_z, n_y, n_x), index [iz, iy, ix] being the voxel centred at
``(-n_x/2 + ix + 1/2) s, (-n_y/2 + iy + 1/2) s, (-n_z/2 + iz + 1/2) s`` (no flipped axis in
3-D). The cone projectors scale by the voxel size, so forward projections are then line
integrals in (voxel value) x mm (a volume in 1/mm gives -ln(I/I0)). ASTRA's 3-D cone
projectors need CUDA; its FDK (which accepts cone_vec) needs cubic voxels and is only exact
for a circular orbit, so use SIRT/CGLS for spherical trajectories.

RTK (``ThreeDCircularProjectionGeometry``)
-------------------------------------------
RTK's fixed frame is the object frame (mm, isocentre = object origin). Per view RTK rotates
the object coordinates into a detector-aligned frame, ``X' = M_R X`` with
``M_R = Rz(-InPlaneAngle) Rx(-OutOfPlaneAngle) Ry(-GantryAngle)`` (ZXY Euler angles of
``itk::Euler3DTransform``, right-handed rotations ``Rx(a) = [[1,0,0],[0,c,-s],[0,s,c]]`` etc.,
angles in degrees in the XML, stored by RTK in radians wrapped to [0, 2 pi)). In that frame the
source is at (SourceOffsetX, SourceOffsetY, SourceToIsocenterDistance), the detector is the
plane z' = SID - SDD, and a detector point (x', y', SID - SDD) has the projection-image
physical coordinates (u, v) = (x' - ProjectionOffsetX, y' - ProjectionOffsetY). RTK's matrix
(``GetMatrices``, and ``<Matrix>`` in the XML) is
``[[1,0,sx-px],[0,1,sy-py],[0,0,1]] @ [[-SDD,0,0,0],[0,-SDD,0,0],[0,0,1,-SID]]
@ [[1,0,0,-sx],[0,1,0,-sy],[0,0,1,0],[0,0,0,1]] @ M_R`` (object mm -> homogeneous (u, v) mm).
We choose the rows of M_R as x' = u/|u| (the column direction), y' = -v/|v| (*up* the image,
since RTK needs z' = x' x y' to point from the detector towards the source, while our
u x v points away from it) and z' = x' x y'; the detector origin (u, v) = (0, 0) is our
detector centre. So SID = z'.S, SDD = z'.(S - D), (SourceOffsetX, SourceOffsetY) = (x'.S,
y'.S), (ProjectionOffsetX, ProjectionOffsetY) = (x'.D, y'.D) with S the source and D the
detector centre in object mm (exactly what RTK's ``AddProjection(sourcePosition,
detectorPosition, detectorRowVector, detectorColumnVector)`` computes from
(S, D, x', y')), which represents any rigid pose, spherical trajectories included, as
long as u is orthogonal to v (a tilted detector is fine). At the Euler angles' gimbal lock
(z' = +-y of the object, i.e. the source on the object's y axis) InPlaneAngle is set to 0.
The angles are extracted here (to ~1e-13 px) rather than by RTK's ``AddProjection`` from
vectors, whose own extraction is off by up to ~1e-3 px within ~1e-5 rad of that lock.

The projection stack given to RTK must therefore be our images with the **rows flipped**:
``stack[k, j, i] = image_k[rows - 1 - j, i]`` (``rtk_projection_stack``), a 3-D ITK image
(``itk.image_from_array(stack)``, ITK index (i, j, k) = (col, flipped row, view)) with
spacing (|u|, |v|, 1) mm, origin (-(cols-1)/2 |u|, -(rows-1)/2 |v|, 0) mm and the identity
direction (``rtk_projection_image_info``); RTK takes the view number from the index k, in the
order of the XML (origin 0 and spacing 1 along that axis, as RTK's own readers set). Then pixel (col, row) of our
image sits at u = (col - (cols-1)/2) |u|, v = ((rows-1)/2 - row) |v|
(``rtk_physical_from_pixel`` / ``rtk_pixel_from_physical``). Equivalently, the unflipped
images with direction diag(1, -1, 1) and origin (-(cols-1)/2 |u|, +(rows-1)/2 |v|, 0) work for
RTK's projectors, which use the full index-to-physical transform (the Joseph forward
projection of both layouts is identical). The reconstruction
volume is any ITK image in object-frame mm (numpy array [z, y, x]). FDK assumes a circular
orbit about y; for spherical trajectories use the iterative methods (SART, conjugate
gradient, ...), which only use the per-view matrices.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Sequence
from xml.etree import ElementTree

import numpy as np

from drivers.detector import ConeBeamGeometry

#: Metres to millimetres.
MM_PER_M = 1000.0

#: Largest |u.v| / (|u| |v|) accepted as orthogonal detector axes (RTK needs them orthogonal).
ORTHOGONALITY_TOL = 1e-9

#: cos(OutOfPlaneAngle) below which the Euler angles are treated as gimbal-locked.
GIMBAL_TOL = 1e-12

#: Largest deviation of lab_from_obj's rotation from orthonormal (max |R^T R - I|).
RIGID_TOL = 1e-6

#: The nine per-projection parameters of RTK's geometry XML, in the order written.
RTK_PARAMETER_NAMES = ("SourceToIsocenterDistance", "SourceOffsetX", "SourceOffsetY",
                       "SourceToDetectorDistance", "ProjectionOffsetX", "ProjectionOffsetY",
                       "GantryAngle", "OutOfPlaneAngle", "InPlaneAngle")

#: RTK's geometry XML version written (the one its reader expects).
RTK_XML_VERSION = 3


# ---------------------------------------------------------------------------------------
# object-frame vectors and the pixel projection matrix

def _rigid(lab_from_obj) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) of a rigid 4x4 pose (t in m); ValueError unless it is a proper rigid motion."""
    m = np.asarray(lab_from_obj, dtype=float)
    if m.shape != (4, 4):
        raise ValueError(f"lab_from_obj must be 4x4, got shape {m.shape}")
    if not np.allclose(m[3], (0.0, 0.0, 0.0, 1.0), atol=1e-12, rtol=0.0):
        raise ValueError(f"lab_from_obj's last row must be (0, 0, 0, 1), got {m[3]}")
    r = m[:3, :3]
    if np.max(np.abs(r.T @ r - np.eye(3))) > RIGID_TOL or np.linalg.det(r) <= 0.0:
        raise ValueError("lab_from_obj's rotation is not a proper rotation matrix")
    return r, m[:3, 3]


def view_vectors(geometry: ConeBeamGeometry, lab_from_obj) -> dict[str, np.ndarray]:
    """Source, detector centre and the column/row steps of one view in the object frame, mm.

    Returns ``{"source_mm", "detector_centre_mm", "u_mm", "v_mm"}``, each (3,): the two points
    mapped by ``inv(lab_from_obj)`` and the two step vectors (one column, one row, length =
    binned pixel pitch) rotated by its rotation's transpose, all times 1000.
    """
    r, t = _rigid(lab_from_obj)
    src = np.asarray(geometry.source_m, dtype=float)
    det = np.asarray(geometry.detector_centre_m, dtype=float)
    return {
        "source_mm": MM_PER_M * (r.T @ (src - t)),
        "detector_centre_mm": MM_PER_M * (r.T @ (det - t)),
        "u_mm": MM_PER_M * (r.T @ np.asarray(geometry.u_m, dtype=float)),
        "v_mm": MM_PER_M * (r.T @ np.asarray(geometry.v_m, dtype=float)),
    }


def projection_matrix(geometry: ConeBeamGeometry, lab_from_obj) -> np.ndarray:
    """(3, 4) P with P @ (x, y, z, 1) = w (col, row, 1) for object points in mm.

    (col, row) are our pixel indices (pixel centres at integers, see the module docstring).
    Scaled so that ``norm(P[2, :3]) == 1`` and w > 0 on the detector side of the source: w is
    then the distance (mm) from the source along the principal ray (the detector normal).
    """
    vv = view_vectors(geometry, lab_from_obj)
    s, d, u, v = vv["source_mm"], vv["detector_centre_mm"], vv["u_mm"], vv["v_mm"]
    first = d - 0.5 * (geometry.cols - 1) * u - 0.5 * (geometry.rows - 1) * v
    # X - S = w' (col u + row v + first - S): solve for (col w', row w', w')
    a = np.stack([u, v, first - s], axis=1)
    ainv = np.linalg.inv(a)
    p = np.hstack([ainv, -(ainv @ s)[:, None]])
    return p / np.linalg.norm(p[2, :3])  # the scale is positive: w keeps its sign


def project(matrix: np.ndarray, points_mm) -> np.ndarray:
    """(N, 2) (col, row) of object points (N, 3) in mm through a (3, 4) ``projection_matrix``."""
    p = np.atleast_2d(np.asarray(points_mm, dtype=float))
    h = np.hstack([p, np.ones((len(p), 1))]) @ np.asarray(matrix, dtype=float).T
    return h[:, :2] / h[:, 2:3]


# ---------------------------------------------------------------------------------------
# ASTRA

def astra_cone_vec(geometry: ConeBeamGeometry, lab_from_obj) -> np.ndarray:
    """(12,) ASTRA ``cone_vec`` row (src, d, u, v) of one view, object frame, mm.

    src = source, d = detector centre, u = one column step (ASTRA's pixel (0,0) -> (0,1)),
    v = one row step ((0,0) -> (1,0)); see the module docstring for the data layout and the
    volume geometry to create.
    """
    vv = view_vectors(geometry, lab_from_obj)
    return np.concatenate([vv["source_mm"], vv["detector_centre_mm"], vv["u_mm"], vv["v_mm"]])


def astra_cone_vecs(views: Sequence[tuple[ConeBeamGeometry, np.ndarray]]) -> np.ndarray:
    """(N, 12) ``cone_vec`` vectors of N views (geometry, lab_from_obj), in view order."""
    return np.array([astra_cone_vec(g, m) for g, m in views]).reshape(-1, 12)


def astra_vol_geom_args(n_x: int, n_y: int, n_z: int, voxel_mm: float) -> tuple:
    """Arguments of ``astra.create_vol_geom`` for an n_x x n_y x n_z grid of cubic voxels of
    ``voxel_mm`` centred at the object origin: (n_y, n_x, n_z, min_x, max_x, min_y, max_y,
    min_z, max_z), mm. The volume array then has the shape (n_z, n_y, n_x)."""
    s = float(voxel_mm)
    hx, hy, hz = 0.5 * int(n_x) * s, 0.5 * int(n_y) * s, 0.5 * int(n_z) * s
    return (int(n_y), int(n_x), int(n_z), -hx, hx, -hy, hy, -hz, hz)


# ---------------------------------------------------------------------------------------
# RTK

def _rtk_frame(vv: dict[str, np.ndarray]) -> np.ndarray:
    """(3, 3) rows x', y', z' of RTK's rotated frame in object coordinates (see module doc)."""
    u, v = vv["u_mm"], vv["v_mm"]
    nu, nv = np.linalg.norm(u), np.linalg.norm(v)
    if abs(float(np.dot(u, v))) > ORTHOGONALITY_TOL * nu * nv:
        raise ValueError("RTK needs orthogonal detector axes: u and v are not orthogonal")
    x = u / nu
    y = -v / nv
    z = np.cross(x, y)
    if np.dot(z, vv["source_mm"] - vv["detector_centre_mm"]) <= 0.0:
        raise ValueError("u x v must point from the source towards the detector (as in "
                         "ConeBeamGeometry.from_lab); a mirrored detector is not supported")
    return np.stack([x, y, z])


def _zxy_angles(m: np.ndarray) -> tuple[float, float, float]:
    """(a_x, a_y, a_z) rad with m = Rz(a_z) Rx(a_x) Ry(a_y), right-handed rotations."""
    cx = math.hypot(m[2, 0], m[2, 2])
    ax = math.atan2(m[2, 1], cx)
    if cx < GIMBAL_TOL:
        az = 0.0
    else:
        az = math.atan2(-m[0, 1], m[1, 1])
    # a_y from what is left, so that it absorbs any error of a_z near the gimbal lock
    rest = _rot_x(ax).T @ _rot_z(az).T @ m
    ay = math.atan2(rest[0, 2], rest[0, 0])
    return ax, ay, az


def _rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _wrap_deg(a_rad: float) -> float:
    """Degrees in [0, 360)."""
    d = math.degrees(a_rad) % 360.0
    return 0.0 if d >= 360.0 else d


def rtk_parameters(geometry: ConeBeamGeometry, lab_from_obj) -> dict[str, float]:
    """RTK ``ThreeDCircularProjectionGeometry`` parameters of one view.

    Keys ``RTK_PARAMETER_NAMES``: SourceToIsocenterDistance, SourceOffsetX/Y,
    SourceToDetectorDistance, ProjectionOffsetX/Y (mm) and GantryAngle, OutOfPlaneAngle,
    InPlaneAngle (degrees in [0, 360), as in RTK's XML). The projection image must be laid
    out as ``rtk_projection_image_info`` says (rows flipped); see the module docstring.
    ValueError if u and v are not orthogonal.
    """
    vv = view_vectors(geometry, lab_from_obj)
    frame = _rtk_frame(vv)
    s, d = vv["source_mm"], vv["detector_centre_mm"]
    sx, sy, sid = (float(c) for c in frame @ s)
    px, py, dz = (float(c) for c in frame @ d)
    # frame = Rz(-ia) Rx(-oa) Ry(-ga)
    ax, ay, az = _zxy_angles(frame)
    return {
        "SourceToIsocenterDistance": sid,
        "SourceOffsetX": sx,
        "SourceOffsetY": sy,
        "SourceToDetectorDistance": sid - dz,
        "ProjectionOffsetX": px,
        "ProjectionOffsetY": py,
        "GantryAngle": _wrap_deg(-ay),
        "OutOfPlaneAngle": _wrap_deg(-ax),
        "InPlaneAngle": _wrap_deg(-az),
    }


def rtk_matrix(params: dict[str, float]) -> np.ndarray:
    """(3, 4) RTK projection matrix of one view's parameters (angles in degrees), as RTK's
    ``GetMatrices`` computes it: object mm -> homogeneous projection-image (u, v) mm."""
    sid = float(params["SourceToIsocenterDistance"])
    sdd = float(params["SourceToDetectorDistance"])
    sx, sy = float(params["SourceOffsetX"]), float(params["SourceOffsetY"])
    px, py = float(params["ProjectionOffsetX"]), float(params["ProjectionOffsetY"])
    rot = np.eye(4)
    rot[:3, :3] = rtk_rotation(params)
    shift2d = np.array([[1.0, 0.0, sx - px], [0.0, 1.0, sy - py], [0.0, 0.0, 1.0]])
    magnify = np.array([[-sdd, 0.0, 0.0, 0.0], [0.0, -sdd, 0.0, 0.0], [0.0, 0.0, 1.0, -sid]])
    shift3d = np.eye(4)
    shift3d[0, 3], shift3d[1, 3] = -sx, -sy
    return shift2d @ magnify @ shift3d @ rot


def rtk_rotation(params: dict[str, float]) -> np.ndarray:
    """(3, 3) M_R = Rz(-InPlaneAngle) Rx(-OutOfPlaneAngle) Ry(-GantryAngle) of one view's
    parameters (angles in degrees): its rows are RTK's x', y', z' in object coordinates."""
    return (_rot_z(-math.radians(float(params["InPlaneAngle"])))
            @ _rot_x(-math.radians(float(params["OutOfPlaneAngle"])))
            @ _rot_y(-math.radians(float(params["GantryAngle"]))))


def view_vectors_from_rtk(params: dict[str, float], pitch_u_mm: float, pitch_v_mm: float) -> dict[str, np.ndarray]:
    """The inverse of ``rtk_parameters``: ``view_vectors``' source, detector centre and the
    column / row steps (object frame, mm) of one view's nine RTK parameters (mm, degrees),
    for a detector of the given pixel pitches (mm; RTK's parameters do not hold them).

    With M_R's rows x', y', z' (``rtk_rotation``): source = M_R^T (SourceOffsetX,
    SourceOffsetY, SID), detector centre = M_R^T (ProjectionOffsetX, ProjectionOffsetY,
    SID - SDD), u = pitch_u x', v = -pitch_v y' (our rows run down the image, y' up)."""
    m = rtk_rotation(params)
    sid, sdd = float(params["SourceToIsocenterDistance"]), float(params["SourceToDetectorDistance"])
    src = m.T @ np.array([float(params["SourceOffsetX"]), float(params["SourceOffsetY"]), sid])
    det = m.T @ np.array([float(params["ProjectionOffsetX"]), float(params["ProjectionOffsetY"]), sid - sdd])
    return {"source_mm": src, "detector_centre_mm": det, "u_mm": float(pitch_u_mm) * m[0],
            "v_mm": -float(pitch_v_mm) * m[1]}


def rtk_projection_image_info(geometry: ConeBeamGeometry) -> dict:
    """How to lay out the projection stack for RTK so that its geometry matches our pixels.

    Returns ``size`` (cols, rows) (ITK order), ``spacing_mm`` (|u|, |v|, 1), ``origin_mm``
    (-(cols-1)/2 |u|, -(rows-1)/2 |v|, 0), ``direction`` (3x3 identity) and
    ``flip_rows`` = True: ITK index (i, j, k) is column i, our row rows-1-j, view k
    (``rtk_projection_stack`` does the flip).
    """
    pu = MM_PER_M * float(np.linalg.norm(geometry.u_m))
    pv = MM_PER_M * float(np.linalg.norm(geometry.v_m))
    return {
        "size": (int(geometry.cols), int(geometry.rows)),
        "spacing_mm": np.array([pu, pv, 1.0]),
        "origin_mm": np.array([-0.5 * (geometry.cols - 1) * pu, -0.5 * (geometry.rows - 1) * pv, 0.0]),
        "direction": np.eye(3),
        "flip_rows": True,
    }


def rtk_projection_stack(images) -> np.ndarray:
    """(views, rows, cols) array for ``itk.image_from_array``: our images, rows flipped."""
    a = np.asarray(images)
    if a.ndim == 2:
        a = a[None]
    if a.ndim != 3:
        raise ValueError(f"images must be (rows, cols) or (views, rows, cols), got {a.shape}")
    return np.ascontiguousarray(a[:, ::-1, :])


def rtk_physical_from_pixel(geometry: ConeBeamGeometry, col_row) -> np.ndarray:
    """(N, 2) RTK projection coordinates (u, v) mm of our pixel coordinates (col, row)."""
    cr = np.atleast_2d(np.asarray(col_row, dtype=float))
    pu = MM_PER_M * float(np.linalg.norm(geometry.u_m))
    pv = MM_PER_M * float(np.linalg.norm(geometry.v_m))
    return np.stack([(cr[:, 0] - 0.5 * (geometry.cols - 1)) * pu,
                     (0.5 * (geometry.rows - 1) - cr[:, 1]) * pv], axis=1)


def rtk_pixel_from_physical(geometry: ConeBeamGeometry, uv_mm) -> np.ndarray:
    """(N, 2) our pixel coordinates (col, row) of RTK projection coordinates (u, v) mm."""
    uv = np.atleast_2d(np.asarray(uv_mm, dtype=float))
    pu = MM_PER_M * float(np.linalg.norm(geometry.u_m))
    pv = MM_PER_M * float(np.linalg.norm(geometry.v_m))
    return np.stack([uv[:, 0] / pu + 0.5 * (geometry.cols - 1),
                     0.5 * (geometry.rows - 1) - uv[:, 1] / pv], axis=1)


def rtk_pixel_matrix(geometry: ConeBeamGeometry) -> np.ndarray:
    """(3, 3) K with K @ (u, v, 1) = (col, row, 1): RTK projection mm -> our pixels, so that
    ``K @ rtk_matrix(p)`` is proportional to ``projection_matrix``."""
    pu = MM_PER_M * float(np.linalg.norm(geometry.u_m))
    pv = MM_PER_M * float(np.linalg.norm(geometry.v_m))
    return np.array([[1.0 / pu, 0.0, 0.5 * (geometry.cols - 1)],
                     [0.0, -1.0 / pv, 0.5 * (geometry.rows - 1)],
                     [0.0, 0.0, 1.0]])


def _fmt(x: float) -> str:
    return repr(float(x))  # shortest string that reads back to the same double


def write_rtk_geometry(path: str | os.PathLike,
                       views: Sequence[tuple[ConeBeamGeometry, np.ndarray]]) -> Path:
    """Write RTK's geometry XML (``rtk.ThreeDCircularProjectionGeometryXMLFileReader``,
    version 3) for the views (geometry, lab_from_obj) in order: one ``<Projection>`` per
    view with all nine parameters (mm, degrees) and the ``<Matrix>`` RTK computes from them
    (its reader checks the two agree). Returns the path."""
    if len(views) == 0:
        raise ValueError("no views: RTK cannot read an empty geometry")
    lines = ['<?xml version="1.0"?>', "<!DOCTYPE RTKGEOMETRY>",
             f'<RTKThreeDCircularGeometry version="{RTK_XML_VERSION}">']
    for geometry, lab_from_obj in views:
        params = rtk_parameters(geometry, lab_from_obj)
        lines.append("  <Projection>")
        for name in RTK_PARAMETER_NAMES:
            lines.append(f"    <{name}>{_fmt(params[name])}</{name}>")
        lines.append("    <Matrix>")
        for row in rtk_matrix(params):
            lines.append("      " + " ".join(_fmt(x) for x in row))
        lines.append("    </Matrix>")
        lines.append("  </Projection>")
    lines.append("</RTKThreeDCircularGeometry>")
    out = Path(path)
    out.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return out


def read_rtk_geometry(path: str | os.PathLike) -> list[dict]:
    """The projections of an RTK geometry XML as dicts of the nine parameters (mm, degrees;
    a parameter given once outside ``<Projection>`` or in an earlier one carries over, as in
    RTK's reader, defaults 0) plus ``"Matrix"`` (3, 4) where the file has one."""
    root = ElementTree.parse(path).getroot()
    if root.tag != "RTKThreeDCircularGeometry":
        raise ValueError(f"not an RTK geometry file: root element {root.tag!r}")
    current = {name: 0.0 for name in RTK_PARAMETER_NAMES}
    views: list[dict] = []
    for element in root:
        if element.tag in current:
            current[element.tag] = _xml_number(path, element, "")
        elif element.tag == "Projection":
            where = f" of projection {len(views)}"
            view = {}
            for child in element:
                if child.tag in current:
                    current[child.tag] = _xml_number(path, child, where)
                elif child.tag == "Matrix":
                    view["Matrix"] = _xml_matrix(path, child, where)
            views.append({**current, **view})
    return views


def _xml_words(path, element: ElementTree.Element, where: str, expected: str) -> list[str]:
    words = (element.text or "").split()
    if not words:
        raise ValueError(f"{path}: <{element.tag}>{where} is empty, expected {expected}")
    return words


def _xml_number(path, element: ElementTree.Element, where: str) -> float:
    """The number an RTK parameter element holds; ValueError naming the file and element if not one."""
    words = _xml_words(path, element, where, "a number")
    try:
        if len(words) != 1:
            raise ValueError
        return float(words[0])
    except ValueError:
        raise ValueError(f"{path}: <{element.tag}>{where} = {' '.join(words)[:60]!r}: expected a number") from None


def _xml_matrix(path, element: ElementTree.Element, where: str) -> np.ndarray:
    """The 3 x 4 matrix a ``<Matrix>`` holds (12 numbers, row by row); ValueError naming the
    file and element if it holds anything else."""
    words = _xml_words(path, element, where, "a 3 x 4 matrix (12 numbers, row by row)")
    bad = next((w for w in words if not _is_number(w)), None)
    if bad is not None:
        raise ValueError(f"{path}: <{element.tag}>{where}: {bad[:30]!r} is not a number, expected a 3 x 4 matrix "
                         f"(12 numbers, row by row)")
    if len(words) != 12:
        raise ValueError(f"{path}: <{element.tag}>{where} holds {len(words)} numbers, expected 12 (a 3 x 4 "
                         f"matrix, row by row)")
    return np.array(words, dtype=float).reshape(3, 4)


def _is_number(word: str) -> bool:
    try:
        float(word)
    except ValueError:
        return False
    return True
