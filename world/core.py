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

import math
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
from world.events import ChannelChange, EventSchedule, Kill, Restart
from world.metrics import MetricsAccumulator
from world.physics import step, step_obstacles
from world.recorder import EventLog, Recorder
from world.sensing import Sensors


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
        self.channel = Channel(setup.channel, n, np.random.default_rng([setup.seed, 0xC4A7]))
        self.events = setup.events
        self.log = event_log
        self.restarted: set[int] = set()
        # Beacons in flight, by delivery tick: (delivery time, push seq, receiver, beacon).
        self._pending: dict[int, list[tuple[float, int, int, Beacon]]] = {}
        self._beacons: dict[int, Beacon] = {}
        self._commands: dict[int, Command] = {}
        self._logical: list[set[int]] = [set() for _ in range(n)]
        self._tx_radius = np.zeros(n)
        self._last_cmd_k = np.zeros(n, dtype=np.int64)
        self._push_seq = 0
        self._sensors = Sensors(setup.radius, setup.sense_range, setup.obstacle_radius)
        self._tree_of: np.ndarray | None = None  # the positions array the cached tree is over
        self._tree_cache: cKDTree | None = None
        # Observability that the metrics need.
        self.qp_solve_ms: list[float] = []
        self.qp_slack_active = 0
        self.qp_nominal = 0  # steps whose program was solved by the exact shortcut
        self.deadline_misses = 0
        self.bad_messages = 0
        self.fail_safe = 0
        self.power_ratios: list[float] = []
        self.net_change_sum = 0.0  # Σ of the agents' eq. 15 estimates Δn_i
        self.commands_applied = 0
        self.metrics = MetricsAccumulator(
            n_robots=n,
            radii=setup.radius,
            comm_range=setup.comm_range,
            sense_range=setup.sense_range,
            a_max=setup.a_max,
            v_max=setup.v_max,
            obstacle_radius=setup.obstacle_radius,
            dt=setup.dt,
            discovery_s=setup.discovery_s,
        )
        self.recorder = Recorder(
            n,
            self.obs_pos.shape[0],
            setup.ticks + 1,
            radius=setup.radius,
            comm_range=setup.comm_range,
            sense_range=setup.sense_range,
            obstacle_radius=setup.obstacle_radius,
        )
        self._apply_events(-math.inf, 0.0)

    # --- time -----------------------------------------------------------------------
    @property
    def t(self) -> float:
        return self.k * self.setup.dt

    @property
    def done(self) -> bool:
        return self.k >= self.setup.ticks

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
        deliveries: dict[int, list[Beacon]] = {}
        alive = self.alive.tolist()
        for tick in sorted(tick for tick in self._pending if tick <= self.k):
            # In (tick, delivery time, push seq) order; seq is unique, beacons never compared.
            for _t, _seq, receiver, beacon in sorted(self._pending.pop(tick)):
                if alive[receiver]:
                    deliveries.setdefault(receiver, []).append(beacon)
        k, t = self.k, self.t
        # Robot i's objects are rows start[i]:start[i+1] of the flat arrays: slices, no copies.
        start = sensed.start.tolist()
        kinds = sensed.kind_names()
        ids, pos, vel, radius = sensed.ids, sensed.pos, sensed.vel, sensed.radius
        out: dict[int, tuple[bytes, bytes | None]] = {}
        packed: dict[int, bytes] = {}  # id(beacon) -> its bytes in a batch (alive this call)
        for i in self.live_ids():
            lo, hi = start[i], start[i + 1]
            state = encode_state_arrays(
                i,
                k,
                t,
                self.pos[i],
                self.vel[i],
                ids[lo:hi],
                kinds[lo:hi],
                pos[lo:hi],
                vel[lo:hi],
                radius[lo:hi],
            )
            got = deliveries.get(i)
            rx = None
            if got:
                # Each beacon goes to ~10 receivers: pack it once, splice the bytes.
                for b in got:
                    if id(b) not in packed:
                        packed[id(b)] = pack_nested_beacon(b)
                rx = encode_rx_batch(i, k, t, [packed[id(b)] for b in got])
            out[i] = (state, rx)
        return out

    # --- agents' answers --------------------------------------------------------------
    def submit_beacon(self, beacon: Beacon) -> None:
        """A hello beacon robot `beacon.id` sent at this tick."""
        i = beacon.id
        if not (0 <= i < self._n) or not self.alive[i]:
            self.bad_messages += 1
            return
        self._beacons[i] = beacon

    def submit_command(self, cmd: Command, strict: bool = True) -> None:
        """A robot's command; under the sim clock (`strict`) it must be for this tick."""
        i = cmd.id
        if not (0 <= i < self._n) or (strict and cmd.k != self.k):
            self.bad_messages += 1
            return
        self._commands[i] = cmd
        self._last_cmd_k[i] = cmd.k

    def missing(self) -> list[int]:
        """Live robots whose command for this tick has not arrived."""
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
            missing = self.missing()
        else:
            missing = [i for i in self.live_ids() if self.k - self._last_cmd_k[i] > stale_after]
        self.deadline_misses += len(missing)

        # Radio: beacons sent at t from the true positions at t, in id order.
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
            seq = range(self._push_seq, self._push_seq + due.size)
            self._push_seq += due.size
            for tick, t_d, n, receiver, i in zip(
                due.tolist(), t_deliver.tolist(), seq, receivers.tolist(), src.tolist(), strict=True
            ):
                self._pending.setdefault(tick, []).append((t_d, n, receiver, self._beacons[i]))
        after = self.channel.totals()
        tick_in_range = after["in_range"] - before["in_range"]
        tick_delivered = after["delivered"] - before["delivered"]
        tick_lost = after["lost"] - before["lost"]

        # Commands: a missing answer holds the last command (counted as a deadline miss).
        alive = self.alive.tolist()
        applied = [(i, cmd) for i, cmd in self._commands.items() if alive[i]]
        if applied:
            ids = [i for i, _ in applied]
            self.u[ids] = [cmd.u for _, cmd in applied]
            self._tx_radius[ids] = [cmd.tx_radius for _, cmd in applied]
        for i, cmd in applied:
            self._logical[i] = set(cmd.lmst)
            self.net_change_sum += cmd.net_change
            self.commands_applied += 1
            if cmd.solve_ms > 0:
                self.qp_solve_ms.append(cmd.solve_ms)
            if cmd.slack_active:
                self.qp_slack_active += 1
            if cmd.status == "nominal":
                self.qp_nominal += 1
            if cmd.status.startswith("fail"):
                self.fail_safe += 1
        self.u[~self.alive] = 0.0
        live = self.alive
        if live.any():
            lmax = s.comm_range[live]
            self.power_ratios.append(float(np.sum(self._tx_radius[live] ** 2) / np.sum(lmax**2)))

        res = step(self.pos, self.vel, self.u, s.dt, s.v_max, s.a_max)
        self.recorder.record(
            self.k,
            t,
            self.pos,
            self.vel,
            res.u_applied,
            self._logical,
            self.obs_pos,
            self.alive,
            tick_in_range,
            tick_delivered,
            tick_lost,
        )
        self.metrics.on_tick(
            self.k,
            t,
            self.pos,
            self.vel,
            res.u_applied,
            self._logical,
            self.obs_pos,
            self.obs_vel,
            self.alive,
            tree=self._tree(),
        )
        self.pos, self.vel = res.pos, res.vel
        self.obs_pos = step_obstacles(self.obs_pos, self.obs_vel, s.dt)
        self._beacons.clear()
        self._commands.clear()
        self.k += 1
        self._apply_events(t, self.t)

    def _apply_events(self, t_prev: float, t_now: float) -> None:
        for ev in self.events.due(t_prev, t_now):
            if isinstance(ev, ChannelChange):
                self.channel.set_config(ChannelConfig.from_dict(ev.channel))
            elif isinstance(ev, Kill):
                self.alive[ev.robot] = False
                self._logical[ev.robot] = set()
                self._tx_radius[ev.robot] = 0.0
            elif isinstance(ev, Restart):
                self.alive[ev.robot] = True
                self.restarted.add(ev.robot)
            if self.log is not None:
                self.log.log(t_now, "event", event=type(ev).__name__, detail=repr(ev))

    def take_restarts(self) -> set[int]:
        """Robots restarted since the last call: their agents must start afresh."""
        out, self.restarted = self.restarted, set()
        return out

    # --- the end ----------------------------------------------------------------------
    def finish(self) -> None:
        """Record the final state (the sample after the last step)."""
        self.recorder.record(
            self.k,
            self.t,
            self.pos,
            self.vel,
            np.zeros_like(self.u),
            self._logical,
            self.obs_pos,
            self.alive,
            0,
            0,
            0,
        )
        self.metrics.finish(self.t, self.pos, self.vel, self.obs_pos, self.obs_vel, self.alive)

    def summary(self, wall_s: float, bad_messages: int = 0) -> dict:
        """metrics.json (SPEC §8)."""
        c = self.channel.totals()
        ms = np.array(self.qp_solve_ms) if self.qp_solve_ms else None
        extra = {
            "robots": self.setup.n,
            "duration_s": self.t,
            "wall_s": wall_s,
            "beacons_sent": int(c["sent"]),
            "beacons_in_range": int(c["in_range"]),
            "beacons_delivered": int(c["delivered"]),
            "beacons_lost": int(c["lost"]),
            "observed_loss_rate": (c["lost"] / c["in_range"]) if c["in_range"] else None,
            "qp_solves": len(self.qp_solve_ms),
            "qp_slack_active": self.qp_slack_active,
            "qp_nominal": self.qp_nominal,
            "qp_solve_ms_p50": float(np.percentile(ms, 50)) if ms is not None else None,
            "qp_solve_ms_p99": float(np.percentile(ms, 99)) if ms is not None else None,
            "qp_fail_safe": self.fail_safe,
            "deadline_misses": self.deadline_misses,
            "bad_messages": self.bad_messages + bad_messages,
            "transmit_power_ratio": float(np.mean(self.power_ratios))
            if self.power_ratios
            else None,
            "mean_net_change": (
                self.net_change_sum / self.commands_applied if self.commands_applied else None
            ),
        }
        return self.metrics.result(extra)


def setup_from_config(cfg: Any) -> WorldSetup:
    """Build a :class:`WorldSetup` from a resolved `deploy.config.SwarmConfig`."""
    from world.events import parse_events

    robots = cfg.robots
    n = len(robots)
    m = len(cfg.obstacles)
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
        channel=ChannelConfig.from_dict(cfg.channel),
        events=parse_events(list(cfg.events)),
        seed=cfg.world.seed,
        # Every robot has beaconed once after ΔT; its beacon arrives a tick later.
        discovery_s=cfg.world.beacon_period + cfg.world.control_period,
    )
