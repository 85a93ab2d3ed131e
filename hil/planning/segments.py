"""Collision-free joint paths between two configurations: the straight line, else RRTConnect.

Joint positions in rad, order J1..J7; times in s.

``plan_segment`` first tries the straight joint line (checked once, at the finer of
``planning.check_step_rad`` and ``planning.verify_step_rad``).
When it is blocked, OMPL's RRTConnect plans in the 7-D box of the official joint limits with
``scene.is_valid`` as the state validity, motions checked at ``check_step_rad``; the path is
shortened with OMPL's rope shortcut (``ropeShortcutPath``: deterministic, farthest states
first, intermediate points too) and then vertex reduction (``reduceVertices``, seeded), no
time limit, so the result does not depend on the machine's speed. Not ``simplifyMax``: the arm
stops at every vertex (``hil.planning.timing``), and its B-spline smoothing adds vertices; on the 21
pieces of the default plan that need RRTConnect the rope shortcut gave 28 % less motion
time (43.1 s against 59.9 s) in less than half the simplification time (3.0 s against
6.4 s, one core). Then every edge of the
final path, straight ones included, is re-verified with ``scene.segment_valid`` at
``planning.verify_step_rad``. A path that fails the verification is thrown away and planned
again with the next seed of the call (``_ATTEMPTS`` in all).

Motion checking. OMPL's default ``DiscreteMotionValidator`` samples a motion at
``resolution x maximum extent`` in the Euclidean joint distance; the resolution is set to
``check_step_rad / maximum extent``, so its steps are at most ``check_step_rad`` in the
Euclidean norm and hence in the max-norm. By default (``motion_check="segment"``) the motions
are checked instead by a Python ``MotionValidator`` that calls ``scene.segment_valid`` (the
same max-norm grid, checked in vectorised batches), which is several times faster than one
Python validity call per interpolated state; ``motion_check="ompl"`` keeps OMPL's validator.

Determinism and OMPL's seed. OMPL has one process-wide seed generator from which every RNG
(state samplers, the simplifier, nearest-neighbour structures) draws its own seed when it is
constructed. ``ompl.util.RNG.setSeed`` only fixes the first seed cleanly: once any RNG exists,
OMPL logs the error "Random number generation already started. Changing seed now will not lead
to deterministic sampling." -- but it still reseeds the generator (measured with this build,
ompl 2.0.1: planning the same query twice in one process after ``setSeed(s)`` gives the same
path, and the same as in a fresh process). Since every call builds all its OMPL objects anew
right after reseeding, and a lock keeps calls in one process from interleaving, a call is
deterministic for its seed. The log message is silenced around ``setSeed``. Two caveats: the
planner's time budget is wall-clock time (a query that is solved only just within the budget
may time out on a loaded machine), and RNGs that other code creates in the same process while
a call runs would shift the seeds (the lock covers only calls of this module).
"""

from __future__ import annotations

import hashlib
import threading
import time
from dataclasses import dataclass

import numpy as np
from ompl import base as ob
from ompl import geometric as og
from ompl import util as ou

from drivers.config import PlanningConfig

__all__ = ["SegmentPath", "plan_segment", "path_valid"]

#: Planning attempts per call when a path fails the exact re-verification.
_ATTEMPTS = 3
#: ``ropeShortcutPath``'s step along the path and equivalence tolerance (OMPL's defaults), and
#: the most rounds of ``reduceVertices`` after it (each round stops when it removes nothing).
ROPE_DELTA = 1.0
ROPE_TOLERANCE = 0.1
REDUCE_ROUNDS = 10
#: OMPL's console level while a call runs (its default prints debug and info lines).
OMPL_LOG_LEVEL = ou.LOG_WARN
_LOCK = threading.Lock()


@dataclass(frozen=True)
class SegmentPath:
    """A collision-free joint path: ``waypoints`` (k, 7) rad from q0 to q1 inclusive, every
    straight edge between them verified; ``method`` "straight" or "rrtconnect";
    ``planning_time_s`` the wall time of the whole ``plan_segment`` call, s."""

    waypoints: np.ndarray
    method: str
    planning_time_s: float


def path_valid(scene, waypoints: np.ndarray, step_rad: float) -> bool:
    """Whether every straight edge of ``waypoints`` (k, 7) rad is valid at ``step_rad`` (rad)."""
    w = np.asarray(waypoints, dtype=float)
    return all(scene.segment_valid(w[i], w[i + 1], step_rad) for i in range(len(w) - 1))


def _ompl_seed(seed: int, attempt: int) -> int:
    """A non-zero 32-bit OMPL seed from the call's seed and attempt number."""
    digest = hashlib.sha256(f"plan_segment:{int(seed)}:{attempt}".encode()).digest()
    return int.from_bytes(digest[:4], "little") % (2**32 - 1) + 1


def _set_ompl_seed(value: int) -> None:
    level = ou.getLogLevel()
    ou.setLogLevel(ou.LOG_NONE)  # "Random number generation already started ..." (see module doc)
    try:
        ou.RNG.setSeed(value)
    finally:
        ou.setLogLevel(level)


def _state_array(state) -> np.ndarray:
    return np.array(state[0:7], dtype=float)


class _SegmentMotionValidator(ob.MotionValidator):
    """OMPL motion check by ``scene.segment_valid`` at ``step_rad`` (max-norm grid, batched)."""

    def __init__(self, si, scene, step_rad: float):
        super().__init__(si)
        self._scene = scene
        self._step = step_rad

    def checkMotion(self, s1, s2) -> bool:  # noqa: N802 (OMPL's name)
        return self._scene.segment_valid(_state_array(s1), _state_array(s2), self._step)


