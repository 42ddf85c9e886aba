"""`swarm run`: start a router, a world and the agents; watch them; collect the run.

The launcher owns every process it starts. It waits for readiness on messages and
liveliness (never on fixed sleeps), shows progress, and shuts everything down on
completion, on Ctrl-C / SIGTERM, or as soon as a child dies — then names the child
and its exit status. Children also watch their parent (PR_SET_PDEATHSIG) and the
router, so none is left behind if the launcher itself is killed.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import multiprocessing
import multiprocessing.context
import multiprocessing.process
import os
import signal
import sys
import time
from collections.abc import Callable
from pathlib import Path

from deploy.config import SwarmConfig

log = logging.getLogger("swarm.launcher")


class RunFailed(RuntimeError):
    """A run could not complete; the message says which process and why."""


class Interrupted(RunFailed):
    """Ctrl-C or SIGTERM stopped the run (everything it started was shut down)."""


class Child:
    """A process the launcher started: a subprocess or a forked agent."""

    def __init__(self, name: str, pid: int, log_path: Path) -> None:
        self.name = name
        self.pid = pid
        self.log_path = log_path

    @property
    def returncode(self) -> int | None:
        raise NotImplementedError

    async def wait(self) -> int:
        raise NotImplementedError

    def tail(self, lines: int = 15) -> str:
        try:
            text = self.log_path.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return "\n".join(text[-lines:])


class _Subprocess(Child):
    def __init__(self, name: str, proc: asyncio.subprocess.Process, log_path: Path) -> None:
        super().__init__(name, proc.pid, log_path)
        self.proc = proc

    @property
    def returncode(self) -> int | None:
        return self.proc.returncode

    async def wait(self) -> int:
        return await self.proc.wait()


class _Forked(Child):
    """An agent process forked from the preloaded zygote (multiprocessing forkserver)."""

    def __init__(self, name: str, proc: multiprocessing.process.BaseProcess, log_path: Path):
        assert proc.pid is not None
        super().__init__(name, proc.pid, log_path)
        self.proc = proc
        self._done: asyncio.Future[int] | None = None

    @property
    def returncode(self) -> int | None:
        return self.proc.exitcode

    async def wait(self) -> int:
        loop = asyncio.get_running_loop()
        if self._done is None:
            self._done = loop.create_future()
            fd = self.proc.sentinel

            def ended() -> None:
                loop.remove_reader(fd)
                self.proc.join()
                if not self._done.done():  # type: ignore[union-attr]
                    self._done.set_result(int(self.proc.exitcode or 0))  # type: ignore[union-attr]

            loop.add_reader(fd, ended)
        return await self._done


def _chunks(ids: list[int], k: int) -> list[list[int]]:
    return [ids[i : i + k] for i in range(0, len(ids), k)]


async def _spawn(name: str, args: list[str], log_dir: Path, env: dict[str, str]) -> Child:
    log_path = log_dir / f"{name}.log"
    fh = open(log_path, "wb")  # noqa: SIM115 - handed to the child, closed below
    try:
        proc = await asyncio.create_subprocess_exec(
            sys.executable,
            "-m",
            "deploy.cli",
            *args,
            stdin=asyncio.subprocess.DEVNULL,
            stdout=fh,
            stderr=asyncio.subprocess.STDOUT,
            env=env,
            start_new_session=True,
        )
    finally:
        fh.close()
    return _Subprocess(name, proc, log_path)


#: Modules the zygote imports once so that every forked agent starts warm (an agent
#: process costs ~0.45 s of imports otherwise, ×30 on 2 cores). No zenoh session is
#: opened before the fork: each agent opens its own afterwards.
ZYGOTE_PRELOAD = ["deploy.zygote"]


def _forkserver() -> multiprocessing.context.BaseContext | None:
    if "forkserver" not in multiprocessing.get_all_start_methods():
        return None
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(ZYGOTE_PRELOAD)
    return ctx


def _spawn_forked(
    ctx: multiprocessing.context.BaseContext, name: str, args: list[str], log_dir: Path
) -> Child:
    from deploy.zygote import agent_entry

    log_path = log_dir / f"{name}.log"
    proc = ctx.Process(target=agent_entry, args=(args, str(log_path)), name=name, daemon=False)  # type: ignore[attr-defined]
    proc.start()
    return _Forked(name, proc, log_path)


def _signal(child: Child, sig: int) -> None:
    """Signal the child's process group (the child itself if it has none yet)."""
    try:
        os.killpg(child.pid, sig)
    except ProcessLookupError:
        with contextlib.suppress(ProcessLookupError):
            os.kill(child.pid, sig)


async def _terminate(children: list[Child], grace: float = 5.0) -> None:
    """SIGTERM every live child's process group, then SIGKILL what is left."""
    live = [c for c in children if c.returncode is None]
    for c in live:
        _signal(c, signal.SIGTERM)
    if not live:
        return
    _, pending = await asyncio.wait([asyncio.create_task(c.wait()) for c in live], timeout=grace)
    for c in live:
        if c.returncode is None:
            _signal(c, signal.SIGKILL)
    if pending:
        await asyncio.wait(pending, timeout=grace)


