"""world.events: parsing, blackouts (ids and regions), partitions, kill/restart, due()."""

from __future__ import annotations

import itertools
import math
import re
import tomllib

import numpy as np
import pytest

from world.channel import Bernoulli, ChannelConfig
from world.events import (
    Blackout,
    ChannelChange,
    EventSchedule,
    Kill,
    Partition,
    Restart,
    event_to_dict,
    first_tick_from,
    parse_events,
    without_a_tick,
)

SCENARIO = """
[[events]]
type = "blackout"
t_start = 5.0
t_end = 8.0
region = [0.0, 0.0, 2.0, 2.0]

[[events]]
type = "partition"
t_start = 2.0
t_end = 4.0
groups = [[0, 1], [2]]

[[events]]
type = "kill"
t = 3.0
robot = 3

[[events]]
type = "restart"
t = 6.0
robot = 3

[[events]]
type = "channel_change"
t = 3.0
channel = { loss = "bernoulli", p = 0.25 }

[[events]]
type = "blackout"
t_start = 1.0
t_end = 2.0
robots = [1]
"""


def _schedule() -> EventSchedule:
    return parse_events(tomllib.loads(SCENARIO)["events"], n_robots=5)


def test_parse_from_toml() -> None:
    sched = _schedule()
    assert len(sched) == 6
    kinds = [type(e) for e in sched.events]
    # Sorted by time; the kill (table 2) precedes the channel change (table 4) at t = 3.
    assert kinds == [Blackout, Partition, Kill, ChannelChange, Blackout, Restart]
    change = sched.events[3]
    assert isinstance(change, ChannelChange)
    assert change.config == ChannelConfig(loss=Bernoulli(0.25))
    assert ChannelConfig.from_dict(change.channel) == change.config
    assert change.channel == {"loss": "bernoulli", "p": 0.25, "delay_s": 0.0, "jitter_s": 0.0}
    part = sched.events[1]
    assert isinstance(part, Partition) and part.groups == ((0, 1), (2,))


def test_due_is_half_open_and_ordered() -> None:
    sched = _schedule()
    assert sched.due(-math.inf, 0.0) == []
    assert [e.time for e in sched.due(-math.inf, 3.0)] == [1.0, 2.0, 3.0, 3.0]
    assert [e.time for e in sched.due(2.0, 3.0)] == [3.0, 3.0]  # 2.0 excluded, 3.0 included
    assert sched.due(3.0, 4.9) == []
    ticks = np.arange(0.0, 10.0, 0.1)
    seen = [e for t0, t1 in itertools.pairwise(ticks) for e in sched.due(t0, t1)]
    seen = sched.due(-math.inf, 0.0) + seen
    assert seen == list(sched.events)  # every event exactly once over consecutive ticks


def test_blackout_by_robot_and_region() -> None:
    sched = _schedule()
    pos = np.array([[1.0, 1.0], [2.0, 2.0], [2.1, 0.0], [9.0, 9.0], [0.0, 3.0]])
    assert sched.blocked(0.5, pos).tolist() == [False] * 5
    assert sched.blocked(1.0, pos).tolist() == [False, True, False, False, False]
    assert sched.blocked(2.0, pos).tolist() == [False] * 5  # [t_start, t_end)
    # At 5 s: region (inclusive bounds) covers robots 0 and 1; robot 3 is killed until 6 s.
    assert sched.blocked(5.0, pos).tolist() == [True, True, False, True, False]
    assert sched.blocked(6.0, pos).tolist() == [True, True, False, False, False]
    moved = pos.copy()
    moved[0] = [5.0, 5.0]  # membership follows the current positions
    assert sched.blocked(7.0, moved).tolist() == [False, True, False, False, False]
    assert not sched.blocked(8.0, pos).any()


def test_killed_intervals() -> None:
    sched = _schedule()
    assert sched.killed(2.99) == set()
    assert sched.killed(3.0) == {3}
    assert sched.killed(5.99) == {3}
    assert sched.killed(6.0) == set()


def test_partition_filter() -> None:
    sched = _schedule()
    assert sched.link_filter(1.0) is None
    assert sched.link_filter(4.0) is None
    f = sched.link_filter(2.5)
    assert f is not None
    recv = np.array([0, 1, 2, 3, 4, 10])
    # Groups {0, 1}, {2}; everyone else (3, 4, 10, ...) is the implicit rest group.
    assert f(0, recv).tolist() == [True, True, False, False, False, False]
    assert f(2, recv).tolist() == [False, False, True, False, False, False]
    assert f(4, recv).tolist() == [False, False, False, True, True, True]
    assert f(11, recv).tolist() == [False, False, False, True, True, True]


