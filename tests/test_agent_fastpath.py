"""The agent step's fast paths against the obvious code they replace (bit for bit)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agents.neighbours import REJECT_REASONS, NeighbourInfo, NeighbourTable
from agents.netchange import _leavers, count_leavers
from agents.robot import _checked
from protocol.messages import Beacon, Command, MessageError


def _beacon(sender: int, seq: int, t: float, rng: np.random.Generator) -> Beacon:
    return Beacon(
        id=sender, seq=seq, t=t, pos=tuple(rng.normal(size=2)), vel=tuple(rng.normal(size=2)),
        range=8.0, radius=0.1, v_max=2.0, a_max=0.5, lmst=(0,) if sender else (),
    )  # fmt: skip


@pytest.mark.parametrize(("n_robots", "max_senders"), [(None, 4096), (6, 4096), (None, 3)])
def test_ingest_decides_and_counts_as_update_one_by_one(n_robots, max_senders) -> None:
    rng = np.random.default_rng(11)
    fast = NeighbourTable(0, 1.0, n_robots=n_robots, max_senders=max_senders)
    slow = NeighbourTable(0, 1.0, n_robots=n_robots, max_senders=max_senders)
    for k in range(300):
        now = 0.1 * k
        # own id, senders beyond n_robots, repeats, old and stale stamps, restarts
        batch = [
            _beacon(int(rng.integers(0, 9)), int(rng.integers(0, 4)), max(now - d, 0.0), rng)
            for d in rng.choice([0.0, 0.0, 0.05, 0.5, 1.2], size=int(rng.integers(0, 6)))
        ]
        rejected = sum(not slow.update(NeighbourInfo.from_beacon(b, now)) for b in batch)
        assert fast.ingest(batch, now) == rejected
        assert fast.counters == slow.counters
        assert fast._newest == slow._newest
        assert fast.ids() == slow.ids()
        for j in fast.ids():
            assert vars(fast.get(j)) == vars(slow.get(j))
        if k % 7 == 0:
            assert fast.expire(now) == slow.expire(now)
    assert all(fast.counters[r] for r in ("accepted", "duplicate", "stale", "expired"))
    assert sum(fast.counters[r] for r in REJECT_REASONS) > 0
    with pytest.raises(ValueError, match="received_at"):
        fast.ingest([], math.nan)


def test_snapshot_dead_reckons_as_numpy_bit_for_bit() -> None:
    rng = np.random.default_rng(4)
    table = NeighbourTable(0, 1.5)
    stamps = {j: float(rng.uniform(0.0, 2.0)) for j in range(1, 12)}
    table.ingest([_beacon(j, 0, t, rng) for j, t in stamps.items()], 1.0)
    now = 1.2  # some stamps ahead of now (not extrapolated back), some past the TTL
    live = [table.get(j) for j in table.ids() if now - table.get(j).t <= table.ttl]
    pos0 = np.array([info.pos for info in live])
    vel = np.array([info.vel for info in live])
    age = np.array([max(now - info.t, 0.0) for info in live])
    snap = table.snapshot(now)
    assert snap.ids == [info.id for info in live]
    assert snap.pos.tobytes() == (pos0 + vel * age[:, None]).tobytes()
    assert snap.vel.tobytes() == vel.tobytes()
    assert snap.pos.flags.c_contiguous and snap.pos.dtype == np.float64


def test_expire_returns_the_dropped_ids_in_increasing_order() -> None:
    rng = np.random.default_rng(2)
    table = NeighbourTable(0, 1.0)
    table.ingest([_beacon(j, 0, 0.0 if j % 2 else 1.0, rng) for j in (9, 4, 7, 1, 8)], 1.0)
    assert table.expire(1.5) == [1, 7, 9]
    assert table.ids() == [4, 8] and table.counters["expired"] == 3


def test_count_leavers_equals_numpy_on_and_near_the_circle() -> None:
    rng = np.random.default_rng(8)
    l_r = 8.0
    for _ in range(200):
        m = int(rng.integers(1, 12))
        own = rng.uniform(-5, 5, 2)
        angle = rng.uniform(0, 2 * np.pi, m)
        # offsets on the circle, and a few ulps to 1e-8 inside or outside it
        scale = 1.0 + rng.choice([0.0, 1e-16, -1e-16, 4e-16, -4e-16, 1e-9, -1e-9, 1e-8], m)
        vel = rng.uniform(-2, 2, (m, 2))
        ahead = own + (l_r * scale)[:, None] * np.column_stack((np.cos(angle), np.sin(angle)))
        pos = ahead - vel * 0.5
        expected = int(np.count_nonzero(_leavers(own, pos, vel, l_r, 0.5)))
        assert count_leavers(own, pos, vel, l_r, 0.5) == expected
    assert count_leavers(np.zeros(2), np.array([[l_r, 0.0]]), np.zeros((1, 2)), l_r, 0.5) == 0


def test_checked_messages_equal_the_constructor_and_keep_its_checks() -> None:
    fields = {
        "id": 3, "k": 7, "u": (0.01, -0.02), "beacon_seq": -1, "lmst": (1, 5), "tx_radius": 2.0,
        "solve_ms": 0.1, "slack_active": False, "status": "nominal", "gain": 1.0,
        "net_change": 0.25,
    }  # fmt: skip
    assert _checked(Command, **fields) == Command(**fields)
    assert _checked(Command, **{**fields, "lmst": [5, 1]}).lmst == (1, 5)  # normalised
    for bad in ({"u": (math.nan, 0.0)}, {"gain": 1.5}, {"net_change": math.inf}, {"lmst": (3,)}):
        with pytest.raises(MessageError):
            _checked(Command, **{**fields, **bad})
    beacon = {
        "id": 2, "seq": 0, "t": 1.0, "pos": (0.0, 1.0), "vel": (0.0, 0.0), "range": 8.0,
        "radius": 0.1, "v_max": 2.0, "a_max": 0.5, "lmst": (),
    }  # fmt: skip
    assert _checked(Beacon, **beacon) == Beacon(**beacon)
    with pytest.raises(MessageError):
        _checked(Beacon, **{**beacon, "pos": (math.nan, 0.0)})
