"""What a run says happened: one frozen dataclass per event kind.

An event is a wire message (an agent publishes it on ``<fleet>/agent/<id>/event``; the codec
carries it like any other message type), a line of ``events.jsonl`` (:func:`to_record` /
:func:`from_record`, with the same keys the file has always had: ``t``, ``kind``, ``agent`` and
the kind's fields, plus ``wall`` when a recorder stamped it), and a line of text for logs,
consoles and the viewer (:meth:`RunEvent.describe`, :attr:`RunEvent.level`,
:attr:`RunEvent.channel`).

Agents emit the kinds in :data:`AGENT_EVENTS`; a recorder adds :class:`CommandSent` (a human
command it saw on the bus) and :class:`AckSeen` (an agent's answer to one). Floats must be
finite: the codec refuses NaN and ±inf, so producers map "no value" to a documented number.
Pure: stdlib only.
"""

from __future__ import annotations

import dataclasses
import typing
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar

if TYPE_CHECKING:  # messages imports this module (AGENT_EVENTS are wire messages)
    from stlfleet.protocol.messages import Ack, FleetStop, HumanCommand


class RecordError(ValueError):
    """A run artefact record that does not match its schema; ``where`` locates it (for example
    ``events.jsonl line 12``) and the message names the field."""

    def __init__(self, where: str, message: str) -> None:
        super().__init__(f"{where}: {message}")
        self.where = where


@dataclass(frozen=True)
class RunEvent:
    """Common fields: mission time ``t`` (s) and the agent the event is about (None: the human
    or the fleet). ``wall`` is the recorder's wall-clock time of receipt (s since the epoch), set
    by ``stlfleet run``'s recorder only."""

    KIND: ClassVar[str] = ""
    CHANNEL: ClassVar[str] = "events"  # "commands": the human-command log; "events": the rest
    KEYS: ClassVar[Mapping[str, str]] = {}  # field name → record key, where they differ
    LEVEL: ClassVar[str] = "INFO"  # of describe(): DEBUG, INFO, WARN or ERROR

    t: float
    agent: int | None
    wall: float | None = field(default=None, kw_only=True)

    @property
    def kind(self) -> str:
        return self.KIND

    @property
    def channel(self) -> str:
        return self.CHANNEL

    @property
    def level(self) -> str:
        """Log level of :meth:`describe`: DEBUG, INFO, WARN or ERROR."""
        return self.LEVEL

    @property
    def who(self) -> str:
        return f"agent {self.agent}" if self.agent is not None else "console"

    def describe(self) -> str:
        """One line of text for people (logs, console notices, the viewer)."""
        return f"{self.who} {self.KIND}"


# -- the kinds ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class NeighbourJoined(RunEvent):
    KIND: ClassVar[str] = "neighbour_joined"
    neighbour: int

    def describe(self) -> str:
        return f"{self.who} joined by neighbour {self.neighbour}"


@dataclass(frozen=True)
class NeighbourLost(RunEvent):
    KIND: ClassVar[str] = "neighbour_lost"
    LEVEL: ClassVar[str] = "WARN"
    neighbour: int

    def describe(self) -> str:
        return f"{self.who} lost neighbour {self.neighbour}"


@dataclass(frozen=True)
class NeighbourLink(RunEvent):
    """A radius graph linked (``linked``) or unlinked this agent and ``neighbour``, ``distance``
    m apart (−1: a place not known)."""

    KIND: ClassVar[str] = "neighbour_link"
    LEVEL: ClassVar[str] = "DEBUG"
    neighbour: int
    linked: bool
    distance: float

    def describe(self) -> str:
        how = "linked to" if self.linked else "unlinked from"
        return f"{self.who} {how} agent {self.neighbour} at {self.distance:.2f} m"


@dataclass(frozen=True)
class NeighbourStale(RunEvent):
    """A live neighbour's plan went stale: it is now avoided as the disc of what it can reach
    from where it was last seen (``source``: plan, mvalue or pose, ``age`` s before ``t``)."""

    KIND: ClassVar[str] = "neighbour_stale"
    LEVEL: ClassVar[str] = "WARN"
    neighbour: int
    age: float
    source: str

    def describe(self) -> str:
        return (
            f"{self.who}: no fresh plan from neighbour {self.neighbour}; avoiding everything it "
            f"can reach from its {self.source} of {self.age:.2f} s ago"
        )


