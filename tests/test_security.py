"""Only the swarm speaks (SPEC §10): an outside client on the router captures the
swarm's traffic and replays it, tampers with it and moves it to other robots' keys.
Everything is rejected and counted by reason, and nothing of it changes the run."""

from __future__ import annotations

import queue
import threading
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from deploy.rundir import EXIT_DEGRADED
from protocol.auth import new_swarm_key, write_key_file
from protocol.transport import EmbeddedRouter, SyncTransport
from tests.integration_util import six_robots, swarm

pytestmark = pytest.mark.integration


class Attacker:
    """Captures every envelope on tx/cmd/state/rx and sends back, from its own session,
    the copy as it was (a replay), one with a payload byte flipped (tampered) and the
    copy moved to the next robot's key (another robot's name on it)."""

    def __init__(self, endpoint: str, run_id: str, limit: int = 250) -> None:
        self.run_id = run_id
        self.tr = SyncTransport.open([endpoint])
        self.todo: queue.Queue[tuple[str, bytes] | None] = queue.Queue()
        self.sent: Counter[str] = Counter()
        self.limit = limit  # per kind of key
        self.captured: Counter[str] = Counter()
        self._thread = threading.Thread(target=self._send, daemon=True)
        self._thread.start()
        for kind in ("tx", "cmd", "state", "rx"):
            self.tr.subscribe(f"swarm/{run_id}/{kind}/*", self._capture)

    def _capture(self, key: str, payload: bytes) -> None:
        # Bounded by what is captured of each kind (on zenoh's thread), so the sender
        # keeps up, every copy goes out while the run is still on, and every kind is hit.
        kind = key.split("/")[2]
        if self.captured[kind] < self.limit:
            self.captured[kind] += 1
            self.todo.put((key, payload))

    def _send(self) -> None:
        while (item := self.todo.get()) is not None:
            key, env = item
            self.tr.publish(key, env)
            self.sent["replayed"] += 1
            self.tr.publish(key, env[:-1] + bytes([env[-1] ^ 0x01]))
            self.sent["tampered"] += 1
            prefix, _, rid = key.rpartition("/")
            self.tr.publish(f"{prefix}/{(int(rid) + 1) % 6}", env)
            self.sent["moved"] += 1

    def close(self) -> None:
        self.todo.put(None)
        self._thread.join(timeout=30)
        self.tr.close()


def _run(tmp_path: Path, name: str, args: list[str], attack: bool) -> tuple[dict, dict, Counter]:
    key_file = write_key_file(tmp_path / f"{name}.key", new_swarm_key().hex())
    run_id = f"sec-{name}"
    with EmbeddedRouter() as router:
        attacker = Attacker(router.endpoint, run_id) if attack else None
        try:
            res = swarm(
                [
                    "run",
                    *args,
                    "--no-figures",
                    "--quiet",
                    "--connect",
                    router.endpoint,
                    "--run-id",
                    run_id,
                    "--swarm-key",
                    str(key_file),
                ],
                tmp_path / name,
            )
        finally:
            if attacker is not None:
                attacker.close()
    assert res.returncode == 0, res.stderr[-3000:]
    return res.metrics, res.trajectory(), attacker.sent if attacker else Counter()


def test_replays_and_tampering_are_rejected_and_change_nothing(tmp_path: Path) -> None:
    sc = six_robots(tmp_path / "sec.toml", 7, 8.0)
    clean_m, clean, _ = _run(tmp_path, "clean", ["--scenario", str(sc)], attack=False)
    m, attacked, sent = _run(tmp_path, "attacked", ["--scenario", str(sc)], attack=True)
    assert sent["replayed"] > 100, sent
    reasons = m["bad_messages_by_reason"]
    for reason in ("replayed", "bad_mac", "wrong_sender"):
        assert reasons.get(reason, 0) > 0, reasons
    # Every forged copy was dropped somewhere (world or agents) and counted.
    forged = sent["replayed"] + sent["tampered"] + sent["moved"]
    assert sum(reasons.get(r, 0) for r in ("replayed", "bad_mac", "wrong_sender")) >= forged * 0.9
    # The attack changed nothing: the same trajectory, bit for bit, as without it.
    for key in ("pos", "vel", "u", "logical_edges", "beacons_delivered"):
        np.testing.assert_array_equal(attacked[key], clean[key], err_msg=key)
    assert m["deadline_misses"] == clean_m["deadline_misses"] == 0
    assert clean_m["bad_messages"] == 0


