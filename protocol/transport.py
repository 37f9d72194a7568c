"""Zenoh transport of stlfleet: session configuration, :class:`ZenohBus` (the Zenoh
implementation of :class:`protocol.bus.Bus`: publish/subscribe/liveliness/queries) and a thread-safe
inbox. With ``protocol.bus`` (which uses Zenoh's key expressions) the only modules that import
zenoh.

Subscriber and liveliness callbacks run on Zenoh's threads; handlers given to
:meth:`ZenohBus.subscribe` / :meth:`ZenohBus.watch_liveliness` must only enqueue (e.g.
:meth:`Inbox.handler`) and return — never solve an NMPC or block there.
"""

from __future__ import annotations

import json
import logging
import re
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import zenoh

from stlfleet.protocol import codec
from stlfleet.protocol.bus import Session
from stlfleet.protocol.inbox import Inbox  # re-exported: the queue handlers feed
from stlfleet.protocol.security import SECURE_PROTOCOLS, SecureProfile

__all__ = [
    "DEFAULT_LEASE_MS",
    "KEEP_ALIVES_PER_LEASE",
    "Declaration",
    "Inbox",
    "TransportOptions",
    "ZenohBus",
    "validate_endpoint",
    "zenoh_config",
]

log = logging.getLogger(__name__)

DEFAULT_LEASE_MS = 2000
"""Link lease (ms): a silent peer (cut link, dead machine) is declared gone after this long.
A killed process closes its socket and is noticed at once regardless."""

KEEP_ALIVES_PER_LEASE = 4
"""Zenoh 1.x ``transport.link.tx.keep_alive`` is a count per lease, not a period: with the
default lease of 2000 ms a keep-alive goes out every 500 ms when the link is otherwise idle."""

_MIN_LEASE_MS = 100
_MAX_LEASE_MS = 3_600_000
_MODES = ("peer", "client", "router")
_PROTOCOLS = ("tcp", "udp", "tls", "quic")
_ENDPOINT_RE = re.compile(
    r"(?P<proto>[a-z0-9-]+)/"
    r"(?P<host>\[[0-9A-Fa-f:.]+(?:%[A-Za-z0-9_.-]+)?\]|[A-Za-z0-9](?:[A-Za-z0-9.-]*[A-Za-z0-9])?)"
    r":(?P<port>[0-9]{1,5})"
    r"(?P<rest>[?#][^\s]*)?"
)


def validate_endpoint(endpoint: str) -> str:
    """Check ``endpoint`` is ``tcp|udp|tls|quic/HOST:PORT`` (optional ``?metadata#config``);
    return it unchanged or raise ValueError saying what is wrong."""
    if not isinstance(endpoint, str):
        raise ValueError(f"endpoint must be a string, got {type(endpoint).__name__}")
    m = _ENDPOINT_RE.fullmatch(endpoint)
    if m is None:
        raise ValueError(
            f"bad endpoint {endpoint!r}: expected PROTO/HOST:PORT with PROTO one of "
            f"{', '.join(_PROTOCOLS)}, e.g. tcp/192.168.1.10:7447 or tcp/[::1]:7447"
        )
    if m["proto"] not in _PROTOCOLS:
        raise ValueError(
            f"bad endpoint {endpoint!r}: protocol {m['proto']!r} not one of {', '.join(_PROTOCOLS)}"
        )
    if not 0 <= int(m["port"]) <= 65535:
        raise ValueError(f"bad endpoint {endpoint!r}: port {m['port']} not in 0..65535")
    return endpoint


def _check_lease(lease_ms: int) -> int:
    if isinstance(lease_ms, bool) or not isinstance(lease_ms, int):
        raise ValueError(f"lease_ms must be an int, got {type(lease_ms).__name__}")
    if not _MIN_LEASE_MS <= lease_ms <= _MAX_LEASE_MS:
        raise ValueError(f"lease_ms must be in {_MIN_LEASE_MS}..{_MAX_LEASE_MS}, got {lease_ms}")
    return lease_ms


def _endpoints(name: str, endpoints: Sequence[str]) -> list[str]:
    if isinstance(endpoints, str):
        raise ValueError(f"{name} must be a sequence of endpoints, not a single string")
    return [validate_endpoint(e) for e in endpoints]


