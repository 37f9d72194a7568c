"""How long an agent's command takes to reach a ROS 2 robot through ``stlfleet driver``.

Starts one ``stlfleet driver --kind ros2`` process on loopback Zenoh, plays the agent (its
liveliness token, a fresh pose and a new CmdVel every ``--period`` s) and listens on the robot's
key like zenoh-bridge-ros2dds would. Latency is the time from a CmdVel's publication to the
first Twist carrying its value: the wait for the driver's next tick (at most 1/rate) plus the two
Zenoh hops. Also: the rate the Twist messages actually arrive at, and how long after the agent's
token goes the first zero arrives.

    python benchmarks/driver_latency.py [--seconds 10] [--rate 10]
"""

from __future__ import annotations

import argparse
import queue
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

from record import write_json  # benchmarks/record.py

from stlfleet.planner.evaluation import percentiles
from stlfleet.protocol.keys import Keys
from stlfleet.protocol.messages import CmdVel, Pose
from stlfleet.protocol.transport import TransportOptions, ZenohBus
from stlfleet.robot_driver.cdr import decode_twist

ROOT = Path(__file__).resolve().parents[1]
KEY = "robot1/cmd_vel"


def free_endpoint() -> str:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def measure(seconds: float, rate: float, period: float) -> dict:
    keys = Keys(f"bench-{uuid.uuid4().hex[:8]}")
    endpoint = free_endpoint()
    twists: queue.Queue[tuple[float, float]] = queue.Queue()
    with (
        tempfile.TemporaryDirectory() as tmp,
        ZenohBus(TransportOptions(listen=(endpoint,), multicast_scouting=False)) as bus,
    ):
        dep = Path(tmp) / "d.toml"
        dep.write_text(f"rate = {rate}\n[[robots]]\nagent = 1\ncmd_vel_key = '{KEY}'\n")
        bus.subscribe(KEY, lambda _k, b: twists.put((time.perf_counter(), decode_twist(b)[0][0])))
        argv = [sys.executable, "-m", "stlfleet", "driver", "--id", "1", "-s", "vineyard",
                "--deployment", str(dep), "--fleet", keys.fleet, "--connect", endpoint,
                "--no-multicast"]  # fmt: skip
        proc = subprocess.Popen(
            argv, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
        )
        try:
            twists.get(timeout=60)  # the driver is up (zero: no agent yet)
            token = bus.declare_token(keys.alive_agent(1))
            sent: dict[float, float] = {}
            arrivals: list[float] = []
            latency: list[float] = []
            k = 0
            start = time.perf_counter()
            while time.perf_counter() - start < seconds:
                k += 1
                v = round(0.001 * (k % 400 + 1), 6)  # a new value each time, within the limits
                bus.publish(keys.pose("agent1"), Pose("agent1", k * period, 1.0, 1.0, 0.0))
                sent[v] = time.perf_counter()
                bus.publish(keys.cmd_vel(1), CmdVel(1, k * period, k, (v, 0.0)))
                end = time.perf_counter() + period
                while (left := end - time.perf_counter()) > 0:
                    try:
                        t, got = twists.get(timeout=left)
                    except queue.Empty:
                        break
                    arrivals.append(t)
                    if got in sent:
                        latency.append((t - sent.pop(got)) * 1e3)
            t_gone = time.perf_counter()
            token.undeclare()
            while True:
                t, got = twists.get(timeout=5)
                if got == 0.0:
                    zero_ms = (t - t_gone) * 1e3
                    break
        finally:
            proc.terminate()
            proc.wait(10)
    span = arrivals[-1] - arrivals[0]
    return {
        "rate_asked_hz": rate,
        "rate_seen_hz": (len(arrivals) - 1) / span,
        "commands": k,
        "latency_ms": percentiles(latency),
        "zero_after_agent_gone_ms": zero_ms,
    }


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--rate", type=float, default=10.0, help="driver rate (Hz)")
    ap.add_argument("--period", type=float, default=0.1, help="s between agent commands")
    ap.add_argument(
        "--out", type=Path, default=ROOT / "benchmarks" / "results" / "driver_latency.json"
    )
    args = ap.parse_args()
    r = measure(args.seconds, args.rate, args.period)
    lat = r["latency_ms"]
    print(
        f"driver at {r['rate_asked_hz']:g} Hz: Twist seen at {r['rate_seen_hz']:.2f} Hz; "
        f"CmdVel → Twist p50 {lat['p50']:.1f} ms, p99 {lat['p99']:.1f} ms, max {lat['max']:.1f} ms "
        f"({r['commands']} commands); zero {r['zero_after_agent_gone_ms']:.1f} ms after the "
        "agent's token went"
    )
    write_json(args.out, r)


if __name__ == "__main__":
    main()
