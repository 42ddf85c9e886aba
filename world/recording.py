"""The streamed record of a run: ``recording.mcap``, written while the world runs, and
the same channels served live over the Foxglove WebSocket protocol (``--live``).

The world hands every :class:`world.tick.TickRecord` to :meth:`Recording.on_tick` (one
of ``WorldCore.sinks``) and every event-log line to :meth:`Recording.on_event` (the
``mirror`` of :class:`world.recorder.EventLog`); :meth:`Recording.close` adds the
world's metrics.json dict. The file is an MCAP written by the foxglove-sdk writer on a
context of its own (it never mixes with another sink's channels), and it is flushed
(the open chunk finished and written to the OS) on the first tick and then at least
every ``flush_period_s`` of wall time by a small background thread, so a world that
dies or is SIGKILLed leaves a file that `mcap`'s stream reader reads up to the last
flush. `swarm report` (deploy/report.py) rebuilds metrics.json, trajectory.npz and the
figures from it alone. Such a file has no footer and ends inside an open chunk (its
length the writer's placeholder, 2^64 − 1): mcap's ``make_reader(f).iter_messages()``
(mcap 1.6) raises reading the summary at the end and yields nothing; read it record by
record, as deploy.report.read_recording does, with ``mcap.stream_reader.StreamReader(f,
record_size_limit=<file size>)`` or ``NonSeekingReader(f, record_size_limit=<file
size>).iter_messages(log_time_order=False)`` (the messages are in log-time order as
written), stopping at the error the open chunk raises.

With ``live_port`` the recording also starts foxglove-sdk's WebSocket server on
127.0.0.1 on the same context: a Foxglove client sees every channel below while the run
goes on, and the server's clock follows the simulated time.

Topics (log_time = simulated time t in ns, round(t·1e9); JSON schemas are titled
``lmst_swarm.*``):

  /swarm/config    JSON {"config_json": str}: the resolved configuration, once at t = 0
  /swarm/tick      JSON lmst_swarm.TickRecord: every field of one TickRecord, bit exact —
                   pos, vel, u (N, 2), obs_pos, obs_vel (M, 2) as base64 of little-endian
                   float64 bytes; alive (N,) booleans; logical[i] = sorted LN_i; beacon
                   counters, deadline_misses, power_ratio, commands (CommandStats), final;
                   plus wall_s, the wall time since the recording opened (not a TickRecord
                   field: it dates a run that ends without a summary)
  /swarm/counters  JSON lmst_swarm.TickCounters, per step (not the final sample), for
                   plots: beacons sent / in range / delivered / lost and the loss rate,
                   deadline misses, live robots, QP solves, slack, fail-safe commands,
                   transmit power ratio
  /swarm/metrics   JSON lmst_swarm.TickMetrics, every tick: velocity spread, the gap now
                   and the smallest so far, contacts now and contact events so far (the
                   rule of metrics.json), pairs outside X^S, physical / LMST connected,
                   link counts and degrees, live, blacked-out robots, active partitions
  /swarm/events    JSON lmst_swarm.Event: the events.jsonl objects {"t", "kind", **fields}
  /swarm/log       foxglove.Log: the same events as log lines (name = kind)
  /swarm/scene...  foxglove.SceneUpdate per tick, frame "world" (z up, the plane z = 0),
                   one topic per layer so that each can be switched off in Foxglove:
    /swarm/scene              robot/<i> (a disc of radius s_i coloured by id, grey once
                              failed, and a velocity arrow ‖v_i‖·1 s long), obstacle/<j>
    /swarm/scene/lmst         lmst/two_way (solid: j ∈ LN_i and i ∈ LN_j), lmst/one_way
                              (dashed: j ∈ LN_i, i ∉ LN_j)
    /swarm/scene/physical     physical (live pairs within min(l_i, l_j))
    /swarm/scene/comm_range   range/comm: a disc of radius l^R_i per live robot
    /swarm/scene/sense_range  range/sense: a disc of radius l^s_i per live robot
    /swarm/scene/safety       contact/<i>-<j>, contact/<i>-obstacle/<o> (touching now,
                              red), unsafe/<i>-<j>, unsafe/<i>-obstacle/<o> (outside X^S
                              and not touching, orange)
    /swarm/scene/radio        blackout/<k> (a region blackout in force), blacked_out/<i>
                              (a live robot whose radio a blackout silences),
                              partition/<p>/<g> (the robots of group g of partition p)
  /swarm/robots    foxglove.PointCloud per tick: every robot as a point (x, y, z float32,
                   red, green, blue, alpha uint8: its colour), for viewers that draw no
                   SceneUpdate (Rerun shows it as Points3D)
  /swarm/summary   JSON {"metrics": {...}}: the world's metrics.json dict, once at the end
                   of a run that completed

Base64 rather than JSON numbers for the arrays: at N = 30 it is 13× faster to encode
(7 µs against 97 µs for pos, vel and u) and half the size, and exact by construction.
Per tick the analysis is numpy over one cKDTree pair query; the regular scene layers are
protobuf encoded from numpy columns (~0.3 µs of Python per robot), the sparse ones
(contacts, unsafe pairs, outages) foxglove.messages objects (~5 µs per drawn entity).
docs/world.md ("Recording") has the measured overhead: ~0.76 ms a tick at N = 30.
"""

from __future__ import annotations

import colorsys
import itertools
import json
import logging
import math
import struct
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import foxglove
import numpy as np
from foxglove.channels import LogChannel, PointCloudChannel
from foxglove.mcap import MCAPCompression, MCAPWriteOptions
from foxglove.messages import (
    Color,
    CubePrimitive,
    CylinderPrimitive,
    LinePrimitive,
    LinePrimitiveLineType,
    Log,
    LogLevel,
    PackedElementField,
    PackedElementFieldNumericType,
    Point3,
    PointCloud,
    Pose,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    Timestamp,
    Vector3,
)
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from world.analysis import is_connected, velocity_spread
from world.events import Blackout, EventSchedule, Partition
from world.initial import pairs_inside, unsafe_reach
from world.metrics import MetricsAccumulator
from world.recorder import EventLog, plain_data
from world.tick import TickRecord, accumulator_for, feed, tick_to_plain

log = logging.getLogger("swarm.recording")

if TYPE_CHECKING:
    from world.core import WorldCore, WorldSetup

__all__ = [
    "LIVE_HOST",
    "RECORDING_NAME",
    "SCENE_TOPICS",
    "TOPICS",
    "Recording",
    "TickAnalysis",
    "TickView",
    "attach_recording",
    "dashes",
    "lmst_links",
    "physical_pairs",
]

RECORDING_NAME = "recording.mcap"

#: The live view listens on loopback only.
LIVE_HOST = "127.0.0.1"

#: Topic of each channel, by role.
TOPICS = {
    "config": "/swarm/config",
    "tick": "/swarm/tick",
    "counters": "/swarm/counters",
    "metrics": "/swarm/metrics",
    "events": "/swarm/events",
    "log": "/swarm/log",
    "scene": "/swarm/scene",
    "lmst": "/swarm/scene/lmst",
    "physical": "/swarm/scene/physical",
    "comm_range": "/swarm/scene/comm_range",
    "sense_range": "/swarm/scene/sense_range",
    "safety": "/swarm/scene/safety",
    "radio": "/swarm/scene/radio",
    "robots": "/swarm/robots",
    "summary": "/swarm/summary",
}

#: The roles of the foxglove.SceneUpdate topics, in drawing order.
SCENE_TOPICS = ("scene", "lmst", "physical", "comm_range", "sense_range", "safety", "radio")

_F64 = {"type": "string", "contentEncoding": "base64", "description": "little-endian float64"}
_TICK_SCHEMA = {
    "title": "lmst_swarm.TickRecord",
    "type": "object",
    "description": "world/tick.py TickRecord: tick k at time t (s); SI units, navigation frame",
    "properties": {
        "k": {"type": "integer"},
        "t": {"type": "number", "description": "s"},
        "final": {"type": "boolean"},
        "wall_s": {"type": "number", "description": "wall time since the recording opened, s"},
        "pos": {**_F64, "description": "(N, 2) m, little-endian float64"},
        "vel": {**_F64, "description": "(N, 2) m/s, little-endian float64"},
        "u": {**_F64, "description": "(N, 2) m/s², little-endian float64"},
        "obs_pos": {**_F64, "description": "(M, 2) m, little-endian float64"},
        "obs_vel": {**_F64, "description": "(M, 2) m/s, little-endian float64"},
        "alive": {"type": "array", "items": {"type": "boolean"}},
        "logical": {
            "type": "array",
            "items": {"type": "array", "items": {"type": "integer"}},
            "description": "logical[i]: LN_i as robot i last reported it, sorted",
        },
        "beacons_sent": {"type": "integer"},
        "beacons_in_range": {"type": "integer"},
        "beacons_delivered": {"type": "integer"},
        "beacons_lost": {"type": "integer"},
        "deadline_misses": {"type": "integer"},
        "failed_for_miss": {
            "type": "integer",
            "description": "robots failed at this tick for missing its deadline",
        },
        "sensed_truncated": {"type": "integer"},
        "power_ratio": {"type": ["number", "null"]},
        "commands": {
            "type": "object",
            "properties": {
                "applied": {"type": "integer"},
                "solve_ms": {"type": "array", "items": {"type": "number"}},
                "slack_active": {"type": "integer"},
                "nominal": {"type": "integer"},
                "fail_safe": {"type": "integer"},
                "net_change_sum": {"type": "number"},
            },
        },
    },
}
_INT = {"type": "integer"}
_OPT_NUM = {"type": ["number", "null"]}
_COUNTERS_SCHEMA = {
    "title": "lmst_swarm.TickCounters",
    "type": "object",
    "properties": {
        "k": _INT,
        "t": {"type": "number"},
        "beacons_sent": _INT,
        "beacons_in_range": _INT,
        "beacons_delivered": _INT,
        "beacons_lost": _INT,
        "observed_loss_rate": {**_OPT_NUM, "description": "lost / in range this tick"},
        "deadline_misses": _INT,
        "sensed_truncated": _INT,
        "alive": _INT,
        "qp_solves": _INT,
        "qp_slack_active": _INT,
        "qp_fail_safe": _INT,
        "transmit_power_ratio": _OPT_NUM,
    },
}


