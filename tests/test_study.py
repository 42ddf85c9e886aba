"""`swarm study`: sweeps of any scenario key, study files, case manifests, resuming,
aggregation over seeds, report.md, and the Dask executor on loopback.

The end-to-end studies use the in-process backend (`--backend inproc`, the same
results as the distributed one under the sim clock) to stay quick.
"""

from __future__ import annotations

import contextlib
import csv
import json
import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from deploy import study_exec, study_report
from deploy.config import config_digest, load_scenario
from deploy.sweep import (
    StudyError,
    StudySpec,
    case_config,
    check_key,
    collide,
    load_study_file,
    merge_layers,
    parse_sweep,
    parse_value,
    plan_study,
    scenario_document,
    spec_to_toml,
    split_values,
    value_text,
)
from tests.integration_util import REPO, CliResult, cli_process, run_cli, wait_for
from world.metric_table import STUDY_COLUMNS, STUDY_PLOTS, WALL_CLOCK_KEYS

# --------------------------------------------------------------------------- keys and values


def test_values_are_toml_scalars_and_bare_words_are_strings() -> None:
    assert parse_value("0.5") == 0.5 and isinstance(parse_value("3"), int)
    assert parse_value("true") is True
    assert parse_value('"safe"') == "safe" and parse_value("safe") == "safe"
    assert parse_value("gilbert_elliott") == "gilbert_elliott"
    assert parse_value("[10, 20]") == [10, 20]
    assert split_values("0, 0.1,[1,2], 'a,b'") == ["0", "0.1", "[1,2]", "'a,b'"]
    assert [value_text(v) for v in (0, 0.5, True, "safe", [10.0, 2])] == [
        "0",
        "0.5",
        "true",
        "safe",
        "[10.0, 2]",
    ]


def test_dotted_keys_and_shortcuts_parse() -> None:
    assert parse_sweep("world.beacon_period=0.25,0.5,1") == ("world.beacon_period", [0.25, 0.5, 1])
    assert parse_sweep("channel.p_gb=0.01,0.05") == ("channel.p_gb", [0.01, 0.05])
    assert parse_sweep("agent.controller=safe,consensus") == (
        "agent.controller",
        ["safe", "consensus"],
    )
    assert parse_sweep("faults.max_restarts=0,3") == ("faults.max_restarts", [0, 3])
    assert parse_sweep("beacon-period=0.5,1") == ("beacon_period", [0.5, 1])
    assert parse_sweep("world.area=[10,10],[20,20]") == ("world.area", [[10, 10], [20, 20]])


@pytest.mark.parametrize(
    ("spec", "match"),
    [
        ("world.beacon_perod=1", r"world.beacon_perod: no such key in \[world\]; known: .*beacon"),
        ("wrold.robots=3", "wrold.robots: not sweepable; scenario keys are world"),
        ("channel.q=0.1", r"channel.q: no such key in \[channel\]"),
        ("speed=1", "speed: not sweepable"),
        ("world.beacon_period=abc", "world.beacon_period: expected a number, got 'abc'"),
        ("world.robots=2.5", "world.robots: expected an integer"),
        ("robots=many", "robots: expected an integer"),
        ("agent.controller=1", "agent.controller: expected a string"),
        ("world.area=3", r"world.area: expected \[x, y\]"),
        ("world.beacon_period=", "no values"),
        ("world.beacon_period", "expected NAME=V1"),
    ],
)
def test_a_bad_key_or_value_is_named(spec: str, match: str) -> None:
    with pytest.raises(StudyError, match=match):
        parse_sweep(spec)


def test_which_keys_collide() -> None:
    assert collide("beacon_period", "world.beacon_period")
    assert collide("robots", "world.robots") and collide("seed", "world.seed")
    assert collide("delay", "channel.delay_s")
    assert collide("loss", "channel.p_gb") and collide("channel.loss", "loss_model")
    assert not collide("loss", "channel.delay_s")  # --loss keeps the delay
    assert not collide("loss", "loss_model")  # they go together
    assert not collide("channel.loss", "channel.p")
    assert check_key("controller") == "controller"


def test_later_layers_win_and_keep_the_sweep_order() -> None:
    replaced: list[tuple[str, str]] = []
    fixed, sweep = merge_layers(
        [
            ("set", {"world.duration": 20, "channel.p": 0.1}),
            ("sweep", {"world.beacon_period": [0.5, 1], "controller": ["safe"]}),
            ("set", {"duration": 5, "loss": 0.2}),  # command-line flags
            ("sweep", {"world.beacon_period": [1, 2], "robots": [5, 10]}),
        ],
        replaced,
    )
    assert fixed == {"duration": 5, "loss": 0.2}  # world.duration, channel.p replaced
    # Other keys that were replaced are named (the same key replaced in place is not).
    assert replaced == [("world.duration", "duration"), ("channel.p", "loss")]
    assert sweep == {"world.beacon_period": [1, 2], "controller": ["safe"], "robots": [5, 10]}
    # A flag fixes what the study file swept.
    fixed, sweep = merge_layers([("sweep", {"loss": [0, 0.1]}), ("set", {"loss": 0.3})])
    assert (fixed, sweep) == ({"loss": 0.3}, {})
    with pytest.raises(StudyError, match=r"beacon_period and world\.beacon_period"):
        merge_layers([("sweep", {"world.beacon_period": [1], "beacon_period": [2]})])


# --------------------------------------------------------------------------- cases


def test_scenario_documents_are_the_scenarios() -> None:
    from deploy.config import config_from_dict

    for name in ("paper", "crossing", "lossy", "obstacles"):
        doc, scenario_name = scenario_document(name)
        assert config_from_dict(doc, name=scenario_name) == load_scenario(name)
    with pytest.raises(StudyError, match="no such file"):
        scenario_document("nowhere")


