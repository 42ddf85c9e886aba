"""The trajectory file (trajectory.npz) the figures are drawn from, and the JSON-lines event log.

trajectory.npz arrays (K samples, N robots, M obstacles, E logical edges), all SI units in
the navigation frame:
  t (K,) float64 s; k (K,) int64 tick index; pos, vel, u (K, N, 2) float64 m, m/s, m/s²;
  alive (K, N) bool; logical_edges (E, 3) int32 rows (sample, i, j) meaning j ∈ LN_i;
  obstacle_pos (K, M, 2) float64 m; radius, comm_range, sense_range (N,) float64 m;
  obstacle_radius (M,) float64 m; beacons_in_range, beacons_delivered, beacons_lost (K,) int64.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import zipfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["EventLog", "Recorder", "Trajectory", "load_trajectory", "plain_data"]

_STATIC = ("radius", "comm_range", "sense_range", "obstacle_radius")
#: zlib level of trajectory.npz. numpy's savez_compressed uses 6; at 1 the default run's
#: file is 1 % larger (0.846 against 0.838 MB) and written 3x faster (21 against 70 ms,
#: best of 3; 1000 robots for 20 s at 0.5 s: 2.12 against 2.01 MB, 54 against 150 ms).
#: The world writes it after the last tick while the command waits, and in a profile of
#: the default run the write took ~0.23 s of the world's shutdown.
NPZ_LEVEL = 1


def _save_npz(fh: Any, arrays: dict[str, NDArray[Any]]) -> None:
    """``np.savez_compressed(fh, **arrays)`` at zlib level :data:`NPZ_LEVEL`: the same
    members (``<name>.npy``, deflated, zip64), read back by ``np.load`` alike."""
    with zipfile.ZipFile(
        fh, mode="w", compression=zipfile.ZIP_DEFLATED, compresslevel=NPZ_LEVEL, allowZip64=True
    ) as zf:
        for name, value in arrays.items():
            with zf.open(f"{name}.npy", "w", force_zip64=True) as member:
                np.lib.format.write_array(member, np.asanyarray(value), allow_pickle=False)


class _Buffer:
    """Growable array along axis 0 with amortised doubling."""

    def __init__(self, shape: tuple[int, ...], dtype: Any, capacity: int) -> None:
        self._data = np.zeros((max(1, capacity), *shape), dtype=dtype)
        self._n = 0

    def _reserve(self, extra: int) -> None:
        need = self._n + extra
        if need > self._data.shape[0]:
            size = max(need, 2 * self._data.shape[0])
            grown = np.zeros((size, *self._data.shape[1:]), dtype=self._data.dtype)
            grown[: self._n] = self._data[: self._n]
            self._data = grown

    def append(self, row: ArrayLike) -> None:
        self._reserve(1)
        self._data[self._n] = row
        self._n += 1

    def extend(self, rows: NDArray[Any]) -> None:
        self._reserve(rows.shape[0])
        self._data[self._n : self._n + rows.shape[0]] = rows
        self._n += rows.shape[0]

    def array(self) -> NDArray[Any]:
        return self._data[: self._n].copy()

    def __len__(self) -> int:
        return self._n


def _static(name: str, value: ArrayLike | None, size: int) -> NDArray[np.float64] | None:
    if value is None:
        return None
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 0:
        arr = np.full(size, float(arr))
    if arr.shape != (size,) or not np.isfinite(arr).all():
        raise ValueError(f"{name}: expected ({size},) finite values, got shape {arr.shape}")
    return arr


class Recorder:
    """Collects one sample per call of :meth:`record`, writes trajectory.npz with :meth:`save`.

    Static per-robot arrays (radius, comm_range, sense_range in m) and obstacle_radius (M,)
    may be given here or to save(); save() raises ValueError if one is still missing.
    """

    def __init__(
        self,
        n_robots: int,
        n_obstacles: int,
        capacity_hint: int = 1024,
        radius: ArrayLike | None = None,
        comm_range: ArrayLike | None = None,
        sense_range: ArrayLike | None = None,
        obstacle_radius: ArrayLike | None = None,
    ) -> None:
        if n_robots < 1:
            raise ValueError(f"n_robots: must be >= 1, got {n_robots}")
        if n_obstacles < 0:
            raise ValueError(f"n_obstacles: must be >= 0, got {n_obstacles}")
        if capacity_hint < 1:
            raise ValueError(f"capacity_hint: must be >= 1, got {capacity_hint}")
        n, m, cap = int(n_robots), int(n_obstacles), int(capacity_hint)
        self._n, self._m = n, m
        self._t = _Buffer((), np.float64, cap)
        self._k = _Buffer((), np.int64, cap)
        self._pos = _Buffer((n, 2), np.float64, cap)
        self._vel = _Buffer((n, 2), np.float64, cap)
        self._u = _Buffer((n, 2), np.float64, cap)
        self._alive = _Buffer((n,), np.bool_, cap)
        self._opos = _Buffer((m, 2), np.float64, cap)
        self._edges = _Buffer((3,), np.int32, cap * n)
        self._counters = _Buffer((3,), np.int64, cap)
        self._static: dict[str, NDArray[np.float64] | None] = {
            "radius": _static("radius", radius, n),
            "comm_range": _static("comm_range", comm_range, n),
            "sense_range": _static("sense_range", sense_range, n),
            "obstacle_radius": _static("obstacle_radius", obstacle_radius, m),
        }

    def __len__(self) -> int:
        return len(self._t)

    def record(
        self,
        k: int,
        t: float,
        pos: ArrayLike,
        vel: ArrayLike,
        u: ArrayLike,
        logical: Sequence[set[int]],
        obstacles_pos: ArrayLike,
        alive: ArrayLike | None,
        beacons_in_range: int,
        beacons_delivered: int,
        beacons_lost: int,
    ) -> None:
        """Append one sample: tick k at time t (s), state (N, 2) arrays, LN_i per robot,
        obstacle positions (M, 2), alive (N,) (None = all) and the beacon counters of the
        sample (beacons in range / delivered / lost since the previous sample)."""
        n, m = self._n, self._m
        arrays = {
            "pos": np.asarray(pos, dtype=np.float64),
            "vel": np.asarray(vel, dtype=np.float64),
            "u": np.asarray(u, dtype=np.float64),
        }
        for name, arr in arrays.items():
            if arr.shape != (n, 2):
                raise ValueError(f"{name}: expected shape ({n}, 2), got {arr.shape}")
        opos = np.asarray(obstacles_pos, dtype=np.float64).reshape(-1, 2)
        if opos.shape != (m, 2):
            raise ValueError(f"obstacles_pos: expected shape ({m}, 2), got {opos.shape}")
        live = np.ones(n, np.bool_) if alive is None else np.asarray(alive, dtype=np.bool_)
        if live.shape != (n,):
            raise ValueError(f"alive: expected shape ({n},), got {live.shape}")
        if len(logical) != n:
            raise ValueError(f"logical: expected {n} sets, got {len(logical)}")
        t_f = float(t)
        if not math.isfinite(t_f):
            raise ValueError(f"t: must be finite, got {t}")

        sample = len(self._t)
        sizes = np.fromiter((len(s) for s in logical), dtype=np.int64, count=n)
        total = int(sizes.sum())
        if total:
            src = np.repeat(np.arange(n, dtype=np.int32), sizes)
            dst = np.fromiter(
                itertools.chain.from_iterable(sorted(s) for s in logical), np.int64, count=total
            )
            if dst.min() < 0 or dst.max() >= n:
                raise ValueError(f"logical: neighbour ids must be in [0, {n})")
            rows = np.empty((total, 3), dtype=np.int32)
            rows[:, 0] = sample
            rows[:, 1] = src
            rows[:, 2] = dst
            self._edges.extend(rows)

        self._t.append(t_f)
        self._k.append(int(k))
        self._pos.append(arrays["pos"])
        self._vel.append(arrays["vel"])
        self._u.append(arrays["u"])
        self._alive.append(live)
        self._opos.append(opos)
        self._counters.append((int(beacons_in_range), int(beacons_delivered), int(beacons_lost)))

    def save(
        self,
        path: str | os.PathLike[str],
        radius: ArrayLike | None = None,
        comm_range: ArrayLike | None = None,
        sense_range: ArrayLike | None = None,
        obstacle_radius: ArrayLike | None = None,
    ) -> Path:
        """Write the npz (compressed); static arrays given here override the constructor's."""
        given = {
            "radius": _static("radius", radius, self._n),
            "comm_range": _static("comm_range", comm_range, self._n),
            "sense_range": _static("sense_range", sense_range, self._n),
            "obstacle_radius": _static("obstacle_radius", obstacle_radius, self._m),
        }
        static: dict[str, NDArray[np.float64]] = {}
        for name in _STATIC:
            value = given[name] if given[name] is not None else self._static[name]
            if value is None:
                raise ValueError(f"{name}: not given to Recorder() nor to save()")
            static[name] = value
        counters = self._counters.array().reshape(-1, 3)
        out = Path(path)
        tmp = out.with_name(out.name + ".tmp")
        arrays: dict[str, Any] = {
            "t": self._t.array(),
            "k": self._k.array(),
            "pos": self._pos.array(),
            "vel": self._vel.array(),
            "u": self._u.array(),
            "alive": self._alive.array(),
            "logical_edges": self._edges.array().reshape(-1, 3),
            "obstacle_pos": self._opos.array(),
            "beacons_in_range": counters[:, 0].copy(),
            "beacons_delivered": counters[:, 1].copy(),
            "beacons_lost": counters[:, 2].copy(),
            **static,
        }
        with open(tmp, "wb") as fh:
            _save_npz(fh, arrays)
        os.replace(tmp, out)
        return out


