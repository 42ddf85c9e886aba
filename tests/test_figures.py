"""Tests of deploy.figures: run figures from a synthetic trajectory.npz, study figures
from a synthetic CSV, the analysis helpers against brute-force computations, and the
rejection of malformed input."""

from __future__ import annotations

import csv
import dataclasses
import gc
import json
import logging
import math
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.sparse.csgraph import minimum_spanning_tree

from deploy import figures
from world import analysis

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
RUN_FIGURES = (
    "fig7_overview.png",
    "fig8_velocity.png",
    "fig9_lmst_snapshots.png",
    "degree.png",
    "loss.png",
    "separation.png",
)
TAB_BLUE = np.array([31, 119, 180]) / 255.0
TAB_RED = np.array([214, 39, 40]) / 255.0


# --------------------------------------------------------------------------- helpers


def _local_mst_neighbours(p: np.ndarray, comm: np.ndarray) -> list[tuple[int, int]]:
    """Directed LMST edges (i, j), j in LN_i, computed independently of the project:
    G_i = robots within l_i of i, visible edges ||r_a - r_b|| <= min(l_a, l_b)."""
    n = p.shape[0]
    d = np.linalg.norm(p[:, None] - p[None], axis=2)
    out = []
    for i in range(n):
        nodes = np.flatnonzero(d[i] <= comm[i])
        sub = d[np.ix_(nodes, nodes)]
        visible = sub <= np.minimum.outer(comm[nodes], comm[nodes])
        # Tie-break as the paper's (distance, max id, min id) weight.
        ids = nodes.astype(float)
        w = sub + 1e-9 * np.maximum.outer(ids, ids) + 1e-12 * np.minimum.outer(ids, ids)
        tree = minimum_spanning_tree(np.where(visible, w, 0.0)).toarray()
        me = int(np.flatnonzero(nodes == i)[0])
        for other in np.flatnonzero((tree[me] > 0) | (tree[:, me] > 0)):
            out.append((i, int(nodes[other])))
    return out


def write_synthetic_run(
    run_dir: Path,
    n: int = 12,
    k: int = 200,
    dt: float = 0.1,
    beacon_every: int = 10,
    seed: int = 0,
    loss: float = 0.1,
    obstacles: bool = True,
    tau: float = 6.0,
    size: float = 20.0,
    comm: float = 6.0,
) -> dict[str, np.ndarray]:
    """Write trajectory.npz + metrics.json in the recorder format; return the arrays.

    Robots start uniformly in a size x size m square with v ~ U[1, 2]^2 m/s scaled to
    2 m/s, and velocities converge exponentially (time constant tau s) to their mean.
    """
    rng = np.random.default_rng(seed)
    t = dt * np.arange(k)
    p0 = rng.uniform(0.0, size, (n, 2))
    v0 = rng.uniform(1.0, 2.0, (n, 2))
    v0 *= np.minimum(1.0, 2.0 / np.linalg.norm(v0, axis=1))[:, None]
    v_star = v0.mean(axis=0)
    decay = np.exp(-t / tau)[:, None, None]
    vel = v_star + (v0 - v_star) * decay
    pos = p0 + v_star * t[:, None, None] + (v0 - v_star) * tau * (1.0 - decay)
    u = -(v0 - v_star) / tau * decay
    alive = np.ones((k, n), dtype=bool)
    comm_range = np.full(n, comm)
    edges = []
    for kk in range(1, k):  # no logical edges before the first beacons
        if (kk - 1) % beacon_every == 0:
            current = _local_mst_neighbours(pos[kk], comm_range)
        edges.extend((kk, i, j) for i, j in current)
    if obstacles:
        obstacle_radius = np.array([0.5, 0.8])
        start = np.array([[size / 2, size / 2], [size, 0.0]])
        obstacle_pos = start + np.array([[0.0, 0.0], [0.3, 0.3]]) * t[:, None, None]
    else:
        obstacle_radius = np.zeros(0)
        obstacle_pos = np.zeros((k, 0, 2))
    in_range = np.zeros(k, dtype=np.int64)
    for kk in range(0, k, beacon_every):
        d = np.linalg.norm(pos[kk][:, None] - pos[kk][None], axis=2)
        in_range[kk] = int(((d <= comm) & ~np.eye(n, dtype=bool)).sum())
    lost = rng.binomial(in_range, loss).astype(np.int64)
    delivered = np.roll(in_range - lost, 1)  # delivered one sample later
    delivered[0] = 0
    arrays = {
        "t": t,
        "pos": pos,
        "vel": vel,
        "u": u,
        "alive": alive,
        "logical_edges": np.asarray(edges, dtype=np.int32).reshape(-1, 3),
        "obstacle_pos": obstacle_pos,
        "radius": np.full(n, 0.1),
        "comm_range": comm_range,
        "sense_range": np.full(n, 4.0),
        "obstacle_radius": obstacle_radius,
        "beacons_in_range": in_range,
        "beacons_delivered": delivered,
        "beacons_lost": lost,
    }
    run_dir.mkdir(parents=True, exist_ok=True)
    np.savez(run_dir / "trajectory.npz", **arrays)
    metrics = {
        "robots": n,
        "duration_s": float(t[-1]),
        "convergence_time_s": None,
        "observed_loss_rate": float(lost.sum() / max(in_range.sum(), 1)),
    }
    (run_dir / "metrics.json").write_text(json.dumps(metrics))
    return arrays


def png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC, f"{path.name} is not a PNG"
    assert data[12:16] == b"IHDR"
    width, height = struct.unpack(">II", data[16:24])
    return width, height


