"""Encode and decode of the per-tick messages, against the codec of a baseline commit.

    python benchmarks/bench_codec.py [--baseline REV] [--repeat 7] [--budget-s 0.05]
                                     [--real N] [--payloads FILE.pkl]

Times, in one run and interleaved, ``protocol/messages.py`` as it is in the work tree
and as it was at ``--baseline`` (loaded from ``git show REV:protocol/messages.py``
into a module of its own): building, encoding and decoding a Beacon, a State with
12 sensed objects, an RxBatch of 10 beacons and a Command, plus the world's spliced
producers (``encode_state_arrays``, ``pack_nested_beacon`` + ``encode_rx_batch``).
Both versions must produce the same bytes (checked). Each figure is the best of
``--repeat`` timeit runs (µs per call); ``ratio`` = current / baseline (< 1 is faster).
The default baseline is the commit before the schema was declared once (issue 9
item 5). Prints a table, then JSON.

``--real N`` adds the decoding of real payloads: every ``state`` and ``rx`` the robots
of an in-process run of the paper scenario with N robots receive (recorded by
benchmarks/bench_agent_step.py, or read from ``--payloads``, which is written if it
does not exist): the median over ``--repeat`` interleaved passes of µs per decode,
after checking that both codecs decode every payload to the same message.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import pickle
import statistics
import subprocess
import sys
import tempfile
import time
import timeit
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

#: the commit the declared schema started from (issue 9, item 5)
DEFAULT_BASELINE = "8d7533033460eea08c1bbc503cd3c16403b2df6f"
N_SENSED = 12
N_BEACONS = 10


def load_baseline(rev: str) -> ModuleType:
    """``protocol/messages.py`` at ``rev`` as a module named ``_baseline_messages``."""
    source = subprocess.run(
        ["git", "show", f"{rev}:protocol/messages.py"],
        cwd=REPO,
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    path = Path(tempfile.mkdtemp(prefix="bench_codec_")) / "_baseline_messages.py"
    path.write_text(source)
    spec = importlib.util.spec_from_file_location("_baseline_messages", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses resolve string annotations through it
    spec.loader.exec_module(module)
    return module


def _cases(m: ModuleType) -> dict[str, Callable[[], Any]]:
    """name -> zero-argument callable, over the codec module ``m``."""
    rng = np.random.default_rng(7)

    def beacon(i: int) -> Any:
        pos, vel = rng.uniform(-10, 10, 2), rng.uniform(-2, 2, 2)
        return m.Beacon(
            i, 40 + i, 20.0, (float(pos[0]), float(pos[1])), (float(vel[0]), float(vel[1])),
            8.0, 0.1, 2.0, 0.1, (i + 1, i + 2),
        )  # fmt: skip

    b = beacon(3)
    b_args = (b.id, b.seq, b.t, b.pos, b.vel, b.range, b.radius, b.v_max, b.a_max, b.lmst)
    b_bytes = m.encode(b)

    ids = np.arange(1, N_SENSED + 1)
    kinds = ["robot"] * (N_SENSED - 2) + ["obstacle"] * 2
    spos, svel = rng.uniform(-10, 10, (N_SENSED, 2)), rng.uniform(-2, 2, (N_SENSED, 2))
    srad = np.full(N_SENSED, 0.1)
    sensed = [
        m.Sensed(int(i), k, tuple(p.tolist()), tuple(v.tolist()), float(r))
        for i, k, p, v, r in zip(ids, kinds, spos, svel, srad, strict=True)
    ]
    state = m.State(0, 40, 20.0, (1.0, 2.0), (0.5, -0.5), sensed)
    s_bytes = m.encode(state)
    state_args = (0, 40, 20.0, (1.0, 2.0), (0.5, -0.5), ids, kinds, spos, svel, srad)
    assert m.encode_state_arrays(*state_args) == s_bytes

    beacons = tuple(beacon(i) for i in range(1, N_BEACONS + 1))
    rx = m.RxBatch(0, 40, 20.0, beacons)
    r_bytes = m.encode(rx)
    nested = [m.pack_nested_beacon(x) for x in beacons]
    assert m.encode_rx_batch(0, 40, 20.0, nested) == r_bytes

    cmd = m.Command(3, 40, (0.01, -0.02), 40, (1, 4), 6.5, 3.2, False, "ok", 0.8, 0.1)
    c_bytes = m.encode(cmd)
    c_args = (3, 40, (0.01, -0.02), 40, (1, 4), 6.5, 3.2, False, "ok", 0.8, 0.1)
    dec = m.decode
    return {
        "beacon build": lambda: m.Beacon(*b_args),
        "beacon encode": lambda: m.encode(b),
        "beacon decode": lambda: dec(b_bytes, m.Beacon),
        "state encode": lambda: m.encode(state),
        "state encode_state_arrays": lambda: m.encode_state_arrays(*state_args),
        "state decode": lambda: dec(s_bytes, m.State),
        "rx encode": lambda: m.encode(rx),
        "rx pack_nested_beacon ×10 + encode_rx_batch": lambda: m.encode_rx_batch(
            0, 40, 20.0, [m.pack_nested_beacon(x) for x in beacons]
        ),
        "rx decode": lambda: dec(r_bytes, m.RxBatch),
        "command build": lambda: m.Command(*c_args),
        "command encode": lambda: m.encode(cmd),
        "command decode": lambda: dec(c_bytes, m.Command),
        "_bytes": lambda: (b_bytes, s_bytes, r_bytes, c_bytes),
    }


def _best_us(fn: Callable[[], Any], budget_s: float) -> float:
    number, elapsed = 1, 0.0
    while elapsed < budget_s / 4:  # calibrate: one timeit run takes about budget/4..budget
        number *= 4
        elapsed = timeit.timeit(fn, number=number)
    return elapsed / number * 1e6


def real_payloads(robots: int, cache: Path | None) -> tuple[list[bytes], list[bytes]]:
    """The state and rx payloads every robot receives in a 20 s run of the paper scenario."""
    if cache is not None and cache.exists():
        with cache.open("rb") as fh:
            inputs = pickle.load(fh)
    else:
        sys.path.insert(0, str(REPO / "benchmarks"))
        from bench_agent_step import record

        from deploy.config import load_scenario, resolve, with_overrides

        overrides = {"robots": robots, "duration": 20.0, "control_period": 0.1, "seed": 0}
        inputs = record(resolve(with_overrides(load_scenario("paper"), **overrides)))
        if cache is not None:
            with cache.open("wb") as fh:
                pickle.dump(inputs, fh)
    states = [state for ticks in inputs.values() for (_, _, state, _) in ticks]
    rxs = [rx for ticks in inputs.values() for (_, _, _, rx) in ticks if rx is not None]
    return states, rxs


def time_real(
    old: ModuleType, new: ModuleType, payloads: tuple[list[bytes], list[bytes]], repeat: int
) -> dict[str, list[float]]:
    """name -> [baseline, current] median µs per decode over the real payloads."""
    cases = {
        "state decode (real)": ("State", payloads[0]),
        "rx decode (real)": ("RxBatch", payloads[1]),
    }
    for type_name, data in cases.values():
        for p in data:
            a, b = old.decode(p, getattr(old, type_name)), new.decode(p, getattr(new, type_name))
            if old.encode(a) != new.encode(b) or repr(a) != repr(b):
                raise SystemExit(f"the two codecs decode a {type_name} differently")
    runs: dict[str, list[list[float]]] = {name: [[], []] for name in cases}
    for _ in range(repeat):  # interleaved, so that load on the machine hits both
        for name, (type_name, data) in cases.items():
            for side, m in enumerate((old, new)):
                decode, expected = m.decode, getattr(m, type_name)
                start = time.perf_counter()
                for p in data:
                    decode(p, expected)
                runs[name][side].append((time.perf_counter() - start) / len(data) * 1e6)
    return {name: [statistics.median(r) for r in pair] for name, pair in runs.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", default=DEFAULT_BASELINE, help="git revision")
    parser.add_argument("--repeat", type=int, default=7)
    parser.add_argument("--budget-s", type=float, default=0.05, help="time per timeit run")
    parser.add_argument("--real", type=int, default=0, metavar="N", help="robots (0: none)")
    parser.add_argument("--payloads", type=Path, help="cache of the real payloads (pickle)")
    args = parser.parse_args()

    from protocol import messages as current

    baseline = load_baseline(args.baseline)
    old, new = _cases(baseline), _cases(current)
    if old.pop("_bytes")() != new.pop("_bytes")():
        raise SystemExit("the two codecs produce different bytes")
    best: dict[str, list[float]] = {name: [float("inf"), float("inf")] for name in new}
    for _ in range(args.repeat):  # interleaved, so that load on the machine hits both
        for name in new:
            best[name][0] = min(best[name][0], _best_us(old[name], args.budget_s))
            best[name][1] = min(best[name][1], _best_us(new[name], args.budget_s))
    if args.real:
        real = real_payloads(args.real, args.payloads)
        best.update(time_real(baseline, current, real, args.repeat))
    width = max(map(len, best))
    print(f"{'µs per call':<{width}}  baseline   current   ratio")
    rows = {}
    for name, (b, c) in best.items():
        rows[name] = {"baseline_us": round(b, 3), "current_us": round(c, 3), "ratio": c / b}
        print(f"{name:<{width}}  {b:8.2f}  {c:8.2f}  {c / b:6.3f}")
    print(json.dumps({"baseline": args.baseline, "results": rows}, indent=1))


if __name__ == "__main__":
    main()
