"""Helpers for the integration tests: run `swarm` as a real process, with timeouts."""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from world.metric_table import ALWAYS_KEYS, WALL_CLOCK_KEYS

REPO = Path(__file__).resolve().parents[1]


@dataclass
class CliResult:
    returncode: int
    stdout: str
    stderr: str


@dataclass
class RunResult:
    returncode: int
    stdout: str
    stderr: str
    out: Path

    @property
    def metrics(self) -> dict:
        return json.loads((self.out / "metrics.json").read_text())

    def trajectory(self) -> dict[str, np.ndarray]:
        with np.load(self.out / "trajectory.npz") as z:
            return {k: z[k] for k in z.files}


@contextlib.contextmanager
def cli_process(
    args: list[str], *, capture: bool = True, ignore_sigint: bool = False
) -> Iterator[subprocess.Popen[str]]:
    """`python -m deploy.cli ARGS` in its own process group, for a test that signals or
    kills it while it runs: stdout and stderr piped as text (``capture``) or discarded;
    ``ignore_sigint``: started with SIGINT ignored, as a script's `cmd &` starts it.
    Whatever the test does, the whole group is killed on the way out if the process still
    runs (no orphans)."""
    where = subprocess.PIPE if capture else subprocess.DEVNULL

    def ignored() -> None:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # kept across exec

    proc = subprocess.Popen(
        [sys.executable, "-m", "deploy.cli", *args],
        cwd=REPO,
        stdout=where,
        stderr=where,
        text=True,
        start_new_session=True,
        preexec_fn=ignored if ignore_sigint else None,
    )
    try:
        yield proc
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate(timeout=30)


def run_cli(args: list[str], timeout: float = 240.0, env: dict | None = None) -> CliResult:
    """Run `python -m deploy.cli ARGS` in its own process group; (exit, stdout, stderr).

    On timeout the whole group is killed (no orphans) and the test fails with the
    output so far.
    """
    proc = subprocess.Popen(
        [sys.executable, "-m", "deploy.cli", *args],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, **(env or {})},
        start_new_session=True,
    )
    try:
        stdout, stderr = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        stdout, stderr = proc.communicate(timeout=30)
        raise AssertionError(
            f"swarm {' '.join(args)} timed out after {timeout} s\nstdout:\n{stdout}\n"
            f"stderr:\n{stderr}"
        ) from None
    return CliResult(proc.returncode, stdout, stderr)


def swarm(args: list[str], out: Path, timeout: float = 240.0, env: dict | None = None) -> RunResult:
    """:func:`run_cli` of `ARGS --out OUT`, with the run directory's outputs."""
    res = run_cli([*args, "--out", str(out)], timeout, env)
    return RunResult(res.returncode, res.stdout, res.stderr, out)


def write_scenario(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def scenario_text(name: str, robots: int, side: float) -> str:
    """A scenario of ``robots`` slow starters in a ``side`` m square, as a template of
    ``seed`` and ``duration`` (``{name}`` for a template of the name too)."""
    return f"""
name = "{name}"
[world]
robots = {robots}
area = [{side}, {side}]
seed = {{seed}}
duration = {{duration}}
beacon_period = 0.5
control_period = 0.1
v_init = [0.2, 0.6]
"""


SMALL = scenario_text("small", 5, 5.0)
#: 6 robots in 6 m x 6 m, slow starts: the fault, security and access tests' swarm
SIX = scenario_text("{name}", 6, 6.0)


def six_robots(path: Path, seed: int, duration: float) -> Path:
    """The :data:`SIX` scenario written to ``path`` (named after the file)."""
    return write_scenario(path, SIX.format(name=path.stem, seed=seed, duration=duration))


#: metrics.json keys of every run that a seed fixes: all but those timed on the wall
#: clock (world/metric_table.py declares both).
DETERMINISTIC_KEYS = tuple(k for k in ALWAYS_KEYS if k not in WALL_CLOCK_KEYS)


def processes_mentioning(text: str) -> list[tuple[int, str]]:
    """Live processes whose command line contains `text` (to catch orphans)."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            state = (entry / "stat").read_text().split()[2]
        except OSError:
            continue
        if text in cmdline and state != "Z":
            found.append((int(entry.name), cmdline))
    return found


def processes_with_env(name: str, value: str) -> list[tuple[int, str]]:
    """Live processes whose /proc environment shows NAME=VALUE: every descendant of a
    run inherits it, but a process that titles itself (setproctitle) overwrites what
    /proc shows of it — see :func:`run_processes`."""
    needle = f"{name}={value}".encode()
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            env = (entry / "environ").read_bytes().split(b"\0")
            state = (entry / "stat").read_text().split()[2]
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if needle in env and state != "Z":
            found.append((int(entry.name), cmdline))
    return found


def run_processes(tag: str, run_id: str) -> list[tuple[int, str]]:
    """Every live process of a run: tagged LMST_SWARM_TEST_TAG=tag in its environment
    (until it titles itself), or titled `swarm <role> <run-id> ...` (after)."""
    found = dict(processes_with_env("LMST_SWARM_TEST_TAG", tag))
    found.update(
        (pid, cmdline)
        for pid, cmdline in processes_mentioning(f" {run_id}")
        if cmdline.startswith("swarm ")
    )
    return sorted(found.items())


def run_id_for(tag: str) -> str:
    """A run id unique to a test (its tmp_path), valid as [A-Za-z0-9_-]{1,64}."""
    return "itest-" + hashlib.sha1(tag.encode()).hexdigest()[:12]


def start_run_until_progress(
    scenario: Path,
    out: Path,
    tag: str,
    args: tuple[str, ...] = (),
    env: dict[str, str] | None = None,
) -> subprocess.Popen[str]:
    """Start `swarm run --run-id run_id_for(tag) ARGS` (every descendant tagged
    LMST_SWARM_TEST_TAG=tag) and return once it reports progress, i.e. the swarm is
    under way. The caller ends it."""
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "deploy.cli",
            "run",
            "--scenario",
            str(scenario),
            "--out",
            str(out),
            "--no-figures",
            "--run-id",
            run_id_for(tag),
            *args,
        ],
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, **(env or {}), "LMST_SWARM_TEST_TAG": tag},
    )
    assert proc.stderr is not None
    for line in proc.stderr:
        if line.startswith("progress:"):
            return proc
    proc.kill()
    raise AssertionError(f"the run never reported progress (exit {proc.wait(timeout=30)})")


def wait_for(check: Callable[[], object], timeout: float, what: str) -> object:
    """Poll ``check`` (a cheap read of /proc or a file) until truthy, with a deadline;
    AssertionError naming ``what`` when it passes. Returns the truthy value."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = check()
        if value:
            return value
        time.sleep(0.02)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")
