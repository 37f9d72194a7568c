"""ROS 2 pose source of the stlfleet mocap gateway: ``geometry_msgs/msg/PoseStamped`` or
``nav_msgs/msg/Odometry`` CDR from Zenoh keys, one key per fleet body.

This is how a robot that localises itself (or a motion-capture ROS 2 driver, e.g. a VRPN or
mocap4ros2 node) feeds the fleet: zenoh-bridge-ros2dds exposes its topic ``/robot1/pose`` as
the key ``robot1/pose``, and this source turns each message into a
:class:`~mocap_gateway.sources.MocapSample` (metres, quaternion) for the gateway's filter. The
pose must be in the arena's frame (``header.frame_id`` is passed on in the log only): an
odometry frame that starts at the robot's power-on pose is not the arena.

Samples are stamped with mission time on arrival (``mission_clock``), not with the message's
header stamp: robots' clocks are not the fleet's, and many drivers leave the stamp at zero.
Bytes that are not a message of the key's type become a ``bad_cdr`` drop.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING

from stlfleet.mocap_gateway.sources import (
    MissionClock,
    MocapSample,
    Source,
    SourceDrop,
    SourceItem,
    relay,
)
from stlfleet.protocol.inbox import Inbox
from stlfleet.robot_driver.cdr import POSE_TYPES, CdrError, decode_pose

if TYPE_CHECKING:
    from stlfleet.protocol.bus import Bus

__all__ = ["PoseTopic", "Ros2PoseSource"]


@dataclass(frozen=True)
class PoseTopic:
    """The Zenoh ``key`` carrying fleet body ``body``'s pose as a ``typename`` message."""

    key: str
    body: str
    typename: str

    def __post_init__(self) -> None:
        if self.typename not in POSE_TYPES:
            raise ValueError(
                f"{self.key}: pose type must be one of {POSE_TYPES}, not {self.typename!r}"
            )


class Ros2PoseSource(Source):
    """Poses of ROS 2 messages on Zenoh keys (see the module docstring)."""

    name = "ros2"

    def __init__(
        self,
        bus: Bus,
        topics: Mapping[str, PoseTopic] | list[PoseTopic],
        mission_clock: Callable[[], float] | None = None,
        maxsize: int = 10_000,
    ) -> None:
        items = list(topics.values()) if isinstance(topics, Mapping) else list(topics)
        if not items:
            raise ValueError("the ros2 source needs at least one pose key")
        self.topics = {t.key: t for t in items}
        self._bus = bus
        self._clock = mission_clock or MissionClock()
        self._maxsize = maxsize
        self._frames: dict[str, int] = {}

    def convert(self, key: str, payload: bytes, t: float) -> SourceItem:
        """One message of ``key`` received at mission time ``t``: a sample, or why not."""
        topic = self.topics.get(key)
        if topic is None:
            return SourceDrop("wrong_key", key, "not a configured pose key")
        try:
            pose = decode_pose(payload, topic.typename)
        except CdrError as exc:
            return SourceDrop("bad_cdr", key, str(exc))
        frame = self._frames.get(key, 0) + 1
        self._frames[key] = frame
        return MocapSample(
            body=topic.body,
            t=t,
            position=pose.position,
            quaternion=pose.quaternion,
            units="m",
            frame=frame,
            source=self.name,
        )

    def samples(self, stop: threading.Event) -> Iterator[SourceItem | None]:
        box: Inbox[tuple[str, bytes, float]] = Inbox(self._maxsize)
        decls = [
            self._bus.subscribe(key, lambda k, p: box.put((k, p, self._clock())))
            for key in sorted(self.topics)
        ]
        try:
            yield from relay(box, stop, "<ros2>", lambda item: self.convert(*item))
        finally:
            for decl in decls:
                decl.undeclare()
