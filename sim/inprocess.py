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

``simulate(..., planner="centralized")`` (:class:`CentralizedFleet`) runs the same agents but
replaces their P3 solves of step 3 by one joint P3 over every agent (``planner.centralized``),
the centralized baseline of the paper's Fig. 5.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

from stlfleet.agents.driver import AgentDriver
from stlfleet.mocap_gateway import Gateway, PoseFilter
from stlfleet.mocap_gateway.sources import SimSource
from stlfleet.planner.centralized import JointMember, JointNmpc
from stlfleet.planner.nmpc import NmpcInput, NmpcSolution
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

__all__ = ["PLANNERS", "CentralizedFleet", "InProcessFleet", "PoseGateway", "simulate"]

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
        self._finish_agents()
        self.plant.advance(t, dt)
        self.k += 1

    def _finish_agents(self) -> None:
        """Step 2 of every agent in turn (each solves its own P3), delivering after each."""
        for driver in self.drivers.values():
            driver.finish()
            self.pump()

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


class _Parked:
    """One agent's step 2 on a thread of its own that stops at its P3 solve and waits there for
    the joint solution. Only one thread runs at a time — the caller's or this one, handing over
    explicitly — so the run stays deterministic."""

    def __init__(self, run: Callable[[], None]) -> None:
        self._run = run
        self.inp: NmpcInput | None = None
        self._sol: NmpcSolution | None = None
        self.done = False
        self._error: BaseException | None = None
        self._go = threading.Semaphore(0)
        self._back = threading.Semaphore(0)
        self._thread = threading.Thread(target=self._main, daemon=True)

    def _main(self) -> None:
        try:
            self._run()
        except BaseException as exc:  # handed to the caller by check()
            self._error = exc
        finally:
            self.done = True
            self._back.release()

    def start(self) -> None:
        """Run until the agent asks for its P3 solution (:attr:`inp` set) or its step is done."""
        self._thread.start()
        self._back.acquire()

    def park(self, inp: NmpcInput) -> NmpcSolution:
        """On the agent's thread: hand over ``inp`` and wait for the solution."""
        if self.inp is not None:
            raise RuntimeError("one P3 solve per agent and step")
        self.inp = inp
        self._back.release()
        self._go.acquire()
        assert self._sol is not None
        return self._sol

    def resume(self, sol: NmpcSolution) -> None:
        """Give the parked agent its solution and run its step to the end."""
        self._sol = sol
        self._go.release()
        self._back.acquire()
        self._thread.join()

    def check(self) -> None:
        if self._error is not None:
            raise self._error


class CentralizedFleet(InProcessFleet):
    """The in-process fleet planned centrally (the baseline of the paper's Fig. 5): the same
    agent nodes — commands, allocation (Algorithm 1), task sets, CBF slots, fallbacks and the
    last safety layer — but one joint P3 over every agent per step (``planner.centralized``),
    with pairwise collision constraints instead of tunnels. The joint solve time of every step
    is each agent's ``solve_ms`` and goes to ``summary.json``'s ``centralized`` block."""

    def __init__(self, scenario: Scenario, recorder: RunRecorder, keys: Keys | None = None) -> None:
        super().__init__(scenario, recorder, keys)
        bodies = frozenset(a.body for a in scenario.agents)
        for driver in self.drivers.values():
            node = driver.node
            node.planner = JointMember.of(node.planner, bodies, self._ask)
        self.joint = JointNmpc(
            {i: d.node.planner.p3 for i, d in self.drivers.items()},
            scenario.agent_safe,
            scenario.cbf,
        )
        self._jobs: dict[int, _Parked] = {}
        recorder.centralized_ms = []

    def _ask(self, agent_id: int, inp: NmpcInput) -> NmpcSolution:
        return self._jobs[agent_id].park(inp)

    def _finish_agents(self) -> None:
        """Step 2 of every agent up to its P3, one joint solve, then the rest of every step."""
        self._jobs = {i: _Parked(d.finish) for i, d in self.drivers.items()}
        for job in self._jobs.values():
            job.start()
            job.check()
            self.pump()
        waiting = {i: job.inp for i, job in self._jobs.items() if job.inp is not None}
        if waiting:
            res = self.joint.solve(waiting)
            self.rec.joint_solve(res.solver_ms)
            for i, job in self._jobs.items():
                if i in waiting:
                    job.resume(res.by_agent[i])
                    job.check()
                    self.pump()
        self._jobs = {}


PLANNERS = {"distributed": InProcessFleet, "centralized": CentralizedFleet}
"""``simulate --planner``: each agent its own P3 (the paper's method), or one joint P3."""


def simulate(
    scenario: Scenario,
    out_dir: str | Path,
    *,
    progress: Callable[[int, int], None] | None = None,
    steps: int | None = None,
    planner: str = "distributed",
) -> dict[str, Any]:
    """Run ``scenario`` to its end (or ``steps`` steps) and write the run artefacts; ``planner``
    is one of :data:`PLANNERS`."""
    if planner not in PLANNERS:
        raise ValueError(f"unknown planner {planner!r}; use one of {sorted(PLANNERS)}")
    fleet = PLANNERS[planner](scenario, RunRecorder(out_dir))
    n_steps = scenario.steps if steps is None else steps
    for k in range(n_steps):
        fleet.step()
        if progress:
            progress(k + 1, n_steps)
    return fleet.finish()
