"""FleetState: the console's picture of the fleet, fed message by message (no Zenoh)."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import msgpack
import pytest
from rich.console import Console

from stlfleet.human_console.render import render_safety, render_status, render_tasks, toolbar_text
from stlfleet.human_console.state import (
    AckNotice,
    AllocationNotice,
    CommandTracker,
    FleetState,
    LiveNotice,
    MissionOverNotice,
    SafetyNotice,
    understand,
)
from stlfleet.planner.scenario import load_scenario
from stlfleet.planner.stl import Predicate, Task
from stlfleet.protocol.codec import encode
from stlfleet.protocol.events import (
    Allocation,
    Deadlock,
    DeadlockResolved,
    HardViolation,
    PriorityChanged,
    SafetyBrake,
)
from stlfleet.protocol.keys import Keys
from stlfleet.protocol.messages import SCHEMA_VERSION, Ack, Clock, Pose, TaskList, Telemetry
from stlfleet.runlog.tasks import records_of

ROOT = Path(__file__).resolve().parents[2]
SC = load_scenario(ROOT / "scenarios" / "vineyard.toml")
KEYS = Keys("testfleet")


class FakeClock:
    """A monotonic clock the test moves by hand (s)."""

    def __init__(self, t: float = 1000.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def make_state(
    live: tuple[int, ...] = (1, 2, 3),
    t: float | None = 45.0,
    human: tuple[float, float] | None = (3.2, 4.0),
) -> tuple[FleetState, FakeClock]:
    clock = FakeClock()
    state = FleetState(SC, keys=KEYS, now=clock)
    for a in live:
        state.on_liveliness(KEYS.alive_agent(a), True)
    if t is not None:
        state.on_message(KEYS.clock(), Clock(t, round(t * 10), 0.1, lockstep=False))
    if human is not None:
        state.on_message(KEYS.pose("human"), Pose("human", t or 0.0, *human, 0.0))
    return state, clock


def telemetry(agent: int, **kw: object) -> Telemetry:
    base: dict[str, object] = dict(
        agent=agent,
        step=450,
        t=45.0,
        status="ok",
        solve_ms=12.5,
        iterations=9,
        eps_h=0.0,
        eps_s=0.01,
        priority=agent,
        m=100.0 * agent,
        cbf={"a1:s1": 0.05, "obstacle:pole 1": 0.3},
        fallback="",
        b_hard=0.3,
    )
    base.update(kw)
    return Telemetry(**base)  # type: ignore[arg-type]


# --- liveliness ------------------------------------------------------------------------------


def test_liveliness_tokens_make_agents_live_and_gone() -> None:
    state, _ = make_state(live=())
    assert state.live == ()
    assert state.on_liveliness(KEYS.alive_agent(2), True) == [LiveNotice(2, True)]
    assert state.on_liveliness(KEYS.alive_agent(2), True) == []  # no change, no notice
    assert state.on_liveliness(KEYS.alive_agent(1), True) == [LiveNotice(1, True)]
    assert state.live == (1, 2)
    assert state.on_liveliness(KEYS.alive_agent(2), False) == [LiveNotice(2, False)]
    assert state.live == (1,) and not state.is_live(2)


def test_liveliness_of_other_fleets_and_unknown_agents_is_ignored() -> None:
    state, _ = make_state(live=())
    assert state.on_liveliness(Keys("other").alive_agent(1), True) == []
    assert state.on_liveliness(KEYS.alive_agent(9), True) == []  # not in the scenario
    assert state.on_liveliness("testfleet/alive/agent/x", True) == []
    assert state.live == ()


# --- clock and human ---------------------------------------------------------------------------


def test_clock_gives_mission_time_and_announces_the_end() -> None:
    state, clock = make_state(t=None)
    assert state.mission_time() is None and state.clock is None
    state.on_message(KEYS.clock(), Clock(12.3, 123, 0.1, lockstep=False))
    assert state.mission_time() == pytest.approx(12.3)
    clock.t += 0.5
    assert state.clock_age() == pytest.approx(0.5)
    assert state.on_message(KEYS.clock(), Clock(12.4, -1, 0.1)) == [MissionOverNotice(12.4)]
    assert state.mission_over
    assert state.on_message(KEYS.clock(), Clock(12.4, -1, 0.1)) == []  # told once


def test_clock_on_another_key_is_dropped() -> None:
    state, _ = make_state(t=None)
    state.on_message(KEYS.pose("human"), Clock(5.0, 50, 0.1))
    assert state.mission_time() is None
    assert state.drops.total == 1


def test_human_position_is_tracked_only_while_the_pose_is_fresh() -> None:
    state, clock = make_state(t=45.0, human=(3.2, 4.0))
    assert state.human_position() == (3.2, 4.0)
    clock.t += 1.0
    assert state.human_position() == (3.2, 4.0)
    clock.t += 1.5  # 2.5 s without a pose: the person is no longer tracked
    assert state.human_position() is None
    assert state.human_age() == pytest.approx(2.5)
    state.on_message(KEYS.pose("human"), Pose("human", 45.0, 3.0, 3.9, 0.0))
    assert state.human_position() == (3.0, 3.9)
    # the wall clock says fresh, but the stamp lags the fleet clock by 3 s
    state.on_message(KEYS.clock(), Clock(48.0, 480, 0.1, lockstep=False))
    assert state.human_position() is None and state.human_age() == pytest.approx(3.0)


def test_poses_of_robots_or_on_a_wrong_key_do_not_move_the_human() -> None:
    state, _ = make_state(human=None)
    state.on_message(KEYS.pose("agent1"), Pose("agent1", 45.0, 1.0, 1.0, 0.0))
    state.on_message(KEYS.pose("agent1"), Pose("human", 45.0, 1.0, 1.0, 0.0))  # key mismatch
    assert state.human_pose is None and state.human_position() is None


# --- per-agent messages ---------------------------------------------------------------------------


def test_telemetry_is_kept_per_agent_with_fallback_counts() -> None:
    state, clock = make_state()
    state.on_message(KEYS.telemetry(1), telemetry(1))
    state.on_message(KEYS.telemetry(1), telemetry(1, step=451, status="fallback", fallback="qp"))
    state.on_message(KEYS.telemetry(1), telemetry(1, step=452))
    tel = state.telemetry(1)
    assert tel is not None and tel.step == 452 and tel.priority == 1
    h = state.health(1)
    assert (h.steps, h.not_ok, h.fallbacks, h.last_fallback) == (3, 1, 1, "qp")
    assert state.telemetry(2) is None and state.health(2).steps == 0
    clock.t += 4.0
    assert state.telemetry_age(1) == pytest.approx(4.0)


VIOLATION = "agent2 at 0.386 m (d_safe 0.4)"


def shown(renderable: object, colour: bool = False) -> str:
    """What the person sees: the renderable printed 200 columns wide (ANSI colours if asked)."""
    console = Console(width=200, color_system="standard" if colour else None, force_terminal=colour)
    with console.capture() as cap:
        console.print(renderable)
    return cap.get()


def test_hard_violations_brakes_and_yielding_are_counted_per_agent() -> None:
    state, _ = make_state()
    state.on_message(KEYS.telemetry(2), telemetry(2))
    bad = telemetry(2, step=451, t=45.1, status="hard_violation", violation=VIOLATION, b_hard=-0.01)
    state.on_message(KEYS.telemetry(2), bad)
    state.on_message(KEYS.telemetry(2), telemetry(2, step=452, t=45.2, safety="filtered"))
    state.on_message(
        KEYS.telemetry(2),
        telemetry(2, step=453, t=45.3, status="hard_slack", fallback="hard_slack", safety="brake"),
    )
    state.on_message(
        KEYS.telemetry(2),
        telemetry(2, step=454, t=45.4, status="hard_violation", violation="pole 3: b = -0.012"),
    )
    h = state.health(2)
    assert (h.steps, h.not_ok, h.hard_violations, h.hard_slack) == (5, 3, 2, 1)
    assert (h.filtered, h.brakes) == (1, 1)
    assert h.last_violation == "pole 3: b = -0.012" and h.last_violation_t == pytest.approx(45.4)
    # a hard slack is not an NMPC fallback, even when the chain names it
    assert (h.fallbacks, h.last_fallback) == (0, "")
    state.on_message(KEYS.telemetry(2), telemetry(2, step=455, t=45.5, yielding=3))
    tel = state.telemetry(2)
    assert tel is not None and tel.yielding == 3 and state.health(2).hard_violations == 2


def test_status_shows_violations_in_red_and_the_step_honestly() -> None:
    state, _ = make_state()
    state.on_message(KEYS.telemetry(1), telemetry(1))
    state.on_message(
        KEYS.telemetry(2), telemetry(2, status="hard_violation", violation=VIOLATION, b_hard=-0.01)
    )
    state.on_message(
        KEYS.telemetry(3), telemetry(3, status="hard_slack", safety="brake", yielding=1)
    )
    out = shown(render_status(state, SC))
    header = next(line for line in out.splitlines() if "solve ms" in line)
    assert "hard viol." in header and "filtered/brake" in header
    row1 = next(line for line in out.splitlines() if line.split()[:2] == ["1", "yes"])
    assert row1.split()[2:6] == ["1", "100.0", "ok", "12.5"]
    row2 = next(line for line in out.splitlines() if line.split()[:2] == ["2", "yes"])
    assert "hard_violation" in row2 and " ok " not in row2
    assert row2.split()[8:10] == ["1", "0/0"]  # 1 hard-violation step, no filter, no brake
    row3 = next(line for line in out.splitlines() if line.split()[:2] == ["3", "yes"])
    assert "hard_slack, brake, yielding to 1" in row3 and "0/1" in row3
    assert f"agent 2: 1 step broke a hard constraint; last at t=45.0 s: {VIOLATION}" in out
    coloured = shown(render_status(state, SC), colour=True)
    assert f"\x1b[1;31magent 2: 1 step broke a hard constraint; last at t=45.0 s: {VIOLATION}" in (
        coloured
    )
    # the tasks view says what the step was, with the reason
    tasks = shown(render_tasks(state, 2))
    assert f"step hard_violation ({VIOLATION})" in tasks.replace("\n", " ")
    assert "step hard_slack, brake, yielding to 1" in shown(render_tasks(state, 3))
    # and the toolbar names the agent whose latest step broke a hard constraint
    bar = toolbar_text(state)
    assert "HARD VIOLATION: agent 2" in bar and "braking: 3" in bar
    state.on_message(KEYS.telemetry(2), telemetry(2, step=451))
    assert "HARD VIOLATION" not in toolbar_text(state)


def test_safety_events_become_notices_without_flooding() -> None:
    state, _ = make_state()
    violation = HardViolation(45.0, 2, VIOLATION, -0.014)
    first = state.on_message(KEYS.event(2), violation)
    assert first == [SafetyNotice(violation, 0)]
    # the same violation step after step: counted, told again a second later
    for k in range(1, 10):
        again = HardViolation(45.0 + 0.1 * k, 2, VIOLATION, -0.014)
        assert state.on_message(KEYS.event(2), again) == []
    (again,) = state.on_message(KEYS.event(2), HardViolation(46.0, 2, VIOLATION, -0.014))
    assert isinstance(again, SafetyNotice) and again.suppressed == 9
    text = render_safety(again)
    assert str(text).startswith(f"HARD VIOLATION: agent 2 at t=46.0 s: {VIOLATION} (b_hard -0.014)")
    assert "+9 more" in str(text)
    assert any("red" in str(span.style) for span in text.spans)
    # another agent's violation is told at once
    assert len(state.on_message(KEYS.event(1), HardViolation(45.5, 1, "", 1e3))) == 1
    (brake,) = state.on_message(KEYS.event(3), SafetyBrake(45.2, 3, "no safe command"))
    assert str(render_safety(brake)) == (
        "BRAKE: agent 3 at t=45.2 s: nothing safe to do, it braked (no safe command)"
    )
    deadlock = Deadlock(50.0, 1, (1, 3), 3, 1, "no progress for 5 s")
    (dl,) = state.on_message(KEYS.event(1), deadlock)
    assert str(render_safety(dl)) == (
        "deadlock: agent 1 at t=50.0 s with agents 1, 3; agent 3 yields (no progress for 5 s)"
    )
    (done,) = state.on_message(KEYS.event(1), DeadlockResolved(53.0, 1, 3))
    assert "deadlock resolved" in str(render_safety(done)) and "agent 3 yielded" in str(
        render_safety(done)
    )
    assert str(render_safety(state.on_message(KEYS.event(1), HardViolation(48.0, 1, "", 1e3))[0]))
    assert "b_hard" not in str(render_safety(SafetyNotice(HardViolation(48.0, 1, "", 1e3))))
    # a garbled event body is dropped with its reason, counted, and makes no notice
    body = {"t": 47.0, "agent": 3, "reason": "pole 3 broken", "b_hard": "low"}
    bad = msgpack.packb({"v": SCHEMA_VERSION, "type": "HardViolation", "body": body})
    assert state.on_sample(KEYS.event(3), bad) == []
    assert state.drops.counts() == {("wrong_type", KEYS.event(3)): 1}
    assert "HardViolation.b_hard" in state.drops.details()[("wrong_type", KEYS.event(3))]


def test_a_message_whose_sender_does_not_match_its_key_is_dropped() -> None:
    state, _ = make_state()
    state.on_message(KEYS.telemetry(2), telemetry(1))  # agent 1's telemetry on agent 2's key
    state.on_message(KEYS.ack(1), telemetry(1))  # telemetry on the ack key
    state.on_message(Keys("other").telemetry(1), telemetry(1))
    assert state.telemetry(1) is None and state.telemetry(2) is None
    assert state.drops.total == 3


def test_garbage_payloads_are_counted_not_raised() -> None:
    state, _ = make_state()
    assert state.on_sample(KEYS.telemetry(1), b"\x00\xffnot msgpack") == []
    assert state.on_sample(KEYS.telemetry(1), encode(telemetry(1))) == []
    assert state.telemetry(1) is not None
    assert state.drops.total == 1


def test_task_lists_replace_the_scenario_tasks() -> None:
    state, _ = make_state()
    initial = state.tasks(2)
    assert initial.source == "scenario"
    # the agent's own start: 9 poles and the human (hard), shelf 2 and shelf 9 (soft)
    assert len(initial.hard) == 10 and [t.label for t in initial.soft] == ["shelf 2", "shelf 9"]
    assert [t.uid for t in initial.soft] == ["a2:s0", "a2:s1"]
    assert state.work_end(2, 45.0) == 60.0 and state.work_end(2, 70.0) == 70.0
    extra = Task("F", Predicate("reach", (3.2, 4.0), 0.6), 60.0, 75.0, label="human", uid="c:s:0")
    records = records_of((*initial.tasks, extra))
    state.on_message(KEYS.tasks(2), TaskList(2, 46.0, records))
    now = state.tasks(2)
    assert now.source == "agent" and now.t == 46.0 and len(now.tasks) == 13
    assert state.work_end(2, 45.0) == 75.0
    # a list with a task the planner refuses (its window) is dropped and the last good one kept
    for window in ((75.0, 60.0), (-1.0, 5.0)):
        bad = replace(records[-1], window=window)
        state.on_message(KEYS.tasks(2), TaskList(2, 47.0, (*records[:-1], bad)))
    assert state.tasks(2).t == 46.0 and state.drops.total == 2


def test_acks_and_allocations_are_kept_per_command() -> None:
    state, _ = make_state()
    ack = Ack(2, "c-1", True, "", True, ("F[60,75] reach human r=0.6 (soft)",), {"2": 10.0})
    assert state.on_message(KEYS.ack(2), ack) == [AckNotice(ack)]
    event = Allocation(
        45.1,
        3,
        "c-1",
        "one agent follow me later",
        winners=(2,),
        bids={"1": 30.0, "2": 10.0, "3": 20.0},
        terms={"2": {"m22": 5.0, "fairness": 1200.0, "total_time": 75.0}},
    )
    notices = state.on_message(KEYS.event(3), event)
    assert notices == [AllocationNotice(event)]
    assert state.acks("c-1") == {2: ack}
    assert state.allocations("c-1") == {3: event}
    # other events are not allocations; an allocation on another agent's key is dropped
    assert state.on_message(KEYS.event(1), PriorityChanged(45.0, 1, (1, 2, 3))) == []
    assert state.on_message(KEYS.event(1), event) == []
    assert state.allocations("c-1") == {3: event}


# --- following commands ----------------------------------------------------------------------


def test_tracker_settles_when_every_live_agent_answered() -> None:
    state, clock = make_state()
    tracker = CommandTracker(3.0, now=clock)
    u = understand("agent 1 go to shelf 4 now", SC, state)
    sent = tracker.add("c-1", u)
    assert sent.expected == {1, 2, 3} and sent.addressed == {1}
    assert tracker.on_ack(Ack(1, "c-1", True, "", True, ("x",))) is sent
    assert tracker.on_ack(Ack(1, "someone-else", True)) is None
    assert not sent.complete and tracker.pending() == [sent]
    tracker.on_ack(Ack(2, "c-1", True))
    tracker.on_ack(Ack(3, "c-1", True))
    assert sent.complete and sent.ok and sent.takers == (1,) and tracker.pending() == []


def test_tracker_reports_silent_agents_once_after_the_timeout() -> None:
    state, clock = make_state()
    tracker = CommandTracker(3.0, now=clock)
    sent = tracker.add("c-1", understand("agent 1 go to shelf 4 now", SC, state))
    tracker.on_ack(Ack(2, "c-1", True))
    clock.t += 2.9
    assert tracker.due() == []
    clock.t += 0.2
    (timeout,) = tracker.due()
    assert timeout.command is sent
    assert timeout.missing_addressed == (1,) and timeout.missing_others == (3,)
    assert tracker.due() == [] and sent.settled and not sent.ok


def test_tracker_stops_waiting_for_an_agent_that_went_away() -> None:
    state, clock = make_state()
    tracker = CommandTracker(3.0, now=clock)
    sent = tracker.add("c-1", understand("all agents go to shelf 4 now", SC, state))
    tracker.on_ack(Ack(1, "c-1", True, took=True))
    tracker.on_ack(Ack(2, "c-1", True, took=True))
    tracker.on_lost(3)
    assert sent.complete


def test_tracker_needs_the_allocation_of_an_n_agents_command() -> None:
    state, clock = make_state()
    tracker = CommandTracker(3.0, now=clock)
    sent = tracker.add("c-1", understand("one agent follow me later", SC, state))
    for a in (1, 2, 3):
        tracker.on_ack(Ack(a, "c-1", True, took=a == 2))
    assert not sent.complete
    alloc = Allocation(45.0, 1, "c-1", "one agent follow me later", (2,), {"2": 1.0})
    assert tracker.on_allocation(alloc) == (sent, True)
    assert sent.complete
    other = Allocation(45.0, 3, "c-1", "one agent follow me later", (3,), {"2": 1.0})
    assert tracker.on_allocation(other) == (sent, False)
    assert sent.disagreements == [other]


def test_ack_timeout_must_be_positive() -> None:
    with pytest.raises(ValueError, match="ack_timeout"):
        CommandTracker(0.0)


def test_state_and_render_load_no_transport() -> None:
    check = (
        "import sys, human_console.state, human_console.render\n"
        "print(','.join(sorted(m for m in sys.modules if m.split('.')[0] == 'zenoh')))"
    )
    out = subprocess.run(
        [sys.executable, "-c", check], capture_output=True, text=True, cwd=ROOT, timeout=60
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == ""


def test_a_closed_task_shows_when_it_was_met_and_its_robustness_from_the_poses() -> None:
    state, _ = make_state(t=0.0)
    shelf2 = SC.places["shelf 2"].center  # agent 2's F[15,30] goal
    for k in range(0, 351):  # 35 s at 10 Hz: agent 2 arrives at t = 20 s and stays
        t = k * 0.1
        x, y = (0.5, 0.9) if t < 20.0 else shelf2
        state.on_message(KEYS.pose("agent2"), Pose("agent2", t, x, y, 0.0))
        state.on_message(KEYS.pose("agent3"), Pose("agent3", t, 0.9, 1.25, 0.0))  # never goes
    state.on_message(KEYS.clock(), Clock(35.0, 350, 0.1, lockstep=False))
    tasks = shown(render_tasks(state, 2))
    row = next(line for line in tasks.splitlines() if "F[15,30]" in line)
    assert "closed" in row and "met at t=20.0 s" in row and "ρ +0.200" in row
    assert "not engaged" not in row
    missed = next(line for line in shown(render_tasks(state, 3)).splitlines() if "F[15,30]" in line)
    assert "NOT met" in missed and "ρ -" in missed
    # still open: no verdict yet
    assert "F[45,60]" in tasks and state.outcome(2, SC.agent(2).tasks[1]) is None
