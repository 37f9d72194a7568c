"""The stlfleet mocap gateway: the only way poses reach agents.

A source (:mod:`mocap_gateway.sources`) yields raw samples; :class:`PoseFilter` (pure: no
network, no clock) maps the mocap body name to a fleet body, validates the sample and turns it
into a planar ``Pose`` (metres, heading θ in (−π, π]); :class:`Gateway` counts every rejection
by reason (logged once per reason and body), rate-limits and publishes on ``<fleet>/pose/<body>``;
:func:`gateway_main` wires a source (built from the :data:`FEEDS` table), a Zenoh session and the
scenario's arena together and runs until SIGINT/SIGTERM/SIGHUP.

Checks, in order (the first that fails names the rejection):

===================  ======================================================================
``bad_body``         the fleet body is not a valid key chunk (``[A-Za-z0-9_-]+``)
``unknown_body``     not one of the expected fleet bodies (the scenario's agents and human)
``untracked``        the feed flags the body as not tracked (``valid`` false, QTM NaN)
``non_finite``       NaN, ±inf or a missing value in time, position (x, y, z) or rotation
``bad_units``        position units other than ``m`` / ``mm``
``bad_rotation``     no rotation, a non-unit quaternion / non-orthonormal matrix, or a body
                     whose x axis points (nearly) vertically so its heading is undefined
``outside_arena``    beyond the arena by more than ``arena_tolerance`` metres
``stale``            older than ``max_age`` s relative to the newest accepted sample
``future``           more than ``max_lead`` s ahead of the newest accepted sample
``out_of_order``     not newer than the last accepted sample of the same body
``jump``             faster than ``max_speed`` m/s (plus ``position_noise`` m) since the last
                     accepted sample of the same body — a glitch, e.g. a swapped marker
``frozen``           (with ``frozen_after`` set) the same position and heading, bit for bit, for
                     ``frozen_after`` s: a frozen tracker (a real feed always has some noise;
                     a noise-free simulator does not, so it is off by default)
===================  ======================================================================

Recovery, so one bad sample cannot lock a body out forever: after ``resync_after`` time
rejections in a row (a restarted simulator counts from zero again) the filter forgets its clock;
after ``reacquire_after`` jump rejections in a row of one body it accepts the new position.
Both are logged as notices.

Which body failed and why: :class:`Gateway` keeps a fault episode per body — a
:class:`BodyFault` when its poses stop reaching the agents (the first rejection after good
samples, with its reason, or ``missing``: no sample of it for ``max_age`` s while others
arrive), a :class:`BodyRecovered` when a good pose of it is published again — logs each one,
counts them per (body, reason) in :attr:`Gateway.fault_counts` and lists them in
:attr:`Gateway.episodes`. Agents stop a robot whose pose is stale (``agents.node``).
Faults can be injected on purpose (``mocap_gateway.faults``, ``--fault``).
"""

from __future__ import annotations

import collections
import logging
import math
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

from stlfleet.mocap_gateway.faults import FaultInjector, FaultySource, parse_fault
from stlfleet.mocap_gateway.sources import MissionClock, MocapSample, Source, SourceDrop, SourceItem
from stlfleet.protocol.codec import DropCounter
from stlfleet.protocol.keys import Keys
from stlfleet.protocol.messages import Pose, RawPose
from stlfleet.runtime import stop_on_signals

if TYPE_CHECKING:
    from stlfleet.mocap_gateway.ros2 import PoseTopic
    from stlfleet.planner.scenario import Scenario
    from stlfleet.protocol.transport import TransportOptions, ZenohBus

__all__ = [
    "FEEDS",
    "MM_TO_M",
    "REASONS",
    "SOURCES",
    "BodyFault",
    "BodyRecovered",
    "FeedOptions",
    "Gateway",
    "PoseFilter",
    "Rejection",
    "gateway_main",
    "heading_from_quaternion",
    "heading_from_rotation",
    "parse_body_map",
    "run_gateway",
    "scenario_bodies",
]

log = logging.getLogger("mocap_gateway")

MM_TO_M = 1e-3
REASONS = (
    "bad_body",
    "unknown_body",
    "untracked",
    "non_finite",
    "bad_units",
    "bad_rotation",
    "outside_arena",
    "stale",
    "future",
    "out_of_order",
    "jump",
    "frozen",
)
"""Rejection reasons of :class:`PoseFilter`, in the order they are checked."""

