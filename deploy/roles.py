"""The roles a swarm's processes play (world, agents), as data, and how one is run.

A :class:`RoleSpec` is everything a world or agent process needs to know (which run,
which config file, which routers, which robots, where its outputs go, how long to
wait): frozen, validated, JSON-able. The supervisor sends it to the zygote, which
forks a child that calls :func:`run_role`; `swarm world` and `swarm agent` build one
from their arguments and call :func:`run_role` in their own process. Nothing here
imports the CLI.

Cheap to import (the CLI imports it before its zygote is up): the world and agent
code is imported by :func:`run_role` itself.
"""

from __future__ import annotations

import contextlib
import gc
import logging
import os
import signal
import sys
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

from protocol.keys import compact_ids as compact_ids  # re-exported
from protocol.keys import parse_ids as parse_ids  # re-exported

if TYPE_CHECKING:
    from deploy.config import SwarmConfig
    from protocol.auth import Keyring

log = logging.getLogger("swarm.roles")

ROLES = ("world", "agent")


@dataclass(frozen=True)
class RoleSpec:
    """One world or agent process of run ``run_id``.

    ``config_path``: the run's resolved config.json; ``connect``: zenoh router
    endpoints; ``ids``: the robots of an agent process (none for the world);
    ``out_dir``: where the world writes its outputs; ``ready_timeout``: how long the
    world waits for every agent, s; ``world_timeout``: how long agents wait for the
    world, s; ``name``: the process's name in logs and log files (``world``,
    ``agent-7``, ``agents-0-14``); ``key_path``: the swarm key (world) or this
    process's robot keys (agents), empty for an unauthenticated (``--insecure``) run;
    ``incarnation``: 0 for the first process of these robots, n for its n-th restart;
    ``credentials_path``: this process's zenoh user and password (a one-line
    ``user:password`` file, mode 0600; protocol.access), empty if its router asks for
    none; ``tls_ca``: the CA that signed its ``tls/`` router's certificate, or empty;
    ``live_port``: the world serves its recording's channels live over the Foxglove
    WebSocket protocol on 127.0.0.1:``live_port`` (0: off, nothing started).
    """

    role: str
    run_id: str
    config_path: str
    connect: tuple[str, ...]
    name: str
    ids: tuple[int, ...] = ()
    out_dir: str = ""
    ready_timeout: float = 120.0
    world_timeout: float = 120.0
    key_path: str = ""
    incarnation: int = 0
    credentials_path: str = ""
    tls_ca: str = ""
    live_port: int = 0

    def __post_init__(self) -> None:
        if self.role not in ROLES:
            raise ValueError(f"role: must be one of {ROLES}, got {self.role!r}")
        if not self.connect or not all(isinstance(e, str) and e for e in self.connect):
            raise ValueError(f"connect: expected one or more endpoints, got {self.connect!r}")
        if self.role == "agent" and not self.ids:
            raise ValueError("ids: an agent process needs at least one robot id")
        if self.role == "world" and self.ids:
            raise ValueError(f"ids: the world has no robot ids, got {self.ids!r}")
        if any(isinstance(i, bool) or not isinstance(i, int) or i < 0 for i in self.ids):
            raise ValueError(f"ids: expected robot ids >= 0, got {self.ids!r}")
        for name in ("ready_timeout", "world_timeout"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: must be > 0 s, got {getattr(self, name)!r}")
        port = self.live_port
        if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port < 65536:
            raise ValueError(f"live_port: expected a TCP port (0: off), got {port!r}")
        if port and self.role != "world":
            raise ValueError("live_port: only the world serves a live view")

    @classmethod
    def world(
        cls,
        run_id: str,
        config_path: str,
        connect: Sequence[str],
        out_dir: str,
        ready_timeout: float = 120.0,
    ) -> RoleSpec:
        """The world process of a run."""
        return cls(
            "world", run_id, config_path, tuple(connect), "world", (), out_dir, ready_timeout
        )

    @classmethod
    def agents(
        cls,
        run_id: str,
        config_path: str,
        connect: Sequence[str],
        ids: Sequence[int],
        world_timeout: float = 120.0,
    ) -> RoleSpec:
        """An agent process for robots ``ids``, named after them."""
        ids = tuple(ids)
        return cls(
            "agent",
            run_id,
            config_path,
            tuple(connect),
            agent_process_name(ids),
            ids,
            world_timeout=world_timeout,
        )

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON types (lists for the tuples)."""
        d = asdict(self)
        d["connect"], d["ids"] = list(self.connect), list(self.ids)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RoleSpec:
        """Inverse of :meth:`to_dict` (a ``ValueError`` names a bad field)."""
        try:
            return cls(**{**d, "connect": tuple(d["connect"]), "ids": tuple(d.get("ids", ()))})
        except (KeyError, TypeError) as exc:
            raise ValueError(f"not a role spec: {exc}") from exc

    def cli_args(self) -> list[str]:
        """The same role as `swarm world|agent` arguments (processes that cannot fork)."""
        args = [self.role, "--config", self.config_path, "--connect", ",".join(self.connect)]
        args += ["--swarm-key", self.key_path] if self.key_path else ["--insecure"]
        args += ["--credentials", self.credentials_path] if self.credentials_path else []
        args += ["--tls-ca", self.tls_ca] if self.tls_ca else []
        if self.role == "world":
            args += ["--live", str(self.live_port)] if self.live_port else []
            return [*args, "--out", self.out_dir, "--ready-timeout", repr(self.ready_timeout)]
        return [*args, "--ids", compact_ids(self.ids), "--world-timeout", repr(self.world_timeout)]


def agent_process_name(ids: Sequence[int]) -> str:
    """``agent-7`` for one robot, ``agents-0-14`` for several (first and last id)."""
    return f"agent-{ids[0]}" if len(ids) == 1 else f"agents-{ids[0]}-{ids[-1]}"


def title(spec: RoleSpec) -> str:
    """The process title: ``swarm world <run-id>`` or ``swarm agent <run-id> <ids>``."""
    if spec.role == "world":
        return f"swarm world {spec.run_id}"
    return f"swarm agent {spec.run_id} {compact_ids(spec.ids)}"


def set_title(text: str) -> None:
    """Name this process as `ps` and /proc/<pid>/cmdline show it."""
    import setproctitle

    setproctitle.setproctitle(text)


def setup_logging(role: str, level: int = logging.INFO) -> None:
    """One format for every process of a swarm: time, role, logger, level."""
    logging.basicConfig(
        level=level,
        format=f"%(asctime)s {role} %(name)s %(levelname)s: %(message)s",
        stream=sys.stderr,
    )


def watch_parent() -> None:
    """A child started by `swarm run` dies with its launcher (no orphans).

    ``LMST_SWARM_PARENT`` names the parent it must outlive no longer: on Linux the
    kernel sends SIGTERM when that parent ends (PR_SET_PDEATHSIG), and a parent that
    is already gone ends this process now.
    """
    parent = os.environ.get("LMST_SWARM_PARENT")
    if not parent or not sys.platform.startswith("linux"):
        return
    import ctypes

    libc = ctypes.CDLL(None, use_errno=True)
    pr_set_pdeathsig = 1
    libc.prctl(pr_set_pdeathsig, signal.SIGTERM)
    if str(os.getppid()) != parent:  # the parent died before we got here
        sys.exit(f"parent {parent} is gone")


#: The signals that stop a run, a study, a router or a role as Ctrl-C does: SIGTERM
#: (``kill``, ``timeout``, a batch system) and SIGHUP (the terminal closed, the ssh link
#: dropped), which would otherwise end the process before it writes what the run did.
#: Exit 128 + the signal.
STOP_SIGNALS: Final = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)

#: the signal that is ending this process (install_sigterm's handler), if one is
_terminated_by: list[int] = []


def terminated_by() -> str | None:
    """``terminated by SIGTERM`` (the first stop signal this process took), or None."""
    return f"terminated by {signal.Signals(_terminated_by[0]).name}" if _terminated_by else None


def install_sigterm() -> None:
    """SIGTERM, SIGHUP and SIGINT end the process through the normal path (sessions get
    closed, the world's `end` line names the signal): SystemExit(128 + the signal). A
    standalone `swarm world` stopped by SIGHUP (a closed terminal) died at once, and by
    Ctrl-C ended as "CancelledError"."""

    def handler(signum: int, _frame: object) -> None:
        _terminated_by.append(signum)
        raise SystemExit(128 + signum)

    for sig in STOP_SIGNALS:
        signal.signal(sig, handler)


# --- running a role --------------------------------------------------------------------
#: CPython's collector thresholds in the swarm's processes (CPython's default: 700, 10,
#: 10). A tick allocates thousands of short-lived containers (decoded messages, rows,
#: per-robot lists) that reference counting frees anyway; at the default the young
#: generation is scanned every 700 allocations and survivors of a half-done tick are
#: promoted and scanned again. Measured at 1000 robots: in one process
#: (benchmarks/bench_world_tick.py, 20 ticks) wall 6.3 -> 5.7 s; distributed, packed
#: (ΔT_c = 0.5 s, 20 s, 2 alternated pairs) 18.6 -> 17.8 s; the default run unchanged.
GC_THRESHOLDS = (10_000, 10, 10)


@contextlib.contextmanager
def tick_gc() -> Iterator[None]:
    """Run the block with :data:`GC_THRESHOLDS` (the previous thresholds restored after)."""
    old = gc.get_threshold()
    gc.set_threshold(*GC_THRESHOLDS)
    try:
        yield
    finally:
        gc.set_threshold(*old)


def run_role(spec: RoleSpec) -> int:
    """Run ``spec`` in this process until its run ends; the exit status."""
    set_title(title(spec))
    watch_parent()
    install_sigterm()
    from deploy.config import config_from_json

    cfg = config_from_json(Path(spec.config_path).read_text())
    if cfg.run_id != spec.run_id:
        raise ValueError(
            f"run_id: the spec says {spec.run_id!r}, {spec.config_path} says {cfg.run_id!r}"
        )
    if spec.incarnation > 0:
        # Test fault hooks (LMST_SWARM_FAULT) are for the first process of a robot only.
        os.environ.pop("LMST_SWARM_FAULT", None)
    from protocol.access import ClientAccess
    from protocol.transport import client_access

    # The runtimes open their own sessions: they take this role's credentials and TLS
    # trust from the context (asyncio.run inside it copies it into their tasks).
    with client_access(ClientAccess.from_files(spec.credentials_path, spec.tls_ca)), tick_gc():
        if spec.role == "world":
            return _run_world(spec, cfg)
        return _run_agents(spec, cfg)


def check_files(spec: RoleSpec) -> None:
    """Read ``spec``'s key file as :func:`run_role` will: a ValueError (AuthError)
    naming the file if it is missing, not a key, or lacks this role's keys. `swarm
    world` and `swarm agent` call it before anything starts."""
    from protocol.auth import AuthError

    if spec.key_path:
        try:
            _keyring(spec)
        except UnicodeDecodeError:
            raise AuthError(f"key file {spec.key_path}: not a key file (not text)") from None


def _keyring(spec: RoleSpec) -> Keyring | None:
    """This process's keys (None: unauthenticated). An agent process keeps only its own
    robots' keys, even when it was handed the swarm key (multi-host)."""
    from protocol.auth import Keyring, load_keyring

    if not spec.key_path:
        log.warning("authentication is OFF (--insecure): anyone on the router can speak")
        return None
    keyring = load_keyring(Path(spec.key_path), spec.run_id)
    if spec.role == "agent":
        if keyring.swarm_key is not None:
            return Keyring.for_robots(spec.run_id, keyring.swarm_key, spec.ids)
        missing = sorted(set(spec.ids) - set(keyring.robot_keys or {}))
        if missing:
            raise ValueError(f"{spec.key_path}: no key for robot(s) {missing}")
    elif keyring.swarm_key is None:
        raise ValueError(f"{spec.key_path}: the world needs the swarm key, not robot keys")
    return keyring


def _run_world(spec: RoleSpec, cfg: SwarmConfig) -> int:
    """The world: every tick of the run, then its outputs in ``spec.out_dir``."""
    import asyncio

    from deploy.config import role_digest
    from deploy.rundir import write_world_outputs
    from world.core import setup_from_config
    from world.faults import FaultPolicy
    from world.recorder import EventLog
    from world.recording import attach_recording
    from world.runtime import RunAborted, WorldRuntime

    out = Path(spec.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    events = EventLog(out / "events.jsonl")
    faults = cfg.faults
    policy = FaultPolicy(
        on_agent_failure=faults.on_agent_failure,
        missed_deadlines=faults.missed_deadlines,
        outage_timeout_s=faults.outage_timeout_s,
    )
    rt = WorldRuntime(
        setup_from_config(cfg),
        cfg.run_id,
        cfg.clock,
        cfg.deadline_s,
        events,
        policy,
        keyring=_keyring(spec),
        digest=role_digest(cfg),
    )
    # Streamed while the world runs, flushed every 0.5 s: what a dead world leaves.
    try:
        recording = attach_recording(rt.core, out, cfg.to_json(), live_port=spec.live_port)
    except OSError as exc:  # the live view's port taken meanwhile, the file not writable
        events.log(0.0, "end", ok=False, reason=str(exc), wall_s=0.0)
        events.close()
        log.error("run aborted: %s", exc)
        return 1

    def finished(metrics: dict) -> None:
        events.log(rt.core.t, "end", ok=True, wall_s=rt.wall_s)
        recording.close(metrics)
        write_world_outputs(rt.core, metrics, out)

    async def main() -> None:
        try:
            await rt.run(list(spec.connect), ready_timeout=spec.ready_timeout, on_finished=finished)
        except BaseException as exc:
            # the launcher's teardown, a user's kill: not the exception
            reason = terminated_by() or f"{type(exc).__name__}: {exc}"
            events.log(rt.core.t, "end", ok=False, reason=reason, wall_s=rt.wall_s)
            raise
        finally:
            recording.close()  # idempotent: a failed run keeps what it recorded
            events.close()

    try:
        asyncio.run(main())
    except RunAborted as exc:
        # A named end of the run (a failed agent under `fail`, a lost transport): one
        # line, no traceback; the launcher reads the reason from the `end` event.
        log.error("run aborted: RunAborted: %s", exc)
        return 1
    if os.environ.get("LMST_SWARM_FAULT") == "world:killed-after-outputs":  # tests
        os.kill(os.getpid(), signal.SIGKILL)
    return 0


def _run_agents(spec: RoleSpec, cfg: SwarmConfig) -> int:
    """The agents of robots ``spec.ids``, one asyncio agent each, until shutdown."""
    import asyncio

    from agents.runtime import RunEndedEarly, WorldLost, run_agents
    from deploy.build import agent_program, make_agent
    from deploy.config import role_digest
    from protocol.transport import agent_runtime_env

    os.environ.update(agent_runtime_env(len(spec.ids)))  # before this process's first session

    n = len(cfg.robots)
    missing = [i for i in spec.ids if i >= n]
    if missing:
        raise ValueError(f"ids: no such robot(s) {missing} (the swarm has {n})")
    compiled = agent_program(cfg) if cfg.agent.controller == "safe" else None
    agents = [make_agent(cfg, i, compiled) for i in spec.ids]
    try:
        bad = asyncio.run(
            run_agents(
                agents,
                list(spec.connect),
                cfg.run_id,
                cfg.clock,
                world_timeout=spec.world_timeout,
                outage_timeout=cfg.faults.outage_timeout_s,
                keyring=_keyring(spec),
                digest=role_digest(cfg),
            )
        )
    except (WorldLost, RunEndedEarly) as exc:
        # The run's end as these agents saw it (the world gone, a run that failed): one
        # line and status 1, as the world's RunAborted; it was a traceback in each log.
        log.error("agents %s: %s", compact_ids(spec.ids), exc)
        return 1
    if bad:
        log.warning("bad messages dropped: %s", bad)
    return 0
