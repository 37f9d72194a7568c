"""FleetLogger without a network: a realistic message sequence of the vineyard fleet goes in, an
.rrd comes out, and Rerun's own reader (rerun.chunk.RrdReader) says what is in it."""

from __future__ import annotations

import collections
import json
import math
from dataclasses import replace
from pathlib import Path

import msgpack
import pytest
import rerun as rr
import rerun.blueprint as rrb
from rerun.chunk import RrdReader

from stlfleet.planner.evaluation import task_record
from stlfleet.planner.scenario import Scenario, load_scenario
from stlfleet.planner.stl import Predicate, Task
from stlfleet.protocol.codec import encode
from stlfleet.protocol.events import (
    Allocation,
    Deadlock,
    DeadlockResolved,
    DroppedSlots,
    Fallback,
    HardViolation,
    NeighbourLost,
    PriorityChanged,
    SafetyBrake,
    Stopped,
)
from stlfleet.protocol.keys import Keys
from stlfleet.protocol.messages import (
    SCHEMA_VERSION,
    Ack,
    Bid,
    Clock,
    HumanCommand,
    MValue,
    Plan,
    Pose,
    TaskList,
    Telemetry,
)
from stlfleet.protocol.records import TaskRecord
from stlfleet.runlog.tasks import record_of
from stlfleet.viewer import (
    FleetLogger,
    classify_task,
    classify_uid,
    fleet_blueprint,
    make_recording,
    view_rate,
)
from stlfleet.viewer.live import FleetViewer

ROOT = Path(__file__).resolve().parents[2]
VINEYARD = ROOT / "scenarios" / "vineyard.toml"
STEPS = 50
ORDER = [2, 3, 1]  # the priority order every agent reports (δ: agent 2 = 1, 3 = 2, 1 = 3)
CMD_TEXT = "agent 1 and 2 go to my position now"


def as_records(dicts: list[dict]) -> tuple[TaskRecord, ...]:
    """The TaskList body of task records in the tasks.json format."""
    return tuple(TaskRecord.from_json(d, "test") for d in dicts)


@pytest.fixture(scope="module")
def scenario() -> Scenario:
    return load_scenario(VINEYARD)


def path(*parts: str) -> str:
    """An entity path as RrdReader reports it (leading '/', parts escaped by Rerun itself)."""
    return rr.new_entity_path(list(parts))


def task_lists(sc: Scenario) -> dict[int, list[dict]]:
    """Every agent's task records (the TaskList JSON), plus two human-command tasks of agent 1:
    a soft reach of the human's position and a hard avoidance of the human body."""
    end = sc.duration
    out = {}
    for a in sc.agents:
        tasks = list(sc.obstacle_tasks(end) + sc.human_task(end) + a.tasks)
        if a.id == 1:
            tasks.append(
                Task(
                    "F",
                    Predicate("reach", (3.2, 4.0), 0.6),
                    2.0,
                    17.0,
                    origin=CMD_TEXT,
                    label="human",
                    uid="script-1:s:0",
                )
            )
            tasks.append(
                Task(
                    "G",
                    Predicate("avoid", (3.2, 4.0), 0.5, body="human"),
                    2.0,
                    17.0,
                    hard=True,
                    origin=CMD_TEXT,
                    label="human",
                    uid="script-1:h:0",
                )
            )
        out[a.id] = [task_record(t) for t in tasks]
    return out


def positions(sc: Scenario, k: int) -> dict[str, tuple[float, float, float]]:
    """Bodies moving on straight lines from their start poses (agents) / first waypoint."""
    t = 0.1 * k
    out = {}
    for a in sc.agents:
        x0, y0, th = a.start
        out[a.body] = (x0 + 0.02 * k * math.cos(th), y0 + 0.02 * k * math.sin(th), th)
    hx, hy = sc.human.position(t)
    out[sc.human.body] = (float(hx), float(hy) - 0.005 * k, -math.pi / 2)
    return out


