"""Controller solve time: compiled map + clarabel ``update`` vs plain ``problem.solve``.

Run ``python -m benchmarks.bench_controller [--repeats N] [--seed S]``; prints JSON.
Inputs are drawn like a swarm in the paper's setting (a_max = 0.1 m/s^2, v_max = 2 m/s,
s = 0.1 m): 3 logical neighbours within l^R and 6 sensed objects within l^s, a third of them
static obstacles. The same inputs (and parameter values) feed both solvers in one run.
"""

from __future__ import annotations

import argparse
import collections
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from agents.controller import (
    CompiledController,
    ControllerConfig,
    ControllerInput,
    SafeController,
    build_problem,
    compile_controller,
)

CONFIG = ControllerConfig(
    a_max=0.1, v_max=2.0, dt_c=0.1, beacon_period=0.5, comm_range=6.0, radius=0.1
)
SENSING_RANGE = 8.0  # m


def swarm_input(
    rng: np.random.Generator, n_neighbours: int = 3, n_sensed: int = 6
) -> ControllerInput:
    """One robot's view in a swarm with velocities spread around a common drift."""
    cfg = CONFIG

    def velocities(k: int, centre: np.ndarray) -> np.ndarray:
        v = centre + rng.uniform(-0.7, 0.7, (k, 2))
        return v / np.maximum(1.0, np.linalg.norm(v, axis=1) / cfg.v_max)[:, None]

    drift = rng.uniform(1.0, 1.4, 2)
    v_i = velocities(1, drift)[0]
    ang = rng.uniform(0, 2 * np.pi, n_neighbours)
    dist = rng.uniform(0.5, cfg.comm_range, n_neighbours)
    neighbour_rel = np.column_stack([np.cos(ang), np.sin(ang)]) * dist[:, None]
    ang = rng.uniform(0, 2 * np.pi, n_sensed)
    dist = rng.uniform(0.6, SENSING_RANGE, n_sensed)
    sensed_rel = np.column_stack([np.cos(ang), np.sin(ang)]) * dist[:, None]
    obstacle = rng.random(n_sensed) < 1 / 3
    sensed_vel = np.where(obstacle[:, None], 0.0, velocities(n_sensed, drift))
    return ControllerInput(
        v_i=v_i,
        neighbour_rel_pos=neighbour_rel,
        neighbour_vel=velocities(n_neighbours, drift),
        neighbour_radius=np.full(n_neighbours, cfg.radius),
        sensed_rel_pos=sensed_rel,
        sensed_vel=sensed_vel,
        sensed_radius=np.where(obstacle, 0.3, cfg.radius),
        sensed_a_max=np.where(obstacle, 0.0, cfg.a_max),
    )


def _percentiles(samples_ms: list[float]) -> dict[str, float]:
    arr = np.asarray(samples_ms)
    return {
        "p50_ms": round(float(np.percentile(arr, 50)), 4),
        "p99_ms": round(float(np.percentile(arr, 99)), 4),
        "mean_ms": round(float(arr.mean()), 4),
    }


def _time_steps(
    ctl: SafeController, inputs: list[ControllerInput]
) -> tuple[list[float], list[float]]:
    """Wall time of ``solve`` (as the agent pays it) and CPU time of the same calls."""
    wall, cpu = [], []
    for inp in inputs:
        c0 = time.thread_time()
        t0 = time.perf_counter()
        ctl.solve(inp)
        wall.append((time.perf_counter() - t0) * 1e3)
        cpu.append((time.thread_time() - c0) * 1e3)
    return wall, cpu


