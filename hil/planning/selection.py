"""Choose the views that matter: greedy on the completeness score, certified by an integer program.

``hil.planning.completeness`` scores a set of source positions. Here:

* ``greedy(coverage, k | target)``: add, one at a time, the candidate with the largest gain in
  completeness (ties to the lower index), until ``k`` are chosen or the completeness reaches
  ``target`` times what every candidate gives together. The score is monotone submodular, so
  the greedy set of size k scores at least ``(1 - 1/e)`` of the best set of size k
  (Nemhauser, Wolsey and Fisher 1978).
* ``optimal(coverage, k)``: the best set of size k by a mixed-integer program, solved by
  HiGHS through ``scipy.optimize.milp``::

      maximise  sum_e w_e y_e
      s.t.      r y_e - sum_i a_ie x_i <= 0     (y_e <= c_e / r)
                sum_i x_i = k,  x_i in {0, 1},  0 <= y_e <= 1

  with ``a_ie = 1`` when candidate i measures element e. Elements measured by the same
  candidates are merged first (their weights add), and elements no candidate measures are
  dropped: the program is exact on the rest. Within its time limit HiGHS returns the best
  set it found and an upper bound on the optimum (its dual bound), so the greedy set's gap
  to the optimum is certified: ``gap = (bound - greedy) / bound``, 0 when solved to
  optimality with the greedy value.
* ``even(directions, k)``: the baseline, ``k`` of the candidates spread evenly over the
  sphere (each matched one-to-one to a Fibonacci lattice, as ``trajectory.count``).
* ``brute_force(coverage, k)``: every k-subset, for tests on tiny instances.

Units: the completeness is a fraction in [0, 1]; times in s.
"""

from __future__ import annotations

import itertools
import math
import time
from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np
from scipy.optimize import Bounds, LinearConstraint, milp
from scipy.sparse import csc_matrix, hstack, identity

from hil.planning.completeness import Coverage
from hil.planning.sampling import fibonacci_subset


@dataclass(frozen=True)
class Selection:
    """Chosen candidates (indices, in the order chosen), the completeness after each pick, and
    the wall time (s)."""

    chosen: tuple[int, ...]
    scores: tuple[float, ...]
    wall_s: float

    @property
    def score(self) -> float:
        return self.scores[-1] if self.scores else 0.0


@dataclass(frozen=True)
class Optimum:
    """The integer program's result: its best set (indices), that set's completeness, an upper
    bound on the best completeness of any k-set, whether it was proven optimal, the wall time
    (s), and the size of the program (candidates, merged elements)."""

    chosen: tuple[int, ...]
    value: float
    bound: float
    optimal: bool
    wall_s: float
    size: tuple[int, int]

    def gap(self, value: float) -> float:
        """The certified relative gap of a set scoring ``value``: (bound - value) / bound, >= 0."""
        return max(0.0, (self.bound - value) / self.bound) if self.bound > 0 else 0.0


def greedy(cov: Coverage, k: Optional[int] = None, target: Optional[float] = None,
           allowed: Optional[Sequence[int]] = None) -> Selection:
    """Greedy maximisation of the completeness over the candidates ``allowed`` (default all).

    Stops after ``k`` picks, or once the completeness reaches ``target`` x ``cov.best()`` of
    the allowed candidates, or when no candidate adds anything (whichever is first).
    """
    t0 = time.perf_counter()
    if (k is None) == (target is None):
        raise ValueError("greedy: give exactly one of k and target")
    pool = np.arange(cov.n_sources) if allowed is None else np.asarray(list(allowed), dtype=int)
    limit = len(pool) if k is None else min(int(k), len(pool))
    r = cov.redundancy
    goal = math.inf if target is None else float(target) * cov.score(pool.tolist())
    sub = cov.cover[pool].tocsr()
    counts = np.zeros(sub.shape[1])
    free = np.ones(len(pool), dtype=bool)
    chosen: list[int] = []
    scores: list[float] = []
    value = 0.0
    while len(chosen) < limit and value < goal - 1e-12:
        residual = cov.weights * (counts < r) / r  # what one more source adds to each element
        gains = sub @ residual
        gains[~free] = -1.0
        j = int(np.argmax(gains))
        if gains[j] <= 0.0:
            break
        free[j] = False
        row = sub.indices[sub.indptr[j]:sub.indptr[j + 1]]
        counts[row] += 1
        value = float(cov.weights @ np.minimum(counts, r)) / r
        chosen.append(int(pool[j]))
        scores.append(value)
    return Selection(tuple(chosen), tuple(scores), time.perf_counter() - t0)


