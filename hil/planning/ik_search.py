"""Complete inverse kinematics of a view at a stated resolution (issue 12).

A way-point asks for the sample centre at the isocentre and the view direction along the
beam (lab +x); the roll about the beam is free, and the Panda has one redundant degree of
freedom (q7). This module enumerates both on a grid, solves every grid cell in closed form
with every branch (``hil.planning.analytic_ik``: up to 8 per cell) and keeps the solutions that are
within the official limits and valid in the planning scene. A way-point is unreachable
only when no grid solution is valid: at the grid's resolution the search is exhaustive,
not a local search from seeds.

Resolution: ``SearchGrid(roll_step_deg, q7_step_deg)``; rolls 0, step, ..., below 360 deg;
q7 from its lower to its upper limit (both included, ``hil.planning.analytic_ik.q7_grid``).

Frames: directions in the sample frame; configurations (7,) rad; the lab frame has its
origin at the isocentre, x along the beam.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np

from drivers.config import Scenario
from drivers.robot_model import JOINT_ORIGINS, base_transform, holder_frames, transform
from hil.planning.analytic_ik import ik_flange_pairs, q7_grid, within_limits
from hil.planning.sampling import lab_from_sample_rotation


@dataclass(frozen=True)
class SearchGrid:
    """The search resolution: roll about the beam and q7 steps, deg."""

    roll_step_deg: float = 10.0
    q7_step_deg: float = 3.0

    def __post_init__(self) -> None:
        for name in ("roll_step_deg", "q7_step_deg"):
            v = getattr(self, name)
            if not 0.0 < v <= 360.0:
                raise ValueError(f"{name} = {v}: must be in (0, 360] deg")

    def rolls_rad(self) -> np.ndarray:
        n = max(1, int(math.floor(360.0 / self.roll_step_deg + 1e-9)))
        return np.radians(np.arange(n) * self.roll_step_deg)

    def q7_rad(self) -> np.ndarray:
        return q7_grid(math.radians(self.q7_step_deg))


@dataclass(frozen=True)
class ViewSolutions:
    """Every valid grid solution of one view.

    Attributes:
        q: (K, 7) valid configurations, rad (within the official limits, valid in the scene).
        roll_rad: (K,) the roll of each, rad; ``q[:, 6]`` is its q7.
        branch: (K,) the closed-form branch of each (``hil.planning.analytic_ik``).
        in_limits: solutions of the grid within the limits (valid or not).
    """

    q: np.ndarray
    roll_rad: np.ndarray
    branch: np.ndarray
    in_limits: int

    @property
    def count(self) -> int:
        return len(self.q)


#: Links whose clearance of the lab objects ``links_clear`` decides before the solve (8 = holder).
PRECHECKED_LINKS = (6, 7, 8)


class ViewSearch:
    """Exhaustive grid IK of views for one scenario.

    Args:
        scenario: lab base pose, holder and sample, robot model.
        grid: the resolution.
        is_valid_many: (N, 7) rad -> (N,) bool, the scene's validity (e.g.
            ``PlanningScene.valid_many``); solutions outside the limits never reach it.
        links_clear: optional (links, (R, 4, 4) lab-frame poses of links[0]) -> (R,) bool
            (``PlanningScene.links_clear``): the part of the validity that one link's pose
            decides. Link 7 and the holder are fixed by the flange pose (so by the roll), link
            6 by the roll and q7; rolls and (roll, q7) cells it rejects are not solved. It must
            never reject what ``is_valid_many`` accepts (the tests compare both). With it,
            ``is_valid_many`` is called with ``skip_obstacle_links=PRECHECKED_LINKS`` (it must
            take that keyword, as ``PlanningScene.valid_many`` does): those links' clearance
            of the lab objects is not checked twice.
    """

    def __init__(self, scenario: Scenario, grid: SearchGrid,
                 is_valid_many: Callable[..., np.ndarray],
                 links_clear: Optional[Callable[[tuple, np.ndarray], np.ndarray]] = None):
        lab = scenario.lab
        base = base_transform(lab.robot_base_xyz_m, math.radians(lab.robot_base_yaw_deg))
        self._base_inv = np.linalg.inv(base)
        self._sample_inv = np.linalg.inv(holder_frames(scenario.holder, scenario.sample)["sample_centre"])
        self.grid = grid
        self._rolls = grid.rolls_rad()
        self._q7 = grid.q7_rad()
        self._valid = is_valid_many
        self._links_clear = links_clear
        self._base = base
        self._link7_from_flange = np.linalg.inv(transform(*JOINT_ORIGINS[7]))
        o7_inv = np.linalg.inv(transform(*JOINT_ORIGINS[6]))
        c, s = np.cos(-self._q7), np.sin(-self._q7)
        rz = np.tile(np.eye(4), (len(self._q7), 1, 1))
        rz[:, 0, 0], rz[:, 0, 1], rz[:, 1, 0], rz[:, 1, 1] = c, -s, s, c
        self._link6_from_link7 = rz @ o7_inv  # (M, 4, 4): link 7 -> link 6 for each grid q7

    def flange_targets(self, direction: np.ndarray, rolls_rad: Optional[np.ndarray] = None) -> np.ndarray:
        """(R, 4, 4) base-frame flange poses that put the sample centre at the isocentre and
        view it along ``direction`` at each roll (default: the grid's rolls)."""
        rolls = self._rolls if rolls_rad is None else np.atleast_1d(np.asarray(rolls_rad, dtype=float))
        r0 = lab_from_sample_rotation(direction, 0.0)
        c, s = np.cos(rolls), np.sin(rolls)
        rx = np.zeros((len(rolls), 3, 3))  # Rx(roll): R(d, roll) = Rx(roll) R(d, 0)
        rx[:, 0, 0] = 1.0
        rx[:, 1, 1], rx[:, 1, 2], rx[:, 2, 1], rx[:, 2, 2] = c, -s, s, c
        lab = np.tile(np.eye(4), (len(rolls), 1, 1))
        lab[:, :3, :3] = rx @ r0
        return self._base_inv @ lab @ self._sample_inv

    def solve(self, direction: np.ndarray) -> ViewSolutions:
        """Every valid grid solution of the view along ``direction`` (sample frame)."""
        targets = self.flange_targets(direction)
        n_r, n_m = len(targets), len(self._q7)
        cells = np.ones((n_r, n_m), dtype=bool)  # (roll, q7) cells still worth solving
        if self._links_clear is not None:
            lab7 = self._base @ targets @ self._link7_from_flange
            cells &= np.asarray(self._links_clear((7, 8), lab7), dtype=bool)[:, None]
            rows = np.flatnonzero(cells[:, 0])
            if len(rows):
                lab6 = lab7[rows][:, None] @ self._link6_from_link7[None]  # (R', M, 4, 4)
                cells[rows] = np.asarray(self._links_clear((6,), lab6.reshape(-1, 4, 4)), dtype=bool).reshape(
                    len(rows), n_m)
        r_cell, m_cell = np.nonzero(cells)
        if len(r_cell) == 0:
            return ViewSolutions(np.zeros((0, 7)), np.zeros(0), np.zeros(0, dtype=int), 0)
        q, ok = ik_flange_pairs(targets[r_cell], self._q7[m_cell])  # (P, B, 7), (P, B)
        p_idx, b_idx = np.nonzero(ok)
        r_idx = r_cell[p_idx]
        cand = q[ok]
        lim = within_limits(cand)
        cand, r_idx, b_idx = cand[lim], r_idx[lim], b_idx[lim]
        if len(cand) == 0:
            return ViewSolutions(np.zeros((0, 7)), np.zeros(0), np.zeros(0, dtype=int), 0)
        if self._links_clear is not None:  # links 6, 7 and the holder passed links_clear above
            valid = np.asarray(self._valid(cand, skip_obstacle_links=PRECHECKED_LINKS), dtype=bool)
        else:
            valid = np.asarray(self._valid(cand), dtype=bool)
        return ViewSolutions(cand[valid], self._rolls[r_idx[valid]], b_idx[valid], len(cand))


def diverse(q: np.ndarray, near: np.ndarray, count: int) -> np.ndarray:
    """Up to ``count`` rows of ``q`` (K, 7) rad spread over joint space: first the one nearest
    ``near`` (the previous way-point's choice, for short motions), then each next the one
    farthest from those chosen (Euclidean, rad)."""
    q = np.asarray(q, dtype=float).reshape(-1, 7)
    if len(q) == 0:
        return q.copy()
    chosen = [int(np.argmin(np.linalg.norm(q - near, axis=1)))]
    dist = np.linalg.norm(q - q[chosen[0]], axis=1)
    while len(chosen) < min(count, len(q)):
        nxt = int(np.argmax(dist))
        if dist[nxt] <= 0.0:
            break  # duplicates only
        chosen.append(nxt)
        dist = np.minimum(dist, np.linalg.norm(q - q[nxt], axis=1))
    return q[chosen].copy()
