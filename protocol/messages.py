"""Wire messages of lmst-swarm (SPEC §5) and their validating msgpack codec.

Every message is a frozen dataclass that validates (and normalises) its fields in
``__post_init__``; a message object that exists is therefore always valid, whether it
was built in code or decoded from the wire. On the wire a message is a msgpack map
whose keys are the field names plus ``v`` (:data:`SCHEMA_VERSION`). Nested messages
(the beacons of an :class:`RxBatch`, the objects of a :class:`State`) are maps without
``v``: the version of the outer message governs.

Conventions: positions in m, velocities in m/s, accelerations in m/s², all in the
navigation frame (x east, y north); 2-vectors are ``tuple[float, float]``; times are s
since the start of the run (sim or wall clock), never negative; ids are ints >= 0.
Floats travel as msgpack float64, so a round trip is bit-exact.

:func:`decode` raises :class:`DecodeError` (a :class:`ValueError`) with a short
machine-readable ``reason`` such as ``"missing_field:pos"`` and never any other
exception for any payload. :func:`decode_or_count` is the form runtimes use: it drops,
counts and logs (rate-limited) a bad message and returns ``None``.

This module imports neither zenoh nor asyncio.
"""

from __future__ import annotations

import logging
import math
import numbers
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar, Final, TypeVar

import msgpack

__all__ = [
    "MAX_BEACONS",
    "MAX_CHANNEL_ENTRIES",
    "MAX_LMST",
    "MAX_PAYLOAD_BYTES",
    "MAX_SENSED",
    "SCHEMA_VERSION",
    "BadMessageCounter",
    "Beacon",
    "ChannelChange",
    "Clock",
    "Command",
    "DecodeError",
    "Done",
    "Message",
    "MessageError",
    "Progress",
    "Ready",
    "RxBatch",
    "Sensed",
    "Shutdown",
    "State",
    "decode",
    "decode_or_count",
    "encode",
]

SCHEMA_VERSION: Final = 1
MAX_PAYLOAD_BYTES: Final = 1 << 20  # 1 MiB, checked before unpacking
MAX_LMST: Final = 64  # logical neighbours listed in a beacon or command
MAX_BEACONS: Final = 4096  # beacons in one RxBatch
MAX_SENSED: Final = 4096  # sensed objects in one State
MAX_CHANNEL_ENTRIES: Final = 32  # entries of a ChannelChange model description
MAX_STATUS_CHARS: Final = 64
MAX_TEXT_CHARS: Final = 1024  # Shutdown/Done reasons, ChannelChange string values
MAX_PATH_CHARS: Final = 4096
MAX_KEY_CHARS: Final = 64  # ChannelChange keys
MAX_INT: Final = (1 << 63) - 1  # any int field; keeps every message encodable
GAIN_MAX: Final = 1.0 + 1e-6  # Command.gain = Σ b_ij <= 1, with solver tolerance

ROBOT: Final = "robot"
OBSTACLE: Final = "obstacle"
SENSED_KINDS: Final = frozenset({ROBOT, OBSTACLE})
ROLES: Final = frozenset({"world", "agent", "launcher"})

Vec2 = tuple[float, float]
ChannelValue = int | float | str | bool

_UNPACK_OPTIONS: Final[dict[str, Any]] = {
    "raw": False,
    "use_list": False,
    "strict_map_key": True,
    "max_str_len": MAX_PATH_CHARS * 4,  # UTF-8 bytes
    "max_bin_len": 1024,
    # Twice the field limits, so that a slightly long list is reported as too_long:<field>.
    "max_array_len": 2 * max(MAX_BEACONS, MAX_SENSED),
    "max_map_len": 64,
    "max_ext_len": 0,
}


class MessageError(ValueError):
    """A message field is invalid. ``reason`` is machine-readable, e.g. ``bad_type:id``."""

    def __init__(self, reason: str, detail: str = "") -> None:
        self.reason = reason
        self.detail = detail
        super().__init__(f"{reason}: {detail}" if detail else reason)


class DecodeError(MessageError):
    """A payload could not be decoded into the expected message (dropped and counted)."""


# --------------------------------------------------------------------------- fields
# Each checker returns the normalised value or raises MessageError naming the field.
# Fast paths test exact builtin types; numpy scalars and arrays take the slow path.


