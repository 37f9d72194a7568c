"""The stlfleet NatNet (OptiTrack) source against a local NatNet server on 127.0.0.1 (unicast):
the packet layout (read back by the ``natnet`` package as a second reader), names from the data
descriptions, frames to samples, untracked bodies, malformed packets, and a server restart."""

from __future__ import annotations

import math
import queue
import struct
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable

import pytest
from natnet.data_descriptions import DataDescriptions
from natnet.data_frame import DataFrame
from natnet.packet_buffer import PacketBuffer
from natnet.version import Version

from stlfleet.mocap_gateway import natnet as nn
from stlfleet.mocap_gateway.gateway import PoseFilter
from stlfleet.mocap_gateway.sources import MocapSample, SourceDrop, SourceItem
from stlfleet.planner.scenario import Arena
from stlfleet.protocol.codec import decode
from stlfleet.protocol.keys import Keys
from stlfleet.protocol.messages import Pose
from stlfleet.protocol.transport import TransportOptions, ZenohBus
from tests.mocap_gateway.natnet_server import FakeNatNetServer, NatBody
from tests.support import REPO, free_port

VERSIONS = [(3, 1), (4, 0), (4, 1)]


def bodies() -> list[NatBody]:
    return [
        NatBody(3, "agent1", 0.5, 2.3, yaw=0.0),
        NatBody(5, "agent2", 0.5, 0.9, yaw=math.pi / 2, velocity=(0.1, 0.0)),
        NatBody(9, "human", 3.5, 4.4, z=1.7, yaw=-2.0, tracked=False),
    ]


@pytest.mark.parametrize("version", VERSIONS)
def test_frames_and_descriptions_read_as_the_natnet_package_reads_them(version: tuple) -> None:
    server = FakeNatNetServer(bodies(), version=version, rate=1.0)
    try:
        frame, rbs = nn.parse_frame(server.frame_payload(2.0), version)
        names = nn.parse_model_def(server.model_def(), version)
        app, _server, got_version = nn.parse_server_info(server.server_info())
    finally:
        server.close()
    assert (app, got_version) == ("Motive", version)
    assert names == {3: "agent1", 5: "agent2", 9: "human"}
    ref = DataFrame.read_from_buffer(
        PacketBuffer(server.frame_payload(2.0)), Version(*version, 0, 0)
    )
    assert ref.suffix.timestamp == 2.0  # the whole frame parses: the layout is NatNet's
    assert frame == ref.prefix.frame_number
    for ours, theirs in zip(rbs, ref.rigid_bodies, strict=True):
        assert ours.id == theirs.id_num and ours.position == theirs.pos
        qx, qy, qz, qw = theirs.rot
        assert ours.quaternion == (qw, qx, qy, qz) and ours.valid == theirs.tracking_valid
    assert rbs[1].position[0] == pytest.approx(0.7)  # moved 0.1 m/s for 2 s
    assert [b.valid for b in rbs] == [True, True, False]
    if version >= (4, 1):  # natnet 0.3 reads 4.1 descriptions (with their byte sizes) too
        descs = DataDescriptions.read_from_buffer(
            PacketBuffer(server.model_def()), Version(*version, 0, 0)
        )
        assert {d.id_num: d.name for d in descs.rigid_bodies} == names


@pytest.mark.parametrize(
    "payload",
    [b"", b"\x01\x00\x00\x00", struct.pack("<iii", 1, -5, 0), struct.pack("<ii", 0, 1) + b"noend"],
)
def test_truncated_or_corrupt_frames_raise_natnet_error(payload: bytes) -> None:
    with pytest.raises(nn.NatNetError):
        nn.parse_frame(payload, (3, 1))
    with pytest.raises(nn.NatNetError, match="not supported"):
        nn.parse_frame(payload, (2, 9))
    with pytest.raises(nn.NatNetError):
        nn.split_packet(b"\x07\x00\xff\x00abc")


def collect(source: nn.NatNetSource, until: Callable[[list], bool], timeout: float) -> list:
    stop = threading.Event()
    items: list[SourceItem] = []
    deadline = time.monotonic() + timeout
    for item in source.samples(stop):
        if item is not None:
            items.append(item)
        if until(items) or time.monotonic() > deadline:
            stop.set()
    return items


def samples(items: list, body: str | None = None) -> list[MocapSample]:
    return [i for i in items if isinstance(i, MocapSample) and (body is None or i.body == body)]


