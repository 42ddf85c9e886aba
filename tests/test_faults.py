"""Faults are part of the experiment (SPEC §10): real processes, real signals, a real router.

Every test here starts `swarm run` (and, for router restarts, an external `swarm router`)
as real processes on 127.0.0.1, finds its victims by their process titles
(`swarm agent <run-id> <id>`), and waits on output and files, never on fixed sleeps.
A fault's own duration (a router kept down for a while) is part of the scenario; it is
measured against what the world logged, not slept through blindly.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager, suppress
from pathlib import Path

import numpy as np
import pytest

from deploy.rundir import EXIT_DEGRADED
from protocol.transport import free_loopback_port
from tests.integration_util import (
    REPO,
    processes_mentioning,
    run_cli,
    six_robots,
    wait_for,
    write_scenario,
)

pytestmark = pytest.mark.integration


class Run:
    """A `swarm run` in its own process group, its stderr read line by line."""

    def __init__(self, args: list[str], out: Path, env: dict[str, str] | None = None) -> None:
        self.out = out
        self.lines: list[str] = []
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "deploy.cli", "run", *args, "--out", str(out), "--no-figures"],
            cwd=REPO,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env={**os.environ, **(env or {})},
            start_new_session=True,
        )

    def wait_line(self, pred: Callable[[str], bool], timeout: float = 120.0) -> str:
        """Read stderr until a line satisfies ``pred`` (AssertionError on EOF/timeout)."""
        assert self.proc.stderr is not None
        deadline = time.monotonic() + timeout
        for line in self.proc.stderr:
            self.lines.append(line)
            if pred(line):
                return line
            if time.monotonic() > deadline:
                break
        self.kill()
        raise AssertionError("expected output never came:\n" + "".join(self.lines[-30:]))

    def wait_progress(self, fraction: float, timeout: float = 120.0) -> None:
        """Until the run reports at least ``fraction`` of its ticks done."""

        def reached(line: str) -> bool:
            if not line.startswith("progress:"):
                return False
            return float(line.split()[1].rstrip("%")) >= 100 * fraction

        self.wait_line(reached, timeout)

    def finish(self, timeout: float = 180.0) -> tuple[int, str, str]:
        try:
            stdout, stderr = self.proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.kill()
            raise AssertionError("the run did not end:\n" + "".join(self.lines[-30:])) from None
        return self.proc.returncode, stdout, "".join(self.lines) + stderr

    def kill(self) -> None:
        with suppress(ProcessLookupError):
            os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc.communicate(timeout=30)

    @property
    def metrics(self) -> dict:
        return json.loads((self.out / "metrics.json").read_text())

    def events(self) -> list[dict]:
        lines = (self.out / "events.jsonl").read_text().splitlines()
        return [json.loads(line) for line in lines if line.strip()]

    def trajectory(self) -> dict[str, np.ndarray]:
        with np.load(self.out / "trajectory.npz") as z:
            return {k: z[k] for k in z.files}


def pid_of(title: str) -> int:
    """The one live process whose title (command line) is exactly ``title``."""

    def find() -> list[int]:
        return [pid for pid, cmd in processes_mentioning(title) if cmd.strip() == title]

    pids = wait_for(find, 30.0, f"a process titled {title!r}")
    assert isinstance(pids, list) and len(pids) == 1, pids
    return pids[0]


def logged(path: Path, text: str) -> bool:
    try:
        return text in path.read_text(errors="replace")
    except OSError:
        return False


@contextmanager
def stopped(pid: int) -> Iterator[None]:
    """Process ``pid`` SIGSTOPped (hung, not dead) while the block runs, then let go
    (SIGCONT), if it is still there."""
    os.kill(pid, signal.SIGSTOP)
    try:
        yield
    finally:
        with suppress(ProcessLookupError):
            os.kill(pid, signal.SIGCONT)


@contextmanager
def external_router(port: int) -> Iterator[Callable[[], subprocess.Popen[str]]]:
    """`swarm router` on 127.0.0.1:port; yields a function that (re)starts it."""
    procs: list[subprocess.Popen[str]] = []

    def start() -> subprocess.Popen[str]:
        proc = subprocess.Popen(
            [sys.executable, "-m", "deploy.cli", "router", "--listen", f"tcp/127.0.0.1:{port}"],
            cwd=REPO,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            start_new_session=True,
        )
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert "router listening" in line, line
        procs.append(proc)
        return proc

    try:
        yield start
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
            proc.communicate(timeout=30)


def scenario(tmp_path: Path, duration: float, seed: int = 3) -> Path:
    return six_robots(tmp_path / "six.toml", seed, duration)


# --- agents that die -----------------------------------------------------------------


def _kill_agent_midway(tmp_path: Path, clock: str, policy: str, duration: float) -> Run:
    run_id = f"faults-{clock}-{policy}"
    run = Run(
        [
            "--scenario",
            str(scenario(tmp_path, duration)),
            "--clock",
            clock,
            "--run-id",
            run_id,
            "--on-agent-failure",
            policy,
        ],
        tmp_path / "run",
    )
    run.wait_progress(0.3)
    os.kill(pid_of(f"swarm agent {run_id} 3"), signal.SIGKILL)
    return run


@pytest.mark.parametrize("clock", ["realtime", "sim"])
def test_killed_agent_under_continue_fails_only_its_robot(tmp_path: Path, clock: str) -> None:
    run = _kill_agent_midway(tmp_path, clock, "continue", 20.0 if clock == "realtime" else 200.0)
    code, stdout, stderr = run.finish()
    assert code == EXIT_DEGRADED, stderr[-3000:]
    m = run.metrics
    assert m["complete"] is True
    assert m["agents_failed"] == 1, m["agent_failures"]
    (failure,) = m["agent_failures"]
    assert failure["robot"] == 3
    assert "SIGKILL" in failure["reason"] or "liveliness" in failure["reason"], failure
    assert m["collisions"] == 0
    assert m["degraded"] is True
    assert "DEGRADED" in stdout
    # From the failure on, robot 3 is dead (the kill model) and coasts: u = 0.
    traj = run.trajectory()
    k = int(np.searchsorted(traj["t"], failure["t"]))
    assert traj["alive"][k:, 3].sum() == 0
    assert traj["alive"][:k, 3].all()
    np.testing.assert_array_equal(traj["u"][k:, 3], 0.0)
    assert traj["alive"][:, [0, 1, 2, 4, 5]].all()
    kinds = [e["kind"] for e in run.events()]
    assert "agent_failed" in kinds and "agent_exit" in kinds
    exit_event = next(e for e in run.events() if e["kind"] == "agent_exit")
    assert exit_event["status"] == -signal.SIGKILL and exit_event["robot"] == 3


@pytest.mark.parametrize("clock", ["realtime", "sim"])
def test_killed_agent_under_restart_rejoins(tmp_path: Path, clock: str) -> None:
    run = _kill_agent_midway(tmp_path, clock, "restart", 20.0 if clock == "realtime" else 200.0)
    code, _, stderr = run.finish()
    assert code == EXIT_DEGRADED, stderr[-3000:]
    m = run.metrics
    assert m["agents_failed"] == 1 and m["agent_restarts"] >= 1, m
    assert m["collisions"] == 0
    events = run.events()
    back = next(e for e in events if e["kind"] == "agent_restarted")
    assert back["robot"] == 3
    traj = run.trajectory()
    after = traj["t"] > back["t"] + 2.0  # a couple of beacon periods after the rejoin
    assert traj["alive"][after, 3].all()
    # Robot 3 beacons again: the others list it as a logical neighbour, which they can
    # only know from its beacons (and it lists them, from theirs).
    edges = traj["logical_edges"]
    sample_t = traj["t"][edges[:, 0]]
    late = edges[sample_t > back["t"] + 2.0]
    assert (late[:, 2] == 3).any(), "no robot heard robot 3 after its restart"
    assert (late[:, 1] == 3).any(), "robot 3 heard nobody after its restart"


def test_killed_agent_under_fail_fails_the_run(tmp_path: Path) -> None:
    run = _kill_agent_midway(tmp_path, "sim", "fail", 200.0)
    code, _, stderr = run.finish()
    assert code == 1
    assert "agent" in stderr and "3" in stderr
    assert processes_mentioning("swarm agent faults-sim-fail") == []


def test_under_fail_the_agents_failure_is_recorded_and_names_the_agent(tmp_path: Path) -> None:
    """The launcher lets the world record the death it was told of, and end the run
    for it, before it terminates the world: the failure is in events.jsonl and
    metrics.json, and the world's `end` reason names the agent (it was "SystemExit:
    143", or "CancelledError" with no agent_failed line at all, when the world was
    SIGTERMed first)."""
    run_id = "faults-fail-recorded"
    sc = write_scenario(tmp_path / "ten.toml", TEN.format(duration=200.0))
    run = Run(
        ["--scenario", str(sc), "--run-id", run_id, "--on-agent-failure", "fail"],
        tmp_path / "run",
    )
    run.wait_progress(0.3)
    os.kill(pid_of(f"swarm agent {run_id} 7"), signal.SIGKILL)
    code, _, stderr = run.finish()
    assert code == 1, stderr[-3000:]
    assert "agent-7" in stderr or "robot 7" in stderr, stderr[-3000:]
    events = run.events()
    assert any(e["kind"] == "agent_exit" and e["robot"] == 7 for e in events), events[-5:]
    assert any(e["kind"] == "agent_failed" and e["robot"] == 7 for e in events), events[-5:]
    (end,) = [e for e in events if e["kind"] == "end"]
    assert end["reason"].startswith("RunAborted: the agent of robot 7 failed"), end
    m = run.metrics
    assert m["complete"] is False
    assert m["agents_failed"] == 1 and m["agent_failures"][0]["robot"] == 7, m["agent_failures"]
    assert processes_mentioning(f"swarm agent {run_id}") == []
    assert processes_mentioning(f"swarm world {run_id}") == []


def test_under_fail_a_death_the_world_never_heard_of_is_still_recorded(tmp_path: Path) -> None:
    """A world that cannot record the death (stopped, then killed at the teardown):
    the launcher writes the agent's `agent_exit` and `agent_failed` lines itself, so
    the salvaged metrics still hold the failure."""
    run_id = "faults-fail-unheard"
    run = Run(
        [
            *("--scenario", str(scenario(tmp_path, 200.0)), "--run-id", run_id),
            *("--on-agent-failure", "fail"),
        ],
        tmp_path / "run",
    )
    run.wait_progress(0.3)
    with stopped(pid_of(f"swarm world {run_id}")):
        os.kill(pid_of(f"swarm agent {run_id} 3"), signal.SIGKILL)
        code, _, stderr = run.finish(timeout=120.0)
    assert code == 1, stderr[-3000:]
    assert "agent-3" in stderr, stderr[-3000:]
    m = run.metrics
    assert m["complete"] is False
    assert m["agents_failed"] == 1, m
    (failure,) = m["agent_failures"]
    assert failure["robot"] == 3 and failure["status"] == -signal.SIGKILL, failure
    assert "recorded by the launcher" in failure["reason"], failure
    assert processes_mentioning(f"swarm world {run_id}") == []
    assert processes_mentioning(f"swarm agent {run_id}") == []


@pytest.mark.parametrize("policy", ["continue", "restart"])
def test_an_agent_that_dies_before_the_start_does_not_hold_the_run(
    tmp_path: Path, policy: str
) -> None:
    """An agent process that dies before it is ready (LMST_SWARM_FAULT=agent:3:start):
    its robot fails at tick 0 and the run starts without it (``continue``), or with its
    fresh agent (``restart``) — instead of waiting out the ready timeout."""
    run = Run(
        [
            *("--scenario", str(scenario(tmp_path, 5.0))),
            *("--run-id", f"faults-early-{policy}", "--on-agent-failure", policy),
        ],
        tmp_path / "run",
        env={"LMST_SWARM_FAULT": "agent:3:start"},
    )
    code, stdout, stderr = run.finish(timeout=90.0)
    assert code == EXIT_DEGRADED, stderr[-3000:]
    m = run.metrics
    assert m["complete"] is True and m["degraded"] is True
    assert "DEGRADED" in stdout
    (failure,) = m["agent_failures"]
    assert failure["robot"] == 3 and failure["tick"] == 0, failure
    assert "before the run started" in failure["reason"] and failure["status"] == 3
    traj = run.trajectory()
    others = traj["alive"][:, [0, 1, 2, 4, 5]]
    assert others.all()
    if policy == "continue":
        assert m["agent_restarts"] == 0
        assert not traj["alive"][:, 3].any()
        np.testing.assert_array_equal(traj["u"][:, 3], 0.0)
    else:  # the fresh agent was there from the first tick
        assert m["agent_restarts"] == 1
        assert traj["alive"][:, 3].all()
        assert np.abs(traj["u"][:, 3]).max() > 0.0


def _hung_until_failed(run: Run, run_id: str, robot: int, timeout: float) -> tuple[int, str, str]:
    """Once a fifth of ``run`` is done, SIGSTOP the agent of ``robot`` until the world
    fails the robot (within ``timeout`` s); the run's (status, stdout, stderr)."""
    run.wait_progress(0.2)
    with stopped(pid_of(f"swarm agent {run_id} {robot}")):
        run.wait_line(lambda line: f"the world failed robot(s) {robot}" in line, timeout)
        return run.finish()


