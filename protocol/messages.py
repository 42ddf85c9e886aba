"""Wire messages of lmst-swarm (SPEC §5) and their validating msgpack codec.

Each message type is declared once, as a frozen dataclass whose fields are field
specs (:func:`int_field`, :func:`float_field`, :func:`vec2_field`, ...: the wire type,
shape, range and unit of the field). :func:`message` compiles everything else from
that declaration, the way :mod:`dataclasses` compiles ``__init__``:

- ``__post_init__``, which validates and normalises every field, so a message object
  that exists is always valid, whether built in code or decoded from the wire;
- the wire order (``_fields``) and the encoders: :func:`encode`, the nested form
  (:func:`pack_nested_beacon`) and the producer-side encoders of trusted values
  (:func:`encode_state_arrays`, :func:`encode_rx_batch`);
- the decoder (``from_wire``), with a fast path for well-formed payloads: one
  expression on exact builtin types, derived from the same specs (nested beacons and
  sensed columns through fast paths of their own), building the object without
  re-validating it; anything unusual takes the field-by-field path, which gives the
  precise reason;
- the columnar wire form of a record (the sensed objects of a :class:`State` travel
  as columns of :class:`Sensed`'s fields) and the table in docs/protocol.md
  (:func:`schema_table_markdown`; a test checks the docs hold exactly its output).

On the wire a message is a msgpack map whose keys are the field names, in
declaration order, plus ``v`` (:data:`SCHEMA_VERSION`) last. Nested messages (the
beacons of an :class:`RxBatch`, the objects of a :class:`State`) carry no ``v``: the
version of the outer message governs.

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

import dataclasses
import itertools
import linecache
import logging
import math
import numbers
import re
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, Final, TypeVar, dataclass_transform

import msgpack
import numpy as np

__all__ = [
    "MAX_BEACONS",
    "MAX_CHANNEL_ENTRIES",
    "MAX_DISTANCE_M",
    "MAX_LMST",
    "MAX_PAYLOAD_BYTES",
    "MAX_REPORTED_REASONS",
    "MAX_SENSED",
    "MAX_SOLVE_MS",
    "MESSAGES",
    "SCHEMA_VERSION",
    "SHUTDOWN_DONE",
    "AgentExit",
    "AgentLost",
    "AgentReport",
    "BadMessageCounter",
    "Beacon",
    "Clock",
    "Command",
    "DecodeError",
    "Done",
    "FieldSpec",
    "Inject",
    "InjectAck",
    "Message",
    "MessageError",
    "Progress",
    "Ready",
    "RxBatch",
    "Sensed",
    "SensedSet",
    "Shutdown",
    "State",
    "decode",
    "decode_or_count",
    "encode",
    "encode_rx_batch",
    "encode_state_arrays",
    "message",
    "pack_nested_beacon",
    "schema_table_markdown",
]

SCHEMA_VERSION: Final = 2  # 2: sensed objects travel as columns (docs/protocol.md)
MAX_PAYLOAD_BYTES: Final = 1 << 20  # 1 MiB, checked before unpacking
MAX_LMST: Final = 64  # logical neighbours listed in a beacon or command
MAX_BEACONS: Final = 4096  # beacons in one RxBatch (and items of any list)
DIGEST_CHARS: Final = 64  # a SHA-256 in hex (Ready.digest)
SHUTDOWN_DONE: Final = "done"  # Shutdown.reason after the run's last tick
MAX_SENSED: Final = 4096  # sensed objects in one State
MAX_CHANNEL_ENTRIES: Final = 32  # keys of one map inside Inject.event
MAX_STATUS_CHARS: Final = 64
MAX_TEXT_CHARS: Final = 1024  # reasons, messages, strings inside Inject.event
MAX_PATH_CHARS: Final = 4096
MAX_KEY_CHARS: Final = 64  # map keys inside Inject.event, request ids
MAX_REPORTED_REASONS: Final = 32  # drop reasons in one AgentReport (the rest as "other")
MAX_INT: Final = (1 << 63) - 1  # any int field; keeps every message encodable
GAIN_MAX: Final = 1.0 + 1e-6  # Command.gain = Σ b_ij <= 1, with solver tolerance
#: Command.tx_radius bound: no two robots are farther apart (coordinates are within
#: ±1e6 m, deploy.config.COORD); a robot's 1e308 overflowed the run's power ratio to null
MAX_DISTANCE_M: Final = 1e7
MAX_SOLVE_MS: Final = 3.6e6  # Command.solve_ms: an hour (1e308 made the p99 solve time 1e308)

ROBOT: Final = "robot"
OBSTACLE: Final = "obstacle"
SENSED_KINDS: Final = frozenset({ROBOT, OBSTACLE})

Vec2 = tuple[float, float]

_UNPACK_OPTIONS: Final[dict[str, Any]] = {
    "raw": False,
    "use_list": False,
    "strict_map_key": True,
    "max_str_len": MAX_PATH_CHARS * 4,  # UTF-8 bytes
    "max_bin_len": 16 * MAX_SENSED,  # SensedSet columns: MAX_SENSED × 2 float64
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


# --------------------------------------------------------------------------- checkers
# Each checker returns the normalised value or raises MessageError naming the field.
# The compiled __post_init__ calls them; fast paths test exact builtin types inline.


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


def _float_in(value: object, name: str, low: float | None, strict: bool, high: float) -> float:
    """A finite float above ``low`` (if given; ``strict``: > instead of >=) and <= ``high``."""
    result = _float(value, name)
    if low is not None and (result <= low if strict else result < low):
        raise MessageError(f"out_of_range:{name}", f"{result} {'<=' if strict else '<'} {low}")
    if result > high:
        raise MessageError(f"out_of_range:{name}", f"{result} > {high}")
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


def _choice(value: object, name: str, max_chars: int, choices: frozenset[str]) -> str:
    result = _str(value, name, max_chars)
    if result not in choices:
        raise MessageError(f"bad_value:{name}", f"{result!r} not in {sorted(choices)}")
    return result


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


def _int_list(value: object, name: str, max_len: int, low: int) -> tuple[int, ...]:
    items = _sequence(value, name, max_len)
    return tuple(_int(item, name, low) for item in items)


def _neighbour_ids(value: object, name: str, own_id: int, max_len: int) -> tuple[int, ...]:
    """Sorted unique neighbour ids, at most ``max_len``, never the robot's own id."""
    raw = _sequence(value, name, max_len)
    ids = tuple(sorted(_int(item, name) for item in raw))
    if len(set(ids)) != len(ids):
        raise MessageError(f"bad_value:{name}", "duplicate ids")
    if own_id in ids:
        raise MessageError(f"bad_value:{name}", f"contains own id {own_id}")
    return ids


def _plain_ids(ids: object, own: int, max_len: int) -> bool:
    """Wire neighbour ids already as the codec normalises them: sorted, unique, not own."""
    if type(ids) is not tuple:
        return False
    # The usual LMST degree is 1-3: those lengths unrolled (a chained comparison instead
    # of generator expressions, a quarter of the time).
    n = len(ids)
    if n > max_len:
        return False
    if n == 2:
        a, b = ids
        return type(a) is int and type(b) is int and 0 <= a < b <= MAX_INT and a != own != b
    if n == 3:
        a, b, c = ids
        return (
            type(a) is int
            and type(b) is int
            and type(c) is int
            and 0 <= a < b < c <= MAX_INT
            and own != a
            and own != b
            and own != c
        )
    if n <= 1:
        return not ids or (type(ids[0]) is int and 0 <= ids[0] <= MAX_INT and ids[0] != own)
    return (
        all(type(j) is int and 0 <= j <= MAX_INT for j in ids)
        and all(a < b for a, b in itertools.pairwise(ids))
        and own not in ids
    )


def _nested_items(
    value: object, name: str, max_len: int, item_type: type, own: int
) -> tuple[Any, ...]:
    items = _sequence(value, name, max_len)
    for item in items:
        if not isinstance(item, item_type):
            raise MessageError(f"bad_type:{name}", f"item is {type(item).__name__}")
        if item.id == own:
            raise MessageError(f"bad_value:{name}", f"own {item_type.__name__} of robot {own}")
    return items


def _nested_from_wire(value: object, name: str, max_len: int, item_type: Any) -> tuple[Any, ...]:
    """Wire maps of nested messages, decoded (each through its type's fast path)."""
    from_wire = item_type.from_wire
    items = []
    for item in _sequence(value, name, max_len):
        if type(item) is not dict:
            raise MessageError(f"bad_type:{name}", f"expected map, got {type(item).__name__}")
        items.append(from_wire(item))
    return tuple(items)


