"""Scenario events (SPEC §6): blackouts, partitions, kill/restart of agents, channel changes.

Events come from `[[events]]` TOML tables with a "type" key. Times are simulation seconds.
Intervals are half-open, [t_start, t_end): a blackout starting at 10 s is in force at 10 s
and over at t_end. A robot is dead from its Kill time up to (excluding) its Restart time.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import MISSING, dataclass, field, fields
from typing import Any, ClassVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from world.channel import ChannelConfig, merge_channel

__all__ = [
    "Blackout",
    "ChannelChange",
    "Event",
    "EventSchedule",
    "Kill",
    "Partition",
    "Restart",
    "first_tick_from",
    "parse_events",
    "resolve_events",
    "without_a_tick",
]


def _time(field: str, value: object, allow_inf: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ValueError(f"{field}: expected a time in s, got {value!r}")
    out = float(value)
    if math.isnan(out) or (math.isinf(out) and not (allow_inf and out > 0)):
        raise ValueError(f"{field}: must be finite, got {out}")
    if out < 0.0:
        raise ValueError(f"{field}: must be >= 0, got {out}")
    return out


def _robot_id(field: str, value: object) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ValueError(f"{field}: expected an integer robot id, got {value!r}")
    if value < 0:
        raise ValueError(f"{field}: robot id must be >= 0, got {value}")
    return int(value)


def _robot_ids(field: str, value: object) -> tuple[int, ...]:
    if isinstance(value, str | bytes) or not isinstance(value, Iterable):
        raise ValueError(f"{field}: expected a list of robot ids, got {value!r}")
    ids = tuple(_robot_id(f"{field}[{k}]", v) for k, v in enumerate(value))
    if len(set(ids)) != len(ids):
        raise ValueError(f"{field}: robot ids must be unique, got {list(ids)}")
    return ids


@dataclass(frozen=True)
class Blackout:
    """Radios of `robots` and of robots inside `region` are dead during [t_start, t_end).

    region = (xmin, ymin, xmax, ymax) in m, navigation frame, bounds inclusive; membership is
    evaluated at each query from the robots' current positions. t_end may be +inf.
    """

    t_start: float
    t_end: float
    robots: tuple[int, ...] = ()
    region: tuple[float, float, float, float] | None = None
    type: ClassVar[str] = "blackout"

    def __post_init__(self) -> None:
        t_start = _time("t_start", self.t_start)
        t_end = _time("t_end", self.t_end, allow_inf=True)
        if t_end <= t_start:
            raise ValueError(f"t_end: must be > t_start ({t_start}), got {t_end}")
        robots = _robot_ids("robots", self.robots)
        region = None
        if self.region is not None:
            if isinstance(self.region, str | bytes) or not isinstance(self.region, Iterable):
                raise ValueError(f"region: expected [xmin, ymin, xmax, ymax], got {self.region!r}")
            vals = list(self.region)
            if len(vals) != 4:
                raise ValueError(f"region: expected [xmin, ymin, xmax, ymax], got {vals!r}")
            for k, v in enumerate(vals):
                if isinstance(v, bool) or not isinstance(v, int | float | np.integer | np.floating):
                    raise ValueError(f"region[{k}]: expected a number in m, got {v!r}")
                if not math.isfinite(float(v)):
                    raise ValueError(f"region[{k}]: must be finite, got {v}")
            xmin, ymin, xmax, ymax = (float(v) for v in vals)
            if not (xmin < xmax and ymin < ymax):
                raise ValueError(f"region: need xmin < xmax and ymin < ymax, got {vals!r}")
            region = (xmin, ymin, xmax, ymax)
        if not robots and region is None:
            raise ValueError("robots: a blackout needs robots, a region, or both")
        object.__setattr__(self, "t_start", t_start)
        object.__setattr__(self, "t_end", t_end)
        object.__setattr__(self, "robots", robots)
        object.__setattr__(self, "region", region)

    @property
    def time(self) -> float:
        return self.t_start

    def active(self, t: float) -> bool:
        return self.t_start <= t < self.t_end


@dataclass(frozen=True)
class Partition:
    """Links between robots of different `groups` are cut during [t_start, t_end).

    Robots listed in no group form one further implicit group together.
    """

    t_start: float
    t_end: float
    groups: tuple[tuple[int, ...], ...]
    type: ClassVar[str] = "partition"

    def __post_init__(self) -> None:
        t_start = _time("t_start", self.t_start)
        t_end = _time("t_end", self.t_end, allow_inf=True)
        if t_end <= t_start:
            raise ValueError(f"t_end: must be > t_start ({t_start}), got {t_end}")
        if isinstance(self.groups, str | bytes) or not isinstance(self.groups, Iterable):
            raise ValueError(f"groups: expected a list of lists of robot ids, got {self.groups!r}")
        groups = tuple(_robot_ids(f"groups[{g}]", grp) for g, grp in enumerate(self.groups))
        if not groups or any(not grp for grp in groups):
            raise ValueError("groups: need at least one non-empty group")
        seen: set[int] = set()
        for g, grp in enumerate(groups):
            dup = seen.intersection(grp)
            if dup:
                raise ValueError(f"groups[{g}]: robot(s) {sorted(dup)} already in another group")
            seen.update(grp)
        object.__setattr__(self, "t_start", t_start)
        object.__setattr__(self, "t_end", t_end)
        object.__setattr__(self, "groups", groups)

    @property
    def time(self) -> float:
        return self.t_start

    def active(self, t: float) -> bool:
        return self.t_start <= t < self.t_end

    def labels(self, size: int) -> NDArray[np.int64]:
        """(size,) group index per robot id; unlisted robots get the implicit group -1."""
        out = np.full(size, -1, dtype=np.int64)
        for g, grp in enumerate(self.groups):
            ids = np.asarray([r for r in grp if r < size], dtype=np.int64)
            out[ids] = g
        return out


@dataclass(frozen=True)
class _RobotEvent:
    """Something that happens to one robot's agent at time t (Kill, Restart)."""

    t: float
    robot: int

    def __post_init__(self) -> None:
        object.__setattr__(self, "t", _time("t", self.t))
        object.__setattr__(self, "robot", _robot_id("robot", self.robot))

    @property
    def time(self) -> float:
        return self.t


