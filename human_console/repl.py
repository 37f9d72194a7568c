"""``stlfleet console`` interactive: a person steers the running fleet with typed commands.

A prompt_toolkit REPL (history file, line editing, tab completion of the Table II grammar and of
the console's own commands, a bottom toolbar with mission time, live agents and the tracked
human) over a :class:`~human_console.state.FleetState` that a pump thread feeds from Zenoh.

Every line is either a console command (``status``, ``tasks AGENT``, ``stop``, ``resume``,
``help [topic]``, ``quit``/``exit``/Ctrl-D) or a human command. ``stop`` / ``resume`` publish a
:class:`~protocol.messages.FleetStop` past the grammar and allocation; the agents' ``halted`` /
``resumed`` events are shown as they come and the toolbar says who is stopped. A human command
is checked first (:func:`human_console.state.understand`: the agents' own parser, the live
fleet, the tracked human, the mission's end) and either rejected — nothing sent, the caret
under the problem and a hint — or echoed as understood (subject, each STL formula with its
window in mission time, hard/soft, warnings) and published as a
:class:`~protocol.messages.HumanCommand`. The agents' answers are shown as they arrive: each
Ack (accepted or not and why, whether it took the command and its tasks), for "n agents" the
allocation and the eq. 35 bids that decided it, and a warning for every addressed live agent
silent after ``ack_timeout`` seconds.

``--stdin`` mode reads the same lines from standard input without prompt_toolkit (for pipes);
each command's answers are awaited (at most ``ack_timeout``) before the next line, and the
console exits at end of input: 0 if every command was sent and accepted by every addressed
agent, 1 otherwise.

Run it directly as ``python -m stlfleet.human_console.repl --scenario S [--stdin] ...``, the
same as ``stlfleet console``.
"""

from __future__ import annotations

import contextlib
import functools
import os
import queue
import re
import signal
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any, ClassVar, TextIO

from rich.console import Console, RenderableType
from rich.text import Text

from stlfleet.human_console import render
from stlfleet.human_console.state import (
    AckNotice,
    AllocationNotice,
    CommandTracker,
    FleetState,
    HaltNotice,
    LiveNotice,
    MissionOverNotice,
    Notice,
    RecoveryNotice,
    SafetyNotice,
    SentCommand,
    understand,
)
from stlfleet.planner.commands import CommandError, completions
from stlfleet.planner.scenario import Scenario
from stlfleet.protocol.events import Resumed
from stlfleet.protocol.keys import Keys
from stlfleet.protocol.messages import Ack, FleetStop, HumanCommand
from stlfleet.protocol.transport import Inbox, TransportOptions, ZenohBus
from stlfleet.runtime import STOP_SIGNALS, stop_on_signals

__all__ = [
    "ConsoleApp",
    "ConsoleCompleter",
    "FleetLink",
    "console_main",
    "default_history_path",
    "main",
]

PROMPT = "stlfleet> "
SETTLE_REPL = 3.0
"""s: at start, how long the REPL waits for the fleet's picture (agents, clock, human)."""
SETTLE_STDIN = 8.0
"""s: the same for ``--stdin`` mode, which sends its first line right after."""
STOP_REPEAT = 1.0
"""s between repeats of a fleet stop this console sent, until it is resumed."""


def default_history_path() -> Path:
    """``$XDG_STATE_HOME/stlfleet/console_history``, by default under ``~/.local/state``."""
    base = os.environ.get("XDG_STATE_HOME") or str(Path.home() / ".local" / "state")
    return Path(base) / "stlfleet" / "console_history"


# --- the console's logic (no Zenoh, no terminal) -----------------------------------------------


