"""Message authentication (protocol/auth.py): every drop reason, keys, key files."""

from __future__ import annotations

import hmac
import logging
import os
import re
import stat
from collections.abc import Callable
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.auth import (
    HEADER_BYTES,
    AuthError,
    Keyring,
    SecureTransport,
    derive_key,
    expected_sender,
    load_keyring,
    mac_principal,
    new_swarm_key,
    read_swarm_key,
    write_key_file,
)

RUN = "authrun"
KEY = bytes(range(32))


class Wire:
    """A transport that keeps what is published and hands it to subscribers."""

    def __init__(self) -> None:
        self.sent: list[tuple[str, bytes]] = []
        self.handlers: list = []

    def publish(self, key: str, payload: bytes) -> None:
        self.sent.append((key, payload))

    def subscribe(self, key_expr: str, handler) -> str:
        self.handlers.append(handler)
        return key_expr

    def deliver(self, key: str, payload: bytes) -> None:
        for h in self.handlers:
            h(key, payload)


def _into(drops: list[str]) -> Callable[[str, str], None]:
    """A drop callback that keeps the reasons."""
    return lambda reason, _key_expr: drops.append(reason)


def _never(reason: str, key_expr: str) -> None:
    pytest.fail(f"dropped on {key_expr}: {reason}")


def _pair(receiver: Keyring, sender: Keyring) -> tuple[SecureTransport, SecureTransport, list]:
    drops: list[str] = []
    rx = SecureTransport(Wire(), receiver, _into(drops))
    tx = SecureTransport(Wire(), sender, _into(drops))
    return rx, tx, drops


def k(rest: str) -> str:
    return f"swarm/{RUN}/{rest}"


@pytest.mark.parametrize("size", [0, 1, 2046, 2047, 2048, 4094, 4095, 10_000])
def test_the_tag_is_hmac_sha256_over_the_documented_bytes(size: int) -> None:
    # SPEC §10: HMAC-SHA256 under the key's principal, truncated to 16 bytes, over
    # run id ‖ 0 ‖ key expression ‖ 0 ‖ header ‖ payload, whatever the payload's size
    # (the sealer feeds it in chunks, around which these sizes fall).
    world = Keyring(RUN, KEY)
    payload = bytes(i % 251 for i in range(size))
    key = k("rx/7")
    envelope = SecureTransport(Wire(), world, lambda _r, _k: None).seal(key, payload)
    header, tag = envelope[: HEADER_BYTES - 16], envelope[HEADER_BYTES - 16 : HEADER_BYTES]
    signed = RUN.encode() + b"\0" + key.encode() + b"\0" + header + payload
    assert tag == hmac.digest(derive_key(KEY, "robot/7"), signed, "sha256")[:16]
    assert envelope[HEADER_BYTES:] == payload
    robot = Keyring.for_robots(RUN, KEY, [7])
    assert SecureTransport(Wire(), robot, _never).open(key, envelope) == payload


def test_who_may_send_what() -> None:
    assert expected_sender(RUN, k("tx/3")) == "robot/3"
    assert expected_sender(RUN, k("cmd/12")) == "robot/12"
    for rest in ("rx/3", "state/3", "ctl/restart/3", "ctl/shutdown/3", "clock", "ctl/done"):
        assert expected_sender(RUN, k(rest)) == "world", rest
    assert expected_sender(RUN, k("ctl/agent_exit")) == "launcher"
    assert expected_sender(RUN, k("ctl/inject")) == "operator"
    assert expected_sender(RUN, k("ctl/anything")) is None
    assert expected_sender(RUN, "swarm/otherrun/tx/3") is None
    # The world MACs what it delivers to robot j with j's key; its broadcasts with its own.
    assert mac_principal(RUN, k("state/7")) == "robot/7"
    assert mac_principal(RUN, k("ctl/done")) == "world"


