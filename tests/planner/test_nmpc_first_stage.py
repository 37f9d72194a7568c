"""Stage 1 of P3 keeps its hard rows without slack (``NmpcConfig.strict_first``): the state the
applied input leads to is never deeper in a hard slot than standing still would leave it.

The case is the lane swap's: a unicycle stands on the NMPC margin of a post (h − γ = 0), its
back to the lane it must enter, with its reach carrot 3 m ahead of the γ ramp (ε_S ≈ 3). Through
the soft slack's gradient the hard row's multiplier exceeds the exact penalty w_εH,1 = 10⁶, and
a P3 whose stage-1 rows have slack plans 2 mm into the post's clearance — step after step, so
that the safety filter held the robot there for 5 s."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from stlfleet.planner.cbf import INACTIVE
from stlfleet.planner.dynamics import SingleIntegrator, Unicycle
from stlfleet.planner.nmpc import (
    KEPT,
    NmpcConfig,
    NmpcInput,
    NmpcSolver,
    Slots,
    first_rows,
)

N = 30
MARGIN = 0.01  # γ of the posts' rows: the NMPC's own margin over the clearance
POSTS = [(3.5, 1.45), (3.5, 0.55), (3.0, 1.45), (3.0, 0.55)]
X0 = np.array([3.7337, 1.1131, 0.499])  # on post (3.5, 1.45)'s margin, heading away from the lane


def lane_entrance(x0=X0) -> NmpcInput:
    k = np.arange(N)
    hard = Slots(
        centers=np.repeat(np.array(POSTS, float)[:, None, :], N, axis=1),
        gamma=np.full((len(POSTS), N), MARGIN),
        radius=np.full(len(POSTS), 0.4),
        sign=-np.ones(len(POSTS)),
    )
    # the guided reach slot: a carrot driving west along the lane axis at 0.5 m/s, its γ ramp
    # 3 m ahead of the robot
    carrot = np.stack([3.3084 - 0.05 * k, np.full(N, 1.02)], axis=1)
    soft = Slots(
        centers=carrot[None],
        gamma=(-0.4 - 0.05 * k)[None],
        radius=np.array([-3.0584]),
        sign=np.ones(1),
    )
    lo, hi = np.full((N, 2), 0.15), np.tile([4.85, 1.85], (N, 1))
    return NmpcInput(np.asarray(x0, float), np.array([0.0, 0.1]), hard, soft, lo, hi)


def stage_rows(inp: NmpcInput, X: np.ndarray) -> np.ndarray:
    """h − γ of every hard slot at stage 1 of plan X."""
    d = np.linalg.norm(X[1, :2] - inp.hard.centers[:, 0], axis=1)
    return inp.hard.sign * (inp.hard.radius - d) - inp.hard.gamma[:, 0]


CONFIG = NmpcConfig(horizon=N, n_hard=len(POSTS), n_soft=1)


def test_the_first_stage_never_enters_a_hard_slot_the_robot_keeps():
    inp = lane_entrance()
    sol = NmpcSolver(Unicycle(), CONFIG).solve(inp)
    assert sol.ok
    assert stage_rows(inp, sol.X).min() >= -1e-6
    assert sol.eps_h[0] <= CONFIG.tol
    # it turns on the spot towards the lane instead of reversing into the post
    assert abs(sol.U[0, 1]) > 0.2


def test_with_slack_at_the_first_stage_the_plan_cuts_into_the_post():
    """The defect strict_first removes, with everything else the same."""
    inp = lane_entrance()
    loose = dataclasses.replace(CONFIG, strict_first=False)
    sol = NmpcSolver(Unicycle(), loose).solve(inp)
    assert sol.ok
    assert stage_rows(inp, sol.X).min() < -1e-3
    assert sol.eps_h[0] > 1e-3


def test_the_allowance_is_what_standing_still_leaves():
    inside = X0 + np.array([-0.01, 0.02, 0.0])  # 2 cm into the post's margin
    inp = lane_entrance(inside)
    allow = inp.first_allowance
    d = np.linalg.norm(inside[:2] - np.array(POSTS), axis=1)
    expected = np.maximum(0.0, MARGIN - (d - 0.4))
    assert allow == pytest.approx(expected, abs=1e-7)
    assert allow[0] > 0.01 and np.all(allow[1:] == 0.0)
    # the row the robot misses keeps its slack; the others are strict
    q, a = first_rows(inp)
    assert q.tolist() == [1.0, 0.0, 0.0, 0.0] and np.all(a == 0.0)
    # on the margin to rounding (h − γ = −1.6e-16 here) the row is strict, offset by the rounding
    q, a = first_rows(lane_entrance())
    assert np.all(q == 0.0) and np.all(a <= KEPT)
    # a slot switched off allows nothing
    off = dataclasses.replace(
        inp, hard=dataclasses.replace(inp.hard, gamma=np.full((len(POSTS), N), INACTIVE))
    )
    assert np.all(off.first_allowance == 0.0)


def test_a_robot_inside_a_slot_gets_no_deeper_and_reports_the_slack():
    """The row it misses keeps ε_H, capped by what standing still leaves; the rows it keeps
    stay strict."""
    inp = lane_entrance(X0 + np.array([-0.01, 0.02, 0.0]))
    sol = NmpcSolver(Unicycle(), CONFIG).solve(inp)
    assert sol.ok
    rows = stage_rows(inp, sol.X)
    assert rows[0] >= -inp.first_allowance[0] - 1e-6
    assert np.all(rows[1:] >= -1e-6)
    # one step cannot take it out again (5 cm at most, nearly along the post's edge): the
    # plan is not reported as slack-free
    assert CONFIG.tol < sol.eps_h[0] <= inp.first_allowance.max() + 1e-6


def test_a_single_integrator_stands_still_rather_than_cut_through_a_moving_slot():
    """A hard slot coming at the robot at 0.2 m/s: standing still leaves the row at its value
    at stage 1, which bounds how far the plan's stage 1 may fall below zero."""
    si = NmpcSolver(SingleIntegrator(), NmpcConfig(horizon=N, n_hard=1, n_soft=1))
    k = np.arange(N)
    centre = np.stack([0.6 - 0.02 * (k + 1), np.zeros(N)], axis=1)
    hard = Slots(centre[None], np.zeros((1, N)), np.array([0.6]), -np.ones(1))
    goal = Slots(np.tile([[3.0, 0.0]], (1, N, 1)), np.zeros((1, N)), np.array([0.1]), np.ones(1))
    far = np.full((N, 2), 100.0)
    inp = NmpcInput(np.zeros(2), np.zeros(2), hard, goal, -far, far)
    sol = si.solve(inp)
    assert sol.ok
    allow = inp.first_allowance
    assert allow[0] == pytest.approx(0.02, abs=1e-6)
    b1 = np.linalg.norm(sol.X[1] - centre[0]) - 0.6  # h − γ of the slot at stage 1
    assert b1 >= -allow[0] - 1e-6
