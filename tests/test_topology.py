"""Tests of agents.topology: LMST (Li–Hou–Sha) properties, references and validation."""

from __future__ import annotations

import itertools
import math

import networkx as nx
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agents.topology import (
    DISTANCE_RESOLUTION_M,
    VARIANTS,
    apply_variant,
    connected_components,
    is_connected,
    lmst_neighbors,
    lmst_topology,
    local_variant,
    physical_topology,
    power_ratio,
    transmission_radius,
)

# ----------------------------------------------------------------- independent references


def reference_edges(pos: dict[int, tuple[float, float]], ranges: dict[int, float]):
    """Edges of the visible graph with their weight triple, sorted by the triple."""
    edges = []
    for a, b in itertools.combinations(sorted(pos), 2):
        d = math.dist(pos[a], pos[b])
        if d <= min(ranges[a], ranges[b]):
            edges.append((round(d / DISTANCE_RESOLUTION_M), max(a, b), min(a, b)))
    return sorted(edges)


def reference_kruskal(node: int, pos, ranges) -> set[int]:
    """Tuple-sorted Kruskal, written independently of the module."""
    parent = {k: k for k in pos}

    def find(k):
        while parent[k] != k:
            k = parent[k]
        return k

    out = set()
    for _, hi, lo in reference_edges(pos, ranges):
        ra, rb = find(hi), find(lo)
        if ra != rb:
            parent[ra] = rb
            if hi == node:
                out.add(lo)
            elif lo == node:
                out.add(hi)
    return out


def networkx_lmst(node: int, pos, ranges) -> set[int]:
    """networkx MST with the weight triple encoded as its rank (unique weights)."""
    graph = nx.Graph()
    graph.add_nodes_from(pos)
    for rank, (_, hi, lo) in enumerate(reference_edges(pos, ranges)):
        graph.add_edge(hi, lo, weight=rank)
    tree = nx.minimum_spanning_tree(graph, algorithm="prim")
    return set(tree.neighbors(node))


def as_dict(points: np.ndarray) -> dict[int, tuple[float, float]]:
    return {i: (float(x), float(y)) for i, (x, y) in enumerate(points)}


def one_hop(points: np.ndarray, ranges: np.ndarray, i: int) -> list[int]:
    """Definition 4 by brute force: j with ||r_j - r_i|| <= l_i (i included)."""
    return [j for j in range(len(points)) if math.dist(points[i], points[j]) <= ranges[i]]


def random_points(seed: int, n: int, side: float) -> np.ndarray:
    return np.random.default_rng(seed).uniform(0.0, side, size=(n, 2))


seeds = st.integers(min_value=0, max_value=2**32 - 1)

# Points on a coarse grid of 1/4 m produce many exactly equal distances (ties).
grid_points = st.lists(
    st.tuples(st.integers(0, 24), st.integers(0, 24)), min_size=1, max_size=30, unique=True
).map(lambda pts: np.array(pts, dtype=float) / 4.0)

# ------------------------------------------------------------------------- properties


@settings(max_examples=150, deadline=None)
@given(seed=seeds, n=st.integers(1, 60), comm_range=st.floats(0.5, 4.0))
def test_directed_degree_at_most_six_and_tree_edges_visible(seed, n, comm_range):
    points = random_points(seed, n, 6.0)
    directed = lmst_topology(points, comm_range)
    for i, out in enumerate(directed):
        assert len(out) <= 6  # Proposition 1
        for j in out:
            assert math.dist(points[i], points[j]) <= comm_range


@settings(max_examples=100, deadline=None)
@given(points=grid_points, comm_range=st.sampled_from([0.25, 0.5, 0.75, 1.0, 1.25]))
def test_degree_bound_holds_on_lattices_with_ties(points, comm_range):
    for out in lmst_topology(points, comm_range):
        assert len(out) <= 6


