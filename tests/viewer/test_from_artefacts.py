"""Replaying a run's artefacts (trajectories.csv, telemetry.jsonl, events.jsonl, tasks.json)
into an .rrd through the same FleetLogger as the live viewer."""

from __future__ import annotations

import collections
import json
from pathlib import Path

import pytest
import rerun as rr
from rerun.chunk import RrdReader

from stlfleet.planner.evaluation import task_record
from stlfleet.planner.scenario import ScenarioError, load_scenario
from stlfleet.planner.stl import Predicate, Task
from stlfleet.runlog.read import read_events
from stlfleet.viewer import rrd_from_artefacts
from stlfleet.viewer.from_artefacts import read_task_lists

ROOT = Path(__file__).resolve().parents[2]
VINEYARD = ROOT / "scenarios" / "vineyard.toml"
STEPS = 30
FOLLOW = "one agent follow me later"


def write_run(run: Path) -> None:
    """A small run directory in the format of runlog.write; tasks.json without uids (as runs
    recorded before uids were kept) so the replay has to restore them."""
    sc = load_scenario(VINEYARD)
    run.mkdir(parents=True, exist_ok=True)
    with (run / "trajectories.csv").open("w") as f:
        f.write("t,body,x,y,theta\n")
        for k in range(STEPS):
            t = 0.1 * k
            for a in sc.agents:
                f.write(f"{t:.3f},{a.body},{a.start[0] + 0.01 * k:.5f},{a.start[1]:.5f},0.0\n")
            f.write(f"{t:.3f},human,3.5,4.4,0.0\n")
    uids = {
        1: ["obstacle:pole 1", "human:avoid", "a1:s0"],
        2: ["obstacle:pole 1", "human:avoid", "a2:s0", "script-2:s:0", "script-2:s:1"],
        3: ["obstacle:pole 1", "a3:s0"],
    }
    with (run / "telemetry.jsonl").open("w") as f:
        for k in range(STEPS):
            for aid, names in uids.items():
                cbf = {u: 1.0 - 0.01 * k for u in names}
                row = {
                    "agent": aid,
                    "step": k,
                    "t": 0.1 * k,
                    "status": "ok",
                    "solve_ms": 7.5,
                    "iterations": 9,
                    "eps_h": 1e-8,
                    "eps_s": None if k == 3 else 1e-3,
                    "priority": aid,
                    "m": 100.0 * aid,
                    "cbf": cbf,
                    "fallback": "",
                    "b_hard": "inf" if k == 4 else 0.5,
                    "step_ms": 15.0,
                    "exchange_ms": 3.0,
                }
                f.write(json.dumps(row) + "\n")
        f.write("this line is not JSON\n")
    events = [
        {"agent": 1, "kind": "priority", "order": [1, 2, 3], "m": {"1": 1.0}, "t": 0.0},
        {
            "command_id": "script-2",
            "human": [3.2, 4.0],
            "kind": "command_sent",
            "t": 1.0,
            "text": FOLLOW,
        },
        {
            "agent": 2,
            "command_id": "script-2",
            "kind": "allocation",
            "t": 1.0,
            "text": FOLLOW,
            "winners": [2],
            "bids": {"1": 1806.5, "2": 1419.0, "3": 1741.6},
            "missing": [],
            "terms": {"2": {"m22": 29.0, "total_time": 90.0}},
        },
        {
            "accepted": True,
            "agent": 2,
            "bids": {"1": 1806.5, "2": 1419.0},
            "command_id": "script-2",
            "kind": "ack",
            "reason": "",
            "t": 1.0,
            "tasks": ["F[75,90] reach human"],
            "took": True,
        },
        {
            "agent": 3,
            "kind": "fallback",
            "solver_status": "Maximum_Iterations_Exceeded",
            "status": "fallback:shifted",
            "t": 2.0,
        },
    ]
    (run / "events.jsonl").write_text("".join(json.dumps(e) + "\n" for e in events))
    end = sc.duration
    tasks = {}
    for a in sc.agents:
        ts = list(sc.obstacle_tasks(end) + sc.human_task(end) + a.tasks)
        if a.id == 2:
            ts += [
                Task(
                    "F", Predicate("reach", (3.2, 4.0), 0.6), 75, 90, origin=FOLLOW, label="human"
                ),
                Task(
                    "G", Predicate("avoid", (3.2, 4.0), 0.35), 75, 90, origin=FOLLOW, label="human"
                ),
            ]
        recs = [task_record(t, 0.1, True) for t in ts]
        for r in recs:
            r.pop("uid")
        tasks[str(a.id)] = recs
    (run / "tasks.json").write_text(json.dumps({"agents": tasks}))


def test_uids_are_restored(tmp_path: Path) -> None:
    write_run(tmp_path / "run")
    events = read_events(tmp_path / "run" / "events.jsonl")
    lists = read_task_lists(tmp_path / "run", load_scenario(VINEYARD), events)
    uids = {aid: [r.uid for r in recs] for aid, recs in lists.items()}
    assert uids[1][:10] == [f"obstacle:pole {i}" for i in range(1, 10)] + ["human:avoid"]
    assert uids[1][10:] == ["a1:s0", "a1:s1", "a1:s2", "a1:s3"]
    assert uids[2][-2:] == ["script-2:s:0", "script-2:s:1"]


