"""One tick of the world as data, and what a run's ticks add up to.

:class:`TickRecord` is everything the world saw happen in tick k: the state before
the step, the accelerations applied over it, the LN_i the agents reported, the radio
counters and the controller statistics of the commands applied. It is the one input
of every record of a run: the metrics (:class:`world.metrics.MetricsAccumulator`),
the trajectory (:class:`world.recorder.Recorder`), the run counters
(:class:`RunStats`) and the streamed recording (world/recording.py). The world
builds one per tick (:meth:`world.core.WorldCore.advance`); `swarm report` reads them
back from `recording.mcap` and feeds a fresh :class:`RunRecord` the same sequence,
which is why a rebuilt `metrics.json` equals the original.

Units: m, m/s, m/s² in the navigation frame; t in s; solve times in ms.
"""

from __future__ import annotations

import base64
import math
from collections.abc import Mapping, Sequence
from dataclasses import MISSING, dataclass, field, fields
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from world.metrics import MetricsAccumulator
from world.recorder import Recorder

if TYPE_CHECKING:
    from scipy.spatial import cKDTree

    from world.core import WorldSetup

__all__ = [
    "CommandStats",
    "RunRecord",
    "RunStats",
    "TickRecord",
    "accumulator_for",
    "feed",
    "tick_from_plain",
    "tick_to_plain",
]


@dataclass(frozen=True)
class CommandStats:
    """The controller statistics of the commands applied in one tick.

    ``solve_ms`` has one entry per safe-controller step (a command with solve_ms > 0:
    the baselines run no program and report 0), in robot order; ``solver_called`` is
    parallel to it: whether that step called clarabel (its status is not the exact
    eq. 17 shortcut ``nominal``, agents/controller.py). Recordings made before
    ``solver_called`` existed rebuild with it empty: no step counts as a solve.
    """

    applied: int = 0  # commands applied (one per robot that answered)
    solve_ms: tuple[float, ...] = ()  # wall time of each safe-controller step, ms
    solver_called: tuple[bool, ...] = ()  # per entry of solve_ms: clarabel was called
    slack_active: int = 0  # commands whose program needed safety slack
    nominal: int = 0  # commands that were saturated eq. 17 as is (no solver call)
    fail_safe: int = 0  # commands whose program failed (u = 0, fail safe)
    net_change_sum: float = 0.0  # Σ of the commands' eq. 15 estimates Δn_i

    def __post_init__(self) -> None:
        if self.solver_called and len(self.solver_called) != len(self.solve_ms):
            raise ValueError(
                f"commands: solver_called has {len(self.solver_called)} entries, "
                f"solve_ms {len(self.solve_ms)}"
            )

    def solves_ms(self) -> tuple[float, ...]:
        """The wall times of the steps that called clarabel (ms)."""
        return tuple(
            ms for ms, called in zip(self.solve_ms, self.solver_called, strict=False) if called
        )


@dataclass(frozen=True)
class TickRecord:
    """Tick ``k`` at time ``t``: the state before the step and what happened in it.

    pos, vel (N, 2): state at t; u (N, 2): accelerations applied over [t, t + ΔT_c);
    logical[i]: LN_i as robot i last reported it; obs_pos, obs_vel (M, 2); alive (N,).
    Radio counters count this tick's beacons: sent by live senders, in range, delivered
    (possibly later, after the delay), lost. ``final`` marks the sample after the last
    step (no step, u = 0, counters 0): it counts for geometry and spread only.
    """

    k: int
    t: float
    pos: NDArray[np.float64]
    vel: NDArray[np.float64]
    u: NDArray[np.float64]
    logical: Sequence[frozenset[int] | set[int]]
    obs_pos: NDArray[np.float64]
    obs_vel: NDArray[np.float64]
    alive: NDArray[np.bool_]
    beacons_sent: int = 0
    beacons_in_range: int = 0
    beacons_delivered: int = 0
    beacons_lost: int = 0
    deadline_misses: int = 0
    # robots failed at this tick for missing its deadline: dead in ``alive``, but they
    # owed its command (their miss is one of ``deadline_misses``)
    failed_for_miss: int = 0
    power_ratio: float | None = None  # Σ tx_radius² / Σ l^R² over live robots
    sensed_truncated: int = 0  # live robots sensing more than s_max objects (some dropped)
    commands: CommandStats = field(default_factory=CommandStats)
    final: bool = False