def _nested_fast(value: object, max_len: int, from_wire: Any, own: int) -> tuple[Any, ...] | None:
    """The nested messages of a plainly well-formed wire list, none of them robot
    ``own``'s, or None (then _nested_from_wire and _nested_items give the reason)."""
    if type(value) is not tuple or len(value) > max_len:
        return None
    items = []
    try:
        for item in value:
            if type(item) is not dict:
                return None
            message = from_wire(item)  # the item type's own fast path
            if message.id == own:
                return None
            items.append(message)
    except MessageError:
        return None
    return tuple(items)


def _plain_data(value: object, name: str, depth: int = 0) -> Any:
    """A small tree of plain data (str, bool, int, finite float, lists, str-keyed maps)."""
    if depth > 4:
        raise MessageError(f"too_deep:{name}", "nested more than 4 levels")
    if value is None or type(value) is bool:
        return value
    if type(value) is str:
        return _str(value, name, MAX_TEXT_CHARS)
    if isinstance(value, numbers.Integral):
        return _int(value, name, low=-MAX_INT)
    if isinstance(value, numbers.Real):
        return _float(value, name)
    if isinstance(value, list | tuple):
        if len(value) > MAX_BEACONS:
            raise MessageError(f"too_long:{name}", f"{len(value)} > {MAX_BEACONS} items")
        return [_plain_data(v, name, depth + 1) for v in value]
    if isinstance(value, Mapping):
        if len(value) > MAX_CHANNEL_ENTRIES:
            raise MessageError(f"too_long:{name}", f"{len(value)} > {MAX_CHANNEL_ENTRIES} keys")
        return {
            _str(k, name, MAX_KEY_CHARS): _plain_data(v, name, depth + 1) for k, v in value.items()
        }
    raise MessageError(f"bad_type:{name}", f"{type(value).__name__} is not plain data")


def _plain_map(value: object, name: str) -> dict[str, Any]:
    if not isinstance(value, Mapping):
        raise MessageError(f"bad_type:{name}", f"expected map, got {type(value).__name__}")
    result: dict[str, Any] = _plain_data(value, name)
    return result


#: A drop reason as counted (BadMessageCounter): ``reason`` or ``reason:field``.
_REASON: Final = re.compile(r"[a-z][a-z0-9_]{0,31}(:[a-z][a-z0-9_]{0,31})?")


def _counts(value: object, name: str, max_len: int) -> dict[str, int]:
    if not isinstance(value, Mapping):
        raise MessageError(f"bad_type:{name}", f"expected map, got {type(value).__name__}")
    if len(value) > max_len:
        raise MessageError(f"too_long:{name}", f"{len(value)} > {max_len} entries")
    result: dict[str, int] = {}
    for reason, n in value.items():
        if type(reason) is not str or not _REASON.fullmatch(reason):
            raise MessageError(f"bad_value:{name}", f"not a drop reason: {reason!r:.80}")
        result[reason] = _int(n, name)
    return result


def _get(wire: Mapping[str, Any], name: str) -> Any:
    try:
        return wire[name]
    except KeyError:
        raise MessageError(f"missing_field:{name}") from None


_F8: Final = np.dtype("<f8")


def _float_column(value: object, name: str, m: int, width: int) -> np.ndarray:
    """A wire column of m × width float64 (bin, little-endian, row-major), checked."""
    if type(value) is not bytes:
        kind = type(value).__name__
        raise MessageError(f"bad_type:{name}", f"expected float64 bytes, got {kind}")
    if len(value) != 8 * m * width:
        raise MessageError(f"bad_shape:{name}", f"{len(value)} bytes for {m} × {width} float64")
    arr = np.frombuffer(value, dtype=_F8)
    # Few values (the usual case): a finite Python sum means finite values, faster than
    # numpy's test and silent on overflow (an overflowing sum of finite values only
    # takes the precise test).
    few = m * width <= 64
    if not (few and math.isfinite(sum(arr.tolist()))) and not np.isfinite(arr).all():
        raise MessageError(f"non_finite:{name}", "a value is NaN or infinite")
    return (arr.reshape(m, width) if width > 1 else arr).astype(np.float64, copy=False)


def _all_in(items: tuple[Any, ...], choices: frozenset[str]) -> bool:
    try:
        return choices.issuperset(items)
    except TypeError:  # an unhashable item (a map): not a str
        return False


def _column_length(m: int | None, got: int, name: str) -> int:
    if m is not None and got != m:
        raise MessageError(f"bad_shape:{name}", f"{got} items for {m} objects")
    return got


# ------------------------------------------------------------------------ field specs


@dataclass(eq=False)
class _Fast:
    """Source fragments of a field's fast-path test, over the wire value's variable.

    pre: type and shape tests of the raw value; unpack: statements run once ``pre``
    holds; typed: type tests of the unpacked parts; finite: float terms (their sum
    must be finite); checks: range tests, run after those; convert: an expression
    run once every other field passed, giving the value to store, or None when the
    wire value is not plainly well-formed (then the field-by-field path decides).
    """

    pre: list[str] = dataclasses.field(default_factory=list)
    unpack: list[str] = dataclasses.field(default_factory=list)
    typed: list[str] = dataclasses.field(default_factory=list)
    finite: list[str] = dataclasses.field(default_factory=list)
    checks: list[str] = dataclasses.field(default_factory=list)
    convert: str | None = None


class FieldSpec:
    """The declaration of one message field: wire type, shape, range, unit.

    The compiler of :func:`message` asks each spec for source fragments: the checker
    call of ``__post_init__`` (:meth:`check_src`), the fast-path tests of the decoder
    (:meth:`fast`), a conversion from the wire form (:meth:`convert_src`), the wire
    form of a stored value (:meth:`wire_src`) and of a trusted producer value
    (:meth:`trusted_src`); and for the docs, :meth:`describe`. ``name`` and ``own`` (the
    field holding the robot id, for "never the robot's own id") are set by the compiler.
    """

    #: the checker may return a new object (so the compiled code stores it)
    normalises: ClassVar[bool] = True

    def __init__(self, unit: str = "") -> None:
        self.unit = unit
        self.name = ""
        self.ns: dict[str, Any] = {}  # names the generated code needs, set by bind()

    def bind(self, name: str) -> None:
        self.name = name

    def _const(self, what: str, value: Any) -> str:
        """A name for ``value`` in the generated code's namespace."""
        key = f"_{what}_{self.name}"
        self.ns[key] = value
        return key

    def check_src(self, v: str, own: str) -> str:
        raise NotImplementedError

    def fast(self, v: str, own: str) -> _Fast | None:
        """Fast-path tests, or None: a message with such a field decodes field by field."""
        return None

    def convert_src(self, v: str) -> str | None:
        """Source converting the wire value before construction, or None (as it is)."""
        return None

    def wire_src(self, v: str) -> str:
        return v

    def trusted_src(self, v: str) -> str:
        return v

    def trusted_params(self, v: str) -> list[str]:
        """Parameters of the trusted encoder for this field (one unless it is composite)."""
        return [v]

    def describe(self) -> str:
        raise NotImplementedError

    # Columnar form (a record travelling as columns, see SensedSet); scalar specs only.
    def column_check(self, value: object, name: str, m: int | None, max_len: int) -> Any:
        raise TypeError(f"{type(self).__name__} has no columnar form")

    def column_wire_src(self, v: str) -> str:
        raise TypeError(f"{type(self).__name__} has no columnar form")

    def column_of(self, values: list[Any]) -> Any:
        return tuple(values)

    def column_item(self, column: Any, m: int) -> Any:
        return column[m]

    def describe_column(self) -> str:
        raise TypeError(f"{type(self).__name__} has no columnar form")

    #: float64 values per object of a float column (its bytes join one buffer), or 0
    column_width: ClassVar[int] = 0

    def column_fast(self, c: str) -> list[str]:
        """Fast-path tests of the raw wire column ``c`` of ``m`` objects (type and length;
        the content too, unless it is a float column)."""
        raise TypeError(f"{type(self).__name__} has no columnar form")

    def column_bounds_fast(self, lowest: str, highest: str) -> list[str]:
        """Fast-path range tests of a float column of finite values, given the source of
        its least and greatest value."""
        return []

    def _unit(self) -> str:
        return f" {self.unit}" if self.unit else ""


