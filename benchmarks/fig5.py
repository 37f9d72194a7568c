"""Fig. 5 of the paper: computation time per planning step, distributed vs centralized.

Runs the scenario (the vineyard by default) once with every agent solving its own P3
(``simulate``, the paper's method) and once with one joint P3 over all agents
(``simulate --planner centralized``), both in one process, and reads ``solve_ms`` (the solver's
own time) of every agent step from ``telemetry.jsonl``. Three series:

* each agent, distributed — every agent's solve of every step;
* distributed, max over agents per step — what the fleet waits for before it can move on;
* centralized — the joint solve of each step.

Writes a CDF plot (PNG) and JSON with p50/p90/p99/max of each series and the ratio of medians
(centralized ÷ distributed per-step max), and prints a table.

    python benchmarks/fig5.py [--steps N] [--png benchmarks/results/fig5.png]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from collections import defaultdict
from dataclasses import replace
from pathlib import Path

import numpy as np
from record import write_json  # benchmarks/record.py
from rich.console import Console
from rich.table import Table

from stlfleet.planner.evaluation import percentiles
from stlfleet.planner.scenario import load_scenario
from stlfleet.sim.inprocess import simulate

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"

SERIES = {
    "per_agent_distributed": "each agent, distributed",
    "max_distributed": "distributed, max over agents per step",
    "centralized": "centralized (joint P3)",
}


def solve_ms_by_step(out: Path) -> dict[int, dict[int, float]]:
    """step → agent → solve_ms of a run's telemetry."""
    per: dict[int, dict[int, float]] = defaultdict(dict)
    for line in (out / "telemetry.jsonl").read_text().splitlines():
        r = json.loads(line)
        per[int(r["step"])][int(r["agent"])] = float(r["solve_ms"])
    return per


def series(dist: Path, cent: Path) -> dict[str, list[float]]:
    """The three samples of Fig. 5 from the two runs' artefacts."""
    d, c = solve_ms_by_step(dist), solve_ms_by_step(cent)
    return {
        "per_agent_distributed": [v for k in sorted(d) for v in d[k].values()],
        "max_distributed": [max(d[k].values()) for k in sorted(d)],
        # every agent reports the joint solve of its step: one value per step
        "centralized": [max(c[k].values()) for k in sorted(c)],
    }


def plot_cdf(samples: dict[str, list[float]], png: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for key, label in SERIES.items():
        v = np.sort(np.asarray(samples[key], float))
        ax.step(v, np.arange(1, v.size + 1) / v.size, where="post", label=label)
    ax.set_xscale("log")
    ax.set_xlabel("computation time per planning step (ms, solver time)")
    ax.set_ylabel("CDF")
    ax.set_ylim(0.0, 1.0)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(loc="lower right")
    ax.set_title(title)
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=150)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--scenario", type=Path, default=ROOT / "scenarios" / "vineyard.toml")
    ap.add_argument("--steps", type=int, default=None, help="default: the whole scenario")
    ap.add_argument("--png", type=Path, default=RESULTS / "fig5.png")
    ap.add_argument("--out", type=Path, default=RESULTS / "fig5.json")
    ap.add_argument("--keep", type=Path, default=None, help="keep both runs' artefacts here")
    args = ap.parse_args()
    # both planners solve their P3 as an NLP (fatrop), as in the paper: the joint problem has no
    # real-time-iteration variant, so the distributed one runs without it too
    sc = load_scenario(args.scenario)
    sc = replace(sc, nmpc=replace(sc.nmpc, rti=False))
    with tempfile.TemporaryDirectory() as tmp:
        base = args.keep or Path(tmp)
        runs, wall, passed = {}, {}, {}
        for planner in ("distributed", "centralized"):
            runs[planner] = base / planner
            t0 = time.perf_counter()
            summary = simulate(sc, runs[planner], steps=args.steps, planner=planner)
            wall[planner] = time.perf_counter() - t0
            passed[planner] = bool(summary["pass"])
        samples = series(runs["distributed"], runs["centralized"])
    stats = {k: percentiles(v) for k, v in samples.items()}
    ratio = stats["centralized"]["p50"] / stats["max_distributed"]["p50"]
    steps = len(samples["centralized"])
    plot_cdf(
        samples,
        args.png,
        f"{sc.name}: {len(sc.agents)} agents, {steps} steps, median ratio {ratio:.2f}",
    )
    table = Table(title=f"Fig. 5, {sc.name}, {steps} steps: solve time per planning step (ms)")
    for col in ("series", "n", "p50", "p90", "p99", "max"):
        table.add_column(col, justify="right" if col != "series" else "left")
    for key, label in SERIES.items():
        s = stats[key]
        table.add_row(
            label,
            str(len(samples[key])),
            *(f"{s[p]:.2f}" for p in ("p50", "p90", "p99", "max")),
        )
    console = Console()
    console.print(table)
    console.print(
        f"ratio of medians, centralized ÷ distributed per-step max: {ratio:.2f}; "
        f"runs passed: distributed {passed['distributed']}, centralized {passed['centralized']}"
    )
    doc = {
        "scenario": sc.name,
        "steps": steps,
        "agents": len(sc.agents),
        "solver": sc.nmpc.solver,
        "solve_ms": stats,
        "ratio_of_medians": ratio,
        "wall_s": wall,
        "passed": passed,
    }
    console.print(f"wrote {args.png}")
    write_json(args.out, doc)


if __name__ == "__main__":
    main()
