"""Every shipped scenario runs (fixed seed, shortened), and `swarm study` sweeps.

These use the in-process backend (the same agent and world code, no zenoh) to stay
quick; tests/test_integration.py covers the distributed runs.
"""

from __future__ import annotations

import csv
import json
from importlib import resources
from pathlib import Path

import pytest

from deploy.config import ConfigError, load_scenario, resolve
from tests.integration_util import swarm

SHIPPED = sorted(
    p.name for p in resources.files("deploy.scenarios").iterdir() if p.name.endswith(".toml")
)


def test_the_shipped_scenarios_are_there() -> None:
    assert {"paper.toml", "head_on.toml", "crossing.toml", "ring.toml", "obstacles.toml"} <= set(
        SHIPPED
    )


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_scenario_resolves(name: str) -> None:
    cfg = resolve(load_scenario(name))
    assert len(cfg.robots) == cfg.world.robots >= 1
    for r in cfg.robots:
        assert (r.vel[0] ** 2 + r.vel[1] ** 2) ** 0.5 <= r.v_max


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_scenario_smoke(name: str, tmp_path: Path) -> None:
    res = swarm(
        [
            "run",
            "--scenario",
            name,
            "--backend",
            "inproc",
            "--duration",
            "4",
            "--seed",
            "7",
            "--no-figures",
            "--quiet",
        ],
        tmp_path / "run",
        timeout=180,
    )
    assert res.returncode == 0, res.stderr
    m = res.metrics
    assert m["duration_s"] == pytest.approx(4.0)
    assert m["collisions"] == 0
    assert m["max_speed"] <= max(
        r["v_max"] for r in json.loads((tmp_path / "run" / "config.json").read_text())["robots"]
    )


def test_head_on_pair_passes_safely(tmp_path: Path) -> None:
    """Two robots closing at 1 m/s: they end up with one velocity and never touch."""
    res = swarm(
        ["run", "--scenario", "head_on", "--backend", "inproc", "--quiet"],
        tmp_path / "run",
        timeout=180,
    )
    assert res.returncode == 0, res.stderr
    m = res.metrics
    assert m["collisions"] == 0
    assert m["min_separation_m"] > 0.0
    assert m["velocity_spread_final"] < 0.05


WALL = """
name = "wall"
[world]
duration = 20.0
[[robots]]
pos = [0.0, 0.0]
vel = [0.8, 0.0]
[[obstacles]]
pos = [6.0, 0.0]
vel = [0.0, 0.0]
radius = 1.0
"""


def test_the_safety_term_is_what_avoids_an_obstacle(tmp_path: Path) -> None:
    """A robot heading into a static obstacle: `safe` stops short, `consensus` does not."""
    sc = tmp_path / "wall.toml"
    sc.write_text(WALL)
    safe = swarm(
        ["run", "--scenario", str(sc), "--backend", "inproc", "--quiet"],
        tmp_path / "safe",
        timeout=180,
    )
    bare = swarm(
        [
            "run",
            "--scenario",
            str(sc),
            "--backend",
            "inproc",
            "--quiet",
            "--controller",
            "consensus",
        ],
        tmp_path / "bare",
        timeout=180,
    )
    assert safe.returncode == 0, safe.stderr
    assert bare.returncode == 0, bare.stderr
    assert safe.metrics["collisions"] == 0
    assert safe.metrics["min_separation_m"] > 0.0
    assert bare.metrics["collisions"] == 1


def test_unknown_scenario_key_is_a_clear_error(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[world]\nrobtos = 3\n")
    with pytest.raises(ConfigError, match="robtos"):
        load_scenario(bad)


def test_study_sweeps_and_tabulates(tmp_path: Path) -> None:
    out = tmp_path / "study"
    res = swarm(
        [
            "study",
            "--scenario",
            "crossing",
            "--backend",
            "inproc",
            "--duration",
            "3",
            "--sweep",
            "loss=0,0.5",
            "--seeds",
            "2",
        ],
        out,
        timeout=300,
    )
    assert res.returncode == 0, res.stderr
    with open(out / "study.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 4
    assert {r["loss"] for r in rows} == {"0", "0.5"}
    assert all(r["status"] == "ok" for r in rows)
    lost = {r["loss"]: int(r["beacons_lost"]) for r in rows}
    assert lost["0"] == 0 and lost["0.5"] > 0
    assert (out / "study_convergence_time_s.png").is_file()
    assert "4/4 cases" in res.stderr
