"""The realtime clock at scale: deadline misses and beacon latency against the targets.

    python benchmarks/bench_realtime.py [--robots 30,100] [--duration 20] [--packing K]
                                        [--repeats R] [--json OUT.json]

For every N, `swarm run --clock realtime --robots N --duration T` (the paper scenario
at its density) runs through the CLI as a subprocess, and its metrics.json gives:
deadline misses (count, and fraction of live robot-ticks), beacon latency p50/p99/max
(measured by the world, docs/latency.md), collisions, and where the world's period goes
(metrics.json `world_tick_ms`: observe and publish, advance, the rest of the period in
which it receives; the fraction of periods it overran). The CPU time of the whole
process tree (children's user + system, from the OS) over the run's wall time says how
loaded the machine was, and the CPU seconds by role (sampled from /proc every 0.2 s,
by the run id in the processes' titles: world, agents, router, the rest) say who
loaded it. Targets (the scale issue): < 1 % deadline misses and beacon
latency p99 < 20 ms; each is reported as met or missed, and by how much.

A run's tail moves with the machine's load (docs/performance.md): with ``--repeats R``
every size runs R times, the sizes alternated, and a summary per size gives every
run's p99 and misses, their medians and in how many runs each target held; the
targets are then judged on the medians (and the exit status with them).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections import defaultdict
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

#: the scale issue's targets
MAX_MISS_FRACTION = 0.01
MAX_P99_MS = 20.0


_TICK = os.sysconf("SC_CLK_TCK")


def _cpu_by_pid(run_id: str, seen: dict[int, tuple[str, float]]) -> None:
    """CPU seconds so far of every process titled `swarm <role> <run_id> ...`."""
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            cmd = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            if not cmd.startswith("swarm ") or f" {run_id}" not in cmd:
                continue
            stat = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        seen[int(entry.name)] = (cmd.split()[1], (int(stat[11]) + int(stat[12])) / _TICK)


def run(n: int, duration: float, out: Path, packing: str | None) -> dict:
    """One realtime run of ``n`` robots; its numbers and the targets' verdicts."""
    run_id = f"bench-rt-{n}-{os.getpid()}"
    args = ["run", "--clock", "realtime", "--robots", str(n), "--duration", str(duration)]
    if packing is not None:
        args += ["--agents-per-process", packing]
    cmd = [sys.executable, "-m", "deploy.cli", *args, "--out", str(out), "--quiet"]
    cmd += ["--no-figures", "--run-id", run_id]
    seen: dict[int, tuple[str, float]] = {}
    done = threading.Event()

    def sample() -> None:
        while not done.wait(0.2):
            _cpu_by_pid(run_id, seen)

    sampler = threading.Thread(target=sample, daemon=True)
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    sampler.start()
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=3600)
    wall = time.perf_counter() - t0
    done.set()
    sampler.join()
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        raise SystemExit(f"swarm {' '.join(args)} failed:\n{proc.stderr[-3000:]}")
    m = json.loads((out / "metrics.json").read_text())
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    by_role: dict[str, float] = defaultdict(float)
    for role, s in seen.values():
        by_role[role] += s
    by_role["rest"] = max(0.0, cpu - sum(by_role.values()))  # launcher, zygote, unsampled
    frac = m["deadline_miss_fraction"]
    p99 = m["beacon_latency_ms_p99"]
    return {
        "robots": n,
        "duration_s": m["duration_s"],
        "wall_total_s": round(wall, 2),
        "cpu_cores_busy": round(cpu / wall, 2),  # mean over the whole command, start-up too
        "cpu_s_by_role": {k: round(v, 1) for k, v in sorted(by_role.items())},
        "deadline_misses": m["deadline_misses"],
        "live_robot_ticks": m["live_robot_ticks"],
        "deadline_miss_fraction": frac,
        "beacon_latency_ms_p50": m["beacon_latency_ms_p50"],
        "beacon_latency_ms_p99": p99,
        "beacon_latency_ms_max": m["beacon_latency_ms_max"],
        "beacon_latency_samples": m["beacon_latency_samples"],
        "beacons_lost_in_transport": m["beacons_lost_in_transport"],
        "collisions": m["collisions"],
        "collisions_from_safe_starts": m["collisions_from_safe_starts"],
        "world_tick_ms": {k: round(v, 3) for k, v in m.get("world_tick_ms", {}).items()},
        **_targets(frac, p99),
    }


def _targets(frac: float | None, p99: float | None) -> dict[str, bool]:
    """Whether a miss fraction and a p99 (of one run, or medians) meet the targets."""
    return {
        "misses_ok": frac is not None and frac < MAX_MISS_FRACTION,
        "latency_ok": p99 is not None and p99 < MAX_P99_MS,
    }


def _verdict_lines(
    misses_ok: bool, frac: float | None, latency_ok: bool, p99: float | None
) -> tuple[str, str]:
    """The two target lines' verdicts: misses (%), then latency (ms)."""
    misses = None if frac is None else 100 * frac
    return (
        _verdict(misses_ok, misses, 100 * MAX_MISS_FRACTION, " %"),
        _verdict(latency_ok, p99, MAX_P99_MS, " ms"),
    )