@dataclass(frozen=True)
class Kill(_RobotEvent):
    """The agent of `robot` dies at t: its radio is silent, it hears nothing, u = 0."""

    type: ClassVar[str] = "kill"


@dataclass(frozen=True)
class Restart(_RobotEvent):
    """The agent of a killed `robot` comes back at t."""

    type: ClassVar[str] = "restart"


@dataclass(frozen=True)
class ChannelChange:
    """From time t on, the channel uses `channel`, a ChannelConfig dict (see `config`).

    The dict is validated here and stored in its complete normalised form
    (ChannelConfig.to_dict()), so ChannelConfig.from_dict(event.channel) always works.
    A scenario's table gives a patch over the channel in force at t
    (:func:`~world.channel.merge_channel`); :func:`resolve_events` completes it.
    """

    t: float
    channel: dict[str, Any] = field(hash=False)
    type: ClassVar[str] = "channel_change"

    def __post_init__(self) -> None:
        object.__setattr__(self, "t", _time("t", self.t))
        channel: object = self.channel
        if isinstance(channel, ChannelConfig):
            config = channel
        elif isinstance(channel, Mapping):
            try:
                config = ChannelConfig.from_dict(channel)
            except ValueError as exc:
                raise ValueError(f"channel.{exc}") from exc
        else:
            raise ValueError(f"channel: expected a table, got {channel!r}")
        object.__setattr__(self, "channel", config.to_dict())

    @property
    def config(self) -> ChannelConfig:
        return ChannelConfig.from_dict(self.channel)

    @property
    def time(self) -> float:
        return self.t


Event = Blackout | Partition | Kill | Restart | ChannelChange
_EVENT_TYPES: dict[str, type[Event]] = {
    cls.type: cls for cls in (Blackout, Partition, Kill, Restart, ChannelChange)
}


