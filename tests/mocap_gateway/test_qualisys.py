"""The stlfleet Qualisys source with the real qtm-rt client against a fake QTM on 127.0.0.1:
body names from the 6d XML, 6D frames to samples (mm, column-major rotation), untracked bodies,
and surviving a QTM restart on the same port."""

from __future__ import annotations

import itertools
import math
import threading
import time
from collections.abc import Callable

import pytest

from stlfleet.mocap_gateway.gateway import PoseFilter
from stlfleet.mocap_gateway.qualisys import QualisysSource, parse_body_names
from stlfleet.mocap_gateway.sources import MocapSample, SourceDrop, SourceItem
from stlfleet.planner.scenario import Arena
from stlfleet.protocol.messages import Pose
from tests.mocap_gateway.qtm_server import FakeBody, FakeQTMServer, parameters_xml

BODIES = [
    FakeBody("agent1", 500.0, 2300.0, 40.0, yaw=0.0),
    FakeBody("agent2", 500.0, 900.0, 40.0, yaw=math.pi / 2, velocity=(100.0, 0.0)),
    FakeBody("human", 3500.0, 4400.0, 1700.0, yaw=-2.0),
]


def collect(
    source: QualisysSource,
    until: Callable[[list[SourceItem]], bool],
    timeout: float,
) -> list[SourceItem]:
    """Run the source until ``until(items)`` holds or ``timeout`` s pass."""
    stop = threading.Event()
    items: list[SourceItem] = []
    deadline = time.monotonic() + timeout
    for item in source.samples(stop):
        if item is not None:
            items.append(item)
        if until(items) or time.monotonic() > deadline:
            stop.set()
    return items


def samples_of(items: list[SourceItem], body: str | None = None) -> list[MocapSample]:
    return [i for i in items if isinstance(i, MocapSample) and (body is None or i.body == body)]


def test_parse_body_names() -> None:
    assert parse_body_names(parameters_xml(BODIES)) == ["agent1", "agent2", "human"]
    assert parse_body_names(b"<QTM_Parameters_Ver_1.25><The_6D/></QTM_Parameters_Ver_1.25>") == []
    with pytest.raises(ValueError):
        parse_body_names("<QTM_Parameters_Ver_1.25></QTM_Parameters_Ver_1.25>")
    with pytest.raises(ValueError):
        parse_body_names("not xml")


@pytest.mark.timeout(15)
def test_qualisys_source_streams_bodies_positions_and_headings() -> None:
    with FakeQTMServer(BODIES, rate=200.0) as server:
        src = QualisysSource("127.0.0.1", server.port, frequency=100)
        items = collect(src, lambda it: len(samples_of(it, "agent2")) >= 30, timeout=8.0)
        assert server.streams == 1
        assert server.commands[:3] == [
            "version 1.25",
            "getparameters 6d",
            "streamframes frequency:100 6d",
        ]

    assert src.body_names == ["agent1", "agent2", "human"]
    assert not [i for i in items if isinstance(i, SourceDrop)]
    got = samples_of(items)
    assert {s.body for s in got} == {"agent1", "agent2", "human"}
    first = samples_of(items, "agent1")[0]
    assert first.units == "mm" and first.valid and first.source == "qualisys"
    assert first.position == pytest.approx((500.0, 2300.0, 40.0))
    assert first.frame >= 1

    # frames and times increase; the 100 Hz asked for (the fake caps at its 200 Hz)
    a2 = samples_of(items, "agent2")
    frames = [s.frame for s in a2]
    assert frames == sorted(frames) and len(set(frames)) == len(frames)
    dts = [b.t - a.t for a, b in itertools.pairwise(a2)]
    assert all(dt > 0 for dt in dts)
    assert sum(dts) / len(dts) == pytest.approx(0.01, rel=0.3)

    # through the filter: metres and the headings the fake QTM was given
    f = PoseFilter(arena=Arena(3.8, 4.6))
    poses = {}
    for s in got:
        result = f.accept(s)
        assert isinstance(result, Pose), result
        poses[s.body] = result
    assert (poses["agent1"].x, poses["agent1"].y, poses["agent1"].theta) == pytest.approx(
        (0.5, 2.3, 0.0), abs=1e-6
    )
    assert poses["agent2"].theta == pytest.approx(math.pi / 2, abs=1e-6)
    assert poses["agent2"].x > 0.5  # moving at 0.1 m/s along x
    assert (poses["human"].x, poses["human"].y, poses["human"].theta) == pytest.approx(
        (3.5, 4.4, -2.0), abs=1e-6
    )


