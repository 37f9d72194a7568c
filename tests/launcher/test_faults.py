"""Fault injection on a real distributed fleet: a robot's process killed mid-run, a late joiner."""

from __future__ import annotations

import csv
import json
import os
import signal
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

from stlfleet.launcher.run import Child, run_fleet
from stlfleet.planner.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[2]
VINEYARD = ROOT / "scenarios" / "vineyard.toml"
pytestmark = [pytest.mark.network, pytest.mark.scenario]


def events(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]


def paths(out: Path) -> dict[str, np.ndarray]:
    rows: dict[str, list[tuple[float, float, float]]] = defaultdict(list)
    with open(out / "trajectories.csv", newline="") as f:
        for r in csv.DictReader(f):
            rows[r["body"]].append((float(r["t"]), float(r["x"]), float(r["y"])))
    return {b: np.asarray(v) for b, v in rows.items()}


def telemetry_steps(out: Path) -> dict[int, list[int]]:
    steps: dict[int, list[int]] = defaultdict(list)
    for line in (out / "telemetry.jsonl").read_text().splitlines():
        r = json.loads(line)
        steps[r["agent"]].append(r["step"])
    return steps


def assert_safe(out: Path, bodies: list[str], after: float = 0.0) -> None:
    """No robot of ``bodies`` came closer than the safe distances to poles, robots or the human."""
    sc = load_scenario(VINEYARD)
    p = paths(out)
    poles = np.asarray([o.center for o in sc.obstacles])
    robots = [f"agent{a.id}" for a in sc.agents]
    for b in bodies:
        mine = p[b][p[b][:, 0] >= after][:, 1:]
        assert np.linalg.norm(mine[:, None] - poles[None], axis=-1).min() >= 0.4, b
        n = len(mine)
        human = p["human"][p["human"][:, 0] >= after][:n, 1:]
        assert np.linalg.norm(mine - human, axis=-1).min() >= sc.human.safe_distance, b
        for other in robots:
            if other == b:
                continue
            theirs = p[other][p[other][:, 0] >= after][:n, 1:]
            d = np.linalg.norm(mine - theirs, axis=-1).min()
            assert d >= sc.agent_safe, (b, other, d)


def test_killed_agent_is_dropped_within_2s_and_the_fleet_carries_on(tmp_path: Path) -> None:
    sc = load_scenario(VINEYARD)
    handles: dict[str, Child] = {}
    killed: dict[str, float] = {}

    def on_start(kids: list[Child]) -> None:
        handles.update({k.name: k for k in kids})

    def progress(step: int, _n: int) -> None:
        if step >= 150 and not killed and handles.get("agent3") and handles["agent3"].proc:
            os.kill(handles["agent3"].proc.pid, signal.SIGKILL)
            killed["wall"], killed["step"] = time.time(), step

    summary = run_fleet(VINEYARD, sc, tmp_path, steps=400, progress=progress, on_start=on_start)
    assert killed, "the run ended before agent 3 could be killed"
    assert summary["ended_early"] == ["agent3"]
    lost = [e for e in events(tmp_path) if e["kind"] == "neighbour_lost" and e["neighbour"] == 3]
    assert {e["agent"] for e in lost} == {1, 2}
    for e in lost:
        assert e["wall"] - killed["wall"] <= 2.0, e
    steps = telemetry_steps(tmp_path)
    assert max(steps[1]) == max(steps[2]) == 399  # the others kept planning to the end
    # the launcher sees the clock a few steps after the agents do, so the kill lands a bit later
    assert max(steps[3]) <= killed["step"] + 20
    # the dead robot stopped where it was and the others kept clear of it and of everything else
    p = paths(tmp_path)
    after = p["agent3"][p["agent3"][:, 0] >= (killed["step"] + 10) * sc.dt][:, 1:]
    assert np.ptp(after, axis=0).max() < 0.06
    assert_safe(tmp_path, ["agent1", "agent2"])
    # agent 1 and 2's first tasks (F[15,30]) were still met
    tasks = json.loads((tmp_path / "tasks.json").read_text())["agents"]
    for a in ("1", "2"):
        first = [t for t in tasks[a] if t["window"] == [15.0, 30.0]]
        assert first and all(t["satisfied"] for t in first), (a, first)


def test_late_agent_is_picked_up(tmp_path: Path) -> None:
    sc = load_scenario(VINEYARD)
    summary = run_fleet(
        VINEYARD,
        sc,
        tmp_path,
        steps=300,
        delays={"agent3": 5.0},  # mission seconds
        extra_args={"sim": ["--wait-agents", "2"]},
    )
    assert "ended_early" not in summary
    joined = [
        e for e in events(tmp_path) if e["kind"] == "neighbour_joined" and e["neighbour"] == 3
    ]
    assert {e["agent"] for e in joined} == {1, 2}
    assert all(e["t"] > 1.0 for e in joined)  # after the mission had started
    steps = telemetry_steps(tmp_path)
    assert min(steps[3]) > 10 and max(steps[3]) == 299  # it joined late and then ran along
    assert min(steps[1]) == 0
    assert_safe(tmp_path, ["agent1", "agent2", "agent3"])
