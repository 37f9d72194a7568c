"""The stlfleet simulator process: ``sim_main`` in its own OS process on real Zenoh, with the
test playing the agents (liveliness tokens, CmdVel out; Clock and raw mocap poses in).

Loopback only: explicit ``tcp/127.0.0.1:<free port>`` endpoints, multicast scouting off, a unique
fleet prefix per test. The test process listens; the simulator connects to it. A few tests drive
:class:`sim.process.SimProcess` in-process, without a network.
"""

from __future__ import annotations

import json
import math
import queue
import signal
import socket
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest

from stlfleet.planner.scenario import load_scenario
from stlfleet.protocol.codec import decode, encode
from stlfleet.protocol.keys import Keys
from stlfleet.protocol.messages import Clock, CmdVel, RawPose
from stlfleet.protocol.transport import TransportOptions, ZenohBus
from stlfleet.sim.plant import Plant
from stlfleet.sim.process import MISSION_OVER, SimProcess, raw_pose
from tests.support import PythonChild

REPO = Path(__file__).resolve().parents[2]
SCENARIO = REPO / "scenarios" / "vineyard.toml"
START = {1: (0.5, 2.3, 0.0), 2: (0.5, 0.9, math.pi / 2), 3: (0.9, 1.25, 0.0)}
HUMAN_START = (3.5, 4.4)
BODIES = ("agent1", "agent2", "agent3", "human")

SIM_CHILD = """
import json, logging, sys
logging.basicConfig(
    level=logging.INFO, stream=sys.stdout, format="%(name)s %(levelname)s %(message)s"
)
from stlfleet.planner.scenario import load_scenario
from stlfleet.protocol.transport import TransportOptions
from stlfleet.sim.process import sim_main
args = json.loads(sys.argv[1])
transport = TransportOptions(**args.pop("transport"))
scenario = load_scenario(args.pop("scenario_path"))
sys.exit(sim_main(scenario, transport=transport, **args))
"""

TOKEN_CHILD = """
import sys, time
from stlfleet.protocol.keys import Keys
from stlfleet.protocol.transport import TransportOptions, ZenohBus
fleet, agent, endpoint = sys.argv[1], int(sys.argv[2]), sys.argv[3]
opts = TransportOptions(
    connect=(endpoint,), listen=("tcp/127.0.0.1:0",), multicast_scouting=False
)
with ZenohBus(opts) as bus:
    bus.declare_token(Keys(fleet).alive_agent(agent))
    print("token declared", flush=True)
    time.sleep(60)
"""


def free_endpoint() -> str:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def fresh_keys() -> Keys:
    return Keys(f"test-{uuid.uuid4().hex[:12]}")


Child = PythonChild


def start_sim(spawn: Callable[..., Child], keys: Keys, endpoint: str, **extra: Any) -> Child:
    args = {
        "scenario_path": str(SCENARIO),
        "fleet": keys.fleet,
        "transport": {
            "connect": [endpoint],
            "listen": ["tcp/127.0.0.1:0"],
            "multicast_scouting": False,
        },
        "wait_agents": 10.0,
        **extra,
    }
    return spawn(SIM_CHILD, json.dumps(args))


