"""`swarm run`: start a router, a world and the agents; watch them; collect the run.

The launcher sets up the transport (an embedded router unless routers are given),
describes the run's processes as role specs (deploy/roles.py) and hands them to the
supervisor (deploy/supervisor.py), which starts them, applies the failure policy and
shuts everything down. It waits for the world's `done`, a failure or Ctrl-C /
SIGTERM. Readiness is awaited on messages and liveliness (never on fixed sleeps);
children also watch their parent (PR_SET_PDEATHSIG) and the router, so none is left
behind if the launcher itself is killed.

The world and the agents are forked from a zygote (deploy/zygote.py) that is started
first, so that their imports are paid once and overlap with the launcher's own
start-up; without fork they are plain subprocesses.
"""

from __future__ import annotations

import asyncio
import json
import logging
import os
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from deploy.children import Starter, Zygote
from deploy.roles import STOP_SIGNALS, RoleSpec
from deploy.rundir import write_connect
from deploy.supervisor import DONE_GRACE_S, Interrupted, RunFailed, Supervisor

if TYPE_CHECKING:
    from deploy.config import SwarmConfig
    from protocol.access import ClientAccess, RunAccess
    from protocol.messages import AgentExit, BadMessageCounter, Done
    from protocol.transport import Transport

__all__ = [
    "DONE_GRACE_S",
    "Interrupted",
    "RunFailed",
    "Zygote",
    "launch",
    "role_specs",
]

log = logging.getLogger("swarm.launcher")

#: after the world's `done`, how long the processes get to exit by themselves, s
EXIT_TIMEOUT_S = 15.0
#: a run failed while the world runs on (an agent's death under `fail`, which the world
#: is told of and ends the run for, naming the agent; or the world's failed `done`):
#: how long the world gets to record it and exit by itself before it is terminated, s
WORLD_RECORD_TIMEOUT_S = 10.0


def agent_groups(cfg: SwarmConfig) -> list[list[int]]:
    """The robots of each agent process: ``cfg.agents_per_process`` at a time."""
    ids = [r.id for r in cfg.robots]
    k = cfg.agents_per_process
    return [ids[i : i + k] for i in range(0, len(ids), k)]


def role_user(spec: RoleSpec) -> str:
    """The zenoh user of a role under --secure (protocol.access): ``world``, ``agent-<ids>``."""
    from protocol.access import agent_user

    return "world" if spec.role == "world" else agent_user(spec.ids)


def role_specs(
    cfg: SwarmConfig,
    out_dir: Path,
    connect: list[str],
    ready_timeout: float,
    swarm_key: Path | None = None,
    access: RunAccess | None = None,
    tls_ca: str = "",
    live_port: int = 0,
) -> list[RoleSpec]:
    """The world, then one agent process per ``cfg.agents_per_process`` robots.

    With a ``swarm_key`` the world gets it and every agent process a file of its own
    robots' keys (``keys/<name>.keys``, mode 0600) and nothing more. With ``access``
    (--secure) each gets its own zenoh credentials file; ``tls_ca``: the CA of a
    ``tls/`` router, for every role; ``live_port`` > 0: the world serves the live view
    on 127.0.0.1:``live_port`` (--live).
    """
    specs = _keyed_specs(cfg, out_dir, connect, ready_timeout, swarm_key)
    if access is not None:
        specs = [replace(s, credentials_path=str(access.credentials[role_user(s)])) for s in specs]
    if live_port:
        specs = [replace(s, live_port=live_port) if s.role == "world" else s for s in specs]
    return [replace(s, tls_ca=tls_ca) for s in specs] if tls_ca else specs


