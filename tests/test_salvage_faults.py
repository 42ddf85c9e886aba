"""A run that did not complete still says which faults it had (docs/faults.md).

A recording without the world's summary has no fault keys: `swarm report` and the
launcher's salvage replay them from events.jsonl (deploy.report.fault_metrics, through
world.faults.FaultRecord). A run that recorded nothing at all (it failed or was stopped
while starting) still leaves a metrics.json that says it is incomplete and why.

The run directories come from a real in-process run; the world's recording is then cut
(no summary, as a killed world leaves it) and fault lines are written to events.jsonl
with the world's own EventLog and the fields world/runtime.py logs.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from deploy.config import SwarmConfig, config_from_json
from deploy.report import read_recording, rebuild, salvage
from deploy.rundir import summary_table
from deploy.ui import summary_renderable
from tests.integration_util import processes_mentioning, run_cli
from world.core import setup_from_config
from world.faults import FaultRecord
from world.metric_table import NOT_RECORDED, SUMMARY_ROWS, metric
from world.recorder import EventLog
from world.recording import RECORDING_NAME, Recording

#: the fault keys no event records: a replayed run leaves them out
UNKNOWN = ("beacons_lost_in_transport", "bad_messages_by_reason")


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A complete 4-robot, 2 s in-process run (20 ticks of 0.1 s)."""
    out = tmp_path_factory.mktemp("inproc") / "run"
    args = ["run", "--backend", "inproc", "--robots", "4", "--duration", "2"]
    res = run_cli([*args, "--no-figures", "--quiet", "--out", str(out)], timeout=120.0)
    assert res.returncode == 0, res.stderr[-3000:]
    return out


def _config(run_dir: Path) -> SwarmConfig:
    return config_from_json((run_dir / "config.json").read_text())


def _cut(recorded: Path, out: Path, ticks: int | None = None) -> Path:
    """What a world killed after ``ticks`` ticks (all: None) leaves in ``out``: its
    config, a recording without the final sample or the summary, no metrics.json and
    an events.jsonl without the "end" line."""
    out.mkdir()
    shutil.copy(recorded / "config.json", out)
    c = read_recording(recorded / RECORDING_NAME)
    with Recording(out / RECORDING_NAME, c.config_json, setup_from_config(_config(out))) as rec:
        for tick in c.ticks[:ticks]:
            rec.on_tick(tick)
    lines = (recorded / "events.jsonl").read_text().splitlines(keepends=True)
    (out / "events.jsonl").write_text("".join(s for s in lines if '"kind": "end"' not in s))
    return out


def _row(table: str, label: str) -> str:
    """The value of the summary row ``label``."""
    (line,) = [s for s in table.splitlines() if s.strip().startswith(label + "  ")]
    return line.split()[-1]


def _shown(metrics: dict[str, object]) -> dict[str, str]:
    """The summary's text of each row (the title, unindented) as `swarm run` prints it
    on a terminal (deploy.ui.summary_renderable)."""
    table = summary_renderable(metrics)
    labels, values = (list(col.cells) for col in table.columns)
    return {str(k).strip(): str(v) for k, v in zip(labels, values, strict=True)}


def _log_agent_faults(path: Path) -> None:
    """Two agent failures and a restart, as world/runtime.py logs them."""
    with EventLog(path) as ev:
        # The supervisor reaped robot 2's agent (WorldRuntime._on_agent_exit, which
        # fails the robot with that status).
        ev.log(
            0.5,
            "agent_exit",
            robot=2,
            tick=5,
            status=-9,
            reason="killed by SIGKILL",
            restarting=False,
        )
        ev.log(0.5, "agent_failed", robot=2, tick=5, reason="agent process killed by SIGKILL")
        # Robot 1's token vanished first; its exit came later, then a fresh agent.
        ev.log(0.8, "agent_failed", robot=1, tick=8, reason="liveliness token lost")
        ev.log(
            0.9, "agent_exit", robot=1, tick=9, status=3, reason="exit status 3", restarting=True
        )
        ev.log(1.2, "agent_restarted", robot=1, tick=12)


