"""``stlfleet clock``: the fleet clock in real time, for robots that run without the simulator.

With real robots no simulator publishes ``<fleet>/clock``; this process does, as the simulator's
real-time mode does (architecture.md, "Time"): ``Clock(t_k = k·Δt, k, Δt, lockstep=False)`` on a
monotonic schedule from a fixed start (no drift), a tick skipped rather than sent late when the
process fell behind, and ``Clock(t_end, step=-1)`` when the mission ends — after ``steps`` ticks,
or, for an open-ended mission (``steps`` None), when the person stops it (SIGINT/SIGTERM/SIGHUP).
It may first wait for the scenario's agents to be live, so step 0 is nobody's late step.

:class:`ClockSchedule` is the pure part (which tick is due at a given wall time); the process is
a thin loop around it.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from stlfleet.planner.scenario import Scenario
from stlfleet.protocol.keys import Keys
from stlfleet.protocol.messages import Clock
from stlfleet.protocol.transport import Inbox, TransportOptions, ZenohBus
from stlfleet.runtime import stop_on_signals

__all__ = ["MISSION_OVER", "ClockSchedule", "clock_main"]

log = logging.getLogger("stlfleet.clock")

MISSION_OVER = -1
"""``Clock.step`` of the last clock message: the mission is over."""


@dataclass(frozen=True)
class ClockSchedule:
    """Ticks of Δt = ``dt`` s from wall time ``start`` (s, monotonic); ``steps`` ticks in all,
    or without end when None."""

    start: float
    dt: float
    steps: int | None = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"clock step dt must be a positive number of seconds, not {self.dt}")
        if self.steps is not None and self.steps < 0:
            raise ValueError(f"steps must be 0 or more, not {self.steps}")

    def due(self, now: float) -> int:
        """The newest tick whose time has come at wall time ``now`` (−1 before the first)."""
        k = math.floor((now - self.start) / self.dt + 1e-9)
        return k if self.steps is None else min(k, self.steps - 1)

    def wall(self, k: int) -> float:
        """Wall time (s) of tick ``k``."""
        return self.start + k * self.dt

    def done(self, k: int) -> bool:
        """True once tick ``k`` is past the last one."""
        return self.steps is not None and k >= self.steps


def _wait_for_agents(
    bus: ZenohBus, keys: Keys, scenario: Scenario, timeout: float, stop: threading.Event
) -> None:
    """Block until every scenario agent's liveliness token is present, or ``timeout`` s."""
    if timeout <= 0:
        return
    presence: Inbox[tuple[str, bool]] = Inbox()
    bus.watch_liveliness(keys.alive_agents(), lambda key, alive: presence.put((key, alive)))
    live: set[int] = set()
    want = set(scenario.agent_ids)
    deadline = time.monotonic() + timeout
    while not stop.is_set() and not want <= live:
        for key, alive in presence.drain():
            agent = keys.agent_id(key)
            if agent is not None:
                (live.add if alive else live.discard)(agent)
        left = deadline - time.monotonic()
        if left <= 0:
            log.warning(
                "clock: agents %s not live after %.1f s; starting anyway",
                sorted(want - live),
                timeout,
            )
            return
        presence.wait(min(left, 0.05))
    log.info("clock: agents live %s", sorted(live))


def run_clock(
    publish: Callable[[Clock], None],
    schedule: ClockSchedule,
    stop: threading.Event,
    now: Callable[[], float] = time.monotonic,
) -> tuple[int, int]:
    """Publish the ticks of ``schedule`` until its end or ``stop``, then the mission-over clock;
    returns (ticks sent, ticks skipped because the process fell behind)."""
    k, sent, skipped = 0, 0, 0
    while not stop.is_set() and not schedule.done(k):
        wait = schedule.wall(k) - now()
        if wait > 0 and stop.wait(wait):
            break
        due = schedule.due(now())
        if due > k:  # late by a whole step or more: send the newest, not a burst
            skipped += due - k
            if skipped == due - k:
                behind = now() - schedule.wall(k)
                log.warning("clock: %.3f s behind real time; skipping ticks", behind)
            k = due
        publish(Clock(k * schedule.dt, k, schedule.dt, lockstep=False))
        sent += 1
        if k % round(10.0 / schedule.dt) == 0:
            log.info("clock: t=%.1f s step %d (%d skipped)", k * schedule.dt, k, skipped)
        k += 1
    t_end = (k - 1) * schedule.dt if k else 0.0  # the last tick sent: where the mission ended
    publish(Clock(t_end, MISSION_OVER, schedule.dt, lockstep=False))
    log.info("clock: mission over at t=%.2f s after %d ticks (%d skipped)", t_end, sent, skipped)
    return sent, skipped


def clock_main(
    scenario: Scenario,
    *,
    fleet: str = "stlfleet",
    transport: TransportOptions,
    steps: int | None = None,
    open_ended: bool = False,
    wait_agents: float = 0.0,
    stop: threading.Event | None = None,
) -> int:
    """Publish fleet ``fleet``'s clock in real time at the scenario's Δt: ``steps`` ticks (default
    the scenario's duration), or until stopped with ``open_ended``; returns 0."""
    stop = stop if stop is not None else threading.Event()
    n = None if open_ended else (scenario.steps if steps is None else steps)
    keys = Keys(fleet)
    with stop_on_signals(stop, name="clock"), ZenohBus(transport) as bus:
        _wait_for_agents(bus, keys, scenario, wait_agents, stop)
        length = "until stopped" if n is None else f"{n} steps"
        if not scenario.open_ended and (n is None or n * scenario.nmpc.dt > scenario.duration):
            log.warning(
                "clock: the mission may outlast the scenario's duration (%.1f s): the agents' "
                "standing obstacle tasks end there; give every process a scenario without a "
                "duration (open-ended) or one that covers the mission",
                scenario.duration,
            )
        log.info("clock: fleet %r, Δt=%.3f s, %s", fleet, scenario.nmpc.dt, length)
        schedule = ClockSchedule(time.monotonic(), scenario.nmpc.dt, n)
        run_clock(lambda c: bus.publish(keys.clock(), c), schedule, stop)
        time.sleep(0.2)  # let the last message leave before the session closes
    return 0