def test_world_and_robot_round_trip_and_no_robot_speaks_for_another() -> None:
    world = Keyring(RUN, KEY)
    agent = Keyring.for_robots(RUN, KEY, [3])
    assert agent.swarm_key is None and set(agent.robot_keys or {}) == {3}
    w_rx, a_tx, drops = _pair(world, agent)
    payload = b"\x81\xa1v\x02"
    assert w_rx.open(k("tx/3"), a_tx.seal(k("tx/3"), payload)) == payload
    with pytest.raises(AuthError):
        a_tx.seal(k("tx/4"), payload)  # it holds no key for robot 4
    a_rx, w_tx, drops2 = _pair(agent, world)
    assert a_rx.open(k("state/3"), w_tx.seal(k("state/3"), payload)) == payload
    # The agent cannot read (verify) what the world sends robot 4.
    assert a_rx.open(k("state/4"), w_tx.seal(k("state/4"), payload)) is None
    assert drops2 == ["bad_mac"] and drops == []


def test_a_drop_is_counted_with_the_key_it_came_on() -> None:
    seen: list[tuple[str, str]] = []
    rx = SecureTransport(Wire(), Keyring(RUN, KEY), lambda *drop: seen.append(drop))
    assert rx.open(k("cmd/3"), b"\x81\xa1v\x02") is None
    assert seen == [("bad_mac", k("cmd/3"))]


def test_every_drop_reason() -> None:
    world = Keyring(RUN, KEY)
    agent3 = Keyring.for_robots(RUN, KEY, [3])
    w_rx, a_tx, drops = _pair(world, agent3)
    env = a_tx.seal(k("cmd/3"), b"hello")
    # tampered: one byte of the payload changed
    bad = env[:-1] + bytes([env[-1] ^ 1])
    assert w_rx.open(k("cmd/3"), bad) is None
    assert drops[-1] == "bad_mac"
    # tampered tag
    bad_tag = env[: HEADER_BYTES - 1] + bytes([env[HEADER_BYTES - 1] ^ 1]) + env[HEADER_BYTES:]
    assert w_rx.open(k("cmd/3"), bad_tag) is None
    assert drops[-1] == "bad_mac"
    # unsealed
    assert w_rx.open(k("cmd/3"), b"\x81\xa1v\x02") is None
    assert drops[-1] == "bad_mac"
    # moved to another key (the key expression is under the MAC)
    assert w_rx.open(k("tx/3"), env) is None
    assert drops[-1] == "bad_mac"
    # replayed
    assert w_rx.open(k("cmd/3"), env) == b"hello"
    assert w_rx.open(k("cmd/3"), env) is None
    assert drops[-1] == "replayed"
    # an older one, after a newer one
    e1, e2 = a_tx.seal(k("cmd/3"), b"1"), a_tx.seal(k("cmd/3"), b"2")
    assert w_rx.open(k("cmd/3"), e2) == b"2"
    assert w_rx.open(k("cmd/3"), e1) is None
    assert drops[-1] == "replayed"
    # wrong sender: robot 3's own, valid envelope published on robot 4's key
    agent34 = Keyring.for_robots(RUN, KEY, [3, 4])
    forger = SecureTransport(Wire(), agent34, _into(drops))
    env4 = forger.seal(k("tx/4"), b"x")
    as_world = bytearray(env4)
    as_world[3] = 1  # the header claims the world sent it
    assert w_rx.open(k("tx/4"), bytes(as_world)) is None
    assert drops[-1] == "wrong_sender"
    assert w_rx.open(k("tx/4"), env4) == b"x"  # the genuine one passes
    # a key nobody may publish on
    assert w_rx.open(k("ctl/whatever"), env) is None
    assert drops[-1] == "wrong_sender"
    # a different swarm key
    stranger = SecureTransport(Wire(), Keyring(RUN, new_swarm_key()), _into(drops))
    assert w_rx.open(k("cmd/3"), stranger.seal(k("cmd/3"), b"x")) is None
    assert drops[-1] == "bad_mac"