def zenoh_config(
    *,
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    config_file: str | None = None,
    multicast_scouting: bool = True,
    lease_ms: int = DEFAULT_LEASE_MS,
    mode: str = "peer",
    secure: SecureProfile | None = None,
) -> zenoh.Config:
    """A Zenoh config for one stlfleet process.

    Loads ``config_file`` (JSON5) first if given, then applies the arguments on top: ``mode``,
    multicast scouting, link lease and keep-alive always; ``connect`` / ``listen`` endpoints only
    when non-empty (so a file's endpoints survive). With ``secure`` (the secure profile, see
    :mod:`protocol.security`) every endpoint, a config file's too, must be ``tls/``; the process
    listens on ``tls/[::]:0`` when no listen endpoint is configured, and the profile's TLS and
    access-control sections are inserted last. Raises ValueError for a bad endpoint, mode or lease.
    """
    connect_eps = _endpoints("connect", connect)
    listen_eps = _endpoints("listen", listen)
    if secure is not None:
        _check_secure_endpoints(connect_eps + listen_eps)
    _check_lease(lease_ms)
    if mode not in _MODES:
        raise ValueError(f"mode must be one of {', '.join(_MODES)}, got {mode!r}")

    config = zenoh.Config.from_file(config_file) if config_file is not None else zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    if connect_eps:
        config.insert_json5("connect/endpoints", json.dumps(connect_eps))
    if listen_eps:
        config.insert_json5("listen/endpoints", json.dumps(listen_eps))
    config.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast_scouting)))
    config.insert_json5("transport/link/tx/lease", json.dumps(lease_ms))
    config.insert_json5("transport/link/tx/keep_alive", json.dumps(KEEP_ALIVES_PER_LEASE))
    if secure is not None:
        _secure(config, secure, mode)
    return config


def _configured_endpoints(config: zenoh.Config, key: str, mode: str) -> list[str]:
    """The endpoints at ``key`` of ``config`` that a ``mode`` session uses (a plain list, or
    the ``mode`` entry of a per-mode one)."""
    value = json.loads(config.get_json(key) or "[]")
    if isinstance(value, dict):
        value = value.get(mode)
    return list(value or [])


def _secure(config: zenoh.Config, secure: SecureProfile, mode: str) -> None:
    """Apply the secure profile last: Zenoh's default listener (plain TCP) becomes
    ``tls/[::]:0``; any other non-TLS endpoint, a config file's too, is refused; then the TLS
    and access-control settings."""
    listen = _configured_endpoints(config, "listen/endpoints", mode)
    if not listen or listen == _configured_endpoints(zenoh.Config(), "listen/endpoints", mode):
        listen = ["tls/[::]:0"]
        config.insert_json5("listen/endpoints", json.dumps(listen))
    _check_secure_endpoints(_configured_endpoints(config, "connect/endpoints", mode) + listen)
    for path, value in secure.zenoh_settings().items():
        config.insert_json5(path, json.dumps(value))


def _check_secure_endpoints(endpoints: Sequence[str]) -> None:
    for e in endpoints:
        if e.split("/", 1)[0] not in SECURE_PROTOCOLS:
            raise ValueError(
                f"secure profile: endpoint {e!r} is not {' or '.join(SECURE_PROTOCOLS)}; "
                f"use tls/HOST:PORT (a plain link carries no certificate, so no role)"
            )


@dataclass(frozen=True)
class TransportOptions:
    """Transport settings of a process (what its command line asks for), validated on creation.

    - ``connect``: endpoints to dial, e.g. ``("tcp/192.168.1.10:7447",)``;
    - ``listen``: endpoints to accept on (peer default: every interface, random port);
    - ``config_file``: a Zenoh JSON5 config applied first;
    - ``multicast_scouting``: discover peers by UDP multicast (often blocked on Wi-Fi/containers);
    - ``lease_ms``: link lease in milliseconds (silent-peer detection time);
    - ``mode``: ``peer`` (default), ``client`` or ``router``;
    - ``secure``: the secure profile (TLS, mutual authentication, access control) or None.
    """

    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    config_file: str | None = None
    multicast_scouting: bool = True
    lease_ms: int = DEFAULT_LEASE_MS
    mode: str = "peer"
    secure: SecureProfile | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "connect", tuple(_endpoints("connect", self.connect)))
        object.__setattr__(self, "listen", tuple(_endpoints("listen", self.listen)))
        if self.secure is not None:
            _check_secure_endpoints(self.connect + self.listen)
        _check_lease(self.lease_ms)
        if self.mode not in _MODES:
            raise ValueError(f"mode must be one of {', '.join(_MODES)}, got {self.mode!r}")

    def config(self) -> zenoh.Config:
        """The Zenoh config these options describe (see :func:`zenoh_config`)."""
        return zenoh_config(
            connect=self.connect,
            listen=self.listen,
            config_file=self.config_file,
            multicast_scouting=self.multicast_scouting,
            lease_ms=self.lease_ms,
            mode=self.mode,
            secure=self.secure,
        )


