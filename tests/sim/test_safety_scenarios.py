"""Safety in tight sites and around a walking person, judged from the raw trajectories and the
scenario file alone: the tight vineyard (a 3 × 3 grid of poles whose gaps are narrower than
d_safe, the person closing the right lane) and the main vineyard with the person walking up the
right lane through the work area — in one process and as a fleet of processes over Zenoh."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

from planner.evaluation import task_from_record
from planner.scenario import load_scenario
from planner.stl import Trace
from sim.inprocess import simulate

ROOT = Path(__file__).resolve().parents[2]
SCENARIOS = {
    "tight": ROOT / "scenarios" / "vineyard-tight.toml",
    "walk": ROOT / "scenarios" / "vineyard-walk.toml",
}
TOL = 1e-3  # m: the plant integrates more finely than the solver; poses pass the gateway


@pytest.fixture(
    scope="module",
    params=[(s, m) for s in SCENARIOS for m in ("simulate", "run")],
    ids=lambda p: f"{p[0]}-{p[1]}",
)
def run(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory):
    name, mode = request.param
    path = SCENARIOS[name]
    out = tmp_path_factory.mktemp(f"{name}-{mode}")
    if mode == "simulate":
        simulate(load_scenario(path), out)
    else:
        r = subprocess.run(
            [sys.executable, "-m", "stlfleet_cli", "run", str(path), "--out", str(out), "-q"],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=1200,
        )
        # exit 1 is a run that missed a task (judged below), anything else is a crash
        assert r.returncode in (0, 1), r.stderr[-3000:]
    return name, path, out


def read_paths(out: Path) -> dict[str, np.ndarray]:
    rows: dict[str, list[tuple[float, float, float]]] = defaultdict(list)
    with open(out / "trajectories.csv", newline="") as f:
        for r in csv.DictReader(f):
            rows[r["body"]].append((float(r["t"]), float(r["x"]), float(r["y"])))
    return {body: np.asarray(v) for body, v in rows.items()}


@pytest.mark.scenario
def test_no_collision_whatever_the_priorities(run) -> None:
    _, path, out = run
    sc = load_scenario(path)
    paths = read_paths(out)
    agents = [a.body for a in sc.agents]
    poles = np.asarray([o.center for o in sc.obstacles])
    clear = np.asarray([o.clearance for o in sc.obstacles])
    x0, y0, x1, y1 = sc.arena.inner
    for a in agents:
        pos = paths[a][:, 1:]
        d_pole = np.linalg.norm(pos[:, None, :] - poles[None, :, :], axis=-1) - clear
        assert d_pole.min() >= -TOL, (a, d_pole.min())
        d_human = np.linalg.norm(pos - paths["human"][:, 1:], axis=-1).min()
        assert d_human >= sc.human.safe_distance - TOL, (a, d_human)
        assert pos[:, 0].min() >= x0 - TOL and pos[:, 0].max() <= x1 + TOL
        assert pos[:, 1].min() >= y0 - TOL and pos[:, 1].max() <= y1 + TOL
    for i, a in enumerate(agents):
        for b in agents[i + 1 :]:
            d = np.linalg.norm(paths[a][:, 1:] - paths[b][:, 1:], axis=-1).min()
            assert d >= sc.agent_safe - TOL, (a, b, d)


@pytest.mark.scenario
def test_the_person_is_tracked_over_the_whole_run(run) -> None:
    _, path, out = run
    sc = load_scenario(path)
    human = read_paths(out)["human"]
    assert human[0, 0] == pytest.approx(0.0) and human[-1, 0] == pytest.approx(sc.duration)
    for t, x, y in human[:: max(1, len(human) // 50)]:
        assert (x, y) == pytest.approx(tuple(sc.human.position(t)), abs=1e-3)


@pytest.mark.scenario
def test_no_step_reports_a_hard_violation(run) -> None:
    _, _, out = run
    summary = json.loads((out / "summary.json").read_text())
    assert summary["hard_violations"] == 0
    for s in summary["agents"].values():
        assert s["hard_violations"] == 0
    with open(out / "telemetry.jsonl") as f:
        for line in f:
            r = json.loads(line)
            assert r["status"] != "hard_violation", r


@pytest.mark.scenario
def test_every_task_is_met_judged_from_trajectories(run) -> None:
    _, path, out = run
    sc = load_scenario(path)
    paths = read_paths(out)
    times = paths["agent1"][:, 0]
    bodies = {b: p[:, 1:] for b, p in paths.items()}
    tasks = json.loads((out / "tasks.json").read_text())["agents"]
    for a in sc.agents:
        recs = tasks[str(a.id)]
        # every scenario task of the agent is there (windows may have moved by section IV rules)
        assert sum(r["origin"] == "scenario" and not r["hard"] for r in recs) == len(a.tasks)
        trace = Trace(times, bodies[a.body], bodies)
        for rec in recs:
            rho = task_from_record(rec).robustness(trace)  # recomputed, not the agent's flag
            assert rho >= 0.0, (a.id, rec["label"], rec["window"], rho)
