"""``stlfleet run``: the whole fleet as separate OS processes talking only over Zenoh.

Starts the simulator, the mocap gateway, one process per agent and the scripted human commands,
each with its own loopback endpoint and a connection to the launcher's (multicast scouting off,
so nothing leaves the machine). The launcher itself is a read-only peer that records the run.
It shows progress from the fleet clock, stops every process at the end of the mission or on
Ctrl-C (SIGTERM, then SIGKILL after a grace period), and writes the artefacts of
``stlfleet simulate`` plus each process's log under ``OUT/logs``.
"""

from __future__ import annotations

import json
import logging
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from stlfleet.launcher.recorder import FleetRecorder
from stlfleet.planner.scenario import OPEN_ENDED_DURATION, Scenario
from stlfleet.protocol.keys import Keys
from stlfleet.protocol.security import SecureProfile
from stlfleet.protocol.transport import TransportOptions, ZenohBus
from stlfleet.runlog.write import RunRecorder, write_atomic
from stlfleet.runtime import PARENT_ENV

log = logging.getLogger("stlfleet.run")


def open_ended_scenario(path: Path, out: Path) -> Path:
    """A copy of the scenario at ``path`` in ``out`` whose ``[scenario] duration`` is
    :data:`OPEN_ENDED_DURATION`, for a real-time mission that runs until it is ended. Raises
    ValueError naming the file when it has no ``[scenario]`` table."""
    text = path.read_text(encoding="utf-8")
    head = re.search(r"(?m)^\[scenario\][^\n]*\n", text)
    if head is None:
        raise ValueError(f"{path}: no [scenario] table to make open-ended")
    nxt = re.search(r"(?m)^\[", text[head.end() :])
    end = head.end() + (nxt.start() if nxt else len(text) - head.end())
    section = text[head.end() : end]
    line = f"duration = {OPEN_ENDED_DURATION:.1f}  # open-ended: runs until it is ended\n"
    section, n = re.subn(r"(?m)^\s*duration\s*=[^\n]*\n", line, section, count=1)
    if n == 0:
        section = line + section
    out.mkdir(parents=True, exist_ok=True)
    dst = out / f"{path.stem}.open-ended.toml"
    dst.write_text(text[: head.end()] + section + text[end:], encoding="utf-8")
    return dst


_GIVEN_PORTS: set[int] = set()


def free_port() -> int:
    """A TCP port free now, and never one this process handed out before: the ports of a run's
    processes are chosen before they start, and the kernel may offer a just-closed one again."""
    for _ in range(1000):
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.bind(("127.0.0.1", 0))
            port = int(s.getsockname()[1])
        if port not in _GIVEN_PORTS:
            _GIVEN_PORTS.add(port)
            return port
    raise RuntimeError("no TCP port left that this process has not handed out")


@dataclass
class Child:
    name: str
    argv: list[str]
    log_path: Path
    proc: subprocess.Popen[bytes] | None = None
    _log: IO[bytes] | None = field(default=None, repr=False)

    def start(self, env: dict[str, str]) -> None:
        """Start the process (again, after it ended: its log is appended to)."""
        restart = self.proc is not None
        if self._log is not None:
            self._log.close()
        self._log = open(self.log_path, "ab" if restart else "wb")  # noqa: SIM115
        self.proc = subprocess.Popen(
            self.argv, stdout=self._log, stderr=subprocess.STDOUT, env=env, start_new_session=True
        )

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self, grace: float) -> int | None:
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(grace)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        if self._log:
            self._log.close()
        return self.proc.returncode


@dataclass(frozen=True)
class JoinInfo:
    """How another process joins a running fleet: its prefix and the launcher's endpoint."""

    fleet: str
    endpoint: str
    scenario: Path
    mission_end: float | None = None
    """Mission time (s) the run ends at; None: open-ended (it runs until it is ended)."""
    secure: Path | None = None
    """The run's certificate directory when it uses the secure profile."""

    def args(self) -> str:
        """The network options of a process that joins (``--fleet … --connect …``)."""
        sec = f" --secure {self.secure}" if self.secure is not None else ""
        return f"--fleet {self.fleet} --connect {self.endpoint} --no-multicast{sec}"

    def commands(self) -> dict[str, str]:
        """Ready command lines: the console, the live viewer and the fleet stop."""
        sc = f"-s {self.scenario}"
        end = f" --mission-end {self.mission_end:g}" if self.mission_end is not None else ""
        end = end or " --mission-end inf"
        return {
            "console": f"stlfleet console {sc} {self.args()}{end}",
            "view": f"stlfleet view {sc} --spawn {self.args()}",
            "stop": f"stlfleet stop {self.args()}",
        }


