"""protocol.transport over a real zenoh router on loopback (explicit endpoints, no scouting).

Waiting is always on asyncio events/futures or queues with timeouts, never fixed
sleeps; every close is wrapped in a timeout so a hang fails instead of stalling.
"""

from __future__ import annotations

import asyncio
import json
import queue
import socket
import sys
import threading
import time
from collections.abc import AsyncIterator, Iterator
from typing import Any

import pytest
import pytest_asyncio

from protocol import keys
from protocol.messages import Beacon, Clock, State, decode, encode
from protocol.transport import (
    EmbeddedRouter,
    Inbox,
    Subscription,
    SyncTransport,
    Transport,
    TransportClosed,
    TransportError,
    client_config,
    free_loopback_port,
    router_config,
)

pytestmark = [pytest.mark.integration, pytest.mark.timeout(60)]

WAIT_S = 5.0  # generous upper bound for any single wait; never a sleep
RUN = "test-run"


@pytest.fixture
def router() -> Iterator[EmbeddedRouter]:
    with EmbeddedRouter() as embedded:
        yield embedded


async def close_all(*transports: Transport) -> None:
    for transport in transports:
        await asyncio.wait_for(transport.close(timeout=WAIT_S), WAIT_S + 1.0)


@pytest_asyncio.fixture
async def pair(router: EmbeddedRouter) -> AsyncIterator[tuple[Transport, Transport]]:
    a = await Transport.open([router.endpoint])
    b = await Transport.open([router.endpoint])
    try:
        yield a, b
    finally:
        await close_all(a, b)


