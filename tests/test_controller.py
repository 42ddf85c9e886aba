"""The per-robot convex controller: limits, agreement with cvxpy, cache, closed-loop safety."""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, example, given, settings
from hypothesis import strategies as st

import agents.controller as controller_module
from agents.controller import (
    MODEL_VERSION,
    CompiledController,
    ControllerConfig,
    ControllerInput,
    SafeController,
    build_problem,
    consensus_command,
    default_cache_dir,
    load_or_compile,
)
from agents.safety import discrete_braking_speed, escape_halfspace

CONFIG = ControllerConfig(
    a_max=1.0, v_max=2.0, dt_c=0.05, beacon_period=0.2, comm_range=10.0, radius=0.2
)
PAPER = ControllerConfig(
    a_max=0.1, v_max=2.0, dt_c=0.1, beacon_period=0.5, comm_range=6.0, radius=0.1
)
TOL = 1e-9


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("controller-cache")


@pytest.fixture(scope="module")
def compiled(cache_dir: Path) -> CompiledController:
    return load_or_compile(cache_dir)


@pytest.fixture(scope="module")
def paper_controller(compiled: CompiledController) -> SafeController:
    return SafeController(PAPER, compiled)


def random_input(
    rng: np.random.Generator, cfg: ControllerConfig, n: int, s: int
) -> ControllerInput:
    """Arbitrary valid input: positions within 8 m, speeds within v_max, edge cases mixed in."""
    v_i = rng.uniform(-1, 1, 2)
    v_i *= rng.uniform(0, cfg.v_max) / max(np.linalg.norm(v_i), 1e-12)
    if rng.random() < 0.2:
        v_i *= cfg.v_max / max(np.linalg.norm(v_i), 1e-12)  # exactly on the speed bound

    def vel(k: int) -> np.ndarray:
        v = rng.uniform(-cfg.v_max, cfg.v_max, (k, 2))
        return v / np.maximum(1.0, np.linalg.norm(v, axis=1) / cfg.v_max)[:, None]

    n_rel = rng.uniform(-8, 8, (n, 2))
    s_rel = rng.uniform(-4, 4, (s, 2))
    if s and rng.random() < 0.2:
        s_rel[0] = 0.0  # coincident centres
    return ControllerInput(
        v_i=v_i,
        neighbour_rel_pos=n_rel,
        neighbour_vel=vel(n),
        neighbour_radius=rng.uniform(0, 0.5, n),
        sensed_rel_pos=s_rel,
        sensed_vel=vel(s) * (rng.random(s) < 0.7)[:, None],
        sensed_radius=rng.uniform(0, 0.5, s),
        sensed_a_max=np.where(rng.random(s) < 0.3, 0.0, rng.uniform(0.05, 2.0, s)),
    )


# -- configuration and input validation ----------------------------------------------


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("a_max", 0.0),
        ("v_max", -1.0),
        ("dt_c", float("nan")),
        ("beacon_period", 0.0),
        ("comm_range", float("inf")),
        ("radius", 0.0),
        ("safety_margin", -0.1),
        ("braking_fraction", 1.5),
        ("weight_regulariser", 0.0),
        ("weight_safety", 5.0),
        ("l_max", 0),
        ("s_max", 2.5),
        ("max_iter", True),
    ],
)
def test_config_rejects_bad_fields(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=field):
        dataclasses.replace(CONFIG, **{field: value})


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"v_i": [1.0, float("nan")]}, "v_i"),
        ({"v_i": [1.0, 0.0, 0.0]}, "v_i"),
        ({"neighbour_rel_pos": [[1.0, 0.0]]}, "neighbour_vel"),
        (
            {
                "neighbour_rel_pos": [[1.0, 0.0]],
                "neighbour_vel": [[0.0, 0.0]],
                "neighbour_radius": [-1.0],
            },
            "neighbour_radius",
        ),
        (
            {
                "sensed_rel_pos": [[1.0, 0.0]],
                "sensed_vel": [[0.0, math.inf]],
                "sensed_radius": [0.1],
                "sensed_a_max": [0.0],
            },
            "sensed_vel",
        ),
        (
            {
                "sensed_rel_pos": [[1.0, 0.0]],
                "sensed_vel": [[0.0, 0.0]],
                "sensed_radius": [0.1],
                "sensed_a_max": [-1.0],
            },
            "sensed_a_max",
        ),
        (
            {
                "sensed_rel_pos": [[1.0, 0.0]],
                "sensed_vel": [[0.0, 0.0]],
                "sensed_radius": [0.1],
                "sensed_a_max": [0.0],
                "sensed_cooperative": [1],
            },
            "sensed_cooperative",
        ),
        ({"sensed_rel_pos": "far"}, "sensed_rel_pos"),
    ],
)
def test_input_rejects_malformed_arrays(kwargs: dict, match: str) -> None:
    kwargs = {"v_i": [0.0, 0.0], **kwargs}
    with pytest.raises(ValueError, match=match):
        ControllerInput(**kwargs)


def test_speed_above_v_max_is_rejected(paper_controller: SafeController) -> None:
    with pytest.raises(ValueError, match="v_max"):
        paper_controller.solve(ControllerInput(v_i=[2.1, 0.0]))


def test_mismatched_compiled_model_is_rejected(compiled: CompiledController) -> None:
    with pytest.raises(ValueError, match="l_max"):
        SafeController(dataclasses.replace(CONFIG, l_max=4), compiled)


# -- eq. 17 baseline -----------------------------------------------------------------


