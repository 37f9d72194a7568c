"""The centrally planned in-process fleet (sim.inprocess.CentralizedFleet): one joint solve per
step, handed to every agent's own step, deterministically."""

from __future__ import annotations

import json
from pathlib import Path

from stlfleet.planner.centralized import JointMember
from stlfleet.planner.scenario import load_scenario
from stlfleet.runlog.write import RunRecorder
from stlfleet.sim.inprocess import CentralizedFleet

ROOT = Path(__file__).resolve().parents[2]
STEPS = 12


def run(out: Path) -> Path:
    fleet = CentralizedFleet(load_scenario(ROOT / "scenarios" / "vineyard.toml"), RunRecorder(out))
    for d in fleet.drivers.values():
        assert isinstance(d.node.planner, JointMember)
        assert d.node.planner.joint == {"agent1", "agent2", "agent3"}
    for _ in range(STEPS):
        fleet.step()
    assert len(fleet.rec.centralized_ms) == STEPS  # one joint solve per step
    fleet.finish()
    return out


def test_a_centralized_run_is_deterministic_and_safe(tmp_path: Path) -> None:
    first, second = run(tmp_path / "a"), run(tmp_path / "b")
    assert (first / "trajectories.csv").read_text() == (second / "trajectories.csv").read_text()
    tele = [json.loads(line) for line in (first / "telemetry.jsonl").read_text().splitlines()]
    assert len(tele) == 3 * STEPS and all(t["status"] == "ok" for t in tele)
    assert all(t["solve_ms"] > 0 for t in tele)
    for line in (first / "events.jsonl").read_text().splitlines():
        assert json.loads(line)["kind"] not in ("fallback", "hard_violation")
    summary = json.loads((first / "summary.json").read_text())
    assert summary["hard_violations"] == 0
    assert all(s["min_agent_distance"] >= 0.4 for s in summary["agents"].values())
