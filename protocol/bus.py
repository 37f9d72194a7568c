"""The bus every stlfleet shell talks through, and an in-memory implementation of it.

:class:`Bus` is what agents, the simulator and the gateway need of a network: publish a message
(encoded by :mod:`protocol.codec`) or raw bytes on a key, subscribe to a key expression with a
``handler(key, payload_bytes)``, declare a liveliness token and watch tokens come and go, serve
a key to queries and query keys.
:class:`protocol.transport.ZenohBus` implements it over Zenoh; :class:`MemoryBus` implements it
in memory for ``stlfleet simulate`` and tests, with the same key expressions and the same bytes
on the wire, so what runs in one process goes through the codec and the routing checks exactly
as the distributed fleet does, only without a network.

Key expressions follow Zenoh: chunks separated by ``/``, ``*`` is one chunk, ``**`` any number
of chunks (``zenoh.KeyExpr`` decides, so both buses agree on what matches).

:class:`MemoryBus` delivers synchronously: ``publish`` calls every matching subscriber's
handler before it returns, in subscription order, from the publishing thread. Handlers should
only enqueue (e.g. :meth:`protocol.transport.Inbox.handler`), as on Zenoh, so a step driver can
decide when to look. :meth:`Bus.query` never waits for its replies: each reaches
``on_reply(key, payload)`` on a Zenoh thread later (in memory, before ``query`` returns), so
``on_reply`` only enqueues too; a queryable's ``answer()`` runs where the query arrives and only
reads a prepared value. Several :class:`MemoryBus` sessions share one :class:`MemoryNetwork`
(:meth:`MemoryBus.peer`); closing a session withdraws its tokens and subscriptions, the way a
killed process's do.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol, Self, runtime_checkable

import zenoh

from stlfleet.protocol import codec

__all__ = [
    "Bus",
    "LivelinessHandler",
    "MemoryBus",
    "MemoryDeclaration",
    "MemoryNetwork",
    "QueryAnswer",
    "SampleHandler",
    "Subscription",
    "parse_key_expr",
]

log = logging.getLogger(__name__)

SampleHandler = Callable[[str, bytes], None]
"""``handler(concrete_key, payload_bytes)`` of a subscription."""

LivelinessHandler = Callable[[str, bool], None]
"""``on_change(token_key, alive)`` of a liveliness watch."""

QueryAnswer = Callable[[], bytes | None]
"""``answer()`` of a queryable: the reply's payload (None: no reply). It runs on the transport's
threads, so it only reads a value prepared beforehand."""


@runtime_checkable
class Subscription(Protocol):
    """Handle of a subscription, liveliness watch or token (``transport.Declaration`` on Zenoh)."""

    key_expr: str

    @property
    def active(self) -> bool:
        """False once undeclared."""
        ...

    def undeclare(self) -> None:
        """End it; safe to call twice."""
        ...


@runtime_checkable
class Bus(Protocol):
    """What an stlfleet process needs of the network (see the module docstring)."""

    @property
    def closed(self) -> bool:
        """True once :meth:`close` ran."""
        ...

    def publish(self, key: str, msg: Any) -> None:
        """Encode ``msg`` with :func:`protocol.codec.encode` and publish it on ``key``."""
        ...

    def publish_bytes(self, key: str, data: bytes) -> None:
        """Publish raw bytes on ``key``."""
        ...

    def subscribe(self, key_expr: str, handler: SampleHandler) -> Subscription:
        """Call ``handler(key, payload)`` for every publication matching ``key_expr``."""
        ...

    def declare_token(self, key: str) -> Subscription:
        """Declare a liveliness token on ``key`` until undeclared or the bus closes."""
        ...

    def watch_liveliness(
        self, key_expr: str, on_change: LivelinessHandler, history: bool = True
    ) -> Subscription:
        """Call ``on_change(key, alive)`` when a matching token appears or goes; with
        ``history`` tokens that already exist are reported too."""
        ...

    def declare_queryable(self, key: str, answer: QueryAnswer) -> Subscription:
        """Answer every query matching the concrete ``key`` with ``answer()``, replying on
        ``key`` itself, until undeclared or the bus closes."""
        ...

    def query(self, selector: str, on_reply: SampleHandler, timeout: float = 1.0) -> None:
        """Ask every queryable matching ``selector``; return at once. Each reply comes to
        ``on_reply(key, payload)`` (which should only enqueue) within ``timeout`` s; a key
        nobody serves gets no reply."""
        ...

    def close(self) -> None:
        """Undeclare everything this bus declared and release it; idempotent."""
        ...

    def __enter__(self) -> Bus: ...

    def __exit__(self, *_exc: object) -> None: ...


def parse_key_expr(expr: str) -> zenoh.KeyExpr:
    """``expr`` as a Zenoh key expression; ValueError (saying why) if it is not canonical."""
    try:
        return zenoh.KeyExpr(expr)
    except (zenoh.ZError, TypeError) as exc:
        raise ValueError(f"bad key expression {expr!r}: {exc}") from exc


class Session:
    """What every bus session shares: a context manager that closes it, and :attr:`closed`.
    A subclass sets ``_closed`` and implements ``close()`` (safe to call more than once)."""

    _closed: bool

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    @property
    def closed(self) -> bool:
        """True once :meth:`close` ran."""
        return self._closed

    def close(self) -> None:
        raise NotImplementedError


# --------------------------------------------------------------------------------------------
# in memory


@dataclass(eq=False)
class _Entry:
    """One declaration on the network: a subscription, a liveliness watch or a token."""

    kind: str  # "sub", "watch", "token" or "queryable"
    key_expr: str
    kexpr: zenoh.KeyExpr
    session: MemoryBus
    handler: Callable[..., None] | None = None


@dataclass(eq=False)
class MemoryDeclaration:
    """:class:`Subscription` of a :class:`MemoryBus`; ``undeclare()`` is idempotent."""

    key_expr: str
    _entry: _Entry | None = field(repr=False)
    _network: MemoryNetwork = field(repr=False)

    @property
    def active(self) -> bool:
        """False once undeclared."""
        return self._entry is not None

    def undeclare(self) -> None:
        """Stop the subscription / withdraw the token. Safe to call twice."""
        entry, self._entry = self._entry, None
        if entry is not None:
            self._network.remove(entry)


class MemoryNetwork:
    """The shared medium of :class:`MemoryBus` sessions: subscriptions, watches and tokens,
    matched by Zenoh key-expression intersection. Thread-safe; handlers run outside its lock."""

    MAX_CACHED_KEYS = 4096
    """Published keys whose matching subscriptions are remembered (cleared beyond this)."""

    def __init__(self) -> None:
        self._lock = threading.RLock()
        self._entries: list[_Entry] = []
        self._matches: dict[str, tuple[_Entry, ...]] = {}  # published key → subscriptions

    def add(self, entry: _Entry, history: bool = False) -> MemoryDeclaration:
        """Register ``entry``. The first token on a key is announced to the matching watches;
        a watch with ``history`` is told of the tokens that exist, oldest first."""
        with self._lock:
            self._entries.append(entry)
            self._matches.clear()
            if entry.kind == "token" and self._token_count(entry.key_expr) == 1:
                calls = [(w, entry.key_expr) for w in self._matching("watch", entry.kexpr)]
            elif entry.kind == "watch" and history:
                calls = [(entry, key) for key in self._tokens(entry.kexpr)]
            else:
                calls = []
        for watch, key in calls:
            _call(watch, key, True)
        return MemoryDeclaration(entry.key_expr, entry, self)

    def remove(self, entry: _Entry) -> None:
        """Withdraw ``entry``; when the last token on a key goes, the matching watches hear."""
        with self._lock:
            if entry not in self._entries:
                return
            self._entries.remove(entry)
            self._matches.clear()
            gone = entry.kind == "token" and self._token_count(entry.key_expr) == 0
            watches = self._matching("watch", entry.kexpr) if gone else []
        for watch in watches:
            _call(watch, entry.key_expr, False)

    def tokens(self, expr: str) -> list[str]:
        """Keys of the live tokens matching ``expr``, each once, oldest first."""
        with self._lock:
            return self._tokens(parse_key_expr(expr))

    def subscribers(self, key: str) -> tuple[_Entry, ...]:
        """Subscriptions whose expression intersects the published ``key`` (remembered per key
        until the next declaration or undeclaration); ValueError for a bad key."""
        with self._lock:
            found = self._matches.get(key)
            if found is None:
                found = tuple(self._matching("sub", parse_key_expr(key)))
                if len(self._matches) >= self.MAX_CACHED_KEYS:
                    self._matches.clear()
                self._matches[key] = found
            return found

    def queryables(self, selector: str) -> list[_Entry]:
        """Queryables whose key intersects ``selector`` (ValueError for a bad expression)."""
        with self._lock:
            return self._matching("queryable", parse_key_expr(selector))

    def entries_of(self, session: MemoryBus) -> list[_Entry]:
        """Everything ``session`` declared and has not undeclared."""
        with self._lock:
            return [e for e in self._entries if e.session is session]

    def _token_count(self, key: str) -> int:
        return sum(1 for e in self._entries if e.kind == "token" and e.key_expr == key)

    def _tokens(self, kexpr: zenoh.KeyExpr) -> list[str]:
        return list(dict.fromkeys(e.key_expr for e in self._matching("token", kexpr)))

    def _matching(self, kind: str, kexpr: zenoh.KeyExpr) -> list[_Entry]:
        return [e for e in self._entries if e.kind == kind and e.kexpr.intersects(kexpr)]


def _call(entry: _Entry, *args: Any) -> None:
    """Call ``entry``'s handler; an exception is logged and swallowed, as on Zenoh's threads."""
    assert entry.handler is not None
    try:
        entry.handler(*args)
    except Exception:
        log.exception("%s handler for %s failed", entry.kind, entry.key_expr)


class MemoryBus(Session):
    """A :class:`Bus` session in memory (see the module docstring). ``MemoryBus()`` starts a
    network of its own; :meth:`peer` opens another session on the same network."""

    def __init__(self, network: MemoryNetwork | None = None) -> None:
        self.network = network if network is not None else MemoryNetwork()
        self._closed = False

    def peer(self) -> MemoryBus:
        """Another session on this bus's network (another process, as far as it can tell)."""
        return MemoryBus(self.network)

    # -- lifecycle ------------------------------------------------------------------------------

    def close(self) -> None:
        """Withdraw this session's tokens and subscriptions. Safe to call more than once."""
        if self._closed:
            return
        self._closed = True
        for entry in self.network.entries_of(self):
            self.network.remove(entry)

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError("MemoryBus is closed")

    # -- publish --------------------------------------------------------------------------------

    def publish(self, key: str, msg: Any) -> None:
        """Encode ``msg`` with :func:`protocol.codec.encode` and publish it on ``key``."""
        self.publish_bytes(key, codec.encode(msg))

    def publish_bytes(self, key: str, data: bytes) -> None:
        """Hand ``data`` to every subscription matching ``key`` (ValueError for a bad key)."""
        self._check_open()
        data = bytes(data)
        for sub in self.network.subscribers(key):
            _call(sub, key, data)

    # -- subscribe ------------------------------------------------------------------------------

    def _declare(self, kind: str, expr: str, handler: Callable[..., None] | None) -> _Entry:
        self._check_open()
        return _Entry(kind, expr, parse_key_expr(expr), self, handler)

    def subscribe(self, key_expr: str, handler: SampleHandler) -> MemoryDeclaration:
        """Call ``handler(key, payload)`` for every publication matching ``key_expr``, from the
        publishing thread; the handler should only enqueue."""
        return self.network.add(self._declare("sub", key_expr, handler))

    def declare_token(self, key: str) -> MemoryDeclaration:
        """Declare a liveliness token on ``key``; it lives until undeclared or the bus closes."""
        return self.network.add(self._declare("token", key, None))

    def watch_liveliness(
        self, key_expr: str, on_change: LivelinessHandler, history: bool = True
    ) -> MemoryDeclaration:
        """Call ``on_change(key, alive)`` when a token matching ``key_expr`` appears (True) or
        goes (False); with ``history`` the tokens that exist now are reported first."""
        return self.network.add(self._declare("watch", key_expr, on_change), history)

    # -- queries --------------------------------------------------------------------------------

    def declare_queryable(self, key: str, answer: QueryAnswer) -> MemoryDeclaration:
        """Answer the queries matching ``key`` with ``answer()`` (replies on ``key``)."""
        return self.network.add(self._declare("queryable", key, answer))

    def query(self, selector: str, on_reply: SampleHandler, timeout: float = 1.0) -> None:
        """Ask every queryable on the network matching ``selector`` (its own too, as on Zenoh)
        and hand each non-None answer to ``on_reply(key, payload)`` before returning; an
        exception in an ``answer`` is logged and that queryable gives no reply."""
        self._check_open()
        del timeout  # in memory every answer is immediate
        for entry in self.network.queryables(selector):
            assert entry.handler is not None
            try:
                data = entry.handler()
            except Exception:
                log.exception("queryable %s failed", entry.key_expr)
                continue
            if data is not None:
                try:
                    on_reply(entry.key_expr, bytes(data))
                except Exception:
                    log.exception("reply handler for %s failed", selector)
