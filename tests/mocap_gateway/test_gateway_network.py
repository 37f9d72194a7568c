"""The stlfleet mocap gateway end to end: ``gateway_main`` in its own OS process, real Zenoh.

Loopback only: explicit ``tcp/127.0.0.1:<free port>`` endpoints, multicast scouting off, a
unique fleet prefix per test. The test process listens; the gateway connects to it.
"""

from __future__ import annotations

import itertools
import json
import math
import queue
import signal
import socket
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import msgpack
import pytest

from stlfleet.protocol.codec import decode
from stlfleet.protocol.keys import Keys
from stlfleet.protocol.messages import SCHEMA_VERSION, Pose, RawPose
from stlfleet.protocol.transport import TransportOptions, ZenohBus
from tests.mocap_gateway.qtm_server import FakeBody, FakeQTMServer
from tests.support import PythonChild

REPO = Path(__file__).resolve().parents[2]
SCENARIO = REPO / "scenarios" / "vineyard.toml"

GATEWAY_CHILD = """
import json, logging, sys
logging.basicConfig(
    level=logging.INFO, stream=sys.stdout, format="%(name)s %(levelname)s %(message)s"
)
import dataclasses
from stlfleet.mocap_gateway.gateway import FeedOptions, gateway_main
from stlfleet.planner.scenario import load_scenario
from stlfleet.protocol.transport import TransportOptions
args = json.loads(sys.argv[1])
scenario = load_scenario(args.pop("scenario_path"))
transport = TransportOptions(**args.pop("transport"))
feed = {f.name: args.pop(f.name) for f in dataclasses.fields(FeedOptions) if f.name in args}
sys.exit(gateway_main(scenario, transport=transport, feed_options=FeedOptions(**feed), **args))
"""


def free_endpoint() -> str:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def fresh_keys() -> Keys:
    return Keys(f"test-{uuid.uuid4().hex[:12]}")


def quat(theta: float) -> tuple[float, float, float, float]:
    return (math.cos(theta / 2), 0.0, 0.0, math.sin(theta / 2))


