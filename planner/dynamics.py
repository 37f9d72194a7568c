"""Robot dynamics ẋ = f(x) + g(x)u (eq. 1): the unicycle of eq. 37 and a single integrator.

Each model is defined once with CasADi symbols; the NMPC uses the symbolic form and the simulator
and fallbacks use the same functions on numbers. Units: metres, radians, seconds.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from functools import cached_property

import casadi as ca
import numpy as np


class NumericFunction:
    """A CasADi Function of dense inputs and outputs evaluated on numbers through its
    FunctionBuffer: inputs and outputs live in numpy arrays kept for its lifetime, so a call
    converts nothing (a plain call turns every argument and result into a DM, ~30 µs for the
    functions here against ~3 µs). Outputs come back as flat copies of the nonzeros in
    column-major order; a lock makes calls from several threads safe."""

    def __init__(self, fn: ca.Function) -> None:
        for i in range(fn.n_out()):
            if not fn.sparsity_out(i).is_dense():
                raise ValueError(f"{fn.name()}: output {i} is not dense")
        self._buf, self._eval = fn.buffer()
        self._args = [np.zeros(fn.nnz_in(i)) for i in range(fn.n_in())]
        self._res = [np.zeros(fn.nnz_out(i)) for i in range(fn.n_out())]
        for i, a in enumerate(self._args):
            self._buf.set_arg(i, memoryview(a))
        for i, r in enumerate(self._res):
            self._buf.set_res(i, memoryview(r))
        self._lock = threading.Lock()

    def __call__(self, *args: np.ndarray | float) -> tuple[np.ndarray, ...]:
        with self._lock:
            for a, v in zip(self._args, args, strict=True):
                a[:] = v
            self._eval()
            return tuple(r.copy() for r in self._res)


@dataclass(frozen=True)
class Dynamics:
    """Control-affine model with box input bounds |u_j| ≤ u_max[j] (eq. 17)."""

    name: str
    nx: int
    nu: int
    u_max: tuple[float, ...]
    angle_states: tuple[int, ...] = ()  # states that are angles (wrapped to (−π, π] when measured)

    def f_sym(self, x: ca.SX) -> ca.SX:  # drift f(x)
        raise NotImplementedError

    def g_sym(self, x: ca.SX) -> ca.SX:  # input matrix g(x), nx × nu
        raise NotImplementedError

    def state_from_pose(self, x: float, y: float, theta: float) -> np.ndarray:
        raise NotImplementedError

    @property
    def max_speed(self) -> float:
        """Largest planar speed the inputs allow (m/s), used to bound reachable positions."""
        raise NotImplementedError

    def __getstate__(self) -> dict:
        """The fields only: the numeric functions cached on first use are rebuilt on demand."""
        return {k: v for k, v in self.__dict__.items() if k not in _CACHED}

    def rhs_sym(self, x: ca.SX, u: ca.SX) -> ca.SX:
        return self.f_sym(x) + ca.mtimes(self.g_sym(x), u)

    @cached_property
    def _fg(self) -> NumericFunction:
        x = ca.SX.sym("x", self.nx)
        f, g = ca.densify(self.f_sym(x)), ca.densify(self.g_sym(x))
        return NumericFunction(ca.Function("fg", [x], [f, g]))

    def f_g(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Numeric f(x) (nx,) and g(x) (nx, nu)."""
        f, g = self._fg(np.asarray(x, dtype=float).reshape(-1))
        return f, g.reshape(self.nx, self.nu, order="F")

    def rk4_sym(self, x: ca.SX, u: ca.SX, dt: float | ca.SX, substeps: int = 1) -> ca.SX:
        """One RK4 step of length dt (zero-order hold on u), the NMPC's shooting map."""
        h = dt / substeps
        for _ in range(substeps):
            k1 = self.rhs_sym(x, u)
            k2 = self.rhs_sym(x + h / 2 * k1, u)
            k3 = self.rhs_sym(x + h / 2 * k2, u)
            k4 = self.rhs_sym(x + h * k3, u)
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        return x

    @cached_property
    def _step(self) -> NumericFunction:
        x = ca.SX.sym("x", self.nx)
        u = ca.SX.sym("u", self.nu)
        dt = ca.SX.sym("dt")
        x1 = ca.densify(self.rk4_sym(x, u, dt, substeps=4))
        return NumericFunction(ca.Function("step", [x, u, dt], [x1]))

    def step(self, x: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
        """Integrate ẋ = f + g u over dt seconds with u held constant (4 RK4 substeps)."""
        (x1,) = self._step(np.asarray(x, float).reshape(-1), np.asarray(u, float).reshape(-1), dt)
        return x1

    @cached_property
    def _u_lim(self) -> np.ndarray:
        return np.asarray(self.u_max, float)

    def clip_u(self, u: np.ndarray) -> np.ndarray:
        """Project u onto the input box (eq. 17); NaN becomes 0."""
        u = np.asarray(u, float)
        lim = self._u_lim
        return np.minimum(np.maximum(np.where(np.isnan(u), 0.0, u), -lim), lim)

    @staticmethod
    def position(x: np.ndarray) -> np.ndarray:
        """Cartesian position p = (x, y): the first two states of every model."""
        return np.asarray(x, float)[..., :2]

    def heading(self, x: np.ndarray) -> float:
        return 0.0

    def displacement_map(self, x: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
        """D (2, nu) with p(t + dt) − p(t) = D u′ for constant inputs u′ over dt that keep the
        parts of ``u`` D has zero columns for (the safety filter's linear model of one step)."""
        raise NotImplementedError


@dataclass(frozen=True)
class Unicycle(Dynamics):
    """Eq. 37: x = (x, y, θ), u = (v, ω); ẋ = v cos θ, ẏ = v sin θ, θ̇ = ω."""

    name: str = "unicycle"
    nx: int = 3
    nu: int = 2
    u_max: tuple[float, ...] = (0.5, 0.5)
    angle_states: tuple[int, ...] = (2,)

    def f_sym(self, x: ca.SX) -> ca.SX:
        return ca.SX.zeros(3)

    def g_sym(self, x: ca.SX) -> ca.SX:
        g = ca.SX.zeros(3, 2)
        g[0, 0] = ca.cos(x[2])
        g[1, 0] = ca.sin(x[2])
        g[2, 1] = 1.0
        return g

    def state_from_pose(self, x: float, y: float, theta: float) -> np.ndarray:
        return np.array([x, y, theta], dtype=float)

    @property
    def max_speed(self) -> float:
        return float(self.u_max[0])

    def heading(self, x: np.ndarray) -> float:
        return float(np.asarray(x)[2])

    def displacement_map(self, x: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
        """With ω held, eq. 37 moves the robot along an arc whose chord is exactly linear in v:
        Δp = v · dt · sinc(ω dt / 2) · (cos(θ + ω dt / 2), sin(θ + ω dt / 2)); the ω column is 0."""
        theta, w = float(np.asarray(x)[2]), float(np.asarray(u)[1])
        half = 0.5 * w * dt
        chord = dt * (np.sin(half) / half if abs(half) > 1e-9 else 1.0)
        return np.array([[chord * np.cos(theta + half), 0.0], [chord * np.sin(theta + half), 0.0]])


@dataclass(frozen=True)
class SingleIntegrator(Dynamics):
    """ṗ = u: x = (x, y), u = (vx, vy), holonomic robots (heading is not a state)."""

    name: str = "single_integrator"
    nx: int = 2
    nu: int = 2
    u_max: tuple[float, ...] = (0.5, 0.5)

    def f_sym(self, x: ca.SX) -> ca.SX:
        return ca.SX.zeros(2)

    def g_sym(self, x: ca.SX) -> ca.SX:
        return ca.SX.eye(2)

    def state_from_pose(self, x: float, y: float, theta: float) -> np.ndarray:
        return np.array([x, y], dtype=float)

    @property
    def max_speed(self) -> float:
        return float(np.hypot(*self.u_max))

    def displacement_map(self, x: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
        """Δp = dt · u exactly."""
        return dt * np.eye(2)


_CACHED = ("_fg", "_step", "_u_lim")


def make_dynamics(name: str, u_max: tuple[float, ...] | None = None) -> Dynamics:
    """The model called ``name`` ("unicycle" or "single_integrator") with optional input bounds."""
    models: dict[str, type[Dynamics]] = {
        "unicycle": Unicycle,
        "single_integrator": SingleIntegrator,
    }
    if name not in models:
        raise ValueError(f"unknown dynamics {name!r}; known: {', '.join(sorted(models))}")
    cls = models[name]
    return cls() if u_max is None else cls(u_max=tuple(float(v) for v in u_max))
