"""Reading a finished run's artefacts and writing ``report.md`` with its plots.

A run directory (``stlfleet simulate`` / ``stlfleet run``, see :mod:`sim.artefacts`) holds
``trajectories.csv``, ``tasks.json``, ``events.jsonl``, ``telemetry.jsonl`` and ``summary.json``;
the scenario is given with ``scenario_path`` or, failing that, read from a ``scenario.toml`` copy in
the run directory (older runs and runs from other tools have none: then it must be given).
Every artefact is validated while it is read; a missing or malformed one raises
:class:`ReportError` naming the file (and line), before anything is written. The report directory
(``DIR/report`` unless ``out`` says otherwise) is rendered in a temporary directory first and its
files are moved into place only when all of them are complete.

Task groups follow Fig. 4 of the paper: (a) the original soft tasks of the scenario, (b) soft
tasks from human commands, (c) the hard pole-avoidance tasks (eq. 38, shown as the minimum over
the poles per agent), (d) the hard agent- and human-avoidance tasks. They are classified from
``tasks.json`` (origin: ``"scenario"`` or the command text; the hard flag; the predicate body) and
matched to the CBF values of ``telemetry.jsonl`` by task uid. The safe-tunnel tasks (eq. 24) are
not in the telemetry (only in the per-step ``b_hard``, the minimum over all hard tasks), so the
agent-avoidance curves are ‖p_i − p_j‖ − d_safe against every higher-priority agent j at each
time, computed from the recorded trajectories and the priorities δ of the telemetry.

The hard constraints are reported per agent from the telemetry's step status (``hard_violation``:
the measured state broke a hard CBF, with the reason; ``hard_slack``: P3 needed a hard slack),
its safety layer (``filtered``, ``brake``) and ``yielding``, and from the ``safety_brake``,
``deadlock`` and ``dropped_slots`` events. Runs recorded before these fields existed load with
no violations, slacks, filtered or braked steps.
"""

from __future__ import annotations

import csv
import json
import math
import os
import re
import shutil
from collections import defaultdict
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from stlfleet.planner.scenario import Scenario, ScenarioError, load_scenario

ARTEFACTS = ("summary.json", "tasks.json", "trajectories.csv", "events.jsonl", "telemetry.jsonl")

ORIGINAL_SOFT = "original soft"
HUMAN_SOFT = "human soft"
OBSTACLE_HARD = "obstacle hard"
AVOID_HARD = "agent/human hard"
GROUPS = (ORIGINAL_SOFT, HUMAN_SOFT, OBSTACLE_HARD, AVOID_HARD)

PLOT_FILES = ("trajectories.png", "cbf.png", "solve_times.png")

HARD_COUNTS = (
    "hard_violations",
    "hard_slack_steps",
    "filtered_steps",
    "brake_steps",
    "yield_steps",
)
"""Per-agent step counts of ``summary.json`` about the hard constraints (0 in older runs)."""

FIRST_VIOLATIONS = 10
"""How many hard-violation episodes (and brakes, deadlocks) the report lists, earliest first."""


class ReportError(Exception):
    """An artefact (or the scenario, or the output) that cannot be used; ``file`` names it."""

    def __init__(self, file: str | Path, message: str) -> None:
        self.file = str(file)
        self.message = message
        super().__init__(f"{self.file}: {message}")


# --- the run, as read from disk --------------------------------------------------------------


@dataclass(frozen=True)
class TaskRow:
    """One record of ``tasks.json`` with the group it is plotted in."""

    agent: int
    op: str
    predicate: str
    center: tuple[float, float]
    radius: float
    body: str | None
    window: tuple[float, float]
    hard: bool
    origin: str
    label: str
    uid: str
    robustness: float
    satisfied: bool | None
    group: str


@dataclass
class AgentTelemetry:
    """One agent's telemetry as arrays over its steps; ``cbf`` values are NaN where absent.
    ``violation`` and ``safety`` are "" and ``yielding`` 0 on steps (or in runs) without them."""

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


@dataclass
class RunData:
    run_dir: Path
    scenario: Scenario
    scenario_path: Path
    summary: dict[str, Any]
    tasks: dict[int, list[TaskRow]]
    events: list[dict[str, Any]]
    telemetry: dict[int, AgentTelemetry]
    trajectories: dict[str, np.ndarray]  # body → (n, 3) columns t, x, y
    warnings: list[str] = field(default_factory=list)

    @property
    def agent_ids(self) -> list[int]:
        return [a.id for a in self.scenario.agents]

    @property
    def duration(self) -> float:
        return float(self.summary["duration"])


@dataclass(frozen=True)
class CbfLine:
    """One curve of the CBF figure: ``values`` at mission times ``t`` (NaN = not engaged)."""

    group: str
    agent: int
    label: str
    t: np.ndarray
    values: np.ndarray
    style: str = "-"


@dataclass(frozen=True)
class ReportResult:
    out_dir: Path
    report_md: Path
    plots: dict[str, Path]
    markdown: str
    passed: bool


# --- small validated readers -----------------------------------------------------------------


def _num(v: Any, where: str, file: str) -> float:
    """A number of the artefacts: int/float, or the "inf"/"-inf" strings and null (NaN) that
    :mod:`sim.artefacts` writes for non-finite values."""
    if isinstance(v, bool):
        raise ReportError(file, f"{where}: expected a number, got {v!r}")
    if isinstance(v, int | float):
        return float(v)
    if v is None:
        return math.nan
    if isinstance(v, str) and v in ("inf", "-inf", "nan"):
        return float(v)
    raise ReportError(file, f"{where}: expected a number, got {v!r}")


def _get(obj: Mapping[str, Any], key: str, where: str, file: str) -> Any:
    if not isinstance(obj, Mapping):
        raise ReportError(file, f"{where}: expected an object, got {type(obj).__name__}")
    if key not in obj:
        raise ReportError(file, f"{where}: missing field {key!r}")
    return obj[key]


def _read_text(path: Path) -> str:
    if not path.is_file():
        raise ReportError(path, "missing (is this a finished run directory?)")
    try:
        return path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ReportError(path, f"cannot read: {exc}") from exc


def _read_json(path: Path) -> Any:
    text = _read_text(path)
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise ReportError(
            path, f"not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})"
        ) from exc


def _read_jsonl(path: Path) -> list[tuple[int, dict[str, Any]]]:
    out = []
    for n, line in enumerate(_read_text(path).splitlines(), start=1):
        if not line.strip():
            continue
        try:
            obj = json.loads(line)
        except json.JSONDecodeError as exc:
            raise ReportError(path, f"line {n} is not valid JSON ({exc.msg})") from exc
        if not isinstance(obj, dict):
            raise ReportError(path, f"line {n}: expected a JSON object")
        out.append((n, obj))
    return out


