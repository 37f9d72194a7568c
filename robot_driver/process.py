"""``stlfleet driver``: one robot's driver as its own process on the Zenoh network.

In: the agent's ``<fleet>/agent/<id>/cmd_vel`` (:class:`~protocol.messages.CmdVel`), the robot's
validated pose ``<fleet>/pose/<body>`` (only its arrival time matters: a robot whose pose went
stale must not move on a plan made blind) and the agent's liveliness token
``<fleet>/alive/agent/<id>``. Out, through a :class:`~robot_driver.driver.RobotOutput` (for
``--kind ros2`` a ``geometry_msgs/msg/Twist`` in CDR on the robot's key): what the
:class:`~robot_driver.driver.CommandGate` lets through — the agent's command clipped to the
robot's limits, or zero. A new command goes out as soon as it arrives (no wait for a tick); when
nothing new comes, the gate's decision is sent again 1/``rate`` s after the last message
(1.5/``rate`` s after a new command, so that an agent commanding at the control rate gives the
robot exactly one message per step). That timer is the watchdog: whatever goes silent upstream,
the robot is told zero within about a period after the timeout. On shutdown (SIGINT/SIGTERM/
SIGHUP, or ``stop``) it sends zero :data:`ZERO_REPEATS` times before it closes.

Malformed or misrouted messages are dropped, counted and logged once per (reason, key).
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

from stlfleet.planner.scenario import Scenario
from stlfleet.protocol.codec import DropCounter
from stlfleet.protocol.inbox import Inbox
from stlfleet.protocol.keys import Keys
from stlfleet.protocol.messages import CmdVel, FleetStop, Pose
from stlfleet.protocol.routing import Refusal, check
from stlfleet.robot_driver.deployment import Deployment, RobotConfig
from stlfleet.robot_driver.driver import CommandGate, Decision, RobotOutput, Ros2TwistOutput
from stlfleet.runtime import stop_on_signals

if TYPE_CHECKING:
    from stlfleet.protocol.transport import TransportOptions

__all__ = ["ZERO_REPEATS", "DriverProcess", "driver_main"]

log = logging.getLogger("stlfleet.driver")

ZERO_REPEATS = 3
"""Zero commands sent at shutdown (one may be lost on a lossy link)."""

LOG_INTERVAL = 10.0  # s between status lines


class DriverProcess:
    """The driver of one robot, transport-free: feed it samples through :meth:`on_sample` and
    :meth:`on_liveliness` (Zenoh threads: they only enqueue), call :meth:`tick` every period.
    ``clock`` is monotonic seconds."""

    def __init__(
        self,
        scenario: Scenario,
        robot: RobotConfig,
        deployment: Deployment,
        keys: Keys,
        output: RobotOutput,
        *,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        spec = next(a for a in scenario.agents if a.id == robot.agent)
        self.robot, self.keys, self.output, self.spec = robot, keys, output, spec
        self.rate = deployment.rate
        self.gate = CommandGate(
            dynamics=spec.dynamics,
            nu=len(spec.u_max),
            max_linear=robot.max_linear,
            max_angular=robot.max_angular,
            command_timeout=deployment.command_timeout,
            pose_timeout=deployment.pose_timeout,
        )
        self.drops = DropCounter()
        self.sent: dict[str, int] = {}
        """Commands sent per reason (``ok`` or why zero)."""
        self.last: Decision | None = None
        self.fresh = False
        """Whether the last :meth:`tick` took in a new command or presence change."""
        self._clock = clock
        self._mission_t: float | None = None  # mission time of the robot's newest pose
        self._inbox: Inbox[tuple[str, bytes | bool]] = Inbox(1000)  # bool: liveliness

    # -- Zenoh side -------------------------------------------------------------------------

    def on_sample(self, key: str, payload: bytes) -> None:
        """Handler of the cmd_vel and pose subscriptions."""
        self._inbox.handler(key, payload)

    def on_liveliness(self, key: str, alive: bool) -> None:
        """Handler of the agent's liveliness token (queued with the samples, in order)."""
        self._inbox.put((key, alive))

    # -- main loop ----------------------------------------------------------------------------

    def _drop(self, kind: str, key: str, detail: str) -> None:
        if self.drops.drop(kind, key, detail):
            log.warning(
                "driver: dropping %s on %s: %s (logged once per reason, key)", kind, key, detail
            )

    def pump(self, now: float) -> bool:
        """Take in what arrived, in order: liveliness changes, commands and poses (bad ones
        dropped). True if a command or the agent's presence changed."""
        changed = False
        for key, payload in self._inbox.drain():
            if isinstance(payload, bool):
                self.gate.agent(payload)
                changed = True
                log.info("driver: agent %d is %s", self.robot.agent, "live" if payload else "gone")
                continue
            if key == self.keys.cmd_vel(self.robot.agent):
                expected: type = CmdVel
            else:
                expected = FleetStop if key == self.keys.stop() else Pose
            msg = check(self.keys, key, payload, expected)
            if isinstance(msg, Refusal):
                self._drop(msg.kind, key, msg.detail)
            elif isinstance(msg, FleetStop):  # the fleet stop holds the robot itself too
                self.gate.hold(msg.stop)
                changed = True
                log.info("driver: fleet %s (%s)", "stop" if msg.stop else "resume", msg.command_id)
            elif isinstance(msg, CmdVel):
                if len(msg.u) != len(self.gate.zero):
                    self._drop("wrong_size", key, f"u has {len(msg.u)} values")
                else:
                    # a command ages from the step it was computed for, not from its arrival:
                    # one from an agent that overran is as old as its step (mission time, by
                    # the robot's newest pose)
                    age = max(0.0, self._mission_t - msg.t) if self._mission_t is not None else 0.0
                    self.gate.command(msg.u, now - age)
                    changed = True
            else:
                self.gate.pose(now)
                if self._mission_t is None or msg.t > self._mission_t:
                    self._mission_t = msg.t
        return changed

    def tick(self, due: bool = True) -> Decision | None:
        """Take in what arrived; decide and send if a command or the agent's presence changed, or
        ``due`` (the period passed). The decision sent, or None."""
        now = self._clock()
        self.fresh = self.pump(now)
        if not self.fresh and not due:
            return None
        decision = self.gate.decide(now)
        self._send(decision)
        return decision

    def _send(self, decision: Decision) -> None:
        if self.last is None or decision.reason != self.last.reason:
            level = logging.INFO if decision.reason in ("ok", "no_command") else logging.WARNING
            log.log(level, "driver: robot %d: %s", self.robot.agent, _say(decision.reason))
        self.last = decision
        self.sent[decision.reason] = self.sent.get(decision.reason, 0) + 1
        try:
            self.output.send(decision.u)
        except Exception as exc:  # a closed session at shutdown: count, never die
            self._drop("send_error", self.robot.cmd_vel_key, f"{type(exc).__name__}: {exc}")

    def shutdown(self) -> None:
        """Send zero :data:`ZERO_REPEATS` times."""
        for _ in range(ZERO_REPEATS):
            self._send(Decision(self.gate.zero, "shutdown"))

    def run(self, stop: threading.Event) -> int:
        """Send until ``stop`` is set (see the module docstring); zero at the end. Returns 0."""
        period = 1.0 / self.rate
        due_at = self._clock()
        next_log = due_at + LOG_INTERVAL
        try:
            while not stop.is_set():
                now = self._clock()
                if self.tick(due=now >= due_at) is not None:
                    due_at = now + (1.5 * period if self.fresh else period)
                if now >= next_log:
                    next_log = now + LOG_INTERVAL
                    log.info("driver: %s", self.summary())
                self._inbox.wait(max(due_at - self._clock(), 0.0))  # wakes on a sample
        finally:
            self.shutdown()
            log.info("driver: stopped; %s", self.summary())
        return 0

    def summary(self) -> str:
        """Commands sent per reason and drops, one line."""
        sent = ", ".join(f"{r} {n}" for r, n in sorted(self.sent.items())) or "none"
        drops = sum(self.drops.counts().values()) + self._inbox.dropped
        return f"sent {sent}; dropped {drops}"


