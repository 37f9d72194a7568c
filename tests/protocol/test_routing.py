"""Routing: the message types each key takes, and the senders its key names."""

import logging

import msgpack
import pytest

from stlfleet.protocol import messages
from stlfleet.protocol.codec import DropCounter
from stlfleet.protocol.events import AGENT_EVENTS, Fallback, HardViolation, Stopped
from stlfleet.protocol.keys import Keys
from stlfleet.protocol.messages import Clock, HumanCommand, MValue, Plan, Pose, RawPose
from stlfleet.protocol.routing import accept, misrouted
from tests.protocol.test_events import SAMPLES

K = Keys("fleetA")


def test_messages_on_their_own_keys_pass() -> None:
    assert misrouted(K, K.clock(), Clock(1.0, 10, 0.1)) is None
    assert misrouted(K, K.pose("agent1"), Pose("agent1", 0.0, 1.0, 2.0, 0.0)) is None
    raw = RawPose("agent1", 0.0, (1.0, 2.0, 0.0), (1.0, 0.0, 0.0, 0.0))
    assert misrouted(K, K.mocap_raw("agent1"), raw) is None
    assert (
        misrouted(K, K.human_command(), HumanCommand("c", 0.0, "all agents follow me now")) is None
    )
    assert misrouted(K, K.mvalue(2), MValue(2, 0, 0.0, 1.0, 0.0, 0.0)) is None


def test_wrong_key_type_or_sender_is_named() -> None:
    assert misrouted(K, K.plan(1), Clock(1.0, 10, 0.1))[0] == "wrong_key"
    assert misrouted(K, K.pose("agent2"), Pose("agent1", 0.0, 1.0, 2.0, 0.0))[0] == "wrong_key"
    assert misrouted(K, K.mocap_raw("agent1"), Pose("agent1", 0.0, 1.0, 2.0, 0.0))[0] == "wrong_key"
    assert misrouted(K, K.plan(1), MValue(1, 0, 0.0, 1.0, 0.0, 0.0))[0] == "wrong_type"
    kind, detail = misrouted(K, K.mvalue(3), MValue(1, 0, 0.0, 1.0, 0.0, 0.0))
    assert kind == "wrong_sender" and "agent 1" in detail and "agent 3" in detail
    plan = Plan(1, 0, 0.0, 0.1, (0.0,), (0.0,))
    assert misrouted(Keys("other"), K.plan(1), plan)[0] == "wrong_type"  # another fleet's key
    # an M-value carries its sender's plan, never another agent's
    assert misrouted(K, K.mvalue(1), MValue(1, 1, 0.1, 1.0, 0.0, 0.0, plan=plan)) is None
    kind, detail = misrouted(K, K.mvalue(2), MValue(2, 1, 0.1, 1.0, 0.0, 0.0, plan=plan))
    assert kind == "wrong_sender" and "plan of agent 1" in detail


def test_accept_counts_undecodable_and_misrouted_payloads() -> None:
    from stlfleet.protocol.codec import DropCounter, encode
    from stlfleet.protocol.routing import accept

    drops = DropCounter()
    good = MValue(2, 0, 0.0, 1.0, 0.0, 0.0)
    assert accept(K, K.mvalue(2), encode(good), drops) == good
    assert accept(K, K.mvalue(3), encode(good), drops) is None  # another agent's key
    assert accept(K, K.mvalue(2), b"\x00junk", drops) is None
    kinds = {kind for kind, _key in drops.counts()}
    assert drops.total == 2 and "wrong_sender" in kinds and len(kinds) == 2


def test_the_event_topic_takes_exactly_the_agent_events() -> None:
    for cls in AGENT_EVENTS:
        event = SAMPLES[cls][0]
        assert misrouted(K, K.event(event.agent), event) is None, cls.__name__
    tel = messages.Telemetry(2, 0, 0.0, "ok", 1.0, 3, 0.0, 0.0, 1, 1.0)
    assert misrouted(K, K.event(2), tel)[0] == "wrong_type"  # telemetry on the event key
    kind, detail = misrouted(K, K.telemetry(2), Stopped(1.0, 2, "no pose"))
    assert kind == "wrong_type" and "Stopped" in detail  # an event on another topic
    kind, detail = misrouted(K, K.event(3), Fallback(1.0, 2, "hard_slack"))
    assert kind == "wrong_sender" and "agent 2" in detail and "agent 3" in detail
    assert misrouted(K, K.event(2), HardViolation(1.0, None, "x", -1.0))[0] == "wrong_sender"


def test_a_malformed_event_body_is_dropped_with_its_reason(
    caplog: pytest.LogCaptureFixture,
) -> None:
    drops = DropCounter()
    log = logging.getLogger("test.routing.events")
    bodies = [
        {"t": 1.0, "agent": 2, "reason": "pole 3", "b_hard": "low"},  # mistyped
        {"t": 1.0, "agent": 2, "reason": "pole 3"},  # no b_hard
        {"t": 1.0, "agent": 2, "reason": "pole 3", "b_hard": -0.1, "detail": "{}"},  # unknown
        {"t": float("nan"), "agent": 2, "reason": "pole 3", "b_hard": -0.1},
    ]
    with caplog.at_level(logging.WARNING, logger=log.name):
        for body in bodies:
            envelope = {"v": messages.SCHEMA_VERSION, "type": "HardViolation", "body": body}
            payload = msgpack.packb(envelope)
            assert accept(K, K.event(2), payload, drops, log=log) is None
    key = K.event(2)
    assert drops.counts() == {
        ("wrong_type", key): 1,
        ("missing_field", key): 1,
        ("unknown_field", key): 1,
        ("non_finite", key): 1,
    }
    details = drops.details()
    assert "HardViolation.b_hard" in details[("wrong_type", key)]
    assert "HardViolation.b_hard" in details[("missing_field", key)]
    assert "'detail'" in details[("unknown_field", key)]
    assert "HardViolation.t" in details[("non_finite", key)]
    assert len(caplog.records) == 4 and all(key in r.getMessage() for r in caplog.records)


def test_a_fleet_stop_round_trips_and_is_only_taken_from_the_stop_key() -> None:
    from stlfleet.protocol.codec import decode, encode

    keys = Keys("f")
    stop = messages.FleetStop("console-ab-stop1", 61.5, True, "console")
    wire = encode(stop)
    assert msgpack.unpackb(wire)["type"] == "FleetStop"
    assert decode(wire) == stop and decode(encode(messages.FleetStop("r", 0, False))).stop is False
    drops = DropCounter()
    assert accept(keys, "f/human/stop", wire, drops) == stop
    assert accept(keys, "f/human/command", wire, drops) is None
    assert drops.counts() == {("wrong_key", "f/human/command"): 1}
    body = msgpack.unpackb(wire)
    body["body"]["stop"] = "yes"  # not a bool: dropped with the field named, never raised
    assert accept(keys, "f/human/stop", msgpack.packb(body), drops) is None
    assert drops.counts()[("wrong_type", "f/human/stop")] == 1
