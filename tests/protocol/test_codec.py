"""The stlfleet codec: round trips of every message type, and every way a payload can be bad."""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys
import threading
import typing
from typing import Any

import msgpack
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from stlfleet.protocol import codec
from stlfleet.protocol.codec import (
    MAX_MESSAGE_BYTES,
    DecodeError,
    DropCounter,
    EncodeError,
    Malformed,
    MissingField,
    NonFinite,
    Oversize,
    UnknownField,
    UnknownType,
    UnknownVersion,
    WrongType,
    decode,
    encode,
)
from stlfleet.protocol.events import AGENT_EVENTS, Allocation, Deadlock, Fallback
from stlfleet.protocol.messages import (
    MESSAGE_TYPES,
    SCHEMA_VERSION,
    Ack,
    Bid,
    Clock,
    CmdVel,
    HumanCommand,
    MValue,
    Plan,
    Pose,
    RawPose,
    TaskList,
    Telemetry,
)
from stlfleet.protocol.records import PredicateRecord, TaskRecord

ALL_TYPES = list(MESSAGE_TYPES.values())
TASK = TaskRecord(
    kind="F",
    predicate=PredicateRecord("reach", (3.2, 4.0), 0.6, body="human"),
    window=(75.0, 90.0),
    hard=False,
    origin="one agent follow me later",
    label="human",
    uid="script-2:s:0",
)
FINITE = st.floats(allow_nan=False, allow_infinity=False)
settings.register_profile(
    "codec", deadline=None, suppress_health_check=[HealthCheck.too_slow], max_examples=60
)
CODEC = settings.get_profile("codec")


# --------------------------------------------------------------------------------------------
# strategies built from the dataclass annotations, so a new field is covered automatically


def strategy_for(annotation: Any) -> st.SearchStrategy[Any]:
    if annotation is float:
        return FINITE
    if annotation is bool:
        return st.booleans()
    if annotation is int:
        return st.integers(min_value=-(2**63), max_value=2**64 - 1)
    if annotation is str:
        return st.text(max_size=20)
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
        return st.lists(strategy_for(args[0]), max_size=40).map(tuple)
    if origin is tuple:
        return st.tuples(*(strategy_for(a) for a in args))
    if origin is dict:
        return st.dictionaries(strategy_for(args[0]), strategy_for(args[1]), max_size=8)
    if type(None) in args:
        (inner,) = [a for a in args if a is not type(None)]
        return st.none() | strategy_for(inner)
    if dataclasses.is_dataclass(annotation):  # a nested record (protocol.records)
        return message_strategy(annotation)
    raise AssertionError(f"no strategy for {annotation!r}")


# fields whose values a record's __post_init__ restricts
RESTRICTED = {
    (PredicateRecord, "type"): st.sampled_from(["reach", "avoid"]),
    (TaskRecord, "kind"): st.sampled_from(["F", "G"]),
}


def message_strategy(cls: type) -> st.SearchStrategy[Any]:
    hints = typing.get_type_hints(cls)
    return st.builds(
        cls,
        **{
            f.name: RESTRICTED[(cls, f.name)]
            if (cls, f.name) in RESTRICTED
            else strategy_for(hints[f.name])
            for f in dataclasses.fields(cls)
        },
    )


any_message = st.sampled_from(ALL_TYPES).flatmap(message_strategy)


def raw(type_name: str, body: Any, v: Any = SCHEMA_VERSION) -> bytes:
    return msgpack.packb({"v": v, "type": type_name, "body": body})


def body_of(msg: Any) -> dict[str, Any]:
    return {f.name: getattr(msg, f.name) for f in dataclasses.fields(msg)}


POSE = Pose(body="agent1", t=1.5, x=0.5, y=2.3, theta=0.0, frame=7)
MVALUE = MValue(agent=1, step=2, t=0.2, m=3.0, x=0.5, y=0.5, terms={"m11": 3.0})
RAW = RawPose(body="human", t=0.0, position=(3.5, 4.4, 1.7), quaternion=(1.0, 0.0, 0.0, 0.0))
PLAN = Plan(agent=2, step=10, t0=1.0, dt=0.1, xs=(0.0, 0.1, 0.2), ys=(1.0, 1.1, 1.2))
TELEMETRY = Telemetry(
    agent=1,
    step=3,
    t=0.3,
    status="ok",
    solve_ms=4.2,
    iterations=12,
    eps_h=0.0,
    eps_s=0.1,
    priority=1,
    m=1809.0,
    cbf={"F[15,30](11)": 0.25},
)
HUMAN = HumanCommand(command_id="c1", t=45.0, text="one agent follow me later", human=(3.2, 4.0))
ACK = Ack(agent=2, command_id="c1", accepted=True, took=True, tasks=("follow",), bids={"2": 1420})
ALLOCATION = Allocation(
    45.5, 2, "c1", "one agent follow me later", (2,), {"2": 1420.0}, {"2": {"m22": 29.0}}
)
DEADLOCK = Deadlock(50.0, 1, (1, 3), 1, 3, "no progress for 5 s", (1.25, 2.5))
FALLBACK = Fallback(2.0, 3, "fallback:shifted", "Maximum_Iterations_Exceeded", 0.2)


