"""Time shifting of task sets by a human command's priority (section IV, rules i–iii), the
extension of static obstacle tasks, the eq. 35 bid and the allocation of Algorithm 1 / eq. 36.

Windows of human tasks arrive relative to their execution start (a^h, b^h of Table II); this
module places them in mission time:

* **now** (rule i): Ψ_S starts at the command time t_h; unfinished original soft tasks
  (b_k > t_h) are delayed by Δt_ψ = max b^h (the human task's length).
* **later** (rule ii): Ψ_S is delayed by Δt_φ^i = max{b_k | φ_k ∈ Φ_S^i}, the end of the
  agent's own work (t_h if that is already over); original tasks keep their windows.
* **at T** (rule iii): tasks with b_k > T are delayed by Δt_ψ, and Ψ_S starts at T.

Static obstacle tasks (and the standing human rule) are extended to the new end of the mission,
b_k ← Δt_φ^i + Δt_ψ. Human hard tasks Ψ_H go to every agent; human soft tasks go to the subject's
agents, and for "n agents" to the n agents with the lowest eq. 35 value (eq. 36).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from functools import cached_property

from stlfleet.planner.priority import PriorityWeights, m_value_eq35, rank
from stlfleet.planner.stl import Task


@dataclass(frozen=True)
class TaskSets:
    """Φ_H^i and Φ_S^i of one agent (eq. 19–20); tunnel tasks are never stored here."""

    hard: tuple[Task, ...]
    soft: tuple[Task, ...]

    @property
    def count(self) -> int:
        """|Φ_S^i| + |Φ_H^i| of eq. 35."""
        return len(self.hard) + len(self.soft)

    def all(self) -> tuple[Task, ...]:
        return self.hard + self.soft

    @cached_property
    def tracked(self) -> frozenset[str]:
        """The bodies the tasks' predicates track (a person, another robot)."""
        return frozenset(k.predicate.body for k in self.all() if k.predicate.body)


def work_end(soft: Sequence[Task], t_h: float) -> float:
    """Δt_φ^i = max{b_k | φ_k ∈ Φ_S^i}, never earlier than the command time."""
    return max([t_h, *(t.b for t in soft)])


def is_static(task: Task) -> bool:
    """Scenario G-avoid hard tasks (poles, the standing human rule) stretch with the mission."""
    return (
        task.hard
        and task.op == "G"
        and task.predicate.kind == "avoid"
        and task.origin == "scenario"
    )


@dataclass(frozen=True)
class Shift:
    """Where a command's tasks start and how the agent's own unfinished tasks move."""

    start: float  # mission time at which the human tasks' relative windows begin
    delay_after: float  # original soft tasks with b_k > delay_after ...
    delay: float  # ... are delayed by this much


def shift_for(
    priority_kind: str, at_time: float | None, t_h: float, soft: Sequence[Task], duration: float
) -> Shift:
    """Rules (i)–(iii) of section IV for one agent."""
    if priority_kind == "now":
        return Shift(start=t_h, delay_after=t_h, delay=duration)
    if priority_kind == "later":
        return Shift(start=work_end(soft, t_h), delay_after=float("inf"), delay=0.0)
    if priority_kind == "at":
        if at_time is None:
            raise ValueError("priority 'at' needs a time")
        start = max(at_time, t_h)
        return Shift(start=start, delay_after=start, delay=duration)
    raise ValueError(f"unknown priority {priority_kind!r}")


def place_human_tasks(
    tasks: Sequence[Task], start: float, t_h: float, uid_prefix: str
) -> tuple[Task, ...]:
    """Relative windows [a^h, b^h] → mission time [start + a^h, start + b^h]."""
    return tuple(
        replace(t.shifted(start), added=t_h, uid=f"{uid_prefix}:{k}") for k, t in enumerate(tasks)
    )


def apply_command(
    sets: TaskSets,
    *,
    hard: Sequence[Task],
    soft: Sequence[Task],
    duration: float,
    priority_kind: str,
    at_time: float | None,
    t_h: float,
    takes_soft: bool,
    uid_prefix: str,
) -> tuple[TaskSets, dict[str, float]]:
    """Algorithm 1 lines 5–7 and 11 for one agent: shift, add Ψ_H always, add Ψ_S' if it
    ``takes_soft``; extend static tasks to the new mission end. Returns the new sets and the
    numbers that decided them (for the event log)."""
    shift = shift_for(priority_kind, at_time, t_h, sets.soft, duration)
    new_soft = sets.soft
    info: dict[str, float] = {
        "start": shift.start,
        "dt_phi": work_end(sets.soft, t_h),
        "dt_psi": duration,
    }
    if takes_soft:
        delayed = tuple(
            t.shifted(shift.delay) if t.b > shift.delay_after and shift.delay > 0 else t
            for t in sets.soft
        )
        placed = place_human_tasks(soft, shift.start, t_h, f"{uid_prefix}:s")
        new_soft = delayed + placed
        info["delay"] = shift.delay if shift.delay_after < float("inf") else 0.0
    new_hard = sets.hard + place_human_tasks(hard, shift.start, t_h, f"{uid_prefix}:h")
    end = max([t.b for t in new_soft] + [t.b for t in new_hard if not is_static(t)] + [t_h])
    new_hard = tuple(t.with_window(t.a, end) if is_static(t) and t.b < end else t for t in new_hard)
    info["mission_end"] = end
    return TaskSets(new_hard, new_soft), info


def bid(
    sets: TaskSets, m22: float, t_h: float, duration: float, weights: PriorityWeights
) -> tuple[float, dict[str, float]]:
    """Eq. 35 for allocating a human task of length Δt_ψ = ``duration`` issued at t_h:
    M_i + w_n (|Φ_S^i| + |Φ_H^i|) + w_t (Δt_φ^i + Δt_ψ)."""
    value, terms = m_value_eq35(m22, sets.count, work_end(sets.soft, t_h), duration, weights)
    terms = {
        **terms,
        "n_tasks": float(sets.count),
        "dt_phi": work_end(sets.soft, t_h),
        "dt_psi": duration,
    }
    return value, terms


def allocate(bids: Mapping[int, float], n: int) -> tuple[int, ...]:
    """Eq. 36: the n agents with δ ≤ n_h by Definition 1 (lowest eq. 35 value, ties by id)."""
    if n < 1:
        raise ValueError(f"n_h must be ≥ 1, not {n}")
    return tuple(r.agent for r in rank(bids)[:n])
