"""A slow link in a real-time fleet: agents on their own hosts (network namespaces joined by
veth pairs), agent 1's only link going through a delaying TCP relay (:mod:`tests.faults.relay`;
this kernel has no netem) in front of the launcher, which routes for it as a Zenoh client.

Three stages, judged from the trajectories, the events and the arrival times of the plans in
the hub namespace (``OUT/delay.json``):

* 150 ± 50 ms one way: agent 1 sees the clock and poses late and its plans reach the others
  about 0.35–0.45 s (median) after their step; they are used in absolute time
  (``planner.tunnel``), below ``plan_max_age``; its commands come later than the simulator
  keeps a command, so robot 1 stands;
* 700 ± 100 ms one way: its plans are more than ``plan_max_age`` old when they arrive, so agents
  2 and 3 treat robot 1 as a disc growing at its top speed from where mocap last saw it
  (``neighbour_stale``), and its commands come later than the simulator's ``command_timeout``
  and are dropped, so robot 1 stands;
* no delay: plans are fresh again (``neighbour_fresh``) and robot 1 drives on.

One run serves all the tests of the module. Measured here (Dec 2026): under 150 ± 50 ms robot
1's commands arrive 0.3–0.45 s after their step, later than the simulator keeps a command
(``command_timeout``, 0.15 s from its step), so they are dropped and robot 1 stands (it moved
1 cm in 6 s). With the earlier hold of 0.5 s it drove on commands acting that late, and in two
runs of eight it came 0.34 m from robot 2 (d_safe 0.4 m) or 0.37 m from a pole; every stage is
now judged strictly.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from stlfleet.planner.scenario import Scenario, load_scenario
from tests.faults.artefacts import closest, events, paths, speed
from tests.faults.netns import hosts, run_in_hub, why_no_namespaces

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


def closest_in(sc: Scenario, out: Path, lo: float, hi: float) -> dict[str, float]:
    """:func:`closest` over the samples of mission time lo ≤ t < hi."""
    p = paths(out)
    robots = [a.body for a in sc.agents]
    n = min(len(p[b]) for b in robots)
    t = p[robots[0]][:n, 0]
    keep = (t >= lo) & (t < hi)
    at = {b: p[b][:n][keep, 1:] for b in robots}
    poles = np.asarray([o.center for o in sc.obstacles])
    pole = min(float(np.linalg.norm(at[b][:, None] - poles[None], axis=-1).min()) for b in robots)
    agent = min(
        float(np.linalg.norm(at[a] - at[b], axis=1).min())
        for i, a in enumerate(robots)
        for b in robots[i + 1 :]
    )
    return {"pole": pole, "agent": agent}


@dataclass(frozen=True)
class Run:
    sc: Scenario
    out: Path
    delay: dict
    events: list[dict]
    measured: dict

    def stage(self, i: int) -> tuple[float, float]:
        """Mission times (s) from the i-th delay change to the next one (or the end)."""
        ch = self.delay["changes"]
        hi = ch[i + 1]["step"] if i + 1 < len(ch) else STEPS
        return ch[i]["step"] * self.sc.dt, hi * self.sc.dt


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Run:
    why = why_no_namespaces()
    if why:
        pytest.skip(f"network namespaces unavailable: {why}")
    sc, out = load_scenario(VINEYARD), tmp_path_factory.mktemp("delay")
    with hosts() as h:
        args = [str(VINEYARD), str(out), "--agent", "1", "--steps", str(STEPS)]
        args += [arg for s in STAGES for arg in ("--delay", ":".join(map(str, s)))]
        run_in_hub(h, "tests.faults.delay_run", args, out)
    d = json.loads((out / "delay.json").read_text())
    # each change is made when the launcher sees the clock reach its step: on a loaded machine
    # its loop may see a tick late; the stages are judged from the steps of the changes made
    made, planned = [c["step"] for c in d["changes"]], [s[0] for s in STAGES]
    assert len(made) == len(planned), d["changes"]
    assert all(p <= m <= p + 3 for m, p in zip(made, planned, strict=True)), d["changes"]
    return Run(sc, out, d, events(out), {})


def test_the_delayed_agent_talks_only_through_the_relay(run: Run) -> None:
    """Each plan of agent 1 under 150 ± 50 ms reaches the hub at least 2 × 100 ms after its
    clock tick (the tick in, the plan out, both through the relay); the others' are on time."""
    late = run.delay["late"]
    slow, slower, off = run.delay["changes"]
    under = lateness(late["1"], slow["step"] + 3, slower["step"])
    assert run.delay["connections"] >= 1 and under.size > 20 and under.min() >= 0.2, under
    for a in ("1", "2", "3"):
        for name, lo, hi in (("150 ms", slow, slower), ("700 ms", slower, off)):
            x = lateness(late[a], lo["step"] + 3, hi["step"])
            run.measured[f"agent{a} plans late at {name}: min/median/max (s)"] = [
                round(float(f(x)), 3) for f in (np.min, np.median, np.max)
            ]
    # 4 s after the delay went, agent 1's plans are on time again (nothing left in the relay:
    # the 2 × 150 ms are gone, whatever the load of the machine adds to both)
    again = lateness(late["1"], off["step"] + 40, STEPS)
    assert again.size > 10 and np.median(again) < np.median(under) - 0.15, (again, under)
    run.measured["agent1 plans late after (median s)"] = round(float(np.median(again)), 3)
    report(run)


