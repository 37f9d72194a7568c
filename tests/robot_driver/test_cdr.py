"""The ROS 2 CDR encoding of robot_driver.cdr (rosbags), checked three ways: against pycdr2 (a
second implementation, Cyclone DDS's IDL part), against the byte layout the DDS XCDR1
specification gives, and by round trips (bytes ⇄ values, both byte orders)."""

# no "from __future__ import annotations": pycdr2 reads the field types at class creation

import math
import struct
from dataclasses import dataclass

import pytest
from hypothesis import given
from hypothesis import strategies as st
from pycdr2 import IdlStruct
from pycdr2.types import array, float64, int32, uint32

from stlfleet.robot_driver import cdr

finite = st.floats(allow_nan=False, allow_infinity=False, width=64)


# geometry_msgs / nav_msgs as pycdr2 declares IDL types (the field order of the .msg files)
@dataclass
class Vector3(IdlStruct, typename="geometry_msgs::msg::Vector3"):
    x: float64
    y: float64
    z: float64


@dataclass
class Twist(IdlStruct, typename="geometry_msgs::msg::Twist"):
    linear: Vector3
    angular: Vector3


@dataclass
class Time(IdlStruct, typename="builtin_interfaces::msg::Time"):
    sec: int32
    nanosec: uint32


@dataclass
class Header(IdlStruct, typename="std_msgs::msg::Header"):
    stamp: Time
    frame_id: str


@dataclass
class Quaternion(IdlStruct, typename="geometry_msgs::msg::Quaternion"):
    x: float64
    y: float64
    z: float64
    w: float64


@dataclass
class Pose(IdlStruct, typename="geometry_msgs::msg::Pose"):
    position: Vector3
    orientation: Quaternion


@dataclass
class PoseStamped(IdlStruct, typename="geometry_msgs::msg::PoseStamped"):
    header: Header
    pose: Pose


@dataclass
class PoseWithCovariance(IdlStruct, typename="geometry_msgs::msg::PoseWithCovariance"):
    pose: Pose
    covariance: array[float64, 36]


@dataclass
class TwistWithCovariance(IdlStruct, typename="geometry_msgs::msg::TwistWithCovariance"):
    twist: Twist
    covariance: array[float64, 36]


@dataclass
class Odometry(IdlStruct, typename="nav_msgs::msg::Odometry"):
    header: Header
    child_frame_id: str
    pose: PoseWithCovariance
    twist: TwistWithCovariance


@given(st.tuples(finite, finite, finite), st.tuples(finite, finite, finite))
def test_twist_bytes_equal_pycdr2s(linear: tuple, angular: tuple) -> None:
    ours = cdr.encode_twist(linear, angular)
    theirs = Twist(Vector3(*linear), Vector3(*angular)).serialize()
    assert ours == theirs
    back = Twist.deserialize(ours)
    assert (back.linear.x, back.angular.z) == (linear[0], angular[2])
    assert cdr.decode_twist(theirs) == (linear, angular)


def test_twist_follows_the_documented_layout() -> None:
    # encapsulation CDR_LE = 0x0001 (big-endian identifier), options 0; then 6 float64 LE
    data = cdr.encode_twist((0.5, -0.1, 0.0), (0.0, 0.0, 0.25))
    assert data[:4] == b"\x00\x01\x00\x00"
    assert len(data) == 4 + 6 * 8
    assert data[4:] == struct.pack("<6d", 0.5, -0.1, 0.0, 0.0, 0.0, 0.25)
    # a big-endian sender (CDR_BE = 0x0000) decodes to the same values
    big = b"\x00\x00\x00\x00" + struct.pack(">6d", 0.5, -0.1, 0.0, 0.0, 0.0, 0.25)
    assert cdr.decode_twist(big) == ((0.5, -0.1, 0.0), (0.0, 0.0, 0.25))


def test_pose_stamped_follows_the_documented_layout() -> None:
    data = cdr.encode_pose_stamped(12.25, (1.0, 2.0, 0.0), (0.5, 0.5, 0.5, 0.5), "map")
    # header: int32 sec, uint32 nanosec, string (uint32 length incl. NUL, bytes), then padding
    # to 8 (counted after the 4-byte encapsulation) before the pose's float64s: x y z, x y z w
    head = b"\x00\x01\x00\x00" + struct.pack("<iiI", 12, 250_000_000, 4) + b"map\x00"
    assert data[: len(head)] == head
    body = data[4:]
    offset = (len(head) - 4 + 7) // 8 * 8
    assert struct.unpack_from("<7d", body, offset) == (1.0, 2.0, 0.0, 0.5, 0.5, 0.5, 0.5)
    assert (
        data
        == PoseStamped(
            Header(Time(12, 250_000_000), "map"),
            Pose(Vector3(1.0, 2.0, 0.0), Quaternion(0.5, 0.5, 0.5, 0.5)),
        ).serialize()
    )


@given(
    st.floats(0, 2e9),
    st.tuples(finite, finite, finite),
    st.text(st.characters(codec="ascii", exclude_characters="\x00"), max_size=20),
)
def test_poses_read_from_pycdr2_messages(stamp: float, position: tuple, frame: str) -> None:
    sec = math.floor(stamp)
    nsec = min(int((stamp - sec) * 1e9), 999_999_999)
    quat = Quaternion(0.0, 0.0, math.sin(0.3), math.cos(0.3))  # ROS order x, y, z, w
    pose = Pose(Vector3(*position), quat)
    header = Header(Time(int(sec), nsec), frame)
    stamped = PoseStamped(header, pose).serialize()
    odom = Odometry(
        header,
        "base_link",
        PoseWithCovariance(pose, [0.0] * 36),
        TwistWithCovariance(Twist(Vector3(0, 0, 0), Vector3(0, 0, 0)), [0.0] * 36),
    ).serialize()
    for data, typename in ((stamped, cdr.POSE_STAMPED), (odom, cdr.ODOMETRY)):
        got = cdr.decode_pose(data, typename)
        assert got.position == position
        assert got.quaternion == (math.cos(0.3), 0.0, 0.0, math.sin(0.3))  # w first
        assert got.frame_id == frame
        assert got.stamp == pytest.approx(sec + nsec * 1e-9)
    # and ours encodes what pycdr2 reads
    mine = cdr.encode_odometry(2.5, position, (1.0, 0.0, 0.0, 0.0))
    back = Odometry.deserialize(mine)
    assert (back.pose.pose.position.x, back.pose.pose.orientation.w) == (position[0], 1.0)


@pytest.mark.parametrize(
    "data",
    [b"", b"\x00\x01", b"\x00\x01\x00\x00" + b"\x00" * 20, b"\x07\x07\x00\x00" + bytes(48), b"x"],
)
def test_bytes_that_are_not_a_twist_are_refused(data: bytes) -> None:
    with pytest.raises(cdr.CdrError):
        cdr.decode_twist(data)


def test_non_finite_twists_are_refused_both_ways() -> None:
    with pytest.raises(cdr.CdrError):
        cdr.encode_twist((math.nan, 0.0, 0.0), (0.0, 0.0, 0.0))
    nan = b"\x00\x01\x00\x00" + struct.pack("<6d", math.inf, 0, 0, 0, 0, 0)
    with pytest.raises(cdr.CdrError, match="finite"):
        cdr.decode_twist(nan)
    with pytest.raises(cdr.CdrError, match="pose type"):
        cdr.decode_pose(b"", "geometry_msgs/msg/Twist")
