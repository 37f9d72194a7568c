"""The stlfleet command line, run as a user runs it: a real subprocess."""

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def stlfleet(*args: str, cwd: Path = ROOT) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "stlfleet", *args],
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


def _vineyard_with(tmp_path: Path, old: str, new: str) -> Path:
    text = (ROOT / "scenarios" / "vineyard.toml").read_text()
    assert text.count(old) == 1
    path = tmp_path / "unsafe.toml"
    path.write_text(text.replace(old, new))
    return path


def test_check_refuses_a_robot_on_a_pole(tmp_path: Path) -> None:
    path = _vineyard_with(tmp_path, "start = [0.5, 2.3, 0.0]", "start = [1.5, 0.9, 0.0]")
    r = stlfleet("check", str(path))
    assert r.returncode == 2
    assert "agents[0].start" in r.stderr and "pole" in r.stderr
    assert "0.000 m" in r.stderr and r.stdout == ""


def test_simulate_refuses_a_shelf_inside_a_poles_clearance(tmp_path: Path) -> None:
    # shelf 5 moved onto the first vine row, between poles 1-3
    path = _vineyard_with(tmp_path, "center = [1.9, 1.6]", "center = [1.9, 0.95]")
    r = stlfleet("simulate", str(path), "--out", str(tmp_path / "run"), "--steps", "5", "-q")
    assert r.returncode == 2
    assert "places[4].center" in r.stderr
    assert not (tmp_path / "run").exists()


def test_process_commands_refuse_a_bad_scenario_or_transport_flag_before_starting(
    tmp_path: Path,
) -> None:
    missing = str(tmp_path / "missing.toml")
    for command in (["gateway"], ["sim"], ["view", "--save", str(tmp_path / "x.rrd")]):
        r = stlfleet(*command, "--scenario", missing)
        assert r.returncode == 2, (command, r.stderr)
        assert "Invalid value for '--scenario'" in r.stderr and "cannot read" in r.stderr, (
            command,
            r.stderr,
        )
    # the gateway takes the shared transport flags, --lease-ms among them, checked alike
    r = stlfleet("gateway", "--scenario", "scenarios/vineyard.toml", "--lease-ms", "5")
    assert r.returncode == 2, r.stderr
    assert "network option error" in r.stderr and "lease_ms" in r.stderr
    r = stlfleet("console", "-s", "scenarios/vineyard.toml", "--stdin", "--ack-timeout", "0")
    assert r.returncode == 2, r.stderr
    assert "console error" in r.stderr and "ack_timeout" in r.stderr


def test_simulate_centralized_a_few_steps(tmp_path: Path) -> None:
    r = stlfleet(
        "simulate",
        "scenarios/vineyard.toml",
        "--out",
        str(tmp_path),
        "--steps",
        "15",
        "-q",
        "--planner",
        "centralized",
    )
    assert r.returncode == 1, r.stderr  # cut short: the later tasks are missed
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert set(summary["agents"]) == {"1", "2", "3"}
    assert set(summary["centralized"]["solve_ms"]) == {"p50", "p90", "p99", "max"}
    assert summary["centralized"]["solve_ms"]["p50"] > 0
    tele = [json.loads(line) for line in (tmp_path / "telemetry.jsonl").read_text().splitlines()]
    assert {t["agent"] for t in tele} == {1, 2, 3} and len(tele) == 3 * 15
    # every agent's step reports the one joint solve of that step
    for k in range(15):
        assert len({t["solve_ms"] for t in tele if t["step"] == k}) == 1
    bad = stlfleet("simulate", "scenarios/vineyard.toml", "--planner", "nope", "-q")
    assert bad.returncode != 0 and "--planner" in bad.stderr + bad.stdout


def test_live_mission_flags_are_refused_before_anything_starts(tmp_path: Path) -> None:
    r = stlfleet("run", "vineyard", "--open-ended", "--out", str(tmp_path))  # not --realtime
    assert r.returncode == 2 and "open-ended mission needs --realtime" in r.stderr
    r = stlfleet("run", "vineyard", "--fleet", "a/*", "--out", str(tmp_path))
    assert r.returncode == 2 and "no wildcards" in r.stderr
    r = subprocess.run(  # stdin is no terminal
        [sys.executable, "-m", "stlfleet", "run", "vineyard", "--console", "--out", str(tmp_path)],
        cwd=ROOT,
        stdin=subprocess.DEVNULL,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2 and "--console needs a terminal" in r.stderr
    r = stlfleet("clock", "-s", "vineyard", "--steps", "3", "--open-ended")
    assert r.returncode == 2 and "at most one of --steps" in r.stderr
    assert not (tmp_path / "logs").exists()


def test_a_scenario_without_duration_runs_only_open_ended_in_real_time(tmp_path: Path) -> None:
    text = (ROOT / "scenarios" / "vineyard.toml").read_text()
    src = tmp_path / "site.toml"
    src.write_text("\n".join(ln for ln in text.splitlines() if not ln.startswith("duration")))
    r = stlfleet("check", str(src))
    assert r.returncode == 0, r.stdout + r.stderr
    r = stlfleet("simulate", str(src), "--out", str(tmp_path / "s"))
    assert r.returncode == 2 and "has no duration" in r.stderr and "--steps" in r.stderr
    r = stlfleet("run", str(src), "--out", str(tmp_path / "r"))
    assert r.returncode == 2 and "needs --realtime" in r.stderr and "has no duration" in r.stderr
