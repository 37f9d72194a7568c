"""The agent node's handling of late, lost and bad inputs (no network: messages passed in)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from stlfleet.agents.node import AgentNode, command_time
from stlfleet.planner.dynamics import Unicycle
from stlfleet.planner.scenario import load_scenario
from stlfleet.protocol.codec import decode, encode
from stlfleet.protocol.events import (
    Allocation,
    Halted,
    Resumed,
    RunEvent,
    SafetyBrake,
    Stopped,
    TasksUpdated,
)
from stlfleet.protocol.messages import (
    Ack,
    Bid,
    CmdVel,
    FleetStop,
    HumanCommand,
    MValue,
    Plan,
    Pose,
    Telemetry,
)
from tests.agents.paths import VINEYARD


@pytest.fixture(scope="module")
def scenario():
    return load_scenario(VINEYARD)


def node_at(scenario, agent: int = 2) -> AgentNode:
    node = AgentNode(scenario, agent)
    for j in scenario.agent_ids:
        node.set_live(j, True, 0.0)
    return node


def feed_poses(node: AgentNode, t: float, where: dict[str, tuple[float, float, float]]) -> None:
    for body, (x, y, th) in where.items():
        node.receive(Pose(body, t, x, y, th))


START = {
    "agent1": (0.5, 2.3, 0.0),
    "agent2": (0.5, 0.9, math.pi / 2),
    "agent3": (0.9, 1.25, 0.0),
    "human": (3.5, 4.4, 0.0),
}


def test_missing_m_value_ranks_the_neighbour_above_and_it_is_avoided(scenario) -> None:
    node = node_at(scenario)
    feed_poses(node, 0.0, START)
    node.begin_step(0, 0.0)
    # agent 1 sent its M-value, agent 3 did not: agent 3 is ranked above us (unknown = avoid it)
    node.receive(MValue(1, 0, 0.0, 778.0, 0.5, 2.3))
    assert not node.ready(0.0)
    node.finish_step(0, 0.0)
    order = [r.agent for r in node.ranking]
    assert order.index(3) < order.index(2)
    assert order.index(2) < order.index(1)  # 442 < 778 (eq. 22)


def test_old_plans_are_read_in_absolute_time_and_stale_ones_grow(scenario) -> None:
    node = node_at(scenario)
    xs = tuple(0.5 + 0.05 * k for k in range(31))
    ys = tuple(2.3 for _ in range(31))
    node.receive(Plan(1, 9, 0.9, 0.1, xs, ys))  # made one step ago
    path = node.neighbour_path(1, 1.0)
    assert path is not None and path.growth == 0.0
    assert path.at(1.0)[0] == pytest.approx([0.55, 2.3])  # shifted by one step
    t = 0.9 + node.timing.plan_max_age + 0.2
    stale = node.neighbour_path(1, t)
    # not the plan's end (it may never have got there): where the plan started, at t0 = 0.9,
    # growing at agent 1's top speed (0.5 m/s) from then on
    assert stale is not None and stale.positions.shape == (1, 2)
    assert stale.at(5.0)[0] == pytest.approx([xs[0], ys[0]])
    assert stale.t0 == pytest.approx(0.9) and stale.growth == pytest.approx(0.5)
    assert stale.extra_radius(t)[0] == pytest.approx(0.5 * (t - 0.9))


def test_stale_neighbour_is_centred_on_its_freshest_sighting(scenario) -> None:
    node = node_at(scenario)
    node.receive(Plan(1, 9, 0.9, 0.1, (0.5,) * 31, (2.3,) * 31))
    node.receive(MValue(1, 20, 2.0, 700.0, 0.8, 2.3))
    assert node.neighbour_path(1, 4.0).at(4.0)[0] == pytest.approx([0.8, 2.3])  # M-value
    node.receive(Pose("agent1", 3.0, 1.0, 2.4, 0.0))
    path = node.neighbour_path(1, 4.0)
    assert path.at(4.0)[0] == pytest.approx([1.0, 2.4]) and path.t0 == 3.0  # the pose
    assert node.neighbour_path(3, 4.0) is None  # nothing known of agent 3


def test_robot_stops_once_a_stale_neighbour_may_have_reached_it(scenario) -> None:
    node = node_at(scenario)
    where = dict(START, agent1=(0.5, 1.6, 0.0))  # 0.7 m from agent 2
    feed_poses(node, 0.0, where)
    for t in (0.0, 0.4):  # agent 1's last news is from t = 0; agent 3's plan is fresh
        node.receive(MValue(1, 0, 0.0, 700.0, 0.5, 1.6))
        node.receive(Plan(3, 0, t, 0.1, (0.9,) * 31, (1.25,) * 31))
        feed_poses(node, t, {k: v for k, v in where.items() if k != "agent1"})
        node.begin_step(round(t / 0.1), t)
        node.receive(MValue(3, round(t / 0.1), t, 900.0, 0.9, 1.25))
        out = node.finish_step(round(t / 0.1), t)
    # by t = 0.5 agent 1 may be 0.25 m closer than it was: not yet within d_safe (0.7 − 0.4 − 0.25)
    assert not [e for e in node.take_events() if "agent1 last known" in e.describe()]
    t = 0.8  # by 0.9 it may be 0.45 m closer: 0.7 − 0.4 − 0.45 < 0, nothing is known safe
    feed_poses(node, t, {k: v for k, v in where.items() if k != "agent1"})
    node.receive(Plan(3, 7, t, 0.1, (0.9,) * 31, (1.25,) * 31))
    node.begin_step(8, t)
    node.receive(MValue(3, 8, t, 900.0, 0.9, 1.25))
    out = node.finish_step(8, t)
    cmd = next(m for m in out if isinstance(m, CmdVel))
    assert cmd.u == (0.0, 0.0)
    brakes = [e for e in node.take_events() if isinstance(e, SafetyBrake)]
    assert brakes and "agent1 last known 0.80 s ago" in brakes[0].reason


def test_stale_pose_stops_the_robot_and_says_why(scenario) -> None:
    node = node_at(scenario)
    feed_poses(node, 0.0, START)
    node.begin_step(10, 1.0)
    out = node.finish_step(10, 1.0)
    cmd = next(m for m in out if isinstance(m, CmdVel))
    assert cmd.u == (0.0, 0.0)
    stop = [e for e in node.take_events() if isinstance(e, Stopped)]
    assert stop and "old" in stop[0].reason and stop[0].agent == node.agent_id


def test_bad_command_is_rejected_with_position_and_nothing_changes(scenario) -> None:
    node = node_at(scenario)
    feed_poses(node, 0.0, START)
    before = node.planner.tasks
    node.receive(HumanCommand("c1", 0.0, "agent 2 go to shelf 13 now", (3.5, 4.4)))
    out = node.begin_step(0, 0.0)
    ack = next(m for m in out if isinstance(m, Ack))
    assert not ack.accepted and "shelf 13" in ack.reason and "^" in ack.reason
    assert node.planner.tasks == before


def test_command_for_other_agents_keeps_own_soft_tasks(scenario) -> None:
    node = node_at(scenario, agent=3)
    feed_poses(node, 45.0, START)
    soft_before = node.planner.tasks.soft
    node.receive(HumanCommand("c2", 45.0, "agent 1 and 2 go to my position now", (3.2, 4.0)))
    out = node.begin_step(450, 45.0)
    ack = next(m for m in out if isinstance(m, Ack))
    assert ack.accepted and not ack.took
    assert node.planner.tasks.soft == soft_before


def test_silent_robots_are_avoided_where_mocap_sees_them(scenario) -> None:
    node = node_at(scenario)
    feed_poses(node, 0.0, START)
    node.set_live(3, False, 0.0)  # agent 3's process died, its robot is still tracked
    silent = node.silent_robots(0.0)
    assert [p.body for p in silent] == ["agent3"]
    assert silent[0].at(3.0)[0] == pytest.approx([0.9, 1.25])
    assert silent[0].growth == pytest.approx(0.5)  # it may drive off at its top speed


def test_a_silent_robot_that_cannot_come_near_within_the_horizon_is_left_out(scenario) -> None:
    node = node_at(scenario)
    # a lane swap in a long site: agent 3 is 4.5 m away (farther than both robots can close in
    # the 3 s horizon plus d_safe and the slack), agent 1 is 2 m away
    feed_poses(node, 0.0, dict(START, agent1=(0.5, 2.9, 0.0), agent3=(0.5, 5.4, 0.0)))
    for j in (1, 3):
        node.set_live(j, False, 0.0)
    assert [p.body for p in node.silent_robots(0.0)] == ["agent1"]
    assert [r.body for r in node.measured_robots(0.0)] == ["agent1"]


def test_measured_robots_extrapolate_only_the_silent_ones(scenario) -> None:
    node = node_at(scenario)
    for k in range(4):  # agent 3 drives along x at 0.2 m/s, agent 1 stands
        feed_poses(node, 0.1 * k, {"agent1": (0.5, 2.3, 0.0), "agent3": (0.9 + 0.02 * k, 1.25, 0)})
    node.set_live(3, False, 0.3)
    robots = {r.body: r for r in node.measured_robots(0.3)}
    assert robots["agent1"].cooperative and robots["agent1"].velocity == (0.0, 0.0)  # not used
    assert not robots["agent3"].cooperative
    assert robots["agent3"].velocity == pytest.approx((0.2, 0.0))


def test_command_time_uses_the_console_stamp_within_tolerance() -> None:
    assert command_time(45.0, 45.1) == 45.0  # arrived a step late: placed where it was issued
    assert command_time(50.0, 45.1) == 45.1  # stamped in the future: the agent's own time
    assert command_time(10.0, 45.1) == 45.1  # far too old
    assert np.isfinite(command_time(0.0, 0.0))


def test_bids_of_one_batch_use_the_m_value_from_before_the_batch(scenario) -> None:
    """HC1 and HC2 of the vineyard stamped 45.0 but reaching agent 2 in two steps: the bid for
    HC2 still uses the eq. 22 value from before HC1 gave agent 2 a new current task."""
    node = node_at(scenario)
    where = dict(START, agent2=(0.6, 3.7, math.pi / 2))  # near shelf 9, its current goal
    feed_poses(node, 45.0, where)
    node.receive(HumanCommand("hc1", 45.0, "agent 1 and 2 go to my position now", (3.2, 4.0)))
    node.begin_step(450, 45.0)
    m_before = node.batch_m22[45.0]
    feed_poses(node, 45.1, where)
    node.receive(HumanCommand("hc2", 45.0, "one agent follow me later", (3.2, 4.0)))
    out = node.begin_step(451, 45.1)
    bid = next(m for m in out if type(m).__name__ == "Bid")
    assert bid.terms["m22"] == pytest.approx(m_before)
    # 100 · ‖(0.6, 3.7) − shelf 9 (0.6, 4.1)‖² = 16, not the 6.85 m² to the human
    assert m_before == pytest.approx(16.0, abs=1e-6)
    assert node.my_m > 600.0  # this step's own value already aims at the human


def test_an_allocation_emits_typed_events_that_go_on_the_wire(scenario) -> None:
    """ "one agent follow me later": understood, bid, decided once the neighbours' bids are in,
    the tasks updated, and (no fresh pose) a stop; every event is a finite wire message."""
    node = node_at(scenario)
    feed_poses(node, 45.0, START)
    node.receive(HumanCommand("hc2", 45.0, "one agent follow me later", (3.2, 4.0)))
    out = node.begin_step(450, 45.0)
    mine = next(m for m in out if isinstance(m, Bid))
    for j, m in ((1, mine.m + 50.0), (3, mine.m + 100.0)):
        node.receive(Bid(j, "hc2", 45.0, m, {"m22": 1.0}))
    node.finish_step(451, 46.0)  # the pose is 1 s old by now: the robot stops
    events: list[RunEvent] = node.take_events()
    kinds = [e.kind for e in events]
    joined = ["neighbour_joined"] * 2  # agents 1 and 3 came up
    assert kinds == [*joined, "command", "allocation", "tasks_updated", "priority", "stop"]
    alloc = next(e for e in events if isinstance(e, Allocation))
    assert alloc.winners == (2,) and alloc.missing == () and set(alloc.bids) == {"1", "2", "3"}
    assert alloc.terms["1"] == {"m22": 1.0} and alloc.terms["2"] == mine.terms
    updated = next(e for e in events if isinstance(e, TasksUpdated))
    assert updated.took_soft and updated.added and updated.mission_end > 45.0
    for event in events:
        assert event.agent == 2 and decode(encode(event)) == event


def test_readiness_waits_for_own_pose_m_values_and_previous_plans(scenario) -> None:
    node = node_at(scenario)
    assert not node.readiness(0, 0.0).pose
    feed_poses(node, 0.0, START)
    assert node.readiness(0, 0.0).pose and node.has_pose(0.0)
    assert not node.has_pose(0.1)  # the pose of the previous step is not the one of this step
    node.begin_step(0, 0.0)
    r = node.readiness(0, 0.0)
    assert r.mvalues_missing == (1, 3) and not r.exchanged
    assert "M-values from [1, 3]" in r.describe()
    node.receive(MValue(1, 0, 0.0, 778.0, 0.5, 2.3))
    assert node.readiness(0, 0.0).mvalues_missing == (3,)
    node.receive(MValue(3, 0, 0.0, 541.0, 0.9, 1.25))
    assert node.readiness(0, 0.0).exchanged and node.ready(0.0)

    # step 5: agent 1 sent plans, its last one is two steps old; agent 3 never sent one
    xs = ys = tuple(1.0 for _ in range(31))
    node.receive(MValue(1, 4, 0.4, 500.0, 0.5, 2.3, plan=Plan(1, 3, 0.3, 0.1, xs, ys)))
    node.receive(MValue(3, 5, 0.5, 500.0, 0.5, 2.3))
    assert node.readiness(5, 0.5).plans_missing == (1,)
    assert node.readiness(5, 0.5).mvalues_missing == (1,)
    # its M-value of step 5 carries its plan of step 4
    node.receive(MValue(1, 5, 0.5, 500.0, 0.5, 2.3, plan=Plan(1, 4, 0.4, 0.1, xs, ys)))
    assert node.readiness(5, 0.5).exchanged and node.plans[1].step == 4

    # step 7: agent 1's M-value of step 7 carries its plan of step 5: it skipped step 6 (busy,
    # in real time), so no plan of step 6 will come and none is waited for
    node.receive(MValue(3, 7, 0.7, 500.0, 0.5, 2.3))
    node.receive(MValue(1, 7, 0.7, 500.0, 0.5, 2.3, plan=Plan(1, 5, 0.5, 0.1, xs, ys)))
    assert node.readiness(7, 0.7).exchanged
    # while its M-value of step 8 is not in, its plan of step 7 is still waited for
    assert node.readiness(8, 0.8).plans_missing == (1,)


def test_the_m_value_carries_the_plan_of_the_step_before(scenario) -> None:
    """Both parts of the exchange reach a neighbour in one message: agent 2's M-value of step 1
    carries the plan it published at step 0, and agent 1, given only that M-value, plans step 1
    with it."""
    a1, a2 = node_at(scenario, 1), node_at(scenario, 2)
    for node in (a1, a2):
        feed_poses(node, 0.0, START)
    first = [m for m in a2.begin_step(0, 0.0) if isinstance(m, MValue)]
    assert first and first[0].plan is None  # nothing planned yet
    (sent,) = [m for m in a2.finish_step(0, 0.0) if isinstance(m, Plan)]
    for node in (a1, a2):
        feed_poses(node, 0.1, START)
    (mv,) = [m for m in a2.begin_step(1, 0.1) if isinstance(m, MValue)]
    assert mv.plan == sent and mv.plan.step == 0
    assert decode(encode(mv)) == mv  # and it travels
    a1.begin_step(1, 0.1)
    assert a1.readiness(1, 0.1).mvalues_missing == (2, 3)
    a1.receive(mv)
    a1.receive(MValue(3, 1, 0.1, 541.0, 0.9, 1.25))
    assert a1.readiness(1, 0.1).exchanged and a1.plans[2] == sent
    path = a1.neighbour_path(2, 0.1)
    assert path is not None and path.growth == 0
    assert np.allclose(path.positions[:, 0], sent.xs) and np.allclose(path.positions[:, 1], sent.ys)


def test_readiness_ignores_neighbours_that_left(scenario) -> None:
    node = node_at(scenario)
    feed_poses(node, 0.0, START)
    node.begin_step(0, 0.0)
    node.receive(MValue(1, 0, 0.0, 778.0, 0.5, 2.3))
    node.set_live(3, False, 0.0)
    assert node.readiness(0, 0.0).exchanged
    kinds = [e.kind for e in node.take_events()]
    assert kinds.count("neighbour_joined") == 2 and kinds[-1] == "neighbour_lost"
    assert node.take_events() == []  # taken once


def test_readiness_waits_for_bids_until_their_deadline(scenario) -> None:
    node = node_at(scenario)
    feed_poses(node, 45.0, START)
    node.receive(HumanCommand("hc2", 45.0, "one agent follow me later", (3.2, 4.0)))
    node.begin_step(450, 45.0)
    for j in (1, 3):
        node.receive(MValue(j, 450, 45.0, 500.0, *START[f"agent{j}"][:2]))
    r = node.readiness(450, 45.0)
    assert r.bids_missing == ("hc2",) and not r.exchanged
    deadline = 45.0 + node.timing.bid_max_wait
    assert node.readiness(450, deadline).bids_missing == ()  # decided without the late bids
    for j in (1, 3):
        node.receive(Bid(j, "hc2", 45.0, 1000.0 + j))
    assert node.readiness(450, 45.0).exchanged


def test_fleet_stop_commands_zero_within_the_step_and_resume_plans_again(scenario) -> None:
    node = node_at(scenario, 1)
    tasks_before = node.planner.tasks.all()

    def step(k: int, stop: FleetStop | None = None) -> list:
        t = k * 0.1
        feed_poses(node, t, START)
        node.begin_step(k, t)
        if stop is not None:  # arrives between the two halves of the step: obeyed in this one
            node.receive(stop)
        return node.finish_step(k, t)

    moving = next(m for m in step(0) if isinstance(m, CmdVel))
    assert any(abs(u) > 1e-3 for u in moving.u)  # it had somewhere to go
    out = step(1, FleetStop("s1", 0.1, True, "test"))
    cmd = next(m for m in out if isinstance(m, CmdVel))
    plan = next(m for m in out if isinstance(m, Plan))
    tel = next(m for m in out if isinstance(m, Telemetry))
    assert cmd.u == (0.0, 0.0)
    assert set(plan.xs) == {START["agent1"][0]} and set(plan.ys) == {START["agent1"][1]}
    assert tel.status == "halted"
    # the neighbours get that plan of standing with the next M-value, not the one before the stop
    feed_poses(node, 0.2, START)
    (mv,) = [m for m in node.begin_step(2, 0.2) if isinstance(m, MValue)]
    assert mv.plan == plan
    halted = [e for e in node.take_events() if isinstance(e, Halted)]
    assert [(e.agent, e.command_id) for e in halted] == [(1, "s1")]
    for k in range(2, 5):  # a repeated stop changes nothing; zero every step until resumed
        out = step(k, FleetStop("s2", k * 0.1, True) if k == 3 else None)
        assert next(m for m in out if isinstance(m, CmdVel)).u == (0.0, 0.0)
    assert not [e for e in node.take_events() if isinstance(e, Halted)]
    assert node.planner.tasks.all() == tasks_before  # plans held: no task dropped or moved
    out = step(5, FleetStop("r1", 0.5, False))
    resumed = [e for e in node.take_events() if isinstance(e, Resumed)]
    assert len(resumed) == 1 and resumed[0].held == pytest.approx(0.4)
    cmd = next(m for m in out if isinstance(m, CmdVel))
    assert any(abs(u) > 1e-3 for u in cmd.u)
    assert next(m for m in out if isinstance(m, Telemetry)).status != "halted"


def test_a_neighbour_going_stale_and_fresh_again_is_an_event(scenario) -> None:
    node = node_at(scenario)

    def step(k: int, plan_of_1: bool) -> list:
        t = 0.1 * k
        feed_poses(node, t, START)
        for j in (1, 3):
            if j == 3 or plan_of_1:
                node.receive(
                    Plan(
                        j,
                        k - 1,
                        t - 0.1,
                        0.1,
                        (START[f"agent{j}"][0],) * 31,
                        (START[f"agent{j}"][1],) * 31,
                    )
                )
        node.begin_step(k, t)
        node.finish_step(k, t)
        return [e for e in node.take_events() if e.kind in ("neighbour_stale", "neighbour_fresh")]

    assert step(1, True) == []
    assert step(10, False) == []  # agent 1's plan of t = 0 is 1.0 s old: still within the limit
    stale = step(11, False)  # 1.1 s: stale, avoided from its pose (fresh, from mocap)
    assert [(e.kind, e.neighbour, e.source) for e in stale] == [("neighbour_stale", 1, "pose")]
    fresh = step(20, True)
    assert [(e.kind, e.neighbour) for e in fresh] == [("neighbour_fresh", 1)]
    assert fresh[0].gap == pytest.approx(0.9)


def test_a_follow_me_whose_winner_dies_goes_to_the_next_lowest_live_bid(scenario) -> None:
    """Algorithm 1 again on death: agent 2 wins "one agent follow me later" and dies; agents 1
    and 3 re-run it with the same eq. 35 bids among the live ones, so agent 3 (next lowest)
    takes the follow-me tasks and says so, and agent 1 does not."""
    nodes = {i: node_at(scenario, i) for i in (1, 3)}
    bids = {1: 1800.0, 2: 1400.0, 3: 1700.0}
    for i, node in nodes.items():
        feed_poses(node, 45.0, START)
        node.receive(HumanCommand("hc2", 45.0, "one agent follow me later", (3.2, 4.0)))
        node.begin_step(450, 45.0)
        node.pending["hc2"].bids[i] = bids[i]  # the eq. 35 values of the reference run
        for j in (1, 2, 3):
            if j != i:
                node.receive(Bid(j, "hc2", 45.0, bids[j], {}))
        node.finish_step(450, 45.0)
        won = [e for e in node.take_events() if isinstance(e, Allocation)]
        assert won and won[0].winners == (2,)
    before = {i: len(n.planner.tasks.soft) for i, n in nodes.items()}
    for i, node in nodes.items():
        node.set_live(2, False, 50.0)
        events = node.take_events()
        again = [e for e in events if isinstance(e, Allocation)]
        assert len(again) == 1 and again[0].winners == (3,), again
        assert "re-allocated: agent 2 lost" in again[0].text and again[0].missing == (2,)
        assert set(again[0].bids) == {"1", "3"}
        took = [e for e in events if isinstance(e, TasksUpdated)]
        if i == 3:
            assert took and took[0].took_soft and took[0].added
            assert len(node.planner.tasks.soft) > before[3]
        else:
            assert not took and len(node.planner.tasks.soft) == before[1]
    node = nodes[3]
    node.set_live(2, True, 51.0)
    node.set_live(2, False, 52.0)  # it is not taken twice
    assert not [e for e in node.take_events() if isinstance(e, TasksUpdated)]


def _step(node: AgentNode, k: int, t: float, lead: float = 0.0) -> list:
    node.begin_step(k, t)
    for j in (1, 3):
        node.receive(MValue(j, k, t, 900.0 + j, *START[f"agent{j}"][:2]))
    return node.finish_step(k, t, lead=lead)


def test_real_time_plans_from_the_state_predicted_to_when_the_command_acts(scenario) -> None:
    """With a lead, the plan starts at t + lead, where the robot will be under the command it is
    executing; the command goes out stamped with its step."""
    node = node_at(scenario)
    feed_poses(node, 0.0, START)
    _step(node, 0, 0.0)
    assert node.history.sent[-1].t_act == 0.0  # lockstep: acts at its step's time
    u0 = (0.4, 0.2)  # say step 0's command reached the robot at 0.1, as the pose was taken
    node.history.record(0.1, 0.0, u0)
    feed_poses(node, 0.1, START)
    out = _step(node, 1, 0.1, lead=0.04)
    plan = next(m for m in out if isinstance(m, Plan))
    cmd = next(m for m in out if isinstance(m, CmdVel))
    assert cmd.step == 1 and plan.t0 == pytest.approx(0.14)
    x, y, th = START["agent2"]
    want = node.planner.dynamics.step(np.array([x, y, th]), np.array(u0), 0.04)
    assert (plan.xs[0], plan.ys[0]) == pytest.approx(tuple(want[:2]), abs=1e-9)
    assert plan.ys[0] > y + 0.9 * 0.04 * u0[0]  # moved north by about v·lead
    assert node.history.sent[-1].t_act == pytest.approx(0.14)


def test_lockstep_plans_from_the_pose_at_the_step_time(scenario) -> None:
    node = node_at(scenario)
    feed_poses(node, 0.0, START)
    _step(node, 0, 0.0)
    feed_poses(node, 0.1, START)
    plan = next(m for m in _step(node, 1, 0.1) if isinstance(m, Plan))
    assert plan.t0 == 0.1
    assert (plan.xs[0], plan.ys[0]) == pytest.approx(START["agent2"][:2], abs=1e-9)


def test_track_error_is_the_distance_from_the_last_plan_at_the_pose_time(scenario) -> None:
    node = node_at(scenario)
    feed_poses(node, 0.0, START)
    plan0 = next(m for m in _step(node, 0, 0.0) if isinstance(m, Plan))
    on_plan = (plan0.xs[1], plan0.ys[1], START["agent2"][2])
    feed_poses(node, 0.1, dict(START, agent2=on_plan))
    tel = next(m for m in _step(node, 1, 0.1) if isinstance(m, Telemetry))
    assert tel.track_err == pytest.approx(0.0, abs=1e-9)
    plan1 = node._own_plan
    off = (plan1.positions[1][0] + 0.03, plan1.positions[1][1] - 0.04, on_plan[2])
    feed_poses(node, 0.2, dict(START, agent2=off))
    tel = next(m for m in _step(node, 2, 0.2) if isinstance(m, Telemetry))
    assert tel.track_err == pytest.approx(0.05, abs=1e-9)


def test_a_pair_ranked_apart_is_settled_from_the_neighbours_published_order(scenario) -> None:
    """Agent 2 ranked itself above agent 1 at step 0; at step 1 agent 1's M-value is better by
    less than the hysteresis margin, and its message says it ranked only itself at its last
    step (it had not heard of agent 2): the pair is settled by Definition 1, so agent 2 places
    agent 1 above itself — the order agent 1 computes too — and says so in its next M-value."""
    node = node_at(scenario)
    feed_poses(node, 0.0, START)
    out = node.begin_step(0, 0.0)
    mine = next(m for m in out if isinstance(m, MValue))
    assert mine.order == ()  # nothing ranked yet
    node.receive(MValue(1, 0, 0.0, 900.0, 0.5, 2.3, order=(1,)))
    node.receive(MValue(3, 0, 0.0, 950.0, 0.9, 1.25, order=(3,)))
    node.finish_step(0, 0.0)
    assert [r.agent for r in node.ranking] == [2, 1, 3]
    feed_poses(node, 0.1, START)
    out = node.begin_step(1, 0.1)
    mine = next(m for m in out if isinstance(m, MValue))
    assert mine.order == (2, 1, 3)
    close = mine.m - 5.0  # within the margin (20) of agent 2's own M
    node.receive(MValue(1, 1, 0.1, close, 0.5, 2.3, order=(1,)))
    node.receive(MValue(3, 1, 0.1, 950.0, 0.9, 1.25, order=(2, 1, 3)))
    node.finish_step(1, 0.1)
    assert [r.agent for r in node.ranking] == [1, 2, 3]


def test_two_agents_that_met_a_step_apart_rank_alike() -> None:
    """The lane swap's start as one fleet run had it: agent 1 ranks step 0 before it hears of
    agent 2; agent 2 ranks both (a tie of mirror images, agent 1 first). From step 1 agent 2's M
    is the smaller by a hair. Agent 1 places the newcomer by Definition 1 (2 first), agent 2
    keeps its order within the margin (1 first) — each ranked itself second for the rest of
    that run. With the pair settled from the published orders they rank alike from step 1."""
    sc = load_scenario(VINEYARD.with_name("lane-swap.toml"))
    nodes = {i: AgentNode(sc, i) for i in (1, 2)}
    nodes[2].set_live(1, True, 0.0)
    state = {1: np.array([0.5, 1.0, 0.0]), 2: np.array([4.5, 1.0, math.pi])}
    orders = []
    for step in range(6):
        t = round(0.1 * step, 10)
        if step == 1:
            nodes[1].set_live(2, True, t)  # agent 1 hears of agent 2 only now
        for n in nodes.values():
            for i, x in state.items():
                n.receive(Pose(f"agent{i}", t, *x))
        sent = {i: n.begin_step(step, t) for i, n in nodes.items()}
        for i, out in sent.items():
            for m in out:
                if step > 0 or i == 1:
                    nodes[3 - i].receive(m)
        for i, n in nodes.items():
            for m in n.finish_step(step, t):
                nodes[3 - i].receive(m)
                if isinstance(m, CmdVel):
                    state[i] = Unicycle().step(state[i], np.asarray(m.u), sc.dt)
        if step == 0:
            state[2][0] -= 1e-9  # a nanometre nearer its goal: M_2 < M_1 from step 1
        orders.append({i: [r.agent for r in n.ranking] for i, n in nodes.items()})
    assert orders[0] == {1: [1], 2: [1, 2]}
    assert nodes[2].my_m < nodes[1].my_m < nodes[2].my_m + sc.method.rank_hysteresis
    for o in orders[1:]:
        assert o[1] == o[2] == [2, 1]


def test_in_real_time_the_planner_is_told_how_long_the_command_may_act(scenario, monkeypatch):
    """A command expected to act ``lead`` after its step is held by the robot until
    ``command_hold`` after it at most: the planner's safety filter covers all of that."""
    node = node_at(scenario)
    seen = []
    real = node.planner.step

    def spy(*args, **kw):
        seen.append(kw.get("acts_for"))
        return real(*args, **kw)

    monkeypatch.setattr(node.planner, "step", spy)
    for step, lead in ((0, 0.0), (1, 0.02)):
        t = 0.1 * step
        feed_poses(node, t, START)
        node.begin_step(step, t)
        for j, (x, y, _) in ((1, START["agent1"]), (3, START["agent3"])):
            node.receive(MValue(j, step, t, 900.0 + j, x, y))
        node.finish_step(step, t, lead=lead)
    assert seen[0] is None  # lockstep: the command acts exactly Δt
    assert seen[1] == pytest.approx(node.timing.command_hold - 0.02)
