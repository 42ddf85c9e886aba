"""How a run's cost grows with the swarm: N robots at the paper's density.

    python benchmarks/bench_scale.py [--sizes 30,100,300,1000,3000] [--duration 20]
                                     [--control-period P] [--packing auto|K] [--no-inproc]
                                     [--repeats R]

(``--control-period`` sets ΔT = ΔT_c = P; without it the scenario's default, 0.1 s. The
README's table uses 0.5.)

For every N, `swarm run --robots N` (the paper scenario keeps its density: each side
scales by sqrt(N/30)) is run distributed and in process (`--backend inproc`, the
baseline) in the same session, each timed from the command's start. Reported per N:
the real-time factors and their ratio, where a world tick goes (observe and publish,
waiting for the agents, advancing: metrics.json `world_tick_ms`), the agents' step
time (their logs), the peak memory of the whole process tree (proportional set size,
sampled every 0.2 s from /proc, by the run id in the processes' titles), and the growth exponent of
each between consecutive sizes (log ratio of cost over log ratio of N).

`--repeats R` runs each N R times, distributed and in process alternated; a row then
reports the run of median wall time of each backend, every run's wall time and
real-time factor, and the ratio of the medians (timings on a shared 2-core host vary
by ±15 % from run to run, more than some of the differences the table is read for).

`--packing` is passed on as `--agents-per-process` (default `auto`: one process per
robot up to 100 robots, then 4 agent processes per core; deploy.config.auto_packing).
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import re
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
_STEP = re.compile(r"agent (\d+): (\d+) steps, ([0-9.]+) ms per step .*\(([0-9.]+) ms CPU\)")


def _tree_rss_mb(run_id: str) -> float:
    """Proportional set size (MB) summed over every process whose title names ``run_id``
    (PSS: pages the forked processes share with their zygote count once in all, not
    once per process as their RSS would)."""
    total = 0
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            cmd = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            if run_id not in cmd:
                continue
            for line in (entry / "smaps_rollup").read_text().splitlines():
                if line.startswith("Pss:"):
                    total += int(line.split()[1])
        except OSError:
            continue
    return total / 1024


def _run(args: list[str], out: Path, run_id: str) -> dict:
    peak = [0.0]
    done = threading.Event()

    def sample() -> None:
        while not done.wait(0.2):
            peak[0] = max(peak[0], _tree_rss_mb(run_id))

    sampler = threading.Thread(target=sample, daemon=True)
    t0 = time.perf_counter()
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "deploy.cli",
            "run",
            *args,
            "--run-id",
            run_id,
            "--out",
            str(out),
            "--quiet",
            "--no-figures",
        ],
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    sampler.start()
    _, stderr = proc.communicate(timeout=7200)
    wall = time.perf_counter() - t0
    done.set()
    sampler.join()
    if proc.returncode != 0:
        raise SystemExit(f"swarm run {' '.join(args)} failed:\n{stderr[-3000:]}")
    m = json.loads((out / "metrics.json").read_text())
    steps = [
        (int(g[1]), float(g[2]), float(g[3]))
        for log in (out / "logs").glob("agent*.log")
        for g in _STEP.findall(log.read_text(errors="replace"))
    ]
    total_steps = sum(s for s, _, _ in steps)
    return {
        "wall_s": round(wall, 2),
        "real_time_factor": round(m["duration_s"] / wall, 3),
        "world_tick_ms": {k: round(v, 2) for k, v in m.get("world_tick_ms", {}).items()},
        "agent_step_ms": round(sum(s * w for s, w, _ in steps) / total_steps, 3)
        if total_steps
        else None,
        "agent_step_cpu_ms": round(sum(s * c for s, _, c in steps) / total_steps, 3)
        if total_steps
        else None,
        "peak_pss_mb": round(peak[0], 1),
        "collisions": m["collisions"],
        "collisions_from_safe_starts": m.get("collisions_from_safe_starts"),
        "deadline_misses": m["deadline_misses"],
    }


def _growth(rows: list[dict], key: str, backend: str) -> list[float | None]:
    out: list[float | None] = []
    for a, b in itertools.pairwise(rows):
        va = a[backend].get(key) if backend in a else None
        vb = b[backend].get(key) if backend in b else None
        if not va or not vb:
            out.append(None)
            continue
        out.append(round(math.log(vb / va) / math.log(b["robots"] / a["robots"]), 2))
    return out


def _median_run(runs: list[dict]) -> dict:
    """The run of median wall time (the lower middle one of an even count), with every
    run's wall time and real-time factor."""
    ordered = sorted(runs, key=lambda r: r["wall_s"])
    chosen = dict(ordered[(len(ordered) - 1) // 2])
    chosen["wall_s_runs"] = [r["wall_s"] for r in runs]
    chosen["real_time_factor_runs"] = [r["real_time_factor"] for r in runs]
    return chosen


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--sizes", default="30,100,300,1000,3000")
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--control-period", type=float, default=None)
    ap.add_argument("--packing", default="auto")
    ap.add_argument("--no-inproc", action="store_true")
    ap.add_argument("--repeats", type=int, default=1, help="runs of every N, alternated")
    a = ap.parse_args()
    if a.repeats < 1:
        ap.error("--repeats must be >= 1")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in (int(x) for x in a.sizes.split(",")):
            common = ["--robots", str(n), "--duration", str(a.duration)]
            if a.control_period is not None:  # ΔT = ΔT_c, as the default
                common += ["--control-period", str(a.control_period)]
                common += ["--beacon-period", str(a.control_period)]
            row: dict = {"robots": n, "agents_per_process": a.packing}
            runs: dict[str, list[dict]] = {"zenoh": [], "inproc": []}
            for r in range(a.repeats):
                runs["zenoh"].append(
                    _run(
                        [*common, "--agents-per-process", a.packing],
                        Path(tmp) / f"z{n}-{r}",
                        f"scale-z{n}-{r}",
                    )
                )
                if not a.no_inproc:
                    runs["inproc"].append(
                        _run(
                            [*common, "--backend", "inproc"],
                            Path(tmp) / f"i{n}-{r}",
                            f"scale-i{n}-{r}",
                        )
                    )
            for backend, done in runs.items():
                if done:
                    row[backend] = _median_run(done)
            if not a.no_inproc:
                row["wall_ratio_zenoh_over_inproc"] = round(
                    row["zenoh"]["wall_s"] / row["inproc"]["wall_s"], 2
                )
                row["wall_ratio_runs"] = [
                    round(z["wall_s"] / i["wall_s"], 2)
                    for z, i in zip(runs["zenoh"], runs["inproc"], strict=True)
                ]
            rows.append(row)
            print(json.dumps(row), flush=True)
    report = {
        "rows": rows,
        "growth_exponents": {
            f"{backend}_{key}": _growth(rows, key, backend)
            for backend in ("zenoh", "inproc")
            for key in ("wall_s", "peak_pss_mb")
        },
    }
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
