"""OptiTrack source of the stlfleet mocap gateway: rigid bodies from Motive over NatNet 3.x/4.x.

A small client of the NatNet protocol as NaturalPoint documents it (the NatNet SDK's packet
layout), in unicast (set Motive's streaming "Transmission Type" to Unicast): one UDP socket
sends ``NAT_CONNECT`` to Motive's command port (1510), gets ``NAT_SERVERINFO`` (server and
NatNet version) and, after ``NAT_REQUEST_MODELDEF``, the data descriptions (``NAT_MODELDEF``)
that name each rigid body id; Motive then streams ``NAT_FRAMEOFDATA`` to that socket. A
``NAT_KEEPALIVE`` goes out every ``keepalive`` seconds. The ``natnet`` package (0.3) is not used
here (the tests read our server's packets with it): a malformed packet ends its receiving
thread, it does not reconnect, and its version comparison ignores trailing components.

Every packet is little-endian: ``uint16 message id, uint16 payload bytes``, then the payload.
A frame (``NAT_FRAMEOFDATA``) starts with ``int32 frame number``, the marker sets (``int32``
count; per set a NUL-terminated name, ``int32`` marker count, 3 ``float32`` per marker), the
legacy unlabeled markers (``int32`` count, 3 ``float32`` each) and the rigid bodies (``int32``
count; per body ``int32 id``, position 3 ``float32`` m, orientation 4 ``float32`` as qx, qy, qz,
qw, ``float32`` mean marker error, ``int16`` parameters whose bit 0 is "tracking valid"). From
NatNet 4.1 on, every count is followed by an ``int32`` byte size of its list. Only what comes up
to the rigid bodies is read. Samples are stamped with mission time on arrival (NatNet 3.x gives
no byte sizes to skip to the frame's timestamp at its end).

Motive streams Y-up by default: set its streaming "Up Axis" to Z so that (x, y) is the floor.
A body not (or no longer) tracked comes as a sample with ``valid=False``; one whose id has no
name yet (descriptions not in) is named by its id, so ``--map 3=agent1`` works too. A lost
server — no frame for ``stall_timeout`` s, or no answer to a connect — is retried with backoff
(``backoff_initial`` doubling up to ``backoff_max``); a Motive restart is survived. A malformed
packet is a ``bad_packet`` drop, never an exception.
"""

from __future__ import annotations

import logging
import math
import socket
import struct
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

from stlfleet.mocap_gateway.sources import (
    MissionClock,
    MocapSample,
    Source,
    SourceDrop,
    SourceItem,
    relay,
)
from stlfleet.protocol.inbox import Inbox

__all__ = [
    "NAT_CONNECT",
    "NAT_FRAMEOFDATA",
    "NAT_KEEPALIVE",
    "NAT_MODELDEF",
    "NAT_REQUEST_MODELDEF",
    "NAT_SERVERINFO",
    "NatNetError",
    "NatNetSource",
    "RigidBody",
    "connect_packet",
    "packet",
    "parse_frame",
    "parse_model_def",
    "parse_server_info",
]

log = logging.getLogger("mocap_gateway.natnet")

NAT_CONNECT = 0
NAT_SERVERINFO = 1
NAT_REQUEST_MODELDEF = 4
NAT_MODELDEF = 5
NAT_FRAMEOFDATA = 7
NAT_MESSAGESTRING = 8
NAT_KEEPALIVE = 10

_MAX_COUNT = 100_000  # entries of one list: beyond this a packet is corrupt
Version = tuple[int, int]


class NatNetError(ValueError):
    """A NatNet packet that cannot be read."""


@dataclass(frozen=True)
class RigidBody:
    """One rigid body of a frame: ``id``, ``position`` (x, y, z) m, ``quaternion`` (w, x, y, z),
    ``valid`` (Motive's tracking-valid flag)."""

    id: int
    position: tuple[float, float, float]
    quaternion: tuple[float, float, float, float]
    valid: bool


