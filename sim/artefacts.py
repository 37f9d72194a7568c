"""Run artefacts on disk, the same for ``stlfleet simulate`` and ``stlfleet run``:

* ``trajectories.csv`` — ``t,body,x,y,theta`` of every body every Δt;
* ``tasks.json`` — every agent's final task list with robustness and whether it was met;
* ``events.jsonl`` — commands, allocations (with the M-values that decided them), priority
  changes, solver fallbacks, one JSON object per line;
* ``telemetry.jsonl`` — every agent step: status, slacks, solve time, δ, M and CBF values;
* ``scenario.toml`` — a copy of the scenario the run used;
* ``summary.json`` — per agent: tasks met, closest approaches, NMPC solve-time percentiles,
  NMPC failures and fallbacks, and how many steps broke a hard CBF, needed a hard slack, had
  their command filtered or replaced by a brake, or yielded in a deadlock; the total of hard
  violations and the overall ``pass`` (False when any step broke a hard CBF).
"""

from __future__ import annotations

import csv
import json
import math
import shutil
from collections import defaultdict
from collections.abc import Mapping, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any, TextIO

import numpy as np
from stlfleet.planner.evaluation import (
    min_distance,
    min_obstacle_distance,
    percentiles,
    score_tasks,
    task_record,
)
from stlfleet.planner.scenario import Scenario
from stlfleet.planner.stl import Task
from stlfleet.protocol.events import RunEvent, to_record
from stlfleet.protocol.messages import Telemetry


def _jsonable(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None if math.isnan(v) else ("inf" if v > 0 else "-inf")
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_jsonable(x) for x in v]
    if isinstance(v, np.generic):
        return _jsonable(v.item())
    return v


class RunRecorder:
    """Collects a run as it happens and writes the artefacts into ``out_dir``."""

    def __init__(self, out_dir: str | Path) -> None:
        self.out = Path(out_dir)
        self.out.mkdir(parents=True, exist_ok=True)
        self._traj: TextIO = open(self.out / "trajectories.csv", "w", newline="")  # noqa: SIM115
        self._csv = csv.writer(self._traj)
        self._csv.writerow(["t", "body", "x", "y", "theta"])
        self._events: TextIO = open(self.out / "events.jsonl", "w")  # noqa: SIM115
        self._telemetry: TextIO = open(self.out / "telemetry.jsonl", "w")  # noqa: SIM115
        self.samples: dict[str, list[tuple[float, float, float]]] = defaultdict(list)
        self.times: list[float] = []
        self.solve_ms: dict[int, list[float]] = defaultdict(list)
        self.step_ms: dict[int, list[float]] = defaultdict(list)
        self.iterations: dict[int, list[int]] = defaultdict(list)
        self.failures: dict[int, int] = defaultdict(int)
        self.hard_violations: dict[int, int] = defaultdict(int)
        self.hard_slack: dict[int, int] = defaultdict(int)
        self.filtered: dict[int, int] = defaultdict(int)
        self.brakes: dict[int, int] = defaultdict(int)
        self.yields: dict[int, int] = defaultdict(int)
        self.min_b_hard: dict[int, float] = defaultdict(lambda: math.inf)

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
        self._telemetry.write(json.dumps(_jsonable(asdict(msg)), sort_keys=True) + "\n")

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
        a filtered or braked command (``safety``), a step yielding to another agent."""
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

    def _path(self, body: str, times: np.ndarray) -> np.ndarray:
        s = np.asarray(self.samples.get(body, []), dtype=float)
        if s.size == 0:
            return np.empty((0, 2))
        return np.c_[np.interp(times, s[:, 0], s[:, 1]), np.interp(times, s[:, 0], s[:, 2])]

    def finish(
        self, scenario: Scenario, final_tasks: Mapping[int, Sequence[Task]]
    ) -> dict[str, Any]:
        """Score the run, write ``tasks.json`` and ``summary.json``, close the files."""
        self._traj.close()
        self._events.close()
        self._telemetry.close()
        times = np.asarray(self.times, dtype=float)
        human_body = scenario.human.body if scenario.human else None
        paths = {a.body: self._path(a.body, times) for a in scenario.agents}
        bodies = dict(paths)
        if human_body:
            bodies[human_body] = self._path(human_body, times)
        obstacle_centres = [o.center for o in scenario.obstacles]
        clearance = min((o.clearance for o in scenario.obstacles), default=0.0)
        tasks_out: dict[str, list[dict[str, Any]]] = {}
        agents_out: dict[str, dict[str, Any]] = {}
        ok = True
        for a in scenario.agents:
            scores = score_tasks(final_tasks.get(a.id, ()), times, paths[a.body], bodies)
            tasks_out[str(a.id)] = [task_record(s.task, s.robustness, s.satisfied) for s in scores]
            others = [
                min_distance(paths[a.body], paths[b.body]) for b in scenario.agents if b.id != a.id
            ]
            d_obs = min_obstacle_distance(paths[a.body], obstacle_centres)
            d_agent = min(others, default=math.inf)
            d_human = min_distance(paths[a.body], bodies[human_body]) if human_body else math.inf
            met = sum(s.satisfied for s in scores)
            agents_out[str(a.id)] = {
                "tasks_met": met,
                "tasks_total": len(scores),
                "min_obstacle_distance": d_obs,
                "min_agent_distance": d_agent,
                "min_human_distance": d_human,
                "min_hard_cbf": self.min_b_hard.get(a.id, math.inf),
                "solve_ms": percentiles(self.solve_ms.get(a.id, [])),
                "step_ms": percentiles(self.step_ms.get(a.id, [])),
                "iterations": percentiles([float(i) for i in self.iterations.get(a.id, [])]),
                "solver_failures": self.failures.get(a.id, 0),
                # every failed solve is answered by a fallback command (agent.py's chain)
                "fallbacks": self.failures.get(a.id, 0),
                "hard_violations": self.hard_violations.get(a.id, 0),
                "hard_slack_steps": self.hard_slack.get(a.id, 0),
                "filtered_steps": self.filtered.get(a.id, 0),
                "brake_steps": self.brakes.get(a.id, 0),
                "yield_steps": self.yields.get(a.id, 0),
            }
            ok &= met == len(scores)
            ok &= self.hard_violations.get(a.id, 0) == 0
            ok &= d_obs >= clearance and d_agent >= scenario.agent_safe
            if scenario.human is not None:
                ok &= d_human >= scenario.human.safe_distance
        summary = {
            "scenario": scenario.name,
            "duration": float(times[-1]) if times.size else 0.0,
            "agents": agents_out,
            "hard_violations": sum(a["hard_violations"] for a in agents_out.values()),
            "pass": bool(ok),
        }
        (self.out / "tasks.json").write_text(json.dumps(_jsonable({"agents": tasks_out}), indent=1))
        src = Path(scenario.source) if scenario.source else None
        if (
            src is not None
            and src.is_file()
            and src.resolve() != (self.out / "scenario.toml").resolve()
        ):
            shutil.copyfile(src, self.out / "scenario.toml")  # the run's own copy, for reports
        (self.out / "summary.json").write_text(json.dumps(_jsonable(summary), indent=1))
        return summary
