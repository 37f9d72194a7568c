"""Safe tunnels (eq. 24–25, Fig. 1): per-step G-tasks that keep an agent d_safe away from the
predicted positions of each higher-priority neighbour, and the predicted paths they are built from.

A neighbour's plan p_j(t0 + kΔt), k = 0..N, is used in absolute time: a plan one step old is read
at the current times (shifted), and times past its end hold its last position.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from stlfleet.planner.stl import Predicate, Task


@dataclass(frozen=True)
class PredictedPath:
    """Positions (n, 2) of a body at times t0 + kΔt (a neighbour's plan, a predicted human)."""

    body: str
    t0: float
    dt: float
    positions: np.ndarray

    def __post_init__(self) -> None:
        p = np.asarray(self.positions, dtype=float).reshape(-1, 2)
        if p.shape[0] == 0 or not np.all(np.isfinite(p)):
            raise ValueError(f"predicted path of {self.body} needs ≥ 1 finite position")
        if not self.dt > 0:
            raise ValueError(f"predicted path of {self.body} needs dt > 0, not {self.dt}")
        object.__setattr__(self, "positions", p)

    @property
    def t_end(self) -> float:
        return self.t0 + self.dt * (self.positions.shape[0] - 1)

    def at(self, times: np.ndarray | float) -> np.ndarray:
        """Positions at absolute ``times``, linearly interpolated, held before/after the ends."""
        t = np.atleast_1d(np.asarray(times, dtype=float))
        grid = self.t0 + self.dt * np.arange(self.positions.shape[0])
        return np.stack(
            [np.interp(t, grid, self.positions[:, 0]), np.interp(t, grid, self.positions[:, 1])],
            axis=-1,
        )

    @staticmethod
    def stationary(body: str, t0: float, position: Sequence[float]) -> PredictedPath:
        """A body assumed to stay where it was last seen."""
        return PredictedPath(body, t0, 1.0, np.asarray(position, float).reshape(1, 2))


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
