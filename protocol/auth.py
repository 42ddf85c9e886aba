"""Message authentication for every payload under ``swarm/<run>/`` (SPEC §10).

One random **swarm key** per run; every principal's key is derived from it with
HMAC-SHA256 (``derive_key``): ``robot/<i>`` for robot i, ``world``, ``launcher`` (the
supervisor of `swarm run`) and ``operator`` (`swarm inject`). The world and the
launcher hold the swarm key; an agent process holds only the keys of its own robots.

Every payload travels in an **envelope**: a 40-byte header (magic, the sender's
principal, its epoch and sequence number, a 128-bit tag) followed by the message.
The tag is HMAC-SHA256, truncated to 16 bytes, over ``run id ‖ 0 ‖ key expression ‖
0 ‖ header ‖ payload`` under the key of the key expression:

- per-robot keys (``tx/<i>``, ``cmd/<i>``, ``ctl/report/<i>``, ``rx/<i>``,
  ``state/<i>``, ``ctl/restart/<i>``, ``ctl/shutdown/<i>``) are MAC'd with robot i's key, whoever
  the sender: robot i for what it sends, the world for what it delivers to i. So no
  robot ever needs another robot's key, and none can speak for another;
- everything else with its sender's own key (the world's broadcasts, the launcher's
  ``ctl/agent_exit``, the operator's ``ctl/inject``).

A receiver drops and counts, by reason: ``wrong_sender`` (the envelope names a sender
that may not publish on that key), ``bad_mac`` (no or malformed envelope, wrong tag,
or a key this process does not hold), ``replayed`` ((epoch, seq) not newer than the
last accepted from that sender). A sender's epoch is its start time in ns, so a
restarted agent starts a new, larger epoch and is accepted.

Pure: no zenoh, no asyncio. :class:`SecureTransport` wraps any transport with
``publish``/``subscribe`` (protocol.transport.Transport) and seals / opens on the way.
What it protects against and what it does not: docs/security.md.
"""

from __future__ import annotations

import contextlib
import hashlib
import hmac
import itertools
import logging
import os
import re
import secrets
import struct
import tempfile
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

from protocol.files import read_text_file
from protocol.keys import MAX_ROBOTS

__all__ = [
    "AuthError",
    "Keyring",
    "SecureTransport",
    "counting",
    "derive_key",
    "expected_sender",
    "load_keyring",
    "mac_principal",
    "new_swarm_key",
    "read_swarm_key",
    "write_key_file",
]

MAGIC: Final = b"LS1"
TAG_BYTES: Final = 16
_HEADER = struct.Struct(">3sBIQQ")  # magic, principal kind, principal id, epoch, seq
_START = struct.Struct(">3sBI")  # the sender's part of the header
_COUNTERS = struct.Struct(">QQ")  # epoch, seq
#: what a route remembers: (sender, its header start, the MAC keyed and fed the MAC
#: prefix, None if this process holds no key for it)
_Route = tuple[str | None, bytes | None, "_Mac | None"]
HEADER_BYTES: Final = _HEADER.size + TAG_BYTES
SWARM_KEY_BYTES: Final = 32
MAX_ROUTES: Final = 65_536  # key expressions whose sender and key are remembered
MAX_EPOCHS: Final = 64  # operator processes (`swarm inject`) whose sequence is remembered
# hashlib releases the GIL while hashing 2048 bytes or more at once (HASHLIB_GIL_MINSIZE),
# and so does every one-shot hmac.digest(). Each release hands the GIL to a waiting
# zenoh thread, and getting it back costs a context switch: at 1000 robots the world's
# one-shot MACs took ~21 µs each in the swarm (py-spy) against 2-3 µs alone
# (benchmarks/bench_callbacks.py measures both ways). MACs are fed in
# chunks under the threshold and never release it (docs/performance.md, "GIL hand-offs").
_MAC_CHUNK: Final = 2047
_SHA256_BLOCK: Final = 64
_KINDS: Final = ("robot", "world", "launcher", "operator")
_PER_ROBOT = re.compile(
    r"(tx|cmd|rx|state|ctl/restart|ctl/shutdown|ctl/ready|ctl/report)/(0|[1-9][0-9]{0,3})"
)
_WORLD_KEYS: Final = frozenset(
    {"clock", "ctl/shutdown", "ctl/progress", "ctl/done", "ctl/inject/ack", "ctl/agent_lost"}
)
_FROM_ROBOT: Final = frozenset({"tx", "cmd", "ctl/ready", "ctl/report"})

