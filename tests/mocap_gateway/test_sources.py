"""Building blocks of the stlfleet mocap gateway's sources: the feed → mission clock mapping,
the relay from a reader thread's inbox, and RawPose → sample."""

from __future__ import annotations

import itertools
import threading
import time

import pytest

from stlfleet.mocap_gateway.sources import (
    MissionClock,
    MocapSample,
    SourceClock,
    SourceDrop,
    relay,
)
from stlfleet.protocol.inbox import Inbox
from stlfleet.protocol.messages import RawPose


class FakeClock:
    def __init__(self, now: float = 100.0) -> None:
        self.now = now

    def __call__(self) -> float:
        return self.now


def test_source_clock_keeps_the_feeds_spacing() -> None:
    mission = FakeClock(100.0)
    clock = SourceClock(mission)
    assert clock(5.0) == pytest.approx(100.0)  # anchored: feed time 5.0 is mission time 100.0
    mission.now = 100.013  # network jitter does not leak into the stamps
    assert clock(5.01) == pytest.approx(100.01)
    mission.now = 100.021
    assert clock(5.02) == pytest.approx(100.02)


def test_source_clock_delayed_frame_keeps_its_time_and_nothing_goes_back() -> None:
    mission = FakeClock(100.0)
    clock = SourceClock(mission, resync=0.25, lag_samples=50)
    clock(0.0)
    mission.now = 100.41  # a 0.4 s hiccup: the frame of feed time 0.01 arrives late
    assert clock(0.01) == pytest.approx(100.01)
    stamps = [clock(0.01 + 0.01 * k) for k in range(1, 10)]  # the burst that follows
    mission.now = 100.5
    stamps += [clock(0.5)]
    assert all(b > a for a, b in itertools.pairwise(stamps))
    assert stamps[-1] == pytest.approx(100.5)
    assert clock.resyncs == 0


def test_source_clock_never_stamps_the_future() -> None:
    mission = FakeClock(100.0)
    clock = SourceClock(mission)
    mission.now = 100.2
    clock(0.0)  # the first frame was 0.2 s late: anchored too late
    mission.now = 100.21
    assert clock(0.2) == pytest.approx(100.21)  # would be 100.4: pulled down to now
    mission.now = 100.31
    assert clock(0.3) == pytest.approx(100.31)


def test_source_clock_resyncs_after_a_sustained_lag() -> None:
    mission = FakeClock(0.0)
    clock = SourceClock(mission, resync=0.25, lag_samples=5)
    clock(0.0)
    mission.now = 10.0  # the feed's clock runs slow (or the feed paused): 10 s behind
    stamps = [clock(0.01 * k) for k in range(1, 6)]
    assert stamps[:4] == pytest.approx([0.01, 0.02, 0.03, 0.04])
    assert stamps[4] == pytest.approx(10.0)
    assert clock.resyncs == 1
    clock.reset()
    assert clock(1000.0) == pytest.approx(10.0)


def test_mission_clock_counts_from_its_start() -> None:
    clock = MissionClock(time.time() - 5.0)
    assert clock() == pytest.approx(5.0, abs=0.5)
    assert MissionClock()() == pytest.approx(0.0, abs=0.5)


def test_relay_converts_items_ticks_when_idle_and_reports_overflow_once() -> None:
    box: Inbox[int] = Inbox(maxsize=3)
    for k in range(5):
        box.put(k)
    stop = threading.Event()
    items = relay(box, stop, "<test>", lambda k: SourceDrop("n", str(k)))
    overflow = next(items)
    assert overflow == SourceDrop("overflow", "<test>", "inbox full: gateway too slow", 2)
    assert [next(items).key for _ in range(3)] == ["2", "3", "4"]  # the oldest two went
    t0 = time.monotonic()
    assert next(items) is None  # an idle tick, no second overflow report
    assert time.monotonic() - t0 < 1.0
    stop.set()
    assert list(items) == []


def test_sample_from_raw_pose() -> None:
    raw = RawPose("human", 2.5, (3.5, 4.4, 1.7), (1.0, 0.0, 0.0, 0.0), valid=False, frame=9)
    s = MocapSample.from_raw_pose(raw)
    assert (s.body, s.t, s.position, s.quaternion, s.rotation) == (
        "human",
        2.5,
        (3.5, 4.4, 1.7),
        (1.0, 0.0, 0.0, 0.0),
        None,
    )
    assert (s.units, s.valid, s.frame, s.source) == ("m", False, 9, "sim")
