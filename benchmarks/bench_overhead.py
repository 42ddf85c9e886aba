"""What this round's safety nets cost the default `swarm run`, measured in one session.

    python benchmarks/bench_overhead.py [--repeats 3] [--baseline REV] [--robots 30]

Alternates, ``--repeats`` times, three versions of the default distributed run (paper
scenario, seed 0, 60 s, one process per robot, ΔT = ΔT_c = ``--period``, 0.5 s by
default: the baseline's own default, so that all three run the same swarm), each timed
from the command's start:

- ``default``: today's `swarm run` (authenticated messages, recording.mcap, supervisor);
- ``insecure``: the same with ``--insecure`` (no message authentication);
- ``baseline``: the code of git revision ``--baseline`` (default: the commit this
  round started from), checked out into a temporary worktree and run with the same
  interpreter and packages.

Prints the median wall time of each and the ratios default/insecure (the cost of
authentication; target < 1.10) and default/baseline (the whole round's cost; "as fast
as before"). The machine is shared: compare ratios within one run, not across runs.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
ROUND_START = "cf6f78c"  # the main of the faults/trust/security round, before it


def _run(tree: Path, args: list[str], out: Path) -> float:
    t0 = time.perf_counter()
    env = {**os.environ, "PYTHONPATH": str(tree)}
    proc = subprocess.run(
        [sys.executable, "-m", "deploy.cli", "run", *args, "--out", str(out), "--quiet"],
        cwd=tree,
        env=env,
        capture_output=True,
        text=True,
        timeout=1800,
        check=False,
    )
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"{tree}: swarm run {' '.join(args)} failed:\n{proc.stderr[-3000:]}")
    return wall


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--baseline", default=ROUND_START)
    ap.add_argument("--robots", type=int, default=30)
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument(
        "--period",
        type=float,
        default=0.5,
        help="ΔT = ΔT_c for all three, s (default 0.5: the baseline's own default period, "
        "so that the same run is compared)",
    )
    a = ap.parse_args()
    common = ["--robots", str(a.robots), "--duration", str(a.duration), "--no-figures"]
    common += ["--control-period", str(a.period), "--beacon-period", str(a.period)]
    walls: dict[str, list[float]] = {"default": [], "insecure": [], "baseline": []}
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp) / "baseline"
        subprocess.run(
            ["git", "worktree", "add", "--detach", str(base), a.baseline],
            cwd=REPO,
            check=True,
            capture_output=True,
        )
        try:
            for rep in range(a.repeats):
                walls["default"].append(_run(REPO, common, Path(tmp) / f"d{rep}"))
                walls["insecure"].append(_run(REPO, [*common, "--insecure"], Path(tmp) / f"i{rep}"))
                walls["baseline"].append(_run(base, common, Path(tmp) / f"b{rep}"))
        finally:
            subprocess.run(
                ["git", "worktree", "remove", "--force", str(base)], cwd=REPO, check=False
            )
    med = {k: statistics.median(v) for k, v in walls.items()}
    report = {
        "robots": a.robots,
        "duration_s": a.duration,
        "baseline_rev": a.baseline,
        "period_s": a.period,
        "median_wall_s": {k: round(v, 3) for k, v in med.items()},
        "real_time_factor": {k: round(a.duration / v, 2) for k, v in med.items()},
        "all_wall_s": {k: [round(w, 3) for w in v] for k, v in walls.items()},
        "authentication_cost_ratio": round(med["default"] / med["insecure"], 3),
        "round_cost_ratio": round(med["default"] / med["baseline"], 3),
    }
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
