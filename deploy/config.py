"""Swarm configuration: built in one place, validated, frozen.

A scenario file (TOML) and the command line are merged into a :class:`SwarmConfig`;
:func:`resolve` then draws the random placement from the seed and returns a config
whose robots are all explicit, which is what the run directory records and what
every process (world, agents) is started from. Units: m, s, m/s, m/s², navigation
frame.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import re
import tomllib
from collections.abc import Mapping
from dataclasses import MISSING, asdict, dataclass, field, fields, replace
from importlib import resources
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from agents.robot import CONTROLLERS
from agents.topology import VARIANTS as LMST_VARIANTS
from protocol.files import read_text_file
from protocol.keys import MAX_ROBOTS

CLOCKS = ("sim", "realtime")
FAILURE_POLICIES = ("continue", "restart", "fail")
BACKENDS = ("zenoh", "inproc")
_RUN_ID = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
#: what a scenario name keeps (the CLI maps "." to "_" when it builds the run id)
_NAME_UNSAFE = re.compile(r"[^A-Za-z0-9_.-]")
#: the longest scenario name: the default run id "<name>-<date>-<time>-<pid>" fits in 64
NAME_MAX = 40

_LOG = logging.getLogger(__name__)


class ConfigError(ValueError):
    """A scenario or command-line value is invalid; the message names the field."""


class Bound(NamedTuple):
    """An input bound, inclusive: [lo, hi] in `unit` (docs/parameters.md "Input bounds")."""

    lo: float
    hi: float
    unit: str


# Input bounds (docs/parameters.md "Input bounds"): far beyond any swarm the paper, the
# scenarios or the benchmarks run, and tight enough that the run's arithmetic (squared
# distances in net_change, the cKDTree, eq. 11's v²/a, tick indices) stays finite.
#: a positive length: area sides, l^R, l^s, radii (m)
LENGTH = Bound(1e-6, 1e6, "m")
#: a coordinate: robot and obstacle positions (m, navigation frame)
COORD = Bound(-1e6, 1e6, "m")
#: a gap that may be 0: min_spacing (m)
SPACING = Bound(0.0, 1e6, "m")
#: a speed limit v_max (m/s)
SPEED = Bound(1e-6, 1e3, "m/s")
#: a velocity component: robot and obstacle velocities, v_init (m/s)
VELOCITY = Bound(-1e3, 1e3, "m/s")
#: an acceleration limit a_max (m/s²)
ACCEL = Bound(1e-6, 1e3, "m/s²")
#: a duration or period of simulated time (s)
TIME = Bound(1e-6, 1e9, "s")
#: the most control ticks a run may have (duration / ΔT_c)
MAX_TICKS = 10_000_000
#: the most robots × ticks: the recorder keeps ~60 bytes per robot per tick (6 GB here)
MAX_ROBOT_TICKS = 100_000_000

#: a robot's limits: WorldConfig's defaults, a [[robots]] table's overrides, RobotSpec
_ROBOT_LIMITS = {
    "radius": LENGTH,
    "v_max": SPEED,
    "a_max": ACCEL,
    "comm_range": LENGTH,
    "sense_range": LENGTH,
}


def _check(cond: bool, name: str, msg: str) -> None:
    if not cond:
        raise ConfigError(f"{name}: {msg}")


def _finite(
    name: str,
    x: float,
    *,
    positive: bool = False,
    nonneg: bool = False,
    bound: Bound | None = None,
) -> float:
    """``x`` as a float; ConfigError naming ``name`` unless it is a finite number (not a
    bool), > 0 / >= 0 if asked, and inside ``bound``."""
    if isinstance(x, bool) or not isinstance(x, int | float):
        raise ConfigError(f"{name}: expected a number, got {_kind(x)} {x!r}")
    x = float(x)
    _check(math.isfinite(x), name, f"must be finite, got {x}")
    if positive:
        _check(x > 0, name, f"must be > 0, got {x}")
    if nonneg:
        _check(x >= 0, name, f"must be >= 0, got {x}")
    if bound is not None:
        _check(
            bound.lo <= x <= bound.hi,
            name,
            f"must be in [{bound.lo:g}, {bound.hi:g}] {bound.unit} "
            f"(input bounds, docs/parameters.md), got {x:g}",
        )
    return x


def _integer(name: str, x: Any, lo: int, hi: int) -> int:
    _check(
        isinstance(x, int) and not isinstance(x, bool) and lo <= x <= hi,
        name,
        f"must be an integer in [{lo}, {hi}], got {x!r}",
    )
    return int(x)


def _vec2(
    name: str, v: Any, bound: Bound | None = None, what: str = "[x, y]"
) -> tuple[float, float]:
    if not isinstance(v, list | tuple) or len(v) != 2:
        raise ConfigError(f"{name}: expected {what}, got {v!r}")
    return (_finite(f"{name}[0]", v[0], bound=bound), _finite(f"{name}[1]", v[1], bound=bound))


def _kind(value: Any) -> str:
    """The TOML/JSON kind of ``value``, for a message: "a table", "an array", ..."""
    if isinstance(value, Mapping):
        return "a table"
    if isinstance(value, list | tuple):
        return "an array"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, int):
        return "an integer"
    if isinstance(value, float):
        return "a float"
    return f"a {type(value).__name__}"


def _table(doc: Mapping[str, Any], key: str, label: str | None = None) -> dict[str, Any]:
    """``doc[key]`` (a table; none: empty); ConfigError "[key]: expected a table"."""
    value = doc.get(key, {})
    if not isinstance(value, Mapping):
        raise ConfigError(f"{label or f'[{key}]'}: expected a table, got {_kind(value)}")
    return dict(value)


def _tables(doc: Mapping[str, Any], key: str) -> list[dict[str, Any]]:
    """``doc[key]`` (an array of tables; none: empty); ConfigError "[[key]]: expected ..."."""
    value = doc.get(key, [])
    if not isinstance(value, list | tuple) or not all(isinstance(t, Mapping) for t in value):
        shape = _kind(value)
        if isinstance(value, list | tuple):
            shape += " of " + ", ".join(sorted({_kind(t) for t in value}))
        raise ConfigError(
            f"[[{key}]]: expected an array of tables (one [[{key}]] section each), got {shape}"
        )
    return [dict(t) for t in value]


def scenario_name(name: str) -> str:
    """``name`` made fit for the default run id "<name>-<date>-<time>-<pid>": every
    character outside [A-Za-z0-9_.-] becomes "-", at most NAME_MAX characters
    ("my scenario!" -> "my-scenario-")."""
    return _NAME_UNSAFE.sub("-", name)[:NAME_MAX] or "scenario"


@dataclass(frozen=True)
class WorldConfig:
    """The paper's scenario (Section 5) and the robots' common limits.

    Defaults: 30 robots uniform in a 20 m × 20 m square, v_x, v_y ~ U[1, 2] m/s,
    s_i = 0.1 m, v_max = 2 m/s, a_max = 0.1 m/s². The ranges are chosen from the
    limits (docs/parameters.md): l^s must cover the head-on safe distance of eq. 11
    at the largest relative speed 2·v_max (8.0 m) plus one control step of closing
    (0.4 m at ΔT_c = 0.1 s; 10 m also covers ΔT_c up to 0.5 s); l^R = 8 m keeps the
    initial flooding graph connected with ~10 neighbours. ΔT_c = ΔT = 0.1 s: the
    coarsest period that converges on at least 19 of 20 seeds of the paper scenario
    with no collision from a safe start (benchmarks/fidelity.py, docs/parameters.md).
    """

    robots: int = 30
    area: tuple[float, float] = (20.0, 20.0)
    seed: int = 0
    duration: float = 60.0
    beacon_period: float = 0.1  # ΔT, s
    control_period: float = 0.1  # ΔT_c, s
    comm_range: float = 8.0  # l^R, m
    sense_range: float = 10.0  # l^s, m
    radius: float = 0.1  # s_i, m
    v_max: float = 2.0  # m/s
    a_max: float = 0.1  # m/s²
    v_init: tuple[float, float] = (1.0, 2.0)  # v_x, v_y ~ U[lo, hi], m/s
    # Random placement (deploy/placement.py): every pair inside X^S and centres at least
    # this far apart (m); 0.5 m leaves a 0.3 m gap, above the controller's 0.05 m margin.
    min_spacing: float = 0.5

    def __post_init__(self) -> None:
        _check(
            isinstance(self.robots, int) and not isinstance(self.robots, bool) and self.robots >= 1,
            "world.robots",
            f"must be an integer >= 1, got {self.robots!r}",
        )
        _check(
            self.robots <= MAX_ROBOTS, "world.robots", f"at most {MAX_ROBOTS}, got {self.robots}"
        )
        _check(
            isinstance(self.seed, int) and not isinstance(self.seed, bool) and self.seed >= 0,
            "world.seed",
            f"must be an integer >= 0, got {self.seed!r}",
        )
        for name in ("duration", "beacon_period", "control_period"):
            _finite(f"world.{name}", getattr(self, name), positive=True, bound=TIME)
        for name, bound in _ROBOT_LIMITS.items():
            _finite(f"world.{name}", getattr(self, name), positive=True, bound=bound)
        _finite("world.min_spacing", self.min_spacing, nonneg=True, bound=SPACING)
        _check(
            isinstance(self.area, tuple) and len(self.area) == 2,
            "world.area",
            f"expected [W, H] in m, got {self.area!r}",
        )
        for k, side in enumerate(self.area):
            _finite(f"world.area[{k}]", side, positive=True, bound=LENGTH)
        _check(
            isinstance(self.v_init, tuple),
            "world.v_init",
            f"expected [lo, hi] in m/s, got {self.v_init!r}",
        )
        _vec2("world.v_init", self.v_init, VELOCITY, what="[lo, hi] in m/s")
        _check(self.v_init[0] <= self.v_init[1], "world.v_init", "expected [lo, hi] with lo <= hi")
        _check(
            self.beacon_period >= self.control_period,
            "world.beacon_period",
            f"ΔT ({self.beacon_period}) must be >= ΔT_c ({self.control_period})",
        )
        ratio = self.beacon_period / self.control_period
        _check(
            abs(ratio - round(ratio)) < 1e-9,
            "world.beacon_period",
            f"ΔT ({self.beacon_period}) must be a whole multiple of ΔT_c ({self.control_period})",
        )
        _check(
            self.duration >= self.control_period,
            "world.duration",
            "must be at least one control period",
        )
        ticks = self.duration / self.control_period
        _check(
            abs(ticks - round(ticks)) < 1e-9 * max(1.0, ticks),
            "world.duration",
            f"{self.duration:g} s is not a whole number of control periods "
            f"(ΔT_c = {self.control_period:g} s); give "
            + " or ".join(
                f"{n * self.control_period:g} s"
                for n in sorted({max(1, math.floor(ticks)), math.ceil(ticks)})
            ),
        )
        _check(
            ticks <= MAX_TICKS,
            "world.duration",
            f"{self.duration:g} s at ΔT_c = {self.control_period:g} s is {ticks:.3g} ticks; "
            f'at most {MAX_TICKS:.0e} (MAX_TICKS, docs/parameters.md "Input bounds")',
        )
        _check(
            self.robots * ticks <= MAX_ROBOT_TICKS,
            "world.duration",
            f"{self.robots} robots x ticks {ticks:.3g} = {self.robots * ticks:.3g} robot-ticks; "
            f"at most {MAX_ROBOT_TICKS:.0e} (MAX_ROBOT_TICKS: the recorder keeps every "
            f'robot\'s state every tick, docs/parameters.md "Input bounds")',
        )

    @property
    def ticks(self) -> int:
        return round(self.duration / self.control_period)

    @property
    def beacon_every(self) -> int:
        return round(self.beacon_period / self.control_period)


@dataclass(frozen=True)
class AgentConfig:
    """How every agent runs: the controller, the LMST variant, the neighbour TTL."""

    controller: str = "safe"
    lmst_variant: str = "directed"
    ttl_periods: float = 3.0  # neighbour-table TTL in units of ΔT
    l_max: int = 8  # logical-neighbour slots of the convex program
    s_max: int = 12  # sensed-object slots of the convex program

    def __post_init__(self) -> None:
        _check(
            self.controller in CONTROLLERS,
            "agent.controller",
            f"must be one of {CONTROLLERS}, got {self.controller!r}",
        )
        _check(
            self.lmst_variant in LMST_VARIANTS,
            "agent.lmst_variant",
            f"must be one of {LMST_VARIANTS}, got {self.lmst_variant!r}",
        )
        _finite("agent.ttl_periods", self.ttl_periods, positive=True)
        # Slot counts of the convex program: its parameter shapes (agents/controller.py).
        _integer("agent.l_max", self.l_max, 1, 32)
        _integer("agent.s_max", self.s_max, 1, 64)


@dataclass(frozen=True)
class FaultsConfig:
    """What a run does when a part of it fails (SPEC §10; scenario table ``[faults]``).

    ``on_agent_failure``: ``continue`` (the robot is failed from that tick, like the
    ``kill`` event, and the swarm goes on), ``restart`` (also start a fresh agent
    process, after ``restart_backoff_s`` doubling with every restart, at most
    ``max_restarts`` per robot) or ``fail`` (the run fails, naming the agent).
    ``missed_deadlines``: under the sim clock, an agent that misses this many
    consecutive deadlines is failed too. ``outage_timeout_s``: how long the world
    holds the lockstep (sim clock) or waits (realtime) for a lost router and the
    agents behind it to come back before it fails the run.
    """

    on_agent_failure: str = "continue"
    max_restarts: int = 3
    restart_backoff_s: float = 0.5
    missed_deadlines: int = 3
    outage_timeout_s: float = 30.0

    def __post_init__(self) -> None:
        _check(
            self.on_agent_failure in FAILURE_POLICIES,
            "faults.on_agent_failure",
            f"must be one of {FAILURE_POLICIES}, got {self.on_agent_failure!r}",
        )
        for name in ("max_restarts", "missed_deadlines"):
            value = getattr(self, name)
            _check(
                isinstance(value, int) and not isinstance(value, bool) and value >= 0,
                f"faults.{name}",
                f"must be an integer >= 0, got {value!r}",
            )
        _check(self.missed_deadlines >= 1, "faults.missed_deadlines", "must be >= 1")
        _finite("faults.restart_backoff_s", self.restart_backoff_s, nonneg=True)
        _finite("faults.outage_timeout_s", self.outage_timeout_s, positive=True)


@dataclass(frozen=True)
class RobotSpec:
    """One robot's initial state and limits (explicit in a resolved config)."""

    id: int
    pos: tuple[float, float]
    vel: tuple[float, float]
    radius: float
    v_max: float
    a_max: float
    comm_range: float
    sense_range: float

    def __post_init__(self) -> None:
        name = f"robots[{self.id}]"
        _check(
            isinstance(self.id, int) and not isinstance(self.id, bool) and self.id >= 0,
            f"{name}.id",
            "must be an integer >= 0",
        )
        _vec2(f"{name}.pos", self.pos, COORD)
        _vec2(f"{name}.vel", self.vel, VELOCITY)
        for f, bound in _ROBOT_LIMITS.items():
            _finite(f"{name}.{f}", getattr(self, f), positive=True, bound=bound)
        speed = math.hypot(*self.vel)
        _check(
            speed <= self.v_max * (1 + 1e-12),
            f"{name}.vel",
            f"initial speed {speed!r} m/s exceeds v_max {self.v_max!r} m/s by "
            f"{speed - self.v_max:.3g} m/s (eq. 1)",
        )