class IntSpec(FieldSpec):
    def __init__(self, low: int = 0, unit: str = "") -> None:
        super().__init__(unit)
        self.low = low

    def check_src(self, v: str, own: str) -> str:
        return f"_int({v}, {self.name!r}, {self.low})"

    def fast(self, v: str, own: str) -> _Fast:
        return _Fast(pre=[f"type({v}) is int"], checks=[f"{self.low} <= {v} <= {MAX_INT}"])

    def trusted_src(self, v: str) -> str:
        return f"int({v})"

    def describe(self) -> str:
        return "int" if self.low <= -MAX_INT else f"int ≥ {self.low}".replace("-", "−")

    def column_check(self, value: object, name: str, m: int | None, max_len: int) -> Any:
        ids = _sequence(value, name, max_len)
        if m is None:
            m = len(ids)
        elif len(ids) != m:
            _column_length(m, len(ids), name)
        if not all(type(i) is int for i in ids):
            ids = tuple(_int(i, name, self.low) for i in ids)
        if m and (min(ids) < self.low or max(ids) > MAX_INT):
            raise MessageError(f"out_of_range:{name}", f"not in [{self.low}, {MAX_INT}]")
        return ids, m

    def column_wire_src(self, v: str) -> str:
        return f"[int(x) for x in {v}]"

    def column_fast(self, c: str) -> list[str]:
        return [
            f"type({c}) is tuple",
            f"len({c}) == m",
            f"set(map(type, {c})) <= _INT_ONLY",  # exact ints (no bools), at C speed
            f"(not m or ({self.low} <= min({c}) and max({c}) <= {MAX_INT}))",
        ]

    def describe_column(self) -> str:
        return f"array of {self.describe()}"


class FloatSpec(FieldSpec):
    def __init__(
        self,
        low: float | None = None,
        strict: bool = False,
        high: float | None = None,
        unit: str = "",
    ) -> None:
        super().__init__(unit)
        self.low, self.strict, self.high = low, strict, high

    def check_src(self, v: str, own: str) -> str:
        if self.high is None and self.low is None:
            return f"_float({v}, {self.name!r})"
        if self.high is None and self.low == 0.0:
            return f"_{'positive' if self.strict else 'nonneg'}({v}, {self.name!r})"
        high = math.inf if self.high is None else self.high
        return f"_float_in({v}, {self.name!r}, {self.low!r}, {self.strict}, {high!r})"

    def fast(self, v: str, own: str) -> _Fast:
        checks = []
        if self.low is not None:
            checks.append(f"{v} {'>' if self.strict else '>='} {self.low!r}")
        if self.high is not None:
            checks.append(f"{v} <= {self.high!r}")
        return _Fast(pre=[f"type({v}) is float"], finite=[v], checks=checks)

    def trusted_src(self, v: str) -> str:
        return f"float({v})"

    def describe(self) -> str:
        if self.low is not None and self.high is not None:
            bounds = f" in {'(' if self.strict else '['}{self.low:g}, {self.high!r}]"
        elif self.low is not None:
            bounds = f" {'>' if self.strict else '≥'} {self.low:g}"
        else:
            bounds = ""
        return f"float{bounds}{self._unit()}"

    def column_check(self, value: object, name: str, m: int | None, max_len: int) -> Any:
        if m is None:
            raise TypeError("a float column cannot come first (it does not give the length)")
        arr = _float_column(value, name, m, 1)
        if m and self.low is not None:
            lowest = arr.min()
            if lowest <= self.low if self.strict else lowest < self.low:
                raise MessageError(f"out_of_range:{name}", f"a value is below {self.low}")
        if m and self.high is not None and arr.max() > self.high:
            raise MessageError(f"out_of_range:{name}", f"a value is above {self.high}")
        return arr, m

    def column_wire_src(self, v: str) -> str:
        return f"_contiguous({v}, dtype=_F8).tobytes()"

    column_width = 1

    def column_fast(self, c: str) -> list[str]:
        return [f"type({c}) is bytes", f"len({c}) == 8 * m"]

    def column_bounds_fast(self, lowest: str, highest: str) -> list[str]:
        tests = []
        if self.low is not None:
            tests.append(f"{lowest} {'>' if self.strict else '>='} {self.low!r}")
        if self.high is not None:
            tests.append(f"{highest} <= {self.high!r}")
        return tests

    def column_of(self, values: list[Any]) -> Any:
        return np.array(values, dtype=np.float64)

    def column_item(self, column: Any, m: int) -> Any:
        return float(column[m])

    def describe_column(self) -> str:
        return f"bin: m float64{self.describe()[len('float') :]}"


class BoolSpec(FieldSpec):
    normalises = False

    def check_src(self, v: str, own: str) -> str:
        return f"_bool({v}, {self.name!r})"

    def fast(self, v: str, own: str) -> _Fast:
        return _Fast(pre=[f"type({v}) is bool"])

    def describe(self) -> str:
        return "bool"


class StrSpec(FieldSpec):
    normalises = False

    def __init__(self, max_chars: int, choices: frozenset[str] | None = None) -> None:
        super().__init__()
        self.max_chars = max_chars
        self.choices = choices

    def check_src(self, v: str, own: str) -> str:
        if self.choices is None:
            return f"_str({v}, {self.name!r}, {self.max_chars})"
        choices = self._const("choices", self.choices)
        return f"_choice({v}, {self.name!r}, {self.max_chars}, {choices})"

    def fast(self, v: str, own: str) -> _Fast:
        checks = [f"len({v}) <= {self.max_chars}"]
        if self.choices is not None:
            checks.append(f"{v} in {self._const('choices', self.choices)}")
        return _Fast(pre=[f"type({v}) is str"], checks=checks)

    def describe(self) -> str:
        if self.choices is not None:
            return "str ∈ {" + ", ".join(sorted(self.choices)) + "}"
        return f"str ≤ {self.max_chars} chars"

    def column_check(self, value: object, name: str, m: int | None, max_len: int) -> Any:
        items = _sequence(value, name, max_len)
        m = _column_length(m, len(items), name)
        try:
            ok = self.choices.issuperset(items) if self.choices is not None else False
        except TypeError:  # an unhashable item (a map): not a str
            ok = False
        if not ok:
            for item in items:
                if self.choices is None:
                    _str(item, name, self.max_chars)
                else:
                    _choice(item, name, self.max_chars, self.choices)
        return items, m

    def column_wire_src(self, v: str) -> str:
        return f"[str(x) for x in {v}]"

    def column_fast(self, c: str) -> list[str]:
        if self.choices is not None:
            content = f"_all_in({c}, {self._const('choices', self.choices)})"
        else:
            content = f"all(type(x) is str and len(x) <= {self.max_chars} for x in {c})"
        return [f"type({c}) is tuple", f"len({c}) == m", content]

    def describe_column(self) -> str:
        return f"array of {self.describe()}"


class Vec2Spec(FieldSpec):
    def check_src(self, v: str, own: str) -> str:
        return f"_vec2({v}, {self.name!r})"

    def fast(self, v: str, own: str) -> _Fast:
        return _Fast(
            pre=[f"type({v}) is tuple", f"len({v}) == 2"],
            unpack=[f"{v}_0, {v}_1 = {v}"],
            typed=[f"type({v}_0) is float", f"type({v}_1) is float"],
            finite=[f"{v}_0", f"{v}_1"],
        )

    def trusted_src(self, v: str) -> str:
        return f"[float({v}[0]), float({v}[1])]"

    def describe(self) -> str:
        return f"2-vector{self._unit()}"

    def column_check(self, value: object, name: str, m: int | None, max_len: int) -> Any:
        if m is None:
            raise TypeError("a float column cannot come first (it does not give the length)")
        return _float_column(value, name, m, 2), m

    def column_wire_src(self, v: str) -> str:
        return f"_contiguous({v}, dtype=_F8).tobytes()"

    column_width = 2

    def column_fast(self, c: str) -> list[str]:
        return [f"type({c}) is bytes", f"len({c}) == 16 * m"]

    def column_of(self, values: list[Any]) -> Any:
        return np.array(values, dtype=np.float64).reshape(-1, 2)

    def column_item(self, column: Any, m: int) -> Any:
        return (float(column[m, 0]), float(column[m, 1]))

    def describe_column(self) -> str:
        return f"bin: m × 2 float64{self._unit()}"