def _keyed_specs(
    cfg: SwarmConfig,
    out_dir: Path,
    connect: list[str],
    ready_timeout: float,
    swarm_key: Path | None,
) -> list[RoleSpec]:
    config_path = str(out_dir / "config.json")
    world = RoleSpec.world(cfg.run_id, config_path, connect, str(out_dir), ready_timeout)
    agents = [RoleSpec.agents(cfg.run_id, config_path, connect, ids) for ids in agent_groups(cfg)]
    if swarm_key is None:
        return [world, *agents]
    from protocol.auth import Keyring, read_swarm_key, write_key_file

    key = read_swarm_key(swarm_key)
    keyed = [replace(world, key_path=str(swarm_key))]
    for spec in agents:
        ring = Keyring.for_robots(cfg.run_id, key, spec.ids)
        path = write_key_file(out_dir / "keys" / f"{spec.name}.keys", ring.robot_key_file_text())
        keyed.append(replace(spec, key_path=str(path)))
    return keyed


class _WorldMessages:
    """What the launcher hears from the world: progress, shutdown and done; its
    liveliness token and the launcher's own router link (``on_world_token``,
    ``on_link``: the supervisor tells a hung world by them)."""

    def __init__(
        self,
        tr: Any,
        run_id: str,
        on_progress: Callable[..., None] | None,
        t_start: float,
        bad: BadMessageCounter,
    ) -> None:
        from protocol import keys

        self.done: asyncio.Future[Done] = asyncio.get_running_loop().create_future()
        self.on_shutdown: Callable[[], None] = lambda: None
        self._bad = bad
        self._on_progress = on_progress
        self._t_start = t_start
        tr.subscribe(keys.ctl(run_id, "progress"), self._progress)
        tr.subscribe(keys.ctl(run_id, "shutdown"), self._shutdown)
        tr.subscribe(keys.ctl(run_id, "done"), self._done)
        self.on_agent_lost: Callable[[int, str], None] = lambda _robot, _reason: None
        tr.subscribe(keys.ctl(run_id, "agent_lost"), self._agent_lost)
        #: the last progress heard: (tick, t in s)
        self.last_progress: tuple[int, float] = (0, 0.0)
        self.on_world_token: Callable[[bool], None] = lambda _alive: None
        self.on_link: Callable[[bool], None] = lambda _up: None
        tr.watch_alive(keys.alive(run_id, "world", 0), lambda _k, alive: self.on_world_token(alive))
        tr.watch_link(lambda up: self.on_link(up))

    def _progress(self, _key: str, payload: bytes) -> None:
        from protocol.messages import Progress, decode_or_count

        p = decode_or_count(payload, Progress, self._bad, log)
        if p is not None:
            self.last_progress = (p.k, p.t)
        if p is not None and self._on_progress is not None:
            self._on_progress(
                p.k,
                p.total_k,
                time.perf_counter() - self._t_start,
                p.t,
                collisions=p.collisions,
                deadline_misses=p.deadline_misses,
            )

    def _shutdown(self, _key: str, payload: bytes) -> None:
        from protocol.messages import Shutdown, decode_or_count

        if decode_or_count(payload, Shutdown, self._bad, log) is not None:
            self.on_shutdown()

    def _agent_lost(self, _key: str, payload: bytes) -> None:
        from protocol.messages import AgentLost, decode_or_count

        msg = decode_or_count(payload, AgentLost, self._bad, log)
        if msg is not None:
            self.on_agent_lost(msg.id, msg.reason)

    def _done(self, _key: str, payload: bytes) -> None:
        from protocol.messages import Done, decode_or_count

        d = decode_or_count(payload, Done, self._bad, log)
        if d is not None and not self.done.done():
            self.done.set_result(d)


