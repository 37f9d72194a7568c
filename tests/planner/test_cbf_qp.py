"""The CBF-QP P2 of Lemma 2 (eq. 18): the smooth-min combination of CBF terms and the minimal-norm
input meeting ∂b/∂x (f + g u) + ∂b/∂t ≥ −κ b inside the input box."""

from __future__ import annotations

import math

import numpy as np
import pytest

from stlfleet.planner.cbf_qp import CbfTerm, combine, solve_cbf_qp

LIM = (0.5, 0.5)
F0 = np.zeros(2)
G_SI = np.eye(2)  # single integrator: f = 0, g = I


def test_combine_two_terms_by_hand():
    # η = 1, b1 = 0, b2 = ln 3: Σ exp(−η b) = 1 + 1/3 = 4/3 → b_F = −ln(4/3) = −0.2876821;
    # softmax weights 1 / (4/3) = 3/4 and (1/3) / (4/3) = 1/4
    t1 = CbfTerm(0.0, np.array([1.0, 0.0]), dbdt=0.4)
    t2 = CbfTerm(math.log(3.0), np.array([0.0, 2.0]), dbdt=-0.8)
    bf = combine([t1, t2], eta=1.0)
    assert bf.value == pytest.approx(-0.2876821, abs=1e-7)
    # ∇b_F = 3/4 (1, 0) + 1/4 (0, 2) = (0.75, 0.5); ∂b_F/∂t = 3/4 · 0.4 + 1/4 · (−0.8) = 0.1
    assert bf.grad_x == pytest.approx([0.75, 0.5])
    assert bf.dbdt == pytest.approx(0.1)


def test_combine_equal_terms_and_large_values_are_stable():
    # two equal terms b = 2, η = 10: b_F = 2 − ln 2 / 10 = 1.9306853
    t = CbfTerm(2.0, np.array([1.0, 1.0]))
    bf = combine([t, t], eta=10.0)
    assert bf.value == pytest.approx(1.9306853, abs=1e-7)
    assert bf.grad_x == pytest.approx([1.0, 1.0])
    # b = 500 and 501 with η = 10 would overflow exp(−η b) without the shift by the minimum:
    # b_F = 500 − ln(1 + e^−10)/10 = 500 − 4.54e−6
    bf = combine([CbfTerm(500.0, np.ones(2)), CbfTerm(501.0, np.ones(2))], eta=10.0)
    assert bf.value == pytest.approx(500.0 - 4.53989e-6, abs=1e-9)


def test_combine_single_term_is_the_term():
    t = CbfTerm(0.7, np.array([0.3, -0.4]), dbdt=0.2)
    bf = combine([t], eta=10.0)
    assert (bf.value, bf.dbdt) == pytest.approx((0.7, 0.2))
    assert bf.grad_x == pytest.approx([0.3, -0.4])


def test_no_terms_gives_zero_input():
    r = solve_cbf_qp([], F0, G_SI, LIM)
    assert r.feasible
    assert r.u == pytest.approx([0.0, 0.0])
    assert r.b == math.inf


def test_inactive_constraint_gives_zero_input():
    # wall term b = x − 0 = 1.0 with ∇b = (1, 0): c = −κ b − ∇b·f − ∂b/∂t = −1 ≤ 0 → u = 0
    r = solve_cbf_qp([CbfTerm(1.0, np.array([1.0, 0.0]))], F0, G_SI, LIM)
    assert r.feasible
    assert r.u == pytest.approx([0.0, 0.0])
    assert r.b == pytest.approx(1.0)


def test_active_wall_gives_minimal_norm_input():
    # b = −0.2 (0.2 m past the wall), ∇b = (1, 0), κ = 1: need a·u ≥ c with a = ∇b g = (1, 0),
    # c = 0.2 → the minimal-norm u is (0.2, 0)
    r = solve_cbf_qp([CbfTerm(-0.2, np.array([1.0, 0.0]))], F0, G_SI, LIM)
    assert r.feasible
    assert r.u == pytest.approx([0.2, 0.0], abs=1e-9)


def test_active_oblique_constraint_by_hand():
    # ∇b = (0.6, 0.8) (unit), b = −0.3: u = λ a with λ ‖a‖² = 0.3 → λ = 0.3 → u = (0.18, 0.24)
    r = solve_cbf_qp([CbfTerm(-0.3, np.array([0.6, 0.8]))], F0, G_SI, LIM)
    assert r.feasible
    assert r.u == pytest.approx([0.18, 0.24], abs=1e-9)
    # κ = 2 doubles c to 0.6: u = 0.6 · (0.6, 0.8) = (0.36, 0.48), still inside the box
    r = solve_cbf_qp([CbfTerm(-0.3, np.array([0.6, 0.8]))], F0, G_SI, LIM, kappa=2.0)
    assert r.u == pytest.approx([0.36, 0.48], abs=1e-9)