@dataclass(frozen=True)
class ObstacleSpec:
    """A circular obstacle moving at constant velocity ([0, 0] for static)."""

    id: int
    pos: tuple[float, float]
    vel: tuple[float, float]
    radius: float

    def __post_init__(self) -> None:
        name = f"obstacles[{self.id}]"
        _vec2(f"{name}.pos", self.pos, COORD)
        _vec2(f"{name}.vel", self.vel, VELOCITY)
        _finite(f"{name}.radius", self.radius, positive=True, bound=LENGTH)


@dataclass(frozen=True)
class SwarmConfig:
    """Everything a run needs. `robots` is empty until :func:`resolve` fills it."""

    world: WorldConfig = field(default_factory=WorldConfig)
    agent: AgentConfig = field(default_factory=AgentConfig)
    faults: FaultsConfig = field(default_factory=FaultsConfig)
    channel: dict[str, Any] = field(default_factory=lambda: {"loss": "none"})
    robots: tuple[RobotSpec, ...] = ()
    obstacles: tuple[ObstacleSpec, ...] = ()
    events: tuple[dict[str, Any], ...] = ()
    run_id: str = "run"
    clock: str = "sim"
    backend: str = "zenoh"
    agents_per_process: int | str = "auto"  # K, or "auto" (resolve: auto_packing)
    deadline_s: float = 10.0  # how long the world waits for a command (sim: each tick's)
    name: str = "paper"
    #: the scenario file's [[events]] index of each of ``events`` (empty: its position),
    #: which every message names: ``--robots`` may leave events out (:func:`events_within`).
    #: Not part of the run: left out of :meth:`to_dict`, so of config.json and the digests.
    event_numbers: tuple[int, ...] = field(default=(), compare=False)

    def __post_init__(self) -> None:
        _check(
            isinstance(self.run_id, str) and bool(_RUN_ID.match(self.run_id)),
            "run_id",
            f"must match [A-Za-z0-9_-]{{1,64}}, got {self.run_id!r:.80}",
        )
        _check(isinstance(self.name, str), "name", f"expected a string, got {self.name!r}")
        _check(self.clock in CLOCKS, "clock", f"must be one of {CLOCKS}, got {self.clock!r}")
        _check(
            self.backend in BACKENDS, "backend", f"must be one of {BACKENDS}, got {self.backend!r}"
        )
        k = self.agents_per_process
        _check(
            k == "auto" or (isinstance(k, int) and not isinstance(k, bool) and k >= 1),
            "agents_per_process",
            f"must be an integer >= 1 or 'auto', got {k!r}",
        )
        _finite("deadline_s", self.deadline_s, positive=True)
        if self.robots:
            ids = [r.id for r in self.robots]
            _check(
                ids == list(range(len(ids))),
                "robots",
                "ids must be 0..N-1 in order",
            )
            _check(
                len(self.robots) == self.world.robots,
                "world.robots",
                f"is {self.world.robots} but {len(self.robots)} [[robots]] are given",
            )
        if self.event_numbers:
            numbers = list(self.event_numbers)
            _check(
                len(numbers) == len(self.events) and numbers == sorted(set(numbers)),
                "event_numbers",
                f"expected {len(self.events)} increasing indices (one an event), got {numbers}",
            )

    def event_number(self, i: int) -> int:
        """The scenario file's [[events]] index of ``events[i]``."""
        return self.event_numbers[i] if self.event_numbers else i

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        del d["event_numbers"]
        return d

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)


