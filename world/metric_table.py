"""Every key of metrics.json, declared once: name, unit, label, format, description.

The summary table (deploy/rundir.py), the study CSV (deploy/study.py), the figures'
labels (deploy/figures.py), world.metrics' key lists (SPEC_KEYS, COMPUTED_KEYS,
EXTRA_KEYS), the tests' key lists and docs/metrics.md (:func:`markdown_table`, which a
test checks against the file) all read :data:`METRICS`; none lists a metric itself.

Units are SI in the navigation frame (m, m/s, m/s², s), ms for controller timings;
``unit == ""`` means a count, a fraction or another dimensionless number.
This module is pure data: it imports nothing beyond the standard library.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

__all__ = [
    "ALWAYS_KEYS",
    "COMPUTED_KEYS",
    "DERIVED_KEYS",
    "EXTRA_KEYS",
    "LAUNCHER_KEYS",
    "METRICS",
    "NOT_RECORDED",
    "SPEC_KEYS",
    "STUDY_COLUMNS",
    "STUDY_PLOTS",
    "SUMMARY_ROWS",
    "TICK_KEYS",
    "WALL_CLOCK_KEYS",
    "Metric",
    "Origin",
    "Presence",
    "markdown_table",
    "metric",
    "misfit",
]


#: The summary's text for a value the run's outputs do not hold (a run rebuilt from what
#: was recorded: the world died, or the run stopped before its first tick).
NOT_RECORDED = "not recorded"


class Origin(enum.Enum):
    """Who puts the key into metrics.json."""

    ACCUMULATOR = "accumulator"  # world.metrics.MetricsAccumulator, from each tick's state
    COUNTERS = "counters"  # world.tick.RunStats, summed over the tick records
    RECORD = "record"  # world.tick.RunRecord.summary: the run's size and length
    DERIVED = "derived"  # MetricsAccumulator.result: a ratio of counters to its counts
    CORE = "core"  # WorldCore.summary's arguments, which every caller (swarm report too) gives
    WORLD = "world"  # the world at the end of the run: drops, faults, timings
    LAUNCHER = "launcher"  # swarm run, after the world finished
    REPORT = "report"  # deploy/report.py, for a run rebuilt from an incomplete recording


class Presence(enum.Enum):
    """In which metrics.json the key is."""

    ALWAYS = "always"  # every complete `swarm run`, both backends
    DISTRIBUTED = "distributed"  # only the zenoh backend's world process writes it
    INCOMPLETE = "incomplete"  # only a run that did not complete


@dataclass(frozen=True, kw_only=True)
class Metric:
    """One metrics.json key.

    ``fmt`` formats the value for the summary (None: structured data, never a summary
    row); ``kind`` is its JSON type (None allowed iff ``nullable``); ``none_text`` is
    the summary's text for null. Flags: ``spec`` required by SPEC §8; ``summary`` a
    row of the summary table (``indent``: a sub-row of the row above); ``study`` a
    column of the study CSV; ``plot`` a study figure; ``wall_clock`` timed on the wall
    clock, so not fixed by the seed (everything else is).
    """

    name: str
    kind: type
    label: str
    description: str
    unit: str = ""
    fmt: str | None = None
    nullable: bool = False
    origin: Origin
    presence: Presence = Presence.ALWAYS
    spec: bool = False
    summary: bool = False
    indent: bool = False
    study: bool = False
    plot: bool = False
    wall_clock: bool = False
    none_text: str = "—"

    def __post_init__(self) -> None:
        if self.summary and self.fmt is None:
            raise ValueError(f"{self.name}: a summary row needs fmt")
        if self.plot and not self.study:
            raise ValueError(f"{self.name}: a study plot needs a study column")

    @property
    def title(self) -> str:
        """The label with its unit, for the summary and the axes: ``"max speed (m/s)"``."""
        return f"{self.label} ({self.unit})" if self.unit else self.label

    @property
    def from_ticks(self) -> bool:
        """Computed from the tick records alone: `swarm report` rebuilds it exactly."""
        return self.origin in (Origin.ACCUMULATOR, Origin.COUNTERS, Origin.RECORD, Origin.DERIVED)

    def format(self, value: Any) -> str:
        """The summary's text for ``value`` (``none_text`` for null)."""
        if value is None:
            return self.none_text
        if self.fmt is None:
            return str(value)
        try:
            return self.fmt.format(value)
        except (ValueError, TypeError):
            return str(value)

    def text(self, metrics: Mapping[str, Any]) -> str:
        """The summary's text for this key of a run's ``metrics`` (a metrics.json dict).

        A key the run has is :meth:`format`-ted (its null is ``none_text``: what null
        means for this metric). A key it lacks is :data:`NOT_RECORDED` when the run
        should have it: every key in a run that did not complete (rebuilt from what was
        recorded: the key was lost with the world, or never computed, as in a run that
        recorded no tick), a key of every complete run in one (lost since, say with a
        damaged metrics.json); else it reads as its null (a key of the distributed
        backend in an in-process run: the beacon latency is "not measured" there as
        under the distributed sim clock)."""
        if self.name in metrics:
            return self.format(metrics[self.name])
        lost = metrics.get("complete") is False or self.presence is Presence.ALWAYS
        return NOT_RECORDED if lost else self.none_text


