"""``report.md``: the run's tasks, the per-agent summary table, the hard constraints, the human
commands with their allocations, the priority orders, the solver and the plots, in Markdown.

The hard constraints are reported per agent from the summary's counts (the telemetry's step
status ``hard_violation`` and ``hard_slack``, its safety layer ``filtered`` / ``brake`` and
``yielding``), with the episodes of violations and the ``safety_brake``, ``deadlock`` and
``dropped_slots`` events.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Mapping, Sequence
from typing import Any

from stlfleet.planner.stl import FIG4_GROUPS
from stlfleet.protocol.events import Deadlock, NeighbourLost, SafetyBrake
from stlfleet.report.analysis import (
    Decision,
    Violation,
    agent_order,
    allocations,
    commands,
    dropped_slots,
    fallback_events,
    fmt_window,
    of_kind,
    priority_changes,
    violations,
)
from stlfleet.report.run import RunData, TaskRow
from stlfleet.runlog.summary import AgentSummary
from stlfleet.runlog.table import fmt, fmt_small, summary_table

__all__ = ["md_table", "render_markdown", "when"]

FIRST_VIOLATIONS = 10
"""How many hard-violation episodes (and brakes, deadlocks) the report lists, earliest first."""

PLOT_CAPTIONS = {
    "trajectories.png": "Trajectories of the robots and the human in the arena (Fig. 4f)",
    "cbf.png": "CBF evolution by task group (Fig. 4a, b, d, e)",
    "solve_times.png": "NMPC solve time per agent (cf. Fig. 5)",
}

TERM_ORDER = ("m22", "fairness", "total_time", "n_tasks", "dt_phi", "dt_psi")
TERM_TITLES = {
    "m22": "M_i (eq. 22)",
    "fairness": "w_n·|Φ| (fairness)",
    "total_time": "w_t·(Δt_φ+Δt_ψ)",
    "n_tasks": "|Φ_S|+|Φ_H|",
    "dt_phi": "Δt_φ (s)",
    "dt_psi": "Δt_ψ (s)",
}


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
    order = {g: k for k, g in enumerate(FIG4_GROUPS)}
    return sorted(rows, key=lambda r: (order[r.group], r.window[0] if not r.hard else 0.0))


def when(v: Violation) -> str:
    return f"{v.t0:.1f}" if v.steps == 1 else f"{v.t0:.1f}–{v.t1:.1f}"


def render_markdown(run: RunData, plots: Mapping[str, str]) -> str:
    s = run.scenario
    summary = run.summary
    out: list[str] = [
        f"# Run report — {s.name}: {'PASS' if summary.passed else 'FAIL'}",
        "",
        f"- run directory: `{run.run_dir}`",
        f"- scenario: `{run.scenario_path}`",
        f"- mission time: {summary.duration:g} s of {s.duration:g} s, Δt = {s.dt:g} s",
        f"- agents: {', '.join(str(a) for a in run.agent_ids)}",
    ]
    out += [f"- **warning:** {w}" for w in run.warnings]
    out += _tasks_md(run)
    out += _summary_md(run)
    out += _hard_constraints_md(run)
    out += _commands_md(run)
    out += _priority_md(run)
    out += _solver_md(run)
    out += ["## Plots", ""]
    for name in plots:
        out += [f"### {PLOT_CAPTIONS.get(name, name)}", "", f"![{name}]({name})", ""]
    return "\n".join(out).rstrip() + "\n"


def _tasks_md(run: RunData) -> list[str]:
    out = ["", "## Tasks", ""]
    head = ["#", "kind", "target", "window (s)", "hard/soft", "origin", "robustness ρ", "met"]
    head.append("met at (s)")
    for aid in run.agent_ids:
        rows = sorted_tasks(run.tasks.get(aid, []))
        a = run.summary.agents.get(aid)
        met = f"{a.tasks_met}/{a.tasks_total} met" if a else "not in summary"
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
                "–" if (at := run.met_at(r)) is None else f"{at:.1f}",
            )
            for k, r in enumerate(rows)
        ]
        out += [md_table(head, table, "rllllllcr"), ""]
        late = [r for r in rows if r.window[0] > run.duration and not r.satisfied]
        if late:
            out += [
                f"{len(late)} task(s) of agent {aid} start after the run ended at "
                f"{run.duration:g} s.",
                "",
            ]
    return out


def _summary_md(run: RunData) -> list[str]:
    lim = run.limits
    table = summary_table(run.summary, lim, run.agent_ids)
    return [
        "## Minimum distances",
        "",
        f"Closest centre-to-centre approach over the run against its limit: pole clearance "
        f"{lim.clearance:g} m (eq. 38), agent d_safe {lim.d_safe:g} m (eq. 24)"
        + (f", human safe distance {lim.human:g} m (HC3)" if lim.human is not None else "")
        + "; the smallest hard CBF value, tasks met, NMPC solve times, fallbacks, hard "
        "violations and filtered / braked steps per agent.",
        "",
        md_table(table.columns, table.text_rows(), table.align),
        "",
    ]


def _hard_constraints_md(run: RunData) -> list[str]:
    """The "Hard constraints" section: per-agent counts, the first violations with their
    reasons, the brakes and the deadlocks."""
    total = int(run.summary.hard_violations or 0)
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
    for aid, a in _agents(run):
        n = a.hard_violations
        hard, soft = drops.get(aid, (0, 0))
        rows.append(
            (
                aid,
                f"{n} {'✘' if n else '✔'}",
                a.hard_slack_steps,
                a.filtered_steps,
                a.brake_steps,
                a.yield_steps,
                f"{hard} / {soft}",
            )
        )
    head = ("agent", "hard violations", "hard slack", "filtered", "brake", "yielding")
    out += [md_table((*head, "dropped slots hard / soft"), rows, "rrrrrrr"), ""]
    return out + _violations_md(run) + _brakes_md(run)


def _violations_md(run: RunData) -> list[str]:
    eps = violations(run)
    if not eps:
        return []
    shown = eps[:FIRST_VIOLATIONS]
    return [
        f"First {len(shown)} of {len(eps)} violation(s) (consecutive steps of one agent are one):",
        "",
        md_table(
            ("t (s)", "agent", "steps", "reason", "min b_hard"),
            [(when(v), v.agent, v.steps, v.reason, fmt_small(v.min_b_hard)) for v in shown],
            "rrrlr",
        ),
        "",
    ]


def _agents(run: RunData) -> list[tuple[int, AgentSummary]]:
    """(id, summary) of the scenario's agents that the summary has, in scenario order."""
    return [(aid, run.summary.agents[aid]) for aid in run.agent_ids if aid in run.summary.agents]


