"""One robot's decision logic, independent of transport and clock.

A :class:`RobotAgent` is fed what the robot receives — hello beacons from the radio
(:class:`protocol.messages.RxBatch`) and its own odometry plus sensed objects
(:class:`protocol.messages.State`) — and produces what it sends: a hello beacon when
one is due and an acceleration command every ΔT_c. The asyncio runtime
(`agents/runtime.py`) and the in-process backend (`deploy/inproc.py`) wire the same
object to zenoh or to direct calls, under the simulated or the wall clock.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np

from agents import topology as _topology_module
from agents.neighbours import NeighbourTable, Snapshot
from agents.netchange import _HYPOT_BAND, count_leavers, expected_entering
from agents.topology import farthest, local_tree_rows, local_variant
from protocol.messages import Beacon, Command, RxBatch, State

if TYPE_CHECKING:
    from agents.controller import ControlResult, SafeController

CONTROLLERS = ("safe", "consensus", "flooding")

_Message = TypeVar("_Message", Beacon, Command)


def _checked(cls: type[_Message], **fields: object) -> _Message:
    """``cls(**fields)``, validated as fully, through the codec's fast path.

    ``from_wire`` tests in one expression exactly what ``__post_init__`` checks (exact
    builtin types, finiteness, every range, sorted unique ids without the own id) and
    otherwise calls the constructor, which raises its usual error: a NaN or
    out-of-range value still never leaves the agent. ~1.5 µs cheaper a message.
    """
    return cls.from_wire(fields)


def _with_own(nb: Snapshot, own_pos: np.ndarray, centre: int) -> np.ndarray:
    """G_i's positions: ``nb.pos`` with ``own_pos`` inserted at row ``centre``."""
    xy = np.empty((len(nb.ids) + 1, 2))  # cheaper than np.concatenate
    xy[:centre] = nb.pos[:centre]
    xy[centre] = own_pos
    xy[centre + 1 :] = nb.pos[centre:]
    return xy


@dataclass(frozen=True)
class AgentParams:
    """A robot's own limits and the swarm-wide timing it was configured with."""

    id: int
    radius: float  # s_i, m
    v_max: float  # m/s
    a_max: float  # m/s²
    comm_range: float  # l^R, m
    sense_range: float  # l^s, m
    beacon_period: float  # ΔT, s
    control_period: float  # ΔT_c, s
    ttl: float  # neighbour-table TTL, s
    controller: str = "safe"
    lmst_variant: str = "directed"
    n_robots: int = 1  # N, for the entry estimate of eq. 15
    area: float = 400.0  # S_0, m², for the entry estimate of eq. 15
    seed: int = 0

    def __post_init__(self) -> None:
        if self.controller not in CONTROLLERS:
            raise ValueError(f"controller: must be one of {CONTROLLERS}, got {self.controller!r}")
        for name in (
            "radius",
            "v_max",
            "a_max",
            "comm_range",
            "sense_range",
            "beacon_period",
            "control_period",
            "ttl",
            "area",
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name}: must be finite and > 0, got {v}")

    @property
    def beacon_every(self) -> int:
        """ΔT in control ticks."""
        return max(1, round(self.beacon_period / self.control_period))


