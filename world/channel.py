"""The radio channel between robots (SPEC §6): range, loss model, delay model, counters.

A beacon from robot i reaches robot j only if ||r_i − r_j|| <= l_i^R at send time (true
positions, navigation frame, m), then passes the loss model, then is delivered after the
delay model (s). Every random draw comes from the `numpy.random.Generator` handed to
:class:`Channel`, in a fixed order, so a seed reproduces a run bit for bit.
"""

from __future__ import annotations

import difflib
import itertools
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:  # the caller builds the tree; importing scipy here cost the launcher 0.27 s
    from scipy.spatial import cKDTree

__all__ = [
    "MAX_DELAY_S",
    "MAX_LINK_COUNTER_ROBOTS",
    "Bernoulli",
    "Channel",
    "ChannelConfig",
    "DelayModel",
    "DistanceLoss",
    "GilbertElliott",
    "LinkFilter",
    "LossModel",
    "NoLoss",
    "merge_channel",
]

#: Per-link N×N int64 counters are kept up to this many robots (3 × 8 × N² bytes: 96 MB at
#: N = 2000); above it only per-sender and total counters are kept.
MAX_LINK_COUNTER_ROBOTS = 2000

#: The largest delay_s and jitter_s (s): a beacon an hour late is no beacon at all for a
#: controller running at ΔT_c ~ 0.1 s, and the bound keeps the delivery tick (delay / ΔT_c)
#: far inside int64 (a delay of 1e300 s overflowed it, and the beacon came the next tick).
MAX_DELAY_S = 3600.0

#: Partition filter: (sender id, candidate receiver ids (K,)) -> (K,) bool mask of open links.
LinkFilter = Callable[[int, NDArray[np.intp]], NDArray[np.bool_]]


