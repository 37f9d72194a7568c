"""Qualisys QTM source of the stlfleet mocap gateway (qtm-rt 3.x, the QTM real-time protocol).

The source connects to QTM at HOST:PORT, reads the 6DOF body names from the ``6d`` parameters
XML (the data packets list bodies in that order), streams 6D frames and turns every body of
every frame into a :class:`~mocap_gateway.sources.MocapSample`: position in millimetres,
rotation as QTM's 9 floats (column-major), QTM's timestamp (µs) mapped onto mission time by a
:class:`~mocap_gateway.sources.SourceClock`. An untracked body (NaN) becomes a sample with
``valid=False``.

qtm-rt is asyncio: it runs on an event loop in a worker thread that hands samples to the
gateway's loop through a bounded :class:`~protocol.inbox.Inbox`. A lost connection, a refused
one or a stream that stays silent for ``stall_timeout`` seconds is logged and retried with
exponential backoff (``backoff_initial`` doubling up to ``backoff_max``), so a QTM restart is
survived.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import threading
import time
import xml.etree.ElementTree as ET
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import qtm_rt
from qtm_rt import QRTCommandException

from stlfleet.mocap_gateway.sources import (
    MissionClock,
    MocapSample,
    Source,
    SourceClock,
    SourceDrop,
    SourceItem,
    relay,
)
from stlfleet.protocol.inbox import Inbox

__all__ = ["QualisysSource", "parse_body_names", "samples_from_packet"]

log = logging.getLogger("mocap_gateway.qualisys")


def parse_body_names(xml: str | bytes) -> list[str]:
    """6DOF body names, in data-packet order, from QTM's ``GetParameters 6d`` XML.

    Raises ValueError if the XML cannot be parsed or has no ``The_6D`` section.
    """
    try:
        root = ET.fromstring(xml)
    except ET.ParseError as exc:
        raise ValueError(f"bad 6d parameters XML: {exc}") from exc
    section = root if root.tag == "The_6D" else root.find(".//The_6D")
    if section is None:
        raise ValueError("6d parameters XML has no The_6D section")
    return [(body.findtext("Name") or "").strip() for body in section.findall("Body")]


def samples_from_packet(
    packet: Any, names: Sequence[str], t: float, source: str = "qualisys"
) -> list[SourceItem]:
    """The samples of one qtm-rt ``QRTPacket`` (6D component), stamped with mission time ``t``.

    A body beyond the named ones becomes a ``unnamed_body`` drop; a packet without a 6D
    component a ``no_6d`` drop.
    """
    result = packet.get_6d()
    if result is None:
        return [SourceDrop("no_6d", source, f"frame {packet.framenumber} has no 6D component")]
    _info, bodies = result
    items: list[SourceItem] = []
    for index, (position, rotation) in enumerate(bodies):
        name = names[index] if index < len(names) else ""
        if not name:
            items.append(
                SourceDrop("unnamed_body", f"#{index}", f"6D body #{index} has no name in QTM")
            )
            continue
        pos = (float(position.x), float(position.y), float(position.z))
        rot = tuple(float(v) for v in rotation.matrix)
        tracked = all(math.isfinite(v) for v in pos) and all(math.isfinite(v) for v in rot)
        items.append(
            MocapSample(
                body=name,
                t=t,
                position=pos,
                rotation=rot,
                units="mm",
                valid=tracked,
                frame=int(packet.framenumber),
                source=source,
            )
        )
    return items


class QualisysSource(Source):
    """6D bodies streamed from Qualisys QTM (see the module doc).

    ``connections`` counts successful stream starts and ``disconnects`` lost or stalled
    streams, for tests and logs.
    """

    name = "qualisys"

    def __init__(
        self,
        host: str,
        port: int = 22223,
        *,
        version: str = "1.25",
        frequency: float | None = 100.0,
        mission_clock: Callable[[], float] | None = None,
        connect_timeout: float = 3.0,
        backoff_initial: float = 0.5,
        backoff_max: float = 10.0,
        stall_timeout: float = 3.0,
        maxsize: int = 10_000,
    ) -> None:
        if frequency is not None and not frequency > 0:
            raise ValueError(f"frequency must be > 0 Hz (or None: all frames), got {frequency!r}")
        if not 0 < port < 65536:
            raise ValueError(f"port must be in 1..65535, got {port!r}")
        self.host = host
        self.port = int(port)
        self.version = version
        self.frames = "allframes" if frequency is None else f"frequency:{frequency:g}"
        self.clock = SourceClock(mission_clock or MissionClock())
        self.connect_timeout = connect_timeout
        self.backoff_initial = backoff_initial
        self.backoff_max = backoff_max
        self.stall_timeout = stall_timeout
        self.maxsize = maxsize
        self.connections = 0
        self.disconnects = 0
        self.body_names: list[str] = []

    @property
    def address(self) -> str:
        return f"{self.host}:{self.port}"

    def samples(self, stop: threading.Event) -> Iterator[SourceItem | None]:
        box: Inbox[SourceItem] = Inbox(self.maxsize)
        runner = _Runner(self, box)
        thread = threading.Thread(target=runner.run, name="qtm-rt", daemon=True)
        thread.start()
        try:
            yield from relay(box, stop, "<qualisys>", lambda item: item)
        finally:
            runner.stop()
            thread.join(timeout=5.0)
            if thread.is_alive():
                log.warning("qtm-rt thread did not stop within 5 s")


class _Runner:
    """The asyncio side of :class:`QualisysSource`: connect, stream, reconnect."""

    def __init__(self, src: QualisysSource, box: Inbox[SourceItem]) -> None:
        self.src = src
        self.box = box
        self._stopping = False
        self._loop: asyncio.AbstractEventLoop | None = None
        self._wake: asyncio.Event | None = None
        self._lock = threading.Lock()

    def run(self) -> None:
        try:
            asyncio.run(self._main())
        except Exception:  # the source must not die silently: log, the gateway idles on
            log.exception("qtm-rt loop failed")

    def stop(self) -> None:
        with self._lock:
            self._stopping = True
            loop, wake = self._loop, self._wake
        if loop is not None and wake is not None:
            with contextlib.suppress(RuntimeError):  # the loop already closed
                loop.call_soon_threadsafe(wake.set)

    async def _sleep(self, seconds: float) -> None:
        assert self._wake is not None
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(self._wake.wait(), seconds)

    async def _main(self) -> None:
        with self._lock:
            self._loop = asyncio.get_running_loop()
            self._wake = asyncio.Event()
            if self._stopping:
                return
        src = self.src
        backoff = src.backoff_initial
        failures = 0
        outage_since = time.monotonic()
        while not self._stopping:
            streamed = await self._session()
            if self._stopping:
                break
            if streamed:  # a stream ended (logged by _session): start a fresh outage
                backoff = src.backoff_initial
                failures = 0
                outage_since = time.monotonic()
                log.info("reconnecting to QTM at %s in %.1f s", src.address, backoff)
            else:
                failures += 1
                if failures == 1:
                    log.warning(
                        "QTM at %s unavailable; retrying with backoff %.1f..%.1f s",
                        src.address,
                        backoff,
                        src.backoff_max,
                    )
                elif failures % 10 == 0:
                    log.info(
                        "QTM at %s still unavailable after %d attempts (%.0f s)",
                        src.address,
                        failures,
                        time.monotonic() - outage_since,
                    )
            await self._sleep(backoff)
            backoff = min(backoff * 2.0, src.backoff_max)

    async def _session(self) -> bool:
        """One connection: True if at least one frame arrived before it ended."""
        src = self.src
        loop = asyncio.get_running_loop()
        disconnected = asyncio.Event()
        conn = None
        try:
            conn = await asyncio.wait_for(
                qtm_rt.connect(
                    src.host,
                    port=src.port,
                    version=src.version,
                    on_disconnect=lambda _exc: disconnected.set(),
                    timeout=src.connect_timeout,
                ),
                src.connect_timeout,
            )
        except (TimeoutError, OSError) as exc:
            log.debug("connect to QTM at %s: %s", src.address, exc)
        if conn is None:
            return False
        frames = 0
        last_frame = loop.time()
        try:
            xml = await conn.get_parameters(["6d"])
            names = parse_body_names(xml)
            if names != src.body_names:
                log.info("QTM 6DOF bodies: %s", ", ".join(names) or "none")
            src.body_names = names
            src.clock.reset()

            def on_packet(packet: Any) -> None:
                nonlocal frames, last_frame
                frames += 1
                last_frame = loop.time()
                try:
                    t = src.clock(packet.timestamp / 1e6)
                    for item in samples_from_packet(packet, names, t, src.name):
                        self.box.put(item)
                except Exception as exc:  # never let a bad packet kill the transport
                    self.box.put(SourceDrop("bad_packet", "<qualisys>", f"{exc!r}"))

            await conn.stream_frames(frames=src.frames, components=["6d"], on_packet=on_packet)
            src.connections += 1
            log.info("streaming 6D from QTM at %s (%s)", src.address, src.frames)
            last_frame = max(last_frame, loop.time())
            while not self._stopping and not disconnected.is_set():
                await self._sleep(0.05)
                if loop.time() - last_frame > src.stall_timeout:
                    log.warning(
                        "no frame from QTM at %s for %.1f s; reconnecting",
                        src.address,
                        src.stall_timeout,
                    )
                    break
            if not self._stopping:
                src.disconnects += 1
                if disconnected.is_set():
                    log.warning("QTM at %s disconnected after %d frames", src.address, frames)
        except (QRTCommandException, TimeoutError, OSError, ValueError) as exc:
            log.warning("QTM at %s: %s", src.address, exc)
        finally:
            await self._close(conn, disconnected)
        return frames > 0

    async def _close(self, conn: Any, disconnected: asyncio.Event) -> None:
        if not conn.has_transport():
            return
        with contextlib.suppress(QRTCommandException):
            await conn.stream_frames_stop()
        if conn.has_transport():
            conn.disconnect()
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(disconnected.wait(), 1.0)