def _int(value: object, name: str, low: int = 0) -> int:
    if type(value) is int:
        result = value
    elif isinstance(value, numbers.Integral) and not isinstance(value, bool):
        result = int(value)
    else:
        raise MessageError(f"bad_type:{name}", f"expected int, got {type(value).__name__}")
    if result < low or result > MAX_INT:
        raise MessageError(f"out_of_range:{name}", f"{result} not in [{low}, {MAX_INT}]")
    return result


def _float(value: object, name: str) -> float:
    if type(value) is float:
        result = value
    elif isinstance(value, numbers.Real) and not isinstance(value, bool):
        result = float(value)
    else:
        raise MessageError(f"bad_type:{name}", f"expected float, got {type(value).__name__}")
    if not math.isfinite(result):
        raise MessageError(f"non_finite:{name}", repr(result))
    return result


def _nonneg(value: object, name: str) -> float:
    result = _float(value, name)
    if result < 0.0:
        raise MessageError(f"out_of_range:{name}", f"{result} < 0")
    return result


def _positive(value: object, name: str) -> float:
    result = _float(value, name)
    if result <= 0.0:
        raise MessageError(f"out_of_range:{name}", f"{result} <= 0")
    return result


def _bool(value: object, name: str) -> bool:
    if type(value) is bool:
        return value
    raise MessageError(f"bad_type:{name}", f"expected bool, got {type(value).__name__}")


def _str(value: object, name: str, max_chars: int) -> str:
    if type(value) is not str:
        raise MessageError(f"bad_type:{name}", f"expected str, got {type(value).__name__}")
    if len(value) > max_chars:
        raise MessageError(f"too_long:{name}", f"{len(value)} > {max_chars} chars")
    return value


def _vec2(value: object, name: str) -> Vec2:
    if type(value) is tuple or type(value) is list:
        items: Any = value
    elif isinstance(value, str | bytes | bytearray | Mapping) or not hasattr(value, "__len__"):
        raise MessageError(f"bad_type:{name}", f"expected 2-vector, got {type(value).__name__}")
    else:
        items = value  # e.g. a numpy array of shape (2,)
    if len(items) != 2:
        raise MessageError(f"bad_shape:{name}", f"expected 2 components, got {len(items)}")
    x, y = items[0], items[1]
    if type(x) is not float or type(y) is not float:
        x, y = _float(x, name), _float(y, name)
    if not (math.isfinite(x) and math.isfinite(y)):
        raise MessageError(f"non_finite:{name}", f"({x!r}, {y!r})")
    if type(value) is tuple and value[0] is x and value[1] is y:
        return value
    return (x, y)


def _sequence(value: object, name: str, max_len: int) -> tuple[Any, ...]:
    if type(value) is tuple:
        items: tuple[Any, ...] = value
    elif isinstance(value, str | bytes | bytearray | Mapping) or not isinstance(value, Iterable):
        raise MessageError(f"bad_type:{name}", f"expected array, got {type(value).__name__}")
    else:
        items = tuple(value)
    if len(items) > max_len:
        raise MessageError(f"too_long:{name}", f"{len(items)} > {max_len} items")
    return items


def _neighbour_ids(value: object, name: str, own_id: int) -> tuple[int, ...]:
    """Sorted unique neighbour ids, at most MAX_LMST, never the robot's own id."""
    raw = _sequence(value, name, MAX_LMST)
    ids = tuple(sorted(_int(item, name) for item in raw))
    if len(set(ids)) != len(ids):
        raise MessageError(f"bad_value:{name}", "duplicate ids")
    if own_id in ids:
        raise MessageError(f"bad_value:{name}", f"contains own id {own_id}")
    return ids


def _set(obj: object, name: str, old: object, new: object) -> None:
    if new is not old:
        object.__setattr__(obj, name, new)


def _get(wire: Mapping[str, Any], name: str) -> Any:
    try:
        return wire[name]
    except KeyError:
        raise MessageError(f"missing_field:{name}") from None


def _nested_map(value: object, name: str) -> Mapping[str, Any]:
    if type(value) is not dict:
        raise MessageError(f"bad_type:{name}", f"expected map, got {type(value).__name__}")
    return value


# ------------------------------------------------------------------------- messages


class Message:
    """Base class of all wire messages: ``to_wire``/``from_wire`` map to msgpack maps."""

    __slots__ = ()
    _fields: ClassVar[tuple[str, ...]] = ()

    def to_wire(self) -> dict[str, Any]:
        """The msgpack map of this message, without ``v``."""
        return {name: getattr(self, name) for name in self._fields}

    @classmethod
    def from_wire(cls, wire: Mapping[str, Any]) -> Any:
        """Build (and so validate) a message from a map; unknown keys are ignored."""
        return cls(*[_get(wire, name) for name in cls._fields])


