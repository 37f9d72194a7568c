"""The robot driver's logic (robot_driver.driver.CommandGate, pure) and the deployment file."""

from __future__ import annotations

import math
import re
import subprocess
import sys
import textwrap
import tomllib
from pathlib import Path

import pytest

from stlfleet.planner.scenario import ScenarioError, load_scenario
from stlfleet.protocol.codec import encode
from stlfleet.protocol.keys import Keys
from stlfleet.protocol.messages import CmdVel, FleetStop, Pose
from stlfleet.robot_driver import deployment
from stlfleet.robot_driver.cdr import decode_twist
from stlfleet.robot_driver.deployment import all_ros2, load_deployment, parse_deployment
from stlfleet.robot_driver.driver import (
    CommandGate,
    RobotOutput,
    Ros2TwistOutput,
    clip_command,
    twist_to_u,
)
from stlfleet.robot_driver.process import DriverProcess

REPO = Path(__file__).resolve().parents[2]
VINEYARD = load_scenario(REPO / "scenarios" / "vineyard.toml")


def gate(**kw: float) -> CommandGate:
    g = CommandGate(max_linear=0.3, max_angular=0.5, command_timeout=0.5, pose_timeout=0.4, **kw)
    g.agent(True)
    return g


def test_commands_go_out_clipped_to_the_robots_limits() -> None:
    g = gate()
    g.pose(0.0)
    g.command((0.45, -0.9), 0.0)
    d = g.decide(0.1)
    assert d.reason == "ok" and d.u == (0.3, -0.5)
    g.command((0.1, math.nan), 0.2)
    assert g.decide(0.2).u == (0.1, 0.0)  # never a NaN to the wheels
    assert clip_command((0.9, -0.9), "single_integrator", 0.5, 0.1) == (0.5, -0.5)


def test_zero_until_the_first_command_and_when_it_goes_stale() -> None:
    g = gate()
    g.pose(0.0)
    assert g.decide(0.0).reason == "no_command"
    g.command((0.2, 0.1), 1.0)
    g.pose(1.3)
    assert g.decide(1.5).reason == "ok"
    stale = g.decide(1.51)  # 0.51 s old
    assert stale.reason == "stale_command" and stale.u == (0.0, 0.0)


def test_zero_when_the_pose_goes_stale_and_again_once_it_is_back() -> None:
    g = gate()
    g.pose(0.0)
    g.command((0.2, 0.1), 0.0)
    g.command((0.2, 0.1), 0.45)
    assert g.decide(0.45) == g.decide(0.45)
    assert g.decide(0.45).reason == "stale_pose"
    g.pose(0.46)
    assert g.decide(0.46).reason == "ok"


def test_a_held_robot_sends_zero_until_released() -> None:
    g = gate()
    g.pose(0.0)
    g.command((0.2, 0.1), 0.0)
    g.hold(True)
    assert g.decide(0.1).reason == "stopped" and g.decide(0.1).u == (0.0, 0.0)
    g.hold(False)
    assert g.decide(0.1).u == (0.2, 0.1)


def test_a_dead_agents_last_command_is_forgotten() -> None:
    g = gate()
    g.pose(0.0)
    g.command((0.2, 0.1), 0.0)
    g.agent(False)
    assert g.decide(0.1).reason == "agent_gone"
    g.agent(True)  # a restarted agent starts from zero, not from its predecessor's command
    assert g.decide(0.1).reason == "no_command"


def test_the_twist_a_unicycle_sends_is_the_command_the_sim_takes_back() -> None:
    sent: list[tuple[str, bytes]] = []
    Ros2TwistOutput(lambda k, b: sent.append((k, b)), "robot1/cmd_vel", "unicycle").send(
        (0.2, -0.3)
    )
    key, data = sent[0]
    assert key == "robot1/cmd_vel"
    lin, ang = decode_twist(data)
    assert (lin, ang) == ((0.2, 0.0, 0.0), (0.0, 0.0, -0.3))
    assert twist_to_u(lin, ang, "unicycle") == (0.2, -0.3)
    out = Ros2TwistOutput(lambda k, b: sent.append((k, b)), "k", "single_integrator")
    assert twist_to_u(*decode_twist(out.twist((0.1, 0.2))), "single_integrator") == (0.1, 0.2)


def test_the_shipped_deployment_drives_every_vineyard_robot_on_ros2() -> None:
    dep = load_deployment(REPO / "deployments" / "vineyard-ros2.toml", VINEYARD)
    assert [(r.agent, r.driver, r.cmd_vel_key) for r in dep.robots] == [
        (1, "ros2", "robot1/cmd_vel"),
        (2, "ros2", "robot2/cmd_vel"),
        (3, "ros2", "robot3/cmd_vel"),
    ]
    assert dep.rate == 10.0 and dep.robot(2).max_linear == 0.5  # the scenario's u_max


