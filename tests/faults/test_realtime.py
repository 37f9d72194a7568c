"""Real time on real processes (``stlfleet run --realtime``): agent 2's process is paused for
0.8 s mid-run (SIGSTOP, then SIGCONT — a machine starved of CPU). Its overrun steps and the clock
steps it missed are counted in its telemetry and in ``summary.json`` as ``deadline_misses``, and
it does not drift: it picks up the current clock step and ends on the last one with the others."""

from __future__ import annotations

import itertools
import os
import signal
import threading
import time
from pathlib import Path

import pytest

from stlfleet.launcher.run import Child, run_fleet
from stlfleet.planner.scenario import load_scenario
from tests.faults.artefacts import telemetry

ROOT = Path(__file__).resolve().parents[2]
VINEYARD = ROOT / "scenarios" / "vineyard.toml"
pytestmark = [pytest.mark.network, pytest.mark.scenario]

STEPS, PAUSE_AT, PAUSE = 90, 40, 0.8


def test_an_overrun_is_counted_and_the_loop_does_not_drift(tmp_path: Path) -> None:
    sc = load_scenario(VINEYARD)
    handles: dict[str, Child] = {}
    paused: dict[str, float] = {}

    def resume(pid: int) -> None:
        os.kill(pid, signal.SIGCONT)
        paused["cont"] = time.time()

    seen: dict[int, float] = {}

    def progress(step: int, _n: int) -> None:
        seen.setdefault(step, time.monotonic())
        kid = handles.get("agent2")
        if step >= PAUSE_AT and not paused and kid is not None and kid.proc is not None:
            os.kill(kid.proc.pid, signal.SIGSTOP)
            paused["stop"], paused["step"] = time.time(), step
            threading.Timer(PAUSE, resume, args=(kid.proc.pid,)).start()

    summary = run_fleet(
        VINEYARD,
        sc,
        tmp_path,
        realtime=True,
        steps=STEPS,
        record=False,
        progress=progress,
        on_start=lambda kids: handles.update({k.name: k for k in kids}),
    )
    assert paused.get("cont"), "agent 2 was not paused"
    assert "failure" not in summary and "ended_early" not in summary, summary
    misses = {a: s["deadline_misses"] for a, s in summary["agents"].items()}
    # 0.8 s paused at Δt = 0.1 s: the step it was in overran and ~7 clock steps went by
    assert misses["2"] >= 6, misses
    rows = [r for r in telemetry(tmp_path) if r["agent"] == 2]
    assert max(r["deadline_misses"] for r in rows) == misses["2"]
    steps = [r["step"] for r in rows]
    # a loaded machine may also make it skip a step or two while the fleet starts; the pause's
    # skip is the one from the step it was paused in on
    after = [s for s in steps if s >= paused["step"] - 3]
    gaps = [b - a for a, b in itertools.pairwise(after) if b - a > 1]
    # it skipped to the current step, with no backlog: at most one step in between, whose clock
    # came in while the later ones were still on their way (the pause stopped its network
    # threads too)
    assert gaps and len(gaps) <= 2 and sum(g - 1 for g in gaps) >= 6, steps
    assert steps[-1] >= STEPS - 2  # and ended with the fleet: no drift
    # the fleet clock kept to the wall clock through the pause (the launcher sees it late by
    # its polling period at most)
    first, last = min(seen), max(seen)
    span = seen[last] - seen[first]
    assert span == pytest.approx((last - first) * sc.dt, abs=0.3), (first, last, span)
    print(
        f"deadline misses {misses}; agent 2 gaps {gaps}; clock {last - first} steps in {span:.2f} s"
    )
