"""A study's tables, plots and report: ``cases.csv``, ``summary.csv``, ``plots/``,
``report.md``.

One row of ``cases.csv`` per case (its swept values, status, run directory and the
study columns of world/metric_table.py); one row of ``summary.csv`` per parameter
combination (everything swept but the seed): for each metric the mean, the sample
standard deviation, the number n of cases that have a value, and the 95 % confidence
interval of the mean from the t-distribution, mean ± t_{0.975, n−1}·s/√n (no interval
for n < 2). The plots draw those same numbers (:func:`describe`), and ``report.md``
links the plots and shows the summary of the plotted metrics.

matplotlib is imported only when a plot is drawn. The quantile t_{0.975, n−1} is
``scipy.special.stdtrit``, the function ``scipy.stats.t.ppf`` evaluates (a test checks
they agree), because it imports in a third of the time and a resumed study rebuilds
its tables on every start.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from world import metric_table

if TYPE_CHECKING:
    from matplotlib.figure import Figure

__all__ = [
    "CONFIDENCE",
    "STUDY_METRICS",
    "Stats",
    "aggregate",
    "describe",
    "make_study_figures",
    "metric_value",
    "read_table",
    "summary_columns",
    "t_quantile",
    "write_csv",
    "write_report",
]

CONFIDENCE = 0.95

STUDY_METRICS: dict[str, str] = {
    name: metric_table.metric(name).title for name in metric_table.STUDY_PLOTS
}
"""Study metric column -> axis label with unit, in plotting order (world/metric_table.py)."""

_MISSING = {"", "none", "null", "nan", "na"}
_DPI = 110
_STATS = ("mean", "std", "n", "ci_low", "ci_high")


# --------------------------------------------------------------------------- statistics


def t_quantile(n: int, confidence: float = CONFIDENCE) -> float:
    """t_{(1+c)/2, n−1}: the two-sided quantile of Student's t for a sample of n >= 2."""
    from scipy.special import stdtrit

    if n < 2:
        raise ValueError(f"n: a t quantile needs n >= 2, got {n}")
    return float(stdtrit(n - 1, 0.5 + confidence / 2.0))


@dataclass(frozen=True)
class Stats:
    """Mean, sample standard deviation (ddof 1), n and the 95 % t interval of the mean
    over the values present (None: no value; std and the interval need n >= 2)."""

    mean: float | None
    std: float | None
    n: int
    ci_low: float | None
    ci_high: float | None


def describe(values: Sequence[float | None]) -> Stats:
    """:class:`Stats` of ``values``; None entries (a missing value, e.g. not converged)
    are left out and not counted in n."""
    present = [float(v) for v in values if v is not None]
    n = len(present)
    if n == 0:
        return Stats(None, None, 0, None, None)
    mean = math.fsum(present) / n
    if n == 1:
        return Stats(mean, None, 1, None, None)
    std = math.sqrt(math.fsum((v - mean) ** 2 for v in present) / (n - 1))
    half = t_quantile(n) * std / math.sqrt(n)
    return Stats(mean, std, n, mean - half, mean + half)


def parse_cell(text: str | None) -> float | None:
    """A CSV cell as a float; None for empty/None/null/NaN (missing). Raises ValueError."""
    if text is None or text.strip().lower() in _MISSING:
        return None
    value = float(text)
    if not math.isfinite(value):
        return None
    return value


def _combo(row: Mapping[str, Any], by: Sequence[str]) -> tuple[str, ...]:
    return tuple(str(row.get(k, "")) for k in by)


def aggregate(
    rows: Sequence[Mapping[str, Any]], by: Sequence[str], metrics: Sequence[str]
) -> list[dict[str, Any]]:
    """One summary row per combination of the ``by`` columns (first-appearance order):
    the combination, ``cases``, ``ok`` (status ok) and, per metric, ``<m>_mean``,
    ``<m>_std``, ``<m>_n``, ``<m>_ci_low``, ``<m>_ci_high`` over the ok cases."""
    groups: dict[tuple[str, ...], list[Mapping[str, Any]]] = {}
    for row in rows:
        groups.setdefault(_combo(row, by), []).append(row)
    out = []
    for combo, members in groups.items():
        ok = [r for r in members if r.get("status") == "ok"]
        summary: dict[str, Any] = dict(zip(by, combo, strict=True))
        summary["cases"] = len(members)
        summary["ok"] = len(ok)
        for m in metrics:
            stats = describe([_number(r.get(m)) for r in ok])
            for name in _STATS:
                summary[f"{m}_{name}"] = getattr(stats, name)
        out.append(summary)
    return out


