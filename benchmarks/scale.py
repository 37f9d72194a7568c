"""How many robots run in real time here: the distributed fleet at N agents against the
centralized planner.

For every N a scenario is generated (``stlfleet generate --agents N --seed S``) and run as a
fleet of processes over Zenoh on loopback in real time (``stlfleet run --realtime``: the
simulator ticks the clock every Δt whether the agents are done or not). Every agent's
``telemetry.jsonl`` row gives its ``solve_ms`` (the NMPC), ``step_ms`` (its own time from the
clock to ``cmd_vel``) and ``exchange_ms`` (clock to the NMPC start: pose wait and the two-step
M-value/plan exchange), ``pose_ms`` (the pose wait alone: the motion-capture path through the
gateway) and whether the exchange was complete by its deadline (``late_mvalues``,
``late_plans``); ``exchange_late_rate`` is the fraction of agent steps that planned with an
M-value or a plan still missing. A fleet step *misses its deadline* when an agent that had already
joined produced no command for it (it was still busy with an earlier step, so it skipped this
one) or took longer than Δt; ``deadline_miss_rate`` is the missed fraction of the fleet steps
after every agent's first step, ``steady_deadline_miss_rate`` the same after ``--warmup`` s of
mission (the first solves and the first builds of each problem size fall in the warm-up).
Before each run it measures how fast the machine plans (``speed_probe_ms``: the in-process
agent step p50 of 40 steps of the vineyard, ``benchmarks/record.py``): a shared machine's speed
swings by 2× and more with its host's load, and the probe tells runs measured at different speeds
apart.

On loopback the benchmark also reads from ``/proc`` the CPU that every process of the fleet
used after the warm-up (``cpu``: the agents' cores, all processes' cores, the CPU of one agent
step). It tells a fleet short of CPU from one held up by the protocol: every agent plans right
after the same tick, so N agents need N times the CPU of an agent step within each step, on the
machine's cores, while the exchange of the slowest neighbours is still going on. In one run on
this machine at full speed, at 3 agents the fleet used 0.16 of two cores and the exchange p99
was 4.8 ms; at 10 it used 0.66, at 5.5 ms of CPU per agent step (3.6 at 3 agents), and the
exchange p99 was 41 ms (about twice the CPU while the machine was slow: README, "How many robots
one machine runs").

The centralized planner (one joint P3, in one process) solves ``--central-steps`` steps of the
same scenario for as long as a step stays under ``--central-limit`` seconds.

``--graph radius,complete`` runs each N with both communication graphs of the generator: a
radius graph (an agent listens only to the robots that can come near within the horizon) and the
complete graph (every agent hears every other); the first one given is the one plotted and the
largest N is judged on.

``--network loopback,netns`` runs each N on both networks: ``netns`` puts every agent in a
Linux network namespace of its own, joined to the simulator's by a veth pair and a bridge (the
benchmark creates and removes them; root), so the exchange crosses a real network stack;
``exchange_ms`` p99 then measures the protocol's overhead from the clock to the NMPC start.

``--repeat K`` runs each of them K times: on a shared machine one run's miss rate swings with
the load (the same 16-robot fleet missed 0 % and 25 % of its steps in runs minutes apart), so the
largest N is judged on the median run, and the JSON says how many runs of each N were under 1 %.

Prints a table, writes JSON with one entry per N (and run) and plots time against N (PNG).

    python benchmarks/scale.py [--agents 3,6,10,16,32] [--steps 250] [--warmup 5] [--seed 0]
        [--network loopback[,netns]] [--graph radius[,complete]] [--repeat K] [--runs DIR]
        [--json benchmarks/results/scale.json] [--png benchmarks/results/scale.png]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

from fleet_ab import cpu_by_kind  # benchmarks/fleet_ab.py
from fleet_ab import rows as telemetry_rows
from record import speed_probe, write_json  # benchmarks/record.py
from rich.console import Console
from rich.table import Table

from stlfleet.launcher.run import run_fleet
from stlfleet.planner.evaluation import percentiles
from stlfleet.planner.generate import GRAPHS, generate
from stlfleet.planner.scenario import load_scenario
from stlfleet.protocol import codec
from stlfleet.protocol.messages import Clock, CmdVel, MValue, Plan, Pose
from stlfleet.sim.inprocess import simulate

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"


def read_telemetry(out: Path) -> list[dict[str, Any]]:
    path = out / "telemetry.jsonl"
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def deadline_misses(
    rows: list[dict[str, Any]], n_agents: int, dt: float, warmup: float = 0.0
) -> tuple[int, int]:
    """(missed, counted) fleet steps: a step counts from the first one every agent has run and
    ``warmup`` s of mission time on; it is missed when an agent has no row for it (skipped:
    still busy) or its step took > Δt."""
    by_step: dict[int, dict[int, float]] = defaultdict(dict)
    for r in rows:
        by_step[int(r["step"])][int(r["agent"])] = float(r["step_ms"])
    first: dict[int, int] = {}
    for k in sorted(by_step):
        for a in by_step[k]:
            first.setdefault(a, k)
    if len(first) < n_agents:
        return len(by_step), len(by_step)  # an agent never stepped: every step is short of it
    start, last = max(max(first.values()), round(warmup / dt)), max(by_step)
    if start > last:
        return 0, 0
    missed = 0
    for k in range(start, last + 1):
        step = by_step.get(k, {})
        if len(step) < n_agents or max(step.values()) > 1e3 * dt:
            missed += 1
    return missed, last - start + 1


def run_in_namespaces(path: Path, out: Path, steps: int, n: int) -> dict[str, Any]:
    """``stlfleet run --realtime`` with the launcher, sim, gateway and console in a hub
    namespace and every agent in a namespace of its own; the run's summary."""
    sys.path.insert(0, str(ROOT))
    from tests.faults.netns import SUBNET, hosts, why_no_namespaces

    why = why_no_namespaces()
    if why:
        raise SystemExit(f"--network netns: {why}")
    sc = load_scenario(path)
    with hosts(tuple(a.id for a in sc.agents)) as h:
        cmd = ["ip", "netns", "exec", h.hub, sys.executable, "-m", "stlfleet", "run", str(path)]
        cmd += ["--realtime", "--steps", str(steps), "--out", str(out), "-q", "--no-record"]
        cmd += ["--hub-ip", f"{SUBNET}.1", *h.places()]
        subprocess.run(cmd, cwd=ROOT, capture_output=True, timeout=600 + 20 * n)
    summary = out / "summary.json"
    return json.loads(summary.read_text()) if summary.exists() else {"failure": "no summary"}


