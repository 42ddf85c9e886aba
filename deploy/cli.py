"""The `swarm` command: run, study, and the single roles router / world / agent."""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import re
import signal
import sys
import tempfile
import time
from dataclasses import replace
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

from deploy import roles
from deploy.roles import RoleSpec
from deploy.runlock import RunInProgress, claim_run_dir, run_in_progress
from protocol.files import read_text_file

if TYPE_CHECKING:
    import subprocess

    from deploy.children import Zygote
    from deploy.config import SwarmConfig


class UsageError(Exception):
    """A user error on the command line (a flag, a file it names, a value): main prints
    ``swarm <cmd>: <message>`` on one line and returns 2. A run that fails is 1."""


# deploy.config (numpy, the agent code) and asyncio are imported where they are
# needed: `swarm run` starts its zygote before paying for them (see main). The
# CLI only parses: a role runs from its spec (deploy.roles), a run from its config
# (deploy.rundir → launcher → supervisor); nothing below imports this module.


def _add_scenario_args(p: argparse.ArgumentParser) -> None:
    from deploy.config import BACKENDS, CLOCKS, CONTROLLERS, LMST_VARIANTS

    g = p.add_argument_group("scenario (override the scenario file)")
    g.add_argument("--scenario", help="scenario TOML file, or a shipped name (default: paper)")
    g.add_argument("--config", help="a resolved config.json of a run (instead of --scenario)")
    g.add_argument(
        "--robots",
        type=int,
        help="number of robots N (random placement; without --area the scenario's density "
        "is kept: each side scales by sqrt(N/N0))",
    )
    g.add_argument("--area", help="W,H: the area of random placement, m (scenario [world] area)")
    g.add_argument("--seed", type=int, help="random seed")
    g.add_argument("--duration", type=float, help="simulated duration T, s")
    g.add_argument("--beacon-period", type=float, dest="beacon_period", help="ΔT, s")
    g.add_argument("--control-period", type=float, dest="control_period", help="ΔT_c, s")
    g.add_argument("--comm-range", type=float, dest="comm_range", help="l^R, m")
    g.add_argument("--sense-range", type=float, dest="sense_range", help="l^s, m")
    g.add_argument("--loss", type=float, help="mean beacon loss rate P (Bernoulli by default)")
    g.add_argument(
        "--loss-model",
        dest="loss_model",
        choices=("bernoulli", "gilbert_elliott", "distance"),
        help="how --loss is realised (default bernoulli)",
    )
    g.add_argument("--delay", type=float, help="fixed beacon delay, s")
    g.add_argument("--jitter", type=float, help="uniform extra beacon delay [0, J], s")
    g.add_argument(
        "--controller", choices=CONTROLLERS, help="safe (default) | consensus | flooding"
    )
    g.add_argument("--lmst-variant", choices=LMST_VARIANTS, dest="lmst_variant")
    g.add_argument("--clock", choices=CLOCKS, help="sim (lockstep, default) | realtime")
    g.add_argument("--backend", choices=BACKENDS, help="zenoh (default) | inproc")
    g.add_argument(
        "--agents-per-process",
        type=_packing,
        dest="agents_per_process",
        help="K robots per agent process, or auto (default: one per robot up to 100 robots, "
        "then 4 processes per core; under --clock realtime up to 25 robots per core, then 5 "
        "processes per core)",
    )
    g.add_argument("--run-id", dest="run_id", help="run id: keys swarm/<run-id>/**")
    g.add_argument(
        "--deadline",
        type=float,
        dest="deadline_s",
        help="command deadline, s (sim: per tick; realtime: the longest silence)",
    )
    g.add_argument(
        "--on-agent-failure",
        choices=("continue", "restart", "fail"),
        dest="on_agent_failure",
        help="a dead agent: its robot fails and the swarm goes on (continue, default), "
        "a fresh agent is started (restart), or the run fails (fail)",
    )
    g.add_argument(
        "--max-restarts", type=int, dest="max_restarts", help="restarts per robot (default 3)"
    )


def _add_security_args(p: argparse.ArgumentParser, *, generated: bool) -> None:
    g = p.add_argument_group("authentication (docs/protocol.md, security model)")
    where = "default: a fresh random key in the run directory" if generated else "required"
    g.add_argument(
        "--swarm-key",
        dest="swarm_key",
        help=f"the swarm key file every message is authenticated with ({where}; "
        "`swarm keygen`); agents also take a robot-keys file",
    )
    g.add_argument(
        "--insecure",
        action="store_true",
        help="no message authentication: anyone who reaches the router can speak",
    )