def identical_groups(summary: Sequence[Mapping[str, Any]], by: Sequence[str]) -> list[str]:
    """The summary rows (as "key=value, ..." of ``by``; "" if nothing but the seed is
    swept) whose ok cases, two or more, gave the same value of every metric that is not
    timed on the wall clock: seeds that change nothing (explicit robots on a lossless
    channel without jitter), whose ± 0 is no replication."""
    from world.metric_table import STUDY_COLUMNS, metric

    compared = [m for m in STUDY_COLUMNS if not metric(m).wall_clock]
    out = []
    for row in summary:
        if int(row.get("ok") or 0) < 2:
            continue
        stds = [row.get(f"{m}_std") for m in compared if (row.get(f"{m}_n") or 0) >= 2]
        if stds and all(s == 0.0 for s in stds):
            out.append(", ".join(f"{k}={row[k]}" for k in by))
    return out


def metric_value(value: Any, kind: type | None = None) -> int | float | bool | None:
    """A metrics.json value as a study cell: a finite number (or a bool) as it is,
    anything else — None, NaN, ±Infinity, a string, a list — None (missing), so that no
    table says NaN and no odd metrics.json stops the tables. With the metric's ``kind``
    (world.metric_table), a bool where a number belongs, or a number where a bool
    does, is missing too (``true`` counted as 1 collision)."""
    if kind is not None and (kind is bool) != isinstance(value, bool):
        return None
    if isinstance(value, bool):
        return value
    if isinstance(value, int | float):
        return value if math.isfinite(value) else None
    return None


def _number(value: Any) -> float | None:
    if value is None or isinstance(value, bool):
        return None if value is None else float(value)
    if isinstance(value, int | float):
        return float(value) if math.isfinite(value) else None
    try:
        return parse_cell(str(value))
    except ValueError:  # not a number: missing, as in metric_value
        return None


def summary_columns(by: Sequence[str], metrics: Sequence[str]) -> list[str]:
    return [*by, "cases", "ok", *(f"{m}_{s}" for m in metrics for s in _STATS)]


# --------------------------------------------------------------------------- tables


def _cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value) if math.isfinite(value) else ""
    return str(value)


def write_csv(path: Path, columns: Sequence[str], rows: Sequence[Mapping[str, Any]]) -> Path:
    """Write ``rows`` atomically (a temporary file renamed over ``path``)."""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(columns), extrasaction="ignore")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: _cell(row.get(k)) for k in columns})
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(buf.getvalue(), encoding="utf-8")
    tmp.replace(path)
    return path


def read_table(table_csv: Path) -> tuple[list[str], list[dict[str, str]]]:
    try:
        with Path(table_csv).open(newline="", encoding="utf-8") as fh:
            reader = csv.DictReader(fh)
            rows = list(reader)
            columns = list(reader.fieldnames or [])
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise ValueError(f"{table_csv}: cannot read study table ({exc})") from exc
    if not columns:
        raise ValueError(f"{table_csv}: study table has no header")
    if not rows:
        raise ValueError(f"{table_csv}: study table has no rows")
    return columns, rows


# --------------------------------------------------------------------------- plots