class IdsSpec(FieldSpec):
    """Neighbour ids: sorted, unique, never the robot's own id (stored as a sorted tuple)."""

    def __init__(self, max_len: int) -> None:
        super().__init__()
        self.max_len = max_len

    def check_src(self, v: str, own: str) -> str:
        return f"_neighbour_ids({v}, {self.name!r}, {own}, {self.max_len})"

    def fast(self, v: str, own: str) -> _Fast:
        return _Fast(checks=[f"_plain_ids({v}, {own}, {self.max_len})"])

    def trusted_src(self, v: str) -> str:
        return f"[int(j) for j in {v}]"

    def describe(self) -> str:
        return f"ids (≤ {self.max_len}, unique, not the robot's own; stored sorted)"


class IntListSpec(FieldSpec):
    def __init__(self, max_len: int, low: int = 0) -> None:
        super().__init__()
        self.max_len, self.low = max_len, low

    def check_src(self, v: str, own: str) -> str:
        return f"_int_list({v}, {self.name!r}, {self.max_len}, {self.low})"

    def trusted_src(self, v: str) -> str:
        return f"[int(j) for j in {v}]"

    def describe(self) -> str:
        return f"array of int ≥ {self.low} (≤ {self.max_len})"


class NestedSpec(FieldSpec):
    """A list of nested messages (maps without ``v``), none of them the robot's own.

    Trusted producers give the items already packed (:func:`pack_nested_beacon`): the
    encoder splices their bytes into the outer map.
    """

    splices = True

    def __init__(self, item: type[Message], max_len: int) -> None:
        super().__init__()
        self.item, self.max_len = item, max_len

    def check_src(self, v: str, own: str) -> str:
        item = self._const("item", self.item)
        return f"_nested_items({v}, {self.name!r}, {self.max_len}, {item}, {own})"

    def convert_src(self, v: str) -> str:
        item = self._const("item", self.item)
        return f"_nested_from_wire({v}, {self.name!r}, {self.max_len}, {item})"

    def fast(self, v: str, own: str) -> _Fast:
        item = self._const("item", self.item)
        return _Fast(convert=f"_nested_fast({v}, {self.max_len}, {item}.from_wire, {own})")

    def wire_src(self, v: str) -> str:
        return f"[x.to_wire() for x in {v}]"

    def describe(self) -> str:
        return (
            f"≤ {self.max_len} nested `{self.item.__name__}` maps (no `v`), "
            "none of them the robot's own"
        )


class ColumnsSpec(FieldSpec):
    """Records (messages of type ``record``) travelling as a map of columns, one per
    field of the record, held in code by ``container`` (e.g. :class:`SensedSet`)."""

    def __init__(self, container: Any, record: type[Message], max_len: int) -> None:
        super().__init__()
        self.container, self.record, self.max_len = container, record, max_len

    def check_src(self, v: str, own: str) -> str:
        return f"{self._const('container', self.container)}.checked({v}, {own})"

    def convert_src(self, v: str) -> str:
        return f"{self._const('container', self.container)}.from_wire({v})"

    def fast(self, v: str, own: str) -> _Fast:
        return _Fast(convert=f"{self._const('container', self.container)}.fast({v}, {own})")

    def wire_src(self, v: str) -> str:
        return f"{v}.to_wire()"

    def trusted_params(self, v: str) -> list[str]:
        return [f"{v}_{spec.name}" for spec in self.record._specs]  # one per column

    def trusted_src(self, v: str) -> str:
        items = ", ".join(
            f"{spec.name!r}: {spec.column_wire_src(f'{v}_{spec.name}')}"
            for spec in self.record._specs
        )
        return f"{{{items}}}"

    def describe(self) -> str:
        columns = ", ".join(
            f"`{spec.name}` ({spec.describe_column()})" for spec in self.record._specs
        )
        return (
            f"map of the columns of ≤ {self.max_len} `{self.record.__name__}` objects "
            f"(never the robot itself): {columns}; float64 little-endian, row-major"
        )


class CountsSpec(FieldSpec):
    """Counts by reason: ≤ ``max_len`` entries, each a drop reason (``reason`` or
    ``reason:field``, lower case) and an int ≥ 0."""

    def __init__(self, max_len: int) -> None:
        super().__init__()
        self.max_len = max_len

    def check_src(self, v: str, own: str) -> str:
        return f"_counts({v}, {self.name!r}, {self.max_len})"

    def describe(self) -> str:
        return (
            f"map of ≤ {self.max_len} drop reasons (`reason` or `reason:field`, "
            "lower case, ≤ 65 chars) to int ≥ 0"
        )


class PlainMapSpec(FieldSpec):
    def check_src(self, v: str, own: str) -> str:
        return f"_plain_map({v}, {self.name!r})"

    def describe(self) -> str:
        return (
            f"map of plain data (≤ 4 levels; maps ≤ {MAX_CHANNEL_ENTRIES} keys of "
            f"≤ {MAX_KEY_CHARS} chars; lists ≤ {MAX_BEACONS}; str ≤ {MAX_TEXT_CHARS} chars; "
            "int, finite float, bool, nil)"
        )


_SPEC: Final = "protocol.messages.spec"


def _field(spec: FieldSpec, default: Any, default_factory: Any = dataclasses.MISSING) -> Any:
    return dataclasses.field(
        default=default, default_factory=default_factory, metadata={_SPEC: spec}
    )


_NO_DEFAULT: Any = dataclasses.MISSING


def int_field(*, low: int = 0, unit: str = "", default: Any = _NO_DEFAULT) -> Any:
    """An int in [low, 2^63 − 1]; ints of numpy are accepted and stored as int."""
    return _field(IntSpec(low, unit), default)


def float_field(
    *,
    low: float | None = None,
    strict: bool = False,
    high: float | None = None,
    unit: str = "",
    default: Any = _NO_DEFAULT,
) -> Any:
    """A finite float64, >= low (> low if ``strict``) and <= high when given; ints are
    accepted and stored as float."""
    return _field(FloatSpec(low, strict, high, unit), default)


def bool_field(*, default: Any = _NO_DEFAULT) -> Any:
    """A bool (never an int)."""
    return _field(BoolSpec(), default)


def str_field(
    max_chars: int, *, choices: frozenset[str] | None = None, default: Any = _NO_DEFAULT
) -> Any:
    """A str of at most ``max_chars`` characters (one of ``choices`` if given)."""
    return _field(StrSpec(max_chars, choices), default)


def vec2_field(*, unit: str = "", default: Any = _NO_DEFAULT) -> Any:
    """A 2-vector of finite floats (x, y), stored as a tuple; arrays of shape (2,) accepted."""
    return _field(Vec2Spec(unit), default)


def ids_field(*, max_len: int = MAX_LMST, default: Any = _NO_DEFAULT) -> Any:
    """Neighbour ids: unique, never the robot's own (field ``id``), stored sorted."""
    return _field(IdsSpec(max_len), default)


def int_list_field(*, max_len: int, low: int = 0, default: Any = _NO_DEFAULT) -> Any:
    """A list of ints >= ``low``, at most ``max_len``, in the given order."""
    return _field(IntListSpec(max_len, low), default)


def nested_field(item: type[Message], *, max_len: int, default: Any = _NO_DEFAULT) -> Any:
    """Nested ``item`` messages, none with the robot's own id."""
    return _field(NestedSpec(item, max_len), default)


def columns_field(
    container: Any, record: type[Message], *, max_len: int, default: Any = _NO_DEFAULT
) -> Any:
    """``record`` objects as a map of columns, held by ``container`` (see SensedSet)."""
    return _field(ColumnsSpec(container, record, max_len), default)


def counts_field(max_len: int) -> Any:
    """Counts by drop reason (:class:`CountsSpec`)."""
    return _field(CountsSpec(max_len), _NO_DEFAULT)


def plain_map_field() -> Any:
    """A map of plain data (str keys; str, int, float, bool, nil, lists, maps)."""
    return _field(PlainMapSpec(), _NO_DEFAULT)


# ---------------------------------------------------------------------- the compiler


