"""How the console shows things: pure functions from console state to rich renderables and text.

Nothing here prints or reads; :mod:`human_console.repl` does. Output stays readable without
colour (``NO_COLOR``, pipes): every fact is in the words, colour only underlines it.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from rich import box
from rich.console import Group, RenderableType
from rich.table import Table
from rich.text import Text

from stlfleet.human_console.state import (
    CommandTracker,
    FleetState,
    SafetyNotice,
    SentCommand,
    TaskOutcome,
    Timeout,
    Understood,
)
from stlfleet.planner.commands import CommandError
from stlfleet.planner.scenario import OPEN_ENDED_DURATION, Scenario
from stlfleet.planner.stl import Task
from stlfleet.protocol.events import (
    Allocation,
    Deadlock,
    DeadlockResolved,
    HardViolation,
    SafetyBrake,
)
from stlfleet.protocol.messages import Ack, Telemetry

__all__ = [
    "HELP_TOPICS",
    "INSPECTION_COMMANDS",
    "PAPER_EXAMPLES",
    "TABLE_II",
    "render_ack",
    "render_allocation",
    "render_disagreement",
    "render_error",
    "render_help",
    "render_live",
    "render_safety",
    "render_settled",
    "render_status",
    "render_tasks",
    "render_timeout",
    "render_understood",
    "toolbar_text",
]

INSPECTION_COMMANDS: tuple[str, ...] = ("status", "tasks", "stop", "resume", "help", "quit", "exit")
"""Words of the console itself (not sent to the fleet)."""


def _num(v: float, fmt: str = ".2f") -> str:
    return format(v, fmt) if math.isfinite(v) else "-"


def _ids(ids: Sequence[int]) -> str:
    return ", ".join(map(str, ids)) if ids else "none"


# --- command echo and answers ----------------------------------------------------------------


def render_error(exc: CommandError, what: str = "not sent") -> Text:
    """The rejection: message, the text with a caret under the problem, the hint."""
    out = Text()
    out.append(f"{what}: ", style="bold red")
    lines = str(exc).split("\n")
    out.append(lines[0], style="red")
    if exc.text and exc.position > 0:
        out.append(f" (at column {exc.position + 1})", style="red")
    for line in lines[1:]:
        out.append("\n")
        if line.startswith("hint: "):
            out.append("hint: ", style="yellow")
            out.append(line[len("hint: ") :])
        elif line.strip() == "^":
            out.append(line, style="bold red")
        else:
            out.append(line)
    return out


def render_understood(u: Understood, command_id: str | None = None) -> Text:
    """The echo of what was understood, windows in mission time, before/as it is sent."""
    out = Text()
    out.append("understood: ", style="bold cyan")
    out.append(u.parsed.describe())
    out.append(f"\n  subject:  {u.subject}")
    out.append(f"\n  priority: {u.priority}")
    soft_groups = {pt.agents for pt in u.placed if not pt.task.hard}
    any_hard = any(pt.task.hard for pt in u.placed)
    many = len(soft_groups) > 1 or any_hard or u.parsed.priority.kind == "later"
    count = u.parsed.subject.kind == "count"
    for pt in u.placed:
        out.append("\n  ")
        out.append(pt.describe(), style="bold" if not pt.task.hard else "magenta")
        who = f"agent{'s' if len(pt.agents) > 1 else ''} {_ids(pt.agents)}"
        if pt.task.hard:
            every = set(pt.agents) == set(u.receivers)
            out.append("   every agent" if every else f"   {who}")
        elif count:
            out.append(f"   if {who} take{'s' if len(pt.agents) == 1 else ''} it")
        elif many:
            out.append(f"   {who}")
    for note in u.notes:
        out.append(f"\n  note: {note}", style="dim")
    if command_id is not None:
        out.append(f"\nsent {command_id} at t={u.t_h:g} s", style="green")
        human = f"({u.human[0]:.2f}, {u.human[1]:.2f})" if u.human else "not tracked"
        out.append(f" (human {human}); waiting for agents {_ids(u.receivers)}", style="green")
    return out


def render_ack(ack: Ack, sent: SentCommand | None = None) -> Text:
    """One agent's answer: accepted or rejected and why, whether it took the command, its tasks."""
    out = Text()
    out.append(f"ack agent {ack.agent}: ", style="bold")
    if not ack.accepted:
        out.append("REJECTED", style="bold red")
        lines = ack.reason.split("\n") if ack.reason else ["(no reason given)"]
        out.append(f" {lines[0]}", style="red")
        for line in lines[1:]:
            out.append(f"\n    {line}")
        return out
    out.append("accepted", style="green")
    addressed = sent is None or ack.agent in sent.addressed
    if ack.took:
        out.append(", took it", style="bold green")
    elif sent is not None and sent.is_allocation:
        out.append(", not allocated to it")
    elif not addressed:
        out.append(" (not addressed to it)")
    else:
        out.append(", did not take it", style="yellow")
    if ack.bids:
        mine = ack.bids.get(str(ack.agent))
        if mine is not None:
            out.append(f"; its bid {_num(mine, '.1f')}")
    for task in ack.tasks:
        out.append(f"\n    + {task}")
    if not ack.tasks and ack.accepted:
        out.append("; no task added")
    return out


