"""`swarm study` under hostile input and failing cases: a failed case's reason in its
manifest, report.md and the study's last words; odd metrics.json values; studies too
big to plan; progress while the cases are resolved."""

from __future__ import annotations

import csv
import json
import os
import signal
import sys
from pathlib import Path

import pytest

from deploy import study, study_exec
from deploy.sweep import MAX_CASES, StudyError, StudySpec, load_study_file, plan_study
from tests.integration_util import cli_process, run_cli, wait_for


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


def _one_case_plan():
    return plan_study(StudySpec(scenario="paper", fixed={"duration": 1, "robots": 3}))


def test_a_failed_cases_reason_is_kept_with_its_final_directory(tmp_path: Path) -> None:
    plan = _one_case_plan()
    case = plan.cases[0]
    partial = study_exec._partial(tmp_path, case)
    (partial / study_exec.LOG).write_text(
        "2026-01-01 run swarm.supervisor WARNING: agent-0 exited\n"
        f"swarm run: FAILED: world: RunAborted: robot 2 failed (see {partial}/logs/world.log)\n"
        f"swarm run: partial results written to {partial} (0.3 s simulated, complete: false)\n"
    )
    status = study_exec._commit(tmp_path, case, partial, study_exec.Outcome(1, 1.0, "h", "local"))
    assert status == "exit 1"
    final = study_exec.case_dir(tmp_path, case.id)
    manifest = json.loads((final / study_exec.MANIFEST).read_text())
    assert manifest["reason"] == (
        f"swarm run: FAILED: world: RunAborted: robot 2 failed (see {final}/logs/world.log)"
    )
    rows, _ = study.write_outputs(tmp_path, plan)
    assert [r["status"] for r in rows] == ["exit 1"]
    report = (tmp_path / "report.md").read_text()
    assert "exit 1 (swarm run: FAILED: world: RunAborted: robot 2 failed (see" in report
    # The metrics' own reason comes first; an ok case has none.
    assert (
        study_exec.failure_reason(
            final,
            study_exec.Outcome(0, 1.0, "h", "local"),
            {"complete": False, "incomplete_reason": "x"},
        )
        == "x"
    )
    assert (
        study_exec.failure_reason(
            final, study_exec.Outcome(0, 1.0, "h", "local"), {"complete": True}
        )
        == ""
    )
    (final / study_exec.LOG).write_text(
        "Traceback (most recent call last):\n  File x\n"
        "numba.core.errors.TypingError: Failed in nopython mode\n"
        "NameError: name '_pairwise' is not defined\nDuring: Pass nopython_type_inference\n"
    )
    assert study_exec.failure_reason(final, study_exec.Outcome(1, 1.0, "h", "local"), None) == (
        "NameError: name '_pairwise' is not defined"
    )
    killed = study_exec.Outcome(-9, 1.0, "h", "local")
    assert study_exec.failure_reason(tmp_path / "nowhere", killed, None) == "killed by signal 9"


def test_a_metrics_value_that_is_not_a_number_is_missing_not_a_crash(tmp_path: Path) -> None:
    plan = _one_case_plan()
    case = plan.cases[0]
    partial = study_exec._partial(tmp_path, case)
    (partial / "metrics.json").write_text(
        '{"complete": true, "collisions": "lots", "beacons_sent": [1, 2], '
        '"min_separation_m": NaN, "observed_loss_rate": Infinity, "beacons_lost": 4, '
        '"deadline_misses": true}'
    )
    study_exec._commit(tmp_path, case, partial, study_exec.Outcome(0, 1.0, "h", "local"))
    study.write_outputs(tmp_path, plan)
    (row,) = _rows(tmp_path / "cases.csv")
    assert row["status"] == "ok" and row["beacons_lost"] == "4"
    for key in ("collisions", "beacons_sent", "min_separation_m", "observed_loss_rate"):
        assert row[key] == "", key
    assert row["deadline_misses"] == ""  # a bool where a count belongs
    (summary,) = _rows(tmp_path / "summary.csv")
    assert summary["collisions_n"] == "0" and summary["beacons_lost_n"] == "1"
    for name in ("cases.csv", "summary.csv", "report.md"):
        text = (tmp_path / name).read_text()
        assert "nan" not in text.lower().split(",") and "Infinity" not in text, name