def _described(kind: dict[str, Any], text: str) -> dict[str, Any]:
    return {**kind, "description": text}


_METRICS_SCHEMA = {
    "title": "lmst_swarm.TickMetrics",
    "type": "object",
    "description": "headline metrics of one tick (SI units; docs/world.md, Recording)",
    "properties": {
        "k": _INT,
        "t": {"type": "number"},
        "final": {"type": "boolean"},
        "velocity_spread": _described(
            _OPT_NUM, "max ‖v_i − v̄‖ over live robots, m/s (null without any)"
        ),
        "min_gap": _described(_OPT_NUM, "min ‖r_ij‖ − s_i − s_j over all pairs at t, m"),
        "min_separation": _described(
            _OPT_NUM, "smallest gap so far over whole steps (metrics.json min_separation_m), m"
        ),
        "contacts": _described(_INT, "pairs touching at t (robot–robot and robot–obstacle)"),
        "collisions": _described(_INT, "contact events so far (metrics.json collisions)"),
        "unsafe_pairs": _described(_INT, "pairs outside X^S at t, contacts included"),
        "physical_connected": _described(_INT, "1 if the live robots' physical graph is"),
        "lmst_connected": _described(_INT, "1 if the live robots' logical graph is"),
        "physical_links": _INT,
        "lmst_links": _described(_INT, "undirected logical links between live robots"),
        "lmst_one_way": _described(_INT, "of which j ∈ LN_i but i ∉ LN_j"),
        "mean_physical_degree": _OPT_NUM,
        "mean_logical_degree": _described(_OPT_NUM, "mean |LN_i| over live robots"),
        "max_logical_degree": _INT,
        "alive": _INT,
        "blacked_out": _described(_INT, "live robots whose radio a blackout silences"),
        "partitions": _described(_INT, "partitions in force"),
    },
}
_EVENT_SCHEMA = {
    "title": "lmst_swarm.Event",
    "type": "object",
    "description": "one events.jsonl line",
    "properties": {"t": {"type": "number"}, "kind": {"type": "string"}},
}
_CONFIG_SCHEMA = {
    "title": "lmst_swarm.Config",
    "type": "object",
    "properties": {"config_json": {"type": "string", "description": "config.json, verbatim"}},
}
_SUMMARY_SCHEMA = {
    "title": "lmst_swarm.Summary",
    "type": "object",
    "properties": {"metrics": {"type": "object", "description": "metrics.json"}},
}


def _ns(t: float) -> int:
    return round(t * 1e9)


def _dumps(obj: dict[str, Any]) -> bytes:
    # Python's float repr round-trips; NaN would be written as NaN (json's default) rather
    # than lose a value, though no recorded scalar is expected to be non-finite.
    return json.dumps(obj, separators=(",", ":")).encode("utf-8")


def _finite_or_none(x: float) -> float | None:
    return x if math.isfinite(x) else None


def tick_message(rec: TickRecord, wall_s: float) -> dict[str, Any]:
    """The /swarm/tick message of ``rec``: every field (world.tick.tick_to_plain) and the
    wall time since the recording opened (deploy/report.py decodes it)."""
    return {**tick_to_plain(rec), "wall_s": wall_s}


# --------------------------------------------------------------------------- pairs

_NO_PAIRS = np.zeros((0, 2), dtype=np.int64)


#: From this many rows on, one sort of integer keys beats np.lexsort on the two columns
#: (measured: 7 000 pairs 650 -> 70 µs; 140 pairs 5 -> 7 µs, so lexsort below).
_KEY_SORT_MIN_ROWS = 512


def _sorted_rows(pairs: NDArray[np.int64]) -> NDArray[np.int64]:
    """The rows of ``pairs`` (non-negative ints) in lexicographic order."""
    if pairs.shape[0] < _KEY_SORT_MIN_ROWS:
        return pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))] if pairs.shape[0] > 1 else pairs
    # Row (a, b) as the key a·w + b (w > every b): the keys sort as the rows do.
    width = int(pairs[:, 1].max()) + 1
    key = pairs[:, 0] * width + pairs[:, 1]
    key.sort()
    return np.stack(np.divmod(key, width), axis=1)


def physical_pairs(
    pos: NDArray[np.float64],
    comm_range: NDArray[np.float64],
    alive: NDArray[np.bool_],
    tree: cKDTree | None = None,
) -> NDArray[np.int64]:
    """Live pairs (a, b), a < b, with ‖r_a − r_b‖ ≤ min(l_a, l_b), sorted; pos (N, 2) m ->
    (E, 2). ``tree``: a cKDTree over ``pos`` to share."""
    if pos.shape[0] < 2:
        return _NO_PAIRS
    tree = cKDTree(pos) if tree is None else tree
    pairs = tree.query_pairs(float(comm_range.max()), output_type="ndarray")
    pairs = pairs.astype(np.int64).reshape(-1, 2)
    a, b = pairs[:, 0], pairs[:, 1]
    d = np.hypot(*(pos[a] - pos[b]).T)
    keep = (d <= np.minimum(comm_range[a], comm_range[b])) & alive[a] & alive[b]
    return _sorted_rows(pairs[keep])


