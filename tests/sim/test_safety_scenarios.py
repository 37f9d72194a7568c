"""Safety in tight sites and around a walking person, judged from the raw trajectories and the
scenario file alone: the tight vineyard (a 3 × 3 grid of poles whose gaps are narrower than
d_safe, the person closing the right lane) and the main vineyard with the person walking up the
right lane through the work area — in one process and as a fleet of processes over Zenoh."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from stlfleet.planner.scenario import load_scenario
from tests.support import ModuleRuns, read_paths, tasks_met_from_trajectories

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
def run(request: pytest.FixtureRequest, runs: ModuleRuns):
    # a scenario's fleet run goes on in the background while its in-process one computes
    name, mode = request.param
    return name, SCENARIOS[name], runs.get(name, SCENARIOS[name], mode, (name, "run"))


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
    tasks = json.loads((out / "tasks.json").read_text())["agents"]
    for a in sc.agents:  # every scenario task is there (windows may move by section IV rules)
        recs = tasks[str(a.id)]
        assert sum(r["origin"] == "scenario" and not r["hard"] for r in recs) == len(a.tasks)
    assert tasks_met_from_trajectories(out, sc.agents) == []


@pytest.mark.scenario
def test_commands_shift_windows_by_section_iv(run) -> None:
    _, _, out = run
    tasks = json.loads((out / "tasks.json").read_text())["agents"]
    windows = {
        tuple(t["window"]) for t in tasks["1"] if t["origin"] == "scenario" and not t["hard"]
    }
    # "agent 1 and 2 go to my position now" at 45 s: rule (i) delays the unfinished tasks by 15 s
    assert windows == {(15.0, 30.0), (60.0, 75.0), (90.0, 105.0), (120.0, 135.0)}
    human = [t for t in tasks["1"] if t["origin"].startswith("agent 1 and 2")]
    assert [tuple(t["window"]) for t in human] == [(45.0, 60.0)]
    # agent 3 was not addressed by it: its windows are unchanged
    w3 = sorted(
        tuple(t["window"]) for t in tasks["3"] if t["origin"] == "scenario" and not t["hard"]
    )
    assert w3 == [(15.0, 30.0), (45.0, 60.0), (90.0, 120.0), (120.0, 150.0)]
    # "one agent follow me later" goes to exactly one agent, after its last window (rule ii)
    follow = [
        (a, t)
        for a, lst in tasks.items()
        for t in lst
        if t["origin"] == "one agent follow me later" and not t["hard"]
    ]
    assert len({a for a, _ in follow}) == 1
    a, t = follow[0]
    last = max(x["window"][1] for x in tasks[a] if x["origin"] == "scenario" and not x["hard"])
    assert t["window"][0] >= last - 1e-9
