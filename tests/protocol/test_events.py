"""protocol.events: every event kind as an events.jsonl record and back, as a wire message and
back, its strict reading (errors naming where and the field), and its line of text."""

from __future__ import annotations

import dataclasses
import json
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from stlfleet.protocol.codec import EncodeError, decode, encode
from stlfleet.protocol.events import (
    AGENT_EVENTS,
    EVENT_TYPES,
    AckSeen,
    Allocation,
    CommandRejected,
    CommandSent,
    CommandUnderstood,
    Deadlock,
    DeadlockResolved,
    DroppedSlots,
    Fallback,
    Halted,
    HardViolation,
    NeighbourFresh,
    NeighbourJoined,
    NeighbourLink,
    NeighbourLost,
    NeighbourStale,
    PriorityChanged,
    RecordError,
    Resumed,
    RunEvent,
    SafetyBrake,
    Stopped,
    StopSent,
    TasksRecovered,
    TasksUpdated,
    format_bids,
    from_record,
    number,
    to_record,
)
from stlfleet.protocol.messages import MESSAGE_TYPES, Ack, HumanCommand
from tests.protocol.test_codec import CODEC, message_strategy

FOLLOW = "one agent follow me later"
BIDS = {"1": 1806.55, "2": 1419.0, "3": 1741.6}

SAMPLES: dict[type[RunEvent], tuple[RunEvent, str]] = {
    NeighbourJoined: (NeighbourJoined(0.0, 1, 3), "agent 1 joined by neighbour 3"),
    NeighbourLost: (NeighbourLost(12.3, 1, 3), "agent 1 lost neighbour 3"),
    NeighbourLink: (NeighbourLink(4.2, 1, 3, True, 3.58), "agent 1 linked to agent 3 at 3.58 m"),
    NeighbourStale: (
        NeighbourStale(12.3, 2, 1, 1.1, "pose"),
        "agent 2: no fresh plan from neighbour 1; avoiding everything it can reach from its pose "
        "of 1.10 s ago",
    ),
    NeighbourFresh: (
        NeighbourFresh(15.0, 2, 1, 2.7),
        "agent 2: fresh plans from neighbour 1 again after 2.70 s",
    ),
    CommandSent: (
        CommandSent(45.0, None, "hc2", FOLLOW, (3.2, 4.0)),
        f"[hc2] human at (3.20, 4.00): “{FOLLOW}”",
    ),
    CommandUnderstood: (
        CommandUnderstood(45.0, 2, "hc2", FOLLOW, "1 agent: follow me, later"),
        f"[hc2] agent 2 understood “{FOLLOW}” as: 1 agent: follow me, later",
    ),
    CommandRejected: (
        CommandRejected(45.0, 2, "hc3", "agent 2 go to shelf 13", "unknown place 'shelf 13'"),
        "[hc3] agent 2 rejected “agent 2 go to shelf 13”: unknown place 'shelf 13'",
    ),
    Allocation: (
        Allocation(
            45.5,
            2,
            "hc2",
            FOLLOW,
            (2,),
            BIDS,
            {"2": {"m22": 29.0, "total_time": 90.0}},
            (3,),
        ),
        f"[hc2] allocation of “{FOLLOW}” by agent 2: winners agent 2; M (eq. 35, lowest wins): "
        "agent 1: 1806.5, agent 2: 1419.0 ★, agent 3: 1741.6 | terms: 2: m22=29, total_time=90"
        " | missing bids from [3]",
    ),
    TasksUpdated: (
        TasksUpdated(45.0, 2, "hc2", FOLLOW, True, ("F[75,90] reach human r=0.6 (soft)",), 75.0),
        "[hc2] agent 2 tasks updated (took the soft part): F[75,90] reach human r=0.6 (soft)",
    ),
    AckSeen: (
        AckSeen(45.5, 2, "hc2", True, "", True, ("F[75,90] reach human",), {"2": 1419.0}),
        "[hc2] agent 2 accepted, took F[75,90] reach human — bids M (eq. 35): agent 2: 1419.0",
    ),
    PriorityChanged: (
        PriorityChanged(0.1, 1, (2, 3, 1), {"1": 778.0, "2": 442.0, "3": 541.25}),
        "agent 1 priority order 2 > 3 > 1 (M eq. 22: 2: 442, 3: 541.2, 1: 778)",
    ),
    Stopped: (Stopped(1.0, 2, "no pose received"), "agent 2 stopped: no pose received"),
    Fallback: (
        Fallback(2.0, 3, "fallback:shifted", "Maximum_Iterations_Exceeded", 0.2),
        "agent 3 NMPC fallback: shifted (solver: Maximum_Iterations_Exceeded)",
    ),
    HardViolation: (
        HardViolation(3.0, 2, "agent1 at 0.386 m (d_safe 0.4)", -0.014),
        "agent 2 HARD VIOLATION: agent1 at 0.386 m (d_safe 0.4) (b_hard -0.014)",
    ),
    SafetyBrake: (
        SafetyBrake(3.1, 2, "nothing safe: pole 4"),
        "agent 2 braked, nothing safe to do: nothing safe: pole 4",
    ),
    Deadlock: (
        Deadlock(50.0, 1, (1, 3), 1, 3, "no progress for 5 s", (1.25, 2.5)),
        "agent 1 deadlock with agents 1, 3: agent 1 yields (no progress for 5 s)",
    ),
    DeadlockResolved: (DeadlockResolved(53.0, 1, 1), "agent 1 deadlock resolved (agent 1 yielded)"),
    DroppedSlots: (DroppedSlots(6.0, 3, 2, 5), "agent 3 dropped CBF slots: 2 hard, 5 soft"),
    StopSent: (StopSent(60.0, None, "s1", True, "console"), "[s1] console: STOP every robot"),
    Halted: (
        Halted(60.1, 2, "s1", "console"),
        "[s1] agent 2 halted by console: zero command until resumed",
    ),
    Resumed: (Resumed(70.1, 2, "r1", 10.0), "[r1] agent 2 resumed after 10.0 s halted"),
    TasksRecovered: (
        TasksRecovered(47.3, 2, (1, 3), ("c1", "c2"), ("c1",), ("reach human",), ("F shelf",)),
        "agent 2 rejoined and took back 2 human command(s) [c1, c2] as remembered by agent 1, "
        "agent 3: reach human | window closed, left out: F shelf",
    ),
}

