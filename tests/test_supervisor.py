"""The supervisor without processes or zenoh: role specs, titles, the failure policy.

Children are fakes whose exits the tests decide, and the supervisor's timer is a
fake clock the tests advance, so the restart backoff is checked exactly and nothing
waits on the wall clock.
"""

from __future__ import annotations

import ast
import asyncio
import json
from dataclasses import replace
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from deploy.children import Child
from deploy.config import FaultsConfig
from deploy.roles import RoleSpec, compact_ids, parse_ids, title
from deploy.supervisor import RestartBudget, RunFailed, Supervisor, backoff_schedule
from protocol.messages import AgentExit

REPO = Path(__file__).resolve().parents[1]
CONNECT = ("tcp/127.0.0.1:7447",)


def _world() -> RoleSpec:
    return RoleSpec.world("run-1", "/runs/run-1/config.json", CONNECT, "/runs/run-1", 30.0)


def _agents(*ids: int) -> RoleSpec:
    return RoleSpec.agents("run-1", "/runs/run-1/config.json", CONNECT, ids)


# --- role specs ------------------------------------------------------------------------
@pytest.mark.parametrize("spec", [_world(), _agents(7), _agents(0, 1, 2, 3)])
def test_role_spec_round_trips_through_json(spec: RoleSpec) -> None:
    assert RoleSpec.from_dict(json.loads(json.dumps(spec.to_dict()))) == spec


def test_role_spec_names_and_cli_args() -> None:
    assert _world().name == "world"
    assert _agents(7).name == "agent-7"
    assert _agents(*range(15)).name == "agents-0-14"
    assert _agents(3, 5).cli_args() == [
        "agent", "--config", "/runs/run-1/config.json", "--connect", CONNECT[0],
        "--insecure", "--ids", "3,5", "--world-timeout", "120.0",
    ]  # fmt: skip
    keyed = replace(_agents(3, 5), key_path="/runs/run-1/keys/agents-3-5.keys")
    assert keyed.cli_args()[5:7] == ["--swarm-key", "/runs/run-1/keys/agents-3-5.keys"]
    assert _world().cli_args()[-4:] == ["--out", "/runs/run-1", "--ready-timeout", "30.0"]


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"role": "router"}, "role"),
        ({"connect": ()}, "connect"),
        ({"ids": ()}, "ids"),
        ({"ids": (1, -2)}, "ids"),
        ({"world_timeout": 0.0}, "world_timeout"),
    ],
)
def test_bad_role_spec_names_the_field(change: dict, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        replace(_agents(1), **change)


def test_a_dict_that_is_no_spec_is_refused() -> None:
    with pytest.raises(ValueError, match="not a role spec"):
        RoleSpec.from_dict({"role": "world"})
    with pytest.raises(ValueError, match="ids"):
        RoleSpec.from_dict({**_world().to_dict(), "ids": [1]})


# --- titles ----------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("ids", "text"),
    [((7,), "7"), (tuple(range(15)), "0-14"), ((3, 5, 9, 10, 11), "3,5,9-11"), ((4, 5), "4-5")],
)
def test_compact_ids(ids: tuple[int, ...], text: str) -> None:
    assert compact_ids(ids) == text
    assert parse_ids(text) == list(ids)


@given(st.sets(st.integers(0, 200), min_size=1))
def test_compact_ids_round_trip(ids: set[int]) -> None:
    assert parse_ids(compact_ids(ids)) == sorted(ids)


@pytest.mark.parametrize("bad", ["", "a", "3-", "-3", "1,,2"])
def test_parse_ids_refuses_garbage(bad: str) -> None:
    with pytest.raises(ValueError, match="ids"):
        parse_ids(bad)


def test_titles() -> None:
    assert title(_world()) == "swarm world run-1"
    assert title(_agents(3)) == "swarm agent run-1 3"
    assert title(_agents(*range(15))) == "swarm agent run-1 0-14"
    assert title(_agents(3, 5, 9, 10, 11)) == "swarm agent run-1 3,5,9-11"


def test_nothing_below_the_cli_imports_it() -> None:
    """Arrows point one way in deploy/: the CLI parses, nothing under it imports it (the
    console script, entry.py, is the one module above it)."""
    for path in sorted((REPO / "deploy").glob("*.py")):
        if path.name in ("cli.py", "entry.py"):
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                names = [node.module or ""] + [f"{node.module}.{a.name}" for a in node.names]
            assert "deploy.cli" not in names, f"{path.name}:{node.lineno} imports deploy.cli"


