"""One agent's share of the distributed coordination (section III-C, Algorithm 1 lines 8–13):
its task sets, M-value (eq. 22/35), the hard/soft CBF slots of P3 including the tunnels of
eq. 24–25, the NMPC solve (eq. 26–30) and the fallback chain.

Fallbacks when P3 fails (never a NaN or an out-of-bounds input):
1. the previous plan shifted by the steps since it was made, if the robot is within 5 cm of where
   that plan put it and the plan still keeps every hard constraint of this step (Theorem 1's
   candidate solution);
2. the CBF-QP of Lemma 2 (eq. 18) on the hard tasks and the arena walls;
3. stop (zero input).

The object is clock-free: mission time, the state and the neighbours' predictions are arguments.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from planner.allocation import TaskSets
from planner.cbf import INACTIVE, CbfParams, CbfSchedule, design_gamma
from planner.cbf_qp import CbfTerm, solve_cbf_qp
from planner.dynamics import Dynamics
from planner.nmpc import NmpcConfig, NmpcInput, NmpcSolution, NmpcSolver, Slots
from planner.priority import PriorityWeights, SmoothnessIntegral, m_value, planar_velocity
from planner.stl import Predicate, Task
from planner.tunnel import PredictedPath, tunnel_stage_centres

_SHIFT_TOLERANCE = 5e-3  # m: a shifted plan may violate a hard CBF by at most this much
_PLAN_DRIFT = 0.05  # m: a shifted plan is only used if the robot is where it predicted


@dataclass(frozen=True)
class StepResult:
    """What one control step decided."""

    u: np.ndarray
    plan: PredictedPath
    status: str  # "ok" or "fallback:shifted" / "fallback:cbf_qp" / "fallback:stop"
    solver_status: str
    iterations: int
    solver_ms: float
    eps_h: float
    eps_s: float
    cbf: dict[str, float]  # b_k(x, t) of every engaged non-tunnel task, by uid
    b_hard: float  # min of the hard CBFs (incl. tunnels, eq. 24) at the current state and time
    dropped_slots: int
    unknown_bodies: tuple[str, ...]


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

    def __post_init__(self) -> None:
        self.solver = NmpcSolver(self.dynamics, self.nmpc)
        self.hard_schedule = CbfSchedule(self.cbf)
        self.soft_schedule = CbfSchedule(self.cbf)
        self.smoothness = SmoothnessIntegral()
        self.u_prev = np.zeros(self.dynamics.nu)
        self._last: tuple[float, NmpcSolution] | None = None  # (t of solve, solution)

    # -- priority --------------------------------------------------------------------------
    def m_value(self, t: float, x: np.ndarray) -> tuple[float, dict[str, float]]:
        """Eq. 22 at mission time t and state x."""
        return m_value(
            self.dynamics.position(x), self.tasks.soft, t, self.smoothness.value, self.weights
        )

    # -- CBF slots -------------------------------------------------------------------------
    def _h_now(
        self, tasks: Sequence[Task], p: np.ndarray, bodies: Mapping[str, PredictedPath], t: float
    ) -> np.ndarray:
        out = np.empty(len(tasks))
        for k, task in enumerate(tasks):
            c = self._centre_now(task.predicate, bodies, t)
            out[k] = task.predicate.h(p, c) if c is not None else 1e3
        return out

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
    ) -> list[tuple[np.ndarray, np.ndarray, float, float]]:
        slots = []
        for task, g in zip(tasks, gammas, strict=True):
            if np.all(g <= INACTIVE):
                continue
            pred = task.predicate
            if pred.body is None:
                centres = np.tile(np.asarray(pred.center, float), (times.size, 1))
            elif pred.body in bodies:
                centres = bodies[pred.body].at(times)
            else:
                unknown.add(pred.body)
                continue
            slots.append((centres, g, pred.radius, pred.sign))
        return slots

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
        self, p: np.ndarray, t: float, times: np.ndarray, higher: Sequence[PredictedPath]
    ) -> tuple[list, list[float]]:
        """Two slots per higher-priority neighbour (eq. 24 sampled at both ends of each step),
        padded by ``tunnel_margin``; also returns each tunnel's CBF value now (unpadded)."""
        N, dt = self.nmpc.horizon, self.nmpc.dt
        radius = self.agent_safe + self.cbf.tunnel_margin
        slots, now = [], []
        for path in higher:
            stage = tunnel_stage_centres(path, t, dt, N)  # (N, 2, 2)
            h0 = float(np.linalg.norm(p - path.at(t)[0]) - self.agent_safe)
            probe = Task(
                "G",
                Predicate("avoid", (0.0, 0.0), self.agent_safe),
                t,
                t + N * dt,
                hard=True,
                added=t,
            )
            gamma = design_gamma(probe, h0, t, self.cbf)
            g = gamma(times)
            slots.append((stage[:, 0, :], g, radius, -1.0))
            slots.append((stage[:, 1, :], g, radius, -1.0))
            now.append(h0 - float(gamma(t)))
        return slots, now

    @staticmethod
    def _margin(slot: tuple[np.ndarray, np.ndarray, float, float], p: np.ndarray) -> np.ndarray:
        """h − γ of a slot at the current position, per stage (inactive stages: +∞)."""
        centres, g, radius, sign = slot
        vals = sign * (radius - np.linalg.norm(p - centres, axis=-1)) - g
        return np.where(g > INACTIVE, vals, np.inf)

    def _may_bind(
        self, slot: tuple[np.ndarray, np.ndarray, float, float], p: np.ndarray, lead: np.ndarray
    ) -> bool:
        """Whether a hard slot can constrain any stage: an avoid slot whose margin exceeds the
        distance the robot can travel by that stage (v_max · kΔt) cannot, and is left out of P3."""
        if slot[3] > 0:
            return True
        reach = self.dynamics.max_speed * lead + 0.05
        return bool(np.any(self._margin(slot, p) <= reach))

    def _bounds(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x0, y0, x1, y1 = self.arena_inner
        N = self.nmpc.horizon
        # a robot already past a wall margin (mocap noise, a push) may stay where it is but not
        # drift further out: the bound relaxes to its position, not beyond
        lo = np.minimum(np.array([x0, y0]), p - 1e-4)
        hi = np.maximum(np.array([x1, y1]), p + 1e-4)
        return np.tile(lo, (N, 1)), np.tile(hi, (N, 1))

    # -- the control step --------------------------------------------------------------------
    def step(
        self,
        t: float,
        x: np.ndarray,
        higher: Sequence[PredictedPath] = (),
        bodies: Mapping[str, PredictedPath] | None = None,
    ) -> StepResult:
        """Algorithm 1 lines 10–13 at mission time t: tunnels against the ``higher``-priority
        neighbours' predicted paths, CBF slots, P3, fallbacks. ``bodies`` are predictions of
        tracked bodies (the human, other agents) named by body-tracking predicates."""
        bodies = dict(bodies or {})
        x = np.asarray(x, dtype=float)
        p = self.dynamics.position(x)
        N, dt = self.nmpc.horizon, self.nmpc.dt
        times_all = t + dt * np.arange(N + 1)  # now, then the stage times t_1..t_N
        times = times_all[1:]
        unknown: set[str] = set()

        hard_tasks, soft_tasks = list(self.tasks.hard), list(self.tasks.soft)
        h_hard = self._h_now(hard_tasks, p, bodies, t)
        h_soft = self._h_now(soft_tasks, p, bodies, t)
        g_hard_all = self.hard_schedule.gammas(hard_tasks, h_hard, t, times_all)
        g_soft_all = self.soft_schedule.gammas(soft_tasks, h_soft, t, times_all)
        g_hard, g_soft = g_hard_all[:, 1:], g_soft_all[:, 1:]

        tunnel, tunnel_now = self._tunnel_slots(p, t, times, higher)
        static = self._fill(hard_tasks, g_hard, times, bodies, unknown)
        hard_slots = [s for s in tunnel + static if self._may_bind(s, p, times - t)]
        # most critical first when there are more than the solver has room for
        hard_slots.sort(key=lambda s: float(np.min(self._margin(s, p))))
        dropped = max(0, len(hard_slots) - self.nmpc.n_hard)
        soft_slots = self._fill(soft_tasks, g_soft, times, bodies, unknown)
        soft_slots.sort(key=lambda s: int(np.argmax(s[1] > INACTIVE)))
        dropped += max(0, len(soft_slots) - self.nmpc.n_soft)

        hard = self._pack(hard_slots, min(len(hard_slots), self.nmpc.n_hard), N)
        soft = self._pack(soft_slots, min(len(soft_slots), self.nmpc.n_soft), N)
        lo, hi = self._bounds(p)
        inp = NmpcInput(x, self.u_prev, hard, soft, lo, hi)
        sol = self.solver.solve(inp)

        cbf_now, hard_now = {}, list(tunnel_now)
        for tasks, h, g in ((hard_tasks, h_hard, g_hard_all), (soft_tasks, h_soft, g_soft_all)):
            for task, hk, gk in zip(tasks, h, g, strict=True):
                if gk[0] > INACTIVE and hk < 1e3:
                    cbf_now[task.uid or task.label] = float(hk - gk[0])
                    if task.hard:
                        hard_now.append(float(hk - gk[0]))
        b_hard = min(hard_now, default=float("inf"))

        status = "ok"
        if sol.ok:
            u = self.dynamics.clip_u(sol.U[0])
            X = sol.X
            self._last = (t, sol)
        else:
            u, X, status = self._fallback(t, x, hard, lo, hi)
        u = self.dynamics.clip_u(u)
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
            eps_h=float(np.max(sol.eps_h)) if sol.ok else float("nan"),
            eps_s=float(np.max(sol.eps_s)) if sol.ok else float("nan"),
            cbf=cbf_now,
            b_hard=b_hard,
            dropped_slots=dropped,
            unknown_bodies=tuple(sorted(unknown)),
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
