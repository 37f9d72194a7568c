"""The one hand-over queue of stlfleet: from the threads that receive (Zenoh callbacks, a mocap
reader) to the process's main loop.

:class:`Inbox` is bounded and thread-safe; when full it drops the oldest item and counts it in
:attr:`Inbox.dropped` — a control loop wants fresh data, not a backlog. It is generic over the
item; :meth:`Inbox.handler` is the adapter with the ``ZenohBus.subscribe`` signature that queues
``(key, payload)`` pairs. Standard library only, so it is importable without zenoh.
"""

from __future__ import annotations

import collections
import threading
from typing import Generic, TypeVar

__all__ = ["Inbox"]

T = TypeVar("T")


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
        """Queue one item (the oldest goes if full); wakes a waiting :meth:`wait` / :meth:`take`."""
        with self._cond:
            if len(self._items) == self._items.maxlen:
                self._dropped += 1
            self._items.append(item)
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

    def wait(self, timeout: float | None = None) -> bool:
        """Block until an item is queued or ``timeout`` seconds pass; True if items are queued."""
        with self._cond:
            return self._cond.wait_for(lambda: len(self._items) > 0, timeout)

    def take(self, timeout: float | None = None) -> list[T]:
        """:meth:`wait` up to ``timeout`` seconds, then :meth:`drain`."""
        self.wait(timeout)
        return self.drain()
