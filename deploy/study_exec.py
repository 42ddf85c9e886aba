"""Running a study's cases: here (``--executor local --jobs J``) or on a Dask cluster
(``--executor dask --scheduler tcp://HOST:8786``).

Every case is a whole ``swarm run`` in its own process — ``python -m deploy.cli run
--config config.json --out DIR --quiet`` with the case's resolved config — so it has
its own embedded router (distributed backend) and its own run id, and cases cannot
interfere. The study directory holds one directory per run::

    cases/<id>/            a finished attempt, ok or not: the run directory, plus
      case.json            the case manifest: digest, params, returncode, status, host
      swarm.log            the run's stdout and stderr
    cases/<id>.partial-*   an attempt under way (removed when the next study starts)

An attempt is written into its ``.partial`` directory and renamed to ``cases/<id>``
only when it has ended, so an interrupted study loses at most the cases that were
running. A case is finished when ``case.json`` has the case's digest and return code 0
and ``metrics.json`` says ``complete: true``; anything else is run again.

On Dask, :func:`run_case_on_worker` runs the same command on a worker, in a temporary
directory, and returns the run directory's files (the swarm key and credentials
excepted); the client writes them into the study directory, so workers need no
shared filesystem — only lmst-swarm installed. A worker that is lost mid-case is
replaced by the scheduler (its cases go to other workers, up to dask's
``distributed.scheduler.allowed-failures``); a case whose task raises is retried
``retries`` times.
"""

from __future__ import annotations

import asyncio
import contextlib
import fcntl
import json
import logging
import math
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import uuid
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from deploy.rundir import EXIT_DEGRADED, read_json
from deploy.sweep import Case, StudyError, StudySpec, value_text

__all__ = [
    "CASES",
    "LOG",
    "MANIFEST",
    "Outcome",
    "case_dir",
    "clean_partials",
    "failure_reason",
    "is_finished",
    "local_workers",
    "read_json",
    "run_case_on_worker",
    "run_dask",
    "run_local",
    "study_lock",
]

CASES = "cases"
MANIFEST = "case.json"
LOG = "swarm.log"
#: files of a run directory that never leave the worker (secrets of a finished run)
_SECRETS = ("swarm.key", "keys", "users")
#: how long a case gets to stop after SIGINT before it is killed (s)
_STOP_GRACE_S = 15.0
_POLL_S = 0.5


def _timeout_error(limit_s: float | None, late: bool) -> str:
    """The error of an attempt that ``late`` says was stopped for running longer than
    ``limit_s`` (s); empty for one that was not."""
    if not late or limit_s is None:
        return ""
    return f"timed out: still running after {limit_s:g} s (--case-timeout), interrupted"


@dataclass(frozen=True)
class Outcome:
    """How an attempt at a case ended: the run's exit status (None: it did not run to
    an exit, ``error`` says why), its wall time (s) and where it ran."""

    returncode: int | None
    wall_s: float
    host: str
    executor: str
    error: str = ""


#: the exit statuses of a case that ran to its end: a degraded run (3) is a whole result,
#: its `degraded` column says so
_RAN_TO_ITS_END = (0, EXIT_DEGRADED)


def case_dir(out: Path, case_id: str) -> Path:
    return out / CASES / case_id


def status(manifest: dict[str, Any] | None, metrics: dict[str, Any] | None) -> str:
    """``ok``, ``incomplete``, ``exit N``, ``error: …`` or ``not run``."""
    if manifest is None:
        return "not run"
    rc = manifest.get("returncode")
    if rc is None:
        return f"error: {_one_line(str(manifest.get('error') or 'did not run'))}"
    if rc not in _RAN_TO_ITS_END:
        return f"exit {rc}"
    return "ok" if metrics is not None and metrics.get("complete") is True else "incomplete"


def is_finished(directory: Path, digest: str) -> bool:
    """Whether ``directory`` holds a finished run of the case with this digest."""
    manifest = read_json(directory / MANIFEST)
    if manifest is None or manifest.get("digest") != digest:
        return False
    return status(manifest, read_json(directory / "metrics.json")) == "ok"


@contextlib.contextmanager
def study_lock(out: Path) -> Iterator[None]:
    """One study process per directory at a time (an advisory lock on ``.lock``)."""
    out.mkdir(parents=True, exist_ok=True)
    with open(out / ".lock", "a+") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise StudyError(f"{out}: another `swarm study` is working in it") from None
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def clean_partials(out: Path) -> list[Path]:
    """Remove the attempts an interrupted study left (``cases/*.partial-*``, ``*.old-*``)."""
    removed = []
    for pattern in ("*.partial-*", "*.old-*"):
        for path in (out / CASES).glob(pattern):
            shutil.rmtree(path, ignore_errors=True)
            removed.append(path)
    return removed


