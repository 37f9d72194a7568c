"""Solver faults: a hard task made impossible on purpose (agent 1 must leave a 1.2 m disc round
its start faster than it can drive), and a solver starved of iterations. P3 then needs a hard slack
or fails (or the measured state already breaks it, which each step reports), the fallback
chain answers (shifted plan, CBF-QP of eq. 18, stop), every command is
finite and within the input bounds, it is all reported, and nothing crashes — on the agent node
itself (every command seen) and on real processes (``stlfleet run``)."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from stlfleet.agents.node import AgentNode
from stlfleet.launcher.run import run_fleet
from stlfleet.planner.scenario import load_scenario
from stlfleet.protocol.messages import CmdVel, MValue, Pose, Telemetry
from tests.faults.artefacts import events

ROOT = Path(__file__).resolve().parents[2]
VINEYARD = ROOT / "scenarios" / "vineyard.toml"
# a hard "keep out" disc of 1.2 m round agent 1's start, engaged at t = 1 s: the recovery ramp
# of a violated hard task (cbf.py) gives 2 s to get out, and that needs 2.4 s at top speed
IMPOSSIBLE = (
    '{ op = "G", kind = "avoid", center = [0.5, 2.3], radius = 1.2, window = [1, 30], '
    "hard = true },"
)


def impossible_scenario(tmp_path: Path, *, max_iter: int | None = None) -> Path:
    """The vineyard with the impossible hard task first in agent 1's list (and, optionally, a
    solver allowed ``max_iter`` iterations and no second solver)."""
    text = VINEYARD.read_text()
    first = re.search(r"\[\[agents\]\]\nid = 1\n.*?tasks = \[\n", text, re.S)
    assert first is not None
    text = text[: first.end()] + f"  {IMPOSSIBLE}\n" + text[first.end() :]
    if max_iter is not None:
        text = text.replace("[nmpc]\n", f'[nmpc]\nmax_iter = {max_iter}\nretry_solver = ""\n')
    path = tmp_path / "impossible.toml"
    path.write_text(text)
    return path


def drive(node: AgentNode, steps: int) -> tuple[list[CmdVel], list[Telemetry]]:
    """Run agent 1 alone for ``steps`` steps, integrating its own commands (others stand)."""
    sc = node.scenario
    spec = sc.agent(node.agent_id)
    dyn = node.planner.dynamics
    x = dyn.state_from_pose(*spec.start)
    others = {a.body: a.start for a in sc.agents if a.id != node.agent_id}
    cmds, tels = [], []
    for k in range(steps):
        t = k * sc.dt
        for body, (px, py, th) in others.items():
            node.receive(Pose(body, t, px, py, th))
        node.receive(Pose(spec.body, t, float(x[0]), float(x[1]), float(dyn.heading(x))))
        node.receive(Pose(sc.human.body, t, *sc.human.position(t), 0.0))
        node.begin_step(k, t)
        out = node.finish_step(k, t)
        cmd = next(m for m in out if isinstance(m, CmdVel))
        cmds.append(cmd)
        tels += [m for m in out if isinstance(m, Telemetry)]
        x = dyn.step(x, np.asarray(cmd.u), sc.dt)
    return cmds, tels


@pytest.mark.parametrize("max_iter", [None, 2])
def test_every_command_is_finite_and_bounded_and_the_fallbacks_are_reported(
    tmp_path: Path, max_iter: int | None
) -> None:
    sc = load_scenario(impossible_scenario(tmp_path, max_iter=max_iter))
    assert any(k.hard and k.origin == "scenario" for k in sc.agent(1).tasks)
    node = AgentNode(sc, 1)
    for j in (2, 3):  # live neighbours that have said nothing yet
        node.set_live(j, True, 0.0)
        node.receive(MValue(j, 0, 0.0, 900.0, *sc.agent(j).start[:2]))
    cmds, tels = drive(node, 40)
    u_max = np.asarray(sc.agent(1).u_max)
    for c in cmds:
        assert all(math.isfinite(v) for v in c.u), c
        assert np.all(np.abs(c.u) <= u_max + 1e-9), c
    statuses = {t.status for t in tels} | {t.fallback for t in tels}
    kinds = {e.kind for e in node.take_events()}
    if max_iter is None:  # the impossible task: every step says the hard CBF is broken
        assert "hard_violation" in statuses and "hard_violation" in kinds, (statuses, kinds)
    else:  # the starved solver fails: the chain answers, each answer an event
        used = {s for s in statuses if s.startswith("fallback:")}
        assert used and used <= {"fallback:shifted", "fallback:cbf_qp", "fallback:stop"}, used
        assert "fallback" in kinds, kinds


@pytest.mark.network
@pytest.mark.scenario
def test_an_impossible_task_on_real_processes_is_reported_and_nothing_crashes(
    tmp_path: Path,
) -> None:
    path = impossible_scenario(tmp_path, max_iter=2)
    out = tmp_path / "run"
    summary = run_fleet(path, load_scenario(path), out, steps=60, record=False)
    assert "failure" not in summary and "ended_early" not in summary, summary
    for i in (1, 2, 3):
        log = (out / "logs" / f"agent{i}.log").read_text()
        assert "mission over after 60 steps" in log and "Traceback" not in log, log[-2000:]
    a1 = json.loads((out / "summary.json").read_text())["agents"]["1"]
    assert a1["solver_failures"] > 0 and a1["fallbacks"] == a1["solver_failures"]
    tasks = json.loads((out / "tasks.json").read_text())["agents"]["1"]
    assert any(t["hard"] and not t["satisfied"] for t in tasks)  # reported as missed
    fallbacks = [e for e in events(out) if e["kind"] == "fallback" and e["agent"] == 1]
    assert fallbacks
    print(f"agent 1: {a1['solver_failures']} failed solves answered by fallbacks")