def _who(agent: int | None) -> str:
    return "?" if agent is None else str(agent)


def _brakes_md(run: RunData) -> list[str]:
    out = []
    brakes = of_kind(run, SafetyBrake)
    if brakes:
        out += [
            f"Safety brakes ({len(brakes)}): "
            + "; ".join(
                f"agent {_who(e.agent)} at {e.t:.1f} s" + (f" ({e.reason})" if e.reason else "")
                for e in brakes[:FIRST_VIOLATIONS]
            )
            + ("; …" if len(brakes) > FIRST_VIOLATIONS else "")
            + ".",
            "",
        ]
    deadlocks = of_kind(run, Deadlock)
    if deadlocks:
        rows = [
            (
                f"{e.t:.1f}",
                _who(e.agent),
                ", ".join(map(str, e.among)) or "–",
                e.yielding,
                e.reason or "–",
            )
            for e in deadlocks[:FIRST_VIOLATIONS]
        ]
        head = ("deadlock t (s)", "seen by", "with", "yields", "reason")
        out += [md_table(head, rows, "rrrrl"), ""]
    return out


def _commands_md(run: RunData) -> list[str]:
    out = ["## Human commands and allocation", ""]
    cmds = commands(run)
    if cmds:
        rows = [
            (
                f"{c.t:g}",
                f"“{c.text}”",
                c.understood or "–",
                ", ".join(f"agent {a}" for a in c.taken_by) or "nobody",
            )
            for c in cmds
        ]
        out += [md_table(("t (s)", "command", "understood", "taken by"), rows, "rlll"), ""]
        for c in cmds:
            out += [f"- rejected “{c.text}”: {r}" for r in c.rejected]
    else:
        out += ["No human commands.", ""]
    allocs = allocations(run)
    for d in allocs:
        out += _allocation_md(d)
    if cmds and not allocs:
        out += ["No allocation decisions (no command left the choice of agents open).", ""]
    return out


