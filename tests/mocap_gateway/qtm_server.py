"""A fake Qualisys QTM real-time server for the stlfleet mocap gateway tests.

It speaks enough of the QTM RT protocol (little-endian, as qtm-rt 3.x expects) for the real
qtm-rt client: every packet is ``<size incl. 8-byte header, type>`` (int32 LE each) followed by
the payload; type 0 error, 1 command, 2 XML (strings NUL-terminated), 3 data. On connect it sends
the welcome command "QTM RT Interface connected"; it answers ``Version``, ``QTMVersion``,
``ByteOrder``, ``GetParameters 6d`` (XML with the body names) and ``StreamFrames …``
(6D data packets at the asked frequency) and stops on ``StreamFrames Stop``.

A data packet is ``<q timestamp µs, I frame number, I component count>`` then per component
``<I size incl. this 8-byte header, I type>`` (6D = 5), ``<i body count, h drop rate, h out of
sync rate>`` and per body 3 floats position (mm) and 9 floats rotation (column-major); an
untracked body is 12 NaNs.

Test modes: a body with ``tracked=False`` (NaN), and ``disconnect_after=N``: after N frames the
server drops every client and stops listening for ``downtime`` seconds, then listens on the same
port again with its clock and frame counter reset (a QTM restart). Bound to 127.0.0.1 only.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import struct
import threading
from dataclasses import dataclass
from typing import Any

HEADER = struct.Struct("<II")
DATA_HEADER = struct.Struct("<qII")
COMPONENT_HEADER = struct.Struct("<II")
SIX_D_INFO = struct.Struct("<ihh")
SIX_D_BODY = struct.Struct("<3f9f")

PACKET_ERROR, PACKET_COMMAND, PACKET_XML, PACKET_DATA = 0, 1, 2, 3
COMPONENT_6D = 5
WELCOME = "QTM RT Interface connected"


def rotation_z(yaw: float) -> tuple[float, ...]:
    """Rz(yaw) as QTM sends it: 9 floats, column-major (R00, R10, R20, R01, …)."""
    c, s = math.cos(yaw), math.sin(yaw)
    rows = ((c, -s, 0.0), (s, c, 0.0), (0.0, 0.0, 1.0))
    return tuple(rows[r][col] for col in range(3) for r in range(3))


@dataclass
class FakeBody:
    """A 6DOF body of the fake QTM: position in mm (moving at ``velocity`` mm/s along x, y),
    heading ``yaw`` rad; ``tracked=False`` sends NaN like an occluded body."""

    name: str
    x: float
    y: float
    z: float = 0.0
    yaw: float = 0.0
    velocity: tuple[float, float] = (0.0, 0.0)
    tracked: bool = True

    def values(self, seconds: float) -> tuple[float, ...]:
        if not self.tracked:
            return (math.nan,) * 12
        x = self.x + self.velocity[0] * seconds
        y = self.y + self.velocity[1] * seconds
        return (x, y, self.z, *rotation_z(self.yaw))


def packet(kind: int, payload: bytes) -> bytes:
    return HEADER.pack(HEADER.size + len(payload), kind) + payload


def string_packet(kind: int, text: str) -> bytes:
    return packet(kind, text.encode() + b"\0")


def parameters_xml(bodies: list[FakeBody]) -> str:
    parts = [
        '<?xml version="1.0" encoding="utf-8"?>',
        "<QTM_Parameters_Ver_1.25>",
        "<The_6D>",
        f"<Bodies>{len(bodies)}</Bodies>",
    ]
    for b in bodies:
        parts += [
            "<Body>",
            f"<Name>{b.name}</Name>",
            '<Color R="255" G="0" B="0"/>',
            "<MaxResidual>10</MaxResidual>",
            "<MinMarkersInBody>3</MinMarkersInBody>",
            "<Points>",
            f'<Point X="0" Y="0" Z="0" Virtual="0" PhysicalId="0" Name="{b.name} - 1"/>',
            "</Points>",
            "</Body>",
        ]
    parts += ["</The_6D>", "</QTM_Parameters_Ver_1.25>"]
    return "\n".join(parts)


def data_packet(timestamp_us: int, frame: int, bodies: list[FakeBody], seconds: float) -> bytes:
    body_bytes = b"".join(SIX_D_BODY.pack(*b.values(seconds)) for b in bodies)
    component = SIX_D_INFO.pack(len(bodies), 0, 0) + body_bytes
    component = COMPONENT_HEADER.pack(COMPONENT_HEADER.size + len(component), COMPONENT_6D) + (
        component
    )
    return packet(PACKET_DATA, DATA_HEADER.pack(timestamp_us, frame, 1) + component)


class FakeQTMServer:
    """The fake QTM on 127.0.0.1 (``port=0``: a free port), served from its own thread and
    event loop. Use as a context manager. Counters: ``connections`` (clients accepted),
    ``streams`` (StreamFrames started), ``frames_sent``, ``restarts``; ``commands`` lists the
    commands received."""

    def __init__(
        self,
        bodies: list[FakeBody],
        *,
        rate: float = 100.0,
        port: int = 0,
        disconnect_after: int | None = None,
        downtime: float = 0.5,
    ) -> None:
        self.bodies = bodies
        self.rate = rate
        self.port = port
        self.disconnect_after = disconnect_after
        self.downtime = downtime
        self.connections = 0
        self.streams = 0
        self.frames_sent = 0
        self.restarts = 0
        self.commands: list[str] = []
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, name="fake-qtm", daemon=True)
        self._server: asyncio.AbstractServer | None = None
        self._writers: set[asyncio.StreamWriter] = set()
        self._tasks: set[asyncio.Task[Any]] = set()
        self._epoch = 0.0
        self._frame = 0

    # -- lifecycle (called from the test's thread) ------------------------------------------

    def __enter__(self) -> FakeQTMServer:
        self.start()
        return self

    def __exit__(self, *_exc: object) -> None:
        self.stop()

    def _call(self, coro: Any, timeout: float = 5.0) -> Any:
        return asyncio.run_coroutine_threadsafe(coro, self._loop).result(timeout)

    def start(self) -> None:
        self._thread.start()
        self._call(self._listen())

    def stop(self) -> None:
        if self._thread.is_alive():
            self._call(self._shutdown())
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(timeout=5.0)
        self._loop.close()

    # -- server side (on the fake's loop) ------------------------------------------------------

    async def _listen(self) -> None:
        self._server = await asyncio.start_server(
            self._client, "127.0.0.1", self.port, reuse_address=True
        )
        self.port = self._server.sockets[0].getsockname()[1]
        self._epoch = self._loop.time()
        self._frame = 0

    async def _drop_clients(self) -> None:
        writers, self._writers = list(self._writers), set()
        for w in writers:
            w.close()
        for w in writers:
            with contextlib.suppress(OSError, ConnectionError):
                await w.wait_closed()

    async def _shutdown(self) -> None:
        if self._server is not None:
            self._server.close()
        await self._drop_clients()
        current = asyncio.current_task()
        tasks = [t for t in self._tasks if t is not current]
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        if self._server is not None:
            await self._server.wait_closed()
            self._server = None

    async def _restart(self) -> None:
        """Drop every client, stop listening for ``downtime`` s, come back on the same port."""
        self.restarts += 1
        server, self._server = self._server, None
        if server is not None:
            server.close()
        await self._drop_clients()
        if server is not None:
            await server.wait_closed()
        await asyncio.sleep(self.downtime)
        await self._listen()

    def _spawn(self, coro: Any) -> asyncio.Task[Any]:
        task = self._loop.create_task(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)
        return task

    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        current = asyncio.current_task()
        if current is not None:
            self._tasks.add(current)
            current.add_done_callback(self._tasks.discard)
        self.connections += 1
        self._writers.add(writer)
        stream: asyncio.Task[Any] | None = None
        try:
            writer.write(string_packet(PACKET_COMMAND, WELCOME))
            while True:
                size, kind = HEADER.unpack(await reader.readexactly(HEADER.size))
                payload = await reader.readexactly(size - HEADER.size)
                if kind != PACKET_COMMAND:
                    writer.write(string_packet(PACKET_ERROR, "Only commands are supported"))
                    continue
                text = payload.rstrip(b"\0").decode(errors="replace").strip()
                self.commands.append(text)
                words = text.lower().split()
                if stream is not None and words[:2] == ["streamframes", "stop"]:
                    stream.cancel()
                    stream = None
                    continue
                reply, start_stream = self._answer(words)
                if reply is not None:
                    writer.write(reply)
                if start_stream is not None:
                    if stream is not None:
                        stream.cancel()
                    stream = self._spawn(self._stream(writer, start_stream))
        except (asyncio.IncompleteReadError, ConnectionError, OSError):
            pass
        finally:
            if stream is not None:
                stream.cancel()
            self._writers.discard(writer)
            writer.close()
            with contextlib.suppress(OSError, ConnectionError):
                await writer.wait_closed()

    def _answer(self, words: list[str]) -> tuple[bytes | None, float | None]:
        """The reply to one command, and the frame rate if it starts a stream."""
        if not words:
            return string_packet(PACKET_ERROR, "Parse error"), None
        cmd, args = words[0], words[1:]
        if cmd == "version" and args and args[0].startswith("1."):
            return string_packet(PACKET_COMMAND, f"Version set to {args[0]}"), None
        if cmd == "qtmversion":
            return string_packet(PACKET_COMMAND, "QTM Version is 2024.2 (fake)"), None
        if cmd == "byteorder":
            return string_packet(PACKET_COMMAND, "Byte order is little endian"), None
        if cmd == "getparameters":
            if "6d" in args or "all" in args:
                return string_packet(PACKET_XML, parameters_xml(self.bodies)), None
            return string_packet(PACKET_ERROR, "Parameters not supported by the fake"), None
        if cmd == "streamframes":
            if "6d" not in args[1:]:
                return string_packet(PACKET_ERROR, "The fake streams 6D only"), None
            rate = self.rate
            if args and args[0].startswith("frequency:"):
                try:
                    rate = min(float(args[0].split(":", 1)[1]), self.rate)
                except ValueError:
                    return string_packet(PACKET_ERROR, "Bad frequency"), None
            self.streams += 1
            return None, rate  # QTM answers StreamFrames with data, not a command reply
        return string_packet(PACKET_ERROR, "Parse error"), None

    async def _stream(self, writer: asyncio.StreamWriter, rate: float) -> None:
        period = 1.0 / rate
        next_at = self._loop.time()
        try:
            while not writer.is_closing():
                now = self._loop.time()
                seconds = now - self._epoch
                self._frame += 1
                writer.write(data_packet(int(seconds * 1e6), self._frame, self.bodies, seconds))
                await writer.drain()
                self.frames_sent += 1
                if self.disconnect_after is not None and self.frames_sent >= self.disconnect_after:
                    self.disconnect_after = None
                    self._spawn(self._restart())
                    return
                next_at += period
                await asyncio.sleep(max(0.0, next_at - self._loop.time()))
        except (ConnectionError, OSError):
            pass
