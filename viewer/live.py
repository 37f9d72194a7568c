"""``stlfleet view``: a read-only Zenoh peer that streams an stlfleet fleet to Rerun.

Two layers:

* :class:`FleetLogger` turns decoded stlfleet messages (``protocol.messages``) into Rerun
  entities on one :class:`rerun.RecordingStream`. It knows nothing about Zenoh, so tests and the
  artefact replay (:mod:`viewer.from_artefacts`) feed it messages directly.
* :func:`view_main` wires ``ZenohBus`` → ``Inbox`` → ``FleetLogger``: Zenoh callbacks only
  enqueue; the main loop decodes, checks key/sender consistency and logs. It never publishes.

Entity layout (every path under one recording, application id ``stlfleet``)::

    world                             static transform: y up (Rerun's 2D views draw y down)
    world/arena                       arena outline (static), world/arena/margin: wall margin
    world/poles                       pole centres with names (static)
    world/poles/clearance             clearance circles of eq. 38 (static)
    world/shelves                     shelf centres with names (static)
    world/shelves/names               shelf names, under each goal circle (static)
    world/shelves/goal                goal circles of eq. 39 (static)
    world/agents/<id>/pose            robot position, labelled "agent <id> δ=<priority>"
    world/agents/<id>/label           the label, drawn light on the dark map
    world/agents/<id>/heading         heading arrow
    world/agents/<id>/trail           recent path (last ``trail_seconds`` of mission time)
    world/agents/<id>/plan            predicted positions p_i(t0 + kΔt) (eq. 24)
    world/agents/<id>/tunnel          d_safe circles around the plan points (see below)
    world/agents/<id>/violation       red ring labelled with the reason, on the steps whose
                                      telemetry status is "hard_violation" (cleared after)
    world/human                       tracked human, world/human/{label,heading,trail,safe}
    world/bodies/<body>               any other tracked body
    cbf/<id>/<group>/<task uid>       b_k(x, t) of every engaged task (Fig. 4)
    stats/<id>/<name>                 eps_h, eps_s, solve_ms, step_ms, exchange_ms,
                                      iterations, m, priority, b_hard, hard_violation (1 on a
                                      step that broke a hard CBF, else 0)
    log/commands                      human commands, bids, allocations (with M-values), acks
    log/events                        priority orders, fallbacks, hard violations (ERROR),
                                      brakes, deadlocks, dropped CBF slots (WARN), neighbours,
                                      presence, mission

CBF groups (``cbf/<id>/<group>/…``, :func:`planner.stl.fig4_group`), from the agent's latest
TaskList record of the uid:
soft & origin "scenario" → ``soft_original``; soft & other origin (a human command) →
``soft_human``; hard & predicate body = the tracked human → ``hard_human``; hard & body
``agent<j>`` → ``hard_agent``; any other hard task (poles, static regions from "avoid …"
commands) → ``hard_obstacle``. Before an agent's TaskList is known the uid's pattern decides
(``obstacle:…``, ``human:…``, ``a<i>:s<k>``, ``<command>:s:<k>``, ``<command>:h:<k>``).

Agent avoidance: the agents' tunnel CBFs are not in their telemetry (it carries non-tunnel tasks
only), so the viewer logs ``cbf/<i>/hard_agent/agent<j>`` = ‖p_i − p_j‖ − d_safe from the
tracked positions at the telemetry time, for every j ranked above i in i's latest ``priority``
event (else by the δ in telemetry) — the hierarchy of Fig. 4e (the top agent has none).

Safe tunnel: ``world/agents/<id>/tunnel`` draws circles of radius ``scenario.agent_safe``
around every ``tunnel_stride``-th point of agent <id>'s own plan, labelled with its δ. Every
lower-priority agent must keep its position out of them (eq. 24–25); which agents that is
depends on each agent's view of the ranking, so the viewer shows every agent's circles instead
of recomputing each agent's tunnel set.

Timelines: ``mission`` (duration, the message's mission time), ``step`` (sequence: the
message's step, else round(t / Δt)) and ``wall`` (timestamp of reception; off in replays).
"""

from __future__ import annotations

import collections
import logging
import math
import re
import sys
import threading
import time
from collections.abc import Callable, Sequence
from datetime import timedelta
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import rerun as rr

from stlfleet.planner.cbf import agent_separation
from stlfleet.planner.scenario import Scenario
from stlfleet.planner.stl import fig4_group
from stlfleet.protocol.codec import DropCounter
from stlfleet.protocol.events import (
    EVENT_TYPES,
    AckSeen,
    PriorityChanged,
    RunEvent,
    number,
)
from stlfleet.protocol.keys import Keys
from stlfleet.protocol.messages import (
    Ack,
    Bid,
    Clock,
    HumanCommand,
    Plan,
    Pose,
    TaskList,
    Telemetry,
)
from stlfleet.protocol.records import TaskRecord
from stlfleet.protocol.routing import accept
from stlfleet.protocol.transport import Inbox, TransportOptions, ZenohBus
from stlfleet.runlog.tasks import record_group
from stlfleet.runtime import stop_on_signals
from stlfleet.viewer.blueprint import (
    ARENA_COLOUR,
    CLEARANCE_COLOUR,
    GOAL_COLOUR,
    HUMAN_COLOUR,
    LABEL_COLOUR,
    MARGIN_COLOUR,
    POLE_COLOUR,
    SHELF_COLOUR,
    SHELF_LABEL_COLOUR,
    agent_colour,
    fleet_blueprint,
)

