"""Every shipped scenario runs through its encounter, and `swarm study` sweeps.

The scenario runs use the in-process backend (the same agent and world code, no
zenoh) to stay quick; tests/test_integration.py covers the distributed runs. Each run
lasts until its encounter is over, derived from the scenario's geometry, so that
``collisions == 0`` says something.
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import math
import tempfile
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from deploy.config import (
    ConfigError,
    SwarmConfig,
    config_from_dict,
    load_scenario,
    resolve,
    with_overrides,
)
from deploy.inproc import run_inproc
from deploy.placement import unsafe_starts
from tests.integration_util import swarm

SHIPPED = sorted(
    p.name for p in resources.files("deploy.scenarios").iterdir() if p.name.endswith(".toml")
)

#: how much closer than touching (m) two straight paths must come to count as meeting
MEET_WITHIN = 1.0
#: how long a run goes on after its encounter (s)
AFTER = 10.0


def test_the_shipped_scenarios_are_there() -> None:
    assert {"paper.toml", "head_on.toml", "crossing.toml", "ring.toml", "obstacles.toml"} <= set(
        SHIPPED
    )


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_scenario_resolves_to_a_safe_start(name: str) -> None:
    cfg = resolve(load_scenario(name))
    assert len(cfg.robots) == cfg.world.robots >= 1
    for r in cfg.robots:
        assert (r.vel[0] ** 2 + r.vel[1] ** 2) ** 0.5 <= r.v_max
    assert unsafe_starts(cfg) == []


def _closest_approach(dp: np.ndarray, dv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(time >= 0, distance) of the closest approach of straight relative motions (K, 2)."""
    ww = np.einsum("ij,ij->i", dv, dv)
    t = np.where(ww > 0, -np.einsum("ij,ij->i", dp, dv) / np.where(ww > 0, ww, 1.0), 0.0)
    t = np.maximum(t, 0.0)
    return t, np.hypot(*(dp + dv * t[:, None]).T)


def encounter_time(cfg: SwarmConfig) -> float:
    """When the scenario's encounter is over (s), from its geometry at t = 0.

    The latest of: the closest approach of every robot pair and robot–obstacle pair
    whose straight paths come within MEET_WITHIN of touching; the closest approach of
    the group (its centroid at the mean velocity, within its own spread) to every
    obstacle; the end of every event. Only what happens within the scenario's duration.
    """
    pos = np.array([r.pos for r in cfg.robots])
    vel = np.array([r.vel for r in cfg.robots])
    rad = np.array([r.radius for r in cfg.robots])
    times = [0.0]
    i, j = np.triu_indices(len(pos), 1)
    t, d = _closest_approach(pos[j] - pos[i], vel[j] - vel[i])
    times += t[d < rad[i] + rad[j] + MEET_WITHIN].tolist()
    centre, mean = pos.mean(axis=0), vel.mean(axis=0)
    spread = float(np.hypot(*(pos - centre).T).max())
    for o in cfg.obstacles:
        op, ov = np.array(o.pos), np.array(o.vel)
        t, d = _closest_approach(op - pos, ov - vel)
        times += t[d < rad + o.radius + MEET_WITHIN].tolist()
        t, d = _closest_approach((op - centre)[None], (ov - mean)[None])
        if d[0] < spread + o.radius:
            times.append(float(t[0]))
    for ev in cfg.events:
        times.append(float(ev.get("t_end", ev.get("t", 0.0))))
    return max(t for t in times if t <= cfg.world.duration)


def _run(cfg: SwarmConfig) -> dict:
    return run_inproc(cfg).summary(0.0)


def _through_encounter(name: str, controller: str = "safe") -> tuple[SwarmConfig, float]:
    base = resolve(with_overrides(load_scenario(name), seed=7))
    enc = encounter_time(base)
    duration = min(base.world.duration, math.ceil(enc + AFTER))
    cfg = resolve(with_overrides(base, duration=float(duration), controller=controller))
    return cfg, enc


def test_encounter_times_come_from_the_geometry() -> None:
    """Ring: radius 9 m at 1.5 m/s; crossing: the groups meet within ~5 s; head-on: 12 m
    at 1 m/s; obstacles: the group reaches the moving one at ~40 s."""
    times = {n: _through_encounter(n)[1] for n in ("ring", "crossing", "head_on", "obstacles")}
    assert times["ring"] == pytest.approx(6.0, abs=0.1)
    assert 4.0 < times["crossing"] < 6.0
    assert times["head_on"] == pytest.approx(12.0)
    assert 30.0 < times["obstacles"] < 55.0