@dataclass(frozen=True, slots=True)
class Beacon(Message):
    """Hello beacon of robot ``id`` (key tx/<id>): its state and limits at time ``t``.

    pos (m) and vel (m/s) in the navigation frame; range = l^R (m) > 0; radius = s_i (m)
    > 0; v_max (m/s) > 0; a_max (m/s²) > 0; seq >= 0 counts the robot's beacons;
    lmst = ids of its logical neighbours (normalised to a sorted tuple; unique, at most
    :data:`MAX_LMST`, never ``id``).
    """

    id: int
    seq: int
    t: float
    pos: Vec2
    vel: Vec2
    range: float
    radius: float
    v_max: float
    a_max: float
    lmst: tuple[int, ...] = ()
    _fields: ClassVar[tuple[str, ...]] = (
        "id", "seq", "t", "pos", "vel", "range", "radius", "v_max", "a_max", "lmst",
    )  # fmt: skip

    def __post_init__(self) -> None:
        own = _int(self.id, "id")
        _set(self, "id", self.id, own)
        _set(self, "seq", self.seq, _int(self.seq, "seq"))
        _set(self, "t", self.t, _nonneg(self.t, "t"))
        _set(self, "pos", self.pos, _vec2(self.pos, "pos"))
        _set(self, "vel", self.vel, _vec2(self.vel, "vel"))
        _set(self, "range", self.range, _positive(self.range, "range"))
        _set(self, "radius", self.radius, _positive(self.radius, "radius"))
        _set(self, "v_max", self.v_max, _positive(self.v_max, "v_max"))
        _set(self, "a_max", self.a_max, _positive(self.a_max, "a_max"))
        _set(self, "lmst", self.lmst, _neighbour_ids(self.lmst, "lmst", own))


@dataclass(frozen=True, slots=True)
class RxBatch(Message):
    """Beacons the channel delivers to robot ``id`` at tick ``k`` / time ``t`` (key rx/<id>).

    At most :data:`MAX_BEACONS`; none of them is robot ``id``'s own beacon.
    """

    id: int
    k: int
    t: float
    beacons: tuple[Beacon, ...] = ()
    _fields: ClassVar[tuple[str, ...]] = ("id", "k", "t", "beacons")

    def __post_init__(self) -> None:
        own = _int(self.id, "id")
        _set(self, "id", self.id, own)
        _set(self, "k", self.k, _int(self.k, "k"))
        _set(self, "t", self.t, _nonneg(self.t, "t"))
        beacons = _sequence(self.beacons, "beacons", MAX_BEACONS)
        for beacon in beacons:
            if not isinstance(beacon, Beacon):
                raise MessageError("bad_type:beacons", f"item is {type(beacon).__name__}")
            if beacon.id == own:
                raise MessageError("bad_value:beacons", f"own beacon of robot {own}")
        _set(self, "beacons", self.beacons, beacons)

    def to_wire(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "k": self.k,
            "t": self.t,
            "beacons": [beacon.to_wire() for beacon in self.beacons],
        }

    @classmethod
    def from_wire(cls, wire: Mapping[str, Any]) -> RxBatch:
        robot_id, k, t, raw = (_get(wire, name) for name in cls._fields)
        raw = _sequence(raw, "beacons", MAX_BEACONS)
        beacons = tuple(Beacon.from_wire(_nested_map(item, "beacons")) for item in raw)
        return cls(robot_id, k, t, beacons)


@dataclass(frozen=True, slots=True)
class Sensed(Message):
    """An object robot sensors see within l^s: a robot or an obstacle.

    pos (m), vel (m/s) in the navigation frame (true values, as the world senses them);
    radius (m) > 0; kind is ``"robot"`` or ``"obstacle"``.
    """

    id: int
    kind: str
    pos: Vec2
    vel: Vec2
    radius: float
    _fields: ClassVar[tuple[str, ...]] = ("id", "kind", "pos", "vel", "radius")

    def __post_init__(self) -> None:
        _set(self, "id", self.id, _int(self.id, "id"))
        kind = _str(self.kind, "kind", 16)
        if kind not in SENSED_KINDS:
            raise MessageError("bad_value:kind", f"{kind!r} not in {sorted(SENSED_KINDS)}")
        _set(self, "pos", self.pos, _vec2(self.pos, "pos"))
        _set(self, "vel", self.vel, _vec2(self.vel, "vel"))
        _set(self, "radius", self.radius, _positive(self.radius, "radius"))


