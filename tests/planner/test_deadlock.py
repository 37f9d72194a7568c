"""Deadlock detection and the yield rule (planner.deadlock), and the ranking hysteresis that keeps
priorities from oscillating (planner.priority.rank_with_hysteresis) with the pairs two agents
ranked differently settled (planner.priority.settle_pairs)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from stlfleet.planner.deadlock import DeadlockParams, ProgressMonitor, should_yield
from stlfleet.planner.priority import rank, rank_with_hysteresis, settle_pairs

P = DeadlockParams()


def test_progress_monitor_flags_a_robot_that_stopped_getting_closer():
    mon = ProgressMonitor(P)
    flags = [mon.update(0.1 * k, 3.0 - 0.05 * k, "g") for k in range(60)]  # 0.5 m/s closer
    assert not any(flags)
    flags = [mon.update(6.0 + 0.1 * k, 0.05, "g") for k in range(60)]  # then stuck
    # the window still holds progress until 4 s minus the last 0.1 m of it have passed
    assert not any(flags[:37]) and all(flags[38:])


def test_progress_monitor_restarts_on_a_new_goal_or_no_goal():
    mon = ProgressMonitor(P)
    for k in range(50):
        mon.update(0.1 * k, 1.0, "g1")
    assert mon.update(5.0, 1.0, "g1")
    assert not mon.update(5.1, 1.0, "g2")  # a new goal: progress is measured afresh
    assert not mon.update(5.2, None)


def yield_args(**kw):
    base = dict(
        blocked=True,
        standing=True,
        delta=2,
        other_blocked=True,
        other_delta=1,
        other_yields_to_me=False,
        distance=0.5,
        params=P,
    )
    return base | kw


def test_of_two_blocked_robots_the_lower_priority_one_yields():
    assert should_yield(**yield_args())
    assert not should_yield(**yield_args(delta=1, other_delta=2))


def test_a_standing_robot_in_the_way_of_a_blocked_one_yields():
    assert should_yield(**yield_args(blocked=False, standing=True, delta=1, other_delta=2))
    assert not should_yield(**yield_args(blocked=False, standing=False))


def test_no_yield_to_a_robot_that_yields_or_is_far():
    assert not should_yield(**yield_args(other_yields_to_me=True))
    assert not should_yield(**yield_args(distance=P.near + 0.01))


def test_ranking_hysteresis_keeps_the_order_for_small_changes():
    prev = [1, 2, 3]
    # agent 2 is now 10 below agent 1: within the 20 margin, the order stays
    out = rank_with_hysteresis({1: 500.0, 2: 490.0, 3: 900.0}, prev, 20.0)
    assert [r.agent for r in out] == [1, 2, 3]
    out = rank_with_hysteresis({1: 500.0, 2: 470.0, 3: 900.0}, prev, 20.0)
    assert [r.agent for r in out] == [2, 1, 3]
    assert [r.delta for r in out] == [1, 2, 3]


def test_ranking_hysteresis_does_not_oscillate_on_crossing_values():
    order = [1, 2]
    changes = 0
    for k in range(100):
        wobble = 5.0 if k % 2 else -5.0  # M-values crossing back and forth every step
        new = [r.agent for r in rank_with_hysteresis({1: 300.0, 2: 300.0 + wobble}, order, 20.0)]
        changes += new != order
        order = new
    assert changes == 0


def test_ranking_hysteresis_zero_is_definition_1_and_newcomers_are_placed():
    vals = {1: 300.0, 2: 100.0, 3: 200.0}
    assert rank_with_hysteresis(vals, [1, 2, 3], 0.0) == rank(vals)
    out = rank_with_hysteresis({1: 300.0, 2: 100.0, 4: 150.0}, [2, 1], 20.0)
    assert [r.agent for r in out] == [2, 4, 1]
    assert out[0].m == pytest.approx(100.0)


def ranked(me, values, previous, theirs, margin=20.0):
    """One agent's ranking: hysteresis from its own last order, then the pairs settled."""
    order = [r.agent for r in rank_with_hysteresis(values, previous, margin)]
    return settle_pairs(me, order, values, previous, theirs)


def test_two_agents_that_met_at_different_steps_settle_on_one_order():
    """The lane swap's start: agent 1 ranked step 0 before it heard of agent 2, agent 2 knew
    both. At step 1 their M-values (mirror images) differ by 4e-11: agent 1 places the newcomer
    ahead by Definition 1, agent 2 keeps its order within the margin. Unsettled, each then
    ranked itself second for the whole run and both yielded, again and again."""
    values = {1: 1599.6842942439762, 2: 1599.6842942439391}
    prev1, prev2 = [1], [1, 2]
    unsettled1 = [r.agent for r in rank_with_hysteresis(values, prev1, 20.0)]
    unsettled2 = [r.agent for r in rank_with_hysteresis(values, prev2, 20.0)]
    assert unsettled1 == [2, 1] and unsettled2 == [1, 2]  # the divergence
    one = ranked(1, values, prev1, {2: tuple(prev2)})
    two = ranked(2, values, prev2, {1: tuple(prev1)})
    assert one == two == [2, 1]  # Definition 1: the smaller M first
    # from then on both hold the same order and keep it within the margin
    values = {1: 1590.0, 2: 1600.0}
    assert ranked(1, values, one, {2: tuple(two)}) == ranked(2, values, two, {1: tuple(one)})
    assert ranked(1, values, one, {2: tuple(two)}) == [2, 1]


def test_an_agreed_pair_keeps_its_hysteresis():
    values = {1: 510.0, 2: 500.0}  # 2 is better, but by less than the margin
    for me, other in ((1, 2), (2, 1)):
        assert ranked(me, values, [1, 2], {other: (1, 2)}) == [1, 2]


def test_a_pair_ranked_both_ways_is_settled_by_definition_1():
    values = {1: 500.0, 2: 505.0}
    one = ranked(1, values, [2, 1], {2: (1, 2)})  # each put the other first
    two = ranked(2, values, [1, 2], {1: (2, 1)})
    assert one == two == [1, 2]


def test_settling_a_pair_moves_only_the_neighbour_next_to_me():
    # agent 3's pair with agent 1 is unsettled (agent 1 did not know 3); the order of 3's
    # other pairs in this agent's list is not this agent's to settle, its own pairs stay
    values = {1: 100.0, 2: 200.0, 3: 150.0, 4: 400.0}
    out = settle_pairs(3, [2, 4, 3, 1], values, [2, 4, 3, 1], {1: (1, 2, 4), 2: (2, 4, 3, 1)})
    assert out == [2, 4, 1, 3]
    # the order of 3 against 2 and 4 is what it was
    assert out.index(2) < out.index(3) and out.index(4) < out.index(3)


def test_every_unsettled_pair_comes_out_the_same_on_both_sides():
    rng = np.random.default_rng(7)
    agents = [1, 2, 3, 4, 5]
    for _ in range(300):
        values = {a: float(rng.choice([100.0, 100.0 + 1e-9, 105.0, 130.0])) for a in agents}
        prev = {
            a: [int(b) for b in rng.permutation(agents) if b == a or rng.random() < 0.8]
            for a in agents
        }
        out = {
            a: ranked(a, values, prev[a], {b: tuple(prev[b]) for b in agents if b != a})
            for a in agents
        }
        for i, j in itertools.combinations(agents, 2):
            agreed = (
                i in prev[j]
                and j in prev[i]
                and (prev[i].index(j) < prev[i].index(i)) == (prev[j].index(j) < prev[j].index(i))
            )
            if not agreed:
                assert (out[i].index(j) < out[i].index(i)) == (out[j].index(j) < out[j].index(i))
