"""Zenoh sessions for lmst-swarm: configs, an embedded router, and the asyncio bridge.

The only module of the project that imports zenoh. Everything is explicit: endpoints
are named (``tcp/127.0.0.1:7447``), multicast scouting and gossip are off, and a
client that cannot reach its router within the timeout fails with
:class:`TransportError`.

:class:`Transport` wraps one client session for asyncio code. Zenoh delivers samples
on its own threads; the bridge there only appends ``(key, payload)`` to a lock-guarded
deque and, if no wake-up is pending, schedules one ``loop.call_soon_threadsafe``
(one wake-up per burst, not per sample). Handlers then run on the event loop thread,
in arrival order across all subscriptions of the session. Nothing asyncio is touched
from a zenoh thread.

A subscription declared ``direct`` skips that hop: its handler runs on the zenoh
receive thread as the sample arrives, serialised with the session's other direct
handlers by one lock, in the session's arrival order. It is for short synchronous
handlers that touch no asyncio object (the sim-clock agent, whose whole tick is one
handler: measured, the hop to the loop cost ~10 % of a 30-robot run's CPU). Nothing
waits in a queue for a direct handler, so the inbox bounds do not apply; the
payload-size bound does.

Bounded under floods: a sample whose payload is over ``max_payload_bytes`` (64 KiB by
default) is dropped unread, before it is copied out of zenoh (``oversize``). The queue between
the zenoh threads and the loop (:class:`Inbox`) holds at most ``inbox_samples`` samples
and ``inbox_bytes`` bytes: when full, the oldest queued sample of the same key goes
(else the oldest of all), counted as ``queue_full``. A subscription declared
``latest_only`` keeps only the newest undelivered sample of each key (``coalesced``,
counted in :attr:`TransportStats.coalesced`, not a drop). :attr:`Transport.drops`
gives the drops by reason.

Callbacks are declared with ``indirect=False`` (run on the zenoh receive thread, not
on one Python thread per subscriber): zenoh-python's default indirect callbacks give
every subscriber its own thread, which reorders samples of different keys (measured:
9 866 of 10 000 alternating a/b samples out of order), while direct callbacks keep the
per-session FIFO order the world and the agents rely on (see docs/protocol.md). Every
declaration takes its handler from :func:`_on_zenoh_thread`, which also makes the
zenoh thread keep its Python thread state (:func:`_thread_state_keeper`): otherwise
zenoh-python makes and destroys one per sample.

:class:`SyncTransport` is the same without asyncio (launcher, tests): its handlers run
on a zenoh thread and must be short and thread-safe.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import contextvars
import json
import logging
import math
import os
import re
import socket
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import TYPE_CHECKING, Any, Final, Self, TypeVar

import zenoh

if TYPE_CHECKING:
    from protocol.access import ClientAccess, RouterAccess

__all__ = [
    "AGENT_RUNTIME",
    "AGENT_RUNTIME_MAX_AGENTS",
    "DEFAULT_CLOSE_TIMEOUT_S",
    "DEFAULT_CONNECT_TIMEOUT_S",
    "DEFAULT_INBOX_BYTES",
    "DEFAULT_INBOX_SAMPLES",
    "DEFAULT_MAX_PAYLOAD_BYTES",
    "DROP_REASONS",
    "LEAN_RUNTIME",
    "ROUTER_RUNTIME",
    "AliveToken",
    "EmbeddedRouter",
    "Inbox",
    "Subscription",
    "SyncTransport",
    "Transport",
    "TransportClosed",
    "TransportError",
    "TransportStats",
    "agent_runtime_env",
    "client_access",
    "client_config",
    "free_loopback_port",
    "lean_runtime_env",
    "router_config",
]

log = logging.getLogger(__name__)

DEFAULT_CONNECT_TIMEOUT_S: Final = 5.0
DEFAULT_CLOSE_TIMEOUT_S: Final = 5.0

#: Inbound samples over this many payload bytes are dropped unread (``oversize``). The
#: largest legitimate payloads are the world's RxBatch and State: at 3000 robots at the
#: paper's density (0.075 robots/m², 200 m × 200 m) at most 4.1 KB and 2.1 KB; 64 KiB
#: still passes 16 times that density (39 KB and 20 KB measured at 1.2 robots/m²).
DEFAULT_MAX_PAYLOAD_BYTES: Final = 64 * 1024
#: Bound of the queue between zenoh's threads and the event loop, in samples and bytes:
#: about ten ticks of what the world receives at 3000 robots (3000 beacons and 3000
#: commands of ~150 B a tick), while a full inbox costs an agent ~40 MB of memory
#: (measured in tests/test_flood.py; with 32 MiB it was ~90 MB).
DEFAULT_INBOX_SAMPLES: Final = 65_536
DEFAULT_INBOX_BYTES: Final = 8 * 1024 * 1024
#: Reasons of :attr:`Transport.drops`.
DROP_REASONS: Final = ("oversize", "queue_full")

#: zenoh's runtime for the swarm's processes, in ZENOH_RUNTIME syntax: one worker
#: thread that also does the rx, network and accept work ("handover") and one tx
#: thread, instead of zenoh's default pools (rx-0, rx-1, tx-0, app-0, acc-0, net-0,
#: ...). 31 processes with one session each share 2 cores: fewer threads, fewer
#: wake-ups and context switches per message (docs/performance.md).
LEAN_RUNTIME: Final = (
    "(rx: (handover: app), net: (handover: app), acc: (handover: app), "
    "app: (worker_threads: 1), tx: (worker_threads: 1))"
)
#: zenoh's runtime for agent processes: the lean runtime with the tx work handed over
#: to the one app thread too. A sim-clock agent publishes its answer from the receive
#: callback (a direct handler, on that thread); the frame is then written by the same
#: thread once the callback returns, instead of waking a tx thread for it (measured:
#: the lockstep floor 5.3 -> 3.2 ms a tick at 30 agents, benchmarks/bench_messaging.py).
#: Only for processes of a few agents: while that thread runs callbacks nothing is
#: written, so everything the agents of one received batch answer must fit in
#: zenoh's tx queue (under congestion control BLOCK a full queue would wait for the
#: thread that is waiting). A few agents answer a few KB a tick; a router or the world,
#: whose publications fan out, and packed agent processes keep a tx thread.
AGENT_RUNTIME: Final = (
    "(rx: (handover: app), net: (handover: app), acc: (handover: app), "
    "app: (worker_threads: 1), tx: (handover: app))"
)
#: zenoh's runtime for a process that runs a router, in place of :data:`LEAN_RUNTIME`
#: (:class:`EmbeddedRouter` opens with it): the lean runtime with the rx work on a pool
#: of its own, of two threads, instead of handed over to the one app thread. zenoh
#: sets SO_LINGER 10 s on every TCP link, and the rx task that ends a link (its lease
#: expired) makes the blocking close(2) on its own worker thread: when the peer is
#: hung (SIGSTOPped, cut off) with data still unsent to it, that thread waits up to
#: 10 s. On the lean runtime that thread is the process's only one: routing stopped
#: for every peer (measured: 10 robots realtime, one agent stopped, 995 deadline
#: misses and beacon p99 10 s; docs/faults.md, "A hung agent and the router").
ROUTER_RUNTIME: Final = (
    "(rx: (worker_threads: 2), net: (handover: app), acc: (handover: app), "
    "app: (worker_threads: 1), tx: (worker_threads: 1))"
)
#: agents per process up to which :data:`AGENT_RUNTIME` is used (~1 KB each a tick)
AGENT_RUNTIME_MAX_AGENTS: Final = 16
#: how a client retries a lost router (zenoh's connect/retry; ms)
RECONNECT_RETRY: Final = {"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 2}
_ENDPOINT = re.compile(r"(tcp|udp|tls|quic|ws|unixsock-stream)/\S+")


def _thread_state_keeper() -> Callable[[], None]:
    """What every zenoh callback calls first: keeps the calling thread's Python thread
    state alive between callbacks.

    zenoh's threads are not Python threads. For each callback zenoh-python takes the
    GIL with PyGILState_Ensure, which creates a thread state for the thread, and
    releases it with PyGILState_Release, which destroys it again: ~10 µs of CPU per
    sample (measured: a no-op callback cost 12-15 µs of the receiving process's CPU per
    sample, 3-4 µs once its thread state was kept; docs/performance.md, "Thread states
    of zenoh's threads"). One PyGILState_Ensure per thread that is never released keeps
    the state: later callbacks only take and drop the GIL. A thread keeps one thread
    state (a few hundred bytes) for its life; the interpreter frees it at exit, and a
    forked child drops its parent's. ``LMST_SWARM_KEEP_TSTATE=0`` turns it off (A/B).
    """
    if sys.implementation.name != "cpython" or os.environ.get("LMST_SWARM_KEEP_TSTATE") == "0":
        return lambda: None
    import ctypes

    ensure = ctypes.pythonapi.PyGILState_Ensure  # called with the GIL held: a count only
    # A thread-local lives as long as the thread state it is stored in: it is unset
    # exactly when this thread has no kept state (a new thread, or a forked child's).
    local = threading.local()

    def keep() -> None:
        if not hasattr(local, "kept"):
            ensure()
            local.kept = True

    return keep


_keep_thread_state: Final = _thread_state_keeper()


def _on_zenoh_thread(fn: Callable[[Any], None]) -> zenoh.handlers.Callback:
    """The handler of every zenoh declaration here: ``fn`` runs on zenoh's receive
    thread (``indirect=False``: in the session's arrival order, see the module's
    docstring), on a thread that keeps its Python thread state."""

    def call(arg: Any) -> None:
        _keep_thread_state()
        fn(arg)

    return zenoh.handlers.Callback(call, indirect=False)


DataHandler = Callable[[str, bytes], None]
AliveHandler = Callable[[str, bool], None]
T = TypeVar("T")


class TransportError(RuntimeError):
    """A zenoh session could not be opened, used or closed as asked."""


class TransportClosed(TransportError):
    """The transport was used after :meth:`Transport.close`."""


# --------------------------------------------------------------------------- config


def _check_endpoints(endpoints: Sequence[str], name: str) -> list[str]:
    if isinstance(endpoints, str) or not isinstance(endpoints, Sequence):
        raise ValueError(f"{name} must be a list of endpoints, got {endpoints!r}")
    checked = list(endpoints)
    for endpoint in checked:
        if not isinstance(endpoint, str) or _ENDPOINT.fullmatch(endpoint) is None:
            raise ValueError(f"{name}: bad endpoint {endpoint!r} (expected e.g. tcp/HOST:PORT)")
        if (why := _bad_address(endpoint)) is not None:
            raise ValueError(f"{name}: bad endpoint {endpoint!r}: {why}")
    return checked


#: HOST:PORT of an IP endpoint (a [bracketed] IPv6 host or any other), then #/? options
_IP_LOCATOR = re.compile(r"(?:tcp|udp|tls|quic|ws)/(\[[^\]]*\]|[^:/#?\[\]]+):([^#?]*)(?:[#?].*)?")
_IPV4_LIKE = re.compile(r"[0-9]+(\.[0-9]+){3}")


def _bad_address(endpoint: str) -> str | None:
    """Why an IP endpoint's address cannot be one (a port out of 0-65535, an IPv4 octet
    above 255), else None: zenoh itself only fails to connect, after its timeout."""
    m = _IP_LOCATOR.fullmatch(endpoint)
    if m is None:
        return None if endpoint.startswith("unixsock-stream/") else "expected HOST:PORT"
    host, port = m.groups()
    if not port.isdigit() or int(port) > 65535:
        return f"port {port!r} is not in 0-65535"
    if _IPV4_LIKE.fullmatch(host) and any(int(part) > 255 for part in host.split(".")):
        return f"{host} is not an IPv4 address"
    return None


def _config(document: dict[str, Any]) -> zenoh.Config:
    try:
        return zenoh.Config.from_json5(json.dumps(document))
    except zenoh.ZError as exc:
        raise ValueError(f"invalid zenoh config: {exc}") from exc


def _no_discovery() -> dict[str, Any]:
    # delay 0: without it, opening waits 500 ms for scouting that is disabled anyway.
    return {"multicast": {"enabled": False}, "gossip": {"enabled": False}, "delay": 0}


def router_config(
    listen: Sequence[str], connect: Sequence[str] = (), access: RouterAccess | None = None
) -> zenoh.Config:
    """Router-mode config listening on ``listen`` (and linked to routers ``connect``).

    ``access`` (protocol.access): user/password authentication, access control and
    TLS files. Fails at open if a listen endpoint cannot be bound.
    """
    listen_eps = _check_endpoints(listen, "listen")
    if not listen_eps:
        raise ValueError("listen: a router needs at least one endpoint")
    document: dict[str, Any] = {
        "mode": "router",
        "listen": {"endpoints": listen_eps, "exit_on_failure": True},
        "connect": {"endpoints": _check_endpoints(connect, "connect")},
        "scouting": _no_discovery(),
    }
    if access is not None:
        document["transport"] = access.transport_section()
        if access.acl is not None:
            document["access_control"] = dict(access.acl)
    return _config(document)


def parse_endpoints(text: str) -> list[str]:
    """The endpoints of a ``--connect EP[,EP...]`` text, checked as a client session
    checks them; ValueError if there is none or one is malformed."""
    endpoints = [ep.strip() for ep in (text or "").split(",") if ep.strip()]
    if not endpoints:
        raise ValueError("needs at least one endpoint, e.g. tcp/127.0.0.1:7447")
    client_config(endpoints)
    return endpoints


def client_config(
    connect: Sequence[str],
    timeout_ms: int = int(DEFAULT_CONNECT_TIMEOUT_S * 1000),
    access: ClientAccess | None = None,
) -> zenoh.Config:
    """Client-mode config connecting only to ``connect``; open fails after ``timeout_ms``.

    ``access`` (protocol.access): the user and password to present, the CA that must
    have signed a ``tls/`` router's certificate.
    """
    endpoints = _check_endpoints(connect, "connect")
    if not endpoints:
        raise ValueError("connect: a client needs at least one router endpoint")
    if type(timeout_ms) is not int or timeout_ms <= 0:
        raise ValueError(f"timeout_ms must be an int > 0, got {timeout_ms!r}")
    return _config(
        {
            "mode": "client",
            "connect": {
                "endpoints": endpoints,
                "timeout_ms": timeout_ms,
                "exit_on_failure": True,
                # A lost router is retried every 0.1 s, backing off to 0.5 s: a session
                # rejoins within half a second of its router coming back (docs/protocol.md).
                "retry": RECONNECT_RETRY,
            },
            "listen": {"endpoints": []},
            "scouting": _no_discovery(),
            **({"transport": access.transport_section()} if access is not None else {}),
        }
    )


_CLIENT_ACCESS: contextvars.ContextVar[ClientAccess | None] = contextvars.ContextVar(
    "lmst_swarm_client_access", default=None
)


@contextlib.contextmanager
def client_access(access: ClientAccess | None) -> Iterator[None]:
    """Client sessions opened in this block, and in asyncio tasks started from it (e.g.
    by ``asyncio.run`` inside it), use ``access`` unless given their own: how a role
    hands its credentials and TLS trust to the runtimes, which open their sessions
    themselves (deploy/roles.py)."""
    token = _CLIENT_ACCESS.set(access)
    try:
        yield
    finally:
        _CLIENT_ACCESS.reset(token)


def lean_runtime_env(environ: Mapping[str, str] = os.environ) -> dict[str, str]:
    """``{"ZENOH_RUNTIME": LEAN_RUNTIME}``, or ``{}`` if ``environ`` sets ZENOH_RUNTIME.

    zenoh reads ZENOH_RUNTIME once per process, when its first session opens (not at
    import): set it before that. A process that has only imported zenoh, such as
    the zygote, still takes it; one that has opened a session keeps its runtime.
    """
    return {} if "ZENOH_RUNTIME" in environ else {"ZENOH_RUNTIME": LEAN_RUNTIME}


def agent_runtime_env(agents: int, environ: Mapping[str, str] = os.environ) -> dict[str, str]:
    """The runtime of a process of ``agents`` agents: ``{"ZENOH_RUNTIME":
    AGENT_RUNTIME}`` for up to :data:`AGENT_RUNTIME_MAX_AGENTS`, else the lean one;
    ``{}`` if ``environ`` sets a runtime of the user's own (anything but
    :data:`LEAN_RUNTIME`, which `swarm run` sets). Set it before the process's first
    session opens (see :func:`lean_runtime_env`)."""
    if environ.get("ZENOH_RUNTIME") not in (None, LEAN_RUNTIME):
        return {}
    few = agents <= AGENT_RUNTIME_MAX_AGENTS
    return {"ZENOH_RUNTIME": AGENT_RUNTIME if few else LEAN_RUNTIME}


def _check_timeout(timeout_s: float, name: str) -> float:
    if not (isinstance(timeout_s, int | float) and math.isfinite(timeout_s) and timeout_s > 0):
        raise ValueError(f"{name} must be a finite number of seconds > 0, got {timeout_s!r}")
    return float(timeout_s)


def free_loopback_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (the OS picked it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
        return port


# --------------------------------------------------------------------------- threads


def _in_daemon_thread(fn: Callable[[], T], name: str) -> concurrent.futures.Future[T]:
    """Run ``fn`` in a fresh daemon thread: a hung zenoh call can never block exit."""
    future: concurrent.futures.Future[T] = concurrent.futures.Future()

    def run() -> None:
        if not future.set_running_or_notify_cancel():
            return
        try:
            future.set_result(fn())
        except BaseException as exc:  # handed to the waiting caller, not swallowed
            future.set_exception(exc)

    threading.Thread(target=run, name=name, daemon=True).start()
    return future


def _close_quietly(session: zenoh.Session) -> None:
    try:
        session.close()
    except zenoh.ZError as exc:
        log.warning("closing an abandoned zenoh session failed: %s", exc)


def _is_matching(publisher: zenoh.Publisher) -> bool:
    # zenoh-python 1.10 returns a MatchingStatus object (always truthy), not the bool its
    # stub declares; accept both.
    status: Any = publisher.matching_status
    return bool(getattr(status, "matching", status))


def _undeclare_quietly(entity: Any) -> None:
    if entity is not None:
        with contextlib.suppress(zenoh.ZError):  # already gone with its session
            entity.undeclare()


def _open_client(
    endpoints: list[str], timeout_s: float, access: ClientAccess | None = None
) -> zenoh.Session:
    config = client_config(endpoints, max(1, round(timeout_s * 1000)), access)
    try:
        return zenoh.open(config)
    except zenoh.ZError as exc:
        # A router that refuses the credentials or the TLS handshake looks the same to
        # zenoh as one that does not answer. Most often none answers (the run is over and
        # its connect.txt stale): say that first, credentials only as the second cause.
        user = access.credentials.user if access and access.credentials else None
        gone = "no router answered there (is the run still going? its connect.txt may be stale)"
        if user:
            why = f"{gone}, or the router refused user {user!r}"
            how = f" as user {user!r}"
        else:
            why = f"{gone}, or the router wants credentials and none were given"
            how = ""
        raise TransportError(
            f"could not connect to {', '.join(endpoints)}{how} within {timeout_s:g} s: {why}"
            + _tls_hint(endpoints, access)
        ) from exc


def _tls_hint(endpoints: list[str], access: ClientAccess | None) -> str:
    """For a tls/ endpoint, the CA the router's certificate was checked against: a
    handshake that fails on it looks to zenoh like a router that does not answer."""
    if not any(e.startswith("tls/") for e in endpoints):
        return ""
    ca = access.tls.ca if access is not None and access.tls is not None else ""
    trusted = f"the CA in {ca}" if ca else "the system's CAs (no --tls-ca)"
    return f" (over TLS trusting {trusted}: is the router's certificate signed by it?)"


def _open_client_bounded(
    endpoints: list[str], timeout_s: float, access: ClientAccess | None = None
) -> zenoh.Session:
    """Blocking open, bounded even if zenoh overruns its own connect timeout."""
    future = _in_daemon_thread(lambda: _open_client(endpoints, timeout_s, access), "zenoh-open")
    try:
        return future.result(timeout=timeout_s + 2.0)
    except concurrent.futures.TimeoutError:
        future.add_done_callback(_close_if_opened)
        raise TransportError(
            f"could not connect to {', '.join(endpoints)} within {timeout_s:g} s (open hung)"
        ) from None


def _close_if_opened(future: concurrent.futures.Future[zenoh.Session]) -> None:
    if not future.cancelled() and future.exception() is None:
        _close_quietly(future.result())


# --------------------------------------------------------------------------- router


def _first_line(error: BaseException | None) -> str:
    """zenoh's reason, on one line and without the source location it appends."""
    text = str(error).strip().splitlines()[0] if error is not None and str(error).strip() else ""
    return text.split(" at /", 1)[0][:200] or "no reason given"