def _plain_vec2(v: object) -> bool:
    """A wire 2-vector of two finite floats (the common case the fast paths accept)."""
    return (
        (type(v) is tuple or type(v) is list)
        and len(v) == 2
        and type(v[0]) is float
        and type(v[1]) is float
        and math.isfinite(v[0])
        and math.isfinite(v[1])
    )


def _sensed_from_wire_fast(wire: Mapping[str, Any]) -> Sensed:
    """Decode one sensed object: a tight check of the common, well-formed case.

    A State carries tens of these per robot per tick, so the generic dataclass path
    dominated the agents' decoding time. Anything unusual (ints for floats, a missing
    or odd field) goes through the generic path, which gives the precise error.
    """
    i = wire.get("id")
    kind = wire.get("kind")
    pos = wire.get("pos")
    vel = wire.get("vel")
    radius = wire.get("radius")
    if (
        type(i) is int
        and 0 <= i <= MAX_INT
        and kind in SENSED_KINDS
        and _plain_vec2(pos)
        and _plain_vec2(vel)
        and type(radius) is float
        and math.isfinite(radius)
        and radius > 0.0
    ):
        obj = object.__new__(Sensed)
        put = object.__setattr__
        put(obj, "id", i)
        put(obj, "kind", kind)
        put(obj, "pos", pos if type(pos) is tuple else (pos[0], pos[1]))  # type: ignore[index]
        put(obj, "vel", vel if type(vel) is tuple else (vel[0], vel[1]))  # type: ignore[index]
        put(obj, "radius", radius)
        return obj
    result: Sensed = Sensed.from_wire(wire)
    return result


@dataclass(frozen=True, slots=True)
class State(Message):
    """World → robot ``id`` at tick ``k`` / time ``t`` (key state/<id>).

    Own odometry pos (m) and vel (m/s), navigation frame, and the objects sensed
    within l^s (at most :data:`MAX_SENSED`; never the robot itself).
    """

    id: int
    k: int
    t: float
    pos: Vec2
    vel: Vec2
    sensed: tuple[Sensed, ...] = ()
    _fields: ClassVar[tuple[str, ...]] = ("id", "k", "t", "pos", "vel", "sensed")

    def __post_init__(self) -> None:
        own = _int(self.id, "id")
        _set(self, "id", self.id, own)
        _set(self, "k", self.k, _int(self.k, "k"))
        _set(self, "t", self.t, _nonneg(self.t, "t"))
        _set(self, "pos", self.pos, _vec2(self.pos, "pos"))
        _set(self, "vel", self.vel, _vec2(self.vel, "vel"))
        sensed = _sequence(self.sensed, "sensed", MAX_SENSED)
        for item in sensed:
            if not isinstance(item, Sensed):
                raise MessageError("bad_type:sensed", f"item is {type(item).__name__}")
            if item.kind == ROBOT and item.id == own:
                raise MessageError("bad_value:sensed", f"robot {own} senses itself")
        _set(self, "sensed", self.sensed, sensed)

    def to_wire(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "k": self.k,
            "t": self.t,
            "pos": self.pos,
            "vel": self.vel,
            "sensed": [item.to_wire() for item in self.sensed],
        }

    @classmethod
    def from_wire(cls, wire: Mapping[str, Any]) -> State:
        robot_id, k, t, pos, vel, raw = (_get(wire, name) for name in cls._fields)
        raw = _sequence(raw, "sensed", MAX_SENSED)
        sensed = tuple(_sensed_from_wire_fast(_nested_map(item, "sensed")) for item in raw)
        return cls(robot_id, k, t, pos, vel, sensed)