LEVELS = {
    NeighbourLost: "WARN",
    NeighbourStale: "WARN",
    CommandRejected: "WARN",
    NeighbourLink: "DEBUG",
    TasksUpdated: "DEBUG",
    Stopped: "WARN",
    Fallback: "WARN",
    HardViolation: "ERROR",
    SafetyBrake: "WARN",
    Deadlock: "WARN",
    DroppedSlots: "WARN",
    StopSent: "WARN",
    Halted: "WARN",
    TasksRecovered: "WARN",
}


def test_the_samples_cover_every_kind() -> None:
    assert set(SAMPLES) == set(EVENT_TYPES.values())
    assert set(AGENT_EVENTS) == set(EVENT_TYPES.values()) - {CommandSent, AckSeen, StopSent}
    assert all(EVENT_TYPES[cls.KIND] is cls for cls in SAMPLES)


@pytest.mark.parametrize("cls", list(SAMPLES), ids=lambda c: c.KIND)
def test_describe_level_and_channel_of_each_kind(cls: type[RunEvent]) -> None:
    event, text = SAMPLES[cls]
    assert event.describe() == text
    assert event.level == LEVELS.get(cls, "INFO")
    assert event.kind == cls.KIND
    commands = {CommandSent, CommandUnderstood, CommandRejected, Allocation, TasksUpdated, AckSeen}
    commands |= {StopSent, Halted, Resumed, TasksRecovered}
    assert event.channel == ("commands" if cls in commands else "events")