class FleetLoad:
    """The CPU the fleet of processes used in the steady part of a loopback run: every process
    of the launcher (this one) and its children, read from ``/proc`` when the agents' telemetry
    reaches ``start_rows`` rows (the warm-up is over) and ``window_s`` s of real time later.
    ``*_cores`` is CPU seconds per second; ``agent_step_cpu_ms`` the CPU of one agent step,
    from the telemetry rows written in between."""

    def __init__(self, out: Path, start_rows: int, window_s: float) -> None:
        self.out, self.start_rows, self.window_s = out, start_rows, window_s
        self._done = threading.Event()
        self._marks: list[tuple[float, int, dict[str, float]]] = []
        self._thread = threading.Thread(target=self._watch, name="fleet-load", daemon=True)

    def __enter__(self) -> FleetLoad:
        self._thread.start()
        return self

    def __exit__(self, *_exc: object) -> None:
        self._done.set()
        self._thread.join(5.0)

    def _mark(self) -> None:
        self._marks.append((time.monotonic(), telemetry_rows(self.out), cpu_by_kind(os.getpid())))

    def _watch(self) -> None:
        while telemetry_rows(self.out) < self.start_rows:
            if self._done.wait(0.2):
                return
        self._mark()
        if not self._done.wait(self.window_s):
            self._mark()

    def figures(self) -> dict[str, Any] | None:
        """Cores used (by the agents, by every process) and CPU per agent step; None unless
        the run lasted the whole window after its warm-up."""
        if len(self._marks) < 2:
            return None
        (w0, n0, c0), (w1, n1, c1) = self._marks
        if n1 <= n0:
            return None
        agent = c1.get("agent", 0.0) - c0.get("agent", 0.0)
        return {
            "window_s": w1 - w0,
            "agent_cores": agent / (w1 - w0),
            "all_cores": (sum(c1.values()) - sum(c0.values())) / (w1 - w0),
            "agent_step_cpu_ms": 1e3 * agent / (n1 - n0),
        }