@settings(max_examples=150, deadline=None)
@given(seed=seeds, n=st.integers(1, 60), comm_range=st.floats(0.5, 3.0), hetero=st.booleans())
def test_variants_preserve_physical_components(seed, n, comm_range, hetero):
    """Proposition 2 (and Li–Hou–Sha for G0+/G0-): same components as the unit-disk graph."""
    points = random_points(seed, n, 6.0)
    rng = np.random.default_rng(seed + 1)
    ranges = rng.uniform(0.5, 1.5, n) * comm_range if hetero else np.full(n, comm_range)
    physical = physical_topology(points, ranges)
    expected = connected_components(physical)
    for variant in ("directed", "plus", "minus"):
        logical = lmst_topology(points, ranges, variant)
        assert connected_components(logical) == expected, variant
        for i, out in enumerate(logical):
            assert out <= physical[i], variant  # logical edges are physical edges


@settings(max_examples=100, deadline=None)
@given(points=grid_points, comm_range=st.sampled_from([0.25, 0.5, 0.75, 1.0]))
def test_minus_components_on_lattices(points, comm_range):
    physical = physical_topology(points, comm_range)
    minus = lmst_topology(points, comm_range, "minus")
    assert connected_components(minus) == connected_components(physical)


@settings(max_examples=150, deadline=None)
@given(seed=seeds, n=st.integers(2, 25), hetero=st.booleans())
def test_matches_reference_kruskal_and_networkx(seed, n, hetero):
    rng = np.random.default_rng(seed)
    points = rng.uniform(0.0, 3.0, (n, 2))
    ids = rng.choice(10_000, size=n, replace=False).tolist()
    pos = {ids[k]: (float(x), float(y)) for k, (x, y) in enumerate(points)}
    ranges = {i: float(rng.uniform(1.0, 3.0)) if hetero else 2.0 for i in ids}
    node = ids[0]
    result = lmst_neighbors(node, pos, ranges)
    hood = {k: p for k, p in pos.items() if math.dist(p, pos[node]) <= ranges[node]}
    assert result == reference_kruskal(node, hood, ranges)
    assert result == networkx_lmst(node, hood, ranges)


@settings(max_examples=150, deadline=None)
@given(points=grid_points, data=st.data())
def test_lattice_ties_follow_weight_triple(points, data):
    """Equal distances everywhere: the (max id, min id) rule decides, as networkx agrees."""
    n = len(points)
    ids = data.draw(st.permutations(range(100, 100 + n)))
    pos = {ids[k]: (float(x), float(y)) for k, (x, y) in enumerate(points)}
    node = data.draw(st.sampled_from(ids))
    ranges = {k: 1.0 if k != node else 9.0 for k in ids}  # every node in N_i, G_i as drawn
    result = lmst_neighbors(node, pos, ranges)
    assert result == reference_kruskal(node, pos, ranges)
    assert result == networkx_lmst(node, pos, ranges)


def test_unit_square_tie_break_by_hand():
    # 0=(0,0) 1=(1,0) 2=(0,1) 3=(1,1); all sides 1, diagonals √2, range 1.5.
    # Triples: (1,1,0) < (1,2,0) < (1,3,1) < (1,3,2): Kruskal keeps 0-1, 0-2, 1-3.
    points = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    assert lmst_topology(points, 1.5) == [{1, 2}, {0, 3}, {0}, {1}]
    assert lmst_topology(points, 1.5, "minus") == [{1, 2}, {0, 3}, {0}, {1}]
    # Swap the labels of (1,0) and (1,1): 0=(0,0) 1=(1,1) 2=(0,1) 3=(1,0). Triples:
    # 0-2 (1,2,0) < 1-2 (1,2,1) < 0-3 (1,3,0) < 1-3 (1,3,1): keeps 0-2, 1-2, 0-3.
    swapped = points[[0, 3, 2, 1]]
    assert lmst_topology(swapped, 1.5) == [{2, 3}, {2}, {0, 1}, {0}]