@contextlib.contextmanager
def _router_runtime() -> Iterator[None]:
    """While a router session opens: ``ZENOH_RUNTIME`` is :data:`ROUTER_RUNTIME` if it
    was :data:`LEAN_RUNTIME` (what `swarm run` sets for itself and its children), then
    back as it was. zenoh reads it when the process's first session opens, so this
    decides the runtime only of a process whose first session is the router (the
    launcher's, `swarm router`'s); a runtime of the user's own, or none (zenoh's
    default pools, which have two rx threads), is left alone."""
    before = os.environ.get("ZENOH_RUNTIME")
    if before != LEAN_RUNTIME:
        yield
        return
    os.environ["ZENOH_RUNTIME"] = ROUTER_RUNTIME
    try:
        yield
    finally:
        os.environ["ZENOH_RUNTIME"] = before


class EmbeddedRouter:
    """A zenoh router inside this process, listening on ``<scheme>/<host>:<port>``.

    With ``port=None`` a free port is chosen, and another one tried if binding fails
    (another process took it meanwhile), up to ``attempts`` times. ``scheme`` is
    ``tcp`` or ``tls`` (which needs ``access.tls`` with a certificate and key);
    ``access`` (protocol.access) turns on authentication and access control. Use as a
    context manager or call :meth:`open` / :meth:`close`; close is bounded by
    ``close_timeout_s``. In a process on :data:`LEAN_RUNTIME` whose first session this
    is, zenoh runs on :data:`ROUTER_RUNTIME` (a hung peer must not stop the routing).
    """

    def __init__(
        self,
        port: int | None = None,
        *,
        host: str = "127.0.0.1",
        connect: Sequence[str] = (),
        attempts: int = 8,
        close_timeout_s: float = DEFAULT_CLOSE_TIMEOUT_S,
        scheme: str = "tcp",
        access: RouterAccess | None = None,
    ) -> None:
        if port is not None and (type(port) is not int or not 0 < port < 65536):
            raise ValueError(f"port must be an int in 1..65535 or None, got {port!r}")
        if type(attempts) is not int or attempts < 1:
            raise ValueError(f"attempts must be an int >= 1, got {attempts!r}")
        if scheme not in ("tcp", "tls"):
            raise ValueError(f"scheme must be 'tcp' or 'tls', got {scheme!r}")
        if scheme == "tls" and (access is None or access.tls is None or not access.tls.cert):
            raise ValueError("a tls/ router needs a certificate and key (access.tls)")
        self._scheme = scheme
        self._access = access
        self._port = port
        self._host = host
        self._connect = _check_endpoints(connect, "connect")
        self._attempts = attempts if port is None else 1
        self._close_timeout_s = _check_timeout(close_timeout_s, "close_timeout_s")
        self._session: zenoh.Session | None = None
        self._endpoint: str | None = None

    @property
    def endpoint(self) -> str:
        """``<scheme>/<host>:<port>`` of the open router."""
        if self._endpoint is None:
            raise TransportError("router is not open")
        return self._endpoint

    def open(self) -> Self:
        """Open the router session; raises TransportError if no port could be bound."""
        if self._session is not None:
            return self
        last_error: zenoh.ZError | None = None
        endpoint = f"{self._scheme}/{self._host}"
        for _ in range(self._attempts):
            port = self._port if self._port is not None else free_loopback_port()
            endpoint = f"{self._scheme}/{self._host}:{port}"
            try:
                with _router_runtime():
                    config = router_config([endpoint], self._connect, self._access)
                    self._session = zenoh.open(config)
            except zenoh.ZError as exc:
                last_error = exc
                log.debug("router could not listen on %s: %s", endpoint, exc)
                continue
            self._endpoint = endpoint
            log.info("embedded zenoh router listening on %s", endpoint)
            return self
        where = endpoint if self._port is not None else f"{self._scheme}/{self._host}"
        raise TransportError(
            f"router could not listen on {where} after {self._attempts} attempt(s)"
            f" ({_first_line(last_error)})"
        ) from last_error

    def close(self) -> None:
        """Close the router session within ``close_timeout_s`` (TransportError if not)."""
        session, self._session, self._endpoint = self._session, None, None
        if session is None:
            return
        future = _in_daemon_thread(session.close, "zenoh-router-close")
        try:
            future.result(timeout=self._close_timeout_s)
        except concurrent.futures.TimeoutError:
            raise TransportError(
                f"router close did not complete within {self._close_timeout_s:g} s"
            ) from None

    def __enter__(self) -> Self:
        return self.open()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