class ConsoleApp:
    """What a line does, and what the person is told when the fleet answers.

    ``publish`` puts a :class:`HumanCommand` on the fleet's command key; ``out`` is the rich
    console everything is printed to. Pure apart from those two: tests drive it with a fake
    publisher and a recording console.
    """

    def __init__(
        self,
        scenario: Scenario,
        state: FleetState,
        tracker: CommandTracker,
        publish: Callable[[HumanCommand], None],
        out: Console,
        *,
        issuer: str = "console",
        echo_input: bool = False,
        publish_stop: Callable[[FleetStop], None] | None = None,
        now: Callable[[], float] = time.monotonic,
    ) -> None:
        self.scenario = scenario
        self.publish_stop = publish_stop
        self._now = now
        self._stop_in_force: FleetStop | None = None  # repeated until resumed
        self._stop_sent_at = 0.0
        self._stop_lock = threading.Lock()
        self.state = state
        self.tracker = tracker
        self.publish = publish
        self.out = out
        self.issuer = issuer
        self.echo_input = echo_input
        self.quiet_live = False
        self.rejected_lines = 0
        self._session = uuid.uuid4().hex[:6]
        self._count = 0
        self._closed: set[str] = set()
        self._held: dict[str, list[Ack]] = {}
        self._lock = threading.Lock()

    # -- output ------------------------------------------------------------------------------

    def print(self, renderable: RenderableType, *, soft_wrap: bool = False) -> None:
        if isinstance(renderable, str):
            renderable = Text(renderable)  # plain text: never rich markup
        with self._lock:
            self.out.print(renderable, soft_wrap=soft_wrap, highlight=False)

    # -- lines -------------------------------------------------------------------------------

    def handle_line(self, line: str) -> bool:
        """Do what one line says; False when the person asked to leave."""
        text = line.strip()
        if self.echo_input and text:
            self.print(f"{PROMPT}{text}", soft_wrap=True)
        if not text or text.startswith("#"):
            return True
        word, _, rest = text.partition(" ")
        command = self._COMMANDS.get(word.lower())
        done = None if command is None else command(self, rest.strip())
        if done is None:  # not a console command: a human command for the fleet
            self.send(text)
            return True
        return done

    # A console command takes the rest of its line and returns False to leave, True when done,
    # or None when the line is not this command after all (then it goes out as a human command).

    def _quit(self, rest: str) -> bool | None:
        return None if rest else False

    def _help(self, rest: str) -> bool | None:
        self.print(render.render_help(rest or None), soft_wrap=True)
        return True

    def _status(self, rest: str) -> bool | None:
        if rest:
            return None
        self.print(render.render_status(self.state, self.scenario))
        return True

    def _tasks(self, rest: str) -> bool | None:
        ids = self.scenario.agent_ids
        hint = f"say e.g. 'tasks {ids[0]}'; the fleet's agents are {', '.join(map(str, ids))}"
        if not rest:
            err = CommandError("which agent?", "tasks ", len("tasks "), hint)
            self.print(render.render_error(err, "tasks"), soft_wrap=True)
            return True
        m = re.fullmatch(r"(?:agent\s+)?(\d{1,9})", rest, re.I)
        if m is None or int(m.group(1)) not in ids:
            pos = len("tasks ")
            err = CommandError(f"unknown agent {rest!r}", f"tasks {rest}", pos, hint)
            self.print(render.render_error(err, "tasks"), soft_wrap=True)
            return True
        self.print(render.render_tasks(self.state, int(m.group(1))))
        return True

    def _stop(self, rest: str) -> bool | None:
        return None if rest else self.send_stop(True)

    def _resume(self, rest: str) -> bool | None:
        return None if rest else self.send_stop(False)

    _COMMANDS: ClassVar[dict[str, Callable[[ConsoleApp, str], bool | None]]] = {
        "stop": _stop,
        "resume": _resume,
        "quit": _quit,
        "exit": _quit,
        "help": _help,
        "status": _status,
        "tasks": _tasks,
    }

    def send(self, text: str) -> SentCommand | None:
        """Check, echo and publish one human command; None if it was rejected (not sent)."""
        try:
            understood = understand(text, self.scenario, self.state)
        except CommandError as exc:
            self.rejected_lines += 1
            self.print(render.render_error(exc), soft_wrap=True)
            return None
        self._count += 1
        command_id = f"{self.issuer}-{self._session}-{self._count}"
        sent = self.tracker.add(command_id, understood)
        msg = HumanCommand(command_id, understood.t_h, text, understood.human, self.issuer)
        self.print(render.render_understood(understood, command_id), soft_wrap=True)
        self.publish(msg)
        return sent

    def send_stop(self, stop: bool) -> bool:
        """Publish a fleet stop (``stop``) or resume to every agent, past allocation."""
        what = "stop" if stop else "resume"
        if self.publish_stop is None:
            self.print(f"{what}: this console cannot send fleet stops (no stop key)")
            return True
        self._count += 1
        command_id = f"{self.issuer}-{self._session}-{what}{self._count}"
        t = self.state.mission_time() or 0.0
        live = ", ".join(map(str, self.state.live)) or "none"
        if stop:  # told before it goes out, so the agents' answers come after it
            self.print(
                f"[{command_id}] STOP sent at t={t:.1f} s: every robot commands zero and holds "
                f"its plan until 'resume' (live agents: {live})",
                soft_wrap=True,
            )
        else:
            self.print(
                f"[{command_id}] resume sent at t={t:.1f} s (live agents: {live})", soft_wrap=True
            )
        msg = FleetStop(command_id, t, stop, self.issuer)
        with self._stop_lock:  # a repeat of the stop never goes out after this resume
            self._stop_in_force, self._stop_sent_at = (msg if stop else None), self._now()
            self.publish_stop(msg)
        return True

    # -- answers -----------------------------------------------------------------------------

    def on_notices(self, notices: Iterable[Notice]) -> None:
        """Show what the fleet said (each notice by the handler of its type)."""
        for notice in notices:
            self._ON_NOTICE[type(notice)](self, notice)

    def _on_ack(self, notice: AckNotice) -> None:
        sent = self.tracker.on_ack(notice.ack)
        if sent is None:
            return  # another console's or a script's command
        if sent.is_allocation and sent.allocation is None and not sent.timed_out:
            # shown after the allocation that explains it
            self._held.setdefault(sent.command_id, []).append(notice.ack)
            return
        self.print(render.render_ack(notice.ack, sent), soft_wrap=True)
        self._maybe_close(sent)

    def _on_allocation(self, notice: AllocationNotice) -> None:
        sent, first = self.tracker.on_allocation(notice.allocation)
        if sent is None:
            return
        if first:
            self.print(render.render_allocation(notice.allocation, sent), soft_wrap=True)
            self._flush(sent)
        elif sent.disagreements and sent.disagreements[-1] is notice.allocation:
            assert sent.allocation is not None
            self.print(render.render_disagreement(notice.allocation, sent.allocation))
        self._maybe_close(sent)

    def _on_live(self, notice: LiveNotice) -> None:
        if not notice.alive:
            self.tracker.on_lost(notice.agent)
        if not self.quiet_live:
            self.print(render.render_live(notice.agent, notice.alive, self.state))

    def _on_safety(self, notice: SafetyNotice) -> None:
        self.print(render.render_safety(notice), soft_wrap=True)

    def _on_halt(self, notice: HaltNotice) -> None:
        if isinstance(notice.event, Resumed):  # resumed, from here or elsewhere: stop repeating
            with self._stop_lock:
                self._stop_in_force = None
        self.print(notice.event.describe(), soft_wrap=True)

    def _on_recovery(self, notice: RecoveryNotice) -> None:
        self.print(notice.event.describe(), soft_wrap=True)

    def _on_mission_over(self, notice: MissionOverNotice) -> None:
        self.print(f"mission over at t={notice.t:.1f} s (the fleet clock stopped)")

    _ON_NOTICE: ClassVar[dict[type, Callable[[ConsoleApp, Any], None]]] = {
        AckNotice: _on_ack,
        AllocationNotice: _on_allocation,
        LiveNotice: _on_live,
        SafetyNotice: _on_safety,
        MissionOverNotice: _on_mission_over,
        HaltNotice: _on_halt,
        RecoveryNotice: _on_recovery,
    }

    def _flush(self, sent: SentCommand) -> None:
        for ack in self._held.pop(sent.command_id, []):
            self.print(render.render_ack(ack, sent), soft_wrap=True)

    def _maybe_close(self, sent: SentCommand) -> None:
        if sent.complete and sent.command_id not in self._closed:
            self._closed.add(sent.command_id)
            self.print(render.render_settled(sent))

    def tick(self) -> None:
        """Warn about commands whose acknowledgement time is up; repeat a stop in force every
        :data:`STOP_REPEAT` s, so an agent that starts (or restarts) while it holds obeys it."""
        with self._stop_lock:
            held = self._stop_in_force
            due = self._now() - self._stop_sent_at >= STOP_REPEAT
            if held is not None and self.publish_stop is not None and due:
                self._stop_sent_at = self._now()
                self.publish_stop(held)
        for timeout in self.tracker.due():
            self._flush(timeout.command)
            self.print(render.render_timeout(timeout, self.tracker.ack_timeout))
            self._closed.add(timeout.command.command_id)

    def wait_settled(self, stop: threading.Event, poll: float = 0.05) -> None:
        """Block until every sent command is answered or timed out (the pump must be running)."""
        while self.tracker.pending() and not stop.is_set():
            time.sleep(poll)

    @property
    def all_ok(self) -> bool:
        """No line was rejected and every command was accepted by every addressed agent."""
        return self.rejected_lines == 0 and all(s.ok for s in self.tracker.all())

    def connected_summary(self) -> RenderableType:
        state = self.state
        t = state.mission_time()
        pos = state.human_position()
        parts = [
            f"fleet {state.keys.fleet!r}, scenario {self.scenario.name!r}",
            f"live agents: {', '.join(map(str, state.live)) or 'none'}",
            "mission time unknown (no fleet clock)" if t is None else f"mission t={t:.1f} s",
            f"human at ({pos[0]:.2f}, {pos[1]:.2f})" if pos else "human not tracked",
        ]
        return "connected: " + "; ".join(parts) + ". Type 'help' for the command grammar."


