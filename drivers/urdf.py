"""The one URDF writer of the arm with its payload (the holder and the sample).

Two consumers, one text: the application's kinematics (pinocchio in ``hil.planning.ik``,
placeholder inertials) and the FCI emulator's
GetRobotModel answer (``sim.fci.description.franka_urdf``, libfranka's naming and tags,
the simulated lab's stock inertials passed in as data: ``drivers`` never imports ``sim`` or
pybullet). Both have the same kinematics: ``JOINT_ORIGINS``, the official limits of
``limits_for(model)``, fixed frames ``holder_cylinder`` and ``sample_centre`` of
``holder_frames`` on the flange. Lengths in m, angles in rad, masses in kg, numbers written
with full double precision.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Iterable, Mapping, Optional

import numpy as np

from drivers.robot_model import JOINT_ORIGINS, holder_frames, limits_for

if TYPE_CHECKING:  # pragma: no cover
    from drivers.config_schema import Payload

#: One link's inertial: mass (kg), centre of mass (m, link frame), inertia
#: (ixx, iyy, izz, ixy, ixz, iyz; kg m^2, about the centre of mass, link axes).
Inertial = tuple[float, tuple[float, ...], tuple[float, ...]]

#: The placeholder inertial of a link without data (kinematics only, not for dynamics).
PLACEHOLDER_INERTIAL: Inertial = (0.1, (0.0, 0.0, 0.0), (1e-3, 1e-3, 1e-3, 0.0, 0.0, 0.0))


def urdf_rpy(r: np.ndarray) -> tuple[float, float, float]:
    """URDF roll, pitch, yaw of a rotation matrix (R = Rz(yaw) Ry(pitch) Rx(roll)); at
    pitch = +-pi/2 (the gimbal case) yaw is set to 0."""
    if abs(r[2, 0]) < 1.0 - 1e-12:
        return (math.atan2(r[2, 1], r[2, 2]), math.asin(-r[2, 0]), math.atan2(r[1, 0], r[0, 0]))
    if r[2, 0] < 0.0:  # pitch +pi/2: R = [[0, s, c], [0, c, -s], [-1, 0, 0]]
        return (math.atan2(r[0, 1], r[1, 1]), math.pi / 2, 0.0)
    return (math.atan2(-r[0, 1], r[1, 1]), -math.pi / 2, 0.0)


def arm_urdf(model: str, payload: "Payload", inertials: Optional[Mapping[int, Inertial]] = None, *,
             libfranka: bool = False) -> str:
    """The URDF text of the arm ``model`` ("panda" or "fr3") carrying ``payload``.

    Links link0 (the base, root) .. link8 (the flange); revolute joints joint1..7 with the
    ``JOINT_ORIGINS``, axis z, and ``<limit>`` = the official position, velocity and torque
    limits of ``limits_for(model)`` (not the 0.0698 rad wider values of the stock URDF);
    fixed joint8 to the flange, and fixed joints from link8 to the frames ``holder_cylinder``
    and ``sample_centre`` of ``holder_frames(payload.holder, payload.sample)``. The base pose
    in the lab is not in the file (place it with ``drivers.robot_model.base_transform``). No
    meshes, no collision geometry.

    Args:
        model: the robot model, ``robot.model`` of the scenario.
        payload: the holder and the sample (``Scenario.payload``).
        inertials: link index (0..8) -> ``Inertial``; a link not in it gets no
            ``<inertial>``. None: every link 0..8 gets ``PLACEHOLDER_INERTIAL``.
        libfranka: False (kinematics, Franka's stock naming): links ``panda_link<k>``, joints
            ``panda_joint<k>``, frame joints ``<frame>_joint``. True (the shape libfranka 0.21
            needs, served by the FCI emulator): links ``link<k>``, joints ``joint<k>``, frame
            joints ``<frame>_fixed``, and each revolute joint has Franka's
            ``<position_based_velocity_limits velocity_offset="0" deceleration_limit=...>``
            (ASSUMPTION: deceleration_limit = the joint's acceleration limit, rad/s^2).
    """
    lim = limits_for(model)
    frames = holder_frames(payload.holder, payload.sample)
    if inertials is None:
        inertials = {k: PLACEHOLDER_INERTIAL for k in range(9)}
    prefix = "" if libfranka else "panda_"
    frame_joint = "_fixed" if libfranka else "_joint"

    def num(v: float) -> str:
        return repr(float(v)) if v != 0.0 else "0"

    def vec(vs: Iterable[float]) -> str:
        return " ".join(num(v) for v in vs)

    def link(k: int) -> str:
        name = f"{prefix}link{k}"
        if k not in inertials:
            return f'  <link name="{name}"/>'
        mass, com, (ixx, iyy, izz, ixy, ixz, iyz) = inertials[k]
        return (f'  <link name="{name}">\n'
                f'    <inertial><origin xyz="{vec(com)}" rpy="0 0 0"/><mass value="{num(mass)}"/>'
                f'<inertia ixx="{num(ixx)}" ixy="{num(ixy)}" ixz="{num(ixz)}" iyy="{num(iyy)}" '
                f'iyz="{num(iyz)}" izz="{num(izz)}"/></inertial>\n'
                '  </link>')

    def origin(xyz: Iterable[float], rpy: Iterable[float]) -> str:
        return f'<origin xyz="{vec(xyz)}" rpy="{vec(rpy)}"/>'

    out = ['<?xml version="1.0"?>', f'<robot name="panda_ct_{model}">']
    out += [link(k) for k in range(9)]
    for k in range(7):
        xyz, rpy = JOINT_ORIGINS[k]
        pbv = (f'    <position_based_velocity_limits velocity_offset="0" '
               f'deceleration_limit="{num(lim.ddq_max[k])}"/>\n' if libfranka else '')
        out.append(
            f'  <joint name="{prefix}joint{k + 1}" type="revolute">\n'
            f'    <parent link="{prefix}link{k}"/><child link="{prefix}link{k + 1}"/>\n'
            f'    {origin(xyz, rpy)}<axis xyz="0 0 1"/>\n'
            f'    <limit lower="{num(lim.q_min[k])}" upper="{num(lim.q_max[k])}" '
            f'velocity="{num(lim.dq_max[k])}" effort="{num(lim.tau_max[k])}"/>\n'
            f'{pbv}'
            '  </joint>')
    xyz, rpy = JOINT_ORIGINS[7]
    out.append(f'  <joint name="{prefix}joint8" type="fixed">\n'
               f'    <parent link="{prefix}link7"/><child link="{prefix}link8"/>\n'
               f'    {origin(xyz, rpy)}\n  </joint>')
    for name, key in (("holder_cylinder", "cylinder"), ("sample_centre", "sample_centre")):
        t = frames[key]
        out.append(f'  <link name="{name}"/>')
        out.append(f'  <joint name="{name}{frame_joint}" type="fixed">\n'
                   f'    <parent link="{prefix}link8"/><child link="{name}"/>\n'
                   f'    {origin(t[:3, 3], urdf_rpy(t[:3, :3]))}\n  </joint>')
    out.append("</robot>")
    return "\n".join(out) + "\n"
