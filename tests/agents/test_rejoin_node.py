"""Restart and rejoin without a network: the witnesses' ledgers of accepted human commands, a
restarted node taking back its own (original windows, never twice, closed windows left out), and
the ledger query between drivers on the in-memory bus."""

from __future__ import annotations

import pytest

from stlfleet.agents.driver import AgentDriver
from stlfleet.agents.node import LEDGER_WAIT, AgentNode
from stlfleet.planner.scenario import load_scenario
from stlfleet.protocol.bus import MemoryBus
from stlfleet.protocol.codec import decode, encode
from stlfleet.protocol.events import Allocation, TasksRecovered
from stlfleet.protocol.keys import Keys
from stlfleet.protocol.messages import (
    Ack,
    Bid,
    Clock,
    CommandLedger,
    HumanCommand,
    TaskList,
)
from stlfleet.protocol.routing import Refusal, check
from stlfleet.protocol.transport import Inbox
from tests.agents.paths import VINEYARD
from tests.agents.test_node import START, feed_poses, node_at

NAMED = HumanCommand("hc1", 45.0, "agent 1 and 2 go to my position now", (3.2, 4.0))
COUNT = HumanCommand("hc2", 45.0, "one agent follow me later", (3.2, 4.0))
BIDS = {1: 1800.0, 2: 1400.0, 3: 1700.0}  # agent 2 wins the follow-me (lowest eq. 35 value)


@pytest.fixture(scope="module")
def scenario():
    return load_scenario(VINEYARD)


def fleet_at_45(scenario) -> dict[int, AgentNode]:
    """Three nodes that took in both vineyard commands at 45 s and heard each other's acks."""
    nodes = {i: node_at(scenario, i) for i in (1, 2, 3)}
    acks: list[Ack] = []
    for i, node in nodes.items():
        feed_poses(node, 45.0, START)
        node.receive(NAMED)
        node.receive(COUNT)
        acks += [m for m in node.begin_step(450, 45.0) if isinstance(m, Ack)]
        node.pending["hc2"].bids[i] = BIDS[i]
        for j in (1, 2, 3):
            if j != i:
                node.receive(Bid(j, "hc2", 45.0, BIDS[j], {}))
        acks += [m for m in node.finish_step(450, 45.0) if isinstance(m, Ack)]
    for node in nodes.values():
        for ack in acks:
            node.receive(ack)
        node.take_events()
    return nodes


def restarted(scenario, agent: int = 2) -> AgentNode:
    node = node_at(scenario, agent)
    node.take_events()
    return node


def by_uid(tasks) -> dict[str, tuple]:
    return {k.uid: (k.op, k.predicate.kind, k.a, k.b, k.hard) for k in tasks}


def test_a_ledger_lists_every_accepted_command_with_t_h_acceptors_and_holders(scenario) -> None:
    nodes = fleet_at_45(scenario)
    ledger = nodes[1].ledger(46.0)
    assert ledger.agent == 1 and [e.command.command_id for e in ledger.entries] == ["hc1", "hc2"]
    named, count = ledger.entries
    assert named.t_h == 45.0 and named.accepted == (1, 2, 3) and named.took == (1, 2)
    assert count.accepted == (1, 2, 3) and count.took == (2,)
    assert count.bids == {"1": 1800.0, "2": 1400.0, "3": 1700.0}
    assert decode(encode(ledger), CommandLedger) == ledger  # a wire message like the rest
    keys = Keys()
    assert check(keys, keys.ledger(1), encode(ledger)) == ledger
    assert check(keys, keys.ledger(3), encode(ledger)) == Refusal(
        "wrong_sender", "message of agent 1 on agent 3's key"
    )


