"""The stlfleet simulator process: every robot's hardware (the unicycle of eq. 37, through
:class:`sim.plant.Plant`) and the tracked human of a scenario, emulated on Zenoh.

In: each agent's ``<fleet>/agent/<id>/cmd_vel`` (:class:`~protocol.messages.CmdVel`) and the
agents' liveliness tokens ``<fleet>/alive/agent/<id>``. Out: ``<fleet>/mocap/raw/<body>``
(:class:`~protocol.messages.RawPose`, as a motion-capture system reports it, for the mocap gateway)
and ``<fleet>/clock`` (:class:`~protocol.messages.Clock`).

Clock modes (architecture.md, "Time"). Both first wait until every scenario agent's liveliness
token is present (at most ``wait_agents`` s; then they go on with whoever is live and log who is
missing); mission time t = 0 starts then.

* ``lockstep`` (default): deterministic and as fast as the agents answer. For k = 0, 1, …:
  publish the raw poses at t_k = k·Δt, then ``Clock(t_k, k, Δt)``; wait until every agent live
  at the start of the step (and still live) has sent a CmdVel with ``step == k``, or
  ``step_timeout`` wall seconds passed (late agents are logged; their robots keep their previous
  command, subject to ``command_timeout`` of mission time); apply the commands; integrate over
  [t_k, t_k + Δt]. An agent that joins mid-step is waited for from the next step. With
  ``max_speed`` k, mission time runs at most k times as fast as the wall clock (to watch a run
  live, or to give a process restarted mid-run the wall time it needs to start).
* ``realtime``: a monotonic schedule from a fixed start (no drift): every Δt a Clock tick, raw
  poses at ``mocap_rate`` Hz; commands apply as they arrive, stamped with the time of the step
  they were computed for, and a robot whose command is older than ``command_timeout`` s stops (a
  command arriving later than that is dropped as ``late_step``). A tick more than one
  period late is skipped (counted as an overrun), never published in a burst.

ROS 2 robots (``twist_keys``): the robots of the agents it names take ``geometry_msgs/msg/Twist``
CDR from those keys, as a ROS 2 robot behind zenoh-bridge-ros2dds does from its ``cmd_vel``
(``stlfleet driver --kind ros2`` publishes them), and their agents' CmdVel is ignored. A Twist
carries no step number, so this needs ``realtime``; bytes that are not a Twist are dropped and
counted (``bad_cdr``).

End of mission: after ``steps`` steps (default ``scenario.steps``), or when stopped, the sim
publishes the poses at t_end and then ``Clock(t_end, step=-1, Δt)`` — step
:data:`MISSION_OVER` (-1) means "mission over": agents finish and exit.

Mocap emulation: position (x, y, 0) m, quaternion (w, x, y, z) = (cos θ/2, 0, 0, sin θ/2),
``frame`` = the step (lockstep) or the mocap sample number (realtime); optional Gaussian noise
(``noise_std`` m on x and y, ``heading_noise_std`` rad on θ), dropouts with probability
``dropout`` per body and sample (``valid=False``, NaN position and rotation, as Qualisys reports
an untracked body) and a ``latency`` of mission time between a sample and its publication.
All randomness comes from the ``numpy.random.Generator`` handed in.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Mapping
from typing import Literal

import numpy as np

from stlfleet.planner.scenario import Scenario
from stlfleet.protocol.codec import DropCounter, encode
from stlfleet.protocol.keys import Keys
from stlfleet.protocol.messages import COMMAND_HOLD, Clock, CmdVel, RawPose
from stlfleet.protocol.routing import Refusal, check
from stlfleet.protocol.transport import Inbox, TransportOptions, ZenohBus
from stlfleet.runtime import stop_on_signals
from stlfleet.sim.plant import Plant

__all__ = [
    "MARKER_ARM",
    "MISSION_OVER",
    "SimProcess",
    "raw_pose",
    "sim_main",
    "untracked_raw_pose",
]

log = logging.getLogger("stlfleet.sim")

Mode = Literal["lockstep", "realtime"]

Publish = Callable[[str, bytes], None]

MISSION_OVER = -1
"""``Clock.step`` of the last clock message: the mission is over."""

MARKER_ARM = 0.1
"""Distance (m) of a rigid body's markers from its centre: position noise σ on each marker gives
a heading noise of about σ / MARKER_ARM rad (the default ``heading_noise_std``)."""

LOG_INTERVAL = 10.0
"""Mission seconds between status lines (live agents, late steps, drops)."""

_EPS = 1e-9  # s: events closer than this in mission time are simultaneous
_POLL = 0.01  # s: longest a waiting loop goes without looking at liveliness changes


def raw_pose(body: str, t: float, x: float, y: float, theta: float, frame: int = 0) -> RawPose:
    """The RawPose a mocap system reports for a planar body at (x, y) m with heading θ rad."""
    return RawPose(
        body,
        float(t),
        (float(x), float(y), 0.0),
        (math.cos(theta / 2), 0.0, 0.0, math.sin(theta / 2)),
        valid=True,
        frame=int(frame),
    )


def untracked_raw_pose(body: str, t: float, frame: int = 0) -> bytes:
    """The wire bytes of an untracked-body sample. Qualisys reports a lost body as NaN; on the
    fleet's wire that is ``valid=False`` (position and rotation then carry no meaning and are
    sent as zeros and the identity, so the message still passes the codec's finiteness check)."""
    return encode(RawPose(body, float(t), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), False, int(frame)))