def _partial(out: Path, case: Case) -> Path:
    path = out / CASES / f"{case.id}.partial-{os.getpid()}"
    shutil.rmtree(path, ignore_errors=True)
    path.mkdir(parents=True)
    return path


#: a traceback's last line: ``NameError: name 'x' is not defined``, ``a.b.CError: …``
_EXCEPTION_LINE = re.compile(r"^[A-Za-z_][\w.]*(Error|Exception|Exit|Interrupt)\b:?")
#: the most of a failed run's reason that the manifest and the report keep (characters)
_REASON_CHARS = 400


def _log_reason(log: Path) -> str:
    """Why a run failed, from its log: the first line the CLI wrote as ``swarm …:``
    (``swarm run: FAILED: …``, a usage error), else a traceback's last exception line
    (``NameError: …``), else the last line."""
    try:
        lines = [ln.strip() for ln in log.read_text(errors="replace").splitlines() if ln.strip()]
    except OSError:
        return ""
    said = [ln for ln in lines if ln.startswith("swarm ") and ": " in ln]
    said = [ln for ln in said if "partial results written" not in ln] or said
    if said:
        return said[0]
    raised = [ln for ln in lines if _EXCEPTION_LINE.match(ln)]
    return (raised or lines or [""])[-1]


def failure_reason(run_dir: Path, outcome: Outcome, metrics: dict[str, Any] | None) -> str:
    """Why an attempt that is not ``ok`` failed, in one line (empty when it is ok): the
    executor's error, else the run's ``incomplete_reason``, else its log's message."""
    ended = outcome.returncode in _RAN_TO_ITS_END
    if ended and metrics is not None and metrics.get("complete") is True:
        return ""
    reason = outcome.error
    if not reason and metrics is not None and isinstance(metrics.get("incomplete_reason"), str):
        reason = metrics["incomplete_reason"]
    if not reason:
        reason = _log_reason(run_dir / LOG)
    if not reason and outcome.returncode is not None and outcome.returncode < 0:
        reason = f"killed by signal {-outcome.returncode}"
    if not reason:
        reason = "no metrics.json" if metrics is None else "the run did not complete"
    return _one_line(reason)


def _one_line(text: str) -> str:
    """``text`` on one line (whitespace runs as one space), at most _REASON_CHARS."""
    text = " ".join(text.split())
    return text if len(text) <= _REASON_CHARS else text[: _REASON_CHARS - 1] + "…"


def _commit(out: Path, case: Case, partial: Path, outcome: Outcome) -> str:
    """Write the manifest into the attempt and make it the case's directory; its status."""
    final = case_dir(out, case.id)
    metrics = read_json(partial / "metrics.json")
    # The run's own messages name the attempt's directory, which is about to be renamed.
    reason = failure_reason(partial, outcome, metrics).replace(str(partial), str(final))
    manifest = {
        "id": case.id,
        "digest": case.digest,
        "case": case.index,
        "params": {k: value_text(v) for k, v in case.params.items()},
        "run_id": case.config.run_id,
        **asdict(outcome),
        "finished_at": datetime.now(UTC).isoformat(timespec="seconds"),
    }
    manifest["status"] = status(manifest, metrics)
    manifest["reason"] = reason
    (partial / MANIFEST).write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
    if final.exists():
        old = final.with_name(f"{case.id}.old-{os.getpid()}")
        final.rename(old)
        partial.rename(final)
        shutil.rmtree(old, ignore_errors=True)
    else:
        partial.rename(final)
    return str(manifest["status"])


def run_command(run_dir: Path, backend: str, figures: bool) -> list[str]:
    """The `swarm run` of one case (its config in ``run_dir/config.json``)."""
    cmd = [sys.executable, "-m", "deploy.cli", "run", "--config", str(run_dir / "config.json")]
    # --backend is in the config already; on the command line it also tells the CLI
    # not to start a zygote for an in-process run.
    cmd += ["--backend", backend, "--out", str(run_dir), "--quiet"]
    return cmd if figures else [*cmd, "--no-figures"]


