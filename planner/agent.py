"""One agent's share of the distributed coordination (section III-C, Algorithm 1 lines 8–13):
its task sets, M-value (eq. 22/35), the hard/soft CBF slots of P3 including the tunnels of
eq. 24–25, the NMPC solve (eq. 26–30) and the fallback chain.

Fallbacks when P3 fails (never a NaN or an out-of-bounds input), after the solver's own retry
with a second solver (``NmpcConfig.retry_solver``):
1. the previous plan shifted by the steps since it was made, if the robot is within 5 cm of where
   that plan put it and the plan still keeps every hard constraint of this step (Theorem 1's
   candidate solution);
2. the CBF-QP of Lemma 2 (eq. 18) on the hard tasks and the arena walls;
3. stop (zero input).

A neighbour whose plan is stale or missing is the growing disc of ``planner.tunnel`` (the points
it can have reached since it was last known); when that disc already holds the robot it stops.

Beyond the paper (``MethodConfig``, docs/method.md): two-way tunnels against lower-priority
neighbours, reach tasks guided along the shortest path (``planner.guidance``), predicted people
(``planner.prediction``), yielding and backing off in deadlocks (``planner.deadlock``), and the
last safety layer on whatever command comes out (``planner.safety``). Every step says honestly
whether the measured state keeps its hard CBFs (``StepResult.status`` / ``violation``).

The object is clock-free: mission time, the state and the neighbours' predictions are arguments.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from stlfleet.planner.allocation import TaskSets
from stlfleet.planner.cbf import INACTIVE, CbfParams, CbfSchedule, design_gamma
from stlfleet.planner.cbf_qp import CbfTerm, solve_cbf_qp
from stlfleet.planner.dynamics import Dynamics
from stlfleet.planner.guidance import Disc, RoadMap, Waypoint, roadmap_for
from stlfleet.planner.nmpc import NmpcConfig, NmpcInput, NmpcSolution, NmpcSolver, Slots
from stlfleet.planner.prediction import PersonPrediction
from stlfleet.planner.priority import (
    PriorityWeights,
    SmoothnessIntegral,
    current_task,
    m_value,
    planar_velocity,
)
from stlfleet.planner.safety import (
    Hazard,
    MethodConfig,
    SafetyParams,
    Wall,
    arena_walls,
    safety_filter,
)
from stlfleet.planner.stl import Predicate, Task
from stlfleet.planner.tunnel import PredictedPath, reach_margin, tunnel_stage_centres

_SHIFT_TOLERANCE = 5e-3  # m: a shifted plan may violate a hard CBF by at most this much
_PLAN_DRIFT = 0.05  # m: a shifted plan is only used if the robot is where it predicted
HARD_TOLERANCE = 1e-3
"""m: a measured state whose hard CBF b = h − γ is below −HARD_TOLERANCE breaks it."""
_PERSON_MOVED = 0.05  # m: a standing person's disc in the road map follows them past this
# ... plus this much per metre that the person stands beyond the robot's reach over the horizon
_PERSON_FAR_SLACK = 0.25


@dataclass(frozen=True)
class MeasuredBody:
    """Another robot as motion capture sees it at the current time: position (m), velocity
    (m/s), and whether it runs the same safety filter (a live agent, which takes half of every
    shared decrease) or not (a silent robot, whose motion is extrapolated with the velocity; a
    cooperative robot's velocity is not used)."""

    body: str
    position: tuple[float, float]
    velocity: tuple[float, float] = (0.0, 0.0)
    cooperative: bool = True


@dataclass(frozen=True)
class _Geometry:
    """What a task list fixes of its predicates (``AgentPlanner._geometry_of``): centres (NaN
    for a tracked body), radii and signs as arrays, the tasks that track a body, and the static
    avoid tasks — the only ones a step may leave out of P3's slots and the safety filter, when
    they are beyond reach (:meth:`AgentPlanner._within_reach`)."""

    tasks: tuple[Task, ...]
    centres: np.ndarray  # (n, 2)
    radius: np.ndarray  # (n,)
    sign: np.ndarray  # (n,)
    tracked: tuple[int, ...]
    static_avoid: np.ndarray  # (n,) bool


@dataclass(frozen=True)
class StepResult:
    """What one control step decided."""

    u: np.ndarray
    plan: PredictedPath
    # "ok", "hard_violation" (the measured state breaks a hard CBF), "hard_slack" (P3 needed
    # ε_H above the solver tolerance), "fallback:shifted" / "fallback:cbf_qp" / "fallback:stop"
    status: str
    solver_status: str
    iterations: int
    solver_ms: float
    eps_h: float
    eps_s: float
    cbf: dict[str, float]  # b_k(x, t) of every engaged non-tunnel task, by uid
    b_hard: float  # min hard CBF at the measured state: tasks, other robots, walls
    unknown_bodies: tuple[str, ...]
    fallback: str = ""  # the fallback that made the command when P3 failed ("fallback:…")
    violation: str = ""  # which hard CBF the measured state breaks, and by how much
    safety: str = ""  # "" (command as planned), "filtered" or "brake" (last safety layer)
    safety_binding: tuple[str, ...] = ()
    dropped_hard: int = 0
    dropped_soft: int = 0
    guided: Mapping[str, Waypoint] = field(default_factory=dict)  # by task uid
    # the current reach task (eq. 9 / 22) when engaged and unmet: (its uid, path length to its
    # goal disc in m) — what planner.deadlock watches for progress
    goal: tuple[str, float] | None = None

    @property
    def dropped_slots(self) -> int:
        """Hard and soft slots the solver had no room for this step."""
        return self.dropped_hard + self.dropped_soft


@dataclass
class AgentPlanner:
    """The method for agent ``agent_id``: build once, then :meth:`step` every Δt."""

    agent_id: int
    dynamics: Dynamics
    tasks: TaskSets
    arena_inner: tuple[float, float, float, float]
    nmpc: NmpcConfig = field(default_factory=NmpcConfig)
    cbf: CbfParams = field(default_factory=CbfParams)
    weights: PriorityWeights = field(default_factory=PriorityWeights)
    agent_safe: float = 0.4
    method: MethodConfig = field(default_factory=MethodConfig)
    safety: SafetyParams = field(default_factory=SafetyParams)
    obstacles: tuple[Disc, ...] = ()  # static clearance discs for the guidance road map

    def __post_init__(self) -> None:
        self.solver = NmpcSolver(self.dynamics, self.nmpc)
        self.hard_schedule = CbfSchedule(self.cbf)
        self.soft_schedule = CbfSchedule(self.cbf)
        self.smoothness = SmoothnessIntegral()
        self.u_prev = np.zeros(self.dynamics.nu)
        self._last: tuple[float, NmpcSolution] | None = None  # (t of solve, solution)
        self._person_discs: dict[str, Disc] = {}
        self._map: tuple[tuple[Disc, ...], RoadMap] | None = None  # (person discs, their map)
        self._pending: tuple[Disc, ...] | None = None  # person discs whose map is not built yet
        self._queries: tuple[tuple[tuple[float, float], tuple[float, float], float], ...] = ()
        self._geometries: dict[tuple[int, ...], _Geometry] = {}

    # -- priority --------------------------------------------------------------------------
    def m_value(self, t: float, x: np.ndarray) -> tuple[float, dict[str, float]]:
        """Eq. 22 at mission time t and state x."""
        return m_value(
            self.dynamics.position(x), self.tasks.soft, t, self.smoothness.value, self.weights
        )

    # -- CBF slots -------------------------------------------------------------------------
    def _geometry_of(self, tasks: Sequence[Task]) -> _Geometry:
        """The :class:`_Geometry` of ``tasks``, built once per task list (the task sets change
        only with commands; the entry holds its tasks, so their ids stay theirs)."""
        key = tuple(map(id, tasks))
        geo = self._geometries.get(key)
        if geo is not None:
            return geo
        if len(self._geometries) >= 8:  # lists of earlier task sets
            self._geometries.clear()
        preds = [task.predicate for task in tasks]
        geo = _Geometry(
            tuple(tasks),
            np.array(
                [(np.nan, np.nan) if pr.body is not None else pr.center for pr in preds], float
            ).reshape(-1, 2),
            np.array([pr.radius for pr in preds], float),
            np.array([pr.sign for pr in preds], float),
            tuple(k for k, pr in enumerate(preds) if pr.body is not None),
            np.array([pr.kind == "avoid" and pr.body is None for pr in preds], bool),
        )
        self._geometries[key] = geo
        return geo

    def _h_now(
        self, tasks: Sequence[Task], p: np.ndarray, bodies: Mapping[str, PredictedPath], t: float
    ) -> np.ndarray:
        """h_k(p) now of each task (Predicate.h, all at once); 1e3 for a body not known."""
        if len(tasks) == 0:
            return np.empty(0)
        geo = self._geometry_of(tasks)
        centres, known = geo.centres, True
        if geo.tracked:
            centres, known = centres.copy(), np.ones(len(tasks), bool)
            for k in geo.tracked:
                c = self._centre_now(tasks[k].predicate, bodies, t)
                known[k] = c is not None
                centres[k] = p if c is None else c
        d = np.linalg.norm(p - centres, axis=-1)  # ‖p − c‖ as Predicate.h takes it
        return np.where(known, geo.sign * (geo.radius - d), 1e3)

    def _within_reach(
        self,
        tasks: Sequence[Task],
        h: np.ndarray,
        g: np.ndarray,
        lead: np.ndarray,
        span: float,
    ) -> np.ndarray:
        """Which tasks can constrain this step (a mask): all but the static avoid tasks that
        bind neither a stage of P3 — their margin h − γ_k exceeds, at every stage, what the
        robot can travel by then (v_max · kΔt, as :meth:`_binding` judges a slot) — nor the
        safety filter, whose rows of a hazard at margin h − γ∞ bind only within λ(h − γ∞) ≤
        ‖D u‖ ≤ √2 v_max · span (``planner.safety``). Both tests are looser than the ones they
        stand for, so leaving these out changes nothing but the work: a site of many obstacles
        costs a step only the ones near the robot."""
        geo = self._geometry_of(tasks)
        decay = self.safety.decay
        if not geo.static_avoid.any() or decay <= 0.0:  # (with λ ≤ 0 every hazard is a row)
            return np.ones(len(tasks), bool)
        v = self.dynamics.max_speed
        margin = np.where(g > INACTIVE, h[:, None] - g, np.inf)
        in_p3 = np.any(margin <= v * lead + 0.05 + 1e-6, axis=1)
        in_filter = decay * (h - self.cbf.gamma_inf_avoid) <= 2.0 * v * span + 1e-6
        return ~geo.static_avoid | in_p3 | in_filter

    @staticmethod
    def _centre_now(
        pred: Predicate, bodies: Mapping[str, PredictedPath], t: float
    ) -> np.ndarray | None:
        if pred.body is None:
            return np.asarray(pred.center)
        path = bodies.get(pred.body)
        return None if path is None else path.at(t)[0]

    def _fill(
        self,
        tasks: Sequence[Task],
        gammas: np.ndarray,
        times: np.ndarray,
        bodies: Mapping[str, PredictedPath],
        unknown: set[str],
        *,
        t: float = 0.0,
        persons: Mapping[str, PersonPrediction] | None = None,
        guided: Mapping[int, Waypoint] | None = None,
    ) -> list[tuple[np.ndarray, np.ndarray, float, float]]:
        """One slot per engaged task: (centres (N, 2), γ (N,), radius, sign). A guided reach task
        is centred on its waypoint with the effective radius r − D(w) (``planner.guidance``); an
        avoid task tracking a walking person has its γ raised by the predictor's radius growth
        (b = ‖p − c‖ − r − γ, so a larger γ is a larger safe radius)."""
        slots = []
        engaged = gammas.max(axis=1, initial=INACTIVE) > INACTIVE if len(tasks) else ()
        for k, (task, g) in enumerate(zip(tasks, gammas, strict=True)):
            if not engaged[k]:
                continue
            pred = task.predicate
            radius = pred.radius
            if guided and k in guided:
                centres, g, radius = self._carrot(guided[k], pred.radius, g)
            elif pred.body is None:
                centres = np.empty((times.size, 2))
                centres[:] = pred.center
            elif pred.body in bodies:
                centres = bodies[pred.body].at(times)
                person = (persons or {}).get(pred.body)
                if person is not None and pred.kind == "avoid" and person.growth > 0:
                    g = np.where(g > INACTIVE, g + person.extra_radius(times - t), g)
            else:
                unknown.add(pred.body)
                continue
            slots.append((centres, g, radius, pred.sign))
        return slots

    def _carrot(
        self, wp: Waypoint, r: float, g: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, float]:
        """The slot of a guided reach task: at stage k the centre is the point P(s_k) of the
        shortest path at arc length s_k = D(p) − r + γ_k + ρ, a carrot that leads the γ ramp by
        ρ = ``guidance_lead``, clipped to the path and to ρ + v_max kΔt (where the robot could
        be). With radius r − D(p) and γ′_k = γ_k − s_k
        the stage constraint is b = r − D(P(s_k)) − ‖p_k − P(s_k)‖ − γ_k ≥ 0 — within ρ of the
        carrot when on schedule — and since D(P(s)) ≥ ‖P(s) − c‖ it implies the task's own
        b = r − ‖p_k − c‖ − γ_k ≥ 0 (eq. 6). One fixed waypoint instead would demand the robot
        sit on it (a radius below zero) as soon as the ramp outruns ‖p − w‖."""
        L = wp.distance
        on = g > INACTIVE
        rho = self.cbf.guidance_lead
        # never further along than the robot could be by then: a robot behind schedule is led
        # along the path, not handed the goal itself behind the obstacles
        reach = self.dynamics.max_speed * self.nmpc.dt * np.arange(1, g.size + 1) + rho
        s_k = np.where(on, np.clip(L - r + g + rho, 0.0, np.minimum(L, reach)), 0.0)
        return wp.along(s_k), np.where(on, g - s_k, g), r - L

    @staticmethod
    def _pack(
        slots: list[tuple[np.ndarray, np.ndarray, float, float]], n: int, horizon: int
    ) -> Slots:
        s = Slots.empty(n, horizon)
        for j, (c, g, r, sign) in enumerate(slots[:n]):
            s.centers[j] = c
            s.gamma[j] = g
            s.radius[j] = r
            s.sign[j] = sign
        return s

    def _tunnel_slots(
        self,
        p: np.ndarray,
        t: float,
        times: np.ndarray,
        paths: Sequence[PredictedPath],
        *,
        stages: int | None = None,
        pad: bool = True,
    ) -> list[tuple[np.ndarray, np.ndarray, float, float]]:
        """Two slots per neighbour path (eq. 24 sampled at both ends of each step): the
        higher-priority neighbours' over the whole horizon, padded by ``tunnel_margin``; the
        lower-priority neighbours' (two-way avoidance) over the first ``stages`` stages, unpadded.
        (The robots' CBFs at the current state come from their measured positions instead.)

        A path that grows (a neighbour known only up to t_j, ``planner.tunnel``) has the grown
        CBF ‖p − p_j(t_j)‖ − d_safe − v̄_j (min(t_k, t + Δt) − t_j) ≥ γ_k as a hard constraint:
        its γ is designed from the grown value now and raised by the disc's growth up to the next
        step (b = h − γ, so a larger γ is a larger disc). That much is always feasible while the
        robot is not braking (:meth:`_reached_by`); the growth over the rest of the horizon is
        imposed as a soft constraint (:meth:`_reach_soft_slots`), since a disc that grows as fast
        as the robot can drive cannot be outrun and a hard slack would be shared with the poles."""
        N, dt = self.nmpc.horizon, self.nmpc.dt
        radius = self.agent_safe + (self.cbf.tunnel_margin if pad else 0.0)
        # γ ≤ γ∞ for an avoid ramp, so a path that stays this far all horizon cannot bind
        # (:meth:`_binding`) and is not worth its two slots (a growing one's γ is raised: kept)
        far = radius + self.cbf.gamma_inf_avoid + self.dynamics.max_speed * N * dt + 0.05
        slots = []
        if not paths:
            return slots
        # the γ ramp of an avoid task over the horizon, engaged now (its disc does not matter)
        probe = Task(
            "G", Predicate("avoid", (0.0, 0.0), self.agent_safe), t, t + N * dt, hard=True, added=t
        )
        for path in paths:
            if path.growth <= 0 and path.farther_than(p, far):  # the test below, cheaper
                continue
            stage = tunnel_stage_centres(path, t, dt, N)  # (N, 2, 2)
            rel = stage.reshape(-1, 2) - p
            if path.growth <= 0 and float(np.min(np.hypot(rel[:, 0], rel[:, 1]))) > far:
                continue
            grow_now = float(path.extra_radius(t)[0])
            h0 = float(np.linalg.norm(p - path.at(t)[0]) - self.agent_safe) - grow_now
            gamma = design_gamma(probe, h0, t, self.cbf)
            g = gamma(times)
            if path.growth > 0:
                g = g + path.extra_radius(np.minimum(times, t + dt))
            if stages is not None:
                g = np.where(np.arange(N) < stages, g, INACTIVE)
            slots.append((stage[:, 0, :], g, radius, -1.0))
            slots.append((stage[:, 1, :], g, radius, -1.0))
        return slots

    def _reach_soft_slots(
        self, times: np.ndarray, paths: Sequence[PredictedPath]
    ) -> list[tuple[np.ndarray, np.ndarray, float, float]]:
        """One soft slot per growing path: the grown eq. 24 CBF over the whole horizon,
        ‖p_k − p_j(t_j)‖ − d_safe − v̄_j (t_k − t_j) ≥ γ∞, so the robot keeps out of where the
        neighbour may be later when it can (see :meth:`_tunnel_slots`)."""
        return [
            (
                np.tile(path.at(path.t0)[0], (times.size, 1)),
                self.cbf.gamma_inf_avoid + path.extra_radius(times),
                self.agent_safe,
                -1.0,
            )
            for path in paths
            if path.growth > 0
        ]

    def _reached_by(
        self, p: np.ndarray, t: float, paths: Sequence[PredictedPath]
    ) -> tuple[str, ...]:
        """The growing paths whose disc may hold the robot by the next step (grown eq. 24 CBF
        at t + Δt below 0, ``planner.tunnel.reach_margin``): no input is known to be safe."""
        t_next = t + self.nmpc.dt
        return tuple(
            f"{path.body} last known {t - path.t0:.2f} s ago, may be {-m:.2f} m inside d_safe"
            for path in paths
            if path.growth > 0 and (m := reach_margin(path, p, t_next, self.agent_safe)) < 0
        )

    def _binding(
        self,
        slots: list[tuple[np.ndarray, np.ndarray, float, float]],
        p: np.ndarray,
        lead: np.ndarray,
    ) -> list[tuple[np.ndarray, np.ndarray, float, float]]:
        """The slots that can constrain some stage, most critical (smallest margin h − γ at
        the current position) first, for when there are more than the solver has room for. An
        avoid slot whose margin exceeds, at every stage, the distance the robot can travel by
        then (v_max · kΔt) cannot bind and is left out of P3; reach slots always stay. All slots
        are judged at once (one array per quantity), since a fleet brings two per neighbour."""
        if not slots:
            return []
        centres = np.stack([s[0] for s in slots])  # (S, N, 2)
        g = np.stack([s[1] for s in slots])  # (S, N)
        radius = np.array([s[2] for s in slots])[:, None]
        sign = np.array([s[3] for s in slots])[:, None]
        dist = np.hypot(p[0] - centres[..., 0], p[1] - centres[..., 1])
        margin = np.where(g > INACTIVE, sign * (radius - dist) - g, np.inf)
        reach = self.dynamics.max_speed * lead + 0.05
        keep = (sign[:, 0] > 0) | np.any(margin <= reach, axis=1)
        worst = np.min(margin, axis=1)
        order = sorted(np.flatnonzero(keep), key=lambda k: float(worst[k]))
        return [slots[k] for k in order]

    def _bounds(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x0, y0, x1, y1 = self.arena_inner
        N = self.nmpc.horizon
        # a robot already past a wall margin (mocap noise, a push) may stay where it is but not
        # drift further out: the bound relaxes to its position, not beyond
        # (exactly: any slack lets it creep out by as much at every step)
        lo = np.minimum(np.array([x0, y0]), p)
        hi = np.maximum(np.array([x1, y1]), p)
        rows_lo, rows_hi = np.empty((N, 2)), np.empty((N, 2))
        rows_lo[:], rows_hi[:] = lo, hi
        return rows_lo, rows_hi

    # -- guidance beyond the horizon ------------------------------------------------------------
    def roadmap(
        self, persons: Mapping[str, PersonPrediction], p: np.ndarray | None = None
    ) -> RoadMap:
        """The road map of the static obstacles and every standing person (a walking person is
        a moving obstacle, avoided through the prediction instead). A standing person's disc only
        moves when they do by more than 5 cm, so motion-capture noise does not rebuild it — and,
        seen from a robot at ``p``, by 25 cm more per metre that they stand beyond what the robot
        can reach over the horizon: the path far ahead need not follow every shuffle (the robot
        replans it as it comes near), and a site's robots do not all rebuild their maps at the
        same step for a person none of them is near.

        When the standing persons change, this call still returns the map of the persons as
        they were, and the new map is built by :meth:`prepare_guidance` between steps, or else
        by the next call: a person's new stop reaches the guidance one call later, whoever
        builds it, so results do not depend on when the shell has time. (Safety does not wait:
        the person's hard CBF and the safety filter use the prediction of every step.)"""
        people = self._standing_people(persons, p)
        if self._map is None or self._pending == people:
            self._build_map(people)
        elif self._map[0] != people:
            self._pending = people
        else:
            self._pending = None
        assert self._map is not None
        return self._map[1]

    def prepare_guidance(self) -> bool:
        """Between steps, after the command is out: build the road map that the last
        :meth:`roadmap` call left for later, and the distance fields of the goals the last
        guidance asked it for, so that the next step does not pay for them. True if it built."""
        if self._pending is None:
            return False
        rm = self._build_map(self._pending)
        for p, centre, radius in self._queries:
            rm.waypoint(p, centre, radius)
        return True

    def _build_map(self, people: tuple[Disc, ...]) -> RoadMap:
        rm = roadmap_for(self.arena_inner, self.obstacles + people, base=self.obstacles)
        self._map, self._pending = (people, rm), None
        return rm

    def _standing_people(
        self, persons: Mapping[str, PersonPrediction], p: np.ndarray | None
    ) -> tuple[Disc, ...]:
        """The road-map discs of the standing persons, each moved only past its threshold
        (:meth:`roadmap`)."""
        reach = self.dynamics.max_speed * self.nmpc.horizon * self.nmpc.dt
        for body, pp in persons.items():
            if not pp.standing:
                self._person_discs.pop(body, None)
                continue
            c = pp.path.positions[-1]
            old = self._person_discs.get(body)
            far = 0.0 if p is None else float(np.hypot(*(c - p))) - reach
            moved = _PERSON_MOVED + _PERSON_FAR_SLACK * max(far, 0.0)
            if old is None or float(np.hypot(*(np.asarray(old.centre) - c))) > moved:
                radius = next(
                    (
                        k.predicate.radius
                        for k in self.tasks.hard
                        if k.predicate.body == body and k.predicate.kind == "avoid"
                    ),
                    None,
                )
                if radius is not None:
                    self._person_discs[body] = Disc((float(c[0]), float(c[1])), radius, body)
        for body in [b for b in self._person_discs if b not in persons]:
            del self._person_discs[body]
        return tuple(self._person_discs[b] for b in sorted(self._person_discs))

    def _guide(
        self,
        tasks: Sequence[Task],
        p: np.ndarray,
        t: float,
        persons: Mapping[str, PersonPrediction],
    ) -> dict[int, Waypoint]:
        """Waypoints for the static reach tasks that are not finished (their goal not in sight:
        a task whose goal is in sight keeps its own centre and radius)."""
        if not self.method.guidance:
            return {}
        last = max((k.b for k in tasks), default=0.0)
        wanted = [
            k
            for k, task in enumerate(tasks)
            if task.predicate.kind == "reach"
            and task.predicate.body is None
            and (task.b >= t or task.b >= last)
        ]
        if not wanted:
            self._queries = ()  # nothing for prepare_guidance to build fields for
            return {}
        rm = self.roadmap(persons, p)
        out: dict[int, Waypoint] = {}
        seen: dict[tuple[tuple[float, float], float], Waypoint | None] = {}
        for k in wanted:
            pred = tasks[k].predicate
            key = (pred.center, pred.radius)
            if key not in seen:
                seen[key] = rm.waypoint(p, pred.center, pred.radius)
            wp = seen[key]
            if wp is not None and not wp.direct:
                out[k] = wp
        here = (float(p[0]), float(p[1]))
        self._queries = tuple((here, c, r) for c, r in seen)  # a direct one may not be, next map
        return out

    @staticmethod
    def _nearest_disc(
        hard_tasks: Sequence[Task], h_hard: np.ndarray, g_now: np.ndarray
    ) -> tuple[np.ndarray, float] | None:
        """Centre and radius of the engaged static avoid task closest to violation now."""
        best = None
        for task, h, g in zip(hard_tasks, h_hard, g_now, strict=True):
            pred = task.predicate
            usable = g > INACTIVE and pred.kind == "avoid" and pred.body is None
            if usable and (best is None or h < best[0]):
                best = (h, np.asarray(pred.center, float), pred.radius)
        return None if best is None else (best[1], best[2])

    def make_way_point(
        self,
        p: np.ndarray,
        other: np.ndarray,
        clearance: float,
        persons: Mapping[str, PersonPrediction],
    ) -> tuple[float, float] | None:
        """Where a yielding robot at p gets out of the way of the robot at ``other``: the road-map
        node at least ``clearance`` from it with the shortest path from p (None if none)."""
        nodes, dist = self.roadmap(persons, p).nodes_from(p)
        if nodes.size == 0:
            return None
        away = np.hypot(*(nodes - np.asarray(other, float)).T) >= clearance
        if not np.any(away):
            return None
        k = int(np.argmin(np.where(away, dist, np.inf)))
        return (float(nodes[k, 0]), float(nodes[k, 1]))

    # -- the last safety layer ------------------------------------------------------------------
    def _hazards(
        self,
        hard_tasks: Sequence[Task],
        active_now: np.ndarray,
        t: float,
        bodies: Mapping[str, PredictedPath],
        persons: Mapping[str, PersonPrediction],
        robots: Sequence[MeasuredBody],
        dt: float,
    ) -> list[Hazard]:
        """Every hard avoid constraint against measured positions (planner.safety): engaged hard
        avoid tasks (obstacles, the person, avoid commands), and every other robot at d_safe;
        moving ones displaced over ``dt`` (s), the longest the command may act."""
        margin = self.cbf.gamma_inf_avoid
        out: list[Hazard] = []
        for task, on in zip(hard_tasks, active_now, strict=True):
            pred = task.predicate
            if not on or pred.kind != "avoid":
                continue
            name = task.label or task.uid
            if pred.body is None:
                out.append(Hazard(name, pred.center, pred.radius + margin))
            elif pred.body in persons:
                pp = persons[pred.body]
                c = pp.path.at(t)[0]
                moving = not pp.standing
                out.append(
                    Hazard(
                        name,
                        (float(c[0]), float(c[1])),
                        pred.radius + margin + (self.safety.person_margin if moving else 0.0),
                        (pp.velocity[0] * dt, pp.velocity[1] * dt),
                    )
                )
            elif pred.body in bodies:
                c = bodies[pred.body].at(t)[0]
                out.append(Hazard(name, (float(c[0]), float(c[1])), pred.radius + margin))
        for r in robots:
            out.append(
                Hazard(
                    r.body,
                    r.position,
                    self.agent_safe + margin,
                    (0.0, 0.0) if r.cooperative else (r.velocity[0] * dt, r.velocity[1] * dt),
                    0.5 if r.cooperative else 1.0,
                )
            )
        return out

    def _walls(self, p: np.ndarray) -> list[Wall]:
        """The arena sides (eq. 16), relaxed to the robot's position when it is already past one
        (mocap noise, a push) so the filter never demands a jump back."""
        x0, y0, x1, y1 = self.arena_inner
        px, py = float(p[0]), float(p[1])
        return list(arena_walls((min(x0, px), min(y0, py), max(x1, px), max(y1, py))))

    def _measured_hard(
        self,
        p: np.ndarray,
        hard_tasks: Sequence[Task],
        h_hard: np.ndarray,
        g_now: np.ndarray,
        robots: Sequence[MeasuredBody],
    ) -> tuple[float, str]:
        """The smallest hard CBF at the measured state — min(b, h) with b = h − γ of every engaged
        hard task, and ‖p − p_j‖ − d_safe − γ∞ against every other robot as mocap sees it — and
        what it is."""
        worst, what = float("inf"), ""
        # a recovery ramp (γ < 0) keeps b ≥ 0 inside the set: the predicate itself counts too
        b_all = np.where(
            (g_now > INACTIVE) & (h_hard < 1e3), np.minimum(h_hard - g_now, h_hard), np.inf
        )
        if b_all.size and b_all.min() < worst:
            k = int(np.argmin(b_all))  # the first of equal ones, as a scan keeps it
            task, h, g = hard_tasks[k], h_hard[k], g_now[k]
            worst, what = (
                float(b_all[k]),
                f"{task.label or task.uid}: h = {h:+.4f} m, b = {h - g:+.4f}",
            )
        g_inf = self.cbf.gamma_inf_avoid
        for r in robots:
            d = float(np.hypot(p[0] - r.position[0], p[1] - r.position[1]))
            b = d - self.agent_safe - g_inf
            if b < worst:
                worst, what = b, f"{r.body} at {d:.3f} m (d_safe {self.agent_safe:g}): b = {b:+.4f}"
        return worst, what

    def _outside_walls(self, p: np.ndarray) -> str:
        """Which arena side (eq. 16) the measured position is past by more than the tolerance."""
        x0, y0, x1, y1 = self.arena_inner
        for name, b in (
            ("wall x0", p[0] - x0),
            ("wall y0", p[1] - y0),
            ("wall x1", x1 - p[0]),
            ("wall y1", y1 - p[1]),
        ):
            if b < -HARD_TOLERANCE:
                return f"{name}: {b:+.4f} m outside"
        return ""

    # -- the control step --------------------------------------------------------------------
    def step(
        self,
        t: float,
        x: np.ndarray,
        higher: Sequence[PredictedPath] = (),
        bodies: Mapping[str, PredictedPath] | None = None,
        *,
        lower: Sequence[PredictedPath] = (),
        robots: Sequence[MeasuredBody] = (),
        persons: Mapping[str, PersonPrediction] | None = None,
        yield_to: str | None = None,
        yield_clearance: float = 0.9,
        backoff: float = 0.0,
        detour: Task | None = None,
        acts_for: float | None = None,
    ) -> StepResult:
        """Algorithm 1 lines 10–13 at mission time t: tunnels against the ``higher``-priority
        neighbours' predicted paths (and, two-way, the first stages of the ``lower``-priority
        ones'), CBF slots (guided reach tasks, predicted persons), P3, fallbacks, then the last
        safety layer against the measured ``robots``, persons, obstacles and walls.

        ``bodies`` are predictions of tracked bodies named by body-tracking predicates;
        ``persons`` the predictions of tracked people (their paths join ``bodies``). While
        yielding in a deadlock (``planner.deadlock``) the reach tasks pause and a soft task keeps
        ``yield_clearance`` metres from the robot ``yield_to`` and the soft reach task ``detour``
        leads to a place out of its way (:meth:`make_way_point`); backing off (``backoff`` > 0)
        they pause too and a soft task keeps ``backoff`` metres beyond the nearest obstacle
        disc. ``acts_for`` (s, real time): the longest the command may drive the robot — from
        when it is expected to act until the robot stops holding it — if longer than Δt: the
        safety filter keeps every constraint over all of it, so a late next command cannot
        carry the robot past a margin."""
        bodies = dict(bodies or {})
        persons = dict(persons or {})
        for body, pp in persons.items():
            bodies[body] = pp.path
        x = np.asarray(x, dtype=float)
        p = self.dynamics.position(x)
        N, dt = self.nmpc.horizon, self.nmpc.dt
        times_all = t + dt * np.arange(N + 1)  # now, then the stage times t_1..t_N
        times = times_all[1:]
        unknown: set[str] = set()

        hard_tasks, soft_tasks = list(self.tasks.hard), list(self.tasks.soft)
        pause = yield_to is not None or backoff > 0 or detour is not None
        if pause:  # yielding or backing off (planner.deadlock): the reach tasks wait
            soft_tasks = [k for k in soft_tasks if k.predicate.kind != "reach"]
            soft_tasks += [detour] if detour is not None else []
        guided = self._guide(soft_tasks, p, t, persons)
        h_hard = self._h_now(hard_tasks, p, bodies, t)
        h_soft = self._h_now(soft_tasks, p, bodies, t)
        for k, wp in guided.items():  # the path length, not the straight line (h_w ≤ h)
            h_soft[k] = soft_tasks[k].predicate.radius - wp.distance
        g_hard_all = self.hard_schedule.gammas(hard_tasks, h_hard, t, times_all)
        g_soft_all = self.soft_schedule.gammas(soft_tasks, h_soft, t, times_all)
        g_hard, g_soft = g_hard_all[:, 1:], g_soft_all[:, 1:]

        tunnel = self._tunnel_slots(p, t, times, higher)
        if self.method.two_way_stages > 0 and lower:
            tunnel += self._tunnel_slots(
                p, t, times, lower, stages=self.method.two_way_stages, pad=False
            )
        span = max(dt, acts_for or 0.0)  # the longest the command may act (safety filter)
        within = np.flatnonzero(self._within_reach(hard_tasks, h_hard, g_hard, times - t, span))
        near_tasks = [hard_tasks[k] for k in within]
        static = self._fill(
            near_tasks, g_hard[within], times, bodies, unknown, t=t, persons=persons
        )
        hard_slots = self._binding(tunnel + static, p, times - t)
        dropped_hard = max(0, len(hard_slots) - self.nmpc.n_hard)
        soft_slots = self._fill(soft_tasks, g_soft, times, bodies, unknown, guided=guided)
        # a growing disc far away (a robot beyond a radius graph's reach) cannot bind: no slot
        soft_slots += self._binding(self._reach_soft_slots(times, [*higher, *lower]), p, times - t)
        g_away = np.full(N, self.cbf.gamma_inf_avoid)
        if yield_to is not None and yield_to in bodies:
            soft_slots.append((bodies[yield_to].at(times), g_away, yield_clearance, -1.0))
        near = self._nearest_disc(hard_tasks, h_hard, g_hard_all[:, 0]) if backoff > 0 else None
        if near is not None:
            soft_slots.append((np.tile(near[0], (N, 1)), g_away, near[1] + backoff, -1.0))
        soft_slots.sort(key=lambda s: int(np.argmax(s[1] > INACTIVE)))
        dropped_soft = max(0, len(soft_slots) - self.nmpc.n_soft)

        hard = self._pack(hard_slots, min(len(hard_slots), self.nmpc.n_hard), N)
        soft = self._pack(soft_slots, min(len(soft_slots), self.nmpc.n_soft), N)
        lo, hi = self._bounds(p)
        inp = NmpcInput(x, self.u_prev, hard, soft, lo, hi, t0=t)
        sol = self.solver.solve(inp)

        cbf_now = {}
        for tasks, h, g in ((hard_tasks, h_hard, g_hard_all), (soft_tasks, h_soft, g_soft_all)):
            b_now = (h - g[:, 0]).tolist()
            for k in np.flatnonzero((g[:, 0] > INACTIVE) & (h < 1e3)).tolist():
                cbf_now[tasks[k].uid or tasks[k].label] = b_now[k]
        b_hard, worst = self._measured_hard(p, hard_tasks, h_hard, g_hard_all[:, 0], robots)
        goal = None
        cur = current_task(soft_tasks, t)
        if cur is not None and cur.predicate.body is None:
            k = next(i for i, task in enumerate(soft_tasks) if task is cur)
            gap = float(np.hypot(*(p - np.asarray(cur.predicate.center)))) - cur.predicate.radius
            if g_soft_all[k, 0] > INACTIVE and gap > 0:
                if k in guided:
                    gap = guided[k].distance - cur.predicate.radius
                goal = (cur.uid or cur.label, gap)

        status = "ok"
        eps_h = float(np.max(sol.eps_h)) if sol.ok else float("nan")
        if sol.ok:
            u = self.dynamics.clip_u(sol.U[0])
            X = sol.X
            self._last = (t, sol)
            if eps_h > self.nmpc.tol:
                status = "hard_slack"
        else:
            u, X, status = self._fallback(t, x, hard, lo, hi)
        fallback = status if status.startswith("fallback") else ""
        u = self.dynamics.clip_u(u)
        safety, binding = "", ()
        if self.method.safety_filter:
            hazards = self._hazards(
                near_tasks, g_hard_all[within, 0] > INACTIVE, t, bodies, persons, robots, span
            )
            fr = safety_filter(self.dynamics, x, u, span, hazards, self._walls(p), self.safety)
            if fr.action != "nominal":
                safety, binding, u = fr.action, fr.binding, fr.u
                if fr.action == "brake":  # the plan no longer says where the robot goes
                    X = np.repeat(x[None, :], N + 1, axis=0)
        reached = self._reached_by(p, t, [*higher, *lower])
        if reached:  # a neighbour known only from old data may already be here: stop
            safety, binding, u = "brake", reached, np.zeros(self.dynamics.nu)
            X = np.repeat(x[None, :], N + 1, axis=0)
        violation = worst if b_hard < -HARD_TOLERANCE else self._outside_walls(p)
        if violation:
            status = "hard_violation"
        f, gm = self.dynamics.f_g(x)
        self.smoothness.add(planar_velocity(f, gm, u), dt)
        self.u_prev = u
        plan = PredictedPath(f"agent{self.agent_id}", t, dt, self.dynamics.position(X))
        return StepResult(
            u=u,
            plan=plan,
            status=status,
            solver_status=sol.status,
            iterations=sol.iterations,
            solver_ms=sol.solver_ms,
            eps_h=eps_h,
            eps_s=float(np.max(sol.eps_s)) if sol.ok else float("nan"),
            cbf=cbf_now,
            b_hard=b_hard,
            unknown_bodies=tuple(sorted(unknown)),
            fallback=fallback,
            violation=violation,
            safety=safety,
            safety_binding=binding,
            dropped_hard=dropped_hard,
            dropped_soft=dropped_soft,
            guided={soft_tasks[k].uid or soft_tasks[k].label: wp for k, wp in guided.items()},
            goal=goal,
        )

    @staticmethod
    def _slot_values(s: Slots, positions: np.ndarray) -> np.ndarray:
        """h − γ of every slot at stage k for positions (K, 2) of stages 0..K−1."""
        K = positions.shape[0]
        d = np.linalg.norm(positions[None, :, :] - s.centers[:, :K, :], axis=-1)
        return s.sign[:, None] * (s.radius[:, None] - d) - s.gamma[:, :K]

    def _fallback(
        self, t: float, x: np.ndarray, hard: Slots, lo: np.ndarray, hi: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, str]:
        N, dt, nu = self.nmpc.horizon, self.nmpc.dt, self.dynamics.nu
        if self._last is not None:
            t_sol, sol = self._last
            age = round((t - t_sol) / dt)
            drift = float(
                np.linalg.norm(
                    self.dynamics.position(sol.X[min(age, N)]) - self.dynamics.position(x)
                )
            )
            if 1 <= age < N and drift <= _PLAN_DRIFT:
                X = np.vstack([sol.X[age:], np.repeat(sol.X[-1:], age, axis=0)])
                U = np.vstack([sol.U[age:], np.zeros((age, nu))])
                future = self.dynamics.position(X[1:])
                vals = self._slot_values(hard, future)
                active = hard.gamma > INACTIVE
                if not np.any(active) or vals[active].min() >= -_SHIFT_TOLERANCE:
                    return U[0], X, "fallback:shifted"
        # Lemma 2: CBF-QP on the hard slots at the next stage and the arena walls
        p = self.dynamics.position(x)
        f, g = self.dynamics.f_g(x)
        terms = []
        for j in range(hard.radius.size):
            if hard.gamma[j, 0] <= INACTIVE:
                continue
            c = hard.centers[j, 0]
            diff = p - c
            dist = max(float(np.linalg.norm(diff)), 1e-9)
            h = hard.sign[j] * (hard.radius[j] - dist)
            grad_p = -hard.sign[j] * diff / dist
            grad = np.zeros(self.dynamics.nx)
            grad[:2] = grad_p
            rate = (
                (hard.gamma[j, 1] - hard.gamma[j, 0]) / dt if hard.gamma[j, 1] > INACTIVE else 0.0
            )
            terms.append(CbfTerm(float(h - hard.gamma[j, 0]), grad, -rate))
        for axis in range(2):
            for sign, bound in ((1.0, lo[0, axis]), (-1.0, hi[0, axis])):
                grad = np.zeros(self.dynamics.nx)
                grad[axis] = sign
                terms.append(CbfTerm(float(sign * (p[axis] - bound)), grad, 0.0))
        qp = solve_cbf_qp(terms, f, g, self.dynamics.u_max, eta=self.cbf.eta)
        u = self.dynamics.clip_u(qp.u) if qp.feasible else np.zeros(nu)
        X = np.empty((N + 1, self.dynamics.nx))
        X[0] = x
        for k in range(N):
            X[k + 1] = self.dynamics.step(X[k], u if k == 0 else np.zeros(nu), dt)
        self.solver.reset()
        return u, X, "fallback:cbf_qp" if qp.feasible else "fallback:stop"
