"""A hung peer must not stop the embedded router from routing to the others.

zenoh sets SO_LINGER 10 s on its TCP links, and the rx task that ends a link whose
lease expired makes the blocking close(2) on its worker thread; with data still unsent
to a hung (SIGSTOPped) peer that thread waits up to 10 s. A router on the lean runtime
(one thread, rx handed over to it) stopped routing for everybody meanwhile: under
``--clock realtime`` one stopped agent froze the swarm for 10 s (995 deadline misses).
See docs/faults.md, "A hung agent and the router".

The router here is opened the way `swarm run` opens its own (the lean runtime set in
the process first). A feeder streams to a subscriber that is then stopped, another
feeder to this test's subscriber; once the router has dropped the stopped one (its
liveliness token gone, ~10 s later) the healthy stream must go on: the longest gap
between its samples stays far below the 10 s of the stall (no timing of our own
synchronises anything: every wait is on a message, with a timeout).
"""

from __future__ import annotations

import itertools
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from protocol.transport import SyncTransport

pytestmark = [pytest.mark.integration, pytest.mark.timeout(90)]

ROOT = Path(__file__).resolve().parent.parent

#: One helper process: ``router`` (prints its endpoint), ``feed EP KEY`` (1 KB every
#: 20 ms, forever) or ``sink EP KEY TOKEN`` (subscribes, declares TOKEN, prints ready).
HELPER = r"""
import os, sys, threading, time
from protocol.transport import SyncTransport, EmbeddedRouter, lean_runtime_env
os.environ.update(lean_runtime_env())  # as `swarm run` does before its router opens
mode = sys.argv[1]
if mode == "router":
    router = EmbeddedRouter().open()
    own = SyncTransport.open([router.endpoint])  # the launcher's own session, in-process
    own.subscribe("stall/ok", lambda key, payload: None)
    print(router.endpoint, flush=True)
    sys.stdin.read()  # until the test closes our stdin
    router.close()
elif mode == "feed":
    tr = SyncTransport.open([sys.argv[2]])
    tr.wait_matching(sys.argv[3], timeout_s=20)
    print("feeding", flush=True)
    payload = bytes(1024)
    while True:
        tr.publish(sys.argv[3], payload)
        time.sleep(0.02)
elif mode == "sink":
    tr = SyncTransport.open([sys.argv[2]])
    tr.subscribe(sys.argv[3], lambda key, payload: None)
    tr.declare_alive(sys.argv[4])
    print("ready", flush=True)
    threading.Event().wait()
"""

#: The healthy stream's longest gap must stay below this (stalled: ~10 s; the feeder
#: publishes every 20 ms).
MAX_GAP_S = 3.0


def _helper(*args: str) -> subprocess.Popen[str]:
    env = {k: v for k, v in os.environ.items() if k != "ZENOH_RUNTIME"}
    return subprocess.Popen(
        [sys.executable, "-c", HELPER, *args],
        cwd=ROOT,
        env=env,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )


def _first_line(proc: subprocess.Popen[str], timeout_s: float = 30.0) -> str:
    """The helper's first line of output (it is ready), or fail after ``timeout_s``."""
    box: list[str] = []
    reader = threading.Thread(target=lambda: box.append(proc.stdout.readline()), daemon=True)
    reader.start()
    reader.join(timeout_s)
    if not box or not box[0].strip():
        pytest.fail(f"helper {proc.args[3:]} not ready within {timeout_s:g} s")
    return box[0].strip()


@pytest.fixture
def procs() -> Iterator[list[subprocess.Popen[str]]]:
    started: list[subprocess.Popen[str]] = []
    yield started
    for proc in reversed(started):
        if proc.poll() is None:
            proc.send_signal(signal.SIGCONT)
            proc.kill()
        proc.wait(timeout=10)
        for pipe in (proc.stdin, proc.stdout):
            if pipe is not None:
                pipe.close()


def test_a_stopped_subscriber_does_not_stall_the_embedded_router(procs) -> None:
    """Whether the old runtime stalls here depends on a race in zenoh (which thread
    drops the link last, and whether data is still unsent to the stopped peer then):
    it stalled 10.1 s in 1 of 6 runs of this test on the old runtime, where `swarm run`
    with 10 realtime robots stalled in 3 of 3. The property checked is the one that
    matters: no stall. The fix's mechanism, rx threads of the router's own on the lean
    runtime, is checked every time by tests/test_transport.py
    (test_lean_runtime_applies_if_set_before_the_first_session)."""
    router = _helper("router")
    procs.append(router)
    endpoint = _first_line(router)

    hung = _helper("sink", endpoint, "stall/hung", "stall/alive/hung")
    procs.append(hung)
    _first_line(hung)

    arrivals: list[float] = []
    lock = threading.Lock()
    first = threading.Event()
    token_gone = threading.Event()
    gone_at: list[float] = []

    def on_sample(_key: str, _payload: bytes) -> None:
        with lock:
            arrivals.append(time.perf_counter())
        first.set()

    def on_alive(_key: str, alive: bool) -> None:
        if not alive and not token_gone.is_set():
            gone_at.append(time.perf_counter())
            token_gone.set()

    with SyncTransport.open([endpoint]) as tr:
        tr.subscribe("stall/ok", on_sample)
        tr.watch_alive("stall/alive/hung", on_alive)
        for key in ("stall/hung", "stall/ok"):
            feeder = _helper("feed", endpoint, key)
            procs.append(feeder)
            _first_line(feeder)
        assert first.wait(20), "the healthy stream never arrived"

        hung.send_signal(signal.SIGSTOP)
        stopped_at = time.perf_counter()
        # The router drops the stopped sink when its lease (10 s) expires.
        assert token_gone.wait(40), "the router never dropped the stopped subscriber"
        # Then the 3 s of samples that follow must come in about 3 s, not after 10.
        with lock:
            wanted = len(arrivals) + 150
        deadline = time.perf_counter() + 25
        while time.perf_counter() < deadline:
            with lock:
                if len(arrivals) >= wanted:
                    break
            first.clear()
            first.wait(0.5)
        with lock:
            seen = [t for t in arrivals if t >= stopped_at]
    assert len(seen) >= 2, "nothing of the healthy stream arrived after the stop"
    gaps = [b - a for a, b in itertools.pairwise(seen)]
    worst = max(gaps)
    at = seen[gaps.index(worst)] - gone_at[0]
    assert worst < MAX_GAP_S, (
        f"the healthy stream stalled {worst:.1f} s ({at:+.1f} s from the router dropping "
        f"the stopped subscriber, {gone_at[0] - stopped_at:.1f} s after the stop)"
    )
