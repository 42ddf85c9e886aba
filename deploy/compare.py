"""`swarm compare RUN_A RUN_B …`: runs side by side.

Prints the summary metrics of every run in one table (labels, units and formats from
world/metric_table.py, the run status line first, then the scenario, controller and
seed of each config.json), and writes overlay figures (velocity spread over time, min
gap between bodies, node degree; deploy.figures.make_compare_figures) into ``--out``
(default: ``./compare``). On a terminal the table is a rich table whose rows that
differ between the runs are highlighted (wall-clock timings, which always differ, are
dimmed instead) and whose unsafe counts are red; elsewhere it is plain text, a ``*``
in front of each row that differs. Long labels and values (a scenario's events, a list
of the config) are wrapped to a column of :data:`CELL_WIDTH` characters and cut after
:data:`CELL_LINES` lines, with a note naming the rows cut: their whole text stays in
each run's config.json and metrics.json.
"""

from __future__ import annotations

import argparse
import json
import sys
import textwrap
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from protocol.files import read_text_file

__all__ = ["RunSummary", "add_compare_parser", "cmd_compare", "compare_rows", "load_run"]

#: The widest value column (characters): longer texts wrap onto more lines.
CELL_WIDTH = 40
#: The widest label column: the longest metric title (50) with its indent.
LABEL_WIDTH = 52
#: The most lines a label or value takes; the last ends in "…" if the text goes on.
CELL_LINES = 4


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


def _wrap(text: str, width: int) -> list[str]:
    """``text`` in lines of at most ``width`` characters, broken at spaces where it can."""
    return [text] if len(text) <= width else textwrap.wrap(text, width, break_on_hyphens=False)


def _lines(text: str, width: int) -> list[str]:
    """:func:`_wrap`, at most :data:`CELL_LINES` lines, the last ending in "…" if the
    text goes on."""
    lines = _wrap(text, width)
    if len(lines) > CELL_LINES:
        lines = lines[:CELL_LINES]
        lines[-1] = lines[-1][: width - 1] + "…"
    return lines


def _cut(rows: Sequence[Row]) -> list[str]:
    """The keys of the rows whose label or a value does not fit in :data:`CELL_LINES`."""
    return [
        row.key
        for row in rows
        if len(_wrap(("  " if row.indent else "") + row.label, LABEL_WIDTH)) > CELL_LINES
        or any(len(_wrap(text, CELL_WIDTH)) > CELL_LINES for text in row.texts)
    ]


def _cut_note(rows: Sequence[Row]) -> str | None:
    keys = _cut(rows)
    if not keys:
        return None
    return (
        f"… cut after {CELL_LINES} lines: {', '.join(keys)} "
        "(the whole text is in each run's config.json and metrics.json)"
    )


def plain_table(names: Sequence[str], rows: Sequence[Row]) -> str:
    """The comparison as aligned text; ``*`` marks the rows that differ. A long label
    or value wraps onto the next lines of its row (left-aligned there)."""
    labels = [_lines(("  " if r.indent else "") + r.label, LABEL_WIDTH) for r in rows]
    cells = [[_lines(t, CELL_WIDTH) for t in r.texts] for r in rows]
    width = max(len(s) for s in [*(s for lab in labels for s in lab), "metric"])
    cols = [max(len(n), *(len(s) for row in cells for s in row[j])) for j, n in enumerate(names)]
    heads = "".join(f"  {n:>{w}}" for n, w in zip(names, cols, strict=True))
    lines = ["  " + "metric".ljust(width) + heads]
    for label, texts, row in zip(labels, cells, rows, strict=True):
        for i in range(max(len(label), *(len(t) for t in texts))):
            mark = "*" if row.differs and i == 0 else " "
            head = label[i] if i < len(label) else ""
            parts = [
                f"  {t[i] if i < len(t) else '':{'>' if len(t) == 1 else '<'}{w}}"
                for t, w in zip(texts, cols, strict=True)
            ]
            lines.append(f"{mark} {head:<{width}}{''.join(parts)}".rstrip())
    note = _cut_note(rows)
    return "\n".join([*lines, note] if note else lines)


def rich_table(names: Sequence[str], rows: Sequence[Row]) -> Any:
    """The comparison as a rich table: rows that differ highlighted, unsafe counts red,
    wall-clock timings dimmed; long labels and values wrapped as in :func:`plain_table`."""
    from rich import box
    from rich.table import Table
    from rich.text import Text

    from deploy.ui import status_text, value_style

    table = Table(
        box=box.SIMPLE_HEAD,
        show_edge=False,
        title="swarm compare",
        title_justify="left",
        caption=_cut_note(rows),
        caption_justify="left",
    )
    table.add_column("metric", max_width=LABEL_WIDTH)
    for name in names:
        table.add_column(name, justify="right", max_width=max(len(name), CELL_WIDTH))
    for row in rows:
        label = Text("\n".join(_lines(("  " if row.indent else "") + row.label, LABEL_WIDTH)))
        if row.wall_clock:
            label.stylize("dim")
        elif row.differs:
            label.stylize("bold yellow")
        cells = []
        for text, value in zip(row.texts, row.values, strict=True):
            shown = _lines(text, CELL_WIDTH)
            if row.key == "run":
                cells.append(status_text("\n".join(shown)))
                continue
            style = value_style(row.key, value)
            if not style and row.differs:
                style = "bold"
            justify = "right" if len(shown) == 1 else "left"
            style = style or ("dim" if row.wall_clock else "")
            cells.append(Text("\n".join(shown), style=style, justify=justify))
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
