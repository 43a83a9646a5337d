"""Log lines about bad input, at most one per key per interval, with a count of what was held back.

A service that receives 100 bad messages a second on a key must not write 100 log lines a second (the
fault-injection run of issue 12 saw 1578 lines in 5 s from the recorder): the first problem on a key is logged
at once, later ones within `interval_s` are only counted, and the next line says how many there were. Every
one is still counted by the caller (status counters); `flush()` writes the held-back counts, e.g. at exit.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable


class RateLimitedLog:
    """`log(key, text)`: one line per key per interval_s; thread-safe; bounded in the number of keys."""

    def __init__(
        self,
        logger: logging.Logger,
        interval_s: float = 1.0,
        *,
        level: int = logging.WARNING,
        max_keys: int = 1024,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.logger, self.interval_s, self.level = logger, interval_s, level
        self.max_keys = max_keys
        self.lines = 0  # lines written
        self.held_back = 0  # problems counted but not written as a line of their own
        self._clock = clock
        self._lock = threading.Lock()
        self._keys: dict[str, list[float]] = {}  # key -> [time of its last line, held back since]

    def __call__(self, key: str, text: str) -> bool:
        """Log text for key unless a line for key went out less than interval_s ago; True if it was logged."""
        now = self._clock()
        with self._lock:
            st = self._keys.get(key)
            if st is None:
                if len(self._keys) >= self.max_keys:  # a flood of distinct keys: forget the oldest half
                    for old in list(self._keys)[: self.max_keys // 2]:
                        del self._keys[old]
                st = self._keys[key] = [-float("inf"), 0]
            if now - st[0] < self.interval_s:
                st[1] += 1
                self.held_back += 1
                return False
            since, held = st[0], int(st[1])
            st[0], st[1] = now, 0
            self.lines += 1
        if held:
            self.logger.log(self.level, "%s: %s (and %d more in the last %.1f s)", key, text, held,
                            now - since)
        else:
            self.logger.log(self.level, "%s: %s", key, text)
        return True

    def flush(self) -> None:
        """Write one line per key with problems held back since its last line."""
        with self._lock:
            pending = [(k, int(st[1])) for k, st in self._keys.items() if st[1]]
            for k, _ in pending:
                self._keys[k][1] = 0
            self.lines += len(pending)
        for key, held in pending:
            self.logger.log(self.level, "%s: %d more like the last one", key, held)
