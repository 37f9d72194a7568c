"""The step driver of one agent: an :class:`agents.node.AgentNode` on any bus (``protocol.bus``).

The same driver runs the agent process on Zenoh (``agents.process``) and every agent of
``stlfleet simulate`` on a :class:`~protocol.bus.MemoryBus` (``sim.inprocess``), so both decode
every message with the codec, check it with :func:`protocol.routing.accept` and publish on the
same keys. Bus handlers only enqueue; :meth:`AgentDriver.pump` decodes, checks and feeds the node
from the thread that runs the step. A message that does not decode, or whose key does not fit it,
is dropped, counted in :attr:`AgentDriver.drops` and logged once per (reason, key).

A step is two phases around the M-value exchange (Fig. 2), with the node saying what it still
waits for (:meth:`AgentNode.readiness`):

1. :meth:`~AgentDriver.begin` — once this robot's pose at the step time is in: M_i, bids and acks
   out (step 1);
2. :meth:`~AgentDriver.finish` — once every live neighbour's M-value of the step, carrying its
   plan of the previous step (``MValue.plan``), is in (or the caller's deadline passed): the NMPC,
   then plan (for viewers and recorders; the next M-value takes it to the neighbours), telemetry,
   acks and finally ``cmd_vel`` out (the simulator starts the next step once it has every command);
   after that, in the time until the next clock, the road map of a person's new stop
   (:meth:`AgentPlanner.prepare_guidance <stlfleet.planner.agent.AgentPlanner.prepare_guidance>`)
   and, in real time, the soft-slack refinement of P3 that a late step (past
   :data:`HURRY_AFTER` of Δt when it solved) put off, while at least :data:`REFINE_BEFORE` of
   Δt is left (:meth:`NmpcSolver.refine_pending
   <stlfleet.planner.nmpc.NmpcSolver.refine_pending>`) and an NMPC instance a step queued
   (:meth:`NmpcSolver.build_pending <stlfleet.planner.nmpc.NmpcSolver.build_pending>`).

:meth:`~AgentDriver.run_step` puts the phases together with bounded waits for a process on its own
(Zenoh); an in-process fleet calls the phases of all its agents in turn and delivers in between,
so nothing waits. Telemetry carries ``exchange_ms`` (step start → NMPC start; ``pose_ms`` of it
until step 1 began), what the exchange still missed at its deadline, and ``step_ms`` (step start
→ command out), counting only this agent's own waits and work.

The M-values come on one subscription to every agent's key, or, for a radius graph, on one per
robot within its reach (:meth:`AgentNode.listening <stlfleet.agents.node.AgentNode.listening>`,
renewed at the end of each step before ``cmd_vel``): an agent is woken only by robots that can
come near.

Presence is the liveliness token ``<fleet>/alive/agent/<id>``; neighbours appear and disappear
with theirs. Every agent serves its memory of the fleet's accepted human commands
(:meth:`AgentNode.ledger`) on the queryable ``<fleet>/agent/<id>/ledger``, answered from a
snapshot taken on the step thread at the end of each step; whenever a neighbour appears the
driver asks that neighbour's ledger (again every :data:`ASK_EVERY` s, up to :data:`ASK_TRIES`
times, until it answers: a queryable may be announced after the token), and the replies go
through the inbox and the routing checks like any message, so a restarted agent takes back its
human tasks (``agents.node``). The node's events are logged, published on
``<fleet>/agent/<id>/event`` and handed
to ``on_event`` if given (the in-process run records them directly).
"""

from __future__ import annotations

import contextlib
import logging
import statistics
import threading
import time
from collections import deque
from collections.abc import Callable, Collection, Iterator
from dataclasses import dataclass, replace
from typing import Any

from stlfleet.agents.node import AgentNode, NodeEvent, NodeTiming, Readiness
from stlfleet.planner.scenario import Scenario
from stlfleet.protocol.bus import Bus, Subscription
from stlfleet.protocol.codec import DropCounter, EncodeError, encode
from stlfleet.protocol.keys import Keys
from stlfleet.protocol.messages import Clock, CmdVel, CommandLedger, TaskList, Telemetry
from stlfleet.protocol.records import TaskRecord
from stlfleet.protocol.routing import AGENT_TOPIC_TYPES, accept
from stlfleet.protocol.transport import Inbox
from stlfleet.runlog.tasks import records_of

