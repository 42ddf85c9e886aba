"""Wire codec (protocol.messages) and key expressions (protocol.keys).

Round-trip table of every message, Hypothesis round trips (bit-exact floats), hostile
payloads (each with its reason, counted by decode_or_count), and the property that
decoding arbitrary bytes or arbitrary msgpack objects raises nothing but DecodeError.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import struct
import sys
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from protocol import keys
from protocol.messages import (
    MAX_BEACONS,
    MAX_DISTANCE_M,
    MAX_LMST,
    MAX_PAYLOAD_BYTES,
    MAX_SOLVE_MS,
    MESSAGES,
    SCHEMA_VERSION,
    AgentExit,
    AgentLost,
    AgentReport,
    BadMessageCounter,
    Beacon,
    Clock,
    Command,
    DecodeError,
    Done,
    Inject,
    InjectAck,
    Message,
    MessageError,
    Progress,
    Ready,
    RxBatch,
    Sensed,
    Shutdown,
    State,
    decode,
    decode_or_count,
    encode,
    schema_table_markdown,
)

ALL_TYPES: list[type[Message]] = [
    Beacon, RxBatch, Sensed, State, Command, Clock, Shutdown, Progress, Done, AgentExit,
    AgentLost, Inject, InjectAck, AgentReport, Ready,
]  # fmt: skip

BEACON = Beacon(
    id=3,
    seq=17,
    t=12.5,
    pos=(1.25, -3.5),
    vel=(1.0, 2.0),
    range=6.0,
    radius=0.1,
    v_max=2.0,
    a_max=0.1,
    lmst=(1, 7, 12),
)

SAMPLES: list[Message] = [
    BEACON,
    Beacon(0, 0, 0.0, (0.0, 0.0), (0.0, 0.0), 1.0, 0.5, 1.0, 1.0),
    RxBatch(5, 42, 4.2, (BEACON, dataclasses.replace(BEACON, id=9, lmst=(3,)))),
    RxBatch(5, 0, 0.0),
    Sensed(2, "robot", (1.0, 2.0), (-0.5, 0.25), 0.1),
    Sensed(1000, "obstacle", (10.0, -2.0), (0.0, 0.0), 1.5),
    State(
        4,
        7,
        0.7,
        (3.0, 4.0),
        (1.5, -1.0),
        (Sensed(2, "robot", (1.0, 2.0), (0.0, 1.0), 0.1), Sensed(4, "obstacle", (0, 0), (0, 0), 2)),
    ),
    Command(
        id=3,
        k=8,
        u=(0.05, -0.08),
        beacon_seq=17,
        lmst=(1, 7),
        tx_radius=4.5,
        solve_ms=0.21,
        slack_active=True,
        status="optimal",
        gain=1.0 + 1e-7,
        net_change=-0.75,
    ),
    Command(id=0, k=0, u=(0.0, 0.0)),
    Clock(k=100, t=10.0, dt=0.1),
    Shutdown("user pressed ^C"),
    Progress(k=50, t=5.0, total_k=600),
    Done(ok=False, reason="deadline misses", out_dir="/tmp/run-1"),
    AgentExit(ids=(3, 1, 2), status=-9, restarting=True),
    AgentExit(ids=(), status=0, restarting=False),
    AgentLost(id=4, reason="missed 3 consecutive deadlines"),
    Inject("req-1", {"type": "channel", "channel": {"loss": "bernoulli", "p": 0.1}, "ids": [1]}),
    InjectAck("req-1", True, "channel: bernoulli p=0.1", 42, 4.2),
    InjectAck("req-2", False, "unknown robot 99", -1, 0.0),
    AgentReport(id=0, beacons=120, commands=360, dropped={"bad_mac": 3, "replayed": 1}),
    AgentReport(id=7, beacons=0, commands=0, dropped={}),
    Ready(id=5, digest="0f" * 32, process="m2:4242"),
]


def float_bits(value: Any) -> Any:
    """The value with every float replaced by its IEEE-754 bytes (bit-exact compare)."""
    if isinstance(value, float):
        return ("f64", struct.pack("<d", value))
    if isinstance(value, Message):
        return (type(value).__name__, float_bits(dataclasses.astuple(value)))
    if isinstance(value, dict):
        return sorted((k, float_bits(v)) for k, v in value.items())
    if isinstance(value, tuple | list):
        return tuple(float_bits(v) for v in value)
    return value


def reason_of(payload: bytes, expected: type[Message]) -> str:
    with pytest.raises(DecodeError) as info:
        decode(payload, expected)
    return info.value.reason


def wire_of(msg: Message) -> dict[str, Any]:
    return msgpack.unpackb(encode(msg), raw=False)  # type: ignore[no-any-return]


def pack(obj: Any) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)  # type: ignore[no-any-return]


# ------------------------------------------------------------------ round-trip table


@pytest.mark.parametrize("msg", SAMPLES, ids=lambda m: type(m).__name__)
def test_round_trip_table(msg: Message) -> None:
    payload = encode(msg)
    back = decode(payload, type(msg))
    assert back == msg
    assert type(back) is type(msg)
    assert float_bits(back) == float_bits(msg)
    assert encode(back) == payload


def test_every_message_type_is_in_the_table() -> None:
    assert {type(m) for m in SAMPLES} == set(ALL_TYPES)


def test_beacon_wire_map_has_exactly_the_spec_fields() -> None:
    wire = wire_of(BEACON)
    assert set(wire) == {
        "v", "id", "seq", "t", "pos", "vel", "range", "radius", "v_max", "a_max", "lmst",
    }  # fmt: skip
    assert wire["v"] == SCHEMA_VERSION == 2
    assert wire["pos"] == [1.25, -3.5]
    assert wire["lmst"] == [1, 7, 12]


def test_floats_travel_as_float64() -> None:
    payload = encode(Clock(k=1, t=0.1, dt=0.1))
    # msgpack float64 marker 0xcb followed by the 8 big-endian bytes of 0.1
    assert b"\xcb" + struct.pack(">d", 0.1) in payload
    assert b"\xca" not in payload  # no float32


def test_nested_messages_carry_no_version() -> None:
    wire = wire_of(SAMPLES[2])
    assert all("v" not in beacon for beacon in wire["beacons"])


def test_unknown_fields_are_ignored() -> None:
    wire = wire_of(BEACON)
    wire["future_field"] = {"anything": [1, 2, 3]}
    wire["vel_covariance"] = [0.1, 0.0, 0.0, 0.1]
    assert decode(pack(wire), Beacon) == BEACON


# ----------------------------------------------------------------------- hypothesis

finite = st.floats(allow_nan=False, allow_infinity=False)
nonneg = st.floats(min_value=0.0, allow_nan=False, allow_infinity=False)
positive = st.floats(min_value=5e-324, allow_nan=False, allow_infinity=False)
ids = st.integers(min_value=0, max_value=2**63 - 1)
small_ids = st.integers(min_value=0, max_value=10_000)
vec2 = st.tuples(finite, finite)


@st.composite
def beacons(draw: st.DrawFn, robot_id: int | None = None) -> Beacon:
    own = draw(small_ids) if robot_id is None else robot_id
    lmst = draw(st.sets(small_ids.filter(lambda i: i != own), max_size=MAX_LMST))
    return Beacon(
        own,
        draw(ids),
        draw(nonneg),
        draw(vec2),
        draw(vec2),
        draw(positive),
        draw(positive),
        draw(positive),
        draw(positive),
        tuple(lmst),
    )


@st.composite
def rx_batches(draw: st.DrawFn) -> RxBatch:
    own = draw(small_ids)
    items = draw(st.lists(beacons(), max_size=8).map(lambda bs: [b for b in bs if b.id != own]))
    return RxBatch(own, draw(ids), draw(nonneg), tuple(items))


sensed = st.builds(Sensed, small_ids, st.sampled_from(["robot", "obstacle"]), vec2, vec2, positive)


@st.composite
def states(draw: st.DrawFn) -> State:
    own = draw(small_ids)
    items = [s for s in draw(st.lists(sensed, max_size=8)) if s.kind == "obstacle" or s.id != own]
    return State(own, draw(ids), draw(nonneg), draw(vec2), draw(vec2), tuple(items))


@st.composite
def commands(draw: st.DrawFn) -> Command:
    own = draw(small_ids)
    return Command(
        own,
        draw(ids),
        draw(vec2),
        draw(st.integers(min_value=-1, max_value=2**63 - 1)),
        tuple(draw(st.sets(small_ids.filter(lambda i: i != own), max_size=MAX_LMST))),
        draw(st.floats(min_value=0.0, max_value=MAX_DISTANCE_M)),
        draw(st.floats(min_value=0.0, max_value=MAX_SOLVE_MS)),
        draw(st.booleans()),
        draw(st.text(max_size=64)),
        draw(st.floats(min_value=0.0, max_value=1.0 + 1e-6)),
        draw(finite),
    )


channel_values = st.one_of(
    st.booleans(), st.integers(-(2**63) + 1, 2**63 - 1), finite, st.text(max_size=100)
)
any_message = st.one_of(
    beacons(),
    rx_batches(),
    sensed,
    states(),
    commands(),
    st.builds(Clock, ids, nonneg, positive),
    st.builds(Shutdown, st.text(max_size=200)),
    st.builds(Progress, ids, nonneg, ids),
    st.builds(Done, st.booleans(), st.text(max_size=200), st.text(max_size=300)),
    st.builds(
        AgentExit,
        st.lists(ids, max_size=20).map(tuple),
        st.integers(-(2**63) + 1, 2**63 - 1),
        st.booleans(),
    ),
    st.builds(
        Inject,
        st.text(max_size=64),
        st.dictionaries(st.text(max_size=64), channel_values, max_size=32),
    ),
    st.builds(
        InjectAck,
        st.text(max_size=64),
        st.booleans(),
        st.text(max_size=200),
        st.integers(-1, 2**63 - 1),
        nonneg,
    ),
)


@given(any_message)
def test_hypothesis_round_trip_is_bit_exact(msg: Message) -> None:
    back = decode(encode(msg), type(msg))
    assert back == msg
    assert float_bits(back) == float_bits(msg)


@given(st.floats(allow_nan=False, allow_infinity=False))
def test_every_finite_float_survives_bit_exactly(x: float) -> None:
    back = decode(encode(Command(1, 2, (x, -x), net_change=x)), Command)
    assert struct.pack("<d", back.u[0]) == struct.pack("<d", x)
    assert struct.pack("<d", back.u[1]) == struct.pack("<d", -x)
    assert math.copysign(1.0, back.net_change) == math.copysign(1.0, x)


def test_negative_zero_and_subnormals_survive() -> None:
    tiny = 5e-324
    back = decode(encode(Command(1, 2, (-0.0, tiny), net_change=-tiny)), Command)
    assert math.copysign(1.0, back.u[0]) == -1.0
    assert back.u[1] == tiny
    assert back.net_change == -tiny


# --------------------------------------------------------------------------- hostile


DELETE = object()


def patched(msg: Message, **changes: Any) -> bytes:
    """The payload of ``msg`` with some wire fields replaced (or DELETEd)."""
    wire = wire_of(msg)
    for name, value in changes.items():
        if value is DELETE:
            del wire[name]
        else:
            wire[name] = value
    return pack(wire)


def beacon_wire(**changes: Any) -> bytes:
    return patched(BEACON, **changes)


def raw(**fields: Any) -> bytes:
    """A hand-made payload with the current schema version."""
    return pack({"v": SCHEMA_VERSION, **fields})


CMD, RX, EMPTY_RX, SENSED, STATE, CLOCK = (SAMPLES[i] for i in (7, 2, 3, 4, 6, 9))
F8 = struct.pack("<d", 1.0)


def f8(*values: float) -> bytes:
    return struct.pack(f"<{len(values)}d", *values)


def sensed_wire(**changes: Any) -> bytes:
    """The payload of STATE with some columns of its sensed objects replaced (or DELETEd)."""
    wire = wire_of(STATE)
    for name, value in changes.items():
        if value is DELETE:
            del wire["sensed"][name]
        else:
            wire["sensed"][name] = value
    return pack(wire)


BAD_BEACON = {**wire_of(BEACON), "vel": [0.0, math.inf]}
OTHER = dataclasses.replace(BEACON, id=9, lmst=(3,))
MANY_BEACONS = [wire_of(BEACON)] * (MAX_BEACONS + 1)
BIG_CHANNEL = {f"k{i}": i for i in range(33)}

HOSTILE: list[tuple[str, bytes, type[Message], str]] = [
    ("bool for int", beacon_wire(id=True), Beacon, "bad_type:id"),
    ("bool for float", beacon_wire(t=False), Beacon, "bad_type:t"),
    ("float for int", beacon_wire(seq=1.0), Beacon, "bad_type:seq"),
    ("str for float", beacon_wire(range="6.0"), Beacon, "bad_type:range"),
    ("bytes for float", beacon_wire(radius=b"\x00"), Beacon, "bad_type:radius"),
    ("list of 3 for 2-vector", beacon_wire(pos=[1.0, 2.0, 3.0]), Beacon, "bad_shape:pos"),
    ("list of 1 for 2-vector", beacon_wire(vel=[1.0]), Beacon, "bad_shape:vel"),
    ("str for 2-vector", beacon_wire(pos="xy"), Beacon, "bad_type:pos"),
    ("map for 2-vector", beacon_wire(pos={"x": 1.0, "y": 2.0}), Beacon, "bad_type:pos"),
    ("nested 2-vector", beacon_wire(pos=[[1.0], 2.0]), Beacon, "bad_type:pos"),
    ("nil for 2-vector", beacon_wire(vel=None), Beacon, "bad_type:vel"),
    ("NaN", beacon_wire(vel=[math.nan, 0.0]), Beacon, "non_finite:vel"),
    ("inf", beacon_wire(range=math.inf), Beacon, "non_finite:range"),
    ("-inf", beacon_wire(t=-math.inf), Beacon, "non_finite:t"),
    ("missing field", beacon_wire(pos=DELETE), Beacon, "missing_field:pos"),
    ("missing version", beacon_wire(v=DELETE), Beacon, "missing_field:v"),
    ("wrong version", beacon_wire(v=SCHEMA_VERSION + 1), Beacon, "bad_version"),
    ("previous version", beacon_wire(v=1), Beacon, "bad_version"),
    ("str version", beacon_wire(v="1"), Beacon, "bad_version"),
    ("bool version", beacon_wire(v=True), Beacon, "bad_version"),
    ("negative id", beacon_wire(id=-1), Beacon, "out_of_range:id"),
    ("uint64 seq", beacon_wire(seq=2**64 - 1), Beacon, "out_of_range:seq"),
    ("negative time", beacon_wire(t=-0.5), Beacon, "out_of_range:t"),
    ("zero range", beacon_wire(range=0.0), Beacon, "out_of_range:range"),
    ("negative a_max", beacon_wire(a_max=-0.1), Beacon, "out_of_range:a_max"),
    ("lmst contains self", beacon_wire(lmst=[1, 3]), Beacon, "bad_value:lmst"),
    ("lmst duplicates", beacon_wire(lmst=[1, 1]), Beacon, "bad_value:lmst"),
    ("lmst too long", beacon_wire(lmst=list(range(4, 5 + MAX_LMST))), Beacon, "too_long:lmst"),
    ("lmst not a list", beacon_wire(lmst=7), Beacon, "bad_type:lmst"),
    ("lmst of 3 contains self", beacon_wire(lmst=[1, 2, 3]), Beacon, "bad_value:lmst"),
    ("lmst of 3 duplicates", beacon_wire(lmst=[1, 5, 5]), Beacon, "bad_value:lmst"),
    ("lmst of 3 with a bool", beacon_wire(lmst=[True, 4, 5]), Beacon, "bad_type:lmst"),
    ("lmst of 3 too big", beacon_wire(lmst=[4, 5, 2**63]), Beacon, "out_of_range:lmst"),
    ("lmst of 2 negative", beacon_wire(lmst=[-1, 4]), Beacon, "out_of_range:lmst"),
    ("lmst of floats", beacon_wire(lmst=[1.0]), Beacon, "bad_type:lmst"),
    ("top-level array", pack([1, 3, 17]), Beacon, "not_a_map"),
    ("top-level nil", pack(None), Beacon, "not_a_map"),
    ("empty payload", b"", Beacon, "malformed_msgpack"),
    ("truncated", encode(BEACON)[:-5], Beacon, "malformed_msgpack"),
    ("trailing bytes", encode(BEACON) + b"\xc0", Beacon, "malformed_msgpack"),
    ("reserved byte 0xc1", b"\xc1", Beacon, "malformed_msgpack"),
    ("invalid utf-8", b"\x81\xa2\xff\xfe\x01", Beacon, "malformed_msgpack"),
    ("non-str map key", b"\x81\x01\x02", Beacon, "malformed_msgpack"),
    ("deeply nested", b"\x91" * 200_000 + b"\xc0", Beacon, "too_deep"),
    ("oversized", b"\xc4" + b"\x00" * (MAX_PAYLOAD_BYTES + 1), Beacon, "too_large"),
    ("huge list", raw(lmst=[0] * 100_000), Beacon, "too_long"),
    ("huge map", pack({f"k{i}": i for i in range(1000)}), Beacon, "too_long"),
    ("ext type", pack(msgpack.ExtType(3, b"abcd")), Beacon, "unsupported_ext"),
    ("bin for str", patched(CMD, status=b"ok"), Command, "bad_type:status"),
    ("long status", patched(CMD, status="x" * 65), Command, "too_long:status"),
    ("int for bool", patched(CMD, slack_active=1), Command, "bad_type:slack_active"),
    ("gain above 1", patched(CMD, gain=1.01), Command, "out_of_range:gain"),
    ("negative gain", patched(CMD, gain=-0.01), Command, "out_of_range:gain"),
    ("beacon_seq -2", patched(CMD, beacon_seq=-2), Command, "out_of_range:beacon_seq"),
    ("negative solve_ms", patched(CMD, solve_ms=-1.0), Command, "out_of_range:solve_ms"),
    ("solve_ms of 1e308", patched(CMD, solve_ms=1e308), Command, "out_of_range:solve_ms"),
    ("tx_radius of 1e308", patched(CMD, tx_radius=1e308), Command, "out_of_range:tx_radius"),
    ("nan net_change", patched(CMD, net_change=math.nan), Command, "non_finite:net_change"),
    ("nested beacon not a map", patched(RX, beacons=[1]), RxBatch, "bad_type:beacons"),
    ("nested beacon bad field", patched(RX, beacons=[BAD_BEACON]), RxBatch, "non_finite:vel"),
    ("own beacon in batch", patched(RX, id=3), RxBatch, "bad_value:beacons"),
    ("own beacon after another", patched(RX, id=3, beacons=[wire_of(OTHER), wire_of(BEACON)]),
     RxBatch, "bad_value:beacons"),
    # Every beacon is decoded before the own-id test (the reason names the bad field).
    ("bad beacon after own", patched(RX, id=3, beacons=[wire_of(BEACON), BAD_BEACON]),
     RxBatch, "non_finite:vel"),
    ("beacons not a list", patched(RX, beacons=7), RxBatch, "bad_type:beacons"),
    ("beacons missing", patched(RX, beacons=DELETE), RxBatch, "missing_field:beacons"),
    ("too many beacons", patched(EMPTY_RX, beacons=MANY_BEACONS), RxBatch, "too_long:beacons"),
    ("unknown kind", patched(SENSED, kind="tree"), Sensed, "bad_value:kind"),
    ("robot senses itself", patched(STATE, id=2), State, "bad_value:sensed"),
    ("sensed not a map", patched(STATE, sensed=[1, 2]), State, "bad_type:sensed"),
    ("sensed column missing", sensed_wire(vel=DELETE), State, "missing_field:sensed.vel"),
    ("sensed ids of bools", sensed_wire(id=[True, 4]), State, "bad_type:sensed.id"),
    ("sensed negative id", sensed_wire(id=[-1, 4]), State, "out_of_range:sensed.id"),
    ("sensed ids not a list", sensed_wire(id=3), State, "bad_type:sensed.id"),
    ("sensed kinds short", sensed_wire(kind=["robot"]), State, "bad_shape:sensed.kind"),
    ("sensed unknown kind", sensed_wire(kind=["robot", "tree"]), State, "bad_value:sensed.kind"),
    ("sensed pos as list", sensed_wire(pos=[1.0, 2.0, 0.0, 0.0]), State, "bad_type:sensed.pos"),
    ("sensed pos short", sensed_wire(pos=F8 * 3), State, "bad_shape:sensed.pos"),
    ("sensed vel NaN", sensed_wire(vel=f8(0.0, math.nan, 0, 0)), State, "non_finite:sensed.vel"),
    ("sensed zero radius", sensed_wire(radius=f8(0.1, 0.0)), State, "out_of_range:sensed.radius"),
    ("zero dt", patched(CLOCK, dt=0.0), Clock, "out_of_range:dt"),
    ("sensed kind a map", sensed_wire(kind=[{}, "robot"]), State, "bad_type:sensed.kind"),
    ("sensed kind an int", sensed_wire(kind=[1, "robot"]), State, "bad_type:sensed.kind"),
    ("event not a map", raw(request="r", event=[1, 2]), Inject, "bad_type:event"),
    ("event nan value", raw(request="r", event={"p": math.nan}), Inject, "non_finite:event"),
    ("event too big", raw(request="r", event=BIG_CHANNEL), Inject, "too_long:event"),
    ("event bin value", raw(request="r", event={"p": b"x"}), Inject, "bad_type:event"),
    ("ack k below -1", raw(request="r", ok=True, message="", k=-2, t=0.0), InjectAck,
     "out_of_range:k"),
    ("exit ids negative", raw(ids=[1, -1], status=0, restarting=False), AgentExit,
     "out_of_range:ids"),
    ("exit ids not a list", raw(ids=1, status=0, restarting=False), AgentExit, "bad_type:ids"),
    ("done ok as int", raw(ok=1, reason="", out_dir=""), Done, "bad_type:ok"),
    ("shutdown reason nil", raw(reason=None), Shutdown, "bad_type:reason"),
    ("progress missing", raw(k=1, t=0.0), Progress, "missing_field:total_k"),
]  # fmt: skip


@pytest.mark.parametrize(
    ("payload", "expected", "reason"),
    [case[1:] for case in HOSTILE],
    ids=[case[0] for case in HOSTILE],
)
def test_hostile_payload_gives_its_reason_and_is_counted(
    payload: bytes, expected: type[Message], reason: str, caplog: pytest.LogCaptureFixture
) -> None:
    assert reason_of(payload, expected) == reason
    counter = BadMessageCounter()
    log = logging.getLogger("test.hostile")
    with caplog.at_level(logging.WARNING, logger="test.hostile"):
        assert decode_or_count(payload, expected, counter, log, source="swarm/r/tx/3") is None
    assert counter.count(reason) == 1
    assert counter.total == 1
    assert len(caplog.records) == 1
    assert reason in caplog.records[0].getMessage()
    assert "swarm/r/tx/3" in caplog.records[0].getMessage()


def test_bad_version_says_which_version_was_seen() -> None:
    with pytest.raises(DecodeError) as info:
        decode(beacon_wire(v=7), Beacon)
    assert info.value.reason == "bad_version"
    assert "7" in str(info.value)
    assert f"expected {SCHEMA_VERSION}" in str(info.value)


def test_decode_error_is_a_value_error() -> None:
    assert issubclass(DecodeError, ValueError)
    assert issubclass(DecodeError, MessageError)


def test_non_bytes_payload_is_a_decode_error() -> None:
    with pytest.raises(DecodeError) as info:
        decode("not bytes", Beacon)  # type: ignore[arg-type]
    assert info.value.reason == "bad_type:payload"


def test_decode_accepts_int_for_float_as_float() -> None:
    back = decode(beacon_wire(t=12, range=6), Beacon)
    assert type(back.t) is float
    assert back.t == 12.0
    assert back == dataclasses.replace(BEACON, t=12.0, range=6.0)


def test_decoding_as_another_type_fails_cleanly() -> None:
    assert reason_of(encode(BEACON), State) == "missing_field:k"
    assert reason_of(encode(Clock(1, 0.1, 0.1)), Beacon) == "missing_field:id"


def test_decode_rejects_a_non_message_type() -> None:
    with pytest.raises(TypeError):
        decode(encode(BEACON), dict)  # type: ignore[type-var]


def scalars() -> st.SearchStrategy[Any]:
    return st.one_of(
        st.none(),
        st.booleans(),
        st.integers(min_value=-(2**63), max_value=2**64 - 1),
        st.floats(),
        st.text(max_size=20),
        st.binary(max_size=20),
    )


msgpack_objects = st.recursive(
    scalars(),
    lambda children: st.one_of(
        st.lists(children, max_size=5),
        st.dictionaries(st.text(max_size=10), children, max_size=5),
    ),
    max_leaves=30,
)


@settings(max_examples=300, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=512), st.sampled_from(ALL_TYPES))
def test_arbitrary_bytes_raise_only_decode_error(payload: bytes, expected: type[Message]) -> None:
    try:
        msg = decode(payload, expected)
    except DecodeError as exc:
        assert exc.reason
        return
    assert isinstance(msg, expected)


@settings(max_examples=300, suppress_health_check=[HealthCheck.too_slow])
@given(msgpack_objects, st.sampled_from(ALL_TYPES))
def test_arbitrary_msgpack_objects_raise_only_decode_error(
    obj: Any, expected: type[Message]
) -> None:
    try:
        msg = decode(pack(obj), expected)
    except DecodeError:
        return
    assert isinstance(msg, expected)


@settings(max_examples=400)
@given(st.sampled_from(SAMPLES), st.data())
def test_one_corrupted_field_is_rejected_or_valid(msg: Message, data: st.DataObject) -> None:
    wire = wire_of(msg)
    name = data.draw(st.sampled_from(sorted(wire)))
    wire[name] = data.draw(msgpack_objects)
    counter = BadMessageCounter()
    result = decode_or_count(pack(wire), type(msg), counter, logging.getLogger("test.fuzz"))
    if result is None:
        assert counter.total == 1
    else:
        assert counter.total == 0
        assert isinstance(result, type(msg))
        assert decode(encode(result), type(msg)) == result  # a valid message re-encodes


# ---------------------------------------------------------- construction validation


def test_constructor_validates_and_names_the_field() -> None:
    with pytest.raises(ValueError, match="radius"):
        dataclasses.replace(BEACON, radius=0.0)
    with pytest.raises(MessageError) as info:
        dataclasses.replace(BEACON, vel=(1.0, math.nan))
    assert info.value.reason == "non_finite:vel"
    with pytest.raises(MessageError) as info:
        Command(1, 1, (0.0, 0.0), status="s" * 65)
    assert info.value.reason == "too_long:status"
    with pytest.raises(MessageError) as info:
        RxBatch(1, 1, 0.0, (State(1, 1, 0.0, (0, 0), (0, 0)),))  # type: ignore[arg-type]
    assert info.value.reason == "bad_type:beacons"


def test_constructor_normalises_numpy_and_sets() -> None:
    msg = Beacon(
        np.int64(3),  # type: ignore[arg-type]
        np.uint32(17),  # type: ignore[arg-type]
        np.float64(12.5),
        np.array([1.25, -3.5]),  # type: ignore[arg-type]
        np.array([1.0, 2.0], dtype=np.float32),  # type: ignore[arg-type]
        6,
        0.1,
        2.0,
        0.1,
        {12, 1, 7},  # type: ignore[arg-type]
    )
    assert msg == BEACON
    assert type(msg.id) is int
    assert all(type(x) is float for x in (*msg.pos, *msg.vel, msg.t, msg.range))
    assert msg.lmst == (1, 7, 12)
    assert encode(msg) == encode(BEACON)


def test_constructor_rejects_numpy_bool_and_2d_arrays() -> None:
    with pytest.raises(MessageError):
        Command(1, 1, np.zeros((2, 2)))  # type: ignore[arg-type]
    with pytest.raises(MessageError):
        Clock(np.True_, 0.0, 0.1)  # type: ignore[arg-type]


def test_inject_copies_its_map() -> None:
    source: dict[str, Any] = {"type": "channel", "channel": {"p": 0.2}}
    msg = Inject("r", source)
    source["channel"]["p"] = 0.9
    assert msg.event == {"type": "channel", "channel": {"p": 0.2}}


def test_messages_are_frozen() -> None:
    with pytest.raises(dataclasses.FrozenInstanceError):
        BEACON.id = 4  # type: ignore[misc]


# ------------------------------------------------------------- bad-message counter


def test_counter_counts_by_reason() -> None:
    counter = BadMessageCounter()
    log = logging.getLogger("test.counter")
    for payload in [b"", b"", pack([1]), beacon_wire(v=3)]:
        assert decode_or_count(payload, Beacon, counter, log) is None
    assert decode_or_count(encode(BEACON), Beacon, counter, log) == BEACON
    assert counter.as_dict() == {"bad_version": 1, "malformed_msgpack": 2, "not_a_map": 1}
    assert counter.total == 4
    assert counter.count("too_large") == 0


def test_logging_is_rate_limited_per_reason(caplog: pytest.LogCaptureFixture) -> None:
    now = [100.0]
    counter = BadMessageCounter(log_interval_s=10.0, clock=lambda: now[0])
    log = logging.getLogger("test.ratelimit")
    with caplog.at_level(logging.WARNING, logger="test.ratelimit"):
        for _ in range(5):
            decode_or_count(b"", Beacon, counter, log)
        decode_or_count(pack([]), Beacon, counter, log)  # another reason: logged at once
        assert len(caplog.records) == 2
        now[0] += 10.0
        decode_or_count(b"", Beacon, counter, log)
    assert len(caplog.records) == 3
    assert "4 not logged" in caplog.records[2].getMessage()
    assert "6 with this reason" in caplog.records[2].getMessage()
    assert counter.count("malformed_msgpack") == 6


def test_counter_rejects_bad_interval() -> None:
    with pytest.raises(ValueError, match="log_interval_s"):
        BadMessageCounter(log_interval_s=math.nan)


# ---------------------------------------------------------------------------- speed


def test_beacon_round_trip_is_fast() -> None:
    """Generous bound (the machine is shared); the measured figure is in docs/protocol.md."""
    import time

    best = math.inf
    for _ in range(5):
        start = time.perf_counter()
        for _ in range(200):
            decode(encode(BEACON), Beacon)
        best = min(best, (time.perf_counter() - start) / 200)
    assert best < 200e-6


# ----------------------------------------------------------------------------- keys


def test_key_expressions() -> None:
    assert keys.tx("run-1", 3) == "swarm/run-1/tx/3"
    assert keys.tx_all("run-1") == "swarm/run-1/tx/*"
    assert keys.rx("r", 0) == "swarm/r/rx/0"
    assert keys.state("r", 12) == "swarm/r/state/12"
    assert keys.cmd("r", 5) == "swarm/r/cmd/5"
    assert keys.cmd_all("r") == "swarm/r/cmd/*"
    assert keys.clock("r") == "swarm/r/clock"
    assert keys.ctl("r", "ready") == "swarm/r/ctl/ready"
    assert keys.ctl_all("r") == "swarm/r/ctl/**"
    assert keys.alive("r", "agent", 4) == "swarm/r/ctl/alive/agent/4"
    assert keys.alive_all("r") == "swarm/r/ctl/alive/**"


@given(st.from_regex(r"[A-Za-z0-9_-]{1,64}", fullmatch=True), st.integers(0, 2**63 - 1))
def test_id_from_key_inverts_every_per_robot_key(run: str, robot: int) -> None:
    for make in (keys.tx, keys.rx, keys.state, keys.cmd):
        assert keys.id_from_key(make(run, robot)) == robot
    assert keys.id_from_key(keys.alive(run, "world", robot)) == robot
    assert keys.parse_alive(keys.alive(run, "launcher", robot)) == ("launcher", robot)


@pytest.mark.parametrize("run", ["", "a/b", "a*", "x" * 65, "run id", "ü", "$", None, 3], ids=repr)
def test_bad_run_ids_are_rejected(run: Any) -> None:
    with pytest.raises(ValueError, match="run id"):
        keys.tx(run, 1)


@pytest.mark.parametrize("robot", [-1, True, 1.0, "1", None], ids=repr)
def test_bad_robot_ids_are_rejected(robot: Any) -> None:
    with pytest.raises(ValueError, match="robot id"):
        keys.cmd("r", robot)


@pytest.mark.parametrize(
    "key",
    [
        "swarm/r/tx/01",
        "swarm/r/tx/+1",
        "swarm/r/tx/-1",
        "swarm/r/tx/x",
        "swarm/r/tx/",
        "swarm/r/clock",
        "swarm/r/foo/1",
        "other/r/tx/1",
        "swarm/r/tx/1/extra",
        "swarm/r/ctl/alive/robot/1",
        "swarm/a*b/tx/1",
        "",
    ],
)
def test_id_from_key_rejects_other_keys(key: str) -> None:
    with pytest.raises(ValueError):
        keys.id_from_key(key)


def test_control_names_may_have_several_chunks() -> None:
    assert keys.ctl("r", "restart/3") == "swarm/r/ctl/restart/3"


@pytest.mark.parametrize(
    "name", ["", "a//b", "/a", "a/", "a*", "**", "alive", "alive/agent/1", "x y", None], ids=repr
)
def test_bad_control_names(name: Any) -> None:
    with pytest.raises(ValueError, match="control name"):
        keys.ctl("r", name)


def test_bad_roles() -> None:
    with pytest.raises(ValueError, match="role"):
        keys.alive("r", "robot", 1)


def test_pure_modules_do_not_load_zenoh_or_asyncio() -> None:
    import subprocess

    code = (
        "import sys, protocol, protocol.messages, protocol.keys; "
        "print('zenoh' in sys.modules, 'asyncio' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]


@settings(max_examples=50, deadline=None)
@given(n=st.integers(0, 6), seed=st.integers(0, 2**16))
def test_state_fast_path_is_byte_identical(n: int, seed: int) -> None:
    import numpy as np

    from protocol.messages import encode_state_arrays

    rng = np.random.default_rng(seed)
    pos = rng.normal(size=(n, 2))
    vel = rng.normal(size=(n, 2))
    rad = rng.uniform(0.05, 1.0, size=n)
    kinds = ["robot" if i % 2 else "obstacle" for i in range(n)]
    own_p, own_v = rng.normal(size=2), rng.normal(size=2)
    ids = np.arange(n) + 10
    slow = encode(
        State(
            id=3,
            k=7,
            t=0.7,
            pos=tuple(own_p),
            vel=tuple(own_v),
            sensed=tuple(
                Sensed(
                    id=int(ids[m]),
                    kind=kinds[m],
                    pos=tuple(pos[m]),
                    vel=tuple(vel[m]),
                    radius=float(rad[m]),
                )
                for m in range(n)
            ),
        )
    )
    fast = encode_state_arrays(3, 7, 0.7, own_p, own_v, ids, kinds, pos, vel, rad)
    assert fast == slow
    assert decode(fast, State).sensed == decode(slow, State).sensed


def test_sensed_objects_travel_as_columns_and_come_back_as_objects() -> None:
    objects = tuple(STATE.sensed)
    assert objects == (
        Sensed(2, "robot", (1.0, 2.0), (0.0, 1.0), 0.1),
        Sensed(4, "obstacle", (0.0, 0.0), (0.0, 0.0), 2.0),
    )
    columns = wire_of(STATE)["sensed"]
    assert columns["id"] == [2, 4]
    assert columns["kind"] == ["robot", "obstacle"]
    assert columns["pos"] == f8(1.0, 2.0, 0.0, 0.0)
    assert columns["radius"] == f8(0.1, 2.0)
    back = decode(encode(STATE), State).sensed
    assert back == STATE.sensed == objects
    assert back.robot.tolist() == [True, False]
    assert back.pos.shape == (2, 2) and back.radius.shape == (2,)
    with pytest.raises(ValueError):
        back.pos[0, 0] = 5.0  # read-only: a message never changes
    with pytest.raises(AttributeError):
        back.ids = (1,)  # type: ignore[misc]


def test_state_without_sensed_objects_has_empty_columns() -> None:
    st = decode(encode(State(1, 0, 0.0, (0.0, 0.0), (0.0, 0.0))), State)
    assert len(st.sensed) == 0
    assert st.sensed.pos.shape == (0, 2)
    assert st.sensed == ()


def test_spliced_rx_batch_is_byte_identical_to_encode() -> None:
    from protocol.messages import encode_rx_batch, pack_nested_beacon

    beacons = (BEACON, dataclasses.replace(BEACON, id=9, seq=4, lmst=(3,), t=2.5))
    for batch in (beacons, beacons[:1], ()):
        expected = encode(RxBatch(5, 42, 4.2, batch))
        spliced = encode_rx_batch(5, 42, 4.2, [pack_nested_beacon(b) for b in batch])
        assert spliced == expected
        assert decode(spliced, RxBatch) == RxBatch(5, 42, 4.2, batch)


# ------------------------------------------------------------ the declared schema


def test_the_table_covers_every_declared_message() -> None:
    assert set(ALL_TYPES) == set(MESSAGES)
    import protocol.messages as messages

    assert not hasattr(messages, "ChannelChange")  # the world's event of that name stays


def test_wire_order_is_the_declaration_order() -> None:
    for cls in MESSAGES:
        declared = tuple(f.name for f in dataclasses.fields(cls))  # type: ignore[arg-type]
        assert cls._fields == declared
        sample = next(m for m in SAMPLES if type(m) is cls)
        assert list(wire_of(sample)) == [*declared, "v"]


@pytest.mark.parametrize("msg", SAMPLES, ids=lambda m: type(m).__name__)
def test_fast_path_and_field_by_field_path_agree(msg: Message) -> None:
    wire = msgpack.unpackb(encode(msg), raw=False, use_list=False)
    fast = type(msg).from_wire(wire)
    # A wire map with ints for floats where it can: the generic path normalises them.
    slow = type(msg).from_wire({k: (int(v) if type(v) is float and v.is_integer() else v)
                                for k, v in wire.items()})  # fmt: skip
    assert fast == slow == msg
    assert float_bits(fast) == float_bits(slow)


def test_docs_table_is_generated_from_the_declarations() -> None:
    from pathlib import Path

    docs = (Path(__file__).resolve().parents[1] / "docs" / "protocol.md").read_text()
    begin, end = "<!-- schema-table: begin -->\n", "<!-- schema-table: end -->"
    assert docs.count(begin) == 1 and docs.count(end) == 1
    table = docs.split(begin, 1)[1].split(end, 1)[0]
    assert table == schema_table_markdown(), (
        "docs/protocol.md is stale: paste protocol.messages.schema_table_markdown() "
        "between the schema-table markers"
    )
    for cls in MESSAGES:
        assert f"| `{cls.__name__}` |" in table


def test_long_float_columns_are_checked_with_numpy() -> None:
    n = 40  # 80 values per 2-vector column: past the short-column sum
    sensed = tuple(Sensed(i + 10, "robot", (1e200, -1e200), (0.0, 1.0), 0.1) for i in range(n))
    state = State(1, 2, 0.2, (0.0, 0.0), (0.0, 0.0), sensed)
    assert decode(encode(state), State) == state  # huge but finite: valid
    wire = wire_of(state)
    wire["sensed"]["vel"] = f8(*([0.0] * (2 * n - 1)), math.nan)
    assert reason_of(pack(wire), State) == "non_finite:sensed.vel"
    wire["sensed"]["vel"] = f8(*([0.0] * 2 * n))
    wire["sensed"]["radius"] = f8(*([0.1] * (n - 1)), -math.inf)
    assert reason_of(pack(wire), State) == "non_finite:sensed.radius"


def test_short_float_column_whose_sum_overflows_is_valid() -> None:
    big = sys.float_info.max
    state = State(1, 2, 0.2, (0.0, 0.0), (0.0, 0.0), (Sensed(3, "robot", (big, big), (0, 0), 1),))
    assert decode(encode(state), State).sensed.pos.tolist() == [[big, big]]


def checked_path(msg_type: type[Message], wire: dict[str, Any]) -> Message:
    """What the decoder's field-by-field path builds (through __post_init__) from ``wire``."""
    from protocol.messages import SensedSet

    if msg_type is State:
        return State(*[wire[f] for f in State._fields[:-1]], SensedSet.from_wire(wire["sensed"]))
    if msg_type is RxBatch:
        beacons = tuple(Beacon(*[b[f] for f in Beacon._fields]) for b in wire["beacons"])
        return RxBatch(wire["id"], wire["k"], wire["t"], beacons)
    return msg_type(*[wire[f] for f in msg_type._fields])