def _only_known(table: Mapping[str, Any], known: set[str], label: str) -> None:
    """ConfigError "<label>: unknown key(s) ..." unless every key of ``table`` is known."""
    unknown = set(table) - known
    if unknown:
        raise ConfigError(f"{label}: unknown key(s) {sorted(unknown)}; known: {sorted(known)}")


def _build(cls: type, table: Mapping[str, Any], label: str) -> Any:
    """``cls(**table)``, arrays as tuples; ConfigError "<label>: unknown/missing key(s)"."""
    _only_known(table, {f.name for f in fields(cls)}, label)
    required = {
        f.name for f in fields(cls) if f.default is MISSING and f.default_factory is MISSING
    }
    missing = required - set(table)
    if missing:
        raise ConfigError(f"{label}: missing key(s) {sorted(missing)}")
    kw = {k: tuple(v) if isinstance(v, list) else v for k, v in table.items()}
    try:
        return cls(**kw)
    except TypeError as exc:
        raise ConfigError(f"{label}: {exc}") from exc


def _robot_from_table(i: int, t: dict[str, Any], world: WorldConfig) -> RobotSpec:
    name = f"[[robots]][{i}]"
    _only_known(t, {"pos", "vel", *_ROBOT_LIMITS, "id"}, name)
    if "id" in t and t["id"] != i:
        raise ConfigError(f"{name}.id: robots must be listed in id order 0..N-1")
    if "pos" not in t:
        raise ConfigError(f"{name}.pos: required")
    limits = {
        f: _finite(f"{name}.{f}", t.get(f, getattr(world, f)), positive=True, bound=bound)
        for f, bound in _ROBOT_LIMITS.items()
    }
    return RobotSpec(
        id=i,
        pos=_vec2(f"{name}.pos", t["pos"], COORD),
        vel=_vec2(f"{name}.vel", t.get("vel", [0.0, 0.0]), VELOCITY),
        **limits,
    )