def test_robots_left_out_of_a_deployment_stay_on_the_simulator() -> None:
    dep = parse_deployment(
        {"robots": [{"agent": 2, "max_linear": 0.2, "connect": ["tcp/10.0.0.22:7447"]}]}, VINEYARD
    )
    assert dep.robot(2).connect == ("tcp/10.0.0.22:7447",)
    assert [r.driver for r in dep.robots] == ["sim", "ros2", "sim"]
    assert dep.by_driver("ros2")[0].max_linear == 0.2
    assert dep.rate == pytest.approx(1 / VINEYARD.dt)


@pytest.mark.parametrize(
    ("data", "where"),
    [
        ({"robots": [{"agent": 7}]}, "robots[0].agent: agent 7 is not in scenario"),
        ({"robots": [{"agent": 1}, {"agent": 1}]}, "robots[1].agent: agent 1 is listed twice"),
        ({"robots": [{"agent": 1, "driver": "ros1"}]}, "robots[0].driver: must be one of"),
        ({"robots": [{"agent": 1, "cmd_vel_key": "r/**"}]}, "robots[0].cmd_vel_key: must be"),
        ({"robots": [{"agent": 1, "cmd_vel_key": "a//b"}]}, "robots[0].cmd_vel_key: bad key"),
        ({"robots": [{"agent": 1, "max_linear": 0}]}, "robots[0].max_linear: must be > 0"),
        ({"robots": [{"agent": 1, "pose_type": "x"}]}, "robots[0].pose_type: must be one of"),
        ({"robots": [{"agent": 1, "speed": 1}]}, "robots[0].speed: unknown field"),
        ({"rate": "fast"}, "rate: expected a number"),
        ({"robots": [{"agent": 1, "connect": ["x"]}]}, "robots[0].connect[0]: bad endpoint"),
        ({"robots": [{"agent": 1, "connect": "tcp/a:1"}]}, "robots[0].connect: expected a list"),
        (
            {"robots": [{"agent": 1, "pose_key": "p"}, {"agent": 2, "pose_key": "p"}]},
            "robots[1].pose_key: key 'p' is already robots[0].pose_key",
        ),
    ],
)
def test_a_bad_deployment_names_the_field(data: dict, where: str) -> None:
    with pytest.raises(ScenarioError, match=r"^site\.toml: " + where.replace("[", r"\[")):
        parse_deployment(data, VINEYARD, "site.toml")


def test_a_missing_or_broken_file_is_named(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match="cannot read"):
        load_deployment(tmp_path / "nope.toml", VINEYARD)
    bad = tmp_path / "bad.toml"
    bad.write_text("rate = = 3")
    with pytest.raises(ScenarioError, match=r"bad\.toml: <file>: not TOML"):
        load_deployment(bad, VINEYARD)


def test_commands_refuse_a_bad_deployment_before_starting(tmp_path: Path) -> None:
    def stlfleet(*args: str) -> tuple[int, str]:
        argv = [sys.executable, "-m", "stlfleet", *args]
        r = subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=60)
        return r.returncode, " ".join(r.stderr.split())  # the console wraps long lines

    bad = tmp_path / "site.toml"
    bad.write_text('[[robots]]\nagent = 1\ncmd_vel_key = "robot1/*"\n')
    code, err = stlfleet("driver", "--id", "1", "-s", "vineyard", "--deployment", str(bad))
    assert code == 2 and "robots[0].cmd_vel_key: must be a concrete" in err
    shipped = str(REPO / "deployments" / "vineyard-ros2.toml")
    code, err = stlfleet("sim", "-s", "vineyard", "--deployment", shipped)  # lockstep: no Twist
    assert code == 2 and "need --mode realtime" in err
    code, err = stlfleet("driver", "--id", "1", "-s", "vineyard", "--kind", "sim")
    assert code == 2 and "--kind must be ros2" in err


class Recorder(RobotOutput):
    """A robot output that keeps what the driver sent."""

    def __init__(self) -> None:
        self.sent: list[tuple[float, ...]] = []

    def send(self, u: tuple[float, ...]) -> None:
        self.sent.append(u)


