"""What building P3 instances ahead of need (``NmpcSolver.prepare`` / ``defer_builds``) buys.

On recorded P3 instances of a scenario (as ``benchmarks/nmpc_solve.py`` records them: one run in
process with the scenario's own settings) this measures:

1. **build** — the time to build one instance per solver (rti, fatrop, ipopt) and all three on
   one ``NmpcSolver`` for a small and the full slot capacity, on this thread with nothing else
   running (the least of three tries);
2. **first need** — each agent's sequence replayed by a solver that builds on first use (as
   ``stlfleet simulate``) and by one that was prepared (full capacity built before) and defers
   builds, one queued build after each solve (as an agent builds between steps): the wall time
   of ``solve`` at every step whose capacity had not been needed before, the slowest step
   overall, and how many solves ran padded or while a build was queued. ``--period`` paces the
   replay like the 10 Hz loop (sleep to the next period; 0: back to back);
3. **padded vs exact** — every instance solved by a solver with every capacity it needs built
   (exact) and by one that only has the full capacity (every input padded), side by side
   instance by instance, each warm-started from its own solutions: solve time (CasADi's and the
   wall time of ``solve``) p50/p90/p99/max and how far the padded solution is from the exact
   one (first input and the whole plan); with ``--refine SOLVER`` every instance is solved by
   that NLP solver alone (no RTI, no retry), as the guard's refine solves it;
4. **fleet** (``--sections fleet``) — the scenario itself in process, as shipped and with every
   agent's solver prepared and deferring: the step time at each first need, every step's, and
   whether the run passes (each agent builds one queued instance after every step).

Builds never run on a second thread: CasADi is not thread-safe (``planner.nmpc``).

An ``NmpcSolver`` without ``defer_builds`` (an older checkout on ``sys.path``) runs the baseline
of 1. and 2. alone.

    python benchmarks/nmpc_prebuild.py [--scenario FILE] [--steps N] [--instances FILE.pkl]
        [--period S] [--agents 0,2] [--limit N] [--sections build,first,padded,fleet]
        [--refine fatrop|ipopt]
        [--out FILE.json]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from record import write_json  # benchmarks/record.py
from rich.console import Console
from rich.table import Table

from stlfleet.planner.evaluation import percentiles
from stlfleet.planner.nmpc import NmpcConfig, NmpcInput, NmpcSolver
from stlfleet.planner.scenario import load_scenario
from stlfleet.runlog.write import RunRecorder
from stlfleet.sim.inprocess import InProcessFleet

sys.path.insert(0, str(Path(__file__).resolve().parent))
from nmpc_solve import recorded  # the same recorder as the solver comparison

ROOT = Path(__file__).resolve().parents[1]


def builds(rec: dict, cfg: NmpcConfig) -> list[dict]:
    dyn = rec["agents"][0][0]
    out = []
    for size in ((4, 2), (cfg.n_hard, cfg.n_soft)):
        for name in ("rti", "fatrop", "ipopt", "rti+fatrop+ipopt"):
            ms = []
            for _ in range(3):  # the least of three: a shared machine's load only adds
                s = NmpcSolver(dyn, cfg)
                t = time.perf_counter()
                for one in name.split("+"):
                    s.variant(*size, solver=one)
                ms.append(1e3 * (time.perf_counter() - t))
            out.append({"size": size, "solver": name, "ms": min(ms), "ms_all": ms})
    return out


def first_need(rec: dict, cfg: NmpcConfig, deferred: bool, period: float) -> dict:
    """Replay every agent's sequence with a fresh solver; wall ms of each solve."""
    walls, first, during, slow = [], [], [], []
    prepare_ms, padded, in_solve = 0.0, 0, 0
    for dyn, seq in rec["agents"]:
        s = NmpcSolver(dyn, cfg)
        if deferred:
            t = time.perf_counter()
            s.prepare()
            prepare_ms += 1e3 * (time.perf_counter() - t)
            s.defer_builds()
        seen: set[tuple[int, int]] = set()
        due = time.perf_counter()
        for inp in seq:
            key = s.capacity(inp)
            busy = bool(getattr(s, "pending_builds", ()))
            t = time.perf_counter()
            s.solve(inp)
            ms = 1e3 * (time.perf_counter() - t)
            walls.append(ms)
            if busy:
                during.append(ms)
            if key not in seen:
                seen.add(key)
                first.append({"capacity": key, "ms": ms})
            slow.append((ms, len(walls) - 1, busy, key))
            if deferred:  # as an agent does after its command is out: one queued build
                s.build_pending(limit=1)
            if period > 0:
                due += period
                time.sleep(max(0.0, due - time.perf_counter()))
        if deferred:
            s.build_pending(limit=len(s.pending_builds))
        padded += getattr(s, "padded_solves", 0)
        in_solve += getattr(s, "builds_in_solve", -1)  # -1: not counted (older NmpcSolver)
    return {
        "mode": "prepared + deferred" if deferred else "build on first use",
        "prepare_ms": prepare_ms,
        "wall_ms": percentiles(walls),
        "first_need_ms": percentiles([f["ms"] for f in first]),
        "first_need": first,
        "wall_ms_while_building": percentiles(during),
        "solves_while_building": len(during),
        "padded_solves": padded,
        "builds_in_solve": in_solve,
        "slowest": [
            {"ms": ms, "solve": i, "while_building": busy, "capacity": key}
            for ms, i, busy, key in sorted(slow, reverse=True)[:5]
        ],
    }


