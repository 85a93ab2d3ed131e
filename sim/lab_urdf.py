"""The URDF of the simulated lab's arm: pybullet_data's Panda with the hand and fingers
removed, the official joint limits of ``limits_for(robot.model)`` (the file's own ``<limit>``
values are 0.0698 rad wider), its links' collision shapes replaced by their exact convex
pieces (``drivers.link_geometry``), and the holder and sample appended to the flange as fixed
links of primitive shapes built from ``holder_frames``. Written by ``build_urdf`` for
``sim.lab.Lab``. Lengths in m, angles in rad, masses in kg."""

from __future__ import annotations

import math
import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from typing import Any, Iterable, Sequence, cast

import numpy as np
import pybullet_data

from drivers.config import HolderConfig, Payload, RobotConfig, SampleConfig
from drivers.link_geometry import link_hulls, obj_text
from drivers.robot_model import JointLimits, helix_points, holder_frames, limits_for, rpy_matrix

#: The stock URDF the arm is generated from.
PANDA_URDF = os.path.join(pybullet_data.getDataPath(), "franka_panda", "panda.urdf")

#: Links of the stock URDF that are not on the CT setup (the holder replaces the hand).
REMOVED_LINKS = frozenset({"panda_hand", "panda_leftfinger", "panda_rightfinger", "panda_grasptarget"})

#: Names of the arm joints J1..J7 in the URDF.
ARM_JOINTS = tuple(f"panda_joint{i}" for i in range(1, 8))

#: Prefix of every link (and joint) name of the holder.
HOLDER_PREFIX = "holder_"

#: Our link number of the flange; in results it also stands for the whole holder.
FLANGE = 8


_POM_DENSITY = 1410.0  # kg/m^3, only for the split of holder.mass_kg over the parts
_ALUMINIUM_DENSITY = 2700.0  # kg/m^3, the helix spheres
_MIN_MASS_KG = 1e-4
_MIN_INERTIA = 1e-9

COLOURS = {
    "gripper": (0.35, 0.35, 0.38, 1.0),
    "cylinder": (0.92, 0.92, 0.86, 0.35),
    "helix": (0.78, 0.78, 0.82, 1.0),
    "plate": (0.55, 0.55, 0.58, 1.0),
    "sample": (0.72, 0.32, 0.20, 1.0),
    "table": (0.25, 0.25, 0.28, 1.0),
    "source_housing": (0.55, 0.45, 0.20, 1.0),
    "detector_housing": (0.20, 0.30, 0.55, 1.0),
    "floor": (0.50, 0.50, 0.50, 1.0),
    "wall": (0.80, 0.80, 0.80, 0.15),
    "user": (0.90, 0.20, 0.20, 0.8),
}


# ---------------------------------------------------------------------------------------
# small geometry helpers

def _fmt(x: float) -> str:
    """A float written so that parsing it gives back exactly the same double."""
    return repr(float(x))


def _fmt3(v: Iterable[float]) -> str:
    return " ".join(_fmt(x) for x in v)


def _rpy_from_matrix(r: np.ndarray) -> tuple[float, float, float]:
    """URDF rpy (fixed axes x, y, z) of a 3x3 rotation; exact at pitch = +-pi/2 too."""
    sp = -float(r[2, 0])
    if abs(sp) < 1.0 - 1e-12:
        pitch = math.asin(sp)
        roll = math.atan2(r[2, 1], r[2, 2])
        yaw = math.atan2(r[1, 0], r[0, 0])
    else:  # gimbal lock: yaw and roll act about the same axis, put it all in roll
        pitch = math.copysign(math.pi / 2, sp)
        yaw = 0.0
        roll = math.atan2(math.copysign(1.0, sp) * r[0, 1], r[1, 1])
    rpy = (roll, pitch, yaw)
    if not np.allclose(rpy_matrix(*rpy), r, atol=1e-12):  # pragma: no cover - guards the algebra
        raise ValueError(f"cannot express rotation as rpy:\n{r}")
    return rpy


def _translation(x: float, y: float, z: float) -> np.ndarray:
    t = np.eye(4)
    t[:3, 3] = (x, y, z)
    return t


