"""Safety region of the paper (Section 2, eqs. 7-14) and its discrete-time escape sets.

Conventions (SPEC §7), all quantities in the navigation frame, SI units:

* ``n_ij = (r_j - r_i) / ||r_j - r_i||`` is the unit vector from robot i to object j.
* ``theta_ij`` in [0, pi] is the angle between ``v_i - v_j`` and ``n_ij``; theta = 0 means
  i heads straight at j, theta > pi/2 means the pair is separating.
* ``l = s_i + s_j`` (m) is the Minkowski sum of the two radii (i is treated as a point).
* The range rate ``(v_j - v_i) . n_ij`` (m/s) is negative when the pair closes.
* ``rel_speed = ||v_i - v_j||`` (m/s); the paper's ``r^m = rel_speed**2 / a_max`` (m).

The paper functions are vectorised over numpy arrays (broadcasting); scalar inputs give a
Python ``float`` (or ``bool``).

The second half of the module builds what the controller needs (docs/safety.md): two
*escapes* per object, each a set of next states that is controlled-invariant for the
discrete-time model of eq. 16 and collision-free.

* **braking**: the closing speed along ``n`` stays below a braking curve ``V(d)``, the
  largest speed from which a constant deceleration ``a_brake`` applied once per step of
  ``dt`` stops before the clearance ``d - l`` is used up (see
  :func:`discrete_braking_speed`);
* **miss**: the relative velocity lies in the half-plane tangent to the velocity-obstacle
  cone on its current side, so straight relative motion never touches the disk (the first
  clause ``theta >= theta^c`` of eq. 10).

:func:`escape_halfspace` evaluates both for one object, picks the one with the larger
margin and returns it as one linear constraint on the next relative velocity
(:func:`escape_halfspaces` does the same for a batch).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "critical_angle",
    "discrete_braking_speed",
    "escape_halfspace",
    "escape_halfspaces",
    "head_on_safe_distance",
    "in_safety_region",
    "pair_geometry",
    "robot_in_safety_region",
    "safe_distance",
    "safety_speed",
]

FloatArray = NDArray[np.float64]


def _finite(name: str, value: ArrayLike) -> FloatArray:
    """Return ``value`` as a float array, or raise ValueError naming ``name``."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be numeric, got {value!r}") from exc
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return arr


def _positive(name: str, value: ArrayLike) -> FloatArray:
    arr = _finite(name, value)
    if np.any(arr <= 0.0):
        raise ValueError(f"{name} must be > 0, got {value!r}")
    return arr


def _non_negative(name: str, value: ArrayLike) -> FloatArray:
    arr = _finite(name, value)
    if np.any(arr < 0.0):
        raise ValueError(f"{name} must be >= 0, got {value!r}")
    return arr


def _angle(name: str, value: ArrayLike) -> FloatArray:
    arr = _finite(name, value)
    if np.any((arr < 0.0) | (arr > np.pi)):
        raise ValueError(f"{name} must lie in [0, pi], got {value!r}")
    return arr


def _out(arr: FloatArray) -> Any:
    """Scalars leave as float, arrays as arrays."""
    return float(arr) if arr.ndim == 0 else arr


def critical_angle(dist: ArrayLike, l: ArrayLike) -> Any:  # noqa: E741 (SPEC name)
    """Critical velocity angle theta^c = asin(l / dist) of eq. 7 (rad).

    ``dist`` (m) is the centre distance, ``l`` (m) the Minkowski radius. For ``dist <= l``
    (contact or overlap) every direction is critical and pi/2 is returned.
    """
    d = _non_negative("dist", dist)
    ll = _positive("l", l)
    d, ll = np.broadcast_arrays(d, ll)
    ratio = np.divide(ll, d, out=np.full(d.shape, 2.0), where=d > ll)
    return _out(np.where(d > ll, np.arcsin(np.minimum(ratio, 1.0)), np.pi / 2))


def safe_distance(theta: ArrayLike, rel_speed: ArrayLike, a_max: ArrayLike, l: ArrayLike) -> Any:  # noqa: E741 (SPEC name)
    """Safe distance Delta r^S(theta) of eq. 8 (m).

    ``sqrt(r^2 sin^2 theta + l^2 + 2 l r) - r sin theta`` with ``r = rel_speed^2 / a_max``:
    the distance at which turning with ``a_max`` perpendicular to the relative velocity
    just grazes the disk of radius ``l``. Evaluated in the algebraically equal form
    ``(l^2 + 2 l r) / (sqrt(...) + r sin theta)``, which does not cancel for large r.
    """
    th = _angle("theta", theta)
    v = _non_negative("rel_speed", rel_speed)
    a = _positive("a_max", a_max)
    ll = _positive("l", l)
    r = v * v / a
    rs = r * np.sin(th)
    num = ll * ll + 2.0 * ll * r
    return _out(np.asarray(num / (np.sqrt(rs * rs + num) + rs), dtype=np.float64))