def _read_summary(path: Path) -> dict[str, Any]:
    f = path.name
    s = _read_json(path)
    if not isinstance(s, dict):
        raise ReportError(f, "expected a JSON object")
    total = s.get("hard_violations")
    out: dict[str, Any] = {
        "scenario": str(_get(s, "scenario", "<root>", f)),
        "duration": _num(_get(s, "duration", "<root>", f), "duration", f),
        "pass": _get(s, "pass", "<root>", f),
        "hard_violations": None if total is None else int(_num(total, "hard_violations", f)),
    }
    if not isinstance(out["pass"], bool):
        raise ReportError(f, f"pass: expected true or false, got {out['pass']!r}")
    agents = _get(s, "agents", "<root>", f)
    if not isinstance(agents, dict):
        raise ReportError(f, "agents: expected an object keyed by agent id")
    out["agents"] = {}
    for aid, a in agents.items():
        w = f"agents.{aid}"
        rec: dict[str, Any] = {}
        for key in (
            "tasks_met",
            "tasks_total",
            "min_obstacle_distance",
            "min_agent_distance",
            "min_human_distance",
            "fallbacks",
        ):
            rec[key] = _num(_get(a, key, w, f), f"{w}.{key}", f)
        for key in ("min_hard_cbf", "solver_failures"):
            rec[key] = _num(a.get(key), f"{w}.{key}", f) if isinstance(a, dict) else math.nan
        for key in HARD_COUNTS:  # None: an older summary, counted from the telemetry instead
            v = a.get(key) if isinstance(a, dict) else None
            rec[key] = None if v is None else int(_num(v, f"{w}.{key}", f))
        for key in ("solve_ms", "step_ms", "iterations"):
            pct = _get(a, key, w, f) if key == "solve_ms" else a.get(key, {})
            if not isinstance(pct, dict):
                raise ReportError(f, f"{w}.{key}: expected an object of percentiles")
            rec[key] = {
                p: _num(pct.get(p), f"{w}.{key}.{p}", f) for p in ("p50", "p90", "p99", "max")
            }
        out["agents"][_agent_id(aid, w, f)] = rec
    return out


def _agent_id(v: Any, where: str, file: str) -> int:
    try:
        return int(v)
    except (TypeError, ValueError):
        raise ReportError(file, f"{where}: agent id {v!r} is not an integer") from None


def _read_trajectories(path: Path) -> dict[str, np.ndarray]:
    f = path.name
    rows: dict[str, list[tuple[float, float, float]]] = defaultdict(list)
    reader = csv.reader(_read_text(path).splitlines())
    header = next(reader, None)
    if header != ["t", "body", "x", "y", "theta"]:
        raise ReportError(f, f"line 1: expected the header t,body,x,y,theta, got {header!r}")
    for n, row in enumerate(reader, start=2):
        if not row:
            continue
        if len(row) != 5:
            raise ReportError(f, f"line {n}: expected 5 fields, got {len(row)}")
        try:
            t, x, y = float(row[0]), float(row[2]), float(row[3])
        except ValueError:
            raise ReportError(f, f"line {n}: t, x, y must be numbers, got {row!r}") from None
        rows[row[1]].append((t, x, y))
    if not rows:
        raise ReportError(f, "no samples")
    out = {}
    for body, samples in rows.items():
        a = np.asarray(samples, dtype=float)
        out[body] = a[np.argsort(a[:, 0], kind="stable")]
    return out


def _read_tasks(path: Path) -> dict[int, list[dict[str, Any]]]:
    f = path.name
    d = _read_json(path)
    agents = _get(d, "agents", "<root>", f)
    if not isinstance(agents, dict):
        raise ReportError(f, "agents: expected an object keyed by agent id")
    out: dict[int, list[dict[str, Any]]] = {}
    for aid, recs in agents.items():
        if not isinstance(recs, list):
            raise ReportError(f, f"agents.{aid}: expected a list of task records")
        parsed = []
        for k, r in enumerate(recs):
            w = f"agents.{aid}[{k}]"
            op = _get(r, "kind", w, f)
            if op not in ("F", "G"):
                raise ReportError(f, f"{w}.kind: expected 'F' or 'G', got {op!r}")
            pred = _get(r, "predicate", w, f)
            ptype = _get(pred, "type", f"{w}.predicate", f)
            if ptype not in ("reach", "avoid"):
                raise ReportError(f, f"{w}.predicate.type: expected reach/avoid, got {ptype!r}")
            centre = _get(pred, "center", f"{w}.predicate", f)
            if not (isinstance(centre, list) and len(centre) == 2):
                raise ReportError(f, f"{w}.predicate.center: expected [x, y], got {centre!r}")
            window = _get(r, "window", w, f)
            if not (isinstance(window, list) and len(window) == 2):
                raise ReportError(f, f"{w}.window: expected [a, b], got {window!r}")
            hard = _get(r, "hard", w, f)
            if not isinstance(hard, bool):
                raise ReportError(f, f"{w}.hard: expected true or false, got {hard!r}")
            sat = r.get("satisfied")
            if sat is not None and not isinstance(sat, bool):
                raise ReportError(f, f"{w}.satisfied: expected true, false or null, got {sat!r}")
            body = pred.get("body")
            parsed.append(
                {
                    "op": op,
                    "predicate": ptype,
                    "center": (
                        _num(centre[0], f"{w}.predicate.center", f),
                        _num(centre[1], f"{w}.predicate.center", f),
                    ),
                    "radius": _num(
                        _get(pred, "radius", f"{w}.predicate", f), f"{w}.predicate.radius", f
                    ),
                    "body": str(body) if body is not None else None,
                    "window": (
                        _num(window[0], f"{w}.window", f),
                        _num(window[1], f"{w}.window", f),
                    ),
                    "hard": hard,
                    "origin": str(r.get("origin") or ""),
                    "label": str(r.get("label") or ""),
                    "uid": str(r.get("uid") or ""),
                    "robustness": _num(r.get("robustness"), f"{w}.robustness", f),
                    "satisfied": sat,
                }
            )
        out[_agent_id(aid, f"agents.{aid}", f)] = parsed
    return out


def _read_events(path: Path) -> list[dict[str, Any]]:
    f = path.name
    out = []
    for n, e in _read_jsonl(path):
        kind = e.get("kind")
        if not isinstance(kind, str):
            raise ReportError(f, f"line {n}: missing or bad field 'kind'")
        e = dict(e)
        e["t"] = _num(_get(e, "t", f"line {n}", f), f"line {n}: t", f)
        if "agent" in e:
            e["agent"] = _agent_id(e["agent"], f"line {n}: agent", f)
        if kind == "allocation":
            for key, typ in (("bids", dict), ("terms", dict), ("winners", list)):
                if not isinstance(e.get(key), typ):
                    raise ReportError(f, f"line {n}: allocation field {key!r} missing or bad")
            e["bids"] = {
                _agent_id(k, f"line {n}: bids", f): _num(v, f"line {n}: bids.{k}", f)
                for k, v in e["bids"].items()
            }
            terms = {}
            for k, v in e["terms"].items():
                if not isinstance(v, dict):
                    raise ReportError(f, f"line {n}: terms.{k}: expected an object")
                terms[_agent_id(k, f"line {n}: terms", f)] = {
                    tk: _num(tv, f"line {n}: terms.{k}.{tk}", f) for tk, tv in v.items()
                }
            e["terms"] = terms
            e["winners"] = [_agent_id(w, f"line {n}: winners", f) for w in e["winners"]]
        if kind == "priority":
            order = e.get("order")
            if not isinstance(order, list):
                raise ReportError(f, f"line {n}: priority field 'order' missing or bad")
            e["order"] = [_agent_id(a, f"line {n}: order", f) for a in order]
        e["_line"] = n
        out.append(e)
    return out


