"""``stlfleet run`` stopped by a signal: every process it started is stopped and the artefacts of
what ran are written, as at the end of a mission."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
pytestmark = [pytest.mark.network]


def _gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False


@pytest.mark.timeout(120)
def test_sigterm_stops_the_fleet_and_writes_the_artefacts(tmp_path: Path) -> None:
    out = tmp_path / "run"
    argv = ["run", "scenarios/vineyard.toml", "--out", str(out), "--steps", "3000", "--no-record"]
    launcher_log = tmp_path / "launcher.log"
    with open(launcher_log, "wb") as log:
        proc = subprocess.Popen(
            [sys.executable, "-m", "stlfleet", *argv, "-q"],
            cwd=ROOT,
            stdout=subprocess.DEVNULL,
            stderr=log,
        )
    sim_log = out / "logs" / "sim.log"
    deadline = time.monotonic() + 90.0
    while "every agent is live" not in (sim_log.read_text() if sim_log.exists() else ""):
        assert proc.poll() is None and time.monotonic() < deadline, "the fleet did not start"
        time.sleep(0.2)
    time.sleep(1.0)  # a few steps
    proc.send_signal(signal.SIGTERM)
    proc.wait(timeout=60)
    stderr = launcher_log.read_text(errors="replace")
    assert proc.returncode == 1, stderr  # cut short: the later tasks are missed
    assert "run: SIGTERM received, stopping" in stderr
    pids = [int(p) for p in re.findall(r"started \w+ \(pid (\d+)\)", stderr)]
    assert len(pids) == 6, stderr  # three agents, gateway, console, sim
    assert all(_gone(pid) for pid in pids)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["pass"] is False and set(summary["agents"]) == {"1", "2", "3"}
    assert (out / "trajectories.csv").read_text().count("\n") > 4