def head_on_safe_distance(rel_speed: ArrayLike, a_max: ArrayLike, l: ArrayLike) -> Any:  # noqa: E741 (SPEC name)
    """Head-on safe distance Delta r^C of eq. 11 (m): ``(r^C)^2 - v^2 / (a_max / 2l) = l^2``."""
    v = _non_negative("rel_speed", rel_speed)
    a = _positive("a_max", a_max)
    ll = _positive("l", l)
    return _out(np.asarray(np.sqrt(ll * ll + v * v * 2.0 * ll / a), dtype=np.float64))


def safety_speed(dist: ArrayLike, theta: ArrayLike, a_max: ArrayLike, l: ArrayLike) -> Any:  # noqa: E741 (SPEC name)
    """Safety relative speed v^S of eq. 13 (m/s), the inverse of eq. 8 in ``rel_speed``.

    ``sqrt(a_max (dist^2 - l^2) / (2 (l - dist sin theta)))``. Where the denominator is
    ``<= 0`` the relative velocity misses the disk (theta beyond theta^c) and no speed is
    unsafe: +inf. For ``dist <= l`` (contact) no speed is safe: 0.
    """
    d = _non_negative("dist", dist)
    th = _angle("theta", theta)
    a = _positive("a_max", a_max)
    ll = _positive("l", l)
    d, th, a, ll = np.broadcast_arrays(d, th, a, ll)
    den = 2.0 * (ll - d * np.sin(th))
    num = a * (d * d - ll * ll)
    ok = (den > 0.0) & (d > ll)
    ratio = np.divide(num, den, out=np.zeros(d.shape), where=ok)
    speed = np.where(ok, np.sqrt(np.maximum(ratio, 0.0)), np.where(d <= ll, 0.0, np.inf))
    return _out(np.asarray(speed, dtype=np.float64))


def in_safety_region(
    dist: ArrayLike,
    range_rate: ArrayLike,
    theta: ArrayLike,
    l: ArrayLike,  # noqa: E741 (SPEC name)
    a_max: ArrayLike,
    v_rel_max: ArrayLike,
) -> Any:
    """Membership of the triple (dist, range_rate, theta) in X^S_ij of eq. 10.

    Reading of eq. 10 (docs/safety.md): ``dist > l`` and ``|range_rate| <= v_rel_max``
    (eq. 9) and (``theta >= theta^c`` or ``dist >= Delta r^S(theta)``), with the relative
    speed recovered as ``|range_rate| / cos theta`` as the paper does below eq. 8.
    Returns False when ``dist <= l``.
    """
    d = _non_negative("dist", dist)
    rr = _finite("range_rate", range_rate)
    th = _angle("theta", theta)
    ll = _positive("l", l)
    a = _positive("a_max", a_max)
    vm = _non_negative("v_rel_max", v_rel_max)
    d, rr, th, ll, a, vm = np.broadcast_arrays(d, rr, th, ll, a, vm)
    apart = d > ll
    theta_c = np.where(apart, np.arcsin(np.minimum(ll / np.where(apart, d, 1.0), 1.0)), np.pi / 2)
    misses = th >= theta_c
    # theta < theta^c <= pi/2 here, so cos(theta) > 0 wherever it is used.
    cos_th = np.where(misses, 1.0, np.cos(th))
    rel_speed = np.abs(rr) / np.maximum(cos_th, 1e-300)
    r = rel_speed * rel_speed / a
    rs = r * np.sin(th)
    num = ll * ll + 2.0 * ll * r
    far_enough = d >= num / (np.sqrt(rs * rs + num) + rs)
    inside = apart & (np.abs(rr) <= vm) & (misses | far_enough)
    return bool(inside) if inside.ndim == 0 else inside


