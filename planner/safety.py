"""The last safety layer: a CBF-QP on the command that goes out (Lemma 2, eq. 18, in discrete
time), over every hard constraint against the *measured* positions of the obstacles, the walls,
the person and every other robot — whatever the priorities, whatever the NMPC planned.

For a disc constraint h(p) = ‖p − c‖ − R and one control step of length Δt the filter imposes the
discrete-time CBF condition h(p′) ≥ (1 − λ) h(p) through its linear lower bound: the norm is convex,
so h(p + Δp − Δc) ≥ h(p) + n·(Δp − Δc) with n = (p − c)/‖p − c‖, and

    n · D u ≥ −s λ h(p) + n · Δc                                                          (F)

keeps h(p′) ≥ (1 − λ) h(p) ≥ 0 whenever h(p) ≥ 0. Here Δp = D u is the robot's exact displacement
over the step (``Dynamics.displacement_map``: for the unicycle of eq. 37 with ω held, the chord of
the arc is linear in v), Δc the hazard's own displacement, and s its share:

* static obstacles and walls: Δc = 0, s = 1;
* a person (who does not cooperate): Δc = their predicted displacement, s = 1;
* another robot running the same filter: Δc = 0, s = ½ — each robot takes half of the allowed
  decrease, so the pair keeps h(p_i′ − p_j′) ≥ (1 − λ) h (reciprocal, two-way avoidance).

For a robot with one translational input (the unicycle's v) every unshared disc is held exactly
instead — ‖p + v d − (c + Δc)‖ ≥ R + (1 − λ) h excludes one open interval of v — so a robot may
slide along a pole's boundary, which the linear bound forbids. For more inputs the QP
ū = argmin ‖u − u_nom‖² s.t. (F) for every hazard and u ∈ U is solved exactly (the optimum
lies on a face of at most nu active rows: every such candidate is enumerated). A robot already
inside a constraint (h < 0) may be unable to recover in one step; the rows it breaks then only
forbid going deeper (h′ ≥ h, the hazard's own motion followed). When no input
satisfies every row, the robot brakes (u = 0): a unicycle or integrator that stops keeps every
static constraint, and it never drives into anyone.

R is the stated clearance plus the CBF margin γ∞ of avoid tasks (``CbfParams.gamma_inf_avoid``), so
the filter holds the same b = h − γ∞ ≥ 0 that P3 plans for; against a person the predicted
displacement carries an extra ``person_margin``.
"""

from __future__ import annotations

import functools
import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from stlfleet.planner.dynamics import Dynamics


@dataclass(frozen=True)
class Hazard:
    """Keep the robot centre at least ``radius`` (m) from ``centre``, which moves by
    ``displacement`` (m) during the step; ``share`` of the decrease is this robot's (module doc)."""

    name: str
    centre: tuple[float, float]
    radius: float
    displacement: tuple[float, float] = (0.0, 0.0)
    share: float = 1.0


@dataclass(frozen=True)
class Wall:
    """Keep ``sign · (p[axis] − bound) ≥ 0`` (an arena side, eq. 16)."""

    name: str
    axis: int
    bound: float
    sign: float


@dataclass(frozen=True)
class SafetyParams:
    """λ of the discrete CBF condition (1 allows reaching the boundary in one step) and the
    tolerance (m) within which a step's end counts as on the boundary: the NMPC's own (its RTI
    guard and solver tolerance, ``NmpcConfig.rti_guard`` and ``tol``, 1e-4). A plan that slides
    along a pole's margin at full speed ends its first step a few µm inside it; held exactly,
    the filter stopped that robot, and one of the lane swap stood 4 s on a post's margin
    while its NMPC planned the same slide again and again. Within the tolerance the condition
    is h(p′) ≥ (1 − λ) h(p) − tolerance: never more than ``tolerance`` deeper than the margin
    γ∞ (10 mm) allows, however many steps."""

    decay: float = 1.0
    person_margin: float = 0.01
    tolerance: float = 1e-4


METHOD_MODES = ("safe", "paper")