def test_a_restarted_agent_takes_back_its_commands_with_their_windows_not_a_reallocated_one(
    scenario,
) -> None:
    nodes = fleet_at_45(scenario)
    before = by_uid(nodes[2].planner.tasks.all())
    assert {u[:7] for u in before} >= {"hc1:s:0", "hc2:s:0"}
    for i in (1, 3):  # agent 2's computer reboots: the others re-allocate its follow-me
        nodes[i].set_live(2, False, 47.0)
        again = [e for e in nodes[i].take_events() if isinstance(e, Allocation)]
        assert again and again[0].winners == (3,)
    assert nodes[1].ledger(47.0).entries[1].took == (3,)
    fresh = restarted(scenario)
    assert not any(k.uid.startswith("hc") for k in fresh.planner.tasks.all())
    for i in (1, 3):
        fresh.receive(nodes[i].ledger(47.2))
    feed_poses(fresh, 47.2, START)
    out = fresh.begin_step(472, 47.2)
    assert not [m for m in out if isinstance(m, Ack)]  # nothing is answered twice
    back = by_uid(fresh.planner.tasks.all())
    # the named command's tasks with the windows they had before the restart; of the follow-me
    # only what every agent holds (its hard part), the soft part stays with agent 3
    expected = {u: v for u, v in before.items() if not u.startswith("hc2:s:")}
    assert back == expected
    (event,) = [e for e in fresh.take_events() if isinstance(e, TasksRecovered)]
    assert event.witnesses == (1, 3) and event.commands == ("hc1", "hc2")
    assert event.took == ("hc1",) and not event.expired and event.restored
    # the same ledgers again, and the command itself again: never taken twice
    for i in (1, 3):
        fresh.receive(nodes[i].ledger(47.3))
    fresh.receive(NAMED)
    out = fresh.begin_step(473, 47.3)
    assert not [m for m in out if isinstance(m, Ack)]
    assert by_uid(fresh.planner.tasks.all()) == expected
    assert not [e for e in fresh.take_events() if isinstance(e, TasksRecovered)]
    # it is a witness again: its own ledger now agrees with theirs
    assert fresh.ledger(47.3).entries == nodes[1].ledger(47.3).entries
    # and holds Algorithm 1's state: if agent 3 dies now, the next lowest bid (its own) wins
    fresh.set_live(3, False, 48.0)
    realloc = [e for e in fresh.take_events() if isinstance(e, Allocation)]
    assert realloc and realloc[0].winners == (2,)
    assert any(k.uid.startswith("hc2:again") for k in fresh.planner.tasks.soft)


def test_tasks_whose_window_closed_while_it_was_away_are_left_out(scenario) -> None:
    nodes = fleet_at_45(scenario)
    fresh = restarted(scenario)
    fresh.receive(nodes[1].ledger(61.0))
    feed_poses(fresh, 61.0, START)
    fresh.begin_step(610, 61.0)
    (event,) = [e for e in fresh.take_events() if isinstance(e, TasksRecovered)]
    named = [k for k in nodes[2].planner.tasks.soft if k.uid.startswith("hc1:")]
    assert named and all(k.b < 61.0 for k in named)  # "now": [45, 60]
    assert not any(k.uid.startswith("hc1:s:") for k in fresh.planner.tasks.all())
    assert len(event.expired) >= len(named) and "hc1" in event.commands
    # the shift the command made stays (agent 2's own shelf 9 task was delayed by it), and the
    # follow-me it still holds (nobody re-allocated it) comes back after its own work
    kept = {k.uid: (k.a, k.b) for k in nodes[2].planner.tasks.soft if not k.uid.startswith("hc1")}
    assert {k.uid: (k.a, k.b) for k in fresh.planner.tasks.soft} == kept
    assert event.took == ("hc1", "hc2")


def test_a_command_it_never_accepted_is_remembered_but_not_taken(scenario) -> None:
    nodes = fleet_at_45(scenario)
    for i in (1, 3):
        nodes[i].set_live(2, False, 47.0)
    late = HumanCommand("hc3", 50.0, "agent 2 go to shelf 4 now", None)
    nodes[1].receive(late)
    feed_poses(nodes[1], 50.0, START)
    nodes[1].begin_step(500, 50.0)  # agent 2 is down: only agent 1 accepts
    fresh = restarted(scenario)
    fresh.receive(nodes[1].ledger(51.0))
    fresh.begin_step(510, 51.0)
    assert not any(k.uid.startswith("hc3") for k in fresh.planner.tasks.all())
    assert "hc3" in [e.command.command_id for e in fresh.ledger(51.0).entries]


