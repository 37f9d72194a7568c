"""The delaying relay of the delay fault test, on loopback: every byte arrives, in order, both
ways, and none sooner than the delay less the jitter."""

from __future__ import annotations

import socket
import struct
import threading
import time

import pytest

from tests.faults.relay import Relay

RECORD = struct.Struct("<Id")  # sequence number, monotonic send time


def echo_server() -> tuple[socket.socket, threading.Thread]:
    srv = socket.create_server(("127.0.0.1", 0))

    def serve() -> None:
        conn, _ = srv.accept()
        with conn:
            while data := conn.recv(4096):
                conn.sendall(data)

    t = threading.Thread(target=serve, daemon=True)
    t.start()
    return srv, t


def test_the_relay_delays_both_ways_and_keeps_the_byte_order() -> None:
    srv, _ = echo_server()
    relay = Relay(("127.0.0.1", 0), srv.getsockname(), delay=0.08, jitter=0.04, seed=1).start()
    n = 60
    try:
        with socket.create_connection(("127.0.0.1", relay.port), timeout=10) as c:

            def send() -> None:
                for i in range(n):
                    c.sendall(RECORD.pack(i, time.monotonic()))
                    time.sleep(0.003)

            threading.Thread(target=send, daemon=True).start()
            buf, rtts = b"", []
            while len(rtts) < n:
                data = c.recv(4096)
                assert data, "the relay closed the connection"
                now, buf = time.monotonic(), buf + data
                while len(buf) >= RECORD.size:
                    seq, sent = RECORD.unpack_from(buf)
                    buf = buf[RECORD.size :]
                    assert seq == len(rtts), "a record arrived out of order"
                    rtts.append(now - sent)
    finally:
        relay.stop()
        srv.close()
    # out and back through the relay: at least 2 × (delay − jitter) each
    assert min(rtts) >= 2 * (0.08 - 0.04) - 1e-3, min(rtts)
    assert relay.connections == 1 and relay.forwarded == 2 * n * RECORD.size


def test_jitter_larger_than_the_delay_is_refused() -> None:
    with pytest.raises(ValueError, match="jitter <= delay"):
        Relay(("127.0.0.1", 0), ("127.0.0.1", 9), delay=0.01, jitter=0.02)