def poll_until(condition: Any, timeout_s: float = WAIT_S) -> bool:
    """Block this thread until ``condition()`` holds (for tests that must hold the loop)."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.0005)
    return True


# ----------------------------------------------------------------------------- config


def test_free_loopback_port_is_bindable() -> None:
    port = free_loopback_port()
    assert 0 < port < 65536
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", port))


@pytest.mark.parametrize(
    "endpoints",
    [
        [],
        ["bogus"],
        ["127.0.0.1:7447"],
        "tcp/127.0.0.1:7447",
        [7447],
        # Addresses that cannot be: zenoh accepted them and failed after its timeout.
        ["tcp/127.0.0.1:99999"],
        ["tcp/256.1.1.1:7447"],
        ["tcp/127.0.0.1"],
        ["tcp/127.0.0.1:x"],
    ],
    ids=repr,
)
def test_client_config_rejects_bad_endpoints(endpoints: Any) -> None:
    with pytest.raises(ValueError, match="connect"):
        client_config(endpoints)


@pytest.mark.parametrize(
    "endpoint", ["tcp/[::1]:7447", "tls/localhost:7447", "tcp/127.0.0.1:7447#iface=lo"]
)
def test_client_config_takes_ipv6_names_and_options(endpoint: str) -> None:
    assert json.loads(client_config([endpoint]).get_json("connect/endpoints")) == [endpoint]


def test_configs_turn_discovery_off_and_set_the_timeout() -> None:
    config = client_config(["tcp/127.0.0.1:7447"], timeout_ms=1234)
    assert config.get_json("mode") == '"client"'
    assert config.get_json("scouting/multicast/enabled") == "false"
    assert config.get_json("scouting/gossip/enabled") == "false"
    assert config.get_json("scouting/delay") == "0"
    assert config.get_json("connect/timeout_ms") == "1234"
    assert config.get_json("connect/endpoints") == '["tcp/127.0.0.1:7447"]'
    router_conf = router_config(["tcp/127.0.0.1:7447"])
    assert router_conf.get_json("mode") == '"router"'
    assert router_conf.get_json("scouting/multicast/enabled") == "false"
    with pytest.raises(ValueError, match="timeout_ms"):
        client_config(["tcp/127.0.0.1:7447"], timeout_ms=0)
    with pytest.raises(ValueError, match="listen"):
        router_config([])


def test_embedded_router_endpoint_and_busy_port() -> None:
    with EmbeddedRouter() as embedded:
        host, port = embedded.endpoint.removeprefix("tcp/").split(":")
        assert host == "127.0.0.1"
        # the port is really taken by the router now
        with socket.socket() as sock, pytest.raises(OSError):
            sock.bind(("127.0.0.1", int(port)))
        with pytest.raises(TransportError, match="could not listen") as refused:
            EmbeddedRouter(int(port)).open()
        # The port asked for and zenoh's reason, on one line.
        assert f"127.0.0.1:{port} after 1 attempt" in str(refused.value)
        assert "in use" in str(refused.value) and "\n" not in str(refused.value)
    with pytest.raises(TransportError, match="not open"):
        _ = embedded.endpoint


# ----------------------------------------------------------------------- pub / sub


@pytest.mark.asyncio
async def test_publish_subscribe_through_router_on_loop_thread(
    pair: tuple[Transport, Transport],
) -> None:
    a, b = pair
    loop_thread = threading.get_ident()
    got: list[tuple[str, bytes, int]] = []
    done = asyncio.Event()
    count = 200

    def on_message(key: str, payload: bytes) -> None:
        got.append((key, payload, threading.get_ident()))
        if len(got) == count:
            done.set()

    b.subscribe(keys.tx_all(RUN), on_message)
    await a.wait_matching(keys.tx(RUN, 0), WAIT_S)
    beacons = [
        Beacon(i % 7, i, 0.1 * i, (float(i), -1.0), (1.0, 2.0), 5.0, 0.1, 2.0, 0.1)
        for i in range(count)
    ]
    for beacon in beacons:
        a.publish(keys.tx(RUN, beacon.id), encode(beacon))
    await asyncio.wait_for(done.wait(), WAIT_S)
    assert [decode(payload, Beacon) for _, payload, _ in got] == beacons
    assert [key for key, _, _ in got] == [keys.tx(RUN, beacon.id) for beacon in beacons]
    assert {ident for _, _, ident in got} == {loop_thread}
    assert a.stats.published == count
    assert b.stats.received == count
    assert 1 <= b.stats.wakeups <= count


@pytest.mark.asyncio
async def test_order_is_preserved_across_two_keys(pair: tuple[Transport, Transport]) -> None:
    """World pattern: state/<id> then clock, many times; the agent sees exactly that order."""
    world, agent = pair
    seen: list[tuple[str, int]] = []
    done = asyncio.Event()
    ticks = 1500

    def on_state(key: str, payload: bytes) -> None:
        seen.append(("state", decode(payload, State).k))
        if len(seen) == 2 * ticks:
            done.set()

    def on_clock(key: str, payload: bytes) -> None:
        seen.append(("clock", decode(payload, Clock).k))
        if len(seen) == 2 * ticks:
            done.set()

    agent.subscribe(keys.state(RUN, 1), on_state)
    agent.subscribe(keys.clock(RUN), on_clock)
    await world.wait_matching(keys.state(RUN, 1), WAIT_S)
    await world.wait_matching(keys.clock(RUN), WAIT_S)
    for k in range(ticks):
        world.publish(keys.state(RUN, 1), encode(State(1, k, 0.1 * k, (0.0, 0.0), (1.0, 1.0))))
        world.publish(keys.clock(RUN), encode(Clock(k, 0.1 * k, 0.1)))
        if k % 100 == 0:
            await asyncio.sleep(0)  # let deliveries interleave with publishing
    await asyncio.wait_for(done.wait(), WAIT_S)
    assert seen == [(kind, k) for k in range(ticks) for kind in ("state", "clock")]


@pytest.mark.asyncio
async def test_keys_published_once_and_again_keep_their_order(
    pair: tuple[Transport, Transport],
) -> None:
    """A key's first publication is a plain put, its second and later ones go through a
    publisher declared then; one-off keys (a shutdown per robot) never declare one. The
    subscriber sees every publication in the order it was made, across all of them."""
    world, agent = pair
    seen: list[tuple[str, bytes]] = []
    total = 3 * 200
    done = asyncio.Event()

    def on_any(key: str, payload: bytes) -> None:
        seen.append((key, payload))
        if len(seen) == total:
            done.set()

    agent.subscribe(f"swarm/{RUN}/**", on_any)
    await world.wait_matching(keys.ctl(RUN, "progress"), WAIT_S)  # declares that one
    sent = []
    for n in range(200):
        # a key new every time, a key published again and again, and one declared ahead
        for key in (keys.ctl(RUN, f"shutdown/{n}"), keys.state(RUN, 7), keys.ctl(RUN, "progress")):
            payload = f"{key} {n}".encode()
            world.publish(key, payload)
            sent.append((key, payload))
        if n == 0:
            assert keys.state(RUN, 7) not in world._core._publishers  # one plain put so far
    await asyncio.wait_for(done.wait(), WAIT_S)
    assert seen == sent
    declared = set(world._core._publishers)
    assert {keys.state(RUN, 7), keys.ctl(RUN, "progress")} <= declared
    assert not any("/shutdown/" in k for k in declared)
    world.declare_publishers([keys.rx(RUN, 3)])
    assert keys.rx(RUN, 3) in world._core._publishers


@pytest.mark.asyncio
async def test_a_burst_costs_one_loop_wakeup(pair: tuple[Transport, Transport]) -> None:
    a, b = pair
    got: list[bytes] = []
    done = asyncio.Event()
    count = 500

    def on_message(key: str, payload: bytes) -> None:
        got.append(payload)
        if len(got) == count:
            done.set()

    b.subscribe("burst/*", on_message)
    await a.wait_matching("burst/x", WAIT_S)
    wakeups_before = b.stats.wakeups
    for i in range(count):
        a.publish(f"burst/{'xy'[i % 2]}", i.to_bytes(4, "big"))
    # Hold the loop thread until zenoh has queued the whole burst: one wake-up drains it.
    assert poll_until(lambda: b.pending == count)
    await asyncio.wait_for(done.wait(), WAIT_S)
    assert b.stats.wakeups == wakeups_before + 1
    assert [int.from_bytes(p, "big") for p in got] == list(range(count))


@pytest.mark.asyncio
async def test_a_handler_sees_when_its_sample_arrived_not_when_the_loop_got_to_it(
    pair: tuple[Transport, Transport],
) -> None:
    # What the world's beacon latency is measured to (docs/latency.md).
    a, b = pair
    seen: list[tuple[float, float]] = []
    done = asyncio.Event()

    def on_message(key: str, payload: bytes) -> None:
        seen.append((b.arrival, time.perf_counter()))
        if len(seen) == 2:
            done.set()

    b.subscribe("stamp/*", on_message)
    await a.wait_matching("stamp/x", WAIT_S)
    sent = time.perf_counter()
    a.publish("stamp/x", b"1")
    a.publish("stamp/y", b"2")
    assert poll_until(lambda: b.pending == 2)  # both queued while the loop is held
    queued = time.perf_counter()
    await asyncio.wait_for(done.wait(), WAIT_S)
    (first, handled_first), (second, _) = seen
    assert sent < first <= second < queued < handled_first


@pytest.mark.asyncio
async def test_direct_handlers_run_off_the_loop_in_arrival_order_without_wakeups(
    pair: tuple[Transport, Transport],
) -> None:
    """The sim-clock agent's path: rx then state per tick, handled on the zenoh thread."""
    world, agent = pair
    loop_thread = threading.get_ident()
    seen: list[tuple[str, int]] = []
    threads: set[int] = set()
    done = threading.Event()
    ticks = 1000

    def handler(kind: str) -> Any:
        def on(key: str, payload: bytes) -> None:
            threads.add(threading.get_ident())
            seen.append((kind, decode(payload, State).k))
            if len(seen) == 2 * ticks:
                done.set()

        return on

    agent.subscribe(keys.rx(RUN, 1), handler("rx"), direct=True)
    agent.subscribe(keys.state(RUN, 1), handler("state"), direct=True)
    await world.wait_matching(keys.rx(RUN, 1), WAIT_S)
    await world.wait_matching(keys.state(RUN, 1), WAIT_S)
    wakeups_before = agent.stats.wakeups
    for k in range(ticks):
        msg = encode(State(1, k, 0.1 * k, (0.0, 0.0), (1.0, 1.0)))
        world.publish(keys.rx(RUN, 1), msg)
        world.publish(keys.state(RUN, 1), msg)
    assert await asyncio.to_thread(done.wait, WAIT_S)
    assert seen == [(kind, k) for k in range(ticks) for kind in ("rx", "state")]
    assert loop_thread not in threads
    assert agent.stats.wakeups == wakeups_before  # nothing went through the loop
    assert agent.stats.received >= 2 * ticks and agent.pending == 0