def test_consensus_command_is_the_uniform_average_when_unsaturated() -> None:
    v = np.array([1.0, 0.0])
    nv = np.array([[1.1, 0.0], [1.0, 0.3], [0.9, -0.1]])
    u = consensus_command(v, nv, a_max=1.0, v_max=2.0, dt_c=0.1)
    np.testing.assert_allclose(u, (nv - v).mean(axis=0), atol=1e-15)


@given(
    seed=st.integers(0, 2**31),
    m=st.integers(0, 6),
    a=st.floats(0.01, 2.0),
    dt=st.floats(0.01, 0.5),
)
def test_consensus_command_respects_the_limits(seed: int, m: int, a: float, dt: float) -> None:
    rng = np.random.default_rng(seed)
    v = rng.uniform(-1.4, 1.4, 2)
    nv = rng.uniform(-1.4, 1.4, (m, 2))
    u = consensus_command(v, nv, a, 2.0, dt)
    assert np.linalg.norm(u) <= a * (1 + 1e-12)
    assert np.linalg.norm(v + u * dt) <= 2.0 * (1 + 1e-12)
    if m == 0:
        assert np.all(u == 0.0)
    else:
        mean = (nv - v).mean(axis=0)
        # Same direction as eq. 17, scaled by t in [0, 1].
        assert abs(u[0] * mean[1] - u[1] * mean[0]) <= 1e-9 * max(1.0, np.linalg.norm(mean))
        assert float(u @ mean) >= -1e-12
        assert np.linalg.norm(u) <= np.linalg.norm(mean) * (1 + 1e-12)


# -- properties of the solve ---------------------------------------------------------


@settings(max_examples=150, deadline=None)
@given(
    seed=st.integers(0, 2**31),
    n=st.integers(0, 10),
    s=st.integers(0, 14),
    paper=st.booleans(),
    shortcut=st.booleans(),
)
# clarabel answers AlmostSolved here (reduced accuracy); the limits must hold all the same.
@example(seed=679335, n=6, s=11, paper=True, shortcut=False)
# _enforce_limits moves u by 1.3e-7 onto ||v + u dt|| <= v_max here; w must take that up.
@example(seed=4, n=3, s=4, paper=True, shortcut=False)
def test_solution_respects_limits_and_simplex(
    compiled: CompiledController, seed: int, n: int, s: int, paper: bool, shortcut: bool
) -> None:
    """Also with the shortcut off: then every step is clarabel's solution of the program."""
    cfg = PAPER if paper else CONFIG
    ctl = _controllers(compiled, shortcut)[paper]
    inp = random_input(np.random.default_rng(seed), cfg, n, s)
    res = ctl.solve(inp)
    assert res.status in (
        ("solved", "almost_solved", "nominal") if shortcut else ("solved", "almost_solved")
    )
    assert np.all(np.isfinite(res.u))
    assert np.linalg.norm(res.u) <= cfg.a_max * (1 + TOL)
    assert np.linalg.norm(inp.v_i + res.u * cfg.dt_c) <= cfg.v_max * (1 + TOL)
    assert res.weights.shape == (n,)
    assert res.safety_slack.shape == (s,)
    assert res.range_slack.shape == (n,)
    assert res.truncated == (n > cfg.l_max or s > cfg.s_max)
    if n:
        assert np.all(res.weights >= 0.0)
        assert res.weights.sum() == pytest.approx(1.0)
    assert 0.0 <= res.gain <= 1.0
    assert np.all(res.safety_slack >= 0.0) and np.all(res.range_slack >= 0.0)
    assert res.slack_active == bool(np.any(res.safety_slack > 1e-6 * cfg.a_max))
    if not res.truncated:
        # The paper's structure: u = sum_j b_j (v_j - v_i) + w.
        b = res.weights * res.gain
        diff = inp.neighbour_vel - inp.v_i
        np.testing.assert_allclose(b @ diff + res.w, res.u, atol=1e-6 * cfg.a_max)
        # Range slack is the violation of ||r_ij + (v_j - v_i - u dt_c) dT|| <= l^R + s_j
        # (the controller linearises it; the error is below (a_max dt_c dT)^2 / l^R).
        pred = inp.neighbour_rel_pos + (diff - res.u * cfg.dt_c) * cfg.beacon_period
        excess = np.linalg.norm(pred, axis=1) - cfg.comm_range - inp.neighbour_radius
        k_range = cfg.a_max * cfg.dt_c * cfg.beacon_period
        np.testing.assert_allclose(
            res.range_slack, np.maximum(excess, 0.0), atol=k_range**2 / cfg.comm_range + 1e-6
        )


_CACHE: dict[tuple[int, bool], dict[bool, SafeController]] = {}


def _controllers(compiled: CompiledController, shortcut: bool = True) -> dict[bool, SafeController]:
    """{paper: controller}; ``shortcut=False`` always solves the full program (clarabel)."""
    key = (id(compiled), shortcut)
    if key not in _CACHE:
        _CACHE[key] = {
            True: SafeController(PAPER, compiled, shortcut=shortcut),
            False: SafeController(CONFIG, compiled, shortcut=shortcut),
        }
    return _CACHE[key]


@pytest.mark.parametrize("shortcut", [True, False])
def test_nothing_around_gives_zero_command(compiled: CompiledController, shortcut: bool) -> None:
    ctl = _controllers(compiled, shortcut)[True]
    for v in ([0.0, 0.0], [1.0, -0.5], [2.0, 0.0]):
        res = ctl.solve(ControllerInput(v_i=v))
        np.testing.assert_allclose(res.u, 0.0, atol=1e-7)
        assert res.status in (("solved", "nominal") if shortcut else ("solved",))
        assert not res.slack_active