def pair_geometry(
    r_i: ArrayLike, v_i: ArrayLike, r_j: ArrayLike, v_j: ArrayLike
) -> tuple[Any, Any, Any, Any]:
    """(dist, range_rate, theta, rel_speed) of robot i and object j.

    Positions (m) and velocities (m/s) in the navigation frame, shape (..., 2). Degenerate
    cases: no relative motion gives theta = pi/2 (nothing approaches); coincident centres
    give theta = 0 and range_rate = -rel_speed (treated as head-on, the worst case).
    """
    ri = _finite("r_i", r_i)
    vi = _finite("v_i", v_i)
    rj = _finite("r_j", r_j)
    vj = _finite("v_j", v_j)
    for name, arr in (("r_i", ri), ("v_i", vi), ("r_j", rj), ("v_j", vj)):
        if arr.ndim == 0 or arr.shape[-1] != 2:
            raise ValueError(f"{name} must have shape (..., 2), got {arr.shape}")
    rel = rj - ri
    w = vi - vj
    dist = np.linalg.norm(rel, axis=-1)
    speed = np.linalg.norm(w, axis=-1)
    safe_d = np.where(dist > 0.0, dist, 1.0)
    n = rel / safe_d[..., None]
    closing = np.sum(w * n, axis=-1)
    cos_th = np.clip(closing / np.where(speed > 0.0, speed, 1.0), -1.0, 1.0)
    theta = np.where(speed > 0.0, np.arccos(cos_th), np.pi / 2)
    theta = np.where(dist > 0.0, theta, 0.0)
    range_rate = np.where(dist > 0.0, -closing, -speed)
    return _out(dist), _out(range_rate), _out(theta), _out(speed)


def robot_in_safety_region(
    r_i: ArrayLike,
    v_i: ArrayLike,
    s_i: float,
    a_max_i: float,
    v_max_i: float,
    others_pos: ArrayLike,
    others_vel: ArrayLike,
    others_radius: ArrayLike,
    others_v_max: ArrayLike,
) -> bool:
    """Membership of robot i in X^S_i = intersection of X^S_ij over the sensed set (eq. 14).

    ``others_*`` have shapes (M, 2), (M, 2), (M,), (M,); an empty sensed set gives True.
    ``v_rel_max`` of eq. 9 is ``v_max_i + v_max_j``.
    """
    _positive("s_i", s_i)
    _positive("a_max_i", a_max_i)
    _non_negative("v_max_i", v_max_i)
    pos = _finite("others_pos", others_pos).reshape(-1, 2)
    vel = _finite("others_vel", others_vel).reshape(-1, 2)
    rad = _non_negative("others_radius", others_radius).reshape(-1)
    vmax = _non_negative("others_v_max", others_v_max).reshape(-1)
    m = pos.shape[0]
    if not (vel.shape[0] == rad.shape[0] == vmax.shape[0] == m):
        raise ValueError("others_pos, others_vel, others_radius, others_v_max lengths differ")
    if m == 0:
        return True
    ri = np.broadcast_to(_finite("r_i", r_i), (m, 2))
    vi = np.broadcast_to(_finite("v_i", v_i), (m, 2))
    dist, rr, theta, _ = pair_geometry(ri, vi, pos, vel)
    inside = in_safety_region(dist, rr, theta, s_i + rad, a_max_i, v_max_i + vmax)
    return bool(np.all(inside))


# --------------------------------------------------------------------------------------
# Discrete-time escape sets used by the controller (docs/safety.md, "Escapes").
# --------------------------------------------------------------------------------------


def discrete_braking_speed(clearance: ArrayLike, a_brake: ArrayLike, dt: float) -> Any:
    """Largest closing speed c (m/s) with ``c dt + c^2 / (2 a_brake) <= clearance``.

    ``clearance = d - l`` (m, clamped at 0). Under eq. 16 (position advanced with the old
    velocity), a pair closing at c that reduces c by ``a_brake dt`` per step travels at
    most ``c dt + c^2 / (2 a_brake)`` before it stops, so the set
    ``{c <= V(d)}`` is invariant and never reaches ``d < l`` (proof in docs/safety.md).
    ``a_brake = 0`` gives V = 0 (never close). Evaluated without cancellation as
    ``2 x a / (a dt + sqrt((a dt)^2 + 2 x a))``.
    """
    x = np.maximum(_finite("clearance", clearance), 0.0)
    a = _non_negative("a_brake", a_brake)
    if not (np.isfinite(dt) and dt > 0.0):
        raise ValueError(f"dt must be finite and > 0, got {dt!r}")
    x, a = np.broadcast_arrays(x, a)
    den = a * dt + np.sqrt((a * dt) ** 2 + 2.0 * x * a)
    speed = np.divide(2.0 * x * a, den, out=np.zeros(x.shape), where=den > 0.0)
    return _out(np.asarray(speed, dtype=np.float64))