@dataclass(frozen=True, slots=True)
class Command(Message):
    """Robot ``id`` → world: acceleration ``u`` (m/s², navigation frame) for tick ``k``.

    beacon_seq: seq of the beacon sent on tick k, or -1; lmst: current logical
    neighbour ids (metrics); tx_radius (m) >= 0: distance to the farthest logical
    neighbour; solve_ms >= 0 (0 when no program was solved); slack_active: the
    safety slack was non-zero; status: short solver/controller status (<= 64 chars);
    gain = Σ b_ij in [0, 1 + 1e-6]; net_change: eq. 15 estimate of Δn_i.
    """

    id: int
    k: int
    u: Vec2
    beacon_seq: int = -1
    lmst: tuple[int, ...] = ()
    tx_radius: float = 0.0
    solve_ms: float = 0.0
    slack_active: bool = False
    status: str = "ok"
    gain: float = 0.0
    net_change: float = 0.0
    _fields: ClassVar[tuple[str, ...]] = (
        "id", "k", "u", "beacon_seq", "lmst", "tx_radius", "solve_ms",
        "slack_active", "status", "gain", "net_change",
    )  # fmt: skip

    def __post_init__(self) -> None:
        own = _int(self.id, "id")
        _set(self, "id", self.id, own)
        _set(self, "k", self.k, _int(self.k, "k"))
        _set(self, "u", self.u, _vec2(self.u, "u"))
        _set(self, "beacon_seq", self.beacon_seq, _int(self.beacon_seq, "beacon_seq", low=-1))
        _set(self, "lmst", self.lmst, _neighbour_ids(self.lmst, "lmst", own))
        _set(self, "tx_radius", self.tx_radius, _nonneg(self.tx_radius, "tx_radius"))
        _set(self, "solve_ms", self.solve_ms, _nonneg(self.solve_ms, "solve_ms"))
        _set(self, "slack_active", self.slack_active, _bool(self.slack_active, "slack_active"))
        _set(self, "status", self.status, _str(self.status, "status", MAX_STATUS_CHARS))
        gain = _nonneg(self.gain, "gain")
        if gain > GAIN_MAX:
            raise MessageError("out_of_range:gain", f"{gain} > {GAIN_MAX}")
        _set(self, "gain", self.gain, gain)
        _set(self, "net_change", self.net_change, _float(self.net_change, "net_change"))


@dataclass(frozen=True, slots=True)
class Clock(Message):
    """World → all (key clock): tick ``k`` starts at time ``t`` (s); step ``dt`` (s) > 0."""

    k: int
    t: float
    dt: float
    _fields: ClassVar[tuple[str, ...]] = ("k", "t", "dt")

    def __post_init__(self) -> None:
        _set(self, "k", self.k, _int(self.k, "k"))
        _set(self, "t", self.t, _nonneg(self.t, "t"))
        _set(self, "dt", self.dt, _positive(self.dt, "dt"))


@dataclass(frozen=True, slots=True)
class Ready(Message):
    """Control (ctl/ready): process ``role`` (world, agent, launcher) number ``id`` is ready."""

    role: str
    id: int
    _fields: ClassVar[tuple[str, ...]] = ("role", "id")

    def __post_init__(self) -> None:
        role = _str(self.role, "role", 16)
        if role not in ROLES:
            raise MessageError("bad_value:role", f"{role!r} not in {sorted(ROLES)}")
        _set(self, "id", self.id, _int(self.id, "id"))


@dataclass(frozen=True, slots=True)
class Shutdown(Message):
    """Control (ctl/shutdown): every process stops; ``reason`` is for the log."""

    reason: str
    _fields: ClassVar[tuple[str, ...]] = ("reason",)

    def __post_init__(self) -> None:
        _str(self.reason, "reason", MAX_TEXT_CHARS)


@dataclass(frozen=True, slots=True)
class ChannelChange(Message):
    """Control (ctl/channel): switch the channel's loss/delay model at time ``t`` (s).

    ``channel`` describes the model as a flat map str -> int | float | str | bool
    (at most :data:`MAX_CHANNEL_ENTRIES` entries; keys <= 64 chars, floats finite).
    Its meaning belongs to the world's channel module; the protocol checks only shape.
    """

    t: float
    channel: dict[str, ChannelValue] = field(default_factory=dict)
    _fields: ClassVar[tuple[str, ...]] = ("t", "channel")

    def __post_init__(self) -> None:
        _set(self, "t", self.t, _nonneg(self.t, "t"))
        if not isinstance(self.channel, Mapping):
            kind = type(self.channel).__name__
            raise MessageError("bad_type:channel", f"expected map, got {kind}")
        if len(self.channel) > MAX_CHANNEL_ENTRIES:
            raise MessageError(
                "too_long:channel", f"{len(self.channel)} > {MAX_CHANNEL_ENTRIES} entries"
            )
        clean: dict[str, ChannelValue] = {}
        for key, value in self.channel.items():
            _str(key, "channel", MAX_KEY_CHARS)
            if type(value) is bool:
                clean[key] = value
            elif type(value) is str:
                clean[key] = _str(value, "channel", MAX_TEXT_CHARS)
            elif isinstance(value, numbers.Integral):
                clean[key] = _int(value, "channel", low=-MAX_INT)
            else:
                clean[key] = _float(value, "channel")
        object.__setattr__(self, "channel", clean)