def test_dotted_keys_go_into_the_document_and_shortcuts_act_as_flags() -> None:
    doc, name = scenario_document("paper")
    cfg = case_config(doc, name, {"world.beacon_period": 1, "agent.controller": "consensus"})
    assert cfg.world.beacon_period == 1 and cfg.agent.controller == "consensus"
    # The shortcut keeps the density; the scenario key does not.
    assert case_config(doc, name, {"robots": 120}).world.area == pytest.approx((40.0, 40.0))
    assert case_config(doc, name, {"world.robots": 12}).world.area == (20.0, 20.0)
    # --loss picks the model's parameters; channel.* keys are written as they are.
    lossy, lossy_name = scenario_document("lossy")
    # (lossy's own 30 robots: its partition names robots up to 29)
    cfg = case_config(lossy, lossy_name, {"channel.p_gb": 0.2})
    assert cfg.channel["p_gb"] == 0.2 and cfg.channel["loss"] == "gilbert_elliott"
    assert case_config(doc, name, {"loss": 0.2}).channel == {"loss": "bernoulli", "p": 0.2}
    assert lossy["channel"]["p_gb"] == 0.05  # the document itself is not changed
    assert len(cfg.robots) == 30  # resolved: the robots are placed


def test_an_invalid_case_names_the_key_and_the_case() -> None:
    spec = StudySpec(scenario="paper", sweep={"world.beacon_period": [0.5, 0.25]})
    with pytest.raises(
        StudyError, match=r"case world.beacon_period=0.25, seed=0: world.beacon_period"
    ):
        plan_study(spec)
    # A key of another loss model than the scenario's: how a study sets the model.
    with pytest.raises(StudyError, match=r"channel.p_gb: a key of loss model 'gilbert_elliott'"):
        plan_study(StudySpec(scenario="paper", sweep={"channel.p_gb": [0.1]}))
    with pytest.raises(StudyError) as info:
        plan_study(StudySpec(scenario="paper", sweep={"channel.p_gb": [0.1]}))
    assert "--sweep channel.loss=gilbert_elliott --sweep channel.p_bg=…" in str(info.value)
    set_model = {"channel.loss": "gilbert_elliott", "channel.p_bg": 0.3}
    plan = plan_study(StudySpec(scenario="paper", fixed=set_model, sweep={"channel.p_gb": [0.1]}))
    assert plan.cases[0].config.channel["p_gb"] == 0.1
    with pytest.raises(StudyError, match=r"p_xy: unknown key for loss model 'none'$"):
        plan_study(StudySpec(scenario="paper", sweep={"channel.p_xy": [0.1]}))


def test_a_bad_key_under_set_is_not_called_unsweepable(tmp_path: Path) -> None:
    (tmp_path / "s.toml").write_text("[set]\nrobot = 4\n")
    with pytest.raises(StudyError, match=r"robot: not a key a study can set; choose a shortcut"):
        load_study_file(tmp_path / "s.toml")
    (tmp_path / "s.toml").write_text("[sweep]\nrobot = [4]\n")
    with pytest.raises(StudyError, match=r"robot: not sweepable"):
        load_study_file(tmp_path / "s.toml")


def test_a_field_of_an_obstacle_or_an_event_is_swept_by_its_index() -> None:
    plan = plan_study(StudySpec(scenario="obstacles", sweep={"obstacles.1.radius": [0.4, 0.9]}))
    assert [c.config.obstacles[1].radius for c in plan.cases] == [0.4, 0.9]
    doc, _ = scenario_document("obstacles")
    assert [c.config.obstacles[0].radius for c in plan.cases] == [doc["obstacles"][0]["radius"]] * 2
    events = plan_study(StudySpec(scenario="lossy", sweep={"events.0.t_start": [1.0, 2.5]}))
    assert [c.config.events[0]["t_start"] for c in events.cases] == [1.0, 2.5]
    assert parse_sweep("obstacles.0.radius=0.5,0.8") == ("obstacles.0.radius", [0.5, 0.8])
    with pytest.raises(StudyError, match=r"obstacles.7.radius: no such item; .* obstacles.0 to "):
        plan_study(StudySpec(scenario="obstacles", sweep={"obstacles.7.radius": [0.5]}))
    with pytest.raises(StudyError, match=r"obstacles.0.radius: no such item; .* has none"):
        plan_study(StudySpec(scenario="paper", sweep={"obstacles.0.radius": [0.5]}))
    with pytest.raises(StudyError, match=r"unknown key\(s\) \['radiuss'\]"):
        plan_study(StudySpec(scenario="obstacles", sweep={"obstacles.0.radiuss": [0.5]}))
    with pytest.raises(StudyError, match=r"name: not sweepable"):
        parse_sweep("name=a,b")


def test_the_plan_is_the_product_with_seeds_last() -> None:
    spec = StudySpec(
        scenario="crossing",
        fixed={"duration": 3},
        sweep={"world.beacon_period": [0.5, 1], "controller": ["safe", "consensus"]},
        seeds=3,
    )
    plan = plan_study(spec)
    assert plan.names == ("world.beacon_period", "controller", "seed")
    assert plan.by == ("world.beacon_period", "controller") and plan.seed_key == "seed"
    assert plan.x == "world.beacon_period" and plan.group == ("controller",)
    assert len(plan.cases) == 12 and len(plan.runs) == 12
    assert plan.cases[0].params == {"world.beacon_period": 0.5, "controller": "safe", "seed": 0}
    assert plan.cases[-1].params == {"world.beacon_period": 1, "controller": "consensus", "seed": 2}
    assert [c.index for c in plan.cases] == list(range(12))
    assert all(c.config.world.duration == 3 for c in plan.cases)
    assert {c.config.run_id for c in plan.cases} == {f"study-{c.id}" for c in plan.cases}
    # A fixed seed S with N seeds: S..S+N-1; a swept seed replaces the seeds.
    assert [c.params["seed"] for c in plan_study(StudySpec(fixed={"seed": 7}, seeds=2)).cases] == [
        7,
        8,
    ]
    swept = plan_study(StudySpec(sweep={"world.seed": [4, 9]}, seeds=5))
    assert swept.names == ("world.seed",) and swept.seed_key == "world.seed"