def test_realtime_run_under_attack_counts_every_reason(tmp_path: Path) -> None:
    sc = six_robots(tmp_path / "sec.toml", 8, 10.0)
    m, _, sent = _run(tmp_path, "rt", ["--scenario", str(sc), "--clock", "realtime"], attack=True)
    assert sent["replayed"] > 100, sent
    reasons = m["bad_messages_by_reason"]
    for reason in ("replayed", "bad_mac", "wrong_sender"):
        assert reasons.get(reason, 0) > 0, reasons
    assert m["collisions"] == 0
    assert m["agents_failed"] == 0


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise AssertionError(f"no VmRSS for {pid}")


def test_a_flood_on_an_agents_keys_is_bounded_and_the_run_goes_on(tmp_path: Path) -> None:
    """100 000 messages (valid-looking, garbage, oversize) on robot 2's keys during a run:
    its agent's memory stays bounded, the drops are counted, the run completes."""
    import json
    import os
    import subprocess
    import sys
    import time

    from protocol.messages import State, encode
    from tests.integration_util import REPO, processes_mentioning

    sc = six_robots(tmp_path / "sec.toml", 9, 300.0)
    run_id = "sec-flood"
    with EmbeddedRouter() as router:
        proc = subprocess.Popen(
            [
                *(sys.executable, "-m", "deploy.cli", "run", "--scenario", str(sc)),
                *("--no-figures", "--connect", router.endpoint, "--run-id", run_id),
                *("--out", str(tmp_path / "run")),
            ],
            cwd=REPO,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
            start_new_session=True,
        )
        assert proc.stderr is not None
        for line in proc.stderr:
            if line.startswith("progress:"):
                break
        title = f"swarm agent {run_id} 2"
        (pid,) = [p for p, cmd in processes_mentioning(title) if cmd.strip() == title]
        before = _rss_mb(pid)
        peak = [before]
        flooding = threading.Event()
        flooding.set()

        def watch() -> None:
            while flooding.is_set():
                peak.append(_rss_mb(pid))
                time.sleep(0.05)  # sampling period of the memory probe, not a synchronisation

        probe = threading.Thread(target=watch, daemon=True)
        probe.start()
        valid = encode(State(id=2, k=1, t=0.1, pos=(0.0, 0.0), vel=(0.0, 0.0)))
        payloads = [valid, b"\xc1" * 37, os.urandom(200), b"x" * (80 * 1024)]
        with SyncTransport.open([router.endpoint]) as tr:
            for n in range(100_000):
                key = f"swarm/{run_id}/{'state' if n % 2 else 'rx'}/2"
                tr.publish(key, payloads[n % 4] if n % 25 else payloads[3])
        flooding.clear()
        probe.join(timeout=10)
        peak.append(_rss_mb(pid))
        _, stderr = proc.communicate(timeout=240)
    assert proc.returncode == 0, stderr[-3000:]
    assert max(peak) - before < 100, (before, max(peak))
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert m["complete"] is True and m["collisions"] == 0 and m["agents_failed"] == 0
    assert m["bad_messages_by_reason"].get("bad_mac", 0) > 10_000, m["bad_messages_by_reason"]