def padded_vs_exact(rec: dict, cfg: NmpcConfig) -> dict:
    stats: dict[str, dict[str, list[float]]] = {
        m: {"solve": [], "wall": []} for m in ("exact", "padded")
    }
    du, dx, fail = [], [], {"exact": 0, "padded": 0}
    for dyn, seq in rec["agents"]:
        exact, padded = NmpcSolver(dyn, cfg), NmpcSolver(dyn, cfg)
        exact.prepare(sorted({exact.capacity(inp) for inp in seq}))
        padded.prepare()
        padded.defer_builds()  # never built: every input padded
        for inp in seq:
            sols = {}
            for name, s in (("exact", exact), ("padded", padded)):
                t = time.perf_counter()
                sols[name] = s.solve(inp)
                stats[name]["wall"].append(1e3 * (time.perf_counter() - t))
                stats[name]["solve"].append(sols[name].solver_ms)
                fail[name] += not sols[name].ok
            if sols["exact"].ok and sols["padded"].ok:
                du.append(float(np.max(np.abs(sols["exact"].U[0] - sols["padded"].U[0]))))
                dx.append(float(np.max(np.abs(sols["exact"].X - sols["padded"].X))))
        assert exact.builds_in_solve == 0 and padded.builds_in_solve == 0
    return {
        "instances": len(stats["exact"]["wall"]),
        **{f"{m}_{k}_ms": percentiles(v) for m, by in stats.items() for k, v in by.items()},
        "failures": fail,
        "du0_padded_vs_exact": percentiles(du),
        "dX_padded_vs_exact": percentiles(dx),
    }


