"""The short version of a report that ``stlfleet report`` prints: the verdict, the per-agent
summary table (:func:`runlog.table.summary_table`), the hard violations, the missed tasks, the
allocations and the priority changes."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from stlfleet.report.analysis import (
    agent_order,
    allocations,
    priority_changes,
    task_title,
    violations,
)
from stlfleet.report.markdown import when
from stlfleet.report.run import RunData
from stlfleet.runlog.table import fmt, summary_table

__all__ = ["print_short"]

MISSED_SHOWN = 8
VIOLATIONS_SHOWN = 3


def print_short(run: RunData, report_md: Path, plots: list[str], console: Any) -> None:
    """Print the short report of ``run`` (written to ``report_md`` with ``plots``)."""
    from rich.markup import escape

    summary = run.summary
    verdict = "[green]PASS[/green]" if summary.passed else "[red]FAIL[/red]"
    console.print(
        f"[bold]{run.scenario.name}[/bold] — {verdict}  "
        f"({summary.duration:g} s, {len(run.agent_ids)} agents)"
    )
    for w in run.warnings:
        console.print(f"[yellow]warning[/yellow] {w}")
    console.print(summary_table(summary, run.limits, run.agent_ids).rich())
    n_viol = int(summary.hard_violations or 0)
    if n_viol:
        console.print(f"  [bold red]hard violations: {n_viol} step(s)[/bold red]")
        for v in violations(run)[:VIOLATIONS_SHOWN]:
            console.print(
                f"  [red]✘[/red] t={when(v)} s agent {v.agent}: {escape(v.reason)}",
                highlight=False,
            )
    else:
        console.print("  hard violations: 0")
    missed = [r for aid in run.agent_ids for r in run.tasks.get(aid, []) if not r.satisfied]
    for r in missed[:MISSED_SHOWN]:
        console.print(
            f"  [red]✘[/red] agent {r.agent}: {task_title(r)} {'hard' if r.hard else 'soft'}"
            + (f" (“{r.origin}”)" if r.origin != "scenario" else "")
            + f", ρ = {fmt(r.robustness)}"
            + (" (after the run's end)" if r.window[0] > run.duration else ""),
            highlight=False,
        )
    if len(missed) > MISSED_SHOWN:
        console.print(f"  … and {len(missed) - MISSED_SHOWN} more missed task(s)")
    for d in allocations(run):
        al = d.event
        bids = ", ".join(f"{a}: {fmt(al.bids[a], 1)}" for a in agent_order(list(al.bids)))
        won = ", ".join(map(str, al.winners)) or "nobody"
        console.print(f"  t={al.t:g} s “{al.text}” → agent {won}  (bids {bids})")
    console.print(f"  priority order changes: {priority_changes(run).changes}")
    console.print(f"report: {report_md}  (+ {', '.join(plots)})")
