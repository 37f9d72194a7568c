"""P3 solve time of NMPC variants on the same recorded instances, side by side in one run.

First the scenario runs once in process with its own NMPC settings (the shipped setup), and every
P3 instance each agent solves is recorded (state, previous input, CBF slots, position bounds).
Then each variant solves every agent's recorded sequence in order with solvers of its own, so
each is warm-started from its own shifted solution, as in closed loop; the variants take turns
instance by instance, so a shared machine's load falls on all of them alike. Per variant:
CasADi's solver time and the wall time of ``NmpcSolver.solve`` (Python around the call
included) as p50/p90/p99/max,
iterations, failures (``ok`` False), the largest constraint violation of the accepted solutions
and how many exceed 1e-4, how far the first input is from the shipped setup's, and ratios against
the shipped setup. Prints a table and writes JSON.

    python benchmarks/nmpc_solve.py [--scenario FILE] [--steps N] [--variants shipped,rti,...]
        [--instances FILE.pkl]   # reuse (or save) the recorded instances

Variants (``--solver`` is an alias of ``--variants``): shipped (the scenario's [nmpc]), ipopt,
fatrop, fatrop-mu2 / fatrop-mu3 (mu_init 1e-2, the default, / 1e-3), nlp (the scenario's settings
without RTI), rti (one QP per step, no guard), rti-guard (fatrop refines when the violation
exceeds 1e-4), rti-guard-x1 (one more SQP step before fatrop), rti-soft (rti-guard that also
refines when the soft slack exceeds 0.05), rti-speed / rti-balance (rti-soft with hpipm's
speed or balance mode instead of speed_abs), soft-unconfirmed (the soft guard without the
floor the NLP confirmed, ``rti_soft_confirm`` 0), soft-fit / soft-full (the shipped setup with
each soft-slot room, ``NmpcConfig.soft_room``), rti-qp8 / 6 / 5 / 4 (hpipm stopping at
complementarity 1e-8 … 1e-4, ``hpipm_res_m``), rti-mu1 … rti-mu4 (hpipm's initial barrier
parameter 1e1 … 1e4, ``hpipm_mu0``), slack-first (stage 1's hard rows with slack like the
others', ``strict_first`` off), and ``<name>+c`` for any of them with the
functions compiled to C (``planner.codegen``, -O1; the first build per problem shape compiles,
the cache under ~/.cache/stlfleet is reused after that).
"""

from __future__ import annotations

import argparse
import math
import pickle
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

ROOT = Path(__file__).resolve().parents[1]
VIOLATION = 1e-4
SOFT_GUARD = 0.05


def variant_config(name: str, shipped: NmpcConfig) -> NmpcConfig:
    base, _, compiled = name.partition("+")
    table = {
        "shipped": {},
        "ipopt": {"solver": "ipopt"},
        "fatrop": {"solver": "fatrop"},
        "fatrop-mu2": {"solver": "fatrop", "fatrop_mu_init": 1e-2},
        "fatrop-mu3": {"solver": "fatrop", "fatrop_mu_init": 1e-3},
        "nlp": {"rti": False},
        "rti": {"rti": True, "rti_guard": math.inf, "rti_soft_guard": math.inf},
        "rti-guard": {"rti": True, "rti_guard": VIOLATION, "rti_soft_guard": math.inf},
        "rti-guard-x1": {
            "rti": True,
            "rti_guard": VIOLATION,
            "rti_extra_steps": 1,
            "rti_soft_guard": math.inf,
        },
        "rti-soft": {"rti": True, "rti_guard": VIOLATION, "rti_soft_guard": SOFT_GUARD},
        # rti-soft with hpipm's other modes (the shipped default is speed_abs)
        "rti-speed": {"rti": True, "rti_soft_guard": SOFT_GUARD, "hpipm_mode": "speed"},
        "rti-balance": {"rti": True, "rti_soft_guard": SOFT_GUARD, "hpipm_mode": "balance"},
        # the shipped setup with hpipm stopping at complementarity 1e-8 (hpipm's default), 1e-6,
        # 1e-5 or 1e-4 (``NmpcConfig.hpipm_res_m``)
        "rti-qp8": {"hpipm_res_m": 1e-8},
        "rti-qp6": {"hpipm_res_m": 1e-6},
        "rti-qp5": {"hpipm_res_m": 1e-5},
        "rti-qp4": {"hpipm_res_m": 1e-4},
        # the shipped setup with hpipm's initial barrier parameter 1e1 (hpipm's default) … 1e4
        # (``NmpcConfig.hpipm_mu0``)
        "rti-mu1": {"hpipm_mu0": 1e1},
        "rti-mu2": {"hpipm_mu0": 1e2},
        "rti-mu3": {"hpipm_mu0": 1e3},
        "rti-mu4": {"hpipm_mu0": 1e4},
        # the shipped setup with stage 1's hard rows slack like the others (w_εH,1 their only
        # guard), as before ``NmpcConfig.strict_first``
        "slack-first": {"strict_first": False},
        "soft-unconfirmed": {"rti_soft_confirm": 0},
        "soft-fit": {"soft_room": "fit"},
        "soft-full": {"soft_room": "full"},
    }
    if base not in table:
        raise SystemExit(f"unknown variant {name!r}; known: {', '.join(table)} (+c compiled)")
    kw = {k: v for k, v in table[base].items() if hasattr(shipped, k)}
    if compiled:
        kw["codegen"] = True
    return replace(shipped, **kw)