class Agents:
    """The test's side of one fleet: liveliness tokens, CmdVel out, Clock and raw poses in."""

    def __init__(self, bus: ZenohBus, keys: Keys) -> None:
        self.bus = bus
        self.keys = keys
        self.clocks: queue.Queue[tuple[float, Clock]] = queue.Queue()
        self.raw: list[dict[str, Any]] = []  # RawPose bodies as unpacked (NaN allowed)
        self.raw_bytes: list[bytes] = []
        self._lock = threading.Lock()
        self.tokens: dict[int, Any] = {}
        bus.subscribe(keys.clock(), self._on_clock)
        bus.subscribe(keys.mocap_raws(), self._on_raw)

    def _on_clock(self, _key: str, payload: bytes) -> None:
        self.clocks.put((time.monotonic(), decode(payload, Clock)))

    def _on_raw(self, key: str, payload: bytes) -> None:
        body = msgpack.unpackb(payload)["body"]
        assert key == self.keys.mocap_raw(body["body"])
        with self._lock:
            self.raw.append(body)
            self.raw_bytes.append(payload)

    def declare(self, *agents: int) -> None:
        for a in agents:
            self.tokens[a] = self.bus.declare_token(self.keys.alive_agent(a))

    def undeclare(self, agent: int) -> None:
        self.tokens.pop(agent).undeclare()

    def send(self, agent: int, step: int, u: tuple[float, ...] = (0.0, 0.0)) -> None:
        self.bus.publish(self.keys.cmd_vel(agent), CmdVel(agent, 0.1 * step, step, u))

    def expect_clock(self, step: int, timeout: float = 5.0) -> Clock:
        """The next Clock, which must be ``step`` (lower steps may be skipped in realtime)."""
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            try:
                _wall, clock = self.clocks.get(timeout=max(left, 0.0))
            except queue.Empty:
                pytest.fail(f"no Clock step {step} within {timeout} s")
            if clock.step == step:
                return clock
            assert clock.step >= 0 and (step == MISSION_OVER or clock.step < step), clock

    def assert_no_clock(self, seconds: float) -> None:
        try:
            _wall, clock = self.clocks.get(timeout=seconds)
        except queue.Empty:
            return
        pytest.fail(f"unexpected {clock}")

    def poses(self, body: str) -> list[dict[str, Any]]:
        with self._lock:
            return [p for p in self.raw if p["body"] == body]

    def pose(self, body: str, frame: int, timeout: float = 2.0) -> dict[str, Any]:
        deadline = time.monotonic() + timeout
        while True:
            found = [p for p in self.poses(body) if p["frame"] == frame]
            if found:
                return found[-1]
            assert time.monotonic() < deadline, f"no raw pose of {body} frame {frame}"
            time.sleep(0.01)

    def run(
        self, first: int, last: int, agents: tuple[int, ...] = (1, 2, 3), timeout: float = 5.0
    ) -> None:
        """Answer every step from ``first`` to ``last`` (inclusive) with zero commands."""
        for k in range(first, last + 1):
            self.expect_clock(k, timeout=12.0 if k == 0 else timeout)
            for a in agents:
                self.send(a, k)


@pytest.fixture
def fleet() -> Iterator[tuple[Agents, str]]:
    endpoint = free_endpoint()
    opts = TransportOptions(listen=(endpoint,), multicast_scouting=False)
    with ZenohBus(opts) as bus:
        yield Agents(bus, fresh_keys()), endpoint


def heading(body: dict[str, Any]) -> float:
    w, _x, _y, z = body["quaternion"]
    return 2.0 * math.atan2(z, w)


# --------------------------------------------------------------------------------------------
# in-process (no network)


class Recorder:
    """A SimProcess publish target that answers every Clock for the live agents at once."""

    def __init__(self, keys: Keys, sim_ref: list[SimProcess], u: tuple[float, float]) -> None:
        self.keys, self.sim_ref, self.u = keys, sim_ref, u
        self.out: list[tuple[str, Any]] = []

    def __call__(self, key: str, payload: bytes) -> None:
        if key == self.keys.clock():
            clock = decode(payload, Clock)
            self.out.append((key, clock))
            if clock.step >= 0:
                sim = self.sim_ref[0]
                for a in sorted(sim.live):
                    sim.on_cmd_vel(
                        self.keys.cmd_vel(a), encode(CmdVel(a, clock.t, clock.step, self.u))
                    )
        else:
            self.out.append((key, msgpack.unpackb(payload)["body"]))


def inprocess_sim(
    u: tuple[float, float] = (0.0, 0.0), **kwargs: Any
) -> tuple[SimProcess, Recorder]:
    keys = Keys("inproc")
    ref: list[SimProcess] = []
    rec = Recorder(keys, ref, u)
    kwargs.setdefault("rng", np.random.default_rng(0))
    sim = SimProcess(load_scenario(SCENARIO), keys, rec, wait_agents=1.0, **kwargs)
    ref.append(sim)
    for a in (1, 2, 3):
        sim.on_liveliness(keys.alive_agent(a), True)
    return sim, rec


def test_raw_pose_is_planar_with_a_yaw_quaternion() -> None:
    p = raw_pose("agent2", 1.5, 0.5, 0.9, math.pi / 2, frame=15)
    assert p.position == (0.5, 0.9, 0.0) and p.valid and p.frame == 15 and p.t == 1.5
    s = math.sqrt(0.5)
    assert p.quaternion == pytest.approx((s, 0.0, 0.0, s))
    assert decode(encode(p), RawPose) == p


