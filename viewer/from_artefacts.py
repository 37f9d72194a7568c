"""Replay a finished stlfleet run's artefacts into a Rerun recording (post-mortems, reports).

A run directory (``stlfleet simulate`` / ``stlfleet run``, see ``runlog.write``) holds
``trajectories.csv`` (poses every Δt), ``telemetry.jsonl`` (every agent step, with its hard
violations, safety layer and yielding), ``events.jsonl`` (commands, allocations, acks, priority
changes, fallbacks, hard violations, brakes, deadlocks) and ``tasks.json`` (every agent's final
task list). They are turned back into the messages the fleet published and fed, in
mission-time order, through the same :class:`viewer.live.FleetLogger` as a live viewer, so the
``.rrd`` has the live layout and the default blueprint.

Not in the artefacts, hence not in a replay: the predicted plans and safe tunnels
(``world/agents/<id>/plan|tunnel``), bids as separate messages (the allocation events carry
them) and the ``wall`` timeline. ``tasks.json`` records written before uids were recorded get
their uid back from the scenario's and allocation's uid patterns, so the CBFs are grouped by
their records.

The files are read with :mod:`runlog.read`, leniently: a missing file replays as an empty one
and a line that does not read (the cut last line of a run killed halfway) is skipped and listed
in the result's ``skipped``.
"""

from __future__ import annotations

import dataclasses
from collections import defaultdict
from collections.abc import Callable, Iterable, Sequence
from datetime import timedelta
from pathlib import Path
from typing import Any

import rerun as rr

from stlfleet.planner.scenario import Scenario, load_scenario
from stlfleet.protocol.events import RunEvent
from stlfleet.protocol.messages import Clock, Pose, TaskList, Telemetry
from stlfleet.protocol.records import TaskRecord
from stlfleet.runlog.read import read_events, read_tasks, read_telemetry, read_trajectories
from stlfleet.viewer.blueprint import fleet_blueprint
from stlfleet.viewer.live import SCALAR_BATCH, FleetLogger, make_recording

__all__ = ["read_task_lists", "rrd_from_artefacts"]


def read_task_lists(
    run_dir: str | Path, scenario: Scenario, events: Iterable[RunEvent] = ()
) -> dict[int, tuple[TaskRecord, ...]]:
    """Every agent's final task records from ``tasks.json`` (none when the file is missing),
    each with its ``uid`` (restored when missing: ``obstacle:<name>``, ``human:avoid``,
    ``a<i>:s<k>``, and ``<command>:s|h:<k>`` for the tasks of the human command whose text is
    the record's origin, its id from ``events``)."""
    path = Path(run_dir) / "tasks.json"
    if not path.is_file():
        return {}
    command_ids: dict[str, str] = {}
    for e in events:
        text, cid = getattr(e, "text", ""), getattr(e, "command_id", "")
        if text and cid:
            command_ids.setdefault(text, cid)
    obstacles = {o.name for o in scenario.obstacles}
    return {
        aid: _with_uids(aid, records, obstacles, command_ids)
        for aid, records in read_tasks(path).items()
    }


def _with_uids(
    aid: int, records: Sequence[TaskRecord], obstacles: set[str], command_ids: dict[str, str]
) -> tuple[TaskRecord, ...]:
    soft_k = 0
    cmd_k: dict[tuple[str, str], int] = defaultdict(int)
    fixed = []
    for rec in records:
        uid = rec.uid
        if not uid and rec.origin in ("scenario", ""):
            body = rec.predicate.body
            if rec.hard and rec.label in obstacles:
                uid = f"obstacle:{rec.label}"
            elif rec.hard and body is not None:
                uid = f"{body}:avoid"
            elif not rec.hard:
                uid = f"a{aid}:s{soft_k}"
                soft_k += 1
        elif not uid and rec.origin in command_ids:
            part = "h" if rec.hard else "s"
            cid = command_ids[rec.origin]
            uid = f"{cid}:{part}:{cmd_k[(cid, part)]}"
            cmd_k[(cid, part)] += 1
        fixed.append(dataclasses.replace(rec, uid=uid))
    return tuple(fixed)