class _Reader:
    def __init__(self, data: bytes) -> None:
        self.data, self.off = memoryview(data), 0

    def take(self, fmt: str) -> tuple:
        size = struct.calcsize(fmt)
        if self.off + size > len(self.data):
            raise NatNetError(f"packet ends at byte {len(self.data)}, needs {self.off + size}")
        values = struct.unpack_from(fmt, self.data, self.off)
        self.off += size
        return values

    def i32(self) -> int:
        return int(self.take("<i")[0])

    def count(self) -> int:
        n = self.i32()
        if not 0 <= n <= _MAX_COUNT:
            raise NatNetError(f"bad count {n} at byte {self.off - 4}")
        return n

    def skip(self, size: int) -> None:
        if size < 0 or self.off + size > len(self.data):
            raise NatNetError(f"packet ends at byte {len(self.data)}, skip to {self.off + size}")
        self.off += size

    def string(self) -> str:
        end = bytes(self.data[self.off :]).find(b"\0")
        if end < 0:
            raise NatNetError(f"unterminated string at byte {self.off}")
        text = bytes(self.data[self.off : self.off + end]).decode("utf-8", "replace")
        self.off += end + 1
        return text


def packet(message_id: int, payload: bytes = b"") -> bytes:
    """A NatNet packet: the 4-byte header, then ``payload``."""
    return struct.pack("<HH", message_id, len(payload)) + payload


def split_packet(data: bytes) -> tuple[int, bytes]:
    """(message id, payload) of a received datagram; NatNetError if the header does not fit."""
    if len(data) < 4:
        raise NatNetError(f"datagram of {len(data)} bytes has no header")
    message_id, size = struct.unpack_from("<HH", data)
    if size > len(data) - 4:
        raise NatNetError(f"header says {size} payload bytes, datagram has {len(data) - 4}")
    return message_id, bytes(data[4 : 4 + size])


def connect_packet(natnet: tuple[int, int, int, int] = (4, 1, 0, 0)) -> bytes:
    """``NAT_CONNECT`` as the NatNet SDK's Python client sends it: "Ping", zeros to byte 264, the
    NatNet version asked for, a NUL. The server's answer says which version it streams."""
    return packet(NAT_CONNECT, b"Ping" + bytes(260) + bytes(natnet) + b"\0")


def parse_server_info(payload: bytes) -> tuple[str, tuple[int, ...], Version]:
    """(application name, server version, NatNet (major, minor)) of ``NAT_SERVERINFO``."""
    if len(payload) < 264:
        raise NatNetError(f"server info of {len(payload)} bytes (needs 264)")
    name = payload[:256].split(b"\0", 1)[0].decode("utf-8", "replace")
    server = tuple(payload[256:260])
    natnet = (payload[260], payload[261])
    return name, server, natnet


def _check_version(version: Version) -> None:
    if version < (3, 0):
        raise NatNetError(f"NatNet {version[0]}.{version[1]} is not supported (3.0 and later)")


def parse_frame(payload: bytes, version: Version) -> tuple[int, list[RigidBody]]:
    """(frame number, rigid bodies) of a ``NAT_FRAMEOFDATA`` payload of NatNet ``version``."""
    _check_version(version)
    sized = version >= (4, 1)
    r = _Reader(payload)
    frame = r.i32()
    for _ in range(_list(r, sized)):  # marker sets
        r.string()
        r.skip(12 * r.count())
    r.skip(12 * _list(r, sized))  # legacy unlabeled markers
    bodies = []
    for _ in range(_list(r, sized)):
        (body_id, x, y, z, qx, qy, qz, qw, _err, params) = r.take("<i3f4ffh")
        bodies.append(RigidBody(body_id, (x, y, z), (qw, qx, qy, qz), bool(params & 0x01)))
    return frame, bodies


def _list(r: _Reader, sized: bool) -> int:
    n = r.count()
    if sized:
        r.i32()  # the list's size in bytes
    return n