class _ExitPublisher:
    """Publishes the supervisor's agent exits (``ctl/agent_exit``) to the world, holding
    them while the world is not present: an agent can die before the world has
    subscribed (while it starts), or while the router is down (the publication would go
    into the dead link), and the world must hear of it either way, or it waits for that
    robot. Held exits go out when the world's token is back; the world declares it
    after its subscriptions, so they reach it."""

    def __init__(self, tr: Any, run_id: str) -> None:
        from protocol import keys

        self._tr = tr
        self._key = keys.ctl(run_id, "agent_exit")
        self._held: list[AgentExit] | None = []  # None while the world is present
        tr.watch_alive(keys.alive(run_id, "world", 0), self._on_world)

    def __call__(self, msg: AgentExit) -> None:
        if self._held is None:
            self._publish(msg)
        else:
            self._held.append(msg)

    def _on_world(self, _key: str, alive: bool) -> None:
        if not alive:  # gone, or behind a lost router: hold from now on
            if self._held is None:
                self._held = []
        elif self._held is not None:
            held, self._held = self._held, None
            for msg in held:
                self._publish(msg)

    def _publish(self, msg: AgentExit) -> None:
        from protocol.messages import encode
        from protocol.transport import TransportError

        try:
            self._tr.publish(self._key, encode(msg))
        except TransportError as exc:
            log.warning("agent exit of robot(s) %s not published: %s", msg.ids, exc)


def _catch_signals(loop: asyncio.AbstractEventLoop) -> asyncio.Future[int]:
    """SIGINT, SIGTERM and SIGHUP (STOP_SIGNALS) resolve the returned future (with the
    signal number)."""
    stop: asyncio.Future[int] = loop.create_future()

    def on_signal(signum: int) -> None:
        if not stop.done():
            stop.set_result(signum)

    for sig in STOP_SIGNALS:
        loop.add_signal_handler(sig, on_signal, sig)
    return stop


async def _until_done(
    sup: Supervisor, done: asyncio.Future[Done], stop: asyncio.Future[int]
) -> Done:
    """Wait for the world's `done`, a failure or a signal; then the run is over."""
    from protocol.messages import Done

    ended = asyncio.ensure_future(sup.ended.wait())
    try:
        await asyncio.wait({done, stop, ended}, return_when=asyncio.FIRST_COMPLETED)
    finally:
        ended.cancel()
    if stop.done():
        raise Interrupted(stop.result())
    if sup.failure is not None:
        if sup.failure.role == "agent":
            await _let_the_world_record(sup, stop)
        raise sup.failure
    sup.finish()
    # Without `done`: the world ended the run by exiting 0 with its outputs written.
    return done.result() if done.done() else Done(ok=True, reason="done", out_dir="")


async def _let_the_world_record(sup: Supervisor, stop: asyncio.Future[int]) -> None:
    """An agent's death failed the run (``fail``): the world, told of it
    (``ctl/agent_exit``), ends the run itself, logging the failure and its reason
    (`RunAborted: the agent of robot N failed: …`). Give it up to
    :data:`WORLD_RECORD_TIMEOUT_S` to exit so (Ctrl-C cuts it short) instead of
    terminating it first, which cut those lines off."""
    world = sup.world
    if world is None or world.returncode is not None:
        return
    log.info("waiting for the world to record the failure and end the run")
    exited = asyncio.ensure_future(sup.world_exit(WORLD_RECORD_TIMEOUT_S))
    try:
        await asyncio.wait({exited, stop}, return_when=asyncio.FIRST_COMPLETED)
    finally:
        exited.cancel()
    if world.returncode is None and not stop.done():
        log.warning("the world did not end the run %g s after the failure", WORLD_RECORD_TIMEOUT_S)


def _record_agent_failure(sup: Supervisor, events: Path, at: tuple[int, float]) -> None:
    """Under ``fail``, once every process is gone: the failed agent's robots get
    their `agent_exit` and `agent_failed` lines in events.jsonl if the world, ended
    before it heard of the death, did not log them (at ``at``, the last tick and time
    the launcher heard of), so that the failure is in the salvaged metrics either way."""
    from deploy.report import read_events
    from world.faults import exit_reason
    from world.recorder import EventLog

    failure = sup.failure
    if failure is None or failure.role != "agent" or sup.faults.on_agent_failure != "fail":
        return
    agent = next((c for c in sup.children if c.name == failure.name), None)
    logged = read_events(events)
    if agent is None or agent.spec is None or agent.returncode is None or logged is None:
        return
    failed = {e.get("robot") for e in logged if e.get("kind") == "agent_failed"}
    missing = [rid for rid in agent.spec.ids if rid not in failed]
    if not missing:
        return
    status, (k, t) = agent.returncode, at
    why = f"agent process {exit_reason(status)}"
    log.warning("the world did not record the failure of robot(s) %s: recording it", missing)
    with EventLog(events) as lines:  # the world's own lines, as world/runtime.py logs them
        for rid in missing:
            lines.log(
                t,
                "agent_exit",
                robot=rid,
                tick=k,
                status=status,
                reason=exit_reason(status),
                restarting=False,
            )
            reason = f"{why} (recorded by the launcher: the world did not)"
            lines.log(t, "agent_failed", robot=rid, tick=k, reason=reason)


