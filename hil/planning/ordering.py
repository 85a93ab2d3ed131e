"""Visiting order of the way-points and the choice of one IK candidate per way-point.

The arm stops at every way-point, so a scan's motion time is the sum of rest-to-rest
segment times. ``segment_time_estimate`` bounds such a time from below by the slowest
joint's own time-optimal rest-to-rest move (velocity and acceleration limits; the jerk adds
roughly a/j), which is what a straight, path-parameter-timed segment costs up to a few
percent. On that cost:

- ``choose_candidates`` picks one candidate per way-point along a fixed order by dynamic
  programming (Viterbi): the sequence with the least total estimated time. Wrist unwinding
  (a joint swinging through most of its range between neighbours) is exactly what this
  avoids, since it costs time.
- ``optimised_order`` builds a tour: greedy nearest neighbour over (way-point, candidate)
  pairs from the start configuration, then 2-opt moves on the estimated-time matrix until no
  move gains (the leg from the start configuration included, so the first way-point can
  change), and the candidates re-chosen by ``choose_candidates`` on the final order.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from drivers.robot_model import JointLimits


def segment_time_estimate(qa: np.ndarray, qb: np.ndarray, limits: JointLimits) -> np.ndarray:
    """Estimated rest-to-rest time (s) of straight joint moves qa -> qb (broadcasting over
    leading axes; last axis = 7 joints): the slowest joint's time-optimal move."""
    d = np.abs(np.asarray(qb) - np.asarray(qa))
    v, a, j = limits.dq_max, limits.ddq_max, limits.dddq_max
    short = 2.0 * np.sqrt(d / a)  # accelerate, then decelerate, without reaching v
    long_ = d / v + v / a
    t = np.where(d < v * v / a, short, long_) + np.where(d > 0, a / j, 0.0)
    return t.max(axis=-1)


def choose_candidates(order: Sequence[int], candidates: Sequence[np.ndarray], start_q: np.ndarray,
                      limits: JointLimits) -> tuple[list[int], float]:
    """Pick one candidate per way-point along ``order`` minimising the estimated motion time.

    Args:
        order: way-point indices in visiting order (each must have >= 1 candidate).
        candidates: per way-point index, an (n_i, 7) array of joint configurations, rad.
        start_q: the configuration before the first way-point, rad.
    Returns:
        (chosen candidate index per entry of ``order``, estimated total time in s).
    """
    if not len(order):
        return [], 0.0
    first = np.asarray(candidates[order[0]])
    cost = segment_time_estimate(start_q[None], first, limits)  # (n0,)
    back: list[np.ndarray] = []
    prev = first
    for idx in order[1:]:
        cur = np.asarray(candidates[idx])
        step = segment_time_estimate(prev[:, None, :], cur[None, :, :], limits)  # (n_prev, n_cur)
        total = cost[:, None] + step
        arg = np.argmin(total, axis=0)
        back.append(arg)
        cost = total[arg, np.arange(len(cur))]
        prev = cur
    k = int(np.argmin(cost))
    best = float(cost[k])
    chosen = [k]
    for arg in reversed(back):
        k = int(arg[k])
        chosen.append(k)
    chosen.reverse()
    return chosen, best


def optimised_order(indices: Sequence[int], candidates: Sequence[np.ndarray], start_q: np.ndarray,
                    limits: JointLimits, max_passes: int = 200) -> list[int]:
    """A visiting order of ``indices`` with a short estimated motion time (see module doc).

    Deterministic: ties break towards the lower index.
    """
    idx = list(indices)
    n = len(idx)
    if n <= 2:
        return idx
    # nearest neighbour over (way-point, candidate) pairs
    owner = np.concatenate([np.full(len(candidates[i]), k) for k, i in enumerate(idx)])
    allq = np.vstack([np.asarray(candidates[i]) for i in idx])
    seq_wp, seq_q = [], []
    cur = np.asarray(start_q, dtype=float)
    for _ in range(n):
        t = segment_time_estimate(cur[None], allq, limits)
        best = int(np.argmin(t))  # the rows keep their order: ties still go to the lower index
        k = int(owner[best])
        seq_wp.append(k)
        seq_q.append(allq[best])
        cur = allq[best]
        left = owner != k  # drop the visited way-point's candidates
        owner, allq = owner[left], allq[left]
    # 2-opt on the chosen configurations (reversing a stretch keeps its candidates). The
    # start pose is node n, fixed first in the tour: a reversal right after it changes the
    # first leg (cost start_cost) and so the first way-point; the tour is open at the end.
    q = np.array(seq_q)
    dist = np.zeros((n + 1, n + 1))
    dist[:n, :n] = segment_time_estimate(q[:, None, :], q[None, :, :], limits)
    dist[n, :n] = segment_time_estimate(np.asarray(start_q, dtype=float)[None], q, limits)  # start_cost
    dist[:n, n] = dist[n, :n]  # (never used: nothing returns to the start)
    seq = np.concatenate([[n], np.arange(n)])
    for _ in range(max_passes):
        improved = False
        for i in range(0, n - 1):
            a = seq[i]
            b = seq[i + 1]
            c = seq[i + 2:]
            d = np.append(seq[i + 3:], -1)
            # gain of reversing seq[i+1 .. k] for every k >= i+2
            old = dist[a, b] + np.where(d >= 0, dist[c, np.maximum(d, 0)], 0.0)
            new = dist[a, c] + np.where(d >= 0, dist[b, np.maximum(d, 0)], 0.0)
            gain = old - new
            k = int(np.argmax(gain))
            if gain[k] > 1e-9:
                seq[i + 1:i + 3 + k] = seq[i + 1:i + 3 + k][::-1]
                improved = True
        if not improved:
            break
    seq = seq[1:]
    return [idx[seq_wp[s]] for s in seq]
