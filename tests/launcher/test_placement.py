"""Where the launcher puts a process and which links it gives it: an agent is a Zenoh client
of the launcher, or, placed ``via`` an endpoint (a relay in front of the launcher), of that one;
the other processes are peers."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from stlfleet.launcher.run import Placement, plan_children, startup_wait
from stlfleet.planner.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[2]
VINEYARD = ROOT / "scenarios" / "vineyard.toml"


def test_an_agent_placed_via_a_relay_dials_only_the_relay_as_a_client(tmp_path: Path) -> None:
    sc = load_scenario(VINEYARD)
    where = {"agent1": Placement("ns1", "10.0.0.11", via="tcp/10.0.0.1:9000")}
    kids = {
        k.name: k.argv
        for k in plan_children(VINEYARD, sc, tmp_path, "fl", ("10.0.0.1", 7447), True, 10, where)
    }
    a1 = kids["agent1"]
    assert a1[:4] == ["ip", "netns", "exec", "ns1"]
    assert a1[a1.index("--connect") + 1] == "tcp/10.0.0.1:9000" and a1.count("--connect") == 1
    assert a1[a1.index("--zenoh-mode") + 1] == "client" and "--listen" not in a1
    a2 = kids["agent2"]  # the other agent: a client of the launcher
    assert a2[a2.index("--connect") + 1] == "tcp/10.0.0.1:7447" and a2.count("--connect") == 1
    assert a2[a2.index("--zenoh-mode") + 1] == "client" and "--listen" not in a2
    for name in ("sim", "gateway", "console"):  # the others: peers of the launcher
        argv = kids[name]
        assert argv[argv.index("--connect") + 1] == "tcp/10.0.0.1:7447", name
        assert "--listen" in argv and "--zenoh-mode" not in argv, name


def test_only_an_agent_can_be_placed_via_an_endpoint(tmp_path: Path) -> None:
    sc = load_scenario(VINEYARD)
    where = {"gateway": Placement(via="tcp/127.0.0.1:9000")}
    with pytest.raises(ValueError, match="placement of gateway: only an agent"):
        plan_children(VINEYARD, sc, tmp_path, "fl", ("127.0.0.1", 7447), True, 10, where)


def test_the_agent_refuses_an_unknown_zenoh_mode() -> None:
    r = subprocess.run(
        [
            *(sys.executable, "-m", "stlfleet", "agent", "--id", "1"),
            *("--scenario", str(VINEYARD), "--zenoh-mode", "hub"),
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    err = " ".join(r.stderr.split())
    assert r.returncode == 2, err
    assert "network option error" in err and "mode must be one of peer, client, router" in err


def test_free_ports_are_never_handed_out_twice() -> None:
    from stlfleet.launcher.run import free_port

    ports = [free_port() for _ in range(300)]
    assert len(set(ports)) == len(ports)


def test_the_simulator_waits_for_agents_as_long_as_a_fleet_needs_to_get_ready(
    tmp_path: Path,
) -> None:
    """Every agent builds its NMPC instances before it joins, all at once on the same cores: the
    start-up wait grows with the fleet, and the simulator waits that long for the agents."""
    sc = load_scenario(VINEYARD)
    assert startup_wait(3) == 75.0 and startup_wait(16) == 140.0
    kids = plan_children(
        VINEYARD, sc, tmp_path, "fl", ("127.0.0.1", 7447), True, 10, wait_agents=70
    )
    sim = next(k.argv for k in kids if k.name == "sim")
    assert sim[sim.index("--wait-agents") + 1] == "70"
