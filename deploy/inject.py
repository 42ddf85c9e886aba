"""`swarm inject`: change a running swarm over `swarm/<run>/ctl/inject` (SPEC §5).

    swarm inject --run-id ID [--run-dir DIR] [--connect EP[,EP...]] [--timeout S] EVENT
      EVENT:  loss P [--model bernoulli|gilbert_elliott|distance]
              channel --file CHANNEL.toml
              blackout (--ids 3-7 | --region x0,y0,x1,y1) [--for S]
              partition --groups 0-9/10-29 [--for S]
              kill ID
              restart ID

The command line becomes an injection document (world/inject.py, the wire form);
:func:`inject` sends it and waits for the world's acknowledgement. A channel change is
a patch over the channel in force: `loss P` builds the loss model as `swarm run --loss
P --loss-model M` does and keeps the world's current delay and jitter; a channel file
changes exactly the keys it gives (world/inject.py).

What to connect to and with which keys comes from the run directory (``--run-dir``,
default ``runs/<run-id>`` when it exists): its ``connect.txt`` (the embedded router's
port is random), ``swarm.key`` and, for ``swarm run --secure``,
``keys/operator.cred``. ``--connect``, ``--swarm-key`` and ``--credentials`` override
them; without either, the endpoint is ``tcp/127.0.0.1:7447``.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import threading
import time
import tomllib
import uuid
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final, NoReturn

from deploy.config import LOSS_MODELS, channel_overrides
from protocol import keys
from protocol.auth import Keyring, SecureTransport, read_swarm_key
from protocol.files import read_text_file
from protocol.messages import DecodeError, Inject, InjectAck, decode, encode
from world.channel import ChannelConfig
from world.inject import parse_ids

__all__ = [
    "DEFAULT_CONNECT",
    "DEFAULT_TIMEOUT_S",
    "InjectError",
    "InjectRejected",
    "add_inject_parser",
    "cmd_inject",
    "event_document",
    "inject",
    "parse_event_args",
]

log = logging.getLogger(__name__)

DEFAULT_CONNECT: Final = "tcp/127.0.0.1:7447"
DEFAULT_TIMEOUT_S: Final = 10.0
_CLOSE_TIMEOUT_S: Final = 5.0


class InjectError(RuntimeError):
    """The injection did not reach a world, or no acknowledgement came back in time."""


class InjectRejected(InjectError):
    """The world refused the event (nothing changed); ``ack.message`` says why."""

    def __init__(self, message: str, ack: InjectAck) -> None:
        super().__init__(message)
        self.ack = ack


# ------------------------------------------------------------------------- command line


class _UsageError(ValueError):
    """A malformed event command line (parse_event_args raises it instead of exiting)."""


class _RaisingParser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        raise _UsageError(f"{self.prog}: {message}")


def _ids(text: str) -> list[int]:
    try:
        return parse_ids(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _groups(text: str) -> list[list[int]]:
    return [_ids(part) for part in text.split("/")]


def _region(text: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if len(values) != 4 or not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"expected x0,y0,x1,y1 (finite, in m), got {text!r}")
    return values


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not value > 0.0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a finite number > 0, got {text!r}")
    return value


def _robot(text: str) -> int:
    if not text.isdigit():
        raise argparse.ArgumentTypeError(f"expected a robot id (an integer >= 0), got {text!r}")
    return int(text)


def _add_event_forms(parser: argparse.ArgumentParser) -> None:
    """The EVENT sub-commands of `swarm inject`; each sets `event` to its name."""
    forms = parser.add_subparsers(dest="event", metavar="EVENT", required=True)
    loss = forms.add_parser("loss", help="change the loss model to mean loss rate P")
    loss.add_argument("loss", type=float, metavar="P", help="mean loss rate in [0, 1]")
    loss.add_argument("--model", choices=LOSS_MODELS, default="bernoulli", dest="loss_model")
    channel = forms.add_parser("channel", help="change the channel to a TOML table")
    channel.add_argument(
        "--file", required=True, type=Path, help="a [channel] table or a flat table"
    )
    for name, what in (("blackout", "radios dead"), ("partition", "links cut between groups")):
        form = forms.add_parser(name, help=f"{what}, from now on")
        if name == "blackout":
            which = form.add_mutually_exclusive_group(required=True)
            which.add_argument("--ids", type=_ids, help="robot ids, e.g. 3-7 or 1,3,5-7")
            which.add_argument(
                "--region", type=_region, help="x0,y0,x1,y1 in m (--region=-5,-5,5,5)"
            )
        else:
            form.add_argument(
                "--groups", type=_groups, required=True, help="id lists split by /: 0-9/10-29"
            )
        form.add_argument(
            "--for", type=_positive, dest="duration", metavar="S", help="s (default: to the end)"
        )
    for name in ("kill", "restart"):
        form = forms.add_parser(name, help=f"{name} the agent of robot ID")
        form.add_argument("robot", type=_robot, metavar="ID")


def add_inject_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add `swarm inject` to the CLI's subparsers (an argparse _SubParsersAction)."""
    parser: argparse.ArgumentParser = subparsers.add_parser(
        "inject",
        help="change a running swarm: loss, channel, blackout, partition, kill, restart",
        description=__doc__.split("\n\n")[0] if __doc__ else None,
    )
    parser.add_argument("--run-id", required=True, dest="run_id", help="the running swarm's id")
    parser.add_argument(
        "--run-dir",
        dest="run_dir",
        help="the run's directory, for its endpoints and keys (default runs/<run-id> if it exists)",
    )
    parser.add_argument(
        "--connect",
        help="router endpoint(s), comma-separated (default: the run directory's "
        f"connect.txt, else {DEFAULT_CONNECT})",
    )
    parser.add_argument(
        "--timeout",
        type=_positive,
        default=DEFAULT_TIMEOUT_S,
        help=f"s to wait for the world's acknowledgement (default {DEFAULT_TIMEOUT_S:g})",
    )
    parser.add_argument(
        "--swarm-key",
        dest="swarm_key",
        help="the run's swarm key file (default: the run directory's swarm.key); required "
        "unless --insecure",
    )
    parser.add_argument(
        "--insecure", action="store_true", help="the run is unauthenticated (swarm run --insecure)"
    )
    parser.add_argument(
        "--credentials",
        help="the operator's user:password file for a router with --auth (default: the run "
        "directory's keys/operator.cred, which swarm run --secure writes)",
    )
    parser.add_argument(
        "--tls-ca", dest="tls_ca", help="the CA that signed the tls/ router's certificate"
    )
    _add_event_forms(parser)
    parser.set_defaults(func=cmd_inject)
    return parser