# --------------------------------------------------------------------------------------------
# round trips


@pytest.mark.parametrize("cls", ALL_TYPES, ids=lambda c: c.__name__)
@settings(parent=CODEC)
@given(data=st.data())
def test_every_message_type_round_trips(cls: type, data: st.DataObject) -> None:
    msg = data.draw(message_strategy(cls))
    wire = encode(msg)
    back = decode(wire)
    assert type(back) is cls
    assert back == msg
    assert decode(wire, expected=cls) == msg
    assert encode(back) == wire  # canonical: decoding loses nothing


def test_envelope_layout_is_v_type_body_with_tuples_as_arrays() -> None:
    envelope = msgpack.unpackb(encode(PLAN))
    assert envelope == {
        "v": SCHEMA_VERSION,
        "type": "Plan",
        "body": body_of(PLAN) | {"xs": [0.0, 0.1, 0.2], "ys": [1.0, 1.1, 1.2]},
    }
    assert isinstance(msgpack.unpackb(encode(ACK))["body"]["bids"], dict)


def test_int_in_a_float_field_decodes_as_float() -> None:
    msg = decode(raw("Clock", {"t": 3, "step": 30, "dt": 0.1}))
    assert msg == Clock(t=3.0, step=30, dt=0.1)
    assert type(msg.t) is float


def test_fields_with_defaults_may_be_omitted() -> None:
    body = body_of(RAW)
    del body["valid"], body["frame"]
    assert decode(raw("RawPose", body)) == RAW
    assert decode(raw("Ack", {"agent": 1, "command_id": "c", "accepted": False})) == Ack(
        agent=1, command_id="c", accepted=False
    )
    assert decode(raw("HumanCommand", {"command_id": "c", "t": 0.0, "text": "x"})).human is None


def test_decoded_messages_are_whole_instances_with_their_own_defaults() -> None:
    """Messages are made without their generated ``__init__``: they must still equal, hash and
    print like constructed ones, and a default factory gives each message its own value."""
    body = body_of(MVALUE)
    del body["terms"]
    a, b = decode(raw("MValue", body)), decode(raw("MValue", body))
    assert a == b == dataclasses.replace(MVALUE, terms={})
    assert a.terms == {} and a.terms is not b.terms
    assert repr(decode(encode(POSE))) == repr(POSE)
    with pytest.raises(dataclasses.FrozenInstanceError):
        a.m = 2.0  # type: ignore[misc]


def test_a_class_that_checks_itself_is_still_built_through_init() -> None:
    @dataclasses.dataclass(frozen=True)
    class Checked:
        n: int

        def __post_init__(self) -> None:
            if self.n < 0:
                raise ValueError("negative")

    spec = codec._spec(Checked)
    assert not spec.direct
    assert spec.make({"n": 1}) == Checked(1)
    with pytest.raises(ValueError, match="negative"):
        spec.make({"n": -1})
    assert all(codec._spec(cls).direct for cls in MESSAGE_TYPES.values())


def test_optional_tuple_accepts_none_and_pair() -> None:
    assert decode(encode(dataclasses.replace(HUMAN, human=None))).human is None
    assert decode(encode(HUMAN)).human == (3.2, 4.0)


def test_codec_and_keys_do_not_import_zenoh() -> None:
    code = "import sys, protocol.codec, protocol.keys; assert 'zenoh' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


# --------------------------------------------------------------------------------------------
# envelope errors


