"""The deployment file: how each robot of a scenario is driven on a real site.

A scenario says what the fleet must do; a deployment (TOML, separate so one scenario runs on the
simulator and on robots alike) says, per robot, which driver turns its agent's ``CmdVel`` into
what the robot understands, on which keys, and with which limits::

    rate = 10.0                  # Hz the drivers publish at (default 1/Δt of the scenario)
    command_timeout = 0.15       # s: a command older than this (from its step) is replaced by zero
    pose_timeout = 0.5           # s: no pose of the robot for this long: zero

    [[robots]]
    agent = 1
    driver = "ros2"              # "sim": the simulator takes the agent's CmdVel itself
    cmd_vel_key = "robot1/cmd_vel"   # Zenoh key of the Twist (default robot<id>/cmd_vel)
    pose_key = "robot1/pose"     # optional: a key the gateway's ros2 source reads the pose from
    pose_type = "geometry_msgs/msg/PoseStamped"   # or "nav_msgs/msg/Odometry"
    max_linear = 0.3             # m/s (default: the scenario's u_max)
    max_angular = 0.5            # rad/s (default: the scenario's u_max)
    connect = ["tcp/10.0.0.21:7447"]  # Zenoh endpoints the driver dials: the robot's bridge

Robots the file does not list use the ``sim`` driver. A bad file is rejected with the dotted path
of the field (``robots[1].cmd_vel_key: ...``), as scenarios are.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path

from stlfleet.planner.scenario import Scenario, ScenarioError, _Table
from stlfleet.protocol.messages import COMMAND_HOLD
from stlfleet.protocol.security import RobotKeys
from stlfleet.robot_driver.cdr import POSE_STAMPED, POSE_TYPES

__all__ = [
    "DRIVER_KINDS",
    "Deployment",
    "RobotConfig",
    "default_cmd_vel_key",
    "load_deployment",
    "parse_deployment",
]

DRIVER_KINDS = ("sim", "ros2")
"""``sim``: the simulator reads the agent's CmdVel (no driver process); ``ros2``: a driver
process publishes ``geometry_msgs/msg/Twist`` CDR on ``cmd_vel_key``."""


def default_cmd_vel_key(agent: int) -> str:
    """The key zenoh-bridge-ros2dds gives the ROS 2 topic ``/robot<agent>/cmd_vel``."""
    return f"robot{agent}/cmd_vel"


@dataclass(frozen=True)
class RobotConfig:
    """How agent ``agent``'s robot is driven (see the module docstring for each field).
    ``max_linear`` (m/s) and ``max_angular`` (rad/s) are the limits the driver itself enforces;
    for a single-integrator robot ``max_linear`` bounds each of vx, vy."""

    agent: int
    driver: str = "sim"
    cmd_vel_key: str = ""
    pose_key: str | None = None
    pose_type: str = POSE_STAMPED
    max_linear: float = 0.5
    max_angular: float = 0.5
    connect: tuple[str, ...] = ()


@dataclass(frozen=True)
class Deployment:
    """Every robot of a scenario with its driver; ``rate`` Hz, timeouts in seconds."""

    robots: tuple[RobotConfig, ...]
    rate: float
    command_timeout: float = COMMAND_HOLD
    pose_timeout: float = 0.5
    source: str = ""

    def robot(self, agent: int) -> RobotConfig:
        """The configuration of ``agent``'s robot; KeyError if it is not in the scenario."""
        for r in self.robots:
            if r.agent == agent:
                return r
        raise KeyError(f"agent {agent} is not in the deployment")

    def by_driver(self, kind: str) -> tuple[RobotConfig, ...]:
        """The robots driven by ``kind``."""
        return tuple(r for r in self.robots if r.driver == kind)

    def robot_keys(self) -> tuple[RobotKeys, ...]:
        """The Zenoh keys of the ROS 2 robots, for the secure profile's access rules."""
        return tuple(RobotKeys(r.agent, r.cmd_vel_key, r.pose_key) for r in self.by_driver("ros2"))


