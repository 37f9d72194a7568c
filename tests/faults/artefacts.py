"""Reading a run's artefacts in fault tests: trajectories, events, telemetry, and the closest
distances judged from the raw trajectories and the scenario file."""

from __future__ import annotations

import csv
import json
from collections import defaultdict
from pathlib import Path

import numpy as np

from stlfleet.planner.scenario import Scenario


def events(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]


def telemetry(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "telemetry.jsonl").read_text().splitlines()]


def paths(out: Path) -> dict[str, np.ndarray]:
    """Body → (n, 3) rows of (t, x, y), in time order."""
    rows: dict[str, list[tuple[float, float, float]]] = defaultdict(list)
    with open(out / "trajectories.csv", newline="") as f:
        for r in csv.DictReader(f):
            rows[r["body"]].append((float(r["t"]), float(r["x"]), float(r["y"])))
    return {b: np.asarray(sorted(v)) for b, v in rows.items()}


def closest(sc: Scenario, out: Path) -> dict[str, float]:
    """The closest approach of any robot to a pole, another robot and the person (m), from
    the trajectories (robots compared at the same sample times)."""
    p = paths(out)
    robots = [a.body for a in sc.agents]
    poles = np.asarray([o.center for o in sc.obstacles])
    n = min(len(p[b]) for b in robots)
    pole = min(
        float(np.linalg.norm(p[b][:, None, 1:] - poles[None], axis=-1).min()) for b in robots
    )
    agent = min(
        float(np.linalg.norm(p[a][:n, 1:] - p[b][:n, 1:], axis=-1).min())
        for i, a in enumerate(robots)
        for b in robots[i + 1 :]
    )
    human = sc.human.body if sc.human is not None else None
    person = (
        min(float(np.linalg.norm(p[b][:n, 1:] - p[human][:n, 1:], axis=-1).min()) for b in robots)
        if human in p
        else float("inf")
    )
    return {"pole": pole, "agent": agent, "human": person}


def speed(track: np.ndarray) -> np.ndarray:
    """(n − 1, 2) rows of (t, speed in m/s) between successive samples."""
    dt = np.diff(track[:, 0])
    v = np.linalg.norm(np.diff(track[:, 1:], axis=0), axis=1) / np.where(dt > 0, dt, np.inf)
    return np.c_[track[1:, 0], v]
