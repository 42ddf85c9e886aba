"""agents.robot: one robot's step from what it receives (beacons, odometry) to what it sends."""

from __future__ import annotations

import pytest

from agents.robot import AgentParams, RobotAgent
from protocol.messages import RxBatch, State


def _agent(robot_id: int, variant: str) -> RobotAgent:
    params = AgentParams(
        id=robot_id,
        radius=0.1,
        v_max=2.0,
        a_max=0.1,
        comm_range=8.0,
        sense_range=10.0,
        beacon_period=0.5,
        control_period=0.5,
        ttl=1.5,
        controller="consensus",
        lmst_variant=variant,
        n_robots=3,
    )
    return RobotAgent(params)


@pytest.mark.parametrize(("variant", "expected"), [("directed", 1), ("plus", 1), ("minus", 1)])
def test_every_lmst_variant_links_a_robot_pair(variant: str, expected: int) -> None:
    """Two robots in range, beacons exchanged every tick: each has the other as its one
    logical neighbour under every variant. (`minus` once announced its own minus set in
    its beacons, which kept every minus set empty forever.)"""
    agents = [_agent(0, variant), _agent(1, variant)]
    pos = [(0.0, 0.0), (3.0, 0.0)]
    inbox: list[list] = [[], []]
    for k in range(4):
        t = 0.5 * k
        sent = []
        for i, agent in enumerate(agents):
            rx = RxBatch(i, k, t, tuple(inbox[i])) if inbox[i] else None
            announced = tuple(sorted(agent.tree))  # the beacon goes out before the step
            beacon, _cmd = agent.step_sim(k, t, State(i, k, t, pos[i], (1.0, 0.0)), rx)
            assert beacon is not None and beacon.lmst == announced
            sent.append(beacon)
        inbox = [[sent[1]], [sent[0]]]
    for i, agent in enumerate(agents):
        assert agent.tree == {1 - i}
        assert len(agent.logical) == expected
        assert agent.logical == {1 - i}


def test_the_wall_clock_timers_skip_the_periods_a_stall_missed() -> None:
    """After a stall the timers go on at the next period still to come, phase kept: an
    agent stopped for 6 s sent 68 beacons and 68 commands within a second."""
    from agents.runtime import next_period

    period, start = 0.1, 100.05
    # On time (or a little late): simply the next period.
    assert next_period(start, period, 0, start + 0.01) == 1
    assert next_period(start, period, 7, start + 0.7 + 0.09) == 8
    # 6 s late after period 10: the 60 periods missed are skipped, not fired.
    n = next_period(start, period, 10, start + 1.0 + 6.0 + 0.03)
    assert n == 71 and start + n * period > start + 7.03
    # Never backwards, and never the period just fired again.
    assert next_period(start, period, 5, start) == 6