def brute_force(cov: Coverage, k: int) -> tuple[tuple[int, ...], float]:
    """The best k-subset of the candidates by enumeration (tiny instances only): (set, value)."""
    best: tuple[tuple[int, ...], float] = ((), -1.0)
    for combo in itertools.combinations(range(cov.n_sources), k):
        v = cov.score(combo)
        if v > best[1] + 1e-12:
            best = (combo, v)
    return best


def merged_elements(cov: Coverage) -> tuple[csc_matrix, np.ndarray]:
    """The coverage with elements of identical columns merged (weights added) and elements
    no candidate measures dropped: ((S, E') 0/1 matrix, (E',) weights)."""
    a = cov.cover.tocsc()
    a.sort_indices()
    groups: dict[bytes, int] = {}
    cols: list[np.ndarray] = []
    weights: list[float] = []
    for e in range(a.shape[1]):
        rows = a.indices[a.indptr[e]:a.indptr[e + 1]]
        if not len(rows):
            continue
        key = rows.tobytes()
        g = groups.get(key)
        if g is None:
            groups[key] = len(cols)
            cols.append(rows)
            weights.append(float(cov.weights[e]))
        else:
            weights[g] += float(cov.weights[e])
    if not cols:
        return csc_matrix((a.shape[0], 0)), np.zeros(0)
    indices = np.concatenate(cols)
    indptr = np.concatenate([[0], np.cumsum([len(c) for c in cols])])
    m = csc_matrix((np.ones(len(indices)), indices, indptr), shape=(a.shape[0], len(cols)))
    return m, np.asarray(weights)


def optimal(cov: Coverage, k: int, time_limit_s: float = 60.0) -> Optimum:
    """The best k-set by the integer program of the module docstring, within ``time_limit_s``."""
    t0 = time.perf_counter()
    a, w = merged_elements(cov)
    s, e = a.shape
    r = cov.redundancy
    k = min(int(k), s)
    c = np.concatenate([np.zeros(s), -w])
    coupling = hstack([-a.T, r * identity(e, format="csc")], format="csc")
    count = np.concatenate([np.ones(s), np.zeros(e)])[None, :]
    res = milp(c, integrality=np.concatenate([np.ones(s), np.zeros(e)]), bounds=Bounds(0.0, 1.0),
               constraints=[LinearConstraint(coupling, -np.inf, 0.0), LinearConstraint(count, k, k)],
               options={"time_limit": float(time_limit_s), "disp": False})
    if res.x is None:
        raise RuntimeError(f"the integer program found no solution in {time_limit_s} s ({res.message})")
    chosen = tuple(int(i) for i in np.flatnonzero(res.x[:s] > 0.5))
    value = cov.score(chosen)
    dual = getattr(res, "mip_dual_bound", None)
    bound = -float(dual) if dual is not None and np.isfinite(dual) else math.inf
    proven = res.status == 0
    if proven:
        bound = min(bound, value + 1e-9) if np.isfinite(bound) else value
    return Optimum(chosen, value, max(bound, value), proven, time.perf_counter() - t0, (s, e))


def even(directions: np.ndarray, k: int, allowed: Optional[Sequence[int]] = None) -> tuple[int, ...]:
    """``k`` of the candidate ``directions`` (N, 3) (those ``allowed``, default all) spread evenly
    over the sphere: matched one-to-one to a Fibonacci lattice of k points. Sorted indices."""
    pool = np.arange(len(directions)) if allowed is None else np.asarray(list(allowed), dtype=int)
    if k >= len(pool):
        return tuple(int(i) for i in pool)
    picked = fibonacci_subset(np.asarray(directions, float)[pool], int(k))
    return tuple(sorted(int(pool[i]) for i in picked))