def _obstacle_from_table(i: int, t: dict[str, Any]) -> ObstacleSpec:
    name = f"[[obstacles]][{i}]"
    _only_known(t, {"pos", "vel", "radius"}, name)
    if "pos" not in t:
        raise ConfigError(f"{name}.pos: required")
    return ObstacleSpec(
        id=i,
        pos=_vec2(f"{name}.pos", t["pos"], COORD),
        vel=_vec2(f"{name}.vel", t.get("vel", [0.0, 0.0]), VELOCITY),
        radius=_finite(f"{name}.radius", t.get("radius", 0.5), positive=True, bound=LENGTH),
    )


def load_scenario(path: Path | str | None) -> SwarmConfig:
    """Read a scenario TOML (default: the shipped paper scenario) into a config."""
    if path is None:
        file: Any = resources.files("deploy.scenarios").joinpath("paper.toml")
        source = "paper.toml"
    else:
        p = Path(path)
        file, source = p, str(p)
        if not p.is_file():
            # A bare name picks a shipped scenario: --scenario head_on
            file = resources.files("deploy.scenarios").joinpath(p.name)
            if not p.suffix:
                file = resources.files("deploy.scenarios").joinpath(p.name + ".toml")
            if not file.is_file():
                if p.is_dir():
                    raise ConfigError(f"scenario: {path} is a directory, not a scenario file")
                if p.exists():  # a FIFO, a device: nothing to read a scenario from
                    raise ConfigError(f"scenario: {path} is not a regular file")
                raise ConfigError(f"scenario: no such file {path} (and no shipped scenario)")
            source = file.name
    try:
        text = read_text_file(file) if isinstance(file, Path) else file.read_text("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(
            f"scenario {source}: not UTF-8 text ({exc.reason} at byte {exc.start}); "
            "a scenario is a TOML file"
        ) from exc
    except OSError as exc:
        raise ConfigError(f"scenario {source}: cannot read it: {exc.strerror or exc}") from exc
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"scenario {source}: invalid TOML: {exc}") from exc
    return config_from_dict(doc, name=Path(source).stem)


def config_from_dict(doc: Mapping[str, Any], name: str = "scenario") -> SwarmConfig:
    """The config of a scenario document (parsed TOML); ConfigError names the field.

    The name (``name = ...``, else ``name``) is kept as :func:`scenario_name` makes it,
    since the default run id is built from it.
    """
    if not isinstance(doc, Mapping):
        raise ConfigError(f"scenario: expected a table, got {_kind(doc)}")
    known = {"world", "agent", "faults", "channel", "robots", "obstacles", "events", "name"}
    unknown = set(doc) - known
    if unknown:
        raise ConfigError(f"scenario: unknown table(s) {sorted(unknown)}; known: {sorted(known)}")
    world_t = _table(doc, "world")
    robots_t = _tables(doc, "robots")
    if robots_t and "robots" not in world_t:
        world_t["robots"] = len(robots_t)
    world = _build(WorldConfig, world_t, "[world]")
    agent = _build(AgentConfig, _table(doc, "agent"), "[agent]")
    faults = _build(FaultsConfig, _table(doc, "faults"), "[faults]")
    robots = tuple(_robot_from_table(i, t, world) for i, t in enumerate(robots_t))
    obstacles = tuple(_obstacle_from_table(i, t) for i, t in enumerate(_tables(doc, "obstacles")))
    channel = _table(doc, "channel") if "channel" in doc else {"loss": "none"}
    events = tuple(_tables(doc, "events"))
    title = doc.get("name", name)
    _check(isinstance(title, str), "name", f"expected a string, got {_kind(title)} {title!r}")
    return SwarmConfig(
        world=world,
        agent=agent,
        faults=faults,
        channel=channel,
        robots=robots,
        obstacles=obstacles,
        events=events,
        name=scenario_name(title),
    )


