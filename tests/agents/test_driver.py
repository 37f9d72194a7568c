"""The agent step driver on the in-memory bus: what it publishes where, what it drops, how two
agents exchange in one thread without waiting, and the clock loop on a thread of its own."""

from __future__ import annotations

import math
import threading
import time

import pytest

from stlfleet.agents.driver import AgentDriver, AgentTiming, LeadEstimate
from stlfleet.planner.scenario import load_scenario
from stlfleet.protocol.bus import MemoryBus
from stlfleet.protocol.codec import decode
from stlfleet.protocol.events import NeighbourJoined, NeighbourLost, RunEvent
from stlfleet.protocol.keys import Keys
from stlfleet.protocol.messages import Clock, CmdVel, MValue, Plan, Pose, TaskList, Telemetry
from stlfleet.protocol.transport import Inbox
from tests.agents.paths import VINEYARD

KEYS = Keys("test")
START = {
    "agent1": (0.5, 2.3, 0.0),
    "agent2": (0.5, 0.9, math.pi / 2),
    "agent3": (0.9, 1.25, 0.0),
    "human": (3.5, 4.4, 0.0),
}


@pytest.fixture(scope="module")
def scenario():
    return load_scenario(VINEYARD)


def sim_step(bus: MemoryBus, k: int, bodies=START) -> Clock:
    """What the simulator and the gateway send at step k: poses, then the clock."""
    t = 0.1 * k
    for body, (x, y, th) in bodies.items():
        bus.publish(KEYS.pose(body), Pose(body, t, x, y, th, frame=k))
    clock = Clock(t, k, 0.1)
    bus.publish(KEYS.clock(), clock)
    return clock


def listen(bus: MemoryBus) -> Inbox:
    inbox = Inbox()
    bus.subscribe(KEYS.everything(), inbox.handler)
    return inbox


def test_one_step_publishes_on_the_agents_keys_and_drops_bad_input(scenario) -> None:
    sim = MemoryBus()
    out = listen(sim)
    driver = AgentDriver(scenario, 2, sim.peer(), KEYS)
    driver.start()
    assert sim.network.tokens(KEYS.alive_agents()) == [KEYS.alive_agent(2)]
    # garbage, a sender that does not match its key, a type that does not fit its key
    sim.publish_bytes(KEYS.mvalue(1), b"\x00\xffnot msgpack")
    sim.publish(KEYS.mvalue(3), MValue(1, 0, 0.0, 1.0, 0.0, 0.0))
    sim.publish(KEYS.bid(1), MValue(1, 0, 0.0, 1.0, 0.0, 0.0))
    sim.publish(KEYS.pose("agent1"), Pose("agent3", 0.0, 0.9, 1.25, 0.0))
    clock = sim_step(sim, 0)
    out.drain()

    driver.pump()
    assert driver.next_clock() == clock
    start = time.monotonic()
    driver.run_step(clock)  # no live neighbour: nothing to wait for
    assert time.monotonic() - start < 5.0
    assert driver.next_clock() is None  # step 0 is done

    got = {(key, type(m)) for key, m in ((k, decode(p)) for k, p in out.drain())}
    for cls, key in (
        (MValue, KEYS.mvalue(2)),
        (Plan, KEYS.plan(2)),
        (Telemetry, KEYS.telemetry(2)),
        (CmdVel, KEYS.cmd_vel(2)),
    ):
        assert (key, cls) in got
    assert {kind for kind, _key in driver.drops.counts()} == {
        "malformed",
        "wrong_sender",
        "wrong_type",
        "wrong_key",
    }
    assert driver.drops.total == 4


def test_the_road_map_is_prepared_after_the_command_is_out(scenario, monkeypatch) -> None:
    sim = MemoryBus()
    out = listen(sim)
    driver = AgentDriver(scenario, 2, sim.peer(), KEYS)
    driver.start()
    sent_before: list[bool] = []

    def prepare() -> bool:  # what was on the bus when the driver asked for it
        sent_before.append(any(k == KEYS.cmd_vel(2) for k, _p in out.drain()))
        return False

    monkeypatch.setattr(driver.node.planner, "prepare_guidance", prepare)
    for k in range(2):
        clock = sim_step(sim, k)
        driver.pump()
        driver.run_step(driver.next_clock() or clock)
    assert sent_before == [True, True]  # once per step, each time after cmd_vel


def test_events_go_out_on_the_bus_and_to_the_sink(scenario) -> None:
    sim = MemoryBus()
    out = listen(sim)
    recorded: list[RunEvent] = []
    driver = AgentDriver(scenario, 2, sim.peer(), KEYS, on_event=recorded.append)
    driver.start()
    sim.peer().declare_token(KEYS.alive_agent(3))
    driver.pump()
    assert recorded == [NeighbourJoined(0.0, 2, 3)]
    msgs = [decode(p) for _k, p in out.drain()]
    assert [m for m in msgs if isinstance(m, RunEvent)] == [NeighbourJoined(0.0, 2, 3)]
    assert any(isinstance(m, TaskList) and m.agent == 2 for m in msgs)


