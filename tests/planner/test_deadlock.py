"""Deadlock detection and the yield rule (planner.deadlock), and the ranking hysteresis that keeps
priorities from oscillating (planner.priority.rank_with_hysteresis)."""

from __future__ import annotations

import pytest

from stlfleet.planner.deadlock import DeadlockParams, ProgressMonitor, should_yield
from stlfleet.planner.priority import rank, rank_with_hysteresis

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