@pytest.mark.parametrize(
    "payload",
    [
        b"",
        b"\xc1",  # reserved msgpack byte
        msgpack.packb([1, 2, 3]),
        msgpack.packb("Pose"),
        msgpack.packb({"v": SCHEMA_VERSION, "type": "Pose"}),
        msgpack.packb({"v": SCHEMA_VERSION, "type": "Pose", "body": {}, "extra": 0}),
        msgpack.packb({1: 1}),
        msgpack.packb({"v": SCHEMA_VERSION, "type": "Pose", "body": [1, 2]}),
        b"\x83\xa1v\x01\xa1v\x01\xa4type\xa5Clock",  # duplicate key "v"
        encode(POSE) + b"\x00",
        encode(POSE) + encode(POSE),
    ],
)
def test_malformed_envelopes(payload: bytes) -> None:
    with pytest.raises(Malformed):
        decode(payload)


def test_non_bytes_input_is_malformed() -> None:
    with pytest.raises(Malformed):
        decode("not bytes")  # type: ignore[arg-type]
    assert decode(bytearray(encode(POSE))) == POSE
    assert decode(memoryview(encode(POSE))) == POSE


@pytest.mark.parametrize(
    "version",
    [
        0,
        SCHEMA_VERSION - 1,
        SCHEMA_VERSION + 1,
        -1,
        str(SCHEMA_VERSION),
        float(SCHEMA_VERSION),
        True,
        None,
    ],
)
def test_unknown_version(version: Any) -> None:
    with pytest.raises(UnknownVersion, match="version"):
        decode(raw("Pose", body_of(POSE), v=version))


@pytest.mark.parametrize("type_name", ["Foo", "pose", "", 3, None, "MESSAGE_TYPES"])
def test_unknown_type(type_name: Any) -> None:
    with pytest.raises(UnknownType):
        decode(raw(type_name, body_of(POSE)))


def test_expected_filters_types() -> None:
    wire = encode(POSE)
    assert decode(wire, expected=Pose) == POSE
    assert decode(wire, expected=(Plan, Pose)) == POSE
    with pytest.raises(UnknownType, match="not expected"):
        decode(wire, expected=Plan)
    with pytest.raises(UnknownType):
        decode(wire, expected=(Plan, MValue))
    with pytest.raises(TypeError):
        decode(wire, expected=str)


# --------------------------------------------------------------------------------------------
# field errors


def test_missing_field_names_the_field() -> None:
    body = body_of(POSE)
    del body["theta"]
    with pytest.raises(MissingField, match=r"Pose\.theta") as info:
        decode(raw("Pose", body))
    assert info.value.field == "theta"
    assert info.value.kind == "missing_field"


def test_unknown_field_names_the_field() -> None:
    with pytest.raises(UnknownField, match="speed") as info:
        decode(raw("Pose", body_of(POSE) | {"speed": 1.0}))
    assert info.value.field == "speed"
    with pytest.raises(UnknownField):
        decode(raw("Pose", body_of(POSE) | {b"x": 1.0}))


@pytest.mark.parametrize(
    ("type_name", "change", "field"),
    [
        ("Pose", {"x": True}, "x"),  # bool is not a float
        ("Pose", {"x": "1.0"}, "x"),
        ("Pose", {"x": None}, "x"),
        ("Pose", {"frame": "1"}, "frame"),  # str for int
        ("Pose", {"frame": 1.0}, "frame"),  # float for int
        ("Pose", {"frame": False}, "frame"),  # bool for int
        ("Pose", {"body": 1}, "body"),
        ("RawPose", {"valid": 1}, "valid"),
        ("RawPose", {"position": [1.0, 2.0]}, "position"),  # length 2 for 3
        ("RawPose", {"position": [1.0, 2.0, 3.0, 4.0]}, "position"),
        ("RawPose", {"quaternion": [1.0, 0.0, 0.0, "0"]}, "quaternion"),
        ("RawPose", {"position": {"x": 1.0}}, "position"),
        ("Plan", {"xs": [0.0, "a"]}, "xs"),
        ("Plan", {"xs": 1.0}, "xs"),
        ("Plan", {"xs": [0.0, [1.0]]}, "xs"),
        ("Ack", {"tasks": ["a", 1]}, "tasks"),
        ("Ack", {"bids": {"2": "x"}}, "bids"),
        ("Ack", {"bids": {2: 1.0}}, "bids"),
        ("Ack", {"bids": [1.0]}, "bids"),
        ("HumanCommand", {"human": [1.0]}, "human"),
        ("HumanCommand", {"human": [1.0, True]}, "human"),
        ("CmdVel", {"u": [msgpack.ExtType(1, b"")]}, "u"),
        ("CmdVel", {"u": [b"\x00"]}, "u"),
        ("Allocation", {"bids": {"2": "low"}}, "bids"),
        ("Allocation", {"winners": [2.0]}, "winners"),
        ("Allocation", {"terms": {"2": [1.0]}}, "terms"),
        ("Deadlock", {"among": [1, "3"]}, "among"),
        ("Deadlock", {"spot": [1.0]}, "spot"),
        ("Fallback", {"status": None}, "status"),
        ("Fallback", {"wall": "now"}, "wall"),
    ],
)
def test_wrong_type_names_the_field(type_name: str, change: dict[str, Any], field: str) -> None:
    base = {
        "Pose": POSE,
        "RawPose": RAW,
        "Plan": PLAN,
        "Ack": ACK,
        "HumanCommand": HUMAN,
        "CmdVel": CmdVel(agent=1, t=0.0, step=0, u=(0.1, 0.0)),
        "Allocation": ALLOCATION,
        "Deadlock": DEADLOCK,
        "Fallback": FALLBACK,
    }[type_name]
    payload = msgpack.packb(
        {"v": SCHEMA_VERSION, "type": type_name, "body": body_of(base) | change},
        strict_types=False,
    )
    try:
        decode(payload)
    except WrongType as exc:
        assert exc.field == field
        assert f"{type_name}.{field}" in str(exc)
    except Malformed:  # an int map key is refused by the unpacker already
        assert change == {"bids": {2: 1.0}}
    else:
        pytest.fail("no error")