def _key(t: _Table, name: str, default: str | None) -> str | None:
    from stlfleet.protocol.bus import parse_key_expr

    value = t.string(name, default) if default is not None else t.raw(name, None)
    if value is None:
        return None
    if not isinstance(value, str):
        raise t.err(name, f"expected a string, got {value!r}")
    if not value or "*" in value or "$" in value:
        raise t.err(name, f"must be a concrete Zenoh key (no wildcards), got {value!r}")
    try:
        parse_key_expr(value)
    except ValueError as exc:
        raise t.err(name, str(exc)) from None
    return value


def _endpoints(t: _Table, name: str) -> tuple[str, ...]:
    from stlfleet.protocol.transport import validate_endpoint

    value = t.raw(name, [])
    if not isinstance(value, list):
        raise t.err(name, f"expected a list of endpoints, got {value!r}")
    for i, endpoint in enumerate(value):
        try:
            validate_endpoint(endpoint)
        except ValueError as exc:
            raise ScenarioError(f"{t.sub(name)}[{i}]", str(exc), t.source) from None
    return tuple(value)


def parse_deployment(data: dict, scenario: Scenario, source: str = "") -> Deployment:
    """A deployment from parsed TOML for ``scenario``; :class:`ScenarioError` naming the field."""
    root = _Table(data, "", source)
    rate = root.number("rate", 1.0 / scenario.dt, positive=True)
    command_timeout = root.number("command_timeout", COMMAND_HOLD, positive=True)
    pose_timeout = root.number("pose_timeout", 0.5, positive=True)
    listed: dict[int, RobotConfig] = {}
    keys: dict[str, str] = {}
    specs = {a.id: a for a in scenario.agents}
    for t in root.tables("robots"):
        agent = t.integer("agent")
        if agent not in specs:
            raise t.err("agent", f"agent {agent} is not in scenario {scenario.name!r}")
        if agent in listed:
            raise t.err("agent", f"agent {agent} is listed twice")
        driver = t.string("driver", "ros2", choices=DRIVER_KINDS)
        cmd_key = _key(t, "cmd_vel_key", default_cmd_vel_key(agent))
        pose_key = _key(t, "pose_key", None)
        pose_type = t.string("pose_type", POSE_STAMPED, choices=POSE_TYPES)
        u_max = specs[agent].u_max
        max_linear = t.number("max_linear", u_max[0], positive=True)
        max_angular = t.number("max_angular", u_max[-1], positive=True)
        connect = _endpoints(t, "connect")
        t.finish()
        for name, key in (("cmd_vel_key", cmd_key), ("pose_key", pose_key)):
            if key is None or (name == "cmd_vel_key" and driver != "ros2"):
                continue
            if key in keys:
                raise t.err(name, f"key {key!r} is already {keys[key]}")
            keys[key] = f"{t.path}.{name}"
        listed[agent] = RobotConfig(
            agent, driver, str(cmd_key), pose_key, pose_type, max_linear, max_angular, connect
        )
    root.finish()
    robots = tuple(
        listed.get(a.id)
        or RobotConfig(
            a.id, "sim", default_cmd_vel_key(a.id), None, POSE_STAMPED, a.u_max[0], a.u_max[-1]
        )
        for a in scenario.agents
    )
    return Deployment(robots, rate, command_timeout, pose_timeout, source)


def load_deployment(path: str | Path, scenario: Scenario) -> Deployment:
    """Read and check the deployment file at ``path`` for ``scenario``; :class:`ScenarioError`
    naming the file and field (also for a file that is missing or not TOML)."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ScenarioError("<file>", f"cannot read: {exc.strerror}", str(path)) from None
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError("<file>", f"not TOML: {exc}", str(path)) from None
    return parse_deployment(data, scenario, str(path))


def all_ros2(scenario: Scenario, **fields: object) -> Deployment:
    """Every robot of ``scenario`` on the ros2 driver with default keys (tests, quick starts)."""
    data = {"robots": [{"agent": a.id, "driver": "ros2"} for a in scenario.agents], **fields}
    return parse_deployment(data, scenario, "<all ros2>")