def lmst_links(
    logical: Sequence[frozenset[int] | set[int]], n: int
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """The logical links of LN_0..LN_{n-1}: (two_way (E, 2) rows {a < b} with b ∈ LN_a and
    a ∈ LN_b, one_way (E', 2) rows (i, j) with j ∈ LN_i and i ∉ LN_j), both sorted."""
    two_way: list[tuple[int, int]] = []
    one_way: list[tuple[int, int]] = []
    for i in range(n):
        for j in logical[i]:
            if j == i:
                continue
            if i in logical[j]:
                if i < j:
                    two_way.append((i, j))
            else:
                one_way.append((i, j))
    return (
        np.array(sorted(two_way), dtype=np.int64).reshape(-1, 2),
        np.array(sorted(one_way), dtype=np.int64).reshape(-1, 2),
    )


def dashes(
    start: NDArray[np.float64], end: NDArray[np.float64], dash: float, gap: float
) -> NDArray[np.float64]:
    """Dashed segments from each ``start`` row towards its ``end`` row ((E, 2) m) as
    (2D, 2) points, two per dash: dashes ``dash`` m long, ``gap`` m apart, the first at
    the start; a segment shorter than a dash is drawn whole."""
    length = np.hypot(*(end - start).T)
    count = np.maximum(np.ceil(length / (dash + gap)), 1).astype(np.int64)
    link = np.repeat(np.arange(length.size), count)
    first = np.cumsum(count) - count  # index of each link's first dash
    k = np.arange(link.size) - first[link]  # dash number within its link
    safe = np.where(length > 0.0, length, 1.0)[link]
    s0 = np.minimum(k * (dash + gap) / safe, 1.0)
    s1 = np.minimum((k * (dash + gap) + dash) / safe, 1.0)
    d = (end - start)[link]
    p0 = start[link] + s0[:, None] * d
    p1 = start[link] + s1[:, None] * d
    return np.stack([p0, p1], axis=1).reshape(-1, 2)


# --------------------------------------------------------------------------- one tick


@dataclass(frozen=True)
class TickView:
    """What one tick shows, derived from its TickRecord (ids index robots, ``o`` obstacles).

    physical (E, 2): live pairs within both ranges; lmst_two_way (E, 2) {a < b} and
    lmst_one_way (E, 2) (i, j ∈ LN_i, i ∉ LN_j); contacts (C, 2) robot pairs and
    obstacle_contacts (C, 2) (i, o) with ‖r‖ < s + s now; unsafe (U, 2) and
    obstacle_unsafe (U, 2): pairs outside X^S now that do not touch; min_gap: min
    ‖r‖ − s − s over every pair now, m (inf: no pair); spread: max ‖v_i − v̄‖ over live
    robots, m/s (NaN: none live); blackouts: (k, region) of the region blackouts in
    force; blacked_out: live robots whose radio a blackout silences now; partitions: (p,
    group label of every robot, −1 unlisted) of the partitions in force.
    """

    physical: NDArray[np.int64]
    lmst_two_way: NDArray[np.int64]
    lmst_one_way: NDArray[np.int64]
    contacts: NDArray[np.int64]
    obstacle_contacts: NDArray[np.int64]
    unsafe: NDArray[np.int64]
    obstacle_unsafe: NDArray[np.int64]
    min_gap: float
    spread: float
    blackouts: tuple[tuple[int, tuple[float, float, float, float]], ...]
    blacked_out: NDArray[np.int64]
    partitions: tuple[tuple[int, NDArray[np.int64]], ...]


class _RadioEvents:
    """The schedule's blackouts and partitions in force at t, live injections included
    (re-read whenever the schedule grows)."""

    def __init__(self, schedule: EventSchedule) -> None:
        self._schedule = schedule
        self._seen = -1
        self._blackouts: list[tuple[int, Blackout]] = []
        self._partitions: list[tuple[int, Partition]] = []

    def _refresh(self) -> None:
        if len(self._schedule) == self._seen:
            return
        events = self._schedule.events
        self._seen = len(events)
        self._blackouts = list(enumerate(e for e in events if isinstance(e, Blackout)))
        self._partitions = list(enumerate(e for e in events if isinstance(e, Partition)))

    def at(
        self, t: float, pos: NDArray[np.float64], alive: NDArray[np.bool_]
    ) -> tuple[
        tuple[tuple[int, tuple[float, float, float, float]], ...],
        NDArray[np.int64],
        tuple[tuple[int, NDArray[np.int64]], ...],
    ]:
        """(region blackouts in force, blacked-out live robots, partitions in force)."""
        self._refresh()
        active = [(k, b) for k, b in self._blackouts if b.active(t)]
        regions = tuple((k, b.region) for k, b in active if b.region is not None)
        silenced = _NO_PAIRS[:, 0]
        if active:
            # The channel's own rule at this tick (WorldCore._transmit), less the dead.
            silenced = np.flatnonzero(self._schedule.blocked(t, pos) & alive).astype(np.int64)
        n = pos.shape[0]
        parts = tuple((p, part.labels(n)) for p, part in self._partitions if part.active(t))
        return regions, silenced, parts


class TickAnalysis:
    """Derives each tick's :class:`TickView` and its /swarm/metrics message.

    Feed every tick in order (:meth:`view`, then :meth:`metrics` with that view): the
    contact events and the smallest gap are running values. Pure numpy and scipy over
    the setup's limits and the run's event schedule; nothing is drawn here. One pair
    query per tick (cKDTree, out to max(l^R, the reach of X^S)) serves contacts, the
    physical graph, the smallest gap and the safety region.
    """

    def __init__(
        self,
        setup: WorldSetup,
        events: EventSchedule | None = None,
        running: MetricsAccumulator | None = None,
    ) -> None:
        """``running``: the world's own accumulator (fed before each tick reaches the
        recording), whose collisions and smallest gap so far /swarm/metrics shows;
        without it this analysis feeds an accumulator of its own: one rule either way."""
        self._n = setup.n
        self._s = np.asarray(setup.radius, dtype=np.float64)
        self._comm = np.asarray(setup.comm_range, dtype=np.float64)
        self._a_max = np.asarray(setup.a_max, dtype=np.float64)
        self._v_max = np.asarray(setup.v_max, dtype=np.float64)
        self._orad = np.asarray(setup.obstacle_radius, dtype=np.float64).reshape(-1)
        self._s_max = float(self._s.max())
        self._o_max = float(self._orad.max()) if self._orad.size else 0.0
        top, a_min = float(self._v_max.max()), float(self._a_max.min())
        # Farther than these no pair can be outside X^S (world/initial.py unsafe_reach);
        # obstacles keep their velocity, so their reach is fixed too.
        reach = unsafe_reach(top, top, a_min, 2.0 * self._s_max)
        self._r_pairs = max(reach, float(self._comm.max()), 2.0 * self._s_max)
        ospeed = np.hypot(*np.asarray(setup.obstacle_vel, dtype=np.float64).reshape(-1, 2).T)
        oreach = (
            unsafe_reach(top, float(ospeed.max()), a_min, self._s_max + self._o_max)
            if ospeed.size
            else 0.0
        )
        self._r_obst = max(oreach, self._s_max + self._o_max)
        self._uniform_radius = bool(self._s.min() == self._s.max())
        self._uniform_range = bool(self._comm.min() == self._comm.max())
        self._radio = _RadioEvents(setup.events if events is None else events)
        self._feeds = running is None
        self._running = accumulator_for(setup) if running is None else running

    def view(self, rec: TickRecord) -> TickView:
        pos = np.asarray(rec.pos, dtype=np.float64)
        vel = np.asarray(rec.vel, dtype=np.float64)
        alive = np.asarray(rec.alive, dtype=bool)
        s = self._s
        all_alive = bool(alive.all())
        tree = cKDTree(pos)
        pairs = _sorted_rows(
            tree.query_pairs(self._r_pairs, output_type="ndarray").astype(np.int64).reshape(-1, 2)
        )
        a, b = pairs[:, 0], pairs[:, 1]
        d = np.hypot(*(pos[b] - pos[a]).T)
        # Identical robots (the usual case) need no per-pair radii or ranges.
        gap = d - (2.0 * self._s_max if self._uniform_radius else s[a] + s[b])
        touching = gap < 0.0
        outside = self._outside_robots(pos, vel, a, b, d)
        min_gap = self._robot_gap(pos, tree, gap)
        contacts = pairs[touching]
        ocontacts, ounsafe, ogap = self._obstacles(rec, pos, vel, tree)
        min_gap = min(min_gap, ogap)
        if self._feeds:
            feed(self._running, rec, tree)
        two_way, one_way = lmst_links(rec.logical, self._n)
        regions, silenced, parts = self._radio.at(float(rec.t), pos, alive)
        return TickView(
            physical=pairs[(d <= self._pair_range(a, b)) & (all_alive or alive[a] & alive[b])],
            lmst_two_way=two_way,
            lmst_one_way=one_way,
            contacts=contacts,
            obstacle_contacts=ocontacts,
            unsafe=pairs[outside & ~touching],
            obstacle_unsafe=ounsafe,
            min_gap=min_gap,
            spread=velocity_spread(vel, alive),
            blackouts=regions,
            blacked_out=silenced,
            partitions=parts,
        )

    def metrics(self, rec: TickRecord, view: TickView) -> dict[str, Any]:
        """The /swarm/metrics message of ``rec`` (``view``: its :meth:`view`)."""
        n = self._n
        alive = np.asarray(rec.alive, dtype=bool)
        n_alive = int(np.count_nonzero(alive))
        # A one-way link's reverse is in no LN_j, so two-way and one-way rows are each
        # undirected link once.
        lmst = np.concatenate([view.lmst_two_way, view.lmst_one_way])
        live_links = alive[lmst[:, 0]] & alive[lmst[:, 1]]
        one = view.lmst_one_way
        live_one_way = alive[one[:, 0]] & alive[one[:, 1]]
        degrees = np.fromiter(map(len, rec.logical), dtype=np.int64, count=n)[alive]
        touching = view.contacts.shape[0] + view.obstacle_contacts.shape[0]
        lmst_ok = is_connected(n, alive, lmst)
        return {
            "k": int(rec.k),
            "t": float(rec.t),
            "final": bool(rec.final),
            "velocity_spread": _finite_or_none(view.spread),
            "min_gap": _finite_or_none(view.min_gap),
            "min_separation": _finite_or_none(self._running.min_separation_m),
            "contacts": touching,
            "collisions": self._running.collisions,
            "unsafe_pairs": touching + view.unsafe.shape[0] + view.obstacle_unsafe.shape[0],
            "physical_connected": int(self._physical_connected(rec, alive, view, lmst_ok)),
            "lmst_connected": int(lmst_ok),
            "physical_links": int(view.physical.shape[0]),
            "lmst_links": int(np.count_nonzero(live_links)),
            "lmst_one_way": int(np.count_nonzero(live_one_way)),
            "mean_physical_degree": 2.0 * view.physical.shape[0] / n_alive if n_alive else None,
            "mean_logical_degree": float(degrees.mean()) if n_alive else None,
            "max_logical_degree": int(degrees.max()) if n_alive else 0,
            "alive": n_alive,
            "blacked_out": int(view.blacked_out.size),
            "partitions": len(view.partitions),
        }

    # --- pieces ---------------------------------------------------------------------
    def _physical_connected(
        self, rec: TickRecord, alive: NDArray[np.bool_], view: TickView, lmst_ok: bool
    ) -> bool:
        """Whether the live robots' physical graph is connected. A connected logical graph
        whose live links are all physical links now spans it: then no search is needed."""
        if lmst_ok:
            links = np.concatenate([view.lmst_two_way, view.lmst_one_way])
            a, b = links[:, 0], links[:, 1]
            live = alive[a] & alive[b]
            a, b = a[live], b[live]
            pos = np.asarray(rec.pos, dtype=np.float64)
            if bool(np.all(np.hypot(*(pos[b] - pos[a]).T) <= self._pair_range(a, b))):
                return True
        return is_connected(self._n, alive, view.physical)

    def _pair_range(self, a: NDArray[np.int64], b: NDArray[np.int64]) -> Any:
        """min(l_a, l_b) of each pair (a scalar when every l^R is the same), m."""
        if self._uniform_range:
            return float(self._comm[0])
        return np.minimum(self._comm[a], self._comm[b])

    def _outside_robots(
        self,
        pos: NDArray[np.float64],
        vel: NDArray[np.float64],
        a: NDArray[np.int64],
        b: NDArray[np.int64],
        dist: NDArray[np.float64],
    ) -> NDArray[np.bool_]:
        """Robot pairs (a, b) outside X^S: the pair's view with min(a_max) and eq. 9 with
        v_max_a + v_max_b (world/initial.py). A pair can only be outside when it is nearer
        than the head-on safe distance at its relative speed (eq. 11: Δr^S(θ) ≤ Δr^C,
        which grows with l and 1/a_max, so the largest l and the smallest a_max bound it
        for every pair) or faster than eq. 9 allows; only those are tested exactly."""
        out = np.zeros(dist.shape, dtype=bool)
        if not dist.size:
            return out
        speed = np.hypot(*(vel[a] - vel[b]).T)
        l_max, a_min = 2.0 * self._s_max, float(self._a_max.min())
        reach = np.sqrt(l_max * l_max + 2.0 * l_max * speed * speed / a_min)
        near = np.flatnonzero(
            (dist < reach * (1.0 + 1e-9) + 1e-9) | (speed > 2.0 * float(self._v_max.min()))
        )
        if near.size:
            i, j = a[near], b[near]
            ok = pairs_inside(
                pos[i],
                vel[i],
                pos[j],
                vel[j],
                self._s[i] + self._s[j],
                np.minimum(self._a_max[i], self._a_max[j]),
                self._v_max[i] + self._v_max[j],
            )
            out[near[~ok]] = True
        return out

    @staticmethod
    def _outside(
        p_i: NDArray[np.float64],
        v_i: NDArray[np.float64],
        p_j: NDArray[np.float64],
        v_j: NDArray[np.float64],
        dist: NDArray[np.float64],
        l: NDArray[np.float64],  # noqa: E741 (SPEC name)
        a_max: NDArray[np.float64],
        v_rel_max: NDArray[np.float64],
    ) -> NDArray[np.bool_]:
        """Pairs outside X^S (eq. 10, world/initial.py pairs_inside). Only a pair nearer
        than the head-on safe distance at its own relative speed (eq. 11; Δr^S(θ) ≤ Δr^C)
        or faster than eq. 9 allows can be outside, so only those are tested."""
        out = np.zeros(dist.shape, dtype=bool)
        if not dist.size:
            return out
        speed = np.hypot(*(v_i - v_j).T)
        # Eq. 11 (agents.safety.head_on_safe_distance, here without its input checks,
        # which cost more than the formula): sqrt(l² + 2 l v² / a_max).
        reach = np.sqrt(l * l + 2.0 * l * speed * speed / a_max)
        near = (dist < reach * (1.0 + 1e-9) + 1e-9) | (speed > v_rel_max)
        if near.any():
            out[near] = ~pairs_inside(
                p_i[near], v_i[near], p_j[near], v_j[near], l[near], a_max[near], v_rel_max[near]
            )
        return out

    def _robot_gap(
        self, pos: NDArray[np.float64], tree: cKDTree, gap: NDArray[np.float64]
    ) -> float:
        """Exact min over robot pairs of ‖r_ab‖ − s_a − s_b now, from the near pairs' gaps
        when one of them is small enough, else from each robot's nearest neighbour."""
        if pos.shape[0] < 2:
            return math.inf
        best = float(gap.min()) if gap.size else math.inf
        if best <= self._r_pairs - 2.0 * self._s_max:
            return best  # any pair beyond r_pairs has a larger gap
        s = self._s
        dist, idx = tree.query(pos, k=2)
        bound = float(np.min(dist[:, 1] - s - s[idx[:, 1]]))
        near = tree.query_pairs(bound + 2.0 * self._s_max, output_type="ndarray")
        if near.size:
            a, b = near[:, 0], near[:, 1]
            bound = min(bound, float(np.min(np.hypot(*(pos[b] - pos[a]).T) - s[a] - s[b])))
        return bound

    def _obstacles(
        self,
        rec: TickRecord,
        pos: NDArray[np.float64],
        vel: NDArray[np.float64],
        tree: cKDTree,
    ) -> tuple[NDArray[np.int64], NDArray[np.int64], float]:
        """(robot, obstacle) pairs touching now, pairs outside X^S now and not touching,
        and the smallest robot–obstacle gap now (m)."""
        obs = np.asarray(rec.obs_pos, dtype=np.float64).reshape(-1, 2)
        if not (obs.shape[0] and pos.shape[0]):
            return _NO_PAIRS, _NO_PAIRS, math.inf
        ovel = np.asarray(rec.obs_vel, dtype=np.float64).reshape(-1, 2)
        s, orad = self._s, self._orad
        otree = cKDTree(obs)
        sdm = tree.sparse_distance_matrix(otree, self._r_obst, output_type="ndarray")
        pairs = _sorted_rows(np.stack([sdm["i"], sdm["j"]], axis=1).astype(np.int64))
        i, o = pairs[:, 0], pairs[:, 1]
        d = np.hypot(*(obs[o] - pos[i]).T)
        gap = d - s[i] - orad[o]
        touching = gap < 0.0
        outside = self._outside(
            pos[i],
            vel[i],
            obs[o],
            ovel[o],
            d,
            s[i] + orad[o],
            self._a_max[i],
            self._v_max[i] + np.hypot(*ovel[o].T),
        )
        best = float(gap.min()) if gap.size else math.inf
        if best > self._r_obst - self._s_max - self._o_max:
            dist, idx = otree.query(pos, k=1)
            best = min(best, float(np.min(dist - s - orad[idx])))
        return pairs[touching], pairs[outside & ~touching], best


def _without(pairs: NDArray[np.int64], drop: NDArray[np.int64]) -> NDArray[np.int64]:
    """The rows of ``pairs`` that are not rows of ``drop``."""
    if not (pairs.size and drop.size):
        return pairs
    gone = {tuple(row) for row in drop.tolist()}
    keep = [row not in gone for row in map(tuple, pairs.tolist())]
    return pairs[np.asarray(keep, dtype=bool)]


# --------------------------------------------------------------------------- protobuf
# The regular bulk of the scene (a body, an arrow and two range discs per robot, the
# links' points) is encoded here as foxglove.SceneUpdate protobuf with numpy: one
# fixed-size record per robot from a template, its float64 fields written as columns,
# rather than one pyo3 object per primitive (~5 µs of Python per robot, which at N = 30
# is the recording's whole budget; docs/world.md, "Recording"). Field numbers are those
# of foxglove's schemas (tests/test_recording.py checks them against the descriptor and
# decodes what is written). The sparse layers (contacts, unsafe pairs, radio outages)
# stay foxglove.messages objects.

_F64_WIRE, _LEN_WIRE, _VARINT_WIRE = 1, 2, 0
_LINE_LIST = 2  # foxglove.LinePrimitive.Type.LINE_LIST
_DELETE_ALL = 1  # foxglove.SceneEntityDeletion.Type.ALL
_SMALL_VARINTS = [bytes((x,)) for x in range(0x80)]


def _varint(x: int) -> bytes:
    if x < 0x80:
        return _SMALL_VARINTS[x]
    if x < 0x4000:
        return bytes((x & 0x7F | 0x80, x >> 7))
    out = bytearray()
    while True:
        byte, x = x & 0x7F, x >> 7
        if not x:
            out.append(byte)
            return bytes(out)
        out.append(byte | 0x80)


def _key(field: int, wire: int) -> bytes:
    return _varint(field << 3 | wire)


def _field(field: int, payload: bytes) -> bytes:
    """A length-delimited field (a nested message, a string, packed scalars)."""
    return _key(field, _LEN_WIRE) + _varint(len(payload)) + payload


@dataclass(frozen=True)
class _Pb:
    """Protobuf bytes with named float64 slots: the offset of each slot's 8 bytes."""

    data: bytes = b""
    slots: tuple[tuple[str, int], ...] = ()

    def __add__(self, other: _Pb) -> _Pb:
        shift = len(self.data)
        return _Pb(
            self.data + other.data, self.slots + tuple((k, v + shift) for k, v in other.slots)
        )


def _double(field: int, value: float | str) -> _Pb:
    """A double field: a constant, or a slot named ``value``."""
    key = _key(field, _F64_WIRE)
    if isinstance(value, str):
        return _Pb(key + bytes(8), ((value, len(key)),))
    return _Pb(key + struct.pack("<d", value))


def _nested(field: int, body: _Pb) -> _Pb:
    head = _key(field, _LEN_WIRE) + _varint(len(body.data))
    return _Pb(head) + body


def _xyz(name: str, z: float | str = 0.0) -> _Pb:
    """Vector3 / Point3 {x, y, z} with slots ``name.x``, ``name.y`` (and z if named)."""
    return _double(1, f"{name}.x") + _double(2, f"{name}.y") + _double(3, z)


def _rgba(name: str) -> _Pb:
    return (
        _double(1, f"{name}.r")
        + _double(2, f"{name}.g")
        + _double(3, f"{name}.b")
        + _double(4, f"{name}.a")
    )


def _cylinder(field: int, name: str) -> _Pb:
    """CylinderPrimitive {pose {position, orientation w = 1}, size, scales 1, color}."""
    pose = _nested(1, _xyz(f"{name}.pos", f"{name}.z")) + _nested(2, _double(4, 1.0))
    body = (
        _nested(1, pose)
        + _nested(
            2,
            _double(1, f"{name}.size.x")
            + _double(2, f"{name}.size.y")
            + _double(3, f"{name}.size.z"),
        )
        + _double(3, 1.0)
        + _double(4, 1.0)
        + _nested(5, _rgba(f"{name}.color"))
    )
    return _nested(field, body)


def _arrow(field: int, name: str) -> _Pb:
    """ArrowPrimitive {pose {position, orientation z, w}, lengths, diameters, color}."""
    orientation = _double(3, f"{name}.qz") + _double(4, f"{name}.qw")
    pose = _nested(1, _xyz(f"{name}.pos", f"{name}.z")) + _nested(2, orientation)
    body = (
        _nested(1, pose)
        + _double(2, f"{name}.shaft_length")
        + _double(3, f"{name}.shaft_diameter")
        + _double(4, f"{name}.head_length")
        + _double(5, f"{name}.head_diameter")
        + _nested(6, _rgba(f"{name}.color"))
    )
    return _nested(field, body)


class _Records:
    """``n`` copies of a fixed-size record as an (n, L) uint8 array; :meth:`set` writes a
    named float64 slot of every row (one strided numpy assignment through a structured
    view), :meth:`rows` gives the rows' bytes."""

    def __init__(self, record: _Pb, n: int) -> None:
        self.size = size = len(record.data)
        self._rows = np.tile(np.frombuffer(record.data, dtype=np.uint8), (n, 1))
        names = [name for name, _ in record.slots]
        layout = np.dtype(
            {
                "names": names,
                "formats": ["<f8"] * len(names),
                "offsets": [off for _, off in record.slots],
                "itemsize": size,
            }
        )
        self._fields = self._rows.view(layout).reshape(n)

    def set(self, name: str, values: ArrayLike) -> None:
        self._fields[name] = values

    def set_colour(self, name: str, rgba: ArrayLike) -> None:
        """Slots name.r..name.a from (n, 4) or (4,) values."""
        rgba = np.asarray(rgba, dtype=np.float64)
        for k, c in enumerate("rgba"):
            self._fields[f"{name}.{c}"] = rgba[..., k]

    def rows(self, keep: NDArray[np.bool_] | None = None) -> bytes:
        return (self._rows if keep is None else self._rows[keep]).tobytes()

    @property
    def matrix(self) -> NDArray[np.uint8]:
        """The (n, L) rows themselves."""
        return self._rows


def _timestamp_field(t: float) -> bytes:
    ns = _ns(t)
    sec, nsec = divmod(ns, 1_000_000_000)
    body = (_key(1, _VARINT_WIRE) + _varint(sec) if sec else b"") + (
        _key(2, _VARINT_WIRE) + _varint(nsec) if nsec else b""
    )
    return _field(1, body)


def _entity(stamp: bytes, prefix: bytes, body: bytes) -> bytes:
    """A SceneUpdate.entities field: SceneEntity {timestamp, frame_id + id (``prefix``),
    the primitives (``body``)}."""
    return _field(2, stamp + prefix + body)


class _Entities:
    """One SceneEntity field per row of a :class:`_Records`: {timestamp, names[i], row i}.

    Ids with as many digits make entities of one size, and they are consecutive: each
    such run is one (rows, size) uint8 block whose field header and names are written
    once (per timestamp length); a tick writes the timestamp and the rows into each
    block with two numpy assignments, instead of joining four pieces per row.
    """

    def __init__(self, names: list[bytes], row_size: int) -> None:
        self._names, self._row = names, row_size
        cuts = [i for i in range(1, len(names)) if len(names[i]) != len(names[i - 1])]
        self._runs = list(itertools.pairwise([0, *cuts, len(names)])) if names else []
        #: per timestamp length: (lo, hi, block, offset of the timestamp) of each run
        self._blocks: dict[int, list[tuple[int, int, NDArray[np.uint8], int]]] = {}

    def _layout(self, stamp_len: int) -> list[tuple[int, int, NDArray[np.uint8], int]]:
        out = []
        for lo, hi in self._runs:
            name_len = len(self._names[lo])
            size = stamp_len + name_len + self._row
            head = _key(2, _LEN_WIRE) + _varint(size)
            block = np.zeros((hi - lo, len(head) + size), dtype=np.uint8)
            block[:, : len(head)] = np.frombuffer(head, dtype=np.uint8)
            at = len(head) + stamp_len
            names = np.frombuffer(b"".join(self._names[lo:hi]), dtype=np.uint8)
            block[:, at : at + name_len] = names.reshape(hi - lo, name_len)
            out.append((lo, hi, block, len(head)))
        return out

    def encode(self, stamp: bytes, records: _Records) -> bytes:
        blocks = self._blocks.get(len(stamp))
        if blocks is None:
            blocks = self._blocks[len(stamp)] = self._layout(len(stamp))
        ts = np.frombuffer(stamp, dtype=np.uint8)
        rows = records.matrix
        for lo, hi, block, at in blocks:
            block[:, at : at + ts.size] = ts
            block[:, block.shape[1] - self._row :] = rows[lo:hi]
        return b"".join([block.tobytes() for _, _, block, _ in blocks])


def _encoded(entities: list[SceneEntity]) -> bytes:
    """SceneUpdate.entities fields of foxglove.messages SceneEntity objects."""
    return b"".join(_field(2, e.encode()) for e in entities)


def _names(entity_id: str) -> bytes:
    """SceneEntity frame_id "world" and id fields."""
    return _field(2, b"world") + _field(3, entity_id.encode("utf-8"))


def _colours(colours: Sequence[tuple[float, float, float, float]]) -> NDArray[np.float64]:
    return np.asarray(colours, dtype=np.float64).reshape(-1, 4)


# --------------------------------------------------------------------------- scene


def _id_rgba(i: int, alpha: float = 1.0) -> tuple[float, float, float, float]:
    """A distinct colour per robot id (golden-ratio hues)."""
    r, g, b = colorsys.hsv_to_rgb((i * 0.618033988749895) % 1.0, 0.65, 0.9)
    return (r, g, b, alpha)


def _color(rgba: tuple[float, float, float, float]) -> Color:
    r, g, b, a = rgba
    return Color(r=r, g=g, b=b, a=a)


def _stamp(t: float) -> Timestamp:
    ns = _ns(t)
    return Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)


