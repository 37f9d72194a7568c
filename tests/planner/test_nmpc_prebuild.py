"""Building P3 instances ahead of need: ``NmpcSolver.prepare`` builds the full slot capacity,
``defer_builds`` makes a capacity not built yet solve padded in a built larger instance (the same
problem: padded slots are INACTIVE) while the exact one is built off the step, and the exact one
is used once built. Without deferral every step uses its exact capacity, built on first use.

Short horizon (N = 10) and a small capacity (4 hard, 2 soft slots): each build takes tens of ms.
The NLP tolerance is 1e-6 so that padded and exact instances, stopping at different iterates
within it, agree to 1e-4 (at the shipped 1e-4 they differ by up to 1e-3 when their iteration
counts differ).
"""

from __future__ import annotations

import threading
from dataclasses import replace

import numpy as np
import pytest

from stlfleet.planner.dynamics import Unicycle
from stlfleet.planner.nmpc import NmpcConfig, NmpcInput, NmpcSolver, Slots

from .test_nmpc import GOAL, POLE, make_input

# padded and exact instances agree to the solvers' tolerances: tight ones (the NLP's and the
# QP's) so that the comparisons below can be at 1e-4
CONFIG = NmpcConfig(horizon=10, n_hard=4, n_soft=2, tol=1e-6, hpipm_res_m=1e-8)
ALL = {(name, 4, 2) for name in ("rti", "fatrop", "ipopt")}
FULL = [(CONFIG.n_hard, CONFIG.n_soft)]  # only the full capacity: every smaller input padded


def needs_2_2(x) -> NmpcInput:
    """One pole (hard) and one goal (soft): capacity (2, 2), a smaller one than (4, 2)."""
    return make_input(x, hard=[POLE], soft=[GOAL])


def closed_loop(s: NmpcSolver, steps: int, between=None) -> list:
    x, out = np.zeros(3), []
    for k in range(steps):
        sol = s.solve(needs_2_2(x))
        assert sol.ok, sol.status
        out.append(sol)
        x = sol.X[1]
        if between is not None:
            between(k)
    return out


@pytest.fixture(scope="module")
def exact_run() -> list:
    s = NmpcSolver(Unicycle(), CONFIG)
    run = closed_loop(s, 4)
    assert {sol.capacity for sol in run} == {(2, 2)}
    return run


def spy_builds(s: NmpcSolver, monkeypatch) -> list[tuple[str, int, int, bool]]:
    """Record every build: (solver, n_hard, n_soft, whether it ran inside ``solve``)."""
    seen: list[tuple[str, int, int, bool]] = []
    solving = threading.local()
    real_build, real_solve = s._build, s.solve

    def build(n_hard: int, n_soft: int, name: str):
        seen.append((name, n_hard, n_soft, getattr(solving, "on", False)))
        return real_build(n_hard, n_soft, name)

    def solve(inp):
        solving.on = True
        try:
            return real_solve(inp)
        finally:
            solving.on = False

    monkeypatch.setattr(s, "_build", build)
    monkeypatch.setattr(s, "solve", solve)
    return seen


def test_prepare_builds_the_full_capacity_for_every_solver_of_the_chain():
    s = NmpcSolver(Unicycle(), CONFIG)
    assert s.chain() == ("rti", "fatrop", "ipopt")
    assert s.ladder() == (0, 2)
    assert s.prepare() == 5  # and RTI at every smaller hard capacity, with the full soft room
    assert set(s._variants) == ALL | {("rti", 0, 2), ("rti", 2, 2)}
    assert s.prepare() == 0  # already built
    with pytest.raises(ValueError, match="exceeds the configured"):
        s.prepare([(8, 2)])


def test_expressions_are_formulated_once_per_capacity(monkeypatch):
    s = NmpcSolver(Unicycle(), CONFIG)
    sizes: list[tuple[int, int]] = []
    real = s._formulate
    monkeypatch.setattr(s, "_formulate", lambda *size: sizes.append(size) or real(*size))
    assert s.prepare([(4, 2), (2, 0)]) == 6
    assert sizes == [(4, 2), (2, 0)]  # rti, fatrop and ipopt share one formulation


