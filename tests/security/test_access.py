"""Access control of the secure profile on real Zenoh sessions over loopback: strangers cannot
join, and a member cannot publish on keys its role does not own (its puts never arrive)."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from stlfleet.protocol.certs import write_fleet_certs
from stlfleet.protocol.security import RobotKeys, SecureProfile
from stlfleet.protocol.transport import TransportOptions, ZenohBus
from tests.support import PythonChild, free_port

pytestmark = pytest.mark.network

FLEET = "fl"

# A fleet member in its own process: prints every sample and liveliness change it receives.
RECEIVER = """
import sys, threading, time
from stlfleet.protocol.security import SecureProfile
from stlfleet.protocol.transport import TransportOptions, ZenohBus
certs, role, port = sys.argv[1], sys.argv[2], sys.argv[3]
exprs = sys.argv[4].split(",") if len(sys.argv) > 4 else ["fl/**"]
opts = TransportOptions(listen=(f"tls/127.0.0.1:{port}",), multicast_scouting=False,
                        secure=SecureProfile.load(certs, role, "fl"))
lock = threading.Lock()
def say(*words):
    with lock:  # callbacks run on several Zenoh threads
        print(*words, flush=True)
with ZenohBus(opts) as bus:
    for expr in exprs:
        bus.subscribe(expr, lambda k, b: say("GOT", k, b.decode(errors="replace")))
    bus.watch_liveliness("fl/alive/**", lambda k, a: say("TOKEN", k, a))
    print("READY", flush=True)
    time.sleep(60)
"""


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    base = tmp_path_factory.mktemp("acl")
    write_fleet_certs(base / "fleet", "vineyard", [1, 2])
    write_fleet_certs(base / "other", "stranger", [1, 2])  # same roles, another CA
    robots = [RobotKeys(1, "robot1/cmd_vel", "robot1/pose"), RobotKeys(2, "site/r2/cmd_vel")]
    write_fleet_certs(base / "ros", "vineyard", [1, 2], robots=robots)
    return base


def _receivers(
    spawn: Callable[..., PythonChild], certs: Path
) -> dict[str, tuple[PythonChild, str]]:
    """An agent (receives human commands) and the sim (receives cmd_vel), each listening."""
    out = {}
    ports: set[int] = set()
    while len(ports) < 2:  # two free ports; bind(0) may hand out the same one twice
        ports.add(free_port())
    for role, port in zip(("agent1", "sim"), sorted(ports), strict=True):
        child = spawn(RECEIVER, str(certs / "fleet"), role, str(port))
        out[role] = (child, f"tls/127.0.0.1:{port}")
    for child, _ in out.values():
        child.expect("READY", timeout=30)
    return out


def _member(certs: Path, role: str, endpoints: list[str]) -> ZenohBus:
    prof = SecureProfile.load(certs, role, FLEET)
    return ZenohBus(
        TransportOptions(connect=tuple(endpoints), multicast_scouting=False, secure=prof)
    )


def _inject(bus: ZenohBus, tag: str) -> None:
    """Everything a hostile peer would try: a human command, a fleet stop, agent 1's cmd_vel
    and plan, the clock, a pose, and agent 1's liveliness token."""
    keys = (
        "human/command",
        "human/stop",
        "agent/1/cmd_vel",
        "agent/1/plan",
        "clock",
        "pose/agent1",
    )
    for _ in range(5):
        for key in keys:
            bus.publish_bytes(f"{FLEET}/{key}", tag.encode())
        time.sleep(0.02)
    bus.declare_token(f"{FLEET}/alive/agent/1")


def test_peers_without_fleet_credentials_cannot_join_or_inject(
    spawn: Callable[..., PythonChild], certs: Path, tmp_path: Path
) -> None:
    rx = _receivers(spawn, certs)
    eps = [ep for _, ep in rx.values()]
    plain = TransportOptions(connect=tuple(e.replace("tls/", "tcp/") for e in eps),
                             multicast_scouting=False)  # fmt: skip
    no_cert = tmp_path / "no-cert.json5"  # trusts the fleet CA but shows no certificate
    no_cert.write_text(json.dumps({"transport": {"link": {"tls": {
        "root_ca_certificate": str(certs / "fleet" / "ca.pem"),
        "verify_name_on_connect": False}}}}))  # fmt: skip
    anonymous = TransportOptions(connect=tuple(eps), multicast_scouting=False,
                                 config_file=str(no_cert))  # fmt: skip
    strangers = [
        ZenohBus(plain),
        ZenohBus(anonymous),
        _member(certs / "other", "console", eps),  # a certificate, but of another CA
    ]
    try:
        for i, bus in enumerate(strangers):
            _inject(bus, f"stranger{i}")
        with _member(certs / "fleet", "console", eps) as console:  # the control: it arrives
            assert console.wait_for_peers(2, timeout=10)
            time.sleep(0.3)
            console.publish_bytes(f"{FLEET}/human/command", b"legit")
            for child, _ in rx.values():
                child.expect("GOT fl/human/command legit", timeout=10)
        time.sleep(0.5)
        assert [bus.peers() for bus in strangers] == [[], [], []]  # no link ever opened
    finally:
        for bus in strangers:
            bus.close()
    for child, _ in rx.values():
        child.close()
        assert "stranger" not in child.output(), child.output()
        assert "TOKEN fl/alive/agent/1" not in child.output()


