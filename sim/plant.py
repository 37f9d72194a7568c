"""The emulated hardware: every robot integrated from its latest command (eq. 37 via the same
dynamics the planner uses), the human moved along the scenario path, and mocap-like poses out."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from stlfleet.planner.dynamics import Dynamics, make_dynamics
from stlfleet.planner.scenario import Scenario
from stlfleet.protocol.messages import Pose


@dataclass
class Robot:
    body: str
    dynamics: Dynamics
    x: np.ndarray
    u: np.ndarray
    u_time: float = -math.inf


@dataclass
class Plant:
    """All bodies of a scenario. ``command_timeout`` (s): a robot without a fresh command stops."""

    scenario: Scenario
    command_timeout: float = 0.5
    robots: dict[int, Robot] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for a in self.scenario.agents:
            dyn = make_dynamics(a.dynamics, a.u_max)
            self.robots[a.id] = Robot(a.body, dyn, dyn.state_from_pose(*a.start), np.zeros(dyn.nu))

    def command(self, agent: int, u: tuple[float, ...], t: float) -> None:
        r = self.robots.get(agent)
        if r is None or len(u) != r.dynamics.nu:
            return
        r.u = r.dynamics.clip_u(np.asarray(u, dtype=float))
        r.u_time = t

    def advance(self, t: float, dt: float) -> None:
        """Integrate every robot over [t, t + dt] with its held command, which stops acting
        ``command_timeout`` after its time (zero from then on)."""
        for r in self.robots.values():
            held = min(max(r.u_time + self.command_timeout - t, 0.0), dt)
            if held > 0.0:
                r.x = r.dynamics.step(r.x, r.u, held)
            if dt - held > 0.0:
                r.x = r.dynamics.step(r.x, np.zeros_like(r.u), dt - held)

    def pose(self, agent: int, t: float) -> Pose:
        r = self.robots[agent]
        theta = r.dynamics.heading(r.x)
        theta = math.atan2(math.sin(theta), math.cos(theta))
        return Pose(r.body, t, float(r.x[0]), float(r.x[1]), theta)

    def human_pose(self, t: float) -> Pose | None:
        h = self.scenario.human
        if h is None:
            return None
        p = h.position(t)
        q = h.position(t + 0.1)
        heading = math.atan2(q[1] - p[1], q[0] - p[0]) if np.linalg.norm(q - p) > 1e-9 else 0.0
        return Pose(h.body, t, float(p[0]), float(p[1]), heading)

    def poses(self, t: float) -> list[Pose]:
        out = [self.pose(i, t) for i in sorted(self.robots)]
        hp = self.human_pose(t)
        if hp is not None:
            out.append(hp)
        return out