def event_from_dict(d: Mapping[str, Any], channel: ChannelConfig | None = None) -> Event:
    """One event from its table, {"type": ..., fields...}; ValueError names the field.

    A channel change's table is a patch over `channel`, the channel in force at its time
    (None: the default channel); the event holds the complete channel.
    """
    if not isinstance(d, Mapping):
        raise ValueError(f"expected a table, got {type(d).__name__}")
    kind = d.get("type")
    if not isinstance(kind, str) or kind not in _EVENT_TYPES:
        raise ValueError(f"type: unknown event type {kind!r}; known: {sorted(_EVENT_TYPES)}")
    cls = _EVENT_TYPES[kind]
    known = {f.name for f in fields(cls)}
    unknown = sorted(str(k) for k in d if k != "type" and k not in known)
    if unknown:
        raise ValueError(f"{unknown[0]}: unknown key for a {kind} event; known: {sorted(known)}")
    for f in fields(cls):
        if f.default is MISSING and f.name not in d:
            raise ValueError(f"{f.name}: required for a {kind} event")
    args = {k: v for k, v in d.items() if k != "type"}
    if cls is ChannelChange:
        args["channel"] = merge_channel(channel, args["channel"])
    return cls(**args)


def event_to_dict(event: Event) -> dict[str, Any]:
    """Plain-data form of an event (for the event log and the resolved config)."""
    out: dict[str, Any] = {"type": event.type}
    for f in fields(event):
        value = getattr(event, f.name)
        if isinstance(value, dict):
            value = dict(value)
        elif isinstance(value, tuple):
            value = [list(v) if isinstance(v, tuple) else v for v in value]
        out[f.name] = value
    return out


LinkFilterFn = Callable[[int, NDArray[np.intp]], NDArray[np.bool_]]


