"""Generated scenarios (`stlfleet generate`): valid, feasible, deterministic, growing with N; and
one generated fleet simulated and judged from its trajectories."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import tomllib
from collections.abc import Iterator
from functools import cache
from pathlib import Path

import numpy as np
import pytest

from stlfleet.planner.generate import (
    COMMAND_TIME,
    LINK_RADIUS,
    GenerateError,
    generate,
    travel_time,
)
from stlfleet.planner.guidance import roadmap_for
from stlfleet.planner.scenario import Scenario, parse_scenario
from stlfleet.planner.validation import obstacle_discs, scenario_problems
from tests.support import PythonChild, read_paths

ROOT = Path(__file__).resolve().parents[2]
SIZES = (2, 3, 6, 10, 16, 32)
SEEDS = (0, 1, 7)
TEST_MARGIN = 1.5  # the generator keeps 2 (1.25 for the 15 s of the "now" command)


@cache
def text(n: int, seed: int) -> str:
    return generate(n, seed)


@cache
def scenario(n: int, seed: int) -> Scenario:
    return parse_scenario(tomllib.loads(text(n, seed)), f"generated-{n}-{seed}.toml")


# every seed at every size but the largest, whose layouts take 9–17 s each to check: one seed
@pytest.mark.parametrize(
    ("n", "seed"), [(n, s) for n in SIZES for s in SEEDS if n < SIZES[-1] or s == SEEDS[0]]
)
def test_generated_scenario_is_valid_and_feasible(n: int, seed: int) -> None:
    sc = scenario(n, seed)
    assert scenario_problems(sc) == []
    assert sc.name == f"generated-n{n}-s{seed}"
    assert sc.agent_ids == tuple(range(1, n + 1))
    assert len(sc.places) >= 2 * n and len(sc.obstacles) >= 9 * (n > 2)
    assert [c.text for c in sc.commands] == [
        "agent 1 and 2 go to my position now",
        "one agent follow me later",
    ]
    assert {c.t for c in sc.commands} == {COMMAND_TIME}
    assert sc.human is not None and len(sc.human.path) == 3
    # starts spread out: farther apart than d_safe, clear of poles and shelves
    starts = np.array([a.start[:2] for a in sc.agents])
    d = np.linalg.norm(starts[:, None] - starts[None], axis=-1) + np.eye(n) * 1e9
    assert d.min() >= 0.8
    poles = np.array([o.center for o in sc.obstacles])
    assert np.linalg.norm(starts[:, None] - poles[None], axis=-1).min() >= 0.4 + 0.25
    shelves = np.array([p.center for p in sc.places.values()])
    assert np.linalg.norm(starts[:, None] - shelves[None], axis=-1).min() >= 0.6
    # shelves clear of the person's whole path
    path = np.array([wp[1:] for wp in sc.human.path])
    walk = np.linspace(path[1], path[2], 50)
    assert np.linalg.norm(shelves[:, None] - walk[None], axis=-1).min() >= 0.99
    # agent 2 has the fewest tasks (the follow-me allocation), agent 1 no window open at 45 s
    counts = {a.id: len(a.tasks) for a in sc.agents}
    assert counts[2] == 1 and all(c == 4 for i, c in counts.items() if i != 2)
    assert all(not (t.a < COMMAND_TIME < t.b) for t in sc.agent(1).tasks)
    # every window has closed, the ones the "now" command delays by 15 s too
    delayed = max(t.b for t in sc.agent(1).tasks) + sc.defaults.window
    assert sc.duration >= max(sc.mission_end(), delayed) + 20.0


@pytest.mark.parametrize("n", SIZES)
def test_every_window_is_reachable_at_top_speed(n: int) -> None:
    """From the start, and from the shelf before (the generator's chain), with margin, on the
    planner's own road map."""
    for seed in SEEDS:
        sc = scenario(n, seed)
        rm = roadmap_for(sc.arena.inner, obstacle_discs(sc))
        for a in sc.agents:
            prev, prev_b = a.start[:2], 0.0
            for t in a.tasks:
                c, r = t.predicate.center, t.predicate.radius
                need = travel_time(rm, a.start[:2], c, r, a.u_max)
                assert t.b >= TEST_MARGIN * need, (n, seed, a.id, t.label, t.b, need)
                if a.id != 1 or t.a < COMMAND_TIME:  # agent 1's later ones go via the person
                    leg = travel_time(rm, prev, c, r, a.u_max)
                    assert t.b - prev_b >= TEST_MARGIN * leg, (n, seed, a.id, t.label)
                prev, prev_b = c, t.b


@pytest.mark.parametrize("n", (3, 10))
def test_agents_1_and_2_can_reach_the_person_in_the_commands_window(n: int) -> None:
    for seed in SEEDS:
        sc = scenario(n, seed)
        rm = roadmap_for(sc.arena.inner, obstacle_discs(sc))
        p45 = sc.human.position(COMMAND_TIME)
        for aid in (1, 2):
            before = [t for t in sc.agent(aid).tasks if t.b <= COMMAND_TIME][-1]
            need = travel_time(rm, before.predicate.center, p45, sc.defaults.human_radius)
            assert need <= sc.defaults.window / 1.2, (n, seed, aid)


def test_the_arena_grows_with_n() -> None:
    areas = [scenario(n, 0).arena.width * scenario(n, 0).arena.height for n in SIZES]
    assert areas == sorted(areas) and len(set(areas)) == len(areas)
    for n, area in zip(SIZES, areas, strict=True):
        # about the vineyard's 3.8 × 4.6 m per three robots
        assert 0.75 <= area / (n * 3.8 * 4.6 / 3) <= 1.4, (n, area)
    gaps = []  # aisles between rows at least the vineyard's 0.6 m for robot centres
    sc = scenario(10, 0)
    ys = sorted({o.center[1] for o in sc.obstacles})
    gaps = np.diff(ys) - 2 * 0.4
    assert gaps.min() >= 0.6


def test_same_seed_same_bytes_other_seed_other_scenario() -> None:
    for n in (2, 6, 16):
        first = generate(n, 3)
        assert generate(n, 3) == first
        assert generate(n, 4) != first
    assert generate(6, 0) == text(6, 0)  # also after other sizes were generated


def test_bad_arguments_are_refused() -> None:
    for bad in (1, 0, -3):
        with pytest.raises(GenerateError, match="at least 2"):
            generate(bad, 0)
    with pytest.raises(GenerateError, match="seed"):
        generate(3, -1)
    with pytest.raises(GenerateError, match="graph"):
        generate(3, 0, "mesh")


def test_the_graph_links_robots_that_can_meet_within_the_horizon_or_every_robot() -> None:
    complete = parse_scenario(tomllib.loads(generate(6, 0, "complete")), "generated-6-0.toml")
    radius = scenario(6, 0)
    c = radius.communication
    # both at top speed over the horizon, plus d_safe and a margin
    v, horizon = radius.agents[0].u_max[0], radius.nmpc.horizon * radius.nmpc.dt
    assert c.kind == "radius" and c.radius == LINK_RADIUS >= 2 * v * horizon + radius.agent_safe
    assert complete.communication.kind == "complete"
    assert dataclasses.replace(complete, communication=c) == radius  # nothing else differs


def stlfleet(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "stlfleet", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_cli_generate_writes_a_file_that_check_accepts(tmp_path: Path) -> None:
    out = tmp_path / "g.toml"
    r = stlfleet("generate", "--agents", "4", "--seed", "5", "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert out.read_text(encoding="utf-8") == generate(4, 5)
    assert "generated-n4-s5" in r.stderr
    c = stlfleet("check", str(out))
    assert c.returncode == 0, c.stderr
    info = json.loads(c.stdout)
    assert info["name"] == "generated-n4-s5" and len(info["agents"]) == 4
    # an existing file is kept unless --force
    again = stlfleet("generate", "--agents", "5", "--out", str(out))
    assert again.returncode == 2 and "exists" in again.stderr
    assert out.read_text(encoding="utf-8") == generate(4, 5)
    forced = stlfleet("generate", "--agents", "5", "--out", str(out), "--force")
    assert forced.returncode == 0 and out.read_text(encoding="utf-8") == generate(5, 0)


def test_cli_generate_refuses_bad_arguments(tmp_path: Path) -> None:
    r = stlfleet("generate", "--agents", "1", "--out", str(tmp_path / "a.toml"))
    assert r.returncode == 2 and "at least 2" in r.stderr
    r = stlfleet("generate", "--agents", "3", "--out", str(tmp_path / "nowhere" / "a.toml"))
    assert r.returncode == 2 and "no directory" in r.stderr
    r = stlfleet("generate", "--agents", "3", "--out", str(tmp_path))
    assert r.returncode == 2 and ".toml" in r.stderr
    (tmp_path / "d.toml").mkdir()
    r = stlfleet("generate", "--agents", "3", "--out", str(tmp_path / "d.toml"))
    assert r.returncode == 2 and "directory" in r.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.toml"]


def test_cli_generate_never_writes_an_invalid_scenario(tmp_path: Path, monkeypatch) -> None:
    """A generator bug (here: a robot started on a pole) is caught before the file is written."""
    from typer.testing import CliRunner

    import stlfleet.planner.generate as gen
    from stlfleet.cli import app

    good = gen.generate

    def broken(n: int, seed: int) -> str:
        t = good(n, seed)
        sc = tomllib.loads(t)
        x, y = sc["obstacles"][0]["center"]
        start = "start = [" + t.split("start = [", 1)[1].split("]", 1)[0] + "]"
        return t.replace(start, f"start = [{x}, {y}, 0.0]", 1)

    monkeypatch.setattr(gen, "generate", broken)
    out = tmp_path / "bad.toml"
    r = CliRunner().invoke(app, ["generate", "--agents", "3", "--out", str(out)])
    assert r.exit_code == 1
    assert not out.exists()


STEPS = 1000  # the first 100 s: the whole 170 s of six robots take about 4 min (over 3 min)
SIX = "test_a_generated_fleet_of_six_runs_safely_and_meets_its_tasks"
SIMULATE = """
import sys, tomllib
from stlfleet.planner.scenario import parse_scenario
from stlfleet.sim.inprocess import simulate
path, out, steps = sys.argv[1:]
simulate(parse_scenario(tomllib.loads(open(path, encoding="utf-8").read()), path), out,
         steps=int(steps))
print("simulated", steps, "steps")
"""


@pytest.fixture(scope="module", autouse=True)
def six(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[tuple[PythonChild, Path] | None]:
    """The run of generated N=6, seed 0 (``simulate`` in a child process), started as the module
    starts when its test is selected: it computes on the second core while the other tests of
    the module (single-core, clock-free) run."""
    if not any(
        item.name == SIX and item.module is request.module for item in request.session.items
    ):
        yield None
        return
    tmp = tmp_path_factory.mktemp("g6")
    path, out = tmp / "g6.toml", tmp / "run"
    path.write_text(text(6, 0), encoding="utf-8")
    steps = min(STEPS, scenario(6, 0).steps)
    child = PythonChild(SIMULATE, str(path), str(out), str(steps), name="simulate g6")
    yield child, out
    child.close()


@pytest.mark.scenario
def test_a_generated_fleet_of_six_runs_safely_and_meets_its_tasks(
    six: tuple[PythonChild, Path] | None,
) -> None:
    """Six robots on generated N=6, seed 0, simulated for STEPS steps and judged from
    trajectories.csv alone: no collision (robots ≥ d_safe, poles, person, walls) and every task
    whose window has closed by then met, including the two human commands'."""
    from stlfleet.planner.evaluation import task_from_record
    from stlfleet.planner.stl import Trace

    assert six is not None
    child, out = six
    rc = child.finish(timeout=1200)
    assert rc == 0 and "simulated" in child.output(), child.output()[-3000:]
    sc = scenario(6, 0)
    paths = read_paths(out)
    t_end = paths["agent1"][-1, 0]
    assert t_end == pytest.approx(min(STEPS, sc.steps) * sc.dt)
    poles = np.array([o.center for o in sc.obstacles])
    x0, y0, x1, y1 = sc.arena.inner
    for a in sc.agents:
        pos = paths[a.body][:, 1:]
        assert np.linalg.norm(pos[:, None] - poles[None], axis=-1).min() >= 0.4 - 1e-3, a.id
        d_h = np.linalg.norm(pos - paths["human"][:, 1:], axis=-1).min()
        assert d_h >= sc.human.safe_distance - 1e-3, a.id
        assert pos[:, 0].min() >= x0 - 1e-3 and pos[:, 0].max() <= x1 + 1e-3
        assert pos[:, 1].min() >= y0 - 1e-3 and pos[:, 1].max() <= y1 + 1e-3
        for b in sc.agents:
            if b.id > a.id:
                d = np.linalg.norm(pos - paths[b.body][:, 1:], axis=-1).min()
                assert d >= sc.agent_safe - 1e-3, (a.id, b.id, d)
    # tasks: re-scored on the trajectories (tests.support.tasks_met_from_trajectories, limited
    # to the windows that have closed by t_end)
    times = paths["agent1"][:, 0]
    bodies = {k: p[:, 1:] for k, p in paths.items()}
    records = json.loads((out / "tasks.json").read_text())["agents"]
    missed, judged, origins = [], 0, set()
    for a in sc.agents:
        trace = Trace(times, bodies[a.body], bodies)
        for rec in records[str(a.id)]:
            if rec["window"][1] > t_end:
                continue
            judged += 1
            origins.add(rec["origin"])
            rho = task_from_record(rec).robustness(trace)
            if rho < 0.0:
                missed.append((a.id, rec["label"], rec["window"], rho))
    assert missed == []
    assert judged >= 6 + 2
    assert "agent 1 and 2 go to my position now" in origins
    events = [json.loads(x) for x in (out / "events.jsonl").read_text().splitlines()]
    winners = {tuple(e["winners"]) for e in events if e["kind"] == "allocation"}
    assert winners == {(2,)}  # the fewest tasks: agent 2 follows, as the generator intends
