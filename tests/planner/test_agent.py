"""One agent's control step (AgentPlanner): P3 with its CBF slots, and the fallback chain when the
solver fails — shifted previous plan, then the CBF-QP of Lemma 2, then stop; never a NaN."""

from __future__ import annotations

import math

import numpy as np
import pytest

from stlfleet.planner.agent import AgentPlanner
from stlfleet.planner.allocation import TaskSets
from stlfleet.planner.dynamics import SingleIntegrator, Unicycle
from stlfleet.planner.nmpc import NmpcConfig, NmpcSolution
from stlfleet.planner.stl import Predicate, Task
from stlfleet.planner.tunnel import PredictedPath

N = 10
DT = 0.1
ARENA = (0.1, 0.1, 3.7, 4.5)  # the vineyard's inner box
POLE = Task("G", Predicate("avoid", (1.2, 1.0), 0.4), 0.0, 100.0, hard=True, uid="pole")
GOAL = Task("F", Predicate("reach", (3.0, 1.0), 0.2), 5.0, 10.0, uid="goal")


def planner(dynamics=None, hard=(POLE,), soft=(GOAL,), **cfg):
    config = NmpcConfig(horizon=N, dt=DT, **({"n_hard": 4, "n_soft": 2} | cfg))
    return AgentPlanner(1, dynamics or SingleIntegrator(), TaskSets(hard, soft), ARENA, nmpc=config)


def failed(nx: int):
    """A solver stand-in that always fails and returns NaN everywhere."""

    def solve(_inp):
        nan = math.nan
        return NmpcSolution(
            ok=False,
            status="forced failure",
            X=np.full((N + 1, nx), nan),
            U=np.full((N, 2), nan),
            eps_h=np.full(N, nan),
            eps_s=np.full(N, nan),
            iterations=0,
            cost=nan,
        )

    return solve


def assert_bounded(u, lim=0.5):
    assert np.all(np.isfinite(u))
    assert np.all(np.abs(u) <= lim + 1e-9)


def test_step_returns_bounded_input_and_full_plan():
    ap = planner()
    r = ap.step(0.0, np.array([0.3, 1.0]))
    assert r.status == "ok"
    assert_bounded(r.u)
    assert r.plan.positions.shape == (N + 1, 2)
    assert np.all(np.isfinite(r.plan.positions))
    assert r.plan.t0 == 0.0 and r.plan.dt == DT and r.plan.body == "agent1"
    assert r.plan.positions[0] == pytest.approx([0.3, 1.0], abs=1e-8)
    # the goal lies along +x (and the pole too, 0.9 m away: 0.5 m of clearance left)
    assert r.u[0] > 0.0
    assert np.all(np.isfinite([r.eps_h, r.eps_s]))


def test_step_reports_cbf_values_by_hand():
    ap = planner()
    r = ap.step(0.0, np.array([0.3, 1.0]))
    # pole: h = ‖(0.3, 1) − (1.2, 1)‖ − 0.4 = 0.5; γ = γ∞ = 0.01 (already safe) → b = 0.49
    # goal F[5,10]: h = 0.2 − 2.7 = −2.5, γ0 = h − 0.1 → b = 0.1 at engagement
    assert r.cbf == pytest.approx({"pole": 0.49, "goal": 0.1})
    assert r.b_hard == pytest.approx(0.49)
    assert r.dropped_slots == 0
    assert r.unknown_bodies == ()


def test_m_value_by_hand():
    ap = planner()
    # (0.3, 1.0) → goal (3.0, 1.0): 100 · 2.7² = 729; no motion yet → no smoothness term
    m, terms = ap.m_value(0.0, np.array([0.3, 1.0]))
    assert m == pytest.approx(729.0)
    assert terms["smoothness"] == 0.0


def test_unicycle_step_is_bounded():
    ap = planner(Unicycle())
    r = ap.step(0.0, np.array([0.3, 1.0, 0.0]))
    assert r.status == "ok"
    assert_bounded(r.u)
    assert r.plan.positions.shape == (N + 1, 2)
    assert r.u[0] > 0.0  # facing the goal: drives forward