@pytest.mark.parametrize("policy", ["continue", "restart"])
def test_a_hung_agent_is_ended_and_its_policy_applies(tmp_path: Path, policy: str) -> None:
    """SIGSTOP, not SIGKILL: the process lives on but answers nothing. The world fails
    its robot after 3 missed deadlines and tells the launcher, which ends the process;
    under ``restart`` a fresh agent takes the robot back, under ``continue`` the hung
    process is gone and cannot come back as its agent."""
    run_id = f"faults-hung-{policy}"
    run = Run(
        [
            *("--scenario", str(scenario(tmp_path, 60.0)), "--run-id", run_id),
            *("--on-agent-failure", policy, "--deadline", "0.5"),
        ],
        tmp_path / "run",
    )
    code, stdout, stderr = _hung_until_failed(run, run_id, 2, 60.0)
    assert code == EXIT_DEGRADED, stderr[-3000:]
    m = run.metrics
    assert m["degraded"] is True and "DEGRADED" in stdout
    (failure,) = m["agent_failures"]
    assert failure["robot"] == 2 and "missed 3 consecutive deadlines" in failure["reason"]
    assert failure["status"] == -signal.SIGKILL, failure  # the supervisor ended it
    traj = run.trajectory()
    if policy == "restart":
        assert m["agent_restarts"] == 1
        assert traj["alive"][-1, 2]  # the fresh agent has the robot
    else:
        assert m["agent_restarts"] == 0
        assert not traj["alive"][-1, 2]
        assert processes_mentioning(f"swarm agent {run_id} 2") == []