def matrix_from_pose(pos: Sequence[float], orn_xyzw: Sequence[float]) -> np.ndarray:
    """4x4 transform from a position and a quaternion (x, y, z, w), in double precision."""
    x, y, z, w = (float(v) for v in orn_xyzw)
    n = x * x + y * y + z * z + w * w
    s = 2.0 / n if n > 0 else 0.0
    t = np.eye(4)
    t[:3, :3] = [[1 - s * (y * y + z * z), s * (x * y - z * w), s * (x * z + y * w)],
                 [s * (x * y + z * w), 1 - s * (x * x + z * z), s * (y * z - x * w)],
                 [s * (x * z - y * w), s * (y * z + x * w), 1 - s * (x * x + y * y)]]
    t[:3, 3] = pos
    return t


def _cylinder_inertia(m: float, r: float, h: float) -> tuple[float, float, float]:
    """Principal inertia (ixx, iyy, izz) of a solid cylinder along z, kg m^2."""
    ixx = m * (3 * r * r + h * h) / 12.0
    return ixx, ixx, 0.5 * m * r * r


def _box_inertia(m: float, size: Sequence[float]) -> tuple[float, float, float]:
    a, b, c = size
    return m * (b * b + c * c) / 12.0, m * (a * a + c * c) / 12.0, m * (a * a + b * b) / 12.0


# ---------------------------------------------------------------------------------------
# URDF generation

def _sub(parent: ET.Element, tag: str, **attrs: str) -> ET.Element:
    return ET.SubElement(parent, tag, {k: v for k, v in attrs.items()})


def _origin(parent: ET.Element, t: np.ndarray) -> None:
    _sub(parent, "origin", xyz=_fmt3(t[:3, 3]), rpy=_fmt3(_rpy_from_matrix(t[:3, :3])))


def _geometry(parent: ET.Element, kind: str, dims: dict[str, Any]) -> None:  # size: 3 floats, else floats
    g = _sub(parent, "geometry")
    if kind == "box":
        _sub(g, "box", size=_fmt3(dims["size"]))
    elif kind == "cylinder":
        _sub(g, "cylinder", radius=_fmt(dims["radius"]), length=_fmt(dims["length"]))
    elif kind == "sphere":
        _sub(g, "sphere", radius=_fmt(dims["radius"]))
    else:  # pragma: no cover
        raise ValueError(kind)


@dataclass
class _Part:
    """One holder link: its frame in the flange frame and its primitive shapes."""

    name: str
    frame: np.ndarray  # 4x4, flange frame
    colour: str
    shapes: list[tuple[str, dict, np.ndarray]]  # (kind, dims, 4x4 origin in the link frame)
    collision: bool
    mass_kg: float
    com: np.ndarray  # (3,) link frame
    inertia: tuple[float, float, float]  # principal, about com, link axes


