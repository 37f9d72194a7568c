"""runlog.table: the per-agent summary table the CLI, the report's console print and its
Markdown all render."""

from __future__ import annotations

import math

from stlfleet.runlog.summary import AgentSummary, Percentiles, RunSummary
from stlfleet.runlog.table import Limits, fmt, fmt_small, summary_table


def agent(**kw: object) -> AgentSummary:
    base: dict[str, object] = dict(
        tasks_met=4,
        tasks_total=4,
        min_obstacle_distance=0.52,
        min_agent_distance=0.61,
        min_human_distance=0.9,
        min_hard_cbf=4e-4,
        solve_ms=Percentiles(5.0, 6.0, 9.25, 12.0),
        fallbacks=1,
        hard_violations=0,
        filtered_steps=3,
        brake_steps=1,
    )
    base.update(kw)
    return AgentSummary(**base)  # type: ignore[arg-type]


SUMMARY = RunSummary(
    "vineyard",
    12.0,
    {1: agent(), 2: agent(min_agent_distance=0.38, hard_violations=2, tasks_met=3)},
    passed=False,
    hard_violations=2,
)


def test_rows_and_columns_against_the_limits() -> None:
    table = summary_table(SUMMARY, Limits(0.4, 0.4, 0.35), agents=[2, 1, 3])
    assert table.columns == (
        "agent",
        "pole (≥ 0.4 m)",
        "agent (≥ 0.4 m)",
        "human (≥ 0.35 m)",
        "min hard CBF b_hard",
        "tasks met",
        "solve p50/p99/max (ms)",
        "fallbacks",
        "hard viol.",
        "filtered/brake",
    )
    assert table.text_rows() == [
        ("2", "0.520 ✔", "0.380 ✘", "0.900 ✔", "4.0e−04", "3/4", "5.0/9.2/12.0", "1", "2", "3/1"),
        ("1", "0.520 ✔", "0.610 ✔", "0.900 ✔", "4.0e−04", "4/4", "5.0/9.2/12.0", "1", "0", "3/1"),
    ]  # agent 3 is not in the summary: no row
    bad = [[c.bad for c in row] for row in table.rows]
    assert bad[0] == [False, False, True, False, False, True, False, False, True, False]
    assert not any(bad[1])
    assert len(table.align) == len(table.columns)


def test_without_limits_or_human() -> None:
    plain = summary_table(SUMMARY)
    assert plain.columns[1:4] == ("pole", "agent", "human")
    assert plain.text_rows()[0][:4] == ("1", "0.520", "0.610", "0.900")
    no_human = summary_table(SUMMARY, Limits(0.4, 0.4, None))
    assert no_human.columns[3] == "human" and no_human.text_rows()[0][3] == "–"


def test_rich_rendering_has_one_row_per_agent() -> None:
    rich = summary_table(SUMMARY, Limits(0.4, 0.4, 0.35)).rich("vineyard — FAIL")
    assert rich.row_count == 2 and len(rich.columns) == 10
    assert rich.title == "vineyard — FAIL"


def test_number_formats() -> None:
    assert fmt(math.nan) == "–" and fmt(math.inf) == "∞" and fmt(-math.inf) == "−∞"
    assert fmt(0.12345) == "0.123" and fmt(2.0, 1) == "2.0"
    assert fmt_small(-2.5e-5) == "−2.5e−05" and fmt_small(0.25) == "0.2500"
