"""End to end: `swarm run` with a real router, a world process and agent processes.

Everything talks over zenoh on 127.0.0.1 with explicit endpoints and multicast
scouting off. Readiness is awaited on messages and liveliness inside the launcher;
these tests only wait for processes to exit, with timeouts.
"""

from __future__ import annotations

import contextlib
import json
from pathlib import Path

import numpy as np
import pytest

from deploy.rundir import EXIT_DEGRADED
from tests.integration_util import (
    DETERMINISTIC_KEYS,
    SMALL,
    processes_mentioning,
    run_id_for,
    run_processes,
    scenario_text,
    start_run_until_progress,
    swarm,
    write_scenario,
)

pytestmark = pytest.mark.integration


def _small(tmp_path: Path, seed: int = 1, duration: float = 30.0) -> Path:
    return write_scenario(tmp_path / "small.toml", SMALL.format(seed=seed, duration=duration))


@pytest.fixture(scope="module")
def sim_run(tmp_path_factory: pytest.TempPathFactory):
    d = tmp_path_factory.mktemp("sim")
    sc = _small(d)
    res = swarm(["run", "--scenario", str(sc), "--no-figures", "--run-id", "itest-a"], d / "a")
    assert res.returncode == 0, res.stderr
    return sc, res


def test_small_sim_run_converges_safely(sim_run) -> None:
    _, res = sim_run
    m = res.metrics
    assert m["robots"] == 5
    assert m["collisions"] == 0
    assert m["max_speed"] <= 2.0 + 1e-9
    assert m["max_accel"] <= 0.1 + 1e-9
    assert m["velocity_spread_final"] < 0.05, m
    assert m["velocity_spread_final"] < m["velocity_spread_initial"]
    assert m["convergence_time_s"] is not None
    assert m["deadline_misses"] == 0
    assert m["bad_messages"] == 0
    assert m["beacons_delivered"] > 0
    # The summary table and the run directory.
    assert "collisions" in res.stdout
    for name in ("config.json", "metrics.json", "trajectory.npz", "events.jsonl"):
        assert (res.out / name).is_file(), name
    for name in ("world.log", "agent-0.log", "agent-4.log"):
        assert (res.out / "logs" / name).is_file(), name


def test_same_seed_same_run(sim_run, tmp_path: Path) -> None:
    sc, first = sim_run
    again = swarm(
        ["run", "--scenario", str(sc), "--no-figures", "--run-id", "itest-b"], tmp_path / "b"
    )
    assert again.returncode == 0, again.stderr
    for k in DETERMINISTIC_KEYS:
        assert first.metrics[k] == again.metrics[k], k
    ta, tb = first.trajectory(), again.trajectory()
    for k in ("pos", "vel", "u", "logical_edges"):
        np.testing.assert_array_equal(ta[k], tb[k], err_msg=k)


@pytest.mark.parametrize("loss", [0.0, 0.3])
def test_distributed_equals_inproc(tmp_path: Path, loss: float) -> None:
    sc = _small(tmp_path, seed=2, duration=15.0)
    args = ["run", "--scenario", str(sc), "--no-figures", "--loss", str(loss)]
    z = swarm([*args, "--run-id", "itest-z"], tmp_path / "zenoh")
    i = swarm([*args, "--backend", "inproc"], tmp_path / "inproc")
    assert z.returncode == 0, z.stderr
    assert i.returncode == 0, i.stderr
    tz, ti = z.trajectory(), i.trajectory()
    for k in ("pos", "vel", "u", "logical_edges", "beacons_delivered", "beacons_lost"):
        np.testing.assert_array_equal(tz[k], ti[k], err_msg=k)
    for k in DETERMINISTIC_KEYS:
        assert z.metrics[k] == i.metrics[k], k
    if loss > 0:
        assert z.metrics["beacons_lost"] > 0


def test_a_packed_process_handles_ticks_on_its_loop_and_equals_inproc(tmp_path: Path) -> None:
    """Beyond DIRECT_MAX_AGENTS agents a process queues its ticks for the event loop
    (the other path of agents/runtime.py); the run is still the in-process one."""
    from agents.runtime import DIRECT_MAX_AGENTS

    n = DIRECT_MAX_AGENTS + 4
    sc = _small(tmp_path, seed=4, duration=6.0)
    args = ["run", "--scenario", str(sc), "--no-figures", "--robots", str(n)]
    z = swarm([*args, "--agents-per-process", str(n), "--run-id", "itest-pk"], tmp_path / "z")
    i = swarm([*args, "--backend", "inproc"], tmp_path / "inproc")
    assert z.returncode == 0, z.stderr
    assert i.returncode == 0, i.stderr
    logs = "".join(p.read_text() for p in (tmp_path / "z" / "logs").glob("agent*.log"))
    assert f"{n} agent(s): sim ticks handled on the event loop" in logs
    tz, ti = z.trajectory(), i.trajectory()
    for k in ("pos", "vel", "u", "logical_edges"):
        np.testing.assert_array_equal(tz[k], ti[k], err_msg=k)