def test_wrong_type_message_locates_the_element() -> None:
    with pytest.raises(WrongType, match=r"Plan\.ys\[2\]: expected float, got str"):
        decode(raw("Plan", body_of(PLAN) | {"ys": [1.0, 2.0, "three"]}))


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize(
    ("type_name", "base", "change", "where"),
    [
        ("Pose", POSE, lambda b: {"x": b}, r"Pose\.x"),
        ("Plan", PLAN, lambda b: {"xs": [0.0, 1.0, b]}, r"Plan\.xs\[2\]"),
        ("RawPose", RAW, lambda b: {"quaternion": [1.0, b, 0.0, 0.0]}, r"RawPose\.quaternion\[1\]"),
        ("Telemetry", TELEMETRY, lambda b: {"cbf": {"a": 1.0, "b": b}}, r"Telemetry\.cbf\['b'\]"),
        ("HumanCommand", HUMAN, lambda b: {"human": [b, 1.0]}, r"HumanCommand\.human\[0\]"),
        ("Fallback", FALLBACK, lambda b: {"eps_h": b}, r"Fallback\.eps_h"),
        (
            "Allocation",
            ALLOCATION,
            lambda b: {"terms": {"2": {"m22": b}}},
            r"Allocation\.terms\['2'\]\['m22'\]",
        ),
        ("Deadlock", DEADLOCK, lambda b: {"spot": [0.0, b]}, r"Deadlock\.spot\[1\]"),
    ],
)
def test_non_finite_floats_rejected_everywhere(
    bad: float, type_name: str, base: Any, change: Any, where: str
) -> None:
    with pytest.raises(NonFinite, match=where):
        decode(raw(type_name, body_of(base) | change(bad)))


def test_float32_nan_is_rejected_too() -> None:
    # msgpack float 32 NaN: 0xca 7fc00000
    payload = raw("Pose", body_of(POSE) | {"x": 0.0}).replace(
        b"\xa1x\xcb" + b"\x00" * 8, b"\xa1x\xca\x7f\xc0\x00\x00"
    )
    with pytest.raises(NonFinite):
        decode(payload)


# --------------------------------------------------------------------------------------------
# size limits


def test_oversize_checked_before_unpacking() -> None:
    with pytest.raises(Oversize):
        decode(b"\x00" * (MAX_MESSAGE_BYTES + 1))
    big = raw("Plan", body_of(PLAN) | {"xs": [0.5] * 30_000, "ys": []})
    assert len(big) > MAX_MESSAGE_BYTES
    with pytest.raises(Oversize):
        decode(big)


def test_array_and_map_lengths_are_limited() -> None:
    long_array = raw("Plan", body_of(PLAN) | {"xs": [0] * 70_000})  # 1 byte each: under the cap
    assert len(long_array) <= MAX_MESSAGE_BYTES
    with pytest.raises(Malformed):
        decode(long_array)
    big_map = raw("Ack", body_of(ACK) | {"bids": {str(i): 0 for i in range(5_000)}})
    assert len(big_map) <= MAX_MESSAGE_BYTES
    with pytest.raises(Malformed):
        decode(big_map)


