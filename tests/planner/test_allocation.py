"""Section IV: time shifting by the priority command (rules i–iii), extension of static obstacle
tasks, the eq. 35 bid and the eq. 36 allocation — with the numbers worked out by hand, and the
vineyard's own allocation of "one agent follow me later"."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from stlfleet.planner.allocation import (
    TaskSets,
    allocate,
    apply_command,
    bid,
    is_static,
    shift_for,
    work_end,
)
from stlfleet.planner.commands import command_tasks, parse_command
from stlfleet.planner.priority import PriorityWeights, m_value
from stlfleet.planner.scenario import load_scenario
from stlfleet.planner.stl import Predicate, Task

VINEYARD = Path(__file__).resolve().parents[2] / "scenarios" / "vineyard.toml"
W = PriorityWeights()
HUMAN = (3.2, 4.0)


def go(center, a, b, uid="", origin="scenario"):
    return Task("F", Predicate("reach", center, 0.2), a, b, uid=uid, origin=origin)


def pole(center=(1.5, 0.9), b=60.0):
    return Task("G", Predicate("avoid", center, 0.4), 0.0, b, hard=True, origin="scenario")


A = go((0.6, 3.0), 15, 30, "a")  # finished by t_h = 45
B = go((0.6, 4.1), 45, 60, "b")  # unfinished at t_h = 45
SETS = TaskSets(hard=(pole(),), soft=(A, B))
# a human "go to my position" task with relative window [0, 15] (Table II, D = 15 s)
HUMAN_GO = Task("F", Predicate("reach", HUMAN, 0.6), 0.0, 15.0, origin="cmd")
HUMAN_AVOID = Task("G", Predicate("avoid", (2.0, 2.0), 0.3), 0.0, 15.0, hard=True, origin="cmd")


def command(sets=SETS, *, kind="now", at=None, t_h=45.0, takes=True, hard=(), soft=(HUMAN_GO,)):
    return apply_command(
        sets,
        hard=hard,
        soft=soft,
        duration=15.0,
        priority_kind=kind,
        at_time=at,
        t_h=t_h,
        takes_soft=takes,
        uid_prefix="c7",
    )


def windows(tasks):
    return [(t.a, t.b) for t in tasks]


def test_task_sets_count_and_all():
    assert SETS.count == 3
    assert SETS.all() == (SETS.hard[0], A, B)


def test_work_end_is_max_deadline_not_before_command():
    assert work_end((A, B), 45.0) == 60.0
    assert work_end((A, B), 100.0) == 100.0  # all done: Δt_φ = t_h
    assert work_end((), 12.0) == 12.0


def test_is_static_only_for_scenario_g_avoid_hard():
    assert is_static(pole())
    assert not is_static(HUMAN_AVOID)  # from a command
    assert not is_static(A)  # soft reach
    soft_avoid = Task("G", Predicate("avoid", (0, 0), 0.3), 0, 10, hard=False)
    assert not is_static(soft_avoid)
    f_avoid = Task("F", Predicate("avoid", (0, 0), 0.3), 0, 10, hard=True)
    assert not is_static(f_avoid)


def test_now_delays_unfinished_originals_and_starts_human_tasks_at_t_h():
    # rule (i), t_h = 45, Δt_ψ = 15: A (b = 30 ≤ 45) stays [15, 30]; B (b = 60 > 45) → [60, 75];
    # the human task [0, 15] starts at t_h → [45, 60]
    sets, info = command()
    assert windows(sets.soft) == [(15.0, 30.0), (60.0, 75.0), (45.0, 60.0)]
    assert sets.soft[0] is A
    human = sets.soft[2]
    assert human.added == 45.0
    assert human.uid == "c7:s:0"
    assert human.predicate == HUMAN_GO.predicate
    assert info["start"] == 45.0
    assert info["dt_phi"] == 60.0  # before the shift
    assert info["dt_psi"] == 15.0
    assert info["delay"] == 15.0
    # the pole G[0, 60] is stretched to the new mission end 75 (= Δt_φ 60 + Δt_ψ 15)
    assert info["mission_end"] == 75.0
    assert windows(sets.hard) == [(0.0, 75.0)]


def test_now_delays_a_task_in_progress():
    # F[40, 50] is unfinished at t_h = 45 (b > t_h): delayed by 15 → [55, 65]
    running = go((1.0, 1.0), 40, 50, "r")
    sets, _ = command(TaskSets((), (running,)))
    assert windows(sets.soft) == [(55.0, 65.0), (45.0, 60.0)]


def test_later_starts_human_tasks_after_own_work():
    # rule (ii): Δt_φ = max b = 60 → human task [60, 75]; originals unchanged
    sets, info = command(kind="later")
    assert windows(sets.soft) == [(15.0, 30.0), (45.0, 60.0), (60.0, 75.0)]
    assert sets.soft[:2] == (A, B)
    assert info["start"] == 60.0
    assert info["delay"] == 0.0
    assert info["mission_end"] == 75.0
    assert windows(sets.hard) == [(0.0, 75.0)]


def test_later_when_all_work_is_done_starts_at_t_h():
    # t_h = 100 > 60: Δt_φ = t_h = 100 → human task [100, 115]
    sets, info = command(kind="later", t_h=100.0)
    assert windows(sets.soft) == [(15.0, 30.0), (45.0, 60.0), (100.0, 115.0)]
    assert info["start"] == 100.0
    assert info["dt_phi"] == 100.0
    assert windows(sets.hard) == [(0.0, 115.0)]


def test_at_time_delays_tasks_ending_after_it():
    # rule (iii), T = 50 at t_h = 45: B (b = 60 > 50) is delayed by Δt_ψ = 15 → [60, 75];
    # A (b = 30) unchanged; the human task starts at T → [50, 65]
    sets, info = command(kind="at", at=50.0)
    assert windows(sets.soft) == [(15.0, 30.0), (60.0, 75.0), (50.0, 65.0)]
    assert info["start"] == 50.0
    assert info["delay"] == 15.0
    assert info["mission_end"] == 75.0


def test_at_time_after_all_work_leaves_originals():
    # T = 80 > every b: nothing delayed, human task [80, 95], pole stretched to 95
    sets, _ = command(kind="at", at=80.0)
    assert windows(sets.soft) == [(15.0, 30.0), (45.0, 60.0), (80.0, 95.0)]
    assert windows(sets.hard) == [(0.0, 95.0)]


def test_at_time_in_the_past_starts_now():
    # T = 10 < t_h = 45: the start is clamped to t_h; B (b = 60 > 45) delayed to [60, 75]
    sets, info = command(kind="at", at=10.0)
    assert info["start"] == 45.0
    assert windows(sets.soft) == [(15.0, 30.0), (60.0, 75.0), (45.0, 60.0)]


def test_shift_for_errors():
    with pytest.raises(ValueError, match="needs a time"):
        shift_for("at", None, 45.0, (A,), 15.0)
    with pytest.raises(ValueError, match="unknown priority 'soon'"):
        shift_for("soon", None, 45.0, (A,), 15.0)


def test_static_obstacles_never_shrink_and_others_are_not_stretched():
    # a pole already valid to 170 stays [0, 170]; a command's hard task G[0, 15] placed at 45
    # keeps [45, 60]
    long_pole = pole(b=170.0)
    sets, info = command(TaskSets((long_pole,), (A, B)), hard=(HUMAN_AVOID,))
    assert windows(sets.hard) == [(0.0, 170.0), (45.0, 60.0)]
    assert sets.hard[1].uid == "c7:h:0"
    assert info["mission_end"] == 75.0


def test_hard_human_tasks_added_even_without_the_soft_ones():
    # an agent not chosen for Ψ_S still gets Ψ_H; its soft tasks are not delayed. Mission end =
    # max(b of soft 60, non-static hard 60, t_h 45) = 60: the pole G[0, 60] stays as it is
    sets, info = command(takes=False, hard=(HUMAN_AVOID,))
    assert sets.soft == (A, B)
    assert windows(sets.hard) == [(0.0, 60.0), (45.0, 60.0)]
    assert sets.hard[1].added == 45.0
    assert "delay" not in info
    assert info["mission_end"] == 60.0
    # with a short pole G[0, 40] it is stretched to 60
    sets, _ = command(TaskSets((pole(b=40.0),), (A, B)), takes=False, hard=(HUMAN_AVOID,))
    assert windows(sets.hard) == [(0.0, 60.0), (45.0, 60.0)]


def test_bid_eq35_by_hand():
    # SETS: 1 hard + 2 soft = 3 tasks; t_h = 45 → Δt_φ = 60; Δt_ψ = 15; M22 = 100
    # 100 + 100 · 3 + 1 · (60 + 15) = 475
    value, terms = bid(SETS, 100.0, 45.0, 15.0, W)
    assert value == pytest.approx(475.0)
    assert terms == pytest.approx(
        {
            "m22": 100.0,
            "fairness": 300.0,
            "total_time": 75.0,
            "n_tasks": 3.0,
            "dt_phi": 60.0,
            "dt_psi": 15.0,
        }
    )
    # all work done by t_h = 90: Δt_φ = 90 → 100 + 300 + 105 = 505
    assert bid(SETS, 100.0, 90.0, 15.0, W)[0] == pytest.approx(505.0)


def test_allocate_lowest_values_ties_by_id():
    bids = {1: 1809.0, 2: 1420.0, 3: 1734.0}
    assert allocate(bids, 1) == (2,)
    assert allocate(bids, 2) == (2, 3)
    assert allocate(bids, 3) == (2, 3, 1)
    assert allocate(bids, 5) == (2, 3, 1)  # more asked than agents: everyone
    assert allocate({4: 10.0, 2: 10.0, 3: 11.0}, 1) == (2,)  # tie → lower id
    assert allocate({1: float("nan"), 2: 50.0}, 1) == (2,)  # a NaN bid never wins


def test_allocate_rejects_n_below_one():
    with pytest.raises(ValueError, match="n_h must be ≥ 1"):
        allocate({1: 1.0}, 0)


# --- the vineyard (section V) ---------------------------------------------------------------


@pytest.fixture(scope="module")
def vineyard():
    return load_scenario(VINEYARD)


def vineyard_sets(sc, agent_id):
    end = max(sc.mission_end(), sc.duration)  # 170 s
    return TaskSets(sc.obstacle_tasks(end) + sc.human_task(end), sc.agent(agent_id).tasks)


def human_tasks(sc, text):
    cmd = parse_command(text, places=sc.places, agent_ids=sc.agent_ids)
    hp = tuple(float(v) for v in sc.human.position(45.0))
    return cmd, command_tasks(cmd, places=sc.place_table(), human_position=hp, defaults=sc.defaults)


def test_vineyard_agent2_bid_for_follow_me(vineyard):
    sc = vineyard
    sets = vineyard_sets(sc, 2)
    assert sets.count == 12  # 9 poles + the human rule + F[15,30](shelf 2), F[45,60](shelf 9)
    cmd, ht = human_tasks(sc, "agent 1 and 2 go to my position now")
    assert cmd.subject.agents == (1, 2)
    assert windows(ht.soft) == [(0.0, 15.0)] and ht.hard == ()
    after, _ = apply_command(
        sets,
        hard=ht.hard,
        soft=ht.soft,
        duration=ht.duration,
        priority_kind=cmd.priority.kind,
        at_time=cmd.priority.time,
        t_h=45.0,
        takes_soft=True,
        uid_prefix="hc1",
    )
    # F[15,30] done; F[45,60](shelf 9) → [60, 75]; go to the human at [45, 60]
    assert windows(after.soft) == [(15.0, 30.0), (60.0, 75.0), (45.0, 60.0)]
    assert after.count == 13
    # the poles were valid to 170 > 75: unchanged
    assert {t.b for t in after.hard} == {170.0}
    _, follow = human_tasks(sc, "one agent follow me later")
    # agent 2 stands at its start (0.5, 0.9); at t = 45 its current task is the go-to-human task
    # F[45, 60] centred (3.2, 4.0): M22 = 100 ((3.2 − 0.5)² + (4.0 − 0.9)²) = 100 (7.29 + 9.61)
    # = 1690
    m22, _ = m_value(np.array([0.5, 0.9]), after.soft, 45.0, 0.0, sc.priority)
    assert m22 == pytest.approx(1690.0)
    value, terms = bid(after, m22, 45.0, follow.duration, sc.priority)
    # eq. 35: m22 + w_n · 13 + w_t (Δt_φ 75 + Δt_ψ 15) = m22 + 1300 + 90
    assert terms["n_tasks"] == 13.0
    assert terms["dt_phi"] == 75.0
    assert terms["dt_psi"] == 15.0
    assert value == pytest.approx(m22 + 1300.0 + 90.0)


def test_vineyard_follow_me_goes_to_agent2(vineyard):
    # after HC1 (agents 1, 2, now): agent 1 has 10 + 5 = 15 tasks and Δt_φ = 135 (its last task
    # F[105,120] → [120,135]): 1500 + 150 = 1650 + M22; agent 2: 1300 + 90 = 1390 + M22;
    # agent 3 (not addressed, unchanged): 10 + 4 = 14 tasks, Δt_φ = 150: 1400 + 165 = 1565 + M22.
    # With equal M22 the order is 2, 3, 1 and agent 2 takes "one agent follow me later".
    sc = vineyard
    cmd, ht = human_tasks(sc, "agent 1 and 2 go to my position now")
    bids = {}
    for aid in sc.agent_ids:
        after, _ = apply_command(
            vineyard_sets(sc, aid),
            hard=ht.hard,
            soft=ht.soft,
            duration=ht.duration,
            priority_kind="now",
            at_time=None,
            t_h=45.0,
            takes_soft=aid in cmd.subject.agents,
            uid_prefix="hc1",
        )
        bids[aid] = bid(after, 0.0, 45.0, 15.0, sc.priority)[0]
    assert bids == pytest.approx({1: 1650.0, 2: 1390.0, 3: 1565.0})
    assert allocate(bids, 1) == (2,)
