"""External joint torques the box would estimate from contacts in the simulated lab.

A penetrating contact between an arm link (or the holder) and a lab body pushes with a
spring force k * depth along the contact normal; the box sees it as external joint torque
tau = J(q, point)^T F, and as a wrench at the flange. Distances come from the pybullet lab;
between exact queries, conservative advancement on lever-arm bounds skips cycles in which
no link can have reached an obstacle (as in ``sim.self_collision``).
"""

from __future__ import annotations

import numpy as np

from drivers.link_geometry import link_reach
from drivers.robot_model import JOINT_ORIGINS, forward_kinematics, holder_capsules

_MAX_QUERY_M = 0.25  # distances beyond this are only known to be at least this


def point_jacobian(frames: np.ndarray, link: int, point: np.ndarray) -> np.ndarray:
    """(3, 7) linear Jacobian of a point (lab frame, m) fixed to ``link`` (1..8; 8 = holder).

    ``frames`` are the lab-frame FK frames (9, 4, 4); joint i turns about frame i's z axis.
    """
    jac = np.zeros((3, 7))
    for i in range(1, min(link, 7) + 1):
        z, o = frames[i][:3, 2], frames[i][:3, 3]
        jac[:, i - 1] = np.cross(z, point - o)
    return jac


class ContactModel:
    """Contact forces between the arm and the lab, per cycle.

    Args:
        lab: a ``sim.lab.Lab`` (provides arm_obstacle_distances and arm_contacts).
        holder, sample: scenario config of the holder (for the lever-arm bounds).
        base: 4x4 lab-from-base transform of the robot.
        stiffness_n_per_m: contact spring constant, N/m.
    """

    def __init__(self, lab, holder, sample, base: np.ndarray, stiffness_n_per_m: float):
        self.lab = lab
        self.base = base
        self.k = float(stiffness_n_per_m)
        lengths = [float(np.linalg.norm(xyz)) for xyz, _ in JOINT_ORIGINS]
        # how far a point of each link can be from its frame origin: the lab collides the
        # arm links as their hull pieces (drivers.link_geometry), the holder as primitives
        # inside its capsules
        reach = {link: float(r) for link, r in enumerate(link_reach())}
        reach[8] = max(max(np.linalg.norm(p0), np.linalg.norm(p1)) + r
                       for p0, p1, r in holder_capsules(holder, sample))
        # W[i, l]: bound on lab-frame travel (m) of any point of link l per rad of joint i+1
        self._w = np.zeros((7, 9))
        for link in range(1, 9):
            for joint in range(1, min(link, 7) + 1):
                self._w[joint - 1, link] = sum(lengths[m] for m in range(joint, link)) + reach[link]
        self.reset()

    def reset(self) -> None:
        """Forget proven clearances (after a jump, or when the lab changed)."""
        self._slack = np.zeros(9)
        self._slack[0] = np.inf  # the base stands on the table; it never moves
        self._prev_q: np.ndarray | None = None
        self._version = getattr(self.lab, "version", 0)

    def scan(self, q_rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, list[tuple[int, str, float]]]:
        """Contact torques for consecutive cycles.

        Args:
            q_rows: (n, 7) measured joint positions, rad, one row per cycle.
        Returns:
            tau (n, 7) external joint torques, Nm; wrench (n, 6) force (N) and moment (Nm)
            at the flange in the base frame; and (row, obstacle, depth m) of each contact.
        """
        q_rows = np.asarray(q_rows, dtype=float)
        n = len(q_rows)
        tau = np.zeros((n, 7))
        wrench = np.zeros((n, 6))
        touches: list[tuple[int, str, float]] = []
        if n == 0:
            return tau, wrench, touches
        if getattr(self.lab, "version", 0) != self._version:
            self.reset()
        prev = q_rows[:1] if self._prev_q is None else self._prev_q[None]
        cum = np.cumsum(np.abs(np.diff(np.vstack([prev, q_rows]), axis=0)) @ self._w, axis=0)  # (n, 9)
        base_cum = np.zeros(9)
        slack = self._slack.copy()
        last = -1
        while True:
            # the first row at which some link's proven clearance may be used up
            due = n
            for link in range(1, 9):
                due = min(due, int(np.searchsorted(cum[:, link], base_cum[link] + slack[link], side="left")))
            row = max(due, last + 1)
            if row >= n:
                break
            last = row
            q = q_rows[row]
            dist = self.lab.arm_obstacle_distances(q, _MAX_QUERY_M)
            base_cum = cum[row].copy()
            slack = np.where(np.isfinite(dist), np.maximum(dist, 0.0), _MAX_QUERY_M)
            slack[0] = np.inf
            if np.any(dist[1:] <= 0.0):
                frames = forward_kinematics(q, self.base)
                rb = self.base[:3, :3]
                flange = frames[8][:3, 3]
                for c in self.lab.arm_contacts(q):
                    f = self.k * c.penetration_m * np.asarray(c.normal)
                    p = np.asarray(c.point_on_arm_m)
                    tau[row] += point_jacobian(frames, c.link, p).T @ f
                    wrench[row, :3] += rb.T @ f
                    wrench[row, 3:] += rb.T @ np.cross(p - flange, f)
                    touches.append((row, c.obstacle, float(c.penetration_m)))
                slack[1:] = 0.0  # in contact: look again next cycle
        self._slack = np.maximum(slack - (cum[-1] - base_cum), 0.0)
        self._slack[0] = np.inf
        self._prev_q = q_rows[-1].copy()
        return tau, wrench, touches
