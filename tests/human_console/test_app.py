"""The console's line handling without Zenoh or a terminal: what is sent, what is printed when
agents answer, the inspection commands, completion and the toolbar."""

from __future__ import annotations

import io
from dataclasses import replace

import pytest
from rich.console import Console

from stlfleet.human_console.render import (
    HELP_TOPICS,
    PAPER_EXAMPLES,
    TABLE_II,
    render_help,
    render_status,
    render_tasks,
    toolbar_text,
)
from stlfleet.human_console.repl import ConsoleApp, ConsoleCompleter, default_history_path
from stlfleet.human_console.state import CommandTracker, FleetState
from stlfleet.planner.commands import CommandError, parse_command
from stlfleet.protocol.events import Allocation
from stlfleet.protocol.messages import Ack, HumanCommand
from tests.human_console.test_state import KEYS, SC, FakeClock, make_state, telemetry


class Harness:
    def __init__(self, **kw: object) -> None:
        self.state, self.clock = make_state(**kw)  # type: ignore[arg-type]
        self.tracker = CommandTracker(3.0, now=self.clock)
        self.sent: list[HumanCommand] = []
        self.buf = io.StringIO()
        out = Console(file=self.buf, width=200, color_system=None, force_terminal=False)
        self.app = ConsoleApp(SC, self.state, self.tracker, self.sent.append, out)

    def output(self) -> str:
        text = self.buf.getvalue()
        self.buf.seek(0)
        self.buf.truncate()
        return text

    def feed(self, key: str, msg: object) -> str:
        self.app.on_notices(self.state.on_message(key, msg))
        return self.output()


def test_a_rejected_line_sends_nothing_and_shows_the_caret() -> None:
    h = Harness()
    assert h.app.handle_line("agent 1 go to shelf 13 now") is True
    assert h.sent == []
    out = h.output()
    assert "not sent: unknown place 'shelf 13' (at column 15)" in out
    assert "  agent 1 go to shelf 13 now\n                ^\n" in out
    assert "hint: did you mean 'shelf 1' or 'shelf 3'?" in out
    assert h.app.rejected_lines == 1 and not h.app.all_ok


def test_a_command_is_echoed_sent_and_followed_to_its_answers() -> None:
    h = Harness(t=45.0, human=(3.2, 4.0))
    h.app.handle_line("agent 1 go to shelf 4 now")
    (msg,) = h.sent
    assert msg.text == "agent 1 go to shelf 4 now" and msg.t == 45.0
    assert msg.human == (3.2, 4.0) and msg.issuer == "console"
    out = h.output()
    assert "understood: agent 1: go to shelf 4, now" in out
    assert "  F[45,60] reach shelf 4 r=0.2 (soft)\n" in out
    assert f"sent {msg.command_id} at t=45 s" in out
    took = Ack(1, msg.command_id, True, "", True, ("F[45,60] reach shelf 4 r=0.2 (soft)",))
    out = h.feed(KEYS.ack(1), took)
    assert "ack agent 1: accepted, took it\n    + F[45,60] reach shelf 4 r=0.2 (soft)" in out
    out = h.feed(KEYS.ack(2), Ack(2, msg.command_id, True))
    assert "ack agent 2: accepted (not addressed to it); no task added" in out
    assert h.feed(KEYS.ack(2), Ack(2, "someone-else-1", True)) == ""  # not ours: not shown
    out = h.feed(KEYS.ack(3), Ack(3, msg.command_id, True))
    assert f"{msg.command_id} done: taken by agent 1; answered by 1, 2, 3" in out
    assert h.app.all_ok
    h.app.handle_line("agent 2 go to shelf 5 now")
    assert len(h.sent) == 2 and h.sent[1].command_id != msg.command_id


def test_a_rejection_by_an_agent_is_shown_with_its_reason() -> None:
    h = Harness()
    h.app.handle_line("agent 1 go to shelf 4 now")
    cid = h.sent[0].command_id
    reason = "unknown place 'shelf 4'\n  agent 1 go to shelf 4 now\n                ^"
    out = h.feed(KEYS.ack(1), Ack(1, cid, False, reason))
    assert "ack agent 1: REJECTED unknown place 'shelf 4'\n      agent 1 go to shelf 4 now" in out
    h.feed(KEYS.ack(2), Ack(2, cid, True))
    out = h.feed(KEYS.ack(3), Ack(3, cid, True))
    assert "done with problems" in out and "rejected by 1" in out
    assert not h.app.all_ok


