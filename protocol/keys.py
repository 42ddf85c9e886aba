"""Zenoh key expressions of one run (SPEC §5): ``swarm/<run>/...``.

``<run>`` is a run id ([A-Za-z0-9_-]{1,64}) so that runs sharing a router never mix.
Per-robot keys end in the robot id. Liveliness tokens live under
``swarm/<run>/ctl/alive/<role>/<id>``. This module imports neither zenoh nor asyncio.
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from typing import Final

__all__ = [
    "MAX_ROBOTS",
    "PREFIX",
    "ROLES",
    "alive",
    "alive_all",
    "clock",
    "cmd",
    "cmd_all",
    "compact_ids",
    "ctl",
    "ctl_all",
    "ctl_each",
    "id_from_key",
    "parse_alive",
    "parse_ids",
    "rx",
    "state",
    "tx",
    "tx_all",
    "validate_run_id",
]

PREFIX: Final = "swarm"
ROLES: Final = frozenset({"world", "agent", "launcher"})
PER_ROBOT_KINDS: Final = frozenset({"tx", "rx", "state", "cmd"})
#: the most robots a swarm has (deploy/config.py checks world.robots against it): robot
#: ids are 0..MAX_ROBOTS-1, which bounds what :func:`parse_ids` builds
MAX_ROBOTS: Final = 5000

_RUN_ID = re.compile(r"[A-Za-z0-9_-]{1,64}")
_NAME = re.compile(r"[A-Za-z0-9_-]{1,64}")
_ID = re.compile(r"0|[1-9][0-9]{0,18}")


def validate_run_id(run: str) -> str:
    """Return ``run`` if it is a valid run id, else raise ValueError."""
    if not isinstance(run, str) or _RUN_ID.fullmatch(run) is None:
        raise ValueError(f"run id must match [A-Za-z0-9_-]{{1,64}}, got {run!r}")
    return run


def _robot_id(robot_id: int) -> int:
    if type(robot_id) is not int or robot_id < 0:
        raise ValueError(f"robot id must be an int >= 0, got {robot_id!r}")
    return robot_id


def _per_robot(run: str, kind: str, robot_id: int) -> str:
    return f"{PREFIX}/{validate_run_id(run)}/{kind}/{_robot_id(robot_id)}"


def tx(run: str, robot_id: int) -> str:
    """Hello beacons sent by robot ``robot_id`` (agent → channel)."""
    return _per_robot(run, "tx", robot_id)


def tx_all(run: str) -> str:
    """Beacons of every robot: ``swarm/<run>/tx/*``."""
    return f"{PREFIX}/{validate_run_id(run)}/tx/*"


def rx(run: str, robot_id: int) -> str:
    """Beacons delivered to robot ``robot_id`` (channel → agent)."""
    return _per_robot(run, "rx", robot_id)


def state(run: str, robot_id: int) -> str:
    """Odometry and sensed objects of robot ``robot_id`` (world → agent)."""
    return _per_robot(run, "state", robot_id)


def cmd(run: str, robot_id: int) -> str:
    """Acceleration command of robot ``robot_id`` (agent → world)."""
    return _per_robot(run, "cmd", robot_id)


def cmd_all(run: str) -> str:
    """Commands of every robot: ``swarm/<run>/cmd/*``."""
    return f"{PREFIX}/{validate_run_id(run)}/cmd/*"


def clock(run: str) -> str:
    """Sim clock ticks (world → all)."""
    return f"{PREFIX}/{validate_run_id(run)}/clock"


def ctl(run: str, name: str) -> str:
    """Control key ``name``: ready, shutdown, channel, progress, done, restart/<id>, ...

    ``name`` is one or more ``/``-separated chunks of [A-Za-z0-9_-]{1,64}; the first
    chunk must not be ``alive`` (reserved for liveliness tokens).
    """
    chunks = name.split("/") if isinstance(name, str) else []
    if not chunks or chunks[0] == "alive" or any(_NAME.fullmatch(c) is None for c in chunks):
        raise ValueError(
            f"control name must be chunks of [A-Za-z0-9_-]{{1,64}} joined by '/', "
            f"not starting with 'alive': {name!r}"
        )
    return f"{PREFIX}/{validate_run_id(run)}/ctl/{name}"


def ctl_each(run: str, name: str) -> str:
    """One chunk under control key ``name``: ``swarm/<run>/ctl/<name>/*`` (e.g. every
    agent process's ``report/<id>``)."""
    return f"{ctl(run, name)}/*"


def ctl_all(run: str) -> str:
    """Every control key: ``swarm/<run>/ctl/**``."""
    return f"{PREFIX}/{validate_run_id(run)}/ctl/**"


def alive(run: str, role: str, process_id: int) -> str:
    """Liveliness token of process ``role``/``process_id``."""
    if role not in ROLES:
        raise ValueError(f"role must be one of {sorted(ROLES)}, got {role!r}")
    return f"{PREFIX}/{validate_run_id(run)}/ctl/alive/{role}/{_robot_id(process_id)}"


def alive_all(run: str) -> str:
    """Every liveliness token of the run: ``swarm/<run>/ctl/alive/**``."""
    return f"{PREFIX}/{validate_run_id(run)}/ctl/alive/**"


def compact_ids(ids: Iterable[int]) -> str:
    """Robot ids as runs, sorted, duplicates dropped: [0, 1, 2, 5, 7, 8] -> "0-2,5,7-8"."""
    runs: list[list[int]] = []
    for i in sorted(set(ids)):
        if runs and i == runs[-1][1] + 1:
            runs[-1][1] = i
        else:
            runs.append([i, i])
    return ",".join(str(a) if a == b else f"{a}-{b}" for a, b in runs)


def parse_ids(text: str) -> list[int]:
    """Robot ids from "0-9", "1,3,5-7" (ranges inclusive), the inverse of
    :func:`compact_ids`; ValueError for anything malformed, a backwards range, a
    repeated id or an id no swarm has (>= :data:`MAX_ROBOTS`), before the list is built."""
    if not isinstance(text, str) or not text.strip():
        raise ValueError(f"expected robot ids like 0-9 or 1,3,5-7, got {text!r}")
    out: list[int] = []
    seen: set[int] = set()
    for part in text.split(","):
        lo, sep, hi = part.strip().partition("-")
        if not lo.isdigit() or (sep and not hi.isdigit()):
            raise ValueError(
                f"bad robot id or range {part!r} in {text!r} (robot ids like 0-9 or 1,3,5-7)"
            )
        a, b = int(lo), int(hi) if sep else int(lo)
        if b < a:
            raise ValueError(f"empty range {part!r} in {text!r}: it runs backwards")
        if b >= MAX_ROBOTS:
            raise ValueError(
                f"robot id {b} in {text!r}: a swarm has at most {MAX_ROBOTS} robots "
                f"(ids 0-{MAX_ROBOTS - 1})"
            )
        ids = range(a, b + 1)
        if not seen.isdisjoint(ids):
            raise ValueError(f"robot ids repeat in {text!r}")
        seen.update(ids)
        out.extend(ids)
    return out


def _parse_id(text: str, key: str) -> int:
    if _ID.fullmatch(text) is None:
        raise ValueError(f"key {key!r} does not end in a robot id")
    return int(text)


def id_from_key(key: str) -> int:
    """The robot id of a per-robot key (tx, rx, state, cmd) or a liveliness key.

    Raises ValueError for any other key or a non-canonical id ("01", "+1", "-1").
    """
    if not isinstance(key, str):
        raise ValueError(f"key must be a str, got {type(key).__name__}")
    parts = key.split("/")
    if len(parts) == 4 and parts[0] == PREFIX and parts[2] in PER_ROBOT_KINDS:
        validate_run_id(parts[1])
        return _parse_id(parts[3], key)
    return parse_alive(key)[1]


def parse_alive(key: str) -> tuple[str, int]:
    """(role, id) of a liveliness key ``swarm/<run>/ctl/alive/<role>/<id>``."""
    parts = key.split("/") if isinstance(key, str) else []
    if (
        len(parts) != 6
        or parts[0] != PREFIX
        or parts[2] != "ctl"
        or parts[3] != "alive"
        or parts[4] not in ROLES
    ):
        raise ValueError(f"not a per-robot or liveliness key: {key!r}")
    validate_run_id(parts[1])
    return parts[4], _parse_id(parts[5], key)
