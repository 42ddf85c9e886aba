"""A flood of 100 000 messages against an agent-like subscriber stays bounded.

A child process runs an embedded router on loopback and a flooding client that
publishes, as fast as it can, 100 000 messages on the subscriber's keys: valid-looking
State and RxBatch payloads, msgpack garbage, random bytes and oversize payloads. The
subscriber (this process: an asyncio Transport with an agent's cheap handler, decode
and keep the newest) holds its event loop during the flood, so that the inbox fills up
as behind a stalled loop. Its resident memory must grow by less than 100 MB, every drop
must be counted by reason, and a legitimate message sent after the flood must arrive.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import queue
import signal
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest

from protocol import keys
from protocol.messages import BadMessageCounter, RxBatch, State, decode_or_count
from protocol.transport import DEFAULT_INBOX_SAMPLES, DEFAULT_MAX_PAYLOAD_BYTES, Transport

pytestmark = [pytest.mark.integration, pytest.mark.timeout(180)]

RUN = "flood"
ROBOT = 3
FLOOD = 100_000
OVERSIZE_EVERY = 100  # 1 000 oversize payloads of 80 KiB
WAIT_S = 60.0
REPO = Path(__file__).resolve().parents[1]

_FLOODER = """
import random, select, sys, time
import msgpack
from protocol import keys
from protocol.messages import Beacon, RxBatch, Sensed, State, encode
from protocol.transport import EmbeddedRouter, SyncTransport

run, robot, flood, oversize_every = sys.argv[1], *map(int, sys.argv[2:5])
router = EmbeddedRouter().open()
pub = SyncTransport.open([router.endpoint])
print("endpoint", router.endpoint, flush=True)
state_key, rx_key = keys.state(run, robot), keys.rx(run, robot)
assert sys.stdin.readline().strip() == "go"
pub.wait_matching(state_key, 10.0)
pub.wait_matching(rx_key, 10.0)
rng = random.Random(1)
sensed = [Sensed(j, "robot", (float(j), 1.0), (0.5, 0.5), 0.1) for j in range(10, 22)]
valid_state = [encode(State(robot, k, 0.1 * k, (0.0, 0.0), (1.0, 0.0), sensed)) for k in range(50)]
beacons = tuple(Beacon(j, 1, 1.0, (1.0, 2.0), (0.0, 1.0), 8.0, 0.1, 2.0, 0.1, (j + 1,))
                for j in range(20, 30))
valid_rx = [encode(RxBatch(robot, k, 0.1 * k, beacons)) for k in range(50)]
garbage = [bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 300))) for _ in range(50)]
junk_maps = [msgpack.packb({"v": 2, "id": robot, "k": "x" * rng.randint(0, 200), "pos": [k]})
             for k in range(50)]
oversize = bytes(80 * 1024)
sent = {"oversize": 0, "valid": 0, "bad": 0}
start = time.perf_counter()
for i in range(flood):
    key = state_key if i % 2 else rx_key
    if i % oversize_every == 0:
        payload, kind = oversize, "oversize"
    elif i % 4 == 1:
        payload, kind = valid_state[i % 50], "valid"
    elif i % 4 == 2:
        payload, kind = valid_rx[i % 50], "valid"
    elif i % 8 == 3:
        payload, kind = garbage[i % 50], "bad"
    else:
        payload, kind = junk_maps[i % 50], "bad"
    pub.publish(key, payload)
    sent[kind] += 1
elapsed = time.perf_counter() - start
print("flooded", sent["oversize"], sent["valid"], sent["bad"], f"{elapsed:.3f}", flush=True)


def until(word, state):
    # The legitimate state again every 0.2 s until the test has it (it says `word`), as
    # the world sends a fresh state every tick: on a loaded host zenoh's router may drop
    # what reaches a subscriber that is still busy with the flood.
    print("legit", flush=True)
    while True:
        pub.publish(state_key, encode(state))
        if select.select([sys.stdin], [], [], 0.2)[0]:
            return sys.stdin.readline().strip() == word


assert until("again", State(robot, 10**9, 1e6, (7.0, 7.0), (0.0, 0.0)))
until("bye", State(robot, 10**9 + 1, 1e6 + 0.1, (8.0, 8.0), (0.0, 0.0)))
pub.close()
router.close()
"""


def rss_bytes() -> int:
    """This process's resident set size (VmRSS), bytes."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    raise AssertionError("no VmRSS in /proc/self/status")


class PeakRss:
    """Samples VmRSS every 5 ms in a thread (the loop is held during the flood)."""

    def __init__(self) -> None:
        self.peak = rss_bytes()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(0.005):
            self.peak = max(self.peak, rss_bytes())

    def stop(self) -> int:
        self._stop.set()
        self._thread.join(5.0)
        return max(self.peak, rss_bytes())