class Declaration:
    """Handle of a subscriber, liveliness watcher or liveliness token; ``undeclare()`` ends it
    (idempotent). The bus undeclares whatever is left when it closes."""

    def __init__(self, key_expr: str, entity: Any, on_undeclare: Callable[[Declaration], None]):
        self.key_expr = key_expr
        self._entity = entity
        self._on_undeclare = on_undeclare
        self._lock = threading.Lock()

    @property
    def active(self) -> bool:
        """False once undeclared."""
        return self._entity is not None

    def undeclare(self) -> None:
        """Stop the subscription / withdraw the token. Safe to call twice."""
        with self._lock:
            entity, self._entity = self._entity, None
        if entity is None:
            return
        self._on_undeclare(self)
        try:
            entity.undeclare()
        except zenoh.ZError as exc:  # session already closed: nothing left to undeclare
            log.debug("undeclare %s: %s", self.key_expr, exc)

    def __repr__(self) -> str:
        state = "active" if self.active else "undeclared"
        return f"Declaration({self.key_expr!r}, {state})"


class ZenohBus(Session):
    """One Zenoh session of an stlfleet process: publish messages, subscribe to key expressions,
    declare and watch liveliness tokens (a :class:`protocol.bus.Bus`; ``protocol.bus.MemoryBus``
    is the same without a network). Use as a context manager; closing is idempotent.

    Handlers run on Zenoh threads: they must only enqueue (see :class:`Inbox`) and return.
    An exception in a handler is logged and swallowed so it cannot kill Zenoh's thread.
    """

    MAX_CACHED_PUBLISHERS = 1024
    """Keys beyond this many are published with ``session.put`` instead of a cached publisher."""

    def __init__(self, config: zenoh.Config | TransportOptions | None = None) -> None:
        if config is None:
            config = TransportOptions().config()
        elif isinstance(config, TransportOptions):
            config = config.config()
        self._session = zenoh.open(config)
        self._lock = threading.Lock()
        self._closed = False
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._declarations: set[Declaration] = set()

    # -- lifecycle ------------------------------------------------------------------------------

    def close(self) -> None:
        """Undeclare everything, then close the session. Safe to call more than once."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            publishers = list(self._publishers.values())
            self._publishers.clear()
            declarations = list(self._declarations)
        for decl in declarations:
            decl.undeclare()
        for pub in publishers:
            try:
                pub.undeclare()
            except zenoh.ZError as exc:
                log.debug("undeclare publisher: %s", exc)
        self._session.close()

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError("ZenohBus is closed")

    def zid(self) -> str:
        """This session's Zenoh id (hex)."""
        return str(self._session.zid())

    def peers(self) -> list[str]:
        """Zenoh ids of the peers and routers this session is connected to right now."""
        info = self._session.info
        return [str(z) for z in (*info.peers_zid(), *info.routers_zid())]

    def wait_for_peers(self, n: int = 1, timeout: float = 5.0) -> bool:
        """Poll until at least ``n`` peers/routers are connected or ``timeout`` seconds pass.

        ``zenoh.open`` does not fail when a connect endpoint is unreachable, so a process that
        needs "connected or error" calls this.
        """
        deadline = time.monotonic() + timeout
        while True:
            if len(self.peers()) >= n:
                return True
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.01)

    # -- publish --------------------------------------------------------------------------------

    def publish(self, key: str, msg: Any) -> None:
        """Encode ``msg`` with :func:`protocol.codec.encode` and publish it on ``key``."""
        self.publish_bytes(key, codec.encode(msg))

    def publish_bytes(self, key: str, data: bytes) -> None:
        """Publish raw bytes on ``key`` through a publisher declared once per key."""
        with self._lock:
            self._check_open()
            pub = self._publishers.get(key)
            if pub is None and len(self._publishers) < self.MAX_CACHED_PUBLISHERS:
                pub = self._session.declare_publisher(key)
                self._publishers[key] = pub
        if pub is None:
            self._session.put(key, data)
        else:
            pub.put(data)

    # -- subscribe --------------------------------------------------------------------------------

    def _register(self, key_expr: str, entity: Any) -> Declaration:
        decl = Declaration(key_expr, entity, self._forget)
        with self._lock:
            if self._closed:
                closed = True
            else:
                closed = False
                self._declarations.add(decl)
        if closed:
            decl.undeclare()
            raise RuntimeError("ZenohBus is closed")
        return decl

    def _forget(self, decl: Declaration) -> None:
        with self._lock:
            self._declarations.discard(decl)

    def subscribe(self, key_expr: str, handler: Callable[[str, bytes], None]) -> Declaration:
        """Call ``handler(concrete_key, payload_bytes)`` for every put matching ``key_expr``.

        Runs on a Zenoh thread: the handler must only enqueue. Deletes are ignored.
        """
        self._check_open()

        def on_sample(sample: zenoh.Sample) -> None:
            if sample.kind != zenoh.SampleKind.PUT:
                return
            try:
                handler(str(sample.key_expr), sample.payload.to_bytes())
            except Exception:
                log.exception("subscriber handler for %s failed", key_expr)

        sub = self._session.declare_subscriber(key_expr, on_sample)
        return self._register(key_expr, sub)

    def declare_token(self, key: str) -> Declaration:
        """Declare a liveliness token on ``key``; it lives until undeclared, the bus closes or
        the process dies (a killed process's token vanishes as its socket closes)."""
        self._check_open()
        token = self._session.liveliness().declare_token(key)
        return self._register(key, token)

    def watch_liveliness(
        self,
        key_expr: str,
        on_change: Callable[[str, bool], None],
        history: bool = True,
    ) -> Declaration:
        """Call ``on_change(token_key, alive)`` when a token matching ``key_expr`` appears
        (True) or goes (False). With ``history`` tokens that already exist are reported too.

        Runs on a Zenoh thread: the callback must only enqueue.
        """
        self._check_open()

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                on_change(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)
            except Exception:
                log.exception("liveliness handler for %s failed", key_expr)

        sub = self._session.liveliness().declare_subscriber(key_expr, on_sample, history=history)
        return self._register(key_expr, sub)

    # -- queries --------------------------------------------------------------------------------

    def declare_queryable(self, key: str, answer: Callable[[], bytes | None]) -> Declaration:
        """Answer every query matching the concrete ``key`` with ``answer()``, replying on
        ``key`` (Zenoh wants a concrete reply key, not the query's wildcard). ``answer`` runs
        on a Zenoh thread: it must only read a prepared value."""
        self._check_open()

        def on_query(query: zenoh.Query) -> None:
            try:
                data = answer()
                if data is not None:
                    query.reply(key, data)
            except Exception:
                log.exception("queryable %s failed", key)
            finally:
                query.drop()  # finalize now: the querier need not wait for its timeout

        queryable = self._session.declare_queryable(key, on_query)
        return self._register(key, queryable)

    def query(
        self, selector: str, on_reply: Callable[[str, bytes], None], timeout: float = 1.0
    ) -> None:
        """Ask every queryable matching ``selector`` and return at once; each reply comes to
        ``on_reply(key, payload)`` on a Zenoh thread (only enqueue there). Error replies are
        logged; a selector nobody serves gets no reply. Replies are not consolidated: every
        queryable's reply comes as it arrives, two on one key included (Zenoh's default keeps
        the latest per key and holds them until the query ends)."""
        self._check_open()

        def on_answer(reply: zenoh.Reply) -> None:
            sample = reply.ok
            if sample is None:
                err = reply.err
                log.debug("query %s: error reply %s", selector, err.payload if err else "?")
                return
            try:
                on_reply(str(sample.key_expr), sample.payload.to_bytes())
            except Exception:
                log.exception("reply handler for %s failed", selector)

        self._session.get(
            selector, on_answer, timeout=timeout, consolidation=zenoh.ConsolidationMode.NONE
        )