def test_encode_refuses_oversize_message() -> None:
    with pytest.raises(EncodeError, match="exceeds"):
        encode(dataclasses.replace(PLAN, xs=(0.5,) * 20_000, ys=(0.5,) * 20_000))


# --------------------------------------------------------------------------------------------
# encode errors


@pytest.mark.parametrize(
    "msg",
    [
        "Pose",
        {"v": 1},
        dataclasses.replace(POSE, x=math.nan),
        dataclasses.replace(PLAN, xs=(0.0, math.inf)),
        dataclasses.replace(POSE, frame=2**64),
        dataclasses.replace(POSE, frame=True),
        dataclasses.replace(POSE, body="\ud800"),  # lone surrogate: not UTF-8
        dataclasses.replace(RAW, position=(1.0, 2.0)),
        dataclasses.replace(FALLBACK, eps_h=math.inf),  # producers map it to -1 (agents.node)
        dataclasses.replace(ALLOCATION, bids={"2": math.nan}),
        dataclasses.replace(ALLOCATION, bids={2: 1.0}),  # map keys are text on the wire
    ],
)
def test_encode_rejects_what_decode_would_reject(msg: Any) -> None:
    with pytest.raises(EncodeError):
        encode(msg)


# --------------------------------------------------------------------------------------------
# hostile bytes: only DecodeError may come out


@settings(parent=CODEC, max_examples=30)
@given(msg=any_message)
def test_every_truncation_of_a_valid_message_is_malformed(msg: Any) -> None:
    wire = encode(msg)
    for n in range(len(wire)):
        with pytest.raises(Malformed):
            decode(wire[:n])


@settings(parent=CODEC, max_examples=500)
@given(data=st.binary(max_size=512))
def test_random_bytes_raise_only_decode_error(data: bytes) -> None:
    try:
        msg = decode(data)
    except DecodeError:
        return
    assert type(msg) in ALL_TYPES


@settings(parent=CODEC, max_examples=300)
@given(msg=any_message, data=st.data())
def test_corrupted_bytes_raise_only_decode_error(msg: Any, data: st.DataObject) -> None:
    wire = bytearray(encode(msg))
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(0, len(wire) - 1))
        wire[i] = data.draw(st.integers(0, 255))
    try:
        back = decode(bytes(wire))
    except DecodeError:
        return
    assert type(back) in ALL_TYPES


msgpack_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**64 - 1)
    | st.floats()
    | st.text()
    | st.binary(max_size=8),
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4)
    ),
    max_leaves=12,
)


@settings(parent=CODEC, max_examples=500)
@given(data=st.data())
def test_well_formed_envelopes_with_hostile_bodies_raise_only_decode_error(
    data: st.DataObject,
) -> None:
    cls = data.draw(st.sampled_from(ALL_TYPES))
    names = [f.name for f in dataclasses.fields(cls)]
    body = data.draw(
        st.dictionaries(st.sampled_from([*names, "junk"]), msgpack_values, max_size=len(names) + 1)
    )
    try:
        msg = decode(raw(cls.__name__, body))
    except DecodeError:
        return
    assert type(msg) is cls


# --------------------------------------------------------------------------------------------
# DropCounter


def test_drop_counter_reports_first_occurrence_per_kind_and_key() -> None:
    counter = DropCounter()
    assert counter.drop("malformed", "stlfleet/agent/1/plan", "trailing bytes")
    assert not counter.drop("malformed", "stlfleet/agent/1/plan", "again")
    assert counter.drop("malformed", "stlfleet/agent/2/plan", "x")
    assert counter.drop("unknown_version", "stlfleet/agent/1/plan", "v 2")
    assert counter.counts() == {
        ("malformed", "stlfleet/agent/1/plan"): 2,
        ("malformed", "stlfleet/agent/2/plan"): 1,
        ("unknown_version", "stlfleet/agent/1/plan"): 1,
    }
    assert counter.total == 4
    assert counter.details()[("malformed", "stlfleet/agent/1/plan")] == "trailing bytes"


def test_drop_counter_uses_decode_error_kinds() -> None:
    counter = DropCounter()
    try:
        decode(b"\xc1")
    except DecodeError as exc:
        assert counter.drop(exc.kind, "k", str(exc))
    assert counter.counts() == {("malformed", "k"): 1}


def test_drop_counter_memory_is_bounded() -> None:
    counter = DropCounter(max_entries=3)
    for i in range(10):
        counter.drop("malformed", f"k{i}", "")
    counts = counter.counts()
    assert len(counts) == 4
    assert counts[("malformed", DropCounter.OTHER)] == 7
    assert counter.total == 10