class EventSchedule:
    """All events of a run, queried by time. Ties in time keep the table order.

    Built from a scenario's list, and extended while the run goes on by :meth:`add`
    (live injection, world/inject.py): every query sees the added events.
    """

    def __init__(self, events: Sequence[Event] = (), n_robots: int | None = None) -> None:
        self._n_robots = n_robots
        self._events: list[Event] = []
        self._times: list[float] = []
        self._blackouts: list[Blackout] = []
        self._partitions: list[Partition] = []
        # Per robot: times and kinds (True = kill) of its kill/restart events, alternating.
        self._life: dict[int, tuple[list[float], list[bool]]] = {}
        # The latest t_now that due() was asked about: an event at or before it is past.
        self._horizon = -math.inf
        for e in sorted(events, key=lambda e: e.time if _is_event(e) else -math.inf):
            self.add(e)

    def add(self, event: Event) -> None:
        """Add `event` (after any event at the same time); ValueError leaves the schedule as it was.

        Checked as the constructor checks a scenario's list: robot ids < n_robots, and each
        robot's kills and restarts still alternate (kill, restart, kill, ...) once `event`
        is in, including those scheduled after it. An event whose time is not later than
        the last t_now given to :meth:`due` is refused: it would never be due.
        """
        if not _is_event(event):
            raise ValueError(f"events: not an event: {event!r}")
        if self._n_robots is not None:
            for r in _robots_of(event):
                if r >= self._n_robots:
                    raise ValueError(
                        f"robot: id {r} in {event.type} event >= n_robots {self._n_robots}"
                    )
        if event.time <= self._horizon:
            raise ValueError(
                f"time: {event.type} event at t = {event.time:g} s is not after the last "
                f"tick queried (t = {self._horizon:g} s); it would never be due"
            )
        life = self._life_with(event) if isinstance(event, Kill | Restart) else None
        # Validated: from here on nothing raises.
        at = bisect.bisect_right(self._times, event.time)
        self._events.insert(at, event)
        self._times.insert(at, event.time)
        if isinstance(event, Blackout):
            self._blackouts.append(event)
        elif isinstance(event, Partition):
            self._partitions.append(event)
        elif life is not None:
            self._life[event.robot] = life

    def _life_with(self, event: Kill | Restart) -> tuple[list[float], list[bool]]:
        """The robot's kill/restart sequence with `event` in; ValueError unless it alternates."""
        old_times, old_kills = self._life.get(event.robot, ([], []))
        at = bisect.bisect_right(old_times, event.time)
        is_kill = isinstance(event, Kill)
        times = [*old_times[:at], event.time, *old_times[at:]]
        kills = [*old_kills[:at], is_kill, *old_kills[at:]]
        for j, kill in enumerate(kills):
            was_killed = j > 0 and kills[j - 1]
            if kill == was_killed:
                what = "killed again before a restart" if kill else "restarted while alive"
                why = ""
                if j != at:
                    kind = "kill" if is_kill else "restart"
                    why = f" (scheduled; conflicts with the {kind} at t = {event.time:g} s)"
                raise ValueError(f"robot: robot {event.robot} {what} at t = {times[j]:g} s{why}")
        return times, kills

    @property
    def events(self) -> tuple[Event, ...]:
        """All events sorted by time (then table order, then order of addition)."""
        return tuple(self._events)

    def __len__(self) -> int:
        return len(self._events)

    def due(self, t_prev: float, t_now: float) -> list[Event]:
        """Events whose time (t, or t_start) lies in (t_prev, t_now], in time order.

        Pass t_prev = -inf on the first tick to include events at t = 0. Over consecutive
        intervals every event, added ones included, is returned exactly once.
        """
        self._horizon = max(self._horizon, t_now)
        lo = bisect.bisect_right(self._times, t_prev)
        hi = bisect.bisect_right(self._times, t_now)
        return list(self._events[lo:hi])

    def killed(self, t: float) -> set[int]:
        """Robots dead at time t (killed at or before t and not restarted at or before t)."""
        out: set[int] = set()
        for robot, (times, kills) in self._life.items():
            k = bisect.bisect_right(times, t)
            if k > 0 and kills[k - 1]:
                out.add(robot)
        return out

    def blocked(self, t: float, positions: ArrayLike) -> NDArray[np.bool_]:
        """(N,) True for robots whose radio is dead at t: blacked out (by id or region), or killed.

        positions (N, 2) m are the current true positions (for region blackouts).
        """
        pos = np.asarray(positions, dtype=np.float64)
        if pos.ndim != 2 or pos.shape[1] != 2:
            raise ValueError(f"positions: expected shape (N, 2), got {pos.shape}")
        n = pos.shape[0]
        out = np.zeros(n, dtype=np.bool_)
        for b in self._blackouts:
            if not b.active(t):
                continue
            if b.robots:
                ids = np.asarray(b.robots, dtype=np.int64)
                if int(ids.max()) >= n:
                    raise ValueError(f"robots: blackout names robot {int(ids.max())} >= N = {n}")
                out[ids] = True
            if b.region is not None:
                xmin, ymin, xmax, ymax = b.region
                out |= (
                    (pos[:, 0] >= xmin)
                    & (pos[:, 0] <= xmax)
                    & (pos[:, 1] >= ymin)
                    & (pos[:, 1] <= ymax)
                )
        dead = [r for r in self.killed(t) if r < n]
        out[dead] = True
        return out

    def link_filter(self, t: float) -> LinkFilterFn | None:
        """Partition filter for Channel.transmit at time t, or None when no partition is active."""
        active = [p for p in self._partitions if p.active(t)]
        if not active:
            return None
        size = 1 + max(r for p in active for grp in p.groups for r in grp)
        tables = [p.labels(size) for p in active]

        def link_ok(sender: int, receivers: NDArray[np.intp]) -> NDArray[np.bool_]:
            recv = np.asarray(receivers, dtype=np.int64)
            ok = np.ones(recv.shape, dtype=np.bool_)
            inside = recv < size
            for table in tables:
                g_send = table[sender] if sender < size else -1
                g_recv = np.full(recv.shape, -1, dtype=np.int64)
                g_recv[inside] = table[recv[inside]]
                ok &= g_recv == g_send
            return ok

        return link_ok


def _is_event(value: object) -> bool:
    return isinstance(value, Blackout | Partition | Kill | Restart | ChannelChange)


def _robots_of(event: Event) -> tuple[int, ...]:
    if isinstance(event, Blackout):
        return event.robots
    if isinstance(event, Partition):
        return tuple(r for grp in event.groups for r in grp)
    if isinstance(event, Kill | Restart):
        return (event.robot,)
    return ()


def parse_events(
    tables: Sequence[Mapping[str, Any]],
    n_robots: int | None = None,
    channel: ChannelConfig | None = None,
    numbers: Sequence[int] = (),
) -> EventSchedule:
    """EventSchedule from a list of event tables (:func:`resolve_events`); ValueError says
    "events[i] (type): field: ..." or "events: ..." for a schedule that cannot be."""
    events = resolve_events(tables, n_robots, channel, numbers)
    try:
        return EventSchedule(events, n_robots=n_robots)
    except ValueError as exc:
        raise ValueError(f"events: {exc}") from exc