# --- the router goes away and comes back ------------------------------------------------


@pytest.mark.parametrize("clock", ["realtime", "sim"])
def test_router_restart_is_survived_and_shown(tmp_path: Path, clock: str) -> None:
    port = free_loopback_port()
    run_id = f"outage-{clock}"
    with external_router(port) as start_router:
        router = start_router()
        run = Run(
            [
                "--scenario",
                str(scenario(tmp_path, 25.0 if clock == "realtime" else 400.0)),
                "--clock",
                clock,
                "--run-id",
                run_id,
                "--connect",
                f"tcp/127.0.0.1:{port}",
            ],
            tmp_path / "run",
        )
        run.wait_progress(0.3)
        router.kill()  # SIGKILL: the router vanishes without a goodbye
        router.communicate(timeout=30)
        world_log = run.out / "logs" / "world.log"
        wait_for(lambda: logged(world_log, "transport outage"), 30.0, "the world to see the outage")
        down_since = time.monotonic()
        # Keep it down for a while (the fault's own length), then bring it back.
        wait_for(lambda: time.monotonic() - down_since > 2.0, 10.0, "2 s of outage")
        start_router()
        code, stdout, stderr = run.finish()
    assert code == EXIT_DEGRADED, stderr[-3000:]
    m = run.metrics
    assert m["complete"] is True
    assert m["transport_outages"] >= 1
    assert m["transport_outage_s"] >= 1.5
    assert m["degraded"] is True and "DEGRADED" in stdout
    assert m["agents_failed"] == 0, m["agent_failures"]
    events = run.events()
    restored = next(e for e in events if e["kind"] == "transport_restored")
    traj = run.trajectory()
    # Beacons resume after the restart: deliveries in the ticks after it.
    after = traj["t"] > restored["t"] + 1.0
    assert traj["beacons_delivered"][after].sum() > 0
    if clock == "sim":
        # The lockstep held: nothing was lost, no deadline was missed.
        assert m["deadline_misses"] == 0 and m["beacons_lost_in_transport"] == 0
    else:
        assert m["beacons_lost_in_transport"] > 0