def _term(x: float, key: str) -> str:
    return f"{x:g}" if key == "n_tasks" and math.isfinite(x) else fmt(x, 1)


def _allocation_md(d: Decision) -> list[str]:
    al = d.event
    won = ", ".join(f"agent {w}" for w in al.winners) or "nobody"
    out = [
        f"### Allocation of “{al.text}” at t = {al.t:g} s → {won}",
        "",
        "Bids M of eq. 35 (lowest wins) and their terms:",
        "",
    ]
    keys = [k for k in TERM_ORDER if any(k in v for v in al.terms.values())]
    keys += sorted({k for v in al.terms.values() for k in v} - set(keys))
    winners = {str(w) for w in al.winners}
    rows = [
        (
            f"agent {a}",
            fmt(al.bids.get(a, math.nan), 1),
            *(_term(al.terms.get(a, {}).get(k, math.nan), k) for k in keys),
            "✔" if a in winners else "",
        )
        for a in agent_order(list(set(al.bids) | set(al.terms)))
    ]
    head = ("agent", "bid M", *(TERM_TITLES.get(k, k) for k in keys), "winner")
    out += [md_table(head, rows, "l" + "r" * (len(keys) + 1) + "c"), ""]
    if al.missing:
        out += [f"Bids missing from: {', '.join(map(str, al.missing))}.", ""]
    if d.disagreements:
        out += [f"**Agents disagree:** {'; '.join(d.disagreements)}.", ""]
    return out


def _priority_md(run: RunData) -> list[str]:
    pc = priority_changes(run)
    per = ", ".join(f"agent {a}: {n}" for a, n in pc.per_agent.items() if a >= 0)
    out = [
        "## Priority order",
        "",
        f"{pc.changes} priority order change(s) (logged per agent: {per or 'none'}). "
        "Order is highest priority first (δ = 1, the lowest M).",
        "",
    ]
    if pc.timeline:
        rows = [
            (
                f"{t:g}",
                " > ".join(map(str, order)),
                ", ".join(f"{k}: {fmt(v, 1)}" for k, v in m.items()) if m else "–",
                ", ".join(map(str, agents)),
            )
            for t, order, m, agents in pc.timeline
        ]
        out += [md_table(("t (s)", "order", "M-values", "logged by"), rows, "rlll"), ""]
    return out


def _solver_md(run: RunData) -> list[str]:
    fb = fallback_events(run)
    rows = []
    for aid, a in _agents(run):
        sm, st, it = a.solve_ms, a.step_ms, a.iterations
        kinds: dict[str, int] = defaultdict(int)
        for e in fb.get(aid, []):
            kinds[e.status.removeprefix("fallback:")] += 1
        detail = ", ".join(f"{k} ×{n}" for k, n in sorted(kinds.items()))
        rows.append(
            (
                aid,
                fmt(sm.p50, 1),
                fmt(sm.p90, 1),
                fmt(sm.p99, 1),
                fmt(sm.max, 1),
                f"{fmt(st.p50, 1)} / {fmt(st.p99, 1)}",
                fmt(it.p50, 0) + " / " + fmt(it.max, 0),
                str(a.solver_failures),
                str(a.fallbacks) + (f" ({detail})" if kinds else ""),
            )
        )
    head = ("agent", "solve p50 (ms)", "p90", "p99", "max", "step p50 / p99 (ms)")
    head += ("iterations p50 / max", "solver failures", "fallbacks")
    out = ["## Solver", "", md_table(head, rows, "rrrrrrrrl"), ""]
    all_fb = sorted((e for es in fb.values() for e in es), key=lambda e: e.t)
    if all_fb:
        fb_rows = [
            (f"{e.t:.1f}", _who(e.agent), e.status.removeprefix("fallback:"), e.solver_status)
            for e in all_fb
        ]
        out += [md_table(("t (s)", "agent", "fallback", "solver status"), fb_rows, "rrll"), ""]
    lost = of_kind(run, NeighbourLost)
    if lost:
        text = "; ".join(f"agent {_who(e.agent)} lost {e.neighbour} at {e.t:.1f} s" for e in lost)
        out += [f"Neighbours lost: {text}.", ""]
    return out