def test_plant_stops_a_robot_at_its_command_hold_even_between_events() -> None:
    """A command held 0.15 s from its time moves the robot 0.5 m/s × 0.15 s over a 0.3 s
    interval, not the whole interval (nor none of it)."""
    plant = Plant(load_scenario(SCENARIO), command_timeout=0.15)
    plant.command(1, (0.5, 0.0), 0.0)
    plant.advance(0.0, 0.3)
    assert plant.pose(1, 0.3).x == pytest.approx(START[1][0] + 0.5 * 0.15)
    plant.advance(0.3, 0.2)  # long expired: it stands
    assert plant.pose(1, 0.5).x == pytest.approx(START[1][0] + 0.5 * 0.15)


def test_inprocess_lockstep_integrates_commands_and_delays_samples_by_latency() -> None:
    sim, rec = inprocess_sim(u=(0.5, 0.0), steps=10, latency=0.25)
    assert sim.run(threading.Event()) == 0
    clocks = [m for k, m in rec.out if k == sim.keys.clock()]
    assert [c.step for c in clocks] == [*range(10), MISSION_OVER]
    assert clocks[-1].t == pytest.approx(1.0)
    # a sample of t is published once mission time reaches t + 0.25 s: before Clock k = 3
    order = [m.step if k == sim.keys.clock() else ("pose", m["t"]) for k, m in rec.out]
    assert order[:3] == [0, 1, 2] and order[3] == ("pose", 0.0)
    assert order.index(("pose", 0.1)) == order.index(3) + 1
    final = [m for k, m in rec.out if k == sim.keys.mocap_raw("agent1")][-1]
    assert final["t"] == pytest.approx(1.0) and final["frame"] == 10
    assert final["position"] == pytest.approx([1.0, 2.3, 0.0], abs=1e-9)
    assert sim.late.total() == 0 and sim.drops.total == 0


def test_lockstep_at_a_max_speed_paces_the_steps_and_changes_nothing_else() -> None:
    """``max_speed`` 5: step k starts no earlier than k·Δt / 5 of wall time (10 steps of 0.1 s
    take at least 0.18 s), and what is published is what an unpaced run publishes."""
    fast, fast_rec = inprocess_sim(u=(0.5, 0.0), steps=10)
    fast.run(threading.Event())
    paced, paced_rec = inprocess_sim(u=(0.5, 0.0), steps=10, max_speed=5.0)
    began = time.monotonic()
    paced.run(threading.Event())
    assert time.monotonic() - began >= 9 * 0.1 / 5.0
    assert repr(paced_rec.out) == repr(fast_rec.out)
    stop = threading.Event()
    slow, slow_rec = inprocess_sim(steps=10, max_speed=0.01)  # step 1 would start after 10 s
    threading.Timer(0.3, stop.set).start()  # a stop during the pause ends the run at once
    began = time.monotonic()
    slow.run(stop)
    assert time.monotonic() - began < 2.0
    assert [m.step for k, m in slow_rec.out if k == slow.keys.clock()] == [0, MISSION_OVER]


def test_inprocess_noise_and_dropouts_are_repeatable_with_the_rng() -> None:
    def samples(seed: int) -> list[Any]:
        sim, rec = inprocess_sim(
            steps=5, noise_std=0.01, dropout=0.3, rng=np.random.default_rng(seed)
        )
        sim.run(threading.Event())
        return [m for k, m in rec.out if k != sim.keys.clock()]

    a, b, c = samples(3), samples(3), samples(4)
    assert len(a) == 6 * 4
    assert repr(a) == repr(b)  # NaN-safe equality
    assert repr(a) != repr(c)
    lost = [m for m in a if not m["valid"]]
    assert lost and all(m["position"] == [0.0, 0.0, 0.0] for m in lost)


def test_bad_arguments_raise_before_running() -> None:
    sc = load_scenario(SCENARIO)
    keys = Keys("inproc")
    rng = np.random.default_rng(0)
    for bad in (
        {"dropout": 1.5},
        {"mode": "fast"},
        {"step_timeout": 0.0},
        {"noise_std": -1.0},
        {"max_speed": 0.0},
        {"max_speed": math.nan},
    ):
        with pytest.raises(ValueError):
            SimProcess(sc, keys, lambda k, p: None, rng=rng, **bad)


