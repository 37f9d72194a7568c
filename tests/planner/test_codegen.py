"""Generated C for the P3 solvers (planner.codegen, ``NmpcConfig.codegen``): compiled once per
problem into a cache directory (a temp dir here), the interpreted solver used while it builds,
when it fails to build and when there is no compiler."""

from __future__ import annotations

import dataclasses
import os

import numpy as np
import pytest

from stlfleet.planner import codegen
from stlfleet.planner.codegen import CodegenCache
from stlfleet.planner.dynamics import SingleIntegrator
from stlfleet.planner.nmpc import NmpcConfig, NmpcSolver
from tests.planner.test_nmpc import GOAL, POLE, N, assert_finite, make_input

needs_cc = pytest.mark.skipif(codegen.default_compiler() is None, reason="no C compiler")


def config(tmp_path, **kw) -> NmpcConfig:
    return NmpcConfig(horizon=N, n_hard=2, n_soft=2, codegen=True, codegen_dir=str(tmp_path), **kw)


def fast(s: NmpcSolver) -> NmpcSolver:
    """Compile at -O0 in the calling thread: the tests check the plumbing, not the speed."""
    assert s.codegen is not None
    s.codegen = dataclasses.replace(s.codegen, flags=("-O0",), background=False)
    return s


def test_default_cache_dir_follows_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("STLFLEET_CACHE", str(tmp_path / "c"))
    assert codegen.default_cache_dir() == tmp_path / "c"
    monkeypatch.delenv("STLFLEET_CACHE")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert codegen.default_cache_dir() == tmp_path / "stlfleet"


def test_key_names_source_compiler_and_flags(tmp_path):
    a = CodegenCache(tmp_path, compiler="gcc", flags=("-O3",))
    assert a.key("x") == a.key("x")
    assert a.key("x") != a.key("y")
    assert a.key("x") != dataclasses.replace(a, flags=("-O2",)).key("x")
    assert a.key("x") != dataclasses.replace(a, compiler="clang").key("x")


@needs_cc
@pytest.mark.parametrize("rti", [False, True])
def test_compiled_solver_gives_the_interpreted_solution(tmp_path, rti):
    inp = make_input([0.0, 0.0], hard=[POLE], soft=[GOAL])
    plain = NmpcSolver(SingleIntegrator(), NmpcConfig(horizon=N, n_hard=2, n_soft=2, rti=rti))
    ref = plain.solve(inp)
    s = fast(NmpcSolver(SingleIntegrator(), config(tmp_path, rti=rti)))
    s.solve(inp)
    assert s.wait_compiled()
    assert all(v.compiled for v in s._variants.values())
    s.reset()
    sol = s.solve(inp)
    assert sol.ok and ref.ok
    assert np.abs(sol.X - ref.X).max() < 1e-8
    assert list(tmp_path.glob("*.so"))


@needs_cc
def test_a_cached_library_is_not_compiled_again(tmp_path, monkeypatch):
    inp = make_input([0.0, 0.0], soft=[GOAL])
    # one problem shape of the NLP alone (RTI would add its own library per shape)
    fast(NmpcSolver(SingleIntegrator(), config(tmp_path, rti=False))).solve(inp)
    libs = sorted(tmp_path.glob("*.so"))
    assert len(libs) == 1
    compiled = []
    monkeypatch.setattr(CodegenCache, "_compile", lambda self, *a: compiled.append(a))
    s = fast(NmpcSolver(SingleIntegrator(), config(tmp_path, rti=False)))
    s.solve(inp)  # first use of the shape: the library is already there
    assert compiled == []
    assert s.wait_compiled()
    assert all(v.compiled for v in s._variants.values())


@needs_cc
def test_interpreted_solver_runs_while_the_library_builds(tmp_path):
    s = NmpcSolver(SingleIntegrator(), config(tmp_path))  # background compile
    assert s.codegen is not None and s.codegen.background
    s.codegen = dataclasses.replace(s.codegen, flags=("-O0",))
    sol = s.solve(make_input([0.0, 0.0], soft=[GOAL]))
    assert sol.ok
    # the compile takes seconds; the first solve did not wait for it
    assert not any(v.compiled for v in s._variants.values())
    assert s.wait_compiled(timeout=120)
    assert s.solve(make_input([0.0, 0.0], soft=[GOAL])).ok


def test_no_compiler_keeps_the_interpreted_solver(tmp_path, monkeypatch):
    monkeypatch.setenv("PATH", str(tmp_path))
    monkeypatch.delenv("CC", raising=False)
    s = NmpcSolver(SingleIntegrator(), config(tmp_path))
    assert s.codegen is not None and s.codegen.compiler is None
    sol = s.solve(make_input([0.0, 0.0], hard=[POLE], soft=[GOAL]))
    assert sol.ok
    assert_finite(sol)
    assert s.wait_compiled()
    assert not any(v.compiled for v in s._variants.values())


def test_a_failed_compile_keeps_the_interpreted_solver(tmp_path):
    s = NmpcSolver(SingleIntegrator(), config(tmp_path))
    s.codegen = dataclasses.replace(s.codegen, compiler="/bin/false", background=False)
    sol = s.solve(make_input([0.0, 0.0], soft=[GOAL]))
    assert sol.ok
    s.wait_compiled()
    assert not any(v.compiled for v in s._variants.values())
    assert not list(tmp_path.glob("*.so"))
    assert s.solve(make_input([0.0, 0.0], soft=[GOAL])).ok


def plain_solver():
    return NmpcSolver(SingleIntegrator(), NmpcConfig(horizon=N, n_hard=2, n_soft=2)).variant(2, 2)


def test_a_library_another_process_compiles_is_waited_for(tmp_path):
    var = plain_solver()
    cache = CodegenCache(tmp_path, compiler="/bin/false", background=False)
    name = cache.request(var.solver, "p3").path  # fails to build: nothing in the cache
    name.with_suffix(".lock").write_text(str(os.getpid()))  # a live process holds the lock
    pending = CodegenCache(tmp_path, compiler="/bin/false").request(var.solver, "p3")
    assert pending is not None and pending.elsewhere
    assert pending.library() is None  # not there yet
    name.write_bytes(b"")  # the other process renames its library into place
    assert pending.library() == name


def test_a_lock_of_a_dead_process_is_taken_over(tmp_path):
    var = plain_solver()
    cache = CodegenCache(tmp_path, compiler="/bin/false", background=False)
    name = cache.request(var.solver, "p3").path
    name.with_suffix(".lock").write_text("999999999")  # no such process
    pending = CodegenCache(tmp_path, compiler="/bin/false", background=False).request(
        var.solver, "p3"
    )
    assert pending is not None and not pending.elsewhere
    assert pending.failed  # it compiled (with /bin/false) instead of waiting
    assert not name.with_suffix(".lock").exists()
