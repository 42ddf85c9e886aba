"""The supervisor of a run: owns its processes, applies the failure policy, ends them.

It starts the world and the agents from their :class:`deploy.roles.RoleSpec` (forked
by the zygote, or as subprocesses), watches every exit and decides what it means
(SPEC §10):

- the **world** or the **zygote** ending before the run is over fails the run, naming
  it (:class:`RunFailed` with ``.role``) — except a world that exits 0 after writing
  its outputs: its exit status is the record of a complete run, even when its last
  ``done`` message was lost. A world that failed says why in one line (its ``end``
  event, ``world_reason()``), and that is the failure, also when its ``done`` was lost
  with the router;
- an **agent** process ending (any status, a signal, or 0 while the run goes on) is
  published as ``ctl/agent_exit`` (:class:`protocol.messages.AgentExit`, the world
  records it) and logged; then ``cfg.faults.on_agent_failure`` decides: ``fail``
  fails the run naming the agent; ``continue`` lets the run go on without it;
  ``restart`` forks a fresh process with the same spec after ``restart_backoff_s ·
  2**n`` seconds (n: restarts of that process so far), at most ``max_restarts`` times,
  then continues.

A world that is there as a process but has **stopped** (SIGSTOP, a frozen host) is
told by its liveliness token, which zenoh drops when the world's lease runs out
(~10 s without its keep-alives), while the launcher's own router link stays up
(:meth:`Supervisor.world_token`, :meth:`Supervisor.link_changed`): still running
``world_gone_grace_s`` later, it is hung, killed (SIGKILL) and fails the run as a
dead world would (``RunFailed`` naming it). A slow world keeps its token (zenoh's
keep-alives run on its own threads, not the world's busy loop), so a long tick is
never taken for a hang. Agents that exit while the world's token is gone (and the
launcher's link is up) left because of the world (they judge it gone by the same
token): their exits are held, not failures, until the world is judged; they go
through the policy only if the world's token comes back.

Once the world has said ``shutdown`` agents leaving is expected; once the run is done
(:meth:`Supervisor.finish`) every exit is. Agents that cannot hear the shutdown
because the router is gone are ended by the supervisor (:meth:`Supervisor.wait_exits`
with ``router_up=False``), and that is no failure. :meth:`Supervisor.terminate` ends whatever
is left: SIGTERM to each process group, SIGKILL after a grace — no orphans.
"""

from __future__ import annotations

import asyncio
import logging
import signal
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from deploy.children import Child, Starter, signal_child, terminate
from deploy.roles import RoleSpec, compact_ids

if TYPE_CHECKING:
    from deploy.config import FaultsConfig
    from protocol.messages import AgentExit

log = logging.getLogger("swarm.supervisor")

#: how long an exit status 0 may precede the world's `shutdown` or `done`, s
DONE_GRACE_S = 2.0
#: how long the world's process may outlive its liveliness token (the launcher's link
#: up) before it counts as hung, s: a world ending normally closes its session and
#: then writes what is left (its `end` line, the recording's index) and exits
WORLD_GONE_GRACE_S = 5.0


class RunFailed(RuntimeError):
    """A run could not complete; the message says which process and why.

    ``role``: the role of the process that ended it (``world``, ``zygote``, ``agent``),
    None when no process did; ``name``: that process (``world``, ``agent-7``, ...).
    """

    def __init__(self, message: str, role: str | None = None, name: str | None = None) -> None:
        super().__init__(message)
        self.role = role
        self.name = name


class Interrupted(RunFailed):
    """Ctrl-C, SIGTERM or SIGHUP stopped the run (everything it started was shut down)."""

    def __init__(self, signum: int) -> None:
        super().__init__(f"interrupted by {signal.Signals(signum).name}")
        self.signum = signum


def exited_early(child: Child) -> RunFailed:
    """The failure of a run that ``child`` left before it finished, with its log's tail."""
    return RunFailed(
        f"{child.name} exited with status {child.returncode} before the run finished; "
        f"last lines of {child.log_path}:\n{child.tail()}",
        role=child.role,
        name=child.name,
    )