def render_allocation(alloc: Allocation, sent: SentCommand | None = None) -> RenderableType:
    """Which agent(s) took an "n agents" command and the eq. 35 bids and terms that decided."""
    n = len(alloc.winners)
    head = Text()
    head.append("allocation: ", style="bold cyan")
    head.append(
        f"agent{'s' if n != 1 else ''} {_ids(alloc.winners)} take{'s' if n == 1 else ''} it",
        style="bold green",
    )
    text = sent.text if sent is not None else alloc.command_id
    head.append(f" ({text!r}, decided by agent {alloc.agent} at t={alloc.t:g} s)")
    head.append("\n  bids of eq. 35: M_i + w_n (|Φ_S| + |Φ_H|) + w_t (Δt_φ + Δt_ψ), lowest wins")
    if alloc.missing:
        head.append(f"\n  bids missing from agents {_ids(alloc.missing)}", style="yellow")
    table = Table(box=box.SIMPLE, show_edge=False, pad_edge=False)
    for col in ("agent", "bid", "M_i (eq.22)", "w_n·|Φ|", "w_t·Δt", "|Φ|", "Δt_φ (s)", "Δt_ψ (s)"):
        table.add_column(col, justify="right")
    table.add_column("", no_wrap=True)
    for agent in sorted(alloc.bids, key=_agent_order):
        terms = alloc.terms.get(agent, {})

        def term(name: str, fmt: str = ".1f", terms: Mapping[str, float] = terms) -> str:
            v = terms.get(name)
            return "-" if v is None else _num(v, fmt)

        won = agent in {str(w) for w in alloc.winners}
        table.add_row(
            agent,
            _num(alloc.bids[agent], ".1f"),
            term("m22"),
            term("fairness"),
            term("total_time"),
            term("n_tasks", ".0f"),
            term("dt_phi", "g"),
            term("dt_psi", "g"),
            "← takes it" if won else "",
            style="bold green" if won else None,
        )
    return Group(head, table)


def _agent_order(agent: str) -> tuple[int, str]:
    """Agent ids as text (the keys of an allocation's bids) in number order."""
    return (int(agent), "") if agent.isdigit() else (1 << 62, agent)


def render_disagreement(alloc: Allocation, first: Allocation) -> Text:
    return Text(
        f"warning: agent {alloc.agent} allocated {alloc.command_id} to {_ids(alloc.winners)}, "
        f"agent {first.agent} to {_ids(first.winners)} (their bids differ: lost messages?)",
        style="yellow",
    )


def render_timeout(timeout: Timeout, ack_timeout: float) -> Text:
    out = Text()
    for a in timeout.missing_addressed:
        if out:
            out.append("\n")
        out.append(
            f"warning: agent {a} has not answered {timeout.command.command_id} "
            f"within {ack_timeout:g} s",
            style="bold yellow",
        )
    if timeout.missing_others:
        if out:
            out.append("\n")
        out.append(
            f"note: no answer yet from agents {_ids(timeout.missing_others)} "
            f"(not addressed; they only take the hard tasks)",
            style="yellow",
        )
    sent = timeout.command
    if sent.is_allocation and sent.allocation is None:
        if out:
            out.append("\n")
        out.append(
            f"warning: no allocation event for {sent.command_id} within {ack_timeout:g} s",
            style="bold yellow",
        )
    return out


