"""Writing a run's artefacts, the same for ``stlfleet simulate`` and ``stlfleet run``:

* ``trajectories.csv`` — ``t,body,x,y,theta`` of every body every Δt;
* ``tasks.json`` — every agent's final task list with robustness and whether it was met
  (:class:`protocol.records.TaskRecord`);
* ``events.jsonl`` — commands, allocations (with the M-values that decided them), priority
  changes, solver fallbacks, one JSON object per line (:mod:`protocol.events`);
* ``telemetry.jsonl`` — every agent step: status, slacks, solve time, δ, M and CBF values;
* ``scenario.toml`` — a copy of the scenario the run used;
* ``summary.json`` — :class:`runlog.summary.RunSummary`: per agent tasks met, closest
  approaches, NMPC solve-time percentiles, failures and fallbacks, and the steps that broke a
  hard CBF, needed a hard slack, were filtered or braked, or yielded; the total of hard
  violations and the overall ``pass`` (False when any step broke a hard CBF); a centrally
  planned run adds ``centralized.solve_ms``, the percentiles of the joint solve per step.

Non-finite numbers are written as :func:`protocol.records.json_value` says (NaN → null,
±inf → "inf"/"-inf"); :mod:`runlog.read` reads every file back.
"""

from __future__ import annotations

import csv
import json
import math
import os
from collections import defaultdict
from collections.abc import Mapping, Sequence
from dataclasses import fields
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from stlfleet.planner.evaluation import (
    min_distance,
    min_obstacle_distance,
    percentiles,
    score_tasks,
)
from stlfleet.planner.scenario import Scenario
from stlfleet.planner.stl import Task
from stlfleet.protocol.events import RunEvent, to_record
from stlfleet.protocol.messages import Telemetry
from stlfleet.protocol.records import TaskRecord
from stlfleet.protocol.records import json_value as _jsonable
from stlfleet.runlog.summary import AgentSummary, Percentiles, RunSummary
from stlfleet.runlog.tasks import record_of

__all__ = ["RunRecorder", "write_atomic", "write_json"]


def write_atomic(path: Path, data: bytes) -> None:
    """Replace ``path`` with ``data`` in one step (a temporary file beside it, then a rename):
    a run killed while it writes a checkpoint leaves the previous file whole, never half of
    the new one."""
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def write_json(path: Path, obj: Any) -> None:
    """``obj`` as the indented JSON of ``tasks.json`` and ``summary.json``, written atomically."""
    write_atomic(path, json.dumps(_jsonable(obj), indent=1).encode())