def parse_area(value: Any) -> tuple[float, float]:
    """``(W, H)`` in m from ``[W, H]``, ``(W, H)`` or the text ``"W,H"`` (``--area``)."""
    if isinstance(value, str):
        parts = [p.strip() for p in value.replace("x", ",").split(",")]
        try:
            value = [float(p) for p in parts]
        except ValueError:
            raise ConfigError(f"area: expected W,H in m, got {value!r}") from None
    if not isinstance(value, list | tuple) or len(value) != 2:
        raise ConfigError(f"area: expected W,H in m, got {value!r}")
    return (
        _finite("area[0]", value[0], positive=True, bound=LENGTH),
        _finite("area[1]", value[1], positive=True, bound=LENGTH),
    )


def density_area(world: WorldConfig, robots: int) -> tuple[float, float]:
    """The area that keeps ``world``'s density for ``robots`` robots (m × m).

    Each side scales by sqrt(N / N0), N0 = ``world.robots``: the paper's 30 robots in
    20 m × 20 m become 1000 robots in 115.5 m × 115.5 m (docs/parameters.md).
    """
    scale = math.sqrt(robots / world.robots)
    return (world.area[0] * scale, world.area[1] * scale)


def with_overrides(cfg: SwarmConfig, **over: Any) -> SwarmConfig:
    """Apply command-line overrides (None means: keep the scenario's value).

    ``robots=N`` without ``area`` keeps the scenario's density (:func:`density_area`);
    ``area=(W, H)`` (or ``"W,H"``) sets the area explicitly.
    """
    if over.get("area") is not None:
        over["area"] = parse_area(over["area"])
    world_over = {
        k: over.pop(k)
        for k in list(over)
        if k in {f.name for f in fields(WorldConfig)} and over[k] is not None
    }
    n_new = world_over.get("robots")
    if (
        n_new is not None
        and "area" not in world_over
        and not cfg.robots
        and isinstance(n_new, int)
        and n_new >= 1
        and n_new != cfg.world.robots
    ):
        world_over["area"] = density_area(cfg.world, n_new)
    agent_over = {
        k: over.pop(k)
        for k in list(over)
        if k in {f.name for f in fields(AgentConfig)} and over[k] is not None
    }
    loss = over.pop("loss", None)
    channel = channel_overrides(
        cfg.channel,
        loss=loss,
        loss_model=over.pop("loss_model", None),
        delay=over.pop("delay", None),
        jitter=over.pop("jitter", None),
    )
    if loss is not None:
        _warn_loss_replaced(cfg, loss)
    top = {k: v for k, v in over.items() if v is not None}
    world = cfg.world
    robots = cfg.robots
    if world_over:
        if robots and "robots" in world_over and world_over["robots"] != len(robots):
            raise ConfigError(
                f"--robots {world_over['robots']}: the scenario lists {len(robots)} explicit robots"
            )
        world = replace(world, **world_over)
        if world.robots < cfg.world.robots and cfg.events:
            # The scenario's own mistakes first.
            _check_events(cfg.events, cfg.world.robots, cfg.channel, cfg.event_numbers)
            cfg = events_within(cfg, world.robots)
        if robots:
            # Limits given on the command line apply to explicit robots too.
            lim = {
                k: world_over[k]
                for k in ("radius", "v_max", "a_max", "comm_range", "sense_range")
                if k in world_over
            }
            if lim:
                robots = tuple(replace(r, **lim) for r in robots)
    agent = replace(cfg.agent, **agent_over) if agent_over else cfg.agent
    faults_over = {k: top.pop(k) for k in list(top) if k in {f.name for f in fields(FaultsConfig)}}
    faults = replace(cfg.faults, **faults_over) if faults_over else cfg.faults
    return replace(
        cfg, world=world, agent=agent, faults=faults, channel=channel, robots=robots, **top
    )


def _warn_loss_replaced(cfg: SwarmConfig, loss: float) -> None:
    """--loss sets the channel the run starts with; a scenario's channel change that names
    a loss model replaces it from its time on (delay and jitter carry over): say so."""
    for event in cfg.events:  # not checked yet: check_channel_and_events names what is wrong
        if not isinstance(event, Mapping) or event.get("type") != "channel_change":
            continue
        change = event.get("channel")
        if isinstance(change, Mapping) and "loss" in change:
            _LOG.warning(
                "--loss %g holds until t = %s s, where scenario %s's channel_change sets "
                "loss = %s (a channel change replaces the loss model; docs/world.md)",
                loss,
                event.get("t"),
                cfg.name,
                change["loss"],
            )
            return


LOSS_MODELS = ("bernoulli", "gilbert_elliott", "distance")
GE_P_BG = 0.25  # Gilbert–Elliott bad→good probability: mean burst of 4 transmissions