@pytest.mark.parametrize("shortcut", [True, False])
def test_free_space_command_is_eq17(compiled: CompiledController, shortcut: bool) -> None:
    """Nothing sensed, neighbours well in range: u is the saturated eq. 17 command.

    With the shortcut on, the controller returns eq. 17 by construction; with it off the
    full program (clarabel) must arrive at the same point: that is the real test.
    """
    ctl = _controllers(compiled, shortcut)[True]
    rng = np.random.default_rng(5)
    for _ in range(30):
        v = rng.uniform(-0.8, 0.8, 2)
        m = int(rng.integers(1, 7))
        nv = v + rng.uniform(-0.05, 0.05, (m, 2)) * rng.choice([0.1, 1.0, 10.0])
        rel = rng.uniform(-1, 1, (m, 2))
        res = ctl.solve(
            ControllerInput(
                v_i=v, neighbour_rel_pos=rel, neighbour_vel=nv, neighbour_radius=np.full(m, 0.1)
            )
        )
        assert res.status == ("nominal" if shortcut else "solved")
        expected = consensus_command(v, nv, PAPER.a_max, PAPER.v_max, PAPER.dt_c)
        np.testing.assert_allclose(res.u, expected, atol=1e-6)
        np.testing.assert_allclose(res.w, 0.0, atol=1e-6)
        np.testing.assert_allclose(res.weights, 1.0 / m, atol=1e-4)


def test_reuse_and_fresh_solver_agree(compiled: CompiledController) -> None:
    fresh = SafeController(CONFIG, compiled, reuse_solver=False)
    reused = _controllers(compiled)[False]
    rng = np.random.default_rng(11)
    for _ in range(20):
        inp = random_input(rng, CONFIG, 3, 6)
        a, b = reused.solve(inp), fresh.solve(inp)
        np.testing.assert_allclose(a.u, b.u, atol=1e-9)
        np.testing.assert_allclose(a.weights, b.weights, atol=1e-9)


def test_failsafe_brakes_without_nan(compiled: CompiledController) -> None:
    ctl = SafeController(dataclasses.replace(CONFIG, max_iter=1), compiled)
    inp = random_input(np.random.default_rng(2), CONFIG, 3, 6)
    res = ctl.solve(inp)
    assert res.status.startswith("failsafe:")
    v = inp.v_i
    speed = np.linalg.norm(v)
    expected = (
        -v / CONFIG.dt_c if speed <= CONFIG.a_max * CONFIG.dt_c else -v / speed * CONFIG.a_max
    )
    np.testing.assert_allclose(res.u, expected)
    slow = ctl.solve(dataclasses.replace(inp, v_i=np.array([0.01, 0.0])))
    np.testing.assert_allclose(np.array([0.01, 0.0]) + slow.u * CONFIG.dt_c, 0.0, atol=1e-15)


# -- agreement with cvxpy, masks, truncation, cache ----------------------------------


@pytest.fixture(scope="module")
def reference():
    import cvxpy as cp

    return cp, build_problem(8, 12)


def _solve_reference(reference, values: dict, **options):
    cp, (problem, params, variables) = reference
    for name, value in values.items():
        params[name].value = value
    problem.solve(solver=cp.CLARABEL, **options)
    return problem.status, {k: v.value.copy() for k, v in variables.items()}


@pytest.mark.parametrize("shortcut", [True, False])
def test_agrees_with_plain_cvxpy_solve(
    compiled: CompiledController, reference, shortcut: bool
) -> None:
    ctl = _controllers(compiled, shortcut)[True]
    tolerances = {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10}
    same_settings = {
        "presolve_enable": False,
        "equilibrate_enable": False,
        "iterative_refinement_enable": False,
        **tolerances,
    }
    rng = np.random.default_rng(0)
    a = PAPER.a_max
    for k in range(40):
        inp = random_input(rng, PAPER, int(rng.integers(0, 8)), int(rng.integers(0, 12)))
        res = ctl.solve(inp)
        values = ctl.parameter_values(inp)
        m = inp.neighbour_rel_pos.shape[0]
        b = res.weights * res.gain
        # Identical clarabel settings: the extracted map and variable offsets are exact.
        _, ref = _solve_reference(reference, values, **same_settings)
        np.testing.assert_allclose(ref["u"] * a, res.u, atol=1e-9)
        np.testing.assert_allclose(ref["b"][:m], b, atol=1e-9)
        np.testing.assert_allclose(ref["w"] * a, res.w, atol=1e-9)
        # cvxpy's default clarabel pipeline (presolve, equilibration, refinement).
        status, ref = _solve_reference(reference, values, **tolerances)
        if status != "optimal":
            continue
        np.testing.assert_allclose(ref["u"] * a, res.u, atol=1e-6, err_msg=f"case {k}")
        np.testing.assert_allclose(ref["w"] * a, res.w, atol=1e-6, err_msg=f"case {k}")
        d = values["D"][:, :m] * a
        np.testing.assert_allclose(d @ ref["b"][:m], d @ b, atol=1e-6, err_msg=f"case {k}")
        # b alone is pinned only by the weak regulariser (docs/controller.md).
        np.testing.assert_allclose(ref["b"][:m], b, atol=1e-4, err_msg=f"case {k}")