def test_active_constraint_with_one_input_saturated():
    # ∇b = (0.6, 0.8), b = −0.65 → c = 0.65. λa would give uy = 0.8 λ > 0.5, so uy = 0.5 and
    # 0.6 ux + 0.8 · 0.5 = 0.65 → ux = 0.41667 (= 0.6 λ with λ = 0.69444 ≥ 0.625 = 0.5/0.8)
    r = solve_cbf_qp([CbfTerm(-0.65, np.array([0.6, 0.8]))], F0, G_SI, LIM)
    assert r.feasible
    assert r.u == pytest.approx([0.4166667, 0.5], abs=1e-6)


def test_time_derivative_and_drift_enter_the_constraint():
    # b = 0.1 but γ rises: ∂b/∂t = −0.3; drift f = (−0.1, 0) pushes into the wall:
    # c = −0.1 − (1, 0)·(−0.1, 0) − (−0.3) = −0.1 + 0.1 + 0.3 = 0.3 → u = (0.3, 0)
    term = CbfTerm(0.1, np.array([1.0, 0.0]), dbdt=-0.3)
    r = solve_cbf_qp([term], np.array([-0.1, 0.0]), G_SI, LIM)
    assert r.feasible
    assert r.u == pytest.approx([0.3, 0.0], abs=1e-9)


def test_infeasible_when_the_box_cannot_meet_the_constraint():
    # b = −1, ∇b = (1, 0): c = 1 > max a·u = 0.5 → infeasible; best effort u = (0.5, 0)
    r = solve_cbf_qp([CbfTerm(-1.0, np.array([1.0, 0.0]))], F0, G_SI, LIM)
    assert not r.feasible
    assert r.u == pytest.approx([0.5, 0.0])
    assert np.all(np.isfinite(r.u))


def test_zero_gradient_cancels_drift():
    # ∂b/∂x = 0: ū = −gᵀ(ggᵀ)⁻¹ f; g = I, f = (0.1, −0.2) → ū = (−0.1, 0.2)
    r = solve_cbf_qp([CbfTerm(-1.0, np.zeros(2))], np.array([0.1, -0.2]), G_SI, LIM)
    assert r.feasible
    assert r.u == pytest.approx([-0.1, 0.2], abs=1e-9)
    # the same with no drift is u = 0
    r = solve_cbf_qp([CbfTerm(-1.0, np.zeros(2))], F0, G_SI, LIM)
    assert r.u == pytest.approx([0.0, 0.0])


def test_two_walls_push_in_both_axes():
    # b1 = −0.1 on x, b2 = −0.1 on y with η = 10: equal weights 1/2, b_F = −0.1 − ln 2/10 =
    # −0.1693147; ∇b_F = (0.5, 0.5); c = 0.1693147; u = λ (0.5, 0.5) with λ · 0.5 = c →
    # u = (0.1693147, 0.1693147)
    terms = [CbfTerm(-0.1, np.array([1.0, 0.0])), CbfTerm(-0.1, np.array([0.0, 1.0]))]
    r = solve_cbf_qp(terms, F0, G_SI, LIM)
    assert r.b == pytest.approx(-0.1693147, abs=1e-7)
    assert r.u == pytest.approx([0.1693147, 0.1693147], abs=1e-6)


def test_unicycle_uses_only_the_speed():
    # unicycle at θ = 0: g = [[1, 0], [0, 0], [0, 1]], f = 0. ∇b = (0.6, 0.8, 0), b = −0.12:
    # a = ∇b g = (0.6, 0); c = 0.12 → u = (0.12 / 0.6, 0) = (0.2, 0); ω unused
    g = np.array([[1.0, 0.0], [0.0, 0.0], [0.0, 1.0]])
    r = solve_cbf_qp([CbfTerm(-0.12, np.array([0.6, 0.8, 0.0]))], np.zeros(3), g, LIM)
    assert r.feasible
    assert r.u == pytest.approx([0.2, 0.0], abs=1e-9)


def test_unicycle_sideways_constraint_is_infeasible():
    # at θ = 0 a wall term along y (∇b = (0, 1, 0)) cannot be acted on: a = (0, 0) → infeasible
    g = np.array([[1.0, 0.0], [0.0, 0.0], [0.0, 1.0]])
    r = solve_cbf_qp([CbfTerm(-0.1, np.array([0.0, 1.0, 0.0]))], np.zeros(3), g, LIM)
    assert not r.feasible
    assert r.u == pytest.approx([0.0, 0.0])


def test_constraint_at_the_box_limit_gives_a_finite_input():
    # b = −(0.5 + 5e−13), ∇b = (1, 0): c = 0.5 + 5e−13 ≈ the box limit a·best = 0.5
    r = solve_cbf_qp([CbfTerm(-(0.5 + 5e-13), np.array([1.0, 0.0]))], F0, G_SI, LIM)
    assert np.all(np.isfinite(r.u))
    assert r.u == pytest.approx([0.5, 0.0])


@pytest.mark.timeout(1, method="signal")
def test_constraint_at_the_box_limit_terminates():
    # ∇b = (1, 1), b = −(1 + 5e−13): c = 1 + 5e−13, a·best = 0.5 + 0.5 = 1.0
    r = solve_cbf_qp([CbfTerm(-(1.0 + 5e-13), np.array([1.0, 1.0]))], F0, G_SI, LIM)
    assert r.u == pytest.approx([0.5, 0.5])
