"""The state a real-time command acts on (``planner.latency``): the model integrated from the
measured state with the commands the robot is executing, each held at most ``hold``."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from stlfleet.planner.dynamics import make_dynamics
from stlfleet.planner.latency import CommandHistory

UNI = make_dynamics("unicycle", (0.5, 1.5))


def history(hold: float = 0.15) -> CommandHistory:
    return CommandHistory(UNI, hold)


def test_without_commands_the_robot_stands() -> None:
    x = np.array([1.0, 2.0, 0.3])
    assert history().predict(x, 0.0, 0.08) == pytest.approx(x)


def test_a_held_command_moves_the_robot_along_its_heading() -> None:
    h = history()
    h.record(0.0, 0.0, (0.5, 0.0))
    x = h.predict(np.array([0.0, 0.0, math.pi / 2]), 0.02, 0.07)
    assert x == pytest.approx([0.0, 0.5 * 0.05, math.pi / 2], abs=1e-12)


def test_each_command_acts_from_its_own_start() -> None:
    h = history()
    h.record(0.03, 0.0, (0.4, 0.0))
    h.record(0.13, 0.1, (0.2, 1.0))
    x0 = np.array([1.0, 1.0, 0.0])
    got = h.predict(x0, 0.1, 0.16)
    want = UNI.step(UNI.step(x0, np.array([0.4, 0.0]), 0.03), np.array([0.2, 1.0]), 0.03)
    assert got == pytest.approx(want, abs=1e-12)


def test_a_command_stops_acting_at_its_hold_limit() -> None:
    h = history(hold=0.15)
    h.record(0.04, 0.0, (0.5, 0.0))  # its step was at 0: the robot stops at 0.15
    x = h.predict(np.zeros(3), 0.0, 0.4)
    assert x[0] == pytest.approx(0.5 * (0.15 - 0.04))


def test_a_command_for_an_earlier_time_replaces_the_later_ones() -> None:
    h = history()
    h.record(0.10, 0.1, (0.5, 0.0))
    h.record(0.05, 0.0, (0.1, 0.0))
    assert [c.u for c in h.sent] == [(0.1, 0.0)]


@settings(max_examples=40, deadline=None)
@given(
    st.lists(
        st.tuples(st.floats(0.0, 0.09), st.floats(-0.5, 0.5), st.floats(-1.5, 1.5)),
        min_size=1,
        max_size=6,
    ),
    st.floats(0.0, 0.3),
    st.floats(0.0, 0.2),
)
def test_prediction_composes_over_any_split(cmds, t0, span) -> None:
    """Predicting to t1 in one go equals predicting to a midpoint and on from there (the
    piecewise integration has no seams), and the robot never moves faster than its top speed."""
    h = history()
    for k, (late, v, w) in enumerate(cmds):
        h.record(0.1 * k + late, 0.1 * k, (v, w))
    x0 = np.array([0.2, -0.1, 0.4])
    t1, tm = t0 + span, t0 + span / 3
    whole = h.predict(x0, t0, t1)
    split = h.predict(h.predict(x0, t0, tm), tm, t1)
    assert whole == pytest.approx(split, abs=1e-9)
    assert np.hypot(*(whole[:2] - x0[:2])) <= 0.5 * span + 1e-9
