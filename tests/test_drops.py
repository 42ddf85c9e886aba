"""Every drop reason of the world and the agents is counted (SPEC §5): what the core
refuses (a dead robot's beacon, another tick's command, an unknown id) and what the
runtimes refuse (a payload on another robot's key, a command for another tick) — and
what is refused changes nothing."""

from __future__ import annotations

import asyncio
from pathlib import Path

import msgpack
import numpy as np

from deploy.build import make_agent
from deploy.config import config_from_dict, resolve
from protocol import keys
from protocol.messages import AgentReport, Beacon, Command, Ready, State, encode
from world.core import WorldCore, setup_from_config
from world.runtime import WorldRuntime

SCENARIO = {
    "world": {"robots": 3, "area": [4.0, 4.0], "seed": 1, "duration": 2.0, "v_init": [0.1, 0.2]},
}


def _cfg():  # type: ignore[no-untyped-def]
    return resolve(config_from_dict(SCENARIO, name="drops"))


class _Keys:
    """A transport that keeps the keys it is asked to publish on."""

    def __init__(self) -> None:
        self.sent: list[str] = []

    def publish(self, key: str, payload: bytes) -> None:
        self.sent.append(key)


def _beacon(i: int, seq: int = 0) -> Beacon:
    return Beacon(
        id=i, seq=seq, t=0.0, pos=(0.0, 0.0), vel=(0.0, 0.0), range=8.0, radius=0.1,
        v_max=2.0, a_max=0.1,
    )  # fmt: skip


def test_the_core_counts_what_it_refuses_and_applies_nothing_of_it() -> None:
    core = WorldCore(setup_from_config(_cfg()))
    core.fail_robot(2)
    core.submit_beacon(_beacon(2))  # from a dead robot
    core.submit_beacon(_beacon(7))  # no such robot
    core.submit_command(Command(id=0, k=5, u=(0.1, 0.0)))  # another tick
    core.submit_command(Command(id=9, k=0, u=(0.1, 0.0)))  # no such robot
    # Logical neighbours the run does not have (a buggy or hijacked agent): it used to
    # pass, and the world's recording of the tick raised and ended the run.
    core.submit_command(Command(id=1, k=0, u=(0.1, 0.0), lmst=(0, 7)))
    assert dict(core.dropped) == {
        "from_dead_robot": 1,
        "out_of_range:id": 2,
        "out_of_range:lmst": 1,
        "stale_tick": 1,
    }
    assert core.missing() == [0, 1]  # none of them counts as an answer
    core.advance()
    assert core.record.last is not None
    np.testing.assert_array_equal(core.record.last.u, 0.0)
    metrics = core.summary(1.0)
    assert metrics["bad_messages_by_reason"] == {
        "from_dead_robot": 1,
        "out_of_range:id": 2,
        "out_of_range:lmst": 1,
        "stale_tick": 1,
    }
    assert metrics["bad_messages"] == 5


def test_a_robot_speaks_only_for_itself_in_its_announcement_and_report() -> None:
    """Ready and AgentReport name one robot, on its own key (whose seal says the sender
    holds that robot's key): one for another robot is dropped as id_mismatch and changes
    nothing; a report's drop reasons are checked by the codec."""

    async def scenario() -> None:  # the start's grace timer needs a loop
        cfg = _cfg()
        run = cfg.run_id
        rt = WorldRuntime(setup_from_config(cfg), run, "sim", 1.0, digest="ab" * 32)
        for rid in range(3):
            rt._agent_appeared(rid)
        rt._on_ready(keys.ctl(run, "ready/2"), encode(Ready(id=0, digest="ff" * 32)))
        rt._on_ready(keys.ctl(run, "ready/2"), encode(Ready(id=1, digest="ab" * 32, process="x:1")))
        rt._on_ready(keys.ctl(run, "ready/9"), encode(Ready(id=9, digest="ab" * 32)))
        assert rt._fatal is None and rt._ready == set()  # robot 2's key refused none of them
        rt._on_report(keys.ctl(run, "report/2"), encode(AgentReport(0, 5, 5, {"bad_mac": 10**15})))
        forged = AgentReport(2, 5, 5, {}).to_wire() | {"v": 2, "dropped": {"My reason": 7}}
        rt._on_report(keys.ctl(run, "report/2"), msgpack.packb(forged))
        assert rt._reported == set()
        assert rt.bad.as_dict() == {"id_mismatch": 3, "out_of_range:id": 1, "bad_value:dropped": 1}
        rt._on_ready(keys.ctl(run, "ready/2"), encode(Ready(id=2, digest="ab" * 32, process="h:2")))
        rt._on_report(keys.ctl(run, "report/2"), encode(AgentReport(2, 5, 7, {"bad_mac": 3})))
        assert rt._ready == {2} and rt._reported == {2}
        assert rt._dropped()["bad_mac"] == 3
        if rt._unannounced is not None:
            rt._unannounced.cancel()

    asyncio.run(scenario())


