"""``stlfleet stop [--resume]``: halt every robot of a running fleet now, or let it go on.

Publishes one :class:`~protocol.messages.FleetStop` on ``<fleet>/human/stop`` — the one command
that bypasses allocation — and waits (bounded) until every live agent's telemetry shows it obeys:
status ``halted`` after a stop, any other status after a resume. Nothing is sent when no agent is
live. The same message the console's ``stop`` / ``resume`` send.
"""

from __future__ import annotations

import time
import uuid
from collections.abc import Callable

from stlfleet.protocol.codec import DropCounter
from stlfleet.protocol.keys import Keys
from stlfleet.protocol.messages import Clock, FleetStop, Telemetry
from stlfleet.protocol.routing import accept
from stlfleet.protocol.transport import Inbox, TransportOptions, ZenohBus

__all__ = ["stop_main"]

SETTLE = 0.5
"""s: after the first agent is seen, how long to collect the others' tokens and the clock."""


def stop_main(
    *,
    fleet: str = "stlfleet",
    transport: TransportOptions,
    resume: bool = False,
    wait: float = 5.0,
    out: Callable[[str], None] = print,
) -> int:
    """Send a fleet stop (or with ``resume`` a resume) to fleet ``fleet`` and report which live
    agents obeyed within ``wait`` s; 0 when every live agent did, 1 otherwise (or none is live)."""
    keys = Keys(fleet)
    what = "resume" if resume else "stop"
    inbox: Inbox[tuple[str, bytes]] = Inbox()
    presence: Inbox[tuple[str, bool]] = Inbox()
    drops = DropCounter()
    live: set[int] = set()
    clock: Clock | None = None
    obeyed: dict[int, float] = {}
    sent_at: float | None = None

    def pump() -> None:
        nonlocal clock
        for key, alive in presence.drain():
            agent = keys.agent_id(key)
            if agent is not None:
                (live.add if alive else live.discard)(agent)
        for key, payload in inbox.drain():
            msg = accept(keys, key, payload, drops)
            if isinstance(msg, Clock):
                clock = msg
            elif (
                isinstance(msg, Telemetry)
                and sent_at is not None
                and (msg.status == "halted") != resume
                and msg.agent not in obeyed
            ):
                obeyed[msg.agent] = msg.t

    with ZenohBus(transport) as bus:
        bus.subscribe(keys.telemetries(), inbox.handler)
        bus.subscribe(keys.clock(), inbox.handler)
        bus.watch_liveliness(keys.alive_agents(), lambda k, a: presence.put((k, a)))
        deadline = time.monotonic() + wait
        while not live and time.monotonic() < deadline:
            inbox.wait(0.05)
            pump()
        if not live:
            out(f"no agent of fleet {fleet!r} is live (check --connect / --fleet): nothing sent")
            return 1
        time.sleep(SETTLE)
        pump()
        t = clock.t if clock is not None and clock.step >= 0 else 0.0
        command_id = f"stop-cli-{uuid.uuid4().hex[:6]}-{what}"
        sent_at = time.monotonic()
        bus.publish(keys.stop(), FleetStop(command_id, t, not resume, "stlfleet stop"))
        out(f"[{command_id}] {what} sent at t={t:.1f} s to live agents {sorted(live)}")
        deadline = time.monotonic() + wait
        while not set(live) <= set(obeyed) and time.monotonic() < deadline:
            inbox.wait(0.05)
            pump()
    state = "halted" if not resume else "moving again"
    for agent in sorted(live):
        if agent in obeyed:
            out(f"agent {agent}: {state} from its step at t={obeyed[agent]:.1f} s")
        else:
            out(f"agent {agent}: no step seen within {wait:g} s (is the fleet clock running?)")
    return 0 if set(live) <= set(obeyed) else 1