def _rrt_attempt(scene, q0: np.ndarray, q1: np.ndarray, planning: PlanningConfig, seed: int,
                 motion_check: str) -> np.ndarray | None:
    """One RRTConnect query plus shortening (rope shortcut, vertex reduction); (k, 7) rad, or
    None when not solved within the budget."""
    _set_ompl_seed(seed)
    space = ob.RealVectorStateSpace(7)
    bounds = ob.RealVectorBounds(7)
    for i in range(7):
        bounds.setLow(i, float(scene.q_min[i]))
        bounds.setHigh(i, float(scene.q_max[i]))
    space.setBounds(bounds)
    ss = og.SimpleSetup(space)
    is_valid = scene.is_valid
    ss.setStateValidityChecker(lambda s: is_valid(_state_array(s)))
    si = ss.getSpaceInformation()
    si.setStateValidityCheckingResolution(planning.check_step_rad / space.getMaximumExtent())
    validator = None
    if motion_check == "segment":
        validator = _SegmentMotionValidator(si, scene, planning.check_step_rad)
        si.setMotionValidator(validator)
    ss.setPlanner(og.RRTConnect(si))
    start, goal = si.allocState(), si.allocState()  # owned by Python (freed by the binding)
    try:
        for i in range(7):
            start[i], goal[i] = float(q0[i]), float(q1[i])
        ss.setStartAndGoalStates(start, goal)
        # the budget is a count of RRTConnect's iterations (its checks of the termination
        # condition), so the result does not depend on the machine's speed; rrt_time_s is only
        # the wall-clock safety net
        calls = [0]
        deadline = time.perf_counter() + planning.rrt_time_s

        def stop() -> bool:
            calls[0] += 1
            return calls[0] > planning.rrt_iterations or time.perf_counter() > deadline
        ss.solve(ob.PlannerTerminationCondition(stop))
        if not ss.haveExactSolutionPath():
            return None
        path = ss.getSolutionPath()
        simplifier = og.PathSimplifier(si)  # checks motions with the scene's validator
        simplifier.ropeShortcutPath(path, ROPE_DELTA, ROPE_TOLERANCE)
        for _ in range(REDUCE_ROUNDS):
            if not simplifier.reduceVertices(path):
                break
        states = path.getStates()
        return np.array([_state_array(s) for s in states])
    finally:
        ss.clear()
        del validator


def _tidy(w: np.ndarray, q0: np.ndarray, q1: np.ndarray) -> np.ndarray:
    """Exact end points, no repeated way-points."""
    if np.max(np.abs(w[0] - q0)) > 1e-9 or np.max(np.abs(w[-1] - q1)) > 1e-9:
        raise RuntimeError("OMPL returned a path that does not join the start and the goal")
    w = w.copy()
    w[0], w[-1] = q0, q1
    keep = np.ones(len(w), dtype=bool)
    keep[1:] = np.any(w[1:] != w[:-1], axis=1)
    keep[-1] = True
    w = w[keep]
    return w if len(w) >= 2 else np.stack([q0, q1])


def plan_segment(scene, q0, q1, planning: PlanningConfig, seed: int, *,
                 motion_check: str = "segment") -> SegmentPath | None:
    """A verified collision-free joint path from q0 to q1 (rad), or None when unreachable.

    Args:
        scene: a ``hil.planning.scene.PlanningScene``.
        q0, q1: start and goal, 7 joint positions each, rad.
        planning: ``check_step_rad`` (straight line and motion checks), ``verify_step_rad``
            (re-verification of the final path), ``rrt_time_s`` (RRTConnect budget per attempt).
        seed: the call's seed; the same seed gives the same path.
        motion_check: "segment" (``scene.segment_valid`` as OMPL's motion validator) or
            "ompl" (OMPL's discrete validator at the same resolution).
    Returns:
        a ``SegmentPath`` ("straight" or "rrtconnect"), or None when the start or goal is
        invalid, RRTConnect finds no path within ``rrt_time_s``, or no path passes the
        verification in ``_ATTEMPTS`` attempts.
    """
    if motion_check not in ("segment", "ompl"):
        raise ValueError(f"motion_check {motion_check!r}: allowed 'segment' or 'ompl'")
    t0 = time.perf_counter()
    q0 = np.array(q0, dtype=float).reshape(7)
    q1 = np.array(q1, dtype=float).reshape(7)
    if not (scene.is_valid(q0) and scene.is_valid(q1)):
        return None
    # the straight line is checked once, on the finer of the two grids (the verification's)
    if scene.segment_valid(q0, q1, min(planning.check_step_rad, planning.verify_step_rad)):
        return SegmentPath(np.stack([q0, q1]), "straight", time.perf_counter() - t0)
    for attempt in range(_ATTEMPTS):
        with _LOCK:
            level = ou.getLogLevel()
            ou.setLogLevel(OMPL_LOG_LEVEL)
            try:
                w = _rrt_attempt(scene, q0, q1, planning, _ompl_seed(seed, attempt), motion_check)
            finally:
                ou.setLogLevel(level)
        if w is None:
            return None  # not solved within the time budget
        w = _tidy(w, q0, q1)
        if path_valid(scene, w, planning.verify_step_rad):
            return SegmentPath(w, "rrtconnect", time.perf_counter() - t0)
    return None