def test_stale_plans_are_noticed_robot_1_stands_and_the_fleet_recovers(run: Run) -> None:
    slow, slower, off = run.delay["changes"]
    evs = run.events
    run.measured["stale flags at 150 ms"] = sum(
        e["wall"] < slower["wall"] for a in (2, 3) for e in about_1(evs, a, STALE, slow["wall"])
    )
    # at 700 ms both neighbours noticed agent 1's plans went stale, and both took it back after
    for a in (2, 3):
        gone = about_1(evs, a, STALE, slower["wall"])
        assert gone and gone[0]["wall"] < off["wall"], (a, gone)
        back = about_1(evs, a, STALE + FRESH, off["wall"])
        assert back and back[-1]["kind"] in FRESH, (a, back)  # fresh again, to the end
        run.measured[f"agent{a} detects stale (s)"] = gone[0]["wall"] - slower["wall"]
        run.measured[f"agent{a} fresh for good (s)"] = back[-1]["wall"] - off["wall"]
    # robot 1 stood while its commands came too late, and drove again after the delay went
    t_slower, t_off = run.stage(1)
    v1 = speed(paths(run.out)["agent1"])
    during = v1[(v1[:, 0] > t_slower + 1.0) & (v1[:, 0] < t_off)]
    assert during.size and during[:, 1].max() < 0.02, during[:, 1].max()
    stop = v1[(v1[:, 0] > t_slower) & (v1[:, 1] < 0.01)]
    moves = v1[(v1[:, 0] > t_off) & (v1[:, 1] > 0.05)]
    assert stop.size and moves.size, "robot 1 did not stop and start again"
    run.measured["robot1 stops (s)"] = stop[0, 0] - t_slower
    run.measured["robot1 moves again (s)"] = moves[0, 0] - t_off
    report(run)


def test_no_collision_before_the_delay_while_robot_1_stands_and_after(run: Run) -> None:
    """From the raw trajectories and the scenario file: all but the 150 ms stage."""
    for name, (lo, hi) in (
        ("before", (0.0, run.stage(0)[0])),
        ("from 700 ms on", (run.stage(1)[0], STEPS * run.sc.dt)),
    ):
        c = closest_in(run.sc, run.out, lo, hi)
        run.measured.update({f"closest {k} {name} (m)": v for k, v in c.items()})
        report(run)
        assert c["agent"] >= run.sc.agent_safe and c["pole"] >= 0.4, (name, c)
    assert closest(run.sc, run.out)["human"] >= run.sc.human.safe_distance


def test_no_collision_with_150_ms_of_delay_on_robot_1s_link(run: Run) -> None:
    c = closest_in(run.sc, run.out, *run.stage(0))
    run.measured.update({f"closest {k} at 150 ms (m)": v for k, v in c.items()})
    report(run)
    assert c["agent"] >= run.sc.agent_safe and c["pole"] >= 0.4, c


def report(run: Run) -> None:
    """Keep what was measured so far in OUT/measured.json (and print it, for ``-s``)."""
    (run.out / "measured.json").write_text(json.dumps(run.measured, indent=1))
    print(json.dumps(run.measured, indent=1))