def test_two_agents_exchange_in_one_thread_phase_by_phase(scenario) -> None:
    sim = MemoryBus()
    drivers = [AgentDriver(scenario, i, sim.peer(), KEYS) for i in (1, 2)]
    for d in drivers:
        d.start()
    clock = sim_step(sim, 0)
    for d in drivers:
        d.pump()
        d.start_step(d.next_clock())
        assert d.readiness().pose
    drivers[0].begin()
    drivers[0].pump()
    assert drivers[0].readiness().mvalues_missing == (2,)  # agent 2 has not begun
    drivers[1].pump()
    assert drivers[1].readiness().exchanged  # agent 1's M-value of step 0 is in
    drivers[1].begin()
    drivers[0].pump()
    assert drivers[0].readiness().exchanged
    for d in drivers:
        d.finish()
    assert [d.steps_done for d in drivers] == [1, 1]
    assert clock.step == 0

    sim_step(sim, 1)
    for d in drivers:
        d.pump()
        d.start_step(d.next_clock())
    assert drivers[0].readiness().mvalues_missing == (2,)
    assert drivers[0].readiness().plans_missing == ()  # agent 2's plan of step 0 is in


def test_the_clock_loop_waits_on_any_bus_and_ends_with_the_mission(scenario) -> None:
    sim = MemoryBus()
    out = listen(sim)
    driver = AgentDriver(scenario, 2, sim.peer(), KEYS, timing=AgentTiming(pose_wait=0.5))
    driver.start()
    stop = threading.Event()
    result: list[int] = []
    thread = threading.Thread(target=lambda: result.append(driver.run(stop)), daemon=True)
    thread.start()
    try:
        for k in range(2):
            sim_step(sim, k)
            deadline = time.monotonic() + 30
            while driver.steps_done <= k and time.monotonic() < deadline:
                time.sleep(0.01)
            assert driver.steps_done == k + 1
        sim.publish(KEYS.clock(), Clock(0.2, -1, 0.1))  # mission over
        thread.join(10)
        assert result == [0]
    finally:
        stop.set()
        thread.join(10)
    cmds = [m for m in (decode(p) for _k, p in out.drain()) if isinstance(m, CmdVel)]
    assert [c.step for c in cmds] == [0, 1]


def test_lead_is_mission_time_now_plus_the_usual_planning_time() -> None:
    """The least-delayed tick fixes mission time on this machine; the lead adds the median of
    the recent planning times and never exceeds Δt."""
    lead = LeadEstimate()
    assert lead.lead(1.0, 0.1, 50.0) == 0.0  # no tick seen yet: nothing to go by
    for k, late in enumerate((0.004, 0.001, 0.030, 0.002)):  # taken in 1–30 ms after the tick
        lead.clock_seen(0.1 * k, 100.0 + 0.1 * k + late)
    for work in (0.008, 0.012, 0.010):
        lead.worked(work)
    # at wall 100.325 it is mission time 0.324; the step of t = 0.3 plans 24 ms in, +10 ms
    assert lead.lead(0.3, 0.1, 100.325) == pytest.approx(0.034)
    assert lead.lead(0.3, 0.1, 100.9) == pytest.approx(0.1)  # capped at one step
    assert lead.lead(0.5, 0.1, 100.2) == 0.0  # a step ahead of time: no negative lead


def test_only_a_real_time_clock_defers_solver_builds(scenario) -> None:
    """Lockstep builds each solver size on first use (reproducible); real time solves an unbuilt
    size in a larger built one and builds it off the step."""
    keys = Keys("fl")
    drv = AgentDriver(scenario, 1, MemoryBus(), keys)
    drv.start_step(Clock(0.0, 0, 0.1, lockstep=True))
    assert not drv.node.planner.solver.deferred
    drv.start_step(Clock(0.1, 1, 0.1, lockstep=False))
    assert drv.node.planner.solver.deferred


