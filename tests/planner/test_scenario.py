"""Scenario files (TOML): the vineyard loads with the layout of section V, and every kind of bad
document raises ScenarioError whose ``field`` names the offending field."""

from __future__ import annotations

import copy
import math
from pathlib import Path

import pytest

from stlfleet.planner.scenario import (
    OPEN_ENDED_DURATION,
    ScenarioError,
    load_scenario,
    parse_scenario,
)

VINEYARD = Path(__file__).resolve().parents[2] / "scenarios" / "vineyard.toml"


def minimal() -> dict:
    """A small valid document: 4 × 3 m arena, one pole, two places, two agents."""
    return {
        "scenario": {"name": "mini", "duration": 60.0},
        "arena": {"size": [4.0, 3.0]},
        "obstacles": [{"name": "pole", "center": [2.0, 1.5], "clearance": 0.4}],
        "places": [
            {"name": "shelf 1", "center": [0.5, 0.5]},
            {"name": "shelf 2", "center": [3.5, 2.5], "radius": 0.3},
        ],
        "agents": [
            {
                "id": 1,
                "start": [0.5, 1.5, 0.0],
                "tasks": [{"op": "F", "place": "shelf 1", "window": [10, 20]}],
            },
            {
                "id": 2,
                "start": [3.5, 1.5, 3.14],
                "dynamics": "single_integrator",
                "tasks": [{"op": "F", "place": "shelf 2", "window": [5, 25]}],
            },
        ],
    }


def error_of(doc) -> ScenarioError:
    with pytest.raises(ScenarioError) as info:
        parse_scenario(doc, "mini.toml")
    return info.value


# --- the vineyard ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def vineyard():
    return load_scenario(VINEYARD)


def test_vineyard_layout(vineyard):
    sc = vineyard
    assert sc.name == "vineyard"
    assert sc.duration == 170.0
    assert (sc.arena.width, sc.arena.height, sc.arena.wall_margin) == (3.8, 4.6, 0.1)
    # inner box: 0.1 m inside every wall → (0.1, 0.1, 3.7, 4.5)
    assert sc.arena.inner == pytest.approx((0.1, 0.1, 3.7, 4.5))
    assert len(sc.obstacles) == 9
    assert {o.center for o in sc.obstacles} == {
        (x, y) for x in (1.5, 1.9, 2.3) for y in (0.9, 2.3, 3.7)
    }
    assert all(o.clearance == 0.4 for o in sc.obstacles)
    assert len(sc.places) == 12
    assert sc.places["shelf 11"].center == (3.2, 3.0)
    assert sc.places["shelf 11"].radius == 0.2  # default radius
    assert sc.agent_ids == (1, 2, 3)
    assert sc.agent(2).start == pytest.approx((0.5, 0.9, math.pi / 2))
    assert sc.agent(2).dynamics == "unicycle"
    assert sc.agent(2).body == "agent2"
    assert [(t.a, t.b, t.label) for t in sc.agent(2).tasks] == [
        (15.0, 30.0, "shelf 2"),
        (45.0, 60.0, "shelf 9"),
    ]
    assert [t.uid for t in sc.agent(2).tasks] == ["a2:s0", "a2:s1"]
    assert len(sc.agent(1).tasks) == 4 and len(sc.agent(3).tasks) == 4
    assert [c.text for c in sc.commands] == [
        "agent 1 and 2 go to my position now",
        "one agent follow me later",
    ]
    assert all(c.t == 45.0 for c in sc.commands)
    assert sc.mission_end() == 150.0  # agent 3's F[120,150]
    assert sc.dt == 0.1 and sc.nmpc.horizon == 30
    assert sc.steps == 1700  # 170 / 0.1
    assert sc.agent_safe == 0.4
    # 9 poles + human + 2 tunnel slots × 2 other agents + 4 spare = 18 hard slots
    assert sc.nmpc.n_hard == 18
    assert (sc.priority.w_d, sc.priority.w_s, sc.priority.w_n, sc.priority.w_t) == (
        100.0,
        10.0,
        100.0,
        1.0,
    )
    assert sc.defaults.window == 15.0 and sc.defaults.human_radius == 0.6


