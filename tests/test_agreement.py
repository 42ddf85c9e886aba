"""Configuration agreement (SPEC §10): every role announces the digest of the config it
resolved; the world refuses an agent whose digest is not its own, naming both."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest

from deploy.config import load_scenario, resolve, role_digest, with_overrides
from tests.integration_util import REPO, run_cli

SMALL = {"robots": 6, "duration": 3.0, "seed": 1}


def _digest(**over: object) -> str:
    return role_digest(resolve(with_overrides(load_scenario("paper"), **{**SMALL, **over})))


def test_the_digest_is_what_makes_the_run() -> None:
    base = _digest()
    assert len(base) == 64 and int(base, 16) >= 0
    assert _digest() == base  # resolved twice: the same
    # What may differ between hosts: the run's label and how each host packs its agents.
    cfg = resolve(with_overrides(load_scenario("paper"), **SMALL))
    assert role_digest(replace(cfg, name="copy", agents_per_process=3, run_id="other")) == base
    # ... and how the run is supervised: the world's deadline, the fault policy.
    assert _digest(deadline_s=3.0, on_agent_failure="fail") == base
    # What may not: the scenario, its seed, its flags.
    for change in (
        {"seed": 2},
        {"robots": 7},
        {"controller": "consensus"},
        {"beacon_period": 0.2},
        {"loss": 0.1},
        {"comm_range": 5.0},
        {"clock": "realtime"},
    ):
        assert _digest(**change) != base, change


def _cli(*args: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "deploy.cli", *args],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )


def _run_roles(
    d: Path, agents: list[tuple[str, str, str]], duration: float = 3.0
) -> tuple[list[int], str]:
    """A router, the world (seed 1, robots 0-5) and one agent host per (ids, key file,
    seed), started in that order on loopback; every role's exit status (world first)
    and the world's output."""
    from protocol.transport import free_loopback_port

    for args in (
        ["keygen", str(d / "swarm.key")],
        ["keygen", "--from", str(d / "swarm.key"), "--ids", "0-2", str(d / "a.keys")],
        ["keygen", "--from", str(d / "swarm.key"), "--ids", "3-5", str(d / "b.keys")],
    ):
        assert run_cli(args, 60).returncode == 0, args
    port = free_loopback_port()
    router = _cli("router", "--listen", f"tcp/127.0.0.1:{port}")
    procs = [router]
    try:
        assert router.stdout is not None
        while "listening" not in (line := router.stdout.readline()):
            assert line, "the router exited"
        common = ["--connect", f"tcp/127.0.0.1:{port}", "--robots", "6"]
        common += ["--duration", f"{duration:g}"]
        common += ["--run-id", "agree", "--seed", "1"]
        world = _cli("world", *common, "--swarm-key", str(d / "swarm.key"), "--out", str(d / "run"))
        procs.append(world)
        for ids, keys, seed in agents:
            agent = [*common, "--ids", ids, "--swarm-key", str(d / keys), "--seed", seed]
            procs.append(_cli("agent", *agent, "--world-timeout", "30"))
        codes = [p.wait(timeout=120) for p in procs[1:]]
        world_out = world.communicate(timeout=30)[0]
    finally:
        for p in procs:
            if p.poll() is None:
                p.terminate()
            p.communicate(timeout=30)
    return codes, world_out


def _events(d: Path) -> list[dict]:
    return [json.loads(line) for line in (d / "run" / "events.jsonl").read_text().splitlines()]


@pytest.mark.integration
def test_the_world_refuses_an_agent_host_started_with_another_seed(tmp_path: Path) -> None:
    """The second agent host was given --seed 2: the world ends before the first tick
    naming both digests and the robots, metrics.json says so, and every role exits
    non-zero."""
    codes, world_out = _run_roles(tmp_path, [("0-2", "a.keys", "1"), ("3-5", "b.keys", "2")])
    assert codes == [1, 1, 1], world_out
    theirs, ours = _digest(seed=2)[:16], _digest()[:16]
    named = re.search(
        rf"robot ([345]) resolved another configuration \(digest {theirs}, the world's {ours}\)",
        world_out,
    )
    assert named is not None, world_out
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert metrics["complete"] is False and named[0] in metrics["incomplete_reason"]
    (refused,) = [e for e in _events(tmp_path) if e["kind"] == "config_mismatch"]
    assert refused["robots"] == [int(named[1])]  # the first refusal ends the run: one


@pytest.mark.integration
def test_two_agent_processes_for_the_same_robots_are_named(tmp_path: Path) -> None:
    """Robots 0-2 have two agent hosts: the run goes on (both answer), and the world says
    so in its log and in events.jsonl, naming both processes. Both are started before
    the host of 3-5, without which the run cannot start, and the run lasts long enough
    for a late one to be heard during it."""
    hosts = [("0-2", "a.keys", "1"), ("0-2", "a.keys", "1"), ("3-5", "b.keys", "1")]
    codes, world_out = _run_roles(tmp_path, hosts, duration=20.0)
    assert codes == [0, 0, 0, 0], world_out
    twice = [e for e in _events(tmp_path) if e["kind"] == "duplicate_agent"]
    assert sorted(rid for e in twice for rid in e["robots"]) == [0, 1, 2]  # one a robot
    assert len({(e["process"], e["other"]) for e in twice}) == 1
    assert twice[0]["process"] != twice[0]["other"]
    assert f"a second agent process ({twice[0]['process']}) announced itself" in world_out
