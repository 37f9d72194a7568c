"""One agent process on a real Zenoh network (loopback), driven by the test as sim and gateway."""

from __future__ import annotations

import math
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from stlfleet.protocol.codec import DecodeError, decode
from stlfleet.protocol.keys import Keys
from stlfleet.protocol.messages import Clock, CmdVel, MValue, Plan, Pose, Telemetry
from stlfleet.protocol.transport import Inbox, TransportOptions, ZenohBus
from tests.support import free_port

ROOT = Path(__file__).resolve().parents[2]
VINEYARD = ROOT / "scenarios" / "vineyard.toml"
pytestmark = pytest.mark.network


def start_agent(agent_id: int, fleet: str, hub: int) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "stlfleet",
            "agent",
            "--id",
            str(agent_id),
            "--scenario",
            str(VINEYARD),
            "--fleet",
            fleet,
            "--listen",
            f"tcp/127.0.0.1:{free_port()}",
            "--connect",
            f"tcp/127.0.0.1:{hub}",
            "--no-multicast",
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        env=dict(os.environ, PYTHONUNBUFFERED="1"),
    )


def collect(inbox: Inbox, seconds: float, until=None) -> list[tuple[str, object]]:
    out: list[tuple[str, object]] = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        inbox.wait(0.05)
        for key, payload in inbox.drain():
            try:  # the test's own garbage comes back on the keys it subscribed to
                out.append((key, decode(payload)))
            except DecodeError:
                continue
        if until is not None and until(out):
            break
    return out


@pytest.fixture()
def fleet_bus():
    hub = free_port()
    fleet = f"t{os.getpid()}x{hub}"
    with ZenohBus(
        TransportOptions(listen=(f"tcp/127.0.0.1:{hub}",), multicast_scouting=False)
    ) as bus:
        yield bus, Keys(fleet), hub


def step_agent(bus: ZenohBus, keys: Keys, inbox: Inbox, k: int, pose: tuple[float, float, float]):
    t = 0.1 * k
    bus.publish(keys.pose("agent2"), Pose("agent2", t, *pose, frame=k))
    bus.publish(keys.pose("human"), Pose("human", t, 3.5, 4.4, 0.0, frame=k))
    bus.publish(keys.clock(), Clock(t, k, 0.1))

    def done(got: list[tuple[str, object]]) -> bool:
        steps = {(type(m), getattr(m, "step", None)) for _, m in got}
        return all((cls, k) in steps for cls in (MValue, Plan, Telemetry, CmdVel))

    return collect(inbox, 30.0, until=done)


def test_agent_steps_with_the_clock_and_survives_garbage(fleet_bus) -> None:
    bus, keys, hub = fleet_bus
    inbox = Inbox()
    for expr in (
        keys.mvalues(),
        keys.plans(),
        keys.cmd_vels(),
        keys.telemetries(),
        keys.all_tasks(),
    ):
        bus.subscribe(expr, inbox.handler)
    alive: list[tuple[str, bool]] = []
    bus.watch_liveliness(keys.alive_agents(), lambda key, a: alive.append((key, a)))
    proc = start_agent(2, keys.fleet, hub)
    try:
        deadline = time.monotonic() + 30
        while (keys.alive_agent(2), True) not in alive and time.monotonic() < deadline:
            time.sleep(0.05)
        assert (keys.alive_agent(2), True) in alive, "agent never declared its liveliness token"
        got = step_agent(bus, keys, inbox, 0, (0.5, 0.9, math.pi / 2))
        kinds = {type(m) for _, m in got}
        assert {MValue, Plan, CmdVel, Telemetry} <= kinds
        mv = next(m for _, m in got if isinstance(m, MValue))
        # eq. 22 at t = 0: 100 · ‖(0.5, 0.9) − shelf 2 (0.6, 3.0)‖² = 100 · 4.42
        assert mv.agent == 2 and mv.step == 0 and mv.m == pytest.approx(442.0, rel=1e-6)
        cmd = next(m for _, m in got if isinstance(m, CmdVel))
        assert len(cmd.u) == 2 and all(abs(v) <= 0.5 + 1e-9 for v in cmd.u)
        plan = next(m for _, m in got if isinstance(m, Plan))
        assert len(plan.xs) == 31 and plan.t0 == 0.0

        # garbage on every key the agent listens to: dropped, counted, the agent carries on
        for key in (
            keys.pose("agent2"),
            keys.mvalue(1),
            keys.plan(3),
            keys.bid(1),
            keys.human_command(),
            keys.clock(),
        ):
            bus.publish_bytes(key, b"\x00\xffnot msgpack")
        bus.publish(keys.mvalue(3), MValue(1, 0, 0.0, 1.0, 0.0, 0.0))  # sender does not match key
        bus.publish(keys.plan(1), MValue(1, 0, 0.0, 1.0, 0.0, 0.0))  # wrong type for the key
        got = step_agent(bus, keys, inbox, 1, (0.5, 0.92, math.pi / 2))
        assert any(isinstance(m, CmdVel) and m.step == 1 for _, m in got)
        assert proc.poll() is None

        # a stale pose stops the robot and says why
        bus.publish(keys.clock(), Clock(5.0, 50, 0.1))
        got = collect(
            inbox, 30.0, until=lambda g: any(isinstance(m, CmdVel) and m.step == 50 for _, m in g)
        )
        stop_cmd = next(m for _, m in got if isinstance(m, CmdVel) and m.step == 50)
        assert stop_cmd.u == (0.0, 0.0)

        bus.publish(keys.clock(), Clock(5.1, -1, 0.1))  # mission over
        assert proc.wait(20) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
        output = proc.communicate()[0].decode(errors="replace")
    assert "dropped message" in output
    assert "pose is" in output and "old" in output