@pytest.mark.timeout(15)
def test_untracked_body_comes_as_an_invalid_sample_and_is_rejected() -> None:
    bodies = [FakeBody("agent1", 1000.0, 1000.0), FakeBody("agent3", 0, 0, tracked=False)]
    with FakeQTMServer(bodies) as server:
        src = QualisysSource("127.0.0.1", server.port)
        items = collect(src, lambda it: len(samples_of(it, "agent3")) >= 5, timeout=8.0)
    lost = samples_of(items, "agent3")
    assert lost and all(not s.valid for s in lost)
    assert all(math.isnan(v) for v in lost[0].position)
    assert all(s.valid for s in samples_of(items, "agent1"))
    result = PoseFilter(arena=Arena(3.8, 4.6)).accept(lost[0])
    assert not isinstance(result, Pose) and result.reason == "untracked"


@pytest.mark.timeout(15)
def test_qualisys_source_survives_a_qtm_restart(caplog: pytest.LogCaptureFixture) -> None:
    """The fake drops the connection after 20 frames and listens again on the same port 0.5 s
    later with its clock and frame counter reset; the source reconnects with backoff and the
    samples' mission time keeps increasing."""
    caplog.set_level("INFO", logger="mocap_gateway")
    with FakeQTMServer(BODIES[:1], rate=100.0, disconnect_after=20, downtime=0.5) as server:
        src = QualisysSource(
            "127.0.0.1", server.port, backoff_initial=0.1, backoff_max=0.4, connect_timeout=1.0
        )
        t0 = time.monotonic()
        items = collect(
            src,
            lambda it: server.restarts == 1 and src.connections == 2 and len(it) >= 60,
            timeout=10.0,
        )
        elapsed = time.monotonic() - t0
        assert server.restarts == 1
        assert server.connections == 2
        assert src.connections == 2 and src.disconnects == 1

    got = samples_of(items, "agent1")
    frames = [s.frame for s in got]
    restart_at = next(i for i in range(1, len(frames)) if frames[i] < frames[i - 1])
    assert frames[restart_at - 1] == 20 and frames[restart_at] == 1
    times = [s.t for s in got]
    assert all(b > a for a, b in itertools.pairwise(times)), "mission time went back"
    gap = times[restart_at] - times[restart_at - 1]
    assert 0.4 < gap < 3.0, gap  # the downtime, not a clock jump
    assert elapsed < 10.0
    messages = " | ".join(r.getMessage() for r in caplog.records)
    assert "disconnected after 20 frames" in messages
    assert messages.count("streaming 6D from QTM") == 2


@pytest.mark.timeout(15)
def test_qualisys_source_retries_until_qtm_appears(caplog: pytest.LogCaptureFixture) -> None:
    """Nothing listens at first: connection refused, logged once, retried with backoff."""
    caplog.set_level("INFO", logger="mocap_gateway")
    server = FakeQTMServer(BODIES[:1])
    server.start()
    port = server.port
    server.stop()  # the port is free again; start a new fake there a moment later
    late = FakeQTMServer(BODIES[:1], port=port)
    src = QualisysSource("127.0.0.1", port, backoff_initial=0.1, backoff_max=0.2)
    timer = threading.Timer(0.6, late.start)
    timer.start()
    try:
        items = collect(src, lambda it: len(it) >= 10, timeout=8.0)
    finally:
        timer.join()
        late.stop()
    assert len(samples_of(items, "agent1")) >= 10
    warnings = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert sum("unavailable" in m for m in warnings) == 1, warnings