@pytest.mark.asyncio
async def test_a_failing_direct_handler_is_reported_on_the_loop_and_delivery_goes_on(
    pair: tuple[Transport, Transport],
) -> None:
    a, b = pair
    loop = asyncio.get_running_loop()
    reported: list[dict[str, Any]] = []
    got_report = asyncio.Event()

    def on_error(_loop: Any, context: dict[str, Any]) -> None:
        reported.append(context)
        if len(reported) == 2:
            got_report.set()

    loop.set_exception_handler(on_error)
    good: list[bytes] = []
    done = threading.Event()

    def bad_handler(key: str, payload: bytes) -> None:
        raise RuntimeError("boom")

    def good_handler(key: str, payload: bytes) -> None:
        good.append(payload)
        if len(good) == 2:
            done.set()

    try:
        b.subscribe("direct/bad", bad_handler, direct=True)
        b.subscribe("direct/good", good_handler, direct=True)
        await a.wait_matching("direct/bad", WAIT_S)
        await a.wait_matching("direct/good", WAIT_S)
        for i in range(2):
            a.publish("direct/bad", b"x")
            a.publish("direct/good", bytes([i]))
        assert await asyncio.to_thread(done.wait, WAIT_S)
        await asyncio.wait_for(got_report.wait(), WAIT_S)
    finally:
        loop.set_exception_handler(None)
    assert good == [b"\x00", b"\x01"]
    assert b.stats.handler_errors == 2
    assert "direct/bad" in reported[0]["message"]
    with pytest.raises(ValueError, match="latest_only"):
        b.subscribe("direct/x", good_handler, direct=True, latest_only=True)


@pytest.mark.asyncio
async def test_close_lets_a_running_direct_handler_finish_and_starts_no_other(
    router: EmbeddedRouter,
) -> None:
    a = await Transport.open([router.endpoint])
    b = await Transport.open([router.endpoint])
    entered, release = threading.Event(), threading.Event()
    calls: list[bytes] = []

    def slow(key: str, payload: bytes) -> None:
        calls.append(payload)
        entered.set()
        release.wait(WAIT_S)

    try:
        b.subscribe("direct/slow", slow, direct=True)
        await a.wait_matching("direct/slow", WAIT_S)
        a.publish("direct/slow", b"first")
        a.publish("direct/slow", b"second")
        assert await asyncio.to_thread(entered.wait, WAIT_S)
        closing = asyncio.ensure_future(b.close(timeout=WAIT_S))
        await asyncio.sleep(0)  # close has started (marked closed), the handler still runs
        assert b.closed and not closing.done()
        release.set()
        await asyncio.wait_for(closing, WAIT_S + 1.0)
    finally:
        release.set()
        await close_all(a, b)
    assert calls == [b"first"]


@pytest.mark.asyncio
async def test_undeclared_subscription_gets_nothing_more(
    pair: tuple[Transport, Transport],
) -> None:
    a, b = pair
    first: list[bytes] = []
    sentinel = asyncio.Event()
    subscription = b.subscribe("undeclare/data", lambda key, payload: first.append(payload))
    b.subscribe("undeclare/sentinel", lambda key, payload: sentinel.set())
    await a.wait_matching("undeclare/data", WAIT_S)
    await a.wait_matching("undeclare/sentinel", WAIT_S)
    a.publish("undeclare/data", b"before")
    a.publish("undeclare/data", b"queued")
    assert poll_until(lambda: b.pending == 2)
    subscription.undeclare()  # also drops what is already queued
    a.publish("undeclare/data", b"after")
    a.publish("undeclare/sentinel", b"")
    await asyncio.wait_for(sentinel.wait(), WAIT_S)
    assert first == []
    assert not subscription.active


