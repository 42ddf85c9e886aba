"""Random initial placement inside the safety region (docs/safety.md, "Safe starts").

The paper's claim is conditional: a swarm that *starts* inside the safety region X^S
(eqs. 10–14) stays in it. :func:`place_robots` draws the random start of a scenario
without explicit ``[[robots]]`` so that the premise holds:

* candidate k is the k-th position, uniform in ``[0, W] × [0, H]``, from one seeded
  stream, and the k-th velocity, ``v_x, v_y ~ U[v_init]`` scaled onto v_max when its
  norm exceeds it (eq. 1), from a second seeded stream;
* candidates are taken in order, and candidate k is accepted iff, against every robot
  accepted before it, the pair is inside X^S (both views, world/initial.py) and the
  centres are at least ``min_spacing`` apart, and, against every obstacle, the robot
  is inside X^S_io (the obstacle with its own velocity and radius) and the bodies are
  at least ``min_spacing − 2 s`` apart (the gap two robots ``min_spacing`` apart have);
* the first N accepted candidates are the robots, ids in acceptance order.

This is plain sequential rejection, so the result depends only on the seed and the
scenario. The implementation checks candidates in batches (cKDTree for the pair
queries, everything vectorised) and resolves conflicts inside a batch greedily in
candidate order, which gives exactly the sequential result whatever the batch size
(tested). After ``50 N + 1000`` candidates without N robots it gives up with a
:class:`deploy.config.ConfigError` that says how many it placed and suggests an area,
one in which the same seed did place N robots (tried before it is suggested; when
that one fails too, no area is suggested).

:func:`warn_unsafe_starts` does the check for any resolved config (explicit robots
included): an explicit scenario may start unsafe; it runs, with a warning that names
the pairs.
"""

from __future__ import annotations

import logging
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from deploy.config import ConfigError, SwarmConfig
from world.initial import (
    listed,
    pairs_inside,
    sensing_needed,
    unsafe_pairs,
    unsafe_reach,
)
from world.physics import clip_norm

__all__ = [
    "Placement",
    "max_candidates",
    "outside_area",
    "place_robots",
    "short_sensing",
    "unsafe_starts",
    "warn_outside_area",
    "warn_short_sensing",
    "warn_unsafe_starts",
]

_LOG = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

#: seeds of the two candidate streams: [world.seed, _STREAM, 1] positions, [..., 2] velocities
_STREAM = 0x5EED


def max_candidates(n: int) -> int:
    """Candidates drawn before the placement of ``n`` robots gives up."""
    return 50 * n + 1000


@dataclass(frozen=True)
class Placement:
    """The accepted start: pos, vel (N, 2) in m and m/s; candidates drawn to get it."""

    pos: FloatArray
    vel: FloatArray
    candidates: int


def place_robots(
    n: int,
    area: tuple[float, float],
    *,
    seed: int,
    radius: float,
    v_max: float,
    a_max: float,
    v_init: tuple[float, float],
    min_spacing: float = 0.0,
    obstacle_pos: ArrayLike | None = None,
    obstacle_vel: ArrayLike | None = None,
    obstacle_radius: ArrayLike | None = None,
    batch: int | None = None,
) -> Placement:
    """N robots placed by rejection so that every pair starts inside X^S (module doc).

    ``area`` (W, H) m; radius s, v_max, a_max as in `WorldConfig`; ``v_init`` the range
    of v_x and v_y (m/s); obstacles (M, 2), (M, 2), (M,). ``batch`` only changes how
    many candidates are checked at once, never the result. Raises ConfigError when
    ``max_candidates(n)`` candidates do not give N robots.
    """
    kw = dict(
        seed=seed,
        radius=radius,
        v_max=v_max,
        a_max=a_max,
        v_init=v_init,
        min_spacing=min_spacing,
        obstacle_pos=obstacle_pos,
        obstacle_vel=obstacle_vel,
        obstacle_radius=obstacle_radius,
        batch=batch,
    )
    w, h = float(area[0]), float(area[1])
    pitch = max(min_spacing, 2.0 * radius)
    most = most_that_fit(w, h, pitch)
    if n > most:  # no placement exists: say so now, not after max_candidates(n) tries
        count = most
        why = (
            f"cannot hold {n} robots: centres at least {pitch:g} m apart fit at most "
            f"{most} in {w:g} m × {h:g} m"
        )
    else:
        placed, count = _place(n, area, **kw)
        if placed is not None:
            return placed
        why = (
            f"placed only {count} of {n} robots in {w:g} m × {h:g} m after "
            f"{max_candidates(n)} random candidates (every pair must start inside the "
            f"safety region X^S of eqs. 10–14, centres at least {min_spacing:g} m apart, "
            "clear of the obstacles)"
        )
    # Grow the area by the share of robots that did not fit, and at least to what N
    # bodies min_spacing (or 2 s) apart need when dropped at random (~1.2·sqrt(N)·d per
    # side at the random packing limit); suggest it only if this seed fills it.
    scale = max(1.25 * math.sqrt(n / max(count, 1)), 1.5 * math.sqrt(n) * pitch / min(w, h))
    bigger = (float(math.ceil(w * scale)), float(math.ceil(h * scale)))
    fits = _place(n, bigger, **kw)[0] is not None
    suggestion = f"e.g. --area {bigger[0]:g},{bigger[1]:g}, " if fits else ""
    raise ConfigError(f"world.area: {why}; use a larger area, {suggestion}or fewer robots")