class ConsoleCompleter:
    """Tab completion: the console's own words, agent ids after ``tasks``, help topics after
    ``help``, and the Table II grammar (:func:`planner.commands.completions`) otherwise."""

    def __init__(self, scenario: Scenario) -> None:
        self.places = list(scenario.places)
        self.agent_ids = scenario.agent_ids

    def proposals(self, text: str) -> list[tuple[str, int]]:
        """(completion, start position ≤ 0) pairs for the text before the cursor."""
        partial = re.search(r"[\w'’]*\Z", text)
        assert partial is not None
        typed = partial.group()
        start = -len(typed)
        words = text.split()
        head = words[0].lower() if words else ""
        ends_space = text[-1:].isspace()
        n_done = len(words) if ends_space else len(words) - 1
        if head == "tasks" and n_done == 1:
            return [(str(a), start) for a in self.agent_ids if str(a).startswith(typed)]
        if head == "help" and n_done == 1:
            topics = sorted(render.HELP_TOPICS)
            return [(t, start) for t in topics if t.startswith(typed.lower())]
        out: list[tuple[str, int]] = []
        if n_done == 0:
            out += [(w, start) for w in render.INSPECTION_COMMANDS if w.startswith(typed.lower())]
        out += [(p, start) for p in completions(text, self.places, self.agent_ids)]
        return out

    def as_prompt_toolkit(self) -> Any:
        from prompt_toolkit.completion import Completer, Completion

        outer = self

        class _Completer(Completer):
            def get_completions(self, document: Any, complete_event: Any) -> Iterator[Any]:
                for text, start in outer.proposals(document.text_before_cursor):
                    yield Completion(text, start_position=start)

        return _Completer()


