"""Exact numpy distances between segments, and between segments and axis-aligned boxes: the
narrow phase of the capsule checks (a capsule is a segment with a radius). Lengths in m."""

from __future__ import annotations

import numpy as np

_EPS = 1e-12



def segment_segment_dist2(p0: np.ndarray, p1: np.ndarray, q0: np.ndarray, q1: np.ndarray) -> np.ndarray:
    """Squared distance between segments [p0, p1] and [q0, q1], each (..., 3) m; returns (...)."""
    d1 = p1 - p0
    d2 = q1 - q0
    r = p0 - q0
    a = np.einsum("...i,...i->...", d1, d1)
    e = np.einsum("...i,...i->...", d2, d2)
    b = np.einsum("...i,...i->...", d1, d2)
    c = np.einsum("...i,...i->...", d1, r)
    f = np.einsum("...i,...i->...", d2, r)
    a_safe = np.where(a > _EPS, a, 1.0)
    e_safe = np.where(e > _EPS, e, 1.0)
    denom = a * e - b * b
    # closest point of the infinite lines (s on p, clamped); parallel or degenerate: s = 0
    s = np.where(denom > _EPS * np.maximum(a * e, _EPS), (b * f - c * e) / np.where(denom > 0, denom, 1.0), 0.0)
    s = np.clip(np.where(a > _EPS, s, 0.0), 0.0, 1.0)
    t = np.where(e > _EPS, (b * s + f) / e_safe, 0.0)
    # t out of [0, 1]: clamp it and recompute s for the clamped t
    t_lo, t_hi = t < 0.0, t > 1.0
    s = np.where(t_lo, np.clip(-c / a_safe, 0.0, 1.0), s)
    s = np.where(t_hi, np.clip((b - c) / a_safe, 0.0, 1.0), s)
    s = np.where(a > _EPS, s, 0.0)
    t = np.clip(t, 0.0, 1.0)
    diff = (p0 + s[..., None] * d1) - (q0 + t[..., None] * d2)
    return np.einsum("...i,...i->...", diff, diff)


def segment_box_dist2(p0: np.ndarray, p1: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Squared distance between segments [p0, p1] and axis-aligned boxes [lo, hi], each (M, 3) m.

    The squared distance to a box along the segment is convex and piecewise quadratic in the
    segment parameter, with breaks where a coordinate crosses a face plane; on every piece the
    quadratic is minimised in closed form, so the result is exact (0 when they intersect).
    """
    d = p1 - p0  # (M, 3)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_lo = (lo - p0) / d
        t_hi = (hi - p0) / d
    brk = np.concatenate([np.zeros((len(d), 1)), np.ones((len(d), 1)), t_lo, t_hi], axis=1)
    brk = np.sort(np.clip(np.nan_to_num(brk, nan=0.0, posinf=1.0, neginf=0.0), 0.0, 1.0), axis=1)  # (M, 8)
    a_t, b_t = brk[:, :-1], brk[:, 1:]  # the 7 pieces
    mid = 0.5 * (a_t + b_t)
    x = p0[:, None, :] + mid[..., None] * d[:, None, :]  # (M, 7, 3)
    below = x < lo[:, None, :]
    above = x > hi[:, None, :]
    bound = np.where(below, lo[:, None, :], hi[:, None, :])
    active = below | above
    dd = np.where(active, d[:, None, :], 0.0)
    qa = np.einsum("mkj,mkj->mk", dd, dd)
    qb = np.einsum("mkj,mkj->mk", dd, np.where(active, p0[:, None, :] - bound, 0.0))
    t_star = np.clip(np.where(qa > _EPS, -qb / np.where(qa > _EPS, qa, 1.0), a_t), a_t, b_t)
    xs = p0[:, None, :] + t_star[..., None] * d[:, None, :]
    gap = np.maximum(np.maximum(lo[:, None, :] - xs, xs - hi[:, None, :]), 0.0)
    return np.einsum("mkj,mkj->mk", gap, gap).min(axis=1)
