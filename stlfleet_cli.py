"""The ``stlfleet`` command line: one subcommand per process kind."""

from __future__ import annotations

import json
import logging
import sys
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

app = typer.Typer(
    help="stlfleet: coordinate a robot fleet under Signal Temporal Logic tasks, "
    "with a human in the loop.",
    no_args_is_help=True,
    add_completion=False,
)
console = Console(stderr=True)


def _load(path: Path):
    from planner.scenario import ScenarioError, load_scenario

    try:
        return load_scenario(path)
    except ScenarioError as exc:
        console.print(f"[red]scenario error[/red] {exc}")
        raise typer.Exit(2) from exc


def _summary_table(summary: dict) -> Table:
    table = Table(title=f"{summary['scenario']} — {'PASS' if summary['pass'] else 'FAIL'}")
    for col in (
        "agent",
        "tasks met",
        "min pole (m)",
        "min agent (m)",
        "min human (m)",
        "solve p50/p99/max (ms)",
        "fallbacks",
    ):
        table.add_column(col, justify="right")
    for aid, a in summary["agents"].items():
        s = a["solve_ms"]
        table.add_row(
            aid,
            f"{a['tasks_met']}/{a['tasks_total']}",
            f"{a['min_obstacle_distance']:.3f}",
            f"{a['min_agent_distance']:.3f}",
            f"{a['min_human_distance']:.3f}" if isinstance(a["min_human_distance"], float) else "-",
            f"{s['p50']:.1f}/{s['p99']:.1f}/{s['max']:.1f}",
            str(a["fallbacks"]),
        )
    return table


@app.command()
def simulate(
    scenario: Annotated[
        Path, typer.Argument(help="Scenario TOML file, e.g. scenarios/vineyard.toml.")
    ],
    out: Annotated[
        Path, typer.Option("--out", "-o", help="Directory for the run artefacts.")
    ] = Path("runs/latest"),
    steps: Annotated[
        int | None,
        typer.Option(help="Stop after this many control steps (default: the whole scenario)."),
    ] = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress bar.")] = False,
) -> None:
    """Run every agent, the human and the robots in one process (memory bus, no network).

    The agents are the same objects the distributed fleet runs, with the real M-value exchange
    and trajectory sharing. Writes trajectories.csv, tasks.json, events.jsonl and summary.json to
    --out, prints a summary table, and exits 1 if the run did not pass.
    """
    from sim.inprocess import simulate as run_sim

    sc = _load(scenario)
    n = sc.steps if steps is None else steps
    with Progress(
        TextColumn("[bold]simulate[/bold] {task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("steps"),
        TimeElapsedColumn(),
        console=console,
        disable=quiet,
    ) as bar:
        task = bar.add_task(sc.name, total=n)
        summary = run_sim(
            sc, out, steps=steps, progress=lambda k, _n: bar.update(task, completed=k)
        )
    console.print(_summary_table(summary))
    console.print(f"artefacts in {out}/ (trajectories.csv, tasks.json, events.jsonl, summary.json)")
    if not summary["pass"]:
        raise typer.Exit(1)


@app.command()
def check(scenario: Annotated[Path, typer.Argument(help="Scenario TOML file.")]) -> None:
    """Validate a scenario file and print what it contains."""
    sc = _load(scenario)
    info = {
        "name": sc.name,
        "duration_s": sc.duration,
        "arena_m": [sc.arena.width, sc.arena.height],
        "obstacles": len(sc.obstacles),
        "places": sorted(sc.places),
        "agents": {a.id: [t.describe() for t in a.tasks] for a in sc.agents},
        "commands": [f"t={c.t:g}: {c.text}" for c in sc.commands],
    }
    typer.echo(json.dumps(info, indent=1, ensure_ascii=False))


def main() -> None:
    logging.basicConfig(
        level=logging.INFO,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
        stream=sys.stderr,
    )
    app()


if __name__ == "__main__":
    main()
