"""Physical neighbour table N_i built from hello beacons (Definition 4, SPEC §7).

A robot hears a beacon only from robots in range, so the live entries of the table
are its physical neighbours N_i. Entries expire ``ttl`` seconds after the sender's
timestamp; between beacons a neighbour is dead-reckoned at constant velocity.

Conventions: times in s (the sender's clock for ``t``, the receiver's for
``received_at`` and ``now``; both are the shared sim/wall clock of the run),
positions in m and velocities in m/s in the navigation frame, arrays of shape (2,).
Iteration is always in increasing id order so that runs are reproducible.

Bounded under floods: a table stores at most one entry and one freshness stamp per
sender; with ``n_robots`` known, ids outside 0..n_robots-1 are rejected
(``out_of_range``), so it never holds more than n_robots entries; in any case it
tracks at most ``max_senders`` senders (``table_full`` beyond, after forgetting the
senders whose newest beacon is already older than the TTL).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from agents import _checks

if TYPE_CHECKING:
    from protocol.messages import Beacon

__all__ = ["DEFAULT_MAX_SENDERS", "REJECT_REASONS", "NeighbourInfo", "NeighbourTable", "Snapshot"]

#: Counter keys of :attr:`NeighbourTable.counters` for rejected beacons.
REJECT_REASONS = ("own_id", "duplicate", "out_of_order", "stale", "out_of_range", "table_full")
#: Senders a table tracks at most (as many as one RxBatch can carry beacons).
DEFAULT_MAX_SENDERS = 4096


def _vector2(value: object, name: str) -> tuple[float, float]:
    try:
        vec = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: not a numeric (2,) vector ({exc})") from exc
    if vec.shape != (2,) or not np.isfinite(vec).all():
        raise ValueError(f"{name}: expected 2 finite numbers, got {value!r}")
    return (float(vec[0]), float(vec[1]))


@dataclass(frozen=True, eq=False)
class NeighbourInfo:
    """What robot ``id`` announced in one hello beacon, and when it arrived.

    Attributes:
        id: sender id (>= 0).
        seq: sender's beacon sequence number (>= 0; restarts at 0 after a restart).
        t: sender's timestamp of the beacon, s.
        pos: sender position at ``t``, m, navigation frame, ``(x, y)`` floats.
        vel: sender velocity at ``t``, m/s, navigation frame, ``(x, y)`` floats.
        comm_range: sender's maximum communication range l^R, m (> 0).
        radius: sender's body radius s_j, m (>= 0).
        v_max: sender's speed bound, m/s (> 0).
        a_max: sender's acceleration bound, m/s² (> 0).
        lmst: ids of the sender's logical neighbours LN_j (never its own id).
        received_at: receiver's time of arrival, s.

    Compared by identity (``eq=False``): two beacons with equal fields are still two
    receptions. Vectors are plain tuples, not arrays: an entry is made per received
    beacon, and :meth:`NeighbourTable.snapshot` builds the arrays for all of them at once.
    """

    id: int
    seq: int
    t: float
    pos: tuple[float, float]
    vel: tuple[float, float]
    comm_range: float
    radius: float
    v_max: float
    a_max: float
    lmst: frozenset[int]
    received_at: float

    def __post_init__(self) -> None:
        sender = _checks.count(self.id, "id")
        try:
            logical = frozenset(self.lmst)
        except TypeError as exc:
            raise ValueError(f"lmst: expected a set of ids, got {self.lmst!r}") from exc
        for j in logical:
            _checks.count(j, "lmst")
        if sender in logical:
            raise ValueError(f"lmst: contains the sender's own id {sender}")
        checked = {
            "id": sender,
            "seq": _checks.count(self.seq, "seq"),
            "t": _checks.number(self.t, "t"),
            "pos": _vector2(self.pos, "pos"),
            "vel": _vector2(self.vel, "vel"),
            "comm_range": _checks.number(self.comm_range, "comm_range", positive=True),
            "radius": _checks.number(self.radius, "radius", nonneg=True),
            "v_max": _checks.number(self.v_max, "v_max", positive=True),
            "a_max": _checks.number(self.a_max, "a_max", positive=True),
            "lmst": frozenset(int(j) for j in logical),
            "received_at": _checks.number(self.received_at, "received_at"),
        }
        for name, value in checked.items():
            object.__setattr__(self, name, value)

    @classmethod
    def from_beacon(cls, beacon: Beacon, received_at: float) -> NeighbourInfo:
        """The entry for a beacon the wire codec has already validated.

        :class:`protocol.messages.Beacon` guarantees every invariant checked by
        ``__post_init__`` (ids, finite vectors, positive limits, own id not in lmst);
        re-checking them per beacon was a tenth of an agent's step. Only the arrival
        time, which the codec did not see, is checked.
        """
        return cls._of(beacon, _checks.number(received_at, "received_at"))

    @classmethod
    def _of(cls, beacon: Beacon, received_at: float) -> NeighbourInfo:
        """:meth:`from_beacon` with ``received_at`` already checked (finite float)."""
        info = object.__new__(cls)
        # One dict update instead of eleven object.__setattr__ calls (a frozen
        # dataclass's fields live in its __dict__): 0.7 instead of 1.7 µs an entry.
        info.__dict__.update(
            id=beacon.id,
            seq=beacon.seq,
            t=beacon.t,
            pos=beacon.pos,  # the codec's (float, float) tuples
            vel=beacon.vel,
            comm_range=beacon.range,
            radius=beacon.radius,
            v_max=beacon.v_max,
            a_max=beacon.a_max,
            lmst=frozenset(beacon.lmst),
            received_at=received_at,
        )
        return info

    @property
    def stamp(self) -> tuple[float, int]:
        """Freshness key (t, seq), compared lexicographically."""
        return (self.t, self.seq)


class NeighbourTable:
    """Live physical neighbours of robot ``own_id``, keyed by id.

    Args:
        own_id: id of the owning robot; its own beacons are rejected.
        ttl: entry lifetime in s after the sender's timestamp (> 0); the agent uses
            3 ΔT by default.
        n_robots: N, if known: beacons of ids >= N are rejected (``out_of_range``).
        max_senders: senders tracked at most (>= 1); a beacon of a new sender beyond
            that is rejected (``table_full``) unless a tracked sender can be forgotten.

    ``counters`` counts "accepted", "expired" and each rejection reason of
    :data:`REJECT_REASONS`.
    """

    def __init__(
        self,
        own_id: int,
        ttl: float,
        *,
        n_robots: int | None = None,
        max_senders: int = DEFAULT_MAX_SENDERS,
    ) -> None:
        self.own_id = _checks.count(own_id, "own_id")
        self.ttl = _checks.number(ttl, "ttl", positive=True)
        self.n_robots = None if n_robots is None else _checks.count(n_robots, "n_robots")
        self.max_senders = _checks.count(max_senders, "max_senders")
        if self.max_senders < 1:
            raise ValueError(f"max_senders: must be >= 1, got {max_senders!r}")
        self.counters: dict[str, int] = dict.fromkeys(("accepted", "expired", *REJECT_REASONS), 0)
        self._entries: dict[int, NeighbourInfo] = {}
        # Newest (t, seq) ever accepted per sender. It outlives expiry, so that a
        # delayed old beacon cannot resurrect a neighbour that has already timed out.
        self._newest: dict[int, tuple[float, int]] = {}
        # While the table is full: no tracked sender can be forgotten before this time.
        self._full_until = -math.inf

    def __repr__(self) -> str:
        return f"NeighbourTable(own_id={self.own_id}, ttl={self.ttl}, ids={self.ids()})"

    def update(self, info: NeighbourInfo) -> bool:
        """Store ``info`` if it is newer than anything seen from its sender.

        Accepted iff ``info.id != own_id``, the beacon is not already older than
        ``ttl`` when it arrives (``received_at - t <= ttl``), and ``(t, seq)`` is
        lexicographically greater than the newest ``(t, seq)`` accepted from that
        sender. Equal stamps are duplicates, smaller ones out of order; a restarted
        sender (seq back at 0, later t) is accepted.

        Returns:
            True if the entry was stored; otherwise the reason is counted.
        """
        if info.id == self.own_id:
            return self._reject("own_id")
        if self.n_robots is not None and info.id >= self.n_robots:
            return self._reject("out_of_range")
        if info.received_at - info.t > self.ttl:
            return self._reject("stale")
        newest = self._newest.get(info.id)
        full = newest is None and len(self._newest) >= self.max_senders
        if full and not self._forget_stale(info.received_at):
            return self._reject("table_full")
        if newest is not None:
            if info.stamp == newest:
                return self._reject("duplicate")
            if info.stamp < newest:
                return self._reject("out_of_order")
        self._newest[info.id] = info.stamp
        self._entries[info.id] = info
        self.counters["accepted"] += 1
        return True

    def ingest(self, beacons: Iterable[Beacon], received_at: float) -> int:
        """:meth:`update` with the entry of each beacon (already validated by the wire
        codec) that arrived at ``received_at`` (s); returns how many were rejected."""
        now = _checks.number(received_at, "received_at")
        newest_of, entries, ttl = self._newest, self._entries, self.ttl
        rejected = accepted = 0
        for b in beacons:
            stamp = (b.t, b.seq)
            newest = newest_of.get(b.id)
            # Fast path, the usual case: the next fresh beacon of a tracked sender passes
            # every test of update() (a tracked sender passed the own-id, range and room
            # tests when it was first accepted), so only the stamp and age are tested.
            if newest is not None and stamp > newest and now - b.t <= ttl:
                newest_of[b.id] = stamp
                entries[b.id] = NeighbourInfo._of(b, now)
                accepted += 1
            elif not self.update(NeighbourInfo._of(b, now)):
                rejected += 1
        self.counters["accepted"] += accepted
        return rejected

    def _reject(self, reason: str) -> bool:
        self.counters[reason] += 1
        return False

    def _forget_stale(self, now: float) -> bool:
        """Forget the senders whose newest beacon is older than ``ttl`` at ``now`` (s).

        Their entries are dead, and a later beacon of theirs that is not newer would be
        rejected as stale anyway (arrival times do not go back), so forgetting them
        changes no decision. True if room was made. Runs only when the table is full,
        and scans again only once something can have become stale.
        """
        if now <= self._full_until:
            return False
        stale = [j for j, (t, _seq) in self._newest.items() if now - t > self.ttl]
        for j in stale:
            del self._newest[j]
            if self._entries.pop(j, None) is not None:
                self.counters["expired"] += 1
        if stale:
            self._full_until = -math.inf
            return True
        # Stamps only grow while the table is full: nothing is stale before this.
        self._full_until = min(t for t, _seq in self._newest.values()) + self.ttl
        return False

    def expire(self, now: float) -> list[int]:
        """Drop entries with ``now - t > ttl``; return their ids in increasing order."""
        now = _checks.number(now, "now")
        # Sort only the dropped ids (usually none), not the whole table.
        dropped = sorted([j for j, info in self._entries.items() if now - info.t > self.ttl])
        for j in dropped:
            del self._entries[j]
        self.counters["expired"] += len(dropped)
        return dropped

    def predicted(self, now: float) -> dict[int, tuple[np.ndarray, np.ndarray]]:
        """Dead-reckoned state of the live entries at time ``now`` (s).

        Returns:
            id -> (pos + vel * age, vel), m and m/s, for entries with
            ``now - t <= ttl``, in increasing id order. ``age = max(now - t, 0)``:
            a timestamp ahead of ``now`` (clock skew) is not extrapolated backwards.
            Does not remove anything; :meth:`expire` does.
        """
        snap = self.snapshot(now)
        return {j: (snap.pos[r], snap.vel[r]) for r, j in enumerate(snap.ids)}

    def snapshot(self, now: float) -> Snapshot:
        """The live entries at ``now`` as arrays, rows in increasing id order.

        The one place that dead-reckons: :meth:`predicted` is this as a dict of rows.
        """
        now = _checks.number(now, "now")
        entries, ttl = self._entries, self.ttl
        live = [info for j in sorted(entries) if now - (info := entries[j]).t <= ttl]
        if not live:
            return _EMPTY_SNAPSHOT
        # pos + vel * age in plain floats, then one array from a flat list: the same
        # IEEE operations as numpy's ``pos0 + vel * age[:, None]`` (bit for bit),
        # without its per-call costs; a flat list converts twice as fast as pairs.
        pos: list[float] = []
        vel: list[float] = []
        for info in live:
            age = now - info.t
            if age < 0.0:  # a timestamp ahead of now (clock skew): max(age, 0.0)
                age = 0.0
            (x, y), (vx, vy) = info.pos, info.vel
            pos += (x + vx * age, y + vy * age)
            vel += info.vel
        return Snapshot(
            ids=[info.id for info in live],
            pos=np.array(pos).reshape(-1, 2),
            vel=np.array(vel).reshape(-1, 2),
            comm_range=[info.comm_range for info in live],
            radius=[info.radius for info in live],
            a_max=[info.a_max for info in live],
        )

    def ids(self) -> list[int]:
        """Ids of the stored entries, increasing."""
        return sorted(self._entries)

    def __len__(self) -> int:
        return len(self._entries)

    def __contains__(self, neighbour_id: object) -> bool:
        return neighbour_id in self._entries

    def get(self, neighbour_id: int) -> NeighbourInfo | None:
        """The stored entry of ``neighbour_id``, or None."""
        return self._entries.get(neighbour_id)

    def lmst_of(self, neighbour_id: int) -> frozenset[int]:
        """LN_j announced by ``neighbour_id``; KeyError if it is not in the table."""
        return self._entries[neighbour_id].lmst

    def comm_ranges(self) -> dict[int, float]:
        """id -> announced l^R (m) of the stored entries, in increasing id order."""
        return {j: self._entries[j].comm_range for j in sorted(self._entries)}


class Snapshot(NamedTuple):
    """Live neighbours at one instant (:meth:`NeighbourTable.snapshot`), id-sorted rows.

    ``pos`` (n, 2) m dead-reckoned to that instant, ``vel`` (n, 2) m/s; ``comm_range``,
    ``radius`` (m) and ``a_max`` (m/s²) as announced, plain lists of length n.
    """

    ids: list[int]
    pos: np.ndarray
    vel: np.ndarray
    comm_range: list[float]
    radius: list[float]
    a_max: list[float]


_EMPTY_SNAPSHOT = Snapshot([], np.zeros((0, 2)), np.zeros((0, 2)), [], [], [])