def test_members_publish_only_their_own_keys(
    spawn: Callable[..., PythonChild], certs: Path
) -> None:
    rx = _receivers(spawn, certs)
    eps = [ep for _, ep in rx.values()]
    with (
        _member(certs / "fleet", "agent2", eps) as agent2,
        _member(certs / "fleet", "viewer", eps) as viewer,
    ):
        for bus in (agent2, viewer):  # members: their links open
            assert bus.wait_for_peers(2, timeout=10), bus.peers()
        time.sleep(0.3)
        _inject(viewer, "viewer")  # a viewer publishes nothing
        _inject(agent2, "agent2")  # not agent 2's keys: a command, agent 1's cmd_vel, …
        agent2.declare_token(f"{FLEET}/alive/agent/2")
        agent2.publish_bytes(f"{FLEET}/agent/2/cmd_vel", b"own")  # its own: arrives
        agent1, _ = rx["agent1"]
        sim, _ = rx["sim"]
        sim.expect("GOT fl/agent/2/cmd_vel own", timeout=10)
        agent1.expect("GOT fl/agent/2/cmd_vel own", timeout=10)
        sim.expect("TOKEN fl/alive/agent/2 True", timeout=10)
        time.sleep(0.5)  # the forbidden puts went first on the same link: they had every chance
    for child, _ in rx.values():
        child.close()
        out = child.output()
        got = [line for line in out.splitlines() if line.startswith(("GOT", "TOKEN"))]
        assert got and all("agent/2/" in line or "agent/2 " in line for line in got), out


def test_a_member_never_links_to_a_plain_peer_it_scouts(certs: Path, tmp_path: Path) -> None:
    """Multicast scouting finds peers of any kind; a member opens and accepts TLS links only."""
    scouting = tmp_path / "scouting.json5"  # a group of this test's own: nobody else scouts it
    group = f"224.0.0.224:{free_port()}"
    scouting.write_text(json.dumps({"scouting": {"multicast": {"address": group}}}))
    with (
        ZenohBus(TransportOptions(config_file=str(scouting))) as plain,
        ZenohBus(
            TransportOptions(
                config_file=str(scouting),
                secure=SecureProfile.load(certs / "fleet", "sim", FLEET),
            )
        ) as sim,
        ZenohBus(
            TransportOptions(
                config_file=str(scouting),
                secure=SecureProfile.load(certs / "fleet", "agent1", FLEET),
            )
        ) as agent1,
    ):
        assert agent1.wait_for_peers(1, timeout=10)  # the members found each other
        time.sleep(1.0)  # scouting runs on: plenty of chances to dial the plain peer
        assert plain.zid() not in sim.peers() + agent1.peers()
        assert plain.peers() == []


def test_only_agent_i_answers_on_agent_is_ledger(certs: Path) -> None:
    """A rejoining agent asks its neighbours' ledgers (``<fleet>/agent/<j>/ledger``): every
    member may query, but a reply on agent 1's ledger key from agent 2 never arrives."""
    ep = f"tls/127.0.0.1:{free_port()}"
    prof = SecureProfile.load(certs / "fleet", "agent1", FLEET)
    with (
        ZenohBus(TransportOptions(listen=(ep,), multicast_scouting=False, secure=prof)) as one,
        _member(certs / "fleet", "agent2", [ep]) as two,
        _member(certs / "fleet", "viewer", [ep]) as asker,
    ):
        for bus in (two, asker):
            assert bus.wait_for_peers(1, timeout=10), bus.peers()
        one.declare_queryable(f"{FLEET}/agent/1/ledger", lambda: b"one")
        two.declare_queryable(f"{FLEET}/agent/2/ledger", lambda: b"two")
        two.declare_queryable(f"{FLEET}/agent/1/ledger", lambda: b"forged")  # not its key
        got: list[tuple[str, bytes]] = []  # appended on Zenoh threads
        deadline = time.monotonic() + 10
        while len({k for k, _ in got}) < 2 and time.monotonic() < deadline:
            asker.query(f"{FLEET}/agent/*/ledger", lambda k, p: got.append((k, p)), timeout=1.0)
            time.sleep(0.3)
        time.sleep(0.5)  # the forged reply had every chance
        replies = set(got)
    assert replies == {(f"{FLEET}/agent/1/ledger", b"one"), (f"{FLEET}/agent/2/ledger", b"two")}


def test_only_robot_is_driver_puts_its_twist_and_only_the_bridge_its_pose(
    spawn: Callable[..., PythonChild], certs: Path
) -> None:
    """ROS 2 robots' keys lie outside the fleet prefix; the access rules name them: robot 1's
    driver (role robot1) alone may put robot 1's Twist, the bridge alone the robots' poses."""
    port = free_port()
    robot = spawn(RECEIVER, str(certs / "ros"), "sim", str(port), "robot1/cmd_vel,robot1/pose")
    robot.expect("READY", timeout=30)
    eps = [f"tls/127.0.0.1:{port}"]
    members = {r: _member(certs / "ros", r, eps) for r in ("robot1", "robot2", "agent1", "bridge")}
    try:
        for bus in members.values():
            assert bus.wait_for_peers(1, timeout=10), bus.peers()
        time.sleep(0.3)
        for role, bus in members.items():
            if role != "robot1":
                bus.publish_bytes("robot1/cmd_vel", role.encode())
            if role != "bridge":
                bus.publish_bytes("robot1/pose", role.encode())
        members["robot1"].publish_bytes("robot1/cmd_vel", b"driver")
        members["bridge"].publish_bytes("robot1/pose", b"bridge")
        robot.expect("GOT robot1/cmd_vel driver", timeout=10)
        robot.expect("GOT robot1/pose bridge", timeout=10)
        time.sleep(0.5)
    finally:
        for bus in members.values():
            bus.close()
    robot.close()
    got = [line for line in robot.output().splitlines() if line.startswith("GOT")]
    assert sorted(set(got)) == ["GOT robot1/cmd_vel driver", "GOT robot1/pose bridge"], got
