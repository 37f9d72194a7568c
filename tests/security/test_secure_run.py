"""The vineyard as a distributed fleet under the secure profile (TLS, mutual authentication,
access control): a short `stlfleet run vineyard --secure DIR`, judged from its artefacts."""

from __future__ import annotations

import itertools
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from stlfleet.planner.scenario import load_scenario
from tests.support import REPO, read_paths, tasks_met_from_trajectories

pytestmark = [pytest.mark.network, pytest.mark.scenario]

VINEYARD = REPO / "scenarios" / "vineyard.toml"
STEPS = 310  # 31 s: every agent's first reach task (window [15, 30]) has closed


def _stlfleet(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "stlfleet", *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=600,
    )


def test_vineyard_passes_its_first_31_s_under_the_secure_profile(tmp_path: Path) -> None:
    certs, out = tmp_path / "certs", tmp_path / "run"
    r = _stlfleet("certs", str(certs), "--fleet", "vineyard", "--scenario", "vineyard")
    assert r.returncode == 0, r.stderr
    r = _stlfleet(
        "run", "vineyard", "--secure", str(certs), "--steps", str(STEPS), "--no-record",
        "-q", "--out", str(out),
    )  # fmt: skip
    # exit 1 is expected: the later tasks' windows lie beyond the 31 s run
    assert r.returncode in (0, 1), r.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["hard_violations"] == 0
    assert "failure" not in summary and "ended_early" not in summary, summary
    sc = load_scenario(VINEYARD)
    steps: dict[int, set[int]] = {a.id: set() for a in sc.agents}
    for line in (out / "telemetry.jsonl").read_text().splitlines():
        rec = json.loads(line)
        steps[rec["agent"]].add(rec["step"])
    # every agent planned to the end, the sim, gateway and agents all hearing each other (an
    # agent slow to start on a loaded machine may miss the first steps: not a security matter)
    seen = {a: (len(s), min(s, default=None), max(s, default=None)) for a, s in steps.items()}
    assert all(n >= 0.9 * STEPS and last == STEPS - 1 for n, _, last in seen.values()), seen
    end = STEPS * sc.dt
    missed = tasks_met_from_trajectories(out, sc.agents)
    tasks = json.loads((out / "tasks.json").read_text())["agents"]
    begun = [r for a in sc.agents for r in tasks[str(a.id)] if r["window"][0] < end]
    # scored on the trajectories: every task whose window had begun holds (poles, human,
    # the [15, 30] reach tasks); the ones missed have not started yet
    assert all(float(w.split("[")[1].split(",")[0]) >= end for _, w, _ in missed), missed
    assert sum(r["kind"] == "F" for r in begun) == len(sc.agents)
    paths = read_paths(out)
    for a, b in itertools.combinations([a.body for a in sc.agents], 2):
        n = min(len(paths[a]), len(paths[b]))
        d = np.linalg.norm(paths[a][:n, 1:] - paths[b][:n, 1:], axis=-1).min()
        assert d >= sc.agent_safe, (a, b, d)
    logs = "".join(p.read_text() for p in (out / "logs").glob("*.log"))
    assert "Traceback" not in logs