def test_a_restarted_sender_starts_a_new_epoch_and_is_accepted() -> None:
    world = Keyring(RUN, KEY)
    agent = Keyring.for_robots(RUN, KEY, [3])
    drops: list[str] = []
    w_rx = SecureTransport(Wire(), world, _into(drops))
    first = SecureTransport(Wire(), agent, _into(drops), epoch=1000)
    for _ in range(5):
        assert w_rx.open(k("tx/3"), first.seal(k("tx/3"), b"a")) == b"a"
    again = SecureTransport(Wire(), agent, _into(drops), epoch=2000)  # sequence from 1
    assert w_rx.open(k("tx/3"), again.seal(k("tx/3"), b"b")) == b"b"
    assert drops == []


def test_two_operators_at_once_are_each_accepted_and_never_replayed() -> None:
    # Two `swarm inject` processes: the one started first (the older epoch) published
    # after the other and the world dropped its injection as replayed.
    drops: list[str] = []
    w_rx = SecureTransport(Wire(), Keyring(RUN, KEY), _into(drops))
    first = SecureTransport(Wire(), Keyring(RUN, KEY), _into(drops), epoch=1000)
    second = SecureTransport(Wire(), Keyring(RUN, KEY), _into(drops), epoch=2000)
    key = k("ctl/inject")
    b1, a1, a2 = second.seal(key, b"b1"), first.seal(key, b"a1"), first.seal(key, b"a2")
    assert [w_rx.open(key, e) for e in (b1, a1, a2)] == [b"b1", b"a1", b"a2"]
    assert [w_rx.open(key, e) for e in (b1, a1, a2)] == [None] * 3
    assert drops == ["replayed"] * 3
    # Only the last MAX_EPOCHS operators are remembered: any older one is refused.
    from protocol.auth import MAX_EPOCHS

    later = [
        SecureTransport(Wire(), Keyring(RUN, KEY), _into(drops), epoch=3000 + n)
        for n in range(MAX_EPOCHS)
    ]
    assert all(w_rx.open(key, op.seal(key, b"x")) == b"x" for op in later)
    drops.clear()
    late = SecureTransport(Wire(), Keyring(RUN, KEY), _into(drops), epoch=1500)
    assert w_rx.open(key, first.seal(key, b"a3")) is None  # forgotten: refused
    assert w_rx.open(key, late.seal(key, b"l1")) is None  # older than one forgotten
    assert w_rx.open(key, later[0].seal(key, b"y")) == b"y"  # still remembered
    assert drops == ["replayed"] * 2


def test_a_revived_old_agent_is_refused_after_its_restart() -> None:
    # Robots keep one (epoch, seq): a stopped agent that wakes after its restart (the
    # SIGCONT case of the launcher's hung agents) cannot speak next to the new one.
    drops: list[str] = []
    w_rx = SecureTransport(Wire(), Keyring(RUN, KEY), _into(drops))
    agent = Keyring.for_robots(RUN, KEY, [3])
    old = SecureTransport(Wire(), agent, _into(drops), epoch=1000)
    new = SecureTransport(Wire(), agent, _into(drops), epoch=2000)
    assert w_rx.open(k("cmd/3"), old.seal(k("cmd/3"), b"o")) == b"o"
    assert w_rx.open(k("cmd/3"), new.seal(k("cmd/3"), b"n")) == b"n"
    assert w_rx.open(k("cmd/3"), old.seal(k("cmd/3"), b"o2")) is None
    assert drops == ["replayed"]