class Message:
    """Base class of all wire messages (declared with :func:`message`).

    ``_fields`` is the wire order, ``_specs`` the field specs, ``_key`` the key
    expression for the docs; ``to_wire``/``from_wire`` map to msgpack maps without ``v``.
    """

    __slots__ = ()
    _fields: ClassVar[tuple[str, ...]] = ()
    _specs: ClassVar[tuple[FieldSpec, ...]] = ()
    _key: ClassVar[str] = ""
    _wire_constants: ClassVar[dict[str, bytes]] = {}  # packed keys, for the spliced encoder

    def to_wire(self) -> dict[str, Any]:
        """The msgpack map of this message, without ``v``."""
        return {name: getattr(self, name) for name in self._fields}

    @classmethod
    def from_wire(cls, wire: Mapping[str, Any]) -> Any:
        """Build (and so validate) a message from a map; unknown keys are ignored."""
        return cls(*[_get(wire, name) for name in cls._fields])

    def _encode(self) -> bytes:
        """The top-level payload (with ``v``); compiled per message type."""
        raise NotImplementedError

    def _pack_nested(self) -> bytes:
        """The msgpack bytes of the map without ``v``; compiled per message type."""
        raise NotImplementedError


#: every message type, in declaration order (the docs table follows it)
MESSAGES: list[type[Message]] = []
_TOP_LEVEL: set[type[Message]] = set()

_CODEGEN_GLOBALS: Final[dict[str, Any]] = {
    "_int": _int,
    "_float": _float,
    "_nonneg": _nonneg,
    "_positive": _positive,
    "_float_in": _float_in,
    "_bool": _bool,
    "_str": _str,
    "_choice": _choice,
    "_vec2": _vec2,
    "_int_list": _int_list,
    "_neighbour_ids": _neighbour_ids,
    "_plain_ids": _plain_ids,
    "_nested_items": _nested_items,
    "_nested_from_wire": _nested_from_wire,
    "_nested_fast": _nested_fast,
    "_plain_map": _plain_map,
    "_counts": _counts,
    "_all_in": _all_in,
    "_np_isfinite": np.isfinite,
    "_frombuffer": np.frombuffer,
    "_INT_ONLY": frozenset({int}),
    "_contiguous": np.ascontiguousarray,
    "_F8": _F8,
    "_get": _get,
    "_isfinite": math.isfinite,
    "_new": object.__new__,
    "_put": object.__setattr__,
    "_packb": msgpack.packb,
    "_Packer": msgpack.Packer,
    "_VERSION": SCHEMA_VERSION,
}


def _all(tests: list[str]) -> str:
    return " and ".join(tests) if tests else "True"


def _post_init_src(cls: type[Message]) -> list[str]:
    lines = ["def __post_init__(self):"]
    for spec in cls._specs:
        lines.append(f"    v = self.{spec.name}")
        call = spec.check_src("v", "self.id")
        if spec.normalises:
            lines += [f"    n = {call}", f"    if n is not v: _put(self, {spec.name!r}, n)"]
        else:
            lines.append(f"    {call}")
    return lines


def _from_wire_src(cls: type[Message]) -> list[str]:
    """The decoder: a fast path if every field has one, then field by field.

    The field-by-field path gets every field first (``missing_field:F`` in wire order),
    converts nested values, and builds through ``__post_init__``, which gives the
    precise reason of any invalid field. The fast path accepts only what that path
    accepts and builds the same object, without re-validating it.
    """
    specs = cls._specs
    converted = [(s, s.convert_src(f"a_{s.name}")) for s in specs]
    if any(src is not None for _, src in converted):
        slow = [f"    a_{s.name} = _get(wire, {s.name!r})" for s in specs]
        values = ", ".join(src if src is not None else f"a_{s.name}" for s, src in converted)
        slow.append(f"    return cls({values})")
    else:
        args = ", ".join(f"_get(wire, {s.name!r})" for s in specs)
        slow = [f"    return cls({args})"]
    fasts = [fast for spec in specs if (fast := spec.fast(f"w_{spec.name}", "w_id")) is not None]
    if len(fasts) < len(specs):  # a field without a fast path
        return ["def from_wire(wire):", *slow]
    return ["def from_wire(wire):", *_fast_path_src(specs, fasts), *slow]


def _fast_path_src(specs: Sequence[FieldSpec], fasts: list[_Fast]) -> list[str]:
    """The fast path of a decoder: one test over exact builtin types, then the fields'
    conversions, then the object built by its slot setters (no ``__post_init__``)."""
    parts = _Fast()
    for fast in fasts:
        for name in ("pre", "unpack", "typed", "finite", "checks"):
            getattr(parts, name).extend(getattr(fast, name))
    second = list(parts.typed)
    if parts.finite:
        # A finite sum means finite terms (NaN and ±inf propagate; an overflow to inf
        # only sends a valid message down the field-by-field path).
        second.append(f"_isfinite({' + '.join(parts.finite)})")
    second += parts.checks
    # Subscripts rather than wire.get (a third faster); a missing field raises KeyError,
    # and the field-by-field path names it.
    lines = ["    try:"]
    lines += [f"        w_{s.name} = wire[{s.name!r}]" for s in specs]
    lines += ["    except KeyError:", "        pass", "    else:"]
    body, indent = [], ""
    stored = {s.name: f"w_{s.name}" for s in specs}
    for spec, fast in zip(specs, fasts, strict=True):
        if fast.convert is not None:  # None: not plainly well-formed, the slow path decides
            stored[spec.name] = f"c_{spec.name}"
            body += [
                f"{indent}c_{spec.name} = {fast.convert}",
                f"{indent}if c_{spec.name} is not None:",
            ]
            indent += "    "
    body.append(f"{indent}obj = _new(cls)")
    body += [f"{indent}_set_{s.name}(obj, {stored[s.name]})" for s in specs]  # slot setters
    body.append(f"{indent}return obj")
    if parts.unpack:
        lines.append(f"        if {_all(parts.pre)}:")
        lines += [f"            {stmt}" for stmt in parts.unpack]
        lines.append(f"            if {_all(second)}:")
        lines += [f"                {stmt}" for stmt in body]
    else:
        lines.append(f"        if {_all(parts.pre + second)}:")
        lines += [f"            {stmt}" for stmt in body]
    return lines


def _encoders_src(cls: type[Message]) -> list[str]:
    specs = cls._specs
    items = ", ".join(f"{s.name!r}: {s.wire_src(f'self.{s.name}')}" for s in specs)
    lines = [
        "def to_wire(self):",
        f"    return {{{items}}}",
        "def _encode(self):",
        f"    return _packb({{{items}, 'v': _VERSION}}, use_bin_type=True)",
        "def _pack_nested(self):",
        f"    return _packb({{{items}}}, use_bin_type=True)",
    ]
    params = ", ".join(p for s in specs for p in s.trusted_params(f"t_{s.name}"))
    lines.append(f"def _pack_trusted({params}):")
    if not any(isinstance(s, NestedSpec) for s in specs):
        trusted = ", ".join(f"{s.name!r}: {s.trusted_src(f't_{s.name}')}" for s in specs)
        return [*lines, f"    return _packb({{{trusted}, 'v': _VERSION}}, use_bin_type=True)"]
    # msgpack is a concatenation format: a map header, then keys and values in order;
    # a nested list is an array header followed by its items' bytes, spliced as given.
    packer = msgpack.Packer(use_bin_type=True)
    pieces: list[str] = []
    head = packer.pack_map_header(len(specs) + 1)
    for spec in specs:
        cls._wire_constants[f"_k_{spec.name}"] = head + packer.pack(spec.name)
        head = b""  # the map header goes with the first key
        pieces.append(f"_k_{spec.name}")
        if isinstance(spec, NestedSpec):
            pieces += [f"packer.pack_array_header(len(t_{spec.name}))", f"*t_{spec.name}"]
        else:
            pieces.append(f"pack({spec.trusted_src(f't_{spec.name}')})")
    cls._wire_constants["_k_v"] = packer.pack("v") + packer.pack(SCHEMA_VERSION)
    pieces.append("_k_v")
    return [
        *lines,
        "    packer = _Packer(use_bin_type=True)",  # one per call: thread-safe
        "    pack = packer.pack",
        f"    return b''.join(({', '.join(pieces)},))",
    ]


