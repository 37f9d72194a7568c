"""The viewer as its own process on a real Zenoh network (loopback, explicit endpoints, no
multicast): the test plays the fleet, garbage included, and ends the mission with the clock."""

from __future__ import annotations

import collections
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import rerun as rr
from rerun.chunk import RrdReader

from stlfleet.planner.scenario import load_scenario
from stlfleet.protocol.events import Allocation, PriorityChanged
from stlfleet.protocol.keys import Keys
from stlfleet.protocol.messages import (
    Ack,
    Clock,
    HumanCommand,
    Plan,
    Pose,
    TaskList,
    Telemetry,
)
from stlfleet.protocol.transport import TransportOptions, ZenohBus
from stlfleet.runlog.tasks import records_of
from stlfleet.viewer import view_main

ROOT = Path(__file__).resolve().parents[2]
VINEYARD = ROOT / "scenarios" / "vineyard.toml"
STEPS = 10
pytestmark = [pytest.mark.network, pytest.mark.timeout(60)]

VIEWER = """
import logging, sys
from stlfleet.planner.scenario import load_scenario
from stlfleet.protocol.transport import TransportOptions
from stlfleet.viewer import view_main
logging.basicConfig(level=logging.INFO, stream=sys.stderr)
hub, listen, fleet, save = sys.argv[1:5]
sys.exit(view_main(
    load_scenario({scenario!r}), fleet=fleet,
    transport=TransportOptions(connect=(hub,), listen=(listen,), multicast_scouting=False),
    spawn=False, serve=False, save=save, duration=40.0,
))
"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Lines:
    """Collects a process's output on a thread so the test can wait for a line."""

    def __init__(self, proc: subprocess.Popen[str]) -> None:
        self.lines: list[str] = []
        self._proc = proc
        assert proc.stdout is not None
        out = proc.stdout
        self._thread = threading.Thread(target=lambda: self.lines.extend(out), daemon=True)
        self._thread.start()

    def close(self) -> None:
        """After the process ended: read the rest, close the pipe."""
        self._thread.join(5.0)
        assert self._proc.stdout is not None
        self._proc.stdout.close()

    def wait_for(self, text: str, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if any(text in line for line in list(self.lines)):
                return True
            time.sleep(0.05)
        return False


def every_key(keys: Keys) -> list[str]:
    return [
        keys.pose("agent1"),
        keys.pose("human"),
        keys.plan(1),
        keys.telemetry(1),
        keys.event(1),
        keys.tasks(1),
        keys.ack(1),
        keys.bid(1),
        keys.human_command(),
        keys.clock(),
    ]


def play_fleet(bus: ZenohBus, keys: Keys) -> None:
    """Task lists, 10 steps of poses/plans/telemetry, a command, an allocation, acks, garbage
    on every key, then the end of the mission."""
    sc = load_scenario(VINEYARD)
    end = sc.duration
    # keys are not ordered with each other on the wire: what a step's telemetry needs
    # (task lists, the priority order, the poses) goes out first, with a pause
    for a in sc.agents:
        records = records_of(sc.obstacle_tasks(end) + sc.human_task(end) + a.tasks)
        bus.publish(keys.tasks(a.id), TaskList(a.id, 0.0, records))
        m = {"1": 3.0, "2": 1.0, "3": 2.0}
        bus.publish(keys.event(a.id), PriorityChanged(0.0, a.id, (2, 3, 1), m))
    time.sleep(0.1)
    for k in range(STEPS):
        t = round(0.1 * k, 6)
        bus.publish(keys.clock(), Clock(t, k, 0.1))
        for a in sc.agents:
            x, y, th = a.start
            bus.publish(keys.pose(a.body), Pose(a.body, t, x + 0.02 * k, y, th, k))
        bus.publish(keys.pose("human"), Pose("human", t, 3.5, 4.4, 0.0, k))
        time.sleep(0.02)
        if k == 5:
            bus.publish(
                keys.human_command(), HumanCommand("c1", t, "one agent follow me", (3.2, 4.0))
            )
            bids = {"1": 9.0, "2": 4.0, "3": 7.0}
            allocation = Allocation(t, 2, "c1", "one agent follow me", (2,), bids)
            bus.publish(keys.event(2), allocation)
            for a in sc.agents:
                bus.publish(keys.ack(a.id), Ack(a.id, "c1", True, "", a.id == 2))
            for key in every_key(keys):
                for junk in (b"", b"\xc1\xc1 not msgpack", bytes(range(256))):
                    bus.publish_bytes(key, junk)
        for a in sc.agents:
            x, y, _ = a.start
            bus.publish(keys.plan(a.id), Plan(a.id, k, t, 0.1, (x, x + 0.1), (y, y)))
            cbf = {"obstacle:pole 1": 1.0 - 0.01 * k, "human:avoid": 3.0, f"a{a.id}:s0": 0.1}
            bus.publish(
                keys.telemetry(a.id),
                Telemetry(
                    a.id, k, t, "ok", 6.0, 10, 1e-8, 1e-3, [2, 3, 1].index(a.id) + 1, 100.0, cbf
                ),
            )
        time.sleep(0.02)
    time.sleep(0.3)  # the end of the mission last, after everything else arrived
    bus.publish(keys.clock(), Clock(round(0.1 * STEPS, 6), -1, 0.1))


def test_viewer_process_records_the_fleet_and_stops_at_mission_end(tmp_path: Path) -> None:
    hub = free_port()
    keys = Keys(f"tview{os.getpid()}x{hub}")
    rrd = tmp_path / "live.rrd"
    opts = TransportOptions(listen=(f"tcp/127.0.0.1:{hub}",), multicast_scouting=False)
    with ZenohBus(opts) as bus:
        proc = subprocess.Popen(
            [
                sys.executable,
                "-c",
                VIEWER.format(scenario=str(VINEYARD)),
                f"tcp/127.0.0.1:{hub}",
                f"tcp/127.0.0.1:{free_port()}",
                keys.fleet,
                str(rrd),
            ],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            env=dict(os.environ, PYTHONUNBUFFERED="1"),
        )
        out = Lines(proc)
        try:
            assert out.wait_for("viewer up on fleet", 20.0), "".join(out.lines)
            assert bus.wait_for_peers(1, timeout=10.0)
            time.sleep(0.5)  # let the viewer's subscriptions reach this peer
            play_fleet(bus, keys)
            code = proc.wait(timeout=20.0)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            out.close()
    log = "".join(out.lines)
    assert code == 0, log
    assert "mission over: the viewer stops" in log
    assert "dropped messages" in log and "malformed" in log
    rows: collections.Counter = collections.Counter()
    static: set[str] = set()
    for ch in RrdReader(str(rrd)).stream():
        (static.add(ch.entity_path) if ch.is_static else rows.update({ch.entity_path: ch.num_rows}))
    assert {"/world/poles", "/world/poles/clearance", "/world/shelves", "/world/arena"} <= static
    for aid in (1, 2, 3):
        assert rows[f"/world/agents/{aid}/pose"] == STEPS
        assert rows[f"/world/agents/{aid}/plan"] == STEPS
        assert rows[f"/stats/{aid}/solve_ms"] == STEPS
        obstacle = rr.new_entity_path(["cbf", str(aid), "hard_obstacle", "obstacle:pole 1"])
        assert rows[obstacle] == STEPS
        soft = rr.new_entity_path(["cbf", str(aid), "soft_original", f"a{aid}:s0"])
        assert rows[soft] == STEPS
    assert rows["/world/human"] == STEPS
    assert rows["/cbf/1/hard_agent/agent2"] == STEPS
    # command, allocation, three acks
    assert rows["/log/commands"] == 5
    assert rows["/log/events"] >= 3


def test_view_main_needs_a_sink_and_stops_on_request(tmp_path: Path) -> None:
    opts = TransportOptions(listen=(f"tcp/127.0.0.1:{free_port()}",), multicast_scouting=False)
    vineyard = load_scenario(VINEYARD)
    assert (
        view_main(
            vineyard, fleet="tview-nosink", transport=opts, spawn=False, serve=False, save=None
        )
        == 2
    )
    assert (
        view_main(
            vineyard,
            fleet="bad/*/fleet",
            transport=opts,
            spawn=False,
            serve=False,
            save=str(tmp_path / "x.rrd"),
        )
        == 2
    )
    stop = threading.Event()
    rrd = tmp_path / "stopped.rrd"
    timer = threading.Timer(0.5, stop.set)
    timer.start()
    started = time.monotonic()
    code = view_main(
        vineyard,
        fleet=f"tview-stop{os.getpid()}",
        transport=opts,
        spawn=False,
        serve=False,
        save=str(rrd),
        stop=stop,
        duration=15.0,
    )
    assert code == 0
    assert time.monotonic() - started < 10.0
    assert "/world/poles" in {ch.entity_path for ch in RrdReader(str(rrd)).stream()}
    started = time.monotonic()
    assert (
        view_main(
            vineyard,
            fleet=f"tview-dur{os.getpid()}",
            transport=opts,
            spawn=False,
            serve=False,
            save=str(tmp_path / "d.rrd"),
            duration=0.3,
        )
        == 0
    )
    assert time.monotonic() - started < 10.0


def test_viewer_process_stops_on_sigterm_and_keeps_its_recording(tmp_path: Path) -> None:
    hub = free_port()
    rrd = tmp_path / "term.rrd"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-c",
            VIEWER.format(scenario=str(VINEYARD)),
            f"tcp/127.0.0.1:{hub}",  # nobody listens there: the viewer just waits
            f"tcp/127.0.0.1:{free_port()}",
            f"tview-term{os.getpid()}",
            str(rrd),
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=dict(os.environ, PYTHONUNBUFFERED="1"),
    )
    out = Lines(proc)
    try:
        assert out.wait_for("viewer up on fleet", 20.0), "".join(out.lines)
        proc.send_signal(signal.SIGTERM)
        code = proc.wait(timeout=15.0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        out.close()
    assert code == 0, "".join(out.lines)
    assert "/world/poles" in {ch.entity_path for ch in RrdReader(str(rrd)).stream()}
