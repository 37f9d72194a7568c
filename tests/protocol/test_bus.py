"""The bus protocol and the in-memory bus: key-expression matching as Zenoh does it, the codec's
bytes on the wire, liveliness across sessions, and a Zenoh session that agrees on every match."""

from __future__ import annotations

import time

import pytest

from stlfleet.protocol.bus import Bus, MemoryBus, Subscription
from stlfleet.protocol.codec import decode
from stlfleet.protocol.keys import Keys
from stlfleet.protocol.messages import Clock, Pose
from stlfleet.protocol.transport import Inbox, TransportOptions, ZenohBus
from tests.support import free_port

KEYS = Keys("f")

# (subscription, published key, delivered?) — Zenoh's rules: * is one chunk, ** any number
MATCHES = [
    ("f/pose/*", "f/pose/agent1", True),
    ("f/pose/*", "f/pose", False),
    ("f/pose/*", "f/pose/agent1/extra", False),
    ("f/agent/*/plan", "f/agent/3/plan", True),
    ("f/agent/*/plan", "f/agent/3/mvalue", False),
    ("f/**", "f/agent/3/plan", True),
    ("f/**", "f", True),  # ** matches zero chunks too
    ("f/**/plan", "f/agent/3/plan", True),
    ("f/**/plan", "f/plan", True),
    ("f/clock", "f/clock", True),
    ("f/clock", "f/clocks", False),
    ("f/clock", "g/clock", False),
    ("f/agent/3/plan", "f/agent/*/plan", True),  # a put on a wildcard reaches what it covers
    ("f/pose/agent$*", "f/pose/agent7", True),
    ("f/pose/agent$*", "f/pose/human", False),
]


def received(bus: MemoryBus, sub_expr: str, key: str) -> list[tuple[str, bytes]]:
    inbox = Inbox()
    decl = bus.subscribe(sub_expr, inbox.handler)
    bus.publish_bytes(key, b"x")
    decl.undeclare()
    return inbox.drain()


@pytest.mark.parametrize(("sub_expr", "key", "delivered"), MATCHES)
def test_memory_bus_matches_key_expressions_as_zenoh(sub_expr: str, key: str, delivered: bool):
    got = received(MemoryBus(), sub_expr, key)
    assert got == ([(key, b"x")] if delivered else [])


@pytest.mark.network
@pytest.mark.timeout(30)
def test_a_zenoh_session_delivers_exactly_what_the_memory_bus_does() -> None:
    """The same table through one real Zenoh session (local delivery, no peers)."""
    with ZenohBus(TransportOptions(listen=("tcp/127.0.0.1:0",), multicast_scouting=False)) as zbus:
        assert isinstance(zbus, Bus)
        inboxes = [Inbox() for _ in MATCHES]
        for (sub_expr, _key, _d), inbox in zip(MATCHES, inboxes, strict=True):
            zbus.subscribe(sub_expr, inbox.handler)
        for _sub, key, _d in MATCHES:
            zbus.publish_bytes(key, key.encode())
        time.sleep(0.5)
        memory = MemoryBus()
        for (sub_expr, key, delivered), inbox in zip(MATCHES, inboxes, strict=True):
            on_zenoh = key.encode() in [p for _k, p in inbox.drain()]
            assert on_zenoh == delivered == bool(received(memory, sub_expr, key)), sub_expr


def test_publish_sends_the_codec_bytes_synchronously_in_subscription_order() -> None:
    bus = MemoryBus()
    order: list[str] = []
    bus.subscribe(KEYS.poses(), lambda k, p: order.append(f"first {k}"))
    bus.subscribe(KEYS.everything(), lambda k, p: order.append(f"second {decode(p)}"))
    pose = Pose("agent1", 1.0, 0.5, 2.3, 0.1)
    bus.publish(KEYS.pose("agent1"), pose)
    assert order == ["first f/pose/agent1", f"second {pose}"]  # delivered before publish returns


def test_handler_errors_are_logged_and_do_not_stop_delivery(caplog) -> None:
    bus = MemoryBus()
    got = Inbox()

    def broken(_key: str, _payload: bytes) -> None:
        raise RuntimeError("handler bug")

    bus.subscribe(KEYS.clock(), broken)
    bus.subscribe(KEYS.clock(), got.handler)
    bus.publish(KEYS.clock(), Clock(0.0, 0, 0.1))
    assert len(got) == 1
    assert "handler bug" in caplog.text


def test_undeclare_close_and_bad_keys() -> None:
    bus = MemoryBus()
    inbox = Inbox()
    decl = bus.subscribe(KEYS.clock(), inbox.handler)
    assert isinstance(bus, Bus) and isinstance(decl, Subscription) and decl.active
    decl.undeclare()
    decl.undeclare()  # idempotent
    assert not decl.active
    bus.publish_bytes(KEYS.clock(), b"late")
    assert len(inbox) == 0
    for bad in ("f//clock", "f/clock/", "f/*x", "f/a#b", ""):
        with pytest.raises(ValueError, match="bad key expression"):
            bus.subscribe(bad, inbox.handler)
        with pytest.raises(ValueError, match="bad key expression"):
            bus.publish_bytes(bad, b"")
    with bus:
        pass
    bus.close()  # idempotent
    assert bus.closed
    with pytest.raises(RuntimeError, match="closed"):
        bus.publish_bytes(KEYS.clock(), b"")
    with pytest.raises(RuntimeError, match="closed"):
        bus.subscribe(KEYS.clock(), inbox.handler)