def test_drop_counter_is_thread_safe() -> None:
    counter = DropCounter()
    firsts: list[bool] = []

    def worker() -> None:
        for _ in range(1000):
            firsts.append(counter.drop("malformed", "k", ""))

    threads = [threading.Thread(target=worker) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert counter.total == 4000
    assert sum(firsts) == 1


def test_error_hierarchy() -> None:
    for cls in (
        Malformed,
        Oversize,
        UnknownVersion,
        UnknownType,
        MissingField,
        UnknownField,
        WrongType,
        NonFinite,
    ):
        assert issubclass(cls, DecodeError)
    assert issubclass(DecodeError, ValueError)
    assert len({c.kind for c in DecodeError.__subclasses__()}) == 8
    assert codec.MAX_MESSAGE_BYTES == 256 * 1024


def test_event_type_names_are_the_envelope_types() -> None:
    payload = msgpack.unpackb(encode(DEADLOCK))
    assert payload["type"] == "Deadlock"
    assert payload["body"]["among"] == [1, 3] and payload["body"]["wall"] is None
    assert decode(encode(DEADLOCK), expected=AGENT_EVENTS) == DEADLOCK
    with pytest.raises(UnknownType, match="not expected here"):
        decode(encode(POSE), expected=AGENT_EVENTS)


def test_constructed_objects_are_the_message_classes() -> None:
    for msg in (
        POSE,
        RAW,
        PLAN,
        TELEMETRY,
        HUMAN,
        ACK,
        Bid(1, "c", 0.0, 1.0),
        MValue(1, 2, 0.0, 1.0, 0.5, 0.5),
    ):
        assert decode(encode(msg)) == msg


# --------------------------------------------------------------------------------------------
# task records nested in TaskList


def test_task_list_carries_task_records() -> None:
    msg = TaskList(agent=2, t=45.0, tasks=(TASK, dataclasses.replace(TASK, robustness=0.5)))
    back = decode(encode(msg), TaskList)
    assert back == msg and isinstance(back.tasks[0], TaskRecord)
    assert isinstance(back.tasks[0].predicate, PredicateRecord)
    body = msgpack.unpackb(encode(msg))["body"]
    assert body["tasks"][0]["predicate"] == {
        "type": "reach",
        "center": [3.2, 4.0],
        "radius": 0.6,
        "body": "human",
    }


def _task_body(**change: Any) -> dict[str, Any]:
    task = {**body_of(TASK), "predicate": body_of(TASK.predicate)}
    for key, value in change.items():
        if key.startswith("predicate."):
            task["predicate"][key.removeprefix("predicate.")] = value
        else:
            task[key] = value
    return {"agent": 2, "t": 45.0, "tasks": [task]}


@pytest.mark.parametrize(
    ("change", "error", "where"),
    [
        ({"window": [75.0]}, WrongType, "TaskList.tasks[0].window"),
        ({"predicate.radius": "wide"}, WrongType, "TaskList.tasks[0].predicate.radius"),
        ({"predicate.center": [math.nan, 1.0]}, NonFinite, "TaskList.tasks[0].predicate.center[0]"),
        ({"hard": None}, WrongType, "TaskList.tasks[0].hard"),
        ({"kind": "X"}, WrongType, "TaskList.tasks[0]: invalid TaskRecord"),
        ({"predicate.type": "near"}, WrongType, "TaskList.tasks[0].predicate: invalid"),
        ({"colour": "red"}, UnknownField, "TaskList.tasks[0]: unknown field 'colour'"),
    ],
)
def test_bad_task_records_name_the_nested_field(
    change: dict[str, Any], error: type[DecodeError], where: str
) -> None:
    with pytest.raises(error) as exc:
        decode(raw("TaskList", _task_body(**change)))
    assert str(exc.value).startswith(where)
    assert exc.value.field == "tasks"


def test_missing_nested_field_is_named() -> None:
    body = _task_body()
    del body["tasks"][0]["predicate"]["radius"]
    with pytest.raises(MissingField, match=r"TaskList\.tasks\[0\]\.predicate\.radius"):
        decode(raw("TaskList", body))


def test_encode_refuses_an_invalid_nested_record() -> None:
    bad = dataclasses.replace(TASK, window=(math.inf, 90.0))
    with pytest.raises(EncodeError, match=r"TaskList\.tasks\[0\]\.window\[0\]"):
        encode(TaskList(2, 45.0, (bad,)))