_UNIT_SCALE = {"m": 1.0, "mm": MM_TO_M}
_UNIT_TOL = 0.1  # |‖q‖ − 1| and |‖column‖ − 1| beyond this: not a rotation
_MIN_PLANAR = 0.1  # ‖(R00, R10)‖ below this: x axis near vertical, heading undefined
_KEYS = Keys()


# --------------------------------------------------------------------------------------------
# rotation → planar heading


def _short(name: object, limit: int = 40) -> str:
    """A body name fit for a log line and a drop-counter key (names come from the network)."""
    text = str(name)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _wrap(theta: float) -> float:
    return math.atan2(math.sin(theta), math.cos(theta))


def heading_from_quaternion(q: Sequence[float]) -> float | None:
    """Heading θ (rad, yaw about z) of the unit quaternion ``q`` = (w, x, y, z).

    θ = atan2(R10, R00) of the rotation matrix the quaternion stands for; None if ``q`` is not
    (close to) unit length or the body's x axis points vertically.
    """
    if len(q) != 4 or not all(math.isfinite(v) for v in q):
        return None
    w, x, y, z = q
    norm = math.sqrt(w * w + x * x + y * y + z * z)
    if abs(norm - 1.0) > _UNIT_TOL:
        return None
    w, x, y, z = w / norm, x / norm, y / norm, z / norm
    r00 = 1.0 - 2.0 * (y * y + z * z)
    r10 = 2.0 * (x * y + w * z)
    if math.hypot(r00, r10) < _MIN_PLANAR:
        return None
    return math.atan2(r10, r00)


def heading_from_rotation(m: Sequence[float]) -> float | None:
    """Heading θ = atan2(R[1,0], R[0,0]) of a 3×3 rotation given as 9 floats in column-major
    order — the layout of QTM's 6D component (R00, R10, R20, R01, R11, R21, R02, R12, R22), as
    qtm-rt returns it. None if the columns are not unit vectors or the x axis is vertical."""
    if len(m) != 9 or not all(math.isfinite(v) for v in m):
        return None
    for c in range(3):
        if abs(math.sqrt(m[3 * c] ** 2 + m[3 * c + 1] ** 2 + m[3 * c + 2] ** 2) - 1.0) > _UNIT_TOL:
            return None
    r00, r10 = m[0], m[1]
    if math.hypot(r00, r10) < _MIN_PLANAR:
        return None
    return math.atan2(r10, r00)


# --------------------------------------------------------------------------------------------
# the filter (pure)


@dataclass(frozen=True)
class Rejection:
    """Why :meth:`PoseFilter.accept` refused a sample: ``reason`` (one of :data:`REASONS`),
    ``body`` (the fleet body, or the mocap name if it has none) and a ``detail`` for the log."""

    reason: str
    body: str
    detail: str = ""


class ArenaLike(Protocol):
    """What the filter needs of ``planner.scenario.Arena``."""

    def contains(self, x: float, y: float, margin: float = 0.0) -> bool: ...


def _positive(name: str, value: float) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not value > 0:
        raise ValueError(f"{name} must be a positive number, got {value!r}")
    return float(value)