def colour_fraction(path: Path, rgb: np.ndarray, tol: float = 0.06) -> float:
    """Fraction of pixels within tol of rgb (per channel)."""
    from matplotlib.image import imread

    img = imread(path)[..., :3]
    return float(np.mean(np.all(np.abs(img - rgb) < tol, axis=2)))


def coloured_fraction(path: Path, rows: slice) -> float:
    """Fraction of saturated (non-grey) pixels in the given pixel rows."""
    from matplotlib.image import imread

    img = imread(path)[rows, :, :3]
    return float(np.mean(img.max(axis=2) - img.min(axis=2) > 0.3))


def non_white_fraction(path: Path) -> float:
    from matplotlib.image import imread

    img = imread(path)[..., :3]
    return float(np.mean(np.any(img < 0.95, axis=2)))


# --------------------------------------------------------------------------- run figures


@pytest.fixture(scope="module")
def rendered(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[Path], float]:
    """The paper's size: 30 robots, 1200 samples (60 s at 0.05 s); returns the render time."""
    import time

    run_dir = tmp_path_factory.mktemp("run")
    write_synthetic_run(run_dir, n=30, k=1200, dt=0.05, comm=8.0)
    start = time.perf_counter()
    paths = figures.make_run_figures(run_dir, snapshot_times=(5, 10, 15, 100))
    return run_dir, paths, time.perf_counter() - start


def test_run_figures_are_valid_pngs(rendered: tuple[Path, list[Path], float]) -> None:
    run_dir, paths, _ = rendered
    assert [p.name for p in paths] == list(RUN_FIGURES)
    for path in paths:
        assert path.parent == run_dir / "figures"
        width, height = png_size(path)
        assert 500 <= width <= 2500 and 300 <= height <= 2500, (path.name, width, height)
        assert path.stat().st_size > 20_000, path.name
        # Drawn content, not a blank canvas: lines, markers and text cover the page.
        assert non_white_fraction(path) > 0.02, path.name


def test_snapshots_show_lmst_edges(
    rendered: tuple[Path, list[Path], float], tmp_path: Path
) -> None:
    run_dir, paths, _ = rendered
    fig9 = paths[2]
    # Mutual LMST links are drawn in tab:blue; with the edges removed they vanish.
    assert colour_fraction(fig9, TAB_BLUE) > 0.0003
    run = figures._load(run_dir)
    no_edges = dataclasses.replace(
        run, edges=np.zeros((0, 3), np.int64), edge_start=np.zeros(run.n_samples + 1, np.int64)
    )
    samples = figures._nearest_samples(run.t, (5, 10, 15, 100))
    bare = figures._fig9(no_edges, samples, tmp_path / "bare.png")
    assert colour_fraction(bare, TAB_BLUE) < 0.1 * colour_fraction(fig9, TAB_BLUE)


def test_separation_marks_contact(tmp_path: Path) -> None:
    arrays = write_synthetic_run(tmp_path, obstacles=False)
    run = figures._load(tmp_path)
    clean = figures._separation_fig(run, tmp_path / "clean.png")
    # Put robot 1 just beside robot 0 for ten samples: bodies (s = 0.1 m) overlap by 0.15 m.
    pos = arrays["pos"].copy()
    pos[50:60, 1] = pos[50:60, 0] + [0.05, 0.0]
    hit_run = dataclasses.replace(run, pos=pos)
    rr, ro = figures._separation(hit_run)
    assert np.all(np.isnan(ro))  # no obstacles
    np.testing.assert_allclose(rr[50:60], -0.15, atol=1e-12)
    d = np.linalg.norm(pos[:, :, None] - pos[:, None], axis=3) + np.where(np.eye(12), np.inf, 0)
    np.testing.assert_allclose(rr, d.min(axis=(1, 2)) - 0.2, atol=1e-12)
    hit = figures._separation_fig(hit_run, tmp_path / "hit.png")
    # The overlap is shaded tab:red at alpha 0.35 over white (the legend patch excepted).
    shade = 1.0 - 0.35 * (1.0 - TAB_RED)
    assert colour_fraction(hit, shade, tol=0.03) > 0.001 > colour_fraction(clean, shade, tol=0.03)


def test_dead_robots_single_snapshot_and_no_leak(tmp_path: Path) -> None:
    from matplotlib.figure import Figure

    arrays = write_synthetic_run(tmp_path, n=6, k=60)
    arrays["alive"][30:, 2] = False
    arrays["pos"][30:, 2] = np.nan  # a dead robot's pose may be unknown
    arrays["vel"][30:, 2] = np.nan
    e = arrays["logical_edges"]
    arrays["logical_edges"] = e[~((e[:, 0] >= 30) & (e[:, 1:] == 2).any(axis=1))]
    np.savez(tmp_path / "trajectory.npz", **arrays)
    paths = figures.make_run_figures(tmp_path, snapshot_times=(4.0,))
    assert all(p.stat().st_size > 10_000 for p in paths)
    run = figures._load(tmp_path)
    spread = figures._spread(run)
    v = arrays["vel"][40, [0, 1, 3, 4, 5]]
    assert spread[40] == pytest.approx(np.linalg.norm(v - v.mean(axis=0), axis=1).max())
    for _ in range(3):  # artists hold weakref callbacks: a second pass frees the cycle
        gc.collect()
    assert not [o for o in gc.get_objects() if isinstance(o, Figure)]


