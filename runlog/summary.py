"""``summary.json``: what a finished run scored, per agent and for the whole run.

Per agent: tasks met of the total, the closest approaches to a pole, another agent and the human
(centre to centre), the smallest hard CBF value of its telemetry, NMPC solve-time, step-time,
exchange-time (clock to NMPC start) and iteration percentiles, the steps planned with a
neighbour's M-value or plan missing at the exchange deadline (``late_exchanges``), NMPC
failures and the fallbacks that answered them, and the steps that broke a hard CBF, needed a
hard slack, had their command filtered or replaced by a brake, or yielded in a deadlock,
(``deadline_misses``) its real-time steps that overran Δt or were skipped, and
(``track_err_mm``) how far its measured positions were from where its own previous plan put
them (telemetry ``track_err``). For the run: the scenario, the mission time reached,
the total of hard violations and ``pass``; a centrally planned run (``simulate --planner
centralized``) adds ``centralized: {solve_ms: {p50, p90, p99, max}}``, the joint P3 solve per step.

:meth:`RunSummary.to_json` gives exactly the object ``summary.json`` holds (before non-finite
numbers are mapped by :func:`protocol.records.json_value`); :meth:`RunSummary.from_json` reads
it back strictly, naming the file and the field of anything wrong. Summaries written before the
hard-constraint counts existed read with those counts None (the report counts them from the
telemetry instead).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any

from stlfleet.protocol.records import (
    RecordError,
    json_bool,
    json_field,
    json_int,
    json_key_id,
    json_number,
    json_object,
    json_str,
)

__all__ = ["HARD_COUNTS", "AgentSummary", "Percentiles", "RunSummary"]

FILE = "summary.json"

HARD_COUNTS = (
    "hard_violations",
    "hard_slack_steps",
    "filtered_steps",
    "brake_steps",
    "yield_steps",
)
"""Per-agent step counts about the hard constraints (None when read from an older summary)."""


@dataclass(frozen=True)
class Percentiles:
    """p50 / p90 / p99 / max of a sample (NaN for an empty one)."""

    p50: float = math.nan
    p90: float = math.nan
    p99: float = math.nan
    max: float = math.nan

    @classmethod
    def of(cls, values: Mapping[str, float]) -> Percentiles:
        """From :func:`planner.evaluation.percentiles`."""
        return cls(**{k: float(values[k]) for k in ("p50", "p90", "p99", "max")})

    def to_json(self) -> dict[str, float]:
        return {"p50": self.p50, "p90": self.p90, "p99": self.p99, "max": self.max}

    @classmethod
    def from_json(cls, obj: Any, where: str, name: str) -> Percentiles:
        if not isinstance(obj, Mapping):
            raise RecordError(where, f"{name}: expected an object of percentiles")
        return cls(**{p: json_number(obj.get(p), where, f"{name}.{p}") for p in _PCTS})


_PCTS = ("p50", "p90", "p99", "max")


@dataclass(frozen=True)
class AgentSummary:
    """One agent's line of ``summary.json`` (distances in metres, times in ms)."""

    tasks_met: int
    tasks_total: int
    min_obstacle_distance: float
    min_agent_distance: float
    min_human_distance: float
    min_hard_cbf: float = math.nan
    solve_ms: Percentiles = field(default_factory=Percentiles)
    step_ms: Percentiles = field(default_factory=Percentiles)
    exchange_ms: Percentiles = field(default_factory=Percentiles)
    """From the step's clock to the NMPC start (the own pose and the two-step exchange)."""
    late_exchanges: int | None = None
    """Steps planned with a neighbour's M-value or plan still missing at the exchange deadline
    (None: read from a summary written before it existed)."""
    iterations: Percentiles = field(default_factory=Percentiles)
    solver_failures: int = 0
    fallbacks: int = 0
    hard_violations: int | None = None
    hard_slack_steps: int | None = None
    filtered_steps: int | None = None
    brake_steps: int | None = None
    yield_steps: int | None = None
    deadline_misses: int | None = None  # None: read from a summary written before it existed
    track_err_mm: Percentiles = field(default_factory=Percentiles)

    def counts(self) -> dict[str, int | None]:
        """The :data:`HARD_COUNTS` by name."""
        return {k: getattr(self, k) for k in HARD_COUNTS}

    def with_counts(self, counted: Mapping[str, int]) -> AgentSummary:
        """The summary with the :data:`HARD_COUNTS` it lacks (None) taken from ``counted`` (0
        where that has none)."""
        missing = {k: int(counted.get(k, 0)) for k in HARD_COUNTS if getattr(self, k) is None}
        return replace(self, **missing) if missing else self

    def to_json(self) -> dict[str, Any]:
        return {
            "tasks_met": self.tasks_met,
            "tasks_total": self.tasks_total,
            "min_obstacle_distance": self.min_obstacle_distance,
            "min_agent_distance": self.min_agent_distance,
            "min_human_distance": self.min_human_distance,
            "min_hard_cbf": self.min_hard_cbf,
            "solve_ms": self.solve_ms.to_json(),
            "step_ms": self.step_ms.to_json(),
            "exchange_ms": self.exchange_ms.to_json(),
            **({} if self.late_exchanges is None else {"late_exchanges": self.late_exchanges}),
            "iterations": self.iterations.to_json(),
            "solver_failures": self.solver_failures,
            "fallbacks": self.fallbacks,
            **{k: v for k, v in self.counts().items() if v is not None},
            **({} if self.deadline_misses is None else {"deadline_misses": self.deadline_misses}),
            "track_err_mm": self.track_err_mm.to_json(),
        }

    @classmethod
    def from_json(cls, obj: Any, where: str, name: str) -> AgentSummary:
        a = json_object(obj, where, name)

        def num(key: str) -> float:
            return json_number(json_field(a, key, where, name), where, f"{name}.{key}")

        def count(key: str, default: int | None, required: bool = False) -> Any:
            v = json_field(a, key, where, name) if required else a.get(key)
            if v is None:
                return default
            return json_int(v, where, f"{name}.{key}")

        return cls(
            tasks_met=count("tasks_met", None, required=True),
            tasks_total=count("tasks_total", None, required=True),
            min_obstacle_distance=num("min_obstacle_distance"),
            min_agent_distance=num("min_agent_distance"),
            min_human_distance=num("min_human_distance"),
            min_hard_cbf=json_number(a.get("min_hard_cbf"), where, f"{name}.min_hard_cbf"),
            solve_ms=Percentiles.from_json(
                json_field(a, "solve_ms", where, name), where, f"{name}.solve_ms"
            ),
            step_ms=Percentiles.from_json(a.get("step_ms", {}), where, f"{name}.step_ms"),
            exchange_ms=Percentiles.from_json(
                a.get("exchange_ms", {}), where, f"{name}.exchange_ms"
            ),
            late_exchanges=count("late_exchanges", None),
            iterations=Percentiles.from_json(a.get("iterations", {}), where, f"{name}.iterations"),
            solver_failures=count("solver_failures", 0) or 0,
            fallbacks=count("fallbacks", None, required=True),
            **{k: count(k, None) for k in HARD_COUNTS},
            deadline_misses=count("deadline_misses", None),
            track_err_mm=Percentiles.from_json(
                a.get("track_err_mm", {}), where, f"{name}.track_err_mm"
            ),
        )