def render_settled(sent: SentCommand) -> Text:
    """One closing line once every live agent answered."""
    out = Text()
    verdict = "done" if sent.ok else "done with problems"
    out.append(f"{sent.command_id} {verdict}: ", style="green" if sent.ok else "yellow")
    takers = sent.takers
    out.append(f"taken by agent{'s' if len(takers) != 1 else ''} {_ids(takers)}; ")
    out.append(f"answered by {_ids(sorted(sent.acks))}")
    rejected = sorted(a for a, ack in sent.acks.items() if not ack.accepted)
    if rejected:
        out.append(f"; rejected by {_ids(rejected)}", style="red")
    return out


def render_live(agent: int, alive: bool, state: FleetState) -> Text:
    verb = "is live" if alive else "is gone"
    return Text(
        f"agent {agent} {verb} (live: {_ids(state.live)})", style="green" if alive else "yellow"
    )


def _violation_text(e: HardViolation, who: str, out: Text) -> None:
    out.append(f"HARD VIOLATION: {who}: ", style="bold red")
    out.append(e.reason or "a hard constraint is broken", style="red")
    if math.isfinite(e.b_hard) and e.b_hard < _B_HARD_NONE:
        out.append(f" (b_hard {e.b_hard:+.3f})", style="red")


def _brake_text(e: SafetyBrake, who: str, out: Text) -> None:
    out.append(f"BRAKE: {who}: nothing safe to do, it braked", style="bold red")
    if e.reason:
        out.append(f" ({e.reason})", style="red")


def _deadlock_text(e: Deadlock, who: str, out: Text) -> None:
    among = ", ".join(map(str, e.among)) or "?"
    out.append(f"deadlock: {who} with agents {among}", style="yellow")
    out.append(f"; agent {e.yielding} yields", style="bold yellow")
    if e.reason:
        out.append(f" ({e.reason})", style="yellow")


def _resolved_text(e: DeadlockResolved, who: str, out: Text) -> None:
    out.append(f"deadlock resolved: {who} (agent {e.yielding} yielded)", style="green")


_B_HARD_NONE = 1e3  # b_hard of an event when the value was not finite (protocol.events)
_SAFETY_TEXT: dict[type, Callable[[Any, str, Text], None]] = {
    HardViolation: _violation_text,
    SafetyBrake: _brake_text,
    Deadlock: _deadlock_text,
    DeadlockResolved: _resolved_text,
}


def render_safety(notice: SafetyNotice) -> Text:
    """One safety event of an agent: a broken hard constraint and its reason, a brake, a
    deadlock and who yields, a deadlock resolved."""
    who = f"agent {notice.agent} at t={notice.t:.1f} s"
    out = Text()
    write = _SAFETY_TEXT.get(type(notice.event))
    if write is not None:
        write(notice.event, who, out)
    else:
        out.append(notice.event.describe())
    if notice.suppressed:
        out.append(f" [+{notice.suppressed} more since the last one]", style="dim")
    return out


# --- inspection ------------------------------------------------------------------------------


def _window_state(task: Task, t: float | None) -> str:
    if t is None:
        return ""
    if t < task.a:
        return "upcoming"
    if t <= task.b:
        return "active"
    return "closed"


def _met(cbf: float | None) -> str:
    if cbf is None:
        return "-"
    return "met" if cbf >= 0 else "NOT met"


def _is_standing(task: Task) -> bool:
    """Scenario hard tasks (poles, the standing human rule): summarised in ``status``."""
    return task.hard and task.origin == "scenario"


def step_status(tel: Telemetry) -> str:
    """What the agent's latest step was, in words: its status, what the safety layer did and
    whom it yields to (``"hard_violation, brake, yielding to 3"``)."""
    parts = [tel.status]
    if tel.safety:
        parts.append(tel.safety)
    if tel.yielding:
        parts.append(f"yielding to {tel.yielding}")
    return ", ".join(parts)