def test_a_salvaged_run_has_its_agent_faults(recorded: Path, tmp_path: Path) -> None:
    run = _cut(recorded, tmp_path / "cut")
    _log_agent_faults(run / "events.jsonl")
    m = salvage(run, "world died", figures=False)
    assert m is not None and m["complete"] is False and m["incomplete_reason"] == "world died"
    assert json.loads((run / "metrics.json").read_text()) == m
    assert m["agents_failed"] == 2 and m["agent_restarts"] == 1 and m["degraded"] is True
    assert m["agent_failures"] == [
        {
            "robot": 2,
            "t": 0.5,
            "tick": 5,
            "reason": "agent process killed by SIGKILL",
            "status": -9,
        },
        {
            "robot": 1,
            "t": 0.8,
            "tick": 8,
            "reason": "liveliness token lost; agent process exit status 3",
            "status": 3,
        },
    ]
    assert (m["transport_outages"], m["transport_outage_s"]) == (0, 0.0)
    # Every key FaultRecord.metrics gives, but what no event records.
    assert set(FaultRecord(4).metrics(0.0)) - set(m) == {"beacons_lost_in_transport"}
    assert not set(UNKNOWN) & set(m)
    table = summary_table(m)
    assert table.splitlines()[0].split()[1:] == ["INCOMPLETE:", "world", "died"]
    assert _row(table, "agent failures") == "2" and _row(table, "agent restarts") == "1"
    assert _row(table, "transport outages") == "0"
    shown = _shown(m)
    assert shown["agent failures"] == "2" and shown["bad messages dropped"] == NOT_RECORDED
    assert shown["beacons lost in transport"] == NOT_RECORDED  # unknown, not 0
    # The plain summary (a pipe, CI) says the same as the terminal's table.
    for label in ("beacons lost in transport", "bad messages dropped"):
        (line,) = [s for s in table.splitlines() if s.strip().startswith(label + "  ")]
        assert line.split("  ")[-1].strip() == NOT_RECORDED, line
    assert shown["convergence time (s)"] == metric("convergence_time_s").format(
        m["convergence_time_s"]
    )  # computed up to the last recorded tick: "not converged" only if it is null

    # A whole recording keeps the world's own word, whatever events.jsonl says.
    whole = tmp_path / "whole"
    shutil.copytree(recorded, whole)
    _log_agent_faults(whole / "events.jsonl")
    m = rebuild(whole, figures=False)
    assert m == {**json.loads((recorded / "metrics.json").read_text()), **m}
    assert m["agents_failed"] == 0 and m["beacons_lost_in_transport"] == 0


def test_a_salvaged_run_has_its_outages(recorded: Path, tmp_path: Path) -> None:
    run = _cut(recorded, tmp_path / "cut", ticks=15)  # the last tick: t = 1.4 s
    with EventLog(run / "events.jsonl") as ev:
        ev.log(0.3, "transport_outage", tick=3)
        ev.log(0.3, "transport_restored", tick=3, outage_s=1.25)  # wall s (sim clock)
        ev.log(1.0, "transport_outage", tick=10)  # still out when the world died
    m = salvage(run, "outage timeout", figures=False)
    assert m is not None and m["complete"] is False and m["duration_s"] == pytest.approx(1.5)
    assert m["transport_outages"] == 2 and m["degraded"] is True
    # The open outage counts up to the last tick recorded.
    assert m["transport_outage_s"] == pytest.approx(1.25 + 0.4)
    assert (m["agents_failed"], m["agent_failures"], m["agent_restarts"]) == (0, [], 0)
    assert _row(summary_table(m), "total outage (s)") == "1.65"
    # ... or to the last event, when that is later.
    with EventLog(run / "events.jsonl") as ev:
        ev.log(1.7, "end", ok=False, reason="RunAborted: the router is not back")
    m = salvage(run, "outage timeout", figures=False)
    assert m is not None and m["transport_outage_s"] == pytest.approx(1.25 + 0.7)


