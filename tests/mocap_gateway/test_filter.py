"""The stlfleet mocap gateway's pure parts: PoseFilter (every rejection reason, headings from
quaternions and QTM rotation matrices, mm → m, recovery) and Gateway (counting, logging once,
rate limit, never dying on input)."""

from __future__ import annotations

import logging
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from stlfleet.mocap_gateway.gateway import (
    REASONS,
    Gateway,
    PoseFilter,
    Rejection,
    heading_from_quaternion,
    heading_from_rotation,
    parse_body_map,
)
from stlfleet.mocap_gateway.sources import MocapSample, SourceDrop
from stlfleet.planner.scenario import Arena
from stlfleet.protocol.messages import Pose, RawPose

ARENA = Arena(3.8, 4.6)
BODIES = {"agent1", "agent2", "agent3", "human"}


def quat(theta: float) -> tuple[float, float, float, float]:
    return (math.cos(theta / 2), 0.0, 0.0, math.sin(theta / 2))


def rz(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def ry(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def qtm_rotation(r: np.ndarray) -> tuple[float, ...]:
    """A rotation matrix as QTM's 6D component carries it: column-major."""
    return tuple(float(v) for v in r.flatten(order="F"))


def sample(
    body: str = "agent1",
    t: float = 1.0,
    x: float = 1.0,
    y: float = 2.0,
    theta: float = 0.0,
    **kw: object,
) -> MocapSample:
    fields: dict[str, object] = {"quaternion": quat(theta)}
    fields.update(kw)
    return MocapSample(body=body, t=t, position=(x, y, 0.0), **fields)  # type: ignore[arg-type]


def make_filter(**kw: object) -> PoseFilter:
    args: dict[str, object] = {"arena": ARENA, "bodies": BODIES}
    args.update(kw)
    return PoseFilter(**args)  # type: ignore[arg-type]


def rejected(result: Pose | Rejection, reason: str) -> Rejection:
    assert isinstance(result, Rejection), f"expected a {reason} rejection, got {result}"
    assert result.reason == reason, result
    assert result.reason in REASONS
    return result


def accepted(result: Pose | Rejection) -> Pose:
    assert isinstance(result, Pose), f"expected a pose, got {result}"
    return result


# --------------------------------------------------------------------------------------------
# headings and units


@pytest.mark.parametrize("theta", [0.0, 0.3, math.pi / 2, 2.5, -0.7, -math.pi / 2, -3.0, 3.1])
def test_heading_from_quaternion_known_angles(theta: float) -> None:
    assert heading_from_quaternion(quat(theta)) == pytest.approx(theta, abs=1e-9)
    pose = accepted(make_filter().accept(sample(theta=theta)))
    assert pose.theta == pytest.approx(theta, abs=1e-9)


@pytest.mark.parametrize("theta", [0.0, 0.3, math.pi / 2, 2.5, -0.7, -3.0])
def test_heading_from_qtm_rotation_matrix_known_angles(theta: float) -> None:
    m = qtm_rotation(rz(theta))
    assert heading_from_rotation(m) == pytest.approx(theta, abs=1e-9)
    pose = accepted(make_filter().accept(sample(quaternion=None, rotation=m)))
    assert pose.theta == pytest.approx(theta, abs=1e-9)


def test_rotation_matrix_is_read_column_major() -> None:
    """Rz(0.5) read row-major would give −0.5: the layout matters and is QTM's column order."""
    r = rz(0.5)
    assert heading_from_rotation(qtm_rotation(r)) == pytest.approx(0.5)
    assert heading_from_rotation(tuple(r.flatten(order="C"))) == pytest.approx(-0.5)
    # the same element order qtm-rt's fake server (and QTM) send for Rz(θ)
    from tests.mocap_gateway.qtm_server import rotation_z

    assert rotation_z(0.5) == pytest.approx(qtm_rotation(r))


def test_heading_ignores_a_small_tilt() -> None:
    theta = 1.2
    m = qtm_rotation(rz(theta) @ ry(0.15))
    assert heading_from_rotation(m) == pytest.approx(theta, abs=1e-9)
    tilted_q = (math.cos(0.1), math.sin(0.1), 0.0, 0.0)  # roll of 0.2 rad, no yaw
    assert heading_from_quaternion(tilted_q) == pytest.approx(0.0, abs=1e-9)


def test_heading_wraps_to_minus_pi_pi() -> None:
    pose = accepted(make_filter().accept(sample(theta=3 * math.pi / 2)))
    assert pose.theta == pytest.approx(-math.pi / 2)


def test_millimetres_become_metres() -> None:
    s = MocapSample(
        "agent1", 1.0, (1500.0, 2500.0, 80.0), rotation=qtm_rotation(rz(0.4)), units="mm"
    )
    pose = accepted(make_filter().accept(s))
    assert (pose.x, pose.y, pose.theta) == pytest.approx((1.5, 2.5, 0.4))


def test_raw_pose_is_accepted_directly() -> None:
    raw = RawPose("agent2", 3.0, (1.0, 1.5, 0.0), quat(-1.0), valid=True, frame=7)
    pose = accepted(make_filter().accept(raw))
    assert pose == Pose("agent2", 3.0, 1.0, 1.5, pytest.approx(-1.0), frame=7)


def test_body_map_renames_and_identity_is_the_default() -> None:
    f = make_filter(body_map={"Rigid Body 1": "agent1"})
    assert accepted(f.accept(sample(body="Rigid Body 1"))).body == "agent1"
    assert accepted(f.accept(sample(body="human", t=1.1))).body == "human"


# --------------------------------------------------------------------------------------------
# every rejection reason


def test_bad_body_name_is_rejected() -> None:
    rejected(make_filter(bodies=None).accept(sample(body="Rigid Body 1")), "bad_body")
    rejected(make_filter(bodies=None, body_map={"r": "a/b"}).accept(sample(body="r")), "bad_body")


def test_unknown_body_is_rejected_and_any_body_passes_without_a_set() -> None:
    rejected(make_filter().accept(sample(body="wand")), "unknown_body")
    accepted(make_filter(bodies=None).accept(sample(body="wand")))


def test_untracked_body_is_rejected() -> None:
    r = rejected(make_filter().accept(sample(valid=False)), "untracked")
    assert r.body == "agent1"


@pytest.mark.parametrize(
    "override",
    [
        {"x": math.nan},
        {"y": math.inf},
        {"t": math.nan},
        {"t": -math.inf},
        {"quaternion": (math.nan, 0.0, 0.0, 1.0)},
        {"quaternion": None, "rotation": (math.nan,) * 9},
    ],
)
def test_non_finite_values_are_rejected(override: dict[str, object]) -> None:
    rejected(make_filter().accept(sample(**override)), "non_finite")  # type: ignore[arg-type]


@pytest.mark.parametrize(
    "override",
    [
        {"quaternion": (0.0, 0.0, 0.0, 0.0)},
        {"quaternion": (2.0, 0.0, 0.0, 0.0)},  # not a unit quaternion
        {"quaternion": (math.cos(math.pi / 4), 0.0, math.sin(math.pi / 4), 0.0)},  # x axis up
        {"quaternion": None},
        {"quaternion": None, "rotation": (1.0,) * 9},  # not orthonormal
        {"quaternion": None, "rotation": (0.0, 0.0, 1.0, 0.0, 1.0, 0.0, -1.0, 0.0, 0.0)},  # x up
        {"quaternion": None, "rotation": (1.0, 0.0, 0.0)},  # wrong length
    ],
)
def test_bad_rotation_is_rejected(override: dict[str, object]) -> None:
    rejected(make_filter().accept(sample(**override)), "bad_rotation")  # type: ignore[arg-type]


def test_bad_position_and_units_are_rejected() -> None:
    f = make_filter()
    short = MocapSample("agent1", 1.0, (1.0, 2.0), quaternion=quat(0.0))  # type: ignore[arg-type]
    rejected(f.accept(short), "non_finite")
    rejected(f.accept(sample(units="cm")), "bad_units")


def test_outside_arena_is_rejected_beyond_the_tolerance() -> None:
    f = make_filter(arena_tolerance=0.2)
    accepted(f.accept(sample(x=-0.15, y=4.7, t=1.0)))
    rejected(f.accept(sample(x=-0.25, t=1.1)), "outside_arena")
    rejected(f.accept(sample(x=10.0, y=10.0, t=1.2)), "outside_arena")
    rejected(f.accept(sample(body="human", y=4.85, t=1.3)), "outside_arena")


def test_stale_sample_is_rejected_relative_to_the_newest() -> None:
    f = make_filter(max_age=0.5)
    accepted(f.accept(sample(body="agent1", t=10.0)))
    accepted(f.accept(sample(body="agent2", t=9.6)))  # 0.4 s behind: fine
    r = rejected(f.accept(sample(body="agent3", t=9.4)), "stale")
    assert "0.600" in r.detail


def test_out_of_order_and_duplicate_samples_are_rejected() -> None:
    f = make_filter()
    accepted(f.accept(sample(t=2.0)))
    rejected(f.accept(sample(t=2.0)), "out_of_order")
    rejected(f.accept(sample(t=1.9)), "out_of_order")
    accepted(f.accept(sample(t=2.1)))


def test_future_sample_is_rejected() -> None:
    f = make_filter(max_lead=5.0)
    accepted(f.accept(sample(t=2.0)))
    rejected(f.accept(sample(t=1e9)), "future")
    accepted(f.accept(sample(t=2.1)))


def test_jump_faster_than_max_speed_is_rejected() -> None:
    f = make_filter(max_speed=1.0, position_noise=0.02)
    accepted(f.accept(sample(t=1.0, x=1.0)))
    accepted(f.accept(sample(t=1.1, x=1.11)))  # 1.1 m/s but within noise allowance
    r = rejected(f.accept(sample(t=1.2, x=2.0)), "jump")  # 8.9 m/s
    assert "limit 1.0 m/s" in r.detail
    # the glitch was not accepted: speed is still judged from the last good sample
    accepted(f.accept(sample(t=1.3, x=1.25)))
    # another body is judged on its own
    accepted(f.accept(sample(body="agent2", t=1.3, x=3.0)))


def test_rejected_samples_do_not_advance_the_clock() -> None:
    f = make_filter(max_age=0.5)
    accepted(f.accept(sample(t=1.0)))
    rejected(f.accept(sample(body="agent2", t=50.0, x=10.0)), "outside_arena")
    accepted(f.accept(sample(body="agent2", t=1.05)))


# --------------------------------------------------------------------------------------------
# recovery


def test_clock_reset_of_the_feed_is_resynchronised() -> None:
    """A restarted simulator counts from t = 0 again: after resync_after stale samples in a row
    the filter forgets its clock instead of rejecting the feed forever."""
    f = make_filter(resync_after=5)
    for k in range(10):
        accepted(f.accept(sample(t=100.0 + 0.1 * k)))
    results = [f.accept(sample(t=0.1 * k)) for k in range(1, 8)]
    assert [isinstance(r, Pose) for r in results] == [False] * 4 + [True] * 3
    notices = f.take_notices()
    assert len(notices) == 1 and "resynchronising" in notices[0]
    assert f.take_notices() == []


def test_persistent_jump_is_reacquired() -> None:
    """If the last good position was itself wrong, the body is not locked out forever."""
    f = make_filter(max_speed=1.0, reacquire_after=3)
    accepted(f.accept(sample(t=1.0, x=0.5)))
    results = [f.accept(sample(t=1.0 + 0.1 * k, x=3.0)) for k in range(1, 5)]
    assert [isinstance(r, Pose) for r in results] == [False, False, True, True]
    assert any("reacquiring" in n for n in f.take_notices())


def test_reset_forgets_everything() -> None:
    f = make_filter()
    accepted(f.accept(sample(t=5.0)))
    f.reset()
    accepted(f.accept(sample(t=1.0, x=3.0)))


@pytest.mark.parametrize(
    "kwargs",
    [{"max_age": 0}, {"max_speed": -1.0}, {"arena_tolerance": -0.1}, {"resync_after": 0}],
)
def test_bad_filter_settings_are_refused(kwargs: dict[str, float]) -> None:
    with pytest.raises(ValueError):
        make_filter(**kwargs)


finite_or_not = st.floats(allow_nan=True, allow_infinity=True, width=64)


@settings(max_examples=300, deadline=None)
@given(
    body=st.text(max_size=12),
    t=finite_or_not,
    pos=st.lists(finite_or_not, min_size=0, max_size=4).map(tuple),
    q=st.none() | st.tuples(finite_or_not, finite_or_not, finite_or_not, finite_or_not),
    rot=st.none() | st.lists(finite_or_not, min_size=0, max_size=12).map(tuple),
    units=st.sampled_from(["m", "mm", "km"]),
    valid=st.booleans(),
)
def test_filter_never_raises_and_only_emits_sane_poses(
    body: str,
    t: float,
    pos: tuple[float, float, float],
    q: tuple[float, float, float, float] | None,
    rot: tuple[float, ...] | None,
    units: str,
    valid: bool,
) -> None:
    f = make_filter(bodies=None)
    s = MocapSample(body, t, pos, q, rot, units, valid)  # type: ignore[arg-type]
    result = f.accept(s)
    if isinstance(result, Pose):
        assert all(math.isfinite(v) for v in (result.t, result.x, result.y, result.theta))
        assert -math.pi <= result.theta <= math.pi
        assert ARENA.contains(result.x, result.y, 0.2)
    else:
        assert result.reason in REASONS


# --------------------------------------------------------------------------------------------
# the gateway around the filter


def test_gateway_counts_drops_by_reason_and_logs_each_once(
    caplog: pytest.LogCaptureFixture,
) -> None:
    out: list[Pose] = []
    gw = Gateway(make_filter(), out.append, name="gw")
    with caplog.at_level(logging.WARNING, logger="mocap_gateway"):
        gw.handle(sample(t=1.0))
        for k in range(3):
            gw.handle(sample(t=1.1 + k, x=math.nan))
        gw.handle(sample(body="agent2", t=1.2, valid=False))
        gw.handle(SourceDrop("malformed", "agent1", "not msgpack", count=2))
        gw.handle(None)
    assert [p.body for p in out] == ["agent1"]
    counts = gw.drops.counts()
    assert counts == {
        ("non_finite", "agent1"): 3,
        ("untracked", "agent2"): 1,
        ("malformed", "agent1"): 2,
    }
    warnings = [r.getMessage() for r in caplog.records]
    assert len([w for w in warnings if "dropping" in w]) == 3, warnings
    # and one fault episode of agent 1, which had good poses before (agent 2 never had one)
    assert [w for w in warnings if "pose fault" in w] == [
        "gw: pose fault: agent1 non_finite at t=1.10 s (NaN, inf or missing value: t=1.1 "
        "pos=(nan, 2.0, 0.0)); agents get no pose of it"
    ]
    assert gw.drop_totals() == {"malformed": 2, "non_finite": 3, "untracked": 1}
    line = gw.summary()
    assert line == (
        "gw: published 1 (agent1 1); throttled 0; dropped 6: malformed 2, non_finite 3, untracked 1"
    )


def test_gateway_rate_limit_by_sample_time() -> None:
    out: list[Pose] = []
    gw = Gateway(make_filter(), out.append, rate_limit=10.0)
    for k in range(20):  # 100 Hz for 0.2 s
        gw.handle(sample(t=1.0 + 0.01 * k))
    assert [round(p.t, 2) for p in out] == [1.0, 1.1]
    assert gw.throttled == 18


def test_gateway_survives_a_failing_publisher() -> None:
    def boom(_pose: Pose) -> None:
        raise RuntimeError("session closed")

    gw = Gateway(make_filter(), boom)
    assert gw.handle(sample(t=1.0)) is None
    assert gw.drops.counts() == {("publish_error", "agent1"): 1}


def test_parse_body_map() -> None:
    assert parse_body_map(None) == {}
    assert parse_body_map(["Rigid1=agent1", "Rigid2=agent2,Helmet=human"]) == {
        "Rigid1": "agent1",
        "Rigid2": "agent2",
        "Helmet": "human",
    }
    assert parse_body_map({"a": "agent1"}) == {"a": "agent1"}
    for bad in (["Rigid1"], ["=agent1"], ["r=bad body"], ["r=agent1", "r=agent2"]):
        with pytest.raises(ValueError):
            parse_body_map(bad)
