"""A small NatNet server for tests: what OptiTrack Motive does in unicast, on 127.0.0.1.

It answers ``NAT_CONNECT`` with ``NAT_SERVERINFO`` and registers the sender, answers
``NAT_REQUEST_MODELDEF`` with the rigid-body descriptions, and streams ``NAT_FRAMEOFDATA`` at
``rate`` Hz to every registered client. Packets follow the NatNet SDK's layout for NatNet 3.x
and 4.1 (every list with its byte size from 4.1), written out field by field here — marker sets,
unlabeled markers, rigid bodies, skeletons, assets (4.1), labeled markers, force plates,
devices and the frame suffix — independently of the client in ``mocap_gateway.natnet``.
A restart is :meth:`close` and a new server on the same port: clients must connect again.
"""

from __future__ import annotations

import contextlib
import math
import socket
import struct
import threading
import time
from dataclasses import dataclass, field

CONNECT, SERVERINFO, REQUEST_MODELDEF, MODELDEF, FRAMEOFDATA, KEEPALIVE = 0, 1, 4, 5, 7, 10


@dataclass
class NatBody:
    """A rigid body: ``id``, Motive ``name``, position (m) at t = 0, yaw (rad), velocity (m/s)."""

    id: int
    name: str
    x: float
    y: float
    z: float = 0.05
    yaw: float = 0.0
    velocity: tuple[float, float] = (0.0, 0.0)
    tracked: bool = True
    markers: list[tuple[float, float, float]] = field(
        default_factory=lambda: [(0.05, 0.0, 0.0), (-0.05, 0.03, 0.0), (0.0, -0.04, 0.02)]
    )

    def at(self, t: float) -> tuple[float, float, float]:
        return (self.x + self.velocity[0] * t, self.y + self.velocity[1] * t, self.z)


def cstr(text: str) -> bytes:
    return text.encode() + b"\0"


def header(message_id: int, payload: bytes) -> bytes:
    return struct.pack("<HH", message_id, len(payload)) + payload