log = logging.getLogger("swarm.auth")


class AuthError(ValueError):
    """A key file or key that cannot be used (the message says which and why)."""


# --------------------------------------------------------------------------- keys


def new_swarm_key() -> bytes:
    """A fresh random swarm key (32 bytes from the OS's CSPRNG)."""
    return secrets.token_bytes(SWARM_KEY_BYTES)


def derive_key(swarm_key: bytes, principal: str) -> bytes:
    """The key of ``principal`` ("robot/3", "world", ...) derived from the swarm key."""
    return hmac.new(swarm_key, b"lmst-swarm/v1/" + principal.encode(), hashlib.sha256).digest()


def write_key_file(path: Path, text: str) -> Path:
    """Write ``text`` to ``path`` with mode 0600 (created so, never world-readable).

    Written to a new file beside it (mode 0600 from the start) that then replaces
    ``path``: never through what ``path`` already is, so a symlink or a hard link
    planted there, or a file of another owner or mode, does not receive the key."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    return path


def _read_key_text(path: Path, what: str) -> str:
    """The text of the key file ``path``; AuthError if it cannot be read or is not text."""
    try:
        return read_text_file(path)
    except OSError as exc:
        raise AuthError(f"{what} {path}: cannot read it ({exc.strerror})") from None
    except UnicodeDecodeError:
        raise AuthError(f"{what} {path}: not a key file (not text)") from None


def _warn_if_open(path: Path, what: str) -> None:
    """A key file that others than its owner may read or write is used, with a warning:
    it should be mode 0600, as `swarm keygen` and `swarm run` write them."""
    try:
        mode = os.stat(path).st_mode & 0o777
    except OSError:  # read a moment ago; nothing to say about a file that is gone
        return
    if mode & 0o077:
        log.warning(
            "%s %s is open to others (mode %04o): whoever reads it can speak for its "
            "owner; chmod 600 %s",
            what,
            path,
            mode,
            path,
        )


def read_swarm_key(path: Path) -> bytes:
    """The swarm key in ``path`` (64 hex digits); AuthError if it is not one."""
    text = _read_key_text(path, "swarm key").strip()
    if not re.fullmatch(r"[0-9a-fA-F]{64}", text):
        raise AuthError(f"swarm key {path}: expected 64 hex digits (see `swarm keygen`)")
    _warn_if_open(path, "swarm key")
    return bytes.fromhex(text)


@dataclass(frozen=True)
class Keyring:
    """The keys one process holds: the swarm key (world, launcher, operator), or only
    some robots' keys (an agent process)."""

    run_id: str
    swarm_key: bytes | None = None
    robot_keys: Mapping[int, bytes] | None = None

    @classmethod
    def for_robots(cls, run_id: str, swarm_key: bytes, ids: Iterable[int]) -> Keyring:
        """The keyring of an agent process: its robots' keys, not the swarm key."""
        return cls(run_id, None, {i: derive_key(swarm_key, f"robot/{i}") for i in ids})

    def key(self, principal: str) -> bytes | None:
        """The key of ``principal``, or None if this process does not hold it."""
        if self.swarm_key is not None:
            return derive_key(self.swarm_key, principal)
        kind, _, rid = principal.partition("/")
        if kind == "robot" and self.robot_keys is not None and rid.isdigit():
            return self.robot_keys.get(int(rid))
        return None

    def robot_key_file_text(self) -> str:
        """The text of a robot-keys file for this keyring (``load_keyring`` reads it)."""
        if self.robot_keys is None:
            raise AuthError("this keyring holds no robot keys")
        rows = [f"robot/{i} {k.hex()}" for i, k in sorted(self.robot_keys.items())]
        return "\n".join(rows) + "\n"


