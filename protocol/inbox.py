"""The one hand-over queue of stlfleet: from the threads that receive (Zenoh callbacks, a mocap
reader) to the process's main loop.

:class:`Inbox` is bounded and thread-safe; when full it drops the oldest item and counts it in
:attr:`Inbox.dropped` — a control loop wants fresh data, not a backlog. It is generic over the
item; :meth:`Inbox.handler` is the adapter with the ``ZenohBus.subscribe`` signature that queues
``(key, payload)`` pairs. Standard library only, so it is importable without zenoh.

A waiter that needs particular samples, as an agent in its exchange needs one M-value from each
neighbour, passes their keys to :meth:`Inbox.wait` and is woken once, when the last of them is
queued, instead of once per sample: on a loaded machine each wake-up of a waiting thread costs
about as much CPU again as receiving the sample (``benchmarks/message_cost.py``).
"""

from __future__ import annotations

import collections
import threading
from collections.abc import Collection
from typing import Any, Generic, TypeVar

__all__ = ["Inbox"]

T = TypeVar("T")


def _sample_key(item: Any) -> str | None:
    """The key of a ``(key, payload bytes)`` sample; None for any other item (e.g. presence)."""
    if (
        type(item) is tuple
        and len(item) == 2
        and isinstance(item[0], str)
        and isinstance(item[1], bytes | bytearray | memoryview)
    ):
        return item[0]
    return None


class Inbox(Generic[T]):
    """Bounded thread-safe FIFO of ``T`` that drops the oldest item when full.

    :meth:`put` (or :meth:`handler` for Zenoh samples) never blocks beyond an internal lock;
    :meth:`drain` takes everything queued, :meth:`wait` / :meth:`take` block for new items.
    """

    def __init__(self, maxsize: int = 10_000) -> None:
        if isinstance(maxsize, bool) or not isinstance(maxsize, int) or maxsize < 1:
            raise ValueError(f"maxsize must be an int >= 1, got {maxsize!r}")
        self._items: collections.deque[T] = collections.deque(maxlen=maxsize)
        self._cond = threading.Condition()
        self._dropped = 0
        # the keys a keyed wait still needs (None: no keyed wait, every put wakes)
        self._awaiting: set[str] | None = None

    @property
    def maxsize(self) -> int:
        """Capacity in items."""
        maxlen = self._items.maxlen
        assert maxlen is not None
        return maxlen

    @property
    def dropped(self) -> int:
        """Items discarded so far because the inbox was full."""
        with self._cond:
            return self._dropped

    def __len__(self) -> int:
        with self._cond:
            return len(self._items)

    def put(self, item: T) -> None:
        """Queue one item (the oldest goes if full); wakes a waiting :meth:`wait` / :meth:`take`
        (a keyed wait only when this item completes its keys, or is not a sample)."""
        with self._cond:
            if len(self._items) == self._items.maxlen:
                self._dropped += 1
            self._items.append(item)
            awaiting = self._awaiting
            if awaiting is not None:
                key = _sample_key(item)
                if key is None:
                    awaiting.clear()
                else:
                    awaiting.discard(key)
                if awaiting:
                    return
            self._cond.notify_all()

    def handler(self: Inbox[tuple[str, bytes]], key: str, payload: bytes) -> None:
        """Queue one Zenoh sample as ``(key, payload)``: pass this to ``ZenohBus.subscribe``."""
        self.put((key, payload))

    def drain(self) -> list[T]:
        """Take every queued item, oldest first (an empty list when there is none)."""
        with self._cond:
            items = list(self._items)
            self._items.clear()
            return items

    def wait(self, timeout: float | None = None, *, keys: Collection[str] | None = None) -> bool:
        """Block until an item is queued or ``timeout`` seconds pass; True if items are queued.

        With ``keys`` (not empty), block instead until a sample of each of those keys is queued
        (counting those queued already), or any item that is not a ``(key, bytes)`` sample (a
        presence change), or ``timeout`` passes; True unless it timed out. Samples of other keys
        are queued without waking the waiter. One waiter at a time may wait by keys."""
        with self._cond:
            if not keys:
                return self._cond.wait_for(lambda: len(self._items) > 0, timeout)
            awaiting = set(keys)
            for item in self._items:
                key = _sample_key(item)
                if key is None:
                    return True
                awaiting.discard(key)
            if not awaiting:
                return True
            self._awaiting = awaiting
            try:
                return self._cond.wait_for(lambda: not awaiting, timeout)
            finally:
                self._awaiting = None

    def take(self, timeout: float | None = None) -> list[T]:
        """:meth:`wait` up to ``timeout`` seconds, then :meth:`drain`."""
        self.wait(timeout)
        return self.drain()
