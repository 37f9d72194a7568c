"""Zenoh key expressions of one stlfleet fleet, built from a validated prefix, and their parsers.

Layout (``<fleet>`` defaults to ``stlfleet``, so several fleets can share one network)::

    <fleet>/alive/agent/<id>          liveliness token of agent <id>
    <fleet>/alive/gateway             liveliness token of a gateway fed by the simulator
    <fleet>/agent/<id>/mvalue         step 1 ranking value M_i (eq. 22)
    <fleet>/agent/<id>/plan           step 2 predicted positions (eq. 24)
    <fleet>/agent/<id>/cmd_vel        control input to sim / robot driver
    <fleet>/agent/<id>/telemetry      per-step health and CBF values
    <fleet>/agent/<id>/ack            answer to a human command
    <fleet>/agent/<id>/bid            eq. 35 value for a human command (Algorithm 1)
    <fleet>/agent/<id>/ledger         queryable: the human commands agent <id> knows were accepted
    <fleet>/mocap/raw/<body>          raw mocap sample (sim / mocap system → gateway)
    <fleet>/pose/<body>               validated pose (gateway → agents)
    <fleet>/human/command             human text command (console → agents)
    <fleet>/human/stop                fleet stop / resume (console, ``stlfleet stop`` → agents)
    <fleet>/clock                     lockstep mission clock (sim → all)

Pure: no zenoh import; strings only.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

__all__ = ["AGENT_TOPICS", "Keys"]

_CHUNK = r"[A-Za-z0-9_-]+"
_PREFIX_RE = re.compile(rf"{_CHUNK}(?:/{_CHUNK})*")
_BODY_RE = re.compile(_CHUNK)
# Canonical decimal only ("7", not "07" or "+7"), bounded so int() stays cheap.
_ID_RE = re.compile(r"0|[1-9][0-9]{0,8}")

AGENT_TOPICS: frozenset[str] = frozenset(
    {"mvalue", "plan", "cmd_vel", "telemetry", "ack", "bid", "event", "tasks", "ledger"}
)
"""Per-agent topics under ``<fleet>/agent/<id>/``."""


def _check_id(agent: int) -> int:
    if isinstance(agent, bool) or not isinstance(agent, int):
        raise TypeError(f"agent id must be an int, got {type(agent).__name__}")
    if not 0 <= agent <= 999_999_999:
        raise ValueError(f"agent id must be in 0..999999999, got {agent}")
    return agent


def _check_body(body: str) -> str:
    if not isinstance(body, str) or _BODY_RE.fullmatch(body) is None:
        raise ValueError(f"body name must match [A-Za-z0-9_-]+, got {body!r}")
    return body


@dataclass(frozen=True)
class Keys:
    """Key expressions of the fleet ``fleet`` (chunks of ``[A-Za-z0-9_-]`` joined by ``/``)."""

    fleet: str = "stlfleet"

    def __post_init__(self) -> None:
        if not isinstance(self.fleet, str) or _PREFIX_RE.fullmatch(self.fleet) is None:
            raise ValueError(
                "fleet prefix must be non-empty chunks of [A-Za-z0-9_-] separated by '/' "
                f"(no wildcards, no leading/trailing '/'), got {self.fleet!r}"
            )

    # -- liveliness ---------------------------------------------------------------------------

    def alive_agent(self, i: int) -> str:
        """Liveliness token key of agent ``i``."""
        return f"{self.fleet}/alive/agent/{_check_id(i)}"

    def alive_agents(self) -> str:
        """Wildcard over every agent's liveliness token."""
        return f"{self.fleet}/alive/agent/*"

    def alive_gateway(self) -> str:
        """Liveliness token of a mocap gateway listening to the simulator's raw poses (the sim
        waits for it before step 0, so the first poses are not lost)."""
        return f"{self.fleet}/alive/gateway"

    # -- per-agent topics ---------------------------------------------------------------------

    def _agent(self, i: int, topic: str) -> str:
        return f"{self.fleet}/agent/{_check_id(i)}/{topic}"

    def _agents(self, topic: str) -> str:
        return f"{self.fleet}/agent/*/{topic}"

    def mvalue(self, i: int) -> str:
        """Step 1 M-value of agent ``i``."""
        return self._agent(i, "mvalue")

    def mvalues(self) -> str:
        """Wildcard over every agent's M-value."""
        return self._agents("mvalue")

    def plan(self, i: int) -> str:
        """Step 2 predicted trajectory of agent ``i``."""
        return self._agent(i, "plan")

    def plans(self) -> str:
        """Wildcard over every agent's plan."""
        return self._agents("plan")

    def cmd_vel(self, i: int) -> str:
        """Control input of agent ``i``."""
        return self._agent(i, "cmd_vel")

    def cmd_vels(self) -> str:
        """Wildcard over every agent's control input."""
        return self._agents("cmd_vel")

    def telemetry(self, i: int) -> str:
        """Telemetry of agent ``i``."""
        return self._agent(i, "telemetry")

    def telemetries(self) -> str:
        """Wildcard over every agent's telemetry."""
        return self._agents("telemetry")

    def ack(self, i: int) -> str:
        """Command acknowledgements of agent ``i``."""
        return self._agent(i, "ack")

    def acks(self) -> str:
        """Wildcard over every agent's acknowledgements."""
        return self._agents("ack")

    def bid(self, i: int) -> str:
        """Allocation bids (eq. 35) of agent ``i``."""
        return self._agent(i, "bid")

    def bids(self) -> str:
        """Wildcard over every agent's bids."""
        return self._agents("bid")

    def ledger(self, i: int) -> str:
        """Agent ``i``'s queryable of the fleet's accepted human commands (a rejoining agent
        asks it; the reply is a :class:`~protocol.messages.CommandLedger` on this key)."""
        return self._agent(i, "ledger")

    def ledgers(self) -> str:
        """Wildcard over every agent's ledger queryable."""
        return self._agents("ledger")

    # -- bodies ---------------------------------------------------------------------------------

    def event(self, i: int) -> str:
        """Structured log events of agent ``i`` (allocations, priority changes, fallbacks)."""
        return self._agent(i, "event")

    def events(self) -> str:
        return self._agents("event")

    def tasks(self, i: int) -> str:
        """Agent ``i``'s current task sets, published whenever they change."""
        return self._agent(i, "tasks")

    def all_tasks(self) -> str:
        return self._agents("tasks")

    def mocap_raw(self, body: str) -> str:
        """Raw mocap sample of tracked body ``body`` (e.g. ``agent1``, ``human``)."""
        return f"{self.fleet}/mocap/raw/{_check_body(body)}"

    def mocap_raws(self) -> str:
        """Wildcard over every body's raw mocap samples."""
        return f"{self.fleet}/mocap/raw/*"

    def pose(self, body: str) -> str:
        """Validated pose of tracked body ``body``."""
        return f"{self.fleet}/pose/{_check_body(body)}"

    def poses(self) -> str:
        """Wildcard over every body's validated pose."""
        return f"{self.fleet}/pose/*"

    # -- fleet-wide -----------------------------------------------------------------------------

    def human_command(self) -> str:
        """Human commands (console → agents)."""
        return f"{self.fleet}/human/command"

    def stop(self) -> str:
        """Fleet stop / resume (console or ``stlfleet stop`` → every agent)."""
        return f"{self.fleet}/human/stop"

    def clock(self) -> str:
        """Lockstep mission clock (sim → all)."""
        return f"{self.fleet}/clock"

    def everything(self) -> str:
        """Every key of this fleet (viewer, recorders)."""
        return f"{self.fleet}/**"

    # -- parsers --------------------------------------------------------------------------------

    def _rest(self, key: str) -> list[str] | None:
        if not isinstance(key, str):
            return None
        prefix = self.fleet + "/"
        if not key.startswith(prefix):
            return None
        return key[len(prefix) :].split("/")

    def agent_id(self, key: str) -> int | None:
        """Agent id in a per-agent key (``agent/<id>/<topic>``) or liveliness key
        (``alive/agent/<id>``) of this fleet; None for any other key."""
        parts = self._rest(key)
        if parts is None:
            return None
        if len(parts) == 3 and parts[0] == "agent" and parts[2] in AGENT_TOPICS:
            chunk = parts[1]
        elif len(parts) == 3 and parts[0] == "alive" and parts[1] == "agent":
            chunk = parts[2]
        else:
            return None
        return int(chunk) if _ID_RE.fullmatch(chunk) else None

    def topic(self, key: str) -> str | None:
        """Per-agent topic of a key (``"plan"`` for ``<fleet>/agent/3/plan``); None otherwise."""
        parts = self._rest(key)
        if (
            parts is not None
            and len(parts) == 3
            and parts[0] == "agent"
            and _ID_RE.fullmatch(parts[1])
            and parts[2] in AGENT_TOPICS
        ):
            return parts[2]
        return None

    def body(self, key: str) -> str | None:
        """Body name in a pose (``pose/<body>``) or raw mocap (``mocap/raw/<body>``) key of this
        fleet; None for any other key."""
        parts = self._rest(key)
        if parts is None:
            return None
        if len(parts) == 2 and parts[0] == "pose":
            chunk = parts[1]
        elif len(parts) == 3 and parts[0] == "mocap" and parts[1] == "raw":
            chunk = parts[2]
        else:
            return None
        return chunk if _BODY_RE.fullmatch(chunk) else None