def test_replay_has_the_live_layout(tmp_path: Path) -> None:
    run = tmp_path / "run"
    write_run(run)
    out = tmp_path / "replay.rrd"
    info = rrd_from_artefacts(run, VINEYARD, out)
    assert info["counts"]["Pose"] == 4 * STEPS
    assert info["counts"]["Telemetry"] == 3 * STEPS
    assert info["counts"]["TaskList"] == 3
    assert info["drops"] == {}
    rows: collections.Counter = collections.Counter()
    static: set[str] = set()
    timelines: dict[str, set[str]] = {}
    texts: list[str] = []
    for ch in RrdReader(str(out)).stream():
        if ch.is_static:
            static.add(ch.entity_path)
            continue
        rows[ch.entity_path] += ch.num_rows
        timelines.setdefault(ch.entity_path, set()).update(ch.timeline_names)
        if ch.entity_path.startswith("/log/"):
            texts += [t[0] for t in ch.to_record_batch().column("TextLog:text").to_pylist()]
    assert {"/world/poles", "/world/shelves", "/world/arena"} <= static
    assert rows["/world/agents/1/pose"] == STEPS
    assert rows["/world/human"] == STEPS
    p = rr.new_entity_path
    assert rows[p(["cbf", "1", "hard_obstacle", "obstacle:pole 1"])] == STEPS
    assert rows[p(["cbf", "1", "hard_human", "human:avoid"])] == STEPS
    assert rows[p(["cbf", "2", "soft_human", "script-2:s:1"])] == STEPS
    assert rows[p(["cbf", "3", "soft_original", "a3:s0"])] == STEPS
    # agent 1 leads (order 1 > 2 > 3 from its priority event): it avoids nobody; 3 avoids both
    assert not [e for e in rows if e.startswith("/cbf/1/hard_agent")]
    assert rows["/cbf/3/hard_agent/agent1"] == STEPS
    assert rows["/stats/1/solve_ms"] == STEPS
    assert rows["/stats/1/eps_s"] == STEPS - 1  # null (NaN) in the artefact: not plotted
    assert rows["/stats/1/b_hard"] == STEPS - 1  # "inf": nothing engaged
    # no plans in the artefacts, and no wall clock in a replay
    assert "/world/agents/1/plan" not in rows
    assert "wall" not in timelines["/stats/1/solve_ms"]
    assert "mission" in timelines["/stats/1/solve_ms"]
    assert any("allocation" in t and "agent 2: 1419.0 ★" in t for t in texts)
    assert any("human at (3.20, 4.00)" in t and FOLLOW in t for t in texts)
    assert any("agent 3 NMPC fallback: shifted" in t for t in texts)
    assert any("mission over" in t for t in texts)
    # telemetry written before the hard-violation fields: every step honest, nothing marked
    assert rows["/stats/2/hard_violation"] == STEPS
    assert not [e for e in rows if e.endswith("/violation")]


def test_replay_shows_hard_violations(tmp_path: Path) -> None:
    run = tmp_path / "run"
    write_run(run)
    reason = "pole 1: b = -0.012"
    bad_steps = {10, 11, 12}
    lines = (run / "telemetry.jsonl").read_text().splitlines()
    out = []
    for line in lines:
        try:
            row = json.loads(line)
        except ValueError:
            out.append(line)
            continue
        if row["agent"] == 2:
            bad = row["step"] in bad_steps
            row.update(
                status="hard_violation" if bad else "ok",
                violation=reason if bad else "",
                safety="brake" if row["step"] == 11 else "",
                yielding=3 if bad else 0,
            )
        out.append(json.dumps(row))
    (run / "telemetry.jsonl").write_text("\n".join(out) + "\n")
    with (run / "events.jsonl").open("a") as f:
        for e in (
            {"agent": 2, "kind": "hard_violation", "t": 1.0, "reason": reason, "b_hard": -0.012},
            {"agent": 2, "kind": "safety_brake", "t": 1.1, "reason": "no safe command"},
            {"agent": 3, "kind": "deadlock", "t": 1.0, "with": [2, 3], "yielding": 2},
        ):
            f.write(json.dumps(e) + "\n")
    rrd = tmp_path / "replay.rrd"
    info = rrd_from_artefacts(run, VINEYARD, rrd)
    assert info["drops"] == {} and info["counts"]["Telemetry"] == 3 * STEPS
    flags: list[float] = []
    ring_labels: list[list[str]] = []
    texts: dict[str, str] = {}
    for ch in RrdReader(str(rrd)).stream():
        if ch.is_static:
            continue
        rb = ch.to_record_batch()
        if ch.entity_path == "/stats/2/hard_violation":
            flags += [v[0] for v in rb.column("Scalars:scalars").to_pylist()]
        elif ch.entity_path == "/world/agents/2/violation" and "LineStrips2D:labels" in (
            rb.schema.names
        ):
            ring_labels += rb.column("LineStrips2D:labels").to_pylist()
        elif ch.entity_path == "/log/events":
            levels = [v[0] for v in rb.column("TextLog:level").to_pylist()]
            for text, level in zip(rb.column("TextLog:text").to_pylist(), levels, strict=True):
                texts[text[0]] = level
    assert flags == [1.0 if k in bad_steps else 0.0 for k in range(STEPS)]
    assert ring_labels == [[f"agent 2: {reason}"]] * len(bad_steps)
    assert texts[f"agent 2 HARD VIOLATION: {reason} (b_hard -0.012)"] == "ERROR"
    assert texts["agent 2 braked, nothing safe to do: no safe command"] == "WARN"
    assert texts["agent 3 deadlock with agents 2, 3: agent 2 yields"] == "WARN"


def test_replay_of_an_empty_directory(tmp_path: Path) -> None:
    info = rrd_from_artefacts(tmp_path, VINEYARD, tmp_path / "empty.rrd")
    assert info["counts"] == {"Clock": 1}
    assert (tmp_path / "empty.rrd").stat().st_size > 0
    with pytest.raises(ScenarioError):  # no scenario given and no scenario.toml in the run
        rrd_from_artefacts(tmp_path)