def test_malformed_and_foreign_envelopes_are_each_counted_and_logged_without_a_traceback(
    tmp_path: Path,
) -> None:
    """From a client of the run's router, while it runs: envelopes on robots no swarm has
    (tx/9999999999 raised struct.error in the world's subscriber: a traceback per message,
    nothing counted), truncated ones, an empty one, another run's, robot 3's on robot 4's
    key, oversize ones. Each is counted with its reason in metrics.json, none in a log as
    a traceback, and the run completes untouched."""
    import json
    import subprocess
    import sys

    from protocol.auth import Keyring, SecureTransport
    from tests.integration_util import REPO

    swarm_key = new_swarm_key()
    key_file = write_key_file(tmp_path / "swarm.key", swarm_key.hex())
    sc = six_robots(tmp_path / "sec.toml", 11, 30.0)
    run_id = "sec-malformed"
    k = f"swarm/{run_id}"
    robot3 = SecureTransport(None, Keyring.for_robots(run_id, swarm_key, [3]), print)
    other_run = SecureTransport(None, Keyring.for_robots("sec-other", swarm_key, [3]), print)
    genuine = robot3.seal(f"{k}/cmd/3", b"\x80")
    forged: list[tuple[str, bytes, str]] = [
        (f"{k}/tx/9999999999", genuine, "wrong_sender"),
        (f"{k}/cmd/4294967296", genuine, "wrong_sender"),
        (f"{k}/ctl/report/5000", genuine, "wrong_sender"),
        (f"{k}/cmd/3", genuine[:39], "bad_mac"),  # shorter than a header
        (f"{k}/cmd/3", genuine[:-1], "bad_mac"),  # its payload cut
        (f"{k}/tx/2", b"", "bad_mac"),
        (f"{k}/cmd/3", other_run.seal("swarm/sec-other/cmd/3", b"\x80"), "bad_mac"),
        (f"{k}/tx/4", robot3.seal(f"{k}/tx/3", b"\x80"), "wrong_sender"),
        (f"{k}/cmd/1", b"x" * (70 * 1024), "oversize"),
    ]
    copies = 5
    with EmbeddedRouter() as router:
        proc = subprocess.Popen(
            [
                *(sys.executable, "-m", "deploy.cli", "run", "--scenario", str(sc)),
                *("--no-figures", "--connect", router.endpoint, "--run-id", run_id),
                *("--swarm-key", str(key_file), "--out", str(tmp_path / "run")),
            ],
            cwd=REPO,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
            start_new_session=True,
        )
        try:
            assert proc.stderr is not None
            for line in proc.stderr:
                if line.startswith("progress:"):
                    break
            # The client stays open until the run has ended: closing it right after
            # its last put could lose what its tx queue still held on a loaded host
            # (seen once: 1 of the 5 oversize puts, the last ones, counted).
            with SyncTransport.open([router.endpoint]) as tr:
                for key, payload, _ in forged:
                    tr.wait_matching(key)  # the world's subscriber is known: the puts go out
                    for _ in range(copies):
                        tr.publish(key, payload)
                _, stderr = proc.communicate(timeout=240)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate(timeout=30)
    assert proc.returncode == 0, stderr[-3000:]
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    expected = Counter()
    for _, _, reason in forged:
        expected[reason] += copies
    assert m["bad_messages_by_reason"] == dict(expected), m["bad_messages_by_reason"]
    assert m["complete"] is True and m["deadline_misses"] == 0 and m["collisions"] == 0
    for log in (tmp_path / "run" / "logs").iterdir():
        assert "Traceback" not in log.read_text(), log


