"""The paper's section V experiment end to end — in one process (``stlfleet simulate``) and as a
fleet of processes over Zenoh (``stlfleet run``) — judged from the artefacts alone."""

import json
import math
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

from stlfleet.planner.scenario import load_scenario
from tests.support import ModuleRuns, read_paths, tasks_met_from_trajectories

ROOT = Path(__file__).resolve().parents[2]
VINEYARD = ROOT / "scenarios" / "vineyard.toml"


@pytest.fixture(scope="module", params=["simulate", "run"])
def run(request: pytest.FixtureRequest, runs: ModuleRuns) -> Path:
    # simulate: in one process; run: sim, gateway, three agents and the console over Zenoh (the
    # fleet run goes on in the background while the in-process one computes)
    out = runs.get("v", VINEYARD, request.param, "run")
    assert json.loads((out / "summary.json").read_text())["pass"] is True
    return out


@pytest.mark.scenario
def test_artefacts_are_complete(run: Path) -> None:
    for name in (
        "trajectories.csv",
        "tasks.json",
        "events.jsonl",
        "telemetry.jsonl",
        "summary.json",
    ):
        assert (run / name).stat().st_size > 0, name
    paths = read_paths(run)
    assert set(paths) == {"agent1", "agent2", "agent3", "human"}
    sc = load_scenario(VINEYARD)
    for p in paths.values():
        assert p.shape[0] == sc.steps + 1  # every Δt from 0 to the end
        assert np.allclose(np.diff(p[:, 0]), sc.dt, atol=1e-3)


@pytest.mark.scenario
def test_every_task_is_met(run: Path) -> None:
    tasks = json.loads((run / "tasks.json").read_text())["agents"]
    assert set(tasks) == {"1", "2", "3"}
    # judged from the trajectories, never from the agents' own flags
    assert tasks_met_from_trajectories(run, load_scenario(VINEYARD).agents) == []
    origins = {t["origin"] for lst in tasks.values() for t in lst}
    assert "agent 1 and 2 go to my position now" in origins
    assert "one agent follow me later" in origins
    # every scenario soft task of section V is there, in mission time
    soft = {a: [t for t in lst if not t["hard"]] for a, lst in tasks.items()}
    sc = load_scenario(VINEYARD)
    for a in sc.agents:  # agent 2's two windows too
        assert sum(t["origin"] == "scenario" for t in soft[str(a.id)]) == len(a.tasks)


@pytest.mark.scenario
def test_safe_distances_recomputed_from_trajectories(run: Path) -> None:
    sc = load_scenario(VINEYARD)
    paths = read_paths(run)
    agents = [f"agent{a.id}" for a in sc.agents]
    poles = np.asarray([o.center for o in sc.obstacles])
    for a in agents:
        pos = paths[a][:, 1:]
        d_pole = np.linalg.norm(pos[:, None, :] - poles[None, :, :], axis=-1).min()
        assert d_pole >= 0.4, (a, d_pole)
        d_human = np.linalg.norm(pos - paths["human"][:, 1:], axis=-1).min()
        assert d_human >= sc.human.safe_distance, (a, d_human)
        x0, y0, x1, y1 = sc.arena.inner
        assert pos[:, 0].min() >= x0 - 1e-3 and pos[:, 0].max() <= x1 + 1e-3
        assert pos[:, 1].min() >= y0 - 1e-3 and pos[:, 1].max() <= y1 + 1e-3
    for i, a in enumerate(agents):
        for b in agents[i + 1 :]:
            d = np.linalg.norm(paths[a][:, 1:] - paths[b][:, 1:], axis=-1).min()
            assert d >= sc.agent_safe, (a, b, d)
    summary = json.loads((run / "summary.json").read_text())
    assert summary["pass"] is True
    for a in sc.agents:
        s = summary["agents"][str(a.id)]
        mine = paths[a.body][:, 1:]
        d_pole = np.linalg.norm(mine[:, None, :] - poles[None, :, :], axis=-1).min()
        assert s["min_obstacle_distance"] == pytest.approx(d_pole, abs=1e-4)


