"""What the interactive console knows about the fleet, and what it decides before sending.

:class:`FleetState` is fed from Zenoh (a pump thread drains an :class:`~protocol.transport.Inbox`
and calls :meth:`FleetState.on_sample` / :meth:`FleetState.on_liveliness`) but is pure itself:
no zenoh import, no thread of its own, wall time injected. It keeps the live agents (liveliness
tokens), the latest Telemetry, TaskList, human Pose and Clock, per agent the health of its
steps (NMPC fallbacks, steps that broke a hard constraint with the last reason, hard slacks,
filtered and braked commands), and the acknowledgements and allocation events
(:class:`protocol.events.Allocation`) of every command id. Safety events of the agents
(:data:`SAFETY_EVENTS`: hard violations, brakes, deadlocks and their ends) become
:class:`SafetyNotice` items for the person, fleet stops (``halted`` / ``resumed``)
:class:`HaltNotice` items, and a restarted agent taking back its human tasks
(``tasks_recovered``) a :class:`RecoveryNotice`. It keeps a trail of every body's poses, so a
task whose window has closed is judged when it was met and with what robustness
(:meth:`FleetState.outcome`).

:func:`understand` is the console's check of a typed command before anything is sent: the
planner's parser and Table II mapping (:mod:`planner.commands`), then the live fleet (the
addressed agents must be live, "my position" needs a fresh human pose, a goal must be clear
of the obstacles and reachable), then the windows in *mission* time by the priority rules of
section IV (:func:`planner.allocation.shift_for`), and last the mission: a soft task whose
window ends after the mission ends is refused (it cannot be met), and a goal no taker can reach
by its deadline at top speed, straight-line, is warned about.
:class:`CommandTracker` follows a sent command until every live agent answered or the
acknowledgement timeout passed.
"""

from __future__ import annotations

import math
import re
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from stlfleet.planner.allocation import shift_for, work_end
from stlfleet.planner.commands import (
    AndTask,
    Atom,
    CommandError,
    HumanTasks,
    NotTask,
    ParsedCommand,
    TaskExpr,
    UntilTask,
    command_tasks,
    parse_command,
)
from stlfleet.planner.dynamics import make_dynamics
from stlfleet.planner.evaluation import met_time, resampled
from stlfleet.planner.scenario import Scenario
from stlfleet.planner.stl import Task, Trace
from stlfleet.planner.validation import place_problem, unreachable_reason
from stlfleet.protocol.codec import DropCounter
from stlfleet.protocol.events import (
    AGENT_EVENTS,
    Allocation,
    Deadlock,
    DeadlockResolved,
    Halted,
    HardViolation,
    Resumed,
    RunEvent,
    SafetyBrake,
    TasksRecovered,
)
from stlfleet.protocol.keys import Keys
from stlfleet.protocol.messages import Ack, Clock, Pose, TaskList, Telemetry
from stlfleet.protocol.routing import misrouted
from stlfleet.runlog.tasks import tasks_of

__all__ = [
    "AckNotice",
    "AgentHealth",
    "AgentTasks",
    "AllocationNotice",
    "CommandTracker",
    "FleetState",
    "HaltNotice",
    "LiveNotice",
    "MissionOverNotice",
    "Notice",
    "PlacedTask",
    "RecoveryNotice",
    "SafetyNotice",
    "SentCommand",
    "TaskOutcome",
    "Understood",
    "human_words",
    "understand",
]

HUMAN_MAX_AGE = 2.0
"""s: a human pose older than this (wall time since received, or mission time behind the clock)
is not a tracked human (the agents' own limit for the human's prediction)."""

_SUBSCRIBED = (Telemetry, TaskList, Ack, Pose, Clock, *AGENT_EVENTS)

SafetyEvent = HardViolation | SafetyBrake | Deadlock | DeadlockResolved
SAFETY_EVENTS: tuple[type[RunEvent], ...] = (HardViolation, SafetyBrake, Deadlock, DeadlockResolved)
"""Agent events the console tells the person about as they come."""

SAFETY_NOTICE_GAP = 1.0
"""s of mission time: a safety event of the same agent and kind within this long of the last
one told is counted, not told (a violation lasting many steps is one notice per second)."""


# --- records -------------------------------------------------------------------------------


@dataclass(frozen=True)
class AgentTasks:
    """Φ_H^i, Φ_S^i of one agent as last published (``source="agent"``), or as the scenario
    starts it (``source="scenario"``) until the agent publishes its list."""

    agent: int
    t: float
    tasks: tuple[Task, ...]
    source: Literal["agent", "scenario"]
    received: float = 0.0

    @property
    def soft(self) -> tuple[Task, ...]:
        return tuple(t for t in self.tasks if not t.hard)

    @property
    def hard(self) -> tuple[Task, ...]:
        return tuple(t for t in self.tasks if t.hard)


