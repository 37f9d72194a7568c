"""``stlfleet run --console``: a live mission with the person's console in the foreground.

The fleet runs as in ``stlfleet run`` (``launcher.run``) on a thread of this process, while the
interactive console (``human_console.repl``) holds the terminal and joins the fleet through the
launcher's endpoint. The progress and every log line of the launcher go to ``OUT/logs/run.log``
instead of the terminal, so nothing writes across the prompt; the final table is printed once
the console has closed. Quitting the console ends the mission (every process is stopped as on
Ctrl-C); the mission ending closes the console.
"""

from __future__ import annotations

import io
import logging
import math
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from stlfleet.launcher.run import JoinInfo, run_fleet
from stlfleet.planner.scenario import Scenario
from stlfleet.protocol.transport import TransportOptions

__all__ = ["PROGRESS_EVERY", "log_to_file", "run_with_console"]

log = logging.getLogger("stlfleet.run")

PROGRESS_EVERY = 10.0
"""s of mission time between progress lines in the log."""


@contextmanager
def log_to_file(path: Path) -> Iterator[None]:
    """Send every log record to ``path`` (not the terminal) while inside."""
    path.parent.mkdir(parents=True, exist_ok=True)
    root = logging.getLogger()
    saved = root.handlers[:]
    handler = logging.FileHandler(path)
    handler.setFormatter(logging.Formatter("%(asctime)s %(name)s %(levelname)s %(message)s"))
    root.handlers = [handler]
    try:
        yield
    finally:
        root.handlers = saved
        handler.close()


def _progress_logger(dt: float) -> Callable[[int, int], None]:
    every = max(1, round(PROGRESS_EVERY / dt))
    last = [-every]

    def progress(k: int, n: int) -> None:
        if k - last[0] >= every:
            last[0] = k
            log.info("progress: step %d of %d (t=%.1f s)", k, n, k * dt)

    return progress


def _log_summary(summary: dict[str, Any]) -> None:
    """The final table of the run as text in the log."""
    from rich.console import Console

    from stlfleet.runlog.summary import RunSummary
    from stlfleet.runlog.table import summary_table

    run = RunSummary.from_json(summary, "summary")
    buf = io.StringIO()
    verdict = "PASS" if run.passed else "FAIL"
    Console(file=buf, width=160, color_system=None).print(
        summary_table(run).rich(f"{run.scenario} — {verdict}")
    )
    log.info("run over: %s\n%s", verdict, buf.getvalue().rstrip())


def run_with_console(
    scenario_path: Path,
    scenario: Scenario,
    out: Path,
    *,
    on_ready: Callable[[JoinInfo], None] | None = None,
    history_path: Path | None = None,
    settle: float = 60.0,
    **run_kwargs: Any,
) -> dict[str, Any]:
    """Run the fleet (``launcher.run.run_fleet`` with ``run_kwargs``) and the interactive
    console in the foreground until one of them ends; the run's summary. ``on_ready`` gets the
    join information before the console opens; the console waits up to ``settle`` s for the
    fleet to come up."""
    from stlfleet.human_console.repl import console_main

    fleet_stop = run_kwargs.pop("stop", None) or threading.Event()
    console_stop = threading.Event()
    joined: list[JoinInfo] = []
    ready = threading.Event()
    result: dict[str, Any] = {}

    def joinable(info: JoinInfo) -> None:
        joined.append(info)
        ready.set()

    def fleet() -> None:
        try:
            result["summary"] = run_fleet(
                scenario_path,
                scenario,
                out,
                stop=fleet_stop,
                on_ready=joinable,
                progress=_progress_logger(scenario.nmpc.dt),
                **run_kwargs,
            )
            _log_summary(result["summary"])
        except BaseException as exc:  # handed to the main thread below
            log.exception("the run failed")
            result["error"] = exc
        finally:
            ready.set()
            console_stop.set()

    with log_to_file(out / "logs" / "run.log"):
        worker = threading.Thread(target=fleet, name="fleet", daemon=True)
        worker.start()
        ready.wait()
        try:
            if joined:
                info = joined[0]
                if on_ready is not None:
                    on_ready(info)
                console_main(
                    scenario,
                    fleet=info.fleet,
                    transport=_console_transport(info),
                    stop=console_stop,
                    history_path=history_path,
                    mission_end=math.inf if info.mission_end is None else info.mission_end,
                    settle=settle,
                )
        finally:
            fleet_stop.set()
            worker.join()
    if "error" in result:
        raise result["error"]
    return result["summary"]


def _console_transport(info: JoinInfo) -> TransportOptions:
    """The foreground console's link to the launcher, as role ``console`` when secure."""
    profile = None
    if info.secure is not None:
        from stlfleet.protocol.security import SecureProfile

        profile = SecureProfile.load(info.secure, "console", info.fleet)
    return TransportOptions(connect=(info.endpoint,), multicast_scouting=False, secure=profile)