def channel_overrides(
    channel: dict[str, Any],
    loss: float | None = None,
    loss_model: str | None = None,
    delay: float | None = None,
    jitter: float | None = None,
) -> dict[str, Any]:
    """The channel of `--loss P [--loss-model M] [--delay S] [--jitter S]`.

    `P` is the mean loss rate whatever the model: Bernoulli(P); Gilbert–Elliott with
    loss_good = 0, loss_bad = 1, p_bg = 0.25 and p_gb set so that the stationary
    bad-state probability is P (bursts of 4 on average); distance-dependent with
    p(d) = 2P·(d/l^R)², whose mean over a uniform disk is P (docs/parameters.md).
    """
    out = dict(channel)
    if loss is not None:
        _check(0.0 <= loss <= 1.0, "--loss", f"must be in [0, 1], got {loss}")
        model = loss_model or "bernoulli"
        _check(model in LOSS_MODELS, "--loss-model", f"must be one of {LOSS_MODELS}")
        keep = {k: v for k, v in out.items() if k in ("delay_s", "jitter_s")}
        if loss == 0:
            out = {**keep, "loss": "none"}
        elif model == "bernoulli":
            out = {**keep, "loss": "bernoulli", "p": float(loss)}
        elif model == "gilbert_elliott":
            most = 1.0 / (1.0 + GE_P_BG)  # p_gb = 1: bad after every good transmission
            _check(
                loss <= most,
                "--loss",
                f"{loss:g} with gilbert_elliott: at most {most:g} (p_bg = {GE_P_BG:g}, bursts "
                "of 4 on average); give the model's parameters in [channel] for more",
            )
            out = {
                **keep,
                "loss": "gilbert_elliott",
                "p_gb": min(1.0, loss * GE_P_BG / (1.0 - loss)),
                "p_bg": GE_P_BG,
                "loss_good": 0.0,
                "loss_bad": 1.0,
            }
        else:
            _check(
                loss <= 0.5,
                "--loss",
                f"{loss:g} with distance: at most 0.5 (p(d) = 2P·(d/l^R)² reaches 1 at the "
                "range); give the model's parameters in [channel] for more",
            )
            out = {
                **keep,
                "loss": "distance",
                "p0": 0.0,
                "p1": min(1.0, 2.0 * loss),
                "exponent": 2.0,
            }
    elif loss_model is not None:
        raise ConfigError("--loss-model: needs --loss P (the mean loss rate)")
    if delay is not None:
        out["delay_s"] = _finite("--delay", delay, nonneg=True)
    if jitter is not None:
        out["jitter_s"] = _finite("--jitter", jitter, nonneg=True)
    return out


def sample_robots(
    world: WorldConfig, obstacles: tuple[ObstacleSpec, ...] = ()
) -> tuple[RobotSpec, ...]:
    """The paper's random placement, reproducible from `world.seed`.

    Positions uniform in the area, v_x, v_y ~ U[v_init] scaled down to v_max when the
    norm exceeds it (eq. 1 holds from the start, docs/parameters.md), drawn by
    rejection so that every pair starts inside the safety region X^S of eqs. 10–14,
    `min_spacing` apart, and clear of every obstacle's safety region
    (deploy/placement.py, docs/safety.md "Safe starts"). Raises ConfigError, saying how
    many robots fitted and suggesting an area, when the area is too small for N.
    """
    from deploy.placement import place_robots

    placed = place_robots(
        world.robots,
        world.area,
        seed=world.seed,
        radius=world.radius,
        v_max=world.v_max,
        a_max=world.a_max,
        v_init=world.v_init,
        min_spacing=world.min_spacing,
        obstacle_pos=np.array([o.pos for o in obstacles], dtype=float).reshape(-1, 2),
        obstacle_vel=np.array([o.vel for o in obstacles], dtype=float).reshape(-1, 2),
        obstacle_radius=np.array([o.radius for o in obstacles], dtype=float),
    )
    pos, vel = placed.pos, placed.vel
    return tuple(
        RobotSpec(
            id=i,
            pos=(float(pos[i, 0]), float(pos[i, 1])),
            vel=(float(vel[i, 0]), float(vel[i, 1])),
            radius=world.radius,
            v_max=world.v_max,
            a_max=world.a_max,
            comm_range=world.comm_range,
            sense_range=world.sense_range,
        )
        for i in range(world.robots)
    )


#: up to this many robots, `--agents-per-process auto` gives every robot its own process
AUTO_ONE_PROCESS_MAX = 100
#: under the wall clock, up to this many robots per core get a process each
AUTO_REALTIME_ONE_PROCESS_PER_CORE = 25
#: agent processes per core beyond those limits: sim clock, wall clock
AUTO_PROCESSES_PER_CORE = {"sim": 4, "realtime": 5}


def auto_packing(n_robots: int, cores: int | None = None, clock: str = "sim") -> int:
    """Robots per agent process for `--agents-per-process auto`.

    One process per robot (the design card) up to AUTO_ONE_PROCESS_MAX robots under the
    sim clock, and up to AUTO_REALTIME_ONE_PROCESS_PER_CORE robots per core under the
    wall clock, where the host's scheduling is part of the result: at 100 robots on 2
    cores, 100 processes spent 2.4x the agents' CPU of 10 processes of 10 in timer and
    message wake-ups and pushed the beacon latency's p99 from ~35 to ~130 ms
    (docs/performance.md, "Realtime clock at 100 robots"). Beyond, a few agent processes
    per core (AUTO_PROCESSES_PER_CORE), each with its share of the robots.
    """
    n_cores = cores or os.cpu_count() or 2
    limit = AUTO_ONE_PROCESS_MAX if clock == "sim" else AUTO_REALTIME_ONE_PROCESS_PER_CORE * n_cores
    if n_robots <= limit:
        return 1
    processes = AUTO_PROCESSES_PER_CORE[clock] * n_cores
    return max(1, math.ceil(n_robots / processes))


def _check_events(
    events: Any, n_robots: int, channel: Mapping[str, Any], numbers: tuple[int, ...] = ()
) -> None:
    """ConfigError "[channel]: ..." unless ``channel`` is valid, then "[[events]][i]
    (kind): ..." unless ``events`` are valid for ``n_robots`` robots over it (a channel
    change patches the one in force); ``i`` is the event's index in the scenario file,
    ``numbers[i]`` if given (:attr:`SwarmConfig.event_numbers`). The channel comes first
    on every path, so a scenario with both mistakes is told of the same one whatever its
    flags."""
    from world.channel import ChannelConfig
    from world.events import parse_events

    try:
        base = ChannelConfig.from_dict(channel)
    except ValueError as exc:
        raise ConfigError(f"[channel]: {exc}") from exc
    try:
        parse_events(list(events), n_robots=n_robots, channel=base, numbers=numbers)
    except ValueError as exc:
        # parse_events says "events[i] (kind): ..." or "events: ...": the scenario's [[events]]
        raise ConfigError(f"[[events]]{str(exc).removeprefix('events')}") from exc


