"""Local minimum spanning tree (LMST) topology control (paper §3, after Li–Hou–Sha).

Every robot ``i`` builds the visible graph ``G_i`` on itself and its one-hop
(physical) neighbours ``N_i``: an edge ``(a, b)`` exists iff
``||r_a - r_b|| <= min(l_a, l_b)``. It computes the minimum spanning tree of ``G_i``
(a forest if ``G_i`` is disconnected) under the unique edge weight
``(distance, max id, min id)`` and keeps as logical neighbours ``LN_i`` the tree
edges at ``i`` (Definition 5). The network-wide topology is the union of the
``i -> j`` relations, used as is (``directed``, the paper's), symmetrised by union
(``plus``) or by intersection (``minus``).

Conventions: positions are in metres in the navigation frame, ``(x, y)``; arrays of
positions have shape ``(N, 2)`` and ids are their row indices; communication ranges
``l`` are in metres. Distances are ordered after rounding to
:data:`DISTANCE_RESOLUTION_M` so that geometrically equal edges (lattices) are tied
and the ids decide, as the weight triple intends.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from functools import lru_cache
from numbers import Integral, Real

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "DISTANCE_RESOLUTION_M",
    "VARIANTS",
    "apply_variant",
    "connected_components",
    "is_connected",
    "lmst_neighbors",
    "lmst_topology",
    "local_variant",
    "physical_topology",
    "power_ratio",
    "transmission_radius",
]

#: Resolution (m) at which edge lengths are compared for the MST order; edges whose
#: lengths agree to this resolution are tied and ordered by (max id, min id).
DISTANCE_RESOLUTION_M = 1e-9

#: Names of the topology variants: LN_i as is, union-symmetrised, intersection-symmetrised.
VARIANTS = ("directed", "plus", "minus")

# Candidate searches in cKDTree use a slightly enlarged radius; the exact test
# (same formula everywhere, see _pair_distances) is applied afterwards, so that the
# k-d tree's own rounding never decides a boundary case.
_SEARCH_SLACK = 1e-9

# The LMST's distance quantisation, as a factor (the same expression both paths use).
_INV_RESOLUTION = 1.0 / DISTANCE_RESOLUTION_M

# Compiled kernels (agents/kernels.py) unless LMST_SWARM_KERNELS=0 (read once). They
# are imported on first use, not with this module: the launcher and the CLI import it
# without computing an LMST, and numba costs ~0.3 s and ~100 MB to load (the zygote
# preloads it for the processes that do).
_KERNELS = os.environ.get("LMST_SWARM_KERNELS", "1").strip() != "0"


def _bind_kernels() -> None:
    global _lmst_rows, _farthest_row
    from agents import kernels

    _lmst_rows, _farthest_row = kernels.lmst_rows, kernels.farthest_row


def _lmst_rows(*args: object) -> NDArray[np.int64]:  # replaced by the kernel on first call
    _bind_kernels()
    return _lmst_rows(*args)


def _farthest_row(*args: object) -> float:  # replaced by the kernel on first call
    _bind_kernels()
    return _farthest_row(*args)


# --------------------------------------------------------------------------- helpers


@lru_cache(maxsize=256)
def _upper_pairs(n: int) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """Index pairs (a, b) with a < b of an n-node complete graph, row-major."""
    lo, hi = np.triu_indices(n, 1)
    lo.setflags(write=False)
    hi.setflags(write=False)
    return lo, hi


def _pair_distances(
    xy: NDArray[np.float64], a: NDArray[np.intp], b: NDArray[np.intp]
) -> NDArray[np.float64]:
    """Euclidean distances (m) between rows a[k] and b[k] of xy (N, 2).

    The single distance formula used by every function of this module.
    """
    x = xy[:, 0]
    y = xy[:, 1]
    return np.hypot(x[a] - x[b], y[a] - y[b])


def _check_positions(positions: object) -> NDArray[np.float64]:
    try:
        xy = np.asarray(positions, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"positions: not a numeric array ({exc})") from exc
    if xy.ndim != 2 or xy.shape[1] != 2:
        raise ValueError(f"positions: expected shape (N, 2), got {xy.shape}")
    if not np.isfinite(xy).all():
        raise ValueError("positions: contains non-finite values")
    return xy


def _check_ranges(
    comm_range: float | ArrayLike | Mapping[int, float], n: int
) -> NDArray[np.float64]:
    """Communication ranges (m) as an (n,) array; a scalar applies to every node, a
    mapping id -> range (as lmst_neighbors takes) must hold every id 0..n-1."""
    if isinstance(comm_range, Mapping):
        missing = [i for i in range(n) if i not in comm_range]
        if missing:
            raise ValueError(f"comm_range: no range for node(s) {missing[:10]}")
        comm_range = [comm_range[i] for i in range(n)]
    try:
        ranges = np.asarray(comm_range, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"comm_range: not numeric ({exc})") from exc
    if ranges.ndim == 0:
        ranges = np.full(n, float(ranges))
    elif ranges.shape != (n,):
        raise ValueError(f"comm_range: expected a scalar or shape ({n},), got {ranges.shape}")
    if n and not (np.isfinite(ranges).all() and (ranges > 0.0).all()):
        raise ValueError("comm_range: every range must be finite and > 0")
    return ranges


def _check_id(value: object, what: str) -> int:
    if type(value) is int:  # fast path: the ABC check below costs ~1 µs per id
        return value
    if isinstance(value, bool) or not isinstance(value, Integral):
        raise ValueError(f"{what}: ids must be integers, got {value!r}")
    return int(value)


def _check_variant(variant: str) -> None:
    if variant not in VARIANTS:
        raise ValueError(f"variant: expected one of {VARIANTS}, got {variant!r}")


def _local_tree_neighbours(
    xy: NDArray[np.float64], ranges: NDArray[np.float64], centre: int
) -> list[int]:
    """Row indices adjacent to row ``centre`` in the MST (forest) of the visible graph.

    :func:`agents.kernels.lmst_rows` (compiled), or :func:`_local_tree_neighbours_numpy`
    when the kernels are off (``LMST_SWARM_KERNELS=0``); the two return equal lists.
    """
    if _KERNELS:
        return _lmst_rows(
            np.ascontiguousarray(xy, dtype=np.float64),
            np.ascontiguousarray(ranges, dtype=np.float64),
            int(centre),
            _INV_RESOLUTION,
        ).tolist()
    return _local_tree_neighbours_numpy(xy, ranges, centre)


def _local_tree_neighbours_numpy(
    xy: NDArray[np.float64], ranges: NDArray[np.float64], centre: int
) -> list[int]:
    """Row indices adjacent to row ``centre`` in the MST (forest) of the visible graph.

    Rows must be ordered by increasing node id, so that index order is id order and
    the weight triple (distance, max id, min id) becomes (distance, max row, min row).
    Kruskal over the edges sorted by that triple, stopped after the last edge at
    ``centre``: later edges cannot change which edges at ``centre`` are in the tree.
    """
    n = xy.shape[0]
    if n < 2:
        return []
    lo, hi = _upper_pairs(n)
    dist = _pair_distances(xy, lo, hi)
    visible = dist <= np.minimum(ranges[lo], ranges[hi])
    lo = lo[visible]
    hi = hi[visible]
    key = np.rint(dist[visible] * _INV_RESOLUTION)
    order = np.lexsort((lo, hi, key))
    lo = lo[order]
    hi = hi[order]
    at_centre = np.flatnonzero((lo == centre) | (hi == centre))
    if at_centre.size == 0:
        return []
    stop = int(at_centre[-1]) + 1
    # Union-find by component lists: small n, and `is` on lists is the cheapest test.
    component = [[k] for k in range(n)]
    tree_neighbours: list[int] = []
    for a, b in zip(lo[:stop].tolist(), hi[:stop].tolist(), strict=True):
        comp_a = component[a]
        comp_b = component[b]
        if comp_a is comp_b:
            continue
        if a == centre:
            tree_neighbours.append(b)
        elif b == centre:
            tree_neighbours.append(a)
        if len(comp_a) < len(comp_b):
            comp_a, comp_b = comp_b, comp_a
        comp_a.extend(comp_b)
        for k in comp_b:
            component[k] = comp_a
    return tree_neighbours


def local_tree_rows(
    xy: NDArray[np.float64], ranges: NDArray[np.float64], centre: int
) -> tuple[list[int], float]:
    """LMST of one robot on already-validated arrays: (tree-neighbour rows, radius).

    For the agent's own step, whose inputs come from validated beacons and odometry:
    ``xy`` (n, 2) finite, rows in increasing id order, ``ranges`` (n,) > 0, ``centre``
    the robot's row. The radius (m) is the distance to the farthest tree neighbour,
    as :func:`transmission_radius` computes it (0.0 without neighbours).
    :func:`lmst_neighbors` is the checked, public form.
    """
    if _KERNELS:
        xy = np.ascontiguousarray(xy, dtype=np.float64)
        found = _lmst_rows(
            xy, np.ascontiguousarray(ranges, dtype=np.float64), int(centre), _INV_RESOLUTION
        )
        return found.tolist(), _farthest_row(xy, int(centre), found)
    rows = _local_tree_neighbours_numpy(xy, ranges, centre)
    return rows, _farthest_numpy(xy, centre, rows)


def farthest(xy: NDArray[np.float64], centre: int, rows: Sequence[int]) -> float:
    """Largest distance (m) from row ``centre`` of ``xy`` to ``rows`` (0.0 if none).

    :func:`agents.kernels.farthest_row` (compiled), or :func:`_farthest_numpy` when
    the kernels are off; the two return equal floats.
    """
    if _KERNELS:
        return _farthest_row(
            np.ascontiguousarray(xy, dtype=np.float64),
            int(centre),
            np.asarray(rows, dtype=np.int64).reshape(-1),
        )
    return _farthest_numpy(xy, centre, rows)


def _farthest_numpy(xy: NDArray[np.float64], centre: int, rows: Sequence[int]) -> float:
    """Reference of :func:`farthest` in numpy (the single distance formula)."""
    if not rows:
        return 0.0
    far = np.asarray(rows, dtype=np.intp)
    return float(_pair_distances(xy, np.full(far.size, centre, dtype=np.intp), far).max())


# ------------------------------------------------------------------------ public API


def lmst_neighbors(
    node_id: int,
    positions: Mapping[int, ArrayLike],
    comm_range: float | Mapping[int, float],
) -> set[int]:
    """Logical neighbours LN_i of ``node_id`` (Definition 5).

    Args:
        node_id: id of the robot computing its LMST.
        positions: id -> (x, y) in m, navigation frame; holds ``node_id`` and its
            one-hop neighbours N_i. ``G_i`` is built on ``node_id`` and the nodes
            within its own range l_i (Definition 4, as :func:`lmst_topology`): a
            mapping of the whole swarm gives the same answer as N_i alone.
        comm_range: maximum communication range l^R in m, one value for every node
            or a mapping id -> range covering every id of ``positions``.

    Returns:
        The ids adjacent to ``node_id`` in the minimum spanning forest of ``G_i``
        (edge iff distance <= min of the two ranges) under the weight
        (distance, max id, min id).

    Raises:
        ValueError: ``node_id`` missing, non-integer ids, positions not finite
            (x, y) pairs, ranges missing, non-finite or <= 0.
    """
    centre_id = _check_id(node_id, "node_id")
    ids = sorted(_check_id(k, "positions") for k in positions)
    if centre_id not in positions:
        raise ValueError(f"positions: node_id {centre_id} is missing")
    xy = _check_positions([positions[k] for k in ids])
    if isinstance(comm_range, Real) and not isinstance(comm_range, bool):
        ranges = _check_ranges(float(comm_range), len(ids))
    elif isinstance(comm_range, Mapping):
        missing = [k for k in ids if k not in comm_range]
        if missing:
            raise ValueError(f"comm_range: no range for ids {missing}")
        ranges = _check_ranges([comm_range[k] for k in ids], len(ids))
    else:
        raise ValueError(
            f"comm_range: expected a number or a mapping id -> range, got {comm_range!r}"
        )
    centre = ids.index(centre_id)
    rows = np.arange(len(ids), dtype=np.intp)
    near = _pair_distances(xy, rows, np.full(rows.size, centre, dtype=np.intp)) <= ranges[centre]
    members = rows[near | (rows == centre)]  # N_i ∪ {i}
    local = _local_tree_neighbours(
        xy[members], ranges[members], int(np.flatnonzero(members == centre)[0])
    )
    return {ids[members[k]] for k in local}


def lmst_topology(
    positions: ArrayLike,
    comm_range: float | ArrayLike | Mapping[int, float],
    variant: str = "directed",
) -> list[set[int]]:
    """LMST topology of a whole swarm, computed node by node as each robot would.

    Args:
        positions: (N, 2) array of positions in m; ids are row indices.
        comm_range: l^R in m, a scalar, an (N,) array or a mapping id -> range.
        variant: ``"directed"`` (LN_i as is, the paper's ``R_i -> R_j``), ``"plus"``
            (i-j kept if i->j or j->i) or ``"minus"`` (kept iff i->j and j->i).

    Returns:
        ``adjacency[i]`` = set of logical neighbours of node i under ``variant``.
        N_i follows Definition 4: the nodes within node i's own range l_i.
    """
    _check_variant(variant)
    xy = _check_positions(positions)
    n = xy.shape[0]
    ranges = _check_ranges(comm_range, n)
    if n == 0:
        return []
    from scipy.spatial import cKDTree  # lazy: agents only need lmst_neighbors

    tree = cKDTree(xy)
    candidates = tree.query_ball_point(
        xy, r=ranges * (1.0 + _SEARCH_SLACK) + _SEARCH_SLACK, return_sorted=True
    )
    directed: list[set[int]] = []
    for i in range(n):
        cand = np.asarray(candidates[i], dtype=np.intp)
        within = _pair_distances(xy, cand, np.full(cand.size, i, dtype=np.intp)) <= ranges[i]
        members = cand[within | (cand == i)]
        centre = int(np.searchsorted(members, i))
        local = _local_tree_neighbours(xy[members], ranges[members], centre)
        directed.append({int(members[k]) for k in local})
    return apply_variant(directed, variant)


def apply_variant(directed: Sequence[set[int]], variant: str) -> list[set[int]]:
    """Turn the directed relation ``directed[i] = LN_i`` into the requested variant.

    ``"directed"`` returns copies; ``"plus"`` and ``"minus"`` are symmetric.
    """
    _check_variant(variant)
    n = len(directed)
    for i, out in enumerate(directed):
        for j in out:
            if not (0 <= j < n) or j == i:
                raise ValueError(f"directed: node {i} lists invalid neighbour {j!r}")
    if variant == "directed":
        return [set(out) for out in directed]
    if variant == "plus":
        result = [set(out) for out in directed]
        for i, out in enumerate(directed):
            for j in out:
                result[j].add(i)
        return result
    return [{j for j in out if i in directed[j]} for i, out in enumerate(directed)]


def local_variant(
    node_id: int,
    own_ln: set[int],
    neighbour_ln: Mapping[int, set[int] | frozenset[int]],
    variant: str,
) -> set[int]:
    """One agent's view of a variant, from the ``lmst`` field of received beacons.

    ``plus``: own_ln ∪ {j : node_id ∈ neighbour_ln[j]};
    ``minus``: {j ∈ own_ln : node_id ∈ neighbour_ln.get(j, ∅)};
    ``directed``: own_ln.
    """
    _check_variant(variant)
    if variant == "directed":
        return set(own_ln)
    if variant == "plus":
        return set(own_ln) | {j for j, ln in neighbour_ln.items() if node_id in ln}
    return {j for j in own_ln if node_id in neighbour_ln.get(j, frozenset())}


def physical_topology(positions: ArrayLike, comm_range: float | ArrayLike) -> list[set[int]]:
    """Symmetric unit-disk graph G: edge (a, b) iff ``||r_a - r_b|| <= min(l_a, l_b)``.

    Args:
        positions: (N, 2) array in m; ids are row indices.
        comm_range: l^R in m, a scalar, an (N,) array or a mapping id -> range.
    """
    xy = _check_positions(positions)
    n = xy.shape[0]
    ranges = _check_ranges(comm_range, n)
    adjacency: list[set[int]] = [set() for _ in range(n)]
    if n < 2:
        return adjacency
    search = float(ranges.max()) * (1.0 + _SEARCH_SLACK) + _SEARCH_SLACK
    from scipy.spatial import cKDTree

    pairs = cKDTree(xy).query_pairs(r=search, output_type="ndarray")
    if pairs.size == 0:
        return adjacency
    a = pairs[:, 0].astype(np.intp)
    b = pairs[:, 1].astype(np.intp)
    keep = _pair_distances(xy, a, b) <= np.minimum(ranges[a], ranges[b])
    for i, j in zip(a[keep].tolist(), b[keep].tolist(), strict=True):
        adjacency[i].add(j)
        adjacency[j].add(i)
    return adjacency


def connected_components(adjacency: Sequence[set[int]]) -> list[set[int]]:
    """Connected components of ``adjacency`` (ids = indices; edges taken as undirected).

    Returns the components sorted by their smallest id.
    """
    n = len(adjacency)
    undirected: list[set[int]] = [set() for _ in range(n)]
    for i, out in enumerate(adjacency):
        for j in out:
            if isinstance(j, bool) or not isinstance(j, Integral) or not 0 <= j < n:
                raise ValueError(f"adjacency: node {i} lists invalid neighbour {j!r}")
            undirected[i].add(int(j))
            undirected[int(j)].add(i)
    seen = [False] * n
    components: list[set[int]] = []
    for start in range(n):
        if seen[start]:
            continue
        seen[start] = True
        stack = [start]
        component = {start}
        while stack:
            node = stack.pop()
            for nxt in undirected[node]:
                if not seen[nxt]:
                    seen[nxt] = True
                    component.add(nxt)
                    stack.append(nxt)
        components.append(component)
    return components


def is_connected(adjacency: Sequence[set[int]]) -> bool:
    """True iff the graph (edges undirected) has at most one component."""
    return len(connected_components(adjacency)) <= 1


def transmission_radius(
    node_id: int, positions: Mapping[int, ArrayLike], logical: set[int]
) -> float:
    """Transmission radius (m) after LMST: distance to the farthest logical neighbour.

    0.0 if ``logical`` is empty.
    """
    centre_id = _check_id(node_id, "node_id")
    if centre_id not in positions:
        raise ValueError(f"positions: node_id {centre_id} is missing")
    others = sorted(_check_id(j, "logical") for j in logical)
    missing = [j for j in others if j not in positions]
    if missing:
        raise ValueError(f"positions: no position for logical neighbours {missing}")
    xy = _check_positions([positions[centre_id], *(positions[j] for j in others)])
    return farthest(xy, 0, range(1, xy.shape[0]))


def power_ratio(tx_radii: ArrayLike, max_ranges: ArrayLike, alpha: float = 2.0) -> float:
    """Transmit power of the LMST against maximum power: sum(r^alpha) / sum(l^alpha).

    Args:
        tx_radii: (N,) transmission radii r_i in m (>= 0), e.g. from
            :func:`transmission_radius`.
        max_ranges: (N,) maximum ranges l_i in m (> 0).
        alpha: path-loss exponent (> 0); transmit power is taken ∝ radius^alpha.
    """
    try:
        radii = np.asarray(tx_radii, dtype=np.float64)
        ranges = np.asarray(max_ranges, dtype=np.float64)
        exponent = float(alpha)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"power_ratio: non-numeric input ({exc})") from exc
    if not (np.isfinite(exponent) and exponent > 0.0):
        raise ValueError(f"alpha: must be finite and > 0, got {alpha!r}")
    if radii.ndim != 1 or radii.shape != ranges.shape:
        raise ValueError(
            f"tx_radii: shape {radii.shape} must be (N,) and equal max_ranges {ranges.shape}"
        )
    if radii.size == 0:
        raise ValueError("tx_radii: empty")
    if not (np.isfinite(radii).all() and (radii >= 0.0).all()):
        raise ValueError("tx_radii: every radius must be finite and >= 0")
    if not (np.isfinite(ranges).all() and (ranges > 0.0).all()):
        raise ValueError("max_ranges: every range must be finite and > 0")
    return float(np.sum(radii**exponent) / np.sum(ranges**exponent))
