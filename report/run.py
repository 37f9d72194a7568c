"""The run a report is about: its artefacts as :mod:`runlog.read` reads them, checked against the
run's scenario, with every task in its Fig. 4 group.

The scenario is given with ``scenario_path`` or, failing that, read from a ``scenario.toml``
copy in the run directory (older runs and runs from other tools have none: then it must be
given). A missing or malformed artefact raises :class:`ReportError` naming the file (and line).
Summaries written before the hard-constraint counts existed get them counted from the
telemetry.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from stlfleet.planner.evaluation import met_time, resampled
from stlfleet.planner.scenario import Scenario
from stlfleet.planner.stl import Trace
from stlfleet.protocol.events import RunEvent
from stlfleet.protocol.records import TaskRecord
from stlfleet.runlog.read import (
    ARTEFACTS,
    AgentTelemetry,
    RunLogError,
    read_events,
    read_scenario,
    read_summary,
    read_tasks,
    read_telemetry,
    read_trajectories,
    telemetry_arrays,
    telemetry_counts,
)
from stlfleet.runlog.summary import RunSummary
from stlfleet.runlog.table import Limits
from stlfleet.runlog.tasks import record_group, task_of

__all__ = ["ReportError", "RunData", "TaskRow", "load_run"]


class ReportError(Exception):
    """An artefact (or the scenario, or the output) that cannot be used; ``file`` names it."""

    def __init__(self, file: str | Path, message: str) -> None:
        self.file = str(file)
        self.message = message
        super().__init__(f"{self.file}: {message}")


@dataclass(frozen=True)
class TaskRow:
    """One record of ``tasks.json`` of agent ``agent``, with the Fig. 4 group it is in."""

    agent: int
    record: TaskRecord
    group: str

    @property
    def op(self) -> str:
        return self.record.kind

    @property
    def predicate(self) -> str:
        return self.record.predicate.type

    @property
    def radius(self) -> float:
        return self.record.predicate.radius

    @property
    def window(self) -> tuple[float, float]:
        return self.record.window

    @property
    def hard(self) -> bool:
        return self.record.hard

    @property
    def origin(self) -> str:
        return self.record.origin

    @property
    def label(self) -> str:
        return self.record.label

    @property
    def uid(self) -> str:
        return self.record.uid

    @property
    def robustness(self) -> float:
        rho = self.record.robustness
        return math.nan if rho is None else rho

    @property
    def satisfied(self) -> bool | None:
        return self.record.satisfied


@dataclass
class RunData:
    run_dir: Path
    scenario: Scenario
    scenario_path: Path
    summary: RunSummary
    tasks: dict[int, list[TaskRow]]
    events: list[RunEvent]
    telemetry: dict[int, AgentTelemetry]
    trajectories: dict[str, np.ndarray]  # body → (n, 4) columns t, x, y, theta
    warnings: list[str] = field(default_factory=list)

    @property
    def agent_ids(self) -> list[int]:
        return [a.id for a in self.scenario.agents]

    @property
    def duration(self) -> float:
        return self.summary.duration

    def met_at(self, row: TaskRow) -> float | None:
        """When the run met the task of ``row`` (mission time, s, :func:`planner.evaluation.
        met_time` on ``trajectories.csv``); None if it did not, or the robot has no samples."""
        body = self.scenario.agent(row.agent).body
        own = self.trajectories.get(body)
        if own is None or len(own) == 0:
            return None
        times = own[:, 0]
        bodies = {b: resampled(p[:, 0], p[:, 1:3], times) for b, p in self.trajectories.items()}
        try:
            trace = Trace(times, own[:, 1:3], bodies)
            return met_time(task_of(row.record), trace, until=self.duration)
        except (KeyError, ValueError):  # a body never tracked, a window the planner refuses
            return None

    @property
    def limits(self) -> Limits:
        """Pole clearance (eq. 38), d_safe (eq. 24) and the human's safe distance (HC3)."""
        s = self.scenario
        clearance = min((o.clearance for o in s.obstacles), default=math.nan)
        return Limits(clearance, s.agent_safe, s.human.safe_distance if s.human else None)