def test_unbuilt_capacity_is_solved_padded_with_the_exact_solution(exact_run, monkeypatch):
    s = NmpcSolver(Unicycle(), CONFIG)
    s.prepare(FULL)
    s.defer_builds()
    builds = spy_builds(s, monkeypatch)
    run = closed_loop(s, 4)
    assert builds == []  # nothing was built, inside solve or elsewhere
    assert s.builds_in_solve == 0
    assert {sol.capacity for sol in run} == {(4, 2)}  # the prepared instance, padded
    assert s.padded_solves >= 4
    assert s.pending_builds[0] == ("rti", 2, 2)  # the exact one is queued, RTI's first
    for padded, exact in zip(run, exact_run, strict=True):
        np.testing.assert_allclose(padded.U, exact.U, atol=1e-4)
        np.testing.assert_allclose(padded.X, exact.X, atol=1e-4)


# the swap-in of an exact instance, with the NLP solver as the chain's head (with RTI on, the
# refining solver's own size is queued the same way)
NLP_HEAD = replace(CONFIG, rti=False)


@pytest.fixture(scope="module")
def exact_nlp_run() -> list:
    return closed_loop(NmpcSolver(Unicycle(), NLP_HEAD), 4)


def test_exact_instance_is_used_once_built_in_idle_time(exact_nlp_run, monkeypatch):
    s = NmpcSolver(Unicycle(), NLP_HEAD)
    s.prepare()
    s.defer_builds()
    builds = spy_builds(s, monkeypatch)

    def idle(k: int) -> None:  # after the second step, what a driver runs between steps
        if k == 1:
            queued = set(s.pending_builds)
            assert queued and s.build_pending(limit=5) == len(queued)

    run = closed_loop(s, 4, between=idle)
    assert builds and not any(inside for *_, inside in builds)
    assert ("fatrop", 2, 2, False) in builds
    assert s.pending_builds == ()
    assert [sol.capacity for sol in run] == [(4, 2), (4, 2), (2, 2), (2, 2)]
    # the multipliers of the padded solution, laid out for the exact rows, warm the swap-in
    for got, exact in zip(run, exact_nlp_run, strict=True):
        np.testing.assert_allclose(got.U, exact.U, atol=1e-4)


def test_deferred_builds_start_no_thread(exact_nlp_run, monkeypatch):
    """CasADi is not thread-safe (a build on a second thread while the first solves crashes the
    process): a deferred build waits in the queue for build_pending on the solving thread, and
    the instance it builds solves as the exact one does."""
    s = NmpcSolver(Unicycle(), NLP_HEAD)
    s.prepare()
    s.defer_builds()
    builds = spy_builds(s, monkeypatch)
    threads = threading.active_count()
    first = s.solve(needs_2_2(np.zeros(3)))
    assert first.capacity == (4, 2) and s.pending_builds
    assert threading.active_count() == threads
    assert s.build_pending(limit=5) >= 1 and s.pending_builds == ()
    second = s.solve(needs_2_2(first.X[1]))
    assert second.capacity == (2, 2)
    assert builds and not any(inside for *_, inside in builds)
    assert s.builds_in_solve == 0
    np.testing.assert_allclose(second.U, exact_nlp_run[1].U, atol=1e-4)


def test_with_rti_the_refining_solver_gets_its_exact_size_too(exact_run, monkeypatch):
    """RTI, the solver of every step, and the NLP solver that refines it (a few steps in a
    hundred, but padded into a fleet's capacity several times slower) are each built to the
    input's size off the step, and used once built; the plans are those of exact instances."""
    s = NmpcSolver(Unicycle(), CONFIG)
    s.prepare(FULL)
    s.defer_builds()
    builds = spy_builds(s, monkeypatch)
    run = closed_loop(s, 4, between=lambda k: s.build_pending(limit=5))
    assert {(name, h, n) for name, h, n, _ in builds} == {("rti", 2, 2), ("fatrop", 2, 2)}
    assert not any(inside for *_, inside in builds)  # none built inside a solve
    for got, exact in zip(run, exact_run, strict=True):
        np.testing.assert_allclose(got.U, exact.U, atol=1e-4)


