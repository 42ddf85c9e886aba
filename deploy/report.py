"""`swarm report RUN_DIR`: metrics.json, trajectory.npz and the figures from recording.mcap.

:func:`read_recording` reads a recording written by :class:`world.recording.Recording`
record by record with `mcap`'s stream reader, so that a file whose writer died (no
summary section, no footer, a chunk left open) is read up to its last flush and
reported as truncated instead of failing. :func:`rebuild` feeds the recorded tick
records to a fresh :class:`world.tick.RunRecord` built from the recorded
configuration — the same sequence the world fed its own, hence the same metrics and
trajectory bit for bit — and writes the run directory's outputs. :func:`salvage` is
what the launcher calls when the world died or the run was interrupted. A recording
without the world's summary has no fault keys: :func:`fault_metrics` replays them from
the run's events.jsonl, and :func:`unrecorded_metrics` is what a run that recorded
nothing at all leaves.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import struct
import sys
import zlib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from mcap.exceptions import McapError
from mcap.records import Channel, Footer, Message
from mcap.stream_reader import StreamReader

from deploy.config import config_from_json
from world.core import WorldSetup, setup_from_config
from world.faults import FaultRecord
from world.metric_table import LAUNCHER_KEYS, METRICS, NOT_RECORDED, Presence, misfit
from world.recorder import read_event_log
from world.recording import RECORDING_NAME, TOPICS
from world.tick import RunRecord, TickRecord, tick_from_plain

if TYPE_CHECKING:
    from deploy.config import SwarmConfig

log = logging.getLogger("swarm.report")

__all__ = [
    "Contents",
    "RecordingError",
    "add_report_parser",
    "cmd_report",
    "fault_metrics",
    "read_recording",
    "rebuild",
    "salvage",
    "unrecorded_metrics",
    "unrecovered_keys",
]


class RecordingError(ValueError):
    """A recording that cannot be read at all (missing, not MCAP, no config, no tick)."""


@dataclass
class Contents:
    """What a recording holds, in order. ``truncated``: the file ends without its
    footer (its writer died) or with an unreadable tail; what came before is here."""

    config_json: str
    ticks: list[TickRecord] = field(default_factory=list)  # every step, k = 0, 1, …
    final: TickRecord | None = None  # the sample after the last step, if recorded
    events: list[dict[str, Any]] = field(default_factory=list)  # events.jsonl objects
    summary: dict[str, Any] | None = None  # the world's metrics.json, if it completed
    truncated: bool = False
    wall_s: float | None = None  # the writer's wall clock at the last tick, s

    @property
    def last_t(self) -> float | None:
        last = self.final or (self.ticks[-1] if self.ticks else None)
        return None if last is None else last.t


# Errors of a file cut short: a record or chunk whose bytes end early or whose length
# field is the writer's placeholder for an open chunk (mcap raises, or a struct or a
# decompressor fails on the partial bytes).
_CUT_ERRORS: tuple[type[BaseException], ...] = (
    McapError,
    struct.error,
    EOFError,
    zlib.error,
    RuntimeError,  # lz4
)
try:  # mcap depends on zstandard; its error type is not a ValueError
    import zstandard

    _CUT_ERRORS = (*_CUT_ERRORS, zstandard.ZstdError)
except ImportError:  # pragma: no cover
    pass
# Errors of a message that does not decode (a CRC mismatch is a ValueError too): the
# file is read up to there as well, with a warning, since it is not what a cut explains.
_BAD_ERRORS: tuple[type[BaseException], ...] = (ValueError, KeyError, TypeError)


def decode_tick(msg: dict[str, Any], n: int, m: int) -> TickRecord:
    """A TickRecord from its /swarm/tick message (world.recording.tick_message)."""
    return tick_from_plain(msg, n, m)


class _Reader:
    """Accumulates the messages of a recording into :class:`Contents`."""

    def __init__(self) -> None:
        self.topics: dict[int, str] = {}
        self.contents: Contents | None = None
        self.setup: WorldSetup | None = None

    def on_record(self, record: Any) -> None:
        if isinstance(record, Channel):
            self.topics[record.id] = record.topic
        elif isinstance(record, Message):
            self._on_message(self.topics.get(record.channel_id), record.data)

    def _on_message(self, topic: str | None, data: bytes) -> None:
        if topic not in _WANTED:
            return
        msg = json.loads(data)
        if topic == TOPICS["config"]:
            if self.contents is None:
                text = msg["config_json"]
                self.setup = setup_from_config(config_from_json(text))
                self.contents = Contents(config_json=text)
            return
        c, setup = self.contents, self.setup
        if c is None or setup is None:
            raise RecordingError("recording: a message precedes the configuration")
        if topic == TOPICS["tick"]:
            m = int(np.asarray(setup.obstacle_radius).size)
            rec = decode_tick(msg, setup.n, m)
            if c.final is not None or rec.k != len(c.ticks):
                raise ValueError(f"tick {rec.k} out of order after {len(c.ticks)} ticks")
            if not math.isfinite(rec.t) or (c.ticks and not rec.t > c.ticks[-1].t):
                raise ValueError(f"tick {rec.k}: t = {rec.t!r} does not follow the tick before")
            if rec.final:
                c.final = rec
            else:
                c.ticks.append(rec)
            c.wall_s = float(msg["wall_s"])
        elif topic == TOPICS["events"]:
            if not isinstance(msg, dict) or not isinstance(msg.get("kind"), str):
                raise ValueError(f"an event that is not one: {str(msg)[:80]!r}")
            c.events.append(msg)
        elif topic == TOPICS["summary"]:
            summary = msg["metrics"]
            if not isinstance(summary, dict) or type(summary.get("complete", True)) is not bool:
                raise ValueError(f"a summary that is not a metrics.json: {str(summary)[:80]!r}")
            if (why := misfit(summary)) is not None:
                raise ValueError(f"a summary that is not a run's metrics.json ({why})")
            c.summary = summary


_WANTED = frozenset(TOPICS[k] for k in ("config", "tick", "events", "summary"))


class _Bounded:
    """A binary file whose reads never ask for more than the file still holds: a
    length field that damage made huge (a chunk's data length, say) gives a short read,
    which mcap reports as a cut (EndOfFile, a CRC mismatch), instead of a MemoryError
    allocating it."""

    def __init__(self, fh: Any, size: int) -> None:
        self._fh, self._size = fh, size

    def read(self, n: int = -1) -> bytes:
        left = max(0, self._size - self._fh.tell())
        return self._fh.read(left if n is None or n < 0 or n > left else n)

    def __getattr__(self, name: str) -> Any:  # seek, tell, … of the file itself
        return getattr(self._fh, name)


def read_recording(path: str | os.PathLike[str]) -> Contents:
    """Read recording.mcap up to its footer or to the end of what its writer flushed.

    Raises :class:`RecordingError` if the file is missing, is not MCAP or holds no
    configuration; a cut-short or corrupt tail only sets ``truncated``.
    """
    path = Path(path)
    reader = _Reader()
    complete = False
    try:
        fh = open(path, "rb")  # noqa: SIM115
    except OSError as exc:
        raise RecordingError(f"{path}: cannot open ({exc.strerror or exc})") from exc
    with fh:
        size = os.fstat(fh.fileno()).st_size
        # No record is longer than the file: a placeholder length (an open chunk) stops here.
        stream = StreamReader(
            _Bounded(fh, size), validate_crcs=True, record_size_limit=max(size, 1)
        )
        footer = False
        try:
            for record in stream.records:
                footer = footer or isinstance(record, Footer)
                reader.on_record(record)
            complete = footer  # and the closing magic after it was read
        except RecordingError:
            raise
        except (*_CUT_ERRORS, *_BAD_ERRORS) as exc:
            why = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
            if reader.contents is None:
                raise RecordingError(f"{path}: not a readable recording ({why})") from exc
            how = log.info if isinstance(exc, _CUT_ERRORS) else log.warning
            how("%s: read up to an unreadable tail (%s)", path, why)
    if reader.contents is None:
        raise RecordingError(f"{path}: no configuration recorded")
    reader.contents.truncated = not complete
    return reader.contents


@dataclass
class _Rebuilt:
    record: RunRecord  # what deploy.rundir.write_world_outputs reads of a core


def rebuild(
    run_dir: Path,
    *,
    figures: bool = True,
    incomplete_reason: str | None = None,
    out_dir: Path | None = None,
    keep_complete: bool = False,
) -> dict[str, Any]:
    """Rebuild metrics.json, trajectory.npz and the figures from run_dir/recording.mcap.

    Written to ``out_dir`` (default ``run_dir``), which also gets config.json and
    events.jsonl from the recording when it has none. Metrics: everything
    :meth:`RunRecord.summary` computes is recomputed, area_m2 and density_per_m2 come
    from the recorded config; the run-level keys only the world knew (wall_s, bad
    messages, faults, timings) come from the recorded summary, and the launcher's own
    timings (wall_total_s, real_time_factor) from the metrics.json it replaces, if that
    is of the same complete run. A
    recording without the summary or the final sample gives ``complete: false`` with
    ``incomplete_reason`` (the caller's, else where the recording ends); wall_s is then
    the writer's clock at the last tick and bad_messages null. A recording without the
    summary gets the fault keys :func:`fault_metrics` replays from run_dir/events.jsonl
    (the recording's events without that file); beacons_lost_in_transport and
    bad_messages_by_reason, which no event records, stay out. A whole recording keeps
    the world's own ``complete``/``incomplete_reason`` (true if it has none). Returns the
    metrics.
    Raises :class:`RecordingError` if there is nothing to rebuild from, or, with
    ``keep_complete``, if the metrics.json it would replace is of a complete run and the
    recording gives an incomplete one (a damaged or truncated file): nothing is written.
    """
    from deploy.rundir import density_metrics, write_world_outputs

    run_dir = Path(run_dir)
    out = Path(out_dir) if out_dir is not None else run_dir
    contents = read_recording(run_dir / RECORDING_NAME)
    if not contents.ticks and contents.final is None:
        raise RecordingError(f"{run_dir / RECORDING_NAME}: no tick recorded")
    cfg = config_from_json(contents.config_json)
    rr = RunRecord(setup_from_config(cfg))
    for rec in contents.ticks:
        rr.add(rec)
    if contents.final is not None:
        rr.finish(contents.final)
    faults: dict[str, Any] = {}
    if contents.summary is None:  # the world's own fault keys are lost: replay them
        events = read_events(run_dir / "events.jsonl")
        recorded = contents.events if events is None else events
        faults = fault_metrics(recorded, rr.setup.n, t_end=contents.last_t)
        end = next((e for e in reversed(recorded) if e.get("kind") == "end"), None)
        if end is not None and (wall := _wall(end)) is not None:
            faults["wall_s"] = wall  # to the world's end, past the last recorded tick
    earlier = _earlier_metrics(out)
    metrics = {**_metrics(rr, contents, incomplete_reason, faults), **density_metrics(cfg)}
    if keep_complete and earlier.get("complete") is True and not metrics["complete"]:
        raise RecordingError(
            f"{out / 'metrics.json'} is of a complete run ({earlier.get('ticks')} ticks) and "
            f"{run_dir / RECORDING_NAME} gives an incomplete one ({metrics.get('ticks')} "
            "ticks: damaged or cut short?); nothing replaced (--force replaces it)"
        )
    if incomplete_reason is None and not metrics["complete"]:
        metrics["incomplete_reason"] = (
            _earlier_reason(earlier, metrics["duration_s"]) or metrics["incomplete_reason"]
        )
    metrics = dict(sorted({**_launcher_timings(earlier, metrics), **metrics}.items()))
    out.mkdir(parents=True, exist_ok=True)
    write_world_outputs(_Rebuilt(rr), metrics, out)
    if not (out / "config.json").exists():
        (out / "config.json").write_text(contents.config_json)
    if not (out / "events.jsonl").exists():
        lines = "".join(json.dumps(e, allow_nan=False) + "\n" for e in contents.events)
        (out / "events.jsonl").write_text(lines)
    if figures:
        try:
            from deploy.figures import IDLE_JOBS, make_run_figures

            make_run_figures(out, jobs=IDLE_JOBS)
        except (ValueError, OSError) as exc:
            log.warning("figures not written: %s", exc)
    return metrics


def _earlier_metrics(out: Path) -> dict[str, Any]:
    """The metrics.json about to be replaced ({} if there is none or it is damaged)."""
    try:
        old = json.loads((out / "metrics.json").read_text())
    except (OSError, ValueError):
        return {}
    return old if isinstance(old, dict) else {}


def _earlier_reason(old: Mapping[str, Any], duration_s: float) -> str | None:
    """The incomplete_reason of the metrics.json about to be replaced, when that one is
    of this incomplete run (complete false, the same duration_s): the launcher knew why
    the run ended (the role that died, the interruption), which the recording does not
    say, so a second `swarm report` keeps it."""
    reason = old.get("incomplete_reason")
    if old.get("complete") is False and old.get("duration_s") == duration_s:
        return reason if isinstance(reason, str) and reason else None
    return None


def _launcher_timings(old: Mapping[str, Any], metrics: dict[str, Any]) -> dict[str, Any]:
    """What `swarm run` measured of this run and no recording holds (wall_total_s,
    real_time_factor), from the metrics.json about to be replaced (``old``), when that
    one is of the same complete run (the same duration_s); else nothing."""
    if not metrics["complete"] or not old.get("complete"):
        return {}
    if old.get("duration_s") != metrics["duration_s"]:
        return {}
    return {k: old[k] for k in LAUNCHER_KEYS if k in old}


def _metrics(
    rr: RunRecord, contents: Contents, incomplete_reason: str | None, faults: dict[str, Any]
) -> dict[str, Any]:
    """``faults`` (replayed from the events) stand in for the world's summary when the
    recording has none; a recorded summary's own fault keys are the world's word."""
    recorded = dict(contents.summary) if contents.summary is not None else dict(faults)
    wall = recorded.get("wall_s", contents.wall_s if contents.summary is None else None)
    computed = rr.summary({"wall_s": wall, "bad_messages": recorded.get("bad_messages")})
    metrics = {**recorded, **computed}
    if contents.summary is not None and contents.final is not None:
        # The recording is whole; the world may still have called its run incomplete.
        metrics["complete"] = bool(recorded.get("complete", True))
        if metrics["complete"]:
            metrics.pop("incomplete_reason", None)
    else:
        metrics["complete"] = False
        # duration_s: the state after the last recorded step (or the final sample).
        metrics["incomplete_reason"] = incomplete_reason or (
            f"recording ends at t = {computed['duration_s']:g} s without the world's summary"
        )
    return dict(sorted(metrics.items()))


def salvage(run_dir: Path, reason: str, figures: bool = True) -> dict[str, Any] | None:
    """What the launcher calls when the world died or the run was interrupted: rebuild
    the run directory's outputs from what was recorded. None, logged, if there is no
    readable recording; never raises for a bad or missing file."""
    path = Path(run_dir) / RECORDING_NAME
    if not path.is_file():
        log.warning("%s: no recording to salvage the run from", path)
        return None
    try:
        return rebuild(Path(run_dir), figures=figures, incomplete_reason=reason)
    except (ValueError, OSError, KeyError, TypeError) as exc:  # RecordingError is a ValueError
        log.warning("%s: nothing salvaged (%s: %s)", path, type(exc).__name__, exc)
        return None


def unrecorded_metrics(
    cfg: SwarmConfig, reason: str, events: list[dict[str, Any]] | None
) -> dict[str, Any]:
    """The metrics.json of a run that recorded no tick (it failed or was interrupted
    while starting): ``complete: false`` with ``incomplete_reason``, the configuration's
    robots, area_m2 and density_per_m2, ``ticks`` 0 and ``duration_s`` 0.0 (simulated
    time, of which there was none — not the duration planned, config.json has that),
    and the fault keys :func:`fault_metrics` replays from ``events`` (events.jsonl's
    objects; none without the file: the world never started)."""
    from deploy.rundir import density_metrics

    n = len(cfg.robots)
    faults = {} if events is None else fault_metrics(events, n)
    base = {"complete": False, "incomplete_reason": reason, "robots": n}
    out = {**faults, **base, "ticks": 0, "duration_s": 0.0, **density_metrics(cfg)}
    return dict(sorted(out.items()))


#: FaultRecord.metrics keys that no event records (the world's count of gaps in the
#: beacons' sequence numbers): a run replayed from its events leaves them out.
UNRECORDED_FAULT_KEYS = ("beacons_lost_in_transport",)


def fault_metrics(
    events: Iterable[Mapping[str, Any]], n_robots: int, t_end: float | None = None
) -> dict[str, Any]:
    """The fault keys of metrics.json, replayed from a run's events (events.jsonl's
    objects, in order) into a :class:`world.faults.FaultRecord`, as the world fed its
    own; its :meth:`~world.faults.FaultRecord.metrics` gives them (degraded included),
    less :data:`UNRECORDED_FAULT_KEYS`.

    agent_failed lines are failures; an agent_exit line just before the agent_failed
    of the same robot that it caused (reason "agent process …") gives that failure its
    status, as the world does; any other agent_exit attaches its status to the robot's
    latest failure. agent_restarted lines are restarts. A transport_restored line ends
    the outage its transport_outage line began after its ``outage_s`` (wall seconds,
    as the world measured it). An outage still open at the end counts up to the `end`
    line, in wall seconds (both lines carry ``wall_s``, since the first tick); without
    those (an older log, or no `end`: the world was killed), up to the later of
    ``t_end`` (the recording's last tick, s) and the last event's t, in simulated
    seconds from its start: under the sim clock, whose time stands still in an outage,
    a lower bound. A line that does not fit (no robot, one out of range, a bad field,
    a time that is not finite) is skipped with a warning: a replay never raises.
    """
    record = FaultRecord(n_robots)
    outage_since = 0.0
    outage_wall: float | None = None  # the open outage's start, wall s (if logged)
    end_wall: float | None = None  # the `end` line's wall_s
    pending: tuple[int, int] | None = None  # the agent_exit just before: (robot, status)
    t_last = 0.0 if t_end is None else float(t_end)
    for no, event in enumerate(events, start=1):
        kind = event.get("kind")
        try:
            t, robot, status, tick, reason, lasted = _fault_fields(event, n_robots)
        except (KeyError, TypeError, ValueError, OverflowError) as exc:  # int(Infinity)
            log.warning("event %d (%s) left out of the fault metrics: %s", no, kind, exc)
            continue
        t_last = max(t_last, t)
        caused = (
            kind == "agent_failed"
            and pending is not None
            and pending[0] == robot
            and reason.startswith("agent process ")
        )
        if pending is not None and not caused:
            record.agent_exited(*pending)
        cause_status = pending[1] if caused and pending is not None else None
        pending = None
        if kind == "agent_exit":
            pending = (robot, status)
        elif kind == "agent_failed":
            record.agent_failed(robot, t, tick, reason).status = cause_status
        elif kind == "agent_restarted":
            record.agent_restarted(robot)
        elif kind == "transport_outage" and record.outage_started(t):
            outage_since, outage_wall = t, _wall(event)
        elif kind == "transport_restored":
            record.outage_ended(t if lasted is None else outage_since + lasted)
            outage_wall = None
        elif kind == "end":
            end_wall = _wall(event)
    if pending is not None:
        record.agent_exited(*pending)
    if record.in_outage and outage_wall is not None and end_wall is not None:
        # Open at the end: its length in wall seconds (the record's clock is t here).
        record.outage_ended(outage_since + max(0.0, end_wall - outage_wall))
    metrics = record.metrics(t_last)
    for key in UNRECORDED_FAULT_KEYS:
        metrics.pop(key)
    return metrics


def _fault_fields(
    event: Mapping[str, Any], n_robots: int
) -> tuple[float, int, int, int, str, float | None]:
    """(t, robot, status, tick, reason, outage_s) of a fault event, as its kind has
    them (-1, "" or None for those it has not); ValueError, KeyError or TypeError for
    a field that is missing or wrong."""
    kind = event.get("kind")
    t = _finite(event["t"], "t")
    robot = status = tick = -1
    reason, lasted = "", None
    if kind in _ROBOT_EVENTS:
        robot = int(event["robot"])
        if not 0 <= robot < n_robots:
            raise ValueError(f"robot {robot} is not one of the {n_robots}")
    if kind == "agent_exit":
        status = int(event["status"])
    elif kind == "agent_failed":
        tick, reason = int(event["tick"]), str(event["reason"])
    elif kind == "transport_restored" and event.get("outage_s") is not None:
        lasted = _finite(event["outage_s"], "outage_s")
    return t, robot, status, tick, reason, lasted


def _finite(value: Any, name: str) -> float:
    """float(value), ValueError if it is not finite (json reads NaN and Infinity)."""
    x = float(value)
    if not math.isfinite(x):
        raise ValueError(f"{name} is {x}")
    return x


_ROBOT_EVENTS = frozenset({"agent_failed", "agent_exit", "agent_restarted"})


def _wall(event: Mapping[str, Any]) -> float | None:
    """An event's ``wall_s`` (s since the first tick), None if it has none."""
    wall = event.get("wall_s")
    return float(wall) if isinstance(wall, int | float) and math.isfinite(wall) else None


def read_events(path: Path) -> list[dict[str, Any]] | None:
    """The objects of an events.jsonl (:func:`world.recorder.read_event_log`); None
    without the file or if it cannot be read (warned). A line that is not an event is
    skipped with a warning (a last line a crash cut short, or damage); never raises."""
    if not path.is_file():
        return None
    try:
        return read_event_log(
            path, on_bad=lambda no, why: log.warning("%s: line %d %s, left out", path, no, why)
        )
    except ValueError as exc:
        log.warning("%s", exc)
        return None


def world_end_reason(events: Path) -> str | None:
    """The reason a failed world gave in its last event (``end``, ``ok: false``), if any
    (deploy/roles.py logs it before the world exits)."""
    last = (read_events(events) or [None])[-1]
    if isinstance(last, dict) and last.get("kind") == "end" and last.get("ok") is False:
        reason = last.get("reason")
        return reason if isinstance(reason, str) and reason else None
    return None


# --------------------------------------------------------------------------- CLI


def add_report_parser(subparsers: Any) -> argparse.ArgumentParser:
    """`swarm report RUN_DIR [--no-figures]` on the CLI's subparsers."""
    p = subparsers.add_parser(
        "report",
        help="rebuild metrics.json, trajectory.npz and the figures from recording.mcap",
        description=__doc__.splitlines()[0] if __doc__ else None,
    )
    p.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="a run directory")
    p.add_argument("--no-figures", action="store_true", help="do not draw the figures")
    p.add_argument(
        "--force",
        action="store_true",
        help="replace a complete run's outputs even with an incomplete recording's",
    )
    p.set_defaults(func=cmd_report)
    return p


def cmd_report(args: argparse.Namespace) -> int:
    """Rebuild RUN_DIR's outputs; 0, 2 for a user error (RUN_DIR is not a directory, holds
    a run still in progress, or its recording cannot be read or is not a recording: the
    CLI's convention for a file that is not what it should be, or would replace a
    complete run's outputs with less), 1 if the outputs or the figures cannot be written
    (the figures after the rest: metrics.json and trajectory.npz are then written)."""
    from deploy.runlock import RunInProgress, claim_run_dir

    run_dir = Path(args.run_dir)
    if not run_dir.is_dir():
        print(f"swarm report: {run_dir}: no such run directory", file=sys.stderr)
        return 2
    figures_error = None
    try:
        with claim_run_dir(run_dir, "run"):  # a run still writing it is left alone
            metrics = rebuild(run_dir, figures=False, keep_complete=not args.force)
            if not args.no_figures:
                figures_error = _draw_figures(run_dir)
    except RunInProgress:
        print(
            f"swarm report: {run_dir} holds a run in progress: its outputs come at its end",
            file=sys.stderr,
        )
        return 2
    except RecordingError as exc:
        print(f"swarm report: {exc}", file=sys.stderr)
        return 2
    except (ValueError, OSError) as exc:
        print(f"swarm report: {exc}", file=sys.stderr)
        return 1
    from deploy.rundir import run_status  # the summary's status line: one definition
    from deploy.ui import say

    state = run_status(metrics)

    say(
        f"swarm report {run_dir}: {state}; {metrics.get('ticks')} ticks, "
        f"{metrics['duration_s']:g} s simulated, {metrics['robots']} robots, "
        f"{metrics['collisions']} collisions"
    )
    if missing := unrecovered_keys(metrics):
        say(f"  not recovered: {', '.join(missing)}")
    if figures_error is not None:
        print(f"swarm report: figures not written: {figures_error}", file=sys.stderr)
        return 1
    return 0


def _draw_figures(run_dir: Path) -> Exception | None:
    """The run's figures, from the outputs just rebuilt; why they could not be drawn."""
    from deploy.figures import IDLE_JOBS, make_run_figures

    try:
        make_run_figures(run_dir, jobs=IDLE_JOBS)
    except (ValueError, OSError) as exc:
        return exc
    return None


def unrecovered_keys(metrics: Mapping[str, Any]) -> list[str]:
    """The keys every complete run has that a rebuilt ``metrics`` lacks (or holds as a
    null that means "not recorded"): what the recording and the files beside it did not
    keep, e.g. the world's transport counters of a run without its summary, or the
    launcher's timings after a damaged metrics.json."""
    return [
        m.name
        for m in METRICS
        if m.presence is Presence.ALWAYS
        and (m.name not in metrics or (metrics[m.name] is None and m.none_text == NOT_RECORDED))
    ]
