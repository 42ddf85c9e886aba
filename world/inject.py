"""Live injection (SPEC §5, `ctl/inject`): an event of §6 without its time, applied now.

An injection document is plain data, the wire form of `protocol.messages.Inject.event`:

    {"type": "blackout", "robots": [3, 4, 5], "for": 5.0}
    {"type": "blackout", "region": [0, 0, 10, 10]}            # no "for": until the end
    {"type": "partition", "groups": [[0, 1], [2, 3]], "for": 2}
    {"type": "kill", "robot": 3}
    {"type": "restart", "robot": 3}
    {"type": "channel", "channel": {"loss": "bernoulli", "p": 0.2}}

The world turns it into the timed event of world/events.py that starts at the tick where
it takes effect (:func:`injection_to_event`) and adds it to its schedule
(:func:`apply_injection`); from then on it is an event like a scenario's own.

A channel injection is a patch over the channel in force, as a scenario's channel change
is (:func:`world.channel.merge_channel`): keys it leaves out keep their current values.
So `swarm inject loss P`, like `swarm run --loss P`, keeps the current delay and jitter;
write "delay_s" / "jitter_s" to change them.

Pure: no zenoh, no asyncio, no clock; the caller passes the time.
"""

from __future__ import annotations

import math
from collections.abc import Collection, Mapping, Sequence
from typing import Any, Final

from protocol.keys import compact_ids as format_ids
from protocol.keys import parse_ids
from world.channel import ChannelConfig, merge_channel
from world.events import (
    Blackout,
    ChannelChange,
    Event,
    EventSchedule,
    Kill,
    Partition,
    Restart,
)

__all__ = [
    "INJECTION_TYPES",
    "apply_injection",
    "describe",
    "format_ids",
    "injection_to_event",
    "parse_ids",
]

#: Keys each injection type may carry, besides "type".
_KEYS: Final[dict[str, frozenset[str]]] = {
    "blackout": frozenset({"robots", "region", "for"}),
    "partition": frozenset({"groups", "for"}),
    "kill": frozenset({"robot"}),
    "restart": frozenset({"robot"}),
    "channel": frozenset({"channel"}),
}
INJECTION_TYPES: Final = tuple(_KEYS)
_TIME_KEYS: Final = frozenset({"t", "t_start", "t_end"})


def injection_to_event(
    doc: Mapping[str, Any],
    t_now: float,
    n_robots: int,
    *,
    channel: ChannelConfig | None = None,
) -> Event:
    """The event of injection `doc`, starting at `t_now` (s, simulation time).

    `n_robots` bounds the robot ids. `channel` is the channel in force, which a channel
    patch is merged over (None: over the default channel, no loss and no delay).
    Blackouts and partitions last "for" seconds (> 0) from `t_now`, or to the end of the
    run without it. ValueError for anything wrong, naming the type and the field:
    "blackout: robots[1]: robot id 31 >= n_robots 30".
    """
    if not isinstance(doc, Mapping):
        raise ValueError(f"event: expected a table, got {type(doc).__name__}")
    kind = doc.get("type")
    if kind == ChannelChange.type:  # a scenario's name for it
        kind = "channel"
    if not isinstance(kind, str) or kind not in _KEYS:
        raise ValueError(f"type: unknown injection type {kind!r}; known: {list(INJECTION_TYPES)}")
    for key in doc:
        if key == "type":
            continue
        if key in _TIME_KEYS:
            raise ValueError(
                f"{kind}: {key}: an injected event starts when the world applies it; "
                "give its duration as 'for' (s) instead"
            )
        if key not in _KEYS[kind]:
            raise ValueError(f"{kind}: {key}: unknown key; known: {sorted(_KEYS[kind])}")
    try:
        return _build(kind, doc, t_now, n_robots, channel)
    except ValueError as exc:
        raise ValueError(f"{kind}: {exc}") from exc