@dataclass(frozen=True)
class AgentHealth:
    """Step health of one agent as seen by this console (counts since the console started):
    steps not ``"ok"``, NMPC fallbacks, steps that broke a hard constraint (with the last
    reason and its mission time), hard slacks, safety-filtered and braked commands."""

    steps: int = 0
    not_ok: int = 0
    fallbacks: int = 0
    last_fallback: str = ""
    hard_violations: int = 0
    last_violation: str = ""
    last_violation_t: float | None = None
    hard_slack: int = 0
    filtered: int = 0
    brakes: int = 0


@dataclass(frozen=True)
class TaskOutcome:
    """How a task whose window has closed went, on the poses this console received: its
    robustness ρ (Table I, over the samples seen), when it was met (None: not met), and from when
    the console saw the robot (``seen_from`` > the window start: judged on part of the window)."""

    robustness: float
    met_at: float | None
    seen_from: float

    @property
    def partial(self) -> bool:
        return self.seen_from > 0.0


TRAIL_GAP = 0.05
"""s of mission time between the pose samples a console keeps per body."""
TRAIL_LEN = 100_000
"""Samples kept per body (over 80 minutes at 20 Hz)."""


@dataclass(frozen=True)
class AckNotice:
    ack: Ack


@dataclass(frozen=True)
class AllocationNotice:
    allocation: Allocation


@dataclass(frozen=True)
class LiveNotice:
    agent: int
    alive: bool


@dataclass(frozen=True)
class MissionOverNotice:
    t: float


@dataclass(frozen=True)
class HaltNotice:
    """An agent obeyed a fleet stop (:class:`~protocol.events.Halted`) or resumed."""

    event: Halted | Resumed


@dataclass(frozen=True)
class RecoveryNotice:
    """A restarted agent took back the human commands it had accepted
    (:class:`~protocol.events.TasksRecovered`)."""

    event: TasksRecovered


@dataclass(frozen=True)
class SafetyNotice:
    """A safety event of one agent (a type in :data:`SAFETY_EVENTS`); ``suppressed`` counts the
    events of the same agent and kind not told since the last one."""

    event: SafetyEvent
    suppressed: int = 0

    @property
    def agent(self) -> int:
        return self.event.agent or 0

    @property
    def t(self) -> float:
        return self.event.t

    @property
    def kind(self) -> str:
        return self.event.kind


Notice = (
    AckNotice
    | AllocationNotice
    | LiveNotice
    | MissionOverNotice
    | SafetyNotice
    | HaltNotice
    | RecoveryNotice
)


def _scenario_tasks(scenario: Scenario, agent_id: int) -> tuple[Task, ...]:
    """The task sets an agent starts with (as :class:`agents.node.AgentNode` builds them)."""
    end = max(scenario.mission_end(), scenario.duration)
    hard = scenario.obstacle_tasks(end) + scenario.human_task(end)
    return hard + scenario.agent(agent_id).tasks


# --- the fleet as the console sees it ------------------------------------------------------