@pytest.fixture
def flooder() -> Iterator[tuple[subprocess.Popen[str], queue.Queue[str]]]:
    proc = subprocess.Popen(
        [sys.executable, "-c", _FLOODER, RUN, str(ROBOT), str(FLOOD), str(OVERSIZE_EVERY)],
        cwd=REPO,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        start_new_session=True,  # its own process group: killed as a whole on failure
    )
    lines: queue.Queue[str] = queue.Queue()

    def read() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.put(line.strip())

    threading.Thread(target=read, daemon=True).start()
    try:
        yield proc, lines
    finally:
        with contextlib.suppress(BrokenPipeError, OSError):
            assert proc.stdin is not None
            proc.stdin.write("bye\n")
            proc.stdin.flush()
        try:
            assert proc.wait(timeout=10) == 0
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(timeout=5)
            for pipe in (proc.stdin, proc.stdout):
                if pipe is not None:
                    with contextlib.suppress(OSError):
                        pipe.close()


def expect(lines: queue.Queue[str], prefix: str) -> list[str]:
    """The next line of the flooder (it must start with ``prefix``), split."""
    line = lines.get(timeout=WAIT_S)
    assert line.startswith(prefix), line
    return line.split()[1:]


@pytest.mark.asyncio
async def test_a_flood_leaves_the_subscriber_bounded_and_delivering(
    flooder: tuple[subprocess.Popen[str], queue.Queue[str]],
) -> None:
    proc, lines = flooder
    assert proc.stdin is not None
    (endpoint,) = expect(lines, "endpoint")
    bad = BadMessageCounter()
    log = logging.getLogger("test.flood")
    newest: list[State] = []
    delivered = asyncio.Event()
    want = [10**9]  # the tick of the legitimate state awaited (sent again until it comes)

    largest = [0]  # the largest payload a handler was given

    def on_state(_key: str, payload: bytes) -> None:  # an agent's cheap handler
        largest[0] = max(largest[0], len(payload))
        state = decode_or_count(payload, State, bad, log)
        if state is not None:
            newest[:] = [state]
            if state.k == want[0]:
                delivered.set()

    def on_rx(_key: str, payload: bytes) -> None:
        largest[0] = max(largest[0], len(payload))
        decode_or_count(payload, RxBatch, bad, log)

    tr = await Transport.open([endpoint])
    try:
        tr.subscribe(keys.state(RUN, ROBOT), on_state)
        tr.subscribe(keys.rx(RUN, ROBOT), on_rx)
        before = rss_bytes()
        sampler = PeakRss()
        proc.stdin.write("go\n")
        proc.stdin.flush()
        # Hold the loop for the whole flood: everything lands in the inbox.
        n_oversize, n_valid, n_bad, seconds = expect(lines, "flooded")
        expect(lines, "legit")
        queued_peak = tr.pending
        await asyncio.wait_for(delivered.wait(), WAIT_S)
        peak = sampler.stop()
        assert newest[0].pos == (7.0, 7.0)
        # ... and it keeps delivering.
        want[0] = 10**9 + 1
        delivered.clear()
        proc.stdin.write("again\n")
        proc.stdin.flush()
        await asyncio.wait_for(delivered.wait(), WAIT_S)
        assert newest[0].pos == (8.0, 8.0)
        drops = tr.drops
    finally:
        await asyncio.wait_for(tr.close(timeout=10), 12)

    growth_mb = (peak - before) / 1e6
    print(
        f"\nflood: {FLOOD} messages in {seconds} s ({n_oversize} oversize, {n_valid} valid, "
        f"{n_bad} bad); RSS {before / 1e6:.1f} MB -> peak {peak / 1e6:.1f} MB "
        f"(+{growth_mb:.1f} MB); inbox peak {queued_peak}; transport drops {drops}; "
        f"decode drops {bad.as_dict()}"
    )
    assert growth_mb < 100
    # Every oversize payload that reached this session was dropped unread (queue or
    # not), none was handed on. Not all need arrive: on a loaded machine zenoh's
    # router may give up on a subscriber's blocked link (seen once in a full run:
    # 571 of 1000), and what it drops never reaches this process to be counted.
    assert 0 < drops["oversize"] <= int(n_oversize)
    assert largest[0] <= DEFAULT_MAX_PAYLOAD_BYTES
    assert drops["queue_full"] > 0  # the held loop let the inbox fill up
    assert queued_peak <= DEFAULT_INBOX_SAMPLES
    assert DEFAULT_MAX_PAYLOAD_BYTES < 80 * 1024
    assert bad.total > 0 and bad.count("malformed_msgpack") > 0
    assert all(reason and count > 0 for reason, count in bad.as_dict().items())