class RobotAgent:
    """The robot: neighbour table, LMST logical neighbours, controller."""

    def __init__(self, params: AgentParams, controller: SafeController | None = None) -> None:
        if params.controller == "safe" and controller is None:
            raise ValueError("controller: the 'safe' controller needs a SafeController")
        self.params = params
        self._controller = controller
        self._neighbourhood_kernel: Any = None  # agents.kernels.neighbourhood, bound on use
        if controller is not None:
            from agents.controller import ControllerInput  # with its controller only

            self._trusted_input = ControllerInput.trusted
        rng = np.random.default_rng([params.seed, params.id, 0xBEAC])
        #: beacon phase in ticks (sim clock) and in seconds (wall clock)
        self.beacon_phase_ticks = int(rng.integers(params.beacon_every))
        self.beacon_phase_s = float(rng.uniform(0.0, params.beacon_period))
        self._entering: dict[int, float] = {}
        self.reset()

    def reset(self) -> None:
        """Forget everything (an agent restart): empty table, sequence from 0."""
        self.table = NeighbourTable(self.params.id, self.params.ttl, n_robots=self.params.n_robots)
        self.seq = 0
        #: LN_i, the tree neighbours of this robot's own LMST: what its beacons announce
        self.tree: frozenset[int] = frozenset()
        #: the logical neighbours it controls with: LN_i, or its plus / minus variant
        self.logical: frozenset[int] = frozenset()
        self.state: State | None = None
        self.beacons_rejected = 0

    def warm_up(self) -> None:
        """Pay the one-off costs of the first control step now, not on the first tick.

        The first step builds the solver, evaluates the entry integral of eq. 15 and
        imports what those need; under the wall clock that would delay the robot's
        first command by a large fraction of a second. Leaves the agent as new.
        """
        from agents import kernels

        if kernels.ENABLED:
            kernels.warm_up()
        p = self.params
        self.on_state(State(id=p.id, k=0, t=0.0, pos=(0.0, 0.0), vel=(0.0, 0.0)))
        self.control(0, 0.0)
        self.reset()

    # --- inputs -------------------------------------------------------------------
    def on_rx(self, batch: RxBatch, now: float) -> None:
        """Ingest the beacons the radio delivered (already validated by the codec)."""
        self.beacons_rejected += self.table.ingest(batch.beacons, now)

    def on_state(self, state: State) -> None:
        self.state = state

    def step_sim(
        self, k: int, now: float, state: State, rx: RxBatch | None
    ) -> tuple[Beacon | None, Command]:
        """One lockstep tick (sim clock): ingest, beacon if due, control.

        The in-process backend and the zenoh runtime both call exactly this, in this
        order, which is what makes their runs identical.
        """
        if rx is not None:
            self.on_rx(rx, now)
        self.on_state(state)
        beacon = self.make_beacon(now) if self.beacon_due(k) else None
        cmd = self.control(k, now, beacon.seq if beacon is not None else -1)
        return beacon, cmd

    # --- outputs ------------------------------------------------------------------
    def beacon_due(self, k: int) -> bool:
        """Sim clock: a beacon every ΔT, at this robot's random phase."""
        return (k - self.beacon_phase_ticks) % self.params.beacon_every == 0

    def make_beacon(self, now: float) -> Beacon:
        """A hello beacon with the current odometry and logical neighbours."""
        st = self._require_state()
        p = self.params
        beacon = _checked(
            Beacon,
            id=p.id,
            seq=self.seq,
            t=now,
            pos=st.pos,
            vel=st.vel,
            range=p.comm_range,
            radius=p.radius,
            v_max=p.v_max,
            a_max=p.a_max,
            # LN_i itself, whatever the variant: receivers build plus / minus from it
            # (announcing the minus set would empty it: nobody would ever be listed).
            lmst=tuple(sorted(self.tree)),
        )
        self.seq += 1
        return beacon

    def control(self, k: int, now: float, beacon_seq: int = -1) -> Command:
        """One control step at time `now` (s): LMST, then the controller."""
        st = self._require_state()
        p = self.params
        self.table.expire(now)
        nb = self.table.snapshot(now)
        own_pos = np.array(st.pos)  # the codec's (float, float): float64
        own_vel = np.array(st.vel)
        ln_sorted, ln_rows, tx_radius, leavers = self._topology(nb, own_pos)
        net = self.net_change(nb, leavers)

        solve_ms = 0.0
        slack_active = False
        gain = 0.0
        status = p.controller
        if p.controller == "safe":
            assert self._controller is not None
            res = self._solve_safe(own_pos, own_vel, ln_rows, nb, st)
            ux, uy = np.asarray(res.u, dtype=float).tolist()
            solve_ms = float(res.solve_ms)
            slack_active = bool(res.slack_active)
            gain = float(res.gain)
            status = str(res.status)
        else:
            from agents.controller import consensus_command

            vels = nb.vel[ln_rows] if p.controller == "consensus" else nb.vel
            ux, uy = consensus_command(own_vel, vels, p.a_max, p.v_max, p.control_period)
            gain = 1.0 if len(vels) else 0.0
        return _checked(
            Command,
            id=p.id,
            k=k,
            u=(float(ux), float(uy)),
            beacon_seq=beacon_seq,
            lmst=tuple(ln_sorted),
            tx_radius=float(tx_radius),
            solve_ms=solve_ms,
            slack_active=slack_active,
            status=status[:64],
            gain=min(max(gain, 0.0), 1.0),
            net_change=float(net),
        )

    def _topology(
        self, nb: Snapshot, own_pos: np.ndarray
    ) -> tuple[list[int], list[int], float, int]:
        """LMST step: the sorted logical neighbours, their rows in ``nb``, the tx radius
        (m), and eq. 15's predicted leavers (computed on the same snapshot).

        Sets :attr:`tree` (LN_i) and :attr:`logical` (the set controlled with).
        """
        p = self.params
        # G_i on N_i ∪ {i}, rows in increasing id order (the LMST's tie-break order).
        centre = bisect.bisect_left(nb.ids, p.id)
        ids = [*nb.ids[:centre], p.id, *nb.ids[centre:]]
        tree_rows, lmst_radius, leavers = self._neighbourhood(nb, own_pos, centre)
        own_ln = {ids[r] for r in tree_rows}
        self.tree = frozenset(own_ln)
        if p.lmst_variant != "directed":
            neighbour_ln = {j: set(self.table.lmst_of(j)) for j in nb.ids}
            own_ln = local_variant(p.id, own_ln, neighbour_ln, p.lmst_variant)
            self.logical = frozenset(own_ln)
        else:
            self.logical = self.tree
        ln_sorted = sorted(own_ln)
        # Rows of the neighbour arrays (nb.*) of the logical neighbours.
        ln_rows = [bisect.bisect_left(nb.ids, j) for j in ln_sorted]
        # Transmission radius after topology control: the farthest neighbour this robot
        # must reach — its logical neighbours, or every physical one when flooding.
        if p.controller == "flooding":
            others = [r for r in range(len(ids)) if r != centre]
            tx_radius = farthest(_with_own(nb, own_pos, centre), centre, others)
        elif p.lmst_variant == "directed":
            tx_radius = lmst_radius
        else:
            rows = [r + (r >= centre) for r in ln_rows]
            tx_radius = farthest(_with_own(nb, own_pos, centre), centre, rows)
        return ln_sorted, ln_rows, tx_radius, leavers

    def _neighbourhood(
        self, nb: Snapshot, own_pos: np.ndarray, centre: int
    ) -> tuple[list[int], float, int]:
        """The LMST of G_i (rows of G_i, radius m) and the predicted leavers of eq. 15:
        :func:`agents.kernels.neighbourhood` in one call, or with the kernels off
        (``LMST_SWARM_KERNELS=0``) :func:`local_tree_rows` and :func:`count_leavers`."""
        p = self.params
        if _topology_module._KERNELS:
            if self._neighbourhood_kernel is None:
                from agents.kernels import neighbourhood

                self._neighbourhood_kernel = neighbourhood
            x, y = own_pos.tolist()
            rows, radius, leavers = self._neighbourhood_kernel(
                nb.pos,
                nb.vel,
                np.array(nb.comm_range, dtype=np.float64),
                x,
                y,
                p.comm_range,
                centre,
                _topology_module._INV_RESOLUTION,
                p.beacon_period,
                _HYPOT_BAND,
            )
            return rows.tolist(), radius, leavers
        xy = _with_own(nb, own_pos, centre)
        ranges = np.array([*nb.comm_range[:centre], p.comm_range, *nb.comm_range[centre:]])
        tree_rows, radius = local_tree_rows(xy, ranges, centre)
        leavers = count_leavers(own_pos, nb.pos, nb.vel, p.comm_range, p.beacon_period)
        return tree_rows, radius, leavers

    def net_change(self, nb: Snapshot, leavers: int) -> float:
        """Δn_i of eq. 15 over one beacon period: n̂^e (cached per n_i: it depends on
        nothing else) minus ``leavers``, n̂^l as :meth:`_neighbourhood` counted them.

        S_0 is the scenario's area, but at least the disk of radius l^R + r that the
        entry model integrates over, so that p_e stays a probability in small scenarios.
        """
        p = self.params
        n_i = min(len(nb.ids), p.n_robots - 1)
        entering = self._entering.get(n_i)
        if entering is None:
            r = 2.0 * p.v_max * p.beacon_period
            area = max(p.area, math.pi * (p.comm_range + r) ** 2)
            entering = expected_entering(
                p.n_robots, n_i, p.comm_range, 2.0 * p.v_max, p.beacon_period, area
            )
            self._entering[n_i] = entering
        return entering - leavers if nb.ids else entering

    def _solve_safe(
        self,
        own_pos: np.ndarray,
        own_vel: np.ndarray,
        ln_rows: list[int],
        nb: Snapshot,
        st: State,
    ) -> ControlResult:
        assert self._controller is not None
        sensed = st.sensed
        rows = np.array(ln_rows, dtype=np.intp)  # converted once for both gathers
        # a_max of a sensed robot: what its beacons announced, else this robot's own
        # (a homogeneous swarm's best guess); obstacles are not cooperative.
        a_max = dict(zip(nb.ids, nb.a_max, strict=True))
        own_a = self.params.a_max
        inp = self._trusted_input(
            v_i=own_vel,
            neighbour_rel_pos=nb.pos[rows] - own_pos,
            neighbour_vel=nb.vel[rows],
            neighbour_radius=np.array([nb.radius[r] for r in ln_rows], dtype=float),
            sensed_rel_pos=sensed.pos - own_pos,
            sensed_vel=sensed.vel,
            sensed_radius=sensed.radius,
            sensed_a_max=np.array(
                [
                    a_max.get(j, own_a) if robot else 0.0
                    for j, robot in zip(sensed.ids, sensed.robot.tolist(), strict=True)
                ],
                dtype=float,
            ),
            sensed_cooperative=sensed.robot,
        )
        return self._controller.solve(inp)

    def _require_state(self) -> State:
        if self.state is None:
            raise RuntimeError(f"agent {self.params.id}: no odometry received yet")
        return self.state
