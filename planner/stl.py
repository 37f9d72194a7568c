"""Signal Temporal Logic: predicates (eq. 2), the syntax of eq. 3, the task fragment of eq. 4-5,
until as G ∧ F (Remark 1), and quantitative robustness on sampled trajectories (Table I).

Positions are metres in the arena frame, times are seconds of mission time.

The task groups of Fig. 4 (:data:`FIG4_GROUPS`, :func:`fig4_group`): soft tasks of the scenario
(Φ_S at t = 0, Fig. 4a) and of human commands (section IV, Fig. 4b); hard tasks (Φ_H, eq. 19)
that keep out of a static region (the poles of eq. 38, "avoid …" commands), of the tracked human
(HC3) and of another agent (Fig. 4e).
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np

PredicateKind = Literal["reach", "avoid"]
Op = Literal["F", "G"]

_EPS_TIME = 1e-9

SOFT_ORIGINAL = "soft_original"
SOFT_HUMAN = "soft_human"
HARD_OBSTACLE = "hard_obstacle"
HARD_HUMAN = "hard_human"
HARD_AGENT = "hard_agent"
FIG4_GROUPS: tuple[str, ...] = (SOFT_ORIGINAL, SOFT_HUMAN, HARD_OBSTACLE, HARD_HUMAN, HARD_AGENT)
"""The Fig. 4 task groups, in the order of the figure's rows."""

_AGENT_BODY = re.compile(r"agent[0-9]{1,9}")
_SCENARIO_SOFT_UID = re.compile(r"a[0-9]+:s[0-9]+")


@dataclass(frozen=True)
class Predicate:
    """A circular predicate μ with h(x) ≥ 0 (eq. 2) on the robot position p.

    - ``reach``: h = radius − ‖p − c‖ (inside the disc, Table II "go to", eq. 39);
    - ``avoid``: h = ‖p − c‖ − radius (outside the disc, Table II "avoid", eq. 38).

    ``body`` names a tracked body (e.g. ``"human"``, ``"agent2"``) whose position at each time is
    the centre; ``center`` is then only the nominal value (the body's position when the task was
    made).
    """

    kind: PredicateKind
    center: tuple[float, float]
    radius: float
    body: str | None = None

    def __post_init__(self) -> None:
        if self.kind not in ("reach", "avoid"):
            raise ValueError(f"predicate kind must be 'reach' or 'avoid', not {self.kind!r}")
        if not (len(self.center) == 2 and all(math.isfinite(c) for c in self.center)):
            raise ValueError(f"predicate centre must be two finite numbers, not {self.center!r}")
        if not (math.isfinite(self.radius) and self.radius >= 0.0):
            raise ValueError(f"predicate radius must be finite and ≥ 0, not {self.radius!r}")

    @property
    def sign(self) -> float:
        """+1 for reach, −1 for avoid: h = sign · (radius − ‖p − c‖)."""
        return 1.0 if self.kind == "reach" else -1.0

    def h(self, p: np.ndarray, center: np.ndarray | None = None) -> np.ndarray:
        """Predicate function h(p) for positions ``p`` of shape (..., 2), in metres."""
        c = np.asarray(self.center if center is None else center, dtype=float)
        d = np.linalg.norm(np.asarray(p, dtype=float) - c, axis=-1)
        return self.sign * (self.radius - d)

    def negated(self) -> Predicate:
        """¬μ: reach ⇄ avoid with the same disc (the boundary itself is measure zero)."""
        return replace(self, kind="avoid" if self.kind == "reach" else "reach")


@dataclass(frozen=True)
class Task:
    """One task of the fragment of eq. 4: G_[a,b] μ or F_[a,b] μ, in mission time.

    ``hard`` places it in Φ_H (eq. 19), otherwise in Φ_S (eq. 20). ``origin`` is ``"scenario"``
    or the text of the human command it came from; ``label`` is a short human-readable name
    (``"shelf 11"``, ``"pole 3"``, ``"human"``). ``added`` is the mission time at which the task
    entered the agent's set (its CBF's γ ramp never starts before it).
    """

    op: Op
    predicate: Predicate
    a: float
    b: float
    hard: bool = False
    origin: str = "scenario"
    label: str = ""
    added: float = 0.0
    uid: str = field(default="", compare=False)

    def __post_init__(self) -> None:
        if self.op not in ("F", "G"):
            raise ValueError(f"task operator must be 'F' or 'G', not {self.op!r}")
        if not (math.isfinite(self.a) and math.isfinite(self.b)):
            raise ValueError(f"task window must be finite, not [{self.a}, {self.b}]")
        if not 0.0 <= self.a <= self.b:
            raise ValueError(f"task window needs 0 ≤ a ≤ b, not [{self.a}, {self.b}]")

    @property
    def window(self) -> tuple[float, float]:
        return (self.a, self.b)

    def shifted(self, dt: float) -> Task:
        """The same task with its window delayed by ``dt`` seconds (section IV time shifting)."""
        return replace(self, a=self.a + dt, b=self.b + dt)

    def with_window(self, a: float, b: float) -> Task:
        return replace(self, a=a, b=b)

    def formula(self) -> Formula:
        atom = Atom(self.predicate)
        return Always(self.a, self.b, atom) if self.op == "G" else Eventually(self.a, self.b, atom)

    def robustness(self, trace: Trace) -> float:
        """ρ(φ_k, x, 0): the margin by which the sampled run meets (≥ 0) or misses (< 0) it."""
        return self.formula().robustness(trace, 0.0)

    def describe(self) -> str:
        what = "reach" if self.predicate.kind == "reach" else "avoid"
        name = self.label or f"({self.predicate.center[0]:.2f}, {self.predicate.center[1]:.2f})"
        return (
            f"{self.op}[{self.a:g},{self.b:g}] {what} {name} r={self.predicate.radius:g}"
            f" ({'hard' if self.hard else 'soft'})"
        )


