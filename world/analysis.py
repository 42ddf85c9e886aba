"""Analysis of a run's state, written once: the running metrics
(:class:`world.metrics.MetricsAccumulator`) and the figures (deploy/figures.py) both call
these functions, so a figure shows exactly what metrics.json defines.

Shapes: positions ``pos`` (N, 2) m and velocities ``vel`` (N, 2) m/s in the navigation
frame, ``alive`` (N,) bool, radii and ranges (N,) m. A set of links is an (E, 2) int64
array of robot ids: undirected links have i < j, directed logical links (i, j) mean
j ∈ LN_i. Pure numpy; scipy is imported where a function needs it, so importing this
module stays cheap (deploy/figures.py imports it at the top).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from scipy.spatial import cKDTree

__all__ = [
    "CONVERGENCE_THRESHOLD_MPS",
    "components",
    "convergence_time",
    "is_connected",
    "live_links",
    "logical_links",
    "min_obstacle_gap",
    "min_robot_gap",
    "near_pairs",
    "out_degree",
    "physical_links",
    "realised",
    "spread_series",
    "velocity_spread",
]

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
Links = NDArray[np.int64]

CONVERGENCE_THRESHOLD_MPS = 0.05
"""Velocity spread (m/s) below which the swarm counts as converged (the brief's value)."""

#: Below this many links a Python union-find (~0.34 µs a link) beats scipy's search over
#: a CSR graph (component_labels, ~110-150 µs at 1000 robots): measured crossover ~400.
_UNION_FIND_MAX_EDGES = 400


def _norms(v: FloatArray) -> FloatArray:
    return np.hypot(v[:, 0], v[:, 1])


def _no_links() -> Links:
    return np.zeros((0, 2), dtype=np.int64)


# --------------------------------------------------------------------------- consensus


def velocity_spread(vel: FloatArray, alive: BoolArray) -> float:
    """max_i ‖v_i − v̄‖ over the live robots, v̄ their mean velocity (m/s); NaN if none
    is alive: there is no swarm to agree (a swarm whose robots were all killed has not
    converged; metrics.json says null)."""
    v = vel[alive]
    if v.shape[0] == 0:
        return math.nan
    return float(_norms(v - v.mean(axis=0)).max())


def spread_series(vel: FloatArray, alive: BoolArray) -> FloatArray:
    """:func:`velocity_spread` of every sample: vel (K, N, 2), alive (K, N) -> (K,) m/s.

    Velocities of robots that are not alive are ignored (they may be NaN); a sample
    without a live robot is NaN."""
    return np.array([velocity_spread(vel[k], alive[k]) for k in range(vel.shape[0])])


def convergence_time(
    t: Sequence[float] | FloatArray,
    spread: Sequence[float] | FloatArray,
    threshold: float = CONVERGENCE_THRESHOLD_MPS,
) -> float | None:
    """Time (s) of the first sample after which the spread stays < threshold (m/s) up
    to and including the last sample; None if the last sample is not below it."""
    below = np.asarray(spread, dtype=np.float64) < threshold  # NaN counts as not below
    if below.size == 0 or not below[-1]:
        return None
    above = np.flatnonzero(~below)
    return float(t[0]) if above.size == 0 else float(t[int(above[-1]) + 1])


# --------------------------------------------------------------------------- graphs


def near_pairs(pos: FloatArray, r: float, tree: cKDTree | None = None) -> tuple[Links, FloatArray]:
    """Every pair (a < b) whose centres are within r (m), and their distances (m)."""
    if pos.shape[0] < 2:
        return _no_links(), np.zeros(0)
    if tree is None:
        from scipy.spatial import cKDTree

        tree = cKDTree(pos)
    pairs = tree.query_pairs(r, output_type="ndarray").astype(np.int64).reshape(-1, 2)
    return pairs, _norms(pos[pairs[:, 1]] - pos[pairs[:, 0]])


def physical_links(
    pos: FloatArray,
    comm_range: FloatArray,
    alive: BoolArray,
    near: tuple[Links, FloatArray] | None = None,
) -> Links:
    """The physical graph: live pairs (a < b) with ‖r_a − r_b‖ ≤ min(l^R_a, l^R_b).

    ``near``: :func:`near_pairs` over ``pos`` within at least max(l^R), to share one
    query; without it only the live robots are queried (the others may be NaN)."""
    if near is None:
        idx = np.flatnonzero(alive)
        if idx.size < 2:
            return _no_links()
        pairs, d = near_pairs(pos[idx], float(comm_range[idx].max()))
        pairs = idx[pairs]
    else:
        pairs, d = near
    a, b = pairs[:, 0], pairs[:, 1]
    ok = (d <= np.minimum(comm_range[a], comm_range[b])) & alive[a] & alive[b]
    return pairs[ok]


def logical_links(logical: Sequence[Iterable[int]]) -> Links:
    """Directed links (i, j), j ∈ LN_i, from the N sets LN_i (ids must be in [0, N))."""
    n = len(logical)
    sizes = np.fromiter(map(len, logical), dtype=np.int64, count=n)  # type: ignore[arg-type]
    src = np.repeat(np.arange(n, dtype=np.int64), sizes)
    dst = np.fromiter(itertools.chain.from_iterable(logical), dtype=np.int64, count=src.size)
    if dst.size and (dst.min() < 0 or dst.max() >= n):
        raise ValueError(f"logical: neighbour ids must be in [0, {n})")
    return np.stack([src, dst], axis=1)


def live_links(links: Links, alive: BoolArray) -> BoolArray:
    """Which links join two different live robots."""
    i, j = links[:, 0], links[:, 1]
    return alive[i] & alive[j] & (i != j)


def out_degree(n: int, links: Links, alive: BoolArray) -> NDArray[np.int64]:
    """Links leaving each robot (n,), 0 for robots not alive: |LN_i| for logical links."""
    return np.where(alive, np.bincount(links[:, 0], minlength=n), 0)


def realised(pos: FloatArray, comm_range: FloatArray, links: Links) -> BoolArray:
    """Which links are within range now: ‖r_ij‖ ≤ min(l^R_i, l^R_j) (NaN: no)."""
    i, j = links[:, 0], links[:, 1]
    return _norms(pos[j] - pos[i]) <= np.minimum(comm_range[i], comm_range[j])


def _union_find(n: int, n_alive: int, links: Links, stop_at_one: bool) -> int:
    parent = list(range(n))
    count = n_alive
    for x, y in links.tolist():
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        while parent[y] != y:
            parent[y] = parent[parent[y]]
            y = parent[y]
        if x != y:
            parent[max(x, y)] = min(x, y)
            count -= 1
            if stop_at_one and count == 1:
                return 1
    return count


def _count(n: int, alive: BoolArray, links: Links, stop_at_one: bool) -> int:
    """Components over the live robots; ``links`` join live robots only."""
    n_alive = int(alive.sum())
    if n_alive <= 1 or links.shape[0] == 0:
        return n_alive
    if links.shape[0] <= _UNION_FIND_MAX_EDGES:
        return _union_find(n, n_alive, links, stop_at_one)
    labels = component_labels(n, links[:, 0], links[:, 1])
    return int(np.unique(labels[alive]).size)


def component_labels(n: int, a: NDArray[np.int64], b: NDArray[np.int64]) -> NDArray[np.int32]:
    """The connected-component label of each of n nodes, over the undirected edges
    (a[e], b[e]) (scipy's search). The CSR graph is built straight from the edges, one
    argsort by a (half the time of a COO conversion at 2 000 edges)."""
    from scipy.sparse import csr_array
    from scipy.sparse.csgraph import connected_components

    indptr = np.zeros(n + 1, dtype=np.int32)
    np.cumsum(np.bincount(a, minlength=n), out=indptr[1:])
    indices = b[np.argsort(a)].astype(np.int32)
    graph = csr_array((np.ones(a.size), indices, indptr), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    return labels


def components(n: int, alive: BoolArray, links: Links) -> int:
    """Connected components of the undirected graph on the live robots with ``links``
    (directed links count as undirected; links touching a dead robot are ignored)."""
    return _count(n, alive, links[live_links(links, alive)], stop_at_one=False)


def is_connected(n: int, alive: BoolArray, links: Links) -> bool:
    """Whether :func:`components` is at most 1 (0 or 1 live robots: connected)."""
    links = links[live_links(links, alive)]
    n_alive = int(alive.sum())
    if n_alive <= 1:
        return True
    if links.shape[0] < n_alive - 1:
        return False
    degree = np.bincount(links.ravel(), minlength=n)
    if (degree[alive] == 0).any():
        return False
    return _count(n, alive, links, stop_at_one=True) == 1


# --------------------------------------------------------------------------- gaps


def _margin(r: float) -> float:
    """A query radius a hair above r, so rounding cannot drop a pair at exactly r."""
    return r + 1e-9 * (1.0 + abs(r))


def min_robot_gap(
    pos: FloatArray,
    radius: FloatArray,
    tree: cKDTree | None = None,
    near: tuple[float, FloatArray] | None = None,
) -> float:
    """Exact min over robot pairs of ‖r_a − r_b‖ − s_a − s_b (m); inf for < 2 robots.

    ``near`` = (r, gaps): the gaps of every pair whose centres are within r (m), from a
    query the caller made anyway; when their minimum is ≤ r − 2 max(s) it is the answer
    (every other pair is farther). Otherwise the nearest-centre pairs bound the minimum
    by g, and only the pairs within g + 2 max(s) can attain it.
    """
    n = pos.shape[0]
    if n < 2:
        return math.inf
    s_max = float(radius.max())
    if near is not None:
        r, gaps = near
        best = float(gaps.min()) if gaps.size else math.inf
        if best <= r - 2.0 * s_max:
            return best
    if tree is None:
        from scipy.spatial import cKDTree

        tree = cKDTree(pos)
    d, j = tree.query(pos, k=2)
    # With coincident points the query may list a point as its own second neighbour.
    other = np.where(j[:, 1] == np.arange(n), j[:, 0], j[:, 1])
    upper = float(np.min(d[:, 1] - radius - radius[other]))
    pairs = tree.query_pairs(_margin(upper + 2.0 * s_max), output_type="ndarray")
    if pairs.shape[0]:
        a, b = pairs[:, 0], pairs[:, 1]
        upper = min(upper, float(np.min(_norms(pos[b] - pos[a]) - radius[a] - radius[b])))
    return upper


def min_obstacle_gap(
    pos: FloatArray,
    radius: FloatArray,
    obs_pos: FloatArray,
    obs_radius: FloatArray,
    tree: cKDTree | None = None,
    obs_tree: cKDTree | None = None,
    near: tuple[float, FloatArray] | None = None,
) -> float:
    """Exact min over (robot a, obstacle o) of ‖r_a − r_o‖ − s_a − S_o (m); inf if
    there is no such pair. ``near`` = (r, gaps) as for :func:`min_robot_gap`, exact
    when its minimum is ≤ r − max(s) − max(S)."""
    if pos.shape[0] == 0 or obs_pos.shape[0] == 0:
        return math.inf
    reach_extra = float(radius.max()) + float(obs_radius.max())
    if near is not None:
        r, gaps = near
        best = float(gaps.min()) if gaps.size else math.inf
        if best <= r - reach_extra:
            return best
    from scipy.spatial import cKDTree

    obs_tree = cKDTree(obs_pos) if obs_tree is None else obs_tree
    tree = cKDTree(pos) if tree is None else tree
    d, j = obs_tree.query(pos, k=1)
    upper = float(np.min(d - radius - obs_radius[j]))
    sdm: Any = tree.sparse_distance_matrix(
        obs_tree, _margin(upper + reach_extra), output_type="ndarray"
    )
    if sdm.size:
        ri, oj = sdm["i"].astype(np.int64), sdm["j"].astype(np.int64)
        gaps = _norms(obs_pos[oj] - pos[ri]) - radius[ri] - obs_radius[oj]
        upper = min(upper, float(gaps.min()))
    return upper
