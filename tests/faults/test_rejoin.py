"""Death, reallocation and rejoin on real processes (``stlfleet run``, lockstep): agent 2 wins
"one agent follow me later" at 45 s (Algorithm 1), is SIGKILLed at 47 s and started again
right away. Agents 1 and 3 see it go at once (its liveliness token vanishes) and re-run Algorithm 1
with the same eq. 35 bids: the lowest live bid takes the follow-me, and the events say so. The
restarted agent rejoins with its scenario tasks, asks its neighbours' ledgers and takes back the
named command "agent 1 and 2 go to my position now" it had accepted before the kill: its final
task list (``tasks.json``) holds that task with the window it had before (the one agent 1, also
named, holds), met on the trajectories; the re-allocated follow-me stays with its new winner
only. No collision."""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from stlfleet.launcher.run import Child, run_fleet
from stlfleet.planner.scenario import load_scenario
from stlfleet.runtime import PARENT_ENV
from tests.faults.artefacts import closest, events, paths, telemetry

ROOT = Path(__file__).resolve().parents[2]
VINEYARD = ROOT / "scenarios" / "vineyard.toml"
pytestmark = [pytest.mark.network, pytest.mark.scenario]

KILL_AT, RESTART_AT, STEPS = 470, 472, 640  # ≥ 150 steps for the restart (~4 s)
# lockstep at most twice real time: a restarted process takes 1–2 s of wall time to come up,
# and the named task it takes back must still be reachable within its window [45, 60] s
MAX_SPEED = "2"


def test_a_dead_winner_is_replaced_and_the_restarted_agent_rejoins(tmp_path: Path) -> None:
    sc = load_scenario(VINEYARD)
    handles: dict[str, Child] = {}
    done: dict[str, float] = {}
    env = dict(os.environ, PYTHONUNBUFFERED="1", **{PARENT_ENV: str(os.getpid())})

    def progress(step: int, _n: int) -> None:
        kid = handles.get("agent2")
        if kid is None or kid.proc is None:
            return
        if step >= KILL_AT and "kill" not in done:
            os.kill(kid.proc.pid, signal.SIGKILL)
            kid.proc.wait()
            done["kill"] = time.time()
        elif step >= RESTART_AT and "kill" in done and "start" not in done:
            kid.start(env)
            done["start"] = time.time()

    summary = run_fleet(
        VINEYARD,
        sc,
        tmp_path,
        steps=STEPS,
        record=False,
        progress=progress,
        on_start=lambda kids: handles.update({k.name: k for k in kids}),
        extra_args={"sim": ["--max-speed", MAX_SPEED]},
    )
    assert "start" in done, "agent 2 was not restarted"
    assert "failure" not in summary, summary.get("failure")
    evs = events(tmp_path)
    first = [e for e in evs if e["kind"] == "allocation" and "re-allocated" not in e["text"]]
    follow = [e for e in first if "follow" in e["text"]]
    assert follow and all(tuple(e["winners"]) == (2,) for e in follow), follow
    bids = {int(k): v for k, v in follow[0]["bids"].items()}
    expected = min((a for a in bids if a != 2), key=lambda a: bids[a])
    # (the end of the mission, processes leaving one by one, is not looked at)
    again = [
        e
        for e in evs
        if e["kind"] == "allocation"
        and "re-allocated" in e["text"]
        and e["t"] < (STEPS - 20) * sc.dt
    ]
    assert {e["agent"] for e in again} == {1, 3}, again
    assert all(tuple(e["winners"]) == (expected,) for e in again), again
    assert all(e["wall"] - done["kill"] < 2.0 for e in again)  # seen at once
    took = [e for e in evs if e["kind"] == "tasks_updated" and e["agent"] == expected]
    # it took the follow-me (placed after its own work, "later") once agent 2 was gone
    assert any(e["took_soft"] and e["added"] and e["wall"] > done["kill"] for e in took), took
    joined = [
        e
        for e in evs
        if e["kind"] == "neighbour_joined" and e["neighbour"] == 2 and e["wall"] > done["start"]
    ]
    assert {e["agent"] for e in joined} == {1, 3}
    steps2 = [r["step"] for r in telemetry(tmp_path) if r["agent"] == 2]
    assert max(steps2) == STEPS - 1 and any(s > RESTART_AT for s in steps2)
    recovered = _took_back_the_named_command(tmp_path, evs, follow[0]["command_id"], done)
    c = closest(sc, tmp_path)
    realloc = max(e["wall"] for e in again) - done["kill"]
    rejoin = max(e["wall"] for e in joined) - done["start"]
    print(
        f"re-allocated to agent {expected} (bids {bids}) {realloc:.2f} s after the kill; "
        f"rejoined {rejoin:.2f} s after the restart; took back its human tasks "
        f"{recovered:.2f} s after the restart; closest {c}"
    )
    assert c["agent"] >= sc.agent_safe and c["pole"] >= 0.4, c
    assert c["human"] >= sc.human.safe_distance, c


def _took_back_the_named_command(
    out: Path, evs: list[dict], follow_id: str, done: dict[str, float]
) -> float:
    """Agent 2's named task is in its final task list with its original window and was met;
    the follow-me's soft part is held by one agent only. Returns the s from the restart to the
    ``tasks_recovered`` event."""
    named = next(e for e in evs if e["kind"] == "command_sent" and "agent 1 and 2" in e["text"])
    cid = named["command_id"]
    before = [
        e
        for e in evs
        if e["kind"] == "tasks_updated"
        and e["agent"] == 2
        and e["command_id"] == cid
        and e["wall"] < done["kill"]
    ]
    assert before and before[0]["took_soft"] and before[0]["added"], before
    (rec,) = [e for e in evs if e["kind"] == "tasks_recovered" and e["agent"] == 2]
    assert rec["wall"] > done["start"] and set(rec["witnesses"]) == {1, 3}, rec
    assert cid in rec["commands"] and cid in rec["took"] and follow_id not in rec["took"], rec
    assert set(before[0]["added"]) <= set(rec["restored"]), (before, rec)  # the same windows
    tasks = {int(a): rs for a, rs in json.loads((out / "tasks.json").read_text())["agents"].items()}
    mine = [r for r in tasks[2] if r["uid"].startswith(f"{cid}:s:")]
    ref = {r["uid"]: r for r in tasks[1] if r["uid"].startswith(f"{cid}:s:")}  # agent 1's copy
    assert mine and all(r["window"] == ref[r["uid"]]["window"] for r in mine), (mine, ref)
    assert [r["uid"] for r in tasks[2]].count(mine[0]["uid"]) == 1  # not twice
    # met, judged on the raw trajectory: inside the goal disc at a sample within the window
    track = paths(out)["agent2"]
    for r in mine:
        a, b = r["window"]
        centre, radius = r["predicate"]["center"], r["predicate"]["radius"]
        inside = track[(track[:, 0] >= a) & (track[:, 0] <= b)]
        gap = float(np.min(np.hypot(inside[:, 1] - centre[0], inside[:, 2] - centre[1])))
        assert gap <= radius and r["satisfied"], (r, gap)
    holders = [
        a
        for a, rs in tasks.items()
        if any(r["uid"].startswith(f"{follow_id}:") and not r["hard"] for r in rs)
    ]
    assert len(holders) == 1 and holders != [2], holders
    return rec["wall"] - done["start"]