@pytest.mark.parametrize("name", [n.removesuffix(".toml") for n in SHIPPED])
def test_shipped_scenario_passes_its_encounter_safely(name: str) -> None:
    cfg, enc = _through_encounter(name)
    m = _run(cfg)
    assert m["duration_s"] == pytest.approx(cfg.world.duration)
    assert m["duration_s"] >= min(enc + AFTER, load_scenario(name).world.duration) - 1e-9
    assert m["initial_unsafe_pairs"] == 0
    assert m["collisions"] == 0, m["collision_pairs"]
    assert m["collisions_from_safe_starts"] == 0
    assert m["min_separation_m"] > 0.0
    assert m["max_speed"] <= max(r.v_max for r in cfg.robots)


@pytest.mark.parametrize(
    ("name", "kind"), [("ring", "robot"), ("crossing", "robot"), ("obstacles", "obstacle")]
)
def test_without_the_safety_term_the_encounter_collides(name: str, kind: str) -> None:
    """The same run with eq. 17 alone (--controller consensus): what the safe controller
    avoided does happen, from a safe start, so the scenario tests something."""
    cfg, _ = _through_encounter(name, controller="consensus")
    m = _run(cfg)
    hits = [c for c in m["collision_pairs"] if c["kind"] == kind]
    assert hits, m["collision_pairs"]
    assert m["collisions_from_safe_starts"] == m["collisions"] >= 1
    assert not any(c["started_unsafe"] for c in hits)


# --------------------------------------------------------------------------- events
# Every event of every shipped scenario acts on its run. Each is checked against the
# same run without that event (same seed: identical until the event's tick), on the
# per-tick counters of trajectory.npz.

#: how long after a channel change its effect is measured (s)
CHANNEL_WINDOW = 10.0
#: the least change of the loss rate (lost / in range) in an event's window that counts
VISIBLE = 0.1


def _eventful() -> list[tuple[str, int]]:
    return [
        (name.removesuffix(".toml"), i)
        for name in SHIPPED
        for i in range(len(load_scenario(name).events))
    ]


EVENTFUL = _eventful()


def _event_end(ev: dict) -> float:
    return float(ev.get("t_end", ev.get("t", 0.0)))


@functools.cache
def _event_run(name: str, drop: int | None) -> dict[str, np.ndarray]:
    """trajectory.npz of shipped scenario ``name`` (seed 7) up to its last event's end
    + AFTER, with every event or without event ``drop``."""
    base = resolve(with_overrides(load_scenario(name), seed=7))
    duration = min(base.world.duration, math.ceil(max(map(_event_end, base.events)) + AFTER))
    events = tuple(ev for i, ev in enumerate(base.events) if i != drop)
    shorter = with_overrides(base, duration=float(duration))
    cfg = resolve(dataclasses.replace(shorter, events=events))
    core = run_inproc(cfg)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "trajectory.npz"
        core.record.recorder.save(path)
        with np.load(path) as npz:
            return {key: npz[key] for key in npz.files}


def _loss_rate(run: dict[str, np.ndarray], window: np.ndarray) -> float:
    in_range = int(run["beacons_in_range"][window].sum())
    assert in_range > 0, "nothing in range in the window"
    return int(run["beacons_lost"][window].sum()) / in_range


def test_the_shipped_scenarios_have_events() -> None:
    assert {("lossy", 0), ("lossy", 1), ("lossy", 2)} <= set(EVENTFUL)


@pytest.mark.parametrize(("name", "index"), EVENTFUL)
def test_every_shipped_event_acts_on_its_run(name: str, index: int) -> None:
    """The counters equal those of the run without the event up to its start, and
    differ visibly while it acts: a blackout or a partition loses beacons (and stops
    doing so at its end), a channel change changes the loss rate, a kill or a restart
    changes `alive`."""
    ev = load_scenario(name).events[index]
    kind = ev["type"]
    with_it, without = _event_run(name, None), _event_run(name, index)
    t = with_it["t"]
    start = float(ev.get("t_start", ev.get("t", 0.0)))
    before = t < start
    for key in ("beacons_in_range", "beacons_delivered", "beacons_lost", "alive", "pos"):
        np.testing.assert_array_equal(with_it[key][before], without[key][before], err_msg=key)
    if kind in ("blackout", "partition"):
        window = (t >= start) & (t < ev["t_end"])
        after = (t >= ev["t_end"]) & (t < ev["t_end"] + 5.0)
        acting = _loss_rate(with_it, window)
        assert acting >= _loss_rate(without, window) + VISIBLE, (kind, acting)
        assert _loss_rate(with_it, after) <= acting - VISIBLE, "it did not end"
        if kind == "blackout" and ev.get("region") is not None:
            x0, y0, x1, y1 = ev["region"]
            p = with_it["pos"][window]
            inside = (p[..., 0] >= x0) & (p[..., 0] <= x1) & (p[..., 1] >= y0) & (p[..., 1] <= y1)
            assert inside.sum(axis=1).min() >= 3, "the region misses the swarm"
    elif kind == "channel_change":
        window = (t >= start) & (t < start + CHANNEL_WINDOW)
        change = _loss_rate(with_it, window) - _loss_rate(without, window)
        assert abs(change) >= VISIBLE, change
    elif kind in ("kill", "restart"):
        robot = ev["robot"]
        acting = t >= start
        assert (with_it["alive"][acting, robot] != without["alive"][acting, robot]).any()
        assert bool(with_it["alive"][acting, robot][-1]) == (kind == "restart")
    else:
        pytest.fail(f"{name}: no effect check for a {kind} event")


