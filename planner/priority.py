"""Agent ranking: the M-value of eq. 22, its extension of eq. 35, place symbols δ and the ordered
list L of Definition 1 / eq. 23 (eq. 32 for an agent's local copy).

Lower M means higher priority (δ = 1). Ties are broken by agent id so that every agent computes the
same order from the same values.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from stlfleet.planner.cbf import next_switch
from stlfleet.planner.stl import Task


@dataclass(frozen=True)
class PriorityWeights:
    """w_d, w_s of eq. 22 and w_n, w_t of eq. 35 (paper section V: 100, 10, 100, 1)."""

    w_d: float = 100.0
    w_s: float = 10.0
    w_n: float = 100.0
    w_t: float = 1.0


def current_task(soft: Sequence[Task], t: float) -> Task | None:
    """The first incoming position task φ_kc with b_kc = s_{j+1} (eq. 22 and eq. 9): the reach
    task of Φ_S with the nearest deadline after t (None when every deadline has passed)."""
    reach = [k for k in soft if k.predicate.kind == "reach"]
    s_next = next_switch(t, [k.b for k in reach])
    if not math.isfinite(s_next):
        return None
    return min((k for k in reach if k.b == s_next), key=lambda k: (k.a, k.uid))


def planar_velocity(f: np.ndarray, g: np.ndarray, u: np.ndarray) -> np.ndarray:
    """ṗ = the position rows of f(x) + g(x)u."""
    return (np.asarray(f) + np.asarray(g) @ np.asarray(u))[:2]


@dataclass
class SmoothnessIntegral:
    """Running ∫_0^t ‖p̈‖² dt of eq. 22 from the applied inputs (not from measured poses, whose
    noise would dominate a second difference): p̈ ≈ (ṗ_k − ṗ_{k−1}) / Δt."""

    value: float = 0.0
    _last_velocity: np.ndarray | None = None

    def add(self, velocity: np.ndarray, dt: float) -> float:
        v = np.asarray(velocity, dtype=float)
        if self._last_velocity is not None and dt > 0:
            acc = (v - self._last_velocity) / dt
            self.value += float(acc @ acc) * dt
        self._last_velocity = v
        return self.value


def m_value(
    position: np.ndarray,
    soft: Sequence[Task],
    t: float,
    smoothness: float,
    weights: PriorityWeights,
) -> tuple[float, dict[str, float]]:
    """Eq. 22: M_i = w_d ‖p_i(t_c) − p_kc‖² + w_s ∫‖ẍ‖² dt, with its two terms."""
    task = current_task(soft, t)
    if task is None:
        efficiency = 0.0
    else:
        diff = np.asarray(position, float)[:2] - np.asarray(task.predicate.center)
        efficiency = weights.w_d * float(diff @ diff)
    smooth = weights.w_s * smoothness
    return efficiency + smooth, {"efficiency": efficiency, "smoothness": smooth}


def m_value_eq35(
    m22: float,
    n_tasks: int,
    dt_phi: float,
    dt_psi: float,
    weights: PriorityWeights,
) -> tuple[float, dict[str, float]]:
    """Eq. 35: M_i + w_n (|Φ_S| + |Φ_H|) + w_t (Δt_φ^i + Δt_ψ), with every term."""
    fairness = weights.w_n * n_tasks
    total = weights.w_t * (dt_phi + dt_psi)
    return m22 + fairness + total, {"m22": m22, "fairness": fairness, "total_time": total}


@dataclass(frozen=True)
class Rank:
    """One entry (z, M_z, δ_z) of the list L of eq. 23."""

    agent: int
    m: float
    delta: int


def rank(mvalues: Mapping[int, float]) -> tuple[Rank, ...]:
    """Definition 1: δ by increasing M (NaN last), ties by agent id; returns L in δ order."""

    def key(item: tuple[int, float]) -> tuple[bool, float, int]:
        agent, m = item
        bad = not math.isfinite(m)
        return (bad, 0.0 if bad else m, agent)

    ordered = sorted(mvalues.items(), key=key)
    return tuple(Rank(agent, m, delta) for delta, (agent, m) in enumerate(ordered, start=1))


def rank_with_hysteresis(
    mvalues: Mapping[int, float], previous: Sequence[int], margin: float
) -> tuple[Rank, ...]:
    """Definition 1 with hysteresis, so priorities do not oscillate when two M-values cross back
    and forth: start from the ``previous`` order (agents new to it placed by :func:`rank`) and
    swap neighbours only when the one behind has an M smaller by more than ``margin``. With
    ``margin`` 0 this is :func:`rank`. Every agent holding the same previous order and values
    computes the same list."""
    fresh = [r.agent for r in rank(mvalues)]
    if margin <= 0 or not previous:
        order = fresh
    else:
        order = [a for a in previous if a in mvalues]
        for a in fresh:  # newcomers at their Definition 1 place among the kept order
            if a not in order:
                pos = next(
                    (i for i, b in enumerate(order) if _key(mvalues[b], b) > _key(mvalues[a], a)),
                    len(order),
                )
                order.insert(pos, a)
        swapped = True
        while swapped:
            swapped = False
            for i in range(len(order) - 1):
                a, b = order[i], order[i + 1]
                if _value(mvalues[b]) < _value(mvalues[a]) - margin:
                    order[i], order[i + 1] = b, a
                    swapped = True
    return tuple(Rank(a, mvalues[a], d) for d, a in enumerate(order, start=1))


def settle_pairs(
    me: int,
    order: Sequence[int],
    mvalues: Mapping[int, float],
    previous: Sequence[int],
    theirs: Mapping[int, Sequence[int]],
) -> list[int]:
    """``order`` (this agent's hysteresis ranking of ``mvalues``' agents, ``me`` among them) with
    every pair (me, j) that the two did not agree on at the last step placed by Definition 1.

    Hysteresis keeps an order from the past, so two agents whose pasts differ — one ranked
    before it heard of the other, as at a fleet's start — can each rank itself below (or above)
    the other for as long as their M-values stay within the margin: both then yield, or neither
    avoids the other. Each agent publishes its last ranking with its M-value (``theirs``: j's,
    as j sent it this step); the pair was agreed if ``previous`` (this agent's last ranking) and
    j's both hold the pair in the same order. Otherwise j is moved next to ``me`` on the side
    of Definition 1's order of the two (M, then id). Both agents see the same two rankings and
    the same M-values, so both settle the pair alike, in the same step."""
    out = list(order)
    for j, their in theirs.items():
        if j == me or j not in mvalues or me not in mvalues:
            continue
        if me in their and j in their and me in previous and j in previous:
            mine_ahead = previous.index(j) < previous.index(me)
            if mine_ahead == (their.index(j) < their.index(me)):
                continue
        j_first = _key(mvalues[j], j) < _key(mvalues[me], me)
        if (out.index(j) < out.index(me)) == j_first:
            continue
        out.remove(j)
        at = out.index(me)
        out.insert(at if j_first else at + 1, j)
    return out


def _value(m: float) -> float:
    return m if math.isfinite(m) else math.inf


def _key(m: float, agent: int) -> tuple[bool, float, int]:
    bad = not math.isfinite(m)
    return (bad, 0.0 if bad else m, agent)


def higher_priority(agent: int, ranking: Sequence[Rank]) -> tuple[int, ...]:
    """{j | δ_j < δ_i}: the agents that ``agent`` must avoid (eq. 25), best first."""
    ids = [r.agent for r in ranking]
    if agent not in ids:
        return tuple(ids)
    return tuple(ids[: ids.index(agent)])


def delta_of(agent: int, ranking: Sequence[Rank]) -> int:
    for r in ranking:
        if r.agent == agent:
            return r.delta
    raise KeyError(f"agent {agent} is not in the ranking")