def _add_access_args(p: argparse.ArgumentParser, *, run: bool) -> None:
    g = p.add_argument_group("transport access (docs/deploy.md)")
    if run:
        g.add_argument(
            "--secure",
            action="store_true",
            help="the embedded router asks every process for its own user and password "
            "(generated in the run directory) and lets each publish only its own keys",
        )
    else:
        g.add_argument(
            "--credentials",
            help="this process's zenoh user and password: a `user:password` file "
            "(`swarm users`), for a router started with --auth",
        )
    g.add_argument(
        "--tls-ca", dest="tls_ca", help="the CA that signed the tls/ router's certificate"
    )


#: `--live` without a port: foxglove's usual WebSocket port
LIVE_PORT = 8765


def _add_live_arg(p: argparse.ArgumentParser, *, optional_port: bool) -> None:
    def port(text: str) -> int:
        value = int(text)
        if not 0 < value < 65536:
            raise argparse.ArgumentTypeError(f"not a TCP port: {text}")
        return value

    p.add_argument(
        "--live",
        type=port,
        default=0,
        metavar="PORT",
        **({"nargs": "?", "const": LIVE_PORT} if optional_port else {}),
        help="serve the recording's channels live over the Foxglove WebSocket protocol "
        f"on 127.0.0.1:PORT{f' (default {LIVE_PORT})' if optional_port else ''}, from the "
        "world process (off by default)",
    )


def _live_port_taken(port: int, command: str) -> bool:
    """Print why ``--live PORT`` cannot be served (something listens there) and return
    True, before any process starts: the world would otherwise die binding it."""
    import socket

    if not port:
        return False
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as the server does
        try:
            probe.bind(("127.0.0.1", port))
        except OSError as exc:
            print(
                f"swarm {command}: --live {port}: 127.0.0.1:{port} is taken ({exc.strerror}); "
                "give another port",
                file=sys.stderr,
            )
            return True
    return False


def _not_both_key_and_insecure(args: argparse.Namespace) -> None:
    """A UsageError for --swarm-key FILE with --insecure: the key was ignored."""
    if args.insecure and args.swarm_key:
        raise UsageError(
            f"--swarm-key {args.swarm_key} and --insecure: an unauthenticated run uses no "
            "key; give one or the other"
        )


def _key_path(args: argparse.Namespace) -> str:
    """The key file of a single role, or "" for --insecure (a clear error if neither)."""
    _not_both_key_and_insecure(args)
    if args.insecure:
        return ""
    if not args.swarm_key:
        raise UsageError("--swarm-key FILE is required (`swarm keygen FILE`), or --insecure")
    return str(args.swarm_key)


def _checked_role(spec: RoleSpec) -> RoleSpec:
    """``spec`` once its key, credentials and CA files are known to be usable (a
    UsageError naming the file, not a traceback in the role)."""
    from protocol.access import AccessError, ClientAccess
    from protocol.auth import AuthError

    try:
        roles.check_files(spec)
        access = ClientAccess.from_files(spec.credentials_path, spec.tls_ca)
    except (AuthError, AccessError, ValueError) as exc:
        raise UsageError(str(exc)) from None
    if access is not None and access.credentials is not None:
        _check_user(spec, access.credentials.user)
    return spec


def _check_user(spec: RoleSpec, user: str) -> None:
    """A UsageError when the credentials' user is another process's (protocol.access
    wrong_user)."""
    from protocol.access import wrong_user

    if (problem := wrong_user(user, spec.role, spec.ids)) is not None:
        raise UsageError(problem)


def _swarm_key_file(path: str) -> None:
    """A usable swarm key in ``path`` (`swarm run --swarm-key`), else a UsageError."""
    from protocol.auth import AuthError, read_swarm_key

    try:
        read_swarm_key(Path(path))
    except AuthError as exc:
        raise UsageError(f"--swarm-key: {exc}") from None
    except UnicodeDecodeError:
        raise UsageError(f"--swarm-key: {path} is not a swarm key (not text)") from None


def _timeout(value: float, flag: str) -> float:
    if not value > 0:  # NaN too
        raise UsageError(f"{flag}: must be a number of seconds > 0, got {value}")
    return value


def _writable_dir(path: Path, flag: str) -> Path:
    """``path`` as a directory that exists (made if need be), else a UsageError."""
    from deploy.rundir import dir_problem

    if (problem := dir_problem(path, flag)) is not None:
        raise UsageError(problem)
    return path


def _packing(text: str) -> int | str:
    if text == "auto":
        return text
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer K or 'auto', got {text!r}") from None


