"""The method as the paper states it against stlfleet's default, on the shipped scenarios.

Runs every scenario in one process (``stlfleet simulate``) once with ``[method] mode = "paper"``
and once with the default (``"safe"``), judges each run from its trajectories and the scenario
alone (tasks met recomputed from ``trajectories.csv``; closest robots, pole clearance and person
distance), and prints one table with hard violations and solve-time percentiles; writes JSON.

    python benchmarks/method_compare.py [--scenario FILE ...] [--json PATH]
"""

from __future__ import annotations

import argparse
import csv
import json
import tempfile
from collections import defaultdict
from pathlib import Path

import numpy as np
from record import write_json  # benchmarks/record.py
from rich.console import Console
from rich.progress import Progress
from rich.table import Table

from stlfleet.planner.evaluation import percentiles, task_from_record
from stlfleet.planner.scenario import Scenario, load_scenario
from stlfleet.planner.stl import Trace
from stlfleet.runlog.write import RunRecorder
from stlfleet.sim.inprocess import InProcessFleet

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = ["vineyard.toml", "vineyard-tight.toml", "vineyard-walk.toml"]


def judge(sc: Scenario, out: Path) -> dict:
    """Tasks met and closest approaches, from the artefacts alone."""
    rows: dict[str, list[tuple[float, float, float]]] = defaultdict(list)
    with open(out / "trajectories.csv", newline="") as f:
        for r in csv.DictReader(f):
            rows[r["body"]].append((float(r["t"]), float(r["x"]), float(r["y"])))
    paths = {b: np.asarray(v) for b, v in rows.items()}
    bodies = {b: p[:, 1:] for b, p in paths.items()}
    times = paths[sc.agents[0].body][:, 0]
    tasks = json.loads((out / "tasks.json").read_text())["agents"]
    met = total = 0
    for a in sc.agents:
        trace = Trace(times, bodies[a.body], bodies)
        for rec in tasks[str(a.id)]:
            total += 1
            met += task_from_record(rec).robustness(trace) >= 0.0
    agents = [a.body for a in sc.agents]
    d_agents = min(
        (
            float(np.linalg.norm(bodies[a] - bodies[b], axis=-1).min())
            for i, a in enumerate(agents)
            for b in agents[i + 1 :]
        ),
        default=float("inf"),
    )
    poles = np.asarray([o.center for o in sc.obstacles])
    clear = np.asarray([o.clearance for o in sc.obstacles])
    pole_margin = min(
        float((np.linalg.norm(bodies[a][:, None] - poles[None], axis=-1) - clear).min())
        for a in agents
    )
    d_human = (
        min(float(np.linalg.norm(bodies[a] - bodies["human"], axis=-1).min()) for a in agents)
        if "human" in bodies
        else float("inf")
    )
    summary = json.loads((out / "summary.json").read_text())
    return {
        "tasks_met": met,
        "tasks": total,
        "min_agent_distance": d_agents,
        "min_pole_margin": pole_margin,
        "min_human_distance": d_human,
        "hard_violations": summary.get("hard_violations", 0),
    }


def run(path: Path, mode: str) -> dict:
    sc = load_scenario(path).with_method(mode)
    with tempfile.TemporaryDirectory() as tmp:
        fleet = InProcessFleet(sc, RunRecorder(tmp))
        with Progress(transient=True) as bar:
            task = bar.add_task(f"{sc.name} ({mode})", total=sc.steps)
            for _ in range(sc.steps):
                fleet.step()
                bar.advance(task)
        fleet.finish()
        out = judge(sc, Path(tmp))
        solve = [v for a in fleet.rec.solve_ms.values() for v in a]
        step = [v for a in fleet.rec.step_ms.values() for v in a]
    return {
        "scenario": sc.name,
        "mode": mode,
        **out,
        "solve_ms": percentiles(solve),
        "step_ms": percentiles(step),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenario", action="append", type=Path, help="scenario file (repeatable)")
    ap.add_argument(
        "--json", type=Path, default=ROOT / "benchmarks" / "results" / "method_compare.json"
    )
    args = ap.parse_args()
    paths = args.scenario or [ROOT / "scenarios" / n for n in DEFAULT]
    results = [run(p, mode) for p in paths for mode in ("paper", "safe")]
    table = Table(title="paper as written vs stlfleet default (one simulate run each)")
    for col in (
        "scenario",
        "method",
        "tasks met",
        "robots (m)",
        "pole margin (m)",
        "person (m)",
        "hard viol.",
        "solve p50/p99 (ms)",
    ):
        table.add_column(col, justify="right" if col != "scenario" else "left")
    for r in results:
        table.add_row(
            r["scenario"],
            r["mode"],
            f"{r['tasks_met']}/{r['tasks']}",
            f"{r['min_agent_distance']:.3f}",
            f"{r['min_pole_margin']:+.3f}",
            f"{r['min_human_distance']:.3f}",
            str(r["hard_violations"]),
            f"{r['solve_ms']['p50']:.1f}/{r['solve_ms']['p99']:.1f}",
        )
    Console().print(table)
    write_json(args.json, {"results": results})


if __name__ == "__main__":
    main()