def test_the_driver_sends_a_new_command_at_once_and_repeats_only_when_due() -> None:
    now = [0.0]
    keys = Keys("drv")
    out = Recorder()
    proc = DriverProcess(
        VINEYARD, all_ros2(VINEYARD).robot(1), all_ros2(VINEYARD), keys, out, clock=lambda: now[0]
    )
    proc.on_liveliness(keys.alive_agent(1), True)
    proc.on_sample(keys.pose("agent1"), encode(Pose("agent1", 0.0, 1.0, 1.0, 0.0)))
    assert proc.tick(due=False).reason == "no_command"  # the agent appeared: sent at once
    proc.on_sample(keys.cmd_vel(1), encode(CmdVel(1, 0.0, 0, (0.9, 0.1))))
    proc.on_sample(keys.cmd_vel(2), b"garbage")  # another agent's key: dropped, counted
    d = proc.tick(due=False)
    assert d.reason == "ok" and out.sent[-1] == (0.5, 0.1)  # clipped to the scenario's 0.5
    assert proc.tick(due=False) is None  # nothing new, not due: nothing sent
    now[0] = 0.6  # the command is stale now
    assert proc.tick(due=True).reason == "stale_command" and out.sent[-1] == (0.0, 0.0)
    proc.on_liveliness(keys.alive_agent(1), False)
    assert proc.tick(due=False).reason == "agent_gone"
    proc.shutdown()
    assert out.sent[-3:] == [(0.0, 0.0)] * 3
    assert sum(proc.drops.counts().values()) == 1


def test_a_fleet_stop_holds_the_robot_at_zero_until_the_resume() -> None:
    """The driver obeys the console's stop itself (``<fleet>/human/stop``), whatever its agent
    still sends: zero from the stop on, the agent's commands again after the resume."""
    keys = Keys("drv")
    out = Recorder()
    dep = all_ros2(VINEYARD)
    proc = DriverProcess(VINEYARD, dep.robot(1), dep, keys, out, clock=lambda: 0.0)
    proc.on_liveliness(keys.alive_agent(1), True)
    proc.on_sample(keys.pose("agent1"), encode(Pose("agent1", 0.0, 1.0, 1.0, 0.0)))
    proc.on_sample(keys.cmd_vel(1), encode(CmdVel(1, 0.0, 0, (0.3, 0.1))))
    assert proc.tick(due=False).reason == "ok"
    proc.on_sample(keys.stop(), encode(FleetStop("s1", 1.0, True)))
    proc.on_sample(keys.cmd_vel(1), encode(CmdVel(1, 0.0, 1, (0.3, 0.1))))
    assert proc.tick(due=False).reason == "stopped" and out.sent[-1] == (0.0, 0.0)
    proc.on_sample(keys.stop(), encode(FleetStop("s2", 2.0, False)))
    assert proc.tick(due=False).reason == "ok" and out.sent[-1] == (0.3, 0.1)
    proc.on_sample(keys.stop(), encode(Pose("agent1", 0.0, 1.0, 1.0, 0.0)))  # wrong type: dropped
    proc.tick(due=False)
    assert sum(proc.drops.counts().values()) == 1


def test_the_documented_deployments_parse() -> None:
    readme = (REPO / "README.md").read_text()
    block = re.search(r"```toml\n(.*?)```", readme, re.S)
    assert block is not None
    assert deployment.__doc__ is not None
    example = deployment.__doc__.split("::")[1].split("Robots the file")[0]
    for text in (block[1], textwrap.dedent(example)):
        robot = parse_deployment(tomllib.loads(text), VINEYARD).robot(1)
        assert (robot.driver, robot.cmd_vel_key) == ("ros2", "robot1/cmd_vel")
        assert robot.max_linear == 0.3 and robot.connect == ("tcp/10.0.0.21:7447",)


def test_a_command_ages_from_its_step_not_from_its_arrival() -> None:
    """An agent that overran sends a command computed for a step long past: the driver judges
    its age by mission time (the robot's newest pose), so it goes out as zero at once."""
    keys = Keys("drv")
    out = Recorder()
    dep = all_ros2(VINEYARD)
    proc = DriverProcess(VINEYARD, dep.robot(1), dep, keys, out, clock=lambda: 100.0)
    proc.on_liveliness(keys.alive_agent(1), True)
    proc.on_sample(keys.pose("agent1"), encode(Pose("agent1", 5.0, 1.0, 1.0, 0.0)))
    proc.on_sample(keys.cmd_vel(1), encode(CmdVel(1, 4.95, 49, (0.3, 0.1))))  # 50 ms old: fresh
    assert proc.tick(due=False).reason == "ok"
    proc.on_sample(keys.cmd_vel(1), encode(CmdVel(1, 4.7, 47, (0.3, 0.1))))  # 0.3 s: too old
    assert proc.tick(due=False).reason == "stale_command" and out.sent[-1] == (0.0, 0.0)