def command_messages(sc: Scenario, t: float) -> list[object]:
    """Two human commands, the bids and allocations of the second, the acks of both."""
    follow = "one agent follow me later"
    msgs: list[object] = [
        HumanCommand("script-1", t, CMD_TEXT, (3.2, 4.0), "console"),
        HumanCommand("script-2", t, follow, (3.2, 4.0)),
    ]
    for a in sc.agents:
        msgs.append(Bid(a.id, "script-2", t, 1000.0 + 100 * a.id, {"m22": 1.0 * a.id}))
    bids = {"1": 1100.0, "2": 1200.0, "3": 1300.0}
    terms = {"1": {"m22": 1.0, "total_time": 90.0}}
    for a in sc.agents:
        msgs.append(Allocation(t, a.id, "script-2", follow, (1,), bids, terms))
        took = a.id in (1, 2)
        tasks = ("F[2,17] reach human r=0.6 (soft)",) if took else ()
        msgs.append(Ack(a.id, "script-1", True, "", took, tasks))
    msgs.append(Ack(3, "script-2", False, "no tracked human"))
    return msgs


def fleet_messages(sc: Scenario) -> list[object]:
    """What the fleet publishes over 50 steps, in the order the viewer would receive it."""
    lists = task_lists(sc)
    msgs: list[object] = []
    for a in sc.agents:
        msgs.append(TaskList(a.id, 0.0, as_records(lists[a.id])))
    for k in range(STEPS):
        t = round(0.1 * k, 6)
        msgs.append(Clock(t, k, 0.1))
        pos = positions(sc, k)
        for body, (x, y, th) in pos.items():
            msgs.append(Pose(body, t, x, y, th, frame=k))
        if k == 0:
            for a in sc.agents:
                m = {"1": 778.0, "2": 442.0, "3": 541.25}
                msgs.append(PriorityChanged(t, a.id, tuple(ORDER), m))
        if k == 20:
            msgs += command_messages(sc, t)
        if k == 30:
            msgs.append(Fallback(t, 3, "fallback:shifted", "Maximum_Iterations_Exceeded"))
            msgs.append(NeighbourLost(t, 1, 3))
        for a in sc.agents:
            x, y, _ = pos[a.body]
            n = sc.nmpc.horizon + 1
            msgs.append(
                Plan(
                    a.id,
                    k,
                    t,
                    0.1,
                    tuple(x + 0.01 * i for i in range(n)),
                    tuple(y for _ in range(n)),
                )
            )
            cbf = {r["uid"]: 0.5 + 0.01 * k + 0.001 * i for i, r in enumerate(lists[a.id])}
            msgs.append(
                Telemetry(
                    a.id,
                    k,
                    t,
                    "ok",
                    5.0 + 0.1 * k,
                    10,
                    1e-8,
                    1e-3,
                    ORDER.index(a.id) + 1,
                    400.0 + k,
                    cbf,
                    "",
                    0.3,
                    12.0,
                    4.0,
                )
            )
    msgs.append(Clock(round(0.1 * STEPS, 6), -1, 0.1))
    return msgs


def read_rrd(rrd: Path) -> tuple[collections.Counter, dict[str, list], set[str]]:
    """(non-static rows per entity, non-static chunks per entity, static entities)."""
    rows: collections.Counter = collections.Counter()
    chunks: dict[str, list] = collections.defaultdict(list)
    static: set[str] = set()
    for ch in RrdReader(str(rrd)).stream():
        if ch.is_static:
            static.add(ch.entity_path)
        else:
            rows[ch.entity_path] += ch.num_rows
            chunks[ch.entity_path].append(ch)
    return rows, chunks, static


def column(chunks: list, name: str) -> list:
    out = []
    for ch in chunks:
        rb = ch.to_record_batch()
        if name in rb.schema.names:
            out += rb.column(name).to_pylist()
    return out


@pytest.fixture(scope="module")
def recorded(scenario: Scenario, tmp_path_factory: pytest.TempPathFactory):
    rrd = tmp_path_factory.mktemp("viewer") / "fleet.rrd"
    rec = make_recording("test-logger", "test-logger-recording")
    rec.save(rrd, default_blueprint=fleet_blueprint(scenario))
    logger = FleetLogger(scenario, rec)
    used = [logger.log(m) for m in fleet_messages(scenario)]
    rec.flush()
    rec.disconnect()
    return logger, used, read_rrd(rrd)


