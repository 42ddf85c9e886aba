"""What receiving a sample and sealing a message cost, outside the robot logic.

    python benchmarks/bench_callbacks.py [--bursts 40] [--burst 2000] [--payload 150]

**Receiving.** An embedded router, a publisher process and, in turn, one subscriber
process per way of taking samples, all on loopback. The publisher sends ``--bursts``
bursts of ``--burst`` samples of ``--payload`` bytes on ``x/tx/<i>`` (congestion
control BLOCK, as the swarm publishes); the subscriber's CPU per sample is its
process time over the bursts divided by the samples. Ways, measured in the same run:

- ``callback``: a no-op zenoh callback on zenoh's thread (``indirect=False``), as
  zenoh-python runs it: a Python thread state is made and destroyed per sample;
- ``callback_kept``: the same through ``protocol.transport._on_zenoh_thread``, whose
  thread keeps its thread state (what the transport does);
- ``fifo``: a FIFO channel drained with ``try_recv`` from the main thread (no callback).

**Sealing.** HMAC-SHA256 of a 600-byte message as ``protocol.auth`` did it (one-shot
``hmac.digest``, which releases the GIL) and as it does now (a copy of a keyed HMAC fed
under hashlib's threshold), alone and with a second thread that wants the GIL.

Prints JSON; docs/performance.md ("Thread states of zenoh's threads") has the numbers.
"""

from __future__ import annotations

import argparse
import hmac
import json
import os
import statistics
import subprocess
import sys
import threading
import time
import timeit
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

WAYS = ("callback", "callback_kept", "fifo")


def _publisher(endpoint: str, bursts: int, burst: int, size: int) -> None:
    import zenoh

    from protocol.transport import client_config

    session = zenoh.open(client_config([endpoint]))
    block = zenoh.CongestionControl.BLOCK
    pubs = [session.declare_publisher(f"x/tx/{i}", congestion_control=block) for i in range(burst)]
    done = session.declare_publisher("x/done", congestion_control=block)
    go = threading.Semaphore(0)
    session.declare_subscriber("x/go", lambda _sample: go.release())
    print("ready", flush=True)
    payload = bytes(size)
    for _ in range(bursts):
        go.acquire()
        for pub in pubs:
            pub.put(payload)
        done.put(b"")
    session.close()


def _subscriber(endpoint: str, way: str, bursts: int, burst: int) -> None:
    import zenoh

    from protocol.transport import _on_zenoh_thread, client_config

    session = zenoh.open(client_config([endpoint]))
    go = session.declare_publisher("x/go")
    got = [0]
    burst_done = threading.Semaphore(0)
    # The same session delivers x/tx/* before the x/done that follows them.
    if way == "fifo":
        sub = session.declare_subscriber("x/tx/*", zenoh.handlers.FifoChannel(4 * burst))
    else:

        def on_sample(_sample: object) -> None:
            got[0] += 1

        handler = (
            _on_zenoh_thread(on_sample)
            if way == "callback_kept"
            else zenoh.handlers.Callback(on_sample, indirect=False)
        )
        sub = session.declare_subscriber("x/tx/*", handler)
    session.declare_subscriber(
        "x/done", zenoh.handlers.Callback(lambda _s: burst_done.release(), indirect=False)
    )
    while not go.matching_status.matching:  # the publisher's x/go subscriber is routed
        time.sleep(0.01)
    c0 = time.process_time()
    for _ in range(bursts):
        go.put(b"")
        if not burst_done.acquire(timeout=30):
            raise SystemExit(f"{way}: a burst did not end within 30 s")
        if way == "fifo":
            while sub.try_recv() is not None:
                got[0] += 1
    cpu = time.process_time() - c0
    session.close()
    print(json.dumps({"way": way, "samples": got[0], "cpu_us_per_sample": 1e6 * cpu / got[0]}))


def _receiving(bursts: int, burst: int, size: int) -> dict:
    from protocol.transport import EmbeddedRouter

    out: dict[str, float] = {}
    with EmbeddedRouter().open() as router:
        for way in WAYS:
            me = [sys.executable, __file__, "--child"]
            pub = subprocess.Popen(
                [*me, "pub", router.endpoint, str(bursts), str(burst), str(size)],
                stdout=subprocess.PIPE,
                text=True,
            )
            assert pub.stdout is not None and pub.stdout.readline().strip() == "ready"
            sub = subprocess.run(
                [*me, way, router.endpoint, str(bursts), str(burst)],
                capture_output=True,
                text=True,
                timeout=600,
                check=True,
            )
            pub.wait(timeout=60)
            row = json.loads(sub.stdout)
            if row["samples"] != bursts * burst:
                raise SystemExit(f"{way}: {row['samples']} of {bursts * burst} samples arrived")
            out[way] = round(row["cpu_us_per_sample"], 2)
    return out


def _sealing() -> dict:
    from protocol.auth import _Mac

    key, prefix = os.urandom(32), b"run\0swarm/run/state/12\0"
    header, payload = os.urandom(24), os.urandom(600)
    mac = _Mac(key, prefix)

    def one_shot() -> bytes:
        return hmac.digest(key, prefix + header + payload, "sha256")[:16]

    def kept() -> bytes:
        return mac.tag(header, payload)

    assert one_shot() == kept()

    def per_call_us(fn, number: int) -> float:  # type: ignore[no-untyped-def]
        return 1e6 * min(timeit.repeat(fn, number=number, repeat=5)) / number

    out = {"alone": {"one_shot": per_call_us(one_shot, 20000), "kept": per_call_us(kept, 20000)}}
    stopped = [False]

    def busy() -> None:  # a thread that always wants the GIL, as zenoh's does with samples
        n = 0
        while not stopped[0]:
            n += 1

    thread = threading.Thread(target=busy)
    thread.start()
    try:
        out["with_a_busy_thread"] = {
            "one_shot": per_call_us(one_shot, 100),
            "kept": per_call_us(kept, 100),
        }
    finally:
        stopped[0] = True
        thread.join()
    return {k: {w: round(v, 2) for w, v in d.items()} for k, d in out.items()}


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        role, endpoint, *rest = sys.argv[2:]
        if role == "pub":
            _publisher(endpoint, *map(int, rest))
        else:
            _subscriber(endpoint, role, *map(int, rest))
        return
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--bursts", type=int, default=40)
    ap.add_argument("--burst", type=int, default=2000)
    ap.add_argument("--payload", type=int, default=150)
    ap.add_argument("--repeats", type=int, default=2)
    a = ap.parse_args()
    runs = [_receiving(a.bursts, a.burst, a.payload) for _ in range(a.repeats)]
    receiving = {w: statistics.median(r[w] for r in runs) for w in WAYS}
    report = {
        "receiving_cpu_us_per_sample": receiving,
        "receiving_runs": runs,
        "sealing_us_per_message": _sealing(),
    }
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