def _capped_scenario() -> dict:
    """A robot at 0.5 m/s towards a static obstacle 7 m ahead, escorted by 14 small
    obstacles 0.8–1.1 m to its sides moving with it: 15 sensed objects, cap 12, and
    the 12 nearest are the harmless escorts."""
    obstacles = [{"pos": [7.0, 0.0], "vel": [0.0, 0.0], "radius": 0.5}]
    for k, dx in enumerate(np.linspace(-1.0, 1.0, 7).tolist()):
        for side in (1.0, -1.0):
            dy = side * (0.8 + 0.3 * (k % 2))
            obstacles.append({"pos": [dx, dy], "vel": [0.5, 0.0], "radius": 0.1})
    return {
        "name": "capped",
        "world": {"duration": 30.0},
        "robots": [{"pos": [0.0, 0.0], "vel": [0.5, 0.0]}],
        "obstacles": obstacles,
    }


def test_a_robot_sensing_more_than_the_cap_stays_collision_free() -> None:
    """More objects than s_max slots, the dangerous one the farthest: the cap keeps what
    matters for safety first (docs/safety.md, "The sensing cap"), so the robot stops
    short of the obstacle; every step it sensed more than 12 is counted."""
    cfg = resolve(config_from_dict(_capped_scenario()))
    assert cfg.agent.s_max == 12
    m = _run(cfg)
    assert m["initial_unsafe_pairs"] == 0
    assert m["collisions"] == 0
    assert m["min_separation_m"] > 0.0
    assert m["sensed_truncated"] == cfg.world.ticks  # one robot, every tick
    # With room for every object nothing is dropped, and the outcome is the same.
    wide = resolve(with_overrides(config_from_dict(_capped_scenario()), s_max=16))
    m_wide = _run(wide)
    assert m_wide["sensed_truncated"] == 0 and m_wide["collisions"] == 0
    assert m_wide["min_separation_m"] == pytest.approx(m["min_separation_m"], abs=1e-6)


@pytest.mark.parametrize(("robots", "seed", "t_contact"), [(30, 106, 27.2), (60, 106, 25.6)])
def test_a_crowd_does_not_push_a_robot_into_an_obstacle(
    robots: int, seed: int, t_contact: float
) -> None:
    """The obstacles scenario with more robots: a crowd squeezes a robot against an
    obstacle, and its rows conflict. When the obstacle's slack cost what a neighbour's
    did, the robot hit obstacle 0 at t_contact (found by a sweep of seeds and sizes,
    docs/safety.md "When rows conflict"); priced higher, it gives way to the obstacle
    and its neighbours, which run the same controller, make room."""
    base = resolve(with_overrides(load_scenario("obstacles"), robots=robots, seed=seed))
    cfg = resolve(with_overrides(base, duration=math.ceil(t_contact + AFTER)))
    m = _run(cfg)
    assert m["initial_unsafe_pairs"] == 0 and m["sense_range_short_robots"] == 0
    assert m["collisions"] == 0, m["collision_pairs"]
    assert m["min_separation_m"] > 0.0


def test_the_baselines_count_no_truncation() -> None:
    """Only the safe controller uses sensed objects: the baselines drop nothing."""
    cfg = resolve(with_overrides(config_from_dict(_capped_scenario()), controller="consensus"))
    m = _run(cfg)
    assert m["sensed_truncated"] == 0
    assert m["collisions"] == 1  # and nothing stops it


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
    with open(out / "cases.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 4
    assert {r["loss"] for r in rows} == {"0", "0.5"}
    assert all(r["status"] == "ok" for r in rows)
    lost = {r["loss"]: int(r["beacons_lost"]) for r in rows}
    assert lost["0"] == 0 and lost["0.5"] > 0
    assert (out / "plots" / "study_convergence_time_s.png").is_file()
    assert "4/4 cases" in res.stderr