class RunStats:
    """Run counters summed over tick records (the part of metrics.json that is not
    geometry: beacons, controller, deadlines, notional transmit power)."""

    def __init__(self) -> None:
        self.beacons = {"sent": 0, "in_range": 0, "delivered": 0, "lost": 0}
        self.step_ms: list[float] = []  # every safe-controller step
        self.qp_ms: list[float] = []  # the steps that called clarabel
        self.slack_active = 0
        self.nominal = 0
        self.fail_safe = 0
        self.applied = 0
        self.net_change_sum = 0.0
        self.deadline_misses = 0
        self.sensed_truncated = 0
        self.power_ratios: list[float] = []

    def add(self, rec: TickRecord) -> None:
        b = self.beacons
        b["sent"] += rec.beacons_sent
        b["in_range"] += rec.beacons_in_range
        b["delivered"] += rec.beacons_delivered
        b["lost"] += rec.beacons_lost
        self.deadline_misses += rec.deadline_misses
        self.sensed_truncated += rec.sensed_truncated
        if rec.power_ratio is not None:
            self.power_ratios.append(rec.power_ratio)
        c = rec.commands
        self.step_ms.extend(c.solve_ms)
        self.qp_ms.extend(c.solves_ms())
        self.slack_active += c.slack_active
        self.nominal += c.nominal
        self.fail_safe += c.fail_safe
        self.applied += c.applied
        self.net_change_sum += c.net_change_sum

    def result(self) -> dict[str, Any]:
        b = self.beacons
        step_p50, step_p99 = _percentiles(self.step_ms)
        qp_p50, qp_p99 = _percentiles(self.qp_ms)
        return {
            "beacons_sent": b["sent"],
            "beacons_in_range": b["in_range"],
            "beacons_delivered": b["delivered"],
            "beacons_lost": b["lost"],
            "observed_loss_rate": (b["lost"] / b["in_range"]) if b["in_range"] else None,
            "controller_steps": len(self.step_ms),
            "controller_step_ms_p50": step_p50,
            "controller_step_ms_p99": step_p99,
            "qp_nominal": self.nominal,
            "qp_solves": len(self.qp_ms),
            "qp_solve_ms_p50": qp_p50,
            "qp_solve_ms_p99": qp_p99,
            "qp_slack_active": self.slack_active,
            "qp_fail_safe": self.fail_safe,
            "deadline_misses": self.deadline_misses,
            "sensed_truncated": self.sensed_truncated,
            "transmit_power_ratio": (
                float(np.mean(self.power_ratios)) if self.power_ratios else None
            ),
            "mean_net_change": self.net_change_sum / self.applied if self.applied else None,
        }


def _percentiles(ms: list[float]) -> tuple[float | None, float | None]:
    """(p50, p99) of ``ms``; None for both if it is empty."""
    if not ms:
        return None, None
    arr = np.array(ms)
    return float(np.percentile(arr, 50)), float(np.percentile(arr, 99))


def accumulator_for(setup: WorldSetup) -> MetricsAccumulator:
    """A metrics accumulator for the robots, obstacles and periods of ``setup``."""
    return MetricsAccumulator(
        n_robots=setup.n,
        radii=setup.radius,
        comm_range=setup.comm_range,
        sense_range=setup.sense_range,
        a_max=setup.a_max,
        v_max=setup.v_max,
        obstacle_radius=setup.obstacle_radius,
        dt=setup.dt,
        discovery_s=setup.discovery_s,
    )


def feed(metrics: MetricsAccumulator, rec: TickRecord, tree: cKDTree | None = None) -> None:
    """Account for ``rec`` in ``metrics``: a tick, or the final sample."""
    if rec.final:
        metrics.finish(rec.t, rec.pos, rec.vel, rec.obs_pos, rec.obs_vel, rec.alive)
        return
    metrics.on_tick(
        rec.k,
        rec.t,
        rec.pos,
        rec.vel,
        rec.u,
        rec.logical,
        rec.obs_pos,
        rec.obs_vel,
        rec.alive,
        tree=tree,
        failed_for_miss=rec.failed_for_miss,
    )