async def launch(
    cfg: SwarmConfig,
    out_dir: Path,
    connect: list[str] | None,
    on_progress: Callable[[int, int, float], None] | None = None,
    ready_timeout: float = 120.0,
    fork_agents: bool = True,
) -> dict:
    """Run a resolved config distributed over zenoh; return the world's metrics."""
    from protocol import keys
    from protocol.messages import BadMessageCounter, Done, Progress, decode_or_count
    from protocol.transport import EmbeddedRouter, Transport

    log_dir = out_dir / "logs"
    log_dir.mkdir(parents=True, exist_ok=True)
    config_path = out_dir / "config.json"
    env = dict(os.environ)
    env["LMST_SWARM_PARENT"] = str(os.getpid())
    env.setdefault("PYTHONUNBUFFERED", "1")

    router = None
    if not connect:
        router = EmbeddedRouter()
        router.__enter__()
        connect = [router.endpoint]
        log.info("embedded router on %s", router.endpoint)
    children: list[Child] = []
    tr = None
    loop = asyncio.get_running_loop()
    stop_signal: asyncio.Future[int] = loop.create_future()

    def on_signal(signum: int) -> None:
        if not stop_signal.done():
            stop_signal.set_result(signum)

    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, on_signal, sig)
    try:
        tr = await Transport.open(connect)
        bad = BadMessageCounter()
        done: asyncio.Future[Done] = loop.create_future()
        t_start = time.perf_counter()

        def on_progress_msg(_key: str, payload: bytes) -> None:
            p = decode_or_count(payload, Progress, bad, log)
            if p is not None and on_progress is not None:
                on_progress(p.k, p.total_k, time.perf_counter() - t_start)

        def on_done(_key: str, payload: bytes) -> None:
            d = decode_or_count(payload, Done, bad, log)
            if d is not None and not done.done():
                done.set_result(d)

        tr.subscribe(keys.ctl(cfg.run_id, "progress"), on_progress_msg)
        tr.subscribe(keys.ctl(cfg.run_id, "done"), on_done)

        ep = ",".join(connect)
        children.append(
            await _spawn(
                "world",
                [
                    "world",
                    "--config",
                    str(config_path),
                    "--connect",
                    ep,
                    "--out",
                    str(out_dir),
                    "--ready-timeout",
                    str(ready_timeout),
                ],
                log_dir,
                env,
            )
        )
        ids = [r.id for r in cfg.robots]
        ctx = _forkserver() if fork_agents else None
        for chunk in _chunks(ids, cfg.agents_per_process):
            name = f"agent-{chunk[0]}" if len(chunk) == 1 else f"agents-{chunk[0]}-{chunk[-1]}"
            args = [
                "agent",
                "--config",
                str(config_path),
                "--connect",
                ep,
                "--ids",
                ",".join(map(str, chunk)),
            ]
            if ctx is not None:
                children.append(_spawn_forked(ctx, name, args, log_dir))
            else:
                children.append(await _spawn(name, args, log_dir, env))
        waits = {asyncio.create_task(c.wait()): c for c in children}
        pending: set[asyncio.Future] = {done, stop_signal, *waits}
        while True:
            finished, pending = await asyncio.wait(pending, return_when=asyncio.FIRST_COMPLETED)
            if stop_signal in finished:
                raise Interrupted(f"interrupted by {signal.Signals(stop_signal.result()).name}")
            if done in finished:
                d = done.result()
                if not d.ok:
                    raise RunFailed(f"world: {d.reason} (see {log_dir / 'world.log'})")
                break
            for task in finished:
                c = waits[task]
                rc = c.returncode
                if rc != 0 or c.name == "world":
                    raise RunFailed(
                        f"{c.name} exited with status {rc} before the run finished; "
                        f"last lines of {c.log_path}:\n{c.tail()}"
                    )
        # Normal end: the world published shutdown; let everyone exit by themselves.
        remaining = [asyncio.create_task(c.wait()) for c in children if c.returncode is None]
        if remaining:
            await asyncio.wait(remaining, timeout=15.0)
        stuck = [c.name for c in children if c.returncode is None]
        if stuck:
            log.warning("killing children that did not exit after shutdown: %s", stuck)
        failed = [(c.name, c.returncode) for c in children if c.returncode not in (0, None)]
        if failed:
            raise RunFailed(f"children failed at shutdown: {failed} (logs in {log_dir})")
        metrics = json.loads((out_dir / "metrics.json").read_text())
        metrics["wall_total_s"] = time.perf_counter() - t_start
        return metrics
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.remove_signal_handler(sig)
        await _terminate(children)
        if tr is not None:
            await tr.close()
        if router is not None:
            router.__exit__(None, None, None)
