"""Cost of one local LMST (node + 20 neighbours) against a networkx baseline.

Each repeat draws a fresh neighbourhood: 20 neighbours uniform in the disk of
radius l around the node (so all are one-hop neighbours), random distinct ids.
Timed: ``agents.topology.lmst_neighbors`` on the id -> position mapping, and the
baseline ``networkx.minimum_spanning_tree`` including the construction of the same
visible graph (edge iff distance <= l, weight = distance) from that mapping. The
two results are checked to agree. Run: ``python benchmarks/bench_lmst.py``.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import time

import networkx as nx
import numpy as np

from agents.topology import lmst_neighbors

NEIGHBOURS = 20
COMM_RANGE_M = 250.0


def _neighbourhood(rng: np.random.Generator) -> tuple[int, dict[int, tuple[float, float]]]:
    ids = rng.choice(10_000, size=NEIGHBOURS + 1, replace=False).tolist()
    rho = COMM_RANGE_M * np.sqrt(rng.random(NEIGHBOURS))
    phi = 2.0 * np.pi * rng.random(NEIGHBOURS)
    centre = rng.uniform(-1000.0, 1000.0, 2)
    pos = {ids[0]: (float(centre[0]), float(centre[1]))}
    for k in range(NEIGHBOURS):
        pos[ids[k + 1]] = (
            float(centre[0] + rho[k] * np.cos(phi[k])),
            float(centre[1] + rho[k] * np.sin(phi[k])),
        )
    return ids[0], pos


def _networkx_lmst(node: int, pos: dict[int, tuple[float, float]]) -> set[int]:
    graph = nx.Graph()
    graph.add_nodes_from(pos)
    for a, b in itertools.combinations(pos, 2):
        d = math.dist(pos[a], pos[b])
        if d <= COMM_RANGE_M:
            graph.add_edge(a, b, weight=d)
    return set(nx.minimum_spanning_tree(graph).neighbors(node))


def _percentiles_us(samples_ns: list[int]) -> dict[str, float]:
    arr = np.asarray(samples_ns, dtype=np.float64) / 1e3
    return {"p50_us": float(np.percentile(arr, 50)), "p99_us": float(np.percentile(arr, 99))}


def bench_lmst(repeats: int = 2000, seed: int = 0) -> dict:
    """Time ``repeats`` local LMSTs and the networkx baseline, interleaved.

    Returns a dict with p50/p99 in µs for both, the ratios baseline / ours, and the
    number of disagreements (expected 0; random distances have no ties).
    """
    if repeats < 1:
        raise ValueError(f"repeats: must be >= 1, got {repeats}")
    rng = np.random.default_rng(seed)
    hoods = [_neighbourhood(rng) for _ in range(repeats)]
    for node, pos in hoods[:20]:  # warm-up (imports, caches)
        lmst_neighbors(node, pos, COMM_RANGE_M)
        _networkx_lmst(node, pos)
    ours: list[int] = []
    baseline: list[int] = []
    mismatches = 0
    clock = time.perf_counter_ns
    for node, pos in hoods:
        t0 = clock()
        result = lmst_neighbors(node, pos, COMM_RANGE_M)
        t1 = clock()
        reference = _networkx_lmst(node, pos)
        t2 = clock()
        ours.append(t1 - t0)
        baseline.append(t2 - t1)
        mismatches += result != reference
    mine = _percentiles_us(ours)
    theirs = _percentiles_us(baseline)
    return {
        "repeats": repeats,
        "seed": seed,
        "neighbours": NEIGHBOURS,
        "lmst_neighbors": mine,
        "networkx_mst": theirs,
        "ratio_p50": theirs["p50_us"] / mine["p50_us"],
        "ratio_p99": theirs["p99_us"] / mine["p99_us"],
        "mismatches": mismatches,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=2000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    print(json.dumps(bench_lmst(args.repeats, args.seed), indent=2))


if __name__ == "__main__":
    main()
