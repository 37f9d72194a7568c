"""The gateway's ros2 source: geometry_msgs/msg/PoseStamped and nav_msgs/msg/Odometry CDR from
Zenoh keys to fleet poses — on the memory bus, and as ``stlfleet gateway --source ros2`` in its
own process on real Zenoh (loopback) with the keys of a deployment file."""

from __future__ import annotations

import math
import queue
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import pytest

from stlfleet.mocap_gateway.gateway import Gateway, PoseFilter
from stlfleet.mocap_gateway.ros2 import PoseTopic, Ros2PoseSource
from stlfleet.mocap_gateway.sources import MocapSample, SourceDrop
from stlfleet.protocol.bus import MemoryBus
from stlfleet.protocol.codec import decode
from stlfleet.protocol.keys import Keys
from stlfleet.protocol.messages import Pose
from stlfleet.protocol.transport import TransportOptions, ZenohBus
from stlfleet.robot_driver.cdr import ODOMETRY, POSE_STAMPED, encode_odometry, encode_pose_stamped
from tests.support import REPO, free_port


def yaw(theta: float) -> tuple[float, float, float, float]:
    return (math.cos(theta / 2), 0.0, 0.0, math.sin(theta / 2))


def test_pose_messages_become_samples_and_poses() -> None:
    bus = MemoryBus()
    source = Ros2PoseSource(
        bus,
        [
            PoseTopic("robot1/pose", "agent1", POSE_STAMPED),
            PoseTopic("robot2/odom", "agent2", ODOMETRY),
        ],
        mission_clock=iter([1.0, 1.1, 1.2]).__next__,
    )
    stop = threading.Event()
    items = source.samples(stop)
    assert next(items) is None  # subscribed, nothing yet
    bus.publish_bytes("robot1/pose", encode_pose_stamped(0.0, (1.0, 2.0, 0.0), yaw(0.5)))
    bus.publish_bytes("robot2/odom", encode_odometry(0.0, (0.5, 0.9, 0.0), yaw(-1.0)))
    bus.publish_bytes("robot1/pose", b"\x00\x01\x00\x00 not a pose")
    got = [next(items) for _ in range(3)]
    stop.set()
    items.close()
    a, b, bad = got
    assert isinstance(a, MocapSample) and (a.body, a.t, a.position[:2]) == (
        "agent1",
        1.0,
        (1.0, 2.0),
    )
    assert isinstance(b, MocapSample) and (b.body, b.t) == ("agent2", 1.1)
    assert isinstance(bad, SourceDrop) and (bad.reason, bad.key) == ("bad_cdr", "robot1/pose")
    published: list[Pose] = []
    gw = Gateway(PoseFilter(bodies={"agent1", "agent2"}), published.append)
    for item in (a, b):
        gw.handle(item)
    assert [round(p.theta, 6) for p in published] == [0.5, -1.0]
    with pytest.raises(ValueError, match="pose type"):
        PoseTopic("k", "agent1", "geometry_msgs/msg/Twist")


@pytest.mark.network
@pytest.mark.timeout(40)
def test_gateway_process_reads_ros2_poses_from_the_deployments_keys(tmp_path: Path) -> None:
    dep = tmp_path / "site.toml"
    dep.write_text(
        '[[robots]]\nagent = 1\npose_key = "robot1/pose"\n'
        '[[robots]]\nagent = 2\npose_key = "robot2/odom"\npose_type = "nav_msgs/msg/Odometry"\n'
    )
    keys = Keys(f"test-{uuid.uuid4().hex[:12]}")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    got: queue.Queue[tuple[str, bytes]] = queue.Queue()
    with ZenohBus(TransportOptions(listen=(endpoint,), multicast_scouting=False)) as bus:
        bus.subscribe(keys.poses(), lambda k, p: got.put((k, p)))
        proc = subprocess.Popen(
            [sys.executable, "-m", "stlfleet", "gateway", "-s", "vineyard", "--source", "ros2",
             "--deployment", str(dep), "--fleet", keys.fleet, "--connect", endpoint,
             "--no-multicast"],
            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        )  # fmt: skip
        poses: dict[str, Pose] = {}
        try:
            deadline = time.monotonic() + 30
            x = 1.0
            while len(poses) < 2 and time.monotonic() < deadline:
                assert proc.poll() is None, proc.communicate()[0]
                x += 0.005
                bus.publish_bytes("robot1/pose", encode_pose_stamped(0, (x, 2.0, 0.0), yaw(0.3)))
                bus.publish_bytes("robot2/odom", encode_odometry(0, (0.5, x, 0.0), yaw(2.0)))
                time.sleep(0.05)
                while not got.empty():
                    _key, payload = got.get()
                    pose = decode(payload, Pose)
                    poses[pose.body] = pose
        finally:
            proc.terminate()
            out = proc.communicate(timeout=10)[0]
    assert set(poses) == {"agent1", "agent2"}, out
    assert poses["agent1"].theta == pytest.approx(0.3) and poses["agent1"].y == pytest.approx(2.0)
    assert poses["agent2"].theta == pytest.approx(2.0) and poses["agent2"].x == pytest.approx(0.5)