def _compile(cls: type[Message]) -> None:
    """Compile the validation, codec and wire order of ``cls`` from its field specs."""
    specs = []
    for f in dataclasses.fields(cls):  # type: ignore[arg-type]
        spec = f.metadata.get(_SPEC)
        if not isinstance(spec, FieldSpec):
            raise TypeError(f"{cls.__name__}.{f.name}: declare it with a *_field() spec")
        spec.bind(f.name)
        specs.append(spec)
    names = tuple(spec.name for spec in specs)
    needs_own = any(isinstance(s, IdsSpec | NestedSpec | ColumnsSpec) for s in specs)
    if needs_own and (names[:1] != ("id",) or not isinstance(specs[0], IntSpec)):
        raise TypeError(f"{cls.__name__}: a field that excludes the own id needs `id` first")
    cls._specs = tuple(specs)
    cls._fields = names
    cls._wire_constants = {}
    source = "\n".join([*_post_init_src(cls), *_from_wire_src(cls), *_encoders_src(cls), ""])
    filename = f"<protocol.messages compiled {cls.__name__}>"
    namespace: dict[str, Any] = {**_CODEGEN_GLOBALS, "cls": cls, **cls._wire_constants}
    # The slots' own setters: what object.__setattr__ ends up calling, at half its cost.
    namespace.update({f"_set_{name}": vars(cls)[name].__set__ for name in names})
    for spec in specs:
        namespace.update(spec.ns)
    exec(compile(source, filename, "exec"), namespace)
    linecache.cache[filename] = (len(source), None, source.splitlines(True), filename)
    cls._source = source
    for name in ("__post_init__", "to_wire", "_encode", "_pack_nested"):
        fn = namespace[name]
        fn.__qualname__ = f"{cls.__name__}.{name}"
        setattr(cls, name, fn)
    cls.from_wire = staticmethod(namespace["from_wire"])  # type: ignore[assignment]
    cls._pack_trusted = staticmethod(namespace["_pack_trusted"])


_COLUMNS_WIRE: dict[type[Message], Callable[..., dict[str, Any]]] = {}


def _columns_wire_of(record: type[Message]) -> Callable[..., dict[str, Any]]:
    """The wire map of columns of ``record`` objects (the one definition of the format):
    a compiled ``columns_wire(column_of_field_1, column_of_field_2, ...)``."""
    if record in _COLUMNS_WIRE:
        return _COLUMNS_WIRE[record]
    specs = record._specs
    params = ", ".join(f"c_{s.name}" for s in specs)
    items = ", ".join(f"{s.name!r}: {s.column_wire_src(f'c_{s.name}')}" for s in specs)
    source = f"def columns_wire({params}):\n    return {{{items}}}\n"
    namespace: dict[str, Any] = dict(_CODEGEN_GLOBALS)
    exec(compile(source, f"<protocol.messages columns of {record.__name__}>", "exec"), namespace)
    fn: Callable[..., dict[str, Any]] = namespace["columns_wire"]
    _COLUMNS_WIRE[record] = fn
    return fn


def _in_ranges(tests: list[str]) -> str:
    """``tests`` as a further condition, when there is an object (max, min need one)."""
    return f" and (not m or ({' and '.join(tests)}))" if tests else ""


def _columns_fast_of(record: type[Message], max_len: int) -> Callable[[dict[str, Any]], Any]:
    """The fast path of the wire map of columns of at most ``max_len`` ``record``
    objects: a compiled ``columns_fast(wire)`` giving the columns (in ``record``'s field
    order) if the map is plainly well-formed, else None (then the columns' checkers
    give the reason). The float columns are joined into one buffer: one frombuffer and
    one finiteness test for all of them; each column is a read-only view of it."""
    specs = record._specs
    if specs[0].column_width:
        raise TypeError("a float column cannot come first (it does not give the length)")
    first = f"c_{specs[0].name}"
    lines = ["def columns_fast(wire):", "    try:"]
    lines += [f"        c_{s.name} = wire[{s.name!r}]" for s in specs]
    lines += ["    except KeyError:", "        return None"]
    lines += [
        f"    if type({first}) is not tuple or len({first}) > {max_len}:",
        "        return None",
    ]
    lines.append(f"    m = len({first})")
    tests = [test for s in specs for test in s.column_fast(f"c_{s.name}")]
    lines += [f"    if not ({' and '.join(tests)}):", "        return None"]
    floats = [s for s in specs if s.column_width]
    joined = ", ".join(f"c_{s.name}" for s in floats)
    lines.append(f"    floats = _frombuffer(b''.join(({joined},)), _F8)")
    start, few, many = 0, [], []
    for s in floats:
        stop = start + s.column_width
        part = f"[{f'{start} * m' if start else ''} : {stop} * m]"
        shape = f".reshape(m, {s.column_width})" if s.column_width > 1 else ""
        lines.append(f"    c_{s.name} = floats{part}{shape}")
        few += s.column_bounds_fast(f"min(values{part})", f"max(values{part})")
        many += s.column_bounds_fast(f"c_{s.name}.min()", f"c_{s.name}.max()")
        start = stop
    # Few values (the usual case): a finite Python sum means finite values, and Python
    # floats give the ranges (numpy's test and reductions cost a microsecond each; an
    # overflowing sum of finite values only sends a valid map down the checked path).
    lines += [f"    if {start} * m <= 256:", "        values = floats.tolist()"]
    lines += [
        f"        if not (_isfinite(sum(values)){_in_ranges(few)}):",
        "            return None",
    ]
    lines += [
        f"    elif not (_np_isfinite(floats).all(){_in_ranges(many)}):",
        "        return None",
    ]
    lines.append(f"    return {', '.join(f'c_{s.name}' for s in specs)}")
    namespace: dict[str, Any] = dict(_CODEGEN_GLOBALS)
    for spec in specs:
        namespace.update(spec.ns)
    source = "\n".join([*lines, ""])
    filename = f"<protocol.messages fast columns of {record.__name__}>"
    exec(compile(source, filename, "exec"), namespace)
    linecache.cache[filename] = (len(source), None, source.splitlines(True), filename)
    fn: Callable[[dict[str, Any]], Any] = namespace["columns_fast"]
    return fn


M = TypeVar("M", bound=Message)


@dataclass_transform(
    field_specifiers=(
        int_field, float_field, bool_field, str_field, vec2_field, ids_field,
        int_list_field, nested_field, columns_field, counts_field, plain_map_field,
    )
)  # fmt: skip
def message(key: str) -> Callable[[type[M]], type[M]]:
    """Declare a wire message: a frozen, slotted dataclass of ``*_field()`` specs.

    ``key`` is the key expression it travels on (for the docs; ``""`` if it only travels
    nested). Compiles its ``__post_init__``, decoder and encoders (see the module doc).
    """

    def declare(cls: type[M]) -> type[M]:
        cls.__post_init__ = lambda self: None  # type: ignore[attr-defined]  # compiled below
        made = dataclass(frozen=True, slots=True)(cls)
        made._key = key
        _compile(made)
        MESSAGES.append(made)
        _TOP_LEVEL.add(made)
        return made

    return declare


# ------------------------------------------------------------------------- messages


@message(key="tx/<id>")
class Beacon(Message):
    """Hello beacon of robot ``id`` (key tx/<id>): its state and limits at time ``t``.

    pos (m) and vel (m/s) in the navigation frame; range = l^R (m) > 0; radius = s_i (m)
    > 0; v_max (m/s) > 0; a_max (m/s²) > 0; seq >= 0 counts the robot's beacons;
    lmst = ids of its logical neighbours (normalised to a sorted tuple; unique, at most
    :data:`MAX_LMST`, never ``id``).
    """

    id: int = int_field()
    seq: int = int_field()
    t: float = float_field(low=0.0, unit="s")
    pos: Vec2 = vec2_field(unit="m")
    vel: Vec2 = vec2_field(unit="m/s")
    range: float = float_field(low=0.0, strict=True, unit="m")
    radius: float = float_field(low=0.0, strict=True, unit="m")
    v_max: float = float_field(low=0.0, strict=True, unit="m/s")
    a_max: float = float_field(low=0.0, strict=True, unit="m/s²")
    lmst: tuple[int, ...] = ids_field(default=())


@message(key="rx/<id>")
class RxBatch(Message):
    """Beacons the channel delivers to robot ``id`` at tick ``k`` / time ``t`` (key rx/<id>).

    At most :data:`MAX_BEACONS`; none of them is robot ``id``'s own beacon.
    """

    id: int = int_field()
    k: int = int_field()
    t: float = float_field(low=0.0, unit="s")
    beacons: tuple[Beacon, ...] = nested_field(Beacon, max_len=MAX_BEACONS, default=())


@message(key="")
class Sensed(Message):
    """An object robot sensors see within l^s: a robot or an obstacle.

    pos (m), vel (m/s) in the navigation frame (true values, as the world senses them);
    radius (m) > 0; kind is ``"robot"`` or ``"obstacle"``. Travels as a row of the
    columns of :attr:`State.sensed`.
    """

    id: int = int_field()
    kind: str = str_field(16, choices=SENSED_KINDS)
    pos: Vec2 = vec2_field(unit="m")
    vel: Vec2 = vec2_field(unit="m/s")
    radius: float = float_field(low=0.0, strict=True, unit="m")