def test_a_study_too_big_to_plan_is_refused_at_once() -> None:
    with pytest.raises(StudyError, match=f"seeds: at most {MAX_CASES}"):
        StudySpec(seeds=10**20)
    many = [round(0.001 * i, 3) for i in range(400)]
    with pytest.raises(
        StudyError,
        match=r"160000 cases \(400 channel.delay_s values × 400 loss values × 1 seed value\)",
    ):
        plan_study(StudySpec(sweep={"channel.delay_s": many, "loss": many}))


def test_resolving_many_cases_says_how_far_it_is(capsys: pytest.CaptureFixture[str]) -> None:
    t = [0.0]
    report = study._planning_progress(clock=lambda: t[0])
    report(1, 10)  # quick: nothing
    t[0] = study._PLAN_NOTICE_S + 0.1
    report(4, 10)
    report(5, 10)  # too soon after the last line
    t[0] = 2 * study._PLAN_NOTICE_S + 0.2
    report(10, 10)  # done: the study's own line follows
    assert capsys.readouterr().err == "swarm study: resolving the cases' configs: 4/10, 3 s\n"


FAILING_STUDY = """
scenario = "paper"
[set]
robots = 2
duration = 2
deadline = 0.000001
"faults.on_agent_failure" = "fail"
"faults.missed_deadlines" = 1
"""


def test_a_failing_case_fails_the_study_with_its_reason(tmp_path: Path) -> None:
    """A real run that fails (its agents cannot answer within 1 µs, one miss fails a
    robot, and the failure policy is fail): recorded as failed with the run's reason,
    exit status 1, named in report.md and on stderr."""
    out = tmp_path / "out"
    (tmp_path / "study.toml").write_text(FAILING_STUDY)
    res = run_cli(["study", "--file", str(tmp_path / "study.toml"), "--out", str(out)], 240)
    assert res.returncode == 1, res.stderr
    (row,) = _rows(out / "cases.csv")
    assert row["status"] == "exit 1", row
    manifest = json.loads((out / row["run_dir"] / study_exec.MANIFEST).read_text())
    assert "RunAborted: the agent of robot" in manifest["reason"], manifest
    assert "missed its deadline" in manifest["reason"], manifest  # one miss fails it
    assert ".partial-" not in manifest["reason"]
    assert "1 of 1 case(s) failed" in res.stderr
    assert f"case 0 exit 1: {manifest['reason']}" in res.stderr
    assert f"case 0 seed=0 [exit 1: {manifest['reason']}]: FAILED" in res.stderr  # progress
    assert f"exit 1 ({manifest['reason']})" in (out / "report.md").read_text()


def _processes(session: int | None = None) -> list[str]:
    """The command lines (titles) of the processes here, or of session ``session``
    only (a study started in its own session: its children, the local Dask cluster's
    worker processes among them; a case's run has a session of its own)."""
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
            cmdline = (stat.parent / "cmdline").read_bytes()
        except OSError:
            continue
        if session is None or int(fields[3]) == session:  # state ppid pgrp session
            found.append(cmdline.replace(b"\0", b" ").decode(errors="replace"))
    return found


