"""runlog.read: a run written by RunRecorder reads back as the typed data it was written from,
and every malformed artefact is refused naming the file, the line and the field."""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path

import pytest

from stlfleet.planner.scenario import Scenario, load_scenario
from stlfleet.protocol.events import PriorityChanged, to_record
from stlfleet.protocol.messages import Telemetry
from stlfleet.protocol.records import PredicateRecord, RecordError, TaskRecord, json_value
from stlfleet.runlog.read import (
    RunLogError,
    read_events,
    read_scenario,
    read_summary,
    read_tasks,
    read_telemetry,
    read_trajectories,
    telemetry_arrays,
)
from stlfleet.runlog.summary import RunSummary
from stlfleet.runlog.write import RunRecorder

ROOT = Path(__file__).resolve().parents[2]
VINEYARD = ROOT / "scenarios" / "vineyard.toml"
STEPS = 6


@pytest.fixture(scope="module")
def scenario() -> Scenario:
    return load_scenario(VINEYARD)


def write_run(scenario: Scenario, out: Path) -> RunRecorder:
    """STEPS steps of every agent standing at its start, the scenario's tasks as the final task
    lists, and a priority event per step in events.jsonl."""
    rec = RunRecorder(out)
    for k in range(STEPS):
        t = 0.1 * k
        for a in scenario.agents:
            rec.sample(t, a.body, *a.start)
            rec.telemetry(
                Telemetry(a.id, k, t, "ok", 5.0, 8, 0.0, 0.0, a.id, 10.0, {"obstacle:pole 1": 0.3})
            )
    rec.finish(scenario, {a.id: a.tasks for a in scenario.agents})
    events = [PriorityChanged(0.1 * k, 1, (1, 2, 3), {"1": 1.0, "2": 2.0}) for k in range(STEPS)]
    (out / "events.jsonl").write_text("".join(json.dumps(to_record(e)) + "\n" for e in events))
    return rec