def _status_style(tel: Telemetry) -> str | None:
    if tel.status == "hard_violation" or tel.safety == "brake":
        return "bold red"
    if tel.status != "ok" or tel.safety:
        return "yellow"
    return None


def _health_row(state: FleetState, agent: int) -> list[Text]:
    live = "yes" if state.is_live(agent) else "no"
    tel = state.telemetry(agent)
    h = state.health(agent)
    if tel is None:
        cells = [str(agent), live, "-", "-", "no telemetry", "-", "-", "-", "-", "-", "-"]
        return [Text(c) for c in cells]
    age = state.telemetry_age(agent)
    status = step_status(tel) + (f" ({age:.0f} s ago)" if age is not None and age > 2.0 else "")
    return [
        Text(str(agent)),
        Text(live),
        Text(str(tel.priority)),
        Text(_num(tel.m, ".1f")),
        Text(status, style=_status_style(tel) or ""),
        Text(_num(tel.solve_ms, ".1f")),
        Text(str(tel.iterations)),
        Text(f"{h.fallbacks}/{h.steps}" + (f" last {h.last_fallback}" if h.last_fallback else "")),
        Text(str(h.hard_violations), style="bold red" if h.hard_violations else ""),
        Text(f"{h.filtered}/{h.brakes}", style="red" if h.brakes else ""),
        Text(_num(tel.b_hard, ".3f")),
    ]


def _violation_lines(state: FleetState, scenario: Scenario) -> list[Text]:
    """Per agent that broke a hard constraint: how often and the last reason (red)."""
    out = []
    for agent in scenario.agent_ids:
        h = state.health(agent)
        if not h.hard_violations:
            continue
        n = h.hard_violations
        when = f" at t={h.last_violation_t:.1f} s" if h.last_violation_t is not None else ""
        out.append(
            Text(
                f"agent {agent}: {n} step{'s' if n != 1 else ''} broke a hard constraint; "
                f"last{when}: {h.last_violation}",
                style="bold red",
            )
        )
    return out


def _task_rows(
    state: FleetState, agent: int, *, standing: bool
) -> tuple[list[tuple[str, str, str, str, str]], list[float]]:
    """Rows (formula, window, CBF, met, origin) of the agent's tasks; the CBF values of the
    standing hard tasks when they are summarised instead."""
    tel = state.telemetry(agent)
    cbf = tel.cbf if tel is not None else {}
    t = state.mission_time()
    rows: list[tuple[str, str, str, str, str]] = []
    summary: list[float] = []
    for task in state.tasks(agent).tasks:
        value = cbf.get(task.uid) if task.uid else cbf.get(task.label)
        if not standing and _is_standing(task):
            if value is not None:
                summary.append(value)
            continue
        origin = "scenario" if task.origin == "scenario" else f"{task.origin!r}"
        done = state.outcome(agent, task) if t is not None and t > task.b else None
        if done is not None:
            cbf_cell, met_cell = f"ρ {done.robustness:+.3f}", _outcome(done)
        else:
            cbf_cell = "-" if value is None else f"{value:+.3f}"
            met_cell = _met(value) if value is not None else "not engaged"
        rows.append((task.describe(), _window_state(task, t), cbf_cell, met_cell, origin))
    return rows, summary


def _outcome(done: TaskOutcome) -> str:
    """A closed task's verdict from the poses seen: when it was met, or NOT met."""
    seen = f" (seen from t={done.seen_from:.1f} s)" if done.partial else ""
    if done.met_at is not None:
        return f"met at t={done.met_at:.1f} s{seen}"
    return "NOT met" + seen


def _tasks_table(rows: list[tuple[str, str, str, str, str]]) -> Table:
    table = Table(box=box.SIMPLE, show_edge=False, pad_edge=False)
    table.add_column("task", no_wrap=True)
    table.add_column("window", no_wrap=True)
    table.add_column("CBF", justify="right", no_wrap=True)
    table.add_column("met", no_wrap=True)
    table.add_column("from", overflow="fold")
    for row in rows:
        style = "red" if row[3].startswith("NOT met") else None
        table.add_row(*(Text(cell) for cell in row), style=style)
    return table


