"""The joint P3 of the centralized baseline (planner.centralized): with one agent it is that
agent's own P3; two agents swapping places keep d_safe at every stage and reach their goals."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from stlfleet.planner.allocation import TaskSets
from stlfleet.planner.cbf import CbfParams
from stlfleet.planner.centralized import JointMember, JointNmpc, pair_gamma
from stlfleet.planner.dynamics import SingleIntegrator, Unicycle
from stlfleet.planner.nmpc import NmpcConfig, NmpcInput, NmpcSolver, Slots
from stlfleet.planner.tunnel import PredictedPath

N = 20
D_SAFE = 0.4
CONFIG = NmpcConfig(horizon=N, n_hard=2, n_soft=2, rti=False)  # the joint P3 is an NLP


def reach(goal, radius: float = 0.2) -> Slots:
    s = Slots.empty(1, N)
    s.centers[0] = goal
    s.gamma[0] = 0.05
    s.radius[0] = radius
    s.sign[0] = 1.0
    return s


def make_input(x0, goal, nu: int = 2) -> NmpcInput:
    return NmpcInput(
        np.asarray(x0, float),
        np.zeros(nu),
        Slots.empty(0, N),
        reach(goal),
        np.tile([-10.0, -10.0], (N, 1)),
        np.tile([10.0, 10.0], (N, 1)),
    )


def test_one_agent_is_its_own_p3() -> None:
    own = NmpcSolver(Unicycle(u_max=(0.5, 0.5)), CONFIG)
    joint = JointNmpc({1: NmpcSolver(Unicycle(u_max=(0.5, 0.5)), CONFIG)}, D_SAFE)
    inp = make_input([0.0, 0.0, 0.0], (1.0, 0.3))
    ref = own.solve(inp)
    sol = joint.solve({1: inp})
    assert ref.ok and sol.ok
    assert sol.by_agent[1].iterations == ref.iterations
    assert np.allclose(sol.by_agent[1].X, ref.X, atol=1e-6)
    assert np.allclose(sol.by_agent[1].U, ref.U, atol=1e-6)
    assert sol.solver_ms > 0 and sol.min_separation == float("inf")


@pytest.mark.parametrize("dynamics", [SingleIntegrator, Unicycle])
def test_two_agents_swapping_keep_d_safe_and_reach_their_goals(dynamics) -> None:
    members = {i: NmpcSolver(dynamics(u_max=(0.5, 0.5)), CONFIG) for i in (1, 2)}
    joint = JointNmpc(members, D_SAFE)
    nx = members[1].dynamics.nx
    x = {1: np.array([0.0, 0.02, 0.0][:nx]), 2: np.array([2.0, 0.0, np.pi][:nx])}
    goal = {1: (2.0, 0.0), 2: (0.0, 0.0)}
    closest = np.inf
    for _ in range(200):  # 20 s
        sol = joint.solve({i: make_input(x[i], goal[i]) for i in x})
        assert sol.ok, sol.status
        a, b = sol.by_agent[1].X[:, :2], sol.by_agent[2].X[:, :2]
        # every stage of the joint plan keeps d_safe (up to the solver tolerance)
        assert np.min(np.linalg.norm(a - b, axis=1)) >= D_SAFE - 1e-4
        assert sol.min_separation >= D_SAFE - 1e-4
        for i in x:
            x[i] = members[i].dynamics.step(x[i], sol.by_agent[i].U[0], CONFIG.dt)
        closest = min(closest, float(np.linalg.norm(x[1][:2] - x[2][:2])))
    assert closest >= D_SAFE - 1e-4
    assert closest < D_SAFE + 0.05  # they did have to pass each other
    for i in x:
        assert np.linalg.norm(x[i][:2] - np.asarray(goal[i])) < 0.21, (i, x[i])


def test_three_agents_every_pair_is_constrained() -> None:
    members = {i: NmpcSolver(SingleIntegrator(u_max=(0.5, 0.5)), CONFIG) for i in (1, 2, 3)}
    joint = JointNmpc(members, D_SAFE)
    # three robots crossing through the same point
    starts = {1: (0.0, 0.0), 2: (1.0, 1.0), 3: (1.0, -1.0)}
    goals = {1: (1.0, 0.0), 2: (0.5, -0.2), 3: (0.5, 0.2)}
    sol = joint.solve({i: make_input(starts[i], goals[i]) for i in starts})
    assert sol.ok, sol.status
    for a, b in itertools.combinations(starts, 2):
        d = np.linalg.norm(sol.by_agent[a].X[1:, :2] - sol.by_agent[b].X[1:, :2], axis=1)
        assert d.min() >= D_SAFE - 1e-4, (a, b, d.min())


def test_pair_gamma_is_the_tunnel_ramp() -> None:
    p = CbfParams()
    assert np.allclose(pair_gamma(1.0, N, 0.1, p), p.gamma_inf_avoid)  # clear: hold γ∞
    g = pair_gamma(-0.05, N, 0.1, p)  # inside: recover from h − 0.1 to γ∞ in 2 s
    assert g[0] < -0.05 and g[-1] == pytest.approx(p.gamma_inf_avoid)
    assert np.all(np.diff(g) >= 0)


def test_member_tunnels_leave_out_the_joint_robots() -> None:
    member = JointMember(
        agent_id=1,
        dynamics=SingleIntegrator(u_max=(0.5, 0.5)),
        tasks=TaskSets((), ()),
        arena_inner=(0.0, 0.0, 5.0, 5.0),
        nmpc=CONFIG,
        joint=frozenset({"agent2"}),
        ask=lambda _i, _inp: pytest.fail("not asked here"),
    )
    times = 0.1 * np.arange(1, N + 1)
    joint_path = PredictedPath.stationary("agent2", 0.0, (1.0, 1.0))
    other = PredictedPath.stationary("agent9", 0.0, (0.8, 0.8))  # within reach
    slots = member._tunnel_slots(np.zeros(2), 0.0, times, [joint_path, other])
    assert len(slots) == 2  # the two of eq. 24 for the robot outside the joint problem only
    assert np.allclose(slots[0][0], (0.8, 0.8))
