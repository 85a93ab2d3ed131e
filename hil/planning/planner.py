"""Plan an acquisition: way-points, IK candidates, order, candidate choice, segments, timing.

1. Way-points from the trajectory config (``hil.planning.sampling``).
2. For every way-point, diverse IK candidates that are valid in the planning scene
   (``hil.planning.ik`` + ``hil.planning.scene``); none means ``unreachable_ik``. Worker processes take
   contiguous runs of way-points, each seeded by its predecessor's solutions.
   A ``selected`` trajectory then keeps the views that matter among the reachable ones
   (``hil.planning.selection``); the others are ``not_selected``.
3. The visiting order: the HEALPix (ring) order, or an optimised tour (``hil.planning.ordering``).
4. One candidate per way-point by dynamic programming on the estimated motion time.
5. A collision-free path from each way-point to the next (``hil.planning.segments``: the straight
   joint line, else RRTConnect, verified). When i+1 cannot be reached from i, the other
   candidates of i+1 are tried; failing those, i+1 is marked ``unreachable_path`` and i is
   connected to i+2, as in the paper.
6. Every straight piece of every path is timed with Ruckig (``hil.planning.timing``).

The plan is cached under the environment and request identifiers (``hil.planning.plan_store``).
"""

from __future__ import annotations

import contextlib
import math
import os
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable, Optional, Sequence

import numpy as np

from drivers.config import Scenario
from drivers.robot_model import home_rad, limits_for
from hil.planning.identifiers import environment_id, request_id
from hil.planning.ik import kinematics_for
from hil.planning.completeness import coverage_for
from hil.planning.ik_search import SearchGrid, ViewSearch, diverse
from hil.planning.ordering import choose_candidates, optimised_order
from hil.planning.plan_store import Piece, Plan, load_plan, save_plan
from hil.common.progress import Progress
from hil.planning.sampling import sample_waypoints
from hil.planning.scene import scene_for
from hil.planning.segments import plan_segment
from hil.planning.selection import even, greedy
from hil.planning.timing import time_path_segments
from hil.common.workers import exit_with_parent

Log = Callable[[str], None]


@dataclass(frozen=True)
class PlanResult:
    """A plan and how it was obtained: ``cached`` (loaded from the cache), wall times (s)."""

    plan: Plan
    cached: bool
    wall_s: float
    timings: dict


# ---------------------------------------------------------------------------------------
# worker processes: each builds its own kinematics and scene once

_WORKER: dict = {}


def _worker_objects(scenario: Scenario):
    if _WORKER.get("scenario") != scenario:  # built once per process and scenario
        _WORKER.clear()
        _WORKER.update(scenario=scenario, kin=kinematics_for(scenario), scene=scene_for(scenario))
    return _WORKER["kin"], _WORKER["scene"]


def _ik_chunk(args) -> list[tuple[np.ndarray, int]]:
    """(candidates (K, 7) rad, number of valid configurations found) per direction; the
    count is the complete search's (every valid grid configuration) or, seeded, the number
    of distinct valid solutions the seeds reached."""
    scenario, directions = args
    kin, scene = _worker_objects(scenario)
    pc = scenario.planning
    out: list[tuple[np.ndarray, int]] = []
    prev: list[np.ndarray] = []
    if pc.ik_search == "complete":
        grids = (SearchGrid(pc.ik_candidate_roll_step_deg, pc.ik_candidate_q7_step_deg),
                 SearchGrid(pc.ik_roll_step_deg, pc.ik_q7_step_deg))
        searches = [ViewSearch(scenario, g, scene.valid_many, scene.links_clear) for g in grids]
        home = home_rad(scenario)  # every way-point's choice starts nearest home: the same in any chunking
        for d in directions:
            for search in searches:  # the completeness grid only where the candidate grid has none
                sol = search.solve(np.asarray(d))
                if sol.count:
                    break
            out.append((diverse(sol.q, home, pc.ik_candidates), sol.count))
        return out
    refs = list(kin.reference_seeds(4))  # IK solutions at the isocentre in four arm branches
    for d in directions:
        seeds = prev[:2] + refs if prev else refs
        cands = kin.candidates(np.asarray(d), pc.ik_rolls, pc.ik_candidates, seeds, is_valid=scene.is_valid)
        arr = np.array(cands).reshape(-1, 7)
        out.append((arr, len(arr)))
        if len(arr):
            prev = list(arr)
    return out


def ik_for_directions(scenario: Scenario, directions) -> list[tuple[np.ndarray, int]]:
    """The planner's IK stage for view ``directions`` (N, 3) (sample frame), in this process:
    per direction (candidates (K, 7) rad, number of valid configurations found); no
    candidates means no valid configuration at the search's resolution."""
    return _ik_chunk((scenario, [np.asarray(d, dtype=float) for d in directions]))


def _segment_chunk(args) -> list:
    """Per job (q0, q1, seed): ((waypoints, method) or None, the clearance of q1 in m)."""
    scenario, jobs = args
    _, scene = _worker_objects(scenario)
    res = []
    for q0, q1, seed in jobs:
        sp = plan_segment(scene, q0, q1, scenario.planning, seed)
        res.append((None if sp is None else (sp.waypoints, sp.method), scene.clearance(q1)))
    return res


