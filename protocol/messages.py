"""Message types exchanged by stlfleet processes.

Every message is a frozen dataclass; the codec (``protocol.codec``) wraps it in an envelope
``{"v": SCHEMA_VERSION, "type": <name>, "body": {...}}``. Units are SI: metres, radians, seconds
of mission time (``t``) unless a field says otherwise. Sequences are tuples so messages stay
immutable
(fields typed ``dict`` are plain dicts: treat them as read-only).

An agent's events (commands taken in, allocations, priority changes, fallbacks, …) are the
typed events of ``protocol.events`` (:data:`~protocol.events.AGENT_EVENTS`), wire messages
like the rest; ``MESSAGE_TYPES`` holds them too.

:class:`CommandLedger` is the one message that travels as a query's reply rather than a
publication (a rejoining agent asks ``<fleet>/agent/<id>/ledger`` of each neighbour; see
``agents.node``). It is a type of its own, so a build that does not know it drops it as
``unknown_type`` and no existing message changed: the schema version stays.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from stlfleet.protocol.events import AGENT_EVENTS
from stlfleet.protocol.records import TaskRecord

SCHEMA_VERSION = 4


@dataclass(frozen=True)
class RawPose:
    """A motion-capture sample as a mocap system reports it (sim → gateway).

    ``position`` in metres (x, y, z); ``quaternion`` (w, x, y, z); ``valid`` is False for an
    untracked body (the position is then meaningless).
    """

    body: str
    t: float
    position: tuple[float, float, float]
    quaternion: tuple[float, float, float, float]
    valid: bool = True
    frame: int = 0


@dataclass(frozen=True)
class Pose:
    """A validated planar pose of one fleet body (gateway → agents): x, y in m, theta in rad."""

    body: str
    t: float
    x: float
    y: float
    theta: float
    frame: int = 0


@dataclass(frozen=True)
class CmdVel:
    """Control input for one robot (agent → sim / driver). ``u`` follows the robot's dynamics:
    unicycle (v m/s, ω rad/s), single integrator (vx, vy m/s). In real time a robot acts on
    it from when it arrives until the next one, and at most :data:`COMMAND_HOLD` s after
    ``step``'s time."""

    agent: int
    t: float
    step: int
    u: tuple[float, ...]


COMMAND_HOLD = 0.15
"""Mission seconds a robot keeps a real-time command from the time of the step it was computed
for (1.5 control steps at 10 Hz); then it stops. The simulator and the ROS 2 driver default to
it, and agents predict their robot's motion with it (``planner.latency``)."""


@dataclass(frozen=True)
class Plan:
    """Step 2 of the exchange: the predicted positions p_i(t0 + kΔt), k = 0..N_p (eq. 24).

    Published on the agent's ``plan`` key for viewers and recorders; neighbours take it from the
    sender's next :class:`MValue` (``MValue.plan``), which carries it."""

    agent: int
    step: int
    t0: float
    dt: float
    xs: tuple[float, ...]
    ys: tuple[float, ...]


@dataclass(frozen=True)
class MValue:
    """Step 1 of the exchange (Fig. 2): the ranking value M_i (eq. 22) of ``agent`` at ``step``,
    with its position (for radius communication graphs) and the terms that made it."""

    agent: int
    step: int
    t: float
    m: float
    x: float
    y: float
    terms: dict[str, float] = field(default_factory=dict)
    blocked: bool = False  # no progress towards an unmet task (planner.deadlock)
    yielding: int = 0  # the agent this one makes way for (0: none)
    # the sender's ranking at its last step, best first, of the agents whose M-values it knew
    # (planner.priority.settle_pairs)
    order: tuple[int, ...] = ()
    # the sender's newest plan (of its last planned step, normally step − 1), which the
    # neighbours need for this step's tunnels: carried here, a neighbour is woken once per step
    # for both parts of the exchange, not twice (a spread message costs a process far more CPU
    # than its bytes: benchmarks/message_cost.py)
    plan: Plan | None = None


@dataclass(frozen=True)
class Bid:
    """An agent's eq. 35 value for allocating one human command among "n agents" (Algorithm 1)."""

    agent: int
    command_id: str
    t: float
    m: float
    terms: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class HumanCommand:
    """A human's text command (console → agents). Agents parse ``text`` with the same grammar the
    console used; ``human`` is the tracked human position at ``t`` (None when not tracked)."""

    command_id: str
    t: float
    text: str
    human: tuple[float, float] | None = None
    issuer: str = "console"


