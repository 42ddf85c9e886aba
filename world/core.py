"""The world, one tick at a time: physics, sensors, radio channel, events, records.

:class:`WorldCore` is pure (no transport, no clock): a runtime asks it what every
robot observes at tick k (:meth:`observe`), hands it the beacons and commands the
agents answered with (:meth:`submit_beacon`, :meth:`submit_command`), and then
advances it one control period ΔT_c (:meth:`advance`). Under `--clock sim` the
zenoh runtime and the in-process backend drive the same object in the same order,
which is why their trajectories are identical bit for bit.

Time convention: tick k is time t = k·ΔT_c. A beacon submitted at tick k is sent
from the sender's true position at t (range check at send time) and delivered in
the receiver's batch of the first tick k' > k with k'·ΔT_c >= t + delay.
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from collections.abc import Callable, Collection, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from protocol.messages import (
    Beacon,
    Command,
    encode_rx_batch,
    encode_state_arrays,
    pack_nested_beacon,
)
from world.channel import Channel, ChannelConfig
from world.events import ChannelChange, Event, EventSchedule, Kill, Restart
from world.physics import step, step_obstacles
from world.recorder import EventLog
from world.sensing import Sensors
from world.tick import CommandStats, RunRecord, TickRecord

log = logging.getLogger("swarm.world")


@dataclass(frozen=True)
class WorldSetup:
    """Initial state and limits of every robot and obstacle (arrays indexed by id)."""

    pos: np.ndarray  # (N, 2) m
    vel: np.ndarray  # (N, 2) m/s
    radius: np.ndarray  # (N,) m
    v_max: np.ndarray  # (N,) m/s
    a_max: np.ndarray  # (N,) m/s²
    comm_range: np.ndarray  # (N,) m
    sense_range: np.ndarray  # (N,) m
    obstacle_pos: np.ndarray  # (M, 2) m
    obstacle_vel: np.ndarray  # (M, 2) m/s
    obstacle_radius: np.ndarray  # (M,) m
    dt: float  # ΔT_c, s
    ticks: int  # number of control steps
    channel: ChannelConfig
    events: EventSchedule
    seed: int
    discovery_s: float = 0.0  # logical-graph metrics start after the first beacons
    s_max: int | None = None  # sensed-object slots of the robots' controller; None: no cap

    @property
    def n(self) -> int:
        return int(self.pos.shape[0])


class WorldCore:
    """Authoritative state of the world and the radio channel between robots."""

    def __init__(self, setup: WorldSetup, event_log: EventLog | None = None) -> None:
        self.setup = setup
        n = self._n = setup.n
        self.k = 0
        self.pos = np.array(setup.pos, dtype=float)
        self.vel = np.array(setup.vel, dtype=float)
        self.obs_pos = np.array(setup.obstacle_pos, dtype=float).reshape(-1, 2)
        self.obs_vel = np.array(setup.obstacle_vel, dtype=float).reshape(-1, 2)
        self.u = np.zeros((n, 2))  # held command per robot (m/s²)
        self.alive = np.ones(n, dtype=bool)
        #: robots failed this tick for missing its deadline (a miss, though now dead)
        self._missed_by_failed = 0
        self.channel = Channel(setup.channel, n, np.random.default_rng([setup.seed, 0xC4A7]))
        self.events = setup.events
        self.log = event_log
        #: robot -> why its agent must forget everything before the next tick ("kill":
        #: killed by an event, its process runs on and must fall silent; "restart": back)
        self._resets: dict[int, str] = {}
        #: robots no agent process runs (their agent failed; the world runtime's set): a
        #: restart event leaves them dead, with a ``restart_refused`` line, instead of
        #: reviving a robot that would miss every deadline of the run
        self.agentless: Collection[int] = ()
        # Beacons in flight: one _Flight per transmitting tick (what is left of it).
        self._pending: list[_Flight] = []
        self._beacons: dict[int, Beacon] = {}
        self._commands: dict[int, Command] = {}
        self._logical: list[set[int]] = [set() for _ in range(n)]
        self._tx_radius = np.zeros(n)
        self._last_cmd_k = np.zeros(n, dtype=np.int64)
        self._push_seq = 0
        self._sensors = Sensors(setup.radius, setup.sense_range, setup.obstacle_radius)
        self._tree_of: np.ndarray | None = None  # the positions array the cached tree is over
        self._tree_cache: cKDTree | None = None
        #: messages the core refused, by reason (from a dead robot, for another tick, ...)
        self.dropped: Counter[str] = Counter()
        #: live robots that sensed more than s_max objects at the last observe()
        self._sensed_truncated = 0
        #: what the ticks add up to (metrics, trajectory, counters; world/tick.py)
        self._record = RunRecord(setup)
        #: called with every TickRecord after the world accounted for it (recording)
        self.sinks: list[Callable[[TickRecord], None]] = []
        #: True: advance() leaves its tick's accounting for flush_records() (the sim
        #: loop does it while the agents work on the next tick); False: at once
        self.defer_records = False
        self._unrecorded: list[tuple[TickRecord, cKDTree]] = []
        self._apply_events(-math.inf, 0.0)

    # --- time -----------------------------------------------------------------------
    @property
    def t(self) -> float:
        return self.k * self.setup.dt

    @property
    def done(self) -> bool:
        return self.k >= self.setup.ticks

    @property
    def record(self) -> RunRecord:
        """What the ticks add up to, every advanced tick accounted for."""
        self.flush_records()
        return self._record

    def flush_records(self) -> None:
        """Account for the ticks advanced since the last call (metrics, trajectory,
        sinks), in tick order. A TickRecord holds arrays that advance() replaces and
        never writes into, so it can wait."""
        pending, self._unrecorded = self._unrecorded, []
        for rec, tree in pending:
            self._record.add(rec, tree=tree)
            for sink in self.sinks:
                sink(rec)

    def live_ids(self) -> list[int]:
        return np.flatnonzero(self.alive).tolist()

    def _tree(self) -> cKDTree:
        """cKDTree over the robots' positions at this tick, shared by sensing, radio, metrics.

        advance() replaces `pos` with a new array, which is what invalidates the tree.
        """
        if self._tree_of is not self.pos or self._tree_cache is None:
            self._tree_cache = cKDTree(self.pos)
            self._tree_of = self.pos
        return self._tree_cache

    # --- observation ------------------------------------------------------------------
    def observe(self) -> dict[int, tuple[bytes, bytes | None]]:
        """What every live robot receives at tick k, as wire payloads.

        For robot i: its `State` (odometry and the objects sensed within l^s) and, if
        the channel delivers any beacons at this tick, its `RxBatch`. Payloads, not
        objects: the zenoh runtime publishes them as they are and the in-process
        backend decodes them, so both feed agents exactly the same bytes.
        """
        # Killed robots are still bodies that sensors see (alive=None).
        sensed = self._sensors.sense_all(
            self.pos, self.vel, self.obs_pos, self.obs_vel, None, tree=self._tree()
        )
        k, t = self.k, self.t
        # Robot i's objects are rows start[i]:start[i+1] of the flat arrays.
        if self.setup.s_max is not None:
            # The controller keeps s_max of them (agents/controller.py): count the drops.
            counts = np.diff(sensed.start)
            self._sensed_truncated = int(np.count_nonzero(counts[self.alive] > self.setup.s_max))
        # Columns prepared for every robot at once: Python ints and floats (what the
        # encoder converts to anyway), sliced per robot; the bytes are the same.
        start = sensed.start.tolist()
        kinds = sensed.kind_names()
        ids = sensed.ids.tolist()
        pos, vel, radius = sensed.pos, sensed.vel, sensed.radius
        own_pos, own_vel = self.pos.tolist(), self.vel.tolist()
        out: dict[int, tuple[bytes, bytes | None]] = {}
        for i in self.live_ids():
            lo, hi = start[i], start[i + 1]
            state = encode_state_arrays(
                i,
                k,
                t,
                own_pos[i],
                own_vel[i],
                ids[lo:hi],
                kinds[lo:hi],
                pos[lo:hi],
                vel[lo:hi],
                radius[lo:hi],
            )
            out[i] = (state, None)
        for i, rx in self._deliver(k, t):
            out[i] = (out[i][0], rx)
        return out

    def _deliver(self, k: int, t: float) -> list[tuple[int, bytes]]:
        """The RxBatch bytes of every live robot that beacons reach at tick k.

        The beacons due by k, in (due tick, delivery time, push seq) order, each
        receiver's in that order; beacons to dead receivers are dropped.
        """
        due = self._take_due(k)
        if not due:
            return []
        receiver, beacon = self._delivery_order(due)
        if not receiver.size:
            return []
        # Each beacon goes to ~10 receivers: pack it once, splice the bytes. The beacons
        # used, ascending, and each delivery's slot among them (np.unique without a sort).
        flat_beacons = [b for f in due for b in f.beacons]
        present = np.zeros(len(flat_beacons), dtype=bool)
        present[beacon] = True
        used = np.flatnonzero(present)
        slot = (np.cumsum(present) - 1)[beacon]
        packed = np.empty(used.size, dtype=object)
        packed[:] = [pack_nested_beacon(flat_beacons[j]) for j in used.tolist()]
        pieces = packed[slot].tolist()
        # receiver is sorted: a robot's batch starts where the id changes.
        at = np.flatnonzero(np.concatenate(([True], receiver[1:] != receiver[:-1])))
        ids = receiver[at].tolist()
        bounds = [*at.tolist(), len(pieces)]
        rx = [
            encode_rx_batch(i, k, t, pieces[lo:hi])
            for i, lo, hi in zip(ids, bounds, bounds[1:], strict=False)
        ]
        return list(zip(ids, rx, strict=True))

    def _take_due(self, k: int) -> list[_Flight]:
        """Remove from the beacons in flight those due by tick k, and return them."""
        due: list[_Flight] = []
        left: list[_Flight] = []
        for f in self._pending:
            now = f.due <= k
            if now.all():
                due.append(f)
            elif now.any():
                due.append(f.subset(now))
                left.append(f.subset(~now))
            else:
                left.append(f)
        self._pending = left
        return due

    def _delivery_order(self, due: list[_Flight]) -> tuple[np.ndarray, np.ndarray]:
        """(receiver, beacon) of each delivery of ``due`` to a live robot, by receiver and
        each receiver's in (due tick, delivery time, push seq) order; beacon indexes the
        flights' beacons laid end to end."""
        tick = np.concatenate([f.due for f in due])
        t_d = np.concatenate([f.t_deliver for f in due])
        seq = np.concatenate([f.seq for f in due])
        receiver = np.concatenate([f.receiver for f in due])
        base = np.cumsum([0] + [len(f.beacons) for f in due])
        beacon = np.concatenate(
            [f.beacon + b for f, b in zip(due, base[:-1].tolist(), strict=True)]
        )
        order = np.lexsort((seq, t_d, tick))  # seq is unique: a total order
        order = order[self.alive[receiver[order]]]
        m = order.size
        if m:
            # By receiver, in that order within each: one sort of the unique keys
            # receiver·m + rank (the permutation of a stable argsort by receiver).
            key = receiver[order] * m + np.arange(m)
            key.sort()
            order = order[key % m]
        return receiver[order], beacon[order]

    # --- agents' answers --------------------------------------------------------------
    def submit_beacon(self, beacon: Beacon) -> None:
        """A hello beacon robot `beacon.id` sent at this tick."""
        i = beacon.id
        if not 0 <= i < self._n:
            self.dropped["out_of_range:id"] += 1
        elif not self.alive[i]:
            self.dropped["from_dead_robot"] += 1
        else:
            self._beacons[i] = beacon

    def submit_command(self, cmd: Command, strict: bool = True) -> None:
        """A robot's command; under the sim clock (`strict`) it must be for this tick."""
        i = cmd.id
        if not 0 <= i < self._n:
            self.dropped["out_of_range:id"] += 1
        elif cmd.lmst and max(cmd.lmst) >= self._n:  # ids of robots the run does not have
            self.dropped["out_of_range:lmst"] += 1
        elif strict and cmd.k != self.k:
            self.dropped["stale_tick"] += 1
        else:
            self._commands[i] = cmd
            self._last_cmd_k[i] = cmd.k

    def missing(self) -> list[int]:
        """Live robots whose command for this tick has not arrived."""
        # (A numpy mask halves this at N = 1000, 32 -> 17 µs, but doubles it at N = 30.)
        return [i for i in self.live_ids() if i not in self._commands]

    def has_beacon(self, i: int, seq: int) -> bool:
        b = self._beacons.get(i)
        return b is not None and b.seq == seq

    # --- advance ------------------------------------------------------------------------
    def advance(self, stale_after: int | None = None) -> None:
        """Send this tick's beacons, apply the commands, integrate eq. 16 over ΔT_c.

        Under the sim clock every live robot owes a command for this tick; under the
        wall clock (`stale_after` ticks given) a robot misses its deadline when its
        newest command is older than that. Either way the last command is held.
        """
        s = self.setup
        t = self.t
        if stale_after is None:
            misses = len(self.missing())
        else:
            misses = int(np.count_nonzero(self.alive & (self.k - self._last_cmd_k > stale_after)))
        failed_for_miss, self._missed_by_failed = self._missed_by_failed, 0
        misses += failed_for_miss

        sent = self._transmit(t)
        # Commands: a missing answer holds the last command (counted as a deadline miss).
        alive = self.alive.tolist()
        applied = [(i, cmd) for i, cmd in self._commands.items() if alive[i]]
        if applied:
            ids = [i for i, _ in applied]
            self.u[ids] = [cmd.u for _, cmd in applied]
            self._tx_radius[ids] = [cmd.tx_radius for _, cmd in applied]
        for i, cmd in applied:
            self._logical[i] = set(cmd.lmst)
        self.u[~self.alive] = 0.0
        res = step(self.pos, self.vel, self.u, s.dt, s.v_max, s.a_max)
        rec = TickRecord(
            k=self.k,
            t=t,
            pos=self.pos,
            vel=self.vel,
            u=res.u_applied,
            logical=list(self._logical),
            obs_pos=self.obs_pos,
            obs_vel=self.obs_vel,
            alive=self.alive.copy(),
            beacons_sent=sent["sent"],
            beacons_in_range=sent["in_range"],
            beacons_delivered=sent["delivered"],
            beacons_lost=sent["lost"],
            deadline_misses=misses,
            failed_for_miss=failed_for_miss,
            power_ratio=self._power_ratio(),
            sensed_truncated=self._sensed_truncated,
            commands=_command_stats([cmd for _, cmd in applied]),
        )
        self._unrecorded.append((rec, self._tree()))
        if not self.defer_records:
            self.flush_records()
        self.pos, self.vel = res.pos, res.vel
        self.obs_pos = step_obstacles(self.obs_pos, self.obs_vel, s.dt)
        self._beacons.clear()
        self._commands.clear()
        self.k += 1
        self._apply_events(t, self.t)

    def _transmit(self, t: float) -> dict[str, int]:
        """Send this tick's beacons from the true positions at t, in id order; return
        the channel's counters of this tick (sent, in range, delivered, lost)."""
        s = self.setup
        before = self.channel.totals()
        if self._beacons:
            senders = sorted(self._beacons)
            blocked = self.events.blocked(t, self.pos) | ~self.alive
            link_ok = self.events.link_filter(t)
            src, receivers, t_deliver = self.channel.transmit_many(
                senders, t, self.pos, s.comm_range[senders], self._tree(), blocked, link_ok
            )
            # Delivered in the first tick k' > k with k'·ΔT_c >= t_deliver (the same float
            # operations as math.ceil(t_deliver / dt - 1e-9), element by element).
            due = np.maximum(np.ceil(t_deliver / s.dt - 1e-9), self.k + 1).astype(np.int64)
            seq = np.arange(self._push_seq, self._push_seq + due.size, dtype=np.int64)
            self._push_seq += due.size
            if due.size:
                beacons = [self._beacons[i] for i in senders]
                index = np.searchsorted(np.asarray(senders), src)
                self._pending.append(
                    _Flight(
                        due, np.asarray(t_deliver, dtype=np.float64), seq, receivers, index, beacons
                    )
                )
        after = self.channel.totals()
        return {key: after[key] - before[key] for key in after}

    def _power_ratio(self) -> float | None:
        """Σ tx_radius² / Σ (l^R)² over live robots: LMST against maximum power (notional)."""
        live = self.alive
        if not live.any():
            return None
        lmax = self.setup.comm_range[live]
        return float(np.sum(self._tx_radius[live] ** 2) / np.sum(lmax**2))

    # --- robots that stop and start -----------------------------------------------------
    def fail_robot(self, i: int, missed_deadline: bool = False) -> None:
        """Robot i is dead from this tick (a kill event, or its agent died): its radio is
        silent, u = 0 and its body coasts, still sensed by the others. ``missed_deadline``:
        it fails for missing this tick's deadline, which counts as a miss of this tick."""
        if missed_deadline:
            self._missed_by_failed += 1
        self.alive[i] = False
        self._logical[i] = set()
        self._tx_radius[i] = 0.0
        self._commands.pop(i, None)
        self._beacons.pop(i, None)

    def revive_robot(self, i: int) -> None:
        """Robot i is back (a restart event, or a fresh agent): it starts afresh."""
        self.alive[i] = True
        self._resets[i] = "restart"

    def _apply_events(self, t_prev: float, t_now: float) -> None:
        due = self.events.due(t_prev, t_now)
        if due:
            # An event's line is logged (and recorded) after the ticks before it.
            self.flush_records()
        for ev in due:
            self._apply_event(ev, t_now)

    def _apply_event(self, ev: Event, t_now: float) -> None:
        if isinstance(ev, ChannelChange):
            self.channel.set_config(ChannelConfig.from_dict(ev.channel))
        elif isinstance(ev, Kill):
            self.fail_robot(ev.robot)
            self._resets[ev.robot] = "kill"
        elif isinstance(ev, Restart) and ev.robot not in self.agentless:
            self.revive_robot(ev.robot)
        if self.log is not None:
            self.log.log(t_now, "event", event=type(ev).__name__, tick=self.k, detail=repr(ev))
        if isinstance(ev, Restart) and ev.robot in self.agentless:
            log.warning(
                "robot %d: the restart event at t = %.2f s is not applied: its agent "
                "failed and no process runs it",
                ev.robot,
                t_now,
            )
            if self.log is not None:
                self.log.log(t_now, "restart_refused", robot=ev.robot, tick=self.k)

    def take_resets(self) -> list[tuple[int, str]]:
        """(robot, why) of the agents to reset since the last call, by robot: "restart"
        (a restart event or a fresh agent: start afresh) or "kill" (killed by an event:
        the agent process still runs; told to forget everything, it waits for odometry,
        which a dead robot gets no more, instead of commanding from the last one under
        the wall clock). A kill and a restart before one tick are one restart."""
        out, self._resets = sorted(self._resets.items()), {}
        return out

    # --- the end ----------------------------------------------------------------------
    def finish(self) -> None:
        """Record the final state (the sample after the last step)."""
        rec = TickRecord(
            k=self.k,
            t=self.t,
            pos=self.pos,
            vel=self.vel,
            u=np.zeros_like(self.u),
            logical=list(self._logical),
            obs_pos=self.obs_pos,
            obs_vel=self.obs_vel,
            alive=self.alive.copy(),
            final=True,
        )
        self.record.finish(rec)
        for sink in self.sinks:
            sink(rec)

    def summary(
        self, wall_s: float, dropped: Mapping[str, int] | None = None, **extra: Any
    ) -> dict:
        """metrics.json (SPEC §8). ``dropped``: messages the runtime dropped, by reason
        (added to the core's own); ``extra`` adds run-level metrics (faults, timings)."""
        by_reason = self.dropped + Counter(dropped or {})
        return self.record.summary(
            {
                "wall_s": wall_s,
                "bad_messages": sum(by_reason.values()),
                "bad_messages_by_reason": dict(sorted(by_reason.items())),
                **extra,
            }
        )


