"""Compiled (numba) kernels of the agent's hot path, bit-identical to the reference code.

Each kernel has a reference implementation in plain numpy / Python, kept in the
module that uses the kernel; the kernel performs the same float operations in the
same order (no ``fastmath``), so its results are equal, not merely close
(tests/test_kernels.py checks this against the reference on random inputs):

* :func:`lmst_rows`: the LMST of one robot, reference
  :func:`agents.topology._local_tree_neighbours_numpy`;
* :func:`farthest_row`: the transmission radius, reference
  :func:`agents.topology._farthest_numpy`;
* :func:`range_rows`, :func:`escape_rows`, :func:`safety_keys`: the controller's rows
  (agents/controller.py), references ``SafeController._range_rows_python``,
  ``_escape_rows_python`` and ``_safety_keys_python``.

The controller's Python rows use CPython's ``math.hypot``, which is not libm's
``hypot`` (numba's ``np.hypot``; the two differ in the last bit for ~0.6 % of
metre-scale inputs). The row kernels use :func:`py_hypot` instead, a port of CPython 3.11's
algorithm (scaled, error-free squares and sums, one differential correction), equal
to ``math.hypot`` bit for bit on this interpreter (tests/test_kernels.py checks it;
another CPython whose ``math.hypot`` changed would fail that test, and the rows
would then differ from the reference in the last bit only: docs/performance.md,
"Compiled kernels").

Every kernel is compiled eagerly for one explicit signature (float64 C-contiguous
arrays, read-only for the controller's kernels, which also accepts writable ones; a
bool array; int64 / float64 scalars) when this module is imported, or loaded from
numba's on-disk cache (``cache=True``, next to this file or in numba's user cache
directory): no
compilation happens on a robot's first tick, and the zygote (deploy/zygote.py)
imports this module before it forks, so the agents inherit the machine code.

``LMST_SWARM_KERNELS=0`` in the environment (read once, at import, by agents.topology
and agents.controller) makes the callers use their numpy / Python reference instead:
:data:`ENABLED`.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, types

from agents import topology as _topology

__all__ = [
    "ENABLED",
    "column_sum",
    "control_rows",
    "escape_rows",
    "farthest_row",
    "lmst_rows",
    "neighbourhood",
    "py_hypot",
    "range_rows",
    "safety_keys",
    "warm_up",
]

#: Whether the callers use the kernels (``LMST_SWARM_KERNELS`` not ``0``; read once, by
#: agents.topology, which imports this module on the first LMST it computes).
ENABLED: bool = _topology._KERNELS

_OPTIONS = {"cache": True, "nogil": True, "fastmath": False, "error_model": "numpy"}


@njit("int64(int64[::1], int64)", **_OPTIONS)
def _find(parent: np.ndarray, k: int) -> int:
    """Root of ``k`` in the union-find forest ``parent`` (with path halving)."""
    while parent[k] != k:
        parent[k] = parent[parent[k]]
        k = parent[k]
    return k


@njit("int64[::1](float64[:, ::1], float64[::1], int64, float64)", **_OPTIONS)
def lmst_rows(xy: np.ndarray, ranges: np.ndarray, centre: int, inv_resolution: float) -> np.ndarray:
    """Rows adjacent to row ``centre`` in the MST (forest) of the visible graph, in order.

    The compiled :func:`agents.topology._local_tree_neighbours_numpy`: edge (a, b),
    a < b, visible iff ``hypot(x_a - x_b, y_a - y_b) <= min(l_a, l_b)``; edges ordered
    by ``(rint(dist * inv_resolution), b, a)`` (the reference's
    ``lexsort((lo, hi, key))``, a total order); Kruskal stopped after the last edge
    at ``centre``; the tree neighbours in the order Kruskal accepts them.
    """
    n = xy.shape[0]
    if n < 2:
        return np.empty(0, dtype=np.int64)
    # Visible edges, generated in (hi, lo) order so that a stable sort on the key
    # alone gives the (key, hi, lo) order.
    m_all = n * (n - 1) // 2
    keys = np.empty(m_all, dtype=np.float64)
    los = np.empty(m_all, dtype=np.int64)
    his = np.empty(m_all, dtype=np.int64)
    m = 0
    for b in range(1, n):
        xb = xy[b, 0]
        yb = xy[b, 1]
        rb = ranges[b]
        for a in range(b):
            dist = np.hypot(xy[a, 0] - xb, xy[a, 1] - yb)
            ra = ranges[a]
            if dist <= (ra if ra <= rb else rb):
                keys[m] = np.rint(dist * inv_resolution)
                los[m] = a
                his[m] = b
                m += 1
    order = np.argsort(keys[:m], kind="mergesort")
    stop = -1
    for e in range(m - 1, -1, -1):
        k = order[e]
        if los[k] == centre or his[k] == centre:
            stop = e + 1
            break
    if stop < 0:
        return np.empty(0, dtype=np.int64)
    parent = np.arange(n, dtype=np.int64)
    out = np.empty(n, dtype=np.int64)
    count = 0
    for e in range(stop):
        k = order[e]
        a = los[k]
        b = his[k]
        root_a = _find(parent, a)
        root_b = _find(parent, b)
        if root_a == root_b:
            continue
        if a == centre:
            out[count] = b
            count += 1
        elif b == centre:
            out[count] = a
            count += 1
        parent[root_b] = root_a
    return out[:count].copy()


@njit("float64(float64[:, ::1], int64, int64[::1])", **_OPTIONS)
def farthest_row(xy: np.ndarray, centre: int, rows: np.ndarray) -> float:
    """Largest ``hypot(x_c - x_r, y_c - y_r)`` over ``rows`` (0.0 if none).

    The compiled :func:`agents.topology._farthest_numpy`.
    """
    far = 0.0
    if rows.size == 0:
        return far
    xc = xy[centre, 0]
    yc = xy[centre, 1]
    far = np.hypot(xc - xy[rows[0], 0], yc - xy[rows[0], 1])
    for k in range(1, rows.size):
        d = np.hypot(xc - xy[rows[k], 0], yc - xy[rows[k], 1])
        if d > far:
            far = d
    return far


_NEIGHBOURHOOD = types.Tuple((types.Array(types.int64, 1, "C"), types.float64, types.int64))


@njit(
    _NEIGHBOURHOOD(
        types.Array(types.float64, 2, "C", readonly=True),
        types.Array(types.float64, 2, "C", readonly=True),
        types.Array(types.float64, 1, "C", readonly=True),
        types.float64,
        types.float64,
        types.float64,
        types.int64,
        types.float64,
        types.float64,
        types.float64,
    ),
    **_OPTIONS,
)
def neighbourhood(
    nb_pos: np.ndarray,
    nb_vel: np.ndarray,
    nb_range: np.ndarray,
    own_x: float,
    own_y: float,
    own_range: float,
    centre: int,
    inv_resolution: float,
    horizon: float,
    band: float,
) -> tuple[np.ndarray, float, int]:
    """One robot's LMST and eq. 15's leavers from its neighbour snapshot, in one call.

    ``RobotAgent._topology``'s G_i (the neighbours' rows with the robot's own inserted
    at row ``centre``), then :func:`lmst_rows` and :func:`farthest_row` on it, and
    :func:`agents.netchange.count_leavers` over the neighbours (the squared offset
    decides unless within ``band`` of l², where ``np.hypot`` does): the tree's rows in
    G_i, its radius (m) and the number of predicted leavers.
    """
    n = nb_pos.shape[0]
    xy = np.empty((n + 1, 2), dtype=np.float64)
    ranges = np.empty(n + 1, dtype=np.float64)
    for r in range(n + 1):
        if r == centre:
            xy[r, 0] = own_x
            xy[r, 1] = own_y
            ranges[r] = own_range
        else:
            src = r if r < centre else r - 1
            xy[r, 0] = nb_pos[src, 0]
            xy[r, 1] = nb_pos[src, 1]
            ranges[r] = nb_range[src]
    rows = lmst_rows(xy, ranges, centre, inv_resolution)
    radius = farthest_row(xy, centre, rows)
    limit = own_range * own_range
    low = limit * (1.0 - band)
    high = limit * (1.0 + band)
    leaving = 0
    for j in range(n):
        ax = nb_pos[j, 0] + nb_vel[j, 0] * horizon - own_x
        ay = nb_pos[j, 1] + nb_vel[j, 1] * horizon - own_y
        d2 = ax * ax + ay * ay
        if d2 > high or (d2 >= low and np.hypot(ax, ay) > own_range):
            leaving += 1
    return rows, radius, leaving


# --------------------------------------------------------------------------------------
# The controller's rows (agents/controller.py, SafeController._rows)
# --------------------------------------------------------------------------------------

# Read-only C-contiguous arrays: the codec's columns are read-only views of the wire
# buffer, and a read-only signature also accepts writable arrays (one specialization).
_F1 = types.Array(types.float64, 1, "C", readonly=True)
_F2 = types.Array(types.float64, 2, "C", readonly=True)
_B1 = types.Array(types.boolean, 1, "C", readonly=True)
_OUT2 = types.Array(types.float64, 2, "C")
_F8 = types.float64

_SPLIT = 134217729.0  # 2**27 + 1, Veltkamp's splitting constant
_DBL_MIN = 2.2250738585072014e-308  # smallest positive normal double


@njit(types.UniTuple(_F8, 2)(_F8, _F8), **_OPTIONS)
def _two_product(a: float, b: float) -> tuple[float, float]:
    """``(a * b, e)`` with ``a * b + e`` exactly the real product (Dekker; |a|, |b| < 1)."""
    p = a * b
    c = _SPLIT * a
    a_hi = c - (c - a)
    a_lo = a - a_hi
    c = _SPLIT * b
    b_hi = c - (c - b)
    b_lo = b - b_hi
    return p, ((a_hi * b_hi - p) + a_hi * b_lo + a_lo * b_hi) + a_lo * b_lo


@njit(_F8(_F8, _F8), **_OPTIONS)
def py_hypot(x: float, y: float) -> float:
    """CPython 3.11's ``math.hypot(x, y)``, bit for bit (not libm's ``hypot``).

    The coordinates are scaled by a power of two so that the largest lies in
    [0.5, 1), squared and summed with their rounding errors kept (error-free
    transformations, so the result does not depend on how the product's error is
    obtained: CPython may use an fma, this uses Dekker's product); the square root is
    refined by one differential correction and scaled back.
    """
    ax = abs(x)
    ay = abs(y)
    big = 0.0
    if ax > big:
        big = ax
    if ay > big:
        big = ay
    if math.isinf(big):
        return big
    if math.isnan(x) or math.isnan(y):
        return math.nan
    if big == 0.0:
        return big
    factor = 1.0
    _, big_e = math.frexp(big)
    if big_e < -1023:  # deep subnormals: ldexp(1.0, -big_e) would overflow
        ax /= _DBL_MIN
        ay /= _DBL_MIN
        big /= _DBL_MIN
        factor = _DBL_MIN
        _, big_e = math.frexp(big)
    scale = math.ldexp(1.0, -big_e)
    csum = 1.0
    frac1 = 0.0
    frac2 = 0.0
    for k in range(2):
        v = (ax if k == 0 else ay) * scale
        hi, lo = _two_product(v, v)
        s = csum + hi  # fast two-sum, |csum| >= |hi|
        z = s - csum
        csum = s
        frac1 += lo
        frac2 += hi - z
    h = math.sqrt(csum - 1.0 + (frac1 + frac2))
    hi, lo = _two_product(-h, h)
    s = csum + hi
    z = s - csum
    csum = s
    frac1 += lo
    frac2 += hi - z
    v = csum - 1.0 + (frac1 + frac2)
    h += v / (2.0 * h)
    return factor * (h / scale)


@njit(
    _OUT2(_F2, _F2, _F1, _F8, _F8, _F8, _F8, _F8, _F8),
    **_OPTIONS,
)
def range_rows(
    rel: np.ndarray,
    vel: np.ndarray,
    radius: np.ndarray,
    vx: float,
    vy: float,
    horizon: float,
    comm_range: float,
    inv_k: float,
    h_clip: float,
) -> np.ndarray:
    """Per logical neighbour ``(F_x, F_y, f, dv_x, dv_y)``: its range row and ``v_j - v_i``.

    The compiled ``SafeController._range_rows_python`` (same operations, same order).
    """
    n = rel.shape[0]
    out = np.empty((n, 5), dtype=np.float64)
    for j in range(n):
        dx = vel[j, 0] - vx
        dy = vel[j, 1] - vy
        px = rel[j, 0] + dx * horizon
        py = rel[j, 1] + dy * horizon
        dist = py_hypot(px, py)
        if dist > 0.0:
            out[j, 0] = -px / dist
            out[j, 1] = -py / dist
            out[j, 2] = (comm_range + radius[j] - dist) * inv_k
        else:
            out[j, 0] = 0.0
            out[j, 1] = 0.0
            out[j, 2] = h_clip
        out[j, 3] = dx
        out[j, 4] = dy
    return out


@njit(
    _OUT2(_F2, _F2, _F1, _F1, _B1, _F8, _F8, _F8, _F8, _F8, _F8, _F8),
    **_OPTIONS,
)
def escape_rows(
    rel: np.ndarray,
    vel: np.ndarray,
    radius: np.ndarray,
    a_obj: np.ndarray,
    coop: np.ndarray,
    vx: float,
    vy: float,
    dt: float,
    a_i: float,
    base: float,
    braking_fraction: float,
    inv_adt: float,
) -> np.ndarray:
    """Per sensed object its safety row ``(e_x, e_y, h)``.

    The compiled ``SafeController._escape_rows_python`` with
    :func:`agents.safety.escape_halfspace` inlined (same operations, same order;
    Python's ``min`` / ``max`` written as the comparisons they make).
    """
    n = rel.shape[0]
    out = np.empty((n, 3), dtype=np.float64)
    for k in range(n):
        a_j = a_obj[k]
        if coop[k]:
            a_brake = a_j if a_j < a_i else a_i  # min(a_i, a_j)
            margin = 0.0
            share = a_i / (a_i + a_j)
        else:
            a_brake = a_i - a_j  # max(a_i - a_j, 0.0)
            if a_brake < 0.0:
                a_brake = 0.0
            margin = a_j * dt
            share = 1.0
        wx = vx - vel[k, 0]
        wy = vy - vel[k, 1]
        # escape_halfspace(rx - wx dt, ry - wy dt, wx, wy, base + s_j, bf a_brake, dt, margin)
        px = rel[k, 0] - wx * dt
        py = rel[k, 1] - wy * dt
        keep_out = base + radius[k]
        a_b = braking_fraction * a_brake
        d = py_hypot(px, py)
        if d > 1e-12:
            nx = px / d
            ny = py / d
            sin_c = keep_out / d if d > keep_out else 1.0
        else:
            nx = 1.0
            ny = 0.0
            sin_c = 1.0
        closing = wx * nx + wy * ny
        clearance = d - keep_out
        if clearance > 0.0 and a_b > 0.0:
            ad = a_b * dt
            den = ad + math.sqrt(ad * ad + 2.0 * clearance * a_b)
            # den is 0 only when a tiny (subnormal) a_b underflows: V -> 0, as in
            # discrete_braking_speed
            speed = 2.0 * clearance * a_b / den if den > 0.0 else 0.0
        else:
            speed = 0.0
        brake_margin = speed - margin - closing
        cos_sq = 1.0 - sin_c * sin_c  # max(1 - sin_c^2, 0.0)
        if cos_sq < 0.0:
            cos_sq = 0.0
        cos_c = math.sqrt(cos_sq)
        s = -cos_c if nx * wy - ny * wx >= 0.0 else cos_c
        ux = sin_c * nx - s * ny
        uy = s * nx + sin_c * ny
        miss_margin = -(wx * ux + wy * uy) - margin
        if miss_margin > brake_margin:
            ex, ey, slack = ux, uy, miss_margin
        else:
            ex, ey, slack = nx, ny, brake_margin
        rhs = slack * inv_adt
        out[k, 0] = ex
        out[k, 1] = ey
        out[k, 2] = share * rhs if rhs >= 0.0 else rhs
    return out


@njit(_OUT2(_F2, _F2, _F1, _F1, _F8, _F8, _F8), **_OPTIONS)
def safety_keys(
    rel: np.ndarray,
    vel: np.ndarray,
    radius: np.ndarray,
    h: np.ndarray,
    vx: float,
    vy: float,
    s_i: float,
) -> np.ndarray:
    """Per sensed object ``(margin, ttc, clearance)``, the sensing cap's sort keys.

    The compiled ``SafeController._safety_keys_python`` (``h`` the rows' right-hand
    sides): ``min(h, 1)``, the time to contact, ``d - s_j``.
    """
    n = rel.shape[0]
    out = np.empty((n, 3), dtype=np.float64)
    for k in range(n):
        rx = rel[k, 0]
        ry = rel[k, 1]
        d = py_hypot(rx, ry)
        closing = ((vx - vel[k, 0]) * rx + (vy - vel[k, 1]) * ry) / d if d > 0.0 else math.inf
        gap = d - s_i - radius[k]
        out[k, 0] = 1.0 if h[k] > 1.0 else h[k]  # min(h, 1.0)
        if gap <= 0.0:
            out[k, 1] = 0.0
        elif closing > 0.0:
            out[k, 1] = gap / closing
        else:
            out[k, 1] = math.inf
        out[k, 2] = d - radius[k]
    return out


@njit(_F8(_F2, types.int64, types.int64, types.int64), **_OPTIONS)
def _pairwise(a: np.ndarray, col: int, start: int, n: int) -> float:
    if n < 8:
        res = 0.0
        for i in range(start, start + n):
            res += a[i, col]
        return res
    if n <= 128:
        r = np.empty(8, dtype=np.float64)
        for j in range(8):
            r[j] = a[start + j, col]
        i = 8
        while i < n - n % 8:
            for j in range(8):
                r[j] += a[start + i + j, col]
            i += 8
        res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]))
        while i < n:
            res += a[start + i, col]
            i += 1
        return res
    n2 = n // 2
    n2 -= n2 % 8
    return _pairwise(a, col, start, n2) + _pairwise(a, col, start + n2, n - n2)


@njit(_F8(_F2, types.int64), **_OPTIONS)
def column_sum(a: np.ndarray, col: int) -> float:
    """``a[:, col].sum()`` as numpy adds it (its pairwise summation), bit for bit.

    numpy sums fewer than 8 numbers in order from 0.0, up to 128 in eight interleaved
    partial sums combined as a tree, and splits longer runs in halves at a multiple of 8.
    """
    return _pairwise(a, col, 0, a.shape[0])


_I1 = types.Array(types.int64, 1, "C")
_OUT1 = types.Array(types.float64, 1, "C")
_ROWS_OUT = types.Tuple((_OUT2, _OUT2, _I1, _OUT1))


@njit(_OUT1(_OUT2, _OUT2, _F2, _F8, _F8, _F8, _F8, _F8, _F8), **_OPTIONS)
def _shortcut(
    ranged: np.ndarray,
    safety: np.ndarray,
    vel: np.ndarray,
    vx: float,
    vy: float,
    a_i: float,
    dt: float,
    v_max: float,
    tol: float,
) -> np.ndarray:
    """The exact shortcut's test (SafeController._nominal_if_optimal): ``(ok, u~_x,
    u~_y, t)`` of the nominal eq. 17 point, ``ok`` 1.0 when it satisfies the speed
    bound and every kept row (``ranged``, ``safety``) within ``tol``."""
    nominal = np.zeros(4, dtype=np.float64)
    m = vel.shape[0]
    if m:
        mx = column_sum(vel, 0) / m - vx
        my = column_sum(vel, 1) / m - vy
        norm = py_hypot(mx, my)
        if norm > 0.0:
            t = a_i / norm
            if not t < 1.0:  # min(1.0, a_max / norm)
                t = 1.0
        else:
            t = 0.0
    else:
        mx = 0.0
        my = 0.0
        t = 0.0
    ux = t * mx / a_i
    uy = t * my / a_i
    nominal[1] = ux
    nominal[2] = uy
    nominal[3] = t
    nx = vx + t * mx * dt
    ny = vy + t * my * dt
    if py_hypot(nx, ny) > v_max * (1.0 - tol):
        return nominal
    for j in range(m):
        if ranged[j, 0] * ux + ranged[j, 1] * uy > ranged[j, 2] - tol:
            return nominal
    for r in range(safety.shape[0]):
        if safety[r, 0] * ux + safety[r, 1] * uy > safety[r, 2] - tol:
            return nominal
    nominal[0] = 1.0
    return nominal


@njit(
    _ROWS_OUT(_F2, _F2, _F1, _F2, _F2, _F1, _F1, _B1, _F8, _F8, _F1, types.int64),
    **_OPTIONS,
)
def control_rows(
    rel: np.ndarray,
    vel: np.ndarray,
    radius: np.ndarray,
    s_rel: np.ndarray,
    s_vel: np.ndarray,
    s_radius: np.ndarray,
    s_a_max: np.ndarray,
    coop: np.ndarray,
    vx: float,
    vy: float,
    c: np.ndarray,
    s_max: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One control step's rows and its exact shortcut test, in one call.

    ``SafeController._rows`` and ``_nominal_if_optimal`` with the kernels on: the
    range rows (:func:`range_rows`), the safety rows (:func:`escape_rows`), the
    sensing cap's order when there are more than ``s_max`` objects (:func:`safety_keys`,
    then ``lexsort`` as three stable sorts), and whether the nominal eq. 17 point
    satisfies every kept row and the speed bound. The same float operations in the
    same order as the references. ``c`` holds the constants (``_ROW_CONSTANTS``).

    Returns ``(range, safety, keep_s, nominal)``: ``range`` (n, 5) as
    :func:`range_rows`; ``safety`` (k, 4) the kept rows ``(e_x, e_y, h, cooperative)``;
    ``keep_s`` the kept objects' indices in the cap's order (empty when all are kept,
    in input order); ``nominal`` ``(ok, u~_x, u~_y, t)``.
    """
    horizon, comm_range, inv_k, h_clip = c[0], c[1], c[2], c[3]
    dt, a_i, base, braking, inv_adt = c[4], c[5], c[6], c[7], c[8]
    s_i, v_max, tol = c[9], c[10], c[11]
    ranged = range_rows(rel, vel, radius, vx, vy, horizon, comm_range, inv_k, h_clip)
    rows = escape_rows(
        s_rel, s_vel, s_radius, s_a_max, coop, vx, vy, dt, a_i, base, braking, inv_adt
    )
    k = rows.shape[0]
    if k > s_max:
        keys = safety_keys(s_rel, s_vel, s_radius, np.ascontiguousarray(rows[:, 2]), vx, vy, s_i)
        # lexsort((index, clearance, ttc, margin)): stable sorts, least significant first.
        order = np.argsort(keys[:, 2], kind="mergesort")
        order = order[np.argsort(keys[order, 1], kind="mergesort")]
        order = order[np.argsort(keys[order, 0], kind="mergesort")]
        keep = order[:s_max].copy()
    else:
        keep = np.empty(0, dtype=np.int64)
    kept = keep.size if k > s_max else k
    safety = np.empty((kept, 4), dtype=np.float64)
    for r in range(kept):
        src = keep[r] if k > s_max else r
        safety[r, 0] = rows[src, 0]
        safety[r, 1] = rows[src, 1]
        safety[r, 2] = rows[src, 2]
        safety[r, 3] = 1.0 if coop[src] else 0.0
    nominal = _shortcut(ranged, safety, vel, vx, vy, a_i, dt, v_max, tol)
    return ranged, safety, keep, nominal


def warm_up() -> None:
    """Call every kernel once on a small input, with the agent's argument types.

    The kernels are compiled (or loaded from the cache) at import; the first call
    still costs ~0.1 ms of one-off dispatch set-up, paid here instead of on a tick
    (:meth:`agents.robot.RobotAgent.warm_up`).
    """
    xy = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]], dtype=np.float64)
    ranges = np.full(3, 2.0, dtype=np.float64)
    rows = lmst_rows(xy, ranges, np.int64(0), 1.0e9)
    farthest_row(xy, np.int64(0), rows)
    neighbourhood(xy, xy, ranges, 0.5, 0.5, 2.0, 1, 1.0e9, 0.1, 1e-9)
    # The controller's rows, with the types SafeController._rows passes: float64 arrays,
    # a bool array, Python floats.
    vel = np.zeros((3, 2), dtype=np.float64)
    radius = np.full(3, 0.1, dtype=np.float64)
    coop = np.array([True, False, True])
    range_rows(xy, vel, radius, 0.5, 0.0, 0.5, 6.0, 1.0, 3.0)
    out = escape_rows(xy, vel, radius, ranges, coop, 0.5, 0.0, 0.1, 0.1, 0.1, 0.5, 100.0)
    safety_keys(xy, vel, radius, np.ascontiguousarray(out[:, 2]), 0.5, 0.0, 0.1)
    constants = np.array([0.5, 6.0, 1.0, 3.0, 0.1, 0.1, 0.15, 0.5, 100.0, 0.1, 2.0, 1e-9])
    control_rows(xy, vel, radius, xy, vel, radius, ranges, coop, 0.5, 0.0, constants, 2)
    py_hypot(3.0, 4.0)
