"""One run, start to finish, and the run directory it leaves behind.

runs/<run-id>/
  config.json      the resolved configuration (every robot explicit)
  metrics.json     SPEC §8 metrics (+ wall_total_s, real_time_factor)
  trajectory.npz   per-tick positions, velocities, commands, logical links
  events.jsonl     the event log (scenario events, deadline misses, the end)
  figures/*.png    Figs. 7, 8, 9 of the paper's kind, degree, loss, separation
  logs/*.log       one log per process (distributed runs)
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import signal
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

from deploy.config import SwarmConfig
from world.metric_table import SUMMARY_ROWS

if TYPE_CHECKING:
    from deploy.launcher import Zygote
    from deploy.supervisor import RunFailed

log = logging.getLogger("swarm.run")


def dir_problem(path: Path, flag: str) -> str | None:
    """Make ``path`` a directory that exists (made if need be) and is writable; what is
    wrong with it otherwise, for the flag ``flag`` that named it (None: nothing)."""
    import os

    if path.exists() and not path.is_dir():
        return f"{flag} {path}: exists and is not a directory"
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        return f"{flag} {path}: cannot make it ({exc.strerror or exc})"
    if not os.access(path, os.W_OK | os.X_OK):
        return f"{flag} {path}: not writable"
    return None


#: the exit status of a run that completed with faults (``degraded`` in metrics.json: an
#: agent failed, the router went away): its outputs are whole, its conditions were not
EXIT_DEGRADED = 3


def read_json(path: Path) -> dict[str, Any] | None:
    """A JSON object from ``path``; None if it is missing or not a JSON object."""
    try:
        value = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return value if isinstance(value, dict) else None


#: the endpoints a run's clients connect to, one per line: the embedded router's port
#: is chosen at random, and `swarm inject` finds it here
CONNECT_FILE = "connect.txt"


def write_connect(out_dir: Path, connect: list[str]) -> None:
    """Record ``connect`` in ``out_dir``/connect.txt."""
    (out_dir / CONNECT_FILE).write_text("".join(f"{ep}\n" for ep in connect))


def read_connect(out_dir: Path) -> list[str]:
    """The endpoints recorded in ``out_dir``/connect.txt; [] when there is none.
    ValueError naming the file when it is there but cannot be read."""
    path = out_dir / CONNECT_FILE
    try:
        text = path.read_text()
    except FileNotFoundError:
        return []
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: cannot be read ({exc})") from exc
    return [line.strip() for line in text.splitlines() if line.strip()]


#: what makes a directory hold a run (`swarm run` moves such a directory aside)
RUN_MARKERS = ("metrics.json", "recording.mcap", "trajectory.npz", "events.jsonl")


def set_aside(out: Path) -> Path | None:
    """Move an earlier run out of the way of a new one in ``out``: to ``out.1`` (or the
    first free ``out.N``). A re-run into the same directory would otherwise overwrite
    the earlier run and leave its other files (figures, logs of more agents, keys) mixed
    with the new run's. None when ``out`` holds no run (absent, empty, anything else).
    ValueError when ``out`` is the working directory or holds it (it cannot move), or
    the move fails."""
    if not any((out / name).exists() for name in RUN_MARKERS):
        return None
    if Path.cwd().resolve().is_relative_to(out.resolve()):
        raise ValueError(f"{out} holds an earlier run and the working directory: give --out")
    n = 1
    while (aside := out.with_name(f"{out.name}.{n}")).exists():
        n += 1
    try:
        out.rename(aside)
    except OSError as exc:
        raise ValueError(f"{out} holds an earlier run, not moved to {aside}: {exc}") from exc
    return aside


def run_status(metrics: dict[str, Any]) -> str:
    """One line: complete or not, and why a complete run is degraded (faults it had)."""
    if not metrics.get("complete", True):
        # One line: metrics.json keeps the whole reason (with a log's last lines).
        reason = str(metrics.get("incomplete_reason") or "").strip() or "the run did not finish"
        first = reason.splitlines()[0]
        head, _, log_path = first.partition("; last lines of ")
        return (
            f"INCOMPLETE: {head} (see {log_path.rstrip(':')})"
            if log_path
            else f"INCOMPLETE: {first}"
        )
    faults = []
    if metrics.get("agents_failed"):
        robots = sorted({f["robot"] for f in metrics.get("agent_failures", [])})
        faults.append(f"{metrics['agents_failed']} agent failure(s) (robots {robots})")
    if metrics.get("transport_outages"):
        faults.append(
            f"{metrics['transport_outages']} transport outage(s), "
            f"{metrics.get('transport_outage_s', 0.0):.1f} s"
        )
    if faults:
        status = f"DEGRADED: {'; '.join(faults)}"
    else:
        status = "DEGRADED (see metrics.json)" if metrics.get("degraded") else "complete"
    if metrics.get("authenticated") is False:
        status += "; INSECURE: messages were not authenticated (--insecure)"
    return status


def summary_table(metrics: dict[str, Any]) -> str:
    """The run's status line, then one row per summary metric of world/metric_table.py
    (its title, its value in its format; a sub-row is indented under the row above)."""
    rows = [(("  " if m.indent else "") + m.title, m.text(metrics)) for m in SUMMARY_ROWS]
    width = max(len(label) for label, _ in rows)
    lines = [f"  {label:<{width}}  {text}" for label, text in rows]
    return "\n".join([f"  {'run':<{width}}  {run_status(metrics)}", *lines])


def write_world_outputs(core: Any, metrics: dict[str, Any], out: Path) -> None:
    """What the world writes: trajectory, metrics (called by both backends)."""
    out.mkdir(parents=True, exist_ok=True)
    core.record.recorder.save(out / "trajectory.npz")
    _write_json(out / "metrics.json", metrics)


def _write_json(path: Path, obj: dict[str, Any]) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(obj, indent=2, sort_keys=True, allow_nan=False))
    tmp.replace(path)


def run_swarm(
    cfg: SwarmConfig,
    out: Path,
    connect: list[str] | None = None,
    figures: bool = True,
    quiet: bool = False,
    progress: Callable[..., None] | None = None,
    zygote: Zygote | None = None,
    swarm_key: Path | None = None,
    insecure: bool = False,
    secure: bool = False,
    tls_ca: str = "",
    live_port: int = 0,
) -> int:
    """`swarm run`: returns the exit status (0 ok, 1 the run failed, :data:`EXIT_DEGRADED`
    a complete run that had faults, 128 + the signal when interrupted: 130 for Ctrl-C,
    143 for SIGTERM, 129 for SIGHUP, as `swarm study`).
    ``live_port`` > 0: the world serves the Foxglove live view there (--live).

    ``progress(k, total_k, wall_s)``: called as the run goes (deploy.ui.RunProgress; the
    in-process backend also gives the simulated time and, as keywords, the collisions
    and deadline misses so far).
    ``zygote``: one already started (deploy.children.Zygote), for the zenoh backend.
    ``swarm_key``: the key file to authenticate with (default: a new one in ``out``);
    ``insecure``: no authentication at all; ``secure``: user/password and access control
    on the embedded router; ``tls_ca``: the CA of the ``tls/`` routers of ``connect``.
    """
    from deploy.launcher import Interrupted, RunFailed, launch

    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(cfg.to_json())
    t0 = time.perf_counter()
    _say_start(cfg, out, live_port, quiet, insecure)
    if cfg.agent.controller == "safe":
        # Compile the convex program once, here, so that no agent pays for cvxpy.
        from deploy.build import compiled_controller

        compiled_controller(cfg)
    try:
        if cfg.backend == "inproc":
            if zygote is not None:
                zygote.stop()  # not needed after all (the scenario chose inproc)
            with _signals_interrupt():
                metrics = _run_inproc(cfg, out, progress)
        else:
            key = None if insecure else (swarm_key or _new_swarm_key(out))
            metrics = asyncio.run(
                launch(
                    cfg,
                    out,
                    connect,
                    on_progress=progress,
                    zygote=zygote,
                    swarm_key=key,
                    secure=secure,
                    live_port=live_port,
                    tls_ca=tls_ca,
                )
            )
    except Interrupted as exc:
        print(f"swarm run: {exc}; all processes stopped", file=sys.stderr)
        write_partial_outputs(cfg, out, str(exc), figures, quiet)
        return 128 + exc.signum
    except RunFailed as exc:
        print(f"swarm run: FAILED: {exc}", file=sys.stderr)
        if exc.role == "world" or not (out / "metrics.json").exists():
            write_partial_outputs(cfg, out, failure_reason(exc), figures, quiet)
        _log_run_failed(out, exc)
        return 1
    except OSError as exc:  # the run directory: a full disk, a file that cannot be written
        print(f"swarm run: FAILED: {out}: {exc}", file=sys.stderr)
        write_partial_outputs(cfg, out, f"{out}: {exc}", figures, quiet)
        return 1
    return _finish(cfg, out, metrics, time.perf_counter() - t0, figures, quiet)


def _say_start(cfg: SwarmConfig, out: Path, live_port: int, quiet: bool, insecure: bool) -> None:
    """The run's first lines on stderr: what runs, where it goes, its live view; and,
    under --quiet too, that nothing is authenticated (SPEC §10: --insecure, loudly)."""
    if insecure and cfg.backend != "inproc":
        print(
            "swarm run: authentication is OFF (--insecure): anyone on the router can speak "
            "for any robot or the world",
            file=sys.stderr,
        )
    if quiet:
        return
    print(
        f"swarm run {cfg.run_id}: {len(cfg.robots)} robots, {cfg.world.duration:g} s, "
        f"{cfg.clock} clock, {cfg.backend} backend, controller {cfg.agent.controller} "
        f"-> {out}",
        file=sys.stderr,
    )
    if live_port:
        from world.recording import LIVE_HOST

        print(
            f"live view: ws://{LIVE_HOST}:{live_port} (Foxglove: Open connection, "
            "Foxglove WebSocket)",
            file=sys.stderr,
        )


def _finish(
    cfg: SwarmConfig, out: Path, metrics: dict[str, Any], wall: float, figures: bool, quiet: bool
) -> int:
    """A complete run's last steps: the launcher's metrics, the figures, the summary;
    the exit status. metrics.json is written first whatever comes; a stop signal
    (SIGINT, SIGTERM, SIGHUP) then ends the figures (their second interpreter with them)
    and the command, after the summary: 128 + the signal (it used to end the command
    with no word, leaving the second interpreter drawing on its own). A process that
    failed after the world's outputs (``shutdown_failures``): one line, 1; a run with
    faults (``degraded``): one line, :data:`EXIT_DEGRADED`."""
    metrics["wall_total_s"] = wall
    metrics["real_time_factor"] = metrics["duration_s"] / wall if wall > 0 else None
    metrics.update(density_metrics(cfg))
    with signals_held() as held:
        _write_json(out / "metrics.json", metrics)
    stopped_by = held.signum
    if figures and stopped_by is None:
        stopped_by = draw_figures(out, "swarm run")
    if not quiet:
        from deploy.ui import say

        print_summary(metrics)
        say(f"run directory: {out}")
    if stopped_by is not None:
        return 128 + stopped_by
    if metrics.get("shutdown_failures"):
        failed = ", ".join(f"{f['process']} {f['reason']}" for f in metrics["shutdown_failures"])
        print(
            f"swarm run: FAILED at shutdown, after the outputs were written: {failed} "
            f"(shutdown_failures in {out / 'metrics.json'}; logs in {out / 'logs'})",
            file=sys.stderr,
        )
        return 1
    return degraded_exit(metrics, "swarm run")


def degraded_exit(metrics: dict[str, Any], command: str) -> int:
    """A complete run's exit status: 0, or :data:`EXIT_DEGRADED` with one line on stderr
    (under ``--quiet`` too) when it had faults: a lost agent or router is never an exit
    status 0."""
    if not metrics.get("degraded"):
        return 0
    print(
        f"{command}: {run_status(metrics)}; the outputs are complete (exit status {EXIT_DEGRADED})",
        file=sys.stderr,
    )
    return EXIT_DEGRADED


def draw_figures(out: Path, command: str) -> int | None:
    """The run's figures in ``out/figures``, or one line saying why not: they cannot be
    drawn, or a stop signal came (returned; the drawing and its second interpreter are
    ended, and ``swarm report`` draws them later)."""
    from deploy.figures import IDLE_JOBS, make_run_figures
    from deploy.supervisor import Interrupted

    try:
        with _signals_interrupt():
            make_run_figures(out, jobs=IDLE_JOBS)
    except Interrupted as exc:
        print(
            f"{command}: {exc} while drawing the figures; the run's outputs are written "
            f"(`swarm report {out}` draws them)",
            file=sys.stderr,
        )
        return exc.signum
    except (ValueError, OSError) as exc:
        print(f"{command}: figures not written: {exc}", file=sys.stderr)
    return None


def _log_run_failed(out: Path, exc: RunFailed) -> None:
    """events.jsonl's last line: ``run_failed`` with the process that ended the run and
    why, at the end of what was recorded. A world or zygote that died wrote no line of
    its own: events.jsonl said nothing of the failure that metrics.json reports."""
    from world.recorder import EventLog

    try:
        t = float(json.loads((out / "metrics.json").read_text()).get("duration_s") or 0.0)
    except (OSError, ValueError, TypeError, AttributeError):
        t = 0.0
    try:
        with EventLog(out / "events.jsonl") as lines:
            process = exc.name or exc.role or "a process"
            lines.log(t, "run_failed", process=process, reason=failure_reason(exc))
    except (OSError, ValueError) as err:
        print(f"swarm run: events.jsonl not updated: {err}", file=sys.stderr)


def failure_reason(exc: RunFailed) -> str:
    """metrics.json's ``incomplete_reason`` for a failed run: the failure (with the log
    lines it quotes), led by the process that ended it unless it names it already
    ("world hung: ...", not "world died: world hung: ...")."""
    who = exc.name or exc.role or "a process"
    return str(exc) if str(exc).startswith(who) else f"{who} died: {exc}"


def density_metrics(cfg: SwarmConfig) -> dict[str, float]:
    """area_m2 and density_per_m2 of a resolved config: the area of the scenario (m²)
    and its density (robots per m²)."""
    w, h = cfg.world.area
    return {"area_m2": w * h, "density_per_m2": len(cfg.robots) / (w * h)}


def _new_swarm_key(out: Path) -> Path:
    """A fresh random swarm key in the run directory (mode 0600)."""
    from protocol.auth import new_swarm_key, write_key_file

    return write_key_file(out / "swarm.key", new_swarm_key().hex() + "\n")


def write_partial_outputs(
    cfg: SwarmConfig,
    out: Path,
    reason: str,
    figures: bool,
    quiet: bool,
    command: str = "swarm run",
) -> None:
    """What a run that did not complete leaves: metrics (``complete: false``), the
    trajectory and figures of the part that ran, rebuilt from recording.mcap; when
    nothing was recorded (the run failed or was stopped while starting), a metrics.json
    that says so (deploy.report.unrecorded_metrics). Never raises. ``command`` starts
    the lines it prints."""
    from deploy.report import read_events, salvage, unrecorded_metrics

    # A second Ctrl-C (or SIGTERM) while the outputs are written waits for them: it left
    # no metrics.json, so that `swarm inject` took the run for one still going. It ends
    # the figures, which come after.
    with signals_held() as held:
        metrics = salvage(out, reason, figures=False)
        if metrics is None:
            metrics = unrecorded_metrics(cfg, reason, read_events(out / "events.jsonl"))
            try:
                _write_json(out / "metrics.json", metrics)
            except (OSError, ValueError) as exc:  # ValueError: a value JSON cannot hold
                print(f"{command}: metrics.json not written: {exc}", file=sys.stderr)
            else:
                print(
                    f"{command}: nothing recorded in {out}; metrics.json says why "
                    "(complete: false)",
                    file=sys.stderr,
                )
        else:
            print(
                f"{command}: partial results written to {out} "
                f"({metrics.get('duration_s', 0.0):.1f} s simulated, complete: false)",
                file=sys.stderr,
            )
    recorded = (out / "trajectory.npz").exists()
    if figures and recorded and held.signum is None:
        draw_figures(out, command)
    if not quiet:
        print_summary(metrics)


def print_summary(metrics: dict[str, Any]) -> None:
    """The summary on stdout: a rich table on a terminal, else :func:`summary_table`."""
    from deploy.ui import print_summary as show

    show(metrics)


class _Held:
    """The first stop signal that :func:`signals_held` held back, if one came."""

    signum: int | None = None


@contextlib.contextmanager
def signals_held() -> Iterator[_Held]:
    """Within: SIGINT, SIGTERM and SIGHUP are noted, not acted on (the block writes what
    must not be cut short); the caller reads ``held.signum`` after. Nests (an inner
    block notes into its own)."""
    from deploy.roles import STOP_SIGNALS

    held = _Held()

    def note(signum: int, _frame: object) -> None:
        if held.signum is None:
            held.signum = signum

    before = {sig: signal.signal(sig, note) for sig in STOP_SIGNALS}
    try:
        yield held
    finally:
        for sig, handler in before.items():
            signal.signal(sig, handler)


@contextlib.contextmanager
def _signals_interrupt() -> Iterator[None]:
    """Within: SIGINT, SIGTERM and SIGHUP raise :class:`deploy.launcher.Interrupted` in this
    (the main) thread, so that an in-process run stopped by either is salvaged as the
    distributed one is (its launcher turns them into Interrupted too). Raised inside a
    compiled extension (an import's, the solver's), Interrupted can come out as another
    exception (``ImportError: initialization failed``; CI saw status 1 instead of 143):
    whatever escapes the block once a stop signal came is that signal."""
    from deploy.roles import STOP_SIGNALS
    from deploy.supervisor import Interrupted

    fired = _Held()

    def stop(signum: int, _frame: object) -> None:
        if fired.signum is None:
            fired.signum = signum
        raise Interrupted(signum)

    before = {sig: signal.signal(sig, stop) for sig in STOP_SIGNALS}
    try:
        yield
    except Exception as exc:
        if fired.signum is None or isinstance(exc, Interrupted):
            raise
        raise Interrupted(fired.signum) from exc
    finally:
        for sig, handler in before.items():
            signal.signal(sig, handler)


def _run_inproc(
    cfg: SwarmConfig, out: Path, progress: Callable[..., None] | None
) -> dict[str, Any]:
    from deploy.inproc import run_inproc
    from world.faults import FaultRecord
    from world.recorder import EventLog
    from world.recording import Recording, attach_recording

    events = EventLog(out / "events.jsonl")
    recordings: list[Recording] = []
    cores: list[Any] = []
    t0 = time.perf_counter()

    def on_core(core: Any) -> None:
        cores.append(core)
        recordings.append(attach_recording(core, out, cfg.to_json()))

    def on_tick(k: int, n: int) -> None:
        assert progress is not None
        record = cores[0].record  # the counts the world's ctl/progress carries
        progress(
            k,
            n,
            time.perf_counter() - t0,
            cores[0].t,
            collisions=int(record.metrics.computed()["collisions"]),
            deadline_misses=record.stats.deadline_misses,
        )

    try:
        core = run_inproc(cfg, events, on_tick if progress else None, on_core=on_core)
        wall = time.perf_counter() - t0
        metrics = core.summary(wall, complete=True, **FaultRecord(core.setup.n).metrics(0.0))
        events.log(core.t, "end", ok=True)
        recordings[0].close(metrics)
        write_world_outputs(core, metrics, out)
    finally:
        for recording in recordings:
            recording.close()  # idempotent; a failed run keeps what it recorded
        events.close()
    return metrics
