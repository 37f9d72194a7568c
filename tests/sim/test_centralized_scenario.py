"""The centralized baseline (``stlfleet simulate --planner centralized``) on the paper's section V
experiment: one joint P3 per step must meet the same task and distance criteria as the
distributed method, judged from the artefacts alone (trajectories.csv and the scenario)."""

import json
from pathlib import Path

import numpy as np
import pytest

from stlfleet.planner.scenario import load_scenario
from stlfleet.sim.inprocess import simulate
from tests.support import FleetQueue, read_paths, selected, tasks_met_from_trajectories

ROOT = Path(__file__).resolve().parents[2]
VINEYARD = ROOT / "scenarios" / "vineyard.toml"
WALK = ROOT / "scenarios" / "vineyard-walk.toml"
# fleet runs (lockstep, judged in their own modules) computed in the background meanwhile: the
# centralized run uses one core, a fleet about 1.35 of the two; these two take about as long
AHEAD = (
    (VINEYARD, "test_vineyard_scenario.py", "run"),
    (WALK, "test_safety_scenarios.py", ("walk", "run")),
)


@pytest.fixture(scope="module")
def run(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory, ahead: FleetQueue
) -> Path:
    out = tmp_path_factory.mktemp("v-centralized")
    ahead.start([p for p, module, param in AHEAD if selected(request.session, module, param)])
    try:
        simulate(load_scenario(VINEYARD), out, planner="centralized")
    except BaseException:
        ahead.close()
        raise
    ahead.join()  # none of them outlives this module
    return out


@pytest.mark.scenario
def test_centralized_run_passes_with_its_joint_solve_times(run: Path) -> None:
    summary = json.loads((run / "summary.json").read_text())
    assert summary["pass"] is True
    assert summary["hard_violations"] == 0
    ms = summary["centralized"]["solve_ms"]
    assert 0 < ms["p50"] <= ms["p90"] <= ms["p99"] <= ms["max"]


@pytest.mark.scenario
def test_centralized_meets_every_task(run: Path) -> None:
    sc = load_scenario(VINEYARD)
    # judged from the trajectories, never from the agents' own flags
    assert tasks_met_from_trajectories(run, sc.agents) == []
    tasks = json.loads((run / "tasks.json").read_text())["agents"]
    origins = {t["origin"] for lst in tasks.values() for t in lst}
    assert "agent 1 and 2 go to my position now" in origins
    follow = {
        a
        for a, lst in tasks.items()
        for t in lst
        if t["origin"] == "one agent follow me later" and not t["hard"]
    }
    assert follow == {"2"}  # the same allocation (Algorithm 1) as the distributed run


@pytest.mark.scenario
def test_centralized_keeps_every_safe_distance(run: Path) -> None:
    sc = load_scenario(VINEYARD)
    paths = read_paths(run)
    agents = [a.body for a in sc.agents]
    poles = np.asarray([o.center for o in sc.obstacles])
    x0, y0, x1, y1 = sc.arena.inner
    for a in agents:
        pos = paths[a][:, 1:]
        assert paths[a].shape[0] == sc.steps + 1
        d_pole = np.linalg.norm(pos[:, None, :] - poles[None, :, :], axis=-1).min()
        assert d_pole >= 0.4, (a, d_pole)
        d_human = np.linalg.norm(pos - paths["human"][:, 1:], axis=-1).min()
        assert d_human >= sc.human.safe_distance, (a, d_human)
        assert pos[:, 0].min() >= x0 - 1e-3 and pos[:, 0].max() <= x1 + 1e-3
        assert pos[:, 1].min() >= y0 - 1e-3 and pos[:, 1].max() <= y1 + 1e-3
    for i, a in enumerate(agents):
        for b in agents[i + 1 :]:
            d = np.linalg.norm(paths[a][:, 1:] - paths[b][:, 1:], axis=-1).min()
            assert d >= sc.agent_safe, (a, b, d)