@dataclass(frozen=True)
class _Flight:
    """Beacons of one tick in flight: delivery j is due at tick due[j] (time t_deliver[j],
    push seq seq[j]) to robot receiver[j] and carries beacons[beacon[j]]."""

    due: np.ndarray
    t_deliver: np.ndarray
    seq: np.ndarray
    receiver: np.ndarray
    beacon: np.ndarray
    beacons: list[Beacon]

    def subset(self, keep: np.ndarray) -> _Flight:
        return _Flight(
            self.due[keep],
            self.t_deliver[keep],
            self.seq[keep],
            self.receiver[keep],
            self.beacon[keep],
            self.beacons,
        )


#: Command.status of a safe-controller step that did not call clarabel: the exact
#: eq. 17 shortcut (agents/controller.py); every other step of it called the solver.
_SHORTCUT_STATUS = "nominal"


def _command_stats(commands: list[Command]) -> CommandStats:
    """The controller statistics of one tick's applied commands (in robot order).

    A safe-controller step is a command with solve_ms > 0 (the baselines report 0)."""
    if not commands:
        return CommandStats()
    steps = [c for c in commands if c.solve_ms > 0]
    return CommandStats(
        applied=len(commands),
        solve_ms=tuple(c.solve_ms for c in steps),
        solver_called=tuple(c.status != _SHORTCUT_STATUS for c in steps),
        slack_active=sum(1 for c in commands if c.slack_active),
        nominal=sum(1 for c in commands if c.status == _SHORTCUT_STATUS),
        fail_safe=sum(1 for c in commands if c.status.startswith("fail")),
        net_change_sum=math.fsum(c.net_change for c in commands),
    )


