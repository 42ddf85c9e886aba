"""Robot and obstacle motion: the paper's discrete double integrator (eq. 16) with bounds (eq. 1).

Shapes: N robots, M obstacles; positions and velocities are (N, 2) / (M, 2) float64 arrays in
the navigation frame (m, m/s); accelerations (N, 2) in m/s²; per-robot limits (N,).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

__all__ = ["StepResult", "clip_norm", "step", "step_obstacles"]


@dataclass(frozen=True)
class StepResult:
    """State after one control period ΔT_c.

    pos (N, 2) m and vel (N, 2) m/s at step k+1; u_applied (N, 2) m/s² is the acceleration
    actually integrated (after saturation to a_max); accel_clipped / speed_clipped (N,) flag
    the robots whose command or resulting velocity had to be scaled down.
    """

    pos: FloatArray
    vel: FloatArray
    u_applied: FloatArray
    accel_clipped: BoolArray
    speed_clipped: BoolArray


def _as_vectors(name: str, value: ArrayLike, n: int | None = None) -> FloatArray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.size == 0:
        arr = arr.reshape(0, 2)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ValueError(f"{name}: expected shape (N, 2), got {arr.shape}")
    if n is not None and arr.shape[0] != n:
        raise ValueError(f"{name}: expected {n} rows, got {arr.shape[0]}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name}: contains non-finite values")
    return arr


def _as_limits(name: str, value: ArrayLike, n: int) -> FloatArray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    if arr.shape != (n,):
        raise ValueError(f"{name}: expected shape ({n},) or a scalar, got {arr.shape}")
    if not np.isfinite(arr).all() or (arr <= 0.0).any():
        raise ValueError(f"{name}: every limit must be finite and > 0")
    return arr


def _check_dt(dt: float) -> float:
    dt = float(dt)
    if not np.isfinite(dt) or dt <= 0.0:
        raise ValueError(f"dt: must be finite and > 0, got {dt}")
    return dt


def clip_norm(vectors: FloatArray, bound: FloatArray) -> tuple[FloatArray, BoolArray]:
    """Scale every row of `vectors` (K, 2) whose Euclidean norm exceeds `bound` (K,) onto it.

    Radial scaling keeps the direction. The result satisfies ||row|| <= bound exactly in
    floating point (rounding of the scaled row is corrected by at most a few ulps). Returns
    (clipped vectors, mask of rows that were scaled).
    """
    norm = np.hypot(vectors[:, 0], vectors[:, 1])
    over = norm > bound
    if not over.any():
        return vectors.copy(), over
    out = vectors.copy()
    out[over] *= (bound[over] / norm[over])[:, None]
    # bound / norm * x can round to a norm one ulp above bound; shrink those rows a hair.
    for _ in range(8):
        still = np.hypot(out[:, 0], out[:, 1]) > bound
        if not still.any():
            break
        out[still] *= 1.0 - 4.0 * np.finfo(np.float64).eps
    return out, over


def step(
    pos: ArrayLike,
    vel: ArrayLike,
    u: ArrayLike,
    dt: float,
    v_max: ArrayLike,
    a_max: ArrayLike,
) -> StepResult:
    """Advance robots by one control period dt (s) with eq. 16 under the bounds of eq. 1.

    u (N, 2) m/s² is saturated radially to ||u_i|| <= a_max_i; then
    r(k+1) = r(k) + v(k)·dt and v(k+1) = v(k) + u(k)·dt, the latter scaled radially to
    ||v_i(k+1)|| <= v_max_i. v_max and a_max are (N,) arrays (m/s, m/s²) or scalars.
    Raises ValueError on bad shapes, non-finite values or non-positive limits.
    """
    pos_a = _as_vectors("pos", pos)
    n = pos_a.shape[0]
    vel_a = _as_vectors("vel", vel, n)
    u_a = _as_vectors("u", u, n)
    dt_f = _check_dt(dt)
    v_lim = _as_limits("v_max", v_max, n)
    a_lim = _as_limits("a_max", a_max, n)

    u_applied, accel_clipped = clip_norm(u_a, a_lim)
    new_pos = pos_a + vel_a * dt_f
    new_vel, speed_clipped = clip_norm(vel_a + u_applied * dt_f, v_lim)
    return StepResult(
        pos=new_pos,
        vel=new_vel,
        u_applied=u_applied,
        accel_clipped=accel_clipped,
        speed_clipped=speed_clipped,
    )


def step_obstacles(pos: ArrayLike, vel: ArrayLike, dt: float) -> FloatArray:
    """Constant-velocity obstacles: r(k+1) = r(k) + v·dt; pos, vel (M, 2) in m, m/s."""
    pos_a = _as_vectors("obstacles_pos", pos)
    vel_a = _as_vectors("obstacles_vel", vel, pos_a.shape[0])
    return pos_a + vel_a * _check_dt(dt)