def _die_with_parent() -> None:
    """In the child before exec: SIGTERM when the study (or the worker) dies."""
    if sys.platform.startswith("linux"):
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def _signal_group(pid: int, sig: int) -> None:
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(pid, sig)


# --------------------------------------------------------------------------- local


OnDone = Callable[[Case, str], None]


async def _stop(proc: asyncio.subprocess.Process) -> None:
    """SIGINT to ``proc``'s group, then SIGKILL after a grace period; until it exits."""
    _signal_group(proc.pid, signal.SIGINT)
    try:
        await asyncio.wait_for(asyncio.shield(proc.wait()), _STOP_GRACE_S)
    except TimeoutError:
        _signal_group(proc.pid, signal.SIGKILL)
        await proc.wait()


async def _run_one_local(cmd: list[str], log: Path, limit_s: float | None) -> tuple[int, bool]:
    """Run ``cmd`` in its own process group; its exit status, and whether it was
    stopped for running longer than ``limit_s`` (s; None: no limit). Stopped (SIGINT,
    then SIGKILL after a grace period) on cancellation too, before re-raising."""
    with open(log, "wb") as fh:
        proc = await asyncio.create_subprocess_exec(
            *cmd,
            stdin=asyncio.subprocess.DEVNULL,
            stdout=fh,
            stderr=fh,
            start_new_session=True,
            preexec_fn=_die_with_parent,
        )
        try:
            try:
                return await asyncio.wait_for(asyncio.shield(proc.wait()), limit_s), False
            except TimeoutError:
                await _stop(proc)
                return await proc.wait(), True
        except asyncio.CancelledError:
            await _stop(proc)
            raise


async def _local(cases: Sequence[Case], out: Path, spec: StudySpec, done: OnDone) -> None:
    sem = asyncio.Semaphore(spec.jobs or 1)
    host = socket.gethostname()
    limit_s, figures = spec.case_timeout_s, spec.case_figures

    async def one(case: Case) -> None:
        async with sem:
            partial = _partial(out, case)
            (partial / "config.json").write_text(case.config.to_json())
            t0 = time.perf_counter()
            try:
                cmd = run_command(partial, case.config.backend, figures)
                rc, late = await _run_one_local(cmd, partial / LOG, limit_s)
            except BaseException:
                shutil.rmtree(partial, ignore_errors=True)
                raise
            error = _timeout_error(limit_s, late)
            outcome = Outcome(rc, time.perf_counter() - t0, host, "local", error)
            done(case, _commit(out, case, partial, outcome))

    async with asyncio.TaskGroup() as group:
        for case in cases:
            group.create_task(one(case))


def run_local(cases: Sequence[Case], out: Path, spec: StudySpec, done: OnDone) -> None:
    """Run ``cases`` here, ``spec.jobs`` at a time (default 1), each stopped after
    ``spec.case_timeout_s``; Ctrl-C stops the running ones (their attempts are dropped)
    and raises KeyboardInterrupt."""
    asyncio.run(_local(cases, out, spec, done))


# --------------------------------------------------------------------------- dask


def _collect(run_dir: Path) -> dict[str, bytes]:
    """Every file of a run directory (relative POSIX path -> bytes) but its secrets."""
    files: dict[str, bytes] = {}
    for path in sorted(run_dir.rglob("*")):
        rel = path.relative_to(run_dir)
        if rel.parts[0] in _SECRETS or path.suffix == ".cred" or not path.is_file():
            continue
        files[rel.as_posix()] = path.read_bytes()
    return files


def _stop_requested(name: str | None) -> Callable[[], bool]:
    """A check of the study's stop event from inside a Dask task; False when there is
    no event or the scheduler cannot be asked (a hiccup must not stop a run)."""
    if not name:
        return lambda: False
    try:
        from distributed import Event
    except ImportError:
        return lambda: False
    event = Event(name)

    def check() -> bool:
        try:
            return bool(event.is_set())
        except (OSError, RuntimeError, TimeoutError, ValueError):
            return False

    return check


def _abandoned() -> Callable[[], bool]:
    """A check, from inside a Dask task, of whether the task is still wanted: the
    scheduler cancels it when the study cancels it or when the study's client is gone
    (a study killed outright: no Event is ever set, and its run would hold the worker's
    thread to its end). False outside a worker."""
    try:
        from distributed import get_worker

        worker = get_worker()
        key = worker.get_current_task()
    except (ImportError, ValueError):  # ValueError: not in a worker's task
        return lambda: False

    def check() -> bool:
        task = worker.state.tasks.get(key)
        return task is None or task.state in ("cancelled", "released", "forgotten")

    return check


