"""world.channel: range, loss models, delay, determinism, blocking and counters (SPEC §6)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

from world.channel import (
    Bernoulli,
    Channel,
    ChannelConfig,
    DelayModel,
    DistanceLoss,
    GilbertElliott,
    NoLoss,
)


def _channel(loss: object = NoLoss(), n: int = 2, seed: int = 0, **delay: float) -> Channel:
    return Channel(
        ChannelConfig(loss=loss, delay=DelayModel(**delay)), n, np.random.default_rng(seed)
    )  # type: ignore[arg-type]


def _loss_sequence(ch: Channel, count: int, pos: np.ndarray, receiver: int = 1) -> np.ndarray:
    """Lost (True) / delivered per transmission from robot 0 to `receiver` (always in range)."""
    tree = cKDTree(pos)
    out = np.empty(count, dtype=bool)
    for k in range(count):
        got = ch.transmit(0, k * 0.1, pos, 10.0, tree)
        out[k] = receiver not in {j for j, _ in got}
    return out


def test_out_of_range_never_delivered_and_in_range_always_without_loss() -> None:
    rng = np.random.default_rng(3)
    n = 60
    pos = rng.uniform(0, 20, size=(n, 2))
    tree = cKDTree(pos)
    ch = _channel(n=n)
    for sender in range(n):
        tx = 2.0 + 0.05 * sender
        got = ch.transmit(sender, 1.0, pos, tx, tree)
        d = np.hypot(*(pos - pos[sender]).T)
        expect = [j for j in range(n) if j != sender and d[j] <= tx]
        assert [j for j, _ in got] == expect
        assert all(t == 1.0 for _, t in got)


def test_range_boundary_is_inclusive() -> None:
    pos = np.array([[0.0, 0.0], [3.0, 4.0], [3.0, 4.0000001]])
    got = _channel(n=3).transmit(0, 0.0, pos, 5.0, cKDTree(pos))
    assert [j for j, _ in got] == [1]


def test_bernoulli_empirical_loss_matches_p() -> None:
    p, count = 0.3, 20000
    lost = _loss_sequence(_channel(Bernoulli(p)), count, np.array([[0.0, 0.0], [1.0, 0.0]]))
    sigma = math.sqrt(count * p * (1 - p))
    assert abs(lost.sum() - count * p) < 4.5 * sigma


def _burst_lengths(lost: np.ndarray) -> np.ndarray:
    padded = np.concatenate([[False], lost, [False]]).astype(np.int8)
    edges = np.diff(padded)
    return np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)


def test_gilbert_elliott_stationary_loss_and_bursts() -> None:
    model = GilbertElliott(p_gb=0.05, p_bg=0.25, loss_good=0.0, loss_bad=1.0)
    lost = _loss_sequence(_channel(model, seed=7), 60000, np.array([[0.0, 0.0], [1.0, 0.0]]))
    pi_bad = 0.05 / (0.05 + 0.25)
    assert model.stationary_loss() == pytest.approx(pi_bad)
    assert lost.mean() == pytest.approx(pi_bad, rel=0.1)
    bursts = _burst_lengths(lost)
    assert bursts.mean() == pytest.approx(1 / 0.25, rel=0.1)
    # An i.i.d. channel at the same loss rate has mean burst 1 / (1 − p) ≈ 1.2: clearly shorter.
    assert bursts.mean() > 2.0 / (1 - pi_bad)


def test_gilbert_elliott_general_stationary_loss() -> None:
    model = GilbertElliott(p_gb=0.1, p_bg=0.3, loss_good=0.05, loss_bad=0.7)
    lost = _loss_sequence(_channel(model, seed=11), 60000, np.array([[0.0, 0.0], [1.0, 0.0]]))
    expect = (0.3 * 0.05 + 0.1 * 0.7) / 0.4
    assert lost.mean() == pytest.approx(expect, rel=0.08)


def test_gilbert_elliott_links_are_independent() -> None:
    model = GilbertElliott(p_gb=0.05, p_bg=0.1)
    pos = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    ch = _channel(model, n=3, seed=5)
    tree = cKDTree(pos)
    a, b = [], []
    for k in range(20000):
        got = {j for j, _ in ch.transmit(0, float(k), pos, 5.0, tree)}
        a.append(1 not in got)
        b.append(2 not in got)
    corr = np.corrcoef(np.array(a, float), np.array(b, float))[0, 1]
    assert abs(corr) < 0.05
    assert np.mean(a) == pytest.approx(1 / 3, rel=0.15)


def test_set_config_resets_gilbert_elliott_states_when_the_loss_model_changes() -> None:
    stuck_bad = GilbertElliott(p_gb=1.0, p_bg=0.0, loss_good=0.0, loss_bad=1.0)
    ch = _channel(stuck_bad)
    pos = np.array([[0.0, 0.0], [1.0, 0.0]])
    seq = _loss_sequence(ch, 5, pos)
    assert seq.tolist() == [False, True, True, True, True]  # starts good, then bad forever
    # A change of the delay alone: the links stay in the state they are in.
    ch.set_config(ChannelConfig(loss=stuck_bad, delay=DelayModel(fixed_s=0.1)))
    assert _loss_sequence(ch, 2, pos).tolist() == [True, True]
    # Other chain parameters, then these again: each change of model starts every link good.
    ch.set_config(ChannelConfig(loss=GilbertElliott(p_gb=0.5, p_bg=0.5)))
    ch.set_config(ChannelConfig(loss=stuck_bad))
    assert _loss_sequence(ch, 2, pos).tolist() == [False, True]
    assert ch.config.loss == stuck_bad


def test_distance_loss_formula_and_monotone() -> None:
    model = DistanceLoss(p0=0.05, p1=0.9, exponent=2.0)
    tx = 10.0
    dists = np.array([1.0, 4.0, 7.0, 10.0])
    np.testing.assert_allclose(
        model.probability(dists, tx), 0.05 + 0.85 * (dists / tx) ** 2, rtol=1e-14
    )
    # Empirical: one sender, four receivers at those distances.
    pos = np.vstack([[0.0, 0.0], np.column_stack([dists, np.zeros(4)])])
    ch = _channel(model, n=5, seed=2)
    tree = cKDTree(pos)
    count = 8000
    delivered = np.zeros(5)
    for k in range(count):
        for j, _ in ch.transmit(0, float(k), pos, tx, tree):
            delivered[j] += 1
    loss = 1 - delivered[1:] / count
    assert np.all(np.diff(loss) > 0)
    expect = model.probability(dists, tx)
    sigma = np.sqrt(expect * (1 - expect) / count)
    assert np.all(np.abs(loss - expect) < 4.5 * sigma)


@settings(max_examples=100, deadline=None)
@given(
    p0=st.floats(0, 1),
    p1=st.floats(0, 1),
    exponent=st.floats(0.1, 8),
    d=st.lists(st.floats(0, 1), min_size=2, max_size=10),
)
def test_distance_probability_is_monotone_and_clipped(
    p0: float, p1: float, exponent: float, d: list[float]
) -> None:
    model = DistanceLoss(p0=p0, p1=p1, exponent=exponent)
    ds = np.sort(np.asarray(d)) * 5.0
    prob = model.probability(ds, 5.0)
    assert np.all((prob >= 0) & (prob <= 1))
    step = np.diff(prob)
    assert np.all(step >= -1e-12) if p1 >= p0 else np.all(step <= 1e-12)


def test_delay_within_fixed_plus_jitter() -> None:
    pos = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]])
    ch = _channel(n=3, fixed_s=0.05, jitter_s=0.02)
    tree = cKDTree(pos)
    delays = []
    for k in range(3000):
        t = 0.1 * k
        delays += [td - t for _, td in ch.transmit(1, t, pos, 5.0, tree)]
    d = np.asarray(delays)
    assert d.size == 6000
    assert np.all(d >= 0.05 - 1e-9) and np.all(d <= 0.07 + 1e-9)
    assert d.mean() == pytest.approx(0.06, abs=0.001)  # U[0, jitter] has mean jitter / 2
    assert d.std() == pytest.approx(0.02 / math.sqrt(12), rel=0.1)


def _run(seed: int) -> list[list[tuple[int, float]]]:
    rng = np.random.default_rng(99)
    pos = rng.uniform(0, 10, size=(30, 2))
    tree = cKDTree(pos)
    ch = _channel(GilbertElliott(0.2, 0.3, 0.1, 0.9), n=30, seed=seed, fixed_s=0.01, jitter_s=0.05)
    return [ch.transmit(i, 0.5, pos, 4.0, tree) for _ in range(20) for i in range(30)]


def test_same_seed_same_deliveries_bit_for_bit() -> None:
    first, second = _run(1), _run(1)
    assert first == second
    assert _run(2) != first


def test_blocked_sender_and_receiver() -> None:
    pos = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    tree = cKDTree(pos)
    ch = _channel(n=4)
    blocked = np.array([False, False, True, False])
    assert [j for j, _ in ch.transmit(0, 0.0, pos, 5.0, tree, blocked=blocked)] == [1, 3]
    assert ch.transmit(2, 0.0, pos, 5.0, tree, blocked=blocked) == []
    totals = ch.totals()
    assert totals["in_range"] == 6
    assert totals["delivered"] == 2
    assert totals["lost"] == 4 and totals["lost_blocked"] == 4
    assert ch.sent.tolist() == [1, 0, 1, 0]


def test_link_filter_cuts_links() -> None:
    pos = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    group = np.array([0, 0, 1, 1])

    def link_ok(sender: int, receivers: np.ndarray) -> np.ndarray:
        return group[receivers] == group[sender]

    ch = _channel(n=4)
    got = ch.transmit(2, 0.0, pos, 5.0, cKDTree(pos), link_ok=link_ok)
    assert [j for j, _ in got] == [3]


def test_counters_are_consistent() -> None:
    rng = np.random.default_rng(4)
    n = 25
    pos = rng.uniform(0, 10, size=(n, 2))
    tree = cKDTree(pos)
    ch = _channel(Bernoulli(0.4), n=n, seed=8)
    blocked = np.zeros(n, dtype=bool)
    blocked[[3, 9]] = True
    delivered_count = 0
    for tick in range(40):
        for i in range(n):
            delivered_count += len(
                ch.transmit(i, 0.1 * tick, pos, 3.0, tree, blocked=blocked if tick % 2 else None)
            )
    in_range, lost, delivered = ch.in_range, ch.lost, ch.delivered
    assert in_range is not None and lost is not None and delivered is not None
    np.testing.assert_array_equal(in_range, lost + delivered)
    d = np.hypot(*(pos[:, None, :] - pos[None, :, :]).transpose(2, 0, 1))
    reach = (d <= 3.0) & ~np.eye(n, dtype=bool)
    np.testing.assert_array_equal(in_range, 40 * reach)
    assert int(delivered.sum()) == delivered_count
    assert ch.sent.tolist() == [40] * n
    summary = ch.as_dict()
    assert summary["beacons_sent"] == 40 * n
    assert summary["beacons_in_range"] == int(in_range.sum())
    assert summary["beacons_delivered"] == delivered_count
    assert summary["beacons_lost"] == int(lost.sum())
    assert summary["observed_loss_rate"] == pytest.approx(lost.sum() / in_range.sum())
    assert summary["observed_loss_rate"] > 0.4  # blackouts on top of the 40 % model loss
    with pytest.raises(ValueError):
        ch.sent[0] = 5  # read-only view


@pytest.mark.parametrize(
    "d",
    [
        {"loss": "none"},
        {"loss": "bernoulli", "p": 0.3, "delay_s": 0.01, "jitter_s": 0.002},
        {"loss": "gilbert_elliott", "p_gb": 0.1, "p_bg": 0.4, "loss_good": 0.0, "loss_bad": 1.0},
        {"loss": "distance", "p0": 0.0, "p1": 0.5, "exponent": 3.0},
    ],
)
def test_config_round_trip(d: dict[str, object]) -> None:
    cfg = ChannelConfig.from_dict(d)
    again = ChannelConfig.from_dict(cfg.to_dict())
    assert again == cfg
    for key, value in d.items():
        assert cfg.to_dict()[key] == value


@pytest.mark.parametrize(
    ("d", "field"),
    [
        ({"loss": "bernoulli", "p": 1.5}, "p"),
        ({"loss": "bernoulli", "p": -0.1}, "p"),
        ({"loss": "bernoulli", "p": True}, "p"),
        ({"loss": "bernoulli", "p": "0.3"}, "p"),
        ({"loss": "bernoulli"}, "p"),
        ({"loss": "bernouli", "p": 0.3}, "loss"),
        ({"loss": "bernoulli", "p": 0.3, "q": 1}, "q"),
        ({"loss": "gilbert_elliott", "p_gb": 0.1}, "p_bg"),
        ({"loss": "gilbert_elliott", "p_gb": 0.1, "p_bg": 0.2, "loss_bad": 2}, "loss_bad"),
        ({"loss": "distance", "p0": 0.0, "p1": 0.5, "exponent": 0.0}, "exponent"),
        ({"loss": "none", "delay_s": -1.0}, "delay_s"),
        ({"loss": "none", "jitter_s": float("nan")}, "jitter_s"),
    ],
)
def test_config_errors_name_the_field(d: dict[str, object], field: str) -> None:
    with pytest.raises(ValueError, match=field):
        ChannelConfig.from_dict(d)


def test_transmit_validates_arguments() -> None:
    pos = np.zeros((3, 2))
    tree = cKDTree(pos)
    ch = _channel(n=3)
    with pytest.raises(ValueError, match="sender"):
        ch.transmit(3, 0.0, pos, 1.0, tree)
    with pytest.raises(ValueError, match="tx_range"):
        ch.transmit(0, 0.0, pos, -1.0, tree)
    with pytest.raises(ValueError, match="tree"):
        ch.transmit(0, 0.0, pos, 1.0, cKDTree(np.zeros((4, 2))))
    with pytest.raises(ValueError, match="blocked"):
        ch.transmit(0, 0.0, pos, 1.0, tree, blocked=np.zeros(2, dtype=bool))
    with pytest.raises(ValueError, match="n_robots"):
        Channel(ChannelConfig(), 0, np.random.default_rng())
    assert ch.totals()["sent"] == 0  # rejected calls change nothing


# --- transmit_many: the world's one-pass form, against the previous per-beacon channel ------


class _ReferenceChannel:
    """The channel as it was before transmit_many: one beacon per call, written out plainly.

    Kept as the oracle that the one-pass form must match bit for bit (deliveries, counters,
    Gilbert–Elliott states and the random stream).
    """

    def __init__(self, config: ChannelConfig, n: int, rng: np.random.Generator) -> None:
        self.config, self.n, self.rng = config, n, rng
        self.sent = np.zeros(n, dtype=np.int64)
        self.in_range = np.zeros((n, n), dtype=np.int64)
        self.lost = np.zeros((n, n), dtype=np.int64)
        self.delivered = np.zeros((n, n), dtype=np.int64)
        self.ge_bad = np.zeros((n, n), dtype=bool)
        self.totals = {"sent": 0, "in_range": 0, "lost": 0, "lost_blocked": 0, "delivered": 0}

    def transmit(self, sender, t_send, positions, r_tx, tree, blocked=None, link_ok=None):  # type: ignore[no-untyped-def]
        self.sent[sender] += 1
        self.totals["sent"] += 1
        origin = positions[sender]
        near = tree.query_ball_point(origin, r_tx * (1.0 + 1e-9) + 1e-12, return_sorted=True)
        cand = np.asarray(near, dtype=np.intp)
        diff = positions[cand] - origin
        dist = np.hypot(diff[:, 0], diff[:, 1])
        keep = (dist <= r_tx) & (cand != sender)
        cand, dist = cand[keep], dist[keep]
        k = cand.size
        if k == 0:
            return []
        if blocked is None:
            open_link = np.ones(k, dtype=bool)
        elif blocked[sender]:
            open_link = np.zeros(k, dtype=bool)
        else:
            open_link = ~blocked[cand]
        if link_ok is not None:
            open_link &= np.asarray(link_ok(sender, cand), dtype=bool)
        loss = self.config.loss
        if isinstance(loss, NoLoss):
            lost = np.zeros(k, dtype=bool)
        else:
            u = self.rng.random(k)
            if isinstance(loss, Bernoulli):
                lost = u < loss.p
            elif isinstance(loss, DistanceLoss):
                lost = u < loss.probability(dist, r_tx)
            else:
                bad = self.ge_bad[sender, cand]
                lost = u < np.where(bad, loss.loss_bad, loss.loss_good)
                flip = (self.rng.random(k) < np.where(bad, loss.p_bg, loss.p_gb)) & open_link
                self.ge_bad[sender, cand] = bad ^ flip
        delivered = open_link & ~lost
        receivers = cand[delivered]
        self.totals["in_range"] += k
        self.totals["delivered"] += receivers.size
        self.totals["lost"] += k - receivers.size
        self.totals["lost_blocked"] += k - int(np.count_nonzero(open_link))
        self.in_range[sender, cand] += 1
        self.delivered[sender, receivers] += 1
        self.lost[sender, cand[~delivered]] += 1
        delay = self.config.delay
        t_fixed = t_send + delay.fixed_s
        if delay.jitter_s > 0.0:
            times = t_fixed + self.rng.random(k)[delivered] * delay.jitter_s
            return list(zip(receivers.tolist(), times.tolist(), strict=True))
        return [(j, t_fixed) for j in receivers.tolist()]


_MODELS = [
    {"loss": "none"},
    {"loss": "none", "delay_s": 0.05, "jitter_s": 0.2},
    {"loss": "bernoulli", "p": 0.3},
    {"loss": "bernoulli", "p": 0.3, "jitter_s": 0.1},
    {"loss": "distance", "p0": 0.05, "p1": 0.9, "exponent": 1.7},
    {"loss": "distance", "p0": 0.0, "p1": 0.6, "jitter_s": 0.05},
    {"loss": "gilbert_elliott", "p_gb": 0.2, "p_bg": 0.3, "loss_good": 0.1, "loss_bad": 0.9},
    {"loss": "gilbert_elliott", "p_gb": 0.1, "p_bg": 0.4, "jitter_s": 0.3, "delay_s": 0.1},
]


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    model=st.sampled_from(_MODELS),
    n=st.integers(1, 40),
    with_blocked=st.booleans(),
    with_partition=st.booleans(),
)
def test_transmit_many_matches_per_beacon_reference(
    seed: int, model: dict[str, object], n: int, with_blocked: bool, with_partition: bool
) -> None:
    rng = np.random.default_rng(seed)
    config = ChannelConfig.from_dict(model)
    fast = Channel(config, n, np.random.default_rng(seed + 1))
    ref = _ReferenceChannel(config, n, np.random.default_rng(seed + 1))
    tx_range = rng.choice([1.5, 3.0, 5.0], size=n)
    groups = rng.integers(0, 3, size=n)

    def link_ok(sender: int, receivers: np.ndarray) -> np.ndarray:
        return groups[receivers] == groups[sender]

    for tick in range(6):  # several ticks, so Gilbert–Elliott states carry over
        pos = rng.uniform(0.0, 8.0, size=(n, 2))
        if tick % 3 == 2 and n > 1:
            pos[1] = pos[0]  # coincident robots
        tree = cKDTree(pos)
        blocked = rng.random(n) < 0.2 if with_blocked else None
        filt = link_ok if with_partition else None
        senders = sorted(rng.choice(n, size=int(rng.integers(0, n + 1)), replace=False).tolist())
        t = 0.1 * tick
        expect = [
            (i, j, tj)
            for i in senders
            for j, tj in ref.transmit(i, t, pos, float(tx_range[i]), tree, blocked, filt)
        ]
        src, receivers, times = fast.transmit_many(
            senders, t, pos, tx_range[senders], tree, blocked, filt
        )
        got = list(zip(src.tolist(), receivers.tolist(), times.tolist(), strict=True))
        assert got == expect
    assert fast.totals() == ref.totals
    assert np.array_equal(fast.sent, ref.sent)
    for name in ("in_range", "lost", "delivered"):
        assert np.array_equal(getattr(fast, name), getattr(ref, name))
    assert fast._rng.random() == ref.rng.random()  # the same stream, to the last draw


def test_transmit_many_validates_arguments() -> None:
    pos = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]])
    tree = cKDTree(pos)
    ch = _channel(n=3)
    with pytest.raises(ValueError, match="distinct"):
        ch.transmit_many([0, 0], 0.0, pos, [1.0, 1.0], tree)
    with pytest.raises(ValueError, match="tx_range"):
        ch.transmit_many([0, 1], 0.0, pos, [1.0], tree)
    with pytest.raises(ValueError, match="tx_range"):
        ch.transmit_many([0, 1], 0.0, pos, [1.0, 0.0], tree)
    with pytest.raises(ValueError, match="sender"):
        ch.transmit_many([0, 3], 0.0, pos, [1.0, 1.0], tree)
    with pytest.raises(ValueError, match="sender"):
        ch.transmit_many(np.array([0.0, 1.0]), 0.0, pos, [1.0, 1.0], tree)
    src, receivers, times = ch.transmit_many([], 0.0, pos, [], tree)
    assert src.size == receivers.size == times.size == 0
    assert ch.totals()["sent"] == 0


def test_a_misspelt_channel_key_gets_a_suggestion() -> None:
    """`delay = 0.1` in [channel] (the key is delay_s) was "unknown key for loss model
    'none'", which reads as if the loss model were at fault."""
    with pytest.raises(ValueError, match=r"^delay: unknown key .* \(did you mean 'delay_s'\?\)$"):
        ChannelConfig.from_dict({"delay": 0.1})
    with pytest.raises(ValueError, match=r"\(did you mean 'loss_bad'\?\)$"):
        ChannelConfig.from_dict({"loss": "gilbert_elliott", "p_gb": 0.1, "p_bg": 0.2, "los_bad": 1})
    with pytest.raises(ValueError, match=r"^zzz: unknown key for loss model 'none'$"):
        ChannelConfig.from_dict({"zzz": 1})
