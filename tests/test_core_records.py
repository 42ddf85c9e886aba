"""A world that accounts for each tick after the next one is out (the sim loop of
world/runtime.py) keeps the same records, in the same order, as one that accounts at once."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from deploy.config import config_from_dict, resolve
from protocol.messages import Beacon, Command
from world.core import WorldCore, setup_from_config
from world.recorder import EventLog
from world.tick import TickRecord

SCENARIO = {
    "world": {"robots": 4, "area": [4.0, 4.0], "seed": 3, "duration": 1.0, "v_init": [0.1, 0.3]},
    "events": [{"type": "kill", "t": 0.3, "robot": 2}, {"type": "restart", "t": 0.6, "robot": 2}],
}


def _run(tmp: Path, defer: bool) -> tuple[WorldCore, list[tuple[str, Any]], dict]:
    """Ticks with every live robot beaconing and accelerating; ``defer``: the core
    accounts for a tick only after the next one is observed, as WorldRuntime does."""
    cfg = resolve(config_from_dict(SCENARIO, name="records"))
    log = EventLog(tmp / f"events-{defer}.jsonl")
    core = WorldCore(setup_from_config(cfg), log)
    core.defer_records = defer
    order: list[tuple[str, Any]] = []
    # The ticks' records and the events' lines, in the order they reach a recording.
    core.sinks.append(lambda rec: order.append(("tick", rec.k)))
    log.set_mirror(lambda t, kind, fields: order.append((kind, round(t, 9))))
    while not core.done:
        observed = core.observe()
        if defer:
            core.flush_records()
        for i in observed:
            p, v = core.pos[i], core.vel[i]
            core.submit_beacon(
                Beacon(id=i, seq=core.k, t=core.t, pos=(p[0], p[1]), vel=(v[0], v[1]),
                       range=8.0, radius=0.1, v_max=2.0, a_max=0.1)
            )  # fmt: skip
            core.submit_command(
                Command(id=i, k=core.k, u=(0.05 * (i - 1.5), 0.02), lmst=((i + 1) % 4,))
            )
        core.advance()
    core.finish()
    summary = core.summary(wall_s=0.0)
    log.close()
    return core, order, summary


def test_deferred_accounting_keeps_every_record_and_its_order(tmp_path: Path) -> None:
    now, order_now, summary_now = _run(tmp_path, defer=False)
    later, order_later, summary_later = _run(tmp_path, defer=True)
    assert order_later == order_now
    ticks = [k for kind, k in order_now if kind == "tick"]
    assert ticks == list(range(now.setup.ticks + 1))  # every tick, then the final sample
    # A line of an event at t comes after the records of the ticks before t.
    kill = order_now.index(("event", 0.3))
    assert order_now[kill - 1] == ("tick", 2) and order_now[kill + 1] == ("tick", 3)
    assert summary_later == summary_now
    now.record.recorder.save(tmp_path / "now.npz")
    later.record.recorder.save(tmp_path / "later.npz")
    with np.load(tmp_path / "now.npz") as a, np.load(tmp_path / "later.npz") as b:
        assert sorted(a.files) == sorted(b.files) and "pos" in a.files
        for name in a.files:
            assert np.array_equal(a[name], b[name]), name


def test_the_record_is_complete_whenever_it_is_read(tmp_path: Path) -> None:
    cfg = resolve(config_from_dict(SCENARIO, name="records"))
    core = WorldCore(setup_from_config(cfg))
    core.defer_records = True
    seen: list[TickRecord] = []
    core.sinks.append(seen.append)
    for _ in range(2):
        observed = core.observe()
        core.flush_records()
        for i in observed:
            core.submit_command(Command(id=i, k=core.k, u=(0.0, 0.0)))
        core.advance()
    assert [rec.k for rec in seen] == [0]  # tick 1 waits for the next tick's flush...
    assert core.record.last is not None and core.record.last.k == 1  # ...or a reader
    assert [rec.k for rec in seen] == [0, 1]