class RunRecord:
    """Everything a run's tick records add up to: metrics, trajectory, counters.

    The world keeps one while it runs; `swarm report` builds one from a recording.
    Feed it every tick with :meth:`add`, the final sample with :meth:`finish`.
    """

    def __init__(self, setup: WorldSetup) -> None:
        self.setup = setup
        self.last: TickRecord | None = None
        self.stats = RunStats()
        self.metrics = accumulator_for(setup)
        self.recorder = Recorder(
            setup.n,
            int(np.asarray(setup.obstacle_radius).size),
            setup.ticks + 1,
            radius=setup.radius,
            comm_range=setup.comm_range,
            sense_range=setup.sense_range,
            obstacle_radius=setup.obstacle_radius,
        )

    @property
    def finished(self) -> bool:
        return self.last is not None and self.last.final

    def add(self, rec: TickRecord, tree: cKDTree | None = None) -> None:
        """Account for one tick (``tree``: a cKDTree over ``rec.pos``, to share it)."""
        if rec.final:
            raise ValueError("add: a final record goes to finish()")
        self._record(rec)
        feed(self.metrics, rec, tree)
        self.stats.add(rec)
        self.last = rec

    def finish(self, rec: TickRecord) -> None:
        """Account for the final sample (after the last step)."""
        if not rec.final:
            raise ValueError("finish: expected the final record")
        self._record(rec)
        feed(self.metrics, rec)
        self.last = rec

    def _record(self, rec: TickRecord) -> None:
        self.recorder.record(
            rec.k,
            rec.t,
            rec.pos,
            rec.vel,
            rec.u,
            rec.logical,
            rec.obs_pos,
            rec.alive,
            rec.beacons_in_range,
            rec.beacons_delivered,
            rec.beacons_lost,
        )

    def summary(self, extra: dict[str, Any]) -> dict[str, Any]:
        """metrics.json: the computed metrics, the run counters and ``extra`` (which
        must hold wall_s and bad_messages; it may add more)."""
        last = self.last
        # A partial run (no final record) reached the state after its last step.
        duration = 0.0 if last is None else last.t if last.final else last.t + self.setup.dt
        out = {"robots": self.setup.n, "duration_s": duration, **self.stats.result(), **extra}
        return self.metrics.result(out)


# --- the plain-data form of a record (recording.mcap), derived from the fields -------

#: (rows, 2) float64 arrays, carried bit-exact as base64 of little-endian float64
_ARRAY_FIELDS = frozenset({"pos", "vel", "u", "obs_pos", "obs_vel"})
#: arrays with one row per obstacle (the others: one per robot)
_OBSTACLE_FIELDS = frozenset({"obs_pos", "obs_vel"})


def _b64(a: NDArray[Any]) -> str:
    return base64.b64encode(np.ascontiguousarray(a, dtype="<f8")).decode("ascii")


def _f64(text: str, rows: int, name: str) -> NDArray[np.float64]:
    arr = np.frombuffer(base64.b64decode(text, validate=True), dtype="<f8")
    if arr.size != 2 * rows:
        raise ValueError(f"{name}: expected {rows} rows of 2 values, got {arr.size} values")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name}: a value is NaN or infinite")
    return arr.reshape(rows, 2).astype(np.float64)  # a writable native-endian copy


def _count(value: Any, name: str) -> int:
    if type(value) is not int or value < 0:
        raise ValueError(f"{name}: expected a count (an integer >= 0), got {value!r}")
    return value


def _number(value: Any, name: str, *, nonneg: bool = False) -> float:
    if type(value) not in (int, float) or not math.isfinite(value) or (nonneg and value < 0):
        kind = "a finite number >= 0" if nonneg else "a finite number"
        raise ValueError(f"{name}: expected {kind}, got {value!r}")
    return float(value)


def _ids(value: Any, own: int, n: int) -> set[int]:
    ids = {_count(j, "logical") for j in value}
    if any(j >= n or j == own for j in ids):
        raise ValueError(f"logical: robot {own}'s neighbours {sorted(ids)} name no other robot")
    return ids