def load_keyring(path: Path, run_id: str) -> Keyring:
    """A swarm-key file (64 hex digits) or a robot-keys file (``robot/<i> <hex>`` lines,
    each robot once, ids below MAX_ROBOTS); AuthError naming the file and line if not."""
    text = _read_key_text(path, "key file")
    if re.fullmatch(r"\s*[0-9a-fA-F]{64}\s*", text):
        _warn_if_open(path, "key file")
        return Keyring(run_id, bytes.fromhex(text.strip()))
    keys: dict[int, bytes] = {}
    for n, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        m = re.fullmatch(r"robot/(0|[1-9][0-9]*) ([0-9a-fA-F]{64})", line.strip())
        if m is None:
            raise AuthError(
                f"key file {path}:{n}: expected a swarm key (64 hex digits) or "
                "`robot/<id> <64 hex digits>` lines (see `swarm keygen`)"
            )
        rid = int(m.group(1))
        if rid >= MAX_ROBOTS:
            raise AuthError(f"key file {path}:{n}: robot {rid}: ids are below {MAX_ROBOTS}")
        if rid in keys:
            raise AuthError(f"key file {path}:{n}: robot {rid} is listed twice")
        keys[rid] = bytes.fromhex(m.group(2))
    if not keys:
        raise AuthError(f"key file {path}: no keys in it")
    _warn_if_open(path, "key file")
    return Keyring(run_id, None, keys)


# --------------------------------------------------------------------- who says what


def _suffix(run_id: str, key_expr: str) -> str | None:
    prefix = f"swarm/{run_id}/"
    return key_expr[len(prefix) :] if key_expr.startswith(prefix) else None


def expected_sender(run_id: str, key_expr: str) -> str | None:
    """The only principal that may publish on ``key_expr`` (None: nobody may)."""
    rest = _suffix(run_id, key_expr)
    if rest is None:
        return None
    m = _PER_ROBOT.fullmatch(rest)
    if m is not None:
        if int(m.group(2)) >= MAX_ROBOTS:  # no swarm has that robot (nor a key for it)
            return None
        return f"robot/{m.group(2)}" if m.group(1) in _FROM_ROBOT else "world"
    if rest in _WORLD_KEYS:
        return "world"
    if rest == "ctl/agent_exit":
        return "launcher"
    if rest == "ctl/inject":
        return "operator"
    return None


def mac_principal(run_id: str, key_expr: str) -> str | None:
    """Whose key MACs a payload on ``key_expr``: the robot of a per-robot key, else the
    sender's own (None for a key nobody may publish on)."""
    rest = _suffix(run_id, key_expr)
    if rest is None:
        return None
    m = _PER_ROBOT.fullmatch(rest)
    if m is not None:
        return f"robot/{m.group(2)}" if int(m.group(2)) < MAX_ROBOTS else None
    return expected_sender(run_id, key_expr)


def _principal_code(principal: str) -> tuple[int, int]:
    kind, _, rid = principal.partition("/")
    return _KINDS.index(kind), int(rid) if rid else 0


# ------------------------------------------------------------------------ the wrapper


#: what a drop's reason may mean, in its log line
_DROP_HINTS: Final = {
    "bad_mac": "changed, moved, forged, or sealed with another swarm key",
    "wrong_sender": "not its key's sender, or a key nobody may publish on",
    "replayed": "not newer than the last from its sender",
}


def counting(counter: Any, logger: Any) -> Callable[[str, str], None]:
    """A drop callback for :class:`SecureTransport`: count the reason in ``counter`` (a
    protocol.messages.BadMessageCounter) and log it with the key it came on,
    rate-limited as decode drops are."""

    def drop(reason: str, key_expr: str) -> None:
        total = counter.add(reason)
        emit, suppressed = counter.should_log(reason)
        if emit:
            logger.warning(
                "dropped an unauthenticated message%s: %s (%s; %d with this reason%s)",
                f" on {key_expr}" if key_expr else "",
                reason,
                _DROP_HINTS.get(reason, "?"),
                total,
                f", {suppressed} not logged" if suppressed else "",
            )

    return drop


