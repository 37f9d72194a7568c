"""Replay source of the stlfleet mocap gateway: a recorded ``trajectories.csv`` played as if live.

The file is what ``stlfleet simulate`` writes (``runlog/write.py``): a header row
``t,body,x,y,theta`` (extra columns ignored) and one row per body per step, t in seconds of
mission time, x, y in metres, θ in radians. Rows are played in time order at ``speed`` × real
time (``math.inf``: as fast as possible), each as a sample in metres with the quaternion of θ.
Samples keep the recording's mission time; with ``loop`` every pass adds the recording's length
(plus one step) so time keeps increasing. Unreadable rows are reported once as drops.
"""

from __future__ import annotations

import csv
import itertools
import math
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from stlfleet.mocap_gateway.sources import IDLE_TICK, MocapSample, Source, SourceDrop, SourceItem

__all__ = ["ReplayRow", "ReplaySource", "read_trajectories"]

_COLUMNS = ("t", "body", "x", "y", "theta")


@dataclass(frozen=True)
class ReplayRow:
    """One recorded pose: mission time t (s), body, x, y (m), θ (rad)."""

    t: float
    body: str
    x: float
    y: float
    theta: float


def read_trajectories(path: str | Path) -> tuple[list[ReplayRow], list[SourceDrop]]:
    """The rows of a ``trajectories.csv`` sorted by time (stable), and a drop for each row that
    cannot be read. Raises ValueError if the file is missing, empty or lacks a column."""
    p = Path(path)
    try:
        handle = p.open(newline="", encoding="utf-8")
    except OSError as exc:
        raise ValueError(f"cannot read replay file {p}: {exc.strerror}") from exc
    rows: list[ReplayRow] = []
    bad: list[SourceDrop] = []
    with handle:
        reader = csv.DictReader(handle)
        fields = reader.fieldnames or []
        missing = [c for c in _COLUMNS if c not in fields]
        if missing:
            raise ValueError(f"replay file {p}: missing column(s) {', '.join(missing)}")
        for row in reader:
            line = reader.line_num
            try:
                body = (row["body"] or "").strip()
                if not body:
                    raise ValueError("empty body")
                rows.append(
                    ReplayRow(
                        float(row["t"]), body, float(row["x"]), float(row["y"]), float(row["theta"])
                    )
                )
            except (TypeError, ValueError) as exc:
                bad.append(SourceDrop("bad_row", p.name, f"line {line}: {exc}"))
    rows.sort(key=lambda r: r.t if math.isfinite(r.t) else math.inf)
    return rows, bad


class ReplaySource(Source):
    """Plays a ``trajectories.csv`` at ``speed`` × real time (see the module doc)."""

    name = "replay"

    def __init__(self, path: str | Path, *, speed: float = 1.0, loop: bool = False) -> None:
        if isinstance(speed, bool) or not isinstance(speed, int | float) or not speed > 0:
            raise ValueError(f"speed must be > 0 (math.inf: as fast as possible), got {speed!r}")
        self.path = Path(path)
        self.speed = float(speed)
        self.loop = loop
        self.rows, self.bad_rows = read_trajectories(self.path)
        times = [r.t for r in self.rows if math.isfinite(r.t)]
        self.t0 = times[0] if times else 0.0
        steps = sorted({b - a for a, b in itertools.pairwise(times) if b > a})
        self.step = steps[0] if steps else 0.1
        self.period = (times[-1] - self.t0 + self.step) if times else 0.0

    def _wait_until(self, due: float, stop: threading.Event) -> Iterator[None]:
        """Yield idle ticks until the monotonic time ``due`` (or stop)."""
        while not stop.is_set():
            remaining = due - time.monotonic()
            if remaining <= 0:
                return
            if stop.wait(min(remaining, IDLE_TICK)):
                return
            if due - time.monotonic() > 0:
                yield None

    def samples(self, stop: threading.Event) -> Iterator[SourceItem | None]:
        yield from self.bad_rows
        if not self.rows:
            return
        start = time.monotonic()
        cycle = 0
        while not stop.is_set():
            offset = cycle * self.period
            for row in self.rows:
                t = row.t + offset
                if math.isfinite(row.t) and math.isfinite(self.speed):
                    yield from self._wait_until(start + (t - self.t0) / self.speed, stop)
                if stop.is_set():
                    return
                half = row.theta / 2.0
                yield MocapSample(
                    body=row.body,
                    t=t,
                    position=(row.x, row.y, 0.0),
                    quaternion=(math.cos(half), 0.0, 0.0, math.sin(half)),
                    units="m",
                    source=self.name,
                )
            if not self.loop or self.period <= 0:
                return
            cycle += 1
