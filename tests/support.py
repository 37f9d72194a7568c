"""Helpers shared by the tests that start real stlfleet processes."""

from __future__ import annotations

import os
import queue
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pytest

REPO = Path(__file__).resolve().parents[1]


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class PythonChild:
    """A ``python -c CODE ARGS…`` child process whose merged stdout/stderr lines are read on a
    thread, so a test can wait for a line without blocking on the pipe."""

    def __init__(self, code: str, *args: str, name: str = "child") -> None:
        env = dict(os.environ, PYTHONPATH=str(REPO), PYTHONUNBUFFERED="1")
        self.name = name
        self.proc = subprocess.Popen(
            [sys.executable, "-c", code, *args],
            cwd=REPO,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        self.lines: list[str] = []
        self._queue: queue.Queue[str | None] = queue.Queue()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self._queue.put(line.rstrip("\n"))
        self._queue.put(None)

    def _take(self) -> None:
        while True:
            try:
                line = self._queue.get_nowait()
            except queue.Empty:
                return
            if line is not None:
                self.lines.append(line)

    def expect(self, text: str, timeout: float) -> str:
        """The first output line (read so far or within ``timeout`` s) containing ``text``."""
        self._take()
        for line in self.lines:
            if text in line:
                return line
        deadline = time.monotonic() + timeout
        while True:
            try:
                line = self._queue.get(timeout=max(deadline - time.monotonic(), 0.0))
            except queue.Empty:
                pytest.fail(f"{self.name} timed out before {text!r}; output: {self.lines}")
            if line is None:
                pytest.fail(f"{self.name} exited before {text!r}; output: {self.lines}")
            self.lines.append(line)
            if text in line:
                return line

    def output(self) -> str:
        self._take()
        return "\n".join(self.lines)

    def finish(self, timeout: float = 5.0) -> int:
        """Wait for the process to end; its return code."""
        rc = self.proc.wait(timeout=timeout)
        self._reader.join(timeout=5.0)
        self._take()
        return rc

    def close(self) -> None:
        """Kill the process if it still runs and release its pipe."""
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(timeout=10)
        self._reader.join(timeout=5)
        self._take()
        assert self.proc.stdout is not None
        self.proc.stdout.close()


def run_scenario(path: Path, mode: str, out: Path) -> Path:
    """Run the scenario at ``path`` into ``out``: in one process (``mode`` "simulate") or as the
    fleet of processes over Zenoh (``"run"``, which may exit 1 for a missed task — the tests
    judge that from the artefacts — but never crash)."""
    if mode == "simulate":
        from stlfleet.planner.scenario import load_scenario
        from stlfleet.sim.inprocess import simulate

        simulate(load_scenario(path), out)
        return out
    return FleetRun(path, out).wait()


class FleetRun:
    """``stlfleet run PATH --out OUT -q`` (lockstep), started at once in the background;
    :meth:`wait` returns ``out`` once it ended, checked as :func:`run_scenario` checks it.

    A lockstep fleet waits for every agent's command each step, so it computes the same run
    however loaded the machine is: a module may start it ahead and compute the in-process run of
    the same scenario meanwhile (the fleet's processes use about 1.35 of two cores)."""

    def __init__(self, path: Path, out: Path, timeout: float = 1200.0) -> None:
        self.out = out
        self.deadline = time.monotonic() + timeout
        self._err = open(out.parent / f"{out.name}.stderr.txt", "w+", encoding="utf-8")  # noqa: SIM115
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "stlfleet", "run", str(path), "--out", str(out), "-q"],
            cwd=REPO,
            stdout=subprocess.DEVNULL,
            stderr=self._err,
            text=True,
        )

    def wait(self) -> Path:
        try:
            rc = self.proc.wait(timeout=max(self.deadline - time.monotonic(), 0.0))
            self._err.seek(0)
            err = self._err.read()
        finally:
            self.close()
        assert rc in (0, 1), err[-3000:]
        assert (self.out / "logs" / "agent1.log").exists()
        return self.out

    def close(self) -> None:
        """Kill the run if it still goes on (a module that did not wait for it)."""
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=30)
        self._err.close()


def selected(session: pytest.Session, module: str, param: object) -> bool:
    """Whether a test of ``module`` (a file name) selected in ``session`` uses its ``run``
    fixture at ``param``."""
    return any(
        item.path.name == module
        and getattr(item, "callspec", None) is not None
        and item.callspec.params.get("run") == param
        for item in session.items
    )


