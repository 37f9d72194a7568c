"""The real-time-iteration variant of P3 (``NmpcConfig.rti``): one SQP step with hpipm from the
shifted plan, the guard that refines with the NLP solver when the step leaves a constraint
violation above ``rti_guard``, and the fallback chain when the step fails."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from stlfleet.planner.dynamics import SingleIntegrator, Unicycle
from stlfleet.planner.nmpc import NmpcConfig, NmpcSolver
from tests.planner.test_nmpc import GOAL, POLE, N, assert_finite, make_input

RTI = NmpcConfig(horizon=N, n_hard=2, n_soft=2, rti=True, rti_soft_guard=np.inf)


def closed_loop(solver: NmpcSolver, x0, steps: int, **kw):
    x, sols = np.asarray(x0, float), []
    for _ in range(steps):
        sol = solver.solve(make_input(x, **kw))
        sols.append(sol)
        x = solver.dynamics.step(x, sol.U[0], solver.config.dt)
    return x, sols


def test_rti_steps_take_one_qp_and_keep_the_hard_slot():
    s = NmpcSolver(Unicycle(), dataclasses.replace(RTI, rti_guard=np.inf))
    _, sols = closed_loop(s, [0.0, 0.0, 0.3], 20, hard=[POLE], soft=[GOAL], nu=2)
    assert all(sol.ok for sol in sols)
    assert all(sol.status == "rti" for sol in sols)
    assert all(sol.iterations <= 1 for sol in sols)
    for sol in sols:
        assert_finite(sol)
        d = np.linalg.norm(sol.X[1:, :2] - np.array(POLE[0]), axis=1)
        assert np.all(d >= 0.41 - 1e-4)  # radius + γ, within the guard tolerance


def test_rti_matches_the_converged_plan_after_a_few_steps():
    """Warm-started RTI tracks the NLP's solution: from the same start the two closed loops end
    within a centimetre of each other."""
    fat = NmpcSolver(Unicycle(), NmpcConfig(horizon=N, n_hard=2, n_soft=2))
    rti = NmpcSolver(Unicycle(), dataclasses.replace(RTI, rti_guard=np.inf))
    xa, _ = closed_loop(fat, [0.0, -0.3, 0.0], 15, hard=[POLE], soft=[GOAL], nu=2)
    xb, _ = closed_loop(rti, [0.0, -0.3, 0.0], 15, hard=[POLE], soft=[GOAL], nu=2)
    assert np.linalg.norm(xa[:2] - xb[:2]) < 0.01


def test_rti_violation_within_the_guard():
    s = NmpcSolver(SingleIntegrator(), RTI)
    x = np.zeros(2)
    for _ in range(10):
        inp = make_input(x, hard=[POLE], soft=[GOAL])
        sol = s.solve(inp)
        assert sol.ok
        var = s.variant(2, 2, solver="rti")
        lbw, ubw = s._bounds(inp)
        w = s._warm[0]  # the accepted solution, whichever solver made it
        p = s._param_vector(inp, var)
        assert s.violation(var, w, p, lbw, ubw) <= RTI.rti_guard + 1e-9
        x = s.dynamics.step(x, sol.U[0], 0.1)


def test_guard_refines_with_the_nlp_solver():
    # a cold start far from the solution: the single QP step leaves dynamics defects (unicycle)
    s = NmpcSolver(Unicycle(), dataclasses.replace(RTI, rti_guard=0.0))
    sol = s.solve(make_input([0.0, 0.0, np.pi], hard=[POLE], soft=[GOAL]))
    assert sol.ok
    assert "after rti violation" in sol.status
    assert sol.iterations > 1  # fatrop's iterations
    assert_finite(sol)


def test_failed_rti_step_falls_back_to_the_nlp_solver(monkeypatch):
    s = NmpcSolver(SingleIntegrator(), RTI)
    real = s.variant

    class Broken:
        def __call__(self, **kw):
            raise RuntimeError("hpipm blew up")

        def stats(self):
            return {}

    def variant(n_hard, n_soft, solver=None):
        v = real(n_hard, n_soft, solver)
        return dataclasses.replace(v, solver=Broken()) if solver == "rti" else v

    monkeypatch.setattr(s, "variant", variant)
    sol = s.solve(make_input([0.0, 0.0], hard=[POLE], soft=[GOAL]))
    assert sol.ok
    assert "after rti violation inf" in sol.status
    assert_finite(sol)


def test_failed_rti_and_nlp_reach_the_retry_solver(monkeypatch):
    s = NmpcSolver(SingleIntegrator(), dataclasses.replace(RTI, max_iter=1))
    real = s.variant

    class Broken:
        def __call__(self, **kw):
            raise RuntimeError("hpipm blew up")

        def stats(self):
            return {}

    def variant(n_hard, n_soft, solver=None):
        v = real(n_hard, n_soft, solver)
        return dataclasses.replace(v, solver=Broken()) if solver == "rti" else v

    monkeypatch.setattr(s, "variant", variant)
    sol = s.solve(make_input([0.0, 0.0], hard=[POLE], soft=[GOAL]))
    # fatrop capped at one iteration fails, ipopt (retry_solver, same cap) fails too: ok False,
    # nothing NaN, and the status names the whole chain
    assert not sol.ok
    assert "rti violation" in sol.status
    assert_finite(sol)


def turn_around(s: NmpcSolver):
    """A plan to (2, 0), then the goal jumps to (0, 2): the QP linearised about the straight
    plan leaves dynamics defects when the new plan turns."""
    s.solve(make_input([0.0, 0.0, 0.0], soft=[GOAL]))
    inp = make_input([0.0, 0.0, 0.0], soft=[((0.0, 2.0), 0.05, 0.2, 1.0)])
    return inp, s.solve(inp)


def violation_of(s: NmpcSolver, inp) -> float:
    var = s.variant(2, 2, solver="rti")
    lbw, ubw = s._bounds(inp)
    return s.violation(var, s._warm[0], s._param_vector(inp, var), lbw, ubw)


def test_extra_sqp_steps_come_before_the_nlp_solver():
    one = NmpcSolver(Unicycle(), dataclasses.replace(RTI, rti_guard=np.inf))
    inp, first = turn_around(one)
    v1 = violation_of(one, inp)
    assert v1 > 1e-2 and first.iterations == 1
    # further SQP steps converge only on accurate QPs: hpipm's speed mode checks its residuals,
    # speed_abs (the default, for the single step) does not
    more = NmpcSolver(
        Unicycle(),
        dataclasses.replace(RTI, rti_guard=1e-4, rti_extra_steps=6, hpipm_mode="speed"),
    )
    inp, sol = turn_around(more)
    assert sol.ok
    assert sol.status == "rti"  # accepted without the NLP solver
    assert 2 <= sol.iterations <= 7
    assert violation_of(more, inp) <= 1e-4


def test_the_guard_catches_a_large_rti_violation():
    s = NmpcSolver(Unicycle(), RTI)
    inp, sol = turn_around(s)
    assert sol.ok
    assert "after rti violation" in sol.status
    assert violation_of(s, inp) <= 1e-4


def test_an_rti_plan_that_needs_hard_slack_is_refined():
    # two hard reach discs 6 m apart cannot both hold: the QP's plan uses ε_H, so the NLP
    # solver checks it (and, here, needs the slack too)
    hard = [((0.0, 3.0), 0.05, 0.2, 1.0), ((0.0, -3.0), 0.05, 0.2, 1.0)]
    s = NmpcSolver(SingleIntegrator(), RTI)
    sol = s.solve(make_input([0.0, 0.0], hard=hard))
    assert "ε_H" in sol.status and "after rti" in sol.status
    assert_finite(sol)
    assert sol.eps_h.max() >= 2.7


def test_an_rti_plan_leaning_on_soft_slack_is_refined_when_asked():
    """``rti_soft_guard``: an RTI point whose soft slack ε_S exceeds it goes to the NLP solver
    (the goal at (2, 0) is out of reach within the horizon, so the plan needs ε_S > 0); with the
    guard off the same point is accepted as it is."""
    x0 = [0.0, 0.0, 0.0]
    off = NmpcSolver(Unicycle(), RTI)
    for _ in range(3):
        sol = off.solve(make_input(x0, soft=[GOAL]))
    assert sol.status == "rti" and sol.eps_s.max() > 0.05
    on = NmpcSolver(Unicycle(), dataclasses.replace(RTI, rti_soft_guard=0.05, rti_soft_confirm=0))
    for _ in range(3):
        sol = on.solve(make_input(x0, soft=[GOAL]))
    assert sol.ok and "after rti violation" in sol.status and "ε_S" in sol.status
    assert sol.iterations > 1
    assert_finite(sol)


def test_soft_slack_the_nlp_confirmed_is_accepted_for_a_few_solves():
    """``rti_soft_confirm``: once the NLP solver, refining, also needed the slack (the goal is
    out of reach within the horizon), an RTI point within ``rti_soft_guard`` of that slack is
    accepted for the next 3 solves; the 4th is refined again, and a reset forgets it."""
    x0 = [0.0, 0.0, 0.0]
    cfg = dataclasses.replace(RTI, rti_soft_guard=0.05, rti_soft_confirm=3)
    s = NmpcSolver(Unicycle(), cfg)
    sols = [s.solve(make_input(x0, soft=[GOAL])) for _ in range(9)]
    assert all(sol.ok for sol in sols)
    refined = ["after rti" in sol.status for sol in sols]
    assert refined == [True, False, False, False, True, False, False, False, True], refined
    assert min(sol.eps_s.max() for sol in sols) > 0.05  # every one of them needs the slack
    s.reset()
    assert "after rti" in s.solve(make_input(x0, soft=[GOAL])).status


def test_an_rti_point_meets_its_soft_rows_by_raising_the_soft_slack():
    """A soft-CBF row that one QP leaves short is met by raising ε_S (in z_k and in v_{k−1}),
    which changes no other row: the dynamics rows, the hard rows and the bounds are as before."""
    s = NmpcSolver(Unicycle(), dataclasses.replace(RTI, rti_guard=np.inf))
    inp, sol = turn_around(s)
    var = s.variant(2, 2, solver="rti")
    p = s._param_vector(inp, var)
    lbw, ubw = s._bounds(inp)
    w = s._warm[0]
    g = np.asarray(var.g(w, p)).reshape(-1)
    assert g[var.soft_rows].min() >= -1e-12  # the accepted point meets them
    short = w.copy()  # take 0.3 of slack away where the row has less than that to spare
    cut = np.minimum(0.3, w[var.soft_w[0]])
    short[var.soft_w[0]] -= cut
    short[var.soft_w[1]] -= cut
    g_short = np.asarray(var.g(short, p)).reshape(-1)
    assert g_short[var.soft_rows].min() < -0.05
    step = (True, short, {}, dataclasses.replace(sol, eps_s=s._split(short)[3]))
    (_, fixed, _, out), viol = s._rti_point(var, step, p, lbw, ubw)
    g_fixed = np.asarray(var.g(fixed, p)).reshape(-1)
    assert g_fixed[var.soft_rows].min() >= -1e-12
    others = np.ones(g.size, bool)
    others[var.soft_rows] = False
    np.testing.assert_allclose(g_fixed[others], g_short[others], atol=1e-12)
    np.testing.assert_allclose(out.eps_s, s._split(fixed)[3])
    assert viol == s.violation(var, fixed, p, lbw, ubw)
    # what is left is the violation of the other rows (this plan's dynamics defects)
    rows = np.maximum(var.lbg - g_short, g_short - var.ubg)[others]
    box = np.maximum(lbw - short, short - ubw)
    assert viol == pytest.approx(max(rows.max(), box.max(), 0.0), abs=1e-12)


def test_the_warm_start_moves_on_by_the_stages_that_passed():
    """A real-time agent that skipped a step plans 2Δt after its last plan: the warm start is
    that plan moved on two stages, not one (``NmpcInput.t0``); without start times, one."""
    s = NmpcSolver(Unicycle(), dataclasses.replace(RTI, rti_guard=np.inf))
    inp0 = dataclasses.replace(make_input([0.0, 0.0, 0.3], soft=[GOAL]), t0=5.0)
    s.solve(inp0)
    w = s._warm[0]
    stride, nx = s._stride, s.dynamics.nx
    x_of = lambda v, k: v[k * stride : k * stride + nx]  # noqa: E731
    later = dataclasses.replace(inp0, x0=x_of(w, 2), t0=5.2)
    moved = s._shifted_warm(later)[0]
    for k in range(1, N - 2):
        np.testing.assert_allclose(x_of(moved, k), x_of(w, k + 2), atol=1e-12)
    once = s._shifted_warm(dataclasses.replace(later, t0=None))[0]
    for k in range(1, N - 1):
        np.testing.assert_allclose(x_of(once, k), x_of(w, k + 1), atol=1e-12)


def first_inputs(res_m: float, steps: int = 8) -> np.ndarray:
    """The first input of each step of an unguarded RTI closed loop whose QPs stop at ``res_m``."""
    s = NmpcSolver(Unicycle(), dataclasses.replace(RTI, rti_guard=np.inf, hpipm_res_m=res_m))
    _, sols = closed_loop(s, [0.0, -0.3, 0.0], steps, hard=[POLE], soft=[GOAL], nu=2)
    return np.array([sol.U[0] for sol in sols])


def test_hpipm_stops_at_the_complementarity_asked():
    """The QP tolerance reaches hpipm: stopping at 1e-5 instead of hpipm's own 1e-8 leaves the
    commands the same to within 1e-4, while stopping at 1e-1 (a few interior-point iterations)
    changes them by more than 1e-2."""
    exact = first_inputs(1e-8)
    assert np.abs(first_inputs(1e-5) - exact).max() < 1e-4
    assert np.abs(first_inputs(1e-1) - exact).max() > 1e-2


@pytest.mark.parametrize("setting", ["hpipm_res_m", "hpipm_mu0"])
def test_hpipm_settings_that_are_not_positive_are_refused(setting):
    with pytest.raises(ValueError, match=setting):
        NmpcSolver(Unicycle(), dataclasses.replace(RTI, **{setting: 0.0}))


def test_hpipm_gets_its_settings():
    s = NmpcSolver(Unicycle(), dataclasses.replace(RTI, hpipm_res_m=1e-6, hpipm_mu0=1e3))
    hpipm = s.variant(2, 2, solver="rti").opts["qpsol_options"]["hpipm"]
    assert (hpipm["res_m_max"], hpipm["mu0"]) == (1e-6, 1e3)


def test_a_soft_refine_put_off_runs_after_the_step_and_warm_starts_the_next():
    """``defer_refines`` (real time): the RTI point that only the soft guard rejects is returned
    as it is, without NLP iterations; ``refine_pending`` then refines it from that point to the
    plan the refinement inside the step gives, and the next solve of both is the same RTI step
    from that plan, within the slack the refinement confirmed."""
    x0 = [0.0, 0.0, 0.0]
    cfg = dataclasses.replace(RTI, rti_soft_guard=0.05, rti_soft_confirm=3)
    inside = NmpcSolver(Unicycle(), cfg)
    later = NmpcSolver(Unicycle(), cfg)
    later.defer_refines()
    a = inside.solve(make_input(x0, soft=[GOAL]))
    b = later.solve(make_input(x0, soft=[GOAL]))
    assert a.ok and "after rti" in a.status and a.iterations > 2  # the NLP ran in the step
    assert b.ok and b.status.startswith("rti (soft refine after the step") and b.iterations <= 2
    assert b.eps_s.max() > 0.05  # what the guard would not take without a refinement
    assert_finite(b)
    assert later.refine_waiting and later.deferred_refines == 0
    assert later.refine_pending()
    assert not later.refine_waiting and later.deferred_refines == 1
    assert not later.refine_pending()  # nothing left to run
    np.testing.assert_allclose(later._warm[0], inside._warm[0], atol=1e-8)
    a2 = inside.solve(make_input(x0, soft=[GOAL]))
    b2 = later.solve(make_input(x0, soft=[GOAL]))
    assert a2.status == b2.status == "rti"  # the confirmed slack: no refinement anywhere
    np.testing.assert_allclose(b2.X, a2.X, atol=1e-8)
    np.testing.assert_allclose(b2.U, a2.U, atol=1e-8)


def test_a_refine_for_hard_slack_is_never_put_off():
    """Only the soft guard's refinement waits: an RTI point that leans on hard slack (two hard
    reach discs 6 m apart) is refined inside the step even with ``defer_refines``."""
    hard = [((0.0, 3.0), 0.05, 0.2, 1.0), ((0.0, -3.0), 0.05, 0.2, 1.0)]
    s = NmpcSolver(SingleIntegrator(), RTI)
    s.defer_refines()
    sol = s.solve(make_input([0.0, 0.0], hard=hard))
    assert "ε_H" in sol.status and "after rti" in sol.status
    assert not s.refine_waiting


def test_a_soft_refine_not_run_before_the_next_solve_is_dropped():
    """A refinement left waiting when the next solve starts is dropped (that solve starts from
    the accepted RTI plan), and a reset forgets one, since it would start from the plan that the
    reset forgot."""
    x0 = [0.0, 0.0, 0.0]
    s = NmpcSolver(Unicycle(), dataclasses.replace(RTI, rti_soft_guard=0.05, rti_soft_confirm=3))
    s.defer_refines()
    first = s.solve(make_input(x0, soft=[GOAL]))
    assert s.refine_waiting
    second = s.solve(make_input(x0, soft=[GOAL]))
    assert s.dropped_refines == 1 and s.deferred_refines == 0
    assert first.ok and second.ok and second.iterations <= 2  # RTI again, from the RTI plan
    assert s.refine_waiting  # its slack was never confirmed: asked again
    s.reset()
    assert not s.refine_waiting and not s.refine_pending()


def test_after_a_few_soft_refines_dropped_in_a_row_the_next_runs_in_the_step():
    """``rti_soft_defer``: a robot that never has time left after its step still gets the NLP's
    plan: with 2, the third solve in a row that needs a soft refinement runs it in the step;
    the refinement then confirms its slack for ``rti_soft_confirm`` solves, and the count
    starts again."""
    x0 = [0.0, 0.0, 0.0]
    cfg = dataclasses.replace(RTI, rti_soft_guard=0.05, rti_soft_confirm=2, rti_soft_defer=2)
    s = NmpcSolver(Unicycle(), cfg)
    s.defer_refines()
    sols = [s.solve(make_input(x0, soft=[GOAL])) for _ in range(6)]
    assert all(sol.ok for sol in sols)
    put_off = [sol.status.startswith("rti (soft refine after the step") for sol in sols]
    inside = ["after rti" in sol.status for sol in sols]
    assert put_off == [True, True, False, False, False, True], put_off
    assert inside == [False, False, True, False, False, False], inside
    assert s.dropped_refines == 2 and s.deferred_refines == 0
    assert s.refine_pending() and s.deferred_refines == 1


@pytest.mark.parametrize("value", [-1, 1.5, True])
def test_rti_soft_defer_must_be_a_count(value):
    with pytest.raises(ValueError, match="rti_soft_defer"):
        NmpcSolver(Unicycle(), dataclasses.replace(RTI, rti_soft_defer=value))