def test_vineyard_human_path(vineyard):
    h = vineyard.human
    assert h is not None
    assert h.safe_distance == 0.35
    assert h.predictor == "constant_velocity"
    assert h.position(0.0) == pytest.approx([3.5, 4.4])
    assert h.position(20.0) == pytest.approx([3.5, 4.4])
    # halfway through the walk (t = 30): (3.5 + 3.2)/2, (4.4 + 4.0)/2 = (3.35, 4.2)
    assert h.position(30.0) == pytest.approx([3.35, 4.2])
    assert h.position(100.0) == pytest.approx([3.2, 4.0])  # held after the last waypoint


def test_vineyard_static_tasks(vineyard):
    poles = vineyard.obstacle_tasks(170.0)
    assert len(poles) == 9
    assert all(t.op == "G" and t.hard and t.predicate.kind == "avoid" for t in poles)
    assert all((t.a, t.b) == (0.0, 170.0) for t in poles)
    (human,) = vineyard.human_task(170.0)
    assert human.predicate.body == "human"
    assert human.predicate.radius == 0.35
    assert human.predicate.center == pytest.approx((3.5, 4.4))
    assert human.uid == "human:avoid"


def test_vineyard_communication_is_complete(vineyard):
    c = vineyard.communication
    assert c.kind == "complete"
    assert c.linked(1, 3) and not c.linked(2, 2)


def test_minimal_document_defaults():
    sc = parse_scenario(minimal(), "mini.toml")
    assert sc.human is None
    assert sc.human_task(60.0) == ()
    assert sc.commands == ()
    assert sc.agent(1).dynamics == "unicycle"
    assert sc.agent(1).u_max == (0.5, 0.5)
    assert sc.agent(2).dynamics == "single_integrator"
    assert sc.places["shelf 2"].radius == 0.3
    # capacity: 1 pole + 0 human + 2 · 1 other agent + 4 = 7 < default 16 → 16
    assert sc.nmpc.n_hard == 16
    with pytest.raises(KeyError, match="no agent 9"):
        sc.agent(9)


def test_task_with_explicit_centre_and_avoid():
    doc = minimal()
    doc["agents"][0]["tasks"] = [
        {
            "op": "G",
            "kind": "avoid",
            "center": [1.0, 2.0],
            "radius": 0.25,
            "window": [0, 9],
            "hard": True,
        },
    ]
    (task,) = parse_scenario(doc).agent(1).tasks
    assert (task.op, task.predicate.kind, task.hard) == ("G", "avoid", True)
    assert task.predicate.center == (1.0, 2.0) and task.predicate.radius == 0.25
    assert task.label == "(1, 2)"


def test_edges_graph():
    doc = minimal()
    doc["communication"] = {"graph": "edges", "edges": [[1, 2]]}
    c = parse_scenario(doc).communication
    assert c.edges == ((1, 2),)
    assert c.linked(2, 1)


def test_radius_graph():
    doc = minimal()
    doc["communication"] = {"graph": "radius", "radius": 1.0}
    c = parse_scenario(doc).communication
    assert c.linked(1, 2, (0.0, 0.0), (0.6, 0.8))  # distance 1.0 ≤ 1.0
    assert not c.linked(1, 2, (0.0, 0.0), (0.6, 0.81))
    assert not c.linked(1, 2)  # no positions known


# --- bad documents ----------------------------------------------------------------------------


def mutate(path_fn):
    doc = copy.deepcopy(minimal())
    path_fn(doc)
    return error_of(doc)


def test_a_scenario_without_duration_is_open_ended():
    doc = copy.deepcopy(minimal())
    doc["scenario"].pop("duration")
    sc = parse_scenario(doc, "mini.toml")
    assert sc.open_ended and sc.duration == OPEN_ENDED_DURATION
    assert not parse_scenario(minimal(), "mini.toml").open_ended