class FleetQueue:
    """Fleet runs for other modules, one at a time in the background, while a long in-process
    run computes (the centralized one): :meth:`start` queues them, :meth:`join` waits until
    the last has ended (so none outlives the module that started them), and a module's
    :class:`ModuleRuns` :meth:`take` s its finished run instead of starting one."""

    def __init__(self, factory: pytest.TempPathFactory) -> None:
        self.factory = factory
        self.runs: dict[str, FleetRun] = {}
        self.queued: set[str] = set()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    def start(self, paths: Sequence[Path]) -> None:
        todo = [p for p in paths if str(p) not in self.queued]
        self.queued.update(str(p) for p in todo)
        self._thread = threading.Thread(target=self._work, args=(todo,), daemon=True)
        self._thread.start()

    def _work(self, paths: list[Path]) -> None:
        for path in paths:
            if self._stop.is_set():
                return
            fleet = FleetRun(path, self.factory.mktemp(f"{path.stem}-run"))
            self.runs[str(path)] = fleet
            while fleet.proc.poll() is None and not self._stop.wait(0.2):
                pass

    def join(self) -> None:
        if self._thread is not None:
            self._thread.join()

    def take(self, path: Path) -> FleetRun | None:
        """The queued run of ``path`` (ended once the module that queued it ended), or None."""
        if str(path) not in self.queued:
            return None
        self.join()
        return self.runs.pop(str(path), None)

    def close(self) -> None:
        """Kill what still runs and forget the queue (the modules then run their own)."""
        self._stop.set()
        self.join()
        for fleet in self.runs.values():
            fleet.close()
        self.runs.clear()
        self.queued.clear()


class ModuleRuns:
    """The runs of a module's ``run`` fixture (params: scenario name and mode), each computed
    once. The in-process run ("simulate") of a scenario starts that scenario's fleet run
    ("run") in the background first, when a selected test of the module needs it and no
    :class:`FleetQueue` has it, so the two overlap; the fleet run is then only waited for."""

    def __init__(
        self,
        request: pytest.FixtureRequest,
        factory: pytest.TempPathFactory,
        ahead: FleetQueue | None = None,
    ) -> None:
        self.request, self.factory, self.ahead = request, factory, ahead
        self.fleets: dict[str, FleetRun] = {}

    def get(self, name: str, path: Path, mode: str, param: object) -> Path:
        """The artefacts of ``path`` run in ``mode``; ``param`` is the ``run`` fixture's
        param of the fleet run of this scenario."""
        queued = self.ahead is not None and str(path) in self.ahead.queued
        if mode == "simulate":
            module = self.request.path.name
            if (
                not queued
                and name not in self.fleets
                and selected(self.request.session, module, param)
            ):
                self.fleets[name] = FleetRun(path, self.factory.mktemp(f"{name}-run"))
            return run_scenario(path, "simulate", self.factory.mktemp(f"{name}-simulate"))
        fleet = self.fleets.pop(name, None)
        if fleet is None and self.ahead is not None:
            fleet = self.ahead.take(path)
        if fleet is None:
            fleet = FleetRun(path, self.factory.mktemp(f"{name}-run"))
        return fleet.wait()

    def close(self) -> None:
        for fleet in self.fleets.values():
            fleet.close()


def read_paths(out: Path) -> dict[str, Any]:
    """``trajectories.csv`` of a run as body → (n, 3) array of t, x, y."""
    import csv
    from collections import defaultdict

    import numpy as np

    rows: dict[str, list[tuple[float, float, float]]] = defaultdict(list)
    with open(out / "trajectories.csv", newline="") as f:
        for r in csv.DictReader(f):
            rows[r["body"]].append((float(r["t"]), float(r["x"]), float(r["y"])))
    return {body: np.asarray(v) for body, v in rows.items()}


def tasks_met_from_trajectories(out: Path, agents: Sequence[Any]) -> list[tuple[int, str, float]]:
    """Every task of ``tasks.json`` re-scored on ``trajectories.csv`` (never the agents' own
    flags): the (agent, label, robustness) of those missed."""
    import json

    from stlfleet.planner.evaluation import task_from_record
    from stlfleet.planner.stl import Trace

    paths = read_paths(out)
    times = paths[agents[0].body][:, 0]
    bodies = {b: p[:, 1:] for b, p in paths.items()}
    tasks = json.loads((out / "tasks.json").read_text())["agents"]
    missed = []
    for a in agents:
        trace = Trace(times, bodies[a.body], bodies)
        for rec in tasks[str(a.id)]:
            rho = task_from_record(rec).robustness(trace)
            if rho < 0.0:
                missed.append((a.id, f"{rec['label']} {rec['window']}", rho))
    return missed
