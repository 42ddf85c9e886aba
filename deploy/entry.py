"""The `swarm` console script: `swarm run` starts its zygote before anything else.

The zygote imports the agents' code (~0.6 s) before it can fork the first process, and
that is the start-up's critical path. Started here, before this process imports the
CLI (deploy.roles, the protocol, numpy: ~0.1 s), those imports overlap with ours from
the first moment (the last agent of the default run ready ~0.1 s sooner, 4 alternated
pairs). Only the standard library is imported until the zygote is up.
"""

from __future__ import annotations

import re
import sys

#: arguments after which `swarm run` forks nothing (help, the in-process backend)
_NO_ZYGOTE_ARGS = frozenset({"-h", "--help", "inproc", "--backend=inproc"})


#: options whose value is a list of coordinates, which may start with a minus sign
_COORDINATE_OPTIONS = frozenset({"--region"})
_NUMBERS = re.compile(r"-?\.?[0-9]")


def normalise_argv(argv: list[str]) -> list[str]:
    """``argv`` with the default command: no command, or options only, is `swarm run`;
    and ``--region -5,-5,5,5`` as ``--region=-5,-5,5,5`` (argparse takes a value that
    starts with "-" and is not one number for an option, and says "expected one
    argument")."""
    if not argv or (argv[0].startswith("-") and argv[0] not in ("-h", "--help", "-v", "--verbose")):
        argv = ["run", *argv]
    joined: list[str] = []
    for arg in argv:
        if joined and joined[-1] in _COORDINATE_OPTIONS and _NUMBERS.match(arg):
            joined[-1] = f"{joined[-1]}={arg}"
        else:
            joined.append(arg)
    return joined


def wants_zygote(argv: list[str]) -> bool:
    """Whether ``argv`` (normalised) is a `swarm run` that will fork processes."""
    words = [a for a in argv if a not in ("-v", "--verbose")]
    return (not words or words[0] == "run") and _NO_ZYGOTE_ARGS.isdisjoint(argv)


def main(argv: list[str] | None = None) -> int:
    """`swarm`: start the zygote if the command will fork, then run the command. A
    Ctrl-C before the command has started (while the CLI is imported, ~1 s) is one line
    and status 130, as later; it was a KeyboardInterrupt traceback."""
    argv = normalise_argv(list(sys.argv[1:] if argv is None else argv))
    proc = None
    try:
        if wants_zygote(argv):
            from deploy.zygote import spawn

            proc = spawn()
        from deploy.cli import run_command
    except KeyboardInterrupt:
        if proc is not None:
            proc.kill()
            proc.wait()
        print("swarm: interrupted while starting", file=sys.stderr)
        return 130
    return run_command(argv, proc)
