"""Which message may arrive on which key: the check every subscriber applies after decoding, so
a message published on the wrong key, or claiming another sender than its key, is dropped."""

from __future__ import annotations

import logging
from typing import Any

from stlfleet.protocol.codec import DropCounter
from stlfleet.protocol.events import AGENT_EVENTS
from stlfleet.protocol.keys import Keys
from stlfleet.protocol.messages import (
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

AGENT_TOPIC_TYPES: dict[str, type | tuple[type, ...]] = {
    "mvalue": MValue,
    "plan": Plan,
    "bid": Bid,
    "cmd_vel": CmdVel,
    "telemetry": Telemetry,
    "ack": Ack,
    "event": AGENT_EVENTS,
    "tasks": TaskList,
}
"""The message type of each per-agent topic ``<fleet>/agent/<id>/<topic>``."""


def misrouted(keys: Keys, key: str, msg: Any) -> tuple[str, str] | None:
    """Why ``msg`` must not be accepted from ``key`` — a (reason kind, detail) pair for a
    :class:`~protocol.codec.DropCounter` — or None when it belongs there."""
    if isinstance(msg, Clock):
        return None if key == keys.clock() else ("wrong_key", "clock message on another key")
    if isinstance(msg, Pose):
        if keys.body(key) == msg.body and key == keys.pose(msg.body):
            return None
        return ("wrong_key", f"pose of {msg.body!r} on this key")
    if isinstance(msg, RawPose):
        if keys.body(key) == msg.body and key == keys.mocap_raw(msg.body):
            return None
        return ("wrong_key", f"raw pose of {msg.body!r} on this key")
    if isinstance(msg, HumanCommand):
        return (
            None if key == keys.human_command() else ("wrong_key", "human command on another key")
        )
    topic = keys.topic(key)
    expected = AGENT_TOPIC_TYPES.get(topic or "")
    if expected is None or not isinstance(msg, expected):
        return ("wrong_type", f"{type(msg).__name__} on a {topic} key")
    sender = keys.agent_id(key)
    if getattr(msg, "agent", None) != sender:
        return ("wrong_sender", f"message of agent {msg.agent} on agent {sender}'s key")
    return None


def accept(
    keys: Keys,
    key: str,
    payload: bytes,
    drops: DropCounter,
    *,
    expected: type | tuple[type, ...] | None = None,
    log: logging.Logger | None = None,
) -> Any | None:
    """Decode ``payload`` that arrived on ``key`` and check it belongs there; a payload that does
    not decode or is :func:`misrouted` is counted in ``drops`` (logged the first time) and None
    comes back. Every subscriber of the fleet goes through this."""
    msg = drops.decode(payload, key, expected, log=log)
    if msg is None:
        return None
    why = misrouted(keys, key, msg)
    if why is not None:
        if drops.drop(why[0], key, why[1]) and log is not None:
            log.warning(
                "dropped message on %s: %s (%s); further drops like it are counted",
                key,
                why[0],
                why[1],
            )
        return None
    return msg