@dataclass(frozen=True, slots=True)
class Progress(Message):
    """Control (ctl/progress): the world reached tick ``k`` / time ``t`` of ``total_k``."""

    k: int
    t: float
    total_k: int
    _fields: ClassVar[tuple[str, ...]] = ("k", "t", "total_k")

    def __post_init__(self) -> None:
        _set(self, "k", self.k, _int(self.k, "k"))
        _set(self, "t", self.t, _nonneg(self.t, "t"))
        _set(self, "total_k", self.total_k, _int(self.total_k, "total_k"))


@dataclass(frozen=True, slots=True)
class Done(Message):
    """Control (ctl/done): the run ended (``ok`` or not, why) and wrote ``out_dir``."""

    ok: bool
    reason: str
    out_dir: str
    _fields: ClassVar[tuple[str, ...]] = ("ok", "reason", "out_dir")

    def __post_init__(self) -> None:
        _bool(self.ok, "ok")
        _str(self.reason, "reason", MAX_TEXT_CHARS)
        _str(self.out_dir, "out_dir", MAX_PATH_CHARS)


# ---------------------------------------------------------------------------- codec

M = TypeVar("M", bound=Message)

_TOP_LEVEL: Final = frozenset(
    {Beacon, RxBatch, Sensed, State, Command, Clock, Ready, Shutdown, ChannelChange, Progress, Done}
)


def encode(msg: Message) -> bytes:
    """The msgpack payload of ``msg`` (a map with ``v`` = :data:`SCHEMA_VERSION`)."""
    if type(msg) not in _TOP_LEVEL:
        raise TypeError(f"not a wire message: {type(msg).__name__}")
    wire = msg.to_wire()
    wire["v"] = SCHEMA_VERSION
    packed: bytes = msgpack.packb(wire, use_bin_type=True)
    return packed


def encode_state_arrays(
    robot_id: int,
    k: int,
    t: float,
    pos: Any,
    vel: Any,
    sensed_ids: Any,
    sensed_kinds: Any,
    sensed_pos: Any,
    sensed_vel: Any,
    sensed_radius: Any,
) -> bytes:
    """The bytes of ``encode(State(...))``, built straight from the world's arrays.

    The world sends every robot its odometry and tens of sensed objects every tick;
    building and validating a :class:`Sensed` per object there costs more than the
    physics. This producer-side fast path skips the objects (its input is the world's
    own finite arrays) and yields byte-identical payloads (tested); receivers still
    decode and validate everything.
    """
    ids = [int(x) for x in sensed_ids]
    kinds = [str(x) for x in sensed_kinds]
    p = sensed_pos.tolist() if hasattr(sensed_pos, "tolist") else list(sensed_pos)
    v = sensed_vel.tolist() if hasattr(sensed_vel, "tolist") else list(sensed_vel)
    r = sensed_radius.tolist() if hasattr(sensed_radius, "tolist") else list(sensed_radius)
    wire = {
        "id": int(robot_id),
        "k": int(k),
        "t": float(t),
        "pos": [float(pos[0]), float(pos[1])],
        "vel": [float(vel[0]), float(vel[1])],
        "sensed": [
            {"id": ids[m], "kind": kinds[m], "pos": p[m], "vel": v[m], "radius": r[m]}
            for m in range(len(ids))
        ],
        "v": SCHEMA_VERSION,
    }
    packed: bytes = msgpack.packb(wire, use_bin_type=True)
    return packed