@dataclass(frozen=True)
class Placement:
    """Where a process runs: a Linux network namespace (None: the launcher's) and the address
    it listens on there (a peer's; an agent is a client with no listener unless the run is
    secure, see :func:`plan_children`). Namespaces let one machine stand in for several hosts.

    ``via`` (agents only): an endpoint the agent dials instead of the launcher's, such as a
    relay in front of it. The agent then joins as a Zenoh client of that one link, with no
    listener, so all its traffic takes it: as a peer, the others would learn its locators by
    gossip and connect to it directly. The launcher routes for its clients."""

    netns: str | None = None
    ip: str = "127.0.0.1"
    via: str | None = None

    @staticmethod
    def parse(spec: str) -> tuple[str, Placement]:
        """A ``--place NAME=NETNS:IP`` option as (process name, placement); ValueError naming
        the option when it is not of that form."""
        name, _, where = spec.partition("=")
        netns, _, ip = where.partition(":")
        if not (name and netns and ip):
            raise ValueError(f"--place needs NAME=NETNS:IP, got {spec!r}")
        return name, Placement(netns, ip)


def _links(name: str, kind: str, where: Placement, hub: str, secure: bool) -> list[str]:
    """The Zenoh link options of process ``name`` (a ``kind`` such as ``agent``) placed
    ``where``, which dials the launcher at ``hub`` (see :func:`plan_children`)."""
    if where.via is not None:
        if kind != "agent":
            raise ValueError(f"placement of {name}: only an agent can dial a 'via' endpoint")
        return ["--connect", where.via, "--zenoh-mode", "client"]
    if kind == "agent" and not secure:
        return ["--connect", hub, "--zenoh-mode", "client"]
    proto = hub.split("/", 1)[0]
    return ["--listen", f"{proto}/{where.ip}:{free_port()}", "--connect", hub]


def plan_children(
    scenario_path: Path,
    scenario: Scenario,
    out: Path,
    fleet: str,
    hub: tuple[str, int],
    realtime: bool,
    steps: int | None,
    placements: dict[str, Placement] | None = None,
    record: bool = True,
    live_view: bool = False,
    scripted: bool = True,
    secure: Path | None = None,
    deployment: Path | None = None,
    wait_agents: float = 30.0,
) -> list[Child]:
    """The processes of a run; each dials the launcher (``hub``). An agent joins as a Zenoh
    client of the launcher, which routes for it: every message it sends or gets then crosses
    one link, where in a mesh of peers it would cross one per process (an M-value went out on
    about 20 links at 16 robots, and each arrived on its own; the agents then took 1.5× the CPU
    per step). The other processes, and every agent of a secure run, listen on their own port
    as peers: in the secure profile each process checks each sender's certificate on a direct
    link (``protocol.security``), and a message routed by the launcher would carry the
    launcher's.
    ``scripted``: a console process sends the scenario's scripted commands; ``wait_agents``: s
    the simulator waits for every agent before mission time starts. With ``secure`` (a
    certificate directory) the endpoints are TLS and every process gets ``--secure``. With a
    ``deployment`` file, every robot on the ros2 driver gets a ``driver`` process and the
    simulator takes that robot's Twist from the driver's key."""
    placements = placements or {}
    logs = out / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    hub_ip = hub[0]
    proto = "tls" if secure is not None else "tcp"
    secure_args = ["--secure", str(secure)] if secure is not None else []

    def child(name: str, args: list[str]) -> Child:
        where = placements.get(name, Placement(ip=hub_ip))
        links = _links(name, args[0], where, f"{proto}/{hub_ip}:{hub[1]}", secure is not None)
        argv = [
            sys.executable,
            "-m",
            "stlfleet",
            *args,
            "--fleet",
            fleet,
            *links,
            "--no-multicast",
            *secure_args,
        ]
        if where.netns:
            argv = ["ip", "netns", "exec", where.netns, *argv]
        return Child(name, argv, logs / f"{name}.log")

    sc = ["--scenario", str(scenario_path)]
    # a lockstep fleet waits for every agent: only a real-time one builds its solvers ahead
    ready = [] if realtime else ["--no-prepare"]
    kids = [
        child(f"agent{a.id}", ["agent", "--id", str(a.id), *sc, *ready]) for a in scenario.agents
    ]
    dep: list[str] = []
    if deployment is not None:
        from stlfleet.robot_driver.deployment import load_deployment

        dep = ["--deployment", str(deployment)]
        for r in load_deployment(deployment, scenario).by_driver("ros2"):
            kids.append(child(f"driver{r.agent}", ["driver", "--id", str(r.agent), *sc, *dep]))
    kids.append(child("gateway", ["gateway", *sc, "--source", "sim"]))
    if scripted:
        kids.append(child("console", ["console", *sc, "--from-scenario"]))
    if live_view:  # the recording itself is written by the launcher, from the first step
        kids.append(child("viewer", ["view", *sc, "--spawn"]))
    sim = ["sim", *sc, "--mode", "realtime" if realtime else "lockstep", "--wait-gateway", "30"]
    sim += ["--wait-agents", f"{wait_agents:g}"]
    sim += dep
    if steps is not None:
        sim += ["--steps", str(steps)]
    kids.append(child("sim", sim))
    return kids