# --- general formulas (eq. 3, Table I) -----------------------------------------------------


@dataclass(frozen=True)
class Trace:
    """A sampled run: ``times`` (n,), the robot's ``positions`` (n, 2), and the positions of any
    tracked ``bodies`` at the same times (each (n, 2)), used by body-tracking predicates."""

    times: np.ndarray
    positions: np.ndarray
    bodies: Mapping[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        t = np.asarray(self.times, dtype=float)
        p = np.asarray(self.positions, dtype=float)
        if t.ndim != 1 or p.shape != (t.size, 2):
            raise ValueError(
                f"trace needs times (n,) and positions (n, 2), got {t.shape}, {p.shape}"
            )
        if t.size > 1 and np.any(np.diff(t) <= 0):
            raise ValueError("trace times must be strictly increasing")
        object.__setattr__(self, "times", t)
        object.__setattr__(self, "positions", p)

    def window_indices(self, lo: float, hi: float) -> np.ndarray:
        return np.flatnonzero((self.times >= lo - _EPS_TIME) & (self.times <= hi + _EPS_TIME))

    def index_at(self, t: float) -> int | None:
        i = int(np.searchsorted(self.times, t - _EPS_TIME))
        return i if i < self.times.size else None


class Formula:
    """An STL formula of eq. 3 with robustness ρ(φ, x, t) on a :class:`Trace` (Table I)."""

    def signal(self, trace: Trace) -> np.ndarray:
        """ρ(φ, x, t_i) at every sample time t_i of the trace."""
        raise NotImplementedError

    def robustness(self, trace: Trace, t: float = 0.0) -> float:
        i = trace.index_at(t)
        if i is None:
            return -math.inf
        return float(self.signal_at(trace, i))

    def signal_at(self, trace: Trace, i: int) -> float:
        """ρ(φ, x, t_i) at the one sample i: ``signal(trace)[i]``, which a temporal operator
        computes without the rest of its signal (a task's score needs ρ at t = 0 only)."""
        return float(self.signal(trace)[i])


@dataclass(frozen=True)
class TrueF(Formula):
    def signal(self, trace: Trace) -> np.ndarray:
        return np.full(trace.times.size, math.inf)


@dataclass(frozen=True)
class Atom(Formula):
    predicate: Predicate

    def signal(self, trace: Trace) -> np.ndarray:
        body = self.predicate.body
        if body is None:
            return self.predicate.h(trace.positions)
        if body not in trace.bodies:
            raise KeyError(f"trace has no positions of body {body!r}")
        return self.predicate.h(trace.positions, np.asarray(trace.bodies[body], dtype=float))


@dataclass(frozen=True)
class Not(Formula):
    inner: Formula

    def signal(self, trace: Trace) -> np.ndarray:
        return -self.inner.signal(trace)


@dataclass(frozen=True)
class And(Formula):
    items: tuple[Formula, ...]

    def signal(self, trace: Trace) -> np.ndarray:
        if not self.items:
            return TrueF().signal(trace)
        return np.min(np.stack([f.signal(trace) for f in self.items]), axis=0)


def _windowed(
    sig: np.ndarray, times: np.ndarray, a: float, b: float, reduce_max: bool
) -> np.ndarray:
    """max/min of ``sig`` over [t+a, t+b] for every sample t; empty windows give ∓∞."""
    out = np.empty_like(sig)
    lo, hi = _window_bounds(times, times, a, b)
    empty = -math.inf if reduce_max else math.inf
    for i in range(times.size):
        seg = sig[lo[i] : hi[i]]
        out[i] = empty if seg.size == 0 else (seg.max() if reduce_max else seg.min())
    return out


def _window_bounds(
    times: np.ndarray, t: np.ndarray | float, a: float, b: float
) -> tuple[np.ndarray, np.ndarray]:
    """The samples [lo, hi) of ``times`` within [t + a, t + b] (a sample time, or each)."""
    lo = np.searchsorted(times, t + a - _EPS_TIME, side="left")
    hi = np.searchsorted(times, t + b + _EPS_TIME, side="right")
    return lo, hi


def _window_at(
    sig: np.ndarray, times: np.ndarray, i: int, a: float, b: float, reduce_max: bool
) -> float:
    """:func:`_windowed` at the one sample i (the same window bounds, the same value)."""
    lo, hi = _window_bounds(times, times[i], a, b)
    seg = sig[int(lo) : int(hi)]
    if seg.size == 0:
        return -math.inf if reduce_max else math.inf
    return float(seg.max() if reduce_max else seg.min())


@dataclass(frozen=True)
class Always(Formula):
    """G_[a,b] φ: ρ = min over [t+a, t+b] (Table I)."""

    a: float
    b: float
    inner: Formula

    def signal(self, trace: Trace) -> np.ndarray:
        return _windowed(self.inner.signal(trace), trace.times, self.a, self.b, reduce_max=False)

    def signal_at(self, trace: Trace, i: int) -> float:
        return _window_at(self.inner.signal(trace), trace.times, i, self.a, self.b, False)


@dataclass(frozen=True)
class Eventually(Formula):
    """F_[a,b] φ: ρ = max over [t+a, t+b] (Table I)."""

    a: float
    b: float
    inner: Formula

    def signal(self, trace: Trace) -> np.ndarray:
        return _windowed(self.inner.signal(trace), trace.times, self.a, self.b, reduce_max=True)

    def signal_at(self, trace: Trace, i: int) -> float:
        return _window_at(self.inner.signal(trace), trace.times, i, self.a, self.b, True)


@dataclass(frozen=True)
class Until(Formula):
    """φ1 U_[a,b] φ2 with the semantics of Table I:
    ρ = max_{t1 ∈ [t+a, t+b]} min(ρ2(t1), min_{t2 ∈ [t, t1]} ρ1(t2))."""

    a: float
    b: float
    left: Formula
    right: Formula

    def signal(self, trace: Trace) -> np.ndarray:
        r1, r2, times = self.left.signal(trace), self.right.signal(trace), trace.times
        out = np.full(times.size, -math.inf)
        for i in range(times.size):
            running = math.inf
            for j in range(i, times.size):
                running = min(running, r1[j])
                if times[j] > times[i] + self.b + _EPS_TIME:
                    break
                if times[j] >= times[i] + self.a - _EPS_TIME:
                    out[i] = max(out[i], min(r2[j], running))
        return out

    def as_tasks_formula(self) -> Formula:
        """Remark 1: G_[a,b] φ1 ∧ F_[b,b] φ2, whose satisfaction implies φ1 U_[a,b] φ2."""
        return And((Always(self.a, self.b, self.left), Eventually(self.b, self.b, self.right)))


def until_tasks(left: Predicate, right: Predicate, a: float, b: float, **kw: object) -> list[Task]:
    """Remark 1 in the task fragment: φ1 U_[a,b] φ2 ↦ {G_[a,b] φ1, F_[b,b] φ2}."""
    return [Task("G", left, a, b, **kw), Task("F", right, b, b, **kw)]  # type: ignore[arg-type]


def conjunction_robustness(tasks: Sequence[Task], trace: Trace) -> float:
    """ρ of eq. 5, φ = ∧_k φ_k: the minimum of the tasks' robustness (+∞ for no task)."""
    return min((t.robustness(trace) for t in tasks), default=math.inf)


def fig4_group(
    *,
    hard: bool | None = None,
    origin: str = "scenario",
    body: str | None = None,
    uid: str = "",
    human_body: str = "human",
) -> str:
    """The Fig. 4 group (one of :data:`FIG4_GROUPS`) of a task, from its fields (a
    :class:`Task`'s, or a task record's) or, when ``hard`` is None (no record known), from its
    ``uid`` alone (the patterns of ``planner.scenario`` and ``planner.allocation``).

    Soft: ``soft_original`` (origin "scenario") or ``soft_human`` (origin: a command's text).
    Hard: ``hard_human`` (the predicate tracks ``human_body``), ``hard_agent`` (it tracks
    ``agent<j>``), else ``hard_obstacle`` (a static region: poles, "avoid …" commands).
    By uid: ``obstacle:<name>`` → hard_obstacle, ``human:…`` → hard_human, ``a<i>:s<k>`` →
    soft_original, ``<command>:h:<k>`` → hard_obstacle, ``<command>:s:<k>`` → soft_human.
    """
    if hard is None:
        return _uid_group(uid)
    if not hard:
        return SOFT_ORIGINAL if origin == "scenario" else SOFT_HUMAN
    if body == human_body:
        return HARD_HUMAN
    if body is not None and _AGENT_BODY.fullmatch(body):
        return HARD_AGENT
    return HARD_OBSTACLE


def task_group(task: Task, human_body: str = "human") -> str:
    """:func:`fig4_group` of ``task``."""
    return fig4_group(
        hard=task.hard, origin=task.origin, body=task.predicate.body, human_body=human_body
    )


def _uid_group(uid: str) -> str:
    if uid.startswith("obstacle:"):
        return HARD_OBSTACLE
    if uid.startswith("human:"):
        return HARD_HUMAN
    if _SCENARIO_SOFT_UID.fullmatch(uid):
        return SOFT_ORIGINAL
    if ":h:" in uid:
        return HARD_OBSTACLE
    if ":s:" in uid:
        return SOFT_HUMAN
    return SOFT_ORIGINAL
