"""A delaying TCP relay: what ``tc netem delay`` would do to one link, where the kernel has no
netem. Accepts on ``listen`` and forwards every connection to ``target``, holding each chunk
read, in each direction, for a one-way delay of ``delay`` ± ``jitter`` s (uniform) before
writing it on. A chunk never leaves before the one read ahead of it (a TCP stream keeps its
byte order): jitter spreads the gaps between chunks, it does not reorder them.

``delay`` and ``jitter`` may be changed while it runs (:meth:`Relay.set_delay`, from any
thread); they apply to chunks read from then on. Run it in its own thread with
:meth:`Relay.start` / :meth:`Relay.stop`, or from the command line:
``python -m tests.faults.relay LISTEN_IP:PORT TARGET_IP:PORT --delay-ms 150 --jitter-ms 50``.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import random
import threading
import time
from dataclasses import dataclass, field

CHUNK = 65536


@dataclass
class Relay:
    """One listening socket, ``listen`` = (ip, port) (port 0: a free one, see :attr:`port`),
    forwarding to ``target``; counts connections and bytes."""

    listen: tuple[str, int]
    target: tuple[str, int]
    delay: float = 0.0
    jitter: float = 0.0
    seed: int = 0
    port: int = 0
    connections: int = 0
    forwarded: int = 0
    _rng: random.Random = field(init=False, repr=False)
    _loop: asyncio.AbstractEventLoop | None = field(default=None, init=False, repr=False)
    _thread: threading.Thread | None = field(default=None, init=False, repr=False)
    _server: asyncio.Server | None = field(default=None, init=False, repr=False)
    _main: asyncio.Task[None] | None = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        self._rng = random.Random(self.seed)
        self.set_delay(self.delay, self.jitter)

    def set_delay(self, delay: float, jitter: float = 0.0) -> None:
        """One-way delay and jitter (s) of chunks read from now on; jitter ≤ delay."""
        if not 0.0 <= jitter <= delay:
            raise ValueError(f"need 0 <= jitter <= delay, got delay={delay}, jitter={jitter}")
        self.delay, self.jitter = float(delay), float(jitter)

    def hold(self) -> float:
        """The delay of one chunk: uniform in [delay − jitter, delay + jitter]."""
        return self.delay + self._rng.uniform(-self.jitter, self.jitter)

    # -- the asyncio side --------------------------------------------------------------------
    async def serve(self) -> None:
        self._server = await asyncio.start_server(self._accept, *self.listen)
        self.port = self._server.sockets[0].getsockname()[1]
        async with self._server:
            await self._server.serve_forever()

    async def _accept(self, r_in: asyncio.StreamReader, w_in: asyncio.StreamWriter) -> None:
        try:
            r_out, w_out = await asyncio.open_connection(*self.target)
        except OSError:
            w_in.close()
            return
        self.connections += 1
        await asyncio.gather(self._pump(r_in, w_out), self._pump(r_out, w_in))

    async def _pump(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        """Read chunks as they come, write each at its release time, in the order read."""
        queue: asyncio.Queue[tuple[float, bytes]] = asyncio.Queue()

        async def send() -> None:
            while True:
                release, data = await queue.get()
                if not data:
                    break
                await asyncio.sleep(max(0.0, release - time.monotonic()))
                self.forwarded += len(data)
                writer.write(data)
                await writer.drain()

        sender = asyncio.ensure_future(send())
        last = 0.0
        try:
            with contextlib.suppress(ConnectionError, OSError):
                while data := await reader.read(CHUNK):
                    last = max(last, time.monotonic() + self.hold())  # never before the one ahead
                    queue.put_nowait((last, data))
            queue.put_nowait((0.0, b""))
            with contextlib.suppress(ConnectionError, OSError):
                await sender
        finally:
            sender.cancel()
            writer.close()

    # -- a thread of its own -----------------------------------------------------------------
    def start(self, timeout: float = 5.0) -> Relay:
        """Serve in a daemon thread; returns once listening (:attr:`port` set)."""
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._thread_main)
        self._thread.daemon = True
        self._thread.start()
        end = time.monotonic() + timeout
        while self.port == 0:
            if time.monotonic() > end or not self._thread.is_alive():
                raise RuntimeError(f"relay on {self.listen} did not start")
            time.sleep(0.01)
        return self

    def _thread_main(self) -> None:
        assert self._loop is not None
        try:
            self._loop.run_until_complete(self._run())
        finally:
            self._loop.close()

    async def _run(self) -> None:
        self._main = asyncio.current_task()
        with contextlib.suppress(asyncio.CancelledError):
            await self.serve()
        rest = [t for t in asyncio.all_tasks() if t is not self._main]
        for task in rest:  # the connections' pumps
            task.cancel()
        await asyncio.gather(*rest, return_exceptions=True)

    def stop(self) -> None:
        """Close the listener and every connection; returns when the thread has ended."""
        if self._loop is not None and self._main is not None:
            self._loop.call_soon_threadsafe(self._main.cancel)
        if self._thread is not None:
            self._thread.join(timeout=5.0)


def _addr(text: str) -> tuple[str, int]:
    host, port = text.rsplit(":", 1)
    return host, int(port)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("listen", type=_addr)
    ap.add_argument("target", type=_addr)
    ap.add_argument("--delay-ms", type=float, default=0.0)
    ap.add_argument("--jitter-ms", type=float, default=0.0)
    a = ap.parse_args()
    relay = Relay(a.listen, a.target, a.delay_ms / 1000, a.jitter_ms / 1000)
    asyncio.run(relay.serve())


if __name__ == "__main__":
    main()
