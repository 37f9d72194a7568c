"""planner.stl.fig4_group (the task groups of Fig. 4) and planner.cbf.agent_separation (the
agent–agent CBF value of eq. 24)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from stlfleet.planner.cbf import agent_separation
from stlfleet.planner.scenario import load_scenario
from stlfleet.planner.stl import (
    FIG4_GROUPS,
    HARD_AGENT,
    HARD_HUMAN,
    HARD_OBSTACLE,
    SOFT_HUMAN,
    SOFT_ORIGINAL,
    Predicate,
    Task,
    fig4_group,
    task_group,
)

ROOT = Path(__file__).resolve().parents[2]


def test_groups_of_task_fields() -> None:
    assert fig4_group(hard=False) == SOFT_ORIGINAL
    assert fig4_group(hard=False, origin="agent 1 go to shelf 2") == SOFT_HUMAN
    assert fig4_group(hard=True) == HARD_OBSTACLE
    assert fig4_group(hard=True, origin="avoid shelf 3") == HARD_OBSTACLE
    assert fig4_group(hard=True, body="human") == HARD_HUMAN
    assert fig4_group(hard=True, body="walker", human_body="walker") == HARD_HUMAN
    assert fig4_group(hard=True, body="agent2") == HARD_AGENT
    assert fig4_group(hard=True, body="forklift") == HARD_OBSTACLE
    assert set(FIG4_GROUPS) == {SOFT_ORIGINAL, SOFT_HUMAN, HARD_OBSTACLE, HARD_HUMAN, HARD_AGENT}


@pytest.mark.parametrize(
    ("uid", "group"),
    [
        ("obstacle:pole 3", HARD_OBSTACLE),
        ("human:avoid", HARD_HUMAN),
        ("a12:s3", SOFT_ORIGINAL),
        ("script-1:s:0", SOFT_HUMAN),
        ("script-1:h:0", HARD_OBSTACLE),
    ],
)
def test_groups_of_uids(uid: str, group: str) -> None:
    assert fig4_group(uid=uid) == group


def test_the_scenario_tasks_fall_in_their_groups() -> None:
    sc = load_scenario(ROOT / "scenarios" / "vineyard.toml")
    end = sc.duration
    assert {task_group(t) for t in sc.obstacle_tasks(end)} == {HARD_OBSTACLE}
    assert {task_group(t) for t in sc.human_task(end)} == {HARD_HUMAN}
    assert {task_group(t) for a in sc.agents for t in a.tasks} == {SOFT_ORIGINAL}
    # a task's fields and its uid agree
    for t in (*sc.obstacle_tasks(end), *sc.human_task(end), *sc.agents[0].tasks):
        assert task_group(t) == fig4_group(uid=t.uid)
    follow = Task("G", Predicate("avoid", (0, 0), 0.35, "human"), 0, 9, hard=True, origin="f")
    assert task_group(follow) == HARD_HUMAN


def test_agent_separation() -> None:
    assert agent_separation((0.0, 0.0), (3.0, 4.0), 0.4) == pytest.approx(4.6)
    assert isinstance(agent_separation((0.0, 0.0), (0.3, 0.0), 0.4), float)
    a = np.array([[0.0, 0.0], [1.0, 0.0]])
    b = np.array([[0.0, 0.3], [1.0, 1.0]])
    np.testing.assert_allclose(agent_separation(a, b, 0.4), [-0.1, 0.6])