def make_study_figures(
    table_csv: Path,
    out_dir: Path,
    x: str,
    group: str | Sequence[str] | None = None,
    metrics: Sequence[str] | None = None,
) -> list[Path]:
    """Plot each study metric against the swept column ``x``; return the PNG paths.

    One row per case; rows sharing (group, x) are seeds and are drawn as their mean
    with a 95 % confidence band (:func:`describe`). ``group``: one column or several
    (one line per combination). A numeric ``x`` gets a numeric axis, anything else a
    categorical axis in first-appearance order. Missing values (empty, None, null,
    NaN) are dropped and counted on the plot; for convergence_time_s they mean "not
    converged" and are marked. A ``status`` column, if there is one, keeps the rows
    whose status is ok. Files: ``out_dir/study_<metric>.png`` for every metric of
    ``metrics`` (default :data:`STUDY_METRICS`) present in the table.
    """
    columns, rows = read_table(Path(table_csv))
    groups_by = [group] if isinstance(group, str) else list(group or ())
    if x not in columns:
        raise ValueError(f"x: column {x!r} not in study table (columns: {', '.join(columns)})")
    for g in groups_by:
        if g not in columns:
            raise ValueError(
                f"group: column {g!r} not in study table (columns: {', '.join(columns)})"
            )
    wanted = list(metrics) if metrics is not None else list(STUDY_METRICS)
    plotted = [m for m in wanted if m in columns and m != x and m not in groups_by]
    if not plotted:
        raise ValueError(
            f"{table_csv}: no metric column found; expected some of {', '.join(wanted)}"
        )
    if "status" in columns:
        rows = [r for r in rows if r.get("status") == "ok"]
        if not rows:
            raise ValueError(f"{table_csv}: no case has status ok")
    x_raw = [(row.get(x) or "").strip() for row in rows]
    if any(v == "" for v in x_raw):
        raise ValueError(f"x: column {x!r} has an empty value")
    try:
        x_num = [float(v) for v in x_raw]
        numeric = all(math.isfinite(v) for v in x_num)
    except ValueError:
        numeric = False
    categories = list(dict.fromkeys(x_raw))
    x_pos = x_num if numeric else [float(categories.index(v)) for v in x_raw]
    groups = [_group_label(row, groups_by) for row in rows]
    log_x = numeric and _wants_log(x_num)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for metric in plotted:
        values = []
        for line_no, row in enumerate(rows, start=2):
            try:
                values.append(parse_cell(row.get(metric)))
            except ValueError as exc:
                raise ValueError(
                    f"{table_csv}: line {line_no}, column {metric!r}: not a number: "
                    f"{row.get(metric)!r}"
                ) from exc
        axes = _Axes(x, numeric, categories, log_x, ", ".join(groups_by))
        fig = _study_figure(metric, axes, _cases(x_pos, groups, values), _runs_text(x_pos, groups))
        paths.append(save_figure(fig, out / f"study_{metric}.png"))
    return paths


def _group_label(row: Mapping[str, str], by: Sequence[str]) -> str:
    if not by:
        return ""
    if len(by) == 1:
        return (row.get(by[0]) or "").strip() or "(none)"
    return ", ".join(f"{k}={(row.get(k) or '').strip()}" for k in by)


def _wants_log(xs: list[float]) -> bool:
    lo, hi = min(xs), max(xs)
    return lo > 0 and hi / lo >= 100


def _runs_text(x_pos: list[float], groups: list[str]) -> str:
    counts: dict[tuple[str, float], int] = {}
    for key in zip(groups, x_pos, strict=True):
        counts[key] = counts.get(key, 0) + 1
    lo, hi = min(counts.values()), max(counts.values())
    return f"{lo} run{'s' if lo > 1 else ''}" if lo == hi else f"{lo}–{hi} runs"


_Cases = dict[str, dict[float, list[float | None]]]


def _cases(x_pos: list[float], groups: list[str], values: list[float | None]) -> _Cases:
    """group -> x -> values of the runs (seeds) of that case, None = missing."""
    cases: _Cases = {}
    for xv, gv, val in zip(x_pos, groups, values, strict=True):
        cases.setdefault(gv, {}).setdefault(xv, []).append(val)
    return cases


def _shift(xs: np.ndarray, offset: float, log_x: bool) -> np.ndarray:
    """Move positions by offset (data units, or decades on a log axis) to dodge groups."""
    return 10.0 ** (np.log10(xs) + offset) if log_x else xs + offset