__all__ = [
    "ASK_EVERY",
    "ASK_TRIES",
    "HURRY_AFTER",
    "REFINE_BEFORE",
    "TASKS_EVERY",
    "AgentDriver",
    "AgentTiming",
    "LeadEstimate",
]

log = logging.getLogger("stlfleet.agent")

TASKS_EVERY = 50
"""Steps between unconditional task-list publications (for consoles and viewers joining late)."""

ASK_EVERY = 0.5
"""s (wall clock) between asks of a neighbour's ledger that has not answered yet."""
ASK_TRIES = 8
"""Asks of one appearing neighbour's ledger before giving up (it is logged)."""

HURRY_AFTER = 0.5
"""Share of Δt: a real-time step that comes to its NMPC later than this after its clock's tick
puts off the soft-slack refinement of P3 until its command is out (``NmpcSolver.
defer_refines``), since a refine would then take it past Δt. A step on time refines inside,
as in lockstep."""

REFINE_BEFORE = 0.3
"""Share of Δt that must be left until the next clock for a real-time agent to run, after its
command, the soft-slack refinement its step put off (``NmpcSolver.defer_refines``): a refine
takes 5–50 ms on a loaded two-core machine, and one that runs into the next step makes that
step late; when less is left it is dropped and the next step's RTI point is judged again."""

_IDLE = 0.25  # s: longest a wait blocks with nothing arriving (to see a stop, a due ledger ask)


@dataclass(frozen=True)
class AgentTiming:
    """Wall-clock bounds of one step (s) when the driver waits on its own (:meth:`run_step`)."""

    pose_wait: float = 0.2
    exchange_wait: float = 2.0  # lockstep; in real time a fraction of Δt is used instead
    idle_log: float = 10.0
    realtime_share: float = 0.4  # of Δt: the exchange wait in real time