@pytest.mark.parametrize("clock", ["realtime", "sim"])
def test_an_agent_that_dies_while_the_router_is_down_fails_its_robot(
    tmp_path: Path, clock: str
) -> None:
    """The supervisor's word of an agent's death, given while the router is down, is
    held until the world is back: the robot fails (continue), the run completes. Under
    the sim clock the held lockstep goes on once the robot has failed: it waited out
    outage_timeout_s (600 s here) for a robot that was no longer away."""
    port = free_loopback_port()
    run_id = f"outage-death-{clock}"
    sc = scenario(tmp_path, 25.0 if clock == "realtime" else 300.0)
    sc.write_text(sc.read_text() + "\n[faults]\noutage_timeout_s = 600.0\n")
    with external_router(port) as start_router:
        router = start_router()
        run = Run(
            [
                *("--scenario", str(sc)),
                *("--clock", clock, "--run-id", run_id, "--connect", f"tcp/127.0.0.1:{port}"),
            ],
            tmp_path / "run",
        )
        run.wait_progress(0.3)
        victim = pid_of(f"swarm agent {run_id} 2")
        router.kill()
        router.communicate(timeout=30)
        world_log = run.out / "logs" / "world.log"
        wait_for(lambda: logged(world_log, "transport outage"), 30.0, "the world to see the outage")
        os.kill(victim, signal.SIGKILL)
        run.wait_line(lambda line: "agent-2 exited" in line, 30.0)
        start_router()
        code, stdout, stderr = run.finish()
    assert code == EXIT_DEGRADED, stderr[-3000:]
    m = run.metrics
    assert m["complete"] is True and m["transport_outages"] >= 1
    (failure,) = m["agent_failures"]
    assert failure["robot"] == 2 and "SIGKILL" in failure["reason"], failure
    assert m["degraded"] is True and "DEGRADED" in stdout
    traj = run.trajectory()
    assert not traj["alive"][-1, 2] and traj["alive"][-1, [0, 1, 3, 4, 5]].all()


def test_sim_run_through_an_outage_equals_inproc(tmp_path: Path) -> None:
    """The held lockstep re-sends the tick and agents answer it again: the outage
    changes nothing in the simulated world (same trajectory as the in-process run)."""
    port = free_loopback_port()
    sc = scenario(tmp_path, 300.0, seed=4)
    with external_router(port) as start_router:
        router = start_router()
        run = Run(
            [
                "--scenario",
                str(sc),
                "--run-id",
                "outage-equal",
                "--connect",
                f"tcp/127.0.0.1:{port}",
            ],
            tmp_path / "zenoh",
        )
        run.wait_progress(0.2)
        router.kill()
        router.communicate(timeout=30)
        world_log = run.out / "logs" / "world.log"
        wait_for(lambda: logged(world_log, "transport outage"), 30.0, "the world to see the outage")
        start_router()
        code, _, stderr = run.finish()
    assert code == EXIT_DEGRADED, stderr[-3000:]
    assert run.metrics["transport_outages"] >= 1
    ref = Run(["--scenario", str(sc), "--backend", "inproc"], tmp_path / "inproc")
    assert ref.finish()[0] == 0
    a, b = run.trajectory(), ref.trajectory()
    for key in ("pos", "vel", "u", "logical_edges"):
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)


# --- the world dies -------------------------------------------------------------------------


def test_killed_world_leaves_a_readable_partial_record(tmp_path: Path) -> None:
    from mcap.exceptions import McapError
    from mcap.records import Channel, Message
    from mcap.stream_reader import StreamReader

    run_id = "world-killed"
    run = Run(
        ["--scenario", str(scenario(tmp_path, 20.0)), "--clock", "realtime", "--run-id", run_id],
        tmp_path / "run",
    )
    run.wait_progress(0.4)  # t = 8 s of 20
    os.kill(pid_of(f"swarm world {run_id}"), signal.SIGKILL)
    code, _, stderr = run.finish()
    assert code != 0
    assert "world" in stderr
    m = run.metrics
    assert m["complete"] is False and "world" in m["incomplete_reason"], m.get("incomplete_reason")
    assert 6.0 <= m["duration_s"] <= 12.0, m["duration_s"]
    assert m["robots"] == 6 and m["collisions"] == 0
    traj = run.trajectory()
    assert traj["t"][-1] >= 6.0
    # The recording, read with the mcap package alone, up to its last flush.
    topics: dict[int, str] = {}
    last_tick_ns = 0
    with open(run.out / "recording.mcap", "rb") as fh:
        size = os.fstat(fh.fileno()).st_size
        try:
            for record in StreamReader(fh, skip_magic=False, record_size_limit=size).records:
                if isinstance(record, Channel):
                    topics[record.id] = record.topic
                elif isinstance(record, Message) and topics.get(record.channel_id) == "/swarm/tick":
                    last_tick_ns = max(last_tick_ns, record.log_time)
        except McapError:
            pass  # the chunk being written when the world died; what came before is intact
    assert last_tick_ns >= 6e9
    assert processes_mentioning(f"swarm agent {run_id}") == []
    # events.jsonl says it too (the world wrote no line of its own as it died).
    last = run.events()[-1]
    assert last["kind"] == "run_failed" and last["process"] == "world", last
    assert "status -9" in last["reason"] and 6.0 <= last["t"] <= 12.0, last


# --- the world hangs --------------------------------------------------------------------------


def test_a_hung_world_is_killed_and_fails_the_run_naming_it(tmp_path: Path) -> None:
    """SIGSTOP, not SIGKILL: the world's process lives on but does nothing. Its
    liveliness token goes with its zenoh lease (~10 s); the launcher, whose own link is
    up, kills it and ends the run as for a dead world (it used to wait forever, the
    agents gone, each logged as a failure the run went on without)."""
    run_id = "world-hung"
    run = Run(["--scenario", str(scenario(tmp_path, 200.0)), "--run-id", run_id], tmp_path / "run")
    run.wait_progress(0.3)
    with stopped(pid_of(f"swarm world {run_id}")):
        code, _, stderr = run.finish(timeout=90.0)
    assert code == 1, stderr[-3000:]
    assert "FAILED: world hung: it stopped responding" in stderr, stderr[-3000:]
    assert "the run goes on" not in stderr, stderr[-3000:]
    m = run.metrics
    assert m["complete"] is False and "stopped responding" in m["incomplete_reason"], m
    assert m["ticks"] > 0 and m["duration_s"] > 0.0  # what was recorded, salvaged
    assert m["agents_failed"] == 0, m["agent_failures"]
    assert processes_mentioning(f"swarm world {run_id}") == []
    assert processes_mentioning(f"swarm agent {run_id}") == []


