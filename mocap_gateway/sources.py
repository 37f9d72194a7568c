"""Where the stlfleet mocap gateway's samples come from: one small interface, many sources.

A :class:`Source` turns some motion-capture feed into a stream of :class:`MocapSample` (one body
at one instant, in the feed's own units and rotation form) and :class:`SourceDrop` (input the
source itself could not read, e.g. malformed bytes). The gateway validates every sample with
:class:`mocap_gateway.gateway.PoseFilter` and publishes the survivors as ``Pose``.

Sources here: :class:`SimSource` (``RawPose`` from the simulator over Zenoh). Qualisys QTM lives
in :mod:`mocap_gateway.qualisys`, OptiTrack NatNet in :mod:`mocap_gateway.natnet`, ROS 2 pose
messages in :mod:`mocap_gateway.ros2`; recorded trajectories in :mod:`mocap_gateway.replay`.
"""

from __future__ import annotations

import abc
import math
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal, TypeVar

from stlfleet.protocol.inbox import Inbox
from stlfleet.protocol.keys import Keys
from stlfleet.protocol.messages import RawPose
from stlfleet.protocol.routing import Refusal, check

if TYPE_CHECKING:
    from stlfleet.protocol.bus import Bus

__all__ = [
    "IDLE_TICK",
    "MissionClock",
    "MocapSample",
    "SimSource",
    "Source",
    "SourceClock",
    "SourceDrop",
    "SourceItem",
    "relay",
]

IDLE_TICK = 0.2
"""Longest time (s) a source's iterator blocks before yielding ``None`` (an idle tick), so the
gateway can check for shutdown and write its periodic log line."""

Units = Literal["m", "mm"]


@dataclass(frozen=True)
class MocapSample:
    """One body at one instant, as the mocap feed reported it (before any validation).

    - ``body``: the name in the mocap system (mapped to a fleet body by the gateway);
    - ``t``: mission time in seconds (sources map their own clocks onto it);
    - ``position``: (x, y, z) in ``units`` (``"m"`` or ``"mm"``);
    - ``quaternion``: (w, x, y, z), or ``rotation``: a 3×3 matrix as 9 floats in **column-major**
      order (the QTM RT order: R00, R10, R20, R01, R11, R21, R02, R12, R22); one of them is set;
    - ``valid``: False for an untracked body (the feed's dropout flag);
    - ``frame``: the feed's frame number; ``source``: which source produced it.
    """

    body: str
    t: float
    position: tuple[float, float, float]
    quaternion: tuple[float, float, float, float] | None = None
    rotation: tuple[float, ...] | None = None
    units: Units = "m"
    valid: bool = True
    frame: int = 0
    source: str = ""

    @classmethod
    def from_raw_pose(cls, raw: RawPose, source: str = "sim") -> MocapSample:
        """The sample a simulator's ``RawPose`` stands for (metres, quaternion)."""
        return cls(
            body=raw.body,
            t=raw.t,
            position=raw.position,
            quaternion=raw.quaternion,
            units="m",
            valid=raw.valid,
            frame=raw.frame,
            source=source,
        )


@dataclass(frozen=True)
class SourceDrop:
    """Input a source could not turn into a sample: ``reason`` (a DropCounter kind), ``key``
    (the body or key it concerned, for counting), a human-readable ``detail`` and how many
    inputs it stands for (``count``)."""

    reason: str
    key: str
    detail: str = ""
    count: int = 1


SourceItem = MocapSample | SourceDrop
"""What a source yields (plus ``None`` for an idle tick)."""


class Source(abc.ABC):
    """A motion-capture feed of the gateway.

    :meth:`samples` is a generator: it yields :data:`SourceItem` values as they arrive and
    ``None`` at least every :data:`IDLE_TICK` seconds when nothing does; it returns when ``stop``
    is set (or the feed ends, e.g. a replay file) and releases what it opened when closed.
    It never raises on bad input: that becomes a :class:`SourceDrop`.
    """

    name: str = "source"

    @abc.abstractmethod
    def samples(self, stop: threading.Event) -> Iterator[SourceItem | None]:
        """Yield samples until ``stop`` is set or the feed ends."""


# --------------------------------------------------------------------------------------------
# clocks


class MissionClock:
    """Mission time of a real-time run: seconds since ``start`` (Unix time; default: now)."""

    def __init__(self, start: float | None = None) -> None:
        self.start = time.time() if start is None else float(start)

    def __call__(self) -> float:
        return time.time() - self.start