# --- Zenoh -------------------------------------------------------------------------------------


class FleetLink:
    """The console's Zenoh side: subscriptions into an :class:`Inbox`, liveliness into a queue
    (callbacks only enqueue), and a pump thread that feeds the state and the app."""

    def __init__(self, bus: ZenohBus, keys: Keys, state: FleetState, app: ConsoleApp) -> None:
        self.bus = bus
        self.keys = keys
        self.state = state
        self.app = app
        self.inbox: Inbox[tuple[str, bytes]] = Inbox()
        self.presence: Inbox[tuple[str, bool]] = Inbox()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="console-pump", daemon=True)

    def start(self) -> None:
        k = self.keys
        for expr in (
            k.telemetries(),
            k.all_tasks(),
            k.acks(),
            k.events(),
            k.pose(self.state.human_body),
            *(k.pose(a.body) for a in self.state.scenario.agents),
            k.clock(),
        ):
            self.bus.subscribe(expr, self.inbox.handler)
        self.bus.watch_liveliness(k.alive_agents(), lambda key, a: self.presence.put((key, a)))
        self._thread.start()

    def publish(self, msg: HumanCommand) -> None:
        self.bus.publish(self.keys.human_command(), msg)

    def pump_once(self) -> None:
        notices: list[Notice] = []
        for key, alive in self.presence.drain():
            notices += self.state.on_liveliness(key, alive)
        for key, payload in self.inbox.drain():
            notices += self.state.on_sample(key, payload)
        self.app.on_notices(notices)
        self.app.tick()

    def _run(self) -> None:
        while not self._stop.is_set():
            self.inbox.wait(0.05)
            try:
                self.pump_once()
            except Exception as exc:  # never let the pump die silently
                with contextlib.suppress(Exception):
                    self.app.print(f"console error: {type(exc).__name__}: {exc}")

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(2.0)