def test_the_digest_is_the_resolved_config_without_its_run_id() -> None:
    doc, name = scenario_document("paper")
    a = case_config(doc, name, {"world.beacon_period": 1}, run_id="a")
    b = case_config(doc, name, {"world.beacon_period": 1.0}, run_id="b")
    c = case_config(doc, name, {"world.beacon_period": 1, "seed": 1})
    assert config_digest(a) == config_digest(b) != config_digest(c)
    # A value given twice (1 and 1.0 alike) would be one run counted as two cases.
    with pytest.raises(StudyError, match=r"sweep world.beacon_period: 1.0 is given twice"):
        StudySpec(scenario="crossing", sweep={"world.beacon_period": [1, 1.0]})


# --------------------------------------------------------------------------- the study file


STUDY_TOML = """
scenario = "crossing"
seeds = [0, 3]
metrics = ["collisions", "beacons_lost"]
backend = "inproc"
jobs = 2

[set]
duration = 3
world.comm_range = 7.5

[sweep]
"channel.delay_s" = [0.0, 0.1]
[sweep.agent]
controller = ["safe", "consensus"]
"""


def test_the_study_file_reads_and_writes_back(tmp_path: Path) -> None:
    path = tmp_path / "study.toml"
    path.write_text(STUDY_TOML)
    spec = load_study_file(path)
    assert spec.scenario == "crossing" and spec.seeds == [0, 3] and spec.jobs == 2
    assert spec.fixed == {"duration": 3, "world.comm_range": 7.5, "backend": "inproc"}
    assert spec.sweep == {"channel.delay_s": [0.0, 0.1], "agent.controller": ["safe", "consensus"]}
    assert spec.plot_metrics == ("collisions", "beacons_lost")
    again = tmp_path / "again.toml"
    again.write_text(spec_to_toml(spec))
    assert load_study_file(again) == spec
    # Jobs not given stays not given (1 here, one per core on dask's local cluster).
    again.write_text(spec_to_toml(StudySpec(scenario="crossing", executor="dask")))
    assert "jobs" not in again.read_text() and load_study_file(again).jobs is None
    assert StudySpec().plot_metrics == STUDY_PLOTS
    # A scenario file next to the study file is found from there.
    (tmp_path / "mine.toml").write_text('name = "mine"\n[world]\nrobots = 4\n')
    path.write_text('scenario = "mine.toml"\n')
    assert load_study_file(path).scenario == str(tmp_path / "mine.toml")


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("sweeps = 1\n", r"unknown key\(s\) \['sweeps'\]"),
        ("[sweep]\nloss = 0.1\n", r"\[sweep\] loss: expected a non-empty list"),
        ("[sweep]\n'world.nope' = [1]\n", r"world.nope: no such key in \[world\]"),
        ("[set]\nduration = 'long'\n", "duration: expected a number"),
        ("metrics = ['speed']\n", "metrics: 'speed' is not a study column"),
        ("metrics = ['collisions', 'collisions']\n", "metrics: collisions is given twice"),
        ("executor = 'dask'\nscheduler = 3\n", "scheduler: expected an address"),
        ("jobs = 0\n", "jobs: must be >= 1"),
        ("seeds = 0\n", "seeds: must be >= 1"),
        ("scenario = \n", "invalid TOML"),
        ("case_figures = 'false'\n", "case_figures: expected true or false, got 'false'"),
        ("x = 3\n", "x: expected the name of a swept key, got 3"),
    ],
)
def test_a_bad_study_file_says_why(tmp_path: Path, text: str, match: str) -> None:
    path = tmp_path / "study.toml"
    path.write_text(text)
    with pytest.raises(StudyError, match=match):
        load_study_file(path)


def _args(*argv: str):
    from deploy.cli import build_parser

    return build_parser().parse_args(["study", *argv])


def test_a_flag_a_sweep_replaces_is_named(capsys: pytest.CaptureFixture[str]) -> None:
    from deploy.study import spec_from_args

    spec = spec_from_args(_args("--loss", "0.1", "--sweep", "channel.p=0,0.3"))
    assert spec.fixed == {} and spec.sweep == {"channel.p": [0, 0.3]}
    err = capsys.readouterr().err
    assert "swarm study: channel.p replaces loss: they set the same thing" in err
    spec_from_args(_args("--loss", "0.1", "--sweep", "channel.delay_s=0,0.3"))
    assert capsys.readouterr().err == ""


def test_flags_override_the_study_file(tmp_path: Path) -> None:
    from deploy.study import spec_from_args

    path = tmp_path / "study.toml"
    path.write_text(STUDY_TOML)
    args = _args(
        "--file", str(path), "--duration", "5", "--sweep", "controller=flooding", "--seeds", "2"
    )
    spec = spec_from_args(args)
    assert spec.fixed == {"world.comm_range": 7.5, "backend": "inproc", "duration": 5.0}
    assert spec.sweep == {"channel.delay_s": [0.0, 0.1], "controller": ["flooding"]}
    assert spec.seeds == 2 and spec.jobs == 2
    spec = spec_from_args(_args("--sweep", "loss=0,0.1", "--seeds", "0,4", "--executor", "local"))
    assert spec.seeds == [0, 4] and spec.sweep == {"loss": [0, 0.1]} and spec.fixed == {}
    with pytest.raises(StudyError, match="--run-id"):
        spec_from_args(_args("--run-id", "x"))
    # No --file and no --sweep: the study kept in the study directory, if there is one.
    (tmp_path / "kept").mkdir()
    (tmp_path / "kept" / "study.toml").write_text(spec_to_toml(load_study_file(path)))
    assert spec_from_args(_args(), tmp_path / "kept") == load_study_file(path)


