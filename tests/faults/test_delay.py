"""A slow link in a real-time fleet: agents on their own hosts (network namespaces joined by
veth pairs), agent 1's only link going through a delaying TCP relay (:mod:`tests.faults.relay`;
this kernel has no netem) in front of the launcher, which routes for it as a Zenoh client.

Three stages, judged from the trajectories, the events and the arrival times of the plans in
the hub namespace (``OUT/delay.json``):

* 150 ± 50 ms one way: agent 1 sees the clock and poses late and its plans reach the others
  0.2–1 s after their step; they are used in absolute time (``planner.tunnel``), below
  ``plan_max_age``;
* 700 ± 100 ms one way: its plans are more than ``plan_max_age`` old when they arrive, so agents
  2 and 3 treat robot 1 as a disc growing at its top speed from where mocap last saw it
  (``neighbour_stale``), and its commands come later than the simulator's ``command_timeout``
  and are dropped, so robot 1 stands;
* no delay: plans are fresh again (``neighbour_fresh``) and robot 1 drives on.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from stlfleet.planner.scenario import load_scenario
from tests.faults.artefacts import closest, events, paths, speed
from tests.faults.netns import SUBNET, hosts, why_no_namespaces

ROOT = Path(__file__).resolve().parents[2]
VINEYARD = ROOT / "scenarios" / "vineyard.toml"
pytestmark = [pytest.mark.network, pytest.mark.scenario]

# steps of Δt = 0.1 s at which the relay's one-way delay changes, as (step, ms, ± ms)
STAGES = ((50, 150, 50), (110, 700, 100), (150, 0, 0))
STEPS = 240
STALE, FRESH = ("neighbour_stale", "neighbour_lost"), ("neighbour_fresh", "neighbour_joined")


def about_1(evs: list[dict], agent: int, kinds: tuple[str, ...], after: float) -> list[dict]:
    """The events of ``kinds`` by ``agent`` about neighbour 1 received after wall time ``after``."""
    return [
        e
        for e in evs
        if e["agent"] == agent
        and e["kind"] in kinds
        and e.get("neighbour") == 1
        and e["wall"] >= after
    ]


def lateness(late: list[list[float]], lo: int, hi: int) -> np.ndarray:
    """How late agent 1's plans of steps lo..hi−1 reached the hub after their clock tick (s)."""
    rows = np.asarray(late)
    return rows[(rows[:, 0] >= lo) & (rows[:, 0] < hi), 1]


def test_a_delayed_link_causes_no_collision_and_the_fleet_recovers(tmp_path: Path) -> None:
    why = why_no_namespaces()
    if why:
        pytest.skip(f"network namespaces unavailable: {why}")
    sc = load_scenario(VINEYARD)
    with hosts() as h:
        r = subprocess.run(
            [
                *("ip", "netns", "exec", h.hub, sys.executable, "-m"),
                "tests.faults.delay_run",
                *(str(VINEYARD), str(tmp_path), "--agent", "1"),
                *(arg for s in STAGES for arg in ("--delay", ":".join(map(str, s)))),
                *("--steps", str(STEPS), "--hub-ip", f"{SUBNET}.1", *h.places()),
            ],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=300,
        )
    assert r.returncode == 0, r.stderr[-3000:]
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert "failure" not in summary, summary.get("failure")
    d = json.loads((tmp_path / "delay.json").read_text())
    slow, slower, off = d["changes"]
    assert [c["step"] for c in d["changes"]] == [s[0] for s in STAGES], d["changes"]
    late, measured = d["late"], {}
    # agent 1's traffic takes the relay, both ways: each of its plans under 150 ± 50 ms is at
    # least 2 × 100 ms late (its clock tick in, its plan out), which the others' are not
    under = lateness(late["1"], slow["step"] + 3, slower["step"])
    assert d["connections"] >= 1 and under.size > 20 and under.min() >= 0.2, under
    for a in ("1", "2", "3"):
        for name, lo, hi in (("150 ms", slow, slower), ("700 ms", slower, off)):
            x = lateness(late[a], lo["step"] + 3, hi["step"])
            measured[f"agent{a} plans late at {name}: min/median/max (s)"] = [
                round(float(f(x)), 3) for f in (np.min, np.median, np.max)
            ]
    evs = events(tmp_path)
    measured["stale flags at 150 ms"] = len(
        [e for a in (2, 3) for e in about_1(evs, a, STALE, slow["wall"]) if e["wall"] < slower["wall"]]
    )
    # at 700 ms both neighbours noticed agent 1's plans went stale, and both took it back after
    for a in (2, 3):
        gone = about_1(evs, a, STALE, slower["wall"])
        assert gone and gone[0]["wall"] < off["wall"], (a, gone)
        back = about_1(evs, a, STALE + FRESH, off["wall"])
        assert back and back[-1]["kind"] in FRESH, (a, back)  # fresh again, to the end
        measured[f"agent{a} detects stale (s)"] = gone[0]["wall"] - slower["wall"]
        measured[f"agent{a} fresh for good (s)"] = back[-1]["wall"] - off["wall"]
    # robot 1 stood while its commands came too late, and drove again after the delay went
    t_slower, t_off = slower["step"] * sc.dt, off["step"] * sc.dt
    v1 = speed(paths(tmp_path)["agent1"])
    during = v1[(v1[:, 0] > t_slower + 1.0) & (v1[:, 0] < t_off)]
    assert during.size and during[:, 1].max() < 0.02, during[:, 1].max()
    stop = v1[(v1[:, 0] > t_slower) & (v1[:, 1] < 0.01)]
    moves = v1[(v1[:, 0] > t_off) & (v1[:, 1] > 0.05)]
    assert stop.size and moves.size, "robot 1 did not stop and start again"
    measured["robot1 stops (s)"] = stop[0, 0] - t_slower
    measured["robot1 moves again (s)"] = moves[0, 0] - t_off
    # agent 1's plans are on time again (no relay delay left) 4 s after it went
    again = lateness(late["1"], off["step"] + 40, STEPS)
    assert again.size > 10 and np.median(again) < 0.2, again
    measured["agent1 plans late after (median s)"] = round(float(np.median(again)), 3)
    # no collision, from the raw trajectories and the scenario file
    c = closest(sc, tmp_path)
    measured |= {f"closest {k} (m)": v for k, v in c.items()}
    (tmp_path / "measured.json").write_text(json.dumps(measured, indent=1))
    print(json.dumps(measured, indent=1))
    assert c["agent"] >= sc.agent_safe, c
    assert c["pole"] >= 0.4 and c["human"] >= sc.human.safe_distance, c