def test_the_world_runtime_counts_wrong_keys_and_stale_ticks() -> None:
    cfg = _cfg()
    rt = WorldRuntime(setup_from_config(cfg), cfg.run_id, "sim", 1.0)
    run = cfg.run_id
    # robot 1's command on robot 0's key
    rt._on_cmd(keys.cmd(run, 0), encode(Command(id=1, k=0, u=(0.1, 0.0))))
    # robot 1's beacon on robot 2's key
    rt._on_tx(keys.tx(run, 2), encode(_beacon(1)))
    # a command for a tick that is not the current one (sim clock)
    rt._on_cmd(keys.cmd(run, 1), encode(Command(id=1, k=3, u=(0.1, 0.0))))
    # and one good command, which is taken
    rt._on_cmd(keys.cmd(run, 2), encode(Command(id=2, k=0, u=(0.1, 0.0))))
    assert rt.bad.as_dict() == {"id_mismatch": 2, "stale_tick": 1}
    assert rt.core.missing() == [0, 1]


def test_an_agent_counts_payloads_for_another_robot(tmp_path: Path) -> None:
    from agents.runtime import AgentRunner
    from protocol.messages import BadMessageCounter, RxBatch

    class Wire:
        def __init__(self) -> None:
            self.sent: list[tuple[str, bytes]] = []

        def publish(self, key: str, payload: bytes) -> None:
            self.sent.append((key, payload))

    cfg = _cfg()
    bad = BadMessageCounter()
    wire = Wire()
    runner = AgentRunner(make_agent(cfg, 0), wire, cfg.run_id, "sim", bad)  # type: ignore[arg-type]
    other = State(id=1, k=0, t=0.0, pos=(0.0, 0.0), vel=(0.0, 0.0))
    runner._on_state(keys.state(cfg.run_id, 0), encode(other))
    runner._on_rx(keys.rx(cfg.run_id, 0), encode(RxBatch(id=1, k=0, t=0.0, beacons=())))
    assert bad.as_dict() == {"id_mismatch": 2}
    assert wire.sent == []  # it did not act on robot 1's odometry
    own = State(id=0, k=0, t=0.0, pos=(0.0, 0.0), vel=(0.0, 0.0))
    runner._on_state(keys.state(cfg.run_id, 0), encode(own))
    assert [k for k, _ in wire.sent][-1] == keys.cmd(cfg.run_id, 0)
    asyncio.run(runner.stop())


def test_a_restarted_wall_clock_agent_waits_for_fresh_odometry(tmp_path: Path) -> None:
    # The restart resets the robot's agent, odometry included: the timers that fire
    # before the next state must not act on it (they raised "no odometry received yet",
    # which ended the agent process with status 1 at shutdown).
    from agents.runtime import AgentRunner
    from protocol.messages import BadMessageCounter, Shutdown

    cfg = _cfg()
    wire = _Keys()
    runner = AgentRunner(make_agent(cfg, 0), wire, cfg.run_id, "realtime", BadMessageCounter())  # type: ignore[arg-type]
    own = State(id=0, k=0, t=0.0, pos=(0.0, 0.0), vel=(0.0, 0.0))
    runner._on_state(keys.state(cfg.run_id, 0), encode(own))
    runner._beacon_due()
    runner._control_due()
    assert wire.sent == [keys.tx(cfg.run_id, 0), keys.cmd(cfg.run_id, 0)]
    runner._on_restart(keys.ctl(cfg.run_id, "restart/0"), encode(Shutdown(reason="restart")))
    runner._beacon_due()
    runner._control_due()
    assert len(wire.sent) == 2  # nothing until fresh odometry
    runner._on_state(
        keys.state(cfg.run_id, 0), encode(State(id=0, k=1, t=0.1, pos=(0.0, 0.0), vel=(0.0, 0.0)))
    )
    runner._beacon_due()
    assert wire.sent[-1] == keys.tx(cfg.run_id, 0)