class FleetState:
    """The console's picture of the fleet; thread-safe, pure (``now`` is a monotonic clock).

    Feed it with :meth:`on_liveliness` and :meth:`on_sample` (or :meth:`on_message` for decoded
    messages); each returns the :data:`Notice` items worth telling the person.
    """

    def __init__(
        self,
        scenario: Scenario,
        *,
        keys: Keys | None = None,
        human_max_age: float = HUMAN_MAX_AGE,
        now: Callable[[], float] = time.monotonic,
        mission_end: float | None = None,
    ) -> None:
        self.scenario = scenario
        self.mission_end = scenario.duration if mission_end is None else mission_end
        """Mission time (s) the mission ends at (∞: open-ended): no soft task may end later."""
        self.keys = keys or Keys()
        self.human_max_age = human_max_age
        self.human_body = scenario.human.body if scenario.human is not None else "human"
        self._now = now
        self._lock = threading.RLock()
        self._live: set[int] = set()
        self._ever_live: set[int] = set()
        self._telemetry: dict[int, Telemetry] = {}
        self._telemetry_at: dict[int, float] = {}
        self._health: dict[int, AgentHealth] = {}
        self._tasks: dict[int, AgentTasks] = {
            a: AgentTasks(a, 0.0, _scenario_tasks(scenario, a), "scenario")
            for a in scenario.agent_ids
        }
        self._human: Pose | None = None
        self._agent_bodies = {a.body: a.id for a in scenario.agents}
        self._agent_poses: dict[int, Pose] = {}
        self._human_at = 0.0
        self._clock: Clock | None = None
        self._clock_at = 0.0
        self._mission_over = False
        self._acks: dict[str, dict[int, Ack]] = {}
        self._allocations: dict[str, dict[int, Allocation]] = {}
        self._safety_told: dict[tuple[int, str], float] = {}
        self._safety_suppressed: dict[tuple[int, str], int] = {}
        self._halted: set[int] = set()
        self._trails: dict[str, deque[tuple[float, float, float]]] = {}
        self._outcomes: dict[tuple[int, Task], TaskOutcome] = {}
        self.drops = DropCounter()

    # -- feeding -----------------------------------------------------------------------------

    def on_liveliness(self, key: str, alive: bool) -> list[Notice]:
        """A liveliness token ``<fleet>/alive/agent/<id>`` appeared (True) or went (False)."""
        agent = self.keys.agent_id(key)
        if agent is None or agent not in self.scenario.agent_ids:
            return []
        return self.set_live(agent, alive)

    def set_live(self, agent: int, alive: bool) -> list[Notice]:
        with self._lock:
            if alive == (agent in self._live):
                return []
            if alive:
                self._live.add(agent)
                self._ever_live.add(agent)
            else:
                self._live.discard(agent)
        return [LiveNotice(agent, alive)]

    def on_sample(self, key: str, payload: bytes) -> list[Notice]:
        """Decode one Zenoh sample and apply it; undecodable payloads are counted, not raised."""
        msg = self.drops.decode(payload, key, _SUBSCRIBED)
        return [] if msg is None else self.on_message(key, msg)

    def on_message(self, key: str, msg: object) -> list[Notice]:
        """Apply one decoded message received on ``key`` (a sender that does not match its key,
        or a message on the wrong key, is dropped)."""
        why = misrouted(self.keys, key, msg)
        if why is not None:
            self.drops.drop(why[0], key, why[1])
            return []
        if isinstance(msg, Clock):
            return self._on_clock(msg)
        if isinstance(msg, Pose):
            self._trail(msg)
            if msg.body == self.human_body:
                with self._lock:
                    self._human, self._human_at = msg, self._now()
            elif msg.body in self._agent_bodies:
                with self._lock:
                    self._agent_poses[self._agent_bodies[msg.body]] = msg
            return []
        if getattr(msg, "agent", None) not in self.scenario.agent_ids:
            self.drops.drop("unknown_agent", key, "not an agent of this scenario")
            return []
        if isinstance(msg, Telemetry):
            self._on_telemetry(msg)
            return []
        if isinstance(msg, TaskList):
            self._on_tasks(msg, key)
            return []
        if isinstance(msg, Ack):
            with self._lock:
                self._acks.setdefault(msg.command_id, {})[msg.agent] = msg
            return [AckNotice(msg)]
        return self._on_event(msg) if isinstance(msg, RunEvent) else []

    def _trail(self, msg: Pose) -> None:
        with self._lock:
            trail = self._trails.setdefault(msg.body, deque(maxlen=TRAIL_LEN))
            if not trail or msg.t >= trail[-1][0] + TRAIL_GAP:
                trail.append((msg.t, msg.x, msg.y))

    def _on_clock(self, msg: Clock) -> list[Notice]:
        with self._lock:
            self._clock, self._clock_at = msg, self._now()
            if msg.step < 0 and not self._mission_over:
                self._mission_over = True
                return [MissionOverNotice(msg.t)]
            if msg.step >= 0:
                self._mission_over = False
        return []

    def _on_telemetry(self, msg: Telemetry) -> None:
        with self._lock:
            self._telemetry[msg.agent] = msg
            self._telemetry_at[msg.agent] = self._now()
            h = self._health.get(msg.agent, AgentHealth())
            # an NMPC failure: the status says so, or the fallback chain named its command
            fell_back = msg.status.startswith("fallback") or (
                bool(msg.fallback) and msg.fallback not in ("hard_violation", "hard_slack")
            )
            violated = msg.status == "hard_violation"
            self._health[msg.agent] = AgentHealth(
                steps=h.steps + 1,
                not_ok=h.not_ok + (msg.status != "ok"),
                fallbacks=h.fallbacks + fell_back,
                last_fallback=(msg.fallback or msg.status) if fell_back else h.last_fallback,
                hard_violations=h.hard_violations + violated,
                last_violation=(msg.violation or "hard CBF broken")
                if violated
                else h.last_violation,
                last_violation_t=msg.t if violated else h.last_violation_t,
                hard_slack=h.hard_slack + (msg.status == "hard_slack"),
                filtered=h.filtered + (msg.safety == "filtered"),
                brakes=h.brakes + (msg.safety == "brake"),
            )

    def _on_tasks(self, msg: TaskList, key: str) -> None:
        try:
            tasks = tasks_of(msg.tasks)
        except ValueError as exc:  # a task the planner refuses (its window)
            self.drops.drop("bad_tasks", key, str(exc))
            return
        with self._lock:
            self._tasks[msg.agent] = AgentTasks(msg.agent, msg.t, tasks, "agent", self._now())

    def _on_event(self, msg: RunEvent) -> list[Notice]:
        if isinstance(msg, SAFETY_EVENTS):
            return self._on_safety_event(msg)
        if isinstance(msg, Halted | Resumed) and msg.agent is not None:
            with self._lock:
                (self._halted.add if isinstance(msg, Halted) else self._halted.discard)(msg.agent)
            return [HaltNotice(msg)]
        if isinstance(msg, TasksRecovered):
            return [RecoveryNotice(msg)]
        if not isinstance(msg, Allocation) or msg.agent is None:
            return []
        with self._lock:
            self._allocations.setdefault(msg.command_id, {})[msg.agent] = msg
        return [AllocationNotice(msg)]

    def _on_safety_event(self, msg: SafetyEvent) -> list[Notice]:
        key = (msg.agent or 0, msg.kind)
        with self._lock:
            last = self._safety_told.get(key)
            if last is not None and 0.0 <= msg.t - last < SAFETY_NOTICE_GAP:
                self._safety_suppressed[key] = self._safety_suppressed.get(key, 0) + 1
                return []
            self._safety_told[key] = msg.t
            suppressed = self._safety_suppressed.pop(key, 0)
        return [SafetyNotice(msg, suppressed)]

    # -- queries -----------------------------------------------------------------------------

    @property
    def live(self) -> tuple[int, ...]:
        """Agents whose liveliness token is present, by id."""
        with self._lock:
            return tuple(sorted(self._live))

    @property
    def halted(self) -> tuple[int, ...]:
        """Agents that said they are halted by a fleet stop (and have not resumed), by id."""
        with self._lock:
            return tuple(sorted(self._halted))

    def is_live(self, agent: int) -> bool:
        with self._lock:
            return agent in self._live

    @property
    def clock(self) -> Clock | None:
        with self._lock:
            return self._clock

    @property
    def mission_over(self) -> bool:
        with self._lock:
            return self._mission_over

    def mission_time(self) -> float | None:
        """The latest fleet clock's mission time (s), None before any clock message."""
        with self._lock:
            return None if self._clock is None else self._clock.t

    def clock_age(self) -> float | None:
        """Wall seconds since the last clock message."""
        with self._lock:
            return None if self._clock is None else self._now() - self._clock_at

    @property
    def human_pose(self) -> Pose | None:
        """The latest human pose, fresh or not."""
        with self._lock:
            return self._human

    def human_age(self) -> float | None:
        """How stale the latest human pose is (s): the larger of the wall time since it came and
        how far its stamp lags the fleet clock; None if no pose was ever received."""
        with self._lock:
            if self._human is None:
                return None
            age = self._now() - self._human_at
            if self._clock is not None and self._clock.step >= 0:
                age = max(age, self._clock.t - self._human.t)
            return age

    def agent_position(self, agent: int) -> tuple[float, float] | None:
        """The agent's (x, y) m from its latest pose, None if no pose of it came."""
        with self._lock:
            pose = self._agent_poses.get(agent)
            return None if pose is None else (pose.x, pose.y)

    def human_position(self) -> tuple[float, float] | None:
        """The tracked human (x, y) m if its pose is fresh, else None."""
        with self._lock:
            age = self.human_age()
            if self._human is None or age is None or age > self.human_max_age:
                return None
            return (self._human.x, self._human.y)

    def telemetry(self, agent: int) -> Telemetry | None:
        with self._lock:
            return self._telemetry.get(agent)

    def telemetry_age(self, agent: int) -> float | None:
        with self._lock:
            at = self._telemetry_at.get(agent)
            return None if at is None else self._now() - at

    def health(self, agent: int) -> AgentHealth:
        with self._lock:
            return self._health.get(agent, AgentHealth())

    def tasks(self, agent: int) -> AgentTasks:
        """The agent's task sets (the scenario's until the agent published its own)."""
        with self._lock:
            return self._tasks[agent]

    def outcome(self, agent: int, task: Task) -> TaskOutcome | None:
        """How ``task`` of ``agent`` went once its window has closed (by the fleet clock), from
        the poses received (:class:`TaskOutcome`); None while it is open, or when no pose of
        the robot in the window came. Kept once computed."""
        key = (agent, task)
        with self._lock:
            if key in self._outcomes:
                return self._outcomes[key]
            t_now = self._clock.t if self._clock is not None else None
            own = self._trails.get(self.scenario.agent(agent).body)
            if t_now is None or t_now <= task.b or not own:
                return None
            arr = np.asarray(own, dtype=float)
            others = {b: np.asarray(tr, dtype=float) for b, tr in self._trails.items() if tr}
        arr = arr[arr[:, 0] <= task.b + 1e-9]
        if arr.size == 0 or arr[-1, 0] < task.a - 1e-9:
            return None
        times = arr[:, 0]
        bodies = {b: resampled(o[:, 0], o[:, 1:], times) for b, o in others.items()}
        trace = Trace(times, arr[:, 1:], bodies)
        try:
            rho = float(task.robustness(trace))
            when = met_time(task, trace, until=t_now)
        except KeyError:  # a body-tracking task whose body this console never saw
            return None
        seen_from = float(times[0]) if times[0] > task.a + TRAIL_GAP + 1e-9 else 0.0
        result = TaskOutcome(rho, when, seen_from)
        with self._lock:
            self._outcomes[key] = result
        return result

    def work_end(self, agent: int, t_h: float) -> float:
        """Δt_φ^i: the end of the agent's own soft work (max b of Φ_S^i), at least ``t_h``."""
        return work_end(self.tasks(agent).soft, t_h)

    def acks(self, command_id: str) -> dict[int, Ack]:
        with self._lock:
            return dict(self._acks.get(command_id, {}))

    def allocations(self, command_id: str) -> dict[int, Allocation]:
        with self._lock:
            return dict(self._allocations.get(command_id, {}))


