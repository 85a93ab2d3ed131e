"""Inverse kinematics of a way-point: put the sample centre at the isocentre, viewed along d.

Frames and units. Everything is in the lab frame (``drivers.config``: origin at the
isocentre, x along the central ray from the source to the detector, z up), lengths in m,
angles in rad, joint positions (7,) in rad ordered J1..J7. The sample frame is the holder's
``sample_centre`` (z along the holder axis); a way-point is a view direction ``d`` in that
frame, reached when the lab-from-sample rotation R has ``R @ d = e_x`` (see
``hil.planning.sampling``), with the roll about the beam axis free.

The arm is a pinocchio model of ``drivers.urdf.arm_urdf`` (placeholder inertials), its base placed at
``lab.robot_base_xyz_m`` / ``lab.robot_base_yaw_deg``, so ``data.oMf`` and ``data.oMi`` are
lab-frame poses. ``solve`` is a 6-D closed-loop IK (Levenberg-Marquardt damped least
squares on the SE(3) log error in the sample frame, exact with ``Jlog6``); joints are kept
inside the official limits shrunk by ``limit_margin_rad`` (never the URDF's wider values).
``candidates`` collects several diverse solutions of one way-point over rolls and seeds.
"""

from __future__ import annotations

import math
from typing import Callable, Optional, Sequence

import numpy as np
import pinocchio as pin
from scipy.linalg.lapack import dposv

from drivers.config import LabConfig, Payload, RobotConfig, Scenario
from drivers.robot_model import base_transform, holder_frames, limits_for
from drivers.urdf import arm_urdf
from hil.planning.sampling import lab_from_sample_rotation

#: Solutions closer than this in joint space (Euclidean norm over J1..J7, rad) are one.
DUPLICATE_RAD = 0.05

#: Damped least squares: damping ``DAMP_MIN + DAMP_GAIN * |err|^2`` (err in m and rad), the
#: largest joint move of one step (rad), and the iterations without a 10 % error decrease
#: after which a solve gives up as stalled.
DAMP_MIN = 1e-8
DAMP_GAIN = 1e-2
MAX_STEP_RAD = 0.5
STALL_ITERATIONS = 4