def resolve_events(
    tables: Sequence[Mapping[str, Any]],
    n_robots: int | None = None,
    channel: ChannelConfig | None = None,
    numbers: Sequence[int] = (),
) -> list[Event]:
    """The events of a list of event tables, in table order; ValueError says
    "events[i] (type): field: ...", ``i`` the table's index, or ``numbers[i]`` if given
    (its index in a scenario file that had more events).

    With `n_robots`, every robot id an event names (kill, restart, a blackout's robots, a
    partition's groups) must be below it: "events[2] (partition): names robot 100, but
    the run has 4 robots (0-3)". `channel` is the run's channel (None: the default): the
    channel changes, taken in time order (ties in table order, as the schedule takes
    them), each patch the channel the one before left in force.
    """
    if isinstance(tables, Mapping | str | bytes):
        raise ValueError("events: expected a list of tables")
    events: list[Event | None] = []
    changes: list[tuple[float, int]] = []  # (t, index) of the channel changes

    def at(i: int) -> int:
        return numbers[i] if numbers else i

    for i, table in enumerate(tables):
        if _kind(table) == ChannelChange.type and "channel" in table:
            # Everything but its channel now; the channel once the changes before it are known.
            t = _event_or_error(at(i), {**table, "channel": {}}, None).time
            changes.append((t, i))
            events.append(None)
            continue
        event = _event_or_error(at(i), table, None)
        beyond = [r for r in _robots_of(event) if n_robots is not None and r >= n_robots]
        if beyond and n_robots is not None:
            raise ValueError(
                f"events[{at(i)}] ({_kind(table)}): names robot {beyond[0]}, but the run has "
                f"{n_robots} robots (0-{n_robots - 1})"
            )
        events.append(event)
    in_force = channel
    for _t, i in sorted(changes):
        change = _event_or_error(at(i), tables[i], in_force)
        in_force = change.config
        events[i] = change
    return [e for e in events if e is not None]


def first_tick_from(t: float, dt: float) -> float:
    """The first tick time at or after ``t``, as the world computes tick times (k·dt)."""
    k = max(0, math.ceil(t / dt) - 1)
    while k * dt < t:
        k += 1
    return k * dt


def without_a_tick(events: Sequence[Event], dt: float) -> list[tuple[int, str]]:
    """(index, why) of each of ``events`` (table order) that would do nothing because
    no tick (k·dt) falls where it acts: a blackout or partition whose [t_start, t_end)
    holds no tick, a kill whose robot is restarted before the next tick. The world
    applies events at its ticks only; these were logged as if they had happened."""
    found: list[tuple[int, str]] = []
    kills: dict[int, tuple[int, Kill]] = {}
    for i in sorted(range(len(events)), key=lambda i: events[i].time):  # ties: table order
        event = events[i]
        if isinstance(event, Blackout | Partition):
            tick = first_tick_from(event.t_start, dt)
            if not tick < event.t_end:
                found.append(
                    (
                        i,
                        f"[{event.t_start:g}, {event.t_end:g}) s holds no tick (ΔT_c = "
                        f"{dt:g} s, the next at {tick:g} s): it would do nothing",
                    )
                )
        elif isinstance(event, Kill):
            kills[event.robot] = (i, event)
        elif isinstance(event, Restart) and event.robot in kills:
            j, kill = kills.pop(event.robot)
            tick = first_tick_from(kill.t, dt)
            if not tick < event.t:
                found.append(
                    (
                        j,
                        f"robot {event.robot} is restarted at {event.t:g} s, before the "
                        f"next tick (ΔT_c = {dt:g} s, at {tick:g} s): the kill would do "
                        "nothing",
                    )
                )
    return sorted(found)


def _kind(table: object) -> str:
    return str(table.get("type", "?")) if isinstance(table, Mapping) else "?"


def _event_or_error(i: int, table: Mapping[str, Any], channel: ChannelConfig | None) -> Event:
    try:
        return event_from_dict(table, channel)
    except ValueError as exc:
        raise ValueError(f"events[{i}] ({_kind(table)}): {exc}") from exc