def test_every_message_is_logged_and_the_mission_ends(recorded) -> None:
    logger, used, _ = recorded
    assert all(used)
    assert logger.drops.total == 0
    assert logger.mission_over
    assert logger.counts["Telemetry"] == 3 * STEPS
    assert logger.counts["Pose"] == 4 * STEPS


def test_static_scene(recorded, scenario: Scenario) -> None:
    _, _, (_rows, _chunks, static) = recorded
    for p in (
        "world/arena",
        "world/poles",
        "world/poles/clearance",
        "world/shelves",
        "world/shelves/goal",
        "world/shelves/names",
    ):
        assert "/" + p in static, p


def test_bodies_plans_and_tunnels(recorded) -> None:
    _, _, (rows, chunks, _static) = recorded
    for aid in (1, 2, 3):
        for part in ("pose", "heading", "plan", "tunnel", "label"):
            assert rows[f"/world/agents/{aid}/{part}"] == STEPS, (aid, part)
        assert rows[f"/world/agents/{aid}/trail"] == STEPS - 1  # a trail needs two points
    assert rows["/world/human"] == STEPS
    assert rows["/world/human/safe"] == STEPS
    # the plan is the agent's 31 predicted points; the tunnel a d_safe circle every 3rd point
    strips = column(chunks["/world/agents/1/plan"], "LineStrips2D:strips")
    assert len(strips[-1]) == 1 and len(strips[-1][0]) == 31
    tunnel = column(chunks["/world/agents/2/tunnel"], "LineStrips2D:strips")
    assert len(tunnel[-1]) == 11
    labels = column(chunks["/world/agents/2/tunnel"], "LineStrips2D:labels")
    assert labels[-1] == ["δ=1"]
    pose_labels = column(chunks["/world/agents/3/label"], "Points2D:labels")
    assert pose_labels[-1] == ["agent 3 δ=2"]


def test_cbf_series_by_group_with_one_scalar_per_step(recorded, scenario: Scenario) -> None:
    _, _, (rows, chunks, static) = recorded
    lists = task_lists(scenario)
    for aid, records in lists.items():
        for r in records:
            p = path("cbf", str(aid), classify_task(TaskRecord.from_json(r, "test")), r["uid"])
            assert rows[p] == STEPS, p
            assert p in static  # its SeriesLines style
    assert rows[path("cbf", "1", "hard_obstacle", "obstacle:pole 1")] == STEPS
    assert rows[path("cbf", "1", "hard_human", "human:avoid")] == STEPS
    assert rows[path("cbf", "1", "hard_human", "script-1:h:0")] == STEPS
    assert rows[path("cbf", "1", "soft_human", "script-1:s:0")] == STEPS
    assert rows[path("cbf", "3", "soft_original", "a3:s0")] == STEPS
    values = [
        v[0] for v in column(chunks[path("cbf", "2", "soft_original", "a2:s0")], "Scalars:scalars")
    ]
    i = next(i for i, r in enumerate(lists[2]) if r["uid"] == "a2:s0")
    assert values == pytest.approx([0.5 + 0.01 * k + 0.001 * i for k in range(STEPS)])


def test_agent_avoidance_follows_the_priority_hierarchy(recorded, scenario: Scenario) -> None:
    _, _, (rows, chunks, _static) = recorded
    # order 2 > 3 > 1: agent 2 avoids nobody, 3 avoids 2, 1 avoids 2 and 3 (Fig. 4e)
    assert not [p for p in rows if p.startswith("/cbf/2/hard_agent")]
    assert rows["/cbf/3/hard_agent/agent2"] == STEPS
    assert rows["/cbf/1/hard_agent/agent2"] == STEPS
    assert rows["/cbf/1/hard_agent/agent3"] == STEPS
    assert "/cbf/3/hard_agent/agent1" not in rows
    values = [v[0] for v in column(chunks["/cbf/3/hard_agent/agent2"], "Scalars:scalars")]
    for k in (0, 25, 49):
        pos = positions(scenario, k)
        want = math.dist(pos["agent3"][:2], pos["agent2"][:2]) - scenario.agent_safe
        assert values[k] == pytest.approx(want, abs=1e-6)


