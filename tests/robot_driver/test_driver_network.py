"""``stlfleet driver --kind ros2`` in its own OS process on real Zenoh (loopback, multicast off):
the Twist CDR it publishes on the robot's key, read back through the test's own Zenoh session
and decoded by pycdr2 as well; the watchdog (stale pose, stale command, dead agent) and the
zero it sends at shutdown."""

from __future__ import annotations

import itertools
import queue
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Callable
from pathlib import Path

import pytest

from stlfleet.protocol.keys import Keys
from stlfleet.protocol.messages import CmdVel, Pose
from stlfleet.protocol.transport import TransportOptions, ZenohBus
from stlfleet.robot_driver.cdr import decode_twist
from tests.robot_driver.test_cdr import Twist
from tests.support import REPO, free_port

pytestmark = pytest.mark.network

KEY = "site/bot-one/cmd_vel"  # not the default: an rmw_zenoh-style key given in the deployment
RATE = 20.0
TIMEOUT = 0.3  # s, command and pose
DEPLOYMENT = f"""
rate = {RATE}
command_timeout = {TIMEOUT}
pose_timeout = {TIMEOUT}
[[robots]]
agent = 1
cmd_vel_key = "{KEY}"
max_linear = 0.3
"""


class Fleet:
    """The test's side: an agent-to-be (token, CmdVel), the gateway's poses, the robot's ear."""

    def __init__(self, bus: ZenohBus, keys: Keys) -> None:
        self.bus, self.keys = bus, keys
        self.twists: queue.Queue[tuple[float, bytes]] = queue.Queue()
        bus.subscribe(KEY, lambda _k, b: self.twists.put((time.monotonic(), b)))
        self.token = None
        self.step = 0

    def live(self, alive: bool) -> None:
        if alive and self.token is None:
            self.token = self.bus.declare_token(self.keys.alive_agent(1))
        elif not alive and self.token is not None:
            self.token.undeclare()
            self.token = None

    def drive(self, seconds: float, *, pose: bool = True, cmd: bool = True) -> list[tuple]:
        """Publish at 20 Hz for ``seconds``; the (arrival, linear, angular) twists seen."""
        seen = []
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.step += 1
            if pose:
                self.bus.publish(self.keys.pose("agent1"), Pose("agent1", self.step / 10, 1, 1, 0))
            if cmd:
                self.bus.publish(
                    self.keys.cmd_vel(1), CmdVel(1, self.step / 10, self.step, (0.45, 0.2))
                )
            time.sleep(0.05)
            seen += self.take()
        return seen

    def take(self) -> list[tuple]:
        out = []
        while True:
            try:
                t, data = self.twists.get_nowait()
            except queue.Empty:
                return out
            lin, ang = decode_twist(data)
            other = Twist.deserialize(data)  # pycdr2 reads the same bytes the same way
            assert (other.linear.x, other.angular.z) == (lin[0], ang[2])
            out.append((t, lin, ang))


def moving(tw: tuple) -> bool:
    return tw[1][0] != 0.0 or tw[2][2] != 0.0


def first_zero_after(seen: list[tuple], t0: float) -> float:
    zeros = [t for t, *rest in seen if t >= t0 and not moving((t, *rest))]
    assert zeros, "the driver never sent zero"
    return zeros[0] - t0


def test_twist_on_the_robots_key_with_the_watchdog(tmp_path: Path) -> None:
    dep = tmp_path / "site.toml"
    dep.write_text(DEPLOYMENT)
    keys = Keys(f"test-{uuid.uuid4().hex[:12]}")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    opts = TransportOptions(listen=(endpoint,), multicast_scouting=False)
    with ZenohBus(opts) as bus:
        fleet = Fleet(bus, keys)
        proc = subprocess.Popen(
            [sys.executable, "-m", "stlfleet", "driver", "--id", "1", "-s", "vineyard",
             "--deployment", str(dep), "--fleet", keys.fleet, "--connect", endpoint,
             "--no-multicast"],
            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        )  # fmt: skip
        try:
            _run(fleet, proc.poll)
            t_stop = time.monotonic()
            proc.send_signal(signal.SIGTERM)
            assert proc.wait(10) == 0
            time.sleep(0.2)
            last = fleet.take()
        finally:
            if proc.poll() is None:
                proc.kill()
            out = proc.communicate()[0]
    assert last and all(not moving(tw) for tw in last if tw[0] >= t_stop), out
    assert "sending zero" in out and "dropped 1" in out, out


def _run(fleet: Fleet, poll: Callable[[], int | None]) -> None:
    deadline = time.monotonic() + 30
    while not fleet.take():  # the driver is up: zero while no agent is live
        assert poll() is None and time.monotonic() < deadline, "no Twist from the driver"
        time.sleep(0.05)
    seen = fleet.drive(0.5, pose=True, cmd=True)
    assert seen and not any(moving(tw) for tw in seen)  # no agent token: zero
    fleet.live(True)
    seen = fleet.drive(1.0)
    on = [tw for tw in seen if moving(tw)]
    assert on, "the driver never followed the agent"
    assert {(tw[1][0], tw[2][2]) for tw in on} == {(0.3, 0.2)}  # clipped to max_linear
    gaps = [b[0] - a[0] for a, b in itertools.pairwise(seen)]
    rate = (len(seen) - 1) / (seen[-1][0] - seen[0][0])
    print(f"\ndriver: {rate:.1f} Hz (asked {RATE}); longest gap {max(gaps) * 1e3:.0f} ms")
    # a malformed command is dropped and counted; the driver goes on
    fleet.bus.publish_bytes(fleet.keys.cmd_vel(1), b"\x93not msgpack")
    for what, kwargs in (
        ("pose", {"pose": False}),
        ("command", {"cmd": False}),
    ):
        fleet.drive(0.5)
        t0 = time.monotonic()
        seen = fleet.drive(1.0, **kwargs)
        dt = first_zero_after(seen, t0)
        print(f"driver: zero {dt * 1e3:.0f} ms after the last {what}")
        assert not any(moving(tw) for tw in seen if tw[0] > t0 + 1.0)
    fleet.drive(0.5)
    t0 = time.monotonic()
    fleet.live(False)  # the agent's token goes (as a killed process's does)
    seen = fleet.drive(1.2)
    dt = first_zero_after(seen, t0)
    print(f"driver: zero {dt * 1e3:.0f} ms after the agent's token went")
    assert not any(moving(tw) for tw in seen if tw[0] > t0 + 1.0)
    fleet.live(True)
    assert any(moving(tw) for tw in fleet.drive(0.8))