class AgentDriver:
    """Agent ``agent_id`` of ``scenario`` on ``bus``: subscriptions, presence, the two step phases
    and the clock loop (see the module docstring). The driver does not own the bus.

    ``on_event`` gets every node event as well (the in-process run records them from there);
    ``log_level`` is the level of the routine lines (start-up, one per event): the in-process
    fleet, whose events go to ``events.jsonl`` anyway, passes DEBUG.
    """

    def __init__(
        self,
        scenario: Scenario,
        agent_id: int,
        bus: Bus,
        keys: Keys,
        *,
        timing: AgentTiming | None = None,
        node_timing: NodeTiming | None = None,
        on_event: Callable[[NodeEvent], None] | None = None,
        log_level: int = logging.INFO,
    ) -> None:
        self.scenario = scenario
        self.agent_id = agent_id
        self.bus = bus
        self.keys = keys
        self.timing = timing or AgentTiming()
        self.node = AgentNode(scenario, agent_id, timing=node_timing or NodeTiming())
        # the NMPC's solve time is the wall time of its solver call (the planner reads no clock)
        self.node.planner.solver.timer = time.perf_counter
        self.on_event = on_event
        self.log_level = log_level
        self.inbox: Inbox[tuple[str, bytes | bool]] = Inbox()
        """Messages ``(key, payload)`` and presence changes ``(key, alive)`` in one queue, so
        that a wait wakes for either and never polls."""
        self.drops = DropCounter()
        self.clock: Clock | None = None
        """The newest fleet clock received."""
        self.current: Clock | None = None
        """The clock of the step being run (or last run)."""
        self.t = 0.0
        self.steps_done = 0
        self._key_of: dict[type, str] = {
            cls: getattr(keys, topic)(agent_id) for topic, cls in AGENT_TOPIC_TYPES.items()
        }
        self._handlers: dict[type, Callable[[Any], None]] = {Clock: self._on_clock}
        self._tasks_of: object = None
        self._tasks_sent: tuple[TaskRecord, ...] | None = None
        self._spent = 0.0  # s of this agent's own waiting and work in the current step
        self._pose_ms = 0.0  # of that, ms until step 1 began (the wait for the own pose)
        self.deadline_misses = 0
        """Real time: steps whose command went out more than Δt after they began, plus clock
        steps skipped (each in telemetry as the running count)."""
        self._block_start: float | None = None
        self._ledger: bytes | None = None  # the snapshot the queryable answers with
        self._ledger_version = -1
        self._asking: dict[int, tuple[float, int]] = {}  # neighbour → (next ask, asks so far)
        self.lead = LeadEstimate()
        # after finish() until the next clock: neighbours leaving then are held (pump)
        self._between_steps = False
        self._held_losses: set[int] = set()
        # the M-value subscriptions: one on every agent's key, or one per agent listened to
        self._mvalues_all: Subscription | None = None
        self._mvalue_subs: dict[int, Subscription] = {}

    # -- wiring ----------------------------------------------------------------------------------
    def start(self) -> None:
        """Subscribe to the agent's inputs, watch presence, declare its token, publish its tasks."""
        k = self.keys
        # no plans: each neighbour's comes inside its next M-value (one wake-up, not two)
        inputs = (k.poses(), k.bids(), k.human_command(), k.stop())
        for expr in (*inputs, k.acks(), k.clock()):
            self.bus.subscribe(expr, self.inbox.handler)
        self._listen()
        self._snapshot_ledger()
        self.bus.declare_queryable(k.ledger(self.agent_id), lambda: self._ledger)
        self.bus.watch_liveliness(k.alive_agents(), self._on_presence)
        self.bus.declare_token(k.alive_agent(self.agent_id))
        self._publish_tasks(0.0)
        log.log(
            self.log_level,
            "agent %d up on fleet %r (%d neighbours in scenario)",
            self.agent_id,
            k.fleet,
            len(self.scenario.agents) - 1,
        )

    def _listen(self) -> None:
        """Subscribe to the M-values the node listens to (:meth:`AgentNode.listening`): every
        agent's key at once, or, for a radius graph, each robot's within reach (ending the
        subscriptions of robots that went out of it)."""
        wanted = self.node.listening()
        if wanted is None:
            if self._mvalues_all is None:
                self._mvalues_all = self.bus.subscribe(self.keys.mvalues(), self.inbox.handler)
            return
        for j in sorted(set(self._mvalue_subs) - wanted):
            self._mvalue_subs.pop(j).undeclare()
        for j in sorted(wanted - set(self._mvalue_subs)):
            self._mvalue_subs[j] = self.bus.subscribe(self.keys.mvalue(j), self.inbox.handler)

    def prepare(self) -> None:
        """Build the NMPC's instances of full slot capacity before the mission starts, so that a
        real-time step never waits for a build (``planner.nmpc``: an unbuilt size is solved in a
        larger built one while its own is built off the step)."""
        t0 = time.perf_counter()
        n = self.node.planner.solver.prepare()
        log.log(
            self.log_level, "NMPC ready: %d solver instances in %.2f s", n, time.perf_counter() - t0
        )

    def _on_presence(self, key: str, alive: bool) -> None:
        self.inbox.put((key, alive))

    # -- inputs ----------------------------------------------------------------------------------
    def pump(self) -> None:
        """Feed everything that arrived to the node: presence first, then messages in order.
        Once the mission is over (a clock of step −1, also in this batch) agents leaving is
        the end of the run, not a fault: presence is no longer fed (no re-allocations then).
        A neighbour that leaves after this agent finished its step and before the next clock
        came may have left because it had that clock, the end of the mission (presence and
        the clock travel apart): its loss is held until the next clock, and dropped if that
        one ends the mission."""
        presence: list[tuple[str, bool]] = []
        msgs = []
        for key, payload in self.inbox.drain():
            if isinstance(payload, bool):
                presence.append((key, payload))
            elif (m := accept(self.keys, key, payload, self.drops, log=log)) is not None:
                msgs.append(m)
        over = any(isinstance(m, Clock) and m.step < 0 for m in msgs) or (
            self.clock is not None and self.clock.step < 0
        )
        if over:
            self._held_losses.clear()
        for key, alive in presence if not over else ():
            j = self.keys.agent_id(key)
            if j is not None and j in self.scenario.agent_ids:
                if not alive and self._between_steps:
                    self._held_losses.add(j)
                    continue
                self._held_losses.discard(j)
                if alive and j != self.agent_id and j not in self.node.live:
                    self._asking[j] = (0.0, 0)  # a neighbour appeared: ask what it remembers
                self.node.set_live(j, alive, self.t)
        for msg in msgs:
            if isinstance(msg, CommandLedger):
                self._asking.pop(msg.agent, None)
            self._handlers.get(type(msg), self.node.receive)(msg)
        self._flush_events()
        if self._asking:
            self._ask_ledgers()
        self.node.awaiting_ledgers = frozenset(self._asking)

    def _ask_ledgers(self) -> None:
        """Ask the ledger of each appeared neighbour that has not answered yet, when due."""
        now = time.monotonic()
        for j, (due, tries) in list(self._asking.items()):
            if j not in self.node.live or tries >= ASK_TRIES:
                if tries >= ASK_TRIES:
                    log.warning("agent %d never answered for its ledger (%d asks)", j, tries)
                del self._asking[j]
            elif now >= due:
                self._asking[j] = (now + ASK_EVERY, tries + 1)
                self.bus.query(self.keys.ledger(j), self.inbox.handler, timeout=ASK_EVERY)

    def _snapshot_ledger(self) -> None:
        """Encode the node's ledger for the queryable when it changed (read on Zenoh threads);
        once per step at most, after the step's acks (a few ms for hundreds of commands)."""
        if self.node.ledger_version == self._ledger_version:
            return
        self._ledger_version = self.node.ledger_version
        try:
            self._ledger = encode(self.node.ledger(self.t))
        except EncodeError as exc:  # too big or invalid: answer with the last good one
            if self.drops.drop("encode", self.keys.ledger(self.agent_id), str(exc)):
                log.warning("ledger not served: %s", exc)

    def _on_clock(self, msg: Clock) -> None:
        if self.clock is None or msg.step > self.clock.step or msg.step < 0:
            self.clock = msg
            if not msg.lockstep and msg.step >= 0:
                self.lead.clock_seen(msg.t, time.monotonic())

    def next_clock(self) -> Clock | None:
        """The newest clock if it starts a step not run yet (or ends the mission), else None."""
        c = self.clock
        if c is None or (self.current is not None and 0 <= c.step <= self.current.step):
            return None
        return c

    # -- outputs ---------------------------------------------------------------------------------
    def _publish(self, msg: Any) -> None:
        self.bus.publish(self._key_of[type(msg)], msg)

    def _flush_events(self) -> None:
        for event in self.node.take_events():
            self._emit(event)

    def _emit(self, event: NodeEvent) -> None:
        if self.log_level >= logging.INFO:  # a process logs each event at its level, INFO at least
            level = max(self.log_level, logging.getLevelName(event.level))
        else:
            level = self.log_level
        log.log(level, "t=%.1f %s", event.t, event.describe()[:300])
        key = self.keys.event(self.agent_id)
        try:
            self.bus.publish(key, event)
        except EncodeError as exc:  # a producer bug: say so once, keep stepping
            if self.drops.drop("encode", key, str(exc)):
                log.warning("event not sent on %s: %s; further ones are counted", key, exc)
        if self.on_event is not None:
            self.on_event(event)

    def _publish_tasks(self, t: float, force: bool = False) -> None:
        """Publish the task sets when they change, and when ``force``d."""
        tasks = self.node.planner.tasks
        if tasks is self._tasks_of and not force:
            return  # the same (immutable) sets as last time: the same records
        self._tasks_of = tasks
        records = records_of(tasks.all())
        if force or records != self._tasks_sent:
            self._publish(TaskList(self.agent_id, t, records))
            self._tasks_sent = records

    # -- the step --------------------------------------------------------------------------------
    @contextlib.contextmanager
    def _timed(self) -> Iterator[None]:
        """Count the time inside as this agent's own (waiting or working) in the step."""
        self._block_start = time.perf_counter()
        try:
            yield
        finally:
            self._spent += time.perf_counter() - self._block_start
            self._block_start = None

    def _elapsed_ms(self) -> float:
        running = 0.0 if self._block_start is None else time.perf_counter() - self._block_start
        return 1e3 * (self._spent + running)

    def start_step(self, clock: Clock) -> None:
        """Take ``clock`` as the step to run now (warns when clock steps were skipped)."""
        last = self.current
        if last is not None and clock.step > last.step + 1:
            log.warning(
                "skipped %d clock steps (computing too slowly?)", clock.step - last.step - 1
            )
            if not clock.lockstep:
                self.deadline_misses += clock.step - last.step - 1
        self.current, self.t = clock, clock.t
        self._spent = 0.0
        self._pose_ms = 0.0
        self._between_steps = False
        for j in sorted(self._held_losses):  # a new step: they did not leave for the end
            self.node.set_live(j, False, self.t)
        self._held_losses.clear()
        if not clock.lockstep:  # builds between steps; never in lockstep (reproducible results)
            self.node.planner.solver.defer_builds()

    def readiness(self) -> Readiness:
        """What the current step still waits for (see :meth:`AgentNode.readiness`)."""
        assert self.current is not None, "no step started"
        return self.node.readiness(self.current.step, self.current.t)

    def begin(self) -> None:
        """Step 1 of Fig. 2: compute and publish M_i, bids and acks of the current step."""
        assert self.current is not None, "no step started"
        self._pose_ms = self._elapsed_ms()  # the wait for the own pose, if there was one
        with self._timed():
            out = self.node.begin_step(self.current.step, self.current.t)
            self._flush_events()
            # the task sets first: whoever reads an ack then already has the tasks it changed
            self._publish_tasks(self.current.t)
            for msg in out:
                self._publish(msg)

    def finish(self) -> None:
        """Step 2 and the NMPC: publish plan, telemetry and acks, then ``cmd_vel``. Logs what the
        exchange still missed if it is not complete (its deadline passed)."""
        clock = self.current
        assert clock is not None, "no step started"
        with self._timed():
            missing = self.readiness()
            if not missing.exchanged:
                log.warning(
                    "step %d: exchange deadline passed, missing %s", clock.step, missing.describe()
                )
            exchange_ms = self._elapsed_ms()
            lead = 0.0
            if not clock.lockstep:  # a late step puts its soft-slack refinement off (nmpc)
                now = time.monotonic()
                lead = self.lead.lead(clock.t, clock.dt, now)
                late = self.lead.behind(clock.t, now) > HURRY_AFTER * clock.dt
                self.node.planner.solver.defer_refines(late)
            out = self.node.finish_step(clock.step, clock.t, lead=lead)
            self._flush_events()
            step_ms = self._elapsed_ms()
            self.lead.worked(1e-3 * (step_ms - exchange_ms))
            if not clock.lockstep and step_ms > 1e3 * clock.dt:
                self.deadline_misses += 1
                log.warning("step %d overran Δt: %.0f ms", clock.step, step_ms)
            # task sets (before the acks that changed them), plans and telemetry first: with
            # every cmd_vel in, the simulator starts the next step
            self._publish_tasks(clock.t, force=clock.step % TASKS_EVERY == 0)
            self._listen()  # before cmd_vel: the next step's M-values must find the new ones
            for msg in sorted(out, key=lambda m: isinstance(m, CmdVel)):
                if isinstance(msg, Telemetry):
                    msg = replace(
                        msg,
                        step_ms=step_ms,
                        exchange_ms=exchange_ms,
                        pose_ms=self._pose_ms,
                        late_mvalues=len(missing.mvalues_missing),
                        late_plans=len(missing.plans_missing),
                        deadline_misses=self.deadline_misses,
                        lead_ms=1e3 * lead,
                    )
                self._publish(msg)
            self._snapshot_ledger()
            # the command is out: what the next step would otherwise build first (a person's
            # new stop in the road map) is built now, in the time until the next clock
            t0 = time.perf_counter()
            if self.node.planner.prepare_guidance():
                ms = 1e3 * (time.perf_counter() - t0)
                log.debug("road map built between steps in %.1f ms", ms)
            # the soft-slack refinement the step put off, while time is left before the next
            # clock; its plan warm-starts the next step
            solver = self.node.planner.solver
            if not clock.lockstep and solver.refine_waiting:
                t0 = time.perf_counter()
                left = clock.dt - self.lead.behind(clock.t, time.monotonic())
                if left >= REFINE_BEFORE * clock.dt and solver.refine_pending():
                    ms = 1e3 * (time.perf_counter() - t0)
                    log.debug("soft-slack refine ran after the command in %.1f ms", ms)
            # and an NMPC instance a real-time step asked for, one at a time, on this thread
            # (CasADi is not thread-safe: planner.nmpc)
            t0 = time.perf_counter()
            if not clock.lockstep and self.node.planner.solver.build_pending(limit=1):
                ms = 1e3 * (time.perf_counter() - t0)
                log.debug("NMPC instance built between steps in %.1f ms", ms)
        self.steps_done += 1
        self._between_steps = True

    def wait_until(
        self,
        done: Callable[[], bool],
        timeout: float,
        awaited: Callable[[], Collection[str]] | None = None,
    ) -> bool:
        """Pump until ``done()`` or ``timeout`` s pass, blocking on the inbox in between; True
        if ``done``. With a timeout of 0 it pumps once and never blocks. ``awaited`` gives the
        keys of the samples ``done`` still needs (empty: any may do): the wait then wakes once
        they are all in, not for each sample (:meth:`Inbox.wait`)."""
        with self._timed():
            until = time.monotonic() + timeout
            while True:
                self.pump()
                if done():
                    return True
                remaining = until - time.monotonic()
                if remaining <= 0:
                    return False
                keys = awaited() if awaited is not None else None
                self.inbox.wait(min(remaining, _IDLE), keys=keys)

    def _pose_key(self) -> tuple[str, ...]:
        return (self.keys.pose(self.node.body),)

    def _exchange_keys(self) -> frozenset[str]:
        """The keys of the M-values the current step still waits for; empty (wake for
        anything) while bids are missing, since a bid wait is per command, not per key.
        No plan keys: a neighbour's plan of the previous step comes inside its M-value of this
        step (:meth:`AgentNode.readiness`), so once the M-value is in the plan is in too, or
        that step was skipped."""
        r = self.readiness()
        if r.bids_missing:
            return frozenset()
        return frozenset(self.keys.mvalue(j) for j in r.mvalues_missing)

    def run_step(self, clock: Clock) -> None:
        """One whole step on its own: wait (bounded) for the own pose, step 1, wait (bounded)
        for the exchange, step 2. In real time the exchange gets a share of Δt."""
        self.start_step(clock)
        self.wait_until(lambda: self.node.has_pose(clock.t), self.timing.pose_wait, self._pose_key)
        self.begin()
        if clock.lockstep:
            wait = self.timing.exchange_wait
        else:
            wait = self.timing.realtime_share * clock.dt
        self.wait_until(lambda: self.readiness().exchanged, wait, self._exchange_keys)
        self.finish()

    def run(self, stop: threading.Event) -> int:
        """Follow the fleet clock until the mission is over (clock step −1) or ``stop`` is set;
        returns 0."""
        last_log = time.monotonic()
        while not stop.is_set():
            self.pump()
            c = self.next_clock()
            if c is not None and c.step < 0:
                log.info("mission over after %d steps", self.steps_done)
                solver = self.node.planner.solver
                log.info(
                    "NMPC: %d solves in a larger instance than their own (padded), "
                    "%d instances built inside a step, %d sizes built; soft refines after "
                    "the command: %d run, %d dropped",
                    solver.padded_solves,
                    solver.builds_in_solve,
                    len({k[1:] for k in solver.built_sizes()}),
                    solver.deferred_refines,
                    solver.dropped_refines,
                )
                break
            if c is not None:
                self.run_step(c)
                last_log = time.monotonic()
                continue
            if time.monotonic() - last_log > self.timing.idle_log:
                log.info("waiting for the fleet clock on %s", self.keys.clock())
                last_log = time.monotonic()
            # what else arrives between steps is taken in with the clock (one wake-up)
            self.inbox.wait(_IDLE, keys=(self.keys.clock(),))
        if self.drops.total:
            log.info("dropped messages: %s", self.drops.counts())
        return 0


