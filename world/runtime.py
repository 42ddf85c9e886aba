"""The world process: drives :class:`world.core.WorldCore` over zenoh.

Sim clock (lockstep): for every tick k the world publishes, for each live robot,
the beacons the channel delivers to it (`rx/<id>`, only when there are some) and then
its odometry and sensed objects (`state/<id>`), and finally the tick (`clock`, for
observers); it waits until every live agent answered with its command (`cmd/<id>`,
after its beacon on `tx/<id>` when one was due) or the deadline passed, then
advances the physics. Zenoh keeps one session's publications in order, so an agent
that receives `state` k already holds `rx` k.

Realtime clock: the world integrates every ΔT_c of wall time with the latest
command of every agent, and relays beacons through the channel as they arrive. It
measures every beacon's latency on arrival: its world time then (the time t of the
last tick it published plus the wall time since it started publishing it) minus the
beacon's stamp, which the agent took in the same time base (docs/latency.md).

Faults (SPEC §10, docs/faults.md): an agent whose liveliness token vanishes while the
world's own router link stays up, whose process the supervisor reports dead
(`ctl/agent_exit`), or that misses ``missed_deadlines`` sim deadlines in a row, is
failed from that tick (the `kill` model); a fresh agent of a failed robot revives it.
When the world's router link goes, that is a transport outage, not failed agents:
under the sim clock the lockstep holds until the link and every live agent are back
(and re-sends the tick), or fails the run after ``outage_timeout_s``; under the
realtime clock the run goes on. Live injections (`ctl/inject`) are applied at the
next tick and acknowledged on `ctl/inject/ack`.
"""

from __future__ import annotations

import asyncio
import logging
import os
import time
from collections import Counter
from collections.abc import Callable

import numpy as np

from protocol import keys
from protocol.auth import Keyring, SecureTransport, counting
from protocol.messages import (
    MAX_TEXT_CHARS,
    SHUTDOWN_DONE,
    AgentExit,
    AgentLost,
    AgentReport,
    BadMessageCounter,
    Beacon,
    Clock,
    Command,
    Done,
    Inject,
    InjectAck,
    Progress,
    Ready,
    Shutdown,
    decode_or_count,
    encode,
)
from protocol.transport import Transport, TransportError
from world.core import WorldCore, WorldSetup
from world.events import ChannelChange
from world.faults import AgentFailure, FaultPolicy, FaultRecord, exit_reason
from world.latency import LatencyHistogram
from world.metric_table import metric
from world.recorder import EventLog

log = logging.getLogger("swarm.world")


#: how long the world waits for the agents' reports after the shutdown, s
REPORT_TIMEOUT_S = 2.0
#: how long every agent may be present with some not having announced their config, s
READY_GRACE_S = 5.0
#: realtime: the world this far behind the wall clock (s, and at least two periods) is
#: stalled (stopped, starved of CPU), not jittering: it says so, then runs the missed
#: ticks back to back on the agents' held commands, and says when it has caught up
BEHIND_NOTICE_S = 0.5


class RunAborted(RuntimeError):
    """The run cannot go on: an agent failed under `fail`, or the transport is gone."""