def test_body_tasks_use_given_predictions_and_report_unknown_bodies():
    human = Task(
        "G",
        Predicate("avoid", (0.0, 0.0), 0.35, body="human"),
        0.0,
        100.0,
        hard=True,
        uid="human:avoid",
    )
    ap = planner(hard=(POLE, human))
    r = ap.step(0.0, np.array([0.3, 1.0]))
    assert r.unknown_bodies == ("human",)
    assert "human:avoid" not in r.cbf
    ap = planner(hard=(POLE, human))
    seen = {"human": PredictedPath.stationary("human", 0.0, (0.3, 2.0))}
    r = ap.step(0.0, np.array([0.3, 1.0]), bodies=seen)
    assert r.unknown_bodies == ()
    # h = ‖(0.3, 1) − (0.3, 2)‖ − 0.35 = 0.65, γ = 0.01 → b = 0.64
    assert r.cbf["human:avoid"] == pytest.approx(0.64)


def test_too_many_hard_slots_are_counted_as_dropped():
    # three poles 0.5–0.7 m away, room for two in P3: one is dropped
    poles = tuple(
        Task("G", Predicate("avoid", c, 0.3), 0.0, 100.0, hard=True, uid=f"p{i}")
        for i, c in enumerate([(0.8, 1.0), (0.3, 1.6), (0.3, 0.4)])
    )
    ap = planner(hard=poles, n_hard=2)
    r = ap.step(0.0, np.array([0.3, 1.0]))
    assert r.dropped_slots == 1
    assert_bounded(r.u)


def test_failure_after_a_good_step_uses_the_shifted_plan(monkeypatch):
    ap = planner()
    x = np.array([0.3, 1.0])
    good = ap.step(0.0, x)
    assert good.status == "ok"
    x1 = ap.dynamics.step(x, good.u, DT)
    monkeypatch.setattr(ap.solver, "solve", failed(2))
    r = ap.step(DT, x1)
    assert r.status == "fallback:shifted"
    assert_bounded(r.u)
    assert math.isnan(r.eps_h) and math.isnan(r.eps_s)
    # the shifted plan is the previous one moved one stage: X'[k] = X[k+1], the end held
    assert r.plan.positions[:-1] == pytest.approx(good.plan.positions[1:], abs=1e-9)
    assert r.plan.positions[-1] == pytest.approx(good.plan.positions[-1], abs=1e-9)
    assert r.plan.t0 == pytest.approx(DT)
    # and a second failure in a row shifts by two stages
    r2 = ap.step(2 * DT, ap.dynamics.step(x1, r.u, DT))
    assert r2.status == "fallback:shifted"
    assert r2.plan.positions[:-2] == pytest.approx(good.plan.positions[2:], abs=1e-9)


def test_failure_with_no_plan_left_uses_the_cbf_qp(monkeypatch):
    ap = planner()
    x = np.array([0.3, 1.0])
    assert ap.step(0.0, x).status == "ok"
    monkeypatch.setattr(ap.solver, "solve", failed(2))
    # 5 s later the old plan (1 s long) is used up
    r = ap.step(5.0, x)
    assert r.status == "fallback:cbf_qp"
    assert_bounded(r.u)
    assert np.all(np.isfinite(r.plan.positions))
    # far from the pole (b = 0.49) and the walls (≥ 0.2 m): nothing binds → u = 0
    assert r.u == pytest.approx([0.0, 0.0])


def test_failure_at_the_first_step_uses_the_cbf_qp(monkeypatch):
    ap = planner()
    monkeypatch.setattr(ap.solver, "solve", failed(2))
    r = ap.step(0.0, np.array([0.3, 1.0]))
    assert r.status == "fallback:cbf_qp"
    assert_bounded(r.u)
    assert r.plan.positions.shape == (N + 1, 2)