def test_pentagon_tie_break_by_hand():
    """Equal sides, ids 0,4,1,3,2 around the cycle: the heaviest triple is (d, 4, 1).

    (Ordering by (d, min id, max id) instead would drop edge 2-3.) The sides come
    from sin/cos, so they are equal only up to float noise.
    """
    order = [0, 4, 1, 3, 2]
    angles = 2 * np.pi * np.arange(5) / 5 + 0.3
    pos = {
        k: (float(np.cos(a)) + 5.0, float(np.sin(a)) - 2.0)
        for k, a in zip(order, angles, strict=True)
    }
    # Ranges 1.5 m, the node's own 2 m: every corner is in its N_i, the sides (1.18 m)
    # are visible and the diagonals (1.90 m > min of two ranges) not; G_i is the 5-cycle.
    expected = {0: {4, 2}, 4: {0}, 1: {3}, 3: {1, 2}, 2: {3, 0}}
    for node, logical in expected.items():
        assert lmst_neighbors(node, pos, {k: 2.0 if k == node else 1.5 for k in pos}) == logical
    # With 1.5 m for the node as well, its N_i is its two sides' corners (Definition 4).
    assert lmst_neighbors(4, pos, 1.5) == {0, 1}


@pytest.mark.parametrize("sides", [5, 6, 7])
def test_regular_polygon_ties_for_every_labelling(sides):
    angles = 2 * np.pi * np.arange(sides) / sides
    corners = [(float(np.cos(a)), float(np.sin(a))) for a in angles]
    side = math.dist(corners[0], corners[1])
    comm_range = 1.05 * side  # only the sides are visible (the node reaches every corner)
    for labels in itertools.islice(itertools.permutations(range(sides)), 0, None, 7):
        pos = dict(zip(labels, corners, strict=True))
        for node in pos:
            ranges = {k: 2.5 if k == node else comm_range for k in pos}
            assert lmst_neighbors(node, pos, ranges) == reference_kruskal(node, pos, ranges)


def test_lattice_float_noise_does_not_decide_ties():
    """A 0.1 m grid has ulp-level noise in its distances; ids must still break the ties."""
    xs, ys = np.meshgrid(np.arange(6.0), np.arange(6.0))
    exact = np.c_[xs.ravel(), ys.ravel()]  # integer grid: exactly equal distances
    noisy = exact * 0.1 + 3.7
    steps = {float(np.hypot(*(noisy[i] - noisy[j]))) for i in range(36) for j in range(i)}
    assert len({d for d in steps if d < 0.12}) > 1  # the noise is real
    expected = lmst_topology(exact, 1.2)
    assert lmst_topology(noisy, 0.12) == expected
    for i in range(36):
        hood = {j: tuple(exact[j]) for j in one_hop(exact, np.full(36, 1.2), i)}
        assert expected[i] == reference_kruskal(i, hood, dict.fromkeys(hood, 1.2))
    assert is_connected(expected)


@settings(max_examples=100, deadline=None)
@given(seed=seeds, n=st.integers(1, 20), data=st.data())
def test_independent_of_insertion_order_and_labels(seed, n, data):
    rng = np.random.default_rng(seed)
    points = rng.uniform(0.0, 2.0, (n, 2))
    pos = as_dict(points)
    node = data.draw(st.integers(0, n - 1))
    expected = lmst_neighbors(node, pos, 1.2)
    order = data.draw(st.permutations(list(pos)))
    assert lmst_neighbors(node, {k: pos[k] for k in order}, 1.2) == expected
    # Consistent relabelling: points in general position, so ids only name nodes.
    labels = rng.choice(1000, size=n, replace=False).tolist()
    relabelled = {labels[k]: pos[k] for k in order}
    assert lmst_neighbors(labels[node], relabelled, 1.2) == {labels[j] for j in expected}


@settings(max_examples=100, deadline=None)
@given(points=grid_points, data=st.data())
def test_order_preserving_relabel_on_lattices(points, data):
    n = len(points)
    labels = sorted(data.draw(st.lists(st.integers(0, 10**6), min_size=n, max_size=n, unique=True)))
    pos = as_dict(points)
    node = data.draw(st.integers(0, n - 1))
    expected = lmst_neighbors(node, pos, 0.6)
    relabelled = {labels[k]: v for k, v in reversed(pos.items())}
    assert lmst_neighbors(labels[node], relabelled, 0.6) == {labels[j] for j in expected}


