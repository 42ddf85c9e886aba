"""world.physics: eq. 16 of the paper, with the bounds of eq. 1 enforced and reported."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from world.physics import StepResult, clip_norm, step, step_obstacles


def test_exact_eq16_inside_bounds() -> None:
    pos = np.array([[0.0, 0.0], [1.0, -2.0]])
    vel = np.array([[1.0, 0.5], [-0.3, 0.2]])
    u = np.array([[0.05, -0.02], [0.0, 0.08]])
    dt = 0.1
    res = step(pos, vel, u, dt, v_max=np.array([2.0, 2.0]), a_max=np.array([0.1, 0.1]))
    assert isinstance(res, StepResult)
    # r(k+1) = r(k) + v(k) ΔT_c (uses the OLD velocity), v(k+1) = v(k) + u(k) ΔT_c.
    np.testing.assert_array_equal(res.pos, np.array([[0.1, 0.05], [0.97, -1.98]]))
    np.testing.assert_allclose(
        res.vel, np.array([[1.005, 0.498], [-0.3, 0.208]]), rtol=0, atol=1e-15
    )
    np.testing.assert_array_equal(res.u_applied, u)
    assert not res.accel_clipped.any()
    assert not res.speed_clipped.any()


def test_acceleration_saturated_radially_and_reported() -> None:
    u = np.array([[3.0, 4.0], [0.06, 0.08]])  # norms 5 and 0.1 (exactly at the bound)
    res = step(np.zeros((2, 2)), np.zeros((2, 2)), u, 1.0, v_max=10.0, a_max=np.array([0.5, 0.1]))
    np.testing.assert_allclose(res.u_applied[0], [0.3, 0.4], rtol=1e-12)
    np.testing.assert_array_equal(res.u_applied[1], u[1])
    assert res.accel_clipped.tolist() == [True, False]
    np.testing.assert_allclose(res.vel, res.u_applied * 1.0, rtol=1e-15)


def test_speed_clipped_to_v_max_keeps_direction() -> None:
    vel = np.array([[1.9, 0.0], [0.0, 1.0]])
    u = np.array([[1.0, 0.0], [0.0, 0.5]])
    res = step(
        np.zeros((2, 2)), vel, u, 0.2, v_max=np.array([2.0, 2.0]), a_max=np.array([1.0, 1.0])
    )
    np.testing.assert_allclose(res.vel[0], [2.0, 0.0], rtol=1e-15)
    np.testing.assert_allclose(res.vel[1], [0.0, 1.1], rtol=1e-15)
    assert res.speed_clipped.tolist() == [True, False]
    # Position integrates the velocity of step k, not the clipped new one.
    np.testing.assert_allclose(res.pos[0], [0.38, 0.0], rtol=1e-15)


def test_zero_command_is_constant_velocity() -> None:
    rng = np.random.default_rng(1)
    pos = rng.normal(size=(50, 2))
    vel = rng.uniform(-1, 1, size=(50, 2))
    res = step(pos, vel, np.zeros((50, 2)), 0.05, v_max=2.0, a_max=0.1)
    np.testing.assert_array_equal(res.vel, vel)
    np.testing.assert_array_equal(res.pos, pos + vel * 0.05)


finite = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False, allow_infinity=False)
limits = st.floats(min_value=1e-6, max_value=1e3, allow_nan=False)


@settings(max_examples=200, deadline=None)
@given(
    data=st.data(),
    n=st.integers(min_value=1, max_value=8),
    dt=st.floats(min_value=1e-4, max_value=10.0),
)
def test_bounds_always_hold(data: st.DataObject, n: int, dt: float) -> None:
    vec = hnp.arrays(np.float64, (n, 2), elements=finite)
    pos, vel, u = data.draw(vec), data.draw(vec), data.draw(vec)
    v_max = data.draw(hnp.arrays(np.float64, (n,), elements=limits))
    a_max = data.draw(hnp.arrays(np.float64, (n,), elements=limits))
    res = step(pos, vel, u, dt, v_max, a_max)
    assert np.all(np.hypot(res.u_applied[:, 0], res.u_applied[:, 1]) <= a_max)
    assert np.all(np.hypot(res.vel[:, 0], res.vel[:, 1]) <= v_max)
    np.testing.assert_array_equal(res.pos, pos + vel * dt)
    # Clipping flags agree with an independent check of the inputs.
    u_norm = np.hypot(u[:, 0], u[:, 1])
    np.testing.assert_array_equal(res.accel_clipped, u_norm > a_max)
    # Unclipped commands pass through untouched; clipped ones keep their direction.
    np.testing.assert_array_equal(res.u_applied[~res.accel_clipped], u[~res.accel_clipped])
    cl = res.accel_clipped
    cross = u[cl, 0] * res.u_applied[cl, 1] - u[cl, 1] * res.u_applied[cl, 0]
    assert np.all(np.abs(cross) <= 1e-9 * u_norm[cl] * a_max[cl] + 1e-300)
    assert np.all(np.einsum("ij,ij->i", u[cl], res.u_applied[cl]) > 0)


def test_clip_norm_direction_and_mask() -> None:
    v = np.array([[3.0, 4.0], [0.0, 0.0], [-1.0, 1.0]])
    out, mask = clip_norm(v, np.array([1.0, 1.0, 2.0]))
    np.testing.assert_allclose(out[0], [0.6, 0.8], rtol=1e-15)
    np.testing.assert_array_equal(out[1:], v[1:])
    assert mask.tolist() == [True, False, False]


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"pos": np.zeros((3, 3))}, "pos"),
        ({"vel": np.zeros((2, 2))}, "vel"),
        ({"u": np.array([[np.nan, 0.0]] * 3)}, "u"),
        ({"dt": 0.0}, "dt"),
        ({"dt": float("inf")}, "dt"),
        ({"v_max": np.array([1.0, -1.0, 1.0])}, "v_max"),
        ({"a_max": np.zeros(3)}, "a_max"),
        ({"a_max": np.ones(4)}, "a_max"),
    ],
)
def test_bad_input_raises_naming_field(kwargs: dict[str, object], field: str) -> None:
    args: dict[str, object] = {
        "pos": np.zeros((3, 2)),
        "vel": np.zeros((3, 2)),
        "u": np.zeros((3, 2)),
        "dt": 0.1,
        "v_max": np.ones(3),
        "a_max": np.ones(3),
    }
    args.update(kwargs)
    with pytest.raises(ValueError, match=field):
        step(**args)  # type: ignore[arg-type]


def test_obstacles_constant_velocity() -> None:
    pos = np.array([[1.0, 2.0], [0.0, 0.0]])
    vel = np.array([[0.5, -0.5], [0.0, 0.0]])
    np.testing.assert_array_equal(step_obstacles(pos, vel, 2.0), [[2.0, 1.0], [0.0, 0.0]])
    assert step_obstacles(np.zeros((0, 2)), np.zeros((0, 2)), 0.1).shape == (0, 2)
    with pytest.raises(ValueError, match="obstacles_vel"):
        step_obstacles(pos, np.zeros((3, 2)), 0.1)