# --- understanding a command before it is sent ---------------------------------------------


@dataclass(frozen=True)
class PlacedTask:
    """One task of the command with its window in mission time, and the agents it would go to
    with that window."""

    task: Task
    agents: tuple[int, ...]

    def describe(self) -> str:
        return self.task.describe()


@dataclass(frozen=True)
class Understood:
    """What the console understood of a command, checked against the live fleet.

    ``takers`` are the live agents that may take the soft tasks Ψ_S (the listed agents, every
    live agent, or the candidates of an "n agents" allocation); ``receivers`` every live agent
    (each takes the hard tasks Ψ_H and answers). ``starts`` is, per agent, the mission time the
    command's windows start at (section IV rules i–iii).
    """

    text: str
    parsed: ParsedCommand
    human_tasks: HumanTasks
    t_h: float
    human: tuple[float, float] | None
    takers: tuple[int, ...]
    receivers: tuple[int, ...]
    starts: Mapping[int, float]
    placed: tuple[PlacedTask, ...]
    notes: tuple[str, ...] = ()
    clock_known: bool = True

    @property
    def subject(self) -> str:
        subj = self.parsed.subject
        live = ", ".join(map(str, self.receivers))
        if subj.kind == "all":
            return f"all agents (live: {live})"
        if subj.kind == "agents":
            return subj.describe()
        return (
            f"{subj.describe()}, allocated among the live agents {live} "
            "by the eq. 35 bids (lowest wins)"
        )

    @property
    def priority(self) -> str:
        p = self.parsed.priority
        d = self.human_tasks.duration
        if p.kind == "now":
            return (
                f"now: from t={self.t_h:g} s; the taker's unfinished soft tasks move {d:g} s later"
            )
        if p.kind == "later":
            ends = ", ".join(f"agent {a}: {self.starts[a]:g} s" for a in self.takers)
            return f"later: after each agent's current work ({ends})"
        assert p.time is not None
        start = max(p.time, self.t_h)
        past = f" (t={p.time:g} s has passed: from now)" if p.time < self.t_h else ""
        return (
            f"at t={p.time:g} s: from t={start:g} s{past}; "
            f"the taker's soft tasks ending after it move {d:g} s later"
        )

    @property
    def addressed(self) -> tuple[int, ...]:
        """The live agents the command is addressed to (whose answer the person waits for)."""
        return self.takers