def _record_hung_at_shutdown(metrics: dict, hung: list[Any], events: Path) -> None:
    """Agents that did not exit EXIT_TIMEOUT_S after the world's shutdown (hung,
    stopped) and are killed: the run's data is complete, but each of their robots is an
    agent failure, in ``metrics`` (agents_failed, agent_failures, degraded) and in
    events.jsonl, at the run's end. They were killed without a word, in a run that said
    complete and not degraded."""
    from world.faults import AgentFailure
    from world.recorder import EventLog

    t, k = float(metrics.get("duration_s") or 0.0), int(metrics.get("ticks") or 0)
    reason = f"agent process did not exit {EXIT_TIMEOUT_S:g} s after the run's end: killed"
    robots = [rid for child in hung for rid in child.spec.ids]
    log.warning("robot(s) %s: %s", robots, reason)
    failures = list(metrics.get("agent_failures") or [])
    with EventLog(events) as lines:
        for rid in robots:
            lines.log(t, "agent_failed", robot=rid, tick=k, reason=reason)
            failures.append(AgentFailure(rid, t, k, reason).as_dict())
    metrics["agent_failures"] = failures
    metrics["agents_failed"] = int(metrics.get("agents_failed") or 0) + len(robots)
    metrics["degraded"] = True


def _shutdown_failures(failed: list[tuple[str, int]], log_dir: Path) -> list[dict]:
    """metrics.json's ``shutdown_failures``: the processes that failed after the world
    had written the run's outputs (the world killed while it closed its session, an
    agent that crashed on its way out), each with how it ended. The data is complete;
    the run is degraded and `swarm run` exits 1. It used to exit 1 with a metrics.json
    that said complete and nothing else."""
    from world.faults import exit_reason

    if failed:
        log.warning("children failed at shutdown: %s (logs in %s)", failed, log_dir)
    return [{"process": name, "status": rc, "reason": exit_reason(rc)} for name, rc in failed]


async def _collect(
    sup: Supervisor,
    d: Done,
    out_dir: Path,
    t_start: float,
    dropped: dict[str, int],
    router_up: bool = True,
) -> dict:
    """After `done`: let everyone exit, check how they did, read the world's metrics
    and add the messages the launcher itself dropped (``dropped``, by reason).
    ``router_up`` False: the launcher has no router link, so the agents cannot hear
    the world's shutdown; the supervisor ends them (no failure: the run is complete)."""
    log_dir = sup.log_dir
    if not d.ok:
        # Its `end` line is written after its `done`: let it exit by itself first.
        await sup.world_exit(WORLD_RECORD_TIMEOUT_S)
        # A child that died (the zygote, say) is the cause; the world's reason would
        # only be what that did to it.
        raise sup.cause() or RunFailed(
            f"world: {d.reason} (see {log_dir / 'world.log'})", role="world", name="world"
        )
    stuck = await sup.wait_exits(EXIT_TIMEOUT_S, router_up=router_up)
    if stuck:
        log.warning("killing children that did not exit after shutdown: %s", stuck)
    failed = sup.failed_at_shutdown()
    if failed and not (out_dir / "metrics.json").exists():
        raise RunFailed(f"children failed at shutdown: {failed} (logs in {log_dir})")
    metrics = json.loads((out_dir / "metrics.json").read_text())
    metrics["shutdown_failures"] = _shutdown_failures(failed, log_dir)
    hung = [c for c in stuck if c.role == "agent" and c.spec is not None and c not in sup.late]
    if hung:
        _record_hung_at_shutdown(metrics, hung, out_dir / "events.jsonl")
    if metrics["shutdown_failures"]:
        metrics["degraded"] = True
    metrics["wall_total_s"] = time.perf_counter() - t_start
    if dropped:
        by_reason = dict(metrics.get("bad_messages_by_reason") or {})
        for reason, n in dropped.items():
            by_reason[reason] = by_reason.get(reason, 0) + n
        metrics["bad_messages_by_reason"] = dict(sorted(by_reason.items()))
        metrics["bad_messages"] = sum(by_reason.values())
    return metrics


