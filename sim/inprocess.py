"""``stlfleet simulate``: the whole fleet in one process, on the same wire as ``stlfleet run``.

Every part talks through one :class:`~protocol.bus.MemoryBus` network with the fleet's Zenoh key
expressions and the codec's bytes, each part on a session of its own: the simulator (the plant:
raw poses out, ``cmd_vel`` in, the clock), the mocap gateway (codec and routing check, then the
gateway's own :class:`~mocap_gateway.gateway.Gateway` and pose filter), and one
:class:`~agents.driver.AgentDriver` per agent — the driver the agent process runs on Zenoh, with
its liveliness token, decoding, routing check and drop counting. Only the network is missing.

Nothing waits: each step is driven in a fixed order in one thread, so a run is deterministic and
as fast as the NMPC solves. Step k at t = k·Δt:

1. the plant's poses go out as raw mocap samples; the gateway filters them and publishes poses;
   due human commands go out; the clock of step k goes out;
2. each agent takes in what arrived and runs step 1 (M-values, bids, acks);
3. every agent takes in the exchange, then each runs step 2 (NMPC, plan, telemetry, cmd_vel) from
   the plans its neighbours published at the previous step — all agents plan in parallel, as the
   distributed fleet does;
4. the simulator applies the commands and the plant moves by Δt.

Trajectories are recorded from the plant, telemetry and acks from the bus, node events from the
drivers, into the same artefacts as a distributed run (``runlog.write``).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any

from stlfleet.agents.driver import AgentDriver
from stlfleet.mocap_gateway import Gateway, PoseFilter
from stlfleet.mocap_gateway.sources import SimSource
from stlfleet.planner.scenario import Scenario
from stlfleet.protocol.bus import MemoryBus
from stlfleet.protocol.codec import DropCounter
from stlfleet.protocol.events import AckSeen, CommandSent
from stlfleet.protocol.keys import Keys
from stlfleet.protocol.messages import Ack, Clock, CmdVel, HumanCommand, Telemetry
from stlfleet.protocol.routing import accept
from stlfleet.protocol.transport import Inbox
from stlfleet.runlog.write import RunRecorder
from stlfleet.sim.plant import Plant
from stlfleet.sim.process import MISSION_OVER, raw_pose

__all__ = ["InProcessFleet", "PoseGateway", "simulate"]

log = logging.getLogger("stlfleet.simulate")


class PoseGateway:
    """The mocap gateway of the in-process fleet: raw poses from ``<fleet>/mocap/raw/*`` through
    the gateway's own sim source (:meth:`~mocap_gateway.sources.SimSource.convert`: the codec and
    the routing check), then :class:`~mocap_gateway.gateway.Gateway` (the pose
    filter with the gateway's defaults and the scenario's arena and bodies), published on
    ``<fleet>/pose/<body>``. Every drop is counted in :attr:`drops` and logged once."""

    def __init__(self, scenario: Scenario, bus: MemoryBus, keys: Keys) -> None:
        self.keys = keys
        bodies = {a.body for a in scenario.agents}
        if scenario.human is not None:
            bodies.add(scenario.human.body)
        self.gateway = Gateway(
            PoseFilter(arena=scenario.arena, bodies=bodies),
            lambda pose: bus.publish(keys.pose(pose.body), pose),
            name="mocap_gateway[inprocess]",
        )
        self.source = SimSource(bus, keys)
        self.inbox = Inbox()
        bus.subscribe(keys.mocap_raws(), self.inbox.handler)
        bus.declare_token(keys.alive_gateway())

    @property
    def drops(self) -> DropCounter:
        """Raw samples dropped, per (reason, key or body)."""
        return self.gateway.drops

    def pump(self) -> None:
        """Filter and publish every raw sample that arrived."""
        for key, payload in self.inbox.drain():
            self.gateway.handle(self.source.convert(key, payload))


class InProcessFleet:
    """The fleet of ``scenario`` in one process: the plant, the gateway and one driver per agent
    on a memory bus (see the module docstring); ``recorder`` writes the artefacts."""

    def __init__(self, scenario: Scenario, recorder: RunRecorder, keys: Keys | None = None) -> None:
        self.scenario = scenario
        self.rec = recorder
        self.keys = keys or Keys()
        self.plant = Plant(scenario)
        self.bus = MemoryBus()
        """The simulator's session; every other part has its own on the same network."""
        self.gateway = PoseGateway(scenario, self.bus.peer(), self.keys)
        self.drivers = {
            a.id: AgentDriver(
                scenario,
                a.id,
                self.bus.peer(),
                self.keys,
                on_event=recorder.event,
                log_level=logging.DEBUG,
            )
            for a in scenario.agents
        }
        self.inbox = Inbox()
        self.drops = DropCounter()
        self._handlers: dict[type, Callable[[Any], None]] = {
            CmdVel: self._on_cmd_vel,
            Telemetry: self.rec.telemetry,
            Ack: self._on_ack,
        }
        for expr in (self.keys.cmd_vels(), self.keys.telemetries(), self.keys.acks()):
            self.bus.subscribe(expr, self.inbox.handler)
        for driver in self.drivers.values():
            driver.start()
        for driver in self.drivers.values():
            driver.pump()  # presence: every agent sees its neighbours join at t = 0
        self.pending_cmds = list(scenario.commands)
        self.issued = 0
        self.k = 0

    @property
    def t(self) -> float:
        return self.k * self.scenario.dt

    # -- the simulator's side ----------------------------------------------------------------------
    def pump(self) -> None:
        """Take in what the agents published for the simulator and the recorder."""
        for key, payload in self.inbox.drain():
            msg = accept(self.keys, key, payload, self.drops, log=log)
            if msg is not None:
                self._handlers[type(msg)](msg)

    def _on_cmd_vel(self, msg: CmdVel) -> None:
        self.plant.command(msg.agent, msg.u, self.t)

    def _on_ack(self, msg: Ack) -> None:
        self.rec.event(AckSeen.of(msg, self.t))

    def publish_poses(self) -> None:
        """Record the plant's poses and send them as raw mocap samples through the gateway."""
        t = self.t
        for pose in self.plant.poses(t):
            self.rec.sample(t, pose.body, pose.x, pose.y, pose.theta)
            raw = raw_pose(pose.body, t, pose.x, pose.y, pose.theta, frame=self.k)
            self.bus.publish(self.keys.mocap_raw(pose.body), raw)
        self.gateway.pump()

    def send_command(self, text: str, issuer: str = "script") -> HumanCommand:
        """Publish a human command as the console would, stamped now with the person's position."""
        t = self.t
        self.issued += 1
        hp = self.plant.human_pose(t)
        msg = HumanCommand(f"hc{self.issued}", t, text, (hp.x, hp.y) if hp else None, issuer)
        self.rec.event(CommandSent.of(msg))
        self.bus.publish(self.keys.human_command(), msg)
        return msg

    # -- the step ----------------------------------------------------------------------------------
    def step(self) -> None:
        """One control step of every agent (poses in, exchange, NMPC, commands), then Δt of
        plant motion."""
        k, t, dt = self.k, self.t, self.scenario.dt
        self.publish_poses()
        while self.pending_cmds and self.pending_cmds[0].t <= t + 1e-9:
            self.send_command(self.pending_cmds.pop(0).text)
        self.bus.publish(self.keys.clock(), Clock(t, k, dt, lockstep=True))
        for driver in self.drivers.values():
            driver.pump()
            clock = driver.next_clock()
            if clock is None or clock.step != k:
                raise RuntimeError(f"agent {driver.agent_id} did not get the clock of step {k}")
            driver.start_step(clock)
            driver.begin()
            self.pump()
        for driver in self.drivers.values():
            driver.pump()
        for driver in self.drivers.values():
            driver.finish()
            self.pump()
        self.plant.advance(t, dt)
        self.k += 1

    def drop_counts(self) -> dict[str, dict[tuple[str, str], int]]:
        """Messages dropped so far by each part (simulator, gateway, agents), per (reason, key);
        parts that dropped nothing are left out."""
        parts = {"sim": self.drops, "gateway": self.gateway.drops}
        parts |= {f"agent{i}": d.drops for i, d in self.drivers.items()}
        return {name: c.counts() for name, c in parts.items() if c.total}

    def finish(self) -> dict[str, Any]:
        """Record the final poses, end the mission on the bus and write the artefacts; returns
        the summary."""
        self.publish_poses()
        self.bus.publish(self.keys.clock(), Clock(self.t, MISSION_OVER, self.scenario.dt))
        for driver in self.drivers.values():
            driver.pump()
        for part, counts in self.drop_counts().items():
            log.warning("%s dropped messages: %s", part, counts)
        final = {i: list(d.node.planner.tasks.all()) for i, d in self.drivers.items()}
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
