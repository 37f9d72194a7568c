"""Robot models (eq. 1, eq. 37): the unicycle and the single integrator, integrated numerically
and checked against closed-form motions worked out by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from stlfleet.planner.dynamics import SingleIntegrator, Unicycle, make_dynamics


def integrate(model, x0, u, total, steps):
    x = np.asarray(x0, float)
    for _ in range(steps):
        x = model.step(x, np.asarray(u, float), total / steps)
    return x


def test_unicycle_straight_line_along_heading():
    # θ = π/2 (facing +y), v = 0.5 m/s for 2 s, ω = 0 → Δy = 1.0 m, Δx = 0, θ unchanged
    x = integrate(Unicycle(), [1.0, 2.0, math.pi / 2], [0.5, 0.0], total=2.0, steps=1)
    assert x == pytest.approx([1.0, 3.0, math.pi / 2], abs=1e-9)


def test_unicycle_straight_line_at_45_degrees():
    # θ = π/4, v = 0.4 for 1 s → Δx = Δy = 0.4·cos(π/4) = 0.28284
    x = integrate(Unicycle(), [0.0, 0.0, math.pi / 4], [0.4, 0.0], total=1.0, steps=1)
    assert x == pytest.approx([0.2828427, 0.2828427, math.pi / 4], abs=1e-6)


def test_unicycle_pure_rotation_keeps_position():
    # v = 0, ω = −0.5 rad/s for 3 s → θ = 1 − 1.5 = −0.5 rad, position fixed
    x = integrate(Unicycle(), [0.3, -0.7, 1.0], [0.0, -0.5], total=3.0, steps=1)
    assert x == pytest.approx([0.3, -0.7, -0.5], abs=1e-12)


def test_unicycle_quarter_circle_by_hand():
    # v = 0.5, ω = 0.5 → turning radius R = v/ω = 1 m; for π s the heading turns ω·π = π/2.
    # From (0, 0, 0): x = R sin(π/2) = 1, y = R (1 − cos(π/2)) = 1, θ = π/2.
    x = integrate(Unicycle(), [0.0, 0.0, 0.0], [0.5, 0.5], total=math.pi, steps=20)
    assert x == pytest.approx([1.0, 1.0, math.pi / 2], abs=1e-6)


def test_unicycle_f_g_at_heading():
    # eq. 37: f = 0, g = [[cos θ, 0], [sin θ, 0], [0, 1]]; θ = π/3 → cos 0.5, sin 0.866025
    f, g = Unicycle().f_g(np.array([0.0, 0.0, math.pi / 3]))
    assert f == pytest.approx([0.0, 0.0, 0.0])
    assert g == pytest.approx(np.array([[0.5, 0.0], [0.8660254, 0.0], [0.0, 1.0]]), abs=1e-7)
    assert g.shape == (3, 2)


def test_single_integrator_moves_by_u_times_dt():
    # ṗ = u: (0.3, −0.2) for 1.5 s from (1, 1) → (1.45, 0.7)
    x = integrate(SingleIntegrator(), [1.0, 1.0], [0.3, -0.2], total=1.5, steps=1)
    assert x == pytest.approx([1.45, 0.7], abs=1e-12)
    f, g = SingleIntegrator().f_g(np.array([5.0, 5.0]))
    assert f == pytest.approx([0.0, 0.0])
    assert g == pytest.approx(np.eye(2))


def test_state_from_pose_position_heading_and_max_speed():
    uni, si = Unicycle(), SingleIntegrator()
    assert uni.state_from_pose(1.0, 2.0, 0.3) == pytest.approx([1.0, 2.0, 0.3])
    assert si.state_from_pose(1.0, 2.0, 0.3) == pytest.approx([1.0, 2.0])
    assert uni.heading(np.array([1.0, 2.0, 0.3])) == pytest.approx(0.3)
    assert si.heading(np.array([1.0, 2.0])) == 0.0
    assert Unicycle.position(np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])) == pytest.approx(
        np.array([[1.0, 2.0], [4.0, 5.0]])
    )
    assert uni.max_speed == pytest.approx(0.5)
    # holonomic box |vx|, |vy| ≤ 0.5 → fastest diagonal √(0.5² + 0.5²) = 0.70711
    assert si.max_speed == pytest.approx(0.7071068)


def test_clip_u_bounds_and_nan():
    uni = Unicycle()  # |v| ≤ 0.5, |ω| ≤ 0.5
    assert uni.clip_u(np.array([0.7, -0.9])) == pytest.approx([0.5, -0.5])
    assert uni.clip_u(np.array([0.2, -0.1])) == pytest.approx([0.2, -0.1])
    assert uni.clip_u(np.array([math.nan, 0.3])) == pytest.approx([0.0, 0.3])
    assert uni.clip_u(np.array([math.nan, math.nan])) == pytest.approx([0.0, 0.0])
    assert uni.clip_u(np.array([math.inf, -math.inf])) == pytest.approx([0.5, -0.5])
    custom = Unicycle(u_max=(0.2, 1.0))
    assert custom.clip_u(np.array([-0.5, 0.8])) == pytest.approx([-0.2, 0.8])


def test_make_dynamics_by_name_and_bounds():
    uni = make_dynamics("unicycle")
    assert isinstance(uni, Unicycle)
    assert uni.u_max == (0.5, 0.5)
    si = make_dynamics("single_integrator", (0.3, 0.4))
    assert isinstance(si, SingleIntegrator)
    assert si.u_max == (0.3, 0.4)
    assert all(isinstance(v, float) for v in si.u_max)
    assert (si.nx, si.nu, uni.nx, uni.nu) == (2, 2, 3, 2)


def test_make_dynamics_unknown_name_lists_known():
    with pytest.raises(ValueError, match="unknown dynamics 'bicycle'") as info:
        make_dynamics("bicycle")
    assert "single_integrator, unicycle" in str(info.value)