#: the scenario flags' destinations, each a keyword of deploy.config.with_overrides
_OVERRIDES = (
    "robots",
    "area",
    "seed",
    "duration",
    "beacon_period",
    "control_period",
    "comm_range",
    "sense_range",
    "loss",
    "loss_model",
    "delay",
    "jitter",
    "controller",
    "lmst_variant",
    "clock",
    "backend",
    "agents_per_process",
    "run_id",
    "deadline_s",
    "on_agent_failure",
    "max_restarts",
)


def _flag(dest: str) -> str:
    return "--deadline" if dest == "deadline_s" else "--" + dest.replace("_", "-")


def read_config_file(path: str) -> SwarmConfig:
    """The resolved config.json of a run (``--config``); a UsageError naming the file
    if it cannot be read or is not one."""
    from deploy.config import ConfigError, config_from_json

    try:
        text = read_text_file(path)
    except OSError as exc:
        raise UsageError(f"--config {path}: cannot read it ({exc.strerror or exc})") from None
    except UnicodeDecodeError:
        raise UsageError(f"--config {path}: not a config.json (not UTF-8 text)") from None
    try:
        return config_from_json(text)
    except (ConfigError, ValueError, KeyError, TypeError, AttributeError) as exc:
        # ValueError: JSON that does not parse; KeyError, TypeError, AttributeError: a
        # document of the wrong shape (until config_from_json says so as ConfigError)
        what = f"no {exc}" if isinstance(exc, KeyError) else str(exc)
        raise UsageError(f"--config {path}: not a resolved config.json of a run ({what})") from None


def config_from_args(args: argparse.Namespace) -> SwarmConfig:
    """The resolved config of these arguments (the one place that builds it)."""
    from deploy.config import load_scenario, resolve, with_overrides

    if getattr(args, "config", None):
        cfg = read_config_file(args.config)
        # A flag that would change the config is refused, not silently dropped; one that
        # repeats what the config says (`--backend`, as study cases give it) is fine.
        given = [
            _flag(dest)
            for dest in ("scenario", *_OVERRIDES)
            if getattr(args, dest, None) is not None
            and not (dest in ("backend", "clock") and getattr(args, dest) == getattr(cfg, dest))
        ]
        if given:
            raise UsageError(
                f"--config takes the run's whole config: not with {', '.join(given)} "
                "(edit the config, or give --scenario and the flags instead)"
            )
        return cfg
    cfg = load_scenario(args.scenario)
    overrides = {dest: getattr(args, dest) for dest in _OVERRIDES}
    # A --run-id is taken as given (checked by the config: `tf-dot.x` was made `tf-dot_x`
    # without a word, and `swarm inject --run-id tf-dot.x` then found no run); the
    # default, from the scenario's name, is made a valid id.
    default = f"{cfg.name}-{datetime.now(UTC):%Y%m%d-%H%M%S}-{os.getpid()}"
    overrides["run_id"] = args.run_id or re.sub(r"[^A-Za-z0-9_-]", "_", default)[:64]
    return resolve(with_overrides(cfg, **overrides))


def _setup_logging(verbose: bool, role: str, quiet: bool = False) -> None:
    level = logging.DEBUG if verbose else logging.WARNING if quiet else logging.INFO
    roles.setup_logging(role, level)


# --- roles ---------------------------------------------------------------------------
def cmd_run(args: argparse.Namespace, zygote: Zygote | None = None) -> int:
    """`swarm run`; ``zygote``: one started already (main starts it first thing)."""
    from deploy.rundir import run_swarm

    cfg = config_from_args(args)  # a ConfigError is main's to report
    roles.set_title(f"swarm run {cfg.run_id}")
    out = Path(args.out) if args.out else Path("runs") / cfg.run_id
    connect = _endpoints(args.connect) if args.connect else None
    if args.secure and connect:
        raise UsageError(
            "--secure is for the embedded router; with --connect, start "
            "`swarm router --auth --acl` and the roles with --credentials (docs/deploy.md)"
        )
    if args.live and cfg.backend == "inproc":
        raise UsageError("--live is served by the world process: not with --backend inproc")
    if args.secure and cfg.backend == "inproc":
        raise UsageError("--secure is the embedded router's: not with --backend inproc (none)")
    _not_both_key_and_insecure(args)
    if args.swarm_key:
        _swarm_key_file(args.swarm_key)
    _tls_ca(args.tls_ca)
    if _live_port_taken(args.live, "run"):
        return 2
    _move_earlier_run(out, "run", keep=(args.swarm_key or "", args.tls_ca or ""))
    _writable_dir(out, "--out")
    from deploy.ui import RunProgress
    from protocol.transport import TransportError

    # A rich bar on a terminal, `progress: 30% (tick …)` lines elsewhere (deploy/ui.py).
    try:
        with (
            claim_run_dir(out, "run"),
            RunProgress(not args.quiet, duration_s=cfg.world.duration) as progress,
        ):
            return run_swarm(
                cfg,
                out,
                connect=connect,
                figures=not args.no_figures,
                quiet=args.quiet,
                progress=progress,
                zygote=zygote,
                swarm_key=Path(args.swarm_key) if args.swarm_key else None,
                insecure=args.insecure,
                secure=args.secure,
                tls_ca=args.tls_ca or "",
                live_port=args.live,
            )
    except TransportError as exc:  # the run could not start: no router to join (status 1)
        print(f"swarm run: {exc}", file=sys.stderr)
        return 1


