"""The agent process: one or more independent robots on one zenoh session.

Each robot keeps its own :class:`agents.robot.RobotAgent` and its own subscriptions
(`state/<id>`, `rx/<id>`, `clock`, its restart key); agents packed into one process
share nothing but the session. Under the sim clock a robot acts when it sees tick k
on `clock` (zenoh delivers the world's publications in order, so `state` k and
`rx` k are already here); under the wall clock it runs its own beacon timer (period
ΔT, random phase) and control timer (ΔT_c).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import time
from collections.abc import Sequence

from agents.robot import RobotAgent
from protocol import keys
from protocol.messages import (
    BadMessageCounter,
    Clock,
    RxBatch,
    Shutdown,
    State,
    decode_or_count,
    encode,
)
from protocol.transport import Transport

log = logging.getLogger("swarm.agent")


class AgentRunner:
    """Wires one robot to the transport and to a clock."""

    def __init__(
        self, agent: RobotAgent, tr: Transport, run_id: str, clock: str, bad: BadMessageCounter
    ) -> None:
        self.agent = agent
        self.id = agent.params.id
        self.tr = tr
        self.run = run_id
        self.clock = clock
        self.bad = bad
        self._state: State | None = None
        self._rx: RxBatch | None = None
        self._pending_clock: Clock | None = None
        self._t0 = time.monotonic()
        self._state_seen = self._t0
        self._tasks: list[asyncio.Task[None]] = []
        self._fault_tick = _fault_tick(self.id)

    def start(self) -> None:
        run, i = self.run, self.id
        self.tr.subscribe(keys.state(run, i), self._on_state)
        self.tr.subscribe(keys.rx(run, i), self._on_rx)
        self.tr.subscribe(keys.ctl(run, f"restart/{i}"), self._on_restart)
        if self.clock == "sim":
            self.tr.subscribe(keys.clock(run), self._on_clock)
        else:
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
            self.bad.count("id_mismatch")
            return
        self._state = st
        self._state_seen = time.monotonic()
        if self.clock == "realtime":
            self.agent.on_state(st)
        elif self._pending_clock is not None and self._pending_clock.k == st.k:
            self._act(self._pending_clock)

    def _on_rx(self, _key: str, payload: bytes) -> None:
        rx = decode_or_count(payload, RxBatch, self.bad, log)
        if rx is None:
            return
        if rx.id != self.id:
            self.bad.count("id_mismatch")
            return
        if self.clock == "realtime":
            self.agent.on_rx(rx, self._now())
        else:
            self._rx = rx

    def _on_restart(self, _key: str, payload: bytes) -> None:
        if decode_or_count(payload, Shutdown, self.bad, log) is not None:
            log.info("agent %d: restart", self.id)
            self.agent.reset()
            self._rx = None

    def _on_clock(self, _key: str, payload: bytes) -> None:
        clk = decode_or_count(payload, Clock, self.bad, log)
        if clk is None:
            return
        if self._state is not None and self._state.k == clk.k:
            self._act(clk)
        else:
            # This robot got no odometry for tick k (dead, or not yet here): wait for it.
            self._pending_clock = clk

    # --- sim clock --------------------------------------------------------------------
    def _act(self, clk: Clock) -> None:
        self._pending_clock = None
        st = self._state
        assert st is not None
        rx = self._rx if (self._rx is not None and self._rx.k == clk.k) else None
        self._rx = None
        if self._fault_tick is not None and clk.k >= self._fault_tick:
            log.error("agent %d: injected fault at tick %d (LMST_SWARM_FAULT)", self.id, clk.k)
            os._exit(3)
        beacon, cmd = self.agent.step_sim(clk.k, clk.t, st, rx)
        if beacon is not None:
            self.tr.publish(keys.tx(self.run, self.id), encode(beacon))
        self.tr.publish(keys.cmd(self.run, self.id), encode(cmd))

    # --- wall clock -------------------------------------------------------------------
    def _now(self) -> float:
        """Seconds since this agent started (its own clock; only differences matter)."""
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
            n += 1
            if self._state is None:
                continue
            b = self.agent.make_beacon(self._now())
            self.tr.publish(keys.tx(self.run, self.id), encode(b))

    async def _control_timer(self) -> None:
        p = self.agent.params
        loop = asyncio.get_running_loop()
        start = loop.time()
        n = 0
        while True:
            n += 1
            await asyncio.sleep(max(0.0, start + n * p.control_period - loop.time()))
            st = self._state
            if st is None:
                continue
            cmd = self.agent.control(st.k, self._now())
            self.tr.publish(keys.cmd(self.run, self.id), encode(cmd))


def _fault_tick(robot_id: int) -> int | None:
    """Fault injection for tests: LMST_SWARM_FAULT=agent:<id>:tick:<k> crashes that agent."""
    spec = os.environ.get("LMST_SWARM_FAULT", "")
    parts = spec.split(":")
    if len(parts) == 4 and parts[0] == "agent" and parts[2] == "tick" and parts[1] == str(robot_id):
        return int(parts[3])
    return None


async def run_agents(
    agents: Sequence[RobotAgent],
    connect: list[str],
    run_id: str,
    clock: str,
    world_timeout: float = 60.0,
) -> dict[str, int]:
    """Run `agents` until the world says shutdown or goes away; return bad-message counts."""
    for a in agents:
        a.warm_up()
    tr = await Transport.open(connect)
    bad = BadMessageCounter()
    stop = asyncio.Event()
    world_seen = asyncio.Event()
    runners = [AgentRunner(a, tr, run_id, clock, bad) for a in agents]
    try:

        def on_shutdown(_key: str, payload: bytes) -> None:
            msg = decode_or_count(payload, Shutdown, bad, log)
            if msg is not None:
                log.info("shutdown: %s", msg.reason)
                stop.set()

        def on_world(_key: str, alive: bool) -> None:
            if alive:
                world_seen.set()
            elif world_seen.is_set():
                log.warning("the world left; stopping")
                stop.set()

        tr.subscribe(keys.ctl(run_id, "shutdown"), on_shutdown)
        tr.watch_alive(keys.alive(run_id, "world", 0), on_world)
        for r in runners:
            r.start()
        try:
            await asyncio.wait_for(world_seen.wait(), world_timeout)
        except TimeoutError:
            raise TimeoutError(
                f"agents {[a.params.id for a in agents]}: no world after {world_timeout:.0f} s"
            ) from None
        await stop.wait()
        return bad.as_dict()
    finally:
        for r in runners:
            await r.stop()
        await tr.close()
