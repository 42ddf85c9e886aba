"""Tests of agents.kernels: the compiled kernels equal their numpy references exactly."""

from __future__ import annotations

import math
import os
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agents import controller, kernels, netchange, topology
from agents.controller import ControllerConfig, ControllerInput, SafeController, load_or_compile
from agents.netchange import count_leavers
from agents.topology import (
    _farthest_numpy,
    _local_tree_neighbours_numpy,
    lmst_neighbors,
    lmst_topology,
    transmission_radius,
)
from tests import test_controller as ctl_tests

REPO = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.skipif(not kernels.ENABLED, reason="LMST_SWARM_KERNELS=0")


def _bits(x: float) -> bytes:
    return struct.pack("<d", x)


def _scene(seed: int, n: int, kind: str) -> tuple[np.ndarray, np.ndarray]:
    """Positions (n, 2) and ranges (n,) of one random scene.

    ``lattice``: points on a grid of pitch 0.5 m (many equal distances, duplicates);
    ``uniform``: continuous positions; ``clustered``: a few tight clusters. Ranges are
    heterogeneous; in ``lattice`` some are exactly a lattice distance (boundary ties).
    """
    rng = np.random.default_rng(seed)
    if kind == "lattice":
        xy = rng.integers(0, max(2, int(np.sqrt(n)) + 1), (n, 2)).astype(np.float64) * 0.5
        ranges = rng.choice([0.5, 0.5 * np.sqrt(2.0), 1.0, 1.5, 3.0], n)
    elif kind == "clustered":
        centres = rng.uniform(0.0, 20.0, (3, 2))
        xy = centres[rng.integers(0, 3, n)] + rng.normal(0.0, 0.3, (n, 2))
        ranges = rng.uniform(0.2, 8.0, n)
    else:
        side = 2.0 * np.sqrt(n) + 1.0
        xy = rng.uniform(-side, side, (n, 2))
        ranges = rng.uniform(0.5, 6.0, n)
    return np.ascontiguousarray(xy), np.ascontiguousarray(ranges, dtype=np.float64)


def _kernel_rows(xy: np.ndarray, ranges: np.ndarray, centre: int) -> list[int]:
    return kernels.lmst_rows(xy, ranges, centre, topology._INV_RESOLUTION).tolist()


def _check_equal(xy: np.ndarray, ranges: np.ndarray, centre: int) -> None:
    want = _local_tree_neighbours_numpy(xy, ranges, centre)
    got = _kernel_rows(xy, ranges, centre)
    assert got == want, (xy.tolist(), ranges.tolist(), centre)
    far_want = _farthest_numpy(xy, centre, want)
    far_got = kernels.farthest_row(xy, centre, np.asarray(got, dtype=np.int64))
    assert _bits(far_got) == _bits(far_want)
    # The module's dispatching functions give the same answers.
    assert topology._local_tree_neighbours(xy, ranges, centre) == want
    rows, radius = topology.local_tree_rows(xy, ranges, centre)
    assert rows == want
    assert _bits(radius) == _bits(far_want)
    assert _bits(topology.farthest(xy, centre, want)) == _bits(far_want)


@settings(max_examples=300, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(1, 70),
    kind=st.sampled_from(["lattice", "uniform", "clustered"]),
    centre_at=st.floats(0.0, 1.0, exclude_max=True),
)
def test_lmst_kernel_equals_numpy(seed: int, n: int, kind: str, centre_at: float) -> None:
    xy, ranges = _scene(seed, n, kind)
    _check_equal(xy, ranges, int(centre_at * n))


def test_lmst_kernel_equals_numpy_every_centre() -> None:
    """Many small scenes, every row as the centre (ties, n = 1 and 2 included)."""
    for seed in range(150):
        n = 1 + seed % 25
        for kind in ("lattice", "uniform", "clustered"):
            xy, ranges = _scene(seed, n, kind)
            for centre in range(n):
                _check_equal(xy, ranges, centre)