# --------------------------------------------------------------------------- handles


@dataclass
class TransportStats:
    """Counters of one transport (for metrics and for measuring the bridge)."""

    published: int = 0
    received: int = 0
    wakeups: int = 0  # event-loop wake-ups (coalesced: <= received)
    handler_errors: int = 0
    dropped_after_close: int = 0
    coalesced: int = 0  # samples of latest_only keys replaced by a newer one before delivery


class _Drops:
    """Drops by reason (:data:`DROP_REASONS`), counted from zenoh's threads."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._counts = dict.fromkeys(DROP_REASONS, 0)

    def add(self, reason: str, n: int = 1) -> None:
        with self._lock:
            self._counts[reason] += n

    def as_dict(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counts)


class Subscription:
    """A data or liveliness subscription; :meth:`undeclare` stops its handler at once.

    ``latest_only``: of the samples of one key not yet delivered, only the newest is kept.
    """

    def __init__(
        self, key_expr: str, handler: Callable[[str, Any], None], latest_only: bool = False
    ) -> None:
        self.key_expr = key_expr
        self.handler = handler
        self.latest_only = latest_only
        self.active = True
        self._zenoh: zenoh.Subscriber[None] | None = None

    def undeclare(self) -> None:
        """Stop delivering (immediately, even samples already queued) and undeclare."""
        self.active = False
        entity, self._zenoh = self._zenoh, None
        _undeclare_quietly(entity)


class AliveToken:
    """A liveliness token; present for watchers until :meth:`undeclare` or close."""

    def __init__(self, key: str, token: zenoh.LivelinessToken) -> None:
        self.key = key
        self._token: zenoh.LivelinessToken | None = token

    def undeclare(self) -> None:
        """Withdraw the token (watchers see ``alive=False``)."""
        token, self._token = self._token, None
        _undeclare_quietly(token)


# ----------------------------------------------------------------------- session core


_BLOCK: Final = zenoh.CongestionControl.BLOCK
_DATA: Final = zenoh.Priority.DATA


class _Session:
    """One zenoh session with cached publishers and every entity it declared."""

    def __init__(
        self, session: zenoh.Session, max_payload_bytes: int = DEFAULT_MAX_PAYLOAD_BYTES
    ) -> None:
        self.session = session
        self.closed = False
        self.stats = TransportStats()
        self.max_payload_bytes = max_payload_bytes
        self.drops = _Drops()
        self._publishers: dict[str, zenoh.Publisher] = {}
        # Keys published once, without a publisher: a key published again gets one.
        self._put_once: set[str] = set()
        self._subscriptions: list[Subscription] = []
        self._tokens: list[AliveToken] = []
        self._declare_lock = threading.Lock()

    def _check_open(self) -> None:
        if self.closed:
            raise TransportClosed("transport is closed")

    def publisher(self, key: str) -> zenoh.Publisher:
        publisher = self._publishers.get(key)
        if publisher is None:
            with self._declare_lock:
                self._check_open()
                publisher = self._publishers.get(key)
                if publisher is None:
                    publisher = self._declare_publisher(key)
                    self._publishers[key] = publisher
        return publisher

    def _declare_publisher(self, key: str) -> zenoh.Publisher:
        try:
            return self.session.declare_publisher(
                key,
                congestion_control=_BLOCK,
                priority=_DATA,
                reliability=zenoh.Reliability.RELIABLE,  # a plain put's default too
            )
        except zenoh.ZError as exc:
            raise TransportError(f"cannot publish on {key!r}: {exc}") from exc

    def publish(self, key: str, payload: bytes) -> None:
        """Put ``payload`` on ``key``: reliable, BLOCK, priority DATA, FIFO per session.

        A key's first publication is a plain put; from its second on it goes through a
        publisher declared for it (:meth:`publisher`). Declaring costs ~25-300 µs, more
        with every publisher the session holds, and most keys published once (a shutdown
        per robot, a report, ``done``) would pay it for nothing: ~0.3 s for the 1000
        shutdowns of a 1000-robot run. Both kinds go down the same lane of the session,
        so the order of publications holds.
        """
        self._check_open()
        if not isinstance(payload, bytes | bytearray | memoryview):
            raise TypeError(f"payload must be bytes, got {type(payload).__name__}")
        data = bytes(payload) if type(payload) is not bytes else payload
        publisher = self._publishers.get(key)
        try:
            if publisher is not None:
                publisher.put(data)
            elif key in self._put_once:
                self.publisher(key).put(data)
            else:
                self._put_once.add(key)
                self.session.put(key, data, congestion_control=_BLOCK, priority=_DATA)
        except zenoh.ZError as exc:
            self._check_open()
            raise TransportError(f"publish on {key!r} failed: {exc}") from exc
        self.stats.published += 1

    def declare_publishers(self, keys: Iterable[str]) -> None:
        """Declare the publishers of keys that will be published again and again (a
        tick's states, a robot's beacons), ahead of their first publication."""
        for key in keys:
            self.publisher(key)

    def subscribe(
        self,
        key_expr: str,
        handler: DataHandler,
        deliver: Callable[[Subscription, str, Any], None],
        latest_only: bool = False,
    ) -> Subscription:
        subscription = Subscription(key_expr, handler, latest_only)
        limit = self.max_payload_bytes
        drops = self.drops

        def on_sample(sample: zenoh.Sample) -> None:
            if subscription.active and sample.kind == zenoh.SampleKind.PUT:
                payload = sample.payload
                if len(payload) > limit:  # the length only: an oversize payload is not copied
                    drops.add("oversize")
                    return
                deliver(subscription, str(sample.key_expr), payload.to_bytes())

        with self._declare_lock:
            self._check_open()
            try:
                subscription._zenoh = self.session.declare_subscriber(
                    key_expr, _on_zenoh_thread(on_sample)
                )
            except zenoh.ZError as exc:
                raise TransportError(f"cannot subscribe to {key_expr!r}: {exc}") from exc
            self._subscriptions.append(subscription)
        return subscription

    def watch_alive(
        self,
        key_expr: str,
        on_change: AliveHandler,
        deliver: Callable[[Subscription, str, Any], None],
    ) -> Subscription:
        subscription = Subscription(key_expr, on_change)

        def on_sample(sample: zenoh.Sample) -> None:
            if subscription.active:
                alive = sample.kind == zenoh.SampleKind.PUT
                deliver(subscription, str(sample.key_expr), alive)

        with self._declare_lock:
            self._check_open()
            try:
                subscription._zenoh = self.session.liveliness().declare_subscriber(
                    key_expr, _on_zenoh_thread(on_sample), history=True
                )
            except zenoh.ZError as exc:
                raise TransportError(f"cannot watch liveliness {key_expr!r}: {exc}") from exc
            self._subscriptions.append(subscription)
        return subscription

    def watch_matching(self, key: str, on_match: Callable[[], None]) -> Any:
        """A matching listener calling ``on_match`` once subscribers match ``key``.

        Returns None (and never calls ``on_match``) if they match already.
        """
        publisher = self.publisher(key)
        if _is_matching(publisher):
            return None

        def on_status(status: zenoh.MatchingStatus) -> None:
            if status.matching:
                on_match()

        listener = publisher.declare_matching_listener(_on_zenoh_thread(on_status))
        if _is_matching(publisher):  # matched between the check and the declaration
            on_match()
        return listener

    def watch_link(
        self, on_change: Callable[[bool], None], deliver: Callable[[Subscription, str, Any], None]
    ) -> Subscription:
        """Report ``on_change(connected)`` whenever the session gains its first router
        link or loses its last one (zenoh transport events; the current state first)."""
        subscription = Subscription("<link>", lambda _key, up: on_change(up))
        lock = threading.Lock()
        links = [0]

        def on_event(event: Any) -> None:
            with lock:
                before = links[0] > 0
                links[0] += 1 if event.kind == zenoh.SampleKind.PUT else -1
                links[0] = max(links[0], 0)
                after = links[0] > 0
            if subscription.active and before != after:
                deliver(subscription, "<link>", after)

        with self._declare_lock:
            self._check_open()
            try:
                listener = self.session.info.declare_transport_events_listener(
                    _on_zenoh_thread(on_event), history=True
                )
            except zenoh.ZError as exc:
                raise TransportError(f"cannot watch the session's links: {exc}") from exc
            subscription._zenoh = listener
            self._subscriptions.append(subscription)
        return subscription

    @property
    def connected(self) -> bool:
        """Whether the session has a router link right now."""
        try:
            return bool(list(self.session.info.routers_zid()))
        except zenoh.ZError:
            return False

    def declare_alive(self, key: str) -> AliveToken:
        with self._declare_lock:
            self._check_open()
            try:
                token = AliveToken(key, self.session.liveliness().declare_token(key))
            except zenoh.ZError as exc:
                raise TransportError(f"cannot declare liveliness {key!r}: {exc}") from exc
            self._tokens.append(token)
        return token

    def alive_now(self, key_expr: str, timeout_s: float) -> list[str]:
        self._check_open()
        try:
            replies = self.session.liveliness().get(key_expr, timeout=timeout_s)
            return sorted(str(r.ok.key_expr) for r in replies if r.ok is not None)
        except zenoh.ZError as exc:
            raise TransportError(f"cannot query liveliness {key_expr!r}: {exc}") from exc

    def mark_closed(self) -> None:
        with self._declare_lock:
            self.closed = True
            for subscription in self._subscriptions:
                subscription.active = False

    def close_blocking(self) -> None:
        """Undeclare everything, then close the session (call after mark_closed)."""
        for subscription in self._subscriptions:
            subscription.undeclare()
        for token in self._tokens:
            token.undeclare()
        for publisher in self._publishers.values():
            _undeclare_quietly(publisher)
        self._subscriptions.clear()
        self._tokens.clear()
        self._publishers.clear()
        self.session.close()


# ---------------------------------------------------------------------------- inbox


def _check_bound(value: int, name: str) -> int:
    if type(value) is not int or value < 1:
        raise ValueError(f"{name} must be an int >= 1, got {value!r}")
    return value


class _Queued:
    """One queued sample; ``alive`` False once dropped or replaced (a tombstone);
    ``at``: ``time.perf_counter()`` when it was queued (it reached this process)."""

    __slots__ = ("alive", "at", "key", "size", "subscription", "value")

    def __init__(self, subscription: Subscription, key: str, value: Any, size: int) -> None:
        self.subscription = subscription
        self.key = key
        self.value = value
        self.size = size
        self.alive = True
        self.at = time.perf_counter()


class Inbox:
    """The bounded FIFO between zenoh's threads and the event loop (not thread-safe:
    :class:`Transport` holds its lock around every call).

    Holds at most ``max_samples`` samples and ``max_bytes`` payload bytes. When a new
    sample does not fit, the oldest queued sample of the same key is dropped (a flood on
    one key pushes out its own samples, not the others'), else the oldest of all;
    each counts one ``queue_full`` in ``drops``. The new sample is always queued. For a
    ``latest_only`` subscription a new sample replaces the undelivered one of the same
    key (counted in ``coalesced``) and goes to the back, so the order across keys stays
    the arrival order.
    """

    def __init__(
        self,
        max_samples: int = DEFAULT_INBOX_SAMPLES,
        max_bytes: int = DEFAULT_INBOX_BYTES,
        drops: _Drops | None = None,
    ) -> None:
        self.max_samples = _check_bound(max_samples, "inbox_samples")
        self.max_bytes = _check_bound(max_bytes, "inbox_bytes")
        self.drops = drops if drops is not None else _Drops()
        self.coalesced = 0
        self.count = 0  # live samples
        self.bytes = 0  # their payload bytes
        self._order: deque[_Queued] = deque()  # arrival order, with tombstones
        self._by_key: dict[str, deque[_Queued]] = {}  # live samples of plain subscriptions
        self._latest: dict[tuple[Subscription, str], _Queued] = {}  # live latest_only ones

    def __len__(self) -> int:
        return self.count

    def put(self, subscription: Subscription, key: str, value: Any, size: int) -> None:
        """Queue a sample of ``size`` payload bytes (0 for liveliness and link events)."""
        entry = _Queued(subscription, key, value, size)
        if subscription.latest_only:
            slot = (subscription, key)
            older = self._latest.get(slot)
            if older is not None:
                self._kill(older)
                self.coalesced += 1
            self._make_room(key, size)
            self._latest[slot] = entry
        else:
            self._make_room(key, size)
            same_key = self._by_key.get(key)
            if same_key is None:
                self._by_key[key] = deque((entry,))
            else:
                same_key.append(entry)
        self._order.append(entry)
        self.count += 1
        self.bytes += size
        if len(self._order) > 2 * self.count + 64:  # drop the tombstones
            self._order = deque(e for e in self._order if e.alive)

    def take(self) -> list[_Queued]:
        """Every live sample, in arrival order; the inbox is empty afterwards."""
        batch = [e for e in self._order if e.alive]
        self._order = deque()
        self._by_key.clear()
        self._latest.clear()
        self.count = self.bytes = 0
        return batch

    def _make_room(self, key: str, size: int) -> None:
        dropped = 0
        while self.count and (self.count >= self.max_samples or self.bytes + size > self.max_bytes):
            same_key = self._by_key.get(key)
            victim = same_key[0] if same_key else self._oldest()
            self._kill(victim)
            dropped += 1
        if dropped:
            self.drops.add("queue_full", dropped)

    def _oldest(self) -> _Queued:
        order = self._order
        while not order[0].alive:
            order.popleft()
        return order[0]

    def _kill(self, entry: _Queued) -> None:
        """Take a live sample out (its tombstone stays in the order until compacted)."""
        entry.alive = False
        entry.value = None
        self.count -= 1
        self.bytes -= entry.size
        if entry.subscription.latest_only:
            slot = (entry.subscription, entry.key)
            if self._latest.get(slot) is entry:
                del self._latest[slot]
            return
        same_key = self._by_key[entry.key]
        # Samples leave their key's queue oldest first: a victim is either the oldest of
        # its key or the oldest of all, and then also the oldest of its key.
        assert same_key[0] is entry
        same_key.popleft()
        if not same_key:
            del self._by_key[entry.key]


# -------------------------------------------------------------------------- asyncio


class Transport:
    """A zenoh client session for asyncio code; handlers run on the event loop.

    Open with ``await Transport.open([endpoint])`` (or ``async with``). Publishing is
    reliable, priority Data, congestion control BLOCK (never dropped; ``publish`` may
    block briefly if the link's queue is full) and keeps the session's FIFO order
    across keys.
    """

    def __init__(
        self,
        session: zenoh.Session,
        loop: asyncio.AbstractEventLoop,
        *,
        max_payload_bytes: int = DEFAULT_MAX_PAYLOAD_BYTES,
        inbox_samples: int = DEFAULT_INBOX_SAMPLES,
        inbox_bytes: int = DEFAULT_INBOX_BYTES,
    ) -> None:
        """Wrap an open session; prefer :meth:`open` (which documents the bounds)."""
        _check_bound(max_payload_bytes, "max_payload_bytes")
        if inbox_bytes < max_payload_bytes:
            raise ValueError(
                f"inbox_bytes ({inbox_bytes}) must hold one payload of max_payload_bytes "
                f"({max_payload_bytes})"
            )
        self._core = _Session(session, max_payload_bytes)
        self._loop = loop
        self._inbox = Inbox(inbox_samples, inbox_bytes, self._core.drops)
        self._inbox_lock = threading.Lock()
        self._wake_pending = False
        self._direct_lock = threading.Lock()
        self._close_future: asyncio.Future[None] | None = None
        #: ``time.perf_counter()`` when the sample being handled reached this process
        #: (zenoh handed it over), set before each handler call: how long it waited
        #: for the loop is the handler's ``perf_counter() - arrival``.
        self.arrival = 0.0

    @classmethod
    async def open(
        cls,
        connect: Sequence[str],
        loop: asyncio.AbstractEventLoop | None = None,
        *,
        timeout_s: float = DEFAULT_CONNECT_TIMEOUT_S,
        max_payload_bytes: int = DEFAULT_MAX_PAYLOAD_BYTES,
        inbox_samples: int = DEFAULT_INBOX_SAMPLES,
        inbox_bytes: int = DEFAULT_INBOX_BYTES,
        access: ClientAccess | None = None,
    ) -> Transport:
        """Connect a client session to the routers ``connect``.

        ``loop`` is where handlers run (default: the running loop). Raises
        TransportError if no router answers within ``timeout_s`` (or it refuses the
        credentials). Inbound samples with a payload over ``max_payload_bytes`` are
        dropped unread; at most ``inbox_samples`` samples and ``inbox_bytes`` bytes wait
        for the loop (see :class:`Inbox`). ``access``: credentials and TLS trust
        (default: those of the enclosing :func:`client_access` block, if any).
        """
        endpoints = _check_endpoints(connect, "connect")
        if not endpoints:
            raise ValueError("connect: a client needs at least one router endpoint")
        timeout_s = _check_timeout(timeout_s, "timeout_s")
        loop = loop if loop is not None else asyncio.get_running_loop()
        access = access if access is not None else _CLIENT_ACCESS.get()
        future = _in_daemon_thread(lambda: _open_client(endpoints, timeout_s, access), "zenoh-open")
        try:
            session = await asyncio.wait_for(asyncio.wrap_future(future), timeout_s + 2.0)
        except TimeoutError:
            future.add_done_callback(_close_if_opened)
            raise TransportError(
                f"could not connect to {', '.join(endpoints)} within {timeout_s:g} s (open hung)"
            ) from None
        try:
            return cls(
                session,
                loop,
                max_payload_bytes=max_payload_bytes,
                inbox_samples=inbox_samples,
                inbox_bytes=inbox_bytes,
            )
        except ValueError:
            await asyncio.wrap_future(_in_daemon_thread(session.close, "zenoh-close"))
            raise

    @property
    def closed(self) -> bool:
        """True once :meth:`close` started."""
        return self._core.closed

    @property
    def stats(self) -> TransportStats:
        """Counters: published, received, wake-ups, handler errors, coalesced."""
        with self._inbox_lock:
            self._core.stats.coalesced = self._inbox.coalesced
        return self._core.stats

    @property
    def drops(self) -> dict[str, int]:
        """Inbound samples dropped so far, by reason (every reason of
        :data:`DROP_REASONS`, zeros included): ``oversize`` (payload over
        ``max_payload_bytes``, never copied out of zenoh) and ``queue_full`` (pushed out
        of the full inbox). A fresh dict: runtimes add these to their bad-message counts."""
        return self._core.drops.as_dict()

    @property
    def zid(self) -> str:
        """Zenoh id of this session."""
        return str(self._core.session.zid())

    def publish(self, key: str, payload: bytes) -> None:
        """Publish ``payload`` on ``key`` (reliable, BLOCK, FIFO per session; a key
        published again gets a publisher of its own, declared once)."""
        self._core.publish(key, payload)

    def declare_publishers(self, keys: Iterable[str]) -> None:
        """Declare now the publishers of keys that will be published every tick."""
        self._core.declare_publishers(keys)

    def subscribe(
        self,
        key_expr: str,
        handler: DataHandler,
        *,
        latest_only: bool = False,
        direct: bool = False,
    ) -> Subscription:
        """Call ``handler(key, payload)`` on the loop for every sample on ``key_expr``.

        ``latest_only``: of the samples of one key that wait for the loop, only the
        newest is delivered (e.g. ``state/<id>`` under the realtime clock, where only the
        newest odometry matters); the others count in ``stats.coalesced``.

        ``direct``: call ``handler`` on the zenoh receive thread instead, holding the
        session's direct-handler lock (see the module's docstring): it must be short,
        synchronous and must not touch asyncio objects (use
        ``loop.call_soon_threadsafe`` for that).
        """
        if direct:
            if latest_only:
                raise ValueError("latest_only: a direct subscription queues nothing")
            return self._core.subscribe(key_expr, handler, self._run_direct)
        return self._core.subscribe(key_expr, handler, self._enqueue, latest_only)

    def declare_alive(self, key: str) -> AliveToken:
        """Declare a liveliness token on ``key`` for as long as this session lives."""
        return self._core.declare_alive(key)

    def watch_alive(self, key_expr: str, on_change: AliveHandler) -> Subscription:
        """Call ``on_change(key, alive)`` on the loop when tokens on ``key_expr`` come or go.

        Tokens present at declaration are reported too (``alive=True``).
        """
        return self._core.watch_alive(key_expr, on_change, self._enqueue)

    def alive_now(self, key_expr: str, timeout_s: float = 2.0) -> list[str]:
        """The keys of the liveliness tokens on ``key_expr`` that the router knows now
        (a blocking query, ``timeout_s`` at most; ~1 ms on loopback)."""
        return self._core.alive_now(key_expr, timeout_s)

    def watch_link(self, on_change: Callable[[bool], None]) -> Subscription:
        """Call ``on_change(connected)`` on the loop when the session loses its last
        router link or regains one (a restarted router; zenoh reconnects by itself)."""
        return self._core.watch_link(on_change, self._enqueue)

    @property
    def connected(self) -> bool:
        """Whether the session has a router link right now."""
        return self._core.connected

    @property
    def pending(self) -> int:
        """Samples received by zenoh and queued for the loop, not yet handled."""
        with self._inbox_lock:
            return self._inbox.count

    async def wait_matching(self, key: str, timeout_s: float = DEFAULT_CONNECT_TIMEOUT_S) -> None:
        """Wait until some subscriber matches ``key`` (TransportError after ``timeout_s``).

        Declares (and caches) the publisher for ``key``.
        """
        timeout_s = _check_timeout(timeout_s, "timeout_s")
        matched = asyncio.Event()

        def on_match() -> None:
            with contextlib.suppress(RuntimeError):  # loop already closed
                self._loop.call_soon_threadsafe(matched.set)

        listener = self._core.watch_matching(key, on_match)
        try:
            if listener is not None:
                await asyncio.wait_for(matched.wait(), timeout_s)
        except TimeoutError:
            raise TransportError(f"no subscriber matched {key!r} within {timeout_s:g} s") from None
        finally:
            _undeclare_quietly(listener)

    # -- bridge: zenoh thread side
    def _run_direct(self, subscription: Subscription, key: str, value: Any) -> None:
        stats = self._core.stats
        with self._direct_lock:
            if not subscription.active or self._core.closed:
                return
            stats.received += 1
            self.arrival = time.perf_counter()
            try:
                subscription.handler(key, value)
            except Exception as exc:
                if isinstance(exc, TransportClosed):  # closing while a tick was handled
                    return
                stats.handler_errors += 1
                context = {
                    "message": f"direct handler for {subscription.key_expr!r} failed on {key!r}",
                    "exception": exc,
                }
                with contextlib.suppress(RuntimeError):  # the loop is closed
                    self._loop.call_soon_threadsafe(self._loop.call_exception_handler, context)

    def _enqueue(self, subscription: Subscription, key: str, value: Any) -> None:
        size = len(value) if type(value) is bytes else 0
        with self._inbox_lock:
            self._inbox.put(subscription, key, value, size)
            if self._wake_pending:
                return
            self._wake_pending = True
        try:
            self._loop.call_soon_threadsafe(self._drain)
        except RuntimeError:  # the loop is closed: nobody is left to deliver to
            self._core.stats.dropped_after_close += 1

    # -- bridge: event loop side
    def _drain(self) -> None:
        with self._inbox_lock:
            batch = self._inbox.take()
            self._wake_pending = False
        stats = self._core.stats
        stats.wakeups += 1
        for entry in batch:
            subscription, key, value = entry.subscription, entry.key, entry.value
            if not subscription.active:
                continue
            stats.received += 1
            self.arrival = entry.at
            try:
                subscription.handler(key, value)
            except Exception as exc:
                # A handler bug must not stop delivery to the others: report it through
                # the loop's exception handler (logged by default) and carry on.
                stats.handler_errors += 1
                self._loop.call_exception_handler(
                    {
                        "message": f"handler for {subscription.key_expr!r} failed on {key!r}",
                        "exception": exc,
                    }
                )

    def _close_after_direct(self) -> None:
        with self._direct_lock:  # a direct handler still running finishes first
            pass
        self._core.close_blocking()

    async def close(self, timeout: float = DEFAULT_CLOSE_TIMEOUT_S) -> None:
        """Undeclare everything and close the session, in a thread, within ``timeout`` s.

        No handler starts after close starts (a direct handler already running
        finishes before the session closes). Raises TransportError on timeout (the
        closing thread is a daemon: it cannot block interpreter exit). Idempotent.
        """
        timeout = _check_timeout(timeout, "timeout")
        if self._close_future is None:
            self._core.mark_closed()
            self._close_future = asyncio.wrap_future(
                _in_daemon_thread(self._close_after_direct, "zenoh-close")
            )
        try:
            await asyncio.wait_for(asyncio.shield(self._close_future), timeout)
        except TimeoutError:
            raise TransportError(f"close did not complete within {timeout:g} s") from None

    async def __aenter__(self) -> Self:
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.close()


# --------------------------------------------------------------------------- sync


class SyncTransport:
    """A zenoh client session without asyncio (launcher, scripts, tests).

    Handlers run directly on a zenoh receive thread, in arrival order: keep them short
    and thread-safe (e.g. put into a ``queue.Queue``) and never call back into this
    transport's close from them. There is no queue here (a slow handler slows zenoh's
    receive thread instead); payloads over ``max_payload_bytes`` are dropped unread.
    """

    def __init__(
        self, session: zenoh.Session, *, max_payload_bytes: int = DEFAULT_MAX_PAYLOAD_BYTES
    ) -> None:
        """Wrap an open session; prefer :meth:`open`."""
        self._core = _Session(session, _check_bound(max_payload_bytes, "max_payload_bytes"))

    @classmethod
    def open(
        cls,
        connect: Sequence[str],
        *,
        timeout_s: float = DEFAULT_CONNECT_TIMEOUT_S,
        max_payload_bytes: int = DEFAULT_MAX_PAYLOAD_BYTES,
        access: ClientAccess | None = None,
    ) -> SyncTransport:
        """Connect to the routers ``connect``; TransportError after ``timeout_s``.

        ``access``: credentials and TLS trust (default: the enclosing
        :func:`client_access` block's)."""
        endpoints = _check_endpoints(connect, "connect")
        if not endpoints:
            raise ValueError("connect: a client needs at least one router endpoint")
        _check_bound(max_payload_bytes, "max_payload_bytes")
        access = access if access is not None else _CLIENT_ACCESS.get()
        session = _open_client_bounded(endpoints, _check_timeout(timeout_s, "timeout_s"), access)
        return cls(session, max_payload_bytes=max_payload_bytes)

    @property
    def drops(self) -> dict[str, int]:
        """Inbound samples dropped so far, by reason (``oversize``; ``queue_full`` stays 0)."""
        return self._core.drops.as_dict()

    @property
    def closed(self) -> bool:
        """True once :meth:`close` started."""
        return self._core.closed

    @property
    def stats(self) -> TransportStats:
        """Counters: published, received, handler errors."""
        return self._core.stats

    def publish(self, key: str, payload: bytes) -> None:
        """Publish ``payload`` on ``key`` (reliable, BLOCK, FIFO per session)."""
        self._core.publish(key, payload)

    def subscribe(self, key_expr: str, handler: DataHandler) -> Subscription:
        """Call ``handler(key, payload)`` on a zenoh thread for every sample."""
        return self._core.subscribe(key_expr, handler, self._deliver)

    def declare_alive(self, key: str) -> AliveToken:
        """Declare a liveliness token on ``key``."""
        return self._core.declare_alive(key)

    def watch_alive(self, key_expr: str, on_change: AliveHandler) -> Subscription:
        """Call ``on_change(key, alive)`` on a zenoh thread; present tokens reported."""
        return self._core.watch_alive(key_expr, on_change, self._deliver)

    def wait_matching(self, key: str, timeout_s: float = DEFAULT_CONNECT_TIMEOUT_S) -> None:
        """Block until some subscriber matches ``key`` (TransportError after ``timeout_s``)."""
        timeout_s = _check_timeout(timeout_s, "timeout_s")
        matched = threading.Event()
        listener = self._core.watch_matching(key, matched.set)
        try:
            if listener is not None and not matched.wait(timeout_s):
                raise TransportError(f"no subscriber matched {key!r} within {timeout_s:g} s")
        finally:
            _undeclare_quietly(listener)

    def _deliver(self, subscription: Subscription, key: str, value: Any) -> None:
        self._core.stats.received += 1
        try:
            subscription.handler(key, value)
        except Exception:
            self._core.stats.handler_errors += 1
            log.exception("handler for %r failed on %r", subscription.key_expr, key)

    def close(self, timeout: float = DEFAULT_CLOSE_TIMEOUT_S) -> None:
        """Undeclare everything and close within ``timeout`` s (TransportError if not)."""
        timeout = _check_timeout(timeout, "timeout")
        if self._core.closed:
            return
        self._core.mark_closed()
        future = _in_daemon_thread(self._core.close_blocking, "zenoh-close")
        try:
            future.result(timeout=timeout)
        except concurrent.futures.TimeoutError:
            raise TransportError(f"close did not complete within {timeout:g} s") from None

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