def _tls_ca(path: str | None) -> None:
    """A --tls-ca that names a file, else a UsageError."""
    from protocol.access import AccessError, TlsFiles

    if path:
        try:
            TlsFiles(ca=path)
        except AccessError as exc:
            raise UsageError(f"--tls-ca: {exc}") from None


def _move_earlier_run(out: Path, command: str, keep: tuple[str, ...] = ()) -> None:
    """An earlier run in ``out`` moved aside (deploy.rundir.set_aside), and said so;
    not when one of the files ``keep`` (the role's config, keys) lies inside it. A run
    still in progress there is a RunInProgress (status 2, as a UsageError)."""
    from deploy.rundir import set_aside

    if run_in_progress(out):
        raise RunInProgress(out, command)
    if (out / "study.toml").is_file():  # deploy.study.STUDY_FILE (not imported: heavy)
        raise UsageError(f"--out {out}: holds a study (study.toml); a run needs its own directory")
    inside = [f for f in keep if f and Path(f).resolve().is_relative_to(out.resolve())]
    if inside:
        return
    try:
        aside = set_aside(out)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    if aside is not None:
        print(f"swarm {command}: {out} held an earlier run: moved it to {aside}", file=sys.stderr)


def cmd_world(args: argparse.Namespace) -> int:
    """`swarm world`: this process is the world of a run (deploy.roles)."""
    cfg = config_from_args(args)
    connect = _endpoints(args.connect)
    ready_timeout = _timeout(args.ready_timeout, "--ready-timeout")
    out = Path(args.out) if args.out else Path("runs") / cfg.run_id
    recorded = out / "config.json"  # the run directory records the world's config
    config_path = args.config or str(recorded)
    spec = RoleSpec.world(cfg.run_id, config_path, connect, str(out), ready_timeout)
    spec = replace(spec, key_path=_key_path(args), live_port=args.live, **_access_fields(args))
    _checked_role(spec)
    if _live_port_taken(args.live, "world"):
        return 2
    keep = (args.config or "", spec.key_path, spec.credentials_path, spec.tls_ca)
    _move_earlier_run(out, "world", keep)
    _writable_dir(out, "--out")
    if not args.config or not recorded.exists():
        _write_config(cfg, recorded)
    from deploy.rundir import (  # loaded before a signal
        degraded_exit,
        read_json,
        signals_held,
        write_partial_outputs,
    )

    with claim_run_dir(out, "world"):
        try:
            status = _run_role(spec, "world")
        except SystemExit as exc:  # a stop signal (deploy.roles.install_sigterm)
            status = exc.code if isinstance(exc.code, int) else 1
    if status != 0 and not (out / "metrics.json").exists():
        # As `swarm run` does for its world: what was recorded, or why nothing was; a
        # second signal waits for it.
        with signals_held():
            from deploy.report import world_end_reason

            ended = world_end_reason(out / "events.jsonl")
            reason = ended or roles.terminated_by() or "the world failed"
            write_partial_outputs(cfg, out, reason, False, quiet=True, command="swarm world")
    if status == 0:  # complete: with faults (an agent lost, the router gone) it says so
        return degraded_exit(read_json(out / "metrics.json") or {}, "swarm world")
    return status


def _run_role(spec: RoleSpec, command: str) -> int:
    """`swarm world` / `swarm agent` in this process: a router it cannot join (or that
    refuses its credentials), a peer that never comes (the world, or the agents), and
    for agents a run that did not complete are one line and status 1, as for `swarm
    run`."""
    from agents.runtime import RunEndedEarly, WorldLost
    from protocol.transport import TransportError

    try:
        return roles.run_role(spec)
    except (TransportError, TimeoutError, WorldLost, RunEndedEarly) as exc:
        # no router, no world (or agents) in time, the world gone or the run failed
        print(f"swarm {command}: {exc}", file=sys.stderr)
        return 1


def _access_fields(args: argparse.Namespace) -> dict[str, str]:
    """A single role's credentials and TLS CA (RoleSpec fields)."""
    return {"credentials_path": args.credentials or "", "tls_ca": args.tls_ca or ""}