def _from_run_dir(args: argparse.Namespace) -> None:
    """Fill ``--connect``, ``--swarm-key`` and ``--credentials`` from the run directory
    where the command line leaves them out. ValueError for a named --run-dir that is
    not there."""
    from deploy.rundir import read_connect

    if args.run_dir is not None:
        run_dir = Path(args.run_dir)
        if not run_dir.is_dir():
            raise ValueError(f"--run-dir: no such directory {run_dir}")
    else:
        run_dir = Path("runs") / args.run_id
    recorded = read_connect(run_dir)
    if args.connect is None:
        args.connect = ",".join(recorded) or DEFAULT_CONNECT
    key, cred = run_dir / "swarm.key", run_dir / "keys" / "operator.cred"
    if args.swarm_key is None and not args.insecure and key.is_file():
        args.swarm_key = str(key)
    if args.credentials is None and cred.is_file():
        args.credentials = str(cred)


def _check_operator(access: Any) -> None:
    """A ValueError when the credentials are another process's (an agent's, the
    world's): a router with --acl lets only the operator publish ctl/inject."""
    from protocol.access import OPERATOR, wrong_user

    user = access.credentials.user if access is not None and access.credentials else None
    if user is not None and (problem := wrong_user(user, OPERATOR)) is not None:
        raise ValueError(problem)