def test_an_outage_open_at_the_end_is_timed_in_wall_seconds_when_logged() -> None:
    """The world logs wall_s (since the first tick) on a transport_outage and on its
    end: an outage still open at the end lasts from one to the other, as the world
    itself would have counted it (under the sim clock t stands still meanwhile)."""
    from deploy.report import fault_metrics

    events = [
        {"t": 2.0, "kind": "transport_outage", "tick": 20, "wall_s": 4.0},
        {"t": 2.0, "kind": "end", "ok": False, "reason": "RunAborted: …", "wall_s": 34.5},
    ]
    m = fault_metrics(events, 4, t_end=2.0)
    assert (m["transport_outages"], m["degraded"]) == (1, True)
    assert m["transport_outage_s"] == pytest.approx(30.5)
    # Without the wall times: simulated seconds, as before (0 here: t stood still).
    bare = [{k: v for k, v in e.items() if k != "wall_s"} for e in events]
    assert fault_metrics(bare, 4, t_end=2.0)["transport_outage_s"] == 0.0


def test_fault_replay_skips_what_does_not_fit() -> None:
    from deploy.report import fault_metrics

    events = [
        {"t": 0.1, "kind": "agent_failed", "robot": 9, "tick": 1, "reason": "x"},  # 4 robots
        {"t": 0.2, "kind": "agent_failed", "robot": 1, "tick": 2},  # no reason
        {"kind": "agent_restarted", "robot": 1},  # no time
        {"t": 0.3, "kind": "agent_exit", "robot": 0, "status": "?"},
        {"t": 0.4, "kind": "transport_restored", "tick": 4, "outage_s": 1.0},  # none began
        {"t": 0.5, "kind": "agent_exit", "robot": 3, "tick": 5, "status": 3},  # nothing failed
        {
            "t": 0.6,
            "kind": "agent_failed",
            "robot": 3,
            "tick": 6,
            "reason": "missed 3 consecutive deadlines",
        },
    ]
    m = fault_metrics(events, 4)
    (failure,) = m["agent_failures"]
    assert failure == {
        "robot": 3,
        "t": 0.6,
        "tick": 6,
        "status": None,
        "reason": "missed 3 consecutive deadlines",
    }
    assert (m["agents_failed"], m["agent_restarts"], m["transport_outages"]) == (1, 0, 0)
    nothing = FaultRecord(4).metrics(0.0)
    del nothing["beacons_lost_in_transport"]
    assert fault_metrics([], 4) == nothing