def test_thirty_percent_loss_still_converges(tmp_path: Path) -> None:
    sc = _small(tmp_path, seed=3, duration=40.0)
    res = swarm(
        [
            "run",
            "--scenario",
            str(sc),
            "--no-figures",
            "--loss",
            "0.3",
            "--agents-per-process",
            "5",
        ],
        tmp_path / "lossy",
    )
    assert res.returncode == 0, res.stderr
    m = res.metrics
    assert 0.2 < m["observed_loss_rate"] < 0.4
    assert m["collisions"] == 0
    assert m["velocity_spread_final"] < 0.05, m


def test_realtime_run(tmp_path: Path) -> None:
    sc = _small(tmp_path, seed=4, duration=6.0)
    res = swarm(
        ["run", "--scenario", str(sc), "--no-figures", "--clock", "realtime"], tmp_path / "rt"
    )
    assert res.returncode == 0, res.stderr
    m = res.metrics
    assert m["collisions"] == 0
    assert m["beacons_delivered"] > 0
    assert m["controller_steps"] > 0  # the safe controller ran (qp_solves: actual solver calls)
    # Wall-clock run: it took about as long as it simulated.
    assert m["wall_s"] >= 0.8 * m["duration_s"]


def test_explicit_robots_are_honoured(tmp_path: Path) -> None:
    sc = write_scenario(
        tmp_path / "pair.toml",
        """
name = "pair"
[world]
duration = 3.0
[[robots]]
pos = [1.0, 2.0]
vel = [0.3, 0.0]
v_max = 1.5
[[robots]]
pos = [4.0, 2.0]
vel = [-0.3, 0.1]
radius = 0.2
""",
    )
    res = swarm(["run", "--scenario", str(sc), "--no-figures"], tmp_path / "pair")
    assert res.returncode == 0, res.stderr
    tr = res.trajectory()
    np.testing.assert_array_equal(tr["pos"][0], [[1.0, 2.0], [4.0, 2.0]])
    np.testing.assert_array_equal(tr["vel"][0], [[0.3, 0.0], [-0.3, 0.1]])
    np.testing.assert_array_equal(tr["radius"], [0.1, 0.2])
    assert res.metrics["robots"] == 2


def test_infeasible_initial_speed_is_rejected(tmp_path: Path) -> None:
    sc = write_scenario(
        tmp_path / "fast.toml",
        """
[[robots]]
pos = [0.0, 0.0]
vel = [2.0, 2.0]
""",
    )
    res = swarm(["run", "--scenario", str(sc), "--no-figures"], tmp_path / "fast", timeout=60)
    assert res.returncode == 2
    assert "robots[0].vel" in res.stderr and "v_max" in res.stderr


def test_crashed_agent_fails_the_run_and_leaves_no_orphans(tmp_path: Path) -> None:
    sc = _small(tmp_path, seed=5, duration=30.0)
    tag = str(tmp_path)
    run_id = run_id_for(tag)
    res = swarm(
        [
            *("run", "--scenario", str(sc), "--no-figures", "--run-id", run_id),
            *("--on-agent-failure", "fail"),
        ],
        tmp_path / "crash",
        env={"LMST_SWARM_FAULT": "agent:2:tick:50", "LMST_SWARM_TEST_TAG": tag},
    )
    assert res.returncode == 1
    assert "agent-2 exited with status 3" in res.stderr, res.stderr[-2000:]
    assert processes_mentioning(str(tmp_path / "crash")) == []
    assert run_processes(tag, run_id) == []


def test_lost_done_message_still_ends_the_run_cleanly(tmp_path: Path) -> None:
    """The world's last message can be lost as its session closes: its exit status 0
    (after writing its outputs) is what the launcher goes by."""
    tag = str(tmp_path)
    scenario = _small(tmp_path, seed=6, duration=2.0)
    res = swarm(
        ["run", "--scenario", str(scenario), "--no-figures", "--run-id", run_id_for(tag)],
        tmp_path / "nodone",
        env={"LMST_SWARM_FAULT": "world:no-done", "LMST_SWARM_TEST_TAG": tag},
    )
    assert res.returncode == 0, res.stderr[-2000:]
    assert json.loads((tmp_path / "nodone" / "metrics.json").read_text())["collisions"] == 0
    assert run_processes(tag, run_id_for(tag)) == []


