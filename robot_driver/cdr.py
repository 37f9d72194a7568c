"""ROS 2 messages as CDR bytes, the payload zenoh-bridge-ros2dds and rmw_zenoh carry.

The encoding is `rosbags`' (a maintained pure-Python implementation of the ROS 2 type system
and of the XCDR1 serialisation DDS uses): a 4-byte encapsulation header (``00 01 00 00`` for
little-endian CDR, ``00 00 00 00`` for big-endian), then the fields in declaration order, each
aligned to its own size counted from the end of the header. ``geometry_msgs/msg/Twist`` is two
``Vector3`` of three float64 each, so it is 4 + 48 bytes: linear x, y, z then angular x, y, z.

Only the types a fleet needs are used: ``geometry_msgs/msg/Twist`` (the driver's output),
``geometry_msgs/msg/PoseStamped`` and ``nav_msgs/msg/Odometry`` (poses a gateway reads). These
definitions have been the same in every ROS 2 distribution since Foxy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cache
from typing import Any

__all__ = [
    "POSE_TYPES",
    "TWIST",
    "CdrError",
    "PoseReading",
    "decode_pose",
    "decode_twist",
    "encode_odometry",
    "encode_pose_stamped",
    "encode_twist",
]

TWIST = "geometry_msgs/msg/Twist"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
ODOMETRY = "nav_msgs/msg/Odometry"
POSE_TYPES = (POSE_STAMPED, ODOMETRY)
"""Message types a gateway can read a pose from."""


class CdrError(ValueError):
    """Bytes that are not a CDR message of the expected type (or values that cannot be one)."""


@cache
def _store() -> Any:
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


def _serialize(msg: Any, typename: str) -> bytes:
    return bytes(_store().serialize_cdr(msg, typename, little_endian=True))


def _deserialize(data: bytes, typename: str) -> Any:
    from rosbags.serde import SerdeError

    try:
        return _store().deserialize_cdr(bytes(data), typename)
    except (SerdeError, ValueError, TypeError, IndexError) as exc:
        raise CdrError(f"not a CDR {typename}: {exc}") from None


def _finite(name: str, *values: float) -> None:
    if not all(math.isfinite(v) for v in values):
        raise CdrError(f"{name} must be finite, got {values!r}")


def encode_twist(linear: tuple[float, float, float], angular: tuple[float, float, float]) -> bytes:
    """``geometry_msgs/msg/Twist`` with ``linear`` (m/s) and ``angular`` (rad/s) velocities, as
    little-endian CDR with its encapsulation header (52 bytes)."""
    _finite("twist", *linear, *angular)
    types = _store().types
    vec = types["geometry_msgs/msg/Vector3"]
    msg = types[TWIST](
        linear=vec(*(float(v) for v in linear)), angular=vec(*(float(v) for v in angular))
    )
    return _serialize(msg, TWIST)


def decode_twist(data: bytes) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """(linear, angular) of a CDR ``geometry_msgs/msg/Twist`` (either byte order). Raises
    :class:`CdrError` for bytes that are not one, or for non-finite values."""
    msg = _deserialize(data, TWIST)
    lin = (float(msg.linear.x), float(msg.linear.y), float(msg.linear.z))
    ang = (float(msg.angular.x), float(msg.angular.y), float(msg.angular.z))
    _finite("twist", *lin, *ang)
    return lin, ang


@dataclass(frozen=True)
class PoseReading:
    """A pose read from a ROS 2 message: ``stamp`` (s, the header's), ``frame_id``,
    ``position`` (x, y, z) m and ``quaternion`` (w, x, y, z) — stlfleet's order, not ROS's."""

    stamp: float
    frame_id: str
    position: tuple[float, float, float]
    quaternion: tuple[float, float, float, float]


def decode_pose(data: bytes, typename: str) -> PoseReading:
    """The pose in a CDR ``geometry_msgs/msg/PoseStamped`` or ``nav_msgs/msg/Odometry``
    (``typename``); :class:`CdrError` if the bytes are not one. Values are not checked here (the
    gateway's filter rejects NaN and non-unit quaternions, counting why)."""
    if typename not in POSE_TYPES:
        raise CdrError(f"pose type must be one of {', '.join(POSE_TYPES)}, got {typename!r}")
    msg = _deserialize(data, typename)
    pose = msg.pose.pose if typename == ODOMETRY else msg.pose
    p, q = pose.position, pose.orientation
    stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
    return PoseReading(
        float(stamp),
        str(msg.header.frame_id),
        (float(p.x), float(p.y), float(p.z)),
        (float(q.w), float(q.x), float(q.y), float(q.z)),
    )


def _header(stamp: float, frame_id: str) -> Any:
    types = _store().types
    sec = math.floor(stamp)
    nanosec = min(round((stamp - sec) * 1e9), 999_999_999)
    return types["std_msgs/msg/Header"](
        stamp=types["builtin_interfaces/msg/Time"](sec=int(sec), nanosec=int(nanosec)),
        frame_id=frame_id,
    )


def _pose(position: tuple[float, float, float], quaternion: tuple[float, ...]) -> Any:
    types = _store().types
    w, x, y, z = (float(v) for v in quaternion)
    return types["geometry_msgs/msg/Pose"](
        position=types["geometry_msgs/msg/Point"](*(float(v) for v in position)),
        orientation=types["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w),
    )


def encode_pose_stamped(
    stamp: float,
    position: tuple[float, float, float],
    quaternion: tuple[float, float, float, float],
    frame_id: str = "map",
) -> bytes:
    """``geometry_msgs/msg/PoseStamped`` (quaternion given as w, x, y, z) as little-endian CDR."""
    msg = _store().types[POSE_STAMPED](
        header=_header(stamp, frame_id), pose=_pose(position, quaternion)
    )
    return _serialize(msg, POSE_STAMPED)


def encode_odometry(
    stamp: float,
    position: tuple[float, float, float],
    quaternion: tuple[float, float, float, float],
    frame_id: str = "odom",
    child_frame_id: str = "base_link",
) -> bytes:
    """``nav_msgs/msg/Odometry`` with that pose (zero twist and covariances) as little-endian
    CDR."""
    import numpy as np

    types = _store().types
    zeros = np.zeros(36, dtype=np.float64)
    vec = types["geometry_msgs/msg/Vector3"]
    msg = types[ODOMETRY](
        header=_header(stamp, frame_id),
        child_frame_id=child_frame_id,
        pose=types["geometry_msgs/msg/PoseWithCovariance"](
            pose=_pose(position, quaternion), covariance=zeros
        ),
        twist=types["geometry_msgs/msg/TwistWithCovariance"](
            twist=types[TWIST](linear=vec(0.0, 0.0, 0.0), angular=vec(0.0, 0.0, 0.0)),
            covariance=zeros.copy(),
        ),
    )
    return _serialize(msg, ODOMETRY)
