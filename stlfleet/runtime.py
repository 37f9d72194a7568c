"""Process plumbing shared by every stlfleet process (agent, sim, gateway, console, viewer, run).

:func:`stop_on_signals` is the one way a process turns SIGINT/SIGTERM (and SIGHUP, as a closed
terminal or ``systemctl`` sends it) into a clean stop: inside the ``with`` block each signal sets a
:class:`threading.Event` that the process's loop watches (from a watcher thread, a moment after
the signal: a handler that took a lock could deadlock), so the loop ends at its next check,
commands its robots to zero and writes its artefacts, instead of dying wherever the signal hit.

:func:`stop_with_parent` covers the one signal no handler sees: a process that ``stlfleet run``
started asks the kernel for SIGTERM when the launcher dies, so a SIGKILLed launcher leaves no
process behind; each then stops through :func:`stop_on_signals` as on any SIGTERM.
"""

from __future__ import annotations

import contextlib
import ctypes
import logging
import os
import queue
import signal
import sys
import threading
from collections.abc import Iterable, Iterator, Mapping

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
    # A handler runs in the main thread between two of its bytecodes: possibly inside a lock
    # that logging or Event.set holds, when a second signal arrives while the first is handled
    # (a launcher's death brings more than one). Taking that lock again there deadlocks, so the
    # handler only puts the signal in a SimpleQueue (reentrant by design), and a watcher thread
    # logs it and sets ``stop``.
    arrived: queue.SimpleQueue[int | None] = queue.SimpleQueue()

    def watch() -> None:
        while (signum := arrived.get()) is not None:
            if not stop.is_set():
                log.info("%s: %s received, stopping", name, signal.Signals(signum).name)
            stop.set()

    def handler(signum: int, _frame: object) -> None:
        arrived.put(signum)

    watcher = threading.Thread(target=watch, name=f"{name}-signals", daemon=True)
    watcher.start()
    previous = {s: signal.signal(s, handler) for s in signals}
    try:
        yield stop
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        arrived.put(None)
        watcher.join(timeout=5.0)


PARENT_ENV = "STLFLEET_PARENT_PID"
"""Set by ``stlfleet run`` for the processes it starts: the launcher's pid."""

_PR_SET_PDEATHSIG = 1  # linux/prctl.h


def stop_with_parent(environ: Mapping[str, str] = os.environ) -> bool:
    """In a process started by the launcher (``PARENT_ENV`` set): have SIGTERM delivered when the
    launcher dies (Linux ``prctl(PR_SET_PDEATHSIG)``), and stop at once if it is already gone.
    True when the request is in place; elsewhere a no-op that returns False."""
    parent = environ.get(PARENT_ENV)
    if not parent or not sys.platform.startswith("linux"):
        return False
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0) != 0:
        log.warning("cannot ask to stop with the launcher: errno %d", ctypes.get_errno())
        return False
    if str(os.getppid()) != parent:  # the launcher died before the request was in place
        os.kill(os.getpid(), signal.SIGTERM)
    return True