def tick_to_plain(rec: TickRecord) -> dict[str, Any]:
    """``rec`` as JSON-able data, every field of TickRecord (floats bit-exact)."""
    out: dict[str, Any] = {}
    for f in fields(TickRecord):
        value = getattr(rec, f.name)
        if f.name in _ARRAY_FIELDS:
            out[f.name] = _b64(value)
        elif f.name == "alive":
            out[f.name] = np.asarray(value, dtype=bool).tolist()
        elif f.name == "logical":
            out[f.name] = [sorted(s) for s in value]
        elif f.name == "commands":
            out[f.name] = _commands_to_plain(value)
        elif isinstance(value, np.generic):
            out[f.name] = value.item()
        else:
            out[f.name] = value
    return out


def tick_from_plain(doc: Mapping[str, Any], n_robots: int, n_obstacles: int) -> TickRecord:
    """Inverse of :func:`tick_to_plain` (ValueError/KeyError/TypeError if malformed).

    A field missing from ``doc`` takes its default (recordings of older versions)."""
    kw: dict[str, Any] = {}
    for f in fields(TickRecord):
        if f.name not in doc:
            if f.default is MISSING and f.default_factory is MISSING:
                raise KeyError(f"tick record: missing field {f.name!r}")
            continue
        value = doc[f.name]
        if f.name in _ARRAY_FIELDS:
            rows = n_obstacles if f.name in _OBSTACLE_FIELDS else n_robots
            kw[f.name] = _f64(value, rows, f.name)
        elif f.name == "alive":
            if len(value) != n_robots or any(type(a) is not bool for a in value):
                raise ValueError(f"alive: expected {n_robots} booleans")
            kw[f.name] = np.array(value, dtype=bool)
        elif f.name == "logical":
            if len(value) != n_robots:
                raise ValueError(f"logical: expected {n_robots} robots")
            kw[f.name] = [_ids(ids, i, n_robots) for i, ids in enumerate(value)]
        elif f.name == "commands":
            kw[f.name] = _commands_from_plain(value)
        elif f.name in ("k", *_TICK_COUNTS):
            kw[f.name] = _count(value, f.name)
        elif f.name == "t":
            kw[f.name] = _number(value, "t", nonneg=True)
        elif f.name == "power_ratio":
            kw[f.name] = None if value is None else _number(value, f.name, nonneg=True)
        elif f.name == "final":
            if type(value) is not bool:
                raise ValueError(f"final: expected a boolean, got {value!r}")
            kw[f.name] = value
        else:
            kw[f.name] = value
    return TickRecord(**kw)


#: TickRecord's counters: what a recorded tick must hold as counts
_TICK_COUNTS = (
    "beacons_sent",
    "beacons_in_range",
    "beacons_delivered",
    "beacons_lost",
    "deadline_misses",
    "failed_for_miss",
    "sensed_truncated",
)


#: CommandStats fields that are tuples (JSON lists), and the type of their items
_COMMAND_TUPLES = {"solve_ms": float, "solver_called": bool}


def _commands_to_plain(c: CommandStats) -> dict[str, Any]:
    # Not dataclasses.asdict: it deep-copies every value, per tick (measured ~40 µs).
    out = {f.name: getattr(c, f.name) for f in _COMMAND_FIELDS}
    for name, item in _COMMAND_TUPLES.items():
        out[name] = [item(x) for x in out[name]]
    return out


_COMMAND_FIELDS = fields(CommandStats)


def _commands_from_plain(doc: Mapping[str, Any]) -> CommandStats:
    """Every field present in ``doc`` (a missing one takes its default), checked."""
    kw = {f.name: doc[f.name] for f in fields(CommandStats) if f.name in doc}
    for name in ("applied", "slack_active", "nominal", "fail_safe"):
        if name in kw:
            kw[name] = _count(kw[name], f"commands.{name}")
    if "net_change_sum" in kw:
        kw["net_change_sum"] = _number(kw["net_change_sum"], "commands.net_change_sum")
    if "solve_ms" in kw:
        kw["solve_ms"] = tuple(_number(x, "commands.solve_ms", nonneg=True) for x in kw["solve_ms"])
    if "solver_called" in kw:
        if any(type(x) is not bool for x in kw["solver_called"]):
            raise ValueError("commands.solver_called: expected booleans")
        kw["solver_called"] = tuple(kw["solver_called"])
    return CommandStats(**kw)
