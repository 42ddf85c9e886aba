"""What `swarm run` and `swarm study` show on the terminal: rich there, plain lines elsewhere.

On a terminal (the stream is a tty) a run shows a `rich` progress bar with the simulated
time, the real-time factor, the contact events and deadline misses so far, and ends
with its summary as a table whose status line and unsafe rows are coloured; a study
shows its cases done, failed and the ETA. When the stream is not a terminal (a pipe, a
file, CI) the same calls write today's plain lines, which logs keep and tests read:

    progress: 30% (tick 21/70, 0.3 s)                 # RunProgress, one line per 10 %
    [#########---------------------] 3/10 cases (1 failed), 12 s, eta 28 s  (...)
    the plain summary of deploy.rundir.summary_table

`FORCE_COLOR` does not turn the rich form on in a pipe: whether the stream is a tty
decides (a test passes its own ``rich.console.Console`` to choose). `swarm run --quiet`
shows neither (the caller passes ``enabled=False`` or does not print the summary).
"""

from __future__ import annotations

import contextlib
import logging
import os
import sys
import time
from collections.abc import Callable, Iterator, Mapping
from typing import IO, Any

from rich import box
from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    ProgressColumn,
    Task,
    TaskProgressColumn,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.table import Table
from rich.text import Text

log = logging.getLogger("swarm.ui")

__all__ = [
    "FAULT_KEYS",
    "UNSAFE_KEYS",
    "RunProgress",
    "StudyProgress",
    "console_for",
    "interactive",
    "print_summary",
    "status_text",
    "summary_renderable",
    "value_style",
]

#: Summary rows that flag an unsafe run when > 0 (red on a terminal, green at 0).
UNSAFE_KEYS = frozenset(
    {
        "collisions",
        "collisions_from_safe_starts",
        "initial_unsafe_pairs",
        "sense_range_short_robots",
        "deadline_misses",
    }
)
#: Summary rows of faults and drops: yellow on a terminal when > 0.
FAULT_KEYS = frozenset(
    {
        "agents_failed",
        "agent_restarts",
        "transport_outages",
        "beacons_lost_in_transport",
        "bad_messages",
        "qp_fail_safe",
    }
)


def console_for(stream: IO[str] | None = None) -> Console:
    """A console on ``stream`` (default: stderr) that is a terminal iff the stream is a tty."""
    out = sys.stderr if stream is None else stream
    try:
        tty = bool(out.isatty())
    except (AttributeError, ValueError):
        tty = False
    if stream is None:
        return Console(stderr=True, force_terminal=tty)
    return Console(file=stream, force_terminal=tty)


def interactive(console: Console) -> bool:
    """Whether ``console`` gets the rich form (a terminal that understands escapes)."""
    return console.is_terminal and not console.is_dumb_terminal


def _plain(console: Console, line: str) -> None:
    say(line, console.file)


@contextlib.contextmanager
def shown(console: Console | IO[str]) -> Iterator[None]:
    """What is drawn within never fails the command: a stream that is gone (a closed
    pipe, `| head -1`, a full disk) ends the display; what it would have shown is in
    the run's files. Its descriptor is pointed at /dev/null, so that later writes and
    the interpreter's last flush do not fail either (Python exits 120 when that flush
    fails)."""
    try:
        yield
    except OSError as exc:
        stream = console.file if isinstance(console, Console) else console
        try:
            devnull = os.open(os.devnull, os.O_WRONLY)
            try:
                os.dup2(devnull, stream.fileno())
            finally:
                os.close(devnull)
        except (OSError, ValueError, AttributeError):  # no descriptor (a StringIO)
            pass
        log.info("display stopped: %s", exc)


# --------------------------------------------------------------------------- runs


class _Column(ProgressColumn):
    """A column drawn from the task by a function (Task -> Text)."""

    def __init__(self, render: Callable[[Task], Text]) -> None:
        super().__init__()
        self._render = render

    def render(self, task: Task) -> Text:
        return self._render(task)


def _count(name: str, danger: str, label: str) -> Callable[[Task], Text]:
    def render(task: Task) -> Text:
        value = task.fields.get(name)
        if value is None:
            return Text(f"{label} —", style="dim")
        return Text(f"{label} {value}", style=danger if value > 0 else "green")

    return render


def _sim_time(task: Task) -> Text:
    t, total = task.fields.get("t_s"), task.fields.get("total_s")
    if t is None:
        return Text(f"tick {int(task.completed)}/{int(task.total or 0)}")
    of = f"/{total:.1f}" if total is not None else ""
    return Text(f"t {t:.1f}{of} s")


def _rate(task: Task) -> Text:
    rtf = task.fields.get("rtf")
    return Text("× —" if rtf is None else f"×{rtf:.1f}", style="cyan")  # of real time