@dataclass(frozen=True)
class NeighbourFresh(RunEvent):
    """A stale neighbour's plans are fresh again (``gap``: s since it went stale)."""

    KIND: ClassVar[str] = "neighbour_fresh"
    neighbour: int
    gap: float

    def describe(self) -> str:
        return (
            f"{self.who}: fresh plans from neighbour {self.neighbour} again after {self.gap:.2f} s"
        )


@dataclass(frozen=True)
class CommandSent(RunEvent):
    """A human command as the recorder saw it on the bus (``agent`` is None)."""

    KIND: ClassVar[str] = "command_sent"
    CHANNEL: ClassVar[str] = "commands"
    command_id: str
    text: str
    human: tuple[float, float] | None = None

    @classmethod
    def of(cls, cmd: HumanCommand) -> CommandSent:
        """The event of a human command seen on the bus, at the command's own time."""
        return cls(cmd.t, None, cmd.command_id, cmd.text, cmd.human)

    def describe(self) -> str:
        h = self.human
        where = f" at ({h[0]:.2f}, {h[1]:.2f})" if h is not None else ""
        return f"[{self.command_id}] human{where}: “{self.text}”"


@dataclass(frozen=True)
class CommandUnderstood(RunEvent):
    """An agent parsed a human command (section IV) into ``understood``."""

    KIND: ClassVar[str] = "command"
    CHANNEL: ClassVar[str] = "commands"
    command_id: str
    text: str
    understood: str

    def describe(self) -> str:
        return f"[{self.command_id}] {self.who} understood “{self.text}” as: {self.understood}"


@dataclass(frozen=True)
class CommandRejected(RunEvent):
    KIND: ClassVar[str] = "command_rejected"
    CHANNEL: ClassVar[str] = "commands"
    LEVEL: ClassVar[str] = "WARN"
    command_id: str
    text: str
    reason: str

    def describe(self) -> str:
        return f"[{self.command_id}] {self.who} rejected “{self.text}”: {self.reason}"


@dataclass(frozen=True)
class Allocation(RunEvent):
    """An "n agents" command decided by Algorithm 1: the M-values of eq. 35 (``bids``, agent id
    as text → M, lowest wins), their terms per agent, the winners, and the neighbours whose bid
    had not arrived by the deadline."""

    KIND: ClassVar[str] = "allocation"
    CHANNEL: ClassVar[str] = "commands"
    command_id: str
    text: str
    winners: tuple[int, ...]
    bids: dict[str, float]
    terms: dict[str, dict[str, float]] = field(default_factory=dict)
    missing: tuple[int, ...] = ()

    def describe(self) -> str:
        won = ", ".join(f"agent {w}" for w in self.winners) or "none"
        text = (
            f"[{self.command_id}] allocation of “{self.text}” by {self.who}: winners {won}; "
            f"M (eq. 35, lowest wins): {format_bids(self.bids, self.winners)}"
        )
        if self.terms:
            text += " | terms: " + "; ".join(
                f"{a}: " + ", ".join(f"{n}={number(v)}" for n, v in sorted(tv.items()))
                for a, tv in sorted(self.terms.items())
            )
        if self.missing:
            text += f" | missing bids from {list(self.missing)}"
        return text


@dataclass(frozen=True)
class TasksUpdated(RunEvent):
    """An agent's task sets after a human command (``apply_command``): what it added, whether it
    took the soft part, and the numbers of the shift (``start``, ``dt_phi``, ``dt_psi``,
    ``delay``, ``mission_end``; ``delay`` is 0 when the soft part was not taken, a number that is
    not finite is sent as −1)."""

    KIND: ClassVar[str] = "tasks_updated"
    CHANNEL: ClassVar[str] = "commands"
    LEVEL: ClassVar[str] = "DEBUG"
    command_id: str
    text: str
    took_soft: bool
    added: tuple[str, ...]
    start: float = 0.0
    dt_phi: float = 0.0
    dt_psi: float = 0.0
    delay: float = 0.0
    mission_end: float = 0.0

    def describe(self) -> str:
        took = "took" if self.took_soft else "kept"
        added = "; ".join(self.added) or "nothing added"
        return f"[{self.command_id}] {self.who} tasks updated ({took} the soft part): {added}"