@pytest.mark.asyncio
async def test_handler_error_is_reported_and_delivery_continues(
    pair: tuple[Transport, Transport],
) -> None:
    a, b = pair
    loop = asyncio.get_running_loop()
    reported: list[dict[str, Any]] = []
    loop.set_exception_handler(lambda _loop, context: reported.append(context))
    good: list[bytes] = []
    done = asyncio.Event()

    def bad_handler(key: str, payload: bytes) -> None:
        raise RuntimeError(f"boom on {payload!r}")

    def good_handler(key: str, payload: bytes) -> None:
        good.append(payload)
        if len(good) == 3:
            done.set()

    try:
        b.subscribe("errors/bad", bad_handler)
        b.subscribe("errors/good", good_handler)
        await a.wait_matching("errors/bad", WAIT_S)
        await a.wait_matching("errors/good", WAIT_S)
        for i in range(3):
            a.publish("errors/bad", b"x")
            a.publish("errors/good", bytes([i]))
        await asyncio.wait_for(done.wait(), WAIT_S)
    finally:
        loop.set_exception_handler(None)
    assert good == [b"\x00", b"\x01", b"\x02"]
    assert b.stats.handler_errors == 3
    assert len(reported) == 3
    assert all(isinstance(context["exception"], RuntimeError) for context in reported)
    assert "errors/bad" in reported[0]["message"]


@pytest.mark.asyncio
async def test_wait_matching_times_out(pair: tuple[Transport, Transport]) -> None:
    a, _ = pair
    started = time.monotonic()
    with pytest.raises(TransportError, match="no subscriber matched"):
        await a.wait_matching("nobody/listens", timeout_s=0.3)
    assert time.monotonic() - started < 0.3 + 2.0


# ------------------------------------------------------------------------ liveliness


@pytest.mark.asyncio
async def test_liveliness_appear_and_disappear(router: EmbeddedRouter) -> None:
    watcher = await Transport.open([router.endpoint])
    early = await Transport.open([router.endpoint])
    late = await Transport.open([router.endpoint])
    try:
        changes: asyncio.Queue[tuple[str, bool, int]] = asyncio.Queue()

        def on_change(key: str, alive: bool) -> None:
            changes.put_nowait((key, alive, threading.get_ident()))

        async def next_change() -> tuple[str, bool]:
            key, alive, ident = await asyncio.wait_for(changes.get(), WAIT_S)
            assert ident == threading.get_ident()
            return key, alive

        early_key = keys.alive(RUN, "world", 0)
        early.declare_alive(early_key)
        # the early token exists before the watcher: history reports it
        watcher.watch_alive(keys.alive_all(RUN), on_change)
        assert await next_change() == (early_key, True)

        late_key = keys.alive(RUN, "agent", 3)
        token = late.declare_alive(late_key)
        assert await next_change() == (late_key, True)
        token.undeclare()
        assert await next_change() == (late_key, False)
        late.declare_alive(late_key)
        assert await next_change() == (late_key, True)
        await close_all(late)  # closing the session withdraws its tokens
        assert await next_change() == (late_key, False)
        await close_all(early)
        assert await next_change() == (early_key, False)
        assert changes.empty()
    finally:
        await close_all(watcher, early, late)


@pytest.mark.asyncio
async def test_seeing_a_token_means_its_subscriptions_are_routed(
    pair: tuple[Transport, Transport],
) -> None:
    """An agent subscribes, then declares its token; the world publishes the moment it
    sees the token, and the first message must arrive (declarations keep their order)."""
    world, agent = pair
    rounds = 40
    received: set[int] = set()
    all_received = asyncio.Event()

    def on_state(key: str, payload: bytes) -> None:
        received.add(keys.id_from_key(key))
        if len(received) == rounds:
            all_received.set()

    def on_alive(key: str, alive: bool) -> None:
        if alive:
            robot = keys.id_from_key(key)
            world.publish(keys.state(RUN, robot), encode(State(robot, 0, 0.0, (0, 0), (0, 0))))

    world.watch_alive(keys.alive_all(RUN), on_alive)
    for robot in range(rounds):
        agent.subscribe(keys.state(RUN, robot), on_state)
        agent.declare_alive(keys.alive(RUN, "agent", robot))
    await asyncio.wait_for(all_received.wait(), WAIT_S)
    assert received == set(range(rounds))


AGENT_PROCESS = """
import asyncio, sys
from protocol import keys
from protocol.transport import Transport

async def main(endpoint, run, robots):
    async with await Transport.open([endpoint]) as transport:
        done = asyncio.Event()
        answered = set()
        def on_state(key, payload):
            robot = keys.id_from_key(key)
            transport.publish(keys.cmd(run, robot), payload)
            answered.add(robot)
            if len(answered) == robots:
                done.set()
        for robot in range(robots):
            transport.subscribe(keys.state(run, robot), on_state)
            transport.declare_alive(keys.alive(run, "agent", robot))
        await asyncio.wait_for(done.wait(), 10)
        await transport.wait_matching(keys.ctl(run, "bye"), 10)
        transport.publish(keys.ctl(run, "bye"), b"")

asyncio.run(main(sys.argv[1], sys.argv[2], int(sys.argv[3])))
"""


