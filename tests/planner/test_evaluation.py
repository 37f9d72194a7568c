"""Scoring a finished run: task robustness (Table I) and closest approaches, by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from stlfleet.planner.evaluation import (
    met_time,
    min_distance,
    min_obstacle_distance,
    percentiles,
    score_tasks,
)
from stlfleet.planner.stl import Predicate, Task, Trace

TIMES = np.array([0.0, 1.0, 2.0])
OWN = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]])  # along x at 1 m/s


def test_score_reach_and_avoid_by_hand():
    reach = Task("F", Predicate("reach", (2.0, 0.0), 0.5), 0.0, 2.0)
    # h = 0.5 − d: d = 2, 1, 0 → −1.5, −0.5, 0.5; F takes the max → 0.5
    early = Task("F", Predicate("reach", (2.0, 0.0), 0.5), 0.0, 1.0)
    # only t ∈ [0, 1]: max(−1.5, −0.5) = −0.5 → missed
    avoid = Task("G", Predicate("avoid", (1.0, 1.0), 0.5), 0.0, 2.0, hard=True)
    # h = d − 0.5: d = √2, 1, √2 → 0.9142, 0.5, 0.9142; G takes the min → 0.5
    stay = Task("G", Predicate("reach", (1.0, 0.0), 1.2), 0.0, 2.0)
    # h = 1.2 − d: d = 1, 0, 1 → 0.2, 1.2, 0.2 → 0.2
    scores = score_tasks([reach, early, avoid, stay], TIMES, OWN, {})
    assert [s.task for s in scores] == [reach, early, avoid, stay]
    assert [s.robustness for s in scores] == pytest.approx([0.5, -0.5, 0.5, 0.2])
    assert [s.satisfied for s in scores] == [True, False, True, True]


def test_score_boundary_counts_as_satisfied():
    # ρ = 0 exactly: F[2,2] reach (2, 1) r = 1 → h(2, 0) = 1 − 1 = 0 → satisfied (ρ ≥ 0)
    task = Task("F", Predicate("reach", (2.0, 1.0), 1.0), 2.0, 2.0)
    (s,) = score_tasks([task], TIMES, OWN, {})
    assert s.robustness == pytest.approx(0.0)
    assert s.satisfied


def test_score_window_after_the_run_is_missed():
    task = Task("F", Predicate("reach", (2.0, 0.0), 0.5), 5.0, 6.0)
    (s,) = score_tasks([task], TIMES, OWN, {})
    assert s.robustness == -math.inf
    assert not s.satisfied


def test_score_body_tracking_task():
    # the human walks (0, 1) → (1, 1) → (2, 2); avoid at 0.5 m: d = 1, 1, 2 → h = 0.5, 0.5, 1.5
    human = np.array([[0.0, 1.0], [1.0, 1.0], [2.0, 2.0]])
    task = Task("G", Predicate("avoid", (9.0, 9.0), 0.5, body="human"), 0.0, 2.0, hard=True)
    (s,) = score_tasks([task], TIMES, OWN, {"human": human})
    assert s.robustness == pytest.approx(0.5)
    with pytest.raises(KeyError, match="human"):
        score_tasks([task], TIMES, OWN, {})


def test_score_no_tasks():
    assert score_tasks([], TIMES, OWN, {}) == []


def test_min_distance_by_hand():
    a = np.array([[0.0, 0.0], [1.0, 0.0]])
    b = np.array([[3.0, 4.0], [1.0, 1.0]])
    # same-time pairs: ‖(−3, −4)‖ = 5, ‖(0, −1)‖ = 1 → 1
    assert min_distance(a, b) == pytest.approx(1.0)
    # two robots swapping places never meet at the same time: 4, 4 → 4 (not 0)
    c = np.array([[1.0, 0.0], [5.0, 0.0]])
    d = np.array([[5.0, 0.0], [1.0, 0.0]])
    assert min_distance(c, d) == pytest.approx(4.0)
    assert min_distance(np.zeros((0, 2)), b) == math.inf


def test_min_obstacle_distance_by_hand():
    path = np.array([[0.0, 0.0], [1.0, 0.0]])
    centres = [(1.0, 2.0), (4.0, 0.0)]
    # (0,0): √5 = 2.236, 4; (1,0): 2, 3 → 2
    assert min_obstacle_distance(path, centres) == pytest.approx(2.0)
    assert min_obstacle_distance(path, []) == math.inf


def test_percentiles_by_hand():
    # finite values 1..5 (NaN and ∞ dropped). Linear interpolation on ranks 0..4:
    # p50 → rank 2 = 3; p90 → rank 3.6 = 4.6; p99 → rank 3.96 = 4.96; max 5
    p = percentiles([5.0, math.nan, 1.0, 3.0, math.inf, 2.0, 4.0])
    assert p == pytest.approx({"p50": 3.0, "p90": 4.6, "p99": 4.96, "max": 5.0})


def test_percentiles_single_and_empty():
    assert percentiles([7.0]) == pytest.approx({"p50": 7.0, "p90": 7.0, "p99": 7.0, "max": 7.0})
    for empty in ([], [math.nan, math.inf]):
        p = percentiles(empty)
        assert set(p) == {"p50", "p90", "p99", "max"}
        assert all(math.isnan(v) for v in p.values())


def test_met_time_is_the_first_sample_inside_for_f_and_the_window_end_for_g():
    trace = Trace(TIMES, OWN)
    assert met_time(Task("F", Predicate("reach", (1.0, 0.0), 0.2), 0.0, 2.0), trace) == 1.0
    # inside at t = 1 already, but the window opens at 2: met then
    assert met_time(Task("F", Predicate("reach", (1.5, 0.0), 0.6), 2.0, 2.0), trace) == 2.0
    assert met_time(Task("F", Predicate("reach", (2.0, 0.0), 0.5), 0.0, 1.0), trace) is None
    assert met_time(Task("G", Predicate("reach", (1.0, 0.0), 1.2), 0.0, 2.0), trace) == 2.0
    assert met_time(Task("G", Predicate("reach", (1.0, 0.0), 0.5), 0.0, 2.0), trace) is None
    # a G task is met at the end of its window, not before the run got there
    stay = Task("G", Predicate("reach", (1.0, 0.0), 1.2), 0.0, 2.5)
    assert met_time(stay, trace) is None and met_time(stay, trace, until=2.6) == 2.5