def cmd_agent(args: argparse.Namespace) -> int:
    """`swarm agent`: this process runs the agents of robots ``--ids`` (deploy.roles)."""
    cfg = config_from_args(args)
    ids = _parse_ids(args.ids, len(cfg.robots))
    connect = _endpoints(args.connect)
    world_timeout = _timeout(args.world_timeout, "--world-timeout")
    key_path = _key_path(args)
    access = _access_fields(args)
    if args.config:
        spec = RoleSpec.agents(cfg.run_id, args.config, connect, ids, world_timeout)
        return _run_role(_checked_role(replace(spec, key_path=key_path, **access)), "agent")
    with tempfile.TemporaryDirectory(prefix="swarm-agent-") as tmp:
        config_path = str(Path(tmp) / "config.json")
        spec = RoleSpec.agents(cfg.run_id, config_path, connect, ids, world_timeout)
        spec = _checked_role(replace(spec, key_path=key_path, **access))
        _write_config(cfg, Path(config_path))
        return _run_role(spec, "agent")


def cmd_keygen(args: argparse.Namespace) -> int:
    """`swarm keygen FILE`: a new swarm key; with --from and --ids, robot keys for a host."""
    from protocol.auth import AuthError, Keyring, new_swarm_key, read_swarm_key, write_key_file

    out = Path(args.file)
    if out.exists() and not out.is_file():  # a directory, a device, a FIFO: never written
        raise UsageError(
            f"{out} exists and is not a regular file (not overwritten, even with --force)"
        )
    if out.exists() and not args.force:
        raise UsageError(f"{out} exists (--force to overwrite)")
    if args.ids and args.source is None:
        raise UsageError("--ids needs --from SWARM_KEY (robot keys are derived from the swarm key)")
    if args.source is not None and not args.ids:
        raise UsageError("--from needs --ids (the robots of the agent host)")
    if args.source is not None and out.exists() and _same_file(out, Path(args.source)):
        raise UsageError(f"{out} is the swarm key --from reads: not overwritten with robot keys")
    try:
        if args.source is None:
            text = new_swarm_key().hex() + "\n"
        else:
            ids = roles.parse_ids(args.ids)
            text = Keyring.for_robots(
                "-", read_swarm_key(Path(args.source)), ids
            ).robot_key_file_text()
        write_key_file(out, text)
    except UnicodeDecodeError:
        raise UsageError(f"--from {args.source}: not a swarm key (not text)") from None
    except (AuthError, ValueError) as exc:
        raise UsageError(str(exc)) from None
    except OSError as exc:
        raise UsageError(f"{out}: cannot write it ({exc.strerror or exc})") from None
    if args.source is None:
        print(f"swarm key written to {out} (mode 0600); give it to the world and launcher")
    else:
        print(f"keys of robots {args.ids} written to {out} (mode 0600); give it to that agent host")
    return 0