# --- restart bookkeeping ---------------------------------------------------------------
def test_backoff_doubles() -> None:
    assert backoff_schedule(0.5, 4) == [0.5, 1.0, 2.0, 4.0]
    assert backoff_schedule(0.5, 0) == []


def test_restart_budget_is_per_process_and_bounded() -> None:
    budget = RestartBudget(max_restarts=2, backoff_s=0.25)
    assert [budget.take("agent-1") for _ in range(3)] == [0.25, 0.5, None]
    assert budget.take("agent-2") == 0.25
    assert budget.counts == {"agent-1": 2, "agent-2": 1}
    assert budget.total == 3


# --- the supervisor with fake children and a fake clock --------------------------------
class FakeChild(Child):
    def __init__(self, spec: RoleSpec | None, log_path: Path) -> None:
        # No pid: the supervisor's signals (signal_child) go nowhere.
        super().__init__(spec.name if spec else "zygote", None, log_path, spec)
        self._done: asyncio.Future[int] = asyncio.get_running_loop().create_future()

    @property
    def returncode(self) -> int | None:
        return self._done.result() if self._done.done() else None

    def exit(self, status: int) -> None:
        self._done.set_result(status)

    async def wait(self) -> int:
        return await asyncio.shield(self._done)


class FakeStarter:
    def __init__(self) -> None:
        self.zygote: FakeChild | None = None
        self.started: list[FakeChild] = []
        self.closed = False

    async def start(self, spec: RoleSpec, log_path: Path) -> FakeChild:
        log_path.write_text(f"{spec.name} log\nlast line of {log_path.name}\n")
        child = FakeChild(spec, log_path)
        self.started.append(child)
        return child

    def warm_up(self, config_path: str) -> None:
        pass

    def close(self) -> None:
        self.closed = True


class FakeClock:
    """call_later that runs nothing until the test advances time."""

    def __init__(self) -> None:
        self.now = 0.0
        self.timers: list[list] = []  # [due, callback, args, cancelled]

    def call_later(self, delay: float, callback, *args):  # type: ignore[no-untyped-def]
        timer = [self.now + delay, callback, args, False]
        self.timers.append(timer)

        class Handle:
            def cancel(self) -> None:
                timer[3] = True

        return Handle()

    def delays(self) -> list[float]:
        return [t[0] - self.now for t in self.timers if not t[3]]

    def advance(self, dt: float) -> None:
        self.now += dt
        due = [t for t in self.timers if t[0] <= self.now + 1e-12 and not t[3]]
        self.timers = [t for t in self.timers if t not in due]
        for _, callback, args, _ in due:
            callback(*args)


async def _settle() -> None:
    for _ in range(10):  # exits reach the supervisor through a task and a callback
        await asyncio.sleep(0)


class Run:
    """A supervisor over a world and agents 0..n-1, one process each."""

    def __init__(
        self, tmp_path: Path, policy: str, max_restarts: int = 2, grace: float = 2.0
    ) -> None:
        self.clock = FakeClock()
        self.starter = FakeStarter()
        self.published: list[AgentExit] = []
        self.outputs_written = False
        faults = FaultsConfig(
            on_agent_failure=policy, max_restarts=max_restarts, restart_backoff_s=0.5
        )
        self.sup = Supervisor(
            faults,
            self.starter,  # type: ignore[arg-type]
            tmp_path,
            publish_exit=self.published.append,
            complete=lambda: self.outputs_written,
            call_later=self.clock.call_later,
            done_grace_s=grace,
        )

    async def start(self, n: int = 3) -> None:
        await self.sup.start(_world())
        for i in range(n):
            await self.sup.start(_agents(i))

    def child(self, name: str, incarnation: int = -1) -> FakeChild:
        return [c for c in self.starter.started if c.name == name][incarnation]

    async def exit(self, name: str, status: int) -> None:
        self.child(name).exit(status)
        await _settle()

    async def advance(self, dt: float) -> None:
        self.clock.advance(dt)
        await _settle()


@pytest.mark.asyncio
async def test_fail_policy_names_the_agent_and_publishes_its_exit(tmp_path: Path) -> None:
    run = Run(tmp_path, "fail")
    await run.start()
    await run.exit("agent-1", -9)
    assert run.sup.ended.is_set()
    failure = run.sup.failure
    assert isinstance(failure, RunFailed)
    assert (failure.role, failure.name) == ("agent", "agent-1")
    assert "agent-1 exited with status -9" in str(failure)
    assert "last line of agent-1.log" in str(failure)
    assert run.published == [AgentExit(ids=(1,), status=-9, restarting=False)]