def run_distributed(
    path: Path,
    out: Path,
    steps: int,
    n: int,
    warmup: float,
    network: str = "loopback",
    graph: str = "radius",
) -> dict[str, Any]:
    sc = load_scenario(path)
    probe_ms = speed_probe()
    t0 = time.perf_counter()
    if network == "netns":
        summary = run_in_namespaces(path, out, steps, n)
        load = None
    else:
        # the steady window: from the warm-up's end to 3 s before the last step
        window = max(steps * sc.nmpc.dt - warmup - 3.0, 1.0)
        with FleetLoad(out, n * round(warmup / sc.nmpc.dt), window) as watch:
            summary = run_fleet(
                path,
                sc,
                out,
                realtime=True,
                steps=steps,
                record=False,
                startup_timeout=60.0 + 8.0 * n,
            )
        load = watch.figures()
    wall = time.perf_counter() - t0
    rows = read_telemetry(out)
    missed, counted = deadline_misses(rows, n, sc.nmpc.dt)
    steady, steady_counted = deadline_misses(rows, n, sc.nmpc.dt, warmup)

    def col(key: str) -> list[float]:
        return [float(r[key]) for r in rows]

    entry: dict[str, Any] = {
        "agents": n,
        "network": network,
        "graph": graph,
        "dt_s": sc.nmpc.dt,
        "steps": steps,
        # the in-process vineyard agent step p50 just before the run: how fast the machine was
        "speed_probe_ms": probe_ms,
        "rows": len(rows),
        "wall_s": wall,
        "solve_ms": percentiles(col("solve_ms")),
        "step_ms": percentiles(col("step_ms")),
        "exchange_ms": percentiles(col("exchange_ms")),
        "pose_ms": percentiles(col("pose_ms")),
        "exchange_late_rate": (
            sum(r["late_mvalues"] > 0 or r["late_plans"] > 0 for r in rows) / len(rows)
            if rows
            else 0.0
        ),
        "fleet_steps": counted,
        "deadline_misses": missed,
        "deadline_miss_rate": missed / counted if counted else 1.0,
        "warmup_s": warmup,
        "steady_deadline_misses": steady,
        "steady_deadline_miss_rate": steady / steady_counted if steady_counted else 1.0,
        "hard_violations": sum(r["status"] == "hard_violation" for r in rows),
        # loopback only: the CPU the fleet used after the warm-up (None across namespaces)
        "cpu": load,
        "run_failure": summary.get("failure", ""),
    }
    return entry


def run_centralized(path: Path, out: Path, steps: int, limit_s: float) -> dict[str, Any] | None:
    """The joint solve per step (ms) over ``steps`` steps, or None when the first step took
    longer than ``limit_s``."""
    sc = load_scenario(path)
    probe = simulate(sc, out / "probe", steps=1, planner="centralized")
    first = probe.get("centralized", {}).get("solve_ms", {}).get("max", float("inf"))
    if first > 1e3 * limit_s:
        return None
    summary = simulate(sc, out / "run", steps=steps, planner="centralized")
    return dict(summary["centralized"]["solve_ms"])


