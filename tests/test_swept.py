"""world.swept: closest approach during a step matches a dense sampling of the step."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from world.swept import segment_min_distance, swept_obstacle_gaps, swept_robot_gaps


def _sampled(d0: np.ndarray, d1: np.ndarray, samples: int = 4001) -> np.ndarray:
    s = np.linspace(0.0, 1.0, samples)[None, :, None]
    path = d0[:, None, :] + s * (d1 - d0)[:, None, :]
    return np.hypot(path[..., 0], path[..., 1]).min(axis=1)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_segment_min_distance_is_the_sampled_minimum(seed: int) -> None:
    rng = np.random.default_rng(seed)
    d0 = rng.uniform(-5, 5, (40, 2))
    d1 = rng.uniform(-5, 5, (40, 2))
    d1[:5] = d0[:5]  # bodies that did not move relative to each other
    exact = segment_min_distance(d0, d1)
    sampled = _sampled(d0, d1)
    assert (exact <= sampled + 1e-12).all()  # the closed form is a true minimum
    assert np.allclose(exact, sampled, atol=5e-3)  # and the sampling finds it


def test_a_pass_through_between_ticks_is_a_contact() -> None:
    # Two robots 2 m apart swap places in one step: both ends are far, the middle is not.
    prev = np.array([[0.0, 0.0], [2.0, 0.05]])
    now = np.array([[2.0, 0.0], [0.0, 0.05]])
    a, b, gap = swept_robot_gaps(prev, now, np.array([0.1, 0.1]), reach=0.0)
    assert (a.tolist(), b.tolist()) == ([0], [1])
    assert np.isclose(gap[0], 0.05 - 0.2)
    ends = np.hypot(*(now[1] - now[0])) - 0.2
    assert ends > 1.5  # sampling only the ticks would have seen nothing


def test_far_pairs_and_obstacles_are_left_out() -> None:
    prev = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 3.0]])
    now = prev + np.array([[0.1, 0.0], [0.1, 0.0], [0.1, 0.0]])
    radius = np.full(3, 0.1)
    a, _b, _gap = swept_robot_gaps(prev, now, radius, reach=1.0)
    assert a.size == 0
    obs = np.array([[0.5, 3.0]])
    i, m, gap = swept_obstacle_gaps(prev, now, radius, obs, obs, np.array([0.2]), reach=0.5)
    assert (i.tolist(), m.tolist()) == ([2], [0])
    assert np.isclose(gap[0], 0.4 - 0.1 - 0.2)
