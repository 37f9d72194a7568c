"""Per-step protocol overhead and end-to-end step time of the distributed fleet (lockstep).

Runs the vineyard scenario as separate processes over Zenoh on loopback (``stlfleet run``
machinery), then reads every agent's telemetry: ``exchange_ms`` is the time from the clock
arriving at the agent to the start of its NMPC (pose wait and the two-step M-value/plan exchange),
``step_ms`` from the clock to the command going out, ``solve_ms`` the NMPC itself. The same
scenario in one process (``stlfleet simulate``) gives the in-process step time for comparison.

    python benchmarks/fleet_step.py [--steps 600]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from collections import defaultdict
from pathlib import Path

from record import write_json  # benchmarks/record.py
from rich.console import Console
from rich.table import Table

from stlfleet.launcher.run import run_fleet
from stlfleet.planner.evaluation import percentiles
from stlfleet.planner.scenario import load_scenario
from stlfleet.sim.inprocess import simulate

ROOT = Path(__file__).resolve().parents[1]


def telemetry(out: Path) -> dict[int, dict[str, list[float]]]:
    per: dict[int, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    for line in (out / "telemetry.jsonl").read_text().splitlines():
        r = json.loads(line)
        for k in ("exchange_ms", "step_ms", "solve_ms"):
            per[r["agent"]][k].append(float(r[k]))
    return per


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--scenario", type=Path, default=ROOT / "scenarios" / "vineyard.toml")
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "fleet_step.json")
    args = ap.parse_args()
    sc = load_scenario(args.scenario)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        run_fleet(args.scenario, sc, Path(tmp) / "dist", steps=args.steps)
        wall_dist = time.perf_counter() - t0
        dist = telemetry(Path(tmp) / "dist")
        t0 = time.perf_counter()
        simulate(sc, Path(tmp) / "inproc", steps=args.steps)
        wall_inproc = time.perf_counter() - t0
        inproc = telemetry(Path(tmp) / "inproc")
    results = {
        "steps": args.steps,
        "agents": len(sc.agents),
        "wall_s": {"distributed": wall_dist, "in_process": wall_inproc},
        "steps_per_s": {
            "distributed": args.steps / wall_dist,
            "in_process": args.steps / wall_inproc,
        },
        "distributed": {
            str(a): {k: percentiles(v) for k, v in d.items()} for a, d in sorted(dist.items())
        },
        "in_process": {
            str(a): {k: percentiles(v) for k, v in d.items()} for a, d in sorted(inproc.items())
        },
    }
    table = Table(title=f"fleet step, {len(sc.agents)} agents, lockstep, {args.steps} steps (ms)")
    for col in (
        "agent",
        "exchange p50",
        "exchange p99",
        "step p50",
        "step p99",
        "solve p50",
        "solve p99",
        "in-process step p50/p99",
    ):
        table.add_column(col, justify="right")
    for a, d in sorted(dist.items()):
        e, s, v = (percentiles(d[k]) for k in ("exchange_ms", "step_ms", "solve_ms"))
        ip = percentiles(inproc[a]["step_ms"])
        table.add_row(
            str(a),
            f"{e['p50']:.2f}",
            f"{e['p99']:.2f}",
            f"{s['p50']:.2f}",
            f"{s['p99']:.2f}",
            f"{v['p50']:.2f}",
            f"{v['p99']:.2f}",
            f"{ip['p50']:.2f}/{ip['p99']:.2f}",
        )
    Console().print(table)
    Console().print(
        f"steps/s: distributed {results['steps_per_s']['distributed']:.1f}, "
        f"in-process {results['steps_per_s']['in_process']:.1f}"
    )
    write_json(args.out, results)


if __name__ == "__main__":
    main()