def _run_blocking(
    cmd: list[str], log: Path, stop: Callable[[], bool], limit_s: float | None = None
) -> tuple[int, bool]:
    """Run ``cmd`` in its own process group until it exits, ``stop()`` says so or it
    has run ``limit_s`` (s); its exit status, and whether the limit stopped it."""
    deadline = math.inf if limit_s is None else time.monotonic() + limit_s
    late = False
    with open(log, "wb") as fh:
        proc = subprocess.Popen(
            cmd,
            stdin=subprocess.DEVNULL,
            stdout=fh,
            stderr=fh,
            start_new_session=True,
            preexec_fn=_die_with_parent,
        )
        try:
            while True:
                try:
                    return proc.wait(timeout=_POLL_S), False
                except subprocess.TimeoutExpired:
                    late = time.monotonic() >= deadline
                    if late or stop():
                        break
            _signal_group(proc.pid, signal.SIGINT)
            try:
                return proc.wait(timeout=_STOP_GRACE_S), late
            except subprocess.TimeoutExpired:
                _signal_group(proc.pid, signal.SIGKILL)
                return proc.wait(), late
        finally:
            if proc.poll() is None:  # an exception in this thread: leave nothing behind
                _signal_group(proc.pid, signal.SIGKILL)
                proc.wait()


def run_case_on_worker(
    config_json: str, figures: bool, stop: str | None = None, limit_s: float | None = None
) -> dict:
    """One case on a Dask worker: ``swarm run`` of this resolved config in a temporary
    directory. Returns ``returncode``, ``wall_s``, ``host``, ``files`` (the run
    directory, relative path -> bytes, secrets left out) and ``error`` (why it was
    stopped, if it was). ``stop``: the name of the study's stop event (set on Ctrl-C:
    the run is interrupted); ``limit_s``: the run is interrupted after that long (s)."""
    backend = json.loads(config_json).get("backend", "zenoh")
    with tempfile.TemporaryDirectory(prefix="swarm-case-") as tmp:
        run_dir = Path(tmp) / "run"
        run_dir.mkdir()
        (run_dir / "config.json").write_text(config_json)
        t0 = time.perf_counter()
        requested, abandoned = _stop_requested(stop), _abandoned()
        rc, late = _run_blocking(
            run_command(run_dir, backend, figures),
            run_dir / LOG,
            lambda: requested() or abandoned(),
            limit_s,
        )
        return {
            "error": _timeout_error(limit_s, late),
            "returncode": rc,
            "wall_s": time.perf_counter() - t0,
            "host": socket.gethostname(),
            "files": _collect(run_dir),
        }


def _write_files(partial: Path, files: dict[str, bytes]) -> None:
    for rel, data in files.items():
        target = (partial / rel).resolve()
        if partial.resolve() not in target.parents:
            raise StudyError(f"a worker returned a file outside its run directory: {rel!r}")
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_bytes(data)


def local_workers() -> int:
    """The workers of a local Dask cluster: one per core this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


@contextlib.contextmanager
def _local_cluster(say: Callable[[str], None], workers: int | None = None) -> Iterator[str]:
    """A Dask cluster on 127.0.0.1 for this study only (``--executor dask`` without
    ``--scheduler``): a scheduler and ``workers`` single-threaded worker processes
    (default: one per core), its HTTP server on a free loopback port; its address.
    Closed (workers ended) when the block exits, however."""
    from distributed import LocalCluster

    per_core = workers is None
    if workers is None:
        workers = local_workers()
    try:
        cluster = LocalCluster(
            n_workers=workers,
            threads_per_worker=1,
            processes=True,
            host="127.0.0.1",
            # Its HTTP server (health routes; the dashboard only with bokeh) on a free
            # port: None still binds 8787, and a second study there got dask's "Port
            # 8787 is already in use" warning on its stderr.
            dashboard_address="127.0.0.1:0",
            silence_logs=logging.ERROR,
        )
    except (OSError, RuntimeError, TimeoutError) as exc:
        raise StudyError(f"--executor dask: cannot start a local cluster ({exc})") from exc
    try:
        say(
            f"swarm study: started a local Dask cluster on {cluster.scheduler_address}: "
            f"{workers} worker process(es) × 1 thread "
            f"({'one per core' if per_core else '--jobs'}); closed at the end"
        )
        yield cluster.scheduler_address
    finally:
        cluster.close(timeout=30)


class _NotDask(logging.Filter):
    """Drops dask's records (``distributed.*``) but the critical ones."""

    def filter(self, record: logging.LogRecord) -> bool:
        dask = record.name == "distributed" or record.name.startswith("distributed.")
        return not dask or record.levelno >= logging.CRITICAL