class FakeNatNetServer:
    """See the module docstring. ``version`` is the NatNet version it speaks, e.g. (4, 1)."""

    def __init__(
        self,
        bodies: list[NatBody],
        *,
        port: int = 0,
        version: tuple[int, int] = (4, 1),
        rate: float = 100.0,
    ) -> None:
        self.bodies, self.version, self.rate = bodies, version, rate
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind(("127.0.0.1", port))
        self.sock.settimeout(0.05)
        self.port = self.sock.getsockname()[1]
        self.clients: set[tuple[str, int]] = set()
        self.requests: list[int] = []
        self.frame = 0
        self.extra: list[bytes] = []  # raw datagrams to send once to every client
        self._stop = threading.Event()
        self._t0 = time.monotonic()
        self._threads = [
            threading.Thread(target=self._serve, daemon=True),
            threading.Thread(target=self._stream, daemon=True),
        ]
        for th in self._threads:
            th.start()

    @property
    def sized(self) -> bool:
        return self.version >= (4, 1)

    def close(self) -> None:
        self._stop.set()
        for th in self._threads:
            th.join(timeout=2)
        self.sock.close()

    # -- requests -----------------------------------------------------------------------------

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                data, addr = self.sock.recvfrom(65536)
            except (TimeoutError, OSError):
                continue
            if len(data) < 4:
                continue
            message_id = struct.unpack_from("<H", data)[0]
            self.requests.append(message_id)
            if message_id == CONNECT:
                self.clients.add(addr)
                self._send(addr, header(SERVERINFO, self.server_info()))
            elif message_id == REQUEST_MODELDEF:
                self._send(addr, header(MODELDEF, self.model_def()))

    def _send(self, addr: tuple[str, int], data: bytes) -> None:
        with contextlib.suppress(OSError):
            self.sock.sendto(data, addr)

    def server_info(self) -> bytes:
        name = b"Motive".ljust(256, b"\0")
        versions = bytes((3, 1, 0, 0)) + bytes((*self.version, 0, 0))
        # NatNet 3+: high-resolution clock frequency, data port, multicast flag and group
        tail = struct.pack("<QH?4B", 10_000_000, 1511, False, 239, 255, 42, 99)
        return name + versions + tail

    def _description(self, kind: int, body: bytes) -> bytes:
        size = struct.pack("<i", len(body)) if self.sized else b""
        return struct.pack("<i", kind) + size + body

    def model_def(self) -> bytes:
        parts = [self._description(0, cstr("all") + struct.pack("<i", 1) + cstr("m1"))]
        for b in self.bodies:
            d = cstr(b.name) + struct.pack("<ii3f", b.id, -1, 0.0, 0.0, 0.0)
            if self.version >= (4, 2):
                d += struct.pack("<4f", 0.0, 0.0, 0.0, 1.0)
            d += struct.pack("<i", len(b.markers))
            d += b"".join(struct.pack("<3f", *m) for m in b.markers)
            d += b"".join(struct.pack("<i", 0) for _ in b.markers)
            if self.version >= (4, 0):
                d += b"".join(cstr(f"{b.name}_{i}") for i in range(len(b.markers)))
            parts.append(self._description(1, d))
        # a camera description (kind 5) after the bodies, as Motive 3 sends
        parts.append(self._description(5, cstr("cam") + struct.pack("<3f4f", 0, 0, 3, 0, 0, 0, 1)))
        return struct.pack("<i", len(parts)) + b"".join(parts)

    # -- frames -------------------------------------------------------------------------------

    def _list(self, items: list[bytes]) -> bytes:
        body = b"".join(items)
        size = struct.pack("<i", len(body)) if self.sized else b""
        return struct.pack("<i", len(items)) + size + body

    def frame_payload(self, t: float) -> bytes:
        bodies = []
        for b in self.bodies:
            x, y, z = b.at(t)
            qz, qw = math.sin(b.yaw / 2), math.cos(b.yaw / 2)
            params = 0x01 if b.tracked else 0x00
            bodies.append(struct.pack("<i3f4ffh", b.id, x, y, z, 0.0, 0.0, qz, qw, 0.0005, params))
        marker_sets = [
            cstr(b.name) + struct.pack("<i", len(b.markers))
            + b"".join(struct.pack("<3f", *m) for m in b.markers)
            for b in self.bodies
        ]  # fmt: skip
        out = struct.pack("<i", self.frame)
        out += self._list(marker_sets)
        out += self._list([struct.pack("<3f", 9.0, 9.0, 9.0)])  # one unlabeled marker
        out += self._list(bodies)
        out += self._list([])  # skeletons
        if self.sized:
            out += self._list([])  # assets
        labeled = [
            struct.pack("<i3ffhf", (b.id << 16) | 1, *b.at(t), 0.01, 0, 0.0) for b in self.bodies
        ]
        out += self._list(labeled)
        out += self._list([struct.pack("<ii", 1, 1) + struct.pack("<if", 1, 0.5)])  # force plate
        out += self._list([])  # devices
        # suffix: timecode, subframe, timestamp (double), 3 high-resolution stamps, params
        out += struct.pack("<IIdQQQ", 0, 0, t, 0, 0, 0)
        if self.sized:
            out += struct.pack("<II", int(t), 0)  # precision timestamp (s, fraction)
        out += struct.pack("<h", 0)
        return out

    def _stream(self) -> None:
        period = 1.0 / self.rate
        while not self._stop.wait(period):
            t = time.monotonic() - self._t0
            self.frame += 1
            data = header(FRAMEOFDATA, self.frame_payload(t))
            extra, self.extra = self.extra, []
            for addr in list(self.clients):
                for raw in extra:
                    self._send(addr, raw)
                self._send(addr, data)
