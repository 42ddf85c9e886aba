"""Random placement inside the safety region (deploy/placement.py) and world/initial.py."""

from __future__ import annotations

import dataclasses
import itertools
import logging
import math
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agents.safety import head_on_safe_distance, in_safety_region, pair_geometry
from deploy.config import (
    ConfigError,
    ObstacleSpec,
    load_scenario,
    resolve,
    with_overrides,
)
from deploy.placement import (
    most_that_fit,
    place_robots,
    unsafe_starts,
    warn_short_sensing,
    warn_unsafe_starts,
)
from world.initial import sensing_needed, unsafe_pairs

PAPER = load_scenario(None)


def _place(n: int, area: tuple[float, float], seed: int = 0, **kw):  # type: ignore[no-untyped-def]
    w = PAPER.world
    args = {
        "seed": seed,
        "radius": w.radius,
        "v_max": w.v_max,
        "a_max": w.a_max,
        "v_init": w.v_init,
        "min_spacing": w.min_spacing,
        **kw,
    }
    return place_robots(n, area, **args)


def _brute_unsafe(pos, vel, s, a, vmax, opos=(), ovel=(), orad=()):  # type: ignore[no-untyped-def]
    """Every pair, every view, one at a time: the reference for unsafe_pairs."""
    out = []
    for i, j in itertools.combinations(range(len(pos)), 2):
        views = []
        for x, y in ((i, j), (j, i)):
            d, rr, th, _ = pair_geometry(pos[x], vel[x], pos[y], vel[y])
            views.append(in_safety_region(d, rr, th, s[x] + s[y], a[x], vmax[x] + vmax[y]))
        if not all(views):
            out.append(("robot", i, j))
    for i in range(len(pos)):
        for o in range(len(opos)):
            d, rr, th, _ = pair_geometry(pos[i], vel[i], opos[o], ovel[o])
            speed = math.hypot(*ovel[o])
            if not in_safety_region(d, rr, th, s[i] + orad[o], a[i], vmax[i] + speed):
                out.append(("obstacle", i, o))
    return out


# -- world/initial.py ------------------------------------------------------------------


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(1, 25),
    m=st.integers(0, 3),
    side=st.sampled_from([2.0, 6.0, 30.0]),
)
def test_unsafe_pairs_matches_brute_force(seed: int, n: int, m: int, side: float) -> None:
    rng = np.random.default_rng(seed)
    pos = rng.uniform(0, side, (n, 2))
    vel = rng.uniform(-1.4, 1.4, (n, 2))
    s = rng.uniform(0.05, 0.3, n)
    a = rng.uniform(0.05, 1.0, n)
    vmax = np.full(n, 2.0)
    opos = rng.uniform(0, side, (m, 2))
    ovel = rng.uniform(-1, 1, (m, 2)) * (rng.random((m, 1)) < 0.5)
    orad = rng.uniform(0.1, 1.0, m)
    got = unsafe_pairs(pos, vel, s, a, opos, ovel, orad, v_max=vmax)
    assert got == _brute_unsafe(pos, vel, s, a, vmax, opos, ovel, orad)


def test_unsafe_pairs_examples() -> None:
    # Head-on 1 m apart closing at 1.6 m/s (outside), side by side at rest (inside),
    # overlapping (outside whatever the speeds).
    pos = [[0.0, 0.0], [1.0, 0.0], [0.0, 5.0], [0.5, 5.0], [0.0, 10.0], [0.1, 10.0]]
    vel = [[0.8, 0.0], [-0.8, 0.0], [0, 0], [0, 0], [0, 0], [0, 0]]
    assert unsafe_pairs(pos, vel, 0.1, 0.1) == [("robot", 0, 1), ("robot", 4, 5)]
    # A static obstacle 1.5 m ahead of a robot at 1 m/s; none at all.
    assert unsafe_pairs([[0, 0]], [[1.0, 0]], 0.1, 0.1, [[1.5, 0]], [[0, 0]], [0.5]) == [
        ("obstacle", 0, 0)
    ]
    assert unsafe_pairs(np.zeros((0, 2)), np.zeros((0, 2)), 0.1, 0.1) == []


