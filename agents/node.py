"""The agent node: one robot's side of the two-step exchange (Fig. 2) and Algorithm 1.

It is transport-free and clock-free: messages go in through :meth:`AgentNode.receive`, mission
time comes in as an argument, and every step returns the messages to publish. Structured events
(commands, allocations, priority changes, fallbacks) go to its :attr:`~AgentNode.outbox`, which
the shell drains with :meth:`~AgentNode.take_events`. The node says itself when a step can go on
(:meth:`~AgentNode.readiness`). One step driver (``agents.driver``) connects a node to a bus:
Zenoh in the agent process, memory in ``stlfleet simulate``.

A step has two halves, with a message exchange between them:

1. :meth:`begin_step` — read the latest pose, compute M_i (eq. 22), take in queued human commands
   (apply "all agents" / "agent i" commands, bid eq. 35 for "n agents" commands), and return the
   ``MValue`` and ``Bid`` messages for the neighbours.
2. :meth:`finish_step` — once every live neighbour's M-value for this step is in (or the shell's
   deadline passed): order L^i by Definition 1, decide allocations (eq. 36), build tunnels from the
   higher-priority neighbours' latest plans, solve P3 and return ``CmdVel``, ``Plan``,
   ``Telemetry`` and any ``Ack``.

Late and lost messages:

* a neighbour whose M-value for this step did not arrive is ranked with its last known value if it
  is at most ``mvalue_max_age`` old, else ranked *above* this agent (so this agent avoids it);
* a bid for an "n agents" command is awaited up to ``bid_max_wait`` of mission time; an
  agent whose bid is still missing then is left out of that allocation (and logged). Bids go to
  the whole fleet whatever the graph (:meth:`~AgentNode.bidders`): "one agent" is one of the
  fleet;
* a neighbour's plan is used in absolute time; a plan older than ``plan_max_age`` (or none) is
  replaced by the disc of every point the neighbour can have reached since it was last known
  (the freshest of its plan, M-value and pose), growing at its top speed with the age of that
  data and over the horizon (``planner.tunnel``); it is avoided over the whole horizon whatever
  its rank, and the robot stops while that disc holds it;
* a pose older than ``pose_max_age`` (or missing) stops the robot: zero command, logged reason;
* a robot that mocap still sees but whose agent is not a live neighbour (it died, is cut off, was
  never started, or is beyond a radius graph's reach) is avoided as the same growing disc around
  its tracked position.

A radius graph (``planner.scenario.Communication``) links the robots within its radius at each
step's start (``neighbour_link`` events); the driver subscribes to the M-values of the robots
within the radius plus a margin only (:meth:`~AgentNode.listening`), so an agent is not woken
by robots far away, and a robot that comes near has been heard for some steps when it links.

Restart and rejoin — every agent is a witness of the fleet's human commands: it keeps each command
it took in (with its t_h) and every agent's :class:`~protocol.messages.Ack` of it (every agent hears
every command and every ack), and serves that memory as a :class:`~protocol.messages.CommandLedger`
(:meth:`ledger`; the driver answers queries on ``<fleet>/agent/<id>/ledger`` with it). A robot
computer that reboots has lost its memory, so when a neighbour appears the driver asks it for its
ledger (:meth:`receive` takes the reply) and at the next step after every neighbour asked has
answered (at most :data:`LEDGER_WAIT` s of mission time after the first answer) the node re-applies,
in their original order and at their original t_h, the commands this agent had accepted
(:meth:`_recover`): the tasks come back with their original mission-time windows (the rules of
section IV replayed on the scenario's sets give the same shifts), the soft part only where it still
holds it (an "n agents" command re-allocated while it was away stays with its new winners, and the
Algorithm 1 state comes back for later re-allocations), tasks whose window has closed are left out,
and a command already taken in is never applied twice. A ``tasks_recovered`` event says what came
back. There is no single point of failure: any live agent remembers, the restarted one becomes a
witness again from the ledgers, and the console, which keeps nothing, re-sends nothing. When several
witnesses answer at once, the soft part comes back only if every witness that saw this agent accept
agrees that it still holds it (a duplicate is worse than a task left to the console). An on-disk
journal would not survive a replaced computer and adds a file to keep consistent; the witnesses
already hold everything. A command issued while the agent was down was never accepted by it and is
not applied (its witnesses' ledgers keep it for the record).

A fleet stop (:class:`~protocol.messages.FleetStop`) bypasses everything else: from the first
step that starts after it arrived until a resume, the agent commands zero, shares a plan of
standing where it is and keeps its tasks (events ``halted`` / ``resumed``).

Safety and deadlocks (``docs/method.md``): every robot motion capture sees goes to the planner's
last safety layer (a live neighbour as one that shares the avoidance, any other extrapolated
from its track); the tracked person is predicted from their pose track; the order L^i keeps
hysteresis over known M-values, except for a pair that this agent and the neighbour ranked
differently at their last steps (``planner.priority.settle_pairs``, from the order each M-value
message carries); and before the NMPC the rule of ``planner.deadlock`` decides whether this
agent yields (its M-value message carries its ``blocked`` and ``yielding`` flags).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any, ClassVar

import numpy as np

from stlfleet.planner.agent import AgentPlanner, MeasuredBody
from stlfleet.planner.allocation import TaskSets, allocate, apply_command, bid
from stlfleet.planner.commands import CommandError, command_tasks, parse_command
from stlfleet.planner.deadlock import DeadlockParams, ProgressMonitor, should_yield
from stlfleet.planner.dynamics import make_dynamics
from stlfleet.planner.guidance import Disc
from stlfleet.planner.latency import CommandHistory
from stlfleet.planner.prediction import (
    PersonPrediction,
    PredictorParams,
    predict_person,
    track_velocity,
)
from stlfleet.planner.priority import Rank, higher_priority, rank_with_hysteresis, settle_pairs
from stlfleet.planner.scenario import Scenario
from stlfleet.planner.stl import Predicate, Task
from stlfleet.planner.tunnel import PredictedPath, Sighting, last_known, out_of_reach
from stlfleet.protocol import events as ev
from stlfleet.protocol.messages import (
    COMMAND_HOLD,
    Ack,
    Bid,
    CmdVel,
    CommandLedger,
    FleetStop,
    HumanCommand,
    LedgerEntry,
    MValue,
    Plan,
    Pose,
    Telemetry,
)

Message = Any
NodeEvent = ev.RunEvent
"""One event of the run log: a typed event of :mod:`protocol.events`."""


@dataclass(frozen=True)
class NodeTiming:
    """Staleness bounds (s) of the information an agent acts on."""

    pose_max_age: float = 0.5
    plan_max_age: float = 1.0
    mvalue_max_age: float = 0.5
    bid_max_wait: float = 2.0  # the liveliness lease: a slow neighbour's bid still counts
    command_hold: float = COMMAND_HOLD  # how long the robot keeps a command (planner.latency)


@dataclass
class _PendingAllocation:
    command: HumanCommand
    parsed: Any
    human_tasks: Any
    t_h: float
    bids: dict[int, float]
    terms: dict[str, float]
    deadline: float


@dataclass(frozen=True)
class Readiness:
    """What an agent still waits for in a step (:meth:`AgentNode.readiness`).

    - ``pose``: its own pose at the step time has arrived (step 1 may start);
    - ``mvalues_missing``: live neighbours whose M-value of this step is not in;
    - ``plans_missing``: live neighbours that sent plans before but not the previous step's;
    - ``bids_missing``: "n agents" commands whose allocation still waits for bids.
    """

    pose: bool
    mvalues_missing: tuple[int, ...] = ()
    plans_missing: tuple[int, ...] = ()
    bids_missing: tuple[str, ...] = ()

    @property
    def exchanged(self) -> bool:
        """True when step 2 (the NMPC) may run: nothing of the exchange is missing."""
        return not (self.mvalues_missing or self.plans_missing or self.bids_missing)

    def describe(self) -> str:
        """What is missing, for a log line ("" when nothing is)."""
        parts = [
            text
            for text, missing in (
                ("own pose", not self.pose),
                (f"M-values from {list(self.mvalues_missing)}", self.mvalues_missing),
                (f"plans from {list(self.plans_missing)}", self.plans_missing),
                (f"bids for {list(self.bids_missing)}", self.bids_missing),
            )
            if missing
        ]
        return ", ".join(parts)


LEDGER_WAIT = 1.0
"""Mission seconds a restarted agent waits, after the first ledger it took in, for the others
it asked before it recovers from those it has."""


def _recent(track: deque[tuple[float, float, float]], window: float) -> np.ndarray:
    """The samples (t, x, y) of ``track`` in its last ``window`` seconds, oldest first, as the
    predictors of ``planner.prediction`` select them (the last sample always)."""
    start = track[-1][0] - window - 1e-9
    recent = []
    for sample in reversed(track):
        if sample[0] < start:
            break
        recent.append(sample)
    return np.asarray(recent[::-1], float)


@dataclass
class AgentNode:
    """One robot of ``scenario``; structured events (commands, allocations, priority changes,
    fallbacks) for the run log collect in :attr:`outbox` until :meth:`take_events`."""

    scenario: Scenario
    agent_id: int
    timing: NodeTiming = field(default_factory=NodeTiming)

    def __post_init__(self) -> None:
        sc, spec = self.scenario, self.scenario.agent(self.agent_id)
        end = max(sc.mission_end(), sc.duration)
        hard = sc.obstacle_tasks(end) + sc.human_task(end)
        hard += tuple(k for k in spec.tasks if k.hard)  # a scenario task marked hard is hard
        self.planner = AgentPlanner(
            agent_id=self.agent_id,
            dynamics=make_dynamics(spec.dynamics, spec.u_max),
            tasks=TaskSets(hard, tuple(k for k in spec.tasks if not k.hard)),
            arena_inner=sc.arena.inner,
            nmpc=sc.nmpc,
            cbf=sc.cbf,
            weights=sc.priority,
            agent_safe=sc.agent_safe,
            method=sc.method,
            obstacles=tuple(Disc(o.center, o.clearance, o.name) for o in sc.obstacles),
        )
        self.body = spec.body
        # the commands sent, to predict the state the next one acts on (planner.latency)
        self.history = CommandHistory(self.planner.dynamics, self.timing.command_hold)
        self._own_plan: Any = None  # the last plan shared: the track error is measured from it
        self.top_speed = {a.id: make_dynamics(a.dynamics, a.u_max).max_speed for a in sc.agents}
        self._body_of = {a.id: a.body for a in sc.agents}
        self.tracks: dict[str, deque[tuple[float, float, float]]] = {}
        # a neighbour's plan as a path, kept until its next plan (read twice per step)
        self._paths: dict[int, tuple[Plan, PredictedPath]] = {}
        self._violating = False
        self._braking = False
        self.deadlock = DeadlockParams()
        self.progress = ProgressMonitor(self.deadlock)
        self.blocked = False
        self.yield_to = 0  # the agent this one makes way for (0: none)
        self.yield_until = -math.inf
        self.no_yield_until = -math.inf
        self.backoff_until = -math.inf
        self.detour: Task | None = None
        self.live: set[int] = set()
        # radius graph: the robots linked now (updated at each step's start), and those whose
        # M-values this agent listens to (None: all of them, the key's wildcard)
        self.near: set[int] = set()
        self._far_at: tuple[float, frozenset[int]] | None = None  # (t, robots out of reach)
        self.heard: frozenset[int] | None = None
        self.stale_since: dict[int, float] = {}  # neighbour → when its plans went stale
        self.poses: dict[str, Pose] = {}
        self.mvalues: dict[int, MValue] = {}
        self.plans: dict[int, Plan] = {}
        self.last_plan: Plan | None = None  # this agent's newest, sent with its next M-value
        self.commands: list[HumanCommand] = []
        self.pending: dict[str, _PendingAllocation] = {}
        # decided "n agents" commands: the allocation, its bids and its winners now
        self.decided: dict[str, tuple[_PendingAllocation, dict[int, float], tuple[int, ...]]] = {}
        self.bids: dict[str, dict[int, Bid]] = {}
        self.seen_commands: set[str] = set()
        self.batch_m22: dict[float, float] = {}  # t_h → eq. 22 value before that batch
        self.ranking: tuple[Rank, ...] = ()
        self._known_order: list[int] = []
        self.step_index = -1
        self.my_m = math.nan
        self.my_terms: dict[str, float] = {}
        self.outbox: list[NodeEvent] = []
        self.halt: FleetStop | None = None  # the fleet stop in force (None: running)
        self._halted_at = 0.0
        # witness memory (see the module docstring): commands taken in with their t_h, in order,
        # and every agent's ack of each; ledgers received and not yet applied
        self.applied: dict[str, tuple[HumanCommand, float]] = {}
        self.acks: dict[str, dict[int, Ack]] = {}
        self.ledger_version = 0
        self.ledgers_in: list[CommandLedger] = []
        # the neighbours asked for their ledgers that have not answered yet (the driver's), and
        # the step time the first answer was taken in at
        self.awaiting_ledgers: frozenset[int] = frozenset()
        self._ledgers_since: float | None = None

    # -- events ------------------------------------------------------------------------------
    def emit(self, event: NodeEvent) -> None:
        """Queue one structured event for the shell (see :meth:`take_events`)."""
        self.outbox.append(event)

    def take_events(self) -> list[NodeEvent]:
        """The events queued since the last call, oldest first."""
        events, self.outbox = self.outbox, []
        return events

    # -- inputs ------------------------------------------------------------------------------
    def set_live(self, agent_id: int, alive: bool, t: float) -> None:
        """Presence of another agent (its liveliness token appeared or went away)."""
        if agent_id == self.agent_id:
            return
        if alive and agent_id not in self.live:
            self.live.add(agent_id)
            self.emit(ev.NeighbourJoined(t, self.agent_id, agent_id))
        elif not alive and agent_id in self.live:
            self.live.discard(agent_id)
            self._forget(agent_id)
            self.emit(ev.NeighbourLost(t, self.agent_id, agent_id))
            self._reallocate(agent_id, t)

    def receive(self, msg: Message) -> None:
        """Take in one decoded message from the bus (anything not for this agent is ignored)."""
        handler = self._RECEIVE.get(type(msg))
        if handler is not None:
            handler(self, msg)

    def _on_pose(self, msg: Pose) -> None:
        old = self.poses.get(msg.body)
        if old is not None and msg.t <= old.t:
            return  # a repeat or an older pose: the track only moves forward
        self.poses[msg.body] = msg
        track = self.tracks.setdefault(msg.body, deque(maxlen=128))
        track.append((msg.t, msg.x, msg.y))

    def _on_mvalue(self, msg: MValue) -> None:
        if msg.agent != self.agent_id:
            if msg.plan is not None:  # its plan of the step before: in before the M-value
                self._on_plan(msg.plan)
            self.mvalues[msg.agent] = msg

    def _on_plan(self, msg: Plan) -> None:
        if msg.agent != self.agent_id:
            self.plans[msg.agent] = msg

    def _on_bid(self, msg: Bid) -> None:
        if msg.agent != self.agent_id:
            self.bids.setdefault(msg.command_id, {})[msg.agent] = msg

    def _on_command(self, msg: HumanCommand) -> None:
        if msg.command_id not in self.seen_commands:
            self.seen_commands.add(msg.command_id)
            self.commands.append(msg)

    def _on_ack(self, msg: Ack) -> None:
        acks = self.acks.get(msg.command_id)
        if acks is None:
            if len(self.acks) >= MAX_REMEMBERED:
                unknown = next((c for c in self.acks if c not in self.applied), None)
                if unknown is None:
                    return  # memory full of commands taken in: an unknown id is not kept
                del self.acks[unknown]
            acks = self.acks[msg.command_id] = {}
        acks[msg.agent] = msg
        self.ledger_version += 1

    def _on_ledger(self, msg: CommandLedger) -> None:
        if msg.agent != self.agent_id:
            self.ledgers_in.append(msg)

    def _on_stop(self, msg: FleetStop) -> None:
        t = self.poses[self.body].t if self.body in self.poses else msg.t
        if msg.stop and self.halt is None:
            self.halt, self._halted_at = msg, t
            self.emit(ev.Halted(t, self.agent_id, msg.command_id, msg.issuer))
        elif not msg.stop and self.halt is not None:
            self.halt = None
            self.emit(ev.Resumed(t, self.agent_id, msg.command_id, max(0.0, t - self._halted_at)))

    _RECEIVE: ClassVar[dict[type, Callable[[AgentNode, Any], None]]] = {
        FleetStop: _on_stop,
        Pose: _on_pose,
        MValue: _on_mvalue,
        Plan: _on_plan,
        Bid: _on_bid,
        HumanCommand: _on_command,
        Ack: _on_ack,
        CommandLedger: _on_ledger,
    }
    """What each message type the node takes in does (others are ignored)."""

    # -- helpers -----------------------------------------------------------------------------
    def neighbours(self) -> list[int]:
        """N^i: live agents linked to this one in the communication graph (a radius graph's
        links are those of the step's start, :meth:`_update_links`)."""
        comm = self.scenario.communication
        if comm.kind == "radius":
            return sorted(self.live & self.near)
        return [j for j in sorted(self.live) if comm.linked(self.agent_id, j)]

    def _position_of(self, j: int) -> tuple[float, float] | None:
        """Where robot j is for the graph: motion capture's pose, else the freshest place its
        messages gave (:meth:`last_seen`)."""
        pose = self.poses.get(self._body_of[j])
        if pose is not None:
            return (pose.x, pose.y)
        seen = self.last_seen(j)
        return (seen.x, seen.y) if seen is not None else None

    def _own_position(self) -> tuple[float, float] | None:
        me = self.poses.get(self.body)
        return (me.x, me.y) if me is not None else None

    def _update_links(self, t: float) -> None:
        """Radius graph: link the robots within the radius (motion capture's poses, or the
        freshest place known), unlink those that moved out of it plus its hysteresis. Only a
        robot listened to links: its M-value of the step is on its way."""
        comm = self.scenario.communication
        if comm.kind != "radius":
            return
        me = self._own_position()
        for a in self.scenario.agents:
            j = a.id
            if j == self.agent_id:
                continue
            pj = self._position_of(j)
            linked = comm.linked(self.agent_id, j, me, pj, was=j in self.near) and (
                self.heard is None or j in self.heard
            )
            if linked != (j in self.near):
                (self.near.add if linked else self.near.discard)(j)
                gap = math.dist(me, pj) if me is not None and pj is not None else -1.0
                self.emit(ev.NeighbourLink(t, self.agent_id, j, linked, gap))

    def listening(self) -> frozenset[int] | None:
        """The agents whose M-values this agent wants from the next step on (None: every
        agent's, for a complete or an explicit graph). A radius graph listens to every robot
        within ``radius + listen_margin`` and to any whose place is not known; the M-values and
        plans of one no longer listened to are forgotten (it is avoided as the disc of what it
        can reach from its pose)."""
        comm = self.scenario.communication
        if comm.kind != "radius":
            return None
        me = self._own_position()
        heard = frozenset(
            a.id
            for a in self.scenario.agents
            if a.id != self.agent_id
            and comm.heard(me, self._position_of(a.id), self.heard is None or a.id in self.heard)
        )
        for j in (self.heard or frozenset()) - heard:
            self._forget(j)
        self.heard = heard
        return heard

    def _forget(self, j: int) -> None:
        """Drop what agent j's messages said (it left, or is no longer listened to)."""
        self.mvalues.pop(j, None)
        self.plans.pop(j, None)
        self._paths.pop(j, None)
        self.stale_since.pop(j, None)

    def bidders(self) -> list[int]:
        """The live agents an "n agents" command is allocated among: the whole fleet, whatever
        the graph (a person's "one agent" means one of the fleet, and bids are sent once per
        command, not per step)."""
        return sorted(self.live)

    def state(self, t: float) -> tuple[np.ndarray | None, str]:
        pose = self.poses.get(self.body)
        if pose is None:
            return None, "no pose received"
        if t - pose.t > self.timing.pose_max_age:
            return None, f"pose is {t - pose.t:.2f} s old (limit {self.timing.pose_max_age} s)"
        vals = (pose.x, pose.y, pose.theta)
        if not all(math.isfinite(v) for v in vals):
            return None, "pose is not finite"
        return self.planner.dynamics.state_from_pose(*vals), ""

    def person_prediction(self, t: float) -> PersonPrediction | None:
        """The tracked person over the horizon (``planner.prediction``): the scenario's
        predictor, or where they stand now when the method runs as the paper wrote it."""
        human = self.scenario.human
        track = self.tracks.get(human.body) if human is not None else None
        if human is None or not track or t - track[-1][0] > 2.0:
            return None
        arr = _recent(track, human.prediction.window)  # all that the predictors read of it
        model = human.predictor if self.scenario.method.predict_person else "constant_position"
        return predict_person(
            human.body,
            arr[:, 0],
            arr[:, 1:],
            model,
            self.scenario.nmpc.horizon,
            self.scenario.nmpc.dt,
            human.prediction,
        )

    def measured_robots(self, t: float) -> list[MeasuredBody]:
        """Every other robot motion capture sees now, for the last safety layer: a live
        neighbour runs the same filter (cooperative), any other robot is extrapolated. Only the
        extrapolated ones need a velocity (``AgentPlanner`` ignores a cooperative one's), so
        only theirs is estimated from the track."""
        nb = set(self.neighbours())
        window = PredictorParams().window
        out = []
        for a in self.scenario.agents:
            pose = self.poses.get(a.body)
            if a.id == self.agent_id or pose is None or t - pose.t > self.timing.pose_max_age:
                continue
            if a.id in nb:
                out.append(MeasuredBody(a.body, (pose.x, pose.y)))
                continue
            if a.id in self._far(t):
                continue  # it cannot come near within the horizon: nothing to filter against
            track = _recent(self.tracks[a.body], window)
            v = track_velocity(track[:, 0], track[:, 1:], window)
            out.append(MeasuredBody(a.body, (pose.x, pose.y), (v[0], v[1]), cooperative=False))
        return out

    def neighbour_path(self, j: int, t: float) -> PredictedPath | None:
        """Agent j's plan if it is at most ``plan_max_age`` old; else the disc of everything j
        can have reached since it was last known (``planner.tunnel``: the freshest of its plan,
        M-value and pose, growing at its top speed); None if nothing is known of it."""
        plan = self.plans.get(j)
        if plan is not None and t - plan.t0 <= self.timing.plan_max_age:
            cached = self._paths.get(j)
            if cached is None or cached[0] is not plan:
                xy = np.array((plan.xs, plan.ys), float).T
                path = PredictedPath(f"agent{j}", plan.t0, plan.dt, xy)
                cached = self._paths[j] = (plan, path)
            return cached[1]
        return self._reachable(j)

    def _reachable(self, j: int) -> PredictedPath | None:
        seen = self.last_seen(j)
        if seen is None:
            return None
        return PredictedPath.reachable(f"agent{j}", seen.t, (seen.x, seen.y), self.top_speed[j])

    def _watch_stale(self, t: float, paths: dict[int, PredictedPath]) -> None:
        """An event when a neighbour that had sent plans goes stale, and when it is fresh again."""
        for j, path in paths.items():
            if path.growth > 0 and j in self.plans and j not in self.stale_since:
                self.stale_since[j] = t
                seen = self.last_seen(j)
                source = seen.source if seen else ""
                self.emit(ev.NeighbourStale(t, self.agent_id, j, t - path.t0, source))
            elif path.growth == 0 and j in self.stale_since:
                gap = t - self.stale_since.pop(j)
                self.emit(ev.NeighbourFresh(t, self.agent_id, j, gap))

    def last_seen(self, j: int) -> Sighting | None:
        """Agent j's freshest position: its plan's start, its M-value or its pose."""
        plan, m, pose = self.plans.get(j), self.mvalues.get(j), self.poses.get(f"agent{j}")
        return last_known(
            (
                Sighting(plan.t0, plan.xs[0], plan.ys[0], "plan") if plan else None,
                Sighting(m.t, m.x, m.y, "mvalue") if m else None,
                Sighting(pose.t, pose.x, pose.y, "pose") if pose else None,
            )
        )

    def silent_robots(self, t: float) -> list[PredictedPath]:
        """Robots still tracked by motion capture whose agent is not a live neighbour (dead,
        partitioned, not started): nothing says where they go, so each is the disc of what it
        can reach from where mocap last saw it (growing at its top speed, ``planner.tunnel``),
        avoided like a higher-priority neighbour."""
        nb = set(self.neighbours())
        out = []
        for a in self.scenario.agents:
            if a.id == self.agent_id or a.id in nb:
                continue
            pose = self.poses.get(a.body)
            fresh = pose is not None and t - pose.t <= self.timing.pose_max_age
            if fresh and a.id not in self._far(t):
                out.append(
                    PredictedPath.reachable(a.body, pose.t, (pose.x, pose.y), self.top_speed[a.id])
                )
        return out

    def _far(self, t: float) -> frozenset[int]:
        """The robots whose poses say they cannot come within d_safe of this robot within the
        horizon (and the longest a command may act) even at both top speeds
        (``planner.tunnel.out_of_reach``): they need no row of P3 and none of the safety
        filter, so a robot far away costs nothing. Worked out once per step time."""
        if self._far_at is not None and self._far_at[0] == t:
            return self._far_at[1]
        me = self.poses.get(self.body)
        far: set[int] = set()
        if me is not None:
            nmpc = self.scenario.nmpc
            horizon = nmpc.horizon * nmpc.dt + self.timing.command_hold
            speed = self.planner.dynamics.max_speed
            for a in self.scenario.agents:
                pose = self.poses.get(a.body)
                if a.id == self.agent_id or pose is None:
                    continue
                d = math.hypot(pose.x - me.x, pose.y - me.y)
                age = t - pose.t
                v_j = self.top_speed[a.id]
                if out_of_reach(d, age, speed, v_j, horizon, self.scenario.agent_safe):
                    far.add(a.id)
        self._far_at = (t, frozenset(far))
        return self._far_at[1]

    # -- human commands ------------------------------------------------------------------------
    def _ack(
        self,
        cmd: HumanCommand,
        accepted: bool,
        reason: str = "",
        took: bool = False,
        tasks: tuple[str, ...] = (),
        bids: dict[str, float] | None = None,
    ) -> Ack:
        ack = Ack(self.agent_id, cmd.command_id, accepted, reason, took, tasks, bids or {})
        self._on_ack(ack)  # this agent is a witness of its own answers too
        return ack

    def _reallocate(self, dead: int, t: float) -> None:
        """Algorithm 1 again for every decided "n agents" command that agent ``dead`` had won:
        its subject count among the live bidders, by the same eq. 35 bids (lowest wins). Every
        agent decides alike from the bids it holds; one that wins now takes the soft tasks (the
        hard ones it has). An ``allocation`` event says so."""
        for cid, (p, bids, winners) in list(self.decided.items()):
            if dead not in winners:
                continue
            alive = {k: v for k, v in bids.items() if k == self.agent_id or k in self.live}
            new = tuple(allocate(alive, min(p.parsed.subject.count, len(alive))))
            self.decided[cid] = (p, bids, new)
            self.ledger_version += 1
            text = f"{p.command.text} (re-allocated: agent {dead} lost)"
            shown = {str(k): v for k, v in sorted(alive.items())}
            self.emit(ev.Allocation(t, self.agent_id, cid, text, new, shown, {}, (dead,)))
            if self.agent_id in new and self.agent_id not in winners:
                self._apply(p.command, p.parsed, p.human_tasks, p.t_h, True, hard=False)

    def _apply(
        self,
        cmd: HumanCommand,
        parsed: Any,
        ht: Any,
        t_h: float,
        takes: bool,
        *,
        hard: bool = True,
    ) -> tuple[str, ...]:
        before = {t.uid for t in self.planner.tasks.all()}
        sets, info = apply_command(
            self.planner.tasks,
            hard=ht.hard if hard else (),
            soft=ht.soft,
            duration=ht.duration,
            priority_kind=parsed.priority.kind,
            at_time=parsed.priority.time,
            t_h=t_h,
            takes_soft=takes,
            uid_prefix=f"{cmd.command_id}" if hard else f"{cmd.command_id}:again",
        )
        self.planner.tasks = sets
        added = tuple(t.describe() for t in sets.all() if t.uid not in before)
        numbers = {k: _finite(v) for k, v in info.items()}
        self.emit(
            ev.TasksUpdated(t_h, self.agent_id, cmd.command_id, cmd.text, takes, added, **numbers)
        )
        return added

    def _take_commands(self, t: float, m22: float) -> list[Message]:
        out: list[Message] = []
        sc = self.scenario
        for cmd in self.commands:
            t_h = command_time(cmd.t, t)
            # commands issued at the same time form one batch: every bid in it uses the eq. 22
            # value from before the batch, whichever steps its commands arrive in
            batch_m22 = self.batch_m22.setdefault(t_h, m22)
            try:
                parsed = parse_command(cmd.text, places=list(sc.places), agent_ids=sc.agent_ids)
                ht = command_tasks(
                    parsed, places=sc.place_table(), human_position=cmd.human, defaults=sc.defaults
                )
            except CommandError as exc:
                self.emit(ev.CommandRejected(t, self.agent_id, cmd.command_id, cmd.text, str(exc)))
                out.append(self._ack(cmd, False, str(exc)))
                continue
            self.emit(
                ev.CommandUnderstood(t, self.agent_id, cmd.command_id, cmd.text, parsed.describe())
            )
            self.applied[cmd.command_id] = (cmd, t_h)
            subj = parsed.subject
            if subj.kind == "count":
                value, terms = bid(self.planner.tasks, batch_m22, t_h, ht.duration, sc.priority)
                self.pending[cmd.command_id] = _PendingAllocation(
                    cmd,
                    parsed,
                    ht,
                    t_h,
                    {self.agent_id: value},
                    terms,
                    t + self.timing.bid_max_wait,
                )
                out.append(Bid(self.agent_id, cmd.command_id, t_h, value, terms))
            else:
                takes = subj.kind == "all" or self.agent_id in subj.agents
                added = self._apply(cmd, parsed, ht, t_h, takes)
                out.append(self._ack(cmd, True, "", takes, added))
        self.commands.clear()
        for old in [th for th in self.batch_m22 if th < t - 2 * COMMAND_CLOCK_TOLERANCE]:
            del self.batch_m22[old]
        return out

    def _decide_allocations(self, t: float) -> list[Message]:
        out: list[Message] = []
        nb = self.bidders()
        for cid in list(self.pending):
            p = self.pending[cid]
            got = self.bids.get(cid, {})
            if not all(j in got for j in nb) and t < p.deadline:
                continue
            bids = dict(p.bids)
            bids.update({j: b.m for j, b in got.items() if j in nb})
            winners = allocate(bids, min(p.parsed.subject.count, len(bids)))
            takes = self.agent_id in winners
            self.emit(
                ev.Allocation(
                    t,
                    self.agent_id,
                    cid,
                    p.command.text,
                    tuple(winners),
                    {str(k): v for k, v in sorted(bids.items())},
                    {str(j): b.terms for j, b in got.items()} | {str(self.agent_id): p.terms},
                    tuple(j for j in nb if j not in got),
                )
            )
            added = self._apply(p.command, p.parsed, p.human_tasks, p.t_h, takes)
            out.append(
                self._ack(p.command, True, "", takes, added, {str(k): v for k, v in bids.items()})
            )
            self.decided[cid] = (p, bids, tuple(winners))
            self.ledger_version += 1
            del self.pending[cid]
            self.bids.pop(cid, None)
        return out

    # -- restart and rejoin (see the module docstring) -----------------------------------------
    def ledger(self, t: float) -> CommandLedger:
        """What this agent knows of the fleet's accepted human commands at ``t``: each command
        it took in (or recovered) that some agent accepted, in the order it applied them, with
        its t_h, the agents that accepted it and those holding its soft part now."""
        entries = []
        for cid, (cmd, t_h) in self.applied.items():
            acks = self.acks.get(cid, {})
            accepted = tuple(sorted(j for j, a in acks.items() if a.accepted))
            if not accepted:
                continue
            bids: dict[str, float] = {}
            if cid in self.decided:
                _p, raw, winners = self.decided[cid]
                took = tuple(sorted(winners))
                bids = {str(k): float(v) for k, v in sorted(raw.items())}
            else:
                took = tuple(sorted(j for j, a in acks.items() if a.accepted and a.took))
            entries.append(LedgerEntry(cmd, t_h, accepted, took, bids))
        return CommandLedger(self.agent_id, t, tuple(entries))

    def _merged_ledgers(self) -> tuple[tuple[int, ...], list[tuple[LedgerEntry, bool]]]:
        """The witnesses and the entries of the ledgers received, one per command (accepting
        agents merged), in order of t_h, each with whether this agent holds its soft part:
        only if every witness that saw it accept says so."""
        witnesses = tuple(sorted({m.agent for m in self.ledgers_in}))
        merged: dict[str, LedgerEntry] = {}
        holds: dict[str, bool] = {}
        for msg in self.ledgers_in:
            for e in msg.entries:
                cid = e.command.command_id
                if self.agent_id in e.accepted:
                    holds[cid] = holds.get(cid, True) and self.agent_id in e.took
                old = merged.get(cid)
                if old is None:
                    merged[cid] = e
                else:
                    accepted = tuple(sorted({*old.accepted, *e.accepted}))
                    merged[cid] = replace(old, accepted=accepted, bids=old.bids or e.bids)
        self.ledgers_in.clear()
        ordered = sorted(merged.values(), key=lambda e: e.t_h)  # stable: first-seen order
        return witnesses, [(e, holds.get(e.command.command_id, False)) for e in ordered]

    def _recover(self, t: float) -> None:
        """Take in the ledgers received: remember every command they hold (this agent is a
        witness again), and re-apply those this agent had accepted and does not hold yet, at
        their t_h; then leave out their tasks whose window closed before ``t``. One
        ``tasks_recovered`` event when anything of this agent's came back."""
        witnesses, entries = self._merged_ledgers()
        sc = self.scenario
        again: list[str] = []
        took: list[str] = []
        skipped: list[str] = []
        before = {k.uid for k in self.planner.tasks.all()}
        for e, holds in entries:
            cmd, cid = e.command, e.command.command_id
            if cid in self.seen_commands:
                if self.agent_id in e.accepted:
                    skipped.append(cid)
                continue
            self.seen_commands.add(cid)
            self.applied[cid] = (cmd, e.t_h)
            acks = self.acks.setdefault(cid, {})
            for j in e.accepted:
                acks.setdefault(j, Ack(j, cid, True, "", j in e.took))
            self.ledger_version += 1
            try:
                parsed = parse_command(cmd.text, places=list(sc.places), agent_ids=sc.agent_ids)
                ht = command_tasks(
                    parsed, places=sc.place_table(), human_position=cmd.human, defaults=sc.defaults
                )
            except CommandError:
                continue  # a witness's command this scenario cannot read: nothing to take back
            if parsed.subject.kind == "count":
                bids = {int(k): v for k, v in e.bids.items() if k.isdigit()}
                p = _PendingAllocation(cmd, parsed, ht, e.t_h, bids, {}, e.t_h)
                self.decided[cid] = (p, bids, tuple(e.took))
            if self.agent_id not in e.accepted:
                continue
            self._apply(cmd, parsed, ht, e.t_h, holds)
            again.append(cid)
            if holds:
                took.append(cid)
        if not again:
            return
        sets = self.planner.tasks
        mine = tuple(f"{cid}:" for cid in again)
        back = [k for k in sets.all() if k.uid not in before and k.uid.startswith(mine)]
        expired = [k for k in back if k.b < t]
        if expired:
            gone = {k.uid for k in expired}
            sets = TaskSets(
                tuple(k for k in sets.hard if k.uid not in gone),
                tuple(k for k in sets.soft if k.uid not in gone),
            )
            self.planner.tasks = sets
        self.emit(
            ev.TasksRecovered(
                t,
                self.agent_id,
                witnesses,
                tuple(again),
                tuple(took),
                tuple(k.describe() for k in back if k.b >= t),
                tuple(k.describe() for k in expired),
                tuple(skipped),
            )
        )

    # -- the step ------------------------------------------------------------------------------
    def begin_step(self, step: int, t: float) -> list[Message]:
        """Step 1 of Fig. 2: compute and share M_i; take in human commands (bids, acks)."""
        self.step_index = step
        self._update_links(t)
        x, _why = self.state(t)
        out: list[Message] = []
        if x is not None:
            self.my_m, self.my_terms = self.planner.m_value(t, x)
            pos = self.planner.dynamics.position(x)
        else:
            self.my_m, self.my_terms = math.inf, {}
            pos = np.array([math.nan, math.nan])
        if self.ledgers_in:
            # recover from every witness asked: the soft part comes back only if all of them
            # agree, so one that answers a step later could have vetoed it
            if self._ledgers_since is None:
                self._ledgers_since = t
            if not self.awaiting_ledgers or t - self._ledgers_since >= LEDGER_WAIT:
                self._recover(t)
                self._ledgers_since = None
        out += self._take_commands(t, self.my_m if math.isfinite(self.my_m) else 1e9)
        if math.isfinite(pos[0]):
            out.insert(
                0,
                MValue(
                    self.agent_id,
                    step,
                    t,
                    float(self.my_m) if math.isfinite(self.my_m) else 1e12,
                    float(pos[0]),
                    float(pos[1]),
                    dict(self.my_terms),
                    self.blocked,
                    self.yield_to,
                    tuple(self._known_order),
                    self.last_plan,
                ),
            )
        return out

    def has_pose(self, t: float) -> bool:
        """True once this robot's own pose at mission time ``t`` (or later) is in."""
        pose = self.poses.get(self.body)
        return pose is not None and pose.t >= t - 1e-6

    def readiness(self, step: int, t: float) -> Readiness:
        """What step ``step`` at time ``t`` still waits for: the own pose (before
        :meth:`begin_step`), every live neighbour's M-value of this step, the previous step's
        plan of every neighbour that has sent plans, and the bids of pending allocations.

        A neighbour's M-value of this step carries its newest plan (``MValue.plan``): once the
        M-value is in without the plan of the previous step, the neighbour did not plan that
        step (it was busy and skipped it, in real time), and that plan is not waited for; the
        newest plan it sent is used (``planner.tunnel``)."""
        nb = self.neighbours()
        mvalues = tuple(j for j in nb if j not in self.mvalues or self.mvalues[j].step < step)
        plans = tuple(
            j for j in mvalues if step > 0 and j in self.plans and self.plans[j].step < step - 1
        )
        bidders = self.bidders()
        bids = tuple(
            cid
            for cid, p in self.pending.items()
            if t < p.deadline and not all(j in self.bids.get(cid, {}) for j in bidders)
        )
        return Readiness(self.has_pose(t), mvalues, plans, bids)

    def ready(self, t: float) -> bool:
        """True once the exchange of the current step is complete (see :meth:`readiness`)."""
        return self.readiness(self.step_index, t).exchanged

    def _order(self, t: float) -> tuple[Rank, ...]:
        values: dict[int, float] = {self.agent_id: self.my_m if math.isfinite(self.my_m) else 1e12}
        for j in self.neighbours():
            m = self.mvalues.get(j)
            if m is not None and t - m.t <= self.timing.mvalue_max_age:
                values[j] = m.m
            else:
                values[j] = -math.inf  # unknown: rank it above us, so we avoid it
        # the hysteresis remembers only the order of agents whose M-values were known: an agent
        # ranked on top for want of its value must not carry that place into later steps (two
        # agents would each keep the other above itself for good)
        known = {k: v for k, v in values.items() if math.isfinite(v)}
        ordered = rank_with_hysteresis(
            known, self._known_order, self.scenario.method.rank_hysteresis
        )
        theirs = {j: self.mvalues[j].order for j in known if j in self.mvalues}
        self._known_order = settle_pairs(
            self.agent_id, [r.agent for r in ordered], known, self._known_order, theirs
        )
        unknown = sorted(k for k in values if k not in known)
        return tuple(
            Rank(a, values[a] if a in known else -1e12, d)
            for d, a in enumerate([*unknown, *self._known_order], start=1)
        )

    def moved(self, body: str, t: float) -> float:
        """How far ``body`` moved over the deadlock window (m; ∞ while the track is shorter)."""
        track = self.tracks.get(body)
        if not track or track[-1][0] - track[0][0] < self.deadlock.window - 1e-6:
            return math.inf
        old = next(s for s in track if s[0] >= track[-1][0] - self.deadlock.window - 1e-9)
        return math.dist(old[1:], track[-1][1:])

    def _reports_blocked(self, j: int) -> bool:
        m = self.mvalues.get(j)
        return m is not None and m.blocked

    def _deadlock(
        self, t: float, ranking: tuple[Rank, ...], persons: dict[str, PersonPrediction]
    ) -> None:
        """End a yield whose time is up; otherwise start one if planner.deadlock's rule says this
        agent makes way for a neighbour. Each start and end is an event."""
        if self.yield_to and t >= self.yield_until:
            self.emit(ev.DeadlockResolved(t, self.agent_id, self.agent_id))
            self.yield_to, self.no_yield_until = 0, t + self.deadlock.cooldown
            self.detour = None
            self.progress.reset()
        if self.yield_to or t < self.no_yield_until:
            return
        me = self.poses.get(self.body)
        if me is None:
            return
        delta = {r.agent: r.delta for r in ranking}
        standing = self.moved(self.body, t) < self.deadlock.still
        for j in self.neighbours():
            mj, pj = self.mvalues.get(j), self.poses.get(f"agent{j}")
            if mj is None or pj is None or t - mj.t > self.timing.mvalue_max_age:
                continue
            why = should_yield(
                blocked=self.blocked,
                standing=standing,
                delta=delta.get(self.agent_id, 0),
                other_blocked=mj.blocked,
                other_delta=delta.get(j, 0),
                other_yields_to_me=mj.yielding == self.agent_id,
                distance=math.dist((me.x, me.y), (pj.x, pj.y)),
                params=self.deadlock,
            )
            if why:
                self.yield_to, self.yield_until = j, t + self.deadlock.hold
                self.backoff_until = -math.inf
                spot = self.planner.make_way_point(
                    np.array([me.x, me.y]), np.array([pj.x, pj.y]), self.deadlock.clearance, persons
                )
                self.detour = (
                    None
                    if spot is None
                    else Task(
                        "F",
                        Predicate("reach", spot, 0.15),
                        t,
                        t + self.deadlock.hold,
                        origin="deadlock",
                        label=f"make way for agent {j}",
                        added=t,
                        uid=f"a{self.agent_id}:yield@{t:.1f}",
                    )
                )
                among = tuple(sorted((self.agent_id, j)))
                where = None if spot is None else (float(spot[0]), float(spot[1]))
                self.emit(ev.Deadlock(t, self.agent_id, among, self.agent_id, j, why, where))
                return
        if (
            self.blocked
            and standing
            and t >= self.backoff_until
            and not any(
                math.dist((me.x, me.y), (p.x, p.y)) <= self.deadlock.near
                and (self.moved(a.body, t) < self.deadlock.still or self._reports_blocked(a.id))
                for a in self.scenario.agents
                if a.id != self.agent_id and (p := self.poses.get(a.body)) is not None
            )
        ):
            # rule 4: stuck on the site itself — standing, and no robot near that stands or is
            # blocked (one driving past is not what holds it): back off the nearest obstacle
            self.backoff_until = t + self.deadlock.recovery
            self.no_yield_until = self.backoff_until + self.deadlock.cooldown
            reason = f"no progress for {self.deadlock.window:g} s: backing off"
            self.emit(ev.Deadlock(t, self.agent_id, (self.agent_id,), self.agent_id, 0, reason))

    def finish_step(self, step: int, t: float, lead: float = 0.0) -> list[Message]:
        """Step 2 of Fig. 2 and the NMPC: order, allocate, tunnels, P3, command.

        An "n agents" allocation is decided once every live neighbour's bid is in, or when the
        bid deadline (``bid_max_wait`` of mission time) has passed — never merely because this
        step's exchange deadline did, so slow agents do not make their peers decide differently.

        ``lead`` (s, real time): the command is expected to act that long after ``t``; P3 then
        plans at t + lead from the state predicted to that time under the commands the robot is
        executing (``planner.latency``), and the shared plan starts there. With ``lead`` 0 the
        pose is the state at ``t`` (lockstep: poses and commands are exact at the step time).
        """
        out: list[Message] = list(self._decide_allocations(t))
        ranking = self._order(t)
        order = [r.agent for r in ranking]
        if order != [r.agent for r in self.ranking]:
            m = {str(r.agent): r.m for r in ranking}
            self.emit(ev.PriorityChanged(t, self.agent_id, tuple(order), m))
        self.ranking = ranking
        t_act = t + max(lead, 0.0)
        if self.halt is not None:
            return out + self._halted_step(step, t, t_act)
        x, why = self.state(t)
        if x is None:
            self.emit(ev.Stopped(t, self.agent_id, why))
            zero = tuple(0.0 for _ in range(self.planner.dynamics.nu))
            self.history.record(t_act, t, zero)
            self._own_plan = None
            out.append(CmdVel(self.agent_id, t, step, zero))
            return out
        pose = self.poses[self.body]
        track_err = self._track_error(pose)
        acts_for = None  # lockstep: the command acts exactly Δt
        if t_act > t:  # real time: held until t + command_hold at most (planner.latency)
            x = self.history.predict(x, pose.t, t_act)
            acts_for = t + self.timing.command_hold - t_act
        res = self._plan(t_act, x, ranking, acts_for)
        self.history.record(t_act, t, res.u)
        self._own_plan = res.plan
        if self.yield_to or t < self.backoff_until:
            self.progress.reset()
            self.blocked = False
        else:
            uid, gap = res.goal if res.goal else (None, None)
            self.blocked = self.progress.update(t, gap, uid)
        self._report(t, res)
        delta = next((r.delta for r in ranking if r.agent == self.agent_id), 0)
        out.append(CmdVel(self.agent_id, t, step, tuple(float(v) for v in res.u)))
        self.last_plan = self._plan_message(step, res.plan)
        out.append(self.last_plan)
        out.append(
            Telemetry(
                self.agent_id,
                step,
                t,
                res.status,
                res.solver_ms,
                res.iterations,
                _finite(res.eps_h),
                _finite(res.eps_s),
                delta,
                float(self.my_m) if math.isfinite(self.my_m) else 1e12,
                {k: _finite(v) for k, v in res.cbf.items()},
                res.fallback,
                _finite(res.b_hard, 1e3),
                violation=res.violation,
                safety=res.safety,
                yielding=self.yield_to,
                track_err=track_err,
            )
        )
        return out

    def _plan_message(self, step: int, plan: PredictedPath) -> Plan:
        """Step 2 of the exchange: this step's predicted positions, for the neighbours."""
        pos = plan.positions
        return Plan(
            self.agent_id,
            step,
            plan.t0,
            plan.dt,
            tuple(map(float, pos[:, 0])),
            tuple(map(float, pos[:, 1])),
        )

    def _track_error(self, pose: Pose) -> float:
        """m: the measured position's distance from where the last shared plan put it at the
        pose's time (0 without a plan)."""
        plan = self._own_plan
        if plan is None or not (math.isfinite(pose.x) and math.isfinite(pose.y)):
            return 0.0
        px, py = plan.at(pose.t)[0]
        return float(math.hypot(pose.x - px, pose.y - py))

    def _halted_step(self, step: int, t: float, t_act: float) -> list[Message]:
        """A step under a fleet stop: zero command, a plan of standing at the last pose (so the
        neighbours' tunnels keep avoiding it), telemetry ``halted``; the tasks stay as they are
        and standing still is not taken for a deadlock."""
        self.progress.reset()
        self.blocked = False
        nu = self.planner.dynamics.nu
        self.planner.u_prev = np.zeros(nu)  # what the robot was told: the resume starts from rest
        zero = CmdVel(self.agent_id, t, step, tuple(0.0 for _ in range(nu)))
        self.history.record(t_act, t, zero.u)
        self._own_plan = None
        pose = self.poses.get(self.body)
        if pose is None or not (math.isfinite(pose.x) and math.isfinite(pose.y)):
            return [zero]
        n = self.scenario.nmpc.horizon + 1
        dt = self.scenario.nmpc.dt
        plan = Plan(self.agent_id, step, t, dt, (float(pose.x),) * n, (float(pose.y),) * n)
        self.last_plan = plan  # the neighbours take it from the next M-value
        m = float(self.my_m) if math.isfinite(self.my_m) else 1e12
        delta = next((r.delta for r in self.ranking if r.agent == self.agent_id), 0)
        tel = Telemetry(self.agent_id, step, t, "halted", 0.0, 0, 0.0, 0.0, delta, m)
        return [zero, plan, tel]

    def _plan(
        self, t: float, x: np.ndarray, ranking: tuple[Rank, ...], acts_for: float | None = None
    ) -> Any:
        """The planner's step with what this agent knows at ``t``: the plans of higher-priority
        neighbours (and robots that went silent) to avoid (eq. 24), lower ones for the two-way
        tunnels, every body's predicted path, the person's prediction, and the deadlock state;
        ``acts_for``: how long the command may drive the robot (``AgentPlanner.step``)."""
        above = higher_priority(self.agent_id, ranking)
        paths = {j: p for j in self.neighbours() if (p := self.neighbour_path(j, t))}
        # a neighbour without a fresh plan is avoided over the whole horizon, whatever its rank
        self._watch_stale(t, paths)
        higher = [p for j, p in paths.items() if j in above or p.growth > 0]
        higher += self.silent_robots(t)
        lower = [p for j, p in paths.items() if j not in above and p.growth == 0]
        bodies: dict[str, PredictedPath] = {}
        persons: dict[str, PersonPrediction] = {}
        if (pp := self.person_prediction(t)) is not None:
            persons[pp.path.body] = pp
        named = self.planner.tasks.tracked
        far = self._far(t)
        for j in self.live:
            if j not in paths and j in far and f"agent{j}" not in named:
                continue  # out of reach and no task tracks it: nothing needs its path
            if (pj := paths[j] if j in paths else self.neighbour_path(j, t)) is not None:
                bodies[pj.body] = pj
        if self.scenario.method.deadlock:
            self._deadlock(t, ranking, persons)
        yield_body = f"agent{self.yield_to}" if self.yield_to else None
        if yield_body is not None and yield_body not in bodies and yield_body in self.poses:
            pose = self.poses[yield_body]
            bodies[yield_body] = PredictedPath.stationary(yield_body, t, (pose.x, pose.y))
        return self.planner.step(
            t,
            x,
            higher,
            bodies,
            lower=lower,
            robots=self.measured_robots(t),
            persons=persons,
            yield_to=yield_body,
            yield_clearance=self.deadlock.clearance,
            backoff=self.deadlock.backoff if t < self.backoff_until else 0.0,
            detour=self.detour if self.yield_to else None,
            acts_for=acts_for,
        )

    def _report(self, t: float, res: Any) -> None:
        """Events for what a step did that is not ``ok``: fallbacks, hard slack, a broken hard
        CBF (once per episode), a brake (once per episode), slots the solver had no room for."""
        me = self.agent_id
        if res.fallback or res.status == "hard_slack":
            status = res.fallback or res.status
            self.emit(ev.Fallback(t, me, status, res.solver_status, _finite(res.eps_h)))
        if res.violation and not self._violating:
            self.emit(ev.HardViolation(t, me, res.violation, _finite(res.b_hard, 1e3)))
        self._violating = bool(res.violation)
        if res.safety == "brake" and not self._braking:
            reason = ", ".join(res.safety_binding) or "no safe input"
            self.emit(ev.SafetyBrake(t, me, f"nothing safe: {reason}"))
        self._braking = res.safety == "brake"
        if res.dropped_slots:
            self.emit(ev.DroppedSlots(t, me, res.dropped_hard, res.dropped_soft))


MAX_REMEMBERED = 4096
"""Command ids whose acks an agent keeps (acks of ids it never heard go first beyond this)."""

COMMAND_CLOCK_TOLERANCE = 2.0
"""s: a command stamped up to this long before the agent's clock is placed at its own time."""


def command_time(stamp: float, now: float) -> float:
    """The mission time t_h a human command is placed at: the time the console stamped it, so
    every agent shifts and bids with the same t_h whichever step it arrives in; a stamp in the
    future or older than :data:`COMMAND_CLOCK_TOLERANCE` is replaced by the agent's own time."""
    return stamp if now - COMMAND_CLOCK_TOLERANCE <= stamp <= now + 1e-9 else now


def _finite(v: float, default: float = -1.0) -> float:
    return float(v) if math.isfinite(v) else default


__all__ = ["AgentNode", "NodeEvent", "NodeTiming", "Readiness"]
