"""Live injection: the command line, the injection documents, EventSchedule.add, the client.

The client test runs against a real embedded router on loopback with a tiny fake world
(a SyncTransport on ctl/inject that answers as the world runtime does, through
world.inject.apply_injection). Waits are on events and queues with timeouts, never sleeps.
"""

from __future__ import annotations

import argparse
import itertools
import math
import queue
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from deploy.config import channel_overrides
from deploy.inject import (
    DEFAULT_CONNECT,
    InjectError,
    InjectRejected,
    add_inject_parser,
    inject,
    parse_event_args,
)
from protocol import keys
from protocol.messages import Inject, InjectAck, decode, encode
from protocol.transport import EmbeddedRouter, SyncTransport, free_loopback_port
from world.channel import Bernoulli, ChannelConfig, DelayModel, GilbertElliott, merge_channel
from world.events import (
    Blackout,
    ChannelChange,
    EventSchedule,
    Kill,
    Partition,
    Restart,
)
from world.inject import (
    apply_injection,
    describe,
    format_ids,
    injection_to_event,
    parse_ids,
)

WAIT_S = 5.0  # upper bound for any single wait in the zenoh tests; never a sleep
N = 30

# ------------------------------------------------------------------------ command line


@pytest.mark.parametrize(
    ("argv", "doc"),
    [
        (["kill", "3"], {"type": "kill", "robot": 3}),
        (["restart", "0"], {"type": "restart", "robot": 0}),
        (
            ["blackout", "--ids", "3-7", "--for", "5"],
            {"type": "blackout", "robots": [3, 4, 5, 6, 7], "for": 5.0},
        ),
        (["blackout", "--ids", "1,3,5-6"], {"type": "blackout", "robots": [1, 3, 5, 6]}),
        (
            ["blackout", "--region", "0,0,10,10", "--for", "2.5"],
            {"type": "blackout", "region": [0.0, 0.0, 10.0, 10.0], "for": 2.5},
        ),
        (
            ["blackout", "--region=-5,-5,5,5"],
            {"type": "blackout", "region": [-5.0, -5.0, 5.0, 5.0]},
        ),
        (
            ["partition", "--groups", "0-2/3,5", "--for", "2"],
            {"type": "partition", "groups": [[0, 1, 2], [3, 5]], "for": 2.0},
        ),
        (["partition", "--groups", "0-1"], {"type": "partition", "groups": [[0, 1]]}),
    ],
)
def test_parse_event_forms(argv: list[str], doc: dict[str, Any]) -> None:
    assert parse_event_args(argv) == doc


@pytest.mark.parametrize("model", ["bernoulli", "gilbert_elliott", "distance"])
def test_parse_loss_is_built_as_run_builds_it(model: str) -> None:
    doc = parse_event_args(["loss", "0.2", "--model", model])
    assert doc == {"type": "channel", "channel": channel_overrides({}, 0.2, model)}
    ChannelConfig.from_dict(doc["channel"])
    # No delay keys: the world keeps its current delay and jitter.
    assert "delay_s" not in doc["channel"] and "jitter_s" not in doc["channel"]


def test_parse_loss_defaults_to_bernoulli_and_zero_is_no_loss() -> None:
    assert parse_event_args(["loss", "0.3"]) == {
        "type": "channel",
        "channel": {"loss": "bernoulli", "p": 0.3},
    }
    assert parse_event_args(["loss", "0"])["channel"] == {"loss": "none"}