def _frozen(arr: np.ndarray) -> np.ndarray:
    arr.setflags(write=False)
    return arr


#: kinds column -> its robot mask; a robot sees the same few patterns tick after tick
#: (bounded: only short columns, and at most 1024 of them)
_ROBOT_MASKS: dict[tuple[str, ...], np.ndarray] = {}


def _robot_mask(kinds: tuple[str, ...]) -> np.ndarray:
    """The bool column ``kind == "robot"`` of a valid kinds column, shared between
    messages: a view of bytes, so that it can never be made writable."""
    mask = _ROBOT_MASKS.get(kinds)
    if mask is None:
        mask = np.frombuffer(bytes([kind == ROBOT for kind in kinds]), dtype=bool)
        if len(kinds) <= 64 and len(_ROBOT_MASKS) < 1024:
            _ROBOT_MASKS[kinds] = mask
    return mask


class SensedSet:
    """The objects one robot senses within l^s (:attr:`State.sensed`), as columns.

    ``ids`` and ``kinds`` are tuples; ``pos`` (m, 2) m, ``vel`` (m, 2) m/s and ``radius``
    (m,) m (> 0) are read-only float64 arrays; ``robot`` (m,) bool marks the robots.
    A robot sees tens of objects every tick: as one column per field of
    :class:`Sensed` the codec checks them with a few array operations and the
    controller uses them without conversion. The columns, their checks and their wire
    form derive from :class:`Sensed`'s field specs. Iterating yields :class:`Sensed`
    objects; equality compares contents.
    """

    __slots__ = ("ids", "kinds", "pos", "radius", "robot", "vel")
    #: the attribute holding each field of Sensed, in Sensed's field order
    COLUMNS: ClassVar[tuple[str, ...]] = ("ids", "kinds", "pos", "vel", "radius")
    ids: tuple[int, ...]
    kinds: tuple[str, ...]
    pos: np.ndarray
    vel: np.ndarray
    radius: np.ndarray
    robot: np.ndarray

    def __init__(self, items: Iterable[Sensed] = ()) -> None:
        objects = _sequence(items, "sensed", MAX_SENSED)
        for item in objects:
            if not isinstance(item, Sensed):
                raise MessageError("bad_type:sensed", f"item is {type(item).__name__}")
        self._fill(
            *[spec.column_of([getattr(o, spec.name) for o in objects]) for spec in Sensed._specs]
        )

    def _fill(
        self,
        ids: tuple[int, ...],
        kinds: tuple[str, ...],
        pos: np.ndarray,
        vel: np.ndarray,
        radius: np.ndarray,
        freeze: bool = True,
    ) -> None:
        """Set the columns; ``freeze=False`` for arrays that are read-only already."""
        if freeze:
            pos, vel, radius = _frozen(pos), _frozen(vel), _frozen(radius)
        put = object.__setattr__
        put(self, "ids", ids)
        put(self, "kinds", kinds)
        put(self, "pos", pos)
        put(self, "vel", vel)
        put(self, "radius", radius)
        put(self, "robot", _robot_mask(kinds))

    def __setattr__(self, name: str, value: object) -> None:
        raise AttributeError(f"SensedSet is immutable (tried to set {name!r})")

    # Immutable: copies are the object itself; pickling rebuilds it from its objects.
    def __copy__(self) -> SensedSet:
        return self

    def __deepcopy__(self, memo: dict[int, Any]) -> SensedSet:
        return self

    def __reduce__(self) -> tuple[Any, ...]:
        return (SensedSet, (tuple(self),))

    @classmethod
    def checked(cls, value: object, own: int) -> SensedSet:
        """``value`` (a SensedSet or Sensed objects) as a SensedSet without robot ``own``."""
        sensed = value if isinstance(value, SensedSet) else SensedSet(value)  # type: ignore[arg-type]
        if own in sensed.ids:
            for item_id, is_robot in zip(sensed.ids, sensed.robot.tolist(), strict=True):
                if is_robot and item_id == own:
                    raise MessageError("bad_value:sensed", f"robot {own} senses itself")
        return sensed

    @classmethod
    def from_wire(cls, wire: object) -> SensedSet:
        """Build (and so validate) from the wire map of columns (docs/protocol.md)."""
        if type(wire) is not dict:
            raise MessageError("bad_type:sensed", f"expected map, got {type(wire).__name__}")
        columns = []
        m: int | None = None
        for key, name, check in _SENSED_COLUMN_CHECKS:
            try:
                raw = wire[key]
            except KeyError:
                raise MessageError(f"missing_field:{name}") from None
            column, m = check(raw, name, m, MAX_SENSED)
            columns.append(column)
        result = object.__new__(cls)
        result._fill(*columns)
        return result

    @classmethod
    def fast(cls, wire: object, own: int) -> SensedSet | None:
        """From a plainly well-formed wire map of columns without id ``own``, else None
        (then :meth:`from_wire` and :meth:`checked` give the reason)."""
        if type(wire) is not dict:
            return None
        columns = _sensed_columns_fast(wire)
        if columns is None or own in columns[0]:
            return None
        result = object.__new__(cls)
        result._fill(*columns, freeze=False)  # views of the wire's bytes: read-only already
        return result

    def to_wire(self) -> dict[str, Any]:
        return sensed_columns(self.ids, self.kinds, self.pos, self.vel, self.radius)

    def __len__(self) -> int:
        return len(self.ids)

    def __getitem__(self, m: int) -> Sensed:
        return Sensed(
            *[
                spec.column_item(getattr(self, column), m)
                for spec, column in zip(Sensed._specs, self.COLUMNS, strict=True)
            ]
        )

    def __iter__(self) -> Iterator[Sensed]:
        return (self[m] for m in range(len(self.ids)))

    def __eq__(self, other: object) -> bool:
        if isinstance(other, tuple | list):
            return tuple(self) == tuple(other)
        if not isinstance(other, SensedSet):
            return NotImplemented
        return (
            self.ids == other.ids
            and self.kinds == other.kinds
            and np.array_equal(self.pos, other.pos)
            and np.array_equal(self.vel, other.vel)
            and np.array_equal(self.radius, other.radius)
        )

    def __hash__(self) -> int:
        return hash((self.ids, self.kinds, self.pos.tobytes(), self.vel.tobytes()))

    def __repr__(self) -> str:
        return f"SensedSet({list(self)!r})"


#: (wire key, name in reasons, column checker) of each column, in Sensed's field order
_SENSED_COLUMN_CHECKS: Final = tuple(
    (spec.name, f"sensed.{spec.name}", spec.column_check) for spec in Sensed._specs
)
#: the wire map of columns of sensed objects: sensed_columns(ids, kinds, pos, vel, radius)
sensed_columns: Final = _columns_wire_of(Sensed)
_sensed_columns_fast: Final = _columns_fast_of(Sensed, MAX_SENSED)
_NO_SENSED: Final = SensedSet()


@message(key="state/<id>")
class State(Message):
    """World → robot ``id`` at tick ``k`` / time ``t`` (key state/<id>).

    Own odometry pos (m) and vel (m/s), navigation frame, and the objects sensed
    within l^s (at most :data:`MAX_SENSED`; never the robot itself), given as a
    :class:`SensedSet` or any sequence of :class:`Sensed` (stored as a SensedSet).
    """

    id: int = int_field()
    k: int = int_field()
    t: float = float_field(low=0.0, unit="s")
    pos: Vec2 = vec2_field(unit="m")
    vel: Vec2 = vec2_field(unit="m/s")
    sensed: SensedSet = columns_field(SensedSet, Sensed, max_len=MAX_SENSED, default=_NO_SENSED)


