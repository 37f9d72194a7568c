"""Human commands (section IV, Table II): parsing text, rejecting it with useful errors, tab
completion, and mapping to the hard and soft task sets Ψ_H, Ψ_S of eq. 33-34."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from stlfleet.planner.commands import (
    COMMAND_VERBS,
    AndTask,
    Atom,
    CommandDefaults,
    CommandError,
    HumanTasks,
    NotTask,
    ParsedCommand,
    Priority,
    Subject,
    Target,
    UntilTask,
    command_tasks,
    completions,
    parse_command,
)
from stlfleet.planner.stl import Predicate, Task

# 12 shelves; shelf 4 is at (2.4, 1.2) (0.6·4 = 2.4 < 3.8), shelf 7 at (0.4, 2.1) (4.2 − 3.8).
PLACES = {f"shelf {i}": ((0.6 * i % 3.8, 0.3 * i), 0.2) for i in range(1, 13)}
IDS = {1, 2, 3}
HUMAN = (3.2, 4.0)
SHELF4 = PLACES["shelf 4"][0]
KNOWN = (
    "known places: shelf 1, shelf 2, shelf 3, shelf 4, shelf 5, shelf 6, shelf 7, shelf 8, "
    "shelf 9, shelf 10, shelf 11, shelf 12"
)
VERBS_HINT = (
    "a task starts with one of: go to, stay in, stay at, avoid, avoid collision with, "
    "follow me, pick, pick up, bring, do not"
)
FLEET_HINT = "the fleet's agents are 1, 2, 3"


def parse(text: str) -> ParsedCommand:
    return parse_command(text, places=PLACES, agent_ids=IDS)


def tasks_of(text: str, human: tuple[float, float] | None = HUMAN, **kw: float) -> HumanTasks:
    return command_tasks(
        parse(text), places=PLACES, human_position=human, defaults=CommandDefaults(**kw)
    )


def reject(text: str) -> CommandError:
    with pytest.raises(CommandError) as info:
        parse(text)
    return info.value


def place(name: str, start: int = 0) -> Target:
    return Target("place", name=name, start=start)


HUMAN_T = Target("human", name="human")


def test_sanity_of_the_test_places() -> None:
    assert pytest.approx((2.4, 1.2)) == SHELF4
    assert PLACES["shelf 7"][0] == pytest.approx((0.4, 2.1))


# --- the paper's vineyard commands (section V) ------------------------------------------------


def test_hc1_agent_1_and_2_go_to_my_position_now() -> None:
    text = "Agent 1 and 2 go to my position now"
    cmd = parse(text)
    assert cmd == ParsedCommand(
        text, Subject("agents", agents=(1, 2)), Atom("go", HUMAN_T), Priority("now"), None
    )
    assert cmd.describe() == "agents 1, 2: go to the human, now"
    out = command_tasks(cmd, places=PLACES, human_position=HUMAN, defaults=CommandDefaults())
    assert out == HumanTasks(
        hard=(),
        soft=(Task("F", Predicate("reach", HUMAN, 0.6), 0.0, 15.0, origin=text, label="human"),),
        duration=15.0,
    )


def test_hc2_one_agent_follow_me_later() -> None:
    text = "One agent follow me later"
    cmd = parse(text)
    assert cmd.subject == Subject("count", count=1)
    assert cmd.task == Atom("follow", HUMAN_T)
    assert cmd.priority == Priority("later")
    assert cmd.describe() == "1 agent: follow me, later"
    out = command_tasks(cmd, places=PLACES, human_position=HUMAN)
    # ψ_follow = F[0,15](0.6 − ‖p − p_h(t_c)‖ ≥ 0) ∧ G[0,15](‖p − p_h(t_c)‖ − 0.35 ≥ 0)
    assert out.hard == ()
    assert out.soft == (
        Task("F", Predicate("reach", HUMAN, 0.6), 0.0, 15.0, origin=text, label="human"),
        Task("G", Predicate("avoid", HUMAN, 0.35), 0.0, 15.0, origin=text, label="human"),
    )


def test_hc3_all_agents_avoid_collision_with_the_human() -> None:
    text = "All agents avoid collision with the human"
    cmd = parse(text)
    assert cmd.subject == Subject("all")
    assert cmd.task == Atom("avoid", HUMAN_T)
    assert cmd.priority == Priority("now")
    assert cmd.describe() == "all agents: avoid the human, now"
    out = command_tasks(cmd, places=PLACES, human_position=HUMAN)
    assert out.soft == ()
    assert out.hard == (
        Task(
            "G",
            Predicate("avoid", HUMAN, 0.35, body="human"),
            0.0,
            15.0,
            hard=True,
            origin=text,
            label="human",
        ),
    )


# --- subjects ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "subject"),
    [
        ("all agents go to shelf 4", Subject("all")),
        ("every agent go to shelf 4", Subject("all")),
        ("agent 1 go to shelf 4", Subject("agents", agents=(1,))),
        ("agents 2 go to shelf 4", Subject("agents", agents=(2,))),
        ("agents 1 and 2 go to shelf 4", Subject("agents", agents=(1, 2))),
        ("agent 1 and 2 go to shelf 4", Subject("agents", agents=(1, 2))),
        ("agents 1, 2 and 3 go to shelf 4", Subject("agents", agents=(1, 2, 3))),
        ("agents 3 and 1 and 3 go to shelf 4", Subject("agents", agents=(1, 3))),
        ("one agent go to shelf 4", Subject("count", count=1)),
        ("two agents go to shelf 4", Subject("count", count=2)),
        ("Three Agents go to shelf 4", Subject("count", count=3)),
        ("2 agents go to shelf 4", Subject("count", count=2)),
    ],
)
def test_subject_forms(text: str, subject: Subject) -> None:
    assert parse(text).subject == subject


def test_and_after_an_agent_id_is_a_task_conjunction_unless_a_number_follows() -> None:
    cmd = parse("agent 1 go to shelf 4 and stay in shelf 5")
    assert cmd.subject == Subject("agents", agents=(1,))
    assert cmd.task == AndTask((Atom("go", place("shelf 4")), Atom("stay", place("shelf 5"))))


def test_subject_describe() -> None:
    assert Subject("agents", agents=(2,)).describe() == "agent 2"
    assert Subject("count", count=2).describe() == "2 agents"


def test_unknown_agent_is_rejected_with_the_fleet() -> None:
    err = reject("agent 7 go to shelf 1")
    assert (err.message, err.position, err.hint) == ("unknown agent 7", 6, FLEET_HINT)
    err = reject("agents 1 and 7 go to shelf 1")
    assert (err.message, err.position) == ("unknown agent 7", 13)


@pytest.mark.parametrize("text", ["four agents go to shelf 1", "4 agents go to shelf 1"])
def test_count_larger_than_the_fleet_is_rejected(text: str) -> None:
    err = reject(text)
    assert err.message == "4 agents requested but the fleet has 3"
    assert err.position == 0
    assert err.hint == f"ask for at most 3, or 'all agents'; {FLEET_HINT}"


@pytest.mark.parametrize("text", ["zero agents go to shelf 1", "0 agents go to shelf 1"])
def test_count_zero_is_rejected(text: str) -> None:
    err = reject(text)
    assert (err.message, err.position, err.hint) == (
        "the agent count must be at least 1",
        0,
        "say 'one agent' or more",
    )


@pytest.mark.parametrize(
    ("text", "message", "position"),
    [
        ("go to shelf 4", "missing subject", 0),
        ("robot 1 go to shelf 4", "unknown subject 'robot'", 0),
        ("all go to shelf 4", "expected 'agents' or 'agent' after 'all'", 4),
        ("agent go to shelf 4", "expected an agent id after 'agent'", 6),
        ("agent 1.5 go to shelf 4", "agent ids are whole numbers, not '1.5'", 6),
        ("2.5 agents go to shelf 4", "an agent count is a whole number, not '2.5'", 0),
        ("", "missing subject", 0),
    ],
)
def test_bad_subjects(text: str, message: str, position: int) -> None:
    err = reject(text)
    assert (err.message, err.position) == (message, position)


# --- task commands (Table II) -------------------------------------------------------------------


@pytest.mark.parametrize(
    ("tc", "task"),
    [
        ("go to shelf 4", Atom("go", place("shelf 4"))),
        ("go to SHELF 4", Atom("go", place("shelf 4"))),
        ("go to the shelf 4", Atom("go", place("shelf 4"))),
        ("stay in shelf 4", Atom("stay", place("shelf 4"))),
        ("stay at shelf 4", Atom("stay", place("shelf 4"))),
        ("avoid shelf 4", Atom("avoid", place("shelf 4"))),
        ("avoid collision with shelf 4", Atom("avoid", place("shelf 4"))),
        ("avoid collisions with agent 3", Atom("avoid", Target("agent", agent=3))),
        ("avoid agent 2", Atom("avoid", Target("agent", agent=2))),
        ("follow me", Atom("follow", HUMAN_T)),
        ("pick shelf 4", Atom("pick", place("shelf 4"))),
        ("pick up shelf 4", Atom("pick", place("shelf 4"))),
        ("bring shelf 4", Atom("bring", place("shelf 4"))),
        ("bring shelf 4 to me", Atom("bring", place("shelf 4"))),
        ("do not go to shelf 4", NotTask(Atom("go", place("shelf 4")))),
        ("not stay in shelf 4", NotTask(Atom("stay", place("shelf 4")))),
        ("don't go to shelf 4", NotTask(Atom("go", place("shelf 4")))),
        ("don’t go to shelf 4", NotTask(Atom("go", place("shelf 4")))),
        (
            "go to shelf 4 and avoid the human and follow me",
            AndTask(
                (Atom("go", place("shelf 4")), Atom("avoid", HUMAN_T), Atom("follow", HUMAN_T))
            ),
        ),
        (
            "do not go to shelf 4 and stay in shelf 5",
            AndTask((NotTask(Atom("go", place("shelf 4"))), Atom("stay", place("shelf 5")))),
        ),
        (
            "stay in shelf 4 until go to shelf 5",
            UntilTask(Atom("stay", place("shelf 4")), Atom("go", place("shelf 5"))),
        ),
        (
            "avoid the human until stay in shelf 5 is finished",
            UntilTask(Atom("avoid", HUMAN_T), Atom("stay", place("shelf 5"))),
        ),
        (
            "go to shelf 1 and stay in shelf 2 until go to shelf 3",
            AndTask(
                (
                    Atom("go", place("shelf 1")),
                    UntilTask(Atom("stay", place("shelf 2")), Atom("go", place("shelf 3"))),
                )
            ),
        ),
    ],
)
def test_task_commands(tc: str, task: object) -> None:
    assert parse(f"agent 1 {tc}").task == task


@pytest.mark.parametrize("human", ["my position", "me", "the human", "human", "My Position"])
def test_human_target_words(human: str) -> None:
    assert parse(f"agent 1 go to {human}").task == Atom("go", HUMAN_T)


@pytest.mark.parametrize(
    ("tc", "point"),
    [
        ("go to (1.2, 3.4)", (1.2, 3.4)),
        ("go to (1.2,3.4)", (1.2, 3.4)),
        ("go to point 1.2 3.4", (1.2, 3.4)),
        ("go to point (0.5, -2)", (0.5, -2.0)),
        ("go to point .5 2", (0.5, 2.0)),
    ],
)
def test_point_targets(tc: str, point: tuple[float, float]) -> None:
    assert parse(f"agent 1 {tc}").task == Atom("go", Target("point", point=point))


def test_multi_word_places_match_longest_first() -> None:
    places = ["shelf 1", "shelf 1 top", "charging dock"]
    cmd = parse_command("agent 1 go to Shelf 1 Top", places=places, agent_ids=IDS)
    assert cmd.task == Atom("go", place("shelf 1 top"))
    cmd = parse_command("agent 1 go to shelf 1 now", places=places, agent_ids=IDS)
    assert cmd.task == Atom("go", place("shelf 1"))
    cmd = parse_command("agent 1 go to the charging dock", places=places, agent_ids=IDS)
    assert cmd.task == Atom("go", place("charging dock"))


def test_target_spans_point_into_the_original_text() -> None:
    cmd = parse("agent 1   GO TO   Shelf 4 now")
    assert isinstance(cmd.task, Atom)
    assert cmd.task.start == 10
    assert cmd.task.target is not None
    assert (cmd.task.target.start, cmd.task.target.end) == (18, 25)


def test_unknown_place_with_a_close_match() -> None:
    err = reject("agent 1 go to shelf4 now")
    assert err.message == "unknown place 'shelf4'"
    assert err.position == 14
    assert err.hint == f"did you mean 'shelf 4'? {KNOWN}"


def test_unknown_place_with_tied_matches() -> None:
    err = reject("agent 1 go to shelf 13")
    assert err.message == "unknown place 'shelf 13'"
    assert err.position == 14
    # "shelf 13" is one edit from both "shelf 1" and "shelf 3" (difflib ratio 14/15 each)
    assert err.hint == f"did you mean 'shelf 1' or 'shelf 3'? {KNOWN}"


def test_unknown_place_without_a_close_match() -> None:
    err = reject("agent 1 stay in the kitchen table within 5 s")
    assert (err.message, err.position, err.hint) == ("unknown place 'the kitchen table'", 16, KNOWN)


def test_unknown_place_with_no_places_known() -> None:
    with pytest.raises(CommandError) as info:
        parse_command("agent 1 go to shelf 4", places=[], agent_ids=IDS)
    assert info.value.hint == "no places are known; use 'my position' or a point like '(1.2, 3.4)'"


@pytest.mark.parametrize(
    ("tc", "message", "offset", "hint"),
    [
        (
            "do not avoid the human",
            "cannot negate 'avoid'",
            0,
            "'avoid' is a hard safety task (Ψ_H); negating a hard task is outside the STL "
            "fragment of eq. 4-5 (one G or F of μ or ¬μ per task)",
        ),
        (
            "don't follow me",
            "cannot negate 'follow me'",
            0,
            "'follow me' is a conjunction of tasks; its negation is a disjunction, outside the "
            "STL fragment of eq. 4-5 (one G or F of μ or ¬μ per task)",
        ),
        (
            "go to shelf 1 and not pick shelf 4",
            "cannot negate 'pick'",
            18,
            "'pick' is a conjunction of tasks; its negation is a disjunction, outside the STL "
            "fragment of eq. 4-5 (one G or F of μ or ¬μ per task)",
        ),
        (
            "do not bring shelf 4",
            "cannot negate 'bring'",
            0,
            "'bring' is a conjunction of tasks; its negation is a disjunction, outside the STL "
            "fragment of eq. 4-5 (one G or F of μ or ¬μ per task)",
        ),
    ],
)
def test_negations_outside_the_fragment_are_rejected(
    tc: str, message: str, offset: int, hint: str
) -> None:
    err = reject(f"agent 1 {tc}")
    assert (err.message, err.position, err.hint) == (message, 8 + offset, hint)


@pytest.mark.parametrize(
    ("text", "message", "position", "hint"),
    [
        ("agent 1", "missing task", 7, VERBS_HINT),
        ("agent 1 now", "missing task", 8, VERBS_HINT),
        (
            "agent 1 shelf 4",
            "missing verb before 'shelf 4'",
            8,
            f"e.g. 'go to shelf 4'; {VERBS_HINT}",
        ),
        ("agent 1 goo to shelf 4", "unknown task 'goo'", 8, f"did you mean 'go'? {VERBS_HINT}"),
        ("agent 1 jump", "unknown task 'jump'", 8, VERBS_HINT),
        ("agent 1 go to shelf 4 and", "missing task", 25, VERBS_HINT),
        ("agent 1 go shelf 4", "expected 'to' after 'go'", 11, "e.g. 'go to shelf 4'"),
        (
            "agent 1 stay shelf 4",
            "expected 'in' or 'at' after 'stay'",
            13,
            "e.g. 'stay in shelf 4'",
        ),
        (
            "agent 1 go to",
            "missing target after 'go to'",
            13,
            "a target is a place name, 'my position', a point like '(1.2, 3.4)' or 'agent 3'",
        ),
        (
            "agent 1 go to now",
            "expected a target after 'go to'",
            14,
            "a target is a place name, 'my position', a point like '(1.2, 3.4)' or 'agent 3'",
        ),
        (
            "agent 1 go to agent 2",
            "'go' cannot take an agent as its target",
            14,
            "only 'avoid' takes another robot, e.g. 'avoid agent 3'",
        ),
        ("agent 1 avoid agent 9", "unknown agent 9", 20, FLEET_HINT),
        ("agent 1 pick me", "'pick' needs a named place", 13, KNOWN),
        ("agent 1 bring (1, 2)", "'bring' needs a named place", 14, KNOWN),
        (
            "agent 1 follow shelf 4",
            "expected 'me' after 'follow'",
            15,
            "only the human can be followed: 'follow me'",
        ),
        (
            "agent 1 bring shelf 4 to shelf 5",
            "expected 'me' after 'to'",
            25,
            "bring delivers to the human, e.g. 'bring shelf 4 to me'",
        ),
        (
            "agent 1 follow",
            "missing 'me' after 'follow'",
            14,
            "only the human can be followed: 'follow me'",
        ),
        (
            "agent 1 follow me until go to shelf 1",
            "'until' joins go, stay and avoid tasks, not 'follow me'",
            8,
            "A until B becomes G[0,D] μ_A ∧ F[D,D] μ_B (Remark 1): one predicate per side",
        ),
        (
            "agent 1 go to shelf 1 until pick shelf 2",
            "'until' joins go, stay and avoid tasks, not 'pick'",
            28,
            "A until B becomes G[0,D] μ_A ∧ F[D,D] μ_B (Remark 1): one predicate per side",
        ),
        (
            "agent 1 do not go to shelf 1 until go to shelf 2",
            "'until' cannot follow a negated task",
            29,
            "negate a single go or stay task, e.g. 'do not go to shelf 4'",
        ),
        (
            "agent 1 go to (1.2 3.4",
            "missing ')' after '3.4'",
            22,
            "a point is '(x, y)' or 'point x y' in metres",
        ),
        (
            "agent 1 go to (1.2, y)",
            "expected a y coordinate after '1.2'",
            20,
            "a point is '(x, y)' or 'point x y' in metres",
        ),
        ("agent 1 do go to shelf 4", "expected 'not' after 'do'", 11, VERBS_HINT),
    ],
)
def test_rejected_task_commands(text: str, message: str, position: int, hint: str) -> None:
    err = reject(text)
    assert (err.message, err.position, err.hint) == (message, position, hint)


def test_trailing_junk_is_rejected() -> None:
    err = reject("agent 1 go to shelf 4 xyz")
    assert err.message == "unexpected 'xyz'"
    assert err.position == 22
    assert err.hint == (
        "join tasks with 'and' or 'until'; a command ends with an optional duration "
        "('within 20 s') and priority ('now', 'later' or 'at 80 s')"
    )
    err = reject("agent 1 go to shelf 4 now xyz")
    assert (err.message, err.position) == ("unexpected 'xyz'", 26)
    assert err.hint.startswith("a command ends with")


def test_repeated_priority_or_duration_is_rejected() -> None:
    err = reject("agent 1 go to shelf 4 now later")
    assert (err.message, err.position, err.hint) == (
        "unexpected 'later'",
        26,
        "the priority is given once",
    )
    err = reject("agent 1 go to shelf 4 for 3 s within 4 s")
    assert (err.message, err.position, err.hint) == (
        "unexpected 'within'",
        30,
        "the duration is given once",
    )


def test_unexpected_character() -> None:
    err = reject("agent 1 go to shelf 4!")
    assert (err.message, err.position) == ("unexpected character '!'", 21)


# --- durations and priorities -------------------------------------------------------------------


@pytest.mark.parametrize(
    ("tail", "duration"),
    [
        ("", None),
        ("within 20 s", 20.0),
        ("within 20 seconds", 20.0),
        ("within 20s", 20.0),
        ("within 20", 20.0),
        ("for 20 s", 20.0),
        ("for 12.5 sec", 12.5),
        ("within 2 min", 120.0),
    ],
)
def test_durations(tail: str, duration: float | None) -> None:
    assert parse(f"agent 1 go to shelf 4 {tail}").duration == duration


@pytest.mark.parametrize(
    ("tail", "priority"),
    [
        ("", Priority("now")),
        ("now", Priority("now")),
        ("later", Priority("later")),
        ("at 80", Priority("at", 80.0)),
        ("at 80 s", Priority("at", 80.0)),
        ("at t=80", Priority("at", 80.0)),
        ("at t = 80.5", Priority("at", 80.5)),
        ("at time 80", Priority("at", 80.0)),
        ("at 0", Priority("at", 0.0)),
        ("at -0", Priority("at", 0.0)),
        ("at 2 min", Priority("at", 120.0)),
    ],
)
def test_priorities(tail: str, priority: Priority) -> None:
    assert parse(f"agent 1 go to shelf 4 {tail}").priority == priority


def test_duration_and_priority_in_either_order() -> None:
    a = parse("agent 1 go to shelf 4 within 20 s later")
    b = parse("agent 1 go to shelf 4 later within 20 s")
    assert (a.duration, a.priority) == (b.duration, b.priority) == (20.0, Priority("later"))


@pytest.mark.parametrize(
    ("text", "message", "position"),
    [
        ("agent 1 go to shelf 4 within 0 s", "the duration must be positive", 29),
        ("agent 1 go to shelf 4 within -3 s", "the duration must be positive", 29),
        ("agent 1 go to shelf 4 within", "missing a duration after 'within'", 28),
        ("agent 1 go to shelf 4 for soon", "expected a duration after 'for'", 26),
        ("agent 1 go to shelf 4 within " + "9" * 400, f"'{'9' * 400}' is too large", 29),
        ("agent 1 go to shelf 4 at -5", "the execution time must be ≥ 0 s", 25),
        ("agent 1 go to shelf 4 at", "missing a time after 'at'", 24),
        ("agent 1 go to shelf 4 at noon", "expected a time after 'at'", 25),
    ],
)
def test_bad_durations_and_priorities(text: str, message: str, position: int) -> None:
    err = reject(text)
    assert (err.message, err.position) == (message, position)


def test_tolerant_spacing_commas_please_and_period() -> None:
    plain = parse("agents 1 and 2 go to shelf 4 within 20 s at 80")
    messy = parse("  Please,  AGENTS 1,  and 2,  go to   Shelf 4, within 20 s, at 80.  ")
    assert (messy.subject, messy.task, messy.duration, messy.priority) == (
        plain.subject,
        plain.task,
        plain.duration,
        plain.priority,
    )
    assert messy.text == "  Please,  AGENTS 1,  and 2,  go to   Shelf 4, within 20 s, at 80.  "


def test_a_period_inside_the_command_is_rejected() -> None:
    err = reject("agent 1 go to shelf 4. now")
    assert (err.message, err.position) == ("unexpected '.'", 21)


def test_priority_validates_itself() -> None:
    with pytest.raises(ValueError, match="exactly for the 'at' priority"):
        Priority("at")
    with pytest.raises(ValueError, match="finite and ≥ 0"):
        Priority("at", -1.0)


def test_describe() -> None:
    cmd = parse("agents 3 and 1 do not go to (1, 2.5) and avoid agent 2 within 20 s at t=80")
    assert cmd.describe() == (
        "agents 1, 3: do not go to (1, 2.5) and avoid agent 2 within 20 s, at t=80 s"
    )
    cmd = parse("two agents stay in shelf 4 until go to shelf 5")
    assert cmd.describe() == "2 agents: stay in shelf 4 until go to shelf 5, now"


def test_atoms_in_text_order() -> None:
    cmd = parse("agent 1 go to shelf 1 and stay in shelf 2 until avoid shelf 3")
    assert [a.verb for a in cmd.atoms()] == ["go", "stay", "avoid"]


# --- CommandError rendering ---------------------------------------------------------------------


def test_error_renders_message_text_caret_and_hint() -> None:
    err = reject("agent 7 go to shelf 1")
    assert str(err) == (
        "unknown agent 7\n  agent 7 go to shelf 1\n        ^\nhint: the fleet's agents are 1, 2, 3"
    )


def test_error_caret_at_the_end_and_tabs_kept_aligned() -> None:
    err = reject("agent 1\tgo to")
    assert err.position == 13
    lines = str(err).splitlines()
    assert lines[1] == "  agent 1 go to"
    assert lines[2] == "  " + " " * 13 + "^"
    assert lines[2].index("^") == len(lines[1])


def test_error_without_hint_has_three_lines() -> None:
    err = CommandError("bad", "abc", 1)
    assert str(err) == "bad\n  abc\n   ^"
    assert err.args == ("bad",)
    assert CommandError("bad", "abc", 99).position == 3


# --- completions --------------------------------------------------------------------------------

SHELVES = [f"shelf {i}" for i in range(1, 13)]


@pytest.mark.parametrize(
    ("prefix", "expected"),
    [
        (
            "",
            [
                "all agents",
                "every agent",
                "agent",
                "agents",
                "one agent",
                "two agents",
                "three agents",
            ],
        ),
        ("a", ["all agents", "agent", "agents"]),
        ("agent ", ["1", "2", "3"]),
        ("agent 1 and ", ["1", "2", "3"]),
        ("agent 1 ", [*COMMAND_VERBS, "and"]),
        ("agent 1 st", ["stay in", "stay at"]),
        ("agent 1 go ", ["to"]),
        ("agent 1 go to sh", SHELVES),
        ("agent 1 go to shelf ", [str(i) for i in range(1, 13)]),
        ("agent 1 go to shelf 1", ["1", "10", "11", "12"]),
        ("agent 1 go to m", ["my position", "me"]),
        ("agent 1 go to shelf 4 ", ["and", "until", "within", "for", "now", "later", "at"]),
        ("agent 1 go to shelf 4 l", ["later"]),
        ("agent 1 do not ", ["go to", "stay in", "stay at"]),
        ("agent 1 go to shelf 4 now ", ["within", "for"]),
        ("agent 1 go to shelf 4 within 20 ", ["s", "seconds", "now", "later", "at"]),
        ("agent 1 follow ", ["me", "my position", "the human"]),
        ("agent 1 pick ", ["up", *SHELVES]),
        ("agent 7 ", []),
        ("agent 1 go to shelf 4!", []),
    ],
)
def test_completions(prefix: str, expected: list[str]) -> None:
    assert completions(prefix, PLACES, IDS) == expected


def test_completions_for_avoid_offer_agents_and_collision() -> None:
    out = completions("agent 1 avoid ", PLACES, IDS)
    assert out[:2] == ["agent", "collision with"]
    assert {"my position", "the human", "point", "shelf 12"} <= set(out)
    assert completions("agent 1 avoid agent ", PLACES, IDS) == ["1", "2", "3"]


def test_completions_count_words_are_limited_to_the_fleet() -> None:
    assert completions("t", PLACES, {1, 2}) == ["two agents"]


# --- mapping to Ψ_H, Ψ_S (Table II, eq. 33-34) -------------------------------------------------


def soft(op: str, pred: Predicate, a: float, b: float, text: str, label: str) -> Task:
    return Task(op, pred, a, b, hard=False, origin=text, label=label)  # type: ignore[arg-type]


def hard(op: str, pred: Predicate, a: float, b: float, text: str, label: str) -> Task:
    return Task(op, pred, a, b, hard=True, origin=text, label=label)  # type: ignore[arg-type]


def test_go_to_a_place_within_a_duration() -> None:
    text = "agent 1 go to shelf 4 within 20 s"
    out = tasks_of(text)
    assert out.hard == ()
    assert out.soft == (soft("F", Predicate("reach", SHELF4, 0.2), 0, 20, text, "shelf 4"),)
    assert out.duration == 20.0


def test_go_to_a_point_and_the_human() -> None:
    text = "agent 1 go to (1, 2) and go to me"
    assert tasks_of(text).soft == (
        soft("F", Predicate("reach", (1.0, 2.0), 0.2), 0, 15, text, "(1, 2)"),
        soft("F", Predicate("reach", HUMAN, 0.6), 0, 15, text, "human"),
    )


def test_stay_in_a_place() -> None:
    text = "agent 1 stay in shelf 4"
    assert tasks_of(text).soft == (
        soft("G", Predicate("reach", SHELF4, 0.2), 0, 15, text, "shelf 4"),
    )


def test_avoid_is_hard_for_every_kind_of_target() -> None:
    text = "agent 1 avoid shelf 4 and avoid the human and avoid agent 3 and avoid (1, 2)"
    out = tasks_of(text)
    assert out.soft == ()
    assert out.hard == (
        hard("G", Predicate("avoid", SHELF4, 0.3), 0, 15, text, "shelf 4"),
        hard("G", Predicate("avoid", HUMAN, 0.35, body="human"), 0, 15, text, "human"),
        hard("G", Predicate("avoid", (0.0, 0.0), 0.4, body="agent3"), 0, 15, text, "agent 3"),
        hard("G", Predicate("avoid", (1.0, 2.0), 0.2), 0, 15, text, "(1, 2)"),
    )


def test_pick_reaches_then_dwells() -> None:
    text = "agent 1 pick up shelf 4"
    reach = Predicate("reach", SHELF4, 0.2)
    assert tasks_of(text).soft == (
        soft("F", reach, 0, 12, text, "shelf 4"),
        soft("G", reach, 12, 15, text, "shelf 4"),
    )


def test_bring_is_pick_on_the_first_half_then_follow_on_the_second() -> None:
    text = "agent 1 bring shelf 4 within 20 s"
    reach = Predicate("reach", SHELF4, 0.2)
    assert tasks_of(text).soft == (
        soft("F", reach, 0, 7, text, "shelf 4"),
        soft("G", reach, 7, 10, text, "shelf 4"),
        soft("F", Predicate("reach", HUMAN, 0.6), 10, 20, text, "human"),
        soft("G", Predicate("avoid", HUMAN, 0.35), 10, 20, text, "human"),
    )


def test_pick_and_bring_need_a_window_longer_than_the_dwell() -> None:
    with pytest.raises(CommandError) as info:
        tasks_of("agent 1 pick shelf 4 within 3 s")
    err = info.value
    assert (err.message, err.position) == ("'pick' needs a window longer than the 3 s dwell", 8)
    assert err.hint == "the window is 3 s; give a longer duration, e.g. 'within 15 s'"
    with pytest.raises(CommandError) as info:
        tasks_of("agent 1 go to me and bring shelf 4 within 6 s")
    err = info.value
    assert err.message == "'bring' needs a window longer than twice the 3 s dwell"
    assert err.position == 21
    assert len(tasks_of("agent 1 pick shelf 4 within 3.5 s").soft) == 2


def test_negation_swaps_the_operator_and_the_predicate() -> None:
    text = "agent 1 do not go to shelf 4 and not stay in my position"
    assert tasks_of(text).soft == (
        soft("G", Predicate("avoid", SHELF4, 0.2), 0, 15, text, "shelf 4"),
        soft("F", Predicate("avoid", HUMAN, 0.6), 0, 15, text, "human"),
    )


def test_until_is_always_then_eventually_at_the_end() -> None:
    text = "agent 1 stay in shelf 4 until go to (1, 2) within 10 s"
    assert tasks_of(text).soft == (
        soft("G", Predicate("reach", SHELF4, 0.2), 0, 10, text, "shelf 4"),
        soft("F", Predicate("reach", (1.0, 2.0), 0.2), 10, 10, text, "(1, 2)"),
    )
    text = "agent 1 avoid the human until go to shelf 4"
    assert tasks_of(text) == HumanTasks(
        hard=(),
        soft=(
            soft("G", Predicate("avoid", HUMAN, 0.35, body="human"), 0, 15, text, "human"),
            soft("F", Predicate("reach", SHELF4, 0.2), 15, 15, text, "shelf 4"),
        ),
        duration=15.0,
    )


def test_conjunction_splits_hard_and_soft_and_drops_duplicates() -> None:
    text = "agent 1 go to shelf 4 and avoid the human and go to shelf 4"
    out = tasks_of(text)
    assert out.hard == (
        hard("G", Predicate("avoid", HUMAN, 0.35, body="human"), 0, 15, text, "human"),
    )
    assert out.soft == (soft("F", Predicate("reach", SHELF4, 0.2), 0, 15, text, "shelf 4"),)
    assert out.tasks == out.hard + out.soft


def test_custom_defaults() -> None:
    text = "agent 1 follow me"
    out = tasks_of(text, window=30.0, human_radius=1.0, human_safe=0.5)
    assert out.soft == (
        soft("F", Predicate("reach", HUMAN, 1.0), 0, 30, text, "human"),
        soft("G", Predicate("avoid", HUMAN, 0.5), 0, 30, text, "human"),
    )


@pytest.mark.parametrize(
    ("text", "word", "position"),
    [
        ("agent 1 and 2 go to my position now", "my position", 20),
        ("one agent follow me later", "me", 17),
        ("all agents avoid collision with the human", "the human", 32),
        ("agent 1 bring shelf 4", "bring", 8),
    ],
)
def test_human_target_without_a_tracked_human(text: str, word: str, position: int) -> None:
    with pytest.raises(CommandError) as info:
        tasks_of(text, human=None)
    err = info.value
    assert (err.message, err.position) == (f"no tracked human for {word!r}", position)
    assert err.hint == (
        "the human's position is not known yet (no motion-capture pose); "
        "wait for tracking, or use a place or a point like '(1.2, 3.4)'"
    )
    assert err.text == text


def test_places_without_the_human_need_no_tracking() -> None:
    assert len(tasks_of("agent 1 go to shelf 4 and avoid agent 2", human=None).tasks) == 2


def test_place_missing_from_the_mapping() -> None:
    cmd = parse("agent 1 go to shelf 4")
    with pytest.raises(CommandError) as info:
        command_tasks(cmd, places={"shelf 5": ((0.0, 0.0), 0.2)}, human_position=HUMAN)
    assert (info.value.message, info.value.position) == ("unknown place 'shelf 4'", 14)


def test_place_lookup_is_case_insensitive() -> None:
    cmd = parse_command("agent 1 go to shelf 4", places=["Shelf 4"], agent_ids=IDS)
    out = command_tasks(cmd, places={"SHELF 4": ([1, 2], 0.5)}, human_position=None)  # type: ignore[dict-item]
    assert out.soft[0].predicate == Predicate("reach", (1.0, 2.0), 0.5)
    assert out.soft[0].label == "Shelf 4"


@pytest.mark.parametrize(
    "kw",
    [{"window": 0.0}, {"dwell": -1.0}, {"human_radius": math.inf}, {"human_safe": 0.7}],
)
def test_defaults_are_validated(kw: dict[str, float]) -> None:
    with pytest.raises(ValueError):
        CommandDefaults(**kw)


# --- properties ---------------------------------------------------------------------------------

_VOCABULARY = """
    please all every agent agents one two three four zero and go to stay in at avoid collision
    with follow me pick up bring do not don't dont until is finished my position the human point
    within for s seconds min now later t time shelf 0 1 2 3 7 4 13 0.5 -2 1.5 80 ( ) , = . ' !