def test_solver_stats(recorded) -> None:
    _, _, (rows, chunks, _static) = recorded
    for aid in (1, 2, 3):
        for name in (
            "eps_h",
            "eps_s",
            "solve_ms",
            "m",
            "priority",
            "b_hard",
            "step_ms",
            "exchange_ms",
            "iterations",
        ):
            assert rows[f"/stats/{aid}/{name}"] == STEPS, (aid, name)
    prio = [v[0] for v in column(chunks["/stats/3/priority"], "Scalars:scalars")]
    assert set(prio) == {2.0}
    solve = [v[0] for v in column(chunks["/stats/1/solve_ms"], "Scalars:scalars")]
    assert solve == pytest.approx([5.0 + 0.1 * k for k in range(STEPS)])


def test_timelines(recorded) -> None:
    _, _, (_rows, chunks, _static) = recorded
    ch = chunks["/stats/1/solve_ms"][0]
    assert {"mission", "step", "wall"} <= set(ch.timeline_names)
    steps = column(chunks["/stats/1/solve_ms"], "step")
    assert steps == list(range(STEPS))


def test_commands_acks_and_allocations(recorded) -> None:
    _, _, (rows, chunks, _static) = recorded
    texts = [t[0] for t in column(chunks["/log/commands"], "TextLog:text")]
    # 2 commands, 3 bids, 3 allocations, 4 acks
    assert rows["/log/commands"] == 12
    assert f"[script-1] human at (3.20, 4.00) via console: “{CMD_TEXT}”" in texts
    alloc = [t for t in texts if "allocation" in t]
    assert len(alloc) == 3
    assert all("agent 1: 1100.0 ★" in t and "agent 3: 1300.0" in t for t in alloc)
    assert any("agent 3 rejected: no tracked human" in t for t in texts)
    assert any("agent 1 accepted, took F[2,17] reach human" in t for t in texts)
    events = [t[0] for t in column(chunks["/log/events"], "TextLog:text")]
    assert any("priority order 2 > 3 > 1" in t for t in events)
    assert any("agent 3 NMPC fallback: shifted (solver: Maximum_Iterations" in t for t in events)
    assert any("lost neighbour 3" in t for t in events)
    assert any("mission over" in t for t in events)
    levels = [v[0] for v in column(chunks["/log/events"], "TextLog:level")]
    assert "WARN" in levels


def test_classification() -> None:
    rec = record_of(Task("G", Predicate("avoid", (1, 1), 0.4), 0, 10, hard=True))
    assert classify_task(rec) == "hard_obstacle"
    assert classify_task(replace(rec, origin="avoid shelf 3")) == "hard_obstacle"
    human = replace(rec, predicate=replace(rec.predicate, body="human"))
    assert classify_task(human) == "hard_human"
    agent = replace(rec, predicate=replace(rec.predicate, body="agent2"))
    assert classify_task(agent) == "hard_agent"
    soft = replace(rec, hard=False)
    assert classify_task(soft) == "soft_original"
    assert classify_task(replace(soft, origin="agent 1 go to shelf 2")) == "soft_human"
    assert classify_uid("obstacle:pole 3") == "hard_obstacle"
    assert classify_uid("human:avoid") == "hard_human"
    assert classify_uid("a12:s3") == "soft_original"
    assert classify_uid("script-1:s:0") == "soft_human"
    assert classify_uid("script-1:h:0") == "hard_obstacle"


def views(node: object) -> list[rrb.View]:
    """Every view of a blueprint container tree."""
    if isinstance(node, rrb.View):
        return [node]
    return [v for child in getattr(node, "contents", None) or () for v in views(child)]


