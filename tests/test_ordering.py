"""Candidate choice and visiting order: the optimiser's estimated times are what it claims."""

import itertools

import numpy as np

from drivers.robot_model import limits_for
from hil.planning.ordering import choose_candidates, optimised_order, segment_time_estimate

LIM = limits_for("panda")


def test_time_estimate_is_the_slowest_joint_and_symmetric():
    qa = np.zeros(7)
    qb = np.array([0.5, 0, 0, 0, 0, 0, 0])
    t = segment_time_estimate(qa, qb, LIM)
    assert t == segment_time_estimate(qb, qa, LIM)
    assert t > segment_time_estimate(qa, qb / 2, LIM) > 0
    # a long move is about d/v + v/a + a/j
    qc = np.array([4.0, 0, 0, 0, 0, 0, 0])
    assert abs(segment_time_estimate(qa, qc, LIM) - (4 / 2.175 + 2.175 / 15 + 15 / 7500)) < 1e-12


def test_viterbi_matches_brute_force():
    rng = np.random.default_rng(0)
    cands = [rng.uniform(-1, 1, (3, 7)) for _ in range(5)]
    order = [0, 1, 2, 3, 4]
    start = np.zeros(7)
    chosen, cost = choose_candidates(order, cands, start, LIM)
    best = min(itertools.product(range(3), repeat=5),
               key=lambda ks: sum(segment_time_estimate(a, b, LIM) for a, b in
                                  zip([start] + [cands[i][k] for i, k in zip(order, ks, strict=True)][:-1],
                                      [cands[i][k] for i, k in zip(order, ks, strict=True)], strict=True)))
    assert tuple(chosen) == best
    path = [start] + [cands[i][k] for i, k in zip(order, chosen, strict=True)]
    assert abs(cost - sum(segment_time_estimate(a, b, LIM) for a, b in zip(path[:-1], path[1:], strict=True))) < 1e-9


def test_optimised_order_visits_each_once_and_beats_a_shuffled_order():
    rng = np.random.default_rng(1)
    # way-points on a noisy 1-D curve in joint space, listed in a scrambled order
    t = rng.permutation(np.linspace(0, 2, 60))
    cands = [np.array([[ti, np.sin(3 * ti), 0, -1.5, 0, 1.5, 0]]) + rng.normal(0, 0.01, (2, 7)) for ti in t]
    start = np.array([0, 0, 0, -1.5, 0, 1.5, 0.0])
    idx = list(range(60))
    order = optimised_order(idx, cands, start, LIM)
    assert sorted(order) == idx
    _, t_opt = choose_candidates(order, cands, start, LIM)
    _, t_given = choose_candidates(idx, cands, start, LIM)
    assert t_opt < 0.5 * t_given


def _path_time(order, cands, start, k=0):
    path = [start] + [cands[i][k] for i in order]
    return sum(float(segment_time_estimate(a, b, LIM)) for a, b in zip(path[:-1], path[1:], strict=True))


def test_the_first_waypoint_is_optimised_too_with_the_start_leg_cost():
    """Seven way-points on a line in joint 1, the start pose far off in joint 2 but nearer one
    end: the nearest neighbour takes the middle way-point first (all are about as far from the
    start, joint 2 dominates) and must come back; the best tour starts at the end nearer the
    start pose and sweeps once. Before issue 11 the first way-point was never moved."""
    xs = [0.0, 0.5, -0.5, 1.0, -1.0, 1.5, -1.5]  # index 0 in the middle
    cands = [np.array([[x, 0.0, 0, -1.5, 0, 1.5, 0]]) for x in xs]
    idx = list(range(len(xs)))
    for start_j1, best_first in ((-1.0, 6), (1.0, 5)):  # the start leg decides which end
        start = np.array([start_j1, 2.0, 0, -1.5, 0, 1.5, 0])
        order = optimised_order(idx, cands, start, LIM)
        assert sorted(order) == idx
        best = min(itertools.permutations(idx), key=lambda o: _path_time(o, cands, start))
        assert order[0] == best_first == best[0], (order, best)
        assert abs(_path_time(order, cands, start) - _path_time(best, cands, start)) < 1e-9
