"""The last safety layer (planner.safety): the discrete-time CBF-QP on the outgoing command, by
hand and as an invariant over random states — never closer than a hazard's radius one step later,
whatever the nominal command, and a brake when nothing safe exists."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from stlfleet.planner.dynamics import SingleIntegrator, Unicycle
from stlfleet.planner.safety import (
    Hazard,
    MethodConfig,
    SafetyParams,
    arena_walls,
    safety_filter,
)

DT = 0.1
TOL = SafetyParams().tolerance
WALLS = arena_walls((0.0, 0.0, 4.0, 4.0))


def test_nominal_command_far_from_everything_goes_out_unchanged():
    r = safety_filter(Unicycle(), np.array([1.0, 1.0, 0.0]), [0.5, 0.2], DT, [], WALLS)
    assert r.action == "nominal"
    assert r.u == pytest.approx([0.5, 0.2])


def test_unicycle_slows_to_stop_at_a_pole_and_keeps_its_turn_rate():
    # heading +x at a pole 0.5 m ahead with radius 0.41: h = 0.09 − … at (0.08, 0): h = 0.01
    x = np.array([0.08, 0.0, 0.0])
    r = safety_filter(Unicycle(), x, [0.5, 0.1], DT, [Hazard("pole", (0.5, 0.0), 0.41)], [])
    assert r.action == "filtered" and r.binding == ("pole",)
    assert r.u[1] == pytest.approx(0.1)  # ω untouched: it does not move the centre
    # λ = 1: the step may use the whole margin, no more: v·chord ≈ 0.01 m → v ≈ 0.1 m/s
    x1 = Unicycle().step(x, r.u, DT)
    assert math.dist(x1[:2], (0.5, 0.0)) == pytest.approx(0.41, abs=2e-4)
    assert math.dist(x1[:2], (0.5, 0.0)) >= 0.41 - 1e-9


def test_single_integrator_projection_by_hand():
    # pole at +x, h = 0.45 − 0.41 = 0.04: vx · 0.1 ≤ 0.04 → vx ≤ 0.4; vy free
    r = safety_filter(
        SingleIntegrator(),
        np.array([0.0, 0.0]),
        [0.5, 0.2],
        DT,
        [Hazard("a", (0.45, 0.0), 0.41)],
        [],
    )
    assert r.action == "filtered"
    assert r.u == pytest.approx([0.4, 0.2])


def test_two_robots_share_the_decrease_and_never_meet():
    # head-on at full speed, each running the filter with share ½: the pair keeps d ≥ 0.41
    dyn = Unicycle()
    a, b = np.array([0.0, 0.0, 0.0]), np.array([1.0, 0.0, math.pi])
    closest = math.inf
    for _ in range(40):
        ra = safety_filter(dyn, a, [0.5, 0.0], DT, [Hazard("b", tuple(b[:2]), 0.41, share=0.5)], [])
        rb = safety_filter(dyn, b, [0.5, 0.0], DT, [Hazard("a", tuple(a[:2]), 0.41, share=0.5)], [])
        a, b = dyn.step(a, ra.u, DT), dyn.step(b, rb.u, DT)
        closest = min(closest, math.dist(a[:2], b[:2]))
    assert closest >= 0.41 - 1e-6
    assert closest < 0.45  # they do come close: the filter is not just a stop


def test_person_walking_in_is_dodged_by_backing_off():
    # a person walks towards the robot (heading +x) at 0.3 m/s: Δc = (−0.03, 0) per step
    dyn = Unicycle()
    hz = Hazard("human", (0.5, 0.0), 0.36, displacement=(-0.03, 0.0))
    far = safety_filter(dyn, np.array([0.0, 0.0, 0.0]), [0.0, 0.0], DT, [hz], [])
    assert far.action == "nominal"  # h = 0.14: standing still is safe for now
    # at (0.12, 0): h = 0.38 − 0.36 = 0.02 and the person closes 0.03 m, so with n = (−1, 0):
    # −0.1 v ≥ −0.02 + 0.03 → v ≤ −0.1 m/s (back off)
    x = np.array([0.12, 0.0, 0.0])
    r = safety_filter(dyn, x, [0.0, 0.0], DT, [hz], [])
    assert r.action == "filtered"
    assert r.u[0] == pytest.approx(-0.1, abs=1e-6)
    x1 = dyn.step(x, r.u, DT)
    assert math.dist(x1[:2], (0.47, 0.0)) >= 0.36 - 1e-9


def test_squeezed_between_two_robots_brakes():
    r = safety_filter(
        Unicycle(),
        np.array([0.0, 0.0, 0.0]),
        [0.5, 0.3],
        DT,
        [Hazard("a", (0.4, 0.0), 0.45), Hazard("b", (-0.4, 0.0), 0.45)],
        [],
    )
    # both already violated and no input backs away from both: not deeper is v = 0
    assert r.action in ("filtered", "brake")
    assert r.u[0] == pytest.approx(0.0, abs=1e-9)


def test_walls_are_held():
    x = np.array([3.98, 2.0, 0.0])
    r = safety_filter(Unicycle(), x, [0.5, 0.0], DT, [], WALLS)
    x1 = Unicycle().step(x, r.u, DT)
    assert x1[0] <= 4.0 + 1e-9


@settings(max_examples=200, deadline=None)
@given(
    st.floats(-1.0, 1.0),
    st.floats(-1.0, 1.0),
    st.floats(-math.pi, math.pi),
    st.floats(-0.5, 0.5),
    st.floats(-0.5, 0.5),
)
def test_one_step_later_every_static_hazard_is_kept(px, py, th, v, w):
    hazards = [Hazard("p1", (0.0, 0.0), 0.3), Hazard("p2", (0.7, 0.2), 0.25)]
    p = np.array([px, py])
    h0 = min(math.dist(p, hz.centre) - hz.radius for hz in hazards)
    if h0 < 0:
        return  # starts inside: covered by the "not deeper" rule
    dyn = Unicycle()
    x = np.array([px, py, th])
    r = safety_filter(dyn, x, [v, w], DT, hazards, [])
    x1 = dyn.step(x, r.u, DT)
    for hz in hazards:  # within the tolerance the filter shares with the NMPC
        assert math.dist(x1[:2], hz.centre) >= hz.radius - TOL - 1e-9


def test_a_slide_along_the_margin_that_ends_within_the_tolerance_goes_out_unchanged():
    """The lane swap's robot 2 on post S5's margin, reversing along it at full speed as its NMPC
    planned (a fleet run's numbers): the step ends 2 µm inside the margin. Held exactly, the
    filter set v = 0, and the robot stood there for 4 s while the NMPC planned the same slide
    again."""
    x = np.array([3.6746125229757927, 0.9209588478794218, -0.38072140143889494])
    u = [-0.4999987611290497, 0.03591860223038549]
    post = [Hazard("post S5", (3.5, 0.55), 0.41)]
    r = safety_filter(Unicycle(), x, u, DT, post, [])
    assert r.action == "nominal"
    x1 = Unicycle().step(x, r.u, DT)
    assert 0.41 - TOL < math.dist(x1[:2], (3.5, 0.55)) < 0.41
    exact = safety_filter(Unicycle(), x, u, DT, post, [], SafetyParams(tolerance=0.0))
    assert exact.action == "filtered" and exact.u[0] == pytest.approx(0.0, abs=1e-9)


def test_the_tolerance_does_not_add_up_along_a_pole():
    """Chords around a pole, each aimed 0.3 × the tolerance deeper than the last: the steps that
    end within the tolerance go out as planned, a deeper one is projected onto the margin
    itself — never more than the tolerance inside, however many steps."""
    dyn, R = Unicycle(), 0.41
    pole = [Hazard("pole", (0.0, 0.0), R)]
    x = np.array([0.0, -R, 0.0])
    depths, kept = [], 0
    for k in range(1, 30):
        phi = math.atan2(x[1], x[0]) + 0.1
        aim = (R - 0.3 * TOL * k) * np.array([math.cos(phi), math.sin(phi)])
        chord = aim - x[:2]
        x[2] = math.atan2(chord[1], chord[0])
        r = safety_filter(dyn, x, [float(np.hypot(*chord)) / DT, 0.0], DT, pole, [])
        kept += r.action == "nominal"
        x = dyn.step(x, r.u, DT)
        depths.append(R - math.dist(x[:2], (0.0, 0.0)))
    assert max(depths) <= TOL + 1e-9
    assert kept >= 3 and max(depths) > 0.5 * TOL  # steps inside the margin went out unchanged
    assert kept < 29  # and the deeper ones were filtered


def test_paper_mode_turns_every_addition_off():
    m = MethodConfig.for_mode("paper")
    assert not (m.safety_filter or m.guidance or m.deadlock or m.predict_person)
    assert m.two_way_stages == 0
    assert MethodConfig.for_mode("paper", guidance=True).guidance
    with pytest.raises(ValueError, match="unknown method mode"):
        MethodConfig.for_mode("fast")


_coord = st.floats(0.0, 4.0)


@settings(max_examples=150, deadline=None)
@given(
    st.sampled_from([Unicycle(), SingleIntegrator()]),
    st.tuples(_coord, _coord, st.floats(-math.pi, math.pi)),
    st.tuples(st.floats(-1.0, 1.0), st.floats(-1.0, 1.0)),
    st.lists(
        st.tuples(
            _coord,
            _coord,
            st.floats(0.05, 0.6),
            st.floats(-0.1, 0.1),
            st.floats(-0.1, 0.1),
            st.sampled_from([0.5, 1.0]),
        ),
        max_size=12,
    ),
)
def test_far_hazards_left_out_change_nothing(dyn, state, u_nom, specs):
    """Hazards too far to bind within Δt are left out of (F) for speed: the command is the one
    the filter gives with every hazard in, and h_min still counts every margin."""
    import stlfleet.planner.safety as safety

    x = np.array(state if dyn.nx == 3 else state[:2], float)
    hazards = [
        Hazard(f"h{i}", (cx, cy), r, (dx, dy), s) for i, (cx, cy, r, dx, dy, s) in enumerate(specs)
    ]
    fast = safety_filter(dyn, x, u_nom, DT, hazards, WALLS)
    with pytest.MonkeyPatch.context() as m:
        m.setattr(safety, "_reachable", lambda hz, *_: list(hz))
        full = safety_filter(dyn, x, u_nom, DT, hazards, WALLS)
    assert fast.action == full.action
    if fast.action == "brake":  # the reasons given: the hazards in the way, not the far ones
        assert set(fast.binding) <= set(full.binding)
    else:
        assert fast.binding == full.binding
    assert fast.u == pytest.approx(full.u, abs=1e-12)
    assert (fast.h_min, fast.h_name) == (full.h_min, full.h_name)
