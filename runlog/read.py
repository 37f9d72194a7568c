"""Reading a run directory back: every artefact of :mod:`runlog.write` as typed data.

* :func:`read_trajectories` — ``trajectories.csv``: body → (n, 4) array of t, x, y, θ by time;
* :func:`read_tasks` — ``tasks.json``: agent → its :class:`~protocol.records.TaskRecord` s;
* :func:`read_events` — ``events.jsonl``: the :mod:`protocol.events` events, in file order;
* :func:`read_telemetry` — ``telemetry.jsonl``: the :class:`~protocol.messages.Telemetry` of every
  agent step (fields a row lacks, from runs recorded before they existed, take their defaults;
  keys Telemetry does not declare are passed over); :func:`telemetry_arrays` turns them into
  per-agent :class:`AgentTelemetry` arrays;
* :func:`read_summary` — ``summary.json``: the :class:`~runlog.summary.RunSummary`;
* :func:`read_scenario` — the run's scenario (given, or its ``scenario.toml`` copy).

Reading is strict: anything that does not fit raises :class:`RunLogError` naming the file, the
line (of the JSON-lines and CSV files) and the field. ``lenient=True`` (the viewer's replay of a
run killed halfway, whose last line may be cut) skips a bad line instead and notes it in
``skipped``.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import typing
from collections import defaultdict
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from stlfleet.planner.scenario import Scenario, ScenarioError, load_scenario
from stlfleet.protocol.events import RecordError, RunEvent, from_record
from stlfleet.protocol.messages import Telemetry
from stlfleet.protocol.records import (
    TaskRecord,
    json_field,
    json_int,
    json_key_id,
    json_number,
    json_object,
    json_str,
)
from stlfleet.runlog.summary import HARD_COUNTS, RunSummary

__all__ = [
    "ARTEFACTS",
    "AgentTelemetry",
    "RunLogError",
    "read_events",
    "read_scenario",
    "read_summary",
    "read_tasks",
    "read_telemetry",
    "read_trajectories",
    "telemetry_arrays",
    "telemetry_counts",
]

ARTEFACTS = ("summary.json", "tasks.json", "trajectories.csv", "events.jsonl", "telemetry.jsonl")
"""The files of a finished run (``scenario.toml`` besides, when the run copied it)."""

TRAJECTORY_HEADER = ["t", "body", "x", "y", "theta"]


class RunLogError(RecordError):
    """An artefact that cannot be read: ``file`` names it (the path as given), ``line`` the line
    of a JSON-lines or CSV file (None for a whole-file problem), ``message`` what is wrong (with
    the line and the field); ``str()`` is ``"<file>: <message>"``."""

    def __init__(self, file: str | Path, message: str, line: int | None = None) -> None:
        self.file, self.line, self.message = str(file), line, message
        super().__init__(self.file if line is None else f"{self.file} line {line}", message)
        self.args = (f"{self.file}: {message}",)

    def __str__(self) -> str:
        return self.args[0]

    @classmethod
    def of(cls, exc: RecordError, file: str | Path, line: int | None = None) -> RunLogError:
        """The error of a record's :class:`RecordError` (its message after the location)."""
        detail = str(exc).removeprefix(f"{exc.where}: ")
        return cls(file, detail if line is None else f"line {line}: {detail}", line)


# --- files -----------------------------------------------------------------------------------


def _text(path: Path) -> str:
    if not path.is_file():
        raise RunLogError(path, "missing (is this a finished run directory?)")
    try:
        return path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise RunLogError(path, f"cannot read: {exc}") from exc


def _json(path: Path) -> Any:
    try:
        return json.loads(_text(path))
    except json.JSONDecodeError as exc:
        raise RunLogError(
            path.name, f"not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})"
        ) from exc


def _lines(
    path: Path, lenient: bool, skipped: list[str] | None
) -> Iterator[tuple[int, Mapping[str, Any]]]:
    """(line number, object) of every non-blank line of a JSON-lines file."""
    for n, line in enumerate(_text(path).splitlines(), start=1):
        if not line.strip():
            continue
        try:
            obj = json.loads(line)
        except json.JSONDecodeError as exc:
            err = RunLogError(path.name, f"line {n} is not valid JSON ({exc.msg})", n)
            _skip_or_raise(err, lenient, skipped)
            continue
        if not isinstance(obj, dict):
            _skip_or_raise(
                RunLogError(path.name, f"line {n}: expected a JSON object", n), lenient, skipped
            )
            continue
        yield n, obj


