"""world.metrics: contact events, separation, safety region, spread/convergence, graphs, JSON."""

from __future__ import annotations

import itertools
import json
import math
import re

import networkx as nx
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agents.safety import in_safety_region
from world import analysis, metric_table
from world.metric_table import Origin
from world.metrics import COMPUTED_KEYS, EXTRA_KEYS, MetricsAccumulator


def _acc(n: int, m: int = 0, **kw: object) -> MetricsAccumulator:
    args: dict[str, object] = {
        "radii": np.full(n, 0.1),
        "comm_range": np.full(n, 5.0),
        "sense_range": np.full(n, 3.0),
        "a_max": np.full(n, 0.1),
        "v_max": np.full(n, 2.0),
        "obstacle_radius": np.full(m, 0.5),
        "dt": 0.1,
    }
    args.update(kw)
    return MetricsAccumulator(n, **args)  # type: ignore[arg-type]


def _tick(
    acc: MetricsAccumulator,
    k: int,
    pos,
    vel=None,
    logical=None,
    opos=None,
    ovel=None,
    alive=None,
    u=None,
):  # type: ignore[no-untyped-def]
    n = len(pos)
    pos = np.asarray(pos, float)
    vel = np.zeros((n, 2)) if vel is None else np.asarray(vel, float)
    opos = np.zeros((0, 2)) if opos is None else np.asarray(opos, float)
    ovel = np.zeros_like(opos) if ovel is None else np.asarray(ovel, float)
    logical = [set() for _ in range(n)] if logical is None else logical
    u = np.zeros((n, 2)) if u is None else u
    acc.on_tick(k, 0.1 * k, pos, vel, u, logical, opos, ovel, alive)


EXTRA = {
    "robots": 2,
    "duration_s": 1.0,
    "wall_s": np.float64(0.5),
    "beacons_sent": np.int64(10),
    "beacons_delivered": 8,
    "beacons_lost": 2,
    "observed_loss_rate": 0.2,
    "controller_steps": 20,
    "qp_solves": 3,
    "qp_slack_active": 0,
    "qp_solve_ms_p50": 0.2,
    "qp_solve_ms_p99": float("nan"),
    "deadline_misses": 0,
    "bad_messages": 0,
    "transmit_power_ratio": 0.4,
    "sensed_truncated": 0,
}


def test_contact_counted_once_per_contact() -> None:
    acc = _acc(3, m=1)
    # Robot 0 and 1 touch (gap < 0) over ticks 1-3, part at 4, touch again at 5.
    xs = [0.5, 0.15, 0.1, 0.19, 0.3, 0.1]
    for k, x in enumerate(xs):
        _tick(acc, k, [[0.0, 0.0], [x, 0.0], [10.0, 10.0]], opos=[[10.0, 10.55 if k < 2 else 10.7]])
    acc.finish(0.6)
    out = acc.result(EXTRA)
    # Contacts: robot pair (0, 1) twice; robot 2 with the obstacle once (ticks 0-1).
    assert out["collisions"] == 3
    pairs = [(c["kind"], c["i"], c["j"]) for c in out["collision_pairs"]]
    assert sorted(pairs) == [("obstacle", 2, 0), ("robot", 0, 1), ("robot", 0, 1)]
    times = sorted(c["t"] for c in out["collision_pairs"] if c["kind"] == "robot")
    assert times == pytest.approx([0.1, 0.5])
    assert out["min_separation_m"] == pytest.approx(0.1 - 0.2)  # x = 0.1 at radius 0.1 each


def test_touching_exactly_is_not_contact() -> None:
    acc = _acc(2)
    _tick(acc, 0, [[0.0, 0.0], [0.2, 0.0]])  # ||r_ij|| = s_i + s_j: not < , so no contact
    assert acc.computed()["collisions"] == 0
    assert acc.computed()["min_separation_m"] == pytest.approx(0.0, abs=1e-15)


def _brute_min_gap(pos, radii, opos, orad):  # type: ignore[no-untyped-def]
    best = math.inf
    for i, j in itertools.combinations(range(len(pos)), 2):
        best = min(best, math.dist(pos[i], pos[j]) - radii[i] - radii[j])
    for i in range(len(pos)):
        for o in range(len(opos)):
            best = min(best, math.dist(pos[i], opos[o]) - radii[i] - orad[o])
    return best


@settings(max_examples=60, deadline=None)
@given(
    n=st.integers(2, 20),
    m=st.integers(0, 4),
    seed=st.integers(0, 2**32 - 1),
    spread=st.sampled_from([1.0, 20.0, 500.0]),
)
def test_min_separation_matches_brute_force(n: int, m: int, seed: int, spread: float) -> None:
    rng = np.random.default_rng(seed)
    radii = rng.uniform(0.05, 0.8, n)
    orad = rng.uniform(0.0, 2.0, m)
    # Small ranges and sparse layouts exercise the nearest-neighbour fallback.
    acc = _acc(
        n,
        m,
        radii=radii,
        obstacle_radius=orad,
        sense_range=np.full(n, 0.5),
        comm_range=np.full(n, 1.0),
    )
    expect = math.inf
    prev = None
    for k in range(3):
        pos = rng.uniform(0, spread, (n, 2))
        opos = rng.uniform(0, spread, (m, 2))
        _tick(acc, k, pos, opos=opos)
        expect = min(expect, _brute_min_gap(pos, radii, opos, orad))
        if prev is not None:
            expect = min(expect, _brute_swept_gap(*prev, pos, opos, radii, orad))
        prev = (pos, opos)
    assert acc.computed()["min_separation_m"] == pytest.approx(expect, rel=1e-12, abs=1e-12)


def _brute_swept_gap(pos0, opos0, pos1, opos1, radii, orad):  # type: ignore[no-untyped-def]
    """Min gap over every pair along the straight moves from one state to the next."""
    from world.swept import segment_min_distance

    best = math.inf
    for i, j in itertools.combinations(range(len(pos0)), 2):
        d = segment_min_distance((pos0[j] - pos0[i])[None], (pos1[j] - pos1[i])[None])[0]
        best = min(best, d - radii[i] - radii[j])
    for i in range(len(pos0)):
        for o in range(len(opos0)):
            d = segment_min_distance((opos0[o] - pos0[i])[None], (opos1[o] - pos1[i])[None])[0]
            best = min(best, d - radii[i] - orad[o])
    return best


