"""`swarm compare`: two small in-process runs of `head_on`, safe against consensus,
side by side (the metric table's labels, units and formats, the differing rows
marked) and overlaid (spread, min gap, degree)."""

from __future__ import annotations

import json
import re
from io import StringIO
from pathlib import Path

import pytest
from rich.console import Console

from deploy import compare
from deploy.cli import main
from world.metric_table import SUMMARY_ROWS

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
FIGURES = ("spread.png", "min_gap.png", "degree.png")


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    from deploy.config import load_scenario, resolve, with_overrides
    from deploy.rundir import run_swarm

    root = tmp_path_factory.mktemp("runs")
    out = []
    for controller in ("safe", "consensus"):
        cfg = resolve(
            with_overrides(
                load_scenario("head_on"), duration=20.0, controller=controller, backend="inproc"
            )
        )
        assert run_swarm(cfg, root / controller, figures=False, quiet=True) == 0
        out.append(root / controller)
    return out[0], out[1]


def _row(lines: list[str], label: str) -> str:
    hits = [s for s in lines if s[2:].startswith(label + "  ")]
    assert len(hits) == 1, (label, hits)
    return hits[0]


def test_compare_prints_both_runs_and_writes_the_overlays(
    runs: tuple[Path, Path],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    safe, consensus = runs
    monkeypatch.chdir(tmp_path)  # the figures go to ./compare by default
    assert main(["compare", str(safe), str(consensus)]) == 0
    out = capsys.readouterr().out
    assert "\x1b" not in out  # stdout is no terminal: plain text
    lines = out.splitlines()
    assert lines[0].split() == ["metric", "safe", "consensus"]
    assert _row(lines, "controller").split() == ["*", "controller", "safe", "consensus"]
    assert _row(lines, "scenario").split() == ["scenario", "head_on", "head_on"]
    assert _row(lines, "run").split()[-2:] == ["complete", "complete"]
    metrics = [json.loads((run / "metrics.json").read_text()) for run in (safe, consensus)]
    for m in SUMMARY_ROWS:  # every summary row, its title and its format
        row = _row(lines, ("  " if m.indent else "") + m.title)
        texts = [m.format(x.get(m.name)) for x in metrics]
        assert re.split(r"\s{2,}", row[2:].strip()) == [m.title, *texts], m.name
        assert row.startswith("*") == (texts[0] != texts[1] and not m.wall_clock), m.name
    assert _row(lines, "safe-controller steps").startswith("*")  # consensus runs no program
    for name in FIGURES:
        path = tmp_path / "compare" / name
        assert path.read_bytes()[:8] == PNG_MAGIC, name
        assert path.stat().st_size > 20_000, name
    assert f"in {tmp_path / 'compare'}" in out


def test_compare_out_dir_and_no_figures(
    runs: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    safe, consensus = runs
    assert main(["compare", str(safe), str(consensus), "--out", str(tmp_path / "o")]) == 0
    assert sorted(p.name for p in (tmp_path / "o").iterdir()) == sorted(FIGURES)
    bare = ["compare", str(safe), str(consensus), "--no-figures", "--out", str(tmp_path / "n")]
    assert main(bare) == 0
    assert not (tmp_path / "n").exists()
    capsys.readouterr()


def test_compare_on_a_terminal_highlights_differences(runs: tuple[Path, Path]) -> None:
    loaded = [compare.load_run(p) for p in runs]
    rows = compare.compare_rows(loaded)
    console = Console(file=StringIO(), force_terminal=True, width=200, color_system="standard")
    console.print(compare.rich_table(["safe", "consensus"], rows))
    text = console.file.getvalue()  # type: ignore[attr-defined]
    assert re.search(r"\x1b\[1;33mcontroller", text)  # differs: bold yellow
    assert not re.search(r"\x1b\[1;33mscenario", text)  # the same scenario
    assert re.search(r"\x1b\[2mwall time incl\. start-up", text)  # wall clock: dimmed
    plain = re.sub(r"\x1b\[[0-9;]*m", "", text)
    assert "safe" in plain and "consensus" in plain and "collisions" in plain


def test_compare_refuses_what_it_cannot_compare(
    runs: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["compare", str(runs[0])]) == 2
    assert "at least two" in capsys.readouterr().err
    assert main(["compare", str(runs[0]), str(tmp_path)]) == 2
    assert "no metrics.json" in capsys.readouterr().err


def test_same_directory_names_get_their_parents(tmp_path: Path) -> None:
    a, b = tmp_path / "x" / "run", tmp_path / "y" / "run"
    for d in (a, b):
        d.mkdir(parents=True)
        (d / "metrics.json").write_text(json.dumps({"complete": True}))
    assert compare._names([compare.load_run(a), compare.load_run(b)]) == ["x/run", "y/run"]


def test_every_setting_the_runs_differ_in_gets_a_row(tmp_path: Path) -> None:
    """Beyond scenario, controller, seed, loss model, backend and clock: any other key of
    config.json that differs (ΔT, a loss parameter...), by its dotted name; the robots'
    placements and the run id are not compared."""
    base = {
        "name": "paper",
        "run_id": "a",
        "world": {"seed": 0, "beacon_period": 0.1, "robots": 4},
        "agent": {"controller": "safe"},
        "channel": {"loss": "none"},
        "robots": [{"id": 0, "pos": [0.0, 0.0]}],
    }
    other = json.loads(json.dumps(base))
    other["run_id"] = "b"
    other["world"]["beacon_period"] = 0.5
    other["channel"] = {"loss": "bernoulli", "p": 0.1}
    other["robots"][0]["pos"] = [1.0, 0.0]
    runs = [compare.RunSummary(tmp_path / n, n, {}, c) for n, c in (("a", base), ("b", other))]
    rows = {r.key: r for r in compare.compare_rows(runs)}
    assert rows["world.beacon_period"].texts == ("0.1", "0.5")
    assert rows["world.beacon_period"].differs
    assert rows["channel.p"].texts == ("—", "0.1")
    assert rows["loss_model"].texts == ("none", "bernoulli")
    for key in ("run_id", "world.robots", "world.seed", "channel.loss"):
        assert key not in rows, key
    assert not any("pos" in text for row in rows.values() for text in row.texts)  # placements


def test_long_values_wrap_and_the_table_stays_narrow(tmp_path: Path) -> None:
    """A scenario's events (a list, shown as JSON) and a long status wrap onto lines of
    at most CELL_WIDTH characters, cut after CELL_LINES with a note naming the row; the
    table is no wider than its columns allow, on a terminal too."""
    events = [
        {"type": "blackout", "t_start": 10.0 + i, "t_end": 15.0 + i, "region": [22.0] * 4}
        for i in range(6)
    ]
    status = "INCOMPLETE: the world stopped at 11.2 s of 20 s (see logs/world.log)"
    cfgs = ({"name": "paper", "events": []}, {"name": "lossy", "events": events})
    metrics = ({"complete": True}, {"complete": False, "incomplete_reason": status[12:]})
    runs = [
        compare.RunSummary(tmp_path / n, n, m, c)
        for n, m, c in zip(("a", "b"), metrics, cfgs, strict=True)
    ]
    rows = compare.compare_rows(runs)
    table = compare.plain_table(["a", "b"], rows).splitlines()
    label_width, cell_width, cell_lines = 52, 40, 4  # compare.LABEL_WIDTH, CELL_WIDTH, CELL_LINES
    widest = 2 + label_width + 2 * (2 + cell_width)
    assert max(len(line) for line in table) <= widest, max(table, key=len)
    at = next(i for i, line in enumerate(table) if line.startswith("* events "))
    shown = table[at : at + cell_lines]
    assert [line[:3] for line in shown] == ["* e"] + ["   "] * (cell_lines - 1)
    assert shown[-1].endswith("…") and not table[at + cell_lines].startswith("   ")
    assert "cut after" in table[-1] and "events" in table[-1] and "config.json" in table[-1]
    first, second = table[1:3]  # the status wraps onto two lines, all of it shown
    assert first.startswith("* run ") and second.startswith(" " * 40)
    assert f"{first.split('  ')[-1]} {second.strip()}" == status
    console = Console(file=StringIO(), width=200, color_system=None)
    console.print(compare.rich_table(["a", "b"], rows))
    text = console.file.getvalue()  # type: ignore[attr-defined]
    assert max(len(line.rstrip()) for line in text.splitlines()) <= widest + 8
    assert "cut after" in text