def _read_telemetry(path: Path) -> dict[int, AgentTelemetry]:
    f = path.name
    cols: dict[int, dict[str, list[Any]]] = defaultdict(lambda: defaultdict(list))
    cbf_rows: dict[int, list[dict[str, float]]] = defaultdict(list)
    for n, m in _read_jsonl(path):
        w = f"line {n}"
        aid = _agent_id(_get(m, "agent", w, f), f"{w}: agent", f)
        c = cols[aid]
        c["t"].append(_num(_get(m, "t", w, f), f"{w}: t", f))
        c["solve_ms"].append(_num(_get(m, "solve_ms", w, f), f"{w}: solve_ms", f))
        c["step_ms"].append(_num(m.get("step_ms"), f"{w}: step_ms", f))
        c["priority"].append(_num(_get(m, "priority", w, f), f"{w}: priority", f))
        c["b_hard"].append(_num(m.get("b_hard"), f"{w}: b_hard", f))
        status = _get(m, "status", w, f)
        if not isinstance(status, str):
            raise ReportError(f, f"{w}: status: expected a string, got {status!r}")
        c["status"].append(status)
        cbf = _get(m, "cbf", w, f)
        if not isinstance(cbf, dict):
            raise ReportError(f, f"{w}: cbf: expected an object of task uid → value")
        cbf_rows[aid].append({str(k): _num(v, f"{w}: cbf.{k}", f) for k, v in cbf.items()})
        for key in ("violation", "safety"):
            text = m.get(key) or ""
            if not isinstance(text, str):
                raise ReportError(f, f"{w}: {key}: expected a string, got {text!r}")
            c[key].append(text)
        yielding = m.get("yielding") or 0
        if isinstance(yielding, bool) or not isinstance(yielding, int):
            raise ReportError(f, f"{w}: yielding: expected an agent id, got {yielding!r}")
        c["yielding"].append(yielding)
    out = {}
    for aid, c in cols.items():
        order = np.argsort(np.asarray(c["t"]), kind="stable")
        rows = [cbf_rows[aid][i] for i in order]
        keys = sorted({k for r in rows for k in r})
        cbf = {k: np.array([r.get(k, math.nan) for r in rows], dtype=float) for k in keys}
        out[aid] = AgentTelemetry(
            t=np.asarray(c["t"], dtype=float)[order],
            solve_ms=np.asarray(c["solve_ms"], dtype=float)[order],
            step_ms=np.asarray(c["step_ms"], dtype=float)[order],
            priority=np.asarray(c["priority"], dtype=float)[order],
            b_hard=np.asarray(c["b_hard"], dtype=float)[order],
            status=[c["status"][i] for i in order],
            cbf=cbf,
            violation=[c["violation"][i] for i in order],
            safety=[c["safety"][i] for i in order],
            yielding=np.asarray(c["yielding"], dtype=int)[order],
        )
    return out


def telemetry_counts(tel: AgentTelemetry | None) -> dict[str, int]:
    """The :data:`HARD_COUNTS` of one agent counted from its telemetry steps."""
    if tel is None:
        return dict.fromkeys(HARD_COUNTS, 0)
    return {
        "hard_violations": sum(s == "hard_violation" for s in tel.status),
        "hard_slack_steps": sum(s == "hard_slack" for s in tel.status),
        "filtered_steps": sum(s == "filtered" for s in tel.safety),
        "brake_steps": sum(s == "brake" for s in tel.safety),
        "yield_steps": int(np.count_nonzero(tel.yielding)),
    }


def resolve_scenario(run_dir: Path, scenario_path: str | Path | None) -> tuple[Scenario, Path]:
    """The run's scenario: ``scenario_path``, else ``scenario.toml`` in the run directory."""
    if scenario_path is not None:
        path = Path(scenario_path)
        if not path.is_file():
            raise ReportError(path, "scenario file not found")
    else:
        path = run_dir / "scenario.toml"
        if not path.is_file():
            raise ReportError(
                run_dir,
                "no scenario for this run: the run directory holds no scenario.toml. Give the "
                "run its scenario with --scenario FILE (e.g. scenarios/vineyard.toml), or copy "
                "it into the run directory as scenario.toml",
            )
    try:
        return load_scenario(path), path
    except ScenarioError as exc:
        raise ReportError(path, f"bad scenario: {exc}") from exc


def _classify(rec: Mapping[str, Any], scenario: Scenario) -> str:
    obstacle_names = {o.name for o in scenario.obstacles}
    if rec["hard"]:
        is_obstacle = rec["uid"].startswith("obstacle:") or (
            not rec["uid"]
            and rec["origin"] == "scenario"
            and rec["body"] is None
            and rec["predicate"] == "avoid"
            and rec["label"] in obstacle_names
        )
        return OBSTACLE_HARD if is_obstacle else AVOID_HARD
    return ORIGINAL_SOFT if rec["origin"] == "scenario" else HUMAN_SOFT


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
    summary = _read_summary(run / "summary.json")
    raw_tasks = _read_tasks(run / "tasks.json")
    trajectories = _read_trajectories(run / "trajectories.csv")
    events = _read_events(run / "events.jsonl")
    telemetry = _read_telemetry(run / "telemetry.jsonl")
    scenario, spath = resolve_scenario(run, scenario_path)

    known = set(scenario.agent_ids)
    for file, ids in (("summary.json", summary["agents"]), ("tasks.json", raw_tasks)):
        extra = sorted(set(ids) - known)
        if extra:
            raise ReportError(
                file,
                f"agent {extra[0]} is not in scenario {scenario.name!r} ({spath}); "
                "is that the scenario of this run?",
            )
    warnings = []
    if summary["scenario"] != scenario.name:
        warnings.append(
            f"the run was made with scenario {summary['scenario']!r}, the report uses "
            f"{scenario.name!r} ({spath})"
        )
    for a in scenario.agents:
        if a.body not in trajectories:
            warnings.append(f"trajectories.csv has no samples of {a.body}")
        if a.id not in telemetry:
            warnings.append(f"telemetry.jsonl has no steps of agent {a.id}")
    for aid, a in summary["agents"].items():
        counted = telemetry_counts(telemetry.get(aid))
        for key in HARD_COUNTS:
            if a[key] is None:
                a[key] = counted[key]
    if summary["hard_violations"] is None:
        summary["hard_violations"] = sum(a["hard_violations"] for a in summary["agents"].values())
    tasks = {
        aid: [TaskRow(agent=aid, group=_classify(r, scenario), **r) for r in recs]
        for aid, recs in raw_tasks.items()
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
        warnings=warnings,
    )