def _holder_parts(holder: HolderConfig, sample: SampleConfig) -> list[_Part]:
    """The holder as primitive-shape links, from holder_frames (flange frame, m)."""
    fr = holder_frames(holder, sample)
    rg = holder.gripper_diameter_m / 2
    ro, ri = holder.cylinder_outer_diameter_m / 2, holder.cylinder_inner_diameter_m / 2
    h = holder.cylinder_height_m
    t_plate = sample.plate_thickness_m
    parts: list[_Part] = []

    def rod(name: str, frame: np.ndarray, length: float, along_x: bool) -> _Part:
        if along_x:  # a cylinder from the frame origin along +x
            origin = _translation(length / 2, 0.0, 0.0)
            origin[:3, :3] = rpy_matrix(0.0, math.pi / 2, 0.0)
        else:  # along +z
            origin = _translation(0.0, 0.0, length / 2)
        return _Part(name, frame, "gripper", [("cylinder", {"radius": rg, "length": length}, origin)],
                     True, 0.0, origin[:3, 3].copy(), (0.0, 0.0, 0.0))

    if holder.gripper == "straight":
        parts.append(rod("holder_gripper", np.eye(4), holder.gripper_length_m, along_x=False))
    else:
        parts.append(rod("holder_gripper_leg1", np.eye(4), holder.curved_leg1_m, along_x=False))
        parts.append(rod("holder_gripper_leg2", fr["bend"], holder.curved_leg2_m, along_x=True))

    cyl = fr["cylinder"]
    parts.append(_Part("holder_cylinder", cyl, "cylinder",
                       [("cylinder", {"radius": ro, "length": h}, _translation(0.0, 0.0, h / 2))],
                       True, 0.0, np.array([0.0, 0.0, h / 2]), (0.0, 0.0, 0.0)))
    pts = helix_points(holder)
    rs = holder.sphere_diameter_m / 2
    parts.append(_Part("holder_helix", cyl, "helix",
                       [("sphere", {"radius": rs}, _translation(*p)) for p in pts],
                       False, 0.0, pts.mean(axis=0), (0.0, 0.0, 0.0)))
    plate = cyl @ _translation(0.0, 0.0, sample.plate_height_m - t_plate / 2)
    parts.append(_Part("holder_plate", plate, "plate",
                       [("cylinder", {"radius": ri, "length": t_plate}, np.eye(4))],
                       True, 0.0, np.zeros(3), (0.0, 0.0, 0.0)))
    parts.append(_Part("holder_sample", fr["sample_centre"], "sample",
                       [("box", {"size": tuple(sample.size_m)}, np.eye(4))],
                       True, 0.0, np.zeros(3), (0.0, 0.0, 0.0)))

    # masses: holder.mass_kg split over the solid parts by volume (the tube counted as the
    # annulus it is), the helix spheres as aluminium; inertias of the solid primitives.
    volumes: dict[str, float] = {}
    for p in parts:
        kind, dims, _ = p.shapes[0]
        if p.name == "holder_helix":
            continue
        if p.name == "holder_cylinder":
            volumes[p.name] = math.pi * (ro * ro - ri * ri) * h
        elif kind == "cylinder":
            volumes[p.name] = math.pi * dims["radius"] ** 2 * dims["length"]
        else:
            volumes[p.name] = float(np.prod(dims["size"]))
    total = sum(volumes.values())
    for p in parts:
        kind, dims, origin = p.shapes[0]
        if p.name == "holder_helix":
            p.mass_kg = max(len(pts) * _ALUMINIUM_DENSITY * 4.0 / 3.0 * math.pi * rs ** 3, _MIN_MASS_KG)
            r2 = holder.helix_radius_m ** 2
            span = holder.helix_z_end_m - holder.helix_z_start_m
            inertia = (p.mass_kg * (r2 / 2 + span * span / 12), p.mass_kg * (r2 / 2 + span * span / 12),
                       p.mass_kg * r2)
        else:
            p.mass_kg = max(holder.mass_kg * volumes[p.name] / total, _MIN_MASS_KG)
            if p.name == "holder_cylinder":  # a thick-walled tube
                r2 = ro * ro + ri * ri
                inertia = (p.mass_kg * (3 * r2 + h * h) / 12, p.mass_kg * (3 * r2 + h * h) / 12, p.mass_kg * r2 / 2)
            elif kind == "cylinder":
                inertia = _cylinder_inertia(p.mass_kg, dims["radius"], dims["length"])
                if not np.allclose(origin[:3, :3], np.eye(3)):  # rod along x: swap x and z
                    inertia = (inertia[2], inertia[1], inertia[0])
            else:
                inertia = _box_inertia(p.mass_kg, dims["size"])
        p.inertia = cast("tuple[float, float, float]", tuple(max(i, _MIN_INERTIA) for i in inertia))
    return parts


def _append_part(robot: ET.Element, part: _Part) -> None:
    link = _sub(robot, "link", name=part.name)
    inertial = _sub(link, "inertial")
    _sub(inertial, "origin", xyz=_fmt3(part.com), rpy="0 0 0")
    _sub(inertial, "mass", value=_fmt(part.mass_kg))
    ixx, iyy, izz = part.inertia
    _sub(inertial, "inertia", ixx=_fmt(ixx), ixy="0", ixz="0", iyy=_fmt(iyy), iyz="0", izz=_fmt(izz))
    rgba = COLOURS[part.colour]
    for i, (kind, dims, origin) in enumerate(part.shapes):
        vis = _sub(link, "visual")
        _origin(vis, origin)
        _geometry(vis, kind, dims)
        mat = _sub(vis, "material", name=f"{part.name}_{i}")
        _sub(mat, "color", rgba=_fmt3(rgba))
        if part.collision:
            col = _sub(link, "collision")
            _origin(col, origin)
            _geometry(col, kind, dims)
    joint = _sub(robot, "joint", name=f"{part.name}_joint", type="fixed")
    _origin(joint, part.frame)
    _sub(joint, "parent", link="panda_link8")
    _sub(joint, "child", link=part.name)