def decode(payload: bytes, expected: type[M]) -> M:
    """Decode and validate a payload as a message of type ``expected``.

    Raises :class:`DecodeError` (and only that) for anything but a valid message:
    oversized payload (``too_large``), malformed msgpack (``malformed_msgpack``,
    ``too_deep``, ``too_long``, ``unsupported_ext``), a non-map (``not_a_map``), a
    missing or wrong ``v`` (``missing_field:v``, ``bad_version``), or any invalid
    field (``missing_field:F``, ``bad_type:F``, ``bad_shape:F``, ``non_finite:F``,
    ``out_of_range:F``, ``too_long:F``, ``bad_value:F``). Unknown keys are ignored.
    """
    if expected not in _TOP_LEVEL:
        raise TypeError(f"not a wire message type: {expected!r}")
    if not isinstance(payload, bytes | bytearray | memoryview):
        raise DecodeError("bad_type:payload", f"expected bytes, got {type(payload).__name__}")
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise DecodeError("too_large", f"{len(payload)} bytes > {MAX_PAYLOAD_BYTES}")
    try:
        wire = msgpack.unpackb(payload, **_UNPACK_OPTIONS)
    except msgpack.StackError:
        raise DecodeError("too_deep", "nesting too deep") from None
    except (ValueError, TypeError, msgpack.UnpackException) as exc:
        # ValueError covers ExtraData, FormatError, incomplete input, bad UTF-8 and the
        # max_*_len limits; TypeError covers unhashable map keys.
        text = str(exc)
        if "max_ext_len" in text:
            raise DecodeError("unsupported_ext", "msgpack extension types are not used") from None
        if "exceeds max" in text:
            raise DecodeError("too_long", text) from None
        raise DecodeError("malformed_msgpack", type(exc).__name__) from None
    if type(wire) is not dict:
        raise DecodeError("not_a_map", f"top level is {type(wire).__name__}")
    version = wire.get("v")
    if version is None:
        raise DecodeError("missing_field:v")
    if type(version) is not int or version != SCHEMA_VERSION:
        raise DecodeError(
            "bad_version", f"schema version {version!r} not supported (expected {SCHEMA_VERSION})"
        )
    try:
        message: M = expected.from_wire(wire)
        return message
    except DecodeError:
        raise
    except MessageError as exc:
        raise DecodeError(exc.reason, exc.detail) from None


# ------------------------------------------------------------------ bad-message drops


class BadMessageCounter:
    """Counts dropped messages by reason and rate-limits their log lines.

    ``log_interval_s``: at most one log line per reason per interval (the first drop of
    a reason is always logged). ``clock`` returns seconds (monotonic); injectable so
    tests need no sleeps.
    """

    def __init__(
        self, log_interval_s: float = 10.0, clock: Callable[[], float] = time.monotonic
    ) -> None:
        if not (math.isfinite(log_interval_s) and log_interval_s >= 0.0):
            raise ValueError(f"log_interval_s must be finite and >= 0, got {log_interval_s!r}")
        self.log_interval_s = log_interval_s
        self._clock = clock
        self._counts: dict[str, int] = {}
        self._last_logged: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}

    def add(self, reason: str) -> int:
        """Count one drop for ``reason``; returns the new count for that reason."""
        count = self._counts.get(reason, 0) + 1
        self._counts[reason] = count
        return count

    def count(self, reason: str) -> int:
        """Drops counted for ``reason`` so far."""
        return self._counts.get(reason, 0)

    @property
    def total(self) -> int:
        """Drops counted over all reasons."""
        return sum(self._counts.values())

    def as_dict(self) -> dict[str, int]:
        """Copy of the counts, reason -> drops, sorted by reason."""
        return dict(sorted(self._counts.items()))

    def should_log(self, reason: str) -> tuple[bool, int]:
        """Whether to log a drop of ``reason`` now, and how many were suppressed since."""
        now = self._clock()
        last = self._last_logged.get(reason)
        if last is None or now - last >= self.log_interval_s:
            self._last_logged[reason] = now
            return True, self._suppressed.pop(reason, 0)
        self._suppressed[reason] = self._suppressed.get(reason, 0) + 1
        return False, 0


def decode_or_count(
    payload: bytes,
    expected: type[M],
    counter: BadMessageCounter,
    log: logging.Logger,
    source: str = "",
) -> M | None:
    """Decode ``payload``, or drop it: count the reason, log (rate-limited), return None.

    ``source`` (e.g. the key expression) only goes into the log line. A bad payload
    never raises out of this function.
    """
    try:
        return decode(payload, expected)
    except DecodeError as exc:
        total = counter.add(exc.reason)
        emit, suppressed = counter.should_log(exc.reason)
        if emit:
            log.warning(
                "dropped bad %s message%s: %s (%d with this reason%s)",
                expected.__name__,
                f" from {source}" if source else "",
                exc,
                total,
                f", {suppressed} not logged" if suppressed else "",
            )
        return None