def _scenario_path(run: Path, scenario_path: str | Path | None) -> Path:
    return Path(scenario_path) if scenario_path is not None else run / "scenario.toml"


def load_run(run_dir: str | Path, scenario_path: str | Path | None = None) -> RunData:
    """Read and validate every artefact of ``run_dir`` and the run's scenario."""
    run = Path(run_dir)
    if not run.is_dir():
        raise ReportError(run, "run directory not found")
    missing = [name for name in ARTEFACTS if not (run / name).is_file()]
    if missing:
        raise ReportError(
            run / missing[0],
            f"missing (the run directory lacks {', '.join(missing)}; is it a finished run?)",
        )
    # a run killed halfway (summary.json of a checkpoint): its streams are a prefix, and the
    # last line of one may have been cut
    partial = _checkpoint_time(run / "summary.json")
    lenient = partial is not None
    skipped: list[str] = []
    try:
        summary = read_summary(run / "summary.json")
        records = read_tasks(run / "tasks.json")
        trajectories = read_trajectories(run / "trajectories.csv", lenient=lenient, skipped=skipped)
        events = read_events(run / "events.jsonl", lenient=lenient, skipped=skipped)
        telemetry = telemetry_arrays(
            read_telemetry(run / "telemetry.jsonl", lenient=lenient, skipped=skipped)
        )
        scenario = read_scenario(run, scenario_path)
    except RunLogError as exc:
        raise ReportError(exc.file, exc.message) from exc
    spath = _scenario_path(run, scenario_path)
    known = set(scenario.agent_ids)
    for file, ids in (("summary.json", summary.agents), ("tasks.json", records)):
        extra = sorted(set(ids) - known)
        if extra:
            raise ReportError(
                file,
                f"agent {extra[0]} is not in scenario {scenario.name!r} ({spath}); "
                "is that the scenario of this run?",
            )
    summary = summary.with_counts({aid: telemetry_counts(telemetry.get(aid)) for aid in known})
    human = scenario.human.body if scenario.human else "human"
    tasks = {
        aid: [TaskRow(aid, r, record_group(r, human)) for r in recs]
        for aid, recs in records.items()
    }
    return RunData(
        run_dir=run,
        scenario=scenario,
        scenario_path=spath,
        summary=summary,
        tasks=tasks,
        events=events,
        telemetry=telemetry,
        trajectories=trajectories,
        warnings=_warnings(scenario, spath, summary, trajectories, telemetry)
        + (
            []
            if partial is None
            else [
                f"the run did not finish: summary.json and tasks.json are of its first "
                f"{partial:g} s (a checkpoint), the streams go on to where it was stopped",
                *skipped,
            ]
        ),
    )


def _checkpoint_time(path: Path) -> float | None:
    """The mission time of a checkpoint ``summary.json`` (None: a finished run's, or unreadable:
    :func:`read_summary` then says why)."""
    try:
        obj = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if isinstance(obj, dict) and obj.get("checkpoint") is True:
        duration = obj.get("duration")
        return float(duration) if isinstance(duration, int | float) else 0.0
    return None


def _warnings(
    scenario: Scenario,
    spath: Path,
    summary: RunSummary,
    trajectories: dict[str, np.ndarray],
    telemetry: dict[int, AgentTelemetry],
) -> list[str]:
    out = []
    if summary.scenario != scenario.name:
        out.append(
            f"the run was made with scenario {summary.scenario!r}, the report uses "
            f"{scenario.name!r} ({spath})"
        )
    for a in scenario.agents:
        if a.body not in trajectories:
            out.append(f"trajectories.csv has no samples of {a.body}")
        if a.id not in telemetry:
            out.append(f"telemetry.jsonl has no steps of agent {a.id}")
    return out