def test_inactive_slots_change_nothing(compiled: CompiledController, cache_dir: Path) -> None:
    small_cfg = dataclasses.replace(PAPER, l_max=2, s_max=3)
    small = SafeController(small_cfg, load_or_compile(cache_dir, l_max=2, s_max=3))
    big = _controllers(compiled)[True]
    rng = np.random.default_rng(4)
    for _ in range(20):
        inp = random_input(rng, PAPER, 2, 3)
        a, b = big.solve(inp), small.solve(inp)
        np.testing.assert_allclose(a.u, b.u, atol=1e-6)
        np.testing.assert_allclose(a.w, b.w, atol=1e-6)
        np.testing.assert_allclose(a.safety_slack, b.safety_slack, atol=1e-6)


def test_neighbour_truncation_keeps_the_nearest(compiled: CompiledController) -> None:
    ctl = _controllers(compiled)[True]
    rng = np.random.default_rng(9)
    inp = random_input(rng, PAPER, 11, 5)
    res = ctl.solve(inp)
    assert res.truncated
    near_n = np.argsort(np.linalg.norm(inp.neighbour_rel_pos, axis=1), kind="stable")[:8]
    kept = dataclasses.replace(
        inp,
        neighbour_rel_pos=inp.neighbour_rel_pos[near_n],
        neighbour_vel=inp.neighbour_vel[near_n],
        neighbour_radius=inp.neighbour_radius[near_n],
    )
    ref = ctl.solve(kept)
    assert not ref.truncated
    np.testing.assert_allclose(res.u, ref.u, atol=1e-12)
    dropped = np.setdiff1d(np.arange(11), near_n)
    assert np.all(res.weights[dropped] == 0.0)
    np.testing.assert_allclose(res.weights[near_n], ref.weights, atol=1e-12)


@pytest.fixture(scope="module")
def wide(cache_dir: Path) -> SafeController:
    """Room for 24 sensed objects, shortcut off: the reference for the cap of 12."""
    cfg = dataclasses.replace(PAPER, s_max=24)
    return SafeController(cfg, load_or_compile(cache_dir, l_max=8, s_max=24), shortcut=False)


def _binding_rows(ctl: SafeController, inp: ControllerInput) -> int:
    """Safety rows that can bind this step (h < 1 in normalised units, docs/safety.md)."""
    return sum(h < 1.0 for _, _, h in ctl._rows(inp).safety_rows)


@pytest.mark.parametrize("seed", range(3))
def test_sensing_cap_is_exact_when_at_most_s_max_rows_can_bind(
    compiled: CompiledController, wide: SafeController, seed: int
) -> None:
    """More than s_max objects, at most s_max of them close enough to constrain this step:
    the capped program (shortcut off) has the solution of the program with every object."""
    ctl = _controllers(compiled, shortcut=False)[True]
    rng = np.random.default_rng(seed)
    cases = 0
    for _ in range(80):
        s = int(rng.integers(13, 25))
        inp = _calm_input(rng, PAPER, int(rng.integers(0, 6)), s)
        near = rng.random(s) < 0.3  # some of them near and fast: rows that bind
        inp = dataclasses.replace(
            inp,
            sensed_rel_pos=np.where(near[:, None], inp.sensed_rel_pos / 3.0, inp.sensed_rel_pos),
            sensed_vel=np.where(near[:, None], -inp.sensed_rel_pos / 4.0, inp.sensed_vel),
        )
        if _binding_rows(wide, inp) > PAPER.s_max:
            continue
        a, b = ctl.solve(inp), wide.solve(inp)
        assert a.truncated and not b.truncated
        np.testing.assert_allclose(a.u, b.u, rtol=0, atol=1e-6)  # m/s², solver tolerance
        assert a.slack_active == b.slack_active
        cases += 1
    assert cases >= 20


def test_sensing_cap_keeps_the_far_fast_object_before_near_harmless_ones(
    compiled: CompiledController, wide: SafeController
) -> None:
    """14 objects 1-1.6 m away moving with the robot (harmless) and one 6 m ahead closing
    at 1.2 m/s (the only one that binds): nearest-first would drop the dangerous one."""
    ctl = _controllers(compiled, shortcut=False)[True]
    v = np.array([0.6, 0.0])
    ang = np.linspace(0.3, 2 * np.pi - 0.3, 14)
    escort = np.c_[np.cos(ang), np.sin(ang)] * np.linspace(1.0, 1.6, 14)[:, None]
    rel = np.vstack([escort, [[6.0, 0.0]]])
    vel = np.vstack([np.tile(v, (14, 1)), [[-0.6, 0.0]]])
    inp = ControllerInput(
        v_i=v,
        sensed_rel_pos=rel,
        sensed_vel=vel,
        sensed_radius=np.full(15, 0.1),
        sensed_a_max=np.full(15, PAPER.a_max),
    )
    assert _binding_rows(wide, inp) == 1
    res, full = ctl.solve(inp), wide.solve(inp)
    assert res.truncated
    np.testing.assert_allclose(res.u, full.u, rtol=0, atol=1e-6)
    assert np.linalg.norm(res.u) > 0.5 * PAPER.a_max  # it evades the object ahead
    nearest = dataclasses.replace(
        inp,
        sensed_rel_pos=rel[:12],
        sensed_vel=vel[:12],
        sensed_radius=inp.sensed_radius[:12],
        sensed_a_max=inp.sensed_a_max[:12],
        sensed_cooperative=None,
    )
    assert np.linalg.norm(ctl.solve(nearest).u) < 1e-6  # the nearest 12 alone: no reason to act