class _Supervisor:
    """Starts a run's processes when their delay has come and watches them die."""

    def __init__(
        self,
        kids: list[Child],
        env: dict[str, str],
        delays: dict[str, float],
        on_start: Callable[[list[Child]], None] | None,
        logs: Path,
    ) -> None:
        self.kids, self.env, self.on_start, self.logs = kids, env, on_start, logs
        self.waiting = sorted((delays.get(k.name, 0.0), i) for i, k in enumerate(kids))
        self.reported: set[str] = set()
        """Processes that ended with an error during the mission (each logged once)."""

    def start_due(self, now: float) -> None:
        """Start every process whose delay has come by mission time ``now`` (s)."""
        while self.waiting and (self.waiting[0][0] <= 0.0 or now >= self.waiting[0][0]):
            kid = self.kids[self.waiting.pop(0)[1]]
            kid.start(self.env)
            log.info("started %s (pid %d)", kid.name, kid.proc.pid if kid.proc else -1)
            if not self.waiting and self.on_start:
                self.on_start(self.kids)

    def failure(self) -> str | None:
        """Log the processes that ended with an error since the last call; the run's failure if
        one of them is not an agent or the viewer (the fleet carries on without those)."""
        dead = [
            k
            for k in self.kids
            if k.proc is not None
            and not k.alive()
            and k.proc.returncode != 0  # 0: it saw the mission end first
            and k.name not in self.reported
        ]
        for k in dead:
            self.reported.add(k.name)
            code = k.proc.returncode if k.proc else "?"
            log.warning("%s ended during the mission (exit %s); see %s", k.name, code, k.log_path)
        fatal = [k for k in dead if not k.name.startswith(("agent", "viewer"))]
        if not fatal:
            return None
        failed = ", ".join(f"{k.name} (exit {k.proc.returncode if k.proc else '?'})" for k in fatal)
        log.error("process ended before the mission: %s; see %s", failed, self.logs)
        return failed

    def run(
        self,
        rec: FleetRecorder,
        stop: threading.Event,
        n_steps: int,
        progress: Callable[[int, int], None] | None,
        startup_timeout: float,
    ) -> str | None:
        """Record and watch until the mission ends or ``stop`` is set (None), or the run fails
        (why): a vital process died, or no fleet clock within ``startup_timeout`` s."""
        started = time.monotonic()
        while not stop.is_set():
            live = rec.live_clock()
            self.start_due(live.t if live is not None and live.step >= 0 else 0.0)
            rec.pump()
            c = rec.live_clock()
            if c is not None and c.step < 0:
                # the pump may have taken in the rest of the mission at once (a recorder behind
                # a loaded machine): a process that died in that stretch is reported all the same
                return self.failure()
            if progress and c is not None:
                progress(c.step, n_steps)
            failed = self.failure()
            if failed:
                return failed
            if c is None and time.monotonic() - started > startup_timeout:
                failed = "no fleet clock within the start-up timeout"
                log.error(failed)
                return failed
            rec.inbox.wait(0.05)
        return None


def _hub_options(ip: str, port: int, fleet: str, secure: Path | None) -> TransportOptions:
    """The launcher's endpoint, which every process dials; TLS as role ``launcher`` if secure."""
    if secure is None:
        return TransportOptions(listen=(f"tcp/{ip}:{port}",), multicast_scouting=False)
    profile = SecureProfile.load(secure, "launcher", fleet)
    return TransportOptions(listen=(f"tls/{ip}:{port}",), multicast_scouting=False, secure=profile)


def startup_wait(n_agents: int) -> float:
    """s a run waits for its first fleet clock: every agent builds its NMPC instances before it
    joins (``AgentDriver.prepare``), all at once on the same cores, which took 35–37 s for 16
    agents on two cores; 60 s plus 5 s per agent."""
    return 60.0 + 5.0 * max(0, n_agents)