_A, _C, _R = Origin.ACCUMULATOR, Origin.COUNTERS, Origin.RECORD
_W, _L = Origin.WORLD, Origin.LAUNCHER
_ZENOH = Presence.DISTRIBUTED
_NOTIONAL = (
    "Notional: Σ r_tx,i² / Σ (l^R_i)² over live robots, averaged over ticks, as if every "
    "beacon were sent at the radius its LMST needs (r_tx,i, the farthest logical "
    "neighbour; every physical neighbour under flooding) instead of at l^R. The radio "
    "model does not vary transmit power: every beacon is delivered within l^R."
)

#: Every metrics.json key, in the order of the summary table and the docs.
METRICS: tuple[Metric, ...] = (
    # -- the run ---------------------------------------------------------------------------
    Metric(
        name="robots",
        kind=int,
        label="robots",
        fmt="{:d}",
        origin=_R,
        spec=True,
        summary=True,
        description="Number of robots N.",
    ),
    Metric(
        name="area_m2",
        kind=float,
        unit="m²",
        label="area",
        fmt="{:.1f}",
        origin=_L,
        description="Area W·H of the scenario (the placement square or rectangle).",
    ),
    Metric(
        name="density_per_m2",
        kind=float,
        unit="robots per m²",
        label="density",
        fmt="{:.4f}",
        origin=_L,
        summary=True,
        study=True,
        description="N / area_m2.",
    ),
    Metric(
        name="duration_s",
        kind=float,
        unit="s",
        label="simulated duration",
        fmt="{:.1f}",
        origin=_R,
        spec=True,
        summary=True,
        description="Simulated time: the time of the final sample; for a run cut short, "
        "the state after its last recorded step.",
    ),
    Metric(
        name="ticks",
        kind=int,
        label="ticks",
        fmt="{:d}",
        origin=_A,
        description="Control steps accounted (the final sample is not one).",
    ),
    Metric(
        name="wall_s",
        kind=float,
        unit="s",
        label="world wall time",
        fmt="{:.2f}",
        nullable=True,
        none_text=NOT_RECORDED,
        origin=Origin.CORE,
        spec=True,
        wall_clock=True,
        description="Wall time of the world's run, first tick to last. Null in a run "
        "rebuilt from a recording that ends without the world's summary and ticks.",
    ),
    Metric(
        name="wall_total_s",
        kind=float,
        unit="s",
        label="wall time incl. start-up",
        fmt="{:.2f}",
        origin=_L,
        summary=True,
        study=True,
        wall_clock=True,
        description="Wall time of `swarm run` from the start of the launch to the "
        "world's metrics (router, processes, readiness, run, shutdown).",
    ),
    Metric(
        name="real_time_factor",
        kind=float,
        label="real-time factor",
        fmt="{:.1f}",
        nullable=True,
        origin=_L,
        summary=True,
        wall_clock=True,
        description="duration_s / wall_total_s.",
    ),
    Metric(
        name="world_tick_ms",
        kind=dict,
        unit="ms",
        label="world time per tick, by phase",
        origin=_W,
        presence=_ZENOH,
        wall_clock=True,
        description="The world's mean wall time per tick in each phase of its loop: "
        "under the sim clock advance (with the tick's accounting: metrics, trajectory and "
        "recording, done after the next tick's publication, while the agents work), "
        "observe_publish, wait_agents; under the realtime "
        "clock advance, observe_publish and receive_idle (the rest of the period, in "
        "which the loop handles the agents' messages), plus overrun_fraction (not ms: the "
        "fraction of periods whose work left no time to wait, so the loop fell behind "
        "the wall clock).",
    ),
    Metric(
        name="complete",
        kind=bool,
        label="complete",
        origin=_W,
        spec=True,
        description="False when a role died or the run was interrupted; the outputs "
        "are then rebuilt from recording.mcap, and the summary's first line says "
        "INCOMPLETE.",
    ),
    Metric(
        name="incomplete_reason",
        kind=str,
        label="why the run is incomplete",
        origin=Origin.REPORT,
        presence=Presence.INCOMPLETE,
        spec=True,
        description="Why complete is false (the role that died, the interruption, or "
        "where the recording ends).",
    ),
    Metric(
        name="degraded",
        kind=bool,
        label="degraded",
        origin=_W,
        description="The run had agent failures or transport outages (the summary's "
        "first line says DEGRADED).",
    ),
    Metric(
        name="authenticated",
        kind=bool,
        label="messages authenticated",
        origin=_W,
        presence=_ZENOH,
        description="Every message was sealed and checked with the swarm's keys "
        "(false under --insecure).",
    ),
    # -- safety ----------------------------------------------------------------------------
    Metric(
        name="collisions_from_safe_starts",
        kind=int,
        label="collisions from safe starts",
        fmt="{:d}",
        origin=_A,
        spec=True,
        summary=True,
        study=True,
        description="Contact events of pairs that started inside the safety region "
        "X^S (eqs. 10–14): the failures the paper's guarantee covers, when every robot "
        "senses far enough (sense_range_short_robots = 0).",
    ),
    Metric(
        name="collisions",
        kind=int,
        label="collisions",
        fmt="{:d}",
        origin=_A,
        spec=True,
        summary=True,
        study=True,
        plot=True,
        description="Contact events: a robot–robot or robot–obstacle pair whose "
        "‖r_ij‖ < s_i + s_j becomes true (touching exactly is no contact) at any instant "
        "of a step, not only at the ticks (world/swept.py). A contact lasting many steps "
        "counts once; a new contact after separating counts again. Dead robots count: "
        "their bodies are still there.",
    ),
    Metric(
        name="initial_unsafe_pairs",
        kind=int,
        label="pairs that started unsafe",
        fmt="{:d}",
        origin=_A,
        spec=True,
        summary=True,
        study=True,
        description="Pairs (robot–robot, robot–obstacle) outside X^S in the first state "
        "(world/initial.py): no controller is guaranteed to avoid them.",
    ),
    Metric(
        name="sense_range_short_robots",
        kind=int,
        label="robots sensing shorter than eq. 11 needs",
        fmt="{:d}",
        origin=_A,
        summary=True,
        study=True,
        description="Robots whose sensing range l^s is shorter than the head-on safe "
        "distance of eq. 11 at the largest relative speed they can have with another "
        "body (world/initial.py, sensing_needed): a pair outside X^S can go unseen, so "
        "the paper's guarantee does not hold for them, whatever "
        "collisions_from_safe_starts says.",
    ),
    Metric(
        name="sense_range_needed_m",
        kind=float,
        unit="m",
        label="sensing range eq. 11 needs (largest)",
        fmt="{:.2f}",
        nullable=True,
        none_text="no pair",
        origin=_A,
        summary=True,
        indent=True,
        description="The largest l^s any robot needs by eq. 11 (see "
        "sense_range_short_robots); null for a lone robot.",
    ),
    Metric(
        name="collision_pairs",
        kind=list,
        label="contact events",
        origin=_A,
        description="{t, kind: robot|obstacle, i, j, started_unsafe} per contact event "
        "(j: a robot id or an obstacle id), at most 1000.",
    ),
    Metric(
        name="collision_pairs_truncated",
        kind=bool,
        label="contact list truncated",
        origin=_A,
        description="More contact events happened than collision_pairs lists.",
    ),
    Metric(
        name="initial_unsafe_pair_list",
        kind=list,
        label="pairs that started unsafe, listed",
        origin=_A,
        description="{kind, i, j} of the first 100 pairs of initial_unsafe_pairs.",
    ),
    Metric(
        name="min_separation_m",
        kind=float,
        unit="m",
        label="min gap between bodies",
        fmt="{:.3f}",
        nullable=True,
        none_text="no pair",
        origin=_A,
        spec=True,
        summary=True,
        study=True,
        description="Min over every instant of every step and over all pairs (robots "
        "and obstacles, dead robots included) of ‖r_ij‖ − s_i − s_j; negative: contact. "
        "Exact (world.analysis.min_robot_gap / min_obstacle_gap at the samples, "
        "world/swept.py inside the steps). Null without any pair.",
    ),
    Metric(
        name="safety_region_violations",
        kind=int,
        unit="pair-ticks",
        label="safety-region violations",
        fmt="{:d}",
        origin=_A,
        spec=True,
        summary=True,
        study=True,
        description="Pair-ticks outside X^S_ij of eq. 10, over the views 'live robot i "
        "senses object j' (‖r_ij‖ ≤ l^s_i); a robot pair counts once if either view is "
        "outside.",
    ),
    Metric(
        name="max_speed",
        kind=float,
        unit="m/s",
        label="max speed",
        fmt="{:.3f}",
        origin=_A,
        spec=True,
        summary=True,
        description="Max ‖v_i‖ over all robots and samples.",
    ),
    Metric(
        name="max_accel",
        kind=float,
        unit="m/s²",
        label="max acceleration",
        fmt="{:.4f}",
        origin=_A,
        spec=True,
        summary=True,
        description="Max ‖u_applied,i‖ over all robots and steps.",
    ),
    # -- consensus -------------------------------------------------------------------------
    Metric(
        name="velocity_spread_initial",
        kind=float,
        unit="m/s",
        label="velocity spread, initial",
        fmt="{:.3f}",
        nullable=True,
        origin=_A,
        spec=True,
        summary=True,
        none_text="none live",
        description="max_i ‖v_i − v̄‖ over live robots (v̄ their mean velocity; null if "
        "none is alive) at the first sample (world.analysis.velocity_spread).",
    ),
    Metric(
        name="velocity_spread_final",
        kind=float,
        unit="m/s",
        label="velocity spread, final",
        fmt="{:.4f}",
        nullable=True,
        origin=_A,
        spec=True,
        summary=True,
        study=True,
        none_text="none live",
        description="The same at the last sample.",
    ),
    Metric(
        name="velocity_spread_threshold",
        kind=float,
        unit="m/s",
        label="convergence threshold",
        fmt="{:g}",
        origin=_A,
        description="The spread below which the swarm counts as converged "
        "(world.analysis.CONVERGENCE_THRESHOLD_MPS).",
    ),
    Metric(
        name="convergence_time_s",
        kind=float,
        unit="s",
        label="convergence time",
        fmt="{:.1f}",
        nullable=True,
        none_text="not converged",
        origin=_A,
        spec=True,
        summary=True,
        study=True,
        plot=True,
        description="Time of the first sample after which the spread stays below "
        "velocity_spread_threshold up to and including the last sample "
        "(world.analysis.convergence_time); null if the last sample is not below it. A "
        "sample without a live robot is not below it: a swarm whose robots were all killed "
        "has not converged.",
    ),
    # -- topology --------------------------------------------------------------------------
    Metric(
        name="discovery_s",
        kind=float,
        unit="s",
        label="discovery phase",
        fmt="{:.2f}",
        origin=_A,
        description="ΔT + ΔT_c: the logical-graph metrics count the ticks from then on, "
        "when every robot has heard its neighbours once.",
    ),
    Metric(
        name="physical_connected_fraction",
        kind=float,
        label="physical graph connected (fraction of ticks)",
        fmt="{:.3f}",
        nullable=True,
        none_text="no live robot",
        origin=_A,
        spec=True,
        summary=True,
        study=True,
        plot=True,
        description="Fraction of ticks in which the physical graph on the live robots "
        "(edge iff ‖r_ij‖ ≤ min(l^R_i, l^R_j)) is connected, over the ticks with a live "
        "robot (1 live robot counts as connected; a tick with none counts for neither); "
        "null if no tick had one.",
    ),
    Metric(
        name="lmst_connected_fraction",
        kind=float,
        label="LMST connected, realised links (fraction of ticks)",
        fmt="{:.3f}",
        nullable=True,
        none_text="no live tick after discovery",
        origin=_A,
        spec=True,
        summary=True,
        study=True,
        plot=True,
        description="Fraction of ticks after the discovery phase (with a live robot) in "
        "which the logical "
        "graph is connected, on realised links: {i, j} with j ∈ LN_i as reported, both "
        "live and both within range at that tick, ‖r_ij‖ ≤ min(l^R_i, l^R_j). An entry "
        "of LN_i whose robot has already left the range is no link. Null without a tick after "
        "the discovery phase with a live robot.",
    ),
    Metric(
        name="lmst_connected_fraction_reported",
        kind=float,
        label="as reported by the agents",
        fmt="{:.3f}",
        nullable=True,
        none_text="no tick after discovery",
        origin=_A,
        spec=True,
        summary=True,
        indent=True,
        study=True,
        description="The same on the links as the agents report them ({i, j} with "
        "j ∈ LN_i, both live, in range or not).",
    ),
    Metric(
        name="lmst_connected_when_physical",
        kind=float,
        label="LMST connected when the physical graph is (fraction)",
        fmt="{:.3f}",
        nullable=True,
        origin=_A,
        description="Among the ticks after the discovery phase with a connected physical "
        "graph, the fraction with a connected logical graph (realised links); null if "
        "there were none.",
    ),
    Metric(
        name="mean_physical_degree",
        kind=float,
        label="mean physical (flooding) degree",
        fmt="{:.2f}",
        nullable=True,
        none_text="no live robot-tick",
        origin=_A,
        spec=True,
        summary=True,
        study=True,
        plot=True,
        description="Undirected degree in the physical graph, averaged over live robot-ticks; null "
        "without any.",
    ),
    Metric(
        name="mean_logical_degree",
        kind=float,
        label="mean logical (LMST) degree |LN_i|",
        fmt="{:.2f}",
        nullable=True,
        none_text="no robot-tick after discovery",
        origin=_A,
        spec=True,
        summary=True,
        study=True,
        plot=True,
        description="Out-degree |LN_i| as the agent reports it (the links it keeps, "
        "which Proposition 1 bounds), averaged over live robot-ticks after the "
        "discovery phase; null without any.",
    ),
    Metric(
        name="mean_logical_degree_realised",
        kind=float,
        label="of which realised (in range)",
        fmt="{:.2f}",
        nullable=True,
        none_text="no robot-tick after discovery",
        origin=_A,
        summary=True,
        indent=True,
        study=True,
        description="The same counting only the j ∈ LN_i that are live and within "
        "min(l^R_i, l^R_j) at that tick.",
    ),
    Metric(
        name="max_logical_degree",
        kind=int,
        label="max logical degree |LN_i|",
        fmt="{:d}",
        origin=_A,
        spec=True,
        summary=True,
        study=True,
        description="Max of |LN_i| as reported over live robot-ticks after the discovery "
        "phase (Proposition 1: at most 6).",
    ),
    Metric(
        name="transmit_power_ratio",
        kind=float,
        label="transmit power, LMST / max (notional)",
        fmt="{:.3f}",
        nullable=True,
        origin=_C,
        spec=True,
        summary=True,
        study=True,
        description=_NOTIONAL,
    ),
    Metric(
        name="mean_net_change",
        kind=float,
        label="mean Δn_i (eq. 15)",
        fmt="{:.3f}",
        nullable=True,
        origin=_C,
        description="The agents' eq. 15 estimate Δn_i of the change in their neighbour "
        "count, averaged over applied commands.",
    ),
    # -- radio -----------------------------------------------------------------------------
    Metric(
        name="beacons_sent",
        kind=int,
        label="beacons sent",
        fmt="{:d}",
        origin=_C,
        spec=True,
        summary=True,
        study=True,
        description="Beacons handed to the channel (blocked senders included).",
    ),
    Metric(
        name="beacons_in_range",
        kind=int,
        label="beacons in range",
        fmt="{:d}",
        origin=_C,
        description="(beacon, receiver) pairs within the sender's l^R at send time.",
    ),
    Metric(
        name="beacons_delivered",
        kind=int,
        label="beacons delivered",
        fmt="{:d}",
        origin=_C,
        spec=True,
        summary=True,
        study=True,
        plot=True,
        description="(beacon, receiver) pairs in range and not lost, counted when the "
        "beacon is sent: one that the delay model still holds when the run ends counts "
        "(a delay longer than the run gives deliveries that no agent heard).",
    ),
    Metric(
        name="beacons_lost",
        kind=int,
        label="beacons lost",
        fmt="{:d}",
        origin=_C,
        spec=True,
        study=True,
        description="(beacon, receiver) pairs in range and lost (loss model, blackouts "
        "and partitions, and receivers whose robot is dead: a failed or killed robot's "
        "radio hears nothing).",
    ),
    Metric(
        name="observed_loss_rate",
        kind=float,
        label="observed loss rate",
        fmt="{:.3f}",
        nullable=True,
        none_text="nothing in range",
        origin=_C,
        spec=True,
        summary=True,
        study=True,
        plot=True,
        description="beacons_lost / beacons_in_range; null if nothing was in range. "
        "Not the loss model's rate alone: beacons to dead robots and across blackouts "
        "and partitions count (a lossless run with a killed robot reads > 0).",
    ),
    Metric(
        name="beacons_lost_in_transport",
        kind=int,
        label="beacons lost in transport",
        fmt="{:d}",
        origin=_W,
        spec=True,
        summary=True,
        description="Gaps in the beacons' sequence numbers as they reached the world "
        "(zenoh, not the simulated channel). Absent from a run rebuilt without the "
        "world's summary: no event records it.",
    ),
    Metric(
        name="commands_lost_in_transport",
        kind=int,
        label="commands lost in transport",
        fmt="{:d}",
        nullable=True,
        none_text="no agent reported",
        origin=_W,
        presence=_ZENOH,
        description="Commands the agents that reported published (their reports) that "
        "never reached the world, robot by robot; null when no agent reported (the "
        "router gone at the end, say): 0 claimed nothing was lost.",
    ),
    Metric(
        name="agents_reported",
        kind=int,
        label="agents that reported",
        fmt="{:d}",
        origin=_W,
        presence=_ZENOH,
        description="Robots whose agent sent its end-of-run report.",
    ),
    Metric(
        name="bad_messages",
        kind=int,
        label="bad messages dropped",
        fmt="{:d}",
        nullable=True,
        none_text=NOT_RECORDED,
        origin=Origin.CORE,
        spec=True,
        summary=True,
        description="Messages dropped by the world and every agent that reported "
        "(undecodable, unauthenticated, replayed, stale, oversize …). Null in a run "
        "rebuilt without the world's summary.",
    ),
    Metric(
        name="bad_messages_by_reason",
        kind=dict,
        label="bad messages by reason",
        origin=_W,
        spec=True,
        description="bad_messages split by reason (decode reasons, bad_mac, replayed, "
        "wrong_sender, from_dead_robot, stale_tick, out_of_range:<field>, oversize, "
        "queue_full …). Absent from a run rebuilt without the world's summary.",
    ),
    # -- controller ------------------------------------------------------------------------
    Metric(
        name="controller_steps",
        kind=int,
        label="safe-controller steps",
        fmt="{:d}",
        origin=_C,
        spec=True,
        summary=True,
        study=True,
        description="Commands applied that the safe controller computed (Command.solve_ms "
        "> 0; the consensus and flooding baselines run no program and report 0).",
    ),
    Metric(
        name="qp_nominal",
        kind=int,
        label="of which eq. 17 as is (no solver call)",
        fmt="{:d}",
        origin=_C,
        summary=True,
        indent=True,
        description="Controller steps whose command was saturated eq. 17 as is, proven "
        "optimal without calling clarabel (status nominal).",
    ),
    Metric(
        name="qp_solves",
        kind=int,
        label="clarabel solves",
        fmt="{:d}",
        origin=_C,
        spec=True,
        summary=True,
        study=True,
        description="Controller steps that called clarabel (status solved, almost_solved "
        "or failsafe:<status>): controller_steps − qp_nominal.",
    ),
    Metric(
        name="qp_slack_active",
        kind=int,
        label="of which with safety slack",
        fmt="{:d}",
        origin=_C,
        spec=True,
        summary=True,
        indent=True,
        study=True,
        description="Solves whose program needed safety slack (> 1e-6 a_max).",
    ),
    Metric(
        name="qp_fail_safe",
        kind=int,
        label="of which failed (braking)",
        fmt="{:d}",
        origin=_C,
        summary=True,
        indent=True,
        description="Solves clarabel did not solve: the robot braked (fail safe).",
    ),
    Metric(
        name="qp_solve_ms_p50",
        kind=float,
        unit="ms",
        label="clarabel solve p50",
        fmt="{:.3f}",
        nullable=True,
        none_text="no solve",
        origin=_C,
        spec=True,
        summary=True,
        wall_clock=True,
        description="Median wall time of the controller steps that called clarabel "
        "(the whole step, program built, solved and checked); null without any.",
    ),
    Metric(
        name="qp_solve_ms_p99",
        kind=float,
        unit="ms",
        label="clarabel solve p99",
        fmt="{:.3f}",
        nullable=True,
        none_text="no solve",
        origin=_C,
        spec=True,
        summary=True,
        wall_clock=True,
        description="Its 99th percentile.",
    ),
    Metric(
        name="controller_step_ms_p50",
        kind=float,
        unit="ms",
        label="controller step p50",
        fmt="{:.3f}",
        nullable=True,
        none_text="no step",
        origin=_C,
        summary=True,
        wall_clock=True,
        description="Median wall time of every controller step (eq. 17 shortcut "
        "included); null without any.",
    ),
    Metric(
        name="controller_step_ms_p99",
        kind=float,
        unit="ms",
        label="controller step p99",
        fmt="{:.3f}",
        nullable=True,
        none_text="no step",
        origin=_C,
        summary=True,
        wall_clock=True,
        description="Its 99th percentile.",
    ),
    Metric(
        name="sensed_truncated",
        kind=int,
        unit="robot-steps",
        label="sensed objects dropped by the cap",
        fmt="{:d}",
        origin=_C,
        spec=True,
        summary=True,
        study=True,
        description="Robot-steps at which a live robot sensed more than s_max objects "
        "and the safe controller dropped some (the least urgent first).",
    ),
    Metric(
        name="deadline_misses",
        kind=int,
        label="deadline misses",
        fmt="{:d}",
        origin=_C,
        spec=True,
        summary=True,
        study=True,
        description="Commands that did not arrive by their tick's deadline (the robot "
        "kept its previous command). Sim clock: a live robot whose command for the tick "
        "was not in when the deadline passed; realtime clock: a live robot whose newest "
        "command, at a tick, was more than 3 ticks old. Counted per robot-tick.",
    ),
    Metric(
        name="live_robot_ticks",
        kind=int,
        unit="robot-ticks",
        label="live robot-ticks",
        fmt="{:d}",
        origin=_A,
        description="Σ over control steps of the robots live at that step, and of those "
        "failed at it for missing its deadline: the number of commands the world "
        "expected.",
    ),
    Metric(
        name="deadline_miss_fraction",
        kind=float,
        label="of robot-ticks",
        fmt="{:.3%}",
        nullable=True,
        none_text="no live robot-tick",
        origin=Origin.DERIVED,
        summary=True,
        indent=True,
        study=True,
        description="deadline_misses / live_robot_ticks; null without any live "
        "robot-tick. The realtime target at 100 robots is < 1 %.",
    ),
    # -- transport latency (realtime clock; docs/latency.md) -------------------------------
    Metric(
        name="beacon_latency_ms_p50",
        kind=float,
        unit="ms",
        label="beacon latency p50",
        fmt="{:.1f}",
        nullable=True,
        none_text="not measured",
        origin=_W,
        presence=_ZENOH,
        summary=True,
        wall_clock=True,
        description="Realtime clock only (null under the sim clock, whose lockstep has "
        "no latency to measure): median over the beacons the world received on tx/<id> "
        "of the world's time when the beacon reached its process (zenoh handed it over; "
        "the wait for the world's loop after that is logged apart) minus the beacon's "
        "stamp t. Both are in the world's time base (t of the last tick published + wall "
        "time since its publication began; the agent: its state's t + wall time since "
        "that state arrived), so the value is the beacon's delay plus the delay of the "
        "state the agent's clock rests on: an upper bound of the beacon's one-way delay "
        "(docs/latency.md). Histogram of 0.1 ms bins to 1 s: exact to 0.1 ms.",
    ),
    Metric(
        name="beacon_latency_ms_p99",
        kind=float,
        unit="ms",
        label="beacon latency p99",
        fmt="{:.1f}",
        nullable=True,
        none_text="not measured",
        origin=_W,
        presence=_ZENOH,
        summary=True,
        wall_clock=True,
        description="Its 99th percentile (nearest rank); the realtime target at 100 "
        "robots is < 20 ms. Above 1 s: the largest sample.",
    ),
    Metric(
        name="beacon_latency_ms_max",
        kind=float,
        unit="ms",
        label="beacon latency max",
        fmt="{:.1f}",
        nullable=True,
        none_text="not measured",
        origin=_W,
        presence=_ZENOH,
        summary=True,
        indent=True,
        wall_clock=True,
        description="The largest sample (exact, not binned).",
    ),
    Metric(
        name="beacon_latency_samples",
        kind=int,
        label="beacon latency samples",
        fmt="{:d}",
        nullable=True,
        origin=_W,
        presence=_ZENOH,
        wall_clock=True,
        description="Beacons whose latency was measured (every well-formed beacon "
        "received after the first tick went out); null under the sim clock.",
    ),
    # -- faults ----------------------------------------------------------------------------
    Metric(
        name="agents_failed",
        kind=int,
        label="agent failures",
        fmt="{:d}",
        origin=_W,
        spec=True,
        summary=True,
        description="Times an agent was failed (it died, or missed too many deadlines).",
    ),
    Metric(
        name="agent_failures",
        kind=list,
        label="agent failures, listed",
        origin=_W,
        spec=True,
        description="One entry per failure: robot, t, reason.",
    ),
    Metric(
        name="shutdown_failures",
        kind=list,
        label="processes failed at shutdown",
        origin=_L,
        presence=_ZENOH,
        description="Processes that failed after the world had written the run's "
        "outputs (the data is complete; degraded is true and `swarm run` exits 1): one "
        "entry per process: process, status, reason.",
    ),
    Metric(
        name="agent_restarts",
        kind=int,
        label="agent restarts",
        fmt="{:d}",
        origin=_W,
        spec=True,
        summary=True,
        description="Failed robots whose agent came back.",
    ),
    Metric(
        name="transport_outages",
        kind=int,
        label="transport outages",
        fmt="{:d}",
        origin=_W,
        spec=True,
        summary=True,
        description="Times the world lost its zenoh router.",
    ),
    Metric(
        name="transport_outage_s",
        kind=float,
        unit="s",
        label="total outage",
        fmt="{:.2f}",
        origin=_W,
        spec=True,
        summary=True,
        indent=True,
        description="Wall time without the router, summed.",
    ),
)