def message_sizes(horizon: int) -> dict[str, int]:
    """Bytes on the wire of each message an agent sends or takes in every step, as the codec
    packs them for a horizon of ``horizon`` stages: the M-value with the three terms of eq. 22,
    a ranking of ten agents and the plan of the step before, which neighbours take from it (the
    plan alone goes to viewers and recorders)."""
    xs = tuple(0.1 * k + 0.123456789 for k in range(horizon + 1))
    plan = Plan(12, 122, 12.2, 0.1, xs, xs)
    terms = {"M1": 1.5, "M2": 2.5, "M3": 0.5}
    order = tuple(range(1, 11))
    samples = {
        "clock": Clock(12.3, 123, 0.1, False),
        "pose": Pose("agent12", 12.3, 1.23456789, 2.3456789, 0.3456789, 1234),
        "mvalue": MValue(12, 123, 12.3, 4.56789, 1.2345, 2.3456, terms, order=order, plan=plan),
        "plan": plan,
        "cmd_vel": CmdVel(12, 12.3, 123, (0.3456789, -0.1234567)),
    }
    return {k: len(codec.encode(m)) for k, m in samples.items()}


def realtime_runs(
    entries: list[dict[str, Any]], variant: tuple[str, str]
) -> dict[int, dict[str, Any]]:
    """Per N, over the runs of ``variant`` (network, graph): how many runs, how many had under
    1 % of their fleet steps missed after the warm-up, the median of that rate (the upper
    median of an even count) and whether any run failed."""
    rates: dict[int, list[float]] = defaultdict(list)
    failed: dict[int, bool] = defaultdict(bool)
    for e in entries:
        if (e.get("network", "loopback"), e.get("graph", "radius")) != variant:
            continue
        rates[e["agents"]].append(float(e["steady_deadline_miss_rate"]))
        failed[e["agents"]] |= bool(e["run_failure"])
    return {
        n: {
            "runs": len(v),
            "under_1pct": sum(x < 0.01 for x in v),
            "median_steady_miss_rate": sorted(v)[len(v) // 2],
            "failed": failed[n],
        }
        for n, v in rates.items()
    }


def plot(entries: list[dict[str, Any]], png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    graph = entries[0].get("graph", "radius") if entries else "radius"
    every = [e for e in entries if e.get("graph", "radius") == graph]
    every = [e for e in every if e.get("network", "loopback") == "loopback"]
    entries = [e for e in entries if e.get("graph", "radius") == graph and e.get("run", 1) == 1]
    netns = [e for e in entries if e.get("network") == "netns"]
    entries = [e for e in entries if e.get("network", "loopback") == "loopback"]
    ns = [e["agents"] for e in entries]
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(10.0, 4.0))
    for key, label in (("solve_ms", "NMPC solve"), ("step_ms", "agent step")):
        ax.plot(ns, [e[key]["p50"] for e in entries], "o-", label=f"distributed {label} p50")
        ax.plot(ns, [e[key]["p99"] for e in entries], "o--", label=f"distributed {label} p99")
    cn = [e["agents"] for e in entries if e.get("centralized_solve_ms")]
    if cn:
        cv = [e["centralized_solve_ms"]["p50"] for e in entries if e.get("centralized_solve_ms")]
        ax.plot(cn, cv, "s-", label="centralized joint solve p50")
    for e_set, label in ((entries, "loopback"), (netns, "network namespaces")):
        if e_set:
            ax.plot([e["agents"] for e in e_set], [e["exchange_ms"]["p99"] for e in e_set], "^:",
                    label=f"exchange p99 ({label})")  # fmt: skip
    ax.axhline(1e3 * (entries or netns)[0]["dt_s"], color="grey", lw=0.8, label="Δt")
    ax.set_yscale("log")
    ax.set_xlabel("agents N")
    ax.set_ylabel("ms per planning step")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    bx.plot(ns, [100 * e["deadline_miss_rate"] for e in entries], "o-", label="all steps")
    bx.plot(
        [e["agents"] for e in every],
        [100 * e["steady_deadline_miss_rate"] for e in every],
        "x",
        label="after the warm-up, every run",
    )
    bx.axhline(1.0, color="grey", lw=0.8)
    bx.legend(fontsize=7)
    bx.set_xlabel("agents N")
    bx.set_ylabel("fleet steps over Δt (%)")
    bx.grid(True, alpha=0.3)
    fig.suptitle(
        f"distributed fleet in real time (processes over Zenoh, {graph} graph) vs centralized"
    )
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=150)
    plt.close(fig)