def fleet(path: Path, deferred: bool, steps: int | None) -> dict:
    """The scenario in process (lockstep), as shipped or with every agent's solver prepared and
    deferring its builds: the step time (telemetry ``step_ms``) of each step whose solve needed
    a capacity that agent had not needed before, every step's, and whether the run passes."""
    sc = load_scenario(path)
    calls: list[tuple[int, tuple[int, int], float]] = []  # (agent, capacity, solve ms)
    owner: dict[int, int] = {}
    real = NmpcSolver.solve

    def timed(self: NmpcSolver, inp: NmpcInput):
        t = time.perf_counter()
        sol = real(self, inp)
        calls.append((owner[id(self)], self.capacity(inp), 1e3 * (time.perf_counter() - t)))
        return sol

    NmpcSolver.solve = timed  # type: ignore[method-assign]
    t_prepare = 0.0
    try:
        with tempfile.TemporaryDirectory() as tmp:
            run = InProcessFleet(sc, RunRecorder(tmp))
            for aid, drv in run.drivers.items():
                owner[id(drv.node.planner.solver)] = aid
                if deferred:
                    t = time.perf_counter()
                    drv.node.planner.solver.prepare()
                    t_prepare += time.perf_counter() - t
                    drv.node.planner.solver.defer_builds()
            n = sc.steps if steps is None else steps
            step_of: dict[int, list[int]] = {}
            for k in range(n):
                before = len(calls)
                run.step()
                if deferred:  # between steps, as each agent process does in real time
                    for drv in run.drivers.values():
                        drv.node.planner.solver.build_pending(limit=1)
                for c in calls[before:]:
                    step_of.setdefault(c[0], []).append(k)
            summary = run.finish()
            rows = [json.loads(line) for line in (Path(tmp) / "telemetry.jsonl").open()]
    finally:
        NmpcSolver.solve = real  # type: ignore[method-assign]
    step_ms = {(r["agent"], r["step"]): r["step_ms"] for r in rows}
    seen: set[tuple[int, tuple[int, int]]] = set()
    first, index = [], dict.fromkeys(step_of, 0)
    for aid, key, ms in calls:
        k = step_of[aid][index[aid]]
        index[aid] += 1
        if (aid, key) not in seen:
            seen.add((aid, key))
            first.append(
                {
                    "agent": aid,
                    "step": k,
                    "capacity": key,
                    "solve_ms": ms,
                    "step_ms": step_ms.get((aid, k), math.nan),
                }
            )
    return {
        "mode": "prepared + deferred" if deferred else "as shipped (build on first use)",
        "pass": summary["pass"],
        "prepare_s": t_prepare,
        "step_ms": percentiles(list(step_ms.values())),
        "first_need_step_ms": percentiles([f["step_ms"] for f in first]),
        "first_need_solve_ms": percentiles([f["solve_ms"] for f in first]),
        "first_need": first,
    }


def show_fleet(con: Console, doc: dict) -> None:
    t = Table(title="the scenario in process: step_ms (telemetry)")
    for col in ("mode", "pass", "prepare s", "first-need step p50/max", "all steps p50/p99/max"):
        t.add_column(col, justify="right")
    for r in doc["fleet"]:
        f, a = r["first_need_step_ms"], r["step_ms"]
        t.add_row(
            r["mode"],
            str(r["pass"]),
            f"{r['prepare_s']:.2f}",
            f"{f['p50']:.0f}/{f['max']:.0f}",
            f"{a['p50']:.1f}/{a['p99']:.1f}/{a['max']:.0f}",
        )
    con.print(t)


def show(con: Console, doc: dict) -> None:
    if "build" in doc:
        show_builds(con, doc)
    if "first_need" in doc:
        show_first(con, doc)
    if "padded_vs_exact" in doc:
        show_padded(con, doc)
    if "fleet" in doc:
        show_fleet(con, doc)


def show_builds(con: Console, doc: dict) -> None:
    t = Table(title="build one instance (ms)")
    for col in ("capacity", "solver", "ms"):
        t.add_column(col, justify="right")
    for b in doc["build"]:
        t.add_row(str(tuple(b["size"])), b["solver"], f"{b['ms']:.0f}")
    con.print(t)


def show_first(con: Console, doc: dict) -> None:
    t = Table(title=f"first need of a capacity — period {doc['period']} s")
    cols = ["mode", "prepare ms", "first-need p50/max", "wall p50/p99/max", "while building"]
    for col in (*cols, "padded", "built in solve"):
        t.add_column(col, justify="right")
    for r in doc["first_need"]:
        f, w, d = r["first_need_ms"], r["wall_ms"], r["wall_ms_while_building"]
        t.add_row(
            r["mode"],
            f"{r['prepare_ms']:.0f}",
            f"{f['p50']:.1f}/{f['max']:.1f}",
            f"{w['p50']:.2f}/{w['p99']:.2f}/{w['max']:.1f}",
            f"{r['solves_while_building']}: p50 {d['p50']:.2f} max {d['max']:.1f}",
            str(r["padded_solves"]),
            str(r["builds_in_solve"]),
        )
    con.print(t)
    for r in doc["first_need"]:
        top = ", ".join(
            f"{x['ms']:.0f}{' (building)' if x['while_building'] else ''}" for x in r["slowest"]
        )
        con.print(f"{r['mode']}: slowest solves ms {top}")


