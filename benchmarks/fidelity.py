"""Paper fidelity over many seeds: which control period ΔT_c may be the default.

    python benchmarks/fidelity.py [--seeds 20] [--periods 0.1,0.5] [--beacon-period 0.5]
                                  [--jobs 2] [--duration 60]

Runs the paper scenario (30 robots, safe random starts, 60 s) in process for every
seed and control period (ΔT = ΔT_c unless --beacon-period fixes ΔT), and prints, per
period: collisions from safe starts (total, and seeds with any), initial unsafe pairs,
convergence time (median, max, seeds that did not converge: final spread >= 0.05 m/s),
closest gap and the rule of docs/parameters.md — a default must converge on at least
19 of 20 seeds with 0 collisions from safe starts on all. Also a markdown table.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _case(period: float, seed: int, duration: float, out: Path, beacon: float | None) -> dict:
    args = [
        "--no-figures",
        *("--backend", "inproc", "--seed", str(seed), "--duration", str(duration)),
        *("--control-period", str(period), "--beacon-period", str(beacon or period)),
    ]
    proc = subprocess.run(
        [sys.executable, "-m", "deploy.cli", "run", *args, "--out", str(out), "--quiet"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=3600,
        check=False,
    )
    if proc.returncode != 0:
        raise SystemExit(f"period {period} seed {seed} failed:\n{proc.stderr[-2000:]}")
    m = json.loads((out / "metrics.json").read_text())
    return {"period": period, "seed": seed, **{k: m.get(k) for k in _KEYS}}


_KEYS = (
    "collisions",
    "collisions_from_safe_starts",
    "initial_unsafe_pairs",
    "convergence_time_s",
    "velocity_spread_final",
    "min_separation_m",
    "lmst_connected_fraction",
)


def _summary(rows: list[dict], seeds: int) -> dict:
    conv = [r["convergence_time_s"] for r in rows if r["convergence_time_s"] is not None]
    unconverged = [r["seed"] for r in rows if r["convergence_time_s"] is None]
    collided = [r["seed"] for r in rows if r["collisions_from_safe_starts"]]
    return {
        "seeds": seeds,
        "collisions_from_safe_starts": sum(r["collisions_from_safe_starts"] or 0 for r in rows),
        "seeds_with_collisions": collided,
        "initial_unsafe_pairs": sum(r["initial_unsafe_pairs"] or 0 for r in rows),
        "convergence_median_s": statistics.median(conv) if conv else None,
        "convergence_max_s": max(conv) if conv else None,
        "unconverged_seeds": unconverged,
        "closest_gap_m": min(r["min_separation_m"] for r in rows),
        "rule_holds": len(unconverged) <= seeds // 20 and not collided,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--periods", default="0.1,0.5")
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--beacon-period", type=float, default=None, help="ΔT, s (default: ΔT = ΔT_c)")
    a = ap.parse_args()
    periods = [float(p) for p in a.periods.split(",")]
    with tempfile.TemporaryDirectory() as tmp, ThreadPoolExecutor(a.jobs) as pool:
        futures = [
            pool.submit(_case, p, s, a.duration, Path(tmp) / f"{p}-{s}", a.beacon_period)
            for p in periods
            for s in range(a.seeds)
        ]
        rows = [f.result() for f in futures]
    report = {str(p): _summary([r for r in rows if r["period"] == p], a.seeds) for p in periods}
    print(json.dumps({"summary": report, "cases": rows}, indent=2))
    beacon = f"ΔT = {a.beacon_period:g} s" if a.beacon_period else "ΔT = ΔT_c"
    print(
        f"\n| ΔT_c ({beacon}) | collisions from safe starts | initial unsafe pairs | "
        "convergence median / max (s) | unconverged seeds | closest gap (m) | rule |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for p, s in report.items():
        med = "—" if s["convergence_median_s"] is None else f"{s['convergence_median_s']:.1f}"
        top = "—" if s["convergence_max_s"] is None else f"{s['convergence_max_s']:.1f}"
        print(
            f"| {p} s | {s['collisions_from_safe_starts']} | {s['initial_unsafe_pairs']} | "
            f"{med} / {top} | {len(s['unconverged_seeds'])} of {a.seeds} "
            f"{s['unconverged_seeds'] or ''} | {s['closest_gap_m']:.3f} | "
            f"{'holds' if s['rule_holds'] else 'fails'} |"
        )


if __name__ == "__main__":
    main()
