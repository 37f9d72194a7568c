"""The smallest deadlock: two robots swap the ends of one lane narrower than d_safe. One of them
must make way; the run is judged from the trajectories, and the deadlock must be reported."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from stlfleet.planner.scenario import load_scenario
from tests.support import ModuleRuns, read_paths, tasks_met_from_trajectories

ROOT = Path(__file__).resolve().parents[2]
LANE = ROOT / "scenarios" / "lane-swap.toml"


@pytest.fixture(scope="module", params=["simulate", "run"])
def run(request: pytest.FixtureRequest, runs: ModuleRuns) -> Path:
    # the fleet run goes on in the background while the in-process one computes
    return runs.get("lane", LANE, request.param, "run")


@pytest.mark.scenario
def test_both_robots_reach_the_far_end_without_meeting(run: Path) -> None:
    sc = load_scenario(LANE)
    paths = read_paths(run)
    a, b = paths["agent1"][:, 1:], paths["agent2"][:, 1:]
    assert np.linalg.norm(a - b, axis=-1).min() >= sc.agent_safe - 1e-3
    poles = np.asarray([o.center for o in sc.obstacles])
    for p in (a, b):
        assert (np.linalg.norm(p[:, None] - poles[None], axis=-1) - 0.4).min() >= -1e-3
    assert tasks_met_from_trajectories(run, sc.agents) == []


@pytest.mark.scenario
def test_the_deadlock_is_reported_and_priorities_do_not_oscillate(run: Path) -> None:
    events = [json.loads(line) for line in (run / "events.jsonl").read_text().splitlines()]
    deadlocks = [e for e in events if e["kind"] == "deadlock"]
    assert deadlocks, "two robots meeting in a one-way lane must be reported"
    for e in deadlocks:
        assert e["yielding"] == e["agent"] and e["reason"]
    # every agent's order changes a handful of times at most over the whole run
    for agent in (1, 2):
        changes = [e for e in events if e["kind"] == "priority" and e["agent"] == agent]
        assert len(changes) <= 4, changes
    summary = json.loads((run / "summary.json").read_text())
    assert summary["hard_violations"] == 0
    assert summary["pass"] is True