@pytest.mark.parametrize("n", [1, 2, 3])
def test_tiny_and_degenerate_scenes(n: int) -> None:
    # Coincident points (distance 0), out-of-range pairs and exact-boundary pairs.
    for xy in (
        np.zeros((n, 2)),
        np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]])[:n],
        np.array([[0.0, 0.0], [0.0, 5.0], [5.0, 0.0]])[:n],
    ):
        for ranges in (np.full(n, 1.0), np.array([1.0, 0.5, 2.0])[:n]):
            for centre in range(n):
                _check_equal(np.ascontiguousarray(xy), np.ascontiguousarray(ranges), centre)


def test_full_lattice_ties() -> None:
    """An 8 x 8 grid with equal ranges: every edge length is tied with many others."""
    g = np.arange(8, dtype=np.float64)
    xy = np.ascontiguousarray(np.stack(np.meshgrid(g, g), axis=-1).reshape(-1, 2))
    for r in (1.0, np.sqrt(2.0), 2.5):
        ranges = np.full(xy.shape[0], r)
        for centre in range(xy.shape[0]):
            _check_equal(xy, ranges, centre)


def test_farthest_kernel_equals_numpy() -> None:
    rng = np.random.default_rng(7)
    for _ in range(500):
        n = int(rng.integers(1, 40))
        xy = rng.normal(0.0, 10.0 ** rng.integers(-3, 3), (n, 2))
        centre = int(rng.integers(0, n))
        rows = sorted(set(rng.integers(0, n, int(rng.integers(0, n + 1))).tolist()))
        want = _farthest_numpy(xy, centre, rows)
        got = kernels.farthest_row(xy, centre, np.asarray(rows, dtype=np.int64))
        assert _bits(got) == _bits(want)
        assert _bits(topology.farthest(xy, centre, rows)) == _bits(want)
        assert _bits(topology.farthest(xy, centre, range(n))) == _bits(
            _farthest_numpy(xy, centre, range(n))
        )


def test_public_results_unchanged(monkeypatch: pytest.MonkeyPatch) -> None:
    """lmst_topology / lmst_neighbors / transmission_radius: kernels on == kernels off."""
    scenes = [_scene(seed, n, kind) for seed, n, kind in ((1, 40, "uniform"), (2, 49, "lattice"))]
    scenes += [_scene(3, 60, "clustered"), _scene(4, 1, "uniform"), _scene(5, 2, "lattice")]
    fast = []
    for xy, ranges in scenes:
        per = [lmst_topology(xy, ranges, v) for v in ("directed", "plus", "minus")]
        pos = {3 * k + 1: tuple(p) for k, p in enumerate(xy.tolist())}
        rng = {3 * k + 1: float(r) for k, r in enumerate(ranges.tolist())}
        ln = {i: lmst_neighbors(i, pos, rng) for i in pos}
        radius = [transmission_radius(i, pos, ln[i]) for i in pos]
        fast.append((per, ln, radius))
    monkeypatch.setattr(topology, "_KERNELS", False)
    for (xy, ranges), (per, ln, radius) in zip(scenes, fast, strict=True):
        assert per == [lmst_topology(xy, ranges, v) for v in ("directed", "plus", "minus")]
        pos = {3 * k + 1: tuple(p) for k, p in enumerate(xy.tolist())}
        rng = {3 * k + 1: float(r) for k, r in enumerate(ranges.tolist())}
        assert ln == {i: lmst_neighbors(i, pos, rng) for i in pos}
        slow = [transmission_radius(i, pos, ln[i]) for i in pos]
        assert [_bits(r) for r in radius] == [_bits(r) for r in slow]


def test_dispatch_uses_kernels(monkeypatch: pytest.MonkeyPatch) -> None:
    """With the kernels on, topology calls them (a broken kernel would be noticed)."""
    calls = []

    def spy(*args):  # type: ignore[no-untyped-def]
        calls.append(args)
        return kernels.lmst_rows(*args)

    monkeypatch.setattr(topology, "_lmst_rows", spy)
    xy, ranges = _scene(0, 10, "uniform")
    topology.lmst_topology(xy, ranges)
    assert len(calls) == 10
    assert topology._KERNELS is kernels.ENABLED is True