def test_a_world_paused_for_less_than_its_lease_is_not_taken_for_hung(tmp_path: Path) -> None:
    """A world that does nothing for seconds (stopped for 4 s here, as a long tick on a
    loaded machine would be busy) keeps its token, and the run completes."""
    run_id = "world-paused"
    run = Run(["--scenario", str(scenario(tmp_path, 200.0)), "--run-id", run_id], tmp_path / "run")
    run.wait_progress(0.3)
    with stopped(pid_of(f"swarm world {run_id}")):
        stopped_at = time.monotonic()  # the fault's own length, on the wall clock
        wait_for(lambda: time.monotonic() - stopped_at > 4.0, 10.0, "4 s of a stopped world")
    code, _, stderr = run.finish()
    assert code == 0, stderr[-3000:]
    assert "hung" not in stderr
    assert run.metrics["complete"] is True


def _realtime_world_stopped(
    tmp_path: Path, run_id: str, duration: float, *, at: float, for_s: float
) -> Run:
    """A realtime run of TEN whose world is SIGSTOPped for ``for_s`` s once ``at`` of the
    run is done; the run, finished with status 0."""
    sc = write_scenario(tmp_path / "ten.toml", TEN.format(duration=duration))
    run = Run(["--scenario", str(sc), "--run-id", run_id, "--clock", "realtime"], tmp_path / "run")
    run.wait_progress(at)
    with stopped(pid_of(f"swarm world {run_id}")):
        stopped_at = time.monotonic()
        wait_for(lambda: time.monotonic() - stopped_at > for_s, for_s + 10.0, "a stopped world")
    code, _, stderr = run.finish()
    assert code == 0, stderr[-3000:]
    return run


def test_a_stalled_realtime_world_says_it_is_behind_and_when_it_has_caught_up(
    tmp_path: Path,
) -> None:
    """Under the wall clock a world stopped for 1.5 s runs the ticks it missed back to
    back on the agents' held commands. It says so (world_behind, then world_caught_up
    with the ticks it ran, in events.jsonl and world.log): that used to show only in
    deadline misses and the overrun fraction."""
    run = _realtime_world_stopped(tmp_path, "world-behind", 8.0, at=0.3, for_s=1.5)
    notes = [e for e in run.events() if e["kind"] in ("world_behind", "world_caught_up")]
    # A loaded host may add a short stall of its own: the stopped one is >= 1 s behind.
    stall = next(n for n, e in enumerate(notes) if e.get("behind_s", 0.0) >= 1.0)
    caught = notes[stall + 1]  # each notice is followed by its catch-up
    assert caught["kind"] == "world_caught_up", notes
    assert caught["tick"] - notes[stall]["tick"] == caught["ticks"] >= 10, notes  # 1.5 s of 0.1 s
    world_log = (tmp_path / "run" / "logs" / "world.log").read_text()
    assert "behind the wall clock" in world_log and "has caught up" in world_log
    assert run.metrics["complete"] is True


def test_a_realtime_world_that_ends_behind_the_wall_clock_says_so(tmp_path: Path) -> None:
    """Stopped for 5 s with at most 3 s of the run left, the world cannot catch up before
    the end: world_behind_at_end (behind_s) and a warning. A run that never caught up (a
    host too slow for its ΔT_c) ended with a single world_behind and nothing after."""
    run = _realtime_world_stopped(tmp_path, "world-behind-at-end", 20.0, at=0.85, for_s=5.0)
    (end,) = [e for e in run.events() if e["kind"] == "world_behind_at_end"]
    assert end["behind_s"] >= 1.0 and end["tick"] == 200, end
    world_log = (tmp_path / "run" / "logs" / "world.log").read_text()
    assert "the run ended" in world_log and "behind the wall clock" in world_log