@settings(max_examples=80, deadline=None)
@given(seed=seeds, n=st.integers(1, 40), hetero=st.booleans())
def test_topology_equals_per_node_lmst(seed, n, hetero):
    """lmst_topology is lmst_neighbors on each Definition-4 neighbourhood."""
    rng = np.random.default_rng(seed)
    points = rng.uniform(0.0, 5.0, (n, 2))
    ranges = rng.uniform(0.8, 2.0, n) if hetero else np.full(n, 1.5)
    directed = lmst_topology(points, ranges)
    for i in range(n):
        hood = one_hop(points, ranges, i)
        pos = {j: tuple(points[j]) for j in hood}
        assert directed[i] == lmst_neighbors(i, pos, {j: float(ranges[j]) for j in hood})
        for j in directed[i]:
            assert math.dist(points[i], points[j]) <= min(ranges[i], ranges[j])


@settings(max_examples=80, deadline=None)
@given(seed=seeds, n=st.integers(1, 40), hetero=st.booleans())
def test_the_whole_swarm_gives_the_same_lmst_as_the_neighbourhood(seed, n, hetero):
    """positions may hold more than N_i (the whole swarm, say): G_i is still built on
    N_i ∪ {i} (Definition 4), not on every node given (it was, and differed)."""
    rng = np.random.default_rng(seed)
    points = rng.uniform(0.0, 5.0, (n, 2))
    ranges = rng.uniform(0.8, 2.0, n) if hetero else np.full(n, 1.5)
    everyone = {j: float(ranges[j]) for j in range(n)}
    for i in range(n):
        hood = one_hop(points, ranges, i)
        alone = lmst_neighbors(i, {j: tuple(points[j]) for j in hood}, everyone)
        assert lmst_neighbors(i, as_dict(points), everyone) == alone
        assert alone == networkx_lmst(i, {j: tuple(points[j]) for j in hood}, everyone)


@settings(max_examples=80, deadline=None)
@given(seed=seeds, n=st.integers(1, 40))
def test_variants_definitions_and_local_variant(seed, n):
    points = random_points(seed, n, 5.0)
    directed = lmst_topology(points, 1.5)
    plus = lmst_topology(points, 1.5, "plus")
    minus = lmst_topology(points, 1.5, "minus")
    for i in range(n):
        assert plus[i] == directed[i] | {j for j in range(n) if i in directed[j]}
        assert minus[i] == {j for j in directed[i] if i in directed[j]}
        assert minus[i] <= directed[i] <= plus[i]
        # What agent i computes from the lmst field of the beacons it hears.
        heard = {j: frozenset(directed[j]) for j in one_hop(points, np.full(n, 1.5), i) if j != i}
        assert local_variant(i, directed[i], heard, "plus") == plus[i]
        assert local_variant(i, directed[i], heard, "minus") == minus[i]
        assert local_variant(i, directed[i], heard, "directed") == directed[i]
    for i, out in enumerate(plus):
        assert all(i in plus[j] for j in out)


@settings(max_examples=100, deadline=None)
@given(seed=seeds, n=st.integers(1, 50), comm_range=st.floats(0.3, 3.0))
def test_physical_topology_matches_brute_force(seed, n, comm_range):
    points = random_points(seed, n, 5.0)
    ranges = np.random.default_rng(seed).uniform(0.5, 1.0, n) * comm_range
    physical = physical_topology(points, ranges)
    for i, j in itertools.combinations(range(n), 2):
        linked = math.dist(points[i], points[j]) <= min(ranges[i], ranges[j])
        assert (j in physical[i]) == linked
        assert (i in physical[j]) == linked
    graph = nx.Graph()
    graph.add_nodes_from(range(n))
    graph.add_edges_from((i, j) for i, out in enumerate(physical) for j in out)
    expected = sorted((set(c) for c in nx.connected_components(graph)), key=min)
    assert connected_components(physical) == expected
    assert is_connected(physical) == nx.is_connected(graph)