def run_fleet(
    scenario_path: Path,
    scenario: Scenario,
    out: Path,
    *,
    realtime: bool = False,
    steps: int | None = None,
    fleet: str | None = None,
    progress: Callable[[int, int], None] | None = None,
    stop: threading.Event | None = None,
    startup_timeout: float | None = None,
    grace: float = 5.0,
    hub_ip: str = "127.0.0.1",
    placements: dict[str, Placement] | None = None,
    delays: dict[str, float] | None = None,
    extra_args: dict[str, list[str]] | None = None,
    on_start: Callable[[list[Child]], None] | None = None,
    record: bool = True,
    live_view: bool = False,
    secure: Path | None = None,
    deployment: Path | None = None,
    hub_port: int | None = None,
    scripted: bool = True,
    on_ready: Callable[[JoinInfo], None] | None = None,
    open_ended: bool = False,
) -> dict[str, Any]:
    """Run the scenario as a distributed fleet; returns the summary (also in ``out``).

    ``delays`` starts named processes (``"agent3"``) once mission time reaches that many seconds
    (the simulator must not wait for them: pass it ``--wait-agents``), ``extra_args`` adds
    command-line arguments to named processes, and ``on_start`` receives the process handles —
    the hooks fault-injection runs use. An agent process that dies does not end the run (the
    others must carry on), nor does the viewer; the simulator, gateway or console dying does.
    With ``record`` the launcher writes ``out/run.rrd`` for Rerun; ``live_view`` also starts a
    viewer process that opens Rerun live. With ``secure`` (a directory of ``stlfleet certs``)
    every process, the launcher too, uses the secure profile; ``deployment`` (TOML) puts a
    driver process between each ros2 robot's agent and the simulator (needs ``realtime``).
    ``hub_port``: the launcher's port (default a free one); ``scripted``: send the scripted
    commands; ``on_ready`` gets the :class:`JoinInfo` before any process starts;
    ``open_ended``: until ``stop`` (scenario of :func:`open_ended_scenario`).
    ``startup_timeout``: s to the first clock (:func:`startup_wait`; the sim waits 5 s less).
    """
    out.mkdir(parents=True, exist_ok=True)
    fleet = fleet or f"stlfleet-run-{os.getpid()}-{free_port()}"
    hub = hub_port or free_port()
    stop = stop or threading.Event()
    n_steps = scenario.steps if steps is None else steps
    opts = _hub_options(hub_ip, hub, fleet, secure)
    # children stop when the launcher dies, even by SIGKILL (stlfleet.runtime.stop_with_parent)
    env = dict(os.environ, PYTHONUNBUFFERED="1", **{PARENT_ENV: str(os.getpid())})
    where = (fleet, (hub_ip, hub))
    what = (realtime, steps, placements, record, live_view, scripted, secure, deployment)
    startup_timeout = startup_timeout or startup_wait(len(scenario.agents))
    wait = max(1.0, startup_timeout - 5.0)  # (an --wait-agents of extra_args comes later, wins)
    kids = plan_children(scenario_path, scenario, out, *where, *what, wait_agents=wait)
    for kid in kids:
        kid.argv += (extra_args or {}).get(kid.name, [])
    with ZenohBus(opts) as bus:
        rec = FleetRecorder(
            scenario, bus, Keys(fleet), RunRecorder(out), rrd=out / "run.rrd" if record else None
        )
        watch = _Supervisor(kids, env, delays or {}, on_start, out / "logs")
        end = None if open_ended else n_steps * scenario.nmpc.dt
        if on_ready is not None:
            proto = "tls" if secure is not None else "tcp"
            on_ready(JoinInfo(fleet, f"{proto}/{hub_ip}:{hub}", scenario_path, end, secure))
        try:
            failed = watch.run(rec, stop, n_steps, progress, startup_timeout)
            time.sleep(0.3)  # let the last telemetry and task lists arrive
            rec.pump()
        finally:
            for kid in reversed(kids):
                kid.stop(grace)
        summary = rec.finish()
    return _with_faults(summary, sorted(watch.reported), failed, out)


def _with_faults(
    summary: dict[str, Any], lost: list[str], failed: str | None, out: Path
) -> dict[str, Any]:
    """The summary with the processes that ended early and the run's failure, if any (then
    ``summary.json`` is written again)."""
    if lost:
        summary["ended_early"] = lost
    if failed:
        summary["pass"] = False
        summary["failure"] = failed
    if lost or failed:
        write_atomic(out / "summary.json", json.dumps(summary, indent=1, default=str).encode())
    return summary
