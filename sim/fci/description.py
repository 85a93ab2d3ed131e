"""The robot description the FCI server serves and computes with: the URDF of
GetRobotModel (``franka_urdf``: ``drivers.urdf.arm_urdf`` with pybullet_data's Panda
inertials), the holder as the box's end effector (``EndEffector``) and the pinocchio model
of the served URDF for the state's Cartesian fields and gravity torque (``_Kinematics``)."""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass

import numpy as np

from drivers.config import Scenario
from drivers.robot_model import holder_frames
from drivers.urdf import PLACEHOLDER_INERTIAL, Inertial, arm_urdf


def _stock_inertials() -> dict[int, Inertial]:
    """Mass (kg), centre of mass (m, link frame) and inertia (ixx iyy izz ixy ixz iyz, kg m^2)
    of link0..link7 from pybullet_data's Panda URDF, the arm the simulated lab uses. Links
    without data get 0.1 kg and 1e-3 kg m^2 (a placeholder, ``drivers.urdf.PLACEHOLDER_INERTIAL``,
    as in ``drivers.urdf.PLACEHOLDER_INERTIAL``)."""
    out: dict[int, Inertial] = {}
    try:
        import pybullet_data

        root = ET.parse(os.path.join(pybullet_data.getDataPath(), "franka_panda", "panda.urdf")).getroot()
        for link in root.iter("link"):
            name = link.get("name", "")
            inertial = link.find("inertial")
            if not name.startswith("panda_link") or inertial is None:
                continue
            k = int(name[len("panda_link"):])
            if not 0 <= k <= 7:
                continue
            mass_el, ine = inertial.find("mass"), inertial.find("inertia")
            if mass_el is None or ine is None:  # caught below: the placeholders, as for any malformed file
                raise ValueError(f"panda.urdf: {name} has an <inertial> without <mass> or <inertia>")
            mass = float(mass_el.get("value", ""))
            org = inertial.find("origin")
            xyz = tuple(float(v) for v in (org.get("xyz", "0 0 0") if org is not None else "0 0 0").split())
            vals = tuple(float(ine.get(a, "0")) for a in ("ixx", "iyy", "izz", "ixy", "ixz", "iyz"))
            out[k] = (mass, xyz, vals)
    except (ImportError, OSError, ET.ParseError, AttributeError, ValueError, TypeError):
        pass
    for k in range(8):
        out.setdefault(k, PLACEHOLDER_INERTIAL)
    return out


def franka_urdf(scenario: Scenario) -> str:
    """The URDF text the server sends in GetRobotModel, in the shape libfranka needs.

    libfranka 0.21 (Robot constructor and ``load_model``) requires: a ``<robot>`` whose name
    does not start with "tmr" (that marks a mobile robot); links named ``link0`` ..
    ``link8`` (its model looks the flange up as "link8" and does not check the lookup);
    revolute joints whose names contain ``joint1`` .. ``joint7``, each with ``<limit lower
    upper velocity effort>`` and Franka's ``<position_based_velocity_limits velocity_offset
    deceleration_limit>`` (the constructor raises "Missing <position_based_velocity_limits>"
    otherwise). The arm is ours: ``JOINT_ORIGINS``; ``<limit>`` = the official limits of
    ``limits_for(scenario.robot.model)`` (rad, rad/s, Nm). ASSUMPTION: the position based
    velocity limit has velocity_offset 0 and deceleration_limit = the joint's acceleration
    limit (rad/s^2), i.e. the joint may move only as fast as it can still stop before its
    position limit. Inertials are pybullet_data's Panda values (the simulated lab's arm);
    link8 carries none (libfranka adds m_ee + m_load of the state there). Fixed child links
    ``holder_cylinder`` and ``sample_centre`` of link8 mark the holder frames. Lengths in m,
    angles in rad. Written by ``drivers.urdf.arm_urdf`` (``libfranka=True``), the writer of
    the application's kinematic model too: the same kinematics.
    """
    return arm_urdf(scenario.robot.model, scenario.payload, _stock_inertials(), libfranka=True)