def test_shifted_plan_that_breaks_a_new_tunnel_is_rejected(monkeypatch):
    ap = planner()
    x = np.array([0.3, 1.0])
    good = ap.step(0.0, x)
    x1 = ap.dynamics.step(x, good.u, DT)
    # a higher-priority neighbour now comes down the line y = 1 from (1.5, 1) to (0.4, 1) within
    # the horizon; the old plan (x from 0.3 to ≈ 0.49) runs into it: at stage 8 the neighbour is
    # at 1.5 − 0.11 · 8 = 0.62, the shifted plan at x < 0.5 → closer than d_safe = 0.4
    neighbour = PredictedPath("agent2", DT, DT, np.linspace([1.5, 1.0], [0.4, 1.0], N + 1))
    monkeypatch.setattr(ap.solver, "solve", failed(2))
    r = ap.step(DT, x1, higher=[neighbour])
    assert r.status == "fallback:cbf_qp"
    assert_bounded(r.u)


def test_cbf_qp_pushes_out_of_a_pole_clearance(monkeypatch):
    ap = planner(soft=())
    monkeypatch.setattr(ap.solver, "solve", failed(2))
    x = np.array([1.0, 1.0])  # 0.2 m from the pole centre, inside its 0.4 m clearance
    r = ap.step(0.0, x)
    # the state itself breaks the pole's hard CBF: reported as such, whatever made the command
    assert r.status == "hard_violation" and r.violation.startswith("pole")
    assert r.fallback == "fallback:cbf_qp"
    # the safety filter cannot recover 0.21 m in one step; it only forbids going deeper, which
    # the CBF-QP's command already respects, so the command goes out unchanged
    assert r.safety == ""
    # By hand: h = 0.2 − 0.4 = −0.2; recovery ramp γ(t) = −0.3 + (0.01 + 0.3) t / 2 (from h − 0.1
    # to γ∞ = 0.01 in 2 s). At the first stage γ(0.1) = −0.2845 → b = −0.2 + 0.2845 = 0.0845;
    # ∂b/∂t = −0.31/2 = −0.155; ∇b = (−1, 0) (away from the pole, which is at +x).
    # c = −b − ∂b/∂t = −0.0845 + 0.155 = 0.0705 → u = (−0.0705, 0). The walls (b ≥ 0.9) add
    # softmax weight e^(−10 · 0.8155) ≈ 3e−4: below 2e−4 in u.
    assert r.u == pytest.approx([-0.0705, 0.0], abs=2e-4)
    x_next = ap.dynamics.step(x, r.u, DT)
    # distance grows from 0.2 to 0.2 + 0.1 · 0.0705 = 0.20705
    assert np.linalg.norm(x_next - [1.2, 1.0]) == pytest.approx(0.20705, abs=2e-5)
    assert np.linalg.norm(x_next - [1.2, 1.0]) > 0.2


def test_cbf_qp_infeasible_for_unicycle_sideways_stops(monkeypatch):
    # heading +y with the pole straight to the right: v moves along y only, which cannot increase
    # the distance to (1.2, 1) to first order → QP infeasible → stop with u = 0, never NaN
    ap = planner(Unicycle(), soft=())
    monkeypatch.setattr(ap.solver, "solve", failed(3))
    r = ap.step(0.0, np.array([1.0, 1.0, math.pi / 2]))
    assert r.status == "hard_violation"  # it starts inside the clearance: never reported "ok"
    assert r.fallback == "fallback:stop"
    assert r.u == pytest.approx([0.0, 0.0])
    assert np.all(np.isfinite(r.plan.positions))


def test_nmpc_inside_clearance_does_not_go_deeper():
    # without forcing a failure the P3 recovery ramp also moves the robot out, never in
    ap = planner(soft=())
    x = np.array([1.0, 1.0])
    r = ap.step(0.0, x)
    assert_bounded(r.u)
    x_next = ap.dynamics.step(x, r.u, DT)
    assert np.linalg.norm(x_next - [1.2, 1.0]) >= 0.2 - 1e-6


def test_shifted_plan_is_not_used_after_a_state_jump(monkeypatch):
    ap = planner()
    x = np.array([0.3, 1.0])
    assert ap.step(0.0, x).status == "ok"
    monkeypatch.setattr(ap.solver, "solve", failed(2))
    jumped = np.array([1.0, 1.0])  # 0.2 m from the pole centre: inside its 0.4 m clearance
    r = ap.step(DT, jumped)
    assert r.plan.positions[0] == pytest.approx(jumped, abs=1e-6)
    x_next = ap.dynamics.step(jumped, r.u, DT)
    assert np.linalg.norm(x_next - [1.2, 1.0]) >= 0.2