@pytest.mark.asyncio
async def test_agent_process_handshake_through_liveliness(router: EmbeddedRouter) -> None:
    """A real child process: it subscribes, declares tokens; the world answers each token
    at once and gets every reply back on cmd/<id>; the child exits 0."""
    robots = 12
    world = await Transport.open([router.endpoint])
    replies: set[int] = set()
    all_replied = asyncio.Event()
    bye = asyncio.Event()

    def on_alive(key: str, alive: bool) -> None:
        if alive:
            robot = keys.id_from_key(key)
            world.publish(keys.state(RUN, robot), encode(State(robot, 0, 0.0, (0, 0), (0, 0))))

    def on_cmd(key: str, payload: bytes) -> None:
        replies.add(decode(payload, State).id)
        if len(replies) == robots:
            all_replied.set()

    world.subscribe(keys.cmd_all(RUN), on_cmd)
    world.subscribe(keys.ctl(RUN, "bye"), lambda key, payload: bye.set())
    world.watch_alive(keys.alive_all(RUN), on_alive)
    child = await asyncio.create_subprocess_exec(
        sys.executable, "-c", AGENT_PROCESS, router.endpoint, RUN, str(robots),
        start_new_session=True,
    )  # fmt: skip
    try:
        await asyncio.wait_for(all_replied.wait(), 15)
        await asyncio.wait_for(bye.wait(), WAIT_S)
        assert await asyncio.wait_for(child.wait(), WAIT_S) == 0
    finally:
        if child.returncode is None:
            child.kill()
            await child.wait()
        await close_all(world)
    assert replies == set(range(robots))


# --------------------------------------------------------------- failures and close


@pytest.mark.asyncio
async def test_connecting_to_a_port_without_router_fails_fast() -> None:
    port = free_loopback_port()
    started = time.monotonic()
    with pytest.raises(TransportError, match=rf"could not connect to tcp/127\.0\.0\.1:{port}"):
        await Transport.open([f"tcp/127.0.0.1:{port}"], timeout_s=0.5)
    assert time.monotonic() - started < 0.5 + 1.5


def test_a_router_that_is_gone_is_not_called_a_credentials_problem() -> None:
    """No router at the endpoint (a finished run's stale connect.txt): the error says
    none answered and asks whether the run is still going; credentials come second, by
    the user's name only when some were given."""
    from protocol.access import ClientAccess, Credentials

    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    with pytest.raises(TransportError) as bare:
        SyncTransport.open([endpoint], timeout_s=0.5)
    message = str(bare.value)
    assert "without credentials" not in message
    gone = message.index("no router answered there")
    assert "still going" in message and "connect.txt may be stale" in message
    assert message.index("none were given") > gone  # the second possibility
    operator = ClientAccess(Credentials("operator", "p" * 12))
    with pytest.raises(TransportError) as given:
        SyncTransport.open([endpoint], timeout_s=0.5, access=operator)
    message = str(given.value)
    assert "as user 'operator'" in message and "none were given" not in message
    assert message.index("refused user 'operator'") > message.index("no router answered")


@pytest.mark.asyncio
async def test_close_is_bounded_idempotent_and_final(router: EmbeddedRouter) -> None:
    transport = await Transport.open([router.endpoint])
    observer = await Transport.open([router.endpoint])
    seen, gone = asyncio.Event(), asyncio.Event()
    observer.watch_alive("close/alive", lambda key, alive: (seen if alive else gone).set())
    transport.subscribe("close/data", lambda key, payload: None)
    transport.declare_alive("close/alive")
    transport.publish("close/data", b"x")
    # The observer has the token before it goes: a token declared and closed before the
    # router had the observer's subscription was never reported gone (a loaded host).
    await asyncio.wait_for(seen.wait(), WAIT_S)
    started = time.monotonic()
    await asyncio.wait_for(transport.close(timeout=WAIT_S), WAIT_S + 1.0)
    assert time.monotonic() - started < WAIT_S
    assert transport.closed
    await asyncio.wait_for(gone.wait(), WAIT_S)  # its token went away with it
    with pytest.raises(TransportClosed):
        transport.publish("close/data", b"y")
    with pytest.raises(TransportClosed):
        transport.subscribe("close/data", lambda key, payload: None)
    await asyncio.wait_for(transport.close(timeout=WAIT_S), WAIT_S)  # second close: no-op
    await close_all(observer)


@pytest.mark.asyncio
async def test_async_context_manager_closes(router: EmbeddedRouter) -> None:
    async with await Transport.open([router.endpoint]) as transport:
        transport.publish("ctx/x", b"1")
    assert transport.closed


# ----------------------------------------------------------------------------- sync


def test_sync_transport_round_trip(router: EmbeddedRouter) -> None:
    inbox: queue.Queue[tuple[str, bytes]] = queue.Queue()
    presence: queue.Queue[tuple[str, bool]] = queue.Queue()
    with (
        SyncTransport.open([router.endpoint]) as launcher,
        SyncTransport.open([router.endpoint]) as world,
    ):
        launcher.subscribe(keys.ctl(RUN, "done"), lambda key, payload: inbox.put((key, payload)))
        launcher.watch_alive(keys.alive_all(RUN), lambda key, alive: presence.put((key, alive)))
        world.declare_alive(keys.alive(RUN, "world", 0))
        assert presence.get(timeout=WAIT_S) == (keys.alive(RUN, "world", 0), True)
        world.wait_matching(keys.ctl(RUN, "done"), WAIT_S)
        for i in range(50):
            world.publish(keys.ctl(RUN, "done"), bytes([i]))
        received = [inbox.get(timeout=WAIT_S) for _ in range(50)]
        assert received == [(keys.ctl(RUN, "done"), bytes([i])) for i in range(50)]
        assert inbox.empty()
        with pytest.raises(TransportError, match="no subscriber matched"):
            world.wait_matching("nobody/listens", timeout_s=0.2)
    assert launcher.closed and world.closed
    with pytest.raises(TransportClosed):
        world.publish(keys.ctl(RUN, "done"), b"late")


