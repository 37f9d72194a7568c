"""Scenarios that cannot be run safely, and goals no robot can reach, found before anything moves.

A scenario can be well-formed and still impossible: a robot that starts on a pole or inside
another robot's safe distance breaks a hard task (eq. 24, 38) at t = 0, a shelf that lies inside
a pole's clearance can never be reached with the margin γ∞ of its reach CBF (eq. 6, 39), and a
shelf sealed off by poles has no collision-free path to it. :func:`scenario_problems` lists every
such problem of a :class:`~planner.scenario.Scenario` as a
:class:`~planner.scenario.ScenarioError` naming its field (``agents[0].start``,
``places[4].center``, ``agents[1].tasks[2].place``); :func:`~planner.scenario.parse_scenario`
refuses a scenario that has any. :func:`place_problem` is the same check for one goal disc (a
commanded place, point or the human's position), for the console and the agents.

A goal disc (centre c, radius r) is *clear* when some point at least γ∞ = ``cbf.gamma_inf_reach``
(at most r/2) inside it keeps ``clearance + cbf.gamma_inf_avoid`` from every obstacle and lies in
the arena's inner rectangle (the wall margin). The disc is sampled: its centre and rings of
points out to r − γ∞. Reachability uses the visibility-graph road map of
:mod:`planner.guidance` over the inner rectangle with the obstacles' clearance discs. The tracked
person is not an obstacle here: they move, and a goal centred on them is meant to be approached.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from stlfleet.planner.guidance import Disc, roadmap_for
from stlfleet.planner.scenario import Obstacle, Scenario, ScenarioError
from stlfleet.planner.stl import Task

__all__ = ["obstacle_discs", "place_problem", "scenario_problems", "unreachable_reason"]

_RINGS = 6
"""Rings of sample points in a goal disc (ring k has 8k points), besides its centre."""
_EPS = 1e-9


def obstacle_discs(sc: Scenario) -> tuple[Disc, ...]:
    """The obstacles as road-map discs: centre, clearance (eq. 38), name."""
    return tuple(Disc(o.center, o.clearance, o.name) for o in sc.obstacles)


def _pt(p: Sequence[float]) -> str:
    return f"({p[0]:g}, {p[1]:g})"


def _names(obstacles: Sequence[Obstacle]) -> str:
    if len(obstacles) == 1:
        o = obstacles[0]
        return f"{o.name}'s {o.clearance:g} m clearance"
    listed = ", ".join(f"{o.name} ({o.clearance:g} m)" for o in obstacles)
    return f"the clearances of {listed}"


def _inset(sc: Scenario, radius: float) -> float:
    """How far inside a goal disc of ``radius`` the robot must get (γ∞, at most half of it)."""
    return min(sc.cbf.gamma_inf_reach, radius / 2.0)


def _samples(centre: Sequence[float], radius: float) -> np.ndarray:
    """The centre and ``_RINGS`` rings of points of the disc, out to ``radius``; shape (n, 2)."""
    pts = [np.asarray(centre, dtype=float)[None, :]]
    for k in range(1, _RINGS + 1):
        ang = 2.0 * math.pi * np.arange(8 * k) / (8 * k)
        ring = radius * k / _RINGS * np.stack([np.cos(ang), np.sin(ang)], axis=1)
        pts.append(pts[0] + ring)
    return np.concatenate(pts)


def _in_inner(sc: Scenario, p: np.ndarray) -> np.ndarray:
    x0, y0, x1, y1 = sc.arena.inner
    x, y = p[..., 0], p[..., 1]
    return (x >= x0 - _EPS) & (x <= x1 + _EPS) & (y >= y0 - _EPS) & (y <= y1 + _EPS)


def _has_room(sc: Scenario) -> bool:
    """Whether the wall margin leaves an inner rectangle of positive size."""
    x0, y0, x1, y1 = sc.arena.inner
    return x0 < x1 and y0 < y1


def _covered_by(sc: Scenario, p: np.ndarray, o: Obstacle) -> np.ndarray:
    keep = o.clearance + sc.cbf.gamma_inf_avoid
    return np.linalg.norm(p - np.asarray(o.center, dtype=float), axis=-1) < keep - _EPS


def _inside_problem(sc: Scenario, centre: Sequence[float], radius: float) -> str | None:
    """Why no point of the goal disc is clear (obstacles, walls), or None if one is."""
    pts = _samples(centre, radius - _inset(sc, radius))
    inner = _in_inner(sc, pts)
    covered = [(o, _covered_by(sc, pts, o)) for o in sc.obstacles]
    clear = inner.copy()
    for _, mask in covered:
        clear &= ~mask
    if clear.any():
        return None
    blocking = [o for o, mask in covered if (mask & inner).any()]
    disc = f"the disc {_pt(centre)} r = {radius:g} m"
    if not blocking:
        x0, y0, x1, y1 = sc.arena.inner
        return (
            f"{disc} lies outside the arena's inner rectangle [{x0:g}, {x1:g}] × "
            f"[{y0:g}, {y1:g}] m (wall_margin {sc.arena.wall_margin:g})"
        )
    return (
        f"{disc} lies inside {_names(blocking)}: no point {_inset(sc, radius):g} m inside it is "
        f"{sc.cbf.gamma_inf_avoid:g} m clear of every obstacle clearance and within the walls"
    )


def _reachable(
    sc: Scenario, start: Sequence[float], centre: Sequence[float], radius: float
) -> bool:
    if not _has_room(sc):
        return False
    roadmap = roadmap_for(sc.arena.inner, obstacle_discs(sc))
    goal_radius = radius - _inset(sc, radius)
    return bool(roadmap.reachable((float(start[0]), float(start[1])), centre, goal_radius))


def unreachable_reason(where: str, centre: Sequence[float], radius: float) -> str:
    """The reason :func:`place_problem` gives for a goal disc no path reaches from ``where``
    (a point, or e.g. "agent 1 at (0.50, 2.30), agent 2 at (0.50, 0.90)")."""
    return (
        f"unreachable from {where}: no collision-free path around the obstacles' clearances "
        f"reaches the disc {_pt(centre)} r = {radius:g} m"
    )


def _unreachable(start: Sequence[float], centre: Sequence[float], radius: float) -> str:
    return unreachable_reason(f"({start[0]:.2f}, {start[1]:.2f})", centre, radius)


def place_problem(
    sc: Scenario,
    centre: Sequence[float],
    radius: float,
    *,
    start: Sequence[float] | None = None,
) -> str | None:
    """Why a robot cannot be sent to the goal disc (``centre``, ``radius``) m: it lies inside an
    obstacle's clearance (or outside the walls), or — if ``start`` (x, y) is given — no
    collision-free path leads there from ``start``. None when the goal is fine."""
    why = _inside_problem(sc, centre, radius)
    if why is None and start is not None and not _reachable(sc, start, centre, radius):
        why = _unreachable(start, centre, radius)
    return why


def _start_problems(sc: Scenario) -> list[tuple[int, str]]:
    """(agent index, message) for every start pose that breaks a hard rule at t = 0."""
    out: list[tuple[int, str]] = []
    x0, y0, x1, y1 = sc.arena.inner
    human = None if sc.human is None else sc.human.position(0.0)
    for i, a in enumerate(sc.agents):
        p = np.asarray(a.start[:2], dtype=float)
        where = _pt(p)
        found: list[str] = []
        if not _in_inner(sc, p):
            found.append(
                f"{where} is outside the arena's inner rectangle [{x0:g}, {x1:g}] × "
                f"[{y0:g}, {y1:g}] m (wall_margin {sc.arena.wall_margin:g})"
            )
        for o in sc.obstacles:
            d = math.dist(p, o.center)
            if d < o.clearance - _EPS:
                found.append(
                    f"{where} is {d:.3f} m from {o.name}, inside its {o.clearance:g} m clearance"
                )
        for b in sc.agents[:i]:
            d = math.dist(p, b.start[:2])
            if d < sc.agent_safe - _EPS:
                found.append(
                    f"{d:.3f} m from agent {b.id}'s start, closer than agent_safe_distance "
                    f"{sc.agent_safe:g}"
                )
        if human is not None and sc.human is not None:
            d = math.dist(p, human)
            if d < sc.human.safe_distance - _EPS:
                found.append(
                    f"{where} is {d:.3f} m from the person at t = 0 {_pt(human)}, inside "
                    f"human.safe_distance {sc.human.safe_distance:g}"
                )
        out += [(i, message) for message in found]
    return out


def _static_reach(task: Task) -> bool:
    return task.predicate.kind == "reach" and task.predicate.body is None


def _task_field(sc: Scenario, task: Task) -> str:
    """``place`` for a task on a named place (with its centre), ``center`` for coordinates."""
    place = sc.places.get(task.label)
    same = place is not None and tuple(place.center) == tuple(task.predicate.center)
    return "place" if same else "center"


def scenario_problems(sc: Scenario) -> list[ScenarioError]:
    """Every reason the scenario cannot be run safely, each naming its field: start poses on an
    obstacle, inside another agent's or the person's safe distance or outside the walls; places
    and task goals inside an obstacle's clearance; task goals and places no robot can reach."""
    src = sc.source
    if not _has_room(sc):
        a = sc.arena
        return [
            ScenarioError(
                "arena.wall_margin",
                f"{a.wall_margin:g} m leaves no room for a robot in the {a.width:g} × "
                f"{a.height:g} m arena",
                src,
            )
        ]
    at_start = _start_problems(sc)
    problems = [ScenarioError(f"agents[{i}].start", message, src) for i, message in at_start]
    bad_starts = {i for i, _ in at_start}

    bad_places: set[str] = set()
    for k, place in enumerate(sc.places.values()):
        why = _inside_problem(sc, place.center, place.radius)
        if why is not None:
            bad_places.add(place.name)
            problems.append(ScenarioError(f"places[{k}].center", f"{place.name}: {why}", src))

    starts = [a for i, a in enumerate(sc.agents) if i not in bad_starts]
    if starts:
        for k, place in enumerate(sc.places.values()):
            if place.name in bad_places:
                continue
            if not any(_reachable(sc, a.start, place.center, place.radius) for a in starts):
                problems.append(
                    ScenarioError(
                        f"places[{k}].center",
                        f"{place.name} is unreachable from every agent's start: no "
                        "collision-free path around the obstacles' clearances reaches it",
                        src,
                    )
                )

    for i, a in enumerate(sc.agents):
        for k, task in enumerate(a.tasks):
            if not _static_reach(task):
                continue
            field = f"agents[{i}].tasks[{k}].{_task_field(sc, task)}"
            centre, radius = task.predicate.center, task.predicate.radius
            on_place = field.endswith(".place")
            if on_place and task.label in bad_places and radius == sc.places[task.label].radius:
                continue  # reported once, under places[k].center
            why = _inside_problem(sc, centre, radius)
            if why is None and i not in bad_starts and not _reachable(sc, a.start, centre, radius):
                why = _unreachable(a.start, centre, radius)
            if why is not None:
                problems.append(ScenarioError(field, f"{task.label}: {why}", src))
    return problems
