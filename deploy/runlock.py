"""The lock of a run directory: held (an flock) by the command writing it.

`swarm run` and `swarm world` hold ``DIR/.swarm-run.lock`` while they write a run
there; a second command into the same directory is refused instead of moving the run
aside, or mixing two runs in it, under the first one's feet; `swarm report` leaves a
run in progress alone. The lock is released when the process exits, however it ends.
Standard library only: the CLI imports it before anything heavy.
"""

from __future__ import annotations

import contextlib
import fcntl
from collections.abc import Iterator
from pathlib import Path

__all__ = ["RUN_LOCK", "RunInProgress", "claim_run_dir", "run_in_progress"]

#: held (flock) in a run directory by the command writing it, while it runs
RUN_LOCK = ".swarm-run.lock"


class RunInProgress(Exception):
    """``out`` holds a run that another command is writing now (a user error: the CLI
    prints it on one line and exits 2)."""

    def __init__(self, out: Path, command: str) -> None:
        super().__init__(
            f"{out} holds a run in progress (another `swarm {command}` is writing it): "
            "give another --run-id or --out"
        )
        self.out = out


@contextlib.contextmanager
def claim_run_dir(out: Path, command: str) -> Iterator[None]:
    """Hold ``out``/.swarm-run.lock while the run is written; :class:`RunInProgress`
    if another process holds it (``command``: the one that would, for the message)."""
    with (out / RUN_LOCK).open("a") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise RunInProgress(out, command) from None
        yield


def run_in_progress(out: Path) -> bool:
    """Is a command writing ``out`` now (its lock held)?"""
    try:
        with (out / RUN_LOCK).open("r") as fh:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    except OSError:  # no lock (no run there), or no directory: the caller says
        return False
    return False