def _dodge(
    xs: np.ndarray, g_index: int, n_groups: int, spacing: float, log_x: bool
) -> tuple[np.ndarray, np.ndarray]:
    """Left edges and widths of bars of group g_index around positions xs (data units)."""
    width = 0.7 * spacing / n_groups
    offset = (g_index - (n_groups - 1) / 2.0) * width
    if log_x:
        centre = np.log10(xs) + offset
        left, right = 10.0 ** (centre - width / 2.0), 10.0 ** (centre + width / 2.0)
        return left, right - left
    return xs + offset - width / 2.0, np.full(xs.shape, width)


@dataclass(frozen=True)
class _Axes:
    x: str
    numeric: bool
    categories: list[str]
    log_x: bool
    legend_title: str


def new_figure(width_in: float, height_in: float) -> Figure:
    """A constrained-layout figure of that size (inches) on the Agg canvas (no GUI);
    every figure of figures.py and of the study report starts here."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, height_in), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def save_figure(fig: Figure, path: Path) -> Path:
    """Write ``fig`` to ``path`` as a PNG at the figures' one resolution, then free it."""
    fig.savefig(path, dpi=_DPI, format="png")
    fig.clear()
    return path


def _study_figure(metric: str, axes: _Axes, cases: _Cases, runs_text: str) -> Figure:
    """Top: the mean and its 95 % confidence band per case, one line per group.
    Bottom (for convergence time, or when values are missing): the fraction of runs per
    case that did not converge / have no value, as bars with the count k/n."""
    from matplotlib import colormaps

    palette = colormaps["tab10"]
    convergence = metric == "convergence_time_s"
    any_missing = any(v is None for by_x in cases.values() for vals in by_x.values() for v in vals)
    two_panels = convergence or any_missing
    fig = new_figure(8.0, 6.2 if two_panels else 5.0)
    if two_panels:
        ax, ax_miss = fig.subplots(2, 1, sharex=True, height_ratios=[3, 1.2])
    else:
        ax, ax_miss = fig.subplots(), None
    any_ci = any(describe(v).ci_low is not None for by_x in cases.values() for v in by_x.values())
    all_x = sorted({xv for by_x in cases.values() for xv in by_x})
    if axes.log_x:
        spacing = float(np.min(np.diff(np.log10(all_x)))) if len(all_x) > 1 else 1.0
    else:
        spacing = float(np.min(np.diff(all_x))) if len(all_x) > 1 else 1.0
    for g_index, (name, by_x) in enumerate(cases.items()):
        colour = palette(g_index % 10)
        xs = np.array(sorted(by_x))
        offset = 0.08 * spacing * (g_index - (len(cases) - 1) / 2.0)
        shifted = _shift(xs, offset, axes.log_x)
        _draw_means(ax, xs, by_x, colour, name, shifted, axes.numeric, mark_alone=any_ci)
        if ax_miss is not None:
            _draw_missing(
                ax_miss, xs, by_x, colour, _dodge(xs, g_index, len(cases), spacing, axes.log_x)
            )
    ax.grid(True, alpha=0.25)
    ax.set_ylabel(STUDY_METRICS.get(metric, metric_table.metric(metric).title))
    if any(name for name in cases):
        ax.legend(fontsize=8, loc="best", title=axes.legend_title or None, title_fontsize=8)
    which = " (converged runs only)" if convergence else ""
    title = metric_table.metric(metric).title
    band = (
        f"mean and {CONFIDENCE:.0%} confidence band (t)"
        if any_ci
        else "mean (no confidence interval: fewer than 2 values per case)"
    )
    ax.set_title(f"{title} vs {axes.x}\n{band} over {runs_text} per case{which}", fontsize=10)
    bottom = ax
    if ax_miss is not None:
        bottom = ax_miss
        _missing_axis(ax_miss, convergence, any_missing)
    _x_axis(bottom, axes, all_x, spacing)
    return fig


