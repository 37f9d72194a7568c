"""What the report derives from a loaded run (:class:`report.run.RunData`): the CBF curves of the
Fig. 4 groups, the allocation decisions, the human commands, the priority orders, the
hard-violation episodes and the safety events.

CBF curves are matched to the tasks of ``tasks.json`` by the telemetry's task uid; the
safe-tunnel tasks (eq. 24) are not in the telemetry (only in the per-step ``b_hard``, the minimum
over all hard tasks), so the agent-avoidance curves are ‖p_i − p_j‖ − d_safe
(:func:`planner.cbf.agent_separation`) against every higher-priority agent j at each time,
computed from the recorded trajectories and the priorities δ of the telemetry.
"""

from __future__ import annotations

import math
import re
from collections import defaultdict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TypeVar

import numpy as np

from stlfleet.planner.cbf import agent_separation
from stlfleet.planner.stl import (
    FIG4_GROUPS,
    HARD_AGENT,
    HARD_HUMAN,
    HARD_OBSTACLE,
    SOFT_HUMAN,
    SOFT_ORIGINAL,
    fig4_group,
)
from stlfleet.protocol.events import (
    AckSeen,
    Allocation,
    CommandSent,
    CommandUnderstood,
    DroppedSlots,
    Fallback,
    PriorityChanged,
    RunEvent,
    TasksUpdated,
)
from stlfleet.report.run import RunData, TaskRow

__all__ = [
    "CbfLine",
    "CommandRow",
    "Decision",
    "PriorityChanges",
    "Violation",
    "agent_avoidance_lines",
    "agent_order",
    "allocations",
    "cbf_lines",
    "command_texts",
    "commands",
    "dropped_slots",
    "fallback_events",
    "fmt_window",
    "of_kind",
    "priority_changes",
    "task_title",
    "violations",
]


@dataclass(frozen=True)
class CbfLine:
    """One curve of the CBF figure: ``values`` at mission times ``t`` (NaN = not engaged)."""

    group: str
    agent: int
    label: str
    t: np.ndarray
    values: np.ndarray
    style: str = "-"


def fmt_window(window: Sequence[float]) -> str:
    return f"[{window[0]:g}, {window[1]:g}]"


def task_title(row: TaskRow) -> str:
    return f"{row.op} {row.label or row.predicate} {fmt_window(row.window)}"


_E = TypeVar("_E", bound=RunEvent)


def of_kind(run: RunData, kind: type[_E]) -> list[_E]:
    """The events of one class (``SafetyBrake``, ``Deadlock`` …) by time (stable)."""
    return sorted((e for e in run.events if isinstance(e, kind)), key=lambda e: e.t)


def agent_order(keys: Sequence[str]) -> list[str]:
    """Agent ids as text (the keys of bids and M-values) in numeric order."""
    return sorted(keys, key=lambda s: (len(s), s))


_SCENARIO_UID = re.compile(r"^a(\d+):s(\d+)$")
_COMMAND_UID = re.compile(r"^(.+):([sh]):(\d+)$")


def command_texts(run: RunData) -> dict[str, str]:
    """command id → text, from ``command_sent`` and ``command`` events."""
    out: dict[str, str] = {}
    for e in run.events:
        if isinstance(e, CommandSent | CommandUnderstood):
            out.setdefault(e.command_id, e.text)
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
        return HARD_OBSTACLE, key.removeprefix("obstacle:")
    if key == "human:avoid":
        return HARD_HUMAN, "human (HC3)"
    group = fig4_group(uid=key)
    m = _SCENARIO_UID.match(key)
    spec = next((a for a in run.scenario.agents if a.id == aid), None)
    if m and int(m.group(1)) == aid and spec is not None and int(m.group(2)) < len(spec.tasks):
        k = int(m.group(2))
        task = spec.tasks[k]
        fallback = f"{task.op} {task.label} {fmt_window((task.a, task.b))}"
        if task.hard:
            human = run.scenario.human.body if run.scenario.human else "human"
            return fig4_group(hard=True, body=task.predicate.body, human_body=human), fallback
        # the k-th scenario task is the n-th soft one of tasks.json (its window may be shifted)
        own = [r for r in rows if r.group == SOFT_ORIGINAL]
        n = sum(1 for t in spec.tasks[:k] if not t.hard)
        return SOFT_ORIGINAL, task_title(own[n]) if n < len(own) else fallback
    m = _COMMAND_UID.match(key)
    if m:
        hard, k = m.group(2) == "h", int(m.group(3))
        text = commands.get(m.group(1))
        if text is not None:
            same = [r for r in rows if r.origin == text and r.hard == hard]
            if k < len(same):
                return same[k].group, task_title(same[k])
            return group, f"{text} #{k}"
        return group, key
    for r in rows:  # the CBF key falls back to the label when a task has no uid
        if not r.uid and r.label == key:
            return r.group, task_title(r)
    return group, key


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


def _min_over(values: list[np.ndarray]) -> np.ndarray:
    """The pointwise minimum of the finite values of several curves (NaN where none is)."""
    stack = np.vstack(values)
    with np.errstate(all="ignore"):
        finite_any = np.any(np.isfinite(stack), axis=0)
        return np.where(
            finite_any, np.nanmin(np.where(np.isfinite(stack), stack, np.inf), axis=0), np.nan
        )