@dataclass(frozen=True)
class FleetStop:
    """Stop (``stop`` True) or resume (False) every robot of the fleet (console → agents).

    The one command that bypasses allocation: every agent that hears it commands zero from its
    next step on and holds its plan (it keeps its tasks and shares where it stands) until a
    resume. ``t`` is the mission time the issuer stamped; ``command_id`` names it in the logs."""

    command_id: str
    t: float
    stop: bool
    issuer: str = "console"


@dataclass(frozen=True)
class Ack:
    """An agent's answer to a human command: accepted or not, why, and what it took on."""

    agent: int
    command_id: str
    accepted: bool
    reason: str = ""
    took: bool = False
    tasks: tuple[str, ...] = ()
    bids: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class LedgerEntry:
    """One human command as a witness agent remembers it (nested in :class:`CommandLedger`):
    the command as the console sent it, the mission time t_h it was placed at, the agents whose
    :class:`Ack` accepted it and those holding its soft part now (for "n agents": the winners of
    Algorithm 1 after any re-allocation), and, for "n agents", the eq. 35 bids (agent id as
    text)."""

    command: HumanCommand
    t_h: float
    accepted: tuple[int, ...]
    took: tuple[int, ...]
    bids: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class CommandLedger:
    """Agent ``agent``'s memory of the fleet's accepted human commands at mission time ``t``,
    in the order it applied them: its reply to a rejoining agent's query on its ``ledger`` key."""

    agent: int
    t: float
    entries: tuple[LedgerEntry, ...] = ()


@dataclass(frozen=True)
class Telemetry:
    """Per-step health and CBF values of one agent (agent → viewer / console).

    ``status`` is ``"ok"`` only for an honest step: ``"hard_violation"`` when the measured state
    breaks a hard CBF (``violation`` says which and by how much), ``"hard_slack"`` when P3 needed
    a hard slack ε_H above the solver tolerance (the command then goes out through the safety
    filter), ``"fallback:…"`` when P3 failed. ``safety`` is ``"filtered"`` when the last safety
    layer changed the NMPC's command, ``"brake"`` when nothing safe existed and the robot braked,
    empty otherwise. ``yielding`` names the agent this one makes way for in a deadlock (0: none).
    ``deadline_misses`` counts, in real time, the agent's steps so far whose command went out
    later than Δt after the step began, plus the clock steps it skipped (0 in lockstep).
    ``exchange_ms`` is the time from the step's start (its clock taken in) to the NMPC start, of
    which ``pose_ms`` went to waiting for the agent's own pose (the motion-capture path) and the
    rest to step 1 and the two-step exchange; ``late_mvalues`` and ``late_plans`` count the
    neighbours whose M-value of this step, or plan of the previous one, was still missing when
    the exchange deadline passed (an agent without its M-value was ranked above this one).
    ``lead_ms`` is how long after the step's time the agent expected its command to act (it
    planned from its state predicted to then, ``planner.latency``; 0 in lockstep), and
    ``track_err`` (m) how far the measured position of this step was from where the agent's
    previous plan put it at the pose's time (how well the plan the CBFs checked was followed).
    """

    agent: int
    step: int
    t: float
    status: str
    solve_ms: float
    iterations: int
    eps_h: float
    eps_s: float
    priority: int
    m: float
    cbf: dict[str, float] = field(default_factory=dict)
    fallback: str = ""
    b_hard: float = 0.0
    step_ms: float = 0.0
    exchange_ms: float = 0.0
    pose_ms: float = 0.0
    late_mvalues: int = 0
    late_plans: int = 0
    violation: str = ""
    safety: str = ""
    yielding: int = 0
    deadline_misses: int = 0
    lead_ms: float = 0.0
    track_err: float = 0.0


@dataclass(frozen=True)
class TaskList:
    """Agent ``agent``'s task sets Φ_H, Φ_S at mission time ``t``, one record per task (the
    entries of ``tasks.json``, unscored), published whenever they change."""

    agent: int
    t: float
    tasks: tuple[TaskRecord, ...]


@dataclass(frozen=True)
class Clock:
    """The fleet clock: step k starts at mission time t = k·dt. ``lockstep`` is True when the
    simulator waits for every live agent's command before the next step (agents may then take
    their time), False in real time. ``step = -1`` announces the end of the mission."""

    t: float
    step: int
    dt: float
    lockstep: bool = True


MESSAGE_TYPES: dict[str, type] = {
    cls.__name__: cls
    for cls in (
        RawPose,
        Pose,
        CmdVel,
        MValue,
        Plan,
        Bid,
        HumanCommand,
        FleetStop,
        Ack,
        Telemetry,
        TaskList,
        CommandLedger,
        Clock,
        *AGENT_EVENTS,
    )
}