_CLOUD_POINT = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgba", "u1", (4,))])
_CLOUD_FIELDS = [
    PackedElementField(name=name, offset=offset, type=kind)
    for name, offset, kind in (
        ("x", 0, PackedElementFieldNumericType.Float32),
        ("y", 4, PackedElementFieldNumericType.Float32),
        ("z", 8, PackedElementFieldNumericType.Float32),
        ("red", 12, PackedElementFieldNumericType.Uint8),
        ("green", 13, PackedElementFieldNumericType.Uint8),
        ("blue", 14, PackedElementFieldNumericType.Uint8),
        ("alpha", 15, PackedElementFieldNumericType.Uint8),
    )
]


class _Scene:
    """Builds every scene topic of a tick; static parts made once."""

    DISC_HEIGHT = 0.05  # m, the robots' and obstacles' discs
    ARROW_DIAMETER = 0.04  # m
    HEAD_LENGTH = 0.15  # m
    HEAD_DIAMETER = 0.12  # m
    RANGE_HEIGHT = 0.002  # m, the range discs (drawn through the bodies' middle)
    DASH, GAP = 0.3, 0.2  # m, one-way LMST links
    GREY = (0.55, 0.55, 0.55, 0.6)  # a failed robot
    CONTACT = (0.9, 0.05, 0.05, 0.9)
    UNSAFE = (1.0, 0.55, 0.0, 0.9)

    def __init__(self, setup: WorldSetup) -> None:
        n = self._n = setup.n
        h = self.DISC_HEIGHT
        self._z = z = h / 2
        s = np.asarray(setup.radius, dtype=np.float64)
        self._radius = s.tolist()
        self._live_rgba = _colours([_id_rgba(i) for i in range(n)])
        body = self._body = _Records(_cylinder(10, "body") + _arrow(7, "arrow"), n)
        for name, value in (("body.size.x", 2 * s), ("body.size.y", 2 * s), ("body.size.z", h)):
            body.set(name, value)
        body.set("body.z", z)
        body.set("arrow.z", z)
        body.set("arrow.shaft_diameter", self.ARROW_DIAMETER)
        self._body_entities = _Entities([_names(f"robot/{i}") for i in range(n)], body.size)
        orad = np.asarray(setup.obstacle_radius, dtype=np.float64).reshape(-1)
        obstacle = self._obstacle = _Records(_cylinder(10, "body"), orad.size)
        for name, value in (
            ("body.size.x", 2 * orad),
            ("body.size.y", 2 * orad),
            ("body.size.z", h),
        ):
            obstacle.set(name, value)
        obstacle.set("body.z", z)
        obstacle.set_colour("body.color", np.array([0.3, 0.3, 0.3, 0.9]))
        self._obstacle_entities = _Entities(
            [_names(f"obstacle/{j}") for j in range(orad.size)], obstacle.size
        )
        #: the arrows' heads and the bodies' colours as last written
        self._moving: NDArray[np.bool_] | None = None
        self._alive: NDArray[np.bool_] | None = None
        self._ranges = {}
        for role, radius, rgba in (
            ("comm_range", setup.comm_range, _colours([_id_rgba(i, 0.05) for i in range(n)])),
            ("sense_range", setup.sense_range, np.array([0.5, 0.5, 0.5, 0.03])),
        ):
            disc = _Records(_cylinder(10, "disc"), n)
            r = np.asarray(radius, dtype=np.float64)
            for name, value in (("disc.size.x", 2 * r), ("disc.size.y", 2 * r)):
                disc.set(name, value)
            disc.set("disc.size.z", self.RANGE_HEIGHT)
            disc.set("disc.z", z)
            disc.set_colour("disc.color", rgba)
            entity_id = "range/comm" if role == "comm_range" else "range/sense"
            self._ranges[role] = (disc, _names(entity_id))
        self._point = _nested(5, _xyz("p", z))  # a LinePrimitive.points field
        self._points = _Records(self._point, n)
        self._lines = {
            name: (_names(name), self._line_style(thickness, rgba))
            for name, thickness, rgba in (
                ("lmst/two_way", 0.04, (0.1, 0.35, 0.85, 1.0)),
                ("lmst/one_way", 0.03, (0.75, 0.2, 0.75, 1.0)),
                ("physical", 0.015, (0.6, 0.6, 0.6, 0.35)),
            )
        }
        self._q0 = Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)
        self._origin = Pose(position=Vector3(), orientation=self._q0)
        self._cloud_pose = Pose(position=Vector3(), orientation=self._q0)
        self._group_colour = [
            Color(r=r, g=g, b=b, a=0.5)
            for r, g, b in (colorsys.hsv_to_rgb(g * 0.23 % 1.0, 0.8, 0.8) for g in range(8))
        ]

    @staticmethod
    def _line_style(thickness: float, rgba: tuple[float, float, float, float]) -> bytes:
        """The constant fields of a LinePrimitive: type LINE_LIST, the identity pose, the
        thickness and the colour."""
        pose = _nested(2, _nested(1, _Pb()) + _nested(2, _double(4, 1.0)))
        colour = _nested(6, sum((_double(k + 1, c) for k, c in enumerate(rgba)), _Pb()))
        return (
            _Pb(_key(1, _VARINT_WIRE) + _varint(_LINE_LIST)) + pose + _double(3, thickness) + colour
        ).data

    def cloud(self, rec: TickRecord) -> PointCloud:
        """/swarm/robots: every robot as a point (x, y, z float32, rgba uint8; coloured by
        id, grey once failed), the one layer Rerun draws (as Points3D)."""
        pos = np.asarray(rec.pos, dtype=np.float64)
        points = np.zeros(pos.shape[0], dtype=_CLOUD_POINT)
        points["x"], points["y"], points["z"] = pos[:, 0], pos[:, 1], self._z
        alive = np.asarray(rec.alive, dtype=bool)
        rgba = np.where(alive[:, None], self._live_rgba, np.asarray(self.GREY))
        points["rgba"] = np.round(255 * rgba).astype(np.uint8)
        return PointCloud(
            timestamp=_stamp(rec.t),
            frame_id="world",
            pose=self._cloud_pose,
            point_stride=_CLOUD_POINT.itemsize,
            fields=_CLOUD_FIELDS,
            data=points.tobytes(),
        )

    def updates(self, rec: TickRecord, view: TickView) -> dict[str, bytes]:
        """Each role of :data:`SCENE_TOPICS`: the protobuf bytes of its SceneUpdate."""
        stamp = _timestamp_field(rec.t)
        pos = np.asarray(rec.pos, dtype=np.float64)
        alive = np.asarray(rec.alive, dtype=bool)
        x, y = pos[:, 0], pos[:, 1]
        self._points.set("p.x", x)
        self._points.set("p.y", y)
        points = self._points.rows()
        out: dict[str, bytes | SceneUpdate] = {
            "scene": self._robots(stamp, rec, pos, alive) + self._obstacles(stamp, rec),
            "lmst": self._line(stamp, "lmst/two_way", points, view.lmst_two_way)
            + self._dashed(stamp, pos, view.lmst_one_way),
            "physical": self._line(stamp, "physical", points, view.physical),
        }
        for role, (disc, names) in self._ranges.items():
            disc.set("disc.pos.x", x)
            disc.set("disc.pos.y", y)
            out[role] = _entity(stamp, names, disc.rows(None if alive.all() else alive))
        # Their entities come and go: each update deletes every earlier one (type ALL,
        # those older than this tick), then adds this tick's (foxglove.messages objects,
        # built only when there are any).
        clear = _field(1, stamp + _key(2, _VARINT_WIRE) + _varint(_DELETE_ALL))
        out["safety"] = out["radio"] = clear
        sparse = view.contacts.size or view.obstacle_contacts.size or view.unsafe.size
        if sparse or view.obstacle_unsafe.size:
            xy = pos.tolist()
            oxy = np.asarray(rec.obs_pos, dtype=np.float64).reshape(-1, 2).tolist()
            out["safety"] = clear + _encoded(self._safety(_stamp(rec.t), view, xy, oxy))
        if view.blackouts or view.blacked_out.size or view.partitions:
            out["radio"] = clear + _encoded(self._radio(_stamp(rec.t), view, pos.tolist()))
        return out

    # --- the encoded layers ---------------------------------------------------------
    def _robots(
        self, stamp: bytes, rec: TickRecord, pos: NDArray[np.float64], alive: NDArray[np.bool_]
    ) -> bytes:
        """robot/<i>: the body disc and the velocity arrow (‖v_i‖·1 s long; no head when
        v_i = 0), coloured by id, grey once failed."""
        vel = np.asarray(rec.vel, dtype=np.float64)
        heading = np.arctan2(vel[:, 1], vel[:, 0]) / 2
        speed = np.hypot(vel[:, 0], vel[:, 1])
        moving = speed > 0.0
        body = self._body
        for name, value in (
            ("body.pos.x", pos[:, 0]),
            ("body.pos.y", pos[:, 1]),
            ("arrow.pos.x", pos[:, 0]),
            ("arrow.pos.y", pos[:, 1]),
            ("arrow.qz", np.sin(heading)),
            ("arrow.qw", np.cos(heading)),
            ("arrow.shaft_length", speed),
        ):
            body.set(name, value)
        # Heads and colours change rarely: they are rewritten only when they do.
        if self._moving is None or not np.array_equal(moving, self._moving):
            body.set("arrow.head_length", np.where(moving, self.HEAD_LENGTH, 0.0))
            body.set("arrow.head_diameter", np.where(moving, self.HEAD_DIAMETER, 0.0))
            self._moving = moving
        if self._alive is None or not np.array_equal(alive, self._alive):
            rgba = np.where(alive[:, None], self._live_rgba, np.asarray(self.GREY))
            body.set_colour("body.color", rgba)
            body.set_colour("arrow.color", rgba)
            self._alive = alive.copy()
        return self._body_entities.encode(stamp, body)

    def _obstacles(self, stamp: bytes, rec: TickRecord) -> bytes:
        obs = np.asarray(rec.obs_pos, dtype=np.float64).reshape(-1, 2)
        if not obs.shape[0]:
            return b""
        self._obstacle.set("body.pos.x", obs[:, 0])
        self._obstacle.set("body.pos.y", obs[:, 1])
        return self._obstacle_entities.encode(stamp, self._obstacle)

    def _line(self, stamp: bytes, name: str, points: bytes, pairs: NDArray[np.int64]) -> bytes:
        """One entity: a line list over ``points`` (encoded Point3 fields) joining each row
        of ``pairs``."""
        names, style = self._lines[name]
        indices = (
            _field(8, np.ascontiguousarray(pairs, dtype="<u4").tobytes()) if pairs.size else b""
        )
        return _entity(stamp, names, _field(11, style + points + indices))

    def _dashed(self, stamp: bytes, pos: NDArray[np.float64], one_way: NDArray[np.int64]) -> bytes:
        """lmst/one_way: each link i -> j dashed from i towards j."""
        names, style = self._lines["lmst/one_way"]
        if not one_way.size:
            return _entity(stamp, names, _field(11, style))
        ends = dashes(pos[one_way[:, 0]], pos[one_way[:, 1]], self.DASH, self.GAP)
        points = _Records(self._point, ends.shape[0])
        points.set("p.x", ends[:, 0])
        points.set("p.y", ends[:, 1])
        return _entity(stamp, names, _field(11, style + points.rows()))

    # --- the sparse layers (foxglove.messages) ---------------------------------------
    def _pose(self, p: Sequence[float], z: float | None = None) -> Pose:
        return Pose(
            position=Vector3(x=p[0], y=p[1], z=self._z if z is None else z), orientation=self._q0
        )

    def _disc(
        self, p: Sequence[float], radius: float, height: float, colour: Color
    ) -> CylinderPrimitive:
        return CylinderPrimitive(
            pose=self._pose(p),
            size=Vector3(x=2 * radius, y=2 * radius, z=height),
            bottom_scale=1.0,
            top_scale=1.0,
            color=colour,
        )

    def _pair(
        self,
        ts: Timestamp,
        name: str,
        ends: tuple[Sequence[float], Sequence[float]],
        colour: Color,
        thickness: float,
        rings: Sequence[tuple[Sequence[float], float]] = (),
    ) -> SceneEntity:
        z = self._z
        line = LinePrimitive(
            type=LinePrimitiveLineType.LineStrip,
            pose=self._origin,
            thickness=thickness,
            points=[Point3(x=p[0], y=p[1], z=z) for p in ends],
            color=colour,
        )
        discs = [self._disc(p, r, self.DISC_HEIGHT * 1.2, colour) for p, r in rings]
        return SceneEntity(timestamp=ts, frame_id="world", id=name, lines=[line], cylinders=discs)

    def _safety(
        self, ts: Timestamp, view: TickView, xy: list[list[float]], oxy: list[list[float]]
    ) -> list[SceneEntity]:
        """contact/... (red, with a ring round each robot) and unsafe/... (orange) pairs."""
        s = self._radius
        red, orange = _color(self.CONTACT), _color(self.UNSAFE)
        out = [
            self._pair(
                ts,
                f"contact/{a}-{b}",
                (xy[a], xy[b]),
                red,
                0.08,
                [(xy[a], 2.5 * s[a]), (xy[b], 2.5 * s[b])],
            )
            for a, b in view.contacts.tolist()
        ]
        out += [
            self._pair(
                ts, f"contact/{i}-obstacle/{o}", (xy[i], oxy[o]), red, 0.08, [(xy[i], 2.5 * s[i])]
            )
            for i, o in view.obstacle_contacts.tolist()
        ]
        out += [
            self._pair(ts, f"unsafe/{a}-{b}", (xy[a], xy[b]), orange, 0.04)
            for a, b in view.unsafe.tolist()
        ]
        out += [
            self._pair(ts, f"unsafe/{i}-obstacle/{o}", (xy[i], oxy[o]), orange, 0.04)
            for i, o in view.obstacle_unsafe.tolist()
        ]
        return out

    def _radio(self, ts: Timestamp, view: TickView, xy: list[list[float]]) -> list[SceneEntity]:
        """blackout/<k> regions, blacked_out/<i> marks, partition/<p>/<g> groups."""
        out = [self._region(ts, k, region) for k, region in view.blackouts]
        s = self._radius
        dark = Color(r=0.0, g=0.0, b=0.0, a=0.45)
        for i in view.blacked_out.tolist():
            mark = self._disc(xy[i], 4 * s[i], self.DISC_HEIGHT * 1.1, dark)
            out.append(
                SceneEntity(timestamp=ts, frame_id="world", id=f"blacked_out/{i}", cylinders=[mark])
            )
        for p, labels in view.partitions:
            for g in np.unique(labels).tolist():
                colour = self._group_colour[(g + 1) % len(self._group_colour)]
                marks = [
                    self._disc(xy[i], 2.5 * s[i], self.DISC_HEIGHT * 0.9, colour)
                    for i in np.flatnonzero(labels == g).tolist()
                ]
                name = f"partition/{p}/{'rest' if g < 0 else g}"
                out.append(SceneEntity(timestamp=ts, frame_id="world", id=name, cylinders=marks))
        return out

    def _region(
        self, ts: Timestamp, k: int, region: tuple[float, float, float, float]
    ) -> SceneEntity:
        x0, y0, x1, y1 = region
        fill = CubePrimitive(
            pose=self._pose(((x0 + x1) / 2, (y0 + y1) / 2), 0.0),
            size=Vector3(x=x1 - x0, y=y1 - y0, z=0.004),
            color=Color(r=0.0, g=0.0, b=0.0, a=0.12),
        )
        edge = LinePrimitive(
            type=LinePrimitiveLineType.LineLoop,
            pose=self._origin,
            thickness=0.05,
            points=[Point3(x=x, y=y, z=0.0) for x, y in ((x0, y0), (x1, y0), (x1, y1), (x0, y1))],
            color=Color(r=0.0, g=0.0, b=0.0, a=0.8),
        )
        return SceneEntity(
            timestamp=ts, frame_id="world", id=f"blackout/{k}", cubes=[fill], lines=[edge]
        )