def test_only_slots_that_can_bind_reach_p3_most_critical_first():
    """A hard avoid slot whose margin outruns v_max · kΔt at every stage cannot bind and stays
    out of P3; reach slots always stay; the rest come most critical first."""
    ap = planner()
    p = np.array([1.0, 1.0])
    lead = DT * np.arange(1, N + 1)
    g = np.zeros(N)

    def disc(cx, radius=0.4, sign=-1.0):
        return (np.tile([cx, 1.0], (N, 1)), g, radius, sign)

    far = disc(1.0 + 0.4 + ap.dynamics.max_speed * N * DT + 0.2)  # beyond reach all horizon
    near, nearer = disc(1.7), disc(1.5)
    reach_far = disc(9.0, 0.2, 1.0)
    idle = (np.tile([1.3, 1.0], (N, 1)), np.full(N, -1e3), 0.4, -1.0)  # inactive stages
    kept = ap._binding([far, near, reach_far, nearer, idle], p, lead)
    assert [s[0][0, 0] for s in kept] == [9.0, 1.5, 1.7]  # reach (margin < 0) first
    assert ap._binding([], p, lead) == []


def test_a_growing_neighbour_raises_every_stage_of_its_tunnel_by_its_reach():
    """Grown eq. 24: ‖p_k − p_j(t_j)‖ − d_safe ≥ γ_k + v̄ (t_k − t_j) at each stage t_k."""
    ap = planner()
    # 0.8 m away (within reach over the horizon, so its tunnel is imposed), last known 0.2 s ago
    p, t = np.array([0.8, 1.0]), 2.0
    times = t + DT * np.arange(1, N + 1)
    fixed = PredictedPath.stationary("agent2", 1.8, (1.6, 1.0))
    grown = PredictedPath.reachable("agent2", 1.8, (1.6, 1.0), 0.5)
    (c0, g0, r0, _), _ = ap._tunnel_slots(p, t, times, [fixed])
    (c1, g1, r1, _), _ = ap._tunnel_slots(p, t, times, [grown])
    assert np.allclose(c0, c1) and r0 == r1
    # hard: the disc as it may be by the next step, t + Δt − t_j = 0.3 s at 0.5 m/s
    assert g1 - g0 == pytest.approx(np.full(N, 0.5 * 0.3))
    # soft: its growth over the whole horizon
    ((c, g, r, sign),) = ap._reach_soft_slots(times, [grown, fixed])
    assert np.allclose(c, [1.6, 1.0]) and r == ap.agent_safe and sign == -1.0
    assert g == pytest.approx(ap.cbf.gamma_inf_avoid + 0.5 * (times - 1.8))


def test_a_growing_neighbour_that_may_be_here_brakes_the_robot():
    ap = planner(hard=(), soft=(GOAL,))
    x = np.array([0.3, 1.0])
    # last known 1.0 m away 1 s ago at 0.5 m/s: 1.0 − 0.4 − 0.55 = 0.05 m left by the next
    # step, the robot plans
    near = PredictedPath.reachable("agent2", 4.0, (1.3, 1.0), 0.5)
    r = ap.step(5.0, x, [near])
    assert r.safety != "brake" and np.all(np.isfinite(r.u))
    assert r.plan.positions[-1, 0] < 1.3 - 0.4  # and keeps out of where agent 2 may be
    # 2 s ago: it may be within d_safe already — nothing is known to be safe, stop
    old = PredictedPath.reachable("agent2", 3.0, (1.3, 1.0), 0.5)
    r = ap.step(5.0, x, [old])
    assert r.safety == "brake" and np.all(r.u == 0.0)
    assert r.safety_binding and "agent2 last known 2.00 s ago" in r.safety_binding[0]
    assert np.allclose(r.plan.positions, x)  # the plan says it stays
    # a fresh plan of the same neighbour standing there: no brake
    r = ap.step(5.0, x, [PredictedPath.stationary("agent2", 5.0, (1.3, 1.0))])
    assert r.safety != "brake"