_THREAD_STATE_PROBE = """
import json, queue, sys, threading
from protocol.transport import EmbeddedRouter, SyncTransport
local = threading.local()
seen = queue.Queue()
def handler(key, payload):
    # A thread-local lives in the thread's Python thread state: set in one callback, it
    # is still there in the next only if that state was kept in between.
    seen.put((threading.get_native_id(), getattr(local, "mark", None)))
    local.mark = payload.decode()
with EmbeddedRouter().open() as router, SyncTransport.open([router.endpoint]) as a, \\
        SyncTransport.open([router.endpoint]) as b:
    b.subscribe("probe/x", handler)
    a.wait_matching("probe/x", 5.0)
    calls = []
    for i in range(20):
        a.publish("probe/x", str(i).encode())
        calls.append(seen.get(timeout=5.0))  # one at a time: each starts after the last
print(json.dumps(calls))
"""


@pytest.mark.parametrize("keep", [True, False])
def test_zenoh_threads_keep_their_python_thread_state_between_callbacks(keep: bool) -> None:
    import json
    import os
    import subprocess
    from pathlib import Path

    out = subprocess.run(
        [sys.executable, "-c", _THREAD_STATE_PROBE],
        cwd=Path(__file__).resolve().parents[1],
        env={**os.environ, "LMST_SWARM_KEEP_TSTATE": "1" if keep else "0"},
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    # What each callback found in its thread's state, against what the previous callback
    # on the same zenoh thread left there.
    left: dict[int, str] = {}
    found, expected = [], []
    for i, (thread, mark) in enumerate(json.loads(out.stdout)):
        if thread in left:
            found.append(mark)
            expected.append(left[thread] if keep else None)
        left[thread] = str(i)
    assert len(found) >= 10  # zenoh runs them on a few threads, most calls share one
    assert found == expected


def test_sync_open_fails_fast_without_router() -> None:
    port = free_loopback_port()
    started = time.monotonic()
    with pytest.raises(TransportError, match="could not connect"):
        SyncTransport.open([f"tcp/127.0.0.1:{port}"], timeout_s=0.3)
    assert time.monotonic() - started < 0.3 + 1.5


# ----------------------------------------------------------------------- runtime

_THREADS_AFTER_OPEN = """
import json, os, sys, time
import zenoh  # imported first, as the zygote does before it forks
from protocol.transport import EmbeddedRouter, SyncTransport, lean_runtime_env
when = sys.argv[1]
if when == "before_first_session":
    os.environ.update(lean_runtime_env({}))
router = EmbeddedRouter().open()
if when == "after_first_session":
    os.environ.update(lean_runtime_env({}))
client = SyncTransport.open([router.endpoint])
def comm(task):
    # A thread of the default runtime may exit between listdir and open.
    try:
        with open(f"/proc/self/task/{task}/comm") as f:
            return f.read().strip()
    except FileNotFoundError:
        return None
def names():
    return sorted(n for n in map(comm, os.listdir("/proc/self/task")) if n is not None)
# zenoh starts a pool's threads when it first runs a task there: the router's rx task of
# the client's link may start a moment after the client's open returns (a loaded host).
# Only the lean router runtime's rx threads are waited for (the other runtimes have them
# from the start, or none at all).
deadline = time.monotonic() + (10.0 if when == "before_first_session" else 0.0)
while not any(n.startswith("rx") for n in names()) and time.monotonic() < deadline:
    time.sleep(0.02)  # a poll on the condition, bounded by the deadline
found = names()
client.close()
router.close()
print(json.dumps(found))
"""


def test_lean_runtime_env_respects_the_users_choice() -> None:
    from protocol.transport import LEAN_RUNTIME, lean_runtime_env

    assert lean_runtime_env({}) == {"ZENOH_RUNTIME": LEAN_RUNTIME}
    assert lean_runtime_env({"ZENOH_RUNTIME": "(app: (worker_threads: 2))"}) == {}
    assert lean_runtime_env({"ZENOH_RUNTIME": ""}) == {}


def test_agent_runtime_hands_tx_to_the_app_thread_for_a_few_agents_only() -> None:
    from protocol.transport import (
        AGENT_RUNTIME,
        AGENT_RUNTIME_MAX_AGENTS,
        LEAN_RUNTIME,
        agent_runtime_env,
    )

    assert agent_runtime_env(1, {}) == {"ZENOH_RUNTIME": AGENT_RUNTIME}
    few = AGENT_RUNTIME_MAX_AGENTS
    assert agent_runtime_env(few, {"ZENOH_RUNTIME": LEAN_RUNTIME}) == {
        "ZENOH_RUNTIME": AGENT_RUNTIME
    }
    assert agent_runtime_env(few + 1, {}) == {"ZENOH_RUNTIME": LEAN_RUNTIME}
    assert agent_runtime_env(1, {"ZENOH_RUNTIME": "(app: (worker_threads: 2))"}) == {}


def _thread_pools(env: dict[str, str], when: str) -> set[str]:
    """The zenoh thread pools (names without their number) of a process that opened a
    router and a client with ``env``; ``when``: see _THREADS_AFTER_OPEN."""
    import json
    import subprocess
    from pathlib import Path

    out = subprocess.run(
        [sys.executable, "-c", _THREADS_AFTER_OPEN, when],
        cwd=Path(__file__).resolve().parents[1],
        env=env,
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert out.returncode == 0, out.stderr
    return {name.rstrip("0123456789").rstrip("-") for name in json.loads(out.stdout)}


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="thread names from /proc")
def test_the_agent_runtime_has_no_tx_thread() -> None:
    import os

    from protocol.transport import AGENT_RUNTIME

    pools = _thread_pools({**os.environ, "ZENOH_RUNTIME": AGENT_RUNTIME}, "as_set")
    assert "app" in pools and not {"tx", "rx", "net", "acc"} & pools, pools


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="thread names from /proc")
@pytest.mark.parametrize(
    ("when", "lean"), [("before_first_session", True), ("after_first_session", False)]
)
def test_lean_runtime_applies_if_set_before_the_first_session(when: str, lean: bool) -> None:
    """zenoh reads ZENOH_RUNTIME when the process's first session opens, not at import."""
    import os

    env = {k: v for k, v in os.environ.items() if k != "ZENOH_RUNTIME"}
    pools = _thread_pools(env, when)
    # Default pools include rx, net and acc threads; the lean runtime hands them over
    # to the single app worker. The first session here is a router, which then runs
    # on ROUTER_RUNTIME: the lean runtime with rx threads of its own.
    assert ({"net", "acc"} & pools == set()) is lean, pools
    assert not lean or "rx" in pools, pools