def _header(state: FleetState) -> Text:
    clock = state.clock
    head = Text()
    if clock is None:
        head.append("mission time unknown (no fleet clock yet)")
    else:
        mode = "lockstep" if clock.lockstep else "realtime"
        end = state.mission_end
        open_ended = not math.isfinite(end) or end >= OPEN_ENDED_DURATION
        ends = "open-ended" if open_ended else f"ends t={end:g} s"
        head.append(f"mission t={clock.t:.1f} s ({mode}, step {clock.step}, {ends})", style="bold")
        if state.mission_over:
            head.append(" — mission over", style="yellow")
    pos = state.human_position()
    if pos is not None:
        head.append(f" · human at ({pos[0]:.2f}, {pos[1]:.2f})")
    else:
        age = state.human_age()
        head.append(" · human not tracked" + (f" (pose {age:.1f} s old)" if age else ""))
    head.append(f" · live agents: {_ids(state.live)}")
    return head


def render_status(state: FleetState, scenario: Scenario) -> RenderableType:
    """Live agents, priority δ and M, step health (status, safety layer, yielding, fallbacks,
    hard violations with the last reason, filtered and braked commands), each agent's tasks
    with CBF and met."""
    parts: list[RenderableType] = [_header(state)]
    table = Table(box=box.SIMPLE, show_edge=False, pad_edge=False)
    for col, just in (
        ("agent", "right"),
        ("live", "left"),
        ("δ", "right"),
        ("M", "right"),
        ("solver", "left"),
        ("solve ms", "right"),
        ("iters", "right"),
        ("fallbacks/steps", "left"),
        ("hard viol.", "right"),
        ("filtered/brake", "right"),
        ("min hard CBF", "right"),
    ):
        table.add_column(col, justify=just)  # type: ignore[arg-type]
    for agent in scenario.agent_ids:
        table.add_row(*_health_row(state, agent))
    parts.append(table)
    parts += _violation_lines(state, scenario)
    for agent in scenario.agent_ids:
        rows, standing = _task_rows(state, agent, standing=False)
        at = state.tasks(agent)
        src = "" if at.source == "agent" else " (as the scenario starts them; no task list yet)"
        title = Text(f"agent {agent} tasks{src}:", style="bold")
        parts.append(title)
        if rows:
            parts.append(_tasks_table(rows))
        n_standing = sum(1 for t in at.tasks if _is_standing(t))
        if n_standing:
            if standing:
                low = min(standing)
                verdict = "all met" if low >= 0 else "NOT all met"
                line = (
                    f"  + {n_standing} standing hard tasks (poles, human): {len(standing)} "
                    f"engaged, min CBF {low:+.3f}, {verdict}"
                )
            else:
                line = f"  + {n_standing} standing hard tasks (poles, human): none engaged"
            parts.append(Text(line, style="red" if standing and min(standing) < 0 else "dim"))
    parts.append(Text("met: CBF ≥ 0 for an engaged task (b_k(x, t) of eq. 6)", style="dim"))
    return Group(*parts)


def render_tasks(state: FleetState, agent: int) -> RenderableType:
    """Every task of one agent (standing hard tasks included) with CBF values."""
    rows, _ = _task_rows(state, agent, standing=True)
    at = state.tasks(agent)
    head = Text(f"agent {agent}", style="bold")
    head.append(" (live)" if state.is_live(agent) else " (NOT live)")
    if at.source == "agent":
        head.append(f": {len(at.tasks)} tasks as published at t={at.t:.1f} s")
    else:
        head.append(f": {len(at.tasks)} tasks as the scenario starts them (no task list yet)")
    soft = at.soft
    if soft:
        head.append(f"; its work ends at t={max(t.b for t in soft):g} s")
    tel = state.telemetry(agent)
    if tel is not None:
        head.append(f"; δ={tel.priority}, M={_num(tel.m, '.1f')}, ")
        head.append(f"step {step_status(tel)}", style=_status_style(tel) or "")
        if tel.status == "hard_violation" and tel.violation:
            head.append(f" ({tel.violation})", style="bold red")
    return Group(head, _tasks_table(rows))


