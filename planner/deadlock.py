"""Deadlocks: robots that block each other in a gap, or a robot that makes no progress towards an
unmet task, are detected and one of them yields — a rule the paper leaves open (its Assumption 1
simply assumes tasks are allocated so that P3 stays feasible).

Detection (:class:`ProgressMonitor`). A robot is *blocked* when its current reach task (the one
with the nearest deadline, eq. 9 / eq. 22) is engaged and unmet, and the path length to its goal
(the guidance road map's, or the straight line's) fell by less than ``min_progress`` over the last
``window`` seconds. Agents share the flag with their M-value (step 1 of Fig. 2).

Who yields (:func:`should_yield`), decided by each agent for itself from the same information, so
exactly one robot of a pair yields:

1. both robots are blocked and within ``near`` of each other: the one with the lower priority
   (larger δ of Definition 1, ranked with hysteresis) yields;
2. a blocked robot has a robot within ``near`` that is standing still (moved less than ``still``
   over the window) and is not blocked itself — it waits for a later window or has finished: the
   standing robot yields (it is in the way and loses nothing by moving);
3. a robot never yields to one that is yielding to it, and after a yield it does not yield again
   for ``cooldown`` seconds;
4. a blocked robot that stands still with no standing or blocked robot within ``near`` is stuck
   on the site itself (nose-on at a pole, tucked into a corner): it backs off for ``recovery``
   seconds. (A blocked robot that still moves is making way for someone driving past.)

Yielding (``planner.agent``): for ``hold`` seconds the robot's reach tasks pause and a soft task
G(‖p − p_k‖ ≥ ``clearance``) keeps it away from the robot k it yields to, so it backs out of the
gap or steps aside; its hard tasks, and the safety filter, stay as they are. Backing off is the
same with a soft task G(‖p − c‖ ≥ r + ``backoff``) against the nearest obstacle disc instead, which
gives a unicycle room to turn towards its path.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field


@dataclass(frozen=True)
class DeadlockParams:
    """Detection and yield settings (m, s)."""

    window: float = 4.0
    min_progress: float = 0.1
    near: float = 1.0
    still: float = 0.05
    hold: float = 10.0
    clearance: float = 0.9
    cooldown: float = 4.0
    recovery: float = 3.0
    backoff: float = 0.25


@dataclass
class ProgressMonitor:
    """Whether this robot is blocked: path length to its current goal over a sliding window."""

    params: DeadlockParams = field(default_factory=DeadlockParams)
    _history: deque[tuple[float, float, object]] = field(default_factory=deque)

    def update(self, t: float, distance: float | None, goal: object = None) -> bool:
        """Record the path length (m) to the current goal ``goal`` (any key naming it) at mission
        time t, or None when there is no engaged unmet reach task; returns the blocked flag."""
        if distance is None:
            self._history.clear()
            return False
        if self._history and self._history[-1][2] != goal:
            self._history.clear()  # a new goal: progress is measured afresh
        self._history.append((t, distance, goal))
        while self._history and self._history[0][0] < t - self.params.window - 1e-9:
            self._history.popleft()
        t0, d0, _ = self._history[0]
        if t - t0 < self.params.window - 1e-6:
            return False
        return d0 - distance < self.params.min_progress

    def reset(self) -> None:
        self._history.clear()


def should_yield(
    *,
    blocked: bool,
    standing: bool,
    delta: int,
    other_blocked: bool,
    other_delta: int,
    other_yields_to_me: bool,
    distance: float,
    params: DeadlockParams,
) -> str:
    """Whether this robot yields to the other (rules 1–3 of the module docstring): the reason,
    or an empty string."""
    if other_yields_to_me or distance > params.near:
        return ""
    if blocked and other_blocked and delta > other_delta:
        return f"both blocked {distance:.2f} m apart; lower priority (δ {delta} > {other_delta})"
    if not blocked and standing and other_blocked:
        return f"standing in the way of a blocked robot {distance:.2f} m away"
    return ""


__all__ = ["DeadlockParams", "ProgressMonitor", "should_yield"]
