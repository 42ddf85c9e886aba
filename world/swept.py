"""Gaps between bodies over a whole control step, not only at its ends.

Eq. 16 moves every body in a straight line during a step: r(k+1) = r(k) + v(k) ΔT_c,
so the relative position of two bodies is d(s) = d_k + s (d_{k+1} − d_k), s ∈ [0, 1],
and their closest approach during the step has a closed form. Checking only the
sampled positions would miss two robots that pass through each other between ticks
(at 4 m/s of closing speed and ΔT_c = 0.5 s they move 2 m, ten body radii).

Conventions: positions in m, arrays (N, 2); radii in m, (N,). Pure numpy + scipy.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

__all__ = ["segment_min_distance", "swept_obstacle_gaps", "swept_robot_gaps"]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]


def segment_min_distance(d0: FloatArray, d1: FloatArray) -> FloatArray:
    """min over s ∈ [0, 1] of ‖d0 + s (d1 − d0)‖, row by row ((M, 2) → (M,), m)."""
    w = d1 - d0
    ww = np.einsum("ij,ij->i", w, w)
    with np.errstate(invalid="ignore", divide="ignore"):
        s = np.where(ww > 0.0, -np.einsum("ij,ij->i", d0, w) / ww, 0.0)
    s = np.clip(s, 0.0, 1.0)
    closest = d0 + s[:, None] * w
    return np.hypot(closest[:, 0], closest[:, 1])


def _candidates(
    prev: FloatArray, now: FloatArray, reach: float, tree: cKDTree | None
) -> tuple[IntArray, IntArray]:
    """Pairs (a < b) of bodies that can come within ``reach`` (m) of each other in the step.

    Two bodies whose end positions are farther apart than reach plus both
    displacements cannot have been within reach at any point of the step.
    """
    if prev.shape[0] < 2:
        empty = np.zeros(0, dtype=np.intp)
        return empty, empty
    moved = np.hypot(*(now - prev).T)
    tree = cKDTree(now) if tree is None else tree
    pairs = tree.query_pairs(r=reach + 2.0 * float(moved.max()), output_type="ndarray")
    return pairs[:, 0].astype(np.intp), pairs[:, 1].astype(np.intp)


def swept_robot_gaps(
    prev: FloatArray,
    now: FloatArray,
    radius: FloatArray,
    reach: float,
    tree: cKDTree | None = None,
) -> tuple[IntArray, IntArray, FloatArray]:
    """Robot pairs (a, b, gap) whose surfaces came within ``reach`` (m) during the step.

    gap = closest centre distance over the step − (s_a + s_b), in m (negative: contact).
    Only pairs with gap < reach are returned, a < b, sorted by (a, b). ``tree``: a
    cKDTree the caller already built over ``now`` (the world shares one per tick).
    """
    a, b = _candidates(prev, now, reach + 2.0 * float(radius.max(initial=0.0)), tree)
    if a.size == 0:
        return a, b, np.zeros(0)
    gap = segment_min_distance(prev[b] - prev[a], now[b] - now[a]) - radius[a] - radius[b]
    keep = gap < reach
    order = np.lexsort((b[keep], a[keep]))
    return a[keep][order], b[keep][order], gap[keep][order]


def swept_obstacle_gaps(
    prev: FloatArray,
    now: FloatArray,
    radius: FloatArray,
    obs_prev: FloatArray,
    obs_now: FloatArray,
    obs_radius: FloatArray,
    reach: float,
) -> tuple[IntArray, IntArray, FloatArray]:
    """Robot–obstacle pairs (robot i, obstacle m, gap) within ``reach`` (m) during the step.

    Obstacles move in straight lines too (constant velocity). Sorted by (i, m).
    """
    if prev.shape[0] == 0 or obs_prev.shape[0] == 0:
        empty = np.zeros(0, dtype=np.intp)
        return empty, empty, np.zeros(0)
    moved = float(np.hypot(*(now - prev).T).max())
    obs_moved = float(np.hypot(*(obs_now - obs_prev).T).max())
    search = reach + float(radius.max()) + float(obs_radius.max()) + moved + obs_moved
    hits = cKDTree(obs_now).query_ball_point(now, r=search)
    i = np.repeat(np.arange(now.shape[0], dtype=np.intp), [len(h) for h in hits])
    m = np.fromiter((j for h in hits for j in sorted(h)), dtype=np.intp, count=i.size)
    if i.size == 0:
        return i, m, np.zeros(0)
    gap = (
        segment_min_distance(obs_prev[m] - prev[i], obs_now[m] - now[i]) - radius[i] - obs_radius[m]
    )
    keep = gap < reach
    return i[keep], m[keep], gap[keep]
