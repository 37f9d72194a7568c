"""A cut link in a real-time fleet: agents on their own hosts (network namespaces joined by veth
pairs), agent 1's link set down mid-run and up again (``ip link set … down`` / ``up``).

While cut off, agent 1 gets neither the clock nor its pose, so its robot stops (the drive's
command timeout); agents 2 and 3 no longer get its plans and avoid the disc of everything it can
reach from where it was last seen (``planner.tunnel``), then, once its lease expires, the robot
mocap still sees. After the link returns the fleet carries on. Judged from the trajectories."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from stlfleet.planner.scenario import load_scenario
from tests.faults.artefacts import closest, events, paths, speed, telemetry
from tests.faults.netns import hosts, run_in_hub, why_no_namespaces

ROOT = Path(__file__).resolve().parents[2]
VINEYARD = ROOT / "scenarios" / "vineyard.toml"
pytestmark = [pytest.mark.network, pytest.mark.scenario]

DOWN, UP, STEPS = 100, 140, 240  # steps of Δt = 0.1 s: the link is down for 4 s from t ≈ 10 s


def first(evs: list[dict], agent: int, kinds: tuple[str, ...], after: float) -> dict | None:
    """The first event of ``kinds`` by ``agent`` about neighbour 1 received after wall time
    ``after`` (an agent that stalled stamps its events with the time of its last step)."""
    return next(
        (
            e
            for e in evs
            if e["agent"] == agent
            and e["kind"] in kinds
            and e.get("neighbour") == 1
            and e["wall"] >= after
        ),
        None,
    )


def test_a_cut_link_causes_no_collision_and_the_fleet_recovers(tmp_path: Path) -> None:
    why = why_no_namespaces()
    if why:
        pytest.skip(f"network namespaces unavailable: {why}")
    sc = load_scenario(VINEYARD)
    with hosts() as h:
        args = [str(VINEYARD), str(tmp_path), "--link", h.links[1], "--steps", str(STEPS)]
        args += ["--down", str(DOWN), "--up", str(UP)]
        run_in_hub(h, "tests.faults.partition_run", args, tmp_path)
    cut = json.loads((tmp_path / "cut.json").read_text())
    t_down, t_up = cut["down_step"] * sc.dt, cut["up_step"] * sc.dt
    evs = events(tmp_path)
    measured: dict[str, float] = {}
    for a in (2, 3):  # both noticed agent 1 went quiet, and both took it back
        gone = first(evs, a, ("neighbour_stale", "neighbour_lost"), cut["down"])
        back = first(evs, a, ("neighbour_fresh", "neighbour_joined"), cut["up"])
        assert gone is not None and gone["wall"] < cut["up"], (a, gone)
        assert back is not None, [e for e in evs if e["agent"] == a and e.get("neighbour") == 1]
        measured[f"agent{a} detects (s)"] = gone["wall"] - cut["down"]
        measured[f"agent{a} back (s)"] = back["wall"] - cut["up"]
    # robot 1 stood while cut off and drove again after the link came back
    v1 = speed(paths(tmp_path)["agent1"])
    during = v1[(v1[:, 0] > t_down + 1.0) & (v1[:, 0] < t_up)]
    assert during.size and during[:, 1].max() < 0.02, during[:, 1].max()
    stop = v1[(v1[:, 0] > t_down) & (v1[:, 1] < 0.01)]
    moves = v1[(v1[:, 0] > t_up) & (v1[:, 1] > 0.05)]
    assert stop.size and moves.size, "robot 1 did not stop and start again"
    measured["robot1 stops (s)"] = stop[0, 0] - t_down
    measured["robot1 moves again (s)"] = moves[0, 0] - t_up
    # agent 1 planned again, to the end of the run
    steps1 = [row["step"] for row in telemetry(tmp_path) if row["agent"] == 1]
    assert max(steps1) >= STEPS - 5 and any(s > cut["up_step"] for s in steps1)
    # no collision, from the raw trajectories and the scenario file
    c = closest(sc, tmp_path)
    measured |= {f"closest {k} (m)": v for k, v in c.items()}
    (tmp_path / "measured.json").write_text(json.dumps(measured, indent=1))
    print(json.dumps(measured, indent=1))
    assert c["agent"] >= sc.agent_safe, c
    assert c["pole"] >= 0.4 and c["human"] >= sc.human.safe_distance, c
