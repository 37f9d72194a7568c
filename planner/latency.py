"""Command latency in real time: the state the next command will act on.

P3 (eq. 26–30) and the discrete CBF conditions it imposes assume that the input u_k acts on the
state x(t_k) over [t_k, t_k + Δt]. On a real fleet it does not: the pose was sampled at some
t_p ≤ t_k, the exchange of Fig. 2 and the solve take L seconds, and until u_k reaches the robot
at t_k + L the previous command still drives it. A robot that uses its whole CBF margin along an
obstacle's edge then ends up inside by about the distance it travels in L under the old command
(millimetres to centimetres at 0.5 m/s).

The remedy used here is the usual one for delayed feedback (a Smith-type predictor): integrate the
model (eq. 37) from the measured state x(t_p) with the commands the robot is actually executing,
up to t_k + L̂, the time the new command is expected to act, and plan from there at that time.
Neighbours' plans, people's predictions and STL windows are all in absolute mission time, so
planning at t_k + L̂ keeps them consistent. The robot side holds a command at most
``hold`` seconds from the time of its step (``protocol.messages.COMMAND_HOLD``) and then stops;
the prediction does the same.

:class:`CommandHistory` keeps the commands an agent sent, each with the mission time it is
expected to act from and the time of its step; :meth:`CommandHistory.predict` is the prediction.
With no latency (lockstep: the simulator applies u_k exactly at t_k) nothing changes.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from stlfleet.planner.dynamics import Dynamics

__all__ = ["CommandHistory", "SentCommand"]


@dataclass(frozen=True)
class SentCommand:
    """A command as the robot executes it: from ``t_act`` (s, mission time) until the next one,
    and at most until ``t_step + hold``."""

    t_act: float
    t_step: float
    u: tuple[float, ...]


@dataclass
class CommandHistory:
    """The last commands sent to one robot, oldest first (:meth:`predict` integrates them)."""

    dynamics: Dynamics
    hold: float
    keep: int = 16
    sent: deque[SentCommand] = field(default_factory=deque)

    def record(self, t_act: float, t_step: float, u: np.ndarray | tuple[float, ...]) -> None:
        """Note that ``u``, computed in the step at ``t_step``, acts from ``t_act`` on."""
        while self.sent and self.sent[-1].t_act > t_act:  # a late command replaces later ones
            self.sent.pop()
        self.sent.append(SentCommand(float(t_act), float(t_step), tuple(map(float, u))))
        while len(self.sent) > self.keep:
            self.sent.popleft()

    def acting(self, t: float) -> tuple[np.ndarray, float]:
        """The command in force at mission time ``t`` and when it ends (the next command's start
        or its hold limit, whichever is first); zero when none is."""
        zero = np.zeros(self.dynamics.nu)
        current: SentCommand | None = None
        nxt = np.inf
        for c in self.sent:
            if c.t_act <= t:
                current = c
            else:
                nxt = c.t_act
                break
        if current is None:
            return zero, nxt
        expires = current.t_step + self.hold
        if t >= expires:
            return zero, nxt
        return np.asarray(current.u, float), min(nxt, expires)

    def predict(self, x: np.ndarray, t0: float, t1: float) -> np.ndarray:
        """The state at ``t1`` from the measured state ``x`` at ``t0`` under the commands in
        force over [t0, t1] (eq. 37 integrated piecewise with each held input); ``x`` itself
        when ``t1 <= t0``."""
        x = np.asarray(x, float)
        t = float(t0)
        # to within a few units in the last place of t1, and each boundary taken exactly: a
        # remainder of 1e-9 s left out, or a step of 1e-9 s past a boundary that rounding put
        # a hair ahead, made predicting in one go and in two parts differ by ω·1e-9 rad
        tiny = 8.0 * math.ulp(max(abs(t1), 1.0))
        while t1 - t > tiny:
            u, until = self.acting(t)
            h = min(t1, until) - t
            if h <= tiny:  # at a boundary, up to rounding: go to it (or a little on)
                t = until if until > t else t + max(min(t1 - t, 1e-9), tiny)
                continue
            if np.any(u != 0.0):
                x = self.dynamics.step(x, u, h)
            t += h
        return x