def _draw_means(
    ax: Any,
    xs: np.ndarray,
    by_x: dict[float, list[float | None]],
    colour: Any,
    name: str,
    shifted: np.ndarray,
    numeric: bool,
    mark_alone: bool = True,
) -> None:
    """The mean per x as a line with markers, the 95 % interval as a band (numeric x,
    between neighbouring points that both have one) or as error bars (categorical x, a
    point whose neighbours have none). A mean of fewer than two values has no interval:
    the band has a gap there, not a waist, and with ``mark_alone`` (some other mean of
    the plot has one) it is a hollow marker labelled with its n."""
    stats = [describe(by_x[xv]) for xv in xs]
    keep = [i for i, s in enumerate(stats) if s.mean is not None]
    if not keep:
        if name:
            ax.plot([], [], color=colour, marker="o", ls="", label=f"{name} (no values)")
        return
    sx = shifted[keep]
    mean = np.array([stats[i].mean for i in keep], dtype=float)
    nan = float("nan")
    lo = np.array([_or(stats[i].ci_low, nan) for i in keep], dtype=float)
    hi = np.array([_or(stats[i].ci_high, nan) for i in keep], dtype=float)
    has_ci = np.isfinite(lo) & np.isfinite(hi)
    ax.plot(sx, mean, color=colour, marker="o", ms=5, lw=1.5, label=name or None)
    banded = np.zeros_like(has_ci)
    if numeric and len(keep) > 1:
        # A band joins neighbours that both have an interval; NaN elsewhere leaves a gap.
        banded = has_ci & (np.r_[False, has_ci[:-1]] | np.r_[has_ci[1:], False])
        ax.fill_between(
            sx, np.where(banded, lo, nan), np.where(banded, hi, nan), color=colour, alpha=0.2, lw=0
        )
    bars = has_ci & ~banded
    if bars.any():
        yerr = np.maximum(0.0, np.vstack([mean[bars] - lo[bars], hi[bars] - mean[bars]]))
        ax.errorbar(sx[bars], mean[bars], yerr=yerr, color=colour, ls="", capsize=4, lw=1.2)
    alone = ~has_ci
    if mark_alone and alone.any():
        ax.plot(sx[alone], mean[alone], ls="", marker="o", ms=6, mfc="white", mec=colour, mew=1.5)
        for x, y, i in zip(sx[alone], mean[alone], np.asarray(keep)[alone], strict=True):
            ax.annotate(
                f"n = {stats[i].n}",
                (x, y),
                xytext=(4, 4),
                textcoords="offset points",
                fontsize=7,
                color=colour,
            )


def _or(value: float | None, default: float) -> float:
    return float(value if value is not None else default)


def _draw_missing(
    ax: Any,
    xs: np.ndarray,
    by_x: dict[float, list[float | None]],
    colour: Any,
    bars: tuple[np.ndarray, np.ndarray],
) -> None:
    left, width = bars
    n_runs = np.array([len(by_x[xv]) for xv in xs])
    n_missing = np.array([sum(v is None for v in by_x[xv]) for xv in xs])
    ax.bar(
        left,
        n_missing / n_runs,
        width=width,
        align="edge",
        color=colour,
        edgecolor="black",
        linewidth=0.5,
    )
    for lx, wx, k, n in zip(left, width, n_missing, n_runs, strict=True):
        if k:
            ax.annotate(
                f"{k}/{n}",
                (lx + wx / 2.0, k / n),
                xytext=(0, 2),
                textcoords="offset points",
                ha="center",
                va="bottom",
                fontsize=7,
            )


def _missing_axis(ax: Any, convergence: bool, any_missing: bool) -> None:
    ax.set_ylim(0.0, 1.25)
    ax.set_yticks([0.0, 0.5, 1.0])
    ax.set_ylabel("not converged\n(fraction)" if convergence else "missing\n(fraction)", fontsize=9)
    ax.grid(True, axis="y", alpha=0.25)
    if not any_missing:
        ax.text(
            0.5,
            0.5,
            "all runs converged",
            transform=ax.transAxes,
            ha="center",
            va="center",
            color="0.35",
        )


