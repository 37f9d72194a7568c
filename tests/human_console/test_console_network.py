"""The console as a person uses it: the real REPL in a pseudo-terminal, and ``--stdin`` through a
pipe, against a running fleet (realtime simulator, mocap gateway, three agents) on loopback."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

import pexpect
import pytest

from stlfleet.planner.scenario import load_scenario
from tests.support import free_port

ROOT = Path(__file__).resolve().parents[2]
VINEYARD = ROOT / "scenarios" / "vineyard.toml"
pytestmark = [pytest.mark.network, pytest.mark.timeout(60)]

# CSI (incl. private modes), OSC, charset and keypad-mode escape sequences
_ESC = re.compile(r"\x1b(?:\[[0-?]*[ -/]*[@-~]|\][^\x07\x1b]*(?:\x07|\x1b\\)|[()][0-9A-Za-z]|[=>])")
_CTRL = re.compile(r"[\x00-\x08\x0b-\x1f\x7f]")


def stop_process(proc: subprocess.Popen[bytes], grace: float = 5.0) -> None:
    """SIGTERM, then SIGKILL after ``grace`` seconds."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(grace)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


@dataclass
class Fleet:
    name: str
    hub: int
    scenario: Path
    logs: Path
    procs: dict[str, subprocess.Popen[bytes]] = field(default_factory=dict)
    files: list[IO[bytes]] = field(default_factory=list)

    def net(self, *, hub: bool = False) -> list[str]:
        args = ["--fleet", self.name, "--no-multicast"]
        if hub:
            return [*args, "--listen", f"tcp/127.0.0.1:{self.hub}"]
        return [
            *args,
            "--listen",
            f"tcp/127.0.0.1:{free_port()}",
            "--connect",
            f"tcp/127.0.0.1:{self.hub}",
        ]

    def start(self, name: str, args: list[str]) -> None:
        log = open(self.logs / f"{name}.log", "wb")  # noqa: SIM115 (closed in stop_all)
        self.files.append(log)
        self.procs[name] = subprocess.Popen(
            [sys.executable, "-m", "stlfleet", *args],
            cwd=ROOT,
            stdout=log,
            stderr=subprocess.STDOUT,
            env=dict(os.environ, PYTHONUNBUFFERED="1"),
        )

    def log(self, name: str) -> str:
        return (self.logs / f"{name}.log").read_text(errors="replace")

    def tails(self) -> str:
        return "\n".join(
            f"--- {n} (rc {p.poll()}) ---\n" + self.log(n)[-1500:] for n, p in self.procs.items()
        )

    def stop_all(self) -> None:
        for proc in self.procs.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for proc in self.procs.values():
            stop_process(proc)
        for f in self.files:
            f.close()

    def console_argv(self, *extra: str) -> list[str]:
        return [
            "-m",
            "stlfleet.human_console.repl",
            "--scenario",
            str(self.scenario),
            *self.net(),
            "--ack-timeout",
            "8",
            *extra,
        ]


def quiet_scenario(path: Path) -> Path:
    """The vineyard without its scripted [[commands]]: only the person at the console commands."""
    text = re.sub(r'\[\[commands\]\]\nt = [0-9.]+\ntext = "[^"]*"\n', "", VINEYARD.read_text())
    path.write_text(text)
    assert load_scenario(path).commands == ()
    return path


@pytest.fixture(scope="module")
def fleet(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Fleet]:
    tmp = tmp_path_factory.mktemp("fleet")
    hub = free_port()
    fl = Fleet(f"console{os.getpid()}x{hub}", hub, quiet_scenario(tmp / "quiet.toml"), tmp)
    sc = ["--scenario", str(fl.scenario)]
    try:
        fl.start(
            "sim", ["sim", *sc, "--mode", "realtime", "--wait-agents", "40", *fl.net(hub=True)]
        )
        fl.start("gateway", ["gateway", *sc, "--source", "sim", *fl.net()])
        for a in (1, 2, 3):
            fl.start(f"agent{a}", ["agent", "--id", str(a), *sc, *fl.net()])
        deadline = time.monotonic() + 40
        # the simulator starts the clock once every agent's liveliness token is there
        while "every agent is live" not in fl.log("sim"):
            dead = [n for n, p in fl.procs.items() if p.poll() is not None]
            if dead or time.monotonic() > deadline:
                pytest.fail(f"fleet did not come up (dead: {dead})\n{fl.tails()}")
            time.sleep(0.2)
        yield fl
    finally:
        fl.stop_all()