@pytest.mark.asyncio
async def test_continue_policy_lets_the_run_go_on(tmp_path: Path) -> None:
    run = Run(tmp_path, "continue")
    await run.start()
    await run.exit("agent-2", 3)
    assert not run.sup.ended.is_set() and run.sup.failure is None
    assert run.published == [AgentExit(ids=(2,), status=3, restarting=False)]
    assert len(run.starter.started) == 4  # nothing restarted
    # The normal end: the dead agent does not fail the shutdown check.
    run.sup.shutdown_seen()
    for name in ("agent-0", "agent-1", "world"):
        await run.exit(name, 0)
    run.sup.finish()
    assert run.sup.failed_at_shutdown() == []
    assert run.sup.cause() is None
    assert run.starter.closed


@pytest.mark.asyncio
async def test_restart_policy_backs_off_and_is_bounded(tmp_path: Path) -> None:
    run = Run(tmp_path, "restart", max_restarts=2)
    await run.start()
    await run.exit("agent-1", 3)
    assert run.published == [AgentExit(ids=(1,), status=3, restarting=True)]
    assert run.clock.delays() == [0.5]
    await run.advance(0.49)
    assert len(run.starter.started) == 4  # the backoff is not over yet
    await run.advance(0.01)
    restarted = run.child("agent-1")
    assert restarted.log_path.name == "agent-1.restart1.log"
    assert restarted.spec == replace(_agents(1), incarnation=1)
    assert run.sup.restarts == {"agent-1": 1}
    # It dies again: the second restart waits twice as long.
    await run.exit("agent-1", 3)
    assert run.clock.delays() == [1.0]
    await run.advance(1.0)
    assert run.child("agent-1").log_path.name == "agent-1.restart2.log"
    # The third death: no restart left, the run goes on as under `continue`.
    await run.exit("agent-1", -15)
    assert run.published[-1] == AgentExit(ids=(1,), status=-15, restarting=False)
    assert run.clock.delays() == []
    assert run.sup.restarts == {"agent-1": 2}
    assert not run.sup.ended.is_set()
    assert run.sup.failed_at_shutdown() == []


@pytest.mark.asyncio
async def test_agents_that_exit_0_on_shutdown_are_not_restarted(tmp_path: Path) -> None:
    run = Run(tmp_path, "restart")
    await run.start()
    # Its exit reaches the supervisor before the world's shutdown message does.
    await run.exit("agent-0", 0)
    assert run.published == [] and run.clock.delays() == [2.0]
    run.sup.shutdown_seen()
    await run.advance(2.0)
    assert run.published == [] and len(run.starter.started) == 4


@pytest.mark.asyncio
async def test_an_agent_that_exits_0_mid_run_is_lost(tmp_path: Path) -> None:
    run = Run(tmp_path, "restart")
    await run.start()
    await run.exit("agent-0", 0)
    await run.advance(2.0)  # no shutdown came: it left early
    assert run.published == [AgentExit(ids=(0,), status=0, restarting=True)]
    await run.advance(0.5)
    assert run.child("agent-0").log_path.name == "agent-0.restart1.log"


@pytest.mark.asyncio
async def test_no_restart_after_shutdown(tmp_path: Path) -> None:
    run = Run(tmp_path, "restart")
    await run.start()
    await run.exit("agent-0", 3)
    run.sup.shutdown_seen()  # during the backoff
    await run.advance(0.5)
    assert len(run.starter.started) == 4


@pytest.mark.asyncio
async def test_world_death_fails_the_run_by_name(tmp_path: Path) -> None:
    run = Run(tmp_path, "continue")
    await run.start()
    await run.exit("world", 1)
    assert run.sup.failure is not None
    assert (run.sup.failure.role, run.sup.failure.name) == ("world", "world")
    assert "world exited with status 1" in str(run.sup.failure)


@pytest.mark.asyncio
async def test_world_exit_0_is_a_complete_run_once_its_outputs_exist(tmp_path: Path) -> None:
    run = Run(tmp_path, "continue")
    await run.start()
    run.outputs_written = True
    await run.exit("world", 0)
    assert run.sup.ended.is_set() and run.sup.failure is None


@pytest.mark.asyncio
async def test_world_exit_0_without_outputs_or_done_fails_after_a_grace(tmp_path: Path) -> None:
    run = Run(tmp_path, "continue")
    await run.start()
    await run.exit("world", 0)
    assert not run.sup.ended.is_set()
    await run.advance(2.0)
    assert run.sup.failure is not None and run.sup.failure.role == "world"


