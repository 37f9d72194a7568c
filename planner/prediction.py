"""Predicting a tracked person over the NMPC horizon from their pose track.

The paper's agents know the person only where they stand now (``constant_position``): the hard
task G(‖p − p_h(t)‖ − d_h ≥ 0) of the hidden command HC3 is then imposed against a standing
disc. A person who walks through the work area is better predicted by ``constant_velocity``: the
velocity is the least-squares slope of the track over the last ``window`` seconds, the predicted
centre p_h(t_c) + v τ, and the safe radius grows with look-ahead τ by ``growth`` m/s (capped at
``growth_max``), since a walking person may turn or stop. The robot avoids that tunnel like a
higher-priority agent's (eq. 24). A person slower than ``standing_speed`` stays a static
obstacle: no drift, no growth, and the guidance layer plans round them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from stlfleet.planner.tunnel import PredictedPath

PREDICTORS = ("constant_position", "constant_velocity")


@dataclass(frozen=True)
class PredictorParams:
    """Constant-velocity predictor settings (m, s)."""

    window: float = 0.5
    standing_speed: float = 0.05
    growth: float = 0.05
    growth_max: float = 0.15


@dataclass(frozen=True)
class PersonPrediction:
    """The predicted centre over the horizon, its velocity (m/s), the radius growth rate (m/s)
    and whether the person is standing (a static obstacle)."""

    path: PredictedPath
    velocity: tuple[float, float]
    growth: float
    growth_max: float
    standing: bool

    def extra_radius(self, lead: np.ndarray | float) -> np.ndarray:
        """How much the safe radius grows at look-ahead times ``lead`` (s) after the last pose."""
        return np.minimum(self.growth * np.maximum(np.asarray(lead, float), 0.0), self.growth_max)


def track_velocity(times: Sequence[float], xy: np.ndarray, window: float) -> np.ndarray:
    """Least-squares velocity (m/s) of the samples in the last ``window`` seconds (0 with fewer
    than two samples)."""
    t = np.asarray(times, float)
    p = np.asarray(xy, float).reshape(-1, 2)
    keep = t >= t[-1] - window - 1e-9
    t, p = t[keep], p[keep]
    if t.size < 2 or t[-1] - t[0] <= 0:
        return np.zeros(2)
    tc = t - t.mean()
    return (tc @ (p - p.mean(axis=0))) / float(tc @ tc)


def predict_person(
    body: str,
    times: Sequence[float],
    xy: np.ndarray,
    model: str,
    horizon: int,
    dt: float,
    params: PredictorParams | None = None,
) -> PersonPrediction:
    """Predict ``body`` from its track (times (n,), positions (n, 2), last sample most recent)
    over ``horizon`` steps of ``dt`` with the named ``model`` (:data:`PREDICTORS`)."""
    if model not in PREDICTORS:
        raise ValueError(f"unknown predictor {model!r}; known: {', '.join(PREDICTORS)}")
    params = params or PredictorParams()
    t = np.asarray(times, float)
    p = np.asarray(xy, float).reshape(-1, 2)
    last = p[-1]
    if model == "constant_position":
        path = PredictedPath.stationary(body, float(t[-1]), last)
        return PersonPrediction(path, (0.0, 0.0), 0.0, 0.0, True)
    v = track_velocity(t, p, params.window)
    if float(np.hypot(*v)) < params.standing_speed:
        path = PredictedPath.stationary(body, float(t[-1]), last)
        return PersonPrediction(path, (0.0, 0.0), 0.0, 0.0, True)
    pts = last + v * (dt * np.arange(horizon + 1))[:, None]
    path = PredictedPath(body, float(t[-1]), dt, pts)
    return PersonPrediction(
        path, (float(v[0]), float(v[1])), params.growth, params.growth_max, False
    )


__all__ = ["PREDICTORS", "PersonPrediction", "PredictorParams", "predict_person", "track_velocity"]
