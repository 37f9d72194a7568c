"""Scripted human commands: ``at 45: agent 1 and 2 go to my position now``, one per line.

Follows the fleet clock and publishes each command when mission time reaches it, with the
tracked human's latest position (``my position``). Commands are parsed with the same grammar the
agents use before anything is sent; a script with a bad line is rejected as a whole, naming the
line and the position of the problem.
"""

from __future__ import annotations

import logging
import re
import threading
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

from stlfleet.planner.commands import CommandError, parse_command
from stlfleet.planner.scenario import Scenario
from stlfleet.protocol.codec import DropCounter
from stlfleet.protocol.keys import Keys
from stlfleet.protocol.messages import Ack, Clock, HumanCommand, Pose
from stlfleet.protocol.transport import Inbox, ZenohBus

log = logging.getLogger("stlfleet.console")

_LINE = re.compile(r"^\s*at\s+(?:t\s*=\s*)?(?P<t>\d+(?:\.\d*)?)\s*s?\s*:\s*(?P<text>.+?)\s*$", re.I)


@dataclass(frozen=True)
class TimedCommand:
    t: float
    text: str


class ScriptError(ValueError):
    pass


def parse_script(lines: Iterable[str], scenario: Scenario) -> list[TimedCommand]:
    """Timed commands from ``at T: command`` lines (blank lines and ``#`` comments skipped)."""
    out = []
    for n, raw in enumerate(lines, start=1):
        line = raw.split("#", 1)[0].rstrip()
        if not line.strip():
            continue
        m = _LINE.match(line)
        if m is None:
            raise ScriptError(f"line {n}: expected 'at SECONDS: command', got {raw.strip()!r}")
        text = m.group("text")
        try:
            parse_command(text, places=list(scenario.places), agent_ids=scenario.agent_ids)
        except CommandError as exc:
            raise ScriptError(f"line {n}: {exc}") from exc
        out.append(TimedCommand(float(m.group("t")), text))
    return sorted(out, key=lambda c: c.t)


def scenario_script(scenario: Scenario) -> list[TimedCommand]:
    return [TimedCommand(c.t, c.text) for c in scenario.commands]


def run_script(
    commands: Sequence[TimedCommand],
    bus: ZenohBus,
    keys: Keys,
    stop: threading.Event,
    issuer: str = "script",
    human_body: str = "human",
) -> int:
    """Publish ``commands`` as mission time passes; log acknowledgements; return on mission end."""
    inbox = Inbox()
    for expr in (keys.clock(), keys.pose(human_body), keys.acks()):
        bus.subscribe(expr, inbox.handler)
    drops = DropCounter()
    pending = list(commands)
    human: Pose | None = None
    sent = 0
    while not stop.is_set():
        inbox.wait(0.05)
        for key, payload in inbox.drain():
            msg = drops.decode(payload, key, (Clock, Pose, Ack), log=log)
            if msg is None:
                continue
            if isinstance(msg, Pose) and msg.body == human_body:
                human = msg
            elif isinstance(msg, Ack):
                verdict = "took it" if msg.took else ("accepted" if msg.accepted else "rejected")
                log.info(
                    "agent %d %s command %s %s",
                    msg.agent,
                    verdict,
                    msg.command_id,
                    msg.reason or ", ".join(msg.tasks),
                )
            elif isinstance(msg, Clock):
                if msg.step < 0:
                    return 0
                while pending and pending[0].t <= msg.t + 1e-9:
                    cmd = pending.pop(0)
                    sent += 1
                    pos = (human.x, human.y) if human is not None else None
                    hc = HumanCommand(f"{issuer}-{sent}", msg.t, cmd.text, pos, issuer)
                    bus.publish(keys.human_command(), hc)
                    log.info(
                        "t=%.1f sent %s: %s (human at %s)", msg.t, hc.command_id, cmd.text, pos
                    )
    return 0
