"""Estimated net change of physical neighbours within one beacon period (paper eq. 15).

``Δn_i = n̂^e_i − n̂^l_i``: the expected number of robots entering the disk
D(R_i, l^R_i) during ΔT (robots outside the disk are unknown to R_i and modelled as
uniformly spread over the area S_0, each moving to a uniform point of a disk of
radius ``r = v^m ΔT`` around itself), minus the number of known neighbours whose
constant-velocity prediction ``r_j + v_j ΔT`` leaves the disk.

Conventions: lengths in m, speeds in m/s, times in s, areas in m², positions and
velocities in the navigation frame; one vector is shape (2,), M of them (M, 2).

Cost: p_e needs two quadratures; it factors as ``p_e = γ h(l, r) / S_0`` and
``h`` is memoised per (l, r), which an agent keeps fixed, so a control step costs
one dictionary look-up for n̂^e whatever n_i is.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
from numpy.typing import ArrayLike, NDArray

from agents import _checks

__all__ = [
    "NetChangeEstimator",
    "entry_probability",
    "expected_entering",
    "expected_leaving",
    "lens_area",
    "net_change",
    "predicted_leavers",
]


def lens_area(comm_range: float, r: float, x: float) -> float:
    """Area S_1 (m²) of D(A, l) ∩ D(B, r) with centres x apart, as the paper writes it.

    ``S_1 = α1 l² + α2 r² − r x sin α2`` with α1 = ∠CAB, α2 = ∠CBA from the law of
    cosines. The acos arguments are clipped to [-1, 1], which makes the same formula
    give 0 for disjoint disks and the smaller disk's area when one contains the other.
    """
    return _lens_area(
        _checks.number(comm_range, "comm_range", positive=True),
        _checks.number(r, "r", positive=True),
        _checks.number(x, "x", nonneg=True),
    )


def _lens_area(l_r: float, r: float, x: float) -> float:
    if x == 0.0:
        return math.pi * min(l_r, r) ** 2
    cos_a1 = (x * x + l_r * l_r - r * r) / (2.0 * x * l_r)
    cos_a2 = (x * x + r * r - l_r * l_r) / (2.0 * x * r)
    alpha1 = math.acos(min(1.0, max(-1.0, cos_a1)))
    alpha2 = math.acos(min(1.0, max(-1.0, cos_a2)))
    area = alpha1 * l_r * l_r + alpha2 * r * r - r * x * math.sin(alpha2)
    # Near tangency acos amplifies rounding (error ~ 1e-8 max(l, r)²); keep S_1 a
    # valid area rather than a tiny negative or oversized number.
    return min(max(area, 0.0), math.pi * min(l_r, r) ** 2)


@lru_cache(maxsize=1024)
def _entry_mass(comm_range: float, r: float) -> float:
    """h(l, r) = S_0 p_e / γ (m²): p_e without the density 1/S_0 and the ratio γ."""
    if r < 2.0 * comm_range:
        return _integral(comm_range, r, comm_range, comm_range + r)
    inside = math.pi * comm_range**2 * (r - 2.0 * comm_range) / r
    return inside + _integral(comm_range, r, r - comm_range, r + comm_range)


#: Gauss–Legendre nodes on θ ∈ [0, π] (substituted below), computed once.
_QUADRATURE_NODES = 128


@lru_cache(maxsize=1)
def _nodes() -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    from numpy.polynomial.legendre import leggauss

    theta, weight = leggauss(_QUADRATURE_NODES)
    return (theta + 1.0) * (math.pi / 2.0), weight * (math.pi / 2.0)


def _integral(comm_range: float, r: float, a: float, b: float) -> float:
    """∫_a^b 2 x S_1(x) / r² dx by Gauss–Legendre after x = a + (b − a)(1 − cos θ)/2.

    The lens area vanishes like a power 3/2 at tangency (both ends of the interval);
    the cosine substitution smooths that, so a fixed rule matches adaptive quadrature
    (scipy's quad) to ~1e-10 for r ≥ 1e-2 l (tested) — without importing
    scipy.integrate (0.2 s) in every process that starts a robot.
    """
    theta, weight = _nodes()
    x = a + (b - a) * (1.0 - np.cos(theta)) / 2.0
    dx = (b - a) / 2.0 * np.sin(theta)
    values = np.array([2.0 * xi * _lens_area(comm_range, r, xi) for xi in x.tolist()]) / (r * r)
    return float(np.sum(weight * values * dx))


def entry_probability(comm_range: float, r: float, area: float, gamma: float) -> float:
    """Probability p_e that a robot outside D(R_i, l^R) enters it within ΔT (paper §3).

    Args:
        comm_range: l^R_i, m (> 0).
        r: largest relative displacement within ΔT, ``v^m_ik ΔT``, m (>= 0; 0 gives 0).
        area: S_0, area over which the N robots are spread, m² (> 0).
        gamma: γ_i = (N − n_i − 1)/N, in [0, 1].

    Returns:
        For r < 2l: ∫_l^{l+r} 2 x S_1 γ / (S_0 r²) dx; for r >= 2l:
        π l² (r − 2l) γ / (S_0 r) + ∫_{r−l}^{r+l} 2 x S_1 γ / (S_0 r²) dx.

    Raises:
        ValueError: bad argument, or ``area`` so small for the disks that the
            uniform-density model yields p_e > 1.
    """
    l_r = _checks.number(comm_range, "comm_range", positive=True)
    disp = _checks.number(r, "r", nonneg=True)
    s_0 = _checks.number(area, "area", positive=True)
    ratio = _checks.number(gamma, "gamma", nonneg=True)
    if ratio > 1.0:
        raise ValueError(f"gamma: must be in [0, 1], got {gamma!r}")
    if disp == 0.0 or ratio == 0.0:
        return 0.0
    p_e = ratio * _entry_mass(l_r, disp) / s_0
    if p_e > 1.0:
        raise ValueError(
            f"area: S_0 = {s_0} m² is too small for l^R = {l_r} m and r = {disp} m "
            f"(p_e = {p_e:.3g} > 1); the entry model needs robots spread over a larger area"
        )
    return p_e


def expected_entering(
    n_total: int,
    n_neighbours: int,
    comm_range: float,
    rel_speed_max: float,
    period: float,
    area: float,
) -> float:
    """n̂^e_i = (N − n_i − 1) p_e, with γ_i = (N − n_i − 1)/N inside p_e (as the paper).

    Args:
        n_total: N, robots in the swarm (>= 1).
        n_neighbours: n_i = |N_i| (0 <= n_i <= N − 1).
        comm_range: l^R_i, m.
        rel_speed_max: v^m_ik, largest relative speed, m/s (eq. 9: v_max^i + v_max^k).
        period: beacon period ΔT, s (> 0).
        area: S_0, m².
    """
    total = _checks.count(n_total, "n_total")
    known = _checks.count(n_neighbours, "n_neighbours")
    if total < 1:
        raise ValueError(f"n_total: must be >= 1, got {n_total!r}")
    if known > total - 1:
        raise ValueError(f"n_neighbours: must be <= n_total - 1 = {total - 1}, got {known}")
    speed = _checks.number(rel_speed_max, "rel_speed_max", nonneg=True)
    dt = _checks.number(period, "period", positive=True)
    outside = total - known - 1
    return outside * entry_probability(comm_range, speed * dt, area, outside / total)


def _check_stack(value: ArrayLike, name: str) -> NDArray[np.float64]:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: not a numeric array ({exc})") from exc
    if arr.ndim == 1 and arr.size == 0:
        arr = arr.reshape(0, 2)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ValueError(f"{name}: expected shape (M, 2), got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name}: contains non-finite values")
    return arr


def predicted_leavers(
    own_pos: ArrayLike,
    neighbour_pos: ArrayLike,
    neighbour_vel: ArrayLike,
    comm_range: float,
    horizon: float,
) -> NDArray[np.bool_]:
    """Mask (M,) of the set L_i: ``||r_j + v_j ΔT − r_i(t)|| > l_i``.

    As in the paper, r_i is the robot's current position (its own motion is not
    predicted). ``horizon`` is ΔT in s (>= 0).
    """
    centre = np.asarray(own_pos, dtype=np.float64)
    if centre.shape != (2,) or not np.isfinite(centre).all():
        raise ValueError(f"own_pos: expected 2 finite numbers, got {own_pos!r}")
    pos = _check_stack(neighbour_pos, "neighbour_pos")
    vel = _check_stack(neighbour_vel, "neighbour_vel")
    if pos.shape != vel.shape:
        raise ValueError(f"neighbour_vel: shape {vel.shape} differs from neighbour_pos {pos.shape}")
    l_r = _checks.number(comm_range, "comm_range", positive=True)
    dt = _checks.number(horizon, "horizon", nonneg=True)
    return _leavers(centre, pos, vel, l_r, dt)


def _leavers(
    centre: NDArray[np.float64],
    pos: NDArray[np.float64],
    vel: NDArray[np.float64],
    comm_range: float,
    horizon: float,
) -> NDArray[np.bool_]:
    ahead = pos + vel * horizon - centre
    return np.hypot(ahead[:, 0], ahead[:, 1]) > comm_range


#: Relative band around l² in which :func:`count_leavers` defers to ``np.hypot``.
_HYPOT_BAND = 1e-9


def count_leavers(
    own_pos: NDArray[np.float64],
    neighbour_pos: NDArray[np.float64],
    neighbour_vel: NDArray[np.float64],
    comm_range: float,
    horizon: float,
) -> int:
    """:func:`expected_leaving` for arrays the caller has validated (the agent's step).

    ``own_pos`` (2,), ``neighbour_pos`` and ``neighbour_vel`` (M, 2) finite float64;
    ``comm_range`` > 0 and ``horizon`` >= 0 in m and s.

    The same count as ``_leavers`` without its numpy calls (a few rows per step): the
    offset ``r_j + v_j ΔT − r_i`` is computed in the same float operations, and its
    squared length (relative error < 1e-15) decides unless it lies within
    ``_HYPOT_BAND`` of l², where ``np.hypot`` decides as in ``_leavers``.
    """
    cx, cy = own_pos.tolist()
    limit = comm_range * comm_range
    low, high = limit * (1.0 - _HYPOT_BAND), limit * (1.0 + _HYPOT_BAND)
    leaving = 0
    for (px, py), (vx, vy) in zip(neighbour_pos.tolist(), neighbour_vel.tolist(), strict=True):
        ax, ay = px + vx * horizon - cx, py + vy * horizon - cy
        d2 = ax * ax + ay * ay
        if d2 > high or (d2 >= low and np.hypot(ax, ay) > comm_range):
            leaving += 1
    return leaving


def expected_leaving(
    own_pos: ArrayLike,
    neighbour_pos: ArrayLike,
    neighbour_vel: ArrayLike,
    comm_range: float,
    horizon: float,
) -> int:
    """n̂^l_i = |L_i|, the neighbours predicted outside D(R_i, l_i) after ``horizon`` s."""
    mask = predicted_leavers(own_pos, neighbour_pos, neighbour_vel, comm_range, horizon)
    return int(np.count_nonzero(mask))


def net_change(
    *,
    n_total: int,
    own_pos: ArrayLike,
    neighbour_pos: ArrayLike,
    neighbour_vel: ArrayLike,
    comm_range: float,
    rel_speed_max: float,
    period: float,
    area: float,
) -> float:
    """Δn_i = n̂^e_i − n̂^l_i (eq. 15) over one beacon period.

    Args:
        n_total: N, robots in the swarm.
        own_pos: r_i, m, shape (2,).
        neighbour_pos: r_j of the M = n_i physical neighbours, m, shape (M, 2).
        neighbour_vel: v_j, m/s, shape (M, 2).
        comm_range: l^R_i, m.
        rel_speed_max: v^m, m/s.
        period: ΔT, s; horizon of both estimates.
        area: S_0, m².
    """
    pos = _check_stack(neighbour_pos, "neighbour_pos")
    leaving = expected_leaving(own_pos, pos, neighbour_vel, comm_range, period)
    entering = expected_entering(n_total, pos.shape[0], comm_range, rel_speed_max, period, area)
    return entering - leaving


class NetChangeEstimator:
    """Δn_i of eq. 15 for one robot whose l^R, v^m, ΔT, S_0 and N are fixed.

    Validates everything once at construction (including that S_0 is large enough
    for p_e <= 1 at every n_i) and evaluates the two quadratures once; each
    :meth:`estimate` is then O(M) array work.

    Args:
        comm_range: l^R_i, m.
        rel_speed_max: v^m, m/s (e.g. 2 v_max for a homogeneous swarm).
        period: beacon period ΔT, s; horizon of both estimates.
        area: S_0, m².
        n_total: N, robots in the swarm (>= 1).
    """

    def __init__(
        self,
        *,
        comm_range: float,
        rel_speed_max: float,
        period: float,
        area: float,
        n_total: int,
    ) -> None:
        self.n_total = _checks.count(n_total, "n_total")
        if self.n_total < 1:
            raise ValueError(f"n_total: must be >= 1, got {n_total!r}")
        self.comm_range = _checks.number(comm_range, "comm_range", positive=True)
        self.rel_speed_max = _checks.number(rel_speed_max, "rel_speed_max", nonneg=True)
        self.period = _checks.number(period, "period", positive=True)
        self.area = _checks.number(area, "area", positive=True)
        # Largest γ (n_i = 0) gives the largest p_e: checking it checks every n_i.
        self._p_e_per_gamma = entry_probability(
            self.comm_range, self.rel_speed_max * self.period, self.area, 1.0
        )
        #: estimates in which the robot heard more than N − 1 neighbours (so the
        #: configured N is too small); n̂^e is taken as 0 for them.
        self.excess_neighbour_counts = 0

    def entering(self, n_neighbours: int) -> float:
        """n̂^e = (N − n_i − 1) p_e with γ = (N − n_i − 1)/N; 0 if n_i >= N − 1."""
        outside = self.n_total - _checks.count(n_neighbours, "n_neighbours") - 1
        if outside < 0:
            self.excess_neighbour_counts += 1
            return 0.0
        return outside * (outside / self.n_total) * self._p_e_per_gamma

    def estimate(
        self, own_pos: ArrayLike, neighbour_pos: ArrayLike, neighbour_vel: ArrayLike
    ) -> float:
        """Δn_i = n̂^e − n̂^l for neighbours at ``neighbour_pos`` (M, 2) m moving at
        ``neighbour_vel`` (M, 2) m/s, robot at ``own_pos`` (2,) m."""
        pos = _check_stack(neighbour_pos, "neighbour_pos")
        leaving = expected_leaving(own_pos, pos, neighbour_vel, self.comm_range, self.period)
        return self.entering(pos.shape[0]) - leaving
