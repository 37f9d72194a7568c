"""The per-agent summary table of a run, built once from its :class:`~runlog.summary.RunSummary`
and rendered by ``stlfleet simulate``/``run`` (rich), ``stlfleet report``'s console print (rich)
and its ``report.md`` (Markdown).

Columns: the closest approach to a pole, another agent and the human (against the pole
clearance of eq. 38, d_safe of eq. 24 and the human's safe distance of HC3 when the limits are
known: ✔ kept, ✘ broken), the smallest hard CBF value, tasks met, NMPC solve-time p50/p99/max,
fallbacks, steps that broke a hard constraint, and filtered / braked steps.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

from stlfleet.runlog.summary import AgentSummary, RunSummary

__all__ = ["Cell", "Limits", "SummaryTable", "fmt", "fmt_small", "summary_table"]


def fmt(x: float, digits: int = 3) -> str:
    """A number of a table: fixed digits, "–" for NaN, ∞ / −∞."""
    if math.isnan(x):
        return "–"
    if math.isinf(x):
        return "∞" if x > 0 else "−∞"
    return f"{x:.{digits}f}"


def fmt_small(x: float) -> str:
    """A value near zero (a CBF minimum) with its sign and magnitude visible."""
    if not math.isfinite(x) or abs(x) >= 1e-3 or x == 0.0:
        return fmt(x, 4)
    return f"{x:.1e}".replace("-", "−")


@dataclass(frozen=True)
class Limits:
    """The distance limits of the scenario (None: no human tracked)."""

    clearance: float
    d_safe: float
    human: float | None


@dataclass(frozen=True)
class Cell:
    """One cell: its text, and whether it shows a broken limit (drawn red)."""

    text: str
    bad: bool = False


@dataclass(frozen=True)
class SummaryTable:
    """``columns`` titles the columns in full (Markdown), ``short`` for a terminal."""

    columns: tuple[str, ...]
    short: tuple[str, ...]
    rows: tuple[tuple[Cell, ...], ...]
    align: str  # per column: "l", "r" or "c"

    def text_rows(self) -> list[tuple[str, ...]]:
        return [tuple(c.text for c in row) for row in self.rows]

    def rich(self, title: str | None = None) -> Any:
        """A :class:`rich.table.Table` of it, broken limits in bold red."""
        from rich.table import Table
        from rich.text import Text

        table = Table(title=title, show_edge=False, pad_edge=False)
        for col in self.short:
            table.add_column(col, justify="right")
        for row in self.rows:
            table.add_row(*(Text(c.text, style="bold red" if c.bad else "") for c in row))
        return table


def _distance(value: float, limit: float | None) -> Cell:
    if limit is None or math.isnan(value) or math.isnan(limit):
        return Cell(fmt(value))
    ok = value >= limit
    return Cell(f"{fmt(value)} {'✔' if ok else '✘'}", bad=not ok)


def _row(aid: int, a: AgentSummary, limits: Limits | None) -> tuple[Cell, ...]:
    lim = limits or Limits(math.nan, math.nan, None)
    s = a.solve_ms
    n_viol = int(a.hard_violations or 0)
    human = (
        _distance(a.min_human_distance, lim.human)
        if limits is None or lim.human is not None
        else Cell("–")
    )
    return (
        Cell(str(aid)),
        _distance(a.min_obstacle_distance, lim.clearance),
        _distance(a.min_agent_distance, lim.d_safe),
        human,
        Cell(fmt_small(a.min_hard_cbf)),
        Cell(f"{a.tasks_met}/{a.tasks_total}", bad=a.tasks_met < a.tasks_total),
        Cell(f"{fmt(s.p50, 1)}/{fmt(s.p99, 1)}/{fmt(s.max, 1)}"),
        Cell(str(a.fallbacks)),
        Cell(str(n_viol), bad=n_viol > 0),
        Cell(f"{a.filtered_steps or 0}/{a.brake_steps or 0}"),
    )


def summary_table(
    summary: RunSummary, limits: Limits | None = None, agents: Iterable[int] | None = None
) -> SummaryTable:
    """One row per agent of ``summary`` (in ``agents`` order when given, skipping those the
    summary lacks), distances checked against ``limits`` when given."""
    order = list(agents) if agents is not None else list(summary.agents)

    def limit(title: str, v: float | None, short: bool) -> str:
        if v is None or math.isnan(v):
            return title
        return f"{title} ≥{v:g}" if short else f"{title} (≥ {v:g} m)"

    def titles(short: bool) -> tuple[str, ...]:
        lim = limits or Limits(math.nan, math.nan, None)
        return (
            "agent",
            limit("pole", lim.clearance, short),
            limit("agent", lim.d_safe, short),
            limit("human", lim.human, short),
            "min b_hard" if short else "min hard CBF b_hard",
            "tasks" if short else "tasks met",
            "solve ms p50/p99/max" if short else "solve p50/p99/max (ms)",
            "fallb." if short else "fallbacks",
            "hard viol.",
            "filt./brake" if short else "filtered/brake",
        )

    rows = tuple(_row(aid, summary.agents[aid], limits) for aid in order if aid in summary.agents)
    columns = titles(False)
    return SummaryTable(columns, titles(True), rows, "r" * len(columns))
