"""Scenario files: arena, static obstacles (eq. 38), named places (eq. 39), agents with their
start poses, dynamics and task lists (eq. 19–20), the tracked human, scripted human commands,
the communication graph (section III-C) and the NMPC / CBF / priority settings — one TOML format.

A bad file raises :class:`ScenarioError` naming the field (``agents[2].tasks[0].place``).
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from stlfleet.planner.cbf import CbfParams
from stlfleet.planner.commands import CommandDefaults
from stlfleet.planner.nmpc import HPIPM_MODES, SOFT_ROOMS, NmpcConfig
from stlfleet.planner.prediction import PREDICTORS, PredictorParams
from stlfleet.planner.priority import PriorityWeights
from stlfleet.planner.safety import METHOD_MODES, MethodConfig
from stlfleet.planner.stl import Predicate, Task


class ScenarioError(ValueError):
    """A scenario file or table that cannot be used; ``field`` is the dotted path of the problem."""

    def __init__(self, field_path: str, message: str, source: str = "") -> None:
        self.field = field_path
        self.message = message
        self.source = source
        where = f"{source}: " if source else ""
        super().__init__(f"{where}{field_path}: {message}")


@dataclass(frozen=True)
class Arena:
    """A rectangle [0, width] × [0, height] in metres; robot centres keep ``wall_margin`` inside."""

    width: float
    height: float
    wall_margin: float = 0.1

    @property
    def inner(self) -> tuple[float, float, float, float]:
        m = self.wall_margin
        return (m, m, self.width - m, self.height - m)

    def contains(self, x: float, y: float, margin: float = 0.0) -> bool:
        return -margin <= x <= self.width + margin and -margin <= y <= self.height + margin


@dataclass(frozen=True)
class Obstacle:
    """A static obstacle (a pole) that every robot keeps ``clearance`` metres from (eq. 38)."""

    name: str
    center: tuple[float, float]
    clearance: float


@dataclass(frozen=True)
class Place:
    """A named goal region (a shelf): centre and radius in metres (eq. 39)."""

    name: str
    center: tuple[float, float]
    radius: float


@dataclass(frozen=True)
class AgentSpec:
    id: int
    start: tuple[float, float, float]
    dynamics: str
    u_max: tuple[float, ...]
    tasks: tuple[Task, ...]

    @property
    def body(self) -> str:
        return f"agent{self.id}"


@dataclass(frozen=True)
class HumanSpec:
    """The tracked human: piecewise-linear path through (t, x, y) waypoints, held after the last.

    ``safe_distance`` is the standing hard rule "all agents avoid collision with the human"
    (the paper's hidden command HC3); ``predictor`` is how agents extrapolate the person over the
    horizon ("constant_position" as in the paper, or "constant_velocity", ``planner.prediction``)
    and ``prediction`` its settings (velocity window, standing speed, radius growth).
    """

    path: tuple[tuple[float, float, float], ...]
    safe_distance: float = 0.35
    predictor: str = "constant_position"
    body: str = "human"
    prediction: PredictorParams = field(default_factory=PredictorParams)

    def position(self, t: float) -> np.ndarray:
        p = np.asarray(self.path, dtype=float)
        return np.array([np.interp(t, p[:, 0], p[:, 1]), np.interp(t, p[:, 0], p[:, 2])])


@dataclass(frozen=True)
class ScriptedCommand:
    t: float
    text: str


@dataclass(frozen=True)
class Communication:
    """The graph G of section III-C: "complete", explicit undirected ``edges``, or ``radius``.

    A radius graph links two robots within ``radius`` of each other, as motion capture sees
    them; a link holds until they are :data:`LINK_HYSTERESIS` farther apart, so that a pair at
    the rim does not flicker in and out. An agent listens to a robot's M-values from
    ``radius + listen_margin`` on: a robot that comes near has been heard for a few steps when it
    links, so its M-value of the step is in. A robot that is not a neighbour is avoided as the
    disc of what it can reach (``agents.node``); with ``radius`` ≥ 2·v_max·T + d_safe that disc
    cannot bind within the horizon, so what the graph leaves out costs nothing."""

    kind: str = "complete"
    edges: tuple[tuple[int, int], ...] = ()
    radius: float = math.inf
    listen_margin: float = 0.5

    def linked(
        self,
        i: int,
        j: int,
        pi: Sequence[float] | None = None,
        pj: Sequence[float] | None = None,
        was: bool = False,
    ) -> bool:
        """Whether i and j are neighbours, at positions ``pi`` and ``pj`` for a radius graph
        (``was``: they were linked the step before)."""
        if i == j:
            return False
        if self.kind == "complete":
            return True
        if self.kind == "edges":
            return (i, j) in self.edges or (j, i) in self.edges
        if pi is None or pj is None:
            return False
        return math.dist(pi[:2], pj[:2]) <= self.radius + (LINK_HYSTERESIS if was else 0.0)

    def heard(
        self, pi: Sequence[float] | None, pj: Sequence[float] | None, was: bool = False
    ) -> bool:
        """Radius graph: whether an agent at ``pi`` listens to the M-values of the robot at
        ``pj`` (``was``: it listened already). A robot whose place is not known is heard."""
        if self.kind != "radius" or pi is None or pj is None:
            return True
        reach = self.radius + self.listen_margin + (LINK_HYSTERESIS if was else 0.0)
        return math.dist(pi[:2], pj[:2]) <= reach


LINK_HYSTERESIS = 0.2
"""m: how much farther apart than the radius two linked robots (or a robot listened to) move
before the link (or the listening) ends."""


OPEN_ENDED_DURATION = 86_400.0
"""s: the duration of a scenario that gives none, an open-ended mission (a day): it runs in real
time until it is ended, and its standing hard tasks (obstacles, the person) cover it."""


@dataclass(frozen=True)
class Scenario:
    name: str
    duration: float
    arena: Arena
    obstacles: tuple[Obstacle, ...]
    places: Mapping[str, Place]
    agents: tuple[AgentSpec, ...]
    human: HumanSpec | None
    commands: tuple[ScriptedCommand, ...]
    communication: Communication
    nmpc: NmpcConfig
    cbf: CbfParams
    priority: PriorityWeights
    defaults: CommandDefaults
    agent_safe: float = 0.4
    source: str = ""
    method: MethodConfig = field(default_factory=MethodConfig)

    def with_method(self, mode: str) -> Scenario:
        """The same scenario run with ``mode`` (``"safe"`` or ``"paper"``, see MethodConfig)."""
        return replace(self, method=MethodConfig.for_mode(mode))

    @property
    def dt(self) -> float:
        return self.nmpc.dt

    @property
    def steps(self) -> int:
        return round(self.duration / self.nmpc.dt)

    @property
    def open_ended(self) -> bool:
        """True when the mission has no end of its own (:data:`OPEN_ENDED_DURATION`)."""
        return self.duration >= OPEN_ENDED_DURATION

    def agent(self, agent_id: int) -> AgentSpec:
        for a in self.agents:
            if a.id == agent_id:
                return a
        raise KeyError(f"scenario {self.name!r} has no agent {agent_id}")

    @property
    def agent_ids(self) -> tuple[int, ...]:
        return tuple(a.id for a in self.agents)

    def place_table(self) -> dict[str, tuple[tuple[float, float], float]]:
        return {name: (p.center, p.radius) for name, p in self.places.items()}

    def obstacle_tasks(self, horizon_end: float) -> tuple[Task, ...]:
        """G_[0,T](‖p − p_ob,k‖ − clearance ≥ 0) for every obstacle (eq. 38), hard."""
        return tuple(
            Task(
                "G",
                Predicate("avoid", o.center, o.clearance),
                0.0,
                horizon_end,
                hard=True,
                origin="scenario",
                label=o.name,
                uid=f"obstacle:{o.name}",
            )
            for o in self.obstacles
        )

    def human_task(self, horizon_end: float) -> tuple[Task, ...]:
        """The standing hard rule: every agent avoids the tracked human (HC3 of section V)."""
        if self.human is None:
            return ()
        start = tuple(float(v) for v in self.human.position(0.0))
        pred = Predicate(
            "avoid", (start[0], start[1]), self.human.safe_distance, body=self.human.body
        )
        return (
            Task(
                "G",
                pred,
                0.0,
                horizon_end,
                hard=True,
                origin="scenario",
                label="human",
                uid="human:avoid",
            ),
        )

    def mission_end(self) -> float:
        """The latest deadline of any scenario task (before any human command)."""
        return max((t.b for a in self.agents for t in a.tasks), default=0.0)


# --- reading --------------------------------------------------------------------------------


class _Table:
    """Strict reader of one TOML table: typed getters, and unknown keys are errors."""

    def __init__(self, data: Any, path: str, source: str) -> None:
        if not isinstance(data, dict):
            raise ScenarioError(
                path or "<root>", f"expected a table, got {type(data).__name__}", source
            )
        self.data, self.path, self.source, self.used = data, path, source, set()

    def sub(self, key: str) -> str:
        return f"{self.path}.{key}" if self.path else key

    def err(self, key: str, message: str) -> ScenarioError:
        return ScenarioError(self.sub(key), message, self.source)

    def has(self, key: str) -> bool:
        return key in self.data

    def raw(self, key: str, default: Any = ...) -> Any:
        self.used.add(key)
        if key not in self.data:
            if default is ...:
                raise self.err(key, "is required")
            return default
        return self.data[key]

    def number(
        self, key: str, default: Any = ..., *, lo: float | None = None, positive: bool = False
    ) -> float:
        v = self.raw(key, default)
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise self.err(key, f"expected a number, got {v!r}")
        v = float(v)
        if not math.isfinite(v):
            raise self.err(key, f"must be finite, got {v}")
        if positive and v <= 0:
            raise self.err(key, f"must be > 0, got {v:g}")
        if lo is not None and v < lo:
            raise self.err(key, f"must be ≥ {lo:g}, got {v:g}")
        return v

    def integer(self, key: str, default: Any = ..., *, lo: int | None = None) -> int:
        v = self.raw(key, default)
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.err(key, f"expected an integer, got {v!r}")
        if lo is not None and v < lo:
            raise self.err(key, f"must be ≥ {lo}, got {v}")
        return v

    def string(self, key: str, default: Any = ..., choices: Sequence[str] | None = None) -> str:
        v = self.raw(key, default)
        if not isinstance(v, str):
            raise self.err(key, f"expected a string, got {v!r}")
        if choices is not None and v not in choices:
            raise self.err(key, f"must be one of {', '.join(map(repr, choices))}, got {v!r}")
        return v

    def boolean(self, key: str, default: Any = ...) -> bool:
        v = self.raw(key, default)
        if not isinstance(v, bool):
            raise self.err(key, f"expected true or false, got {v!r}")
        return v

    def vector(self, key: str, n: int | None = None, default: Any = ...) -> tuple[float, ...]:
        v = self.raw(key, default)
        if not isinstance(v, list | tuple) or (n is not None and len(v) != n):
            want = f"{n} numbers" if n else "a list of numbers"
            raise self.err(key, f"expected {want}, got {v!r}")
        out = []
        for i, x in enumerate(v):
            if isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x):
                raise ScenarioError(
                    f"{self.sub(key)}[{i}]", f"expected a finite number, got {x!r}", self.source
                )
            out.append(float(x))
        return tuple(out)

    def tables(self, key: str) -> list[_Table]:
        v = self.raw(key, [])
        if not isinstance(v, list):
            raise self.err(key, f"expected an array of tables, got {type(v).__name__}")
        return [_Table(item, f"{self.sub(key)}[{i}]", self.source) for i, item in enumerate(v)]

    def table(self, key: str) -> _Table:
        return _Table(self.raw(key, {}), self.sub(key), self.source)

    def finish(self) -> None:
        extra = sorted(set(self.data) - self.used)
        if extra:
            raise self.err(
                extra[0], f"unknown field (known here: {', '.join(sorted(self.used)) or 'none'})"
            )


def _dataclass_from(cls: type, t: _Table) -> Any:
    """Fill a settings dataclass of numbers/strings from a table; unknown keys are errors."""
    kwargs: dict[str, Any] = {}
    for f in fields(cls):
        if f.name not in t.data:
            continue
        default = getattr(cls(), f.name)
        if isinstance(default, bool):
            kwargs[f.name] = t.boolean(f.name)
        elif isinstance(default, int):
            kwargs[f.name] = t.integer(f.name, lo=0)
        elif isinstance(default, float):
            kwargs[f.name] = t.number(f.name)
        else:
            kwargs[f.name] = t.string(f.name)
    t.finish()
    return cls(**kwargs)


def _task(t: _Table, places: Mapping[str, Place], agent_id: int) -> Task:
    op = t.string("op", choices=("F", "G"))
    kind = t.string("kind", "reach", choices=("reach", "avoid"))
    a, b = t.vector("window", 2)
    if not 0 <= a <= b:
        raise t.err("window", f"needs 0 ≤ a ≤ b, got [{a:g}, {b:g}]")
    if t.has("place"):
        name = t.string("place")
        if name not in places:
            known = ", ".join(sorted(places)) or "none"
            raise t.err("place", f"unknown place {name!r} (known: {known})")
        centre, radius, label = places[name].center, places[name].radius, name
        if t.has("radius"):
            radius = t.number("radius", positive=True)
    else:
        c = t.vector("center", 2)
        centre, radius, label = (
            (c[0], c[1]),
            t.number("radius", positive=True),
            f"({c[0]:g}, {c[1]:g})",
        )
    hard = t.boolean("hard", False)
    t.finish()
    return Task(
        op, Predicate(kind, centre, radius), a, b, hard=hard, origin="scenario", label=label
    )


def parse_scenario(data: Mapping[str, Any], source: str = "") -> Scenario:
    """Build a :class:`Scenario` from a parsed TOML document."""
    root = _Table(dict(data), "", source)
    meta = root.table("scenario")
    name = meta.string("name", Path(source).stem if source else "scenario")
    duration = meta.number("duration", OPEN_ENDED_DURATION, positive=True)
    agent_safe = meta.number("agent_safe_distance", 0.4, positive=True)
    meta.finish()

    at = root.table("arena")
    w, h = at.vector("size", 2)
    if w <= 0 or h <= 0:
        raise at.err("size", f"must be positive, got [{w:g}, {h:g}]")
    arena = Arena(w, h, at.number("wall_margin", 0.1, lo=0.0))
    at.finish()

    obstacles = []
    for ot in root.tables("obstacles"):
        c = ot.vector("center", 2)
        if not arena.contains(*c):
            raise ot.err("center", f"({c[0]:g}, {c[1]:g}) is outside the {w:g} × {h:g} m arena")
        obstacles.append(
            Obstacle(
                ot.string("name", f"pole {len(obstacles) + 1}"),
                (c[0], c[1]),
                ot.number("clearance", positive=True),
            )
        )
        ot.finish()

    places: dict[str, Place] = {}
    for pt in root.tables("places"):
        pname = pt.string("name")
        if pname in places:
            raise pt.err("name", f"duplicate place {pname!r}")
        c = pt.vector("center", 2)
        if not arena.contains(*c):
            raise pt.err("center", f"({c[0]:g}, {c[1]:g}) is outside the {w:g} × {h:g} m arena")
        places[pname] = Place(pname, (c[0], c[1]), pt.number("radius", 0.2, positive=True))
        pt.finish()

    agents = []
    for agt in root.tables("agents"):
        aid = agt.integer("id", lo=1)
        if any(a.id == aid for a in agents):
            raise agt.err("id", f"duplicate agent id {aid}")
        start = agt.vector("start", 3)
        if not arena.contains(start[0], start[1]):
            raise agt.err("start", f"({start[0]:g}, {start[1]:g}) is outside the arena")
        dyn = agt.string("dynamics", "unicycle", choices=("unicycle", "single_integrator"))
        u_max = agt.vector("u_max", 2, (0.5, 0.5))
        if min(u_max) <= 0:
            raise agt.err("u_max", "input bounds must be positive")
        tasks = []
        for k, tt in enumerate(agt.tables("tasks")):
            task = _task(tt, places, aid)
            tasks.append(replace(task, uid=f"a{aid}:s{k}"))
        agt.finish()
        agents.append(AgentSpec(aid, (start[0], start[1], start[2]), dyn, u_max, tuple(tasks)))
    if not agents:
        raise ScenarioError("agents", "at least one agent is required", source)

    human = None
    if root.has("human"):
        ht = root.table("human")
        raw = ht.raw("path")
        if not isinstance(raw, list) or not raw:
            raise ht.err("path", "expected a non-empty list of [t, x, y] waypoints")
        path = []
        for i, wp in enumerate(raw):
            if not (
                isinstance(wp, list)
                and len(wp) == 3
                and all(
                    isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
                    for v in wp
                )
            ):
                raise ScenarioError(
                    f"human.path[{i}]", f"expected [t, x, y] of finite numbers, got {wp!r}", source
                )
            if path and wp[0] <= path[-1][0]:
                raise ScenarioError(f"human.path[{i}]", "waypoint times must increase", source)
            if not arena.contains(wp[1], wp[2]):
                raise ScenarioError(
                    f"human.path[{i}]", f"({wp[1]:g}, {wp[2]:g}) is outside the arena", source
                )
            path.append((float(wp[0]), float(wp[1]), float(wp[2])))
        human = HumanSpec(
            tuple(path),
            ht.number("safe_distance", 0.35, positive=True),
            ht.string("predictor", "constant_position", choices=PREDICTORS),
            prediction=PredictorParams(
                window=ht.number("track_window", 0.5, positive=True),
                standing_speed=ht.number("standing_speed", 0.05, lo=0.0),
                growth=ht.number("radius_growth", 0.05, lo=0.0),
                growth_max=ht.number("radius_growth_max", 0.15, lo=0.0),
            ),
        )
        ht.finish()

    ids = {a.id for a in agents}
    cmds = []
    for ct in root.tables("commands"):
        cmds.append(ScriptedCommand(ct.number("t", lo=0.0), ct.string("text")))
        ct.finish()

    comm_t = root.table("communication")
    kind = comm_t.string("graph", "complete", choices=("complete", "edges", "radius"))
    edges: list[tuple[int, int]] = []
    if kind == "edges":
        raw_edges = comm_t.raw("edges")
        if not isinstance(raw_edges, list):
            raise comm_t.err("edges", "expected a list of [i, j] pairs")
        for i, e in enumerate(raw_edges):
            if not (
                isinstance(e, list)
                and len(e) == 2
                and all(isinstance(v, int) and not isinstance(v, bool) and v in ids for v in e)
            ):
                raise ScenarioError(
                    f"communication.edges[{i}]", f"expected [i, j] of agent ids, got {e!r}", source
                )
            edges.append((e[0], e[1]))
    radius = comm_t.number("radius", positive=True) if kind == "radius" else math.inf
    margin = Communication.listen_margin  # the default; a radius graph may set its own
    if kind == "radius":
        margin = comm_t.number("listen_margin", margin, lo=0.0)
    comm_t.finish()

    nmpc = _dataclass_from(NmpcConfig, root.table("nmpc"))
    if nmpc.dt <= 0 or nmpc.horizon < 2:
        raise ScenarioError("nmpc", "dt must be > 0 and horizon ≥ 2", source)
    if nmpc.solver not in ("fatrop", "ipopt"):
        raise ScenarioError(
            "nmpc.solver", f"must be 'fatrop' or 'ipopt', got {nmpc.solver!r}", source
        )
    for setting in ("hpipm_res_m", "hpipm_mu0"):
        if not getattr(nmpc, setting) > 0:
            value = getattr(nmpc, setting)
            raise ScenarioError(f"nmpc.{setting}", f"must be > 0, got {value!r}", source)
    for setting, choices in (("hpipm_mode", HPIPM_MODES), ("soft_room", SOFT_ROOMS)):
        value = getattr(nmpc, setting)
        if value not in choices:
            raise ScenarioError(
                f"nmpc.{setting}", f"must be one of {', '.join(choices)}, got {value!r}", source
            )
    mt = root.table("method")
    mode = mt.string("mode", "safe", choices=METHOD_MODES)
    overrides: dict[str, Any] = {}
    for f in fields(MethodConfig):
        if f.name != "mode" and mt.has(f.name):
            if f.name == "two_way_stages":
                overrides[f.name] = mt.integer(f.name, lo=0)
            elif f.name == "rank_hysteresis":
                overrides[f.name] = mt.number(f.name, lo=0.0)
            else:
                overrides[f.name] = mt.boolean(f.name)
    mt.finish()
    method = MethodConfig.for_mode(mode, **overrides)
    cbf = _dataclass_from(CbfParams, root.table("cbf"))
    prio = _dataclass_from(PriorityWeights, root.table("priority"))
    defaults = _dataclass_from(CommandDefaults, root.table("commands_defaults"))
    root.finish()

    # slot capacities follow the scenario: every obstacle, the human, two tunnel slots per other
    # agent, and room for hard tasks from human commands
    n_hard = len(obstacles) + (1 if human else 0) + 2 * (len(agents) - 1) + 4
    nmpc = replace(nmpc, n_hard=max(nmpc.n_hard, n_hard))
    sc = Scenario(
        name=name,
        duration=duration,
        arena=arena,
        obstacles=tuple(obstacles),
        places=places,
        agents=tuple(agents),
        human=human,
        commands=tuple(sorted(cmds, key=lambda c: c.t)),
        communication=Communication(kind, tuple(edges), radius, margin),
        nmpc=nmpc,
        cbf=cbf,
        priority=prio,
        defaults=defaults,
        agent_safe=agent_safe,
        source=source,
        method=method,
    )
    from stlfleet.planner.validation import scenario_problems  # validation imports this module

    problems = scenario_problems(sc)
    if problems:
        also = "".join(f"\n  also {p.field}: {p.message}" for p in problems[1:])
        raise ScenarioError(problems[0].field, problems[0].message + also, source)
    return sc


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario TOML file."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ScenarioError("<file>", f"cannot read: {exc.strerror}", str(p)) from exc
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError("<toml>", str(exc), str(p)) from exc
    return parse_scenario(data, str(p))


__all__ = [
    "OPEN_ENDED_DURATION",
    "AgentSpec",
    "Arena",
    "Communication",
    "HumanSpec",
    "Obstacle",
    "Place",
    "Scenario",
    "ScenarioError",
    "ScriptedCommand",
    "load_scenario",
    "parse_scenario",
]
