"""``stlfleet run`` SIGKILLed halfway: its children stop with it (parent-death signal), and
the artefacts are a valid prefix of a run — whole lines, the summary and tasks of the last
checkpoint — on which ``stlfleet report`` works and says the run did not finish."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from stlfleet.runlog.read import read_events, read_telemetry, read_trajectories

ROOT = Path(__file__).resolve().parents[2]
VINEYARD = ROOT / "scenarios" / "vineyard.toml"
pytestmark = [pytest.mark.network, pytest.mark.scenario]


def fleet_processes(launcher_pid: int) -> list[int]:
    """Processes whose command line names the launcher's fleet (``stlfleet-run-<pid>-…``)."""
    tag = f"stlfleet-run-{launcher_pid}-".encode()
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if tag in (d / "cmdline").read_bytes():
                    out.append(int(d.name))
            except OSError:
                continue
    return out


def _described(pids: list[int]) -> list[str]:
    """Each process's id, state and command line, to tell which kind did not stop."""
    out = []
    for pid in pids:
        try:
            cmd = (Path("/proc") / str(pid) / "cmdline").read_bytes().replace(b"\0", b" ")
            state = (Path("/proc") / str(pid) / "status").read_text().split("State:")[1]
            out.append(f"{pid} ({state.split()[0]}): {cmd.decode(errors='replace')[:200]}")
        except (OSError, IndexError):
            out.append(f"{pid} (gone)")
    return out


def test_a_killed_run_leaves_a_valid_prefix_that_report_reads(tmp_path: Path) -> None:
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "stlfleet", "run", str(VINEYARD), "--out", str(out), "-q"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:  # until a checkpoint of at least 10 s is written
            try:
                s = json.loads((out / "summary.json").read_text())
                if s.get("checkpoint") and s["duration"] >= 10.0:
                    break
            except (OSError, ValueError):
                pass
            time.sleep(0.2)
        else:
            pytest.fail("no checkpoint within 120 s")
        time.sleep(1.0)  # halfway through the next checkpoint interval
        assert fleet_processes(proc.pid), "the fleet is not running"
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        killed = time.monotonic()
        while fleet_processes(proc.pid) and time.monotonic() - killed < 10:
            time.sleep(0.1)
        left = fleet_processes(proc.pid)
        stopped_in = time.monotonic() - killed
    finally:
        if proc.poll() is None:
            proc.kill()
    assert not left, f"processes outlived the killed launcher by 10 s: {_described(left)}"
    # every stream is whole lines, read strictly
    events = read_events(out / "events.jsonl")
    telemetry = read_telemetry(out / "telemetry.jsonl")
    paths = read_trajectories(out / "trajectories.csv")
    summary = json.loads((out / "summary.json").read_text())
    assert summary["checkpoint"] is True and summary["duration"] >= 10.0
    assert telemetry and events and paths["agent1"][-1, 0] >= summary["duration"]
    r = subprocess.run(
        [sys.executable, "-m", "stlfleet", "report", str(out)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    md = (out / "report" / "report.md").read_text()
    assert "did not finish" in md, md[:2000]
    print(f"children gone {stopped_in:.2f} s after the kill; prefix {paths['agent1'][-1, 0]} s")