def table(entries: list[dict[str, Any]]) -> Table:
    t = Table(title="scale: real-time fleet of processes over Zenoh (ms)")
    cols = (
        "N",
        "network",
        "graph",
        "solve p50/p99",
        "step p50/p99",
        "exchange p99",
        "pose wait p99",
        "exchange late",
        "CPU cores agents/all",
        "CPU per agent step",
        "fleet steps",
        "missed",
        "missed after warm-up",
        "centralized p50",
        "probe step",
    )
    for c in cols:
        t.add_column(c, justify="right")
    for e in entries:
        cent, cpu = e.get("centralized_solve_ms"), e.get("cpu")
        cent_cell = "—" if "centralized_solve_ms" not in e else "> limit"
        t.add_row(
            str(e["agents"]) + (f" #{e['run']}" if e.get("run", 1) > 1 else ""),
            e.get("network", "loopback"),
            e.get("graph", "radius"),
            f"{e['solve_ms']['p50']:.2f}/{e['solve_ms']['p99']:.2f}",
            f"{e['step_ms']['p50']:.2f}/{e['step_ms']['p99']:.2f}",
            f"{e['exchange_ms']['p99']:.2f}",
            f"{e['pose_ms']['p99']:.2f}",
            f"{100 * e['exchange_late_rate']:.1f} %",
            f"{cpu['agent_cores']:.2f}/{cpu['all_cores']:.2f}" if cpu else "—",
            f"{cpu['agent_step_cpu_ms']:.1f}" if cpu else "—",
            str(e["fleet_steps"]),
            f"{e['deadline_misses']} ({100 * e['deadline_miss_rate']:.1f} %)",
            f"{e['steady_deadline_misses']} ({100 * e['steady_deadline_miss_rate']:.1f} %)",
            f"{cent['p50']:.1f}" if cent else cent_cell,
            f"{e['speed_probe_ms']:.2f}" if "speed_probe_ms" in e else "—",
        )
    return t


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--agents", default="3,6,10,16,32", help="comma-separated fleet sizes")
    ap.add_argument("--steps", type=int, default=250, help="real-time steps per fleet size")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--warmup", type=float, default=5.0, help="s of mission left out of the steady miss rate"
    )
    ap.add_argument("--central-steps", type=int, default=20)
    ap.add_argument("--central-limit", type=float, default=10.0, help="s per joint step")
    ap.add_argument("--no-centralized", action="store_true")
    ap.add_argument(
        "--network", default="loopback", help="comma-separated: loopback, netns (see above)"
    )
    ap.add_argument(
        "--graph", default="radius", help="comma-separated: radius, complete (see above)"
    )
    ap.add_argument(
        "--runs",
        type=Path,
        default=None,
        help="keep every run's artefacts and logs here (default: a temporary directory)",
    )
    ap.add_argument(
        "--repeat",
        type=int,
        default=1,
        help="runs of each N (and network, graph): on a shared machine the miss rate of one run "
        "swings with the load, so N counts as real time when the median run is under 1 %%",
    )
    ap.add_argument("--json", type=Path, default=RESULTS / "scale.json")
    ap.add_argument("--png", type=Path, default=RESULTS / "scale.png")
    args = ap.parse_args()
    sizes = [int(s) for s in args.agents.split(",") if s.strip()]
    networks = [w.strip() for w in args.network.split(",") if w.strip()]
    if not networks or set(networks) - {"loopback", "netns"}:
        ap.error(f"--network takes loopback and/or netns, not {args.network!r}")
    graphs = [g.strip() for g in args.graph.split(",") if g.strip()]
    if not graphs or set(graphs) - set(GRAPHS):
        ap.error(f"--graph takes {' and/or '.join(GRAPHS)}, not {args.graph!r}")
    # the variants of each N; the first is the one the centralized planner joins and the plot
    # and the largest N are of
    variants = [(w, g) for g in graphs for w in networks]
    if args.repeat < 1:
        ap.error(f"--repeat takes a positive count, not {args.repeat}")
    entries = []
    console = Console()
    if args.runs is not None:
        args.runs.mkdir(parents=True, exist_ok=True)
    with contextlib.nullcontext(args.runs) if args.runs else tempfile.TemporaryDirectory() as tmp:
        for n in sizes:
            for k, (network, graph) in enumerate(variants):
                path = Path(tmp) / f"gen-{n}-{graph}.toml"
                if not path.exists():
                    path.write_text(generate(n, args.seed, graph))
                tag = "" if k == 0 else f"-{network}-{graph}"
                for r in range(args.repeat):
                    again = f" (run {r + 1} of {args.repeat})" if args.repeat > 1 else ""
                    console.print(
                        f"N = {n}: real-time fleet on {network}, {graph} graph, "
                        f"{args.steps} steps{again} …"
                    )
                    out = Path(tmp) / (f"dist-{n}{tag}" + (f"-run{r + 1}" if r else ""))
                    entry = run_distributed(path, out, args.steps, n, args.warmup, network, graph)
                    entry["run"] = r + 1
                    if r + 1 < args.repeat:
                        entries.append(entry)
                        console.print(table(entries[-1:]))
                if k == 0 and not args.no_centralized:
                    # a joint problem slower than the limit at N is slower still at larger N
                    over = any("centralized_solve_ms" in e and not e["centralized_solve_ms"]
                               for e in entries)  # fmt: skip
                    console.print(f"N = {n}: centralized, {args.central_steps} steps …")
                    entry["centralized_solve_ms"] = None if over else run_centralized(
                        path, Path(tmp) / f"cent-{n}", args.central_steps, args.central_limit
                    )  # fmt: skip
                entries.append(entry)
                console.print(table(entries[-1:]))
    console.print(table(entries))
    runs = realtime_runs(entries, variants[0])
    for n, r in runs.items():
        if r["runs"] > 1:
            console.print(
                f"N = {n}: {r['under_1pct']} of {r['runs']} runs under 1 % missed after warm-up, "
                f"median {100 * r['median_steady_miss_rate']:.1f} %"
            )
    ok = [n for n, r in runs.items() if r["median_steady_miss_rate"] < 0.01 and not r["failed"]]
    largest = max(ok) if ok else None
    median = " in the median run" if args.repeat > 1 else ""
    console.print(
        f"largest N in real time with < 1 % missed deadlines after {args.warmup:g} s{median}: "
        f"{largest}"
    )
    plot(entries, args.png)
    sizes_b = message_sizes(load_scenario(ROOT / "scenarios" / "vineyard.toml").nmpc.horizon)
    console.print("message sizes (bytes): " + ", ".join(f"{k} {v}" for k, v in sizes_b.items()))
    doc = {
        "message_bytes": sizes_b,
        "cores": len(os.sched_getaffinity(0)),
        "seed": args.seed,
        "largest_realtime_n": largest,
        "realtime_runs": {str(n): r for n, r in runs.items()},
        "entries": entries,
    }
    console.print(f"wrote {args.png}")
    write_json(args.json, doc)


if __name__ == "__main__":
    main()
