"""``stlfleet run --console`` in a pseudo-terminal: a person joins an open-ended live mission,
sends a command, stops every robot and lets them go on (from the console and with
``stlfleet stop``), then ends it — judged from the recorded trajectories."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pexpect
import pytest

from tests.support import REPO, read_paths

ANSI = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]|\x1b[()][0-9A-Za-z]|\r")


class Terminal:
    """A child on a pseudo-terminal whose output is searched with escape sequences removed."""

    def __init__(self, argv: list[str], env: dict[str, str]) -> None:
        self.child = pexpect.spawn(
            argv[0], argv[1:], cwd=REPO, env=env, encoding="utf-8", dimensions=(50, 220)
        )
        self.text = ""
        self.pos = 0

    def expect(self, pattern: str, timeout: float = 60.0) -> re.Match[str]:
        """The first match of ``pattern`` in the output after the previous match."""
        deadline = time.monotonic() + timeout
        rx = re.compile(pattern)
        while True:
            m = rx.search(self.text, self.pos)
            if m is not None:
                self.pos = m.end()
                return m
            ended = not self._read(0.2) and not self.child.isalive()
            if ended or time.monotonic() > deadline:
                pytest.fail(f"no {pattern!r} in the terminal; it shows:\n{self.text[-4000:]}")

    def _read(self, timeout: float) -> bool:
        try:
            self.text += ANSI.sub("", self.child.read_nonblocking(65536, timeout))
        except pexpect.TIMEOUT:
            return True
        except pexpect.EOF:
            return False
        return True

    def send(self, line: str) -> None:
        self.child.sendline(line)

    def wait_end(self, timeout: float) -> int:
        deadline = time.monotonic() + timeout
        while self.child.isalive() and time.monotonic() < deadline:
            self._read(0.2)
        if self.child.isalive():
            self.child.terminate(force=True)
            pytest.fail(f"run --console did not end; it shows:\n{self.text[-4000:]}")
        self.child.close()
        return int(self.child.exitstatus or 0)


def moved(path: np.ndarray, t0: float, t1: float) -> float:
    """Path length (m) of a body's samples with t0 ≤ t ≤ t1."""
    seg = path[(path[:, 0] >= t0) & (path[:, 0] <= t1), 1:]
    return float(np.linalg.norm(np.diff(seg, axis=0), axis=1).sum()) if len(seg) > 1 else 0.0


@pytest.mark.scenario
def test_run_console_joins_commands_stops_and_resumes_the_robots(tmp_path: Path) -> None:
    out = tmp_path / "run"
    env = dict(os.environ, PYTHONPATH=str(REPO), XDG_STATE_HOME=str(tmp_path), PYTHONUNBUFFERED="1")
    argv = [sys.executable, "-m", "stlfleet", "run", "vineyard", "--console", "--realtime"]
    # open-ended: the mission runs until the person quits the console
    term = Terminal([*argv, "--open-ended", "--out", str(out), "--no-record"], env)
    try:
        join = term.expect(r"stlfleet console -s \S+ --fleet (\S+) --connect (tcp/\S+)")
        assert join.group(2).startswith("tcp/127.0.0.1:")
        term.expect(r"--no-multicast --mission-end inf")
        term.expect(r"stlfleet stop --fleet \S+ --connect tcp/\S+ --no-multicast")
        term.expect(r"connected: fleet '([^']+)'.*live agents: 1, 2, 3", timeout=90)
        term.send("agent 2 go to shelf 4 now")
        term.expect(r"ack agent 2: accepted, took it")
        term.send("stop")
        t_stop = float(term.expect(r"STOP sent at t=([\d.]+) s").group(1))
        for _ in range(3):
            term.expect(r"agent \d halted by console")
        time.sleep(4.0)
        term.send("resume")
        t_resume = float(term.expect(r"resume sent at t=([\d.]+) s").group(1))
        for _ in range(3):
            term.expect(r"agent \d resumed after")
        time.sleep(2.0)
        fleet, endpoint = join.group(1), join.group(2)
        net = ["--fleet", fleet, "--connect", endpoint, "--no-multicast"]
        cli = [sys.executable, "-m", "stlfleet", "stop", *net]
        halt = subprocess.run(cli, cwd=REPO, env=env, capture_output=True, text=True, timeout=60)
        assert halt.returncode == 0, halt.stdout + halt.stderr[-2000:]
        assert len(re.findall(r"agent \d: halted from its step at t=", halt.stdout)) == 3
        go = subprocess.run(
            [*cli, "--resume"], cwd=REPO, env=env, capture_output=True, text=True, timeout=60
        )
        assert go.returncode == 0 and "agent 3: moving again" in go.stdout, go.stdout
        term.send("quit")
        term.expect("bye")
        term.expect(r"vineyard — (PASS|FAIL)")  # the final table, below the prompt
        term.wait_end(60)
    finally:
        if term.child.isalive():
            term.child.terminate(force=True)
    run_log = (out / "logs" / "run.log").read_text()
    assert "progress: step" in run_log and "run over: " in run_log  # progress, final table
    assert "duration = 86400.0" in (out / "scenario.toml").read_text()
    paths = read_paths(out)
    for body in ("agent1", "agent2", "agent3"):
        p = paths[body]
        assert moved(p, t_stop - 2.0, t_stop) > 0.02, body  # it was driving
        # still within one step (Δt = 0.1 s) of the stop reaching it, the margin for the clock
        # the console saw; not a millimetre until the resume
        assert moved(p, t_stop + 0.5, t_resume) < 1e-3, (body, t_stop, t_resume)
        assert moved(p, t_resume + 0.5, t_resume + 2.5) > 0.02, body  # and it went on
    events = (out / "events.jsonl").read_text()
    assert '"kind": "stop_sent"' in events and '"kind": "halted"' in events


def test_an_open_ended_copy_of_a_scenario_only_changes_its_duration(tmp_path: Path) -> None:
    from stlfleet.launcher.run import open_ended_scenario
    from stlfleet.planner.scenario import OPEN_ENDED_DURATION, load_scenario
    from stlfleet.scenarios import resolve

    src = resolve("vineyard")
    copy = load_scenario(open_ended_scenario(src, tmp_path))
    orig = load_scenario(src)
    assert copy.duration == OPEN_ENDED_DURATION and orig.duration == 170.0 and copy.open_ended
    assert copy.agents == orig.agents and copy.obstacles == orig.obstacles
    bad = tmp_path / "bad.toml"
    bad.write_text("[arena]\nsize = [1, 1]\n")
    with pytest.raises(ValueError, match="no \\[scenario\\] table"):
        open_ended_scenario(bad, tmp_path)
