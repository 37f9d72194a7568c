"""The CBF quadratic program P2 of Lemma 2 (eq. 18), the second fallback of the NMPC.

ū = argmin_{u ∈ U} uᵀu  s.t.  ∂b_F/∂x (f + g u) + ∂b_F/∂t ≥ −α_F(b_F),  α_F(b) = κ b,

and ū = −gᵀ(ggᵀ)⁻¹f where ∂b_F/∂x = 0. b_F is the smooth min (eq. 7) of the given CBF terms,
whose gradient is the softmax-weighted sum of theirs. One affine constraint and a box make the QP
small enough to solve exactly: the minimiser is u(λ) = clip(λ aᵀ, U) with λ ≥ 0 found by bisection
on the monotone a·u(λ).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class CbfTerm:
    """One b_k at the current state: value, ∂b_k/∂x (nx,) and ∂b_k/∂t."""

    value: float
    grad_x: np.ndarray
    dbdt: float = 0.0


@dataclass(frozen=True)
class QpResult:
    u: np.ndarray
    feasible: bool
    b: float


def combine(terms: Sequence[CbfTerm], eta: float) -> CbfTerm:
    """b_F = −(1/η) ln Σ exp(−η b_k) and its derivatives (softmax weights)."""
    vals = np.array([t.value for t in terms], dtype=float)
    m = vals.min()
    wts = np.exp(-eta * (vals - m))
    s = wts.sum()
    wts /= s
    value = m - np.log(s) / eta
    grad = sum(w * np.asarray(t.grad_x, float) for w, t in zip(wts, terms, strict=True))
    dbdt = float(sum(w * t.dbdt for w, t in zip(wts, terms, strict=True)))
    return CbfTerm(float(value), np.asarray(grad, float), dbdt)


def solve_cbf_qp(
    terms: Sequence[CbfTerm],
    f: np.ndarray,
    g: np.ndarray,
    u_max: Sequence[float],
    *,
    eta: float = 10.0,
    kappa: float = 1.0,
) -> QpResult:
    """Solve P2 for the conjunction of ``terms`` at a state with drift f (nx,) and g (nx, nu)."""
    lim = np.asarray(u_max, dtype=float)
    nu = lim.size
    if not terms:
        return QpResult(np.zeros(nu), True, np.inf)
    bf = combine(terms, eta)
    f, g = np.asarray(f, float), np.asarray(g, float)
    if np.allclose(bf.grad_x, 0.0):
        u = (
            -g.T @ np.linalg.solve(g @ g.T + 1e-12 * np.eye(g.shape[0]), f)
            if np.any(f)
            else np.zeros(nu)
        )
        return QpResult(np.clip(u, -lim, lim), True, bf.value)
    a = bf.grad_x @ g  # (nu,)
    c = -kappa * bf.value - bf.grad_x @ f - bf.dbdt
    if c <= 0.0:
        return QpResult(np.zeros(nu), True, bf.value)
    best = np.sign(a) * lim  # maximises a·u over the box
    if a @ best < c:
        return QpResult(best, False, bf.value)
    # a·clip(λa) is continuous and non-decreasing in λ and reaches a·best ≥ c: bisect on λ
    lo, hi = 0.0, 1.0
    for _ in range(200):
        if a @ np.clip(hi * a, -lim, lim) >= c:
            break
        hi *= 2.0
    else:
        return QpResult(best, True, bf.value)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if a @ np.clip(mid * a, -lim, lim) >= c:
            hi = mid
        else:
            lo = mid
    return QpResult(np.clip(hi * a, -lim, lim), True, bf.value)