@dataclass(frozen=True)
class MethodConfig:
    """Which of stlfleet's additions to the paper's method run (``[method]`` in a scenario).

    ``mode = "safe"`` (the default) turns every layer on; ``mode = "paper"`` is the method as
    written — one-way priority tunnels, no guidance beyond the horizon, no safety filter, no
    deadlock handling, the person known only where they stand — so the two can be compared.
    Individual fields override the mode's defaults.

    * ``safety_filter``: the last safety layer (this module) on every outgoing command;
    * ``two_way_stages``: a higher-priority robot also keeps d_safe from the last plans of
      lower-priority neighbours over this many stages (0: one-way, as eq. 25);
    * ``guidance``: reach tasks aim at the first vertex of the shortest collision-free path
      (``planner.guidance``) until their goal is in sight;
    * ``deadlock``: blocked robots are detected and one of them yields (``planner.deadlock``);
    * ``rank_hysteresis``: Definition 1's order changes only when M-values differ by more than
      this (``planner.priority.rank_with_hysteresis``), so priorities do not oscillate;
    * ``predict_person``: use the scenario's ``human.predictor`` (else constant position).
    """

    mode: str = "safe"
    safety_filter: bool = True
    two_way_stages: int = 10
    guidance: bool = True
    deadlock: bool = True
    predict_person: bool = True
    rank_hysteresis: float = 20.0

    @staticmethod
    def for_mode(mode: str, **overrides: object) -> MethodConfig:
        if mode not in METHOD_MODES:
            raise ValueError(f"unknown method mode {mode!r}; known: {', '.join(METHOD_MODES)}")
        if mode == "paper":
            base = MethodConfig(
                "paper",
                safety_filter=False,
                two_way_stages=0,
                guidance=False,
                deadlock=False,
                predict_person=False,
                rank_hysteresis=0.0,
            )
        else:
            base = MethodConfig()
        return replace(base, **overrides)  # type: ignore[arg-type]


@dataclass(frozen=True)
class FilterResult:
    """The command that goes out, and what the filter did: ``"nominal"``, ``"filtered"`` (the
    NMPC's command changed) or ``"brake"`` (nothing safe existed); ``binding`` names the
    constraints that bound the result (or were violated, for a brake); ``h_min`` is the smallest
    margin h(p) − 0 over every hazard and wall at the current state (m)."""

    u: np.ndarray
    action: str
    binding: tuple[str, ...]
    h_min: float
    h_name: str


def _rows(
    p: np.ndarray,
    D: np.ndarray,
    hazards: Sequence[Hazard],
    walls: Sequence[Wall],
    decay: float,
) -> tuple[np.ndarray, np.ndarray, list[str], np.ndarray]:
    """Rows A u ≥ b of (F), their names and the margins h at the current state."""
    A, b, names, hs = [], [], [], []
    for hz in hazards:
        diff = p - np.asarray(hz.centre, float)
        dist = float(np.hypot(*diff))
        n = diff / dist if dist > 1e-9 else np.array([1.0, 0.0])
        h = dist - hz.radius
        A.append(n @ D)
        b.append(-hz.share * decay * h + float(n @ np.asarray(hz.displacement, float)))
        names.append(hz.name)
        hs.append(h)
    for w in walls:
        e = np.zeros(2)
        e[w.axis] = w.sign
        h = w.sign * (p[w.axis] - w.bound)
        A.append(e @ D)
        b.append(-decay * h)
        names.append(w.name)
        hs.append(h)
    nu = D.shape[1]
    return (
        np.asarray(A, float).reshape(-1, nu),
        np.asarray(b, float),
        names,
        np.asarray(hs, float),
    )


def _margins(
    p: np.ndarray, hazards: Sequence[Hazard], walls: Sequence[Wall]
) -> tuple[np.ndarray, list[str]]:
    """The margin h at the current state of every hazard, then every wall (m), and their
    names."""
    if hazards:
        c = np.array([hz.centre for hz in hazards], float)
        r = np.array([hz.radius for hz in hazards], float)
        h_hz = np.hypot(p[0] - c[:, 0], p[1] - c[:, 1]) - r
    else:
        h_hz = np.empty(0)
    h_w = [w.sign * (p[w.axis] - w.bound) for w in walls]
    return np.concatenate([h_hz, h_w]), [hz.name for hz in hazards] + [w.name for w in walls]


def _reachable(
    hazards: Sequence[Hazard], h: np.ndarray, reach: float, params: SafetyParams
) -> list[Hazard]:
    """The hazards that can constrain some input within the limits over the next Δt: a row of
    (F), n·(D u) ≥ −share·λ·h + n·Δc, and the exact disc of :func:`_exact_speed` alike, can bind
    only if share·λ·h ≤ ‖D u‖ + ‖Δc‖ for some |u| ≤ u_max. ``reach`` bounds ‖D u‖ (m); the
    others are far enough to leave out (their margins still count for ``h_min``)."""
    if params.decay <= 0.0:
        return list(hazards)
    out = []
    for hz, hk in zip(hazards, h, strict=True):
        move = math.hypot(*hz.displacement)
        if hz.share * params.decay * hk <= reach + move + 1e-9:
            out.append(hz)
    return out


def _shares(hazards: Sequence[Hazard], walls: Sequence[Wall]) -> np.ndarray:
    return np.array([hz.share for hz in hazards] + [1.0] * len(walls), float)


