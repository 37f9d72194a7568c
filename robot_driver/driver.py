"""The robot driver interface: what stands between an agent's ``CmdVel`` and a robot.

An agent publishes its command on ``<fleet>/agent/<id>/cmd_vel``; a robot driver turns it into
what the robot understands. Two kinds exist (``deployment.DRIVER_KINDS``):

* ``sim`` — the simulator (``sim.process``) is the robot and reads the CmdVel itself;
* ``ros2`` — ``stlfleet driver --kind ros2`` publishes ``geometry_msgs/msg/Twist`` as CDR on a
  Zenoh key that zenoh-bridge-ros2dds (or rmw_zenoh) hands to the robot's ROS 2 stack
  (:class:`Ros2TwistOutput`).

:class:`CommandGate` is the driver's logic, pure (times are arguments): it holds the latest
command and decides, at every control period, what goes out. Zero goes out — the robot never
keeps its last speed — when no command came yet, the command is older than ``command_timeout``
(an agent that hangs), the robot's pose is older than ``pose_timeout`` (the agent plans blind;
motion capture lost it), the agent's liveliness token is gone (the process died), or the fleet is
held by a stop (:meth:`CommandGate.hold`, until released). A command
that goes out is clipped to the robot's own limits, whatever the agent sent.
"""

from __future__ import annotations

import abc
import math
from collections.abc import Callable
from dataclasses import dataclass

from stlfleet.protocol.messages import COMMAND_HOLD
from stlfleet.robot_driver.cdr import encode_twist

__all__ = [
    "REASONS",
    "CommandGate",
    "Decision",
    "RobotOutput",
    "Ros2TwistOutput",
    "clip_command",
]

REASONS = ("ok", "no_command", "stale_command", "stale_pose", "agent_gone", "stopped", "shutdown")
"""Why a driver sends what it sends: ``ok`` (the agent's command, clipped) or why it sends zero."""


def clip_command(
    u: tuple[float, ...], dynamics: str, max_linear: float, max_angular: float
) -> tuple[float, ...]:
    """``u`` within the robot's limits: unicycle (v, ω) to |v| ≤ max_linear, |ω| ≤ max_angular;
    single integrator (vx, vy) each to max_linear. A non-finite value becomes zero."""
    lims = (max_linear, max_angular) if dynamics == "unicycle" else (max_linear,) * len(u)
    return tuple(
        0.0 if not math.isfinite(v) else max(-lim, min(lim, float(v)))
        for v, lim in zip(u, lims, strict=True)
    )


@dataclass(frozen=True)
class Decision:
    """What a driver sends at one period: ``u`` and why (one of :data:`REASONS`)."""

    u: tuple[float, ...]
    reason: str


class CommandGate:
    """The watchdog of one robot's commands (see the module docstring). Times are seconds of a
    monotonic clock the caller owns; not thread-safe (the driver's loop calls it)."""

    def __init__(
        self,
        *,
        dynamics: str = "unicycle",
        nu: int = 2,
        max_linear: float,
        max_angular: float,
        command_timeout: float = COMMAND_HOLD,
        pose_timeout: float = 0.5,
        need_pose: bool = True,
    ) -> None:
        for name, v in (
            ("max_linear", max_linear),
            ("max_angular", max_angular),
            ("command_timeout", command_timeout),
            ("pose_timeout", pose_timeout),
        ):
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a number > 0, got {v!r}")
        self.dynamics = dynamics
        self.zero = (0.0,) * nu
        self.max_linear, self.max_angular = float(max_linear), float(max_angular)
        self.command_timeout, self.pose_timeout = float(command_timeout), float(pose_timeout)
        self.need_pose = need_pose
        self._u: tuple[float, ...] | None = None
        self._u_time = -math.inf
        self._pose_time = -math.inf
        self._alive = False
        self._held = False

    def command(self, u: tuple[float, ...], now: float) -> None:
        """The agent's latest command, received at ``now``."""
        if len(u) == len(self.zero):
            self._u, self._u_time = tuple(u), now

    def pose(self, now: float) -> None:
        """A pose of the robot was published at ``now``."""
        self._pose_time = now

    def agent(self, alive: bool) -> None:
        """The agent's liveliness token appeared (True) or went (False). A gone agent's last
        command is forgotten, so a restarted agent starts from zero."""
        self._alive = alive
        if not alive:
            self._u, self._u_time = None, -math.inf

    def hold(self, held: bool) -> None:
        """Hold the robot at zero (a fleet-wide stop) or release it."""
        self._held = held

    def decide(self, now: float) -> Decision:
        """What to send at ``now``."""
        if self._held:
            return Decision(self.zero, "stopped")
        if not self._alive:
            return Decision(self.zero, "agent_gone")
        if self._u is None:
            return Decision(self.zero, "no_command")
        if now - self._u_time > self.command_timeout:
            return Decision(self.zero, "stale_command")
        if self.need_pose and now - self._pose_time > self.pose_timeout:
            return Decision(self.zero, "stale_pose")
        u = clip_command(self._u, self.dynamics, self.max_linear, self.max_angular)
        return Decision(u, "ok")


class RobotOutput(abc.ABC):
    """Where a driver's commands go: :meth:`send` one command in the robot's dynamics' terms."""

    kind: str = "robot"

    @abc.abstractmethod
    def send(self, u: tuple[float, ...]) -> None:
        """Send ``u`` (unicycle: v m/s, ω rad/s; single integrator: vx, vy m/s) to the robot."""


class Ros2TwistOutput(RobotOutput):
    """``geometry_msgs/msg/Twist`` CDR on ``key`` through ``publish(key, bytes)``: a unicycle's
    (v, ω) as linear.x and angular.z, a single integrator's (vx, vy) as linear.x, linear.y."""

    kind = "ros2"

    def __init__(self, publish: Callable[[str, bytes], None], key: str, dynamics: str) -> None:
        self.publish, self.key, self.dynamics = publish, key, dynamics

    def twist(self, u: tuple[float, ...]) -> bytes:
        """The CDR bytes of ``u``."""
        if self.dynamics == "unicycle":
            return encode_twist((u[0], 0.0, 0.0), (0.0, 0.0, u[1]))
        return encode_twist((u[0], u[1], 0.0), (0.0, 0.0, 0.0))

    def send(self, u: tuple[float, ...]) -> None:
        self.publish(self.key, self.twist(u))


def twist_to_u(
    linear: tuple[float, float, float], angular: tuple[float, float, float], dynamics: str
) -> tuple[float, ...]:
    """The command a Twist stands for, the inverse of :meth:`Ros2TwistOutput.twist`."""
    if dynamics == "unicycle":
        return (linear[0], angular[2])
    return (linear[0], linear[1])