@dataclass(frozen=True)
class Trajectory:
    """A loaded trajectory.npz (see the module docstring for shapes and units)."""

    t: NDArray[np.float64]
    k: NDArray[np.int64]
    pos: NDArray[np.float64]
    vel: NDArray[np.float64]
    u: NDArray[np.float64]
    alive: NDArray[np.bool_]
    logical_edges: NDArray[np.int32]
    obstacle_pos: NDArray[np.float64]
    radius: NDArray[np.float64]
    comm_range: NDArray[np.float64]
    sense_range: NDArray[np.float64]
    obstacle_radius: NDArray[np.float64]
    beacons_in_range: NDArray[np.int64]
    beacons_delivered: NDArray[np.int64]
    beacons_lost: NDArray[np.int64]

    @property
    def n_samples(self) -> int:
        return int(self.t.size)

    @property
    def n_robots(self) -> int:
        return int(self.radius.size)

    def logical_at(self, sample: int) -> list[set[int]]:
        """LN_i of every robot at sample index `sample` (negative indices count from the end)."""
        k = self.n_samples
        if not -k <= sample < k:
            raise IndexError(f"sample {sample} out of range for {k} samples")
        sample %= k
        col = self.logical_edges[:, 0]
        lo, hi = np.searchsorted(col, [sample, sample + 1])
        out: list[set[int]] = [set() for _ in range(self.n_robots)]
        for i, j in self.logical_edges[lo:hi, 1:].tolist():
            out[i].add(j)
        return out