class Terminal:
    """The person's side of the pty: what is on screen (escape sequences removed), typing, and
    the terminal's answer to prompt_toolkit's cursor position requests."""

    def __init__(self, child: pexpect.spawn) -> None:
        self.child = child
        self.raw = ""
        self.done = 0  # raw characters already cleaned
        self.text = ""
        self.pos = 0
        self.cpr = 0
        self.eof = False

    def _pump(self, timeout: float) -> None:
        try:
            self.raw += self.child.read_nonblocking(65536, timeout)
        except pexpect.TIMEOUT:
            return
        except pexpect.EOF:
            self.eof = True
        for _ in range(self.raw.count("\x1b[6n") - self.cpr):
            self.child.send("\x1b[1;1R")  # a real terminal reports the cursor position
            self.cpr += 1
        end = len(self.raw)
        last = self.raw.rfind("\x1b", self.done)
        if last != -1 and not _ESC.match(self.raw, last) and end - last < 64:
            end = last  # an escape sequence cut in two: clean it with the next chunk
        chunk = self.raw[self.done : end]
        self.done = end
        self.text += _CTRL.sub("", _ESC.sub("", chunk.replace("\r\n", "\n")))

    def expect(self, pattern: str, timeout: float = 20.0) -> re.Match[str]:
        rx = re.compile(pattern)
        deadline = time.monotonic() + timeout
        while True:
            m = rx.search(self.text, self.pos)
            if m is not None:
                self.pos = m.end()
                return m
            if self.eof or time.monotonic() > deadline:
                raise AssertionError(
                    f"{pattern!r} not on screen after {timeout} s; screen since the last "
                    f"match:\n{self.text[self.pos :][-4000:]}"
                )
            self._pump(0.1)

    def type(self, keys: str) -> None:
        self.child.send(keys)

    def enter(self, line: str) -> int:
        """Type a line and Enter; returns the screen position before its output."""
        start = len(self.text)
        self.child.send(line + "\r")
        return start


