"""Scenarios that cannot be run safely are refused, each problem naming its field: a robot on a
pole, robots or the person too close at t = 0, a shelf inside a pole's clearance, a shelf sealed
off by poles; and the same check for one commanded goal (place_problem)."""

from __future__ import annotations

import copy
import math
from pathlib import Path
from unittest import mock

import pytest

from stlfleet.planner import validation
from stlfleet.planner.scenario import Scenario, ScenarioError, load_scenario, parse_scenario
from stlfleet.planner.validation import place_problem, scenario_problems

SCENARIOS = Path(__file__).resolve().parents[2] / "scenarios"
VINEYARD = SCENARIOS / "vineyard.toml"


def doc() -> dict:
    """A valid 4 × 3 m scenario: one pole in the middle, three shelves, two agents."""
    return {
        "scenario": {"name": "mini", "duration": 60.0},
        "arena": {"size": [4.0, 3.0]},
        "obstacles": [{"name": "pole", "center": [2.0, 1.5], "clearance": 0.4}],
        "places": [
            {"name": "shelf 1", "center": [0.5, 0.5]},
            {"name": "shelf 2", "center": [3.5, 2.5], "radius": 0.3},
            {"name": "shelf 3", "center": [2.0, 2.5]},
        ],
        "agents": [
            {
                "id": 1,
                "start": [0.5, 1.5, 0.0],
                "tasks": [{"op": "F", "place": "shelf 2", "window": [10, 20]}],
            },
            {
                "id": 2,
                "start": [3.5, 1.5, 3.14],
                "tasks": [{"op": "F", "place": "shelf 1", "window": [5, 25]}],
            },
        ],
    }


def unchecked(d: dict) -> Scenario:
    """The scenario of ``d`` without the safety check (to list its problems)."""
    with mock.patch.object(validation, "scenario_problems", return_value=[]):
        return parse_scenario(d, "mini.toml")


def problems(d: dict) -> list[tuple[str, str]]:
    return [(p.field, p.message) for p in scenario_problems(unchecked(d))]


def refused(d: dict) -> ScenarioError:
    with pytest.raises(ScenarioError) as info:
        parse_scenario(d, "mini.toml")
    return info.value


def sealed(d: dict, centre: tuple[float, float] = (2.0, 2.0), ring: float = 0.6) -> dict:
    """``d`` with its pole replaced by six poles in a ring of ``ring`` m around ``centre`` (their
    0.4 m clearances overlap) and shelf 3 in the middle."""
    d = copy.deepcopy(d)
    d["obstacles"] = [
        {
            "name": f"pole {k + 1}",
            "center": [
                centre[0] + ring * math.cos(k * math.pi / 3),
                centre[1] + ring * math.sin(k * math.pi / 3),
            ],
            "clearance": 0.4,
        }
        for k in range(6)
    ]
    d["places"][2]["center"] = list(centre)
    return d


# --- a valid scenario ------------------------------------------------------------------------


def test_the_small_scenario_has_no_problems() -> None:
    assert problems(doc()) == []
    sc = parse_scenario(doc(), "mini.toml")
    assert sc.name == "mini"


@pytest.mark.parametrize("path", sorted(SCENARIOS.glob("*.toml")), ids=lambda p: p.name)
def test_the_shipped_scenarios_pass(path: Path) -> None:
    sc = load_scenario(path)  # would raise on any problem
    assert scenario_problems(sc) == []


def test_the_vineyard_passes() -> None:
    assert scenario_problems(load_scenario(VINEYARD)) == []


# --- start poses -----------------------------------------------------------------------------


def test_a_robot_on_a_pole_is_refused() -> None:
    d = doc()
    d["agents"][0]["start"] = [2.0, 1.5, 0.0]
    assert problems(d) == [
        ("agents[0].start", "(2, 1.5) is 0.000 m from pole, inside its 0.4 m clearance")
    ]
    err = refused(d)
    assert err.field == "agents[0].start"
    assert str(err).startswith("mini.toml: agents[0].start: (2, 1.5) is 0.000 m from pole")