def test_a_late_step_puts_its_soft_refine_off_until_after_the_command(
    scenario, monkeypatch
) -> None:
    """A real-time step that is about to solve more than ``HURRY_AFTER`` of Δt after its tick
    puts its soft-slack refinement off (``NmpcSolver.defer_refines``); that refinement runs
    after the step's ``cmd_vel`` is out while at least ``REFINE_BEFORE`` of Δt is left before
    the next clock, and is left waiting when less is. A step on time and a lockstep step put
    nothing off."""
    sim = MemoryBus()
    out = listen(sim)
    driver = AgentDriver(scenario, 2, sim.peer(), KEYS)
    driver.start()
    solver = driver.node.planner.solver
    ran: list[tuple[int, bool]] = []  # per refinement run: step, was its command out
    step = 0

    def refine() -> bool:
        ran.append((step, any(k == KEYS.cmd_vel(2) for k, _p in out.drain())))
        solver._refine = None
        return True

    solve = solver.solve
    deferred: list[bool] = []

    def solve_leaving_a_refine(inp):  # as if every RTI point needed a soft refinement
        sol = solve(inp)
        deferred.append(solver.defer_soft)
        solver._refine = object() if solver.defer_soft else None
        return sol

    monkeypatch.setattr(solver, "refine_pending", refine)
    monkeypatch.setattr(solver, "solve", solve_leaving_a_refine)
    driver.run_step(sim_step(sim, 0))  # lockstep
    # step 1 builds the real-time instance (full soft room) and may overrun; step 2 is about
    # to solve 60 ms after its tick (40 ms left when its command is out), step 3 on time,
    # step 4 80 ms after (20 ms left, under 30 % of Δt)
    late = {2: 0.06, 3: 0.0, 4: 0.08}
    for step in (1, 2, 3, 4):
        t = 0.1 * step
        for body, (x, y, th) in START.items():
            sim.publish(KEYS.pose(body), Pose(body, t, x, y, th, frame=step))
        sim.publish(KEYS.clock(), Clock(t, step, 0.1, lockstep=False))
        driver.lead = LeadEstimate()  # the clocks here follow the steps, not a schedule:
        driver.pump()  # each one's arrival is its tick
        clock = driver.next_clock()
        assert clock is not None and not clock.lockstep
        driver.start_step(clock)
        driver.wait_until(lambda c=clock: driver.node.has_pose(c.t), 1.0)
        driver.begin()
        if step in late:  # the tick as if it had come that long before the solve
            driver.lead = LeadEstimate()
            driver.lead.clock_seen(t, time.monotonic() - late[step])
        driver.finish()
        if step > 1:
            assert solver.refine_waiting == (step == 4)
    assert deferred[0] is False  # lockstep
    assert deferred[2:] == [True, False, True]
    assert [r for r in ran if r[0] > 1] == [(2, True)]  # after its cmd_vel


def neighbours_lost(driver: AgentDriver) -> list:
    events = []
    driver.on_event = events.append
    return events


def two_agents_after_step(scenario) -> tuple[MemoryBus, list[AgentDriver]]:
    """Agents 1 and 2 through step 0, both finished: waiting for the next clock."""
    sim = MemoryBus()
    drivers = [AgentDriver(scenario, i, sim.peer(), KEYS) for i in (1, 2)]
    for d in drivers:
        d.start()
    sim_step(sim, 0)
    for d in drivers:
        d.pump()
        d.start_step(d.next_clock())
    for d in drivers:
        d.begin()
    for d in drivers:
        d.pump()
        d.finish()
    return sim, drivers


def test_a_neighbour_leaving_for_the_end_of_the_mission_is_not_lost(scenario) -> None:
    """Agent 2 got the end-of-mission clock first and left: agent 1, between its steps, holds
    the loss until its own next clock, which ends the mission, and re-allocates nothing."""
    sim, (one, _two) = two_agents_after_step(scenario)
    seen = neighbours_lost(one)
    one._on_presence(KEYS.alive_agent(2), False)
    one.pump()
    assert 2 in one.node.live
    sim.publish(KEYS.clock(), Clock(0.1, -1, 0.1))
    one.pump()
    assert not [e for e in seen if isinstance(e, NeighbourLost)]


def test_a_neighbour_that_died_between_steps_is_lost_when_the_next_step_starts(scenario) -> None:
    sim, (one, _two) = two_agents_after_step(scenario)
    seen = neighbours_lost(one)
    one._on_presence(KEYS.alive_agent(2), False)
    one.pump()
    sim_step(sim, 1)
    one.pump()
    one.start_step(one.next_clock())
    assert 2 not in one.node.live
    assert not one.readiness().mvalues_missing  # the step does not wait for it
    one.begin()
    assert [e.neighbour for e in seen if isinstance(e, NeighbourLost)] == [2]


def agent_1_on_its_thread(scenario, timing: AgentTiming):
    """Agent 1 running its clock loop on a thread, with neighbours 2 and 3 present (played by
    ``others``): (sim bus, everything it sent, its driver, others, the stop event, its thread)."""
    sim = MemoryBus()
    out = listen(sim)
    driver = AgentDriver(scenario, 1, sim.peer(), KEYS, timing=timing)
    driver.start()
    others = sim.peer()
    for j in (2, 3):
        others.declare_token(KEYS.alive_agent(j))
    stop = threading.Event()
    thread = threading.Thread(target=driver.run, args=(stop,), daemon=True)
    thread.start()
    return sim, out, driver, others, stop, thread


