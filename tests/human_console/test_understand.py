"""The console's check of a command before sending: rejections with caret and hint, and the echo
of what was understood with windows in mission time (section IV rules i–iii)."""

from __future__ import annotations

from dataclasses import replace

import pytest

from stlfleet.human_console.render import render_error, render_understood
from stlfleet.human_console.state import understand
from stlfleet.planner.commands import CommandError
from stlfleet.planner.scenario import Obstacle, Place, Scenario
from stlfleet.planner.stl import Predicate, Task
from stlfleet.protocol.messages import Pose, TaskList
from stlfleet.runlog.tasks import records_of
from tests.human_console.test_state import KEYS, SC, make_state


def reject(text: str, **kw: object) -> CommandError:
    state, _ = make_state(**kw)  # type: ignore[arg-type]
    with pytest.raises(CommandError) as info:
        understand(text, SC, state)
    return info.value


def caret_column(err: CommandError) -> int:
    """Column of the caret in the 3-line rendering (text indented by two)."""
    lines = str(err).split("\n")
    return lines[2].index("^") - 2


# --- rejections: nothing is sent -----------------------------------------------------------


def test_a_typo_in_a_place_is_rejected_with_caret_and_hint() -> None:
    err = reject("agent 1 go to shelf 13 now")
    assert err.message == "unknown place 'shelf 13'"
    assert err.position == len("agent 1 go to ") == caret_column(err)
    assert "did you mean 'shelf 1' or 'shelf 3'?" in err.hint
    shown = render_error(err).plain
    assert shown.startswith("not sent: unknown place 'shelf 13' (at column 15)")
    assert "\n  agent 1 go to shelf 13 now\n                ^\nhint: did you mean" in shown


def test_an_unknown_agent_is_rejected() -> None:
    err = reject("agent 7 go to shelf 4")
    assert err.message == "unknown agent 7" and err.position == 6
    assert err.hint == "the fleet's agents are 1, 2, 3"


def test_an_agent_that_is_not_live_is_rejected() -> None:
    err = reject("agents 1 and 3 go to shelf 4 now", live=(1, 2))
    assert err.message == "agent 3 is not live (live: 1, 2)"
    assert err.position == len("agents 1 and ") == caret_column(err)
    assert "wait for it" in err.hint


def test_avoiding_an_agent_that_is_not_live_is_rejected() -> None:
    err = reject("agent 1 avoid agent 3 for 10 s", live=(1, 2))
    assert err.message == "agent 3 is not live (live: 1, 2)"
    assert err.position == len("agent 1 avoid ")


def test_no_live_agent_at_all_is_rejected() -> None:
    err = reject("all agents go to shelf 4", live=())
    assert err.message == "no agent is live" and "start the agents" in err.hint


def test_more_agents_than_are_live_is_rejected() -> None:
    err = reject("two agents go to shelf 4", live=(3,))
    assert err.message == "2 agents requested but only 1 live (live: 3)"


@pytest.mark.parametrize(
    "text, word",
    [
        ("agent 1 go to my position now", "my position"),
        ("one agent follow me later", "me"),
        ("all agents avoid the human", "the human"),
    ],
)
def test_the_human_without_a_tracked_pose_is_rejected(text: str, word: str) -> None:
    err = reject(text, human=None)
    assert err.message == f"no tracked human for {word!r}"
    assert err.position == text.index(word.split()[0], 8)
    assert "not known yet" in err.hint


def test_a_stale_human_pose_says_how_old_it_is() -> None:
    state, clock = make_state()
    clock.t += 5.0
    with pytest.raises(CommandError) as info:
        understand("agent 1 go to my position now", SC, state)
    assert info.value.message == "no tracked human for 'my position'"
    assert "the last human pose is 5.0 s old (limit 2 s)" in info.value.hint


def test_a_parse_error_comes_before_the_fleet_checks() -> None:
    err = reject("agent 1 goto shelf 4", live=())
    assert err.message == "unknown task 'goto'" and "did you mean 'go'?" in err.hint


# --- goals that are no place for a robot: nothing is sent ---------------------------------