def test_an_allocation_is_shown_with_its_bids_before_the_answers() -> None:
    h = Harness(t=45.0)
    h.app.handle_line("one agent follow me later")
    cid = h.sent[0].command_id
    h.output()
    bids = {"1": 2182.5, "2": 1333.2, "3": 1633.0}
    assert h.feed(KEYS.ack(1), Ack(1, cid, True, "", False, (), bids)) == ""  # held
    terms = {
        "1": {"m22": 532.5, "fairness": 1500.0, "total_time": 150.0, "n_tasks": 15.0,
              "dt_phi": 135.0, "dt_psi": 15.0},
        "2": {"m22": 58.2, "fairness": 1200.0, "total_time": 75.0, "n_tasks": 12.0,
              "dt_phi": 60.0, "dt_psi": 15.0},
    }  # fmt: skip
    allocation = Allocation(45.1, 2, cid, "one agent follow me later", (2,), bids, terms)
    out = h.feed(KEYS.event(2), allocation)
    assert out.index("allocation: agent 2 takes it") < out.index("ack agent 1:")
    assert "decided by agent 2 at t=45.1 s" in out
    row2 = next(line for line in out.splitlines() if line.strip().startswith("2 "))
    assert "1333.2" in row2 and "58.2" in row2 and "1200.0" in row2 and "← takes it" in row2
    assert "ack agent 1: accepted, not allocated to it; its bid 2182.5" in out
    ack2 = Ack(2, cid, True, "", True, ("F[60,75] reach human r=0.6 (soft)",), bids)
    assert "ack agent 2: accepted, took it; its bid 1333.2" in h.feed(KEYS.ack(2), ack2)
    # another agent that decided differently is a warning
    other = replace(allocation, agent=3, winners=(3,))
    out = h.feed(KEYS.event(3), other)
    assert "warning: agent 3 allocated" in out
    out = h.feed(KEYS.ack(3), Ack(3, cid, True, "", False, (), bids))
    assert "done: taken by agent 2; answered by 1, 2, 3" in out


def test_silent_addressed_agents_are_warned_about_after_the_timeout() -> None:
    h = Harness()
    h.app.handle_line("agents 1 and 2 go to shelf 4 now")
    cid = h.sent[0].command_id
    h.feed(KEYS.ack(2), Ack(2, cid, True, took=True))
    h.output()
    h.clock.t += 2.0
    h.app.tick()
    assert h.output() == ""
    h.clock.t += 1.5
    h.app.tick()
    out = h.output()
    assert f"warning: agent 1 has not answered {cid} within 3 s" in out
    assert "note: no answer yet from agents 3 (not addressed" in out
    h.app.tick()
    assert h.output() == ""  # said once
    assert not h.app.all_ok


def test_a_lost_agent_is_announced_and_not_waited_for() -> None:
    h = Harness()
    h.app.handle_line("all agents go to shelf 4 now")
    cid = h.sent[0].command_id
    h.feed(KEYS.ack(1), Ack(1, cid, True, took=True))
    h.feed(KEYS.ack(2), Ack(2, cid, True, took=True))
    h.output()
    h.app.on_notices(h.state.on_liveliness(KEYS.alive_agent(3), False))
    out = h.output()
    assert "agent 3 is gone (live: 1, 2)" in out
    assert h.tracker.pending() == []


def test_quit_exit_and_blank_lines() -> None:
    h = Harness()
    assert h.app.handle_line("") and h.app.handle_line("   ") and h.app.handle_line("# note")
    assert h.app.handle_line("quit") is False
    assert h.app.handle_line("EXIT") is False
    assert h.sent == []


