"""The centralized baseline of Fig. 5: one P3 (eq. 26–30) over every agent's states and inputs.

The joint NLP is assembled from the per-agent problems exactly as :class:`planner.nmpc.NmpcSolver`
builds them — its own NLP (cost, dynamics, input and arena bounds, hard and soft CBF slots with
their slacks, the terminal stage) is taken from that solver's built problem (the ``oracle`` of
its nlpsol) and evaluated on the agent's share of the joint variables — plus, instead of the
tunnels and priorities of eq. 24–25, one agent–agent collision CBF per pair at every stage
k = 1..N_p:

    ‖p_i,k − p_j,k‖ − d_safe − γ_ij(t_k) + ε_H,i,k + ε_H,j,k ≥ 0,

with γ_ij the ramp a tunnel gets (``design_gamma`` of a G-avoid task engaged now: γ∞ = 0.01 m
when the pair is clear, else a recovery ramp) and the agents' own hard slacks, so the exact
penalty keeps it at zero whenever a joint plan exists.

The variables are ordered stage-wise across agents — z_k = (z_k^1, …, z_k^n), v_k = (v_k^1, …,
v_k^n) — and the constraints by stage (dynamics, then every other row of the stage, then the
pairs), the layout fatrop's structure detection needs; each agent's rows keep their order. The
per-agent parameter vectors, bounds, warm starts and solution splitting are the agents' own
solvers'. Pure: no clock, no transport; the time reported is the solver's own.

:class:`JointMember` is an :class:`~planner.agent.AgentPlanner` whose tunnels leave out the
robots planned jointly (they are pair constraints here) and whose P3 solve is answered from the
joint solve (``ask``), so each agent's task sets, CBF slots, fallbacks and last safety layer are
those of the distributed method.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, fields
from typing import Any

import casadi as ca
import numpy as np

from stlfleet.planner.agent import AgentPlanner
from stlfleet.planner.cbf import CbfParams, design_gamma
from stlfleet.planner.nmpc import (
    _OK_STATUS,
    NmpcConfig,
    NmpcInput,
    NmpcSolution,
    NmpcSolver,
    _status_name,
    nlp_options,
)
from stlfleet.planner.stl import Predicate, Task
from stlfleet.planner.tunnel import PredictedPath

__all__ = ["JointMember", "JointNmpc", "JointSolution", "pair_gamma"]


def pair_gamma(h0: float, horizon: int, dt: float, params: CbfParams) -> np.ndarray:
    """γ_ij at the stage times t_1..t_N of a pair whose separation now is ``h0`` = ‖p_i − p_j‖ −
    d_safe: the ramp of a tunnel task (a G-avoid task engaged now, ``planner.agent``)."""
    probe = Task("G", Predicate("avoid", (0.0, 0.0), 1.0), 0.0, horizon * dt, hard=True)
    return design_gamma(probe, h0, 0.0, params)(dt * np.arange(1, horizon + 1))


@dataclass(frozen=True)
class JointSolution:
    """One joint solve: every agent's share (``by_agent``, each with the joint status, iterations
    and solve time) and the joint figures."""

    ok: bool
    status: str
    by_agent: dict[int, NmpcSolution]
    iterations: int
    cost: float
    solver_ms: float
    min_separation: float  # smallest ‖p_i,k − p_j,k‖ over pairs and stages 1..N (m; inf alone)


@dataclass(frozen=True)
class _Joint:
    solver: ca.Function
    lbg: np.ndarray
    ubg: np.ndarray
    x_of: dict[int, np.ndarray]  # agent → joint index of each of its own variables
    g_of: dict[int, np.ndarray]  # agent → joint row of each of its own constraints


@dataclass
class JointNmpc:
    """The joint P3 of the agents whose own solvers are ``members`` (agent id → solver of its
    dynamics and the shared configuration). :meth:`solve` takes each agent's
    :class:`~planner.nmpc.NmpcInput`, as its planner built it, and warm-starts from the last
    joint solution shifted by one stage."""

    members: Mapping[int, NmpcSolver]
    d_safe: float
    cbf: CbfParams = field(default_factory=CbfParams)

    def __post_init__(self) -> None:
        configs = {m.config for m in self.members.values()}
        if len(configs) != 1:
            raise ValueError("the agents of a joint P3 share one NMPC configuration")
        self.config: NmpcConfig = configs.pop()
        self._joints: dict[tuple, _Joint] = {}
        self._lam: tuple[tuple, np.ndarray, np.ndarray] | None = None  # (key, lam_x, lam_g)

    # -- construction --------------------------------------------------------------------------
    def _layout(self, m: NmpcSolver) -> tuple[int, int, int]:
        """Stride, z size and variable count of one agent's stage-wise layout."""
        stride, nz, nw = m._stride, m._nz, m._nw
        assert nw == self.config.horizon * stride + nz, "unexpected P3 layout"
        return stride, nz, nw

    def joint(self, sizes: Mapping[int, tuple[int, int]], solver: str | None = None) -> _Joint:
        """The joint problem for agents with ``sizes`` (agent → slot capacities), built on first
        use."""
        name = solver or self.config.solver
        key = (name, tuple(sorted(sizes.items())))
        if key not in self._joints:
            self._joints[key] = self._build(dict(sorted(sizes.items())), name)
        return self._joints[key]

    def _build(self, sizes: dict[int, tuple[int, int]], solver: str) -> _Joint:
        N = self.config.horizon
        ids = list(sizes)
        # each agent's variables, by (stage, z or v); the joint order is stage-wise across agents
        blocks: list[tuple[int, int, int, np.ndarray]] = []  # (stage, part, agent pos, indices)
        own_n: dict[int, int] = {}
        for pos, i in enumerate(ids):
            stride, nz, nw = self._layout(self.members[i])
            own_n[i] = nw
            for k in range(N + 1):
                o = k * stride
                blocks.append((k, 0, pos, np.arange(o, o + nz)))
                if k < N:
                    blocks.append((k, 1, pos, np.arange(o + nz, o + stride)))
        blocks.sort(key=lambda b: (b[0], b[1], b[2]))
        x_of = {i: np.empty(own_n[i], dtype=int) for i in ids}
        at = 0
        for _k, _part, pos, idx in blocks:
            x_of[ids[pos]][idx] = np.arange(at, at + idx.size)
            at += idx.size
        w = ca.SX.sym("w", at)

        cost = 0
        params: list[ca.SX] = []
        rows: list[tuple[int, int, int, int, ca.SX]] = []  # (stage, class, agent pos, row, expr)
        lb: dict[int, np.ndarray] = {}
        ub: dict[int, np.ndarray] = {}
        for pos, i in enumerate(ids):
            m = self.members[i]
            var = m.variant(*sizes[i])
            nlp = var.solver.oracle()
            stride = m._stride
            p_i = ca.SX.sym(f"p{i}", nlp.size1_in(1))
            params.append(p_i)
            w_i = ca.vertcat(*[w[int(j)] for j in x_of[i]])
            f_i, g_i = nlp(w_i, p_i)
            cost += f_i
            # the stage of each own row from the variables it involves: a row linking stage k to
            # k + 1 is stage k's dynamics, any other row a constraint of the stage it lies in
            rr, cc = _jac_triplet(nlp)
            stage_of = np.asarray(cc) // stride
            lo = np.full(g_i.numel(), N + 1)
            hi = np.full(g_i.numel(), -1)
            np.minimum.at(lo, np.asarray(rr, dtype=int), stage_of)
            np.maximum.at(hi, np.asarray(rr, dtype=int), stage_of)
            for row in range(g_i.numel()):
                dyn = hi[row] > lo[row]
                rows.append((int(lo[row]), 0 if dyn else 1, pos, row, g_i[row]))
            lb[i], ub[i] = var.lbg, var.ubg

        # the pair constraints, one per pair and stage 1..N
        c = self.config
        p_pair = ca.SX.sym("pair_g", len(ids) * (len(ids) - 1) // 2 * N)
        params.append(p_pair)
        pair_rows = []
        for q, (a, b) in enumerate(itertools.combinations(range(len(ids)), 2)):
            ia, ib = ids[a], ids[b]
            ma, mb = self.members[ia], self.members[ib]
            for k in range(1, N + 1):
                za, zb = k * ma._stride, k * mb._stride
                pa = ca.vertcat(w[int(x_of[ia][za])], w[int(x_of[ia][za + 1])])
                pb = ca.vertcat(w[int(x_of[ib][zb])], w[int(x_of[ib][zb + 1])])
                eh_a = w[int(x_of[ia][za + ma.dynamics.nx + ma.dynamics.nu])]
                eh_b = w[int(x_of[ib][zb + mb.dynamics.nx + mb.dynamics.nu])]
                dist = ca.sqrt(ca.sumsqr(pa - pb) + 1e-8)
                pair_rows.append((k, dist - self.d_safe - p_pair[q * N + (k - 1)] + eh_a + eh_b))

        order = sorted(rows, key=lambda r: (r[0], r[1], r[2], r[3]))
        by_stage: dict[int, list[ca.SX]] = {}
        for k, e in pair_rows:
            by_stage.setdefault(k, []).append(e)
        g, lbg, ubg, g_of = _with_pairs(order, ids, lb, ub, by_stage, N)
        eq = [lo_ == hi_ for lo_, hi_ in zip(lbg, ubg, strict=True)]
        nlp = {"x": w, "p": ca.vertcat(*params), "f": cost, "g": ca.vertcat(*g)}
        opts = nlp_options(solver, c, eq)
        n = len(ids)
        return _Joint(
            solver=ca.nlpsol(f"p3_joint{n}_{solver}", solver, nlp, opts),
            lbg=np.asarray(lbg),
            ubg=np.asarray(ubg),
            x_of=x_of,
            g_of=g_of,
        )

    # -- solving --------------------------------------------------------------------------------
    def solve(self, inputs: Mapping[int, NmpcInput]) -> JointSolution:
        """The joint P3 of the agents of ``inputs`` (agent id → its input); never raises for
        numeric trouble — check ``ok``. With one agent it is that agent's own P3."""
        c, N = self.config, self.config.horizon
        ids = sorted(inputs)
        sizes = {
            i: (
                NmpcSolver.bucket(inputs[i].hard.radius.size, c.n_hard),
                NmpcSolver.bucket(inputs[i].soft.radius.size, c.n_soft),
            )
            for i in ids
        }
        jt = self.joint(sizes)
        key = tuple(sorted(sizes.items()))
        nw = sum(x.size for x in jt.x_of.values())
        p_parts, x0, lbx, ubx = [], np.zeros(nw), np.zeros(nw), np.zeros(nw)
        warm = True
        for i in ids:
            m, inp = self.members[i], inputs[i]
            p_parts.append(m._param_vector(inp, m.variant(*sizes[i])))
            lo, hi = m._bounds(inp)
            shifted = m._shifted_warm(inp)
            guess = shifted[0] if shifted is not None else m._initial_guess(inp)
            warm &= shifted is not None
            idx = jt.x_of[i]
            x0[idx], lbx[idx], ubx[idx] = guess, lo, hi
        pos = {i: np.asarray(inputs[i].x0, float)[:2] for i in ids}
        gam = [
            pair_gamma(float(np.linalg.norm(pos[a] - pos[b])) - self.d_safe, N, c.dt, self.cbf)
            for a, b in itertools.combinations(ids, 2)
        ]
        p = np.concatenate([*p_parts, *gam]) if gam else np.concatenate(p_parts)
        finite = np.all(np.isfinite(p)) and all(
            np.all(np.isfinite(inputs[i].pos_lo)) and np.all(np.isfinite(inputs[i].pos_hi))
            for i in ids
        )
        if not finite:
            self.reset()
            return self._failed(ids, "non-finite input", 0.0)
        args: dict[str, Any] = {
            "p": p,
            "lbx": lbx,
            "ubx": ubx,
            "lbg": jt.lbg,
            "ubg": jt.ubg,
            "x0": np.clip(x0, lbx, ubx),
        }
        if warm and self._lam is not None and self._lam[0] == key:
            args.update(lam_x0=self._lam[1], lam_g0=self._lam[2])
        first = self._run(jt, args)
        spent = first[3]
        result = first
        if not first[0] and c.retry_solver and c.retry_solver != c.solver:
            retry = self.joint(sizes, solver=c.retry_solver)
            args = {k: v for k, v in args.items() if k not in ("lam_g0", "lam_x0")}
            result = self._run(retry, args)
            spent += result[3]
            result = (result[0], result[1], f"{result[2]} (after {first[2]})", *result[3:])
        ok, sol, status, _ms, stats = result
        if not ok:
            self.reset()
            return self._failed(ids, status, spent, int(stats.get("iter_count", 0)))
        w = np.asarray(sol["x"]).reshape(-1)
        lam_x = np.asarray(sol["lam_x"]).reshape(-1)
        self._lam = (key, lam_x, np.asarray(sol["lam_g"]).reshape(-1))
        iters = int(stats.get("iter_count", 0))
        cost = float(np.asarray(sol["f"]).reshape(-1)[0])
        by_agent = {}
        for i in ids:
            m, idx = self.members[i], jt.x_of[i]
            w_i = w[idx]
            # the agent's own solver keeps its share, so its shifted warm start is the joint one's
            m._warm = (w_i, lam_x[idx], np.zeros(0))
            m._warm_key = sizes[i]
            X, U, eh, es = m._split(w_i)
            by_agent[i] = NmpcSolution(True, status, X, U, eh, es, iters, cost, spent)
        sep = min(
            (
                float(np.min(np.linalg.norm(by_agent[a].X[1:, :2] - by_agent[b].X[1:, :2], axis=1)))
                for a, b in itertools.combinations(ids, 2)
            ),
            default=float("inf"),
        )
        return JointSolution(True, status, by_agent, iters, cost, spent, sep)

    def _run(self, jt: _Joint, args: dict) -> tuple[bool, Any, str, float, dict]:
        try:
            sol = jt.solver(**args)
            stats = jt.solver.stats()
        except RuntimeError as exc:  # CasADi raises for evaluation errors (NaN in functions)
            return False, None, f"exception: {exc}", 0.0, {}
        w = np.asarray(sol["x"]).reshape(-1)
        status = _status_name(stats.get("return_status", "unknown"))
        ok = bool(np.all(np.isfinite(w))) and (
            bool(stats.get("success", False)) or status in _OK_STATUS
        )
        return ok, sol, status, 1e3 * float(stats.get("t_wall_total", 0.0)), stats

    def _failed(self, ids: Sequence[int], status: str, ms: float, iters: int = 0) -> JointSolution:
        out = {}
        for i in ids:
            m = self.members[i]
            out[i] = NmpcSolution(
                False,
                status,
                np.zeros((self.config.horizon + 1, m.dynamics.nx)),
                np.zeros((self.config.horizon, m.dynamics.nu)),
                np.zeros(self.config.horizon),
                np.zeros(self.config.horizon),
                iters,
                float("nan"),
                ms,
            )
        return JointSolution(False, status, out, iters, float("nan"), ms, float("nan"))

    def reset(self) -> None:
        """Forget every warm start (after a failure)."""
        self._lam = None
        for m in self.members.values():
            m.reset()


def _jac_triplet(nlp: ca.Function) -> tuple[list[int], list[int]]:
    """Rows and columns of the structural non-zeros of ∂g/∂x of an NLP function (x, p) → (f, g)."""
    x = ca.SX.sym("x", nlp.size1_in(0))
    p = ca.SX.sym("p", nlp.size1_in(1))
    g = nlp(x, p)[1]
    r, c = ca.jacobian_sparsity(g, x).get_triplet()
    return list(r), list(c)


def _with_pairs(
    order: list[tuple[int, int, int, int, ca.SX]],
    ids: list[int],
    lb: dict[int, np.ndarray],
    ub: dict[int, np.ndarray],
    pairs: dict[int, list[ca.SX]],
    horizon: int,
) -> tuple[list[ca.SX], list[float], list[float], dict[int, np.ndarray]]:
    """The joint rows: per stage the agents' own rows (dynamics first), then that stage's pairs."""
    g: list[ca.SX] = []
    lbg: list[float] = []
    ubg: list[float] = []
    g_of = {i: np.empty(lb[i].size, dtype=int) for i in ids}
    by_stage: dict[int, list[tuple[int, int, int, int, ca.SX]]] = {}
    for r in order:
        by_stage.setdefault(r[0], []).append(r)
    for k in range(horizon + 1):
        for _st, _cls, pos, row, e in by_stage.get(k, []):
            i = ids[pos]
            g_of[i][row] = len(g)
            g.append(e)
            lbg.append(float(lb[i][row]))
            ubg.append(float(ub[i][row]))
        for e in pairs.get(k, []):
            g.append(e)
            lbg.append(0.0)
            ubg.append(float("inf"))
    return g, lbg, ubg, g_of


@dataclass
class JointMember(AgentPlanner):
    """One agent of a centrally planned fleet: the distributed agent's planner (tasks, CBF slots,
    guidance, fallbacks, the last safety layer) whose tunnels leave out the ``joint`` robots
    (pair constraints of the joint P3 instead) and whose P3 is answered by ``ask`` (the joint
    solve); :attr:`p3` is its own solver, which the joint problem is assembled from."""

    joint: frozenset[str] = frozenset()
    ask: Callable[[int, NmpcInput], NmpcSolution] | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        self.p3 = self.solver
        self.solver = _Asked(self)  # type: ignore[assignment]

    @classmethod
    def of(
        cls,
        planner: AgentPlanner,
        joint: frozenset[str],
        ask: Callable[[int, NmpcInput], NmpcSolution],
    ) -> JointMember:
        """A member with the configuration and task sets of ``planner`` (a fresh planner)."""
        own = {f.name: getattr(planner, f.name) for f in fields(AgentPlanner) if f.init}
        return cls(**own, joint=joint, ask=ask)

    def _tunnel_slots(
        self,
        p: np.ndarray,
        t: float,
        times: np.ndarray,
        paths: Sequence[PredictedPath],
        **kw: Any,
    ) -> list[tuple[np.ndarray, np.ndarray, float, float]]:
        others = [q for q in paths if q.body not in self.joint]
        return super()._tunnel_slots(p, t, times, others, **kw)


@dataclass
class _Asked:
    """Stands in for a member's :class:`NmpcSolver`: the solve is the joint one's."""

    member: JointMember

    def solve(self, inp: NmpcInput) -> NmpcSolution:
        assert self.member.ask is not None, "no joint solve to ask"
        return self.member.ask(self.member.agent_id, inp)

    def reset(self) -> None:
        self.member.p3.reset()