def test_parse_channel_file(tmp_path: Path) -> None:
    nested = tmp_path / "nested.toml"
    nested.write_text('[channel]\nloss = "bernoulli"\np = 0.1\ndelay_s = 0.2\n')
    flat = tmp_path / "flat.toml"
    flat.write_text('loss = "gilbert_elliott"\np_gb = 0.1\np_bg = 0.3\n')
    assert parse_event_args(["channel", "--file", str(nested)]) == {
        "type": "channel",
        "channel": {"loss": "bernoulli", "p": 0.1, "delay_s": 0.2},
    }
    assert parse_event_args(["channel", "--file", str(flat)])["channel"] == {
        "loss": "gilbert_elliott",
        "p_gb": 0.1,
        "p_bg": 0.3,
    }
    # A patch of the model in force (no `loss`): only the world knows that model, and
    # checks it; here it was refused as a key the default model does not have.
    patch = tmp_path / "patch.toml"
    patch.write_text("p_gb = 0.5\n")
    assert parse_event_args(["channel", "--file", str(patch)])["channel"] == {"p_gb": 0.5}


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        ([], "EVENT"),
        (["explode"], "invalid choice"),
        (["kill"], "ID"),
        (["kill", "x"], "robot id"),
        (["kill", "-1"], "ID"),
        (["blackout", "--for", "3"], "--ids --region"),
        (["blackout", "--ids", "1", "--region", "0,0,1,1"], "not allowed"),
        (["blackout", "--ids", "3-x"], "bad robot id"),
        (["blackout", "--ids", "7-3"], "empty range"),
        (["blackout", "--ids", "1,1"], "repeat"),
        (["blackout", "--region", "0,0,1"], "x0,y0,x1,y1"),
        (["blackout", "--region", "0,0,nan,5"], "finite"),
        (["blackout", "--ids", "1", "--for", "0"], "--for"),
        (["blackout", "--ids", "1", "--for", "nan"], "--for"),
        (["blackout", "--ids", "1", "--for", "inf"], "--for"),
        (["partition"], "--groups"),
        (["partition", "--groups", "0-3/"], "--groups"),
        (["loss"], "P"),
        (["loss", "1.5"], "must be in"),
        (["loss", "1", "--model", "gilbert_elliott"], "1 with gilbert_elliott: at most 0.8"),
        (["loss", "0.1", "--model", "nope"], "invalid choice"),
        (["channel"], "--file"),
    ],
)
def test_parse_errors(argv: list[str], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        parse_event_args(argv)


def test_parse_channel_file_errors(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="--file: cannot read"):
        parse_event_args(["channel", "--file", str(tmp_path / "missing.toml")])
    bad = tmp_path / "bad.toml"
    bad.write_text("loss = \n")
    with pytest.raises(ValueError, match="not TOML"):
        parse_event_args(["channel", "--file", str(bad)])
    wrong = tmp_path / "wrong.toml"
    wrong.write_text('[channel]\nloss = "bernoulli"\np = 2.0\n')
    with pytest.raises(ValueError, match=r"--file: .*wrong\.toml: channel\.p"):
        parse_event_args(["channel", "--file", str(wrong)])


def _cli() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="swarm")
    add_inject_parser(parser.add_subparsers(dest="command"))
    return parser


def test_inject_subparser_defaults_and_errors(capsys: pytest.CaptureFixture[str]) -> None:
    args = _cli().parse_args(["inject", "--run-id", "r1", "kill", "3"])
    assert (args.run_id, args.run_dir, args.connect, args.timeout) == ("r1", None, None, 10.0)
    assert args.func.__name__ == "cmd_inject"
    with pytest.raises(SystemExit) as info:
        _cli().parse_args(["inject", "kill", "3"])  # --run-id is required
    assert info.value.code == 2
    with pytest.raises(SystemExit) as info:
        _cli().parse_args(["inject", "--run-id", "r1", "blackout", "--ids", "a"])
    assert info.value.code == 2
    assert "--ids" in capsys.readouterr().err


def test_cmd_inject_bad_command_line_is_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    wrong = tmp_path / "wrong.toml"
    wrong.write_text('loss = "nope"\n')
    args = _cli().parse_args(["inject", "--run-id", "r1", "channel", "--file", str(wrong)])
    assert args.func(args) == 2
    assert "channel.loss" in capsys.readouterr().err
    args = _cli().parse_args(["inject", "--run-id", "bad id", "kill", "1"])
    assert args.func(args) == 2
    assert "run id" in capsys.readouterr().err


# ------------------------------------------------------------------- injection documents


def test_ids_round_trip() -> None:
    assert parse_ids("0-2,5,7-8") == [0, 1, 2, 5, 7, 8]
    assert format_ids([8, 7, 5, 2, 1, 0]) == "0-2,5,7-8"
    assert format_ids([4]) == "4"
    for bad in ("", "a", "1-", "-1", "1,,2", "2-1", "1,1"):
        with pytest.raises(ValueError):
            parse_ids(bad)