class LeadEstimate:
    """How long after its step's time a real-time command starts to act (``planner.latency``).

    The fleet clock ticks on a fixed schedule, so the arrival of each tick gives the offset
    between this machine's monotonic clock and mission time; the smallest offset over the last
    :attr:`window` ticks is the one least delayed by this process being busy. The lead of a step
    is then the mission time now, minus the step's time, plus the median time the rest of a step
    (order, tunnels, P3, publishing) took recently, capped at Δt."""

    window = 50

    def __init__(self) -> None:
        self._offsets: deque[float] = deque(maxlen=self.window)
        self._work: deque[float] = deque(maxlen=20)

    def clock_seen(self, t: float, wall: float) -> None:
        """A tick of mission time ``t`` (s) was taken in at monotonic time ``wall``."""
        self._offsets.append(wall - t)

    def worked(self, seconds: float) -> None:
        """A step's planning and publishing took ``seconds``."""
        self._work.append(max(0.0, seconds))

    def behind(self, t: float, wall: float) -> float:
        """Mission seconds from ``t`` to monotonic time ``wall`` (0 before any tick)."""
        if not self._offsets:
            return 0.0
        return wall - min(self._offsets) - t

    def lead(self, t: float, dt: float, wall: float) -> float:
        """Seconds after ``t`` at which a command planned now acts (0 before any tick)."""
        if not self._offsets:
            return 0.0
        work = statistics.median(self._work) if self._work else 0.0
        return min(max(self.behind(t, wall) + work, 0.0), dt)