def _settle(state: FleetState, bus: ZenohBus, timeout: float, stop: threading.Event) -> None:
    """Wait (at most ``timeout`` s) until the fleet's picture is there: a peer, live agents,
    the clock and — if the scenario has one — the tracked human."""
    deadline = time.monotonic() + timeout
    want_human = state.scenario.human is not None
    while time.monotonic() < deadline and not stop.is_set():
        if (
            state.live
            and state.mission_time() is not None
            and (not want_human or state.human_position() is not None)
            and set(state.live) >= set(state.scenario.agent_ids)
        ):
            return
        time.sleep(0.05)


# --- the two front ends ------------------------------------------------------------------------


def _make_console(file: TextIO | None = None) -> Console:
    stream = file if file is not None else sys.stdout
    try:
        tty = stream.isatty()
    except (AttributeError, ValueError):
        tty = False
    # a pipe gets lines of 120 columns (rich's default of 80 folds the task tables)
    width = None if tty or "COLUMNS" in os.environ else 120
    return Console(
        file=file, force_terminal=tty or None, width=width, highlight=False, soft_wrap=False
    )


def _run_stdin(app: ConsoleApp, stop: threading.Event, lines: TextIO) -> int:
    q: queue.SimpleQueue[str | None] = queue.SimpleQueue()

    def reader() -> None:
        try:
            for line in lines:
                q.put(line)
        finally:
            q.put(None)

    threading.Thread(target=reader, name="console-stdin", daemon=True).start()
    while not stop.is_set():
        try:
            line = q.get(timeout=0.1)
        except queue.Empty:
            continue
        if line is None:
            break
        if not app.handle_line(line):
            break
        app.wait_settled(stop)
    app.wait_settled(stop)
    return 0 if app.all_ok else 1


def _run_repl(
    app: ConsoleApp,
    state: FleetState,
    tracker: CommandTracker,
    scenario: Scenario,
    stop: threading.Event,
    history_path: Path | None,
) -> int:
    from prompt_toolkit import PromptSession
    from prompt_toolkit.auto_suggest import AutoSuggestFromHistory
    from prompt_toolkit.history import FileHistory, History, InMemoryHistory
    from prompt_toolkit.patch_stdout import patch_stdout

    history: History
    path = history_path or default_history_path()
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.touch(exist_ok=True)
        history = FileHistory(str(path))
    except OSError as exc:
        app.print(f"note: no history file ({path}: {exc.strerror}); history kept in memory")
        history = InMemoryHistory()
    session: PromptSession[str] = PromptSession(
        history=history,
        completer=ConsoleCompleter(scenario).as_prompt_toolkit(),
        complete_while_typing=False,
        auto_suggest=AutoSuggestFromHistory(),
        bottom_toolbar=lambda: render.toolbar_text(state, tracker),
        refresh_interval=0.5,
    )
    done = threading.Event()

    def watch_stop() -> None:
        while not done.is_set():
            if stop.wait(0.1):
                ui = session.app
                if ui.is_running and ui.loop is not None:
                    ui.loop.call_soon_threadsafe(functools.partial(ui.exit, exception=EOFError))
                return

    watcher = threading.Thread(target=watch_stop, name="console-stop", daemon=True)
    watcher.start()
    try:
        with patch_stdout(raw=True):
            while not stop.is_set():
                try:
                    line = session.prompt(PROMPT)
                except KeyboardInterrupt:
                    continue  # Ctrl-C clears the line
                except EOFError:
                    break
                try:
                    if not app.handle_line(line):
                        break
                except KeyboardInterrupt:
                    continue
    finally:
        done.set()
    app.print("bye")
    return 0