def most_that_fit(w: float, h: float, spacing: float) -> int:
    """An upper bound on how many points at least ``spacing`` m apart a W × H rectangle
    holds: Oler's inequality, N ≤ (2/√3)·A/d² + P/(2d) + 1 for a convex region of area
    A and perimeter P (the hexagonal packing plus its boundary). A swarm larger than
    this cannot be placed, whatever the seed."""
    if spacing <= 0.0:
        return sys.maxsize
    d = spacing
    return math.floor(2.0 / math.sqrt(3.0) * w * h / d**2 + (w + h) / d + 1.0)


def _place(
    n: int,
    area: tuple[float, float],
    *,
    seed: int,
    radius: float,
    v_max: float,
    a_max: float,
    v_init: tuple[float, float],
    min_spacing: float,
    obstacle_pos: ArrayLike | None,
    obstacle_vel: ArrayLike | None,
    obstacle_radius: ArrayLike | None,
    batch: int | None,
) -> tuple[Placement | None, int]:
    """The placement of :func:`place_robots` (None if it gave up) and how many it placed."""
    w, h = float(area[0]), float(area[1])
    op = _rows(obstacle_pos, 2)
    ov = _rows(obstacle_vel, 2) if obstacle_vel is not None else np.zeros_like(op)
    orad = _rows(obstacle_radius, 1).reshape(-1)
    pos_rng = np.random.default_rng([seed, _STREAM, 1])
    vel_rng = np.random.default_rng([seed, _STREAM, 2])
    checker = _Checker(radius, v_max, a_max, min_spacing, op, ov, orad)
    pos = np.empty((n, 2))
    vel = np.empty((n, 2))
    count = drawn = 0
    limit = max_candidates(n)
    while count < n and drawn < limit:
        b = min(batch or max(64, 2 * (n - count)), limit - drawn)
        cand_p = pos_rng.uniform((0.0, 0.0), (w, h), size=(b, 2))
        cand_v, _ = clip_norm(vel_rng.uniform(v_init[0], v_init[1], size=(b, 2)), np.full(b, v_max))
        drawn += b
        ok = checker.clear_of_obstacles(cand_p, cand_v) & checker.clear_of(
            cand_p, cand_v, pos[:count], vel[:count]
        )
        for k in checker.greedy(cand_p, cand_v, np.flatnonzero(ok))[: n - count]:
            pos[count], vel[count] = cand_p[k], cand_v[k]
            count += 1
    if count < n:
        return None, count
    return Placement(pos=pos, vel=vel, candidates=drawn), count


def _rows(value: ArrayLike | None, width: int) -> FloatArray:
    """``value`` as a float array of ``width`` columns (none: zero rows)."""
    if value is None:
        return np.zeros((0, width))
    return np.asarray(value, dtype=np.float64).reshape(-1, width)


