"""P3 of eq. 26–30 (NmpcSolver): reach a goal through the soft CBF, never break a hard CBF, keep
the input box (eq. 17) and the arena bounds (eq. 16), and fail without raising or returning NaN.

The solvers are built once per module with a short horizon (N = 10 stages of 0.1 s), so the
robot can move at most 10 · 0.1 · 0.5 = 0.5 m per axis within one plan.
"""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from stlfleet.planner.cbf import INACTIVE
from stlfleet.planner.dynamics import SingleIntegrator, Unicycle
from stlfleet.planner.nmpc import NmpcConfig, NmpcInput, NmpcSolution, NmpcSolver, Slots

N = 10
FAR = 10.0  # an arena bound nobody reaches


def slots(entries, n=2):
    """entries: (centre (x, y), γ, radius, sign) with γ constant over the horizon."""
    s = Slots.empty(n, N)
    for j, (c, g, r, sign) in enumerate(entries):
        s.centers[j] = c
        s.gamma[j] = g
        s.radius[j] = r
        s.sign[j] = sign
    return s


def make_input(x0, hard=(), soft=(), lo=(-FAR, -FAR), hi=(FAR, FAR), nu=2):
    return NmpcInput(
        np.asarray(x0, float),
        np.zeros(nu),
        slots(hard),
        slots(soft),
        np.tile(np.asarray(lo, float), (N, 1)),
        np.tile(np.asarray(hi, float), (N, 1)),
    )


# soft reach of a 0.2 m disc at (2, 0) with γ∞ = 0.05: h = 0.2 − ‖p − c‖ ≥ 0.05, far out of reach
GOAL = ((2.0, 0.0), 0.05, 0.2, 1.0)
# hard avoid of a pole at (0.8, 0.05), clearance 0.4, γ = 0.01: ‖p − c‖ ≥ 0.41 at every stage;
# the straight line y = 0 toward the goal passes 0.05 m from its centre
POLE = ((0.8, 0.05), 0.01, 0.4, -1.0)


@pytest.fixture(scope="module")
def si_solver():
    return NmpcSolver(SingleIntegrator(), NmpcConfig(horizon=N, n_hard=2, n_soft=2))


@pytest.fixture
def solver(si_solver):
    si_solver.reset()
    yield si_solver
    si_solver.reset()


@pytest.fixture(scope="module")
def uni_solver():
    return NmpcSolver(Unicycle(), NmpcConfig(horizon=N, n_hard=2, n_soft=2))


def assert_finite(sol: NmpcSolution):
    assert np.all(np.isfinite(sol.X))
    assert np.all(np.isfinite(sol.U))
    assert np.all(np.isfinite(sol.eps_h))
    assert np.all(np.isfinite(sol.eps_s))


def test_shapes_of_the_solution(solver):
    sol = solver.solve(make_input([0.0, 0.0], soft=[GOAL]))
    assert sol.ok
    assert sol.X.shape == (N + 1, 2)
    assert sol.U.shape == (N, 2)
    assert sol.eps_h.shape == (N,)
    assert sol.eps_s.shape == (N,)
    assert sol.X[0] == pytest.approx([0.0, 0.0], abs=1e-8)  # eq. 15


def test_single_integrator_drives_toward_goal_at_full_speed(solver):
    # Goal straight along +x and far beyond reach: the slack cost w_εS ε_S² dominates the input
    # cost, so vx saturates at 0.5 and vy = 0: X_N = (0 + 10 · 0.1 · 0.5, 0) = (0.5, 0).
    sol = solver.solve(make_input([0.0, 0.0], soft=[GOAL]))
    assert sol.ok
    assert_finite(sol)
    assert sol.X[-1] == pytest.approx([0.5, 0.0], abs=1e-3)
    dist = np.linalg.norm(sol.X - np.array([2.0, 0.0]), axis=1)
    assert np.all(np.diff(dist) < 0)  # closer at every stage
    # ε_S at stage 1 (x = 0.05): b = (0.2 − 1.95) − 0.05 = −1.8 → ε_S = 1.8
    assert sol.eps_s[0] == pytest.approx(1.8, abs=1e-3)
    assert np.all(sol.eps_h <= 1e-6)


