"""Transport access for a swarm's routers: users, zenoh access control, TLS (SPEC §10).

Three things a zenoh router can enforce before a message reaches anyone, built here as
plain data and files (no zenoh, no asyncio; ``protocol.transport`` puts them into
zenoh configs):

- **Who may connect**: zenoh's user/password authentication. The router reads a users
  file (``transport/auth/usrpwd/dictionary_file``: one ``user:password`` per line); a
  client presents one of those pairs (``transport/auth/usrpwd/user``, ``password``),
  read from a credentials file holding its own line. A client with no or wrong
  credentials cannot open a session.
- **Who may publish, subscribe and declare what**: zenoh's ``access_control``, with
  ``default_permission: deny`` and one policy per user of the run, the user's rights
  named by its username (:func:`principal_of`): ``world``, ``launcher``, ``operator``,
  ``agent-<ids>`` (an agent process and its robots, ids as ``0-14`` or ``3,5,9-11``)
  and ``router`` / ``router-<name>`` (another router linked to this one). The world
  may publish only the world's keys, an agent only ``tx/<id>``, ``cmd/<id>``,
  ``ctl/ready/<id>`` and ``ctl/report/<id>`` of its own robots and its own liveliness
  tokens, the launcher ``ctl/agent_exit``, the operator ``ctl/inject`` (the same split as
  :func:`protocol.auth.expected_sender`); anyone else, nothing at all.
- **Whom a link talks to**: TLS endpoints (``tls/HOST:PORT``) with a certificate and
  key on the listening router and the CA that signed it on the connecting side.

The rights (:class:`Grants`) are key expressions under ``swarm/<run>/``; a router that
serves any run (``swarm router --acl``) uses ``swarm/*/``. What is and is not enforced:
docs/security.md, "Transport access".
"""

from __future__ import annotations

import logging
import re
import secrets
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

from protocol.auth import _warn_if_open, write_key_file
from protocol.files import read_text_file
from protocol.keys import compact_ids, parse_ids

__all__ = [
    "AccessError",
    "ClientAccess",
    "Credentials",
    "Grants",
    "Principal",
    "RouterAccess",
    "RunAccess",
    "TlsFiles",
    "acl_config",
    "agent_user",
    "grants",
    "make_run_access",
    "principal_of",
    "read_credentials",
    "read_usernames",
    "write_credentials",
    "write_users_file",
]

WORLD: Final = "world"
LAUNCHER: Final = "launcher"
OPERATOR: Final = "operator"
ROUTER: Final = "router"
KINDS: Final = (WORLD, LAUNCHER, OPERATOR, "agent", ROUTER)

_USER = re.compile(r"[A-Za-z0-9_.,-]{1,128}")
_ROUTER_USER = re.compile(r"router(-[A-Za-z0-9_.-]{1,64})?")
_ID = r"(0|[1-9][0-9]{0,9})"
_IDS = re.compile(rf"{_ID}(-{_ID})?(,{_ID}(-{_ID})?)*")
#: every message kind zenoh's access control knows (zenoh 1.x)
ALL_MESSAGES: Final = (
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "reply",
    "declare_queryable",
    "liveliness_token",
    "liveliness_query",
    "declare_liveliness_subscriber",
)
PASSWORD_BYTES: Final = 24

log = logging.getLogger("swarm.access")


class AccessError(ValueError):
    """A users, credentials or certificate file, or a username, that cannot be used."""


# ------------------------------------------------------------------------ credentials