_BY_NAME: Mapping[str, Metric] = MappingProxyType({m.name: m for m in METRICS})
if len(_BY_NAME) != len(METRICS):
    raise ValueError("metric_table: a metric is declared twice")


def metric(name: str) -> Metric:
    """The declaration of ``name`` (KeyError if there is none)."""
    return _BY_NAME[name]


def misfit(metrics: Mapping[str, Any]) -> str | None:
    """The first declared key of ``metrics`` whose value is not of its declared kind
    (a count an integer >= 0, a float finite, null only where nullable), or None. For
    metrics.json read back (a recording's summary): a value no run writes is damage."""
    for name, value in metrics.items():
        m = _BY_NAME.get(name)
        if m is None or (value is None and m.nullable):
            continue
        if m.kind is int:
            ok = type(value) is int and value >= 0
        elif m.kind is float:
            ok = type(value) in (int, float) and math.isfinite(value)
        else:
            ok = isinstance(value, m.kind)
        if not ok:
            want = "a count" if m.kind is int else f"a finite {m.kind.__name__}"
            if m.kind not in (int, float):
                want = f"a {m.kind.__name__}"
            return f"{name}: {value!r:.40} where a run writes {want}"
    return None


def _names(keep: Any) -> tuple[str, ...]:
    return tuple(m.name for m in METRICS if keep(m))


