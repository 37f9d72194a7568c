"""What every benchmark writes next to the figures it prints: one JSON document with the
machine it ran on; and a probe of how fast that machine plans at the moment of a run."""

from __future__ import annotations

import json
import platform
import statistics
import tempfile
from pathlib import Path
from typing import Any


def write_json(path: Path, doc: dict[str, Any]) -> None:
    """Write ``doc`` to ``path`` as indented JSON, after the machine and processor it was
    measured on, and say so."""
    path.parent.mkdir(parents=True, exist_ok=True)
    machine = {"machine": platform.platform(), "processor": platform.processor()}
    path.write_text(json.dumps({**machine, **doc}, indent=1))
    print(f"wrote {path}")


def speed_probe(steps: int = 40) -> float:
    """How fast this machine plans right now: the median over agents of the in-process agent
    step p50 (ms) of ``steps`` lockstep steps of the bundled vineyard (``stlfleet simulate``,
    about a second). A shared machine's speed swings by 2× and more with its host's load; a
    benchmark records the probe next to each figure, so figures measured minutes apart can be
    told apart by the speed they were measured at. It times the planner's own work, not a
    stand-in for it."""
    from stlfleet.planner.scenario import load_scenario
    from stlfleet.scenarios import resolve
    from stlfleet.sim.inprocess import simulate

    sc = load_scenario(resolve("vineyard"))
    with tempfile.TemporaryDirectory() as tmp:
        summary = simulate(sc, Path(tmp) / "probe", steps=steps)
    agents = summary["agents"]
    return statistics.median(a["step_ms"]["p50"] for a in agents.values())