# --- help ------------------------------------------------------------------------------------

TABLE_II: tuple[tuple[str, str, str], ...] = (
    ("go to TARGET", "F[a,b] reach", "agent 1 go to shelf 4 now"),
    ("stay in TARGET", "G[a,b] reach", "agent 2 stay in shelf 5 for 20 s"),
    (
        "avoid (collision with) TARGET",
        "G[a,b] avoid (hard, every agent)",
        "all agents avoid collision with the human",
    ),
    ("follow me", "F reach human ∧ G avoid human", "one agent follow me later"),
    ("pick PLACE", "F reach, then G stay (dwell)", "agent 3 pick shelf 8 within 20 s"),
    ("bring PLACE [to me]", "pick, then follow me", "one agent bring shelf 2 to me later"),
    ("do not go to / stay in TARGET", "¬ψ", "agent 1 do not go to shelf 5"),
    ("TASK and TASK", "ψ1 ∧ ψ2", "agent 2 go to shelf 4 and avoid shelf 5"),
    ("TASK until TASK", "G[0,D] μ1 ∧ F[D,D] μ2", "agent 1 stay in shelf 3 until go to shelf 7"),
)
"""The task commands of Table II: (what you type, its STL formula, an example)."""

PAPER_EXAMPLES: tuple[str, ...] = (
    "agent 1 and 2 go to my position now",
    "one agent follow me later",
    "all agents avoid collision with the human",
)
"""HC1–HC3 of the paper's section V."""

_GRAMMAR_HEAD = """\
A command is: SUBJECT TASK [within N s | for N s] [now | later | at T s]   (section IV)
  subject:  all agents · agent 1 · agents 1 and 2 · one agent, two agents (allocated, eq. 35)
  priority: now (default) · later (after each agent's current work) · at T s (mission time)
  targets:  a place (shelf 4) · my position / me / the human · a point (1.2, 3.4) · agent 3
"""

_GRAMMAR_TAIL = """
Console commands: status · tasks AGENT · stop · resume · help [topic] · quit / exit / Ctrl-D
Tab completes words; up/down walk the history. Topics: """


def _grammar() -> str:
    w1 = max(len(r[0]) for r in TABLE_II) + 2
    w2 = max(len(r[1]) for r in TABLE_II) + 2
    lines = [f"  {'task command (Table II)':<{w1}}{'STL formula':<{w2}}example"]
    lines += [f"  {a:<{w1}}{b:<{w2}}{c}" for a, b, c in TABLE_II]
    lines.append("Paper, section V: " + " · ".join(PAPER_EXAMPLES))
    return _GRAMMAR_HEAD + "\n".join(lines) + "\n" + _GRAMMAR_TAIL