def test_save_load_round_trip(compiled: CompiledController, tmp_path: Path) -> None:
    path = tmp_path / "model.npz"
    compiled.save(path)
    loaded = CompiledController.load(path)
    assert loaded.meta == compiled.meta
    a, b = SafeController(CONFIG, compiled), SafeController(CONFIG, loaded)
    rng = np.random.default_rng(8)
    for _ in range(10):
        inp = random_input(rng, CONFIG, 4, 7)
        ra, rb = a.solve(inp), b.solve(inp)
        assert np.array_equal(ra.u, rb.u) and np.array_equal(ra.weights, rb.weights)


def test_cache_hits_do_not_compile(cache_dir: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    first = load_or_compile(cache_dir)
    files = list(cache_dir.glob(f"controller-{MODEL_VERSION}-*-L8-S12-cvxpy*.npz"))
    assert len(files) == 1
    assert not list(cache_dir.glob("*.tmp"))

    def boom(*args: object) -> None:
        raise AssertionError("compiled despite a cache hit")

    monkeypatch.setattr(controller_module, "compile_controller", boom)
    second = load_or_compile(cache_dir)
    assert second.meta == first.meta


def test_corrupt_cache_is_recompiled(tmp_path: Path) -> None:
    load_or_compile(tmp_path, l_max=1, s_max=1)
    (path,) = tmp_path.glob("controller-*.npz")
    path.write_bytes(b"not an npz")
    again = load_or_compile(tmp_path, l_max=1, s_max=1)
    assert again.l_max == 1
    assert CompiledController.load(path).meta == again.meta


def test_concurrent_processes_share_one_cache(tmp_path: Path) -> None:
    """Several agents starting at once on an empty cache: all succeed, one valid file."""
    script = (
        "import sys; from agents.controller import load_or_compile; "
        "c = load_or_compile(sys.argv[1], l_max=1, s_max=2); print(c.n_x)"
    )
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", script, str(tmp_path)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for _ in range(3)
    ]
    outs = [p.communicate(timeout=120) for p in procs]
    assert [p.returncode for p in procs] == [0, 0, 0], [err for _, err in outs]
    assert len({out.strip() for out, _ in outs}) == 1
    (path,) = tmp_path.glob("controller-*.npz")
    assert not list(tmp_path.glob("*.tmp"))
    assert CompiledController.load(path).n_x == int(outs[0][0])