def build_urdf(robot: RobotConfig, payload: Payload, path: str) -> None:
    """Write the URDF of the arm (``robot.model``) with its holder and sample to ``path``.

    pybullet_data's panda.urdf without hand, fingers and grasp target; joint1..7 limits
    set to the official ones of ``robot.model`` (position limits and soft limits,
    rad; velocity rad/s and effort Nm as well); absolute mesh paths; the arm links'
    collision geometry replaced by their exact convex pieces (``drivers.link_geometry``),
    written as ``panda_link{k}_hull{i}.obj`` into the directory of ``path``; the holder as
    fixed links on panda_link8 (primitive shapes only, frames from ``holder_frames``).
    """
    limits: JointLimits = limits_for(robot.model)
    tree = ET.parse(PANDA_URDF)
    root = tree.getroot()  # the URDF's <robot> element
    root.set("name", "panda_ct")
    urdf_dir = os.path.dirname(PANDA_URDF)

    for el in list(root):
        if el.tag == "link" and el.get("name") in REMOVED_LINKS:
            root.remove(el)
        elif el.tag == "joint":
            parent, child = el.find("parent"), el.find("child")
            if (parent is not None and parent.get("link") in REMOVED_LINKS) or \
                    (child is not None and child.get("link") in REMOVED_LINKS):
                root.remove(el)

    found = set()
    for joint in root.iter("joint"):
        name = joint.get("name")
        if name not in ARM_JOINTS:
            continue
        i = ARM_JOINTS.index(name)
        found.add(name)
        lim = joint.find("limit")
        if lim is None:  # pragma: no cover - a changed pybullet_data
            raise RuntimeError(f"{PANDA_URDF}: joint {name} has no <limit>")
        lim.set("lower", _fmt(limits.q_min[i]))
        lim.set("upper", _fmt(limits.q_max[i]))
        lim.set("velocity", _fmt(limits.dq_max[i]))
        lim.set("effort", _fmt(limits.tau_max[i]))
        sc = joint.find("safety_controller")
        if sc is not None:
            sc.set("soft_lower_limit", _fmt(limits.q_min[i]))
            sc.set("soft_upper_limit", _fmt(limits.q_max[i]))
    if found != set(ARM_JOINTS):  # pragma: no cover - a changed pybullet_data
        raise RuntimeError(f"{PANDA_URDF}: joints missing: {sorted(set(ARM_JOINTS) - found)}")

    for mesh in root.iter("mesh"):
        fn = mesh.get("filename", "")
        if fn.startswith("package://"):
            fn = fn[len("package://"):]
        if not os.path.isabs(fn):
            fn = os.path.normpath(os.path.join(urdf_dir, fn))
        mesh.set("filename", fn)

    # the arm links collide as their exact convex pieces (drivers.link_geometry: the convex
    # hulls of the meshes the URDF draws, some links in 2-3 pieces), written as OBJ files
    # next to the URDF in the link frame; the stock collision meshes are simplified shapes that
    # the visual meshes stand up to 6 cm outside of. pybullet collides a mesh as its convex
    # hull, which for these files is the piece itself.
    out_dir = os.path.dirname(os.path.abspath(path))
    pieces: dict[int, list] = {}
    for h in link_hulls():
        pieces.setdefault(h.link, []).append(h)
    for link in root.iter("link"):
        name = link.get("name", "")
        if not name.startswith("panda_link") or not name[len("panda_link"):].isdigit():
            continue
        k = int(name[len("panda_link"):])
        if k not in pieces:
            continue
        for col in link.findall("collision"):
            link.remove(col)
        for h in pieces[k]:
            fn = os.path.join(out_dir, f"{name}_hull{h.piece}.obj")
            with open(fn, "w", encoding="utf-8") as fh:
                fh.write(obj_text(h))
            col = _sub(link, "collision")
            _sub(col, "origin", xyz="0 0 0", rpy="0 0 0")
            geo = _sub(col, "geometry")
            _sub(geo, "mesh", filename=fn)

    for part in _holder_parts(payload.holder, payload.sample):
        _append_part(root, part)
    ET.indent(tree)
    tree.write(path, encoding="utf-8", xml_declaration=True)


# ---------------------------------------------------------------------------------------
# the lab