def _child_envs() -> tuple[dict[str, str], dict[str, str]]:
    """What a forked child adds to the zygote's environment, and a subprocess's whole
    environment: the lean zenoh runtime, unless the user chose one. This process takes
    it too, for its router and session, which have not been opened yet."""
    from protocol.transport import lean_runtime_env

    runtime = lean_runtime_env()
    os.environ.update(runtime)
    fork_env = {"PYTHONUNBUFFERED": "1", **runtime}
    return fork_env, {**os.environ, **fork_env, "LMST_SWARM_PARENT": str(os.getpid())}


def _own_zygote(zygote: Zygote | None, fork_agents: bool) -> Zygote | None:
    """The zygote to fork from: the one given, a new one, or none (no fork)."""
    if zygote is not None and not fork_agents:
        zygote.stop()
        return None
    if zygote is None and fork_agents:
        return Zygote.start()
    return zygote


async def _start_roles(sup: Supervisor, specs: list[RoleSpec]) -> None:
    """The world first (it starts while the zygote warms up), then the agents."""
    world, *agents = specs
    await sup.start(world)
    sup.starter.warm_up(world.config_path)
    for spec in agents:
        await sup.start(spec)


def _run_access(cfg: SwarmConfig, out_dir: Path) -> RunAccess:
    """--secure: a user per process of the run (``users``, ``keys/<user>.cred``, mode
    0600) and the ACL of exactly these users and this run."""
    from protocol.access import make_run_access

    access = make_run_access(out_dir, cfg.run_id, agent_groups(cfg))
    log.info("transport access: %d users, ACL on (%s)", len(access.credentials), out_dir / "users")
    return access


def _launcher_access(access: RunAccess | None, tls_ca: str) -> ClientAccess | None:
    from protocol.access import ClientAccess, TlsFiles

    if access is not None:
        return access.client("launcher")
    return ClientAccess(tls=TlsFiles(ca=tls_ca)) if tls_ca else None


def _authenticated(
    raw: Transport, run_id: str, swarm_key: Path | None, bad: BadMessageCounter
) -> Any:
    """The launcher's session: sealing and opening with the swarm key (None: --insecure);
    what it drops is counted in ``bad`` (and goes into metrics.json)."""
    if swarm_key is None:
        return raw
    from protocol.auth import Keyring, SecureTransport, counting, read_swarm_key

    ring = Keyring(run_id, read_swarm_key(swarm_key))
    return SecureTransport(raw, ring, counting(bad, log))


def _world_end_reason(out_dir: Path) -> str | None:
    """deploy.report.world_end_reason of the run's events.jsonl (imported only when a
    run failed: it costs ~0.3 s)."""
    from deploy.report import world_end_reason

    return world_end_reason(out_dir / "events.jsonl")