def test_nothing_recorded_still_leaves_metrics(
    recorded: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from deploy.rundir import write_partial_outputs

    cfg = _config(recorded)
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(cfg.to_json())
    reason = "agent-3 died: agent-3 exited with status 3 before the run finished"
    write_partial_outputs(cfg, run, reason, figures=False, quiet=False)
    m = json.loads((run / "metrics.json").read_text())
    assert m["complete"] is False and m["incomplete_reason"] == reason
    assert (m["robots"], m["ticks"], m["duration_s"]) == (4, 0, 0.0)
    assert "agents_failed" not in m  # no events.jsonl: the world never started
    out = capsys.readouterr()
    assert "nothing recorded" in out.err and "metrics.json" in out.err
    assert f"INCOMPLETE: {reason}" in out.out
    # Nothing was recorded: no row claims a value, nor that the swarm did not converge.
    shown = _shown(m)
    for row in SUMMARY_ROWS:
        if row.name not in m:
            assert shown[row.title] == NOT_RECORDED, row.name
    assert shown["agent failures"] == shown["convergence time (s)"] == NOT_RECORDED
    assert shown["robots"] == "4"

    # The world started and saw the agent die before the first tick.
    with EventLog(run / "events.jsonl") as ev:
        ev.log(
            0.0, "agent_exit", robot=3, tick=0, status=3, reason="exit status 3", restarting=False
        )
        ev.log(
            0.0,
            "agent_failed",
            robot=3,
            tick=0,
            reason="agent process exit status 3 before the run started",
        )
        ev.log(0.0, "end", ok=False, reason="RunAborted: the agent of robot 3 failed")
    write_partial_outputs(cfg, run, reason, figures=False, quiet=False)
    m = json.loads((run / "metrics.json").read_text())
    assert m["complete"] is False and m["degraded"] is True and m["agents_failed"] == 1
    (failure,) = m["agent_failures"]
    assert (failure["robot"], failure["tick"], failure["status"]) == (3, 0, 3)
    assert not set(UNKNOWN) & set(m)
    assert _row(capsys.readouterr().out, "agent failures") == "1"

    # Never raises: a run directory that is gone is reported, not fatal.
    write_partial_outputs(cfg, tmp_path / "gone", reason, figures=False, quiet=True)
    assert "metrics.json not written" in capsys.readouterr().err


def test_a_second_stop_signal_waits_for_the_partial_outputs(
    recorded: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A second Ctrl-C while a stopped run's outputs are written (here: SIGINT sent to
    this process from inside the salvage) waits for them: it used to leave no
    metrics.json, so that `swarm inject` took the run for one still going."""
    import os
    import signal

    import deploy.report
    from deploy.rundir import write_partial_outputs

    cfg = _config(recorded)
    run = tmp_path / "run"
    run.mkdir()

    def salvage(out: Path, reason: str, figures: bool = True) -> None:
        os.kill(os.getpid(), signal.SIGINT)  # handled before the next bytecode: mid-write
        return None  # nothing recorded: the unrecorded metrics are written next

    monkeypatch.setattr(deploy.report, "salvage", salvage)
    write_partial_outputs(cfg, run, "interrupted by SIGINT", figures=True, quiet=True)
    m = json.loads((run / "metrics.json").read_text())
    assert m["complete"] is False and m["incomplete_reason"] == "interrupted by SIGINT"
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # restored


def test_a_stop_signal_that_an_import_turned_into_another_error_still_stops_the_figures(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """SIGTERM while the figures import matplotlib: raised inside a C extension's
    initialisation, the interruption came out as `ImportError: initialization failed`,
    a traceback and status 1. It is the signal still: one line, its number returned."""
    import os
    import signal
    import time

    import deploy.figures
    from deploy.rundir import draw_figures
    from deploy.supervisor import Interrupted

    def drawing(_out: Path, jobs: int = 1) -> None:
        try:
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5.0)  # the handler raises before this ends
        except Interrupted:
            raise ImportError("initialization failed") from None

    monkeypatch.setattr(deploy.figures, "make_run_figures", drawing)
    assert draw_figures(tmp_path, "swarm run") == signal.SIGTERM
    err = capsys.readouterr().err
    assert "swarm run: interrupted by SIGTERM while drawing the figures" in err, err
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # restored

    def broken(_out: Path, jobs: int = 1) -> None:
        raise ImportError("no matplotlib")  # no signal: a real error, not hidden

    monkeypatch.setattr(deploy.figures, "make_run_figures", broken)
    with pytest.raises(ImportError, match="no matplotlib"):
        draw_figures(tmp_path, "swarm run")


def _run_inproc_interruptibly(cfg: SwarmConfig, out: Path) -> dict:
    """The in-process run as `swarm run` runs it: under deploy.rundir's stop signals."""
    import deploy.rundir

    with deploy.rundir._signals_interrupt():
        return deploy.rundir._run_inproc(cfg, out, None)


def test_a_stop_signal_that_an_extension_turned_into_another_error_stops_an_inproc_run(
    recorded: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """SIGTERM during an in-process run, raised inside a compiled extension that hands
    back another exception (seen in CI: status 1 instead of 143): it is the signal."""
    import os
    import signal
    import time

    import deploy.rundir
    from deploy.supervisor import Interrupted

    def running(*_args: object) -> dict:
        try:
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5.0)  # the handler raises before this ends
        except Interrupted:
            raise RuntimeError("panicked in the solver") from None
        return {}

    monkeypatch.setattr(deploy.rundir, "_run_inproc", running)
    with pytest.raises(Interrupted) as stopped:
        _run_inproc_interruptibly(_config(recorded), tmp_path)
    assert stopped.value.signum == signal.SIGTERM
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # restored

    def broken(*_args: object) -> dict:
        raise RuntimeError("a real error")  # no signal: not hidden

    monkeypatch.setattr(deploy.rundir, "_run_inproc", broken)
    with pytest.raises(RuntimeError, match="a real error"):
        _run_inproc_interruptibly(_config(recorded), tmp_path)


def test_json_infinity_and_nan_in_events_are_skipped(recorded: Path, tmp_path: Path) -> None:
    """json reads NaN and Infinity: a damaged events.jsonl with them had the replay
    raise OverflowError (int(Infinity)) out of the salvage and `swarm report`, or write
    a NaN failure time that metrics.json cannot hold. Such lines are skipped."""
    run = _cut(recorded, tmp_path / "cut", ticks=12)
    with (run / "events.jsonl").open("a") as fh:
        fh.write(
            '{"t": 0.5, "kind": "agent_failed", "robot": Infinity, "tick": 5, "reason": "x"}\n'
        )
        fh.write('{"t": NaN, "kind": "agent_failed", "robot": 1, "tick": 5, "reason": "x"}\n')
        fh.write('{"t": 0.7, "kind": "agent_failed", "robot": 2, "tick": 7, "reason": "ok"}\n')
    m = salvage(run, "world died", figures=False)
    assert m is not None and m["complete"] is False
    assert m["agents_failed"] == 1 and m["agent_failures"][0]["robot"] == 2
    assert json.loads((run / "metrics.json").read_text()) == m


def test_a_second_report_keeps_why_a_salvaged_run_ended(recorded: Path, tmp_path: Path) -> None:
    """The launcher's reason (the role that died) is what the recording cannot say: a
    later `swarm report` of the salvaged directory keeps it instead of replacing it with
    where the recording ends; a metrics.json of another run does not lend its reason."""
    run = _cut(recorded, tmp_path / "cut", ticks=12)
    reason = "world died: world exited with status -9 before the run finished"
    first = salvage(run, reason, figures=False)
    assert first is not None and first["incomplete_reason"] == reason
    again = rebuild(run, figures=False)
    assert again == first
    assert json.loads((run / "metrics.json").read_text())["incomplete_reason"] == reason

    other = json.loads((run / "metrics.json").read_text())
    (run / "metrics.json").write_text(json.dumps({**other, "duration_s": 9.9}))
    assert rebuild(run, figures=False)["incomplete_reason"].startswith("recording ends at t = 1.2")
    (run / "metrics.json").write_text('{"complete": fal')  # damaged: no reason to keep
    assert rebuild(run, figures=False)["incomplete_reason"].startswith("recording ends at")


@pytest.mark.integration
def test_an_agent_failing_the_start_under_fail_leaves_metrics(tmp_path: Path) -> None:
    """B end to end: agent 3 exits with status 3 before it is ready (LMST_SWARM_FAULT),
    the run fails under ``fail`` before anything is recorded, metrics.json says so."""
    run_id = "salvage-early-fail"
    out = tmp_path / "run"
    args = ["run", "--robots", "6", "--duration", "3", "--on-agent-failure", "fail"]
    res = run_cli(
        [*args, "--run-id", run_id, "--no-figures", "--out", str(out)],
        timeout=120.0,
        env={"LMST_SWARM_FAULT": "agent:3:start"},
    )
    assert res.returncode == 1, res.stderr[-3000:]
    assert "FAILED: agent-3 exited with status 3" in res.stderr
    m = json.loads((out / "metrics.json").read_text())
    assert m["complete"] is False and "agent-3" in m["incomplete_reason"]
    assert m["robots"] == 6
    # What the world saw of it, if it was up in time.
    assert all(f["robot"] == 3 for f in m.get("agent_failures", []))
    assert "INCOMPLETE: agent-3 exited with status 3" in res.stdout
    assert processes_mentioning(f"swarm agent {run_id}") == []


def test_the_status_line_of_a_run_whose_process_died_is_one_line() -> None:
    """metrics.json keeps the whole reason, a log's last lines with it; the summary's
    status line is its first line, pointing to the log."""
    from deploy.rundir import run_status

    reason = (
        "world died: world exited with status -9 before the run finished; last lines of "
        "/r/logs/world.log:\nINFO tick 40\nINFO tick 41"
    )
    status = run_status({"complete": False, "incomplete_reason": reason})
    assert status == (
        "INCOMPLETE: world died: world exited with status -9 before the run finished "
        "(see /r/logs/world.log)"
    )
    assert run_status({"complete": False, "incomplete_reason": "  "}) == (
        "INCOMPLETE: the run did not finish"
    )
    table = summary_table({"complete": False, "incomplete_reason": reason})
    assert "INFO tick" not in table
