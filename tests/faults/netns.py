"""Hosts for the multi-host and fault tests: Linux network namespaces joined by veth pairs to a
bridge in a hub namespace, created and removed by the test."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[2]

SUBNET = "10.213.9"


def sh(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(list(args), capture_output=True, text=True, check=True)


def why_no_namespaces() -> str | None:
    """None if this process can create network namespaces, else why not."""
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


@dataclass(frozen=True)
class Hosts:
    """The hub namespace (sim, gateway, console, launcher) at ``SUBNET.1`` and one namespace per
    agent at ``SUBNET.(10 + i)``; ``links[i]`` is the hub end of agent i's veth pair."""

    hub: str
    agents: dict[int, str]
    links: dict[int, str]

    def ip(self, i: int) -> str:
        return f"{SUBNET}.{10 + i}"

    def places(self) -> list[str]:
        """``stlfleet run --place`` options putting each agent on its own host."""
        out: list[str] = []
        for i, ns in self.agents.items():
            out += ["--place", f"agent{i}={ns}:{self.ip(i)}"]
        return out


@contextmanager
def hosts(ids: tuple[int, ...] = (1, 2, 3)) -> Iterator[Hosts]:
    tag = f"{os.getpid() % 100000}"
    hub = f"stlf{tag}fh"
    agents = {i: f"stlf{tag}f{i}" for i in ids}
    links = {i: f"fv{tag}h{i}" for i in ids}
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
            host_end, agent_end = links[i], f"fv{tag}a{i}"
            sh("ip", "link", "add", host_end, "type", "veth", "peer", "name", agent_end)
            sh("ip", "link", "set", host_end, "netns", hub)
            sh("ip", "link", "set", agent_end, "netns", ns)
            sh("ip", "-n", hub, "link", "set", host_end, "master", "br0")
            sh("ip", "-n", hub, "link", "set", host_end, "up")
            sh("ip", "-n", ns, "addr", "add", f"{SUBNET}.{10 + i}/24", "dev", agent_end)
            sh("ip", "-n", ns, "link", "set", agent_end, "up")
        yield Hosts(hub, agents, links)
    finally:
        for ns in made:
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)


def run_in_hub(h: Hosts, module: str, args: list[str], out: Path) -> dict[str, Any]:
    """``python -m MODULE ARGS`` in the hub namespace, with the launcher on the hub's address and
    every agent placed on its own host; the run's ``out/summary.json``, which must not report a
    failure."""
    r = subprocess.run(
        [
            *("ip", "netns", "exec", h.hub, sys.executable, "-m", module, *args),
            *("--hub-ip", f"{SUBNET}.1", *h.places()),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert "failure" not in summary, summary.get("failure")
    return summary
