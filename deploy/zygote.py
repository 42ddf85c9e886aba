"""The zygote: import the swarm's code once, then fork the world and the agents from it.

`swarm run` starts this process first (``python -m deploy.zygote``), before it even
resolves its configuration, so that the ~0.6 s of imports (numpy, scipy, clarabel,
the agent and world code) overlap with the launcher's own start-up and are paid once
instead of 31 times on a 2-core machine. Each forked child is an independent OS
process: its own interpreter state (copy-on-write), its own process group, its own
log, and its own zenoh session, opened after the fork — the zygote never opens a
session and never starts a thread, so there is no runtime to inherit half-alive.

The supervisor (deploy/children.py, ``Zygote``) talks to it over its stdin and
stdout, one JSON object a line:

- ``{"op": "log", "path": PATH}`` — from now on, the zygote's own stderr goes there;
- ``{"op": "warm", "config": PATH}`` — load the resolved config and warm one agent up
  (the compiled program, the first solve, eq. 15's integral) so that every agent
  forked afterwards starts with those one-off costs paid;
- ``{"op": "fork", "spec": {...}, "log": PATH, "env": {...}}`` — fork a child that
  runs the role ``spec`` (a :class:`deploy.roles.RoleSpec` as a dict) with its output
  in the log and ``env`` added to its environment;

and it answers ``{"event": "ready"}`` (imports done), ``{"event": "forked", "log":
PATH, "pid": PID}`` and ``{"event": "exit", "pid": PID, "status": S}`` (S as
``subprocess`` reports it: the exit code, or minus the signal number). It forks for
as long as its input is open: the supervisor restarts agents through it while the
run goes on, and closes its input at the end of the run.

It titles itself ``swarm zygote``, then ``swarm zygote <run-id>`` once a command
names the run.

End of stdin means no more commands: the zygote keeps reporting exits until its
last child is gone, then exits. SIGTERM (also its parent-death signal, should the
launcher die) means the same at once, with pending commands dropped and every child's
process group sent SIGTERM (SIGKILL after KILL_AFTER_S). The children have a
parent-death signal of their own on the zygote.
"""

from __future__ import annotations

import contextlib
import errno
import gc
import importlib
import json
import os
import selectors
import signal
import subprocess
import sys
import time
import traceback
from pathlib import Path
from typing import Any

#: Imported once, before the first fork (every role's heavy imports; nothing here
#: opens a session or starts a thread).
PRELOAD = (
    "numpy",
    "scipy.sparse",
    "clarabel",
    "msgpack",
    "agents.controller",
    "agents.kernels",
    "agents.robot",
    "agents.runtime",
    "deploy.build",
    "deploy.roles",
    "protocol.access",  # imported by run_role: ~10 ms of CPU per forked agent otherwise
    "protocol.transport",
    "setproctitle",
)
# Not preloaded: the world's own modules (scipy.spatial, world.*, deploy.rundir, ~0.3 s).
# There is one world, so the zygote gains nothing by importing them for it; the world
# imports them after its fork while the agents start, off the critical path.


KILL_AFTER_S = 5.0  # after SIGTERM, children still alive get SIGKILL


def spawn() -> subprocess.Popen[bytes] | None:
    """Start a zygote process (None where processes cannot fork).

    Cheap to import and call: `swarm run` does it first thing (deploy.entry), so this
    module imports nothing but the standard library at its top. The launcher drives it
    through deploy.children.Zygote; its stdin and stdout are the command pipes.
    """
    if not hasattr(os, "fork"):
        return None
    env = dict(os.environ)
    env["LMST_SWARM_PARENT"] = str(os.getpid())
    return subprocess.Popen(
        [sys.executable, "-m", "deploy.zygote"],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        env=env,
        start_new_session=True,
    )


def _write_event(event: dict[str, Any]) -> None:
    data = (json.dumps(event) + "\n").encode()
    while data:
        try:
            n = os.write(1, data)
        except BrokenPipeError:  # the launcher is gone; SIGTERM follows
            return
        data = data[n:]


def _log_to(path: str) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    os.dup2(fd, 2)
    os.close(fd)


def _warm_up(config_path: str) -> str | None:
    """Pay the agents' one-off costs here, once, instead of in every forked agent.

    Returns the run id of the config (None if it could not be read).
    """
    from deploy.build import agent_program, make_agent
    from deploy.config import config_from_json

    t0 = time.perf_counter()
    run_id = None
    try:
        cfg = config_from_json(Path(config_path).read_text())
        run_id = cfg.run_id
        compiled = agent_program(cfg) if cfg.agent.controller == "safe" else None
        make_agent(cfg, cfg.robots[0].id, compiled).warm_up()
    except Exception:
        # Not fatal here: every agent meets the same error and reports it in its log.
        print("zygote: warm-up failed (agents will start cold):", file=sys.stderr)
        traceback.print_exc()
        return run_id
    print(f"zygote: warmed up in {time.perf_counter() - t0:.3f} s", file=sys.stderr, flush=True)
    return run_id