def test_the_wall_clock_world_publishes_each_tick_in_one_go() -> None:
    # Under the wall clock the loop takes in nothing between a tick's messages: an
    # arrival while the world publishes tick k is handled once tick k is out (its
    # clock message is the last), and never holds back the states still to go out.
    # 40 robots: more messages a tick than the chunks the publication was once cut into.
    world = {**SCENARIO["world"], "robots": 40, "area": [20.0, 20.0], "duration": 0.3}
    cfg = resolve(config_from_dict({**SCENARIO, "world": world}))
    rt = WorldRuntime(setup_from_config(cfg), cfg.run_id, "realtime", 1.0)
    state_prefix, clock_key = keys.state(cfg.run_id, 0)[:-1], keys.clock(cfg.run_id)
    events: list[str] = []

    class Wire:
        def publish(self, key: str, payload: bytes) -> None:
            ticking = [e for e in events if e.startswith(state_prefix) or e == clock_key]
            if key.startswith(state_prefix) and (not ticking or ticking[-1] == clock_key):
                # a tick's first state: a sample reaches the loop right now
                asyncio.get_running_loop().call_soon(events.append, "arrival handled")
            events.append(key)

    rt._tr = Wire()  # type: ignore[assignment]
    asyncio.run(rt._run_realtime(every=1_000))
    assert events.count(clock_key) == rt.core.setup.ticks == 3
    arrivals = [i for i, e in enumerate(events) if e == "arrival handled"]
    assert len(arrivals) == 3
    assert all(events[i - 1] == clock_key for i in arrivals), "handled mid-publication"
    ticks = " ".join(e for e in events if e.startswith(state_prefix) or e == clock_key)
    assert [t.split() for t in ticks.split(clock_key)[:-1]] == [
        [keys.state(cfg.run_id, i) for i in range(40)]
    ] * 3  # every tick: all 40 states, then its clock


def _tick_keys(clock: str) -> tuple[str, list[str]]:
    """The keys of the first tick with rx batches, in the order the world publishes them."""
    cfg = _cfg()
    rt = WorldRuntime(setup_from_config(cfg), cfg.run_id, clock, 1.0)
    rt._tr = object()  # type: ignore[assignment]  # no restarts: nothing is sent here
    for _ in range(5):
        sent = [key for key, _ in rt._prepare_tick()]
        if any("/rx/" in key for key in sent):
            return cfg.run_id, sent
        for i in range(rt.core.setup.n):
            rt.core.submit_beacon(_beacon(i, seq=rt.core.k))
        rt.core.advance()
    raise AssertionError("no beacon was delivered in 5 ticks")


def test_the_sim_clock_world_sends_each_robots_rx_just_before_its_state() -> None:
    # The state is the agent's cue to act on tick k: its beacons must be there first.
    run, sent = _tick_keys("sim")
    for i in range(3):
        if keys.rx(run, i) in sent:
            assert sent.index(keys.rx(run, i)) == sent.index(keys.state(run, i)) - 1
    assert sent[-1] == keys.clock(run)


def test_the_wall_clock_world_sends_every_state_before_any_rx_batch() -> None:
    # The agents' clocks rest on their states (docs/latency.md): none waits behind rx.
    run, sent = _tick_keys("realtime")
    states = [sent.index(keys.state(run, i)) for i in range(3)]
    rxs = [sent.index(key) for key in sent if "/rx/" in key]
    assert rxs and max(states) < min(rxs)
    assert sent[-1] == keys.clock(run)