def human_words(cmd: ParsedCommand) -> bool:
    """Whether the command refers to the tracked human (my position, me, the human, follow)."""
    return any(
        a.verb in ("follow", "bring") or (a.target is not None and a.target.kind == "human")
        for a in cmd.atoms()
    )


def _id_position(text: str, upto: int, agent: int) -> int:
    """Offset of agent id ``agent`` in the subject part of ``text`` (before offset ``upto``)."""
    m = re.search(rf"(?<![\w.]){agent}(?![\w.])", text[:upto])
    return m.start() if m else 0


def _live_list(live: Sequence[int]) -> str:
    return ", ".join(map(str, live)) if live else "none"


_GOAL_VERBS = frozenset({"go", "stay", "pick", "bring"})


def _goal_atoms(expr: TaskExpr) -> list[Atom]:
    """The atoms whose target a robot must get into: go, stay, pick, bring (not negated)."""
    if isinstance(expr, Atom):
        return [expr] if expr.verb in _GOAL_VERBS else []
    if isinstance(expr, NotTask):
        return []
    if isinstance(expr, UntilTask):
        return _goal_atoms(expr.left) + _goal_atoms(expr.right)
    assert isinstance(expr, AndTask)
    return [a for item in expr.items for a in _goal_atoms(item)]


