"""``stlfleet simulate``: the whole fleet in one process.

Every agent is the same :class:`agents.node.AgentNode` the agent process runs; here they are
connected by an in-memory bus that delivers every message to every other node, and the plant
integrates the robots. Each step runs the two-step exchange (M-values, then the NMPC with the
latest plans of higher-priority neighbours) exactly as the distributed fleet does: all agents plan
in parallel from the plans their neighbours published at the previous step.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from stlfleet.agents.node import AgentNode
from stlfleet.planner.scenario import Scenario
from stlfleet.protocol.events import AckSeen, CommandSent
from stlfleet.protocol.messages import Ack, CmdVel, HumanCommand, Telemetry
from stlfleet.runlog.write import RunRecorder
from stlfleet.sim.plant import Plant


@dataclass
class MemoryBus:
    """Broadcast bus: a message published by one node reaches every other node."""

    nodes: dict[int, AgentNode] = field(default_factory=dict)

    def publish(self, sender: int | None, msg: Any) -> None:
        for i, node in self.nodes.items():
            if i != sender:
                node.receive(msg)


class InProcessFleet:
    """The fleet of ``scenario`` in one process: plant, memory bus, one node per agent."""

    def __init__(self, scenario: Scenario, recorder: RunRecorder) -> None:
        self.scenario = scenario
        self.rec = recorder
        self.plant = Plant(scenario)
        self.bus = MemoryBus()
        for a in scenario.agents:
            self.bus.nodes[a.id] = AgentNode(scenario, a.id, emit=recorder.event)
        for node in self.bus.nodes.values():
            for j in self.bus.nodes:
                node.set_live(j, True, 0.0)
        self.pending_cmds = list(scenario.commands)
        self.issued = 0
        self.k = 0

    @property
    def t(self) -> float:
        return self.k * self.scenario.dt

    def publish_poses(self) -> None:
        t = self.t
        for pose in self.plant.poses(t):
            self.rec.sample(t, pose.body, pose.x, pose.y, pose.theta)
            self.bus.publish(None, pose)

    def send_command(self, text: str, issuer: str = "script") -> HumanCommand:
        t = self.t
        self.issued += 1
        hp = self.plant.human_pose(t)
        msg = HumanCommand(f"hc{self.issued}", t, text, (hp.x, hp.y) if hp else None, issuer)
        self.rec.event(CommandSent.of(msg))
        self.bus.publish(None, msg)
        return msg

    def step(self) -> None:
        """One control step of every agent (poses in, exchange, NMPC, commands), then Δt of
        plant motion."""
        k, t, dt = self.k, self.t, self.scenario.dt
        self.publish_poses()
        while self.pending_cmds and self.pending_cmds[0].t <= t + 1e-9:
            self.send_command(self.pending_cmds.pop(0).text)
        for i, node in self.bus.nodes.items():
            for msg in node.begin_step(k, t):
                if isinstance(msg, Ack):
                    self.rec.event(AckSeen.of(msg, t))
                self.bus.publish(i, msg)
        outbox: list[tuple[int, Any]] = []
        for i, node in self.bus.nodes.items():
            t0 = time.perf_counter()
            msgs = node.finish_step(k, t)
            step_ms = 1e3 * (time.perf_counter() - t0)
            for msg in msgs:
                if isinstance(msg, CmdVel):
                    self.plant.command(msg.agent, msg.u, t)
                elif isinstance(msg, Telemetry):
                    msg = replace(msg, step_ms=step_ms)
                    self.rec.telemetry(msg)
                elif isinstance(msg, Ack):
                    self.rec.event(AckSeen.of(msg, t))
                outbox.append((i, msg))
        for i, msg in outbox:
            self.bus.publish(i, msg)
        self.plant.advance(t, dt)
        self.k += 1

    def finish(self) -> dict[str, Any]:
        """Record the final poses and write the artefacts; returns the summary."""
        self.publish_poses()
        final = {i: list(node.planner.tasks.all()) for i, node in self.bus.nodes.items()}
        return self.rec.finish(self.scenario, final)


def simulate(
    scenario: Scenario,
    out_dir: str | Path,
    *,
    progress: Callable[[int, int], None] | None = None,
    steps: int | None = None,
) -> dict[str, Any]:
    """Run ``scenario`` to its end (or ``steps`` steps) and write the run artefacts."""
    fleet = InProcessFleet(scenario, RunRecorder(out_dir))
    n_steps = scenario.steps if steps is None else steps
    for k in range(n_steps):
        fleet.step()
        if progress:
            progress(k + 1, n_steps)
    return fleet.finish()