# -------------------------------------------------------------------- bounded inbox


def _sub(latest_only: bool = False) -> Subscription:
    return Subscription("k/*", lambda key, payload: None, latest_only=latest_only)


def _keys_of(inbox: Inbox) -> list[tuple[str, Any]]:
    return [(e.key, e.value) for e in inbox.take()]


def test_inbox_is_fifo_across_keys_within_its_bounds() -> None:
    inbox = Inbox(max_samples=10, max_bytes=100)
    sub = _sub()
    for i in range(6):
        inbox.put(sub, f"k/{i % 2}", bytes([i]), 1)
    assert len(inbox) == 6 and inbox.bytes == 6
    assert _keys_of(inbox) == [(f"k/{i % 2}", bytes([i])) for i in range(6)]
    assert len(inbox) == 0 and inbox.bytes == 0 and inbox.take() == []
    assert inbox.drops.as_dict() == {"oversize": 0, "queue_full": 0}


def test_full_inbox_drops_the_oldest_of_the_same_key_first() -> None:
    inbox = Inbox(max_samples=4, max_bytes=1000)
    sub = _sub()
    inbox.put(sub, "k/a", b"a0", 2)
    for i in range(3):
        inbox.put(sub, "k/flood", b"f%d" % i, 2)
    inbox.put(sub, "k/flood", b"f3", 2)  # full: f0 goes, not a0
    inbox.put(sub, "k/flood", b"f4", 2)  # f1 goes
    assert inbox.drops.as_dict()["queue_full"] == 2
    inbox.put(sub, "k/b", b"b0", 2)  # a key with nothing queued: the oldest of all (a0) goes
    assert _keys_of(inbox) == [("k/flood", b"f2"), ("k/flood", b"f3"), ("k/flood", b"f4"),
                               ("k/b", b"b0")]  # fmt: skip
    assert inbox.drops.as_dict()["queue_full"] == 3


def test_inbox_is_bounded_in_bytes_too() -> None:
    inbox = Inbox(max_samples=1000, max_bytes=10)
    sub = _sub()
    for _ in range(5):
        inbox.put(sub, "k/x", bytes(4), 4)  # room for two
    assert len(inbox) == 2 and inbox.bytes == 8
    assert inbox.drops.as_dict()["queue_full"] == 3
    inbox.put(sub, "k/y", bytes(10), 10)  # pushes out everything else
    assert _keys_of(inbox) == [("k/y", bytes(10))]


def test_a_flood_on_one_key_stays_bounded_and_the_newest_sample_gets_in() -> None:
    inbox = Inbox(max_samples=100, max_bytes=1 << 20)
    sub = _sub()
    inbox.put(sub, "k/other", b"keep", 4)
    for i in range(100_000):
        inbox.put(sub, "k/flood", b"%d" % i, 8)
        assert len(inbox._order) <= 2 * len(inbox) + 64  # tombstones are compacted
    inbox.put(sub, "k/flood", b"legit", 5)
    batch = _keys_of(inbox)
    assert len(batch) == 100
    assert batch[0] == ("k/other", b"keep")  # the flood pushed out only its own samples
    assert batch[-1] == ("k/flood", b"legit")
    assert inbox.drops.as_dict()["queue_full"] == 100_000 + 1 - 99