def test_a_robot_just_inside_a_clearance_is_refused_and_on_its_edge_is_not() -> None:
    d = doc()
    d["agents"][0]["start"] = [1.61, 1.5, 0.0]
    assert problems(d) == [
        ("agents[0].start", "(1.61, 1.5) is 0.390 m from pole, inside its 0.4 m clearance")
    ]
    d["agents"][0]["start"] = [1.6, 1.5, 0.0]
    assert problems(d) == []


def test_two_robots_too_close_are_refused() -> None:
    d = doc()
    d["agents"][1]["start"] = [0.75, 1.5, 0.0]
    assert problems(d) == [
        ("agents[1].start", "0.250 m from agent 1's start, closer than agent_safe_distance 0.4")
    ]
    d["scenario"]["agent_safe_distance"] = 0.2
    assert problems(d) == []


def test_a_robot_inside_the_persons_safe_distance_at_t0_is_refused() -> None:
    d = doc()
    d["human"] = {"path": [[0.0, 0.5, 1.8], [10.0, 3.0, 0.5]], "safe_distance": 0.35}
    ((field, message),) = problems(d)
    assert field == "agents[0].start"
    assert message == (
        "(0.5, 1.5) is 0.300 m from the person at t = 0 (0.5, 1.8), inside human.safe_distance 0.35"
    )
    d["human"]["path"][0] = [0.0, 0.5, 1.9]  # 0.4 m away
    assert problems(d) == []


def test_a_robot_outside_the_wall_margin_is_refused() -> None:
    d = doc()
    d["agents"][0]["start"] = [0.05, 1.5, 0.0]
    ((field, message),) = problems(d)
    assert field == "agents[0].start"
    assert "outside the arena's inner rectangle [0.1, 3.9] × [0.1, 2.9] m" in message


# --- places ----------------------------------------------------------------------------------


def test_a_shelf_inside_a_poles_clearance_is_refused() -> None:
    d = doc()
    d["places"][2]["center"] = [2.0, 1.6]  # 0.1 m from the pole: all of it within 0.41 m
    ((field, message),) = problems(d)
    assert field == "places[2].center"
    assert message.startswith("shelf 3: the disc (2, 1.6) r = 0.2 m lies inside pole's 0.4 m")
    assert refused(d).field == "places[2].center"


def test_a_shelf_partly_inside_a_clearance_is_fine() -> None:
    d = doc()
    # 0.3 m from the pole: its far part (0.45 m from the pole, 0.05 m inside its edge) is clear
    d["places"][2]["center"] = [2.0, 1.8]
    assert problems(d) == []


def test_a_shelf_between_two_poles_names_both() -> None:
    d = doc()
    d["obstacles"].append({"name": "post", "center": [2.0, 2.1], "clearance": 0.4})
    d["places"][2]["center"] = [2.0, 1.8]
    ((field, message),) = problems(d)
    assert field == "places[2].center"
    assert "the clearances of pole (0.4 m), post (0.4 m)" in message


def test_a_task_on_a_bad_shelf_is_reported_once_under_the_place() -> None:
    d = doc()
    d["places"][0]["center"] = [2.0, 1.5]
    assert [f for f, _ in problems(d)] == ["places[0].center"]


def test_a_coordinate_task_inside_a_pole_names_its_center() -> None:
    d = doc()
    d["agents"][1]["tasks"].append(
        {"op": "F", "center": [2.1, 1.5], "radius": 0.2, "window": [30, 40]}
    )
    ((field, message),) = problems(d)
    assert field == "agents[1].tasks[1].center"
    assert message.startswith("(2.1, 1.5): the disc (2.1, 1.5) r = 0.2 m lies inside pole's")


def test_a_shelf_sealed_off_by_poles_is_unreachable() -> None:
    d = sealed(doc())
    d["agents"][0]["tasks"].append({"op": "F", "place": "shelf 3", "window": [30, 40]})
    found = problems(d)
    assert [f for f, _ in found] == ["places[2].center", "agents[0].tasks[1].place"]
    assert found[0][1] == (
        "shelf 3 is unreachable from every agent's start: no collision-free path around the "
        "obstacles' clearances reaches it"
    )
    assert found[1][1].startswith("shelf 3: unreachable from (0.50, 1.50): no collision-free path")
    err = refused(d)
    assert err.field == "places[2].center"
    assert "agents[0].tasks[1].place" in err.message  # every problem is listed