#: Every key SPEC §8 requires in metrics.json (incomplete_reason only when incomplete).
SPEC_KEYS = _names(lambda m: m.spec)
#: Keys MetricsAccumulator computes.
COMPUTED_KEYS = _names(lambda m: m.origin is Origin.ACCUMULATOR)
#: Keys MetricsAccumulator.result derives from the counters it is given.
DERIVED_KEYS = _names(lambda m: m.origin is Origin.DERIVED)
#: SPEC keys the caller of MetricsAccumulator.result must give (RunRecord.summary does).
EXTRA_KEYS = _names(lambda m: m.spec and m.origin in (_C, _R, Origin.CORE))
#: Keys the launcher adds to the world's metrics (`swarm run`).
LAUNCHER_KEYS = _names(lambda m: m.origin is Origin.LAUNCHER)
#: Keys computed from the tick records alone (rebuilt exactly by `swarm report`).
TICK_KEYS = _names(lambda m: m.from_ticks)
#: Keys timed on the wall clock: all others are fixed by the seed.
WALL_CLOCK_KEYS = _names(lambda m: m.wall_clock)
#: Keys of every complete `swarm run` metrics.json, both backends.
ALWAYS_KEYS = _names(lambda m: m.presence is Presence.ALWAYS)
#: The summary table's rows, in order.
SUMMARY_ROWS = tuple(m for m in METRICS if m.summary)
#: The study CSV's metric columns, in order.
STUDY_COLUMNS = _names(lambda m: m.study)
#: The study figures, in order.
STUDY_PLOTS = _names(lambda m: m.plot)

_FLAGS = (
    ("spec", "§8"),
    ("summary", "summary"),
    ("study", "study"),
    ("plot", "plot"),
    ("wall_clock", "wall clock"),
)


def markdown_table() -> str:
    """docs/metrics.md's table, one row per key (a test checks the file holds it)."""
    lines = [
        "| key | unit | type | from | flags | definition |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for m in METRICS:
        kind = m.kind.__name__ + (" or null" if m.nullable else "")
        flags = [text for attr, text in _FLAGS if getattr(m, attr)]
        if m.presence is not Presence.ALWAYS:
            flags.append(f"{m.presence.value} only")
        definition = f"**{m.label}.** {m.description}"
        if m.nullable and m.none_text != "—":
            definition += f" Null reads “{m.none_text}” in the summary."
        cells = (
            f"`{m.name}`",
            m.unit or "—",
            kind,
            m.origin.value,
            ", ".join(flags) or "—",
            definition.replace("|", "\\|"),
        )
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