class Gateway(PythonChild):
    """The gateway process (see tests.support)."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(GATEWAY_CHILD, json.dumps(kwargs), name="gateway")


@pytest.fixture
def spawn() -> Iterator[Callable[..., Gateway]]:
    children: list[Gateway] = []

    def start(**kwargs: Any) -> Gateway:
        child = Gateway(**kwargs)
        children.append(child)
        return child

    yield start
    for child in children:
        child.close()


def loopback_bus(endpoint: str) -> ZenohBus:
    return ZenohBus(TransportOptions(listen=(endpoint,), multicast_scouting=False))


def gateway_args(keys: Keys, endpoint: str, source: str, **extra: Any) -> dict[str, Any]:
    return {
        "scenario_path": str(SCENARIO),
        "source": source,
        "fleet": keys.fleet,
        "transport": {
            "connect": [endpoint],
            "listen": ["tcp/127.0.0.1:0"],
            "multicast_scouting": False,
        },
        "log_interval": 1.0,
        **extra,
    }


def subscribe_poses(bus: ZenohBus, keys: Keys) -> queue.Queue[tuple[str, Pose]]:
    out: queue.Queue[tuple[str, Pose]] = queue.Queue()
    bus.subscribe(keys.poses(), lambda k, p: out.put((k, decode(p, Pose))))
    return out


def drain(q: queue.Queue[tuple[str, Pose]], seconds: float) -> list[tuple[str, Pose]]:
    got = []
    deadline = time.monotonic() + seconds
    while (left := deadline - time.monotonic()) > 0:
        try:
            got.append(q.get(timeout=left))
        except queue.Empty:
            break
    return got


def nan_raw_pose(body: str, t: float) -> bytes:
    """A RawPose with a NaN coordinate, packed by hand: the codec refuses to encode one."""
    return msgpack.packb(
        {
            "v": SCHEMA_VERSION,
            "type": "RawPose",
            "body": {
                "body": body,
                "t": t,
                "position": [math.nan, 1.0, 0.0],
                "quaternion": [1.0, 0.0, 0.0, 0.0],
                "valid": True,
                "frame": 0,
            },
        }
    )


@pytest.mark.network
@pytest.mark.timeout(15)
def test_sim_gateway_publishes_only_good_poses_and_survives_bad_input(
    spawn: Callable[..., Gateway],
) -> None:
    keys = fresh_keys()
    endpoint = free_endpoint()
    with loopback_bus(endpoint) as bus:
        poses = subscribe_poses(bus, keys)
        gw = spawn(**gateway_args(keys, endpoint, "sim"))
        gw.expect("mocap_gateway: running source=sim", timeout=10.0)
        assert bus.wait_for_peers(1, timeout=5.0)

        # warm up: good samples until the first pose comes back (declarations propagate async)
        t = 1.0
        deadline = time.monotonic() + 5.0
        while True:
            bus.publish(keys.mocap_raw("agent1"), RawPose("agent1", t, (1.0, 2.0, 0.0), quat(0.3)))
            try:
                key, first = poses.get(timeout=0.05)
                break
            except queue.Empty:
                t += 0.01
                assert time.monotonic() < deadline, f"no pose came back; {gw.lines}"
        assert key == keys.pose("agent1")
        assert (first.x, first.y, first.theta) == pytest.approx((1.0, 2.0, 0.3))
        drain(poses, 0.1)  # late warm-up replies

        t += 0.1
        bus.publish_bytes(keys.mocap_raw("agent2"), nan_raw_pose("agent2", t))
        bus.publish(
            keys.mocap_raw("agent3"),
            RawPose("agent3", t, (1.0, 1.0, 0.0), (1.0, 0.0, 0.0, 0.0), valid=False),
        )
        bus.publish(keys.mocap_raw("agent2"), RawPose("agent2", t, (10.0, 10.0, 0.0), quat(0.0)))
        bus.publish_bytes(keys.mocap_raw("agent1"), b"\xc1\xc1 not msgpack")
        bus.publish(keys.mocap_raw("agent3"), RawPose("agent1", t, (1.0, 1.0, 0.0), quat(0.0)))
        bus.publish(
            keys.mocap_raw("agent2"), RawPose("agent2", t, (1.0, 1.0, 0.0), quat(math.pi / 2))
        )
        bus.publish(keys.mocap_raw("human"), RawPose("human", t, (3.5, 4.4, 1.7), quat(-2.0)))
        bus.publish(
            keys.mocap_raw("agent1"), RawPose("agent1", t + 0.05, (1.01, 2.0, 0.0), quat(-0.7))
        )

        got: list[tuple[str, Pose]] = []
        deadline = time.monotonic() + 5.0
        while not any(p.body == "agent1" for _k, p in got) and time.monotonic() < deadline:
            got += drain(poses, 0.1)
        got += drain(poses, 0.3)  # anything that should not be there has time to show up

        by_body = {p.body: (k, p) for k, p in got}
        assert sorted(p.body for _k, p in got) == ["agent1", "agent2", "human"], got
        for body, (k, _p) in by_body.items():
            assert k == keys.pose(body)
        a1, a2, hu = by_body["agent1"][1], by_body["agent2"][1], by_body["human"][1]
        assert (a1.t, a1.x, a1.y, a1.theta) == pytest.approx((t + 0.05, 1.01, 2.0, -0.7))
        assert (a2.x, a2.y, a2.theta) == pytest.approx((1.0, 1.0, math.pi / 2))
        assert (hu.x, hu.y, hu.theta) == pytest.approx((3.5, 4.4, -2.0))

        assert gw.proc.poll() is None, f"gateway died: {gw.lines}"
        gw.proc.send_signal(signal.SIGTERM)
        assert gw.finish() == 0, gw.lines

    final = next(line for line in gw.lines if "(final)" in line)
    for reason in ("wrong_key 1", "malformed 1", "non_finite 1", "outside_arena 1"):
        assert reason in final, final
    assert "untracked 1" in final, final
    assert "dropped 5:" in final, final
    assert any("SIGTERM received" in line for line in gw.lines)
    # logged once per (reason, body)
    assert sum("dropping non_finite" in line for line in gw.lines) == 1


@pytest.mark.network
@pytest.mark.timeout(15)
def test_replay_gateway_publishes_the_recording_and_exits_at_its_end(
    spawn: Callable[..., Gateway], tmp_path: Path
) -> None:
    csv = tmp_path / "trajectories.csv"
    rows = ["t,body,x,y,theta"]
    for k in range(31):  # 3 s at 10 Hz, played at 2× → 1.5 s
        rows.append(f"{0.1 * k:.3f},agent1,{0.5 + 0.02 * k:.5f},2.30000,{0.05 * k:.5f}")
        rows.append(f"{0.1 * k:.3f},human,3.50000,4.40000,-2.00000")
    csv.write_text("\n".join(rows) + "\n", encoding="utf-8")

    keys = fresh_keys()
    endpoint = free_endpoint()
    with loopback_bus(endpoint) as bus:
        poses = subscribe_poses(bus, keys)
        gw = spawn(**gateway_args(keys, endpoint, "replay", replay_file=str(csv), speed=2.0))
        gw.expect("mocap_gateway: running source=replay", timeout=10.0)
        rc = gw.finish(timeout=8.0)
        got = drain(poses, 0.3)
    assert rc == 0, gw.lines

    a1 = [p for _k, p in got if p.body == "agent1"]
    assert len(a1) >= 20, f"{len(a1)} agent1 poses; {gw.lines}"  # the first may precede the sub
    last = a1[-1]
    assert (last.t, last.x, last.y, last.theta) == pytest.approx((3.0, 1.1, 2.3, 1.5))
    for p in a1:
        k = round(p.t / 0.1)
        assert (p.x, p.theta) == pytest.approx((0.5 + 0.02 * k, 0.05 * k))
    assert any(p.body == "human" and p.theta == pytest.approx(-2.0) for _k, p in got)
    final = next(line for line in gw.lines if "(final)" in line)
    assert "published 62" in final and "dropped 0" in final, final


@pytest.mark.network
@pytest.mark.timeout(15)
def test_qualisys_gateway_maps_bodies_and_converts_units(spawn: Callable[..., Gateway]) -> None:
    """The gateway process streams from a fake QTM on loopback: a mapped body name, mm → m,
    heading from QTM's rotation matrix, an untracked body dropped."""
    bodies = [
        FakeBody("Robot One", 900.0, 1250.0, 50.0, yaw=2.2),
        FakeBody("human", 3500.0, 4400.0, 1700.0, yaw=-1.0),
        FakeBody("agent3", 0.0, 0.0, tracked=False),
    ]
    keys = fresh_keys()
    endpoint = free_endpoint()
    with FakeQTMServer(bodies, rate=100.0) as qtm, loopback_bus(endpoint) as bus:
        poses = subscribe_poses(bus, keys)
        gw = spawn(
            **gateway_args(
                keys,
                endpoint,
                "qualisys",
                qtm_host="127.0.0.1",
                qtm_port=qtm.port,
                qtm_frequency=50.0,
                body_map=["Robot One=agent1"],
                rate_limit=20.0,
            )
        )
        gw.expect("streaming 6D from QTM", timeout=10.0)
        got: list[tuple[str, Pose]] = []
        deadline = time.monotonic() + 6.0
        while len({p.body for _k, p in got}) < 2 and time.monotonic() < deadline:
            got += drain(poses, 0.1)
        got += drain(poses, 1.0)
        assert gw.proc.poll() is None, gw.lines
        gw.proc.send_signal(signal.SIGINT)
        assert gw.finish() == 0, gw.lines

    assert {p.body for _k, p in got} == {"agent1", "human"}
    a1 = [p for _k, p in got if p.body == "agent1"]
    assert (a1[-1].x, a1[-1].y, a1[-1].theta) == pytest.approx((0.9, 1.25, 2.2), abs=1e-6)
    hu = [p for _k, p in got if p.body == "human"][-1]
    assert (hu.x, hu.y, hu.theta) == pytest.approx((3.5, 4.4, -1.0), abs=1e-6)
    # 50 Hz from QTM, at most 20 Hz per body out
    rates = [b.t - a.t for a, b in itertools.pairwise(a1)]
    assert min(rates) >= 0.05 - 1e-6
    final = next(line for line in gw.lines if "(final)" in line)
    assert "untracked" in final and "throttled" in final, final