def _build(
    kind: str,
    doc: Mapping[str, Any],
    t_now: float,
    n_robots: int,
    channel: ChannelConfig | None,
) -> Event:
    if kind == "channel":
        if "channel" not in doc:
            raise ValueError("channel: required (a channel table)")
        return ChannelChange(t=t_now, channel=merge_channel(channel, doc["channel"]))
    if kind in ("kill", "restart"):
        if "robot" not in doc:
            raise ValueError("robot: required")
        cls = Kill if kind == "kill" else Restart
        event: Event = cls(t=t_now, robot=doc["robot"])
        _check_ids("robot", [event.robot], n_robots)
        return event
    t_end = t_now + _duration(doc["for"]) if "for" in doc else math.inf
    if kind == "partition":
        if "groups" not in doc:
            raise ValueError("groups: required (lists of robot ids)")
        part = Partition(t_start=t_now, t_end=t_end, groups=doc["groups"])
        for g, group in enumerate(part.groups):
            _check_ids(f"groups[{g}]", group, n_robots)
        return part
    if "robots" not in doc and "region" not in doc:
        raise ValueError("robots: a blackout needs robots, a region, or both")
    blackout = Blackout(
        t_start=t_now, t_end=t_end, robots=doc.get("robots", ()), region=doc.get("region")
    )
    _check_ids("robots", blackout.robots, n_robots)
    return blackout


def _duration(value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"for: expected a duration in s, got {value!r}")
    out = float(value)
    if not (math.isfinite(out) and out > 0.0):
        raise ValueError(
            f"for: must be a finite duration > 0 s (leave it out for until the end), got {out}"
        )
    return out


def _check_ids(field: str, ids: Sequence[int], n_robots: int) -> None:
    for k, r in enumerate(ids):
        if r >= n_robots:
            where = field if field == "robot" else f"{field}[{k}]"
            raise ValueError(f"{where}: robot id {r} >= n_robots {n_robots}")


def apply_injection(
    schedule: EventSchedule,
    doc: Mapping[str, Any],
    t_now: float,
    n_robots: int,
    *,
    channel: ChannelConfig | None = None,
    failed: Collection[int] = (),
) -> Event:
    """Validate injection `doc` and add its event, starting at `t_now`, to `schedule`.

    `t_now` is the time of the tick at which it takes effect: later than the last t_now
    the world passed to `schedule.due` (the next tick's time), so that the tick's
    `due(t_prev, t_now)` returns it exactly once. Returns the event (for the
    acknowledgement, :func:`describe`, and the event log). ValueError, with nothing
    changed, if the document is wrong or the event conflicts with the schedule (a kill
    of a dead robot, a restart of a live one, including kills and restarts scheduled later).
    A kill or a restart of a robot in ``failed`` (its agent failed: no process runs it)
    is refused too: a kill would only let a later restart revive a robot with no agent.
    """
    event = injection_to_event(doc, t_now, n_robots, channel=channel)
    if isinstance(event, Kill | Restart) and event.robot in failed:
        raise ValueError(
            f"robot {event.robot}: its agent failed, no process runs it "
            "(--on-agent-failure restart brings failed agents back)"
        )
    schedule.add(event)
    return event


# ----------------------------------------------------------------------- ids and text


def _interval(t_start: float, t_end: float) -> str:
    end = "until the end" if math.isinf(t_end) else f"for {t_end - t_start:g} s"
    return f"from t = {t_start:g} s {end}"


def _channel_text(config: ChannelConfig) -> str:
    params = ", ".join(f"{k} = {v:g}" for k, v in config.loss.params().items())
    loss = config.loss.name + (f" ({params})" if params else "")
    return f"loss {loss}, delay {config.delay.fixed_s:g} s, jitter {config.delay.jitter_s:g} s"


def describe(event: Event) -> str:
    """One line for people (the acknowledgement, the console): what the event does."""
    if isinstance(event, Blackout):
        what = []
        if event.robots:
            what.append(f"robots {format_ids(event.robots)}")
        if event.region is not None:
            x0, y0, x1, y1 = event.region
            what.append(f"region x in [{x0:g}, {x1:g}] m, y in [{y0:g}, {y1:g}] m")
        return f"blackout of {' and '.join(what)} {_interval(event.t_start, event.t_end)}"
    if isinstance(event, Partition):
        groups = " / ".join(format_ids(g) for g in event.groups)
        interval = _interval(event.t_start, event.t_end)
        return f"partition into {groups} (robots in no group together) {interval}"
    if isinstance(event, Kill):
        return f"kill robot {event.robot} at t = {event.t:g} s"
    if isinstance(event, Restart):
        return f"restart robot {event.robot} at t = {event.t:g} s"
    if isinstance(event, ChannelChange):
        return f"channel from t = {event.t:g} s: {_channel_text(event.config)}"
    raise ValueError(f"event: not an event: {event!r}")