def _map(fn, jobs: list, pool: Optional[ProcessPoolExecutor], label: str, progress: bool) -> list:
    """Run ``fn`` over ``jobs`` (each returning a list) in ``pool`` (None: here), in order."""
    out: list = []
    with Progress(label, len(jobs), progress) as bar:
        for r in (map(fn, jobs) if pool is None else pool.map(fn, jobs)):
            out.append(r)
            bar.update()
    return [x for chunk in out for x in chunk]


def _chunks(items: Sequence, n: int) -> list[list]:
    k = max(1, math.ceil(len(items) / n))
    return [list(items[i:i + k]) for i in range(0, len(items), k)]


def choose_views(scenario: Scenario, directions: np.ndarray, reachable: Sequence[int]) -> tuple[list[int], str]:
    """The views of a ``selected`` trajectory among the ``reachable`` candidates (indices into
    ``directions``, (N, 3) sample frame): ``trajectory.select_count`` of them, or as many as
    ``trajectory.select_target`` needs, by ``selection.method``; and a line saying what was chosen."""
    traj, sel = scenario.trajectory, scenario.selection
    k = traj.select_count or None
    if sel.method == "even":
        chosen = list(even(directions, int(k or len(reachable)), allowed=reachable))
        cov = coverage_for(sel, scenario.lab, directions[chosen]) if chosen else None
        score = cov.best() if cov is not None else 0.0
        return chosen, f"{len(chosen)} of {len(reachable)} reachable views, an even subset (completeness {score:.4f})"
    cov = coverage_for(sel, scenario.lab, directions)
    picked = greedy(cov, k=k, target=None if k else traj.select_target, allowed=reachable)
    best = cov.score(list(reachable))
    return list(picked.chosen), (f"{len(picked.chosen)} of {len(reachable)} reachable views, greedy on the "
                                 f"completeness: {picked.score:.4f} (all reachable: {best:.4f})")


# ---------------------------------------------------------------------------------------

def plan_acquisition(scenario: Scenario, use_cache: bool = True, progress: bool = True,
                     log: Log = print, scene=None) -> PlanResult:
    """Plan (or load from the cache) the acquisition the scenario asks for."""
    t0 = time.perf_counter()
    scene = scene or scene_for(scenario)
    env_id = environment_id(scene.describe(), scenario)
    req_id = request_id(scenario)
    cache_dir = Path(scenario.planning.cache_dir)
    if use_cache:
        cached = load_plan(cache_dir, env_id, req_id)
        if cached is not None:
            return PlanResult(cached, True, time.perf_counter() - t0, {})
    workers = max(1, scenario.planning.workers)
    limits = limits_for(scenario.robot.model)
    wps = sample_waypoints(scenario.trajectory)

    # one pool for both parallel stages (the workers build their scene once); they end
    # themselves when this process dies (a killed plan leaves none behind)
    with (ProcessPoolExecutor(max_workers=workers, initializer=exit_with_parent, initargs=(os.getpid(),))
          if workers > 1 else contextlib.nullcontext()) as pool:
        plan, timings = _plan(scenario, scene, (env_id, req_id), wps, workers, pool, limits, progress, log)
    save_plan(plan, cache_dir)
    wall = time.perf_counter() - t0
    timings["total_s"] = wall
    log(f"plan: {len(plan.order)}/{len(wps)} way-points planned, motion {plan.motion_time_s:.1f} s "
        f"({wall:.1f} s to plan)")
    return PlanResult(plan, False, wall, timings)


