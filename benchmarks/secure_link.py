"""What the secure profile costs on loopback: link set-up and round-trip time, TCP vs TLS.

For each transport, ``--opens`` times: open a listening session, then a dialing one, and time
until the dialer sees its peer (TCP handshake + Zenoh open; with TLS also the mutual TLS
handshake and the access-control set-up). Then ``--rounds`` ping-pongs of a ``--size`` byte
payload between two sessions: agent 1 publishes its plan, the sim answers on the clock (keys
the access rules allow those roles), so under TLS every message also passes the rules.

    python benchmarks/secure_link.py [--opens 10] [--rounds 500] [--size 2048]
"""

from __future__ import annotations

import argparse
import queue
import socket
import tempfile
import threading
import time
from pathlib import Path

from record import write_json  # benchmarks/record.py

from stlfleet.planner.evaluation import percentiles
from stlfleet.protocol.certs import write_fleet_certs
from stlfleet.protocol.security import SecureProfile
from stlfleet.protocol.transport import TransportOptions, ZenohBus

ROOT = Path(__file__).resolve().parents[1]
FLEET = "bench"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def options(proto: str, certs: Path, role: str, *, listen: str = "", connect: str = ""):
    secure = SecureProfile.load(certs, role, FLEET) if proto == "tls" else None
    return TransportOptions(
        listen=(listen,) if listen else (),
        connect=(connect,) if connect else (),
        multicast_scouting=False,
        secure=secure,
    )


def pair(proto: str, certs: Path) -> tuple[ZenohBus, ZenohBus, float, float]:
    """(sim listening, agent 1 dialing, open time of the listener, time to link) in ms."""
    ep = f"{proto}/127.0.0.1:{free_port()}"
    t0 = time.perf_counter()
    sim = ZenohBus(options(proto, certs, "sim", listen=ep))
    t1 = time.perf_counter()
    agent = ZenohBus(options(proto, certs, "agent1", connect=ep))
    if not agent.wait_for_peers(1, timeout=10):
        raise RuntimeError(f"{proto}: no link within 10 s")
    t2 = time.perf_counter()
    return sim, agent, (t1 - t0) * 1e3, (t2 - t1) * 1e3


def round_trips(sim: ZenohBus, agent: ZenohBus, rounds: int, size: int) -> list[float]:
    pings: queue.Queue[bytes] = queue.Queue()
    pongs: queue.Queue[float] = queue.Queue()
    sim.subscribe(f"{FLEET}/agent/1/plan", lambda _k, b: pings.put(b))
    agent.subscribe(f"{FLEET}/clock", lambda _k, _b: pongs.put(time.perf_counter()))
    stop = threading.Event()

    def answer() -> None:
        while not stop.is_set():
            try:
                sim.publish_bytes(f"{FLEET}/clock", pings.get(timeout=0.1))
            except queue.Empty:
                continue

    th = threading.Thread(target=answer, daemon=True)
    th.start()
    time.sleep(0.3)
    payload = bytes(size)
    rtts = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        agent.publish_bytes(f"{FLEET}/agent/1/plan", payload)
        rtts.append((pongs.get(timeout=5) - t0) * 1e3)
    stop.set()
    th.join()
    return rtts


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--opens", type=int, default=10)
    ap.add_argument("--rounds", type=int, default=500)
    ap.add_argument("--size", type=int, default=2048)
    ap.add_argument(
        "--out", type=Path, default=ROOT / "benchmarks" / "results" / "secure_link.json"
    )
    args = ap.parse_args()
    results: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as tmp:
        certs = Path(tmp) / "certs"
        t0 = time.perf_counter()
        write_fleet_certs(certs, "bench", [1])
        certs_ms = (time.perf_counter() - t0) * 1e3
        for proto in ("tcp", "tls"):
            opens, links = [], []
            for _ in range(args.opens):
                sim, agent, o, link = pair(proto, certs)
                opens.append(o)
                links.append(link)
                agent.close()
                sim.close()
            sim, agent, _, _ = pair(proto, certs)
            rtt = round_trips(sim, agent, args.rounds, args.size)
            agent.close()
            sim.close()
            results[proto] = {
                "open_listener_ms": percentiles(opens),
                "link_ms": percentiles(links),
                "rtt_ms": percentiles(rtt),
            }
    for proto, r in results.items():
        print(
            f"{proto}: open {r['open_listener_ms']['p50']:.1f} ms, link {r['link_ms']['p50']:.1f} "
            f"ms (p50); {args.size} B round trip p50 {r['rtt_ms']['p50']:.3f} ms, "
            f"p99 {r['rtt_ms']['p99']:.3f} ms"
        )
    print(f"certificates for a 1-agent fleet: {certs_ms:.0f} ms")
    write_json(args.out, {"size": args.size, "certs_ms": certs_ms, **results})


if __name__ == "__main__":
    main()