def test_overlapping_partitions_intersect() -> None:
    sched = EventSchedule(
        [Partition(0.0, 10.0, ((0, 1, 2),)), Partition(5.0, 10.0, ((0,), (1, 2, 3)))]
    )
    f = sched.link_filter(6.0)
    assert f is not None
    assert f(1, np.array([0, 1, 2, 3])).tolist() == [False, True, True, False]


@pytest.mark.parametrize(
    ("table", "message"),
    [
        ({"type": "explode", "t": 1.0}, r"events\[0\] \(explode\): type"),
        ({"type": "kill", "robot": 1}, r"events\[0\] \(kill\): t: required"),
        ({"type": "kill", "t": 1.0, "robot": -1}, "robot"),
        ({"type": "kill", "t": 1.0, "robot": 1.5}, "robot"),
        ({"type": "kill", "t": -1.0, "robot": 1}, "t: must be >= 0"),
        ({"type": "kill", "t": 1.0, "robot": 1, "colour": "red"}, "colour"),
        ({"type": "blackout", "t_start": 3.0, "t_end": 2.0, "robots": [1]}, "t_end"),
        ({"type": "blackout", "t_start": 1.0, "t_end": 2.0}, "robots"),
        ({"type": "blackout", "t_start": 1.0, "t_end": 2.0, "region": [0, 0, 1]}, "region"),
        ({"type": "blackout", "t_start": 1.0, "t_end": 2.0, "region": [1, 0, 0, 1]}, "region"),
        ({"type": "blackout", "t_start": 0, "t_end": 1, "robots": [1, 1]}, "robots"),
        (
            {"type": "partition", "t_start": 0, "t_end": 1, "groups": [[0, 1], [1, 2]]},
            r"groups\[1\]",
        ),
        ({"type": "partition", "t_start": 0, "t_end": 1, "groups": []}, "groups"),
        ({"type": "channel_change", "t": 1.0, "channel": {"loss": "bernoulli", "p": 2}}, "p"),
        ({"type": "channel_change", "t": 1.0, "channel": {"loss": "nope"}}, "loss"),
    ],
)
def test_parse_errors_name_table_and_field(table: dict[str, object], message: str) -> None:
    with pytest.raises(ValueError, match=message) as info:
        parse_events([{"type": "kill", "t": 9.0, "robot": 4}, table][1:])
    assert "events[0]" in str(info.value)


def test_error_index_points_at_the_bad_table() -> None:
    good = {"type": "kill", "t": 1.0, "robot": 0}
    with pytest.raises(ValueError, match=r"events\[2\]"):
        parse_events([good, {"type": "restart", "t": 2.0, "robot": 0}, {"type": "kill"}])


def test_kill_restart_sequence_is_checked() -> None:
    with pytest.raises(ValueError, match="restarted while alive"):
        parse_events([{"type": "restart", "t": 1.0, "robot": 0}])
    with pytest.raises(ValueError, match="killed again"):
        parse_events(
            [{"type": "kill", "t": 1.0, "robot": 0}, {"type": "kill", "t": 2.0, "robot": 0}]
        )
    with pytest.raises(ValueError, match="names robot 7, but the run has 5 robots"):
        parse_events([{"type": "kill", "t": 1.0, "robot": 7}], n_robots=5)
    # Never restarted: dead until the end.
    assert parse_events([{"type": "kill", "t": 1.0, "robot": 0}]).killed(1e9) == {0}


def test_infinite_end_and_round_trip() -> None:
    b = Blackout(t_start=1.0, t_end=math.inf, robots=(2,))
    assert b.active(1e12)
    events = _schedule().events
    again = parse_events([event_to_dict(e) for e in events]).events
    assert again == events
    assert event_to_dict(events[1]) == {
        "type": "partition",
        "t_start": 2.0,
        "t_end": 4.0,
        "groups": [[0, 1], [2]],
    }


@pytest.mark.parametrize(
    ("table", "robot"),
    [
        ({"type": "kill", "t": 1.0, "robot": 5}, 5),
        ({"type": "blackout", "t_start": 0, "t_end": 1, "robots": [1, 50, 60]}, 50),
        ({"type": "partition", "t_start": 0, "t_end": 1, "groups": [[0, 1], [100, 200]]}, 100),
    ],
)
def test_every_robot_id_an_event_names_is_checked_against_n_robots(
    table: dict[str, object], robot: int
) -> None:
    kind = table["type"]
    msg = f"events[1] ({kind}): names robot {robot}, but the run has 5 robots (0-4)"
    with pytest.raises(ValueError, match=re.escape(msg)):
        parse_events([{"type": "kill", "t": 0.5, "robot": 4}, table], n_robots=5)
    parse_events([table])  # without n_robots: any id