class RunProgress:
    """The progress of one run; the launcher's progress callback.

    Called as ``progress(k, total_k, wall_s)`` (tick k of total_k, wall time since the
    launch in s), optionally with the simulated time ``t_s`` and the running counts
    ``collisions`` and ``deadline_misses`` of protocol.messages.Progress. Without
    ``t_s`` the simulated time is k / total_k of ``duration_s`` when that is given.
    Closes itself at the last tick; :meth:`close` (or the ``with`` block) ends the
    display of a run that stopped early.
    """

    def __init__(
        self,
        enabled: bool = True,
        *,
        duration_s: float | None = None,
        console: Console | None = None,
    ) -> None:
        self.enabled = enabled
        self.duration_s = duration_s
        self.console = console if console is not None else console_for()
        self.tty = interactive(self.console)
        self._last_decile = -1
        self._bar: Progress | None = None
        self._task: Any = None
        self._closed = False

    def __enter__(self) -> RunProgress:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def __call__(
        self,
        k: int,
        total: int,
        wall: float,
        t_s: float | None = None,
        *,
        collisions: int | None = None,
        deadline_misses: int | None = None,
    ) -> None:
        if not self.enabled or total <= 0 or self._closed:
            return
        with shown(self.console):
            self._show(k, total, wall, t_s, collisions, deadline_misses)
            return
        self.enabled = False  # the stream is gone

    def _show(
        self,
        k: int,
        total: int,
        wall: float,
        t_s: float | None,
        collisions: int | None,
        deadline_misses: int | None,
    ) -> None:
        frac = min(1.0, k / total)
        if not self.tty:
            decile = int(frac * 10)
            if decile != self._last_decile:
                self._last_decile = decile
                _plain(self.console, f"progress: {frac:.0%} (tick {k}/{total}, {wall:.1f} s)")
            return
        if t_s is None and self.duration_s is not None:
            t_s = frac * self.duration_s
        rtf = t_s / wall if t_s is not None and wall > 0 else None
        bar = self._start(total)
        bar.update(
            self._task,
            completed=min(k, total),
            total=total,
            t_s=t_s,
            rtf=rtf,
            collisions=collisions,
            deadline_misses=deadline_misses,
        )
        bar.refresh()
        if k >= total:
            self.close()

    def _start(self, total: int) -> Progress:
        if self._bar is None:
            self._bar = Progress(
                # One line of ~75 columns: it fits 80, where a bar of 40 columns,
                # the elapsed time and longer labels made it wrap over 3 lines.
                TextColumn("[bold]run"),
                BarColumn(bar_width=12),
                TaskProgressColumn(),
                _Column(_sim_time),
                _Column(_rate),
                _Column(_count("collisions", "bold red", "collisions")),
                _Column(_count("deadline_misses", "bold yellow", "misses")),
                TextColumn("eta"),
                TimeRemainingColumn(),
                console=self.console,
                auto_refresh=False,  # drawn on each update: no thread
                redirect_stdout=False,
                redirect_stderr=False,
            )
            self._task = self._bar.add_task(
                "run", total=total, total_s=self.duration_s, t_s=None, rtf=None
            )
            self._bar.start()
        return self._bar

    def close(self) -> None:
        """End the display (idempotent); later calls draw nothing."""
        self._closed = True
        if self._bar is not None:
            with shown(self.console):
                self._bar.stop()
            self._bar = None


# --------------------------------------------------------------------------- studies


def _failed(task: Task) -> Text:
    n = int(task.fields.get("failed", 0))
    return Text(f"{n} failed", style="bold red" if n else "green")


