from stlfleet.protocol.keys import Keys
from stlfleet.protocol.messages import Clock, HumanCommand, MValue, Plan, Pose, RawPose
from stlfleet.protocol.routing import misrouted

K = Keys("fleetA")


def test_messages_on_their_own_keys_pass() -> None:
    assert misrouted(K, K.clock(), Clock(1.0, 10, 0.1)) is None
    assert misrouted(K, K.pose("agent1"), Pose("agent1", 0.0, 1.0, 2.0, 0.0)) is None
    raw = RawPose("agent1", 0.0, (1.0, 2.0, 0.0), (1.0, 0.0, 0.0, 0.0))
    assert misrouted(K, K.mocap_raw("agent1"), raw) is None
    assert (
        misrouted(K, K.human_command(), HumanCommand("c", 0.0, "all agents follow me now")) is None
    )
    assert misrouted(K, K.mvalue(2), MValue(2, 0, 0.0, 1.0, 0.0, 0.0)) is None


def test_wrong_key_type_or_sender_is_named() -> None:
    assert misrouted(K, K.plan(1), Clock(1.0, 10, 0.1))[0] == "wrong_key"
    assert misrouted(K, K.pose("agent2"), Pose("agent1", 0.0, 1.0, 2.0, 0.0))[0] == "wrong_key"
    assert misrouted(K, K.mocap_raw("agent1"), Pose("agent1", 0.0, 1.0, 2.0, 0.0))[0] == "wrong_key"
    assert misrouted(K, K.plan(1), MValue(1, 0, 0.0, 1.0, 0.0, 0.0))[0] == "wrong_type"
    kind, detail = misrouted(K, K.mvalue(3), MValue(1, 0, 0.0, 1.0, 0.0, 0.0))
    assert kind == "wrong_sender" and "agent 1" in detail and "agent 3" in detail
    plan = Plan(1, 0, 0.0, 0.1, (0.0,), (0.0,))
    assert misrouted(Keys("other"), K.plan(1), plan)[0] == "wrong_type"  # another fleet's key


def test_accept_counts_undecodable_and_misrouted_payloads() -> None:
    from stlfleet.protocol.codec import DropCounter, encode
    from stlfleet.protocol.routing import accept

    drops = DropCounter()
    good = MValue(2, 0, 0.0, 1.0, 0.0, 0.0)
    assert accept(K, K.mvalue(2), encode(good), drops) == good
    assert accept(K, K.mvalue(3), encode(good), drops) is None  # another agent's key
    assert accept(K, K.mvalue(2), b"\x00junk", drops) is None
    kinds = {kind for kind, _key in drops.counts()}
    assert drops.total == 2 and "wrong_sender" in kinds and len(kinds) == 2
