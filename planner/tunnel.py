"""Safe tunnels (eq. 24–25, Fig. 1): per-step G-tasks that keep an agent d_safe away from the
predicted positions of each higher-priority neighbour, and the predicted paths they are built from.

A neighbour's plan p_j(t0 + kΔt), k = 0..N, is used in absolute time: a plan one step old is read
at the current times (shifted), and times past its end hold its last position.

A neighbour whose plan is stale or missing is not free space and not a robot standing still: it is
the set of every point it can have reached since it was last known (:meth:`PredictedPath.
reachable`). Last seen at p_j(t_j) (the freshest of its plan, M-value and pose, :func:`last_known`)
and moving at most v̄_j, it is within v̄_j (t − t_j) of there at time t, so the collision CBF of
eq. 24 becomes h(p_i, t) = ‖p_i − p_j(t_j)‖ − d_safe − v̄_j (t − t_j): the disc grows with the age
of the data and over the horizon, until a fresh plan arrives. When the grown disc may hold the
robot by the next step (:func:`reach_margin` < 0 at t + Δt) no input is known to keep eq. 24, and
the robot stops (``planner.agent``).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from stlfleet.planner.stl import Predicate, Task


@dataclass(frozen=True)
class PredictedPath:
    """Positions (n, 2) of a body at times t0 + kΔt (a neighbour's plan, a predicted human)."""

    body: str
    t0: float
    dt: float
    positions: np.ndarray
    growth: float = 0.0
    """m/s: the disc around the path grows by this much per second after ``t0`` (0 for a plan or
    a prediction; a neighbour's top speed for a body known only up to ``t0``)."""

    def __post_init__(self) -> None:
        p = np.asarray(self.positions, dtype=float).reshape(-1, 2)
        if p.shape[0] == 0 or not np.isfinite(p).all():
            raise ValueError(f"predicted path of {self.body} needs ≥ 1 finite position")
        if not self.dt > 0:
            raise ValueError(f"predicted path of {self.body} needs dt > 0, not {self.dt}")
        if not (math.isfinite(self.growth) and self.growth >= 0):
            raise ValueError(f"predicted path of {self.body} needs growth ≥ 0, not {self.growth}")
        object.__setattr__(self, "positions", p)

    @property
    def t_end(self) -> float:
        return self.t0 + self.dt * (self.positions.shape[0] - 1)

    @cached_property
    def _grid(self) -> np.ndarray:
        return self.t0 + self.dt * np.arange(self.positions.shape[0])

    @cached_property
    def longest_step(self) -> float:
        """The longest distance (m) between consecutive positions (0 for one position)."""
        if self.positions.shape[0] < 2:
            return 0.0
        d = np.diff(self.positions, axis=0)
        return float(np.hypot(d[:, 0], d[:, 1]).max())

    def farther_than(self, p: np.ndarray, distance: float) -> bool:
        """True if every point of the path, its positions and whatever :meth:`at` interpolates
        between them, is more than ``distance`` (m) from ``p``: a point between two positions is
        within half a step of one of them. False says nothing (the path may still be far)."""
        rel = self.positions - p
        nearest = float(np.hypot(rel[:, 0], rel[:, 1]).min())
        return nearest - 0.5 * self.longest_step > distance + 1e-9

    def at(self, times: np.ndarray | float) -> np.ndarray:
        """Positions at absolute ``times``, linearly interpolated, held before/after the ends."""
        t = np.atleast_1d(np.asarray(times, dtype=float))
        out = np.empty((*t.shape, 2))
        out[..., 0] = np.interp(t, self._grid, self.positions[:, 0])
        out[..., 1] = np.interp(t, self._grid, self.positions[:, 1])
        return out

    def extra_radius(self, times: np.ndarray | float) -> np.ndarray:
        """How far (m) the body may be from the path at absolute ``times``: v̄ (t − t0), 0 before
        ``t0`` (the v̄_j (t − t_j) term of the grown eq. 24 CBF, module docstring)."""
        t = np.atleast_1d(np.asarray(times, dtype=float))
        return self.growth * np.maximum(t - self.t0, 0.0)

    @staticmethod
    def stationary(body: str, t0: float, position: Sequence[float]) -> PredictedPath:
        """A body assumed to stay where it was last seen."""
        return PredictedPath(body, t0, 1.0, np.asarray(position, float).reshape(1, 2))

    @staticmethod
    def reachable(
        body: str, t_known: float, position: Sequence[float], top_speed: float
    ) -> PredictedPath:
        """A body last known at ``position`` at ``t_known`` that moves at up to ``top_speed``
        (m/s): the disc of everything it can have reached, centred there, growing at that speed."""
        return PredictedPath(
            body, t_known, 1.0, np.asarray(position, float).reshape(1, 2), float(top_speed)
        )


@dataclass(frozen=True)
class Sighting:
    """Where a body was at mission time ``t`` (s), by one source ("plan", "mvalue", "pose")."""

    t: float
    x: float
    y: float
    source: str


def last_known(sightings: Iterable[Sighting | None]) -> Sighting | None:
    """The freshest finite sighting (None when there is none): the centre p_j(t_j) of the
    reachable disc of a neighbour whose plan is stale (module docstring)."""
    ok = [s for s in sightings if s is not None and all(math.isfinite(v) for v in (s.t, s.x, s.y))]
    return max(ok, key=lambda s: s.t, default=None)


def reach_margin(path: PredictedPath, p: Sequence[float], t: float, d_safe: float) -> float:
    """The grown eq. 24 CBF at the robot's position ``p`` now: ‖p − p_j(t)‖ − d_safe −
    v̄_j (t − t_j) (m); below 0 the body may already be within d_safe, and nothing is safe."""
    c = path.at(t)[0]
    d = float(np.hypot(float(p[0]) - c[0], float(p[1]) - c[1]))
    return d - d_safe - float(path.extra_radius(t)[0])


def out_of_reach(
    distance: float, age: float, speed: float, speed_j: float, horizon: float, d_safe: float
) -> bool:
    """True when a body ``distance`` m away, last seen ``age`` s ago and moving at up to
    ``speed_j``, cannot come within d_safe of a robot that moves at up to ``speed`` within
    ``horizon`` s: the grown eq. 24 CBF of its disc (:meth:`PredictedPath.reachable`) at the
    horizon's end, ‖p − p_j‖ − d_safe − v̄_j (age + T), less the robot's own travel v T, is still
    above :data:`REACH_SLACK`. Such a body binds no stage, so it needs no row at all."""
    grown = distance - d_safe - speed_j * (max(age, 0.0) + horizon)
    return grown - speed * horizon > REACH_SLACK


REACH_SLACK = 0.1
"""m: the margin of :func:`out_of_reach` (above the CBFs' γ∞ and the slot filter's 5 cm)."""


def tunnel_tasks(
    path: PredictedPath, t_c: float, dt: float, horizon: int, d_safe: float
) -> list[Task]:
    """Eq. 24: φ_{k,j} = G_[t_c+(k−1)Δt, t_c+kΔt](‖p_i − p_j(t_c+(k−1)Δt)‖ − d_safe ≥ 0),
    k = 1..N_p, as hard tasks."""
    centres = path.at(t_c + dt * np.arange(horizon))
    return [
        Task(
            "G",
            Predicate("avoid", (float(c[0]), float(c[1])), d_safe),
            t_c + (k - 1) * dt,
            t_c + k * dt,
            hard=True,
            origin="tunnel",
            label=f"tunnel {path.body} k={k}",
            added=t_c,
        )
        for k, c in enumerate(centres, start=1)
    ]


def tunnel_stage_centres(path: PredictedPath, t_c: float, dt: float, horizon: int) -> np.ndarray:
    """The tunnel centres that constrain each stage time t_k = t_c + kΔt, k = 1..N_p.

    Stage k lies in the windows of task k (centre p_j(t_{k−1})) and task k+1 (centre p_j(t_k)) of
    eq. 24, so both are imposed there: returns (N_p, 2, 2) = [stage, (previous, current), xy].
    """
    grid = path.at(t_c + dt * np.arange(horizon + 1))
    return np.stack([grid[:-1], grid[1:]], axis=1)