def test_a_neighbour_out_of_reach_all_horizon_gets_no_tunnel_unless_its_disc_grows():
    ap = planner()
    p, t = np.array([0.3, 1.0]), 2.0
    times = t + DT * np.arange(1, N + 1)
    # 0.4 + 0.02 + γ∞ + v_max · N Δt = 0.93 m: 1.3 m away cannot bind within the horizon
    far = PredictedPath.stationary("agent2", 1.9, (1.6, 1.0))
    assert ap._tunnel_slots(p, t, times, [far]) == []
    near = PredictedPath.stationary("agent2", 1.9, (1.1, 1.0))
    assert len(ap._tunnel_slots(p, t, times, [near])) == 2
    grown = PredictedPath.reachable("agent2", 1.0, (1.6, 1.0), 0.5)  # may be anywhere nearer
    assert len(ap._tunnel_slots(p, t, times, [grown])) == 2


def test_a_growing_disc_far_away_gets_no_soft_slot():
    # robots beyond a radius graph's reach are avoided as the discs of what they can reach:
    # 3–4 m away, growing at 0.5 m/s over the 1 s horizon, they cannot bind, so they take none
    # of the solver's two soft slots
    ap = planner(soft=())
    x = np.array([0.3, 1.0])
    far = [PredictedPath.reachable(f"agent{k}", 2.0, (3.3, 1.0 + k), 0.5) for k in range(2, 5)]
    assert ap.step(2.0, x, far).dropped_soft == 0
    near = [PredictedPath.reachable(f"agent{k}", 2.0, (1.3, 0.5 * k), 0.5) for k in range(2, 5)]
    assert ap.step(2.0, x, near).dropped_soft == 1  # three that can bind: one has no room


def test_a_robot_past_a_wall_margin_does_not_creep_further_out():
    # 1 mm past the right wall (a push), backing along it on a heading slightly past π/2 towards
    # a goal beyond the wall: each step's plan may keep x where it is, never move it outward
    goal = Task("F", Predicate("reach", (4.2, 0.5), 0.2), 0.0, 10.0, uid="out")
    ap = planner(Unicycle(), hard=(), soft=(goal,))
    x = np.array([3.701, 3.0, math.pi / 2 + 0.004])
    first = x[0]
    for k in range(40):
        r = ap.step(DT * k, x)
        assert r.plan.positions[1:, 0].max() <= max(first, 3.7) + 1e-7, k
        x = np.array([*r.plan.positions[1], x[2] + DT * r.u[1]])
        first = x[0]


def _standing(x: float, y: float):
    from stlfleet.planner.prediction import PersonPrediction

    path = PredictedPath("human", 0.0, DT, np.array([[x, y]]))
    return {"human": PersonPrediction(path, (0.0, 0.0), 0.0, 0.0, standing=True)}


PERSON = Task("G", Predicate("avoid", (0.0, 0.0), 0.35, body="human"), 0.0, 100.0, hard=True)


def _person_discs(rm):
    return [d.centre for d in rm.discs if d.name == "human"]


def test_a_persons_new_stop_reaches_the_road_map_one_call_later_whoever_builds_it():
    first, second = _standing(2.0, 3.0), _standing(2.0, 1.0)
    built_between, built_next = planner(hard=(POLE, PERSON)), planner(hard=(POLE, PERSON))
    for ap in (built_between, built_next):
        assert _person_discs(ap.roadmap(first)) == [(2.0, 3.0)]  # no map yet: built at once
        assert not ap.prepare_guidance()  # nothing left for later
        # the person stops elsewhere: this call keeps the map of where they stood
        assert _person_discs(ap.roadmap(second)) == [(2.0, 3.0)]
    assert built_between.prepare_guidance()  # between steps
    assert not built_between.prepare_guidance()
    # the next call has the new stop, built between steps or by that call
    for ap in (built_between, built_next):
        assert _person_discs(ap.roadmap(second)) == [(2.0, 1.0)]
        assert not ap.prepare_guidance()
    assert built_between.roadmap(second) is built_next.roadmap(second)  # the same cached map


