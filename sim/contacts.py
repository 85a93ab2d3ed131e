"""External joint torques the box would estimate from contacts in the simulated lab.

A penetrating contact between an arm link (or the holder) and a lab body pushes with a
spring force k * depth along the contact normal; the box sees it as external joint torque
tau = J(q, point)^T F, and as a wrench at the flange. Distances come from the pybullet lab;
between exact queries, conservative advancement on lever-arm bounds skips cycles in which
no link can have reached an obstacle (as in ``sim.self_collision``).

Compliance. The arm is held by the box's joint impedance controller (stiffness K per
joint, Nm/rad, what the client set with ``setJointImpedance``), so in contact it does not
stay at the commanded position q_c: it yields until the contact spring and the impedance
balance, K (q - q_c) = tau(q). ``settle`` solves that quasi-static equilibrium by Newton's
method on the linearised contact (each contact's stiffness seen at the joints,
k J^T n n^T J), re-querying the lab at every iterate. The controller's damping and the
arm's inertia are not modelled (quasi-static, every cycle at rest in the contact).
"""

from __future__ import annotations

from typing import Optional

import numpy as np

from drivers.link_geometry import link_reach
from drivers.robot_model import JOINT_ORIGINS, forward_kinematics, holder_capsules

_MAX_QUERY_M = 0.25  # distances beyond this are only known to be at least this
#: Newton iterations of the contact equilibrium, and its tolerance on the torque balance (Nm).
SETTLE_ITERATIONS = 8
SETTLE_TOL_NM = 1e-3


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

    def forces(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, list]:
        """The contacts of the arm at ``q`` (rad): external joint torque (7,) Nm, wrench (6,)
        at the flange in base axes (N, Nm), the contact stiffness seen at the joints (7, 7)
        Nm/rad, and the lab's contacts."""
        tau, wrench, h = np.zeros(7), np.zeros(6), np.zeros((7, 7))
        contacts = self.lab.arm_contacts(q)
        if not contacts:
            return tau, wrench, h, contacts
        frames = forward_kinematics(q, self.base)
        rb = self.base[:3, :3]
        flange = frames[8][:3, 3]
        for c in contacts:
            normal = np.asarray(c.normal)
            f = self.k * c.penetration_m * normal
            p = np.asarray(c.point_on_arm_m)
            jac = point_jacobian(frames, c.link, p)
            tau += jac.T @ f
            wrench[:3] += rb.T @ f
            wrench[3:] += rb.T @ np.cross(p - flange, f)
            a = jac.T @ normal  # moving the joints by dq changes the depth by -a . dq
            h += self.k * np.outer(a, a)
        return tau, wrench, h, contacts

    def settle(self, q_c: np.ndarray, stiffness: Optional[np.ndarray]) -> tuple[np.ndarray, np.ndarray,
                                                                                np.ndarray, list]:
        """Where the arm commanded to ``q_c`` (rad) comes to rest against the lab under joint
        stiffness ``stiffness`` (7,) Nm/rad (None: rigid, it stays at q_c).

        Returns:
            tau (7,) Nm and wrench (6,) of the contacts at rest, the deflection q - q_c (7,)
            rad, and the contacts there.
        """
        q_c = np.asarray(q_c, dtype=float)
        q = q_c.copy()
        for _ in range(SETTLE_ITERATIONS):
            tau, wrench, h, contacts = self.forces(q)
            if stiffness is None:
                break
            residual = stiffness * (q - q_c) - tau
            if np.abs(residual).max() < SETTLE_TOL_NM:
                break
            q = q - np.linalg.solve(np.diag(stiffness) + h, residual)
        return tau, wrench, q - q_c, contacts

    def scan(self, q_rows: np.ndarray, stiffness: Optional[np.ndarray] = None
             ) -> tuple[np.ndarray, np.ndarray, list[tuple[int, str, float]], np.ndarray]:
        """Contact torques for consecutive cycles.

        Args:
            q_rows: (n, 7) commanded joint positions (with any joint offset), rad, one row
                per cycle.
            stiffness: (7,) joint stiffness, Nm/rad, under which the arm yields to a contact
                (``settle``); None: rigid.
        Returns:
            tau (n, 7) external joint torques, Nm; wrench (n, 6) force (N) and moment (Nm)
            at the flange in the base frame; (row, obstacle, depth m) of each contact; and
            the deflection (n, 7) rad of each row, where the arm is minus ``q_rows``.
        """
        q_rows = np.asarray(q_rows, dtype=float)
        n = len(q_rows)
        tau = np.zeros((n, 7))
        wrench = np.zeros((n, 6))
        deflection = np.zeros((n, 7))
        touches: list[tuple[int, str, float]] = []
        if n == 0:
            return tau, wrench, touches, deflection
        if getattr(self.lab, "version", 0) != self._version:
            self.reset()
        if n == 1 and self._prev_q is not None:  # the FCI server's 1 kHz tick: skip the search
            moved = np.abs(q_rows[0] - self._prev_q) @ self._w  # (9,)
            if np.all(moved[1:] < self._slack[1:]):  # no link can have used up its clearance
                self._slack = np.maximum(self._slack - moved, 0.0)
                self._slack[0] = np.inf
                self._prev_q = q_rows[0].copy()
                return tau, wrench, touches, deflection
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
                tau[row], wrench[row], deflection[row], contacts = self.settle(q, stiffness)
                touches.extend((row, c.obstacle, float(c.penetration_m)) for c in contacts)
                slack[1:] = 0.0  # in contact: look again next cycle
        self._slack = np.maximum(slack - (cum[-1] - base_cum), 0.0)
        self._slack[0] = np.inf
        self._prev_q = q_rows[-1].copy()
        return tau, wrench, touches, deflection