# --------------------------------------------------------------------------- case directories


def _case_dir(root: Path, digest: str, rc: int | None, complete: bool | None) -> Path:
    root.mkdir(parents=True)
    (root / "case.json").write_text(json.dumps({"digest": digest, "returncode": rc, "error": "x"}))
    if complete is not None:
        (root / "metrics.json").write_text(json.dumps({"complete": complete}))
    return root


def test_a_case_is_finished_only_with_its_digest_exit_0_and_complete_metrics(
    tmp_path: Path,
) -> None:
    ok = _case_dir(tmp_path / "ok", "d1", 0, True)
    assert study_exec.is_finished(ok, "d1")
    assert not study_exec.is_finished(ok, "d2")  # another case's run
    assert not study_exec.is_finished(_case_dir(tmp_path / "e", "d1", 1, True), "d1")
    assert not study_exec.is_finished(_case_dir(tmp_path / "i", "d1", 0, False), "d1")
    assert not study_exec.is_finished(_case_dir(tmp_path / "m", "d1", 0, None), "d1")
    assert not study_exec.is_finished(tmp_path / "absent", "d1")
    status = study_exec.status
    assert status(None, None) == "not run"
    assert status({"returncode": 0}, {"complete": True}) == "ok"
    assert status({"returncode": 0}, {"complete": False}) == "incomplete"
    assert status({"returncode": 1}, None) == "exit 1"
    assert (
        status({"returncode": None, "error": "KilledWorker: w"}, None) == "error: KilledWorker: w"
    )


def test_attempts_are_renamed_into_place_and_leftovers_removed(tmp_path: Path) -> None:
    plan = plan_study(StudySpec(scenario="crossing", fixed={"duration": 1}))
    case = plan.cases[0]
    for rc in (1, 0):  # a failed attempt, then one that replaces it
        partial = study_exec._partial(tmp_path, case)
        (partial / "metrics.json").write_text(json.dumps({"complete": True}))
        outcome = study_exec.Outcome(rc, 1.0, "here", "local")
        status = study_exec._commit(tmp_path, case, partial, outcome)
        assert status == ("ok" if rc == 0 else "exit 1")
        assert not partial.exists()
    directory = study_exec.case_dir(tmp_path, case.id)
    manifest = json.loads((directory / "case.json").read_text())
    assert manifest["digest"] == case.digest and manifest["returncode"] == 0
    assert manifest["params"] == {"seed": "0"} and manifest["status"] == "ok"
    assert study_exec.is_finished(directory, case.digest)
    leftover = tmp_path / "cases" / f"{case.id}.partial-99999"
    leftover.mkdir()
    assert study_exec.clean_partials(tmp_path) == [leftover] and not leftover.exists()
    assert sorted(p.name for p in (tmp_path / "cases").iterdir()) == [case.id]


def test_a_worker_returns_the_run_but_not_its_secrets(tmp_path: Path) -> None:
    run = tmp_path / "run"
    for rel in ("metrics.json", "logs/world.log", "swarm.key", "keys/r0.key", "users", "a.cred"):
        (run / rel).parent.mkdir(parents=True, exist_ok=True)
        (run / rel).write_text(rel)
    assert sorted(study_exec._collect(run)) == ["logs/world.log", "metrics.json"]
    with pytest.raises(StudyError, match="outside its run directory"):
        study_exec._write_files(tmp_path / "p", {"../evil": b"x"})


def test_one_study_per_directory(tmp_path: Path) -> None:
    with (
        study_exec.study_lock(tmp_path),
        pytest.raises(StudyError, match="another"),
        study_exec.study_lock(tmp_path),
    ):
        pass
    with study_exec.study_lock(tmp_path):
        pass  # released


# --------------------------------------------------------------------------- aggregation


def test_describe_is_the_t_interval_by_hand() -> None:
    from scipy.stats import t

    for n in (2, 3, 5, 30):
        assert study_report.t_quantile(n) == pytest.approx(t.ppf(0.975, n - 1), rel=1e-12)
    stats = study_report.describe([1.0, 2.0, None, 4.0])
    assert stats.n == 3
    assert stats.mean == pytest.approx(7 / 3)
    s = math.sqrt(((1 - 7 / 3) ** 2 + (2 - 7 / 3) ** 2 + (4 - 7 / 3) ** 2) / 2)
    assert stats.std == pytest.approx(s) == pytest.approx(1.5275252316519468)
    half = 4.302652729749462 * s / math.sqrt(3)  # t_{0.975, 2}
    assert (stats.ci_low, stats.ci_high) == pytest.approx((7 / 3 - half, 7 / 3 + half))
    assert study_report.describe([5.0]) == study_report.Stats(5.0, None, 1, None, None)
    assert study_report.describe([None, None]) == study_report.Stats(None, None, 0, None, None)
    same = study_report.describe([2.0, 2.0, 2.0])
    assert (same.std, same.ci_low, same.ci_high) == (0.0, 2.0, 2.0)


def test_aggregate_one_row_per_combination_over_ok_cases() -> None:
    rows = [
        {"loss": "0", "seed": "0", "status": "ok", "collisions": 0, "convergence_time_s": 10.0},
        {"loss": "0", "seed": "1", "status": "ok", "collisions": 2, "convergence_time_s": 12.0},
        {"loss": "0.5", "seed": "0", "status": "ok", "collisions": 1, "convergence_time_s": None},
        {"loss": "0.5", "seed": "1", "status": "exit 1", "collisions": None},
    ]
    summary = study_report.aggregate(rows, ["loss"], ["collisions", "convergence_time_s"])
    assert [s["loss"] for s in summary] == ["0", "0.5"]
    first, second = summary
    assert (first["cases"], first["ok"], second["cases"], second["ok"]) == (2, 2, 2, 1)
    assert first["collisions_mean"] == 1.0 and first["collisions_n"] == 2
    assert first["collisions_std"] == pytest.approx(math.sqrt(2))
    half = 12.706204736174707 * math.sqrt(2) / math.sqrt(2)  # t_{0.975, 1}
    assert first["collisions_ci_high"] == pytest.approx(1 + half)
    assert first["convergence_time_s_mean"] == 11.0
    assert second["convergence_time_s_n"] == 0 and second["convergence_time_s_mean"] is None
    assert second["collisions_n"] == 1 and second["collisions_ci_low"] is None
    columns = study_report.summary_columns(["loss"], ["collisions"])
    assert columns == [
        "loss",
        "cases",
        "ok",
        "collisions_mean",
        "collisions_std",
        "collisions_n",
        "collisions_ci_low",
        "collisions_ci_high",
    ]