def record(scenario_path: Path, steps: int | None) -> dict:
    """Run the scenario once with its own settings and keep every agent's P3 inputs in order."""
    sc = load_scenario(scenario_path)
    seqs: dict[int, list[NmpcInput]] = {}
    owners: dict[int, NmpcSolver] = {}
    real = NmpcSolver.solve

    def spy(self: NmpcSolver, inp: NmpcInput):
        seqs.setdefault(id(self), []).append(inp)
        owners[id(self)] = self
        return real(self, inp)

    NmpcSolver.solve = spy  # type: ignore[method-assign]
    try:
        with tempfile.TemporaryDirectory() as tmp:
            fleet = InProcessFleet(sc, RunRecorder(tmp))
            n = sc.steps if steps is None else steps
            for _ in range(n):
                fleet.step()
            summary = fleet.finish()
    finally:
        NmpcSolver.solve = real  # type: ignore[method-assign]
    return {
        "scenario": scenario_path.name,
        "config": sc.nmpc,
        "pass": summary["pass"],
        "agents": [(owners[k].dynamics, seqs[k]) for k in seqs],
    }


class Variant:
    """One variant's solvers (one per agent) and what they measured."""

    def __init__(self, rec: dict, name: str) -> None:
        self.name, self.cfg = name, variant_config(name, rec["config"])
        self.solve_ms: list[float] = []
        self.wall_ms: list[float] = []
        self.iters: list[float] = []
        self.viols: list[float] = []
        self.du: list[float] = []
        self.failures = 0
        t0 = time.perf_counter()
        self.solvers = [NmpcSolver(dyn, self.cfg, time.perf_counter) for dyn, _ in rec["agents"]]
        if self.cfg.codegen:  # compile every shape the instances use before timing (cached)
            shared = self.solvers[0].codegen
            for s, (_, seq) in zip(self.solvers, rec["agents"], strict=True):
                s.codegen = shared
                for key in {s.capacity(inp) for inp in seq}:
                    for solver in (self.cfg.solver, "rti") if self.cfg.rti else (self.cfg.solver,):
                        s.variant(*key, solver=solver)
            for s in self.solvers:
                s.wait_compiled()
        self.build_s = time.perf_counter() - t0

    def solve(self, a: int, inp: NmpcInput) -> np.ndarray:
        """Solve agent ``a``'s next instance; the first input (NaN on failure)."""
        s = self.solvers[a]
        t = time.perf_counter()
        sol = s.solve(inp)
        self.wall_ms.append(1e3 * (time.perf_counter() - t))
        self.solve_ms.append(sol.solver_ms)
        self.iters.append(float(sol.iterations))
        if not sol.ok:
            self.failures += 1
            return np.full(s.dynamics.nu, np.nan)
        var = s.variant(*s.capacity(inp))
        lbw, ubw = s._bounds(inp)
        self.viols.append(s.violation(var, s._warm[0], s._param_vector(inp, var), lbw, ubw))
        return sol.U[0]

    def result(self) -> dict:
        v = np.asarray(self.viols)
        return {
            "variant": self.name,
            "instances": len(self.solve_ms),
            "build_s": self.build_s,
            "solve_ms": percentiles(self.solve_ms),
            "wall_ms": percentiles(self.wall_ms),
            "iterations": percentiles(self.iters),
            "failures": self.failures,
            "max_violation": float(v.max()) if v.size else math.nan,
            "violations_above_1e-4": int(np.sum(v > VIOLATION)),
            "du0_vs_shipped": percentiles(self.du) if self.du else None,
        }


