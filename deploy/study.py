"""`swarm study`: sweep any scenario key over seeds, run every case, aggregate, report.

    swarm study --sweep channel.p_gb=0.01,0.05 --sweep world.beacon_period=0.5,1 \\
        --seeds 5 --scenario lossy --backend inproc --jobs 2 --out runs/ge
    swarm study --file study.toml --out runs/ge          # the same, from a study file
    swarm study --out runs/ge                            # again: only what is not finished

Every case is a whole `swarm run` in its own process (deploy/study_exec.py), here or
on a Dask cluster; its run directory is kept under ``DIR/cases/<id>/``. The study
directory then holds ``study.toml`` (the study, to resume or reproduce it),
``cases.csv`` (one row per case), ``summary.csv`` (one row per parameter combination:
mean, std, n and the 95 % confidence interval of every metric over the seeds),
``plots/`` and ``report.md`` (deploy/study_report.py). docs/studies.md has it all.

The `swarm` CLI imports this module to build its parser (deploy.config, which it
imports for its scenario flags anyway, and no more: the study's machinery is imported
when a study runs).
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import os
import signal
import sys
from collections.abc import Callable, Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

from deploy.sweep import SWEEPS, parse_sweeps
from world.metric_table import STUDY_COLUMNS, metric

if TYPE_CHECKING:
    from deploy.sweep import Plan, StudySpec

__all__ = [
    "COLUMNS",
    "SWEEPS",
    "add_study_parser",
    "parse_sweeps",
    "run_study",
    "spec_from_args",
    "write_outputs",
]

#: metrics.json keys that become columns of cases.csv (declared in world/metric_table.py)
COLUMNS = STUDY_COLUMNS

#: the file a study directory keeps its study in
STUDY_FILE = "study.toml"
#: bump when the plots change, so that a resumed study redraws them
_PLOT_VERSION = "3"
#: failed cases named at the end of a study (report.md lists them all)
_FAILED_SHOWN = 5


def add_study_parser(
    sub: Any, add_scenario_args: Callable[[argparse.ArgumentParser], None]
) -> argparse.ArgumentParser:
    """The `swarm study` subcommand; ``add_scenario_args``: the CLI's `swarm run`
    scenario flags, which a study takes as settings of every case."""
    study = sub.add_parser(
        "study",
        help="sweep scenario keys over seeds, run every case, aggregate, plot, report",
        description="Sweep scenario keys over seeds; every case is a whole `swarm run`. "
        "The run flags below set every case (docs/studies.md).",
    )
    add_scenario_args(study)
    g = study.add_argument_group("study (docs/studies.md)")
    g.add_argument("--file", help="a study file (TOML: scenario, [set], [sweep], seeds, ...)")
    g.add_argument(
        "--sweep",
        action="append",
        default=[],
        metavar="KEY=V1,V2",
        help="a scenario key (world.*, agent.*, faults.*, channel.*) or a run flag's name "
        "(loss, beacon_period, robots, seed, controller, ...) and its values, TOML scalars; "
        "repeatable, cases are the product",
    )
    g.add_argument(
        "--seeds", help="seeds per combination: N (0..N-1, or S..S+N-1 with --seed S) or a list"
    )
    g.add_argument("--metrics", help="metrics to plot, comma-separated (default: the plot set)")
    g.add_argument("--x", help="the plots' x axis: a swept key (default: the first)")
    g.add_argument("--group", help="the plots' lines: swept keys, comma-separated")
    g.add_argument("--out", help="study directory (default: runs/study-<time>); again: resume it")
    g.add_argument("--executor", choices=("local", "dask"), help="local (default) | dask")
    g.add_argument(
        "--jobs",
        type=int,
        help="cases run side by side: local processes (default 1), or the workers of "
        "dask's cluster on this machine (default one per core)",
    )
    g.add_argument(
        "--scheduler", help="dask: the scheduler, tcp://HOST:8786 (none: a local cluster here)"
    )
    g.add_argument("--retries", type=int, help="dask: retries of a case whose task fails (2)")
    g.add_argument(
        "--case-timeout",
        type=float,
        metavar="S",
        help="interrupt a case still running after S s and record it as timed out "
        "(rerun on resume; default: no limit)",
    )
    g.add_argument(
        "--case-figures", action="store_true", default=None, help="draw each case's run figures"
    )
    g.add_argument("--replot", action="store_true", help="redraw the plots even if unchanged")
    g.add_argument("--quiet", action="store_true", help="no progress display")
    study.set_defaults(func=run_study)
    return study


# --------------------------------------------------------------------------- the spec


def _seeds(text: str) -> int | list[int]:
    from deploy.sweep import StudyError

    try:
        parts = [int(p) for p in text.split(",") if p.strip()]
    except ValueError:
        raise StudyError(f"--seeds {text!r}: expected N or a list of integers") from None
    if len(parts) == 1 and "," not in text:
        return parts[0]
    return parts


def _names(text: str | None) -> tuple[str, ...] | None:
    return None if text is None else tuple(p.strip() for p in text.split(",") if p.strip())


def spec_from_args(args: argparse.Namespace, out: Path | None = None) -> StudySpec:
    """The study of a command line: its study file (``--file``; without it and without
    ``--sweep``, the one kept in the study directory ``out``, if any), overridden by
    the run flags and ``--sweep`` (deploy/sweep.py merge_layers)."""
    from deploy.sweep import (
        FLAG_DESTS,
        StudyError,
        StudySpec,
        check_value,
        load_study_file,
        merge_layers,
        parse_sweep,
    )

    if getattr(args, "config", None):
        raise StudyError("--config: a study builds every case's config; give --scenario")
    if getattr(args, "run_id", None):
        raise StudyError("--run-id: every case has its own run id")
    base = StudySpec()
    source = args.file
    given = [dest for dest in FLAG_DESTS if getattr(args, dest, None) is not None]
    if source is None and not args.sweep and out is not None:
        if (out / STUDY_FILE).is_file():
            source = out / STUDY_FILE
        elif getattr(args, "out", None) and args.seeds is None and not given:
            # `--out DIR` alone continues the study in DIR: a mistyped DIR would start
            # the default scenario's one case (30 robots, 60 s) under that name.
            raise StudyError(
                f"--out {out}: no study to continue there (no {STUDY_FILE}); start one "
                "with --sweep KEY=V1,V2, --seeds N, run flags (--robots 8 ...) or --file FILE"
            )
    if source is not None:
        base = load_study_file(source)
    flags = {FLAG_DESTS[dest]: check_value(FLAG_DESTS[dest], getattr(args, dest)) for dest in given}
    swept: dict[str, list[Any]] = {}
    for text in args.sweep:
        key, values = parse_sweep(text)
        if key in swept:
            raise StudyError(f"--sweep {key}: given twice")
        swept[key] = values
    replaced: list[tuple[str, str]] = []
    fixed, sweep = merge_layers(
        [("set", base.fixed), ("sweep", base.sweep), ("set", flags), ("sweep", swept)],
        replaced,
    )
    for earlier, later in replaced:
        print(
            f"swarm study: {later} replaces {earlier}: they set the same thing, and the "
            "later one wins (docs/studies.md)",
            file=sys.stderr,
        )

    def pick(value: Any, default: Any) -> Any:
        return default if value is None else value

    if args.scheduler is not None and pick(args.executor, base.executor) != "dask":
        raise StudyError("--scheduler: a Dask scheduler's address; give --executor dask too")
    return StudySpec(
        scenario=pick(args.scenario, base.scenario),
        fixed=fixed,
        sweep=sweep,
        seeds=_seeds(args.seeds) if args.seeds is not None else base.seeds,
        metrics=pick(_names(args.metrics), base.metrics),
        x=pick(args.x, base.x),
        group=pick(_names(args.group), base.group),
        executor=pick(args.executor, base.executor),
        jobs=pick(args.jobs, base.jobs),
        scheduler=pick(args.scheduler, base.scheduler),
        retries=pick(args.retries, base.retries),
        case_figures=pick(args.case_figures, base.case_figures),
        case_timeout_s=pick(args.case_timeout, base.case_timeout_s),
    )


# --------------------------------------------------------------------------- tables


def _rows(out: Path, plan: Plan) -> list[dict[str, Any]]:
    """One row per case: its index, swept values, status, run directory and metrics."""
    from deploy.study_exec import MANIFEST, case_dir, read_json, status
    from deploy.study_report import metric_value
    from deploy.sweep import value_text
    from world.metric_table import STUDY_COLUMNS

    rows = []
    for case in plan.cases:
        directory = case_dir(out, case.id)
        manifest = read_json(directory / MANIFEST)
        if manifest is not None and manifest.get("digest") != case.digest:
            manifest = None  # another study's run in this directory: not this case's
        metrics = read_json(directory / "metrics.json") if manifest is not None else None
        row: dict[str, Any] = {"case": case.index}
        row.update({k: value_text(v) for k, v in case.params.items()})
        row["status"] = status(manifest, metrics)
        row["run_dir"] = directory.relative_to(out).as_posix()
        reason = str(manifest.get("reason") or "") if manifest is not None else ""
        if row["status"] != "ok" and reason and reason not in row["status"]:
            row["reason"] = reason  # report.md's, not a column (an error: is its own reason)
        if row["status"] == "ok" and metrics is not None:
            row.update({c: metric_value(metrics.get(c), metric(c).kind) for c in STUDY_COLUMNS})
        rows.append(row)
    return rows


def _plots(out: Path, plan: Plan, cases_csv: Path, replot: bool) -> list[str]:
    """Draw the plots unless the ones there were drawn from the same table; their
    paths relative to ``out``."""
    from deploy.study_report import make_study_figures

    plots = out / "plots"
    index = plots / "index.json"
    digest = hashlib.sha256(
        cases_csv.read_bytes()
        + json.dumps([_PLOT_VERSION, plan.x, plan.group, plan.spec.plot_metrics]).encode()
    ).hexdigest()
    try:
        kept = json.loads(index.read_text())
    except (OSError, ValueError):
        kept = {}
    files = kept.get("files", []) if isinstance(kept, dict) else []
    if (
        not replot
        and kept.get("digest") == digest
        and files
        and all((out / f).is_file() for f in files)
    ):
        return list(files)
    for old in plots.glob("study_*.png"):
        old.unlink()
    paths = make_study_figures(
        cases_csv, plots, x=plan.x, group=plan.group, metrics=plan.spec.plot_metrics
    )
    files = [p.relative_to(out).as_posix() for p in paths]
    index.write_text(json.dumps({"digest": digest, "files": files}, indent=2) + "\n")
    return files


def _report(out: Path, plan: Plan, rows: list[dict], summary: list[dict], plots: list[str]) -> None:
    from deploy.study_report import ReportInput, write_report
    from deploy.sweep import value_text

    spec = plan.spec
    counts = {s: sum(r["status"] == s for r in rows) for s in ("ok", "not run")}
    failed = len(rows) - counts["ok"] - counts["not run"]
    seeds = len({r[plan.seed_key] for r in rows})
    fixed = ", ".join(f"`{k}={value_text(v)}`" for k, v in plan.fixed.items()) or "none"
    lines = [
        f"{len(rows)} cases: {len(summary)} parameter combination(s) × {seeds} seed(s); "
        f"{counts['ok']} ok, {failed} failed, {counts['not run']} not run.",
        "",
        f"Scenario `{plan.scenario_name}`; set for every case: {fixed}; "
        f"executor `{spec.executor}`.",
        "",
        "Resume or reproduce it in this directory with "
        f"`swarm study --file {STUDY_FILE} --out .` (finished cases are kept).",
    ]
    swept = {k: list(dict.fromkeys(str(r[k]) for r in rows)) for k in plan.names}
    failures = [
        (
            f"case {r['case']} ({' '.join(f'{k}={r[k]}' for k in plan.names)})",
            r["status"] + (f" ({r['reason']})" if r.get("reason") else ""),
            f"{r['run_dir']}/swarm.log",
        )
        for r in rows
        if r["status"] not in ("ok", "not run")
    ]
    metrics = [m for m in spec.plot_metrics]
    title = f"Study: {plan.scenario_name}, {' × '.join(plan.by) or 'seeds'}"
    write_report(
        out / "report.md",
        ReportInput(title, lines, swept, plan.by, metrics, summary, plots, failures),
    )


def write_outputs(out: Path, plan: Plan, replot: bool = False) -> tuple[list[dict], list[str]]:
    """cases.csv, summary.csv, the plots and report.md of the study directory ``out``
    from what its case directories hold; returns (the case rows, the plot paths)."""
    from deploy.study_report import aggregate, identical_groups, summary_columns, write_csv
    from world.metric_table import STUDY_COLUMNS

    rows = _rows(out, plan)
    cases_csv = write_csv(
        out / "cases.csv", ["case", *plan.names, "status", "run_dir", *STUDY_COLUMNS], rows
    )
    summary = aggregate(rows, plan.by, STUDY_COLUMNS)
    write_csv(out / "summary.csv", summary_columns(plan.by, STUDY_COLUMNS), summary)
    for group in identical_groups(summary, plan.by):
        print(
            f"swarm study: the seeds{f' of {group}' if group else ''} gave identical runs "
            "(every metric the same): "
            "nothing in this scenario depends on the seed there, so its ± 0 is no replication",
            file=sys.stderr,
        )
    plots: list[str] = []
    if any(r["status"] == "ok" for r in rows):
        try:
            plots = _plots(out, plan, cases_csv, replot)
        except (ValueError, OSError) as exc:
            print(f"swarm study: plots not written: {exc}", file=sys.stderr)
    else:  # nothing to draw: no plot of an earlier state of the directory stays
        for old in (out / "plots").glob("study_*.png"):
            old.unlink()
        (out / "plots" / "index.json").unlink(missing_ok=True)
    _report(out, plan, rows, summary, plots)
    return rows, plots


# --------------------------------------------------------------------------- running it


def _execute(plan: Plan, todo: list, out: Path, quiet: bool, kept: int) -> None:
    from deploy import study_exec
    from deploy.ui import StudyProgress

    spec = plan.spec
    with StudyProgress(len(plan.runs), enabled=not quiet, done=kept) as progress:

        def done(case: Any, status: str) -> None:
            detail = _detail(out, case, status)
            progress.case_done(status == "ok", f"case {case.index} {case.label}{detail}")

        if spec.executor == "dask":
            study_exec.run_dask(todo, out, spec, done)
        else:
            study_exec.run_local(todo, out, spec, done)


#: resolving the cases says how far it is after this long, and then as often (s)
_PLAN_NOTICE_S = 3.0


def _planning_progress(clock: Callable[[], float] | None = None) -> Callable[[int, int], None]:
    """A plan_study progress callback: a line on stderr every few seconds while the
    cases are being resolved (placing thousands of robots per case adds up), none for
    a plan that is quick."""
    import time

    now = clock or time.monotonic
    t0 = now()
    last = [t0]

    def report(done: int, total: int) -> None:
        t = now()
        if done < total and t - last[0] >= _PLAN_NOTICE_S:
            last[0] = t
            print(
                f"swarm study: resolving the cases' configs: {done}/{total}, {t - t0:.0f} s",
                file=sys.stderr,
                flush=True,
            )

    return report


def _detail(out: Path, case: Any, status: str) -> str:
    """What the progress line adds to a case, from its manifest: ``" [degraded]"`` for
    one that completed with faults (its run exited 3), ``" [status: why]"`` for one that
    failed."""
    from deploy.rundir import EXIT_DEGRADED
    from deploy.study_exec import MANIFEST, case_dir, read_json

    manifest = read_json(case_dir(out, case.id) / MANIFEST) or {}
    if status == "ok":
        return " [degraded]" if manifest.get("returncode") == EXIT_DEGRADED else ""
    reason = manifest.get("reason")
    why = f": {reason}" if reason and reason not in str(manifest.get("status")) else ""
    return f" [{status}{why}]"


def run_study(args: argparse.Namespace) -> int:
    """`swarm study`: 0 when every case is ok, 1 if some failed, 2 for an invalid
    study, 130 when interrupted, 143 when terminated (the finished cases are kept and tabulated)."""
    from deploy import study_exec
    from deploy.roles import set_title
    from deploy.sweep import StudyError, plan_study, sizes_text, spec_to_toml

    out = Path(args.out) if args.out else Path("runs") / f"study-{datetime.now(UTC):%Y%m%d-%H%M%S}"
    set_title(f"swarm study {out.name}")  # as a run's processes are titled (its cases are runs)
    try:
        if args.out is not None and not args.out.strip():
            raise StudyError("--out: an empty path (leave --out out for runs/study-<time>)")
        spec = spec_from_args(args, out)
        plan = plan_study(spec, progress=None if args.quiet else _planning_progress())
        _study_dir(out)
        with study_exec.study_lock(out):
            study_exec.clean_partials(out)
            write_study_file(out, spec_to_toml(spec))
            runs = plan.runs
            todo = [
                c
                for c in runs.values()
                if not study_exec.is_finished(out / "cases" / c.id, c.digest)
            ]
            kept = len(runs) - len(todo)
            sizes = sizes_text(plan_sizes(plan))
            n = len(plan.cases)
            print(
                f"swarm study: {n} case{'' if n == 1 else 's'} ({sizes}), {kept} finished already, "
                f"{len(todo)} to run ({spec.executor}) -> {out}",
                file=sys.stderr,
            )
            interrupted: int | None = None
            try:
                with _stop_signals_as_sigint() as stopped_by:
                    if todo:
                        _execute(plan, todo, out, args.quiet, kept)
            except KeyboardInterrupt:
                interrupted = 128 + (stopped_by[0] if stopped_by else signal.SIGINT)
                print("swarm study: interrupted; finished cases are kept", file=sys.stderr)
            except (OSError, ExceptionGroup) as exc:
                interrupted = 1
                print(
                    f"swarm study: stopped: {_os_error(exc)}; finished cases are kept",
                    file=sys.stderr,
                )
            rows, _ = write_outputs(out, plan, replot=args.replot)  # what finished, tabulated
    except StudyError as exc:
        print(f"swarm study: {exc}", file=sys.stderr)
        return 2
    except (OSError, ExceptionGroup) as exc:  # a full disk, a directory gone
        print(f"swarm study: {_os_error(exc)}", file=sys.stderr)
        return 1
    print(f"table: {out / 'cases.csv'}")
    print(f"summary: {out / 'summary.csv'}")
    print(f"report: {out / 'report.md'}")
    failed = [r for r in rows if r["status"] not in ("ok", "not run")]
    if interrupted is not None:
        return interrupted
    if failed:
        print(
            f"swarm study: {len(failed)} of {len(rows)} case(s) failed (run the study "
            "again to retry them; report.md lists them):",
            file=sys.stderr,
        )
        for r in failed[:_FAILED_SHOWN]:
            why = f": {r['reason']}" if r.get("reason") else ""
            print(
                f"  case {r['case']} {r['status']}{why} ({out / r['run_dir']}/swarm.log)",
                file=sys.stderr,
            )
        if len(failed) > _FAILED_SHOWN:
            print(f"  … and {len(failed) - _FAILED_SHOWN} more", file=sys.stderr)
        return 1
    return 0


def _os_error(exc: BaseException) -> OSError:
    """The OSError that stopped the study: ``exc``, or the first one in the group the
    cases' task group raised; any other exception goes on up (a bug, with its
    traceback)."""
    if isinstance(exc, OSError):
        return exc
    if isinstance(exc, BaseExceptionGroup):
        matched, rest = exc.split(OSError)
        if matched is not None and rest is None:
            return _os_error(matched.exceptions[0])
    raise exc


@contextlib.contextmanager
def _stop_signals_as_sigint() -> Iterator[list[int]]:
    """SIGTERM (``kill PID``, ``timeout``, a batch system's stop) and SIGHUP (the
    terminal closed) handled as Ctrl-C while the cases run: the running ones are
    stopped, the finished ones tabulated. Yields a list that holds the signal once one
    came (the study then exits 128 + it: 143, 129; 130 for Ctrl-C)."""
    got: list[int] = []

    def on_stop(sig: int, _frame: Any) -> None:
        got.append(sig)
        os.kill(os.getpid(), signal.SIGINT)  # asyncio's and KeyboardInterrupt's path

    from deploy.roles import STOP_SIGNALS

    caught = [sig for sig in STOP_SIGNALS if sig != signal.SIGINT]
    try:
        previous = {sig: signal.signal(sig, on_stop) for sig in caught}
        if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
            # A job started with `&` by a script inherits SIGINT ignored: the SIGINT
            # above would be thrown away and the study run on to its end. Python's own
            # handler (asyncio's runner takes it over, as it does in a terminal).
            previous[signal.SIGINT] = signal.signal(signal.SIGINT, signal.default_int_handler)
    except ValueError:  # not the main thread: leave them as they are
        yield got
        return
    try:
        yield got
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def write_study_file(out: Path, text: str) -> Path:
    """``out/study.toml`` replaced whole (a temporary file renamed over it): a study
    killed while writing it leaves the one it had, and ``swarm study --out DIR`` can
    resume it still."""
    path = out / STUDY_FILE
    tmp = path.with_name(f".{STUDY_FILE}.tmp-{os.getpid()}")
    try:
        tmp.write_text(text)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def _study_dir(out: Path) -> None:
    """Make the study directory ``out``; a StudyError if it cannot be one (a run's
    directory among them: `swarm run` refuses a study's, for the same reason)."""
    from deploy.rundir import RUN_MARKERS, dir_problem
    from deploy.sweep import StudyError

    held = [name for name in RUN_MARKERS if (out / name).exists()]
    if held and not (out / STUDY_FILE).exists():
        raise StudyError(f"--out {out}: holds a run ({held[0]}); a study needs its own directory")
    if (problem := dir_problem(out, "--out")) is not None:
        raise StudyError(problem)


def plan_sizes(plan: Plan) -> dict[str, int]:
    """Swept key -> how many values it has."""
    return {k: len(v) for k, v in _swept_values(plan).items()}


def _swept_values(plan: Plan) -> dict[str, list[Any]]:
    out: dict[str, list[Any]] = {k: [] for k in plan.names}
    for case in plan.cases:
        for k, v in case.params.items():
            if v not in out[k]:
                out[k].append(v)
    return out