def _ids(agents: set[int] | frozenset[int]) -> str:
    return "[" + ", ".join(str(a) for a in sorted(agents)) + "]"


def _nonneg(name: str, value: float) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not value >= 0:
        raise ValueError(f"{name} must be a number >= 0, got {value!r}")
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return float(value)


def _positive(name: str, value: float) -> float:
    if _nonneg(name, value) <= 0:
        raise ValueError(f"{name} must be > 0, got {value!r}")
    return float(value)


def _steps(value: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError(f"steps must be an int, got {value!r}")
    if value < 0:
        raise ValueError(f"steps must be >= 0, got {value}")
    return value


def _max_speed(value: float) -> float:
    """Lockstep's limit, in times real time: > 0, inf for none."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
        raise ValueError(f"max_speed must be > 0 (inf: no limit), got {value!r}")
    return float(value)


def _twist_keys(scenario: Scenario, mode: str, keys: Mapping[int, str] | None) -> dict[int, str]:
    out = dict(keys or {})
    if out and mode != "realtime":
        raise ValueError("robots driven by Twist (twist_keys) need mode 'realtime'")
    unknown = sorted(set(out) - set(scenario.agent_ids))
    if unknown:
        raise ValueError(f"twist_keys: agents {unknown} are not in the scenario")
    return out


class SimProcess:
    """The simulator's logic, transport-free: feed it Zenoh samples through :meth:`on_cmd_vel`
    and :meth:`on_liveliness` (Zenoh threads; they only enqueue), and it publishes through
    ``publish(key, payload_bytes)`` from the thread that calls :meth:`run`.

    ``clock`` is a monotonic wall clock (s): it times ``wait_agents``, ``step_timeout`` and the
    realtime schedule. ``rng`` draws the mocap noise and dropouts. Raises ValueError for a bad
    argument. See the module docstring for the two modes.
    """

    def __init__(
        self,
        scenario: Scenario,
        keys: Keys,
        publish: Publish,
        *,
        rng: np.random.Generator,
        mode: Mode = "lockstep",
        steps: int | None = None,
        mocap_rate: float | None = None,
        noise_std: float = 0.0,
        heading_noise_std: float | None = None,
        dropout: float = 0.0,
        latency: float = 0.0,
        wait_agents: float = 30.0,
        wait_gateway: float = 0.0,
        step_timeout: float = 10.0,
        command_timeout: float = COMMAND_HOLD,
        max_speed: float = math.inf,
        clock: Callable[[], float] = time.monotonic,
        twist_keys: Mapping[int, str] | None = None,
    ) -> None:
        if mode not in ("lockstep", "realtime"):
            raise ValueError(f"mode must be 'lockstep' or 'realtime', got {mode!r}")
        self.twist_keys = _twist_keys(scenario, mode, twist_keys)  # agent → key of its Twist
        self.scenario = scenario
        self.keys = keys
        self.mode: Mode = mode
        self.dt = scenario.dt
        self.steps = scenario.steps if steps is None else _steps(steps)
        self.mocap_rate = (
            1.0 / self.dt if mocap_rate is None else _positive("mocap_rate", mocap_rate)
        )
        self.noise_std = _nonneg("noise_std", noise_std)
        self.heading_noise_std = (
            self.noise_std / MARKER_ARM
            if heading_noise_std is None
            else _nonneg("heading_noise_std", heading_noise_std)
        )
        self.dropout = _nonneg("dropout", dropout)
        if self.dropout > 1.0:
            raise ValueError(f"dropout must be a probability in [0, 1], got {dropout!r}")
        self.latency = _nonneg("latency", latency)
        self.wait_agents = _nonneg("wait_agents", wait_agents)
        self.wait_gateway = _nonneg("wait_gateway", wait_gateway)
        self.gateway_live = threading.Event()
        self.step_timeout = _positive("step_timeout", step_timeout)
        self.command_timeout = _nonneg("command_timeout", command_timeout)
        self.max_speed = _max_speed(max_speed)
        self.rng = rng
        self.publish = publish
        """Where messages go: ``publish(key, payload_bytes)`` (e.g. ``ZenohBus.publish_bytes``)."""
        self._clock = clock

        self.plant = Plant(scenario, command_timeout=self.command_timeout)
        self.agent_ids = frozenset(scenario.agent_ids)
        self.live: set[int] = set()
        """Scenario agents whose liveliness token is present (as far as the main loop knows)."""
        self.drops = DropCounter()
        self.late: Counter[int] = Counter()
        """Steps (lockstep) each agent missed the step deadline."""
        self.step = 0
        """Steps completed; the plant is at mission time ``t``."""
        self.t = 0.0
        self.samples = 0
        self.dropouts = 0
        self.overruns = 0

        self._cmd_inbox: Inbox[tuple[str, bytes]] = Inbox()
        self._live_inbox: Inbox[tuple[str, bool]] = Inbox()
        self._current_step: int | None = None
        self._step_cmds: dict[int, tuple[float, ...]] = {}
        self._delayed: deque[tuple[float, str, bytes]] = deque()
        self._foreign: set[int] = set()
        self._frame = 0  # realtime: number of the next mocap sample
        self._next_log = LOG_INTERVAL
        self._log_wall = clock()
        self._log_step = 0

    # -- Zenoh side (callbacks: enqueue only) ---------------------------------------------------

    def on_cmd_vel(self, key: str, payload: bytes) -> None:
        """Subscriber handler for ``<fleet>/agent/*/cmd_vel``."""
        self._cmd_inbox.handler(key, payload)

    def on_twist(self, key: str, payload: bytes) -> None:
        """Subscriber handler for each key of ``twist_keys`` (Twist CDR)."""
        self._cmd_inbox.handler(key, payload)

    def on_gateway(self, key: str, alive: bool) -> None:
        """Liveliness handler for ``<fleet>/alive/gateway`` (a gateway listens to raw poses)."""
        if alive:
            self.gateway_live.set()

    def on_liveliness(self, key: str, alive: bool) -> None:
        """Liveliness handler for ``<fleet>/alive/agent/*``."""
        self._live_inbox.put((key, alive))

    # -- main loop side -------------------------------------------------------------------------

    def pump(self) -> None:
        """Take in queued liveliness changes, then queued commands (validated; bad ones dropped).

        Lockstep keeps the commands of the current step; realtime applies each at once, stamped
        with the time of its step (:meth:`_realtime_command`), a Twist with the mission time
        ``t`` it arrived at (it carries no step)."""
        for key, alive in self._live_inbox.drain():
            self._liveliness(key, alive)
        for key, payload in self._cmd_inbox.drain():
            twisted = next((a for a, k in self.twist_keys.items() if k == key), None)
            if twisted is not None:
                self._apply_twist(twisted, key, payload)
                continue
            cmd = self._accept(key, payload)
            if cmd is None:
                continue
            if self.mode == "realtime":
                self._realtime_command(key, cmd)
            elif cmd.step == self._current_step:
                self._step_cmds[cmd.agent] = cmd.u
            else:
                now = self._current_step
                kind = "stale_step" if now is not None and cmd.step < now else "future_step"
                self._drop(kind, key, f"CmdVel for step {cmd.step} during step {now}")

    def _apply_twist(self, agent: int, key: str, payload: bytes) -> None:
        from stlfleet.robot_driver.cdr import CdrError, decode_twist
        from stlfleet.robot_driver.driver import twist_to_u

        try:
            linear, angular = decode_twist(payload)
        except CdrError as exc:
            self._drop("bad_cdr", key, str(exc))
            return
        dynamics = self.plant.robots[agent].dynamics.name
        self.plant.command(agent, twist_to_u(linear, angular, dynamics), self.t)

    def _realtime_command(self, key: str, cmd: CmdVel) -> None:
        """Apply a command stamped with the time of the step it was computed for, so it is held
        at most ``command_timeout`` from the state it was planned from: one that arrives later
        than that (an agent that overran its deadline) is dropped as ``late_step``, and one
        older than the robot's current command is not applied."""
        t_cmd = cmd.step * self.dt
        robot = self.plant.robots[cmd.agent]
        if self.t - t_cmd > self.command_timeout:
            self._drop(
                "late_step",
                key,
                f"CmdVel for step {cmd.step} arrived {self.t - t_cmd:.2f} s after its step "
                f"(limit {self.command_timeout:g} s)",
            )
        elif t_cmd >= robot.u_time:
            self.plant.command(cmd.agent, cmd.u, t_cmd)

    def _drop(self, kind: str, key: str, detail: str) -> None:
        if self.drops.drop(kind, key, detail):
            log.warning(
                "sim: dropping %s on %s: %s (logged once per reason, key)", kind, key, detail
            )

    def _accept(self, key: str, payload: bytes) -> CmdVel | None:
        cmd = check(self.keys, key, payload, CmdVel)
        if isinstance(cmd, Refusal):
            self._drop(cmd.kind, key, cmd.detail)
            return None
        robot = self.plant.robots.get(cmd.agent)
        if cmd.agent in self.twist_keys:  # its robot listens to its driver's Twist instead
            return None
        if robot is None:
            self._drop("unknown_agent", key, f"agent {cmd.agent} is not in the scenario")
            return None
        if len(cmd.u) != robot.dynamics.nu:
            self._drop(
                "wrong_size",
                key,
                f"u has {len(cmd.u)} values, {robot.dynamics.name} takes {robot.dynamics.nu}",
            )
            return None
        return cmd

    def _liveliness(self, key: str, alive: bool) -> None:
        agent = self.keys.agent_id(key)
        if agent is None:
            return
        if agent not in self.agent_ids:
            if alive and agent not in self._foreign:
                self._foreign.add(agent)
                log.warning(
                    "sim: agent %d is live but not in scenario %r; ignored",
                    agent,
                    self.scenario.name,
                )
            return
        if alive and agent not in self.live:
            self.live.add(agent)
            log.info("sim: agent %d is live (t=%.2f s)", agent, self.t)
        elif not alive and agent in self.live:
            self.live.discard(agent)
            log.warning(
                "sim: agent %d is gone (liveliness token withdrawn at t=%.2f s); not waited for",
                agent,
                self.t,
            )

    # -- mocap ------------------------------------------------------------------------------------

    def sample(self, t: float, frame: int) -> None:
        """Take a mocap sample of every body at mission time ``t`` (the plant's current state) and
        queue it for publication at ``t + latency``; publish what is due by ``t``."""
        for pose in self.plant.poses(t):
            lost = self.dropout > 0.0 and self.rng.random() < self.dropout
            x, y, theta = pose.x, pose.y, pose.theta
            if self.noise_std > 0.0:
                dx, dy = self.rng.normal(0.0, self.noise_std, 2)
                x, y = x + dx, y + dy
            if self.heading_noise_std > 0.0:
                theta = theta + self.rng.normal(0.0, self.heading_noise_std)
            if lost:
                self.dropouts += 1
                payload = untracked_raw_pose(pose.body, t, frame)
            else:
                payload = encode(raw_pose(pose.body, t, x, y, theta, frame))
            self._delayed.append((t + self.latency, self.keys.mocap_raw(pose.body), payload))
            self.samples += 1
        self.flush(t)

    def flush(self, t: float) -> None:
        """Publish every queued sample due by mission time ``t``."""
        while self._delayed and self._delayed[0][0] <= t + _EPS:
            _due, key, payload = self._delayed.popleft()
            self.publish(key, payload)

    def _publish_clock(self, t: float, step: int) -> None:
        clock = Clock(float(t), int(step), float(self.dt), lockstep=self.mode == "lockstep")
        self.publish(self.keys.clock(), encode(clock))

    # -- running ----------------------------------------------------------------------------------

    def run(self, stop: threading.Event) -> int:
        """Run the mission until ``steps`` are done or ``stop`` is set; 0 (a clean end)."""
        log.info(
            "sim: start scenario=%s mode=%s steps=%d dt=%.3f s bodies=%d mocap=%.1f Hz "
            "noise=%.4f m dropout=%.3f latency=%.3f s",
            self.scenario.name,
            self.mode,
            self.steps,
            self.dt,
            len(self.plant.poses(0.0)),
            self.mocap_rate,
            self.noise_std,
            self.dropout,
            self.latency,
        )
        self._wait_for_agents(stop)
        self._wait_for_gateway(stop)
        self._log_wall = self._clock()
        if self.mode == "lockstep":
            self._run_lockstep(stop)
        else:
            self._run_realtime(stop)
        self._finish("stopped" if stop.is_set() else "completed")
        return 0

    def _wait_for_gateway(self, stop: threading.Event) -> None:
        """With ``wait_gateway`` > 0, hold step 0 until a gateway listens to the raw poses (or
        that long): poses published before would be lost, to the agents and to the record."""
        if self.wait_gateway <= 0:
            return
        deadline = self._clock() + self.wait_gateway
        while not stop.is_set() and not self.gateway_live.is_set():
            left = deadline - self._clock()
            if left <= 0:
                log.warning("sim: no gateway after %.1f s; starting anyway", self.wait_gateway)
                return
            self.gateway_live.wait(min(left, _POLL))
        log.info("sim: a gateway listens to the raw poses")

    def _wait_for_agents(self, stop: threading.Event) -> None:
        deadline = self._clock() + self.wait_agents
        log.info("sim: waiting up to %.1f s for agents %s", self.wait_agents, _ids(self.agent_ids))
        while not stop.is_set():
            self.pump()
            missing = self.agent_ids - self.live
            if not missing:
                log.info("sim: every agent is live %s", _ids(self.live))
                return
            left = deadline - self._clock()
            if left <= 0:
                log.warning(
                    "sim: agents %s not live after %.1f s; starting with %s",
                    _ids(missing),
                    self.wait_agents,
                    _ids(self.live),
                )
                return
            self._cmd_inbox.wait(min(left, _POLL))

    def _run_lockstep(self, stop: threading.Event) -> None:
        start = self._clock()
        while self.step < self.steps and not stop.is_set():
            k = self.step
            # at most max_speed × real time: step k starts no earlier than k·Δt / max_speed
            ahead = start + k * self.dt / self.max_speed - self._clock()
            if ahead > 0 and stop.wait(ahead):
                break
            t = k * self.dt
            self._current_step = k
            self._step_cmds = {}
            self.sample(t, k)
            self._publish_clock(t, k)
            self._collect(k, stop)
            if stop.is_set():
                break
            for agent, u in sorted(self._step_cmds.items()):
                self.plant.command(agent, u, t)
            self.plant.advance(t, self.dt)
            self.step = k + 1
            self.t = self.step * self.dt
            self._maybe_log()

    def _collect(self, k: int, stop: threading.Event) -> None:
        """Wait for step ``k``'s command of every agent live now (and still live)."""
        waited = set(self.live)
        deadline = self._clock() + self.step_timeout
        while True:
            self.pump()
            pending = (waited & self.live) - self._step_cmds.keys()
            if not pending or stop.is_set():
                return
            left = deadline - self._clock()
            if left <= 0:
                self.late.update(pending)
                log.warning(
                    "sim: step %d (t=%.2f s): no command from agent(s) %s within %.1f s; their "
                    "robots keep their last command for at most %.2f s",
                    k,
                    k * self.dt,
                    _ids(pending),
                    self.step_timeout,
                    self.command_timeout,
                )
                return
            self._cmd_inbox.wait(min(left, _POLL))

    def _run_realtime(self, stop: threading.Event) -> None:
        start = self._clock()
        period = 1.0 / self.mocap_rate
        j = 0  # next mocap sample (its frame number)
        while not stop.is_set():
            t_tick = self.step * self.dt
            t_mocap = j * period
            t_due = self._delayed[0][0] if self._delayed else math.inf
            t_event = min(t_tick, t_mocap, t_due)
            wait = start + t_event - self._clock()
            if wait > 0:
                # a robot acts on a command when it arrives, not at the next tick or sample
                self._cmd_inbox.wait(min(wait, _POLL))
                if stop.is_set():
                    return
                now = self._clock() - start
                if now < t_event - _EPS:
                    self._command_arrived(now)
                    continue
            if t_event > self.t + _EPS:
                self.plant.advance(self.t, t_event - self.t)
                self.t = t_event
            is_tick = t_tick <= t_event + _EPS
            if is_tick and self.step >= self.steps:
                return
            self.pump()
            if t_mocap <= t_event + _EPS:
                self.sample(self.t, j)
                j += 1
            self.flush(self.t)
            if is_tick:
                self._publish_clock(self.t, self.step)
                self.step += 1
                self._maybe_log()
            # fell behind by more than a period: skip the missed ticks and samples, don't burst
            now = self._clock() - start
            behind_ticks = math.floor(now / self.dt) - self.step
            if behind_ticks >= 1:
                self.overruns += 1
                if self.overruns == 1:
                    log.warning("sim: %.3f s behind real time; skipping ticks", now - self.t)
                self.step = min(self.step + behind_ticks, self.steps)
            j = max(j, math.floor(now * self.mocap_rate))
            self._frame = j

    def _command_arrived(self, now: float) -> None:
        """Between events (real time): move the plant on to mission time ``now`` under the
        commands it had, then take in what arrived, acting from ``now``."""
        if len(self._cmd_inbox) == 0 and len(self._live_inbox) == 0:
            return
        if now > self.t + _EPS:
            self.plant.advance(self.t, now - self.t)
            self.t = now
        self.pump()

    def _maybe_log(self) -> None:
        if self.t + _EPS < self._next_log:
            return
        while self._next_log <= self.t + _EPS:
            self._next_log += LOG_INTERVAL
        wall = self._clock()
        rate = (self.step - self._log_step) / max(wall - self._log_wall, 1e-9)
        self._log_wall, self._log_step = wall, self.step
        log.info(
            "sim: t=%.1f s step %d (%.0f steps/s) live %s; late %s; %s",
            self.t,
            self.step,
            rate,
            _ids(self.live),
            self._late_text(),
            self._drops_text(),
        )

    def _late_text(self) -> str:
        return ", ".join(f"agent {a} {n}" for a, n in sorted(self.late.items())) or "none"

    def _drops_text(self) -> str:
        by_kind: Counter[str] = Counter()
        for (kind, _key), n in self.drops.counts().items():
            by_kind[kind] += n
        overflow = self._cmd_inbox.dropped
        if overflow:
            by_kind["overflow"] += overflow
        detail = ", ".join(f"{kind} {n}" for kind, n in sorted(by_kind.items()))
        return f"dropped {sum(by_kind.values())}" + (f": {detail}" if detail else "")

    def _finish(self, reason: str) -> None:
        t_end = self.t
        self.sample(t_end, self.step if self.mode == "lockstep" else self._frame)
        self.flush(math.inf)
        self._publish_clock(t_end, MISSION_OVER)
        log.info(
            "sim: end (%s) after %d steps, t=%.2f s; %d samples (%d dropouts); late %s; "
            "overruns %d; %s (final)",
            reason,
            self.step,
            t_end,
            self.samples,
            self.dropouts,
            self._late_text(),
            self.overruns,
            self._drops_text(),
        )


def sim_main(
    scenario: Scenario,
    *,
    fleet: str = "stlfleet",
    transport: TransportOptions,
    mode: Mode = "lockstep",
    steps: int | None = None,
    mocap_rate: float | None = None,
    noise_std: float = 0.0,
    dropout: float = 0.0,
    latency: float = 0.0,
    seed: int = 0,
    wait_agents: float = 30.0,
    wait_gateway: float = 0.0,
    step_timeout: float = 10.0,
    command_timeout: float = COMMAND_HOLD,
    max_speed: float = math.inf,
    stop: threading.Event | None = None,
    heading_noise_std: float | None = None,
    twist_keys: Mapping[int, str] | None = None,
) -> int:
    """Run the stlfleet simulator of ``scenario`` on Zenoh (``transport``) until the mission ends
    (``steps`` steps, default the scenario's), SIGINT/SIGTERM/SIGHUP, or ``stop`` is set; returns
    0 after a clean shutdown. Raises ValueError for bad arguments before opening anything.

    ``mode``: ``lockstep`` or ``realtime`` (see the module docstring). Mocap: ``mocap_rate`` Hz
    (default 1/Δt; realtime only, lockstep samples once per step), ``noise_std`` m,
    ``heading_noise_std`` rad (default ``noise_std / MARKER_ARM``), ``dropout`` probability,
    ``latency`` s of mission time; ``seed`` seeds the noise and dropouts. ``wait_agents``,
    ``step_timeout``: wall seconds; ``command_timeout``: mission seconds a command is held;
    ``max_speed``: lockstep at most this many times real time.
    ``twist_keys``: agent → key whose Twist CDR drives that robot (realtime only).
    """
    keys = Keys(fleet)
    stop = threading.Event() if stop is None else stop

    def nowhere(_key: str, _payload: bytes) -> None:
        raise RuntimeError("sim: publish before the Zenoh session is open")

    sim = SimProcess(
        scenario,
        keys,
        nowhere,
        rng=np.random.default_rng(seed),
        mode=mode,
        steps=steps,
        mocap_rate=mocap_rate,
        noise_std=noise_std,
        heading_noise_std=heading_noise_std,
        dropout=dropout,
        latency=latency,
        wait_agents=wait_agents,
        wait_gateway=wait_gateway,
        step_timeout=step_timeout,
        command_timeout=command_timeout,
        max_speed=max_speed,
        twist_keys=twist_keys,
    )
    with stop_on_signals(stop, name="sim"), ZenohBus(transport) as bus:
        sim.publish = bus.publish_bytes
        bus.watch_liveliness(keys.alive_agents(), sim.on_liveliness)
        bus.watch_liveliness(keys.alive_gateway(), sim.on_gateway)
        bus.subscribe(keys.cmd_vels(), sim.on_cmd_vel)
        for agent, key in sorted(sim.twist_keys.items()):
            bus.subscribe(key, sim.on_twist)
            log.info("sim: robot %d takes geometry_msgs/msg/Twist CDR on %r", agent, key)
        log.info("sim: fleet %s on Zenoh %s", keys.fleet, bus.zid())
        return sim.run(stop)