def test_paper_headline_degrees():
    """Li–Hou–Sha: 100 nodes in 1000 m × 1000 m, l = 250 m → LMST degree ≈ 2.06.

    The paper's max-power 16.48 counts the node itself (Definition 4 has i ∈ N_i);
    the expected degree without it is 99·F(0.25), F(d) = πd² − 8d³/3 + d⁴/2 the
    distance CDF of two uniform points in the unit square (boundary effects).
    """
    seeds_ = range(50)
    degree = {v: [] for v in ("directed", "plus", "minus")}
    physical_degree = []
    for seed in seeds_:
        points = np.random.default_rng(seed).uniform(0.0, 1000.0, (100, 2))
        directed = lmst_topology(points, 250.0)
        assert max(len(out) for out in directed) <= 6
        for variant in degree:
            adj = apply_variant(directed, variant)
            degree[variant].append(np.mean([len(out) for out in adj]))
        physical_degree.append(np.mean([len(out) for out in physical_topology(points, 250.0)]))
    mean = {v: float(np.mean(d)) for v, d in degree.items()}
    assert mean["minus"] <= mean["directed"] <= mean["plus"]
    for variant, value in mean.items():
        assert abs(value - 2.06) < 0.05, (variant, value)
    d = 0.25
    expected_physical = 99 * (math.pi * d**2 - 8 * d**3 / 3 + d**4 / 2)
    assert abs(np.mean(physical_degree) - expected_physical) < 0.4
    assert abs(np.mean(physical_degree) + 1.0 - 16.48) < 0.5


# ---------------------------------------------------------------- radius, power, misc


def test_transmission_radius_and_power_ratio():
    pos = {0: (0.0, 0.0), 1: (3.0, 4.0), 2: (1.0, 0.0), 7: (-6.0, 8.0)}
    assert transmission_radius(0, pos, {1, 2}) == pytest.approx(5.0)
    assert transmission_radius(0, pos, {1, 2, 7}) == pytest.approx(10.0)
    assert transmission_radius(0, pos, set()) == 0.0
    radii = np.array([5.0, 1.0, 0.0])
    ranges = np.array([10.0, 10.0, 20.0])
    assert power_ratio(radii, ranges) == pytest.approx(26.0 / 600.0)
    assert power_ratio(radii, ranges, alpha=4.0) == pytest.approx(626.0 / (2e4 + 1.6e5))


@settings(max_examples=50, deadline=None)
@given(seed=seeds, n=st.integers(2, 60))
def test_lmst_power_never_exceeds_max_power(seed, n):
    points = random_points(seed, n, 6.0)
    directed = lmst_topology(points, 2.0)
    pos = as_dict(points)
    radii = [transmission_radius(i, pos, directed[i]) for i in range(n)]
    assert all(r <= 2.0 for r in radii)
    assert 0.0 <= power_ratio(radii, np.full(n, 2.0)) <= 1.0


def test_forest_when_neighbourhood_disconnected():
    # 0 and 1 are 1 m apart, 2 is beyond everyone's range: LN_0 = {1}, LN_2 = ∅.
    pos = {0: (0.0, 0.0), 1: (1.0, 0.0), 2: (10.0, 0.0)}
    assert lmst_neighbors(0, pos, 2.0) == {1}
    assert lmst_neighbors(2, pos, 2.0) == set()
    assert lmst_neighbors(5, {5: (0.0, 0.0)}, 1.0) == set()
    assert lmst_topology(np.zeros((0, 2)), 1.0) == []
    assert connected_components([set(), set()]) == [{0}, {1}]