def test_blueprint_frames_the_arena_and_lists_every_agent(scenario: Scenario) -> None:
    bp = fleet_blueprint(scenario)
    found = views(bp.root_container)
    kinds = collections.Counter(type(v).__name__ for v in found)
    assert kinds["Spatial2DView"] == 1 and kinds["TextLogView"] == 1
    assert kinds["TimeSeriesView"] >= 6
    world = next(v for v in found if isinstance(v, rrb.Spatial2DView))
    assert world.origin == "/"
    contents = " ".join(
        " ".join(v.contents) if isinstance(v.contents, list) else str(v.contents) for v in found
    )
    for aid in scenario.agent_ids:
        for group in ("soft_original", "soft_human", "hard_obstacle", "hard_human", "hard_agent"):
            assert f"/cbf/{aid}/{group}/**" in contents
        for stat in ("solve_ms", "eps_h", "eps_s", "priority", "m"):
            assert f"/stats/{aid}/{stat}" in contents
    # more agents than the palette has colours: still a blueprint
    many = replace(scenario, agents=tuple(replace(scenario.agents[0], id=i) for i in range(1, 12)))
    assert len(views(fleet_blueprint(many).root_container)) == len(found)


def test_unusable_messages_are_dropped_and_counted(scenario: Scenario, tmp_path: Path) -> None:
    rec = make_recording("test-bad", "test-bad-recording")
    rec.save(tmp_path / "bad.rrd")
    logger = FleetLogger(scenario, rec)
    assert not logger.log(TaskList(1, 0.0, "not json"))
    assert not logger.log(TaskList(1, 0.0, json.dumps({"not": "a list"})))
    assert not logger.log(Plan(1, 0, 0.0, 0.1, (), ()))
    assert logger.drops.total == 3
    assert not logger.log(MValue(1, 0, 0.0, 1.0, 0.5, 0.5))  # not for the viewer: ignored
    assert not logger.log("not a message")
    assert logger.drops.total == 3
    # an event is a log line, whatever its kind
    assert logger.log(Stopped(0.0, 1, "no pose received"))
    assert logger.log(PriorityChanged(0.0, 1, ()))
    # a plan with more xs than ys: drawn from the common part, the mismatch counted
    assert logger.log(Plan(1, 0, 0.0, 0.1, (0.5, 0.6, 0.7), (2.3, 2.3)))
    assert logger.drops.total == 4
    assert logger.log(Pose("agent1", 0.0, 0.5, 2.3, 0.0))
    rec.flush()
    rec.disconnect()


def test_garbage_on_every_key_is_dropped_and_the_viewer_goes_on(
    scenario: Scenario, tmp_path: Path
) -> None:
    keys = Keys("garbage-fleet")
    rec = make_recording("test-garbage", "test-garbage-recording")
    rrd = tmp_path / "garbage.rrd"
    rec.save(rrd)
    viewer = FleetViewer(FleetLogger(scenario, rec), keys)
    every_key = [
        keys.pose("agent1"),
        keys.pose("human"),
        keys.plan(1),
        keys.telemetry(1),
        keys.event(1),
        keys.tasks(1),
        keys.ack(1),
        keys.bid(1),
        keys.human_command(),
        keys.clock(),
    ]
    garbage = [
        b"",
        b"\x00\xff garbage \xc1",
        bytes(range(256)) * 8,
        b"\x93\x01\x02\x03",
        msgpack.packb({"v": SCHEMA_VERSION, "type": "NoSuchMessage", "body": {}}),
        msgpack.packb({"v": 99, "type": "Pose", "body": {}}),
        msgpack.packb({"v": SCHEMA_VERSION, "type": "Pose", "body": {"body": "agent1", "t": 0.0}}),
        encode(MValue(1, 0, 0.0, 1.0, 0.5, 0.5)),  # a real message on the wrong key
    ]
    n = 0
    for key in every_key:
        for payload in garbage:
            viewer.accept(key, payload)
            n += 1
    # well-formed messages on the wrong key or from the wrong sender
    viewer.accept(keys.telemetry(1), encode(Plan(1, 0, 0.0, 0.1, (0.0,), (0.0,))))
    viewer.accept(keys.plan(2), encode(Plan(1, 0, 0.0, 0.1, (0.0,), (0.0,))))
    viewer.accept(keys.pose("agent2"), encode(Pose("agent1", 0.0, 0.5, 2.3, 0.0)))
    viewer.accept(keys.clock(), encode(HumanCommand("c", 0.0, "agent 1 stop")))
    viewer.accept(keys.human_command(), encode(Clock(0.0, -1, 0.1)))
    # a task list that is not a list of task records: refused by the codec
    body = {"agent": 1, "t": 0.0, "tasks": "{{{"}
    viewer.accept(
        keys.tasks(1), msgpack.packb({"v": SCHEMA_VERSION, "type": "TaskList", "body": body})
    )
    assert viewer.drops.total == n + 6
    kinds = {kind for kind, _key in viewer.drops.counts()}
    assert {
        "malformed",
        "unknown_type",
        "unknown_version",
        "missing_field",
        "wrong_key",
        "wrong_type",
        "wrong_sender",
    } <= kinds
    assert not viewer.logger.mission_over
    # and real traffic still gets through
    viewer.accept(keys.pose("agent1"), encode(Pose("agent1", 0.0, 0.5, 2.3, 0.0)))
    viewer.accept(keys.clock(), encode(Clock(0.1, -1, 0.1)))
    assert viewer.logger.counts["Pose"] == 1
    assert viewer.logger.mission_over
    rec.flush()
    rec.disconnect()
    rows, _chunks, _static = read_rrd(rrd)
    assert rows["/world/agents/1/pose"] == 1