def _child(command: dict[str, Any], zygote_pid: int, zygote_fds: list[int]) -> None:
    """Body of a forked child: its own session, log and signals; then its role."""
    code = 1
    try:
        gc.enable()
        signal.set_wakeup_fd(-1)
        for sig in (signal.SIGCHLD, signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, signal.SIG_DFL)
        os.setsid()  # own process group: the launcher signals the group
        for fd in zygote_fds:
            with contextlib.suppress(OSError):
                os.close(fd)
        devnull = os.open(os.devnull, os.O_RDONLY)
        os.dup2(devnull, 0)
        os.close(devnull)
        fd = os.open(command["log"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.dup2(fd, 1)
        os.dup2(fd, 2)
        os.close(fd)
        os.environ.update(command.get("env", {}))
        # The zygote is this process's parent: the child dies with it (deploy.roles).
        os.environ["LMST_SWARM_PARENT"] = str(zygote_pid)
        from deploy.roles import RoleSpec, run_role, setup_logging

        spec = RoleSpec.from_dict(command["spec"])
        setup_logging(spec.role)
        try:
            code = run_role(spec)
        except SystemExit as exc:  # as the interpreter would report it
            if exc.code is None or isinstance(exc.code, int):
                code = int(exc.code or 0)
            else:
                print(exc.code, file=sys.stderr)
                code = 1
    except BaseException:
        traceback.print_exc()
    finally:
        with contextlib.suppress(BaseException):
            sys.stdout.flush()
            sys.stderr.flush()
        os._exit(code)


class _Zygote:
    def __init__(self) -> None:
        self.pid = os.getpid()
        self.children: set[int] = set()
        self.accepting = True
        self.terminating = False  # SIGTERM received (and acted on)
        self._sigterm = False  # set by the handler, acted on by the loop
        self._kill_at: float | None = None  # then: when to SIGKILL what is left
        self._inbuf = b""
        self._sig_r, self._sig_w = os.pipe()
        os.set_blocking(self._sig_r, False)
        os.set_blocking(self._sig_w, False)
        self._selector = selectors.DefaultSelector()
        self.run_id: str | None = None

    def serve(self) -> None:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # the launcher handles Ctrl-C
        signal.signal(signal.SIGCHLD, lambda *_: None)  # wakes the selector via the fd
        signal.signal(signal.SIGTERM, self._on_sigterm)
        signal.set_wakeup_fd(self._sig_w)
        with self._selector as sel:
            sel.register(0, selectors.EVENT_READ)
            sel.register(self._sig_r, selectors.EVENT_READ)
            while self.accepting or self.children:
                timeout = None
                if self._kill_at is not None:
                    timeout = self._kill_at - time.monotonic()
                    if timeout <= 0:
                        self._signal_children(signal.SIGKILL)
                        self._kill_at, timeout = None, None
                for key, _ in sel.select(timeout):
                    if key.fd == self._sig_r:
                        self._on_signals()
                    elif not self.accepting or not self._on_commands():
                        sel.unregister(0)
                        self.accepting = False

    def _on_sigterm(self, _signum: int, _frame: object) -> None:
        self._sigterm = True  # the wake-up fd makes the loop look at it

    def _on_signals(self) -> None:
        with contextlib.suppress(BlockingIOError):
            os.read(self._sig_r, 4096)
        if self._sigterm and not self.terminating:
            self.terminating = True
            self.accepting = False
            self._kill_at = time.monotonic() + KILL_AFTER_S
            self._signal_children(signal.SIGTERM)
        self._reap()

    def _signal_children(self, sig: int) -> None:
        for pid in self.children:
            try:
                os.killpg(pid, sig)
            except ProcessLookupError:  # not yet in its own group, or gone
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, sig)

    def _reap(self) -> None:
        while self.children:
            try:
                pid, status = os.waitpid(-1, os.WNOHANG)
            except ChildProcessError:
                self.children.clear()
                return
            if pid == 0:
                return
            self.children.discard(pid)
            _write_event({"event": "exit", "pid": pid, "status": os.waitstatus_to_exitcode(status)})

    def _on_commands(self) -> bool:
        """Run every complete command line on stdin; False at end of input."""
        try:
            data = os.read(0, 65536)
        except InterruptedError:
            return True
        if not data:
            return False
        self._inbuf += data
        *lines, self._inbuf = self._inbuf.split(b"\n")
        for line in lines:
            if self._sigterm:
                return False  # pending commands are dropped
            if line.strip():
                self._run(json.loads(line))
        return True

    def _run(self, command: dict[str, Any]) -> None:
        op = command.get("op")
        if op == "log":
            _log_to(command["path"])
        elif op == "warm":
            self._name_run(_warm_up(command["config"]))
        elif op == "fork":
            self._name_run(command["spec"]["run_id"])
            gc.freeze()  # children start with the zygote's objects out of the collector
            pid = os.fork()
            if pid == 0:
                _child(command, self.pid, [self._sig_r, self._sig_w, self._selector.fileno()])
            self.children.add(pid)
            _write_event({"event": "forked", "log": command["log"], "pid": pid})
        else:
            raise ValueError(f"zygote: unknown command {command!r}")

    def _name_run(self, run_id: str | None) -> None:
        if run_id is not None and self.run_id is None:
            from deploy.roles import set_title

            self.run_id = run_id
            set_title(f"swarm zygote {run_id}")


def main() -> int:
    from deploy.roles import set_title, watch_parent  # not at the top: see spawn()

    watch_parent()  # SIGTERM when the launcher dies; gone at once if it already has
    set_title("swarm zygote")
    gc.disable()  # no collections between the imports and the forks (copy-on-write)
    t0 = time.perf_counter()
    for name in PRELOAD:
        importlib.import_module(name)
    _write_event({"event": "ready", "preload_s": round(time.perf_counter() - t0, 3)})
    zygote = _Zygote()
    try:
        zygote.serve()
    except OSError as exc:
        if exc.errno != errno.EPIPE:
            raise
    return 0


if __name__ == "__main__":
    status = main()
    sys.stderr.flush()
    os._exit(status)  # not sys.exit: finalizing the preloaded modules costs ~0.1 s
