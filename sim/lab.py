"""The pybullet model of the lab: the Panda with the sample holder, and the static lab objects.

Frames and units. Everything is in the lab frame of ``drivers.config``: origin at the
isocentre, x along the central ray from the source to the detector, z up; lengths in m,
joint angles in rad (the config's degrees are converted here). Link numbers follow
``drivers.robot_model``: 0 = base (link0), 1..7 = link1..link7, 8 = flange (panda_link8);
in distance and contact results 8 also stands for every holder link, which is rigidly
fixed to the flange.

Each ``Lab`` owns its own ``BulletClient`` (DIRECT unless a GUI is asked for) and its own
temporary directory holding the generated URDF, so several labs can live in one process
without sharing any pybullet state.

The arm is pybullet_data's ``franka_panda/panda.urdf`` with the hand and fingers removed,
the official joint limits of ``limits_for(robot.model)`` applied (the file's own
``<limit>`` values are 0.0698 rad wider), and the holder appended to the flange as fixed
links of primitive shapes built from ``holder_frames``. The arm links collide as their
exact convex pieces (``drivers.link_geometry``: the convex hulls of the meshes the URDF
draws, links 1..4 in two pieces and link 5 in three). pybullet pads mesh shapes by a
1 mm collision margin; the distance queries add it back, so distances, penetrations and
contact points are those of the hulls themselves (to Bullet's GJK accuracy: within 1e-4 m
for 99 % of link pairs, at worst about 3e-4 m).
"""

from __future__ import annotations

import math
import os
import tempfile
from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np
import pybullet
from pybullet_utils.bullet_client import BulletClient

from drivers.config import LabConfig, Payload, RobotConfig
from drivers.lab_geometry import static_boxes
from sim.lab_urdf import ARM_JOINTS, COLOURS, FLANGE, HOLDER_PREFIX, build_urdf, matrix_from_pose

@dataclass(frozen=True, eq=False)
class Contact:
    """One penetrating closest point between the arm and an obstacle (lab frame).

    Attributes:
        link: our link number, 1..7, or 8 for the flange and every holder link.
        point_on_arm_m: (3,) the deepest point on the arm's surface, m, lab frame.
        normal: (3,) unit vector from the obstacle into the arm: the direction in which
            the obstacle pushes the arm (pybullet's contactNormalOnB with the arm as A).
        penetration_m: penetration depth, m, > 0.
        obstacle: name of the obstacle body (a key of ``Lab.obstacles``).
    """

    link: int
    point_on_arm_m: np.ndarray
    normal: np.ndarray
    penetration_m: float
    obstacle: str


