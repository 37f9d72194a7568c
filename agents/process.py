"""``stlfleet agent``: one robot as its own process on the Zenoh network.

The process is a Zenoh session around the step driver :class:`agents.driver.AgentDriver` (the
same driver ``stlfleet simulate`` runs on its memory bus). Zenoh callbacks only enqueue; the main
loop decodes, checks and feeds the node and runs each step as the fleet clock (``<fleet>/clock``,
published by the simulator in both lockstep and real time, or by a robot-side clock source) asks:

1. wait for this robot's pose at the step time (bounded), then step 1 of Fig. 2: publish M_i;
2. wait until every live neighbour's M-value for the step is in, and their plans of the previous
   step (bounded by ``exchange_wait``: a late neighbour is ranked from its last value or, if that
   is stale, above this agent — see ``agents.node``);
3. solve P3 and publish the plan, the telemetry, then ``cmd_vel``.

Presence is a liveliness token ``<fleet>/alive/agent/<id>``; neighbours appear and disappear with
theirs (a killed process's token vanishes within milliseconds, a dead link within the lease).
A message that does not decode, or whose sender does not match its key, is dropped, counted and
logged once per (reason, key). SIGINT, SIGTERM and SIGHUP stop the loop cleanly.
"""

from __future__ import annotations

import threading

from stlfleet.agents.driver import AgentDriver, AgentTiming
from stlfleet.planner.scenario import Scenario
from stlfleet.protocol.keys import Keys
from stlfleet.protocol.transport import TransportOptions, ZenohBus
from stlfleet.runtime import stop_on_signals

__all__ = ["AgentTiming", "agent_main"]


def agent_main(
    scenario: Scenario,
    agent_id: int,
    transport: TransportOptions,
    *,
    fleet: str = "stlfleet",
    timing: AgentTiming | None = None,
    stop: threading.Event | None = None,
    prepare: bool = True,
) -> int:
    """Run agent ``agent_id`` of ``scenario`` on Zenoh (``transport``) until the mission ends, or
    ``stop`` is set, or a stop signal arrives; returns the exit code (0). ``prepare``: build the
    NMPC's instances before joining (:meth:`AgentDriver.prepare`)."""
    if agent_id not in scenario.agent_ids:
        raise SystemExit(
            f"agent {agent_id} is not in scenario {scenario.name!r} (agents {scenario.agent_ids})"
        )
    stop = stop or threading.Event()
    with stop_on_signals(stop, name=f"agent {agent_id}"), ZenohBus(transport) as bus:
        driver = AgentDriver(scenario, agent_id, bus, Keys(fleet), timing=timing)
        if prepare:
            driver.prepare()
        driver.start()
        return driver.run(stop)