def _ended(args: argparse.Namespace) -> Path | None:
    """The metrics.json of the run directory if the run has ended, else None. A run
    writes it last (its world, or the launcher for a run that failed), and a new run into
    the same directory first moves the earlier one away, so it is there only once no
    world is left to answer."""
    run_dir = Path(args.run_dir) if args.run_dir is not None else Path("runs") / args.run_id
    metrics = run_dir / "metrics.json"
    return metrics if metrics.is_file() else None


def event_document(args: argparse.Namespace) -> dict[str, Any]:
    """The injection document of parsed EVENT arguments; ValueError names the argument."""
    form = args.event
    if form == "loss":
        try:  # exactly the channel of `swarm run --loss P --loss-model M`, without delays
            channel = channel_overrides({}, args.loss, args.loss_model)
        except ValueError as exc:
            raise ValueError(f"loss {args.loss:g} --model {args.loss_model}: {exc}") from exc
        return {"type": "channel", "channel": channel}
    if form == "channel":
        return {"type": "channel", "channel": _channel_file(args.file)}
    if form in ("kill", "restart"):
        return {"type": form, "robot": args.robot}
    doc: dict[str, Any] = {"type": form}
    if form == "blackout":
        if args.ids is not None:
            doc["robots"] = args.ids
        else:
            doc["region"] = args.region
    elif form == "partition":
        doc["groups"] = args.groups
    else:
        raise ValueError(f"EVENT: unknown event form {form!r}")
    if args.duration is not None:
        doc["for"] = args.duration
    return doc


def _channel_file(path: Path) -> dict[str, Any]:
    try:
        table: Any = tomllib.loads(read_text_file(path))
    except OSError as exc:
        raise ValueError(f"--file: cannot read {path}: {exc.strerror or exc}") from exc
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"--file: {path} is not TOML: {exc}") from exc
    if isinstance(table.get("channel"), dict):
        table = table["channel"]
    if "loss" in table:  # a whole channel: checked here
        try:
            ChannelConfig.from_dict(table)
        except ValueError as exc:
            raise ValueError(f"--file: {path}: channel.{exc}") from exc
    # Without `loss` it patches the model in force, which only the world knows: it checks
    # the patch and answers (`p_gb = 0.5` for a Gilbert-Elliott run was refused here as
    # a key the default model, none, does not have).
    return dict(table)


def parse_event_args(argv: Sequence[str]) -> dict[str, Any]:
    """The injection document of an EVENT command line, e.g. ["kill", "3"].

    ValueError (with argparse's message) for a malformed command line.
    """
    parser = _RaisingParser(prog="swarm inject", add_help=False)
    _add_event_forms(parser)
    return event_document(parser.parse_args(list(argv)))


# ------------------------------------------------------------------------------ client


@dataclass
class _AckWaiter:
    """Collects the acknowledgement of one request on a zenoh thread."""

    request: str
    ack: InjectAck | None = None
    arrived: threading.Event = field(default_factory=threading.Event)

    def on_sample(self, key: str, payload: bytes) -> None:
        try:
            ack = decode(payload, InjectAck)
        except DecodeError as exc:
            log.warning("dropped a bad acknowledgement on %s: %s", key, exc)
            return
        if ack.request == self.request and not self.arrived.is_set():
            self.ack = ack
            self.arrived.set()