def _x_axis(ax: Any, axes: _Axes, all_x: list[float], spacing: float) -> None:
    ax.set_xlabel(axes.x)
    if not axes.numeric:
        ax.set_xticks(range(len(axes.categories)), axes.categories)
        ax.set_xlim(-0.5, len(axes.categories) - 0.5)
    elif axes.log_x:
        ax.set_xscale("log")
    if axes.numeric and len(all_x) <= 12:
        from matplotlib.ticker import NullLocator

        ax.set_xticks(all_x, [f"{v:g}" for v in all_x])
        ax.xaxis.set_minor_locator(NullLocator())
    if axes.numeric and len(all_x) > 1:
        pad = 0.5 * spacing
        if axes.log_x:
            ax.set_xlim(10 ** (np.log10(all_x[0]) - pad), 10 ** (np.log10(all_x[-1]) + pad))
        else:
            ax.set_xlim(all_x[0] - pad, all_x[-1] + pad)


# --------------------------------------------------------------------------- report.md


def _md(text: str) -> str:
    return str(text).replace("|", "\\|")


def _estimate(summary: Mapping[str, Any], metric: str) -> str:
    """``mean ± half-width (n)`` of a summary row's metric, 4 significant digits."""
    mean, n = summary.get(f"{metric}_mean"), summary.get(f"{metric}_n") or 0
    if mean is None:
        return f"— (n = {n})"
    lo, hi = summary.get(f"{metric}_ci_low"), summary.get(f"{metric}_ci_high")
    if lo is None or hi is None:
        return f"{mean:.4g} (n = {n})"
    return f"{mean:.4g} ± {(hi - lo) / 2:.2g} (n = {n})"


@dataclass(frozen=True)
class ReportInput:
    """What report.md says: the study's title, its swept keys and their values, the
    rows of summary.csv, the plots (paths relative to the study directory) and the
    cases that failed (label, status, log path relative to the study directory)."""

    title: str
    lines: Sequence[str]
    swept: Mapping[str, Sequence[str]]
    by: Sequence[str]
    metrics: Sequence[str]
    summary: Sequence[Mapping[str, Any]]
    plots: Sequence[str]
    failed: Sequence[tuple[str, str, str]]


def report_text(rep: ReportInput) -> str:
    """report.md: readable on GitHub (relative links to the PNGs and the CSVs)."""
    out = [f"# {rep.title}", ""]
    out += [*rep.lines, ""]
    out += ["## Swept", "", "| key | values |", "| --- | --- |"]
    out += [f"| `{_md(k)}` | {_md(', '.join(vs))} |" for k, vs in rep.swept.items()]
    out += [""]
    if rep.plots:
        out += ["## Plots", ""]
        for path in rep.plots:
            metric = Path(path).stem.removeprefix("study_")
            out += [f"![{metric_table.metric(metric).title}]({path})", ""]
    pct = f"{CONFIDENCE:.0%}"
    out += [
        "## Summary",
        "",
        f"Mean ± half-width of its {pct} confidence interval (t-distribution) over the "
        "seeds, n = runs with a value (a run that did not converge has no convergence "
        "time). Every metric, with std and interval bounds: [summary.csv](summary.csv); "
        "every case: [cases.csv](cases.csv).",
        "",
    ]
    head = [*(f"`{_md(k)}`" for k in rep.by), "cases", "ok"]
    head += [_md(metric_table.metric(m).title) for m in rep.metrics]
    out += ["| " + " | ".join(head) + " |", "| " + " | ".join("---" for _ in head) + " |"]
    for row in rep.summary:
        cells = [_md(str(row.get(k, ""))) for k in rep.by]
        cells += [str(row.get("cases", "")), str(row.get("ok", ""))]
        cells += [_md(_estimate(row, m)) for m in rep.metrics]
        out.append("| " + " | ".join(cells) + " |")
    out += [""]
    if rep.failed:
        out += ["## Failed cases", ""]
        out += [
            f"- {_md(label)}: {_md(status)} — [log]({log})" for label, status, log in rep.failed
        ]
        out += [""]
    return "\n".join(out)


def write_report(path: Path, rep: ReportInput) -> Path:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(report_text(rep), encoding="utf-8")
    tmp.replace(path)
    return path
