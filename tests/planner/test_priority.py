"""Priorities (eq. 22, eq. 35, Definition 1): the current task, M-values by hand, the ordered list
L and the neighbours an agent must avoid."""

from __future__ import annotations

import math

import numpy as np
import pytest

from stlfleet.planner.priority import (
    PriorityWeights,
    Rank,
    SmoothnessIntegral,
    current_task,
    delta_of,
    higher_priority,
    m_value,
    m_value_eq35,
    planar_velocity,
    rank,
)
from stlfleet.planner.stl import Predicate, Task

SHELF_11 = (3.2, 3.0)
SHELF_2 = (0.6, 3.0)
W = PriorityWeights()  # w_d, w_s, w_n, w_t = 100, 10, 100, 1 (section V)


def go(center, a, b, uid=""):
    return Task("F", Predicate("reach", center, 0.2), a, b, uid=uid, label=str(center))


# Φ_S^1 of the vineyard: F[15,30](11), F[45,60](2), F[75,90](11), F[105,120](2)
AGENT1 = (
    go(SHELF_11, 15, 30, "a1:s0"),
    go(SHELF_2, 45, 60, "a1:s1"),
    go(SHELF_11, 75, 90, "a1:s2"),
    go(SHELF_2, 105, 120, "a1:s3"),
)


def test_weights_default_to_section_v():
    assert (W.w_d, W.w_s, W.w_n, W.w_t) == (100.0, 10.0, 100.0, 1.0)


@pytest.mark.parametrize(
    ("t", "expected"),
    [
        (0.0, 0),  # s_1 = 30: the first deadline after t = 0
        (29.9, 0),
        (30.0, 1),  # b − t ≤ 0 does not count (eq. 10): next is 60
        (59.0, 1),
        (61.0, 2),
        (119.0, 3),
    ],
)
def test_current_task_is_nearest_deadline_reach_task(t, expected):
    assert current_task(AGENT1, t) is AGENT1[expected]


def test_current_task_none_after_last_deadline_and_ignores_avoid():
    assert current_task(AGENT1, 120.0) is None
    assert current_task(AGENT1, 500.0) is None
    assert current_task((), 0.0) is None
    avoid = Task("G", Predicate("avoid", (1.0, 1.0), 0.3), 0.0, 10.0)
    assert current_task((avoid, AGENT1[1]), 0.0) is AGENT1[1]  # avoid's b = 10 is skipped
    assert current_task((avoid,), 0.0) is None


def test_current_task_order_is_independent_of_list_order():
    assert current_task(tuple(reversed(AGENT1)), 31.0) is AGENT1[1]
    # two reach tasks sharing the deadline: the earlier start wins (then the uid)
    late = go(SHELF_2, 20, 30, "z")
    assert current_task((late, AGENT1[0]), 0.0) is AGENT1[0]


def test_m_value_by_hand_vineyard_agent1_start():
    # agent 1 at (0.5, 2.3) → shelf 11 (3.2, 3.0): 100 · (2.7² + 0.7²) = 100 · 7.78 = 778
    m, terms = m_value(np.array([0.5, 2.3, 0.0]), AGENT1, 0.0, 0.0, W)
    assert m == pytest.approx(778.0)
    assert terms == pytest.approx({"efficiency": 778.0, "smoothness": 0.0})
    # with ∫‖p̈‖² = 0.5 the smoothness term adds w_s · 0.5 = 5 → 783
    m, terms = m_value(np.array([0.5, 2.3]), AGENT1, 0.0, 0.5, W)
    assert m == pytest.approx(783.0)
    assert terms["smoothness"] == pytest.approx(5.0)


def test_m_value_follows_the_current_task():
    # at t = 31 the current task is shelf 2 (0.6, 3.0); from (0.5, 2.3): 100 (0.1² + 0.7²) = 50
    m, _ = m_value(np.array([0.5, 2.3]), AGENT1, 31.0, 0.0, W)
    assert m == pytest.approx(50.0)
    # every deadline passed: no efficiency term, only smoothness 10 · 2 = 20
    m, terms = m_value(np.array([0.5, 2.3]), AGENT1, 130.0, 2.0, W)
    assert m == pytest.approx(20.0)
    assert terms["efficiency"] == 0.0