def test_robots_passing_through_each_other_between_ticks_collide() -> None:
    """Eq. 16 moves robots in straight lines: a crossing inside one step is a contact."""
    acc = _acc(2)
    _tick(acc, 0, [[0.0, 0.0], [1.0, 0.02]])
    _tick(acc, 1, [[1.0, 0.0], [0.0, 0.02]])  # swapped places: 1 m apart at both ticks
    _tick(acc, 2, [[2.0, 0.0], [-1.0, 0.02]])
    out = acc.computed()
    assert out["collisions"] == 1
    assert [(c["i"], c["j"], c["t"]) for c in out["collision_pairs"]] == [(0, 1, 0.1)]
    assert out["min_separation_m"] == pytest.approx(0.02 - 0.2)


def test_safety_region_violation_cases() -> None:
    acc = _acc(2, sense_range=np.full(2, 5.0))
    # Head-on at 1 m, closing at 2 m/s: Δr^C = sqrt(l² + v²·2l/a_max) = 4.0 m > 1 m → unsafe.
    _tick(acc, 0, [[0.0, 0.0], [1.0, 0.0]], vel=[[1.0, 0.0], [-1.0, 0.0]])
    assert acc.computed()["safety_region_violations"] == 1
    # Separating: θ = π ≥ θ^c → safe.
    _tick(acc, 1, [[0.0, 0.0], [1.0, 0.0]], vel=[[-1.0, 0.0], [1.0, 0.0]])
    # Head-on but beyond the sensing range (5 m): not counted.
    _tick(acc, 2, [[0.0, 0.0], [6.0, 0.0]], vel=[[1.0, 0.0], [-1.0, 0.0]])
    # Closing slowly from far enough: v = 0.02 m/s → Δr^C = sqrt(0.04 + 0.0004·4) ≈ 0.204 m.
    _tick(acc, 3, [[0.0, 0.0], [1.0, 0.0]], vel=[[0.01, 0.0], [-0.01, 0.0]])
    assert acc.computed()["safety_region_violations"] == 1


def test_safety_region_obstacle_and_asymmetric_sensing() -> None:
    # Robot 0 senses 1 but not vice versa: the pair is judged from robot 0's view alone.
    acc = _acc(2, m=1, sense_range=np.array([3.0, 0.5]))
    _tick(
        acc,
        0,
        [[0.0, 0.0], [2.0, 0.0]],
        vel=[[1.0, 0.0], [0.0, 0.0]],
        opos=[[-2.0, 0.0]],
        ovel=[[2.0, 0.0]],
    )
    # Pair (0, 1): head-on, Δr^C = sqrt(0.04 + 1·0.4/0.1) ≈ 2.01 m > 2 m → unsafe.
    # Obstacle catching up from behind at 1 m/s relative: Δr^C = sqrt(0.36 + 1.2/0.1) > 2 m.
    assert acc.computed()["safety_region_violations"] == 2
    # Dead robots are not judged (and not sensed).
    _tick(
        acc,
        1,
        [[0.0, 0.0], [2.0, 0.0]],
        vel=[[1.0, 0.0], [0.0, 0.0]],
        opos=[[0.0, 20.0]],
        alive=np.array([True, False]),
    )
    assert acc.computed()["safety_region_violations"] == 2


def _view_unsafe(ri, vi, pj, vj, sense: float, l_pair: float, a_max: float, vrel: float) -> bool:  # type: ignore[no-untyped-def]
    """Scalar reference: robot at ri, vi senses object at pj, vj and is outside X^S."""
    rij = np.asarray(pj) - ri
    d = float(np.hypot(*rij))
    if d > sense:
        return False
    w = vi - np.asarray(vj)
    speed = float(np.hypot(*w))
    cos_t = float(w @ rij) / (d * speed) if speed > 0 else 0.0
    theta = math.acos(max(-1.0, min(1.0, cos_t))) if speed > 0 else math.pi / 2
    rate = -float(w @ rij) / d
    return not in_safety_region(d, rate, theta, l_pair, a_max, vrel)


@pytest.mark.parametrize("uniform_a_max", [False, True])
def test_safety_violations_match_scalar_reference(uniform_a_max: bool) -> None:
    # A pair's two views are evaluated once when their a_max agree, twice otherwise.
    rng = np.random.default_rng(21)
    n, m = 15, 3
    ls = rng.uniform(1.0, 4.0, n)
    a_max = np.full(n, 0.3) if uniform_a_max else rng.uniform(0.05, 1.0, n)
    radii = rng.uniform(0.05, 0.2, n)
    orad = rng.uniform(0.1, 0.5, m)
    acc = _acc(n, m, sense_range=ls, a_max=a_max, radii=radii, obstacle_radius=orad)
    expect = 0
    for k in range(20):
        pos = rng.uniform(0, 8, (n, 2))
        vel = rng.uniform(-1.4, 1.4, (n, 2))
        opos = rng.uniform(0, 8, (m, 2))
        ovel = rng.uniform(-0.5, 0.5, (m, 2))
        _tick(acc, k, pos, vel=vel, opos=opos, ovel=ovel)
        for i, j in itertools.combinations(range(n), 2):
            l_ij = radii[i] + radii[j]
            expect += _view_unsafe(
                pos[i], vel[i], pos[j], vel[j], ls[i], l_ij, a_max[i], 4.0
            ) or _view_unsafe(pos[j], vel[j], pos[i], vel[i], ls[j], l_ij, a_max[j], 4.0)
        for i in range(n):
            for o in range(m):
                vrel = 2.0 + float(np.hypot(*ovel[o]))
                l_io = radii[i] + orad[o]
                expect += _view_unsafe(
                    pos[i], vel[i], opos[o], ovel[o], ls[i], l_io, a_max[i], vrel
                )
    got = acc.computed()["safety_region_violations"]
    assert expect > 10  # the scenario is not trivially safe
    assert got == expect


def test_spread_and_convergence_on_synthetic_series() -> None:
    n = 6
    rng = np.random.default_rng(3)
    offsets = rng.normal(size=(n, 2))
    offsets -= offsets.mean(axis=0)
    common = np.array([1.0, 0.5])
    acc = _acc(n, spread_threshold=0.05)
    spreads, times = [], []
    for k in range(100):
        t = 0.1 * k
        vel = common + offsets * math.exp(-0.5 * t)
        pos = np.column_stack([np.arange(n) * 1.0, np.zeros(n)])
        _tick(acc, k, pos, vel=vel)
        spreads.append(max(np.hypot(*(vel - vel.mean(axis=0)).T)))
        times.append(t)
    acc.finish(10.0)
    out = acc.computed()
    assert out["velocity_spread_initial"] == pytest.approx(spreads[0])
    assert out["velocity_spread_final"] == pytest.approx(spreads[-1])
    last_above = max(k for k, s in enumerate(spreads) if s >= 0.05)
    assert out["convergence_time_s"] == pytest.approx(times[last_above + 1])
    t_series, s_series = acc.spread_series()
    np.testing.assert_allclose(s_series, spreads)
    np.testing.assert_allclose(t_series, times)


