"""Control barrier functions for STL tasks: b_k = h_k(x) − γ_k(t) (eq. 6), the smooth min of
eq. 7, switch functions o_k (eq. 8) and the switching sequence (eq. 9–10).

Choices the paper leaves open (see docs/method.md):

* γ_k is piecewise linear (ref. [8] of the paper): γ0 at the time t0 the task becomes engaged,
  rising linearly to γ∞ at t* and constant afterwards. For F_[a,b] t* = a + 0.7(b − a), for
  G_[a,b] t* = a, so b_k ≥ 0 on [t*, b] implies μ on [t*, b]. γ0 = h_k(x(t0)) − 0.1, so b_k > 0 when
  the task engages; γ∞ = 0.05 m for reach predicates (0 < γ∞ < sup h = radius), 0.01 m for avoid
  predicates (a clearance margin over the stated distance). For avoid predicates γ0 is at most
  γ∞: a robot already clear of the disc keeps out of it from engagement on, instead of being held
  to its initial distance by a slow ramp (which would stop it from approaching a person it must
  later keep 0.35 m from).
* Engagement: a reach task engages at the latest deadline b_j < b_k of the other reach tasks of its
  set (the switching instant s_j before its own deadline, eq. 9), or when it is added, whichever is
  later; avoid tasks engage when added. Before engagement γ_k = −∞ (the task does not constrain
  yet). This keeps the conjunction of sequential goals feasible: with all ramps starting at t = 0 a
  robot at shelf 11 at t = 30 would already have to be near shelf 2.
* A task whose t* has passed when it engages while h_k < γ∞ (already violated, or inside the final
  margin) gets a recovery ramp of ``recovery_time`` seconds from h_k − 0.1 instead of a step.
* Tunnels (eq. 24) are imposed in P3 with their radius padded by ``tunnel_margin`` (0.02 m):
  with the parallel exchange a neighbour's plan is one step old, and its new plan may deviate
  from it by a few millimetres; the pad keeps the tunnel CBF with the stated d_safe ≥ 0.
* Guided reach tasks (``planner.guidance``) follow a carrot on the shortest path that leads the
  γ ramp by ``guidance_lead`` metres (see ``planner.agent``).
* Smooth min sharpness η (eq. 7 with −(1/η) ln Σ o_k exp(−η b_k)): η = 1 under-approximates the min
  of a dozen tasks by ln(12) ≈ 2.5 m, which makes any hard set infeasible. Default η = 10 for the
  soft set (error ≤ ln(n)/10); hard tasks are imposed one constraint each (the exact min).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from stlfleet.planner.stl import Task

INACTIVE = -1e3
"""γ value meaning "this task does not constrain at this time" (o_k = 0 or not yet engaged)."""


@dataclass(frozen=True)
class CbfParams:
    """Tuning of the γ_k ramps and the smooth min (all lengths in metres, times in seconds)."""

    t_star_fraction: float = 0.7
    gamma_inf_reach: float = 0.05
    gamma_inf_avoid: float = 0.01
    gamma0_margin: float = 0.1
    recovery_time: float = 2.0
    eta: float = 10.0
    tunnel_margin: float = 0.02
    guidance_lead: float = 0.4


@dataclass(frozen=True)
class Gamma:
    """γ_k(t) of eq. 6: γ0 at t0, linear to γ∞ at t*, γ∞ afterwards."""

    t0: float
    gamma0: float
    t_star: float
    gamma_inf: float

    def __call__(self, t: np.ndarray | float) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        if self.t_star <= self.t0:
            return np.full(t.shape, self.gamma_inf)
        frac = np.clip((t - self.t0) / (self.t_star - self.t0), 0.0, 1.0)
        return self.gamma0 + (self.gamma_inf - self.gamma0) * frac

    def rate(self, t: float) -> float:
        """dγ/dt at t (the ∂b/∂t = −dγ/dt term of Lemma 2)."""
        if self.t_star <= self.t0 or not (self.t0 <= t < self.t_star):
            return 0.0
        return (self.gamma_inf - self.gamma0) / (self.t_star - self.t0)


def nominal_t_star(task: Task, params: CbfParams) -> float:
    if task.op == "G":
        return task.a
    return task.a + params.t_star_fraction * (task.b - task.a)


def gamma_inf(task: Task, params: CbfParams) -> float:
    if task.predicate.kind == "reach":
        return min(params.gamma_inf_reach, 0.5 * task.predicate.radius)
    return params.gamma_inf_avoid


def design_gamma(task: Task, h0: float, t0: float, params: CbfParams) -> Gamma:
    """The γ_k ramp for ``task`` engaged at ``t0`` with predicate value ``h0`` = h_k(x(t0))."""
    g_inf = gamma_inf(task, params)
    gamma0 = h0 - params.gamma0_margin
    if task.predicate.kind == "avoid":
        gamma0 = min(gamma0, g_inf)
    t_star = nominal_t_star(task, params)
    if t_star <= t0:
        if h0 >= g_inf:  # already inside the set b ≥ 0 with the final margin: hold it
            return Gamma(t0, g_inf, t0, g_inf)
        t_star = t0 + params.recovery_time
    return Gamma(t0, gamma0, t_star, g_inf)


def switch_on(task: Task, t: np.ndarray | float, last_deadline: float) -> np.ndarray:
    """o_k(t) of eq. 8: 0 after the task's deadline unless it has the set's last deadline."""
    t = np.asarray(t, dtype=float)
    return switch_functions(np.array([task.b]), t.reshape(-1), last_deadline)[0].reshape(t.shape)


def switch_functions(deadlines: np.ndarray, t: np.ndarray, last_deadline: float) -> np.ndarray:
    """o_k(t) of eq. 8 of the tasks with these deadlines b_k at the times t: (len(b), len(t))."""
    b = np.asarray(deadlines, dtype=float)[:, None]
    return (b >= last_deadline) | (np.asarray(t, dtype=float) <= b)


def next_switch(t: float, deadlines: Sequence[float]) -> float:
    """s_{j+1} of eq. 9–10: the nearest deadline after t (∞ when none is left)."""
    return min((b for b in deadlines if b - t > 0), default=math.inf)


def engagement_time(task: Task, tasks: Sequence[Task]) -> float:
    """When ``task``'s γ ramp starts (module docstring): for reach tasks the latest deadline of
    the other reach tasks of its set that end before it, else when it was added."""
    if task.predicate.kind != "reach":
        return task.added
    earlier = [o.b for o in tasks if o is not task and o.predicate.kind == "reach" and o.b < task.b]
    return max([task.added, *earlier])


def smooth_min(
    b: np.ndarray, eta: float, on: np.ndarray | None = None, axis: int = -1
) -> np.ndarray:
    """Eq. 7: −(1/η) ln Σ_k o_k exp(−η b_k), evaluated stably by factoring out the minimum.

    Satisfies min_k b_k − ln(n_on)/η ≤ result ≤ min_k b_k over the switched-on entries; with no
    entry switched on the result is +∞ (an empty conjunction is true).
    """
    b = np.asarray(b, dtype=float)
    on = np.ones(b.shape, dtype=bool) if on is None else np.asarray(on, dtype=bool)
    masked = np.where(on, b, np.inf)
    m = np.min(masked, axis=axis, keepdims=True)
    finite_m = np.where(np.isfinite(m), m, 0.0)
    s = np.sum(np.where(on, np.exp(-eta * (masked - finite_m)), 0.0), axis=axis, keepdims=True)
    with np.errstate(divide="ignore"):
        out = np.where(s > 0, finite_m - np.log(s) / eta, np.inf)
    return np.squeeze(out, axis=axis)


def smooth_min_sym(bs: Sequence[ca.SX], eta: float) -> ca.SX:
    """Eq. 7 on CasADi expressions, shifted by the minimum for stability (the shift cancels
    analytically, so the expression and its derivatives are those of eq. 7)."""
    v = ca.vertcat(*bs)
    m = ca.mmin(v)
    return m - ca.log(ca.sum1(ca.exp(-eta * (v - m)))) / eta


@dataclass
class _Layout:
    """What a task list fixes for :meth:`CbfSchedule.gammas`: every task's anchor key,
    engagement time and deadline, the set's last deadline, and each task's ramp (t0, γ0, t*, γ∞)
    once anchored; ``open`` lists the tasks not anchored yet."""

    tasks: tuple[Task, ...]
    keys: list[tuple[str, float, float]]
    engaged: np.ndarray  # (n,)
    deadline: np.ndarray  # (n,)
    last: float
    ramp: np.ndarray  # (n, 4)
    open: list[int]


@dataclass
class CbfSchedule:
    """The γ_k(t) of every task of one agent, anchored when each task engages.

    Stateful but clock-free: the owner passes mission time and the current position. A task
    whose window changes (time shifting of section IV) is re-anchored from the current state.
    The ramps of a task list are kept between calls while the list holds the same tasks, so a
    step costs array work only, whatever the number of tasks; only the tasks not engaged yet
    are designed again (from the state of each call).
    """

    params: CbfParams = field(default_factory=CbfParams)
    _anchors: dict[tuple[str, float, float], Gamma] = field(default_factory=dict)
    _layout: _Layout | None = field(default=None, repr=False)

    def _layout_of(self, tasks: Sequence[Task]) -> _Layout:
        """The layout of ``tasks``: the last one's if it holds the same task objects, else a new
        one (and the anchors of tasks no longer in the list are dropped)."""
        old = self._layout
        if (
            old is not None
            and len(old.tasks) == len(tasks)
            and all(a is b for a, b in zip(old.tasks, tasks, strict=True))
        ):
            return old
        keys = [(task.uid or repr(task), task.a, task.b) for task in tasks]
        live = set(keys)
        for key in [key for key in self._anchors if key not in live]:
            del self._anchors[key]
        n = len(tasks)
        layout = _Layout(
            tuple(tasks),
            keys,
            np.array([engagement_time(task, tasks) for task in tasks], dtype=float),
            np.array([task.b for task in tasks], dtype=float),
            max(task.b for task in tasks),
            np.empty((n, 4)),
            [],
        )
        for k, key in enumerate(keys):
            gamma = self._anchors.get(key)
            if gamma is None:
                layout.open.append(k)
            else:
                layout.ramp[k] = (gamma.t0, gamma.gamma0, gamma.t_star, gamma.gamma_inf)
        self._layout = layout
        return layout

    def gammas(
        self,
        tasks: Sequence[Task],
        h_now: np.ndarray,
        t_now: float,
        times: np.ndarray,
    ) -> np.ndarray:
        """γ_k at each of ``times`` for each task (shape (len(tasks), len(times))), INACTIVE
        where o_k = 0 (eq. 8) or the task is not engaged yet. ``h_now[k]`` is h_k(x(t_now)).
        Tasks are assumed to form one set (Φ_H or Φ_S) for the switch functions."""
        times = np.asarray(times, dtype=float)
        if not tasks:
            return np.full((0, times.size), INACTIVE)
        lay = self._layout_of(tasks)
        still_open = []
        for k in lay.open:  # each ramp (t0, γ0, t*, γ∞): designed once the task engages
            task, e = lay.tasks[k], float(lay.engaged[k])
            if t_now >= e:
                gamma = design_gamma(task, float(h_now[k]), t_now, self.params)
                self._anchors[lay.keys[k]] = gamma
            else:  # provisional ramp for stage times after engagement, from today's state
                gamma = design_gamma(task, float(h_now[k]), e, self.params)
                still_open.append(k)
            lay.ramp[k] = (gamma.t0, gamma.gamma0, gamma.t_star, gamma.gamma_inf)
        lay.open = still_open
        t0, g0, t_star, g_inf = lay.ramp.T[:, :, None]
        flat = t_star <= t0  # Gamma.__call__: γ∞ throughout
        with np.errstate(divide="ignore", invalid="ignore"):
            frac = np.clip((times - t0) / (t_star - t0), 0.0, 1.0)
        values = np.where(flat, g_inf, g0 + (g_inf - g0) * frac)
        active = switch_functions(lay.deadline, times, lay.last) & (
            times >= lay.engaged[:, None] - 1e-9
        )
        return np.where(active, values, INACTIVE)

    def anchored(self, task: Task) -> Gamma | None:
        return self._anchors.get((task.uid or repr(task), task.a, task.b))


def agent_separation(
    p_i: np.ndarray | Sequence[float], p_j: np.ndarray | Sequence[float], d_safe: float
) -> np.ndarray | float:
    """The agent–agent CBF value h = ‖p_i − p_j‖ − d_safe of the safe tunnel (eq. 24–25, the
    curves of Fig. 4e): ≥ 0 while agent i keeps d_safe from agent j. ``p_i``, ``p_j`` are one
    position (x, y) each (a float back) or equally sampled paths (n, 2) (an array back)."""
    a, b = np.asarray(p_i, dtype=float), np.asarray(p_j, dtype=float)
    h = np.linalg.norm(a - b, axis=-1) - d_safe
    return float(h) if np.ndim(h) == 0 else h