def with_shelf_in_a_row() -> Scenario:
    """The vineyard with a "shelf 13" on the first vine row (inside poles 1–3's clearances)."""
    return replace(SC, places={**SC.places, "shelf 13": Place("shelf 13", (1.9, 0.95), 0.2)})


def with_shelf_9_fenced_off() -> Scenario:
    """The vineyard with five more poles closing off the top-left corner around shelf 9."""
    fence = [(0.3, 3.5), (0.7, 3.5), (1.1, 3.5), (1.1, 3.9), (1.1, 4.3)]
    poles = tuple(Obstacle(f"fence {k + 1}", c, 0.4) for k, c in enumerate(fence))
    return replace(SC, obstacles=SC.obstacles + poles)


def test_a_place_inside_a_poles_clearance_is_rejected_with_the_reason() -> None:
    text = "agents 1 and 2 go to shelf 13 now"
    state, _ = make_state()
    with pytest.raises(CommandError) as info:
        understand(text, with_shelf_in_a_row(), state)
    err = info.value
    assert err.message.startswith(
        "cannot go to shelf 13: the disc (1.9, 0.95) r = 0.2 m lies inside the clearances of "
        "pole 1 (0.4 m), pole 2 (0.4 m), pole 3 (0.4 m)"
    )
    assert err.position == len("agents 1 and 2 go to ") == caret_column(err)
    assert "clear of the obstacles" in err.hint
    assert render_error(err).plain.startswith("not sent: cannot go to shelf 13")


@pytest.mark.parametrize(
    "text, verb",
    [
        ("agent 1 stay in shelf 13 for 10 s", "stay in"),
        ("agent 1 pick up shelf 13", "pick"),
        ("agent 2 bring shelf 13 to me", "bring"),
        ("agent 3 go to shelf 4 and go to shelf 13", "go to"),
        ("agent 3 go to shelf 13 until avoid shelf 4", "go to"),
    ],
)
def test_every_goal_verb_is_checked(text: str, verb: str) -> None:
    state, _ = make_state()
    with pytest.raises(CommandError) as info:
        understand(text, with_shelf_in_a_row(), state)
    assert info.value.message.startswith(f"cannot {verb} shelf 13: the disc")
    assert info.value.position == text.index("shelf 13")


def test_avoiding_or_not_going_to_such_a_place_is_fine() -> None:
    state, _ = make_state()
    sc = with_shelf_in_a_row()
    understand("agent 1 do not go to shelf 13", sc, state)
    understand("all agents avoid shelf 13 for 20 s", sc, state)


def test_a_point_on_a_pole_is_rejected() -> None:
    text = "agent 3 go to (1.5, 2.3) now"
    err = reject(text)
    assert err.message.startswith("cannot go to (1.5, 2.3): the disc (1.5, 2.3) r = 0.2 m lies")
    assert "pole 4" in err.message
    assert err.position == text.index("(") == caret_column(err)


def test_a_place_no_live_agent_can_reach_is_rejected() -> None:
    sc = with_shelf_9_fenced_off()
    state, _ = make_state()
    text = "all agents go to shelf 9 now"
    with pytest.raises(CommandError) as info:
        understand(text, sc, state)
    err = info.value
    # no pose of the robots came: their scenario starts stand in
    assert err.message == (
        "cannot go to shelf 9: unreachable from agent 1 at (0.50, 2.30), agent 2 at (0.50, 0.90), "
        "agent 3 at (0.90, 1.25): no collision-free path around the obstacles' clearances "
        "reaches the disc (0.6, 4.1) r = 0.2 m"
    )
    assert err.position == text.index("shelf 9") == caret_column(err)
    assert "address an agent on its side" in err.hint


