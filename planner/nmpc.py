"""The CBF-constrained NMPC P3 of eq. 26–30, built once in CasADi and solved every step.

Multiple shooting over N_p stages of Δt (RK4, zero-order hold). Per stage k = 1..N_p:

* hard CBFs (eq. 26): one constraint per hard slot, b_j(x_k, t_k) ≥ −ε_H,k — the exact min of
  eq. 7 over Φ_H (obstacles, the human, tunnel tasks of eq. 24–25); at stage 1, the state the
  applied input leads to, a row the robot keeps now has no slack (``strict_first``,
  :func:`first_rows`);
* soft CBF (eq. 27): smooth min (eq. 7, sharpness η) over the soft slots ≥ −ε_S,k;
* state bounds (eq. 16, the arena) as variable bounds, and input bounds (eq. 17);
* the terminal set (eq. 30) is the stage-N_p instance of the same constraints plus the arena
  bound φ' of eq. 14.

Cost (eq. 28, integrated with step Δt): w_u1‖u_k‖² + w_u2‖(u_k − u_{k−1})/Δt‖² + w_εH ε_H,k² +
w_εS ε_S,k², with u_{−1} the input applied last step, plus an exact-penalty term w_εH,1 ε_H,k: the
quadratic penalty alone trades millimetres of hard-constraint violation for control effort.

Every time-varying quantity — state, previous input, each slot's centre per stage (tunnels and
moving bodies), γ_k(t_k) per stage (which also encodes o_k and engagement: INACTIVE switches a slot
off), radius and predicate sign — is a parameter, so the solver is built once and warm-started
from the shifted previous solution.

Solver setups (``NmpcConfig``; ``benchmarks/nmpc_solve.py`` compares them on recorded instances):
``rti`` (default): one SQP step with hpipm per control step from the shifted plan, accepted
only if its constraint violation is within ``rti_guard``, it needs no hard slack and its soft
slack is within ``rti_soft_guard`` (soft rows that the QP leaves short are first met by raising
ε_S, :meth:`NmpcSolver._rti_point`), else refined by ``solver``: fatrop (``mu_init`` 1e-2) or
IPOPT, then ``retry_solver`` on failure. Without the soft-slack guard RTI missed tasks in the
tight vineyard (a robot stalled behind a neighbour on a plan that one QP does not undo); with
it the four bundled scenarios pass. In real time (:meth:`NmpcSolver.defer_refines`) an RTI point
whose only shortfall is that soft slack — it keeps every hard row and bound within ``rti_guard``
and needs no hard slack — is taken as it is in a step that is already late, and its refinement
runs after the command is out (:meth:`NmpcSolver.refine_pending`), warm-starting the next step;
a refinement for a violation, hard slack or a failed QP still runs inside the step.
``codegen``: the functions as C compiled once per problem shape into a disk cache in the
background (``planner.codegen``), interpreted until ready.

Problem sizes: P3 is built in a few slot capacities (:meth:`NmpcSolver.bucket`), each on first
use: the expressions once per capacity (shared by the rti, fatrop and ipopt instances), then one
CasADi solver per solver name — together 0.1–0.2 s per capacity on an idle core, several times
that on a loaded one. Where a step must not wait for that (real time), :meth:`NmpcSolver.prepare`
builds the full capacity before the mission clock starts and :meth:`NmpcSolver.defer_builds`
stops :meth:`NmpcSolver.solve` from building: a capacity not built yet is solved by the smallest
built instance with room, its extra slots INACTIVE (the same problem: an inactive hard row is
slack by 10³, an inactive soft term adds e^{−η·10³} to the smooth min of eq. 7; the warm start's
constraint multipliers are moved to the rows of whichever instance solves), and the exact one of
the solver that needed it (RTI, or the NLP solver refining it: padded, a refine takes several
times longer) is queued and built by :meth:`NmpcSolver.build_pending` in the caller's idle time
after a step, on the solving thread (CasADi 3.7 is not thread-safe: a build on a second thread
while the first solves crashes the process within seconds — libcasadi segfaults, on either
thread), and used from the first solve after it is ready. Without
``defer_builds`` (``stlfleet simulate``, lockstep) every step uses its exact capacity, built on
first use, so runs stay deterministic (``benchmarks/nmpc_prebuild.py`` measures both).
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from stlfleet.planner.cbf import INACTIVE, smooth_min_sym
from stlfleet.planner.codegen import CodegenCache, Pending
from stlfleet.planner.dynamics import Dynamics


@dataclass(frozen=True)
class NmpcConfig:
    """Horizon, weights (eq. 28) and solver settings of P3."""

    dt: float = 0.1
    horizon: int = 30
    w_u1: float = 1.0
    w_u2: float = 10.0
    w_eps_h: float = 1e6
    w_eps_s: float = 1e3
    w_eps_h_l1: float = 1e6
    # stage 1's hard rows that the robot keeps now (standing still keeps them) without slack:
    # the penalty w_εH,1 is exact only while it exceeds the rows' multipliers, and a robot far
    # behind its γ ramp (ε_S of metres) has multipliers above 10⁶ — in the lane swap the NMPC
    # then planned 2 mm into a post's clearance, step after step, and the safety filter held
    # the robot there for 5 s. Rows the robot already misses keep ε_H (first_rows)
    strict_first: bool = True
    eta: float = 10.0
    n_hard: int = 16
    n_soft: int = 6
    solver: str = "fatrop"
    max_iter: int = 100
    tol: float = 1e-4
    fatrop_mu_init: float = 1e-2  # 1e-3 cuts iterations 10 → 3 (p50) but misses a lane-swap task
    retry_solver: str = "ipopt"  # a second try on the same problem when the first fails ("": none)
    # real-time iteration: one SQP step (exact Hessian, eigenvalues clipped, one hpipm QP) from
    # the shifted plan; when its largest constraint violation exceeds ``rti_guard``, its hard
    # slack exceeds ``tol`` or the QP fails, ``solver`` refines from the RTI point, then
    # ``retry_solver`` as for any failure
    rti: bool = True
    rti_guard: float = 1e-4
    rti_extra_steps: int = 1  # further SQP steps, each checked by the guard, before ``solver``
    # an RTI point that leans on the soft slack ε_S more than this is refined too: one QP from
    # a plan that no longer fits (a new task, a neighbour in the way) keeps the slack where
    # the NLP would drive it down, and the robot makes no progress (∞: off)
    rti_soft_guard: float = 0.05
    # ... unless the NLP confirmed that slack: after a refinement the NLP's ε_S is the floor,
    # and for the next ``rti_soft_confirm`` solves an RTI point within ``rti_soft_guard`` of
    # it is accepted (a task that cannot be met in time needs slack whatever the solver, and
    # refining it every step changed ε_S by under 2 % in 90 % of such steps at ten robots)
    rti_soft_confirm: int = 10
    # in real time (NmpcSolver.defer_refines) the soft guard's refinement runs after the step;
    # when that many in a row were dropped (no time left after the step), the next one runs in
    # the step again: a robot that is always late still gets the NLP's plan once a second
    rti_soft_defer: int = 10
    # hpipm's interior-point mode: speed_abs (the default) stops on the absolute complementarity
    # and skips the residual checks; balance and robust check residuals at ~2× the time. The
    # RTI guard judges the NLP's own constraint violation either way.
    hpipm_mode: str = "speed_abs"
    # where hpipm stops: its largest complementarity residual (res_m_max; in speed_abs mode the
    # only exit test; hpipm's own default is 1e-8). 1e-5 solved the recorded instances of
    # vineyard, vineyard-tight and lane-swap in 0.80–0.83× the time with no failure and first
    # inputs within 0.002 (p99) (benchmarks/nmpc_solve.py, variants rti-qp8 … rti-qp4; 1e-4
    # failed once there). It first moved the lane swap's deadlock onto another course, a robot
    # pinned at a post until it backed off (arriving at 73.5–76.7 s against 66.9 s, deadline
    # 75 s); with ``strict_first`` and the safety filter's tolerance that is gone: sixteen fleet
    # runs, alternating 1e-5 and 1e-8, all arrived at 64.3–64.7 s
    hpipm_res_m: float = 1e-5
    # hpipm's initial barrier parameter (hpipm's default 1e1). With ``hpipm_res_m`` 1e-5, 1e2
    # solved the recorded instances of vineyard, vineyard-tight and lane-swap in 0.86–0.89× the
    # time with no failure (benchmarks/nmpc_solve.py, variants rti-mu1 … rti-mu4), but in closed
    # loop the lane swap's agent 2 then met 10 of its 11 tasks
    hpipm_mu0: float = 1e1
    # the soft-slot room of the instance a step is solved in: "fit" — the bucket of the step's
    # own slots (``NmpcSolver.bucket``), "full" — always ``n_soft``, "auto" — full once builds
    # are deferred (real time), else fit. P3 has one soft row per stage however many soft
    # slots it holds, so the full room costs a few terms of that row's smooth minimum (~6 % of
    # the solve time) and leaves one instance per hard size, all of them built by ``prepare``
    soft_room: str = "auto"
    # the solvers' functions as generated C, compiled once per problem shape in the background
    # and cached (planner.codegen); the interpreted solver runs until the library is ready
    codegen: bool = False
    codegen_dir: str = ""  # "" → $STLFLEET_CACHE or ~/.cache/stlfleet
    codegen_flags: str = "-O1"  # -O3 runs a little faster and compiles several times longer


@dataclass(frozen=True)
class Slots:
    """Numbers for a block of CBF slots over the horizon (n slots × N stages)."""

    centers: np.ndarray  # (n, N, 2) metres
    gamma: np.ndarray  # (n, N), INACTIVE where the slot does not constrain
    radius: np.ndarray  # (n,)
    sign: np.ndarray  # (n,) +1 reach, −1 avoid

    def padded(self, n: int, horizon: int) -> Slots:
        """These slots followed by inactive ones up to ``n``."""
        extra = n - self.radius.size
        if extra == 0:
            return self
        if extra < 0:
            raise ValueError(f"{self.radius.size} slots do not fit in {n}")
        e = Slots.empty(extra, horizon)
        return Slots(
            np.concatenate([self.centers.reshape(-1, horizon, 2), e.centers]),
            np.concatenate([self.gamma.reshape(-1, horizon), e.gamma]),
            np.concatenate([self.radius, e.radius]),
            np.concatenate([self.sign, e.sign]),
        )

    def first_values(self, position: np.ndarray) -> np.ndarray:
        """h − γ of every slot at stage 1 for a robot at ``position`` (m), h as in P3, whose
        distance carries the same 1e-8 under the root."""
        if not self.radius.size:
            return np.zeros(0)
        d = self.centers[:, 0, :] - np.asarray(position[:2], float)
        h = self.sign * (self.radius - np.sqrt(np.einsum("ki,ki->k", d, d) + 1e-8))
        return h - self.gamma[:, 0]

    @staticmethod
    def empty(n: int, horizon: int) -> Slots:
        return Slots(
            centers=np.zeros((n, horizon, 2)),
            gamma=np.full((n, horizon), INACTIVE),
            radius=np.zeros(n),
            sign=-np.ones(n),
        )


@dataclass(frozen=True)
class NmpcInput:
    x0: np.ndarray
    u_prev: np.ndarray
    hard: Slots
    soft: Slots
    pos_lo: np.ndarray  # (N, 2) lower position bound per stage
    pos_hi: np.ndarray  # (N, 2)
    # the plan's start time (s): the warm start moves the last plan on by the stages that
    # passed since its own start (more than one after a skipped step); None: one stage
    t0: float | None = None

    @functools.cached_property
    def first_allowance(self) -> np.ndarray:
        """How far standing still leaves each hard row of stage 1 below zero (eq. 26):
        max(0, γ_j,1 − h_j(p_0)) — zero for every row the robot keeps now. Computed once per
        input: the parameters and the bounds of every solver a step calls read it."""
        return np.maximum(0.0, -self.hard.first_values(self.x0))


@dataclass(frozen=True)
class NmpcSolution:
    ok: bool
    status: str
    X: np.ndarray  # (N+1, nx)
    U: np.ndarray  # (N, nu)
    eps_h: np.ndarray  # (N,)
    eps_s: np.ndarray  # (N,)
    iterations: int
    cost: float
    solver_ms: float = 0.0
    # (hard, soft) slot room of the P3 instance that gave this solution: larger than the
    # capacity the input needs when it was solved padded (NmpcSolver.defer_builds)
    capacity: tuple[int, int] = (0, 0)


@dataclass(frozen=True)
class _Variant:
    n_hard: int
    n_soft: int
    solver: ca.Function
    lbg: np.ndarray
    ubg: np.ndarray
    g: ca.Function  # the constraint rows g(w, p), for the violation of an RTI step
    rti: bool = False
    plugin: str = ""
    opts: dict = field(default_factory=dict)
    compiled: bool = False
    # the soft-CBF row of stages 1..N in g, and ε_S of those stages in w (carried in z_k and in
    # v_{k−1}): empty without soft slots
    soft_rows: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    soft_w: np.ndarray = field(default_factory=lambda: np.zeros((2, 0), int))


@dataclass(frozen=True)
class _Refine:
    """A soft-slack refinement put off until after the step (:meth:`NmpcSolver.defer_refines`):
    the step's input and capacity, the solver arguments with the RTI point as initial guess,
    and the constraint multipliers of the warm start."""

    inp: NmpcInput
    key: tuple[int, int]
    args: dict
    lam_g: np.ndarray | None


_FATROP_STATUS = {0: "Solve_Succeeded", 1: "Maximum_Iterations_Exceeded"}
HPIPM_MODES = ("speed_abs", "speed", "balance", "robust")
KEPT = 1e-6  # m: a stage-1 hard row that standing still keeps to within this has no slack
SOFT_ROOMS = ("auto", "fit", "full")


class _BufferedCall:
    """A CasADi solver called through its FunctionBuffer: its inputs and outputs live in numpy
    arrays kept for the solver's lifetime, so a call converts nothing (a call with a dict
    turns every input and output into a DM, ~0.4–0.6 ms per RTI step of P3).

    CasADi sets no ``t_wall_total`` for a buffered call: the call's time is measured with the
    ``timer`` given (a monotonic clock of the caller's process), else summed from CasADi's
    timers of the solver's parts, which keep running (for sqpmethod: the QP, derivatives,
    convexification, line search — ~0.15 ms short of the whole). Only for solvers whose work
    CasADi times in parts (not IPOPT or fatrop, whose own linear algebra is untimed)."""

    def __init__(self, fn: ca.Function) -> None:
        self.fn = fn
        self._buf, self._eval = fn.buffer()
        self._index = {name: i for i, name in enumerate(fn.name_in())}
        self._default = [float(fn.default_in(i)) for i in range(fn.n_in())]
        self._args = [np.zeros(fn.nnz_in(i)) for i in range(fn.n_in())]
        self._res = [np.zeros(fn.nnz_out(i)) for i in range(fn.n_out())]
        self._names_out = fn.name_out()
        for i, a in enumerate(self._args):
            self._buf.set_arg(i, memoryview(a))
        for i, r in enumerate(self._res):
            self._buf.set_res(i, memoryview(r))
        self._timers: dict[str, float] | None = None

    def __call__(
        self, args: dict, timer: Callable[[], float] | None = None
    ) -> tuple[dict[str, np.ndarray], dict, float]:
        """Outputs (copies) by name, the solver's stats, and the call's time in ms."""
        for name, i in self._index.items():
            value = args.get(name)
            if value is None:
                self._args[i].fill(self._default[i])
            else:
                np.copyto(self._args[i], np.asarray(value, float).reshape(-1))
        t0 = timer() if timer is not None else 0.0
        self._eval()
        t1 = timer() if timer is not None else 0.0
        stats = self._buf.stats()
        timers = {k: v for k, v in stats.items() if k.startswith("t_wall_") and k != "t_wall_total"}
        before = self._timers or {}
        ms = 1e3 * sum(v - before.get(k, 0.0) for k, v in timers.items())
        self._timers = timers
        if timer is not None:
            ms = 1e3 * (t1 - t0)
        return {n: r.copy() for n, r in zip(self._names_out, self._res, strict=True)}, stats, ms


def _status_name(raw: object) -> str:
    """IPOPT reports names, fatrop integer codes (0 success, 1 iteration cap)."""
    if isinstance(raw, int):
        return _FATROP_STATUS.get(raw, f"fatrop_status_{raw}")
    return str(raw)


_RTI_STATUS = {"Maximum_Iterations_Exceeded", "Solve_Succeeded", "Succeeded"}
_OK_STATUS = {"Solve_Succeeded", "Solved_To_Acceptable_Level", "Succeeded"}


@dataclass
class NmpcSolver:
    """P3 for one robot model, built once; :meth:`solve` warm-starts from the last solution."""

    dynamics: Dynamics
    config: NmpcConfig = field(default_factory=NmpcConfig)
    timer: Callable[[], float] | None = None
    """Seconds from a monotonic clock, given by the process that runs the planner (the planner
    reads no clock itself): with it, an RTI step's ``solver_ms`` is the wall time of the solver
    call, as CasADi's ``t_wall_total`` of a plain call; without it, the sum of CasADi's timers
    of the solver's parts (~0.15 ms less: sqpmethod's own bookkeeping is untimed)."""

    def __post_init__(self) -> None:
        d, c = self.dynamics, self.config
        for name in (c.solver, c.retry_solver or "ipopt"):  # "" retries with nothing
            if name not in ("ipopt", "fatrop"):
                raise ValueError(f"unknown NMPC solver {name!r}; use 'ipopt' or 'fatrop'")
        if c.hpipm_mode not in HPIPM_MODES:
            raise ValueError(f"unknown hpipm_mode {c.hpipm_mode!r}; use {', '.join(HPIPM_MODES)}")
        for name in ("hpipm_res_m", "hpipm_mu0"):
            if not getattr(c, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(c, name)!r}")
        for name in ("rti_soft_confirm", "rti_soft_defer"):
            value = getattr(c, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"{name} must be an int >= 0, got {value!r}")
        if c.soft_room not in SOFT_ROOMS:
            raise ValueError(f"unknown soft_room {c.soft_room!r}; use {', '.join(SOFT_ROOMS)}")
        # stage-wise layout (what fatrop's structure detection needs, and fine for IPOPT):
        # z_k = (x_k, u_{k-1}, ε_H,k, ε_S,k) for k = 0..N and v_k = (u_k, ε_H,k+1, ε_S,k+1)
        # for k = 0..N-1; the previous input and the slacks are carried as states so that the
        # Δu cost and the stage-k CBF constraints only involve stage k's variables.
        self._nz = d.nx + d.nu + 2
        self._nv = d.nu + 2
        self._stride = self._nz + self._nv
        self._nw = c.horizon * self._stride + self._nz
        self._variants: dict[tuple[str, int, int], _Variant] = {}
        self._fixed_bounds: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._warm: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._warm_key: tuple[int, int] | None = None
        self._warm_size: tuple[int, int] | None = None  # room of the instance that gave _warm
        self._warm_t0: float | None = None  # the start time of the plan in _warm
        self._soft_floor = (0.0, 0)  # (ε_S the NLP last confirmed, solves it still holds for)
        self._pending: dict[tuple[str, int, int], Pending] = {}
        # deferred builds (defer_builds): the keys queued for build_pending
        self.deferred = False
        # deferred soft refines (defer_refines): the one refine_pending runs, if any
        self.defer_soft = False
        self._refine: _Refine | None = None
        self.deferred_refines = 0
        """Soft-slack refinements run by :meth:`refine_pending` (after a step's command)."""
        self.dropped_refines = 0
        """Soft-slack refinements put off and then dropped: the next solve came first."""
        self._dropped_in_a_row = 0  # since the last refinement that ran (rti_soft_defer)
        self.builds_in_solve = 0
        """Instances built inside :meth:`solve` (every first use unless builds are deferred;
        with deferral only when no built instance has room)."""
        self.padded_solves = 0
        """Solver calls answered by a larger instance than the input's capacity."""
        self.failed_builds: set[tuple[str, int, int]] = set()
        self._queue: list[tuple[str, int, int]] = []
        self._pbuf: dict[tuple[int, int], np.ndarray] = {}
        self._problems: dict[tuple[int, int], tuple[dict, list[str], ca.Function]] = {}
        self._pbuf_pad: dict[tuple[int, int], np.ndarray] = {}
        self._calls: dict[int, _BufferedCall] = {}  # by id of the RTI solver Function
        self.codegen: CodegenCache | None = None
        if c.codegen:
            flags = tuple(c.codegen_flags.split())
            where = {"directory": Path(c.codegen_dir)} if c.codegen_dir else {}
            self.codegen = CodegenCache(flags=flags, **where)

    @staticmethod
    def bucket(n: int, cap: int) -> int:
        """Slot capacity used for ``n`` needed slots: the next of 0, 2, 4, 8, 12, 16, 24, 32,
        48, 64, … (≤ cap). Beyond 16 the sizes grow by half and a third in turn: a fleet of
        many neighbours needs fewer sizes built (each is a build off the step in real time),
        and an input padded to its size carries at most half as many inactive rows again."""
        if n > cap:
            raise ValueError(f"{n} slots needed but the solver has room for {cap}")
        for b in (0, 2, 4, 8, 12, 16):
            if n <= b:
                return min(b, cap)
        b = 16
        while b < n:
            b = b * 3 // 2 if b & (b - 1) == 0 else b * 4 // 3
        return min(cap, b)

    def capacity(self, inp: NmpcInput) -> tuple[int, int]:
        """(n_hard, n_soft) room of the instance that solves ``inp``: the buckets of its slots,
        with the full soft room when ``soft_room`` is "full", or "auto" and builds are deferred;
        ValueError when they do not fit the configured room."""
        c = self.config
        n_soft = self.bucket(inp.soft.radius.size, c.n_soft)
        if c.soft_room == "full" or (c.soft_room == "auto" and self.deferred):
            n_soft = c.n_soft
        return self.bucket(inp.hard.radius.size, c.n_hard), n_soft

    def variant(self, n_hard: int, n_soft: int, solver: str | None = None) -> _Variant:
        """The P3 instance with room for ``n_hard`` hard and ``n_soft`` soft slots, built now if
        it is not yet (inequalities of slots that are never active still cost solver time, so
        problems are built in a few sizes and the smallest that fits is used)."""
        name = solver or self.config.solver
        key = (name, n_hard, n_soft)
        if key not in self._variants:
            var, pending = self._build_and_request(key)
            self._install(key, var, pending)
        if key in self._pending:
            self._swap_in_compiled(key)
        return self._variants[key]

    def _build_and_request(self, key: tuple[str, int, int]) -> tuple[_Variant, Pending | None]:
        """Build ``key`` = (solver, n_hard, n_soft) and ask for its compiled library (codegen)."""
        name, n_hard, n_soft = key
        var = self._build(n_hard, n_soft, name)
        pending = None
        if self.codegen is not None and name != "ipopt":  # compiled ipopt is no faster
            pending = self.codegen.request(var.solver, f"p3_{name}_{n_hard}_{n_soft}")
        return var, pending

    def _install(self, key: tuple[str, int, int], var: _Variant, pending: Pending | None) -> None:
        self._variants[key] = var
        if pending is not None:
            self._pending[key] = pending

    # -- building ahead of need (real time) ---------------------------------------------------
    def chain(self) -> tuple[str, ...]:
        """The solvers a step may call, in order: ``rti`` (when on), ``solver``, then
        ``retry_solver`` (when set and different)."""
        c = self.config
        names = (["rti"] if c.rti else []) + [c.solver]
        if c.retry_solver and c.retry_solver != c.solver:
            names.append(c.retry_solver)
        return tuple(names)

    def prepare(self, sizes: Iterable[tuple[int, int]] | None = None) -> int:
        """Build now, for every solver of :meth:`chain`, the instances with room for ``sizes``
        ((n_hard, n_soft) pairs; default: the configured capacity, which every input fits
        padded, and the RTI instances of :meth:`ladder`); returns how many were built. Call it
        before the mission clock starts. It changes no result: without :meth:`defer_builds`
        each step still uses its own capacity."""
        c = self.config
        wanted = [(c.n_hard, c.n_soft)] if sizes is None else list(sizes)
        built = 0
        for n_hard, n_soft in wanted:
            if n_hard > c.n_hard or n_soft > c.n_soft:
                raise ValueError(
                    f"capacity ({n_hard}, {n_soft}) exceeds the configured ({c.n_hard}, {c.n_soft})"
                )
            for name in self.chain():
                if (name, n_hard, n_soft) not in self._variants:
                    self.variant(n_hard, n_soft, solver=name)
                    built += 1
        if sizes is None and c.rti:
            # and the RTI instance of every smaller hard capacity, with the full soft room: the
            # exact instance of every real-time step (soft_room "auto"), so that none is solved
            # padded or built during the mission (a fleet of many neighbours has a large
            # capacity, 50 hard slots for ten robots, and a QP padded to all of it costs several
            # times one of its own size)
            for n_hard in self.ladder():
                if ("rti", n_hard, c.n_soft) not in self._variants:
                    self.variant(n_hard, c.n_soft, solver="rti")
                    built += 1
        return built

    def ladder(self) -> tuple[int, ...]:
        """The hard-slot room of the RTI instances :meth:`prepare` builds besides the full
        capacity: every :meth:`bucket` below it (0, 2, 4, 8, 12, 16, 24, …), each with the full
        soft room."""
        cap = self.config.n_hard
        return tuple(sorted({self.bucket(n, cap) for n in range(cap + 1)} - {cap}))

    def defer_builds(self) -> None:
        """From now on :meth:`solve` builds nothing while a built instance has room: a capacity
        not built yet is solved padded by the smallest built one that fits and queued, and
        queued instances are built when the caller runs :meth:`build_pending` (its idle time
        between steps, on the solving thread: see the module docstring). The exact instance is
        used from the first solve after it is built. Real time only: when an instance is ready
        depends on the wall clock, so results are not reproducible."""
        self.deferred = True

    def defer_refines(self, on: bool = True) -> None:
        """From now on (until called with ``on`` False) an RTI point that falls short only on the
        soft guard (``rti_soft_guard``: it meets every other row and bound within ``rti_guard``
        and needs no hard slack, so it is as safe as any accepted RTI step) is returned at once,
        and the NLP refinement that the guard asks for is kept for :meth:`refine_pending`, to
        run in the caller's idle time after the step's command is out. Its solution then
        warm-starts the next solve and confirms its slack (``rti_soft_confirm``), as a
        refinement inside the step does; a refinement not run before the next solve is dropped,
        and after ``rti_soft_defer`` dropped in a row the next one runs inside the step. For a
        step that is already late (real time only: it depends on the wall clock); a step on
        time refines inside, since a robot acting on the unrefined point makes less progress."""
        self.defer_soft = on

    @property
    def refine_waiting(self) -> bool:
        """Whether a soft-slack refinement waits for :meth:`refine_pending`."""
        return self._refine is not None

    def refine_pending(self) -> bool:
        """Run the soft-slack refinement the last solve put off (:meth:`defer_refines`) from
        that solve's RTI point; on success its solution becomes the warm start (the same plan
        start time) and its ε_S the confirmed floor. On failure the RTI plan stays the warm
        start (it was accepted safe). Returns whether a refinement ran."""
        r, self._refine = self._refine, None
        if r is None:
            return False
        var = self._pick(self.config.solver, r.key)
        run = self._refine_with(var, r.inp, r.args, r.lam_g)
        self.deferred_refines += 1
        if run[0]:
            self._finish(run, r.key, var, 0.0, t0=r.inp.t0)
        return True

    def _refine_with(
        self, var: _Variant, inp: NmpcInput, args: dict, lam_g: np.ndarray | None
    ) -> tuple[bool, np.ndarray, dict, NmpcSolution]:
        """One call of the NLP solver ``var`` on ``inp`` from ``args`` (in the step or after it,
        :meth:`refine_pending`); with RTI on, a success confirms its ε_S for the next
        ``rti_soft_confirm`` solves."""
        c = self.config
        run = self._run(
            var, self._args_for(var, args, self._param_vector(inp, var), lam_g), inp.hard
        )
        self._dropped_in_a_row = 0
        if c.rti and run[0]:
            self._soft_floor = (float(np.max(run[-1].eps_s)), c.rti_soft_confirm)
        return run

    def built_sizes(self) -> tuple[tuple[str, int, int], ...]:
        """(solver, n_hard, n_soft) of every instance built so far."""
        return tuple(self._variants)

    @property
    def pending_builds(self) -> tuple[tuple[str, int, int], ...]:
        """(solver, n_hard, n_soft) queued, oldest first."""
        return tuple(self._queue)

    def build_pending(self, limit: int = 1) -> int:
        """Build up to ``limit`` queued instances (call it in idle time after a step, one at a
        time: each blocks for tens of ms to a few hundred on a loaded machine); they are used
        from the next solve. Returns how many were built."""
        done = 0
        while done < limit and self._queue:
            self._build_queued(self._queue[0])
            done += 1
        return done

    def _enqueue(self, key: tuple[str, int, int]) -> None:
        if key not in self._queue and key not in self.failed_builds:
            self._queue.append(key)

    def _build_queued(self, key: tuple[str, int, int]) -> None:
        """Build ``key`` for the next solve; one that fails is not queued again (its inputs stay
        padded)."""
        self._queue.remove(key)
        try:
            var, pending = self._build_and_request(key)
        except Exception:  # a build failing must not end the solving
            self.failed_builds.add(key)
            return
        self._install(key, var, pending)

    def _pick(self, name: str, key: tuple[int, int]) -> _Variant:
        """The instance of solver ``name`` to solve an input of capacity ``key`` with: the exact
        one; with deferred builds, while that is not built, the smallest built one with room
        (the exact one is queued), and only when none has room, the exact one built now."""
        exact = (name, *key)
        if exact in self._variants or not self.deferred:
            if exact not in self._variants:
                self.builds_in_solve += 1
            return self.variant(*key, solver=name)
        roomy = [k for k in self._variants if k[0] == name and k[1] >= key[0] and k[2] >= key[1]]
        if not roomy:  # not prepared: nothing to pad into
            self.builds_in_solve += 1
            return self.variant(*key, solver=name)
        # every solver gets its exact size, the refining ones too: they run on a few steps in
        # a hundred, but padded to a fleet's capacity (53 hard slots for ten robots) a solve
        # takes several times one of its own size (100 recorded instances of a ten-robot
        # vineyard: fatrop p50 28 against 10 ms, ipopt p99 219 against 27 ms;
        # benchmarks/nmpc_prebuild.py --refine), and refines of many iterations took seconds
        # in real time; building one size takes 0.15-0.5 s, off the step
        self._enqueue(exact)
        self.padded_solves += 1
        best = min(roomy, key=lambda k: (k[1] + k[2], k[1]))
        return self.variant(best[1], best[2], solver=name)

    def _swap_in_compiled(self, key: tuple[str, int, int]) -> None:
        """Replace the interpreted solver of ``key`` by the compiled one once its library is
        built; a library that failed to build or load leaves the interpreted one for good."""
        pending = self._pending[key]
        lib = pending.library()
        if lib is None:
            if pending.failed:
                del self._pending[key]
            return
        del self._pending[key]
        var = self._variants[key]
        try:
            fn = ca.nlpsol(f"p3c_{key[0]}_{key[1]}_{key[2]}", var.plugin, str(lib), var.opts)
        except RuntimeError:
            return
        self._calls.pop(id(var.solver), None)  # the interpreted solver's buffers go with it
        self._variants[key] = replace(var, solver=fn, compiled=True)

    def wait_compiled(self, timeout: float | None = None) -> bool:
        """Block until every library requested so far is built (tests, benchmarks); True when
        all of them are swapped in."""
        for key, pending in list(self._pending.items()):
            pending.wait(timeout)
            self._swap_in_compiled(key)
        return not self._pending

    # -- construction ----------------------------------------------------------------------
    def _problem(self, nH: int, nS: int) -> tuple[dict, list[str], ca.Function]:
        """P3 with room for ``nH`` hard and ``nS`` soft slots as expressions (x, p, f, g), the
        kind of each row of g and g(w, p): formulated once per size and shared by the
        instances of every solver (formulating is over half of an instance's build time)."""
        got = self._problems.get((nH, nS))
        if got is None:
            got = self._problems[(nH, nS)] = self._formulate(nH, nS)
        return got

    def _formulate(self, nH: int, nS: int) -> tuple[dict, list[str], ca.Function]:
        d, c = self.dynamics, self.config
        N, nx, nu = c.horizon, d.nx, d.nu
        p_x0 = ca.SX.sym("x0", nx)
        p_up = ca.SX.sym("u_prev", nu)
        p_hc = ca.SX.sym("hard_c", 2 * nH * N)
        p_hg = ca.SX.sym("hard_g", nH * N)
        p_hr = ca.SX.sym("hard_r", nH)
        p_hs = ca.SX.sym("hard_s", nH)
        p_sc = ca.SX.sym("soft_c", 2 * nS * N)
        p_sg = ca.SX.sym("soft_g", nS * N)
        p_sr = ca.SX.sym("soft_r", nS)
        p_ss = ca.SX.sym("soft_s", nS)
        # stage 1's hard rows (first_rows): which keep ε_H, and the offset of the others
        p_hq = ca.SX.sym("hard_q", nH)
        p_ha = ca.SX.sym("hard_a", nH)
        params = [p_x0, p_up, p_hc, p_hg, p_hr, p_hs, p_sc, p_sg, p_sr, p_ss, p_hq, p_ha]

        zs = [ca.SX.sym(f"z{k}", self._nz) for k in range(N + 1)]
        vs = [ca.SX.sym(f"v{k}", self._nv) for k in range(N)]
        w = []
        for k in range(N):
            w += [zs[k], vs[k]]
        w.append(zs[N])

        xs_, us_ = ca.SX.sym("xs", nx), ca.SX.sym("us", nu)
        shoot = ca.Function("F", [xs_, us_], [d.rk4_sym(xs_, us_, c.dt)])

        def dist(p: ca.SX, cx: ca.SX, cy: ca.SX) -> ca.SX:
            return ca.sqrt((p[0] - cx) ** 2 + (p[1] - cy) ** 2 + 1e-8)

        def per_stage(centers: ca.SX, gammas: ca.SX, n: int) -> tuple[ca.SX, ...]:
            """(N × n) matrices of the slots' centre x, centre y and γ: row k−1 is stage k
            (slot j, stage k at index j·N + k − 1, centres as (x, y) pairs)."""
            xy = ca.reshape(centers, 2, n * N)
            return (
                ca.reshape(xy[0, :], N, n),
                ca.reshape(xy[1, :], N, n),
                ca.reshape(gammas, N, n),
            )

        hard_x, hard_y, hard_g = per_stage(p_hc, p_hg, nH)
        soft_x, soft_y, soft_g = per_stage(p_sc, p_sg, nS)
        g: list[ca.SX] = []
        g_kind: list[str] = []

        def path(k: int) -> ca.SX:
            """CBF constraints of stage k ≥ 1 (state z_k, times t_k), and its slack cost; the
            slots of a stage as vectors (the same scalar expressions, built in fewer calls)."""
            z = zs[k]
            p, eh, es = z[:2], z[nx + nu], z[nx + nu + 1]
            if nH:
                cx, cy, gk = (a[k - 1, :].T for a in (hard_x, hard_y, hard_g))
                h = p_hs * (p_hr - dist(p, cx, cy))
                strict = k == 1 and c.strict_first
                g.append(h - gk + (p_hq * eh + p_ha if strict else eh))
                g_kind.extend(["ge"] * nH)
            if nS:
                cx, cy, gk = (a[k - 1, :].T for a in (soft_x, soft_y, soft_g))
                h = p_ss * (p_sr - dist(p, cx, cy))
                g.append(smooth_min_sym([h - gk], c.eta) + es)
                g_kind.append("ge")
            return c.dt * (c.w_eps_h * eh**2 + c.w_eps_h_l1 * eh + c.w_eps_s * es**2)

        cost = 0
        for k in range(N):
            z, v = zs[k], vs[k]
            x, up, u = z[:nx], z[nx : nx + nu], v[:nu]
            g.append(zs[k + 1] - ca.vertcat(shoot(x, u), u, v[nu], v[nu + 1]))
            g_kind += ["eq"] * self._nz
            if k == 0:  # initial condition (eq. 15) and the input applied last step
                g.append(z - ca.vertcat(p_x0, p_up, 0, 0))
                g_kind += ["eq"] * self._nz
            else:
                cost += path(k)
            du = (u - up) / c.dt
            cost += c.dt * (c.w_u1 * ca.sumsqr(u) + c.w_u2 * ca.sumsqr(du))
        cost += path(N)  # terminal stage: the set C_F of eq. 30

        nlp = {"x": ca.vertcat(*w), "p": ca.vertcat(*params), "f": cost, "g": ca.vertcat(*g)}
        return nlp, g_kind, ca.Function(f"g_{nH}_{nS}", [nlp["x"], nlp["p"]], [nlp["g"]])

    def _build(self, nH: int, nS: int, solver: str) -> _Variant:
        c, N = self.config, self.config.horizon
        if solver not in ("ipopt", "fatrop", "rti"):
            raise ValueError(f"unknown NMPC solver {solver!r}; use 'ipopt' or 'fatrop'")
        nlp, g_kind, g_fn = self._problem(nH, nS)
        if solver in ("ipopt", "fatrop"):
            opts = nlp_options(solver, c, [k == "eq" for k in g_kind])
        elif solver == "rti":
            # hpipm takes the stage structure explicitly: per stage k the dynamics rows (nz) and
            # then ng_k rows on (z_k, v_k) — the initial condition at stage 0, the CBF rows after
            nrow = nH + (1 if nS else 0)
            opts = {
                "qpsol": "hpipm",
                "max_iter": 1,
                "max_iter_ls": 0,
                "hessian_approximation": "exact",
                "convexify_strategy": "eigen-clip",
                "print_header": False,
                "print_iteration": False,
                "print_status": False,
                "print_time": False,
                "record_time": True,
                "error_on_fail": False,
                "qpsol_options": {
                    "N": N,
                    "nx": [self._nz] * (N + 1),
                    "nu": [self._nv] * N + [0],
                    "ng": [self._nz] + [nrow] * N,
                    "error_on_fail": False,
                    "print_time": False,
                    "hpipm": {
                        "mode": c.hpipm_mode,
                        "iter_max": 50,
                        "res_m_max": c.hpipm_res_m,
                        "mu0": c.hpipm_mu0,
                    },
                },
            }
            solver_plugin = "sqpmethod"
        else:
            raise ValueError(f"unknown NMPC solver {solver!r}; use 'ipopt' or 'fatrop'")
        if solver != "rti":
            solver_plugin = solver
        soft_rows, soft_w = self._soft_layout(nH, nS)
        return _Variant(
            n_hard=nH,
            n_soft=nS,
            solver=ca.nlpsol(f"p3_{solver}_{nH}_{nS}", solver_plugin, nlp, opts),
            lbg=np.zeros(len(g_kind)),
            ubg=np.array([0.0 if k == "eq" else np.inf for k in g_kind]),
            g=g_fn,
            rti=solver == "rti",
            plugin=solver_plugin,
            opts=opts,
            soft_rows=soft_rows,
            soft_w=soft_w,
        )

    def _soft_layout(self, nH: int, nS: int) -> tuple[np.ndarray, np.ndarray]:
        """Where the soft-CBF row of each stage k = 1..N sits in g, and its ε_S in w (z_k's
        copy, then v_{k−1}'s). Rows: dynamics 0 and the initial condition (nz each), then per
        stage k = 1..N−1 its dynamics rows (nz) and m = nH + 1 CBF rows, the soft one last,
        then the m rows of stage N (as in :meth:`_shift_rows`)."""
        if not nS:
            return np.zeros(0, int), np.zeros((2, 0), int)
        N, nz, s = self.config.horizon, self._nz, self._stride
        nx, nu, m = self.dynamics.nx, self.dynamics.nu, nH + 1
        k = np.arange(1, N + 1)
        rows = 2 * nz + (k - 1) * (nz + m) + nz + nH
        rows[-1] -= nz  # stage N has no dynamics rows of its own
        in_z = k * s + nx + nu + 1
        in_v = (k - 1) * s + nz + nu + 1
        return rows, np.vstack([in_z, in_v])

    # -- helpers ---------------------------------------------------------------------------
    def _param_vector(self, inp: NmpcInput, var: _Variant) -> np.ndarray:
        """The parameter vector of ``var`` for ``inp``, written into a buffer kept per problem
        size: the slots of ``inp`` first, the rest left as inactive padding."""
        N = self.config.horizon
        nH, nS = var.n_hard, var.n_soft
        buf = self._pbuf.get((nH, nS))
        if buf is None:
            pad_h, pad_s = Slots.empty(nH, N), Slots.empty(nS, N)
            buf = np.concatenate(
                [np.zeros(self.dynamics.nx + self.dynamics.nu)]
                + [a.reshape(-1) for a in (pad_h.centers, pad_h.gamma, pad_h.radius, pad_h.sign)]
                + [a.reshape(-1) for a in (pad_s.centers, pad_s.gamma, pad_s.radius, pad_s.sign)]
                + [np.ones(nH), np.zeros(nH)]
            )
            self._pbuf[(nH, nS)] = buf
            self._pbuf_pad[(nH, nS)] = buf.copy()
        buf[:] = self._pbuf_pad[(nH, nS)]
        nx, nu = self.dynamics.nx, self.dynamics.nu
        buf[:nx] = inp.x0
        buf[nx : nx + nu] = inp.u_prev
        o = nx + nu
        for s, n in ((inp.hard, nH), (inp.soft, nS)):
            m = s.radius.size
            if m > n:
                raise ValueError(f"{m} slots do not fit in {n}")
            buf[o : o + 2 * m * N] = s.centers.reshape(-1)
            o += 2 * n * N
            buf[o : o + m * N] = s.gamma.reshape(-1)
            o += n * N
            buf[o : o + m] = s.radius
            o += n
            buf[o : o + m] = s.sign
            o += n
        m = inp.hard.radius.size
        buf[o : o + m], buf[o + nH : o + nH + m] = first_rows(inp)
        return buf

    def _bounds(self, inp: NmpcInput) -> tuple[np.ndarray, np.ndarray]:
        """Variable bounds: the fixed input box (eq. 17) and slack signs, built once, with the
        per-stage position bounds (eq. 16) of ``inp`` written in — no per-stage Python loop."""
        if self._fixed_bounds is None:
            d, N = self.dynamics, self.config.horizon
            nx, nu, nz = d.nx, d.nu, self._nz
            umax = np.asarray(d.u_max)
            lbw, ubw = np.full(self._nw, -np.inf), np.full(self._nw, np.inf)
            for k in range(N + 1):
                o = k * self._stride
                if k >= 1:
                    lbw[o + nx : o + nx + nu] = -umax
                    ubw[o + nx : o + nx + nu] = umax
                    lbw[o + nx + nu : o + nz] = 0.0
                if k < N:
                    lbw[o + nz : o + nz + nu] = -umax
                    ubw[o + nz : o + nz + nu] = umax
                    lbw[o + nz + nu : o + self._stride] = 0.0
            pos = self._stride * np.arange(1, N + 1)[:, None] + np.arange(2)[None, :]
            self._fixed_bounds = (lbw, ubw, pos)
        lbw0, ubw0, pos = self._fixed_bounds
        lbw, ubw = lbw0.copy(), ubw0.copy()
        lbw[pos] = inp.pos_lo
        ubw[pos] = inp.pos_hi
        if self.config.strict_first and inp.hard.radius.size:
            # stage 1's ε_H (z_1's and v_0's copies) only serves rows the robot already misses:
            # none of them goes deeper than the deepest that standing still leaves
            deepest = float(inp.first_allowance.max())
            if deepest > KEPT:
                nx, nu, nz = self.dynamics.nx, self.dynamics.nu, self._nz
                ubw[[self._stride + nx + nu, nz + nu]] = deepest
        return lbw, ubw

    def _split(self, w: np.ndarray) -> tuple[np.ndarray, ...]:
        d, N = self.dynamics, self.config.horizon
        nx, nu, nz = d.nx, d.nu, self._nz
        blocks = w[: N * self._stride].reshape(N, self._stride)
        Z = np.vstack([blocks[:, :nz], w[N * self._stride :].reshape(1, nz)])
        X, U = Z[:, :nx], blocks[:, nz : nz + nu]
        return X, U, Z[1:, nx + nu], Z[1:, nx + nu + 1]

    def _z0(self, inp: NmpcInput) -> np.ndarray:
        return np.concatenate(
            [np.asarray(inp.x0, float), np.asarray(inp.u_prev, float), [0.0, 0.0]]
        )

    def _initial_guess(self, inp: NmpcInput) -> np.ndarray:
        N, nx = self.config.horizon, self.dynamics.nx
        w = np.zeros(self._nw)
        for k in range(N + 1):
            w[k * self._stride : k * self._stride + nx] = inp.x0
        w[: self._nz] = self._z0(inp)
        return w

    def _stages_passed(self, inp: NmpcInput) -> int:
        """Whole stages from the last plan's start to this one's: 1 in lockstep and on time,
        more after skipped steps (a real-time agent that overran), at most the horizon."""
        if inp.t0 is None or self._warm_t0 is None:
            return 1
        k = round((inp.t0 - self._warm_t0) / self.config.dt)
        return int(min(max(k, 1), self.config.horizon))

    def _shift_once(self, w: np.ndarray) -> np.ndarray:
        """A plan moved one stage earlier, extended at the end by holding its last input for
        one more Δt."""
        s, N, nz, nx, nu = (
            self._stride,
            self.config.horizon,
            self._nz,
            self.dynamics.nx,
            self.dynamics.nu,
        )
        w2 = w.copy()
        w2[: (N - 1) * s] = w[s : N * s]
        zN = w[N * s :]
        v_last = w[(N - 1) * s + nz : N * s]
        w2[(N - 1) * s : (N - 1) * s + nz] = zN
        w2[(N - 1) * s + nz : N * s] = v_last
        u_last = v_last[:nu]
        z_new = zN.copy()
        z_new[:nx] = self.dynamics.step(zN[:nx], u_last, self.config.dt)
        z_new[nx : nx + nu] = u_last
        w2[N * s :] = z_new
        return w2

    def _shifted_warm(self, inp: NmpcInput) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """The last solution moved earlier by the stages that passed since it started (one:
        Theorem 1's candidate), extended at the end by holding the last input."""
        if self._warm is None:
            return None
        w, lam_x, lam_g = self._warm
        s, N, nz = self._stride, self.config.horizon, self._nz
        passed = self._stages_passed(inp)
        w2 = w
        for _ in range(passed):
            w2 = self._shift_once(w2)
        z0 = self._z0(inp)
        for a in self.dynamics.angle_states:
            # the measured heading is wrapped to (−π, π]: move the whole guess onto its branch,
            # or a heading that just wrapped leaves a 2π defect at the first stage
            turns = round((z0[a] - w2[a]) / (2.0 * np.pi))
            if turns:
                w2[a : N * s + a + 1 : s] += 2.0 * np.pi * turns
        w2[:nz] = z0
        if self.config.rti:
            # the exact-Hessian QP weighs the constraints by their multipliers: shift them too
            for _ in range(passed):
                lam_x, lam_g = self._shift_stages(lam_x), self._shift_rows(lam_g)
        return w2, lam_x, lam_g

    def _shift_stages(self, v: np.ndarray) -> np.ndarray:
        """A vector laid out like w (stage blocks of ``_stride``) moved one stage earlier."""
        s, N = self._stride, self.config.horizon
        out = v.copy()
        out[: (N - 1) * s] = v[s : N * s]
        out[(N - 1) * s : (N - 1) * s + self._nz] = v[N * s :]
        return out

    def _shift_rows(self, lam: np.ndarray) -> np.ndarray:
        """Constraint multipliers moved one stage earlier. Rows: dynamics 0 and the initial
        condition (nz each), then dynamics k and the m CBF rows of stage k for k = 1..N−1, then
        the m rows of stage N."""
        nz, N = self._nz, self.config.horizon
        m = (lam.size - 2 * nz - (N - 1) * nz) // N
        b = nz + m
        out = lam.copy()
        if N < 3:
            return out
        body = lam[2 * nz : 2 * nz + (N - 1) * b].reshape(N - 1, b)
        new = body.copy()
        new[:-1] = body[1:]  # stage k ← stage k+1 (k = 1..N−2)
        new[-1, nz:] = lam[2 * nz + (N - 1) * b :]  # stage N−1's CBF rows ← stage N's
        out[:nz] = body[0, :nz]  # dynamics 0 ← dynamics 1
        out[2 * nz : 2 * nz + (N - 1) * b] = new.reshape(-1)
        return out

    def _failed(self, status: str) -> NmpcSolution:
        N, d = self.config.horizon, self.dynamics
        z = np.zeros
        return NmpcSolution(
            False, status, z((N + 1, d.nx)), z((N, d.nu)), z(N), z(N), 0, float("nan")
        )

    def reset(self) -> None:
        """Forget the warm start (after a failure or a jump in the state)."""
        self._warm = None
        self._warm_key = None
        self._warm_size = None
        self._warm_t0 = None
        self._soft_floor = (0.0, 0)
        self._refine = None  # it would start from the plan forgotten here
        self._dropped_in_a_row = 0

    def solve(self, inp: NmpcInput) -> NmpcSolution:
        """Solve P3 for ``inp``; never raises for numeric trouble — check ``ok``."""
        c = self.config
        if self._refine is not None:  # put off and not run: this solve starts from its RTI plan
            self._refine = None
            self.dropped_refines += 1
            self._dropped_in_a_row += 1
        key = self.capacity(inp)
        # the instance of the first solver called (RTI when on), the NLP's once it is needed
        head = self._pick("rti" if c.rti else c.solver, key)
        p = self._param_vector(inp, head)
        lbw, ubw = self._bounds(inp)
        warm = self._shifted_warm(inp)
        args = {"lbx": lbw, "ubx": ubw}
        lam_g: np.ndarray | None = None
        if warm is not None:
            w0, lam_x, lam_g_prev = warm
            args.update(x0=np.clip(w0, lbw, ubw), lam_x0=lam_x)
            if self._warm_key == key:  # constraint multipliers only fit the same problem
                lam_g = lam_g_prev
        else:
            args["x0"] = np.clip(self._initial_guess(inp), lbw, ubw)
        if not (
            np.all(np.isfinite(p))
            and np.all(np.isfinite(inp.pos_lo))
            and np.all(np.isfinite(inp.pos_hi))
        ):
            # a NaN state or parameter would send the solver on a long, pointless search
            self.reset()
            return self._failed("non-finite input")
        spent, before = 0.0, ""
        if c.rti:
            rti, p_rti = head, p
            step, viol = self._rti_point(
                rti,
                self._run(rti, self._args_for(rti, args, p_rti, lam_g), inp.hard),
                p_rti,
                lbw,
                ubw,
            )
            w_rti = step[1]
            qps = 1
            while step[0] and viol > c.rti_guard and qps <= c.rti_extra_steps:
                # a further SQP step from the last one (its point and multipliers)
                spent += step[-1].solver_ms
                again = {
                    **self._args_for(rti, args, p_rti),
                    "x0": np.clip(w_rti, lbw, ubw),
                    "lam_x0": np.asarray(step[2]["lam_x"]).reshape(-1),
                    "lam_g0": np.asarray(step[2]["lam_g"]).reshape(-1),
                }
                step, viol = self._rti_point(rti, self._run(rti, again, inp.hard), p_rti, lbw, ubw)
                w_rti = step[1]
                qps += 1
            # an RTI point that leans on the hard slack is refined too: one QP from the last
            # plan need not find the slack-free solution that the NLP finds; so is one that
            # leans on the soft slack beyond what the NLP last confirmed (rti_soft_confirm)
            floor, holds = self._soft_floor
            self._soft_floor = (floor, holds - 1) if holds > 1 else (0.0, 0)
            slack = float(np.max(step[-1].eps_h)) if step[0] else np.inf
            soft = float(np.max(step[-1].eps_s)) if step[0] else np.inf
            safe = step[0] and viol <= c.rti_guard and slack <= c.tol
            soft_ok = soft <= (floor if holds > 0 else 0.0) + c.rti_soft_guard
            before = f"rti violation {viol:.1e}, ε_H {slack:.1e}, ε_S {soft:.2f}"
            if w_rti.size and np.all(np.isfinite(w_rti)):
                refine_args = {**args, "x0": np.clip(w_rti, lbw, ubw)}
            else:
                refine_args = args
            put_off = self.defer_soft and self._dropped_in_a_row < c.rti_soft_defer
            if safe and (soft_ok or put_off):
                sol = step[-1]
                step = (*step[:3], replace(sol, iterations=qps) if qps > 1 else sol)
                out = self._finish(step, key, rti, spent, t0=inp.t0)
                if not soft_ok:  # only the soft guard asks for more: after the command
                    self._refine = _Refine(inp, key, refine_args, lam_g)
                    out = replace(out, status=f"rti (soft refine after the step: {before})")
                return out
            # the guard: refine with the NLP solver from the RTI point when that point is finite
            spent = spent + step[-1].solver_ms
            args = refine_args
        var = self._pick(c.solver, key) if c.rti else head
        first = self._refine_with(var, inp, args, lam_g)
        if first[0] or not c.retry_solver or c.retry_solver == c.solver:
            return self._finish(first, key, var, spent, before, t0=inp.t0)
        # the fallback chain starts with a second solver on the same problem and initial guess:
        # interior-point solvers fail in different places (fatrop's iteration cap in tight turns)
        retry = self._pick(c.retry_solver, key)
        p_retry = self._param_vector(inp, retry)
        second = self._run(retry, self._args_for(retry, args, p_retry), inp.hard)
        status = f"{first[-1].status}, after {before}" if before else first[-1].status
        return self._finish(second, key, retry, spent + first[-1].solver_ms, status, t0=inp.t0)

    def _args_for(
        self, var: _Variant, args: dict, p: np.ndarray, lam_g: np.ndarray | None = None
    ) -> dict:
        """The solver arguments for instance ``var``: its parameters and row bounds, and the
        constraint multipliers of the warm start laid out for its rows."""
        out = {**args, "p": p, "lbg": var.lbg, "ubg": var.ubg}
        if lam_g is not None:
            src = self._warm_size or (var.n_hard, var.n_soft)
            out["lam_g0"] = self._resize_rows(lam_g, src, (var.n_hard, var.n_soft))
        return out

    def _resize_rows(
        self, lam: np.ndarray, src: tuple[int, int], dst: tuple[int, int]
    ) -> np.ndarray:
        """Constraint multipliers of an instance with room ``src`` = (n_hard, n_soft) laid out
        for one with room ``dst`` (the same input padded differently): per stage the hard rows
        of the slots both have (the input's slots come first), zero for rows only ``dst`` has
        (inactive slots), and the soft row (zero when ``src`` has none). Rows: as in
        :meth:`_shift_rows`."""
        if src == dst or lam.size == 0:
            return lam
        nz, N = self._nz, self.config.horizon
        (h1, s1), (h2, s2) = src, dst
        m1, m2 = h1 + (1 if s1 else 0), h2 + (1 if s2 else 0)

        def stage_rows(rows: np.ndarray) -> np.ndarray:
            new = np.zeros((rows.shape[0], m2))
            h = min(h1, h2)
            new[:, :h] = rows[:, :h]
            if s1 and s2:
                new[:, h2] = rows[:, h1]
            return new

        body = lam[2 * nz : 2 * nz + (N - 1) * (nz + m1)].reshape(N - 1, nz + m1)
        tail = lam[2 * nz + (N - 1) * (nz + m1) :].reshape(1, m1)
        body2 = np.hstack([body[:, :nz], stage_rows(body[:, nz:])])
        return np.concatenate([lam[: 2 * nz], body2.reshape(-1), stage_rows(tail).reshape(-1)])

    @staticmethod
    def violation(
        var: _Variant, w: np.ndarray, p: np.ndarray, lbw: np.ndarray, ubw: np.ndarray
    ) -> float:
        """Largest constraint violation of ``w``: constraint rows (dynamics defects, initial
        condition, CBF rows) and variable bounds."""
        return NmpcSolver._violation(var, np.asarray(var.g(w, p)).reshape(-1), w, lbw, ubw)

    @staticmethod
    def _violation(
        var: _Variant, g: np.ndarray, w: np.ndarray, lbw: np.ndarray, ubw: np.ndarray
    ) -> float:
        rows = np.maximum(var.lbg - g, g - var.ubg)
        box = np.maximum(lbw - w, w - ubw)
        return float(max(rows.max(initial=0.0), box.max(initial=0.0)))

    def _rti_point(
        self,
        var: _Variant,
        step: tuple[bool, np.ndarray, dict, NmpcSolution],
        p: np.ndarray,
        lbw: np.ndarray,
        ubw: np.ndarray,
    ) -> tuple[tuple[bool, np.ndarray, dict, NmpcSolution], float]:
        """An RTI step with its soft-CBF rows made exact, and the largest violation left.

        One QP linearises the smooth min of eq. 27, so at the new point a soft row can miss by
        a little (10⁻³–10⁻¹ at late stages). ε_S is a free variable that enters that row, and
        only it, linearly: raising it by the deficit d_k = max(0, −g_k) gives a point that meets
        every soft row exactly and leaves every other row as it was, at the price w_εS·Δt·
        ((ε_S + d)² − ε_S²) of cost. The soft guard then judges the raised ε_S; dynamics
        defects, hard CBF rows (eq. 26) and bounds keep the ``rti_guard``."""
        ok, w, duals, sol = step
        if not w.size:
            return step, np.inf
        g = np.asarray(duals["g"] if "g" in duals else var.g(w, p)).reshape(-1)
        if var.soft_rows.size:
            d = np.maximum(0.0, var.lbg[var.soft_rows] - g[var.soft_rows])
            if np.any(d > 0.0):
                w = w.copy()
                w[var.soft_w[0]] += d
                w[var.soft_w[1]] += d
                g = g.copy()
                g[var.soft_rows] += d
                sol = replace(sol, eps_s=self._split(w)[3])
        return (ok, w, duals, sol), self._violation(var, g, w, lbw, ubw)

    def _run(
        self, var: _Variant, args: dict, hard: Slots
    ) -> tuple[bool, np.ndarray, dict, NmpcSolution]:
        """One solver call; ``hard``: the input's hard slots, whose stage-1 miss is reported."""
        try:
            if var.rti and isinstance(var.solver, ca.Function):
                call = self._calls.get(id(var.solver))
                if call is None or call.fn is not var.solver:
                    call = self._calls[id(var.solver)] = _BufferedCall(var.solver)
                sol, stats, ms = call(args, self.timer)
            else:
                sol = var.solver(**args)
                stats = var.solver.stats()
                ms = 1e3 * float(stats.get("t_wall_total", 0.0))
        except RuntimeError as exc:  # CasADi raises for evaluation errors (NaN in functions)
            failed = self._failed(f"exception: {exc}")
            return False, np.zeros(0), {}, failed
        w = np.asarray(sol["x"]).reshape(-1)
        status = _status_name(stats.get("return_status", "unknown"))
        finite = bool(np.all(np.isfinite(w)))
        if var.rti:  # one SQP step: it "fails" by design at its iteration cap, not on a QP error
            ok = finite and status in _RTI_STATUS
            status = "rti" if ok else f"rti: {status}"
        else:
            ok = finite and (bool(stats.get("success", False)) or status in _OK_STATUS)
        X, U, eh, es = self._split(w if finite else np.zeros_like(w))
        if self.config.strict_first and hard.radius.size and finite:
            # stage 1's hard rows have no slack variable of their own: report what they miss
            eh[0] = max(eh[0], 0.0, float(-hard.first_values(X[1]).min()))
        out = NmpcSolution(
            ok=ok,
            status=status,
            X=X,
            U=U,
            eps_h=eh,
            eps_s=es,
            iterations=int(stats.get("iter_count", 0)),
            cost=float(np.asarray(sol["f"]).reshape(-1)[0]) if finite else float("nan"),
            solver_ms=ms,
        )
        # g at the returned point: sqpmethod evaluates it there after its step (the RTI guard
        # reads it instead of evaluating g again)
        duals = {"lam_x": sol["lam_x"], "lam_g": sol["lam_g"], "g": sol["g"]} if ok else {}
        return ok, w, duals, out

    def _finish(
        self,
        run: tuple[bool, np.ndarray, dict, NmpcSolution],
        key: tuple[int, int],
        var: _Variant,
        extra_ms: float,
        first_status: str = "",
        *,
        t0: float | None = None,
    ) -> NmpcSolution:
        ok, w, duals, sol = run
        size = (var.n_hard, var.n_soft)
        if ok:
            self._warm = (
                w,
                np.asarray(duals["lam_x"]).reshape(-1),
                np.asarray(duals["lam_g"]).reshape(-1),
            )
            self._warm_key, self._warm_size, self._warm_t0 = key, size, t0
        else:
            self.reset()
        status = f"{sol.status} (after {first_status})" if first_status else sol.status
        return replace(sol, status=status, solver_ms=sol.solver_ms + extra_ms, capacity=size)


def first_rows(inp: NmpcInput) -> tuple[np.ndarray, np.ndarray]:
    """Stage 1's hard rows under ``strict_first``, as (q, a) per slot: row j is
    h_j − γ_j + q_j ε_H,1 + a_j ≥ 0. A row that standing still keeps (to within ``KEPT``) has
    no slack (q_j = 0; a_j its allowance, ≤ ``KEPT``): the models are driftless (u = 0 keeps the
    state), so standing still meets all of them at once and stage 1 stays feasible. A row the
    robot already misses keeps ε_H (q_j = 1, a_j = 0), whose penalty drives it back out."""
    allow = inp.first_allowance
    q = (allow > KEPT).astype(float)
    return q, allow * (1.0 - q)


def nlp_options(solver: str, c: NmpcConfig, equality: list[bool]) -> dict[str, Any]:
    """CasADi options of the interior-point solvers of P3 (and of the centralized joint P3):
    warm-started IPOPT, or fatrop with its stage structure detected and ``equality`` marking the
    equality rows of g."""
    if solver == "ipopt":
        return {
            "ipopt.print_level": 0,
            "print_time": False,
            "record_time": True,
            "ipopt.sb": "yes",
            "ipopt.max_iter": c.max_iter,
            "ipopt.tol": c.tol,
            "ipopt.acceptable_tol": 1e-3,
            "ipopt.acceptable_iter": 5,
            "ipopt.mu_strategy": "adaptive",
            "ipopt.mu_init": 1e-3,
            "ipopt.warm_start_init_point": "yes",
            "ipopt.warm_start_bound_push": 1e-6,
            "ipopt.warm_start_mult_bound_push": 1e-6,
            "ipopt.warm_start_slack_bound_push": 1e-6,
            "ipopt.linear_solver": "mumps",
            "error_on_fail": False,
        }
    if solver == "fatrop":
        return {
            "fatrop.print_level": 0,
            "print_time": False,
            "record_time": True,
            "structure_detection": "auto",
            "fatrop.max_iter": c.max_iter,
            "fatrop.tol": c.tol,
            "fatrop.mu_init": c.fatrop_mu_init,
            "fatrop.bound_push": 1e-4,
            "error_on_fail": False,
            "equality": equality,
        }
    raise ValueError(f"unknown NLP solver {solver!r}; use 'ipopt' or 'fatrop'")
