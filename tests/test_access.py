"""Transport access (SPEC §10): who may connect to a router, what each user may publish,
TLS endpoints, and `swarm run --secure`.

The pure part (protocol.access: users, credentials, the ACL) is checked against
protocol.auth's sender table without zenoh; the rest with real sessions on loopback.
Deliveries are awaited on a marker published after the message that must not arrive
(zenoh keeps one session's order, and the router forwards in that order), never on
sleeps.
"""

from __future__ import annotations

import datetime
import ipaddress
import os
import queue
import re
import stat
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from protocol.access import (
    AccessError,
    ClientAccess,
    Credentials,
    RouterAccess,
    TlsFiles,
    acl_config,
    agent_user,
    make_run_access,
    principal_of,
    read_credentials,
    read_usernames,
    write_credentials,
    write_users_file,
)
from protocol.auth import expected_sender, write_key_file
from tests.integration_util import REPO, run_id_for, six_robots

RUN = "acc"
WAIT_S = 10.0


# ------------------------------------------------------------------ pure: users, ACL


def test_credentials_files_round_trip_private_and_hide_the_password(tmp_path: Path) -> None:
    c = Credentials.generate("agent-0-14")
    assert c.password not in repr(c)
    path = write_credentials(tmp_path / "a.cred", c)
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert read_credentials(path) == c
    users = write_users_file(tmp_path / "users", [c, Credentials.generate("world")])
    assert stat.S_IMODE(users.stat().st_mode) == 0o600
    assert read_usernames(users) == ["agent-0-14", "world"]


def test_a_users_file_with_a_comment_is_refused_before_zenoh_reads_it(tmp_path: Path) -> None:
    # It passed the check (comments were skipped), and zenoh's router then failed to
    # start: "router could not listen on tcp/127.0.0.1 after 8 attempt(s)".
    users = write_key_file(tmp_path / "users", "# the swarm\nworld:abcdefgh12\n")
    with pytest.raises(AccessError, match=r"users:1: zenoh reads no comments"):
        read_usernames(users)
    cred = write_key_file(tmp_path / "w.cred", "# mine\nworld:abcdefgh12\n")
    assert read_credentials(cred).user == "world"  # read here, not by zenoh: fine
    from tests.integration_util import run_cli

    res = run_cli(["router", "--listen", "tcp/127.0.0.1:1", "--auth", str(users)], 60)
    assert res.returncode == 2, res.stderr
    assert res.stderr == f"swarm router: users file {users}:1: zenoh reads no comments; " + (
        "remove the line\n"
    ), res.stderr