def test_unicycle_facing_the_goal_drives_straight(uni_solver):
    uni_solver.reset()
    sol = uni_solver.solve(make_input([0.0, 0.0, 0.0], soft=[GOAL]))
    assert sol.ok
    # θ = 0 toward (2, 0): v = 0.5, ω = 0 → X_N = (0.5, 0, 0)
    assert sol.X[-1] == pytest.approx([0.5, 0.0, 0.0], abs=1e-3)
    assert sol.U[:, 0] == pytest.approx(np.full(N, 0.5), abs=1e-3)


def test_unicycle_facing_away_backs_toward_goal(uni_solver):
    uni_solver.reset()
    sol = uni_solver.solve(make_input([0.0, 0.0, math.pi], soft=[GOAL]))
    assert sol.ok
    # θ = π (facing −x): reversing at v = −0.5 is the fastest way → X_N = (0.5, 0, π)
    assert sol.X[-1, :2] == pytest.approx([0.5, 0.0], abs=1e-3)
    assert np.all(np.abs(sol.U) <= 0.5 + 1e-6)


def test_hard_avoid_slot_is_never_violated(solver):
    sol = solver.solve(make_input([0.0, 0.0], hard=[POLE], soft=[GOAL]))
    assert sol.ok
    assert_finite(sol)
    d = np.linalg.norm(sol.X[1:] - np.array(POLE[0]), axis=1)
    # radius + γ − 1e-4 = 0.4 + 0.01 − 0.0001 = 0.4099 at every stage k = 1..N
    assert np.all(d >= 0.4099)
    assert np.all(sol.eps_h <= 1e-6)
    # the detour is real: the planned end point leaves the line y = 0 (it is at x = 0.5, and the
    # circle of radius 0.41 about (0.8, 0.05) reaches down to y = 0.05 − √(0.41² − 0.3²) = −0.229)
    assert sol.X[-1, 1] < -0.2


def test_input_bounds_respected(solver):
    sol = solver.solve(make_input([0.0, 0.0], hard=[POLE], soft=[GOAL]))
    assert np.all(np.abs(sol.U) <= 0.5 + 1e-6)
    # with a goal on the diagonal both axes saturate
    solver.reset()
    diag = ((2.0, 2.0), 0.05, 0.2, 1.0)
    sol = solver.solve(make_input([0.0, 0.0], soft=[diag]))
    assert np.all(np.abs(sol.U) <= 0.5 + 1e-6)
    assert sol.X[-1] == pytest.approx([0.5, 0.5], abs=1e-3)


def test_arena_position_bounds_respected(solver):
    # the goal is beyond x = 0.3: the plan stops at the wall and holds there
    sol = solver.solve(make_input([0.0, 0.0], soft=[GOAL], hi=(0.3, FAR)))
    assert sol.ok
    assert np.all(sol.X[1:, 0] <= 0.3 + 1e-6)
    assert sol.X[-1, 0] == pytest.approx(0.3, abs=1e-3)


def test_arena_bound_does_not_apply_to_the_initial_state(solver):
    # eq. 16 bounds stages k = 1..N only: x0 = −0.2 lies outside lo = −0.17, and x1 ≥ −0.17 is
    # reachable in one step (0.03 m < 0.5 m/s · 0.1 s = 0.05 m), so the problem stays feasible
    sol = solver.solve(make_input([-0.2, 0.0], soft=[GOAL], lo=(-0.17, -FAR)))
    assert sol.ok
    assert sol.X[0, 0] == pytest.approx(-0.2, abs=1e-8)
    assert np.all(sol.X[1:, 0] >= -0.17 - 1e-6)