class StudyProgress:
    """The progress of a study: cases done, failed, the ETA.

    ``total`` cases, of which ``done`` (``failed`` of them failed) are already finished
    when it starts (a resumed study); the ETA counts only the cases done since. Call
    :meth:`case_done` as each case ends, :meth:`close` at the end (or use ``with``).
    ``clock`` (s) is the wall clock, passed in for tests.
    """

    def __init__(
        self,
        total: int,
        *,
        enabled: bool = True,
        done: int = 0,
        failed: int = 0,
        console: Console | None = None,
        clock: Callable[[], float] = time.perf_counter,
    ) -> None:
        if total < 0 or not 0 <= failed <= done <= total:
            raise ValueError(
                f"total, done, failed: need 0 <= failed <= done <= total, got "
                f"{total}, {done}, {failed}"
            )
        self.total, self.done, self.failed = total, done, failed
        self.enabled = enabled
        self.console = console if console is not None else console_for()
        self.tty = interactive(self.console)
        self._clock = clock
        self._t0 = clock()
        self._done_at_start = done
        self._bar: Progress | None = None
        self._task: Any = None

    def __enter__(self) -> StudyProgress:
        if self.enabled and self.tty:  # the bar from the start, not after the first case
            self._start().refresh()
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    @property
    def eta_s(self) -> float | None:
        """Seconds left at the pace of the cases done since the start (None before one)."""
        ran = self.done - self._done_at_start
        if ran <= 0:
            return None
        return (self._clock() - self._t0) / ran * (self.total - self.done)

    def case_done(self, ok: bool, label: str = "") -> None:
        """One more case finished (``ok`` or failed); ``label`` names it in the plain line."""
        self.done += 1
        self.failed += not ok
        if not self.enabled:
            return
        if not self.tty:
            _plain(self.console, self.plain_line(ok, label))
            return
        with shown(self.console):
            bar = self._start()
            bar.update(self._task, completed=self.done, failed=self.failed)
            bar.refresh()

    def plain_line(self, ok: bool = True, label: str = "") -> str:
        """``[###---] 3/10 cases (1 failed), 12 s, eta 28 s  (label: ok)``."""
        width = 30
        fill = int(width * self.done / self.total) if self.total else width
        eta = self.eta_s
        eta_text = f"{eta:.0f} s" if eta is not None else "—"
        line = (
            f"[{'#' * fill}{'-' * (width - fill)}] {self.done}/{self.total} cases "
            f"({self.failed} failed), {self._clock() - self._t0:.0f} s, eta {eta_text}"
        )
        if label:
            line += f"  ({label}: {'ok' if ok else 'FAILED'})"
        return line

    def _start(self) -> Progress:
        if self._bar is None:
            self._bar = Progress(
                TextColumn("[bold]study"),
                BarColumn(),
                MofNCompleteColumn(),
                TextColumn("cases"),
                _Column(_failed),
                TimeElapsedColumn(),
                TextColumn("eta"),
                TimeRemainingColumn(),
                console=self.console,
                auto_refresh=False,
                redirect_stdout=False,
                redirect_stderr=False,
                get_time=self._clock,
            )
            self._task = self._bar.add_task(
                "study", total=self.total, completed=self.done, failed=self.failed
            )
            self._bar.start()
        return self._bar

    def close(self) -> None:
        """End the display (idempotent)."""
        if self._bar is not None:
            with shown(self.console):
                self._bar.stop()
            self._bar = None


# --------------------------------------------------------------------------- summary


def value_style(name: str, value: Any) -> str:
    """The style of a summary value: unsafe counts red (green at 0), faults yellow."""
    if name in UNSAFE_KEYS and isinstance(value, int | float):
        return "bold red" if value > 0 else "green"
    if name in FAULT_KEYS and isinstance(value, int | float) and value > 0:
        return "bold yellow"
    return ""


def status_text(status: str) -> Text:
    """A run_status line, coloured: complete green, DEGRADED yellow, INCOMPLETE and
    INSECURE red."""
    text = Text(status)
    if status.startswith("complete"):
        text.stylize("bold green", 0, len("complete"))
    text.highlight_words(["DEGRADED"], "bold yellow")
    text.highlight_words(["INCOMPLETE", "INSECURE"], "bold red")
    return text


def summary_renderable(metrics: Mapping[str, Any]) -> Table:
    """The summary of deploy.rundir.summary_table as a rich table: the status line as
    its title, one row per summary metric of world/metric_table.py."""
    from deploy.rundir import run_status
    from world.metric_table import SUMMARY_ROWS

    table = Table(
        title=Text.assemble(("run: ", "bold"), status_text(run_status(dict(metrics)))),
        title_justify="left",
        box=box.SIMPLE_HEAD,
        show_edge=False,
    )
    table.add_column("metric")
    table.add_column("value", justify="right")
    for m in SUMMARY_ROWS:
        value = metrics.get(m.name)
        label = Text(("  " if m.indent else "") + m.title, style="dim" if m.indent else "")
        style = value_style(m.name, value)
        if style:
            label.stylize(style)
        table.add_row(label, Text(m.text(metrics), style=style))
    return table


def print_summary(metrics: Mapping[str, Any], console: Console | None = None) -> None:
    """Print a run's summary: the rich table on a terminal, else the plain text of
    deploy.rundir.summary_table (default console: stdout)."""
    from deploy.rundir import summary_table

    console = console if console is not None else console_for(sys.stdout)
    if interactive(console):
        with shown(console):
            console.print(summary_renderable(metrics))
    else:
        _plain(console, summary_table(dict(metrics)))


def say(line: str, stream: IO[str] | None = None) -> None:
    """Print ``line`` to ``stream`` (default stdout) as :func:`shown` draws: a stream that
    is gone does not fail the command."""
    out = sys.stdout if stream is None else stream
    with shown(out):
        print(line, file=out, flush=True)