"""
GRAMMAR_WORDS = [*_VOCABULARY.split(), "shelf 4", "shelf 12", "shelf4", "9" * 30]
PIECES = st.lists(st.sampled_from(GRAMMAR_WORDS), max_size=16)


def _check_mapping(cmd: ParsedCommand) -> None:
    try:
        out = command_tasks(cmd, places=PLACES, human_position=HUMAN)
    except CommandError as err:
        # the one documented refusal of a parsed command: a pick/bring window within the dwell
        assert "dwell" in err.message
        assert any(a.verb in ("pick", "bring") for a in cmd.atoms())
        return
    d = out.duration
    assert d == (cmd.duration if cmd.duration is not None else 15.0)
    assert out.tasks
    for task in out.tasks:
        assert 0.0 <= task.a <= task.b <= d
        assert task.origin == cmd.text
        assert task.label
        if task.hard:
            assert (task.op, task.predicate.kind) == ("G", "avoid")


@given(st.text(max_size=80))
@settings(max_examples=300, deadline=None)
def test_parse_only_raises_command_error_on_any_text(text: str) -> None:
    try:
        cmd = parse(text)
    except CommandError as err:
        assert 0 <= err.position <= len(text)
        assert str(err).count("\n") >= 2
        return
    _check_mapping(cmd)


@given(PIECES, st.sampled_from([" ", "", ", ", "  "]))
@settings(max_examples=600, deadline=None)
def test_parse_of_grammar_word_soup_only_raises_command_error(words: list[str], sep: str) -> None:
    text = sep.join(words)
    try:
        cmd = parse(text)
    except CommandError as err:
        assert 0 <= err.position <= len(text)
        assert err.message
        return
    assert cmd.text == text
    assert cmd.describe()
    assert parse(text) == cmd  # deterministic: agents re-parse the console's text
    _check_mapping(cmd)


_SUBJECTS = ["all agents", "every agent", "agent 1", "agents 1 and 2", "agent 2 and 3"]
_SUBJECTS += ["agents 1, 2 and 3", "one agent", "two agents", "3 agents"]
_TARGETS = ["shelf 4", "the shelf 12", "my position", "me", "the human", "human"]
_TARGETS += ["(1.2, 3.4)", "point 0.5 -1"]
_SHELF = st.integers(1, 12).map(lambda i: f"shelf {i}")
_TARGET = st.sampled_from(_TARGETS)
_PREDICATE_ATOM = st.one_of(
    st.builds("go to {}".format, _TARGET),
    st.builds("{} {}".format, st.sampled_from(["stay in", "stay at"]), _TARGET),
    st.builds("{} {}".format, st.sampled_from(["avoid", "avoid collision with"]), _TARGET),
    st.just("avoid agent 3"),
)
_ATOM = st.one_of(
    _PREDICATE_ATOM,
    st.just("follow me"),
    st.builds("{} {}".format, st.sampled_from(["pick", "pick up", "bring"]), _SHELF),
    st.builds("bring {} to me".format, _SHELF),
)
_NEGATABLE = st.builds("{} {}".format, st.sampled_from(["go to", "stay in"]), _TARGET)
_UNIT = st.one_of(
    _ATOM,
    st.builds("{} {}".format, st.sampled_from(["do not", "not", "don't"]), _NEGATABLE),
    st.builds("{} until {}".format, _PREDICATE_ATOM, _PREDICATE_ATOM),
)
_NUMBER = st.floats(0.1, 500.0).map(lambda x: f"{x:.3f}")
_TAIL = st.tuples(
    st.one_of(st.just(""), st.builds("within {} s".format, _NUMBER), st.just("for 20 seconds")),
    st.one_of(
        st.sampled_from(["", "now", "later", "at 80", "at t=80", "at time 80 s"]),
        st.builds("at {}".format, _NUMBER),
    ),
)


@st.composite
def valid_commands(draw: st.DrawFn) -> str:
    words = [draw(st.sampled_from(["", "please"])), draw(st.sampled_from(_SUBJECTS))]
    words.append(" and ".join(draw(st.lists(_UNIT, min_size=1, max_size=3))))
    words.extend(draw(st.permutations(draw(_TAIL))))
    text = draw(st.sampled_from([" ", "  ", ", "])).join(w for w in words if w)
    return draw(st.sampled_from([str.lower, str.upper, str.title]))(text) + draw(
        st.sampled_from(["", "."])
    )


@given(valid_commands())
@settings(max_examples=400, deadline=None)
def test_generated_grammar_commands_parse_and_map(text: str) -> None:
    cmd = parse(text)
    assert parse_command(text.lower(), places=PLACES, agent_ids=IDS).task == cmd.task
    _check_mapping(cmd)


@given(valid_commands(), st.data())
@settings(max_examples=400, deadline=None)
def test_mutated_grammar_commands_only_raise_command_error(text: str, data: st.DataObject) -> None:
    words = text.split(" ")
    i = data.draw(st.integers(0, len(words) - 1))
    words[i] = data.draw(
        st.sampled_from(["", "xyz", "shelf", "and", "7", "(", "not", words[i] * 2])
    )
    mutated = " ".join(words)
    try:
        cmd = parse(mutated)
    except CommandError as err:
        assert 0 <= err.position <= len(mutated)
        return
    _check_mapping(cmd)


@given(PIECES)
@settings(max_examples=200, deadline=None)
def test_completions_never_raise_and_keep_the_text_viable(words: list[str]) -> None:
    prefix = " ".join(words) + " "
    for proposal in completions(prefix, PLACES, IDS):
        assert isinstance(proposal, str)
        assert proposal
