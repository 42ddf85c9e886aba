"""Safety region (paper eqs. 7-14) and the discrete-time escapes of agents.safety."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, example, given, settings
from hypothesis import strategies as st

from agents.safety import (
    critical_angle,
    discrete_braking_speed,
    escape_halfspace,
    escape_halfspaces,
    head_on_safe_distance,
    in_safety_region,
    pair_geometry,
    robot_in_safety_region,
    safe_distance,
    safety_speed,
)

lengths = st.floats(0.01, 5.0)
speeds = st.floats(0.0, 10.0)
accels = st.floats(0.01, 10.0)
angles = st.floats(0.0, math.pi)
half_angles = st.floats(0.0, math.pi / 2)


# -- eq. 7 ---------------------------------------------------------------------------


@given(ll=lengths, factor=st.floats(1.001, 100.0))
def test_critical_angle_is_the_tangent_angle(ll: float, factor: float) -> None:
    dist = ll * factor
    theta_c = critical_angle(dist, ll)
    # The ray at theta_c from i grazes the disk: its distance to the centre equals ll.
    assert dist * math.sin(theta_c) == pytest.approx(ll, rel=1e-9)
    # and the tangent point lies at distance sqrt(d^2 - ll^2) along it.
    assert dist * math.cos(theta_c) == pytest.approx(math.sqrt(dist * dist - ll * ll), rel=1e-6)


@given(ll=lengths, factor=st.floats(0.0, 1.0))
def test_critical_angle_is_right_angle_in_contact(ll: float, factor: float) -> None:
    assert critical_angle(ll * factor, ll) == pytest.approx(math.pi / 2)


def test_critical_angle_vectorised() -> None:
    out = critical_angle(np.array([0.5, 2.0, 4.0]), 1.0)
    np.testing.assert_allclose(out, [math.pi / 2, math.pi / 6, math.asin(0.25)])


# -- eqs. 8, 11 ----------------------------------------------------------------------


@given(v=speeds, a=accels, ll=lengths)
def test_head_on_equals_eq8_at_zero_angle(v: float, a: float, ll: float) -> None:
    assert head_on_safe_distance(v, a, ll) == pytest.approx(safe_distance(0.0, v, a, ll), rel=1e-12)


@given(v=speeds, a=accels, ll=lengths)
def test_head_on_satisfies_the_hyperbola_of_eq11(v: float, a: float, ll: float) -> None:
    r_c = head_on_safe_distance(v, a, ll)
    assert r_c**2 - v**2 / (a / (2 * ll)) == pytest.approx(ll * ll, rel=1e-9, abs=1e-12)


@given(theta=angles, v=speeds, a=accels, ll=lengths)
def test_eq8_solves_the_turning_circle_geometry(
    theta: float, v: float, a: float, ll: float
) -> None:
    """(r^m + ll)^2 = (dr + r^m sin theta)^2 + (r^m cos theta)^2 (text above eq. 8)."""
    r_m = v * v / a
    dr = safe_distance(theta, v, a, ll)
    lhs = (r_m + ll) ** 2
    rhs = (dr + r_m * math.sin(theta)) ** 2 + (r_m * math.cos(theta)) ** 2
    assert lhs == pytest.approx(rhs, rel=1e-9, abs=1e-12)
    assert dr >= ll * (1 - 1e-12)


@given(t1=half_angles, t2=half_angles, v=st.floats(0.01, 10.0), a=accels, ll=lengths)
def test_safe_distance_decreases_with_angle(
    t1: float, t2: float, v: float, a: float, ll: float
) -> None:
    lo, hi = sorted((t1, t2))
    assert safe_distance(hi, v, a, ll) <= safe_distance(lo, v, a, ll) * (1 + 1e-12)


# -- eq. 13 --------------------------------------------------------------------------


@given(theta=half_angles, factor=st.floats(1.01, 50.0), a=accels, ll=lengths)
def test_safety_speed_inverts_eq8(theta: float, factor: float, a: float, ll: float) -> None:
    dist = ll * factor
    assume(dist * math.sin(theta) < ll * 0.999)
    v_s = safety_speed(dist, theta, a, ll)
    assert math.isfinite(v_s)
    assert safe_distance(theta, v_s, a, ll) == pytest.approx(dist, rel=1e-7)


@given(theta=half_angles, factor=st.floats(1.01, 50.0), a=accels, ll=lengths)
def test_safety_speed_is_infinite_beyond_the_critical_angle(
    theta: float, factor: float, a: float, ll: float
) -> None:
    dist = ll * factor
    assume(theta > critical_angle(dist, ll) + 1e-9)
    assert safety_speed(dist, theta, a, ll) == math.inf


def test_safety_speed_in_contact_is_zero() -> None:
    assert safety_speed(0.5, 0.0, 1.0, 1.0) == 0.0
    assert safety_speed(1.0, 0.3, 1.0, 1.0) == 0.0


# -- eq. 10 --------------------------------------------------------------------------


@given(ll=lengths, factor=st.floats(0.0, 1.0), theta=angles)
def test_no_safety_in_contact(ll: float, factor: float, theta: float) -> None:
    assert not in_safety_region(ll * factor, -1.0, theta, ll, 1.0, 10.0)


@given(ll=lengths, factor=st.floats(1.01, 50.0), a=accels)
def test_missing_directions_are_safe(ll: float, factor: float, a: float) -> None:
    dist = ll * factor
    theta = min(critical_angle(dist, ll) + 0.01, math.pi)
    assert in_safety_region(dist, -1.0, theta, ll, a, 10.0)


@given(theta=st.floats(0.0, 1.2), v=st.floats(0.05, 5.0), a=accels, ll=lengths)
def test_boundary_of_the_turning_clause(theta: float, v: float, a: float, ll: float) -> None:
    """Inside the critical cone, X^S is exactly dist >= Delta r^S(theta)."""
    d_s = safe_distance(theta, v, a, ll)
    assume(theta < critical_angle(d_s * 1.001, ll) - 1e-6)
    range_rate = -v * math.cos(theta)
    assert in_safety_region(d_s * 1.001, range_rate, theta, ll, a, 100.0)
    assert not in_safety_region(d_s * 0.999, range_rate, theta, ll, a, 100.0)


def test_range_rate_bound_of_eq9() -> None:
    assert in_safety_region(10.0, -2.0, math.pi / 2, 1.0, 1.0, 3.0)
    assert not in_safety_region(10.0, -4.0, math.pi / 2, 1.0, 1.0, 3.0)


# -- geometry and eq. 14 -------------------------------------------------------------


def test_pair_geometry_conventions() -> None:
    dist, rr, theta, speed = pair_geometry([0, 0], [1, 0], [2, 0], [0, 0])
    assert (dist, rr, theta, speed) == pytest.approx((2.0, -1.0, 0.0, 1.0))
    dist, rr, theta, speed = pair_geometry([0, 0], [0, 1], [3, 0], [0, 0])
    assert (dist, rr, theta, speed) == pytest.approx((3.0, 0.0, math.pi / 2, 1.0))
    _, rr, theta, _ = pair_geometry([0, 0], [-1, 0], [3, 0], [0, 0])
    assert (rr, theta) == pytest.approx((1.0, math.pi))


vec = st.tuples(st.floats(-10, 10), st.floats(-10, 10))


@given(ri=vec, vi=vec, rj=vec, vj=vec)
def test_pair_geometry_is_symmetric(ri, vi, rj, vj) -> None:
    assume(math.dist(ri, rj) > 1e-6)
    a = pair_geometry(ri, vi, rj, vj)
    b = pair_geometry(rj, vj, ri, vi)
    assert a == pytest.approx(b, abs=1e-9)
    # range rate = -|v_i - v_j| cos(theta)
    assert a[1] == pytest.approx(-a[3] * math.cos(a[2]), abs=1e-9)


def test_robot_region_is_the_intersection() -> None:
    others_pos = np.array([[10.0, 0.0], [0.0, 0.5]])
    others_vel = np.zeros((2, 2))
    radius = np.array([0.1, 0.1])
    vmax = np.array([2.0, 2.0])
    # Heading along +x: the object ahead at 10 m is far enough, the one at 0.5 m beside us
    # is missed (theta = pi/2).
    assert robot_in_safety_region(
        [0, 0], [1, 0], 0.1, 1.0, 2.0, others_pos, others_vel, radius, vmax
    )
    # Heading along +y at the close one: unsafe, so the intersection is unsafe.
    assert not robot_in_safety_region(
        [0, 0], [0, 1], 0.1, 1.0, 2.0, others_pos, others_vel, radius, vmax
    )
    empty = np.zeros((0, 2))
    assert robot_in_safety_region([0, 0], [1, 0], 0.1, 1.0, 2.0, empty, empty, [], [])


@pytest.mark.parametrize(
    "call",
    [
        lambda: critical_angle(1.0, 0.0),
        lambda: critical_angle(float("nan"), 1.0),
        lambda: safe_distance(-0.1, 1.0, 1.0, 1.0),
        lambda: safe_distance(0.1, 1.0, 0.0, 1.0),
        lambda: safe_distance(0.1, -1.0, 1.0, 1.0),
        lambda: safety_speed(1.0, 4.0, 1.0, 1.0),
        lambda: head_on_safe_distance(1.0, 1.0, -1.0),
        lambda: in_safety_region(1.0, float("inf"), 0.0, 1.0, 1.0, 1.0),
        lambda: pair_geometry([0, 0, 0], [0, 0], [1, 0], [0, 0]),
        lambda: discrete_braking_speed(1.0, 1.0, 0.0),
        lambda: escape_halfspaces([[1.0, 0.0]], [[0.0, 0.0]], 0.0, 1.0, 0.1, 0.0),
    ],
)
def test_invalid_input_raises(call) -> None:
    with pytest.raises(ValueError):
        call()


# -- discrete-time escapes -----------------------------------------------------------


@given(
    clear=st.floats(0.0, 50.0),
    a=st.one_of(st.just(0.0), st.floats(1e-3, 5.0)),
    dt=st.floats(0.01, 0.5),
)
def test_braking_speed_is_the_discrete_stopping_bound(clear: float, a: float, dt: float) -> None:
    c = discrete_braking_speed(clear, a, dt)
    if a == 0.0:
        assert c == 0.0
        return
    assert c * dt + c * c / (2 * a) == pytest.approx(clear, rel=1e-9, abs=1e-12)


@given(
    clear=st.floats(0.0, 20.0),
    frac=st.floats(0.0, 1.0),
    a=st.floats(0.05, 5.0),
    dt=st.floats(0.01, 0.3),
)
def test_braking_set_is_invariant_and_collision_free(
    clear: float, frac: float, a: float, dt: float
) -> None:
    """Eq. 16 in 1-D: from c <= V(d) braking by a*dt per step never crosses d = ll."""
    ll = 0.3
    d = ll + clear
    c = frac * discrete_braking_speed(clear, a, dt)
    for _ in range(10_000):
        assert c <= discrete_braking_speed(d - ll, a, dt) * (1 + 1e-9) + 1e-12
        d -= c * dt  # position advances with the current velocity (eq. 16)
        assert d >= ll - 1e-9
        if c <= 0.0:
            break
        c = max(c - a * dt, 0.0)
    assert c <= 0.0


def _ray_misses_disk(start: np.ndarray, direction: np.ndarray, radius: float) -> bool:
    """Independent check: the ray start + t direction (t >= 0) stays outside the disk."""
    dd = float(direction @ direction)
    t = 0.0 if dd == 0.0 else max(0.0, -float(start @ direction) / dd)
    return float(np.linalg.norm(start + t * direction)) >= radius * (1 - 1e-9)


@settings(max_examples=300)
@given(p=vec, w=vec, ll=st.floats(0.05, 2.0), a=st.floats(0.1, 3.0))
def test_escapes_are_safe_when_their_margin_is_non_negative(p, w, ll, a) -> None:
    p, w = np.array(p), np.array(w)
    assume(np.linalg.norm(p) > ll)
    dt = 0.1
    ex, ey, margin, uses_miss = escape_halfspace(p[0], p[1], w[0], w[1], ll, a, dt, 0.0)
    assert math.hypot(ex, ey) == pytest.approx(1.0)
    assume(margin >= 0.0)
    if uses_miss:
        # i at the origin moves with w relative to j at p: j sees i on the ray -p + t w.
        assert _ray_misses_disk(-p, w, ll)
    else:
        # braking along n every step (relative frame) never reaches the disk.
        q, vel = -p.copy(), w.copy()
        for _ in range(5000):
            q = q + vel * dt
            assert np.linalg.norm(q) >= ll * (1 - 1e-9)
            n = -q / np.linalg.norm(q)
            closing = float(vel @ n)
            if closing <= 0.0:
                break
            vel = vel - n * min(a * dt, closing)


@given(p=vec, w=vec, ll=st.floats(0.05, 2.0), a=st.floats(0.0, 3.0), m=st.floats(0.0, 0.5))
@example(p=(1.0, 0.5), w=(0.0, 0.0), ll=1.0, a=5e-324, m=0.0)  # found by Hypothesis: 0/0
def test_escape_is_symmetric_between_the_pair(p, w, ll, a, m) -> None:
    assume(math.hypot(*p) > 1e-6)
    ex, ey, margin, miss = escape_halfspace(p[0], p[1], w[0], w[1], ll, a, 0.1, m)
    fx, fy, margin2, miss2 = escape_halfspace(-p[0], -p[1], -w[0], -w[1], ll, a, 0.1, m)
    assert margin2 == pytest.approx(margin, abs=1e-9)
    assert miss2 == miss or abs(margin - margin2) < 1e-9
    assert (fx, fy) == pytest.approx((-ex, -ey), abs=1e-9)


def test_escape_with_a_vanishing_deceleration_is_the_no_braking_one() -> None:
    # a dt + sqrt((a dt)^2 + 2 x a) underflows to 0: the braking speed is its limit, 0,
    # not 0/0 (the kernel, agents/kernels.py, takes the same branch).
    a_brake = 5e-324
    got = escape_halfspace(1.0, 0.5, 0.0, 0.0, 1.0, a_brake, 0.1, 0.0)
    assert got == escape_halfspace(1.0, 0.5, 0.0, 0.0, 1.0, 0.0, 0.1, 0.0)
    assert float(discrete_braking_speed(0.1180339887, a_brake, 0.1)) == 0.0


def test_escape_batch_matches_single() -> None:
    rng = np.random.default_rng(3)
    p = rng.uniform(-3, 3, (20, 2))
    w = rng.uniform(-1, 1, (20, 2))
    normals, margins, miss = escape_halfspaces(p, w, 0.4, 0.5, 0.1, 0.02)
    for k in range(20):
        ex, ey, mk, uk = escape_halfspace(p[k, 0], p[k, 1], w[k, 0], w[k, 1], 0.4, 0.5, 0.1, 0.02)
        assert (normals[k, 0], normals[k, 1], margins[k], miss[k]) == (ex, ey, mk, uk)


def test_head_on_miss_margin_is_the_cone_angle() -> None:
    # Straight at the disk: the miss escape needs |w| sin(theta_c) of sideways change.
    _, _, margin, uses_miss = escape_halfspace(10.0, 0.0, 1.0, 0.0, 1.0, 0.0, 0.1, 0.0)
    assert uses_miss
    assert margin == pytest.approx(-1.0 * 0.1)


def test_braking_region_lies_inside_the_head_on_region_of_eq10() -> None:
    """With braking_fraction 1/2, c <= V(d) is inside X^S at theta = 0 (docs/safety.md)."""
    a, ll, dt = 1.0, 0.5, 0.1
    for d in np.linspace(ll * 1.001, 50 * ll, 200):
        v = discrete_braking_speed(d - ll, 0.5 * a, dt)
        assert in_safety_region(d, -v, 0.0, ll, a, 100.0)


@given(
    dist=st.floats(1.0, 20.0),
    ll=st.floats(0.05, 0.9),
    extra=st.floats(0.01, 1.0),
    speed=st.floats(0.1, 3.0),
    side=st.sampled_from([-1.0, 1.0]),
)
def test_miss_margin_is_the_angular_clearance(dist, ll, extra, speed, side) -> None:
    """w at angle phi > theta_c from n (either side) misses by |w| sin(phi - theta_c)."""
    theta_c = math.asin(ll / dist)
    phi = min(theta_c + extra, math.pi)
    wx, wy = speed * math.cos(side * phi), speed * math.sin(side * phi)
    ex, ey, margin, uses_miss = escape_halfspace(dist, 0.0, wx, wy, ll, 0.0, 0.1, 0.0)
    assert uses_miss
    assert margin == pytest.approx(speed * math.sin(phi - theta_c), rel=1e-9, abs=1e-12)
    # e is the unit normal of the tangent line on w's side, pointing into the cone.
    assert ex * math.cos(side * theta_c) + ey * math.sin(side * theta_c) == pytest.approx(
        0.0, abs=1e-12
    )
    assert ex * 1.0 > 0.0