def test_status_shows_priority_solver_health_and_cbf() -> None:
    h = Harness(t=45.0)
    h.state.on_message(KEYS.telemetry(1), telemetry(1, cbf={"a1:s1": 0.05, "a1:s0": -0.2}))
    h.state.on_message(
        KEYS.telemetry(2), telemetry(2, status="fallback", fallback="cbf_qp", cbf={})
    )
    h.app.handle_line("status")
    out = h.output()
    assert out.startswith(
        "mission t=45.0 s (realtime, step 450, ends t=170 s) · human at (3.20, 4.00)"
    )
    assert "live agents: 1, 2, 3" in out
    header = next(line for line in out.splitlines() if "solve ms" in line)
    assert "δ" in header and "fallbacks" in header
    row1 = next(line for line in out.splitlines() if line.split()[:2] == ["1", "yes"])
    assert row1.split()[2:6] == ["1", "100.0", "ok", "12.5"]
    row2 = next(line for line in out.splitlines() if line.split()[:2] == ["2", "yes"])
    assert "fallback" in row2 and "1/1 last cbf_qp" in row2
    row3 = next(line for line in out.splitlines() if line.split()[:2] == ["3", "yes"])
    assert "no telemetry" in row3
    shelf2 = next(line for line in out.splitlines() if "F[45,60] reach shelf 2" in line)
    assert "+0.050" in shelf2 and "met" in shelf2 and "NOT met" not in shelf2
    shelf11 = next(line for line in out.splitlines() if "F[15,30] reach shelf 11" in line)
    assert "-0.200" in shelf11 and "NOT met" in shelf11
    shelf9 = next(line for line in out.splitlines() if "reach shelf 9" in line)
    assert "not engaged" in shelf9
    assert "10 standing hard tasks (poles, human): none engaged" in out


def test_tasks_lists_every_task_of_one_agent() -> None:
    h = Harness(t=45.0)
    h.state.on_message(KEYS.telemetry(1), telemetry(1))
    h.app.handle_line("tasks 1")
    out = h.output()
    assert out.startswith("agent 1 (live): 14 tasks as the scenario starts them")
    assert "work ends at t=120 s" in out
    pole = next(line for line in out.splitlines() if "avoid pole 1" in line)
    assert "+0.300" in pole and "met" in pole
    h.app.handle_line("tasks agent 3")
    assert "agent 3 (live)" in h.output()
    h.app.handle_line("tasks 9")
    out = h.output()
    assert "tasks: unknown agent '9'" in out and "the fleet's agents are 1, 2, 3" in out
    h.app.handle_line("tasks")
    assert "which agent?" in h.output()


def test_help_lists_the_grammar_with_table_ii_examples_that_parse() -> None:
    text = render_help().plain
    examples = [ex for _, _, ex in TABLE_II] + list(PAPER_EXAMPLES)
    for ex in examples:
        assert ex in text
        parse_command(ex, places=list(SC.places), agent_ids=SC.agent_ids)
    for topic in ("status", "tasks", "quit", "later"):
        assert topic in text
    assert render_help("follow").plain.startswith("follow me: F[a,b] reach the human")
    assert "no help on 'xyz'" in render_help("xyz").plain
    # every topic's examples (after the first line) parse
    for topic, body in HELP_TOPICS.items():
        for line in body.split("\n")[1:]:
            if not line.startswith("  "):
                continue
            for ex in line.strip().split(" · "):
                try:
                    parse_command(ex, places=list(SC.places), agent_ids=SC.agent_ids)
                except CommandError as exc:  # pragma: no cover - shows which one
                    pytest.fail(f"help {topic}: {ex!r} does not parse: {exc}")


def test_help_through_the_console() -> None:
    h = Harness()
    h.app.handle_line("help")
    assert "task command (Table II)" in h.output()
    h.app.handle_line("help until")
    assert "Remark 1" in h.output()


def test_completion_of_console_words_ids_topics_and_the_grammar() -> None:
    c = ConsoleCompleter(SC)
    assert ("status", -2) in c.proposals("st")
    assert ("quit", -1) in c.proposals("q")
    assert ("all agents", -2) in c.proposals("al")
    assert c.proposals("tasks ") == [("1", 0), ("2", 0), ("3", 0)]
    assert c.proposals("help fo") == [("follow", -2)]
    got = c.proposals("agent 1 go to sh")
    assert ("shelf 4", -2) in got and ("shelf 12", -2) in got
    assert ("follow me", 0) in c.proposals("one agent ")
    assert ("status", 0) not in c.proposals("agent 1 ")