def _plan(scenario: Scenario, scene, ids: tuple[str, str], wps, workers: int, pool: Optional[ProcessPoolExecutor],
          limits, progress: bool, log: Log) -> tuple[Plan, dict]:
    """Stages 2 to 6 under the identifiers ``ids`` (environment, request); the plan and the
    stages' wall times (s)."""
    pc = scenario.planning
    n = len(wps)
    timings: dict = {}

    # 2. IK candidates
    t = time.perf_counter()
    dirs = [w.direction for w in wps]
    chunks = _chunks(dirs, workers * 32)  # small chunks: the cheap unreachable ones do not unbalance the workers
    found = _map(_ik_chunk, [(scenario, c) for c in chunks], pool, "IK", progress)
    cands = [c for c, _ in found]
    valid_counts = np.array([k for _, k in found], dtype=int)
    timings["ik_s"] = time.perf_counter() - t
    status = np.array(["planned" if len(c) else "unreachable_ik" for c in cands], dtype=object)
    reachable = [i for i in range(n) if len(cands[i])]
    what = (f"complete: candidates on roll {pc.ik_candidate_roll_step_deg:g} x q7 {pc.ik_candidate_q7_step_deg:g} "
            f"deg, none on roll {pc.ik_roll_step_deg:g} x q7 {pc.ik_q7_step_deg:g} deg"
            if pc.ik_search == "complete" else f"seeded, {pc.ik_rolls} rolls")
    log(f"IK ({what}): {len(reachable)}/{n} way-points have valid configurations ({timings['ik_s']:.1f} s)")

    # 2b. the views that matter (trajectory.kind = "selected")
    if scenario.trajectory.kind == "selected":
        t = time.perf_counter()
        chosen, note = choose_views(scenario, np.array(dirs), reachable)
        for i in set(reachable) - set(chosen):
            status[i] = "not_selected"
        reachable = sorted(chosen)
        timings["selection_s"] = time.perf_counter() - t
        log(f"selection: {note} ({timings['selection_s']:.1f} s)")

    # 3.-4. order and candidates
    t = time.perf_counter()
    start_q = home_rad(scenario)
    if scenario.trajectory.order == "optimised":
        order = optimised_order(reachable, cands, start_q, limits)
    else:
        order = list(reachable)
    chosen, est = choose_candidates(order, cands, start_q, limits)
    q_sel = {i: cands[i][k] for i, k in zip(order, chosen, strict=True)}
    timings["order_s"] = time.perf_counter() - t

    # 5. segments, in parallel for consecutive pairs, then the failures one by one
    t = time.perf_counter()
    seq = [start_q] + [q_sel[i] for i in order]
    jobs = [(seq[k], seq[k + 1], scenario.seed * 100003 + k) for k in range(len(order))]
    done = _map(_segment_chunk, [(scenario, c) for c in _chunks(jobs, workers * 32)], pool, "paths", progress)
    first = [r for r, _ in done]
    clear_at = {job[1].tobytes(): c for job, (_, c) in zip(jobs, done, strict=True)}
    pieces = chain_segments(scenario, scene, order, cands, q_sel, start_q, status, first, log)
    timings["segments_s"] = time.perf_counter() - t

    # 6. timing
    final_order = [p.to_index for p in pieces]
    timed = []
    for p in pieces:
        segs = time_path_segments(p.waypoints, limits, scenario.speed_factor)
        timed.append(Piece(p.from_index, p.to_index, p.waypoints, tuple(s.duration_s for s in segs), p.method))
    q_all = np.full((n, 7), np.nan)
    clearance = np.full(n, np.nan)
    for i in final_order:
        q_all[i] = q_sel[i]
        c = clear_at.get(q_sel[i].tobytes())  # measured in the workers, unless another candidate was taken
        clearance[i] = scene.clearance(q_sel[i]) if c is None else c
    plan = Plan(env_id=ids[0], request_id=ids[1], created=datetime.now(timezone.utc).isoformat(timespec="seconds"),
                kind=scenario.trajectory.kind, directions=np.array(dirs), pixels=np.array([w.pixel for w in wps]),
                status=np.array([str(s) for s in status], dtype=str), q=q_all, order=np.array(final_order, dtype=int),
                start_q=start_q, pieces=tuple(timed), valid_counts=valid_counts, clearance_m=clearance)
    return plan, timings


def chain_segments(scenario: Scenario, scene, order: Sequence[int], cands: Sequence[np.ndarray], q_sel: dict,
                   start_q: np.ndarray, status: np.ndarray, first: Optional[list] = None,
                   log: Log = print) -> list[Piece]:
    """Connect start -> order[0] -> order[1] -> ... with collision-free paths.

    ``first[k]`` may hold an already planned (waypoints, method) for the k-th connection
    (None: plan it here). When way-point i+1 cannot be reached from i with its chosen or any
    other candidate, it is marked ``unreachable_path`` in ``status`` and i is connected to
    i+2 (the paper's rule). ``q_sel`` (way-point -> chosen configuration) is updated when
    another candidate is taken. Returns the pieces in visiting order (durations not yet set).
    """
    first = list(first) if first is not None else [None] * len(order)

    pieces: list[Piece] = []
    prev_idx, prev_q = -1, start_q
    k = 0
    while k < len(order):
        idx = order[k]
        res = first[k] if (prev_idx == (order[k - 1] if k > 0 else -1)) else None
        if res is None:
            # try the chosen and then the other candidates of this way-point from where we are
            options = [q_sel[idx]] + [c for c in cands[idx] if not np.array_equal(c, q_sel[idx])]
            for j, q in enumerate(options):
                sp = plan_segment(scene, prev_q, q, scenario.planning, scenario.seed * 100003 + 7919 * k + j)
                if sp is not None:
                    q_sel[idx] = q
                    res = (sp.waypoints, sp.method)
                    break
        if res is None:
            status[idx] = "unreachable_path"
            log(f"  way-point {idx}: no path from {'start' if prev_idx < 0 else prev_idx}; marked unreachable, "
                f"going on to the next")
            k += 1
            continue
        # the next segment was planned from the first choice; if another candidate was taken, replan it
        if k + 1 < len(order) and first[k + 1] is not None and not np.allclose(first[k + 1][0][0], q_sel[idx]):
            first[k + 1] = None
        pieces.append(Piece(prev_idx, idx, np.asarray(res[0]), (), res[1]))
        prev_idx, prev_q = idx, q_sel[idx]
        k += 1
    return pieces