def _verdict(ok: bool, value: float | None, limit: float, unit: str) -> str:
    if value is None:
        return "no data"
    if ok:
        return f"met ({value:.3g}{unit} < {limit:g}{unit})"
    return f"MISSED by {value - limit:.3g}{unit} ({value:.3g}{unit} vs < {limit:g}{unit})"


def report(r: dict) -> str:
    frac = r["deadline_miss_fraction"]
    w = r["world_tick_ms"]
    lines = [
        f"N = {r['robots']}: {r['duration_s']:g} s simulated, {r['wall_total_s']} s wall, "
        f"{r['cpu_cores_busy']} cores busy on average ({os.cpu_count()} on this machine)",
        f"  deadline misses      {r['deadline_misses']} of {r['live_robot_ticks']} robot-ticks"
        f" = {100 * frac:.3f} %"
        if frac is not None
        else "  deadline misses      —",
        f"  beacon latency (ms)  p50 {r['beacon_latency_ms_p50']:.1f}  p99 "
        f"{r['beacon_latency_ms_p99']:.1f}  max {r['beacon_latency_ms_max']:.1f}"
        f"  ({r['beacon_latency_samples']} beacons)"
        if r["beacon_latency_ms_max"] is not None
        else "  beacon latency       — (no samples)",
        f"  collisions           {r['collisions']} "
        f"({r['collisions_from_safe_starts']} from safe starts)",
        "  world period (ms)    "
        + "  ".join(f"{k} {v}" for k, v in w.items() if k != "overrun_fraction")
        + f"  overran {100 * w.get('overrun_fraction', 0.0):.1f} % of periods",
        "  CPU s by role        " + "  ".join(f"{k} {v}" for k, v in r["cpu_s_by_role"].items()),
    ]
    misses, latency = _verdict_lines(
        r["misses_ok"], frac, r["latency_ok"], r["beacon_latency_ms_p99"]
    )
    lines += ["  target < 1 % misses:  " + misses, "  target p99 < 20 ms:   " + latency]
    return "\n".join(lines)


def summary(rows: list[dict]) -> dict:
    """The runs of one size: every run's p99 and miss fraction, their medians, and in
    how many runs each target held; the verdicts on the medians."""
    p99s = [r["beacon_latency_ms_p99"] for r in rows]
    fracs = [r["deadline_miss_fraction"] for r in rows]
    p99 = statistics.median(p99s) if None not in p99s else None
    frac = statistics.median(fracs) if None not in fracs else None
    return {
        "robots": rows[0]["robots"],
        "runs": len(rows),
        "beacon_latency_ms_p99_runs": p99s,
        "deadline_miss_fraction_runs": fracs,
        "beacon_latency_ms_p99_median": p99,
        "deadline_miss_fraction_median": frac,
        "latency_ok_runs": sum(r["latency_ok"] for r in rows),
        "misses_ok_runs": sum(r["misses_ok"] for r in rows),
        **_targets(frac, p99),
    }


def summary_report(s: dict) -> str:
    runs = ", ".join(f"{x:.1f}" if x is not None else "—" for x in s["beacon_latency_ms_p99_runs"])
    misses, latency = _verdict_lines(
        s["misses_ok"],
        s["deadline_miss_fraction_median"],
        s["latency_ok"],
        s["beacon_latency_ms_p99_median"],
    )
    n = s["runs"]
    return "\n".join(
        [
            f"N = {s['robots']}, {n} runs: beacon latency p99 (ms) {runs}",
            f"  median p99 < 20 ms:     {latency}; met in {s['latency_ok_runs']} of {n} runs",
            f"  median misses < 1 %:   {misses}; met in {s['misses_ok_runs']} of {n} runs",
        ]
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--robots", default="100", help="comma-separated sizes (default 100)")
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--packing", default=None, help="--agents-per-process (default: auto)")
    ap.add_argument("--repeats", type=int, default=1, help="runs of every size, alternated")
    ap.add_argument("--json", type=Path, default=None, help="also write the rows here")
    a = ap.parse_args()
    if a.repeats < 1:
        ap.error("--repeats must be >= 1")
    sizes = [int(x) for x in a.robots.split(",")]
    rows: dict[int, list[dict]] = {n: [] for n in sizes}
    with tempfile.TemporaryDirectory() as tmp:
        for rep in range(a.repeats):
            for n in sizes:
                r = run(n, a.duration, Path(tmp) / f"n{n}-{rep}", a.packing)
                rows[n].append(r)
                print(report(r), flush=True)
    summaries = [summary(rows[n]) for n in sizes]
    if a.repeats > 1:
        for s in summaries:
            print(summary_report(s), flush=True)
    if a.json is not None:
        out = [r for n in sizes for r in rows[n]]
        a.json.write_text(json.dumps({"runs": out, "summaries": summaries}, indent=2))
    if not all(s["misses_ok"] and s["latency_ok"] for s in summaries):
        sys.exit(1)


if __name__ == "__main__":
    main()