def test_convergence_resets_and_none_when_not_converged() -> None:
    acc = _acc(2, spread_threshold=0.1)
    pos = [[0.0, 0.0], [1.0, 0.0]]
    for k, dv in enumerate([1.0, 0.01, 0.01, 0.5, 0.01, 0.01]):
        _tick(acc, k, pos, vel=[[0.0, 0.0], [dv, 0.0]])
    assert acc.computed()["convergence_time_s"] == pytest.approx(0.4)
    acc.finish(0.6, pos=np.array(pos), vel=np.array([[0.0, 0.0], [0.9, 0.0]]))
    out = acc.computed()
    assert out["convergence_time_s"] is None  # the final state is spread out again
    assert out["velocity_spread_final"] == pytest.approx(0.45)


def test_spread_ignores_dead_robots() -> None:
    acc = _acc(3)
    _tick(
        acc,
        0,
        [[0, 0], [1, 0], [2, 0]],
        vel=[[1, 0], [1, 0], [-5, 0]],
        alive=np.array([True, True, False]),
    )
    assert acc.computed()["velocity_spread_initial"] == 0.0


def test_a_swarm_with_no_live_robot_has_not_converged() -> None:
    """All robots killed: no spread to speak of (null, "none live"), and no convergence
    (it was 0 m/s, so a dead swarm 'converged' when it died); a sample without a live
    robot counts as spread out, so a revived swarm converges after it."""
    pos = [[0.0, 0.0], [1.0, 0.0]]
    vel = [[1.0, 0.0], [1.5, 0.0]]  # 0.25 m/s from the mean: above 0.05
    acc = _acc(2)
    for k, alive in enumerate([[True, True], [True, False], [False, False], [False, False]]):
        _tick(acc, k, pos, vel=vel, alive=np.array(alive))
    out = acc.computed()
    assert out["velocity_spread_initial"] == pytest.approx(0.25)
    assert out["velocity_spread_final"] is None and out["convergence_time_s"] is None
    assert metric_table.metric("velocity_spread_final").text(out) == "none live"
    assert analysis.convergence_time([0.0, 0.1, 0.2, 0.3], [0.25, 0.0, np.nan, 0.0]) == 0.3
    assert math.isnan(analysis.velocity_spread(np.zeros((2, 2)), np.zeros(2, dtype=bool)))
    dead = _acc(2)
    _tick(dead, 0, pos, vel=vel, alive=np.array([False, False]))
    assert dead.computed()["velocity_spread_initial"] is None


def test_a_tick_with_no_live_robot_is_no_connected_graph() -> None:
    """Two robots out of each other's range: disconnected at tick 0, then one alone
    (connected, trivially), then none: the fraction is over the two ticks with a live
    robot (it read 2/3 when a dead swarm counted as connected); all dead, it is null."""
    apart = [[0.0, 0.0], [50.0, 0.0]]
    acc = _acc(2)
    for k, alive in enumerate([[True, True], [True, False], [False, False]]):
        _tick(acc, k, apart, alive=np.array(alive))
    out = acc.computed()
    assert out["physical_connected_fraction"] == 0.5
    assert out["lmst_connected_fraction"] == 0.5
    dead = _acc(2)
    _tick(dead, 0, apart, alive=np.array([False, False]))
    assert dead.computed()["physical_connected_fraction"] is None
    assert dead.computed()["lmst_connected_fraction"] is None
    assert metric_table.metric("physical_connected_fraction").text(dead.computed()) == (
        "no live robot"
    )


def test_connectivity_fractions_on_hand_made_graphs() -> None:
    acc = _acc(4, comm_range=np.array([1.5, 1.5, 1.5, 1.0]))
    line = [[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 0.0]]
    chain = [{1}, {2}, {3}, set()]  # directed edges, undirected chain 0-1-2-3
    broken = [{1}, {0}, {3}, {2}]  # {0,1} and {2,3}
    # tick 0: physical connected, logical connected
    _tick(acc, 0, line, logical=chain)
    # tick 1: physical connected, logical broken
    _tick(acc, 1, line, logical=broken)
    # tick 2: robot 3 is 1.2 m from 2, beyond min(l_2, l_3) = 1.0 → physical broken
    _tick(acc, 2, [[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.2, 0.0]], logical=chain)
    # tick 3: robot 3 dead → the live robots {0,1,2} are connected in both graphs
    _tick(
        acc,
        3,
        [[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.2, 0.0]],
        logical=[*broken[:2], {1}, set()],
        alive=np.array([True, True, True, False]),
    )
    out = acc.computed()
    assert out["physical_connected_fraction"] == pytest.approx(3 / 4)
    # As reported, the chain of tick 2 is connected; but its link 2-3 is 1.2 m long, beyond
    # min(l_2, l_3) = 1.0 m: on realised links only ticks 0 and 3 are connected.
    assert out["lmst_connected_fraction_reported"] == pytest.approx(3 / 4)
    assert out["lmst_connected_fraction"] == pytest.approx(2 / 4)
    assert out["lmst_connected_when_physical"] == pytest.approx(2 / 3)
    # Physical degrees: ticks 0,1: 1+2+2+1; tick 2: 1+2+1+0; tick 3 (live only): 1+2+1.
    assert out["mean_physical_degree"] == pytest.approx((6 + 6 + 4 + 4) / (4 + 4 + 4 + 3))
    # Logical out-degree |LN_i| of live robots: 3, 4, 3, 3 (robot 3 dead at tick 3); of
    # those realised: 3, 4, 2 (not 2 -> 3 at tick 2), 3.
    assert out["mean_logical_degree"] == pytest.approx((3 + 4 + 3 + 3) / 15)
    assert out["mean_logical_degree_realised"] == pytest.approx((3 + 4 + 2 + 3) / 15)
    assert out["max_logical_degree"] == 1


