"""Per-step NMPC solve time on the vineyard scenario (the in-process fleet, real exchange).

Prints p50/p90/p99/max of every agent's P3 solve (CasADi's own wall time for the NLP) and of the
whole agent step (slots, solve, fallbacks), the iteration counts and the fallbacks, and writes them
as JSON. Solver variants are compared as ratios within one run.

    python benchmarks/nmpc_solve.py [--scenario FILE] [--steps N] [--solver ipopt,fatrop]
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.progress import Progress
from rich.table import Table
from stlfleet.planner.evaluation import percentiles
from stlfleet.planner.scenario import load_scenario
from stlfleet.runlog.write import RunRecorder
from stlfleet.sim.inprocess import InProcessFleet

ROOT = Path(__file__).resolve().parents[1]


def run_variant(scenario_path: Path, solver: str, steps: int | None) -> dict:
    sc = load_scenario(scenario_path)
    sc = replace(sc, nmpc=replace(sc.nmpc, solver=solver))
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        fleet = InProcessFleet(sc, RunRecorder(tmp))
        build_s = time.perf_counter() - t0
        n = sc.steps if steps is None else steps
        with Progress(transient=True) as bar:
            task = bar.add_task(f"{solver}", total=n)
            for _ in range(n):
                fleet.step()
                bar.advance(task)
        summary = fleet.finish()
        rec = fleet.rec
        solve = [v for a in rec.solve_ms.values() for v in a]
        step = [v for a in rec.step_ms.values() for v in a]
        iters = [float(v) for a in rec.iterations.values() for v in a]
    return {
        "solver": solver,
        "steps": n,
        "agents": len(sc.agents),
        "build_s": build_s,
        "solve_ms": percentiles(solve),
        "step_ms": percentiles(step),
        "iterations": percentiles(iters),
        "mean_iterations": float(np.mean(iters)),
        "per_agent_solve_ms": {str(a): percentiles(v) for a, v in rec.solve_ms.items()},
        "fallbacks": {str(a): n for a, n in rec.failures.items()},
        "pass": summary["pass"],
    }


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--scenario", type=Path, default=ROOT / "scenarios" / "vineyard.toml")
    ap.add_argument(
        "--steps", type=int, default=None, help="control steps (default: whole scenario)"
    )
    ap.add_argument("--solver", default="ipopt", help="comma-separated: ipopt,fatrop")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "nmpc_solve.json")
    args = ap.parse_args()
    results = [run_variant(args.scenario, s.strip(), args.steps) for s in args.solver.split(",")]
    table = Table(title=f"P3 solve per agent step — {args.scenario.name}")
    for col in (
        "solver",
        "solve p50",
        "p90",
        "p99",
        "max (ms)",
        "step p99 (ms)",
        "iter p50/p99",
        "fallbacks",
        "pass",
    ):
        table.add_column(col, justify="right")
    for r in results:
        s = r["solve_ms"]
        table.add_row(
            r["solver"],
            f"{s['p50']:.2f}",
            f"{s['p90']:.2f}",
            f"{s['p99']:.2f}",
            f"{s['max']:.1f}",
            f"{r['step_ms']['p99']:.2f}",
            f"{r['iterations']['p50']:.0f}/{r['iterations']['p99']:.0f}",
            str(sum(r["fallbacks"].values())),
            str(r["pass"]),
        )
    Console().print(table)
    if len(results) > 1:
        base = results[0]["solve_ms"]
        for r in results[1:]:
            ratios = {k: r["solve_ms"][k] / base[k] for k in ("p50", "p99")}
            name = f"{r['solver']} / {results[0]['solver']}"
            Console().print(f"{name}: p50 ×{ratios['p50']:.2f}, p99 ×{ratios['p99']:.2f}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    doc = {"machine": platform.platform(), "processor": platform.processor(), "results": results}
    args.out.write_text(json.dumps(doc, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
