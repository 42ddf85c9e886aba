"""The agent process: one or more independent robots on one zenoh session.

Each robot keeps its own :class:`agents.robot.RobotAgent` and its own subscriptions
(`state/<id>`, `rx/<id>`, its restart key); agents packed into one process share
nothing but the session. In a process of at most :data:`DIRECT_MAX_AGENTS` agents
everything the world sends an agent is handled in the transport's direct handler, on
the zenoh receive thread, with no hop to the event loop (so it is authenticated in
arrival order). A packed process queues its samples for the loop instead: a hundred
steps in the receive callback would stall the process's link, and with it the
router's forwarding of the world's tick to every other process.

Under the sim clock a robot acts when its odometry for tick k arrives (zenoh delivers
the world's publications in order, and the world sends a robot's `rx` k before its
`state` k; `clock` carries the tick for everyone else). Under the wall clock an agent
runs its own beacon timer (period ΔT, random phase) and control timer (ΔT_c) on the
loop, while its odometry and beacons may arrive on the zenoh thread: a lock per robot
keeps the two apart, and nothing is published while it is held (a publication may
wait for the zenoh thread, which may be waiting for the lock).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import os
import socket
import threading
import time
from collections.abc import Callable, Sequence

from agents.robot import RobotAgent
from protocol import keys
from protocol.auth import Keyring, SecureTransport, counting
from protocol.messages import (
    MAX_REPORTED_REASONS,
    SHUTDOWN_DONE,
    AgentReport,
    BadMessageCounter,
    Ready,
    RxBatch,
    Shutdown,
    State,
    decode_or_count,
    encode,
)
from protocol.transport import AGENT_RUNTIME_MAX_AGENTS, Transport, TransportError

log = logging.getLogger("swarm.agent")

#: agents per process up to which their samples are handled on the zenoh thread (the
#: same bound as the process's zenoh runtime: protocol.transport.AGENT_RUNTIME)
DIRECT_MAX_AGENTS = AGENT_RUNTIME_MAX_AGENTS


#: the step's CPU time is read on one sim step in CPU_SAMPLE_EVERY: a read of a
#: thread's CPU clock takes the scheduler's run-queue lock, and with many busy
#: processes on 2 cores the two reads per step cost more wall time than the step's
#: own messages (measured: 1000 robots, 20 s, 18.2 -> 15.8 s without them; three
#: alternated pairs). The mean over 1 step in 16 is what the logs report.
CPU_SAMPLE_EVERY = 16


class AgentRunner:
    """Wires one robot to the transport and to a clock."""

    def __init__(
        self,
        agent: RobotAgent,
        tr: Transport | SecureTransport,
        run_id: str,
        clock: str,
        bad: BadMessageCounter,
        direct: bool = False,
    ) -> None:
        self.agent = agent
        self.direct = direct  # handle samples on the zenoh thread
        # Wall clock: the zenoh thread (state, rx, restart) against the loop's timers.
        self._lock = threading.Lock()
        self.id = agent.params.id
        self.tr = tr
        self.run = run_id
        self.clock = clock
        self._tx_key, self._cmd_key = keys.tx(run_id, self.id), keys.cmd(run_id, self.id)
        self.bad = bad
        self._state: State | None = None
        self._rx: RxBatch | None = None
        self._t0 = time.monotonic()
        self._state_seen = self._t0
        self._tasks: list[asyncio.Task[None]] = []
        self._fault_tick = _fault_tick(self.id)
        # Sim clock: the answer to the last tick, sent again if the world asks again
        # (after a transport outage the world re-sends a tick whose answers it lost).
        self._answered_k = -1
        self._answer: list[tuple[str, bytes]] = []
        self.beacons_sent = 0  # publications, for the world's count of losses in transport
        self.commands_sent = 0
        self.steps = 0  # sim ticks acted on, and the time spent in the robot's logic
        self.step_s = 0.0
        self.step_cpu_s = 0.0  # over the steps whose CPU time was sampled
        self.cpu_samples = 0

    def start(self) -> None:
        run, i = self.run, self.id
        # Under the wall clock only the newest odometry matters: a backlog on the loop
        # coalesces (a direct handler has no backlog). Under the sim clock every state
        # is the cue for its tick.
        sim, direct = self.clock == "sim", self.direct
        coalesce = not (sim or direct)
        self.tr.subscribe(keys.state(run, i), self._on_state, latest_only=coalesce, direct=direct)
        self.tr.subscribe(keys.rx(run, i), self._on_rx, direct=direct)
        self.tr.subscribe(keys.ctl(run, f"restart/{i}"), self._on_restart, direct=direct)
        self.tr.declare_publishers((self._tx_key, self._cmd_key))  # before the first tick
        if not sim:
            self._tasks.append(asyncio.create_task(self._beacon_timer()))
            self._tasks.append(asyncio.create_task(self._control_timer()))
        self.tr.declare_alive(keys.alive(run, "agent", i))

    async def stop(self) -> None:
        for task in self._tasks:
            task.cancel()
        for task in self._tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await task

    # --- inbound --------------------------------------------------------------------
    def _on_state(self, _key: str, payload: bytes) -> None:
        st = decode_or_count(payload, State, self.bad, log)
        if st is None:
            return
        if st.id != self.id:
            self.bad.add("id_mismatch")
            return
        if self.clock == "realtime":
            with self._lock:
                self._state, self._state_seen = st, time.monotonic()
                self.agent.on_state(st)
        else:
            # Sim clock: the world publishes a robot's rx k before its state k on one
            # session, so the odometry for tick k is this robot's cue to act.
            self._act(st)

    def _on_rx(self, _key: str, payload: bytes) -> None:
        rx = decode_or_count(payload, RxBatch, self.bad, log)
        if rx is None:
            return
        if rx.id != self.id:
            self.bad.add("id_mismatch")
            return
        if self.clock == "realtime":
            with self._lock:
                self.agent.on_rx(rx, self._now())
        else:
            self._rx = rx

    def _on_restart(self, _key: str, payload: bytes) -> None:
        """The world's ctl/restart/<id>: start afresh (reason "restart"), or forget and
        fall silent after a kill event (reason "kill"): no odometry comes for a dead
        robot, and without one the timers send nothing."""
        msg = decode_or_count(payload, Shutdown, self.bad, log)
        if msg is not None:
            log.info("agent %d: %s", self.id, msg.reason)
            with self._lock:
                self.agent.reset()
                # Its odometry too: the wall clock's timers wait for a fresh state
                # rather than act on a robot whose agent has forgotten it.
                self._state = None
                self._rx = None
                self._answered_k, self._answer = -1, []

    # --- sim clock --------------------------------------------------------------------
    def _act(self, st: State) -> None:
        if st.k == self._answered_k:  # the same tick again: the same answer again
            for key, payload in self._answer:
                self.tr.publish(key, payload)
            self.commands_sent += 1
            return
        rx = self._rx if (self._rx is not None and self._rx.k == st.k) else None
        self._rx = None
        if self._fault_tick is not None and st.k >= self._fault_tick:
            log.error("agent %d: injected fault at tick %d (LMST_SWARM_FAULT)", self.id, st.k)
            os._exit(3)
        sampled = self.steps % CPU_SAMPLE_EVERY == 0
        c0 = time.thread_time() if sampled else 0.0
        t0 = time.perf_counter()
        beacon, cmd = self.agent.step_sim(st.k, st.t, st, rx)
        self.step_s += time.perf_counter() - t0
        if sampled:
            self.step_cpu_s += time.thread_time() - c0
            self.cpu_samples += 1
        self.steps += 1
        answer = [(self._cmd_key, encode(cmd))]
        if beacon is not None:
            answer.insert(0, (self._tx_key, encode(beacon)))
        self._answered_k, self._answer = st.k, answer
        for key, payload in answer:
            self.tr.publish(key, payload)
        self.beacons_sent += beacon is not None
        self.commands_sent += 1

    # --- wall clock -------------------------------------------------------------------
    def _now(self) -> float:
        """Seconds since this agent started (its own clock; only differences matter).

        Wall clock: called with ``self._lock`` held (the state and its arrival time
        are set together under it)."""
        st = self._state
        # Stamp with the world's time base when known so that ages are comparable.
        if st is not None:
            return st.t + (time.monotonic() - self._state_seen)
        return time.monotonic() - self._t0

    async def _beacon_timer(self) -> None:
        p = self.agent.params
        loop = asyncio.get_running_loop()
        start = loop.time() + self.agent.beacon_phase_s
        n = 0
        while True:
            await asyncio.sleep(max(0.0, start + n * p.beacon_period - loop.time()))
            self._beacon_due()
            n = next_period(start, p.beacon_period, n, loop.time())

    def _beacon_due(self) -> None:
        """The beacon timer fired: a beacon, once there is odometry (the lock is never
        held while publishing)."""
        with self._lock:
            if self._state is None:
                return
            b = self.agent.make_beacon(self._now())
        self.tr.publish(self._tx_key, encode(b))
        self.beacons_sent += 1

    async def _control_timer(self) -> None:
        p = self.agent.params
        loop = asyncio.get_running_loop()
        start = loop.time()
        n = 1
        while True:
            await asyncio.sleep(max(0.0, start + n * p.control_period - loop.time()))
            self._control_due()
            n = next_period(start, p.control_period, n, loop.time())

    def _control_due(self) -> None:
        """The control timer fired: a command, once there is odometry."""
        with self._lock:
            st = self._state
            if st is None:
                return
            cmd = self.agent.control(st.k, self._now())
        self.tr.publish(self._cmd_key, encode(cmd))
        self.commands_sent += 1


def _fault_tick(robot_id: int) -> int | None:
    """Fault injection for tests: LMST_SWARM_FAULT=agent:<id>:tick:<k> crashes that
    agent at tick k; ``agent:<id>:start`` crashes it before it is ready (tick -1)."""
    spec = os.environ.get("LMST_SWARM_FAULT", "")
    parts = spec.split(":")
    if len(parts) >= 3 and parts[0] == "agent" and parts[1] == str(robot_id):
        if parts[2] == "start" and len(parts) == 3:
            return -1
        if parts[2] == "tick" and len(parts) == 4:
            return int(parts[3])
    return None


async def run_agents(
    agents: Sequence[RobotAgent],
    connect: list[str],
    run_id: str,
    clock: str,
    world_timeout: float = 60.0,
    outage_timeout: float = 30.0,
    keyring: Keyring | None = None,
    digest: str = "",
) -> dict[str, int]:
    """Run `agents` until the world says shutdown or goes away; return bad-message counts.

    Each time the world arrives, the process announces its robots and ``digest`` (of
    the configuration it resolved: deploy.config.role_digest) on ctl/ready/<first id>;
    the world starts once every robot's agent is present and announced its own digest.

    A vanished world token while this session's router link is down (or goes down
    a moment later) is a transport outage: the agents wait up to ``outage_timeout``
    s for the link and the world to come back (zenoh reconnects by itself), then go
    on. A vanished world while the link stays up means the world is gone: stop.
    """
    for a in agents:
        if _fault_tick(a.params.id) == -1:
            log.error("agent %d: injected fault before start (LMST_SWARM_FAULT)", a.params.id)
            os._exit(3)
        a.warm_up()
    raw = await Transport.open(connect)
    bad = BadMessageCounter()
    # Authenticated (keyring: this process's robots' keys) unless --insecure.
    tr = raw if keyring is None else SecureTransport(raw, keyring, counting(bad, log))
    direct = len(agents) <= DIRECT_MAX_AGENTS
    where = "on the zenoh receive thread" if direct else "on the event loop"
    what = "sim ticks" if clock == "sim" else "states and beacons"
    log.info("%d agent(s): %s handled %s", len(agents), what, where)
    runners = [AgentRunner(a, tr, run_id, clock, bad, direct) for a in agents]
    watch = _WorldWatch(tr, outage_timeout, on_arrival=_announcer(tr, run_id, agents, digest))
    loop = asyncio.get_running_loop()
    try:

        def on_shutdown(_key: str, payload: bytes) -> None:
            msg = decode_or_count(payload, Shutdown, bad, log)
            if msg is not None:
                log.info("shutdown: %s", msg.reason)
                watch.reason = msg.reason
                # With direct ticks this runs on the zenoh thread (like the ticks it
                # must stay in order with): the event is set on the loop.
                loop.call_soon_threadsafe(watch.stop.set)

        for a in agents:  # each on its own robot's key (MAC'd with that robot's key)
            tr.subscribe(keys.ctl(run_id, f"shutdown/{a.params.id}"), on_shutdown, direct=direct)
        tr.watch_link(watch.on_link)
        tr.watch_alive(keys.alive(run_id, "world", 0), watch.on_world)
        for r in runners:
            r.start()
        try:
            await asyncio.wait_for(watch.world_seen.wait(), world_timeout)
        except TimeoutError:
            raise TimeoutError(
                f"agents {[a.params.id for a in agents]}: no world after {world_timeout:.0f} s"
            ) from None
        await watch.stop.wait()
        if watch.error is not None:
            raise watch.error
        for reason, n in raw.drops.items():  # dropped unread by the transport (floods)
            if n:
                bad.add(reason, n)
        _report(tr, run_id, runners, bad)
        if watch.reason != SHUTDOWN_DONE:
            raise RunEndedEarly(
                "the world left without ending the run"
                if watch.reason is None
                else f"the run ended without completing: {watch.reason}"
            )
        return bad.as_dict()
    finally:
        watch.cancel()
        await _stop_runners(runners)
        await tr.close()


def _announcer(
    tr: Transport | SecureTransport, run_id: str, agents: Sequence[RobotAgent], digest: str
) -> Callable[[], None]:
    """What announces this process's robots to the world: for each, ctl/ready/<id> with
    the digest of its configuration and ``host:pid``, sent again each time the world
    comes. One message a robot, sealed with its key (SPEC §10: no robot speaks for
    another)."""
    process = f"{socket.gethostname()}:{os.getpid()}"
    ready = [
        (keys.ctl(run_id, f"ready/{a.params.id}"), encode(Ready(a.params.id, digest, process)))
        for a in agents
    ]

    def announce() -> None:
        try:
            for key, payload in ready:
                tr.publish(key, payload)
        except TransportError as exc:
            log.warning("ready not sent: %s", exc)

    return announce


async def _stop_runners(runners: Sequence[AgentRunner]) -> None:
    """Stop every runner and log what its robot's steps cost."""
    for r in runners:
        await r.stop()
        if r.steps:
            log.info(
                "agent %d: %d steps, %.3f ms per step in the robot's logic, "
                "CPU read on 1 step in %d (%.3f ms CPU)",
                r.id,
                r.steps,
                1e3 * r.step_s / r.steps,
                CPU_SAMPLE_EVERY,
                1e3 * r.step_cpu_s / r.cpu_samples,  # step 0 is always read
            )


