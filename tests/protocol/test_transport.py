"""The Zenoh transport of stlfleet: config builder, inbox, and real sessions on loopback.

Network tests open real Zenoh sessions bound to 127.0.0.1 only, with multicast scouting off and
explicit ``tcp/127.0.0.1:<free port>`` endpoints; each uses its own fleet prefix.
"""

from __future__ import annotations

import json
import os
import queue
import signal
import socket
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from stlfleet.protocol.codec import decode
from stlfleet.protocol.keys import Keys
from stlfleet.protocol.messages import Clock, Pose
from stlfleet.protocol.transport import (
    DEFAULT_LEASE_MS,
    KEEP_ALIVES_PER_LEASE,
    Inbox,
    TransportOptions,
    ZenohBus,
    validate_endpoint,
    zenoh_config,
)
from tests.support import PythonChild

REPO = Path(__file__).resolve().parents[2]
LOOPBACK_ANY_PORT = "tcp/127.0.0.1:0"


def free_endpoint() -> str:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def loopback(*, listen: str = LOOPBACK_ANY_PORT, connect: str | None = None) -> TransportOptions:
    return TransportOptions(
        listen=(listen,),
        connect=(connect,) if connect else (),
        multicast_scouting=False,
    )


def fresh_keys() -> Keys:
    return Keys(f"test-{uuid.uuid4().hex[:12]}")


def poll(predicate: Callable[[], bool], timeout: float, interval: float = 0.01) -> bool:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() >= deadline:
            return False
        time.sleep(interval)
    return True


