"""The stlfleet command line, run as a user runs it: a real subprocess."""

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def stlfleet(*args: str, cwd: Path = ROOT) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "stlfleet_cli", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_help_lists_subcommands() -> None:
    r = stlfleet("--help")
    assert r.returncode == 0
    assert "simulate" in r.stdout and "check" in r.stdout


def test_simulate_a_few_steps_writes_artefacts(tmp_path: Path) -> None:
    r = stlfleet(
        "simulate", "scenarios/vineyard.toml", "--out", str(tmp_path), "--steps", "15", "-q"
    )
    # the run is cut short, so the later tasks are missed and the run does not pass
    assert r.returncode == 1, r.stderr
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert set(summary["agents"]) == {"1", "2", "3"}
    assert summary["duration"] == 1.5
    lines = (tmp_path / "trajectories.csv").read_text().splitlines()
    assert lines[0] == "t,body,x,y,theta" and len(lines) == 1 + 16 * 4


def test_bad_scenario_names_the_field(tmp_path: Path) -> None:
    bad = (
        (ROOT / "scenarios" / "vineyard.toml")
        .read_text()
        .replace('place = "shelf 8"', 'place = "shelf 13"')
    )
    path = tmp_path / "bad.toml"
    path.write_text(bad)
    r = stlfleet("check", str(path))
    assert r.returncode == 2
    assert "agents[2].tasks[0].place" in r.stderr and "shelf 13" in r.stderr
