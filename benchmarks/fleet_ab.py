"""Two variants of the fleet of processes, run side by side: CPU per agent step of each.

Sequential runs of the same fleet on a shared machine can differ by a quarter between minutes,
more than most changes are worth. This benchmark runs variant A and variant B *at the same
time*, each as its own lockstep fleet (``stlfleet run``, own fleet prefix and port) on the same
scenario, and reads every process's CPU time from ``/proc`` over the same window. Both see
the same load, so their ratio holds where their absolute figures do not. With the same variant
on both sides the two figures agree within 1 %.

A variant is an environment (``--a-env KEY=VALUE``, repeatable: a Zenoh runtime setting, a
switch interval, ...) and the ``stlfleet`` it runs (``--a-stlfleet``: another install, e.g. a
clone of an older commit with its own ``.venv``). The scenario is generated for ``--agents`` N
unless ``--scenario`` is given. Each fleet takes half the machine, so N robots per fleet load
it like 2N robots of one fleet.

Prints a table (agent processes, and all processes of each fleet, per agent step) and the
ratio B / A, and writes JSON.

    python benchmarks/fleet_ab.py --agents 8 --b-env ZENOH_RUNTIME='(rx: (worker_threads: 1))'
    python benchmarks/fleet_ab.py --a-stlfleet /tmp/old/.venv/bin/stlfleet --repeat 2
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

from record import write_json  # benchmarks/record.py
from rich.console import Console
from rich.table import Table

from stlfleet.planner.generate import generate

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
TICK = os.sysconf("SC_CLK_TCK")


def rows(out: Path) -> int:
    """Telemetry rows so far: one per agent step."""
    try:
        with (out / "telemetry.jsonl").open("rb") as f:
            return sum(1 for _ in f)
    except OSError:
        return 0


def cpu_by_kind(launcher: int) -> dict[str, float]:
    """CPU seconds so far of the launcher ``launcher`` and of its children by kind (agent or
    other): a child names its fleet ``stlfleet-run-<launcher pid>-…`` on its command line."""
    tag = f"stlfleet-run-{launcher}-"
    out: dict[str, float] = defaultdict(float)
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().decode(errors="replace").split("\0")
            stat = (d / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(d.name) == launcher:
            kind = "launcher"
        elif "--fleet" in cmd and cmd[cmd.index("--fleet") + 1].startswith(tag):
            kind = "agent" if "agent" in cmd else "other"
        else:
            continue
        out[kind] += (int(stat[11]) + int(stat[12])) / TICK
    return out


def measure(scenario: Path, variants: list[dict], agents: int, seconds: float, tmp: Path) -> list:
    """Start every variant's fleet, let each run 30 steps, then measure them together."""
    procs = []
    for k, v in enumerate(variants):
        out = tmp / f"run-{k}"
        shutil.rmtree(out, ignore_errors=True)
        cmd = [v["stlfleet"], "run", str(scenario), "--steps", "100000", "--out", str(out)]
        env = {**os.environ, **v["env"]}
        procs.append((subprocess.Popen([*cmd, "-q", "--no-record"], env=env,
                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                      start_new_session=True), out))  # fmt: skip
    try:
        start = time.monotonic()
        while min(rows(out) for _, out in procs) < 30 * agents:
            if time.monotonic() - start > 300 or any(p.poll() is not None for p, _ in procs):
                raise RuntimeError("a fleet did not start (see its logs under the run directory)")
            time.sleep(0.5)
        before = [(cpu_by_kind(p.pid), rows(out)) for p, out in procs]
        time.sleep(seconds)
        after = [(cpu_by_kind(p.pid), rows(out)) for p, out in procs]
    finally:
        for p, _ in procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)  # its own session: the launcher and children
            p.wait(30)
    result = []
    for (c0, n0), (c1, n1) in zip(before, after, strict=True):
        steps = max(n1 - n0, 1)
        agent = c1["agent"] - c0["agent"]
        total = sum(c1[k] - c0.get(k, 0.0) for k in c1)
        result.append({"agent_steps": n1 - n0, "agent_ms": 1e3 * agent / steps,
                       "all_ms": 1e3 * total / steps})  # fmt: skip
    return result


def parse_env(pairs: list[str], ap: argparse.ArgumentParser) -> dict[str, str]:
    env = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            ap.error(f"an environment setting is KEY=VALUE, not {pair!r}")
        env[key] = value
    return env


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--agents", type=int, default=8, help="robots per fleet (generated site)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--scenario", type=Path, help="a scenario file instead of a generated site")
    ap.add_argument("--seconds", type=float, default=20.0, help="the measured window")
    ap.add_argument("--repeat", type=int, default=1, help="measurements, A and B swapped each time")
    stlfleet = str(Path(sys.executable).with_name("stlfleet"))
    for side in ("a", "b"):
        ap.add_argument(f"--{side}-env", action="append", default=[], metavar="KEY=VALUE")
        ap.add_argument(f"--{side}-stlfleet", default=stlfleet, help="the stlfleet to run")
    ap.add_argument("--json", type=Path, default=RESULTS / "fleet_ab.json")
    args = ap.parse_args()
    a = {"name": "A", "env": parse_env(args.a_env, ap), "stlfleet": args.a_stlfleet}
    b = {"name": "B", "env": parse_env(args.b_env, ap), "stlfleet": args.b_stlfleet}
    console = Console()
    runs: dict[str, list[dict]] = {"A": [], "B": []}
    with tempfile.TemporaryDirectory() as tmp:
        scenario = args.scenario
        if scenario is None:
            scenario = Path(tmp) / f"gen-{args.agents}.toml"
            scenario.write_text(generate(args.agents, args.seed))
        for k in range(args.repeat):
            pair = [a, b] if k % 2 == 0 else [b, a]  # the first started is not always A
            console.print(f"measurement {k + 1} of {args.repeat}: {args.seconds:g} s …")
            for v, r in zip(pair, measure(scenario, pair, args.agents, args.seconds, Path(tmp)),
                            strict=True):  # fmt: skip
                runs[v["name"]].append(r)
    t = Table(title=f"CPU per agent step, two fleets side by side ({scenario.name})")
    for col in ("variant", "agent steps", "agents ms", "all processes ms", "settings"):
        t.add_column(col)
    mean = {}
    for v in (a, b):
        rs = runs[v["name"]]
        mean[v["name"]] = {k: sum(r[k] for r in rs) / len(rs) for k in ("agent_ms", "all_ms")}
        label = " ".join(f"{k}={x}" for k, x in v["env"].items()) or "(environment as is)"
        if v["stlfleet"] != stlfleet:
            label += f" {v['stlfleet']}"
        for r in rs:
            t.add_row(v["name"], str(r["agent_steps"]), f"{r['agent_ms']:.2f}",
                      f"{r['all_ms']:.2f}", label)  # fmt: skip
    console.print(t)
    ratio = {k: mean["B"][k] / mean["A"][k] for k in ("agent_ms", "all_ms")}
    console.print(f"B / A: agents {ratio['agent_ms']:.3f}, all processes {ratio['all_ms']:.3f}")
    write_json(args.json, {"scenario": str(scenario.name), "seconds": args.seconds,
                           "variants": [a, b], "runs": runs, "mean": mean,
                           "ratio_b_over_a": ratio})  # fmt: skip


if __name__ == "__main__":
    main()
