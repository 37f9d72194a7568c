"""A radius communication graph (section III-C): neighbours are the robots near, as motion
capture sees them; an agent listens only to the M-values of robots within reach, so a robot far
away neither wakes it nor holds its exchange; bids for a human command still go fleet-wide."""

from __future__ import annotations

import dataclasses

import pytest

from stlfleet.agents.driver import AgentDriver
from stlfleet.agents.node import AgentNode
from stlfleet.planner.scenario import Communication, load_scenario
from stlfleet.protocol.bus import MemoryBus
from stlfleet.protocol.events import Allocation, NeighbourLink
from stlfleet.protocol.messages import Bid, HumanCommand, MValue, Pose
from tests.agents import test_driver
from tests.agents.paths import VINEYARD
from tests.agents.test_driver import KEYS, sim_step

# agent 2 at (0.5, 0.9): agent 3 is 0.53 m away, agent 1 1.7 m
START = dict(test_driver.START, agent1=(0.5, 2.6, 0.0))


@pytest.fixture(scope="module")
def scenario():
    sc = load_scenario(VINEYARD)
    # linked within 1.0 m (until 1.2 m apart), heard within 1.3 m (until 1.5 m)
    return dataclasses.replace(
        sc, communication=Communication("radius", radius=1.0, listen_margin=0.3)
    )


def node_with_poses(scenario, where=START, t: float = 0.0) -> AgentNode:
    node = AgentNode(scenario, 2)
    for j in scenario.agent_ids:
        node.set_live(j, True, 0.0)
    feed(node, t, where)
    return node


def feed(node: AgentNode, t: float, where) -> None:
    for body, (x, y, th) in where.items():
        node.receive(Pose(body, t, x, y, th))


def links(node: AgentNode) -> list[tuple[int, bool]]:
    return [(e.neighbour, e.linked) for e in node.take_events() if isinstance(e, NeighbourLink)]


def test_only_robots_within_the_radius_are_neighbours_and_the_exchange_waits_for_them(
    scenario,
) -> None:
    node = AgentNode(scenario, 2)
    for j in scenario.agent_ids:
        node.set_live(j, True, 0.0)
    assert node.listening() == frozenset({1, 3})  # nothing known of where they are: all heard
    feed(node, 0.0, START)
    assert node.listening() == frozenset({3})  # agent 1 is 1.7 m away, beyond 1.3 m (+0.2)
    node.begin_step(0, 0.0)
    assert node.neighbours() == [3]
    assert links(node) == [(3, True)]
    r = node.readiness(0, 0.0)
    assert r.mvalues_missing == (3,)  # never agent 1's
    node.receive(MValue(3, 0, 0.0, 500.0, 0.9, 1.25))
    assert node.ready(0.0)
    node.finish_step(0, 0.0)
    assert {r.agent for r in node.ranking} == {2, 3}  # ranked among the neighbourhood


def test_a_robot_is_heard_before_it_links_and_links_with_hysteresis(scenario) -> None:
    node = node_with_poses(scenario)
    node.listening()
    steps = [  # agent 1's distance from agent 2 → heard, linked
        (1.25, True, False),  # within 1.3 m: heard, not yet a neighbour
        (0.95, True, True),  # within 1.0 m: linked
        (1.15, True, True),  # apart again, but within the 1.2 m hysteresis: still linked
        (1.25, True, False),  # beyond 1.2 m: unlinked, still heard
        (1.45, True, False),  # still heard (until 1.5 m)
        (1.6, False, False),  # beyond: no longer heard, its M-values and plans forgotten
    ]
    for k, (d, heard, linked) in enumerate(steps, start=1):
        t = 0.1 * k
        feed(node, t, dict(START, agent1=(0.5, 0.9 + d, 0.0)))
        node.receive(MValue(1, k, t, 700.0, 0.5, 0.9 + d))
        node.begin_step(k, t)
        assert (1 in node.neighbours()) is linked, d
        assert (1 in node.listening()) is heard, d
    assert 1 not in node.mvalues and 1 not in node.plans
    assert [(j, up) for j, up in links(node) if j == 1] == [(1, True), (1, False)]


def test_bids_are_awaited_from_the_whole_fleet_and_one_agent_wins_of_all(scenario) -> None:
    node = node_with_poses(scenario, t=45.0)
    node.receive(HumanCommand("hc2", 45.0, "one agent follow me later", (3.2, 4.0)))
    out = node.begin_step(450, 45.0)
    mine = next(m for m in out if isinstance(m, Bid))
    node.receive(MValue(3, 450, 45.0, 500.0, 0.9, 1.25))
    assert node.neighbours() == [3]
    node.receive(Bid(3, "hc2", 45.0, mine.m + 100.0))
    r = node.readiness(450, 45.0)
    assert r.bids_missing == ("hc2",)  # agent 1 is no neighbour, but its bid counts
    node.receive(Bid(1, "hc2", 45.0, mine.m - 50.0))  # the lowest: agent 1 wins
    assert node.readiness(450, 45.0).exchanged
    node.finish_step(450, 45.0)
    alloc = next(e for e in node.take_events() if isinstance(e, Allocation))
    assert alloc.winners == (1,) and set(alloc.bids) == {"1", "2", "3"}


def test_the_driver_subscribes_to_the_m_values_of_robots_within_reach_only(scenario) -> None:
    sim = MemoryBus()
    bus = sim.peer()
    driver = AgentDriver(scenario, 2, bus, KEYS)
    driver.start()

    def subscribed() -> set[str]:
        entries = sim.network.entries_of(bus)
        return {e.key_expr for e in entries if e.kind == "sub" and "mvalue" in e.key_expr}

    assert subscribed() == {KEYS.mvalue(1), KEYS.mvalue(3)}  # no places known yet: both
    for j in (1, 3):
        driver.node.set_live(j, True, 0.0)
    where = dict(START)
    for k in range(3):
        clock = sim_step(sim, k, where)
        driver.pump()
        driver.start_step(clock)
        driver.begin()
        sim.publish(KEYS.mvalue(3), MValue(3, k, clock.t, 500.0, 0.9, 1.25))
        sim.publish(KEYS.mvalue(1), MValue(1, k, clock.t, 700.0, *where["agent1"][:2]))
        driver.pump()
        assert driver.readiness().exchanged
        # heard in step 0 (subscribed from the start), not in step 1
        assert (1 in driver.node.mvalues) is (k == 0), k
        driver.finish()
        if k == 0:  # from the first step's end on: agent 3's key only
            assert subscribed() == {KEYS.mvalue(3)}
        elif k == 1:
            where["agent1"] = (0.5, 2.1, 0.0)  # 1.2 m away: within reach again
    assert subscribed() == {KEYS.mvalue(1), KEYS.mvalue(3)}
