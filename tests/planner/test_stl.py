import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from stlfleet.planner.stl import (
    Always,
    And,
    Atom,
    Eventually,
    Not,
    Predicate,
    Task,
    Trace,
    Until,
    conjunction_robustness,
    until_tasks,
)


def line_trace() -> Trace:
    # robot moves along x at 1 m/s for 10 s, samples every second
    t = np.arange(0.0, 11.0)
    return Trace(t, np.c_[t, np.zeros_like(t)])


def test_predicate_values_by_hand():
    reach = Predicate("reach", (3.0, 4.0), 1.0)
    assert reach.h(np.array([0.0, 0.0])) == pytest.approx(1.0 - 5.0)
    avoid = reach.negated()
    assert avoid.kind == "avoid"
    assert avoid.h(np.array([0.0, 0.0])) == pytest.approx(5.0 - 1.0)


def test_predicate_rejects_bad_values():
    with pytest.raises(ValueError, match="kind"):
        Predicate("near", (0, 0), 1.0)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="radius"):
        Predicate("reach", (0, 0), -1.0)
    with pytest.raises(ValueError, match="centre"):
        Predicate("reach", (math.nan, 0), 1.0)


def test_eventually_is_best_margin_in_window():
    tr = line_trace()
    task = Task("F", Predicate("reach", (5.0, 0.0), 0.5), 2.0, 8.0)
    assert task.robustness(tr) == pytest.approx(0.5)  # at t = 5 exactly on the centre
    late = Task("F", Predicate("reach", (5.0, 0.0), 0.5), 7.0, 9.0)
    assert late.robustness(tr) == pytest.approx(0.5 - 2.0)  # closest in window: t = 7, 2 m away


def test_always_is_worst_margin_in_window():
    tr = line_trace()
    task = Task("G", Predicate("avoid", (0.0, 1.0), 0.5), 0.0, 3.0)
    # distance to (0,1) at t = 0..3 is sqrt(t² + 1), worst at t = 0: 1 − 0.5
    assert task.robustness(tr) == pytest.approx(0.5)


def test_negation_conjunction_and_until_semantics():
    tr = line_trace()
    near5 = Atom(Predicate("reach", (5.0, 0.0), 0.5))
    left_of_8 = Atom(Predicate("avoid", (10.0, 0.0), 2.0))  # ‖p − 10‖ − 2 ≥ 0 ⇔ x ≤ 8
    assert Not(near5).robustness(tr, 0.0) == pytest.approx(-(0.5 - 5.0))
    both = And((Eventually(0, 10, near5), Always(0, 10, left_of_8)))
    # at t = 10 the robot is at x = 10: ‖p − 10‖ − 2 = −2
    assert both.robustness(tr, 0.0) == pytest.approx(min(0.5, -2.0))
    u = Until(0.0, 10.0, left_of_8, near5)
    # φ2 best at t1 = 5 (0.5); φ1 on [0, 5] worst at t = 5: 10 − 5 − 2 = 3 → min = 0.5
    assert u.robustness(tr, 0.0) == pytest.approx(0.5)
    # Remark 1: G ∧ F formulation is a sufficient condition (never more optimistic here)
    assert u.as_tasks_formula().robustness(tr, 0.0) <= u.robustness(tr, 0.0) + 1e-12


def test_until_tasks_are_g_and_point_f():
    g, f = until_tasks(Predicate("avoid", (0, 0), 1), Predicate("reach", (1, 1), 0.2), 2.0, 9.0)
    assert (g.op, g.a, g.b) == ("G", 2.0, 9.0)
    assert (f.op, f.a, f.b) == ("F", 9.0, 9.0)


def test_body_tracking_predicate_uses_body_positions():
    t = np.arange(0.0, 5.0)
    robot = np.zeros((5, 2))
    human = np.c_[np.arange(5.0), np.zeros(5)]  # walks away from the robot
    tr = Trace(t, robot, {"human": human})
    task = Task("G", Predicate("avoid", (0.0, 0.0), 0.35, body="human"), 1.0, 4.0, hard=True)
    assert task.robustness(tr) == pytest.approx(1.0 - 0.35)
    with pytest.raises(KeyError):
        task.robustness(Trace(t, robot))


def test_task_window_validation_and_shift():
    p = Predicate("reach", (0, 0), 1)
    with pytest.raises(ValueError):
        Task("F", p, 5.0, 4.0)
    with pytest.raises(ValueError):
        Task("X", p, 0.0, 1.0)  # type: ignore[arg-type]
    assert Task("F", p, 15, 30).shifted(15).window == (30, 45)


def test_conjunction_is_min_and_empty_is_true():
    tr = line_trace()
    a = Task("F", Predicate("reach", (5.0, 0.0), 0.5), 0, 10)
    b = Task("G", Predicate("avoid", (0.0, 1.0), 0.5), 0, 3)
    assert conjunction_robustness([a, b], tr) == pytest.approx(0.5)
    assert conjunction_robustness([], tr) == math.inf


def test_window_beyond_trace_is_violated_for_f():
    tr = line_trace()
    assert Task("F", Predicate("reach", (5, 0), 0.5), 20, 30).robustness(tr) == -math.inf


@settings(max_examples=150, deadline=None)
@given(
    st.integers(1, 40),
    st.floats(0.0, 2.0),
    st.floats(0.0, 2.0),
    st.sampled_from(["G", "F"]),
    st.integers(0, 2**32 - 1),
)
def test_signal_at_one_sample_is_the_signal_there(n, a, width, op, seed):
    """A temporal operator's ρ at one sample, as a task's score uses it, is its signal there."""
    rng = np.random.default_rng(seed)
    t = np.cumsum(rng.uniform(0.05, 0.2, n))
    trace = Trace(t, rng.uniform(-2.0, 2.0, (n, 2)))
    atom = Atom(Predicate("reach", (0.3, -0.2), 1.0))
    inner = Eventually(0.0, 0.3, atom) if seed % 2 else atom
    formula = Always(a, a + width, inner) if op == "G" else Eventually(a, a + width, inner)
    full = formula.signal(trace)
    for i in range(n):
        assert formula.signal_at(trace, i) == full[i]
    task = Task(op, Predicate("avoid", (0.5, 0.5), 0.4), a, a + width)
    i0 = trace.index_at(0.0)
    expected = -math.inf if i0 is None else float(task.formula().signal(trace)[i0])
    assert task.robustness(trace) == expected
