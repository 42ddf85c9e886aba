"""Which pairs of an initial state start outside the safety region X^S (eqs. 10-14).

The paper's guarantee is conditional: a swarm that *starts* inside the safety region
stays in it. These pure functions say, for any start (random or explicit), which robot
pairs and which robot-obstacle pairs do not satisfy that premise, so that a contact of
such a pair can be told from a controller failure (docs/safety.md, "Safe starts").

Conventions as in `agents.safety`: navigation frame, SI units (m, m/s, m/s²). A robot
pair (i, j) is inside X^S when both views are: X^S_ij (robot i, its a_max) and X^S_ji
(robot j, its a_max). Both share the distance, the range rate and θ (the angle between
v_i − v_j and n_ij equals the one between v_j − v_i and n_ji) and Δr^S grows as a_max
shrinks, so the pair is inside iff it is inside with min(a_i, a_j). An obstacle is a
body that does not sense: only the robot's view X^S_io counts, with l = s_i + s_o, the
obstacle's own velocity and v_rel_max = v_max_i + ||v_o|| (eq. 9).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from agents.safety import head_on_safe_distance, in_safety_region, pair_geometry
from world.sensing import per_robot

__all__ = [
    "KIND_OBSTACLE",
    "KIND_ROBOT",
    "describe",
    "listed",
    "pairs_inside",
    "sensing_needed",
    "unsafe_pairs",
    "unsafe_reach",
]

KIND_ROBOT = "robot"
KIND_OBSTACLE = "obstacle"

FloatArray = NDArray[np.float64]


def pairs_inside(
    p_i: ArrayLike,
    v_i: ArrayLike,
    p_j: ArrayLike,
    v_j: ArrayLike,
    l: ArrayLike,  # noqa: E741 (SPEC name)
    a_max: ArrayLike,
    v_rel_max: ArrayLike,
) -> NDArray[np.bool_]:
    """Element-wise membership of the pairs (i, j) in X^S_ij (eq. 10), shape (K,).

    p_*, v_* (K, 2) m and m/s; l = s_i + s_j, a_max and v_rel_max (K,) or scalars.
    Contact or overlap (dist <= l) is outside.
    """
    pi = np.asarray(p_i, dtype=np.float64).reshape(-1, 2)
    if pi.shape[0] == 0:
        return np.zeros(0, dtype=np.bool_)
    dist, rate, theta, _ = pair_geometry(pi, v_i, p_j, v_j)
    inside = in_safety_region(dist, rate, theta, l, a_max, v_rel_max)
    return np.atleast_1d(np.asarray(inside, dtype=np.bool_))


def unsafe_reach(speed: float, other_speed: float, a_min: float, l_max: float) -> float:
    """Centre distance (m) beyond which no pair can be outside X^S.

    Δr^S(θ) of eq. 8 is largest head-on (θ = 0, eq. 11) and grows with the relative
    speed (at most ``speed + other_speed``), with l and with 1/a_max; eq. 9 holds for
    every state that keeps eq. 1. So a pair farther apart than the head-on safe distance
    at those extremes is inside X^S, and only nearer pairs need checking.
    """
    reach = float(head_on_safe_distance(speed + other_speed, a_min, l_max))
    return reach * (1.0 + 1e-9) + 1e-9


def _vectors(name: str, value: ArrayLike | None, n: int | None) -> FloatArray:
    arr = np.zeros((0, 2)) if value is None else np.asarray(value, dtype=np.float64)
    if arr.size == 0:
        arr = arr.reshape(0, 2)
    if arr.ndim != 2 or arr.shape[1] != 2 or (n is not None and arr.shape[0] != n):
        raise ValueError(f"{name}: expected shape ({'N' if n is None else n}, 2), got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name}: contains non-finite values")
    return arr


def _speeds(v: FloatArray) -> FloatArray:
    return np.hypot(v[:, 0], v[:, 1])


def unsafe_pairs(
    pos: ArrayLike,
    vel: ArrayLike,
    radius: ArrayLike,
    a_max: ArrayLike,
    obstacle_pos: ArrayLike | None = None,
    obstacle_vel: ArrayLike | None = None,
    obstacle_radius: ArrayLike | None = None,
    *,
    v_max: ArrayLike | None = None,
) -> list[tuple[str, int, int]]:
    """The pairs of a state that are outside the safety region X^S, sorted.

    pos, vel (N, 2) m, m/s; radius s_i and a_max (N,) or scalars; obstacles (M, 2),
    (M, 2), (M,). ``v_max`` (N,) gives eq. 9's bound v_rel_max = v_max_i + v_max_j
    (+ ||v_o|| for an obstacle); without it the bound is the pair's actual speeds, which
    eq. 9 then never fails. Returns ``("robot", i, j)`` with i < j, then
    ``("obstacle", i, o)`` (robot i, obstacle index o), each group in increasing order.
    """
    p = _vectors("pos", pos, None)
    n = p.shape[0]
    v = _vectors("vel", vel, n)
    s = per_robot("radius", radius, n, positive=True)
    a = per_robot("a_max", a_max, n, positive=True)
    op = _vectors("obstacle_pos", obstacle_pos, None)
    m = op.shape[0]
    ov = _vectors("obstacle_vel", obstacle_vel if m else None, m)
    orad = per_robot("obstacle_radius", obstacle_radius if m else np.zeros(0), m, positive=False)
    speed = _speeds(v)
    # Without v_max: slightly above the actual speeds (|Δṙ| <= ||v_i|| + ||v_j||).
    if v_max is None:
        vm = speed * (1.0 + 1e-9) + 1e-12
    else:
        vm = per_robot("v_max", v_max, n, positive=True)
    out: list[tuple[str, int, int]] = []
    if n == 0:
        return out
    tree = cKDTree(p)
    top = float(speed.max())
    if n >= 2:
        reach = unsafe_reach(top, top, float(a.min()), 2.0 * float(s.max()))
        pairs = tree.query_pairs(reach, output_type="ndarray").astype(np.int64)
        if pairs.size:
            i, j = pairs[:, 0], pairs[:, 1]
            ok = pairs_inside(
                p[i], v[i], p[j], v[j], s[i] + s[j], np.minimum(a[i], a[j]), vm[i] + vm[j]
            )
            bad = np.lexsort((j[~ok], i[~ok]))
            out += [
                (KIND_ROBOT, int(x), int(y)) for x, y in zip(i[~ok][bad], j[~ok][bad], strict=True)
            ]
    if m:
        ospeed = _speeds(ov)
        reach = unsafe_reach(top, float(ospeed.max()), float(a.min()), float(s.max() + orad.max()))
        sdm = tree.sparse_distance_matrix(cKDTree(op), reach, output_type="ndarray")
        i, o = sdm["i"].astype(np.int64), sdm["j"].astype(np.int64)
        if i.size:
            ok = pairs_inside(p[i], v[i], op[o], ov[o], s[i] + orad[o], a[i], vm[i] + ospeed[o])
            bad = np.lexsort((o[~ok], i[~ok]))
            out += [
                (KIND_OBSTACLE, int(x), int(y))
                for x, y in zip(i[~ok][bad], o[~ok][bad], strict=True)
            ]
    return out


def _worst_partner(
    mine: FloatArray, theirs: FloatArray, own: NDArray[np.intp] | None, brakes: bool
) -> FloatArray:
    """Per row i of ``mine`` (K, 3: v_max, radius, a_max), the largest Δr^C (eq. 11)
    against the rows of ``theirs`` (L, 3): v_max_i + v_j, s_i + s_j, and the smaller
    a_max if the partner ``brakes`` (a robot), a_max_i if not (an obstacle: its
    a_max column is not read). ``own[i]``: a column of ``theirs`` to leave out of row
    i (the robot itself, if no other robot shares its limits), -1 for none. Rows in
    chunks, so that N distinct robots cost O(N) memory, not O(N²)."""
    out = np.zeros(mine.shape[0])
    for lo in range(0, mine.shape[0], 256):
        rows = mine[lo : lo + 256]
        v = rows[:, :1] + theirs[:, 0]
        ll = rows[:, 1:2] + theirs[:, 1]
        a = np.minimum(rows[:, 2:], theirs[:, 2]) if brakes else rows[:, 2:]
        need = np.broadcast_to(head_on_safe_distance(v, a, ll), v.shape).copy()
        if own is not None:
            mask = own[lo : lo + 256]
            hit = mask >= 0
            need[np.nonzero(hit)[0], mask[hit]] = 0.0
        out[lo : lo + 256] = need.max(axis=1) if need.shape[1] else 0.0
    return out


def sensing_needed(
    v_max: ArrayLike,
    radius: ArrayLike,
    a_max: ArrayLike,
    obstacle_vel: ArrayLike | None = None,
    obstacle_radius: ArrayLike | None = None,
) -> FloatArray:
    """The sensing range l^s each robot needs (m), shape (N,).

    SPEC §8: a robot must sense another body at least as far as the head-on safe
    distance of eq. 11 at the largest relative speed the pair can have; beyond l^s a
    pair outside X^S goes unseen, and no controller can keep the guarantee. Robot i
    needs the largest Δr^C over its partners: another robot j at v_max_i + v_max_j,
    l = s_i + s_j and the pair's smaller a_max; an obstacle o (which does not brake) at
    v_max_i + its speed, l = s_i + s_o and a_max_i. 0 for a robot with nothing else in
    the world. Robots with the same limits, and obstacles with the same speed and
    radius, are one partner each: a swarm of a few kinds costs a few evaluations.
    """
    vm = per_robot("v_max", v_max, np.size(v_max), positive=True)
    n = vm.size
    s = per_robot("radius", radius, n, positive=True)
    robots = np.column_stack([vm, s, per_robot("a_max", a_max, n, positive=True)])
    kinds, which, count = np.unique(robots, axis=0, return_inverse=True, return_counts=True)
    which = which.reshape(-1)
    # A kind of one robot is not its own partner; a kind of several is.
    own = np.where(count == 1, np.arange(len(kinds)), -1)
    needed = _worst_partner(kinds, kinds, own, brakes=True)[which]
    ov = _vectors("obstacle_vel", obstacle_vel, None)
    if ov.shape[0]:
        orad = per_robot("obstacle_radius", obstacle_radius, ov.shape[0], positive=False)
        obstacles = np.unique(np.column_stack([_speeds(ov), orad, np.zeros(len(orad))]), axis=0)
        versus = _worst_partner(kinds, obstacles, None, brakes=False)[which]
        needed = np.maximum(needed, versus)
    return np.asarray(needed, dtype=np.float64).reshape(n)


def listed(items: list[str], limit: int = 10) -> str:
    """``a, b, … (+5 more)``: the first ``limit`` items, for a log line."""
    more = len(items) - limit
    return ", ".join(items[:limit]) + (f", … (+{more} more)" if more > 0 else "")


def describe(pairs: list[tuple[str, int, int]], limit: int = 10) -> str:
    """``robot 3–7, obstacle 2–0, … (+5 more)``: a short list for a log line."""
    return listed([f"{kind} {i}–{j}" for kind, i, j in pairs], limit)