def _say(reason: str) -> str:
    return {
        "ok": "following the agent's commands",
        "no_command": "no command yet: sending zero",
        "stale_command": "the agent's command is stale: sending zero",
        "stale_pose": "the robot's pose is stale: sending zero",
        "agent_gone": "the agent is not live: sending zero",
        "stopped": "the fleet is stopped: sending zero",
        "shutdown": "shutting down: sending zero",
    }.get(reason, reason)


def driver_main(
    scenario: Scenario,
    agent_id: int,
    deployment: Deployment,
    *,
    kind: str = "ros2",
    fleet: str = "stlfleet",
    transport: TransportOptions,
    stop: threading.Event | None = None,
) -> int:
    """Run the ``kind`` driver of agent ``agent_id``'s robot on Zenoh (``transport``, a
    ``TransportOptions``) until a stop signal or ``stop``; returns 0. Raises ValueError for an
    agent not in the scenario or a kind without a driver process."""
    from stlfleet.protocol.transport import ZenohBus

    if agent_id not in scenario.agent_ids:
        raise ValueError(f"agent {agent_id} is not in scenario {scenario.name!r}")
    if kind != "ros2":
        raise ValueError(f"--kind must be ros2 (the sim needs no driver process), got {kind!r}")
    robot = deployment.robot(agent_id)
    if robot.connect:  # the robot's own bridge, besides the fleet's endpoints
        transport = dataclasses.replace(transport, connect=(*transport.connect, *robot.connect))
    keys = Keys(fleet)
    stop = stop or threading.Event()
    with stop_on_signals(stop, name=f"driver {agent_id}"), ZenohBus(transport) as bus:
        spec = next(a for a in scenario.agents if a.id == agent_id)
        output = Ros2TwistOutput(bus.publish_bytes, robot.cmd_vel_key, spec.dynamics)
        proc = DriverProcess(scenario, robot, deployment, keys, output)
        bus.watch_liveliness(keys.alive_agent(agent_id), proc.on_liveliness)
        bus.subscribe(keys.cmd_vel(agent_id), proc.on_sample)
        bus.subscribe(keys.pose(spec.body), proc.on_sample)
        bus.subscribe(keys.stop(), proc.on_sample)
        log.info(
            "driver: robot %d (%s) Twist on %r at %.1f Hz, limits %.2f m/s %.2f rad/s, fleet %s",
            agent_id,
            kind,
            robot.cmd_vel_key,
            deployment.rate,
            robot.max_linear,
            robot.max_angular,
            keys.fleet,
        )
        return proc.run(stop)