def test_an_agent_on_its_own_thread_wakes_when_the_last_m_value_is_in(scenario) -> None:
    """An agent running its clock loop on a thread of its own waits for its neighbours'
    M-values by key: it wakes when the last one it needs is in, not at a re-check or when the
    exchange wait (5 s here) runs out. The test plays the two neighbours (one process runs one
    agent's NMPC at a time: the solver is not for concurrent threads)."""
    sim, out, driver, others, stop, thread = agent_1_on_its_thread(
        scenario, AgentTiming(exchange_wait=5.0)
    )
    try:
        for k in range(3):
            sim_step(sim, k)
            for j in (2, 3):  # one after the other, while agent 1 waits for both
                time.sleep(0.03)
                others.publish(KEYS.mvalue(j), MValue(j, k, 0.1 * k, 1.0, 0.5, 0.9))
            deadline = time.monotonic() + 60
            while driver.steps_done <= k and time.monotonic() < deadline:
                time.sleep(0.01)
            assert driver.steps_done == k + 1
        sim.publish(KEYS.clock(), Clock(0.3, -1, 0.1))  # mission over
    finally:
        stop.set()
        thread.join(10)
    telemetry = [m for m in (decode(p) for _k, p in out.drain()) if isinstance(m, Telemetry)]
    assert [(m.agent, m.step) for m in telemetry] == [(1, 0), (1, 1), (1, 2)]
    # a wait that slept through its wake-up would see the M-values only at its next re-check
    # (0.25 s) or at the 5 s timeout; woken by the last one, the exchange takes the ~60 ms the
    # neighbours take to send theirs
    assert max(m.exchange_ms for m in telemetry) < 200.0


def test_telemetry_splits_the_exchange_and_counts_what_it_missed(scenario) -> None:
    """The clock comes before the agent's own pose (as it can through the gateway) and one of
    its two neighbours never sends its M-value: the step's telemetry says how long the pose
    took, that the exchange waited out its deadline, and for how many M-values."""
    sim, out, driver, others, stop, thread = agent_1_on_its_thread(
        scenario, AgentTiming(pose_wait=2.0, exchange_wait=0.3)
    )
    try:
        sim.publish(KEYS.clock(), Clock(0.0, 0, 0.1))
        time.sleep(0.1)
        sim_step(sim, 0)  # the poses, and the same clock again
        others.publish(KEYS.mvalue(2), MValue(2, 0, 0.0, 1.0, 0.5, 0.9))
        deadline = time.monotonic() + 60
        while driver.steps_done < 1 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert driver.steps_done == 1
    finally:
        stop.set()
        thread.join(10)
    (tel,) = [m for m in (decode(p) for _k, p in out.drain()) if isinstance(m, Telemetry)]
    assert tel.late_mvalues == 1 and tel.late_plans == 0
    assert 90.0 <= tel.pose_ms < tel.exchange_ms
    assert tel.exchange_ms - tel.pose_ms >= 290.0  # the exchange waited its 0.3 s out


def test_a_neighbour_that_skipped_a_step_does_not_hold_the_exchange(scenario) -> None:
    """Agent 2 skipped step 1 (busy, in real time): it has no plan of step 1, and its M-value of
    step 2 carries its plan of step 0. Agent 1 wakes when that M-value is in and plans with that
    plan, instead of sleeping until a re-check (0.25 s) or its 5 s exchange wait for a plan
    that never comes."""
    sim, out, driver, others, stop, thread = agent_1_on_its_thread(
        scenario, AgentTiming(exchange_wait=5.0)
    )

    def plan(j: int, k: int) -> Plan:
        x, y, _ = START[f"agent{j}"]
        return Plan(j, k, 0.1 * k, 0.1, (x,) * 31, (y,) * 31)

    try:
        for k in range(3):
            sim_step(sim, k)
            time.sleep(0.03)
            # each M-value carries its sender's newest plan: agent 2's is still of step 0
            newest = {2: plan(2, 0) if k > 0 else None, 3: plan(3, k - 1) if k > 0 else None}
            for j in (2, 3):
                mv = MValue(j, k, 0.1 * k, 1.0, 0.5, 0.9, plan=newest[j])
                others.publish(KEYS.mvalue(j), mv)
            deadline = time.monotonic() + 60
            while driver.steps_done <= k and time.monotonic() < deadline:
                time.sleep(0.01)
            assert driver.steps_done == k + 1
    finally:
        stop.set()
        thread.join(10)
    telemetry = [m for m in (decode(p) for _k, p in out.drain()) if isinstance(m, Telemetry)]
    last = telemetry[-1]
    assert last.step == 2 and (last.late_mvalues, last.late_plans) == (0, 0)
    assert last.exchange_ms < 200.0