def test_one_specialization_and_odd_layouts() -> None:
    """Other layouts and dtypes are converted by the callers, never compiled anew."""
    xy, ranges = _scene(11, 12, "uniform")
    want = _local_tree_neighbours_numpy(xy, ranges, 5)
    assert topology._local_tree_neighbours(np.asfortranarray(xy), ranges, np.int32(5)) == want
    wide = np.zeros((12, 4))
    wide[:, ::2] = xy
    assert topology._local_tree_neighbours(wide[:, ::2], ranges.astype(np.float32), 5) == (
        _local_tree_neighbours_numpy(xy, ranges.astype(np.float32), 5)
    )
    assert topology.farthest(xy, np.int64(5), np.array(want, dtype=np.int32)) == (
        _farthest_numpy(xy, 5, want)
    )
    for kernel in (kernels.lmst_rows, kernels.farthest_row):
        assert len(kernel.signatures) == 1
    with pytest.raises(TypeError):
        kernels.lmst_rows(np.asfortranarray(np.zeros((3, 2))), np.ones(3), 0, 1e9)


def test_warm_up_runs() -> None:
    kernels.warm_up()


def test_environment_switch() -> None:
    """LMST_SWARM_KERNELS=0 selects the numpy reference (read at import)."""
    code = "import agents.kernels as k, agents.topology as t; print(k.ENABLED, t._KERNELS)"
    for value, expect in (("0", "False False"), ("1", "True True")):
        env = {**os.environ, "LMST_SWARM_KERNELS": value}
        out = subprocess.run(
            [sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True, text=True
        )
        assert out.returncode == 0, out.stderr
        assert out.stdout.strip() == expect


# -- the controller's rows ---------------------------------------------------------------


def _ulps(a: float, b: float) -> int:
    """Distance of two finite doubles in units in the last place."""
    ia, ib = (struct.unpack("<q", _bits(v))[0] for v in (a, b))
    ia = ia if ia >= 0 else -(2**63) - ia
    ib = ib if ib >= 0 else -(2**63) - ib
    return abs(ia - ib)


def _hypot_cases(rng: np.random.Generator, n: int) -> list[tuple[float, float]]:
    """Normal-range pairs: metres of a swarm, wide exponents, zeros and exact cases."""
    out = [(0.0, 0.0), (-0.0, 0.0), (3.0, 4.0), (-3.0, 4.0), (1e-300, 1e300), (1e308, 1e308)]
    out += [(x, 0.0) for x in (1.0, -2.5, 1e-300)] + [(0.0, y) for y in (1.0, -7.0)]
    out += [tuple(p) for p in rng.normal(0.0, 5.0, (n, 2)).tolist()]
    big = 10.0 ** rng.uniform(-300.0, 300.0, (n, 2)) * rng.choice([-1.0, 1.0], (n, 2))
    out += [tuple(p) for p in big.tolist()]
    near = rng.uniform(1.0, 1.0 + 1e-9, n)  # nearly equal coordinates
    out += list(zip(near.tolist(), (near * rng.uniform(0.999, 1.001, n)).tolist(), strict=True))
    return out


HYPOT_IS_CPYTHON = all(
    _bits(kernels.py_hypot(x, y)) == _bits(math.hypot(x, y))
    for x, y in _hypot_cases(np.random.default_rng(0), 300)
)


def test_py_hypot_equals_math_hypot() -> None:
    """py_hypot is CPython's math.hypot bit for bit (libm's hypot is not, ~0.2 % of pairs).

    Another CPython whose math.hypot changed would fail here: the rows would then differ
    from the reference in the last bits (the row tests still bound them by ulps).
    """
    cases = _hypot_cases(np.random.default_rng(1), 20000)
    bad = [(x, y) for x, y in cases if _bits(kernels.py_hypot(x, y)) != _bits(math.hypot(x, y))]
    assert not bad, (sys.version, bad[:5])
    for x, y in ((math.inf, 1.0), (1.0, -math.inf), (math.inf, math.nan)):
        assert kernels.py_hypot(x, y) == math.inf == math.hypot(x, y)
    assert math.isnan(kernels.py_hypot(math.nan, 1.0))
    # Subnormals (|x| < 2**-1022 m, never a robot's geometry): within one ulp.
    rng = np.random.default_rng(2)
    for x, y in (rng.normal(0.0, 1.0, (2000, 2)) * 1e-310).tolist():
        assert _ulps(kernels.py_hypot(x, y), math.hypot(x, y)) <= 1


@pytest.fixture(scope="module")
def controllers(tmp_path_factory: pytest.TempPathFactory) -> dict[str, SafeController]:
    cache = tmp_path_factory.mktemp("kernels-controller-cache")
    compiled = load_or_compile(cache)
    return {
        "paper": SafeController(ctl_tests.PAPER, compiled),
        "fast": SafeController(ctl_tests.CONFIG, compiled),
        "paper-solve": SafeController(ctl_tests.PAPER, compiled, shortcut=False),
    }


def _assert_rows_equal(got: list[tuple[float, ...]], want: list[tuple[float, ...]]) -> None:
    """Same structure (a list of float tuples), values within a few ulps (equal here)."""
    assert type(got) is list and len(got) == len(want)
    for g, w in zip(got, want, strict=True):
        assert type(g) is tuple and len(g) == len(w)
        assert all(type(v) is float for v in g)
    if got:
        np.testing.assert_allclose(np.array(got), np.array(want), rtol=1e-14, atol=1e-15)
    if HYPOT_IS_CPYTHON:  # the same operations in the same order: the same bits
        assert [[_bits(v) for v in g] for g in got] == [[_bits(v) for v in w] for w in want]


def _check_rows(ctl: SafeController, inp: ControllerInput) -> None:
    """The kernels' rows (and the cap's order) equal the Python reference's."""
    v = inp.v_i
    vx, vy = float(v[0]), float(v[1])
    rel, vel, rad = inp.neighbour_rel_pos, inp.neighbour_vel, inp.neighbour_radius
    got = ctl._range_rows(vx, vy, rel, vel, rad)
    want = ctl._range_rows_python(vx, vy, rel, vel, rad)
    _assert_rows_equal(got[0], want[0])
    _assert_rows_equal(got[1], want[1])
    s_rel, s_vel, s_rad = inp.sensed_rel_pos, inp.sensed_vel, inp.sensed_radius
    coop = np.asarray(inp.sensed_cooperative, dtype=bool)
    rows = ctl._escape_rows(vx, vy, s_rel, s_vel, s_rad, inp.sensed_a_max, coop)
    ref = ctl._escape_rows_python(
        vx,
        vy,
        s_rel.tolist(),
        s_vel.tolist(),
        s_rad.tolist(),
        inp.sensed_a_max.tolist(),
        coop.tolist(),
    )
    _assert_rows_equal(rows, ref)
    if rows:
        h = np.array([r[2] for r in ref])
        keys = kernels.safety_keys(s_rel, s_vel, s_rad, h, vx, vy, ctl.config.radius)
        want_keys = ctl._safety_keys_python(vx, vy, s_rel, s_vel, s_rad, ref)
        assert keys.shape == (len(rows), 3)
        for col, w in zip(keys.T, want_keys, strict=True):
            np.testing.assert_allclose(col, w, rtol=1e-14, atol=1e-15)
            if HYPOT_IS_CPYTHON:
                assert col.tobytes() == w.tobytes()
        order = ctl._safety_first(vx, vy, s_rel, s_vel, s_rad, ref)
        ref_order = np.lexsort((np.arange(len(ref)), want_keys[2], want_keys[1], want_keys[0]))
        assert order.tolist() == ref_order.tolist()
    _check_fused(ctl, inp)


def _check_fused(ctl: SafeController, inp: ControllerInput) -> None:
    """kernels.control_rows (the hot path's one call) equals the Python reference: the same
    prepared rows, the same cap, and the same verdict and point of the exact shortcut."""
    got = ctl._prepared(ctl._compiled_rows(inp))
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(controller, "_KERNELS", False)
        want = ctl._rows(inp)
        reference = ctl._nominal_if_optimal(inp, want, 0.0)
    for name in ("range_rows", "safety_rows", "dv"):
        _assert_rows_equal(getattr(got, name), getattr(want, name))
    assert got.cooperative == want.cooperative
    assert (got.vx, got.vy) == (want.vx, want.vy)
    for keep in ("keep_n", "keep_s"):
        g, w = getattr(got, keep), getattr(want, keep)
        assert (g is None) == (w is None) and (g is None or g.tolist() == w.tolist())
    ok, ux, uy, t = ctl._compiled_rows(inp).nominal.tolist()
    assert (bool(ok) and ctl._shortcut) == (reference is not None)
    if reference is not None:
        assert reference.gain == t
        a = ctl.config.a_max
        u = ctl._enforce_limits(got.vx, got.vy, ux * a, uy * a)
        assert reference.u.tolist() == u.tolist()


def _adversarial(cfg: ControllerConfig) -> list[ControllerInput]:
    """Contact, zero distances, cooperative or not, a_j > a_i, a_j = 0, a crowd > s_max."""
    dt, hz = cfg.dt_c, cfg.beacon_period
    keep = cfg.radius + cfg.safety_margin
    v_i = np.array([0.7, -0.3]) * cfg.v_max / 2.0
    o_vel = np.array([[-0.4, 0.1], [0.0, 0.0], [0.3, 0.3], [0.5, -0.2], [0.0, 0.2]])
    w = v_i - o_vel
    s_rel = np.array(
        [
            w[0] * dt,  # r_j - r_i - w dt == 0 exactly: the next-step distance is 0
            [0.0, 0.0],  # coincident centres now
            [keep + 0.05, 0.0],  # in contact (inside the keep-out radius)
            [0.0, keep + 0.1 + 1e-12],  # just outside it
            [3.0, -2.0],  # far
        ]
    )
    n_vel = np.array([[0.1, 0.2], [0.0, 0.0], [-0.2, 0.0]])
    n_rel = np.array(
        [
            -(n_vel[0] - v_i) * hz,  # one beacon period ahead at distance 0
            [cfg.comm_range, 0.0],  # on the range
            [0.0, -0.5],
        ]
    )
    base = dict(
        v_i=v_i,
        neighbour_rel_pos=n_rel,
        neighbour_vel=n_vel,
        neighbour_radius=np.array([0.1, 0.0, 0.2]),
        sensed_rel_pos=s_rel,
        sensed_vel=o_vel,
        sensed_radius=np.array([0.1, 0.1, 0.1, 0.0, 0.3]),
    )
    a = cfg.a_max
    out = []
    for a_obj, coop in (
        ([a, a, a, a, a], None),  # all cooperative robots
        ([2 * a, 3 * a, 0.5 * a, a, 0.0], [False, False, True, True, False]),  # a_j > a_i
        ([0.0, 0.0, 0.0, 0.0, 0.0], [True, False, True, False, True]),  # a_j = 0, coop
        ([a, 0.0, 5 * a, 0.0, a], [True, False, False, True, False]),
    ):
        inp = dict(base, sensed_a_max=np.array(a_obj))
        if coop is not None:
            inp["sensed_cooperative"] = np.array(coop)
        out.append(ControllerInput(**inp))
    out.append(ControllerInput(v_i=np.zeros(2)))  # nothing around
    out.append(ControllerInput(v_i=np.array([cfg.v_max, 0.0])))  # on the speed bound
    # A crowd: more objects than s_max, some in contact, some coincident, ties in h.
    rng = np.random.default_rng(3)
    k = 3 * cfg.s_max
    crowd = rng.uniform(-1.5, 1.5, (k, 2))
    crowd[:4] = 0.0
    crowd[4:8] = [[keep, 0.0], [0.0, keep], [-keep, 0.0], [0.0, -keep]]
    c_vel = rng.uniform(-0.5, 0.5, (k, 2)) * cfg.v_max
    c_vel[8:12] = 0.0
    out.append(
        ControllerInput(
            v_i=v_i,
            sensed_rel_pos=crowd,
            sensed_vel=c_vel,
            sensed_radius=np.full(k, cfg.radius),
            sensed_a_max=np.where(rng.random(k) < 0.3, 0.0, rng.uniform(0.0, 3.0 * a, k)),
            sensed_cooperative=rng.random(k) < 0.5,
        )
    )
    return out


def test_controller_rows_kernels_equal_python_adversarial(
    controllers: dict[str, SafeController],
) -> None:
    for ctl in controllers.values():
        for inp in _adversarial(ctl.config):
            _check_rows(ctl, inp)


@settings(max_examples=200, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(0, 12),
    s=st.integers(0, 30),
    which=st.sampled_from(["paper", "fast"]),
)
def test_controller_rows_kernels_equal_python_random(
    controllers: dict[str, SafeController], seed: int, n: int, s: int, which: str
) -> None:
    ctl = controllers[which]
    _check_rows(ctl, ctl_tests.random_input(np.random.default_rng(seed), ctl.config, n, s))


def test_controller_solve_kernels_on_equals_off(
    controllers: dict[str, SafeController], monkeypatch: pytest.MonkeyPatch
) -> None:
    """SafeController.solve with the kernels on and off: the same commands (to 1e-12)."""
    rng = np.random.default_rng(11)
    inputs = []
    for ctl in controllers.values():
        inputs += [(ctl, inp) for inp in _adversarial(ctl.config)]
        for _ in range(60):
            n, s = int(rng.integers(0, 11)), int(rng.integers(0, 30))
            inputs.append((ctl, ctl_tests.random_input(rng, ctl.config, n, s)))
    assert controller._KERNELS is True
    fast = [ctl.solve(inp) for ctl, inp in inputs]
    monkeypatch.setattr(controller, "_KERNELS", False)
    slow = [ctl.solve(inp) for ctl, inp in inputs]
    solved = 0
    for a, b in zip(fast, slow, strict=True):
        assert a.status == b.status and a.truncated == b.truncated
        solved += a.status != "nominal"
        for name in ("u", "weights", "w", "safety_slack", "range_slack"):
            np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=0, atol=1e-12)
        assert abs(a.gain - b.gain) <= 1e-12
    assert solved > 20  # the solver ran, not only the exact shortcut