def _world_and_two_agents(
    tmp_path: Path, clock: str, world_key: list[str], agent_keys: list[list[str]]
) -> dict:
    """A real router, a standalone world (``world_key``: its --swarm-key FILE or
    --insecure) and the agents of robots 0 and 1 (theirs), --deadline 0.5: the world's
    metrics.json once it exits with status 3 (a robot failed)."""
    import json
    import subprocess
    import sys

    from tests.integration_util import REPO, wait_for

    cli = [sys.executable, "-m", "deploy.cli"]
    duration = "1" if clock == "sim" else "6"
    run = ["--run-id", "wrongkeys", "--robots", "2", "--duration", duration, "--seed", "1"]
    out = tmp_path / "run"
    with EmbeddedRouter() as router:
        common = ["--connect", router.endpoint, *run, "--clock", clock]
        world_args = [*world_key, "--deadline", "0.5", "--out", str(out)]
        roles = [
            [*cli, "world", *common, *world_args],
            *(
                [*cli, "agent", *common, *keys, "--ids", str(i)]
                for i, keys in enumerate(agent_keys)
            ),
        ]
        logs = [tmp_path / f"role-{i}.log" for i in range(len(roles))]
        procs = []
        for r, log_path in zip(roles, logs, strict=True):
            with log_path.open("wb") as log:
                procs.append(subprocess.Popen(r, cwd=REPO, stdout=log, stderr=log))
        try:
            assert procs[0].wait(timeout=120) == EXIT_DEGRADED, logs[0].read_text()
            wait_for(lambda: (out / "metrics.json").exists(), 30, "the world's metrics.json")
        finally:
            for p in procs:
                if p.poll() is None:
                    p.kill()
                p.wait(timeout=30)
    return json.loads((out / "metrics.json").read_text())


def _keygen(tmp_path: Path, name: str, source: str = "", ids: str = "") -> list[str]:
    """``swarm keygen`` of ``name`` (robot keys of ``source`` for ``ids``, if given):
    the --swarm-key flag that uses it."""
    import subprocess
    import sys

    from tests.integration_util import REPO

    made = [sys.executable, "-m", "deploy.cli", "keygen"]
    made += ["--from", str(tmp_path / source), "--ids", ids] if source else []
    assert subprocess.run([*made, str(tmp_path / name)], cwd=REPO).returncode == 0
    return ["--swarm-key", str(tmp_path / name)]


@pytest.mark.integration
@pytest.mark.parametrize("clock", ["sim", "realtime"])
def test_an_agent_with_another_swarms_robot_keys_is_failed_with_a_hint(
    tmp_path: Path, clock: str
) -> None:
    """A real router, a world with swarm key A, robot 0's agent with robot keys of A and
    robot 1's with robot keys derived from another swarm key B. Robot 1's agent is
    present (liveliness carries no MAC) but can verify nothing, so it never answers: it
    is failed after its missed deadlines, and the reason says what to check."""
    world_key = _keygen(tmp_path, "a.key")
    _keygen(tmp_path, "b.key")
    agents = [
        _keygen(tmp_path, "r0.keys", "a.key", "0"),
        _keygen(tmp_path, "r1.keys", "b.key", "1"),
    ]
    metrics = _world_and_two_agents(tmp_path, clock, world_key, agents)
    (failure,) = metrics["agent_failures"]
    assert failure["robot"] == 1, failure
    if clock == "sim":
        assert "missed 3 consecutive deadlines" in failure["reason"]
    else:  # under the wall clock it was never failed: a run complete and not degraded
        assert "sent no command for 0.5 s (the deadline, wall clock)" in failure["reason"]
        assert metrics["degraded"] is True and failure["t"] < 2.0, failure
    assert "another swarm key" in failure["reason"], failure


@pytest.mark.integration
def test_an_authenticated_agent_of_an_insecure_world_is_failed_with_a_hint(
    tmp_path: Path,
) -> None:
    """A world started --insecure and robot 1's agent with robot keys: the world reads
    none of its sealed messages, and the reason said only "hung? a deadline too short?"."""
    agents = [["--insecure"], _keygen(tmp_path, "r1.keys")]
    metrics = _world_and_two_agents(tmp_path, "sim", ["--insecure"], agents)
    (failure,) = metrics["agent_failures"]
    assert failure["robot"] == 1, failure
    assert "authenticated (a swarm key) while this world runs --insecure" in failure["reason"]