# --------------------------------------------------------------------------- recording


def _write_options() -> MCAPWriteOptions:
    # zstd in the writing thread (no compressor threads: the agents need the cores).
    # Level 1: a third less CPU than the default (3) for a file ~2 % larger.
    return MCAPWriteOptions(
        compression=MCAPCompression.Zstd, compression_threads=0, compression_level=1
    )


class Recording:
    """recording.mcap of one run, streamed (see the module docstring for the topics).

    ``config_json``: the run's resolved configuration (config.json); ``setup``: the
    world built from it; ``events``: the run's event schedule (default
    ``setup.events``, which is the core's). ``flush_period_s``: the longest a written
    message waits before it is flushed to the file (wall time). ``live_port``: > 0 also
    serves every channel over the Foxglove WebSocket protocol on 127.0.0.1:``live_port``
    until :meth:`close` (0: no server, nothing started). on_tick, on_event and flush may
    be called from any thread (the writer is behind a lock shared with the flusher).
    """

    def __init__(
        self,
        path: str | Path,
        config_json: str,
        setup: WorldSetup,
        *,
        flush_period_s: float = 0.5,
        events: EventSchedule | None = None,
        live_port: int = 0,
        running: MetricsAccumulator | None = None,
    ) -> None:
        if not flush_period_s > 0:
            raise ValueError(f"flush_period_s: must be > 0, got {flush_period_s}")
        if (
            isinstance(live_port, bool)
            or not isinstance(live_port, int)
            or not 0 <= live_port < 65536
        ):
            raise ValueError(f"live_port: expected a TCP port, 0 for none, got {live_port!r}")
        self.path = Path(path)
        self._setup = setup
        self._t0 = time.perf_counter()
        self._ctx = foxglove.Context()
        self._writer: Any = foxglove.open_mcap(
            self.path,
            allow_overwrite=True,
            context=self._ctx,
            channel_filter=_not_live_only,
            writer_options=_write_options(),
        )
        ctx = self._ctx
        json_channels = {
            "config": _CONFIG_SCHEMA,
            "tick": _TICK_SCHEMA,
            "counters": _COUNTERS_SCHEMA,
            "metrics": _METRICS_SCHEMA,
            "events": _EVENT_SCHEMA,
            "summary": _SUMMARY_SCHEMA,
        }
        self._ch = {
            role: foxglove.Channel(TOPICS[role], schema=schema, context=ctx)
            for role, schema in json_channels.items()
        }
        self._log = LogChannel(TOPICS["log"], context=ctx)
        self._robots = PointCloudChannel(TOPICS["robots"], context=ctx)
        scene_schema = SceneUpdate.get_schema()
        self._scene_ch = {
            role: foxglove.Channel(
                TOPICS[role], schema=scene_schema, message_encoding="protobuf", context=ctx
            )
            for role in SCENE_TOPICS
        }
        self._scene = _Scene(setup)
        self._analysis = TickAnalysis(setup, events, running)
        self._last_t = 0.0
        self._ticks = 0
        self._lock = threading.Lock()  # the writer, between the world's thread and the flusher
        self._dirty = False
        self._closed = False
        self._server: Any = None
        if live_port:
            try:
                self._server = _start_live(
                    ctx, live_port, self.path.parent.name, config_json, self._now_ns
                )
            except RuntimeError as exc:  # foxglove's FoxgloveError: the port is taken, ...
                self._writer.close()
                raise OSError(f"live view on {LIVE_HOST}:{live_port}: {exc}") from exc
        self._ch["config"].log(_dumps({"config_json": config_json}), log_time=0)
        self._stop = threading.Event()
        self._flusher = threading.Thread(
            target=self._flush_loop, args=(flush_period_s,), name="recording-flush", daemon=True
        )
        self._flusher.start()

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def live_port(self) -> int:
        """The port the live view listens on, 0 if there is none."""
        return int(self._server.port) if self._server is not None else 0

    # --- sinks ---------------------------------------------------------------------
    def on_tick(self, rec: TickRecord) -> None:
        """Record one tick (a ``WorldCore.sinks`` callable); the first is flushed at once."""
        if self._closed:
            raise ValueError(f"{self.path}: recording is closed")
        ns = _ns(rec.t)
        wall = time.perf_counter() - self._t0
        view = self._analysis.view(rec)
        metrics = self._analysis.metrics(rec, view)
        scenes = self._scene.updates(rec, view)
        cloud = self._scene.cloud(rec)
        with self._lock:
            self._ch["tick"].log(_dumps(tick_message(rec, wall)), log_time=ns)
            if not rec.final:
                self._ch["counters"].log(_dumps(self._counters(rec)), log_time=ns)
            self._ch["metrics"].log(_dumps(metrics), log_time=ns)
            for role, update in scenes.items():
                self._scene_ch[role].log(update, log_time=ns)
            self._robots.log(cloud, log_time=ns)
            self._last_t = float(rec.t)
            self._ticks += 1
            self._dirty = True
            if self._ticks == 1:
                self._flush_locked()
        if self._server is not None:
            self._server.broadcast_time(ns)

    def on_event(self, t: float, kind: str, fields: dict[str, Any]) -> None:
        """Record one event (an ``EventLog`` mirror: the line's object less t and kind).

        Events after :meth:`close` are dropped: the log may outlive the recording.
        """
        if self._closed:
            return
        fields = plain_data(fields)  # already plain from an EventLog; numpy etc. from others
        line = {"t": float(t), "kind": kind, **fields}
        ns = _ns(t) if math.isfinite(t) else _ns(self._last_t)
        text = " ".join(f"{k}={json.dumps(v, separators=(',', ':'))}" for k, v in fields.items())
        msg = Log(
            timestamp=Timestamp(ns // 1_000_000_000, ns % 1_000_000_000),
            level=LogLevel.Warning if kind in _WARNINGS else LogLevel.Info,
            message=f"{kind} {text}".rstrip(),
            name=kind,
        )
        with self._lock:
            self._ch["events"].log(_dumps(line), log_time=ns)
            self._log.log(msg, log_time=ns)
            self._dirty = True

    @staticmethod
    def _counters(rec: TickRecord) -> dict[str, Any]:
        c = rec.commands
        in_range = int(rec.beacons_in_range)
        return {
            "k": int(rec.k),
            "t": float(rec.t),
            "beacons_sent": int(rec.beacons_sent),
            "beacons_in_range": in_range,
            "beacons_delivered": int(rec.beacons_delivered),
            "beacons_lost": int(rec.beacons_lost),
            "observed_loss_rate": int(rec.beacons_lost) / in_range if in_range else None,
            "deadline_misses": int(rec.deadline_misses),
            "sensed_truncated": int(rec.sensed_truncated),
            "alive": int(np.count_nonzero(rec.alive)),
            "qp_solves": len(c.solve_ms),
            "qp_slack_active": int(c.slack_active),
            "qp_fail_safe": int(c.fail_safe),
            "transmit_power_ratio": rec.power_ratio,
        }

    # --- flushing ------------------------------------------------------------------
    def flush(self) -> None:
        """Finish the open chunk and write it to the file now."""
        with self._lock:
            if not self._closed:
                self._flush_locked()

    def _flush_locked(self) -> None:
        self._writer.flush()
        self._dirty = False

    def _flush_loop(self, period: float) -> None:
        while not self._stop.wait(period):
            with self._lock:
                if self._dirty and not self._closed:
                    try:
                        self._flush_locked()
                    except Exception as exc:  # a full disk: one line; the next write says so
                        log.error("%s: flush failed, the recording stops here: %s", self.path, exc)
                        return

    # --- the end -------------------------------------------------------------------
    def _now_ns(self) -> int:
        """The simulated time of the last tick recorded, ns (the live view's clock)."""
        return _ns(self._last_t)

    def close(self, summary: dict[str, Any] | None = None) -> None:
        """Write ``summary`` (the world's metrics.json dict, when the run completed),
        close the file (its summary section and footer) and stop the live view.
        Idempotent."""
        if self._closed:
            return
        self._stop.set()
        self._flusher.join(timeout=5.0)
        with self._lock:
            if summary is not None:
                self._ch["summary"].log(_dumps({"metrics": summary}), log_time=_ns(self._last_t))
            self._closed = True
            self._writer.close()
        if self._server is not None:
            _stop_live(self._server, LIVE_STOP_TIMEOUT_S)

    def __enter__(self) -> Recording:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


#: Event kinds logged at warning level on /swarm/log.
_WARNINGS = frozenset({"deadline_miss", "agent_left", "agent_failed", "transport_outage"})


#: How long close() waits for the live view's server to stop. foxglove-sdk's
#: ``stop()`` waits for every connection's task, and one that has opened a TCP
#: connection but not finished its WebSocket handshake has no timeout: it holds the
#: stop until the client goes (measured with foxglove-sdk 0.30: over 11 minutes).
#: The listener is closed at once, so past this wait nothing new can connect.
LIVE_STOP_TIMEOUT_S = 2.0


def _stop_live(server: Any, timeout_s: float) -> None:
    """Stop the live view's ``server`` within ``timeout_s``; past it, a warning, and its
    last client left to a daemon thread (the process can still exit: the thread is not
    waited for)."""
    port = server.port  # read before the stop, which holds the server
    done = threading.Thread(target=server.stop, name="live-view-stop", daemon=True)
    done.start()
    done.join(timeout_s)
    if done.is_alive():
        log.warning(
            "live view on %s:%s: a client still holds a connection %.0f s after the "
            "stop (no WebSocket handshake?); not waited for",
            LIVE_HOST,
            port,
            timeout_s,
        )


class RateLimited(logging.Filter):
    """At most ``burst`` records of a logger and level every ``period_s`` (monotonic);
    the next one let through says how many were left out. foxglove-sdk logs each bad
    request of a client (a subscription to an unknown channel, ...) at ERROR: one client
    in a loop wrote 33 MB of world.log in 15 s and slowed the world's tick."""

    def __init__(self, burst: int = 5, period_s: float = 10.0, clock: Any = time.monotonic):
        super().__init__()
        self.burst, self.period_s, self._clock = burst, period_s, clock
        self._windows: dict[tuple[str, int], list[float | int]] = {}  # start, shown, left out

    def filter(self, record: logging.LogRecord) -> bool:
        now = self._clock()
        window = self._windows.setdefault((record.name, record.levelno), [now, 0, 0])
        if now - window[0] >= self.period_s:
            window[0], window[1] = now, 0
        if window[1] >= self.burst:
            window[2] += 1
            return False
        window[1] += 1
        if window[2]:
            record.msg = f"{record.getMessage()} ({window[2]} more like it left out)"
            record.args = ()
            window[2] = 0
        return True


#: foxglove-sdk's loggers that a live client's requests write to
_CLIENT_DRIVEN_LOGGERS = ("foxglove.websocket.connected_client", "foxglove.websocket.server")


#: metadata of a channel that only the live view serves (recording.mcap leaves it out)
_LIVE_ONLY = {"lmst_swarm": "live"}


def _not_live_only(channel: Any) -> bool:
    """recording.mcap's channel filter: every channel but the live view's own."""
    return channel.metadata.get("lmst_swarm") != _LIVE_ONLY["lmst_swarm"]


class _NotTheTwin(logging.Filter):
    """foxglove-sdk warns that the live view's /swarm/config twin shares its topic with
    the recorded channel: that is the design (:func:`_start_live`), not a mistake."""

    def filter(self, record: logging.LogRecord) -> bool:
        return f"topic {TOPICS['config']} already exists" not in record.getMessage()


def _start_live(
    ctx: foxglove.Context, port: int, name: str, config_json: str, now_ns: Callable[[], int]
) -> Any:
    """foxglove-sdk's WebSocket server on 127.0.0.1:``port`` for the channels of ``ctx``;
    its clock (the Time capability) is the simulated time of the last tick (``now_ns``).
    What its clients make it log is rate limited (:class:`RateLimited`).

    /swarm/config is logged once, at t = 0, before a client is likely to be there: the
    server serves its own /swarm/config channel instead (not recorded), on which the
    configuration is logged again, at the current time, each time a client subscribes
    to it. foxglove-sdk sends it to every subscriber (it cannot address one client):
    at the current time, a client already there sees it again, not its clock jump back."""
    from foxglove.websocket import Capability, ServerListener  # only for a live view

    for logger_name in _CLIENT_DRIVEN_LOGGERS:
        logger = logging.getLogger(logger_name)
        if not any(isinstance(f, RateLimited) for f in logger.filters):
            logger.addFilter(RateLimited())
    context_log = logging.getLogger("foxglove.context")
    if not any(isinstance(f, _NotTheTwin) for f in context_log.filters):
        context_log.addFilter(_NotTheTwin())
    config = foxglove.Channel(
        TOPICS["config"], schema=_CONFIG_SCHEMA, metadata=_LIVE_ONLY, context=ctx
    )
    payload = _dumps({"config_json": config_json})

    class _ConfigOnSubscribe(ServerListener):  # type: ignore[misc]
        def on_subscribe(self, client: Any, channel: Any) -> None:
            if channel.id == config.id():
                config.log(payload, log_time=now_ns())

    def serves(channel: Any) -> bool:  # the recorded /swarm/config is the live one's twin
        return channel.topic != TOPICS["config"] or not _not_live_only(channel)

    server = foxglove.start_server(
        name=f"lmst-swarm {name}",
        host=LIVE_HOST,
        port=port,
        capabilities=[Capability.Time],
        server_listener=_ConfigOnSubscribe(),
        channel_filter=serves,
        context=ctx,
    )
    log.info("live view on ws://%s:%d", LIVE_HOST, server.port)
    return server


def attach_recording(
    core: WorldCore, out_dir: Path, config_json: str, *, live_port: int = 0
) -> Recording:
    """Open ``out_dir/recording.mcap`` for ``core``'s run and attach it: its
    :meth:`Recording.on_tick` joins ``core.sinks`` and, if the core logs events to an
    :class:`world.recorder.EventLog`, the recording mirrors it (after a replay of the
    lines logged so far, such as the scenario events of t = 0). ``live_port`` > 0 also
    serves the channels live on 127.0.0.1 (:class:`Recording`). Close it with
    ``recording.close(metrics)`` after ``core.finish()``.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rec = Recording(
        out / RECORDING_NAME,
        config_json,
        core.setup,
        events=core.events,
        live_port=live_port,
        running=core.record.metrics,  # fed by the core before each tick reaches us
    )
    core.sinks.append(rec.on_tick)
    if isinstance(core.log, EventLog):
        core.log.set_mirror(rec.on_event)
    return rec
