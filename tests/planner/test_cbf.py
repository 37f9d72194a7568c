import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from stlfleet.planner.cbf import (
    INACTIVE,
    CbfParams,
    CbfSchedule,
    Gamma,
    design_gamma,
    engagement_time,
    next_switch,
    smooth_min,
    switch_on,
)
from stlfleet.planner.stl import Predicate, Task


def reach(a, b, added=0.0, uid=""):
    return Task("F", Predicate("reach", (1.0, 0.0), 0.2), a, b, added=added, uid=uid)


def test_gamma_for_eventually_by_hand():
    # F[15,30]: t* = 15 + 0.7·15 = 25.5; h0 = −2.5 → γ0 = −2.6; γ∞ = 0.05
    g = design_gamma(reach(15, 30), h0=-2.5, t0=0.0, params=CbfParams())
    assert (g.t0, g.gamma0, g.t_star, g.gamma_inf) == pytest.approx((0.0, -2.6, 25.5, 0.05))
    assert g(0.0) == pytest.approx(-2.6)
    assert g(12.75) == pytest.approx(-2.6 + 0.5 * 2.65)
    assert g(25.5) == pytest.approx(0.05)
    assert g(29.0) == pytest.approx(0.05)
    assert g.rate(10.0) == pytest.approx(2.65 / 25.5)
    assert g.rate(26.0) == 0.0


def test_gamma_for_always_avoid_is_constant_when_safe():
    task = Task("G", Predicate("avoid", (0, 0), 0.4), 0.0, 100.0, hard=True)
    g = design_gamma(task, h0=1.0, t0=0.0, params=CbfParams())
    assert g(np.array([0.0, 50.0])) == pytest.approx([0.01, 0.01])


def test_gamma_recovery_ramp_when_started_inside_violation():
    task = Task("G", Predicate("avoid", (0, 0), 0.4), 0.0, 100.0, hard=True)
    g = design_gamma(task, h0=-0.05, t0=10.0, params=CbfParams())
    assert g(10.0) == pytest.approx(-0.15)  # b = h − γ = 0.1 > 0 at engagement
    assert g(12.0) == pytest.approx(0.01)


def test_switch_functions_eq8():
    tasks = [reach(15, 30), reach(45, 60)]
    last = max(t.b for t in tasks)
    assert switch_on(tasks[0], 29.0, last)
    assert not switch_on(tasks[0], 31.0, last)
    assert switch_on(tasks[1], 100.0, last)  # the last task stays on


def test_switching_sequence_eq9_10():
    deadlines = [30.0, 60.0, 90.0]
    assert next_switch(0.0, deadlines) == 30.0
    assert next_switch(30.0, deadlines) == 60.0  # ζ = ∞ for b_k − t ≤ 0
    assert next_switch(95.0, deadlines) == math.inf


def test_engagement_waits_for_previous_deadline():
    a, b = reach(15, 30), reach(45, 60)
    assert engagement_time(a, [a, b]) == 0.0
    assert engagement_time(b, [a, b]) == 30.0
    late = reach(45, 60, added=50.0)
    assert engagement_time(late, [a, late]) == 50.0
    avoid = Task("G", Predicate("avoid", (0, 0), 0.3), 0.0, 60.0, added=5.0)
    assert engagement_time(avoid, [a, avoid]) == 5.0


def test_schedule_inactive_before_engagement_and_after_deadline():
    a, b = reach(15, 30, uid="a"), reach(45, 60, uid="b")
    sched = CbfSchedule()
    times = np.array([10.0, 31.0])
    g = sched.gammas([a, b], h_now=np.array([-1.0, -2.0]), t_now=0.0, times=times)
    assert g[0, 0] > INACTIVE and g[0, 1] == INACTIVE  # a switched off after 30 (eq. 8)
    assert g[1, 0] == INACTIVE and g[1, 1] > INACTIVE  # b engages at 30
    assert sched.anchored(a) is not None and sched.anchored(b) is None


def test_schedule_reanchors_shifted_task():
    a = reach(15, 30, uid="a")
    sched = CbfSchedule()
    sched.gammas([a], np.array([-1.0]), 0.0, np.array([1.0]))
    shifted = a.shifted(15.0)
    sched.gammas([shifted], np.array([-0.5]), 20.0, np.array([21.0]))
    anchor = sched.anchored(shifted)
    assert anchor is not None and anchor.t0 == 20.0 and anchor.gamma0 == pytest.approx(-0.6)
    assert sched.anchored(a) is None


def test_smooth_min_by_hand_and_mask():
    b = np.array([1.0, 2.0])
    assert smooth_min(b, eta=1.0) == pytest.approx(-math.log(math.exp(-1) + math.exp(-2)))
    assert smooth_min(b, eta=1.0, on=np.array([False, True])) == pytest.approx(2.0)
    assert smooth_min(b, eta=1.0, on=np.array([False, False])) == math.inf
    # stable where a naive exp(−η b) overflows
    assert smooth_min(np.array([-100.0, -90.0]), eta=10.0) == pytest.approx(-100.0, abs=1e-6)


@given(
    st.lists(st.floats(-50, 50, allow_nan=False), min_size=1, max_size=20),
    st.floats(0.5, 100.0),
)
def test_smooth_min_bounds_property(values, eta):
    b = np.asarray(values)
    s = float(smooth_min(b, eta))
    assert b.min() - math.log(b.size) / eta - 1e-9 <= s <= b.min() + 1e-9


def test_gamma_constant_when_t_star_not_after_t0():
    g = Gamma(5.0, 1.0, 5.0, 0.05)
    assert g(100.0) == pytest.approx(0.05)