def test_heterogeneous_range_blocks_edge():
    # 0-1 is 2 m; node 1 only reaches 1.5 m, so (0, 1) is not in G_0 although 1 ∈ N_0.
    pos = {0: (0.0, 0.0), 1: (2.0, 0.0), 2: (1.0, 0.2)}
    ranges = {0: 3.0, 1: 1.5, 2: 3.0}
    assert lmst_neighbors(0, pos, ranges) == {2}
    assert lmst_neighbors(0, pos, 3.0) == {2}  # triangle: 0-2 and 2-1 shorter than 0-1
    pos[2] = (1.0, 5.0)
    assert lmst_neighbors(0, pos, ranges) == set()
    assert lmst_neighbors(0, pos, 3.0) == {1}


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda: lmst_neighbors(9, {0: (0.0, 0.0)}, 1.0), "node_id"),
        (lambda: lmst_neighbors(0, {0: (0.0, float("nan"))}, 1.0), "positions"),
        (lambda: lmst_neighbors(0, {0: (0.0, 0.0, 1.0)}, 1.0), "positions"),
        (lambda: lmst_neighbors(0, {0: (0.0, 0.0)}, 0.0), "comm_range"),
        (lambda: lmst_neighbors(0, {0: (0.0, 0.0)}, float("inf")), "comm_range"),
        (lambda: lmst_neighbors(0, {0: (0, 0), 1: (1, 0)}, {0: 1.0}), "comm_range"),
        (lambda: lmst_neighbors(0, {0: (0, 0), 1.5: (1, 0)}, 1.0), "positions"),
        (lambda: lmst_neighbors(0, {0: (0, 0)}, "far"), "comm_range"),
        (lambda: lmst_topology(np.zeros((3, 3)), 1.0), "positions"),
        (lambda: lmst_topology(np.zeros((3, 2)), [1.0, 1.0]), "comm_range"),
        (lambda: lmst_topology(np.zeros((3, 2)), [1.0, -1.0, 1.0]), "comm_range"),
        (lambda: lmst_topology(np.zeros((3, 2)), 1.0, "both"), "variant"),
        (lambda: apply_variant([{1}, {5}], "plus"), "directed"),
        (lambda: local_variant(0, set(), {}, "sideways"), "variant"),
        (lambda: physical_topology([[0.0, np.inf]], 1.0), "positions"),
        (lambda: connected_components([{3}]), "adjacency"),
        (lambda: transmission_radius(0, {0: (0, 0)}, {4}), "positions"),
        (lambda: power_ratio([1.0], [1.0, 2.0]), "tx_radii"),
        (lambda: power_ratio([-1.0], [1.0]), "tx_radii"),
        (lambda: power_ratio([1.0], [0.0]), "max_ranges"),
        (lambda: power_ratio([1.0], [1.0], alpha=0.0), "alpha"),
    ],
)
def test_bad_input_raises_value_error(call, message):
    with pytest.raises(ValueError, match=message):
        call()


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 25))
def test_local_tree_rows_equal_lmst_neighbors(seed: int, n: int) -> None:
    """The agent's unchecked entry point gives the public function's LN_i and radius."""
    from agents.topology import local_tree_rows, transmission_radius

    rng = np.random.default_rng(seed)
    xy = rng.uniform(0.0, 20.0, (n, 2))
    ranges = rng.uniform(4.0, 12.0, n)
    centre = int(rng.integers(n))
    hood = one_hop(xy, ranges, centre)  # the agent's table: its N_i
    positions = {k: xy[k] for k in hood}
    expected = lmst_neighbors(centre, positions, {k: float(ranges[k]) for k in hood})
    rows, radius = local_tree_rows(xy[hood], ranges[hood], hood.index(centre))
    assert {hood[r] for r in rows} == expected
    assert radius == transmission_radius(centre, positions, expected)


def test_lmst_topology_takes_a_mapping_of_ranges_as_lmst_neighbors_does() -> None:
    rng = np.random.default_rng(5)
    pos = rng.uniform(0.0, 6.0, (12, 2))
    ranges = rng.uniform(1.5, 4.0, 12)
    by_id = {i: float(r) for i, r in enumerate(ranges)}
    for variant in VARIANTS:
        assert lmst_topology(pos, by_id, variant) == lmst_topology(pos, ranges, variant)
    assert physical_topology(pos, by_id) == physical_topology(pos, ranges)
    with pytest.raises(ValueError, match=r"comm_range: no range for node\(s\) \[11\]"):
        lmst_topology(pos, {i: 2.0 for i in range(11)})