def publish_until_received(
    bus: ZenohBus, key: str, msg: object, inbox: Inbox, timeout: float = 5.0
) -> list[tuple[str, bytes]]:
    """Publish every 50 ms until the inbox gets something: declarations propagate async."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        bus.publish(key, msg)
        if inbox.wait(0.05):
            return inbox.drain()
    pytest.fail(f"nothing received on {key} within {timeout} s")


# --------------------------------------------------------------------------------------------
# config builder (no session opened)


def test_config_carries_lease_keep_alive_mode_and_scouting() -> None:
    config = zenoh_config(
        connect=["tcp/127.0.0.1:7447"], listen=["tcp/127.0.0.1:7448"], multicast_scouting=False
    )
    assert json.loads(config.get_json("transport/link/tx/lease")) == DEFAULT_LEASE_MS == 2000
    assert json.loads(config.get_json("transport/link/tx/keep_alive")) == KEEP_ALIVES_PER_LEASE
    assert json.loads(config.get_json("mode")) == "peer"
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False
    assert json.loads(config.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(config.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7448"]


def test_config_lease_and_mode_overrides() -> None:
    config = zenoh_config(lease_ms=500, mode="client")
    assert json.loads(config.get_json("transport/link/tx/lease")) == 500
    assert json.loads(config.get_json("mode")) == "client"
    assert json.loads(config.get_json("scouting/multicast/enabled")) is True


def test_config_file_first_then_overrides(tmp_path: Path) -> None:
    path = tmp_path / "zenoh.json5"
    path.write_text(
        "{ connect: { endpoints: ['tcp/127.0.0.1:7000'] },"
        "  transport: { link: { tx: { lease: 9000 } } } }"
    )
    config = zenoh_config(config_file=str(path), lease_ms=3000)
    assert json.loads(config.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7000"]
    assert json.loads(config.get_json("transport/link/tx/lease")) == 3000
    config = zenoh_config(config_file=str(path), connect=["tcp/127.0.0.1:7001"])
    assert json.loads(config.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7001"]


@pytest.mark.parametrize(
    "endpoint",
    [
        "tcp/127.0.0.1:7447",
        "udp/127.0.0.1:7447",
        "tls/localhost:7447",
        "quic/robot-3.lab.example:7447",
        "tcp/[::1]:7447",
        "tcp/[fe80::1%lo]:7447",
        "tcp/127.0.0.1:0",
        "tcp/127.0.0.1:7447#iface=lo",
    ],
)
def test_good_endpoints_accepted(endpoint: str) -> None:
    assert validate_endpoint(endpoint) == endpoint
    zenoh_config(connect=[endpoint])


@pytest.mark.parametrize(
    "endpoint",
    [
        "",
        "127.0.0.1:7447",
        "tcp/127.0.0.1",
        "tcp/:7447",
        "tcp//127.0.0.1:7447",
        "http/127.0.0.1:80",
        "ws/127.0.0.1:80",
        "TCP/127.0.0.1:7447",
        "tcp/127.0.0.1:70000",
        "tcp/127.0.0.1:-1",
        "tcp/127.0.0.1:7447 ",
        "tcp/127.0.0.1:port",
        "tcp/::1:7447",
        "tcp/host name:7447",
        "tcp/-host:7447",
    ],
)
def test_bad_endpoints_rejected(endpoint: str) -> None:
    with pytest.raises(ValueError, match="endpoint"):
        zenoh_config(connect=[endpoint])
    with pytest.raises(ValueError, match="endpoint"):
        zenoh_config(listen=[endpoint])
    with pytest.raises(ValueError, match="endpoint"):
        TransportOptions(connect=(endpoint,))


def test_single_string_instead_of_sequence_rejected() -> None:
    with pytest.raises(ValueError, match="sequence"):
        zenoh_config(connect="tcp/127.0.0.1:7447")


@pytest.mark.parametrize("lease", [0, -1, 50, 2.5, True, "2000"])
def test_bad_lease_rejected(lease: object) -> None:
    with pytest.raises(ValueError, match="lease"):
        zenoh_config(lease_ms=lease)  # type: ignore[arg-type]


def test_bad_mode_rejected() -> None:
    with pytest.raises(ValueError, match="mode"):
        zenoh_config(mode="bogus")
    with pytest.raises(ValueError, match="mode"):
        TransportOptions(mode="bogus")


def test_transport_options_are_frozen_tuples_and_build_config() -> None:
    opts = TransportOptions(connect=["tcp/127.0.0.1:7447"], lease_ms=1000)  # type: ignore[arg-type]
    assert opts.connect == ("tcp/127.0.0.1:7447",)
    assert hash(opts)
    config = opts.config()
    assert json.loads(config.get_json("transport/link/tx/lease")) == 1000
    assert json.loads(config.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]


# --------------------------------------------------------------------------------------------
# Inbox (no network)


def test_inbox_drains_in_order() -> None:
    inbox = Inbox()
    inbox.handler("a", b"1")
    inbox.handler("b", b"2")
    assert len(inbox) == 2
    assert inbox.drain() == [("a", b"1"), ("b", b"2")]
    assert inbox.drain() == []


def test_inbox_overflow_drops_oldest_and_counts() -> None:
    inbox = Inbox(maxsize=3)
    for i in range(5):
        inbox.handler("k", bytes([i]))
    assert inbox.dropped == 2
    assert inbox.drain() == [("k", b"\x02"), ("k", b"\x03"), ("k", b"\x04")]


def test_inbox_wait() -> None:
    inbox = Inbox()
    start = time.monotonic()
    assert inbox.wait(0.05) is False
    assert time.monotonic() - start >= 0.04
    threading.Timer(0.05, inbox.handler, args=("k", b"x")).start()
    assert inbox.wait(2.0) is True
    assert inbox.drain() == [("k", b"x")]


def test_inbox_rejects_zero_capacity() -> None:
    with pytest.raises(ValueError):
        Inbox(maxsize=0)


def test_inbox_holds_any_item_and_drops_the_oldest_when_full() -> None:
    box: Inbox[int] = Inbox(maxsize=3)
    for k in range(5):
        box.put(k)
    assert box.take(0.0) == [2, 3, 4]
    assert box.dropped == 2
    assert box.take(0.01) == []


def test_inbox_take_wakes_a_waiting_taker() -> None:
    box: Inbox[str] = Inbox()
    threading.Timer(0.05, box.put, args=("x",)).start()
    t0 = time.monotonic()
    assert box.take(2.0) == ["x"]
    assert time.monotonic() - t0 < 1.0


def _waiter(
    inbox: Inbox, keys: tuple[str, ...], timeout: float = 5.0
) -> tuple[threading.Thread, list]:
    out: list = []
    thread = threading.Thread(target=lambda: out.append(inbox.wait(timeout, keys=keys)))
    thread.start()
    time.sleep(0.05)  # the waiter is blocked on the inbox
    return thread, out


def test_inbox_keyed_wait_wakes_when_the_last_key_is_in() -> None:
    inbox = Inbox()
    thread, out = _waiter(inbox, ("m/1", "m/2"))
    for key in ("other", "m/1", "m/1", "other"):
        inbox.handler(key, b"x")
    thread.join(0.2)
    assert thread.is_alive(), "woke before every awaited key was in"
    inbox.handler("m/2", b"x")
    thread.join(2.0)
    assert out == [True]
    assert [k for k, _ in inbox.drain()] == ["other", "m/1", "m/1", "other", "m/2"]


def test_inbox_keyed_wait_counts_what_is_queued_and_wakes_for_presence() -> None:
    inbox = Inbox()
    inbox.handler("m/1", b"x")
    assert inbox.wait(0.0, keys=("m/1",)) is True  # already queued: no blocking
    thread, out = _waiter(inbox, ("m/1", "m/2"))
    inbox.put(("alive/agent/2", False))  # not a sample: the waiter must look at it
    thread.join(2.0)
    assert out == [True]
    inbox.drain()
    start = time.monotonic()
    assert inbox.wait(0.05, keys=("m/3",)) is False
    assert time.monotonic() - start >= 0.04
    inbox.handler("m/4", b"x")
    assert inbox.wait(0.0, keys=()) is True  # no keys: any item wakes, as without keys
    # after a keyed wait every item wakes a plain waiter again
    inbox.drain()
    threading.Timer(0.05, inbox.handler, args=("m/9", b"x")).start()
    assert inbox.wait(2.0) is True


# --------------------------------------------------------------------------------------------
# real sessions in this process


@pytest.fixture
def pair() -> Iterator[tuple[ZenohBus, ZenohBus, Keys]]:
    endpoint = free_endpoint()
    with ZenohBus(loopback(listen=endpoint)) as a, ZenohBus(loopback(connect=endpoint)) as b:
        assert b.wait_for_peers(1, timeout=5.0), "sessions did not connect on loopback"
        yield a, b, fresh_keys()


@pytest.mark.network
@pytest.mark.timeout(20)
def test_two_sessions_exchange_a_message(pair: tuple[ZenohBus, ZenohBus, Keys]) -> None:
    a, b, keys = pair
    inbox = Inbox()
    a.subscribe(keys.poses(), inbox.handler)
    msg = Pose(body="agent1", t=1.0, x=0.5, y=2.3, theta=0.1)
    items = publish_until_received(b, keys.pose("agent1"), msg, inbox)
    key, payload = items[0]
    assert key == keys.pose("agent1")
    assert decode(payload, expected=Pose) == msg
    assert len(b._publishers) == 1  # one publisher declared, reused for every put

    back = Inbox()
    b.subscribe(keys.clock(), back.handler)
    items = publish_until_received(a, keys.clock(), Clock(t=0.1, step=1, dt=0.1), back)
    assert decode(items[0][1]) == Clock(t=0.1, step=1, dt=0.1)


@pytest.mark.network
@pytest.mark.timeout(20)
def test_publish_bytes_and_handler_errors_do_not_stop_delivery(
    pair: tuple[ZenohBus, ZenohBus, Keys],
) -> None:
    a, b, keys = pair
    got: queue.Queue[bytes] = queue.Queue()
    calls = 0

    def handler(_key: str, payload: bytes) -> None:
        nonlocal calls
        calls += 1
        if calls == 1:
            raise RuntimeError("handler bug")
        got.put(payload)

    a.subscribe(keys.everything(), handler)
    deadline = time.monotonic() + 5.0
    while got.empty() and time.monotonic() < deadline:
        b.publish_bytes(keys.clock(), b"raw bytes")
        time.sleep(0.05)
    assert got.get(timeout=1.0) == b"raw bytes"


@pytest.mark.network
@pytest.mark.timeout(20)
def test_undeclared_subscription_receives_nothing(pair: tuple[ZenohBus, ZenohBus, Keys]) -> None:
    a, b, keys = pair
    inbox = Inbox()
    sub = a.subscribe(keys.clock(), inbox.handler)
    publish_until_received(b, keys.clock(), Clock(t=0.0, step=0, dt=0.1), inbox)
    sub.undeclare()
    sub.undeclare()  # idempotent
    assert not sub.active
    time.sleep(0.1)
    inbox.drain()
    for _ in range(5):
        b.publish(keys.clock(), Clock(t=0.0, step=0, dt=0.1))
    assert inbox.wait(0.3) is False


@pytest.mark.network
@pytest.mark.timeout(20)
def test_liveliness_history_undeclare_and_close(pair: tuple[ZenohBus, ZenohBus, Keys]) -> None:
    a, b, keys = pair
    events: queue.Queue[tuple[str, bool]] = queue.Queue()
    token = b.declare_token(keys.alive_agent(1))
    time.sleep(0.2)  # token exists before anyone watches
    a.watch_liveliness(keys.alive_agents(), lambda k, alive: events.put((k, alive)))
    assert events.get(timeout=3.0) == (keys.alive_agent(1), True)  # history
    token.undeclare()
    assert events.get(timeout=3.0) == (keys.alive_agent(1), False)
    b.declare_token(keys.alive_agent(2))
    assert events.get(timeout=3.0) == (keys.alive_agent(2), True)
    b.close()  # closing the bus withdraws its tokens
    assert events.get(timeout=3.0) == (keys.alive_agent(2), False)


@pytest.mark.network
@pytest.mark.timeout(20)
def test_liveliness_without_history_skips_existing_tokens(
    pair: tuple[ZenohBus, ZenohBus, Keys],
) -> None:
    a, b, keys = pair
    events: queue.Queue[tuple[str, bool]] = queue.Queue()
    b.declare_token(keys.alive_agent(1))
    time.sleep(0.2)
    a.watch_liveliness(keys.alive_agents(), lambda k, alive: events.put((k, alive)), history=False)
    time.sleep(0.3)
    assert events.empty()
    b.declare_token(keys.alive_agent(3))
    assert events.get(timeout=3.0) == (keys.alive_agent(3), True)


@pytest.mark.network
@pytest.mark.timeout(20)
def test_close_is_idempotent_and_final() -> None:
    bus = ZenohBus(loopback())
    token = bus.declare_token(fresh_keys().alive_agent(1))
    bus.close()
    bus.close()
    assert bus.closed
    assert not token.active
    with pytest.raises(RuntimeError, match="closed"):
        bus.publish_bytes(fresh_keys().clock(), b"x")
    with pytest.raises(RuntimeError, match="closed"):
        bus.subscribe(fresh_keys().clock(), lambda _k, _p: None)
    with pytest.raises(RuntimeError, match="closed"):
        bus.declare_token(fresh_keys().alive_agent(1))


# --------------------------------------------------------------------------------------------
# other OS processes

SUBSCRIBER_CHILD = """
import sys
from stlfleet.protocol import codec
from stlfleet.protocol.transport import Inbox, TransportOptions, ZenohBus
endpoint, key = sys.argv[1], sys.argv[2]
opts = TransportOptions(connect=(endpoint,), listen=("tcp/127.0.0.1:0",), multicast_scouting=False)
with ZenohBus(opts) as bus:
    inbox = Inbox()
    bus.subscribe(key, inbox.handler)
    print("READY", flush=True)
    if not inbox.wait(8.0):
        print("TIMEOUT", flush=True)
        sys.exit(1)
    got_key, payload = inbox.drain()[0]
    print("GOT", got_key, repr(codec.decode(payload)), flush=True)