@message(key="cmd/<id>")
class Command(Message):
    """Robot ``id`` → world: acceleration ``u`` (m/s², navigation frame) for tick ``k``.

    beacon_seq: seq of the beacon sent on tick k, or -1; lmst: current logical
    neighbour ids (metrics); tx_radius (m) >= 0: distance to the farthest logical
    neighbour; solve_ms >= 0 (0 when no program was solved); slack_active: the
    safety slack was non-zero; status: short solver/controller status (<= 64 chars);
    gain = Σ b_ij in [0, 1 + 1e-6]; net_change: eq. 15 estimate of Δn_i.
    """

    id: int = int_field()
    k: int = int_field()
    u: Vec2 = vec2_field(unit="m/s²")
    beacon_seq: int = int_field(low=-1, default=-1)
    lmst: tuple[int, ...] = ids_field(default=())
    tx_radius: float = float_field(low=0.0, high=MAX_DISTANCE_M, unit="m", default=0.0)
    solve_ms: float = float_field(low=0.0, high=MAX_SOLVE_MS, unit="ms", default=0.0)
    slack_active: bool = bool_field(default=False)
    status: str = str_field(MAX_STATUS_CHARS, default="ok")
    gain: float = float_field(low=0.0, high=GAIN_MAX, default=0.0)
    net_change: float = float_field(default=0.0)


@message(key="clock")
class Clock(Message):
    """World → all (key clock): tick ``k`` starts at time ``t`` (s); step ``dt`` (s) > 0."""

    k: int = int_field()
    t: float = float_field(low=0.0, unit="s")
    dt: float = float_field(low=0.0, strict=True, unit="s")


@message(key="ctl/shutdown, ctl/shutdown/<id>, ctl/restart/<id>")
class Shutdown(Message):
    """Control: every process (or robot ``<id>``'s agent) stops, or restarts;
    ``reason`` is for the log: :data:`SHUTDOWN_DONE` after the run's last tick,
    anything else when the run ends early."""

    reason: str = str_field(MAX_TEXT_CHARS)


@message(key="ctl/progress")
class Progress(Message):
    """Control (ctl/progress): the world reached tick ``k`` / time ``t`` of ``total_k``,
    with the contact events (``collisions``) and deadline misses counted so far."""

    k: int = int_field()
    t: float = float_field(low=0.0, unit="s")
    total_k: int = int_field()
    collisions: int = int_field(default=0)
    deadline_misses: int = int_field(default=0)


@message(key="ctl/done")
class Done(Message):
    """Control (ctl/done): the run ended (``ok`` or not, why) and wrote ``out_dir``."""

    ok: bool = bool_field()
    reason: str = str_field(MAX_TEXT_CHARS)
    out_dir: str = str_field(MAX_PATH_CHARS)


@message(key="ctl/agent_exit")
class AgentExit(Message):
    """Control (ctl/agent_exit): the supervisor saw the agent process of robots ``ids`` end.

    ``status`` as ``subprocess`` reports it (the exit code, or minus the signal number);
    ``restarting``: a fresh agent process is being started for them.
    """

    ids: tuple[int, ...] = int_list_field(max_len=MAX_BEACONS)
    status: int = int_field(low=-MAX_INT)
    restarting: bool = bool_field()


@message(key="ctl/agent_lost")
class AgentLost(Message):
    """Control (ctl/agent_lost): the world failed robot ``id`` while its agent process
    may still run (it stopped answering, or its liveliness token went); ``reason`` is
    the world's. The launcher, which owns the process, ends it, so that its failure
    policy applies (a fresh agent under ``restart``) and a hung process cannot come
    back as the failed robot's agent."""

    id: int = int_field()
    reason: str = str_field(MAX_TEXT_CHARS)


@message(key="ctl/inject")
class Inject(Message):
    """Control (ctl/inject): apply ``event`` (a scenario event table without its time,
    see world/inject.py) at the world's next tick; answer on ctl/inject/ack with
    ``request`` (a client-chosen id)."""

    request: str = str_field(MAX_KEY_CHARS)
    event: dict[str, Any] = plain_map_field()


@message(key="ctl/inject/ack")
class InjectAck(Message):
    """Control (ctl/inject/ack): the world's answer to :class:`Inject` ``request``.

    ``ok`` False: rejected, nothing changed, ``message`` says why. ``ok`` True: applied
    at tick ``k`` (time ``t``, s); ``message`` describes what was applied.
    """

    request: str = str_field(MAX_KEY_CHARS)
    ok: bool = bool_field()
    message: str = str_field(MAX_TEXT_CHARS)
    k: int = int_field(low=-1)
    t: float = float_field(low=0.0, unit="s")


@message(key="ctl/ready/<id>")
class Ready(Message):
    """Control (ctl/ready/<id>, sealed with robot ``id``'s key): the agent of robot
    ``id`` is ready, and ``digest`` is the SHA-256 (hex) of the configuration it
    resolved (deploy.config.role_digest). An agent process sends one for each of its
    robots, each time it sees the world arrive (a message speaks for the one robot whose
    key seals it: a process cannot announce robots it holds no key of); the world
    refuses an agent whose digest is not its own (SPEC §10, "Configuration agreement").
    ``process`` names the process (``host:pid``), so that two processes serving the same
    robot are told apart."""

    id: int = int_field()
    digest: str = str_field(DIGEST_CHARS)
    process: str = str_field(MAX_TEXT_CHARS, default="")


@message(key="ctl/report/<id>")
class AgentReport(Message):
    """Control (ctl/report/<id>, sealed with robot ``id``'s key): what the agent of robot
    ``id`` counted, sent once when it shuts down: the beacons and commands it published
    and the messages dropped (``dropped``: reason -> count). An agent process sends one
    for each of its robots; the drops are the process's (its transport drops before it
    knows a robot), so they travel in the report of its first robot only."""

    id: int = int_field()
    beacons: int = int_field()
    commands: int = int_field()
    dropped: dict[str, int] = counts_field(MAX_REPORTED_REASONS)


# ------------------------------------------------------------------------------ docs


def schema_table_markdown() -> str:
    """The table of every message type for docs/protocol.md, from the declarations."""
    lines = [
        "| message | key (under `swarm/<run>/`) | fields in wire order (then `v`) |",
        "|---|---|---|",
    ]
    for cls in MESSAGES:
        items = []
        defaults = {f.name: f.default for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
        for spec in cls._specs:
            text = f"`{spec.name}` {spec.describe()}"
            default = defaults[spec.name]
            if default is not dataclasses.MISSING and not isinstance(default, SensedSet):
                text += f" (defaults to `{default!r}` in code)"
            items.append(text)
        key = ", ".join(f"`{k.strip()}`" for k in cls._key.split(",")) if cls._key else "—"
        lines.append(f"| `{cls.__name__}` | {key} | {'; '.join(items)} |")
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------- codec


def encode(msg: Message) -> bytes:
    """The msgpack payload of ``msg`` (a map with ``v`` = :data:`SCHEMA_VERSION`)."""
    if type(msg) not in _TOP_LEVEL:
        raise TypeError(f"not a wire message: {type(msg).__name__}")
    return msg._encode()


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
    physics. This producer-side encoder (compiled from State's specs) skips the
    objects (its input is the world's own finite arrays) and yields byte-identical
    payloads (tested); receivers still decode and validate everything.
    """
    packed: bytes = State._pack_trusted(  # type: ignore[attr-defined]
        robot_id, k, t, pos, vel, sensed_ids, sensed_kinds, sensed_pos, sensed_vel, sensed_radius
    )
    return packed


def pack_nested_beacon(beacon: Beacon) -> bytes:
    """The msgpack bytes of ``beacon`` as an element of an RxBatch (a map without ``v``).

    The world delivers each beacon to about ten receivers per tick; packing it once and
    splicing the bytes (:func:`encode_rx_batch`) avoids packing it ten times.
    """
    return beacon._pack_nested()


def encode_rx_batch(robot_id: int, k: int, t: float, packed_beacons: Sequence[bytes]) -> bytes:
    """The bytes of ``encode(RxBatch(robot_id, k, t, beacons))`` from beacons packed by
    :func:`pack_nested_beacon` (byte-identical, tested).

    msgpack is a concatenation format: a map header, the keys and values in order, and
    inside ``beacons`` an array header followed by the elements' bytes. The producer
    (the world) vouches for the beacons (each was decoded and validated on arrival, and
    none is robot ``robot_id``'s own); receivers decode and validate everything.
    """
    packed: bytes = RxBatch._pack_trusted(robot_id, k, t, packed_beacons)  # type: ignore[attr-defined]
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
    # bytes first: the union below is built at each call (0.1 µs)
    if type(payload) is not bytes and not isinstance(payload, bytes | bytearray | memoryview):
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

    def add(self, reason: str, n: int = 1) -> int:
        """Count ``n`` (one) drops for ``reason``; returns the new count for that reason."""
        count = self._counts.get(reason, 0) + n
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