def test_controller_rows_dispatch_and_layouts(
    controllers: dict[str, SafeController], monkeypatch: pytest.MonkeyPatch
) -> None:
    """The kernels are called; other layouts are converted; read-only arrays are accepted."""
    ctl = controllers["paper"]
    inp = ctl_tests.random_input(np.random.default_rng(5), ctl.config, 6, 20)
    calls = []
    for name, kernel in (
        ("_range_kernel", kernels.range_rows),
        ("_escape_kernel", kernels.escape_rows),
        ("_keys_kernel", kernels.safety_keys),
        ("_control_kernel", kernels.control_rows),
    ):

        def spy(*args, _k=kernel, _n=name):  # type: ignore[no-untyped-def]
            calls.append(_n)
            return _k(*args)

        monkeypatch.setattr(controller, name, spy)
    want = ctl._rows(inp)
    assert calls == ["_control_kernel"]  # one call a step: the rows and the shortcut's test
    ctl._range_rows(0.1, 0.0, inp.neighbour_rel_pos, inp.neighbour_vel, inp.neighbour_radius)
    assert calls[1:] == ["_range_kernel"]
    # Fortran-ordered and strided copies of the same input; read-only arrays.
    wide = np.zeros((20, 4))
    wide[:, ::2] = inp.sensed_rel_pos
    frozen = inp.sensed_vel.copy()
    frozen.flags.writeable = False
    odd = ControllerInput(
        v_i=inp.v_i,
        neighbour_rel_pos=np.asfortranarray(inp.neighbour_rel_pos),
        neighbour_vel=inp.neighbour_vel,
        neighbour_radius=inp.neighbour_radius,
        sensed_rel_pos=wide[:, ::2],
        sensed_vel=frozen,
        sensed_radius=inp.sensed_radius,
        sensed_a_max=inp.sensed_a_max,
        sensed_cooperative=inp.sensed_cooperative,
    )
    got = ctl._rows(odd)
    assert got.range_rows == want.range_rows and got.dv == want.dv
    assert got.safety_rows == want.safety_rows
    assert got.keep_s.tolist() == want.keep_s.tolist()
    for kernel in (
        kernels.range_rows,
        kernels.escape_rows,
        kernels.safety_keys,
        kernels.control_rows,
        kernels.py_hypot,
    ):
        assert len(kernel.signatures) == 1