def events_within(cfg: SwarmConfig, n_robots: int) -> SwarmConfig:
    """``cfg`` with its (valid) event tables for a swarm made smaller by ``--robots``: the
    robots 0..n_robots-1 only. A kill or restart of a robot that is not there is left
    out, as is a blackout of listed robots none of which is there; a blackout's or a
    partition's robots beyond the swarm are dropped from its lists (a partition left
    with one group cuts nothing: left out). Each change is logged as a warning; the
    events kept keep their index in the scenario file (``event_numbers``)."""
    kept: list[dict[str, Any]] = []
    numbers: list[int] = []
    for i, table in enumerate(cfg.events):
        event = dict(table)
        kind = event.get("type")
        what = f"scenario {cfg.name}: [[events]][{cfg.event_number(i)}] ({kind})"
        if kind in ("kill", "restart"):
            if event["robot"] >= n_robots:
                _LOG.warning("%s of robot %d: left out (%d robots)", what, event["robot"], n_robots)
                continue
        elif kind == "blackout" and event.get("robots"):
            ids = [r for r in event["robots"] if r < n_robots]
            if len(ids) < len(event["robots"]):
                if not ids and event.get("region") is None:
                    _LOG.warning("%s: none of its robots is in the swarm, left out", what)
                    continue
                _LOG.warning("%s: robots >= %d dropped from it", what, n_robots)
                event["robots"] = ids
        elif kind == "partition":
            groups = [[r for r in g if r < n_robots] for g in event["groups"]]
            groups = [g for g in groups if g]
            listed = sum(len(g) for g in groups)
            if listed < sum(len(g) for g in event["groups"]):
                if not groups or (len(groups) == 1 and listed == n_robots):
                    _LOG.warning("%s: cuts nothing among %d robots, left out", what, n_robots)
                    continue
                _LOG.warning("%s: robots >= %d dropped from its groups", what, n_robots)
                event["groups"] = groups
        kept.append(event)
        numbers.append(cfg.event_number(i))
    return replace(cfg, events=tuple(kept), event_numbers=tuple(numbers))


def check_channel_and_events(cfg: SwarmConfig) -> None:
    """ConfigError unless ``cfg``'s channel is a valid ChannelConfig, its events are
    valid and name only robots 0..N-1 (N = ``cfg.world.robots``), and its backend can
    run its clock: what :func:`resolve` and :func:`config_from_json` both check."""
    if cfg.backend == "inproc" and cfg.clock != "sim":
        raise ConfigError(
            f"clock {cfg.clock}: the in-process backend runs the sim clock only "
            "(backend zenoh for the wall clock)"
        )
    _check_events(cfg.events, cfg.world.robots, cfg.channel, cfg.event_numbers)
    _check_event_ticks(cfg)


def _check_event_ticks(cfg: SwarmConfig) -> None:
    """ConfigError naming the first of ``cfg``'s (valid) events that no tick of its
    ΔT_c can apply (world.events.without_a_tick): a blackout between two ticks did
    nothing, and events.jsonl logged it as applied."""
    from world.channel import ChannelConfig
    from world.events import resolve_events, without_a_tick

    events = resolve_events(cfg.events, channel=ChannelConfig.from_dict(cfg.channel))
    found = without_a_tick(events, cfg.world.control_period)
    if found:
        i, why = found[0]
        more = f" ({len(found) - 1} more like it)" if len(found) > 1 else ""
        raise ConfigError(
            f"[[events]][{cfg.event_number(i)}] ({events[i].type}): {why}; "
            f"put it on the tick grid{more}"
        )


def warn_late_events(cfg: SwarmConfig) -> list[int]:
    """Log a warning naming the events of ``cfg`` (valid) that start after the end of the
    run, which never happen, by their index in the scenario file; return their positions
    in ``cfg.events``. The run goes on."""
    from world.channel import ChannelConfig
    from world.events import resolve_events

    late = []
    events = resolve_events(cfg.events, channel=ChannelConfig.from_dict(cfg.channel))
    for i, event in enumerate(events):
        if event.time == cfg.world.duration:
            _LOG.warning(
                "scenario %s: [[events]][%d] (%s) at t = %g s is at the end of the run: it "
                "changes only the final sample (a kill there leaves its robot out of the "
                "final spread)",
                cfg.name,
                cfg.event_number(i),
                event.type,
                event.time,
            )
        if event.time > cfg.world.duration:
            late.append(i)
            _LOG.warning(
                "scenario %s: [[events]][%d] (%s) at t = %g s is after the end of the run "
                "(duration %g s), so it never happens",
                cfg.name,
                cfg.event_number(i),
                event.type,
                event.time,
                cfg.world.duration,
            )
    return late


def warn_short_ttl(cfg: SwarmConfig) -> bool:
    """Log a warning if a neighbour's entry expires before its next beacon can come
    (agent.ttl_periods < 1: the TTL is in units of ΔT); whether it did."""
    ttl = cfg.agent.ttl_periods
    if ttl >= 1.0:
        return False
    _LOG.warning(
        "agent.ttl_periods = %g: a neighbour's entry expires after %g s, before its next "
        "beacon (ΔT = %g s), so agents hold almost no neighbours",
        ttl,
        ttl * cfg.world.beacon_period,
        cfg.world.beacon_period,
    )
    return True


#: what follows from a range below the closest two robots' centres can come, when every
#: robot has it and when some do ({}: their ids). A beacon reaches as far as its sender's
#: comm_range, a robot senses as far as its own sense_range, centre to centre.
_OUT_OF_REACH = {
    "comm_range": ("no robot can ever hear another", "no robot can ever hear robot(s) {}"),
    "sense_range": ("no robot can ever sense another", "robot(s) {} can never sense another"),
}