def _rot_x(angle_rad: float) -> np.ndarray:
    """Rotation (3, 3) about x by angle_rad (rad)."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _x_angle(r: np.ndarray) -> float:
    """Angle (rad) of the rotation about x in r (3, 3); exact when r is a rotation about x."""
    return math.atan2(r[2, 1] - r[1, 2], r[1, 1] + r[2, 2])


def _farthest_points(pts: np.ndarray, near: np.ndarray, count: int) -> list[int]:
    """Indices of up to ``count`` rows of pts (N, 7): first the row nearest ``near``, then
    each next the row farthest (Euclidean, rad) from those chosen."""
    chosen = [int(np.argmin(np.linalg.norm(pts - near, axis=1)))]
    dist = np.linalg.norm(pts - pts[chosen[0]], axis=1)
    while len(chosen) < min(count, len(pts)):
        nxt = int(np.argmax(dist))
        chosen.append(nxt)
        dist = np.minimum(dist, np.linalg.norm(pts - pts[nxt], axis=1))
    return chosen


def _spd_solve(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """x with a x = b for a symmetric positive definite (LAPACK dposv: small and fast)."""
    _, x, info = dposv(a, b)
    if info != 0:
        return np.linalg.lstsq(a, b, rcond=None)[0]
    return x


class ArmKinematics:
    """Lab-frame kinematics and IK of the arm with the scenario's holder.

    Args:
        lab: the lab (the robot base pose).
        robot: the robot model (its official limits) and the home configuration.
        payload: the holder and sample (the ``holder_cylinder`` and ``sample_centre`` frames).
        limit_margin_rad: solutions keep this far inside the official position limits
            (rad), so that they are strictly inside.

    Attributes:
        model, data: the pinocchio model (base placed in the lab) and its data.
        flange_id, sample_id: frame ids of ``panda_link8`` and ``sample_centre``.
        q_min, q_max: (7,) official position limits, rad.
        q_lo, q_hi: (7,) the limits shrunk by ``limit_margin_rad``; IK results lie in them.
        base: (4, 4) lab-from-base (link0) transform.

    One instance holds one pinocchio ``data``: use one instance per thread or process.
    """

    def __init__(self, lab: LabConfig, robot: RobotConfig, payload: Payload, limit_margin_rad: float = 1e-3):
        self.lab, self.robot, self.payload = lab, robot, payload
        self.base = base_transform(lab.robot_base_xyz_m, math.radians(lab.robot_base_yaw_deg))
        self.model = pin.buildModelFromXML(arm_urdf(robot.model, payload))
        base = pin.SE3(self.base[:3, :3].copy(), self.base[:3, 3].copy())
        # place the base in the lab: the first joint and every frame fixed to the universe
        self.model.jointPlacements[1] = base * self.model.jointPlacements[1]
        for frame in self.model.frames:
            if frame.parentJoint == 0 and frame.name != "universe":
                frame.placement = base * frame.placement
        self.data = self.model.createData()
        self.flange_id = self.model.getFrameId("panda_link8")
        self.sample_id = self.model.getFrameId("sample_centre")
        lim = limits_for(robot.model)
        self.q_min = np.array(lim.q_min, dtype=float)
        self.q_max = np.array(lim.q_max, dtype=float)
        if not 0.0 <= limit_margin_rad < 0.5 * float(np.min(self.q_max - self.q_min)):
            raise ValueError(f"limit_margin_rad = {limit_margin_rad}: must be >= 0 and below half the "
                             "narrowest joint range")
        self.limit_margin_rad = float(limit_margin_rad)
        self.q_lo = self.q_min + limit_margin_rad
        self.q_hi = self.q_max - limit_margin_rad
        self._reference_seeds: Optional[tuple[np.ndarray, ...]] = None
        self._eye6 = np.eye(6)
        self._flange_from_cylinder = holder_frames(payload.holder, payload.sample)["cylinder"]

    # -----------------------------------------------------------------------------------
    # forward kinematics

    def sample_pose(self, q: np.ndarray) -> np.ndarray:
        """Lab-frame pose (4, 4) of the sample_centre frame at joint positions q (7,), rad."""
        return self._frame_pose(q, self.sample_id)

    def flange_pose(self, q: np.ndarray) -> np.ndarray:
        """Lab-frame pose (4, 4) of the flange (panda_link8) at q (7,), rad."""
        return self._frame_pose(q, self.flange_id)

    def cylinder_pose(self, q: np.ndarray) -> np.ndarray:
        """Lab-frame pose (4, 4) of the holder's cylinder frame (``holder_frames`` 'cylinder':
        bottom centre of the POM tube, z along its axis) at q (7,), rad: the pose the X-ray
        detector is told (``Detector.expose``'s ``reported_pose``)."""
        return self.flange_pose(q) @ self._flange_from_cylinder

    def _frame_pose(self, q: np.ndarray, frame_id: int) -> np.ndarray:
        pin.forwardKinematics(self.model, self.data, np.asarray(q, dtype=float))
        return pin.updateFramePlacement(self.model, self.data, frame_id).homogeneous

    def within_limits(self, q: np.ndarray) -> bool:
        """True when q (7,) lies within the official limits shrunk by limit_margin_rad."""
        q = np.asarray(q, dtype=float)
        return bool(np.all(q >= self.q_lo) and np.all(q <= self.q_hi))

    def view_error(self, q: np.ndarray, direction: np.ndarray) -> tuple[float, float]:
        """How far q (7,) is from viewing the sample along ``direction`` at the isocentre.

        Returns:
            (position_error_m, direction_error_rad): distance of the sample centre from the
            isocentre (m), and the angle between R(q) @ direction and the beam e_x (rad).
        """
        t = self.sample_pose(q)
        d = np.asarray(direction, dtype=float)
        beam = t[:3, :3] @ (d / np.linalg.norm(d))
        return float(np.linalg.norm(t[:3, 3])), float(math.atan2(np.linalg.norm(beam[1:]), beam[0]))

    def roll_of(self, q: np.ndarray, direction: np.ndarray) -> float:
        """The roll (rad) about lab x of configuration q relative to roll 0 of ``direction``.

        Exact when q views along ``direction`` (then R(q) = Rx(roll) R_0); otherwise the
        angle of the part of R(q) R_0^T about x.
        """
        return _x_angle(self.sample_pose(q)[:3, :3] @ lab_from_sample_rotation(direction, 0.0).T)

    # -----------------------------------------------------------------------------------
    # inverse kinematics

    def solve(self, direction: np.ndarray, roll_rad: float, seed_q: np.ndarray, tol_pos_m: float = 1e-6,
              tol_rot_rad: float = 1e-6, max_iter: int = 200) -> Optional[np.ndarray]:
        """Joint positions (7,) rad that put the sample centre at the isocentre with rotation
        ``lab_from_sample_rotation(direction, roll_rad)``, or None.

        Damped least squares from ``seed_q`` (clipped into the limits): the error is the SE(3)
        log of the sample-from-target pose, in the sample frame (m, rad), and its Jacobian
        ``-Jlog6 @ J_local``; the damping grows with the error (Levenberg-Marquardt), a step
        moves no joint by more than ``MAX_STEP_RAD``, joints held on a limit are left out of
        the step, and every iterate is clipped into [q_lo, q_hi]. Converged when the sample
        centre is within ``tol_pos_m`` (m) of the isocentre and the rotation error (the angle
        of R^T R_target) is below ``tol_rot_rad`` (rad). None when it does not converge
        within ``max_iter`` iterations or stalls (``STALL_ITERATIONS`` iterations without a
        10 % decrease of the error: a joint limit or the reach is in the way from this seed).

        Args:
            direction: (3,) view direction in the sample frame.
            roll_rad: roll about the beam axis, rad (``lab_from_sample_rotation``).
            seed_q: (7,) start configuration, rad.
        Returns:
            (7,) joint positions, rad, in [q_lo, q_hi], or None.
        """
        target = lab_from_sample_rotation(direction, roll_rad)
        return self.solve_rotation(target, seed_q, tol_pos_m, tol_rot_rad, max_iter)

    def solve_rotation(self, lab_from_sample: np.ndarray, seed_q: np.ndarray, tol_pos_m: float = 1e-6,
                       tol_rot_rad: float = 1e-6, max_iter: int = 200) -> Optional[np.ndarray]:
        """``solve`` for a given target rotation (3, 3) of the sample (lab from sample)."""
        model, data, fid = self.model, self.data, self.sample_id
        target = pin.SE3(np.asarray(lab_from_sample, dtype=float), np.zeros(3))
        lo, hi = self.q_lo, self.q_hi
        q = np.minimum(np.maximum(np.asarray(seed_q, dtype=float), lo), hi)
        tol_p2, tol_r2 = tol_pos_m * tol_pos_m, tol_rot_rad * tol_rot_rad
        eye6 = self._eye6
        best = math.inf
        best_it = 0
        for it in range(max_iter):
            pin.computeJointJacobians(model, data, q)
            pose = pin.updateFramePlacement(model, data, fid)
            cur_to_target = pose.actInv(target)
            err = pin.log6(cur_to_target).vector
            p = pose.translation
            w = err[3:]
            if p @ p < tol_p2 and w @ w < tol_r2:
                return q
            e2 = float(err @ err)
            if e2 < 0.81 * best:
                best, best_it = e2, it
            elif it - best_it >= STALL_ITERATIONS:  # stalled: on a limit or out of reach
                return None
            # d err / dq = -Jlog6 J_local: the Gauss-Newton step is +jd^+ err
            jd = pin.Jlog6(cur_to_target.inverse()) @ pin.getFrameJacobian(model, data, fid, pin.LOCAL)
            damp = DAMP_MIN + DAMP_GAIN * e2
            dq = jd.T @ _spd_solve(jd @ jd.T + damp * eye6, err)
            q_new = q + dq
            if (q_new < lo).any() or (q_new > hi).any():
                blocked = ((q <= lo) & (dq < 0.0)) | ((q >= hi) & (dq > 0.0))
                if blocked.any():  # joints held on a limit: solve again with the others only
                    jd = jd * ~blocked
                    dq = jd.T @ _spd_solve(jd @ jd.T + damp * eye6, err)
            step = float(np.abs(dq).max())
            if step > MAX_STEP_RAD:
                dq *= MAX_STEP_RAD / step
            q = np.minimum(np.maximum(q + dq, lo), hi)
        return None

    def candidates(self, direction: np.ndarray, rolls: int, keep: int, seeds: Sequence[np.ndarray],
                   is_valid: Optional[Callable[[np.ndarray], bool]] = None) -> list[np.ndarray]:
        """Up to ``keep`` diverse valid IK solutions (7,) rad of one view direction.

        ``rolls`` rolls 2 pi k / rolls about the beam are tried from every seed, as a
        continuation: the first roll tried is the one nearest the seed's own roll, and each
        next roll (going round the circle) is seeded with the last solution of this seed's
        chain (with the seed itself until the first success). A chain stops early when it
        lands on a solution already found (within ``DUPLICATE_RAD``) at the same roll by an
        earlier seed. Solutions within the limits for which ``is_valid`` (e.g. a collision
        check; default: all valid) holds are kept, duplicates (joint-space distance <=
        ``DUPLICATE_RAD``) dropped, and then selected by farthest-point selection in joint
        space, starting with the solution nearest ``seeds[0]`` (pass the previous
        way-point's solution first, for short motions). The time grows with
        ``rolls * len(seeds)``: ~2 ms per seed at 12 rolls (default scenario, 2 cores).

        Args:
            direction: (3,) view direction in the sample frame.
            rolls: number of equally spaced rolls (>= 1).
            keep: most solutions returned (>= 1).
            seeds: joint configurations (7,) rad to start from, e.g. the previous way-point's
                solutions and ``reference_seeds()``; empty: ``reference_seeds()``.
            is_valid: optional predicate on a solution q (7,).
        Returns:
            the selected solutions, the first the one nearest seeds[0]; [] if none.
        """
        if rolls < 1 or keep < 1:
            raise ValueError(f"rolls = {rolls}, keep = {keep}: both must be >= 1")
        if len(seeds) == 0:
            seeds = self.reference_seeds()
        r0 = lab_from_sample_rotation(direction, 0.0)
        targets = [_rot_x(2.0 * math.pi * k / rolls) @ r0 for k in range(rolls)]
        found = np.empty((rolls * len(seeds) + 1, 7))   # every distinct solution, valid or not
        found_roll = np.empty(len(found), dtype=int)
        n_found = 0
        valid: list[np.ndarray] = []
        for seed in seeds:
            seed = np.asarray(seed, dtype=float)
            r_seed = _x_angle(self.sample_pose(seed)[:3, :3] @ r0.T)
            k0 = int(round(r_seed * rolls / (2.0 * math.pi))) % rolls
            prev = seed
            for step in range(rolls):
                k = (k0 + step) % rolls
                q = self.solve_rotation(targets[k], prev)
                if q is None:
                    continue
                prev = q
                if n_found:
                    close = np.abs(found[:n_found] - q).max(axis=1) <= DUPLICATE_RAD
                    if close.any():
                        close &= np.linalg.norm(found[:n_found] - q, axis=1) <= DUPLICATE_RAD
                    if close.any():
                        if (found_roll[:n_found][close] == k).any():
                            break  # merged into an earlier chain
                        continue
                found[n_found] = q
                found_roll[n_found] = k
                n_found += 1
                if self.within_limits(q) and (is_valid is None or is_valid(q)):
                    valid.append(q)
        if not valid:
            return []
        chosen = _farthest_points(np.array(valid), np.asarray(seeds[0], dtype=float), keep)
        return [valid[i].copy() for i in chosen]

    def reference_seeds(self, count: int = 4) -> tuple[np.ndarray, ...]:
        """A few fixed configurations (7,) rad inside [q_lo, q_hi] to seed ``candidates`` with.

        IK solutions of one canonical way-point, the sample viewed along its x axis
        (direction e_x, as on a rotation stage) at the rolls pi (hanging from the flange
        like at the home), +-pi/2 and 0 (upright), found
        from the scenario's home and from the home with the shoulder (J1), elbow (J3, J4)
        and wrist (J5, J6, J7) turned; distinct ones are picked by farthest-point selection
        in joint space starting from the one nearest the home. They put the sample at the
        isocentre in different arm branches, so every later solve starts near a solution.
        Falls back to the clipped starting points if none converges. Computed once (cached).
        """
        if self._reference_seeds is None or len(self._reference_seeds) != count:
            home = np.clip(np.radians(np.array(self.robot.home_deg, dtype=float)), self.q_lo, self.q_hi)
            offsets_deg = ((0, 0, 0, 0, 0, 0, 0), (0, 0, 0, 0, 0, 0, -90), (0, 0, 0, 0, 0, 0, 90),
                           (45, 0, -45, 0, 0, 0, 0), (-45, 0, 45, 0, 0, 0, 0), (0, 20, 0, 40, 0, -30, 0),
                           (0, 0, 0, 0, 90, 0, 0), (0, 0, 0, 0, -90, 0, 0), (0, -20, 0, -30, 0, 40, 0),
                           (0, 0, 90, 0, -90, 0, 0), (0, 0, -90, 0, 90, 0, 0))
            starts = [np.clip(home + np.radians(o), self.q_lo, self.q_hi) for o in offsets_deg]
            sols: list[np.ndarray] = []
            for roll in (math.pi, 0.5 * math.pi, -0.5 * math.pi, 0.0):
                target = lab_from_sample_rotation(np.array([1.0, 0.0, 0.0]), roll)
                for start in starts:
                    q = self.solve_rotation(target, start)
                    if q is not None and all(np.linalg.norm(q - o) > DUPLICATE_RAD for o in sols):
                        sols.append(q)
            pool = sols if sols else starts
            chosen = _farthest_points(np.array(pool), home, count)
            self._reference_seeds = tuple(pool[i].copy() for i in chosen)
        return self._reference_seeds


def kinematics_for(scenario: Scenario, limit_margin_rad: float = 1e-3) -> ArmKinematics:
    """The ``ArmKinematics`` of a whole scenario: its ``lab``, ``robot`` and ``payload``."""
    return ArmKinematics(scenario.lab, scenario.robot, scenario.payload, limit_margin_rad)