def test_credentials_and_users_files_open_to_others_are_warned_of(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    # A password file any user could read went unremarked.
    c = Credentials.generate("world")
    cred = write_credentials(tmp_path / "w.cred", c)
    users = write_users_file(tmp_path / "users", [c])
    with caplog.at_level("WARNING", logger="swarm.auth"):
        read_credentials(cred)
        read_usernames(users)
        assert caplog.records == []
        cred.chmod(0o644)
        users.chmod(0o604)
        assert read_credentials(cred) == c and read_usernames(users) == ["world"]
    messages = [r.getMessage() for r in caplog.records]
    assert len(messages) == 2, messages
    assert messages[0].startswith(f"credentials file {cred} is open to others (mode 0644)")
    assert messages[1].startswith(f"users file {users} is open to others (mode 0604)")


@pytest.mark.parametrize(
    "text",
    ["", "no colon\n", "world:\n", ":password1\n", "world:short\n", "a:12345678\nb:12345678\n"],
)
def test_bad_credentials_files_are_refused(tmp_path: Path, text: str) -> None:
    path = tmp_path / "bad.cred"
    path.write_text(text)
    with pytest.raises(AccessError):
        read_credentials(path)


def test_users_file_with_a_user_twice_is_refused(tmp_path: Path) -> None:
    (tmp_path / "users").write_text("world:12345678\nworld:abcdefgh\n")
    with pytest.raises(AccessError, match="twice"):
        read_usernames(tmp_path / "users")
    with pytest.raises(AccessError):
        write_users_file(tmp_path / "u2", [Credentials("a", "12345678")] * 2)


@pytest.mark.parametrize(
    ("user", "kind", "ids"),
    [
        ("world", "world", ()),
        ("launcher", "launcher", ()),
        ("operator", "operator", ()),
        ("router", "router", ()),
        ("router-b", "router", ()),
        ("agent-7", "agent", (7,)),
        ("agent-0-3", "agent", (0, 1, 2, 3)),
        ("agent-3,5,9-11", "agent", (3, 5, 9, 10, 11)),
    ],
)
def test_usernames_name_their_principal(user: str, kind: str, ids: tuple[int, ...]) -> None:
    p = principal_of(user)
    assert p is not None and (p.kind, p.ids) == (kind, ids)
    if kind == "agent":
        assert agent_user(ids) == user


@pytest.mark.parametrize(
    "user", ["guest", "agent-", "agent-01", "agent-0-2,3", "agent-3-1", "World"]
)
def test_other_usernames_have_no_rights(user: str, caplog: pytest.LogCaptureFixture) -> None:
    assert principal_of(user) is None
    with caplog.at_level("WARNING", logger="swarm.access"):
        assert acl_config([user], RUN)["policies"] == []
    # said, as a misspelt user would otherwise be refused everything without a word
    assert [r.getMessage() for r in caplog.records] == [
        f"user {user!r} has no rights in a swarm (not world, launcher, operator, "
        "agent-<ids> or router-<name>)"
    ]


def test_two_agent_users_for_one_robot_are_refused(tmp_path: Path) -> None:
    # Both got the rights of robot 2 (a hand-written users file; `swarm users` refuses
    # it): either could speak for it, and their sequence numbers replay each other's.
    with pytest.raises(AccessError, match="'agent-0-2' and 'agent-2,5' are both robot 2's"):
        acl_config(["world", "agent-0-2", "agent-2,5"], RUN)
    acl_config(["agent-0-2", "agent-0-2", "agent-3-5"], RUN)  # a repeat is one user
    users = write_key_file(tmp_path / "users", "agent-0-2:12345678aa\nagent-2-4:12345678bb\n")
    from tests.integration_util import run_cli

    res = run_cli(["router", "--listen", "tcp/127.0.0.1:1", "--auth", str(users), "--acl"], 60)
    assert res.returncode == 2, res.stderr
    assert res.stderr.startswith("swarm router: users 'agent-0-2' and 'agent-2-4'"), res.stderr


def _includes(pattern: str, key: str) -> bool:
    """Whether key expression ``pattern`` includes the concrete ``key`` (* one chunk,
    ** any number of chunks), as zenoh's access control decides."""

    def match(p: list[str], k: list[str]) -> bool:
        if not p:
            return not k
        if p[0] == "**":
            return any(match(p[1:], k[i:]) for i in range(len(k) + 1))
        return bool(k) and (p[0] == "*" or p[0] == k[0]) and match(p[1:], k[1:])

    return match(pattern.split("/"), key.split("/"))


def _allowed(acl: dict, user: str, message: str, flow: str, key: str) -> bool:
    subjects = {s["id"] for s in acl["subjects"] if user in s.get("usernames", ())}
    rules = {r["id"]: r for r in acl["rules"]}
    for policy in acl["policies"]:
        if subjects & set(policy["subjects"]):
            for rid in policy["rules"]:
                r = rules[rid]
                if (
                    message in r["messages"]
                    and flow in r["flows"]
                    and any(_includes(p, key) for p in r["key_exprs"])
                ):
                    return True
    return False


PER_ROBOT = ("tx", "cmd", "rx", "state", "ctl/restart", "ctl/shutdown")
SHARED = (
    "clock",
    "ctl/shutdown",
    "ctl/progress",
    "ctl/done",
    "ctl/inject",
    "ctl/inject/ack",
    "ctl/agent_exit",
    "ctl/alive/agent/1",
    "ctl/alive/world/0",
    "ctl/ready",
    "other",
)
USERS = ("world", "launcher", "operator", "agent-0-2", "agent-3,5", "guest")


def _principal_name(user: str, key: str) -> str | None:
    """The protocol.auth principal ``user`` speaks as on ``key`` (robot/<i> for an agent)."""
    p = principal_of(user)
    if p is None:
        return None
    if p.kind == "agent":
        m = re.search(r"/(\d+)$", key)
        return f"robot/{m.group(1)}" if m and int(m.group(1)) in p.ids else "robot/?"
    return p.kind


@pytest.mark.parametrize("run_id", [RUN, None])
def test_acl_lets_each_user_publish_exactly_what_auth_expects_of_it(run_id: str | None) -> None:
    """The ACL's put rights are protocol.auth.expected_sender's table: the world its keys,
    an agent its own robots' tx and cmd, the launcher ctl/agent_exit, the operator
    ctl/inject; nobody anything else."""
    acl = acl_config(USERS, run_id)
    assert acl["default_permission"] == "deny"
    run = run_id or "any-run"
    keys = [f"swarm/{run}/{k}/{i}" for k in PER_ROBOT for i in range(7)]
    keys += [f"swarm/{run}/{k}" for k in SHARED]
    for key in keys:
        owner = expected_sender(run, key)
        for user in USERS:
            allowed = _allowed(acl, user, "put", "ingress", key)
            assert allowed == (owner is not None and owner == _principal_name(user, key)), (
                user,
                key,
                owner,
            )
    # Robot reports (an agent process's drop counts) are its robots' too.
    assert _allowed(acl, "agent-3,5", "put", "ingress", f"swarm/{run}/ctl/report/5")
    assert not _allowed(acl, "agent-3,5", "put", "ingress", f"swarm/{run}/ctl/report/4")
    if run_id is not None:  # pinned to one run: nothing in another
        assert not _allowed(acl, "world", "put", "ingress", "swarm/other/clock")


def test_acl_liveliness_and_reads() -> None:
    acl = acl_config(USERS, RUN)
    k = f"swarm/{RUN}"
    assert _allowed(acl, "agent-0-2", "liveliness_token", "ingress", f"{k}/ctl/alive/agent/2")
    assert not _allowed(acl, "agent-0-2", "liveliness_token", "ingress", f"{k}/ctl/alive/agent/3")
    assert not _allowed(acl, "agent-0-2", "liveliness_token", "ingress", f"{k}/ctl/alive/world/0")
    assert _allowed(acl, "world", "liveliness_token", "ingress", f"{k}/ctl/alive/world/0")
    # an agent reads its own robots' state and rx, not another's
    assert _allowed(acl, "agent-0-2", "put", "egress", f"{k}/state/1")
    assert not _allowed(acl, "agent-0-2", "put", "egress", f"{k}/state/3")
    assert not _allowed(acl, "agent-0-2", "declare_subscriber", "ingress", f"{k}/rx/*")
    assert _allowed(acl, "world", "declare_subscriber", "ingress", f"{k}/tx/*")
    # queries and deletes: nobody
    for user in USERS:
        for message in ("query", "delete", "declare_queryable"):
            assert not _allowed(acl, user, message, "ingress", f"{k}/tx/0")


def test_routers_are_trusted_with_the_swarm() -> None:
    acl = acl_config(["world", "router-b"], None, peer_common_names=["router-a.example"])
    assert _allowed(acl, "router-b", "put", "ingress", "swarm/r/tx/3")
    assert _allowed(acl, "router-b", "declare_subscriber", "egress", "swarm/r/**")
    peers = [s for s in acl["subjects"] if "cert_common_names" in s]
    assert peers == [{"id": "peer-routers", "cert_common_names": ["router-a.example"]}]


def test_router_access_needs_users_for_an_acl_and_tls_pairs(tmp_path: Path) -> None:
    with pytest.raises(AccessError, match="--auth"):
        RouterAccess(acl=acl_config(["world"]))
    (tmp_path / "cert.pem").write_text("x")
    with pytest.raises(AccessError, match="together"):
        TlsFiles(cert=str(tmp_path / "cert.pem"))
    with pytest.raises(AccessError, match="no such file"):
        TlsFiles(ca=str(tmp_path / "missing.pem"))


def test_make_run_access_writes_one_private_file_per_user(tmp_path: Path) -> None:
    access = make_run_access(tmp_path, RUN, [[0, 1, 2], [3, 4, 5]])
    users = read_usernames(tmp_path / "users")
    assert users == ["world", "launcher", "operator", "agent-0-2", "agent-3-5"]
    assert stat.S_IMODE((tmp_path / "users").stat().st_mode) == 0o600
    for user in users:
        path = access.credentials[user]
        assert stat.S_IMODE(path.stat().st_mode) == 0o600
        assert read_credentials(path).user == user
    assert {s["usernames"][0] for s in access.router.acl["subjects"]} == set(users)


def test_zenoh_accepts_the_configs(tmp_path: Path) -> None:
    from protocol.transport import client_config, router_config

    access = make_run_access(tmp_path, RUN, [[0]])
    router_config(["tcp/127.0.0.1:7447"], access=access.router)
    client_config(["tcp/127.0.0.1:7447"], access=access.client("agent-0"))


# ----------------------------------------------------------------------- real sessions


def _users(tmp_path: Path, *names: str) -> tuple[Path, dict[str, Credentials]]:
    creds = {n: Credentials.generate(n) for n in names}
    return write_users_file(tmp_path / "users", creds.values()), creds


class Observer:
    """A session that records every put under a key expression (thread-safe), and
    waits for a given payload."""

    def __init__(self, tr, key_expr: str) -> None:
        self.got: queue.Queue[tuple[str, bytes]] = queue.Queue()
        self.seen: list[tuple[str, bytes]] = []
        tr.subscribe(key_expr, lambda k, p: self.got.put((k, p)))

    def until(self, payload: bytes) -> list[tuple[str, bytes]]:
        while True:
            item = self.got.get(timeout=WAIT_S)
            self.seen.append(item)
            if item[1] == payload:
                return self.seen


@pytest.mark.integration
def test_auth_router_refuses_clients_without_valid_credentials(tmp_path: Path) -> None:
    from protocol.transport import EmbeddedRouter, SyncTransport, TransportError

    users, creds = _users(tmp_path, "world", "agent-0")
    with EmbeddedRouter(access=RouterAccess(str(users))) as router:
        ep = [router.endpoint]
        with SyncTransport.open(ep, access=ClientAccess(creds["world"])):
            pass
        wrong = Credentials("world", creds["agent-0"].password)
        unknown = Credentials("nobody", creds["world"].password)
        for access in (None, ClientAccess(wrong), ClientAccess(unknown)):
            with pytest.raises(TransportError, match="could not connect"):
                SyncTransport.open(ep, timeout_s=1.0, access=access)


@contextmanager
def _acl_router(tmp_path: Path, *names: str) -> Iterator[tuple[str, dict[str, ClientAccess]]]:
    from protocol.transport import EmbeddedRouter

    users, creds = _users(tmp_path, *names)
    acl = acl_config(names, RUN)
    with EmbeddedRouter(access=RouterAccess(str(users), acl)) as router:
        yield router.endpoint, {n: ClientAccess(c) for n, c in creds.items()}


@contextmanager
def _sessions(endpoint: str, access: dict[str, ClientAccess], *names: str) -> Iterator[list]:
    from protocol.transport import SyncTransport

    opened = []
    try:
        for n in names:
            opened.append(SyncTransport.open([endpoint], access=access[n]))
        yield opened
    finally:
        for tr in opened:
            tr.close()


@pytest.mark.integration
def test_acl_an_agent_publishes_only_its_own_robots(tmp_path: Path) -> None:
    """agent-0-2's put on cmd/4 (another robot's) and tx/4 never reach a subscriber that
    may read everything; its own cmd/1 and the marker after them do."""
    k = f"swarm/{RUN}"
    with (
        _acl_router(tmp_path, "agent-0-2", "router-probe") as (ep, access),
        _sessions(ep, access, "agent-0-2", "router-probe") as (agent, probe),
    ):
        seen = Observer(probe, f"{k}/**")
        # another robot's keys, the world's, the launcher's and the operator's, and
        # wildcards that would reach other robots' subscribers
        denied = ("cmd/4", "tx/4", "ctl/report/4", "state/0", "rx/1", "clock")
        denied += ("ctl/shutdown", "ctl/shutdown/0", "ctl/restart/2", "ctl/done")
        denied += ("ctl/inject", "ctl/agent_exit", "ctl/agent_lost", "cmd/*", "**")
        for key in (*denied, "cmd/1", "tx/2"):
            agent.wait_matching(f"{k}/{key}")  # so the denied puts are sent, not filtered
        for key in denied:
            agent.publish(f"{k}/{key}", b"not mine")
        agent.publish(f"{k}/cmd/1", b"mine")
        agent.publish(f"{k}/tx/2", b"marker")
        assert seen.until(b"marker") == [(f"{k}/cmd/1", b"mine"), (f"{k}/tx/2", b"marker")]


@pytest.mark.integration
def test_acl_the_world_cannot_publish_a_robots_beacon(tmp_path: Path) -> None:
    k = f"swarm/{RUN}"
    with (
        _acl_router(tmp_path, "world", "router-probe") as (ep, access),
        _sessions(ep, access, "world", "router-probe") as (world, probe),
    ):
        seen = Observer(probe, f"{k}/**")
        for key in ("tx/3", "cmd/3", "ctl/inject", "state/3", "clock"):
            world.wait_matching(f"{k}/{key}")
        for key in ("tx/3", "cmd/3", "ctl/inject"):
            world.publish(f"{k}/{key}", b"not the world's")
        world.publish(f"{k}/state/3", b"state")
        world.publish(f"{k}/clock", b"marker")
        assert seen.until(b"marker") == [(f"{k}/state/3", b"state"), (f"{k}/clock", b"marker")]


@pytest.mark.integration
def test_acl_reads_tokens_and_strangers(tmp_path: Path) -> None:
    """An agent receives its own robots' state, not another's; declares only its own
    liveliness tokens; an authenticated user with no rights publishes nothing."""
    k = f"swarm/{RUN}"
    with (
        _acl_router(tmp_path, "world", "agent-0-2", "guest", "router-probe") as (ep, access),
        _sessions(ep, access, "world", "agent-0-2", "guest", "router-probe") as sessions,
    ):
        world, agent, guest, probe = sessions
        mine = Observer(agent, f"{k}/state/1")
        others = Observer(agent, f"{k}/state/4")
        world.wait_matching(f"{k}/state/1")
        world.publish(f"{k}/state/4", b"robot 4's")
        world.publish(f"{k}/state/1", b"marker")
        assert mine.until(b"marker") == [(f"{k}/state/1", b"marker")]
        assert others.got.empty()

        alive: queue.Queue[tuple[str, bool]] = queue.Queue()
        probe.watch_alive(f"{k}/ctl/alive/**", lambda key, up: alive.put((key, up)))
        agent.declare_alive(f"{k}/ctl/alive/agent/4")
        agent.declare_alive(f"{k}/ctl/alive/world/0")
        agent.declare_alive(f"{k}/ctl/alive/agent/1")
        assert alive.get(timeout=WAIT_S) == (f"{k}/ctl/alive/agent/1", True)

        seen = Observer(probe, f"{k}/**")
        for key in ("tx/0", "ctl/inject"):
            # (the guest is not even told of subscribers: its session drops these itself)
            guest.publish(f"{k}/{key}", b"stranger")
        world.wait_matching(f"{k}/clock")
        world.publish(f"{k}/clock", b"marker")
        assert seen.until(b"marker") == [(f"{k}/clock", b"marker")]
        assert alive.empty()


def _self_signed(tmp_path: Path, name: str = "localhost") -> tuple[Path, Path, Path]:
    """A CA and a certificate for ``name`` and 127.0.0.1 signed by it (PEM files)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    now = datetime.datetime.now(datetime.UTC)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, f"{name} test CA")])
    ca = (
        x509.CertificateBuilder()
        .subject_name(ca_name)
        .issuer_name(ca_name)
        .public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=1))
        .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
        .sign(ca_key, hashes.SHA256())
    )
    key = ec.generate_private_key(ec.SECP256R1())
    cert = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
        .issuer_name(ca_name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=1))
        .add_extension(
            x509.SubjectAlternativeName(
                [x509.DNSName(name), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]
            ),
            critical=False,
        )
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .sign(ca_key, hashes.SHA256())
    )
    d = tmp_path / f"tls-{name}"
    d.mkdir()
    (d / "ca.pem").write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    (d / "cert.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    (d / "key.pem").write_bytes(
        key.private_bytes(
            serialization.Encoding.PEM,
            serialization.PrivateFormat.PKCS8,
            serialization.NoEncryption(),
        )
    )
    os.chmod(d / "key.pem", 0o600)
    return d / "ca.pem", d / "cert.pem", d / "key.pem"


def _bad_tls_files(tmp_path: Path) -> dict[str, Path]:
    ca, cert, key = _self_signed(tmp_path)
    d = tmp_path / "bad"
    d.mkdir()
    (d / "binary").write_bytes(bytes(range(256)))
    write_key_file(d / "swarm.key", "ab" * 32 + "\n")
    (d / "encrypted.pem").write_text(
        "-----BEGIN ENCRYPTED PRIVATE KEY-----\nMIIB\n-----END ENCRYPTED PRIVATE KEY-----\n"
    )
    (d / "adir").mkdir()
    return {"ca": ca, "cert": cert, "key": key, **{p.name: p for p in d.iterdir()}}


@pytest.mark.parametrize(
    "ca, cert, key, words",
    [
        ("binary", "", "", "TLS ca {}: not a PEM file with a certificate"),
        ("swarm.key", "", "", "TLS ca {}: not a PEM file with a certificate"),
        ("key", "", "", "TLS ca {}: not a PEM file with a certificate"),
        ("adir", "", "", "TLS ca {}: not a file"),
        ("", "key", "key", "TLS cert {}: not a PEM file with a certificate"),
        ("", "cert", "cert", "TLS key {}: not a PEM file with a private key"),
        ("", "cert", "encrypted.pem", "TLS key {}: an encrypted key"),
        ("", "cert", "binary", "TLS key {}: not a PEM file"),
    ],
)
def test_tls_files_that_are_not_pem_are_refused_by_name(
    tmp_path: Path, ca: str, cert: str, key: str, words: str
) -> None:
    # Only their existence was checked: zenoh then failed with "could not listen on
    # tls/127.0.0.1" (a router) or "could not connect" after the timeout (a client).
    files = _bad_tls_files(tmp_path)
    named = {n: str(files[v]) if v else "" for n, v in (("ca", ca), ("cert", cert), ("key", key))}
    bad = next(n for n in ("ca", "cert", "key") if named[n] and words.startswith(f"TLS {n}"))
    with pytest.raises(AccessError) as err:
        TlsFiles(**named)
    assert str(err.value).startswith(words.format(named[bad])), err.value
    TlsFiles(ca=str(files["ca"]), cert=str(files["cert"]), key=str(files["key"]))  # good ones


def test_a_tls_key_open_to_others_is_used_with_a_warning(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """As a swarm key, credentials or users file open to others are (it said nothing)."""
    ca, cert, key = _self_signed(tmp_path)
    TlsFiles(ca=str(ca), cert=str(cert), key=str(key))
    assert "open to others" not in caplog.text  # mode 0600, and certificates are public
    os.chmod(key, 0o644)
    TlsFiles(ca=str(ca), cert=str(cert), key=str(key))
    assert f"TLS key {key} is open to others (mode 0644)" in caplog.text, caplog.text


@pytest.mark.integration
def test_swarm_router_and_roles_refuse_bad_tls_files_in_one_line(tmp_path: Path) -> None:
    from tests.integration_util import run_cli

    files = _bad_tls_files(tmp_path)
    cert, swarm_key = str(files["cert"]), str(files["swarm.key"])
    listen = "tls/127.0.0.1:1"  # never opened: the files are checked first
    for argv, words in [
        (["router", "--listen", listen, "--tls-cert", cert, "--tls-key", cert], "TLS key"),
        (["router", "--listen", listen, "--tls-cert", swarm_key, "--tls-key", cert], "TLS cert"),
        (
            ["agent", "--connect", listen, "--swarm-key", swarm_key, "--tls-ca", cert + "x"],
            "TLS ca",
        ),
        (["agent", "--connect", listen, "--swarm-key", swarm_key, "--tls-ca", swarm_key], "TLS ca"),
    ]:
        res = run_cli(argv, timeout=60)
        assert res.returncode == 2, (argv, res.stderr)
        line = f"swarm {argv[0]}: "
        assert res.stderr.startswith(line) and words in res.stderr, (argv, res.stderr)
        assert res.stderr.count("\n") == 1, res.stderr


@pytest.mark.integration
def test_tls_router_accepts_a_client_that_trusts_its_ca_only(tmp_path: Path) -> None:
    from protocol.transport import EmbeddedRouter, SyncTransport, TransportError

    ca, cert, key = _self_signed(tmp_path)
    other_ca, _, _ = _self_signed(tmp_path, "elsewhere")
    tls = TlsFiles(cert=str(cert), key=str(key))
    with EmbeddedRouter(scheme="tls", access=RouterAccess(tls=tls)) as router:
        port = router.endpoint.rpartition(":")[2]
        assert router.endpoint.startswith("tls/")
        trusting = ClientAccess(tls=TlsFiles(ca=str(ca)))
        with (
            SyncTransport.open([f"tls/localhost:{port}"], access=trusting) as a,
            SyncTransport.open([f"tls/127.0.0.1:{port}"], access=trusting) as b,
        ):
            seen = Observer(b, "swarm/tls/**")
            a.wait_matching("swarm/tls/x")
            a.publish("swarm/tls/x", b"marker")
            assert seen.until(b"marker") == [("swarm/tls/x", b"marker")]
        untrusting = ClientAccess(tls=TlsFiles(ca=str(other_ca)))
        for endpoint, access, hint in (
            (f"tcp/127.0.0.1:{port}", None, ""),  # plain TCP on the TLS port
            (f"tls/localhost:{port}", untrusting, f"the CA in {other_ca}"),  # not its signer
            (f"tls/localhost:{port}", None, "the system's CAs (no --tls-ca)"),  # nor these
        ):
            with pytest.raises(TransportError, match="could not connect") as info:
                SyncTransport.open([endpoint], timeout_s=1.0, access=access)
            assert (f"over TLS trusting {hint}" in str(info.value)) == bool(hint), info.value


def _until_delivered(tr, key: str, seen: Observer, timeout_s: float = WAIT_S) -> None:
    """Publish b"warm" on ``key`` every 0.1 s until ``seen`` gets one: a new link between
    routers passes declarations (matching) a moment before it passes data."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        tr.publish(key, b"warm")
        try:
            while seen.got.get(timeout=0.1)[1] != b"warm":
                pass
            return
        except queue.Empty:
            continue
    raise AssertionError(f"nothing published on {key} got through within {timeout_s} s")


@pytest.mark.integration
def test_two_routers_over_tls_each_enforcing_for_its_own_clients(tmp_path: Path) -> None:
    """Router A (TLS, the world's) and router B (the agents') linked over TLS: A knows
    B by its user router-b, B knows A by its certificate's name (--peer-cn). Each
    enforces the ACL for its own clients: agent-1's cmd/0 stops at B, its cmd/1 reaches
    the world on A; the world's state/1 reaches agent-1 on B."""
    from protocol.transport import EmbeddedRouter, SyncTransport

    ca, cert, key = _self_signed(tmp_path)
    a_creds = {n: Credentials.generate(n) for n in ("world", "router-b")}
    b_creds = {n: Credentials.generate(n) for n in ("agent-1",)}
    a_users = write_users_file(tmp_path / "a-users", a_creds.values())
    b_users = write_users_file(tmp_path / "b-users", b_creds.values())
    a_tls = TlsFiles(cert=str(cert), key=str(key))
    a_access = RouterAccess(str(a_users), acl_config(a_creds, RUN), a_tls)
    b_acl = acl_config(b_creds, RUN, peer_common_names=["localhost"])
    b_access = RouterAccess(str(b_users), b_acl, TlsFiles(ca=str(ca)), a_creds["router-b"])
    k = f"swarm/{RUN}"
    with EmbeddedRouter(scheme="tls", access=a_access) as a:
        a_ep = f"tls/localhost:{a.endpoint.rpartition(':')[2]}"
        with (
            EmbeddedRouter(connect=[a_ep], access=b_access) as b,
            SyncTransport.open(
                [a_ep], access=ClientAccess(a_creds["world"], TlsFiles(ca=str(ca)))
            ) as world,
            SyncTransport.open([b.endpoint], access=ClientAccess(b_creds["agent-1"])) as agent,
        ):
            cmds = Observer(world, f"{k}/cmd/*")
            state = Observer(agent, f"{k}/state/1")
            _until_delivered(agent, f"{k}/cmd/1", cmds)
            agent.wait_matching(f"{k}/cmd/0")
            agent.publish(f"{k}/cmd/0", b"not mine")
            agent.publish(f"{k}/cmd/1", b"marker")
            assert [p for _, p in cmds.until(b"marker") if p != b"warm"] == [b"marker"]
            _until_delivered(world, f"{k}/state/1", state)
            world.publish(f"{k}/state/1", b"marker")
            assert state.until(b"marker")[-1] == (f"{k}/state/1", b"marker")


@pytest.mark.integration
def test_swarm_router_cli_with_tls_auth_and_acl(tmp_path: Path) -> None:
    """`swarm users` and `swarm router --listen tls/… --auth --acl --tls-cert --tls-key`:
    the world's credentials and the CA open a session; no credentials do not."""
    from protocol.transport import SyncTransport, TransportError, free_loopback_port

    ca, cert, key = _self_signed(tmp_path)
    made = subprocess.run(
        [sys.executable, "-m", "deploy.cli", "users", str(tmp_path / "u"), "--agents", "0-2"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert made.returncode == 0, made.stderr
    port = free_loopback_port()
    cmd = [sys.executable, "-m", "deploy.cli", "router", "--listen", f"tls/127.0.0.1:{port}"]
    cmd += ["--auth", str(tmp_path / "u" / "users"), "--acl", "--run-id", RUN]
    cmd += ["--tls-cert", str(cert), "--tls-key", str(key)]
    proc = subprocess.Popen(
        cmd,
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
        start_new_session=True,
    )
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert "router listening on tls/127.0.0.1" in line and "ACL on" in line, line
        ep = [f"tls/localhost:{port}"]
        tls = TlsFiles(ca=str(ca))
        world = ClientAccess.from_files(str(tmp_path / "u" / "world.cred"), str(ca))
        with SyncTransport.open(ep, access=world):
            pass
        with pytest.raises(TransportError, match="credentials and none were given"):
            SyncTransport.open(ep, timeout_s=1.0, access=ClientAccess(tls=tls))
    finally:
        proc.terminate()
        proc.communicate(timeout=30)
    assert proc.returncode == 0


def _cli(*args: str, out=subprocess.DEVNULL) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "deploy.cli", *args],
        cwd=REPO,
        stdout=out,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )


@pytest.mark.integration
def test_multi_host_recipe_over_tls(tmp_path: Path) -> None:
    """docs/deploy.md's recipe on loopback: swarm keygen, swarm users, one router over TLS
    with --auth --acl --run-id, the world and two agent processes each with its own
    credentials, robot keys and the CA: the run completes, nothing is dropped."""
    from protocol.transport import free_loopback_port

    ca, cert, key = _self_signed(tmp_path)
    d = tmp_path
    for args in (
        ["keygen", str(d / "swarm.key")],
        ["keygen", "--from", str(d / "swarm.key"), "--ids", "0-2", str(d / "a.keys")],
        ["keygen", "--from", str(d / "swarm.key"), "--ids", "3-5", str(d / "b.keys")],
        ["users", str(d / "access"), "--agents", "0-2", "--agents", "3-5"],
    ):
        assert _cli(*args).wait(timeout=60) == 0, args
    port = free_loopback_port()
    router = _cli(
        "router",
        "--listen",
        f"tls/127.0.0.1:{port}",
        "--tls-cert",
        str(cert),
        "--tls-key",
        str(key),
        "--auth",
        str(d / "access" / "users"),
        "--acl",
        "--run-id",
        "demo",
        out=subprocess.PIPE,
    )
    procs = [router]
    try:
        assert router.stdout is not None
        while "ACL on" not in (line := router.stdout.readline()):
            assert line, "the router exited"
        common = ["--connect", f"tls/localhost:{port}", "--tls-ca", str(ca), "--robots", "6"]
        common += ["--duration", "5", "--seed", "1", "--run-id", "demo"]
        world = _cli(
            "world",
            *common,
            "--credentials",
            str(d / "access" / "world.cred"),
            "--swarm-key",
            str(d / "swarm.key"),
            "--out",
            str(d / "run"),
        )
        procs.append(world)
        for ids, keys in (("0-2", "a.keys"), ("3-5", "b.keys")):
            procs.append(
                _cli(
                    "agent",
                    *common,
                    "--ids",
                    ids,
                    "--swarm-key",
                    str(d / keys),
                    "--credentials",
                    str(d / "access" / f"agent-{ids}.cred"),
                )
            )
        assert [p.wait(timeout=180) for p in procs[1:]] == [0, 0, 0]
    finally:
        for p in procs:
            if p.poll() is None:
                p.terminate()
            p.communicate(timeout=30)
    metrics = swarm_metrics(d / "run")
    assert metrics["complete"] is True and metrics["deadline_misses"] == 0
    assert metrics["bad_messages_by_reason"] == {}


def test_role_spec_carries_credentials_and_ca_to_its_command_line() -> None:
    from deploy.cli import build_parser
    from deploy.roles import RoleSpec

    spec = RoleSpec.agents("r", "/c.json", ["tls/h:7447"], [0, 1])
    spec = RoleSpec.from_dict({**spec.to_dict(), "credentials_path": "/a.cred", "tls_ca": "/ca"})
    args = build_parser().parse_args(spec.cli_args())
    assert (args.credentials, args.tls_ca) == ("/a.cred", "/ca")


@pytest.mark.integration
def test_swarm_run_secure_end_to_end(tmp_path: Path) -> None:
    """`swarm run --secure`: 6 robots under the sim clock complete with no deadline
    missed; while it runs, a client without credentials cannot connect, and the run's
    operator user (which may publish only ctl/inject) puts garbage on robots' and the
    world's keys that reaches nobody, while its garbage on ctl/inject reaches the world
    (counted bad_mac): nothing else is counted. `swarm inject` works with the operator's
    credentials and not with an agent's."""
    from protocol.transport import SyncTransport, TransportError

    # Long enough for the garbage and two `swarm inject` processes (each starts an
    # interpreter) on a loaded host: at 60 s the run had once ended before the first.
    scenario = six_robots(tmp_path / "secure.toml", seed=5, duration=200)
    out = tmp_path / "run"
    run_id = run_id_for(str(tmp_path))
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "deploy.cli",
            "run",
            "--scenario",
            str(scenario),
            "--out",
            str(out),
            "--no-figures",
            "--run-id",
            run_id,
            "--secure",
        ],
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    lines: list[str] = []
    try:
        assert proc.stderr is not None
        endpoint = None
        for line in proc.stderr:
            lines.append(line)
            m = re.search(r"embedded router on (tcp/\S+)", line)
            endpoint = m.group(1) if m else endpoint
            if line.startswith("progress:"):
                break
        assert endpoint is not None, "".join(lines)
        with pytest.raises(TransportError, match="credentials and none were given"):
            SyncTransport.open([endpoint], timeout_s=1.0)
        operator = ClientAccess.from_files(str(out / "keys" / "operator.cred"))
        k = f"swarm/{run_id}"
        with SyncTransport.open([endpoint], access=operator) as op:
            for key in ("cmd/0", "tx/1", "state/2", "rx/3", "ctl/shutdown/4", "ctl/done"):
                op.wait_matching(f"{k}/{key}")  # sent to the router, which drops them
                op.publish(f"{k}/{key}", b"garbage")
            op.wait_matching(f"{k}/ctl/inject")
            op.publish(f"{k}/ctl/inject", b"garbage")
        # `swarm inject` with the run directory's operator credentials is applied; an
        # agent's (whose put on ctl/inject the router denies) are refused at once, in one
        # line (it waited out the timeout for an acknowledgement).
        from tests.integration_util import run_cli

        inject = ["inject", "--run-id", run_id, "--run-dir", str(out), "--timeout", "3"]
        res = run_cli([*inject, "loss", "0.05"], timeout=60)
        assert res.returncode == 0 and "applied at tick" in res.stdout, res
        agent_cred = str(out / "keys" / "agent-0.cred")
        res = run_cli([*inject, "--credentials", agent_cred, "loss", "0.05"], timeout=60)
        assert res.returncode == 2, res
        assert res.stderr.startswith("swarm inject: --credentials: user 'agent-0'"), res.stderr
        assert res.stderr.count("\n") == 1 and "is not the operator's" in res.stderr, res.stderr
        drained = threading.Thread(target=lambda: lines.extend(proc.stderr), daemon=True)
        drained.start()
        assert proc.wait(timeout=240) == 0, "".join(lines)
        drained.join(timeout=30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, 9)
            proc.wait(timeout=30)
        proc.stderr.close()
    metrics = swarm_metrics(out)
    assert metrics["complete"] is True
    assert metrics["deadline_misses"] == 0
    assert metrics["bad_messages_by_reason"] == {"bad_mac": 1}, metrics["bad_messages_by_reason"]
    assert stat.S_IMODE((out / "users").stat().st_mode) == 0o600


def swarm_metrics(out: Path) -> dict:
    import json

    return json.loads((out / "metrics.json").read_text())