class RunRecorder:
    """Collects a run as it happens and writes the artefacts into ``out_dir``."""

    def __init__(self, out_dir: str | Path) -> None:
        self.out = Path(out_dir)
        self.out.mkdir(parents=True, exist_ok=True)
        # line-buffered: a run killed at any moment leaves whole lines, a prefix of the full run
        self._traj: TextIO = open(  # noqa: SIM115
            self.out / "trajectories.csv", "w", newline="", buffering=1
        )
        self._csv = csv.writer(self._traj)
        self._csv.writerow(["t", "body", "x", "y", "theta"])
        self._events: TextIO = open(self.out / "events.jsonl", "w", buffering=1)  # noqa: SIM115
        self._telemetry: TextIO = open(  # noqa: SIM115
            self.out / "telemetry.jsonl", "w", buffering=1
        )
        self.samples: dict[str, list[tuple[float, float, float]]] = defaultdict(list)
        self.times: list[float] = []
        self.solve_ms: dict[int, list[float]] = defaultdict(list)
        self.step_ms: dict[int, list[float]] = defaultdict(list)
        self.exchange_ms: dict[int, list[float]] = defaultdict(list)
        self.late_exchanges: dict[int, int] = defaultdict(int)
        self.track_err_mm: dict[int, list[float]] = defaultdict(list)
        self.iterations: dict[int, list[int]] = defaultdict(list)
        self.failures: dict[int, int] = defaultdict(int)
        self.hard_violations: dict[int, int] = defaultdict(int)
        self.hard_slack: dict[int, int] = defaultdict(int)
        self.filtered: dict[int, int] = defaultdict(int)
        self.brakes: dict[int, int] = defaultdict(int)
        self.yields: dict[int, int] = defaultdict(int)
        self.deadline_misses: dict[int, int] = defaultdict(int)
        self.min_b_hard: dict[int, float] = defaultdict(lambda: math.inf)
        self.centralized_ms: list[float] | None = None
        """The joint solve time of every step of a centrally planned run (None otherwise)."""

    def sample(self, t: float, body: str, x: float, y: float, theta: float) -> None:
        if not self.times or t > self.times[-1]:
            self.times.append(t)
        self.samples[body].append((t, x, y))
        self._csv.writerow([f"{t:.3f}", body, f"{x:.5f}", f"{y:.5f}", f"{theta:.5f}"])

    def event(self, event: RunEvent) -> None:
        """One event of the run, as its ``events.jsonl`` line."""
        self._events.write(json.dumps(_jsonable(to_record(event)), sort_keys=True) + "\n")

    def telemetry(self, msg: Telemetry) -> None:
        """One agent step's telemetry: kept for the summary and written as one JSON line."""
        self.step_stats(
            msg.agent,
            msg.solve_ms,
            msg.step_ms,
            msg.iterations,
            msg.status,
            msg.b_hard,
            safety=msg.safety,
            yielding=msg.yielding,
            fallback=msg.fallback,
        )
        # a running count: the largest seen is the agent's (a lost line loses nothing)
        self.deadline_misses[msg.agent] = max(self.deadline_misses[msg.agent], msg.deadline_misses)
        if msg.status != "halted":
            self.track_err_mm[msg.agent].append(1e3 * msg.track_err)
            self.exchange_ms[msg.agent].append(msg.exchange_ms)
            if msg.late_mvalues or msg.late_plans:  # a halted step plans nothing
                self.late_exchanges[msg.agent] += 1
        # its fields are flat but for the cbf map of floats: no deep copy (dataclasses.asdict
        # copied every value, a third of this method's time for a fleet of 16)
        row = {f.name: getattr(msg, f.name) for f in fields(msg)}
        self._telemetry.write(json.dumps(_jsonable(row), sort_keys=True) + "\n")

    def step_stats(
        self,
        agent: int,
        solve_ms: float,
        step_ms: float,
        iterations: int,
        status: str,
        b_hard: float,
        *,
        safety: str = "",
        yielding: int = 0,
        fallback: str = "",
    ) -> None:
        """Count one agent step (the fields of its :class:`Telemetry`): an NMPC failure when
        ``status`` (or ``fallback``) starts with ``"fallback:"``, a hard violation, a hard slack,
        a filtered or braked command (``safety``), a step yielding to another agent. A step
        ``halted`` by a fleet stop solved nothing: it is left out of the solve-time figures."""
        if status != "halted":
            self.solve_ms[agent].append(solve_ms)
            self.step_ms[agent].append(step_ms)
            self.iterations[agent].append(iterations)
        if status.startswith("fallback:") or fallback.startswith("fallback:"):
            self.failures[agent] += 1
        if status == "hard_violation":
            self.hard_violations[agent] += 1
        elif status == "hard_slack":
            self.hard_slack[agent] += 1
        if safety == "filtered":
            self.filtered[agent] += 1
        elif safety == "brake":
            self.brakes[agent] += 1
        if yielding:
            self.yields[agent] += 1
        self.min_b_hard[agent] = min(self.min_b_hard[agent], b_hard)

    def joint_solve(self, solve_ms: float) -> None:
        """One step's joint P3 solve of a centrally planned run (``summary.json``'s
        ``centralized`` block)."""
        if self.centralized_ms is None:
            self.centralized_ms = []
        self.centralized_ms.append(solve_ms)

    def _path(self, body: str, times: np.ndarray) -> np.ndarray:
        s = np.asarray(self.samples.get(body, []), dtype=float)
        if s.size == 0:
            return np.empty((0, 2))
        return np.c_[np.interp(times, s[:, 0], s[:, 1]), np.interp(times, s[:, 0], s[:, 2])]

    def checkpoint(
        self, scenario: Scenario, final_tasks: Mapping[int, Sequence[Task]]
    ) -> dict[str, Any]:
        """Score the run so far and write ``tasks.json`` and ``summary.json`` (marked
        ``"checkpoint": true``) while it goes on, so a run killed later still has a summary of
        its prefix; returns that summary object."""
        for f in (self._traj, self._events, self._telemetry):
            f.flush()
        return self._score(scenario, final_tasks, checkpoint=True)

    def finish(
        self, scenario: Scenario, final_tasks: Mapping[int, Sequence[Task]]
    ) -> dict[str, Any]:
        """Score the run, write ``tasks.json`` and ``summary.json``, close the files; returns
        the ``summary.json`` object (:attr:`summary` holds it typed)."""
        self._traj.close()
        self._events.close()
        self._telemetry.close()
        return self._score(scenario, final_tasks)

    def _score(
        self,
        scenario: Scenario,
        final_tasks: Mapping[int, Sequence[Task]],
        checkpoint: bool = False,
    ) -> dict[str, Any]:
        times = np.asarray(self.times, dtype=float)
        human_body = scenario.human.body if scenario.human else None
        paths = {a.body: self._path(a.body, times) for a in scenario.agents}
        bodies = dict(paths)
        if human_body:
            bodies[human_body] = self._path(human_body, times)
        tasks: dict[int, tuple[TaskRecord, ...]] = {}
        agents: dict[int, AgentSummary] = {}
        ok = True
        for a in scenario.agents:
            scores = score_tasks(final_tasks.get(a.id, ()), times, paths[a.body], bodies)
            tasks[a.id] = tuple(record_of(s.task, s.robustness, s.satisfied) for s in scores)
            agents[a.id] = self._agent_summary(scenario, a.id, a.body, paths, bodies, scores)
            ok &= self._passed(scenario, agents[a.id])
        self.summary = RunSummary(
            scenario=scenario.name,
            duration=float(times[-1]) if times.size else 0.0,
            agents=agents,
            passed=bool(ok),
            hard_violations=sum(int(a.hard_violations or 0) for a in agents.values()),
            centralized=(
                None
                if self.centralized_ms is None
                else Percentiles.of(percentiles(self.centralized_ms))
            ),
        )
        write_json(
            self.out / "tasks.json",
            {"agents": {str(aid): [r.to_json() for r in rs] for aid, rs in tasks.items()}},
        )
        src = Path(scenario.source) if scenario.source else None
        if (
            src is not None
            and src.is_file()
            and src.resolve() != (self.out / "scenario.toml").resolve()
        ):
            # the run's own copy, for reports
            write_atomic(self.out / "scenario.toml", src.read_bytes())
        summary = self.summary.to_json()
        if checkpoint:
            summary["checkpoint"] = True
        write_json(self.out / "summary.json", summary)
        return summary

    def _agent_summary(
        self,
        scenario: Scenario,
        aid: int,
        body: str,
        paths: Mapping[str, np.ndarray],
        bodies: Mapping[str, np.ndarray],
        scores: Sequence[Any],
    ) -> AgentSummary:
        own = paths[body]
        others = [min_distance(own, paths[b.body]) for b in scenario.agents if b.id != aid]
        human = scenario.human.body if scenario.human else None
        return AgentSummary(
            tasks_met=sum(bool(s.satisfied) for s in scores),
            tasks_total=len(scores),
            min_obstacle_distance=min_obstacle_distance(
                own, [o.center for o in scenario.obstacles]
            ),
            min_agent_distance=min(others, default=math.inf),
            min_human_distance=min_distance(own, bodies[human]) if human else math.inf,
            min_hard_cbf=self.min_b_hard.get(aid, math.inf),
            solve_ms=Percentiles.of(percentiles(self.solve_ms.get(aid, []))),
            step_ms=Percentiles.of(percentiles(self.step_ms.get(aid, []))),
            exchange_ms=Percentiles.of(percentiles(self.exchange_ms.get(aid, []))),
            late_exchanges=self.late_exchanges.get(aid, 0),
            iterations=Percentiles.of(
                percentiles([float(i) for i in self.iterations.get(aid, [])])
            ),
            solver_failures=self.failures.get(aid, 0),
            # every failed solve is answered by a fallback command (agent.py's chain)
            fallbacks=self.failures.get(aid, 0),
            hard_violations=self.hard_violations.get(aid, 0),
            hard_slack_steps=self.hard_slack.get(aid, 0),
            filtered_steps=self.filtered.get(aid, 0),
            brake_steps=self.brakes.get(aid, 0),
            yield_steps=self.yields.get(aid, 0),
            deadline_misses=self.deadline_misses.get(aid, 0),
            track_err_mm=Percentiles.of(percentiles(self.track_err_mm.get(aid, []))),
        )

    @staticmethod
    def _passed(scenario: Scenario, a: AgentSummary) -> bool:
        """Every task met, no hard violation, every safe distance kept."""
        clearance = min((o.clearance for o in scenario.obstacles), default=0.0)
        ok = a.tasks_met == a.tasks_total and a.hard_violations == 0
        ok &= a.min_obstacle_distance >= clearance and a.min_agent_distance >= scenario.agent_safe
        if scenario.human is not None:
            ok &= a.min_human_distance >= scenario.human.safe_distance
        return ok
