"""Run metrics (SPEC §8), accumulated tick by tick so that memory stays flat.

Positions are in m, velocities in m/s, accelerations in m/s² (navigation frame). Every
key is declared once in world/metric_table.py (docs/metrics.md); the analysis it rests
on (spread, convergence, graphs, gaps) is world/analysis.py, which the figures call too.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from agents.safety import in_safety_region, pair_geometry
from world.analysis import (
    CONVERGENCE_THRESHOLD_MPS,
    convergence_time,
    is_connected,
    live_links,
    logical_links,
    min_obstacle_gap,
    min_robot_gap,
    near_pairs,
    out_degree,
    physical_links,
    realised,
    velocity_spread,
)
from world.initial import KIND_OBSTACLE, sensing_needed, unsafe_pairs
from world.metric_table import COMPUTED_KEYS, DERIVED_KEYS, EXTRA_KEYS, SPEC_KEYS
from world.sensing import per_robot
from world.swept import swept_obstacle_gaps, swept_robot_gaps

__all__ = [
    "COMPUTED_KEYS",
    "EXTRA_KEYS",
    "MAX_COLLISION_RECORDS",
    "MAX_INITIAL_UNSAFE_RECORDS",
    "SPEC_KEYS",
    "MetricsAccumulator",
    "json_ready",
]

#: At most this many contact events are listed in collision_pairs (all are counted).
MAX_COLLISION_RECORDS = 1000

#: At most this many pairs are listed in initial_unsafe_pair_list (all are counted).
MAX_INITIAL_UNSAFE_RECORDS = 100


def json_ready(value: Any) -> Any:
    """Plain JSON data: numpy scalars/arrays to Python, tuples to lists, NaN/±inf to None."""
    if isinstance(value, Mapping):
        return {str(k): json_ready(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_ready(v) for v in value]
    if isinstance(value, np.ndarray):
        return [json_ready(v) for v in value.tolist()]
    if isinstance(value, bool | np.bool_):
        return bool(value)
    if isinstance(value, int | np.integer):
        return int(value)
    if isinstance(value, float | np.floating):
        f = float(value)
        return f if math.isfinite(f) else None
    if value is None or isinstance(value, str):
        return value
    raise ValueError(f"metrics: value {value!r} of type {type(value).__name__} is not JSON data")


def _vectors(name: str, value: ArrayLike, n: int) -> NDArray[np.float64]:
    arr = np.asarray(value, dtype=np.float64)
    if arr.size == 0:
        arr = arr.reshape(0, 2)
    if arr.shape != (n, 2):
        raise ValueError(f"{name}: expected shape ({n}, 2), got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name}: contains non-finite values")
    return arr


def _norms(v: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.hypot(v[:, 0], v[:, 1])


def _ratio(part: int, whole: int) -> float | None:
    """part / whole, None when there is nothing to count."""
    return part / whole if whole else None


class _Growable:
    """Amortised-growth float64 buffer (for the per-tick spread series)."""

    def __init__(self, capacity: int = 256) -> None:
        self._data = np.empty(max(1, capacity), dtype=np.float64)
        self._n = 0

    def append(self, x: float) -> None:
        if self._n == self._data.size:
            self._data = np.concatenate([self._data, np.empty_like(self._data)])
        self._data[self._n] = x
        self._n += 1

    def view(self) -> NDArray[np.float64]:
        return self._data[: self._n].copy()


class MetricsAccumulator:
    """Streams the state of every tick into the SPEC §8 metrics.

    n_robots N; radii, comm_range (l^R), sense_range (l^s) in m, a_max (m/s²), v_max (m/s)
    as (N,) arrays or scalars; obstacle_radius (M,) m; dt the control period ΔT_c (s);
    spread_threshold (m/s) for convergence_time_s. Call :meth:`on_tick` once per tick with the
    state at that tick, :meth:`finish` once with the final state, then :meth:`result`.
    """

    def __init__(
        self,
        n_robots: int,
        radii: ArrayLike,
        comm_range: ArrayLike,
        sense_range: ArrayLike,
        a_max: ArrayLike,
        v_max: ArrayLike,
        obstacle_radius: ArrayLike,
        dt: float,
        spread_threshold: float = CONVERGENCE_THRESHOLD_MPS,
        obstacle_ids: ArrayLike | None = None,
        discovery_s: float = 0.0,
    ) -> None:
        if isinstance(n_robots, bool) or not isinstance(n_robots, int | np.integer):
            raise ValueError(f"n_robots: expected an int, got {n_robots!r}")
        if n_robots < 1:
            raise ValueError(f"n_robots: must be >= 1, got {n_robots}")
        n = self._n = int(n_robots)
        self._radii = per_robot("radii", radii, n, positive=True)
        self._comm = per_robot("comm_range", comm_range, n, positive=True)
        self._sense = per_robot("sense_range", sense_range, n, positive=True)
        self._a_max = per_robot("a_max", a_max, n, positive=True)
        self._v_max = per_robot("v_max", v_max, n, positive=True)
        orad = np.asarray(obstacle_radius, dtype=np.float64).reshape(-1)
        self._m = orad.size
        self._orad = per_robot("obstacle_radius", orad, self._m, positive=False)
        if obstacle_ids is None:
            self._oids = np.arange(self._m, dtype=np.int64)
        else:
            self._oids = np.asarray(obstacle_ids, dtype=np.int64).reshape(-1)
            if self._oids.shape != (self._m,):
                raise ValueError(f"obstacle_ids: expected shape ({self._m},)")
        if not (math.isfinite(dt) and dt > 0.0):
            raise ValueError(f"dt: must be finite and > 0, got {dt}")
        if not (math.isfinite(spread_threshold) and spread_threshold > 0.0):
            raise ValueError(f"spread_threshold: must be finite and > 0, got {spread_threshold}")
        self._dt = float(dt)
        self._threshold = float(spread_threshold)
        if not (math.isfinite(discovery_s) and discovery_s >= 0.0):
            raise ValueError(f"discovery_s: must be finite and >= 0, got {discovery_s}")
        # Before the first beacons arrive no agent has logical neighbours: the logical
        # graph metrics start after this discovery phase (docs/world.md).
        self._discovery_s = float(discovery_s)
        s_max = float(self._radii.max())
        o_max = float(self._orad.max()) if self._m else 0.0
        self._s_max, self._o_max = s_max, o_max
        # One pair query per tick serves contacts, sensing pairs and the physical graph.
        self._r_pairs = max(float(self._sense.max()), float(self._comm.max()), 2.0 * s_max)
        self._r_obst = max(float(self._sense.max()), s_max + o_max)
        self._start_counts()

    def _start_counts(self) -> None:
        """The running totals, all empty before the first tick."""
        self._logical_ticks = 0
        self._graph_ticks = 0  # ticks with a live robot
        self._logical_alive_sum = 0
        self._phys_connected_after = 0
        self._ticks = 0
        self._t_last: float | None = None
        self._finished = False
        self._collisions = 0
        self._collisions_from_safe = 0
        self._collision_pairs: list[dict[str, Any]] = []
        # Pairs of the first state outside X^S (world/initial.py): (kind, i, j index).
        self._initial_unsafe: list[tuple[str, int, int]] | None = None
        self._initial_unsafe_set: set[tuple[str, int, int]] = set()
        # l^s each robot needs by eq. 11 (world/initial.py), once the obstacles' speeds
        # are known (the first state).
        self._sensing_needed: NDArray[np.float64] | None = None
        self._min_gap = math.inf
        # Positions of the last state seen, for the swept check of the step since then.
        self._prev_pos: NDArray[np.float64] | None = None
        self._prev_obs: NDArray[np.float64] | None = None
        self._violations = 0
        self._max_speed = 0.0
        self._max_accel = 0.0
        self._t_series = _Growable()
        self._spread_series = _Growable()
        self._phys_connected = 0
        self._lmst_connected = 0  # realised links
        self._lmst_reported_connected = 0  # links as reported
        self._both_connected = 0
        self._phys_degree_sum = 0
        self._logical_degree_sum = 0
        self._realised_degree_sum = 0
        self._alive_sum = 0
        self._failed_owed = 0  # Σ failed_for_miss: owed commands of robots not live
        self._max_logical_degree = 0

    # -- per tick ------------------------------------------------------------------------

    def on_tick(
        self,
        k: int,
        t: float,
        pos: ArrayLike,
        vel: ArrayLike,
        u_applied: ArrayLike,
        logical: Sequence[set[int]],
        obstacles_pos: ArrayLike,
        obstacles_vel: ArrayLike,
        alive: ArrayLike | None = None,
        *,
        tree: cKDTree | None = None,
        failed_for_miss: int = 0,
    ) -> None:
        """Account for tick k at time t (s): state before the step, u_applied of the step.

        logical[i] is LN_i as reported by robot i's agent (ids of its logical neighbours).
        `tree`, if given, is a cKDTree the caller built over `pos` (to share it).
        `failed_for_miss`: robots failed at this tick for missing its deadline (not in
        `alive`, but the world expected their command: they count in live_robot_ticks).
        """
        if self._finished:
            raise RuntimeError("metrics: on_tick after finish")
        t = float(t)
        if not math.isfinite(t) or (self._t_last is not None and t < self._t_last):
            raise ValueError(f"t: must be finite and non-decreasing, got {t}")
        n = self._n
        p = _vectors("pos", pos, n)
        v = _vectors("vel", vel, n)
        u = _vectors("u_applied", u_applied, n)
        live = self._alive(alive)
        if len(logical) != n:
            raise ValueError(f"logical: expected {n} sets, got {len(logical)}")
        links = logical_links(logical)  # raises on ids out of range, before any counting
        if tree is not None and tree.n != n:
            raise ValueError(f"tree: built over {tree.n} points, expected {n}")

        tree = cKDTree(p) if tree is None else tree
        near = near_pairs(p, self._r_pairs, tree)
        self._geometry(t, p, v, live, obstacles_pos, obstacles_vel, tree, near)
        self._max_accel = max(self._max_accel, float(_norms(u).max()))
        self._record_spread(t, v, live)
        self._graphs(t, p, live, links, near)
        self._failed_owed += int(failed_for_miss)
        self._ticks += 1
        self._t_last = t

    def finish(
        self,
        t_final: float,
        pos: ArrayLike | None = None,
        vel: ArrayLike | None = None,
        obstacles_pos: ArrayLike | None = None,
        obstacles_vel: ArrayLike | None = None,
        alive: ArrayLike | None = None,
    ) -> None:
        """Account for the final state at t_final (after the last step), if given.

        The final state counts for the geometric metrics (contacts, separation, safety
        region, speed) and the velocity spread, not for the graph metrics (there are no
        reported LN_i for it).
        """
        if self._finished:
            raise RuntimeError("metrics: finish called twice")
        t = float(t_final)
        if pos is not None:
            if vel is None:
                raise ValueError("vel: required with pos")
            if not math.isfinite(t) or (self._t_last is not None and t < self._t_last):
                raise ValueError(f"t_final: must be finite and >= the last tick, got {t}")
            p = _vectors("pos", pos, self._n)
            v = _vectors("vel", vel, self._n)
            live = self._alive(alive)
            opos = np.zeros((0, 2)) if obstacles_pos is None else obstacles_pos
            ovel = (
                np.zeros_like(np.asarray(opos, float)) if obstacles_vel is None else obstacles_vel
            )
            tree = cKDTree(p)
            self._geometry(t, p, v, live, opos, ovel, tree, near_pairs(p, self._r_pairs, tree))
            self._record_spread(t, v, live)
        self._finished = True

    # -- pieces --------------------------------------------------------------------------

    def _alive(self, alive: ArrayLike | None) -> NDArray[np.bool_]:
        if alive is None:
            return np.ones(self._n, dtype=np.bool_)
        live = np.asarray(alive, dtype=np.bool_)
        if live.shape != (self._n,):
            raise ValueError(f"alive: expected shape ({self._n},), got {live.shape}")
        return live

    def _record_spread(self, t: float, v: NDArray[np.float64], live: NDArray[np.bool_]) -> None:
        self._t_series.append(t)
        self._spread_series.append(velocity_spread(v, live))

    def _graphs(
        self,
        t: float,
        p: NDArray[np.float64],
        live: NDArray[np.bool_],
        links: NDArray[np.int64],
        near: tuple[NDArray[np.int64], NDArray[np.float64]],
    ) -> None:
        """The physical graph and the logical graph (realised and as reported). A tick
        with no live robot has no graph: it counts for neither (a swarm whose robots all
        died was not "connected" then)."""
        n = self._n
        if not live.any():
            return
        self._graph_ticks += 1
        phys_links = physical_links(p, self._comm, live, near=near)
        phys = is_connected(n, live, phys_links)
        self._phys_connected += phys
        self._alive_sum += int(live.sum())
        self._phys_degree_sum += 2 * int(phys_links.shape[0])
        if t < self._discovery_s:
            return
        reported = links[live_links(links, live)]
        real = reported[realised(p, self._comm, reported)]
        lmst = is_connected(n, live, real)
        self._logical_ticks += 1
        self._logical_alive_sum += int(live.sum())
        self._phys_connected_after += phys
        self._lmst_connected += lmst
        self._lmst_reported_connected += is_connected(n, live, reported)
        self._both_connected += phys and lmst
        # |LN_i| as reported (every entry), and its realised part, over live robots i.
        sizes = out_degree(n, links, live)[live]
        self._logical_degree_sum += int(sizes.sum())
        self._realised_degree_sum += int(out_degree(n, real, live).sum())
        if sizes.size:
            self._max_logical_degree = max(self._max_logical_degree, int(sizes.max()))

    def _geometry(
        self,
        t: float,
        p: NDArray[np.float64],
        v: NDArray[np.float64],
        live: NDArray[np.bool_],
        obstacles_pos: ArrayLike,
        obstacles_vel: ArrayLike,
        tree: cKDTree,
        near: tuple[NDArray[np.int64], NDArray[np.float64]],
    ) -> None:
        """Contacts, separation, safety region and speed of one state.

        ``near``: the robot pairs within ``_r_pairs`` and their distances.
        """
        m = self._m
        op = _vectors("obstacles_pos", obstacles_pos, m)
        ov = _vectors("obstacles_vel", obstacles_vel, m)
        self._max_speed = max(self._max_speed, float(_norms(v).max()))
        if self._initial_unsafe is None:
            self._initial_unsafe = unsafe_pairs(
                p, v, self._radii, self._a_max, op, ov, self._orad, v_max=self._v_max
            )
            self._initial_unsafe_set = set(self._initial_unsafe)
            self._sensing_needed = sensing_needed(
                self._v_max, self._radii, self._a_max, ov, self._orad
            )
        prev = self._prev_pos
        self._robot_contacts(t, p, prev, tree, near)
        self._prev_pos = p.copy()
        obstacle_views = None
        if m:
            obstacle_views = self._obstacle_contacts(t, p, prev, op, tree)
            self._prev_obs = op.copy()
        self._safety_region(p, v, live, op, ov, near, obstacle_views)

    def _robot_contacts(
        self,
        t: float,
        p: NDArray[np.float64],
        prev: NDArray[np.float64] | None,
        tree: cKDTree,
        near: tuple[NDArray[np.int64], NDArray[np.float64]],
    ) -> None:
        """Robot–robot gaps at this state and over the step since ``prev``; contacts."""
        s = self._radii
        pairs, d = near
        a, b = pairs[:, 0], pairs[:, 1]
        gap = d - s[a] - s[b]
        best = min_robot_gap(p, s, tree, near=(self._r_pairs, gap))
        self._min_gap = min(self._min_gap, best)
        if prev is None:
            # The first state: every pair touching now starts a contact.
            touching = gap < 0.0
            self._record_contacts(t, a[touching], b[touching], "robot")
            return
        # The whole step since the last state, not only its ends (world/swept.py). On a
        # straight segment the distance is convex, so a pair touches during one interval
        # of the step: a new contact iff it touches and did not at the step's start.
        # Pairs closer than the best gap so far at some instant: the exact minimum.
        reach = max(self._min_gap, 0.0) if math.isfinite(self._min_gap) else 0.0
        sa, sb, sgap = swept_robot_gaps(prev, p, s, reach=reach, tree=tree)
        if sgap.size:
            self._min_gap = min(self._min_gap, float(sgap.min()))
            start_gap = _norms(prev[sb] - prev[sa]) - s[sa] - s[sb]
            new = (sgap < 0.0) & (start_gap >= 0.0)
            self._record_contacts(t, sa[new], sb[new], "robot")

    def _obstacle_contacts(
        self,
        t: float,
        p: NDArray[np.float64],
        prev: NDArray[np.float64] | None,
        op: NDArray[np.float64],
        tree: cKDTree,
    ) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float64]]:
        """Robot–obstacle gaps and contacts, as for robots; returns the near
        (robot, obstacle, distance) pairs within ``_r_obst``."""
        s = self._radii
        otree = cKDTree(op)
        sdm = tree.sparse_distance_matrix(otree, self._r_obst, output_type="ndarray")
        ri, oj = sdm["i"].astype(np.int64), sdm["j"].astype(np.int64)
        od = _norms(op[oj] - p[ri])
        ogap = od - s[ri] - self._orad[oj]
        best = min_obstacle_gap(p, s, op, self._orad, tree, otree, near=(self._r_obst, ogap))
        self._min_gap = min(self._min_gap, best)
        if prev is None or self._prev_obs is None:
            otouch = ogap < 0.0
            self._record_contacts(t, ri[otouch], oj[otouch], "obstacle")
        else:
            reach = max(self._min_gap, 0.0) if math.isfinite(self._min_gap) else 0.0
            oprev = self._prev_obs
            si, sj, sgap = swept_obstacle_gaps(prev, p, s, oprev, op, self._orad, reach)
            if sgap.size:
                self._min_gap = min(self._min_gap, float(sgap.min()))
                start_gap = _norms(oprev[sj] - prev[si]) - s[si] - self._orad[sj]
                new = (sgap < 0.0) & (start_gap >= 0.0)
                self._record_contacts(t, si[new], sj[new], "obstacle")
        return ri, oj, od

    def _safety_region(
        self,
        p: NDArray[np.float64],
        v: NDArray[np.float64],
        live: NDArray[np.bool_],
        op: NDArray[np.float64],
        ov: NDArray[np.float64],
        near: tuple[NDArray[np.int64], NDArray[np.float64]],
        obstacle_views: tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float64]] | None,
    ) -> None:
        """Pair-ticks outside eq. 10's X^S, per view "robot i senses object j".

        A robot pair counts once if either robot, sensing the other, finds it outside
        X^S. Its two views share dist, range rate and theta bit for bit (swapping i and
        j negates r_ij and v_i − v_j exactly), l and v_max_i + v_max_j; only a_max may
        differ. So each sensed pair is evaluated once, with the a_max of a robot that
        senses the other, and a second time only where both sense each other and their
        a_max differ. All views are evaluated in one vectorised call.
        """
        s, ls, am = self._radii, self._sense, self._a_max
        pairs, d = near
        a, b = pairs[:, 0], pairs[:, 1]
        both = live[a] & live[b]
        a_sees_b = both & (d <= ls[a])
        b_sees_a = both & (d <= ls[b])
        sensed = np.flatnonzero(a_sees_b | b_sees_a)
        i, j, by_a = a[sensed], b[sensed], a_sees_b[sensed]
        twice = np.flatnonzero(by_a & b_sees_a[sensed] & (am[i] != am[j]))
        tgt_p, tgt_v, tgt_s, tgt_vmax = p[j], v[j], s[j], self._v_max[j]
        viewer = i
        if obstacle_views is not None:
            ri, oj, od = obstacle_views
            view_o = live[ri] & (od <= ls[ri])
            seen = oj[view_o]
            viewer = np.concatenate([i, ri[view_o]])
            tgt_p = np.concatenate([tgt_p, op[seen]])
            tgt_v = np.concatenate([tgt_v, ov[seen]])
            tgt_s = np.concatenate([tgt_s, self._orad[seen]])
            tgt_vmax = np.concatenate([tgt_vmax, _norms(ov[seen])])  # obstacles: actual speed
        if viewer.size == 0:
            return
        dist, rate, theta, _ = pair_geometry(p[viewer], v[viewer], tgt_p, tgt_v)
        l_pair, v_rel = s[viewer] + tgt_s, self._v_max[viewer] + tgt_vmax
        a_view = am[viewer]
        a_view[: sensed.size] = np.where(by_a, am[i], am[j])  # a robot that senses the other
        if twice.size:  # and the other one's view, where it differs
            dist, rate, theta, l_pair, v_rel = (
                np.concatenate([x, x[twice]]) for x in (dist, rate, theta, l_pair, v_rel)
            )
            a_view = np.concatenate([a_view, am[j[twice]]])
        safe = in_safety_region(dist, rate, theta, l_pair, a_view, v_rel)
        unsafe = ~np.asarray(safe, dtype=np.bool_)
        unsafe[twice] |= unsafe[viewer.size :]  # a pair is unsafe if either view is
        # Each robot pair once; each obstacle view on its own.
        self._violations += int(np.count_nonzero(unsafe[: viewer.size]))

    def _record_contacts(
        self, t: float, first: NDArray[np.intp], second: NDArray[np.intp], kind: str
    ) -> None:
        """Count contact events that start in the step ending at t (pairs first, second).

        A contact event is a pair whose gap becomes negative; it counts once while it lasts.
        ``started_unsafe``: the pair was outside X^S in the first state (world/initial.py),
        so the paper's guarantee never covered it; the others count in
        collisions_from_safe_starts.
        """
        if first.size == 0:
            return
        self._collisions += int(first.size)
        unsafe = self._initial_unsafe_set
        for i, j in zip(first.tolist(), second.tolist(), strict=True):
            started_unsafe = (kind, i, j) in unsafe
            self._collisions_from_safe += not started_unsafe
            if len(self._collision_pairs) >= MAX_COLLISION_RECORDS:
                continue
            other = int(self._oids[j]) if kind == "obstacle" else j
            self._collision_pairs.append(
                {"t": t, "kind": kind, "i": i, "j": other, "started_unsafe": started_unsafe}
            )

    # -- results -------------------------------------------------------------------------

    @property
    def ticks(self) -> int:
        return self._ticks

    @property
    def collisions(self) -> int:
        """Contact events so far (metrics.json `collisions`, as it stands now)."""
        return self._collisions

    @property
    def min_separation_m(self) -> float:
        """The smallest gap between bodies so far over whole steps, m (inf before any)."""
        return self._min_gap

    def spread_series(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(t (K,) s, velocity spread (K,) m/s) over ticks, plus the final state if given."""
        return self._t_series.view(), self._spread_series.view()

    def _sensing_metrics(self) -> dict[str, Any]:
        needed = self._sensing_needed
        if needed is None or not needed.any():  # before the first state, or a lone robot
            return {"sense_range_needed_m": None, "sense_range_short_robots": 0}
        return {
            "sense_range_needed_m": float(needed.max()),
            "sense_range_short_robots": int(np.count_nonzero(self._sense < needed)),
        }

    def computed(self) -> dict[str, Any]:
        """The metrics this accumulator computes (JSON-ready): COMPUTED_KEYS."""
        t, spread = self.spread_series()
        initial = self._initial_unsafe or []
        logical_ticks, logical_alive = self._logical_ticks, self._logical_alive_sum
        out = {
            "ticks": self._ticks,
            "collisions": self._collisions,
            "collision_pairs": self._collision_pairs,
            "collision_pairs_truncated": self._collisions > len(self._collision_pairs),
            "collisions_from_safe_starts": self._collisions_from_safe,
            "initial_unsafe_pairs": len(initial),
            "initial_unsafe_pair_list": [
                {
                    "kind": kind,
                    "i": i,
                    "j": int(self._oids[j]) if kind == KIND_OBSTACLE else j,
                }
                for kind, i, j in initial[:MAX_INITIAL_UNSAFE_RECORDS]
            ],
            **self._sensing_metrics(),
            "min_separation_m": self._min_gap,
            "safety_region_violations": self._violations,
            "max_speed": self._max_speed,
            "max_accel": self._max_accel,
            "velocity_spread_initial": float(spread[0]) if spread.size else None,
            "velocity_spread_final": float(spread[-1]) if spread.size else None,
            "velocity_spread_threshold": self._threshold,
            "convergence_time_s": convergence_time(t, spread, self._threshold),
            "discovery_s": self._discovery_s,
            "physical_connected_fraction": _ratio(self._phys_connected, self._graph_ticks),
            "lmst_connected_fraction": _ratio(self._lmst_connected, logical_ticks),
            "lmst_connected_fraction_reported": _ratio(
                self._lmst_reported_connected, logical_ticks
            ),
            "lmst_connected_when_physical": _ratio(
                self._both_connected, self._phys_connected_after
            ),
            "live_robot_ticks": self._alive_sum + self._failed_owed,
            "mean_physical_degree": _ratio(self._phys_degree_sum, self._alive_sum),
            "mean_logical_degree": _ratio(self._logical_degree_sum, logical_alive),
            "mean_logical_degree_realised": _ratio(self._realised_degree_sum, logical_alive),
            "max_logical_degree": self._max_logical_degree,
        }
        return json_ready(out)

    def result(self, extra: Mapping[str, Any]) -> dict[str, Any]:
        """metrics.json content: the computed metrics plus `extra` from the caller.

        extra must hold every key of EXTRA_KEYS (the SPEC keys of the run counters and
        the run record, wall_s and bad_messages: world/metric_table.py) and may add more;
        it may not redefine a computed key. Raises ValueError otherwise.
        """
        missing = [k for k in EXTRA_KEYS if k not in extra]
        if missing:
            raise ValueError(f"extra: missing metrics {missing}")
        clash = sorted(k for k in extra if k in COMPUTED_KEYS or k in DERIVED_KEYS)
        if clash:
            raise ValueError(f"extra: keys {clash} are computed by MetricsAccumulator")
        out = {**self.computed(), **json_ready(dict(extra))}
        # DERIVED_KEYS: ratios of the counters in extra to this accumulator's counts.
        misses, owed = int(extra["deadline_misses"]), int(out["live_robot_ticks"])
        out["deadline_miss_fraction"] = _ratio(misses, owed)
        return dict(sorted(out.items()))