# --------------------------------------------------------------------------------------------
# the simulator process on real Zenoh


@pytest.mark.network
@pytest.mark.timeout(20)
def test_lockstep_waits_for_every_live_agent_and_integrates_commands(
    spawn: Callable[..., Child], fleet: tuple[Agents, str]
) -> None:
    agents, endpoint = fleet
    agents.declare(1, 2, 3)
    sim = start_sim(spawn, agents.keys, endpoint, steps=40, step_timeout=10.0)
    sim.expect("sim: every agent is live [1, 2, 3]", timeout=12.0)

    for k in range(10):
        clock = agents.expect_clock(k)
        assert (clock.t, clock.dt) == pytest.approx((0.1 * k, 0.1))
        agents.send(1, k, (0.5, 0.0))
        agents.send(2, k)
        if k == 3:  # agent 3 holds step 3 back: the clock must not move
            agents.assert_no_clock(1.0)
        agents.send(3, k)
    agents.expect_clock(10)

    a1 = agents.pose("agent1", 10)
    assert a1["valid"] and a1["t"] == pytest.approx(1.0)
    # v = 0.5 m/s, ω = 0 for 10 steps of 0.1 s from (0.5, 2.3, 0): 0.5 m along +x
    assert a1["position"] == pytest.approx([1.0, 2.3, 0.0], abs=1e-3)
    assert heading(a1) == pytest.approx(0.0, abs=1e-9)
    a2, a3 = agents.pose("agent2", 10), agents.pose("agent3", 10)
    assert a2["position"][:2] == pytest.approx(START[2][:2], abs=1e-9)
    assert heading(a2) == pytest.approx(math.pi / 2)
    assert a3["position"][:2] == pytest.approx(START[3][:2], abs=1e-9)
    assert agents.pose("human", 10)["position"][:2] == pytest.approx(HUMAN_START)

    # throughput with three agents that answer at once
    for a in (1, 2, 3):
        agents.send(a, 10)
    start = time.monotonic()
    agents.run(11, 39)
    rate = 29 / (time.monotonic() - start)
    agents.expect_clock(MISSION_OVER)
    assert sim.finish() == 0, sim.output()
    print(f"lockstep: {rate:.0f} steps/s with 3 agents answering from one test process")
    assert rate > 20


@pytest.mark.network
@pytest.mark.timeout(20)
def test_agents_that_leave_are_not_waited_for_and_joiners_from_the_next_step(
    spawn: Callable[..., Child], fleet: tuple[Agents, str]
) -> None:
    agents, endpoint = fleet
    agents.declare(1, 2)
    holder = spawn(TOKEN_CHILD, agents.keys.fleet, "3", endpoint)  # agent 3's token elsewhere
    holder.expect("token declared", timeout=10.0)
    sim = start_sim(spawn, agents.keys, endpoint, steps=10, step_timeout=30.0)
    sim.expect("sim: every agent is live [1, 2, 3]", timeout=12.0)

    agents.run(0, 0)
    agents.expect_clock(1)
    agents.undeclare(2)  # agent 2 withdraws its token, agent 3's process dies
    holder.proc.send_signal(signal.SIGKILL)
    agents.send(1, 1)
    agents.expect_clock(2, timeout=5.0)  # far below the 30 s step timeout
    sim.expect("agent 2 is gone", timeout=2.0)
    sim.expect("agent 3 is gone", timeout=2.0)

    agents.declare(2)  # joins during step 2: not waited for before step 3
    sim.expect("agent 2 is live (t=0.20 s)", timeout=5.0)
    agents.send(1, 2)
    agents.expect_clock(3, timeout=5.0)
    agents.send(1, 3)
    agents.assert_no_clock(1.0)  # now agent 2 is waited for
    agents.send(2, 3)
    agents.run(4, 9, agents=(1, 2))  # Clock 4 now, then steps 4..9 with agents 1 and 2
    agents.expect_clock(MISSION_OVER)
    assert sim.finish() == 0, sim.output()
    assert "late none" in sim.output()