def test_seeds_that_change_nothing_are_named() -> None:
    """Two ok seeds with every metric (bar the wall-clock ones) the same: no replication."""
    from world.metric_table import STUDY_COLUMNS

    def row(loss: str, seed: str, **metrics: float) -> dict:
        return {"loss": loss, "seed": seed, "status": "ok", **metrics}

    rows = [
        row("0", "0", collisions=0, wall_total_s=1.0),
        row("0", "1", collisions=0, wall_total_s=2.0),  # the same but for the wall clock
        row("0.5", "0", collisions=0),
        row("0.5", "1", collisions=1),
        row("0.9", "0", collisions=0),  # one ok case: nothing to say
    ]
    summary = study_report.aggregate(rows, ["loss"], STUDY_COLUMNS)
    assert study_report.identical_groups(summary, ["loss"]) == ["loss=0"]
    assert study_report.identical_groups(
        study_report.aggregate(rows[:2], [], STUDY_COLUMNS), []
    ) == [""]


def test_report_md_links_the_plots_and_tabulates_the_summary(tmp_path: Path) -> None:
    summary = study_report.aggregate(
        [
            {"loss": "0", "status": "ok", "collisions": 1},
            {"loss": "0", "status": "ok", "collisions": 3},
            {"loss": "0.5", "status": "exit 1"},
        ],
        ["loss"],
        ["collisions"],
    )
    rep = study_report.ReportInput(
        title="Study: paper, loss",
        lines=["3 cases"],
        swept={"loss": ["0", "0.5"], "seed": ["0", "1"]},
        by=["loss"],
        metrics=["collisions"],
        summary=summary,
        plots=["plots/study_collisions.png"],
        failed=[("case 2 (loss=0.5 seed=0)", "exit 1", "cases/abc/swarm.log")],
    )
    text = study_report.write_report(tmp_path / "report.md", rep).read_text()
    assert text.startswith("# Study: paper, loss\n")
    assert "![collisions](plots/study_collisions.png)" in text
    assert "| `loss` | 0, 0.5 |" in text
    assert "| `loss` | cases | ok | collisions |" in text
    half = 12.706204736174707 * math.sqrt(2) / math.sqrt(2)
    assert f"| 0 | 2 | 2 | 2 ± {half:.2g} (n = 2) |" in text
    assert "| 0.5 | 1 | 0 | — (n = 0) |" in text
    assert "[summary.csv](summary.csv)" in text and "[cases.csv](cases.csv)" in text
    assert "- case 2 (loss=0.5 seed=0): exit 1 — [log](cases/abc/swarm.log)" in text


def test_plots_keep_ok_cases_and_take_several_group_keys(tmp_path: Path) -> None:
    table = tmp_path / "cases.csv"
    table.write_text(
        "case,loss,controller,delay,seed,status,collisions,convergence_time_s\n"
        "0,0,safe,0,0,ok,0,10\n1,0,safe,0,1,ok,1,11\n2,0.5,safe,0,0,ok,1,\n"
        "3,0.5,safe,0,1,exit 1,,\n4,0,consensus,0.1,0,ok,2,9\n5,0.5,consensus,0.1,0,ok,3,8\n"
    )
    paths = study_report.make_study_figures(
        table, tmp_path / "plots", x="loss", group=["controller", "delay"], metrics=["collisions"]
    )
    assert [p.name for p in paths] == ["study_collisions.png"]
    table.write_text("case,loss,seed,status,collisions\n0,0,0,exit 1,\n")
    with pytest.raises(ValueError, match="no case has status ok"):
        study_report.make_study_figures(table, tmp_path / "plots", x="loss")


# --------------------------------------------------------------------------- whole studies


def _swarm(args: list[str], timeout: float = 300.0) -> CliResult:
    return run_cli(args, timeout)


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


def _without_wall_clock(rows: list[dict[str, str]]) -> list[dict[str, str]]:
    return [{k: v for k, v in r.items() if k not in WALL_CLOCK_KEYS} for r in rows]


SMALL_STUDY = """
scenario = "paper"
seeds = 2
backend = "inproc"
metrics = ["collisions", "convergence_time_s", "mean_logical_degree"]

[set]
robots = 8
duration = 20

[sweep]
"world.beacon_period" = [0.5, 1]
"""


