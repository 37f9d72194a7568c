"""``stlfleet.runtime``: signals turn into a clean stop, also when several arrive at once."""

from __future__ import annotations

import subprocess
import sys
import textwrap

CHILD = textwrap.dedent(
    """
    import logging, os, signal, threading
    from stlfleet.runtime import stop_on_signals

    logging.basicConfig(level=logging.INFO)

    stop = threading.Event()
    with stop_on_signals(stop, name="child"):
        # the main thread inside the lock that Event.set takes, as when a signal interrupts
        # another signal's handler there: the handlers must not take it again
        with stop._cond:
            for sig in (signal.SIGTERM, signal.SIGHUP, signal.SIGTERM):
                os.kill(os.getpid(), sig)
        print("stopped" if stop.wait(5.0) else "not stopped", flush=True)
    """
)


def test_signals_that_arrive_inside_the_events_lock_still_stop_the_process() -> None:
    r = subprocess.run([sys.executable, "-c", CHILD], capture_output=True, text=True, timeout=20)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.strip() == "stopped"
    assert r.stderr.count("SIGTERM received, stopping") == 1  # logged once, however many came
    assert "SIGHUP" not in r.stderr