def _report(
    tr: Transport | SecureTransport,
    run_id: str,
    runners: Sequence[AgentRunner],
    bad: BadMessageCounter,
) -> None:
    """Tell the world what each robot published (ctl/report/<id>, one a robot, sealed
    with its key), and what this process dropped (in its first robot's report)."""
    dropped = bad.as_dict()
    if len(dropped) > MAX_REPORTED_REASONS:  # the rest summed up: the message stays small
        top = sorted(dropped.items(), key=lambda kv: -kv[1])
        dropped = dict(top[: MAX_REPORTED_REASONS - 1])
        dropped["other"] = sum(n for _, n in top[MAX_REPORTED_REASONS - 1 :])
    try:
        for r in runners:
            report = AgentReport(r.id, r.beacons_sent, r.commands_sent, dropped)
            tr.publish(keys.ctl(run_id, f"report/{r.id}"), encode(report))
            dropped = {}
    except TransportError as exc:
        log.warning("report not sent: %s", exc)


class WorldLost(RuntimeError):
    """The world did not come back after a transport outage."""


def next_period(start: float, period: float, n: int, now: float) -> int:
    """The wall-clock timers' next period index after ``n`` (its time start + k·period)
    that is not already past at ``now``: the periods a stall missed (a stopped
    process, a starved core) are skipped, phase kept. They used to fire back to back: an
    agent stopped for 6 s sent 68 beacons and 68 commands within a second, each stamped
    with odometry as old as the stall."""
    return max(n + 1, math.floor((now - start) / period) + 1)


