"""The vineyard with the ROS 2 driver in the loop: ``stlfleet run --realtime --deployment``
puts one ``stlfleet driver --kind ros2`` process between each agent and its robot, and the
simulator moves each robot by the ``geometry_msgs/msg/Twist`` CDR on that robot's key — the
chain a real robot behind zenoh-bridge-ros2dds sees. Everything else is the usual fleet, under
the secure profile with certificates made for the deployment (each driver joins as robot<id>,
the only role that may put its robot's Twist).
Judged from the trajectories and the scenario file: a short run (32 s) covers the first task
window of every agent."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from stlfleet.planner.evaluation import task_from_record
from stlfleet.planner.scenario import load_scenario
from stlfleet.planner.stl import Trace
from tests.support import REPO, read_paths

VINEYARD = REPO / "scenarios" / "vineyard.toml"
STEPS = 320


@pytest.mark.scenario
def test_vineyard_through_ros2_drivers(tmp_path: Path) -> None:
    dep = tmp_path / "site.toml"
    text = (REPO / "deployments" / "vineyard-ros2.toml").read_text()
    # robot 3 on a key of another form (as rmw_zenoh or a namespace would give)
    dep.write_text(text.replace('"robot3/cmd_vel"', '"site/robot3/cmd_vel"'))
    out, certs = tmp_path / "run", tmp_path / "certs"
    made = subprocess.run(
        [sys.executable, "-m", "stlfleet", "certs", str(certs), "--fleet", "vineyard",
         "--scenario", str(VINEYARD), "--deployment", str(dep)],
        cwd=REPO, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert made.returncode == 0, made.stderr
    r = subprocess.run(
        [sys.executable, "-m", "stlfleet", "run", str(VINEYARD), "--realtime", "--steps",
         str(STEPS), "--deployment", str(dep), "--secure", str(certs), "--out", str(out), "-q",
         "--no-record"],
        cwd=REPO, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert r.returncode in (0, 1), r.stderr[-3000:]  # 1: later windows are still open
    logs = out / "logs"
    sim_log = (logs / "sim.log").read_text()
    for a, key in ((1, "robot1/cmd_vel"), (2, "robot2/cmd_vel"), (3, "site/robot3/cmd_vel")):
        assert f"robot {a} takes geometry_msgs/msg/Twist CDR on {key!r}" in sim_log
        sent = re.search(r"stopped; sent .*\bok (\d+)", (logs / f"driver{a}.log").read_text())
        assert sent and int(sent[1]) > STEPS * 0.8, a  # it passed the agent's commands on
    assert "dropped 0 (final)" in sim_log

    sc = load_scenario(VINEYARD)
    paths = read_paths(out)
    t_end = paths["agent1"][-1, 0]
    assert t_end >= 30.0
    bodies = {b: p[:, 1:] for b, p in paths.items()}
    records = json.loads((out / "tasks.json").read_text())["agents"]
    met = []
    for a in sc.agents:
        trace = Trace(paths[a.body][:, 0], bodies[a.body], bodies)
        for rec in records[str(a.id)]:
            if not rec["hard"] and rec["window"][1] <= t_end:
                rho = task_from_record(rec).robustness(trace)
                assert rho >= 0.0, (a.id, rec["label"], rec["window"], rho)
                met.append((a.id, rec["label"]))
    assert sorted(met) == [(1, "shelf 11"), (2, "shelf 2"), (3, "shelf 8")]

    poles = np.asarray([o.center for o in sc.obstacles])
    agents = [a.body for a in sc.agents]
    for i, a in enumerate(agents):
        pos = bodies[a]
        assert np.linalg.norm(pos[:, None] - poles[None], axis=-1).min() >= 0.4 - 1e-3, a
        assert np.linalg.norm(pos - bodies["human"], axis=-1).min() >= sc.human.safe_distance
        for b in agents[i + 1 :]:
            assert np.linalg.norm(pos - bodies[b], axis=-1).min() >= sc.agent_safe - 1e-3