def _read(read: Callable[..., Any], path: Path, empty: Any, skipped: list[str]) -> Any:
    """``read(path)`` leniently (a run killed halfway may end in a cut line), ``empty`` when the
    file is missing."""
    return read(path, lenient=True, skipped=skipped) if path.is_file() else empty


def _replay_items(
    run: Path, sc: Scenario, skipped: list[str]
) -> list[tuple[float, int, int, Callable[[FleetLogger], Any]]]:
    """What to feed the logger, as (mission time, rank, sequence, call): task lists first, then
    per time poses, events and telemetry, each in file order."""
    events: list[RunEvent] = _read(read_events, run / "events.jsonl", [], skipped)
    items: list[tuple[float, int, int, Callable[[FleetLogger], Any]]] = []

    def add(t: float, rank: int, fn: Callable[[FleetLogger], Any]) -> None:
        items.append((t, rank, len(items), fn))

    for aid, records in read_task_lists(run, sc, events).items():
        msg = TaskList(aid, 0.0, records)
        add(-1.0, 0, lambda lg, m=msg: lg.log(m))
    trajectories = _read(read_trajectories, run / "trajectories.csv", {}, skipped)
    for body, samples in trajectories.items():
        for t, x, y, theta in samples:
            pose = Pose(body, float(t), float(x), float(y), float(theta))
            add(pose.t, 1, lambda lg, m=pose: lg.log(m))
    steps: list[Telemetry] = _read(read_telemetry, run / "telemetry.jsonl", [], skipped)
    for tel in steps:
        add(tel.t, 3, lambda lg, m=tel: lg.log(m))
    for e in events:
        add(e.t, 2, lambda lg, e=e: lg.log_event(e))
    return items


def rrd_from_artefacts(
    run_dir: str | Path,
    scenario: Scenario | str | Path | None = None,
    out_rrd: str | Path | None = None,
    *,
    recording_id: str | None = None,
) -> dict[str, Any]:
    """Replay the run in ``run_dir`` through :class:`FleetLogger` into ``out_rrd``.

    ``scenario``: the run's scenario (object or TOML path; default ``run_dir/scenario.toml``);
    ``out_rrd``: default ``run_dir/run.rrd``. Returns what was replayed: message counts, the
    recording path and id, the logger's drop counts and the artefact lines skipped (as
    :class:`runlog.read.RunLogError` messages).
    """
    run = Path(run_dir)
    if scenario is None:
        scenario = run / "scenario.toml"
    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    out = Path(out_rrd) if out_rrd is not None else run / "run.rrd"
    out.parent.mkdir(parents=True, exist_ok=True)

    skipped: list[str] = []
    items = _replay_items(run, sc, skipped)
    items.sort(key=lambda it: (it[0], it[1], it[2]))
    t_end = max((it[0] for it in items), default=0.0)

    rec = make_recording(
        sc.name,
        recording_id or f"stlfleet:replay:{run.resolve()}",
        batcher_config=rr.ChunkBatcherConfig(
            flush_tick=timedelta(seconds=60), flush_num_bytes=64 << 20
        ),
    )
    blueprint = fleet_blueprint(sc)
    rec.save(out, default_blueprint=blueprint)
    rec.send_blueprint(blueprint, make_active=True, make_default=True)
    logger = FleetLogger(sc, rec, wall_clock=False, scalar_batch=SCALAR_BATCH)
    try:
        for _t, _rank, _seq, fn in items:
            fn(logger)
        logger.log(Clock(max(t_end, 0.0), -1, sc.dt))
    finally:
        logger.flush()
        rec.flush()
        rec.disconnect()
    return {
        "rrd": str(out),
        "recording_id": rec.get_recording_id(),
        "counts": dict(logger.counts),
        "events": sum(1 for it in items if it[1] == 2),
        "skipped": skipped,
        "drops": {f"{k}:{key}": n for (k, key), n in logger.drops.counts().items()},
    }