def test_a_study_runs_resumes_and_rebuilds_the_same_tables(tmp_path: Path) -> None:
    """A study file's study end to end, then `swarm study --out DIR` again: nothing
    reruns, the same CSVs, in under 20 % of the first wall time; a failed case and an
    attempt left behind are handled on the next start."""
    study = tmp_path / "study.toml"
    study.write_text(SMALL_STUDY)
    out = tmp_path / "out"
    t0 = time.perf_counter()
    first = _swarm(["study", "--file", str(study), "--out", str(out)])
    first_wall = time.perf_counter() - t0
    assert first.returncode == 0, first.stderr
    assert "4/4 cases (0 failed)" in first.stderr
    rows = _rows(out / "cases.csv")
    assert [r["world.beacon_period"] for r in rows] == ["0.5", "0.5", "1", "1"]
    assert [r["seed"] for r in rows] == ["0", "1", "0", "1"]
    assert all(r["status"] == "ok" for r in rows)
    assert list(rows[0]) == [
        "case",
        "world.beacon_period",
        "seed",
        "status",
        "run_dir",
        *list(STUDY_COLUMNS),
    ]
    for r in rows:
        config = json.loads((out / r["run_dir"] / "config.json").read_text())
        assert config["world"]["beacon_period"] == float(r["world.beacon_period"])
        assert config["world"]["seed"] == int(r["seed"]) and config["backend"] == "inproc"
    summary = _rows(out / "summary.csv")
    assert [(s["world.beacon_period"], s["cases"], s["ok"]) for s in summary] == [
        ("0.5", "2", "2"),
        ("1", "2", "2"),
    ]
    for s in summary:  # summary.csv is aggregate() of cases.csv
        mine = [r for r in rows if r["world.beacon_period"] == s["world.beacon_period"]]
        degrees = [float(r["mean_logical_degree"]) for r in mine]
        stats = study_report.describe(degrees)
        assert float(s["mean_logical_degree_mean"]) == pytest.approx(stats.mean)
        assert s["mean_logical_degree_n"] == "2"
        assert float(s["mean_logical_degree_ci_high"]) == pytest.approx(stats.ci_high)
    report = (out / "report.md").read_text()
    plots = sorted(p.name for p in (out / "plots").glob("*.png"))
    assert plots == [
        "study_collisions.png",
        "study_convergence_time_s.png",
        "study_mean_logical_degree.png",
    ]
    for name in plots:
        assert f"](plots/{name})" in report
    cases_csv, summary_csv = (out / "cases.csv").read_bytes(), (out / "summary.csv").read_bytes()

    t0 = time.perf_counter()
    again = _swarm(["study", "--out", str(out)])  # the study kept in out/study.toml
    again_wall = time.perf_counter() - t0
    assert again.returncode == 0, again.stderr
    assert "4 finished already, 0 to run" in again.stderr
    assert (out / "cases.csv").read_bytes() == cases_csv
    assert (out / "summary.csv").read_bytes() == summary_csv
    assert again_wall < 0.2 * first_wall, (again_wall, first_wall)

    # A failed case and an interrupted attempt: the next start reruns the one, drops the other.
    manifest = out / rows[2]["run_dir"] / "case.json"
    broken = json.loads(manifest.read_text())
    manifest.write_text(json.dumps({**broken, "returncode": 1}))
    (out / "cases" / "0123456789ab.partial-1").mkdir()
    assert _rows(out / "cases.csv")[2]["status"] == "ok"  # tables are rebuilt on a run only
    resumed = _swarm(["study", "--file", str(study), "--out", str(out)])
    assert resumed.returncode == 0, resumed.stderr
    assert "3 finished already, 1 to run" in resumed.stderr
    assert "case 2 world.beacon_period=1 seed=0: ok" in resumed.stderr
    assert not list((out / "cases").glob("*.partial-*"))
    assert _without_wall_clock(_rows(out / "cases.csv")) == _without_wall_clock(rows)


def test_a_changed_study_runs_only_its_new_cases(tmp_path: Path) -> None:
    out = tmp_path / "out"
    base = ["study", "--scenario", "crossing", "--backend", "inproc", "--duration", "2"]
    first = _swarm([*base, "--sweep", "loss=0,0.5", "--out", str(out)])
    assert first.returncode == 0, first.stderr
    more = _swarm([*base, "--sweep", "loss=0,0.5,0.9", "--out", str(out), "--quiet"])
    assert more.returncode == 0, more.stderr
    assert "2 finished already, 1 to run" in more.stderr
    rows = _rows(out / "cases.csv")
    assert [r["loss"] for r in rows] == ["0", "0.5", "0.9"] and {r["status"] for r in rows} == {
        "ok"
    }
    assert len(list((out / "cases").iterdir())) == 3


def test_bad_study_arguments_exit_2_naming_the_key(tmp_path: Path) -> None:
    nope = _swarm(["study", "--sweep", "world.nope=1", "--out", str(tmp_path / "a")])
    assert nope.returncode == 2 and r"world.nope: no such key in [world]" in nope.stderr
    bad = _swarm(["study", "--sweep", "world.beacon_period=abc", "--out", str(tmp_path / "b")])
    assert bad.returncode == 2
    assert "world.beacon_period: expected a number, got 'abc'" in bad.stderr
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def _processes_with(needles: list[str]) -> list[int]:
    """Processes whose command line (or title: `swarm run <run-id>`) has a needle."""
    pids = []
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        with contextlib.suppress(OSError):
            cmdline = (proc / "cmdline").read_bytes()
            if any(n.encode() in cmdline for n in needles):
                pids.append(int(proc.name))
    return pids


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_ctrl_c_keeps_the_finished_cases_and_stops_the_running_one(tmp_path: Path) -> None:
    out = tmp_path / "out"
    cmd = ["study", "--scenario", "paper", "--robots", "8"]
    cmd += ["--backend", "inproc", "--duration", "20", "--seeds", "6", "--out", str(out)]
    with cli_process(cmd) as proc:

        def finished() -> bool:
            cases = (out / "cases").glob("*/case.json")
            return any(".partial-" not in p.parent.name for p in cases) or proc.poll() is not None

        wait_for(finished, 120, "a finished case")
        proc.send_signal(signal.SIGINT)
        _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, stderr
    assert "interrupted; finished cases are kept" in stderr
    rows = _rows(out / "cases.csv")
    finished = [r for r in rows if r["status"] == "ok"]
    assert 1 <= len(finished) < 6 and {r["status"] for r in rows} <= {"ok", "not run"}
    assert not list((out / "cases").glob("*.partial-*"))
    # No case's run is left (a run retitles itself `swarm run study-<id>`).
    needles = [str(out)] + [f"study-{r['run_dir'].split('/')[-1]}" for r in rows]
    wait_for(lambda: not _processes_with(needles), 10, "no process of the study left")
    resumed = _swarm(["study", "--out", str(out), "--quiet"])
    assert resumed.returncode == 0, resumed.stderr
    assert f"{len(finished)} finished already, {6 - len(finished)} to run" in resumed.stderr
    assert {r["status"] for r in _rows(out / "cases.csv")} == {"ok"}


