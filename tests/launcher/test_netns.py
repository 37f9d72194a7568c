"""The fleet with every agent on its own host: Linux network namespaces joined by veth pairs to a
bridge, created and removed by the test, explicit endpoints, no multicast."""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.faults.netns import SUBNET, Hosts, why_no_namespaces
from tests.faults.netns import hosts as make_hosts

ROOT = Path(__file__).resolve().parents[2]
VINEYARD = ROOT / "scenarios" / "vineyard.toml"
pytestmark = [pytest.mark.network, pytest.mark.scenario]


@pytest.fixture()
def hosts() -> Iterator[Hosts]:
    why = why_no_namespaces()
    if why:
        pytest.skip(f"network namespaces unavailable: {why}")
    with make_hosts() as h:
        yield h


def test_agents_on_separate_hosts_complete_the_first_tasks(hosts: Hosts, tmp_path: Path) -> None:
    hub, agents, places = hosts.hub, hosts.agents, hosts.places()
    r = subprocess.run(
        [
            "ip",
            "netns",
            "exec",
            hub,
            sys.executable,
            "-m",
            "stlfleet",
            "run",
            str(VINEYARD),
            "--out",
            str(tmp_path),
            "--steps",
            "320",
            "--hub-ip",
            f"{SUBNET}.1",
            "-q",
            *places,
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert "failure" not in summary, (summary.get("failure"), r.stderr[-2000:])
    for i in agents:  # each agent process ran the whole mission from its own namespace
        log = (tmp_path / "logs" / f"agent{i}.log").read_text()
        assert "mission over after 320 steps" in log, log[-1500:]
    tasks = json.loads((tmp_path / "tasks.json").read_text())["agents"]
    for a in ("1", "2", "3"):
        first = [t for t in tasks[a] if t["window"] == [15.0, 30.0]]
        assert first and all(t["satisfied"] for t in first), (a, first)
    for a in summary["agents"].values():
        assert a["min_obstacle_distance"] >= 0.4
        assert a["min_agent_distance"] >= 0.4
        assert a["min_human_distance"] >= 0.35
