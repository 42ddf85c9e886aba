"""`--backend inproc`: the same agents and world in one process, without zenoh.

Every message still goes through the wire codec (encode, then decode) so that the
agents see exactly the values a distributed run delivers; under `--clock sim` this
backend is the oracle the zenoh run must match bit for bit, and the baseline for
the messaging layer's overhead.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TypeVar

from agents.robot import RobotAgent
from deploy.build import compiled_controller, make_agent
from deploy.config import SwarmConfig
from deploy.roles import tick_gc
from protocol.messages import RxBatch, State, decode, encode
from world.core import WorldCore, setup_from_config
from world.recorder import EventLog

T = TypeVar("T")


def _wire(msg: T) -> T:
    return decode(encode(msg), type(msg))  # type: ignore[arg-type]


def run_inproc(
    cfg: SwarmConfig,
    event_log: EventLog | None = None,
    progress: Callable[[int, int], None] | None = None,
    on_core: Callable[[WorldCore], None] | None = None,
) -> WorldCore:
    """Run the whole swarm in this process under the sim clock; return the world.

    ``on_core`` is called with the world before its first tick (to attach a recording).
    """
    if cfg.clock != "sim":
        raise ValueError("clock: the in-process backend runs the sim clock only")
    compiled = compiled_controller(cfg) if cfg.agent.controller == "safe" else None
    agents = {r.id: make_agent(cfg, r.id, compiled) for r in cfg.robots}
    world = WorldCore(setup_from_config(cfg), event_log)
    if on_core is not None:
        on_core(world)
    total = world.setup.ticks
    with tick_gc():  # as in the world and agent processes
        _loop(world, agents, progress, total)
    world.finish()
    return world


def _loop(
    world: WorldCore,
    agents: dict[int, RobotAgent],
    progress: Callable[[int, int], None] | None,
    total: int,
) -> None:
    """The ticks: every live robot's step on its wire inputs, then the world's advance."""
    while not world.done:
        k, t = world.k, world.t
        for i, _why in world.take_resets():  # as the agents' runtime does
            agents[i].reset()
        for i, (state, rx) in world.observe().items():
            beacon, cmd = agents[i].step_sim(
                k, t, decode(state, State), decode(rx, RxBatch) if rx is not None else None
            )
            if beacon is not None:
                world.submit_beacon(_wire(beacon))
            world.submit_command(_wire(cmd))
        world.advance()
        if progress is not None:
            progress(world.k, total)