def test_an_event_type_that_is_not_a_string_is_an_unknown_type() -> None:
    with pytest.raises(ValueError, match=r"events\[0\] .*unknown event type \[1\]"):
        parse_events([{"type": [1], "t": 1.0}])


def test_channel_changes_patch_the_channel_in_force_in_time_order() -> None:
    """A scenario's channel change names what changes (world.channel.merge_channel): a
    loss model alone keeps the run's delay and jitter, a parameter alone keeps the model,
    and each change patches the one before it in time, not in table order."""
    run = ChannelConfig.from_dict({"loss": "gilbert_elliott", "p_gb": 0.05, "p_bg": 0.3,
                                   "delay_s": 0.05, "jitter_s": 0.02})  # fmt: skip
    tables = [
        {"type": "channel_change", "t": 20.0, "channel": {"p": 0.02}},
        {"type": "channel_change", "t": 10.0, "channel": {"loss": "bernoulli", "p": 0.01}},
        {"type": "channel_change", "t": 30.0, "channel": {"jitter_s": 0.0}},
        {"type": "kill", "t": 15.0, "robot": 1},
    ]
    sched = parse_events(tables, n_robots=3, channel=run)
    changes = [e for e in sched.events if isinstance(e, ChannelChange)]
    assert [c.t for c in changes] == [10.0, 20.0, 30.0]
    assert [c.channel for c in changes] == [
        {"loss": "bernoulli", "p": 0.01, "delay_s": 0.05, "jitter_s": 0.02},
        {"loss": "bernoulli", "p": 0.02, "delay_s": 0.05, "jitter_s": 0.02},
        {"loss": "bernoulli", "p": 0.02, "delay_s": 0.05, "jitter_s": 0.0},
    ]
    # Over the default channel (no loss) "p" alone names no model's parameter.
    with pytest.raises(ValueError, match=r"events\[0\] \(channel_change\): channel\.p: unknown"):
        parse_events(tables[:1], n_robots=3)
    # Without the bernoulli change before it, it patches the run's Gilbert-Elliott model.
    with pytest.raises(ValueError, match=r"events\[0\] \(channel_change\): channel\.p: unknown"):
        parse_events([tables[0], tables[2]], n_robots=3, channel=run)
    # Ties in time: table order, as the schedule takes them.
    tied = [
        {"type": "channel_change", "t": 5.0, "channel": {"loss": "bernoulli", "p": 0.5}},
        {"type": "channel_change", "t": 5.0, "channel": {"p": 0.25}},
    ]
    last = parse_events(tied, channel=run).events[-1]
    assert isinstance(last, ChannelChange) and last.channel["p"] == 0.25


def test_events_that_no_tick_can_apply_are_found() -> None:
    """A blackout or partition between two ticks, and a kill undone before the next
    tick, do nothing (the world applies events at its ticks): each is named. Intervals
    that hold a tick, even only at their start (t_start on the grid), are not."""
    dt = 0.1
    events = [
        Blackout(1.01, 1.09, robots=(0,)),  # between the ticks 1.0 and 1.1
        Blackout(1.0, 1.01, robots=(0,)),  # holds the tick 1.0
        Partition(2.05, 2.1, groups=((0,), (1,))),  # t_end is the next tick: excluded
        Partition(0.3, 0.35, groups=((0,), (1,))),  # 3 * 0.1 = 0.30000000000000004 >= 0.3
        Kill(3.01, 1),
        Restart(3.05, 1),  # before the tick 3.1
        Kill(4.0, 1),
        Restart(4.1, 1),  # dead at the tick 4.0
        Kill(5.0, 2),
        Restart(5.0, 2),  # the same time: never dead
    ]
    found = without_a_tick(events, dt)
    assert [i for i, _ in found] == [0, 2, 4, 8], found
    assert "[1.01, 1.09) s holds no tick (ΔT_c = 0.1 s, the next at 1.1 s)" in found[0][1]
    assert "robot 1 is restarted at 3.05 s, before the next tick" in found[2][1]
    # The first tick at or after t, as the world computes tick times (k * dt).
    assert first_tick_from(0.3, dt) == 3 * dt and first_tick_from(0.0, dt) == 0.0
    assert first_tick_from(1.01, dt) == 11 * dt
    for t in np.linspace(0.0, 7.0, 701):
        tick = first_tick_from(float(t), dt)
        k = round(tick / dt)
        assert k * dt == tick >= t and (k == 0 or (k - 1) * dt < t), t