def test_a_person_beyond_reach_moves_the_road_map_only_past_a_larger_shuffle():
    """Seen from a robot that cannot reach them over the horizon, a standing person's disc in the
    road map follows them past 5 cm plus 25 cm per metre beyond that reach; near, past 5 cm."""
    ap = planner(Unicycle(), hard=(POLE, PERSON))  # reach over the horizon: 0.5 m/s · 1 s
    far, near = np.array([0.3, 0.3]), np.array([2.0, 3.3])
    assert _person_discs(ap.roadmap(_standing(2.0, 4.0), far)) == [(2.0, 4.0)]
    # 3.5 m away and more, 3 m beyond reach: 0.05 + 0.25 · 3 = 0.8 m of shuffle is not followed
    for y in (3.8, 3.6, 3.4):
        ap.roadmap(_standing(2.0, y), far)
        assert ap.prepare_guidance() is False
    ap.roadmap(_standing(2.0, 3.0), far)  # a metre (0.05 + 0.25 · 2.7 m beyond reach): followed
    assert ap.prepare_guidance()
    assert _person_discs(ap.roadmap(_standing(2.0, 3.0), far)) == [(2.0, 3.0)]
    # the robot beside them: 6 cm is followed
    ap.roadmap(_standing(2.0, 2.94), near)
    assert ap.prepare_guidance()
    assert _person_discs(ap.roadmap(_standing(2.0, 2.94), near)) == [(2.0, 2.94)]


def test_preparing_guidance_builds_the_goal_fields_the_last_step_asked_for():
    from stlfleet.planner.guidance import Disc

    goal = Task("F", Predicate("reach", (1.2, 2.2), 0.2), 5.0, 10.0, uid="goal")
    config = NmpcConfig(horizon=N, dt=DT, n_hard=4, n_soft=2)
    ap = AgentPlanner(
        1,
        SingleIntegrator(),
        TaskSets((POLE, PERSON), (goal,)),
        ARENA,
        nmpc=config,
        obstacles=(Disc(POLE.predicate.center, POLE.predicate.radius, "pole"),),
    )
    p, tasks = np.array([1.2, 0.3]), [goal]
    assert ap._guide(tasks, p, 0.0, _standing(3.0, 4.0))  # a waypoint: the pole hides the goal
    ap._guide(tasks, p, 0.1, _standing(2.5, 1.0))  # the person stops somewhere new
    assert ap.prepare_guidance()
    rm = ap.roadmap(_standing(2.5, 1.0))
    assert _person_discs(rm) == [(2.5, 1.0)]
    assert len(rm._goals) == 1  # the goal's distance field is there before the next step asks


def ahead(nx: int, u0):
    """A solver stand-in whose plan drives at ``u0`` for the whole horizon."""

    def solve(inp):
        return NmpcSolution(
            ok=True,
            status="stand-in",
            X=np.repeat(np.asarray(inp.x0, float)[None], N + 1, axis=0),
            U=np.tile(np.asarray(u0, float), (N, 1)),
            eps_h=np.zeros(N),
            eps_s=np.zeros(N),
            iterations=1,
            cost=0.0,
        )

    return solve


def test_in_real_time_the_filter_keeps_the_margin_for_as_long_as_the_command_may_act(monkeypatch):
    """A command may drive the robot until it stops holding it (``acts_for``), longer than Δt
    when the next command comes late. Heading at the pole at full speed, 0.07 m from its margin:
    over Δt = 0.1 s the step fits (nominal), but held for 0.15 s it would end 5 mm inside the
    margin; with ``acts_for`` = 0.15 the filter slows it so that it fits 0.15 s."""
    x = np.array([0.72, 1.0])  # 0.48 m from the pole, whose margin is 0.41 m
    for acts_for, expect in ((None, 0.5), (0.15, 0.07 / 0.15)):
        ap = planner(soft=())
        monkeypatch.setattr(ap.solver, "solve", ahead(2, [0.5, 0.0]))
        r = ap.step(0.0, x, acts_for=acts_for)
        assert r.u[0] == pytest.approx(expect, abs=1e-6) and r.u[1] == pytest.approx(0.0)
        held = np.linalg.norm(ap.dynamics.step(x, r.u, 0.15) - [1.2, 1.0])
        if acts_for is None:
            assert held == pytest.approx(0.405)  # the margin broken by a late next command
        else:
            assert held >= 0.41 - 1e-9
    # shorter than Δt changes nothing: the command acts at least one step
    ap = planner(soft=())
    monkeypatch.setattr(ap.solver, "solve", ahead(2, [0.5, 0.0]))
    assert ap.step(0.0, x, acts_for=0.05).u[0] == pytest.approx(0.5)