@pytest.mark.integration
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_dask_without_a_scheduler_runs_on_a_local_cluster_and_closes_it(tmp_path: Path) -> None:
    pytest.importorskip("distributed", reason="dask.distributed is not installed")
    out = tmp_path / "out"
    argv = ["study", "--scenario", "crossing", "--backend", "inproc", "--duration", "2"]
    argv += ["--sweep", "loss=0,0.5", "--executor", "dask", "--out", str(out)]
    with cli_process(argv) as proc:
        _, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 0, stderr
    workers = study_exec.local_workers()
    assert "started a local Dask cluster on tcp://127.0.0.1:" in stderr
    assert f"{workers} worker process(es) × 1 thread" in stderr
    assert "distributed." not in stderr  # dask's own INFO lines are not the study's
    rows = _rows(out / "cases.csv")
    assert [r["status"] for r in rows] == ["ok", "ok"]
    for r in rows:
        manifest = json.loads((out / r["run_dir"] / study_exec.MANIFEST).read_text())
        assert manifest["executor"] == "dask"
    assert "scheduler" not in (out / "study.toml").read_text()  # resumed the same way
    # Neither the cluster's processes nor a case's run is left.
    runs = [f"swarm run study-{r['run_dir'].split('/')[-1]}" for r in rows]
    wait_for(
        lambda: not _processes(proc.pid) and not any(r in p for p in _processes() for r in runs),
        30,
        "no process of the study left",
    )


@pytest.mark.integration
def test_jobs_sets_the_workers_of_the_local_cluster() -> None:
    distributed = pytest.importorskip("distributed", reason="dask.distributed is not installed")
    said: list[str] = []
    with (
        study_exec._local_cluster(said.append, workers=1) as address,
        distributed.Client(address, timeout="30s") as client,
    ):
        workers = client.scheduler_info()["workers"]
        http = client.scheduler_info()["services"].get("dashboard")
    assert len(workers) == 1
    assert http is not None and http != 8787  # a free port: two studies do not collide
    assert said and "1 worker process(es) × 1 thread (--jobs)" in said[0]


def _band_heights(ax) -> dict[float, float]:
    """x -> the height of the confidence band there (fill_between's polygons)."""
    ys: dict[float, list[float]] = {}
    for coll in ax.collections:
        if type(coll).__name__ not in ("PolyCollection", "FillBetweenPolyCollection"):
            continue
        for path in coll.get_paths():
            for x, y in path.vertices:
                ys.setdefault(round(float(x), 9), []).append(float(y))
    return {x: max(v) - min(v) for x, v in ys.items()}


def test_a_mean_of_one_value_has_no_band_not_a_zero_width_one() -> None:
    from deploy import study_report

    # x = 0, 0.1 have intervals (3 seeds), 0.2 one value (its other seeds failed), 0.3 two.
    cases = {"": {0.0: [1.0, 3.0, 2.0], 0.1: [2.0, 4.0, 3.0], 0.2: [5.0], 0.3: [2.0, 4.0]}}
    axes = study_report._Axes("loss", True, [], False, "")
    fig = study_report._study_figure("collisions", axes, cases, "1–3 runs")
    ax = fig.axes[0]
    heights = _band_heights(ax)
    assert heights and all(h > 0 for h in heights.values()), heights  # no waist
    assert 0.2 not in heights and 0.3 not in heights  # no band to or from x = 0.2
    assert heights[0.0] > 0 and heights[0.1] > 0
    assert [t.get_text() for t in ax.texts] == ["n = 1"]
    assert "confidence band" in ax.get_title()
    # One seed everywhere: no interval anywhere, and the title says so.
    one = {"": {0.0: [1.0], 0.1: [2.0]}}
    ax = study_report._study_figure("collisions", axes, one, "1 run").axes[0]
    assert _band_heights(ax) == {}
    assert "no confidence interval" in ax.get_title()
    assert list(ax.texts) == []  # the title says it once, not at every point


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_a_study_killed_outright_resumes_without_loss_or_duplicates(tmp_path: Path) -> None:
    """kill -9 of the study's process group once a case has finished, two running:
    their runs end with it (PR_SET_PDEATHSIG), the next start drops their attempts,
    keeps the finished case and runs the rest once each; the tables are those of a
    study that was never interrupted."""
    out = tmp_path / "out"
    argv = ["study", "--scenario", "paper", "--robots", "4", "--backend", "inproc"]
    argv += ["--duration", "2", "--seeds", "3", "--jobs", "2", "--out", str(out), "--quiet"]
    with cli_process(argv, capture=False) as proc:

        def one_finished() -> bool:
            done = [p for p in (out / "cases").glob("*/case.json") if ".partial-" not in str(p)]
            return bool(done) or proc.poll() is not None

        wait_for(one_finished, 120, "a finished case")
        assert proc.poll() is None, "the study ended before it could be killed"
        os.killpg(proc.pid, signal.SIGKILL)  # kill -9 of the study's whole group
        proc.wait(timeout=30)
    kept = {
        p.parent.name: p.stat().st_mtime_ns
        for p in (out / "cases").glob("*/case.json")
        if ".partial-" not in p.parent.name
    }
    assert kept
    plan = plan_study(
        StudySpec(
            scenario="paper", fixed={"robots": 4, "backend": "inproc", "duration": 2}, seeds=3
        )
    )
    runs = [f"swarm run {c.config.run_id}" for c in plan.cases]
    wait_for(lambda: not any(r in p for p in _processes() for r in runs), 30, "its runs to end")
    resumed = run_cli(argv, 240)
    assert resumed.returncode == 0, resumed.stderr
    assert f"{len(kept)} finished already, {3 - len(kept)} to run" in resumed.stderr
    rows = _rows(out / "cases.csv")
    assert [r["status"] for r in rows] == ["ok"] * 3
    assert sorted(r["run_dir"] for r in rows) == sorted(f"cases/{c.id}" for c in plan.cases)
    assert sorted(p.name for p in (out / "cases").iterdir()) == sorted(c.id for c in plan.cases)
    for name, mtime in kept.items():  # the finished cases were kept, not run again
        assert (out / "cases" / name / "case.json").stat().st_mtime_ns == mtime
    (summary,) = _rows(out / "summary.csv")
    assert summary["cases"] == summary["ok"] == "3" and summary["collisions_n"] == "3"