def test_injection_of_every_type() -> None:
    assert injection_to_event({"type": "kill", "robot": 3}, 2.0, N) == Kill(t=2.0, robot=3)
    assert injection_to_event({"type": "restart", "robot": 3}, 2.0, N) == Restart(t=2.0, robot=3)
    b = injection_to_event({"type": "blackout", "robots": [3, 4, 5], "for": 5.0}, 2.0, N)
    assert b == Blackout(t_start=2.0, t_end=7.0, robots=(3, 4, 5))
    r = injection_to_event({"type": "blackout", "region": [0, 0, 10, 10]}, 2.0, N)
    assert r == Blackout(t_start=2.0, t_end=math.inf, region=(0.0, 0.0, 10.0, 10.0))
    p = injection_to_event({"type": "partition", "groups": [[0, 1], [2, 3]], "for": 2}, 1.0, N)
    assert p == Partition(t_start=1.0, t_end=3.0, groups=((0, 1), (2, 3)))
    c = injection_to_event({"type": "channel", "channel": {"loss": "bernoulli", "p": 0.2}}, 1, N)
    assert isinstance(c, ChannelChange) and c.t == 1.0
    assert c.config == ChannelConfig(loss=Bernoulli(0.2))
    # A scenario's name for the type is accepted too.
    again = injection_to_event({"type": "channel_change", "channel": {"loss": "none"}}, 1.0, N)
    assert isinstance(again, ChannelChange)


def test_channel_patch_keeps_what_it_does_not_name() -> None:
    current = ChannelConfig(loss=GilbertElliott(0.05, 0.3, 0.02, 0.8), delay=DelayModel(0.05, 0.01))
    # Naming a loss model replaces the loss model; the delay and jitter stay.
    ev = injection_to_event(
        {"type": "channel", "channel": {"loss": "bernoulli", "p": 0.2}}, 1.0, N, channel=current
    )
    assert isinstance(ev, ChannelChange)
    assert ev.config == ChannelConfig(loss=Bernoulli(0.2), delay=DelayModel(0.05, 0.01))
    # Without "loss", only the given keys change.
    assert ChannelConfig.from_dict(merge_channel(current, {"delay_s": 0.2})) == ChannelConfig(
        loss=current.loss, delay=DelayModel(0.2, 0.01)
    )
    assert merge_channel(current, {"p_gb": 0.1})["p_gb"] == 0.1
    # Over no current channel: over the default (no loss, no delay).
    assert merge_channel(None, {"loss": "bernoulli", "p": 0.1}) == {
        "loss": "bernoulli",
        "p": 0.1,
        "delay_s": 0.0,
        "jitter_s": 0.0,
    }
    # A loss model named again takes nothing from the old one's parameters.
    with pytest.raises(ValueError, match=r"channel: channel\.p: required"):
        injection_to_event(
            {"type": "channel", "channel": {"loss": "bernoulli"}},
            1.0,
            N,
            channel=ChannelConfig(loss=Bernoulli(0.5)),
        )