def _same_file(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:  # b missing or unreadable: reading it names the problem
        return False


def _write_config(cfg: SwarmConfig, path: Path) -> str:
    """Write ``cfg`` to ``path`` unless it already holds exactly that; the path."""
    text = cfg.to_json()
    path.parent.mkdir(parents=True, exist_ok=True)
    if not path.exists() or path.read_text() != text:
        path.write_text(text)
    return str(path)


def cmd_users(args: argparse.Namespace) -> int:
    """`swarm users DIR --agents IDS ...`: a router's users file and each user's credentials."""
    from protocol.access import (
        LAUNCHER,
        OPERATOR,
        WORLD,
        AccessError,
        Credentials,
        agent_user,
        write_credentials,
        write_users_file,
    )

    if not args.dir.strip():
        raise UsageError("DIR: an empty name (give the directory to write into)")
    out = Path(args.dir)
    try:
        groups = [roles.parse_ids(ids) for ids in args.agents]
    except ValueError as exc:
        raise UsageError(f"--agents: {exc}") from None
    _disjoint(args.agents, groups)
    try:
        names = [WORLD, OPERATOR, *(agent_user(ids) for ids in groups)]
        names += [f"router-{name}" for name in args.routers]
        names += [LAUNCHER] if args.launcher else []
        if twice := sorted({n for n in names if names.count(n) > 1}):
            # before DIR is made: a refused command left it behind, empty
            raise AccessError(f"users: {', '.join(twice)} given twice (a --router NAME twice?)")
        if (out / "users").exists() and not args.force:
            raise AccessError(f"{out / 'users'} exists (--force to overwrite)")
        creds = [Credentials.generate(name) for name in names]
        _writable_dir(out, "DIR")
        # Every target checked before any is written: no half-written directory.
        for target in [out / "users", *(out / f"{c.user}.cred" for c in creds)]:
            if target.exists() and not target.is_file():
                raise AccessError(f"{target} exists and is not a regular file (not overwritten)")
        users = write_users_file(out / "users", creds)
        for c in creds:
            write_credentials(out / f"{c.user}.cred", c)
    except (AccessError, ValueError) as exc:
        raise UsageError(str(exc)) from None
    except OSError as exc:
        where = exc.filename or out
        raise UsageError(f"{where}: cannot write it ({exc.strerror or exc})") from None
    print(f"users file {users} (mode 0600): give it to the router (--auth); to each process")
    for c in creds:
        print(f"  {c.user}: {out / (c.user + '.cred')}")
    return 0


def _disjoint(texts: list[str], groups: list[list[int]]) -> None:
    """Each robot in one agent process only (`swarm users --agents`), else a UsageError."""
    for j, later in enumerate(groups):
        for i in range(j):
            both = set(groups[i]) & set(later)
            if both:
                raise UsageError(
                    f"--agents {texts[i]} and --agents {texts[j]}: robots "
                    f"{roles.compact_ids(both)} in both (each robot is in one agent process)"
                )


def _router_access(args: argparse.Namespace) -> Any:
    """The RouterAccess of `swarm router`'s flags, or None for an open router."""
    from protocol.access import RouterAccess, TlsFiles, acl_config, read_credentials, read_usernames

    tls = None
    if args.tls_cert or args.tls_key or args.tls_ca:
        tls = TlsFiles(ca=args.tls_ca or "", cert=args.tls_cert or "", key=args.tls_key or "")
    if (args.acl or args.show_acl) and not args.auth:
        raise ValueError("--acl needs --auth USERS_FILE (its subjects are usernames)")
    acl = None
    if args.acl or args.show_acl:
        users = read_usernames(Path(args.auth))
        acl = acl_config(users, args.run_id, peer_common_names=args.peer_cn)
    creds = read_credentials(Path(args.credentials)) if args.credentials else None
    if not (args.auth or tls or creds):
        return None
    return RouterAccess(args.auth or "", acl, tls, creds)


def _parse_listen(listen: str) -> tuple[str, str, int]:
    """(scheme, host, port) of ``--listen``, checked as an endpoint is (a host that is
    no address was a traceback at the router's open); a UsageError if malformed."""
    from protocol.transport import parse_endpoints

    proto, _, hostport = listen.partition("/")
    host, _, port = hostport.rpartition(":")
    if proto not in ("tcp", "tls") or not host or not port.isdigit():
        raise UsageError(f"--listen {listen!r}: expected tcp/HOST:PORT or tls/HOST:PORT")
    try:
        parse_endpoints(listen)
    except ValueError as exc:
        raise UsageError(f"--listen {listen}: {str(exc).removeprefix('connect: ')}") from None
    return proto, host, int(port)


def cmd_router(args: argparse.Namespace) -> int:
    import json

    from protocol.access import AccessError
    from protocol.transport import EmbeddedRouter, TransportError

    scheme, host, port = _parse_listen(args.listen)
    connect = _endpoints(args.connect) if args.connect else ()
    given = [flag for flag in ("tls_cert", "tls_key", "tls_ca") if getattr(args, flag)]
    if given and scheme != "tls" and not any(ep.startswith("tls/") for ep in connect):
        flags = ", ".join("--" + flag.replace("_", "-") for flag in given)
        raise UsageError(
            f"{flags}: for tls/ endpoints, and neither --listen {args.listen} nor --connect "
            "has one (the router would serve plain TCP): --listen tls/HOST:PORT"
        )
    try:
        access = _router_access(args)
        if args.show_acl:
            print(json.dumps(access.acl, indent=2))
            return 0
        router = EmbeddedRouter(port, host=host, connect=connect, scheme=scheme, access=access)
    except (AccessError, ValueError) as exc:
        print(f"swarm router: {exc}", file=sys.stderr)
        return 2
    stop = {"now": False}

    def handler(signum: int, _frame: object) -> None:
        stop["now"] = True

    from deploy.roles import STOP_SIGNALS

    for sig in STOP_SIGNALS:
        signal.signal(sig, handler)
    # `swarm <role> <run-id> ...` (SPEC §3) when it serves one run; else its endpoint
    served = [args.run_id] if args.run_id else []
    roles.set_title(" ".join(["swarm router", *served, args.listen]))
    try:
        router.open()
    except TransportError as exc:
        print(f"swarm router: {exc}", file=sys.stderr)
        return 1
    with router:
        what = ["users from " + args.auth] if args.auth else ["no authentication"]
        what += ["ACL on"] if access is not None and access.acl is not None else []
        print(f"router listening on {router.endpoint} ({', '.join(what)})", flush=True)
        while not stop["now"]:
            signal.pause()
    return 0


def cmd_study(args: argparse.Namespace) -> int:
    from deploy.study import run_study

    return run_study(args)


def _endpoints(connect: str | None) -> list[str]:
    """The endpoints of ``--connect EP[,EP...]``, checked; a UsageError if malformed."""
    from protocol.transport import parse_endpoints

    if not connect:
        raise UsageError("--connect ENDPOINT is required (e.g. tcp/127.0.0.1:7447)")
    try:
        return parse_endpoints(connect)
    except ValueError as exc:
        raise UsageError(f"--connect {connect}: {exc}") from None


def _parse_ids(spec: str | None, n: int) -> list[int]:
    if spec is None:
        return list(range(n))
    if not spec.strip():
        raise UsageError(
            "--ids: empty; give robot ids such as 0-9 or 3,5 (or leave --ids out for all)"
        )
    try:
        out = roles.parse_ids(spec)
    except ValueError as exc:
        raise UsageError(f"--ids: {exc}") from None
    bad = [i for i in out if not 0 <= i < n]
    if bad:
        raise UsageError(f"--ids: no such robot(s) {roles.compact_ids(bad)} (the swarm has {n})")
    return out


def build_parser(extra: frozenset[str] = frozenset()) -> argparse.ArgumentParser:
    """The `swarm` parser; ``extra``: heavy commands (inject, report) to define fully."""
    p = argparse.ArgumentParser(prog="swarm", description=__doc__)
    p.add_argument("-v", "--verbose", action="store_true")
    sub = p.add_subparsers(dest="command")

    run = sub.add_parser("run", help="run a whole swarm (router, world, agents)")
    _add_scenario_args(run)
    run.add_argument(
        "--out",
        help="run directory (default: runs/<run-id>); an earlier run there is first moved "
        "to DIR.1 (.2, ...)",
    )
    run.add_argument("--connect", help="existing zenoh router endpoint(s), comma-separated")
    run.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    run.add_argument("--quiet", action="store_true", help="no progress bar or table")
    _add_live_arg(run, optional_port=True)
    _add_security_args(run, generated=True)
    _add_access_args(run, run=True)
    run.set_defaults(func=cmd_run)

    world = sub.add_parser("world", help="start the world process alone")
    _add_scenario_args(world)
    world.add_argument("--connect", required=True)
    world.add_argument("--out")
    world.add_argument("--ready-timeout", type=float, default=120.0, dest="ready_timeout")
    _add_live_arg(world, optional_port=False)
    _add_security_args(world, generated=False)
    _add_access_args(world, run=False)
    world.set_defaults(func=cmd_world)

    agent = sub.add_parser("agent", help="start agents alone (one process, --ids)")
    _add_scenario_args(agent)
    agent.add_argument("--connect", required=True)
    agent.add_argument("--ids", help="robot ids, e.g. 0-9 or 3,5 (default: all)")
    agent.add_argument("--world-timeout", type=float, default=120.0, dest="world_timeout")
    _add_security_args(agent, generated=False)
    _add_access_args(agent, run=False)
    agent.set_defaults(func=cmd_agent)

    keygen = sub.add_parser("keygen", help="make a swarm key (or robot keys for an agent host)")
    keygen.add_argument("file", help="where to write it (mode 0600)")
    keygen.add_argument("--from", dest="source", help="derive robot keys from this swarm key")
    keygen.add_argument("--ids", help="robots of the agent host, e.g. 0-14 (with --from)")
    keygen.add_argument("--force", action="store_true", help="overwrite an existing file")
    keygen.set_defaults(func=cmd_keygen)
    _add_extra_commands(sub, extra)

    _add_router_parser(sub)
    _add_users_parser(sub)

    from deploy.study import add_study_parser  # the study's flags live with the study

    add_study_parser(sub, _add_scenario_args).set_defaults(func=cmd_study)
    for command in sub.choices.values():  # `swarm run -v` as well as `swarm -v run`
        if command.add_help:  # not the one-line stubs of the heavy commands
            command.add_argument(
                "-v", "--verbose", action="store_true", default=argparse.SUPPRESS,
                help="debug logging (also before the command)",
            )  # fmt: skip
    return p


def _add_router_parser(sub: Any) -> None:
    router = sub.add_parser("router", help="start a zenoh router")
    router.add_argument(
        "--listen", default="tcp/127.0.0.1:7447", help="tcp/HOST:PORT or tls/HOST:PORT"
    )
    router.add_argument("--connect", help="other routers to join, comma-separated")
    g = router.add_argument_group("transport access (docs/deploy.md)")
    g.add_argument(
        "--auth",
        metavar="USERS_FILE",
        help="only these users may connect (user:password lines, `swarm users`)",
    )
    g.add_argument(
        "--acl",
        action="store_true",
        help="access control from the users' names: world, agent-<ids>, launcher, operator "
        "publish only their own keys; router-<name> are linked routers; others get nothing",
    )
    g.add_argument("--run-id", dest="run_id", help="with --acl: this run only (default: any run)")
    g.add_argument(
        "--peer-cn",
        dest="peer_cn",
        action="append",
        default=[],
        help="with --acl: trust the routers this one connects to whose TLS certificate has "
        "this common name (repeatable)",
    )
    g.add_argument("--show-acl", action="store_true", help="print the zenoh ACL and exit")
    g.add_argument("--credentials", help="this router's user:password, for routers it connects to")
    g.add_argument("--tls-cert", dest="tls_cert", help="the certificate of a tls/ listener (PEM)")
    g.add_argument("--tls-key", dest="tls_key", help="its private key (PEM)")
    g.add_argument("--tls-ca", dest="tls_ca", help="the CA of tls/ routers it connects to")
    router.set_defaults(func=cmd_router)


def _add_users_parser(sub: Any) -> None:
    users = sub.add_parser(
        "users", help="make a router's users file and each process's credentials"
    )
    users.add_argument("dir", help="where to write `users` and `<user>.cred` (mode 0600)")
    users.add_argument(
        "--agents",
        action="append",
        default=[],
        metavar="IDS",
        help="the robots of one agent process, e.g. 0-14 (repeatable: one per process)",
    )
    users.add_argument(
        "--router",
        dest="routers",
        action="append",
        default=[],
        metavar="NAME",
        help="a linked router's user router-NAME (repeatable)",
    )
    users.add_argument("--launcher", action="store_true", help="also a launcher user")
    users.add_argument("--force", action="store_true", help="overwrite an existing users file")
    users.set_defaults(func=cmd_users)


#: commands whose modules are heavy (zenoh, mcap): imported only when asked for
_EXTRA_COMMANDS = {
    "inject": ("deploy.inject", "add_inject_parser", "change a running swarm (loss, blackout...)"),
    "report": ("deploy.report", "add_report_parser", "rebuild a run's outputs from its recording"),
    "compare": ("deploy.compare", "add_compare_parser", "runs side by side: metrics and overlays"),
}


def _add_extra_commands(sub: Any, wanted: frozenset[str]) -> None:
    """`swarm inject` and `swarm report`: their whole parser when the command line asks
    for one of them, else a one-line entry for `swarm --help` (`swarm run` stays light)."""
    for name, (module, builder, text) in _EXTRA_COMMANDS.items():
        if name in wanted:
            getattr(importlib.import_module(module), builder)(sub)
        else:
            sub.add_parser(name, help=text, add_help=False)


def main(argv: list[str] | None = None) -> int:
    """`swarm` (the console script is deploy.entry.main, which starts `swarm run`'s
    zygote before it imports this module; called here, the zygote starts after)."""
    from deploy.entry import main as entry

    return entry(argv)


def run_command(argv: list[str], zygote_proc: subprocess.Popen[bytes] | None) -> int:
    """Run the normalised ``argv``; ``zygote_proc``: the zygote started for it, if any."""
    zygote = None
    if zygote_proc is not None:
        from deploy.children import Zygote

        zygote = Zygote(zygote_proc)
    try:
        return _main(argv, zygote)
    finally:
        if zygote is not None:
            zygote.stop()  # a no-op once the run has ended it


def _main(argv: list[str], zygote: Zygote | None) -> int:
    from deploy.config import ConfigError

    parser = build_parser(frozenset(argv[:1]) & _EXTRA_COMMANDS.keys())
    args = parser.parse_args(argv)
    if not getattr(args, "command", None):
        args = parser.parse_args(["run", *argv])
    _setup_logging(args.verbose, args.command, quiet=bool(getattr(args, "quiet", False)))
    t0 = time.perf_counter()
    try:
        if args.func is cmd_run:
            return cmd_run(args, zygote)
        return int(args.func(args))
    except ConfigError as exc:
        print(f"swarm {args.command}: invalid configuration: {exc}", file=sys.stderr)
        return 2
    except (UsageError, RunInProgress) as exc:
        print(f"swarm {args.command}: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(
            f"swarm {args.command}: interrupted after {time.perf_counter() - t0:.1f} s",
            file=sys.stderr,
        )
        return 130


if __name__ == "__main__":
    sys.exit(main())
