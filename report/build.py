"""``stlfleet report DIR``: read a finished run (:mod:`report.run`), render its plots
(:mod:`report.plots`) and ``report.md`` (:mod:`report.markdown`) into the report directory
(``DIR/report`` unless ``out`` says otherwise) atomically (:mod:`report.files`), and print the
short version (:mod:`report.console`).

Every artefact is validated while it is read; a missing or malformed one raises
:class:`ReportError` naming the file (and line), before anything is written.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from stlfleet.report.console import print_short
from stlfleet.report.files import write_all
from stlfleet.report.markdown import render_markdown
from stlfleet.report.plots import plot_cbf, plot_solve_times, plot_trajectories
from stlfleet.report.run import ReportError, RunData, load_run

__all__ = ["PLOT_FILES", "ReportResult", "build_report", "report_main"]

PLOT_FILES: dict[str, Callable[[RunData, Path], None]] = {
    "trajectories.png": plot_trajectories,
    "cbf.png": plot_cbf,
    "solve_times.png": plot_solve_times,
}
"""The figures of a report, by file name."""


@dataclass(frozen=True)
class ReportResult:
    out_dir: Path
    report_md: Path
    plots: dict[str, Path]
    markdown: str
    passed: bool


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
    out_dir = Path(out) if out is not None else run.run_dir / "report"
    markdown = render_markdown(run, {name: name for name in PLOT_FILES})
    writers: dict[str, Callable[[Path], None]] = {
        name: (lambda p, fn=fn: fn(run, p)) for name, fn in PLOT_FILES.items()
    }
    writers["report.md"] = lambda p: p.write_text(markdown, encoding="utf-8")
    files = write_all(out_dir, writers)
    return ReportResult(
        out_dir=out_dir,
        report_md=files["report.md"],
        plots={name: files[name] for name in PLOT_FILES},
        markdown=markdown,
        passed=run.summary.passed,
    )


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
    print_short(run, result.report_md, list(result.plots), Console())
    return 0