class _Checker:
    """The acceptance test of a candidate (module doc), vectorised over candidates."""

    def __init__(
        self,
        radius: float,
        v_max: float,
        a_max: float,
        min_spacing: float,
        op: FloatArray,
        ov: FloatArray,
        orad: FloatArray,
    ) -> None:
        self.radius, self.v_max, self.a_max = radius, v_max, a_max
        self.spacing = float(min_spacing)
        self.op, self.ov, self.orad = op, ov, orad
        self.ospeed = np.hypot(ov[:, 0], ov[:, 1])
        self.reach = max(unsafe_reach(v_max, v_max, a_max, 2.0 * radius), self.spacing)
        self.otree = cKDTree(op) if op.shape[0] else None
        if self.otree is not None:
            self.oreach = max(
                unsafe_reach(v_max, float(self.ospeed.max()), a_max, radius + float(orad.max())),
                float(orad.max()) + radius + max(self.spacing - 2.0 * radius, 0.0),
            )

    def _pair_ok(
        self, pa: FloatArray, va: FloatArray, pb: FloatArray, vb: FloatArray
    ) -> NDArray[np.bool_]:
        d = np.hypot(*(pb - pa).T)
        ok = d >= self.spacing
        ok[ok] = pairs_inside(
            pa[ok], va[ok], pb[ok], vb[ok], 2.0 * self.radius, self.a_max, 2.0 * self.v_max
        )
        return ok

    def clear_of_obstacles(self, cp: FloatArray, cv: FloatArray) -> NDArray[np.bool_]:
        ok = np.ones(cp.shape[0], dtype=np.bool_)
        if self.otree is None:
            return ok
        sdm = cKDTree(cp).sparse_distance_matrix(self.otree, self.oreach, output_type="ndarray")
        c, o = sdm["i"].astype(np.int64), sdm["j"].astype(np.int64)
        gap = sdm["v"] - self.radius - self.orad[o]
        good = gap >= self.spacing - 2.0 * self.radius
        good[good] = pairs_inside(
            cp[c[good]],
            cv[c[good]],
            self.op[o[good]],
            self.ov[o[good]],
            self.radius + self.orad[o[good]],
            self.a_max,
            self.v_max + self.ospeed[o[good]],
        )
        ok[c[~good]] = False
        return ok

    def clear_of(
        self, cp: FloatArray, cv: FloatArray, pp: FloatArray, pv: FloatArray
    ) -> NDArray[np.bool_]:
        """Candidates whose pair with every placed robot (pp, pv) is acceptable."""
        ok = np.ones(cp.shape[0], dtype=np.bool_)
        if pp.shape[0] == 0:
            return ok
        placed = cKDTree(pp)
        # Cheap first: a candidate too near its nearest placed robot is out (most of them
        # when the area fills up); only the others get the pair test.
        nearest, _ = placed.query(cp, k=1)
        ok &= nearest >= max(self.spacing, 2.0 * self.radius)
        rows = np.flatnonzero(ok)
        sdm = cKDTree(cp[rows]).sparse_distance_matrix(placed, self.reach, output_type="ndarray")
        c, q = rows[sdm["i"].astype(np.int64)], sdm["j"].astype(np.int64)
        ok[c[~self._pair_ok(cp[c], cv[c], pp[q], pv[q])]] = False
        return ok

    def greedy(self, cp: FloatArray, cv: FloatArray, rows: NDArray[np.intp]) -> list[int]:
        """The candidates of ``rows`` (increasing) accepted in order against each other."""
        if rows.size <= 1:
            return rows.tolist()
        sub_p, sub_v = cp[rows], cv[rows]
        pairs = cKDTree(sub_p).query_pairs(self.reach, output_type="ndarray").astype(np.int64)
        earlier: dict[int, list[int]] = {}
        if pairs.size:
            x, y = pairs.min(axis=1), pairs.max(axis=1)
            bad = ~self._pair_ok(sub_p[x], sub_v[x], sub_p[y], sub_v[y])
            for a, b in zip(x[bad].tolist(), y[bad].tolist(), strict=True):
                earlier.setdefault(b, []).append(a)
        taken = np.zeros(rows.size, dtype=np.bool_)
        for k in range(rows.size):
            if not any(taken[a] for a in earlier.get(k, ())):
                taken[k] = True
        return rows[taken].tolist()


def _arrays(items: Sequence[Any], *names: str) -> list[FloatArray]:
    """Each named field of ``items`` (robot or obstacle specs) as one float array:
    (K, 2) for ``pos`` and ``vel`` (also when K = 0), (K,) for the others."""
    out = []
    for name in names:
        arr = np.array([getattr(x, name) for x in items], dtype=float)
        out.append(arr.reshape(-1, 2) if name in ("pos", "vel") else arr)
    return out