@settings(max_examples=200, suppress_health_check=[HealthCheck.too_slow])
@given(st.one_of(states(), rx_batches()))
def test_state_and_rx_fast_paths_build_what_the_checked_path_builds(msg: Message) -> None:
    payload = encode(msg)
    fast = decode(payload, type(msg))
    slow = checked_path(type(msg), msgpack.unpackb(payload, raw=False, use_list=False))
    assert fast == slow == msg
    assert float_bits(fast) == float_bits(slow)
    assert encode(fast) == payload
    if isinstance(fast, State):
        for column in ("pos", "vel", "radius", "robot"):
            a, b = getattr(fast.sensed, column), getattr(slow.sensed, column)  # type: ignore[attr-defined]
            assert a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b)
            assert not a.flags.writeable and a.flags.c_contiguous


@pytest.mark.parametrize("own", [4, 5], ids=["own id as an obstacle", "fast path"])
def test_sensed_columns_can_never_be_made_writable(own: int) -> None:
    state = decode(encode(dataclasses.replace(STATE, id=own)), State)
    for column in (state.sensed.pos, state.sensed.vel, state.sensed.radius, state.sensed.robot):
        with pytest.raises(ValueError):
            column.setflags(write=True)  # views of bytes (the robot masks are shared)
    assert state.sensed.robot.tolist() == [True, False]
