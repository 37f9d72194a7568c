"""Process plumbing shared by every stlfleet process (agent, sim, gateway, console, viewer, run).

:func:`stop_on_signals` is the one way a process turns SIGINT/SIGTERM (and SIGHUP, as a closed
terminal or ``systemctl`` sends it) into a clean stop: inside the ``with`` block each signal sets a
:class:`threading.Event` that the process's loop watches, so the loop ends at its next check,
commands its robots to zero and writes its artefacts, instead of dying wherever the signal hit.
"""

from __future__ import annotations

import contextlib
import logging
import signal
import threading
from collections.abc import Iterable, Iterator

log = logging.getLogger("stlfleet")

STOP_SIGNALS: tuple[signal.Signals, ...] = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


@contextlib.contextmanager
def stop_on_signals(
    stop: threading.Event,
    *,
    name: str = "stlfleet",
    signals: Iterable[signal.Signals] = STOP_SIGNALS,
) -> Iterator[threading.Event]:
    """Set ``stop`` when one of ``signals`` arrives while inside; the previous handlers come back
    on exit. Off the main thread (where Python cannot install handlers) it does nothing, so a
    process embedded in a test or another program is stopped through ``stop`` alone."""
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return

    def handler(signum: int, _frame: object) -> None:
        log.info("%s: %s received, stopping", name, signal.Signals(signum).name)
        stop.set()

    previous = {s: signal.signal(s, handler) for s in signals}
    try:
        yield stop
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