@dataclass(frozen=True)
class Credentials:
    """A zenoh user and its password (``repr`` never shows the password)."""

    user: str
    password: str = field(repr=False)

    def __post_init__(self) -> None:
        if not isinstance(self.user, str) or _USER.fullmatch(self.user) is None:
            raise AccessError(f"user: expected 1-128 of [A-Za-z0-9_.,-], got {self.user!r}")
        # zenoh's users file is `user:password` lines, both sides trimmed: no whitespace.
        if not isinstance(self.password, str) or not re.fullmatch(r"\S{8,256}", self.password):
            raise AccessError(f"password of {self.user!r}: expected 8-256 non-blank characters")

    @classmethod
    def generate(cls, user: str) -> Credentials:
        """``user`` with a fresh random password (24 bytes from the OS's CSPRNG)."""
        return cls(user, secrets.token_urlsafe(PASSWORD_BYTES))

    def line(self) -> str:
        """``user:password``: a line of the router's users file, a client's credentials file."""
        return f"{self.user}:{self.password}"


def _read(path: Path, what: str) -> str:
    try:
        return read_text_file(path)
    except OSError as exc:
        raise AccessError(f"{what} {path}: cannot read it ({exc.strerror})") from None
    except UnicodeDecodeError:
        raise AccessError(f"{what} {path}: not text") from None


def _parse_lines(text: str, path: Path, what: str, *, comments: bool = True) -> list[Credentials]:
    out: list[Credentials] = []
    for n, raw in enumerate(text.splitlines(), 1):
        line = raw.strip()
        if line.startswith("#") and not comments:
            # zenoh reads the users file itself, and a comment stops its router
            raise AccessError(f"{what} {path}:{n}: zenoh reads no comments; remove the line")
        if not line or line.startswith("#"):
            continue
        user, colon, password = line.partition(":")
        if not colon:
            raise AccessError(f"{what} {path}:{n}: expected `user:password`")
        try:
            out.append(Credentials(user.strip(), password.strip()))
        except AccessError as exc:
            raise AccessError(f"{what} {path}:{n}: {exc}") from None
    return out


def write_credentials(path: Path, credentials: Credentials) -> Path:
    """A client's credentials file: its one ``user:password`` line, mode 0600."""
    return write_key_file(path, credentials.line() + "\n")


def read_credentials(path: Path) -> Credentials:
    """The credentials in ``path`` (one ``user:password`` line); AccessError if not."""
    found = _parse_lines(_read(path, "credentials file"), path, "credentials file")
    if len(found) != 1:
        raise AccessError(
            f"credentials file {path}: expected one `user:password` line, found {len(found)}"
        )
    _warn_if_open(path, "credentials file")
    return found[0]


def write_users_file(path: Path, users: Iterable[Credentials]) -> Path:
    """The router's users file (zenoh's usrpwd dictionary), mode 0600."""
    users = list(users)
    names = [c.user for c in users]
    if not users or len(set(names)) != len(names):
        raise AccessError(f"users: expected distinct users, got {names}")
    return write_key_file(path, "".join(c.line() + "\n" for c in users))


def read_usernames(path: Path) -> list[str]:
    """The users of a users file, checked as zenoh will read it (AccessError if not)."""
    found = _parse_lines(_read(path, "users file"), path, "users file", comments=False)
    users = [c.user for c in found]
    if not users:
        raise AccessError(f"users file {path}: no `user:password` line in it")
    if len(set(users)) != len(users):
        raise AccessError(f"users file {path}: a user is listed twice")
    _warn_if_open(path, "users file")
    return users


# ------------------------------------------------------------------------- principals


def agent_user(ids: Iterable[int]) -> str:
    """The username of the agent process of robots ``ids``: ``agent-0-14``, ``agent-3,5``."""
    ids = list(ids)
    if not ids or any(isinstance(i, bool) or not isinstance(i, int) or i < 0 for i in ids):
        raise AccessError(f"ids: expected robot ids >= 0, got {ids!r}")
    return f"agent-{compact_ids(ids)}"


@dataclass(frozen=True)
class Principal:
    """Who a username stands for: ``kind`` (world, launcher, operator, agent, router)
    and, for an agent process, its robots."""

    kind: str
    ids: tuple[int, ...] = ()


