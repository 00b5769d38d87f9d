"""Rate-limited logging for bad input: the first occurrence per (source, kind) is logged, then at most
one summary line per interval with the count — a flood never floods the log."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable

__all__ = ["RateLimitedLog", "get_logger"]


def get_logger(name: str) -> logging.Logger:
    return logging.getLogger(f"stream_filter.{name}")


class RateLimitedLog:
    """``warn(source, kind, detail)`` logs at most once per ``interval`` per (source, kind)."""

    def __init__(self, logger: logging.Logger, interval: float = 5.0,
                 clock: Callable[[], float] = time.monotonic, max_keys: int = 4096) -> None:
        self.logger = logger
        self.interval = interval
        self.clock = clock
        self.max_keys = max_keys
        self._last: dict[tuple[str, str], float] = {}
        self._suppressed: dict[tuple[str, str], int] = {}

    def warn(self, source: str, kind: str, detail: str) -> bool:
        """Log (or count) one event; returns whether a line was written."""
        key = (source, kind)
        now = self.clock()
        last = self._last.get(key)
        if last is not None and now - last < self.interval:
            self._suppressed[key] = self._suppressed.get(key, 0) + 1
            return False
        if len(self._last) >= self.max_keys and key not in self._last:
            # bounded memory under a spray of sources: forget the oldest keys
            for old in sorted(self._last, key=self._last.__getitem__)[: self.max_keys // 4]:
                self._last.pop(old, None)
                self._suppressed.pop(old, None)
        more = self._suppressed.pop(key, 0)
        self._last[key] = now
        suffix = f" (and {more} more in the last {self.interval:g} s)" if more else ""
        self.logger.warning("%s: %s: %s%s", source, kind, detail, suffix)
        return True