# --- derived data ----------------------------------------------------------------------------


def fmt_window(window: Sequence[float]) -> str:
    return f"[{window[0]:g}, {window[1]:g}]"


def task_title(row: TaskRow) -> str:
    return f"{row.op} {row.label or row.predicate} {fmt_window(row.window)}"


_SCENARIO_UID = re.compile(r"^a(\d+):s(\d+)$")
_COMMAND_UID = re.compile(r"^(.+):([sh]):(\d+)$")


def command_texts(run: RunData) -> dict[str, str]:
    """command id → text, from ``command_sent`` and ``command`` events."""
    out: dict[str, str] = {}
    for e in run.events:
        if e["kind"] in ("command_sent", "command") and "command_id" in e and "text" in e:
            out.setdefault(str(e["command_id"]), str(e["text"]))
    return out


def _match_cbf_key(
    run: RunData, aid: int, key: str, commands: Mapping[str, str]
) -> tuple[str, str]:
    """(group, label) of one telemetry CBF key of agent ``aid``: by task uid in ``tasks.json``,
    else (runs written before task records carried uids) by the uid's form."""
    rows = run.tasks.get(aid, [])
    for r in rows:
        if r.uid and r.uid == key:
            return r.group, "human (HC3)" if key == "human:avoid" else task_title(r)
    obstacle_names = {o.name for o in run.scenario.obstacles}
    if key.startswith("obstacle:") or key in obstacle_names:
        return OBSTACLE_HARD, key.removeprefix("obstacle:")
    if key == "human:avoid":
        return AVOID_HARD, "human (HC3)"
    m = _SCENARIO_UID.match(key)
    spec = next((a for a in run.scenario.agents if a.id == aid), None)
    if m and int(m.group(1)) == aid and spec is not None and int(m.group(2)) < len(spec.tasks):
        k = int(m.group(2))
        task = spec.tasks[k]
        if task.hard:
            return AVOID_HARD, f"{task.op} {task.label} {fmt_window((task.a, task.b))}"
        # the k-th scenario task is the n-th soft one of tasks.json (its window may be shifted)
        own = [r for r in rows if r.group == ORIGINAL_SOFT]
        n = sum(1 for t in spec.tasks[:k] if not t.hard)
        if n < len(own):
            return ORIGINAL_SOFT, task_title(own[n])
        return ORIGINAL_SOFT, f"{task.op} {task.label} {fmt_window((task.a, task.b))}"
    m = _COMMAND_UID.match(key)
    if m:
        hard, k = m.group(2) == "h", int(m.group(3))
        text = commands.get(m.group(1))
        group = AVOID_HARD if hard else HUMAN_SOFT
        if text is not None:
            same = [r for r in rows if r.origin == text and r.hard == hard]
            if k < len(same):
                return group, task_title(same[k])
            return group, f"{text} #{k}"
        return group, key
    for r in rows:  # the CBF key falls back to the label when a task has no uid
        if not r.uid and r.label == key:
            return r.group, task_title(r)
    return AVOID_HARD, key


def common_times(run: RunData) -> np.ndarray:
    bodies = [a.body for a in run.scenario.agents if a.body in run.trajectories]
    if not bodies:
        return np.empty(0)
    return run.trajectories[bodies[0]][:, 0]


def body_path(run: RunData, body: str, times: np.ndarray) -> np.ndarray | None:
    s = run.trajectories.get(body)
    if s is None or s.size == 0:
        return None
    return np.c_[np.interp(times, s[:, 0], s[:, 1]), np.interp(times, s[:, 0], s[:, 2])]


def _step_values(t_src: np.ndarray, v_src: np.ndarray, times: np.ndarray) -> np.ndarray:
    """The latest value of a stepwise signal at ``times`` (the first before it starts)."""
    if t_src.size == 0:
        return np.full(times.shape, math.nan)
    i = np.clip(np.searchsorted(t_src, times + 1e-9, side="right") - 1, 0, t_src.size - 1)
    return v_src[i]


def cbf_lines(run: RunData) -> dict[str, list[CbfLine]]:
    """The curves of the CBF figure, by group (Fig. 4 a, b, d, e)."""
    out: dict[str, list[CbfLine]] = {g: [] for g in GROUPS}
    commands = command_texts(run)
    for aid in run.agent_ids:
        tel = run.telemetry.get(aid)
        if tel is None:
            continue
        obstacle_keys = []
        for key in sorted(tel.cbf):
            group, label = _match_cbf_key(run, aid, key, commands)
            if group == OBSTACLE_HARD:
                obstacle_keys.append(key)
                continue
            style = "--" if key == "human:avoid" else "-." if group == AVOID_HARD else "-"
            out[group].append(CbfLine(group, aid, label, tel.t, tel.cbf[key], style))
        if obstacle_keys:
            stack = np.vstack([tel.cbf[k] for k in obstacle_keys])
            with np.errstate(all="ignore"):
                finite_any = np.any(np.isfinite(stack), axis=0)
                mins = np.where(
                    finite_any,
                    np.nanmin(np.where(np.isfinite(stack), stack, np.inf), axis=0),
                    np.nan,
                )
            out[OBSTACLE_HARD].append(
                CbfLine(OBSTACLE_HARD, aid, f"min over {len(obstacle_keys)} poles", tel.t, mins)
            )
    out[AVOID_HARD].extend(agent_avoidance_lines(run))
    for g in (ORIGINAL_SOFT, HUMAN_SOFT):
        out[g].sort(key=lambda line: (line.agent, _first_time(line)))
    out[AVOID_HARD].sort(key=lambda line: (line.agent, line.style))
    return out


def _first_time(line: CbfLine) -> float:
    ok = np.isfinite(line.values)
    return float(line.t[ok][0]) if ok.any() else math.inf


def agent_avoidance_lines(run: RunData) -> list[CbfLine]:
    """‖p_i − p_j‖ − d_safe to the nearest higher-priority agent j (δ_j < δ_i) at each time, per
    agent; NaN while agent i has the highest priority (it avoids nobody, Fig. 4e)."""
    times = common_times(run)
    if times.size == 0:
        return []
    paths = {a.id: body_path(run, a.body, times) for a in run.scenario.agents}
    prio = {aid: _step_values(tel.t, tel.priority, times) for aid, tel in run.telemetry.items()}
    lines = []
    for i in run.agent_ids:
        if paths.get(i) is None or i not in prio:
            continue
        best = np.full(times.shape, np.inf)
        for j in run.agent_ids:
            if j == i or paths.get(j) is None or j not in prio:
                continue
            d = np.linalg.norm(paths[i] - paths[j], axis=1) - run.scenario.agent_safe
            best = np.where(prio[j] < prio[i], np.minimum(best, d), best)
        vals = np.where(np.isfinite(best), best, np.nan)
        lines.append(CbfLine(AVOID_HARD, i, "vs higher-priority agents", times, vals))
    return lines