def test_no_plot_of_an_earlier_state_stays_when_nothing_is_ok(tmp_path: Path) -> None:
    plan = _one_case_plan()
    plots = tmp_path / "plots"
    plots.mkdir(parents=True)
    (plots / "study_collisions.png").write_bytes(b"an earlier study's")
    (plots / "index.json").write_text('{"digest": "x", "files": ["plots/study_collisions.png"]}')
    rows, drawn = study.write_outputs(tmp_path, plan)  # its one case has not run
    assert [r["status"] for r in rows] == ["not run"] and drawn == []
    assert list(plots.iterdir()) == []
    assert "study_collisions" not in (tmp_path / "report.md").read_text()


def test_an_empty_out_is_an_error(tmp_path: Path) -> None:
    res = run_cli(["study", "--out", "", "--duration", "1"], 60)
    assert res.returncode == 2
    assert res.stderr.strip().splitlines()[-1].startswith("swarm study: --out: an empty path")


def test_a_scenarios_warning_is_said_once_not_once_per_case(
    caplog: pytest.LogCaptureFixture,
) -> None:
    caplog.set_level("WARNING", logger="deploy.config")
    spec = StudySpec(scenario="lossy", fixed={"robots": 6, "duration": 2}, seeds=3)
    assert len(plan_study(spec).cases) == 3
    said = [r.getMessage() for r in caplog.records if r.name == "deploy.config"]
    assert any("is after the end of the run" in m for m in said), said
    assert len(said) == len(set(said)), said
    # The filter is gone afterwards: the next plan says them again, once.
    caplog.clear()
    plan_study(spec)
    assert sorted(r.getMessage() for r in caplog.records if r.name == "deploy.config") == sorted(
        said
    )