def test_describe_of_the_variants() -> None:
    assert (
        CommandSent(1.0, None, "c", "all agents stop").describe() == "[c] human: “all agents stop”"
    )
    assert AckSeen(1.0, 3, "c", False, "no tracked human").describe() == (
        "[c] agent 3 rejected: no tracked human"
    )
    assert AckSeen(1.0, 3, "c", False).level == "WARN"
    assert AckSeen(1.0, 1, "c", True, took=True).describe() == "[c] agent 1 accepted, took it"
    assert AckSeen(1.0, 1, "c", True).describe() == "[c] agent 1 accepted, not taken"
    assert SafetyBrake(1.0, 2, "").describe() == "agent 2 braked, nothing safe to do"
    assert HardViolation(1.0, 2, "", -0.5).describe() == (
        "agent 2 HARD VIOLATION: hard constraint broken (b_hard -0.500)"
    )
    assert (
        Fallback(1.0, 2, "hard_slack").describe() == "agent 2 NMPC fallback: hard_slack (solver: ?)"
    )
    assert Deadlock(1.0, 2, (2,), 2).describe() == "agent 2 deadlock with agents 2: agent 2 yields"
    assert DroppedSlots(1.0, 2, 0, 3).level == "INFO"
    assert TasksUpdated(1.0, 2, "c", "x", False, ()).describe() == (
        "[c] agent 2 tasks updated (kept the soft part): nothing added"
    )
    assert Allocation(1.0, 2, "c", "x", (), {}).describe() == (
        "[c] allocation of “x” by agent 2: winners none; M (eq. 35, lowest wins): "
    )
    assert PriorityChanged(1.0, 2, (2, 1), {"2": 1.5}).describe() == (
        "agent 2 priority order 2 > 1 (M eq. 22: 2: 1.5, 1: None)"
    )
    assert NeighbourJoined(1.0, None, 2).describe() == "console joined by neighbour 2"
    assert format_bids({"10": 1.0, "2": 2.0}, [10]) == "agent 2: 2.0, agent 10: 1.0 ★"
    assert number(1 / 3) == "0.3333" and number(7) == "7"


# -- records ------------------------------------------------------------------------------------


@pytest.mark.parametrize("cls", list(SAMPLES), ids=lambda c: c.KIND)
def test_every_kind_round_trips_through_its_record(cls: type[RunEvent]) -> None:
    event = SAMPLES[cls][0]
    rec = to_record(event)
    assert rec["kind"] == cls.KIND and rec["t"] == event.t and "wall" not in rec
    assert ("agent" in rec) == (event.agent is not None)
    line = json.dumps(rec)
    assert from_record(json.loads(line), "events.jsonl line 1") == event
    stamped = dataclasses.replace(event, wall=1.7e9)
    assert to_record(stamped)["wall"] == 1.7e9
    assert from_record(json.loads(json.dumps(to_record(stamped))), "x") == stamped


def test_records_keep_the_keys_events_jsonl_always_had() -> None:
    deadlock = to_record(SAMPLES[Deadlock][0])
    assert deadlock == {
        "t": 50.0,
        "kind": "deadlock",
        "agent": 1,
        "with": [1, 3],
        "yielding": 1,
        "to": 3,
        "reason": "no progress for 5 s",
        "spot": [1.25, 2.5],
    }
    assert to_record(SAMPLES[CommandSent][0]) == {
        "t": 45.0,
        "kind": "command_sent",
        "command_id": "hc2",
        "text": FOLLOW,
        "human": [3.2, 4.0],
    }
    ack = to_record(SAMPLES[AckSeen][0])
    assert set(ack) == {"t", "kind", "agent", *(f.name for f in dataclasses.fields(Ack))}