def test_default_cache_dir_follows_environment(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    monkeypatch.setenv("LMST_SWARM_CACHE", str(tmp_path))
    assert default_cache_dir() == tmp_path
    monkeypatch.delenv("LMST_SWARM_CACHE")
    assert default_cache_dir() == Path.home() / ".cache" / "lmst-swarm"


def test_loading_and_solving_never_imports_cvxpy(cache_dir: Path, compiled) -> None:
    script = f"""
import sys
import numpy as np
from agents.controller import ControllerConfig, ControllerInput, SafeController, load_or_compile
assert "cvxpy" not in sys.modules
ctl = SafeController(ControllerConfig(a_max=1.0, v_max=2.0, dt_c=0.05, beacon_period=0.2,
                     comm_range=10.0, radius=0.2), load_or_compile({str(cache_dir)!r}),
                     shortcut=False)
res = ctl.solve(ControllerInput(v_i=np.array([1.0, 0.0]), neighbour_rel_pos=[[1.0, 1.0]],
                neighbour_vel=[[0.0, 1.0]], neighbour_radius=[0.1]))
assert res.status == "solved", res.status
assert "cvxpy" not in sys.modules, "cvxpy imported"
print("ok")
"""
    out = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=60, check=False
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok"


# -- closed loop (eq. 16) ------------------------------------------------------------


def _pair_inside(r: np.ndarray, v: np.ndarray, cfgs, obstacles) -> bool:
    """The ballistic next state of every pair lies in one of the escape sets."""
    for i, ci in enumerate(cfgs):
        for j, cj in enumerate(cfgs):
            if i != j:
                w = v[i] - v[j]
                p = r[j] - r[i] - w * ci.dt_c
                a = ci.braking_fraction * min(ci.a_max, cj.a_max)
                keep_out = ci.radius + cj.radius + ci.safety_margin
                if escape_halfspace(p[0], p[1], w[0], w[1], keep_out, a, ci.dt_c, 0.0)[2] < 0:
                    return False
        for centre, radius in obstacles:
            p = centre - r[i] - v[i] * ci.dt_c
            a = ci.braking_fraction * ci.a_max
            keep_out = ci.radius + radius + ci.safety_margin
            if escape_halfspace(p[0], p[1], v[i][0], v[i][1], keep_out, a, ci.dt_c, 0.0)[2] < 0:
                return False
    return True


def _simulate(r, v, cfgs, ctls, obstacles, steps: int, consensus: bool):
    """Robots with their own controllers under eq. 16; returns min clearance and slack."""
    r, v = np.array(r, float), np.array(v, float)
    n = len(cfgs)
    min_clear, slack, statuses = math.inf, 0, set()
    for _ in range(steps):
        us = []
        for i in range(n):
            others = [j for j in range(n) if j != i]
            rel = np.array([r[j] - r[i] for j in others]).reshape(-1, 2)
            vel = np.array([v[j] for j in others]).reshape(-1, 2)
            rad = np.array([cfgs[j].radius for j in others])
            acc = np.array([cfgs[j].a_max for j in others])
            obs_rel = np.array([c - r[i] for c, _ in obstacles]).reshape(-1, 2)
            inp = ControllerInput(
                v_i=v[i],
                neighbour_rel_pos=rel if consensus else np.zeros((0, 2)),
                neighbour_vel=vel if consensus else np.zeros((0, 2)),
                neighbour_radius=rad if consensus else np.zeros(0),
                sensed_rel_pos=np.vstack([rel, obs_rel]),
                sensed_vel=np.vstack([vel, np.zeros_like(obs_rel)]),
                sensed_radius=np.concatenate([rad, [s for _, s in obstacles]]),
                sensed_a_max=np.concatenate([acc, np.zeros(len(obstacles))]),
            )
            res = ctls[i].solve(inp)
            us.append(res.u)
            slack += res.slack_active
            statuses.add(res.status)
        r = r + v * cfgs[0].dt_c  # eq. 16
        v = v + np.array(us) * cfgs[0].dt_c
        for i in range(n):
            for j in range(i + 1, n):
                gap = np.linalg.norm(r[i] - r[j]) - cfgs[i].radius - cfgs[j].radius
                min_clear = min(min_clear, gap)
            for centre, radius in obstacles:
                min_clear = min(min_clear, np.linalg.norm(r[i] - centre) - cfgs[i].radius - radius)
    return min_clear, slack, statuses


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.filter_too_much])
@given(
    kind=st.sampled_from(["head-on", "crossing", "overtaking", "obstacle"]),
    accel=st.tuples(st.floats(0.3, 1.5), st.floats(0.3, 1.5)),
    radius=st.tuples(st.floats(0.1, 0.3), st.floats(0.1, 0.8)),
    speed=st.tuples(st.floats(0.3, 2.0), st.floats(0.3, 2.0)),
    angle=st.floats(0.3, math.pi - 0.3),
    jitter=st.tuples(st.floats(-0.1, 0.1), st.floats(-0.1, 0.1)),
    horizon=st.floats(1.5, 4.0),
    consensus=st.booleans(),
    shortcut=st.booleans(),
)
def test_closed_loop_two_robots_never_collide(
    compiled, kind, accel, radius, speed, angle, jitter, horizon, consensus, shortcut
) -> None:
    """Two robots (or one and a static obstacle) aimed at a collision point, starting inside
    the safety set, simulated with eq. 16: no contact, no safety slack, always solved
    (also with the shortcut off, every step then solved by clarabel)."""
    cfgs = [
        dataclasses.replace(CONFIG, a_max=a, radius=s) for a, s in zip(accel, radius, strict=True)
    ]
    s1, s2 = speed
    heading = {"head-on": math.pi + jitter[0], "crossing": angle, "overtaking": jitter[0]}
    if kind == "overtaking":
        s1, s2 = max(s1, s2) + 0.3, min(s1, s2)
    v = np.array([[min(s1, 2.0), 0.0], [0.0, 0.0]])
    if kind != "obstacle":
        v[1] = s2 * np.array([math.cos(heading[kind]), math.sin(heading[kind])])
    r = -v * horizon
    r[1, 1] += jitter[1]
    obstacles = []
    if kind == "obstacle":
        r, v, cfgs = r[:1], v[:1], cfgs[:1]
        obstacles = [(np.array([0.0, jitter[1]]), radius[1])]
    assume(kind != "overtaking" or np.linalg.norm(r[0] - r[1]) > 1.0)
    assume(_pair_inside(r, v, cfgs, obstacles))
    ctls = [SafeController(c, compiled, shortcut=shortcut) for c in cfgs]
    steps = int(horizon / CONFIG.dt_c) + 40
    min_clear, slack, statuses = _simulate(r, v, cfgs, ctls, obstacles, steps, consensus)
    assert min_clear >= CONFIG.safety_margin * (1 - 1e-6), (kind, min_clear)
    assert slack == 0
    assert statuses <= {"solved", "almost_solved", "nominal"}


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**31),
    accel=st.tuples(st.floats(0.3, 1.5), st.floats(0.3, 1.5)),
    slack=st.floats(0.0, 1.0),
)
def test_one_step_pair_invariant_when_both_are_pulled_together(
    compiled, seed, accel, slack
) -> None:
    """Near the braking boundary, both robots want to approach (each follows a neighbour
    beyond the other): after both act, the pair still satisfies its escape, i.e. their
    shares add up to at most the margin (docs/safety.md, "Responsibility")."""
    rng = np.random.default_rng(seed)
    cfgs = [dataclasses.replace(CONFIG, a_max=a) for a in accel]
    dt = CONFIG.dt_c
    a_brake = CONFIG.braking_fraction * min(accel)
    keep_out = 2 * CONFIG.radius + CONFIG.safety_margin
    # Next relative position p', closing speed just below the braking curve at p'.
    n = _unit(rng.uniform(0, 2 * np.pi))
    d_next = rng.uniform(1.0, 6.0)
    closing = discrete_braking_speed(d_next - keep_out, a_brake, dt) - slack * min(accel) * dt
    w = closing * n + 0.01 * rng.uniform(-1, 1) * np.array([-n[1], n[0]])
    v = np.array([rng.uniform(-0.5, 0.5, 2), np.zeros(2)])
    v[1] = v[0] - w
    assume(np.linalg.norm(v[1]) <= CONFIG.v_max)
    r = np.array([[0.0, 0.0], d_next * n + w * dt])
    ex, ey, margin, _ = escape_halfspace(*(d_next * n), *w, keep_out, a_brake, dt, 0.0)
    assume(margin >= 0.0)
    us = []
    for i, j in ((0, 1), (1, 0)):
        rel = r[j] - r[i]
        toward = rel / np.linalg.norm(rel)
        inp = ControllerInput(
            v_i=v[i],
            neighbour_rel_pos=np.array([2.0 * rel]),
            neighbour_vel=np.array([v[i] + 3.0 * toward]),
            neighbour_radius=[0.2],
            sensed_rel_pos=np.array([rel]),
            sensed_vel=np.array([v[j]]),
            sensed_radius=[CONFIG.radius],
            sensed_a_max=[accel[j]],
        )
        res = SafeController(cfgs[i], compiled).solve(inp)
        assert not res.slack_active
        us.append(res.u)
    w_next = (v[0] + us[0] * dt) - (v[1] + us[1] * dt)
    assert (w_next - w) @ np.array([ex, ey]) <= margin + 1e-6


