"""On-board sensing (paper Definition 3): what each robot sees within its sensing range l^s_i.

Robot i senses every other live robot and every obstacle whose centre is within l^s_i of its
own centre (||r_j − r_i|| <= l^s_i, navigation frame, m). Spatial queries use cKDTree.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

__all__ = [
    "KIND_OBSTACLE",
    "KIND_ROBOT",
    "SensedArrays",
    "SensedBatch",
    "Sensors",
    "per_robot",
    "sense",
]

KIND_ROBOT = "robot"
KIND_OBSTACLE = "obstacle"
_KIND_DTYPE = "<U8"


@dataclass(frozen=True)
class SensedArrays:
    """What one robot senses: K objects sorted by (kind, id), i.e. obstacles first.

    ids (K,) int64 (robot id, or obstacle id as given); kinds (K,) str ("robot"/"obstacle");
    pos (K, 2) m; vel (K, 2) m/s; radius (K,) m.
    """

    ids: NDArray[np.int64]
    kinds: NDArray[np.str_]
    pos: NDArray[np.float64]
    vel: NDArray[np.float64]
    radius: NDArray[np.float64]

    def __len__(self) -> int:
        return int(self.ids.size)


def _vectors(name: str, value: ArrayLike, n: int | None) -> NDArray[np.float64]:
    arr = np.asarray(value, dtype=np.float64)
    if arr.size == 0:
        arr = arr.reshape(0, 2)
    if arr.ndim != 2 or arr.shape[1] != 2 or (n is not None and arr.shape[0] != n):
        want = "(N, 2)" if n is None else f"({n}, 2)"
        raise ValueError(f"{name}: expected shape {want}, got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name}: contains non-finite values")
    return arr


def per_robot(name: str, value: ArrayLike, n: int, positive: bool) -> NDArray[np.float64]:
    """``value`` as ``n`` finite float64s (a scalar is broadcast), each > 0 if
    ``positive`` else >= 0; a ValueError naming ``name`` otherwise."""
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    if arr.shape != (n,):
        raise ValueError(f"{name}: expected shape ({n},), got {arr.shape}")
    if not np.isfinite(arr).all() or (arr < 0.0).any() or (positive and (arr == 0.0).any()):
        raise ValueError(f"{name}: must be finite and {'> 0' if positive else '>= 0'}")
    return arr


def _pair_distance(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    diff = b - a
    return np.hypot(diff[:, 0], diff[:, 1])


def _margin(r: float) -> float:
    """Query radius slightly above r; the exact `<=` test is applied afterwards."""
    return r * (1.0 + 1e-9) + 1e-12


def sense(
    positions: ArrayLike,
    velocities: ArrayLike,
    radii: ArrayLike,
    sense_range: ArrayLike,
    obstacles_pos: ArrayLike,
    obstacles_vel: ArrayLike,
    obstacles_radius: ArrayLike,
    alive: ArrayLike | None = None,
    obstacle_ids: ArrayLike | None = None,
) -> list[SensedArrays]:
    """Sensed sets of all N robots (list index = robot id).

    positions, velocities (N, 2) m, m/s; radii, sense_range (N,) m; obstacles_pos,
    obstacles_vel (M, 2); obstacles_radius (M,) m; alive (N,) bool or None (all alive);
    obstacle_ids (M,) int or None (0..M-1). Dead robots are sensed by nobody and sense
    nothing (their set is empty). A robot never senses itself.
    """
    pos = _vectors("positions", positions, None)
    n = pos.shape[0]
    vel = _vectors("velocities", velocities, n)
    rad = per_robot("radii", radii, n, positive=False)
    rng_s = per_robot("sense_range", sense_range, n, positive=True)
    opos = _vectors("obstacles_pos", obstacles_pos, None)
    m = opos.shape[0]
    ovel = _vectors("obstacles_vel", obstacles_vel, m)
    orad = per_robot("obstacles_radius", obstacles_radius, m, positive=False)
    live = _alive(alive, n)
    oids = _obstacle_ids(obstacle_ids, m)
    if n == 0:
        return []
    return _sense(pos, vel, rad, rng_s, opos, ovel, orad, live, oids, None).split()


@dataclass(frozen=True)
class SensedBatch:
    """What every robot senses, in flat arrays: robot i's objects are rows start[i]:start[i+1].

    Each robot's rows are sorted as in its :class:`SensedArrays` (by kind, then id). start (N+1,)
    int; ids (K,) int64; is_robot (K,) bool (False: obstacle); pos (K, 2) m; vel (K, 2) m/s;
    radius (K,) m.
    """

    start: NDArray[np.intp]
    ids: NDArray[np.int64]
    is_robot: NDArray[np.bool_]
    pos: NDArray[np.float64]
    vel: NDArray[np.float64]
    radius: NDArray[np.float64]

    def kind_names(self) -> list[str]:
        """(K,) KIND_ROBOT / KIND_OBSTACLE per row, as Python strings."""
        if self.is_robot.all():
            return [KIND_ROBOT] * self.is_robot.size  # no obstacles in sight (the usual case)
        return [KIND_ROBOT if r else KIND_OBSTACLE for r in self.is_robot.tolist()]

    def split(self) -> list[SensedArrays]:
        """One SensedArrays (own copies of the arrays) per robot."""
        kinds = np.where(self.is_robot, KIND_ROBOT, KIND_OBSTACLE).astype(_KIND_DTYPE)
        bounds = self.start.tolist()
        out: list[SensedArrays] = []
        for lo, hi in itertools.pairwise(bounds):
            out.append(
                SensedArrays(
                    ids=self.ids[lo:hi].copy(),
                    kinds=kinds[lo:hi].copy(),
                    pos=self.pos[lo:hi].copy(),
                    vel=self.vel[lo:hi].copy(),
                    radius=self.radius[lo:hi].copy(),
                )
            )
        return out


class Sensors:
    """The on-board sensors of N robots, and the M obstacles they can see.

    For a caller that senses every tick (the world): the per-robot radii s_i and ranges
    l^s_i (N,) m, obstacle radii (M,) m and obstacle ids (M,) are checked once here, and
    :meth:`sense_all` checks only what moves. Same results as :func:`sense`.
    """

    def __init__(
        self,
        radii: ArrayLike,
        sense_range: ArrayLike,
        obstacles_radius: ArrayLike,
        obstacle_ids: ArrayLike | None = None,
    ) -> None:
        rad = np.asarray(radii, dtype=np.float64)
        if rad.ndim != 1:
            raise ValueError(f"radii: expected shape (N,), got {rad.shape}")
        self.n = rad.shape[0]
        self._rad = per_robot("radii", rad, self.n, positive=False)
        self._range = per_robot("sense_range", sense_range, self.n, positive=True)
        orad = np.asarray(obstacles_radius, dtype=np.float64).reshape(-1)
        self.m = orad.shape[0]
        self._orad = per_robot("obstacles_radius", orad, self.m, positive=False)
        self._oids = _obstacle_ids(obstacle_ids, self.m)

    def sense_all(
        self,
        positions: ArrayLike,
        velocities: ArrayLike,
        obstacles_pos: ArrayLike,
        obstacles_vel: ArrayLike,
        alive: ArrayLike | None = None,
        tree: cKDTree | None = None,
    ) -> SensedBatch:
        """What every robot senses: positions, velocities (N, 2), obstacles (M, 2) (m, m/s).

        `tree`, if given, is a cKDTree the caller built over `positions` (to share it).
        """
        pos = _vectors("positions", positions, self.n)
        vel = _vectors("velocities", velocities, self.n)
        opos = _vectors("obstacles_pos", obstacles_pos, self.m)
        ovel = _vectors("obstacles_vel", obstacles_vel, self.m)
        live = None if alive is None else _alive(alive, self.n)
        if tree is not None and tree.n != self.n:
            raise ValueError(f"tree: built over {tree.n} points, expected {self.n}")
        args = (self._rad, self._range, opos, ovel, self._orad, live, self._oids, tree)
        return _sense(pos, vel, *args)


def _alive(alive: ArrayLike | None, n: int) -> NDArray[np.bool_]:
    live = np.ones(n, dtype=np.bool_) if alive is None else np.asarray(alive, dtype=np.bool_)
    if live.shape != (n,):
        raise ValueError(f"alive: expected shape ({n},), got {live.shape}")
    return live


def _obstacle_ids(obstacle_ids: ArrayLike | None, m: int) -> NDArray[np.int64]:
    if obstacle_ids is None:
        return np.arange(m, dtype=np.int64)
    oids = np.asarray(obstacle_ids, dtype=np.int64).reshape(-1)
    if oids.shape != (m,):
        raise ValueError(f"obstacle_ids: expected shape ({m},), got {oids.shape}")
    if np.unique(oids).size != m:
        raise ValueError("obstacle_ids: ids must be unique")
    return oids


def _sense(
    pos: NDArray[np.float64],
    vel: NDArray[np.float64],
    rad: NDArray[np.float64],
    rng_s: NDArray[np.float64],
    opos: NDArray[np.float64],
    ovel: NDArray[np.float64],
    orad: NDArray[np.float64],
    live: NDArray[np.bool_] | None,
    oids: NDArray[np.int64],
    tree: cKDTree | None,
) -> SensedBatch:
    """The sensed objects of every robot, from checked arrays (see :func:`sense`).

    live None: every robot is alive.
    """
    n, m = pos.shape[0], opos.shape[0]
    if n == 0:
        empty = np.zeros(0)
        return SensedBatch(
            np.zeros(1, np.intp), np.zeros(0, np.int64), np.zeros(0, np.bool_),
            empty.reshape(0, 2), empty.reshape(0, 2), empty,
        )  # fmt: skip

    # Robot-robot: unordered candidate pairs, both directions, exact per-observer range.
    if tree is None:
        tree = cKDTree(pos)
    r_max = float(rng_s.max())
    pairs = tree.query_pairs(_margin(r_max), output_type="ndarray").astype(np.int64)
    a, b = pairs[:, 0], pairs[:, 1]
    d = _pair_distance(pos[a], pos[b])  # hypot(r_b − r_a): bit for bit the same both ways
    a_sees, b_sees = d <= rng_s[a], d <= rng_s[b]
    if live is not None:
        both = live[a] & live[b]
        a_sees &= both
        b_sees &= both
    obs_i = np.concatenate([a[a_sees], b[b_sees]])
    tgt_j = np.concatenate([b[a_sees], a[b_sees]])

    # Robot-obstacle.
    if m > 0:
        otree = cKDTree(opos)
        sdm = tree.sparse_distance_matrix(otree, _margin(r_max), output_type="ndarray")
        oi = sdm["i"].astype(np.int64)
        oj = sdm["j"].astype(np.int64)
        od = _pair_distance(pos[oi], opos[oj])
        ok_o = od <= rng_s[oi]
        if live is not None:
            ok_o &= live[oi]
        oi, oj = oi[ok_o], oj[ok_o]
        # Sort every observer's hits by (kind, id): "obstacle" < "robot".
        observer = np.concatenate([oi, obs_i])
        is_robot = np.concatenate([np.zeros(oi.size, np.bool_), np.ones(obs_i.size, np.bool_)])
        index = np.concatenate([oj, tgt_j])  # obstacle row or robot id
        ident = np.concatenate([oids[oj], tgt_j])
        order = np.lexsort((ident, is_robot, observer))
        observer, is_robot, index = observer[order], is_robot[order], index[order]
        ident = ident[order]
        # One lookup table: rows 0..M-1 are obstacles, rows M..M+N-1 robots.
        row = np.where(is_robot, m + index, index)
        all_pos = np.concatenate([opos, pos])[row]
        all_vel = np.concatenate([ovel, vel])[row]
        all_rad = np.concatenate([orad, rad])[row]
    else:
        # Robots only (the usual case): the same order, by (observer, id), from one sort of
        # unique integer keys.
        key = obs_i * n + tgt_j
        key.sort()
        observer, ident = np.divmod(key, n)
        is_robot = np.ones(ident.size, np.bool_)
        all_pos, all_vel, all_rad = pos[ident], vel[ident], rad[ident]

    start = np.searchsorted(observer, np.arange(n + 1)).astype(np.intp)
    return SensedBatch(start, ident, is_robot, all_pos, all_vel, all_rad)
