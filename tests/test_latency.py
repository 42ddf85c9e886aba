"""Beacon latency (docs/latency.md): the bounded histogram, and what runs report.

The unit tests check the accumulator against numpy's percentiles of known samples (to
one bin), its bounded memory and its empty case; the integration tests check that a
realtime `swarm run` reports finite, non-negative latencies over its beacons, and a
sim-clock run reports them as null.
"""

from __future__ import annotations

import math
import sys
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from tests.integration_util import SMALL, swarm, write_scenario
from world import metric_table
from world.latency import LatencyHistogram

LATENCY_KEYS = (
    "beacon_latency_ms_p50",
    "beacon_latency_ms_p99",
    "beacon_latency_ms_max",
    "beacon_latency_samples",
)


# -- the accumulator ---------------------------------------------------------------------


def _nearest_rank(xs: np.ndarray, q: float) -> float:
    return float(np.sort(xs)[max(1, math.ceil(q / 100 * xs.size)) - 1])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_percentiles_of_known_samples_within_one_bin(seed: int) -> None:
    rng = np.random.default_rng(seed)
    xs = rng.lognormal(mean=1.0, sigma=0.8, size=5000)  # ms, a long right tail
    h = LatencyHistogram(bin_ms=0.1, bins=10_000)
    for x in xs:
        h.add(float(x))
    assert h.samples == xs.size
    for q in (50, 90, 99, 100):
        exact = _nearest_rank(xs, q)
        got = h.percentile(q)
        assert got is not None
        # The bin's upper edge, capped at the max: never below the exact value, at most
        # one bin above it.
        assert exact - 1e-9 <= got <= exact + 0.1 + 1e-9, (q, exact, got)
    assert h.max_ms == pytest.approx(float(xs.max()), rel=0, abs=0)
    assert h.percentile(100) == h.max_ms
    m = h.metrics("beacon_latency_ms")
    assert set(m) == set(LATENCY_KEYS)
    assert m["beacon_latency_ms_p50"] <= m["beacon_latency_ms_p99"] <= m["beacon_latency_ms_max"]
    assert m["beacon_latency_samples"] == xs.size


def test_exact_values_on_bin_edges_and_a_known_median() -> None:
    h = LatencyHistogram(bin_ms=1.0, bins=100)
    for x in [1.5, 2.5, 3.5, 40.2]:
        h.add(x)
    # Nearest rank: p50 of 4 samples is the 2nd (2.5, in bin [2, 3)), p99 the 4th.
    assert h.percentile(50) == 3.0
    assert h.percentile(25) == 2.0
    assert h.percentile(99) == pytest.approx(40.2)  # the bin edge 41 capped at the max
    assert h.max_ms == 40.2


def test_overflow_negative_and_non_finite() -> None:
    h = LatencyHistogram(bin_ms=0.1, bins=10)  # range 1 ms
    for x in [0.05, 0.05, 0.05, 7.0, 3.0]:
        h.add(x)
    assert h.overflow == 2
    assert h.percentile(50) == pytest.approx(0.1)
    assert h.percentile(99) == 7.0  # in the overflow: the largest sample
    h.add(-0.3)  # time bases that drifted: counted as 0, and counted
    h.add(math.nan)
    h.add(math.inf)
    assert h.negative == 1 and h.rejected == 2 and h.samples == 6
    assert h.percentile(1) == pytest.approx(0.1)


def test_empty_is_null() -> None:
    h = LatencyHistogram()
    assert h.percentile(50) is None
    assert h.metrics("beacon_latency_ms") == {
        "beacon_latency_ms_p50": None,
        "beacon_latency_ms_p99": None,
        "beacon_latency_ms_max": None,
        "beacon_latency_samples": 0,
    }
    with pytest.raises(ValueError):
        h.percentile(0)
    with pytest.raises(ValueError):
        LatencyHistogram(bin_ms=0.0)


def test_memory_is_bounded() -> None:
    """A million samples allocate nothing that grows: the counts are preallocated."""
    h = LatencyHistogram()
    rng = np.random.default_rng(3)
    xs = rng.exponential(5.0, size=200_000).tolist()
    for x in xs[:1000]:
        h.add(x)
    tracemalloc.start()
    try:
        before = tracemalloc.take_snapshot()
        for _ in range(5):
            for x in xs:
                h.add(x)
        after = tracemalloc.take_snapshot()
    finally:
        tracemalloc.stop()
    grown = sum(s.size_diff for s in after.compare_to(before, "filename"))
    assert grown < 64 * 1024, grown
    assert h.samples == 1000 + 5 * len(xs)
    assert h._counts.size == h.bins + 1
    assert sys.getsizeof(h._counts) < 100_000