def show_padded(con: Console, doc: dict) -> None:
    pv = doc["padded_vs_exact"]
    t = Table(title=f"padded vs exact on {pv['instances']} instances (ms)")
    for col in ("", "solve p50", "p90", "p99", "max", "wall p50", "p99", "failures"):
        t.add_column(col, justify="right")
    for m in ("exact", "padded"):
        s, w = pv[f"{m}_solve_ms"], pv[f"{m}_wall_ms"]
        t.add_row(
            m,
            *(f"{s[k]:.2f}" for k in ("p50", "p90", "p99", "max")),
            f"{w['p50']:.2f}",
            f"{w['p99']:.2f}",
            str(pv["failures"][m]),
        )
    con.print(t)
    du, dx = pv["du0_padded_vs_exact"], pv["dX_padded_vs_exact"]
    con.print(
        f"|Δu0| padded vs exact p50 {du['p50']:.1e} p99 {du['p99']:.1e} max {du['max']:.1e}; "
        f"|ΔX| p99 {dx['p99']:.1e} max {dx['max']:.1e}"
    )


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--scenario", type=Path, default=ROOT / "scenarios" / "vineyard.toml")
    ap.add_argument("--steps", type=int, default=None, help="control steps to record")
    ap.add_argument("--instances", type=Path, default=None, help="pickle to reuse or save")
    ap.add_argument("--period", type=float, default=0.0, help="s between solves (0: no pause)")
    ap.add_argument("--agents", default="", help="agent indices to replay (e.g. 0,2; all)")
    ap.add_argument("--limit", type=int, default=0, help="instances per agent (0: all)")
    ap.add_argument(
        "--refine",
        default="",
        choices=("", "fatrop", "ipopt"),
        help="padded vs exact with this NLP solver alone, as the RTI guard's refine",
    )
    ap.add_argument("--sections", default="build,first,padded", help="which measurements")
    ap.add_argument(
        "--out", type=Path, default=ROOT / "benchmarks" / "results" / "nmpc_prebuild.json"
    )
    args = ap.parse_args()
    want = set(args.sections.split(","))
    con = Console(width=160)
    if want == {"fleet"}:
        rec = {"scenario": args.scenario.name, "config": load_scenario(args.scenario).nmpc}
        rec["agents"] = []
    else:
        rec = recorded(args.scenario, args.steps, args.instances, con)
    if args.agents:
        rec["agents"] = [rec["agents"][int(i)] for i in args.agents.split(",")]
    if args.limit:
        rec["agents"] = [(dyn, seq[: args.limit]) for dyn, seq in rec["agents"]]
    cfg = rec["config"]
    doc = {
        "scenario": rec["scenario"],
        "period": args.period,
        "config": {"rti": cfg.rti, "solver": cfg.solver, "retry": cfg.retry_solver},
    }
    doc["instances"] = [len(seq) for _, seq in rec["agents"]]
    if "build" in want:
        con.print("builds …")
        doc["build"] = builds(rec, cfg)
    if "first" in want:
        con.print("first need …")
        # (an older NmpcSolver without deferral: the baseline alone)
        modes = (False, True) if hasattr(NmpcSolver, "defer_builds") else (False,)
        doc["first_need"] = [first_need(rec, cfg, d, args.period) for d in modes]
    if "padded" in want:
        con.print("padded vs exact …")
        pcfg = replace(cfg, rti=False, solver=args.refine, retry_solver="") if args.refine else cfg
        doc["padded_vs_exact"] = padded_vs_exact(rec, pcfg)
        doc["padded_vs_exact"]["solver"] = args.refine or "the scenario's chain"
    if "fleet" in want:  # the scenario itself, not the recorded instances
        con.print("the scenario in process …")
        doc["fleet"] = [fleet(args.scenario, d, args.steps) for d in (False, True)]
    show(con, doc)
    write_json(args.out, doc)


if __name__ == "__main__":
    main()