class RunEndedEarly(RuntimeError):
    """The run these agents served did not complete: the world ended it for a reason
    other than its last tick (a failed agent under `fail`, a refused configuration,
    an error), or went away without a word. The agent process exits non-zero."""


class _WorldWatch:
    """Tells a gone world (stop) from a transport outage (wait for it to come back).

    zenoh reports a token lost with a dying router link a moment before the link
    itself (measured), so a lost world token is judged ``CONFIRM_S`` later.
    """

    CONFIRM_S = 0.25

    def __init__(
        self,
        tr: Transport | SecureTransport,
        outage_timeout: float,
        on_arrival: Callable[[], None] = lambda: None,
    ) -> None:
        self.tr = tr
        self.outage_timeout = outage_timeout
        self.on_arrival = on_arrival  # the world's token came (the first time, or back)
        self.world_seen = asyncio.Event()
        self.stop = asyncio.Event()
        self.error: WorldLost | None = None
        self.reason: str | None = None  # the world's shutdown reason, if it said one
        self._world_here = False
        self._link_up = True
        self._timer: asyncio.TimerHandle | None = None

    def on_world(self, _key: str, alive: bool) -> None:
        arrived = alive and not self._world_here
        self._world_here = alive
        if alive:
            self.world_seen.set()
            self._cancel_timer()
            if arrived:
                self.on_arrival()
        elif self.world_seen.is_set():
            self._judge_later(self.CONFIRM_S)

    def on_link(self, up: bool) -> None:
        was_up, self._link_up = self._link_up, up
        if up == was_up:
            return
        if not up:
            log.warning("transport outage: lost the router; waiting for it to come back")
            if self.world_seen.is_set():
                self._judge_later(self.outage_timeout)
        else:
            log.warning("transport restored")

    def _judge_later(self, delay: float) -> None:
        self._cancel_timer()
        self._timer = asyncio.get_running_loop().call_later(delay, self._judge)

    def _judge(self) -> None:
        self._timer = None
        if self._world_here:
            return
        if self._link_up and self.tr.connected:
            log.warning("the world left; stopping")
        else:  # the outage's deadline passed with the router still gone
            self.error = WorldLost(f"no router for {self.outage_timeout:g} s; stopping")
        self.stop.set()

    def _cancel_timer(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None

    def cancel(self) -> None:
        self._cancel_timer()