@pytest.mark.parametrize("sig", ["SIGHUP", "SIGINT", "SIGTERM"])
def test_a_standalone_world_stopped_by_a_signal_leaves_metrics_saying_so(
    tmp_path: Path, sig: str
) -> None:
    """`swarm world` alone (the multi-host case), stopped while it waits for its agents:
    status 128 + the signal and a metrics.json that names it. SIGHUP (a closed terminal)
    killed it at once, SIGINT ended it as "CancelledError", SIGTERM left no metrics.json
    either."""
    from protocol.transport import EmbeddedRouter

    out = tmp_path / "world"
    with EmbeddedRouter() as router:
        proc = subprocess.Popen(
            [
                *(sys.executable, "-m", "deploy.cli", "world", "--connect", router.endpoint),
                *("--insecure", "--robots", "2", "--duration", "1", "--run-id", "lone-world"),
                *("--out", str(out), "--ready-timeout", "120"),
            ],
            cwd=REPO,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            assert proc.stderr is not None
            for line in proc.stderr:  # its first line: the world has started
                if "authentication is OFF" in line:
                    break
            proc.send_signal(getattr(signal, sig))
            _, rest = proc.communicate(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate(timeout=30)
    assert proc.returncode == 128 + getattr(signal, sig), rest[-3000:]
    assert "Traceback" not in rest, rest[-3000:]
    m = json.loads((out / "metrics.json").read_text())
    assert m["complete"] is False and m["incomplete_reason"] == f"terminated by {sig}", m


# --- live injection ----------------------------------------------------------------------------

TEN = """
name = "ten"
[world]
robots = 10
area = [6.0, 6.0]
seed = 5
duration = {duration}
beacon_period = 0.5
control_period = 0.1
comm_range = 20.0
sense_range = 20.0
v_init = [0.1, 0.3]
"""


def _key(tmp_path: Path) -> tuple[Path, bytes]:
    from protocol.auth import new_swarm_key, write_key_file

    key = new_swarm_key()
    return write_key_file(tmp_path / "swarm.key", key.hex()), key


def test_injected_loss_is_observed(tmp_path: Path) -> None:
    """`swarm inject … loss 0.6` at t ≈ 10 s of a realtime run: no loss before, 0.6 after.
    The command finds the router in the run directory."""
    key_file, _ = _key(tmp_path)
    run_id = "inject-loss"
    sc = write_scenario(tmp_path / "ten.toml", TEN.format(duration=30.0))
    run = Run(
        [
            "--scenario",
            str(sc),
            "--clock",
            "realtime",
            "--run-id",
            run_id,
            "--swarm-key",
            str(key_file),
        ],
        tmp_path / "run",
    )
    run.wait_progress(0.3)  # ~9 s
    # The embedded router's random port, found where `swarm inject` looks for it.
    assert (run.out / "connect.txt").read_text() == _router_of(run)["endpoint"] + "\n"
    cli = subprocess.run(
        [
            sys.executable,
            "-m",
            "deploy.cli",
            "inject",
            "--run-id",
            run_id,
            "--run-dir",
            str(run.out),
            "--swarm-key",
            str(key_file),
            "loss",
            "0.6",
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert cli.returncode == 0, cli.stderr
    assert cli.stdout.startswith("applied at tick"), cli.stdout
    k_effect = int(cli.stdout.split()[3])
    code, _, stderr = run.finish()
    assert code == 0, stderr[-3000:]
    traj = run.trajectory()
    ticks = traj["k"]
    before, after = ticks < k_effect, ticks >= k_effect
    assert traj["beacons_in_range"][before].sum() > 500
    assert traj["beacons_lost"][before].sum() == 0
    rate = traj["beacons_lost"][after].sum() / traj["beacons_in_range"][after].sum()
    assert abs(rate - 0.6) < 0.05, rate
    (event,) = [e for e in run.events() if e["kind"] == "inject"]
    assert event["tick"] == k_effect and event["event"]["type"] == "channel"


def _router_of(run: Run) -> dict[str, str]:
    """The embedded router's endpoint, from the launcher's log line."""
    line = next((x for x in run.lines if "embedded router on" in x), None)
    assert line is not None, "".join(run.lines[-20:])
    return {"endpoint": line.rsplit(" ", 1)[1].strip()}


def test_every_kind_of_injection_acts_and_a_bad_one_changes_nothing(tmp_path: Path) -> None:
    from deploy.inject import InjectRejected, inject
    from protocol.auth import Keyring

    key_file, key = _key(tmp_path)
    ring = Keyring("inject-all", key)
    sc = write_scenario(tmp_path / "ten.toml", TEN.format(duration=24.0))
    run = Run(
        [
            "--scenario",
            str(sc),
            "--clock",
            "realtime",
            "--run-id",
            "inject-all",
            "--swarm-key",
            str(key_file),
        ],
        tmp_path / "run",
    )
    run.wait_progress(0.1)
    ep = [_router_of(run)["endpoint"]]

    def send(doc: dict) -> int:
        return inject("inject-all", doc, ep, 10.0, ring).k

    def after_window(seconds: float) -> None:
        start = time.monotonic()  # the fault's own length, on the wall clock (realtime)
        wait_for(lambda: time.monotonic() - start > seconds, seconds + 5, "the window to pass")

    with pytest.raises(InjectRejected, match="robot"):
        inject("inject-all", {"type": "kill", "robot": 99}, ep, 10.0, ring)
    with pytest.raises(InjectRejected, match="restart"):
        inject("inject-all", {"type": "restart", "robot": 4}, ep, 10.0, ring)  # alive
    k_kill = send({"type": "kill", "robot": 3})
    after_window(1.0)
    k_restart = send({"type": "restart", "robot": 3})
    k_black = send({"type": "blackout", "robots": list(range(10)), "for": 1.0})
    after_window(1.6)
    k_part = send({"type": "partition", "groups": [[0, 1, 2, 3, 4], [5, 6, 7, 8, 9]], "for": 1.0})
    after_window(1.6)
    chan = tmp_path / "deaf.toml"
    chan.write_text('[channel]\nloss = "bernoulli"\np = 1.0\n')
    inject_cli = ["inject", "--run-id", "inject-all", "--connect", ep[0]]
    inject_cli += ["--swarm-key", str(key_file)]
    cli = run_cli([*inject_cli, "channel", "--file", str(chan)], timeout=60)
    assert cli.returncode == 0, cli.stderr
    k_chan = int(cli.stdout.split()[3])
    bad = run_cli([*inject_cli, "kill", "42"], timeout=60)
    assert bad.returncode == 1 and "rejected" in bad.stderr, bad.stderr
    code, _, stderr = run.finish()
    assert code == 0, stderr[-3000:]
    traj = run.trajectory()
    k, alive = traj["k"], traj["alive"]
    lost, rng, dlv = traj["beacons_lost"], traj["beacons_in_range"], traj["beacons_delivered"]
    # kill / restart
    assert alive[(k >= k_kill) & (k < k_restart), 3].sum() == 0
    assert alive[k < k_kill, 3].all() and alive[k >= k_restart, 3].all()
    # The killed robot's agent fell silent (told so, it waits for odometry) instead of
    # commanding for the whole window (>= 10 commands at 10 Hz); only what was in
    # flight when the kill took effect reaches the world.
    assert "agent 3: kill" in (run.out / "logs" / "agent-3.log").read_text()
    assert run.metrics["bad_messages_by_reason"].get("from_dead_robot", 0) <= 3
    # blackout of everyone: nothing delivered in its window, in range beacons lost
    window = (k >= k_black) & (k < k_black + 10)
    assert rng[window].sum() > 0 and dlv[window].sum() == 0
    # partition: about half the links cut, lost only in its window (no loss model)
    window = (k >= k_part) & (k < k_part + 10)
    assert 0 < lost[window].sum() < rng[window].sum()
    # (beacons towards the dead robot 3 are lost too: its radio is dead)
    dead = (k >= k_kill) & (k < k_restart)
    assert lost[dead].sum() > 0
    quiet = (k < k_chan) & ~window & ~((k >= k_black) & (k < k_black + 10)) & ~dead
    assert lost[quiet].sum() == 0
    # a deaf channel from the file on
    assert rng[k >= k_chan].sum() > 0 and dlv[k >= k_chan].sum() == 0
    kinds = [e["kind"] for e in run.events()]
    assert kinds.count("inject") == 5
    # The channel injection's line carries the complete channel the world applied.
    (line,) = [e for e in run.events() if e["kind"] == "inject" and "channel" in e]
    delay = json.loads((run.out / "config.json").read_text())["channel"]
    assert line["channel"] == {
        "loss": "bernoulli",
        "p": 1.0,
        "delay_s": delay.get("delay_s", 0.0),
        "jitter_s": delay.get("jitter_s", 0.0),
    }


def _outage_for_good(
    tmp_path: Path, clock: str, duration: float, extra: str = ""
) -> tuple[Run, float]:
    """A run on an external router that is SIGKILLed at 30 % and never comes back; the
    run and the time.monotonic() of the kill."""
    port = free_loopback_port()
    path = scenario(tmp_path, duration)
    path.write_text(path.read_text() + extra)
    with external_router(port) as start_router:
        router = start_router()
        run = Run(
            [
                *("--scenario", str(path), "--clock", clock),
                *("--run-id", f"outage-for-good-{clock}"),
                *("--connect", f"tcp/127.0.0.1:{port}"),
            ],
            tmp_path / "run",
        )
        run.wait_progress(0.3)
        router.kill()  # SIGKILL, and no restart
        router.communicate(timeout=30)
        killed_at = time.monotonic()
    return run, killed_at


def test_a_router_lost_for_good_under_realtime_still_completes_the_run(tmp_path: Path) -> None:
    """The world completes and writes its outputs; the agents, who cannot hear its
    shutdown, are ended by the launcher instead of waiting out their 30 s."""
    run, killed_at = _outage_for_good(tmp_path, "realtime", 12.0)
    code, stdout, stderr = run.finish()
    elapsed = time.monotonic() - killed_at
    assert code == EXIT_DEGRADED, stderr[-3000:]
    m = run.metrics
    assert m["complete"] is True and m["degraded"] is True
    assert m["transport_outages"] >= 1
    assert "DEGRADED" in stdout and "transport outages" in stdout
    assert "cannot hear the shutdown (the router is gone)" in stderr
    assert "children failed at shutdown" not in stderr and "FAILED at shutdown" not in stderr
    # No agent could report: what they published is unknown, not "nothing lost".
    assert m["agents_reported"] == 0 and m["commands_lost_in_transport"] is None, m
    assert elapsed < 20.0, f"the run ended {elapsed:.1f} s after the router's loss"
    assert processes_mentioning("swarm agent outage-for-good-realtime") == []


def test_a_router_lost_for_good_under_sim_fails_the_run_in_one_line(tmp_path: Path) -> None:
    run, _ = _outage_for_good(tmp_path, "sim", 400.0, "[faults]\noutage_timeout_s = 5\n")
    code, _stdout, stderr = run.finish()
    assert code == 1, stderr[-3000:]
    assert "Traceback" not in stderr and 'File "' not in stderr, stderr[-3000:]
    assert "FAILED: world: RunAborted: transport outage: the router not back after 5 s" in stderr
    m = run.metrics
    assert m["complete"] is False
    assert "transport outage: the router not back after 5 s" in m["incomplete_reason"]
    assert "Traceback" not in m["incomplete_reason"]
    assert 'File "' not in m["incomplete_reason"]


@pytest.mark.parametrize("policy", ["continue", "restart"])
def test_an_agent_that_dies_while_a_kill_event_stops_its_robot(tmp_path: Path, policy: str) -> None:
    """Robot 3 is stopped by a kill event at t = 1 s and restarted by the scenario at
    t = 100 s; its agent process is SIGKILLed in between. That is an agent failure
    (it was only an agent_exit), and the restart does not revive a robot that no
    process runs: under `continue` it stays dead (restart_refused); under `restart`
    the fresh agent waits for the event's restart, which revives the robot. It used to
    come back with no agent and miss every deadline of the run, never failed."""
    run_id = f"faults-killed-{policy}"
    events = '\n[[events]]\ntype = "kill"\nt = 1.0\nrobot = 3\n'
    events += '[[events]]\ntype = "restart"\nt = 100.0\nrobot = 3\n'
    sc = write_scenario(tmp_path / "ten.toml", TEN.format(duration=120.0) + events)
    args = ["--scenario", str(sc), "--run-id", run_id, "--on-agent-failure", policy]
    run = Run(args, tmp_path / "run")
    log = tmp_path / "run" / "events.jsonl"

    def killed() -> bool:
        return log.exists() and '"event": "Kill"' in log.read_text()

    wait_for(killed, 120.0, "the kill event")
    os.kill(pid_of(f"swarm agent {run_id} 3"), signal.SIGKILL)
    code, _, stderr = run.finish()
    assert code == EXIT_DEGRADED, stderr[-3000:]
    lines = run.events()
    (failed,) = [e for e in lines if e["kind"] == "agent_failed"]
    assert failed["robot"] == 3 and "while a kill event had stopped its robot" in failed["reason"]
    m = run.metrics
    assert m["agents_failed"] == 1, m["agent_failures"]
    traj = run.trajectory()
    late = traj["t"] > 100.5
    if policy == "continue":
        assert any(e["kind"] == "restart_refused" and e["robot"] == 3 for e in lines)
        assert not traj["alive"][late, 3].any()
        assert m["deadline_misses"] == 0  # no live robot without an agent
    else:
        assert m["agent_restarts"] == 1
        assert not any(e["kind"] == "restart_refused" for e in lines)
        back = traj["alive"][:, 3] & (traj["t"] > 1.5)
        assert traj["t"][back].min() > 99.9  # not revived by the fresh agent's arrival
        assert traj["alive"][late, 3].all()


def test_an_agent_hung_at_the_end_of_the_run_is_a_failure_not_silence(tmp_path: Path) -> None:
    """SIGSTOP an agent 1 s before the end of a realtime run (its deadline is 10 s, so
    the run does not fail it): it cannot exit after the shutdown and is killed 15 s
    later. The data is complete, but the robot's agent failed: agent_failed in
    events.jsonl, agents_failed and degraded in metrics.json (it was exit 0, complete,
    not degraded, and nothing in events.jsonl)."""
    run_id = "faults-hung-at-end"
    sc = write_scenario(tmp_path / "ten.toml", TEN.format(duration=10.0))
    run = Run(["--scenario", str(sc), "--run-id", run_id, "--clock", "realtime"], tmp_path / "run")
    run.wait_progress(0.9)
    victim = pid_of(f"swarm agent {run_id} 2")
    os.kill(victim, signal.SIGSTOP)
    try:
        code, _, stderr = run.finish()
    finally:
        with suppress(ProcessLookupError):
            os.kill(victim, signal.SIGCONT)
    assert code == EXIT_DEGRADED, stderr[-3000:]
    m = run.metrics
    assert m["complete"] is True and m["degraded"] is True
    assert m["agents_failed"] == 1 and m["agent_failures"][-1]["robot"] == 2, m["agent_failures"]
    assert "after the run's end: killed" in m["agent_failures"][-1]["reason"]
    assert any(e["kind"] == "agent_failed" and e["robot"] == 2 for e in run.events())
    assert processes_mentioning(f"swarm agent {run_id}") == []


def test_a_world_killed_after_writing_the_outputs_is_a_degraded_run_that_exits_1(
    tmp_path: Path,
) -> None:
    """The world is SIGKILLed once its outputs are written (LMST_SWARM_FAULT). The data
    is complete, so metrics.json is the world's, with the launcher's keys added; the
    kill is in it (shutdown_failures, degraded), on stderr and in the exit status. It
    exited 1 with a metrics.json that said complete and named nothing."""
    run_id = "faults-world-killed-at-exit"
    sc = six_robots(tmp_path / "six.toml", 3, 5.0)
    env = {"LMST_SWARM_FAULT": "world:killed-after-outputs"}
    run = Run(["--scenario", str(sc), "--run-id", run_id], tmp_path / "run", env)
    code, _, stderr = run.finish()
    assert code == 1, stderr[-3000:]
    assert "FAILED at shutdown, after the outputs were written: world killed by SIGKILL" in stderr
    m = run.metrics
    assert m["complete"] is True and m["degraded"] is True, m
    assert m["shutdown_failures"] == [
        {"process": "world", "status": -signal.SIGKILL, "reason": "killed by SIGKILL"}
    ], m["shutdown_failures"]
    assert m["wall_total_s"] > 0 and m["agents_failed"] == 0
    assert processes_mentioning(f"swarm agent {run_id}") == []


def test_the_lockstep_waits_while_a_lost_token_is_confirmed(tmp_path: Path) -> None:
    """SIGSTOP an agent under the sim clock with the default 10 s deadline: its token
    lapses about when the deadline passes. While the loss is confirmed (0.25 s) the
    world waits for the robot as for any other, so it fails one or two ticks after its
    first miss; it ran 26 ticks ahead at wall speed on the robot's held command, a
    number that depended on the host's speed."""
    run_id = "faults-confirm-holds"
    sc = write_scenario(tmp_path / "ten.toml", TEN.format(duration=200.0))
    run = Run(["--scenario", str(sc), "--run-id", run_id], tmp_path / "run")
    code, _, stderr = _hung_until_failed(run, run_id, 3, 120.0)
    assert code == EXIT_DEGRADED, stderr[-3000:]
    m = run.metrics
    (failure,) = m["agent_failures"]
    assert failure["robot"] == 3, failure
    assert m["deadline_misses"] <= 2, (m["deadline_misses"], failure)


def test_a_second_world_on_a_running_run_id_is_refused_and_sends_nothing(
    tmp_path: Path,
) -> None:
    """A world whose run id already has a world (its liveliness token is up on the
    router) refuses at once, status 1, one line, and publishes nothing under the run:
    a second world's `done` and `shutdown` ended the first world's agents, which then
    ran on alone and said complete."""
    from protocol.transport import EmbeddedRouter, SyncTransport

    run_id = "two-worlds"
    with EmbeddedRouter() as router, SyncTransport.open([router.endpoint]) as first:
        first.declare_alive(f"swarm/{run_id}/ctl/alive/world/0")  # the world that runs
        heard: list[str] = []
        first.subscribe(f"swarm/{run_id}/**", lambda key, _payload: heard.append(key))
        proc = subprocess.run(
            [
                *(sys.executable, "-m", "deploy.cli", "world", "--connect", router.endpoint),
                *("--insecure", "--robots", "2", "--duration", "1", "--run-id", run_id),
                *("--out", str(tmp_path / "second"), "--ready-timeout", "60"),
            ],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=120,
        )
    assert proc.returncode == 1, proc.stderr[-3000:]
    assert f"another world already runs '{run_id}' on this router" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert heard == [], heard