def _skip_or_raise(err: RunLogError, lenient: bool, skipped: list[str] | None) -> None:
    if not lenient:
        raise err
    if skipped is not None:
        skipped.append(str(err))


# --- the artefacts ---------------------------------------------------------------------------


def read_summary(path: str | Path) -> RunSummary:
    p = Path(path)
    try:
        return RunSummary.from_json(_json(p), p.name)
    except RunLogError:
        raise
    except RecordError as exc:
        raise RunLogError.of(exc, p.name) from None


def read_tasks(path: str | Path) -> dict[int, tuple[TaskRecord, ...]]:
    """agent id → its task records, in file order."""
    p = Path(path)
    f = p.name
    try:
        agents = json_field(_json(p), "agents", f, "tasks")
        if not isinstance(agents, Mapping):
            raise RecordError(f, "agents: expected an object keyed by agent id")
        out = {}
        for aid, recs in agents.items():
            if not isinstance(recs, list):
                raise RecordError(f, f"agents.{aid}: expected a list of task records")
            out[json_key_id(aid, f, f"agents.{aid}")] = tuple(
                TaskRecord.from_json(r, f, f"agents.{aid}[{k}]") for k, r in enumerate(recs)
            )
        return out
    except RunLogError:
        raise
    except RecordError as exc:
        raise RunLogError.of(exc, f) from None


def read_events(
    path: str | Path, *, lenient: bool = False, skipped: list[str] | None = None
) -> list[RunEvent]:
    """Every event of ``events.jsonl`` in file order (``where`` of a bad one:
    ``events.jsonl line N``)."""
    return _records(Path(path), from_record, lenient, skipped)


_R = TypeVar("_R")


def _records(
    p: Path,
    parse: Callable[[Mapping[str, Any], str], _R],
    lenient: bool,
    skipped: list[str] | None,
) -> list[_R]:
    """``parse(object, where)`` of every line of a JSON-lines file, in file order."""
    out = []
    for n, obj in _lines(p, lenient, skipped):
        try:
            out.append(parse(obj, f"{p.name} line {n}"))
        except RecordError as exc:
            _skip_or_raise(RunLogError.of(exc, p.name, n), lenient, skipped)
    return out


_TELEMETRY_HINTS = typing.get_type_hints(Telemetry)
_TELEMETRY_REQUIRED = frozenset(
    f.name
    for f in fields(Telemetry)
    if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
)


def _telemetry_value(hint: Any, value: Any, where: str, name: str) -> Any:
    if hint is float:
        return json_number(value, where, name)
    if hint is int:
        return json_int(value, where, name)
    if hint is str:
        return "" if value is None else json_str(value, where, name)
    cbf = json_object(value, where, name)  # dict[str, float]: task uid → CBF value
    return {str(k): json_number(v, where, f"{name}.{k}") for k, v in cbf.items()}


def telemetry_of(row: Mapping[str, Any], where: str) -> Telemetry:
    """The :class:`Telemetry` of one ``telemetry.jsonl`` object; :class:`RecordError` naming
    ``where`` and the field."""
    for name in sorted(_TELEMETRY_REQUIRED):
        json_field(row, name, where, "telemetry")
    kwargs = {
        name: _telemetry_value(_TELEMETRY_HINTS[name], row[name], where, name)
        for name in _TELEMETRY_HINTS
        if name in row and not (name == "yielding" and row[name] is None)
    }
    return Telemetry(**kwargs)


def read_telemetry(
    path: str | Path, *, lenient: bool = False, skipped: list[str] | None = None
) -> list[Telemetry]:
    """Every agent step of ``telemetry.jsonl``, in file order."""
    return _records(Path(path), telemetry_of, lenient, skipped)


