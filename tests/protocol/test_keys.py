"""Key expressions of an stlfleet fleet: builders, wildcards, parsers and validation."""

from __future__ import annotations

import dataclasses

import pytest
from hypothesis import given
from hypothesis import strategies as st

from stlfleet.protocol.keys import AGENT_TOPICS, Keys

K = Keys()


def test_default_prefix_is_stlfleet() -> None:
    assert K.fleet == "stlfleet"
    assert K.everything() == "stlfleet/**"


def test_builders_follow_the_architecture_table() -> None:
    assert K.alive_agent(2) == "stlfleet/alive/agent/2"
    assert K.mvalue(2) == "stlfleet/agent/2/mvalue"
    assert K.plan(2) == "stlfleet/agent/2/plan"
    assert K.cmd_vel(2) == "stlfleet/agent/2/cmd_vel"
    assert K.telemetry(2) == "stlfleet/agent/2/telemetry"
    assert K.ack(2) == "stlfleet/agent/2/ack"
    assert K.bid(2) == "stlfleet/agent/2/bid"
    assert K.mocap_raw("agent1") == "stlfleet/mocap/raw/agent1"
    assert K.pose("human") == "stlfleet/pose/human"
    assert K.human_command() == "stlfleet/human/command"
    assert K.clock() == "stlfleet/clock"


def test_wildcards() -> None:
    assert K.alive_agents() == "stlfleet/alive/agent/*"
    assert K.mvalues() == "stlfleet/agent/*/mvalue"
    assert K.plans() == "stlfleet/agent/*/plan"
    assert K.cmd_vels() == "stlfleet/agent/*/cmd_vel"
    assert K.telemetries() == "stlfleet/agent/*/telemetry"
    assert K.acks() == "stlfleet/agent/*/ack"
    assert K.bids() == "stlfleet/agent/*/bid"
    assert K.mocap_raws() == "stlfleet/mocap/raw/*"
    assert K.poses() == "stlfleet/pose/*"


def test_custom_prefix_with_separators() -> None:
    keys = Keys("lab/fleet-A_2")
    assert keys.plan(1) == "lab/fleet-A_2/agent/1/plan"
    assert keys.everything() == "lab/fleet-A_2/**"
    assert keys.agent_id("lab/fleet-A_2/agent/1/plan") == 1
    assert keys.agent_id("stlfleet/agent/1/plan") is None  # another fleet


@pytest.mark.parametrize(
    "prefix",
    [
        "",
        "/stlfleet",
        "stlfleet/",
        "a//b",
        "fleet*",
        "a/**",
        "a$b",
        "a#b",
        "a?b",
        "a b",
        "é",
        "a/./b",
        "stl\nfleet",
        3,
        None,
    ],
)
def test_bad_prefixes_rejected(prefix: object) -> None:
    with pytest.raises(ValueError):
        Keys(prefix)  # type: ignore[arg-type]


def test_keys_is_frozen() -> None:
    with pytest.raises(dataclasses.FrozenInstanceError):
        K.fleet = "other"  # type: ignore[misc]


@pytest.mark.parametrize("body", ["", "a/b", "*", "**", "agent 1", "hu$man", "x?", "x#"])
def test_bad_bodies_rejected(body: str) -> None:
    with pytest.raises(ValueError):
        K.pose(body)
    with pytest.raises(ValueError):
        K.mocap_raw(body)


@pytest.mark.parametrize("agent", [-1, 10**9])
def test_bad_agent_ids_rejected(agent: int) -> None:
    with pytest.raises(ValueError):
        K.plan(agent)


@pytest.mark.parametrize("agent", [True, 1.0, "1", None])
def test_non_int_agent_ids_rejected(agent: object) -> None:
    with pytest.raises(TypeError):
        K.alive_agent(agent)  # type: ignore[arg-type]


@given(agent=st.integers(0, 999_999_999))
def test_agent_id_parses_every_per_agent_key(agent: int) -> None:
    for build in (K.alive_agent, K.mvalue, K.plan, K.cmd_vel, K.telemetry, K.ack, K.bid):
        assert K.agent_id(build(agent)) == agent
    for topic in AGENT_TOPICS:
        assert K.topic(f"stlfleet/agent/{agent}/{topic}") == topic


@given(body=st.from_regex(r"[A-Za-z0-9_-]+", fullmatch=True))
def test_body_parses_pose_and_mocap_keys(body: str) -> None:
    assert K.body(K.pose(body)) == body
    assert K.body(K.mocap_raw(body)) == body


@pytest.mark.parametrize(
    "key",
    [
        "stlfleet/agent/07/plan",  # not canonical
        "stlfleet/agent/+7/plan",
        "stlfleet/agent/x/plan",
        "stlfleet/agent/*/plan",
        "stlfleet/agent/1/unknown",
        "stlfleet/agent/1",
        "stlfleet/agent/1/plan/extra",
        "stlfleet/alive/agent/",
        "stlfleet/alive/agent/1/x",
        "stlfleet/pose/agent1",
        "stlfleet/clock",
        "other/agent/1/plan",
        "stlfleetx/agent/1/plan",
        "stlfleet/agent/" + "9" * 5000 + "/plan",
        "",
    ],
)
def test_agent_id_none_for_other_keys(key: str) -> None:
    assert K.agent_id(key) is None


@pytest.mark.parametrize(
    "key",
    [
        "stlfleet/pose/*",
        "stlfleet/pose/",
        "stlfleet/pose/a/b",
        "stlfleet/mocap/raw/*",
        "stlfleet/mocap/agent1",
        "stlfleet/agent/1/plan",
        "other/pose/agent1",
        "stlfleet/pose/a b",
    ],
)
def test_body_none_for_other_keys(key: str) -> None:
    assert K.body(key) is None


def test_topic_none_for_non_agent_keys() -> None:
    assert K.topic("stlfleet/alive/agent/1") is None
    assert K.topic("stlfleet/clock") is None
