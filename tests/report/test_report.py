"""``stlfleet report``: the Markdown report and the plots of a real (short) in-process run, and
clear errors for missing or malformed artefacts and a missing scenario."""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from matplotlib.image import imread

from stlfleet.planner.scenario import load_scenario
from stlfleet.planner.stl import HARD_AGENT, HARD_HUMAN, HARD_OBSTACLE, SOFT_HUMAN, SOFT_ORIGINAL
from stlfleet.report import ReportError, ReportResult, build_report, load_run, report_main
from stlfleet.report.analysis import cbf_lines
from stlfleet.sim.inprocess import simulate

ROOT = Path(__file__).resolve().parents[2]
SCENARIO = ROOT / "scenarios" / "vineyard.toml"
STEPS = 120  # 12 s of mission time: the first shelf windows [15, 30] are not reached yet


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("run")
    simulate(load_scenario(SCENARIO), out, steps=STEPS)
    return out


@pytest.fixture(scope="module")
def built(run_dir: Path) -> ReportResult:
    return build_report(run_dir, scenario_path=SCENARIO)


def copy_run(run_dir: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "run"
    shutil.copytree(run_dir, dst, ignore=shutil.ignore_patterns("report"))
    return dst


def test_report_md_has_the_tables(built: ReportResult, run_dir: Path) -> None:
    md_path = run_dir / "report" / "report.md"
    assert built.report_md == md_path and md_path.is_file()
    md = md_path.read_text(encoding="utf-8")
    assert md == built.markdown
    assert md.startswith("# Run report — vineyard: FAIL")  # the short run misses its tasks
    for aid, n_tasks in ((1, 14), (2, 12), (3, 14)):  # 9 poles + human + own shelves
        assert f"### Agent {aid} — " in md
        assert f"/{n_tasks} met" in md
    # task rows: kind, target label, window, hard/soft, origin, robustness, met
    assert "| 1 | F reach | shelf 11 (r = 0.2 m) | [15, 30] | soft | scenario | −∞ | ✘ | – |" in md
    assert "| robustness ρ | met | met at (s) |" in md
    assert "| F reach | shelf 12 (r = 0.2 m) | [90, 120] | soft | scenario |" in md
    assert "| G avoid | pole 5 (r = 0.4 m) | [0, 170] | hard | scenario |" in md
    assert "| G avoid | human (r = 0.35 m) | [0, 170] | hard | scenario |" in md
    assert "start after the run ended at 12 s" in md
    # minimum distances against their limits, one row per agent
    assert "| agent | pole (≥ 0.4 m) | agent (≥ 0.4 m) | human (≥ 0.35 m) |" in md
    summary = json.loads((run_dir / "summary.json").read_text())
    d = summary["agents"]["2"]["min_obstacle_distance"]
    assert f"| 2 | {d:.3f} ✔ |" in md
    for section in (
        "## Hard constraints",
        "## Human commands and allocation",
        "## Priority order",
        "## Solver",
    ):
        assert section in md
    assert md.index("## Minimum distances") < md.index("## Hard constraints")
    for aid in ("1", "2", "3"):
        a = summary["agents"][aid]
        n = a["hard_violations"]
        cells = (
            f"{n} {'✘' if n else '✔'}",
            a["hard_slack_steps"],
            a["filtered_steps"],
            a["brake_steps"],
            a["yield_steps"],
        )
        assert f"| {aid} | " + " | ".join(map(str, cells)) + " | " in md
    assert "No human commands." in md  # the commands come at 45 s
    assert "priority order change(s)" in md
    s1 = summary["agents"]["1"]["solve_ms"]
    assert f"| 1 | {s1['p50']:.1f} | {s1['p90']:.1f} | {s1['p99']:.1f} | {s1['max']:.1f} |" in md
    for png in ("trajectories.png", "cbf.png", "solve_times.png"):
        assert f"]({png})" in md


@pytest.mark.parametrize(
    ("name", "min_w", "min_h"),
    [("trajectories.png", 900, 800), ("cbf.png", 1200, 1200), ("solve_times.png", 1200, 500)],
)
def test_plots_are_real_pngs(
    built: ReportResult, run_dir: Path, name: str, min_w: int, min_h: int
) -> None:
    path = run_dir / "report" / name
    assert built.plots[name] == path
    raw = path.read_bytes()
    assert raw[:8] == b"\x89PNG\r\n\x1a\n"
    assert 20_000 < len(raw) < 5_000_000
    img = imread(path)
    assert img.ndim == 3 and img.shape[2] in (3, 4)
    h, w = img.shape[:2]
    assert w >= min_w and h >= min_h
    rgb = img[..., :3].reshape(-1, 3)
    assert not np.all(rgb == rgb[0])  # not a blank image
    # something besides white and black is drawn: the agents' colours
    coloured = np.ptp(rgb, axis=1) > 0.3
    assert coloured.mean() > 0.002


def test_cbf_groups_from_tasks_and_telemetry(run_dir: Path) -> None:
    run = load_run(run_dir, SCENARIO)
    groups = cbf_lines(run)
    orig = groups[SOFT_ORIGINAL]
    assert {line.agent for line in orig} == {1, 2, 3}
    assert any(line.agent == 1 and line.label == "F shelf 11 [15, 30]" for line in orig)
    assert groups[SOFT_HUMAN] == []
    obstacles = groups[HARD_OBSTACLE]
    assert [line.agent for line in obstacles] == [1, 2, 3]
    for line in obstacles:
        assert line.label == "min over 9 poles"
        assert np.nanmin(line.values) > -1e-3  # hard CBFs stay non-negative
    avoid = groups[HARD_HUMAN] + groups[HARD_AGENT]
    assert {(line.agent, line.label) for line in avoid} >= {
        (1, "human (HC3)"),
        (1, "vs higher-priority agents"),
        (3, "human (HC3)"),
    }
    # the agent with the highest priority avoids nobody: its agent-avoidance curve has gaps
    tel = run.telemetry
    top = next(aid for aid in (1, 2, 3) if tel[aid].priority[0] == 1)
    curve = next(ln for ln in avoid if ln.agent == top and ln.label == "vs higher-priority agents")
    assert np.isnan(curve.values[0])


def test_report_main_prints_a_short_version(
    run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "elsewhere"
    assert report_main(run_dir, scenario_path=SCENARIO, out=out) == 0
    text = capsys.readouterr().out
    assert "vineyard" in text and "FAIL" in text
    assert "shelf 11" in text  # a missed task is listed
    summary = json.loads((run_dir / "summary.json").read_text())
    assert f"hard violations: {summary['hard_violations']}" in text
    assert "report:" in text
    assert sorted(p.name for p in out.iterdir()) == [
        "cbf.png",
        "report.md",
        "solve_times.png",
        "trajectories.png",
    ]
    assert not list(tmp_path.glob(".*partial*"))


def _add_hard_violations(run: Path, reasons: dict[int, str]) -> None:
    """Agent 1's telemetry steps ``reasons`` broke a hard constraint, step 41 also braked, and
    summary.json counts them as the recorder does; a brake and a deadlock event."""
    rows = [json.loads(x) for x in (run / "telemetry.jsonl").read_text().splitlines()]
    for r in rows:
        if r["agent"] == 1 and r["step"] in reasons:
            r.update(status="hard_violation", violation=reasons[r["step"]], b_hard=-0.012)
            r["safety"] = "brake" if r["step"] == 41 else ""
    (run / "telemetry.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    s = json.loads((run / "summary.json").read_text())
    a1 = s["agents"]["1"]
    a1["hard_violations"] = len(reasons)
    a1["brake_steps"] = 1
    s["hard_violations"] = len(reasons)
    s["pass"] = False
    (run / "summary.json").write_text(json.dumps(s))
    with open(run / "events.jsonl", "a") as f:
        for e in (
            {"kind": "safety_brake", "t": 4.1, "agent": 1, "reason": "no safe command"},
            {
                "kind": "deadlock",
                "t": 6.0,
                "agent": 2,
                "with": [1, 2],
                "yielding": 1,
                "reason": "no progress for 3 s",
            },
            {"kind": "dropped_slots", "t": 6.0, "agent": 3, "hard": 2, "soft": 5},
        ):
            f.write(json.dumps(e) + "\n")


def test_hard_violations_are_reported(
    run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = copy_run(run_dir, tmp_path)
    pole = "pole 4: b = -0.012"
    near = "agent3 at 0.386 m (d_safe 0.4)"
    # two episodes: steps 40-42 (a pole) and step 60 (another robot)
    _add_hard_violations(run, {40: pole, 41: pole, 42: pole, 60: near})
    md = build_report(run, scenario_path=SCENARIO).markdown
    section = md[md.index("## Hard constraints") : md.index("## Human commands")]
    assert "**4 step(s) broke a hard constraint: the run does not pass.**" in section
    agents = json.loads((run / "summary.json").read_text())["agents"]
    a1, a3 = agents["1"], agents["3"]
    assert f"| 1 | 4 ✘ | {a1['hard_slack_steps']} | {a1['filtered_steps']} | 1 | " in section
    a3_counts = (
        a3[k] for k in ("hard_slack_steps", "filtered_steps", "brake_steps", "yield_steps")
    )
    assert f"| 3 | 0 ✔ | {' | '.join(map(str, a3_counts))} | 2 / 5 |" in section
    assert "First 2 of 2 violation(s)" in section
    assert f"| 4.0–4.2 | 1 | 3 | {pole} | -0.0120 |" in section
    assert f"| 6.0 | 1 | 1 | {near} | -0.0120 |" in section
    assert "Safety brakes (1): agent 1 at 4.1 s (no safe command)." in section
    assert "| 6.0 | 2 | 1, 2 | 1 | no progress for 3 s |" in section
    assert report_main(run, scenario_path=SCENARIO) == 0
    text = capsys.readouterr().out
    assert "hard violations: 4 step(s)" in text
    assert f"t=4.0–4.2 s agent 1: {pole}" in text


def test_runs_without_the_hard_constraint_fields_still_load(run_dir: Path, tmp_path: Path) -> None:
    run = copy_run(run_dir, tmp_path)
    new = ("violation", "safety", "yielding")
    rows = [json.loads(x) for x in (run / "telemetry.jsonl").read_text().splitlines()]
    for r in rows:
        for key in new:
            r.pop(key, None)
    rows[0]["status"] = "hard_violation"  # an older run's telemetry: no reason recorded
    (run / "telemetry.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    s = json.loads((run / "summary.json").read_text())
    s.pop("hard_violations")
    for a in s["agents"].values():
        for key in (
            "hard_violations",
            "hard_slack_steps",
            "filtered_steps",
            "brake_steps",
            "yield_steps",
        ):
            a.pop(key)
    (run / "summary.json").write_text(json.dumps(s))
    loaded = load_run(run, SCENARIO)
    aid = rows[0]["agent"]
    assert loaded.summary.hard_violations == 1
    assert loaded.summary.agents[aid].hard_violations == 1
    assert all(a.filtered_steps == 0 for a in loaded.summary.agents.values())
    assert loaded.telemetry[aid].violation[0] == "" and loaded.telemetry[aid].yielding[0] == 0
    md = build_report(run, scenario_path=SCENARIO).markdown
    assert "**1 step(s) broke a hard constraint" in md
    assert f"| {rows[0]['t']:.1f} | {aid} | 1 | hard CBF broken |" in md


def test_allocation_decisions_are_tabled(run_dir: Path, tmp_path: Path) -> None:
    run = copy_run(run_dir, tmp_path)
    terms = {
        "1": {"m22": 156.6, "fairness": 1500.0, "total_time": 150.0, "n_tasks": 15.0},
        "2": {"m22": 29.0, "fairness": 1300.0, "total_time": 90.0, "n_tasks": 13.0},
        "3": {"m22": 176.6, "fairness": 1400.0, "total_time": 165.0, "n_tasks": 14.0},
    }
    bids = {"1": 1806.6, "2": 1419.0, "3": 1741.6}
    text = "one agent follow me later"
    extra = [
        {"kind": "command_sent", "t": 4.5, "command_id": "hc2", "text": text, "human": [3, 4]},
        *(
            {
                "kind": "command",
                "t": 4.5,
                "agent": a,
                "command_id": "hc2",
                "text": text,
                "understood": "1 agent: follow me, later",
            }
            for a in (1, 2, 3)
        ),
        *(
            {
                "kind": "allocation",
                "t": 4.5,
                "agent": a,
                "command_id": "hc2",
                "text": text,
                "bids": bids,
                "terms": terms,
                "winners": [2],
                "missing": [],
            }
            for a in (1, 2, 3)
        ),
        *(
            {
                "kind": "ack",
                "t": 4.5,
                "agent": a,
                "command_id": "hc2",
                "accepted": True,
                "took": a == 2,
                "bids": bids,
                "tasks": [],
            }
            for a in (1, 2, 3)
        ),
    ]
    with open(run / "events.jsonl", "a") as f:
        for e in extra:
            f.write(json.dumps(e) + "\n")
    md = build_report(run, scenario_path=SCENARIO).markdown
    assert "| 4.5 | “one agent follow me later” | 1 agent: follow me, later | agent 2 |" in md
    assert "### Allocation of “one agent follow me later” at t = 4.5 s → agent 2" in md
    assert "| agent 2 | 1419.0 | 29.0 | 1300.0 | 90.0 | 13 | ✔ |" in md
    assert "| agent 1 | 1806.6 | 156.6 | 1500.0 | 150.0 | 15 |  |" in md
    assert "disagree" not in md


def _corrupt_summary(run: Path) -> None:
    (run / "summary.json").write_text('{"scenario": "vineyard", "agents": {"1": ')


def _summary_without_agents(run: Path) -> None:
    s = json.loads((run / "summary.json").read_text())
    del s["agents"]
    (run / "summary.json").write_text(json.dumps(s))


def _bad_tasks(run: Path) -> None:
    d = json.loads((run / "tasks.json").read_text())
    d["agents"]["2"][0]["window"] = "soon"
    (run / "tasks.json").write_text(json.dumps(d))


def _bad_telemetry_line(run: Path) -> None:
    lines = (run / "telemetry.jsonl").read_text().splitlines()
    lines[4] = lines[4][: len(lines[4]) // 2]
    (run / "telemetry.jsonl").write_text("\n".join(lines) + "\n")


def _bad_trajectory_header(run: Path) -> None:
    lines = (run / "trajectories.csv").read_text().splitlines()
    (run / "trajectories.csv").write_text("\n".join(["time,who,x,y", *lines[1:]]) + "\n")


def _no_events(run: Path) -> None:
    (run / "events.jsonl").unlink()


@pytest.mark.parametrize(
    ("damage", "file", "words"),
    [
        (_corrupt_summary, "summary.json", "not valid JSON"),
        (_summary_without_agents, "summary.json", "missing field 'agents'"),
        (_bad_tasks, "tasks.json", "agents.2[0].window"),
        (_bad_telemetry_line, "telemetry.jsonl", "line 5 is not valid JSON"),
        (_bad_trajectory_header, "trajectories.csv", "header"),
        (_no_events, "events.jsonl", "missing"),
    ],
)
def test_bad_artefact_is_a_clear_error_and_writes_nothing(
    run_dir: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    damage: Callable[[Path], None],
    file: str,
    words: str,
) -> None:
    run = copy_run(run_dir, tmp_path)
    old = run / "report"
    old.mkdir()
    (old / "report.md").write_text("previous report\n")
    damage(run)
    assert report_main(run, scenario_path=SCENARIO) == 2
    err = capsys.readouterr().err
    assert "report error" in err and file in err and words in err
    assert "Traceback" not in err
    assert [p.name for p in old.iterdir()] == ["report.md"]
    assert (old / "report.md").read_text() == "previous report\n"
    with pytest.raises(ReportError) as exc:
        build_report(run, scenario_path=SCENARIO)
    assert file in exc.value.file


def test_missing_scenario_is_a_clear_error(
    run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = copy_run(run_dir, tmp_path)
    (run / "scenario.toml").unlink(missing_ok=True)
    assert report_main(run) == 2
    err = capsys.readouterr().err
    assert "no scenario" in err and "--scenario" in err and "scenario.toml" in err
    assert not (run / "report").exists()
    assert report_main(run, scenario_path=tmp_path / "nope.toml") == 2
    assert "nope.toml" in capsys.readouterr().err


def test_scenario_copied_into_the_run_dir_is_used(run_dir: Path, tmp_path: Path) -> None:
    run = copy_run(run_dir, tmp_path)
    shutil.copy(SCENARIO, run / "scenario.toml")
    result = build_report(run)
    assert result.report_md == run / "report" / "report.md"
    assert f"- scenario: `{run / 'scenario.toml'}`" in result.markdown


def test_wrong_scenario_is_refused(run_dir: Path, tmp_path: Path) -> None:
    text = SCENARIO.read_text()
    cut = text.index("[[agents]]\nid = 3")
    other = tmp_path / "two_agents.toml"
    other.write_text(text[:cut] + text[text.index("# the person") :])
    with pytest.raises(ReportError, match="agent 3 is not in scenario"):
        load_run(run_dir, other)


def test_met_at_is_read_from_the_trajectories(run_dir: Path) -> None:
    from stlfleet.planner.stl import Predicate, Task
    from stlfleet.report.run import TaskRow
    from stlfleet.runlog.tasks import record_of

    run = load_run(run_dir, scenario_path=SCENARIO)
    x, y = run.trajectories["agent1"][50, 1:3]  # where agent 1 was at t = 5 s
    near = Task("F", Predicate("reach", (float(x), float(y)), 0.01), 3.0, 8.0)
    assert run.met_at(TaskRow(1, record_of(near), SOFT_ORIGINAL)) == pytest.approx(5.0, abs=0.25)
    never = Task("F", Predicate("reach", (3.5, 4.4), 0.01), 0.0, 8.0)
    assert run.met_at(TaskRow(1, record_of(never), SOFT_ORIGINAL)) is None
