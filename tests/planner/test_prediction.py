"""Predicting a tracked person over the horizon (planner.prediction): standing people stay put,
walking ones are extrapolated at their track's velocity with a safe radius growing with
look-ahead, and the paper's constant-position model ignores motion."""

from __future__ import annotations

import numpy as np
import pytest

from stlfleet.planner.prediction import PredictorParams, predict_person, track_velocity

T = np.arange(0.0, 1.01, 0.1)


def test_track_velocity_is_the_least_squares_slope_over_the_window():
    xy = np.c_[0.2 * T, -0.1 * T + 1.0]
    assert track_velocity(T, xy, 0.5) == pytest.approx([0.2, -0.1])
    assert track_velocity(T[:1], xy[:1], 0.5) == pytest.approx([0.0, 0.0])


def test_walking_person_is_extrapolated_with_a_growing_radius():
    xy = np.c_[3.4 + 0.0 * T, 0.4 + 0.18 * T]
    pp = predict_person("human", T, xy, "constant_velocity", 30, 0.1)
    assert not pp.standing
    assert pp.velocity == pytest.approx((0.0, 0.18))
    # 3 s ahead: 0.54 m further up the lane
    assert pp.path.at(T[-1] + 3.0)[0] == pytest.approx([3.4, 0.4 + 0.18 * 4.0])
    assert pp.extra_radius(np.array([0.0, 1.0, 3.0, 10.0])) == pytest.approx([0, 0.05, 0.15, 0.15])


def test_standing_person_stays_a_static_obstacle():
    rng = np.random.default_rng(3)
    xy = np.c_[3.45 + 1e-3 * rng.standard_normal(T.size), 2.3 + 1e-3 * rng.standard_normal(T.size)]
    pp = predict_person("human", T, xy, "constant_velocity", 30, 0.1)
    assert pp.standing and pp.growth == 0.0
    assert pp.path.at(T[-1] + 2.0)[0] == pytest.approx(xy[-1])


def test_constant_position_ignores_motion():
    xy = np.c_[0.3 * T, 0.0 * T]
    pp = predict_person("human", T, xy, "constant_position", 30, 0.1)
    assert pp.standing and pp.path.at(T[-1] + 3.0)[0] == pytest.approx(xy[-1])


def test_unknown_model_is_an_error():
    with pytest.raises(ValueError, match="unknown predictor"):
        predict_person("human", T, np.zeros((T.size, 2)), "kalman", 30, 0.1, PredictorParams())