def test_the_table_declares_the_latency_keys() -> None:
    for name in LATENCY_KEYS:
        m = metric_table.metric(name)
        assert m.nullable and m.wall_clock, name
        assert m.presence is metric_table.Presence.DISTRIBUTED, name
    assert metric_table.metric("beacon_latency_ms_p99").unit == "ms"
    frac = metric_table.metric("deadline_miss_fraction")
    assert frac.nullable and frac.kind is float
    assert "deadline_miss_fraction" in metric_table.ALWAYS_KEYS


def test_a_beacon_is_timed_to_its_arrival_and_its_wait_for_the_loop_apart() -> None:
    """The world stamps a beacon when it reached the process (the transport's
    ``arrival``), not when its loop got to it; the wait in between is kept apart."""
    import time

    from deploy.config import config_from_dict, resolve
    from protocol import keys
    from protocol.messages import Beacon, encode
    from world.core import setup_from_config
    from world.runtime import WorldRuntime

    cfg = resolve(config_from_dict({"world": {"robots": 2, "seed": 1}}, name="lat"))
    rt = WorldRuntime(setup_from_config(cfg), cfg.run_id, "realtime", 1.0)
    base = time.perf_counter() - 1.0
    rt._time_base = (2.0, base)  # tick t = 2.0 s went out a second ago

    class Arrived:  # a transport whose current sample reached the process at base + 5 ms
        arrival = base + 0.005

    rt._tr = Arrived()  # type: ignore[assignment]
    beacon = Beacon(
        id=1, seq=0, t=2.001, pos=(0.0, 0.0), vel=(0.0, 0.0), range=8.0, radius=0.1,
        v_max=2.0, a_max=0.1,
    )  # fmt: skip
    rt._on_tx(keys.tx(cfg.run_id, 1), encode(beacon))
    assert rt.beacon_latency.samples == 1
    assert rt.beacon_latency.max_ms == pytest.approx(4.0, abs=1e-6)  # 5 ms - 1 ms
    assert rt.beacon_loop_wait.max_ms >= 990.0  # the loop got to it just now


# -- real runs -----------------------------------------------------------------------------


def _scenario(tmp_path: Path, duration: float) -> Path:
    return write_scenario(tmp_path / "small.toml", SMALL.format(seed=1, duration=duration))


@pytest.mark.integration
def test_realtime_run_reports_beacon_latency(tmp_path: Path) -> None:
    sc = _scenario(tmp_path, 3.0)
    res = swarm(
        ["run", "--scenario", str(sc), "--robots", "4", "--clock", "realtime", "--no-figures"],
        tmp_path / "rt",
    )
    assert res.returncode == 0, res.stderr[-3000:]
    m = res.metrics
    for name in LATENCY_KEYS:
        value = m[name]
        assert type(value) is metric_table.metric(name).kind, (name, value)
        assert math.isfinite(value) and value >= 0, (name, value)
    n = m["beacon_latency_samples"]
    # Every robot beacons every 0.5 s for 3 s: about 4 · 6 beacons reach the world.
    assert n > 0 and n <= 4 * 8, n
    assert m["beacon_latency_ms_p50"] <= m["beacon_latency_ms_p99"] <= m["beacon_latency_ms_max"]
    assert m["beacon_latency_ms_max"] < 1000.0  # loopback, four robots: far below a second
    assert m["live_robot_ticks"] == 4 * 30
    assert m["deadline_miss_fraction"] == m["deadline_misses"] / m["live_robot_ticks"]
    assert set(m["world_tick_ms"]) == {
        "observe_publish",
        "advance",
        "receive_idle",
        "overrun_fraction",
    }
    assert "beacon latency p99 (ms)" in res.stdout
    assert "waited for the world's loop" in (tmp_path / "rt" / "logs" / "world.log").read_text()


@pytest.mark.integration
def test_sim_run_reports_latency_as_null(tmp_path: Path) -> None:
    sc = _scenario(tmp_path, 1.0)
    res = swarm(["run", "--scenario", str(sc), "--robots", "3", "--no-figures"], tmp_path / "sim")
    assert res.returncode == 0, res.stderr[-3000:]
    m = res.metrics
    for name in LATENCY_KEYS:
        assert name in m and m[name] is None, (name, m.get(name))
    assert m["live_robot_ticks"] == 3 * 10
    assert m["deadline_miss_fraction"] == m["deadline_misses"] / 30