def test_a_kill_event_silences_the_robots_agent() -> None:
    # A kill event models the agent's death, but its process runs on: the world tells
    # it to forget (ctl/restart/<i>, reason "kill") before the tick's states, so that
    # under the wall clock it does not command from its last odometry, every command
    # a "from_dead_robot" drop. A restart event starts it afresh the same way.
    from agents.runtime import AgentRunner
    from protocol.messages import BadMessageCounter, Shutdown, decode

    events = [{"type": "kill", "t": 0.1, "robot": 1}, {"type": "restart", "t": 0.3, "robot": 1}]
    cfg = resolve(config_from_dict({**SCENARIO, "events": events}, name="drops"))
    rt = WorldRuntime(setup_from_config(cfg), cfg.run_id, "realtime", 1.0)
    sent: list[tuple[int, str, bytes]] = []

    class Wire:
        def publish(self, key: str, payload: bytes) -> None:
            sent.append((rt.core.k, key, payload))

    rt._tr = Wire()  # type: ignore[assignment]
    for _ in range(5):
        sent.extend((rt.core.k, key, payload) for key, payload in rt._prepare_tick())
        rt.core.advance()
    control = keys.ctl(cfg.run_id, "restart/1")
    told = [(k, decode(p, Shutdown).reason) for k, key, p in sent if key == control]
    assert told == [(1, "kill"), (3, "restart")]  # at the ticks of t = 0.1 and 0.3 s
    first = [key for k, key, _ in sent if k == 1]
    assert first.index(control) < first.index(keys.state(cfg.run_id, 0))
    assert keys.state(cfg.run_id, 1) not in first  # a dead robot gets no odometry

    wire = _Keys()
    runner = AgentRunner(make_agent(cfg, 1), wire, cfg.run_id, "realtime", BadMessageCounter())  # type: ignore[arg-type]
    runner._on_state(
        keys.state(cfg.run_id, 1), encode(State(id=1, k=1, t=0.1, pos=(1.0, 1.0), vel=(0.0, 0.0)))
    )
    runner._control_due()
    assert wire.sent == [keys.cmd(cfg.run_id, 1)]
    runner._on_restart(control, encode(Shutdown(reason="kill")))
    for _ in range(3):  # the timers fire on, the robot stays silent
        runner._beacon_due()
        runner._control_due()
    assert wire.sent == [keys.cmd(cfg.run_id, 1)]


def test_a_robot_failed_for_missing_the_deadline_counts_that_miss() -> None:
    """The miss that fails a robot (the third in a row) is a miss of that tick, though
    the robot is dead when the tick is applied; a kill is no miss."""
    core = WorldCore(setup_from_config(_cfg()))
    core.observe()
    core.submit_command(Command(id=0, k=0, u=(0.1, 0.0)))
    core.fail_robot(1, missed_deadline=True)  # missed tick 0's deadline, failed for it
    core.fail_robot(2)  # killed: owed nothing
    core.advance()
    assert core.record.last is not None and core.record.last.deadline_misses == 1
    core.observe()
    core.submit_command(Command(id=0, k=1, u=(0.1, 0.0)))
    core.advance()
    assert core.record.last.deadline_misses == 0


def test_a_robot_failed_for_missing_the_deadline_owed_that_tick() -> None:
    """The tick whose miss fails a robot counts in live_robot_ticks (the world expected
    its command), so deadline_miss_fraction stays a fraction: robot 1 misses ticks 0, 1
    and 2 and is failed at 2; robot 0 answers every tick."""
    core = WorldCore(setup_from_config(_cfg()))
    n, ticks = core.setup.n, core.setup.ticks
    for k in range(ticks):
        core.observe()
        for i in range(n):
            if i != 1:
                core.submit_command(Command(id=i, k=k, u=(0.0, 0.0)))
        if k == 2:
            core.fail_robot(1, missed_deadline=True)
        core.advance()
    core.finish()
    out = core.record.summary({"wall_s": 0.0, "bad_messages": {}})
    assert out["deadline_misses"] == 3
    assert out["live_robot_ticks"] == (n - 1) * ticks + 3
    assert out["deadline_miss_fraction"] == 3 / ((n - 1) * ticks + 3)
