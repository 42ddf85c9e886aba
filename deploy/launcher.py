"""`swarm run`: start a router, a world and the agents; watch them; collect the run.

The launcher owns every process it starts. It waits for readiness on messages and
liveliness (never on fixed sleeps), shows progress, and shuts everything down on
completion, on Ctrl-C / SIGTERM, or as soon as a child dies — then names the child
and its exit status. Children also watch their parent (PR_SET_PDEATHSIG) and the
router, so none is left behind if the launcher itself is killed.

The world and the agents are forked from a zygote (deploy/zygote.py) that the
launcher starts first, so that their imports are paid once and overlap with the
launcher's own start-up; without fork they are plain subprocesses.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from deploy.config import SwarmConfig

log = logging.getLogger("swarm.launcher")

#: how long a world that exited cleanly may take to have its `done` delivered, s
DONE_GRACE_S = 2.0


class RunFailed(RuntimeError):
    """A run could not complete; the message says which process and why."""


class Interrupted(RunFailed):
    """Ctrl-C or SIGTERM stopped the run (everything it started was shut down)."""


class Child:
    """A process the launcher started: a subprocess, the zygote or one of its forks."""

    def __init__(self, name: str, pid: int | None, log_path: Path) -> None:
        self.name = name
        self.pid = pid  # None until a forked child is reported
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


def _chunks(ids: list[int], k: int) -> list[list[int]]:
    return [ids[i : i + k] for i in range(0, len(ids), k)]


class _ZygoteChild(Child):
    """A world or agent process forked by the zygote; it reaps it and reports the status."""

    def __init__(
        self, name: str, log_path: Path, loop: asyncio.AbstractEventLoop, zygote: Zygote
    ) -> None:
        super().__init__(name, None, log_path)
        self.zygote = zygote
        self._status: int | None = None
        self._done: asyncio.Future[int] = loop.create_future()

    @property
    def returncode(self) -> int | None:
        return self._status

    def exited(self, status: int) -> None:
        if self._status is None:
            self._status = status
            self._done.set_result(status)

    async def wait(self) -> int:
        return await asyncio.shield(self._done)


class Zygote(Child):
    """The zygote process (deploy/zygote.py): the world and the agents are forked from it.

    Started with :meth:`start` as early as possible (before the configuration is even
    resolved: its imports overlap with the launcher's), then driven from the event
    loop: :meth:`attach`, :meth:`fork`, :meth:`close_input`. Commands are queued and
    written as the pipe accepts them, so forking never blocks the loop; the zygote
    runs them in order as soon as its imports are done.
    """

    def __init__(self, proc: subprocess.Popen[bytes]) -> None:
        super().__init__("zygote", proc.pid, Path(os.devnull))  # log: see attach()
        self.proc = proc
        self._loop: asyncio.AbstractEventLoop | None = None
        self._outbox = bytearray()
        self._inbuf = b""
        self._unforked: dict[str, _ZygoteChild] = {}
        self._by_pid: dict[int, _ZygoteChild] = {}
        self._closing = False
        self._done: asyncio.Future[int] | None = None

    @classmethod
    def start(cls) -> Zygote | None:
        """Start the zygote (None where processes cannot fork)."""
        from deploy.zygote import spawn

        proc = spawn()
        return cls(proc) if proc is not None else None

    def stop(self) -> None:
        """End the zygote now if it still runs (SIGTERM, then SIGKILL); close its pipes."""
        if self._loop is not None:
            for pipe in (self.proc.stdin, self.proc.stdout):
                if pipe is not None and not pipe.closed:
                    self._loop.remove_reader(pipe.fileno())
                    self._loop.remove_writer(pipe.fileno())
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        for pipe in (self.proc.stdin, self.proc.stdout):
            if pipe is not None:
                pipe.close()

    # -- Child
    @property
    def returncode(self) -> int | None:
        return self.proc.poll()  # also before its end of output has been read

    async def wait(self) -> int:
        if self.proc.returncode is not None:
            return self.proc.returncode
        assert self._done is not None, "attach() first"
        return await asyncio.shield(self._done)

    # -- driving it from the loop
    def attach(self, loop: asyncio.AbstractEventLoop, log_path: Path) -> None:
        """Read the zygote's reports on ``loop``; its own stderr goes to ``log_path``."""
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self._loop = loop
        self._done = loop.create_future()
        self.log_path = log_path
        os.set_blocking(self.proc.stdin.fileno(), False)
        os.set_blocking(self.proc.stdout.fileno(), False)
        loop.add_reader(self.proc.stdout.fileno(), self._on_readable)
        self._send({"op": "log", "path": str(log_path)})

    def warm_up(self, config_path: Path) -> None:
        """Have the zygote pay the agents' one-off costs once, before their forks."""
        self._send({"op": "warm", "config": str(config_path)})

    def fork(self, name: str, args: list[str], log_dir: Path, env: dict[str, str]) -> Child:
        """Fork ``swarm ARGS`` as child ``name`` (its pid is known once it is forked)."""
        assert self._loop is not None, "attach() first"
        child = _ZygoteChild(name, log_dir / f"{name}.log", self._loop, self)
        self._unforked[name] = child
        self._send(
            {"op": "fork", "name": name, "argv": args, "log": str(child.log_path), "env": env}
        )
        return child

    def close_input(self) -> None:
        """No more commands (queued ones are still sent): the zygote exits after its
        last child."""
        self._closing = True
        self._flush()

    def _send(self, command: dict) -> None:
        if not self._closing:
            self._outbox += (json.dumps(command) + "\n").encode()
            self._flush()

    def _flush(self) -> None:
        stdin = self.proc.stdin
        if stdin is None or stdin.closed or self._loop is None:
            return
        fd = stdin.fileno()
        try:
            while self._outbox:
                del self._outbox[: os.write(fd, self._outbox)]
        except BlockingIOError:
            self._loop.add_writer(fd, self._flush)
            return
        except BrokenPipeError:  # the zygote is gone; its exit shows on its stdout
            self._outbox.clear()
        self._loop.remove_writer(fd)
        if self._closing:
            stdin.close()

    def _on_readable(self) -> None:
        assert self.proc.stdout is not None
        try:
            data = os.read(self.proc.stdout.fileno(), 65536)
        except BlockingIOError:
            return
        if not data:
            self._on_eof()
            return
        self._inbuf += data
        *lines, self._inbuf = self._inbuf.split(b"\n")
        for line in lines:
            if not line.strip():
                continue
            event = json.loads(line)
            if event["event"] == "forked":
                child = self._unforked.pop(event["name"])
                child.pid = int(event["pid"])
                self._by_pid[child.pid] = child
            elif event["event"] == "exit":
                pid_child = self._by_pid.pop(int(event["pid"]), None)
                if pid_child is not None:
                    pid_child.exited(int(event["status"]))
            elif event["event"] == "ready":
                log.info("zygote ready (imports took %.2f s)", event.get("preload_s", 0.0))

    def _on_eof(self) -> None:
        """The zygote exited: collect its status; children it could not report are lost."""
        assert self._loop is not None and self.proc.stdout is not None
        self._loop.remove_reader(self.proc.stdout.fileno())
        try:
            status = self.proc.wait(timeout=5.0)
        except subprocess.TimeoutExpired:  # closed its stdout but lives on: end it
            self.proc.kill()
            status = self.proc.wait()
        # The zygote's own status first, so that the launcher sees the cause before the
        # knock-on exits of the children below.
        if self._done is not None and not self._done.done():
            self._done.set_result(status)
        for child in list(self._by_pid.values()):
            # Forked but never reported (the zygote was killed): make sure it is gone.
            _signal(child, signal.SIGKILL)
            child.exited(-signal.SIGKILL)
        for child in self._unforked.values():
            child.exited(-signal.SIGTERM)  # never started
        self._by_pid.clear()
        self._unforked.clear()


def _exited_early(child: Child) -> str:
    return (
        f"{child.name} exited with status {child.returncode} before the run finished; "
        f"last lines of {child.log_path}:\n{child.tail()}"
    )


def _signal(child: Child, sig: int) -> None:
    """Signal the child's process group (the child itself if it has none yet)."""
    if child.pid is None:
        return
    try:
        os.killpg(child.pid, sig)
    except ProcessLookupError:
        with contextlib.suppress(ProcessLookupError):
            os.kill(child.pid, sig)


async def _terminate(children: list[Child], grace: float = 5.0) -> None:
    """SIGTERM every live child's process group, then SIGKILL what is left.

    The zygote, on SIGTERM, forks nothing more and passes the SIGTERM on to its
    children (so they get one, not two), then reports their ends.
    """
    live = [c for c in children if c.returncode is None]
    for c in live:
        if not (isinstance(c, _ZygoteChild) and c.zygote.returncode is None):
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
    zygote: Zygote | None = None,
) -> dict:
    """Run a resolved config distributed over zenoh; return the world's metrics.

    ``zygote`` is one started earlier (see :meth:`Zygote.start`); launch owns it from
    here on. With ``fork_agents=False`` every process is a fresh interpreter.
    """
    from protocol import keys
    from protocol.messages import BadMessageCounter, Done, Progress, decode_or_count
    from protocol.transport import EmbeddedRouter, Transport, lean_runtime_env

    t_start = time.perf_counter()
    log_dir = out_dir / "logs"
    log_dir.mkdir(parents=True, exist_ok=True)
    config_path = out_dir / "config.json"
    # What the world and the agents get on top of the zygote's (the launcher's)
    # environment: the lean zenoh runtime, unless the user chose one. This process
    # takes it too, for its router and session, which have not been opened yet.
    runtime = lean_runtime_env()
    os.environ.update(runtime)
    child_env = {"PYTHONUNBUFFERED": "1", **runtime}
    env = {**os.environ, **child_env, "LMST_SWARM_PARENT": str(os.getpid())}

    children: list[Child] = []
    if zygote is not None and not fork_agents:
        zygote.stop()
        zygote = None
    elif zygote is None and fork_agents:
        zygote = Zygote.start()
    router = None
    tr = None
    loop = asyncio.get_running_loop()
    stop_signal: asyncio.Future[int] = loop.create_future()

    def on_signal(signum: int) -> None:
        if not stop_signal.done():
            stop_signal.set_result(signum)

    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, on_signal, sig)
    try:
        if zygote is not None:
            zygote.attach(loop, log_dir / "zygote.log")
            children.append(zygote)
        if not connect:
            router = EmbeddedRouter()
            router.open()
            connect = [router.endpoint]
            log.info("embedded router on %s", router.endpoint)
        tr = await Transport.open(connect)
        bad = BadMessageCounter()
        done: asyncio.Future[Done] = loop.create_future()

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
        roles: list[tuple[str, list[str]]] = [
            (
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
            )
        ]
        for chunk in _chunks([r.id for r in cfg.robots], cfg.agents_per_process):
            name = f"agent-{chunk[0]}" if len(chunk) == 1 else f"agents-{chunk[0]}-{chunk[-1]}"
            ids = ",".join(map(str, chunk))
            roles.append(
                (name, ["agent", "--config", str(config_path), "--connect", ep, "--ids", ids])
            )
        for name, args in roles:
            if zygote is not None:
                children.append(zygote.fork(name, args, log_dir, child_env))
                if name == "world":  # the world starts while the zygote warms up
                    zygote.warm_up(config_path)
            else:
                children.append(await _spawn(name, args, log_dir, env))
        if zygote is not None:
            zygote.close_input()  # it exits after its last child
        waits: dict[asyncio.Future, Child] = {asyncio.create_task(c.wait()): c for c in children}
        pending: set[asyncio.Future] = {done, stop_signal, *waits}
        while not done.done():
            finished, pending = await asyncio.wait(pending, return_when=asyncio.FIRST_COMPLETED)
            if stop_signal in finished:
                raise Interrupted(f"interrupted by {signal.Signals(stop_signal.result()).name}")
            # The zygote first: when it dies its children die with it, and the run's
            # error must name the cause, not a knock-on exit seen in the same batch.
            ended = sorted(finished & waits.keys(), key=lambda task: waits[task].name != "zygote")
            for task in ended:
                c = waits[task]
                essential = c.name in ("world", "zygote")
                if c.name == "world" and c.returncode == 0 and not done.done():
                    # The world exits 0 only after a complete run with its outputs written;
                    # its `done`, published just before its session closed, can be lost
                    # with it (zenoh does not flush on close). The exit status is the record.
                    if (out_dir / "metrics.json").exists():
                        log.info("world exited 0 with its outputs written (no `done` seen)")
                        done.set_result(Done(ok=True, reason="done", out_dir=""))
                elif c.returncode == 0 and essential:
                    # A clean exit: the world's `done` may still be on its way.
                    await asyncio.wait({done}, timeout=DONE_GRACE_S)
                if c.returncode != 0 or (essential and not done.done()):
                    raise RunFailed(_exited_early(c))
        d = done.result()
        if not d.ok:
            # A child that died (the zygote, say) is the cause; the world's reason
            # would only be what that did to it.
            dead = [c for c in children if c.returncode not in (None, 0)]
            if dead:
                raise RunFailed(_exited_early(dead[0]))
            raise RunFailed(f"world: {d.reason} (see {log_dir / 'world.log'})")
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
        if zygote is not None:
            zygote.stop()  # reaped already unless it had to be killed
        if tr is not None:
            await tr.close()
        if router is not None:
            router.close()