def test_toolbar_shows_time_live_agents_and_the_human() -> None:
    h = Harness(t=52.34, human=(3.2, 4.0))
    assert toolbar_text(h.state) == " t=52.3 s │ live: 1 2 3 │ human (3.20, 4.00) "
    h.app.handle_line("agent 1 go to shelf 4 now")
    assert "waiting for answers to 1 command" in toolbar_text(h.state, h.tracker)
    empty = FleetState(SC, keys=KEYS, now=FakeClock())
    assert toolbar_text(empty) == " t=? (no fleet clock) │ live: none │ human not tracked "


def test_render_functions_work_on_an_empty_picture() -> None:
    empty = FleetState(SC, keys=KEYS, now=FakeClock())
    buf = io.StringIO()
    Console(file=buf, width=120, color_system=None).print(render_status(empty, SC))
    Console(file=buf, width=120, color_system=None).print(render_tasks(empty, 2))
    out = buf.getvalue()
    assert "mission time unknown" in out and "agent 2 (NOT live)" in out


def test_history_path_follows_xdg(monkeypatch: pytest.MonkeyPatch, tmp_path) -> None:
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path))
    assert default_history_path() == tmp_path / "stlfleet" / "console_history"
    monkeypatch.delenv("XDG_STATE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path))
    assert default_history_path() == tmp_path / ".local" / "state" / "stlfleet" / "console_history"


def test_the_entry_point_rejects_bad_options_before_opening_anything(
    tmp_path, capsys: pytest.CaptureFixture[str]
) -> None:
    from stlfleet.human_console.repl import main

    scenario = str(SC.source)
    assert main(["--scenario", scenario, "--connect", "not-an-endpoint", "--stdin"]) == 2
    assert "bad endpoint 'not-an-endpoint'" in capsys.readouterr().err
    assert main(["--scenario", str(tmp_path / "missing.toml"), "--stdin"]) == 2
    assert "cannot read" in capsys.readouterr().err


def test_stop_and_resume_go_out_past_allocation_and_the_agents_answers_are_shown() -> None:
    from stlfleet.protocol.events import Halted, Resumed
    from stlfleet.protocol.messages import FleetStop

    h = Harness()
    stops: list[FleetStop] = []
    h.app.publish_stop = stops.append
    h.app._now = h.clock
    assert h.app.handle_line("stop")
    assert [(s.stop, s.t, s.issuer) for s in stops] == [(True, 45.0, "console")]
    assert not h.sent  # not a human command: nothing to parse, allocate or acknowledge
    assert "STOP sent at t=45.0 s" in h.output()
    told = h.feed(KEYS.event(2), Halted(45.1, 2, stops[0].command_id, "console"))
    assert "agent 2 halted by console" in told
    assert h.state.halted == (2,) and "STOPPED: 2" in toolbar_text(h.state)
    # repeated while in force, for agents that start (or restart) during the stop
    h.app.tick()
    assert len(stops) == 1
    h.clock.t += 1.5
    h.app.tick()
    assert len(stops) == 2 and stops[1] == stops[0]
    assert h.app.handle_line("resume") and stops[-1].stop is False
    h.feed(KEYS.event(2), Resumed(50.0, 2, stops[-1].command_id, 4.9))
    assert h.state.halted == () and "STOPPED" not in toolbar_text(h.state)
    h.clock.t += 9.0
    h.app.tick()
    assert len(stops) == 3  # resumed: no more repeats
    # "stop" followed by more words is not the console command: it goes to the grammar
    h.app.handle_line("stop shelf 4")
    assert len(stops) == 3 and "not sent" in h.output()


def test_a_restarted_agent_taking_back_its_tasks_is_told() -> None:
    from stlfleet.protocol.events import TasksRecovered

    h = Harness()
    event = TasksRecovered(
        47.3, 2, (1, 3), ("c1",), ("c1",), ("F[45,60] reach human r=0.6 (soft)",), ()
    )
    told = h.feed(KEYS.event(2), event)
    assert "agent 2 rejoined and took back 1 human command(s) [c1]" in told
    assert "remembered by agent 1, agent 3: F[45,60] reach human" in told