@pytest.mark.parametrize(("ticks", "final"), [(200, True), (205, False)])
def test_beacon_rate_is_flat_to_the_end(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, ticks: int, final: bool
) -> None:
    """24 beacons a tick at 0.1 s is 240 per second to the last point: the final sample
    of a finished run (the state after the last step) carries none and covers no time,
    and the half-covered last second of a partial run is divided by the half it covers
    (and drawn at its middle)."""
    arrays = write_synthetic_run(tmp_path, n=8, k=ticks + int(final), obstacles=False)
    per_tick = np.full(ticks + int(final), 24, dtype=np.int64)
    if final:
        per_tick[-1] = 0
    arrays.update(beacons_in_range=per_tick, beacons_delivered=per_tick, beacons_lost=0 * per_tick)
    np.savez(tmp_path / "trajectory.npz", **arrays)
    end = 0.1 * ticks
    (tmp_path / "metrics.json").write_text(json.dumps({"duration_s": end}))
    drawn: dict[str, np.ndarray] = {}
    save = figures.save_figure

    def keep_rates(fig, path: Path) -> Path:  # the data behind the top panel, then save
        for line in fig.axes[0].lines:
            drawn[line.get_label()] = np.asarray(line.get_data(), dtype=float)
        return save(fig, path)

    monkeypatch.setattr(figures, "save_figure", keep_rates)
    figures._loss_fig(figures._load(tmp_path), tmp_path / "loss.png")
    assert set(drawn) == {"in range", "delivered", "lost"}
    for label, (t, rate) in drawn.items():
        expected = 0.0 if label == "lost" else 240.0
        np.testing.assert_allclose(rate, expected, atol=1e-9, err_msg=label)
        assert t[-1] < end, label  # at the middle of the time the last bin covers


def test_one_sample_one_robot_run(tmp_path: Path) -> None:
    arrays = write_synthetic_run(tmp_path, n=1, k=1, obstacles=False)
    assert arrays["logical_edges"].shape == (0, 3)
    paths = figures.make_run_figures(tmp_path)
    assert all(png_size(p)[0] > 500 for p in paths)
    arrays["alive"][:] = False
    np.savez(tmp_path / "trajectory.npz", **arrays)
    with pytest.raises(ValueError, match="'alive' is all False"):
        figures.make_run_figures(tmp_path)


def test_two_jobs_draw_the_same_files(
    rendered: tuple[Path, list[Path], float], tmp_path: Path
) -> None:
    # fig7 in a second interpreter, the rest here: byte for byte what one process draws.
    run_dir, paths, _ = rendered
    one = {p.name: p.read_bytes() for p in paths}
    for path in run_dir.iterdir():  # the run's files (trajectory, metrics, events)
        if path.is_file():
            (tmp_path / path.name).write_bytes(path.read_bytes())
    two = figures.make_run_figures(tmp_path, snapshot_times=(5, 10, 15, 100), jobs=2)
    assert [p.name for p in two] == list(RUN_FIGURES)
    assert {p.name: p.read_bytes() for p in two} == one


def test_two_jobs_fail_as_one_does(tmp_path: Path) -> None:
    arrays = write_synthetic_run(tmp_path, n=2, k=3, obstacles=False)
    arrays["alive"][:] = False
    np.savez(tmp_path / "trajectory.npz", **arrays)
    with pytest.raises(ValueError, match="'alive' is all False"):
        figures.make_run_figures(tmp_path, jobs=2)
    with pytest.raises(ValueError, match="jobs"):
        figures.make_run_figures(tmp_path, jobs=0)


def test_import_does_not_load_matplotlib() -> None:
    code = "import sys, deploy.figures; sys.exit('matplotlib' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0


# --------------------------------------------------------------------------- malformed input


@pytest.mark.parametrize("missing", ["t", "pos", "logical_edges", "beacons_lost", "comm_range"])
def test_missing_array_is_named(tmp_path: Path, missing: str) -> None:
    arrays = write_synthetic_run(tmp_path, n=4, k=20)
    del arrays[missing]
    np.savez(tmp_path / "trajectory.npz", **arrays)
    with pytest.raises(ValueError, match=rf"missing array\(s\) {missing}\b"):
        figures.make_run_figures(tmp_path)


@pytest.mark.parametrize(
    ("name", "bad", "message"),
    [
        ("pos", lambda a: a["pos"][:, :, :1], "'pos'"),
        ("vel", lambda a: np.where(np.arange(20)[:, None, None] == 3, np.nan, a["vel"]), "'vel'"),
        ("t", lambda a: a["t"][::-1], "'t' must be strictly increasing"),
        ("radius", lambda a: -a["radius"], "'radius' must be > 0"),
        ("alive", lambda a: np.full(a["alive"].shape, 2), "'alive'"),
        ("logical_edges", lambda a: np.array([[0, 0, 99]], np.int32), "robot id outside"),
        ("logical_edges", lambda a: np.array([[25, 0, 1]], np.int32), "sample index outside"),
        ("logical_edges", lambda a: np.array([[1, 2, 2]], np.int32), "self-loop"),
        ("logical_edges", lambda a: a["logical_edges"].astype(float), "'logical_edges'"),
        ("beacons_lost", lambda a: a["beacons_lost"] - 100, "'beacons_lost' must be >= 0"),
        ("obstacle_pos", lambda a: a["obstacle_pos"][:, :1], "'obstacle_pos'"),
    ],
)
def test_malformed_array_is_rejected(tmp_path: Path, name: str, bad, message: str) -> None:
    arrays = write_synthetic_run(tmp_path, n=4, k=20)
    arrays[name] = bad(arrays)
    np.savez(tmp_path / "trajectory.npz", **arrays)
    with pytest.raises(ValueError, match=message):
        figures.make_run_figures(tmp_path)