@pytest.mark.asyncio
async def test_world_exit_0_then_done_is_a_normal_end(tmp_path: Path) -> None:
    run = Run(tmp_path, "continue")
    await run.start()
    await run.exit("world", 0)
    run.sup.finish()  # the launcher got `done`
    await run.advance(2.0)
    assert run.sup.failure is None


@pytest.mark.asyncio
async def test_a_dead_zygote_is_the_cause_of_its_childrens_deaths(tmp_path: Path) -> None:
    run = Run(tmp_path, "continue")
    zygote = FakeChild(None, tmp_path / "zygote.log")
    zygote.log_path.write_text("zygote log\n")
    run.starter.zygote = zygote
    run.sup.adopt(zygote)
    await run.start()
    # A knock-on exit seen first must still name the zygote.
    zygote._done.set_result(-9)
    await run.exit("agent-0", -9)
    assert run.sup.failure is not None
    assert (run.sup.failure.role, run.sup.failure.name) == ("zygote", "zygote")
    assert "zygote exited with status -9" in str(run.sup.failure)


@pytest.mark.asyncio
async def test_exits_after_the_run_are_expected(tmp_path: Path) -> None:
    run = Run(tmp_path, "fail")
    await run.start()
    run.sup.finish()
    await run.exit("agent-0", -15)
    await run.exit("world", 0)
    assert run.sup.failure is None and run.published == []
    # ... but a process that failed at shutdown is still reported.
    assert run.sup.failed_at_shutdown() == [("agent-0", -15)]


@pytest.mark.asyncio
async def test_a_restart_too_late_for_the_shutdown_is_ended_without_failing(
    tmp_path: Path,
) -> None:
    run = Run(tmp_path, "restart", grace=0.01)
    await run.start(n=1)
    await run.exit("agent-0", 3)
    await run.advance(0.5)
    late = run.child("agent-0")
    assert late.log_path.name == "agent-0.restart1.log"
    run.sup.shutdown_seen()  # the fresh agent never hears it
    await run.exit("world", 0)
    run.sup.finish()
    stuck = await asyncio.wait_for(run.sup.wait_exits(timeout=0.01), 5.0)
    assert stuck == [late] and run.sup.late == [late]
    late.exit(-15)  # what the supervisor's SIGTERM does to it
    assert run.sup.failed_at_shutdown() == []


@pytest.mark.asyncio
async def test_a_failed_world_that_gave_its_reason_fails_the_run_with_it(tmp_path: Path) -> None:
    """Its `done` lost with the router, the world's own one-line reason (its `end`
    event) is the failure, not its log's tail (a traceback)."""
    run = Run(tmp_path, "continue")
    reason = "RunAborted: transport outage: the router not back after 30 s"
    run.sup._world_reason = lambda: reason
    await run.start()
    await run.exit("world", 1)
    failure = run.sup.failure
    assert failure is not None and (failure.role, failure.name) == ("world", "world")
    assert str(failure).startswith(f"world: {reason} (see ")
    assert "last lines" not in str(failure) and "\n" not in str(failure)
    assert run.sup.cause() is not None and str(run.sup.cause()) == str(failure)


@pytest.mark.asyncio
async def test_agents_behind_a_lost_router_are_ended_at_the_end_without_failing(
    tmp_path: Path,
) -> None:
    run = Run(tmp_path, "continue")
    await run.start(n=3)
    await run.exit("agent-2", 0)  # this one heard the shutdown before the router went
    run.outputs_written = True
    await run.exit("world", 0)  # its `done` lost with the router
    run.sup.finish()
    waiting = asyncio.ensure_future(run.sup.wait_exits(timeout=5.0, router_up=False))
    await _settle()
    ended = [run.child("agent-0"), run.child("agent-1")]
    assert run.sup.unreachable == ended
    for child in ended:
        child.exit(-15)  # what the supervisor's SIGTERM does to them
    assert await asyncio.wait_for(waiting, 5.0) == []
    assert run.sup.failed_at_shutdown() == []