@dataclass(frozen=True)
class EndEffector:
    """The holder as the box's end effector: F_T_NE (4x4, flange to the sample centre, m),
    mass m_ee (kg), centre of mass F_x_Cee (m, flange frame), inertia I_ee about it (3x3,
    kg m^2, flange axes): the POM cylinder as a hollow cylinder carrying all the mass."""

    F_T_NE: np.ndarray
    m_ee: float
    F_x_Cee: np.ndarray
    I_ee: np.ndarray

    @classmethod
    def of(cls, scenario: Scenario) -> "EndEffector":
        h = scenario.holder
        fr = holder_frames(h, scenario.sample)
        cyl = fr["cylinder"]
        com = (cyl @ np.array([0.0, 0.0, h.cylinder_height_m / 2, 1.0]))[:3]
        m = h.mass_kg
        ro, ri = h.cylinder_outer_diameter_m / 2, h.cylinder_inner_diameter_m / 2
        izz = 0.5 * m * (ro * ro + ri * ri)
        ixx = m / 12.0 * (3 * (ro * ro + ri * ri) + h.cylinder_height_m ** 2)
        r = cyl[:3, :3]
        inertia = r @ np.diag([ixx, ixx, izz]) @ r.T
        return cls(fr["sample_centre"].copy(), float(m), com, inertia)


class _Kinematics:
    """Pinocchio model of the served URDF (plus the holder's inertia) for the state's
    Cartesian fields and the gravity torque. Frames: O = link0 (base)."""

    def __init__(self, urdf: str, ee: EndEffector):
        import pinocchio as pin

        self.pin = pin
        model = pin.buildModelFromXML(urdf)
        f8 = model.getFrameId("link8")
        if f8 >= model.nframes:
            raise RuntimeError("served URDF has no link8")  # a bug in franka_urdf
        parent = int(model.frames[f8].parentJoint)
        place8 = pin.SE3(model.frames[f8].placement)  # a copy: addFrame reallocates model.frames
        holder = pin.Inertia(ee.m_ee, ee.F_x_Cee, ee.I_ee)
        model.inertias[parent] = model.inertias[parent] + place8.act(holder)
        self.f8 = f8
        self.ee = model.addFrame(pin.Frame("fci_ee", parent, f8, place8, pin.FrameType.OP_FRAME))
        self.k = model.addFrame(pin.Frame("fci_k", parent, f8, place8, pin.FrameType.OP_FRAME))
        self.model = model
        self.data = model.createData()
        self.place8 = place8

    def set_frames(self, F_T_EE: np.ndarray, EE_T_K: np.ndarray) -> None:
        """Place the EE and K frames (4x4 transforms from the flange and from EE, m)."""
        pin = self.pin
        self.model.frames[self.ee].placement = self.place8 * pin.SE3(F_T_EE)
        self.model.frames[self.k].placement = self.place8 * pin.SE3(F_T_EE @ EE_T_K)

    def poses(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(O_T_EE, O_T_K), 4x4, at joint positions q (rad)."""
        pin = self.pin
        pin.framesForwardKinematics(self.model, self.data, q)
        return self.data.oMf[self.ee].homogeneous.copy(), self.data.oMf[self.k].homogeneous.copy()

    def jacobians(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(J_EE, J_K): 6x7 Jacobians of the EE and K frames in base-aligned axes (linear
        m/rad first, then angular)."""
        pin = self.pin
        pin.computeJointJacobians(self.model, self.data, q)
        pin.updateFramePlacements(self.model, self.data)
        rf = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        return (pin.getFrameJacobian(self.model, self.data, self.ee, rf).copy(),
                pin.getFrameJacobian(self.model, self.data, self.k, rf).copy())

    def poses_and_jacobians(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(O_T_EE, O_T_K, J_EE, J_K) at q (rad) from one pass of the kinematics (what
        ``poses`` and ``jacobians`` give, for the 1 kHz state)."""
        pin = self.pin
        pin.computeJointJacobians(self.model, self.data, q)
        pin.updateFramePlacements(self.model, self.data)
        rf = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        return (self.data.oMf[self.ee].homogeneous.copy(), self.data.oMf[self.k].homogeneous.copy(),
                pin.getFrameJacobian(self.model, self.data, self.ee, rf),
                pin.getFrameJacobian(self.model, self.data, self.k, rf))

    def gravity(self, q: np.ndarray) -> np.ndarray:
        """Gravity torque (Nm) of arm and holder at q (rad), gravity -9.81 m/s^2 along O's z."""
        return np.array(self.pin.computeGeneralizedGravity(self.model, self.data, q))
