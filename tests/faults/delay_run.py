"""Run a real-time fleet from inside the hub namespace with one agent's link through a delaying
relay (:mod:`tests.faults.relay`), delayed for parts of the run.

``python -m tests.faults.delay_run SCENARIO OUT --agent I --delay STEP:D:J ... --steps N
--hub-ip IP --place agentI=NS:IP ...`` starts the relay on ``IP`` in front of the launcher's
endpoint, runs ``stlfleet run --realtime`` through :func:`launcher.run.run_fleet` with agent I
dialling only the relay (``Placement.via``: a Zenoh client of that link, so no traffic goes
around it), and sets the relay's one-way delay to D ± J ms when the fleet clock reaches each
STEP (``0:0`` to remove it). A peer of its own in the hub namespace notes when each clock tick
and each agent's plan arrive there. Writes ``OUT/delay.json``: the changes (step, wall time in s
since the epoch, delay and jitter in ms), what the relay forwarded, and ``late``: per agent,
(step, s from the arrival of clock tick ``step`` to that of the agent's plan of ``step``) —
how old each plan is where the neighbours are.
"""

from __future__ import annotations

import argparse
import json
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

from stlfleet.launcher.run import JoinInfo, Placement, free_port, run_fleet
from stlfleet.planner.scenario import load_scenario
from stlfleet.protocol import codec
from stlfleet.protocol.keys import Keys
from stlfleet.protocol.messages import Clock, Plan
from stlfleet.protocol.transport import TransportOptions, ZenohBus
from tests.faults.relay import Relay


def lateness(arrivals: list[tuple[float, bytes]]) -> dict[int, list[tuple[int, float]]]:
    """Per agent, (step, wall time of its plan of ``step`` − that of clock tick ``step``)."""
    ticks: dict[int, float] = {}
    plans: dict[int, dict[int, float]] = defaultdict(dict)
    for wall, payload in arrivals:
        msg = codec.decode(payload)
        if isinstance(msg, Clock) and msg.step >= 0:
            ticks.setdefault(msg.step, wall)
        elif isinstance(msg, Plan):
            plans[msg.agent].setdefault(msg.step, wall)
    return {
        a: [(k, w - ticks[k]) for k, w in sorted(got.items()) if k in ticks]
        for a, got in plans.items()
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("scenario", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--agent", type=int, required=True)
    ap.add_argument("--delay", action="append", default=[], help="STEP:DELAY_MS:JITTER_MS")
    ap.add_argument("--steps", type=int, required=True)
    ap.add_argument("--hub-ip", required=True)
    ap.add_argument("--place", action="append", default=[])
    a = ap.parse_args()
    hub_port = free_port()
    relay = Relay((a.hub_ip, 0), (a.hub_ip, hub_port)).start()
    placements = dict(Placement.parse(spec) for spec in a.place)
    name = f"agent{a.agent}"
    ns, ip = placements[name].netns, placements[name].ip
    placements[name] = Placement(ns, ip, via=f"tcp/{a.hub_ip}:{relay.port}")
    todo = sorted(tuple(float(x) for x in spec.split(":")) for spec in a.delay)
    changes: list[dict[str, float]] = []
    arrivals: list[tuple[float, bytes]] = []
    buses: list[ZenohBus] = []

    def progress(step: int, _n: int) -> None:
        while todo and step >= todo[0][0]:
            _, delay_ms, jitter_ms = todo.pop(0)
            relay.set_delay(delay_ms / 1000, jitter_ms / 1000)
            changes.append({"step": step, "wall": time.time(), "ms": delay_ms, "jitter": jitter_ms})

    def watch(info: JoinInfo) -> None:
        listen = (f"tcp/{a.hub_ip}:{free_port()}",)
        opts = TransportOptions(connect=(info.endpoint,), listen=listen, multicast_scouting=False)
        bus = ZenohBus(opts)
        buses.append(bus)
        keys = Keys(info.fleet)
        for expr in (keys.clock(), keys.plans()):
            bus.subscribe(expr, lambda _k, p: arrivals.append((time.time(), p)))

    sc = load_scenario(a.scenario)
    try:
        run_fleet(
            a.scenario,
            sc,
            a.out,
            realtime=True,
            steps=a.steps,
            progress=progress,
            hub_ip=a.hub_ip,
            hub_port=hub_port,
            placements=placements,
            record=False,
            on_ready=watch,
        )
    finally:
        for bus in buses:
            bus.close()
        relay.stop()
    out: dict[str, Any] = {"changes": changes, "late": lateness(arrivals)}
    out |= {"connections": relay.connections, "forwarded_bytes": relay.forwarded}
    (a.out / "delay.json").write_text(json.dumps(out))


if __name__ == "__main__":
    main()