__all__ = [
    "APPLICATION_ID",
    "FleetLogger",
    "FleetViewer",
    "attach_sinks",
    "classify_task",
    "classify_uid",
    "make_recording",
    "recording_id_for",
    "save_batcher_config",
    "view_main",
]

log = logging.getLogger("stlfleet.viewer")

APPLICATION_ID = "stlfleet"
"""Rerun application id of every stlfleet recording (blueprints are stored per application)."""

FLUSH_TIMEOUT = 10.0
"""Seconds the viewer waits at exit for its sinks to take the last data."""

_CIRCLE_SEGMENTS = 48
_AGENT_BODY_RE = re.compile(r"agent([0-9]{1,9})")
_M_SENTINEL = 1e11  # agents send M = 1e12 when they have no pose
VIOLATION_COLOUR = (235, 45, 45, 255)
"""Ring and label of a robot on a step that broke a hard constraint."""
_B_HARD_SENTINEL = 1e3  # telemetry b_hard when no hard CBF is engaged


# -- task classification ------------------------------------------------------------------------


classify_task = record_group
"""The Fig. 4 group of one TaskList record (:func:`runlog.tasks.record_group`)."""


def classify_uid(uid: str) -> str:
    """The Fig. 4 group of a task uid when no TaskList record is known
    (:func:`planner.stl.fig4_group` by uid)."""
    return fig4_group(uid=uid)


# -- geometry helpers -----------------------------------------------------------------------------


def _circle(cx: float, cy: float, r: float, n: int = _CIRCLE_SEGMENTS) -> np.ndarray:
    a = np.linspace(0.0, 2.0 * math.pi, n + 1)
    return np.c_[cx + r * np.cos(a), cy + r * np.sin(a)].astype(np.float32)


def _rectangle(x0: float, y0: float, x1: float, y1: float) -> list[list[float]]:
    return [[x0, y0], [x1, y0], [x1, y1], [x0, y1], [x0, y0]]


# -- the logger ----------------------------------------------------------------------------------