def test_the_kept_study_file_is_replaced_whole(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    kept = study.write_study_file(tmp_path, "seeds = 2\n")
    assert kept.read_text() == "seeds = 2\n"

    def killed(*_args: object) -> None:
        raise KeyboardInterrupt  # the study stopped between writing and renaming

    monkeypatch.setattr(study.os, "replace", killed)
    with pytest.raises(KeyboardInterrupt):
        study.write_study_file(tmp_path, "seeds = 3\n# ...")
    assert kept.read_text() == "seeds = 2\n"  # the study it had, whole
    assert sorted(p.name for p in tmp_path.iterdir()) == ["study.toml"]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
@pytest.mark.parametrize(
    "sig, background",
    [(signal.SIGTERM, False), (signal.SIGHUP, False), (signal.SIGTERM, True)],
)
def test_sigterm_stops_the_study_as_ctrl_c_does_and_tabulates_what_finished(
    tmp_path: Path, sig: signal.Signals, background: bool
) -> None:
    """`kill PID` (or `timeout`, a batch system's stop), or a closed terminal (SIGHUP),
    once a case has finished: the running case is stopped and dropped, the tables say
    ok / not run, exit 128 + the signal (it died at once before, leaving no cases.csv
    and its run to PR_SET_PDEATHSIG). Also for a study a script started with `&`, whose
    SIGINT is ignored (it ran on to its end and exited 0)."""
    out = tmp_path / "out"
    argv = ["study", "--scenario", "paper", "--robots", "4", "--backend", "inproc"]
    argv += ["--duration", "20", "--seeds", "3", "--out", str(out), "--quiet"]
    with cli_process(argv, ignore_sigint=background) as proc:

        def one_finished() -> bool:
            done = [p for p in (out / "cases").glob("*/case.json") if ".partial-" not in str(p)]
            return bool(done) or proc.poll() is not None

        wait_for(one_finished, 120, "a finished case")
        proc.send_signal(sig)
        _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 128 + sig, stderr
    assert "interrupted; finished cases are kept" in stderr
    statuses = [r["status"] for r in _rows(out / "cases.csv")]
    assert "ok" in statuses and "not run" in statuses and set(statuses) == {"ok", "not run"}
    assert not list((out / "cases").glob("*.partial-*"))


def test_a_local_cluster_that_cannot_start_is_a_study_error(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    distributed = pytest.importorskip("distributed")

    def refuse(**_kw: object) -> None:
        raise OSError("no port free")

    monkeypatch.setattr(distributed, "LocalCluster", refuse)
    with pytest.raises(StudyError, match=r"cannot start a local cluster \(no port free\)"):
        study_exec.run_dask([], tmp_path, StudySpec(executor="dask"), lambda *_: None)


def test_a_fixed_seed_with_a_list_of_seeds_is_an_error_not_ignored() -> None:
    with pytest.raises(StudyError, match=r"seed 7 with seeds \[0, 4\]: a fixed seed is where"):
        plan_study(StudySpec(fixed={"seed": 7}, seeds=[0, 4]))
    assert [c.params["seed"] for c in plan_study(StudySpec(fixed={"seed": 7}, seeds=2)).cases] == [
        7,
        8,
    ]


def test_a_scheduler_without_the_dask_executor_is_an_error(tmp_path: Path) -> None:
    """It was taken and ignored: the study ran here, and study.toml kept the address."""
    out = tmp_path / "out"
    args = ["study", "--out", str(out), "--robots", "2", "--duration", "1", "--seeds", "1"]
    res = run_cli([*args, "--scheduler", "tcp://127.0.0.1:1"], 60)
    assert res.returncode == 2
    assert "--scheduler: a Dask scheduler's address; give --executor dask too" in res.stderr
    assert not (out / "study.toml").exists()


def test_a_study_or_scenario_file_that_is_not_text_is_named(tmp_path: Path) -> None:
    binary = tmp_path / "bin.toml"
    binary.write_bytes(b"\xff\xfe\x00 seeds = 2")
    with pytest.raises(StudyError, match=f"study file {binary}: not a TOML file"):
        load_study_file(binary)
    with pytest.raises(StudyError, match=f"scenario {binary}: not a TOML file"):
        plan_study(StudySpec(scenario=str(binary)))
    res = run_cli(["study", "--out", str(tmp_path / "out"), "--file", str(binary)], 60)
    assert res.returncode == 2 and "Traceback" not in res.stderr, res.stderr
    assert (
        res.stderr.strip() == f"swarm study: study file {binary}: not a TOML file (not UTF-8 text)"
    )


def test_a_case_timeout_must_be_seconds_above_zero() -> None:
    for bad in (0, -1.0, float("inf"), float("nan"), True, "10"):
        with pytest.raises(StudyError, match="case_timeout_s: expected seconds > 0"):
            StudySpec(case_timeout_s=bad)  # type: ignore[arg-type]
    assert StudySpec(case_timeout_s=2).case_timeout_s == 2


@pytest.mark.integration
def test_a_case_over_its_time_limit_is_interrupted_and_recorded(tmp_path: Path) -> None:
    out = tmp_path / "out"
    # A 600 s run (a minute or more here) against a limit of 3 s.
    argv = ["study", "--scenario", "crossing", "--backend", "inproc", "--duration", "600"]
    argv += ["--seeds", "1", "--case-timeout", "3", "--out", str(out), "--quiet"]
    res = run_cli(argv, timeout=120)
    assert res.returncode == 1, res.stderr
    (row,) = _rows(out / "cases.csv")
    manifest = json.loads((out / row["run_dir"] / study_exec.MANIFEST).read_text())
    assert manifest["status"].startswith("exit "), manifest
    assert "timed out: still running after 3 s (--case-timeout)" in manifest["reason"]
    assert manifest["wall_s"] < 3 + 15 + 10  # the limit, the grace period, the exit
    assert "case_timeout_s = 3.0" in (out / "study.toml").read_text()  # resumed the same


@pytest.mark.integration
def test_a_dask_task_stops_a_case_over_its_time_limit() -> None:
    plan = plan_study(StudySpec(scenario="crossing", fixed={"duration": 600, "backend": "inproc"}))
    result = study_exec.run_case_on_worker(plan.cases[0].config.to_json(), False, None, 2.0)
    assert result["returncode"] != 0
    assert result["error"].startswith("timed out: still running after 2 s"), result["error"]
    assert result["wall_s"] < 2 + 15 + 10


@pytest.mark.parametrize("grouped", [False, True])
def test_a_full_disk_stops_the_study_in_one_line_and_tabulates_what_finished(
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
    grouped: bool,
) -> None:
    """ENOSPC while the cases run (from the cases' task group, or on its own): one line,
    exit 1, and the tables are still written (it was a 60-line ExceptionGroup traceback
    that left cases.csv as it was)."""
    from deploy.cli import main

    full = OSError(28, "No space left on device")

    def execute(*_args: object) -> None:
        raise ExceptionGroup("unhandled errors in a TaskGroup", [full]) if grouped else full

    monkeypatch.setattr(study, "_execute", execute)
    out = tmp_path / "out"
    argv = ["study", "--backend", "inproc", "--robots", "3", "--duration", "1", "--quiet"]
    assert main([*argv, "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert "swarm study: stopped: [Errno 28] No space left on device; finished cases" in err
    assert "Traceback" not in err
    assert [r["status"] for r in _rows(out / "cases.csv")] == ["not run"]


@pytest.mark.parametrize(
    "text",
    [
        '[sweep]\n"agent.controller" = ["safe"]\n[sweep.agent]\ncontroller = ["consensus"]\n',
        '[sweep.agent]\ncontroller = ["consensus"]\n[sweep]\n"agent.controller" = ["safe"]\n',
        '[set]\n"agent.controller" = "flooding"\n[set.agent]\ncontroller = "consensus"\n',
    ],
)
def test_a_key_given_twice_in_two_spellings_is_an_error(tmp_path: Path, text: str) -> None:
    """A quoted dotted key and a table for the same key: one of them was dropped in
    silence (the study ran only `consensus`)."""
    (tmp_path / "s.toml").write_text(text)
    with pytest.raises(StudyError, match=r"agent\.controller: given twice"):
        load_study_file(tmp_path / "s.toml")