def principal_of(user: str) -> Principal | None:
    """The principal a username names (None: a user with no rights in a swarm)."""
    if user in (WORLD, LAUNCHER, OPERATOR):
        return Principal(user)
    if _ROUTER_USER.fullmatch(user):
        return Principal(ROUTER)
    if user.startswith("agent-") and _IDS.fullmatch(user[6:]):
        try:
            ids = tuple(sorted(set(parse_ids(user[6:]))))
        except ValueError:
            return None
        if ids and agent_user(ids) == user:  # canonical form only: one name per process
            return Principal("agent", ids)
    return None


@dataclass(frozen=True)
class Grants:
    """What a principal may do, as key expressions under ``swarm/<run>/``.

    ``publish``: keys it may put on; ``subscribe``: keys it may subscribe to (and be
    delivered puts on); ``tokens``: liveliness tokens it may declare; ``watch``:
    liveliness tokens it may watch.
    """

    publish: tuple[str, ...]
    subscribe: tuple[str, ...]
    tokens: tuple[str, ...] = ()
    watch: tuple[str, ...] = ()


_WORLD_GRANTS: Final = Grants(
    publish=(
        "rx/*",
        "state/*",
        "clock",
        "ctl/shutdown",
        "ctl/shutdown/*",
        "ctl/restart/*",
        "ctl/progress",
        "ctl/done",
        "ctl/inject/ack",
        "ctl/agent_lost",
    ),
    subscribe=("tx/*", "cmd/*", "ctl/ready/*", "ctl/report/*", "ctl/agent_exit", "ctl/inject"),
    tokens=("ctl/alive/world/0",),
    watch=("ctl/alive/**",),
)
_LAUNCHER_GRANTS: Final = Grants(
    publish=("ctl/agent_exit",),
    subscribe=("ctl/progress", "ctl/shutdown", "ctl/done", "ctl/agent_lost"),
    tokens=("ctl/alive/launcher/0",),
    watch=("ctl/alive/**",),
)
_OPERATOR_GRANTS: Final = Grants(
    publish=("ctl/inject",),
    subscribe=("ctl/inject/ack", "ctl/progress", "ctl/done"),
    watch=("ctl/alive/**",),
)


def grants(principal: Principal) -> Grants | None:
    """The rights of ``principal`` in a run (None for a router: it is trusted with
    every message under ``swarm/**``, see :func:`acl_config`)."""
    if principal.kind == WORLD:
        return _WORLD_GRANTS
    if principal.kind == LAUNCHER:
        return _LAUNCHER_GRANTS
    if principal.kind == OPERATOR:
        return _OPERATOR_GRANTS
    if principal.kind == "agent":
        ids = principal.ids
        return Grants(
            publish=tuple(
                f"{k}/{i}" for i in ids for k in ("tx", "cmd", "ctl/ready", "ctl/report")
            ),
            subscribe=(
                *(f"{k}/{i}" for i in ids for k in ("state", "rx", "ctl/restart", "ctl/shutdown")),
                "clock",
                "ctl/shutdown",
            ),
            tokens=tuple(f"ctl/alive/agent/{i}" for i in ids),
            watch=("ctl/alive/world/0",),
        )
    return None


# ----------------------------------------------------------------------------- the ACL


def _rule(
    rules: list[dict[str, Any]], messages: Sequence[str], flow: str, keys: Sequence[str]
) -> str:
    rule_id = f"r{len(rules)}"
    rules.append(
        {
            "id": rule_id,
            "messages": list(messages),
            "flows": [flow],
            "permission": "allow",
            "key_exprs": list(keys),
        }
    )
    return rule_id


