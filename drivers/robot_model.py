"""The arm and holder description shared by the application, the simulator and the box.

Kinematics are Franka's published Panda URDF joint origins (identical to pybullet_data's
``franka_panda/panda.urdf``, checked by a test). Frames: ``link0`` is the robot base;
``flange`` is link8, 0.107 m past joint 7 along its axis; the holder frames are given in the
flange frame. Lengths in m, angles in rad.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # pragma: no cover
    from drivers.config_schema import HolderConfig, SampleConfig, Scenario

#: Joint origins (xyz in m, rpy in rad) of joints 1..7 and of the fixed flange joint.
JOINT_ORIGINS: tuple[tuple[tuple[float, float, float], tuple[float, float, float]], ...] = (
    ((0.0, 0.0, 0.333), (0.0, 0.0, 0.0)),
    ((0.0, 0.0, 0.0), (-math.pi / 2, 0.0, 0.0)),
    ((0.0, -0.316, 0.0), (math.pi / 2, 0.0, 0.0)),
    ((0.0825, 0.0, 0.0), (math.pi / 2, 0.0, 0.0)),
    ((-0.0825, 0.384, 0.0), (-math.pi / 2, 0.0, 0.0)),
    ((0.0, 0.0, 0.0), (math.pi / 2, 0.0, 0.0)),
    ((0.088, 0.0, 0.0), (math.pi / 2, 0.0, 0.0)),
    ((0.0, 0.0, 0.107), (0.0, 0.0, 0.0)),
)

#: Largest distance from joint 2 (the shoulder) to the flange over all configurations, m.
ARM_REACH_M = 0.316 + math.hypot(0.0825, 0.384) + math.hypot(0.088, 0.107)


@dataclass(frozen=True)
class JointLimits:
    """Official per-joint limits, J1..J7: position (rad), velocity (rad/s),
    acceleration (rad/s^2), jerk (rad/s^3), torque (Nm)."""

    q_min: np.ndarray
    q_max: np.ndarray
    dq_max: np.ndarray
    ddq_max: np.ndarray
    dddq_max: np.ndarray
    tau_max: np.ndarray

    def scaled(self, factor: float) -> "JointLimits":
        """Velocity, acceleration and jerk limits times ``factor`` (0 < factor <= 1)."""
        if not 0.0 < factor <= 1.0:
            raise ValueError(f"speed factor must be in (0, 1], got {factor}")
        return JointLimits(self.q_min, self.q_max, self.dq_max * factor, self.ddq_max * factor,
                           self.dddq_max * factor, self.tau_max)


def _limits(q_min, q_max, dq, ddq, dddq, tau) -> JointLimits:
    arrs = [np.array(v, dtype=float) for v in (q_min, q_max, dq, ddq, dddq, tau)]
    for a in arrs:
        a.setflags(write=False)
    return JointLimits(*arrs)


#: Franka's published control limits (PANDA_FACTS.md), not the wider URDF <limit> values.
LIMITS = {
    "panda": _limits((-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973),
                     (2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973),
                     (2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61),
                     (15, 7.5, 10, 12.5, 15, 20, 20),
                     (7500, 3750, 5000, 6250, 7500, 10000, 10000),
                     (87, 87, 87, 87, 12, 12, 12)),
    "fr3": _limits((-2.9007, -1.8361, -2.9007, -3.0770, -2.8763, 0.4398, -3.0508),
                   (2.9007, 1.8361, 2.9007, -0.1169, 2.8763, 4.6216, 3.0508),
                   (2.62, 2.62, 2.62, 2.62, 5.26, 4.18, 5.26),
                   (10,) * 7, (5000,) * 7, (87, 87, 87, 87, 12, 12, 12)),
}


def limits_for(model: str) -> JointLimits:
    """The official limits of ``model`` ("panda" or "fr3")."""
    try:
        return LIMITS[model]
    except KeyError:
        raise ValueError(f"robot.model = {model!r}: unknown, allowed: {', '.join(LIMITS)}") from None


# ---------------------------------------------------------------------------------------
# homogeneous transforms

def rpy_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """3x3 rotation of URDF rpy (fixed-axis x, then y, then z)."""
    cr, sr, cp, sp, cy, sy = (math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch),
                              math.cos(yaw), math.sin(yaw))
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def transform(xyz=(0.0, 0.0, 0.0), rpy=(0.0, 0.0, 0.0)) -> np.ndarray:
    """4x4 homogeneous transform from a translation (m) and URDF rpy (rad)."""
    t = np.eye(4)
    t[:3, :3] = rpy_matrix(*rpy)
    t[:3, 3] = xyz
    return t


_ORIGINS = np.array([transform(x, r) for x, r in JOINT_ORIGINS])  # (8, 4, 4)


def base_transform(base_xyz_m, base_yaw_rad: float) -> np.ndarray:
    """Lab-from-base transform of the robot base (link0) pose."""
    return transform(tuple(base_xyz_m), (0.0, 0.0, base_yaw_rad))


def forward_kinematics(q: np.ndarray, base: np.ndarray | None = None) -> np.ndarray:
    """Frames of link0..link7 and the flange for one or many configurations.

    Args:
        q: (7,) or (N, 7) joint positions, rad.
        base: optional 4x4 lab-from-base transform (default: identity, base frame).
    Returns:
        (9, 4, 4) or (N, 9, 4, 4) transforms, frame k = link k (k=8: flange).
    """
    q = np.asarray(q, dtype=float)
    single = q.ndim == 1
    qs = q[None] if single else q
    n = qs.shape[0]
    out = np.empty((n, 9, 4, 4))
    out[:, 0] = np.eye(4) if base is None else base
    c, s = np.cos(qs), np.sin(qs)
    rz = np.zeros((n, 7, 4, 4))
    rz[:, :, 0, 0] = c
    rz[:, :, 0, 1] = -s
    rz[:, :, 1, 0] = s
    rz[:, :, 1, 1] = c
    rz[:, :, 2, 2] = 1.0
    rz[:, :, 3, 3] = 1.0
    for k in range(7):
        out[:, k + 1] = out[:, k] @ _ORIGINS[k] @ rz[:, k]
    out[:, 8] = out[:, 7] @ _ORIGINS[7]
    return out[0] if single else out


# ---------------------------------------------------------------------------------------
# the holder

def holder_frames(holder: "HolderConfig", sample: "SampleConfig") -> dict[str, np.ndarray]:
    """Frames of the holder in the flange frame (4x4 each).

    ``cylinder``: bottom centre of the POM cylinder, z along the cylinder axis (towards
    the open top); ``sample_centre``: centre of the sample box on the mounting plate, axes
    as ``cylinder`` (this point is put at the isocentre); ``bend``: the curved gripper's
    bend (equal to ``cylinder`` for the straight one), its x axis along the second leg: the
    flange's x turned by ``curved_bend_deg`` about the flange axis.
    """
    if holder.gripper == "straight":
        bend = transform((0.0, 0.0, holder.gripper_length_m))
        cyl = bend.copy()
    else:
        bend = transform((0.0, 0.0, holder.curved_leg1_m), (0.0, 0.0, math.radians(holder.curved_bend_deg)))
        cyl = bend @ transform((holder.curved_leg2_m, 0.0, 0.0), (0.0, math.pi / 2, 0.0))
    centre = cyl @ transform((0.0, 0.0, sample.plate_height_m + sample.size_m[2] / 2))
    return {"bend": bend, "cylinder": cyl, "sample_centre": centre}


def helix_points(holder: "HolderConfig") -> np.ndarray:
    """(n, 3) centres of the aluminium spheres in the cylinder frame, m."""
    z = np.linspace(holder.helix_z_start_m, holder.helix_z_end_m, holder.sphere_count)
    a = holder.helix_rate_rad_per_m * z + holder.helix_phase_rad
    return np.stack([holder.helix_radius_m * np.cos(a), holder.helix_radius_m * np.sin(a), z], axis=1)


# ---------------------------------------------------------------------------------------
# the box's internal collision model: capsules (p0, p1 in the link frame, radius), m

#: Capsules enclosing the Panda links: per link the smallest capsule (Nelder-Mead on its
#: volume; two capsules on k-means clusters where that was not 20 % smaller) around every
#: vertex of pybullet_data's visual AND collision meshes of that link, grown by the largest
#: miss plus 1 mm. The visual meshes are the arm's real shape and stand up to 6 cm outside
#: the simplified collision meshes, so enclosing only those would under-state the arm.
#: Coordinates in link k's frame, m. Link 8 is the holder (see holder_capsules).
LINK_CAPSULES: dict[int, tuple[tuple[tuple[float, float, float], tuple[float, float, float], float], ...]] = {
    0: (((-0.0560, 0.0000, 0.0082), (0.0082, 0.0003, 0.0614), 0.1052),),
    1: (((0.0005, 0.0001, -0.1323), (-0.0018, -0.0502, -0.0091), 0.0827),),
    2: (((0.0005, -0.1386, -0.0005), (0.0011, -0.0046, 0.0518), 0.0798),),
    3: (((-0.0142, -0.0074, -0.0927), (0.0853, 0.0437, 0.0027), 0.0709),),
    4: (((-0.0817, 0.0870, -0.0062), (0.0056, -0.0003, 0.0431), 0.0727),),
    5: (((-0.0005, 0.0074, -0.2466), (-0.0004, 0.0640, -0.0009), 0.0698),),
    6: (((0.0278, -0.0042, 0.0075), (0.0784, 0.0059, -0.0031), 0.0806),),
    7: (((-0.0171, -0.0170, 0.0730), (0.0339, 0.0341, 0.0770), 0.0502),),
}


def capsule_frame(p0, p1) -> np.ndarray:
    """4x4 pose of a capsule (centred, along its local z axis, as fcl, pybullet and URDF
    place it) running from p0 to p1 (m, in the parent frame)."""
    p0, p1 = np.asarray(p0, dtype=float), np.asarray(p1, dtype=float)
    axis = p1 - p0
    length = float(np.linalg.norm(axis))
    z = axis / length if length > 1e-12 else np.array([0.0, 0.0, 1.0])
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    t = np.eye(4)
    t[:3, 0], t[:3, 1], t[:3, 2], t[:3, 3] = x, y, z, 0.5 * (p0 + p1)
    return t


def holder_capsules(holder: "HolderConfig", sample: "SampleConfig"):
    """Capsules of the holder (gripper part and cylinder) in the flange frame."""
    fr = holder_frames(holder, sample)
    rg = holder.gripper_diameter_m / 2
    caps: list[tuple[tuple[float, ...], tuple[float, ...], float]] = []
    if holder.gripper == "straight":
        caps.append(((0.0, 0.0, 0.0), (0.0, 0.0, holder.gripper_length_m), rg))
    else:
        caps.append(((0.0, 0.0, 0.0), (0.0, 0.0, holder.curved_leg1_m), rg))
        end = fr["bend"] @ np.array([holder.curved_leg2_m, 0.0, 0.0, 1.0])
        caps.append(((0.0, 0.0, holder.curved_leg1_m), tuple(float(v) for v in end[:3]), rg))
    ro = holder.cylinder_outer_diameter_m / 2
    cyl = fr["cylinder"]
    h = holder.cylinder_height_m
    # the smallest capsule on the axis segment [h/4, 3h/4] that encloses the whole cylinder
    p0 = cyl @ np.array([0.0, 0.0, 0.25 * h, 1.0])
    p1 = cyl @ np.array([0.0, 0.0, 0.75 * h, 1.0])
    caps.append((tuple(p0[:3]), tuple(p1[:3]), math.hypot(ro, 0.25 * h)))
    return tuple(caps)


def holder_primitives(holder: "HolderConfig", sample: "SampleConfig") -> tuple[tuple[str, float, float, np.ndarray], ...]:
    """The holder's solid parts as exact primitives in the flange frame, as the pybullet lab
    builds them: (name, radius m, length m, 4x4 pose of the cylinder's centre, z along its
    axis). The gripper rod (two rods for the curved one, meeting at the bend) and the POM
    cylinder as a solid cylinder of its outer diameter: the plate and the sample sit in its
    bore, below the rim (the config validation keeps them there), so it covers them."""
    fr = holder_frames(holder, sample)
    rg = holder.gripper_diameter_m / 2
    along_x = np.array([[0.0, 0.0, 1.0, 0.0], [0.0, 1.0, 0.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
    out = []
    if holder.gripper == "straight":
        out.append(("gripper", rg, holder.gripper_length_m, transform((0.0, 0.0, holder.gripper_length_m / 2))))
    else:
        out.append(("gripper_leg1", rg, holder.curved_leg1_m, transform((0.0, 0.0, holder.curved_leg1_m / 2))))
        leg2 = fr["bend"] @ transform((holder.curved_leg2_m / 2, 0.0, 0.0)) @ along_x
        out.append(("gripper_leg2", rg, holder.curved_leg2_m, leg2))
    h = holder.cylinder_height_m
    out.append(("cylinder", holder.cylinder_outer_diameter_m / 2, h, fr["cylinder"] @ transform((0.0, 0.0, h / 2))))
    return tuple(out)


#: Link pairs the box never checks against each other: neighbours in the chain, and
#: pairs that the joint limits keep apart (their capsules overlap at every configuration).
SELF_COLLISION_EXCLUDED: frozenset[tuple[int, int]] = frozenset(
    {(i, i + 1) for i in range(8)} | {(0, 2), (1, 3), (2, 4), (3, 5), (4, 6), (5, 7), (6, 8)}
)


def self_collision_pairs() -> tuple[tuple[int, int], ...]:
    """Link index pairs (a < b; 8 = holder) checked by the box."""
    return tuple((a, b) for a in range(9) for b in range(a + 1, 9) if (a, b) not in SELF_COLLISION_EXCLUDED)


def home_rad(scenario: "Scenario") -> np.ndarray:
    """The scenario's home configuration, rad."""
    return np.radians(np.array(scenario.robot.home_deg, dtype=float))