# a row of poles across the top of the arena, 3 m from where the robots below start
FAR_POLES = tuple(
    Task("G", Predicate("avoid", (x, 4.1), 0.3), 0.0, 100.0, hard=True, uid=f"far{k}")
    for k, x in enumerate(np.arange(0.4, 3.6, 0.4))
)


def test_obstacles_out_of_reach_change_nothing_but_are_still_reported():
    """A site of many poles costs a step only the ones near the robot: with the far row of poles
    the closed loop is the same to the last bit as without it, and every pole's CBF value is
    still reported."""
    alone, crowded = planner(Unicycle()), planner(Unicycle(), hard=(POLE, *FAR_POLES))
    xa = xc = np.array([0.3, 0.8, 0.0])
    for k in range(40):
        ra, rc = alone.step(k * DT, xa), crowded.step(k * DT, xc)
        assert np.array_equal(ra.u, rc.u) and np.array_equal(ra.plan.positions, rc.plan.positions)
        assert ra.status == rc.status and ra.safety == rc.safety
        assert set(rc.cbf) == {"pole", "goal", *(t.uid for t in FAR_POLES)}
        assert rc.b_hard == ra.b_hard  # the nearest pole is the one that counts
        xa, xc = alone.dynamics.step(xa, ra.u, DT), crowded.dynamics.step(xc, rc.u, DT)
    assert xa[0] > 0.6  # it moved on towards the goal past the pole


def test_the_reach_test_keeps_every_slot_and_hazard_that_can_bind():
    """Wherever the robot is, the static tasks that the reach test leaves out are ones that
    neither P3's slot filter nor the safety filter would have kept."""
    from stlfleet.planner.cbf import INACTIVE
    from stlfleet.planner.safety import safety_filter

    rng = np.random.default_rng(3)
    poles = tuple(
        Task("G", Predicate("avoid", tuple(c), 0.3), 0.0, 100.0, hard=True, uid=f"p{k}")
        for k, c in enumerate(rng.uniform((0.3, 0.3), (3.5, 4.3), size=(30, 2)).round(2))
    )
    ap = planner(Unicycle(), hard=poles)
    times = DT * np.arange(1, N + 1)
    left_out = 0
    for p in rng.uniform((0.1, 0.1), (3.7, 4.5), size=(150, 2)):
        h = ap._h_now(poles, p, {}, 0.0)
        g = ap.hard_schedule.gammas(poles, h, 0.0, np.concatenate([[0.0], times]))
        keep = ap._within_reach(poles, h, g[:, 1:], times, 0.25)
        near = [t for t, k in zip(poles, keep, strict=True) if k]
        left_out += len(poles) - len(near)
        every = ap._binding(ap._fill(poles, g[:, 1:], times, {}, set()), p, times)
        kept = ap._binding(ap._fill(near, g[keep, 1:], times, {}, set()), p, times)
        assert [s[0][0].tolist() for s in every] == [s[0][0].tolist() for s in kept]
        x = np.array([*p, rng.uniform(-np.pi, np.pi)])
        u = np.array([0.5, rng.uniform(-0.5, 0.5)])
        on = g[:, 0] > INACTIVE
        walls = ap._walls(p)
        full = safety_filter(
            ap.dynamics, x, u, 0.25, ap._hazards(poles, on, 0.0, {}, {}, (), 0.25), walls
        )
        part = safety_filter(
            ap.dynamics, x, u, 0.25, ap._hazards(near, on[keep], 0.0, {}, {}, (), 0.25), walls
        )
        assert np.array_equal(full.u, part.u) and full.action == part.action
        assert full.binding == part.binding
    assert left_out > 150 * 30 // 2  # most of the site is out of reach most of the time