def bench_controller(
    repeats: int = 2000, seed: int = 0, baseline_repeats: int = 300
) -> dict[str, Any]:
    """Solve-time statistics of the compiled controller beside plain cvxpy, one run."""
    import cvxpy as cp

    rng = np.random.default_rng(seed)
    inputs = [swarm_input(rng) for _ in range(repeats)]

    t0 = time.perf_counter()
    compiled = compile_controller(CONFIG.l_max, CONFIG.s_max)
    compile_s = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "controller.npz"
        compiled.save(path)
        t0 = time.perf_counter()
        loaded = CompiledController.load(path)
        load_s = time.perf_counter() - t0
        size_kb = path.stat().st_size / 1024
    t0 = time.perf_counter()
    # The solver path is what is measured: the exact shortcut (no solve when eq. 17 is
    # already the program's solution) is reported on its own below.
    ctl = SafeController(CONFIG, loaded, shortcut=False)
    construct_s = time.perf_counter() - t0
    fresh = SafeController(CONFIG, loaded, reuse_solver=False, shortcut=False)
    with_shortcut = SafeController(CONFIG, loaded)

    for inp in inputs[:50]:  # warm-up
        ctl.solve(inp)
    wall, cpu = _time_steps(ctl, inputs)
    results = [ctl.solve(inp) for inp in inputs]
    fresh_wall, _ = _time_steps(fresh, inputs[:baseline_repeats])
    shortcut_wall, _ = _time_steps(with_shortcut, inputs)
    shortcut_taken = float(np.mean([with_shortcut.solve(i).status == "nominal" for i in inputs]))

    t0 = time.perf_counter()
    for inp in inputs[:baseline_repeats]:
        ControllerInput(
            v_i=inp.v_i,
            neighbour_rel_pos=inp.neighbour_rel_pos,
            neighbour_vel=inp.neighbour_vel,
            neighbour_radius=inp.neighbour_radius,
            sensed_rel_pos=inp.sensed_rel_pos,
            sensed_vel=inp.sensed_vel,
            sensed_radius=inp.sensed_radius,
            sensed_a_max=inp.sensed_a_max,
        )
    input_ms = (time.perf_counter() - t0) * 1e3 / baseline_repeats

    problem, params, variables = build_problem(CONFIG.l_max, CONFIG.s_max)
    plain, max_diff = [], 0.0
    for inp in inputs[:baseline_repeats]:
        values = ctl.parameter_values(inp)
        t0 = time.perf_counter()
        for name, value in values.items():
            params[name].value = value
        problem.solve(solver=cp.CLARABEL)
        plain.append((time.perf_counter() - t0) * 1e3)
        ours = ctl.solve(inp).u
        max_diff = max(max_diff, float(np.max(np.abs(variables["u"].value * CONFIG.a_max - ours))))

    ours_stats = _percentiles(wall)
    plain_stats = _percentiles(plain)
    return {
        "inputs": {"neighbours": 3, "sensed": 6, "l_max": CONFIG.l_max, "s_max": CONFIG.s_max},
        "repeats": repeats,
        "baseline_repeats": baseline_repeats,
        "compiled_update": ours_stats,
        "compiled_update_cpu": _percentiles(cpu),
        "compiled_fresh_solver": _percentiles(fresh_wall),
        "with_exact_shortcut": _percentiles(shortcut_wall),
        "shortcut_taken_fraction": round(shortcut_taken, 3),
        "plain_problem_solve": plain_stats,
        "speedup_p50": round(plain_stats["p50_ms"] / ours_stats["p50_ms"], 2),
        "speedup_p99": round(plain_stats["p99_ms"] / ours_stats["p99_ms"], 2),
        "iterations_p50": float(np.median([r.iterations for r in results])),
        "statuses": dict(collections.Counter(r.status for r in results)),
        "slack_active_fraction": round(float(np.mean([r.slack_active for r in results])), 3),
        "max_abs_u_diff_vs_plain": max_diff,
        "input_construction_ms": round(input_ms, 4),
        "compile_s": round(compile_s, 3),
        "cache_load_s": round(load_s, 4),
        "controller_construct_s": round(construct_s, 4),
        "cache_file_kb": round(size_kb, 1),
        **_cold_start(),
    }


_COLD_START = """
import sys, time, tempfile
t0 = time.perf_counter()
from agents.controller import ControllerConfig, ControllerInput, SafeController, load_or_compile
t1 = time.perf_counter()
ctl = SafeController(ControllerConfig(a_max=0.1, v_max=2.0, dt_c=0.1, beacon_period=0.5,
                     comm_range=6.0, radius=0.1), load_or_compile(sys.argv[1]))
ctl.solve(ControllerInput(v_i=[1.0, 1.0]))
t2 = time.perf_counter()
rss = next(l for l in open("/proc/self/status") if l.startswith("VmRSS")).split()[1]
print(t1 - t0, t2 - t1, "cvxpy" in sys.modules, int(rss) / 1024)
"""


def _cold_start() -> dict[str, Any]:
    """A fresh agent process on a warm cache: import, load, first solve (no cvxpy)."""
    with tempfile.TemporaryDirectory() as cache:
        subprocess.run([sys.executable, "-c", _COLD_START, cache], check=True, capture_output=True)
        out = subprocess.run(
            [sys.executable, "-c", _COLD_START, cache], check=True, capture_output=True, text=True
        ).stdout.split()
    imp = subprocess.run(
        [
            sys.executable,
            "-c",
            "import time; t=time.perf_counter(); import cvxpy; print(time.perf_counter()-t)",
        ],
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    return {
        "cold_agent_import_s": round(float(out[0]), 3),
        "cold_agent_load_and_first_solve_s": round(float(out[1]), 4),
        "cold_agent_imports_cvxpy": out[2] == "True",
        "cold_agent_rss_mb": round(float(out[3]), 1),
        "cvxpy_import_s": round(float(imp), 3),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeats", type=int, default=2000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    print(json.dumps(bench_controller(args.repeats, args.seed), indent=2))


if __name__ == "__main__":
    main()
