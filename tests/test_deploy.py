"""deploy/ without starting processes: config overrides, id ranges, sweep parsing."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from deploy import roles
from deploy.cli import UsageError, _parse_ids
from deploy.config import (
    ConfigError,
    config_from_dict,
    config_from_json,
    density_area,
    load_scenario,
    parse_area,
    resolve,
    with_overrides,
)
from deploy.study import SWEEPS, parse_sweeps
from deploy.sweep import StudySpec, plan_study

PAPER = load_scenario(None)


# -- density and area -------------------------------------------------------------------


@pytest.mark.parametrize(
    ("robots", "side"),
    [(30, 20.0), (120, 40.0), (1000, 20.0 * math.sqrt(1000 / 30)), (3, 20.0 * math.sqrt(0.1))],
)
def test_robots_without_area_keep_the_scenarios_density(robots: int, side: float) -> None:
    cfg = with_overrides(PAPER, robots=robots)
    assert cfg.world.robots == robots
    assert cfg.world.area == pytest.approx((side, side))
    w, h = cfg.world.area
    assert robots / (w * h) == pytest.approx(30 / 400)


def test_the_paper_scenario_at_1000_robots_is_a_115_5_m_square() -> None:
    assert with_overrides(PAPER, robots=1000).world.area == pytest.approx(
        (115.47, 115.47), abs=0.01
    )


def test_density_scales_each_side() -> None:
    cfg = config_from_dict({"world": {"robots": 10, "area": [10.0, 40.0]}})
    assert cfg.world.area == (10.0, 40.0)  # the scenario key
    assert with_overrides(cfg, robots=40).world.area == pytest.approx((20.0, 80.0))
    assert density_area(cfg.world, 90) == pytest.approx((30.0, 120.0))


@pytest.mark.parametrize("area", [(50.0, 60.0), [50, 60], "50,60", "50x60", " 50 , 60 "])
def test_an_explicit_area_wins(area: object) -> None:
    cfg = with_overrides(PAPER, robots=1000, area=area)
    assert cfg.world.area == (50.0, 60.0)
    assert with_overrides(PAPER, area=area).world.area == (50.0, 60.0)


@pytest.mark.parametrize("area", ["0,5", "5", "a,b", (1.0, 2.0, 3.0), (-1.0, 2.0), "inf,2"])
def test_a_bad_area_names_the_field(area: object) -> None:
    with pytest.raises(ConfigError, match="area"):
        with_overrides(PAPER, area=area)


def test_parse_area() -> None:
    assert parse_area("115.5,115.5") == (115.5, 115.5)
    assert parse_area((3, 4)) == (3.0, 4.0)


@pytest.mark.parametrize("bad", [[0.0, 1.0], [1.0], [1.0, "x"], [1.0, float("nan")]])
def test_a_bad_scenario_area_is_rejected(bad: list) -> None:
    with pytest.raises(ConfigError, match="area"):
        config_from_dict({"world": {"area": bad}})


def test_explicit_robots_keep_their_area_and_count() -> None:
    ring = load_scenario("ring")
    same = with_overrides(ring, robots=8)
    assert same.world.area == ring.world.area and same.robots == ring.robots
    with pytest.raises(ConfigError, match="explicit robots"):
        with_overrides(ring, robots=9)


def test_resolve_places_the_robots_in_the_scaled_area() -> None:
    cfg = resolve(with_overrides(PAPER, robots=300, seed=4))
    w, h = cfg.world.area
    assert len(cfg.robots) == 300
    assert all(0 <= r.pos[0] <= w and 0 <= r.pos[1] <= h for r in cfg.robots)
    assert max(r.pos[0] for r in cfg.robots) > 20.0  # not the scenario's 20 m square
    assert config_from_json(cfg.to_json()) == cfg


# -- other overrides ------------------------------------------------------------------------


def test_none_keeps_the_scenarios_values() -> None:
    cfg = with_overrides(
        PAPER, robots=None, area=None, seed=None, loss=None, controller=None, run_id=None
    )
    assert cfg == PAPER


def test_world_and_agent_overrides() -> None:
    cfg = with_overrides(
        PAPER, seed=5, duration=12.0, control_period=0.1, controller="consensus", s_max=16
    )
    assert (cfg.world.seed, cfg.world.duration, cfg.world.control_period) == (5, 12.0, 0.1)
    assert (cfg.agent.controller, cfg.agent.s_max) == ("consensus", 16)
    assert cfg.world.ticks == 120
    with pytest.raises(ConfigError, match=r"agent\.controller"):
        with_overrides(PAPER, controller="magic")
    with pytest.raises(ConfigError, match="beacon_period"):
        with_overrides(PAPER, control_period=0.3)  # ΔT = 0.5 is no whole multiple


def test_limits_apply_to_explicit_robots_too() -> None:
    cfg = with_overrides(load_scenario("ring"), a_max=0.2, sense_range=12.0)
    assert {r.a_max for r in cfg.robots} == {0.2}
    assert {r.sense_range for r in cfg.robots} == {12.0}


def test_fault_overrides() -> None:
    cfg = with_overrides(PAPER, on_agent_failure="restart", max_restarts=5, outage_timeout_s=3.0)
    assert cfg.faults.on_agent_failure == "restart"
    assert (cfg.faults.max_restarts, cfg.faults.outage_timeout_s) == (5, 3.0)
    assert cfg.faults.missed_deadlines == PAPER.faults.missed_deadlines
    with pytest.raises(ConfigError, match=r"faults\.on_agent_failure"):
        with_overrides(PAPER, on_agent_failure="shrug")
    with pytest.raises(ConfigError, match=r"faults\.max_restarts"):
        with_overrides(PAPER, max_restarts=-1)


def test_faults_table_in_a_scenario() -> None:
    cfg = config_from_dict({"faults": {"on_agent_failure": "fail", "missed_deadlines": 2}})
    assert (cfg.faults.on_agent_failure, cfg.faults.missed_deadlines) == ("fail", 2)
    with pytest.raises(ConfigError, match=r"\[faults\]"):
        config_from_dict({"faults": {"restarts": 2}})


@pytest.mark.parametrize(
    ("model", "check"),
    [
        ("bernoulli", lambda c: c["p"] == 0.3),
        # stationary probability of the bad state = p_gb / (p_gb + p_bg) = P
        ("gilbert_elliott", lambda c: c["p_gb"] / (c["p_gb"] + c["p_bg"]) == pytest.approx(0.3)),
        # mean of 2P (d/l^R)^2 over a uniform disk of radius l^R = P
        ("distance", lambda c: c["p1"] / 2 == pytest.approx(0.3) and c["exponent"] == 2.0),
    ],
)
def test_loss_overrides_give_the_mean_loss_rate(model: str, check) -> None:  # type: ignore[no-untyped-def]
    ch = with_overrides(PAPER, loss=0.3, loss_model=model, delay=0.02).channel
    assert ch["loss"] == model and check(ch)
    assert ch["delay_s"] == 0.02


@pytest.mark.parametrize(("model", "most"), [("gilbert_elliott", 0.8), ("distance", 0.5)])
def test_a_loss_rate_the_model_cannot_realise_is_refused(model: str, most: float) -> None:
    """Above its largest P a model's parameter would pass 1: it used to be clipped, so
    --loss 0.9 ran at 0.8 and two values of a sweep ran the same channel."""
    ch = with_overrides(PAPER, loss=most, loss_model=model).channel
    assert max(ch.get("p_gb", 0.0), ch.get("p1", 0.0)) <= 1.0
    with pytest.raises(
        ConfigError, match=rf"--loss: {most + 0.05:g} with {model}: at most {most:g}"
    ):
        with_overrides(PAPER, loss=most + 0.05, loss_model=model)


def test_loss_override_errors() -> None:
    assert with_overrides(PAPER, loss=0.0).channel == {"loss": "none"}
    with pytest.raises(ConfigError, match="--loss-model"):
        with_overrides(PAPER, loss_model="bernoulli")
    with pytest.raises(ConfigError, match="--loss"):
        with_overrides(PAPER, loss=1.5)
    with pytest.raises(ConfigError, match="--delay"):
        with_overrides(PAPER, delay=-0.1)


# -- what a scenario is told ----------------------------------------------------------------

#: ten robots whose first event cuts nothing among eight ([[events]][0])
EVENTS_OF_TEN = {
    "world": {"robots": 10, "duration": 5.0},
    "channel": {"loss": "gilbert_elliott", "p_gb": 0.05, "p_bg": 0.3},
    "events": [
        {"type": "partition", "t_start": 1.0, "t_end": 2.0, "groups": [list(range(8)), [8, 9]]},
        {"type": "blackout", "t_start": 1.0, "t_end": 2.0, "robots": [1, 2]},
        {"type": "kill", "t": 7.0, "robot": 3},
    ],
}


def test_an_event_keeps_its_index_in_the_file_when_one_before_is_left_out(
    caplog: pytest.LogCaptureFixture,
) -> None:
    """--robots 8 leaves [[events]][0] out: the warnings and errors about the others named
    them by their position among the events kept ("[[events]][1] (kill)" for [2])."""
    with caplog.at_level("WARNING", logger="deploy.config"):
        cfg = resolve(with_overrides(config_from_dict(EVENTS_OF_TEN), robots=8))
    assert [e["type"] for e in cfg.events] == ["blackout", "kill"]
    assert "[[events]][0] (partition): cuts nothing among 8 robots" in caplog.text
    assert "[[events]][2] (kill) at t = 7 s is after the end of the run" in caplog.text
    assert "[[events]][1] (kill)" not in caplog.text
    assert config_from_json(cfg.to_json()) == cfg  # config.json records no file indices
    caplog.clear()
    with caplog.at_level("WARNING", logger="deploy.config"):
        resolve(with_overrides(load_scenario("lossy"), robots=8, duration=20.0))
    assert "[[events]][2] (channel_change) at t = 30 s is after the end" in caplog.text
    # An event the smaller run refuses: off the tick grid, or a patch --loss unmakes.
    doc = {**EVENTS_OF_TEN, "events": [*EVENTS_OF_TEN["events"]]}
    doc["events"][2] = {"type": "blackout", "t_start": 1.02, "t_end": 1.04, "robots": [1]}
    with pytest.raises(ConfigError, match=r"^\[\[events\]\]\[2\] \(blackout\): \[1.02, 1.04\) s"):
        resolve(with_overrides(config_from_dict(doc), robots=8))
    doc["events"][2] = {"type": "channel_change", "t": 1.0, "channel": {"p_gb": 0.1}}
    with pytest.raises(
        ConfigError, match=r"^\[\[events\]\]\[2\] \(channel_change\): channel\.p_gb"
    ):
        resolve(with_overrides(config_from_dict(doc), robots=8, loss=0.1))


def test_a_range_below_the_closest_two_robots_can_come_is_a_warning(
    caplog: pytest.LogCaptureFixture,
) -> None:
    """Centres are never closer than the sum of two radii: a comm_range below it (no
    beacon arrives) or a sense_range below it (nothing sensed) ran without a word."""
    with caplog.at_level("WARNING", logger="deploy.config"):
        cfg = resolve(with_overrides(PAPER, robots=8, comm_range=0.05))
    assert cfg.world.comm_range == 0.05  # a warning, not an error
    said = [r.getMessage() for r in caplog.records if r.name == "deploy.config"]
    assert said == [
        "scenario paper: comm_range = 0.05 m is below 0.2 m, the closest two robots' "
        "centres can come (radii 0.1 m + 0.1 m), so no robot can ever hear another"
    ]
    caplog.clear()
    big = {"world": {"robots": 4, "area": [100.0, 100.0], "radius": 5.0, "comm_range": 3.0}}
    with caplog.at_level("WARNING", logger="deploy.config"):
        resolve(config_from_dict(big))
    assert "comm_range = 3 m is below 10 m" in caplog.text
    assert "sense_range" not in caplog.text
    caplog.clear()
    # Explicit robots: those out of reach are named, sense_range apart.
    robots = [{"pos": [0.0, 0.0], "sense_range": 0.1}, {"pos": [5.0, 0.0]}, {"pos": [0.0, 5.0]}]
    with caplog.at_level("WARNING", logger="deploy.config"):
        resolve(config_from_dict({"world": {"duration": 1.0}, "robots": robots}))
    assert "sense_range = 0.1 m is below 0.2 m" in caplog.text
    assert "so robot(s) 0 can never sense another" in caplog.text
    assert "comm_range" not in caplog.text
    # A study says it once, not once a case.
    caplog.clear()
    with caplog.at_level("WARNING", logger="deploy.config"):
        plan_study(StudySpec(fixed={"robots": 4, "duration": 1, "comm_range": 0.05}, seeds=3))
    said = [r.getMessage() for r in caplog.records if "comm_range" in r.getMessage()]
    assert len(said) == 1, said


def test_a_typo_in_the_channel_is_told_before_the_keys_it_orphans() -> None:
    """`los = "distance"` left the model "none", and the error blamed `exponent` (the
    first of the distance model's keys, now unknown) with no word of `los`."""
    channel = {"los": "distance", "p0": 0.0, "p1": 0.5, "exponent": 2.0}
    with pytest.raises(
        ConfigError,
        match=r"^\[channel\]: los: unknown key for loss model 'none' \(did you mean 'loss'\?\)$",
    ):
        resolve(config_from_dict({"world": {"robots": 3, "duration": 1.0}, "channel": channel}))
    # Alone, a key of another model still says which model it belongs to.
    with pytest.raises(ConfigError, match=r"p0: .*set loss = \"distance\" too"):
        resolve(config_from_dict({"channel": {"p0": 0.0, "p1": 0.5}}))


# -- id ranges -----------------------------------------------------------------------------


@given(st.sets(st.integers(0, 300), min_size=1))
def test_compact_ids_round_trip(ids: set[int]) -> None:
    text = roles.compact_ids(ids)
    assert roles.parse_ids(text) == sorted(ids)


def test_id_ranges() -> None:
    assert roles.compact_ids([9, 3, 5, 10, 11, 5]) == "3,5,9-11"
    assert roles.parse_ids("0-14") == list(range(15))
    assert roles.parse_ids("7") == [7]
    for bad in ("", "a", "1-", "-3", "1,,2", "1-b", "0-1-2"):
        with pytest.raises(ValueError, match="ids"):
            roles.parse_ids(bad)


def test_cli_ids_default_to_all_and_are_bounded() -> None:
    assert _parse_ids(None, 4) == [0, 1, 2, 3]
    assert _parse_ids("1-2", 4) == [1, 2]
    with pytest.raises(UsageError, match="no such robot"):
        _parse_ids("2-5", 4)
    with pytest.raises(UsageError, match="--ids"):
        _parse_ids("x", 4)


# -- sweep parsing -------------------------------------------------------------------------


def test_sweeps_are_the_product_with_seeds() -> None:
    names, cases = parse_sweeps(["loss=0,0.1", "beacon-period=0.5,1"], seeds=3)
    assert names == ["loss", "beacon_period", "seed"]
    assert len(cases) == 2 * 2 * 3
    assert cases[0] == {"loss": "0", "beacon_period": "0.5", "seed": "0"}
    assert cases[-1] == {"loss": "0.1", "beacon_period": "1", "seed": "2"}
    assert len({tuple(c.values()) for c in cases}) == len(cases)


def test_an_explicit_seed_sweep_replaces_the_seeds() -> None:
    names, cases = parse_sweeps(["seed=4,9", "robots=30,1000"], seeds=5)
    assert names == ["seed", "robots"]
    assert [c["seed"] for c in cases] == ["4", "4", "9", "9"]


def test_no_sweep_is_the_seeds_alone() -> None:
    assert parse_sweeps([], seeds=2) == (["seed"], [{"seed": "0"}, {"seed": "1"}])


@pytest.mark.parametrize(
    ("spec", "match"),
    [
        (["loss"], "NAME=V1"),
        (["wind=1,2"], "not sweepable"),
        (["loss=0.1", "loss=0.2"], "given twice"),
        (["loss= , ,"], "no values"),
    ],
)
def test_bad_sweeps_say_why(spec: list[str], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        parse_sweeps(spec, seeds=1)


def test_every_sweepable_name_is_an_override() -> None:
    """Each sweep maps to a `swarm run` flag; robots and the seed among them."""
    assert {"robots", "seed", "loss", "control_period"} <= set(SWEEPS)
    assert all(flag.startswith("--") for flag in SWEEPS.values())


def test_auto_packing_keeps_one_process_per_robot_up_to_its_limit() -> None:
    from deploy.config import AUTO_ONE_PROCESS_MAX, auto_packing

    assert auto_packing(30, cores=2) == 1
    assert auto_packing(AUTO_ONE_PROCESS_MAX, cores=2) == 1
    assert auto_packing(1000, cores=2) == 125  # 8 agent processes on 2 cores
    assert auto_packing(3000, cores=4) == 188
    # The wall clock: one process per robot up to 25 a core, then 5 processes a core.
    assert auto_packing(50, cores=2, clock="realtime") == 1
    assert auto_packing(51, cores=2, clock="realtime") == 6  # 10 processes
    assert auto_packing(100, cores=2, clock="realtime") == 10
    rt = resolve(with_overrides(load_scenario(None), clock="realtime", robots=100))
    assert rt.agents_per_process == auto_packing(100, clock="realtime")
    cfg = resolve(with_overrides(load_scenario(None), agents_per_process="auto"))
    assert cfg.agents_per_process == 1
    five = resolve(with_overrides(load_scenario(None), agents_per_process=5))
    assert five.agents_per_process == 5
    with pytest.raises(ConfigError, match="agents_per_process"):
        resolve(with_overrides(load_scenario(None), agents_per_process="many"))


@pytest.mark.parametrize(
    ("argv", "verbose"),
    [(["run"], False), (["run", "-v"], True), (["-v", "run"], True), (["run", "--verbose"], True)],
)
def test_verbose_goes_before_or_after_the_command(argv: list[str], verbose: bool) -> None:
    from deploy.cli import build_parser

    assert build_parser().parse_args(argv).verbose is verbose


# -- a re-run into the same directory -----------------------------------------------------


def test_an_earlier_run_is_moved_aside_not_overwritten(
    tmp_path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:  # type: ignore[no-untyped-def]
    """`swarm run --run-id X` twice: the first run is kept whole in runs/X.1 (its files
    not overwritten, none of the second's mixed in); the newest is always runs/X."""
    from deploy.cli import build_parser, cmd_run, main
    from deploy.rundir import set_aside

    monkeypatch.chdir(tmp_path)
    argv = ["run", "--backend", "inproc", "--robots", "3", "--duration", "1"]
    argv += ["--no-figures", "--quiet", "--run-id", "again"]
    assert cmd_run(build_parser().parse_args([*argv, "--seed", "1"])) == 0
    first = (tmp_path / "runs/again/metrics.json").read_text()
    (tmp_path / "runs/again/note.txt").write_text("mine")
    assert cmd_run(build_parser().parse_args([*argv, "--seed", "2"])) == 0
    assert "runs/again held an earlier run: moved it to runs/again.1" in capsys.readouterr().err
    assert (tmp_path / "runs/again.1/metrics.json").read_text() == first
    assert (tmp_path / "runs/again.1/note.txt").read_text() == "mine"
    assert not (tmp_path / "runs/again/note.txt").exists()
    assert (tmp_path / "runs/again/metrics.json").read_text() != first  # another seed
    assert cmd_run(build_parser().parse_args([*argv, "--seed", "3"])) == 0
    assert sorted(p.name for p in (tmp_path / "runs").iterdir()) == ["again", "again.1", "again.2"]
    # What holds no run stays where it is; the working directory cannot move.
    (tmp_path / "empty").mkdir()
    (tmp_path / "other").mkdir()
    (tmp_path / "other/data.csv").write_text("1,2\n")
    assert set_aside(tmp_path / "empty") is None and set_aside(tmp_path / "other") is None
    assert set_aside(tmp_path / "absent") is None
    monkeypatch.chdir(tmp_path / "runs/again")
    with pytest.raises(ValueError, match="working directory"):
        set_aside(Path("."))
    assert main([*argv[:-2], "--out", "."]) == 2  # user errors are main's to report
    assert "swarm run: . holds an earlier run" in capsys.readouterr().err


def test_swarm_world_moves_an_earlier_run_aside_but_not_its_own_files(
    tmp_path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:  # type: ignore[no-untyped-def]
    """`swarm world --out DIR` (the multi-host role) keeps an earlier run in DIR whole,
    as `swarm run` does, unless a file the world is given lives in DIR (its key)."""
    from deploy import roles
    from deploy.cli import main

    started: list[str] = []
    monkeypatch.setattr(roles, "run_role", lambda spec: started.append(spec.out_dir) or 0)
    monkeypatch.chdir(tmp_path)
    assert main(["keygen", "swarm.key"]) == 0
    argv = ["world", "--connect", "tcp/127.0.0.1:7447", "--robots", "3", "--run-id", "w"]
    earlier = tmp_path / "runs/w"
    earlier.mkdir(parents=True)
    (earlier / "metrics.json").write_text("{}")
    assert main([*argv, "--swarm-key", "swarm.key"]) == 0
    moved = "swarm world: runs/w held an earlier run: moved it to runs/w.1"
    assert moved in capsys.readouterr().err
    assert (tmp_path / "runs/w.1/metrics.json").read_text() == "{}"
    assert (earlier / "config.json").is_file() and started == ["runs/w"]
    # The key inside the run directory: nothing moves (the world still needs it).
    (earlier / "metrics.json").write_text("{}")
    assert main(["keygen", "runs/w/swarm.key"]) == 0
    assert main([*argv, "--swarm-key", "runs/w/swarm.key"]) == 0
    assert (earlier / "metrics.json").is_file() and not (tmp_path / "runs/w.2").exists()


def test_a_run_in_progress_is_not_moved_aside(
    tmp_path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:  # type: ignore[no-untyped-def]
    """A second `swarm run` with the run id of one still going is refused (status 2);
    it moved the running run's directory aside under its feet. Once that run is over,
    its directory is an earlier run like any other."""
    from deploy.cli import main
    from deploy.runlock import claim_run_dir

    monkeypatch.chdir(tmp_path)
    argv = ["run", "--backend", "inproc", "--robots", "3", "--duration", "1"]
    argv += ["--no-figures", "--quiet", "--run-id", "busy"]
    assert main(argv) == 0
    with claim_run_dir(tmp_path / "runs/busy", "run"):  # as a live run holds it
        assert main(argv) == 2
    assert "runs/busy holds a run in progress" in capsys.readouterr().err
    assert not (tmp_path / "runs/busy.1").exists()
    assert main(argv) == 0  # that run ended and (tmp_path / "runs/busy.1/metrics.json").is_file()
