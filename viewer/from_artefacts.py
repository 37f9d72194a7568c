"""Replay a finished stlfleet run's artefacts into a Rerun recording (post-mortems, reports).

A run directory (``stlfleet simulate`` / ``stlfleet run``, see ``sim.artefacts``) holds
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
"""

from __future__ import annotations

import csv
import json
import math
from collections import defaultdict
from collections.abc import Callable, Iterator, Mapping
from dataclasses import fields
from datetime import timedelta
from pathlib import Path
from typing import Any

import rerun as rr
from stlfleet.planner.scenario import Scenario, load_scenario
from stlfleet.protocol.messages import Clock, Pose, TaskList, Telemetry
from stlfleet.viewer.blueprint import fleet_blueprint
from stlfleet.viewer.live import FleetLogger, make_recording

__all__ = ["read_task_lists", "rrd_from_artefacts"]

_TELEMETRY_FIELDS = {f.name for f in fields(Telemetry)}


def _number(v: Any) -> float:
    """A JSON number of the artefacts (``sim.artefacts._jsonable``: NaN → null, ±inf → text)."""
    if v is None:
        return math.nan
    if v == "inf":
        return math.inf
    if v == "-inf":
        return -math.inf
    return float(v)


def _telemetry(row: Mapping[str, Any]) -> Telemetry:
    """A ``telemetry.jsonl`` row as the Telemetry it was; fields a row lacks (files written
    before ``violation``, ``safety`` and ``yielding`` were recorded) take their defaults."""
    kw = {k: v for k, v in row.items() if k in _TELEMETRY_FIELDS}
    for name in ("t", "solve_ms", "eps_h", "eps_s", "m", "b_hard", "step_ms", "exchange_ms"):
        if name in kw:
            kw[name] = _number(kw[name])
    kw["cbf"] = {str(k): _number(v) for k, v in dict(kw.get("cbf") or {}).items()}
    for name in ("status", "fallback", "violation", "safety"):
        if name in kw:
            kw[name] = "" if kw[name] is None else str(kw[name])
    if "yielding" in kw:
        kw["yielding"] = int(kw["yielding"] or 0)
    return Telemetry(**kw)


def read_task_lists(
    run_dir: str | Path, scenario: Scenario, events: list[dict[str, Any]] | None = None
) -> dict[int, list[dict[str, Any]]]:
    """Every agent's final task records from ``tasks.json``, each with its ``uid`` (restored
    when missing: ``obstacle:<name>``, ``human:avoid``, ``a<i>:s<k>``, and ``<command>:s|h:<k>``
    for the tasks of the human command whose text is the record's origin)."""
    path = Path(run_dir) / "tasks.json"
    if not path.is_file():
        return {}
    data = json.loads(path.read_text())
    agents = data.get("agents", {}) if isinstance(data, dict) else {}
    command_ids: dict[str, str] = {}
    for e in events or []:
        if e.get("text") and e.get("command_id"):
            command_ids.setdefault(str(e["text"]), str(e["command_id"]))
    obstacles = {o.name for o in scenario.obstacles}
    out: dict[int, list[dict[str, Any]]] = {}
    for aid_text, records in agents.items():
        aid = int(aid_text)
        soft_k = 0
        cmd_k: dict[tuple[str, str], int] = defaultdict(int)
        fixed = []
        for rec in records:
            rec = dict(rec)
            if not rec.get("uid"):
                label, hard = str(rec.get("label", "")), bool(rec.get("hard"))
                origin = str(rec.get("origin", "scenario"))
                body = (rec.get("predicate") or {}).get("body")
                if origin == "scenario":
                    if hard and label in obstacles:
                        rec["uid"] = f"obstacle:{label}"
                    elif hard and body is not None:
                        rec["uid"] = f"{body}:avoid"
                    elif not hard:
                        rec["uid"] = f"a{aid}:s{soft_k}"
                        soft_k += 1
                elif origin in command_ids:
                    part = "h" if hard else "s"
                    cid = command_ids[origin]
                    rec["uid"] = f"{cid}:{part}:{cmd_k[(cid, part)]}"
                    cmd_k[(cid, part)] += 1
            fixed.append(rec)
        out[aid] = fixed
    return out


def _jsonl(path: Path) -> Iterator[dict[str, Any]]:
    if not path.is_file():
        return
    with path.open() as f:
        for line in f:
            line = line.strip()
            if line:
                try:
                    row = json.loads(line)
                except ValueError:
                    continue
                if isinstance(row, dict):
                    yield row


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
    recording path and id, and the logger's drop counts.
    """
    run = Path(run_dir)
    if scenario is None:
        scenario = run / "scenario.toml"
    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    out = Path(out_rrd) if out_rrd is not None else run / "run.rrd"
    out.parent.mkdir(parents=True, exist_ok=True)

    events = list(_jsonl(run / "events.jsonl"))
    items: list[tuple[float, int, int, Callable[[FleetLogger], Any]]] = []
    seq = 0

    def add(t: float, rank: int, fn: Callable[[FleetLogger], Any]) -> None:
        nonlocal seq
        items.append((t, rank, seq, fn))
        seq += 1

    for aid, records in read_task_lists(run, sc, events).items():
        msg = TaskList(aid, 0.0, json.dumps(records))
        add(-1.0, 0, lambda lg, m=msg: lg.log(m))
    traj = run / "trajectories.csv"
    if traj.is_file():
        with traj.open(newline="") as f:
            for row in csv.DictReader(f):
                try:
                    pose = Pose(
                        row["body"],
                        float(row["t"]),
                        float(row["x"]),
                        float(row["y"]),
                        float(row["theta"]),
                    )
                except (KeyError, TypeError, ValueError):
                    continue
                add(pose.t, 1, lambda lg, m=pose: lg.log(m))
    for row in _jsonl(run / "telemetry.jsonl"):
        try:
            tel = _telemetry(row)
        except (TypeError, ValueError):
            continue
        add(tel.t, 3, lambda lg, m=tel: lg.log(m))
    for e in events:
        kind = str(e.get("kind", "event"))
        t = _number(e.get("t", 0.0))
        agent = e.get("agent")
        detail = {k: v for k, v in e.items() if k not in ("kind", "t", "agent")}
        add(
            t,
            2,
            lambda lg, k=kind, a=agent, t=t, d=detail: lg.log_event(
                k, int(a) if isinstance(a, int) else None, t, d
            ),
        )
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
    logger = FleetLogger(sc, rec, wall_clock=False)
    try:
        for _t, _rank, _seq, fn in items:
            fn(logger)
        logger.log(Clock(max(t_end, 0.0), -1, sc.dt))
    finally:
        rec.flush()
        rec.disconnect()
    return {
        "rrd": str(out),
        "recording_id": rec.get_recording_id(),
        "counts": dict(logger.counts),
        "events": len(events),
        "drops": {f"{k}:{key}": n for (k, key), n in logger.drops.counts().items()},
    }