def _principal_rules(rules: list[dict[str, Any]], g: Grants, prefix: str) -> list[str]:
    """zenoh rules for ``g``: ingress is what the client sends, egress what the router
    forwards to it."""

    def under(keys: Sequence[str]) -> list[str]:
        return [prefix + k for k in keys]

    ids = [
        _rule(rules, ["put"], "ingress", under(g.publish)),
        _rule(rules, ["declare_subscriber"], "ingress", under(g.subscribe)),
        _rule(rules, ["put"], "egress", under(g.subscribe)),
        # A zenoh client sends a put only if it knows of a matching subscriber (write
        # side filtering): every user learns the run's subscriber declarations.
        _rule(rules, ["declare_subscriber"], "egress", [prefix + "**"]),
    ]
    if g.tokens:
        ids.append(_rule(rules, ["liveliness_token"], "ingress", under(g.tokens)))
    if g.watch:
        ids.append(
            _rule(
                rules,
                ["declare_liveliness_subscriber", "liveliness_query"],
                "ingress",
                under(g.watch),
            )
        )
        ids.append(_rule(rules, ["liveliness_token", "reply"], "egress", under(g.watch)))
    return ids


def acl_config(
    users: Iterable[str], run_id: str | None = None, *, peer_common_names: Sequence[str] = ()
) -> dict[str, Any]:
    """zenoh's ``access_control`` section for the ``users`` of a swarm's router.

    Default deny. Every user that :func:`principal_of` knows gets a policy with its
    :func:`grants` under ``swarm/<run_id>/`` (``swarm/*/`` with ``run_id=None``: any
    run); router users, and the routers this one connects to over TLS whose
    certificate's common name is in ``peer_common_names``, may send and receive every
    message under ``swarm/**``. Any other user, and an unauthenticated link, gets
    nothing.
    """
    if run_id is not None and not re.fullmatch(r"[A-Za-z0-9_-]{1,64}", run_id):
        raise AccessError(f"run id must match [A-Za-z0-9_-]{{1,64}}, got {run_id!r}")
    prefix = f"swarm/{run_id or '*'}/"
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    routers: list[str] = []
    owner: dict[int, str] = {}  # robot id -> the agent user that speaks for it
    for user in dict.fromkeys(users):  # keeps order, drops repeats
        principal = principal_of(user)
        if principal is None:
            log.warning(
                "user %r has no rights in a swarm (not world, launcher, operator, "
                "agent-<ids> or router-<name>)",
                user,
            )
            continue
        for i in principal.ids:
            if owner.setdefault(i, user) != user:
                # Both could speak for the robot, and their sequence numbers would
                # make each other's messages replays.
                raise AccessError(
                    f"users {owner[i]!r} and {user!r} are both robot {i}'s agent "
                    "(each robot is in one agent process)"
                )
        if principal.kind == ROUTER:
            routers.append(user)
            continue
        g = grants(principal)
        assert g is not None
        subject = f"s{len(subjects)}"
        subjects.append({"id": subject, "usernames": [user]})
        policies.append(
            {
                "id": f"p{len(policies)}",
                "rules": _principal_rules(rules, g, prefix),
                "subjects": [subject],
            }
        )
    if routers or peer_common_names:
        trusted = []
        if routers:
            trusted.append({"id": "routers", "usernames": routers})
        if peer_common_names:
            trusted.append({"id": "peer-routers", "cert_common_names": list(peer_common_names)})
        subjects.extend(trusted)
        everything = [
            _rule(rules, ALL_MESSAGES, flow, ["swarm/**"]) for flow in ("ingress", "egress")
        ]
        policies.append(
            {"id": "routers", "rules": everything, "subjects": [s["id"] for s in trusted]}
        )
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


# -------------------------------------------------------------------------------- TLS