# -- placement ---------------------------------------------------------------------------


@pytest.mark.parametrize("n", [30, 300, 1000])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_random_starts_are_inside_the_safety_region(n: int, seed: int) -> None:
    """At the paper's density (20 m × √(N/30) a side) every pair starts inside X^S."""
    cfg = resolve(with_overrides(PAPER, robots=n, seed=seed))
    assert cfg.world.area == pytest.approx((20.0 * math.sqrt(n / 30),) * 2)
    assert unsafe_starts(cfg) == []
    pos = np.array([r.pos for r in cfg.robots])
    vel = np.array([r.vel for r in cfg.robots])
    assert (pos >= 0).all() and (pos <= cfg.world.area[0]).all()
    assert np.hypot(*vel.T).max() <= cfg.world.v_max
    from scipy.spatial import cKDTree

    d, _ = cKDTree(pos).query(pos, k=2)
    assert d[:, 1].min() >= cfg.world.min_spacing


def test_placement_is_reproducible_and_depends_on_the_seed() -> None:
    a, b, c = _place(100, (36.5, 36.5)), _place(100, (36.5, 36.5)), _place(100, (36.5, 36.5), 1)
    assert np.array_equal(a.pos, b.pos) and np.array_equal(a.vel, b.vel)
    assert not np.array_equal(a.pos, c.pos)


@pytest.mark.parametrize("batch", [1, 7, 333])
def test_batches_give_the_sequential_result(batch: int) -> None:
    """The batch size is an implementation detail: the result is sequential rejection's,
    also when the area is crowded and many candidates conflict inside a batch."""
    for n, side in ((60, 20.0), (300, 15.0)):
        ref = _place(n, (side, side))
        got = _place(n, (side, side), batch=batch)
        assert np.array_equal(ref.pos, got.pos) and np.array_equal(ref.vel, got.vel)


def test_eq1_is_kept() -> None:
    """v_x, v_y ~ U[1, 2] reach 2.83 m/s; the placed velocities are scaled onto v_max."""
    vel = _place(300, (63.3, 63.3)).vel
    speed = np.hypot(*vel.T)
    assert speed.max() <= 2.0
    assert np.isclose(speed, 2.0).sum() > 100
    assert vel.min() >= 2.0 / math.sqrt(8) - 1e-12  # direction kept: both components >= 1/√2


def test_no_robot_starts_in_an_obstacles_safety_region() -> None:
    """Obstacles across the area, one moving fast: robots avoid their safety regions."""
    obstacles = (
        ObstacleSpec(id=0, pos=(10.0, 10.0), vel=(0.0, 0.0), radius=2.0),
        ObstacleSpec(id=1, pos=(5.0, 15.0), vel=(-1.5, -1.5), radius=1.0),
        ObstacleSpec(id=2, pos=(15.0, 3.0), vel=(0.0, 1.0), radius=0.5),
    )
    base = with_overrides(PAPER, robots=60, area=(20.0, 20.0))
    cfg = resolve(dataclasses.replace(base, obstacles=obstacles))
    assert unsafe_starts(cfg) == []
    pos = np.array([r.pos for r in cfg.robots])
    for o in obstacles:
        gap = np.hypot(*(pos - o.pos).T) - o.radius - cfg.world.radius
        assert gap.min() >= cfg.world.min_spacing - 2 * cfg.world.radius
    # Without the obstacles the same seed would have put robots into them.
    free = resolve(base)
    free_pos = np.array([r.pos for r in free.robots])
    assert (np.hypot(*(free_pos - obstacles[0].pos).T) < 2.1).any()


def test_too_small_an_area_is_a_clear_error() -> None:
    # 1500 would fit (at most 1928 points 0.5 m apart, most_that_fit), but random
    # rejection does not find room for them.
    with pytest.raises(ConfigError) as err:
        _place(1500, (20.0, 20.0))
    msg = str(err.value)
    assert "world.area" in msg and "of 1500 robots" in msg and "safety region" in msg
    placed = int(msg.split("placed only ")[1].split(" ")[0])
    assert 500 < placed < 1500
    suggested = msg.split("--area ")[1].split(",")
    assert float(suggested[0]) > 20.0 * math.sqrt(1500 / placed)