class _Mac:
    """HMAC-SHA256 (RFC 2104) under one key of ``prefix`` ‖ what :meth:`tag` is given.

    Keyed once: the inner SHA-256 state after the key's inner pad and the prefix, and
    the outer one after its outer pad; each tag copies both. Two SHA-256 copies cost
    less than one of OpenSSL's HMAC contexts (0.11 against 0.32 µs; a tag of a 150-byte
    message 0.8 against 1.0 µs), with only hashlib's public API. Every update is under
    hashlib's 2048-byte threshold (_MAC_CHUNK), so no call releases the GIL.
    """

    __slots__ = ("_inner", "_outer")

    def __init__(self, key: bytes, prefix: bytes) -> None:
        if len(key) > _SHA256_BLOCK:
            key = hashlib.sha256(key).digest()
        key = key.ljust(_SHA256_BLOCK, b"\0")
        self._inner = hashlib.sha256(key.translate(hmac.trans_36))  # hmac's own pads
        self._outer = hashlib.sha256(key.translate(hmac.trans_5C))
        _feed(self._inner, prefix)

    def tag(self, header: bytes, payload: bytes) -> bytes:
        """The truncated tag over prefix ‖ header ‖ payload."""
        inner = self._inner.copy()
        inner.update(header)
        _feed(inner, payload)
        outer = self._outer.copy()
        outer.update(inner.digest())
        return outer.digest()[:TAG_BYTES]


def _feed(h: Any, data: bytes) -> None:
    """``h.update(data)`` in pieces under _MAC_CHUNK (none releases the GIL)."""
    if len(data) <= _MAC_CHUNK:
        h.update(data)
        return
    view = memoryview(data)
    for start in range(0, len(view), _MAC_CHUNK):
        h.update(view[start : start + _MAC_CHUNK])


class _Epochs:
    """Freshness of a principal that several processes may speak for at once: `swarm
    inject` runs are separate operator processes, and one started first may publish
    last (with one (epoch, seq) for the operator, the world took its injection for a
    replay). Each epoch's sequence numbers must rise; the last MAX_EPOCHS epochs are
    remembered and any epoch up to the newest one forgotten is refused, so a captured
    message is accepted at most once, as with one (epoch, seq)."""

    __slots__ = ("_floor", "_seqs")

    def __init__(self) -> None:
        self._seqs: dict[int, int] = {}
        self._floor = -1  # the newest forgotten epoch: none at or before it is fresh

    def fresh(self, stamp: tuple[int, int]) -> bool:
        """Whether ``stamp`` (epoch, seq) is newer than anything of its epoch (noted)."""
        epoch, seq = stamp
        last = self._seqs.get(epoch)
        if epoch <= self._floor or (last is not None and seq <= last):
            return False
        self._seqs[epoch] = seq
        if len(self._seqs) > MAX_EPOCHS:
            oldest = min(self._seqs)
            del self._seqs[oldest]
            self._floor = max(self._floor, oldest)
        return True