def test_threads_sealing_for_one_robot_never_share_a_sequence_number() -> None:
    # The next seq was read, incremented and stored: with an agent's direct handler on
    # zenoh's thread and its loop both sealing, two envelopes could carry one seq, and
    # the world dropped the second as replayed. Here both threads are held right after
    # reading the sender's entry, the worst interleaving, every time.
    import struct
    import threading

    tx = SecureTransport(Wire(), Keyring.for_robots(RUN, KEY, [3]), print)
    both_read = threading.Barrier(2, timeout=10)

    class Racing(dict):
        def get(self, *args):
            value = super().get(*args)
            both_read.wait()
            return value

    sealed: list[bytes] = []
    for _ in range(3):  # the first seal of the sender, and two later ones
        tx._seq = Racing(tx._seq)
        threads = [
            threading.Thread(target=lambda key=key: sealed.append(tx.seal(key, b"x")))
            for key in (k("tx/3"), k("cmd/3"))
        ]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=10)
    assert sorted(struct.unpack_from(">Q", env, 16)[0] for env in sealed) == [1, 2, 3, 4, 5, 6]


def test_subscribe_opens_and_publish_seals() -> None:
    wire = Wire()
    drops: list[str] = []
    world = SecureTransport(wire, Keyring(RUN, KEY), _into(drops))
    got: list[tuple[str, bytes]] = []
    world.subscribe(k("tx/*"), lambda key, p: got.append((key, p)))
    agent = SecureTransport(Wire(), Keyring.for_robots(RUN, KEY, [2]), _into(drops))
    agent.publish(k("tx/2"), b"beacon")
    (key, env) = agent._tr.sent[0]
    wire.deliver(key, env)
    wire.deliver(key, env)  # a replay
    wire.deliver(key, b"garbage")
    assert got == [(k("tx/2"), b"beacon")]
    assert drops == ["replayed", "bad_mac"]


def test_a_counted_drop_is_logged_with_its_key(caplog: pytest.LogCaptureFixture) -> None:
    # An agent host given robot keys of another swarm key logged only "dropped an
    # unauthenticated message: bad_mac", with nothing to say where or what it may mean.
    import logging as logging_

    from protocol.auth import counting
    from protocol.messages import BadMessageCounter

    bad = BadMessageCounter()
    log = logging_.getLogger("test.auth.drops")
    agent = SecureTransport(Wire(), Keyring.for_robots(RUN, KEY, [2]), counting(bad, log))
    world_elsewhere = SecureTransport(Wire(), Keyring(RUN, new_swarm_key()), print)
    with caplog.at_level(logging_.WARNING, logger="test.auth.drops"):
        assert agent.open(k("state/2"), world_elsewhere.seal(k("state/2"), b"s")) is None
        assert agent.open(k("ctl/nothing"), b"LS1" + bytes(HEADER_BYTES)) is None
    assert bad.as_dict() == {"bad_mac": 1, "wrong_sender": 1}
    first, second = (r.getMessage() for r in caplog.records)
    assert first.startswith(f"dropped an unauthenticated message on {k('state/2')}: bad_mac (")
    assert "another swarm key" in first
    assert f"on {k('ctl/nothing')}: wrong_sender" in second


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=200))
def test_arbitrary_bytes_never_pass_and_never_raise(data: bytes) -> None:
    drops: list[str] = []
    rx = SecureTransport(Wire(), Keyring(RUN, KEY), _into(drops))
    assert rx.open(k("tx/1"), data) is None
    assert len(drops) == 1 and drops[0] in {"bad_mac", "wrong_sender"}


@pytest.mark.parametrize(
    "rest",
    [
        *(
            f"{kind}/{rid}"
            for kind in ("tx", "cmd", "ctl/report", "state", "rx")
            for rid in ("4294967296", "9999999999")
        ),
        "ctl/restart/4294967296",
        "ctl/shutdown/5000",
        "tx/5000",
        "tx/99999999999",
        "tx/01",
        "tx/-1",
    ],
)
def test_a_robot_no_swarm_has_is_nobodys_key_and_never_raises(rest: str) -> None:
    # tx/9999999999 matched the per-robot keys, and packing its id into the header's
    # u32 raised struct.error in the world's subscriber (a traceback per message,
    # nothing counted). Ids from MAX_ROBOTS on are no robot's: nobody may publish there.
    assert expected_sender(RUN, k(rest)) is None and mac_principal(RUN, k(rest)) is None
    drops: list[str] = []
    rx = SecureTransport(Wire(), Keyring(RUN, KEY), _into(drops))
    assert rx.open(k(rest), b"LS1" + bytes(HEADER_BYTES)) is None
    with pytest.raises(AuthError):
        rx.seal(k(rest), b"x")
    assert drops == ["wrong_sender"]