HELP_TOPICS: dict[str, str] = {
    "go": "go to TARGET [within N s]: F[a,b](r − ‖p − p_goal‖ ≥ 0), reach the disc in the window.\n"
    "  agent 1 go to shelf 4 now · agents 1 and 2 go to my position now · "
    "two agents go to (1.2, 3.4) at 80 s",
    "stay": "stay in TARGET [for N s]: G[a,b](r − ‖p − p_goal‖ ≥ 0), be in the disc all window.\n"
    "  agent 2 stay in shelf 5 for 20 s",
    "avoid": "avoid [collision with] TARGET: G[a,b](‖p − p_ob‖ − d_safe ≥ 0), a HARD task that "
    "goes to every agent.\n"
    "  all agents avoid collision with the human · agent 3 avoid agent 1 for 30 s",
    "follow": "follow me: F[a,b] reach the human (d_r) ∧ G[a,b] avoid the human (d_safe), at the "
    "human's position when the command is given; needs a tracked human.\n"
    "  one agent follow me later · agent 2 follow me within 30 s",
    "pick": "pick [up] PLACE: F[a, b−dwell] reach, then G[b−dwell, b] stay (the dwell).\n"
    "  agent 3 pick shelf 8 within 20 s",
    "bring": "bring PLACE [to me]: pick in the first half of the window, follow me in the second.\n"
    "  one agent bring shelf 2 to me later",
    "not": "do not / don't TASK: ¬ψ for go and stay (¬F μ = G ¬μ, ¬G μ = F ¬μ).\n"
    "  agent 1 do not go to shelf 5",
    "and": "TASK and TASK: ψ1 ∧ ψ2, each a task of its own.\n"
    "  agent 2 go to shelf 4 and avoid shelf 5",
    "until": "TASK until TASK: ψ1 U[0,D] ψ2 ⇐ G[0,D] μ1 ∧ F[D,D] μ2 (Remark 1).\n"
    "  agent 1 stay in shelf 3 until go to shelf 7",
    "priority": "now: the command starts at the current mission time; the taker's unfinished soft "
    "tasks move later by its length (rule i).\nlater: the command starts after the agent's own "
    "work, max b of its soft tasks (rule ii).\nat T s: starts at mission time T; tasks ending "
    "after T move later (rule iii). The echo shows every window in mission time.",
    "subject": "all agents · agent 1 · agents 1 and 2 (each must be live) · one agent / two agents:"
    " every live agent bids eq. 35 and the lowest take it (eq. 36); the console shows the bids.",
    "status": "status: live agents, priority δ and M, step health (status, safety filter or "
    "brake, yielding in a deadlock, solve time, fallbacks, hard-constraint violations with the "
    "last reason), each agent's tasks with CBF values; met = CBF ≥ 0 for an engaged task.",
    "tasks": "tasks AGENT: every task of the agent (standing hard ones too), windows, CBF, met.",
    "stop": "stop: every robot commands zero from its next step and holds its plan (tasks kept) "
    "until 'resume'; the one command that bypasses allocation. Also: stlfleet stop [--resume].",
    "resume": "resume: the robots plan and move again after a 'stop'.",
    "help": "help [topic]: this text, or one topic.",
    "quit": "quit / exit / Ctrl-D: leave the console (the fleet goes on).",
}
HELP_TOPICS["now"] = HELP_TOPICS["later"] = HELP_TOPICS["at"] = HELP_TOPICS["priority"]
HELP_TOPICS["exit"] = HELP_TOPICS["quit"]
HELP_TOPICS["do"] = HELP_TOPICS["not"]


def render_help(topic: str | None = None) -> Text:
    """The grammar with Table II examples, or one topic."""
    if topic is None:
        return Text(_grammar() + ", ".join(sorted(HELP_TOPICS)))
    key = topic.strip().lower().split()[0] if topic.strip() else ""
    if key not in HELP_TOPICS:
        known = ", ".join(sorted(HELP_TOPICS))
        return Text(f"no help on {topic!r}; topics: {known}", style="yellow")
    return Text(HELP_TOPICS[key])


# --- toolbar ---------------------------------------------------------------------------------


def toolbar_text(state: FleetState, tracker: CommandTracker | None = None) -> str:
    """The bottom toolbar: mission time, live agents, the tracked human, the agents whose latest
    step broke a hard constraint or braked, pending answers."""
    clock = state.clock
    if clock is None:
        t = "t=? (no fleet clock)"
    elif state.mission_over:
        t = f"mission over at t={clock.t:.1f} s"
    else:
        t = f"t={clock.t:.1f} s"
    live = " ".join(map(str, state.live)) or "none"
    pos = state.human_position()
    human = f"human ({pos[0]:.2f}, {pos[1]:.2f})" if pos is not None else "human not tracked"
    parts = [t, f"live: {live}", human]
    latest = [(a, tel) for a in state.live if (tel := state.telemetry(a)) is not None]
    broken = [a for a, tel in latest if tel.status == "hard_violation"]
    if broken:
        parts.append(f"HARD VIOLATION: agent{'s' if len(broken) > 1 else ''} {_ids(broken)}")
    if state.halted:
        parts.append(f"STOPPED: {_ids(state.halted)} (type 'resume')")
    braking = [a for a, tel in latest if tel.safety == "brake"]
    if braking:
        parts.append(f"braking: {_ids(braking)}")
    if tracker is not None:
        n = len(tracker.pending())
        if n:
            parts.append(f"waiting for answers to {n} command{'s' if n > 1 else ''}")
    return " " + " │ ".join(parts) + " "
