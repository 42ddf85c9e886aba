"""`swarm compare RUN_A RUN_B …`: runs side by side.

Prints the summary metrics of every run in one table (labels, units and formats from
world/metric_table.py, the run status line first, then the scenario, controller and
seed of each config.json), and writes overlay figures (velocity spread over time, min
gap between bodies, node degree; deploy.figures.make_compare_figures) into ``--out``
(default: ``./compare``). On a terminal the table is a rich table whose rows that
differ between the runs are highlighted (wall-clock timings, which always differ, are
dimmed instead) and whose unsafe counts are red; elsewhere it is plain text, a ``*``
in front of each row that differs.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from protocol.files import read_text_file

__all__ = ["RunSummary", "add_compare_parser", "cmd_compare", "compare_rows", "load_run"]


@dataclass(frozen=True)
class RunSummary:
    """What the comparison reads of one run directory."""

    path: Path
    name: str
    metrics: dict[str, Any]
    config: dict[str, Any]


@dataclass(frozen=True)
class Row:
    """One row of the comparison: a label, one text per run, and how to show it."""

    key: str
    label: str
    texts: tuple[str, ...]
    values: tuple[Any, ...]
    differs: bool
    wall_clock: bool = False
    indent: bool = False


def _read_json(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(read_text_file(path))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: cannot read ({exc})") from exc
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a JSON object")
    return data


def load_run(path: Path) -> RunSummary:
    """A run directory's metrics.json (required) and config.json (optional); ValueError
    naming the file otherwise."""
    path = Path(path)
    metrics_path = path / "metrics.json"
    if not metrics_path.is_file():
        raise ValueError(f"{path}: no metrics.json (not a run directory?)")
    config_path = path / "config.json"
    config = _read_json(config_path) if config_path.is_file() else {}
    return RunSummary(path, path.name, _read_json(metrics_path), config)


def _names(runs: Sequence[RunSummary]) -> list[str]:
    """Column names: the directory names, with their parents where two are the same."""
    names = [r.name for r in runs]
    if len(set(names)) == len(names):
        return names
    return [f"{r.path.parent.name}/{r.name}" if names.count(r.name) > 1 else r.name for r in runs]


def _config_rows(runs: Sequence[RunSummary]) -> list[Row]:
    def get(cfg: dict[str, Any], *keys: str) -> Any:
        for key in keys:
            cfg = cfg.get(key) if isinstance(cfg, dict) else None  # type: ignore[assignment]
        return cfg

    fields = (
        ("scenario", "scenario", ("name",)),
        ("controller", "controller", ("agent", "controller")),
        ("seed", "seed", ("world", "seed")),
        ("loss_model", "loss model", ("channel", "loss")),
        ("backend", "backend", ("backend",)),
        ("clock", "clock", ("clock",)),
    )
    rows = []
    for key, label, path in fields:
        values = tuple(get(r.config, *path) for r in runs)
        texts = tuple("—" if v is None else str(v) for v in values)
        rows.append(Row(key, label, texts, values, len(set(texts)) > 1))
    shown = {".".join(path) for _, _, path in fields}
    flat = [_flat(r.config) for r in runs]
    for key in sorted(set().union(*flat) - shown - _NOT_COMPARED):
        values = tuple(f.get(key) for f in flat)
        texts = tuple("—" if v is None else str(v) for v in values)
        if len(set(texts)) > 1:  # every other setting the runs differ in, by its key
            rows.append(Row(key, key, texts, values, True))
    return rows


#: config keys not compared: the run's id, and the robots' placements and obstacles
#: (which follow the seed and the scenario, compared above; their count is world.robots)
_NOT_COMPARED = frozenset({"run_id", "robots", "obstacles"})


def _flat(cfg: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """config.json as dotted keys (``world.beacon_period``); lists as JSON text."""
    out: dict[str, Any] = {}
    for key, value in cfg.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(_flat(value, f"{name}."))
        elif isinstance(value, list):
            out[name] = json.dumps(value, sort_keys=True)
        else:
            out[name] = value
    return out


def compare_rows(runs: Sequence[RunSummary]) -> list[Row]:
    """The comparison's rows: the run status, what each run was (config.json), then one
    row per summary metric of world/metric_table.py."""
    from deploy.rundir import run_status
    from world.metric_table import SUMMARY_ROWS

    status = tuple(run_status(r.metrics) for r in runs)
    rows = [Row("run", "run", status, status, len(set(status)) > 1)]
    rows += _config_rows(runs)
    for m in SUMMARY_ROWS:
        values = tuple(r.metrics.get(m.name) for r in runs)
        texts = tuple(m.text(r.metrics) for r in runs)
        rows.append(
            Row(
                m.name,
                m.title,
                texts,
                values,
                len(set(texts)) > 1 and not m.wall_clock,
                wall_clock=m.wall_clock,
                indent=m.indent,
            )
        )
    return rows


def plain_table(names: Sequence[str], rows: Sequence[Row]) -> str:
    """The comparison as aligned text; ``*`` marks the rows that differ."""
    labels = [("  " if r.indent else "") + r.label for r in rows]
    width = max(len(s) for s in [*labels, "metric"])
    cols = [max(len(n), *(len(r.texts[j]) for r in rows)) for j, n in enumerate(names)]
    heads = "".join(f"  {n:>{w}}" for n, w in zip(names, cols, strict=True))
    lines = ["  " + "metric".ljust(width) + heads]
    for label, row in zip(labels, rows, strict=True):
        mark = "*" if row.differs else " "
        cells = "".join(f"  {t:>{w}}" for t, w in zip(row.texts, cols, strict=True))
        lines.append(f"{mark} {label:<{width}}{cells}")
    return "\n".join(lines)


def rich_table(names: Sequence[str], rows: Sequence[Row]) -> Any:
    """The comparison as a rich table: rows that differ highlighted, unsafe counts red,
    wall-clock timings dimmed."""
    from rich import box
    from rich.table import Table
    from rich.text import Text

    from deploy.ui import status_text, value_style

    table = Table(box=box.SIMPLE_HEAD, show_edge=False, title="swarm compare", title_justify="left")
    table.add_column("metric")
    for name in names:
        table.add_column(name, justify="right")
    for row in rows:
        label = Text(("  " if row.indent else "") + row.label)
        if row.wall_clock:
            label.stylize("dim")
        elif row.differs:
            label.stylize("bold yellow")
        cells = []
        for text, value in zip(row.texts, row.values, strict=True):
            if row.key == "run":
                cells.append(status_text(text))
                continue
            style = value_style(row.key, value)
            if not style and row.differs:
                style = "bold"
            cells.append(Text(text, style=style or ("dim" if row.wall_clock else "")))
        table.add_row(label, *cells)
    return table


def cmd_compare(args: argparse.Namespace) -> int:
    """`swarm compare`: the table on stdout, the overlay figures into --out."""
    from deploy.ui import console_for, interactive

    if len(args.runs) < 2:
        print("swarm compare: give at least two run directories", file=sys.stderr)
        return 2
    try:
        runs = [load_run(Path(p)) for p in args.runs]
    except ValueError as exc:
        print(f"swarm compare: {exc}", file=sys.stderr)
        return 2
    names, rows = _names(runs), compare_rows(runs)
    console = console_for(sys.stdout)
    if interactive(console):
        console.print(rich_table(names, rows))
    else:
        print(plain_table(names, rows))
    if args.no_figures:
        return 0
    out = Path(args.out) if args.out else Path.cwd() / "compare"
    try:
        from deploy.figures import make_compare_figures

        paths = make_compare_figures([r.path for r in runs], out, labels=names)
    except (ValueError, OSError) as exc:
        print(f"swarm compare: figures not written: {exc}", file=sys.stderr)
        return 1
    print(f"figures: {', '.join(p.name for p in paths)} in {out}")
    return 0


def add_compare_parser(subparsers: Any) -> argparse.ArgumentParser:
    """`swarm compare RUN_DIR RUN_DIR … [--out DIR] [--no-figures]`."""
    p = subparsers.add_parser(
        "compare",
        help="runs side by side: the metric table and overlay figures",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("runs", nargs="+", metavar="RUN_DIR", help="run directories (two or more)")
    p.add_argument("--out", help="where the overlay figures go (default: ./compare)")
    p.add_argument("--no-figures", action="store_true", help="only the table")
    p.set_defaults(func=cmd_compare)
    return p