def parse_model_def(payload: bytes, version: Version) -> dict[int, str]:
    """Rigid body id → name from a ``NAT_MODELDEF`` payload. Marker sets, rigid bodies and
    skeletons are read; other descriptions are skipped by their byte size (NatNet 4.1+) or end
    the reading (before 4.1 they carry none), keeping the names found so far."""
    _check_version(version)
    sized = version >= (4, 1)
    r = _Reader(payload)
    names: dict[int, str] = {}
    for _ in range(r.count()):
        kind = r.i32()
        size = r.i32() if sized else None
        start = r.off
        if kind == 0:  # marker set: name, marker names
            r.string()
            for _ in range(r.count()):
                r.string()
        elif kind == 1:
            body_id, name = _rigid_body_description(r, version, full=not sized)
            names[body_id] = name
        elif kind == 2 and not sized:  # skeleton: name, id, its bones (not fleet bodies)
            r.string()
            r.i32()
            for _ in range(r.count()):
                _rigid_body_description(r, version, full=True)
        elif size is None:
            break
        if size is not None:
            r.off = start
            r.skip(size)
    return names


def _rigid_body_description(r: _Reader, version: Version, full: bool) -> tuple[int, str]:
    """(id, name) of a rigid body description; ``full``: read to its end (no size to skip by)."""
    name = r.string()
    body_id = r.i32()
    if not full:
        return body_id, name
    r.take("<i3f")  # parent id, offset
    n = r.count()
    r.skip(16 * n)  # marker positions (3 float32) and active labels (int32)
    if version >= (4, 0):
        for _ in range(n):
            r.string()
    return body_id, name


