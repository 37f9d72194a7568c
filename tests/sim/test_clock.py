"""The real-time fleet clock for robots without the simulator (``stlfleet clock``)."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time

import pytest

from stlfleet.protocol.codec import decode
from stlfleet.protocol.keys import Keys
from stlfleet.protocol.messages import Clock
from stlfleet.protocol.transport import Inbox, TransportOptions, ZenohBus
from stlfleet.sim.clock import MISSION_OVER, ClockSchedule, run_clock
from tests.support import REPO, free_port


class FakeTime:
    """A monotonic clock that ``stop.wait`` advances: the schedule runs without sleeping."""

    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


class Waiter(threading.Event):
    def __init__(self, t: FakeTime, lag_at: dict[float, float]) -> None:
        super().__init__()
        self.t, self.lag_at = t, lag_at

    def wait(self, timeout: float | None = None) -> bool:
        self.t.now += (timeout or 0.0) + self.lag_at.pop(round(self.t.now + (timeout or 0), 3), 0)
        return self.is_set()


def test_ticks_are_k_dt_on_a_fixed_schedule_late_ones_skipped_then_mission_over() -> None:
    t = FakeTime()
    sent: list[Clock] = []
    # the process stalls 0.35 s before the tick due at wall 100.3: ticks 3–5 are skipped as a
    # whole, tick 6 goes out, never a burst of late ones
    stop = Waiter(t, {100.3: 0.35})
    n, skipped = run_clock(sent.append, ClockSchedule(100.0, 0.1, 10), stop, now=t)
    steps = [c.step for c in sent]
    assert steps[-1] == MISSION_OVER and not any(c.lockstep for c in sent)
    assert steps[:-1] == [0, 1, 2, 6, 7, 8, 9] and (n, skipped) == (7, 3)
    assert all(c.t == pytest.approx(c.step * 0.1) for c in sent[:-1])
    assert sent[-1].t == pytest.approx(0.9)
    with pytest.raises(ValueError, match="dt"):
        ClockSchedule(0.0, 0.0)


def test_clock_process_waits_for_the_agents_then_ticks_and_ends_on_sigterm_open_ended() -> None:
    port = free_port()
    fleet = f"clock-test-{port}"
    keys = Keys(fleet)
    opts = TransportOptions(listen=(f"tcp/127.0.0.1:{port}",), multicast_scouting=False)
    with ZenohBus(opts) as bus:
        inbox: Inbox[tuple[str, bytes]] = Inbox()
        bus.subscribe(keys.clock(), inbox.handler)
        argv = [sys.executable, "-m", "stlfleet", "clock", "-s", "lane-swap", "--open-ended"]
        argv += ["--fleet", fleet, "--connect", f"tcp/127.0.0.1:{port}", "--no-multicast"]
        proc = subprocess.Popen(argv, cwd=REPO, stderr=subprocess.PIPE, text=True)
        try:
            time.sleep(3.0)  # the process is up, but no agent: no tick yet
            assert not inbox.drain()
            tokens = [bus.declare_token(keys.alive_agent(a)) for a in (1, 2)]
            ticks: list[Clock] = []
            deadline = time.monotonic() + 30
            while len(ticks) < 15 and time.monotonic() < deadline:
                inbox.wait(0.1)
                ticks += [decode(p, Clock) for _k, p in inbox.drain()]
            assert len(ticks) >= 15, ticks
            proc.send_signal(signal.SIGTERM)
            assert proc.wait(20) == 0
            time.sleep(0.3)
            ticks += [decode(p, Clock) for _k, p in inbox.drain()]
        finally:
            if proc.poll() is None:
                proc.kill()
            err = proc.communicate()[1]
        del tokens
    steps = [c.step for c in ticks]
    assert steps[0] == 0 and steps[-1] == MISSION_OVER, err[-2000:]
    body = steps[:-1]
    assert body == sorted(set(body))  # strictly increasing (late ticks skipped, not repeated)
    assert all(c.t == pytest.approx(c.step * c.dt) and not c.lockstep for c in ticks[:-1])
    assert ticks[-1].t == pytest.approx(ticks[-2].t)