@dataclass(frozen=True)
class Allocation:
    command_id: str
    t: float
    text: str
    winners: list[int]
    bids: dict[int, float]
    terms: dict[int, dict[str, float]]
    missing: list[Any]
    reporters: list[int]
    disagreements: list[str]


def allocations(run: RunData) -> list[Allocation]:
    """Allocation decisions (eq. 35), one per command (every agent logs the same decision)."""
    by_cmd: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for e in run.events:
        if e["kind"] == "allocation":
            by_cmd[str(e.get("command_id", f"line {e['_line']}"))].append(e)
    out = []
    for cid, evs in by_cmd.items():
        first = evs[0]
        dis = [
            f"agent {e.get('agent', '?')} chose {e['winners']}"
            for e in evs[1:]
            if sorted(e["winners"]) != sorted(first["winners"])
        ]
        if dis:
            dis.insert(0, f"agent {first.get('agent', '?')} chose {first['winners']}")
        out.append(
            Allocation(
                command_id=cid,
                t=first["t"],
                text=str(first.get("text", "")),
                winners=list(first["winners"]),
                bids=first["bids"],
                terms=first["terms"],
                missing=list(first.get("missing") or []),
                reporters=sorted({e["agent"] for e in evs if "agent" in e}),
                disagreements=dis,
            )
        )
    return sorted(out, key=lambda a: a.t)


@dataclass(frozen=True)
class CommandRow:
    command_id: str
    t: float
    text: str
    understood: str
    taken_by: list[int]
    rejected: list[str]


def commands(run: RunData) -> list[CommandRow]:
    ids: dict[str, dict[str, Any]] = {}
    for e in run.events:
        if e["kind"] in ("command_sent", "command", "ack", "tasks_updated") and "command_id" in e:
            cid = str(e["command_id"])
            c = ids.setdefault(
                cid, {"t": e["t"], "text": "", "understood": "", "took": set(), "rej": []}
            )
            c["t"] = min(c["t"], e["t"])
            if e.get("text") and not c["text"]:
                c["text"] = str(e["text"])
            if e["kind"] == "command" and e.get("understood") and not c["understood"]:
                c["understood"] = str(e["understood"])
            if e["kind"] == "ack":
                if e.get("took") and "agent" in e:
                    c["took"].add(e["agent"])
                if e.get("accepted") is False:
                    c["rej"].append(f"agent {e.get('agent', '?')}: {e.get('reason', '')}")
    return sorted(
        (
            CommandRow(cid, c["t"], c["text"], c["understood"], sorted(c["took"]), c["rej"])
            for cid, c in ids.items()
        ),
        key=lambda c: c.t,
    )


@dataclass(frozen=True)
class PriorityChanges:
    timeline: list[tuple[float, list[int], dict[str, float], list[int]]]  # t, order, M, agents
    per_agent: dict[int, int]

    @property
    def changes(self) -> int:
        return max(0, len(self.timeline) - 1)


def priority_changes(run: RunData) -> PriorityChanges:
    """The priority orders the agents logged (the first is the initial order, not a change)."""
    per_agent: dict[int, int] = defaultdict(int)
    merged: dict[tuple[float, tuple[int, ...]], tuple[dict[str, float], set[int]]] = {}
    for e in run.events:
        if e["kind"] != "priority":
            continue
        aid = e.get("agent", -1)
        per_agent[aid] += 1
        key = (round(e["t"], 2), tuple(e["order"]))
        m = e.get("m") if isinstance(e.get("m"), dict) else {}
        entry = merged.setdefault(key, (m, set()))
        entry[1].add(aid)
    timeline = [
        (t, list(order), m, sorted(agents)) for (t, order), (m, agents) in sorted(merged.items())
    ]
    return PriorityChanges(timeline, {a: max(0, n - 1) for a, n in sorted(per_agent.items())})


@dataclass(frozen=True)
class Violation:
    """Consecutive steps of one agent whose measured state broke a hard CBF: the first step's
    time and reason, the last step's time, how many steps, the lowest b_hard among them."""

    agent: int
    t0: float
    t1: float
    steps: int
    reason: str
    min_b_hard: float


def violations(run: RunData) -> list[Violation]:
    """Every hard-violation episode of the run (from ``telemetry.jsonl``), earliest first."""
    out = []
    for aid in run.agent_ids:
        tel = run.telemetry.get(aid)
        if tel is None:
            continue
        start = None
        for k in range(len(tel.status) + 1):
            bad = k < len(tel.status) and tel.status[k] == "hard_violation"
            if bad and start is None:
                start = k
            elif not bad and start is not None:
                b = tel.b_hard[start:k]
                b = b[np.isfinite(b)]
                out.append(
                    Violation(
                        agent=aid,
                        t0=float(tel.t[start]),
                        t1=float(tel.t[k - 1]),
                        steps=k - start,
                        reason=tel.violation[start] or "hard CBF broken",
                        min_b_hard=float(b.min()) if b.size else math.nan,
                    )
                )
                start = None
    return sorted(out, key=lambda v: (v.t0, v.agent))


def safety_events(run: RunData, kind: str) -> list[dict[str, Any]]:
    """The events of ``kind`` (``safety_brake``, ``deadlock``, ``dropped_slots`` …) by time."""
    return sorted((e for e in run.events if e["kind"] == kind), key=lambda e: e["t"])


def _count(v: Any) -> int:
    return int(v) if isinstance(v, int | float) and not isinstance(v, bool) else 0


def dropped_slots(run: RunData) -> dict[int, tuple[int, int]]:
    """Per agent, the hard and soft CBF slots its ``dropped_slots`` events report in total."""
    out: dict[int, tuple[int, int]] = {}
    for e in safety_events(run, "dropped_slots"):
        aid = e.get("agent", -1)
        hard, soft = out.get(aid, (0, 0))
        out[aid] = (hard + _count(e.get("hard")), soft + _count(e.get("soft")))
    return out


def fallback_events(run: RunData) -> dict[int, list[dict[str, Any]]]:
    out: dict[int, list[dict[str, Any]]] = defaultdict(list)
    for e in run.events:
        if e["kind"] == "fallback":
            out[e.get("agent", -1)].append(e)
    return out


# --- Markdown --------------------------------------------------------------------------------


def fmt(x: float, digits: int = 3) -> str:
    if math.isnan(x):
        return "–"
    if math.isinf(x):
        return "∞" if x > 0 else "−∞"
    return f"{x:.{digits}f}"


def _cell(v: Any) -> str:
    return str(v).replace("|", "\\|").replace("\n", " ")


