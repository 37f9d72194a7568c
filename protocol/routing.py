"""Which message may arrive on which key: the check every subscriber applies after decoding, so
a message published on the wrong key, or claiming another sender than its key, is dropped.

The reasons, as every process counts them: the codec's kinds (``malformed``, ``oversize``,
``unknown_version``, ...) for a payload that does not decode; ``wrong_key`` for a clock, pose,
raw pose, human command or fleet stop on a key not its own; ``wrong_type`` for a message on a
per-agent topic of another type; ``wrong_sender`` for a message of one agent on another agent's key
(or an M-value carrying another agent's plan);
``unknown_agent`` (counted by the sim and the console) for an agent the scenario does not have.
:func:`check` names the reason, :func:`accept` also counts and logs it.
"""

from __future__ import annotations

import logging
from functools import lru_cache
from typing import Any, NamedTuple

from stlfleet.protocol.codec import DecodeError, DropCounter, decode
from stlfleet.protocol.events import AGENT_EVENTS
from stlfleet.protocol.keys import Keys
from stlfleet.protocol.messages import (
    Ack,
    Bid,
    Clock,
    CmdVel,
    CommandLedger,
    FleetStop,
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
    "ledger": CommandLedger,
}
"""The message type of each per-agent topic ``<fleet>/agent/<id>/<topic>``."""


class Refusal(NamedTuple):
    """Why a payload is not accepted: a reason ``kind`` to count (see the module doc) and a
    ``detail`` for the log."""

    kind: str
    detail: str


@lru_cache(maxsize=4096)
def _parsed(keys: Keys, key: str) -> tuple[str | None, int | None, str | None]:
    """(topic, agent id, body) of ``key``, parsed once: a fleet's keys recur every step. The
    cache is bounded, since keys come from the network."""
    return keys.topic(key), keys.agent_id(key), keys.body(key)


def misrouted(keys: Keys, key: str, msg: Any) -> Refusal | None:
    """Why ``msg`` must not be accepted from ``key``, or None when it belongs there."""
    if isinstance(msg, Clock):
        return None if key == keys.clock() else Refusal("wrong_key", "clock message on another key")
    topic, sender, body = _parsed(keys, key) if isinstance(key, str) else (None, None, None)
    if isinstance(msg, Pose):
        if body == msg.body and key == keys.pose(msg.body):
            return None
        return Refusal("wrong_key", f"pose of {msg.body!r} on {key}")
    if isinstance(msg, RawPose):
        if body == msg.body and key == keys.mocap_raw(msg.body):
            return None
        return Refusal("wrong_key", f"raw pose of {msg.body!r} on {key}")
    if isinstance(msg, HumanCommand):
        if key == keys.human_command():
            return None
        return Refusal("wrong_key", "human command on another key")
    if isinstance(msg, FleetStop):
        return None if key == keys.stop() else Refusal("wrong_key", "fleet stop on another key")
    expected = AGENT_TOPIC_TYPES.get(topic or "")
    if expected is None or not isinstance(msg, expected):
        return Refusal("wrong_type", f"{type(msg).__name__} on a {topic} key")
    if getattr(msg, "agent", None) != sender:
        return Refusal("wrong_sender", f"message of agent {msg.agent} on agent {sender}'s key")
    if isinstance(msg, MValue) and msg.plan is not None and msg.plan.agent != sender:
        detail = f"plan of agent {msg.plan.agent} in agent {sender}'s M-value"
        return Refusal("wrong_sender", detail)
    return None


def check(
    keys: Keys, key: str, payload: bytes, expected: type | tuple[type, ...] | None = None
) -> Any | Refusal:
    """Decode ``payload`` that arrived on ``key`` (as ``expected``, if given) and check it
    belongs there: the message, or the :class:`Refusal` saying why not. Never raises on input."""
    try:
        msg = decode(payload, expected)
    except DecodeError as exc:
        return Refusal(exc.kind, str(exc))
    return misrouted(keys, key, msg) or msg


def accept(
    keys: Keys,
    key: str,
    payload: bytes,
    drops: DropCounter,
    *,
    expected: type | tuple[type, ...] | None = None,
    log: logging.Logger | None = None,
) -> Any | None:
    """:func:`check` ``payload`` from ``key``; a refused one is counted in ``drops`` (logged the
    first time per reason and key) and None comes back. Every subscriber of the fleet goes
    through this or :func:`check`."""
    result = check(keys, key, payload, expected)
    if not isinstance(result, Refusal):
        return result
    if drops.drop(result.kind, key, result.detail) and log is not None:
        log.warning(
            "dropped message on %s: %s (%s); further drops like it are counted",
            key,
            result.kind,
            result.detail,
        )
    return None
