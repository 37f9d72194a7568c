"""The run recorder on a real Zenoh session: what the fleet publishes becomes events.jsonl lines
(agent events stamped with the wall time, acks and human commands as the recorder saw them),
and a misrouted or malformed event is dropped and counted, not written."""

from __future__ import annotations

import contextlib
import json
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import msgpack
import pytest

from stlfleet.launcher.recorder import FleetRecorder
from stlfleet.planner.scenario import Scenario, load_scenario
from stlfleet.protocol.events import (
    AckSeen,
    CommandSent,
    Fallback,
    PriorityChanged,
    RunEvent,
    Stopped,
    from_record,
)
from stlfleet.protocol.keys import Keys
from stlfleet.protocol.messages import SCHEMA_VERSION, Ack, Clock, HumanCommand, Pose
from stlfleet.protocol.transport import ZenohBus
from stlfleet.runlog.write import RunRecorder
from tests.protocol.test_transport import free_endpoint, fresh_keys, loopback

ROOT = Path(__file__).resolve().parents[2]
pytestmark = [pytest.mark.network, pytest.mark.timeout(30)]


@contextlib.contextmanager
def recording(tmp_path: Path) -> Iterator[tuple[Scenario, Keys, ZenohBus, FleetRecorder]]:
    """The vineyard, its keys, a fleet-side session and a recorder on a session linked to it."""
    sc = load_scenario(ROOT / "scenarios" / "vineyard.toml")
    keys = fresh_keys()
    endpoint = free_endpoint()
    with ZenohBus(loopback(listen=endpoint)) as fleet, ZenohBus(loopback(connect=endpoint)) as bus:
        assert bus.wait_for_peers(1, timeout=5.0)
        yield sc, keys, fleet, FleetRecorder(sc, bus, keys, RunRecorder(tmp_path))


def test_the_recorder_writes_what_the_fleet_says(tmp_path: Path) -> None:
    with recording(tmp_path) as (sc, keys, fleet, recorder):
        deadline = time.monotonic() + 5.0
        while recorder.clock is None and time.monotonic() < deadline:  # subscriptions are up
            fleet.publish(keys.clock(), Clock(4.4, 44, 0.1))
            time.sleep(0.05)
            recorder.pump()
        assert recorder.clock is not None
        before = time.time()
        for t in (4.4, 4.5):
            for a in sc.agents:
                fleet.publish(keys.pose(a.body), Pose(a.body, t, *a.start))
        command = HumanCommand("hc2", 4.5, "one agent follow me later", (3.2, 4.0))
        fleet.publish(keys.human_command(), command)
        sent: list[RunEvent] = [
            PriorityChanged(4.5, 1, (2, 3, 1), {"1": 3.0, "2": 1.0, "3": 2.0}),
            Fallback(4.5, 3, "fallback:shifted", "Maximum_Iterations_Exceeded"),
        ]
        for event in sent:
            fleet.publish(keys.event(event.agent), event)
        fleet.publish(keys.ack(2), Ack(2, "hc2", True, "", True, ("F[75,90] reach human",)))
        fleet.publish(keys.event(2), Stopped(4.5, 1, "no pose"))  # agent 1's, on 2's key
        body = {"t": 4.5, "agent": 2, "reason": 3}
        bad = msgpack.packb({"v": SCHEMA_VERSION, "type": "Stopped", "body": body})
        fleet.publish_bytes(keys.event(2), bad)
        deadline = time.monotonic() + 3.0
        while recorder.drops.total < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
            recorder.pump()
        time.sleep(0.3)
        recorder.finish()
    after = time.time()
    lines = (tmp_path / "events.jsonl").read_text().splitlines()
    events = [from_record(json.loads(x), f"events.jsonl line {i}") for i, x in enumerate(lines)]
    by_kind = {e.kind: e for e in events}
    assert sorted(by_kind) == ["ack", "command_sent", "fallback", "priority"]
    assert by_kind["command_sent"] == CommandSent(4.5, None, "hc2", command.text, (3.2, 4.0))
    # an ack carries no time: the recorder places it at the fleet clock's
    ack = by_kind["ack"]
    assert ack == AckSeen(4.4, 2, "hc2", True, "", True, ("F[75,90] reach human",))
    for event in sent:
        got = by_kind[event.kind]
        assert got.wall is not None and before <= got.wall <= after
        assert got == replace(event, wall=got.wall)
    assert recorder.drops.counts() == {
        ("wrong_sender", keys.event(2)): 1,
        ("wrong_type", keys.event(2)): 1,
    }


def test_the_live_clock_runs_ahead_of_a_recording_that_is_behind(tmp_path: Path) -> None:
    """The supervisor starts processes and shows progress by the newest clock received, not by
    the last one the recording reached; a malformed clock is dropped and counted once."""
    with recording(tmp_path) as (sc, keys, fleet, recorder):
        deadline = time.monotonic() + 5.0
        while recorder.live_clock() is None and time.monotonic() < deadline:
            fleet.publish(keys.clock(), Clock(0.0, 0, 0.1))
            time.sleep(0.05)
        recorder.pump()
        assert recorder.clock is not None and recorder.clock.step == 0
        for k in range(1, 31):  # three seconds of mission, none of it recorded yet
            fleet.publish(keys.clock(), Clock(round(k * 0.1, 1), k, 0.1))
        deadline = time.monotonic() + 3.0
        while (c := recorder.live_clock()) is not None and c.step < 30:
            assert time.monotonic() < deadline, c
            time.sleep(0.01)
        assert recorder.clock.step == 0  # the recording has not caught up
        bad = msgpack.packb({"v": SCHEMA_VERSION, "type": "Clock", "body": {"t": "soon"}})
        fleet.publish_bytes(keys.clock(), bad)
        time.sleep(0.3)
        assert recorder.live_clock().step == 30  # the bad one did not replace it
        recorder.pump()
        assert recorder.clock.step == 30
        assert recorder.lag == pytest.approx(0.0)
        assert sum(recorder.drops.counts().values()) == 1
        for a in sc.agents:  # a run with one pose per robot, so that it can be summed up
            fleet.publish(keys.pose(a.body), Pose(a.body, 3.0, *a.start))
        time.sleep(0.3)
        recorder.finish()