def test_an_agent_inside_the_fence_can_be_sent_there() -> None:
    sc = with_shelf_9_fenced_off()
    state, _ = make_state(live=(1, 2))
    state.on_message(KEYS.pose("agent2"), Pose("agent2", 45.0, 0.4, 4.2, 0.0))
    assert state.agent_position(2) == (0.4, 4.2)
    u = understand("one agent go to shelf 9 now", sc, state)  # agent 2 can take it
    assert [p.describe() for p in u.placed] == ["F[45,60] reach shelf 9 r=0.2 (soft)"]
    with pytest.raises(CommandError) as info:
        understand("agent 1 go to shelf 9 now", sc, state)  # agent 1 cannot
    assert "unreachable from agent 1 at (0.50, 2.30):" in info.value.message


def test_my_position_next_to_a_pole_is_fine() -> None:
    # the person stands 0.45 m from pole 1: inside its clearance + d_r, but most of the 0.6 m goal
    # disc around them is clear; the person is no obstacle of the scenario
    state, _ = make_state(human=(1.05, 0.9))
    u = understand("agent 1 and 2 go to my position now", SC, state)
    assert [p.describe() for p in u.placed] == ["F[45,60] reach human r=0.6 (soft)"]


# --- the echo, windows in mission time -----------------------------------------------------


def test_now_starts_at_the_current_mission_time() -> None:
    state, _ = make_state(t=45.0, human=(3.2, 4.0))
    u = understand("agent 1 and 2 go to my position now", SC, state)  # HC1 of section V
    assert u.t_h == 45.0 and u.human == (3.2, 4.0)
    assert u.takers == (1, 2) and u.receivers == (1, 2, 3)
    assert [p.describe() for p in u.placed] == ["F[45,60] reach human r=0.6 (soft)"]
    assert u.placed[0].agents == (1, 2)
    assert u.subject == "agents 1, 2"
    assert u.priority.startswith("now: from t=45 s")
    text = render_understood(u, "console-x-1").plain
    assert text.startswith("understood: agents 1, 2: go to the human, now\n")
    assert "\n  F[45,60] reach human r=0.6 (soft)" in text
    assert "sent console-x-1 at t=45 s (human (3.20, 4.00)); waiting for agents 1, 2, 3" in text


def test_later_depends_on_each_agents_work_end() -> None:
    state, _ = make_state(t=45.0)
    u = understand("one agent follow me later", SC, state)  # HC2 of section V
    # the agents' soft work ends at 120 s, 60 s and 150 s (scenarios/vineyard.toml)
    assert u.starts == {1: 120.0, 2: 60.0, 3: 150.0}
    assert (
        u.priority == "later: after each agent's current work (agent 1: 120 s, agent 2: 60 s, "
        "agent 3: 150 s)"
    )
    got = [(p.describe(), p.agents) for p in u.placed]
    assert got == [
        ("F[120,135] reach human r=0.6 (soft)", (1,)),
        ("G[120,135] avoid human r=0.35 (soft)", (1,)),
        ("F[60,75] reach human r=0.6 (soft)", (2,)),
        ("G[60,75] avoid human r=0.35 (soft)", (2,)),
        ("F[150,165] reach human r=0.6 (soft)", (3,)),
        ("G[150,165] avoid human r=0.35 (soft)", (3,)),
    ]
    assert "allocated among the live agents 1, 2, 3" in u.subject
    text = render_understood(u).plain
    assert "F[60,75] reach human r=0.6 (soft)   if agent 2 takes it" in text


def test_later_follows_the_published_task_list() -> None:
    state, _ = make_state(t=45.0)
    extra = Task("F", Predicate("reach", (3.2, 2.3), 0.2), 80.0, 95.0, label="shelf 12", uid="x")
    records = records_of((*state.tasks(2).tasks, extra))
    state.on_message(KEYS.tasks(2), TaskList(2, 45.0, records))
    u = understand("agent 2 go to shelf 4 later", SC, state)
    assert [p.describe() for p in u.placed] == ["F[95,110] reach shelf 4 r=0.2 (soft)"]


def test_at_a_time_starts_then_or_now_if_it_has_passed() -> None:
    state, _ = make_state(t=45.0)
    u = understand("agent 3 go to shelf 4 at 80 s within 20 s", SC, state)
    assert [p.describe() for p in u.placed] == ["F[80,100] reach shelf 4 r=0.2 (soft)"]
    assert u.priority.startswith("at t=80 s: from t=80 s;")
    past = understand("agent 3 go to shelf 4 at 30 s", SC, state)
    assert [p.describe() for p in past.placed] == ["F[45,60] reach shelf 4 r=0.2 (soft)"]
    assert "(t=30 s has passed: from now)" in past.priority