def test_other_bad_inputs(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match=r"trajectory\.npz"):
        figures.make_run_figures(tmp_path)
    (tmp_path / "trajectory.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match=r"cannot read as \.npz"):
        figures.make_run_figures(tmp_path)
    write_synthetic_run(tmp_path, n=4, k=20)
    (tmp_path / "metrics.json").write_text("{broken")
    with pytest.raises(ValueError, match=r"metrics\.json: not valid JSON"):
        figures.make_run_figures(tmp_path)
    (tmp_path / "metrics.json").write_text('{"convergence_time_s": "soon"}')
    with pytest.raises(ValueError, match="convergence_time_s"):
        figures.make_run_figures(tmp_path)
    (tmp_path / "metrics.json").write_text('{"discovery_s": [0.2]}')  # was a TypeError
    with pytest.raises(ValueError, match="discovery_s"):
        figures.make_run_figures(tmp_path)
    (tmp_path / "metrics.json").write_text('{"velocity_spread_threshold": -1}')
    with pytest.raises(ValueError, match="velocity_spread_threshold"):
        figures.make_run_figures(tmp_path)
    # A reported threshold is honoured: the spread (< 2 m/s) is below 10 m/s from t_0 on.
    (tmp_path / "metrics.json").write_text('{"velocity_spread_threshold": 10}')
    run = figures._load(tmp_path)
    assert figures._reported_convergence(run, figures._spread(run))[0] == run.t[0]
    (tmp_path / "metrics.json").unlink()  # metrics.json is optional
    assert figures._load(tmp_path).metrics == {}
    for times in [(), (1, 2, 3, 4, 5), (math.nan,)]:
        with pytest.raises(ValueError, match="snapshot_times"):
            figures.make_run_figures(tmp_path, snapshot_times=times)


# --------------------------------------------------------------------------- analysis helpers

_points = st.integers(2, 25).flatmap(
    lambda n: st.tuples(
        st.lists(st.tuples(st.floats(-20, 20), st.floats(-20, 20)), min_size=n, max_size=n).map(
            np.array
        ),
        st.lists(st.floats(0.05, 1.5), min_size=n, max_size=n).map(np.array),
    )
)


@settings(max_examples=60, deadline=None)
@given(_points)
def test_min_robot_gap_matches_brute_force(case: tuple[np.ndarray, np.ndarray]) -> None:
    p, s = case
    d = np.linalg.norm(p[:, None] - p[None], axis=2) - s[:, None] - s[None]
    np.fill_diagonal(d, np.inf)
    assert analysis.min_robot_gap(p, s) == pytest.approx(d.min(), abs=1e-9)


def test_min_robot_gap_with_coincident_centres() -> None:
    """Two robots at one point: the tree may list a point as its own second neighbour."""
    p = np.array([[0.0, 0.0], [0.0, 0.0], [5.0, 0.0]])
    s = np.array([0.3, 0.1, 0.1])
    assert analysis.min_robot_gap(p, s) == pytest.approx(-0.4)
    # With the near pairs of a query the caller made, the same answer.
    pairs, d = analysis.near_pairs(p, 1.0)
    gaps = d - s[pairs[:, 0]] - s[pairs[:, 1]]
    assert analysis.min_robot_gap(p, s, near=(1.0, gaps)) == pytest.approx(-0.4)


@settings(max_examples=60, deadline=None)
@given(_points, _points)
def test_min_obstacle_gap_matches_brute_force(robots, obstacles) -> None:
    (p, s), (q, big_s) = robots, obstacles
    d = np.linalg.norm(p[:, None] - q[None], axis=2) - s[:, None] - big_s[None]
    assert analysis.min_obstacle_gap(p, s, q, big_s) == pytest.approx(d.min(), abs=1e-9)


@settings(max_examples=40, deadline=None)
@given(_points)
def test_physical_links_match_definition(case: tuple[np.ndarray, np.ndarray]) -> None:
    p, s = case
    comm = 4.0 * s  # heterogeneous ranges 0.2..6 m
    n = p.shape[0]
    alive = np.arange(n) % 5 != 3  # some robots dead, their positions unknown
    p = np.where(alive[:, None], p, np.nan)
    got = {tuple(sorted(map(int, e))) for e in analysis.physical_links(p, comm, alive)}
    want = {
        (a, b)
        for a in range(n)
        for b in range(a + 1, n)
        if alive[a] and alive[b] and math.dist(p[a], p[b]) <= min(comm[a], comm[b])
    }
    assert got == want


def test_spread_convergence_and_degrees(tmp_path: Path) -> None:
    arrays = write_synthetic_run(tmp_path, n=8, k=300, tau=3.0)
    run = figures._load(tmp_path)
    spread = figures._spread(run)
    vel = arrays["vel"]
    want = np.linalg.norm(vel - vel.mean(axis=1, keepdims=True), axis=2).max(axis=1)
    np.testing.assert_allclose(spread, want, rtol=1e-12)
    # Exponential decay: spread(t) = spread(0) e^{-t/tau}; below 0.05 m/s from then on.
    t_conv = analysis.convergence_time(run.t, spread)
    t_exact = 3.0 * math.log(want[0] / analysis.CONVERGENCE_THRESHOLD_MPS)
    assert t_conv == pytest.approx(t_exact, abs=0.1 + 1e-9)
    assert analysis.convergence_time(run.t, spread + 1.0) is None

    mean_l, max_l = figures._logical_degree(run)
    for k in (0, 1, 150, 299):
        out_deg = np.bincount(
            arrays["logical_edges"][arrays["logical_edges"][:, 0] == k][:, 1], minlength=8
        )
        assert mean_l[k] == pytest.approx(out_deg.mean())
        assert max_l[k] == out_deg.max()
    assert max_l.max() <= figures.LMST_DEGREE_BOUND  # Proposition 1 on the synthetic LMST
    ks, mean_p = figures._physical_degree(run)
    d = np.linalg.norm(arrays["pos"][ks[5]][:, None] - arrays["pos"][ks[5]][None], axis=2)
    assert mean_p[5] == pytest.approx(((d <= 6.0).sum() - 8) / 8)


def test_nearest_samples_clip_and_dedupe() -> None:
    t = np.arange(0.0, 10.0, 0.5)
    assert figures._nearest_samples(t, [-3.0, 0.2, 0.3, 4.9, 99.0]) == [0, 1, 10, 19]


# --------------------------------------------------------------------------- study figures

_STUDY_COLUMNS = [
    "loss_rate",
    "controller",
    "seed",
    "convergence_time_s",
    "collisions",
    "physical_connected_fraction",
    "lmst_connected_fraction",
    "mean_logical_degree",
    "mean_physical_degree",
    "beacons_delivered",
    "observed_loss_rate",
]


def _write_study(path: Path, not_converged: bool, columns: int = len(_STUDY_COLUMNS)) -> None:
    """A study table (first `columns` columns): 2 controllers x 4 loss rates x 3 seeds."""
    rng = np.random.default_rng(1)
    with path.open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(_STUDY_COLUMNS[:columns])
        for controller in ("safe", "flooding"):
            for loss in (0.0, 0.1, 0.3, 0.5):
                for seed in range(3):
                    conv = 20 + 30 * loss + rng.uniform(-2, 2)
                    conv_cell = "" if (not_converged and loss == 0.5 and seed < 2) else conv
                    if not_converged and controller == "flooding" and loss == 0.5:
                        conv_cell = "None"
                    writer.writerow(
                        [
                            loss,
                            controller,
                            seed,
                            conv_cell,
                            int(rng.integers(0, 3)),
                            1 - loss / 2,
                            1 - loss,
                            1.9,
                            9.5,
                            int(1e4 * (1 - loss)),
                            loss + rng.uniform(-0.01, 0.01),
                        ][:columns]
                    )


def test_study_figures(tmp_path: Path) -> None:
    table = tmp_path / "study.csv"
    _write_study(table, not_converged=True)
    paths = figures.make_study_figures(table, tmp_path / "plots", x="loss_rate", group="controller")
    # Every plotted metric of the table (world/metric_table.py) the study has, in its order.
    metrics = [m for m in figures.STUDY_METRICS if m in _STUDY_COLUMNS]
    assert sorted(metrics) == sorted(_STUDY_COLUMNS[3:])
    assert [p.name for p in paths] == [f"study_{m}.png" for m in metrics]
    for path in paths:
        width, height = png_size(path)
        assert width > 500 and height > 300
        assert non_white_fraction(path) > 0.02, path.name
    # Not-converged runs are drawn as group-coloured bars in the bottom panel; an
    # all-converged table leaves that panel without coloured pixels.
    conv = "study_convergence_time_s.png"
    marked = coloured_fraction(tmp_path / "plots" / conv, rows=slice(-220, -60))
    _write_study(table, not_converged=False, columns=5)  # convergence + collisions
    clean = figures.make_study_figures(table, tmp_path / "clean", x="loss_rate", group="controller")
    assert sorted(p.name for p in clean) == ["study_collisions.png", conv]
    assert coloured_fraction(tmp_path / "clean" / conv, rows=slice(-220, -60)) < 1e-4 < marked
    # Other metrics had no missing values: a single panel, so a shorter image.
    shorter = png_size(tmp_path / "clean" / "study_collisions.png")[1]
    assert shorter < png_size(tmp_path / "clean" / conv)[1]


def test_study_categorical_x_and_no_group(tmp_path: Path) -> None:
    table = tmp_path / "study.csv"
    table.write_text(
        "loss_model,seed,convergence_time_s,collisions\n"
        "none,0,12.5,0\nnone,1,13.0,0\nbernoulli,0,,1\ngilbert_elliott,0,null,2\n"
    )
    paths = figures.make_study_figures(table, tmp_path, x="loss_model")
    assert sorted(p.name for p in paths) == ["study_collisions.png", "study_convergence_time_s.png"]
    conv = tmp_path / "study_convergence_time_s.png"
    assert coloured_fraction(conv, rows=slice(-220, -60)) > 1e-3  # 2 of 4 not converged
    cases = figures._cases([0.0, 0.0, 1.0, 2.0], ["", "", "", ""], [12.5, 13.0, None, None])
    assert cases == {"": {0.0: [12.5, 13.0], 1.0: [None], 2.0: [None]}}


def test_study_bad_inputs(tmp_path: Path) -> None:
    table = tmp_path / "study.csv"
    table.write_text("loss_rate,seed,collisions\n0.1,0,zero\n")
    with pytest.raises(ValueError, match="x: column 'delay'"):
        figures.make_study_figures(table, tmp_path, x="delay")
    with pytest.raises(ValueError, match="group: column 'controller'"):
        figures.make_study_figures(table, tmp_path, x="loss_rate", group="controller")
    with pytest.raises(ValueError, match=r"line 2, column 'collisions'"):
        figures.make_study_figures(table, tmp_path, x="loss_rate")
    table.write_text("loss_rate,seed\n0.1,0\n")
    with pytest.raises(ValueError, match="no metric column"):
        figures.make_study_figures(table, tmp_path, x="loss_rate")
    table.write_text("loss_rate,collisions\n")
    with pytest.raises(ValueError, match="no rows"):
        figures.make_study_figures(table, tmp_path, x="loss_rate")


# --------------------------------------------------------------------------- shared analysis


def test_figures_draw_what_the_metrics_count(tmp_path: Path) -> None:
    """The same samples through MetricsAccumulator and through the figures' series
    (both on world/analysis.py): the same spread, convergence, closest gap and
    connectivity, realised and as reported."""
    from world.metrics import MetricsAccumulator

    arrays = write_synthetic_run(tmp_path, n=8, k=120, tau=2.0, size=8.0, comm=4.0)
    run = figures._load(tmp_path)
    n, k_n = run.n_robots, run.n_samples
    acc = MetricsAccumulator(
        n, run.radius, run.comm_range, run.sense_range, 0.1, 2.0, run.obstacle_radius, dt=0.1
    )
    ovel = np.zeros_like(run.obstacle_pos[0])
    for k in range(k_n - 1):
        logical = [set() for _ in range(n)]
        for i, j in run.links_at(k):
            logical[i].add(int(j))
        acc.on_tick(k, run.t[k], run.pos[k], run.vel[k], run.u[k], logical,
                    run.obstacle_pos[k], ovel)  # fmt: skip
    acc.finish(run.t[-1], run.pos[-1], run.vel[-1], run.obstacle_pos[-1], ovel)
    out = acc.computed()

    spread = figures._spread(run)
    np.testing.assert_array_equal(acc.spread_series()[1], spread)
    assert out["convergence_time_s"] is not None
    assert out["convergence_time_s"] == analysis.convergence_time(run.t, spread)
    rr, ro = figures._separation(run)
    steps = figures._step_separation(run, rr, ro)
    closest = float(np.nanmin(np.concatenate([rr, ro, steps])))
    assert out["min_separation_m"] == pytest.approx(closest, abs=1e-12)
    ticks = range(k_n - 1)
    phys = [analysis.is_connected(n, run.alive[k], figures._physical_links(run, k)) for k in ticks]
    comps = [figures._lmst_components(run, k) for k in ticks]
    assert out["physical_connected_fraction"] == pytest.approx(np.mean(phys))
    assert out["lmst_connected_fraction"] == pytest.approx(np.mean([r <= 1 for r, _ in comps]))
    reported = np.mean([c <= 1 for _, c in comps])
    assert out["lmst_connected_fraction_reported"] == pytest.approx(reported)
    mean_l, max_l = figures._logical_degree(run)
    assert out["max_logical_degree"] == int(max_l[:-1].max())
    assert out["mean_logical_degree"] == pytest.approx(mean_l[:-1].mean())
    assert arrays["logical_edges"].shape[0] > 0


def test_lmst_components_realised_and_reported(tmp_path: Path) -> None:
    """A logical link whose robots have drifted out of range is drawn, but it does not
    connect the realised graph; the title says both counts."""
    arrays = write_synthetic_run(tmp_path, n=2, k=3, obstacles=False, comm=5.0)
    arrays["pos"][:] = [[0.0, 0.0], [6.0, 0.0]]  # 6 m apart, beyond l^R = 5 m
    arrays["logical_edges"] = np.array([[1, 0, 1], [1, 1, 0]], np.int32)
    np.savez(tmp_path / "trajectory.npz", **arrays)
    run = figures._load(tmp_path)
    assert figures._lmst_components(run, 1) == (2, 1)
    assert figures._connectivity_text(2, 1) == (
        "2 components on realised links (connected as reported)"
    )
    assert figures._connectivity_text(1, 1) == "connected"


# --------------------------------------------------------------------------- events

#: A scenario's [[events]] as config.json holds them.
CONFIG_EVENTS = [
    {"type": "blackout", "t_start": 2.0, "t_end": 4.0, "region": [0.0, 0.0, 5.0, 5.0]},
    {"type": "partition", "t_start": 15.0, "t_end": 30.0, "groups": [[0, 1, 2], [3, 4]]},
    {"type": "channel_change", "t": 6.0, "channel": {"loss": "bernoulli", "p": 0.01}},
    {"type": "kill", "t": 5.0, "robot": 1},
    {"type": "restart", "t": 8.0, "robot": 1},
    {"type": "kill", "t": 12.0, "robot": 4},
    {"type": "blackout", "t_start": 25.0, "t_end": 26.0, "robots": [0]},  # after the end
]
#: events.jsonl lines of a run with injections and faults (t_end 19.9 s).
LOG = [
    {"t": 1.0, "kind": "deadline_miss", "robots": [3]},
    {"t": 1.5, "kind": "deadline_miss", "robots": [3]},
    {"t": 2.0, "kind": "event", "event": "Blackout", "tick": 20, "detail": "Blackout(...)"},
    {"t": 2.4, "kind": "deadline_miss", "robots": [3, 4]},
    {"t": 3.0, "kind": "agent_exit", "robot": 2, "tick": 30, "status": -9,
     "reason": "killed by SIGKILL", "restarting": True},
    {"t": 3.0, "kind": "agent_failed", "robot": 2, "tick": 30, "reason": "agent process died"},
    {"t": 4.5, "kind": "agent_restarted", "robot": 2, "tick": 45},
    {"t": 6.4, "kind": "inject", "tick": 65, "t_effect": 6.5,
     "event": {"type": "blackout", "robots": [3, 4], "for": 2.0}, "applied": "..."},
    {"t": 7.0, "kind": "transport_outage", "tick": 70},
    {"t": 7.5, "kind": "transport_restored", "tick": 75, "outage_s": 0.42},
    {"t": 9.0, "kind": "agent_exit", "robot": 0, "tick": 90, "status": 1,
     "reason": "exit status 1", "restarting": False},
    {"t": 10.9, "kind": "inject", "tick": 110, "t_effect": 11.0,
     "event": {"type": "channel", "channel": {"p": 0.3, "loss": "bernoulli"}}, "applied": "..."},
    {"t": 13.0, "kind": "inject", "tick": 130, "t_effect": 13.1,
     "event": {"type": "kill", "robot": 2}, "applied": "..."},
    {"t": 18.0, "kind": "agent_failed", "robot": 3, "tick": 180, "reason": "missed deadlines"},
    {"t": 19.9, "kind": "end", "ok": True},
]  # fmt: skip


def test_event_intervals_from_the_schedule_injections_and_faults() -> None:
    got = figures.event_intervals(CONFIG_EVENTS, LOG, 19.9, n_robots=5, merge_within_s=1.0)
    assert [(iv.start, iv.end, iv.kind) for iv in got] == [
        (1.0, 2.4, "deadline_miss"),  # three misses less than 1 s apart
        (2.0, 4.0, "blackout"),
        (3.0, 4.5, "agent_failed"),  # its agent_exit is folded in
        (5.0, 8.0, "kill"),  # until its restart
        (6.0, 6.0, "channel_change"),
        (6.5, 8.5, "blackout"),  # injected for 2 s
        (7.0, 7.5, "transport_outage"),
        (9.0, 9.0, "agent_exit"),  # no failure of robot 0 near it
        (11.0, 11.0, "channel_change"),
        (12.0, 19.9, "kill"),  # never restarted: to the end
        (13.1, 19.9, "kill"),
        (15.0, 19.9, "partition"),  # clipped to the end; the blackout at 25 s is gone
        (18.0, 19.9, "agent_failed"),
    ]
    labels = {(iv.start, iv.kind): iv.label for iv in got}
    assert labels[(1.0, "deadline_miss")] == "deadline misses ×3"
    assert labels[(2.0, "blackout")] == "blackout [0, 5]×[0, 5] m"
    assert labels[(3.0, "agent_failed")] == "agent 2 failed → restarted"
    assert labels[(5.0, "kill")] == "kill robot 1 → restart"
    assert labels[(6.0, "channel_change")] == "channel → bernoulli p=0.01"
    assert labels[(6.5, "blackout")] == "injected blackout robots 3-4"
    assert labels[(7.0, "transport_outage")] == "transport outage (0.4 s wall)"
    assert labels[(9.0, "agent_exit")] == "agent 0 exited (exit status 1)"
    assert labels[(11.0, "channel_change")] == "injected channel → bernoulli p=0.3"
    assert labels[(13.1, "kill")] == "injected kill robot 2"
    assert labels[(15.0, "partition")] == "partition 0-2 | 3-4"
    assert all(iv.kind in figures.EVENT_KINDS for iv in got)
    assert [iv.instant for iv in got].count(True) == 3


def test_event_intervals_of_a_quiet_run_and_bad_tables() -> None:
    assert figures.event_intervals([], [{"t": 0.0, "kind": "end", "ok": True}], 10.0) == []
    bad = {"type": "blackout", "t_start": 3.0, "t_end": 2.0, "robots": [0]}
    with pytest.raises(ValueError, match=r"events\[0\] \(blackout\): t_end"):
        figures.event_intervals([bad], [], 10.0)
    wrong = {"t": 1.0, "kind": "inject", "t_effect": 1.0, "event": {"type": "warp"}}
    with pytest.raises(ValueError, match="injection at t = 1 s"):
        figures.event_intervals([], [wrong], 10.0)


def test_channel_changes_are_labelled_with_the_channel_they_leave_in_force() -> None:
    """A scenario's channel change and a channel injection are patches (leaving "loss" out
    keeps the model): the scenario's over config.json's channel, the injection with the
    complete channel the world logged (or, in a log without it, over the run's channel)."""
    run = {"loss": "bernoulli", "p": 0.1, "delay_s": 0.05, "jitter_s": 0.0}
    config = [{"type": "channel_change", "t": 2.0, "channel": {"p": 0.2}}]
    patch = {"type": "channel", "channel": {"p": 0.3}}
    applied = {"loss": "bernoulli", "p": 0.3, "delay_s": 0.05, "jitter_s": 0.0}
    # After a switch to Gilbert-Elliott, {p_gb = 0.2} patches that, not the run's channel.
    ge = {"loss": "gilbert_elliott", "p_gb": 0.1, "p_bg": 0.3}
    ge_patch = {"type": "channel", "channel": {"p_gb": 0.2}}
    ge_applied = {**ge, "p_gb": 0.2, "loss_good": 0.0, "loss_bad": 1.0, "delay_s": 0.05,
                  "jitter_s": 0.0}  # fmt: skip
    log = [
        {"t": 3.9, "kind": "inject", "t_effect": 4.0, "event": patch, "channel": applied},
        {"t": 5.9, "kind": "inject", "t_effect": 6.0, "event": patch},
        {"t": 6.9, "kind": "inject", "t_effect": 7.0, "event": {"type": "channel", "channel": ge}},
        {"t": 7.9, "kind": "inject", "t_effect": 8.0, "event": ge_patch, "channel": ge_applied},
    ]
    got = figures.event_intervals(config, log, 10.0, n_robots=3, channel=run)
    assert [(iv.start, iv.label) for iv in got] == [
        (2.0, "channel → bernoulli p=0.2"),
        (4.0, "injected channel → bernoulli p=0.3"),
        (6.0, "injected channel → bernoulli p=0.3"),
        (7.0, "injected channel → gilbert_elliott p_gb=0.1 p_bg=0.3 loss_good=0 loss_bad=1"),
        (8.0, "injected channel → gilbert_elliott p_gb=0.2 p_bg=0.3 loss_good=0 loss_bad=1"),
    ]
    with pytest.raises(ValueError, match=r"events\[0\] \(channel_change\): channel\.p"):
        figures.event_intervals(config, [], 10.0)  # over no loss, "p" is nobody's


def test_read_event_log(tmp_path: Path) -> None:
    path = tmp_path / "events.jsonl"
    assert figures.read_event_log(path) == []
    path.write_text('{"t": 1.0, "kind": "end"}\n\n{"t": 2.0, "kin')  # cut short by a crash
    assert figures.read_event_log(path) == [{"t": 1.0, "kind": "end"}]
    path.write_text('{"t": 1.0, "kind": "end"}\nnot json\n')
    with pytest.raises(ValueError, match="line 2 is not JSON"):
        figures.read_event_log(path)
    path.write_text('{"kind": "end"}\n')
    with pytest.raises(ValueError, match="line 1: expected an object with a time"):
        figures.read_event_log(path)


def test_the_degree_headline_is_what_metrics_json_says(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The degree figure's title gives metrics.json's mean and max degrees (which count
    live robot-ticks after the discovery phase), not the mean of its plotted samples
    (0.04 lower for the logical degree of a 6-robot run); without them, the samples'."""
    write_synthetic_run(tmp_path, n=6, k=40, dt=0.1, obstacles=False)
    titles: dict[str, str] = {}

    def keep(fig, path: Path) -> Path:
        titles[path.name] = fig.axes[0].get_title()
        return path

    monkeypatch.setattr(figures, "save_figure", keep)
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    reported = {"mean_physical_degree": 4.1834, "mean_logical_degree": 1.6667}
    (tmp_path / "metrics.json").write_text(
        json.dumps({**metrics, **reported, "max_logical_degree": 5})
    )
    figures.make_run_figures(tmp_path)
    assert titles["degree.png"] == (
        "Node degree (metrics.json): mean physical 4.18, mean logical 1.67, max logical 5 (bound 6)"
    )
    (tmp_path / "metrics.json").write_text(json.dumps({**metrics, "mean_logical_degree": None}))
    figures.make_run_figures(tmp_path)
    run = figures._load(tmp_path)
    mean_l, max_l = figures._logical_degree(run)
    _, mean_p = figures._physical_degree(run)
    assert titles["degree.png"] == (
        f"Node degree (samples): mean physical {np.nanmean(mean_p):.2f}, mean logical "
        f"{np.nanmean(mean_l):.2f}, max logical {int(max_l.max())} (bound 6)"
    )


def test_a_damaged_event_log_is_warned_about_not_fatal(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """A line of events.jsonl that is not an event costs its shading, not the figures."""
    write_synthetic_run(tmp_path, n=3, k=40, dt=0.1)
    exit_, failed = json.dumps(LOG[4]), json.dumps(LOG[5])  # robot 2 fails at 3.0 s
    wrong = [  # JSON events with a field that is wrong: not shaded either
        {"t": 1.5, "kind": "agent_failed", "robot": None, "tick": 15, "reason": "?"},
        {"t": 2.0, "kind": "inject", "t_effect": 2.0, "event": {"type": "warp"}},
        {"t": 2.5, "kind": "inject", "t_effect": None, "event": {"type": "channel"}},
    ]
    (tmp_path / "events.jsonl").write_text(
        f'{exit_}\n{{"t": 1.0, "kind": "agent_fai\n{failed}\n'
        + "".join(json.dumps(line) + "\n" for line in wrong)
    )
    with caplog.at_level(logging.WARNING, logger="swarm.figures"):
        paths = figures.make_run_figures(tmp_path)
    assert [p.name for p in paths] == [f"{name}.png" for name in figures._FIGURES]
    assert all(p.is_file() and p.stat().st_size > 0 for p in paths)
    assert "line 2 is not JSON" in caplog.text
    assert "agent_failed line at t = 1.5 not shaded" in caplog.text
    assert "inject line at t = 2.0 not shaded" in caplog.text
    assert "inject line at t = 2.5 not shaded" in caplog.text
    t_end = float(figures._load(tmp_path).t[-1])
    kept = figures.event_intervals([], LOG[4:6], t_end, n_robots=3, merge_within_s=0.2)
    assert kept and figures._load(tmp_path).events == tuple(kept)


def test_time_plots_shade_and_label_the_events(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Every time plot shades each interval of config.json's events and events.jsonl
    on all its time axes and labels it once; the maps (figs. 7 and 9) have none."""
    write_synthetic_run(tmp_path, n=5, k=200, dt=0.1)  # t = 0 .. 19.9 s
    (tmp_path / "config.json").write_text(json.dumps({"events": CONFIG_EVENTS}))
    (tmp_path / "events.jsonl").write_text("".join(json.dumps(line) + "\n" for line in LOG))
    run = figures._load(tmp_path)
    t_end = float(run.t[-1])
    expected = figures.event_intervals(CONFIG_EVENTS, LOG, t_end, n_robots=5, merge_within_s=0.2)
    assert run.events == tuple(expected)
    saved = {}

    def keep(fig, path: Path) -> Path:
        saved[path.name] = [
            (
                sum(type(a).__name__ in ("Rectangle", "Polygon") and a.get_alpha() == 0.18
                    for a in ax.patches),
                sum(line.get_linestyle() == "--" and line.get_xdata()[0] in (6.0, 9.0, 11.0)
                    for line in ax.lines),
                [t.get_text() for t in ax.texts],
            )
            for ax in fig.axes
        ]  # fmt: skip
        return path

    monkeypatch.setattr(figures, "save_figure", keep)
    figures.make_run_figures(tmp_path)
    spans = sum(not iv.instant for iv in expected)
    labels = [iv.label for iv in expected]
    for name, n_axes in (("fig8_velocity.png", 3), ("degree.png", 1), ("loss.png", 2),
                         ("separation.png", 1)):  # fmt: skip
        axes = saved[name]
        assert len(axes) == n_axes, name
        assert all(shaded == spans for shaded, _, _ in axes), name
        assert all(lines == 3 for _, lines, _ in axes), name
        assert all(label in axes[0][2] for label in labels), name
        assert not any(label in texts for _, _, texts in axes[1:] for label in labels), name
    for name in ("fig7_overview.png", "fig9_lmst_snapshots.png"):
        assert not any(label in texts for _, _, texts in saved[name] for label in labels)
