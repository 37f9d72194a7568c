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


def _start(tmp_path: Path) -> tuple[subprocess.Popen[bytes], Path, Path]:
    """``stlfleet run`` of a long vineyard mission, once every agent is live and a few steps ran:
    the launcher, its stderr log and the run directory."""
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
    return proc, launcher_log, out


def _children(stderr: str) -> list[int]:
    pids = [int(p) for p in re.findall(r"started \w+ \(pid (\d+)\)", stderr)]
    assert len(pids) == 6, stderr  # three agents, gateway, console, sim
    return pids


@pytest.mark.timeout(120)
@pytest.mark.parametrize(
    "sig", [signal.SIGTERM, signal.SIGINT, signal.SIGHUP], ids=lambda s: s.name
)
def test_a_stop_signal_stops_the_fleet_and_writes_the_artefacts(
    tmp_path: Path, sig: signal.Signals
) -> None:
    proc, launcher_log, out = _start(tmp_path)
    proc.send_signal(sig)
    proc.wait(timeout=60)
    stderr = launcher_log.read_text(errors="replace")
    assert proc.returncode == 1, stderr  # cut short: the later tasks are missed
    assert f"run: {sig.name} received, stopping" in stderr
    assert all(_gone(pid) for pid in _children(stderr))
    summary = json.loads((out / "summary.json").read_text())
    assert summary["pass"] is False and set(summary["agents"]) == {"1", "2", "3"}
    assert (out / "trajectories.csv").read_text().count("\n") > 4


@pytest.mark.timeout(120)
def test_a_killed_launcher_leaves_no_process_behind(tmp_path: Path) -> None:
    """SIGKILL reaches no handler: the children stop by themselves (the kernel's parent-death
    signal), each through its own clean SIGTERM path."""
    proc, launcher_log, out = _start(tmp_path)
    pids = _children(launcher_log.read_text(errors="replace"))
    proc.kill()
    proc.wait(timeout=10)
    deadline = time.monotonic() + 20.0
    while not all(_gone(pid) for pid in pids) and time.monotonic() < deadline:
        time.sleep(0.2)
    left = [pid for pid in pids if not _gone(pid)]
    for pid in left:  # do not leave them to the next test
        os.kill(pid, signal.SIGKILL)
    assert left == [], f"still running 20 s after the launcher was killed: {left}"
    for name in ("agent1", "sim", "gateway"):
        text = (out / "logs" / f"{name}.log").read_text(errors="replace")
        assert "SIGTERM received, stopping" in text, (name, text[-2000:])