def unsafe_starts(cfg: SwarmConfig) -> list[tuple[str, int, int]]:
    """The pairs of ``cfg``'s start (robots must be resolved) outside X^S (world/initial.py)."""
    if not cfg.robots:
        return []
    pos, vel, radius, a_max, v_max = _arrays(cfg.robots, "pos", "vel", "radius", "a_max", "v_max")
    o_pos, o_vel, o_radius = _arrays(cfg.obstacles, "pos", "vel", "radius")
    return unsafe_pairs(pos, vel, radius, a_max, o_pos, o_vel, o_radius, v_max=v_max)


def warn_unsafe_starts(cfg: SwarmConfig) -> list[tuple[str, int, int]]:
    """Log a warning naming the pairs of ``cfg``'s start outside X^S; return them.

    The run goes on: a contact of such a pair is reported as ``started_unsafe`` in
    metrics.json and does not count in ``collisions_from_safe_starts``.
    """
    pairs = unsafe_starts(cfg)
    if pairs:
        _LOG.warning(
            "scenario %s: %d pair(s) start outside the safety region X^S (eqs. 10-14), so "
            "the paper's guarantee does not cover them: %s",
            cfg.name,
            len(pairs),
            listed([f"robot {i}–{kind} {j}" for kind, i, j in pairs]),
        )
    return pairs


def outside_area(cfg: SwarmConfig) -> list[int]:
    """The robots of ``cfg`` that start far outside its area [0, W] × [0, H]: more than
    the area's own size beyond an edge (x < −W or x > 2W, y likewise).

    Only explicit robots can (placed ones are inside); nearer ones are a scenario's
    choice (ring's circle around the origin), far ones most likely a typo."""
    if not cfg.robots:
        return []
    (pos,) = _arrays(cfg.robots, "pos")
    size = np.asarray(cfg.world.area, dtype=float)
    far = ((pos < -size) | (pos > 2.0 * size)).any(axis=1)
    return np.flatnonzero(far).tolist()


def warn_outside_area(cfg: SwarmConfig) -> list[int]:
    """Log a warning naming the robots that start far outside the area (:func:`outside_area`)."""
    far = outside_area(cfg)
    if far:
        w, h = cfg.world.area
        _LOG.warning(
            "scenario %s: %d robot(s) start far outside the area (%g m × %g m, more than "
            "its own size beyond an edge): %s",
            cfg.name,
            len(far),
            w,
            h,
            listed(
                [f"robot {i} at ({cfg.robots[i].pos[0]:g}, {cfg.robots[i].pos[1]:g})" for i in far]
            ),
        )
    return far


def short_sensing(cfg: SwarmConfig) -> list[tuple[int, float, float]]:
    """(robot id, l^s, the l^s it needs) of every robot of ``cfg`` (resolved) whose
    sensing range is shorter than eq. 11 asks (:func:`world.initial.sensing_needed`)."""
    if not cfg.robots:
        return []
    needed = sensing_needed(
        *_arrays(cfg.robots, "v_max", "radius", "a_max"), *_arrays(cfg.obstacles, "vel", "radius")
    )
    return [
        (r.id, r.sense_range, float(need))
        for r, need in zip(cfg.robots, needed.tolist(), strict=True)
        if r.sense_range < need
    ]


def warn_short_sensing(cfg: SwarmConfig) -> list[tuple[int, float, float]]:
    """Log a warning naming the robots of ``cfg`` that sense too short; return them.

    The run goes on (a short l^s is a legitimate thing to study), and metrics.json
    counts them in ``sense_range_short_robots``: the paper's guarantee does not hold
    for them, whatever ``collisions_from_safe_starts`` says.
    """
    short = short_sensing(cfg)
    if short:
        _LOG.warning(
            "scenario %s: %d robot(s) sense less far than the head-on safe distance of "
            "eq. 11 at their largest relative speed, so a pair outside the safety region "
            "can go unseen and the paper's guarantee does not hold: %s",
            cfg.name,
            len(short),
            listed([f"{i} ({have:g} < {need:.2f} m)" for i, have, need in short]),
        )
    return short
