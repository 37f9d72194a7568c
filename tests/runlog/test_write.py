"""RunRecorder: the per-agent step counts of summary.json and the run's verdict, read back from
the files it writes."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest

from stlfleet.planner.scenario import Scenario, load_scenario
from stlfleet.protocol.events import Stopped, from_record, to_record
from stlfleet.protocol.messages import Telemetry
from stlfleet.runlog.summary import AgentSummary
from stlfleet.runlog.write import RunRecorder
from tests.protocol.test_events import SAMPLES

ROOT = Path(__file__).resolve().parents[2]
STEPS = 10
VIOLATION = "agent2 at 0.386 m (d_safe 0.4)"


@pytest.fixture(scope="module")
def scenario() -> Scenario:
    return load_scenario(ROOT / "scenarios" / "vineyard.toml")


def step(agent: int, k: int, **kw: object) -> Telemetry:
    base: dict[str, object] = dict(
        agent=agent,
        step=k,
        t=0.1 * k,
        status="ok",
        solve_ms=5.0,
        iterations=8,
        eps_h=0.0,
        eps_s=0.0,
        priority=agent,
        m=10.0 * agent,
        cbf={"obstacle:pole 1": 0.3},
        b_hard=0.3,
    )
    base.update(kw)
    return Telemetry(**base)  # type: ignore[arg-type]


def record(
    scenario: Scenario, out: Path, special: dict[tuple[int, int], dict[str, object]]
) -> dict:
    """STEPS steps of every agent standing at its start (clear of the poles, each other and the
    human); ``special[(agent, k)]`` overrides fields of that step's telemetry. Returns the
    summary as written to ``summary.json``."""
    rec = RunRecorder(out)
    hx, hy = scenario.human.position(0.0)
    for k in range(STEPS):
        t = 0.1 * k
        for a in scenario.agents:
            rec.sample(t, a.body, *a.start)
        rec.sample(t, scenario.human.body, float(hx), float(hy), 0.0)
        for a in scenario.agents:
            rec.telemetry(step(a.id, k, **special.get((a.id, k), {})))
    returned = rec.finish(scenario, {})
    written = json.loads((out / "summary.json").read_text())
    assert written["pass"] == returned["pass"]
    return written


def test_an_honest_run_passes_with_zero_counts(scenario: Scenario, tmp_path: Path) -> None:
    summary = record(scenario, tmp_path, {})
    assert summary["pass"] is True
    assert summary["hard_violations"] == 0
    for a in summary["agents"].values():
        for key in (
            "hard_violations",
            "hard_slack_steps",
            "filtered_steps",
            "brake_steps",
            "yield_steps",
            "solver_failures",
            "fallbacks",
        ):
            assert a[key] == 0, key


def test_a_hard_violation_is_counted_and_fails_the_run(scenario: Scenario, tmp_path: Path) -> None:
    special: dict[tuple[int, int], dict[str, object]] = {
        (1, 3): {"status": "hard_violation", "violation": VIOLATION, "b_hard": -0.014},
        (1, 4): {"status": "hard_violation", "violation": VIOLATION, "safety": "brake"},
        (1, 5): {"status": "hard_slack", "eps_h": 0.02, "safety": "filtered"},
        (1, 6): {"safety": "filtered", "yielding": 2},
        (1, 7): {"yielding": 2},
        (2, 2): {"status": "fallback:shifted", "fallback": "fallback:shifted"},
        (3, 8): {"safety": "brake"},
    }
    summary = record(scenario, tmp_path, special)
    assert summary["pass"] is False  # nothing else failed: every distance is kept, no tasks
    assert summary["hard_violations"] == 2
    a1, a2, a3 = (summary["agents"][str(i)] for i in (1, 2, 3))
    assert (a1["hard_violations"], a1["hard_slack_steps"]) == (2, 1)
    assert (a1["filtered_steps"], a1["brake_steps"], a1["yield_steps"]) == (2, 1, 2)
    assert a1["min_hard_cbf"] == pytest.approx(-0.014)
    # the NMPC failures are the fallback steps only, not the violations or slacks
    assert (a1["solver_failures"], a1["fallbacks"]) == (0, 0)
    assert (a2["solver_failures"], a2["fallbacks"], a2["hard_violations"]) == (1, 1, 0)
    assert (a3["brake_steps"], a3["hard_violations"]) == (1, 0)
    # the distances did not fail the run
    assert a1["min_agent_distance"] >= scenario.agent_safe
    # and telemetry.jsonl keeps the reason, the safety layer and the yielding of every step
    rows = [json.loads(x) for x in (tmp_path / "telemetry.jsonl").read_text().splitlines()]
    assert len(rows) == 3 * STEPS
    bad = [r for r in rows if r["status"] == "hard_violation"]
    assert [(r["agent"], r["step"], r["violation"]) for r in bad] == [
        (1, 3, VIOLATION),
        (1, 4, VIOLATION),
    ]
    assert [r["safety"] for r in bad] == ["", "brake"]
    assert sum(r["yielding"] == 2 for r in rows) == 2


def test_the_exchange_of_each_agent_is_summed_up(scenario: Scenario, tmp_path: Path) -> None:
    """exchange_ms percentiles, and the steps planned with an M-value or a plan missing (a
    halted step plans nothing and is not counted); a summary read back keeps both, and one
    written before them reads with the count unknown."""
    special: dict[tuple[int, int], dict[str, object]] = {
        (2, k): {"exchange_ms": 40.0 + k, "late_mvalues": 1 if k < 3 else 0} for k in range(STEPS)
    }
    special[(2, 7)] = {"exchange_ms": 47.0, "late_plans": 2}
    special[(1, 5)] = {"status": "halted", "late_mvalues": 1}  # a fleet stop: nothing planned
    summary = record(scenario, tmp_path, special)
    a1, a2 = summary["agents"]["1"], summary["agents"]["2"]
    assert (a1["late_exchanges"], a2["late_exchanges"]) == (0, 4)
    assert a1["exchange_ms"]["max"] == 0.0
    assert a2["exchange_ms"]["p50"] == pytest.approx(44.5)
    assert a2["exchange_ms"]["max"] == pytest.approx(49.0)
    back = AgentSummary.from_json(a2, "summary.json", "agents.2")
    assert back.late_exchanges == 4 and back.exchange_ms.max == pytest.approx(49.0)
    old = {k: v for k, v in a2.items() if k not in ("late_exchanges", "exchange_ms")}
    assert AgentSummary.from_json(old, "summary.json", "agents.2").late_exchanges is None


def test_events_are_written_as_their_records(scenario: Scenario, tmp_path: Path) -> None:
    rec = RunRecorder(tmp_path)
    written = [event for event, _text in SAMPLES.values()]
    written.append(replace(SAMPLES[Stopped][0], wall=1.7e9))
    for event in written:
        rec.event(event)
    for t in (0.0, 0.1):
        for a in scenario.agents:
            rec.sample(t, a.body, *a.start)
    rec.finish(scenario, {})
    lines = (tmp_path / "events.jsonl").read_text().splitlines()
    assert [json.loads(x) for x in lines] == [to_record(e) for e in written]
    assert [from_record(json.loads(x), f"line {i}") for i, x in enumerate(lines)] == written


def test_a_centralized_run_adds_the_joint_solve_block(scenario: Scenario, tmp_path: Path) -> None:
    from stlfleet.runlog.summary import RunSummary

    plain = record(scenario, tmp_path / "plain", {})
    assert "centralized" not in plain  # a distributed run's summary is as before
    rec = RunRecorder(tmp_path / "joint")
    for k in range(STEPS):
        for a in scenario.agents:
            rec.sample(0.1 * k, a.body, *a.start)
        rec.joint_solve(10.0 + k)
    summary = rec.finish(scenario, {})
    assert set(summary["centralized"]) == {"solve_ms"}
    ms = summary["centralized"]["solve_ms"]
    assert set(ms) == {"p50", "p90", "p99", "max"}
    assert ms["max"] == 19.0 and ms["p50"] == pytest.approx(14.5)
    written = json.loads((tmp_path / "joint" / "summary.json").read_text())
    back = RunSummary.from_json(written)
    assert back.centralized is not None and back.centralized.max == 19.0
    assert RunSummary.from_json(plain).centralized is None
    assert back.to_json()["centralized"] == written["centralized"]


def test_a_checkpoint_file_is_replaced_whole(tmp_path):
    """``write_atomic`` writes beside the file and renames: the old content stays whole until
    the new one is complete, and no temporary file is left behind."""
    from stlfleet.runlog.write import write_atomic

    target = tmp_path / "summary.json"
    write_atomic(target, b'{"a": 1}')
    write_atomic(target, b'{"a": 2}')
    assert target.read_bytes() == b'{"a": 2}'
    assert [p.name for p in tmp_path.iterdir()] == ["summary.json"]
