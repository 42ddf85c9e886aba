"""deploy/ui.py: the rich form on a terminal, today's plain lines elsewhere.

The terminal form is drawn on ``Console(file=StringIO(), force_terminal=True)``; the
plain form on a console whose stream is not a tty. No timing is asserted: the study's
clock is passed in.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import subprocess
import sys
from io import StringIO
from pathlib import Path
from typing import Any

import pytest
from rich.console import Console

from deploy.config import load_scenario
from deploy.rundir import run_status, summary_table
from deploy.ui import (
    RunProgress,
    StudyProgress,
    console_for,
    interactive,
    print_summary,
    status_text,
    summary_renderable,
)

REPO = Path(__file__).resolve().parents[1]
ANSI = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]")


def tty(width: int = 200) -> Console:
    return Console(file=StringIO(), force_terminal=True, width=width, color_system="standard")


def pipe() -> Console:
    """A console on a stream that is no tty, as deploy.ui makes it (FORCE_COLOR or not)."""
    return console_for(StringIO())


def text_of(console: Console) -> str:
    out = console.file
    assert isinstance(out, StringIO)
    return out.getvalue()


def metrics(**over: Any) -> dict[str, Any]:
    base = {
        "complete": True,
        "robots": 30,
        "duration_s": 60.0,
        "collisions": 0,
        "collisions_from_safe_starts": 0,
        "initial_unsafe_pairs": 0,
        "deadline_misses": 0,
        "agents_failed": 0,
        "agent_failures": [],
        "transport_outages": 0,
        "min_separation_m": 0.078,
        "convergence_time_s": None,
    }
    return {**base, **over}


# --------------------------------------------------------------------------- consoles


def test_a_pipe_is_no_terminal_even_with_force_color(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("FORCE_COLOR", "1")
    assert not interactive(console_for(StringIO()))
    assert interactive(tty())


# --------------------------------------------------------------------------- runs


def test_run_progress_on_a_terminal_shows_time_rate_and_counts() -> None:
    console = tty()
    with RunProgress(duration_s=60.0, console=console) as bar:
        bar(0, 120, 0.5)
        bar(60, 120, 3.0, 30.0, collisions=2, deadline_misses=1)
        plain = ANSI.sub("", text_of(console))
        assert "t 30.0/60.0 s" in plain
        assert "×10.0 " in plain
        assert "collisions 2" in plain and "misses 1" in plain
    assert "progress:" not in plain
    # Unsafe counts in red (bold), a zero in green.
    assert re.search(r"\x1b\[1;31mcollisions 2", text_of(console))
    assert re.search(r"\x1b\[32mcollisions 0|collisions —", text_of(console))


def test_run_progress_fits_an_80_column_terminal_on_one_line() -> None:
    """The bar of 40 columns, the elapsed time and long labels wrapped it over 3."""
    console = Console(file=StringIO(), force_terminal=True, width=80, color_system=None)
    with RunProgress(duration_s=600.0, console=console) as bar:
        bar(3000, 6000, 123.4, 300.0, collisions=12, deadline_misses=345)
    last = ANSI.sub("", text_of(console).split("\r")[-1]).strip("\n").splitlines()
    assert len(last) == 1 and "misses 345" in last[0] and "t 300.0/600.0 s" in last[0], last


def test_run_progress_without_sim_time_derives_it_from_the_ticks() -> None:
    console = tty()
    bar = RunProgress(duration_s=40.0, console=console)
    bar(20, 80, 2.0)
    bar.close()
    plain = ANSI.sub("", text_of(console))
    assert "t 10.0/40.0 s" in plain and "×5.0 " in plain
    assert "collisions —" in plain  # unknown (the launcher gave no counts), not 0


def test_run_progress_closes_at_the_end_and_draws_nothing_after() -> None:
    console = tty()
    bar = RunProgress(duration_s=10.0, console=console)
    bar(20, 20, 1.0, 10.0, collisions=0, deadline_misses=0)
    done = text_of(console)
    assert "100%" in ANSI.sub("", done)
    bar(20, 20, 1.5)
    bar.close()
    bar.close()
    assert text_of(console) == done


def test_run_progress_in_a_pipe_prints_todays_plain_lines() -> None:
    console = pipe()
    bar = RunProgress(duration_s=60.0, console=console)
    for k in range(0, 121, 5):
        bar(k, 120, k / 10, k / 2, collisions=1, deadline_misses=0)
    bar.close()
    lines = text_of(console).splitlines()
    assert lines[0] == "progress: 0% (tick 0/120, 0.0 s)"
    assert lines[-1] == "progress: 100% (tick 120/120, 12.0 s)"
    assert len(lines) == 11  # one per 10 %
    assert all(re.fullmatch(r"progress: \d+% \(tick \d+/120, [\d.]+ s\)", s) for s in lines)
    assert "\x1b" not in text_of(console)


def test_run_progress_disabled_prints_nothing() -> None:
    for console in (tty(), pipe()):
        bar = RunProgress(False, console=console)
        bar(5, 10, 1.0)
        bar(10, 10, 2.0)
        assert text_of(console) == ""


# --------------------------------------------------------------------------- studies


class FakeClock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def test_study_progress_plain_lines_count_cases_failures_and_eta() -> None:
    clock, console = FakeClock(), pipe()
    with StudyProgress(4, console=console, clock=clock) as study:
        assert study.eta_s is None
        for ok, label in ((True, "loss=0"), (False, "loss=0.5"), (True, "loss=0.9")):
            clock.now += 10.0
            study.case_done(ok, label)
        assert study.eta_s == pytest.approx(10.0)
    lines = text_of(console).splitlines()
    assert lines == [
        "[#######-----------------------] 1/4 cases (0 failed), 10 s, eta 30 s  (loss=0: ok)",
        "[###############---------------] 2/4 cases (1 failed), 20 s, eta 20 s  (loss=0.5: FAILED)",
        "[######################--------] 3/4 cases (1 failed), 30 s, eta 10 s  (loss=0.9: ok)",
    ]
    assert (study.done, study.failed) == (3, 1)


def test_study_progress_resumed_counts_only_new_cases_for_the_eta() -> None:
    clock = FakeClock()
    study = StudyProgress(10, done=6, failed=1, console=pipe(), clock=clock)
    clock.now += 5.0
    study.case_done(True)
    assert study.eta_s == pytest.approx(15.0)  # 3 left at 5 s a case
    assert "7/10 cases (1 failed)" in study.plain_line()


def test_study_progress_on_a_terminal() -> None:
    clock, console = FakeClock(), tty()
    with StudyProgress(3, console=console, clock=clock) as study:
        assert "0/3" in ANSI.sub("", text_of(console))  # shown before the first case ends
        clock.now += 1.0
        study.case_done(True)
        clock.now += 1.0
        study.case_done(False)
    plain = ANSI.sub("", text_of(console))
    assert "2/3" in plain and "1 failed" in plain
    assert "cases (" not in plain  # not the plain line
    assert re.search(r"\x1b\[1;31m1 failed", text_of(console))


@pytest.mark.parametrize(("total", "done", "failed"), [(-1, 0, 0), (3, 4, 0), (3, 1, 2)])
def test_study_progress_rejects_impossible_counts(total: int, done: int, failed: int) -> None:
    with pytest.raises(ValueError, match="failed <= done <= total"):
        StudyProgress(total, done=done, failed=failed, console=pipe())


# --------------------------------------------------------------------------- summary


def test_summary_in_a_pipe_is_the_plain_table() -> None:
    m = metrics(collisions=3)
    console = pipe()
    print_summary(m, console)
    assert text_of(console) == summary_table(m) + "\n"
    assert "\x1b" not in text_of(console)


def test_summary_on_a_terminal_colours_status_and_unsafe_rows() -> None:
    m = metrics(
        collisions=3,
        initial_unsafe_pairs=1,
        agents_failed=1,
        agent_failures=[{"robot": 4, "t": 2.0, "reason": "killed"}],
        authenticated=False,
    )
    console = tty()
    print_summary(m, console)
    out = text_of(console)
    plain = ANSI.sub("", out)
    assert plain.splitlines()[0].startswith(f"run: {run_status(m)}".split(";")[0])
    assert "DEGRADED" in plain and "INSECURE" in plain
    for row in ("collisions", "pairs that started unsafe", "deadline misses", "min gap"):
        assert row in plain
    assert re.search(r"\x1b\[1;33mDEGRADED", out)
    assert re.search(r"\x1b\[1;31mINSECURE", out)
    assert re.search(r"\x1b\[1;31m\s*3\s*\x1b\[0m", out)  # collisions 3 in red
    assert re.search(r"\x1b\[32m\s*0\s*\x1b\[0m", out)  # a clean count in green


def test_status_text_styles() -> None:
    complete = status_text("complete")
    assert [s.style for s in complete.spans] == ["bold green"]
    incomplete = status_text("INCOMPLETE: the world died")
    assert incomplete.spans[0].style == "bold red"
    table = summary_renderable(metrics(complete=False, incomplete_reason="x"))
    assert "INCOMPLETE" in str(table.title)


# --------------------------------------------------------------------------- wired in


def test_run_swarm_in_process_feeds_the_progress_and_prints_the_plain_summary(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from deploy.config import config_from_dict, resolve
    from deploy.rundir import run_swarm

    doc = {
        "name": "small",
        "world": {"robots": 3, "area": [4.0, 4.0], "seed": 1, "duration": 2.0},
    }
    cfg = dataclasses.replace(resolve(config_from_dict(doc)), backend="inproc")
    calls: list[tuple[tuple[Any, ...], dict[str, Any]]] = []
    rc = run_swarm(
        cfg,
        tmp_path / "run",
        figures=False,
        progress=lambda *a, **kw: calls.append((a, kw)),
    )
    assert rc == 0
    (k, total, wall, t_s), counts = calls[-1]
    assert k == total == cfg.world.ticks and wall > 0 and t_s == pytest.approx(2.0)
    assert counts == {"collisions": 0, "deadline_misses": 0}
    out = capsys.readouterr().out
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert summary_table(m) in out
    assert "\x1b" not in out


def test_swarm_run_piped_keeps_plain_progress_and_summary(tmp_path: Path) -> None:
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "deploy.cli",
            "run",
            *("--scenario", "head_on", "--backend", "inproc", "--duration", "4"),
            *("--no-figures", "--out", str(tmp_path / "run")),
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "FORCE_COLOR": "1"},
    )
    assert proc.returncode == 0, proc.stderr
    progress = [s for s in proc.stderr.splitlines() if s.startswith("progress:")]
    ticks = round(4 / load_scenario("head_on").world.control_period)
    assert progress and progress[-1].startswith(f"progress: 100% (tick {ticks}/{ticks},")
    assert "\x1b" not in proc.stderr and "\x1b" not in proc.stdout
    assert proc.stdout.splitlines()[0].split() == ["run", "complete"]
    assert "collisions" in proc.stdout


def test_a_closed_output_stream_does_not_fail_the_command() -> None:
    """`swarm run | head -1`, `| true`, `> /dev/full`: the progress, the summary and the
    last lines go nowhere, and the command goes on (it exited 1 with a BrokenPipeError
    traceback after a complete run)."""
    import os

    from deploy.ui import RunProgress, console_for, say

    read, write = os.pipe()
    os.close(read)  # nobody reads: every write is EPIPE (Python ignores SIGPIPE)
    stream = os.fdopen(write, "w")
    console = console_for(stream)
    progress = RunProgress(console=console, duration_s=1.0)
    progress(1, 10, 0.1)  # a decile line, into the closed pipe
    say("run directory: x", stream)
    stream.write("and later writes succeed, into /dev/null\n")
    stream.flush()
    assert os.readlink(f"/proc/self/fd/{stream.fileno()}") == os.devnull
    stream.close()