"""

TOKEN_CHILD = """
import sys, time
from stlfleet.protocol.transport import TransportOptions, ZenohBus
endpoint, key = sys.argv[1], sys.argv[2]
opts = TransportOptions(connect=(endpoint,), listen=("tcp/127.0.0.1:0",), multicast_scouting=False)
with ZenohBus(opts) as bus:
    if not bus.wait_for_peers(1, timeout=5.0):
        print("NOPEER", flush=True)
        sys.exit(1)
    bus.declare_token(key)
    print("READY", flush=True)
    time.sleep(30)
"""


Child = PythonChild


@pytest.mark.network
@pytest.mark.timeout(30)
def test_subscriber_in_another_process_receives(spawn: Callable[..., Child]) -> None:
    keys = fresh_keys()
    endpoint = free_endpoint()
    msg = Clock(t=4.5, step=45, dt=0.1)
    with ZenohBus(loopback(listen=endpoint)) as bus:
        child = spawn(SUBSCRIBER_CHILD, endpoint, keys.everything())
        child.expect("READY", timeout=10.0)
        assert bus.wait_for_peers(1, timeout=5.0)
        done = threading.Event()
        result: list[str] = []

        def wait_for_got() -> None:
            result.append(child.expect("GOT", timeout=8.0))
            done.set()

        waiter = threading.Thread(target=wait_for_got, daemon=True)
        waiter.start()
        deadline = time.monotonic() + 8.0
        while not done.is_set() and time.monotonic() < deadline:
            bus.publish(keys.clock(), msg)
            done.wait(0.05)
        waiter.join(timeout=1.0)
        assert result, f"child output: {child.lines}"
        assert result[0] == f"GOT {keys.clock()} {msg!r}"
        assert child.proc.wait(timeout=5.0) == 0


def _watch_token_of_child(
    spawn: Callable[..., Child],
) -> tuple[Child, str, queue.Queue[tuple[str, bool, float]], ZenohBus]:
    keys = fresh_keys()
    endpoint = free_endpoint()
    bus = ZenohBus(loopback(listen=endpoint))
    events: queue.Queue[tuple[str, bool, float]] = queue.Queue()
    bus.watch_liveliness(
        keys.alive_agents(), lambda k, alive: events.put((k, alive, time.monotonic()))
    )
    key = keys.alive_agent(7)
    child = spawn(TOKEN_CHILD, endpoint, key)
    child.expect("READY", timeout=10.0)
    k, alive, _ = events.get(timeout=5.0)
    assert (k, alive) == (key, True)
    return child, key, events, bus


@pytest.mark.network
@pytest.mark.timeout(30)
def test_sigkilled_process_token_gone_within_2s(
    spawn: Callable[..., Child], record_property: Callable[[str, object], None]
) -> None:
    child, key, events, bus = _watch_token_of_child(spawn)
    with bus:
        killed_at = time.monotonic()
        os.kill(child.proc.pid, signal.SIGKILL)
        k, alive, seen_at = events.get(timeout=5.0)
        detection = seen_at - killed_at
        record_property("sigkill_detection_s", round(detection, 4))
        print(f"SIGKILL liveliness detection: {detection * 1000:.1f} ms")
        assert (k, alive) == (key, False)
        assert detection < 2.0


@pytest.mark.network
@pytest.mark.timeout(30)
def test_frozen_process_token_gone_after_the_lease(
    spawn: Callable[..., Child], record_property: Callable[[str, object], None]
) -> None:
    """SIGSTOP keeps the socket open: only the 2 s lease can notice the silent peer."""
    child, key, events, bus = _watch_token_of_child(spawn)
    with bus:
        stopped_at = time.monotonic()
        os.kill(child.proc.pid, signal.SIGSTOP)
        try:
            k, alive, seen_at = events.get(timeout=6.0)
        finally:
            os.kill(child.proc.pid, signal.SIGKILL)
        detection = seen_at - stopped_at
        record_property("sigstop_detection_s", round(detection, 4))
        print(f"SIGSTOP (lease {DEFAULT_LEASE_MS} ms) liveliness detection: {detection:.3f} s")
        assert (k, alive) == (key, False)
        assert 1.0 < detection < DEFAULT_LEASE_MS / 1000 + 1.0
