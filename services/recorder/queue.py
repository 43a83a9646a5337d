"""A bounded hand-off from the Zenoh receive callback to the writer thread.

Bounded by bytes and by items (camera frames are 1000x a command). `put` never blocks: blocking a Zenoh
callback stalls the whole session, so a full queue drops the new message and counts it. The high-water marks
tell how close the recorder came to dropping, which is what an operator wants to see before it happens.
"""

from __future__ import annotations

import threading
from collections import deque
from typing import Any


class BoundedQueue:
    def __init__(self, max_bytes: int, max_items: int) -> None:
        self.max_bytes, self.max_items = int(max_bytes), int(max_items)
        self._items: deque[tuple[Any, int]] = deque()
        self._bytes = 0
        self._cond = threading.Condition(threading.Lock())
        self.dropped = 0
        self.high_water_items = 0
        self.high_water_bytes = 0

    def put(self, item: Any, nbytes: int) -> bool:
        """Queue item (counted as nbytes). False, and counted in `dropped`, when it does not fit."""
        with self._cond:
            if len(self._items) >= self.max_items or self._bytes + nbytes > self.max_bytes:
                self.dropped += 1
                return False
            items = self._items
            items.append((item, nbytes))
            self._bytes += nbytes
            n = len(items)
            if n > self.high_water_items:
                self.high_water_items = n
            if self._bytes > self.high_water_bytes:
                self.high_water_bytes = self._bytes
            if n == 1:  # the reader waits only on an empty queue (under this lock): wake it only then
                self._cond.notify()
            return True

    def get_batch(self, timeout: float, max_items: int = 256) -> list[Any]:
        """Up to max_items items, waiting up to timeout for the first one; [] on timeout."""
        with self._cond:
            if not self._items:
                self._cond.wait(timeout)
            out = []
            while self._items and len(out) < max_items:
                item, nbytes = self._items.popleft()
                self._bytes -= nbytes
                out.append(item)
            return out

    def __len__(self) -> int:
        return len(self._items)

    @property
    def nbytes(self) -> int:
        return self._bytes