def _project_qp(
    u_nom: np.ndarray, A: np.ndarray, b: np.ndarray, lim: np.ndarray, tol: float
) -> np.ndarray | None:
    """argmin ‖u − u_nom‖² s.t. A u ≥ b, |u| ≤ lim over the inputs A acts on (the others keep
    their nominal value); None when infeasible. Exact: every point where ≤ d rows are active."""
    free = np.flatnonzero(np.any(np.abs(A) > 1e-12, axis=0))
    u = np.clip(u_nom, -lim, lim)
    if free.size == 0:
        return u if np.all(b <= tol) else None
    if free.size > 2:
        raise ValueError("the safety filter handles at most two filtered inputs")
    fixed = np.setdiff1d(np.arange(A.shape[1]), free)
    d = free.size
    # every constraint as a row G z ≥ q on the free inputs z, the box included
    eye = np.eye(d)
    G = np.vstack([A[:, free], eye, -eye])
    q = np.concatenate([b - A[:, fixed] @ u[fixed], -lim[free], -lim[free]])
    z0 = u[free]
    cands = [z0]
    for i in range(G.shape[0]):
        gi = G[i]
        nn = float(gi @ gi)
        if nn > 1e-18:
            cands.append(z0 + (q[i] - gi @ z0) / nn * gi)
    if d == 2:
        for i, j in itertools.combinations(range(G.shape[0]), 2):
            M = G[[i, j]]
            det = M[0, 0] * M[1, 1] - M[0, 1] * M[1, 0]
            if abs(det) > 1e-12:
                cands.append(np.linalg.solve(M, q[[i, j]]))
    Z = np.asarray(cands)
    ok = np.all(Z @ G.T - q >= -1e-9, axis=1)
    if not np.any(ok):
        return None
    Zok = Z[ok]
    best = Zok[np.argmin(np.sum((Zok - z0) ** 2, axis=1))]
    out = u.copy()
    out[free] = best
    return out


def _exact_speed(
    p: np.ndarray,
    d: np.ndarray,
    v_nom: float,
    lim: float,
    hazards: Sequence[Hazard],
    walls: Sequence[Wall],
    decay: float,
    relax: bool,
    tol: float,
) -> tuple[float | None, tuple[str, ...]]:
    """The one-input case (a unicycle's v, Δp = v d): every disc a robot does not share is held
    exactly, ‖p + v d − (c + Δc)‖ ≥ R + (1 − λ) h — the complement of an open interval of v,
    found from a quadratic — instead of through its linear lower bound, which would stop a robot
    sliding along a pole's boundary. Shared discs and walls stay linear rows (F). ``relax`` lets
    a broken constraint ask only for "not deeper"; otherwise a step may end ``tol`` short of a
    constraint (``SafetyParams.tolerance``). Returns the admissible v closest to v_nom."""
    lo, hi = -lim, lim
    holes: list[tuple[float, float, str]] = []
    rows: list[tuple[float, float, str]] = []  # a v ≥ b
    for hz in hazards:
        rel = p - np.asarray(hz.centre, float)
        dist = float(np.hypot(*rel))
        h = dist - hz.radius
        if hz.share < 1.0:
            n = rel / dist if dist > 1e-9 else np.array([1.0, 0.0])
            b = 0.0 if relax and h < 0 else -hz.share * decay * h - tol
            rows.append((float(n @ d), b, hz.name))
            continue
        a = rel - np.asarray(hz.displacement, float)
        # "not deeper" (relax) is held exactly: a tolerance there would add up step by step
        need = hz.radius + (1.0 - decay) * h - tol if h >= 0 or not relax else dist
        dd, ad = float(d @ d), float(a @ d)
        disc = ad * ad - dd * (float(a @ a) - need * need)
        if dd > 1e-18 and disc > 0.0:
            r = np.sqrt(disc)
            holes.append(((-ad - r) / dd, (-ad + r) / dd, hz.name))
        elif dd <= 1e-18 and float(a @ a) < need * need:
            return None, (hz.name,)  # the hazard itself moves into the robot: nothing helps
    for w in walls:
        h = w.sign * (p[w.axis] - w.bound)
        rows.append((w.sign * float(d[w.axis]), -decay * h - tol, w.name))
    for coef, b, _ in rows:
        if abs(coef) <= 1e-12:
            if b > 1e-12:
                return None, tuple(n for c, bb, n in rows if abs(c) <= 1e-12 and bb > 1e-12)
        elif coef > 0:
            lo = max(lo, b / coef)
        else:
            hi = min(hi, b / coef)
    if lo > hi + 1e-12:
        return None, ()
    cands = [min(max(v_nom, lo), hi), lo, hi]
    cands += [e for v1, v2, _ in holes for e in (v1, v2) if lo - 1e-12 <= e <= hi + 1e-12]
    ok = [v for v in cands if not any(v1 + 1e-12 < v < v2 - 1e-12 for v1, v2, _ in holes)]
    if not ok:
        return None, tuple(n for *_, n in holes)
    v = min(ok, key=lambda c: abs(c - v_nom))
    binding = tuple(n for v1, v2, n in holes if min(abs(v - v1), abs(v - v2)) <= 1e-9)
    binding += tuple(n for c, b, n in rows if abs(c) > 1e-12 and abs(c * v - b) <= 1e-9)
    return float(v), binding