def test_hard_tasks_go_to_every_live_agent() -> None:
    state, _ = make_state(t=50.0)
    u = understand("agent 2 go to shelf 4 and avoid shelf 5", SC, state)
    got = [(p.describe(), p.agents) for p in u.placed]
    assert got == [
        ("F[50,65] reach shelf 4 r=0.2 (soft)", (2,)),
        ("G[50,65] avoid shelf 5 r=0.3 (hard)", (1, 2, 3)),
    ]
    assert "hard tasks (Ψ_H) go to every agent" in u.notes
    assert "G[50,65] avoid shelf 5 r=0.3 (hard)   every agent" in render_understood(u).plain


def test_agents_that_are_not_live_are_named_in_the_notes() -> None:
    state, _ = make_state(live=(1, 2))
    u = understand("all agents go to shelf 4", SC, state)
    assert u.takers == (1, 2) and "not live (will not hear it): 3" in u.notes
    assert u.subject == "all agents (live: 1, 2)"


def test_without_a_clock_mission_time_is_assumed_zero() -> None:
    state, _ = make_state(t=None, human=None)
    u = understand("agent 1 go to shelf 4", SC, state)
    assert u.t_h == 0.0 and not u.clock_known
    assert [p.describe() for p in u.placed] == ["F[0,15] reach shelf 4 r=0.2 (soft)"]
    assert any("no fleet clock" in n for n in u.notes)


def test_the_human_position_is_the_latest_fresh_pose() -> None:
    state, _ = make_state(t=45.0, human=(3.5, 4.4))
    state.on_message(KEYS.pose("human"), Pose("human", 45.0, 3.2, 4.0, 0.0))
    u = understand("agent 2 follow me now", SC, state)
    assert u.human == (3.2, 4.0)
    assert u.human_tasks.soft[0].predicate.center == (3.2, 4.0)


# --- the mission's end and top speed ---------------------------------------------------------


def test_a_soft_window_ending_after_the_mission_is_refused_with_where_and_why() -> None:
    err = reject("agent 3 go to shelf 4 at 160 s")
    assert "ends at t=175 s, after the mission ends at t=170 s" in err.message
    assert "cannot be met" in err.message and "nothing was sent" in err.hint
    assert err.position == len("agent 3 go to shelf 4 ") == caret_column(err)
    # the same at a time that fits, or in an open-ended mission, goes through
    state, _ = make_state()
    assert understand("agent 3 go to shelf 4 at 150 s", SC, state).placed
    state.mission_end = float("inf")
    assert understand("agent 3 go to shelf 4 at 160 s", SC, state).placed


def test_later_windows_are_checked_against_the_mission_end_per_taker() -> None:
    state, _ = make_state(t=160.0)
    err = reject("one agent follow me later", t=160.0)
    assert "after the mission ends at t=170 s" in err.message
    assert err.position == len("one agent follow me ") == caret_column(err)
    state.mission_end = 200.0
    assert understand("one agent follow me later", SC, state).placed


def test_a_goal_out_of_reach_at_top_speed_is_warned_about_but_sent() -> None:
    state, _ = make_state()
    u = understand("agent 1 go to shelf 4 within 2 s", SC, state)
    warn = [n for n in u.notes if n.startswith("warning:")]
    assert len(warn) == 1 and "cannot be reached in time: agent 1 is 3." in warn[0]
    assert "at top speed 0.5 m/s" in warn[0] and "by t=47 s" in warn[0]
    u = understand("agent 1 go to shelf 4 within 20 s", SC, state)
    assert not [n for n in u.notes if n.startswith("warning:")]
    assert (
        "warning: F[45,47]"
        in render_understood(understand("agent 1 go to shelf 4 within 2 s", SC, state), "c1").plain
    )