def backoff_schedule(backoff_s: float, max_restarts: int) -> list[float]:
    """The delays before restarts 1, 2, ... of one process: ``backoff_s · 2**n``, s."""
    return [backoff_s * 2**n for n in range(max_restarts)]


@dataclass
class RestartBudget:
    """Restarts per agent process (by name), bounded by ``max_restarts`` each."""

    max_restarts: int
    backoff_s: float
    counts: dict[str, int] = field(default_factory=dict)

    def take(self, name: str) -> float | None:
        """Use one restart of ``name``: the delay before it, s; None when none is left."""
        n = self.counts.get(name, 0)
        if n >= self.max_restarts:
            return None
        self.counts[name] = n + 1
        return self.backoff_s * 2**n

    @property
    def total(self) -> int:
        return sum(self.counts.values())


class Supervisor:
    """Owns the children of one run (see the module docstring for the policy).

    ``starter`` starts a spec; ``publish_exit`` sends an :class:`AgentExit` to the
    world (None: nowhere); ``complete()`` says whether the world's outputs are written;
    ``world_reason()`` the one-line reason a failed world gave (None: it gave none);
    ``connected()`` whether the launcher's own session has a router link (a world
    token lost without it is an outage, not a hang); ``call_later`` is the loop's
    timer (injected by tests).
    """

    def __init__(
        self,
        faults: FaultsConfig,
        starter: Starter,
        log_dir: Path,
        publish_exit: Callable[[AgentExit], None] | None = None,
        complete: Callable[[], bool] = lambda: False,
        world_reason: Callable[[], str | None] = lambda: None,
        call_later: Callable[..., Any] | None = None,
        done_grace_s: float = DONE_GRACE_S,
        connected: Callable[[], bool] = lambda: True,
        world_gone_grace_s: float = WORLD_GONE_GRACE_S,
    ) -> None:
        self.faults = faults
        self.starter = starter
        self.log_dir = log_dir
        self.children: list[Child] = []
        #: agent processes that ended early and were let go (continue / restart)
        self.lost: list[Child] = []
        #: restarted agent processes, and those of them ended at the end of the run
        self.restarted: list[Child] = []
        self.late: list[Child] = []
        #: agents ended at the end of the run because the router was gone
        self.unreachable: list[Child] = []
        self.budget = RestartBudget(faults.max_restarts, faults.restart_backoff_s)
        self.failure: RunFailed | None = None
        #: set on a failure, or when the world ended the run by its exit status alone
        self.ended = asyncio.Event()
        self.agents_leaving = False  # the world said shutdown
        self.over = False  # the run is done: every exit is expected
        self._publish_exit = publish_exit
        self._complete = complete
        self._world_reason = world_reason
        self._call_later = call_later or asyncio.get_running_loop().call_later
        self._grace = done_grace_s
        self._timers: list[Any] = []
        #: robots the world failed while their agent process ran on (ctl/agent_lost)
        self._lost_by_world: set[int] = set()
        #: agent processes ended on the world's word, and the world's reason
        self._ended_for_world: dict[str, str] = {}
        self._watchers: set[asyncio.Future[int]] = set()
        self._starting: set[asyncio.Future[Child]] = set()
        self._connected = connected
        self._world_gone_grace = world_gone_grace_s
        self._world_seen = False  # the world's liveliness token appeared once
        self._world_here = False  # ... and is there now
        self._world_judge: Any = None  # the pending judgment of a vanished token
        #: agent processes that ended while the world's token was gone (held)
        self._left_with_world: list[Child] = []

    @property
    def world(self) -> Child | None:
        """The world's process (None before it is started)."""
        return next((c for c in self.children if c.role == "world"), None)

    @property
    def restarts(self) -> dict[str, int]:
        """Restarts so far, by agent process name."""
        return dict(self.budget.counts)

    # --- starting -------------------------------------------------------------------
    def adopt(self, child: Child) -> None:
        """Supervise a child started elsewhere (the zygote)."""
        self.children.append(child)
        watcher = asyncio.ensure_future(child.wait())
        self._watchers.add(watcher)
        watcher.add_done_callback(lambda task: self._on_watcher_done(task, child))

    async def start(self, spec: RoleSpec, log_name: str | None = None) -> Child:
        """Start ``spec`` with its output in ``logs/<log_name or spec.name>.log``."""
        child = await self.starter.start(spec, self.log_dir / f"{log_name or spec.name}.log")
        self.adopt(child)
        return child

    # --- the run's phases -----------------------------------------------------------
    def shutdown_seen(self) -> None:
        """The world told the agents to shut down: from now on they leave as expected."""
        self.agents_leaving = True  # pending restarts and agent checks become no-ops

    def finish(self) -> None:
        """The run is done: no more restarts, every exit is expected, the zygote may go."""
        self.agents_leaving = self.over = True
        for timer in self._timers:
            timer.cancel()
        self._timers.clear()
        self._cancel_world_judge()
        self.starter.close()

    async def world_exit(self, timeout: float) -> bool:
        """Wait up to ``timeout`` s for the world's process to end by itself; whether
        it has (a world ending the run writes its `end` line before it exits)."""
        world = self.world
        if world is None:
            return True
        await _wait_for_exits([world], timeout)
        return world.returncode is not None

    # --- the world's liveliness -------------------------------------------------------
    def world_token(self, alive: bool) -> None:
        """The world's liveliness token appeared (``alive``) or vanished. Vanished, it
        is judged ``world_gone_grace_s`` later (see the module docstring)."""
        self._world_here = alive
        if alive:
            self._world_seen = True
            self._cancel_world_judge()
            held, self._left_with_world = self._left_with_world, []
            for agent in held:  # the world is back: they did not leave because of it
                self._agent_lost(agent)
        elif self._world_seen:
            self._judge_world_later()

    def link_changed(self, up: bool) -> None:
        """The launcher's router link came back (``up``) or went: a world token still
        missing once the link is back is judged again."""
        if up and self._world_away():
            self._judge_world_later()

    def _world_away(self) -> bool:
        """The world's token, present once, is gone now."""
        return self._world_seen and not self._world_here

    def _judge_world_later(self) -> None:
        self._cancel_world_judge()
        if not self.over:
            self._world_judge = self._call_later(self._world_gone_grace, self._judge_world)

    def _cancel_world_judge(self) -> None:
        if self._world_judge is not None:
            self._world_judge.cancel()
            self._world_judge = None

    def _judge_world(self) -> None:
        """The world's token has been gone for the grace period: hung, if its process
        runs on while the launcher's link is up and its outputs are not written."""
        self._world_judge = None
        world = self.world
        if self.over or self.failure is not None or self._world_here or world is None:
            return
        if world.returncode is not None:
            return  # it ended: its exit status decides
        if not self._connected():
            return  # the launcher's link is down too: an outage, judged when it is back
        if self._complete():
            return  # it wrote a complete run's outputs and is on its way out
        grace = self._world_gone_grace
        log.error(
            "world (pid %s) is hung: its liveliness token has been gone for %g s while its "
            "process runs on (stopped?); killing it (SIGKILL)",
            world.pid,
            grace,
        )
        signal_child(world, signal.SIGKILL)
        self.failure = RunFailed(
            f"world hung: it stopped responding (its liveliness token gone for {grace:g} s "
            f"while its process, pid {world.pid}, ran on); killed with SIGKILL "
            f"(see {world.log_path})",
            role="world",
            name=world.name,
        )
        self.ended.set()

    async def wait_exits(self, timeout: float, router_up: bool = True) -> list[Child]:
        """Let the children exit by themselves; those still running after ``timeout`` s.

        A restarted agent that started as the run ended may have missed the world's
        shutdown (it would wait for a world that is gone): after the grace it is
        ended, and that is no failure. With ``router_up`` False no agent can hear the
        shutdown (it would wait out its outage timeout): every agent still running is
        ended now (SIGTERM, SIGKILL after the grace period: a session cut off from its
        router may not close in time), and that is no failure either.
        """
        if not router_up:
            cut_off = [c for c in self.children if c.role == "agent" and c.returncode is None]
            for child in cut_off:
                msg = "%s cannot hear the shutdown (the router is gone): ending it"
                log.warning(msg, child.name)
                self.unreachable.append(child)
                signal_child(child, signal.SIGTERM)
            await _wait_for_exits(cut_off, self._grace)
            for child in cut_off:
                if child.returncode is None:
                    log.warning(
                        "%s did not exit %g s after SIGTERM: killing it", child.name, self._grace
                    )
                    signal_child(child, signal.SIGKILL)
        await _wait_for_exits(self.restarted, self._grace)
        for child in self.restarted:
            if child.returncode is None:
                log.info("%s was restarted too late to hear the shutdown: ending it", child.name)
                self.late.append(child)
                signal_child(child, signal.SIGTERM)
        await _wait_for_exits(self.children, timeout)
        return [c for c in self.children if c.returncode is None]

    def failed_at_shutdown(self) -> list[tuple[str, int]]:
        """Children that failed, other than the agents the policy let go."""
        expected = self.lost + self.late + self.unreachable
        return [
            (c.name, rc)
            for c in self.children
            if (rc := c.returncode) not in (0, None) and c not in expected
        ]

    def cause(self) -> RunFailed | None:
        """Why a world that reported failure failed, if a dead child explains it (the
        zygote first: its children die with it)."""
        dead = [c for c in self.children if c.returncode not in (0, None) and c not in self.lost]
        dead.sort(key=lambda c: c.role != "zygote")
        return self._failure_of(dead[0]) if dead else None

    async def terminate(self) -> None:
        """End every child that still runs (SIGTERM, then SIGKILL); no orphans."""
        self.finish()
        if self._starting:  # a restart being spawned: let it finish, then end it too
            await asyncio.wait(self._starting, timeout=5.0)
        await terminate(self.children)
        for watcher in self._watchers:
            watcher.cancel()
        if self.budget.total:
            log.info("agent restarts: %s", self.restarts)

    # --- exits ----------------------------------------------------------------------
    def _on_watcher_done(self, task: asyncio.Future[int], child: Child) -> None:
        self._watchers.discard(task)
        if not task.cancelled() and task.exception() is None:
            self._on_exit(child)

    def _on_exit(self, child: Child) -> None:
        log.info("%s (pid %s) exited with status %s", child.name, child.pid, child.returncode)
        zygote = self.starter.zygote
        if self.over:
            return
        if zygote is not None and zygote.returncode is not None:
            self._fail(zygote)  # whatever ended, the zygote's death is the cause
        elif child.role == "world":
            self._world_exited(child)
        elif child.role == "agent":
            self._agent_exited(child)
        else:
            self._fail(child)

    def _world_exited(self, world: Child) -> None:
        if world.returncode != 0:
            self._fail(world)
        elif self._complete():
            # The world exits 0 only after a complete run with its outputs written; its
            # `done`, published just before its session closed, can be lost with it
            # (zenoh does not flush on close). The exit status is the record.
            log.info("world exited 0 with its outputs written (no `done` needed)")
            self.ended.set()
        else:  # its `done` may still be on its way
            self._timers.append(self._call_later(self._grace, self._world_silent, world))

    def _world_silent(self, world: Child) -> None:
        if not self.over:
            self._fail(world)

    def agent_lost(self, robot: int, reason: str) -> None:
        """The world failed ``robot`` while its agent process may still run (it stopped
        answering, or its token went: ctl/agent_lost). Once every robot of that process
        is failed so, the process is ended (SIGKILL, a stopped one too), and its exit
        goes through the failure policy like any other: a fresh agent under
        ``restart``, and a hung process never comes back as the robot's agent."""
        if self.agents_leaving:
            return
        self._lost_by_world.add(robot)
        for child in self.children:
            ids = child.spec.ids if child.spec is not None else ()
            running = child.role == "agent" and child.returncode is None
            if running and robot in ids and set(ids) <= self._lost_by_world:
                msg = "%s: the world failed robot(s) %s (%s): ending the process"
                log.warning(msg, child.name, compact_ids(ids), reason)
                self._ended_for_world[child.name] = reason
                signal_child(child, signal.SIGKILL)

    def _agent_exited(self, agent: Child) -> None:
        if agent.spec is not None:
            self._lost_by_world.difference_update(agent.spec.ids)
        if self.agents_leaving:
            return
        if agent.returncode == 0:
            # Agents exit 0 on the world's shutdown, which can reach us after their exit.
            self._timers.append(self._call_later(self._grace, self._agent_lost, agent))
        else:
            self._agent_lost(agent)

    def _agent_lost(self, agent: Child) -> None:
        """Apply the failure policy to an agent process that ended during the run."""
        if self.agents_leaving:
            return
        if self._world_away() and self._connected():
            # It saw the world's token go, as we did, and left: the world's fault (judged
            # in _judge_world), not the agent's — unless the world comes back.
            msg = "%s exited with status %s after the world's liveliness token went: held"
            log.info(msg, agent.name, agent.returncode)
            self._left_with_world.append(agent)
            return
        assert agent.spec is not None
        policy = self.faults.on_agent_failure
        delay = self.budget.take(agent.spec.name) if policy == "restart" else None
        self._publish(agent, restarting=delay is not None)
        if policy == "fail":
            if agent.name in self._ended_for_world:
                # Ended because the world failed its robots, which under `fail` ends
                # the run with the world's own reason: the world's exit, not this
                # one, is the cause (whichever comes first), unless it does not come.
                self._timers.append(self._call_later(self._grace, self._fail, agent))
            else:
                self._fail(agent)
            return
        self.lost.append(agent)
        robots = compact_ids(agent.spec.ids)
        if delay is None:
            why = "no restart left" if policy == "restart" else policy
            msg = "%s exited with status %s; robot(s) %s failed, the run goes on (%s)"
            log.warning(msg, agent.name, agent.returncode, robots, why)
            return
        n = self.budget.counts[agent.spec.name]
        msg = "%s exited with status %s; restart %d of %d of robot(s) %s in %.2f s"
        log.warning(msg, agent.name, agent.returncode, n, self.budget.max_restarts, robots, delay)
        self._timers.append(self._call_later(delay, self._restart, agent.spec, n))

    def _restart(self, spec: RoleSpec, n: int) -> None:
        if self.agents_leaving:
            return
        fresh = replace(spec, incarnation=n)
        task = asyncio.ensure_future(self.start(fresh, log_name=f"{spec.name}.restart{n}"))
        self._starting.add(task)
        task.add_done_callback(self._on_restarted)

    def _on_restarted(self, task: asyncio.Future[Child]) -> None:
        self._starting.discard(task)
        if task.cancelled():
            return
        if (exc := task.exception()) is not None:
            log.error("a restart could not be started (its robots stay failed): %s", exc)
        else:
            self.restarted.append(task.result())

    def _publish(self, agent: Child, restarting: bool) -> None:
        from protocol.messages import AgentExit

        assert agent.spec is not None and agent.returncode is not None
        if self._publish_exit is not None:
            self._publish_exit(
                AgentExit(ids=agent.spec.ids, status=agent.returncode, restarting=restarting)
            )

    def _fail(self, child: Child) -> None:
        if self.failure is None and not self.over:
            self.failure = self._failure_of(child)
            self.ended.set()

    def _failure_of(self, child: Child) -> RunFailed:
        """Why ``child`` ending fails the run: a failed world's own one-line reason when
        it gave one (its ``done`` can be lost with the router), the world's verdict on
        an agent process ended on its word, else its log's tail."""
        if child.role == "world" and child.returncode != 0:
            reason = self._world_reason()
            if reason:
                return RunFailed(
                    f"world: {reason} (see {child.log_path})", role="world", name=child.name
                )
        verdict = self._ended_for_world.get(child.name)
        if verdict is not None:
            return RunFailed(
                f"{child.name} was ended after the world failed its robot(s) ({verdict}); "
                f"see {child.log_path}",
                role=child.role,
                name=child.name,
            )
        return exited_early(child)


async def _wait_for_exits(children: list[Child], timeout: float) -> None:
    live = [c for c in children if c.returncode is None]
    if live:
        waits = [asyncio.ensure_future(c.wait()) for c in live]
        _, pending = await asyncio.wait(waits, timeout=timeout)
        for task in pending:
            task.cancel()