def wrong_user(user: str, role: str, ids: Sequence[int] = ()) -> str | None:
    """Why ``user``'s credentials are another process's under the swarm's naming
    (:func:`principal_of`) for a ``role`` (``world``, ``agent`` of robots ``ids``,
    ``operator``: `swarm inject`), or None. A router with --acl would let such a process
    do nothing it must (agent-0-2's credentials for robots 3-4 made the world wait for
    robots "not present"; an agent's for `swarm inject` waited out its timeout). A user
    the naming does not know is left to the router."""
    principal = principal_of(user)
    if principal is None:
        return None
    what = f"--credentials: user {user!r}"
    if role in (WORLD, OPERATOR) and principal.kind != role:
        return f"{what} is not the {role}'s (user {role!r}): its router would refuse it"
    if role == "agent":
        if principal.kind != "agent":
            return f"{what} is not an agent process's (agent-<ids>)"
        if not set(ids) <= set(principal.ids):
            return (
                f"{what} acts for robots {compact_ids(principal.ids)} only, not for "
                f"{compact_ids(sorted(set(ids) - set(principal.ids)))} of --ids "
                f"{compact_ids(ids)} (the credentials of `swarm users ... --agents "
                f"{compact_ids(ids)}`)"
            )
    return None


#: what a PEM file of each kind must hold: zenoh (rustls) reads certificates and
#: unencrypted private keys (PKCS#8, PKCS#1 RSA, SEC1 EC) and ignores anything else
_PEM_BEGIN: Final = {
    "ca": re.compile(r"^-----BEGIN CERTIFICATE-----\s*$", re.M),
    "cert": re.compile(r"^-----BEGIN CERTIFICATE-----\s*$", re.M),
    "key": re.compile(r"^-----BEGIN (RSA |EC )?PRIVATE KEY-----\s*$", re.M),
}
_PEM_MAX_BYTES: Final = 1 << 20


def _check_pem(path: Path, name: str) -> None:
    """``path`` is a PEM file of kind ``name`` (ca, cert, key), else an AccessError that
    names it: zenoh's own error is only that the link could not be opened."""
    what = f"TLS {name} {path}"
    if not path.is_file():
        raise AccessError(f"{what}: {'not a file' if path.exists() else 'no such file'}")
    try:
        with path.open("rb") as fh:
            data = fh.read(_PEM_MAX_BYTES + 1)
    except OSError as exc:
        raise AccessError(f"{what}: cannot read it ({exc.strerror})") from None
    if len(data) > _PEM_MAX_BYTES:
        raise AccessError(f"{what}: over {_PEM_MAX_BYTES >> 20} MiB, not a PEM file")
    text = data.decode("ascii", errors="replace")
    if _PEM_BEGIN[name].search(text) is None:
        if name == "key" and "-----BEGIN ENCRYPTED PRIVATE KEY-----" in text:
            raise AccessError(f"{what}: an encrypted key; zenoh reads only unencrypted ones")
        wanted = "a private key" if name == "key" else "a certificate"
        raise AccessError(f"{what}: not a PEM file with {wanted} in it")
    if name == "key":  # as the swarm's keys and credentials are (certificates are public)
        _warn_if_open(path, "TLS key")


@dataclass(frozen=True)
class TlsFiles:
    """PEM files for TLS links: ``ca`` verifies the other end (a client checks its router
    with it; a router, the routers it connects to); ``cert`` and ``key`` are this side's
    (a router's listening certificate; optional on a client)."""

    ca: str = ""
    cert: str = ""
    key: str = ""

    def __post_init__(self) -> None:
        if bool(self.cert) != bool(self.key):
            raise AccessError("TLS: --tls-cert and --tls-key go together")
        for name in ("ca", "cert", "key"):
            path = getattr(self, name)
            if path:
                _check_pem(Path(path), name)

    def link_section(self, *, listening: bool) -> dict[str, Any]:
        """zenoh's ``transport/link/tls`` section (paths made absolute)."""
        tls: dict[str, Any] = {}
        if self.ca:
            tls["root_ca_certificate"] = str(Path(self.ca).resolve())
        if self.cert:
            side = "listen" if listening else "connect"
            tls[f"{side}_certificate"] = str(Path(self.cert).resolve())
            tls[f"{side}_private_key"] = str(Path(self.key).resolve())
        return tls