class SecureTransport:
    """Seals what it publishes and opens what it receives (drops counted by reason).

    ``transport``: anything with ``publish(key, payload)`` and ``subscribe(key_expr,
    handler)`` (protocol.transport.Transport); every other attribute passes through.
    ``count(reason, key_expr)`` is called for every dropped message (:func:`counting`
    makes one that counts and logs). The sender of a publication is
    the expected sender of its key (:func:`expected_sender`): publishing on a key whose
    key this process does not hold raises AuthError (a robot cannot speak for another).
    """

    def __init__(
        self,
        transport: Any,
        keyring: Keyring,
        count: Callable[[str, str], object],
        epoch: int | None = None,
    ) -> None:
        self._tr = transport
        self.keyring = keyring
        self.run_id = keyring.run_id
        self._count = count
        self.epoch = time.time_ns() if epoch is None else epoch
        # per sender, its next sequence numbers: a robot's direct handler (zenoh's
        # thread) and the loop may both seal for it
        self._seq: dict[str, Iterator[int]] = {}
        self._last: dict[str, tuple[int, int]] = {}
        self._operators = _Epochs()
        self._keys: dict[str, bytes | None] = {}
        # Per key expression (a run uses a few hundred): its sender, the 8 header bytes
        # its sender's envelopes start with (magic, kind, id; None for a key nobody may
        # publish on) and the MAC under the key held here, already fed the MAC's prefix
        # (None if this process holds no key for it).
        self._routes: dict[str, _Route] = {}

    def __getattr__(self, name: str) -> Any:
        return getattr(self._tr, name)

    def _key(self, principal: str) -> bytes | None:
        if principal not in self._keys:
            self._keys[principal] = self.keyring.key(principal)
        return self._keys[principal]

    def _route(self, key_expr: str) -> _Route:
        route = self._routes.get(key_expr)
        if route is None:
            sender = expected_sender(self.run_id, key_expr)
            signer = mac_principal(self.run_id, key_expr)
            key = self._key(signer) if signer is not None else None
            start = None
            if sender is not None:
                kind, rid = _principal_code(sender)
                start = _START.pack(MAGIC, kind, rid)
            prefix = self.run_id.encode() + b"\0" + key_expr.encode() + b"\0"
            mac = _Mac(key, prefix) if key is not None else None
            route = (sender, start, mac)
            # Only a key somebody may publish on is remembered (at most 7 per robot and
            # a few more): a flood of made-up keys neither grows the table nor fills it.
            if sender is not None and len(self._routes) < MAX_ROUTES:
                self._routes[key_expr] = route
        return route

    # -- sending
    def seal(self, key_expr: str, payload: bytes) -> bytes:
        """The envelope of ``payload`` on ``key_expr`` with the next sequence number."""
        sender, start, mac = self._routes.get(key_expr) or self._route(key_expr)
        if sender is None or mac is None:
            raise AuthError(f"cannot publish on {key_expr!r}: this process holds no key for it")
        counter = self._seq.get(sender)
        if counter is None:  # setdefault: two threads sealing first get the same one
            counter = self._seq.setdefault(sender, itertools.count(1))
        seq = next(counter)  # one step under the GIL: no two threads get the same seq
        header = start + _COUNTERS.pack(self.epoch, seq)
        return header + mac.tag(header, payload) + payload

    def publish(self, key_expr: str, payload: bytes) -> None:
        self._tr.publish(key_expr, self.seal(key_expr, bytes(payload)))

    # -- receiving
    def open(self, key_expr: str, envelope: bytes) -> bytes | None:
        """The payload of a valid, fresh envelope; None (counted) otherwise."""
        sender, start, mac = self._routes.get(key_expr) or self._route(key_expr)
        if len(envelope) < HEADER_BYTES or envelope[:8] != start:
            # No envelope at all (or its magic is wrong) is a bad MAC; a well-formed one
            # from another principal than the key's sender is a wrong sender.
            bad = len(envelope) < HEADER_BYTES or envelope[:3] != MAGIC
            self._count("bad_mac" if bad else "wrong_sender", key_expr)
            return None
        header = envelope[: _HEADER.size]
        payload = envelope[HEADER_BYTES:]
        if mac is None or not hmac.compare_digest(
            envelope[_HEADER.size : HEADER_BYTES], mac.tag(header, payload)
        ):
            self._count("bad_mac", key_expr)
            return None
        stamp = _COUNTERS.unpack_from(envelope, _START.size)  # (epoch, seq)
        if sender == "operator":
            fresh = self._operators.fresh(stamp)
        else:
            last = self._last.get(sender)
            fresh = last is None or stamp > last
            if fresh:
                self._last[sender] = stamp
        if not fresh:
            self._count("replayed", key_expr)
            return None
        return payload

    def subscribe(self, key_expr: str, handler: Callable[[str, bytes], None], **kw: Any) -> Any:
        def opened(key: str, envelope: bytes) -> None:
            payload = self.open(key, envelope)
            if payload is not None:
                handler(key, payload)

        return self._tr.subscribe(key_expr, opened, **kw)