def _stop_signals(stdin_mode: bool) -> tuple[signal.Signals, ...]:
    """The signals that end the console: all of :data:`~stlfleet.runtime.STOP_SIGNALS` with
    ``--stdin``; in the REPL not SIGINT, which prompt_toolkit turns into "clear the line"."""
    return tuple(s for s in STOP_SIGNALS if stdin_mode or s != signal.SIGINT)


def console_main(
    scenario: Scenario,
    *,
    fleet: str = "stlfleet",
    transport: TransportOptions,
    stdin_mode: bool = False,
    ack_timeout: float = 3.0,
    stop: threading.Event | None = None,
    history_path: str | Path | None = None,
    input_stream: TextIO | None = None,
    output: TextIO | None = None,
    mission_end: float | None = None,
    settle: float | None = None,
) -> int:
    """Run the interactive console of ``scenario`` (or, with ``stdin_mode``, read commands from
    standard input) against fleet ``fleet`` on Zenoh (``transport``) until quit / Ctrl-D / end of
    input, SIGTERM/SIGHUP (and SIGINT in ``stdin_mode``), or ``stop`` is set.

    ``ack_timeout``: seconds to wait for each live addressed agent's Ack before warning.
    ``history_path``: the REPL's history file (default :func:`default_history_path`).
    ``input_stream`` / ``output``: for ``stdin_mode``, what to read and where to print (default
    sys.stdin / sys.stdout). ``mission_end``: mission time (s) the mission ends at (default the
    scenario's duration, ∞ for an open-ended one): a soft task ending later is refused.
    ``settle``: how long (s) to wait for the fleet's picture at start. Returns 0, or in
    ``stdin_mode`` 1 if a line was rejected or an addressed agent rejected a command or did not
    answer. Raises ValueError for a bad ``ack_timeout``.
    """
    keys = Keys(fleet)
    stop = stop if stop is not None else threading.Event()
    state = FleetState(scenario, keys=keys, mission_end=mission_end)
    tracker = CommandTracker(ack_timeout)
    out = _make_console(output)
    signals = _stop_signals(stdin_mode)
    with stop_on_signals(stop, name="console", signals=signals), ZenohBus(transport) as bus:
        app = ConsoleApp(
            scenario,
            state,
            tracker,
            lambda msg: bus.publish(keys.human_command(), msg),
            out,
            echo_input=stdin_mode,
            publish_stop=lambda msg: bus.publish(keys.stop(), msg),
        )
        link = FleetLink(bus, keys, state, app)
        app.quiet_live = True
        link.start()
        try:
            wait = settle if settle is not None else SETTLE_STDIN if stdin_mode else SETTLE_REPL
            _settle(state, bus, wait, stop)
            app.print(app.connected_summary(), soft_wrap=True)
            if not bus.peers():
                app.print(
                    "warning: no Zenoh peer reached; check --connect / --fleet "
                    f"(listening for fleet {fleet!r})"
                )
            app.quiet_live = False
            if stdin_mode:
                return _run_stdin(app, stop, input_stream or sys.stdin)
            hist = Path(history_path) if history_path is not None else None
            return _run_repl(app, state, tracker, scenario, stop, hist)
        finally:
            link.close()


# --- python -m stlfleet.human_console.repl -------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    """``python -m stlfleet.human_console.repl --scenario S [--stdin] [network options]``: the
    same as ``stlfleet console``, whose command line declares the options once. Returns the
    exit status (2 for a bad option or scenario, before anything is opened)."""
    from stlfleet.cli import app

    args = sys.argv[1:] if argv is None else argv
    try:
        app(["console", *args], prog_name="python -m stlfleet.human_console.repl")
    except SystemExit as exc:
        return exc.code if isinstance(exc.code, int) else int(exc.code is not None)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