def test_killed_launcher_leaves_no_orphans(tmp_path: Path) -> None:
    """SIGKILL the launcher mid-run: its children notice (parent-death signal, router
    gone) and exit by themselves."""
    import signal
    import time

    tag = str(tmp_path)
    run_id = run_id_for(tag)
    proc = start_run_until_progress(_small(tmp_path, seed=8, duration=120.0), tmp_path / "run", tag)
    # The launcher, the zygote, the world and 5 agents.
    assert len(run_processes(tag, run_id)) >= 8, run_processes(tag, run_id)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    assert proc.stderr is not None
    proc.stderr.close()
    # Children exit on their own; poll the process table until they are gone.
    deadline = time.monotonic() + 30.0
    left = run_processes(tag, run_id)
    while left and time.monotonic() < deadline:
        time.sleep(0.1)  # polling the process table, not synchronising with a peer
        left = run_processes(tag, run_id)
    assert left == [], left


@pytest.mark.parametrize("auth", ["insecure", "authenticated"])
def test_hostile_traffic_is_dropped_and_counted(tmp_path: Path, auth: str) -> None:
    """Garbage on the world's and an agent's keys during a live run: counted, no crash.

    Unauthenticated, the decoder drops it (malformed msgpack and the like); with
    authentication (the default) it never gets that far: no envelope, a bad MAC."""
    import subprocess
    import sys

    from protocol import keys
    from protocol.transport import EmbeddedRouter, SyncTransport
    from tests.integration_util import REPO

    sc = _small(tmp_path, seed=6, duration=20.0)
    run_id = "itest-hostile"
    hostile = [b"", b"\xc1", b"\x93\x01\x02", b'{"v": 1}', b"\x81\xa1v\x63", b"\xff" * 64]
    with EmbeddedRouter() as router:
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "deploy.cli",
                "run",
                "--scenario",
                str(sc),
                "--no-figures",
                "--quiet",
                "--connect",
                router.endpoint,
                "--run-id",
                run_id,
                "--out",
                str(tmp_path / "run"),
                *(["--insecure"] if auth == "insecure" else []),
            ],
            cwd=REPO,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            start_new_session=True,
        )
        sent = 0
        with SyncTransport.open([router.endpoint]) as tr:
            # A bounded traffic generator, paced by the run itself: it stops when the
            # run exits (or after 20 000 messages).
            while proc.poll() is None and sent < 20_000:
                for payload in hostile:
                    tr.publish(keys.cmd(run_id, 0), payload)
                    tr.publish(keys.tx(run_id, 1), payload)
                    tr.publish(keys.state(run_id, 2), payload)
                    tr.publish(keys.ctl(run_id, "progress"), payload)  # the launcher's
                    sent += 4
                with contextlib.suppress(subprocess.TimeoutExpired):
                    proc.wait(timeout=0.005)
        _stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 0, stderr
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert m["bad_messages"] > 0
    assert sum(m["bad_messages_by_reason"].values()) == m["bad_messages"]
    expected = "malformed_msgpack" if auth == "insecure" else "bad_mac"
    assert expected in m["bad_messages_by_reason"]
    assert m["agents_reported"] == 5  # the agents' drops are in the sum
    assert m["authenticated"] is (auth != "insecure")
    # The run itself was not disturbed.
    assert m["collisions"] == 0
    assert m["deadline_misses"] == 0
    assert m["velocity_spread_final"] < m["velocity_spread_initial"]
    agent_log = (tmp_path / "run" / "logs" / "agent-2.log").read_text()
    assert ("dropped bad State message" if auth == "insecure" else "bad_mac") in agent_log