def test_made_up_keys_do_not_fill_the_route_table() -> None:
    # Every key expression the world heard of was remembered (up to MAX_ROUTES): a
    # flood of made-up keys grew it and, once full, left the run's own keys uncached.
    drops: list[str] = []
    rx = SecureTransport(Wire(), Keyring(RUN, KEY), _into(drops))
    for n in range(2000):
        rx.open(k(f"tx/x{n}"), b"junk")
        rx.open(k(f"ctl/{n}"), b"junk")
    assert len(drops) == 4000 and len(rx._routes) == 0
    agent = SecureTransport(Wire(), Keyring.for_robots(RUN, KEY, [7]), _into(drops))
    assert rx.open(k("tx/7"), agent.seal(k("tx/7"), b"b")) == b"b"
    assert list(rx._routes) == [k("tx/7")]


def test_key_files(tmp_path: Path) -> None:
    path = write_key_file(tmp_path / "swarm.key", KEY.hex() + "\n")
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert read_swarm_key(path) == KEY
    assert load_keyring(path, RUN).swarm_key == KEY
    robots = Keyring.for_robots(RUN, KEY, [0, 5])
    rpath = write_key_file(tmp_path / "agents.keys", robots.robot_key_file_text())
    loaded = load_keyring(rpath, RUN)
    assert loaded.swarm_key is None
    assert loaded.robot_keys == {0: derive_key(KEY, "robot/0"), 5: derive_key(KEY, "robot/5")}
    (tmp_path / "bad.key").write_text("not a key")
    with pytest.raises(AuthError, match=r"bad\.key"):
        load_keyring(tmp_path / "bad.key", RUN)
    with pytest.raises(AuthError, match="64 hex"):
        read_swarm_key(tmp_path / "bad.key")
    with pytest.raises(AuthError, match="cannot read"):
        read_swarm_key(tmp_path / "missing.key")


def test_a_key_file_is_never_written_through_a_link_or_an_open_file(tmp_path: Path) -> None:
    # The file was opened with O_TRUNC where it stood: a symlink planted at the path
    # had its target written, a hard link kept the key in the other name, and an
    # existing file's mode held until the chmod after the write.
    target, planted = tmp_path / "elsewhere", tmp_path / "planted"
    target.write_text("theirs\n")
    planted.write_text("old\n")
    planted.chmod(0o666)
    (tmp_path / "link.key").symlink_to(target)
    os.link(planted, tmp_path / "hard.key")
    for name in ("link.key", "hard.key", "new.key"):
        path = write_key_file(tmp_path / name, KEY.hex() + "\n")
        assert not path.is_symlink() and read_swarm_key(path) == KEY
        assert stat.S_IMODE(path.stat().st_mode) == 0o600 and path.stat().st_nlink == 1
    assert target.read_text() == "theirs\n" and planted.read_text() == "old\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "elsewhere",
        "hard.key",
        "link.key",
        "new.key",
        "planted",
    ]  # no temporary file left


@pytest.mark.parametrize(
    "text, words",
    [
        ("robot/3 " + "ab" * 32 + "\nrobot/3 " + "cd" * 32 + "\n", "robot 3 is listed twice"),
        ("robot/5000 " + "ab" * 32 + "\n", "ids are below 5000"),
        ("robot/99999999999 " + "ab" * 32 + "\n", "ids are below 5000"),
        ("ab" * 31 + "a\n", "swarm key (64 hex digits) or `robot/<id>"),
        ("ab" * 33 + "\n", "swarm key (64 hex digits) or `robot/<id>"),
        ("robot/1 " + "ab" * 31 + "\n", ":1: expected"),
    ],
)
def test_bad_key_files_are_clear_errors(tmp_path: Path, text: str, words: str) -> None:
    # A robot listed twice kept the last of its keys; robot 5000's key was loaded for
    # nothing (no swarm has that robot).
    path = write_key_file(tmp_path / "a.keys", text)
    with pytest.raises(AuthError, match=re.escape(words)) as err:
        load_keyring(path, RUN)
    assert str(path) in str(err.value)


