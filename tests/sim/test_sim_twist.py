"""The simulator as a ROS 2 robot: robots named in ``twist_keys`` move by the
``geometry_msgs/msg/Twist`` CDR on their key and ignore their agent's CmdVel (SimProcess
in-process, no network)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from stlfleet.planner.scenario import load_scenario
from stlfleet.protocol.codec import encode
from stlfleet.protocol.keys import Keys
from stlfleet.protocol.messages import CmdVel
from stlfleet.robot_driver.cdr import encode_twist
from stlfleet.sim.process import SimProcess

SCENARIO = load_scenario(Path(__file__).resolve().parents[2] / "scenarios" / "vineyard.toml")
KEYS = Keys("twist-test")


def sim(**kwargs: object) -> SimProcess:
    return SimProcess(SCENARIO, KEYS, lambda _k, _p: None, rng=np.random.default_rng(0), **kwargs)  # type: ignore[arg-type]


def test_twist_drives_the_robot_and_its_agents_cmd_vel_is_ignored() -> None:
    s = sim(mode="realtime", twist_keys={1: "robot1/cmd_vel"})
    s.on_twist("robot1/cmd_vel", encode_twist((0.3, 0.0, 0.0), (0.0, 0.0, -0.2)))
    s.on_cmd_vel(KEYS.cmd_vel(1), encode(CmdVel(1, 0.0, 0, (0.5, 0.5))))
    s.on_cmd_vel(KEYS.cmd_vel(2), encode(CmdVel(2, 0.0, 0, (0.1, 0.1))))
    s.pump()
    assert tuple(s.plant.robots[1].u) == (0.3, -0.2)
    assert tuple(s.plant.robots[2].u) == (0.1, 0.1)  # robot 2 is still the sim's own
    x0 = s.plant.robots[1].x.copy()
    s.plant.advance(0.0, 0.1)
    assert s.plant.robots[1].x[0] - x0[0] == pytest.approx(0.03, abs=1e-3)
    assert sum(s.drops.counts().values()) == 0


def test_bytes_that_are_not_a_twist_are_dropped_and_counted() -> None:
    s = sim(mode="realtime", twist_keys={3: "site/r3/cmd_vel"})
    s.on_twist("site/r3/cmd_vel", b"\x00\x01\x00\x00short")
    s.pump()
    assert s.drops.counts() == {("bad_cdr", "site/r3/cmd_vel"): 1}
    assert tuple(s.plant.robots[3].u) == (0.0, 0.0)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"mode": "lockstep", "twist_keys": {1: "r/cmd_vel"}}, "need mode 'realtime'"),
        ({"mode": "realtime", "twist_keys": {9: "r/cmd_vel"}}, r"agents \[9\] are not in"),
    ],
)
def test_twist_input_needs_real_time_and_known_agents(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        sim(**kwargs)