def test_records_written_before_the_types_still_read() -> None:
    # a rule-4 deadlock had no spot, older ones no "to"; ints where floats go are numbers
    old = {"kind": "deadlock", "t": 6, "agent": 2, "with": [1, 2], "yielding": 1}
    assert from_record(old, "old") == Deadlock(6.0, 2, (1, 2), 1)
    brake = {"kind": "safety_brake", "t": 4.1, "agent": 1, "reason": "no safe command"}
    assert from_record(brake, "old") == SafetyBrake(4.1, 1, "no safe command")


@pytest.mark.parametrize(
    ("rec", "message"),
    [
        ({"kind": "teleport", "t": 1.0}, "unknown event kind 'teleport'"),
        ({"t": 1.0}, "unknown event kind None"),
        ({"kind": "stop", "t": 1.0, "agent": 2}, "stop: missing field 'reason'"),
        ({"kind": "stop", "agent": 2, "reason": "x"}, "stop: missing field 't'"),
        ({"kind": "stop", "t": 1.0, "agent": 2, "reason": "x", "why": 1}, "unknown field 'why'"),
        ({"kind": "stop", "t": "1.0", "agent": 2, "reason": "x"}, "stop.t: expected a number"),
        ({"kind": "stop", "t": 1.0, "agent": True, "reason": "x"}, "stop.agent: expected an int"),
        (
            {"kind": "deadlock", "t": 1, "agent": 2, "with": [1, "2"], "yielding": 1},
            "deadlock.with: expected an integer, got '2'",
        ),
        (
            {"kind": "deadlock", "t": 1, "agent": 2, "with": [1], "yielding": 1, "spot": [1.0]},
            "deadlock.spot: expected 2 items",
        ),
        (
            {
                "kind": "allocation",
                "t": 1,
                "command_id": "c",
                "text": "x",
                "winners": [2],
                "bids": {"2": "low"},
            },
            "allocation.bids: expected a number",
        ),
        (
            {"kind": "ack", "t": 1, "agent": 2, "command_id": "c", "accepted": "yes"},
            "ack.accepted: expected bool",
        ),
        (
            {"kind": "priority", "t": 1, "agent": 2, "order": {"2": 1}},
            "priority.order: expected a list",
        ),
    ],
)
def test_reading_a_bad_record_names_where_and_the_field(rec: dict[str, Any], message: str) -> None:
    with pytest.raises(RecordError, match=r"^events\.jsonl line 7: ") as info:
        from_record(rec, "events.jsonl line 7")
    assert message in str(info.value)
    assert info.value.where == "events.jsonl line 7"


@pytest.mark.parametrize("cls", list(SAMPLES), ids=lambda c: c.KIND)
@settings(parent=CODEC, max_examples=30)
@given(data=st.data())
def test_any_event_round_trips_through_json(cls: type[RunEvent], data: st.DataObject) -> None:
    event = data.draw(message_strategy(cls))
    assert from_record(json.loads(json.dumps(to_record(event))), "line") == event


# -- the wire -----------------------------------------------------------------------------------


@pytest.mark.parametrize("cls", AGENT_EVENTS, ids=lambda c: c.KIND)
def test_agent_events_are_wire_messages(cls: type[RunEvent]) -> None:
    event = SAMPLES[cls][0]
    assert MESSAGE_TYPES[cls.__name__] is cls
    back = decode(encode(event), expected=AGENT_EVENTS)
    assert type(back) is cls and back == event


def test_recorder_events_are_not_wire_messages() -> None:
    for cls in (CommandSent, AckSeen):
        assert cls.__name__ not in MESSAGE_TYPES
        with pytest.raises(EncodeError):
            encode(SAMPLES[cls][0])


def test_recorder_events_built_from_the_messages() -> None:
    cmd = HumanCommand("hc2", 45.0, FOLLOW, (3.2, 4.0), "script")
    assert CommandSent.of(cmd) == SAMPLES[CommandSent][0]
    ack = Ack(2, "hc2", True, "", True, ("F[75,90] reach human",), {"2": 1419.0})
    assert AckSeen.of(ack, 45.5) == SAMPLES[AckSeen][0]