class NatNetSource(Source):
    """Rigid bodies streamed by OptiTrack Motive (see the module docstring). ``connections``
    counts sessions that delivered a frame, ``disconnects`` the stalls after one."""

    name = "natnet"

    def __init__(
        self,
        host: str,
        command_port: int = 1510,
        *,
        local_ip: str = "127.0.0.1",
        mission_clock: Callable[[], float] | None = None,
        connect_timeout: float = 1.0,
        stall_timeout: float = 2.0,
        keepalive: float = 1.0,
        backoff_initial: float = 0.25,
        backoff_max: float = 5.0,
        maxsize: int = 10_000,
    ) -> None:
        if not 0 < command_port < 65536:
            raise ValueError(f"command_port must be in 1..65535, got {command_port!r}")
        for what, v in (
            ("connect_timeout", connect_timeout),
            ("stall_timeout", stall_timeout),
            ("keepalive", keepalive),
            ("backoff_initial", backoff_initial),
        ):
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{what} must be > 0 s, got {v!r}")
        self.server = (host, int(command_port))
        self.local_ip = local_ip
        self.clock = mission_clock or MissionClock()
        self.connect_timeout, self.stall_timeout = connect_timeout, stall_timeout
        self.keepalive = keepalive
        self.backoff_initial, self.backoff_max = backoff_initial, backoff_max
        self.maxsize = maxsize
        self.connections = 0
        self.disconnects = 0
        self.version: Version | None = None
        self.names: dict[int, str] = {}

    @property
    def address(self) -> str:
        return f"{self.server[0]}:{self.server[1]}"

    def samples(self, stop: threading.Event) -> Iterator[SourceItem | None]:
        box: Inbox[SourceItem] = Inbox(self.maxsize)
        done = threading.Event()
        thread = threading.Thread(target=self._run, args=(box, done), name="natnet", daemon=True)
        thread.start()
        try:
            yield from relay(box, stop, "<natnet>", lambda item: item)
        finally:
            done.set()
            thread.join(timeout=5.0)

    # -- the receiving thread ---------------------------------------------------------------

    def _run(self, box: Inbox[SourceItem], done: threading.Event) -> None:
        backoff, failures = self.backoff_initial, 0
        while not done.is_set():
            try:
                streamed = self._session(box, done)
            except OSError as exc:
                log.debug("NatNet at %s: %s", self.address, exc)
                streamed = False
            except Exception:  # the source must not die silently: log, retry
                log.exception("NatNet session failed")
                streamed = False
            if done.is_set():
                return
            if streamed:
                backoff, failures = self.backoff_initial, 0
                log.info("reconnecting to NatNet server at %s", self.address)
            else:
                failures += 1
                if failures == 1:
                    log.warning("NatNet server at %s unavailable; retrying", self.address)
                done.wait(backoff)
                backoff = min(backoff * 2.0, self.backoff_max)

    def _session(self, box: Inbox[SourceItem], done: threading.Event) -> bool:
        """One connection; True if frames arrived before it stalled."""
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            sock.bind((self.local_ip, 0))
            sock.settimeout(0.1)
            sock.sendto(connect_packet(), self.server)
            version = self._await_server_info(sock, done)
            if version is None:
                return False
            sock.sendto(packet(NAT_REQUEST_MODELDEF), self.server)
            frames = 0
            last_frame = last_sent = time.monotonic()
            last_ask = last_sent
            while not done.is_set():
                now = time.monotonic()
                if now - last_frame > self.stall_timeout:
                    log.warning(
                        "no frame from NatNet server at %s for %.1f s; reconnecting",
                        self.address,
                        self.stall_timeout,
                    )
                    if frames:
                        self.disconnects += 1
                    return frames > 0
                if now - last_sent >= self.keepalive:
                    sock.sendto(packet(NAT_KEEPALIVE), self.server)
                    last_sent = now
                try:
                    data, _addr = sock.recvfrom(65536)
                except (TimeoutError, ConnectionRefusedError):
                    continue
                got = self._handle(data, version, box)
                if got is not None:
                    if frames == 0:
                        self.connections += 1
                        log.info("streaming rigid bodies from NatNet at %s", self.address)
                    frames += 1
                    last_frame = now
                    if got and now - last_ask > 1.0:  # unnamed bodies: descriptions changed
                        sock.sendto(packet(NAT_REQUEST_MODELDEF), self.server)
                        last_ask = now
        return frames > 0

    def _await_server_info(self, sock: socket.socket, done: threading.Event) -> Version | None:
        deadline = time.monotonic() + self.connect_timeout
        while not done.is_set() and time.monotonic() < deadline:
            try:
                data, _addr = sock.recvfrom(65536)
                message_id, payload = split_packet(data)
                if message_id != NAT_SERVERINFO:
                    continue
                app, server, version = parse_server_info(payload)
                _check_version(version)
            except (TimeoutError, ConnectionRefusedError):
                continue
            except NatNetError as exc:
                log.warning("NatNet server at %s: %s", self.address, exc)
                return None
            if version != self.version:
                log.info(
                    "NatNet server %r %s at %s speaks NatNet %d.%d",
                    app,
                    ".".join(map(str, server)),
                    self.address,
                    *version,
                )
            self.version = version
            return version
        return None

    def _handle(self, data: bytes, version: Version, box: Inbox[SourceItem]) -> bool | None:
        """Take in one datagram. For a frame: whether it had unnamed bodies; None otherwise."""
        try:
            message_id, payload = split_packet(data)
            if message_id == NAT_MODELDEF:
                names = parse_model_def(payload, version)
                if names != self.names:
                    log.info("NatNet rigid bodies: %s", names)
                self.names = names
                return None
            if message_id != NAT_FRAMEOFDATA:
                return None
            frame, bodies = parse_frame(payload, version)
        except NatNetError as exc:
            box.put(SourceDrop("bad_packet", "<natnet>", str(exc)))
            return None
        t = self.clock()
        unnamed = False
        for b in bodies:
            name = self.names.get(b.id)
            unnamed = unnamed or name is None
            box.put(
                MocapSample(
                    body=name if name is not None else str(b.id),
                    t=t,
                    position=b.position,
                    quaternion=b.quaternion,
                    units="m",
                    valid=b.valid,
                    frame=frame,
                    source=self.name,
                )
            )
        return unnamed
