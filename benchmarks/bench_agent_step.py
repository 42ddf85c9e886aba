"""What one robot's tick costs inside an agent process, phase by phase, replayed.

    python benchmarks/bench_agent_step.py [--scenario paper] [--robots N] [--duration 20]
                                          [--control-period 0.1] [--seed 0]
                                          [--save FILE.npz] [--compare FILE.npz]

An in-process run (the paper scenario or ``--scenario``'s, sim clock) records the wire
payloads every robot receives at every tick (its `state` and, when beacons arrive, its `rx`). Each
robot's inputs are then replayed through a fresh agent, as the agent process handles
them: open the envelopes (authentication), decode, step (ingest, beacon, control),
encode, seal. Reported: µs per robot-tick for each phase (median over robots of the
mean per robot), and the share of the whole.

``--save`` writes every command (u, tx radius, net change) to a file; ``--compare``
checks the replayed commands against such a file from another version of the code
(for example a git worktree of an older commit) and prints the largest difference:
the check that a faster agent step gives the same commands.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from deploy.build import compiled_controller, make_agent  # noqa: E402
from deploy.config import load_scenario, resolve, with_overrides  # noqa: E402
from protocol import keys  # noqa: E402
from protocol.auth import Keyring, SecureTransport, new_swarm_key  # noqa: E402
from protocol.messages import RxBatch, State, decode, encode  # noqa: E402
from world.core import WorldCore, setup_from_config  # noqa: E402

RUN = "bench"
PHASES = ("open", "decode", "step", "encode", "seal")


def record(cfg) -> dict[int, list[tuple[int, float, bytes, bytes | None]]]:  # type: ignore[no-untyped-def]
    """Every robot's inputs of an in-process run: (k, t, state, rx) per tick."""
    compiled = compiled_controller(cfg)
    agents = {r.id: make_agent(cfg, r.id, compiled) for r in cfg.robots}
    world = WorldCore(setup_from_config(cfg))
    inputs: dict[int, list[tuple[int, float, bytes, bytes | None]]] = {i: [] for i in agents}
    while not world.done:
        k, t = world.k, world.t
        for i, (state, rx) in world.observe().items():
            inputs[i].append((k, t, state, rx))
            beacon, cmd = agents[i].step_sim(
                k, t, decode(state, State), decode(rx, RxBatch) if rx is not None else None
            )
            if beacon is not None:
                world.submit_beacon(decode(encode(beacon), type(beacon)))
            world.submit_command(decode(encode(cmd), type(cmd)))
        world.advance()
    return inputs


class _Sink:
    """A transport that keeps the last publication (SecureTransport's inner one)."""

    def publish(self, key: str, payload: bytes) -> None:
        self.last = payload


class _Robot:
    """One robot's replay: its agent, its transport and its sealed inputs."""

    def __init__(self, cfg, i: int, ticks, compiled, world_side, swarm_key) -> None:  # type: ignore[no-untyped-def]
        self.id = i
        self.agent = make_agent(cfg, i, compiled)
        self.agent.warm_up()
        self.tr = SecureTransport(
            _Sink(), Keyring.for_robots(RUN, swarm_key, [i]), lambda _r, _k: None
        )
        state_key, rx_key = keys.state(RUN, i), keys.rx(RUN, i)
        self.keys = (state_key, rx_key, keys.tx(RUN, i), keys.cmd(RUN, i))
        self.sealed = [
            (k, t, world_side.seal(state_key, s), world_side.seal(rx_key, r) if r else None)
            for k, t, s, r in ticks
        ]
        self.spent = dict.fromkeys(PHASES, 0.0)

    def tick(self, n: int) -> tuple[float, ...]:
        """The robot's n-th tick as its agent process handles it; its command."""
        clock, mine = time.perf_counter, self.tr
        state_key, rx_key, tx_key, cmd_key = self.keys
        k, t, s_env, r_env = self.sealed[n]
        t0 = clock()
        s_bytes = mine.open(state_key, s_env)
        r_bytes = mine.open(rx_key, r_env) if r_env is not None else None
        t1 = clock()
        st = decode(s_bytes, State)
        rx = decode(r_bytes, RxBatch) if r_bytes is not None else None
        t2 = clock()
        beacon, cmd = self.agent.step_sim(k, t, st, rx)
        t3 = clock()
        out = [encode(cmd)] if beacon is None else [encode(beacon), encode(cmd)]
        t4 = clock()
        for key, payload in zip(
            (cmd_key,) if beacon is None else (tx_key, cmd_key), out, strict=True
        ):
            mine.seal(key, payload)
        t5 = clock()
        for phase, dt in zip(PHASES, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4), strict=True):
            self.spent[phase] += dt
        return (self.id, k, *cmd.u, cmd.tx_radius, cmd.net_change, cmd.gain)