def setup_from_config(cfg: Any) -> WorldSetup:
    """Build a :class:`WorldSetup` from a resolved `deploy.config.SwarmConfig`."""
    from world.events import parse_events

    robots = cfg.robots
    n = len(robots)
    m = len(cfg.obstacles)
    channel = ChannelConfig.from_dict(cfg.channel)
    return WorldSetup(
        pos=np.array([r.pos for r in robots], dtype=float).reshape(n, 2),
        vel=np.array([r.vel for r in robots], dtype=float).reshape(n, 2),
        radius=np.array([r.radius for r in robots], dtype=float),
        v_max=np.array([r.v_max for r in robots], dtype=float),
        a_max=np.array([r.a_max for r in robots], dtype=float),
        comm_range=np.array([r.comm_range for r in robots], dtype=float),
        sense_range=np.array([r.sense_range for r in robots], dtype=float),
        obstacle_pos=np.array([o.pos for o in cfg.obstacles], dtype=float).reshape(m, 2),
        obstacle_vel=np.array([o.vel for o in cfg.obstacles], dtype=float).reshape(m, 2),
        obstacle_radius=np.array([o.radius for o in cfg.obstacles], dtype=float),
        dt=cfg.world.control_period,
        ticks=cfg.world.ticks,
        channel=channel,
        events=parse_events(list(cfg.events), channel=channel),
        seed=cfg.world.seed,
        # Every robot has beaconed once after ΔT; its beacon arrives a tick later.
        discovery_s=cfg.world.beacon_period + cfg.world.control_period,
        # Only the safe controller uses sensed objects (and caps them at s_max).
        s_max=cfg.agent.s_max if cfg.agent.controller == "safe" else None,
    )