def test_a_person_steers_the_fleet_from_the_console(fleet: Fleet, tmp_path: Path) -> None:
    history = tmp_path / "history"
    env = dict(os.environ, TERM="xterm", NO_COLOR="1", HOME=str(tmp_path), PYTHONUNBUFFERED="1")
    child = pexpect.spawn(
        sys.executable,
        [*fleet.console_argv("--history", str(history))],
        cwd=str(ROOT),
        env=env,
        dimensions=(50, 200),
        encoding="utf-8",
        codec_errors="replace",
    )
    term = Terminal(child)
    transcript = tmp_path / "transcript.txt"
    try:
        term.expect(r"connected: fleet '[^']+', scenario 'vineyard'; live agents: 1, 2, 3")
        term.expect(r"live: 1 2 3 │ human \(\d\.\d\d, \d\.\d\d\)")  # the bottom toolbar

        # a typo: nothing is sent, the caret points at it, the hint says what is known
        term.enter("agent 1 go to shelf 13 now")
        m = term.expect(
            r"not sent: unknown place 'shelf 13' \(at column 15\)\n"
            r"  agent 1 go to shelf 13 now\n( *)\^\nhint: ([^\n]*)\n"
        )
        assert len(m.group(1)) == 2 + len("agent 1 go to ")
        assert m.group(2).startswith("did you mean 'shelf 1' or 'shelf 3'? known places: shelf 1")

        # the right command: echo in mission time, then every agent's acknowledgement
        start = term.enter("agent 1 go to shelf 4 now")
        term.expect(r"understood: agent 1: go to shelf 4, now\n  subject:  agent 1\n")
        m = term.expect(r"priority: now: from t=([\d.]+) s")
        t_sent = float(m.group(1))
        assert t_sent > 0.0
        m = term.expect(r"\n  (F\[([\d.]+),([\d.]+)\] reach shelf 4 r=0\.2 \(soft\))\n")
        formula = m.group(1)
        assert float(m.group(2)) == pytest.approx(t_sent) and float(m.group(3)) == pytest.approx(
            t_sent + 15.0
        )
        cid = term.expect(r"sent (console-[0-9a-f]+-1) at t=").group(1)
        term.expect(rf"{cid} done: taken by agent 1; answered by 1, 2, 3")
        block = term.text[start:]
        assert f"ack agent 1: accepted, took it\n    + {formula}" in block
        for other in (2, 3):
            assert f"ack agent {other}: accepted (not addressed to it)" in block
        assert "warning" not in block

        # "n agents": the allocation and the eq. 35 bids that decided it
        start = term.enter("one agent follow me later")
        term.expect(r"understood: 1 agent: follow me, later\n")
        m = term.expect(
            r"priority: later: after each agent's current work "
            r"\(agent 1: ([\d.]+) s, agent 2: ([\d.]+) s, agent 3: ([\d.]+) s\)"
        )
        ends = {a: float(m.group(a)) for a in (1, 2, 3)}
        assert ends[1] == pytest.approx(135.0)  # 120 s of own work, delayed 15 s by "now"
        cid2 = term.expect(r"sent (console-[0-9a-f]+-2) at t=").group(1)
        m = term.expect(r"allocation: agent (\d) takes it \('one agent follow me later', decided")
        winner = int(m.group(1))
        term.expect(rf"{cid2} done: taken by agent {winner}; answered by 1, 2, 3")
        block = term.text[start:]
        table = block[block.index("allocation: agent") : block.index("ack agent")]
        bids = {int(a): float(b) for a, b in re.findall(r"\n *(\d) +(\d+\.\d) +\d", table)}
        assert set(bids) == {1, 2, 3} and min(bids, key=lambda a: bids[a]) == winner
        assert re.search(rf"\n *{winner} .*← takes it", table)
        echoed = re.search(
            rf"(F\[[\d.]+,[\d.]+\] reach human r=0\.6 \(soft\))   if agent {winner} takes it", block
        )
        assert echoed is not None
        assert re.search(
            rf"ack agent {winner}: accepted, took it; its bid [\d.]+\n    \+ "
            + re.escape(echoed.group(1)),
            block,
        ), block
        for other in {1, 2, 3} - {winner}:
            assert f"ack agent {other}: accepted, not allocated to it" in block

        # status, typed with tab completion
        start = len(term.text)
        term.type("stat\t")
        term.type("\r")
        term.expect(r"mission t=[\d.]+ s \(realtime, step \d+, ends t=\d+ s\) · human at \(")
        term.expect(r"agent +live +δ +M +solver +solve ms +iters +fallbacks")
        term.expect(r"agent 1 tasks:")
        shelf4 = r"F\[[\d.]+,[\d.]+\] reach shelf 4 r=0\.2 \(soft\)"
        term.expect(shelf4 + r" +active +[+-]\d\.\d{3} +(met|NOT met)")  # CBF from telemetry
        term.expect(r"met: CBF ≥ 0 for an engaged task")
        block = term.text[start:]
        rows = re.findall(r"\n *([123]) +yes +(\d) +[\d.]+ +(\w+)", block)
        assert sorted(int(a) for a, _, _ in rows) == [1, 2, 3]
        assert sorted(int(d) for _, d, _ in rows) == [1, 2, 3]  # δ is a ranking

        term.enter("quit")
        term.expect(r"bye")
        child.expect(pexpect.EOF, timeout=10)
        child.close()
        assert child.exitstatus == 0
        assert "agent 1 go to shelf 4 now" in history.read_text()
    finally:
        transcript.write_text(re.sub(r"\n\s*\n+", "\n", term.text))
        if child.isalive():
            child.kill(signal.SIGTERM)
            time.sleep(1.0)
            if child.isalive():
                child.kill(signal.SIGKILL)
        child.close(force=True)


def test_stdin_mode_pipes_commands_and_waits_for_the_answers(fleet: Fleet) -> None:
    lines = "agent 2 go to shelf 5 now\nall agents avoid collision with the human for 10 s\n"
    r = subprocess.run(
        [sys.executable, *fleet.console_argv("--stdin")],
        input=lines,
        capture_output=True,
        text=True,
        timeout=45,
        cwd=ROOT,
    )
    out = r.stdout
    assert r.returncode == 0, out + r.stderr
    assert "stlfleet> agent 2 go to shelf 5 now\nunderstood: agent 2: go to shelf 5, now" in out
    ids = re.findall(r"sent (console-[0-9a-f]+-\d) at t=", out)
    assert len(ids) == 2
    assert f"{ids[0]} done: taken by agent 2; answered by 1, 2, 3" in out
    assert re.search(r"\n  G\[[\d.]+,[\d.]+\] avoid human r=0\.35 \(hard\)   every agent\n", out)
    assert f"{ids[1]} done: taken by agents 1, 2, 3; answered by 1, 2, 3" in out
    for a in (1, 2, 3):
        assert re.search(rf"ack agent {a}: accepted, took it\n    \+ G\[[\d.,]+\] avoid human", out)

    # a rejected line: nothing sent for it, exit status 1
    r = subprocess.run(
        [sys.executable, *fleet.console_argv("--stdin")],
        input="agent 3 go to shelf 13\n",
        capture_output=True,
        text=True,
        timeout=30,
        cwd=ROOT,
    )
    assert r.returncode == 1, r.stdout + r.stderr
    assert "not sent: unknown place 'shelf 13'" in r.stdout and "sent console-" not in r.stdout