@dataclass(frozen=True)
class RunSummary:
    """The whole of ``summary.json``: ``passed`` is its ``pass`` (False when a task was missed, a
    hard CBF broken or a safe distance not kept); ``hard_violations`` is None only when read
    from a summary written before it was recorded."""

    scenario: str
    duration: float
    agents: dict[int, AgentSummary]
    passed: bool
    hard_violations: int | None = None
    centralized: Percentiles | None = None  # joint P3 solve per step (ms), centralized runs only

    def with_counts(self, counted: Mapping[int, Mapping[str, int]]) -> RunSummary:
        """The summary with every missing hard-constraint count taken from ``counted`` (agent →
        counts, as :func:`runlog.read.telemetry_counts` gives them) and the total summed."""
        zero = dict.fromkeys(HARD_COUNTS, 0)
        agents = {aid: a.with_counts(counted.get(aid, zero)) for aid, a in self.agents.items()}
        total = self.hard_violations
        if total is None:
            total = sum(int(a.hard_violations or 0) for a in agents.values())
        return replace(self, agents=agents, hard_violations=total)

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "scenario": self.scenario,
            "duration": self.duration,
            "agents": {str(aid): a.to_json() for aid, a in self.agents.items()},
        }
        if self.hard_violations is not None:
            out["hard_violations"] = self.hard_violations
        if self.centralized is not None:
            out["centralized"] = {"solve_ms": self.centralized.to_json()}
        out["pass"] = self.passed
        return out

    @classmethod
    def from_json(cls, obj: Any, where: str = FILE) -> RunSummary:
        """The summary of a ``summary.json`` object; :class:`RecordError` naming ``where`` and
        the field."""
        root = "summary"
        s = json_object(obj, where, root)
        agents = json_field(s, "agents", where, root)
        if not isinstance(agents, Mapping):
            raise RecordError(where, "agents: expected an object keyed by agent id")
        total = s.get("hard_violations")
        central = s.get("centralized")
        if central is not None:
            c = json_object(central, where, "centralized")
            central = Percentiles.from_json(
                json_field(c, "solve_ms", where, "centralized"), where, "centralized.solve_ms"
            )
        return cls(
            scenario=json_str(json_field(s, "scenario", where, root), where, "scenario"),
            duration=json_number(json_field(s, "duration", where, root), where, "duration"),
            agents={
                json_key_id(aid, where, f"agents.{aid}"): AgentSummary.from_json(
                    a, where, f"agents.{aid}"
                )
                for aid, a in agents.items()
            },
            passed=json_bool(json_field(s, "pass", where, root), where, "pass"),
            hard_violations=None if total is None else json_int(total, where, "hard_violations"),
            centralized=central,
        )