@dataclass(frozen=True)
class AckSeen(RunEvent):
    """An agent's :class:`~protocol.messages.Ack` of a human command, as a recorder saw it."""

    KIND: ClassVar[str] = "ack"
    CHANNEL: ClassVar[str] = "commands"
    command_id: str
    accepted: bool
    reason: str = ""
    took: bool = False
    tasks: tuple[str, ...] = ()
    bids: dict[str, float] = field(default_factory=dict)

    @classmethod
    def of(cls, ack: Ack, t: float) -> AckSeen:
        """The event of ``ack`` seen at mission time ``t`` (acks carry no time of their own)."""
        return cls(
            t, ack.agent, ack.command_id, ack.accepted, ack.reason, ack.took, ack.tasks, ack.bids
        )

    @property
    def level(self) -> str:
        return "INFO" if self.accepted else "WARN"

    def describe(self) -> str:
        if not self.accepted:
            return f"[{self.command_id}] {self.who} rejected: {self.reason}"
        took = self.took and self.tasks
        text = f"[{self.command_id}] {self.who} accepted, " + (
            "took " + "; ".join(self.tasks) if took else "took it" if self.took else "not taken"
        )
        if self.bids:
            text += f" — bids M (eq. 35): {format_bids(self.bids)}"
        return text


@dataclass(frozen=True)
class PriorityChanged(RunEvent):
    """A new priority order (highest first) with the M-values of eq. 22 (agent id as text; an
    agent with no pose sends 1e12, a neighbour ranked for want of its value −1e12)."""

    KIND: ClassVar[str] = "priority"
    order: tuple[int, ...]
    m: dict[str, float] = field(default_factory=dict)

    def describe(self) -> str:
        ms = ", ".join(f"{j}: {number(self.m.get(str(j)))}" for j in self.order)
        return f"{self.who} priority order {' > '.join(map(str, self.order))} (M eq. 22: {ms})"


@dataclass(frozen=True)
class Stopped(RunEvent):
    """The agent commanded zero: no valid state (stale or missing pose)."""

    KIND: ClassVar[str] = "stop"
    LEVEL: ClassVar[str] = "WARN"
    reason: str

    def describe(self) -> str:
        return f"{self.who} stopped: {self.reason}"


@dataclass(frozen=True)
class Fallback(RunEvent):
    """The NMPC failed or needed a hard slack: ``status`` (``fallback:<which>`` or
    ``hard_slack``), the solver's own status, and the hard slack ε_h (−1 when unknown)."""

    KIND: ClassVar[str] = "fallback"
    LEVEL: ClassVar[str] = "WARN"
    status: str
    solver_status: str = ""
    eps_h: float = -1.0

    def describe(self) -> str:
        status = self.status.removeprefix("fallback:")
        return f"{self.who} NMPC fallback: {status} (solver: {self.solver_status or '?'})"


@dataclass(frozen=True)
class HardViolation(RunEvent):
    """The measured state broke a hard constraint (once per episode); ``b_hard`` is the smallest
    hard CBF value (1e3 when it is not finite, as in telemetry)."""

    KIND: ClassVar[str] = "hard_violation"
    LEVEL: ClassVar[str] = "ERROR"
    reason: str
    b_hard: float

    def describe(self) -> str:
        reason = self.reason or "hard constraint broken"
        return f"{self.who} HARD VIOLATION: {reason} (b_hard {self.b_hard:+.3f})"


@dataclass(frozen=True)
class SafetyBrake(RunEvent):
    """Nothing safe was left for the last safety layer: the robot braked (once per episode)."""

    KIND: ClassVar[str] = "safety_brake"
    LEVEL: ClassVar[str] = "WARN"
    reason: str

    def describe(self) -> str:
        reason = f": {self.reason}" if self.reason else ""
        return f"{self.who} braked, nothing safe to do{reason}"


@dataclass(frozen=True)
class Deadlock(RunEvent):
    """A deadlock rule made agent ``yielding`` give way to agent ``to`` (0: backing off the
    site), among the agents ``among`` (record key ``with``); ``spot`` is where it makes way
    (None: no point found, or backing off)."""

    KIND: ClassVar[str] = "deadlock"
    LEVEL: ClassVar[str] = "WARN"
    KEYS: ClassVar[Mapping[str, str]] = {"among": "with"}
    among: tuple[int, ...]
    yielding: int
    to: int = 0
    reason: str = ""
    spot: tuple[float, float] | None = None

    def describe(self) -> str:
        among = ", ".join(map(str, self.among))
        why = f" ({self.reason})" if self.reason else ""
        return f"{self.who} deadlock with agents {among}: agent {self.yielding} yields{why}"


