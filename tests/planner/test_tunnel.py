"""Safe tunnels (eq. 24–25): per-step G-tasks around a higher-priority neighbour's predicted
positions, read in absolute time from a plan that may be one step old."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from stlfleet.planner.tunnel import (
    REACH_SLACK,
    PredictedPath,
    Sighting,
    last_known,
    out_of_reach,
    reach_margin,
    tunnel_stage_centres,
    tunnel_tasks,
)

# a neighbour's plan made at t0 = 10 s with Δt = 0.1 s: (0,0), (1,0), (2,0), (3,0) at 10.0..10.3
LINE = PredictedPath(
    "agent1", 10.0, 0.1, np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 0.0]])
)


def test_t_end_and_positions_reshaped():
    assert LINE.t_end == pytest.approx(10.3)  # 10 + 0.1 · (4 − 1)
    flat = PredictedPath("h", 0.0, 1.0, np.array([1.0, 2.0, 3.0, 4.0]))
    assert flat.positions.shape == (2, 2)
    assert flat.positions.tolist() == [[1.0, 2.0], [3.0, 4.0]]


_coord = st.floats(-20.0, 20.0, allow_nan=False)


@settings(max_examples=300, deadline=None)
@given(
    st.lists(st.tuples(_coord, _coord), min_size=1, max_size=8),
    st.tuples(_coord, _coord),
    st.floats(0.0, 30.0),
)
def test_farther_than_never_claims_a_path_that_comes_near(points, p, distance):
    """farther_than is a cheap test for "no point of the path comes within distance": it may
    say False for a far path, never True for one whose interpolated points come near."""
    path = PredictedPath("agent2", 5.0, 0.1, np.array(points, float))
    here = np.array(p, float)
    dense = path.at(5.0 + np.linspace(-0.1, path.t_end - 5.0 + 0.1, 400))
    nearest = float(np.min(np.hypot(*(dense - here).T)))
    if path.farther_than(here, distance):
        assert nearest > distance
    if len(points) == 1:  # one position: the test is exact
        assert path.farther_than(here, distance) == (nearest > distance + 1e-9)


def test_farther_than_allows_for_half_a_step():
    # positions 2 m apart on the x axis; p 0.9 m above the midpoint of the first step: the
    # positions are 1.35 m away but the path passes 0.9 m from p
    path = PredictedPath("agent2", 0.0, 0.1, np.array([[0.0, 0.0], [2.0, 0.0], [4.0, 0.0]]))
    assert path.longest_step == pytest.approx(2.0)
    assert not path.farther_than(np.array([1.0, 0.9]), 0.5)
    assert path.farther_than(np.array([1.0, 2.5]), 1.4)


def test_at_interpolates_linearly():
    # 10.05 is halfway between (0,0) and (1,0); 10.125 is 1/4 of the way from (1,0) to (2,0)
    p = LINE.at(np.array([10.05, 10.125, 10.2]))
    assert p == pytest.approx(np.array([[0.5, 0.0], [1.25, 0.0], [2.0, 0.0]]))
    assert LINE.at(10.1).shape == (1, 2)
    assert LINE.at(10.1)[0] == pytest.approx([1.0, 0.0])


def test_at_holds_before_and_after_the_ends():
    p = LINE.at(np.array([0.0, 9.99, 10.31, 1e6]))
    assert p == pytest.approx(np.array([[0.0, 0.0], [0.0, 0.0], [3.0, 0.0], [3.0, 0.0]]))


def test_stationary_path_is_constant():
    s = PredictedPath.stationary("human", 5.0, (3.2, 4.0))
    assert s.positions.shape == (1, 2)
    assert s.at(np.array([0.0, 5.0, 99.0])) == pytest.approx(np.tile([3.2, 4.0], (3, 1)))


def test_tunnel_tasks_windows_and_centres_eq24():
    # t_c = 10.05, Δt = 0.1, N = 3:
    # k = 1: G[10.05, 10.15] around p_j(10.05) = (0.5, 0)
    # k = 2: G[10.15, 10.25] around p_j(10.15) = (1.5, 0)
    # k = 3: G[10.25, 10.35] around p_j(10.25) = (2.5, 0)
    tasks = tunnel_tasks(LINE, 10.05, 0.1, 3, d_safe=0.4)
    assert len(tasks) == 3
    for k, (task, cx) in enumerate(zip(tasks, (0.5, 1.5, 2.5), strict=True), start=1):
        assert task.op == "G"
        assert task.hard
        assert task.predicate.kind == "avoid"
        assert task.predicate.radius == 0.4
        assert task.predicate.center == pytest.approx((cx, 0.0))
        assert (task.a, task.b) == pytest.approx((10.05 + (k - 1) * 0.1, 10.05 + k * 0.1))
        assert task.origin == "tunnel"
        assert task.added == 10.05
        assert task.label == f"tunnel agent1 k={k}"
    # consecutive windows share their end points: the tunnel has no gaps
    assert tasks[0].b == pytest.approx(tasks[1].a)


def test_tunnel_tasks_from_a_one_step_old_plan_are_shifted():
    # the plan is from t0 = 10.0; at t_c = 10.1 task k uses p_j(10.1 + (k−1)·0.1): p1, p2, p3,
    # and past the plan's end (10.3) the last position is held: k = 4 → p3
    tasks = tunnel_tasks(LINE, 10.1, 0.1, 4, d_safe=0.4)
    centres = np.array([t.predicate.center for t in tasks])
    assert centres == pytest.approx(np.array([[1.0, 0.0], [2.0, 0.0], [3.0, 0.0], [3.0, 0.0]]))
    # a task is violated only by being inside a disc: a robot at (2.3, 0) is 0.3 m from p2
    assert tasks[1].predicate.h(np.array([2.3, 0.0])) == pytest.approx(0.3 - 0.4)


def test_tunnel_stage_centres_shape_and_contents():
    # stage k (time t_c + kΔt) lies in the windows of task k (centre p_j(t_{k−1})) and task k+1
    # (centre p_j(t_k)). t_c = 10.0, N = 3: grid p(10.0..10.3) = (0,0), (1,0), (2,0), (3,0)
    c = tunnel_stage_centres(LINE, 10.0, 0.1, 3)
    assert c.shape == (3, 2, 2)
    assert c[:, 0, :] == pytest.approx(np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]]))
    assert c[:, 1, :] == pytest.approx(np.array([[1.0, 0.0], [2.0, 0.0], [3.0, 0.0]]))


def test_tunnel_stage_centres_one_step_old_hold_at_end():
    # t_c = 10.1: grid p(10.1..10.4) = (1,0), (2,0), (3,0), (3,0) (held)
    c = tunnel_stage_centres(LINE, 10.1, 0.1, 3)
    assert c.shape == (3, 2, 2)
    assert c[:, 0, 0] == pytest.approx([1.0, 2.0, 3.0])
    assert c[:, 1, 0] == pytest.approx([2.0, 3.0, 3.0])
    assert np.all(c[..., 1] == 0.0)
    # the previous-stage centres are exactly the eq. 24 task centres for the same t_c
    task_centres = [t.predicate.center for t in tunnel_tasks(LINE, 10.1, 0.1, 3, 0.4)]
    assert c[:, 0, :] == pytest.approx(np.array(task_centres))


@pytest.mark.parametrize(
    ("positions", "dt"),
    [
        (np.zeros((0, 2)), 0.1),  # no position
        (np.array([[0.0, math.nan]]), 0.1),  # NaN
        (np.array([[math.inf, 0.0]]), 0.1),  # infinite
        (np.zeros((2, 2)), 0.0),  # dt = 0
        (np.zeros((2, 2)), -0.1),  # dt < 0
        (np.zeros((2, 2)), math.nan),  # dt NaN
    ],
)
def test_predicted_path_validation(positions, dt):
    with pytest.raises(ValueError, match="predicted path of agent7"):
        PredictedPath("agent7", 0.0, dt, positions)


# -- a neighbour known only up to t_j: the disc of what it can reach grows at its top speed -------
def test_reachable_disc_grows_at_top_speed_from_when_it_was_last_known():
    r = PredictedPath.reachable("agent2", 4.0, (1.0, 2.0), 0.5)
    assert r.growth == 0.5 and r.t0 == 4.0
    assert r.at(np.array([3.0, 4.0, 9.0])) == pytest.approx(np.tile([1.0, 2.0], (3, 1)))
    # v̄ (t − t_j): nothing before it was seen, 0.5 m one second later, 1.5 m three seconds later
    assert r.extra_radius(np.array([3.0, 4.0, 5.0, 7.0])) == pytest.approx([0.0, 0.0, 0.5, 1.5])
    assert LINE.growth == 0.0 and LINE.extra_radius(11.0)[0] == 0.0  # a plan does not grow


def test_growth_must_be_finite_and_not_negative():
    for bad in (-0.1, math.nan, math.inf):
        with pytest.raises(ValueError, match="growth"):
            PredictedPath.reachable("agent2", 0.0, (1.0, 2.0), bad)


def test_last_known_is_the_freshest_finite_sighting():
    plan = Sighting(1.0, 0.5, 2.3, "plan")
    mvalue = Sighting(2.0, 0.8, 2.3, "mvalue")
    pose = Sighting(1.5, 0.7, 2.3, "pose")
    assert last_known([plan, mvalue, pose]) is mvalue
    assert last_known([plan, None, Sighting(9.0, math.nan, 0.0, "pose")]) is plan
    assert last_known([None, None]) is None


def test_reach_margin_is_the_grown_collision_cbf_now():
    r = PredictedPath.reachable("agent2", 10.0, (0.0, 0.0), 0.5)
    # ‖p − p_j‖ − d_safe − v̄ (t − t_j): 1.0 − 0.4 − 0.5 · 0.4 = 0.4 at t = 10.4
    assert reach_margin(r, (1.0, 0.0), 10.4, 0.4) == pytest.approx(0.4)
    assert reach_margin(r, (1.0, 0.0), 11.2, 0.4) == pytest.approx(0.0)
    assert reach_margin(r, (1.0, 0.0), 12.0, 0.4) == pytest.approx(-0.4)


def test_a_disc_is_out_of_reach_only_if_no_stage_can_meet_it() -> None:
    # a robot at up to 0.5 m/s; a body 3.55 m away seen 0.2 s ago, at up to 0.5 m/s: over a 3 s
    # horizon its disc grows to 1.6 m and the robot covers 1.5 m, so 3.55 − 0.4 − 1.6 − 1.5 =
    # 0.05 m are left, less than the slack: it may bind
    assert not out_of_reach(3.55, 0.2, 0.5, 0.5, 3.0, 0.4)
    assert out_of_reach(3.5 + 2 * REACH_SLACK, 0.2, 0.5, 0.5, 3.0, 0.4)
    assert not out_of_reach(3.5 + 2 * REACH_SLACK, 1.2, 0.5, 0.5, 3.0, 0.4)  # seen 1 s earlier
    # and it agrees with the grown CBF of the disc at the horizon's end
    disc = PredictedPath.reachable("agent9", 9.8, (3.8, 0.0), 0.5)
    assert reach_margin(disc, (0.0, 0.0), 13.0, 0.4) - 1.5 == pytest.approx(0.3)
    assert out_of_reach(3.8, 0.2, 0.5, 0.5, 3.0, 0.4)