def replay(cfg, inputs, cold_mb: float = 0.0) -> tuple[dict[str, list[float]], np.ndarray]:  # type: ignore[no-untyped-def]
    """Per-phase mean µs per robot-tick (one entry per robot) and every command.

    ``cold_mb`` = 0: each robot's ticks back to back (its data stays in the caches).
    > 0: tick by tick over all robots, as the swarm runs them, writing ``cold_mb`` MB
    between two robot-ticks (not timed), as the other processes of a swarm do to the
    caches of a core between two ticks of one agent."""
    compiled = compiled_controller(cfg)
    swarm_key = new_swarm_key()
    world_side = SecureTransport(_Sink(), Keyring(RUN, swarm_key=swarm_key), lambda _r, _k: None)
    robots = [
        _Robot(cfg, i, ticks, compiled, world_side, swarm_key)
        for i, ticks in sorted(inputs.items())
    ]
    commands = []
    if cold_mb > 0:
        junk = np.zeros(max(1, int(cold_mb * 2**20) // 8))
        for n in range(max(len(r.sealed) for r in robots)):
            for r in robots:
                if n < len(r.sealed):
                    junk[::8] += 1.0  # every 64-byte line
                    commands.append(r.tick(n))
        commands.sort(key=lambda c: (c[0], c[1]))  # robot by robot, as the other order
    else:
        for r in robots:
            commands += [r.tick(n) for n in range(len(r.sealed))]
    per_phase = {p: [1e6 * r.spent[p] / len(r.sealed) for r in robots] for p in PHASES}
    return per_phase, np.array(commands, dtype=float)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenario", default="paper", help="a shipped name or a TOML file")
    ap.add_argument("--robots", type=int, help="N (default: the scenario's)")
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--control-period", type=float, default=0.1, help="ΔT_c = ΔT, s")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--save", type=Path)
    ap.add_argument("--compare", type=Path)
    ap.add_argument(
        "--cold",
        type=float,
        default=0.0,
        metavar="MB",
        help="replay tick by tick, writing MB of memory between robot-ticks (cold caches)",
    )
    args = ap.parse_args()
    cfg = resolve(
        with_overrides(
            load_scenario(args.scenario),
            robots=args.robots,
            duration=args.duration,
            control_period=args.control_period,
            beacon_period=args.control_period,  # ΔT = ΔT_c, as bench_world_tick sets it
            seed=args.seed,
        )
    )
    inputs = record(cfg)
    per_phase, commands = replay(cfg, inputs, args.cold)
    med = {p: statistics.median(v) for p, v in per_phase.items()}
    total = sum(med.values())
    ticks = sum(len(v) for v in inputs.values())
    print(
        f"{args.scenario}: {cfg.world.robots} robots, {ticks} robot-ticks, "
        f"ΔT_c = {args.control_period} s"
        + (f", caches cold ({args.cold:g} MB written between robot-ticks)" if args.cold else "")
    )
    print("| phase | µs per robot-tick (median over robots) | share |")
    print("| --- | --- | --- |")
    for p in PHASES:
        print(f"| {p} | {med[p]:.1f} | {100 * med[p] / total:.0f} % |")
    print(f"| all | {total:.1f} | |")
    if args.save:
        np.savez_compressed(args.save, commands=commands)
        print(f"commands saved to {args.save}")
    if args.compare:
        other = np.load(args.compare)["commands"]
        if other.shape != commands.shape:
            print(f"DIFFERENT: {other.shape} commands there, {commands.shape} here")
            sys.exit(1)
        diff = float(np.max(np.abs(other - commands))) if commands.size else 0.0
        print(f"largest difference from {args.compare}: {diff:.3g}")
        if not diff <= 1e-9:
            sys.exit(1)


if __name__ == "__main__":
    main()
