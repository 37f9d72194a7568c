"""``stlfleet agent``: one robot as its own process on the Zenoh network.

The process is a thin shell around :class:`agents.node.AgentNode`. Zenoh callbacks only enqueue;
the main loop decodes, validates and feeds the node, and runs the NMPC on its own thread. Every
step follows the fleet clock (``<fleet>/clock``, published by the simulator in both lockstep and
real time, or by a robot-side clock source):

1. wait for this robot's pose at the step time (bounded), then step 1 of Fig. 2: publish M_i;
2. wait until every live neighbour's M-value for the step is in, and their plans of the previous
   step (bounded by ``exchange_wait``: a late neighbour is ranked from its last value or, if that
   is stale, above this agent — see ``agents.node``);
3. solve P3 and publish the plan, the telemetry, then ``cmd_vel``.

Telemetry carries ``exchange_ms`` (clock received → NMPC start: pose wait and the two-step
exchange) and ``step_ms`` (clock received → command out).

Presence is a liveliness token ``<fleet>/alive/agent/<id>``; neighbours appear and disappear with
theirs (a killed process's token vanishes within milliseconds, a dead link within the lease).
A message that does not decode, or whose sender does not match its key, is dropped, counted and
logged once per (reason, key).
"""

from __future__ import annotations

import logging
import queue
import signal
import threading
import time
from dataclasses import dataclass, replace
from typing import Any

from stlfleet.agents.node import AgentNode, NodeTiming
from stlfleet.planner.scenario import Scenario, load_scenario
from stlfleet.protocol.codec import DropCounter, EncodeError
from stlfleet.protocol.events import RunEvent
from stlfleet.protocol.keys import Keys
from stlfleet.protocol.messages import (
    Ack,
    Bid,
    Clock,
    CmdVel,
    MValue,
    Plan,
    TaskList,
    Telemetry,
)
from stlfleet.protocol.records import TaskRecord
from stlfleet.protocol.routing import accept
from stlfleet.protocol.transport import Inbox, TransportOptions, ZenohBus
from stlfleet.runlog.tasks import records_of

log = logging.getLogger("stlfleet.agent")

TASKS_EVERY = 50  # steps between unconditional task-list publications


@dataclass(frozen=True)
class AgentTiming:
    """Wall-clock bounds of one step (s)."""

    pose_wait: float = 0.2
    exchange_wait: float = 2.0  # lockstep; in real time a fraction of Δt is used instead
    idle_log: float = 10.0