@pytest.mark.parametrize(
    "sig, backend",
    [("SIGINT", "zenoh"), ("SIGTERM", "zenoh"), ("SIGHUP", "zenoh"), ("SIGTERM", "inproc")],
)
def test_interrupt_stops_everything_cleanly(tmp_path: Path, sig: str, backend: str) -> None:
    """Ctrl-C / SIGTERM / SIGHUP (a closed terminal) on `swarm run`: exit 128 + the
    signal, a clear line, no process left, and the
    part that ran salvaged (metrics.json complete: false, saying why), on either backend."""
    import json
    import signal

    tag = str(tmp_path)
    scenario = _small(tmp_path, seed=9, duration=120.0)
    proc = start_run_until_progress(scenario, tmp_path / "run", tag, ("--backend", backend))
    assert proc.stderr is not None
    proc.send_signal(getattr(signal, sig))
    with proc.stderr:
        rest = proc.stderr.read()
    assert proc.wait(timeout=60) == 128 + getattr(signal, sig), rest[-3000:]
    assert f"interrupted by {sig}" in rest
    assert run_processes(tag, run_id_for(tag)) == []
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert metrics["complete"] is False and metrics["incomplete_reason"] == f"interrupted by {sig}"
    if backend == "zenoh":  # the world's own end line says what ended it (not CancelledError)
        lines = (tmp_path / "run" / "events.jsonl").read_text().splitlines()
        end = [json.loads(line) for line in lines if '"kind": "end"' in line]
        assert end and end[-1]["reason"] == "terminated by SIGTERM", end


@pytest.mark.parametrize("sig", ["SIGTERM", "SIGHUP"])
def test_a_stop_signal_while_the_figures_are_drawn_ends_them_with_a_word(
    tmp_path: Path, sig: str
) -> None:
    """SIGTERM or SIGHUP once the run is done and its figures are being drawn: the
    figures stop, with their second interpreter, one line says so, the run's outputs
    stay complete and the status is 128 + the signal. The command used to die with no
    word and leave the second interpreter drawing as an orphan."""
    import os
    import signal
    import subprocess
    import sys

    from tests.integration_util import REPO, wait_for

    tag = str(tmp_path)
    run_id = run_id_for(tag)
    proc = subprocess.Popen(
        [
            *(sys.executable, "-m", "deploy.cli", "run"),
            *("--scenario", str(_small(tmp_path, 4, 3.0))),
            *("--out", str(tmp_path / "run"), "--run-id", run_id),
        ],
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "LMST_SWARM_TEST_TAG": tag},
    )

    def drawing() -> list[int]:  # titled as the run's processes are (SPEC §3)
        return [
            p for p, cmd in run_processes(tag, run_id) if cmd.split()[:2] == ["swarm", "figures"]
        ]

    try:
        wait_for(drawing, 180.0, "the figures' second interpreter")
        proc.send_signal(getattr(signal, sig))
        _, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate(timeout=30)
    assert proc.returncode == 128 + getattr(signal, sig), stderr[-3000:]
    assert f"interrupted by {sig} while drawing the figures" in stderr, stderr[-3000:]
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert metrics["complete"] is True
    wait_for(lambda: run_processes(tag, run_id) == [], 10.0, "no process of the run left")


def test_killed_zygote_fails_the_run_and_leaves_no_orphans(tmp_path: Path) -> None:
    """SIGKILL the zygote mid-run: the launcher names it, ends its children, exits 1."""
    import os
    import signal

    tag = str(tmp_path)
    scenario = _small(tmp_path, seed=10, duration=120.0)
    proc = start_run_until_progress(scenario, tmp_path / "run", tag)
    zygotes = [
        pid
        for pid, cmdline in run_processes(tag, run_id_for(tag))
        if cmdline.startswith("swarm zygote") and _parent(pid) == proc.pid
    ]
    assert len(zygotes) == 1, zygotes
    os.kill(zygotes[0], signal.SIGKILL)
    assert proc.stderr is not None
    rest = proc.stderr.read()
    assert proc.wait(timeout=60) == 1
    proc.stderr.close()
    assert "zygote exited with status -9" in rest, rest
    assert run_processes(tag, run_id_for(tag)) == []


