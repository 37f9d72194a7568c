"""Mocap faults in the closed loop on real processes (``stlfleet run``, lockstep): agent 1's body
drops out, reads NaN, jumps by 0.5 m and freezes, one after another (``gateway --fault``). The
gateway names the body and the reason each time and says when it is good again; the robot stops
on stale or invalid poses and drives on when good poses return. Judged from the trajectories."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from stlfleet.launcher.run import run_fleet
from stlfleet.planner.scenario import load_scenario
from tests.faults.artefacts import closest, events, paths, speed

ROOT = Path(__file__).resolve().parents[2]
VINEYARD = ROOT / "scenarios" / "vineyard.toml"
pytestmark = [pytest.mark.network, pytest.mark.scenario]

# (kind, start, end) in mission seconds, what the gateway calls it; the jump lasts 8 samples (the
# gateway reacquires a body after 10 jumps in a row, taking the new position as the track)
FAULTS = [
    ("dropout", 4.0, 5.0, "missing"),
    ("nan", 6.5, 7.5, "non_finite"),
    ("jump", 9.0, 9.8, "jump"),
    ("frozen", 11.0, 12.0, "frozen"),
]
FROZEN_AFTER = 0.3


def test_mocap_faults_stop_the_robot_and_it_resumes(tmp_path: Path) -> None:
    sc = load_scenario(VINEYARD)
    specs = [f"--fault=agent1:{k}:{a}:{b}" for k, a, b, _ in FAULTS]
    summary = run_fleet(
        VINEYARD,
        sc,
        tmp_path,
        steps=135,
        record=False,
        extra_args={
            # a real feed always has some noise; a frozen tracker repeats itself bit for bit
            "sim": ["--noise", "0.001"],
            "gateway": [f"--frozen-after={FROZEN_AFTER}", *specs],
        },
    )
    assert "failure" not in summary, summary.get("failure")
    log = (tmp_path / "logs" / "gateway.log").read_text()
    faults = re.findall(r"pose fault: (\w+) (\w+) at t=([\d.]+) s", log)
    back = re.findall(r"poses of (\w+) good again at t=([\d.]+) s", log)
    assert [(b, r) for b, r, _ in faults] == [("agent1", r) for *_, r in FAULTS], log[-3000:]
    assert [b for b, _ in back] == ["agent1"] * len(FAULTS)
    stops = [e for e in events(tmp_path) if e["kind"] == "stop" and e["agent"] == 1]
    p1 = paths(tmp_path)["agent1"]  # the poses the gateway let through: none while faulty
    v1 = speed(p1)
    v_max = sc.agent(1).u_max[0]
    rows = []
    for (kind, a, b, _), (_, _, t_fault), (_, t_back) in zip(FAULTS, faults, back, strict=True):
        detect = float(t_fault) - a
        assert -0.05 <= detect <= 0.7, (kind, detect)  # max_age 0.5 s for a silent body
        assert b - 0.05 <= float(t_back) <= b + 0.25, (kind, t_back)
        # the agent commanded zero every step from 0.5 s after its last good pose until good
        # poses returned (its pose_max_age) ...
        own = sorted(e["t"] for e in stops if a <= e["t"] <= b + 0.1)
        assert own, f"agent 1 did not stop during the {kind} fault"
        assert own[0] <= a + FROZEN_AFTER + 0.6 and own[-1] >= b - 0.15, (kind, own)
        assert np.all(np.diff(np.round(np.asarray(own) / sc.dt)) == 1), (kind, own)
        # ... so the robot went no further than it could before the stop
        before, after = p1[p1[:, 0] < a][-1], p1[p1[:, 0] >= b - 1e-6][0]
        moved = float(np.hypot(*(after[1:] - before[1:])))
        assert moved <= v_max * (own[0] - before[0]) + 0.03, (kind, moved)
        # ... and drove on once good poses were back
        moving = v1[(v1[:, 0] > b) & (v1[:, 1] > 0.03)]
        assert moving.size, f"robot 1 did not move again after the {kind} fault"
        rows.append((kind, detect, own[0] - a, moving[0, 0] - b))
    for kind, detect, stop, resume in rows:
        print(f"{kind}: gateway {detect:.2f} s, robot stopped {stop:.2f} s, moving {resume:.2f} s")
    c = closest(sc, tmp_path)
    print(c)
    assert c["agent"] >= sc.agent_safe and c["pole"] >= 0.4, c
    assert c["human"] >= sc.human.safe_distance, c