class Lab:
    """The lab in pybullet: the arm with its holder plus named obstacle bodies.

    Attributes:
        lab_cfg, robot_cfg, payload: the sections it was built from.
        client: this lab's own ``BulletClient``.
        arm_id: pybullet body id of the arm.
        joint_indices: pybullet joint indices of J1..J7.
        link_index: our link number (0 = base, 1..7, 8 = flange) -> pybullet link index
            (-1 for the base).
        holder_link_indices: pybullet link indices of the holder links (fixed on the flange).
        urdf_path: the generated URDF (exists until ``close``).
        obstacles: obstacle name -> pybullet body id: the static lab objects ``table``,
            ``source_housing``, ``detector_housing``, ``floor``, ``wall_x_minus``,
            ``wall_x_plus``, ``wall_y_minus``, ``wall_y_plus``, and anything added with
            ``add_box``/``add_cylinder``.
        version: bumped by every change of the obstacle set or of an obstacle's pose, so
            callers can invalidate cached distances.
        base_frame: (4, 4) lab-from-link0 transform of the robot base (from pybullet).
    """

    def __init__(self, lab: Optional[LabConfig] = None, robot: Optional[RobotConfig] = None,
                 payload: Optional[Payload] = None, gui: bool = False) -> None:
        """Build the lab (defaults: the schema's defaults).

        Args:
            lab: the ``[lab]`` section (table, housings, hutch, robot base).
            robot: the ``[robot]`` section (the model's joint limits, the home configuration).
            payload: the holder and sample on the flange.
            gui: True opens the pybullet GUI, False (default) runs DIRECT.
        """
        self.lab_cfg = lab if lab is not None else LabConfig()
        self.robot_cfg = robot if robot is not None else RobotConfig()
        self.payload = payload if payload is not None else Payload()
        use_gui = bool(gui)
        self._closed = True
        self._tmp = tempfile.TemporaryDirectory(prefix="hil_lab_")
        self.client = BulletClient(connection_mode=pybullet.GUI if use_gui else pybullet.DIRECT)
        self._closed = False
        self.gui = use_gui
        self.version = 0
        self.obstacles: dict[str, int] = {}
        c = self.client
        if use_gui:
            c.configureDebugVisualizer(c.COV_ENABLE_RENDERING, 0)

        lab = self.lab_cfg
        self.urdf_path = os.path.join(self._tmp.name, "panda_ct.urdf")
        build_urdf(self.robot_cfg, self.payload, self.urdf_path)
        yaw = math.radians(lab.robot_base_yaw_deg)
        self.arm_id: int = c.loadURDF(self.urdf_path, basePosition=list(lab.robot_base_xyz_m),
                                      baseOrientation=c.getQuaternionFromEuler((0.0, 0.0, yaw)),
                                      useFixedBase=True, flags=pybullet.URDF_USE_IMPLICIT_CYLINDER)

        by_link_name: dict[str, int] = {}
        by_joint_name: dict[str, int] = {}
        for j in range(c.getNumJoints(self.arm_id)):
            info = c.getJointInfo(self.arm_id, j)
            by_joint_name[info[1].decode()] = j
            by_link_name[info[12].decode()] = j  # a joint's child link has the joint's index
        self.joint_indices: tuple[int, ...] = tuple(by_joint_name[n] for n in ARM_JOINTS)
        self.link_index: dict[int, int] = {0: -1}
        for k in range(1, 9):
            self.link_index[k] = by_link_name[f"panda_link{k}"]
        self.holder_link_indices: tuple[int, ...] = tuple(
            sorted(i for n, i in by_link_name.items() if n.startswith(HOLDER_PREFIX)))
        self.holder_link_names: dict[str, int] = {
            n: i for n, i in by_link_name.items() if n.startswith(HOLDER_PREFIX)}
        # pybullet link index -> our number; holder links count as the flange (8)
        self._ours: dict[int, int] = {v: k for k, v in self.link_index.items()}
        for i in self.holder_link_indices:
            self._ours[i] = FLANGE
        self._frame_links = [self.link_index[k] for k in range(1, 9)]
        # pybullet pads every mesh collision shape by the URDF importer's collision margin
        # (1 mm), and changeDynamics cannot change a link's margin: the arm links' closest
        # points come back that much short of the hulls'. Signed distance is exactly
        # additive under such padding, so the queries add it back (the holder's primitive
        # shapes carry their margin inside and need nothing).
        self._pad: dict[int, float] = {
            self.link_index[k]: float(c.getDynamicsInfo(self.arm_id, self.link_index[k])[11]) for k in range(8)}
        self.base_frame = self._base_frame()

        self._build_static()
        if use_gui:
            c.configureDebugVisualizer(c.COV_ENABLE_RENDERING, 1)
            c.resetDebugVisualizerCamera(cameraDistance=2.2, cameraYaw=40.0, cameraPitch=-25.0,
                                         cameraTargetPosition=[0.0, -0.2, -0.1])
        self.set_joint_positions(np.radians(np.asarray(self.robot_cfg.home_deg, dtype=float)))

    # ------------------------------------------------------------------ building
    def _base_frame(self) -> np.ndarray:
        """Lab-from-link0 transform: pybullet's base pose is its inertial frame; undo it
        (in numpy: pybullet's own transform helpers work in single precision)."""
        c = self.client
        pos, orn = c.getBasePositionAndOrientation(self.arm_id)
        dyn = c.getDynamicsInfo(self.arm_id, -1)
        return matrix_from_pose(pos, orn) @ np.linalg.inv(matrix_from_pose(dyn[3], dyn[4]))

    def _make_body(self, collision: int, visual: int, position_m: Sequence[float],
                   orientation_xyzw: Sequence[float]) -> int:
        return self.client.createMultiBody(baseMass=0.0, baseCollisionShapeIndex=collision,
                                           baseVisualShapeIndex=visual, basePosition=list(position_m),
                                           baseOrientation=list(orientation_xyzw))

    def _static_box(self, name: str, size_m: Sequence[float], centre_m: Sequence[float], colour: str) -> None:
        half = [s / 2 for s in size_m]
        self._add_box(name, half, centre_m, (0.0, 0.0, 0.0, 1.0), COLOURS[colour])

    def _build_static(self) -> None:
        """The optical table, source and detector housings, hutch floor and walls."""
        for box in static_boxes(self.lab_cfg):
            colour = "wall" if box.name.startswith("wall") else box.name
            self._static_box(box.name, box.size_m, box.centre_m, colour)

    # ------------------------------------------------------------------ obstacles
    def _check_new(self, name: str) -> None:
        self._check_open()
        if name in self.obstacles:
            raise ValueError(f"obstacle {name!r} exists already")

    def _add_box(self, name: str, half_extents_m: Sequence[float], position_m: Sequence[float],
                 orientation_xyzw: Sequence[float], rgba: Sequence[float]) -> int:
        self._check_new(name)
        c = self.client
        half = [float(v) for v in half_extents_m]
        col = c.createCollisionShape(c.GEOM_BOX, halfExtents=half)
        vis = c.createVisualShape(c.GEOM_BOX, halfExtents=half, rgbaColor=list(rgba))
        body = self._make_body(col, vis, position_m, orientation_xyzw)
        self.obstacles[name] = body
        self.version += 1
        return body

    def add_box(self, name: str, half_extents_m: Sequence[float], position_m: Sequence[float],
                orientation_xyzw: Sequence[float] = (0.0, 0.0, 0.0, 1.0),
                rgba: Sequence[float] = COLOURS["user"]) -> int:
        """Add a static box obstacle; returns its body id.

        Args:
            name: unique obstacle name (ValueError if taken).
            half_extents_m: (3,) half sizes along the box axes, m.
            position_m: (3,) box centre, m, lab frame.
            orientation_xyzw: box orientation quaternion (x, y, z, w), lab frame.
            rgba: display colour.
        """
        return self._add_box(name, half_extents_m, position_m, orientation_xyzw, rgba)

    def add_cylinder(self, name: str, radius_m: float, length_m: float, position_m: Sequence[float],
                     orientation_xyzw: Sequence[float] = (0.0, 0.0, 0.0, 1.0),
                     rgba: Sequence[float] = COLOURS["user"]) -> int:
        """Add a static cylinder obstacle (e.g. a thin rod); returns its body id.

        Args:
            name: unique obstacle name (ValueError if taken).
            radius_m: radius, m.
            length_m: length along the cylinder's local z axis, m.
            position_m: (3,) cylinder centre (mid-length on the axis), m, lab frame.
            orientation_xyzw: orientation quaternion (x, y, z, w) of the local frame, lab frame.
            rgba: display colour.
        """
        self._check_new(name)
        c = self.client
        col = c.createCollisionShape(c.GEOM_CYLINDER, radius=float(radius_m), height=float(length_m))
        vis = c.createVisualShape(c.GEOM_CYLINDER, radius=float(radius_m), length=float(length_m),
                                  rgbaColor=list(rgba))
        body = self._make_body(col, vis, position_m, orientation_xyzw)
        self.obstacles[name] = body
        self.version += 1
        return body

    def _body(self, name: str) -> int:
        self._check_open()
        try:
            return self.obstacles[name]
        except KeyError:
            raise KeyError(f"no obstacle {name!r}; have: {', '.join(self.obstacles)}") from None

    def move_body(self, name: str, position_m: Sequence[float],
                  orientation_xyzw: Sequence[float] = (0.0, 0.0, 0.0, 1.0)) -> None:
        """Put obstacle ``name`` at a new pose (centre position m, quaternion xyzw; lab frame)."""
        self.client.resetBasePositionAndOrientation(self._body(name), list(position_m), list(orientation_xyzw))
        self.version += 1

    def remove_body(self, name: str) -> None:
        """Remove obstacle ``name`` from the lab (any obstacle, static ones included)."""
        body = self._body(name)
        self.client.removeBody(body)
        del self.obstacles[name]
        self.version += 1

    # ------------------------------------------------------------------ the arm
    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError("this Lab is closed")

    def set_joint_positions(self, q: Sequence[float] | np.ndarray) -> None:
        """Set J1..J7 to ``q`` (7,), rad, instantly (zero velocity); no limit check."""
        self._check_open()
        q = np.asarray(q, dtype=float).reshape(-1)
        if q.shape != (7,):
            raise ValueError(f"expected 7 joint positions, got shape {q.shape}")
        self.client.resetJointStatesMultiDof(self.arm_id, list(self.joint_indices), [[float(v)] for v in q])

    def joint_positions(self) -> np.ndarray:
        """The current J1..J7 positions, rad, (7,)."""
        self._check_open()
        return np.array([s[0] for s in self.client.getJointStates(self.arm_id, list(self.joint_indices))])

    def link_frames(self, q: Optional[Sequence[float]] = None) -> np.ndarray:
        """Lab-frame URDF link frames of link0..link7 and the flange, from pybullet.

        Args:
            q: (7,) joint positions, rad; None keeps the current ones.
        Returns:
            (9, 4, 4) lab-from-link transforms; frame k = link k, 8 = flange (panda_link8).
            pybullet reports link states in single precision: frames 1..8 agree with
            ``drivers.robot_model.forward_kinematics`` to about 1e-7 m / 1e-7 rad.
        """
        if q is not None:
            self.set_joint_positions(q)
        self._check_open()
        states = self.client.getLinkStates(self.arm_id, self._frame_links, computeForwardKinematics=1)
        out = np.empty((9, 4, 4))
        out[0] = self.base_frame
        for k, s in enumerate(states, start=1):
            out[k] = matrix_from_pose(s[4], s[5])
        return out

    def holder_link_frame(self, name: str, q: Optional[Sequence[float]] = None) -> np.ndarray:
        """Lab-frame URDF frame (4, 4) of holder link ``name`` (e.g. ``holder_sample``, whose
        frame is holder_frames' ``sample_centre``) at ``q`` (rad; None: current)."""
        if q is not None:
            self.set_joint_positions(q)
        self._check_open()
        s = self.client.getLinkState(self.arm_id, self.holder_link_names[name], computeForwardKinematics=1)
        return matrix_from_pose(s[4], s[5])

    def _closest(self, max_distance_m: float):
        """(obstacle, our link, signed distance m, point on the arm, normal) of pybullet's
        closest points within ``max_distance_m``, corrected for the arm's collision margin
        (distance and point are those of the exact hulls)."""
        c = self.client
        for name, body in self.obstacles.items():
            for pt in c.getClosestPoints(bodyA=self.arm_id, bodyB=body, distance=max_distance_m):
                k = self._ours.get(pt[3], 0)
                if k == 0:  # the base stands on the table: ignored
                    continue
                pad = self._pad.get(pt[3], 0.0)
                normal = np.array(pt[7], dtype=float)  # from the obstacle towards the arm
                n = np.linalg.norm(normal)
                if n > 0:
                    normal /= n
                # the padded surface's point lies ``pad`` from the hull's, towards the obstacle
                point = np.array(pt[5], dtype=float) + pad * normal
                yield name, k, float(pt[8]) + pad, point, normal

    def arm_obstacle_distances(self, q: Sequence[float], max_distance_m: float) -> np.ndarray:
        """Smallest signed distance of each link to any obstacle, capped.

        Args:
            q: (7,) joint positions, rad (the arm is left there).
            max_distance_m: cap and search radius, m (> 0 recommended).
        Returns:
            (9,) distances, m; index k = link k for 1..7, 8 = flange and holder together;
            negative = penetration depth; index 0 (the base) is +inf, it is never checked.
        """
        self.set_joint_positions(q)
        cap = float(max_distance_m)
        out = np.full(9, cap)
        out[0] = np.inf
        for _, k, d, _, _ in self._closest(cap):
            if d < out[k]:
                out[k] = d
        return out

    def arm_contacts(self, q: Sequence[float]) -> list[Contact]:
        """Every penetrating closest point between the arm (links 1..7, 8 = flange and
        holder) and the obstacles at ``q`` (rad; the arm is left there). The base is ignored."""
        self.set_joint_positions(q)
        out: list[Contact] = []
        for name, k, d, point, normal in self._closest(0.0):
            if d >= 0.0:
                continue
            point.setflags(write=False)
            normal.setflags(write=False)
            out.append(Contact(link=k, point_on_arm_m=point, normal=normal, penetration_m=-float(d), obstacle=name))
        return out

    # ------------------------------------------------------------------ life cycle
    @property
    def closed(self) -> bool:
        """True once ``close`` has run."""
        return self._closed

    def close(self) -> None:
        """Disconnect the pybullet client and delete the URDF directory; idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            self.client.disconnect()
        except pybullet.error:  # pragma: no cover - already gone (e.g. GUI window closed)
            pass
        self._tmp.cleanup()

    def __enter__(self) -> "Lab":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:  # pragma: no cover - best effort at interpreter exit
        try:
            self.close()
        except Exception:
            pass