def test_inactive_slots_do_not_constrain(solver):
    # an avoid disc of 0.4 m sitting on the straight path, but with γ = INACTIVE at every stage
    blocker = ((0.3, 0.0), INACTIVE, 0.4, -1.0)
    free = solver.solve(make_input([0.0, 0.0], soft=[GOAL]))
    solver.reset()
    blocked = solver.solve(make_input([0.0, 0.0], hard=[blocker], soft=[GOAL]))
    assert free.ok and blocked.ok
    assert np.max(np.abs(blocked.X - free.X)) < 1e-4
    assert blocked.X[-1] == pytest.approx([0.5, 0.0], abs=1e-3)  # straight through the disc


def test_inactive_soft_slot_does_not_pull(solver):
    # a second soft goal at (−2, 0) that is INACTIVE does not change the straight run to +x
    other = ((-2.0, 0.0), INACTIVE, 0.2, 1.0)
    sol = solver.solve(make_input([0.0, 0.0], soft=[GOAL, other]))
    assert sol.ok
    assert sol.X[-1] == pytest.approx([0.5, 0.0], abs=1e-3)


def test_only_active_stages_of_a_slot_constrain(solver):
    # the pole constrains stages 6..10 only (γ INACTIVE for stages 1..5): the robot may be
    # anywhere early, but from stage 6 it must be ≥ 0.41 m from the centre
    hard = slots([POLE])
    hard.gamma[0, :5] = INACTIVE
    inp = NmpcInput(
        np.zeros(2), np.zeros(2), hard, slots([GOAL]), np.full((N, 2), -FAR), np.full((N, 2), FAR)
    )
    sol = solver.solve(inp)
    assert sol.ok
    d = np.linalg.norm(sol.X[6:] - np.array(POLE[0]), axis=1)
    assert np.all(d >= 0.4099)


def test_warm_start_needs_no_more_iterations(solver):
    inp = make_input([0.0, 0.0], hard=[POLE], soft=[GOAL])
    first = solver.solve(inp)
    second = solver.solve(inp)
    assert first.ok and second.ok
    assert second.iterations <= first.iterations
    # the first was refined by the NLP solver; the second, one RTI step from the shifted plan
    # that leans on no more soft slack than the NLP confirmed (rti_soft_confirm), is within 1 cm
    assert second.X[1:] == pytest.approx(first.X[1:], abs=1e-2)


def test_reset_forgets_the_warm_start(solver):
    inp = make_input([0.0, 0.0], hard=[POLE], soft=[GOAL])
    cold = solver.solve(inp)
    solver.solve(inp)
    solver.reset()
    again = solver.solve(inp)  # cold again: same path, same iteration count
    assert again.ok
    assert again.iterations == cold.iterations
    assert np.max(np.abs(again.X - cold.X)) < 1e-6


def test_conflicting_hard_slots_relax_with_finite_slack(solver):
    # two hard reach discs 6 m apart cannot both hold: ε_H takes the violation, nothing is NaN
    hard = [((0.0, 3.0), 0.05, 0.2, 1.0), ((0.0, -3.0), 0.05, 0.2, 1.0)]
    sol = solver.solve(make_input([0.0, 0.0], hard=hard))
    assert_finite(sol)
    assert math.isfinite(sol.cost)
    # at stage 1 (|y| ≤ 0.05) each disc misses by ≥ 3 − 0.05 − 0.2 − 0.05 = 2.7 on one side
    assert sol.eps_h.max() >= 2.7


_NAN_SOLVE = """
import math, numpy as np
from stlfleet.planner.dynamics import SingleIntegrator
from stlfleet.planner.nmpc import NmpcConfig, NmpcInput, NmpcSolver, Slots
N = 10
soft = Slots.empty(1, N)
soft.centers[0] = (2.0, 0.0)
soft.gamma[0] = 0.05
soft.radius[0] = 0.2
soft.sign[0] = 1.0
s = NmpcSolver(SingleIntegrator(), NmpcConfig(horizon=N, n_hard=2, n_soft=2))
inp = NmpcInput(np.array([math.nan, 0.0]), np.zeros(2), Slots.empty(0, N), soft,
                np.full((N, 2), -10.0), np.full((N, 2), 10.0))
sol = s.solve(inp)
finite = all(np.all(np.isfinite(a)) for a in (sol.X, sol.U, sol.eps_h, sol.eps_s))
print(sol.ok, finite)
"""