class WorldRuntime:
    """One world on one zenoh session."""

    def __init__(
        self,
        setup: WorldSetup,
        run_id: str,
        clock: str,
        deadline_s: float,
        event_log: EventLog | None = None,
        policy: FaultPolicy | None = None,
        keyring: Keyring | None = None,
        digest: str | None = None,
    ) -> None:
        self.core = WorldCore(setup, event_log)
        self.run_id = run_id
        self.clock = clock
        # Every robot's rx and state keys (and the clock's), built and checked once.
        self._rx_keys = [keys.rx(run_id, i) for i in range(setup.n)]
        self._state_keys = [keys.state(run_id, i) for i in range(setup.n)]
        self._clock_key = keys.clock(run_id)
        self.deadline_s = deadline_s
        self.events = event_log
        self.policy = policy or FaultPolicy()
        self.keyring = keyring  # None: --insecure, payloads travel unauthenticated
        # The digest of the world's resolved config (deploy.config.role_digest): an agent
        # is ready once present and announcing the same one (None: no check, in process).
        self.digest = digest
        #: robot -> the process (host:pid) whose announcement of that digest is the last
        #: heard for the robot's present agent: the robots agreed
        self._announcer: dict[int, str] = {}
        self._duplicates: set[tuple[str, str]] = set()  # (process, other) logged
        self._unannounced: asyncio.TimerHandle | None = None  # see _start_unannounced
        self._ready: set[int] = set()  # present, and agreed (or no check)
        self.faults = FaultRecord(setup.n)
        self.bad = BadMessageCounter()
        self.agents_alive: set[int] = set()
        self._all_alive = asyncio.Event()
        self._answered = asyncio.Event()
        self._link_changed = asyncio.Event()
        self._tr: Transport | SecureTransport | None = None
        self._heard: set[int] = set()
        #: realtime: when each robot's newest command arrived (perf_counter s), and which
        #: robots were alive at the last look (a robot back to life starts its clock anew)
        self._cmd_wall = np.zeros(setup.n)
        self._alive_before = np.zeros(setup.n, dtype=bool)
        # Sim clock: who still owes this tick's command, and whose announced beacon
        # (cmd.beacon_seq) has not arrived yet — kept up to date per message, O(1).
        self._owed: set[int] = set()
        self._beacon_owed: dict[int, int] = {}
        self._tick_payloads: list[tuple[str, bytes]] = []  # this tick's, for a re-send
        self._missed: dict[int, int] = {}  # consecutive missed deadlines per robot
        self._failed: set[int] = set()  # robots whose agent failed (not scenario kills)
        self.core.agentless = self._failed  # no restart event revives them
        # ... of which the robot was dead by a kill event when its agent failed: a fresh
        # agent does not revive it (the event's restart will), a restart with none fails
        self._failed_while_killed: set[int] = set()
        self._gone_before_start: set[int] = set()  # failed before the start, no restart
        self._confirming: dict[int, asyncio.TimerHandle] = {}
        self._back_by: float | None = None  # realtime: agents must be back by then
        self._fatal: RunAborted | None = None
        self._commands_received: Counter[int] = Counter()  # by robot id
        self._reports: dict[int, AgentReport] = {}  # by robot id
        self._reported: set[int] = set()
        self._reports_in = asyncio.Event()
        #: where the world's wall time goes under the sim clock (s, summed over ticks)
        self.phase_s = {"observe_publish": 0.0, "wait_agents": 0.0, "advance": 0.0}
        #: realtime: the world's time base, (t of the last tick published, the
        #: perf_counter when its publication began); beacon latencies (ms) against it
        self._time_base: tuple[float, float] | None = None
        self.beacon_latency = LatencyHistogram()
        #: realtime: how long beacons waited in this process for the loop (ms), logged
        self.beacon_loop_wait = LatencyHistogram()
        #: realtime: where the world's wall time goes (s, summed over ticks)
        self.rt_phase_s = {"observe_publish": 0.0, "advance": 0.0, "receive_idle": 0.0}
        self.rt_overruns = 0  # periods whose work left no time to wait: the loop is behind
        self._behind: tuple[int, float] | None = None  # realtime stall: (k, wall s) at its notice
        self.wall_s = 0.0
        self._t0: float | None = None  # perf_counter at the first tick
        self._started = False  # every agent was ready once: losses are failures now
        self._over = False  # the last tick is done: agents leaving now is expected

    # --- inbound (run on the event loop by the transport bridge) --------------------
    def _on_tx(self, key: str, payload: bytes) -> None:
        b = decode_or_count(payload, Beacon, self.bad, log)
        if b is None:
            return
        if b.id != keys.id_from_key(key):
            self.bad.add("id_mismatch")
            return
        if self._time_base is not None:  # realtime, once the first tick is out
            self._time_beacon(b)
        if 0 <= b.id < self.core.setup.n:
            self.faults.beacon_seq(b.id, b.seq)
        self.core.submit_beacon(b)
        if self._beacon_owed.get(b.id) == b.seq:
            del self._beacon_owed[b.id]
            self._check_answered()

    def _time_beacon(self, b: Beacon) -> None:
        """Its latency, to when it reached this process (the transport's arrival stamp),
        and how long it then waited for the loop (docs/latency.md)."""
        assert self._tr is not None
        arrived = self._tr.arrival
        self.beacon_latency.add(1e3 * (self.world_time(arrived) - b.t))
        self.beacon_loop_wait.add(1e3 * (time.perf_counter() - arrived))

    def _on_cmd(self, key: str, payload: bytes) -> None:
        c = decode_or_count(payload, Command, self.bad, log)
        if c is None:
            return
        if c.id != keys.id_from_key(key):
            self.bad.add("id_mismatch")
            return
        self._commands_received[c.id] += 1
        if self.clock == "sim" and c.k != self.core.k:
            self.bad.add("stale_tick")
            return
        if c.id not in self._heard:
            self._heard.add(c.id)
            log.info("first command from robot %d at tick %d (for tick %d)", c.id, self.core.k, c.k)
        self.core.submit_command(c, strict=self.clock == "sim")
        self._cmd_wall[c.id] = time.perf_counter()
        self._missed.pop(c.id, None)
        if c.id in self._owed:
            self._owed.discard(c.id)
            if c.beacon_seq >= 0 and not self.core.has_beacon(c.id, c.beacon_seq):
                self._beacon_owed[c.id] = c.beacon_seq
            self._check_answered()

    def _on_alive(self, key: str, alive: bool) -> None:
        try:
            role, rid = keys.parse_alive(key)
        except ValueError:
            return
        if role != "agent" or self._over or not 0 <= rid < self.core.setup.n:
            return
        if alive:
            self._agent_appeared(rid)
        else:
            self._agent_vanished(rid)

    def _agent_appeared(self, rid: int) -> None:
        self.agents_alive.add(rid)
        if self.digest is None or rid in self._announcer:
            self._ready.add(rid)
        pending = self._confirming.pop(rid, None)
        if pending is not None:
            pending.cancel()
        if rid in self._failed:
            self._revive(rid)
        if not self._started:
            self._check_ready()
        if self._back_by is not None and not self._away():
            self._back_by = None  # everyone is back after the outage
        self._link_changed.set()  # an outage's recovery waits for agents coming back

    def _agent_vanished(self, rid: int) -> None:
        self.agents_alive.discard(rid)
        self._ready.discard(rid)
        self._announcer.pop(rid, None)  # a fresh agent announces itself
        if not self._started:
            log.warning("agent %d left before the run started", rid)
            return
        if self.faults.in_outage or not self.core.alive[rid] or rid in self._confirming:
            return  # behind the lost router, or failed already
        # zenoh reports the tokens of a dying router link just before the link: wait.
        loop = asyncio.get_running_loop()
        self._confirming[rid] = loop.call_later(self.policy.confirm_s, self._confirm_loss, rid)

    def _confirm_loss(self, rid: int) -> None:
        self._confirming.pop(rid, None)
        tr = self._tr
        lost = not (
            self.faults.in_outage or rid in self.agents_alive or tr is None or not tr.connected
        )
        # Not when failed meanwhile (the supervisor's word came first) or the run is over.
        if lost and not (self._over or not self.core.alive[rid] or rid in self._failed):
            self._agent_lost(rid, "liveliness token lost")
        elif rid not in self.agents_alive:
            self._owed.discard(rid)  # waited for while it was being confirmed
            self._check_answered()

    def _on_agent_exit(self, _key: str, payload: bytes) -> None:
        msg = decode_or_count(payload, AgentExit, self.bad, log)
        if msg is None:
            return
        core = self.core
        for rid in msg.ids:
            if not 0 <= rid < core.setup.n:
                self.bad.add("out_of_range:ids")
                continue
            if self.events is not None:
                self.events.log(
                    core.t,
                    "agent_exit",
                    robot=rid,
                    tick=core.k,
                    status=msg.status,
                    reason=exit_reason(msg.status),
                    restarting=msg.restarting,
                )
            if self._started and not self._over and rid not in self._failed:
                # A robot a kill event has stopped still has its agent process: the
                # process failed as any other does (the event's restart would otherwise
                # revive the robot with no process to run it).
                killed = "" if core.alive[rid] else " while a kill event had stopped its robot"
                failure = self._agent_failed(
                    rid, f"agent process {exit_reason(msg.status)}{killed}"
                )
                failure.status = msg.status
            elif not self._started and rid not in self._failed:
                # Died before the run started: failed at tick 0. The start waits for a
                # fresh agent if one is coming (revived on arrival), else not for it.
                reason = f"agent process {exit_reason(msg.status)} before the run started"
                failure = self._agent_failed(rid, reason)
                failure.status = msg.status
                if not msg.restarting:
                    self._gone_before_start.add(rid)
                    self._check_ready()
            else:
                self.faults.agent_exited(rid, msg.status)

    def _on_link(self, up: bool) -> None:
        now = time.perf_counter()
        core = self.core
        if not up:
            if self.faults.outage_started(now):
                log.warning("transport outage: the world lost its router at t = %.2f s", core.t)
                if self.events is not None:
                    # wall_s: since the first tick, as the `end` event's (a replay of
                    # the log times an outage still open at the end in wall seconds)
                    since = 0.0 if self._t0 is None else now - self._t0
                    self.events.log(core.t, "transport_outage", tick=core.k, wall_s=since)
                for handle in self._confirming.values():
                    handle.cancel()  # those tokens went with the link
                self._confirming.clear()
        else:
            lasted = self.faults.outage_ended(now)
            if lasted is not None:
                log.warning("transport restored after %.2f s (t = %.2f s)", lasted, core.t)
                if self.events is not None:
                    self.events.log(core.t, "transport_restored", tick=core.k, outage_s=lasted)
                self._back_by = now + self.policy.outage_timeout_s if self._away() else None
        self._link_changed.set()

    def _on_inject(self, _key: str, payload: bytes) -> None:
        """A live event: validated now, scheduled for the next tick, acknowledged."""
        from world.inject import apply_injection, describe

        msg = decode_or_count(payload, Inject, self.bad, log)
        if msg is None:
            return
        core = self.core
        k_next = core.k + 1
        t_next = k_next * core.setup.dt  # as the core computes t
        try:
            if self._over or k_next > core.setup.ticks:
                raise ValueError(f"the run is over (it ends at tick {core.setup.ticks})")
            event = apply_injection(
                core.events,
                msg.event,
                t_next,
                core.setup.n,
                channel=core.channel.config,
                failed=self._failed,
            )
        except ValueError as exc:
            log.warning("injection rejected: %s", exc)
            self._ack(InjectAck(msg.request, False, str(exc)[:1024], -1, core.t))
            return
        text = describe(event)
        log.info("injection for tick %d (t = %.2f s): %s", k_next, t_next, text)
        if self.events is not None:
            # A channel patch's complete channel, as applied: what the figures label it with.
            resolved = {"channel": event.channel} if isinstance(event, ChannelChange) else {}
            self.events.log(
                core.t,
                "inject",
                tick=k_next,
                t_effect=t_next,
                event=msg.event,
                applied=text,
                **resolved,
            )
        self._ack(InjectAck(msg.request, True, text, k_next, t_next))

    def _on_report(self, key: str, payload: bytes) -> None:
        msg = decode_or_count(payload, AgentReport, self.bad, log)
        if msg is None or not self._own_robot(key, msg.id):
            return
        self._reports[msg.id] = msg
        self._reported.add(msg.id)
        if self._reported >= self.agents_alive:
            self._reports_in.set()

    def _on_ready(self, key: str, payload: bytes) -> None:
        """The agent of a robot announces it and its config's digest (SPEC §10)."""
        msg = decode_or_count(payload, Ready, self.bad, log)
        if msg is None or not self._own_robot(key, msg.id) or self.digest is None:
            return
        if msg.digest != self.digest:
            self._refuse(msg.id, msg.digest, self.digest)
            return
        self._agree(msg)
        if msg.id in self.agents_alive:
            self._ready.add(msg.id)
        if not self._started:
            self._check_ready()

    def _own_robot(self, key: str, rid: int) -> bool:
        """A message of robot ``rid`` came on its own key (ctl/<kind>/<rid>, whose seal
        says its sender holds that robot's key) and names one of the run's robots; else
        it is counted and dropped."""
        if key.rpartition("/")[2] != str(rid):
            self.bad.add("id_mismatch")
            return False
        if rid >= self.core.setup.n:
            self.bad.add("out_of_range:id")
            return False
        return True

    def _agree(self, msg: Ready) -> None:
        """Robot ``msg.id`` agreed, announced by its process. Another process that
        announced it before (its agent still present) answers for it too (the world
        takes whichever command comes first): an error in the log and an event. Not a
        refusal: a fresh agent may announce itself a moment before its dead
        predecessor's token is gone, and a token does not say whose it is."""
        rid = msg.id
        other = self._announcer.get(rid, msg.process)
        if other != msg.process:
            if (msg.process, other) not in self._duplicates:  # a line per pair, not per robot
                self._duplicates.add((msg.process, other))
                log.error(
                    "robot %d (and any robot after it in events.jsonl's duplicate_agent): a "
                    "second agent process (%s) announced itself while %s serves it; both "
                    "answer for it: stop one",
                    rid,
                    msg.process,
                    other,
                )
            if self.events is not None:
                self.events.log(
                    self.core.t, "duplicate_agent", robots=[rid], process=msg.process, other=other
                )
        self._announcer[rid] = msg.process

    def _refuse(self, rid: int, digest: str, ours: str) -> None:
        """The agent of robot ``rid`` resolved another configuration (``digest``, the
        world's ``ours``): before the start the run cannot begin (the first such robot
        is the one named); after it, the robot fails (as under its failure policy)."""
        if not self._started and self._fatal is not None:
            return  # the run is refused already
        reason = (
            f"the agent of robot {rid} resolved another configuration "
            f"(digest {digest[:16]}, the world's {ours[:16]}): start "
            "every role with the same scenario, seed and flags (or the same --config)"
        )
        log.error("refused: %s", reason)
        if self.events is not None:
            self.events.log(self.core.t, "config_mismatch", robots=[rid], digest=digest)
        if not self._started:
            self._fatal = RunAborted(reason)
            self._all_alive.set()  # _wait_ready raises it
        elif self.core.alive[rid] and rid not in self._failed:
            self._agent_lost(rid, "configuration digest differs from the world's")

    def _check_ready(self) -> None:
        """Before the start: every robot's agent is present (and agreed), or failed for
        good. Every agent present but some not agreed: they get READY_GRACE_S to announce
        (see :meth:`_start_unannounced`)."""
        # Both hold only ids 0..n-1; counted without building a set of n per arrival.
        n = self.core.setup.n
        gone = len(self._gone_before_start - self._ready)
        if len(self._ready) + gone >= n:
            self._all_alive.set()
            return
        if self._all_present() and self._unannounced is None:
            loop = asyncio.get_running_loop()
            self._unannounced = loop.call_later(READY_GRACE_S, self._start_unannounced)

    def _all_present(self) -> bool:
        """Every robot's agent is present, or failed for good before the start."""
        gone = len(self._gone_before_start - self.agents_alive)
        return len(self.agents_alive) + gone >= self.core.setup.n

    def _start_unannounced(self) -> None:
        """Every agent has been present for READY_GRACE_S, some without an announcement
        that verified (robot keys from another swarm key: nothing they send verifies).
        The run starts: such an agent cannot answer either, and misses its deadlines
        until it is failed with the hint (:meth:`_never_heard_hint`)."""
        self._unannounced = None
        if self._started or self._all_alive.is_set():
            return
        silent = sorted(self.agents_alive - self._ready)
        if not self._all_present() or not silent:
            return  # one left meanwhile: wait for it again
        log.warning(
            "robot(s) %s: their agent is present but announced no configuration that "
            "verified in %g s; starting without it",
            keys.compact_ids(silent),
            READY_GRACE_S,
        )
        self._all_alive.set()

    def _check_answered(self) -> None:
        if not self._owed and not self._beacon_owed:
            self._answered.set()

    # --- faults ------------------------------------------------------------------------
    def _agent_lost(self, rid: int, reason: str, missed_deadline: bool = False) -> None:
        """Robot ``rid`` failed while its agent process may still run (hung, cut off):
        the launcher is told (ctl/agent_lost) and ends the process, so that its failure
        policy applies and a hung process cannot come back as the robot's agent."""
        self._agent_failed(rid, reason, missed_deadline)
        if self._tr is not None and self._tr.connected:
            msg = AgentLost(id=rid, reason=reason[:MAX_TEXT_CHARS])
            try:
                self._tr.publish(keys.ctl(self.run_id, "agent_lost"), encode(msg))
            except TransportError as exc:
                log.warning("robot %d: agent_lost not sent: %s", rid, exc)

    def _agent_failed(self, rid: int, reason: str, missed_deadline: bool = False) -> AgentFailure:
        core = self.core
        if not core.alive[rid]:
            self._failed_while_killed.add(rid)
        failure = self.faults.agent_failed(rid, core.t, core.k, reason)
        log.warning("robot %d failed at tick %d (t = %.2f s): %s", rid, core.k, core.t, reason)
        if self.events is not None:
            self.events.log(core.t, "agent_failed", robot=rid, tick=core.k, reason=reason)
        if self.policy.on_agent_failure == "fail" and self._fatal is None:
            self._fatal = RunAborted(f"the agent of robot {rid} failed: {reason}")
        core.fail_robot(rid, missed_deadline)
        self._failed.add(rid)
        self._missed.pop(rid, None)
        self._owed.discard(rid)
        self._beacon_owed.pop(rid, None)
        if self._fatal is not None:
            self._answered.set()  # wake the lockstep: the run ends now
        else:
            self._check_answered()
        # An outage's recovery waits for the robots away: one fewer now (it waited out
        # outage_timeout_s for a robot that had failed meanwhile).
        self._link_changed.set()
        return failure

    def _revive(self, rid: int) -> None:
        """A fresh agent for robot ``rid``, whose agent failed: it takes the robot over,
        or, if a kill event had stopped the robot, waits for the event's restart."""
        core = self.core
        self._failed.discard(rid)
        self._gone_before_start.discard(rid)
        if rid in self._failed_while_killed:
            self._failed_while_killed.discard(rid)
            log.info("robot %d: a fresh agent waits for the kill event's restart", rid)
        else:
            core.revive_robot(rid)
            log.info("robot %d: a fresh agent took over at tick %d", rid, core.k)
        self.faults.agent_restarted(rid)
        if self.events is not None:
            self.events.log(core.t, "agent_restarted", robot=rid, tick=core.k)

    def _away(self) -> list[int]:
        """Live robots whose agent is not (yet) present."""
        return [i for i in self.core.live_ids() if i not in self.agents_alive]

    def _raise_if_fatal(self) -> None:
        if self._fatal is not None:
            raise self._fatal

    # --- outbound ----------------------------------------------------------------------
    def _publish_tick(self) -> None:
        """Tick k's messages, in one go under either clock. Under the wall clock the loop
        does not take in arrivals between them: a beacon's latency is timed to its
        arrival at this process, not to when the loop gets to it, and what arrives now
        goes into the next tick either way, while a pass of the loop in the middle would
        only hold back the states still to go out (docs/latency.md)."""
        assert self._tr is not None
        for key, payload in self._prepare_tick():
            self._tr.publish(key, payload)

    def _prepare_tick(self) -> list[tuple[str, bytes]]:
        """Restarts go out, then tick k is observed: its payloads in publication order
        (:meth:`_ordered`), kept for a re-send after an outage."""
        tr = self._tr
        assert tr is not None
        core = self.core
        # A kill event silences the robot's agent (it forgets and waits for odometry);
        # a restart starts it afresh. Both go before the tick's states.
        for i, reason in core.take_resets():
            tr.publish(keys.ctl(self.run_id, f"restart/{i}"), encode(Shutdown(reason=reason)))
        observations = core.observe()
        # A robot whose token is gone but not yet confirmed lost (``confirm_s``) is waited
        # for too: the lockstep holds until it answers, comes back or is failed, instead
        # of running ahead at wall speed on its held command (26 ticks of misses at 30
        # robots), which made the tick it fails at depend on the host's speed.
        self._owed = {i for i in observations if i in self.agents_alive or i in self._confirming}
        self._beacon_owed = {}
        payloads = self._tick_payloads = self._ordered(observations)
        clock = Clock(k=core.k, t=core.t, dt=core.setup.dt)
        payloads.append((self._clock_key, encode(clock)))
        return payloads

    def _ordered(
        self, observations: dict[int, tuple[bytes, bytes | None]]
    ) -> list[tuple[str, bytes]]:
        """A tick's states and rx batches in the order they go out.

        Sim clock: each robot's rx before its state, on one session, so that its
        beacons are there when the state cues the agent to act. Wall clock: every
        state first, then the rx batches. An agent's clock rests on its newest state
        (docs/latency.md), so a state that waited behind rx batches made every beacon
        stamped on it look that much older: at 100 robots the publication takes
        ~6-8 ms, and robot 99's state went out after 199 messages instead of 99.
        """
        state_keys, rx_keys = self._state_keys, self._rx_keys
        if self.clock == "sim":
            payloads: list[tuple[str, bytes]] = []
            for i, (state, rx) in observations.items():
                if rx is not None:
                    payloads.append((rx_keys[i], rx))
                payloads.append((state_keys[i], state))
            return payloads
        payloads = [(state_keys[i], state) for i, (state, _) in observations.items()]
        payloads += [(rx_keys[i], rx) for i, (_, rx) in observations.items() if rx is not None]
        return payloads

    def _republish_tick(self) -> None:
        """Send this tick's observations again to the robots that still owe an answer
        (after an outage: what was published into the lost link is gone)."""
        assert self._tr is not None
        owed = {self._state_keys[i] for i in self._owed} | {self._rx_keys[i] for i in self._owed}
        for key, payload in self._tick_payloads:
            if key in owed:
                self._tr.publish(key, payload)

    def _ack(self, ack: InjectAck) -> None:
        assert self._tr is not None
        self._tr.publish(keys.ctl(self.run_id, "inject/ack"), encode(ack))

    # --- main ------------------------------------------------------------------------
    async def run(
        self,
        connect: list[str],
        ready_timeout: float = 60.0,
        on_finished: Callable[[dict], None] | None = None,
        progress_every: int = 10,
    ) -> dict:
        """Wait for the agents, run every tick, hand the metrics to `on_finished`.

        After the last tick the agents are told to shut down (so that they exit while
        the world summarises); `on_finished` writes the outputs while the session is
        still open; then the launcher is told (`ctl/done`, with the failure reason if
        anything raised). On failure, shutdown and done go out together.
        """
        raw = await Transport.open(connect)
        tr: Transport | SecureTransport = raw
        if self.keyring is not None:
            tr = SecureTransport(raw, self.keyring, counting(self.bad, log))
        own = keys.alive(self.run_id, "world", 0)
        if raw.alive_now(own):
            # Another world runs this run id: said before anything is sent (its done and
            # shutdown would end the other's agents, as a second world did).
            await tr.close()
            raise RunAborted(
                f"another world already runs {self.run_id!r} on this router (its token "
                f"{own} is up; a world that died holds it for its lease, ~10 s): a run "
                "has one world; give this one another --run-id"
            )
        self._tr = tr
        ok, reason = False, "aborted"
        try:
            self._subscribe(tr)
            # Declared while the agents start, not in the first tick's publication
            # (~0.6 s of it at 1000 robots).
            raw.declare_publishers([*self._rx_keys, *self._state_keys])
            await self._wait_ready(ready_timeout)
            self._t0 = time.perf_counter()
            if self.clock == "sim":
                await self._run_sim(progress_every)
            else:
                await self._run_realtime(progress_every)
            self.wall_s = time.perf_counter() - self._t0
            self._shutdown_agents(SHUTDOWN_DONE)
            self.core.finish()
            await self._collect_reports(REPORT_TIMEOUT_S)
            for reason, n in raw.drops.items():  # dropped unread by the transport (floods)
                if n:
                    self.bad.add(reason, n)
            metrics = self._summary()
            if on_finished is not None:
                on_finished(metrics)
            ok, reason = True, "done"
            return metrics
        except BaseException as exc:
            reason = f"{type(exc).__name__}: {exc}"
            if self._t0 is not None:  # an aborted run's wall time too, up to the abort
                self.wall_s = time.perf_counter() - self._t0
            raise
        finally:
            try:
                # LMST_SWARM_FAULT=world:no-done (tests): the `done` is lost, as it can be
                # when the session closes right after it.
                if os.environ.get("LMST_SWARM_FAULT") != "world:no-done":
                    tr.publish(
                        keys.ctl(self.run_id, "done"),
                        encode(Done(ok=ok, reason=reason, out_dir="")),
                    )
                self._shutdown_agents(reason)
            finally:
                await tr.close()

    def _subscribe(self, tr: Transport | SecureTransport) -> None:
        run = self.run_id
        tr.subscribe(keys.tx_all(run), self._on_tx)
        tr.subscribe(keys.cmd_all(run), self._on_cmd)
        tr.subscribe(keys.ctl(run, "agent_exit"), self._on_agent_exit)
        tr.subscribe(keys.ctl(run, "inject"), self._on_inject)
        tr.subscribe(keys.ctl_each(run, "report"), self._on_report)
        tr.subscribe(keys.ctl_each(run, "ready"), self._on_ready)
        tr.watch_alive(keys.alive_all(run), self._on_alive)
        tr.watch_link(self._on_link)
        tr.declare_alive(keys.alive(run, "world", 0))

    async def _wait_ready(self, ready_timeout: float) -> None:
        try:
            await asyncio.wait_for(self._all_alive.wait(), ready_timeout)
        except TimeoutError:
            gone = self.agents_alive | self._gone_before_start
            missing = sorted(set(range(self.core.setup.n)) - gone)
            silent = sorted(self.agents_alive - self._ready)
            parts = [f"{len(missing)} not present: {keys.compact_ids(missing)}"] if missing else []
            if silent:
                parts.append(
                    f"{len(silent)} present but never announced their configuration "
                    f"(ctl/ready): {keys.compact_ids(silent)}"
                )
            raise TimeoutError(
                f"agents not ready after {ready_timeout:.0f} s: {'; '.join(parts)}"
            ) from None
        self._raise_if_fatal()  # --on-agent-failure fail: an agent died before the start
        self._started = True
        n, failed = self.core.setup.n, len(self._gone_before_start)
        agreed = f", every one on configuration {self.digest[:16]}" if self.digest else ""
        if failed:
            msg = "%d agents ready%s, %d failed before the start; starting"
            log.warning(msg, n - failed, agreed, failed)
        else:
            log.info("all %d agents ready%s; starting (%s clock)", n, agreed, self.clock)

    async def _collect_reports(self, timeout: float) -> None:
        """After the shutdown: every present agent's report, or what came in ``timeout``."""
        if not self._reported >= self.agents_alive:
            try:
                await asyncio.wait_for(self._reports_in.wait(), timeout)
            except TimeoutError:
                missing = sorted(self.agents_alive - self._reported)
                log.warning("no report from the agents of robots %s", missing[:20])

    def _dropped(self) -> Counter[str]:
        """Drops by reason of this process and of every agent that reported."""
        by_reason = Counter(self.bad.as_dict())
        for report in self._reports.values():
            by_reason.update(report.dropped)  # reasons and counts checked by the codec
        return by_reason

    def world_time(self, now: float) -> float:
        """Realtime: the world's time (s) at perf_counter ``now``: the t of the last tick
        published plus the wall time since its publication began — the time base the
        agents stamp beacons in (their state's t plus the time since it arrived)."""
        assert self._time_base is not None
        t, since = self._time_base
        return t + (now - since)

    def _latency_metrics(self) -> dict[str, float | int | None]:
        """beacon_latency_ms_* (world/metric_table.py): null under the sim clock."""
        lat = self.beacon_latency.metrics("beacon_latency_ms")
        if self.clock == "sim":
            return dict.fromkeys(lat)
        if self.beacon_latency.negative:
            log.info(
                "%d of %d beacon latencies were negative (counted as 0)",
                self.beacon_latency.negative,
                self.beacon_latency.samples,
            )
        wait = self.beacon_loop_wait.metrics("wait_ms")
        ms = metric("beacon_latency_ms_max").format  # the summary's ms, "—" for none
        log.info(
            "beacon latency p50 %s, p99 %s ms to their arrival; then they waited for the "
            "world's loop: p50 %s, p99 %s, max %s ms",
            *(ms(lat[f"beacon_latency_ms_{q}"]) for q in ("p50", "p99")),
            *(ms(wait[f"wait_ms_{q}"]) for q in ("p50", "p99", "max")),
        )
        return lat

    def _summary(self) -> dict:
        # What the robots that reported published and the world never got (a robot with
        # no report says nothing: null when none reported, not 0).
        received = self._commands_received
        lost = [max(0, r.commands - received[i]) for i, r in self._reports.items()]
        metrics = self.core.summary(
            self.wall_s,
            dropped=self._dropped(),
            agents_reported=len(self._reported),
            commands_lost_in_transport=sum(lost) if lost else None,
            complete=True,
            authenticated=self.keyring is not None,
            **self._latency_metrics(),
            **self.faults.metrics(time.perf_counter()),
        )
        if self.core.k:
            phases = self.phase_s if self.clock == "sim" else self.rt_phase_s
            metrics["world_tick_ms"] = {
                name: 1e3 * total / self.core.k for name, total in phases.items()
            }
            if self.clock != "sim":
                metrics["world_tick_ms"]["overrun_fraction"] = self.rt_overruns / self.core.k
        return metrics

    def _shutdown_agents(self, reason: str) -> None:
        """Tell every agent (on its own key, MAC'd with its robot's key) and observers."""
        if not self._over:
            self._over = True
            tr = self._tr
            assert tr is not None
            payload = encode(Shutdown(reason=reason))
            for i in range(self.core.setup.n):
                tr.publish(keys.ctl(self.run_id, f"shutdown/{i}"), payload)
            tr.publish(keys.ctl(self.run_id, "shutdown"), payload)

    def _progress(self, every: int) -> None:
        """Every ``every`` ticks and at the end: where the run is, and the contact events
        and deadline misses so far (the launcher's progress bar shows them)."""
        core = self.core
        if core.k % every == 0 or core.done:
            assert self._tr is not None
            record = core.record
            progress = Progress(
                k=core.k,
                t=core.t,
                total_k=core.setup.ticks,
                collisions=int(record.metrics.computed()["collisions"]),
                deadline_misses=record.stats.deadline_misses,
            )
            self._tr.publish(keys.ctl(self.run_id, "progress"), encode(progress))

    # --- sim clock -----------------------------------------------------------------------
    async def _run_sim(self, every: int) -> None:
        core = self.core
        clock = time.perf_counter
        phases = self.phase_s
        # The last tick's accounting (metrics, trajectory, recording) is done once the
        # next tick is out, while the agents work on it, instead of holding back its
        # states (the same records, in the same order; WorldCore.flush_records).
        core.defer_records = True
        while not core.done:
            t0 = clock()
            self._answered.clear()
            self._publish_tick()
            self._check_answered()
            t1 = clock()
            core.flush_records()
            if core.k:
                self._progress(every)
            t2 = clock()
            await self._await_answers()
            self._raise_if_fatal()
            t3 = clock()
            core.advance()
            phases["observe_publish"] += t1 - t0
            phases["wait_agents"] += t3 - t2
            phases["advance"] += clock() - t3 + (t2 - t1)  # its accounting included
        self._progress(every)

    async def _await_answers(self) -> None:
        """Wait for this tick's answers: until all are in, or the deadline passes (a
        miss), holding through a transport outage (the tick is then sent again)."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.deadline_s
        while not self._answered.is_set():
            if self.faults.in_outage or (self._back_by is not None and self._away()):
                await self._recover()
                self._republish_tick()
                self._check_answered()
                deadline = loop.time() + self.deadline_s
                continue
            self._link_changed.clear()
            events = (self._answered, self._link_changed)
            waiters = [asyncio.ensure_future(e.wait()) for e in events]
            try:
                await asyncio.wait(
                    waiters, timeout=max(0.0, deadline - loop.time()), return_when="FIRST_COMPLETED"
                )
            finally:
                for w in waiters:
                    w.cancel()
            if not self._answered.is_set() and loop.time() >= deadline:
                self._deadline_missed()
                return

    async def _recover(self) -> None:
        """Hold the lockstep until the router link and every live agent are back."""
        timeout = self.policy.outage_timeout_s
        loop = asyncio.get_running_loop()
        give_up = loop.time() + timeout
        while self.faults.in_outage or self._away():
            self._raise_if_fatal()  # a robot failed meanwhile under `fail`
            self._link_changed.clear()
            remaining = give_up - loop.time()
            if remaining <= 0:
                away = self._away()
                raise RunAborted(
                    f"transport outage: {'the router' if self.faults.in_outage else 'agents'}"
                    f" not back after {timeout:g} s (robots away: {away[:10]})"
                )
            try:
                await asyncio.wait_for(self._link_changed.wait(), remaining)
            except TimeoutError:
                continue
        self._back_by = None
        log.info("tick %d: link and agents back; the tick is sent again", self.core.k)

    def _never_heard_hint(self) -> str:
        """Why a present agent may never have answered: the failure reason's hint."""
        short = f"a deadline of {self.deadline_s:g} s too short for a step"
        if self.keyring is None:
            return (
                "; its agent, though present, never sent a command (hung from the start? its "
                "messages authenticated (a swarm key) while this world runs --insecure? "
                f"{short}?)"
            )
        # Its token is up (tokens carry no MAC) but nothing it sent verified, or it could
        # not verify the world's states: the usual cause is an agent host given robot
        # keys derived from another swarm key.
        return (
            "; its agent, though present, never sent a command that verified in time (robot "
            f"keys from another swarm key? its log counts the world's messages it dropped; "
            f"or {short}?)"
        )

    def _deadline_missed(self) -> None:
        core = self.core
        late = core.missing()
        log.warning("tick %d: deadline %g s missed by %s", core.k, self.deadline_s, late)
        if self.events is not None:
            self.events.log(core.t, "deadline_miss", robots=late)
        for rid in late:
            n = self._missed[rid] = self._missed.get(rid, 0) + 1
            if n >= self.policy.missed_deadlines:
                reason = f"missed {n} consecutive deadlines" if n > 1 else "missed its deadline"
                if rid not in self._heard:
                    reason += self._never_heard_hint()
                self._agent_lost(rid, reason, missed_deadline=True)

    # --- realtime clock ------------------------------------------------------------------
    async def _run_realtime(self, every: int) -> None:
        core = self.core
        clock = time.perf_counter
        phases = self.rt_phase_s
        dt = core.setup.dt
        start = clock()
        while not core.done:
            await asyncio.sleep(0)  # what arrived while advancing goes into this tick
            self._raise_if_fatal()
            self._check_back()
            t0 = clock()
            self._time_base = (core.t, t0)  # the agents' time base: this tick's t, from now
            self._publish_tick()
            t1 = clock()
            target = start + (core.k + 1) * dt
            wait = target - clock()
            self.rt_overruns += wait <= 0.0
            self._note_behind(-wait, dt)
            await asyncio.sleep(max(0.0, wait))  # the wall clock itself
            t2 = clock()
            core.advance(stale_after=3)
            self._fail_silent()
            self._progress(every)
            phases["observe_publish"] += t1 - t0
            phases["receive_idle"] += t2 - t1
            phases["advance"] += clock() - t2
        if self._behind is not None:  # never caught up: the host cannot run it in real time
            late_s = clock() - (start + core.k * dt)
            log.warning(
                "the run ended %.2f s behind the wall clock: this host could not keep up "
                "with ΔT_c = %g s (world_tick_ms.overrun_fraction)",
                late_s,
                dt,
            )
            if self.events is not None:
                self.events.log(core.t, "world_behind_at_end", tick=core.k, behind_s=late_s)

    def _fail_silent(self) -> None:
        """Realtime: a live robot whose agent has sent no command for ``deadline_s`` of
        wall time is failed, as ``missed_deadlines`` misses fail one under the sim clock
        (the hint included when it never sent one: robot keys of another swarm key?).
        Its stale commands were only counted as deadline misses, in a run that said
        complete and not degraded. Not while the router link is down or its agents
        are coming back (``outage_timeout_s`` rules then)."""
        core, now = self.core, time.perf_counter()
        back = core.alive & ~self._alive_before  # the start, a restart, a fresh agent
        self._cmd_wall[back] = now
        self._alive_before = core.alive.copy()
        if self.faults.in_outage or self._back_by is not None:
            self._cmd_wall[:] = now  # nothing can arrive: each clock starts when it can
            return
        silent = np.flatnonzero(core.alive & (now - self._cmd_wall > self.deadline_s))
        for rid in silent.tolist():
            reason = f"sent no command for {self.deadline_s:g} s (the deadline, wall clock)"
            if rid not in self._heard:
                reason += self._never_heard_hint()
            self._agent_lost(rid, reason)

    def _note_behind(self, late_s: float, dt: float) -> None:
        """Realtime: a stalled world (``late_s`` behind the wall clock, more than
        :data:`BEHIND_NOTICE_S` and two periods) logs it and a ``world_behind`` event;
        once it is on time again, ``world_caught_up`` with the ticks it ran back to back.
        Those ticks used to show only in deadline misses and the overrun fraction."""
        core = self.core
        if self._behind is None and late_s > max(BEHIND_NOTICE_S, 2 * dt):
            self._behind = (core.k, late_s)
            log.warning(
                "the world is %.2f s (%d periods) behind the wall clock at t = %.2f s "
                "(stopped or starved of CPU?): running the missed ticks back to back on "
                "the agents' held commands",
                late_s,
                int(late_s / dt),
                core.t,
            )
            if self.events is not None:
                self.events.log(core.t, "world_behind", tick=core.k, behind_s=late_s)
        elif self._behind is not None and late_s <= 0.0:
            ticks = core.k - self._behind[0]
            log.info("the world has caught up with the wall clock after %d ticks", ticks)
            if self.events is not None:
                self.events.log(core.t, "world_caught_up", tick=core.k, ticks=ticks)
            self._behind = None

    def _check_back(self) -> None:
        """Realtime: agents not back ``outage_timeout_s`` after the link are failed."""
        if self._back_by is None or time.perf_counter() < self._back_by:
            return
        self._back_by = None
        for rid in self._away():
            self._agent_lost(rid, "did not come back after the transport outage")
