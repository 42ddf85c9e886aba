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

from tests.integration_util import (
    DETERMINISTIC_KEYS,
    SMALL,
    processes_mentioning,
    processes_with_env,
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
    assert m["qp_solves"] > 0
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
    res = swarm(
        ["run", "--scenario", str(sc), "--no-figures", "--run-id", "itest-crash"],
        tmp_path / "crash",
        env={"LMST_SWARM_FAULT": "agent:2:tick:50", "LMST_SWARM_TEST_TAG": str(tmp_path)},
    )
    assert res.returncode == 1
    assert "agent-2" in res.stderr and "exited with status" in res.stderr
    assert processes_mentioning(str(tmp_path / "crash")) == []
    assert processes_with_env("LMST_SWARM_TEST_TAG", str(tmp_path)) == []


def test_lost_done_message_still_ends_the_run_cleanly(tmp_path: Path) -> None:
    """The world's last message can be lost as its session closes: its exit status 0
    (after writing its outputs) is what the launcher goes by."""
    res = swarm(
        ["run", "--scenario", str(_small(tmp_path, seed=6, duration=2.0)), "--no-figures"],
        tmp_path / "nodone",
        env={"LMST_SWARM_FAULT": "world:no-done", "LMST_SWARM_TEST_TAG": str(tmp_path)},
    )
    assert res.returncode == 0, res.stderr[-2000:]
    assert json.loads((tmp_path / "nodone" / "metrics.json").read_text())["collisions"] == 0
    assert processes_with_env("LMST_SWARM_TEST_TAG", str(tmp_path)) == []


def test_killed_launcher_leaves_no_orphans(tmp_path: Path) -> None:
    """SIGKILL the launcher mid-run: its children notice (parent-death signal, router
    gone) and exit by themselves."""
    import signal
    import time

    tag = str(tmp_path)
    proc = start_run_until_progress(_small(tmp_path, seed=8, duration=120.0), tmp_path / "run", tag)
    assert len(processes_with_env("LMST_SWARM_TEST_TAG", tag)) >= 7  # launcher, world, 5 agents
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    assert proc.stderr is not None
    proc.stderr.close()
    # Children exit on their own; poll the process table until they are gone.
    deadline = time.monotonic() + 30.0
    left = processes_with_env("LMST_SWARM_TEST_TAG", tag)
    while left and time.monotonic() < deadline:
        time.sleep(0.1)  # polling the process table, not synchronising with a peer
        left = processes_with_env("LMST_SWARM_TEST_TAG", tag)
    assert left == [], left


def test_hostile_traffic_is_dropped_and_counted(tmp_path: Path) -> None:
    """Garbage on the world's and an agent's keys during a live run: counted, no crash."""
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
                    sent += 3
                with contextlib.suppress(subprocess.TimeoutExpired):
                    proc.wait(timeout=0.005)
        _stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 0, stderr
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert m["bad_messages"] > 0
    assert sum(m["bad_message_reasons"].values()) == m["bad_messages"]
    assert "malformed_msgpack" in m["bad_message_reasons"]
    # The run itself was not disturbed.
    assert m["collisions"] == 0
    assert m["deadline_misses"] == 0
    assert m["velocity_spread_final"] < m["velocity_spread_initial"]
    assert "dropped bad State message" in (tmp_path / "run" / "logs" / "agent-2.log").read_text()


@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM"])
def test_interrupt_stops_everything_cleanly(tmp_path: Path, sig: str) -> None:
    """Ctrl-C / SIGTERM on `swarm run`: exit 130, a clear line, no process left."""
    import signal

    tag = str(tmp_path)
    proc = start_run_until_progress(_small(tmp_path, seed=9, duration=120.0), tmp_path / "run", tag)
    assert proc.stderr is not None
    proc.send_signal(getattr(signal, sig))
    rest = proc.stderr.read()
    assert proc.wait(timeout=60) == 130
    proc.stderr.close()
    assert f"interrupted by {sig}" in rest
    assert processes_with_env("LMST_SWARM_TEST_TAG", tag) == []


def test_killed_zygote_fails_the_run_and_leaves_no_orphans(tmp_path: Path) -> None:
    """SIGKILL the zygote mid-run: the launcher names it, ends its children, exits 1."""
    import os
    import signal

    tag = str(tmp_path)
    scenario = _small(tmp_path, seed=10, duration=120.0)
    proc = start_run_until_progress(scenario, tmp_path / "run", tag)
    zygotes = [
        pid
        for pid, cmdline in processes_with_env("LMST_SWARM_TEST_TAG", tag)
        if "deploy.zygote" in cmdline and _parent(pid) == proc.pid
    ]
    assert len(zygotes) == 1, zygotes
    os.kill(zygotes[0], signal.SIGKILL)
    assert proc.stderr is not None
    rest = proc.stderr.read()
    assert proc.wait(timeout=60) == 1
    proc.stderr.close()
    assert "zygote exited with status -9" in rest, rest
    assert processes_with_env("LMST_SWARM_TEST_TAG", tag) == []


def _parent(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("PPid:"):
            return int(line.split()[1])
    raise AssertionError(f"no PPid for {pid}")