def inject(
    run_id: str,
    event: dict[str, Any],
    connect: Sequence[str],
    timeout_s: float = DEFAULT_TIMEOUT_S,
    keyring: Keyring | None = None,
) -> InjectAck:
    """Send injection document `event` to the world of run `run_id`; return its InjectAck.

    `timeout_s` bounds the whole exchange (connect, finding the world, the answer).
    InjectError (naming the run id and the endpoints) if the router cannot be reached, no
    world listens on ctl/inject, or no acknowledgement comes in time; InjectRejected if
    the world refused the event. ValueError for a bad run id or a non-plain-data event.
    ``keyring``: the run's swarm key (the operator's key is derived from it); None for
    an unauthenticated (``--insecure``) run.
    """
    keys.validate_run_id(run_id)
    if not timeout_s > 0.0:
        raise ValueError(f"timeout_s: must be > 0, got {timeout_s}")
    endpoints = list(connect)
    where = f"run {run_id!r} via {', '.join(endpoints)}"
    waiter = _AckWaiter(request=uuid.uuid4().hex[:16])
    payload = encode(Inject(request=waiter.request, event=event))
    deadline = time.monotonic() + timeout_s
    from protocol.transport import SyncTransport, TransportError

    try:
        raw = SyncTransport.open(endpoints, timeout_s=timeout_s)
    except TransportError as exc:
        raise InjectError(f"{where}: cannot connect: {exc}") from exc
    transport: Any = raw
    if keyring is not None:
        transport = SecureTransport(
            raw, keyring, lambda reason, key: log.warning("dropped on %s: %s", key, reason)
        )
    try:
        transport.subscribe(keys.ctl(run_id, "inject/ack"), waiter.on_sample)
        try:
            transport.wait_matching(keys.ctl(run_id, "inject"), _left(deadline))
        except TransportError as exc:
            raise InjectError(
                f"{where}: no world listens on {keys.ctl(run_id, 'inject')} "
                f"within {timeout_s:g} s (is the run id right, is the world running?)"
            ) from exc
        transport.publish(keys.ctl(run_id, "inject"), payload)
        if not waiter.arrived.wait(_left(deadline)):
            raise InjectError(
                f"{where}: no acknowledgement from the world within {timeout_s:g} s (a world "
                "drops an injection sealed with another swarm key; a router refuses one from "
                "credentials that may not publish ctl/inject: the operator's?)"
            )
    finally:
        _close(raw)
    ack = waiter.ack
    assert ack is not None  # set before `arrived`
    if not ack.ok:
        raise InjectRejected(f"{where}: the world rejected the event: {ack.message}", ack)
    return ack


def _left(deadline: float) -> float:
    # wait_matching wants a positive timeout; a spent budget still gets one quick look.
    return max(deadline - time.monotonic(), 1e-3)


def _close(transport: Any) -> None:
    from protocol.transport import TransportError

    try:
        transport.close(timeout=_CLOSE_TIMEOUT_S)
    except TransportError as exc:
        log.warning("inject: closing the session failed: %s", exc)


def cmd_inject(args: argparse.Namespace) -> int:
    """`swarm inject`: 0 once applied, 1 if it failed or was rejected, 2 for a bad command line."""
    try:
        keys.validate_run_id(args.run_id)
        _from_run_dir(args)
        from protocol.transport import parse_endpoints

        try:
            connect = parse_endpoints(args.connect)  # checked before any session
        except ValueError as exc:
            raise ValueError(f"--connect {args.connect}: {exc}") from None
        document = event_document(args)
        Inject(request="check", event=document)  # plain data the wire can carry
        keyring = None
        if not args.insecure:
            if not args.swarm_key:
                run_dir = Path(args.run_dir or Path("runs") / args.run_id)
                where = (
                    f"no swarm.key in the run directory {run_dir}"
                    if run_dir.is_dir()
                    else f"no run directory {run_dir} to find it in (--run-dir)"
                )
                raise ValueError(f"--swarm-key FILE is required (or --insecure): {where}")
            try:
                keyring = Keyring(args.run_id, read_swarm_key(Path(args.swarm_key)))
            except UnicodeDecodeError:
                raise ValueError(f"swarm key {args.swarm_key}: not a key (not text)") from None
        from protocol.access import ClientAccess

        access = ClientAccess.from_files(args.credentials or "", args.tls_ca or "")
        _check_operator(access)
    except ValueError as exc:  # AccessError and AuthError too
        print(f"swarm inject: {exc}", file=sys.stderr)
        return 2
    if (metrics := _ended(args)) is not None:
        print(
            f"swarm inject: run {args.run_id!r} has ended ({metrics} is written)", file=sys.stderr
        )
        return 1
    from protocol.transport import client_access

    try:
        with client_access(access):
            ack = inject(args.run_id, document, connect, args.timeout, keyring)
    except (InjectError, ValueError) as exc:
        print(f"swarm inject: {exc}", file=sys.stderr)
        return 1
    print(f"applied at tick {ack.k} (t = {ack.t:g} s): {ack.message}")
    return 0
