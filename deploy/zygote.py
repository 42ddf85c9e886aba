"""The agent zygote: import the agent stack once, then fork agents from it.

`swarm run` starts agent processes from a multiprocessing forkserver that has
imported this module. Each forked agent is an independent OS process (own
interpreter state, own zenoh session opened after the fork, own process group), but
it starts without paying the ~0.45 s of imports (numpy, scipy.sparse, clarabel, the
agent code) that 30 processes would otherwise pay one after another on a 2-core
machine. Nothing here opens a session or starts a thread.
"""

from __future__ import annotations

import os
import sys

import clarabel  # noqa: F401  (preload)
import numpy  # noqa: F401  (preload)
import scipy.integrate
import scipy.sparse  # noqa: F401  (preload)

import agents.controller
import agents.robot
import agents.runtime  # noqa: F401  (preload)
import deploy.build
import deploy.cli
import protocol.transport  # noqa: F401  (preload: the module, not a session)


def agent_entry(args: list[str], log_path: str) -> None:
    """Body of a forked agent process: its own session group and log, then `swarm agent`."""
    os.setsid()  # own process group: the launcher signals the group
    fd = os.open(log_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    os.close(fd)
    devnull = os.open(os.devnull, os.O_RDONLY)
    os.dup2(devnull, 0)
    os.close(devnull)
    # The zygote is this process's parent; it exits when the launcher does.
    os.environ["LMST_SWARM_PARENT"] = str(os.getppid())
    try:
        code = deploy.cli.main(args)
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
    sys.exit(code)