def test_a_shelf_reachable_only_from_inside_the_ring_is_an_agents_problem() -> None:
    d = sealed(doc())
    d["agents"][1]["start"] = [2.0, 2.0, 0.0]  # inside the ring, on shelf 3
    d["agents"][1]["tasks"] = [{"op": "F", "place": "shelf 3", "window": [5, 25]}]
    d["agents"][0]["tasks"].append({"op": "F", "place": "shelf 3", "window": [30, 40]})
    found = problems(d)
    # shelf 1 and 2 are out of reach of agent 2; shelf 3 of agent 1
    assert [f for f, _ in found] == ["agents[0].tasks[1].place"]


def test_avoid_tasks_are_not_goals() -> None:
    d = doc()
    d["agents"][0]["tasks"].append(
        {"op": "G", "kind": "avoid", "center": [2.0, 1.5], "radius": 0.2, "window": [0, 60]}
    )
    assert problems(d) == []


def test_the_refusal_lists_every_problem_with_the_first_field() -> None:
    d = doc()
    d["agents"][0]["start"] = [2.0, 1.5, 0.0]
    d["agents"][1]["start"] = [2.1, 1.5, 0.0]
    d["places"][2]["center"] = [2.0, 1.6]
    err = refused(d)
    assert err.field == "agents[0].start"
    text = str(err)
    for field in ("agents[0].start", "agents[1].start", "places[2].center"):
        assert field in text
    assert "0.100 m from agent 1's start" in text


# --- one goal --------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def vineyard() -> Scenario:
    return load_scenario(VINEYARD)


def test_place_problem_of_a_good_and_a_bad_goal(vineyard: Scenario) -> None:
    assert place_problem(vineyard, (1.9, 1.6), 0.2) is None  # shelf 5, between two rows
    assert place_problem(vineyard, (1.9, 1.6), 0.2, start=(0.5, 2.3)) is None
    why = place_problem(vineyard, (1.9, 0.95), 0.2)
    assert why is not None
    assert why.startswith("the disc (1.9, 0.95) r = 0.2 m lies inside the clearances of pole 1")
    assert "pole 2" in why and "pole 3" in why


def test_place_problem_with_an_unreachable_start() -> None:
    sc = unchecked(sealed(doc()))
    why = place_problem(sc, (2.0, 2.0), 0.2, start=(0.5, 1.5))
    assert why is not None and why.startswith("unreachable from (0.50, 1.50)")
    assert place_problem(sc, (2.0, 2.0), 0.2) is None  # not inside any clearance
    assert place_problem(sc, (2.0, 2.0), 0.2, start=(2.0, 2.1)) is None  # from inside the ring


def test_a_goal_on_the_person_next_to_a_pole_is_fine(vineyard: Scenario) -> None:
    # "go to my position": the person 0.45 m from pole 1, goal radius d_r = 0.6 m; the person is
    # no obstacle of the scenario, so part of the disc is clear and reachable
    human = (1.05, 0.9)
    r = vineyard.defaults.human_radius
    assert place_problem(vineyard, human, r) is None
    assert place_problem(vineyard, human, r, start=(0.5, 2.3)) is None


def test_a_small_goal_needs_only_half_its_radius_inside() -> None:
    sc = unchecked(doc())
    # r = 0.04 m: the robot must get r/2 = 0.02 m inside (not γ∞ = 0.05 m), and keep 0.41 m
    # from the pole: centred 0.42 m from the pole, its far half-disc reaches 0.44 m
    assert place_problem(sc, (2.42, 1.5), 0.04) is None
    assert place_problem(sc, (2.38, 1.5), 0.04) is not None  # reaches only 0.40 m


def test_a_wall_margin_that_leaves_no_room_is_refused() -> None:
    d = doc()
    d["arena"]["wall_margin"] = 1.6  # 3 m high arena
    ((field, message),) = problems(d)
    assert field == "arena.wall_margin"
    assert message == "1.6 m leaves no room for a robot in the 4 × 3 m arena"