def _parent(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("PPid:"):
            return int(line.split()[1])
    raise AssertionError(f"no PPid for {pid}")


def _titles(tag: str, run_id: str) -> list[str]:
    return sorted(cmdline.rstrip("\0 ") for _, cmdline in run_processes(tag, run_id))


def test_every_process_carries_its_title(tmp_path: Path) -> None:
    """`ps` shows what each process is: `swarm <role> <run-id> [ids]`."""
    import signal

    tag = str(tmp_path)
    run_id = run_id_for(tag)
    scenario = write_scenario(
        tmp_path / "six.toml", scenario_text("small", 6, 5.0).format(seed=11, duration=120.0)
    )
    proc = start_run_until_progress(scenario, tmp_path / "run", tag)
    try:
        titles = _titles(tag, run_id)
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.stderr is not None
        proc.stderr.read()
        assert proc.wait(timeout=60) == 143
        proc.stderr.close()
    expected = [f"swarm agent {run_id} {i}" for i in range(6)]
    expected += [f"swarm run {run_id}", f"swarm world {run_id}", f"swarm zygote {run_id}"]
    assert titles == sorted(expected)
    assert run_processes(tag, run_id) == []


def test_restart_policy_reforks_a_crashed_agent(tmp_path: Path) -> None:
    """`--on-agent-failure restart`: the crashed agent's exit is published, a fresh
    process takes its place (its own log), and the run completes, degraded (exit 3)."""
    import queue

    from protocol import keys
    from protocol.auth import Keyring, SecureTransport, new_swarm_key, write_key_file
    from protocol.messages import AgentExit, decode
    from protocol.transport import EmbeddedRouter, SyncTransport

    tag = str(tmp_path)
    run_id = run_id_for(tag)
    text = SMALL.format(seed=12, duration=20.0) + "[faults]\nrestart_backoff_s = 0.0\n"
    scenario = write_scenario(tmp_path / "restart.toml", text)
    swarm_key = new_swarm_key()
    key_file = write_key_file(tmp_path / "swarm.key", swarm_key.hex())
    exits: queue.Queue[AgentExit] = queue.Queue()
    with EmbeddedRouter() as router, SyncTransport.open([router.endpoint]) as raw:
        # An observer holding the swarm key verifies what the launcher publishes.
        tr = SecureTransport(raw, Keyring(run_id, swarm_key), lambda _reason, _key: None)
        tr.subscribe(
            keys.ctl(run_id, "agent_exit"),
            lambda _key, payload: exits.put(decode(payload, AgentExit)),
        )
        res = swarm(
            [
                *("run", "--scenario", str(scenario), "--no-figures", "--quiet"),
                *("--connect", router.endpoint, "--run-id", run_id),
                *("--on-agent-failure", "restart", "--max-restarts", "1"),
                *("--swarm-key", str(key_file)),
            ],
            tmp_path / "run",
            env={"LMST_SWARM_FAULT": "agent:2:tick:10", "LMST_SWARM_TEST_TAG": tag},
        )
    assert res.returncode == EXIT_DEGRADED, res.stderr[-3000:]  # it had an agent failure
    logs = tmp_path / "run" / "logs"
    assert (logs / "agent-2.restart1.log").is_file(), sorted(p.name for p in logs.iterdir())
    assert not (logs / "agent-2.restart2.log").exists()  # at most --max-restarts
    assert "agent-2 exited with status 3; restart 1 of 1" in res.stderr
    published = []
    while not exits.empty():
        published.append(exits.get_nowait())
    assert published[0] == AgentExit(ids=(2,), status=3, restarting=True), published
    # The fault hook is for the first process of a robot: the fresh one lives on.
    assert published[1:] == [], published
    # The world recorded the exit it was told of, and the restart.
    assert res.metrics["agent_restarts"] == 1, res.metrics
    lines = (tmp_path / "run" / "events.jsonl").read_text().splitlines()
    events = [json.loads(line) for line in lines if line.strip()]
    exits = [e for e in events if e["kind"] == "agent_exit"]
    assert exits[0]["robot"] == 2 and exits[0]["status"] == 3 and exits[0]["restarting"]
    assert run_processes(tag, run_id) == []


def test_without_fork_every_role_is_a_subprocess(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """`launch(fork_agents=False)`: no zygote; each role is `python -m deploy.cli
    world|agent --config ...`, started from the same specs."""
    import asyncio

    from deploy.cli import build_parser, config_from_args
    from deploy.launcher import launch

    tag = str(tmp_path)
    run_id = run_id_for(tag)
    monkeypatch.setenv("LMST_SWARM_TEST_TAG", tag)  # inherited by the subprocesses
    args = build_parser().parse_args(
        ["run", "--scenario", str(_small(tmp_path, seed=13, duration=2.0)), "--run-id", run_id]
    )
    cfg = config_from_args(args)
    out = tmp_path / "run"
    out.mkdir()
    (out / "config.json").write_text(cfg.to_json())
    metrics = asyncio.run(launch(cfg, out, None, fork_agents=False))
    assert metrics["robots"] == 5 and metrics["collisions"] == 0
    assert sorted(p.name for p in (out / "logs").iterdir()) == [
        *(f"agent-{i}.log" for i in range(5)),
        "world.log",
    ]
    assert "all 5 agents ready" in (out / "logs" / "world.log").read_text()
    assert run_processes(tag, run_id) == []