def test_a_swarm_that_cannot_fit_is_refused_at_once() -> None:
    """More robots than points min_spacing apart can fit (Oler's bound): refused before
    any candidate is drawn, with an area that does fit. 5000 robots in 1 m × 1 m took
    65 s to fail."""
    assert most_that_fit(20.0, 20.0, 0.5) == 1928
    with pytest.raises(ConfigError) as err:
        _place(5000, (1.0, 1.0))
    msg = str(err.value)
    assert "cannot hold 5000 robots: centres at least 0.5 m apart fit at most 9" in msg, msg
    w, h = (float(v) for v in msg.split("--area ")[1].split(",")[:2])
    assert most_that_fit(w, h, 0.5) >= 5000


@settings(max_examples=40, deadline=None)
@given(
    st.floats(0.5, 30.0),
    st.floats(0.5, 30.0),
    st.floats(0.3, 3.0),
    st.booleans(),
    st.integers(0, 9),
)
def test_most_that_fit_bounds_dense_packings(
    w: float, h: float, d: float, hexagonal: bool, seed: int
) -> None:
    """Neither a hexagonal lattice (the densest packing) at any offset nor greedy
    random points at least d apart ever exceed the bound."""
    rng = np.random.default_rng(seed)
    if hexagonal:
        x0, y0 = rng.uniform(0.0, d, 2)
        rows = np.arange(y0, h + 1e-12, d * math.sqrt(3) / 2)
        pts = [
            (x, y)
            for r, y in enumerate(rows)
            for x in np.arange((x0 + (d / 2 if r % 2 else 0.0)) % d, w + 1e-12, d)
        ]
        n = len(pts)
    else:
        kept = np.empty((0, 2))
        for p in rng.uniform((0.0, 0.0), (w, h), (1500, 2)):
            if (np.hypot(*(kept - p).T) >= d).all():
                kept = np.vstack([kept, p])
        n = len(kept)
    assert n <= most_that_fit(w, h, d)


def test_placement_is_fast_at_scale() -> None:
    """1000 robots at the paper's density well under a few seconds; 3000 in 200 m work."""
    t0 = time.perf_counter()
    a = _place(1000, (115.47, 115.47))
    t1 = time.perf_counter()
    b = _place(3000, (200.0, 200.0))
    t2 = time.perf_counter()
    assert a.pos.shape == (1000, 2) and b.pos.shape == (3000, 2)
    assert t1 - t0 < 2.0 and t2 - t1 < 5.0
    w = PAPER.world
    assert unsafe_pairs(b.pos, b.vel, w.radius, w.a_max, v_max=np.full(3000, w.v_max)) == []


UNSAFE = """
name = "unsafe"
[[robots]]
pos = [0.0, 0.0]
vel = [0.8, 0.0]
[[robots]]
pos = [1.0, 0.0]
vel = [-0.8, 0.0]
[[robots]]
pos = [0.0, 9.0]
vel = [0.0, 0.0]
[[obstacles]]
pos = [0.0, 10.0]
vel = [0.0, -1.0]
radius = 0.5
"""


def test_an_explicit_unsafe_start_runs_with_a_warning(
    tmp_path, caplog: pytest.LogCaptureFixture
) -> None:  # type: ignore[no-untyped-def]
    sc = tmp_path / "unsafe.toml"
    sc.write_text(UNSAFE)
    with caplog.at_level(logging.WARNING, logger="deploy.placement"):
        cfg = resolve(load_scenario(sc))
    assert len(cfg.robots) == 3
    assert warn_unsafe_starts(cfg) == [("robot", 0, 1), ("obstacle", 2, 0)]
    text = caplog.text
    assert "2 pair(s)" in text and "robot 0–robot 1" in text and "robot 2–obstacle 0" in text


# -- the sensing range eq. 11 asks for (SPEC §8) ------------------------------------------