@pytest.mark.asyncio
async def test_an_agent_behind_a_lost_router_that_ignores_sigterm_is_killed_after_the_grace(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A session cut off from its router may not close: the launcher does not wait its
    whole exit timeout for it (a run took 15 s more in CI), it kills it after the grace."""
    import signal

    import deploy.supervisor as supervisor

    signalled: list[tuple[str, int]] = []
    monkeypatch.setattr(supervisor, "signal_child", lambda c, sig: signalled.append((c.name, sig)))
    run = Run(tmp_path, "continue", grace=0.05)
    await run.start(n=2)
    run.outputs_written = True
    await run.exit("world", 0)
    run.sup.finish()
    waiting = asyncio.ensure_future(run.sup.wait_exits(timeout=30.0, router_up=False))
    await _settle()
    run.child("agent-0").exit(-15)  # this one ends on SIGTERM; agent-1 does not
    killed = ("agent-1", signal.SIGKILL)

    async def killed_after_the_grace() -> None:
        while killed not in signalled:
            await asyncio.sleep(0.01)

    await asyncio.wait_for(killed_after_the_grace(), 5.0)
    assert ("agent-0", signal.SIGKILL) not in signalled
    run.child("agent-1").exit(-9)  # what the SIGKILL does to it
    assert await asyncio.wait_for(waiting, 5.0) == []
    assert run.sup.failed_at_shutdown() == []


@pytest.mark.asyncio
async def test_an_agent_failing_at_shutdown_with_the_router_up_is_a_failure(
    tmp_path: Path,
) -> None:
    run = Run(tmp_path, "continue")
    await run.start(n=2)
    run.sup.shutdown_seen()
    await run.exit("agent-0", 0)
    await run.exit("agent-1", 1)
    run.outputs_written = True
    await run.exit("world", 0)
    run.sup.finish()
    assert await asyncio.wait_for(run.sup.wait_exits(timeout=0.01, router_up=True), 5.0) == []
    assert run.sup.unreachable == []
    assert run.sup.failed_at_shutdown() == [("agent-1", 1)]


@pytest.mark.asyncio
async def test_under_fail_a_process_ended_on_the_worlds_word_leaves_the_cause_to_the_world(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The world fails a robot (a missed deadline) and, under `fail`, ends the run with
    its own reason; the process it had ended may exit first: the world's exit is still
    the cause. If the world does not end within the grace period, the agent is, with
    the world's verdict."""
    import signal

    import deploy.supervisor as supervisor

    signalled: list[tuple[str, int]] = []
    monkeypatch.setattr(supervisor, "signal_child", lambda c, sig: signalled.append((c.name, sig)))
    run = Run(tmp_path, "fail")
    await run.start(2)
    run.sup.agent_lost(1, "missed its deadline")
    assert signalled == [("agent-1", signal.SIGKILL)]
    await run.exit("agent-1", -9)  # its SIGKILL lands before the world's exit
    assert not run.sup.ended.is_set()
    assert run.published == [AgentExit(ids=(1,), status=-9, restarting=False)]
    await run.exit("world", 1)
    failure = run.sup.failure
    assert failure is not None and (failure.role, failure.name) == ("world", "world")

    quiet = Run(tmp_path, "fail")  # a world that does not end the run
    await quiet.start(2)
    quiet.sup.agent_lost(0, "missed its deadline")
    await quiet.exit("agent-0", -9)
    await quiet.advance(1.0)
    assert not quiet.sup.ended.is_set()
    await quiet.advance(1.0)  # the grace period, 2 s
    failure = quiet.sup.failure
    assert failure is not None and (failure.role, failure.name) == ("agent", "agent-0")
    assert "agent-0 was ended after the world failed its robot(s) (missed its deadline)" in str(
        failure
    )


@pytest.mark.asyncio
async def test_a_process_the_world_lost_is_ended_once_all_its_robots_are(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """ctl/agent_lost: the world failed robots whose process runs on (hung). A packed
    process is ended (SIGKILL) only when every robot of it is lost so; after its exit
    its robots are forgotten (a fresh process starts clean); none after the shutdown."""
    import signal

    import deploy.supervisor as supervisor

    signalled: list[tuple[str, int]] = []
    monkeypatch.setattr(supervisor, "signal_child", lambda c, sig: signalled.append((c.name, sig)))
    run = Run(tmp_path, "restart")
    await run.sup.start(_world())
    await run.sup.start(_agents(0, 1))
    await run.sup.start(_agents(2))
    run.sup.agent_lost(0, "missed 3 consecutive deadlines")
    assert signalled == []  # robot 1 of that process still answers
    run.sup.agent_lost(1, "missed 3 consecutive deadlines")
    run.sup.agent_lost(2, "liveliness token lost")
    assert signalled == [("agents-0-1", signal.SIGKILL), ("agent-2", signal.SIGKILL)]
    await run.exit("agents-0-1", -9)  # the SIGKILL lands: the restart policy applies
    assert run.published[-1].ids == (0, 1) and run.published[-1].restarting
    await run.advance(0.5)  # the fresh process of robots 0-1
    signalled.clear()
    run.sup.agent_lost(0, "missed 3 consecutive deadlines")
    assert signalled == []  # robot 1's earlier loss was the old process's
    run.sup.shutdown_seen()
    run.sup.agent_lost(1, "liveliness token lost")
    assert signalled == []
