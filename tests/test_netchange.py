"""Tests of agents.netchange (paper eq. 15): lens area, p_e, n̂^e, n̂^l, Δn."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import IntegrationWarning, quad

from agents import netchange
from agents.netchange import (
    NetChangeEstimator,
    entry_probability,
    expected_entering,
    expected_leaving,
    lens_area,
    net_change,
    predicted_leavers,
)


def standard_lens(a: float, b: float, x: float) -> float:
    """Textbook area of two intersecting disks of radii a, b with centres x apart."""
    if x >= a + b:
        return 0.0
    if x <= abs(a - b):
        return math.pi * min(a, b) ** 2
    kite = 0.5 * math.sqrt(max(0.0, (-x + a + b) * (x + a - b) * (x - a + b) * (x + a + b)))

    def acos(c: float) -> float:  # rounding can push cos a hair outside [-1, 1]
        return math.acos(min(1.0, max(-1.0, c)))

    return (
        a * a * acos((x * x + a * a - b * b) / (2 * x * a))
        + b * b * acos((x * x + b * b - a * a) / (2 * x * b))
        - kite
    )


@settings(max_examples=300, deadline=None)
@given(
    comm_range=st.floats(0.1, 50.0),
    r=st.floats(0.01, 200.0),
    frac=st.floats(0.0, 1.0),
)
def test_lens_area_is_the_standard_formula(comm_range, r, frac):
    lo, hi = abs(comm_range - r), comm_range + r
    x = lo + frac * (hi - lo)
    if x == 0.0:
        x = 1e-9
    scale = max(comm_range, r) ** 2
    assert lens_area(comm_range, r, x) == pytest.approx(
        standard_lens(comm_range, r, x),
        # acos near ±1 at tangency amplifies rounding to ~sqrt(eps · l / x) rad: a few
        # 1e-6 of the scale when the disks are nearly internally tangent (x ~ 1e-5 l).
        abs=1e-5 * scale,
    )


def test_lens_area_outside_the_intersection_range():
    assert lens_area(1.0, 0.5, 2.0) == 0.0
    assert lens_area(1.0, 3.0, 0.5) == pytest.approx(math.pi)  # D(A, l) inside D(B, r)
    assert lens_area(2.0, 0.5, 0.5) == pytest.approx(math.pi * 0.25)  # D(B, r) inside
    assert lens_area(1.0, 1.0, 0.0) == pytest.approx(math.pi)


def monte_carlo_entry(comm_range: float, r: float, samples: int, seed: int):
    """The geometric model behind p_e, simulated.

    R_k is uniform over a disk of area S_0 around R_i, large enough to hold every
    robot that could enter; in ΔT it moves to a uniform point of D(R_k, r). It
    enters iff it starts outside D(R_i, l) and ends inside. Returns (estimate,
    standard error, S_0).
    """
    rng = np.random.default_rng(seed)
    big = comm_range + r
    area = math.pi * big**2

    def uniform_disk(radius: float) -> np.ndarray:
        rho = radius * np.sqrt(rng.random(samples))
        phi = 2 * np.pi * rng.random(samples)
        return np.c_[rho * np.cos(phi), rho * np.sin(phi)]

    start = uniform_disk(big)
    end = start + uniform_disk(r)
    enters = (np.hypot(*start.T) > comm_range) & (np.hypot(*end.T) <= comm_range)
    p = enters.mean()
    return p, math.sqrt(p * (1 - p) / samples), area


@pytest.mark.parametrize(
    ("comm_range", "r"),
    [(1.0, 0.3), (1.0, 1.4), (2.0, 3.9), (1.0, 2.0), (1.0, 3.0), (0.5, 4.0)],
)
def test_entry_probability_matches_monte_carlo(comm_range, r):
    estimate, stderr, area = monte_carlo_entry(comm_range, r, 400_000, seed=11)
    assert estimate > 0.0
    p_e = entry_probability(comm_range, r, area, gamma=1.0)
    assert abs(p_e - estimate) < 4.5 * stderr, (p_e, estimate, stderr)
    gamma = 0.37
    assert entry_probability(comm_range, r, area, gamma) == pytest.approx(gamma * p_e)


def test_closed_form_part_of_the_far_case():
    # For r >= 2l the first integral is the disk fully inside the reachable disk.
    comm_range, r, area, gamma = 1.0, 5.0, 400.0, 0.8
    inside = math.pi * comm_range**2 * (r - 2 * comm_range) * gamma / (area * r)
    lens_part = entry_probability(comm_range, r, area, gamma) - inside
    independent, _ = quad(
        lambda x: 2 * x * standard_lens(comm_range, r, x) * gamma / (area * r * r),
        r - comm_range,
        r + comm_range,
    )
    assert lens_part == pytest.approx(independent, rel=1e-7)
    # Far limit: a robot that can land anywhere in a huge disk enters with prob. ≈ πl²/S_0.
    assert entry_probability(1.0, 1e5, area, 1.0) == pytest.approx(math.pi / area, rel=1e-4)


@pytest.mark.parametrize("ratio", [0.01, 0.5, 1.0, 1.5, 1.95, 1.999])
def test_near_case_is_the_papers_integral(ratio):
    comm_range, area, gamma = 2.0, 900.0, 0.6
    r = ratio * comm_range
    independent, _ = quad(
        lambda x: 2 * x * standard_lens(comm_range, r, x) * gamma / (area * r * r),
        comm_range,
        comm_range + r,
    )
    assert entry_probability(comm_range, r, area, gamma) == pytest.approx(independent, rel=1e-7)


@settings(max_examples=50, deadline=None)
@given(comm_range=st.floats(0.2, 20.0))
def test_entry_probability_continuous_at_two_l(comm_range):
    area = 1e4 * comm_range**2
    below = entry_probability(comm_range, 2 * comm_range * (1 - 1e-9), area, 1.0)
    at = entry_probability(comm_range, 2 * comm_range, area, 1.0)
    above = entry_probability(comm_range, 2 * comm_range * (1 + 1e-9), area, 1.0)
    assert below == pytest.approx(at, rel=1e-6)
    assert above == pytest.approx(at, rel=1e-6)


@settings(max_examples=50, deadline=None)
@given(comm_range=st.floats(0.5, 5.0), r1=st.floats(0.01, 20.0), r2=st.floats(0.01, 20.0))
def test_entry_probability_grows_with_reach(comm_range, r1, r2):
    lo, hi = sorted((r1, r2))
    area = 1e4
    assert entry_probability(comm_range, lo, area, 1.0) <= entry_probability(
        comm_range, hi, area, 1.0
    ) * (1 + 1e-9)
    assert entry_probability(comm_range, 0.0, area, 1.0) == 0.0


def test_expected_entering_uses_the_papers_formula():
    n_total, n_i, comm_range, speed, period, area = 30, 6, 4.0, 4.0, 0.5, 400.0
    outside = n_total - n_i - 1
    p_e = entry_probability(comm_range, speed * period, area, outside / n_total)
    value = expected_entering(n_total, n_i, comm_range, speed, period, area)
    assert value == pytest.approx(outside * p_e)
    assert expected_entering(10, 9, comm_range, speed, period, area) == 0.0


def test_entry_mass_is_cached_per_geometry():
    expected_entering(30, 3, 7.25, 4.0, 0.5, 400.0)
    before = netchange._entry_mass.cache_info()
    for n_i in range(0, 29):
        expected_entering(30, n_i, 7.25, 4.0, 0.5, 400.0)
    after = netchange._entry_mass.cache_info()
    assert after.misses == before.misses
    assert after.hits > before.hits


@settings(max_examples=200, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    m=st.integers(0, 30),
    comm_range=st.floats(0.5, 10.0),
    horizon=st.floats(0.0, 3.0),
)
def test_leaving_counts_exactly_the_predicted_leavers(seed, m, comm_range, horizon):
    rng = np.random.default_rng(seed)
    own = rng.uniform(-5, 5, 2)
    pos = own + rng.uniform(-comm_range, comm_range, (m, 2))
    vel = rng.uniform(-2, 2, (m, 2))
    brute = [math.dist(tuple(pos[j] + vel[j] * horizon), tuple(own)) > comm_range for j in range(m)]
    mask = predicted_leavers(own, pos, vel, comm_range, horizon)
    assert mask.tolist() == brute
    assert expected_leaving(own, pos, vel, comm_range, horizon) == sum(brute)


def test_leaving_like_figure_6():
    own = np.zeros(2)
    pos = np.array([[1.0, 0.0], [0.0, 1.0], [-1.5, 0.0], [0.0, -1.8]])
    vel = np.array([[0.5, 0.0], [0.0, -0.5], [-1.0, 0.0], [0.0, -0.5]])
    # After 1 s: 1.5, 0.5, 2.5, 2.3 m from R_i; range 2 m → R_i3 and R_i4 leave.
    assert predicted_leavers(own, pos, vel, 2.0, 1.0).tolist() == [False, False, True, True]
    assert expected_leaving(own, pos, vel, 2.0, 1.0) == 2
    assert expected_leaving(own, np.zeros((0, 2)), np.zeros((0, 2)), 2.0, 1.0) == 0
    # Predicted exactly on the boundary (‖·‖ = l): still inside, not a leaver.
    assert expected_leaving(own, [[1.0, 0.0]], [[1.0, 0.0]], 2.0, 1.0) == 0


def test_net_change_is_entering_minus_leaving():
    own = np.array([1.0, 1.0])
    pos = np.array([[2.0, 1.0], [1.0, 4.5], [-2.0, 1.0]])
    vel = np.array([[0.0, 0.0], [0.0, 2.0], [-3.0, 0.0]])  # → 1.0, 4.5, 4.5 m away
    args = {"comm_range": 4.0, "rel_speed_max": 4.0, "period": 0.5, "area": 400.0}
    entering = expected_entering(30, 3, **args)
    leaving = expected_leaving(own, pos, vel, 4.0, 0.5)
    assert leaving == 2
    value = net_change(n_total=30, own_pos=own, neighbour_pos=pos, neighbour_vel=vel, **args)
    assert value == pytest.approx(entering - leaving)


@settings(max_examples=100, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), m=st.integers(0, 29))
def test_estimator_equals_the_functions(seed, m):
    rng = np.random.default_rng(seed)
    own = rng.uniform(0, 20, 2)
    pos = own + rng.uniform(-4, 4, (m, 2))
    vel = rng.uniform(-2, 2, (m, 2))
    args = {"comm_range": 4.0, "rel_speed_max": 4.0, "period": 0.5, "area": 400.0}
    estimator = NetChangeEstimator(n_total=30, **args)
    expected = net_change(n_total=30, own_pos=own, neighbour_pos=pos, neighbour_vel=vel, **args)
    assert estimator.estimate(own, pos, vel) == pytest.approx(expected, rel=1e-12, abs=1e-12)


def test_estimator_validates_once_and_tolerates_a_too_small_n():
    with pytest.raises(ValueError, match="area"):
        NetChangeEstimator(comm_range=5.0, rel_speed_max=10.0, period=1.0, area=1.0, n_total=5)
    with pytest.raises(ValueError, match="n_total"):
        NetChangeEstimator(comm_range=5.0, rel_speed_max=1.0, period=1.0, area=400.0, n_total=0)
    estimator = NetChangeEstimator(
        comm_range=5.0, rel_speed_max=1.0, period=1.0, area=400.0, n_total=2
    )
    pos = np.array([[1.0, 0.0], [0.0, 1.0], [9.0, 0.0]])
    vel = np.zeros((3, 2))
    # Three neighbours heard with N = 2: no unknown robots left to enter; counted.
    assert estimator.estimate(np.zeros(2), pos, vel) == -1.0
    assert estimator.excess_neighbour_counts == 1


@pytest.mark.parametrize(
    ("call", "field"),
    [
        (lambda: entry_probability(0.0, 1.0, 10.0, 1.0), "comm_range"),
        (lambda: entry_probability(1.0, -1.0, 10.0, 1.0), "r"),
        (lambda: entry_probability(1.0, 1.0, np.nan, 1.0), "area"),
        (lambda: entry_probability(1.0, 1.0, 10.0, 1.5), "gamma"),
        (lambda: entry_probability(5.0, 5.0, 1.0, 1.0), "area"),  # p_e would exceed 1
        (lambda: expected_entering(0, 0, 1.0, 1.0, 1.0, 100.0), "n_total"),
        (lambda: expected_entering(5, 5, 1.0, 1.0, 1.0, 100.0), "n_neighbours"),
        (lambda: expected_entering(5, 1, 1.0, 1.0, 0.0, 100.0), "period"),
        (lambda: expected_leaving([0.0], np.zeros((1, 2)), np.zeros((1, 2)), 1.0, 1.0), "own_pos"),
        (lambda: expected_leaving([0, 0], np.zeros((2, 2)), np.zeros((1, 2)), 1.0, 1.0), "vel"),
        (lambda: expected_leaving([0, 0], [[np.inf, 0.0]], [[0.0, 0.0]], 1.0, 1.0), "pos"),
        (lambda: expected_leaving([0, 0], [[0.0, 0.0]], [[0.0, 0.0]], 1.0, -1.0), "horizon"),
        (lambda: lens_area(1.0, 0.0, 1.0), "r"),
    ],
)
def test_bad_input_raises(call, field):
    with pytest.raises(ValueError, match=field):
        call()


def test_count_leavers_equals_expected_leaving() -> None:
    from agents.netchange import count_leavers, expected_leaving

    rng = np.random.default_rng(3)
    for _ in range(50):
        m = int(rng.integers(0, 12))
        own = rng.uniform(-5, 5, 2)
        pos = rng.uniform(-10, 10, (m, 2))
        vel = rng.uniform(-2, 2, (m, 2))
        assert count_leavers(own, pos, vel, 8.0, 0.5) == expected_leaving(own, pos, vel, 8.0, 0.5)


@pytest.mark.parametrize("comm_range", [0.5, 1.0, 8.0, 50.0])
@pytest.mark.parametrize("ratio", [0.01, 0.1, 0.25, 0.9, 1.0, 1.5, 1.999, 2.0, 2.001, 5.0, 100.0])
def test_entry_mass_matches_adaptive_quadrature(comm_range: float, ratio: float) -> None:
    """The fixed Gauss–Legendre rule (no scipy.integrate at run time) against quad."""
    from agents.netchange import _entry_mass, _lens_area

    r = ratio * comm_range

    def integrand(x: float) -> float:
        return 2.0 * x * _lens_area(comm_range, r, x) / (r * r)

    with warnings.catch_warnings():
        # At small r/l the lens-area formula itself is only ~1e-9 exact (acos near ±1):
        # quad notices the round-off; the reference is still good to the tolerance.
        warnings.simplefilter("ignore", IntegrationWarning)
        if r < 2.0 * comm_range:
            expected, _ = quad(integrand, comm_range, comm_range + r, limit=200, epsrel=1e-11)
        else:
            lens, _ = quad(integrand, r - comm_range, r + comm_range, limit=200, epsrel=1e-11)
            expected = math.pi * comm_range**2 * (r - 2.0 * comm_range) / r + lens
    tolerance = 1e-9 if ratio >= 0.1 else 1e-7
    assert _entry_mass.__wrapped__(comm_range, r) == pytest.approx(expected, rel=tolerance)