def test_negative_size():
    e = mutate(lambda d: d["arena"].update(size=[-4.0, 3.0]))
    assert e.field == "arena.size"
    assert "positive" in e.message


def test_unknown_top_level_key():
    e = mutate(lambda d: d.update(robots=[]))
    assert e.field == "robots"
    assert "unknown field" in e.message


def test_unknown_key_inside_an_agent():
    e = mutate(lambda d: d["agents"][1].update(colour="red"))
    assert e.field == "agents[1].colour"
    assert "unknown field" in e.message


def test_unknown_place_lists_known_places():
    e = mutate(lambda d: d["agents"][1]["tasks"][0].update(place="shelf 99"))
    assert e.field == "agents[1].tasks[0].place"
    assert "shelf 99" in e.message
    assert "known: shelf 1, shelf 2" in e.message


def test_window_a_after_b():
    e = mutate(lambda d: d["agents"][0]["tasks"][0].update(window=[20, 10]))
    assert e.field == "agents[0].tasks[0].window"
    assert "a ≤ b" in e.message


def test_start_outside_arena():
    e = mutate(lambda d: d["agents"][1].update(start=[4.5, 1.0, 0.0]))
    assert e.field == "agents[1].start"
    assert "outside" in e.message


def test_duplicate_agent_id():
    e = mutate(lambda d: d["agents"][1].update(id=1))
    assert e.field == "agents[1].id"
    assert "duplicate agent id 1" in e.message


def test_no_agents():
    e = mutate(lambda d: d.update(agents=[]))
    assert e.field == "agents"


def test_human_path_times_must_increase():
    e = mutate(lambda d: d.update(human={"path": [[0.0, 1.0, 1.0], [0.0, 2.0, 2.0]]}))
    assert e.field == "human.path[1]"
    assert "increase" in e.message
    e = mutate(lambda d: d.update(human={"path": [[5.0, 1.0, 1.0], [3.0, 2.0, 2.0]]}))
    assert e.field == "human.path[1]"


def test_human_path_bad_waypoints():
    e = mutate(lambda d: d.update(human={"path": []}))
    assert e.field == "human.path"
    e = mutate(lambda d: d.update(human={"path": [[0.0, 1.0]]}))
    assert e.field == "human.path[0]"
    e = mutate(lambda d: d.update(human={"path": [[0.0, 1.0, 1.0], [1.0, 9.0, 1.0]]}))
    assert e.field == "human.path[1]"
    assert "outside" in e.message


def test_communication_edge_with_unknown_agent():
    e = mutate(lambda d: d.update(communication={"graph": "edges", "edges": [[1, 7]]}))
    assert e.field == "communication.edges[0]"
    e = mutate(lambda d: d.update(communication={"graph": "edges", "edges": [[1, 2], [2]]}))
    assert e.field == "communication.edges[1]"


def test_unknown_graph_kind():
    e = mutate(lambda d: d.update(communication={"graph": "mesh"}))
    assert e.field == "communication.graph"
    assert "'complete'" in e.message


def test_string_for_a_number():
    e = mutate(lambda d: d["scenario"].update(duration="60"))
    assert e.field == "scenario.duration"
    assert "expected a number" in e.message
    e = mutate(lambda d: d["obstacles"][0].update(clearance="0.4"))
    assert e.field == "obstacles[0].clearance"


def test_bool_is_not_a_number_and_float_is_not_an_integer():
    e = mutate(lambda d: d["scenario"].update(duration=True))
    assert e.field == "scenario.duration"
    e = mutate(lambda d: d["agents"][0].update(id=1.0))
    assert e.field == "agents[0].id"
    e = mutate(lambda d: d.update(nmpc={"horizon": 10.5}))
    assert e.field == "nmpc.horizon"


def test_vector_element_names_its_index():
    e = mutate(lambda d: d["places"][1].update(center=[1.0, "x"]))
    assert e.field == "places[1].center[1]"