def test_a_restarted_driver_asks_its_neighbours_and_publishes_the_tasks_back(scenario) -> None:
    """Drivers on the in-memory bus: agent 1's driver hears agent 2 accept a named command;
    agent 2's driver starts again from nothing, asks agent 1 when it appears, and its next task
    list (what tasks.json is made of) holds the command's task with its original window."""
    keys = Keys("rj")
    net = MemoryBus()
    one = AgentDriver(scenario, 1, net.peer(), keys)
    one.start()
    old = net.peer()  # agent 2 before the reboot: its ack is all that is left of it
    cmd = HumanCommand("c1", 45.0, "agent 1 and 2 go to shelf 4 now", None)
    net.publish(keys.human_command(), cmd)
    one.start_step(Clock(45.0, 450, 0.1))
    one.pump()
    one.begin()
    old.publish(keys.ack(2), Ack(2, "c1", True, took=True))
    one.pump()
    one.finish()  # the ledger it serves is the one of its last step
    tasks = Inbox()
    net.subscribe(keys.tasks(2), tasks.handler)
    two = AgentDriver(scenario, 2, net.peer(), keys)
    two.start()
    two.pump()  # agent 1 is there: asked, answered (in memory at once)
    two.pump()
    two.start_step(Clock(47.0, 470, 0.1))
    two.begin()
    lists = [decode(p, TaskList) for _k, p in tasks.drain()]
    mine = {r.uid: r.window for r in lists[-1].tasks}
    theirs = {k.uid: (k.a, k.b) for k in one.node.planner.tasks.soft}
    assert "c1:s:0" in mine and tuple(mine["c1:s:0"]) == theirs["c1:s:0"]
    assert not any(r.uid.startswith("c1:s:") for r in lists[0].tasks)  # not before the rejoin
    assert not two._asking  # agent 1 answered: not asked again


def test_a_neighbour_is_asked_again_until_it_answers_then_given_up(scenario, caplog) -> None:
    """A token may be seen before the neighbour's queryable: the driver asks again when due,
    stops once the ledger is in, and gives up (saying so) after ASK_TRIES asks."""
    from stlfleet.agents.driver import ASK_TRIES

    keys = Keys("rq")
    net = MemoryBus()
    three = net.peer()
    three.declare_token(keys.alive_agent(3))  # agent 3 is there, its queryable not yet
    two = AgentDriver(scenario, 2, net.peer(), keys)
    two.start()
    two.pump()
    assert two._asking[3][1] == 1  # asked once, no answer
    three.declare_queryable(keys.ledger(3), lambda: encode(CommandLedger(3, 1.0)))
    two._asking[3] = (0.0, 1)  # due again
    two.pump()  # asked again: the reply is in the inbox
    two.pump()
    assert 3 not in two._asking
    one = net.peer()
    one.declare_token(keys.alive_agent(1))  # never answers
    two.pump()
    two._asking[1] = (0.0, ASK_TRIES)
    two.pump()
    assert 1 not in two._asking and "agent 1 never answered for its ledger" in caplog.text


def test_a_restarted_agent_waits_for_every_witness_it_asked(scenario) -> None:
    """Agent 1 answers first, agent 3 a step later: the tasks come back once both ledgers are
    in, so that agent 3, which took over the follow-me, keeps its soft part (from agent 1's
    ledger alone the follow-me would look as if agent 2 still held it)."""
    nodes = fleet_at_45(scenario)
    for i in (1, 3):
        nodes[i].set_live(2, False, 47.0)
        nodes[i].take_events()
    fresh = restarted(scenario)
    fresh.awaiting_ledgers = frozenset({1, 3})
    fresh.receive(nodes[1].ledger(47.2))
    fresh.awaiting_ledgers = frozenset({3})
    feed_poses(fresh, 47.2, START)
    fresh.begin_step(472, 47.2)
    assert not [e for e in fresh.take_events() if isinstance(e, TasksRecovered)]
    assert not any(k.uid.startswith("hc") for k in fresh.planner.tasks.all())
    fresh.receive(nodes[3].ledger(47.3))
    fresh.awaiting_ledgers = frozenset()
    feed_poses(fresh, 47.3, START)
    fresh.begin_step(473, 47.3)
    (event,) = [e for e in fresh.take_events() if isinstance(e, TasksRecovered)]
    assert event.witnesses == (1, 3) and event.took == ("hc1",)
    assert not any(k.uid.startswith("hc2:s:") for k in fresh.planner.tasks.soft)


def test_a_witness_that_never_answers_is_waited_for_a_second_at_most(scenario) -> None:
    nodes = fleet_at_45(scenario)
    fresh = restarted(scenario)
    fresh.receive(nodes[1].ledger(47.2))
    fresh.awaiting_ledgers = frozenset({3})  # asked, silent
    for k, t in enumerate((47.2, 47.7, 48.3)):
        feed_poses(fresh, t, START)
        fresh.begin_step(472 + k, t)
        recovered = [e for e in fresh.take_events() if isinstance(e, TasksRecovered)]
        assert bool(recovered) == (t - 47.2 >= LEDGER_WAIT), t
    assert recovered[0].witnesses == (1,)