def _transport_section(
    usrpwd: Mapping[str, str], tls: TlsFiles | None, *, listening: bool
) -> dict[str, Any]:
    section: dict[str, Any] = {}
    if usrpwd:
        section["auth"] = {"usrpwd": dict(usrpwd)}
    link = tls.link_section(listening=listening) if tls is not None else {}
    if link:
        section["link"] = {"tls": link}
    return section


@dataclass(frozen=True)
class ClientAccess:
    """How a client session proves who it is (``credentials``) and checks its router
    (``tls``)."""

    credentials: Credentials | None = None
    tls: TlsFiles | None = None

    @classmethod
    def from_files(cls, credentials_path: str = "", tls_ca: str = "") -> ClientAccess | None:
        """From a credentials file and a CA file (either may be ""); None if neither."""
        if not credentials_path and not tls_ca:
            return None
        creds = read_credentials(Path(credentials_path)) if credentials_path else None
        return cls(creds, TlsFiles(ca=tls_ca) if tls_ca else None)

    def transport_section(self) -> dict[str, Any]:
        """zenoh's ``transport`` section of a client config."""
        c = self.credentials
        usrpwd = {"user": c.user, "password": c.password} if c is not None else {}
        return _transport_section(usrpwd, self.tls, listening=False)


@dataclass(frozen=True)
class RouterAccess:
    """What a router enforces: ``users_file`` turns on user/password authentication,
    ``acl`` (zenoh's ``access_control`` section, :func:`acl_config`) access control;
    ``tls`` gives its listening certificate and key and the CA of routers it connects
    to; ``credentials`` are its own, for routers it connects to that ask for them."""

    users_file: str = ""
    acl: Mapping[str, Any] | None = None
    tls: TlsFiles | None = None
    credentials: Credentials | None = None

    def __post_init__(self) -> None:
        if self.acl is not None and not self.users_file:
            raise AccessError("--acl needs --auth USERS: its subjects are usernames")
        if self.users_file:
            read_usernames(Path(self.users_file))  # zenoh's own error would be vaguer

    def transport_section(self) -> dict[str, Any]:
        """zenoh's ``transport`` section of a router config."""
        usrpwd: dict[str, str] = {}
        if self.users_file:
            usrpwd["dictionary_file"] = str(Path(self.users_file).resolve())
        if self.credentials is not None:
            usrpwd |= {"user": self.credentials.user, "password": self.credentials.password}
        return _transport_section(usrpwd, self.tls, listening=True)


# ----------------------------------------------------------------- `swarm run --secure`


@dataclass(frozen=True)
class RunAccess:
    """What `swarm run --secure` made in its run directory: the embedded router's
    users file and ACL, and a credentials file (mode 0600) for each user."""

    router: RouterAccess
    credentials: Mapping[str, Path]

    def client(self, user: str) -> ClientAccess:
        """The client access of ``user`` (read back from its credentials file)."""
        return ClientAccess(read_credentials(self.credentials[user]))


def make_run_access(run_dir: Path, run_id: str, agent_groups: Sequence[Sequence[int]]) -> RunAccess:
    """Generate the users of a run (world, launcher, operator, one per agent process
    with its robots), write ``<run_dir>/users`` and ``<run_dir>/keys/<user>.cred``
    (mode 0600), and build the ACL for exactly this run."""
    users = [WORLD, LAUNCHER, OPERATOR, *(agent_user(ids) for ids in agent_groups)]
    creds = [Credentials.generate(u) for u in users]
    users_file = write_users_file(Path(run_dir) / "users", creds)
    paths = {c.user: write_credentials(Path(run_dir) / "keys" / f"{c.user}.cred", c) for c in creds}
    router = RouterAccess(str(users_file), acl_config(users, run_id))
    return RunAccess(router, paths)