class AgentProcess:
    """One robot's process: node + Zenoh bus + the step loop."""

    def __init__(
        self,
        scenario: Scenario,
        agent_id: int,
        bus: ZenohBus,
        keys: Keys,
        timing: AgentTiming | None = None,
    ) -> None:
        self.scenario = scenario
        self.agent_id = agent_id
        self.bus = bus
        self.keys = keys
        self.timing = timing or AgentTiming()
        self.node = AgentNode(scenario, agent_id, emit=self._emit, timing=NodeTiming())
        self.inbox = Inbox()
        self.presence: queue.SimpleQueue[tuple[str, bool]] = queue.SimpleQueue()
        self.drops = DropCounter()
        self.clock: Clock | None = None
        self.t = 0.0
        self._tasks_sent: tuple[TaskRecord, ...] | None = None
        self.steps_done = 0

    # -- wiring ----------------------------------------------------------------------------------
    def start(self) -> None:
        k = self.keys
        for expr in (k.poses(), k.mvalues(), k.plans(), k.bids(), k.human_command(), k.clock()):
            self.bus.subscribe(expr, self.inbox.handler)
        self.bus.watch_liveliness(
            k.alive_agents(), lambda key, alive: self.presence.put((key, alive))
        )
        self.bus.declare_token(k.alive_agent(self.agent_id))
        self._publish_tasks(0.0)
        log.info(
            "agent %d up on fleet %r (%d neighbours in scenario)",
            self.agent_id,
            k.fleet,
            len(self.scenario.agents) - 1,
        )

    def _emit(self, event: RunEvent) -> None:
        level = max(logging.INFO, logging.getLevelName(event.level))  # DEBUG ones too
        log.log(level, "t=%.1f %s", event.t, event.describe()[:300])
        key = self.keys.event(self.agent_id)
        try:
            self.bus.publish(key, event)
        except EncodeError as exc:  # a producer bug: say so once, keep stepping
            if self.drops.drop("encode", key, str(exc)):
                log.warning("event not sent on %s: %s; further ones are counted", key, exc)

    def _publish_tasks(self, t: float, force: bool = False) -> None:
        """Publish the task sets when they change, and every ``TASKS_EVERY`` steps for consoles
        and viewers that join late."""
        records = records_of(self.node.planner.tasks.all())
        if force or records != self._tasks_sent:
            self.bus.publish(self.keys.tasks(self.agent_id), TaskList(self.agent_id, t, records))
            self._tasks_sent = records

    # -- inputs ------------------------------------------------------------------------------

    def _accept(self, key: str, payload: bytes) -> None:
        msg = accept(self.keys, key, payload, self.drops, log=log)
        if msg is None:
            return
        if isinstance(msg, Clock):
            if self.clock is None or msg.step > self.clock.step or msg.step < 0:
                self.clock = msg
            return
        self.node.receive(msg)

    def pump(self) -> None:
        """Feed everything that arrived to the node (presence first)."""
        while True:
            try:
                key, alive = self.presence.get_nowait()
            except queue.Empty:
                break
            j = self.keys.agent_id(key)
            if j is not None and j in self.scenario.agent_ids:
                self.node.set_live(j, alive, self.t)
        for key, payload in self.inbox.drain():
            self._accept(key, payload)

    def _wait(self, until: float, done: Any) -> bool:
        while True:
            self.pump()
            if done():
                return True
            remaining = until - time.monotonic()
            if remaining <= 0:
                return False
            self.inbox.wait(min(remaining, 0.01))

    # -- the step ----------------------------------------------------------------------------
    def run_step(self, clock: Clock) -> None:
        k, t = clock.step, clock.t
        self.t = t
        realtime_budget = 0.4 * clock.dt
        start = time.monotonic()

        def have_pose() -> bool:
            pose = self.node.poses.get(self.node.body)
            return pose is not None and pose.t >= t - 1e-6

        self._wait(start + self.timing.pose_wait, have_pose)
        for msg in self.node.begin_step(k, t):
            self._publish(msg)
        wait = self.timing.exchange_wait if self.lockstep else realtime_budget

        def exchanged() -> bool:
            if not self.node.ready(t):
                return False
            return (
                all(
                    j not in self.node.plans or self.node.plans[j].step >= k - 1
                    for j in self.node.neighbours()
                )
                if k > 0
                else True
            )

        if not self._wait(time.monotonic() + wait, exchanged):
            missing = [
                j
                for j in self.node.neighbours()
                if j not in self.node.mvalues or self.node.mvalues[j].step < k
            ]
            log.warning("step %d: exchange deadline passed, missing M-values from %s", k, missing)
        exchange_ms = 1e3 * (time.monotonic() - start)
        out = self.node.finish_step(k, t)
        step_ms = 1e3 * (time.monotonic() - start)
        # plans and telemetry first: once the simulator has every cmd_vel it starts the next step
        for msg in sorted(out, key=lambda m: isinstance(m, CmdVel)):
            if isinstance(msg, Telemetry):
                msg = replace(msg, step_ms=step_ms, exchange_ms=exchange_ms)
            self._publish(msg)
        self._publish_tasks(t, force=k % TASKS_EVERY == 0)
        self.steps_done += 1

    lockstep: bool = True  # from the latest clock message

    def _publish(self, msg: Any) -> None:
        k, i = self.keys, self.agent_id
        key = {
            MValue: k.mvalue(i),
            Bid: k.bid(i),
            Plan: k.plan(i),
            Telemetry: k.telemetry(i),
            CmdVel: k.cmd_vel(i),
            Ack: k.ack(i),
        }[type(msg)]
        self.bus.publish(key, msg)

    def run(self, stop: threading.Event) -> int:
        """Follow the clock until the mission is over (clock step −1) or ``stop`` is set."""
        last = -1
        last_log = time.monotonic()
        while not stop.is_set():
            self.pump()
            c = self.clock
            if c is not None and c.step < 0:
                log.info("mission over after %d steps", self.steps_done)
                break
            if c is not None and c.step > last:
                if c.step > last + 1 and last >= 0:
                    log.warning("skipped %d clock steps (computing too slowly?)", c.step - last - 1)
                self.lockstep = c.lockstep
                last = c.step
                self.run_step(c)
                last_log = time.monotonic()
                continue
            if time.monotonic() - last_log > self.timing.idle_log:
                log.info("waiting for the fleet clock on %s", self.keys.clock())
                last_log = time.monotonic()
            self.inbox.wait(0.01)
        if self.drops.total:
            log.info("dropped messages: %s", self.drops.counts())
        return 0


def agent_main(
    scenario_path: str,
    agent_id: int,
    *,
    fleet: str = "stlfleet",
    transport: TransportOptions | None = None,
    timing: AgentTiming | None = None,
    stop: threading.Event | None = None,
) -> int:
    """Run agent ``agent_id`` of the scenario until the mission ends or SIGINT/SIGTERM."""
    scenario = load_scenario(scenario_path)
    if agent_id not in scenario.agent_ids:
        raise SystemExit(
            f"agent {agent_id} is not in {scenario_path} (agents {scenario.agent_ids})"
        )
    stop = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    with ZenohBus(transport or TransportOptions()) as bus:
        proc = AgentProcess(scenario, agent_id, bus, Keys(fleet), timing)
        proc.start()
        return proc.run(stop)