# --------------------------------------------------------------------------- Dask on loopback


@contextlib.contextmanager
def _started(cmd: list[str], log: Path) -> Iterator[subprocess.Popen]:
    """A child in its own process group, killed with its group at the end."""
    with open(log, "wb") as fh:
        proc = subprocess.Popen(cmd, stdout=fh, stderr=fh, start_new_session=True, cwd=REPO)
    try:
        yield proc
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)


@contextlib.contextmanager
def _dask_cluster(tmp_path: Path, workers: int, nanny: bool = True) -> Iterator[str]:
    """`dask scheduler` and `dask worker`s on 127.0.0.1 as real processes; the
    scheduler's address once every worker has joined."""
    pytest.importorskip("distributed", reason="dask.distributed is not installed")
    from distributed import Client

    sched_file = tmp_path / "scheduler.json"
    dask = [sys.executable, "-m", "dask"]
    with contextlib.ExitStack() as stack:
        sched = stack.enter_context(
            _started(
                [
                    *dask,
                    "scheduler",
                    "--host",
                    "127.0.0.1",
                    "--port",
                    "0",
                    "--no-dashboard",
                    "--scheduler-file",
                    str(sched_file),
                ],
                tmp_path / "scheduler.log",
            )
        )

        def ready() -> bool:
            assert sched.poll() is None, (tmp_path / "scheduler.log").read_text()
            return sched_file.is_file() and bool(sched_file.read_text().strip())

        wait_for(ready, 60, "the dask scheduler's address")
        address = json.loads(sched_file.read_text())["address"]
        for i in range(workers):
            stack.enter_context(
                _started(
                    [*dask, "worker", address, "--nthreads", "1", "--no-dashboard"]
                    + ["--nworkers", "1", "--name", f"w{i}"]
                    + ([] if nanny else ["--no-nanny"]),
                    tmp_path / f"worker{i}.log",
                )
            )
        with Client(address, timeout="30s") as client:
            client.wait_for_workers(workers, timeout=120)
        yield address


@pytest.mark.integration
def test_a_study_on_a_dask_cluster(tmp_path: Path) -> None:
    out = tmp_path / "out"
    with _dask_cluster(tmp_path, workers=1) as address:
        res = _swarm(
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
                "--executor",
                "dask",
                "--scheduler",
                address,
                "--jobs",
                "2",
                "--out",
                str(out),
            ],
            timeout=300,
        )
    assert res.returncode == 0, res.stderr
    assert "2/2 cases (0 failed)" in res.stderr
    assert f"jobs = 2 is not used: the workers of the cluster at {address}" in res.stderr
    rows = _rows(out / "cases.csv")
    assert [r["status"] for r in rows] == ["ok", "ok"]
    lost = {r["loss"]: int(r["beacons_lost"]) for r in rows}
    assert lost["0"] == 0 < lost["0.5"]
    for r in rows:
        directory = out / r["run_dir"]
        manifest = json.loads((directory / "case.json").read_text())
        assert manifest["executor"] == "dask" and manifest["returncode"] == 0
        for name in ("config.json", "metrics.json", "trajectory.npz", "swarm.log"):
            assert (directory / name).is_file(), name
        assert not (directory / "swarm.key").exists()
    assert (out / "report.md").is_file() and (out / "summary.csv").is_file()
    # The same cases run here give the same metrics (the seed fixes everything).
    local = _swarm(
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
            "--out",
            str(tmp_path / "local"),
        ],
    )
    assert local.returncode == 0, local.stderr
    assert _without_wall_clock(_rows(tmp_path / "local" / "cases.csv")) == _without_wall_clock(rows)


def _processing(address: str) -> dict[str, list[str]]:
    from distributed import Client

    with Client(address, timeout="30s") as client:
        return {w: list(keys) for w, keys in client.processing().items()}


@pytest.mark.integration
def test_a_lost_workers_case_runs_on_another(tmp_path: Path) -> None:
    """Two workers (no nanny), one killed while it runs a case: the scheduler gives the
    case to the other and the study completes."""
    from distributed import Client

    out = tmp_path / "out"
    with _dask_cluster(tmp_path, workers=2, nanny=False) as address:
        cmd = ["study", "--scenario", "paper"]
        cmd += ["--robots", "8", "--backend", "inproc", "--duration", "30", "--seeds", "2"]
        cmd += ["--executor", "dask", "--scheduler", address, "--out", str(out)]
        with cli_process(cmd) as proc:
            busy: dict[str, list[str]] = {}

            def running() -> bool:
                busy.update({w: k for w, k in _processing(address).items() if k})
                return len(busy) == 2 or proc.poll() is not None

            wait_for(running, 120, "both workers running a case")
            victim = sorted(busy)[0]
            with Client(address, timeout="30s") as client:
                pid = client.run(os.getpid, workers=[victim])[victim]
            os.kill(pid, signal.SIGKILL)
            _, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 0, stderr
    rows = _rows(out / "cases.csv")
    assert [r["status"] for r in rows] == ["ok", "ok"]
    # The victim's case ran again on the other worker, after that worker's own case.
    lost = busy[victim][0].split("-")[2]  # swarm-case-<id>-<token>
    other = next(r["run_dir"] for r in rows if not r["run_dir"].endswith(lost))
    finished = {d: (out / d / "case.json").stat().st_mtime for d in (f"cases/{lost}", other)}
    assert finished[f"cases/{lost}"] > finished[other]