def load_trajectory(path: str | os.PathLike[str]) -> Trajectory:
    """Read a trajectory.npz written by :meth:`Recorder.save`."""
    with np.load(path, allow_pickle=False) as data:
        names = set(data.files)
        wanted = [f for f in Trajectory.__dataclass_fields__ if f != "k"]
        missing = sorted(set(wanted) - names)
        if missing:
            raise ValueError(f"{path}: not a trajectory file, missing arrays {missing}")
        arrays = {name: data[name] for name in wanted}
        k = data["k"] if "k" in names else np.arange(arrays["t"].size, dtype=np.int64)
    return Trajectory(k=k, **arrays)


class EventLog:
    """JSON-lines event log: one object {"t": s, "kind": ..., **fields} per line.

    Every line is flushed to the OS as written, so a crash loses nothing already logged.
    ``mirror(t, kind, fields)``, if given, is also called with every event, ``fields``
    being the line's object without t and kind (the streamed recording uses it,
    world/recording.py). :meth:`set_mirror` attaches one later and replays to it the
    lines this log wrote before. Usable as a context manager.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        mirror: Callable[[float, str, dict[str, Any]], None] | None = None,
    ) -> None:
        self._path = Path(path)
        self._fh: TextIO | None = open(self._path, "a", encoding="utf-8")  # noqa: SIM115
        self._start = self._fh.tell()  # where this log's own lines begin (append mode)
        self.mirror = mirror

    @property
    def path(self) -> Path:
        return self._path

    def log(self, t: float, kind: str, **fields: Any) -> None:
        if self._fh is None:
            raise ValueError(f"{self._path}: event log is closed")
        if not isinstance(kind, str) or not kind:
            raise ValueError(f"kind: expected a non-empty string, got {kind!r}")
        record = plain_data({"t": float(t), "kind": kind, **fields})
        self._fh.write(json.dumps(record, allow_nan=False) + "\n")
        self._fh.flush()
        if self.mirror is not None:
            self.mirror(record.pop("t"), record.pop("kind"), record)

    def set_mirror(self, mirror: Callable[[float, str, dict[str, Any]], None]) -> None:
        """Mirror every event from now on, after replaying those this log wrote so far
        (read back from its own lines of the file, so nothing is kept in memory)."""
        if self._fh is None:
            raise ValueError(f"{self._path}: event log is closed")
        end = self._fh.tell()  # byte offsets: the lines are ASCII (json.dumps' default)
        with open(self._path, "rb") as fh:
            fh.seek(self._start)
            mine = fh.read(end - self._start).decode("utf-8")
        for line in mine.splitlines():
            record = json.loads(line)
            mirror(record.pop("t"), record.pop("kind"), record)
        self.mirror = mirror

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None

    def __enter__(self) -> EventLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def plain_data(value: Any) -> Any:
    """JSON data for the event log: numpy to Python, sets sorted, NaN/inf to None, else repr."""
    if isinstance(value, dict):
        return {str(k): plain_data(v) for k, v in value.items()}
    if isinstance(value, set | frozenset):
        return [plain_data(v) for v in sorted(value)]
    if isinstance(value, list | tuple):
        return [plain_data(v) for v in value]
    if isinstance(value, np.ndarray):
        return plain_data(value.tolist())
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if value is None or isinstance(value, bool | int | str):
        return value
    if isinstance(value, Path):
        return str(value)
    return repr(value)


def read_event_log(
    path: Path, on_bad: Callable[[int, str], None] | None = None
) -> list[dict[str, Any]]:
    """The lines of an events.jsonl ([] without the file). A last line cut short by a
    crash is left out; any other line that is not a JSON object with a finite time 't' is a
    ValueError naming it, or, given ``on_bad``, reported as ``on_bad(line_no, why)`` and
    left out. A file that cannot be read is a ValueError."""
    if not path.is_file():
        return []
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: cannot read ({exc})") from exc
    lines = text.split("\n")
    out: list[dict[str, Any]] = []
    for no, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            obj = json.loads(line)
        except json.JSONDecodeError as exc:
            if no == len(lines):  # no newline after it: the write was cut short
                break
            why = f" is not JSON ({exc})"
        else:
            t = obj.get("t") if isinstance(obj, dict) else None
            if isinstance(t, int | float) and math.isfinite(t):  # json reads NaN, Infinity
                out.append(obj)
                continue
            why = ": expected an object with a time 't' (a finite number)"
        if on_bad is None:
            raise ValueError(f"{path}: line {no}{why}")
        on_bad(no, why.lstrip(": "))
    return out