def _real(field: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ValueError(f"{field}: expected a number, got {value!r}")
    out = float(value)
    if not math.isfinite(out):
        raise ValueError(f"{field}: must be finite, got {out}")
    return out


def _probability(field: str, value: object) -> float:
    out = _real(field, value)
    if not 0.0 <= out <= 1.0:
        raise ValueError(f"{field}: must be in [0, 1], got {out}")
    return out


@dataclass(frozen=True)
class NoLoss:
    """Every beacon in range is delivered."""

    name: ClassVar[str] = "none"

    def params(self) -> dict[str, float]:
        return {}


@dataclass(frozen=True)
class Bernoulli:
    """Each beacon in range is lost independently with probability p."""

    p: float
    name: ClassVar[str] = "bernoulli"

    def __post_init__(self) -> None:
        object.__setattr__(self, "p", _probability("p", self.p))

    def params(self) -> dict[str, float]:
        return {"p": self.p}


@dataclass(frozen=True)
class GilbertElliott:
    """Two-state (good/bad) Markov loss per directed link (i, j).

    Each link starts in the good state. On every transmission over the link the beacon is
    lost with probability loss_good or loss_bad according to the current state, then the
    state moves good→bad with probability p_gb or bad→good with probability p_bg.
    Stationary loss rate: (p_bg·loss_good + p_gb·loss_bad) / (p_gb + p_bg).
    """

    p_gb: float
    p_bg: float
    loss_good: float = 0.0
    loss_bad: float = 1.0
    name: ClassVar[str] = "gilbert_elliott"

    def __post_init__(self) -> None:
        for field in ("p_gb", "p_bg", "loss_good", "loss_bad"):
            object.__setattr__(self, field, _probability(field, getattr(self, field)))

    def params(self) -> dict[str, float]:
        return {
            "p_gb": self.p_gb,
            "p_bg": self.p_bg,
            "loss_good": self.loss_good,
            "loss_bad": self.loss_bad,
        }

    def stationary_loss(self) -> float:
        """Long-run loss rate of the chain (loss_good if the chain never leaves good)."""
        total = self.p_gb + self.p_bg
        if total == 0.0:
            return self.loss_good
        return (self.p_bg * self.loss_good + self.p_gb * self.loss_bad) / total


@dataclass(frozen=True)
class DistanceLoss:
    """Loss probability growing with distance: p(d) = p0 + (p1 − p0)·(d / l_i^R)^exponent.

    d is the sender–receiver distance (m) and l_i^R the sender's range (m); p(d) is clipped to
    [0, 1], so p0 is the loss next to the sender and p1 the loss at the edge of the range.
    """

    p0: float
    p1: float
    exponent: float = 2.0
    name: ClassVar[str] = "distance"

    def __post_init__(self) -> None:
        object.__setattr__(self, "p0", _probability("p0", self.p0))
        object.__setattr__(self, "p1", _probability("p1", self.p1))
        exponent = _real("exponent", self.exponent)
        if exponent <= 0.0:
            raise ValueError(f"exponent: must be > 0, got {exponent}")
        object.__setattr__(self, "exponent", exponent)

    def params(self) -> dict[str, float]:
        return {"p0": self.p0, "p1": self.p1, "exponent": self.exponent}

    def probability(
        self, dist: NDArray[np.float64], tx_range: float | NDArray[np.float64]
    ) -> NDArray[np.float64]:
        """p(d) for distances dist (m) from senders of range tx_range (m) > 0 (scalar or per d)."""
        frac = np.asarray(dist, dtype=np.float64) / tx_range
        return np.clip(self.p0 + (self.p1 - self.p0) * frac**self.exponent, 0.0, 1.0)


LossModel = NoLoss | Bernoulli | GilbertElliott | DistanceLoss

_LOSS_MODELS: dict[str, type[LossModel]] = {
    model.name: model for model in (NoLoss, Bernoulli, GilbertElliott, DistanceLoss)
}
_REQUIRED: dict[str, tuple[str, ...]] = {
    "none": (),
    "bernoulli": ("p",),
    "gilbert_elliott": ("p_gb", "p_bg"),
    "distance": ("p0", "p1"),
}
_OPTIONAL: dict[str, tuple[str, ...]] = {
    "none": (),
    "bernoulli": (),
    "gilbert_elliott": ("loss_good", "loss_bad"),
    "distance": ("exponent",),
}
_DELAY_KEYS = ("delay_s", "jitter_s")
#: every key a [channel] table may hold, whatever its model
_EVERY_KEY = frozenset(
    {"loss", *_DELAY_KEYS, *(k for m in _LOSS_MODELS for k in _REQUIRED[m] + _OPTIONAL[m])}
)


def loss_model_of(key: str) -> str | None:
    """The loss model whose parameter ``key`` is (``p_gb``: ``gilbert_elliott``), else None."""
    return next((m for m in sorted(_LOSS_MODELS) if key in _REQUIRED[m] + _OPTIONAL[m]), None)


def required_keys(model: object) -> tuple[str, ...] | None:
    """The parameters loss model ``model`` needs (None: no such model)."""
    return _REQUIRED.get(model) if isinstance(model, str) else None


@dataclass(frozen=True)
class DelayModel:
    """Delivery delay = fixed_s + U[0, jitter_s) seconds after the send time."""

    fixed_s: float = 0.0
    jitter_s: float = 0.0

    def __post_init__(self) -> None:
        for field, key in (("fixed_s", "delay_s"), ("jitter_s", "jitter_s")):
            label = field if field == key else f"{field} ({key})"
            value = _real(label, getattr(self, field))
            if value < 0.0:
                raise ValueError(f"{label}: must be >= 0, got {value}")
            if value > MAX_DELAY_S:
                raise ValueError(
                    f"{label}: must be <= {MAX_DELAY_S:g} s (MAX_DELAY_S, docs/parameters.md "
                    f'"Input bounds"), got {value:g}'
                )
            object.__setattr__(self, field, value)


@dataclass(frozen=True)
class ChannelConfig:
    """A loss model plus a delay model; the unit of configuration and of live changes."""

    loss: LossModel = NoLoss()
    delay: DelayModel = DelayModel()

    def __post_init__(self) -> None:
        if not isinstance(self.loss, NoLoss | Bernoulli | GilbertElliott | DistanceLoss):
            raise ValueError(f"loss: expected a loss model, got {self.loss!r}")
        if not isinstance(self.delay, DelayModel):
            raise ValueError(f"delay: expected a DelayModel, got {self.delay!r}")

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ChannelConfig:
        """Build from a TOML table / wire map, e.g. {"loss": "bernoulli", "p": 0.3, "delay_s": 0.0}.

        "loss" defaults to "none"; "delay_s" and "jitter_s" to 0. Unknown keys, unknown model
        names, missing parameters and out-of-range values raise ValueError naming the field.
        """
        if not isinstance(d, Mapping):
            raise ValueError(f"channel: expected a table, got {type(d).__name__}")
        name = d.get("loss", "none")
        if not isinstance(name, str) or name not in _LOSS_MODELS:
            raise ValueError(f"loss: unknown model {name!r}; known: {sorted(_LOSS_MODELS)}")
        allowed = {"loss", *_DELAY_KEYS, *_REQUIRED[name], *_OPTIONAL[name]}
        unknown = sorted(str(k) for k in d if k not in allowed)
        if unknown:
            # A key no model has comes first: a typo of "loss" ("los") leaves the model
            # "none", and the parameters meant for it are unknown too, but not the news.
            key = next((k for k in unknown if k not in _EVERY_KEY), unknown[0])
            owner = loss_model_of(key)
            if owner is not None:
                hint = f' (a key of {owner!r}: set loss = "{owner}" too)'
            else:
                near = difflib.get_close_matches(key, sorted(_EVERY_KEY), n=1)
                hint = f" (did you mean {near[0]!r}?)" if near else ""
            raise ValueError(f"{key}: unknown key for loss model {name!r}{hint}")
        for key in _REQUIRED[name]:
            if key not in d:
                raise ValueError(f"{key}: required by loss model {name!r}")
        params = {k: d[k] for k in (*_REQUIRED[name], *_OPTIONAL[name]) if k in d}
        loss = _LOSS_MODELS[name](**params)
        delay = DelayModel(fixed_s=d.get("delay_s", 0.0), jitter_s=d.get("jitter_s", 0.0))
        return cls(loss=loss, delay=delay)

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (str, float) that :meth:`from_dict` maps back to an equal config."""
        return {
            "loss": self.loss.name,
            **self.loss.params(),
            "delay_s": self.delay.fixed_s,
            "jitter_s": self.delay.jitter_s,
        }


def merge_channel(current: ChannelConfig | None, patch: object) -> dict[str, Any]:
    """The complete channel dict of `patch` over `current` (None: the default channel).

    A patch names what changes; keys it leaves out keep their values in `current`.
    Naming a loss model ("loss") replaces the whole loss model, its parameters taken from
    the patch with the model's defaults; leaving "loss" out changes only the parameters
    given (``{"p": 0.3}`` on a Bernoulli channel, ``{"delay_s": 0.1}`` on any). The delay
    and jitter are kept unless the patch gives them. Scenario channel changes and live
    injections both mean this (docs/world.md, "Channel changes").

    ValueError "channel.<field>: ..." if the patch is not a table or the result is not a
    valid channel (:meth:`ChannelConfig.from_dict`).
    """
    if isinstance(patch, ChannelConfig):
        patch = patch.to_dict()
    if not isinstance(patch, Mapping):
        raise ValueError(f"channel: expected a table, got {type(patch).__name__}")
    base = (current if current is not None else ChannelConfig()).to_dict()
    if "loss" in patch:
        base = {k: v for k, v in base.items() if k in _DELAY_KEYS}
    try:
        return ChannelConfig.from_dict({**base, **patch}).to_dict()
    except ValueError as exc:
        raise ValueError(f"channel.{exc}") from exc


class Channel:
    """The world-side radio: decides which robots hear a beacon, and when.

    Counters (int64): `sent` (N,) per sender; per directed link (sender row, receiver column)
    `in_range`, `lost` and `delivered` (N, N), with in_range = lost + delivered. A beacon
    towards a blacked-out or partitioned receiver (or from a blacked-out sender) is in range
    but lost; such losses are also counted separately in `lost_blocked`. For more than
    MAX_LINK_COUNTER_ROBOTS robots the per-link arrays are None (totals are still kept).
    """

    def __init__(self, config: ChannelConfig, n_robots: int, rng: np.random.Generator) -> None:
        if not isinstance(config, ChannelConfig):
            raise ValueError(f"config: expected a ChannelConfig, got {type(config).__name__}")
        if isinstance(n_robots, bool) or not isinstance(n_robots, int | np.integer):
            raise ValueError(f"n_robots: expected an int, got {n_robots!r}")
        if n_robots < 1:
            raise ValueError(f"n_robots: must be >= 1, got {n_robots}")
        if not isinstance(rng, np.random.Generator):
            raise ValueError(f"rng: expected a numpy.random.Generator, got {type(rng).__name__}")
        self._n = int(n_robots)
        self._rng = rng
        self._config = config
        self._sent = np.zeros(self._n, dtype=np.int64)
        self._link: dict[str, NDArray[np.int64]] | None = None
        if self._n <= MAX_LINK_COUNTER_ROBOTS:
            shape = (self._n, self._n)
            self._link = {
                "in_range": np.zeros(shape, dtype=np.int64),
                "lost": np.zeros(shape, dtype=np.int64),
                "delivered": np.zeros(shape, dtype=np.int64),
            }
        self._ge_bad: NDArray[np.bool_] | None = None  # allocated when a G–E model is active
        self._totals = {"sent": 0, "in_range": 0, "lost": 0, "lost_blocked": 0, "delivered": 0}

    # -- configuration -------------------------------------------------------------------

    @property
    def config(self) -> ChannelConfig:
        return self._config

    def set_config(self, config: ChannelConfig) -> None:
        """Switch loss/delay model (a ChannelChange event). Gilbert–Elliott states reset to
        good when the loss model changes; a change of the delay alone keeps them."""
        if not isinstance(config, ChannelConfig):
            raise ValueError(f"config: expected a ChannelConfig, got {type(config).__name__}")
        same_loss = config.loss == self._config.loss
        self._config = config
        if self._ge_bad is not None and not same_loss:
            self._ge_bad[:] = False

    # -- counters ------------------------------------------------------------------------

    @property
    def n_robots(self) -> int:
        return self._n

    @property
    def sent(self) -> NDArray[np.int64]:
        """(N,) beacons handed to the channel per sender (read-only view)."""
        return self._readonly(self._sent)

    @property
    def in_range(self) -> NDArray[np.int64] | None:
        """(N, N) beacons whose receiver was within the sender's range, or None for big N."""
        return None if self._link is None else self._readonly(self._link["in_range"])

    @property
    def lost(self) -> NDArray[np.int64] | None:
        """(N, N) in-range beacons dropped (loss model, blackout or partition)."""
        return None if self._link is None else self._readonly(self._link["lost"])

    @property
    def delivered(self) -> NDArray[np.int64] | None:
        """(N, N) beacons delivered."""
        return None if self._link is None else self._readonly(self._link["delivered"])

    def totals(self) -> dict[str, int]:
        """Totals: sent, in_range, lost (all causes), lost_blocked, delivered."""
        return dict(self._totals)

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready summary; observed_loss_rate = lost / in_range (None if nothing in range)."""
        t = self._totals
        return {
            "beacons_sent": t["sent"],
            "beacons_in_range": t["in_range"],
            "beacons_delivered": t["delivered"],
            "beacons_lost": t["lost"],
            "beacons_lost_blocked": t["lost_blocked"],
            "observed_loss_rate": (t["lost"] / t["in_range"]) if t["in_range"] else None,
        }

    @staticmethod
    def _readonly(arr: NDArray[np.int64]) -> NDArray[np.int64]:
        view = arr.view()
        view.flags.writeable = False
        return view

    # -- the channel ---------------------------------------------------------------------

    def transmit(
        self,
        sender: int,
        send_time: float,
        positions: NDArray[np.float64],
        tx_range: float,
        tree: cKDTree,
        blocked: NDArray[np.bool_] | None = None,
        link_ok: LinkFilter | None = None,
    ) -> list[tuple[int, float]]:
        """Send one beacon from `sender` at `send_time` (s); return [(receiver, delivery_time)].

        positions (N, 2) m are the true positions at send time and `tree` a cKDTree the caller
        built over them (once per tick). tx_range (m) is the sender's l^R. `blocked` (N,) bool
        marks dead radios (a blocked sender reaches nobody; a blocked receiver hears nothing);
        `link_ok(sender, receivers) -> mask` cuts links (partitions). The result is sorted by
        receiver id. Draw order per call: loss uniforms (one per in-range receiver, unless the
        model is NoLoss), Gilbert–Elliott transition uniforms (same count), then jitter
        uniforms (same count, only when jitter_s > 0).
        """
        sender_i = self._check_sender(sender)
        _real("send_time", send_time)
        r_tx = _real("tx_range", tx_range)
        if r_tx <= 0.0:
            raise ValueError(f"tx_range: must be > 0, got {r_tx}")
        _, receivers, times = self.transmit_many(
            [sender_i], send_time, positions, [r_tx], tree, blocked, link_ok
        )
        return list(zip(receivers.tolist(), times.tolist(), strict=True))

    def _checked_batch(
        self,
        senders: Sequence[int] | NDArray[np.integer],
        send_time: float,
        positions: NDArray[np.float64],
        tx_range: Sequence[float] | NDArray[np.float64],
        tree: cKDTree,
        blocked: NDArray[np.bool_] | None,
    ) -> tuple[NDArray[np.intp], float, NDArray[np.float64], NDArray[np.bool_] | None, NDArray]:
        """transmit_many's arguments checked: (sender ids, send time, ranges, blocked,
        the senders' positions); ValueError naming the first bad one."""
        items = senders.tolist() if isinstance(senders, np.ndarray) else list(senders)
        ids = [self._check_sender(s) for s in items]
        if len(set(ids)) != len(ids):
            raise ValueError("senders: ids must be distinct (one beacon per sender)")
        send = np.array(ids, dtype=np.intp)
        t_send = _real("send_time", send_time)
        r_tx = np.asarray(tx_range, dtype=np.float64).reshape(-1)
        if r_tx.shape != send.shape:
            raise ValueError(f"tx_range: expected {send.size} ranges, got {r_tx.size}")
        if not (np.isfinite(r_tx).all() and (r_tx > 0.0).all()):
            raise ValueError(f"tx_range: every range must be finite and > 0, got {r_tx}")
        if positions.shape != (self._n, 2):
            raise ValueError(f"positions: expected shape ({self._n}, 2), got {positions.shape}")
        if tree.n != self._n:
            raise ValueError(f"tree: built over {tree.n} points, expected {self._n}")
        if blocked is not None:
            blocked = np.asarray(blocked, dtype=np.bool_)
            if blocked.shape != (self._n,):
                raise ValueError(f"blocked: expected shape ({self._n},), got {blocked.shape}")
        origins = positions[send]
        finite = np.isfinite(origins).all(axis=1)
        if not finite.all():
            bad = int(send[np.argmin(finite)])
            raise ValueError(f"positions: sender {bad} has a non-finite position")
        return send, t_send, r_tx, blocked, origins

    def transmit_many(
        self,
        senders: Sequence[int] | NDArray[np.integer],
        send_time: float,
        positions: NDArray[np.float64],
        tx_range: Sequence[float] | NDArray[np.float64],
        tree: cKDTree,
        blocked: NDArray[np.bool_] | None = None,
        link_ok: LinkFilter | None = None,
    ) -> tuple[NDArray[np.intp], NDArray[np.intp], NDArray[np.float64]]:
        """One beacon from each of `senders` (S distinct ids) at `send_time` (s), in one pass.

        Exactly as if :meth:`transmit` were called for each sender in the given order, with
        tx_range[s] (m) the range of senders[s]: the same counters, Gilbert–Elliott states
        and random draws (all the uniforms those calls would draw, drawn at once and laid out
        call after call). The world sends a tick's beacons this way: one call per beacon
        cost more in argument checks and small numpy operations than the channel's work.
        Returns (sender, receiver, delivery time (s)), arrays (D,) in the order the calls
        would have returned them: senders in the given order, each one's receivers by id.
        """
        send, t_send, r_tx, blocked, origins = self._checked_batch(
            senders, send_time, positions, tx_range, tree, blocked
        )
        self._sent[send] += 1
        self._totals["sent"] += int(send.size)
        nobody = (np.zeros(0, np.intp), np.zeros(0, np.intp), np.zeros(0, np.float64))
        if send.size == 0:
            return nobody

        cand, dist, call, src = _in_range(send, origins, r_tx, positions, tree)
        k = cand.size
        if k == 0:
            return nobody
        per_call = np.bincount(call, minlength=send.size)  # in-range receivers of each call
        open_link = _open_links(send, cand, src, per_call, blocked, link_ok)

        # Call j draws its uniforms in blocks of per_call[j]: loss, G–E transitions, jitter
        # (each only when the model uses it). With `blocks` of them per call, call j's draws
        # start at blocks * (its first row), and row r's draw in block b is at that start
        # + b * count + (r − first).
        loss = self._config.loss
        delay = self._config.delay
        blocks = (
            int(not isinstance(loss, NoLoss))
            + int(isinstance(loss, GilbertElliott))
            + int(delay.jitter_s > 0.0)
        )
        if blocks:
            u = self._rng.random(blocks * k)
            first = np.concatenate(([0], np.cumsum(per_call)[:-1]))[call]  # its call's 1st row
            count = per_call[call]
            slot = np.arange(k) + (blocks - 1) * first
            delivered = open_link & ~self._draw_loss(
                src, cand, dist, r_tx[call], open_link, u, slot, count
            )
        else:
            delivered = open_link
        receivers = cand[delivered]
        n_delivered = receivers.size
        self._totals["in_range"] += k
        self._totals["delivered"] += n_delivered
        self._totals["lost"] += k - n_delivered
        self._totals["lost_blocked"] += k - int(np.count_nonzero(open_link))
        if self._link is not None:
            # Flat link index; (sender, receiver) pairs are distinct, so += counts each once.
            link = src * self._n + cand
            self._link["in_range"].reshape(-1)[link] += 1
            self._link["delivered"].reshape(-1)[link[delivered]] += 1
            if n_delivered < k:
                self._link["lost"].reshape(-1)[link[~delivered]] += 1

        t_fixed = t_send + delay.fixed_s
        if delay.jitter_s > 0.0:
            jitter = u[slot + (blocks - 1) * count]
            times = t_fixed + jitter[delivered] * delay.jitter_s
        else:
            times = np.full(n_delivered, t_fixed)
        return src[delivered], receivers, times

    def _check_sender(self, sender: int) -> int:
        if isinstance(sender, bool) or not isinstance(sender, int | np.integer):
            raise ValueError(f"sender: expected an int id, got {sender!r}")
        if not 0 <= sender < self._n:
            raise ValueError(f"sender: id {sender} outside [0, {self._n})")
        return int(sender)

    def _draw_loss(
        self,
        sender: NDArray[np.intp],
        cand: NDArray[np.intp],
        dist: NDArray[np.float64],
        tx_range: NDArray[np.float64],
        open_link: NDArray[np.bool_],
        u: NDArray[np.float64],
        slot: NDArray[np.intp],
        count: NDArray[np.intp],
    ) -> NDArray[np.bool_]:
        """(K,) True where the loss model drops the beacon; advances G–E states on open links.

        Row r is the link sender[r] → cand[r]; its loss uniform is u[slot[r]] and its G–E
        transition uniform u[slot[r] + count[r]] (see :meth:`transmit_many`).
        """
        loss = self._config.loss
        k = cand.size
        if isinstance(loss, NoLoss):
            return np.zeros(k, dtype=np.bool_)
        draw = u[slot]
        if isinstance(loss, Bernoulli):
            return draw < loss.p
        if isinstance(loss, DistanceLoss):
            return draw < loss.probability(dist, tx_range)
        if self._ge_bad is None:
            self._ge_bad = np.zeros((self._n, self._n), dtype=np.bool_)
        bad = self._ge_bad[sender, cand]
        lost = draw < np.where(bad, loss.loss_bad, loss.loss_good)
        flip = (u[slot + count] < np.where(bad, loss.p_bg, loss.p_gb)) & open_link
        self._ge_bad[sender, cand] = bad ^ flip
        return lost


def _in_range(
    send: NDArray[np.intp],
    origins: NDArray[np.float64],
    r_tx: NDArray[np.float64],
    positions: NDArray[np.float64],
    tree: cKDTree,
) -> tuple[NDArray[np.intp], NDArray[np.float64], NDArray[np.intp], NDArray[np.intp]]:
    """Every (receiver, distance, call, sender) in range of a call's sender, calls in
    order, each one's receivers by id. The tree answers with a tiny margin; the exact
    test ``dist <= range`` is the definition."""
    near = tree.query_ball_point(origins, r_tx * (1.0 + 1e-9) + 1e-12, return_sorted=True)
    sizes = np.fromiter((len(c) for c in near), dtype=np.intp, count=send.size)
    cand = np.fromiter(itertools.chain.from_iterable(near), dtype=np.intp, count=int(sizes.sum()))
    call = np.repeat(np.arange(send.size), sizes)  # which call each candidate belongs to
    src = send[call]
    diff = positions[cand] - positions[src]
    dist = np.hypot(diff[:, 0], diff[:, 1])
    keep = (dist <= r_tx[call]) & (cand != src)
    return cand[keep], dist[keep], call[keep], src[keep]


def _open_links(
    send: NDArray[np.intp],
    cand: NDArray[np.intp],
    src: NDArray[np.intp],
    per_call: NDArray[np.intp],
    blocked: NDArray[np.bool_] | None,
    link_ok: LinkFilter | None,
) -> NDArray[np.bool_]:
    """Which in-range links neither a blocked end nor the link filter closes."""
    if blocked is None:
        open_link = np.ones(cand.size, dtype=np.bool_)
    else:
        open_link = ~(blocked[cand] | blocked[src])
    if link_ok is not None:
        lo = 0
        for s, c in zip(send.tolist(), per_call.tolist(), strict=True):
            if c == 0:
                continue  # a call without receivers returns before the filter
            mask = np.asarray(link_ok(s, cand[lo : lo + c]), dtype=np.bool_)
            if mask.shape != (c,):
                raise ValueError(f"link_ok: returned shape {mask.shape}, expected ({c},)")
            open_link[lo : lo + c] &= mask
            lo += c
    return open_link