def test_task_lists_are_logged_when_the_tasks_change(scenario: Scenario, tmp_path: Path) -> None:
    rrd = tmp_path / "tasks.rrd"
    rec = make_recording("test-tasks", "test-tasks-recording")
    rec.save(rrd)
    logger = FleetLogger(scenario, rec)
    records = task_lists(scenario)[2]
    assert logger.log(TaskList(2, 0.0, as_records(records)))
    # agents republish when windows shift: the same uids again are not news
    shifted = [{**r, "window": [r["window"][0] + 5, r["window"][1] + 5]} for r in records]
    assert logger.log(TaskList(2, 5.0, as_records(shifted)))
    assert logger.tasks[2]["a2:s0"].window == (20.0, 35.0)
    follow = task_record(
        Task(
            "F",
            Predicate("reach", (3.2, 4.0), 0.6),
            75,
            90,
            origin="one agent follow me later",
            label="human",
            uid="script-2:s:0",
        )
    )
    assert logger.log(TaskList(2, 45.0, as_records([*records, follow])))
    assert logger.group_of(2, "script-2:s:0") == "soft_human"
    rec.flush()
    rec.disconnect()
    _rows, chunks, _static = read_rrd(rrd)
    texts = [t[0] for t in column(chunks["/log/events"], "TextLog:text")]
    assert len(texts) == 2
    assert texts[1].endswith("added F[75,90] human")