@contextlib.contextmanager
def _quiet_dask_logs() -> Iterator[None]:
    """Dask's own log lines in the study's process kept out of the study's stderr
    (unless it logs at DEBUG, ``-v``): scheduler and nanny INFO of a local cluster, a
    dashboard port taken, the client's traceback of a scheduler it lost. What matters
    of them reaches every case's record as its error, which the study reports. (A
    filter on the handlers: dask sets levels of its own on ``distributed.client`` and
    others, so the level of ``distributed`` alone would not do.)"""
    root = logging.getLogger()
    if root.getEffectiveLevel() <= logging.DEBUG:
        yield
        return
    quiet = _NotDask()
    handlers = list(root.handlers)
    for handler in handlers:
        handler.addFilter(quiet)
    try:
        yield
    finally:
        for handler in handlers:
            handler.removeFilter(quiet)


def run_dask(
    cases: Sequence[Case],
    out: Path,
    spec: StudySpec,
    done: OnDone,
    say: Callable[[str], None] = lambda line: print(line, file=sys.stderr, flush=True),
) -> None:
    """Send every case to the Dask cluster at ``spec.scheduler`` (None: a local cluster
    of :func:`_local_cluster` with ``spec.jobs`` workers, default one per core, for this
    call only) and write each result into the study
    directory as it comes back. Ctrl-C sets the study's stop event (the workers
    interrupt their runs), cancels what has not started and raises KeyboardInterrupt."""
    try:
        from distributed import Client
    except ImportError as exc:
        raise StudyError(
            "--executor dask needs dask.distributed: pip install 'lmst-swarm[cluster]'"
        ) from exc
    scheduler, workers = spec.scheduler, spec.jobs
    with contextlib.ExitStack() as stack:
        stack.enter_context(_quiet_dask_logs())
        if scheduler is None:
            scheduler = stack.enter_context(_local_cluster(say, workers))
        elif workers is not None:
            say(
                f"swarm study: jobs = {workers} is not used: the workers of the cluster at "
                f"{scheduler} run the cases, as many at once as their threads (--nthreads)"
            )
        try:
            client = Client(scheduler, timeout="30s")
        except (OSError, ValueError) as exc:  # ValueError: not an address ("missing port")
            raise StudyError(f"--scheduler {scheduler}: cannot connect ({exc})") from exc
        stack.callback(client.close)
        _submit_and_collect(client, cases, out, spec, done)


def _submit_and_collect(
    client: Any, cases: Sequence[Case], out: Path, spec: StudySpec, done: OnDone
) -> None:
    from distributed import Event, as_completed

    token = uuid.uuid4().hex[:8]
    futures: dict[Any, Case] = {}
    stop = Event(f"swarm-study-{token}-stop", client=client)
    try:
        for case in cases:
            future = client.submit(
                run_case_on_worker,
                case.config.to_json(),
                spec.case_figures,
                stop.name,
                spec.case_timeout_s,
                key=f"swarm-case-{case.id}-{token}",
                retries=spec.retries,
                pure=False,
            )
            futures[future] = case
        for future in as_completed(list(futures)):
            case = futures[future]
            done(case, _store_dask_result(out, case, future))
    except KeyboardInterrupt:
        stop.set()
        client.cancel(list(futures))
        raise


def _store_dask_result(out: Path, case: Case, future: Any) -> str:
    partial = _partial(out, case)
    try:
        result = future.result()
        _write_files(partial, result["files"])
        outcome = Outcome(
            result["returncode"], result["wall_s"], result["host"], "dask", result.get("error", "")
        )
    except Exception as exc:  # the task's error after its retries, KilledWorker, the
        # scheduler lost, a result that is not a run directory's: recorded, the study goes on
        partial = _partial(out, case)  # afresh: no half of a result's files
        (partial / "config.json").write_text(case.config.to_json())
        (partial / LOG).write_text(f"the case did not run to an exit on the cluster: {exc!r}\n")
        outcome = Outcome(None, 0.0, "", "dask", error=_one_line(f"{type(exc).__name__}: {exc}"))
    return _commit(out, case, partial, outcome)
