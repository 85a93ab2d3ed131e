"""The simulated arm's inaccuracy: where the holder truly is, versus what the sensors report.

The joint sensors of the simulated arm report the commanded joint positions, and the
application computes the holder pose from them with the NOMINAL kinematics
(``drivers.robot_model``). The arm itself places the holder with its TRUE kinematics, which
differ by four seeded, constant errors and one pose-dependent one:

* joint offsets: a constant angle added to every joint (encoder zero errors),
  ``sim.joint_offset_std_rad``;
* link lengths: a constant error of every joint origin's translation (8 origins, 3 axes),
  ``sim.link_length_std_m``;
* the holder's seat in the gripper: a rotation about a random axis through the flange and a
  translation, ``sim.mount_rotation_std_rad``, ``sim.mount_translation_std_m``;
* compliance (pose-dependent): each joint sags by ``sim.joint_compliance_rad_per_nm`` times
  the gravity torque it holds in this pose. Gravity torques come from the link masses and
  centres of mass of pybullet_data's ``franka_panda/panda.urdf`` plus the hand and the
  payload (``holder.mass_kg`` at the middle of the holder's cylinder).

Everything is drawn once from ``default_rng([scenario.seed, 0xACC])``: the same seed gives the
same arm. The pybullet lab and the box keep the nominal kinematics (the errors are about a
millimetre, below every collision margin).

Frames and units: lab frame of ``drivers.config``; poses are 4x4 homogeneous transforms, m.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from drivers.config import LabConfig, Payload, SimConfig
from drivers.robot_model import JOINT_ORIGINS, base_transform, holder_frames, transform

GRAVITY_M_S2 = 9.81


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    a = np.asarray(axis, float)
    a = a / np.linalg.norm(a)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k


def urdf_link_inertials() -> tuple[np.ndarray, np.ndarray]:
    """Masses (kg) and centres of mass (m, in the link's frame) of panda_link1..7 and of the
    hand (expressed in the flange frame, link8 = panda_link8) from pybullet_data's panda.urdf.

    Returns:
        masses (8,), coms (8, 3): entries 0..6 for links 1..7, entry 7 for the hand.
    """
    import pybullet_data

    root = ET.parse(Path(pybullet_data.getDataPath()) / "franka_panda" / "panda.urdf").getroot()
    inertial = {}
    for link in root.iter("link"):
        el = link.find("inertial")
        if el is None:
            continue
        mass_el = el.find("mass")
        value = None if mass_el is None else mass_el.get("value")
        if value is None:
            raise ValueError(f"panda.urdf: link {link.get('name')!r} has an <inertial> without <mass value=...>")
        mass = float(value)
        origin = el.find("origin")
        xyz = np.zeros(3) if origin is None else np.array([float(v) for v in origin.get("xyz", "0 0 0").split()])
        inertial[link.get("name")] = (mass, xyz)
    masses, coms = np.zeros(8), np.zeros((8, 3))
    for k in range(7):
        masses[k], coms[k] = inertial[f"panda_link{k + 1}"]
    if "panda_hand" in inertial:
        # the hand's COM lies on the flange axis (0, 0, 0.04): the hand joint's rotation about z
        # does not move it
        masses[7], coms[7] = inertial["panda_hand"]
    return masses, coms


@dataclass(frozen=True)
class ArmErrorModel:
    """The true kinematics of one simulated arm (see the module docstring).

    Attributes:
        joint_offsets_rad: (7,) constant joint angle errors.
        origins: (8, 4, 4) true joint origin transforms (nominal translations plus errors).
        mount: 4x4 flange-from-flange error of the holder's seat (applied before the holder).
        compliance_rad_per_nm: (7,) joint compliance.
        masses_kg: (9,) links 1..7, hand, payload.
        coms_local_m: (9, 3) their centres of mass in link 1..7 / flange frames.
        base: 4x4 lab-from-base.
        flange_from_cylinder: 4x4 flange-from-cylinder of the holder (nominal).
    """

    joint_offsets_rad: np.ndarray
    origins: np.ndarray
    mount: np.ndarray
    compliance_rad_per_nm: np.ndarray
    masses_kg: np.ndarray
    coms_local_m: np.ndarray
    base: np.ndarray
    flange_from_cylinder: np.ndarray

    @classmethod
    def seeded(cls, sim: SimConfig, lab: LabConfig, payload: Payload, seed: int) -> "ArmErrorModel":
        """The seeded error model of one simulated arm: the ``[sim]`` section's error sizes, the
        robot base of the ``[lab]`` section, the payload (holder frames and mass), ``seed``."""
        rng = np.random.default_rng([int(seed), 0xACC])
        offsets = rng.normal(0.0, sim.joint_offset_std_rad, 7) if sim.joint_offset_std_rad > 0 else np.zeros(7)
        origins = np.array([transform(x, r) for x, r in JOINT_ORIGINS])
        if sim.link_length_std_m > 0:
            origins[:, :3, 3] += rng.normal(0.0, sim.link_length_std_m, (8, 3))
        mount = np.eye(4)
        axis = rng.normal(size=3)
        angle = rng.normal(0.0, sim.mount_rotation_std_rad) if sim.mount_rotation_std_rad > 0 else 0.0
        mount[:3, :3] = _axis_angle(axis, angle)
        if sim.mount_translation_std_m > 0:
            mount[:3, 3] = rng.normal(0.0, sim.mount_translation_std_m, 3)
        frames = holder_frames(payload.holder, payload.sample)
        cyl = frames["cylinder"]
        link_m, link_c = urdf_link_inertials()
        payload_com = (cyl @ np.array([0.0, 0.0, payload.holder.cylinder_height_m / 2, 1.0]))[:3]
        masses = np.concatenate([link_m, [payload.holder.mass_kg]])
        coms = np.vstack([link_c, payload_com])
        base = base_transform(lab.robot_base_xyz_m, math.radians(lab.robot_base_yaw_deg))
        return cls(offsets, origins, mount, np.asarray(sim.joint_compliance_rad_per_nm, float), masses, coms,
                   base, cyl)

    def _frames(self, q: np.ndarray, origins: np.ndarray) -> np.ndarray:
        """(9, 4, 4) lab frames of link0..7 and the flange for joint angles ``q`` (rad)."""
        out = np.empty((9, 4, 4))
        out[0] = self.base
        for k in range(7):
            c, s = math.cos(q[k]), math.sin(q[k])
            rz = np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])
            out[k + 1] = out[k] @ origins[k] @ rz
        out[8] = out[7] @ origins[7]
        return out

    def gravity_torque_nm(self, q: np.ndarray) -> np.ndarray:
        """(7,) torques (Nm) the joints hold against gravity at ``q`` (true kinematics): the
        derivative of the potential energy by each joint angle. Gravity is lab -z."""
        frames = self._frames(np.asarray(q, float) + self.joint_offsets_rad, self.origins)
        # centres of mass in the lab: links 1..7 in their frames, hand and payload in the flange
        hosts = list(range(1, 8)) + [8, 8]
        com = np.array([(frames[h] @ np.append(c, 1.0))[:3] for h, c in zip(hosts, self.coms_local_m, strict=True)])
        weight = self.masses_kg[:, None] * np.array([0.0, 0.0, -GRAVITY_M_S2])  # force (N) on each COM
        tau = np.zeros(7)
        for j in range(7):
            z, p = frames[j + 1][:3, 2], frames[j + 1][:3, 3]
            moved = np.array(hosts) >= j + 1  # bodies beyond joint j
            lever = com[moved] - p
            # hold torque = -(moment of the weights about the joint axis)
            tau[j] = -np.sum(np.cross(lever, weight[moved]) @ z)
        return tau

    def true_joint_angles(self, q: np.ndarray) -> np.ndarray:
        """(7,) the joints' true angles (rad) when the sensors read ``q``: offset plus sag."""
        q = np.asarray(q, float)
        return q + self.joint_offsets_rad - self.compliance_rad_per_nm * self.gravity_torque_nm(q)

    def true_flange_pose(self, q: np.ndarray) -> np.ndarray:
        """4x4 lab-from-flange where the arm truly is when its sensors read ``q`` (rad)."""
        return self._frames(self.true_joint_angles(q), self.origins)[8]

    def true_cylinder_pose(self, q: np.ndarray) -> np.ndarray:
        """4x4 lab-from-cylinder (the holder's cylinder frame) truly, at sensor reading ``q``."""
        return self.true_flange_pose(q) @ self.mount @ self.flange_from_cylinder


def pose_difference(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """(translation m, rotation rad) between two 4x4 poses."""
    d = np.linalg.inv(a) @ b
    cos = np.clip((np.trace(d[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.linalg.norm(a[:3, 3] - b[:3, 3])), float(math.acos(cos))