def test_nmpc_unknown_key_and_values():
    e = mutate(lambda d: d.update(nmpc={"horizn": 10}))
    assert e.field == "nmpc.horizn"
    assert "unknown field" in e.message
    e = mutate(lambda d: d.update(nmpc={"horizon": 1}))
    assert e.field == "nmpc"
    doc = minimal()
    doc["nmpc"] = {"horizon": 12, "dt": 0.05, "solver": "ipopt", "w_eps_h": 1000000}
    sc = parse_scenario(doc)
    assert (sc.nmpc.horizon, sc.nmpc.dt, sc.nmpc.w_eps_h) == (12, 0.05, 1e6)


def test_cbf_and_priority_unknown_keys():
    assert mutate(lambda d: d.update(cbf={"eta2": 1.0})).field == "cbf.eta2"
    assert mutate(lambda d: d.update(priority={"w_x": 1.0})).field == "priority.w_x"


def test_obstacle_and_place_outside_or_duplicate():
    e = mutate(lambda d: d["obstacles"][0].update(center=[2.0, -1.0]))
    assert e.field == "obstacles[0].center"
    e = mutate(lambda d: d["places"][1].update(name="shelf 1"))
    assert e.field == "places[1].name"
    assert "duplicate place" in e.message


def test_wrong_table_type():
    e = mutate(lambda d: d.update(arena=[4.0, 3.0]))
    assert e.field == "arena"
    e = mutate(lambda d: d.update(agents={"id": 1}))
    assert e.field == "agents"


def test_load_missing_file(tmp_path):
    missing = tmp_path / "nope.toml"
    with pytest.raises(ScenarioError) as info:
        load_scenario(missing)
    assert info.value.field == "<file>"
    assert info.value.source == str(missing)
    assert "cannot read" in info.value.message


def test_load_invalid_toml(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[scenario\nname = 'x'\n", encoding="utf-8")
    with pytest.raises(ScenarioError) as info:
        load_scenario(bad)
    assert info.value.field == "<toml>"
    assert info.value.source == str(bad)


def test_load_names_the_file_in_errors(tmp_path):
    f = tmp_path / "short.toml"
    f.write_text("[scenario]\nname = 'x'\n[arena]\nsize = [1.0, 1.0]\n", encoding="utf-8")
    with pytest.raises(ScenarioError) as info:
        load_scenario(f)
    assert info.value.field == "agents"  # no duration is fine (open-ended); no agent is not
    assert str(info.value).startswith(f"{f}: agents")


def test_scenario_error_is_a_value_error():
    assert issubclass(ScenarioError, ValueError)


@pytest.mark.parametrize("bad_t", [math.nan, math.inf])
def test_human_path_time_must_be_finite(bad_t):
    e = mutate(lambda d: d.update(human={"path": [[0.0, 1.0, 1.0], [bad_t, 2.0, 2.0]]}))
    assert e.field == "human.path[1]"


def test_unknown_nmpc_solver_is_a_scenario_error():
    e = mutate(lambda d: d.update(nmpc={"solver": "snopt"}))
    assert e.field == "nmpc.solver"


def test_unknown_hpipm_mode_is_a_scenario_error():
    e = mutate(lambda d: d.update(nmpc={"hpipm_mode": "fastest"}))
    assert e.field == "nmpc.hpipm_mode"
    assert "speed_abs" in str(e)


@pytest.mark.parametrize("setting", ["hpipm_res_m", "hpipm_mu0"])
@pytest.mark.parametrize("bad", [0.0, -1e-5])
def test_hpipm_settings_that_are_not_positive_are_scenario_errors(setting, bad):
    e = mutate(lambda d: d.update(nmpc={setting: bad}))
    assert e.field == f"nmpc.{setting}"


def test_unknown_soft_room_is_a_scenario_error():
    e = mutate(lambda d: d.update(nmpc={"soft_room": "roomy"}))
    assert e.field == "nmpc.soft_room"
    assert "full" in str(e)