def _angle_between(x: np.ndarray, y: np.ndarray) -> float:
    return math.acos(float(x @ y) / (np.linalg.norm(x) * np.linalg.norm(y)))


def _unit(angle: float) -> np.ndarray:
    return np.array([math.cos(angle), math.sin(angle)])


def test_closed_loop_with_a_neighbour_that_does_not_react(compiled) -> None:
    """j is flagged cooperative but coasts (e.g. a stalled agent): i alone must keep safe."""
    cfg = CONFIG
    ctl = SafeController(cfg, compiled)
    for offset in (0.0, 0.15, -0.3):
        r = np.array([[0.0, 0.0], [9.0, offset]])
        v = np.array([[1.0, 0.0], [-1.0, 0.0]])
        assert _pair_inside(r, v, [cfg, cfg], [])
        min_clear = math.inf
        for _ in range(200):
            inp = ControllerInput(
                v_i=v[0],
                sensed_rel_pos=np.array([r[1] - r[0]]),
                sensed_vel=np.array([v[1]]),
                sensed_radius=[cfg.radius],
                sensed_a_max=[cfg.a_max],
                sensed_cooperative=np.array([True]),
            )
            res = ctl.solve(inp)
            assert not res.slack_active
            r = r + v * cfg.dt_c
            v[0] = v[0] + res.u * cfg.dt_c
            min_clear = min(min_clear, np.linalg.norm(r[1] - r[0]) - 2 * cfg.radius)
        assert min_clear >= cfg.safety_margin * (1 - 1e-6)


def test_chasing_obstacle_is_avoided(compiled) -> None:
    """A non-cooperative object accelerating at the robot with a_j < a_i (margin a_j dt)."""
    cfg = CONFIG
    a_obj = 0.4 * cfg.a_max
    ctl = SafeController(cfg, compiled)
    for offset in (0.0, 0.2):
        r = np.array([[0.0, 0.0], [10.0, offset]])
        v = np.array([[0.5, 0.0], [-0.5, 0.0]])
        min_clear = math.inf
        for _ in range(300):
            inp = ControllerInput(
                v_i=v[0],
                sensed_rel_pos=np.array([r[1] - r[0]]),
                sensed_vel=np.array([v[1]]),
                sensed_radius=[cfg.radius],
                sensed_a_max=[a_obj],
                sensed_cooperative=np.array([False]),
            )
            res = ctl.solve(inp)
            assert not res.slack_active
            chase = r[0] - r[1]
            r = r + v * cfg.dt_c
            v[0] = v[0] + res.u * cfg.dt_c
            v[1] = v[1] + a_obj * chase / np.linalg.norm(chase) * cfg.dt_c
            v[1] *= min(1.0, 1.0 / np.linalg.norm(v[1]))  # the chaser is limited to 1 m/s
            min_clear = min(min_clear, np.linalg.norm(r[1] - r[0]) - 2 * cfg.radius)
        assert min_clear >= cfg.safety_margin * (1 - 1e-6)


def test_unavoidable_violation_escapes_at_full_authority(paper_controller) -> None:
    """Too close and too fast for any escape: the command uses all of a_max to turn the
    velocity away from the obstacle (the least-violated escape, here the miss cone)."""
    cfg = PAPER
    for heading in (0.0, 1.0, -2.5):
        direction = _unit(heading)
        v = 1.5 * _unit(heading + 0.05)
        res = paper_controller.solve(
            ControllerInput(
                v_i=v,
                sensed_rel_pos=np.array([1.0 * direction]),
                sensed_vel=np.zeros((1, 2)),
                sensed_radius=[0.2],
                sensed_a_max=[0.0],
            )
        )
        assert res.slack_active
        assert np.linalg.norm(res.u) == pytest.approx(cfg.a_max, rel=1e-6)
        v_next = v + res.u * cfg.dt_c
        turned = _angle_between(v_next, direction) - _angle_between(v, direction)
        assert turned > 0.5 * cfg.a_max * cfg.dt_c / np.linalg.norm(v)
        assert float(res.u @ direction) <= 0.0


def test_a_robot_gives_way_to_what_cannot_give_way(compiled: CompiledController) -> None:
    """A robot at -0.2 m/s between an obstacle coming at -0.35 m/s 0.3 m behind and a
    slower robot 0.1 m ahead: both rows cannot hold. At equal prices it stands still and
    lets the obstacle's row slip; with the obstacle priced higher it moves away from the
    obstacle and takes the slack on the neighbour's row, whose robot can brake too."""
    inp = ControllerInput(
        v_i=np.array([-0.2, 0.0]),
        sensed_rel_pos=np.array([[0.9, 0.0], [-0.3, 0.0]]),
        sensed_vel=np.array([[-0.35, 0.0], [-0.1, 0.0]]),
        sensed_radius=np.array([0.5, 0.1]),
        sensed_a_max=np.array([0.0, 0.1]),
        sensed_cooperative=np.array([False, True]),
    )
    equal = SafeController(
        dataclasses.replace(PAPER, noncooperative_priority=1.0), compiled, shortcut=False
    )
    ctl = SafeController(PAPER, compiled, shortcut=False)  # the default: 10
    assert PAPER.noncooperative_priority == 10.0
    at_par, given_way = equal.solve(inp), ctl.solve(inp)
    assert at_par.safety_slack[0] > 1e-3 and at_par.u[0] > -1e-3
    assert given_way.safety_slack[0] < 1e-6 < given_way.safety_slack[1]
    assert given_way.u[0] < at_par.u[0] - 0.01  # away from the obstacle
    with pytest.raises(ValueError, match="noncooperative_priority"):
        dataclasses.replace(PAPER, noncooperative_priority=0.5)