def test_a_binary_key_file_is_an_auth_error(tmp_path: Path) -> None:
    # It raised UnicodeDecodeError, which every caller had to turn into its own message.
    path = tmp_path / "binary.key"
    path.write_bytes(b"\x80\xff\x00\x81" * 16)
    for read in (read_swarm_key, lambda p: load_keyring(p, RUN)):
        with pytest.raises(AuthError, match="not text") as err:
            read(path)
        assert str(path) in str(err.value)


def test_upper_case_robot_keys_are_read(tmp_path: Path) -> None:
    # as a swarm key's hex digits are (only lower case was)
    robots = Keyring.for_robots(RUN, KEY, [2])
    text = robots.robot_key_file_text().upper().replace("ROBOT/", "robot/")
    assert load_keyring(write_key_file(tmp_path / "a.keys", text), RUN) == robots


def test_a_key_file_open_to_others_is_used_with_a_warning(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    # Nothing said that a swarm key was world-readable (SPEC §10: mode 0600).
    swarm_key = write_key_file(tmp_path / "swarm.key", KEY.hex() + "\n")
    robots = write_key_file(
        tmp_path / "a.keys", Keyring.for_robots(RUN, KEY, [1]).robot_key_file_text()
    )
    with caplog.at_level(logging.WARNING, logger="swarm.auth"):
        assert read_swarm_key(swarm_key) == KEY
        load_keyring(robots, RUN)
        assert caplog.records == []
        for path in (swarm_key, robots):
            path.chmod(0o644)
        assert read_swarm_key(swarm_key) == KEY  # still used
        assert load_keyring(robots, RUN).robot_keys is not None
    messages = [r.getMessage() for r in caplog.records]
    assert len(messages) == 2, messages
    for path, message in zip((swarm_key, robots), messages, strict=True):
        assert str(path) in message and "0644" in message and "chmod 600" in message


def test_keygen_warns_of_a_swarm_key_open_to_others(tmp_path: Path) -> None:
    from tests.integration_util import run_cli

    key = write_key_file(tmp_path / "swarm.key", KEY.hex() + "\n")
    key.chmod(0o640)
    res = run_cli(["keygen", "--from", str(key), "--ids", "0-2", str(tmp_path / "a.keys")])
    assert res.returncode == 0, res.stderr
    assert "mode 0640" in res.stderr and "chmod 600" in res.stderr, res.stderr
    assert stat.S_IMODE((tmp_path / "a.keys").stat().st_mode) == 0o600


@pytest.mark.parametrize("key_bytes", [16, 32, 64, 65, 100])
@pytest.mark.parametrize("size", [0, 1, 2047, 2048, 5000])
def test_the_kept_mac_is_hmac_sha256_for_any_key_and_size(key_bytes: int, size: int) -> None:
    # The sealer's MAC is RFC 2104 computed from two kept SHA-256 states (keys longer
    # than a block are hashed first), fed in pieces: the same bytes as hmac's.
    from protocol.auth import _Mac

    key, prefix = bytes(range(key_bytes)), b"run\0swarm/run/state/3\0"
    header, payload = b"h" * 24, bytes(i % 251 for i in range(size))
    expected = hmac.digest(key, prefix + header + payload, "sha256")[:16]
    mac = _Mac(key, prefix)
    assert mac.tag(header, payload) == expected
    assert mac.tag(header, payload) == expected  # the kept states are not consumed