def _supervisor(
    cfg: SwarmConfig, out_dir: Path, starter: Starter, tr: Any, world: _WorldMessages
) -> Supervisor:
    """The run's supervisor: it starts the roles through ``starter``, reports agent exits
    on ``tr``, and hears from ``world`` when the agents are told to leave; it watches
    the zygote too."""
    sup = Supervisor(
        cfg.faults,
        starter,
        out_dir / "logs",
        publish_exit=_ExitPublisher(tr, cfg.run_id),
        complete=(out_dir / "metrics.json").exists,
        world_reason=lambda: _world_end_reason(out_dir),
        connected=lambda: bool(tr.connected),
    )
    world.on_shutdown = sup.shutdown_seen
    world.on_agent_lost = sup.agent_lost
    world.on_world_token = sup.world_token
    world.on_link = sup.link_changed
    if starter.zygote is not None:
        sup.adopt(starter.zygote)
    return sup


async def launch(
    cfg: SwarmConfig,
    out_dir: Path,
    connect: list[str] | None,
    on_progress: Callable[..., None] | None = None,
    ready_timeout: float = 120.0,
    fork_agents: bool = True,
    zygote: Zygote | None = None,
    swarm_key: Path | None = None,
    secure: bool = False,
    tls_ca: str = "",
    live_port: int = 0,
) -> dict:
    """Run a resolved config distributed over zenoh; return the world's metrics.

    ``zygote`` is one started earlier (see :meth:`Zygote.start`); launch owns it from
    here on. With ``fork_agents=False`` every process is a fresh interpreter.
    ``swarm_key``: the run's swarm key file; None runs unauthenticated (--insecure).
    ``secure``: the embedded router asks every client for a user and password and lets
    each publish only its own keys (users and credentials generated in ``out_dir``;
    not with ``connect``). ``tls_ca``: the CA of ``tls/`` routers in ``connect``.
    ``live_port``: > 0, the world serves the live view on 127.0.0.1:``live_port``; 0
    none.
    """
    from protocol.transport import EmbeddedRouter, Transport

    if secure and connect:
        raise ValueError("--secure is for the embedded router; not with --connect")

    t_start = time.perf_counter()
    log_dir = out_dir / "logs"
    log_dir.mkdir(parents=True, exist_ok=True)
    fork_env, spawn_env = _child_envs()
    zygote = _own_zygote(zygote, fork_agents)
    loop = asyncio.get_running_loop()
    stop = _catch_signals(loop)
    router: EmbeddedRouter | None = None
    raw: Transport | None = None
    sup: Supervisor | None = None
    try:
        if zygote is not None:
            zygote.attach(loop, log_dir / "zygote.log")
        access = _run_access(cfg, out_dir) if secure else None
        if not connect:
            router = EmbeddedRouter(access=access.router if access else None).open()
            connect = [router.endpoint]
            log.info("embedded router on %s", router.endpoint)
        write_connect(out_dir, connect)  # for `swarm inject` (the port is random)
        raw = await Transport.open(connect, access=_launcher_access(access, tls_ca))
        from protocol.messages import BadMessageCounter

        bad = BadMessageCounter()
        tr = _authenticated(raw, cfg.run_id, swarm_key, bad)
        world = _WorldMessages(tr, cfg.run_id, on_progress, t_start, bad)
        sup = _supervisor(cfg, out_dir, Starter(zygote, fork_env, spawn_env), tr, world)
        specs = role_specs(
            cfg, out_dir, connect, ready_timeout, swarm_key, access, tls_ca, live_port=live_port
        )
        await _start_roles(sup, specs)
        try:
            d = await _until_done(sup, world.done, stop)
        except RunFailed:
            await sup.terminate()
            _record_agent_failure(sup, out_dir / "events.jsonl", world.last_progress)
            raise
        for reason, n in raw.drops.items():  # dropped unread by the transport
            if n:
                bad.add(reason, n)
        return await _collect(sup, d, out_dir, t_start, bad.as_dict(), router_up=raw.connected)
    finally:
        for sig in STOP_SIGNALS:
            loop.remove_signal_handler(sig)
        if sup is not None:
            await sup.terminate()
        if zygote is not None:
            zygote.stop()  # reaped already unless it had to be killed
        if raw is not None:
            await raw.close()
        if router is not None:
            router.close()
