"""The whole swarm: real-time factor of `swarm run`, distributed vs in-process.

    python benchmarks/bench_swarm.py [--robots 30] [--duration 60] [--repeats 1]

Runs the paper scenario with the zenoh backend (router, world, one process per
robot) and with the in-process backend (the baseline: the same agent and world code
without messaging), both timed from the command's start (start-up included), and
prints JSON for the median run (by distributed wall time) — wall times, real-time
factors, the messaging overhead ratio, and the target checks of the README (0
collisions, bounds, final spread, LMST degree) — plus the real-time factors of all runs.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _run(args: list[str], out: Path) -> tuple[float, dict]:
    t0 = time.perf_counter()
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "deploy.cli",
            "run",
            *args,
            "--out",
            str(out),
            "--quiet",
            "--no-figures",
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=1800,
        check=False,
    )
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"swarm run {' '.join(args)} failed:\n{proc.stderr[-3000:]}")
    return wall, json.loads((out / "metrics.json").read_text())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--robots", type=int, default=30)
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--agents-per-process", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=1)
    a = ap.parse_args()
    common = ["--robots", str(a.robots), "--duration", str(a.duration), "--seed", str(a.seed)]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for rep in range(a.repeats):
            wall_i, m_i = _run([*common, "--backend", "inproc"], Path(tmp) / f"inproc-{rep}")
            wall_z, m_z = _run(
                [*common, "--agents-per-process", str(a.agents_per_process)],
                Path(tmp) / f"zenoh-{rep}",
            )
            rows.append((wall_i, wall_z, m_i, m_z))
    all_z = sorted(r[1] for r in rows)
    all_i = sorted(r[0] for r in rows)
    wall_i, wall_z, m_i, m_z = sorted(rows, key=lambda r: r[1])[len(rows) // 2]  # the median run
    keys = (
        "collisions",
        "max_speed",
        "max_accel",
        "velocity_spread_final",
        "physical_connected_fraction",
        "lmst_connected_fraction",
        "mean_logical_degree",
        "mean_physical_degree",
        "qp_solve_ms_p50",
        "qp_solve_ms_p99",
        "transmit_power_ratio",
    )
    report = {
        "robots": a.robots,
        "duration_s": a.duration,
        "agents_per_process": a.agents_per_process,
        "inproc_wall_s": round(wall_i, 3),
        "zenoh_wall_s": round(wall_z, 3),
        "inproc_real_time_factor": round(a.duration / wall_i, 2),
        "zenoh_real_time_factor": round(a.duration / wall_z, 2),
        "messaging_overhead_ratio": round(wall_z / wall_i, 2),
        "zenoh_real_time_factor_all_runs": [round(a.duration / w, 2) for w in all_z],
        "inproc_real_time_factor_all_runs": [round(a.duration / w, 2) for w in all_i],
        "zenoh_world_tick_ms": {k: round(v, 2) for k, v in m_z.get("world_tick_ms", {}).items()},
        "zenoh_tick_loop_s": round(m_z["wall_s"], 3),
        "same_trajectory_metrics": all(m_i[k] == m_z[k] for k in keys if "qp_solve" not in k),
        "zenoh": {k: m_z.get(k) for k in keys},
    }
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