class SourceClock:
    """Maps a feed's own timestamps (seconds, e.g. QTM's µs / 1e6) onto mission time.

    Mapped time is ``source_time + offset``, so sample spacing keeps the feed's precision. The
    offset is fixed on the first timestamp after :meth:`reset` (call it on every new connection:
    a restarted QTM counts from zero again). A sample is never stamped later than the mission
    clock's "now" (if one arrives faster than the offset allows, the offset shrinks to fit), and
    after ``lag_samples`` samples in a row more than ``resync`` s behind "now" (clock drift, a
    paused feed) the offset is fixed again (``resyncs`` counts that). Both corrections only move
    mapped time forward relative to what was already handed out, so a monotonic feed stays
    monotonic: a delayed frame keeps its true, older time instead of shifting the clock.
    """

    def __init__(
        self, mission_clock: Callable[[], float], resync: float = 0.25, lag_samples: int = 50
    ) -> None:
        self._clock = mission_clock
        self._resync = resync
        self._lag_samples = lag_samples
        self._offset: float | None = None
        self._lagging = 0
        self.resyncs = 0

    def reset(self) -> None:
        """Forget the offset: the next timestamp is anchored to the mission clock again."""
        self._offset = None
        self._lagging = 0

    def __call__(self, source_time: float) -> float:
        now = self._clock()
        if self._offset is None or not math.isfinite(self._offset):
            self._offset = now - source_time
        t = source_time + self._offset
        if t > now:  # faster than the anchor allowed: the first frame was late
            self._offset = now - source_time
            self._lagging = 0
            return now
        if now - t > self._resync:
            self._lagging += 1
            if self._lagging >= self._lag_samples:
                self._offset = now - source_time
                self._lagging = 0
                self.resyncs += 1
                return now
        else:
            self._lagging = 0
        return t


# --------------------------------------------------------------------------------------------
# a bounded hand-over from a reader thread to the gateway's loop

_T = TypeVar("_T")


def relay(
    box: Inbox[_T], stop: threading.Event, origin: str, convert: Callable[[_T], SourceItem]
) -> Iterator[SourceItem | None]:
    """What a reader thread puts in ``box``, as a source yields it, until ``stop`` is set: each
    item through ``convert``, ``None`` when nothing came for :data:`IDLE_TICK` s, and an
    ``overflow`` :class:`SourceDrop` (key ``origin``) for the items the full box discarded."""
    reported = 0
    while not stop.is_set():
        items = box.take(IDLE_TICK)
        if box.dropped > reported:
            n, reported = box.dropped - reported, box.dropped
            yield SourceDrop("overflow", origin, "inbox full: gateway too slow", n)
        if not items:
            yield None
        for item in items:
            yield convert(item)


# --------------------------------------------------------------------------------------------
# sim: RawPose over Zenoh


class SimSource(Source):
    """``RawPose`` samples from the simulator on ``<fleet>/mocap/raw/*`` (Zenoh).

    A payload :func:`protocol.routing.check` refuses (malformed, unknown version or type, NaN
    fields; ``wrong_key`` for a body that differs from the key's) becomes a :class:`SourceDrop`
    of that reason — never an exception.
    """

    name = "sim"

    def __init__(self, bus: Bus, keys: Keys, maxsize: int = 10_000) -> None:
        self._bus = bus
        self._keys = keys
        self._maxsize = maxsize

    def convert(self, key: str, payload: bytes) -> SourceItem:
        """One payload of ``key`` as the gateway takes it: a sample, or a drop saying why."""
        raw = check(self._keys, key, payload, RawPose)
        if isinstance(raw, Refusal):
            return SourceDrop(raw.kind, self._keys.body(key) or key, raw.detail)
        return MocapSample.from_raw_pose(raw, source=self.name)

    def samples(self, stop: threading.Event) -> Iterator[SourceItem | None]:
        box: Inbox[tuple[str, bytes]] = Inbox(self._maxsize)
        decl = self._bus.subscribe(self._keys.mocap_raws(), box.handler)
        # tells the simulator this gateway listens now: it holds step 0 until then
        token = self._bus.declare_token(self._keys.alive_gateway())
        try:
            yield from relay(box, stop, "<sim>", lambda sample: self.convert(*sample))
        finally:
            token.undeclare()
            decl.undeclare()
