"""CPU that one received message costs an agent process: Zenoh on loopback, real processes.

An agent of an N-robot fleet receives, every step, the M-value and the plan of each of its
N − 1 neighbours. They come from N − 1 processes, so they arrive one by one, spread over the
step; the poses come from the one gateway in a burst. This benchmark puts the agent's receive
path (``ZenohBus.subscribe`` → ``Inbox`` → :func:`protocol.routing.accept` on the main thread,
which waits on the inbox as ``agents.driver`` does) in this process, and a publisher in a child
process that sends M messages every 100 ms, either in one burst or one every ``--gap`` ms.

The receiver's CPU time (``time.process_time``: all its threads, Zenoh's included) per 100 ms
period is measured for M = 1 and M = ``--messages`` of each kind, in one run; the CPU of one
message is the difference divided by M − 1. Spread messages are received twice: with a main
thread woken for each message (``Inbox.wait()``), and woken once all M of a period are in
(``Inbox.wait(keys=...)``, as an agent waits for its neighbours' M-values). Prints a table and
writes JSON.

    python benchmarks/message_cost.py [--messages 15] [--gap 2] [--seconds 8]
        [--json benchmarks/results/message_cost.json]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

from record import write_json  # benchmarks/record.py
from rich.console import Console
from rich.table import Table

from stlfleet.launcher.run import free_port
from stlfleet.protocol.codec import DropCounter, encode
from stlfleet.protocol.keys import Keys
from stlfleet.protocol.messages import MValue
from stlfleet.protocol.routing import accept
from stlfleet.protocol.transport import Inbox, TransportOptions, ZenohBus

ROOT = Path(__file__).resolve().parents[1]
KEYS = Keys("message-cost")
PERIOD = 0.1  # s: one fleet step at 10 Hz


def publish(port: int, messages: int, gap_s: float, seconds: float) -> None:
    """The child: ``messages`` M-values of distinct agents every period, ``gap_s`` apart."""
    with ZenohBus(
        TransportOptions(listen=(f"tcp/127.0.0.1:{port}",), multicast_scouting=False)
    ) as bus:
        bus.wait_for_peers(1, timeout=10.0)
        time.sleep(1.0)  # the receiver's subscription reaches this side
        payloads = [
            (KEYS.mvalue(j), encode(MValue(j, 1, 0.1, 0.5, 1.0, 2.0)))
            for j in range(1, messages + 1)
        ]
        start = time.monotonic()
        k = 0
        while time.monotonic() - start < seconds:
            for key, data in payloads:
                bus.publish_bytes(key, data)
                if gap_s > 0:
                    time.sleep(gap_s)
            k += 1
            time.sleep(max(0.0, start + k * PERIOD - time.monotonic()))


def receive(messages: int, gap_ms: float, seconds: float, keyed: bool = False) -> dict[str, float]:
    """Start a publisher child and receive from it for ``seconds`` after a 2 s settle; ``keyed``:
    the main thread waits for the keys of all ``messages`` senders, not for any message."""
    port = free_port()
    child = subprocess.Popen(
        [
            sys.executable,
            __file__,
            "--child",
            str(port),
            str(messages),
            str(gap_ms / 1e3),
            str(seconds + 4.0),
        ],
        cwd=ROOT,
    )
    inbox: Inbox[tuple[str, bytes]] = Inbox()
    drops = DropCounter()
    got = 0
    try:
        with ZenohBus(
            TransportOptions(connect=(f"tcp/127.0.0.1:{port}",), multicast_scouting=False)
        ) as bus:
            bus.subscribe(KEYS.mvalues(), inbox.handler)
            time.sleep(3.0)
            inbox.drain()
            keys = [KEYS.mvalue(j) for j in range(1, messages + 1)] if keyed else None
            cpu0, wall0 = time.process_time(), time.monotonic()
            while time.monotonic() - wall0 < seconds:
                inbox.wait(0.25, keys=keys)
                for key, payload in inbox.drain():
                    if accept(KEYS, key, payload, drops) is not None:
                        got += 1
            cpu = time.process_time() - cpu0
            wall = time.monotonic() - wall0
    finally:
        child.wait(timeout=seconds + 20.0)
    periods = wall / PERIOD
    return {
        "messages": messages,
        "gap_ms": gap_ms,
        "keyed": keyed,
        "received": got,
        "expected": round(periods * messages),
        "cpu_ms_per_period": cpu * 1e3 / periods,
        "dropped": drops.total,
    }


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        port, messages, gap_s, seconds = sys.argv[2:6]
        publish(int(port), int(messages), float(gap_s), float(seconds))
        return
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--messages", type=int, default=15, help="messages per 100 ms period")
    ap.add_argument("--gap", type=float, default=2.0, help="ms between spread messages")
    ap.add_argument("--seconds", type=float, default=8.0, help="measured time per case")
    ap.add_argument(
        "--json", type=Path, default=ROOT / "benchmarks" / "results" / "message_cost.json"
    )
    args = ap.parse_args()
    if args.messages < 2:
        ap.error("--messages must be at least 2")
    cases = {}
    for kind, gap, keyed in (
        ("burst", 0.0, False),
        ("spread", args.gap, False),
        ("spread_keyed", args.gap, True),
    ):
        one = receive(1, gap, args.seconds, keyed)
        many = receive(args.messages, gap, args.seconds, keyed)
        per_us = (many["cpu_ms_per_period"] - one["cpu_ms_per_period"]) * 1e3 / (args.messages - 1)
        cases[kind] = {"one": one, "many": many, "cpu_us_per_message": per_us}
    table = Table(title=f"Receiver CPU, {args.messages} messages per 100 ms vs 1 (loopback)")
    for col in (
        "arrival",
        "ms / period (1)",
        f"ms / period ({args.messages})",
        "µs / message",
        "received",
    ):
        table.add_column(col, justify="right")
    for kind, c in cases.items():
        gap = {
            "burst": "one burst",
            "spread": f"spread ({args.gap:g} ms apart), a wake-up each",
            "spread_keyed": f"spread ({args.gap:g} ms apart), one wake-up for all",
        }[kind]
        table.add_row(
            gap,
            f"{c['one']['cpu_ms_per_period']:.2f}",
            f"{c['many']['cpu_ms_per_period']:.2f}",
            f"{c['cpu_us_per_message']:.0f}",
            f"{c['many']['received']}/{c['many']['expected']}",
        )
    Console().print(table)
    ratio = cases["spread"]["cpu_us_per_message"] / max(cases["burst"]["cpu_us_per_message"], 1e-9)
    keyed = cases["spread_keyed"]["cpu_us_per_message"] / max(
        cases["spread"]["cpu_us_per_message"], 1e-9
    )
    print(f"a spread message costs {ratio:.1f}× a message of a burst")
    print(f"waking once for all of them costs {keyed:.2f}× waking for each")
    doc = {
        "messages": args.messages,
        "gap_ms": args.gap,
        "seconds": args.seconds,
        "cases": cases,
        "spread_over_burst": ratio,
        "keyed_over_spread": keyed,
    }
    write_json(args.json, doc)


if __name__ == "__main__":
    main()