def md_table(header: Sequence[str], rows: Sequence[Sequence[Any]], align: str = "") -> str:
    align = align or "l" * len(header)
    sep = ["---:" if a == "r" else ":---:" if a == "c" else "---" for a in align]
    lines = ["| " + " | ".join(_cell(h) for h in header) + " |", "| " + " | ".join(sep) + " |"]
    lines += ["| " + " | ".join(_cell(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def origin_text(origin: str) -> str:
    return "scenario" if origin == "scenario" else f"command “{origin}”" if origin else "–"


def met_mark(row: TaskRow) -> str:
    return "✔" if row.satisfied else "?" if row.satisfied is None else "✘"


def sorted_tasks(rows: Sequence[TaskRow]) -> list[TaskRow]:
    order = {g: k for k, g in enumerate(GROUPS)}
    return sorted(rows, key=lambda r: (order[r.group], r.window[0] if not r.hard else 0.0))


def distance_limits(run: RunData) -> tuple[float, float, float | None]:
    clearance = min((o.clearance for o in run.scenario.obstacles), default=math.nan)
    human = run.scenario.human.safe_distance if run.scenario.human else None
    return clearance, run.scenario.agent_safe, human


def _check(value: float, limit: float | None) -> str:
    if limit is None or math.isnan(value) or math.isnan(limit):
        return fmt(value)
    return f"{fmt(value)} {'✔' if value >= limit else '✘'}"


TERM_ORDER = ("m22", "fairness", "total_time", "n_tasks", "dt_phi", "dt_psi")
TERM_TITLES = {
    "m22": "M_i (eq. 22)",
    "fairness": "w_n·|Φ| (fairness)",
    "total_time": "w_t·(Δt_φ+Δt_ψ)",
    "n_tasks": "|Φ_S|+|Φ_H|",
    "dt_phi": "Δt_φ (s)",
    "dt_psi": "Δt_ψ (s)",
}


def _term(x: float, key: str) -> str:
    return f"{x:g}" if key == "n_tasks" and math.isfinite(x) else fmt(x, 1)


def fmt_small(x: float) -> str:
    """A value near zero (a CBF minimum) with its sign and magnitude visible."""
    if not math.isfinite(x) or abs(x) >= 1e-3 or x == 0.0:
        return fmt(x, 4)
    return f"{x:.1e}".replace("-", "−")


def render_markdown(run: RunData, plots: Mapping[str, str]) -> str:
    s = run.scenario
    summary = run.summary
    verdict = "PASS" if summary["pass"] else "FAIL"
    out: list[str] = [
        f"# Run report — {s.name}: {verdict}",
        "",
        f"- run directory: `{run.run_dir}`",
        f"- scenario: `{run.scenario_path}`",
        f"- mission time: {summary['duration']:g} s of {s.duration:g} s, Δt = {s.dt:g} s",
        f"- agents: {', '.join(str(a) for a in run.agent_ids)}",
    ]
    out += [f"- **warning:** {w}" for w in run.warnings]

    out += ["", "## Tasks", ""]
    head = ["#", "kind", "target", "window (s)", "hard/soft", "origin", "robustness ρ", "met"]
    for aid in run.agent_ids:
        rows = sorted_tasks(run.tasks.get(aid, []))
        a = summary["agents"].get(aid)
        met = f"{int(a['tasks_met'])}/{int(a['tasks_total'])} met" if a else "not in summary"
        out += [f"### Agent {aid} — {met}", ""]
        if not rows:
            out += ["(no tasks)", ""]
            continue
        table = [
            (
                k + 1,
                f"{r.op} {r.predicate}",
                f"{r.label or '–'} (r = {r.radius:g} m)",
                fmt_window(r.window),
                "hard" if r.hard else "soft",
                origin_text(r.origin),
                fmt(r.robustness),
                met_mark(r),
            )
            for k, r in enumerate(rows)
        ]
        out += [md_table(head, table, "rllllllc"), ""]
        late = [r for r in rows if r.window[0] > run.duration and not r.satisfied]
        if late:
            out += [
                f"{len(late)} task(s) of agent {aid} start after the run ended at "
                f"{run.duration:g} s.",
                "",
            ]

    clearance, d_safe, h_safe = distance_limits(run)
    out += ["## Minimum distances", ""]
    out += [
        f"Closest centre-to-centre approach over the run against its limit: pole clearance "
        f"{clearance:g} m (eq. 38), agent d_safe {d_safe:g} m (eq. 24)"
        + (f", human safe distance {h_safe:g} m (HC3)." if h_safe is not None else "."),
        "",
    ]
    rows = []
    for aid in run.agent_ids:
        a = summary["agents"].get(aid)
        if a is None:
            continue
        rows.append(
            (
                aid,
                _check(a["min_obstacle_distance"], clearance),
                _check(a["min_agent_distance"], d_safe),
                _check(a["min_human_distance"], h_safe) if h_safe is not None else "–",
                fmt_small(a["min_hard_cbf"]),
            )
        )
    out += [
        md_table(
            (
                "agent",
                f"pole (≥ {clearance:g} m)",
                f"agent (≥ {d_safe:g} m)",
                f"human (≥ {h_safe:g} m)" if h_safe is not None else "human",
                "min hard CBF b_hard",
            ),
            rows,
            "rrrrr",
        ),
        "",
    ]

    out += _hard_constraints_md(run)

    out += ["## Human commands and allocation", ""]
    cmds = commands(run)
    if cmds:
        out += [
            md_table(
                ("t (s)", "command", "understood", "taken by"),
                [
                    (
                        f"{c.t:g}",
                        f"“{c.text}”",
                        c.understood or "–",
                        ", ".join(f"agent {a}" for a in c.taken_by) or "nobody",
                    )
                    for c in cmds
                ],
                "rlll",
            ),
            "",
        ]
        for c in cmds:
            out += [f"- rejected “{c.text}”: {r}" for r in c.rejected]
    else:
        out += ["No human commands.", ""]
    allocs = allocations(run)
    for al in allocs:
        won = ", ".join(f"agent {w}" for w in al.winners) or "nobody"
        out += [
            f"### Allocation of “{al.text}” at t = {al.t:g} s → {won}",
            "",
            "Bids M of eq. 35 (lowest wins) and their terms:",
            "",
        ]
        keys = [k for k in TERM_ORDER if any(k in v for v in al.terms.values())]
        keys += sorted({k for v in al.terms.values() for k in v} - set(keys))
        agents = sorted(set(al.bids) | set(al.terms))
        rows = [
            (
                f"agent {a}",
                fmt(al.bids.get(a, math.nan), 1),
                *(_term(al.terms.get(a, {}).get(k, math.nan), k) for k in keys),
                "✔" if a in al.winners else "",
            )
            for a in agents
        ]
        out += [
            md_table(
                ("agent", "bid M", *(TERM_TITLES.get(k, k) for k in keys), "winner"),
                rows,
                "l" + "r" * (len(keys) + 1) + "c",
            ),
            "",
        ]
        if al.missing:
            out += [f"Bids missing from: {', '.join(map(str, al.missing))}.", ""]
        if al.disagreements:
            out += [f"**Agents disagree:** {'; '.join(al.disagreements)}.", ""]
    if cmds and not allocs:
        out += ["No allocation decisions (no command left the choice of agents open).", ""]

    pc = priority_changes(run)
    out += ["## Priority order", ""]
    per = ", ".join(f"agent {a}: {n}" for a, n in pc.per_agent.items() if a >= 0)
    out += [
        f"{pc.changes} priority order change(s) (logged per agent: {per or 'none'}). "
        "Order is highest priority first (δ = 1, the lowest M).",
        "",
    ]
    if pc.timeline:
        out += [
            md_table(
                ("t (s)", "order", "M-values", "logged by"),
                [
                    (
                        f"{t:g}",
                        " > ".join(map(str, order)),
                        ", ".join(
                            f"{k}: {fmt(_num(v, 'm', 'events.jsonl'), 1)}" for k, v in m.items()
                        )
                        if m
                        else "–",
                        ", ".join(map(str, agents)),
                    )
                    for t, order, m, agents in pc.timeline
                ],
                "rlll",
            ),
            "",
        ]

    out += ["## Solver", ""]
    fb = fallback_events(run)
    rows = []
    for aid in run.agent_ids:
        a = summary["agents"].get(aid)
        if a is None:
            continue
        sm, st = a["solve_ms"], a["step_ms"]
        kinds: dict[str, int] = defaultdict(int)
        for e in fb.get(aid, []):
            kinds[str(e.get("status", "fallback")).removeprefix("fallback:")] += 1
        rows.append(
            (
                aid,
                fmt(sm["p50"], 1),
                fmt(sm["p90"], 1),
                fmt(sm["p99"], 1),
                fmt(sm["max"], 1),
                f"{fmt(st['p50'], 1)} / {fmt(st['p99'], 1)}",
                fmt(a["iterations"]["p50"], 0) + " / " + fmt(a["iterations"]["max"], 0),
                fmt(a["solver_failures"], 0),
                fmt(a["fallbacks"], 0)
                + (
                    " (" + ", ".join(f"{k} ×{n}" for k, n in sorted(kinds.items())) + ")"
                    if kinds
                    else ""
                ),
            )
        )
    out += [
        md_table(
            (
                "agent",
                "solve p50 (ms)",
                "p90",
                "p99",
                "max",
                "step p50 / p99 (ms)",
                "iterations p50 / max",
                "solver failures",
                "fallbacks",
            ),
            rows,
            "rrrrrrrrl",
        ),
        "",
    ]
    all_fb = sorted((e for es in fb.values() for e in es), key=lambda e: e["t"])
    if all_fb:
        out += [
            md_table(
                ("t (s)", "agent", "fallback", "solver status"),
                [
                    (
                        f"{e['t']:.1f}",
                        e.get("agent", "?"),
                        str(e.get("status", "")).removeprefix("fallback:"),
                        e.get("solver_status", ""),
                    )
                    for e in all_fb
                ],
                "rrll",
            ),
            "",
        ]
    lost = [e for e in run.events if e["kind"] == "neighbour_lost"]
    if lost:
        out += [
            "Neighbours lost: "
            + "; ".join(
                f"agent {e.get('agent', '?')} lost {e.get('neighbour', '?')} at {e['t']:.1f} s"
                for e in lost
            )
            + ".",
            "",
        ]

    out += ["## Plots", ""]
    captions = {
        "trajectories.png": "Trajectories of the robots and the human in the arena (Fig. 4f)",
        "cbf.png": "CBF evolution by task group (Fig. 4a, b, d, e)",
        "solve_times.png": "NMPC solve time per agent (cf. Fig. 5)",
    }
    for name in plots:
        out += [f"### {captions.get(name, name)}", "", f"![{name}]({name})", ""]
    return "\n".join(out).rstrip() + "\n"


def _when(v: Violation) -> str:
    return f"{v.t0:.1f}" if v.steps == 1 else f"{v.t0:.1f}–{v.t1:.1f}"


def _hard_constraints_md(run: RunData) -> list[str]:
    """The "Hard constraints" section: per-agent counts, the first violations with their
    reasons, the brakes and the deadlocks."""
    summary = run.summary
    total = int(summary["hard_violations"])
    out = ["## Hard constraints", ""]
    out += [
        "Steps whose measured state broke a hard CBF (a pole clearance, the human's safe "
        "distance, another robot's d_safe), whose NMPC needed a hard slack ε_H above the solver "
        "tolerance, whose command the safety filter changed or replaced by a brake, and that "
        "made way for another agent in a deadlock.",
        "",
        f"**{total} step(s) broke a hard constraint: the run does not pass.**"
        if total
        else "No step broke a hard constraint.",
        "",
    ]
    drops = dropped_slots(run)
    rows = []
    for aid in run.agent_ids:
        a = summary["agents"].get(aid)
        if a is None:
            continue
        n = a["hard_violations"]
        hard, soft = drops.get(aid, (0, 0))
        rows.append(
            (
                aid,
                f"{n} {'✘' if n else '✔'}",
                a["hard_slack_steps"],
                a["filtered_steps"],
                a["brake_steps"],
                a["yield_steps"],
                f"{hard} / {soft}",
            )
        )
    out += [
        md_table(
            (
                "agent",
                "hard violations",
                "hard slack",
                "filtered",
                "brake",
                "yielding",
                "dropped slots hard / soft",
            ),
            rows,
            "rrrrrrr",
        ),
        "",
    ]
    eps = violations(run)
    if eps:
        shown = eps[:FIRST_VIOLATIONS]
        out += [
            f"First {len(shown)} of {len(eps)} violation(s) (consecutive steps of one agent "
            "are one):",
            "",
            md_table(
                ("t (s)", "agent", "steps", "reason", "min b_hard"),
                [(_when(v), v.agent, v.steps, v.reason, fmt_small(v.min_b_hard)) for v in shown],
                "rrrlr",
            ),
            "",
        ]
    brakes = safety_events(run, "safety_brake")
    if brakes:
        out += [
            f"Safety brakes ({len(brakes)}): "
            + "; ".join(
                f"agent {e.get('agent', '?')} at {e['t']:.1f} s"
                + (f" ({e['reason']})" if e.get("reason") else "")
                for e in brakes[:FIRST_VIOLATIONS]
            )
            + ("; …" if len(brakes) > FIRST_VIOLATIONS else "")
            + ".",
            "",
        ]
    deadlocks = safety_events(run, "deadlock")
    if deadlocks:
        out += [
            md_table(
                ("deadlock t (s)", "seen by", "with", "yields", "reason"),
                [
                    (
                        f"{e['t']:.1f}",
                        e.get("agent", "?"),
                        ", ".join(map(str, e.get("with") or [])) or "–",
                        e.get("yielding", "?"),
                        e.get("reason") or "–",
                    )
                    for e in deadlocks[:FIRST_VIOLATIONS]
                ],
                "rrrrl",
            ),
            "",
        ]
    return out


# --- writing ---------------------------------------------------------------------------------


def _write_all(out: Path, writers: Mapping[str, Callable[[Path], None]]) -> dict[str, Path]:
    """Render every file into a temporary sibling directory, then move them into ``out``."""
    if out.exists() and not out.is_dir():
        raise ReportError(out, "exists and is not a directory")
    tmp = out.parent / f".{out.name}.partial-{os.getpid()}"
    try:
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir(parents=True)
        for name, write in writers.items():
            write(tmp / name)
        out.mkdir(parents=True, exist_ok=True)
        for name in writers:
            os.replace(tmp / name, out / name)
    except OSError as exc:
        raise ReportError(out, f"cannot write the report: {exc.strerror or exc}") from exc
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return {name: out / name for name in writers}


def build_report(
    run_dir: str | Path,
    *,
    scenario_path: str | Path | None = None,
    out: str | Path | None = None,
) -> ReportResult:
    """Read the run, render the plots and ``report.md`` into ``out`` (default ``DIR/report``).

    Raises :class:`ReportError` for a missing or malformed artefact, a missing scenario or an
    unwritable output; in that case no report file is written or changed.
    """
    return _build(load_run(run_dir, scenario_path), out)


def _build(run: RunData, out: str | Path | None) -> ReportResult:
    from stlfleet.report import plots

    out_dir = Path(out) if out is not None else run.run_dir / "report"
    renderers: dict[str, Callable[[RunData, Path], None]] = {
        "trajectories.png": plots.plot_trajectories,
        "cbf.png": plots.plot_cbf,
        "solve_times.png": plots.plot_solve_times,
    }
    markdown = render_markdown(run, {name: name for name in renderers})
    writers: dict[str, Callable[[Path], None]] = {
        name: (lambda p, fn=fn: fn(run, p)) for name, fn in renderers.items()
    }
    writers["report.md"] = lambda p: p.write_text(markdown, encoding="utf-8")
    files = _write_all(out_dir, writers)
    return ReportResult(
        out_dir=out_dir,
        report_md=files["report.md"],
        plots={name: files[name] for name in renderers},
        markdown=markdown,
        passed=bool(run.summary["pass"]),
    )


# --- the command -----------------------------------------------------------------------------


def _print_short(run: RunData, result: ReportResult, console: Any) -> None:
    from rich.markup import escape
    from rich.table import Table

    summary = run.summary
    verdict = "[green]PASS[/green]" if summary["pass"] else "[red]FAIL[/red]"
    console.print(
        f"[bold]{run.scenario.name}[/bold] — {verdict}  "
        f"({summary['duration']:g} s, {len(run.agent_ids)} agents)"
    )
    for w in run.warnings:
        console.print(f"[yellow]warning[/yellow] {w}")
    clearance, d_safe, h_safe = distance_limits(run)
    fb = fallback_events(run)
    table = Table(show_edge=False, pad_edge=False)
    for col in (
        "agent",
        "tasks met",
        f"pole ≥{clearance:g}",
        f"agent ≥{d_safe:g}",
        f"human ≥{h_safe:g}" if h_safe is not None else "human",
        "solve p50/p99 ms",
        "fallbacks",
        "hard viol.",
    ):
        table.add_column(col, justify="right")
    for aid in run.agent_ids:
        a = summary["agents"].get(aid)
        if a is None:
            continue
        table.add_row(
            str(aid),
            f"{int(a['tasks_met'])}/{int(a['tasks_total'])}",
            _check(a["min_obstacle_distance"], clearance),
            _check(a["min_agent_distance"], d_safe),
            _check(a["min_human_distance"], h_safe) if h_safe is not None else "–",
            f"{fmt(a['solve_ms']['p50'], 1)}/{fmt(a['solve_ms']['p99'], 1)}",
            str(len(fb.get(aid, [])) or fmt(a["fallbacks"], 0)),
            f"[bold red]{a['hard_violations']}[/bold red]"
            if a["hard_violations"]
            else str(a["hard_violations"]),
        )
    console.print(table)
    n_viol = int(summary["hard_violations"])
    if n_viol:
        console.print(f"  [bold red]hard violations: {n_viol} step(s)[/bold red]")
        for v in violations(run)[:3]:
            console.print(
                f"  [red]✘[/red] t={_when(v)} s agent {v.agent}: {escape(v.reason)}",
                highlight=False,
            )
    else:
        console.print("  hard violations: 0")
    missed = [r for aid in run.agent_ids for r in run.tasks.get(aid, []) if not r.satisfied]
    for r in missed[:8]:
        console.print(
            f"  [red]✘[/red] agent {r.agent}: {task_title(r)} {'hard' if r.hard else 'soft'}"
            + (f" (“{r.origin}”)" if r.origin != "scenario" else "")
            + f", ρ = {fmt(r.robustness)}"
            + (" (after the run's end)" if r.window[0] > run.duration else ""),
            highlight=False,
        )
    if len(missed) > 8:
        console.print(f"  … and {len(missed) - 8} more missed task(s)")
    for al in allocations(run):
        bids = ", ".join(f"{a}: {fmt(b, 1)}" for a, b in sorted(al.bids.items()))
        won = ", ".join(map(str, al.winners)) or "nobody"
        console.print(f"  t={al.t:g} s “{al.text}” → agent {won}  (bids {bids})")
    console.print(f"  priority order changes: {priority_changes(run).changes}")
    console.print(f"report: {result.report_md}  (+ {', '.join(result.plots)})")


def report_main(
    run_dir: str | Path,
    *,
    scenario_path: str | Path | None = None,
    out: str | Path | None = None,
) -> int:
    """``stlfleet report DIR``: write ``report.md`` and the plots, print a short version.

    Returns the exit code: 0 when written, 2 when an artefact or the scenario is missing or
    malformed, or the report cannot be written (the message names the file; nothing is written).
    """
    from rich.console import Console

    err = Console(stderr=True)
    try:
        run = load_run(run_dir, scenario_path)
        result = _build(run, out)
    except ReportError as exc:
        err.print(f"[red]report error[/red] {exc}", highlight=False, soft_wrap=True)
        return 2
    _print_short(run, result, Console())
    return 0


__all__ = [
    "GROUPS",
    "AgentTelemetry",
    "CbfLine",
    "ReportError",
    "ReportResult",
    "RunData",
    "TaskRow",
    "Violation",
    "agent_avoidance_lines",
    "allocations",
    "build_report",
    "cbf_lines",
    "commands",
    "load_run",
    "priority_changes",
    "render_markdown",
    "report_main",
    "telemetry_counts",
    "violations",
]