@settings(max_examples=40, deadline=None)
@given(n=st.integers(2, 15), seed=st.integers(0, 2**32 - 1))
def test_graph_metrics_match_networkx(n: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    comm = rng.uniform(1.0, 4.0, n)
    acc = _acc(n, comm_range=comm)
    phys_conn = lmst_conn = reported_conn = both = 0
    deg_sum = ldeg_sum = real_sum = alive_sum = 0
    max_deg = 0
    ticks, graph_ticks = 4, 0
    for k in range(ticks):
        pos = rng.uniform(0, 6, (n, 2))
        alive = rng.random(n) > 0.2
        logical = [
            set(map(int, rng.choice(n, size=rng.integers(0, 3), replace=False))) - {i}
            for i in range(n)
        ]
        _tick(acc, k, pos, logical=logical, alive=alive)
        live = [i for i in range(n) if alive[i]]
        g = nx.Graph()
        g.add_nodes_from(live)
        for i, j in itertools.combinations(live, 2):
            if math.dist(pos[i], pos[j]) <= min(comm[i], comm[j]):
                g.add_edge(i, j)
        h = nx.Graph()  # the links as reported
        h.add_nodes_from(live)
        h.add_edges_from((i, j) for i in live for j in logical[i] if alive[j])
        r = nx.Graph()  # the realised ones: both ends within range
        r.add_nodes_from(live)
        r.add_edges_from((i, j) for i, j in h.edges if g.has_edge(i, j))
        if not live:  # no graph: the tick counts for no fraction
            continue
        graph_ticks += 1
        pc = len(live) <= 1 or nx.is_connected(g)
        lc = len(live) <= 1 or nx.is_connected(r)
        phys_conn += pc
        lmst_conn += lc
        reported_conn += len(live) <= 1 or nx.is_connected(h)
        both += pc and lc
        deg_sum += sum(d for _, d in g.degree())
        ldeg_sum += sum(len(logical[i]) for i in live)
        real_sum += sum(g.has_edge(i, j) for i in live for j in logical[i])
        alive_sum += len(live)
        max_deg = max([max_deg] + [len(logical[i]) for i in live])
    out = acc.computed()

    def fraction(count: int) -> float | None:
        return count / graph_ticks if graph_ticks else None

    assert out["physical_connected_fraction"] == pytest.approx(fraction(phys_conn))
    assert out["lmst_connected_fraction"] == pytest.approx(fraction(lmst_conn))
    assert out["lmst_connected_fraction_reported"] == pytest.approx(fraction(reported_conn))
    if graph_ticks:
        assert out["lmst_connected_fraction"] <= out["physical_connected_fraction"]
    expect_when = both / phys_conn if phys_conn else None
    assert out["lmst_connected_when_physical"] == pytest.approx(expect_when)
    if alive_sum:
        assert out["mean_physical_degree"] == pytest.approx(deg_sum / alive_sum)
        assert out["mean_logical_degree"] == pytest.approx(ldeg_sum / alive_sum)
        assert out["mean_logical_degree_realised"] == pytest.approx(real_sum / alive_sum)
    assert out["max_logical_degree"] == max_deg


@settings(max_examples=30, deadline=None)
@given(n=st.integers(1, 20), m=st.integers(0, 3), seed=st.integers(0, 2**32 - 1))
def test_shared_tree_gives_the_same_metrics(n: int, m: int, seed: int) -> None:
    """The world hands on_tick its own cKDTree over the positions; nothing may change."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(seed)
    kw = {
        "radii": rng.uniform(0.1, 0.6, n),
        "sense_range": rng.uniform(1.0, 3.0, n),
        "a_max": rng.uniform(0.05, 1.0, n),
        "obstacle_radius": rng.uniform(0.1, 0.5, m),
    }
    own, shared = _acc(n, m, **kw), _acc(n, m, **kw)
    for k in range(6):
        pos = rng.uniform(0, 4, (n, 2))  # crowded: contacts and unsafe views
        vel = rng.uniform(-1.4, 1.4, (n, 2))
        u = rng.normal(size=(n, 2))
        opos, ovel = rng.uniform(0, 4, (m, 2)), rng.uniform(-0.5, 0.5, (m, 2))
        alive = rng.random(n) > 0.2
        logical = [set(map(int, rng.choice(n, size=min(n, 2), replace=False))) for _ in range(n)]
        args = (k, 0.1 * k, pos, vel, u, logical, opos, ovel, alive)
        own.on_tick(*args)
        shared.on_tick(*args, tree=cKDTree(pos))
    assert json.dumps(own.computed()) == json.dumps(shared.computed())
    with pytest.raises(ValueError, match="tree"):
        shared.on_tick(6, 0.6, pos, vel, u, logical, opos, ovel, alive, tree=cKDTree(pos[:0]))


def test_speed_and_accel_maxima() -> None:
    acc = _acc(2)
    _tick(
        acc, 0, [[0, 0], [5, 0]], vel=[[1.0, 1.0], [0.0, 0.5]], u=np.array([[0.06, 0.08], [0, 0]])
    )
    _tick(acc, 1, [[0, 0], [5, 0]], vel=[[0.0, 0.0], [1.5, 0.0]])
    acc.finish(0.2, pos=np.array([[0, 0], [5, 0]]), vel=np.array([[0.0, 1.9], [0, 0]]))
    out = acc.computed()
    assert out["max_speed"] == pytest.approx(1.9)
    assert out["max_accel"] == pytest.approx(0.1)


def test_result_has_all_spec_keys_and_is_json() -> None:
    acc = _acc(2)
    _tick(acc, 0, [[0, 0], [1, 0]], vel=[[1.0, 0.0], [1.0, 0.2]], logical=[{1}, {0}])
    acc.finish(0.1)
    out = acc.result(EXTRA)
    # Every SPEC key the accumulator and its caller RunRecord.summary give (the others
    # are the world's and the launcher's: test_metric_table_matches_a_real_run).
    assert set(COMPUTED_KEYS) == set(acc.computed())
    assert {k for k in metric_table.SPEC_KEYS if k in COMPUTED_KEYS or k in EXTRA_KEYS} <= set(out)
    text = json.dumps(out, allow_nan=False)  # raises on NaN/inf or numpy scalars
    back = json.loads(text)
    assert back["qp_solve_ms_p99"] is None  # NaN became null
    assert back["wall_s"] == 0.5 and type(back["beacons_sent"]) is int
    assert back["lmst_connected_fraction"] == 1.0


def test_result_rejects_missing_or_clashing_extra() -> None:
    acc = _acc(2)
    _tick(acc, 0, [[0, 0], [1, 0]])
    for key in EXTRA_KEYS:
        partial = {k: v for k, v in EXTRA.items() if k != key}
        with pytest.raises(ValueError, match=key):
            acc.result(partial)
    with pytest.raises(ValueError, match="collisions"):
        acc.result({**EXTRA, "collisions": 0})


def test_empty_run_is_json_with_nulls() -> None:
    acc = _acc(3)
    acc.finish(0.0)
    out = acc.result(EXTRA)
    json.dumps(out, allow_nan=False)
    assert out["min_separation_m"] is None and out["physical_connected_fraction"] is None


def test_bad_inputs() -> None:
    acc = _acc(2)
    with pytest.raises(ValueError, match="pos"):
        _tick(acc, 0, [[0, 0], [1, 0], [2, 0]])
    with pytest.raises(ValueError, match="logical"):
        _tick(acc, 0, [[0, 0], [1, 0]], logical=[{5}, set()])
    with pytest.raises(ValueError, match="pos"):
        _tick(acc, 0, [[0, 0], [np.nan, 0]])
    with pytest.raises(ValueError, match="radii"):
        _acc(2, radii=np.array([0.1, -0.1]))
    _tick(acc, 1, [[0, 0], [1, 0]])
    with pytest.raises(ValueError, match="t"):
        _tick(acc, 0, [[0, 0], [1, 0]])  # time went backwards


# -- world.recorder: trajectory.npz and the event log, the run's other outputs ------------


def test_recorder_round_trip(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from world.recorder import Recorder, load_trajectory

    n, m, samples = 4, 2, 37  # more samples than the capacity hint: buffers must grow
    rng = np.random.default_rng(5)
    rec = Recorder(n, m, capacity_hint=4, radius=np.full(n, 0.1), comm_range=5.0)
    states, logicals = [], []
    for k in range(samples):
        pos, vel, u = rng.normal(size=(n, 2)), rng.normal(size=(n, 2)), rng.normal(size=(n, 2))
        opos = rng.normal(size=(m, 2))
        alive = rng.random(n) > 0.25
        logical = [
            set(map(int, rng.choice(n, size=rng.integers(0, 3), replace=False))) - {i}
            for i in range(n)
        ]
        rec.record(2 * k, 0.05 * k, pos, vel, u, logical, opos, alive, k, k // 2, k - k // 2)
        states.append((pos, vel, u, opos, alive))
        logicals.append(logical)
    with pytest.raises(ValueError, match="sense_range"):
        rec.save(tmp_path / "x.npz")
    path = rec.save(
        tmp_path / "trajectory.npz", sense_range=np.full(n, 3.0), obstacle_radius=[0.5, 0.7]
    )
    traj = load_trajectory(path)
    assert traj.pos.shape == (samples, n, 2) and traj.obstacle_pos.shape == (samples, m, 2)
    assert traj.alive.dtype == np.bool_ and traj.logical_edges.dtype == np.int32
    assert traj.beacons_in_range.dtype == np.int64
    np.testing.assert_array_equal(traj.t, 0.05 * np.arange(samples))
    np.testing.assert_array_equal(traj.k, 2 * np.arange(samples))
    for k, (pos, vel, u, opos, alive) in enumerate(states):
        np.testing.assert_array_equal(traj.pos[k], pos)
        np.testing.assert_array_equal(traj.vel[k], vel)
        np.testing.assert_array_equal(traj.u[k], u)
        np.testing.assert_array_equal(traj.obstacle_pos[k], opos)
        np.testing.assert_array_equal(traj.alive[k], alive)
        assert traj.logical_at(k) == logicals[k]
    assert traj.logical_at(-1) == logicals[-1]
    np.testing.assert_array_equal(traj.beacons_delivered, np.arange(samples) // 2)
    assert traj.comm_range.tolist() == [5.0] * n and traj.obstacle_radius.tolist() == [0.5, 0.7]
    assert sum(len(s) for lg in logicals for s in lg) == traj.logical_edges.shape[0]
    # A standard compressed .npz: every member deflated, and plain np.load reads it.
    import zipfile

    with zipfile.ZipFile(path) as zf:
        members = zf.infolist()
    assert sorted(m.filename for m in members) == sorted(f"{name}.npy" for name in _TRAJ_NAMES)
    assert {m.compress_type for m in members} == {zipfile.ZIP_DEFLATED}
    with np.load(path, allow_pickle=False) as z:
        np.testing.assert_array_equal(z["pos"], traj.pos)
        assert z["logical_edges"].dtype == np.int32


#: the arrays of trajectory.npz (world/recorder.py's docstring)
_TRAJ_NAMES = (
    "t", "k", "pos", "vel", "u", "alive", "logical_edges", "obstacle_pos", "radius",
    "comm_range", "sense_range", "obstacle_radius", "beacons_in_range",
    "beacons_delivered", "beacons_lost",
)  # fmt: skip


def test_event_log_lines_are_flushed_json(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from world.recorder import EventLog

    path = tmp_path / "events.jsonl"
    log = EventLog(path)
    log.log(1.5, "kill", robot=np.int64(3), groups={2, 1}, value=float("nan"))
    # Readable before close: nothing is lost if the process dies here.
    first = json.loads(path.read_text().splitlines()[0])
    assert first == {"t": 1.5, "kind": "kill", "robot": 3, "groups": [1, 2], "value": None}
    with log:
        log.log(2.0, "channel_change", channel={"loss": "bernoulli", "p": 0.3})
    lines = [json.loads(x) for x in path.read_text().splitlines()]
    assert [x["kind"] for x in lines] == ["kill", "channel_change"]
    with pytest.raises(ValueError, match="closed"):
        log.log(3.0, "late")


@pytest.mark.parametrize("discovery_s", [0.0, 0.25])
def test_logical_metrics_start_after_discovery(discovery_s: float) -> None:
    """Before the first beacons no agent has logical neighbours; with a discovery phase
    those ticks do not count against the logical graph."""
    acc = _acc(3, discovery_s=discovery_s)
    pos = [[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]]
    chain = [{1}, {0, 2}, {1}]
    for k in range(10):  # t = 0.0 .. 0.9 s; logical links from t = 0.3 s on
        _tick(acc, k, pos, logical=chain if k >= 3 else None)
    out = acc.computed()
    counted = [k for k in range(10) if 0.1 * k >= discovery_s]
    linked = [k for k in counted if k >= 3]
    assert out["lmst_connected_fraction"] == pytest.approx(len(linked) / len(counted))
    assert out["lmst_connected_fraction_reported"] == out["lmst_connected_fraction"]
    assert out["lmst_connected_when_physical"] == pytest.approx(len(linked) / len(counted))
    assert out["mean_logical_degree"] == pytest.approx(4 / 3 * len(linked) / len(counted))
    assert out["physical_connected_fraction"] == 1.0  # physical metrics count every tick


# -- safe starts: initial_unsafe_pairs, started_unsafe, collisions_from_safe_starts ----


def test_contacts_say_whether_their_pair_started_unsafe() -> None:
    """Pair (0, 1) starts 1 m apart closing at 1.6 m/s (outside X^S) and hits; pair (2, 3)
    starts 8 m apart closing at 0.2 m/s (inside X^S) and hits later; only the second is a
    contact from a safe start."""
    acc = _acc(4, sense_range=np.full(4, 10.0))
    pos = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 20.0], [8.0, 20.0]])
    vel = np.array([[0.8, 0.0], [-0.8, 0.0], [0.1, 0.0], [-0.1, 0.0]])
    for k in range(420):
        _tick(acc, k, pos + vel * 0.1 * k, vel=vel)
    acc.finish(42.0)
    out = acc.result(EXTRA)
    assert out["initial_unsafe_pairs"] == 1
    assert out["initial_unsafe_pair_list"] == [{"kind": "robot", "i": 0, "j": 1}]
    assert out["collisions"] == 2
    started = {(c["i"], c["j"]): c["started_unsafe"] for c in out["collision_pairs"]}
    assert started == {(0, 1): True, (2, 3): False}
    assert out["collisions_from_safe_starts"] == 1


def test_obstacle_pairs_start_unsafe_with_the_obstacles_own_velocity() -> None:
    """A robot at rest 2 m from an obstacle coming at it at 1 m/s is outside X^S."""
    acc = _acc(1, m=2, sense_range=np.full(1, 10.0), obstacle_ids=[7, 9])
    opos = [[2.6, 0.0], [-4.0, 0.0]]
    ovel = [[-1.0, 0.0], [0.0, 0.0]]
    _tick(acc, 0, [[0.0, 0.0]], opos=opos, ovel=ovel)
    acc.finish(0.1)
    out = acc.result(EXTRA)
    assert out["initial_unsafe_pair_list"] == [{"kind": "obstacle", "i": 0, "j": 7}]


def test_robots_sensing_shorter_than_eq_11_needs_are_counted() -> None:
    """Robots 0-1 at v_max 2 m/s need 8.0 m against each other, robot 2 at 0.5 m/s
    needs eq. 11 at 2.5 m/s (5.0 m); with l^s = 6 m only robot 2 is covered. An
    obstacle of radius 0.5 m coming at 1 m/s raises what every robot needs: 10.4 m
    for robots 0-1, 5.2 m for robot 2."""
    from agents.safety import head_on_safe_distance

    v_max = np.array([2.0, 2.0, 0.5])
    acc = _acc(3, v_max=v_max, sense_range=np.full(3, 6.0))
    _tick(acc, 0, [[0.0, 0.0], [50.0, 0.0], [0.0, 50.0]])
    out = acc.computed()
    assert out["sense_range_short_robots"] == 2
    assert out["sense_range_needed_m"] == pytest.approx(head_on_safe_distance(4.0, 0.1, 0.2))
    assert float(head_on_safe_distance(2.5, 0.1, 0.2)) < 6.0
    acc = _acc(3, m=1, v_max=v_max, sense_range=np.full(3, 8.5))
    _tick(acc, 0, [[0.0, 0.0], [50.0, 0.0], [0.0, 50.0]], opos=[[90.0, 90.0]], ovel=[[0.0, 1.0]])
    out = acc.computed()
    assert out["sense_range_short_robots"] == 2
    assert out["sense_range_needed_m"] == pytest.approx(head_on_safe_distance(3.0, 0.1, 0.6))
    lone = _acc(1)
    _tick(lone, 0, [[0.0, 0.0]])
    assert lone.computed()["sense_range_needed_m"] is None
    assert lone.computed()["sense_range_short_robots"] == 0


def test_initial_unsafe_matches_the_pure_function_and_is_bounded() -> None:
    from world.initial import unsafe_pairs
    from world.metrics import MAX_INITIAL_UNSAFE_RECORDS

    rng = np.random.default_rng(3)
    n = 300
    pos = rng.uniform(0, 8, (n, 2))
    vel = rng.uniform(-1, 1, (n, 2))
    acc = _acc(n, sense_range=np.full(n, 10.0))
    _tick(acc, 0, pos, vel=vel)
    out = acc.computed()
    expect = unsafe_pairs(pos, vel, 0.1, 0.1, v_max=np.full(n, 2.0))
    assert out["initial_unsafe_pairs"] == len(expect) > MAX_INITIAL_UNSAFE_RECORDS
    listed = [(p["kind"], p["i"], p["j"]) for p in out["initial_unsafe_pair_list"]]
    assert listed == expect[:MAX_INITIAL_UNSAFE_RECORDS]


# -- realised links: an LN_i entry out of range is no link ----------------------------


def test_a_reported_link_out_of_range_is_not_realised() -> None:
    """Robots 0 and 1 keep each other in LN_i while they drift apart (the agents still
    hold the last beacon): as reported the LMST stays connected, realised it is not."""
    acc = _acc(2, comm_range=np.array([5.0, 4.0]))
    for k, x in enumerate([3.0, 3.9, 4.0, 4.1, 4.5]):  # beyond min(l_0, l_1) = 4 m at k >= 3
        _tick(acc, k, [[0.0, 0.0], [x, 0.0]], logical=[{1}, {0}])
    out = acc.computed()
    assert out["lmst_connected_fraction_reported"] == 1.0
    assert out["lmst_connected_fraction"] == pytest.approx(3 / 5)
    assert out["physical_connected_fraction"] == pytest.approx(3 / 5)
    assert out["lmst_connected_when_physical"] == 1.0
    assert out["mean_logical_degree"] == 1.0
    assert out["mean_logical_degree_realised"] == pytest.approx(3 / 5)


# -- the metric table: one declaration per key ----------------------------------------


def test_metric_table_flags_are_consistent() -> None:
    names = [m.name for m in metric_table.METRICS]
    assert len(names) == len(set(names))
    spec = set(metric_table.SPEC_KEYS)
    # SPEC §8 as amended by the faults, trust and metrics issues.
    assert {
        "complete",
        "incomplete_reason",
        "agents_failed",
        "agent_failures",
        "agent_restarts",
        "transport_outages",
        "transport_outage_s",
        "beacons_lost_in_transport",
        "initial_unsafe_pairs",
        "collisions_from_safe_starts",
        "sensed_truncated",
        "controller_steps",
        "qp_solves",
        "lmst_connected_fraction",
        "lmst_connected_fraction_reported",
        "bad_messages_by_reason",
    } <= spec
    for m in metric_table.METRICS:
        assert m.description.strip() and m.label.strip(), m.name
        if m.summary or m.study:
            assert m.kind in (int, float), m.name  # a scalar with a format
            assert m.fmt is not None and m.format(1 if m.kind is int else 0.5) != "", m.name
        if m.plot:
            assert m.study, m.name
    assert set(metric_table.STUDY_PLOTS) <= set(metric_table.STUDY_COLUMNS)
    assert "notional" in metric_table.metric("transmit_power_ratio").title
    assert metric_table.metric("convergence_time_s").format(None) == "not converged"
    assert metric_table.metric("qp_solve_ms_p50").title == "clarabel solve p50 (ms)"
    wall = set(metric_table.WALL_CLOCK_KEYS)
    assert {"wall_s", "qp_solve_ms_p50", "controller_step_ms_p99", "wall_total_s"} <= wall
    assert not wall & set(COMPUTED_KEYS)  # geometry and graphs are fixed by the seed


def test_a_missing_value_reads_as_what_it_is() -> None:
    """Null is the metric's own word; a key the run lacks is "not recorded" in a run
    that did not complete (not "not converged" for a run with no tick, not "—" for the
    keys a salvage cannot replay) and for a key every complete run has; a key of the
    distributed backend that an in-process run lacks reads as its null."""
    conv, lost = metric_table.metric("convergence_time_s"), metric_table.metric("bad_messages")
    complete = {"complete": True, "convergence_time_s": None, "bad_messages": 3}
    assert conv.text(complete) == "not converged" and lost.text(complete) == "3"
    assert conv.text({**complete, "convergence_time_s": 4.25}) == "4.2"
    assert lost.text({**complete, "bad_messages": None}) == metric_table.NOT_RECORDED
    nothing = {"complete": False, "incomplete_reason": "agent-3 died", "ticks": 0}
    for m in metric_table.SUMMARY_ROWS:
        assert m.text(nothing) == metric_table.NOT_RECORDED, m.name
        always = m.presence is metric_table.Presence.ALWAYS  # else an inproc run lacks it
        assert m.text({"complete": True}) == (metric_table.NOT_RECORDED if always else m.none_text)
    assert metric_table.metric("ticks").text(nothing) == "0"
    assert metric_table.metric("min_separation_m").text({"min_separation_m": None}) == "no pair"
    sim = {"complete": True, "beacon_latency_ms_p50": None}  # the zenoh backend's sim clock
    latency = metric_table.metric("beacon_latency_ms_p50")
    assert latency.text(sim) == latency.text({"complete": True}) == "not measured"  # inproc
    one_tick = {"complete": True, "ticks": 1, "lmst_connected_fraction": None}
    assert metric_table.metric("lmst_connected_fraction").text(one_tick) == (
        "no live tick after discovery"
    )
    table = metric_table.markdown_table()
    assert "Null reads “not converged” in the summary." in table


def test_docs_metrics_table_is_generated_from_the_table() -> None:
    from pathlib import Path

    docs = (Path(__file__).resolve().parents[1] / "docs" / "metrics.md").read_text()
    begin, end = "<!-- metric-table: begin -->\n", "<!-- metric-table: end -->"
    assert docs.count(begin) == 1 and docs.count(end) == 1
    table = docs.split(begin, 1)[1].split(end, 1)[0]
    assert table == metric_table.markdown_table(), (
        "docs/metrics.md is stale: paste world.metric_table.markdown_table() "
        "between the metric-table markers"
    )
    for m in metric_table.METRICS:
        assert f"| `{m.name}` |" in table


@pytest.fixture(scope="module")
def inproc_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, str]:
    """A small in-process `swarm run` (5 robots, 3 s): its metrics.json and summary."""
    import contextlib
    import dataclasses
    import io

    from deploy.config import config_from_dict, resolve
    from deploy.rundir import run_swarm, summary_table

    out = tmp_path_factory.mktemp("inproc")
    doc = {
        "name": "small",
        "world": {
            "robots": 5,
            "area": [5.0, 5.0],
            "seed": 1,
            "duration": 3.0,
            "beacon_period": 0.5,
            "control_period": 0.1,
            "v_init": [0.2, 0.6],
        },
    }
    cfg = dataclasses.replace(resolve(config_from_dict(doc)), backend="inproc")
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        assert run_swarm(cfg, out, figures=False, quiet=True) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    return metrics, summary_table(metrics)


def test_metric_table_matches_a_real_run(inproc_run: tuple[dict, str]) -> None:
    """Every key of a real metrics.json is declared, with its JSON type; every key
    declared as always present is there."""
    metrics, _ = inproc_run
    assert set(metrics) == set(metric_table.ALWAYS_KEYS)
    for name, value in metrics.items():
        m = metric_table.metric(name)
        if value is None:
            assert m.nullable, name
        else:
            assert type(value) is m.kind, (name, value)
    assert metrics["controller_steps"] == 5 * 30  # the safe controller, every robot-step
    assert metrics["qp_nominal"] + metrics["qp_solves"] == metrics["controller_steps"]


def test_tick_keys_are_what_the_run_record_computes(inproc_run: tuple[dict, str]) -> None:
    """RunRecord.summary (what `swarm report` rebuilds) gives exactly the keys declared
    as computed from the ticks, plus the CORE keys its callers hand it."""
    from deploy.config import config_from_dict, resolve
    from deploy.inproc import run_inproc

    core = run_inproc(
        resolve(config_from_dict({"world": {"robots": 3, "duration": 1.0, "area": [4, 4]}}))
    )
    got = set(core.record.summary({"wall_s": 0.0, "bad_messages": 0}))
    core_keys = {m.name for m in metric_table.METRICS if m.origin is Origin.CORE}
    assert got - core_keys == set(metric_table.TICK_KEYS)
    assert set(core.record.stats.result()) == {
        m.name for m in metric_table.METRICS if m.origin is Origin.COUNTERS
    }


def test_summary_rows_come_from_the_table(inproc_run: tuple[dict, str]) -> None:
    metrics, text = inproc_run
    lines = text.splitlines()
    assert lines[0].split()[0] == "run" and lines[0].split()[-1] == "complete"
    rows = metric_table.SUMMARY_ROWS
    assert len(lines) == 1 + len(rows)
    for line, m in zip(lines[1:], rows, strict=True):
        label = line[2:].rstrip()
        assert label.startswith(("  " if m.indent else "") + m.title), (line, m.name)
        assert line.endswith(m.format(metrics.get(m.name))), (line, m.name)
    assert "transmit power, LMST / max (notional)" in text
    assert lines[1 + [m.name for m in rows].index("collisions_from_safe_starts")]


# -- the controller figures: steps, actual clarabel solves, their timings ----------------


def _command(i: int, status: str, solve_ms: float, slack: bool = False):  # type: ignore[no-untyped-def]
    from protocol.messages import Command

    return Command(id=i, k=0, u=(0.0, 0.0), solve_ms=solve_ms, slack_active=slack, status=status)


def test_command_stats_split_steps_from_solves() -> None:
    from world.core import _command_stats

    commands = [
        _command(0, "nominal", 0.05),
        _command(1, "solved", 2.0, slack=True),
        _command(2, "nominal", 0.04),
        _command(3, "failsafe:MaxIterations", 9.0),
        _command(4, "almost_solved", 3.0),
        _command(5, "consensus", 0.0),  # a baseline: no program, no step
    ]
    c = _command_stats(commands)
    assert c.applied == 6 and c.nominal == 2 and c.fail_safe == 1 and c.slack_active == 1
    assert c.solve_ms == (0.05, 2.0, 0.04, 9.0, 3.0)
    assert c.solver_called == (False, True, False, True, True)
    assert c.solves_ms() == (2.0, 9.0, 3.0)


def test_run_stats_time_solves_and_steps_apart() -> None:
    from world.tick import CommandStats, RunStats, TickRecord

    stats = RunStats()
    zeros = np.zeros((2, 2))
    for solve_ms, called in [((0.1, 0.2), (False, False)), ((5.0, 0.3), (True, False))]:
        commands = CommandStats(applied=2, solve_ms=solve_ms, solver_called=called, nominal=3)
        rec = TickRecord(0, 0.0, zeros, zeros, zeros, [set(), set()], zeros[:0], zeros[:0],
                         np.ones(2, bool), commands=commands)  # fmt: skip
        stats.add(rec)
    out = stats.result()
    assert out["controller_steps"] == 4 and out["qp_solves"] == 1
    assert out["qp_solve_ms_p50"] == out["qp_solve_ms_p99"] == 5.0  # the one actual solve
    assert out["controller_step_ms_p50"] == pytest.approx(np.percentile([0.1, 0.2, 5.0, 0.3], 50))
    assert out["controller_step_ms_p99"] == pytest.approx(np.percentile([0.1, 0.2, 5.0, 0.3], 99))
    empty = RunStats().result()
    assert empty["qp_solves"] == empty["controller_steps"] == 0
    assert empty["qp_solve_ms_p50"] is None and empty["controller_step_ms_p99"] is None


def test_command_stats_plain_form_round_trips() -> None:
    from world.tick import CommandStats, TickRecord, tick_from_plain, tick_to_plain

    zeros = np.zeros((1, 2))
    commands = CommandStats(applied=1, solve_ms=(0.1 + 0.2,), solver_called=(True,), nominal=0)
    rec = TickRecord(3, 0.3, zeros, zeros, zeros, [set()], zeros[:0], zeros[:0], np.ones(1, bool),
                     commands=commands)  # fmt: skip
    doc = json.loads(json.dumps(tick_to_plain(rec)))
    assert doc["commands"]["solver_called"] == [True]
    assert tick_from_plain(doc, 1, 0).commands == commands  # tuples again, floats exact
    # A recording made before solver_called existed: the field takes its default.
    del doc["commands"]["solver_called"]
    old = tick_from_plain(doc, 1, 0).commands
    assert old.solver_called == () and old.solves_ms() == ()
    with pytest.raises(ValueError, match="solver_called"):
        CommandStats(solve_ms=(1.0, 2.0), solver_called=(True,))


def _plain_tick() -> dict:
    from world.tick import TickRecord, tick_to_plain

    zeros = np.zeros((2, 2))
    rec = TickRecord(3, 0.3, zeros, zeros, zeros, [{1}, {0}], zeros[:0], zeros[:0],
                     np.ones(2, bool), beacons_sent=2, power_ratio=0.5)  # fmt: skip
    return json.loads(json.dumps(tick_to_plain(rec)))


def _nan_pos(d: dict) -> None:
    import base64

    pos = np.zeros(4)
    pos[1] = np.nan
    d["pos"] = base64.b64encode(pos.astype("<f8").tobytes()).decode()


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        (_nan_pos, "pos: a value is NaN or infinite"),
        (lambda d: d.update(beacons_lost=-1000), "beacons_lost: expected a count"),
        (lambda d: d.update(beacons_sent=2.5), "beacons_sent: expected a count"),
        (lambda d: d.update(deadline_misses=True), "deadline_misses: expected a count"),
        (lambda d: d.update(logical=[[99], [0]]), "logical: robot 0's neighbours"),
        (lambda d: d.update(logical=[[0], [0]]), "logical: robot 0's neighbours"),
        (lambda d: d.update(alive=[1, 1]), "alive: expected 2 booleans"),
        (lambda d: d.update(t=-0.5), "t: expected a finite number >= 0"),
        (lambda d: d.update(power_ratio="x"), "power_ratio: expected a finite number"),
        (lambda d: d["commands"].update(applied=-1), "commands.applied: expected a count"),
    ],
)
def test_a_recorded_tick_that_no_world_writes_is_refused(damage, message: str) -> None:  # type: ignore[no-untyped-def]
    """swarm report reads a recording up to a tick that is not what a world records (a
    ValueError there is damage): a NaN position gave a traceback at the end, negative
    or fractional counts gave a loss rate of -0.02 and 5982.5 beacons."""
    from world.tick import tick_from_plain

    assert tick_from_plain(_plain_tick(), 2, 0).beacons_sent == 2  # the untouched one
    doc = _plain_tick()
    damage(doc)
    with pytest.raises(ValueError, match=re.escape(message)):
        tick_from_plain(doc, 2, 0)


def test_misfit_names_a_value_no_run_writes() -> None:
    from world.metric_table import misfit

    good = {"collisions": 0, "bad_messages": None, "min_separation_m": 0.3, "complete": True}
    assert misfit(good) is None and misfit({"not_a_metric": -1}) is None
    assert "bad_messages: -3 where a run writes a count" in str(misfit({"bad_messages": -3}))
    assert misfit({"collisions": True}) and misfit({"min_separation_m": float("nan")})
    assert misfit({"complete": "no"}) and misfit({"collisions": None})  # not nullable


@pytest.mark.parametrize("seed", range(4))
def test_union_find_and_scipy_count_the_same_components(
    seed: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    """analysis.components / is_connected (which the recording uses too): the union-find
    and the scipy search (component_labels) agree with networkx."""
    import world.analysis as analysis
    import world.recording as recording

    rng = np.random.default_rng(seed)
    n = 60
    links = rng.integers(0, n, size=(int(rng.integers(40, 120)), 2)).astype(np.int64)
    if seed % 2:  # and a path through every robot: connected
        links = np.concatenate([links, np.stack([np.arange(n - 1), np.arange(1, n)], axis=1)])
    alive = rng.random(n) < 0.9 if seed < 2 else np.ones(n, dtype=bool)
    graph = nx.Graph()
    graph.add_nodes_from(np.flatnonzero(alive).tolist())
    graph.add_edges_from((a, b) for a, b in links.tolist() if alive[a] and alive[b] and a != b)
    expected = nx.number_connected_components(graph)
    counts = []
    for limit in (10**9, 0):  # union-find always, scipy always
        monkeypatch.setattr(analysis, "_UNION_FIND_MAX_EDGES", limit)
        counts.append(analysis.components(n, alive, links))
        assert analysis.is_connected(n, alive, links) == (expected == 1)
    assert recording.is_connected is analysis.is_connected  # one definition for both
    assert counts == [expected, expected]
    assert seed != 3 or expected == 1