@pytest.mark.parametrize(
    ("doc", "message"),
    [
        ([], "event: expected a table"),
        ({"robot": 3}, "type: unknown injection type None"),
        ({"type": "explode"}, "type: unknown injection type 'explode'"),
        ({"type": "kill"}, "kill: robot: required"),
        ({"type": "kill", "robot": 30}, "kill: robot: robot id 30 >= n_robots 30"),
        ({"type": "kill", "robot": -1}, "kill: robot: robot id must be >= 0"),
        ({"type": "kill", "robot": "3"}, "kill: robot: expected an integer"),
        ({"type": "kill", "robot": 3, "t": 5.0}, "kill: t: an injected event starts"),
        ({"type": "restart", "robot": 1, "colour": "red"}, "restart: colour: unknown key"),
        ({"type": "blackout", "robots": [1, 31]}, r"blackout: robots\[1\]: robot id 31 >= n_"),
        ({"type": "blackout", "for": 2.0}, "blackout: robots: a blackout needs"),
        ({"type": "blackout", "robots": [1], "for": 0}, "blackout: for: must be"),
        ({"type": "blackout", "robots": [1], "for": -2.0}, "blackout: for: must be"),
        ({"type": "blackout", "robots": [1], "for": math.nan}, "blackout: for: must be"),
        ({"type": "blackout", "robots": [1], "for": math.inf}, "blackout: for: must be"),
        ({"type": "blackout", "robots": [1], "for": "5"}, "blackout: for: expected a duration"),
        ({"type": "blackout", "robots": [1], "for": True}, "blackout: for: expected a duration"),
        ({"type": "blackout", "robots": [1], "t_end": 9.0}, "blackout: t_end: an injected"),
        ({"type": "blackout", "region": [0, 0, 1]}, "blackout: region"),
        ({"type": "partition"}, "partition: groups: required"),
        ({"type": "partition", "groups": [[0], [0, 1]]}, r"partition: groups\[1\]"),
        ({"type": "partition", "groups": [[0], [40]]}, r"partition: groups\[1\]\[0\]: robot id"),
        ({"type": "channel"}, "channel: channel: required"),
        ({"type": "channel", "channel": 3}, "channel: channel: expected a table"),
        ({"type": "channel", "channel": {"loss": "nope"}}, r"channel: channel\.loss: unknown"),
        ({"type": "channel", "channel": {"loss": "bernoulli", "p": 2}}, r"channel: channel\.p"),
        ({"type": "channel", "channel": {"p": 0.2}}, r"channel\.p: unknown key"),
    ],
)
def test_injection_errors_name_the_field(doc: Any, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        injection_to_event(doc, 2.0, N)


def test_describe_every_type() -> None:
    def text(doc: dict[str, Any]) -> str:
        return describe(injection_to_event(doc, 12.5, N))

    assert text({"type": "kill", "robot": 3}) == "kill robot 3 at t = 12.5 s"
    assert text({"type": "restart", "robot": 3}) == "restart robot 3 at t = 12.5 s"
    assert (
        text({"type": "blackout", "robots": [3, 4, 5, 9], "for": 5})
        == "blackout of robots 3-5,9 from t = 12.5 s for 5 s"
    )
    assert (
        text({"type": "blackout", "region": [0, 0, 10, 5]})
        == "blackout of region x in [0, 10] m, y in [0, 5] m from t = 12.5 s until the end"
    )
    assert text({"type": "partition", "groups": [[0, 1, 2], [3]], "for": 2}).startswith(
        "partition into 0-2 / 3 "
    )
    assert (
        text({"type": "channel", "channel": {"loss": "bernoulli", "p": 0.2, "delay_s": 0.05}})
        == "channel from t = 12.5 s: loss bernoulli (p = 0.2), delay 0.05 s, jitter 0 s"
    )


# ----------------------------------------------------------------------- EventSchedule.add


def _base() -> EventSchedule:
    """Robot 3 dies at 3 s and comes back at 6 s; a partition 2-4 s; a blackout 1-2 s."""
    return EventSchedule(
        [
            Blackout(t_start=1.0, t_end=2.0, robots=(1,)),
            Partition(t_start=2.0, t_end=4.0, groups=((0, 1), (2,))),
            Kill(t=3.0, robot=3),
            Restart(t=6.0, robot=3),
        ],
        n_robots=5,
    )


def test_add_is_due_exactly_once_over_consecutive_ticks() -> None:
    sched = _base()
    ticks = [k * 0.1 for k in range(101)]  # the world's clock: t = k * dt
    injected = {25: Kill(t=ticks[26], robot=0), 40: Blackout(ticks[41], 9.0, (2,))}
    injected[70] = ChannelChange(t=ticks[71], channel={"loss": "bernoulli", "p": 0.1})
    seen = list(sched.due(-math.inf, 0.0))
    for k in range(1, len(ticks)):
        seen += sched.due(ticks[k - 1], ticks[k])
        if k in injected:  # arrives during tick k, takes effect at the next tick
            sched.add(injected[k])
    assert seen == list(sched.events)  # each event, added ones included, exactly once
    assert all(seen.count(e) == 1 for e in injected.values())
    assert len(sched) == 4 + len(injected)


def test_add_at_a_time_with_events_keeps_them_first() -> None:
    sched = _base()
    late = ChannelChange(t=3.0, channel={"loss": "bernoulli", "p": 0.5})
    sched.add(late)
    assert sched.due(2.5, 3.0) == [Kill(t=3.0, robot=3), late]
    assert len(sched) == 5


def test_add_changes_killed_blocked_and_link_filter() -> None:
    sched = _base()
    pos = np.array([[0.0, 0.0], [1.0, 1.0], [5.0, 5.0], [9.0, 9.0], [3.0, 3.0]])
    sched.add(Kill(t=7.0, robot=1))
    sched.add(Restart(t=8.0, robot=1))
    sched.add(Kill(t=8.0, robot=3))  # after its restart at 6 s: alternates
    assert sched.killed(7.5) == {1}
    assert sched.killed(8.0) == {3}
    assert sched.killed(1e9) == {3}
    sched.add(Blackout(t_start=7.0, t_end=math.inf, region=(4.0, 4.0, 6.0, 6.0)))
    assert sched.blocked(6.5, pos).tolist() == [False] * 5
    assert sched.blocked(7.0, pos).tolist() == [False, True, True, False, False]
    assert sched.link_filter(5.0) is None
    sched.add(Partition(t_start=5.0, t_end=6.0, groups=((0, 4),)))
    f = sched.link_filter(5.0)
    assert f is not None
    assert f(0, np.array([0, 1, 2, 3, 4])).tolist() == [True, False, False, False, True]
    assert sched.link_filter(6.0) is None


def _snapshot(sched: EventSchedule) -> tuple[Any, ...]:
    pos = np.zeros((5, 2))
    probe = [0.5, 1.5, 2.5, 3.5, 6.5, 9.0]
    return (
        sched.events,
        [sorted(sched.killed(t)) for t in probe],
        [sched.blocked(t, pos).tolist() for t in probe],
        [sched.link_filter(t) is None for t in probe],
    )


@pytest.mark.parametrize(
    ("event", "message"),
    [
        (Kill(t=4.0, robot=3), "robot 3 killed again before a restart at t = 4"),
        (Restart(t=2.0, robot=3), "robot 3 restarted while alive at t = 2"),
        (Restart(t=7.0, robot=3), "robot 3 restarted while alive at t = 7"),
        (Restart(t=7.0, robot=0), "robot 0 restarted while alive"),
        # Before the scheduled kill at 3 s: that kill would find the robot dead.
        (Kill(t=2.0, robot=3), r"killed again before a restart at t = 3 s \(scheduled"),
        (Kill(t=2.0, robot=5), "id 5 in kill event >= n_robots 5"),
        (Blackout(t_start=2.0, t_end=3.0, robots=(9,)), "id 9 in blackout"),
        (Partition(t_start=2.0, t_end=3.0, groups=((7,),)), "id 7 in partition"),
        ("kill 3", "not an event"),
    ],
)
def test_rejected_add_leaves_the_schedule_unchanged(event: Any, message: str) -> None:
    sched = _base()
    before = _snapshot(sched)
    with pytest.raises(ValueError, match=message):
        sched.add(event)
    assert _snapshot(sched) == before


def test_add_refuses_a_time_already_ticked() -> None:
    sched = _base()
    sched.due(-math.inf, 0.0)
    sched.due(0.0, 0.5)
    before = _snapshot(sched)
    with pytest.raises(ValueError, match="would never be due"):
        sched.add(Kill(t=0.5, robot=0))
    assert _snapshot(sched) == before
    sched.add(Kill(t=0.6, robot=0))
    assert sched.due(0.5, 0.6) == [Kill(t=0.6, robot=0)]


def test_times_in_a_refusal_read_as_times() -> None:
    """A tick's time is k·ΔT_c in floating point (112 × 0.1 = 11.200000000000001): the
    refusal prints it as a time, with its unit."""
    sched = _base()
    sched.due(-math.inf, 112 * 0.1)
    with pytest.raises(ValueError) as info:
        sched.add(Kill(t=11.2, robot=0))
    assert "(t = 11.2 s)" in str(info.value) and "0000" not in str(info.value)


def test_apply_injection_adds_or_leaves_unchanged() -> None:
    sched = _base()
    event = apply_injection(sched, {"type": "kill", "robot": 3}, 7.0, 5)
    assert event == Kill(t=7.0, robot=3) and event in sched.events
    before = sched.events
    with pytest.raises(ValueError, match="killed again"):
        apply_injection(sched, {"type": "kill", "robot": 3}, 8.0, 5)
    with pytest.raises(ValueError, match="n_robots"):
        apply_injection(sched, {"type": "kill", "robot": 7}, 8.0, 5)
    # A robot whose agent failed: no kill (a later restart would revive a robot that no
    # process runs), no restart.
    for kind in ("kill", "restart"):
        with pytest.raises(ValueError, match="robot 4: its agent failed"):
            apply_injection(sched, {"type": kind, "robot": 4}, 8.0, 5, failed={4})
    assert sched.events == before
    current = ChannelConfig(delay=DelayModel(0.1, 0.0))
    change = apply_injection(
        sched,
        {"type": "channel", "channel": {"loss": "bernoulli", "p": 0.1}},
        8.0,
        5,
        channel=current,
    )
    assert isinstance(change, ChannelChange) and change.config.delay == DelayModel(0.1, 0.0)
    assert sched.due(7.9, 8.0) == [change]


# ------------------------------------------------------------- the client, over zenoh


class FakeWorld:
    """Answers ctl/inject as the world runtime does, on its own thread (not zenoh's).

    `answer(inject) -> [InjectAck, ...]` (published in order); the default validates with
    apply_injection against a 30-robot schedule at the next tick of a 0.5 s clock.
    """

    def __init__(
        self,
        endpoint: str,
        run: str,
        answer: Callable[[Inject], list[InjectAck]] | None = None,
    ) -> None:
        self.run = run
        self.schedule = EventSchedule(n_robots=N)
        self.k = 4
        self.answer = answer or self.apply
        self.received: queue.Queue[Inject] = queue.Queue()
        self._inbox: queue.Queue[bytes | None] = queue.Queue()
        self.transport = SyncTransport.open([endpoint], timeout_s=WAIT_S)
        self.transport.subscribe(keys.ctl(run, "inject"), lambda _k, p: self._inbox.put(p))
        self._thread = threading.Thread(target=self._serve, name="fake-world", daemon=True)
        self._thread.start()

    def apply(self, msg: Inject) -> list[InjectAck]:
        k = self.k + 1
        t = k * 0.5
        try:
            event = apply_injection(self.schedule, msg.event, t, N)
        except ValueError as exc:
            return [InjectAck(request=msg.request, ok=False, message=str(exc), k=-1, t=t)]
        self.k = k
        return [InjectAck(request=msg.request, ok=True, message=describe(event), k=k, t=t)]

    def _serve(self) -> None:
        while (payload := self._inbox.get()) is not None:
            msg = decode(payload, Inject)
            self.received.put(msg)
            for ack in self.answer(msg):
                self.transport.publish(keys.ctl(self.run, "inject/ack"), encode(ack))

    def close(self) -> None:
        self._inbox.put(None)
        self._thread.join(WAIT_S)
        assert not self._thread.is_alive()
        self.transport.close(timeout=WAIT_S)


_RUNS = itertools.count()


@pytest.fixture(scope="module")
def router() -> Iterator[EmbeddedRouter]:
    with EmbeddedRouter() as embedded:
        yield embedded


@pytest.fixture
def world(router: EmbeddedRouter) -> Iterator[FakeWorld]:
    fake = FakeWorld(router.endpoint, f"inject-{next(_RUNS)}")
    try:
        yield fake
    finally:
        fake.close()


@pytest.mark.integration
@pytest.mark.timeout(60)
def test_inject_returns_the_ack(router: EmbeddedRouter, world: FakeWorld) -> None:
    ack = inject(world.run, {"type": "kill", "robot": 3}, [router.endpoint], timeout_s=WAIT_S)
    assert (ack.ok, ack.k, ack.t) == (True, 5, 2.5)
    assert ack.message == "kill robot 3 at t = 2.5 s"
    sent = world.received.get(timeout=WAIT_S)
    assert sent.event == {"type": "kill", "robot": 3}
    assert ack.request == sent.request and len(sent.request) == 16
    assert world.schedule.events == (Kill(t=2.5, robot=3),)


@pytest.mark.integration
@pytest.mark.timeout(60)
def test_inject_rejected_carries_the_worlds_message(
    router: EmbeddedRouter, world: FakeWorld
) -> None:
    with pytest.raises(InjectRejected, match="restarted while alive") as info:
        inject(world.run, {"type": "restart", "robot": 3}, [router.endpoint], timeout_s=WAIT_S)
    assert not info.value.ack.ok
    assert world.run in str(info.value)
    assert isinstance(info.value, InjectError)
    with pytest.raises(InjectRejected, match="n_robots"):
        inject(world.run, {"type": "kill", "robot": 99}, [router.endpoint], timeout_s=WAIT_S)
    assert world.schedule.events == ()


@pytest.mark.integration
@pytest.mark.timeout(60)
def test_inject_ignores_other_requests_acks(router: EmbeddedRouter) -> None:
    def answer(msg: Inject) -> list[InjectAck]:
        other = InjectAck(request="someone-else", ok=False, message="not yours", k=-1, t=0.0)
        mine = InjectAck(request=msg.request, ok=True, message="done", k=7, t=3.5)
        return [other, mine]

    fake = FakeWorld(router.endpoint, "inject-others", answer)
    try:
        ack = inject(fake.run, {"type": "kill", "robot": 1}, [router.endpoint], WAIT_S)
    finally:
        fake.close()
    assert (ack.ok, ack.message, ack.k) == (True, "done", 7)


@pytest.mark.integration
@pytest.mark.timeout(60)
def test_inject_times_out_when_the_world_does_not_answer(router: EmbeddedRouter) -> None:
    silent = FakeWorld(router.endpoint, "inject-silent", lambda _msg: [])
    try:
        started = time.monotonic()
        with pytest.raises(InjectError, match="no acknowledgement") as info:
            inject(silent.run, {"type": "kill", "robot": 1}, [router.endpoint], timeout_s=1.0)
        elapsed = time.monotonic() - started
        assert silent.received.get(timeout=WAIT_S).event == {"type": "kill", "robot": 1}
    finally:
        silent.close()
    assert not isinstance(info.value, InjectRejected)
    assert "inject-silent" in str(info.value) and router.endpoint in str(info.value)
    assert 1.0 <= elapsed < 1.0 + WAIT_S


@pytest.mark.integration
@pytest.mark.timeout(60)
def test_inject_without_a_world_or_a_router(router: EmbeddedRouter) -> None:
    started = time.monotonic()
    with pytest.raises(InjectError, match="no world listens") as info:
        inject("inject-nobody", {"type": "kill", "robot": 1}, [router.endpoint], timeout_s=0.5)
    assert time.monotonic() - started < 0.5 + WAIT_S
    assert "inject-nobody" in str(info.value)
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    started = time.monotonic()
    with pytest.raises(InjectError, match="cannot connect") as info:
        inject("inject-nobody", {"type": "kill", "robot": 1}, [endpoint], timeout_s=0.5)
    assert time.monotonic() - started < 0.5 + WAIT_S
    assert endpoint in str(info.value)


@pytest.mark.integration
@pytest.mark.timeout(60)
def test_cmd_inject_prints_the_ack_or_the_error(
    router: EmbeddedRouter, world: FakeWorld, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["inject", "--run-id", world.run, "--connect", router.endpoint, "--timeout", "5"]
    argv.append("--insecure")  # the fake world speaks without envelopes
    args = _cli().parse_args([*argv, "blackout", "--ids", "3-5", "--for", "5"])
    assert args.func(args) == 0
    out = capsys.readouterr().out
    assert out == "applied at tick 5 (t = 2.5 s): blackout of robots 3-5 from t = 2.5 s for 5 s\n"
    args = _cli().parse_args([*argv, "restart", "4"])
    assert args.func(args) == 1
    assert "restarted while alive" in capsys.readouterr().err


def test_the_run_directory_gives_the_endpoints_and_keys(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """``runs/<run-id>`` (or --run-dir) supplies --connect, --swarm-key and
    --credentials; flags on the command line win; a named --run-dir must exist."""
    from deploy.inject import _from_run_dir
    from deploy.rundir import write_connect

    monkeypatch.chdir(tmp_path)
    run_dir = tmp_path / "runs" / "r1"
    (run_dir / "keys").mkdir(parents=True)
    write_connect(run_dir, ["tcp/127.0.0.1:50001", "tcp/127.0.0.1:50002"])
    (run_dir / "swarm.key").write_text("00" * 32)
    (run_dir / "keys" / "operator.cred").write_text("operator:pw\n")

    args = _cli().parse_args(["inject", "--run-id", "r1", "kill", "3"])
    _from_run_dir(args)
    assert args.connect == "tcp/127.0.0.1:50001,tcp/127.0.0.1:50002"
    assert args.swarm_key == str(Path("runs/r1/swarm.key"))
    assert args.credentials == str(Path("runs/r1/keys/operator.cred"))

    argv = ["inject", "--run-id", "r1", "--connect", "tcp/10.0.0.1:7447", "--insecure"]
    args = _cli().parse_args([*argv, "kill", "3"])
    _from_run_dir(args)
    assert (args.connect, args.swarm_key) == ("tcp/10.0.0.1:7447", None)

    args = _cli().parse_args(["inject", "--run-id", "r2", "kill", "3"])  # no runs/r2
    _from_run_dir(args)
    assert (args.connect, args.swarm_key, args.credentials) == (DEFAULT_CONNECT, None, None)

    other = tmp_path / "elsewhere"
    other.mkdir()
    write_connect(other, ["tcp/127.0.0.1:50003"])
    args = _cli().parse_args(["inject", "--run-id", "r2", "--run-dir", str(other), "kill", "3"])
    _from_run_dir(args)
    assert args.connect == "tcp/127.0.0.1:50003"

    args = _cli().parse_args(["inject", "--run-id", "r1", "--run-dir", "nowhere", "kill", "3"])
    assert args.func(args) == 2
    assert "--run-dir: no such directory nowhere" in capsys.readouterr().err
    (other / "connect.txt").unlink()
    (other / "connect.txt").mkdir()  # there, but not a file that can be read
    args = _cli().parse_args(["inject", "--run-id", "r2", "--run-dir", str(other), "kill", "3"])
    assert args.func(args) == 2
    assert "connect.txt: cannot be read" in capsys.readouterr().err


def test_a_run_that_has_ended_is_named_as_such(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """An inject into a finished run says so at once, without waiting for a world that
    is gone (the run's router may outlive it), not only that it could not connect."""
    from deploy.rundir import write_connect
    from protocol.transport import free_loopback_port

    monkeypatch.chdir(tmp_path)
    run_dir = tmp_path / "runs" / "done1"
    run_dir.mkdir(parents=True)
    write_connect(run_dir, [f"tcp/127.0.0.1:{free_loopback_port()}"])  # nobody there
    argv = ["inject", "--run-id", "done1", "--insecure", "--timeout", "1", "kill", "3"]
    args = _cli().parse_args(argv)
    assert args.func(args) == 1
    assert "has ended" not in capsys.readouterr().err  # still going, for all it knows
    (run_dir / "metrics.json").write_text("{}")

    def no_session(*_: object) -> None:
        raise AssertionError("inject opened a session to a run that has ended")

    monkeypatch.setattr("deploy.inject.inject", no_session)
    args = _cli().parse_args(argv)
    assert args.func(args) == 1
    err = capsys.readouterr().err
    assert "run 'done1' has ended (runs/done1/metrics.json is written)" in err


def test_cmd_inject_needs_the_swarm_key_or_insecure(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.chdir(tmp_path)  # no runs/r1 to take the key from
    args = _cli().parse_args(["inject", "--run-id", "r1", "kill", "3"])
    assert args.func(args) == 2
    err = capsys.readouterr().err
    assert "--swarm-key FILE is required (or --insecure): no run directory runs/r1" in err
    (tmp_path / "runs" / "r1").mkdir(parents=True)  # there, but without its key
    assert args.func(_cli().parse_args(["inject", "--run-id", "r1", "kill", "3"])) == 2
    assert "no swarm.key in the run directory runs/r1" in capsys.readouterr().err