@pytest.mark.scenario
def test_hard_cbfs_stay_non_negative(run: Path) -> None:
    worst: dict[int, float] = defaultdict(lambda: math.inf)
    with open(run / "telemetry.jsonl") as f:
        for line in f:
            r = json.loads(line)
            worst[r["agent"]] = min(worst[r["agent"]], r["b_hard"])
    assert set(worst) == {1, 2, 3}
    for agent, b in worst.items():
        # ≥ 0 up to the NMPC's convergence tolerance (1e-4): the plant integrates more finely than
        # the solver's shooting map and, over Zenoh, poses pass through the mocap gateway
        assert b >= -1e-4, (agent, b)


@pytest.mark.scenario
def test_follow_me_later_goes_to_agent_2(run: Path) -> None:
    events = [json.loads(line) for line in (run / "events.jsonl").read_text().splitlines()]
    allocs = [e for e in events if e["kind"] == "allocation"]
    assert {e["agent"] for e in allocs} == {1, 2, 3}  # every agent decided on its own ...
    for e in allocs:
        assert e["text"] == "one agent follow me later"
        assert e["winners"] == [2]  # ... and all agree: fewest tasks, least total time (eq. 35)
        bids = {int(k): v for k, v in e["bids"].items()}
        assert min(bids, key=bids.get) == 2
        assert bids[1] - bids[2] > 200 and bids[3] - bids[2] > 200
    tasks = json.loads((run / "tasks.json").read_text())["agents"]
    follow = {
        a
        for a, lst in tasks.items()
        for t in lst
        if t["origin"] == "one agent follow me later" and not t["hard"]
    }
    assert follow == {"2"}
    acks = [e for e in events if e["kind"] == "ack" and e["command_id"] == allocs[0]["command_id"]]
    assert {e["agent"] for e in acks if e["took"]} == {2}


@pytest.mark.scenario
def test_go_to_my_position_shifts_unfinished_tasks(run: Path) -> None:
    tasks = json.loads((run / "tasks.json").read_text())["agents"]
    windows = {
        tuple(t["window"]) for t in tasks["1"] if t["origin"] == "scenario" and not t["hard"]
    }
    # rule (i): unfinished tasks (b > 45) delayed by Δt_ψ = 15 s; the finished one stays
    assert windows == {(15.0, 30.0), (60.0, 75.0), (90.0, 105.0), (120.0, 135.0)}
    human = [t for t in tasks["1"] if t["origin"].startswith("agent 1 and 2")]
    assert [tuple(t["window"]) for t in human] == [(45.0, 60.0)]
    assert human[0]["predicate"]["center"] == [3.2, 4.0]  # the human's position at 45 s
    # agent 3 was not addressed: its windows are unchanged
    w3 = sorted(tuple(t["window"]) for t in tasks["3"] if not t["hard"])
    assert w3 == [(15.0, 30.0), (45.0, 60.0), (90.0, 120.0), (120.0, 150.0)]


@pytest.mark.scenario
@pytest.mark.parametrize("run", ["run"], indirect=True)  # stlfleet run records one; simulate not
def test_run_records_a_rerun_recording(run: Path) -> None:
    from rerun.chunk import RrdReader

    rows: dict[str, int] = defaultdict(int)
    for chunk in RrdReader(str(run / "run.rrd")).stream():
        rows[chunk.entity_path] += chunk.num_rows
    steps = load_scenario(VINEYARD).steps
    for a in (1, 2, 3):
        assert rows[f"/stats/{a}/solve_ms"] >= steps  # one sample per control step, from step 0
        assert rows[f"/world/agents/{a}/plan"] >= steps
        assert rows[f"/world/agents/{a}/pose"] >= steps
    assert rows["/world/poles"] >= 1 and rows["/world/shelves"] >= 1
    assert any(k.startswith("/cbf/2/soft_human/") for k in rows)  # agent 2's human tasks
    assert rows["/log/commands"] >= 2