@pytest.mark.network
@pytest.mark.timeout(20)
def test_realtime_stops_a_robot_whose_commands_stop(
    spawn: Callable[..., Child], fleet: tuple[Agents, str]
) -> None:
    agents, endpoint = fleet
    agents.declare(1, 2, 3)
    sim = start_sim(spawn, agents.keys, endpoint, mode="realtime", command_timeout=0.3)
    agents.expect_clock(0, timeout=12.0)
    wall0 = time.monotonic()

    end = time.monotonic() + 1.0
    latest: Clock | None = None
    while time.monotonic() < end:  # an agent commands the step it is in
        while not agents.clocks.empty():
            wall, latest = agents.clocks.get_nowait()
        agents.send(1, latest.step if latest is not None else 0, (0.5, 0.0))
        time.sleep(0.05)
    stopped_sending = time.monotonic()
    time.sleep(1.5)

    # ticks keep to the schedule: mission time follows the wall clock
    while not agents.clocks.empty():
        wall, latest = agents.clocks.get_nowait()
    assert latest is not None and latest.step > 0
    assert latest.t == pytest.approx(wall - wall0, abs=0.3)
    t_cease = stopped_sending - wall0

    xs = [(p["t"], p["position"][0]) for p in agents.poses("agent1")]
    moving = [x for t, x in xs if t <= t_cease]
    after = [x for t, x in xs if t >= t_cease + 0.8]
    assert moving[-1] - START[1][0] > 0.25, xs  # ≈ 0.5 m/s while commanded
    assert len(after) >= 3, xs
    assert max(after) == min(after), xs  # it stopped, and stays stopped
    assert after[0] - moving[-1] <= 0.5 * (0.3 + 0.5), xs  # within the timeout and some slack
    for i in (2, 3):  # never commanded: never moved
        assert {tuple(p["position"]) for p in agents.poses(f"agent{i}")} == {(*START[i][:2], 0.0)}

    sim.proc.send_signal(signal.SIGTERM)
    agents.expect_clock(MISSION_OVER)
    assert sim.finish() == 0, sim.output()
    assert "SIGTERM received" in sim.output()


@pytest.mark.network
@pytest.mark.timeout(20)
def test_realtime_robot_acts_on_a_command_when_it_arrives(
    spawn: Callable[..., Child], fleet: tuple[Agents, str]
) -> None:
    """A command sent just after tick k moves the robot before tick k + 1, as a real robot
    would; it does not wait for the next tick or mocap sample (10 Hz here)."""
    agents, endpoint = fleet
    agents.declare(1, 2, 3)
    sim = start_sim(spawn, agents.keys, endpoint, mode="realtime")
    agents.expect_clock(0, timeout=12.0)
    k = agents.expect_clock(5).step
    agents.send(1, k, (0.5, 0.0))
    x0 = agents.pose("agent1", k)["position"][0]
    x1 = agents.pose("agent1", k + 1)["position"][0]
    # 0.5 m/s from its arrival (a few ms after tick k) to tick k + 1, 0.1 s later: ≈ 0.05 m
    assert x0 == START[1][0]
    assert 0.02 < x1 - x0 <= 0.05 + 1e-9, (x0, x1)
    sim.proc.send_signal(signal.SIGTERM)
    assert sim.finish() == 0, sim.output()


@pytest.mark.network
@pytest.mark.timeout(20)
def test_malformed_and_wrong_sized_commands_are_dropped_and_the_sim_keeps_stepping(
    spawn: Callable[..., Child], fleet: tuple[Agents, str]
) -> None:
    agents, endpoint = fleet
    agents.declare(1, 2, 3)
    sim = start_sim(spawn, agents.keys, endpoint, steps=3)
    keys = agents.keys
    agents.expect_clock(0, timeout=12.0)
    agents.bus.publish_bytes(keys.cmd_vel(1), b"\xc1\xc1 not msgpack")
    agents.bus.publish(keys.cmd_vel(1), CmdVel(1, 0.0, 0, (0.5,)))  # unicycle takes (v, ω)
    agents.bus.publish(keys.cmd_vel(1), CmdVel(2, 0.0, 0, (0.5, 0.0)))  # another agent's
    agents.bus.publish(keys.cmd_vel(7), CmdVel(7, 0.0, 0, (0.5, 0.0)))  # not in the scenario
    agents.send(2, 0)
    agents.send(3, 0)
    agents.assert_no_clock(1.0)  # none of those counts as agent 1's step-0 command
    agents.send(1, 0, (0.5, 0.0))
    agents.run(1, 2)
    agents.expect_clock(MISSION_OVER)
    assert sim.finish() == 0, sim.output()

    final = next(line for line in sim.lines if "(final)" in line)
    for reason in ("malformed 1", "wrong_size 1", "wrong_sender 1", "unknown_agent 1"):
        assert reason in final, final
    assert "dropped 4:" in final, final
    assert sum("dropping malformed" in line for line in sim.lines) == 1
    # agent 1's one valid command (0.5 m/s at step 0) moved it 0.05 m
    assert agents.pose("agent1", 3)["position"][0] == pytest.approx(START[1][0] + 0.05)