def safety_filter(
    dynamics: Dynamics,
    x: np.ndarray,
    u_nom: np.ndarray,
    dt: float,
    hazards: Sequence[Hazard],
    walls: Sequence[Wall],
    params: SafetyParams | None = None,
) -> FilterResult:
    """The input closest to ``u_nom`` that keeps every hazard and wall over the next Δt (F), or a
    brake when none exists."""
    params = params or SafetyParams()
    u_nom = dynamics.clip_u(np.asarray(u_nom, float))
    p = dynamics.position(np.asarray(x, float))
    D = dynamics.displacement_map(x, u_nom, dt)
    lim = np.asarray(dynamics.u_max, float)
    h_all, names_all = _margins(p, hazards, walls)
    if h_all.size == 0:
        return FilterResult(u_nom, "nominal", (), float("inf"), "")
    k = int(np.argmin(h_all))
    h_min, h_name = float(h_all[k]), names_all[k]
    reach = float(np.sum(np.abs(D) @ lim))  # ≥ ‖D u‖ for every |u| ≤ u_max
    hazards = _reachable(hazards, h_all[: len(hazards)], reach, params)
    A, b, names, hs = _rows(p, D, hazards, walls, params.decay)
    moving = np.flatnonzero(np.any(np.abs(D) > 1e-12, axis=0))
    if moving.size == 1:
        j = int(moving[0])
        one = functools.partial(
            _exact_speed, p, D[:, j], float(u_nom[j]), float(lim[j]), hazards, walls, params.decay
        )
        # a step that ends within the tolerance goes out as planned; any other is projected
        # onto the constraints themselves
        v, binding = one(False, params.tolerance)
        if v is not None and abs(v - u_nom[j]) > 1e-12:
            v, binding = one(False, 0.0)
        if v is None and np.any(hs < 0.0):
            v, binding = one(True, 0.0)
        if v is None:
            return FilterResult(np.zeros(dynamics.nu), "brake", binding, h_min, h_name)
        if abs(v - u_nom[j]) <= 1e-12:
            return FilterResult(u_nom, "nominal", (), h_min, h_name)
        u = u_nom.copy()
        u[j] = v
        return FilterResult(dynamics.clip_u(u), "filtered", binding, h_min, h_name)
    slack = A @ u_nom - b
    if np.all(slack >= -params.tolerance):
        return FilterResult(u_nom, "nominal", (), h_min, h_name)
    u = _project_qp(u_nom, A, b, lim, params.tolerance)
    if u is None and np.any(hs < 0.0):
        # already inside a constraint (a push, mocap noise, a person who walked in): a full
        # recovery in one step may not exist, so ask those rows only not to go deeper
        relaxed = np.where(
            hs < 0.0, np.minimum(b, b + params.decay * hs * _shares(hazards, walls)), b
        )
        u = _project_qp(u_nom, A, relaxed, lim, params.tolerance)
    if u is None:
        violated = tuple(names[i] for i in np.flatnonzero(slack < -params.tolerance))
        return FilterResult(np.zeros(dynamics.nu), "brake", violated, h_min, h_name)
    u = dynamics.clip_u(u)
    if np.allclose(u, u_nom, atol=1e-12):
        return FilterResult(u_nom, "nominal", (), h_min, h_name)
    active = tuple(names[i] for i in np.flatnonzero(np.abs(A @ u - b) <= 1e-6))
    return FilterResult(u, "filtered", active, h_min, h_name)


def arena_walls(bounds: tuple[float, float, float, float]) -> tuple[Wall, ...]:
    """The four sides of the inner arena rectangle (x0, y0, x1, y1) as filter rows."""
    x0, y0, x1, y1 = bounds
    return (
        Wall("wall x0", 0, x0, 1.0),
        Wall("wall y0", 1, y0, 1.0),
        Wall("wall x1", 0, x1, -1.0),
        Wall("wall y1", 1, y1, -1.0),
    )


__all__ = [
    "METHOD_MODES",
    "FilterResult",
    "Hazard",
    "MethodConfig",
    "SafetyParams",
    "Wall",
    "arena_walls",
    "safety_filter",
]
