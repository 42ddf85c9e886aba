"""Figures for a run directory (the paper's Figs. 7, 8, 9 plus degree, loss and
separation plots) and for a study table.

Units throughout: positions in m in the navigation frame (x east, y north),
velocities in m/s, times in s. Robot ids are row indices of the recorded arrays.

matplotlib and scipy are imported lazily inside the functions so that importing
this module costs an agent nothing; figures are drawn on ``matplotlib.figure.Figure``
with the Agg canvas, so no global pyplot state is touched.

Every time plot of a run shades the intervals of its events (:func:`event_intervals`:
the scenario's ``[[events]]`` from config.json, the injections, agent failures and
transport outages of events.jsonl) and labels them.

Public API: :func:`make_run_figures`, :func:`make_study_figures`, :func:`event_intervals`,
:func:`make_compare_figures` (runs overlaid, `swarm compare`).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import subprocess
import sys
import warnings
import zipfile
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

# The study figures live in deploy/study_report.py, with the study's tables and report;
# _cases and make_study_figures are re-exported here.
from deploy.study_report import _cases, make_study_figures, new_figure, save_figure  # noqa: F401
from world import analysis, metric_table
from world.recorder import read_event_log

log = logging.getLogger("swarm.figures")

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = [
    "EVENT_KINDS",
    "LMST_DEGREE_BOUND",
    "STUDY_METRICS",
    "EventInterval",
    "event_intervals",
    "make_compare_figures",
    "make_run_figures",
    "make_study_figures",
    "read_event_log",
    "run_series",
]

LMST_DEGREE_BOUND = 6
"""Proposition 1 of the paper: deg(R_i) <= 6 in the LMST topology G_0."""

STUDY_METRICS: dict[str, str] = {
    name: metric_table.metric(name).title for name in metric_table.STUDY_PLOTS
}
"""Study metric column -> axis label with unit, in plotting order (world/metric_table.py)."""

_ARRAYS = (
    "t",
    "pos",
    "vel",
    "u",
    "alive",
    "logical_edges",
    "obstacle_pos",
    "radius",
    "comm_range",
    "sense_range",
    "obstacle_radius",
    "beacons_in_range",
    "beacons_delivered",
    "beacons_lost",
)
_MAX_PLOTTED_SAMPLES = 2000  # trajectories / velocity lines are decimated beyond this
_MAX_DEGREE_SAMPLES = 800  # physical degree is evaluated on at most this many samples
_MAX_LABELLED_ROBOTS = 60  # beyond this, robot ids are not written on the plots


# --------------------------------------------------------------------------- loading


@dataclass(frozen=True)
class _Run:
    """A validated run: K samples, N robots, M obstacles, E logical edges."""

    t: np.ndarray  # (K,) s, strictly increasing
    pos: np.ndarray  # (K, N, 2) m
    vel: np.ndarray  # (K, N, 2) m/s
    u: np.ndarray  # (K, N, 2) m/s^2
    alive: np.ndarray  # (K, N) bool
    edges: np.ndarray  # (E, 3) int64 rows (k, i, j), sorted by k: j in LN_i at sample k
    edge_start: np.ndarray  # (K + 1,) edges of sample k are edges[edge_start[k]:edge_start[k+1]]
    obstacle_pos: np.ndarray  # (K, M, 2) m
    radius: np.ndarray  # (N,) m
    comm_range: np.ndarray  # (N,) m
    sense_range: np.ndarray  # (N,) m
    obstacle_radius: np.ndarray  # (M,) m
    in_range: np.ndarray  # (K,) beacons in range during sample k
    delivered: np.ndarray  # (K,)
    lost: np.ndarray  # (K,)
    metrics: dict[str, Any]  # metrics.json, {} if absent
    events: tuple[EventInterval, ...] = ()  # config.json's events + events.jsonl, clipped

    @property
    def n_samples(self) -> int:
        return int(self.t.shape[0])

    @property
    def n_robots(self) -> int:
        return int(self.pos.shape[1])

    @property
    def n_obstacles(self) -> int:
        return int(self.obstacle_radius.shape[0])

    def links_at(self, k: int) -> np.ndarray:
        """Logical links (i, j), j in LN_i, of sample k as recorded, shape (e, 2)."""
        return self.edges[self.edge_start[k] : self.edge_start[k + 1], 1:]

    def edges_at(self, k: int) -> np.ndarray:
        """Logical links (i, j) of sample k between robots alive at k, shape (e, 2)."""
        e = self.links_at(k)
        return e[analysis.live_links(e, self.alive[k])]


def _count(n: int, noun: str) -> str:
    """``n`` and ``noun``, plural unless n is 1: "1 robot", "30 robots"."""
    return f"{n} {noun}" if n == 1 else f"{n} {noun}s"


def _require_shape(name: str, arr: np.ndarray, shape: tuple[int | None, ...]) -> None:
    ok = arr.ndim == len(shape) and all(
        want is None or got == want for got, want in zip(arr.shape, shape, strict=True)
    )
    if not ok:
        want_txt = "(" + ", ".join("?" if w is None else str(w) for w in shape) + ")"
        raise ValueError(
            f"trajectory.npz: array {name!r} has shape {arr.shape}, expected {want_txt}"
        )


def _require_kind(name: str, arr: np.ndarray, kinds: str) -> None:
    if arr.dtype.kind not in kinds:
        raise ValueError(
            f"trajectory.npz: array {name!r} has dtype {arr.dtype}, expected kind {kinds!r}"
        )


def _require_finite(name: str, arr: np.ndarray, mask: np.ndarray | None = None) -> None:
    bad = ~np.isfinite(arr)
    if mask is not None:
        bad &= mask
    if bad.any():
        first = tuple(int(v) for v in np.argwhere(bad)[0])
        raise ValueError(f"trajectory.npz: array {name!r} is not finite at index {first}")


def _require_positive(name: str, arr: np.ndarray, allow_zero: bool = False) -> None:
    _require_finite(name, arr)
    bad = arr < 0 if allow_zero else arr <= 0
    if bad.any():
        relation = ">= 0" if allow_zero else "> 0"
        raise ValueError(f"trajectory.npz: array {name!r} must be {relation}, got {arr[bad][0]!r}")


def _load(run_dir: Path) -> _Run:
    """Read and validate ``trajectory.npz`` and ``metrics.json`` of a run directory.

    Raises FileNotFoundError if there is no trajectory.npz and ValueError, naming the
    offending array, field or file, for anything malformed. Positions and velocities
    of robots that are not alive may be NaN; they are never drawn.
    """
    run_dir = Path(run_dir)
    raw = _read_npz(run_dir / "trajectory.npz")
    t = _check_time(raw["t"])
    alive, motion = _check_motion(raw, t.shape[0])
    per_robot = _check_per_robot(raw, alive.shape[1])
    obstacle_pos, obstacle_radius = _check_obstacles(raw, t.shape[0])
    edges, edge_start = _check_edges(raw["logical_edges"], t.shape[0], alive.shape[1])
    counters = _check_counters(raw, t.shape[0])
    events = _load_events(run_dir, t, alive.shape[1])
    return _Run(
        t=t,
        pos=motion["pos"],
        vel=motion["vel"],
        u=motion["u"],
        alive=alive,
        edges=edges,
        edge_start=edge_start,
        obstacle_pos=obstacle_pos,
        radius=per_robot["radius"],
        comm_range=per_robot["comm_range"],
        sense_range=per_robot["sense_range"],
        obstacle_radius=obstacle_radius,
        in_range=counters["beacons_in_range"],
        delivered=counters["beacons_delivered"],
        lost=counters["beacons_lost"],
        metrics=_load_metrics(run_dir / "metrics.json"),
        events=events,
    )


def _read_npz(npz_path: Path) -> dict[str, np.ndarray]:
    """Every array of :data:`_ARRAYS` from the archive (all missing ones are named)."""
    if not npz_path.is_file():
        raise FileNotFoundError(f"no trajectory.npz in run directory {npz_path.parent}")
    try:
        npz = np.load(npz_path, allow_pickle=False)
    except (OSError, EOFError, ValueError, zipfile.BadZipFile) as exc:
        raise ValueError(f"{npz_path}: cannot read as .npz ({exc})") from exc
    with npz:
        if not hasattr(npz, "files"):
            raise ValueError(f"{npz_path}: is a single .npy array, not an .npz archive")
        missing = [name for name in _ARRAYS if name not in npz.files]
        if missing:
            raise ValueError(
                f"{npz_path}: missing array(s) {', '.join(missing)}; expected {', '.join(_ARRAYS)}"
            )
        raw = {}
        for name in _ARRAYS:
            try:
                raw[name] = np.asarray(npz[name])
            except (OSError, ValueError, zipfile.BadZipFile) as exc:
                raise ValueError(f"{npz_path}: cannot read array {name!r} ({exc})") from exc
    return raw


def _check_time(t: np.ndarray) -> np.ndarray:
    """(K,) float64 s, K >= 1, finite and strictly increasing."""
    _require_kind("t", t, "fiu")
    if t.ndim != 1 or t.shape[0] < 1:
        raise ValueError(
            f"trajectory.npz: array 't' must have shape (K,) with K >= 1, got {t.shape}"
        )
    t = t.astype(np.float64)
    _require_finite("t", t)
    if t.shape[0] > 1 and not np.all(np.diff(t) > 0):
        raise ValueError("trajectory.npz: array 't' must be strictly increasing")
    return t


def _check_motion(raw: dict[str, np.ndarray], k_n: int) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """alive (K, N) bool and pos, vel, u (K, N, 2) float64, finite where alive."""
    pos = raw["pos"]
    _require_kind("pos", pos, "fiu")
    if pos.ndim != 3 or pos.shape[0] != k_n or pos.shape[2] != 2 or pos.shape[1] < 1:
        raise ValueError(
            f"trajectory.npz: array 'pos' has shape {pos.shape}, expected ({k_n}, N, 2), N >= 1"
        )
    n = pos.shape[1]
    alive = raw["alive"]
    _require_shape("alive", alive, (k_n, n))
    if alive.dtype.kind == "b" or (alive.dtype.kind in "iu" and np.isin(alive, (0, 1)).all()):
        alive = alive.astype(bool)
    else:
        raise ValueError(
            f"trajectory.npz: array 'alive' must be bool (or 0/1), got dtype {alive.dtype}"
        )
    if not alive.any():
        raise ValueError("trajectory.npz: array 'alive' is all False: no robot to plot")
    mask3 = np.repeat(alive[:, :, None], 2, axis=2)
    motion = {}
    for name in ("pos", "vel", "u"):
        arr = raw[name]
        _require_kind(name, arr, "fiu")
        _require_shape(name, arr, (k_n, n, 2))
        arr = arr.astype(np.float64)
        _require_finite(name, arr, mask3)
        motion[name] = arr
    return alive, motion


def _check_per_robot(raw: dict[str, np.ndarray], n: int) -> dict[str, np.ndarray]:
    """radius, comm_range, sense_range (N,) m, all > 0."""
    out = {}
    for name in ("radius", "comm_range", "sense_range"):
        arr = raw[name]
        _require_kind(name, arr, "fiu")
        _require_shape(name, arr, (n,))
        arr = arr.astype(np.float64)
        _require_positive(name, arr)
        out[name] = arr
    return out


def _check_obstacles(raw: dict[str, np.ndarray], k_n: int) -> tuple[np.ndarray, np.ndarray]:
    """obstacle_pos (K, M, 2) m, finite, and obstacle_radius (M,) m, > 0."""
    obstacle_radius = raw["obstacle_radius"]
    _require_kind("obstacle_radius", obstacle_radius, "fiu")
    if obstacle_radius.ndim != 1:
        raise ValueError(
            f"trajectory.npz: array 'obstacle_radius' has shape {obstacle_radius.shape}, "
            "expected (M,)"
        )
    obstacle_radius = obstacle_radius.astype(np.float64)
    _require_positive("obstacle_radius", obstacle_radius)
    m = obstacle_radius.shape[0]
    obstacle_pos = raw["obstacle_pos"]
    _require_kind("obstacle_pos", obstacle_pos, "fiu")
    if obstacle_pos.size == 0 and m == 0:
        obstacle_pos = np.zeros((k_n, 0, 2))
    _require_shape("obstacle_pos", obstacle_pos, (k_n, m, 2))
    obstacle_pos = obstacle_pos.astype(np.float64)
    _require_finite("obstacle_pos", obstacle_pos)
    return obstacle_pos, obstacle_radius


def _check_edges(edges: np.ndarray, k_n: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    """logical_edges as (E, 3) int64 rows (k, i, j) sorted by k, and where each sample's
    rows start (K + 1,)."""
    _require_kind("logical_edges", edges, "iu")
    if edges.size == 0:
        edges = np.zeros((0, 3), dtype=np.int64)
    _require_shape("logical_edges", edges, (None, 3))
    edges = edges.astype(np.int64)
    if edges.shape[0]:
        k_col, i_col, j_col = edges.T
        if k_col.min() < 0 or k_col.max() >= k_n:
            raise ValueError(
                f"trajectory.npz: array 'logical_edges' has a sample index outside [0, {k_n})"
            )
        if min(i_col.min(), j_col.min()) < 0 or max(i_col.max(), j_col.max()) >= n:
            raise ValueError(
                f"trajectory.npz: array 'logical_edges' has a robot id outside [0, {n})"
            )
        if np.any(i_col == j_col):
            raise ValueError("trajectory.npz: array 'logical_edges' has a self-loop (i == j)")
        edges = edges[np.argsort(k_col, kind="stable")]
    return edges, np.searchsorted(edges[:, 0], np.arange(k_n + 1), side="left")


def _check_counters(raw: dict[str, np.ndarray], k_n: int) -> dict[str, np.ndarray]:
    """beacons_in_range, beacons_delivered, beacons_lost (K,) int64 counts >= 0."""
    counters = {}
    for name in ("beacons_in_range", "beacons_delivered", "beacons_lost"):
        arr = raw[name]
        _require_kind(name, arr, "iu")
        _require_shape(name, arr, (k_n,))
        arr = arr.astype(np.int64)
        _require_positive(name, arr, allow_zero=True)
        counters[name] = arr
    return counters


def _load_metrics(path: Path) -> dict[str, Any]:
    if not path.is_file():
        return {}
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from exc
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a JSON object, got {type(data).__name__}")
    return data


# --------------------------------------------------------------------------- events

#: Event kinds on the time plots: (colour, what the shading means).
EVENT_KINDS: dict[str, tuple[str, str]] = {
    "blackout": ("0.25", "radios dead (robots or a region)"),
    "partition": ("tab:purple", "links between groups cut"),
    "channel_change": ("tab:cyan", "a new channel model from then on"),
    "kill": ("tab:brown", "a robot killed (until its restart)"),
    "restart": ("tab:brown", "a robot restarted"),
    "agent_failed": ("tab:pink", "an agent failed (until it restarted)"),
    "agent_exit": ("tab:pink", "an agent process ended"),
    "agent_restarted": ("tab:pink", "an agent came back"),
    "transport_outage": ("tab:olive", "the world without its router"),
    "deadline_miss": ("goldenrod", "commands late for their tick"),
}


@dataclass(frozen=True)
class EventInterval:
    """One event of a run on the time axis: from ``start`` to ``end`` (s, simulation
    time; ``end == start`` for an instant, a channel change), its ``label`` for the
    plots and its ``kind`` (a key of :data:`EVENT_KINDS`)."""

    start: float
    end: float
    label: str
    kind: str

    @property
    def instant(self) -> bool:
        return self.end <= self.start


def event_intervals(
    config_events: Sequence[Mapping[str, Any]],
    log: Sequence[Mapping[str, Any]],
    t_end: float,
    *,
    n_robots: int | None = None,
    merge_within_s: float = 1.0,
    channel: Mapping[str, Any] | None = None,
) -> list[EventInterval]:
    """The events of a run as intervals on its time axis, sorted by start.

    ``config_events``: the scenario's ``[[events]]`` tables (config.json's ``events``),
    their channel changes patches over ``channel`` (config.json's, None: the default);
    ``log``: the lines of events.jsonl (:func:`read_event_log`); ``t_end`` (s): the end
    of the run, where events still in force end and after which none starts. Blackouts
    and partitions last [t_start, t_end); a kill lasts until the robot's restart; a
    channel change is an instant. Injections (``inject`` lines) are the same events from
    their ``t_effect``, ``for`` seconds or to the end. Agent failures last until the
    agent's restart (``agent_restarted``), an ``agent_exit`` without a failure of that
    robot within ``merge_within_s`` is an instant, transport outages last until
    ``transport_restored``, and deadline misses closer than ``merge_within_s`` form one
    interval. ``event`` lines (the world applying a scheduled or injected event) add
    nothing: the schedule already has them. ValueError for an event table or an
    injection that is not valid (world/events.py, world/inject.py).
    """
    from world.channel import ChannelConfig
    from world.events import resolve_events

    base = ChannelConfig.from_dict(channel) if channel is not None else None
    timed: list[tuple[Any, bool]] = [(e, False) for e in resolve_events(config_events, None, base)]
    n = n_robots if n_robots is not None else 1 << 30
    for line in log:
        if line.get("kind") == "inject":
            t_effect = float(line.get("t_effect", line["t"]))
            try:
                timed.append((_injected_event(line, t_effect, n, base), True))
            except ValueError as exc:
                raise ValueError(f"events.jsonl: injection at t = {t_effect:g} s: {exc}") from exc
    out = _schedule_intervals(timed, t_end)
    out += _fault_intervals(log, t_end, merge_within_s)
    return sorted(
        (iv for iv in out if iv.start <= t_end),
        key=lambda iv: (iv.start, iv.end, iv.kind, iv.label),
    )


def _injected_event(line: Mapping[str, Any], t_effect: float, n: int, base: Any) -> Any:
    """The event of an ``inject`` line: a channel injection with the complete channel the
    world applied (its ``channel``; a line written before it was logged is read as a patch
    over the run's channel), any other one from its document."""
    from world.events import ChannelChange
    from world.inject import injection_to_event

    doc = line.get("event", {})
    if "channel" in line and isinstance(doc, Mapping) and doc.get("type") == "channel":
        # Not the patch over the run's channel: an injection before it may have changed it.
        return ChannelChange(t=t_effect, channel=line["channel"])
    return injection_to_event(doc, t_effect, n, channel=base)


def _schedule_intervals(timed: list[tuple[Any, bool]], t_end: float) -> list[EventInterval]:
    """Intervals of the scheduled and injected events (world.events objects)."""
    from world.events import Blackout, ChannelChange, Kill, Partition, Restart
    from world.inject import format_ids

    out: list[EventInterval] = []
    lives: dict[int, list[tuple[float, bool, bool]]] = {}  # robot -> (t, is kill, injected)
    for ev, injected in timed:
        tag = "injected " if injected else ""
        if isinstance(ev, Blackout):
            what = [f"robots {format_ids(ev.robots)}"] if ev.robots else []
            if ev.region is not None:
                x0, y0, x1, y1 = ev.region
                what.append(f"[{x0:g}, {x1:g}]×[{y0:g}, {y1:g}] m")
            label = f"{tag}blackout {' + '.join(what)}"
            out.append(EventInterval(ev.t_start, min(ev.t_end, t_end), label, "blackout"))
        elif isinstance(ev, Partition):
            groups = " | ".join(format_ids(g) for g in ev.groups)
            label = f"{tag}partition {groups}"
            out.append(EventInterval(ev.t_start, min(ev.t_end, t_end), label, "partition"))
        elif isinstance(ev, ChannelChange):
            cfg = ev.config
            params = " ".join(f"{k}={v:g}" for k, v in cfg.loss.params().items())
            label = f"{tag}channel → {cfg.loss.name} {params}".rstrip()
            out.append(EventInterval(ev.t, ev.t, label, "channel_change"))
        elif isinstance(ev, Kill | Restart):
            lives.setdefault(ev.robot, []).append((ev.t, isinstance(ev, Kill), injected))
    for robot, life in lives.items():
        life.sort()
        killed: tuple[float, bool] | None = None
        for t, is_kill, injected in life:
            tag = "injected " if injected else ""
            if is_kill:
                killed = (t, injected)
            elif killed is not None:
                t_kill, was_injected = killed
                label = f"{'injected ' if was_injected else ''}kill robot {robot} → restart"
                out.append(EventInterval(t_kill, min(t, t_end), label, "kill"))
                killed = None
            else:
                out.append(EventInterval(t, t, f"{tag}restart robot {robot}", "restart"))
        if killed is not None:
            t_kill, was_injected = killed
            label = f"{'injected ' if was_injected else ''}kill robot {robot}"
            out.append(EventInterval(t_kill, max(t_kill, t_end), label, "kill"))
    return out


def _fault_intervals(
    log: Sequence[Mapping[str, Any]], t_end: float, merge_within_s: float
) -> list[EventInterval]:
    """Intervals of agent failures, agent exits, transport outages and deadline misses."""
    out: list[EventInterval] = []
    failed: dict[int, float] = {}  # robot -> since when
    failures: list[tuple[int, float]] = []
    outage: float | None = None
    misses: list[tuple[float, float, int]] = []  # (first, last, count)
    lines = sorted(log, key=lambda line: float(line["t"]))  # stable: file order at ties
    for line in lines:
        kind, t = line.get("kind"), float(line["t"])
        if kind == "agent_failed":
            robot = int(line.get("robot", -1))
            failed.setdefault(robot, t)
            failures.append((robot, t))
        elif kind == "agent_restarted":
            robot = int(line.get("robot", -1))
            if robot in failed:
                since = failed.pop(robot)
                label = f"agent {robot} failed → restarted"
                out.append(EventInterval(since, min(t, t_end), label, "agent_failed"))
            else:
                out.append(EventInterval(t, t, f"agent {robot} restarted", "agent_restarted"))
        elif kind == "transport_outage":
            outage = t if outage is None else outage
        elif kind == "transport_restored" and outage is not None:
            lasted = line.get("outage_s")
            wall = f" ({lasted:.1f} s wall)" if isinstance(lasted, int | float) else ""
            out.append(
                EventInterval(outage, min(t, t_end), f"transport outage{wall}", "transport_outage")
            )
            outage = None
        elif kind == "deadline_miss":
            if misses and t - misses[-1][1] <= merge_within_s:
                first, _last, count = misses[-1]
                misses[-1] = (first, t, count + 1)
            else:
                misses.append((t, t, 1))
    for robot, since in failed.items():
        out.append(EventInterval(since, max(since, t_end), f"agent {robot} failed", "agent_failed"))
    if outage is not None:
        end = max(outage, t_end)
        out.append(EventInterval(outage, end, "transport outage", "transport_outage"))
    for first, last, count in misses:
        label = "deadline miss" if count == 1 else f"deadline misses ×{count}"
        out.append(EventInterval(first, last, label, "deadline_miss"))
    for line in lines:
        if line.get("kind") != "agent_exit":
            continue
        robot, t = int(line.get("robot", -1)), float(line["t"])
        if any(r == robot and abs(tf - t) <= merge_within_s for r, tf in failures):
            continue  # the failure it caused says it
        reason = str(line.get("reason", "")) or f"status {line.get('status')}"
        out.append(EventInterval(t, t, f"agent {robot} exited ({reason})", "agent_exit"))
    return out


def _load_events(run_dir: Path, t: np.ndarray, n_robots: int) -> tuple[EventInterval, ...]:
    """The run's event intervals from config.json and events.jsonl (none without them),
    clipped to the run's time span [t_0, t_end]. A line of events.jsonl that is not an
    event or has a field that is wrong, or a file that cannot be read, is warned about
    and left out: the shading annotates the figures, it never keeps them from being
    drawn (a bad event table of config.json is still a ValueError)."""
    config: dict[str, Any] = {}
    path = run_dir / "config.json"
    if path.is_file():
        config = _load_metrics(path)  # the same checks: a JSON object
    events = config.get("events", [])
    if not isinstance(events, list):
        raise ValueError(f"{path}: 'events' must be a list of tables")
    channel = config.get("channel")
    if channel is not None and not isinstance(channel, Mapping):
        raise ValueError(f"{path}: 'channel' must be a table")
    dt = float(np.median(np.diff(t))) if t.shape[0] > 1 else 1.0
    lines = _lenient_event_log(run_dir / "events.jsonl")
    t0, t1 = float(t[0]), float(t[-1])

    def intervals(log: Sequence[Mapping[str, Any]]) -> list[EventInterval]:
        return event_intervals(
            events, log, t1, n_robots=n_robots, merge_within_s=2.0 * dt, channel=channel
        )

    try:
        found = intervals(lines)
    except (ValueError, TypeError, KeyError):  # a line with a bad field (or the config's)
        found = intervals([line for line in lines if _drawable(line, t1, n_robots, channel)])
    out = []
    for iv in found:
        if iv.end < t0:
            continue
        out.append(dataclasses.replace(iv, start=max(iv.start, t0)) if iv.start < t0 else iv)
    return tuple(out)


def _drawable(
    line: Mapping[str, Any], t_end: float, n_robots: int, channel: Mapping[str, Any] | None
) -> bool:
    """Whether an events.jsonl line makes an interval (warned about and False if one of
    its fields is wrong: an injection that is not valid, a robot that is no number)."""
    try:
        event_intervals([], [line], t_end, n_robots=n_robots, channel=channel)
    except (ValueError, TypeError, KeyError) as exc:
        log.warning(
            "events.jsonl: %s line at t = %s not shaded (%s)", line.get("kind"), line.get("t"), exc
        )
        return False
    return True


def _lenient_event_log(path: Path) -> list[dict[str, Any]]:
    """read_event_log, each bad line (or an unreadable file) warned about and left out."""
    try:
        return read_event_log(
            path, on_bad=lambda no, why: log.warning("%s: line %d %s, not shaded", path, no, why)
        )
    except ValueError as exc:
        log.warning("%s; no event shaded", exc)
        return []


# --------------------------------------------------------------------------- analysis
# Per-sample series of the definitions in world/analysis.py, which the metrics use too:
# these functions only choose the samples and robots, they define nothing themselves.


def _bodies(run: _Run, k: int) -> np.ndarray:
    """Robots with a known position at sample k: live ones, and dead ones whose body is
    recorded (it still moves and can be hit, as for min_separation_m)."""
    return np.flatnonzero(np.isfinite(run.pos[k]).all(axis=1))


def _separation(run: _Run) -> tuple[np.ndarray, np.ndarray]:
    """Min gap robot-robot and robot-obstacle per sample, (K,) each, m; NaN = no pair."""
    rr = np.full(run.n_samples, np.nan)
    ro = np.full(run.n_samples, np.nan)
    for k in range(run.n_samples):
        idx = _bodies(run, k)
        p, s = run.pos[k, idx], run.radius[idx]
        rr[k] = analysis.min_robot_gap(p, s)
        ro[k] = analysis.min_obstacle_gap(p, s, run.obstacle_pos[k], run.obstacle_radius)
    rr[~np.isfinite(rr)] = np.nan
    ro[~np.isfinite(ro)] = np.nan
    return rr, ro


def _step_separation(run: _Run, rr: np.ndarray, ro: np.ndarray) -> np.ndarray:
    """Min gap during each step k → k+1 (K−1,), m: eq. 16 moves bodies in straight
    lines between samples, so the closest approach inside a step has a closed form
    (world/swept.py; the same rule as `collisions` and `min_separation_m`)."""
    from world.swept import swept_obstacle_gaps, swept_robot_gaps

    out = np.full(max(run.n_samples - 1, 0), np.nan)
    for k in range(run.n_samples - 1):
        ends = np.nanmin([rr[k], rr[k + 1], ro[k], ro[k + 1], np.inf])
        reach = max(float(ends), 0.0) if np.isfinite(ends) else 0.0
        idx = np.intersect1d(_bodies(run, k), _bodies(run, k + 1))
        best = float(ends)
        if idx.size >= 2:
            _, _, gap = swept_robot_gaps(
                run.pos[k, idx], run.pos[k + 1, idx], run.radius[idx], reach=reach
            )
            best = min(best, float(gap.min(initial=np.inf)))
        if idx.size and run.n_obstacles:
            _, _, gap = swept_obstacle_gaps(
                run.pos[k, idx],
                run.pos[k + 1, idx],
                run.radius[idx],
                run.obstacle_pos[k],
                run.obstacle_pos[k + 1],
                run.obstacle_radius,
                reach=reach,
            )
            best = min(best, float(gap.min(initial=np.inf)))
        out[k] = best if np.isfinite(best) else np.nan
    return out


def _spread(run: _Run) -> np.ndarray:
    """Velocity spread per sample, (K,) m/s (world.analysis.velocity_spread)."""
    return analysis.spread_series(run.vel, run.alive)


def _logical_degree(run: _Run) -> tuple[np.ndarray, np.ndarray]:
    """Mean and max |LN_i| as reported over the live robots per sample, (K,) each
    (NaN and 0 where no robot is alive), as mean/max_logical_degree count it."""
    mean = np.full(run.n_samples, np.nan)
    peak = np.zeros(run.n_samples)
    for k in range(run.n_samples):
        live = run.alive[k]
        deg = analysis.out_degree(run.n_robots, run.links_at(k), live)[live]
        if deg.size:
            mean[k], peak[k] = deg.mean(), deg.max()
    return mean, peak


def _physical_links(run: _Run, k: int) -> np.ndarray:
    """The physical graph at sample k (world.analysis.physical_links), (E, 2)."""
    return analysis.physical_links(run.pos[k], run.comm_range, run.alive[k])


def _physical_degree(run: _Run) -> tuple[np.ndarray, np.ndarray]:
    """Sample indices used (decimated) and mean physical degree there."""
    ks = _decimate(run.n_samples, _MAX_DEGREE_SAMPLES)
    mean = np.full(ks.shape[0], np.nan)
    for out_i, k in enumerate(ks):
        n_alive = int(run.alive[k].sum())
        if n_alive:
            mean[out_i] = 2.0 * _physical_links(run, k).shape[0] / n_alive
    return ks, mean


def _lmst_components(run: _Run, k: int) -> tuple[int, int]:
    """Components of the logical graph at sample k on realised links (in range, as
    lmst_connected_fraction counts them) and on the links as reported."""
    links = run.edges_at(k)
    real = links[analysis.realised(run.pos[k], run.comm_range, links)]
    n, alive = run.n_robots, run.alive[k]
    return analysis.components(n, alive, real), analysis.components(n, alive, links)


def _decimate(k_n: int, max_samples: int) -> np.ndarray:
    """At most ~max_samples evenly strided sample indices, always keeping the last."""
    stride = max(1, math.ceil(k_n / max_samples))
    ks = np.arange(0, k_n, stride)
    if ks[-1] != k_n - 1:
        ks = np.append(ks, k_n - 1)
    return ks


def _nearest_samples(t: np.ndarray, times: Sequence[float]) -> list[int]:
    """Distinct sample indices nearest to the given times (clipped to the run), in order."""
    out: list[int] = []
    for time in times:
        k = int(np.argmin(np.abs(t - float(np.clip(time, t[0], t[-1])))))
        if k not in out:
            out.append(k)
    return out


# --------------------------------------------------------------------------- drawing


def _robot_colours(n: int) -> np.ndarray:
    from matplotlib import colormaps

    return colormaps["turbo"](np.linspace(0.05, 0.95, max(n, 1)))[:n]


def _time_axis(ax: Axes, t: np.ndarray) -> None:
    """x limits = the run's time span (s); a one-sample run gets a 1 s window."""
    lo, hi = float(t[0]), float(t[-1])
    ax.set_xlim(lo, hi) if hi > lo else ax.set_xlim(lo - 0.5, lo + 0.5)


def _draw_events(axes: Sequence[Axes], run: _Run) -> None:
    """Shade each event interval of the run on every time axis (a dashed line for an
    instant) and label them on the first axis. Call after the x limits are set."""
    if not run.events:
        return
    for ax in axes:
        for iv in run.events:
            colour = EVENT_KINDS.get(iv.kind, ("0.5", ""))[0]
            if iv.instant:
                ax.axvline(iv.start, color=colour, ls=(0, (4, 2)), lw=1.1, alpha=0.9, zorder=0.8)
            else:
                ax.axvspan(iv.start, iv.end, color=colour, alpha=0.18, lw=0, zorder=0)
    _label_events(axes[0], run.events)


_EVENT_LABEL_PT = 7.0  # font size of the event labels
_EVENT_LANES = 5  # label rows at the top of the axis before they share one


def _label_events(ax: Axes, events: Sequence[EventInterval]) -> None:
    """Write each event's label at its start along the top of ``ax``, in rows so that
    labels do not overlap (their width estimated from the text length)."""
    from matplotlib.transforms import blended_transform_factory

    lo, hi = ax.get_xlim()
    fig = ax.get_figure()
    assert fig is not None
    width_pt = max(ax.get_position().width * fig.get_figwidth() * 72.0, 1.0)
    per_char = (hi - lo) * 0.6 * _EVENT_LABEL_PT / width_pt  # data units per character
    trans = blended_transform_factory(ax.transData, ax.transAxes)
    lanes: list[float] = []  # where the last label of each row ends (data x)
    for iv in events:
        need = per_char * (len(iv.label) + 2)
        x = max(lo, min(iv.start, hi - need))
        free = [r for r, end in enumerate(lanes) if end <= x]
        if free:
            row = free[0]
        elif len(lanes) < _EVENT_LANES:
            lanes.append(-math.inf)
            row = len(lanes) - 1
        else:
            row = int(np.argmin(lanes))
        lanes[row] = x + need
        ax.text(
            x,
            0.985 - 0.075 * row,
            iv.label,
            transform=trans,
            fontsize=_EVENT_LABEL_PT,
            va="top",
            ha="left",
            color=EVENT_KINDS.get(iv.kind, ("0.3", ""))[0],
            bbox={"boxstyle": "square,pad=0.15", "fc": "white", "ec": "none", "alpha": 0.75},
            zorder=5,
            clip_on=True,
        )


def _set_limits(ax: Axes, points: np.ndarray, pad: float) -> None:
    """Equal-aspect limits around points (n, 2) m with a margin of pad m."""
    lo, hi = points.min(axis=0) - pad, points.max(axis=0) + pad
    # Autoscale to exactly [lo, hi] and let the equal aspect widen one axis as needed
    # (fixed set_xlim/set_ylim would fight the aspect and get overridden anyway).
    ax.dataLim.set_points(np.array([lo, hi]))
    ax.ignore_existing_data_limits = False
    ax.set_xmargin(0.0)
    ax.set_ymargin(0.0)
    ax.autoscale(enable=True)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(True, alpha=0.25)


def _draw_robots(ax: Axes, run: _Run, k: int, filled: bool = True) -> None:
    idx = np.flatnonzero(run.alive[k])
    p = run.pos[k, idx]
    colours = _robot_colours(run.n_robots)[idx].tolist()
    ax.scatter(
        p[:, 0],
        p[:, 1],
        s=float(np.clip(28.0 * math.sqrt(30.0 / max(idx.size, 1)), 8.0, 28.0)),
        facecolors=colours if filled else "white",
        edgecolors="black" if filled else colours,
        linewidths=0.6 if filled else 1.4,
        zorder=3,
    )
    dead = np.flatnonzero(~run.alive[k] & np.isfinite(run.pos[k]).all(axis=1))
    if dead.size:
        ax.scatter(run.pos[k, dead, 0], run.pos[k, dead, 1], marker="x", c="0.5", s=24, zorder=3)
    if run.n_robots <= _MAX_LABELLED_ROBOTS:
        for i, (x, y) in zip(idx, p, strict=True):
            ax.annotate(
                str(i), (x, y), xytext=(3, 3), textcoords="offset points", fontsize=6, zorder=4
            )


def _draw_obstacles(ax: Axes, run: _Run, k: int, alpha: float = 0.8) -> None:
    from matplotlib.collections import EllipseCollection

    if not run.n_obstacles:
        return
    d = 2.0 * run.obstacle_radius
    ax.add_collection(
        EllipseCollection(
            d,
            d,
            np.zeros_like(d),
            units="xy",
            offsets=run.obstacle_pos[k],
            offset_transform=ax.transData,
            facecolors="0.35",
            edgecolors="black",
            alpha=alpha,
            zorder=2,
        )
    )


def _draw_links(ax: Axes, p: np.ndarray, pairs: np.ndarray, **style: Any) -> None:
    from matplotlib.collections import LineCollection

    if pairs.shape[0]:
        ax.add_collection(LineCollection(p[pairs], **style))


def _draw_lmst(ax: Axes, run: _Run, k: int) -> tuple[int, int, tuple[int, int]]:
    """Draw the logical edges of sample k: solid i<->j, dashed one-way i->j.

    Returns (undirected links, one-way links, components: realised and as reported).
    """
    edges = run.edges_at(k)
    n = run.n_robots
    code = np.minimum(edges[:, 0], edges[:, 1]) * n + np.maximum(edges[:, 0], edges[:, 1])
    uniq, counts = np.unique(code, return_counts=True)
    links = np.stack([uniq // n, uniq % n], axis=1) if uniq.size else np.zeros((0, 2), np.int64)
    mutual, one_way = links[counts >= 2], links[counts == 1]
    _draw_links(ax, run.pos[k], mutual, colors="tab:blue", linewidths=1.6, zorder=1)
    _draw_links(
        ax, run.pos[k], one_way, colors="tab:orange", linewidths=1.3, linestyles="--", zorder=1
    )
    return int(links.shape[0]), int(one_way.shape[0]), _lmst_components(run, k)


def _lmst_handles() -> list[Any]:
    from matplotlib.lines import Line2D

    return [
        Line2D(
            [],
            [],
            color="tab:blue",
            lw=1.6,
            label=r"$i \leftrightarrow j$: $j \in LN_i$ and $i \in LN_j$",
        ),
        Line2D(
            [],
            [],
            color="tab:orange",
            lw=1.3,
            ls="--",
            label=r"one-way: $j \in LN_i$, $i \notin LN_j$",
        ),
    ]


def _connectivity_text(components: int, reported: int | None = None) -> str:
    """ "connected" / "k components"; with ``reported`` (the logical graph's count on
    the links as reported) when it differs from the realised one."""
    text = "connected" if components <= 1 else f"{components} components"
    if reported is None or reported == components:
        return text
    return f"{text} on realised links ({_connectivity_text(reported)} as reported)"


def _fig7(run: _Run, path: Path) -> Path:
    fig = new_figure(11.0, 10.5)
    axes = fig.subplots(2, 2)
    alive0 = np.flatnonzero(run.alive[0])
    p0 = run.pos[0, alive0] if alive0.size else np.zeros((1, 2))
    pad = 0.05 * float(np.ptp(p0, axis=0).max()) + 0.5
    fig.suptitle(
        f"Run overview: {_count(run.n_robots, 'robot')}, {run.t[-1] - run.t[0]:.1f} s", fontsize=13
    )

    ax = axes[0, 0]
    _draw_robots(ax, run, 0, filled=False)
    _draw_obstacles(ax, run, 0)
    _set_limits(ax, p0, pad)
    ax.set_title(f"(a) Initial positions, t = {run.t[0]:.2f} s ({_count(alive0.size, 'robot')})")
    _draw_initial_flooding(axes[0, 1], run, p0, pad)
    _draw_initial_lmst(axes[1, 0], run, p0, pad)
    _draw_trajectories(axes[1, 1], run)
    return save_figure(fig, path)


def _draw_initial_flooding(ax: Axes, run: _Run, p0: np.ndarray, pad: float) -> None:
    """Fig. 7b: the physical (flooding) graph of the first sample."""
    pairs = _physical_links(run, 0)
    _draw_links(ax, run.pos[0], pairs, colors="0.55", linewidths=0.6, zorder=1)
    _draw_robots(ax, run, 0)
    _draw_obstacles(ax, run, 0)
    _set_limits(ax, p0, pad)
    comps = _connectivity_text(analysis.components(run.n_robots, run.alive[0], pairs))
    mean_deg = 2.0 * pairs.shape[0] / max(int(run.alive[0].sum()), 1)
    ax.set_title(
        f"(b) Initial flooding topology: {pairs.shape[0]} links\n"
        rf"$\|r_i - r_j\| \leq \min(l^R_i, l^R_j)$, mean degree {mean_deg:.1f}, {comps}"
    )


def _draw_initial_lmst(ax: Axes, run: _Run, p0: np.ndarray, pad: float) -> None:
    """Fig. 7c: the LMST every robot has formed once it heard every neighbour's first
    beacon: the first sample with edges after the discovery phase (metrics.json
    `discovery_s`, ΔT + ΔT_c), not the first partial one."""
    has_edges = np.flatnonzero(np.diff(run.edge_start) > 0)
    value = run.metrics.get("discovery_s")
    value = 0.0 if value is None else value  # no metrics.json: from the start
    if not (isinstance(value, int | float) and math.isfinite(value)):
        raise ValueError(f"metrics.json: 'discovery_s' must be a number: {value!r}")
    discovery = float(value)
    settled = has_edges[run.t[has_edges] >= discovery - 1e-9] if has_edges.size else has_edges
    if settled.size:
        has_edges = settled
    if not has_edges.size:
        _draw_robots(ax, run, 0)
        _set_limits(ax, p0, pad)
        ax.set_title("(c) Initial LMST topology: no logical edges recorded in the run")
        ax.text(0.5, 0.5, "no logical edges", transform=ax.transAxes, ha="center", color="red")
        return
    k_l = int(has_edges[0])
    n_links, n_one_way, comps_l = _draw_lmst(ax, run, k_l)
    _draw_robots(ax, run, k_l)
    _draw_obstacles(ax, run, k_l)
    _set_limits(ax, np.vstack([p0, run.pos[k_l, run.alive[k_l]]]), pad)
    ax.legend(
        handles=_lmst_handles(),
        loc="upper center",
        bbox_to_anchor=(0.5, -0.1),
        ncols=2,
        fontsize=8,
        frameon=False,
    )
    ax.set_title(
        f"(c) Initial LMST topology (after the first beacons, t = {run.t[k_l]:.2f} s)\n"
        f"{n_links} links ({n_one_way} one-way), {_connectivity_text(*comps_l)}"
    )


def _draw_trajectories(ax: Axes, run: _Run) -> None:
    from matplotlib.collections import LineCollection
    from matplotlib.lines import Line2D

    ks = _decimate(run.n_samples, _MAX_PLOTTED_SAMPLES)
    colours = _robot_colours(run.n_robots)
    segments, seg_colours = [], []
    for i in range(run.n_robots):
        p = np.where(run.alive[ks, i, None], run.pos[ks, i], np.nan)
        segments.append(p)
        seg_colours.append(colours[i])
    ax.add_collection(LineCollection(segments, colors=seg_colours, linewidths=0.9, zorder=1))
    first = np.argmax(run.alive, axis=0)  # first alive sample per robot
    last = run.n_samples - 1 - np.argmax(run.alive[::-1], axis=0)
    ever = run.alive.any(axis=0)
    ids = np.flatnonzero(ever)
    start = run.pos[first[ids], ids]
    end = run.pos[last[ids], ids]
    ax.scatter(
        start[:, 0],
        start[:, 1],
        s=18,
        facecolors="white",
        edgecolors=colours[ids].tolist(),
        zorder=3,
    )
    ax.scatter(
        end[:, 0],
        end[:, 1],
        s=26,
        marker="s",
        c=colours[ids],
        edgecolors="black",
        linewidths=0.5,
        zorder=3,
    )
    pts = [start, end]
    if run.n_obstacles:
        _draw_obstacles(ax, run, run.n_samples - 1)
        moved = np.linalg.norm(run.obstacle_pos[-1] - run.obstacle_pos[0], axis=1) > 1e-9
        if moved.any():
            _draw_obstacles(ax, run, 0, alpha=0.25)
            for b in np.flatnonzero(moved):
                path = run.obstacle_pos[ks, b]
                ax.plot(path[:, 0], path[:, 1], color="0.35", ls=":", lw=1.0, zorder=1)
        margin = run.obstacle_radius[:, None]
        pts += [run.obstacle_pos[0] - margin, run.obstacle_pos[-1] + margin]
        pts += [run.obstacle_pos[0] + margin, run.obstacle_pos[-1] - margin]
    finite = run.pos[ks][run.alive[ks]]
    all_pts = np.vstack([*pts, finite])
    _set_limits(ax, all_pts, 0.03 * float(np.ptp(all_pts, axis=0).max()) + 0.5)
    handles = [
        Line2D([], [], marker="o", ls="", mfc="white", mec="black", label="start"),
        Line2D([], [], marker="s", ls="", mfc="0.6", mec="black", label="end"),
    ]
    if run.n_obstacles:
        handles.append(
            Line2D([], [], marker="o", ls="", mfc="0.35", mec="black", ms=9, label="obstacle")
        )
    ax.legend(handles=handles, loc="best", fontsize=7, framealpha=0.85)
    ax.set_title(f"(d) Trajectories, t = {run.t[0]:.1f}–{run.t[-1]:.1f} s")


def _fig8(run: _Run, spread: np.ndarray, path: Path) -> Path:
    from matplotlib.collections import LineCollection

    fig = new_figure(10.0, 9.5)
    axes = fig.subplots(3, 1, sharex=True, height_ratios=[3, 3, 2])
    ks = _decimate(run.n_samples, _MAX_PLOTTED_SAMPLES)
    t = run.t[ks]
    colours = _robot_colours(run.n_robots)
    for axis, (ax, label) in enumerate(zip(axes[:2], ("$v_x$", "$v_y$"), strict=True)):
        v = np.where(run.alive[ks], run.vel[ks, :, axis], np.nan)  # (k, N)
        lines = [np.column_stack([t, v[:, i]]) for i in range(run.n_robots)]
        ax.add_collection(LineCollection(lines, colors=colours, linewidths=0.9))
        finite = v[np.isfinite(v)]
        lo, hi = (float(finite.min()), float(finite.max())) if finite.size else (-1.0, 1.0)
        margin = 0.05 * (hi - lo) + 0.02
        ax.set_ylim(lo - margin, hi + margin)
        ax.set_ylabel(f"{label} (m/s)")
        ax.grid(True, alpha=0.25)
        final = v[-1][np.isfinite(v[-1])]
        final_txt = (
            f"final {final.min():.3f} to {final.max():.3f} m/s"
            if final.size
            else "none alive at end"
        )
        ax.set_title(f"({'ab'[axis]}) {label} of every robot ({final_txt})", fontsize=10)
    _time_axis(axes[0], run.t)

    ax = axes[2]
    positive = spread[np.isfinite(spread)]
    if positive.size and positive.min() > 0:
        ax.set_yscale("log")
    else:
        ax.set_yscale("symlog", linthresh=1e-3)
    ax.plot(run.t, spread, color="black", lw=1.2, label=r"$\max_i \|v_i - \bar v\|$")
    threshold = _spread_threshold(run)
    ax.axhline(threshold, color="tab:red", ls="--", lw=1.0, label=f"threshold {threshold:g} m/s")
    t_conv, source = _reported_convergence(run, spread)
    if t_conv is not None:
        ax.axvline(t_conv, color="tab:green", ls=":", lw=1.2, label=f"converged ({source})")
    ax.set_ylabel("spread (m/s)")
    ax.set_xlabel("t (s)")
    ax.grid(True, which="both", alpha=0.25)
    ax.legend(fontsize=7, loc="best")
    conv_txt = f"converged at t = {t_conv:.1f} s" if t_conv is not None else "NOT converged"
    ax.set_title(
        f"(c) velocity spread: {_fmt(spread[0])} → {_fmt(spread[-1])} m/s, {conv_txt}", fontsize=10
    )
    _draw_events(axes, run)
    fig.suptitle("Velocity profiles of each robot (navigation frame)", fontsize=13)
    return save_figure(fig, path)


def _reported_convergence(run: _Run, spread: np.ndarray) -> tuple[float | None, str]:
    """Convergence time from metrics.json if it reports one, else from the spread."""
    if "convergence_time_s" in run.metrics:
        value = run.metrics["convergence_time_s"]
        if value is None:
            return None, "metrics.json"
        if isinstance(value, int | float) and math.isfinite(value):
            return float(value), "metrics.json"
        raise ValueError(f"metrics.json: 'convergence_time_s' must be a number or null: {value!r}")
    return (
        analysis.convergence_time(run.t, spread, _spread_threshold(run)),
        "spread < threshold thereafter",
    )


def _spread_threshold(run: _Run) -> float:
    """metrics.json's velocity_spread_threshold (m/s) if given, else the metrics'
    default (world.analysis.CONVERGENCE_THRESHOLD_MPS)."""
    value = run.metrics.get("velocity_spread_threshold")
    if value is None:
        return analysis.CONVERGENCE_THRESHOLD_MPS
    if isinstance(value, int | float) and math.isfinite(value) and value > 0:
        return float(value)
    raise ValueError(f"metrics.json: 'velocity_spread_threshold' must be > 0: {value!r}")


def _fmt(value: float) -> str:
    return "n/a" if not math.isfinite(value) else f"{value:.3g}"


def _fig9(run: _Run, samples: list[int], path: Path) -> Path:
    cols = {1: 1, 2: 2, 3: 3, 4: 2}[len(samples)]
    rows = 2 if len(samples) == 4 else 1
    fig = new_figure(5.2 * cols, 5.0 * rows + 0.6)
    axes = np.atleast_1d(fig.subplots(rows, cols, squeeze=False).ravel())
    for panel, (ax, k) in enumerate(zip(axes, samples, strict=True)):
        n_links, n_one_way, comps = _draw_lmst(ax, run, k)
        _draw_robots(ax, run, k)
        _draw_obstacles(ax, run, k)
        pts = run.pos[k, run.alive[k]]  # frame the swarm; obstacles far away are cut off
        if pts.shape[0] == 0:
            pts = np.zeros((1, 2))
        _set_limits(ax, pts, 0.05 * float(np.ptp(pts, axis=0).max()) + 0.5)
        degree = analysis.out_degree(run.n_robots, run.links_at(k), run.alive[k])
        if n_links == 0:
            ax.text(
                0.5,
                0.5,
                "no logical edges at this sample",
                transform=ax.transAxes,
                ha="center",
                color="red",
            )
        ax.set_title(
            f"({'abcd'[panel]}) t = {run.t[k]:.1f} s: {n_links} links ({n_one_way} one-way)\n"
            f"{_connectivity_text(*comps)}, max $|LN_i|$ = {degree.max()}",
            fontsize=10,
        )
    fig.legend(
        handles=_lmst_handles(), loc="outside lower center", ncols=2, fontsize=9, frameon=False
    )
    fig.suptitle("Snapshots of the LMST topology", fontsize=13)
    return save_figure(fig, path)


def _degree_fig(run: _Run, path: Path) -> Path:
    fig = new_figure(10.0, 4.8)
    ax = fig.subplots()
    mean_l, max_l = _logical_degree(run)
    ks, mean_p = _physical_degree(run)
    ax.plot(run.t[ks], mean_p, color="0.4", lw=1.5, label=r"mean physical degree $|N_i|$")
    ax.plot(run.t, mean_l, color="tab:blue", lw=1.5, label=r"mean logical degree $|LN_i|$")
    ax.plot(
        run.t, max_l, color="tab:orange", lw=1.0, drawstyle="steps-post", label="max logical degree"
    )
    ax.axhline(
        LMST_DEGREE_BOUND,
        color="tab:red",
        ls="--",
        lw=1.0,
        label=f"LMST bound {LMST_DEGREE_BOUND} (Prop. 1)",
    )
    _time_axis(ax, run.t)
    ax.set_ylim(bottom=0)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("degree (neighbours per robot)")
    ax.grid(True, alpha=0.25)
    ax.legend(fontsize=8, loc="best")
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # nanmean of no sample: NaN
        samples = {
            "mean_physical_degree": float(np.nanmean(mean_p)),
            "mean_logical_degree": float(np.nanmean(mean_l)),
            "max_logical_degree": int(np.max(max_l)),
        }
    texts, source = _reported(run, samples)
    ax.set_title(
        f"Node degree ({source}): mean physical {texts['mean_physical_degree']}, mean logical "
        f"{texts['mean_logical_degree']}, max logical {texts['max_logical_degree']} "
        f"(bound {LMST_DEGREE_BOUND})"
    )
    _draw_events([ax], run)
    return save_figure(fig, path)


def _reported(run: _Run, samples: Mapping[str, float]) -> tuple[dict[str, str], str]:
    """The headline numbers of a figure, each key in its metric's format: metrics.json's
    values when it has every key (a figure says what the metrics say: the degrees there
    count the live robot-ticks after the discovery phase, not the plotted samples' mean),
    else ``samples`` computed from the plotted series; and which of the two it is."""
    if all(key in run.metrics for key in samples):
        values, source = {key: run.metrics[key] for key in samples}, "metrics.json"
    else:
        values, source = dict(samples), "samples"
    texts = {}
    for key, value in values.items():
        finite = isinstance(value, int | float) and math.isfinite(value)
        texts[key] = metric_table.metric(key).format(value if finite else None)
    return texts, source


def _beacon_bins(run: _Run) -> dict[str, Any]:
    """The beacon counters summed in time bins, for loss.png.

    Returns ``width`` (s), ``centres`` (B,) s, ``covered`` (B,) s and ``in``, ``del``,
    ``lost`` (B,) counts, for the bins that cover any time. A bin's rate is its count over
    the time it covers, and it sits at the middle of that time: a partial last bin is
    normalised by what it covers rather than left out, so a run with constant traffic
    is flat to its end and the last second still shows what happened in it.
    """
    duration = float(run.t[-1] - run.t[0])
    width = max(1.0, duration / 200.0)
    edges = run.t[0] + width * np.arange(math.floor(duration / width) + 2)
    bin_of = np.minimum(np.searchsorted(edges, run.t, side="right") - 1, edges.size - 2)
    n_bins = edges.size - 1
    sums = {
        name: np.bincount(bin_of, weights=arr, minlength=n_bins)
        for name, arr in (("in", run.in_range), ("del", run.delivered), ("lost", run.lost))
    }
    spans = _counter_durations(run)
    covered = np.bincount(bin_of, weights=spans, minlength=n_bins)
    middle = np.bincount(bin_of, weights=spans * (run.t + spans / 2.0), minlength=n_bins)
    keep = covered > 0
    return {
        "width": width,
        "centres": middle[keep] / covered[keep],
        "covered": covered[keep],
        **{name: arr[keep] for name, arr in sums.items()},
    }


def _loss_fig(run: _Run, path: Path) -> Path:
    fig = new_figure(10.0, 7.0)
    ax_rate, ax_loss = fig.subplots(2, 1, sharex=True)
    bins = _beacon_bins(run)
    width, centres, covered = bins["width"], bins["centres"], bins["covered"]
    sums = {name: bins[name] for name in ("in", "del", "lost")}
    for name, label, colour in (
        ("in", "in range", "0.3"),
        ("del", "delivered", "tab:green"),
        ("lost", "lost", "tab:red"),
    ):
        ax_rate.plot(centres, sums[name] / covered, color=colour, lw=1.3, label=label)
    ax_rate.set_ylabel("beacons per second")
    ax_rate.set_ylim(bottom=0)
    ax_rate.grid(True, alpha=0.25)
    ax_rate.legend(fontsize=8, loc="best")
    total_in, total_del, total_lost = (
        int(a.sum()) for a in (run.in_range, run.delivered, run.lost)
    )
    ax_rate.set_title(
        f"Beacons: {total_in} in range, {total_del} delivered, {total_lost} lost "
        f"(bins of {width:.3g} s)",
        fontsize=10,
    )
    with np.errstate(invalid="ignore", divide="ignore"):
        rate = np.where(sums["in"] > 0, sums["lost"] / np.maximum(sums["in"], 1), np.nan)
    ax_loss.plot(
        centres,
        rate,
        color="tab:red",
        lw=1.3,
        marker=".",
        ms=3,
        label=f"lost / in range per {width:.3g} s bin",
    )
    overall = total_lost / total_in if total_in else float("nan")
    if math.isfinite(overall):
        ax_loss.axhline(overall, color="black", ls="--", lw=1.0, label=f"whole run {overall:.3f}")
    reported = run.metrics.get("observed_loss_rate")
    if isinstance(reported, int | float) and math.isfinite(reported):
        ax_loss.axhline(
            float(reported),
            color="tab:purple",
            ls=":",
            lw=1.2,
            label=f"metrics.json {float(reported):.3f}",
        )
    if not np.isfinite(rate).any():
        ax_loss.text(
            0.5,
            0.5,
            "no beacon was in range",
            transform=ax_loss.transAxes,
            ha="center",
            color="red",
        )
    finite = rate[np.isfinite(rate)]
    top = max([0.05, overall if math.isfinite(overall) else 0.0, *finite.tolist()])
    ax_loss.set_ylim(0.0, min(1.02, 1.25 * top))
    _time_axis(ax_loss, run.t)
    ax_loss.set_xlabel("t (s)")
    ax_loss.set_ylabel("observed loss rate")
    ax_loss.grid(True, alpha=0.25)
    ax_loss.legend(fontsize=8, loc="best")
    ax_loss.set_title(f"Observed loss rate: {_fmt(overall)} over the run", fontsize=10)
    _draw_events([ax_rate, ax_loss], run)
    return save_figure(fig, path)


def _separation_fig(run: _Run, path: Path) -> Path:
    fig = new_figure(10.0, 4.8)
    ax = fig.subplots()
    rr, ro = _separation(run)
    both = np.fmin(rr, ro)
    # Symlog: linear near contact (where it matters), logarithmic for large gaps.
    linthresh = 4.0 * float(run.radius.max())
    ax.set_yscale("symlog", linthresh=linthresh, linscale=2.0)
    ax.plot(run.t, rr, color="tab:blue", lw=1.3, label="robot–robot")
    if run.n_obstacles:
        ax.plot(run.t, ro, color="0.35", lw=1.3, label="robot–obstacle")
    ax.axhline(0.0, color="tab:red", lw=1.2, label="contact (gap 0)")
    contact = both < 0
    if contact.any():
        ax.fill_between(
            run.t,
            both,
            0.0,
            where=contact,
            color="tab:red",
            alpha=0.35,
            label="bodies overlap",
            interpolate=True,
        )
    _time_axis(ax, run.t)
    ax.set_xlabel("t (s)")
    ax.set_ylabel(r"min gap $\|r_i - r_j\| - s_i - s_j$ (m)")
    ax.grid(True, which="both", alpha=0.25)
    ax.legend(fontsize=8, loc="best")
    ax.annotate(
        f"symlog axis: linear for |gap| < {linthresh:.2g} m",
        (0.01, 0.02),
        xycoords="axes fraction",
        fontsize=7,
        color="0.4",
    )
    steps = _step_separation(run, rr, ro)
    if steps.size and np.isfinite(steps).any():
        # Inside a step the gap can dip below both ends (two bodies passing each other).
        mid = 0.5 * (run.t[:-1] + run.t[1:])
        ax.plot(mid, steps, color="tab:orange", lw=0.9, ls="--", label="min during each step")
        ax.legend(fontsize=8, loc="best")
    if np.isfinite(both).any():
        k = int(np.nanargmin(both))
        headline = f"min gap {both[k]:.3f} m at t = {run.t[k]:.1f} s (samples)"
        low = float(both[k])
        if steps.size and np.isfinite(steps).any() and np.nanmin(steps) < both[k]:
            j = int(np.nanargmin(steps))
            low = float(steps[j])
            headline = (
                f"min gap {steps[j]:.3f} m during the step {run.t[j]:.1f}–{run.t[j + 1]:.1f} s"
            )
        _symlog_ticks(ax, low, float(np.nanmax(np.fmax(rr, ro))), linthresh)
    else:
        headline = "no pair of bodies to measure"
    in_contact = float(_sample_durations(run.t)[contact].sum())
    ax.set_title(
        f"Separation between bodies: {headline}\n"
        f"in contact for {in_contact:.2f} s ({int(contact.sum())} samples)",
        fontsize=11,
    )
    _draw_events([ax], run)
    return save_figure(fig, path)


def _symlog_ticks(ax: Axes, lo: float, hi: float, linthresh: float) -> None:
    """Readable ticks on a symlog axis: a few linear ones near 0, decades beyond."""
    from matplotlib.ticker import FixedLocator, FuncFormatter, NullLocator

    step = linthresh / 4.0
    bottom = min(lo, 0.0) - 0.1 * linthresh
    ticks = [v for v in step * np.arange(math.floor(bottom / step), 5) if v >= bottom]
    decade = 10.0 ** math.ceil(math.log10(linthresh * 2.0))
    while decade <= max(hi, linthresh) * 10.0:
        ticks.append(decade)
        decade *= 10.0
    ax.yaxis.set_major_locator(FixedLocator(ticks))
    ax.yaxis.set_minor_locator(NullLocator())
    ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _pos: f"{v:g}"))
    ax.set_ylim(bottom, max(hi, linthresh) * 1.3)


def _counter_durations(run: _Run) -> np.ndarray:
    """Time the beacon counters of each sample stand for, (K,) s.

    Sample k counts the beacons sent at its tick, so it covers [t_k, t_(k+1)). The last
    sample of a finished run is the state after the last step: it carries no beacons and
    covers nothing. The last of a partial run is a tick and covers one step; it is one
    if it carries beacons or if metrics.json's duration_s runs past it.
    """
    t = run.t
    step = float(t[-1] - t[-2]) if t.shape[0] > 1 else 1.0
    end = run.metrics.get("duration_s")
    ran_on = isinstance(end, int | float) and math.isfinite(end) and end > t[-1]
    counted = bool(run.in_range[-1] or run.delivered[-1] or run.lost[-1])
    return np.append(np.diff(t), step if counted or ran_on else 0.0)


def _sample_durations(t: np.ndarray) -> np.ndarray:
    """Time each sample stands for, (K,) s: t_k - t_(k-1); the first gets the second's."""
    if t.shape[0] == 1:
        return np.ones(1)
    dt = np.diff(t)
    return np.concatenate([dt[:1], dt])


# --------------------------------------------------------------------------- comparing runs


def run_series(run_dir: Path) -> dict[str, Any]:
    """The time series the run figures draw, for overlaying runs (deploy/compare.py).

    ``t`` (K,) s; ``spread`` (K,) m/s, the velocity spread (NaN with no robot alive);
    ``min_gap`` (K,) m, the
    smallest gap between bodies at each sample (robots and obstacles, NaN without a
    pair); ``logical_degree`` (K,) the mean |LN_i| as reported (NaN with no robot
    alive); ``physical_t`` (k,) s and ``physical_degree`` (k,), the mean physical degree
    on the decimated samples; ``threshold`` (m/s) and ``convergence_time_s`` (s or
    None) as metrics.json reports them (else from the spread). The same functions as
    :func:`make_run_figures`.
    """
    run = _load(Path(run_dir))
    rr, ro = _separation(run)
    mean_l, _ = _logical_degree(run)
    ks, mean_p = _physical_degree(run)
    spread = _spread(run)
    return {
        "threshold": _spread_threshold(run),
        "convergence_time_s": _reported_convergence(run, spread)[0],
        "t": run.t,
        "spread": spread,
        "min_gap": np.fmin(rr, ro),
        "logical_degree": mean_l,
        "physical_t": run.t[ks],
        "physical_degree": mean_p,
    }


def make_compare_figures(
    run_dirs: Sequence[Path], out_dir: Path, labels: Sequence[str] | None = None
) -> list[Path]:
    """Overlay runs on one time axis; write ``spread.png`` (velocity spread, log axis,
    with the convergence threshold), ``min_gap.png`` (min gap between bodies, symlog,
    contact at 0) and ``degree.png`` (mean logical degree solid, physical dashed) into
    ``out_dir`` and return their paths. ``labels``: one per run (default: the directory
    names). Raises as :func:`make_run_figures` for a run it cannot read."""
    from matplotlib import colormaps

    dirs = [Path(d) for d in run_dirs]
    if not dirs:
        raise ValueError("run_dirs: give at least one run directory")
    names = list(labels) if labels is not None else [d.name for d in dirs]
    if len(names) != len(dirs):
        raise ValueError(f"labels: expected {len(dirs)}, got {len(names)}")
    series = [run_series(d) for d in dirs]
    colours = [colormaps["tab10"](i % 10) for i in range(len(dirs))]
    radius = max(float(_load_radius(d)) for d in dirs)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    return [
        _compare_spread(series, names, colours, out / "spread.png"),
        _compare_gap(series, names, colours, radius, out / "min_gap.png"),
        _compare_degree(series, names, colours, out / "degree.png"),
    ]


def _load_radius(run_dir: Path) -> float:
    """The largest body radius of a run (m), for the symlog threshold of the gap plot."""
    with np.load(Path(run_dir) / "trajectory.npz", allow_pickle=False) as npz:
        radius = np.asarray(npz["radius"], dtype=np.float64)
    return float(radius.max()) if radius.size else 0.1


def _compare_axes(title: str, ylabel: str, series: list[dict[str, Any]]) -> tuple[Figure, Axes]:
    fig = new_figure(10.0, 4.8)
    ax = fig.subplots()
    lo = min(float(s["t"][0]) for s in series)
    hi = max(float(s["t"][-1]) for s in series)
    _time_axis(ax, np.array([lo, hi]))
    ax.set_xlabel("t (s)")
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=11)
    ax.grid(True, which="both", alpha=0.25)
    return fig, ax


def _compare_spread(
    series: list[dict[str, Any]], names: list[str], colours: list[Any], path: Path
) -> Path:
    fig, ax = _compare_axes("Velocity spread over time", "spread (m/s)", series)
    positive = [s["spread"][np.isfinite(s["spread"])] for s in series]
    if all(p.size and p.min() > 0 for p in positive):
        ax.set_yscale("log")
    else:
        ax.set_yscale("symlog", linthresh=1e-3)
    for s, name, colour in zip(series, names, colours, strict=True):
        t_conv = s["convergence_time_s"]
        when = f"converged at {t_conv:.1f} s" if t_conv is not None else "not converged"
        ax.plot(s["t"], s["spread"], color=colour, lw=1.4, label=f"{name} ({when})")
    for threshold in sorted({s["threshold"] for s in series}):
        ax.axhline(
            threshold, color="tab:red", ls="--", lw=1.0, label=f"threshold {threshold:g} m/s"
        )
    ax.legend(fontsize=8, loc="best")
    return save_figure(fig, path)


def _compare_gap(
    series: list[dict[str, Any]],
    names: list[str],
    colours: list[Any],
    radius: float,
    path: Path,
) -> Path:
    fig, ax = _compare_axes(
        "Min gap between bodies over time", r"min gap $\|r_i - r_j\| - s_i - s_j$ (m)", series
    )
    linthresh = 4.0 * radius
    ax.set_yscale("symlog", linthresh=linthresh, linscale=2.0)
    for s, name, colour in zip(series, names, colours, strict=True):
        gap = s["min_gap"]
        low = f"min {np.nanmin(gap):.3f} m" if np.isfinite(gap).any() else "no pair"
        ax.plot(s["t"], gap, color=colour, lw=1.3, label=f"{name} ({low} at the samples)")
    ax.axhline(0.0, color="tab:red", lw=1.2, label="contact (gap 0)")
    ax.legend(fontsize=8, loc="best")
    return save_figure(fig, path)


def _compare_degree(
    series: list[dict[str, Any]], names: list[str], colours: list[Any], path: Path
) -> Path:
    fig, ax = _compare_axes("Node degree over time", "degree (neighbours per robot)", series)
    for s, name, colour in zip(series, names, colours, strict=True):
        ax.plot(s["t"], s["logical_degree"], color=colour, lw=1.5, label=f"{name}: logical |LN_i|")
        ax.plot(
            s["physical_t"],
            s["physical_degree"],
            color=colour,
            lw=1.0,
            ls="--",
            label=f"{name}: physical",
        )
    ax.axhline(LMST_DEGREE_BOUND, color="tab:red", ls=":", lw=1.0, label="LMST bound 6")
    ax.set_ylim(bottom=0)
    ax.legend(fontsize=8, loc="best", ncols=2)
    return save_figure(fig, path)


# --------------------------------------------------------------------------- public API


def make_run_figures(
    run_dir: Path, snapshot_times: Sequence[float] = (5, 10, 20, 30), *, jobs: int = 1
) -> list[Path]:
    """Write the figures of a run into ``run_dir/figures/`` and return their paths.

    run_dir holds ``trajectory.npz`` (recorder format) and optionally ``metrics.json``.
    snapshot_times (s) are the times of the LMST snapshots of fig9 (1 to 4 of them);
    each is clipped to the run and the nearest sample is shown, duplicates merged.
    ``jobs`` >= 2: fig7 and fig8, about half of the drawing, are drawn by a second
    interpreter while this one draws the rest (the same files, byte for byte; `swarm
    run` and `swarm report` pass 2, since nothing else runs then).

    Figures: fig7_overview, fig8_velocity, fig9_lmst_snapshots, degree, loss, separation
    (``.png``). Raises FileNotFoundError without trajectory.npz, ValueError on malformed
    input (naming the offending array or field).
    """
    times = [float(x) for x in snapshot_times]
    if not 1 <= len(times) <= 4:
        raise ValueError(f"snapshot_times: give 1 to 4 times, got {len(times)}")
    if not all(math.isfinite(x) for x in times):
        raise ValueError(f"snapshot_times: times must be finite, got {times}")
    if type(jobs) is not int or jobs < 1:
        raise ValueError(f"jobs: must be an int >= 1, got {jobs!r}")
    run_dir = Path(run_dir)
    if jobs == 1:
        return _draw(run_dir, _FIGURES, times)
    # A second interpreter, not a fork: the launcher still has zenoh's threads, and a
    # fork copies none of them but every lock they may hold.
    there = [name for name in _FIGURES if name in _SECOND]
    title = f"swarm figures {_run_id(run_dir)}"  # titled as the run's processes are
    worker = subprocess.Popen(
        [
            sys.executable,
            "-c",
            _WORKER,
            str(run_dir),
            json.dumps([there, times]),
            str(os.getpid()),
            title,
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        # this process's import path, so that it imports this deploy.figures
        env={**os.environ, "PYTHONPATH": os.pathsep.join(p for p in sys.path if p)},
    )
    try:
        here = _draw(run_dir, [name for name in _FIGURES if name not in _SECOND], times)
    except BaseException:  # an error, a stop signal: the second interpreter ends too
        worker.kill()
        worker.communicate()
        raise
    _, err = worker.communicate()
    if worker.returncode != 0:
        raise ValueError(f"{', '.join(there)}: not drawn: {err.strip()[-2000:]}")
    drawn = {path.stem: path for path in here}
    return [drawn.get(name, run_dir / "figures" / f"{name}.png") for name in _FIGURES]


def _run_id(run_dir: Path) -> str:
    """The run id of ``run_dir`` (its config.json's), else the directory's name."""
    try:
        run_id = json.loads((run_dir / "config.json").read_text()).get("run_id")
    except (OSError, ValueError, AttributeError):
        run_id = None
    return run_id if isinstance(run_id, str) and run_id else run_dir.name


#: the second interpreter's program; it dies with the process that started it (a
#: SIGKILLed `swarm run` left it drawing, an orphan)
_WORKER = (
    "import ctypes, json, os, signal, sys\n"
    "if sys.platform.startswith('linux'):\n"
    "    ctypes.CDLL(None).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG\n"
    "    if os.getppid() != int(sys.argv[3]):\n"
    "        sys.exit('the command that started it is gone')\n"
    "import setproctitle\n"
    "setproctitle.setproctitle(sys.argv[4])\n"
    "from pathlib import Path\n"
    "from deploy.figures import _draw\n"
    "names, times = json.loads(sys.argv[2])\n"
    "_draw(Path(sys.argv[1]), names, times)\n"
)


#: ``jobs`` for a command that has nothing else to do while it draws (swarm run, report)
IDLE_JOBS = min(2, os.cpu_count() or 1)
#: the run figures in their order
_FIGURES = ("fig7_overview", "fig8_velocity", "fig9_lmst_snapshots", "degree", "loss", "separation")
#: drawn by the second interpreter when jobs >= 2: ~0.94 of the ~2.1 s of drawing (warm,
#: the default run), the rest ~1.16 s here, each side also paying matplotlib's start
_SECOND = frozenset({"fig7_overview", "fig8_velocity"})


def _draw(run_dir: Path, names: Sequence[str], times: Sequence[float]) -> list[Path]:
    """Draw the figures ``names`` of the run in ``run_dir`` (see make_run_figures)."""
    run = _load(run_dir)
    out = run_dir / "figures"
    out.mkdir(parents=True, exist_ok=True)
    draw: dict[str, Callable[[Path], Path]] = {
        "fig7_overview": lambda path: _fig7(run, path),
        "fig8_velocity": lambda path: _fig8(run, _spread(run), path),
        "fig9_lmst_snapshots": lambda path: _fig9(run, _nearest_samples(run.t, times), path),
        "degree": lambda path: _degree_fig(run, path),
        "loss": lambda path: _loss_fig(run, path),
        "separation": lambda path: _separation_fig(run, path),
    }
    return [draw[name](out / f"{name}.png") for name in names]