def warn_ranges_below_contact(cfg: SwarmConfig) -> dict[str, list[int]]:
    """Log a warning for comm_range, and one for sense_range, if robots of ``cfg``
    (resolved) have it below the closest two robots' centres can come: the sum of the
    two smallest radii (m). Return the robots each warning names. The run goes on: a
    swarm that cannot hear or sense is a thing a user may study."""
    from world.initial import listed

    if len(cfg.robots) < 2:
        return {}
    small, next_small = sorted(r.radius for r in cfg.robots)[:2]
    contact = small + next_small
    found: dict[str, list[int]] = {}
    for key, (everyone, some) in _OUT_OF_REACH.items():
        short = [r for r in cfg.robots if getattr(r, key) < contact]
        if not short:
            continue
        found[key] = [r.id for r in short]
        lo, hi = min(getattr(r, key) for r in short), max(getattr(r, key) for r in short)
        if len(short) == len(cfg.robots):
            what = everyone
        else:
            what = some.format(listed([str(r.id) for r in short]))
        _LOG.warning(
            "scenario %s: %s = %s m is below %g m, the closest two robots' centres can "
            "come (radii %g m + %g m), so %s",
            cfg.name,
            key,
            f"{lo:g}" if lo == hi else f"{lo:g} to {hi:g}",
            contact,
            small,
            next_small,
            what,
        )
    return found


def resolve(cfg: SwarmConfig) -> SwarmConfig:
    """Fill in random robots (if none are explicit) and check the whole scenario.

    ``agents_per_process = "auto"`` becomes a number (:func:`auto_packing`). The
    channel and the events are checked (:func:`check_channel_and_events`) before the
    robots are placed.

    Explicit robots may start outside the safety region or far outside the area, any
    robot may sense too short for eq. 11, a robot's comm_range or sense_range may not
    reach the closest another robot can be, and an event may come after the end of the
    run: the run goes on, and a warning names the pairs, robots, ranges or events
    (:func:`deploy.placement.warn_unsafe_starts`, :func:`~deploy.placement.warn_short_sensing`,
    :func:`~deploy.placement.warn_outside_area`, :func:`warn_ranges_below_contact`,
    :func:`warn_late_events`).
    """
    from deploy.placement import warn_outside_area, warn_short_sensing, warn_unsafe_starts

    check_channel_and_events(cfg)
    robots = cfg.robots or sample_robots(cfg.world, cfg.obstacles)
    k = cfg.agents_per_process
    packing = auto_packing(len(robots), clock=cfg.clock) if k == "auto" else k
    out = replace(cfg, robots=robots, agents_per_process=packing)
    warn_late_events(out)
    warn_short_ttl(out)
    warn_unsafe_starts(out)
    warn_short_sensing(out)
    warn_ranges_below_contact(out)
    warn_outside_area(out)
    return out


#: the keys of a resolved config's JSON document (SwarmConfig.to_json: not event_numbers)
_JSON_KEYS = {f.name for f in fields(SwarmConfig)} - {"event_numbers"}
#: keys an older config.json may lack (they take their defaults)
_JSON_OPTIONAL = {"faults"}


def config_from_json(text: str) -> SwarmConfig:
    """Inverse of :meth:`SwarmConfig.to_json` (the resolved config of a run).

    ConfigError for a document that is not JSON, not an object, or lacks or adds keys,
    and for any value :func:`resolve` would refuse (the channel and events included,
    :func:`check_channel_and_events`). No warnings: the run that wrote it gave them.
    """
    try:
        d = json.loads(text)
    except (json.JSONDecodeError, RecursionError) as exc:
        raise ConfigError(f"config: not JSON: {exc}") from exc
    if not isinstance(d, dict):
        raise ConfigError(f"config: expected a JSON object, got {_kind(d)}")
    missing = _JSON_KEYS - _JSON_OPTIONAL - set(d)
    if missing:
        raise ConfigError(f"config: missing key(s) {sorted(missing)}")
    unknown = set(d) - _JSON_KEYS
    if unknown:
        raise ConfigError(f"config: unknown key(s) {sorted(unknown)}")
    top = {
        k: d[k] for k in ("run_id", "clock", "backend", "agents_per_process", "deadline_s", "name")
    }
    if not _tables(d, "robots"):
        raise ConfigError(
            "config: robots: a resolved config lists every robot (as the run's config.json "
            "does), got none"
        )
    cfg = SwarmConfig(
        world=_build(WorldConfig, _table(d, "world"), "[world]"),
        agent=_build(AgentConfig, _table(d, "agent"), "[agent]"),
        faults=_build(FaultsConfig, _table(d, "faults"), "[faults]"),
        channel=_table(d, "channel"),
        robots=tuple(
            _build(RobotSpec, r, f"[[robots]][{i}]") for i, r in enumerate(_tables(d, "robots"))
        ),
        obstacles=tuple(
            _build(ObstacleSpec, o, f"[[obstacles]][{i}]")
            for i, o in enumerate(_tables(d, "obstacles"))
        ),
        events=tuple(_tables(d, "events")),
        **top,
    )
    check_channel_and_events(cfg)
    if cfg.agents_per_process == "auto":  # edited in by hand: what resolve() makes of it
        packing = auto_packing(len(cfg.robots), clock=cfg.clock)
        cfg = replace(cfg, agents_per_process=packing)
    return cfg


def canonical(obj: Any) -> Any:
    """Integral floats as ints, tuples as lists: ``1`` and ``1.0`` are the same value."""
    if isinstance(obj, dict):
        return {k: canonical(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [canonical(v) for v in obj]
    if isinstance(obj, float) and obj.is_integer():
        return int(obj)
    return obj


def config_digest(cfg: SwarmConfig, leave_out: tuple[str, ...] = ("run_id",)) -> str:
    """SHA-256 (hex) of the resolved config without its top-level keys ``leave_out``.
    Without its run id: what makes two study cases the same run (deploy/sweep.py)."""
    d = cfg.to_dict()
    for key in leave_out:
        d.pop(key, None)
    text = json.dumps(canonical(d), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


#: what may differ between the roles of one run: its label, how this host packs its
#: agents, and how the run is supervised (the world's deadline and the fault policy,
#: which no agent acts on); the run id must be the same, or they would not hear each other
ROLE_DIGEST_LEAVES_OUT: tuple[str, ...] = (
    "run_id",
    "name",
    "backend",
    "agents_per_process",
    "deadline_s",
    "faults",
)


def role_digest(cfg: SwarmConfig) -> str:
    """The digest every role of a run announces (SPEC §10, "Configuration agreement"):
    the world refuses an agent whose resolved config has another one, as when hosts
    were started with another scenario, seed or flags."""
    return config_digest(cfg, ROLE_DIGEST_LEAVES_OUT)