@pytest.mark.network
@pytest.mark.timeout(20)
def test_dropouts_are_untracked_samples(
    spawn: Callable[..., Child], fleet: tuple[Agents, str]
) -> None:
    agents, endpoint = fleet
    agents.declare(1, 2, 3)
    sim = start_sim(spawn, agents.keys, endpoint, steps=2, dropout=1.0)
    agents.run(0, 1)
    agents.expect_clock(MISSION_OVER)
    assert sim.finish() == 0, sim.output()
    time.sleep(0.1)
    for body in BODIES:
        got = agents.poses(body)
        assert [p["frame"] for p in got] == [0, 1, 2]
        for p in got:
            assert p["valid"] is False
    lost = decode(agents.raw_bytes[0], RawPose)  # a valid message saying "untracked"
    assert lost.valid is False
    assert "12 samples (12 dropouts)" in sim.output()


@pytest.mark.network
@pytest.mark.timeout(20)
def test_noise_has_the_asked_spread_and_the_seed_repeats_it(
    spawn: Callable[..., Child],
) -> None:
    endpoint = free_endpoint()
    opts = TransportOptions(listen=(endpoint,), multicast_scouting=False)
    steps = 20
    with ZenohBus(opts) as bus:
        runs = []
        for seed in (7, 7, 8):  # three fleets, three simulators starting side by side
            agents = Agents(bus, fresh_keys())
            agents.declare(1, 2, 3)
            sim = start_sim(spawn, agents.keys, endpoint, steps=steps, noise_std=0.02, seed=seed)
            runs.append((agents, sim))
        for agents, sim in runs:
            agents.run(0, steps - 1)
            agents.expect_clock(MISSION_OVER, timeout=12.0)
            assert sim.finish() == 0, sim.output()
        time.sleep(0.1)

    def samples(agents: Agents) -> list[tuple[str, int, float, float, float]]:
        out = []
        for body in BODIES:
            for p in agents.poses(body):
                out.append((body, p["frame"], p["position"][0], p["position"][1], heading(p)))
        return sorted(out)

    a, b, c = (samples(agents) for agents, _sim in runs)
    assert len(a) == 4 * (steps + 1)
    assert a == b
    assert a != c and len(c) == len(a)

    truth = {f"agent{i}": s for i, s in START.items()} | {"human": (*HUMAN_START, None)}
    dxy, dth = [], []
    for body, _frame, x, y, th in a:
        tx, ty, tth = truth[body]
        dxy += [x - tx, y - ty]
        if tth is not None:
            dth.append(math.remainder(th - tth, 2 * math.pi))
    assert 0.014 < float(np.std(dxy)) < 0.026
    assert abs(float(np.mean(dxy))) < 0.006
    assert 0.13 < float(np.std(dth)) < 0.27  # default heading noise: σ / 0.1 m marker arm


@pytest.mark.network
@pytest.mark.timeout(20)
def test_final_clock_after_the_last_step_says_mission_over(
    spawn: Callable[..., Child], fleet: tuple[Agents, str]
) -> None:
    agents, endpoint = fleet
    agents.declare(1, 2, 3)
    sim = start_sim(spawn, agents.keys, endpoint, steps=5)
    agents.run(0, 4)
    final = agents.expect_clock(MISSION_OVER)
    assert (final.t, final.step, final.dt) == pytest.approx((0.5, -1, 0.1))
    agents.assert_no_clock(0.3)
    assert sim.finish() == 0, sim.output()
    assert agents.pose("agent1", 5)["t"] == pytest.approx(0.5)
    assert "end (completed) after 5 steps" in sim.output()