def test_iteration_budget(compiled: CompiledController) -> None:
    """Guards the conditioning work of docs/controller.md (typical solves take ~10).

    Shortcut off: a step that skips clarabel would count 0 iterations."""
    ctl = _controllers(compiled, shortcut=False)[True]
    rng = np.random.default_rng(21)
    iterations = [ctl.solve(random_input(rng, PAPER, 3, 6)).iterations for _ in range(100)]
    assert np.median(iterations) <= 12
    assert max(iterations) <= 30


@pytest.mark.parametrize("n", [4, 6])
def test_closed_loop_ring_swap(compiled, n: int) -> None:
    """n robots on a circle swap to the antipodes (no guarantee beyond pairs; no contact)."""
    ang = np.arange(n) * 2 * np.pi / n
    r = 4.0 * np.column_stack([np.cos(ang), np.sin(ang)])
    v = -r / 4.0
    cfgs = [CONFIG] * n
    ctls = [SafeController(CONFIG, compiled) for _ in range(n)]
    min_clear, _, statuses = _simulate(r, v, cfgs, ctls, [], 200, consensus=False)
    assert min_clear > 0.0
    assert statuses <= {"solved", "almost_solved", "nominal"}


def _calm_input(rng: np.random.Generator, cfg: ControllerConfig, n: int, s: int) -> ControllerInput:
    """A swarm-like step: neighbours in range with similar velocities, objects far off."""
    v_i = rng.uniform(0.5, 1.2, 2)
    ang = rng.uniform(0, 2 * np.pi, n)
    n_rel = np.c_[np.cos(ang), np.sin(ang)] * rng.uniform(1.0, 0.6 * cfg.comm_range, n)[:, None]
    s_ang = rng.uniform(0, 2 * np.pi, s)
    s_rel = np.c_[np.cos(s_ang), np.sin(s_ang)] * rng.uniform(3.0, 9.0, s)[:, None]
    return ControllerInput(
        v_i=v_i,
        neighbour_rel_pos=n_rel,
        neighbour_vel=v_i + rng.normal(0, 0.3, (n, 2)),
        neighbour_radius=np.full(n, 0.1),
        sensed_rel_pos=s_rel,
        sensed_vel=v_i + rng.normal(0, 0.2, (s, 2)),
        sensed_radius=np.full(s, 0.1),
        sensed_a_max=np.full(s, cfg.a_max),
    )


@pytest.mark.parametrize("seed", range(6))
def test_shortcut_is_the_programs_solution(compiled: CompiledController, seed: int) -> None:
    """Where the controller skips clarabel, clarabel would have returned the same point."""
    rng = np.random.default_rng(seed)
    fast = SafeController(PAPER, compiled)
    full = SafeController(PAPER, compiled, shortcut=False)
    taken = 0
    for _ in range(150):
        make = _calm_input if rng.random() < 0.7 else random_input
        inp = make(rng, PAPER, int(rng.integers(0, 6)), int(rng.integers(0, 8)))
        a, b = fast.solve(inp), full.solve(inp)
        np.testing.assert_allclose(a.u, b.u, rtol=0, atol=1e-6)  # m/s², the solver tolerance
        np.testing.assert_allclose(a.w, b.w, rtol=0, atol=1e-6)
        assert a.slack_active == b.slack_active
        if a.status == "nominal":
            taken += 1
            assert b.status in ("solved", "almost_solved")
            np.testing.assert_allclose(a.weights, b.weights, atol=1e-4)
            assert a.gain == pytest.approx(b.gain, abs=1e-4)  # b is pinned only weakly
            assert max(b.safety_slack, default=0.0) == 0.0
    assert taken > 30  # the calm inputs do take the shortcut


def test_trusted_input_solves_exactly_like_the_checked_one(
    paper_controller: SafeController,
) -> None:
    """ControllerInput.trusted (the agent's path) skips checks, never changes the result."""
    rng = np.random.default_rng(11)
    for trial in range(40):
        checked = random_input(rng, PAPER, int(rng.integers(0, 10)), int(rng.integers(0, 14)))
        trusted = ControllerInput.trusted(
            v_i=checked.v_i,
            neighbour_rel_pos=checked.neighbour_rel_pos,
            neighbour_vel=checked.neighbour_vel,
            neighbour_radius=checked.neighbour_radius,
            sensed_rel_pos=checked.sensed_rel_pos,
            sensed_vel=checked.sensed_vel,
            sensed_radius=checked.sensed_radius,
            sensed_a_max=checked.sensed_a_max,
            sensed_cooperative=np.asarray(checked.sensed_cooperative),
        )
        a, b = paper_controller.solve(checked), paper_controller.solve(trusted)
        assert a.u.tolist() == b.u.tolist(), trial
        assert (a.status, a.gain, a.slack_active) == (b.status, b.gain, b.slack_active)