class FleetLogger:
    """Logs stlfleet messages of ``scenario``'s fleet to the Rerun recording ``rec``.

    ``log(msg)`` takes any decoded message (Pose, Plan, Telemetry, TaskList, Ack, Bid,
    HumanCommand, Clock, or a run event of ``protocol.events``; others are ignored) and never
    raises: a message it cannot use (e.g. a Plan without points) is counted in ``drops`` under
    kind ``invalid``.
    The static scene is logged on construction (``log_scene=False`` to skip).

    ``wall_clock``: also stamp the ``wall`` timeline with the reception time (off for replays).
    ``trail_seconds``: mission seconds of path kept in the trails. ``tunnel_stride``: draw a
    d_safe circle around every n-th plan point (and the last). ``scalar_batch``: send each
    plotted series (CBF values, solver statistics) in columns of that many points, which costs
    about a sixth of logging them one by one (a telemetry message carries one CBF value per
    pole, ~75 µs each); for recordings to a file, where no one waits for the plot. Call
    :meth:`flush` before the recording is closed.
    """

    def __init__(
        self,
        scenario: Scenario,
        rec: rr.RecordingStream,
        *,
        drops: DropCounter | None = None,
        wall_clock: bool = True,
        trail_seconds: float = 15.0,
        tunnel_stride: int = 3,
        log_scene: bool = True,
        max_rate: float | None = None,
        scalar_batch: int = 1,
    ) -> None:
        self.scenario = scenario
        self.max_rate = max_rate
        self.scalar_batch = max(1, int(scalar_batch))
        self._now: tuple[float, int, float | None] = (0.0, 0, None)  # the timelines set last
        # path → (mission times, steps, wall times, values) not sent yet (scalar_batch > 1)
        self._series: dict[tuple[str, ...], tuple[list, list, list, list]] = {}
        self._drawn: dict[tuple[str, Any], float] = {}  # (kind, body or agent) → mission time
        self.thinned: collections.Counter[str] = collections.Counter()
        self.rec = rec
        self.drops = drops if drops is not None else DropCounter()
        self.wall_clock = wall_clock
        self.trail_seconds = float(trail_seconds)
        self.tunnel_stride = max(1, int(tunnel_stride))
        self.human_body = scenario.human.body if scenario.human is not None else "human"
        self.t = 0.0
        self.step = 0
        self.mission_over = False
        self.counts: collections.Counter[str] = collections.Counter()
        self.tasks: dict[int, dict[str, TaskRecord]] = {}
        self.priority: dict[int, int] = {}
        self.order: dict[int, list[int]] = {}
        self.history: dict[str, collections.deque[tuple[float, float, float]]] = {}
        self.violating: set[int] = set()
        self._styled: set[tuple[str, ...]] = set()
        if log_scene:
            self.log_scene()

    # -- time ---------------------------------------------------------------------------------
    def _at(self, t: float, step: int | None = None, wall: float | None = None) -> None:
        """Set the three timelines for what is logged next."""
        t = float(t)
        if step is None:
            step = round(t / self.scenario.dt) if self.scenario.dt > 0 else 0
        self.t = max(self.t, t)
        self.step = max(self.step, step)
        self.rec.set_time("mission", duration=t)
        self.rec.set_time("step", sequence=int(step))
        stamp = None
        if self.wall_clock:
            stamp = time.time() if wall is None else wall
            self.rec.set_time("wall", timestamp=stamp)
        self._now = (t, int(step), stamp)

    # -- static scene ---------------------------------------------------------------------------
    def log_scene(self) -> None:
        """Arena, poles with clearance circles, shelves with goal circles (static)."""
        sc, rec = self.scenario, self.rec
        a = sc.arena
        # Rerun's 2D views draw y downwards; the arena's y axis points up (mocap frame, the
        # paper's figures): mirror the whole world once, data stay in scenario coordinates
        rec.log(
            "world",
            rr.Transform3D(translation=[0.0, a.height, 0.0], scale=[1.0, -1.0, 1.0]),
            static=True,
        )
        rec.log(
            "world/arena",
            rr.LineStrips2D(
                [_rectangle(0.0, 0.0, a.width, a.height)],
                colors=[ARENA_COLOUR],
                radii=0.012,
                labels=[f"{sc.name}: {a.width:g} × {a.height:g} m"],
                show_labels=False,
                draw_order=1.0,
            ),
            static=True,
        )
        rec.log(
            "world/arena/margin",
            rr.LineStrips2D(
                [_rectangle(*a.inner)], colors=[MARGIN_COLOUR], radii=0.004, draw_order=1.0
            ),
            static=True,
        )
        self._log_poles()
        self._log_shelves()

    def _log_poles(self) -> None:
        sc, rec = self.scenario, self.rec
        if sc.obstacles:
            rec.log(
                "world/poles",
                rr.Points2D(
                    [o.center for o in sc.obstacles],
                    radii=0.035,
                    colors=[POLE_COLOUR],
                    labels=[o.name for o in sc.obstacles],
                    show_labels=False,
                    draw_order=5.0,
                ),
                static=True,
            )
            rec.log(
                "world/poles/clearance",
                rr.LineStrips2D(
                    [_circle(*o.center, o.clearance) for o in sc.obstacles],
                    colors=[CLEARANCE_COLOUR],
                    radii=0.006,
                    labels=[f"{o.name}: clearance {o.clearance:g} m" for o in sc.obstacles],
                    show_labels=False,
                    draw_order=2.0,
                ),
                static=True,
            )

    def _log_shelves(self) -> None:
        sc, rec = self.scenario, self.rec
        if sc.places:
            places = list(sc.places.values())
            rec.log(
                "world/shelves",
                rr.Points2D(
                    [p.center for p in places],
                    radii=0.03,
                    colors=[SHELF_COLOUR],
                    labels=[p.name for p in places],
                    show_labels=False,
                    draw_order=4.0,
                ),
                static=True,
            )
            rec.log(
                "world/shelves/names",
                rr.Points2D(
                    [(p.center[0], p.center[1] - p.radius - 0.07) for p in places],
                    radii=0.001,
                    colors=[SHELF_LABEL_COLOUR],
                    labels=[p.name for p in places],
                    show_labels=True,
                    draw_order=4.0,
                ),
                static=True,
            )
            rec.log(
                "world/shelves/goal",
                rr.LineStrips2D(
                    [_circle(*p.center, p.radius) for p in places],
                    colors=[GOAL_COLOUR],
                    radii=0.005,
                    labels=[f"{p.name}: goal r={p.radius:g} m" for p in places],
                    show_labels=False,
                    draw_order=2.0,
                ),
                static=True,
            )

    # -- dispatch -------------------------------------------------------------------------------
    def log(self, msg: Any, *, wall_time: float | None = None) -> bool:
        """Log one decoded message; True if it was used, False if ignored or dropped."""
        handler = self._HANDLERS.get(type(msg))
        if handler is None:
            return False
        if not self._due(msg):
            self.thinned[type(msg).__name__] += 1
            return True
        try:
            handler(self, msg, wall_time)
        except Exception as exc:  # a message we cannot use must never stop the viewer
            name = type(msg).__name__
            if self.drops.drop("invalid", name, f"{type(exc).__name__}: {exc}"):
                log.warning("cannot log a %s: %s: %s (counted)", name, type(exc).__name__, exc)
            return False
        self.counts[type(msg).__name__] += 1
        return True

    def _due(self, msg: Any) -> bool:
        """Whether ``msg`` is drawn under ``max_rate``: a body's pose, an agent's plan and its
        telemetry at most ``max_rate`` times per mission second each. A step that broke a hard
        constraint, and the next one (which clears its ring), is always drawn."""
        if self.max_rate is None:
            return True
        if isinstance(msg, Pose):
            key, t = ("pose", msg.body), msg.t
        elif isinstance(msg, Plan):
            key, t = ("plan", msg.agent), msg.t0
        elif isinstance(msg, Telemetry):
            if msg.status == "hard_violation" or msg.agent in self.violating:
                return True
            key, t = ("telemetry", msg.agent), msg.t
        else:
            return True
        last = self._drawn.get(key)
        if last is not None and last <= t < last + 1.0 / self.max_rate - 1e-6:
            return False
        self._drawn[key] = t
        return True

    def presence(self, agent_id: int, alive: bool, *, wall_time: float | None = None) -> None:
        """An agent's liveliness token appeared (``alive``) or went away."""
        self._at(self.t, self.step, wall_time)
        if alive:
            self._text("log/events", f"agent {agent_id} is up (liveliness token)", "INFO")
        else:
            self._text("log/events", f"agent {agent_id} is gone (liveliness token lost)", "WARN")

    def _text(self, path: str, text: str, level: str = "INFO") -> None:
        self.rec.log(path, rr.TextLog(text, level=level))

    def _style(self, path: Sequence[str], colour: Any, name: str, width: float = 1.5) -> None:
        key = tuple(path)
        if key not in self._styled:
            self._styled.add(key)
            self.rec.log(
                list(path),
                rr.SeriesLines(colors=[colour], names=[name], widths=[width]),
                static=True,
            )

    def _scalar(
        self, path: Sequence[str], value: float, colour: Any, name: str, width: float = 1.5
    ) -> None:
        self._style(path, colour, name, width)
        if self.scalar_batch <= 1:
            self.rec.log(list(path), rr.Scalars(float(value)))
            return
        key = tuple(path)
        series = self._series.setdefault(key, ([], [], [], []))
        t, step, wall = self._now
        for column, x in zip(series, (t, step, wall, float(value)), strict=True):
            column.append(x)
        if len(series[0]) >= self.scalar_batch:
            self._send(key)

    def _send(self, key: tuple[str, ...]) -> None:
        """Send the points of one series kept so far, as columns on the three timelines."""
        ts, steps, walls, values = self._series.pop(key)
        indexes = [
            rr.TimeColumn("mission", duration=np.asarray(ts)),
            rr.TimeColumn("step", sequence=np.asarray(steps, dtype=np.int64)),
        ]
        if self.wall_clock and all(w is not None for w in walls):
            indexes.append(rr.TimeColumn("wall", timestamp=np.asarray(walls, dtype=float)))
        self.rec.send_columns(
            rr.new_entity_path(list(key)),
            indexes=indexes,
            columns=rr.Scalars.columns(scalars=np.asarray(values, dtype=float)),
        )

    def flush(self) -> None:
        """Send every plotted point still kept back (``scalar_batch``)."""
        for key in list(self._series):
            self._send(key)

    # -- bodies -----------------------------------------------------------------------------------
    def _agent_of_body(self, body: str) -> int | None:
        for a in self.scenario.agents:
            if a.body == body:
                return a.id
        m = _AGENT_BODY_RE.fullmatch(body)
        return int(m.group(1)) if m else None

    def _body_path(self, body: str) -> tuple[str, str, Any]:
        """(entity root, label, colour) of a tracked body."""
        aid = self._agent_of_body(body)
        if aid is not None:
            d = self.priority.get(aid)
            label = f"agent {aid}" + (f" δ={d}" if d is not None else "")
            return f"world/agents/{aid}", label, agent_colour(aid)
        if body == self.human_body:
            return "world/human", "human", HUMAN_COLOUR
        return f"world/bodies/{body}", body, (200, 200, 200, 255)

    def _position_at(self, body: str, t: float, tolerance: float = 0.25) -> tuple[float, float]:
        hist = self.history.get(body)
        if not hist:
            raise LookupError(body)
        best = min(hist, key=lambda s: abs(s[0] - t))
        if abs(best[0] - t) > tolerance:
            raise LookupError(body)
        return best[1], best[2]

    @staticmethod
    def _trail(
        hist: collections.deque[tuple[float, float, float]], x: float, y: float
    ) -> np.ndarray:
        """The trail polyline: the history thinned to at most ~60 points, ending at (x, y)."""
        stride = max(1, len(hist) // 60)
        pts = [(hx, hy) for _, hx, hy in list(hist)[::stride]]
        pts.append((x, y))
        return np.asarray(pts, dtype=np.float32)

    def _on_pose(self, msg: Pose, wall: float | None) -> None:
        self._at(msg.t, None, wall)
        root, label, colour = self._body_path(msg.body)
        hist = self.history.setdefault(msg.body, collections.deque())
        if hist and msg.t < hist[-1][0] - 1e-9:
            hist.clear()  # time went backwards: a new run on the same fleet
        if (
            not hist
            or msg.t - hist[-1][0] >= 0.05 - 1e-9
            or math.dist(hist[-1][1:], (msg.x, msg.y)) > 0.01
        ):
            hist.append((msg.t, msg.x, msg.y))
        while hist and hist[0][0] < msg.t - self.trail_seconds:
            hist.popleft()
        point = root if root == "world/human" else f"{root}/pose"
        is_agent = root.startswith("world/agents/")
        self.rec.log(
            point,
            rr.Points2D(
                [[msg.x, msg.y]],
                radii=0.09 if is_agent else 0.08,
                colors=[colour],
                labels=[label],
                show_labels=False,
                draw_order=30.0,
            ),
        )
        # the label on its own (near-invisible) point: Rerun draws a label in its point's
        # colour, and light text reads better on the dark map than the agent colours
        self.rec.log(
            f"{root}/label",
            rr.Points2D(
                [[msg.x + 0.1, msg.y + 0.16]],
                radii=0.001,
                colors=[LABEL_COLOUR],
                labels=[label],
                show_labels=True,
                draw_order=40.0,
            ),
        )
        self.rec.log(
            f"{root}/heading",
            rr.Arrows2D(
                origins=[[msg.x, msg.y]],
                vectors=[[0.25 * math.cos(msg.theta), 0.25 * math.sin(msg.theta)]],
                colors=[colour],
                radii=0.012,
                draw_order=31.0,
            ),
        )
        if len(hist) >= 2:
            r, g, b, _ = colour
            self.rec.log(
                f"{root}/trail",
                rr.LineStrips2D(
                    [self._trail(hist, msg.x, msg.y)],
                    colors=[(r, g, b, 150)],
                    radii=0.008,
                    draw_order=20.0,
                ),
            )
        if root == "world/human" and self.scenario.human is not None:
            r, g, b, _ = colour
            self.rec.log(
                "world/human/safe",
                rr.LineStrips2D(
                    [_circle(msg.x, msg.y, self.scenario.human.safe_distance)],
                    colors=[(r, g, b, 160)],
                    radii=0.005,
                    draw_order=21.0,
                ),
            )

    # -- plans --------------------------------------------------------------------------------
    def _on_plan(self, msg: Plan, wall: float | None) -> None:
        n = min(len(msg.xs), len(msg.ys))
        if n == 0:
            raise ValueError("plan without points")
        if len(msg.xs) != len(msg.ys):
            self.drops.drop("invalid", "Plan", f"xs/ys lengths {len(msg.xs)} != {len(msg.ys)}")
        self._at(msg.t0, msg.step, wall)
        pts = np.c_[msg.xs[:n], msg.ys[:n]]
        root = f"world/agents/{msg.agent}"
        colour = agent_colour(msg.agent)
        d = self.priority.get(msg.agent)
        self.rec.log(
            f"{root}/plan",
            rr.LineStrips2D(
                [pts],
                colors=[colour],
                radii=0.014,
                labels=[f"plan {msg.agent}"],
                show_labels=False,
                draw_order=25.0,
            ),
        )
        idx = list(range(0, n, self.tunnel_stride))
        if idx[-1] != n - 1:
            idx.append(n - 1)
        r = self.scenario.agent_safe
        self.rec.log(
            f"{root}/tunnel",
            rr.LineStrips2D(
                [_circle(float(pts[k, 0]), float(pts[k, 1]), r, 24) for k in idx],
                colors=[agent_colour(msg.agent, 70)],
                radii=0.004,
                labels=[f"δ={d}" if d is not None else f"agent {msg.agent}"],
                show_labels=False,
                draw_order=10.0,
            ),
        )

    # -- telemetry ----------------------------------------------------------------------------
    def group_of(self, agent_id: int, uid: str) -> str:
        """The Fig. 4 group of task ``uid`` of agent ``agent_id`` (see :func:`classify_task`)."""
        rec = self.tasks.get(agent_id, {}).get(uid)
        if rec is not None:
            return classify_task(rec, self.human_body)
        return classify_uid(uid)

    def _label_of(self, agent_id: int, uid: str) -> str:
        rec = self.tasks.get(agent_id, {}).get(uid)
        if rec is None:
            return uid
        label = rec.label or uid
        if not rec.hard:
            return f"{rec.kind}[{number(rec.window[0])},{number(rec.window[1])}] {label}"
        return label

    def higher_than(self, agent_id: int) -> list[int]:
        """The agents ``agent_id`` must avoid as it last reported: from its latest ``priority``
        event's order, else every agent whose telemetry δ is smaller."""
        order = self.order.get(agent_id)
        if order and agent_id in order:
            return order[: order.index(agent_id)]
        mine = self.priority.get(agent_id)
        if mine is None:
            return []
        return sorted(j for j, d in self.priority.items() if j != agent_id and d < mine)

    def _on_telemetry(self, msg: Telemetry, wall: float | None) -> None:
        self._at(msg.t, msg.step, wall)
        aid = msg.agent
        colour = agent_colour(aid)
        self.priority[aid] = msg.priority
        widths = {
            "soft_original": 1.5,
            "soft_human": 2.5,
            "hard_obstacle": 1.2,
            "hard_human": 2.0,
            "hard_agent": 2.0,
        }
        for uid, value in msg.cbf.items():
            if not math.isfinite(value):
                continue
            group = self.group_of(aid, uid)
            self._scalar(
                ["cbf", str(aid), group, uid],
                value,
                colour,
                f"{aid}: {self._label_of(aid, uid)}",
                widths.get(group, 1.5),
            )
        body = f"agent{aid}"
        for a in self.scenario.agents:
            if a.id == aid:
                body = a.body
        self._mark_violation(msg, body)
        for j in self.higher_than(aid):
            other = f"agent{j}"
            for a in self.scenario.agents:
                if a.id == j:
                    other = a.body
            try:
                pi = self._position_at(body, msg.t)
                pj = self._position_at(other, msg.t)
            except LookupError:
                continue
            h = agent_separation(pi, pj, self.scenario.agent_safe)
            self._scalar(
                ["cbf", str(aid), "hard_agent", f"agent{j}"],
                h,
                colour,
                f"{aid}: avoid agent {j}",
                2.0,
            )
        stats: list[tuple[str, float, bool]] = [
            ("solve_ms", msg.solve_ms, True),
            ("step_ms", msg.step_ms, msg.step_ms > 0.0),
            ("exchange_ms", msg.exchange_ms, msg.exchange_ms > 0.0),
            ("iterations", float(msg.iterations), True),
            ("eps_h", msg.eps_h, msg.eps_h >= 0.0),
            ("eps_s", msg.eps_s, msg.eps_s >= 0.0),
            ("m", msg.m, abs(msg.m) < _M_SENTINEL),
            ("priority", float(msg.priority), True),
            ("b_hard", msg.b_hard, msg.b_hard < _B_HARD_SENTINEL),
            ("hard_violation", float(msg.status == "hard_violation"), True),
        ]
        for name, value, ok in stats:
            if ok and math.isfinite(value):
                shade = colour if name != "eps_s" else agent_colour(aid, 150)
                self._scalar(["stats", str(aid), name], value, shade, f"agent {aid} {name}", 1.5)

    def _mark_violation(self, msg: Telemetry, body: str) -> None:
        """A red ring with the reason around the robot on a step that broke a hard constraint;
        cleared on its next step that did not."""
        path = f"world/agents/{msg.agent}/violation"
        if msg.status != "hard_violation":
            if msg.agent in self.violating:
                self.violating.discard(msg.agent)
                self.rec.log(path, rr.Clear(recursive=False))
            return
        hist = self.history.get(body)
        if not hist:
            return  # no pose of the robot yet: nothing to mark on the map
        _, x, y = hist[-1]
        self.violating.add(msg.agent)
        reason = msg.violation or "hard constraint broken"
        self.rec.log(
            path,
            rr.LineStrips2D(
                [_circle(x, y, 0.2, 32)],
                colors=[VIOLATION_COLOUR],
                radii=0.02,
                labels=[f"agent {msg.agent}: {reason}"],
                show_labels=True,
                draw_order=45.0,
            ),
        )

    # -- tasks --------------------------------------------------------------------------------
    def _on_tasks(self, msg: TaskList, wall: float | None) -> None:
        records = msg.tasks
        table = {r.uid or r.label: r for r in records}
        before = self.tasks.get(msg.agent)
        self.tasks[msg.agent] = table
        if before is not None and before.keys() == table.keys():
            return  # windows shifted, same tasks: nothing worth a log line
        self._at(msg.t, None, wall)
        n_hard = sum(1 for r in records if r.hard)
        text = f"agent {msg.agent} task list: {n_hard} hard, {len(records) - n_hard} soft"
        if before is not None:
            added = [self._label_of(msg.agent, u) for u in table if u not in before]
            gone = [u for u in before if u not in table]
            text += "".join(
                [
                    f"; added {', '.join(added)}" if added else "",
                    f"; removed {', '.join(gone)}" if gone else "",
                ]
            )
        self._text("log/events", text, "DEBUG")

    # -- commands -------------------------------------------------------------------------------
    def _on_command(self, msg: HumanCommand, wall: float | None) -> None:
        self._at(msg.t, None, wall)
        where = f" at ({msg.human[0]:.2f}, {msg.human[1]:.2f})" if msg.human else ""
        self._text(
            "log/commands",
            f"[{msg.command_id}] human{where} via {msg.issuer}: “{msg.text}”",
            "INFO",
        )

    def _on_ack(self, msg: Ack, wall: float | None) -> None:
        self._at(self.t, self.step, wall)
        event = AckSeen.of(msg, self.t)
        self._text("log/commands", event.describe(), event.level)

    def _on_bid(self, msg: Bid, wall: float | None) -> None:
        self._at(msg.t, None, wall)
        terms = ", ".join(f"{k}={number(v)}" for k, v in sorted(msg.terms.items()))
        self._text(
            "log/commands",
            f"[{msg.command_id}] agent {msg.agent} bids M={msg.m:.1f} (eq. 35: {terms})",
            "DEBUG",
        )

    def _on_clock(self, msg: Clock, wall: float | None) -> None:
        if msg.step < 0:
            self._at(max(self.t, msg.t), self.step, wall)
            if not self.mission_over:
                self._text("log/events", f"mission over at t={msg.t:.1f} s", "INFO")
            self.mission_over = True
            return
        self._at(msg.t, msg.step, wall)

    # -- events ---------------------------------------------------------------------------------
    def _on_event(self, msg: RunEvent, wall: float | None) -> None:
        self.log_event(msg, wall_time=wall)

    def log_event(self, event: RunEvent, *, wall_time: float | None = None) -> None:
        """Log one run event (an agent's event message, or an ``events.jsonl`` line read with
        :func:`protocol.events.from_record`) as a line of ``log/<its channel>`` at its level;
        events that change what the viewer draws update it too (:attr:`_EVENT_STATE`: a
        ``priority`` event sets the order used for the agent-avoidance CBFs)."""
        self._at(event.t, None, wall_time)
        update = self._EVENT_STATE.get(type(event))
        if update is not None:
            update(self, event)
        self._text(f"log/{event.channel}", event.describe(), event.level)

    def _on_priority(self, event: PriorityChanged) -> None:
        if event.agent is not None and event.order:
            self.order[event.agent] = list(event.order)

    _EVENT_STATE: ClassVar[dict[type[RunEvent], Callable[[FleetLogger, Any], None]]] = {
        PriorityChanged: _on_priority,
    }
    """Event kinds that update the viewer's state besides their log line."""

    _HANDLERS: ClassVar[dict[type, Any]] = {
        Pose: _on_pose,
        Plan: _on_plan,
        Telemetry: _on_telemetry,
        TaskList: _on_tasks,
        HumanCommand: _on_command,
        Ack: _on_ack,
        Bid: _on_bid,
        Clock: _on_clock,
        **dict.fromkeys(EVENT_TYPES.values(), _on_event),
    }


# -- recordings and sinks -----------------------------------------------------------------------


SCALAR_BATCH = 20
"""Points per column of a plotted series in a recording written to a file (the launcher's
``run.rrd``, a replay): ``FleetLogger(scalar_batch=...)``."""

VIEW_LOGS_PER_S = 40.0
"""Poses, plans and telemetry drawn per mission second over the whole fleet, per kind, when a
fleet is large (:func:`view_rate`)."""


def view_rate(n_agents: int, dt: float) -> float | None:
    """The ``max_rate`` (Hz per body or agent) of a live view of ``n_agents``: every message
    (None) while the fleet's step rate 1/Δt per agent stays within :data:`VIEW_LOGS_PER_S`,
    else that budget shared among the agents. Drawing a message costs the process that logs it
    0.2–2 ms of Python (Rerun's archetypes), so a 16-robot fleet at 10 Hz drawn in full takes
    most of a core; the run's artefacts (telemetry.jsonl, trajectories.csv) keep every one."""
    if n_agents <= 0 or dt <= 0 or n_agents / dt <= VIEW_LOGS_PER_S:
        return None
    return VIEW_LOGS_PER_S / n_agents


def recording_id_for(fleet: str) -> str:
    """The default Rerun recording id of fleet ``fleet``: every viewer of one fleet (and a
    replay saved with the same id) merges into one recording."""
    return f"stlfleet:{fleet}"


def make_recording(
    fleet: str = "stlfleet",
    recording_id: str | None = None,
    *,
    batcher_config: rr.ChunkBatcherConfig | None = None,
) -> rr.RecordingStream:
    """A fresh (non-global) recording stream, application id ``stlfleet``, recording id
    ``recording_id`` or :func:`recording_id_for` ``(fleet)``. Replays pass a ``batcher_config``
    with large batches: an ``.rrd`` of few big chunks loads much faster in a viewer."""
    return rr.RecordingStream(
        APPLICATION_ID,
        recording_id=recording_id or recording_id_for(fleet),
        batcher_config=batcher_config,
    )


def save_batcher_config() -> rr.ChunkBatcherConfig:
    """Batching for a recording that is only saved (nobody watches live): big chunks make a
    smaller ``.rrd`` that a viewer loads much faster (pass to :func:`make_recording`)."""
    return rr.ChunkBatcherConfig(flush_tick=timedelta(seconds=2), flush_num_bytes=16 << 20)


def attach_sinks(
    rec: rr.RecordingStream,
    scenario: Scenario,
    *,
    spawn: bool,
    serve: bool,
    save: str | None,
    grpc_port: int,
) -> str | None:
    """Attach the requested sinks to ``rec`` (any combination) and send the default blueprint
    of ``scenario``: ``save`` an ``.rrd`` file, ``serve`` a gRPC server on ``grpc_port``,
    ``spawn`` a native viewer (on ``grpc_port``, ``grpc_port + 1`` when also serving). Returns
    the URL of the gRPC server when serving. Raises what Rerun raises (port in use, no viewer).
    Flush and disconnect ``rec`` at the end so a saved file gets its footer."""
    blueprint = fleet_blueprint(scenario)
    sinks: list[Any] = []
    url = None
    if save:
        Path(save).parent.mkdir(parents=True, exist_ok=True)
        sinks.append(rr.FileSink(str(save)))
    if serve:
        server = rr.GrpcServerSink(port=grpc_port)
        url = server.uri
        sinks.append(server)
    if spawn:
        port = grpc_port + 1 if serve else grpc_port
        # the venv's `rerun` even when the venv is not on PATH (`.venv/bin/stlfleet view`)
        beside = Path(sys.executable).with_name("rerun")
        rr.spawn(
            port=port,
            connect=False,
            recording=rec,
            executable_path=str(beside) if beside.exists() else None,
        )
        sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{port}/proxy"))
    rec.set_sinks(*sinks, default_blueprint=blueprint)
    rec.send_blueprint(blueprint, make_active=True, make_default=True)
    return url


# -- the process --------------------------------------------------------------------------------


class FleetViewer:
    """The Zenoh-facing side of ``stlfleet view``: what to subscribe to, the key and sender
    checks, and the pump from the inbox to a :class:`FleetLogger`.

    :meth:`accept` takes one raw (key, payload) and is usable without a network (tests feed it
    garbage); :meth:`start` subscribes it to a :class:`ZenohBus`.
    """

    def __init__(self, logger: FleetLogger, keys: Keys) -> None:
        self.logger, self.keys = logger, keys
        self.drops = logger.drops
        self.inbox = Inbox(maxsize=100_000)
        self.presence: Inbox[tuple[str, bool]] = Inbox()
        self.received = 0

    def subscriptions(self) -> tuple[str, ...]:
        """The key expressions the viewer listens to (read-only: it never publishes)."""
        k = self.keys
        return (
            k.poses(),
            k.plans(),
            k.telemetries(),
            k.events(),
            k.all_tasks(),
            k.acks(),
            k.bids(),
            k.human_command(),
            k.clock(),
        )

    def start(self, bus: ZenohBus) -> None:
        """Subscribe to the fleet's keys and watch the agents' liveliness tokens."""
        for expr in self.subscriptions():
            bus.subscribe(expr, self.inbox.handler)
        bus.watch_liveliness(
            self.keys.alive_agents(), lambda key, alive: self.presence.put((key, alive))
        )

    def accept(self, key: str, payload: bytes) -> None:
        """Decode one payload, check it belongs on ``key``, log it."""
        self.received += 1
        msg = accept(self.keys, key, payload, self.drops, log=log)
        if msg is not None:
            self.logger.log(msg)

    def pump(self) -> None:
        """Log everything that arrived (presence changes first)."""
        for key, alive in self.presence.drain():
            j = self.keys.agent_id(key)
            if j is not None:
                self.logger.presence(j, alive)
        for key, payload in self.inbox.drain():
            self.accept(key, payload)


def _serve_notice(url: str) -> str:
    """What ``--serve`` prints: the URL for a native and a web viewer."""
    local = url.replace("0.0.0.0", "127.0.0.1")
    return (
        f"stlfleet view: serving the recording at {url} (every interface)\n"
        f"  native viewer: rerun {local}\n"
        f"  web viewer:    rerun --web-viewer {local}\n"
        "  from another machine: the same with this machine's address for 127.0.0.1"
    )


def _watch(
    viewer: FleetViewer, stop: threading.Event, duration: float | None, status_every: float = 10.0
) -> None:
    """Pump ``viewer`` until ``stop``, the end of the mission or ``duration`` wall seconds."""
    logger = viewer.logger
    deadline = None if duration is None else time.monotonic() + duration
    last_log = time.monotonic()
    while not stop.is_set():
        viewer.pump()
        if logger.mission_over:
            log.info("mission over: the viewer stops")
            break
        if deadline is not None and time.monotonic() >= deadline:
            log.info("viewer duration (%.1f s) reached", duration)
            break
        if time.monotonic() - last_log > status_every:
            log.info(
                "viewer: t=%.1f s, %d messages, %d dropped",
                logger.t,
                viewer.received,
                logger.drops.total,
            )
            last_log = time.monotonic()
        viewer.inbox.wait(0.05)
    viewer.pump()


def view_main(
    scenario: Scenario,
    *,
    fleet: str = "stlfleet",
    transport: TransportOptions | None = None,
    spawn: bool = False,
    serve: bool = False,
    save: str | None = None,
    stop: threading.Event | None = None,
    duration: float | None = None,
    grpc_port: int = 9876,
    recording_id: str | None = None,
) -> int:
    """Run the viewer: stream fleet ``fleet`` of ``scenario`` to Rerun.

    Sinks (any combination, at least one): ``spawn`` a native viewer (on ``grpc_port``, or
    ``grpc_port + 1`` when also serving), ``serve`` a gRPC server on ``grpc_port`` (its URL is
    printed: open it with ``rerun <url>`` or ``rerun --web-viewer <url>``), ``save`` to an
    ``.rrd`` file. The recording id is ``recording_id`` or derived from the fleet name.

    Stops on SIGINT/SIGTERM/SIGHUP (when run on the main thread), when ``stop`` is set, after
    ``duration`` wall seconds, or when the fleet clock announces the end of the mission
    (step −1). Returns 0, or 2 for a bad fleet name or sink choice.
    """
    try:
        keys = Keys(fleet)
    except ValueError as exc:
        log.error("%s", exc)
        return 2
    if not (spawn or serve or save):
        log.error("nothing to do: give at least one of --spawn, --serve, --save FILE.rrd")
        return 2
    stop = stop or threading.Event()
    with stop_on_signals(stop, name="viewer"):
        # saving only: nobody watches live, so batch into big chunks (a smaller, faster .rrd)
        batcher = save_batcher_config() if save and not (spawn or serve) else None
        rec = make_recording(fleet, recording_id, batcher_config=batcher)
        try:
            try:
                url = attach_sinks(
                    rec, scenario, spawn=spawn, serve=serve, save=save, grpc_port=grpc_port
                )
            except Exception as exc:  # a port in use, no viewer to spawn, an unwritable file
                log.error("cannot open the Rerun sinks: %s: %s", type(exc).__name__, exc)
                return 2
            if url:
                print(_serve_notice(url), flush=True)
            if save:
                log.info("saving the recording to %s", save)
            logger = FleetLogger(
                scenario, rec, max_rate=view_rate(len(scenario.agents), scenario.dt)
            )
            with ZenohBus(transport or TransportOptions()) as bus:
                viewer = FleetViewer(logger, keys)
                viewer.start(bus)
                log.info("viewer up on fleet %r (read-only)", keys.fleet)
                _watch(viewer, stop, duration)
            if logger.drops.total:
                log.info("dropped messages: %s", logger.drops.counts())
            log.info("viewer logged %s", dict(logger.counts))
        finally:
            # bounded: a spawned viewer that was closed (or never came up) must not hang the exit
            try:
                rec.flush(timeout_sec=FLUSH_TIMEOUT)
            except RuntimeError as exc:  # "Flush timed out": a sink that nobody reads
                log.warning("the Rerun sinks did not take everything: %s", exc)
            rec.disconnect()
    return 0