def test_nan_state_fails_fast_without_nan():
    # run in a child process: a hang inside IPOPT cannot be interrupted from Python
    try:
        out = subprocess.run(
            [sys.executable, "-c", _NAN_SOLVE],
            capture_output=True,
            text=True,
            timeout=8,
            check=False,
            cwd=Path(__file__).resolve().parents[2],
        )
    except subprocess.TimeoutExpired:
        pytest.fail("NmpcSolver.solve did not return within 8 s for a NaN state")
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["False", "True"]


def test_iteration_limit_gives_ok_false_and_reset_recovers():
    capped = NmpcSolver(SingleIntegrator(), NmpcConfig(horizon=N, n_hard=2, n_soft=2, max_iter=1))
    inp = make_input([0.0, 0.0], hard=[POLE], soft=[GOAL])
    sol = capped.solve(inp)
    assert not sol.ok
    assert "Maximum_Iterations" in sol.status
    assert_finite(sol)
    capped.reset()
    sol = capped.solve(inp)
    assert not sol.ok
    assert_finite(sol)


def test_unknown_solver_name_is_rejected():
    # rejected when the problem is built (at construction or, if built lazily, at first solve)
    with pytest.raises(ValueError, match="unknown NMPC solver 'snopt'"):
        bad = NmpcSolver(
            SingleIntegrator(), NmpcConfig(horizon=N, n_hard=2, n_soft=2, solver="snopt")
        )
        bad.solve(make_input([0.0, 0.0], soft=[GOAL]))


def test_warm_start_passes_constraint_multipliers(solver, monkeypatch):
    seen: list[set[str]] = []
    real_variant = solver.variant

    class Spy:
        def __init__(self, f):
            self.f = f

        def __call__(self, **kw):
            seen.append(set(kw))
            return self.f(**kw)

        def stats(self):
            return self.f.stats()

    def variant(*args, **kw):
        v = real_variant(*args, **kw)
        return dataclasses.replace(v, solver=Spy(v.solver))

    monkeypatch.setattr(solver, "variant", variant)
    inp = make_input([0.0, 0.0], hard=[POLE], soft=[GOAL])
    assert solver.solve(inp).ok
    first = len(seen)
    assert solver.solve(inp).ok  # same problem size: multipliers of both kinds fit
    assert seen[first:]  # every solver call of the second step is warm, RTI's and the NLP's
    assert all({"lam_x0", "lam_g0"} <= kw for kw in seen[first:])


def test_warm_start_follows_a_heading_that_wrapped_at_pi(uni_solver):
    # heading just below +π and turning left: the next measured heading is wrapped to just above
    # −π. The shifted guess is moved onto that branch, so no 2π defect is left at stage 1.
    uni_solver.reset()
    goal = ((-2.0, -0.6), 0.05, 0.2, 1.0)  # ahead and to the left: it turns through ±π
    x = np.array([0.0, 0.0, math.pi - 0.02])
    first = uni_solver.solve(make_input(x, soft=[goal]))
    assert first.ok and first.U[0][1] > 0  # turning left, across +π
    x1 = first.X[1].copy()
    x1[2] = math.atan2(math.sin(x1[2]), math.cos(x1[2]))  # as motion capture reports it
    assert x1[2] < 0
    warm = uni_solver._shifted_warm(make_input(x1, soft=[goal]))
    assert warm is not None
    headings = warm[0][2 :: uni_solver._stride]
    assert np.all(np.abs(np.diff(headings)) < 0.2)  # one branch from stage 0 on
    second = uni_solver.solve(make_input(x1, soft=[goal]))
    assert second.ok
    assert second.iterations <= first.iterations
    uni_solver.reset()