def test_hard_violations_brakes_and_deadlocks_are_shown(scenario: Scenario, tmp_path: Path) -> None:
    rrd = tmp_path / "hard.rrd"
    rec = make_recording("test-hard", "test-hard-recording")
    rec.save(rrd)
    logger = FleetLogger(scenario, rec)
    reason = "agent1 at 0.386 m (d_safe 0.4)"
    bad_steps = (3, 4)
    for k in range(8):
        t = round(0.1 * k, 6)
        for body, (x, y, th) in positions(scenario, k).items():
            assert logger.log(Pose(body, t, x, y, th))
        for a in scenario.agents:
            bad = a.id == 2 and k in bad_steps
            tel = Telemetry(
                agent=a.id,
                step=k,
                t=t,
                status="hard_violation" if bad else "ok",
                solve_ms=5.0,
                iterations=9,
                eps_h=0.0,
                eps_s=0.0,
                priority=a.id,
                m=10.0,
                b_hard=-0.014 if bad else 0.3,
                violation=reason if bad else "",
                safety="brake" if bad else "",
                yielding=1 if a.id == 3 else 0,
            )
            assert logger.log(tel)
        if k == 3:
            events = [
                HardViolation(t, 2, reason, -0.014),
                SafetyBrake(t, 2, "no safe command in the filter"),
                Deadlock(t, 2, (1, 3), 3, 1, "no progress for 5 s"),
                DroppedSlots(t, 2, 2, 1),
            ]
            for event in events:
                assert logger.log(event)
        if k == 6:
            assert logger.log(DeadlockResolved(t, 2, 3))
    rec.flush()
    rec.disconnect()
    rows, chunks, _static = read_rrd(rrd)
    # a 0/1 series per agent, one value per step
    flags = [v[0] for v in column(chunks["/stats/2/hard_violation"], "Scalars:scalars")]
    assert flags == [1.0 if k in bad_steps else 0.0 for k in range(8)]
    assert {v[0] for v in column(chunks["/stats/1/hard_violation"], "Scalars:scalars")} == {0.0}
    # on the map: a red ring labelled with the reason around agent 2 on its bad steps, cleared
    # on the step after
    ring = chunks["/world/agents/2/violation"]
    assert column(ring, "LineStrips2D:labels") == [[f"agent 2: {reason}"]] * len(bad_steps)
    assert sorted(column(ring, "step")) == [*bad_steps, bad_steps[-1] + 1]
    assert column(ring, "Clear:is_recursive") == [[False]]
    x, y, _ = positions(scenario, 3)["agent2"]
    strip = column(ring, "LineStrips2D:strips")[0][0]
    centre = [sum(p[i] for p in strip[:-1]) / (len(strip) - 1) for i in (0, 1)]
    assert centre == pytest.approx([x, y], abs=1e-3)
    assert "/world/agents/1/violation" not in rows and "/world/agents/3/violation" not in rows
    # the events in the log, at warning or error level
    texts = column(chunks["/log/events"], "TextLog:text")
    levels = column(chunks["/log/events"], "TextLog:level")
    logged = {t[0]: lv[0] for t, lv in zip(texts, levels, strict=True)}
    assert logged[f"agent 2 HARD VIOLATION: {reason} (b_hard -0.014)"] == "ERROR"
    assert logged["agent 2 braked, nothing safe to do: no safe command in the filter"] == "WARN"
    assert (
        logged["agent 2 deadlock with agents 1, 3: agent 3 yields (no progress for 5 s)"] == "WARN"
    )
    assert logged["agent 2 dropped CBF slots: 2 hard, 1 soft"] == "WARN"
    assert logged["agent 2 deadlock resolved (agent 3 yielded)"] == "INFO"


def test_a_large_fleet_is_drawn_at_a_shared_rate_and_violations_always(tmp_path):
    """``max_rate``: each body's poses, and each agent's plans and telemetry, are drawn at most
    that often per mission second; a step that broke a hard constraint and the one after it
    are drawn whatever the rate. A three-agent fleet at 10 Hz is drawn in full."""
    assert view_rate(3, 0.1) is None
    assert view_rate(16, 0.1) == pytest.approx(2.5)
    scenario = load_scenario(VINEYARD)
    rec = rr.RecordingStream("stlfleet-test-rate")
    rec.save(str(tmp_path / "rate.rrd"))
    logger = FleetLogger(scenario, rec, max_rate=2.5)
    for k in range(20):  # 2 s at 10 Hz
        t = 0.1 * k
        logger.log(Pose("agent1", t, 1.0 + 0.01 * k, 1.0, 0.0))
        bad = k == 7
        tel = Telemetry(
            agent=1,
            step=k,
            t=t,
            status="hard_violation" if bad else "ok",
            solve_ms=1.0,
            iterations=1,
            eps_h=0.0,
            eps_s=0.0,
            priority=1,
            m=10.0,
            b_hard=-0.01 if bad else 0.3,
            violation="pole1" if bad else "",
        )
        logger.log(tel)
    rec.flush()
    assert logger.counts["Pose"] == 5  # t = 0, 0.4, 0.8, 1.2, 1.6
    assert logger.thinned["Pose"] == 15
    assert logger.counts["Telemetry"] == 7  # the same five, plus steps 7 and 8
    assert logger.thinned["Telemetry"] == 13