def test_sessions_share_the_network_and_closing_one_withdraws_its_subscriptions() -> None:
    sim = MemoryBus()
    agent = sim.peer()
    inbox = Inbox()
    agent.subscribe(KEYS.clock(), inbox.handler)
    sim.publish(KEYS.clock(), Clock(0.0, 0, 0.1))
    assert len(inbox.drain()) == 1
    agent.close()
    sim.publish(KEYS.clock(), Clock(0.1, 1, 0.1))
    assert len(inbox) == 0
    assert MemoryBus().network is not sim.network  # a bus of its own has a network of its own


def test_liveliness_history_appearance_and_departure() -> None:
    watcher_bus = MemoryBus()
    agent1 = watcher_bus.peer()
    agent1.declare_token(KEYS.alive_agent(1))
    seen: list[tuple[str, bool]] = []
    late: list[tuple[str, bool]] = []
    watcher_bus.watch_liveliness(KEYS.alive_agents(), lambda k, a: seen.append((k, a)))
    watcher_bus.watch_liveliness(
        KEYS.alive_agents(), lambda k, a: late.append((k, a)), history=False
    )
    assert seen == [(KEYS.alive_agent(1), True)]  # history: the token that was there
    assert late == []

    agent2 = watcher_bus.peer()
    token = agent2.declare_token(KEYS.alive_agent(2))
    watcher_bus.declare_token(KEYS.alive_gateway())  # not an agent token: not reported
    assert seen[1:] == late == [(KEYS.alive_agent(2), True)]
    token.undeclare()
    token.undeclare()
    assert seen[-1] == late[-1] == (KEYS.alive_agent(2), False)

    agent1.close()  # a session that goes takes its tokens with it, as a killed process does
    assert seen[-1] == (KEYS.alive_agent(1), False)
    assert watcher_bus.network.tokens(KEYS.alive_agents()) == []


def test_a_token_held_by_two_sessions_goes_when_the_last_one_does() -> None:
    a = MemoryBus()
    b = a.peer()
    seen: list[tuple[str, bool]] = []
    a.watch_liveliness(KEYS.alive_gateway(), lambda k, alive: seen.append((k, alive)))
    a.declare_token(KEYS.alive_gateway())
    b.declare_token(KEYS.alive_gateway())
    assert seen == [(KEYS.alive_gateway(), True)]
    b.close()
    assert seen == [(KEYS.alive_gateway(), True)]
    a.close()  # its watch is undeclared with it: nobody is left to hear the token go
    assert a.network.tokens(KEYS.alive_gateway()) == []


def test_memory_queries_reach_matching_queryables_and_their_answers() -> None:
    net = MemoryBus()
    a, b = net.peer(), net.peer()
    a.declare_queryable(KEYS.ledger(1), lambda: b"one")
    quiet = b.declare_queryable(KEYS.ledger(2), lambda: None)  # no reply
    got = Inbox()
    net.query(KEYS.ledgers(), got.handler)
    assert got.drain() == [("f/agent/1/ledger", b"one")]
    net.query(KEYS.ledger(3), got.handler)  # nobody serves it: no reply
    assert got.drain() == []
    quiet.undeclare()
    a.close()
    net.query(KEYS.ledgers(), got.handler)
    assert got.drain() == []


@pytest.mark.network
@pytest.mark.timeout(30)
def test_zenoh_queries_get_the_replies_of_another_session(caplog) -> None:
    """A queryable in one real session answers a query of another over loopback, replying on
    its own concrete key; an answer of None or one that fails gives no reply."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    with (
        ZenohBus(TransportOptions(listen=(ep,), multicast_scouting=False)) as a,
        ZenohBus(TransportOptions(connect=(ep,), multicast_scouting=False)) as b,
    ):
        assert b.wait_for_peers(1, timeout=10)

        def broken() -> bytes:
            raise RuntimeError("answer bug")

        a.declare_queryable(KEYS.ledger(1), lambda: b"one")
        a.declare_queryable(KEYS.ledger(2), lambda: None)
        a.declare_queryable(KEYS.ledger(3), broken)
        got = Inbox()
        deadline = time.monotonic() + 10
        while not got and time.monotonic() < deadline:  # until the declarations arrive
            b.query(KEYS.ledgers(), got.handler, timeout=1.0)
            got.wait(0.5)
        time.sleep(0.3)
        assert set(got.drain()) == {("f/agent/1/ledger", b"one")}
        assert "answer bug" in caplog.text