@pytest.mark.integration
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_ctrl_c_stops_the_cases_running_on_the_cluster(tmp_path: Path) -> None:
    out = tmp_path / "out"
    with _dask_cluster(tmp_path, workers=1) as address:
        cmd = ["study", "--scenario", "paper"]
        cmd += ["--robots", "10", "--backend", "inproc", "--duration", "300", "--seeds", "2"]
        cmd += ["--executor", "dask", "--scheduler", address, "--out", str(out)]
        with cli_process(cmd) as proc:
            fixed = {"robots": 10, "backend": "inproc", "duration": 300}
            plan = plan_study(StudySpec(scenario="paper", fixed=fixed, seeds=2))
            runs = [f"swarm run {c.config.run_id}" for c in plan.cases]  # retitled runs
            wait_for(lambda: _processes_with(runs) or proc.poll() is not None, 120, "a run")
            proc.send_signal(signal.SIGINT)
            _, stderr = proc.communicate(timeout=60)
        assert proc.returncode == 130, stderr
        wait_for(lambda: not _processes_with(runs), 30, "the worker's run to stop")
    assert {r["status"] for r in _rows(out / "cases.csv")} == {"not run"}


@pytest.mark.integration
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_a_study_killed_outright_leaves_no_run_on_the_cluster(tmp_path: Path) -> None:
    """kill -9 of the study's process group while a worker runs its case: the
    scheduler cancels the dead client's task and the worker ends its run (it would
    otherwise hold the worker's thread until the run's end, minutes for 3000 s simulated here)."""
    out = tmp_path / "out"
    with _dask_cluster(tmp_path, workers=1) as address:
        cmd = ["study", "--scenario", "paper"]
        cmd += ["--robots", "10", "--backend", "inproc", "--duration", "3000", "--seeds", "2"]
        cmd += ["--executor", "dask", "--scheduler", address, "--out", str(out), "--quiet"]
        with cli_process(cmd, capture=False) as proc:
            fixed = {"robots": 10, "backend": "inproc", "duration": 3000}
            plan = plan_study(StudySpec(scenario="paper", fixed=fixed, seeds=2))
            runs = [f"swarm run {c.config.run_id}" for c in plan.cases]  # retitled runs
            wait_for(lambda: _processes_with(runs) or proc.poll() is not None, 120, "a run")
            assert proc.poll() is None
            os.killpg(proc.pid, signal.SIGKILL)  # kill -9 of the study's whole group
            proc.wait(timeout=30)
        wait_for(lambda: not _processes_with(runs), 60, "the worker's run to stop")
        assert not any(_processing(address).values())  # nothing of it is left to run


def test_a_result_that_is_not_a_run_directory_is_that_cases_error(tmp_path: Path) -> None:
    plan = plan_study(StudySpec(scenario="crossing", fixed={"duration": 1}))
    case = plan.cases[0]

    class Future:
        def result(self) -> dict:
            files = {"metrics.json": b"{}", "../evil": b"x"}
            return {"returncode": 0, "wall_s": 1.0, "host": "w", "files": files}

    status = study_exec._store_dask_result(tmp_path, case, Future())
    assert status.startswith("error: StudyError: a worker returned a file outside"), status
    assert not (tmp_path / "cases" / "evil").exists() and not (tmp_path / "evil").exists()
    directory = study_exec.case_dir(tmp_path, case.id)
    assert sorted(p.name for p in directory.iterdir()) == ["case.json", "config.json", "swarm.log"]
    assert not list((tmp_path / "cases").glob("*.partial-*"))


@pytest.mark.integration
def test_a_lost_scheduler_fails_the_cases_in_one_line_each(tmp_path: Path) -> None:
    """The scheduler killed while a worker runs a case: every case is recorded as
    `error: …` on one line, the study exits 1 and prints no traceback."""
    from distributed import Client

    out = tmp_path / "out"
    with _dask_cluster(tmp_path, workers=1) as address:
        with Client(address, timeout="30s") as client:
            scheduler_pid = client.run_on_scheduler(os.getpid)
        cmd = ["study", "--scenario", "paper"]
        cmd += ["--robots", "10", "--backend", "inproc", "--duration", "300", "--seeds", "2"]
        cmd += ["--executor", "dask", "--scheduler", address, "--out", str(out), "--quiet"]
        with cli_process(cmd) as proc:
            wait_for(
                lambda: any(_processing(address).values()) or proc.poll() is not None,
                120,
                "a case running",
            )
            os.kill(scheduler_pid, signal.SIGKILL)
            _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 1, stderr
    assert "Traceback" not in stderr, stderr
    rows = _rows(out / "cases.csv")
    assert [r["status"].split(":")[0] for r in rows] == ["error", "error"], rows
    assert all("\n" not in r["status"] for r in rows)
    assert "2 of 2 case(s) failed" in stderr
    assert rows[0]["status"] in (out / "report.md").read_text()


def test_a_study_directory_that_is_not_one_is_named_before_anything_runs(
    tmp_path: Path,
) -> None:
    """`--out DIR` alone continues the study in DIR: a mistyped DIR is an error (it ran
    the default scenario's 30-robot case under that name); and a run's directory is not
    a study's (the study's files went in among the run's)."""
    typo = tmp_path / "nosuchstudy"
    res = run_cli(["study", "--out", str(typo)], timeout=120)
    assert res.returncode == 2, res.stderr
    assert f"--out {typo}: no study to continue there" in res.stderr, res.stderr
    assert not typo.exists()
    run = tmp_path / "a-run"
    run.mkdir()
    (run / "metrics.json").write_text("{}")
    sweep = ["--sweep", "seed=0", "--backend", "inproc", "--duration", "1"]
    res = run_cli(["study", *sweep, "--out", str(run)], timeout=120)
    assert res.returncode == 2, res.stderr
    assert "holds a run (metrics.json); a study needs its own" in res.stderr, res.stderr
    assert sorted(p.name for p in run.iterdir()) == ["metrics.json"]