def escape_halfspace(
    px: float,
    py: float,
    wx: float,
    wy: float,
    keep_out: float,
    a_brake: float,
    dt: float,
    margin: float,
) -> tuple[float, float, float, bool]:
    """The less restrictive escape for one object, as ``(ex, ey, M, uses_miss)``.

    Plain floats, no validation (the controller's hot path; its caller validates):

    * ``(px, py)``: ``r_j - r_i`` after the coming step of eq. 16 (m);
    * ``(wx, wy)``: ``w = v_i - v_j`` now (m/s);
    * ``keep_out``: keep-out radius, Minkowski sum plus safety margin (m);
    * ``a_brake``: deceleration of the braking curve (m/s^2), ``dt`` control period (s);
    * ``margin``: closing speed the object may add on its own this step (m/s).

    The next relative velocity ``w'`` must satisfy ``(w' - w) . e <= M`` (M in m/s,
    ``M >= 0``: the ballistic next state is already safe):

    * braking: ``e = n'``, ``M = V(d') - margin - w . n'`` (:func:`discrete_braking_speed`);
    * miss: ``e = nu``, the unit normal of the velocity-obstacle cone's tangent on the
      side of w, pointing into the cone, and ``M = -w . nu - margin``.

    The escape with the larger M is returned. Both margins are invariant under swapping
    i and j (``n -> -n``, ``w -> -w``), so two robots choose the same escape for a pair.
    """
    d = math.hypot(px, py)
    if d > 1e-12:
        nx, ny = px / d, py / d
        sin_c = keep_out / d if d > keep_out else 1.0
    else:
        nx, ny, sin_c = 1.0, 0.0, 1.0
    closing = wx * nx + wy * ny
    clearance = d - keep_out
    if clearance > 0.0 and a_brake > 0.0:
        ad = a_brake * dt
        den = ad + math.sqrt(ad * ad + 2.0 * clearance * a_brake)
        # den is 0 only when a tiny (subnormal) a_brake underflows: V -> 0, as in
        # discrete_braking_speed
        speed = 2.0 * clearance * a_brake / den if den > 0.0 else 0.0
    else:
        speed = 0.0
    brake_margin = speed - margin - closing
    # nu = rot(n, side * (theta_c - pi/2)); inside the keep-out radius theta_c = pi/2, nu = n.
    cos_c = math.sqrt(max(1.0 - sin_c * sin_c, 0.0))
    s = -cos_c if nx * wy - ny * wx >= 0.0 else cos_c
    ux = sin_c * nx - s * ny
    uy = s * nx + sin_c * ny
    miss_margin = -(wx * ux + wy * uy) - margin
    if miss_margin > brake_margin:
        return ux, uy, miss_margin, True
    return nx, ny, brake_margin, False


def escape_halfspaces(
    rel_pos_next: ArrayLike,
    rel_vel: ArrayLike,
    keep_out: ArrayLike,
    a_brake: ArrayLike,
    dt: float,
    margin: ArrayLike,
) -> tuple[FloatArray, FloatArray, NDArray[np.bool_]]:
    """:func:`escape_halfspace` for K objects: ``(normals (K, 2), margins (K,), uses_miss (K,))``.

    ``rel_pos_next`` and ``rel_vel`` are (K, 2); ``keep_out``, ``a_brake``, ``margin`` (K,) or
    scalars. Validates its inputs (finite, ``keep_out > 0``, ``a_brake >= 0``, ``dt > 0``).
    """
    pos = _finite("rel_pos_next", rel_pos_next).reshape(-1, 2)
    vel = _finite("rel_vel", rel_vel).reshape(-1, 2)
    k = pos.shape[0]
    if vel.shape[0] != k:
        raise ValueError("rel_pos_next and rel_vel must have the same number of rows")
    ll = np.broadcast_to(_positive("keep_out", keep_out), (k,))
    aa = np.broadcast_to(_non_negative("a_brake", a_brake), (k,))
    mm = np.broadcast_to(_finite("margin", margin), (k,))
    if not (math.isfinite(dt) and dt > 0.0):
        raise ValueError(f"dt must be finite and > 0, got {dt!r}")
    rows = [
        escape_halfspace(p[0], p[1], w[0], w[1], li, ai, dt, mi)
        for p, w, li, ai, mi in zip(
            pos.tolist(), vel.tolist(), ll.tolist(), aa.tolist(), mm.tolist(), strict=True
        )
    ]
    normals = np.array([(r[0], r[1]) for r in rows], dtype=np.float64).reshape(k, 2)
    margins = np.array([r[2] for r in rows], dtype=np.float64)
    uses_miss = np.array([r[3] for r in rows], dtype=bool)
    return normals, margins, uses_miss