def replay(rec: dict, names: list[str], con: Console) -> list[dict]:
    """Every variant on every instance, interleaved instance by instance (so that the load of
    a shared machine falls on all variants alike); each agent's instances in order."""
    variants = []
    for name in names:
        con.print(f"building {name} …")
        variants.append(Variant(rec, name))
    con.print("replaying …")
    for a, (_, seq) in enumerate(rec["agents"]):
        for inp in seq:
            u_ref = None
            for k, var in enumerate(variants):
                u = var.solve(a, inp)
                if k == 0:
                    u_ref = u
                elif np.all(np.isfinite(u_ref)) and np.all(np.isfinite(u)):
                    var.du.append(float(np.max(np.abs(u - u_ref))))
    return [v.result() for v in variants]


def recorded(scenario: Path, steps: int | None, instances: Path | None, con: Console) -> dict:
    """The recorded instances: read from ``instances`` when it exists, else recorded now (and
    saved there when given)."""
    if instances is not None and instances.exists():
        return pickle.loads(instances.read_bytes())
    con.print(f"recording P3 instances of {scenario.name} …")
    rec = record(scenario, steps)
    if instances is not None:
        instances.write_bytes(pickle.dumps(rec))
    return rec


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--scenario", type=Path, default=ROOT / "scenarios" / "vineyard.toml")
    ap.add_argument("--steps", type=int, default=None, help="control steps to record")
    ap.add_argument(
        "--variants",
        "--solver",
        default="shipped,fatrop-mu2,rti,rti-guard,rti-guard-x1,fatrop-mu3+c,rti+c,rti-guard+c",
    )
    ap.add_argument("--instances", type=Path, default=None, help="pickle to reuse or save")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "nmpc_solve.json")
    args = ap.parse_args()
    con = Console(width=220)
    rec = recorded(args.scenario, args.steps, args.instances, con)
    names = [s.strip() for s in args.variants.split(",") if s.strip()]
    if names[0] != "shipped":
        names.insert(0, "shipped")
    results = replay(rec, names, con)
    base = results[0]
    table = Table(title=f"P3 on {results[0]['instances']} recorded instances — {rec['scenario']}")
    cols = ["variant", "p50", "p90", "p99", "max ms", "wall p50/p99", "iter p50/p99"]
    cols += ["fail", "max viol", ">1e-4", "|Δu0| p99", "p50×", "p99×", "build s"]
    for col in cols:
        table.add_column(col, justify="right")
    for r in results:
        s, w, it = r["solve_ms"], r["wall_ms"], r["iterations"]
        r["ratio_vs_shipped"] = {k: s[k] / base["solve_ms"][k] for k in ("p50", "p90", "p99")}
        du = r["du0_vs_shipped"]
        table.add_row(
            r["variant"],
            f"{s['p50']:.2f}",
            f"{s['p90']:.2f}",
            f"{s['p99']:.2f}",
            f"{s['max']:.1f}",
            f"{w['p50']:.2f}/{w['p99']:.2f}",
            f"{it['p50']:.0f}/{it['p99']:.0f}",
            str(r["failures"]),
            f"{r['max_violation']:.1e}",
            str(r["violations_above_1e-4"]),
            "—" if du is None else f"{du['p99']:.3f}",
            f"{r['ratio_vs_shipped']['p50']:.2f}",
            f"{r['ratio_vs_shipped']['p99']:.2f}",
            f"{r['build_s']:.1f}",
        )
    con.print(table)
    doc = {
        "scenario": rec["scenario"],
        "recorded_run_pass": rec["pass"],
        "results": results,
    }
    write_json(args.out, doc)


if __name__ == "__main__":
    main()
