"""The fleet with every agent on its own host: Linux network namespaces joined by veth pairs to a
bridge, created and removed by the test, explicit endpoints, no multicast."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
VINEYARD = ROOT / "scenarios" / "vineyard.toml"
pytestmark = [pytest.mark.network, pytest.mark.scenario]

SUBNET = "10.213.7"


def sh(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(list(args), capture_output=True, text=True, check=True)


def can_make_namespaces() -> str | None:
    if shutil.which("ip") is None:
        return "the ip tool (iproute2) is not installed"
    if os.geteuid() != 0:
        return "creating network namespaces needs root"
    probe = f"stlfprobe{os.getpid()}"
    r = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True)
    if r.returncode != 0:
        return f"ip netns add failed: {r.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True)
    return None


@pytest.fixture()
def hosts():
    why = can_make_namespaces()
    if why:
        pytest.skip(f"network namespaces unavailable: {why}")
    tag = f"{os.getpid() % 100000}"
    hub = f"stlf{tag}hub"
    agents = {i: f"stlf{tag}a{i}" for i in (1, 2, 3)}
    made: list[str] = []
    try:
        for ns in (hub, *agents.values()):
            sh("ip", "netns", "add", ns)
            made.append(ns)
            sh("ip", "-n", ns, "link", "set", "lo", "up")
        sh("ip", "-n", hub, "link", "add", "br0", "type", "bridge")
        sh("ip", "-n", hub, "addr", "add", f"{SUBNET}.1/24", "dev", "br0")
        sh("ip", "-n", hub, "link", "set", "br0", "up")
        for i, ns in agents.items():
            host_end, agent_end = f"sv{tag}h{i}", f"sv{tag}a{i}"
            sh("ip", "link", "add", host_end, "type", "veth", "peer", "name", agent_end)
            sh("ip", "link", "set", host_end, "netns", hub)
            sh("ip", "link", "set", agent_end, "netns", ns)
            sh("ip", "-n", hub, "link", "set", host_end, "master", "br0")
            sh("ip", "-n", hub, "link", "set", host_end, "up")
            sh("ip", "-n", ns, "addr", "add", f"{SUBNET}.{10 + i}/24", "dev", agent_end)
            sh("ip", "-n", ns, "link", "set", agent_end, "up")
        yield hub, agents
    finally:
        for ns in made:
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)


def test_agents_on_separate_hosts_complete_the_first_tasks(hosts, tmp_path: Path) -> None:
    hub, agents = hosts
    places = []
    for i, ns in agents.items():
        places += ["--place", f"agent{i}={ns}:{SUBNET}.{10 + i}"]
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