@dataclass(frozen=True)
class DeadlockResolved(RunEvent):
    KIND: ClassVar[str] = "deadlock_resolved"
    yielding: int

    def describe(self) -> str:
        return f"{self.who} deadlock resolved (agent {self.yielding} yielded)"


@dataclass(frozen=True)
class DroppedSlots(RunEvent):
    """CBF slots the solver had no room for this step (hard and soft counts)."""

    KIND: ClassVar[str] = "dropped_slots"
    hard: int
    soft: int

    @property
    def level(self) -> str:
        return "WARN" if self.hard else "INFO"

    def describe(self) -> str:
        return f"{self.who} dropped CBF slots: {self.hard} hard, {self.soft} soft"


@dataclass(frozen=True)
class StopSent(RunEvent):
    """A fleet stop (``stop`` True) or resume as a recorder saw it on the bus (``agent`` is
    None): the one command that bypasses allocation."""

    KIND: ClassVar[str] = "stop_sent"
    CHANNEL: ClassVar[str] = "commands"
    command_id: str
    stop: bool
    issuer: str = ""

    @classmethod
    def of(cls, msg: FleetStop) -> StopSent:
        return cls(msg.t, None, msg.command_id, msg.stop, msg.issuer)

    @property
    def level(self) -> str:
        return "WARN" if self.stop else "INFO"

    def describe(self) -> str:
        what = "STOP every robot" if self.stop else "resume"
        return f"[{self.command_id}] {self.issuer or 'human'}: {what}"


@dataclass(frozen=True)
class Halted(RunEvent):
    """The agent obeyed a fleet stop: it commands zero and holds its plan until resumed."""

    KIND: ClassVar[str] = "halted"
    CHANNEL: ClassVar[str] = "commands"
    LEVEL: ClassVar[str] = "WARN"
    command_id: str
    issuer: str = ""

    def describe(self) -> str:
        by = f" by {self.issuer}" if self.issuer else ""
        return f"[{self.command_id}] {self.who} halted{by}: zero command until resumed"


@dataclass(frozen=True)
class Resumed(RunEvent):
    """The agent resumed after a fleet stop that held it for ``held`` s of mission time."""

    KIND: ClassVar[str] = "resumed"
    CHANNEL: ClassVar[str] = "commands"
    command_id: str
    held: float = 0.0

    def describe(self) -> str:
        return f"[{self.command_id}] {self.who} resumed after {self.held:.1f} s halted"


@dataclass(frozen=True)
class TasksRecovered(RunEvent):
    """A (re)started agent took back the human commands it had accepted before, as its live
    neighbours remembered them (``witnesses``): ``commands`` re-applied at their original t_h
    (their tasks keep their mission-time windows; ``took`` those whose soft part it holds),
    ``restored`` the tasks that came back, ``expired`` the tasks left out because their window
    had closed by ``t``, and ``skipped`` commands it had taken in already (never twice)."""

    KIND: ClassVar[str] = "tasks_recovered"
    CHANNEL: ClassVar[str] = "commands"
    LEVEL: ClassVar[str] = "WARN"
    witnesses: tuple[int, ...]
    commands: tuple[str, ...]
    took: tuple[str, ...] = ()
    restored: tuple[str, ...] = ()
    expired: tuple[str, ...] = ()
    skipped: tuple[str, ...] = ()

    def describe(self) -> str:
        by = ", ".join(f"agent {w}" for w in self.witnesses) or "nobody"
        text = (
            f"{self.who} rejoined and took back {len(self.commands)} human command(s) "
            f"[{', '.join(self.commands)}] as remembered by {by}: "
            + ("; ".join(self.restored) or "no task still open")
        )
        if self.expired:
            text += f" | window closed, left out: {'; '.join(self.expired)}"
        if self.skipped:
            text += f" | already held: {', '.join(self.skipped)}"
        return text


AGENT_EVENTS: tuple[type[RunEvent], ...] = (
    NeighbourJoined,
    NeighbourLost,
    NeighbourLink,
    NeighbourStale,
    NeighbourFresh,
    CommandUnderstood,
    CommandRejected,
    Allocation,
    TasksUpdated,
    PriorityChanged,
    Stopped,
    Fallback,
    HardViolation,
    SafetyBrake,
    Deadlock,
    DeadlockResolved,
    DroppedSlots,
    Halted,
    Resumed,
    TasksRecovered,
)
"""The events an agent publishes on its ``event`` key (wire message types)."""

