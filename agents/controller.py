"""Per-robot convex controller (SPEC §7 "Controller", paper Section 4, eqs. 16-18).

Every control period ``dt_c`` robot i solves one convex program in normalised units
(accelerations divided by ``a_max``, written u~; derivation in docs/controller.md)::

    minimise   ||u~ - target||^2 + mu ||b - b_nom||^2 + lam_w ||w~||_1 + sum(rho') + sum(sigma')
    subject to u~ = sum_j b_j (v_j - v_i) / a_max + w~,   b >= 0,  sum(b) <= 1
               ||u~|| <= 1                                      (acceleration bound, eq. 1)
               ||v_i / v_max + (a_max dt_c / v_max) u~|| <= 1   (speed bound after the step)
               F_j . u~ <= f_j + rho'_j / lam_rho   per logical neighbour j (soft range)
               e_k . u~ <= h_k + sigma'_k / lam_sigma  per sensed object k (soft safety)
               rho' >= 0, sigma' >= 0

and applies ``u = a_max u~``. ``target`` is the uniform average of ``v_j - v_i`` (eq. 17),
``b_nom`` its uniform weights; ``b`` are the paper's weights times the gain
(``a = b / sum b``), ``w`` the avoidance term. The range rows are the linearised
``||r_ij + (v_j - v_i - u dt_c) dT|| <= l^R + s_j + rho_j`` (the L1 relaxation of
maximising Delta n_i), the safety rows the discrete-time escapes of agents.safety. The
program is always feasible, strictly convex in (u, b), hence has a unique solution.

The model is built once with cvxpy (DPP); its parameter -> solver-data map is affine and is
extracted once and stored (npz, no pickle). Every step evaluates the map with numpy and
feeds clarabel directly through ``update``. ``import agents.controller`` does not import
cvxpy; only :func:`compile_controller` and :func:`build_problem` do.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import json
import logging
import math
import os
import tempfile
import time
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from agents.safety import escape_halfspace

if TYPE_CHECKING:  # pragma: no cover - typing only
    import cvxpy as cp

__all__ = [
    "MODEL_VERSION",
    "CompiledController",
    "ControlResult",
    "ControllerConfig",
    "ControllerInput",
    "SafeController",
    "build_problem",
    "compile_controller",
    "consensus_command",
    "default_cache_dir",
    "load_or_compile",
]

FloatArray = NDArray[np.float64]

_LOG = logging.getLogger(__name__)

#: Bump whenever the cvxpy model, the parameter layout or the stored format changes.
MODEL_VERSION = "safe-qp-4"

_SPEED_TOLERANCE = 1e-6  # relative excess of ||v_i|| over v_max accepted as round-off
_SLACK_ACTIVE = 1e-6  # normalised safety slack above which slack_active is reported
_H_CLIP = 3.0  # |row . u~| <= 1, so right-hand sides above 1 never bind
_GAP_TOLERANCE = 1e-10  # clarabel tol_gap_abs / tol_gap_rel (docs/controller.md)


# --------------------------------------------------------------------------------------
# Configuration, input and result
# --------------------------------------------------------------------------------------


#: margin (normalised units) by which the nominal point must satisfy every row to skip the solve
_SHORTCUT_TOL = 1e-9

# The rows are built by compiled kernels (agents/kernels.py) unless LMST_SWARM_KERNELS=0
# (read once, as agents.topology does); the Python loops below are their reference.
# numba is imported on the first rows built, not with this module.
_KERNELS = os.environ.get("LMST_SWARM_KERNELS", "1").strip() != "0"


def _bind_kernels() -> None:
    global _range_kernel, _escape_kernel, _keys_kernel, _control_kernel
    from agents import kernels

    _range_kernel = kernels.range_rows
    _escape_kernel = kernels.escape_rows
    _keys_kernel = kernels.safety_keys
    _control_kernel = kernels.control_rows


def _range_kernel(*args: Any) -> FloatArray:  # replaced by the kernel on first call
    _bind_kernels()
    return _range_kernel(*args)


def _escape_kernel(*args: Any) -> FloatArray:  # replaced by the kernel on first call
    _bind_kernels()
    return _escape_kernel(*args)


def _keys_kernel(*args: Any) -> FloatArray:  # replaced by the kernel on first call
    _bind_kernels()
    return _keys_kernel(*args)


def _control_kernel(*args: Any) -> tuple[FloatArray, FloatArray, NDArray[np.int64], FloatArray]:
    _bind_kernels()  # replaced by the kernel on first call
    return _control_kernel(*args)


def _contiguous(args: tuple[Any, ...]) -> tuple[Any, ...]:
    """``args`` with every array C-contiguous (the kernels' only layout)."""
    return tuple(np.ascontiguousarray(a) if isinstance(a, np.ndarray) else a for a in args)


def _check_positive(name: str, value: float) -> None:
    if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")


def _check_non_negative(name: str, value: float) -> None:
    if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
        raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")


@dataclass(frozen=True)
class ControllerConfig:
    """Limits, geometry and weights of one robot's controller.

    Units: ``a_max`` m/s^2, ``v_max`` m/s, ``dt_c`` (control period, eq. 16) s,
    ``beacon_period`` (Delta T) s, ``comm_range`` (l^R) m, ``radius`` (s_i) m,
    ``safety_margin`` (added to every keep-out radius) m. ``braking_fraction`` in (0, 1] is
    the share of the available deceleration the braking curve assumes
    (docs/safety.md). Weights are dimensionless in the normalised program (module
    docstring): ``weight_regulariser`` mu pulls b to the uniform weights of the nominal
    command, ``weight_avoid`` prices w, ``weight_range`` one full-acceleration step of
    predicted range violation, ``weight_safety`` one unit of normalised safety slack;
    ``weight_safety >> weight_range >> weight_avoid``. ``noncooperative_priority`` >= 1
    multiplies the safety slack's price for an object that does not run this controller
    (an obstacle): when rows conflict, the robot gives way to what cannot give way
    (docs/safety.md, "When rows conflict"). ``l_max`` / ``s_max`` are the padded
    numbers of logical neighbours and sensed objects.
    """

    a_max: float
    v_max: float
    dt_c: float
    beacon_period: float
    comm_range: float
    radius: float
    safety_margin: float = 0.05
    braking_fraction: float = 0.5
    weight_regulariser: float = 0.05
    weight_avoid: float = 1.0
    weight_range: float = 10.0
    weight_safety: float = 1.0e3
    noncooperative_priority: float = 10.0
    l_max: int = 8
    s_max: int = 12
    max_iter: int = 100

    def __post_init__(self) -> None:
        for name in ("a_max", "v_max", "dt_c", "beacon_period", "comm_range", "radius"):
            _check_positive(name, getattr(self, name))
        _check_non_negative("safety_margin", self.safety_margin)
        _check_positive("braking_fraction", self.braking_fraction)
        if self.braking_fraction > 1.0:
            raise ValueError(f"braking_fraction must be <= 1, got {self.braking_fraction!r}")
        for name in ("weight_regulariser", "weight_avoid", "weight_range", "weight_safety"):
            _check_positive(name, getattr(self, name))
        if not self.weight_safety > self.weight_range > self.weight_avoid:
            raise ValueError(
                "weights must satisfy weight_safety > weight_range > weight_avoid, got "
                f"{self.weight_safety!r}, {self.weight_range!r}, {self.weight_avoid!r}"
            )
        if not (math.isfinite(self.noncooperative_priority) and self.noncooperative_priority >= 1):
            raise ValueError(
                f"noncooperative_priority must be >= 1, got {self.noncooperative_priority!r}"
            )
        for name in ("l_max", "s_max", "max_iter"):
            value = getattr(self, name)
            if not (isinstance(value, int) and not isinstance(value, bool) and value >= 1):
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")


def _array(name: str, value: ArrayLike, shape: tuple[int | None, ...]) -> FloatArray:
    """``value`` as a finite float64 array of ``shape`` (None: any length), else ValueError."""
    if type(value) is np.ndarray and value.dtype == np.float64:
        arr = value
    else:
        try:
            arr = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{name} must be a numeric array, got {value!r}") from exc
        if arr.size == 0 and len(shape) == 2 and arr.ndim == 1:
            arr = arr.reshape(0, shape[1] or 0)
    if arr.ndim != len(shape) or any(
        want is not None and want != got for want, got in zip(shape, arr.shape, strict=True)
    ):
        raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
    # A finite sum implies finite entries (NaN and inf propagate); only a non-finite sum,
    # which may also be an overflow, needs the elementwise check.
    if not math.isfinite(float(arr.sum())) and not np.isfinite(arr).all():
        raise ValueError(f"{name} must be finite")
    return arr


@dataclass(frozen=True)
class ControllerInput:
    """What robot i knows at one control step (navigation frame, m and m/s).

    * ``v_i`` (2,): own velocity, ``||v_i|| <= v_max``;
    * logical neighbours (L): ``neighbour_rel_pos`` (L, 2) ``r_j - r_i``,
      ``neighbour_vel`` (L, 2), ``neighbour_radius`` (L,);
    * sensed objects within l^s, robots and obstacles (S): ``sensed_rel_pos`` (S, 2),
      ``sensed_vel`` (S, 2), ``sensed_radius`` (S,), ``sensed_a_max`` (S,) (0 for static
      obstacles), ``sensed_cooperative`` (S,) bool: the object runs this controller and
      takes its share of each pair constraint. ``None`` means ``sensed_a_max > 0``
      (robots move, obstacles are static); pass it explicitly for moving obstacles.

    Validated on construction (shapes, finiteness, signs; ValueError names the field).
    float64 arrays are kept, not copied: do not mutate them afterwards.
    """

    v_i: FloatArray
    neighbour_rel_pos: FloatArray = field(default_factory=lambda: np.zeros((0, 2)))
    neighbour_vel: FloatArray = field(default_factory=lambda: np.zeros((0, 2)))
    neighbour_radius: FloatArray = field(default_factory=lambda: np.zeros(0))
    sensed_rel_pos: FloatArray = field(default_factory=lambda: np.zeros((0, 2)))
    sensed_vel: FloatArray = field(default_factory=lambda: np.zeros((0, 2)))
    sensed_radius: FloatArray = field(default_factory=lambda: np.zeros(0))
    sensed_a_max: FloatArray = field(default_factory=lambda: np.zeros(0))
    sensed_cooperative: NDArray[np.bool_] | None = None

    def __post_init__(self) -> None:
        put = object.__setattr__
        put(self, "v_i", _array("v_i", self.v_i, (2,)))
        n_rel = _array("neighbour_rel_pos", self.neighbour_rel_pos, (None, 2))
        n = n_rel.shape[0]
        put(self, "neighbour_rel_pos", n_rel)
        put(self, "neighbour_vel", _array("neighbour_vel", self.neighbour_vel, (n, 2)))
        n_rad = _array("neighbour_radius", self.neighbour_radius, (n,))
        if n and n_rad.min() < 0:
            raise ValueError("neighbour_radius must be >= 0")
        put(self, "neighbour_radius", n_rad)
        s_rel = _array("sensed_rel_pos", self.sensed_rel_pos, (None, 2))
        s = s_rel.shape[0]
        put(self, "sensed_rel_pos", s_rel)
        put(self, "sensed_vel", _array("sensed_vel", self.sensed_vel, (s, 2)))
        s_rad = _array("sensed_radius", self.sensed_radius, (s,))
        if s and s_rad.min() < 0:
            raise ValueError("sensed_radius must be >= 0")
        put(self, "sensed_radius", s_rad)
        s_acc = _array("sensed_a_max", self.sensed_a_max, (s,))
        if s and s_acc.min() < 0:
            raise ValueError("sensed_a_max must be >= 0")
        put(self, "sensed_a_max", s_acc)
        if self.sensed_cooperative is None:
            coop = s_acc > 0.0
        else:
            coop = np.asarray(self.sensed_cooperative)
            if coop.shape != (s,) or coop.dtype != np.bool_:
                raise ValueError(f"sensed_cooperative must be a bool array of shape ({s},)")
        put(self, "sensed_cooperative", coop)

    @classmethod
    def trusted(
        cls,
        *,
        v_i: FloatArray,
        neighbour_rel_pos: FloatArray,
        neighbour_vel: FloatArray,
        neighbour_radius: FloatArray,
        sensed_rel_pos: FloatArray,
        sensed_vel: FloatArray,
        sensed_radius: FloatArray,
        sensed_a_max: FloatArray,
        sensed_cooperative: NDArray[np.bool_],
    ) -> ControllerInput:
        """An input built from already-validated data, without re-checking it.

        For the agent's step, whose arrays come from the wire codec (finite, right
        shapes, positive radii) and the neighbour table: validation was a sixth of
        the controller's time. Everything must already be float64 (bool for
        ``sensed_cooperative``) with the documented shapes; other callers use the
        checked constructor.
        """
        inp = object.__new__(cls)
        put = object.__setattr__
        put(inp, "v_i", v_i)
        put(inp, "neighbour_rel_pos", neighbour_rel_pos.reshape(-1, 2))
        put(inp, "neighbour_vel", neighbour_vel.reshape(-1, 2))
        put(inp, "neighbour_radius", neighbour_radius)
        put(inp, "sensed_rel_pos", sensed_rel_pos.reshape(-1, 2))
        put(inp, "sensed_vel", sensed_vel.reshape(-1, 2))
        put(inp, "sensed_radius", sensed_radius)
        put(inp, "sensed_a_max", sensed_a_max)
        put(inp, "sensed_cooperative", sensed_cooperative)
        return inp


@dataclass(frozen=True)
class ControlResult:
    """Outcome of one controller step.

    ``u`` (2,) m/s^2 is the command to apply; ``weights`` (L,) the paper's a_ij over the
    given logical neighbours (on the simplex; uniform when the gain is ~0; 0 for
    neighbours dropped by truncation); ``gain`` = sum b; ``w`` (2,) m/s^2 the avoidance
    term, with the projection onto the limits that ``u`` got (so that u = Σ gain·a_j
    (v_j − v_i) + w holds to the solver's tolerance); ``safety_slack`` (S,) in m/s^2 per
    given sensed object; ``range_slack`` (L,) in m per given logical neighbour;
    ``slack_active`` when any safety slack exceeds 1e-6
    a_max; ``status`` "solved", "almost_solved" or "failsafe:<clarabel status>";
    ``solve_ms`` wall time of the whole step; ``truncated`` when more than l_max
    neighbours (the nearest are kept) or s_max objects (those that matter for safety
    first: ``SafeController._safety_first``) were given; ``iterations``
    of the interior-point solver.
    """

    u: FloatArray
    weights: FloatArray
    gain: float
    w: FloatArray
    safety_slack: FloatArray
    range_slack: FloatArray
    slack_active: bool
    status: str
    solve_ms: float
    truncated: bool
    iterations: int = 0


# --------------------------------------------------------------------------------------
# Baseline: paper eq. 17 with uniform weights
# --------------------------------------------------------------------------------------


def _speed_scale(vx: float, vy: float, sx: float, sy: float, v_max: float) -> float:
    """Largest t in [0, 1] with ||v + t s|| <= v_max, for ||v|| <= v_max (plain floats)."""
    aa = sx * sx + sy * sy
    if aa == 0.0:
        return 1.0
    bb = 2.0 * (vx * sx + vy * sy)
    cc = vx * vx + vy * vy - v_max * v_max
    if cc >= 0.0:  # on the speed bound: only steps that do not speed up are allowed
        return 1.0 if bb <= -aa else max(0.0, -bb / aa)
    disc = math.sqrt(bb * bb - 4.0 * aa * cc)
    root = (-bb + disc) / (2.0 * aa) if bb <= 0.0 else (-2.0 * cc) / (bb + disc)
    return min(1.0, root)


def _check_speed(v_i: FloatArray, v_max: float) -> FloatArray:
    speed = math.hypot(v_i[0], v_i[1])
    if speed > v_max * (1.0 + _SPEED_TOLERANCE):
        raise ValueError(f"||v_i|| = {speed!r} exceeds v_max = {v_max!r} (eq. 1)")
    if speed > v_max:
        return v_i * (v_max / speed)
    return v_i


def _consensus_scale(
    vx: float, vy: float, mx: float, my: float, a_max: float, v_max: float, dt_c: float
) -> float:
    """Factor t of the saturated consensus command ``t * mean_j (v_j - v_i)``."""
    norm = math.hypot(mx, my)
    if norm == 0.0:
        return 0.0
    t = min(1.0, a_max / norm)
    return t * _speed_scale(vx, vy, t * dt_c * mx, t * dt_c * my, v_max)


def _target_gain(norm: float) -> float:
    """Scale of the tracking target ``gain * mean_j (v_j - v_i) / a_max`` (normalised).

    Inside the unit disk the target is the average itself; outside, its norm becomes
    ``min(2 r - 1, 3)`` (continuous at r = 1, bounded), so the projection onto the disk,
    the saturated eq. 17 command, stays the minimiser while the multiplier
    ``2 (|target| - 1)`` of ``||u~|| <= 1`` is strictly positive.
    """
    if norm <= 1.0:
        return 1.0
    return min(2.0 * norm - 1.0, 3.0) / norm


def consensus_command(
    v_i: ArrayLike, neighbour_vel: ArrayLike, a_max: float, v_max: float, dt_c: float
) -> FloatArray:
    """Paper eq. 17 with uniform weights a_ij = 1/M, saturated (m/s^2).

    ``u = t * mean_j (v_j - v_i)`` with the largest ``t in [0, 1]`` such that
    ``||u|| <= a_max`` and ``||v_i + u dt_c|| <= v_max``. ``neighbour_vel`` is (M, 2);
    M = 0 gives u = 0. Used by ``--controller consensus`` (M = logical neighbours) and
    ``--controller flooding`` (M = physical neighbours).
    """
    for name, value in (("a_max", a_max), ("v_max", v_max), ("dt_c", dt_c)):
        _check_positive(name, value)
    v = _check_speed(_array("v_i", v_i, (2,)), v_max)
    vel = _array("neighbour_vel", neighbour_vel, (None, 2))
    if vel.shape[0] == 0:
        return np.zeros(2)
    mean_diff = vel.mean(axis=0) - v
    t = _consensus_scale(v[0], v[1], mean_diff[0], mean_diff[1], a_max, v_max, dt_c)
    return np.asarray(mean_diff * t, dtype=np.float64)


# --------------------------------------------------------------------------------------
# The cvxpy model (compile time only)
# --------------------------------------------------------------------------------------


def _parameter_layout(l_max: int, s_max: int) -> list[tuple[str, tuple[int, ...], bool]]:
    """(name, shape, nonneg) of every parameter, in the order of the flat vector p."""
    return [
        ("D", (2, l_max), False),  # (v_j - v_i) / a_max per column, 0 when inactive
        ("vel", (2,), False),  # v_i / v_max
        ("kappa", (), True),  # a_max dt_c / v_max
        ("F", (l_max, 2), False),  # range rows: -(predicted direction to j), 0 when inactive
        ("f", (l_max,), False),  # range rhs in units of a_max dt_c dT, 1 when inactive
        ("G", (s_max, 2), False),  # escape normals e_k, 0 when inactive
        ("h", (s_max,), False),  # escape rhs in units of a_max dt_c, 1 when inactive
        ("lin_u", (2,), False),  # -2 target + folded rows
        ("mu", (), True),  # weight_regulariser
        ("lin_b", (l_max,), False),  # -2 mu (target of b)
        ("w_avoid", (), True),
        ("range_scale", (), True),  # 1 / weight_range: rho column scale
        ("safety_scale", (s_max,), True),  # 1 / (weight_safety · priority): sigma column scales
    ]


def build_problem(
    l_max: int = 8, s_max: int = 12
) -> tuple[cp.Problem, dict[str, cp.Parameter], dict[str, cp.Variable]]:
    """The controller's cvxpy model (DPP) with its parameters and variables by name.

    Imports cvxpy. Used to compile the affine map and, in tests and benchmarks, as the
    reference solved with plain ``problem.solve(solver=cp.CLARABEL)``.
    """
    import cvxpy as cp

    par = {
        name: cp.Parameter(shape, name=name, nonneg=nonneg)
        for name, shape, nonneg in _parameter_layout(l_max, s_max)
    }
    u = cp.Variable(2, name="u")
    b = cp.Variable(l_max, name="b")
    w = cp.Variable(2, name="w")
    sigma = cp.Variable(s_max, name="sigma")
    rho = cp.Variable(l_max, name="rho")
    constraints = [
        u == par["D"] @ b + w,
        b >= 0,
        cp.sum(b) <= 1,
        sigma >= 0,
        rho >= 0,
        cp.norm(u) <= 1,
        cp.norm(par["vel"] + par["kappa"] * u) <= 1,
        par["G"] @ u <= par["h"] + cp.multiply(par["safety_scale"], sigma),
        par["F"] @ u <= par["f"] + par["range_scale"] * rho,
    ]
    objective = (
        cp.sum_squares(u)
        + par["lin_u"] @ u
        + par["mu"] * cp.sum_squares(b)
        + par["lin_b"] @ b
        + par["w_avoid"] * cp.norm1(w)
        + cp.sum(rho)
        + cp.sum(sigma)
    )
    problem = cp.Problem(cp.Minimize(objective), constraints)
    if not problem.is_dpp():  # pragma: no cover - guards edits of the model
        raise RuntimeError("controller model is not DPP")
    variables = {"u": u, "b": b, "w": w, "sigma": sigma, "rho": rho}
    return problem, par, variables


def _set_parameters(
    params: dict[str, cp.Parameter], layout: dict[str, slice], p: FloatArray
) -> None:
    for name, param in params.items():
        param.value = p[layout[name]].reshape(param.shape)


def compile_controller(l_max: int = 8, s_max: int = 12) -> CompiledController:
    """Build the model and extract its affine parameter -> clarabel data map (imports cvxpy).

    The data of a DPP problem is affine in the parameters, so it is probed at p = 0 and at
    every unit vector e_k: ``data(p) = data(0) + sum_k p_k (data(e_k) - data(0))``. ``A`` and
    ``P`` are expressed on the union of the sparsity patterns seen, so that every
    parameter value maps onto one fixed pattern (clarabel's ``update`` needs that).
    """
    import cvxpy as cp

    problem, params, variables = build_problem(l_max, s_max)
    layout_list = _parameter_layout(l_max, s_max)
    offsets: dict[str, slice] = {}
    n_p = 0
    for name, shape, _ in layout_list:
        size = int(np.prod(shape, dtype=int))
        offsets[name] = slice(n_p, n_p + size)
        n_p += size

    def data_at(p: FloatArray) -> tuple[Any, ...]:
        _set_parameters(params, offsets, p)
        data, chain, inverse = problem.get_problem_data(cp.CLARABEL)
        return data, chain, inverse

    data0, chain, inverse = data_at(np.zeros(n_p))
    probes = [data0]
    for k in range(n_p):
        e = np.zeros(n_p)
        e[k] = 1.0
        probes.append(data_at(e)[0])
    compiled = CompiledController(
        meta=_json_normalised(
            {
                "model_version": MODEL_VERSION,
                "l_max": l_max,
                "s_max": s_max,
                "cvxpy_version": cp.__version__,
                "n_x": int(data0["c"].shape[0]),
                "n_rows": int(data0["b"].shape[0]),
                "n_params": n_p,
                "cones": _cones(data0["dims"]),
                "variables": _variable_slices(chain, inverse, variables),
                "parameters": [[name, list(shape)] for name, shape, _ in layout_list],
            }
        ),
        arrays=_affine_arrays(probes),
    )
    _verify_affine(compiled, data_at, np.random.default_rng(12345))
    return compiled


def _cones(dims: Any) -> list[tuple[str, int]]:
    """The cones of the clarabel data, in its order: zero, nonneg, then each SOC."""
    if dims.exp or dims.psd or dims.p3d:  # pragma: no cover - guards edits of the model
        raise RuntimeError("controller model must only use zero, nonneg and SOC cones")
    cones: list[tuple[str, int]] = []
    if dims.zero:
        cones.append(("zero", int(dims.zero)))
    if dims.nonneg:
        cones.append(("nonneg", int(dims.nonneg)))
    return cones + [("soc", int(k)) for k in dims.soc]


def _variable_slices(chain: Any, inverse: Any, variables: dict[str, Any]) -> dict[str, Any]:
    """Each cvxpy variable's (offset, size) in clarabel's x (from the cone stuffing)."""
    from cvxpy.reductions.dcp2cone.cone_matrix_stuffing import ConeMatrixStuffing

    stuffing = next(
        inv
        for red, inv in zip(chain.reductions, inverse, strict=True)
        if isinstance(red, ConeMatrixStuffing)
    )
    return {
        name: (int(stuffing.var_offsets[var.id]), int(var.size)) for name, var in variables.items()
    }


def _union_pattern(mats: list[Any]) -> Any:
    """The union of the sparsity patterns of ``mats`` (CSC, sorted indices, ones)."""
    from scipy import sparse

    pattern = sparse.csc_array(sum(abs(sparse.csc_array(m)) for m in mats))
    pattern.data[:] = 1.0
    pattern.sort_indices()
    return pattern


def _on_pattern(mat: Any, pattern: Any) -> FloatArray:
    """The entries of ``mat`` at ``pattern``'s, in CSC storage order."""
    from scipy import sparse

    coo = pattern.tocoo()
    dense = sparse.csc_array(mat).toarray()
    # pattern.tocoo() enumerates entries in CSC storage order (sorted indices).
    return np.asarray(dense[coo.row, coo.col], dtype=np.float64)


def _affine(vals: FloatArray) -> tuple[FloatArray, FloatArray]:
    """(value at p = 0, map) of values probed at 0 and at every unit vector."""
    base = vals[0]
    return base.copy(), (vals[1:] - base).T.copy()


def _affine_arrays(probes: list[dict[str, Any]]) -> dict[str, FloatArray]:
    """The fixed patterns of A and P (upper triangle) and the affine maps of A, P, q, b."""
    from scipy import sparse

    a_mats = [sparse.csc_array(d["A"]) for d in probes]
    p_mats = [sparse.triu(sparse.csc_array(d["P"]), format="csc") for d in probes]
    a_pattern, p_pattern = _union_pattern(a_mats), _union_pattern(p_mats)
    a0, a_map = _affine(np.array([_on_pattern(m, a_pattern) for m in a_mats]))
    p0, p_map = _affine(np.array([_on_pattern(m, p_pattern) for m in p_mats]))
    q0, q_map = _affine(np.array([np.asarray(d["c"], dtype=np.float64) for d in probes]))
    b0, b_map = _affine(np.array([np.asarray(d["b"], dtype=np.float64) for d in probes]))
    return {
        "a_indices": a_pattern.indices.astype(np.int64),
        "a_indptr": a_pattern.indptr.astype(np.int64),
        "p_indices": p_pattern.indices.astype(np.int64),
        "p_indptr": p_pattern.indptr.astype(np.int64),
        "a0": a0,
        "a_map": a_map,
        "p0": p0,
        "p_map": p_map,
        "q0": q0,
        "q_map": q_map,
        "b0": b0,
        "b_map": b_map,
    }


def _json_normalised(meta: dict[str, Any]) -> dict[str, Any]:
    """``meta`` as it reads back from JSON (tuples become lists), so round trips compare equal."""
    normalised: dict[str, Any] = json.loads(json.dumps(meta))
    return normalised


def _verify_affine(compiled: CompiledController, data_at: Any, rng: np.random.Generator) -> None:
    """Check the extracted map against cvxpy at a random parameter vector."""
    from scipy import sparse

    p = rng.uniform(0.1, 1.0, compiled.n_params)
    data = data_at(p)[0]
    q, b, a_data, p_data = compiled.evaluate(p)
    a = sparse.csc_array(
        (a_data, compiled.arrays["a_indices"], compiled.arrays["a_indptr"]),
        shape=(compiled.n_rows, compiled.n_x),
    )
    p_mat = sparse.csc_array(
        (p_data, compiled.arrays["p_indices"], compiled.arrays["p_indptr"]),
        shape=(compiled.n_x, compiled.n_x),
    )
    checks = {
        "q": np.max(np.abs(q - data["c"]), initial=0.0),
        "b": np.max(np.abs(b - data["b"]), initial=0.0),
        "A": abs(a - sparse.csc_array(data["A"])).max(),
        "P": abs(p_mat - sparse.triu(sparse.csc_array(data["P"]))).max(),
    }
    bad = {k: float(v) for k, v in checks.items() if not float(v) <= 1e-9}
    if bad:  # pragma: no cover - would mean the model is not affine in its parameters
        raise RuntimeError(f"parameter -> data map is not affine: {bad}")


# --------------------------------------------------------------------------------------
# The compiled map (no cvxpy needed to load or use it)
# --------------------------------------------------------------------------------------


class CompiledController:
    """The affine map p -> (q, b, A.data, P.data) of the controller model, plus layout.

    ``meta`` (JSON-able) holds versions, sizes, cones, variable slices in the solver's x and
    the parameter layout; ``arrays`` the sparsity patterns and the affine maps. Saved as
    one ``.npz`` holding the arrays and the JSON metadata, loaded without pickle or cvxpy.
    """

    def __init__(self, meta: dict[str, Any], arrays: dict[str, FloatArray]) -> None:
        self.meta = meta
        self.arrays = arrays
        self.n_x = int(meta["n_x"])
        self.n_rows = int(meta["n_rows"])
        self.n_params = int(meta["n_params"])
        self.l_max = int(meta["l_max"])
        self.s_max = int(meta["s_max"])
        self.param_slices: dict[str, slice] = {}
        offset = 0
        for name, shape in meta["parameters"]:
            size = int(np.prod(shape, dtype=int))
            self.param_slices[name] = slice(offset, offset + size)
            offset += size
        self.param_shapes = {name: tuple(shape) for name, shape in meta["parameters"]}
        self.var_slices = {
            name: slice(int(off), int(off) + int(size))
            for name, (off, size) in meta["variables"].items()
        }
        # One stacked map [q; b; A.data] = base + M p, evaluated with a single matvec.
        self._base = np.concatenate([arrays["q0"], arrays["b0"], arrays["a0"]])
        self._map = np.ascontiguousarray(
            np.vstack([arrays["q_map"], arrays["b_map"], arrays["a_map"]])
        )
        self._split = (self.n_x, self.n_x + self.n_rows)

    def evaluate(self, p: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """(q, b, A.data, P.data) at the flat parameter vector ``p``."""
        stacked = self._base + self._map @ p
        q, b, a_data = np.split(stacked, self._split)
        p_data = self.arrays["p0"] + self.arrays["p_map"] @ p
        return q, b, a_data, p_data

    def evaluate_qba(self, p: FloatArray) -> FloatArray:
        """Stacked ``[q; b; A.data]`` at ``p`` (the hot path; P is constant per robot)."""
        out: FloatArray = self._base + self._map @ p
        return out

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write to ``path`` (.npz) atomically: temp file in the same directory + os.replace."""
        target = Path(path)
        target.parent.mkdir(parents=True, exist_ok=True)
        meta = np.frombuffer(json.dumps(self.meta, sort_keys=True).encode(), dtype=np.uint8)
        fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=target.name, suffix=".tmp")
        try:
            payload: dict[str, Any] = {"meta_json": meta, **self.arrays}
            with os.fdopen(fd, "wb") as handle:
                np.savez(handle, **payload)
            os.replace(tmp, target)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> CompiledController:
        """Read a file written by :meth:`save` (no pickle, no cvxpy)."""
        with np.load(Path(path), allow_pickle=False) as archive:
            meta = json.loads(archive["meta_json"].tobytes().decode())
            arrays = {k: np.array(archive[k]) for k in archive.files if k != "meta_json"}
        return cls(meta, arrays)


def default_cache_dir() -> Path:
    """``$LMST_SWARM_CACHE`` if set, else ``~/.cache/lmst-swarm``."""
    env = os.environ.get("LMST_SWARM_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "lmst-swarm"


def _source_digest() -> str:
    """Short hash of this module's source: any edit to the model invalidates the cache,
    even one that forgets to bump MODEL_VERSION."""
    return hashlib.sha256(Path(__file__).read_bytes()).hexdigest()[:12]


def _cache_path(cache_dir: Path, l_max: int, s_max: int) -> Path:
    cvxpy_version = importlib.metadata.version("cvxpy")
    return cache_dir / (
        f"controller-{MODEL_VERSION}-{_source_digest()}-L{l_max}-S{s_max}-cvxpy{cvxpy_version}.npz"
    )


def load_or_compile(
    cache_dir: Path | None = None, l_max: int = 8, s_max: int = 12
) -> CompiledController:
    """The compiled controller for (MODEL_VERSION, l_max, s_max, cvxpy version).

    Loads the cache file if present and consistent; otherwise compiles (importing cvxpy)
    and writes the cache atomically, so concurrent processes may race safely (the last
    ``os.replace`` wins, every reader sees a complete file).
    """
    directory = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    path = _cache_path(directory, l_max, s_max)
    expected_layout = [[name, list(shape)] for name, shape, _ in _parameter_layout(l_max, s_max)]
    if path.exists():
        try:
            compiled = CompiledController.load(path)
        except (OSError, ValueError, KeyError, zipfile.BadZipFile) as exc:
            _LOG.warning("controller cache %s unreadable (%s); recompiling", path, exc)
        else:
            meta = compiled.meta
            if (
                meta.get("model_version") == MODEL_VERSION
                and (meta.get("l_max"), meta.get("s_max")) == (l_max, s_max)
                and meta.get("parameters") == expected_layout
            ):
                return compiled
            _LOG.warning("controller cache %s does not match this model; recompiling", path)
    compiled = compile_controller(l_max, s_max)
    try:
        compiled.save(path)
    except OSError as exc:
        _LOG.warning("could not write controller cache %s (%s); using it in memory", path, exc)
    return compiled


# --------------------------------------------------------------------------------------
# The controller
# --------------------------------------------------------------------------------------


class _Prepared(NamedTuple):
    """Per-step data kept between building the rows and reading the solution."""

    keep_n: NDArray[np.intp] | None  # kept neighbour indices, None when all were kept
    keep_s: NDArray[np.intp] | None
    range_rows: list[tuple[float, float, float]]  # unfolded (F_x, F_y, f) per neighbour
    safety_rows: list[tuple[float, float, float]]  # unfolded (e_x, e_y, h) per object
    cooperative: list[bool]  # per safety row: the object runs this controller
    vx: float  # v_i (m/s), checked against v_max
    vy: float
    dv: list[tuple[float, float]]  # v_j - v_i (m/s) per kept neighbour


class _Rows(NamedTuple):
    """:func:`agents.kernels.control_rows`'s arrays, before they become :class:`_Prepared`."""

    keep_n: NDArray[np.intp] | None
    ranged: FloatArray  # (n, 5): F_x, F_y, f, then v_j - v_i, per kept neighbour
    safety: FloatArray  # (k, 4): e_x, e_y, h, cooperative (1.0 / 0.0), per kept object
    keep_s: NDArray[np.intp]  # kept objects in the cap's order; empty when all were kept
    nominal: FloatArray  # (ok, u~_x, u~_y, t): the exact shortcut's test and point
    vx: float
    vy: float


def _row_constants(cfg: ControllerConfig, k_range: float, inv_adt: float) -> FloatArray:
    """The constants of :func:`agents.kernels.control_rows`, in the order it reads them
    (``k_range`` = a_max ΔT_c ΔT, ``inv_adt`` = 1 / (a_max ΔT_c))."""
    return np.array(
        [
            cfg.beacon_period,
            cfg.comm_range,
            1.0 / k_range,
            _H_CLIP,
            cfg.dt_c,
            cfg.a_max,
            cfg.radius + cfg.safety_margin,
            cfg.braking_fraction,
            inv_adt,
            cfg.radius,
            cfg.v_max,
            _SHORTCUT_TOL,
        ]
    )


def _solver_settings(clarabel: Any, max_iter: int, equilibrate: bool) -> Any:
    """clarabel's settings for a solver whose data is updated in place every step."""
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.presolve_enable = False  # data updates need the original problem
    settings.input_sparse_dropzeros = False  # keep the fixed sparsity pattern
    settings.chordal_decomposition_enable = False
    # Refinement costs ~40 % of a solve here and buys nothing at these sizes (measured,
    # docs/controller.md); equilibration scalings would be frozen at the first data.
    settings.iterative_refinement_enable = False
    settings.equilibrate_enable = equilibrate
    # 1e-10 gaps cost one iteration over the defaults and make u ~10x more accurate.
    settings.tol_gap_abs = _GAP_TOLERANCE
    settings.tol_gap_rel = _GAP_TOLERANCE
    settings.max_iter = max_iter
    return settings


class SafeController:
    """One robot's safe consensus controller (SPEC §7): build once, call :meth:`solve`.

    ``compiled`` defaults to :func:`load_or_compile` for the config's (l_max, s_max).
    ``reuse_solver=True`` keeps one clarabel solver and feeds it new data with
    ``update``; ``False`` constructs a fresh solver every step (the fallback, also used
    automatically if clarabel refuses data updates). ``equilibrate`` turns on clarabel's
    equilibration (off by default: ``update`` would freeze the first step's scalings).
    One instance per robot; not thread-safe.
    """

    def __init__(
        self,
        config: ControllerConfig,
        compiled: CompiledController | None = None,
        *,
        reuse_solver: bool = True,
        equilibrate: bool = False,
        shortcut: bool = True,
    ) -> None:
        import clarabel
        from scipy import sparse

        if compiled is None:
            compiled = load_or_compile(l_max=config.l_max, s_max=config.s_max)
        if (compiled.l_max, compiled.s_max) != (config.l_max, config.s_max):
            raise ValueError(
                f"compiled model has (l_max, s_max) = ({compiled.l_max}, {compiled.s_max}), "
                f"config asks ({config.l_max}, {config.s_max})"
            )
        cfg = config
        self.config = cfg
        self.compiled = compiled
        self._shortcut = shortcut
        self._clarabel = clarabel
        self._sparse = sparse
        self._L, self._S = cfg.l_max, cfg.s_max
        self._p = np.zeros(compiled.n_params)
        self._sl = compiled.param_slices
        # Writable views of the flat parameter vector, one per cvxpy parameter.
        self._view = {
            name: self._p[s].reshape(compiled.param_shapes[name])
            for name, s in compiled.param_slices.items()
        }
        # Metres of predicted displacement over one beacon period per unit of u~.
        self._k_range = cfg.a_max * cfg.dt_c * cfg.beacon_period
        self._inv_adt = 1.0 / (cfg.a_max * cfg.dt_c)
        self._row_constants = _row_constants(cfg, self._k_range, self._inv_adt)
        self._view["kappa"][...] = cfg.a_max * cfg.dt_c / cfg.v_max
        self._view["mu"][...] = cfg.weight_regulariser
        self._view["w_avoid"][...] = cfg.weight_avoid
        self._view["range_scale"][...] = 1.0 / cfg.weight_range
        self._view["safety_scale"][...] = 1.0 / cfg.weight_safety
        self._q_end = compiled.n_x
        self._b_end = compiled.n_x + compiled.n_rows
        self._x_u = compiled.var_slices["u"]
        self._x_b = compiled.var_slices["b"]
        self._x_w = compiled.var_slices["w"]
        self._cones = [
            {"zero": clarabel.ZeroConeT, "nonneg": clarabel.NonnegativeConeT}.get(
                kind, clarabel.SecondOrderConeT
            )(dim)
            for kind, dim in compiled.meta["cones"]
        ]
        self._settings = _solver_settings(clarabel, cfg.max_iter, equilibrate)
        # P only depends on mu, a per-robot constant: evaluate it once.
        p_data = compiled.arrays["p0"] + compiled.arrays["p_map"] @ self._p
        self._P = sparse.csc_array(
            (p_data, compiled.arrays["p_indices"], compiled.arrays["p_indptr"]),
            shape=(compiled.n_x, compiled.n_x),
        )
        self._reuse = reuse_solver
        self._solver: Any = None
        if reuse_solver:
            self._solver = self._new_solver(self._representative_data())
            if not self._solver.is_data_update_allowed():  # pragma: no cover - settings
                self._reuse = False
                self._solver = None

    @property
    def reuses_solver(self) -> bool:
        """True when one clarabel solver is updated in place (the fast path)."""
        return self._reuse

    # -- solver plumbing ---------------------------------------------------------------

    def _new_solver(self, qba: FloatArray) -> Any:
        a = self._sparse.csc_array(
            (
                qba[self._b_end :],
                self.compiled.arrays["a_indices"],
                self.compiled.arrays["a_indptr"],
            ),
            shape=(self.compiled.n_rows, self.compiled.n_x),
        )
        q = qba[: self._q_end]
        b = qba[self._q_end : self._b_end]
        return self._clarabel.DefaultSolver(self._P, q, a, b, self._cones, self._settings)

    def _representative_data(self) -> FloatArray:
        """Solver data with every slot active (initial equilibration, if enabled)."""
        cfg = self.config
        rng = np.random.default_rng(0)
        L, S = self._L, self._S
        angles = rng.uniform(0.0, 2.0 * np.pi, L + S)
        ring = np.column_stack([np.cos(angles), np.sin(angles)])
        inp = ControllerInput(
            v_i=np.array([0.5, 0.0]) * cfg.v_max,
            neighbour_rel_pos=0.6 * cfg.comm_range * ring[:L],
            neighbour_vel=rng.uniform(-0.5, 0.5, (L, 2)) * cfg.v_max,
            neighbour_radius=np.full(L, cfg.radius),
            sensed_rel_pos=(4.0 * cfg.radius + 1.0) * ring[L:],
            sensed_vel=rng.uniform(-0.5, 0.5, (S, 2)) * cfg.v_max,
            sensed_radius=np.full(S, cfg.radius),
            sensed_a_max=np.full(S, cfg.a_max),
        )
        self._fill_parameters(inp)
        return self.compiled.evaluate_qba(self._p)

    # -- parameters --------------------------------------------------------------------

    def _fill_parameters(self, inp: ControllerInput) -> _Prepared:
        """Write the flat parameter vector for ``inp`` (docs/controller.md, "Parameters")."""
        prep = self._rows(inp)
        self._write_parameters(prep)
        return prep

    def _rows(self, inp: ControllerInput) -> _Prepared:
        """The range and safety rows of ``inp``: all the exact shortcut needs.

        Built by one compiled kernel (:meth:`_compiled_rows`), or by the plain-float
        Python references when ``LMST_SWARM_KERNELS=0`` (:meth:`_range_rows`,
        :meth:`_escape_rows`, :meth:`_safety_first`; docs/performance.md, "Compiled
        kernels").
        """
        if _KERNELS:
            return self._prepared(self._compiled_rows(inp))
        vx, vy, keep_n, rel, vel, rad = self._kept_neighbours(inp)
        S = self._S
        range_rows, dv = self._range_rows(vx, vy, rel, vel, rad)

        # Sensed objects: every row is built; beyond s_max the ones that matter for safety
        # are kept (_safety_first, docs/safety.md "The sensing cap").
        s_rel, s_vel = inp.sensed_rel_pos, inp.sensed_vel
        s_rad = inp.sensed_radius
        coop = np.asarray(inp.sensed_cooperative, dtype=bool)
        safety_rows = self._escape_rows(vx, vy, s_rel, s_vel, s_rad, inp.sensed_a_max, coop)
        keep_s = None
        if len(safety_rows) > S:
            keep_s = self._safety_first(vx, vy, s_rel, s_vel, s_rad, safety_rows)[:S]
            safety_rows = [safety_rows[k] for k in keep_s.tolist()]
            coop = coop[keep_s]
        return _Prepared(keep_n, keep_s, range_rows, safety_rows, coop.tolist(), vx, vy, dv)

    def _kept_neighbours(
        self, inp: ControllerInput
    ) -> tuple[float, float, NDArray[np.intp] | None, FloatArray, FloatArray, FloatArray]:
        """v_i checked against v_max, and the logical neighbours kept: the nearest l_max."""
        v_i = _check_speed(inp.v_i, self.config.v_max)
        rel, vel, rad = inp.neighbour_rel_pos, inp.neighbour_vel, inp.neighbour_radius
        keep_n = None
        if rel.shape[0] > self._L:
            keep_n = np.argsort(np.einsum("ij,ij->i", rel, rel), kind="stable")[: self._L]
            rel, vel, rad = rel[keep_n], vel[keep_n], rad[keep_n]
        return float(v_i[0]), float(v_i[1]), keep_n, rel, vel, rad

    def _compiled_rows(self, inp: ControllerInput) -> _Rows:
        """The rows and the exact shortcut's test in one :func:`agents.kernels.control_rows`
        call (the references: :meth:`_range_rows_python`, :meth:`_escape_rows_python`,
        :meth:`_safety_keys_python` and :meth:`_nominal_if_optimal`)."""
        vx, vy, keep_n, rel, vel, rad = self._kept_neighbours(inp)
        coop = np.asarray(inp.sensed_cooperative, dtype=bool)
        args = (rel, vel, rad, inp.sensed_rel_pos, inp.sensed_vel, inp.sensed_radius)
        args += (inp.sensed_a_max, coop, vx, vy, self._row_constants, self._S)
        try:
            ranged, safety, keep_s, nominal = _control_kernel(*args)
        except TypeError:  # a layout the kernel was not compiled for (never from the agent)
            ranged, safety, keep_s, nominal = _control_kernel(*_contiguous(args))
        return _Rows(keep_n, ranged, safety, keep_s, nominal, vx, vy)

    @staticmethod
    def _prepared(rows: _Rows) -> _Prepared:
        """:class:`_Prepared` (lists of float tuples) from the kernel's arrays."""
        ranged, safety = rows.ranged.tolist(), rows.safety.tolist()
        return _Prepared(
            rows.keep_n,
            rows.keep_s if rows.keep_s.size else None,
            [(fx, fy, f) for fx, fy, f, _, _ in ranged],
            [(ex, ey, h) for ex, ey, h, _ in safety],
            [c != 0.0 for _, _, _, c in safety],
            rows.vx,
            rows.vy,
            [(dx, dy) for _, _, _, dx, dy in ranged],
        )

    def _range_rows(
        self, vx: float, vy: float, rel: FloatArray, vel: FloatArray, radius: FloatArray
    ) -> tuple[list[tuple[float, float, float]], list[tuple[float, float]]]:
        """Range rows ``(F_x, F_y, f)`` and ``v_j - v_i`` per logical neighbour.

        :func:`agents.kernels.range_rows` (compiled), or :meth:`_range_rows_python`
        when the kernels are off; the two return equal lists.
        """
        if not _KERNELS:
            return self._range_rows_python(vx, vy, rel, vel, radius)
        cfg = self.config
        args = (rel, vel, radius, vx, vy, cfg.beacon_period, cfg.comm_range)
        args += (1.0 / self._k_range, _H_CLIP)
        try:
            out = _range_kernel(*args)
        except TypeError:  # a layout the kernel was not compiled for (never from the agent)
            out = _range_kernel(*_contiguous(args))
        rows = out.tolist()
        return [(fx, fy, f) for fx, fy, f, _, _ in rows], [(dx, dy) for _, _, _, dx, dy in rows]

    def _range_rows_python(
        self, vx: float, vy: float, rel: FloatArray, vel: FloatArray, radius: FloatArray
    ) -> tuple[list[tuple[float, float, float]], list[tuple[float, float]]]:
        """The reference of :meth:`_range_rows`: plain-float loops, ``math.hypot``.

        With at most a dozen rows they are several times faster than numpy's per-call
        overhead (measured, docs/controller.md).
        """
        cfg = self.config
        horizon = cfg.beacon_period
        inv_k = 1.0 / self._k_range
        dv: list[tuple[float, float]] = []
        range_rows: list[tuple[float, float, float]] = []
        for (rx, ry), (wx, wy), s_j in zip(
            rel.tolist(), vel.tolist(), radius.tolist(), strict=True
        ):
            dx, dy = wx - vx, wy - vy  # v_j - v_i
            dv.append((dx, dy))
            # ||c_j - K u~|| <= l^R + s_j + rho_j with c_j the relative position one beacon
            # period ahead, linearised at u~ = 0: -n_j . u~ <= f_j + rho_j (f_j in units K).
            px, py = rx + dx * horizon, ry + dy * horizon
            dist = math.hypot(px, py)
            if dist > 0.0:
                range_rows.append((-px / dist, -py / dist, (cfg.comm_range + s_j - dist) * inv_k))
            else:
                range_rows.append((0.0, 0.0, _H_CLIP))
        return range_rows, dv

    def _safety_first(
        self,
        vx: float,
        vy: float,
        rel: FloatArray,
        vel: FloatArray,
        radius: FloatArray,
        rows: list[tuple[float, float, float]],
    ) -> NDArray[np.intp]:
        """Sensed objects in the order the cap keeps them (docs/safety.md, "The sensing cap").

        1. rows that can bind this step (``h < 1``; ``|e . u~| <= 1``, so a row with
           ``h >= 1`` never binds), smallest ``h`` (normalised escape margin) first;
        2. then the smallest time to contact ``(d - s_i - s_j) / c`` (c the closing speed
           along the line of centres; +inf when not closing, 0 in contact);
        3. then the smallest clearance ``d - s_j``; 4. then the input order.

        If at most s_max rows can bind, the kept program has the solution of the whole one.
        The keys come from :func:`agents.kernels.safety_keys` (compiled), or from
        :meth:`_safety_keys_python` when the kernels are off (equal arrays).
        """
        if _KERNELS:
            h = np.array([r[2] for r in rows], dtype=np.float64)
            args = (rel, vel, radius, h, vx, vy, self.config.radius)
            try:
                keys = _keys_kernel(*args)
            except TypeError:  # a layout the kernel was not compiled for
                keys = _keys_kernel(*_contiguous(args))
            margin, ttc, clearance = keys[:, 0], keys[:, 1], keys[:, 2]
        else:
            margin, ttc, clearance = self._safety_keys_python(vx, vy, rel, vel, radius, rows)
        index = np.arange(len(rows))
        return np.lexsort((index, clearance, ttc, margin))

    def _safety_keys_python(
        self,
        vx: float,
        vy: float,
        rel: FloatArray,
        vel: FloatArray,
        radius: FloatArray,
        rows: list[tuple[float, float, float]],
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """The reference of the cap's keys ``(margin, ttc, clearance)``: plain floats."""
        s_i = self.config.radius
        margin, ttc, clearance = [], [], []
        for (rx, ry), (ox, oy), s_j, (_, _, h) in zip(
            rel.tolist(), vel.tolist(), radius.tolist(), rows, strict=True
        ):
            d = math.hypot(rx, ry)
            closing = ((vx - ox) * rx + (vy - oy) * ry) / d if d > 0.0 else math.inf
            gap = d - s_i - s_j
            margin.append(min(h, 1.0))
            ttc.append(0.0 if gap <= 0.0 else gap / closing if closing > 0.0 else math.inf)
            clearance.append(d - s_j)
        return np.array(margin), np.array(ttc), np.array(clearance)

    def _write_parameters(self, prep: _Prepared) -> None:
        """The flat parameter vector of the program for rows ``prep`` (only when solving)."""
        cfg = self.config
        L, S = self._L, self._S
        p, sl = self._p, self._sl
        vx, vy = prep.vx, prep.vy
        inv_a = 1.0 / cfg.a_max
        d_row0 = [0.0] * L
        d_row1 = [0.0] * L
        sum_x = sum_y = 0.0
        for j, (dx, dy) in enumerate(prep.dv):
            d_row0[j] = dx * inv_a
            d_row1[j] = dy * inv_a
            sum_x += dx
            sum_y += dy
        m = len(prep.range_rows)

        # Nominal command: eq. 17 with uniform weights, saturated (t), with b_nom = t / m.
        # The tracking target is the raw average pushed out past the unit disk along its
        # own direction (docs/controller.md, "Degeneracy"): same minimiser as the
        # saturated command, but the acceleration bound gets a positive multiplier.
        # The b target is b_nom, pushed past sum(b) <= 1 when eq. 17 is unsaturated (t = 1)
        # and below b >= 0 for empty slots: same minimiser, positive multipliers.
        mu2 = 2.0 * cfg.weight_regulariser
        lin_ux = lin_uy = 0.0
        lin_b = [mu2] * L
        if m:
            mx, my = sum_x / m, sum_y / m
            t = _consensus_scale(vx, vy, mx, my, cfg.a_max, cfg.v_max, cfg.dt_c)
            gain = _target_gain(math.hypot(mx, my) * inv_a)
            lin_ux, lin_uy = -2.0 * gain * mx * inv_a, -2.0 * gain * my * inv_a
            push = 2.0 if t >= 1.0 else 1.0
            lin_b[:m] = [-mu2 * push * t / m] * m

        # Rows with rhs <= -1 bind for every |u~| <= 1: their slack (row . u~ - rhs) is
        # positive on the whole feasible set, so weight * slack is a linear cost plus a
        # constant with the same minimiser. Folding them keeps the data O(1).
        f_rows = [0.0] * (2 * L)
        f_rhs = [1.0] * L
        for j, (fx, fy, rhs) in enumerate(prep.range_rows):
            if rhs <= -1.0:
                lin_ux += cfg.weight_range * fx
                lin_uy += cfg.weight_range * fy
            else:
                f_rows[2 * j], f_rows[2 * j + 1], f_rhs[j] = fx, fy, min(rhs, _H_CLIP)
        # A non-cooperative object's slack is priced noncooperative_priority times higher
        # (docs/safety.md, "When rows conflict"): its column scale is that much smaller.
        high = cfg.weight_safety * cfg.noncooperative_priority
        g_rows = [0.0] * (2 * S)
        g_rhs = [1.0] * S
        g_scale = [1.0 / cfg.weight_safety] * S
        rows = zip(prep.safety_rows, prep.cooperative, strict=True)
        for k, ((ex, ey, rhs), cooperative) in enumerate(rows):
            weight = cfg.weight_safety if cooperative else high
            if rhs <= -1.0:
                lin_ux += weight * ex
                lin_uy += weight * ey
            else:
                g_rows[2 * k], g_rows[2 * k + 1], g_rhs[k] = ex, ey, min(rhs, _H_CLIP)
                g_scale[k] = 1.0 / weight

        p[sl["D"]] = d_row0 + d_row1
        p[sl["vel"]] = (vx / cfg.v_max, vy / cfg.v_max)
        p[sl["F"]] = f_rows
        p[sl["f"]] = f_rhs
        p[sl["G"]] = g_rows
        p[sl["h"]] = g_rhs
        p[sl["safety_scale"]] = g_scale
        p[sl["lin_u"]] = (lin_ux, lin_uy)
        p[sl["lin_b"]] = lin_b

    def _escape_rows(
        self,
        vx: float,
        vy: float,
        rel: FloatArray,
        vel: FloatArray,
        radius: FloatArray,
        a_obj: FloatArray,
        coop: NDArray[np.bool_],
    ) -> list[tuple[float, float, float]]:
        """Safety rows ``(e_x, e_y, h)``, ``e . u~ <= h`` per object (docs/safety.md).

        :func:`agents.kernels.escape_rows` (compiled), or :meth:`_escape_rows_python`
        when the kernels are off; the two return equal lists.
        """
        if not _KERNELS:
            return self._escape_rows_python(
                vx, vy, rel.tolist(), vel.tolist(), radius.tolist(), a_obj.tolist(), coop.tolist()
            )
        cfg = self.config
        args = (rel, vel, radius, a_obj, coop, vx, vy, cfg.dt_c, cfg.a_max)
        args += (cfg.radius + cfg.safety_margin, cfg.braking_fraction, self._inv_adt)
        try:
            out = _escape_kernel(*args)
        except TypeError:  # a layout the kernel was not compiled for (never from the agent)
            out = _escape_kernel(*_contiguous(args))
        return [(ex, ey, h) for ex, ey, h in out.tolist()]

    def _escape_rows_python(
        self,
        vx: float,
        vy: float,
        rel: list[list[float]],
        vel: list[list[float]],
        radius: list[float],
        a_obj: list[float],
        coop: list[bool],
    ) -> list[tuple[float, float, float]]:
        """The reference of :meth:`_escape_rows`: plain floats, :func:`escape_halfspace`."""
        cfg = self.config
        dt = cfg.dt_c
        a_i = cfg.a_max
        base = cfg.radius + cfg.safety_margin
        rows = []
        for (rx, ry), (ox, oy), s_j, a_j, is_coop in zip(
            rel, vel, radius, a_obj, coop, strict=True
        ):
            if is_coop:
                # Both robots run this: symmetric curve on the weaker deceleration, no
                # margin, and i takes the share a_i / (a_i + a_j) of any approach.
                a_brake, margin, share = min(a_i, a_j), 0.0, a_i / (a_i + a_j)
            else:
                # i alone is responsible, against the object's worst change a_j dt.
                a_brake, margin, share = max(a_i - a_j, 0.0), a_j * dt, 1.0
            wx, wy = vx - ox, vy - oy
            ex, ey, slack, _ = escape_halfspace(
                rx - wx * dt,  # eq. 16: r_j - r_i advances by (v_j - v_i) dt
                ry - wy * dt,
                wx,
                wy,
                base + s_j,
                cfg.braking_fraction * a_brake,
                dt,
                margin,
            )
            rhs = slack * self._inv_adt
            rows.append((ex, ey, share * rhs if rhs >= 0.0 else rhs))
        return rows

    def parameter_values(self, inp: ControllerInput) -> dict[str, FloatArray]:
        """The cvxpy parameter values of :func:`build_problem` for ``inp`` (for tests)."""
        self._fill_parameters(inp)
        return {name: view.copy() for name, view in self._view.items()}

    # -- the step ----------------------------------------------------------------------

    def solve(self, inp: ControllerInput) -> ControlResult:
        """One control step: the command u (m/s^2) and diagnostics for ``inp``."""
        start = time.perf_counter()
        cfg = self.config
        if _KERNELS:
            rows = self._compiled_rows(inp)
            if self._shortcut and rows.nominal[0]:
                _, ux, uy, t = rows.nominal.tolist()
                truncated = rows.keep_n is not None or rows.keep_s.size > 0
                point = (rows.vx, rows.vy, t, ux, uy)
                return self._nominal(inp, rows.keep_n, truncated, point, start)
            prep = self._prepared(rows)
        else:
            prep = self._rows(inp)
            nominal = self._nominal_if_optimal(inp, prep, start)
            if nominal is not None:
                return nominal
        self._write_parameters(prep)
        qba = self.compiled.evaluate_qba(self._p)
        if self._reuse:
            solver = self._solver
            # Lists convert to clarabel's Vec<f64> twice as fast as numpy arrays.
            solver.update(
                q=qba[: self._q_end].tolist(),
                b=qba[self._q_end : self._b_end].tolist(),
                A=qba[self._b_end :].tolist(),
            )
        else:
            solver = self._new_solver(qba)
        solution = solver.solve()
        status = str(solution.status)
        n_given, s_given = inp.neighbour_rel_pos.shape[0], inp.sensed_rel_pos.shape[0]
        if status not in ("Solved", "AlmostSolved"):
            return self._failsafe(inp, status, n_given, s_given, prep, start)

        x = solution.x
        ux, uy = x[self._x_u]
        u = self._enforce_limits(prep.vx, prep.vy, ux * cfg.a_max, uy * cfg.a_max)
        m = len(prep.range_rows)
        b = [min(max(v, 0.0), 1.0) for v in x[self._x_b][:m]]
        b_sum = sum(b)
        weights = [v / b_sum for v in b] if b_sum > 1e-9 else [1.0 / max(m, 1)] * m
        rho = [max(fx * ux + fy * uy - f, 0.0) * self._k_range for fx, fy, f in prep.range_rows]
        sigma = [max(ex * ux + ey * uy - h, 0.0) for ex, ey, h in prep.safety_rows]
        # w takes up the correction _enforce_limits made, so that the result keeps the
        # paper's structure u = Σ b_j (v_j − v_i) + w to the solver's tolerance.
        wx, wy = x[self._x_w]
        dx, dy = float(u[0]) - ux * cfg.a_max, float(u[1]) - uy * cfg.a_max
        return ControlResult(
            u=u,
            weights=_scatter(weights, prep.keep_n, n_given),
            gain=min(b_sum, 1.0),
            w=np.array((wx * cfg.a_max + dx, wy * cfg.a_max + dy)),
            safety_slack=_scatter([s * cfg.a_max for s in sigma], prep.keep_s, s_given),
            range_slack=_scatter(rho, prep.keep_n, n_given),
            slack_active=max(sigma, default=0.0) > _SLACK_ACTIVE,
            status="solved" if status == "Solved" else "almost_solved",
            solve_ms=(time.perf_counter() - start) * 1e3,
            truncated=prep.keep_n is not None or prep.keep_s is not None,
            iterations=int(solution.iterations),
        )

    def _nominal_if_optimal(
        self, inp: ControllerInput, prep: _Prepared, start: float
    ) -> ControlResult | None:
        """The program's solution without solving it, when that solution is eq. 17.

        Without the safety, range and speed constraints the minimiser is the saturated
        eq. 17 command with uniform weights b_j = t/m and w = 0 (the targets are built
        so: docs/controller.md). A minimiser over a set that lies inside a smaller set
        minimises over the smaller set too, so when that point satisfies every safety
        row, every range row and the speed bound, it *is* the solution — exactly, not
        approximately. Most steps of a calm swarm end here and skip clarabel.
        """
        if not self._shortcut:
            return None
        cfg = self.config
        vx, vy = prep.vx, prep.vy  # v_i as _rows checked it
        rel = inp.neighbour_rel_pos if prep.keep_n is None else inp.neighbour_rel_pos[prep.keep_n]
        vel = inp.neighbour_vel if prep.keep_n is None else inp.neighbour_vel[prep.keep_n]
        m = rel.shape[0]
        if m:
            # The mean as numpy computes it (the same sum, then one division), without
            # np.mean's per-call overhead.
            mx = float(vel[:, 0].sum()) / m - vx
            my = float(vel[:, 1].sum()) / m - vy
            norm = math.hypot(mx, my)
            t = min(1.0, cfg.a_max / norm) if norm > 0.0 else 0.0
        else:
            mx = my = t = 0.0
        ux, uy = t * mx / cfg.a_max, t * my / cfg.a_max  # normalised u~
        nx, ny = vx + t * mx * cfg.dt_c, vy + t * my * cfg.dt_c
        if math.hypot(nx, ny) > cfg.v_max * (1.0 - _SHORTCUT_TOL):
            return None  # the speed bound would bind: the program decides
        for fx, fy, f in prep.range_rows:
            if fx * ux + fy * uy > f - _SHORTCUT_TOL:
                return None
        for ex, ey, h in prep.safety_rows:
            if ex * ux + ey * uy > h - _SHORTCUT_TOL:
                return None
        truncated = prep.keep_n is not None or prep.keep_s is not None
        return self._nominal(inp, prep.keep_n, truncated, (vx, vy, t, ux, uy), start)

    def _nominal(
        self,
        inp: ControllerInput,
        keep_n: NDArray[np.intp] | None,
        truncated: bool,
        point: tuple[float, float, float, float, float],
        start: float,
    ) -> ControlResult:
        """The result at the nominal point (the shortcut held): ``point`` is v_i as
        checked, the eq. 17 scale t and u~ = t (mean of v_j - v_i) / a_max."""
        cfg = self.config
        vx, vy, t, ux, uy = point
        n_given, s_given = inp.neighbour_rel_pos.shape[0], inp.sensed_rel_pos.shape[0]
        m = n_given if keep_n is None else len(keep_n)
        return ControlResult(
            u=self._enforce_limits(vx, vy, ux * cfg.a_max, uy * cfg.a_max),
            weights=_scatter([1.0 / m] * m if m else [], keep_n, n_given),
            gain=t,
            w=np.zeros(2),
            safety_slack=np.zeros(s_given),
            range_slack=np.zeros(n_given),
            slack_active=False,
            status="nominal",
            solve_ms=(time.perf_counter() - start) * 1e3,
            truncated=truncated,
            iterations=0,
        )

    def _enforce_limits(self, vx: float, vy: float, ux: float, uy: float) -> FloatArray:
        """Project tiny solver tolerance violations of ||u|| <= a_max, ||v + u dt|| <= v_max
        (``(vx, vy)``: v_i as :func:`_check_speed` returned it)."""
        cfg = self.config
        norm = math.hypot(ux, uy)
        if norm > cfg.a_max:
            ux, uy = ux * (cfg.a_max / norm), uy * (cfg.a_max / norm)
        nx, ny = vx + ux * cfg.dt_c, vy + uy * cfg.dt_c
        speed = math.hypot(nx, ny)
        if speed > cfg.v_max:
            # Projection onto the speed disk is non-expansive and v lies in it, so the
            # corrected u is no longer than before.
            ux = (nx * (cfg.v_max / speed) - vx) / cfg.dt_c
            uy = (ny * (cfg.v_max / speed) - vy) / cfg.dt_c
        return np.array((ux, uy))

    def _failsafe(
        self,
        inp: ControllerInput,
        status: str,
        n_given: int,
        s_given: int,
        prep: _Prepared,
        start: float,
    ) -> ControlResult:
        """Braking command when clarabel did not solve: ``-a_max v/||v||``, not past 0."""
        cfg = self.config
        v = _check_speed(inp.v_i, cfg.v_max)
        speed = math.hypot(v[0], v[1])
        u = -v / cfg.dt_c if speed <= cfg.a_max * cfg.dt_c else -v * (cfg.a_max / speed)
        return ControlResult(
            u=u,
            weights=np.full(n_given, 1.0 / n_given) if n_given else np.zeros(0),
            gain=0.0,
            w=np.zeros(2),
            safety_slack=np.zeros(s_given),
            range_slack=np.zeros(n_given),
            slack_active=False,
            status=f"failsafe:{status}",
            solve_ms=(time.perf_counter() - start) * 1e3,
            truncated=prep.keep_n is not None or prep.keep_s is not None,
        )


def _scatter(values: list[float], keep: NDArray[np.intp] | None, size: int) -> FloatArray:
    """``values`` for the kept entries placed in an array of ``size`` (0 elsewhere)."""
    if keep is None:
        return np.array(values, dtype=np.float64).reshape(size)
    out = np.zeros(size)
    out[keep] = values
    return out