def _count(name: str, value: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be an int >= 1, got {value!r}")
    return value


class PoseFilter:
    """Validates mocap samples of one fleet and turns them into ``Pose`` (see the module doc for
    the checks). Keeps only the last accepted sample per body; not thread-safe (one gateway loop).

    ``body_map`` maps mocap names to fleet bodies (names not in it map to themselves);
    ``bodies`` is the set of fleet bodies to accept (None: any valid name).
    """

    def __init__(
        self,
        *,
        arena: ArenaLike | None = None,
        arena_tolerance: float = 0.2,
        max_age: float = 0.5,
        max_speed: float = 3.0,
        position_noise: float = 0.02,
        max_lead: float = 5.0,
        body_map: Mapping[str, str] | None = None,
        bodies: Iterable[str] | None = None,
        resync_after: int = 25,
        reacquire_after: int = 10,
        frozen_after: float | None = None,
    ) -> None:
        if arena_tolerance < 0 or not math.isfinite(arena_tolerance):
            raise ValueError(f"arena_tolerance must be >= 0, got {arena_tolerance!r}")
        if position_noise < 0 or not math.isfinite(position_noise):
            raise ValueError(f"position_noise must be >= 0, got {position_noise!r}")
        self.arena = arena
        self.arena_tolerance = float(arena_tolerance)
        self.max_age = _positive("max_age", max_age)
        self.max_speed = _positive("max_speed", max_speed)
        self.max_lead = _positive("max_lead", max_lead)
        self.position_noise = float(position_noise)
        self.body_map = dict(body_map or {})
        self.bodies = None if bodies is None else frozenset(bodies)
        self.resync_after = _count("resync_after", resync_after)
        self.reacquire_after = _count("reacquire_after", reacquire_after)
        self.frozen_after = (
            None if frozen_after is None else _positive("frozen_after", frozen_after)
        )
        self._notices: list[str] = []
        self.reset()

    def reset(self) -> None:
        """Forget every body's last sample and the newest time (e.g. a new source)."""
        self._newest: float | None = None
        self._last: dict[str, tuple[float, float, float]] = {}
        self._time_rejects = 0
        self._jump_rejects: dict[str, int] = {}
        self._same: dict[str, tuple[tuple[float, float, float], float]] = {}
        self._jumped: dict[str, tuple[float, float, float]] = {}  # last sample rejected as a jump

    def take_notices(self) -> list[str]:
        """Recovery events (resync, reacquire) since the last call, for the log."""
        notices, self._notices = self._notices, []
        return notices

    def fleet_body(self, mocap_name: str) -> str:
        """The fleet body a mocap body name maps to."""
        return self.body_map.get(mocap_name, mocap_name)

    def accept(self, sample: MocapSample | RawPose) -> Pose | Rejection:
        """Validate one sample: the ``Pose`` to publish, or why not."""
        if isinstance(sample, RawPose):
            sample = MocapSample.from_raw_pose(sample)
        name = sample.body
        body = self.fleet_body(name)
        try:
            _KEYS.pose(body)
        except (ValueError, TypeError):
            return Rejection(
                "bad_body", _short(name), f"fleet body {_short(body)!r} is not a valid key chunk"
            )
        if self.bodies is not None and body not in self.bodies:
            return Rejection(
                "unknown_body", _short(body), f"mocap body {_short(name)!r} is not a fleet body"
            )
        if not sample.valid:
            return Rejection("untracked", body, "the feed marks the body untracked")

        t = sample.t
        values = (t, *sample.position, *(sample.quaternion or ()), *(sample.rotation or ()))
        if len(sample.position) != 3 or not all(
            isinstance(v, int | float) and math.isfinite(v) for v in values
        ):
            return Rejection(
                "non_finite", body, f"NaN, inf or missing value: t={t!r} pos={sample.position!r}"
            )
        scale = _UNIT_SCALE.get(sample.units)
        if scale is None:
            return Rejection("bad_units", body, f"unknown position units {sample.units!r}")

        if sample.rotation is not None:
            theta = heading_from_rotation(sample.rotation)
        elif sample.quaternion is not None:
            theta = heading_from_quaternion(sample.quaternion)
        else:
            theta = None
        if theta is None:
            return Rejection(
                "bad_rotation",
                body,
                f"no planar heading from q={sample.quaternion!r} R={sample.rotation!r}",
            )

        x, y = sample.position[0] * scale, sample.position[1] * scale

        if self.arena is not None and not self.arena.contains(x, y, self.arena_tolerance):
            return Rejection(
                "outside_arena",
                body,
                f"({x:.3f}, {y:.3f}) m is outside the arena (+{self.arena_tolerance} m)",
            )

        rejection = self._check_time(body, t)
        if rejection is not None:
            return rejection
        rejection = self._check_jump(body, t, x, y)
        if rejection is not None:
            return rejection
        rejection = self._check_frozen(body, t, (x, y, theta))
        if rejection is not None:
            return rejection

        self._time_rejects = 0
        self._jump_rejects[body] = 0
        self._last[body] = (t, x, y)
        if self._newest is None or t > self._newest:
            self._newest = t
        return Pose(body=body, t=float(t), x=x, y=y, theta=_wrap(theta), frame=sample.frame)

    def _check_time(self, body: str, t: float) -> Rejection | None:
        rejection = None
        newest = self._newest
        last = self._last.get(body)
        if newest is not None and t < newest - self.max_age:
            rejection = Rejection(
                "stale", body, f"t={t:.3f} is {newest - t:.3f} s older than the newest sample"
            )
        elif newest is not None and t > newest + self.max_lead:
            rejection = Rejection(
                "future", body, f"t={t:.3f} is {t - newest:.3f} s ahead of the newest sample"
            )
        elif last is not None and t <= last[0]:
            rejection = Rejection(
                "out_of_order", body, f"t={t:.3f} is not after the last sample t={last[0]:.3f}"
            )
        if rejection is None:
            return None
        self._time_rejects += 1
        if self._time_rejects < self.resync_after:
            return rejection
        self._notices.append(
            f"{self._time_rejects} samples in a row rejected for their time (last: {body} "
            f"{rejection.reason}, {rejection.detail}): the feed's clock moved; resynchronising"
        )
        self.reset()
        return None

    def _check_frozen(
        self, body: str, t: float, value: tuple[float, float, float]
    ) -> Rejection | None:
        if self.frozen_after is None:
            return None
        same = self._same.get(body)
        if same is None or same[0] != value:
            self._same[body] = (value, t)
            return None
        if t - same[1] < self.frozen_after:
            return None
        return Rejection(
            "frozen", body, f"the same pose, bit for bit, for {t - same[1]:.2f} s: tracker frozen"
        )

    def _check_jump(self, body: str, t: float, x: float, y: float) -> Rejection | None:
        last = self._last.get(body)
        if last is None:
            return None
        t0, x0, y0 = last
        dist = math.hypot(x - x0, y - y0)
        allowed = self.max_speed * (t - t0) + self.position_noise
        # after a jump the track has two branches: a sample that goes on from the jumped one
        # (rather than from the last accepted) is the jump again, however long ago the last
        # accepted sample was — only ``reacquire_after`` of them in a row make it the track
        jumped = self._jumped.get(body)
        on_jumped = jumped is not None and (
            math.hypot(x - jumped[1], y - jumped[2])
            <= min(dist, self.max_speed * (t - jumped[0]) + self.position_noise)
        )
        if dist <= allowed and not on_jumped:
            self._jumped.pop(body, None)
            return None
        self._jumped[body] = (t, x, y)
        n = self._jump_rejects.get(body, 0) + 1
        self._jump_rejects[body] = n
        if n < self.reacquire_after:
            return Rejection(
                "jump",
                body,
                f"moved {dist:.3f} m in {t - t0:.3f} s (limit {self.max_speed} m/s)",
            )
        self._notices.append(f"{body}: {n} jumps in a row; reacquiring at ({x:.3f}, {y:.3f}) m")
        self._jumped.pop(body, None)
        return None


# --------------------------------------------------------------------------------------------
# the gateway: filter, count, rate-limit, publish


@dataclass(frozen=True)
class BodyFault:
    """The poses of ``body`` stopped reaching the agents at mission time ``t`` (s): ``reason``
    is the first rejection's (:data:`REASONS`) or ``missing`` (no sample for ``max_age`` s)."""

    body: str
    t: float
    reason: str
    detail: str = ""

    def describe(self) -> str:
        return f"pose fault: {self.body} {self.reason} at t={self.t:.2f} s ({self.detail})"


@dataclass(frozen=True)
class BodyRecovered:
    """Good poses of ``body`` again at ``t`` (s), after the fault that began at ``since``;
    ``rejected``: samples rejected meanwhile, by reason."""

    body: str
    t: float
    since: float
    rejected: Mapping[str, int]

    def describe(self) -> str:
        counts = ", ".join(f"{r} {n}" for r, n in sorted(self.rejected.items())) or "none"
        return (
            f"poses of {self.body} good again at t={self.t:.2f} s after {self.t - self.since:.2f}"
            f" s (rejected: {counts})"
        )


class Gateway:
    """Turns source items into published poses: every rejection is dropped, counted per
    (reason, body) in :attr:`drops` and logged the first time; ``rate_limit`` (Hz, by sample
    time) caps the poses published per body. Never raises on input."""

    def __init__(
        self,
        pose_filter: PoseFilter,
        publish: Callable[[Pose], None],
        *,
        rate_limit: float | None = None,
        name: str = "gateway",
    ) -> None:
        self.filter = pose_filter
        self._publish = publish
        self.period = 0.0 if rate_limit is None else 1.0 / _positive("rate_limit", rate_limit)
        self.name = name
        self.drops = DropCounter()
        self.published: collections.Counter[str] = collections.Counter()
        self.throttled = 0
        self._last_pub: dict[str, float] = {}
        self._last_good: dict[str, float] = {}  # body → time of its last accepted sample
        self._faulty: dict[str, tuple[BodyFault, collections.Counter[str]]] = {}
        self.episodes: list[BodyFault | BodyRecovered] = []
        """Every fault episode's start and end, in order."""
        self.fault_counts: collections.Counter[tuple[str, str]] = collections.Counter()
        """Fault episodes per (body, reason)."""

    def _fault(self, body: str, t: float, reason: str, detail: str) -> None:
        if body in self._faulty:
            self._faulty[body][1][reason] += 1
            return
        fault = BodyFault(body, t, reason, detail)
        self._faulty[body] = (fault, collections.Counter({reason: 1}))
        self.episodes.append(fault)
        self.fault_counts[(body, reason)] += 1
        log.warning("%s: %s; agents get no pose of it", self.name, fault.describe())

    def _good(self, body: str, t: float) -> None:
        self._last_good[body] = t
        for other, last in self._last_good.items():
            if other not in self._faulty and t - last > self.filter.max_age:
                self._fault(other, t, "missing", f"no sample for {t - last:.2f} s")
        entry = self._faulty.pop(body, None)
        if entry is not None:
            fault, counts = entry
            if fault.reason == "missing":
                counts["missing"] -= 1
            done = BodyRecovered(body, t, fault.t, {r: n for r, n in counts.items() if n > 0})
            self.episodes.append(done)
            log.info("%s: %s", self.name, done.describe())

    def _drop(self, reason: str, key: str, detail: str, count: int = 1) -> None:
        first = False
        for _ in range(max(count, 1)):
            first = self.drops.drop(reason, key, detail) or first
        if first:
            log.warning(
                "%s: dropping %s sample(s) of %s: %s (logged once; counted in the summary)",
                self.name,
                reason,
                key,
                detail,
            )

    def handle(self, item: SourceItem | None) -> Pose | None:
        """Process one source item; the pose published, if any."""
        if item is None:
            return None
        if isinstance(item, SourceDrop):
            self._drop(item.reason, item.key, item.detail, item.count)
            return None
        try:
            result = self.filter.accept(item)
        except Exception as exc:  # a filter bug must not kill the gateway: count and go on
            self._drop("internal", str(getattr(item, "body", "?")), f"{type(exc).__name__}: {exc}")
            return None
        for notice in self.filter.take_notices():
            log.warning("%s: %s", self.name, notice)
        if isinstance(result, Rejection):
            self._drop(result.reason, result.body, result.detail)
            if result.body in self._last_good:  # a known body (not an unknown name)
                t = item.t if math.isfinite(item.t) else self._last_good[result.body]
                self._fault(result.body, t, result.reason, result.detail)
            return None
        self._good(result.body, result.t)
        last = self._last_pub.get(result.body)
        if self.period and last is not None and result.t - last < self.period - 1e-9:
            self.throttled += 1
            return None
        try:
            self._publish(result)
        except Exception as exc:  # a closed session at shutdown, an encoder refusal
            self._drop("publish_error", result.body, f"{type(exc).__name__}: {exc}")
            return None
        self._last_pub[result.body] = result.t
        self.published[result.body] += 1
        return result

    def drop_totals(self) -> dict[str, int]:
        """Drops per reason, summed over bodies."""
        totals: collections.Counter[str] = collections.Counter()
        for (reason, _key), n in self.drops.counts().items():
            totals[reason] += n
        return dict(sorted(totals.items()))

    def summary(self) -> str:
        """One line of counts: published per body, throttled, dropped per reason."""
        pub = sum(self.published.values())
        per_body = ", ".join(f"{b} {n}" for b, n in sorted(self.published.items()))
        drops = self.drop_totals()
        dropped = ", ".join(f"{r} {n}" for r, n in drops.items()) or "none"
        return (
            f"{self.name}: published {pub}"
            + (f" ({per_body})" if per_body else "")
            + f"; throttled {self.throttled}; dropped {sum(drops.values())}: {dropped}"
        )


def run_gateway(
    source: Source,
    gateway: Gateway,
    stop: threading.Event,
    *,
    log_interval: float = 10.0,
) -> None:
    """Feed ``source`` through ``gateway`` until ``stop`` is set or the source ends, logging
    :meth:`Gateway.summary` every ``log_interval`` seconds and once at the end."""
    next_log = time.monotonic() + log_interval
    items = source.samples(stop)
    try:
        for item in items:
            gateway.handle(item)
            now = time.monotonic()
            if now >= next_log:
                log.info("%s", gateway.summary())
                next_log = now + log_interval
            if stop.is_set():
                break
    finally:
        items.close()
        log.info("%s (final)", gateway.summary())


# --------------------------------------------------------------------------------------------
# the process


def parse_body_map(spec: Mapping[str, str] | Sequence[str] | None) -> dict[str, str]:
    """A mocap → fleet body table from a mapping or from ``"MOCAP=FLEET"`` strings (the
    command line form; several may be comma-separated). Raises ValueError on a bad entry."""
    if spec is None:
        return {}
    if isinstance(spec, Mapping):
        items = list(spec.items())
    else:
        if isinstance(spec, str):
            spec = [spec]
        items = []
        for entry in spec:
            for part in str(entry).split(","):
                if not part.strip():
                    continue
                mocap, sep, fleet = part.partition("=")
                if not sep or not mocap.strip() or not fleet.strip():
                    raise ValueError(f"body map entry must be MOCAP=FLEET, got {part!r}")
                items.append((mocap.strip(), fleet.strip()))
    out: dict[str, str] = {}
    for mocap, fleet in items:
        _KEYS.pose(fleet)  # ValueError names the bad fleet body
        if mocap in out and out[mocap] != fleet:
            raise ValueError(f"body map: {mocap!r} mapped to both {out[mocap]!r} and {fleet!r}")
        out[mocap] = fleet
    return out


@dataclass(frozen=True)
class FeedOptions:
    """How to reach a feed: ``qtm_*`` for Qualisys (host, port, RT protocol version, 6D stream
    rate in Hz), ``replay_file`` / ``speed`` / ``loop`` for a replay, ``ros2_poses`` (the keys of
    ROS 2 pose messages and the body each carries), ``natnet_*`` for OptiTrack Motive (server
    host, its command port, the local address to receive on), and ``mission_start`` (Unix time,
    default: now) that is mission time t = 0 for a live feed."""

    qtm_host: str = "127.0.0.1"
    qtm_port: int = 22223
    qtm_version: str = "1.25"
    qtm_frequency: float = 100.0
    replay_file: str | Path | None = None
    speed: float = 1.0
    loop: bool = False
    mission_start: float | None = None
    ros2_poses: tuple[PoseTopic, ...] = ()
    natnet_host: str = "127.0.0.1"
    natnet_command_port: int = 1510
    natnet_local: str = "127.0.0.1"


FeedFactory = Callable[["ZenohBus"], Source]
"""A source ready to run once the gateway's Zenoh session is open."""


def _sim_feed(opts: FeedOptions, keys: Keys) -> FeedFactory:
    from stlfleet.mocap_gateway.sources import SimSource

    return lambda bus: SimSource(bus, keys)


def _qualisys_feed(opts: FeedOptions, keys: Keys) -> FeedFactory:
    from stlfleet.mocap_gateway.qualisys import QualisysSource

    feed = QualisysSource(
        opts.qtm_host,
        opts.qtm_port,
        version=opts.qtm_version,
        frequency=opts.qtm_frequency,
        mission_clock=MissionClock(opts.mission_start),
    )
    return lambda _bus: feed


def _replay_feed(opts: FeedOptions, keys: Keys) -> FeedFactory:
    from stlfleet.mocap_gateway.replay import ReplaySource

    if opts.replay_file is None:
        raise ValueError("the replay source needs replay_file (a trajectories.csv)")
    feed = ReplaySource(opts.replay_file, speed=opts.speed, loop=opts.loop)
    return lambda _bus: feed


def _ros2_feed(opts: FeedOptions, keys: Keys) -> FeedFactory:
    from stlfleet.mocap_gateway.ros2 import Ros2PoseSource

    if not opts.ros2_poses:
        raise ValueError("the ros2 source needs pose keys (pose_key of robots in --deployment)")
    clock = MissionClock(opts.mission_start)
    return lambda bus: Ros2PoseSource(bus, list(opts.ros2_poses), mission_clock=clock)


def _natnet_feed(opts: FeedOptions, keys: Keys) -> FeedFactory:
    from stlfleet.mocap_gateway.natnet import NatNetSource

    feed = NatNetSource(
        opts.natnet_host,
        opts.natnet_command_port,
        local_ip=opts.natnet_local,
        mission_clock=MissionClock(opts.mission_start),
    )
    return lambda _bus: feed


FEEDS: dict[str, Callable[[FeedOptions, Keys], FeedFactory]] = {
    "sim": _sim_feed,
    "qualisys": _qualisys_feed,
    "natnet": _natnet_feed,
    "ros2": _ros2_feed,
    "replay": _replay_feed,
}
"""How each ``--source`` is built (checked and opened before the Zenoh session is)."""
SOURCES = tuple(FEEDS)


def scenario_bodies(scenario: Scenario) -> set[str]:
    """The fleet bodies a scenario's motion capture sees: every agent's and the human's."""
    bodies = {a.body for a in scenario.agents}
    if scenario.human is not None:
        bodies.add(scenario.human.body)
    return bodies


def gateway_main(
    scenario: Scenario,
    source: str = "sim",
    *,
    fleet: str = "stlfleet",
    transport: TransportOptions,
    feed_options: FeedOptions = FeedOptions(),
    body_map: Mapping[str, str] | Sequence[str] | None = None,
    max_age: float = 0.5,
    max_speed: float = 3.0,
    arena_tolerance: float = 0.2,
    rate_limit: float | None = None,
    scenario_bodies_only: bool = True,
    log_interval: float = 10.0,
    stop: threading.Event | None = None,
    frozen_after: float | None = None,
    faults: Sequence[str] = (),
) -> int:
    """Run the mocap gateway of fleet ``fleet`` on Zenoh (``transport``) until SIGINT/SIGTERM/
    SIGHUP (or ``stop``, or the end of a replay without ``loop``); returns 0 after a clean
    shutdown.

    ``source``: ``sim`` (RawPose on ``<fleet>/mocap/raw/*``), ``qualisys`` (QTM at
    ``qtm_host:qtm_port`` streaming 6D at ``qtm_frequency`` Hz; reconnects with backoff),
    ``natnet`` (OptiTrack Motive's rigid bodies at ``natnet_host``, unicast), ``ros2``
    (PoseStamped / Odometry CDR on ``ros2_poses`` keys) or
    ``replay`` (``replay_file``, a ``trajectories.csv``, at ``speed`` × real time), set up from
    ``feed_options``. Poses are validated against ``scenario``'s arena and bodies
    (``scenario_bodies_only``) and published on ``<fleet>/pose/<body>``; ``frozen_after`` (s)
    turns on the frozen-tracker check, ``faults`` (``BODY:KIND:START:END`` specs,
    ``mocap_gateway.faults``) spoil the feed on purpose. Raises ValueError for bad arguments
    before opening anything.
    """
    from stlfleet.protocol.transport import ZenohBus

    if source not in FEEDS:
        raise ValueError(f"source must be one of {', '.join(SOURCES)}, got {source!r}")
    keys = Keys(fleet)
    mapping = parse_body_map(body_map)
    bodies = scenario_bodies(scenario) if scenario_bodies_only else None
    pose_filter = PoseFilter(
        arena=scenario.arena,
        arena_tolerance=arena_tolerance,
        max_age=max_age,
        max_speed=max_speed,
        body_map=mapping,
        bodies=bodies,
        frozen_after=frozen_after,
    )
    injected = [parse_fault(spec) for spec in faults]
    if rate_limit is not None:
        _positive("rate_limit", rate_limit)
    _positive("log_interval", log_interval)
    open_feed = FEEDS[source](feed_options, keys)
    stop = stop or threading.Event()
    with stop_on_signals(stop, name="mocap_gateway"), ZenohBus(transport) as bus:
        feed = open_feed(bus)
        if injected:
            feed = FaultySource(feed, FaultInjector(injected))
            log.warning("mocap_gateway: injecting faults %s", ", ".join(faults))
        gateway = Gateway(
            pose_filter,
            lambda pose: bus.publish(keys.pose(pose.body), pose),
            rate_limit=rate_limit,
            name=f"mocap_gateway[{feed.name}]",
        )
        log.info(
            "mocap_gateway: running source=%s fleet=%s scenario=%s bodies=%s map=%s zid=%s",
            feed.name,
            keys.fleet,
            scenario.name,
            ",".join(sorted(bodies)) if bodies is not None else "any",
            mapping or "identity",
            bus.zid(),
        )
        run_gateway(feed, gateway, stop, log_interval=log_interval)
    log.info("mocap_gateway: stopped")
    return 0