@pytest.mark.timeout(20)
@pytest.mark.parametrize("version", [(3, 1), (4, 1)])
def test_natnet_source_streams_named_bodies_to_poses(version: tuple) -> None:
    server = FakeNatNetServer(bodies(), version=version)
    clock = iter(range(10**6))
    source = nn.NatNetSource("127.0.0.1", server.port, mission_clock=lambda: next(clock) * 0.01)
    try:
        items = collect(source, lambda it: len(samples(it, "agent2")) >= 20, timeout=10)
        server.extra.append(b"\x07\x00\x10\x00" + b"\xff" * 16)  # a corrupt frame
        items += collect(source, lambda it: any(isinstance(i, SourceDrop) for i in it), 5)
    finally:
        server.close()
    assert nn.NAT_CONNECT in server.requests and nn.NAT_REQUEST_MODELDEF in server.requests
    assert source.version == version and source.connections >= 1
    named = samples(items[-30:])
    assert {s.body for s in named} == {"agent1", "agent2", "human"}
    assert [d.reason for d in items if isinstance(d, SourceDrop)] == ["bad_packet"]
    f = PoseFilter(arena=Arena(3.8, 4.6), bodies={"agent1", "agent2", "human"})
    poses = [f.accept(s) for s in samples(items, "agent2")]
    last = [p for p in poses if isinstance(p, Pose)][-1]
    assert last.theta == pytest.approx(math.pi / 2, abs=1e-5) and last.x > 0.5
    human = samples(items, "human")[-1]
    assert not human.valid and f.accept(human).reason == "untracked"


@pytest.mark.timeout(30)
def test_natnet_source_survives_a_server_restart(caplog: pytest.LogCaptureFixture) -> None:
    server = FakeNatNetServer(bodies(), version=(4, 1))
    port = server.port
    source = nn.NatNetSource("127.0.0.1", port, stall_timeout=0.5, backoff_initial=0.1)
    stop = threading.Event()
    got: list[SourceItem] = []
    restarted_at = None
    try:
        deadline = time.monotonic() + 20
        for item in source.samples(stop):
            if item is not None:
                got.append(item)
            n = len(samples(got, "agent1"))
            if restarted_at is None and n >= 10:
                server.close()  # Motive goes away: its clients with it
                time.sleep(1.0)
                server = FakeNatNetServer(bodies()[:1], port=port, version=(3, 1))
                restarted_at = len(got)
            if restarted_at is not None and len(samples(got[restarted_at:], "agent1")) >= 10:
                break
            if time.monotonic() > deadline:
                break
    finally:
        stop.set()
        server.close()
    after = samples(got[restarted_at or 0 :], "agent1")
    assert restarted_at is not None and len(after) >= 10, caplog.text
    assert source.connections >= 2 and source.disconnects >= 1
    assert source.version == (3, 1)  # the new server speaks another NatNet: read as such
    assert "reconnecting" in caplog.text


@pytest.mark.network
@pytest.mark.timeout(40)
def test_gateway_process_publishes_poses_from_natnet() -> None:
    server = FakeNatNetServer(bodies(), version=(4, 1))
    keys = Keys(f"test-{uuid.uuid4().hex[:12]}")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    got: queue.Queue[bytes] = queue.Queue()
    poses: dict[str, Pose] = {}
    with ZenohBus(TransportOptions(listen=(endpoint,), multicast_scouting=False)) as bus:
        bus.subscribe(keys.poses(), lambda _k, p: got.put(p))
        proc = subprocess.Popen(
            [sys.executable, "-m", "stlfleet", "gateway", "-s", "vineyard", "--source", "natnet",
             "--natnet-port", str(server.port), "--fleet", keys.fleet, "--connect", endpoint,
             "--no-multicast"],
            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        )  # fmt: skip
        try:
            deadline = time.monotonic() + 30
            while len(poses) < 2 and time.monotonic() < deadline and proc.poll() is None:
                try:
                    pose = decode(got.get(timeout=0.2), Pose)
                except queue.Empty:
                    continue
                poses[pose.body] = pose
        finally:
            proc.terminate()
            out = proc.communicate(timeout=10)[0]
            server.close()
    assert set(poses) == {"agent1", "agent2"}, out  # the untracked human is dropped
    assert poses["agent2"].theta == pytest.approx(math.pi / 2, abs=1e-5)
    assert "untracked" in out