def test_without_deferral_each_capacity_is_built_on_first_use(monkeypatch):
    s = NmpcSolver(Unicycle(), CONFIG)
    s.prepare(FULL)  # changes no result: the exact capacity is still built and used
    builds = spy_builds(s, monkeypatch)
    sol = s.solve(needs_2_2(np.zeros(3)))
    assert sol.capacity == (2, 2)
    assert ("rti", 2, 2, True) in builds
    assert s.builds_in_solve >= 1 and s.padded_solves == 0


def test_a_prepared_real_time_step_is_solved_in_its_own_rti_instance(monkeypatch):
    """Deferred (real time), the soft room is the full one ("auto"): ``prepare`` built the RTI
    instance of every hard capacity with it, so no step is padded and nothing is built."""
    s = NmpcSolver(Unicycle(), CONFIG)
    s.prepare()

    def step_input(x, k: int) -> NmpcInput:  # no soft slot at first, then the goal
        inp = make_input(x, hard=[POLE], soft=[GOAL])
        return inp if k else replace(inp, soft=Slots.empty(0, CONFIG.horizon))

    assert s.capacity(step_input(np.zeros(3), 0)) == (2, 0)  # fit, in lockstep
    s.defer_builds()
    assert s.capacity(step_input(np.zeros(3), 0)) == (2, 2)
    builds = spy_builds(s, monkeypatch)
    x, refined = np.zeros(3), 0
    for k in range(4):
        sol = s.solve(step_input(x, k))
        assert sol.ok, sol.status
        if sol.status == "rti":
            assert sol.capacity == (2, 2)
        else:  # refined by the NLP solver: padded into the prepared full capacity until
            # its own size is built (queued, off the step)
            assert "after rti" in sol.status and sol.capacity == (4, 2)
            refined += 1
        x = sol.X[1]
    assert refined < 4
    assert builds == [] and s.padded_solves == refined
    assert s.pending_builds == ((("fatrop", 2, 2),) if refined else ())


def test_deferred_but_unprepared_builds_what_it_needs():
    s = NmpcSolver(Unicycle(), CONFIG)
    s.defer_builds()
    sol = s.solve(needs_2_2(np.zeros(3)))
    assert sol.ok and sol.capacity == (2, 2)  # nothing had room: built in solve, counted
    assert s.builds_in_solve >= 1 and s.pending_builds == ()


def test_multipliers_move_between_capacities():
    s = NmpcSolver(Unicycle(), CONFIG)
    nz, n = s._nz, CONFIG.horizon

    def rows(m: int) -> int:
        return 2 * nz + (n - 1) * (nz + m) + m

    lam = np.arange(rows(2), dtype=float)  # (1 hard, soft): per stage m = 2
    big = s._resize_rows(lam, (1, 2), (4, 2))
    assert big.size == rows(5)
    stage = big[2 * nz : 2 * nz + nz + 5]
    assert stage[nz:].tolist() == [lam[3 * nz], 0.0, 0.0, 0.0, lam[3 * nz + 1]]
    np.testing.assert_array_equal(s._resize_rows(big, (4, 2), (1, 2)), lam)
    no_soft = s._resize_rows(lam, (1, 2), (2, 0))
    assert no_soft.size == rows(2) and no_soft[3 * nz + 1] == 0.0
    assert s._resize_rows(lam, (1, 2), (1, 2)) is lam


def test_a_build_that_fails_leaves_the_input_padded(monkeypatch):
    s = NmpcSolver(Unicycle(), CONFIG)
    s.prepare(FULL)
    s.defer_builds()
    real_build = s._build

    def build(n_hard: int, n_soft: int, name: str):
        if (n_hard, n_soft) == (2, 2):
            raise RuntimeError("no memory for it")
        return real_build(n_hard, n_soft, name)

    monkeypatch.setattr(s, "_build", build)
    closed_loop(s, 1)
    assert s.build_pending(limit=5) >= 1
    assert ("rti", 2, 2) in s.failed_builds
    run = closed_loop(s, 2)
    assert {sol.capacity for sol in run} == {(4, 2)}
    assert ("rti", 2, 2) not in s.pending_builds  # not queued again