EVENT_TYPES: dict[str, type[RunEvent]] = {
    cls.KIND: cls for cls in (*AGENT_EVENTS, CommandSent, AckSeen, StopSent)
}
"""Every event kind → its class."""


# -- records (events.jsonl lines) -----------------------------------------------------------------


def to_record(event: RunEvent) -> dict[str, Any]:
    """The ``events.jsonl`` object of ``event``: ``t``, ``kind``, ``agent`` (left out when None),
    its fields (tuples as lists) and ``wall`` when set."""
    rec: dict[str, Any] = {"t": event.t, "kind": event.KIND}
    if event.agent is not None:
        rec["agent"] = event.agent
    for f in dataclasses.fields(event):
        if f.name in ("t", "agent", "wall"):
            continue
        rec[event.KEYS.get(f.name, f.name)] = _plain(getattr(event, f.name))
    if event.wall is not None:
        rec["wall"] = event.wall
    return rec


def from_record(rec: Mapping[str, Any], where: str) -> RunEvent:
    """The event of one ``events.jsonl`` object; :class:`RecordError` naming ``where`` and the
    field for anything that does not fit its kind's schema (unknown kind, missing or mistyped
    field, unknown field)."""
    kind = rec.get("kind")
    cls = EVENT_TYPES.get(kind) if isinstance(kind, str) else None
    if cls is None:
        raise RecordError(where, f"unknown event kind {kind!r}")
    keys = {cls.KEYS.get(name, name): name for name in _fields(cls)}
    unknown = sorted(set(rec) - set(keys) - {"kind"})
    if unknown:
        raise RecordError(where, f"{kind}: unknown field {unknown[0]!r}")
    hints = typing.get_type_hints(cls)
    kwargs: dict[str, Any] = {}
    for key, name in keys.items():
        if key not in rec:
            if name == "agent":
                kwargs[name] = None
            elif _required(cls, name):
                raise RecordError(where, f"{kind}: missing field {key!r}")
            continue
        try:
            kwargs[name] = _coerce(hints[name], rec[key])
        except (TypeError, ValueError) as exc:
            raise RecordError(where, f"{kind}.{key}: {exc}") from None
    return cls(**kwargs)


def _fields(cls: type) -> list[str]:
    return [f.name for f in dataclasses.fields(cls)]


def _required(cls: type, name: str) -> bool:
    f = next(f for f in dataclasses.fields(cls) if f.name == name)
    return f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING


def _plain(value: Any) -> Any:
    if isinstance(value, tuple | list):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    return value


def _coerce(annotation: Any, value: Any) -> Any:
    """``value`` (from JSON) as ``annotation``: ints for ints, finite-or-not floats for floats,
    tuples for tuples, dicts with text keys; TypeError/ValueError saying what was expected."""
    if annotation is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise TypeError(f"expected a number, got {value!r}")
        return float(value)
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise TypeError(f"expected an integer, got {value!r}")
        return value
    if annotation in (str, bool):
        if not isinstance(value, annotation):
            raise TypeError(f"expected {annotation.__name__}, got {value!r}")
        return value
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if origin in (typing.Union, _UNION):
        if value is None and type(None) in args:
            return None
        (inner,) = [a for a in args if a is not type(None)]
        return _coerce(inner, value)
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise TypeError(f"expected a list, got {value!r}")
        items = args[:1] * len(value) if args[-1] is Ellipsis else args
        if len(items) != len(value):
            raise ValueError(f"expected {len(items)} items, got {len(value)}")
        return tuple(_coerce(a, v) for a, v in zip(items, value, strict=True))
    if origin is dict:
        if not isinstance(value, dict):
            raise TypeError(f"expected an object, got {value!r}")
        return {str(k): _coerce(args[1], v) for k, v in value.items()}
    raise TypeError(f"cannot read {annotation!r}")


_UNION: Any = type(int | None)


def number(v: Any) -> str:
    """A value for a log line: floats to 4 significant digits, anything else as text."""
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def format_bids(bids: Mapping[str, Any], winners: Iterable[Any] = ()) -> str:
    """M-values of eq. 35 by agent (``agent 2: 41.3 ★`` for a winner), in agent order."""
    win = {str(w) for w in winners}
    parts = []
    for k in sorted(bids, key=lambda s: (len(str(s)), str(s))):
        v = bids[k]
        star = " ★" if str(k) in win else ""
        parts.append(f"agent {k}: {v:.1f}{star}" if isinstance(v, int | float) else f"{k}: {v}")
    return ", ".join(parts)
