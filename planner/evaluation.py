"""Scoring a finished run: the robustness of every task on the recorded trajectories (Table I
semantics, eq. 4–5), and the closest approaches to obstacles, other agents and the human.

Pure post-processing on sampled trajectories, so a run from the in-process simulator, from the
distributed fleet or from real robots is scored the same way.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from stlfleet.planner.stl import Atom, Predicate, Task, Trace


@dataclass(frozen=True)
class TaskScore:
    task: Task
    robustness: float
    satisfied: bool


def score_tasks(
    tasks: Sequence[Task], times: np.ndarray, own: np.ndarray, bodies: Mapping[str, np.ndarray]
) -> list[TaskScore]:
    """ρ(φ_k, x, 0) of every task on this agent's samples ``own`` (n, 2)."""
    trace = Trace(times, own, dict(bodies))
    out = []
    for task in tasks:
        rho = task.robustness(trace)
        out.append(TaskScore(task, float(rho), bool(rho >= 0.0)))
    return out


def met_time(task: Task, trace: Trace, until: float | None = None) -> float | None:
    """When the sampled run met ``task`` (mission time, s), None if it did not (ρ < 0, Table I):
    for F_[a,b] μ the first sample in [a, b] with h(x) ≥ 0; for G_[a,b] μ the end of the window
    (μ held at every sample of it), once the run went on to b — ``until`` (s, default the last
    sample) is how far it did."""
    if not task.robustness(trace) >= 0.0:
        return None
    if task.op == "G":
        reached = float(trace.times[-1]) if until is None else until
        return task.b if reached >= task.b - 1e-6 else None
    t = np.asarray(trace.times, dtype=float)
    h = Atom(task.predicate).signal(trace)
    inside = (t >= task.a - 1e-9) & (t <= task.b + 1e-9) & (h >= 0.0)
    return float(t[np.argmax(inside)]) if inside.any() else None


def resampled(times: np.ndarray, xy: np.ndarray, at: np.ndarray) -> np.ndarray:
    """A body's positions ``xy`` (n, 2) sampled at ``times`` (n,), linearly interpolated at the
    times ``at`` (held at the ends), so bodies tracked at other instants share one trace."""
    t = np.asarray(times, dtype=float)
    p = np.asarray(xy, dtype=float)
    return np.c_[np.interp(at, t, p[:, 0]), np.interp(at, t, p[:, 1])]


def min_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Smallest centre-to-centre distance between two equally sampled paths (n, 2)."""
    if a.size == 0 or b.size == 0:
        return math.inf
    return float(np.min(np.linalg.norm(np.asarray(a) - np.asarray(b), axis=-1)))


def min_obstacle_distance(path: np.ndarray, centres: Sequence[Sequence[float]]) -> float:
    if not centres:
        return math.inf
    c = np.asarray(centres, dtype=float)
    d = np.linalg.norm(np.asarray(path)[:, None, :] - c[None, :, :], axis=-1)
    return float(d.min())


def percentiles(values: Sequence[float]) -> dict[str, float]:
    """p50 / p90 / p99 / max of a sample (all NaN for an empty one)."""
    v = np.asarray([x for x in values if math.isfinite(x)], dtype=float)
    if v.size == 0:
        return {"p50": math.nan, "p90": math.nan, "p99": math.nan, "max": math.nan}
    p50, p90, p99 = np.percentile(v, [50, 90, 99])
    return {"p50": float(p50), "p90": float(p90), "p99": float(p99), "max": float(v.max())}


def task_record(
    task: Task, robustness: float | None = None, satisfied: bool | None = None
) -> dict[str, Any]:
    """A task as a JSON-ready record (the ``tasks.json`` format), with its score if known."""
    pred: dict[str, Any] = {
        "type": task.predicate.kind,
        "center": [task.predicate.center[0], task.predicate.center[1]],
        "radius": task.predicate.radius,
    }
    if task.predicate.body is not None:
        pred["body"] = task.predicate.body
    return {
        "kind": task.op,
        "predicate": pred,
        "window": [task.a, task.b],
        "hard": task.hard,
        "origin": task.origin,
        "label": task.label,
        "uid": task.uid,
        "robustness": robustness,
        "satisfied": satisfied,
    }


def task_from_record(rec: Mapping[str, Any]) -> Task:
    """The inverse of :func:`task_record` (scores are ignored); raises KeyError/ValueError."""
    pred = rec["predicate"]
    centre = (float(pred["center"][0]), float(pred["center"][1]))
    return Task(
        rec["kind"],
        Predicate(pred["type"], centre, float(pred["radius"]), pred.get("body")),
        float(rec["window"][0]),
        float(rec["window"][1]),
        hard=bool(rec["hard"]),
        origin=str(rec.get("origin", "")),
        label=str(rec.get("label", "")),
        uid=str(rec.get("uid", "")),
    )