def _needed_by_brute_force(v_max, radius, a_max, ovel=(), orad=()):  # type: ignore[no-untyped-def]
    n = len(v_max)
    out = []
    for i in range(n):
        needs = [
            float(
                head_on_safe_distance(
                    v_max[i] + v_max[j], min(a_max[i], a_max[j]), radius[i] + radius[j]
                )
            )
            for j in range(n)
            if j != i
        ]
        needs += [
            float(head_on_safe_distance(v_max[i] + math.hypot(*vo), a_max[i], radius[i] + so))
            for vo, so in zip(ovel, orad, strict=True)
        ]
        out.append(max(needs, default=0.0))
    return out


def test_the_sensing_needed_is_eq_11_against_each_robots_worst_partner() -> None:
    """Robot 2 is the fastest (3 m/s): its worst partner is robot 1 (2 m/s, the widest,
    the smallest a_max), not a mix of the extremes of different robots."""
    v_max, radius, a_max = [1.0, 2.0, 3.0], [0.1, 0.3, 0.2], [0.2, 0.1, 0.4]
    got = sensing_needed(v_max, radius, a_max)
    assert got[2] == pytest.approx(float(head_on_safe_distance(5.0, 0.1, 0.5)), rel=1e-12)
    assert got == pytest.approx(_needed_by_brute_force(v_max, radius, a_max), rel=1e-12)
    # A lone robot needs nothing; an obstacle coming at 1 m/s does, with the robot's a_max;
    # a static wide obstacle and a fast narrow one are two partners, not one fast wide one.
    assert sensing_needed([2.0], [0.1], [0.1]).tolist() == [0.0]
    lone = sensing_needed([2.0], [0.1], [0.1], [[0.0, -1.0]], [0.5])
    assert lone == pytest.approx([float(head_on_safe_distance(3.0, 0.1, 0.6))])
    two = sensing_needed([2.0], [0.1], [0.1], [[0.0, 0.0], [-0.4, 0.0]], [0.8, 0.5])
    assert two == pytest.approx([float(head_on_safe_distance(2.0, 0.1, 0.9))])
    # Robots of one kind are each other's partners (two identical robots: not left out).
    pair = sensing_needed([2.0, 2.0], [0.1, 0.1], [0.1, 0.1])
    assert pair == pytest.approx([float(head_on_safe_distance(4.0, 0.1, 0.2))] * 2)


def test_the_sensing_needed_matches_brute_force_on_mixed_swarms() -> None:
    rng = np.random.default_rng(7)
    for n, kinds in ((2, 2), (7, 3), (40, 40), (300, 4)):
        pick = rng.integers(kinds, size=n)
        table = rng.uniform([0.5, 0.05, 0.05], [3.0, 0.4, 0.5], size=(kinds, 3))[pick]
        ovel, orad = rng.uniform(-1, 1, (3, 2)), rng.uniform(0.1, 1.0, 3)
        got = sensing_needed(table[:, 0], table[:, 1], table[:, 2], ovel, orad)
        want = _needed_by_brute_force(*table.T.tolist(), ovel.tolist(), orad.tolist())
        assert got == pytest.approx(want, rel=1e-12)


def test_a_short_sensing_range_runs_with_a_warning(caplog: pytest.LogCaptureFixture) -> None:
    """The paper's limits need l^s >= 8.0 m (head-on at 2 v_max = 4 m/s): 10 m passes,
    6 m is named for every robot."""
    base = with_overrides(PAPER, robots=5, seed=1)
    with caplog.at_level(logging.WARNING, logger="deploy.placement"):
        assert warn_short_sensing(resolve(base)) == []
        assert "sense less far" not in caplog.text
        short = warn_short_sensing(resolve(with_overrides(base, sense_range=6.0)))
    assert [i for i, _have, _need in short] == [0, 1, 2, 3, 4]
    assert all(have == 6.0 and need == pytest.approx(8.0025, abs=1e-4) for _i, have, need in short)
    assert "5 robot(s) sense less far" in caplog.text and "0 (6 < 8.00 m)" in caplog.text