def test_latest_only_keeps_the_newest_undelivered_sample_per_key() -> None:
    inbox = Inbox(max_samples=10, max_bytes=1000)
    latest, plain = _sub(latest_only=True), _sub()
    inbox.put(latest, "state/1", b"s1-old", 6)
    inbox.put(plain, "rx/1", b"rx", 2)
    inbox.put(latest, "state/2", b"s2", 2)
    inbox.put(latest, "state/1", b"s1-new", 6)  # replaces s1-old, and goes to the back
    inbox.put(plain, "clock", b"c", 1)
    assert len(inbox) == 4 and inbox.coalesced == 1
    assert _keys_of(inbox) == [("rx/1", b"rx"), ("state/2", b"s2"), ("state/1", b"s1-new"),
                               ("clock", b"c")]  # fmt: skip
    for i in range(1000):  # a latest_only flood never grows the inbox nor drops others
        inbox.put(latest, "state/1", b"%d" % i, 4)
    inbox.put(plain, "clock", b"c", 1)
    assert len(inbox) == 2 and inbox.coalesced == 1 + 999
    assert inbox.drops.as_dict()["queue_full"] == 0
    assert _keys_of(inbox) == [("state/1", b"999"), ("clock", b"c")]


def test_a_full_inbox_may_push_out_a_latest_only_sample() -> None:
    inbox = Inbox(max_samples=2, max_bytes=1000)
    latest, plain = _sub(latest_only=True), _sub()
    inbox.put(latest, "state/1", b"s", 1)
    inbox.put(plain, "rx/1", b"r0", 2)
    inbox.put(plain, "rx/2", b"r1", 2)  # the oldest of all: the latest_only state
    inbox.put(latest, "state/1", b"s2", 2)  # nothing to replace: pushes out r0
    assert _keys_of(inbox) == [("rx/2", b"r1"), ("state/1", b"s2")]
    assert inbox.drops.as_dict()["queue_full"] == 2 and inbox.coalesced == 0


def test_bounds_are_checked() -> None:
    with pytest.raises(ValueError, match="inbox_samples"):
        Inbox(max_samples=0)
    with pytest.raises(ValueError, match="inbox_bytes"):
        Inbox(max_bytes=-1)


# ------------------------------------------------------------ oversize and latest_only


@pytest.mark.asyncio
async def test_oversize_payloads_are_dropped_unread_and_counted(router: EmbeddedRouter) -> None:
    a = await Transport.open([router.endpoint])
    b = await Transport.open([router.endpoint], max_payload_bytes=1000)
    try:
        got: list[int] = []
        done = asyncio.Event()

        def on_message(key: str, payload: bytes) -> None:
            got.append(len(payload))
            if payload == b"end":
                done.set()

        b.subscribe("big/*", on_message)
        await a.wait_matching("big/x", WAIT_S)
        for size in (1000, 1001, 64 * 1024, 10, 2 << 20):
            a.publish("big/x", bytes(size))
        a.publish("big/x", b"end")
        await asyncio.wait_for(done.wait(), WAIT_S)
        assert got == [1000, 10, 3]
        assert b.drops == {"oversize": 3, "queue_full": 0}
    finally:
        await close_all(a, b)


def test_sync_transport_drops_oversize_payloads(router: EmbeddedRouter) -> None:
    inbox: queue.Queue[bytes] = queue.Queue()
    with (
        SyncTransport.open([router.endpoint], max_payload_bytes=100) as sub,
        SyncTransport.open([router.endpoint]) as pub,
    ):
        sub.subscribe("sync-big/x", lambda key, payload: inbox.put(payload))
        pub.wait_matching("sync-big/x", WAIT_S)
        pub.publish("sync-big/x", bytes(101))
        pub.publish("sync-big/x", bytes(100))
        assert inbox.get(timeout=WAIT_S) == bytes(100)
        assert sub.drops["oversize"] == 1


@pytest.mark.asyncio
async def test_latest_only_subscription_delivers_the_newest_state(
    pair: tuple[Transport, Transport],
) -> None:
    a, b = pair
    states: list[bytes] = []
    others: list[bytes] = []
    done = asyncio.Event()
    b.subscribe("lo/state/*", lambda key, payload: states.append(payload), latest_only=True)

    def on_clock(key: str, payload: bytes) -> None:
        others.append(payload)
        if payload == b"last":
            done.set()

    b.subscribe("lo/clock", on_clock)
    await a.wait_matching("lo/state/1", WAIT_S)
    await a.wait_matching("lo/clock", WAIT_S)
    for i in range(100):
        a.publish("lo/state/1", b"%d" % i)
        a.publish("lo/clock", b"%d" % i)
    a.publish("lo/state/2", b"two")
    a.publish("lo/clock", b"last")
    # Hold the loop until everything is queued: the states of each key coalesce.
    assert poll_until(lambda: b.pending == 100 + 1 + 1 + 1)
    await asyncio.wait_for(done.wait(), WAIT_S)
    assert states == [b"99", b"two"]
    assert others == [*(b"%d" % i for i in range(100)), b"last"]
    assert b.stats.coalesced == 99
    assert b.drops == {"oversize": 0, "queue_full": 0}


@pytest.mark.asyncio
async def test_transport_bounds_are_validated(router: EmbeddedRouter) -> None:
    with pytest.raises(ValueError, match="inbox_bytes"):
        await Transport.open([router.endpoint], max_payload_bytes=1000, inbox_bytes=999)
    with pytest.raises(ValueError, match="max_payload_bytes"):
        await Transport.open([router.endpoint], max_payload_bytes=0)
