"""``stlfleet simulate`` goes through the wire of ``stlfleet run``: codec, routing check, the
gateway's pose filter and the agents' drop counting, on the in-memory bus."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import pytest

from stlfleet.planner.scenario import load_scenario
from stlfleet.protocol.codec import DropCounter
from stlfleet.protocol.messages import MValue, Pose
from stlfleet.protocol.routing import accept
from stlfleet.protocol.transport import Inbox
from stlfleet.runlog.write import RunRecorder
from stlfleet.sim.inprocess import InProcessFleet
from stlfleet.sim.process import raw_pose

ROOT = Path(__file__).resolve().parents[2]
GARBAGE = b"\x00\xffnot msgpack"


@pytest.fixture(scope="module")
def scenario():
    return load_scenario(ROOT / "scenarios" / "vineyard.toml")


@pytest.fixture
def fleet(scenario, tmp_path: Path) -> Iterator[InProcessFleet]:
    fleet = InProcessFleet(scenario, RunRecorder(tmp_path / "run"))
    yield fleet
    fleet.finish()


def test_every_message_of_a_step_crosses_the_bus_as_codec_bytes(fleet: InProcessFleet) -> None:
    keys = fleet.keys
    wire = Inbox()
    fleet.bus.subscribe(keys.everything(), wire.handler)
    fleet.step()
    topics = {key.removeprefix(f"{keys.fleet}/") for key, _p in wire.drain()}
    for i in fleet.drivers:
        for topic in ("mvalue", "plan", "telemetry", "cmd_vel"):
            assert f"agent/{i}/{topic}" in topics
        assert f"mocap/raw/agent{i}" in topics and f"pose/agent{i}" in topics
    assert "clock" in topics
    assert len(fleet.rec.solve_ms) == 3  # telemetry reached the recorder over the bus
    assert fleet.plant.robots[2].u_time == 0.0  # and the commands reached the plant


def test_malformed_and_misrouted_messages_are_dropped_and_counted_as_on_zenoh(
    fleet: InProcessFleet,
) -> None:
    keys = fleet.keys
    fleet.step()
    bad = [
        (keys.mvalue(1), GARBAGE),  # not msgpack
        (keys.mocap_raw("agent1"), GARBAGE),  # the gateway's input
        (keys.cmd_vel(3), GARBAGE),  # the simulator's input
    ]
    for key, payload in bad:
        fleet.bus.publish_bytes(key, payload)
    fleet.bus.publish(keys.mvalue(3), MValue(1, 1, 0.1, 1.0, 0.0, 0.0))  # not agent 3's
    fleet.step()
    fleet.step()

    # what the routing check of a Zenoh subscriber counts for the same bytes
    expected = DropCounter()
    for key, payload in bad[:1]:
        assert accept(keys, key, payload, expected) is None
    counts = fleet.drop_counts()
    for i in fleet.drivers:
        assert expected.counts().items() <= counts[f"agent{i}"].items()
        assert counts[f"agent{i}"][("wrong_sender", keys.mvalue(3))] == 1
    assert counts["gateway"] == {("malformed", "agent1"): 1}  # by body, as the gateway counts
    assert counts["sim"] == {("malformed", keys.cmd_vel(3)): 1}
    assert fleet.k == 3 and all(d.steps_done == 3 for d in fleet.drivers.values())


def test_the_gateways_pose_filter_is_on_the_path(fleet: InProcessFleet) -> None:
    keys = fleet.keys
    poses = Inbox()
    fleet.bus.subscribe(keys.poses(), poses.handler)
    # a glitch: agent 1 seen far outside the arena just after step 0's sample
    fleet.bus.publish(keys.mocap_raw("agent1"), raw_pose("agent1", 0.01, 50.0, 50.0, 0.0))
    fleet.bus.publish(keys.mocap_raw("ghost"), raw_pose("ghost", 0.01, 1.0, 1.0, 0.0))
    fleet.gateway.pump()
    assert poses.drain() == []
    assert {r for r, _b in fleet.gateway.drops.counts()} == {"outside_arena", "unknown_body"}
    fleet.step()
    got = [accept(keys, k, p, DropCounter(), expected=Pose) for k, p in poses.drain()]
    assert {p.body for p in got} == {"agent1", "agent2", "agent3", "human"}
    me = fleet.drivers[1].node.poses["agent1"]
    assert (me.x, me.y) == pytest.approx(fleet.scenario.agent(1).start[:2])


def test_an_agent_whose_session_closes_is_lost_by_its_neighbours(scenario, tmp_path) -> None:
    fleet = InProcessFleet(scenario, RunRecorder(tmp_path))
    fleet.step()
    fleet.drivers[3].bus.close()  # its token goes, as when the process is killed
    del fleet.drivers[3]
    fleet.step()
    for i in (1, 2):
        assert 3 not in fleet.drivers[i].node.live
    fleet.step()
    assert all(d.steps_done == 3 for d in fleet.drivers.values())
    # the plant still reports robot 3 to the gateway: it is avoided where it stands
    assert [p.body for p in fleet.drivers[1].node.silent_robots(fleet.t - 0.1)] == ["agent3"]
    fleet.finish()
    events = [json.loads(line) for line in (tmp_path / "events.jsonl").read_text().splitlines()]
    lost = [e for e in events if e["kind"] == "neighbour_lost"]
    assert {(e["agent"], e["neighbour"]) for e in lost} == {(1, 3), (2, 3)}