def test_smoothness_integral_by_hand():
    s = SmoothnessIntegral()
    # first sample has no previous velocity: nothing added
    assert s.add(np.array([0.0, 0.0]), 0.1) == 0.0
    # Δv = (0.1, 0) over 0.1 s → p̈ = (1, 0), ‖p̈‖² Δt = 1 · 0.1 = 0.1
    assert s.add(np.array([0.1, 0.0]), 0.1) == pytest.approx(0.1)
    # Δv = (0, 0.2) → p̈ = (0, 2), 4 · 0.1 = 0.4 → total 0.5
    assert s.add(np.array([0.1, 0.2]), 0.1) == pytest.approx(0.5)
    # constant velocity adds nothing
    assert s.add(np.array([0.1, 0.2]), 0.1) == pytest.approx(0.5)
    # dt = 0 adds nothing but updates the velocity: the next step differences against (0.3, 0.2)
    assert s.add(np.array([0.3, 0.2]), 0.0) == pytest.approx(0.5)
    assert s.add(np.array([0.3, 0.2]), 0.1) == pytest.approx(0.5)
    assert s.value == pytest.approx(0.5)


def test_planar_velocity_of_unicycle():
    # θ = π/2: g = [[0, 0], [1, 0], [0, 1]]; u = (0.4, 0.3) → ṗ = (0, 0.4)
    g = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    assert planar_velocity(np.zeros(3), g, np.array([0.4, 0.3])) == pytest.approx([0.0, 0.4])


def test_m_value_eq35_terms_by_hand():
    # 778 + w_n · 13 + w_t (75 + 15) = 778 + 1300 + 90 = 2168
    m, terms = m_value_eq35(778.0, 13, 75.0, 15.0, W)
    assert m == pytest.approx(2168.0)
    assert terms == pytest.approx({"m22": 778.0, "fairness": 1300.0, "total_time": 90.0})
    # other weights: w_n = 2, w_t = 0.5 → 10 + 2 · 3 + 0.5 · (20 + 4) = 28
    m, _ = m_value_eq35(10.0, 3, 20.0, 4.0, PriorityWeights(w_n=2.0, w_t=0.5))
    assert m == pytest.approx(28.0)


def test_rank_orders_by_m_ties_by_id_nan_last():
    ranking = rank({3: 5.0, 1: 7.0, 2: 5.0, 4: math.nan, 0: math.nan})
    # 2 and 3 tie at 5.0 → lower id first; NaN entries go last, among themselves by id
    assert ranking[:3] == (Rank(2, 5.0, 1), Rank(3, 5.0, 2), Rank(1, 7.0, 3))
    assert [r.agent for r in ranking] == [2, 3, 1, 0, 4]
    assert [r.delta for r in ranking] == [1, 2, 3, 4, 5]
    assert math.isnan(ranking[3].m) and math.isnan(ranking[4].m)


def test_rank_treats_infinities_as_invalid_and_negative_values_normally():
    ranking = rank({1: math.inf, 2: -3.0, 3: 0.0})
    assert [r.agent for r in ranking] == [2, 3, 1]
    assert rank({}) == ()


def test_rank_is_the_same_whatever_the_insertion_order():
    values = {1: 1809.0, 2: 1420.0, 3: 1734.0}
    a = rank(values)
    b = rank(dict(reversed(list(values.items()))))
    assert a == b
    assert [r.agent for r in a] == [2, 3, 1]


def test_higher_priority_and_delta_of():
    ranking = rank({1: 10.0, 2: 30.0, 3: 20.0})  # L = (1, 3, 2)
    assert higher_priority(1, ranking) == ()
    assert higher_priority(3, ranking) == (1,)
    assert higher_priority(2, ranking) == (1, 3)
    # an agent missing from L (e.g. its M-value was not received) avoids everyone in it
    assert higher_priority(9, ranking) == (1, 3, 2)
    assert [delta_of(a, ranking) for a in (1, 2, 3)] == [1, 3, 2]
    with pytest.raises(KeyError, match="agent 9"):
        delta_of(9, ranking)
