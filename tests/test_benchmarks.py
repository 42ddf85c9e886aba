"""The benchmarks' proof paths: ``--save`` then ``--compare`` is how a faster agent step or
world tick shows that it changed nothing, so those paths must run at the settings the
README quotes (ΔT_c = 0.5 s included) and must fail on a real difference.

Timings are not checked here (benchmarks/ reports them); only that each benchmark runs,
accepts its own output and rejects a perturbed one.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
SMALL = ["--robots", "4", "--duration", "2", "--control-period", "0.5"]


def _bench(name: str, *args: str | Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, str(REPO / "benchmarks" / name), *SMALL, *map(str, args)],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=REPO,
    )


@pytest.fixture(scope="module")
def agent_commands(tmp_path_factory: pytest.TempPathFactory) -> Path:
    saved = tmp_path_factory.mktemp("agent_step") / "commands.npz"
    done = _bench("bench_agent_step.py", "--save", saved)
    assert done.returncode == 0, done.stderr
    assert "| step |" in done.stdout and saved.exists()
    return saved


def test_agent_step_replay_matches_its_own_commands(agent_commands: Path) -> None:
    done = _bench("bench_agent_step.py", "--compare", agent_commands)
    assert done.returncode == 0, done.stderr
    assert f"largest difference from {agent_commands}: 0" in done.stdout


def test_agent_step_replayed_tick_by_tick_with_cold_caches_gives_the_same_commands(
    agent_commands: Path,
) -> None:
    done = _bench("bench_agent_step.py", "--cold", "1", "--compare", agent_commands)
    assert done.returncode == 0, done.stderr
    assert "caches cold (1 MB written between robot-ticks)" in done.stdout
    assert f"largest difference from {agent_commands}: 0" in done.stdout


def test_agent_step_compare_fails_on_a_changed_command(
    agent_commands: Path, tmp_path: Path
) -> None:
    commands = np.load(agent_commands)["commands"]
    assert commands.size, "the replay produced no commands"
    commands[len(commands) // 2, 2] += 1e-6  # one acceleration component, mid-run
    changed = tmp_path / "changed.npz"
    np.savez_compressed(changed, commands=commands)
    done = _bench("bench_agent_step.py", "--compare", changed)
    assert done.returncode == 1
    assert "largest difference" in done.stdout and ": 1e-06" in done.stdout


def test_world_tick_digest_matches_itself_and_rejects_a_change(tmp_path: Path) -> None:
    saved = tmp_path / "digest.json"
    done = _bench("bench_world_tick.py", "--save", saved)
    assert done.returncode == 0, done.stderr
    again = _bench("bench_world_tick.py", "--compare", saved)
    assert again.returncode == 0, again.stderr
    assert json.loads(again.stdout)["identical"] is True

    digest = json.loads(saved.read_text())
    name = sorted(digest["trajectory"])[0]
    digest["trajectory"][name] = "0" * 64
    saved.write_text(json.dumps(digest))
    changed = _bench("bench_world_tick.py", "--compare", saved)
    assert changed.returncode == 1
    assert json.loads(changed.stdout)["identical"] is False