def test_warm_up_covers_the_controller_kernels() -> None:
    """warm_up calls the row kernels with the hot path's types: nothing left to compile."""
    kernels.warm_up()
    for kernel in (
        kernels.range_rows,
        kernels.escape_rows,
        kernels.safety_keys,
        kernels.control_rows,
    ):
        assert len(kernel.signatures) == 1
        assert kernel.overloads  # compiled (or loaded from the cache), not lazily later


def _neighbourhood_reference(
    xy: np.ndarray, vel: np.ndarray, ranges: np.ndarray, centre: int, horizon: float
) -> tuple[list[int], float, int]:
    """The LMST (numpy reference) and eq. 15's leavers (agents.netchange) of row centre."""
    rows = _local_tree_neighbours_numpy(xy, ranges, centre)
    others = np.delete(np.arange(len(xy)), centre)
    leavers = count_leavers(xy[centre], xy[others], vel[others], float(ranges[centre]), horizon)
    return rows, _farthest_numpy(xy, centre, rows), leavers


@settings(max_examples=200, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(1, 30),
    kind=st.sampled_from(["lattice", "uniform", "clustered"]),
    on_the_edge=st.booleans(),
)
def test_neighbourhood_kernel_equals_the_references(
    seed: int, n: int, kind: str, on_the_edge: bool
) -> None:
    """kernels.neighbourhood (the agent's one call for its LMST and eq. 15's leavers)
    gives the numpy LMST's rows and radius and count_leavers' count, bit for bit,
    including neighbours whose predicted offset lies within the hypot band of l^R."""
    xy, ranges = _scene(seed, n, kind)
    rng = np.random.default_rng(seed)
    vel = rng.uniform(-2.0, 2.0, (n, 2))
    centre, horizon = int(rng.integers(n)), float(rng.choice([0.0, 0.1, 0.5]))
    if on_the_edge and n > 1:  # a neighbour predicted exactly at l^R (the band decides)
        j = (centre + 1) % n
        angle = rng.uniform(0.0, 2.0 * np.pi)
        edge = xy[centre] + ranges[centre] * np.array([np.cos(angle), np.sin(angle)])
        xy[j] = edge - vel[j] * horizon
    want = _neighbourhood_reference(xy, vel, ranges, centre, horizon)
    others = np.delete(np.arange(n), centre)
    x, y = xy[centre].tolist()
    rows, radius, leavers = kernels.neighbourhood(
        np.ascontiguousarray(xy[others]),
        np.ascontiguousarray(vel[others]),
        np.ascontiguousarray(ranges[others]),
        x,
        y,
        float(ranges[centre]),
        centre,
        topology._INV_RESOLUTION,
        horizon,
        netchange._HYPOT_BAND,
    )
    assert (rows.tolist(), _bits(radius), leavers) == (want[0], _bits(want[1]), want[2])


@pytest.mark.parametrize("n", [0, 1, 7, 8, 9, 15, 16, 17, 127, 128, 129, 255, 256, 257, 1000])
def test_column_sum_is_numpys_pairwise_sum(n: int) -> None:
    """column_sum adds as numpy's pairwise summation does, so the exact shortcut's mean
    is numpy's bit for bit: on every block-size edge, with values whose sum depends on
    the order of the additions (mixed magnitudes, cancellations)."""
    rng = np.random.default_rng(n)
    a = rng.standard_normal((n, 2)) * 10.0 ** rng.integers(-8, 9, (n, 2))
    a = np.ascontiguousarray(a)
    for col in (0, 1):
        assert _bits(kernels.column_sum(a, col)) == _bits(float(a[:, col].sum()))