def _goal_disc(
    atom: Atom, scenario: Scenario, human: tuple[float, float] | None
) -> tuple[tuple[float, float], float] | None:
    """Centre and radius (m) of the disc the atom sends a robot into (as Table II maps it)."""
    t = atom.target
    if t is None:
        return None
    if t.kind == "place" and t.name in scenario.places:
        place = scenario.places[t.name]
        return place.center, place.radius
    if t.kind == "point" and t.point is not None:
        return t.point, scenario.defaults.point_radius
    if t.kind == "human" and human is not None:
        return human, scenario.defaults.human_radius
    return None


def _position(scenario: Scenario, state: FleetState, agent: int) -> tuple[float, float]:
    """The agent's latest pose, or its start while none came (no robot leaves the free region
    it starts in, so what it can reach is the same)."""
    pos = state.agent_position(agent)
    if pos is None:
        x, y, _ = scenario.agent(agent).start
        pos = (x, y)
    return pos


def _check_goals(
    text: str,
    parsed: ParsedCommand,
    scenario: Scenario,
    state: FleetState,
    takers: Sequence[int],
    human: tuple[float, float] | None,
) -> None:
    """Reject a goal that lies inside an obstacle's clearance, or that no taker can reach."""
    for atom in _goal_atoms(parsed.task):
        disc = _goal_disc(atom, scenario, human)
        if disc is None or atom.target is None:
            continue
        centre, radius = disc
        why = place_problem(scenario, centre, radius)
        hint = "choose a place or point clear of the obstacles, e.g. a shelf from the scenario"
        if why is None and takers:
            at = {a: _position(scenario, state, a) for a in takers}
            if all(place_problem(scenario, centre, radius, start=p) for p in at.values()):
                where = ", ".join(f"agent {a} at ({p[0]:.2f}, {p[1]:.2f})" for a, p in at.items())
                why = unreachable_reason(where, centre, radius)
                hint = "the obstacles close it off: address an agent on its side, or pick another"
        if why is not None:
            raise CommandError(f"cannot {atom.describe()}: {why}", text, atom.target.start, hint)


def understand(text: str, scenario: Scenario, state: FleetState) -> Understood:
    """Check ``text`` as the agents will read it and against the live fleet; place its windows
    in mission time. Raises :class:`CommandError` (message, position, hint) when the command
    must not be sent: it does not parse, names an unknown agent or place, addresses an agent
    that is not live, needs the human without a fresh human pose, no agent is live, or sends a
    robot to a goal inside an obstacle's clearance or out of reach of every agent that would
    take it (:func:`planner.validation.place_problem`)."""
    parsed = parse_command(text, places=list(scenario.places), agent_ids=scenario.agent_ids)
    live = state.live
    _check_live(text, parsed, live)
    human = state.human_position()
    ht = _human_tasks(text, parsed, scenario, state, human)
    t_now = state.mission_time()
    t_h = 0.0 if t_now is None else t_now
    subj = parsed.subject
    takers = tuple(a for a in subj.agents if a in live) if subj.kind == "agents" else live
    _check_goals(text, parsed, scenario, state, takers, human)
    prio = parsed.priority
    starts: dict[int, float] = {}
    for a in live:
        shift = shift_for(prio.kind, prio.time, t_h, state.tasks(a).soft, ht.duration)
        starts[a] = shift.start
    placed = _place(ht.soft, takers, starts) + _place(ht.hard, live, starts)
    _check_mission_end(text, parsed, placed, state.mission_end)
    notes = _notes(parsed, scenario, state, ht, live, takers, human, t_now)
    notes += _speed_warnings(placed, scenario, state, t_h)
    return Understood(
        text=text,
        parsed=parsed,
        human_tasks=ht,
        t_h=t_h,
        human=human,
        takers=tuple(takers),
        receivers=live,
        starts=starts,
        placed=tuple(placed),
        notes=notes,
        clock_known=t_now is not None,
    )


_WHEN_WORDS = re.compile(r"\b(within|for|later|at|now)\b", re.I)


def _check_mission_end(
    text: str, parsed: ParsedCommand, placed: Sequence[PlacedTask], end: float
) -> None:
    """CommandError when a soft task of the command would end after the mission does: it could
    not be met, and the run would fail on it. The caret goes under the words that set the
    window (``within``, ``later``, ``at``), or the task."""
    if not math.isfinite(end):
        return
    late = [p for p in placed if not p.task.hard and p.task.b > end + 1e-9]
    if not late:
        return
    first = late[0]
    who = ", ".join(map(str, first.agents))
    words = list(_WHEN_WORDS.finditer(text))
    atoms = parsed.atoms()
    pos = words[0].start() if words else (atoms[0].start if atoms else 0)
    raise CommandError(
        f"{first.describe()} for agent{'s' if len(first.agents) > 1 else ''} {who} ends at "
        f"t={first.task.b:g} s, after the mission ends at t={end:g} s: it cannot be met",
        text,
        pos,
        "give it a shorter window ('within N s'), 'now' instead of 'later', an earlier 'at T s', "
        "or run a longer mission; nothing was sent",
    )


