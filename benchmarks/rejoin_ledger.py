"""What taking back human tasks after a restart costs: the ledger a witness serves, its query over
real Zenoh sessions on loopback, and the restarted node re-applying it.

For each count of accepted commands (``--commands``): a vineyard agent 1 takes in that many
named commands ("agent 1 and 2 go to shelf k later", acked by agents 1–3), then its ledger is
encoded (bytes, ms), served on ``<fleet>/agent/1/ledger`` by one session and asked ``--rounds``
times by another (query → reply, ms), and a fresh agent 2 re-applies it at its next step (ms).

    python benchmarks/rejoin_ledger.py [--commands 2 20 200] [--rounds 200]
"""

from __future__ import annotations

import argparse
import queue
import socket
import time
from pathlib import Path

from record import write_json  # benchmarks/record.py

from stlfleet.agents.node import AgentNode
from stlfleet.planner.evaluation import percentiles
from stlfleet.planner.scenario import load_scenario
from stlfleet.protocol.codec import decode, encode
from stlfleet.protocol.keys import Keys
from stlfleet.protocol.messages import Ack, CommandLedger, HumanCommand
from stlfleet.protocol.transport import TransportOptions, ZenohBus

ROOT = Path(__file__).resolve().parents[1]
KEYS = Keys("bench")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def witness(sc, n: int) -> AgentNode:
    node = AgentNode(sc, 1)
    for j in sc.agent_ids:
        node.set_live(j, True, 0.0)
    for k in range(n):
        cid = f"c{k}"
        shelf = 1 + k % 12
        node.receive(HumanCommand(cid, 1.0, f"agent 1 and 2 go to shelf {shelf} later"))
        node.begin_step(10, 1.0)
        for j in (2, 3):
            node.receive(Ack(j, cid, True, took=j == 2))
    return node


def query_round_trips(data: bytes, rounds: int) -> list[float]:
    ep = f"tcp/127.0.0.1:{free_port()}"
    with (
        ZenohBus(TransportOptions(listen=(ep,), multicast_scouting=False)) as server,
        ZenohBus(TransportOptions(connect=(ep,), multicast_scouting=False)) as asker,
    ):
        if not asker.wait_for_peers(1, timeout=10):
            raise RuntimeError("no link within 10 s")
        server.declare_queryable(KEYS.ledger(1), lambda: data)
        got: queue.Queue[float] = queue.Queue()
        time.sleep(0.3)
        out = []
        for _ in range(rounds):
            t0 = time.perf_counter()
            asker.query(KEYS.ledger(1), lambda _k, _p: got.put(time.perf_counter()), timeout=2.0)
            out.append((got.get(timeout=5) - t0) * 1e3)
        return out


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--commands", type=int, nargs="+", default=[2, 20, 200])
    ap.add_argument("--rounds", type=int, default=200)
    ap.add_argument(
        "--out", type=Path, default=ROOT / "benchmarks" / "results" / "rejoin_ledger.json"
    )
    args = ap.parse_args()
    sc = load_scenario(ROOT / "scenarios" / "vineyard.toml")
    results = {}
    for n in args.commands:
        node = witness(sc, n)
        t0 = time.perf_counter()
        data = encode(node.ledger(2.0))
        encode_ms = (time.perf_counter() - t0) * 1e3
        rtt = query_round_trips(data, args.rounds)
        fresh = AgentNode(sc, 2)
        t0 = time.perf_counter()
        fresh.receive(decode(data, CommandLedger))
        fresh._recover(2.0)
        recover_ms = (time.perf_counter() - t0) * 1e3
        back = sum(1 for k in fresh.planner.tasks.soft if k.uid.startswith("c"))
        results[str(n)] = {
            "bytes": len(data),
            "encode_ms": encode_ms,
            "query_ms": percentiles(rtt),
            "recover_ms": recover_ms,
            "tasks_back": back,
        }
        r = results[str(n)]
        print(
            f"{n} commands: ledger {len(data)} B, encoded in {encode_ms:.2f} ms; query round "
            f"trip p50 {r['query_ms']['p50']:.3f} ms, p99 {r['query_ms']['p99']:.3f} ms; "
            f"re-applied in {recover_ms:.1f} ms ({back} tasks back)"
        )
    write_json(args.out, results)


if __name__ == "__main__":
    main()