def cbf_lines(run: RunData) -> dict[str, list[CbfLine]]:
    """The curves of the CBF figure, by Fig. 4 group (:data:`planner.stl.FIG4_GROUPS`); the
    static obstacles of each agent as one curve, the minimum over them (Fig. 4c)."""
    out: dict[str, list[CbfLine]] = {g: [] for g in FIG4_GROUPS}
    commands = command_texts(run)
    for aid in run.agent_ids:
        tel = run.telemetry.get(aid)
        if tel is None:
            continue
        obstacle_keys = []
        for key in sorted(tel.cbf):
            group, label = _match_cbf_key(run, aid, key, commands)
            if group == HARD_OBSTACLE:
                obstacle_keys.append(key)
                continue
            style = "--" if key == "human:avoid" else "-." if group in _AVOID else "-"
            out[group].append(CbfLine(group, aid, label, tel.t, tel.cbf[key], style))
        if obstacle_keys:
            poles = all(k.startswith("obstacle:") for k in obstacle_keys)
            label = f"min over {len(obstacle_keys)} {'poles' if poles else 'obstacles'}"
            mins = _min_over([tel.cbf[k] for k in obstacle_keys])
            out[HARD_OBSTACLE].append(CbfLine(HARD_OBSTACLE, aid, label, tel.t, mins))
    out[HARD_AGENT].extend(agent_avoidance_lines(run))
    for g in (SOFT_ORIGINAL, SOFT_HUMAN):
        out[g].sort(key=lambda line: (line.agent, _first_time(line)))
    for g in _AVOID:
        out[g].sort(key=lambda line: (line.agent, line.style))
    return out


_AVOID = (HARD_HUMAN, HARD_AGENT)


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
            d = agent_separation(paths[i], paths[j], run.scenario.agent_safe)
            best = np.where(prio[j] < prio[i], np.minimum(best, d), best)
        vals = np.where(np.isfinite(best), best, np.nan)
        lines.append(CbfLine(HARD_AGENT, i, "vs higher-priority agents", times, vals))
    return lines


@dataclass(frozen=True)
class Decision:
    """One command's allocation (eq. 35) as the first agent logged it, the agents that logged
    it, and where they disagreed on the winners."""

    event: Allocation
    reporters: list[int]
    disagreements: list[str]


def allocations(run: RunData) -> list[Decision]:
    """Allocation decisions (eq. 35), one per command (every agent logs the same decision)."""
    by_cmd: dict[str, list[Allocation]] = defaultdict(list)
    for e in run.events:
        if isinstance(e, Allocation):
            by_cmd[e.command_id].append(e)
    out = []
    for evs in by_cmd.values():
        first = evs[0]
        dis = [
            f"agent {_who(e)} chose {list(e.winners)}"
            for e in evs[1:]
            if sorted(e.winners) != sorted(first.winners)
        ]
        if dis:
            dis.insert(0, f"agent {_who(first)} chose {list(first.winners)}")
        reporters = sorted({e.agent for e in evs if e.agent is not None})
        out.append(Decision(first, reporters, dis))
    return sorted(out, key=lambda d: d.event.t)


def _who(e: RunEvent) -> str:
    return "?" if e.agent is None else str(e.agent)


@dataclass(frozen=True)
class CommandRow:
    command_id: str
    t: float
    text: str
    understood: str
    taken_by: list[int]
    rejected: list[str]


def commands(run: RunData) -> list[CommandRow]:
    """Every human command: when it was first seen, its text, how it was understood, who took
    it, and who rejected it and why."""
    ids: dict[str, dict] = {}
    for e in run.events:
        if not isinstance(e, CommandSent | CommandUnderstood | AckSeen | TasksUpdated):
            continue
        c = ids.setdefault(
            e.command_id, {"t": e.t, "text": "", "understood": "", "took": set(), "rej": []}
        )
        c["t"] = min(c["t"], e.t)
        if getattr(e, "text", "") and not c["text"]:
            c["text"] = e.text
        if isinstance(e, CommandUnderstood) and e.understood and not c["understood"]:
            c["understood"] = e.understood
        if isinstance(e, AckSeen):
            if e.took and e.agent is not None:
                c["took"].add(e.agent)
            if not e.accepted:
                c["rej"].append(f"agent {_who(e)}: {e.reason}")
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
        if not isinstance(e, PriorityChanged):
            continue
        aid = -1 if e.agent is None else e.agent
        per_agent[aid] += 1
        entry = merged.setdefault((round(e.t, 2), tuple(e.order)), (e.m, set()))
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


def dropped_slots(run: RunData) -> dict[int, tuple[int, int]]:
    """Per agent, the hard and soft CBF slots its ``dropped_slots`` events report in total."""
    out: dict[int, tuple[int, int]] = {}
    for e in of_kind(run, DroppedSlots):
        aid = -1 if e.agent is None else e.agent
        hard, soft = out.get(aid, (0, 0))
        out[aid] = (hard + e.hard, soft + e.soft)
    return out


def fallback_events(run: RunData) -> dict[int, list[Fallback]]:
    out: dict[int, list[Fallback]] = defaultdict(list)
    for e in run.events:
        if isinstance(e, Fallback):
            out[-1 if e.agent is None else e.agent].append(e)
    return out