def _speed_warnings(
    placed: Sequence[PlacedTask], scenario: Scenario, state: FleetState, t_h: float
) -> tuple[str, ...]:
    """Warnings for reach tasks whose goal no receiving agent can get to by the deadline even
    driving straight at top speed (the deadline is b for F, a for G: in the disc all window)."""
    out: list[str] = []
    for p in placed:
        task = p.task
        if task.hard or task.predicate.kind != "reach":
            continue
        deadline = task.b if task.op == "F" else task.a
        need = {}
        for a in p.agents:
            spec = scenario.agent(a)
            speed = make_dynamics(spec.dynamics, spec.u_max).max_speed
            x, y = _position(scenario, state, a)
            gap = max(0.0, math.dist((x, y), task.predicate.center) - task.predicate.radius)
            need[a] = (gap / speed if speed > 0 else math.inf, gap, speed)
        if need and all(t_h + n[0] > deadline + 1e-9 for n in need.values()):
            a, (secs, gap, speed) = min(need.items(), key=lambda kv: kv[1][0])
            out.append(
                f"warning: {task.describe()} cannot be reached in time: agent {a} is {gap:.2f} m "
                f"from it, {secs:.1f} s at top speed {speed:g} m/s, but it must be there by "
                f"t={deadline:g} s ({max(0.0, deadline - t_h):.1f} s from now)"
            )
    return tuple(out)


def _check_live(text: str, parsed: ParsedCommand, live: tuple[int, ...]) -> None:
    """CommandError unless some agent is live and every agent the command names is."""
    first_task = parsed.atoms()[0].start if parsed.atoms() else len(text)
    if not live:
        raise CommandError(
            "no agent is live",
            text,
            0,
            "no liveliness token is present: start the agents (stlfleet agent --id N) and check "
            "--fleet and --connect",
        )
    subj = parsed.subject
    if subj.kind == "agents":
        for a in subj.agents:
            if a not in live:
                raise CommandError(
                    f"agent {a} is not live (live: {_live_list(live)})",
                    text,
                    _id_position(text, first_task, a),
                    "wait for it to come up (see the toolbar), or address a live agent",
                )
    elif subj.kind == "count" and subj.count > len(live):
        raise CommandError(
            f"{subj.count} agents requested but only {len(live)} live (live: {_live_list(live)})",
            text,
            0,
            f"ask for at most {len(live)}, or wait for more agents",
        )
    for atom in parsed.atoms():
        t = atom.target
        if t is not None and t.kind == "agent" and t.agent is not None and t.agent not in live:
            raise CommandError(
                f"agent {t.agent} is not live (live: {_live_list(live)})",
                text,
                t.start,
                "a robot that is not live shares no trajectory to avoid",
            )


def _human_tasks(
    text: str,
    parsed: ParsedCommand,
    scenario: Scenario,
    state: FleetState,
    human: tuple[float, float] | None,
) -> HumanTasks:
    """The command's tasks (Table II); a command that needs the human while no fresh pose is in
    says how old the last one is."""
    try:
        return command_tasks(
            parsed, places=scenario.place_table(), human_position=human, defaults=scenario.defaults
        )
    except CommandError as exc:
        age = state.human_age()
        if exc.message.startswith("no tracked human") and age is not None:
            raise CommandError(
                exc.message,
                text,
                exc.position,
                f"the last human pose is {age:.1f} s old (limit {state.human_max_age:g} s): "
                "is the person still tracked? Or use a place or a point like '(1.2, 3.4)'",
            ) from None
        raise


def _notes(
    parsed: ParsedCommand,
    scenario: Scenario,
    state: FleetState,
    ht: HumanTasks,
    live: Sequence[int],
    takers: Sequence[int],
    human: tuple[float, float] | None,
    t_now: float | None,
) -> tuple[str, ...]:
    """What the person should know about how the command will be taken."""
    prio = parsed.priority
    notes: list[str] = []
    if ht.hard:
        notes.append("hard tasks (Ψ_H) go to every agent")
    if human is not None and human_words(parsed):
        notes.append(f"human at ({human[0]:.2f}, {human[1]:.2f}) m, fixed at the command time")
    if t_now is None:
        notes.append("no fleet clock seen yet: mission time unknown, 0 assumed")
    if prio.kind == "later":
        guessed = [a for a in takers if state.tasks(a).source == "scenario"]
        if guessed:
            notes.append(
                f"no task list received yet from agent{'s' if len(guessed) > 1 else ''} "
                f"{_live_list(guessed)}: work end taken from the scenario"
            )
    absent = [a for a in scenario.agent_ids if a not in live]
    if absent:
        notes.append(f"not live (will not hear it): {_live_list(absent)}")
    return tuple(notes)