@pytest.fixture(scope="module")
def run(scenario: Scenario, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("run")
    write_run(scenario, out)
    return out


def test_a_run_reads_back(scenario: Scenario, run: Path, tmp_path: Path) -> None:
    rec = write_run(scenario, tmp_path)
    summary = read_summary(tmp_path / "summary.json")
    assert summary == rec.summary
    written = json.loads((tmp_path / "summary.json").read_text())
    assert json_value(summary.to_json()) == written  # the same object, key for key
    tasks = read_tasks(run / "tasks.json")
    assert sorted(tasks) == [1, 2, 3]
    assert [r.uid for r in tasks[1]] == [t.uid for t in scenario.agents[0].tasks]
    assert all(isinstance(r.robustness, float) for r in tasks[1])
    assert json.loads((run / "tasks.json").read_text())["agents"]["1"][0] == json_value(
        tasks[1][0].to_json()
    )
    events = read_events(run / "events.jsonl")
    assert events[0] == PriorityChanged(0.0, 1, (1, 2, 3), {"1": 1.0, "2": 2.0})
    steps = read_telemetry(run / "telemetry.jsonl")
    assert len(steps) == 3 * STEPS and steps[0].cbf == {"obstacle:pole 1": 0.3}
    arrays = telemetry_arrays(steps)
    assert arrays[2].t.tolist() == pytest.approx([0.1 * k for k in range(STEPS)])
    traj = read_trajectories(run / "trajectories.csv")
    assert traj["agent1"].shape == (STEPS, 4)
    assert read_scenario(run).name == "vineyard"  # from the run's scenario.toml copy


def _edit_line(name: str, n: int, edit: Callable[[dict], None]) -> Callable[[Path], None]:
    def damage(run: Path) -> None:
        lines = (run / name).read_text().splitlines()
        row = json.loads(lines[n - 1])
        edit(row)
        lines[n - 1] = json.dumps(row)
        (run / name).write_text("\n".join(lines) + "\n")

    return damage


def _edit_json(name: str, edit: Callable[[dict], None]) -> Callable[[Path], None]:
    def damage(run: Path) -> None:
        obj = json.loads((run / name).read_text())
        edit(obj)
        (run / name).write_text(json.dumps(obj))

    return damage


def _csv_line(run: Path) -> None:
    lines = (run / "trajectories.csv").read_text().splitlines()
    t, body, _x, rest = lines[3].split(",", 3)
    lines[3] = ",".join((t, body, "1.2.3", rest))
    (run / "trajectories.csv").write_text("\n".join(lines) + "\n")


READERS = {
    "telemetry.jsonl": read_telemetry,
    "events.jsonl": read_events,
    "tasks.json": read_tasks,
    "summary.json": read_summary,
    "trajectories.csv": read_trajectories,
}


@pytest.mark.parametrize(
    ("file", "damage", "line", "words"),
    [
        (
            "telemetry.jsonl",
            _edit_line("telemetry.jsonl", 3, lambda r: r["cbf"].update({"obstacle:pole 1": "x"})),
            3,
            "line 3: cbf.obstacle:pole 1: expected a number, got 'x'",
        ),
        (
            "telemetry.jsonl",
            _edit_line("telemetry.jsonl", 2, lambda r: r.pop("status")),
            2,
            "line 2: telemetry: missing field 'status'",
        ),
        (
            "telemetry.jsonl",
            _edit_line("telemetry.jsonl", 4, lambda r: r.update(agent="two")),
            4,
            "line 4: agent: expected an integer, got 'two'",
        ),
        (
            "events.jsonl",
            _edit_line("events.jsonl", 2, lambda r: r.update(order="1 > 2")),
            2,
            "line 2: priority.order: expected a list",
        ),
        (
            "events.jsonl",
            _edit_line("events.jsonl", 5, lambda r: r.update(kind="teleport")),
            5,
            "line 5: unknown event kind 'teleport'",
        ),
        ("trajectories.csv", _csv_line, 4, "line 4: t, x, y, theta must be numbers"),
        (
            "tasks.json",
            _edit_json("tasks.json", lambda d: d["agents"]["1"][2]["predicate"].pop("radius")),
            None,
            "agents.1[2].predicate: missing field 'radius'",
        ),
        (
            "tasks.json",
            _edit_json("tasks.json", lambda d: d["agents"]["3"][0].update(kind="X")),
            None,
            "agents.3[0].kind: expected 'F' or 'G', got 'X'",
        ),
        (
            "summary.json",
            _edit_json("summary.json", lambda d: d["agents"]["2"].update(tasks_met="all")),
            None,
            "agents.2.tasks_met: expected an integer, got 'all'",
        ),
        (
            "summary.json",
            _edit_json("summary.json", lambda d: d["agents"]["2"]["solve_ms"].update(p50=True)),
            None,
            "agents.2.solve_ms.p50: expected a number, got True",
        ),
    ],
)
def test_errors_name_file_line_and_field(
    scenario: Scenario,
    tmp_path: Path,
    file: str,
    damage: Callable[[Path], None],
    line: int | None,
    words: str,
) -> None:
    write_run(scenario, tmp_path)
    damage(tmp_path)
    with pytest.raises(RunLogError) as exc:
        READERS[file](tmp_path / file)
    assert exc.value.file == file and exc.value.line == line
    assert str(exc.value) == f"{file}: {exc.value.message}"
    assert words in exc.value.message
    assert exc.value.where == (file if line is None else f"{file} line {line}")


def test_lenient_reading_skips_a_cut_last_line(run: Path, tmp_path: Path) -> None:
    text = (run / "telemetry.jsonl").read_text()
    cut = tmp_path / "telemetry.jsonl"
    cut.write_text(text + text.splitlines()[0][:25])
    with pytest.raises(RunLogError, match=r"line 19 is not valid JSON"):
        read_telemetry(cut)
    skipped: list[str] = []
    assert len(read_telemetry(cut, lenient=True, skipped=skipped)) == 3 * STEPS
    assert skipped == [s for s in skipped if s.startswith("telemetry.jsonl: line 19 ")]
    assert len(skipped) == 1


def test_missing_files_and_scenario(tmp_path: Path) -> None:
    with pytest.raises(RunLogError, match="missing"):
        read_events(tmp_path / "events.jsonl")
    with pytest.raises(RunLogError, match="no scenario for this run"):
        read_scenario(tmp_path)
    with pytest.raises(RunLogError, match="scenario file not found"):
        read_scenario(tmp_path, tmp_path / "nope.toml")


def test_task_record_json() -> None:
    rec = TaskRecord(
        "G",
        PredicateRecord("avoid", (3.2, 4.0), 0.35, body="human"),
        (0.0, 170.0),
        True,
        "scenario",
        "human",
        "human:avoid",
        robustness=-math.inf,
        satisfied=False,
    )
    obj = rec.to_json()
    assert list(obj) == [
        "kind",
        "predicate",
        "window",
        "hard",
        "origin",
        "label",
        "uid",
        "robustness",
        "satisfied",
    ]
    assert json_value(obj)["robustness"] == "-inf"
    assert TaskRecord.from_json(json.loads(json.dumps(json_value(obj))), "tasks.json") == rec
    unscored = {k: v for k, v in obj.items() if k not in ("origin", "uid", "robustness")}
    back = TaskRecord.from_json(unscored, "tasks.json")
    assert (back.origin, back.uid, back.robustness) == ("", "", None)
    with pytest.raises(RecordError, match=r"^tasks\.json: t\.window: expected \[a, b\]"):
        TaskRecord.from_json({**obj, "window": [1.0]}, "tasks.json", "t")


def test_summary_without_the_newer_counts(run: Path) -> None:
    obj = json.loads((run / "summary.json").read_text())
    del obj["hard_violations"]
    for a in obj["agents"].values():
        del a["hard_violations"], a["yield_steps"]
    old = RunSummary.from_json(obj)
    assert old.hard_violations is None and old.agents[1].hard_violations is None
    filled = old.with_counts({1: {"hard_violations": 2, "yield_steps": 1}} | {2: {}, 3: {}})
    assert filled.hard_violations == 2 and filled.agents[1].yield_steps == 1
    assert filled.agents[2].hard_violations == 0