def test_variable_bounds_per_stage(uni_solver):
    # stage-wise layout z_k = (x, y, θ, v_prev, ω_prev, ε_H, ε_S), v_k = (v, ω, ε_H, ε_S)
    lo = np.column_stack([np.linspace(0.1, 0.4, N), np.full(N, 0.2)])
    hi = lo + 3.0
    inp = NmpcInput(np.zeros(3), np.zeros(2), slots(()), slots(()), lo, hi)
    lb, ub = uni_solver._bounds(inp)
    s = uni_solver._stride
    for k in range(1, N + 1):
        assert lb[k * s : k * s + 2] == pytest.approx(lo[k - 1])
        assert ub[k * s : k * s + 2] == pytest.approx(hi[k - 1])
        assert lb[k * s + 3 : k * s + 5] == pytest.approx([-0.5, -0.5])  # u_{k-1} box
        assert lb[k * s + 5 : k * s + 7] == pytest.approx([0.0, 0.0])  # slacks ≥ 0
    assert np.all(np.isinf(lb[:3])) and np.all(np.isinf(ub[:3]))  # x0 is fixed by equality
    assert ub[7:9] == pytest.approx([0.5, 0.5])  # u_0
    # a second call with other bounds does not leak into the first result
    lb2, _ = uni_solver._bounds(make_input([0.0, 0.0, 0.0], lo=(-1, -1), hi=(1, 1)))
    assert lb[s : s + 2] == pytest.approx(lo[0]) and lb2[s : s + 2] == pytest.approx([-1, -1])


def test_slot_capacities_grow_by_half_and_a_third_beyond_16():
    sizes = [NmpcSolver.bucket(n, 100) for n in (0, 1, 3, 5, 9, 13, 16, 17, 25, 33, 49, 65)]
    assert sizes == [0, 2, 4, 8, 12, 16, 16, 24, 32, 48, 64, 96]
    assert NmpcSolver.bucket(17, 18) == 18  # never past the configured room
    with pytest.raises(ValueError):
        NmpcSolver.bucket(19, 18)


def test_a_full_soft_room_solves_in_one_instance_per_hard_size_and_to_the_same_plan():
    """``soft_room = "full"``: every step is solved with room for all soft slots, so one
    instance per hard capacity serves inputs with 0, 1 or 3 soft slots alike (P3 has one soft
    row per stage); the inactive soft slots change the plan by no more than solver tolerance."""
    fit = NmpcSolver(Unicycle(), NmpcConfig(horizon=N, n_hard=2, n_soft=6))
    full = NmpcSolver(Unicycle(), NmpcConfig(horizon=N, n_hard=2, n_soft=6, soft_room="full"))
    goals = [GOAL, ((2.0, 0.5), 0.05, 0.2, 1.0), ((2.0, -0.5), 0.05, 0.2, 1.0)]
    for n in (1, 0, 3):
        inp = NmpcInput(
            np.array([0.0, 0.0, 0.1]),
            np.zeros(2),
            slots([POLE]),
            slots(goals[:n], n=n),
            np.tile([-FAR, -FAR], (N, 1)),
            np.tile([FAR, FAR], (N, 1)),
        )
        assert fit.capacity(inp) == (2, NmpcSolver.bucket(n, 6))
        assert full.capacity(inp) == (2, 6)
        fit.reset(), full.reset()
        a, b = fit.solve(inp), full.solve(inp)
        assert a.ok and b.ok, (a.status, b.status)
        assert np.max(np.abs(a.U - b.U)) < 1e-3, (n, a.U[0], b.U[0])
    assert {k[1:] for k in full.built_sizes()} == {(2, 6)}
    assert {k[1:] for k in fit.built_sizes()} == {(2, 2), (2, 0), (2, 4)}
    with pytest.raises(ValueError, match="soft_room"):
        NmpcSolver(Unicycle(), NmpcConfig(soft_room="all"))
