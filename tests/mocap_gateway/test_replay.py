"""The stlfleet replay source: a tiny ``trajectories.csv`` (the format ``stlfleet simulate``
writes) played at a speed factor, looped, with unreadable rows reported as drops."""

from __future__ import annotations

import math
import threading
import time
from pathlib import Path

import pytest

from stlfleet.mocap_gateway.gateway import PoseFilter
from stlfleet.mocap_gateway.replay import ReplaySource, read_trajectories
from stlfleet.mocap_gateway.sources import MocapSample, SourceDrop, SourceItem
from stlfleet.planner.scenario import Arena
from stlfleet.protocol.messages import Pose

STEPS = 5  # t = 0.0 .. 0.4, dt = 0.1


def write_csv(path: Path, *, bad_row: bool = False) -> Path:
    lines = ["t,body,x,y,theta"]
    for k in range(STEPS):
        t = 0.1 * k
        lines.append(f"{t:.3f},agent1,{0.5 + 0.01 * k:.5f},2.30000,{0.1 * k:.5f}")
        lines.append(f"{t:.3f},human,3.50000,4.40000,-2.00000")
        if bad_row and k == 2:
            lines.append("oops,agent1,1,1,0")
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def play(src: ReplaySource, limit: int | None = None) -> tuple[list[SourceItem], list[float]]:
    stop = threading.Event()
    items: list[SourceItem] = []
    stamps: list[float] = []
    for item in src.samples(stop):
        if item is None:
            continue
        items.append(item)
        stamps.append(time.monotonic())
        if limit is not None and len(items) >= limit:
            stop.set()
    return items, stamps


def test_read_trajectories(tmp_path: Path) -> None:
    rows, bad = read_trajectories(write_csv(tmp_path / "t.csv", bad_row=True))
    assert len(rows) == 2 * STEPS
    assert [r.t for r in rows] == sorted(r.t for r in rows)
    assert rows[0].body == "agent1" and rows[1].body == "human"
    assert len(bad) == 1 and bad[0].reason == "bad_row" and "line 8" in bad[0].detail


@pytest.mark.parametrize(
    ("text", "message"),
    [("t,body,x,y\n0,agent1,1,1\n", "missing column"), ("", "missing column")],
)
def test_unusable_replay_files_are_refused(tmp_path: Path, text: str, message: str) -> None:
    p = tmp_path / "bad.csv"
    p.write_text(text, encoding="utf-8")
    with pytest.raises(ValueError, match=message):
        ReplaySource(p)
    with pytest.raises(ValueError, match="cannot read"):
        ReplaySource(tmp_path / "missing.csv")
    with pytest.raises(ValueError, match="speed"):
        ReplaySource(write_csv(tmp_path / "ok.csv"), speed=0)


@pytest.mark.timeout(15)
def test_replay_plays_in_real_time_times_the_speed_factor(tmp_path: Path) -> None:
    src = ReplaySource(write_csv(tmp_path / "t.csv", bad_row=True), speed=2.0)
    items, stamps = play(src)
    drops = [i for i in items if isinstance(i, SourceDrop)]
    samples = [i for i in items if isinstance(i, MocapSample)]
    assert len(drops) == 1 and len(samples) == 2 * STEPS
    sample_stamps = [s for s, i in zip(stamps, items, strict=True) if isinstance(i, MocapSample)]
    wall = sample_stamps[-1] - sample_stamps[0]
    assert wall == pytest.approx(0.4 / 2.0, abs=0.08)  # 0.4 s of recording at 2×
    assert [s.t for s in samples] == pytest.approx([0.1 * (k // 2) for k in range(2 * STEPS)])

    f = PoseFilter(arena=Arena(3.8, 4.6))
    poses = [f.accept(s) for s in samples]
    assert all(isinstance(p, Pose) for p in poses)
    last = [p for p in poses if isinstance(p, Pose) and p.body == "agent1"][-1]
    assert (last.t, last.x, last.y, last.theta) == pytest.approx((0.4, 0.54, 2.3, 0.4))
    human = next(p for p in poses if isinstance(p, Pose) and p.body == "human")
    assert human.theta == pytest.approx(-2.0)


@pytest.mark.timeout(15)
def test_replay_loops_with_increasing_time(tmp_path: Path) -> None:
    src = ReplaySource(write_csv(tmp_path / "t.csv"), speed=math.inf, loop=True)
    items, _ = play(src, limit=3 * 2 * STEPS)
    samples = [i for i in items if isinstance(i, MocapSample) and i.body == "agent1"]
    times = [s.t for s in samples]
    assert times == pytest.approx([0.1 * k for k in range(3 * STEPS)])
    f = PoseFilter(arena=Arena(3.8, 4.6), max_speed=10.0)
    assert all(isinstance(f.accept(s), Pose) for s in samples[:STEPS])


@pytest.mark.timeout(15)
def test_replay_stops_promptly(tmp_path: Path) -> None:
    src = ReplaySource(write_csv(tmp_path / "t.csv"), speed=0.05)  # 8 s long
    stop = threading.Event()
    t0 = time.monotonic()
    got = 0
    for item in src.samples(stop):
        got += isinstance(item, MocapSample)
        if time.monotonic() - t0 > 0.3:
            stop.set()
    assert time.monotonic() - t0 < 1.0
    assert got == 2  # only the t = 0 rows were due