def _place(
    tasks: Sequence[Task], agents: Iterable[int], starts: Mapping[int, float]
) -> list[PlacedTask]:
    """The tasks shifted to each agent's start: agents with the same start together, grouped
    by agent first, then in the command's order."""
    by_start: dict[float, list[int]] = {}
    for a in agents:
        by_start.setdefault(starts[a], []).append(a)
    groups = sorted(by_start.items(), key=lambda kv: kv[1][0])
    return [PlacedTask(t.shifted(start), tuple(ids)) for start, ids in groups for t in tasks]


# --- following sent commands -----------------------------------------------------------------


@dataclass
class SentCommand:
    """A command this console sent, and how far its answers are."""

    command_id: str
    understood: Understood
    sent_at: float
    expected: frozenset[int]
    addressed: frozenset[int]
    acks: dict[int, Ack] = field(default_factory=dict)
    allocation: Allocation | None = None
    disagreements: list[Allocation] = field(default_factory=list)
    timed_out: bool = False

    @property
    def text(self) -> str:
        return self.understood.text

    @property
    def is_allocation(self) -> bool:
        return self.understood.parsed.subject.kind == "count"

    @property
    def missing(self) -> frozenset[int]:
        return frozenset(self.expected - set(self.acks))

    @property
    def complete(self) -> bool:
        """Every expected agent answered (and an "n agents" command was allocated)."""
        return not self.missing and (not self.is_allocation or self.allocation is not None)

    @property
    def settled(self) -> bool:
        """Nothing more to wait for: complete, or timed out."""
        return self.complete or self.timed_out

    @property
    def ok(self) -> bool:
        """Every addressed agent answered and none rejected it."""
        return all(a in self.acks for a in self.addressed) and all(
            ack.accepted for ack in self.acks.values()
        )

    @property
    def takers(self) -> tuple[int, ...]:
        return tuple(sorted(a for a, ack in self.acks.items() if ack.took))


@dataclass(frozen=True)
class Timeout:
    """A command whose acknowledgement time passed with agents still silent."""

    command: SentCommand
    missing_addressed: tuple[int, ...]
    missing_others: tuple[int, ...]


class CommandTracker:
    """The commands this console sent, matched with the answers as they arrive."""

    def __init__(self, ack_timeout: float = 3.0, now: Callable[[], float] = time.monotonic):
        if not (math.isfinite(ack_timeout) and ack_timeout > 0):
            raise ValueError(f"ack_timeout must be a positive number of seconds, not {ack_timeout}")
        self.ack_timeout = ack_timeout
        self._now = now
        self._lock = threading.Lock()
        self._sent: dict[str, SentCommand] = {}

    def add(self, command_id: str, understood: Understood) -> SentCommand:
        sent = SentCommand(
            command_id,
            understood,
            self._now(),
            expected=frozenset(understood.receivers),
            addressed=frozenset(understood.addressed),
        )
        with self._lock:
            self._sent[command_id] = sent
        return sent

    def get(self, command_id: str) -> SentCommand | None:
        with self._lock:
            return self._sent.get(command_id)

    def on_ack(self, ack: Ack) -> SentCommand | None:
        """Record an answer to one of our commands (None: not ours)."""
        with self._lock:
            sent = self._sent.get(ack.command_id)
            if sent is not None:
                sent.acks[ack.agent] = ack
            return sent

    def on_allocation(self, alloc: Allocation) -> tuple[SentCommand | None, bool]:
        """Record an allocation event; returns the command and whether it is the first one
        seen for it (later ones are checked for agreement)."""
        with self._lock:
            sent = self._sent.get(alloc.command_id)
            if sent is None:
                return None, False
            if sent.allocation is None:
                sent.allocation = alloc
                return sent, True
            if set(alloc.winners) != set(sent.allocation.winners):
                sent.disagreements.append(alloc)
            return sent, False

    def on_lost(self, agent: int) -> None:
        """An agent's token went: stop waiting for its answers."""
        with self._lock:
            for sent in self._sent.values():
                if agent in sent.expected and agent not in sent.acks and not sent.settled:
                    sent.expected = sent.expected - {agent}

    def due(self) -> list[Timeout]:
        """Commands whose time is up with answers missing (each is reported once)."""
        now = self._now()
        out: list[Timeout] = []
        with self._lock:
            for sent in self._sent.values():
                if sent.settled or now - sent.sent_at < self.ack_timeout:
                    continue
                sent.timed_out = True
                missing = sent.missing
                out.append(
                    Timeout(
                        sent,
                        tuple(sorted(missing & sent.addressed)),
                        tuple(sorted(missing - sent.addressed)),
                    )
                )
        return out

    def pending(self) -> list[SentCommand]:
        with self._lock:
            return [s for s in self._sent.values() if not s.settled]

    def all(self) -> list[SentCommand]:
        with self._lock:
            return list(self._sent.values())