def read_trajectories(
    path: str | Path, *, lenient: bool = False, skipped: list[str] | None = None
) -> dict[str, np.ndarray]:
    """body → (n, 4) array of t, x, y, theta sorted by t (stable)."""
    p = Path(path)
    f = p.name
    reader = csv.reader(_text(p).splitlines())
    header = next(reader, None)
    if header != TRAJECTORY_HEADER:
        raise RunLogError(f, f"line 1: expected the header t,body,x,y,theta, got {header!r}", 1)
    rows: dict[str, list[tuple[float, float, float, float]]] = defaultdict(list)
    for n, row in enumerate(reader, start=2):
        if not row:
            continue
        try:
            if len(row) != 5:
                raise ValueError(f"expected 5 fields, got {len(row)}")
            t, x, y, theta = float(row[0]), float(row[2]), float(row[3]), float(row[4])
        except ValueError as exc:
            msg = str(exc) if len(row) != 5 else f"t, x, y, theta must be numbers, got {row!r}"
            _skip_or_raise(RunLogError(f, f"line {n}: {msg}", n), lenient, skipped)
            continue
        rows[row[1]].append((t, x, y, theta))
    if not rows and not lenient:
        raise RunLogError(f, "no samples")
    out = {}
    for body, samples in rows.items():
        a = np.asarray(samples, dtype=float)
        out[body] = a[np.argsort(a[:, 0], kind="stable")]
    return out


def read_scenario(run_dir: str | Path, scenario_path: str | Path | None = None) -> Scenario:
    """The run's scenario: ``scenario_path``, else ``scenario.toml`` in the run directory."""
    if scenario_path is not None:
        path = Path(scenario_path)
        if not path.is_file():
            raise RunLogError(path, "scenario file not found")
    else:
        path = Path(run_dir) / "scenario.toml"
        if not path.is_file():
            raise RunLogError(
                run_dir,
                "no scenario for this run: the run directory holds no scenario.toml. Give the "
                "run its scenario with --scenario FILE (e.g. scenarios/vineyard.toml), or copy "
                "it into the run directory as scenario.toml",
            )
    try:
        return load_scenario(path)
    except ScenarioError as exc:
        raise RunLogError(path, f"bad scenario: {exc}") from exc


# --- telemetry as arrays -----------------------------------------------------------------------


@dataclass
class AgentTelemetry:
    """One agent's telemetry as arrays over its steps, by time; ``cbf`` values are NaN where a
    step has none. ``violation`` and ``safety`` are "" and ``yielding`` 0 on steps (or in runs)
    without them."""

    t: np.ndarray
    solve_ms: np.ndarray
    step_ms: np.ndarray
    priority: np.ndarray
    b_hard: np.ndarray
    status: list[str]
    cbf: dict[str, np.ndarray]
    violation: list[str] = field(default_factory=list)
    safety: list[str] = field(default_factory=list)
    yielding: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))


def telemetry_arrays(steps: list[Telemetry]) -> dict[int, AgentTelemetry]:
    """agent → its steps of ``steps`` as :class:`AgentTelemetry`, sorted by time (stable)."""
    by_agent: dict[int, list[Telemetry]] = defaultdict(list)
    for s in steps:
        by_agent[s.agent].append(s)
    out = {}
    for aid, rows in by_agent.items():
        rows.sort(key=lambda s: s.t)

        def col(get: Callable[[Telemetry], Any], rows: list[Telemetry] = rows) -> np.ndarray:
            return np.asarray([get(s) for s in rows], dtype=float)

        keys = sorted({k for s in rows for k in s.cbf})
        out[aid] = AgentTelemetry(
            t=col(lambda s: s.t),
            solve_ms=col(lambda s: s.solve_ms),
            step_ms=col(lambda s: s.step_ms),
            priority=col(lambda s: s.priority),
            b_hard=col(lambda s: s.b_hard),
            status=[s.status for s in rows],
            cbf={k: col(lambda s, k=k: s.cbf.get(k, math.nan)) for k in keys},
            violation=[s.violation for s in rows],
            safety=[s.safety for s in rows],
            yielding=np.asarray([s.yielding for s in rows], dtype=int),
        )
    return out


def telemetry_counts(tel: AgentTelemetry | None) -> dict[str, int]:
    """The :data:`~runlog.summary.HARD_COUNTS` of one agent counted from its telemetry steps."""
    if tel is None:
        return dict.fromkeys(HARD_COUNTS, 0)
    return {
        "hard_violations": sum(s == "hard_violation" for s in tel.status),
        "hard_slack_steps": sum(s == "hard_slack" for s in tel.status),
        "filtered_steps": sum(s == "filtered" for s in tel.safety),
        "brake_steps": sum(s == "brake" for s in tel.safety),
        "yield_steps": int(np.count_nonzero(tel.yielding)),
    }
