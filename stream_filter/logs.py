"""Rate-limited logging for bad input: the first occurrence per (sending host, kind) is logged, then at most
one line per interval carrying the count of what was held back — a flood never floods the log.

The limit is keyed by the **host**, not the full source: a sender picks a new source port per socket at
will, so ``"vmc 1.2.3.4:5555"`` and ``"vmc 1.2.3.4:5556"`` share one key (``"vmc 1.2.3.4"``) while the line
written still shows the port it came from. Sources are the transport and the peer (``"vmc 1.2.3.4:5555"``,
``"ws 127.0.0.1:40000"``, ``"vmc [::1]:9"``, ``"mqtt <topic>"``); :func:`host_key` drops a trailing
``:port``. The table of keys is bounded (``max_keys``): keys whose interval has run out are forgotten oldest
first, and while every key is still fresh, new sources share one overflow key per kind — so a spray of
spoofed addresses costs O(1) per event and at most ``max_keys`` + one line per kind per interval. Each
line is bounded too (``max_chars`` for the source and the detail, control characters escaped): what a
peer sent never reaches the log at its own length.
"""

from __future__ import annotations

import logging
import re
from collections import OrderedDict
from collections.abc import Callable

__all__ = ["RateLimitedLog", "get_logger", "host_key"]

# "HOST:PORT" or "[V6]:PORT" as the last word; a bare IPv6 address with a port ("::1:5555", as
# f"{addr[0]}:{addr[1]}" spells it) loses only the port
_PORT = re.compile(r"^(\[[^\]]*\]|.*?[^:]):\d{1,5}$")
_UNPRINTABLE = re.compile(r"[\x00-\x1f\x7f-\x9f]")


def get_logger(name: str) -> logging.Logger:
    return logging.getLogger(f"stream_filter.{name}")


def host_key(source: str) -> str:
    """The part of a source the rate limit counts by: the source without a trailing port."""
    head, sep, last = source.rpartition(" ")
    m = _PORT.match(last)
    if m is None:
        return source
    host = m.group(1)
    return f"{head}{sep}{host[1:-1] if host.startswith('[') else host}"


def _bounded(text: str, limit: int) -> str:
    text = _UNPRINTABLE.sub(lambda m: f"\\x{ord(m.group()):02x}", text)
    if len(text) > limit:
        return f"{text[:limit]}... ({len(text) - limit} more characters)"
    return text


class RateLimitedLog:
    """``warn(source, kind, detail)`` logs at most once per ``interval`` per (host of the source, kind)."""

    def __init__(self, logger: logging.Logger, clock: Callable[[], float], interval: float = 5.0,
                 max_keys: int = 4096, max_chars: int = 300) -> None:
        self.logger = logger
        self.interval = interval
        self.clock = clock
        self.max_keys = max_keys
        self.max_chars = max_chars
        # ordered by the last line written per key (re-logging moves a key to the end), so the first key is
        # always the stalest: eviction looks at the front of a linked list, never sorts or scans
        self._last: OrderedDict[tuple[str, str], float] = OrderedDict()
        self._suppressed: dict[tuple[str, str], int] = {}
        self._overflow: dict[str, tuple[float, int]] = {}  # kind -> (last line, held back since)

    def warn(self, source: str, kind: str, detail: str) -> bool:
        """Log (or count) one event; returns whether a line was written."""
        key = (host_key(source), kind)
        now = self.clock()
        last = self._last.get(key)
        if last is not None:
            if now - last < self.interval:
                self._suppressed[key] = self._suppressed.get(key, 0) + 1
                return False
            self._last.move_to_end(key)
        elif len(self._last) >= self.max_keys and not self._evict_stale(now):
            return self._overflowing(source, kind, detail, now)
        more = self._suppressed.pop(key, 0)
        self._last[key] = now
        self._write(source, kind, detail, more)
        return True

    def _evict_stale(self, now: float) -> bool:
        """Make room: forget the keys whose interval has run out, oldest first, stopping at the first fresh
        one (each key is forgotten once: amortised O(1)). Whether there is room now."""
        while self._last:
            oldest, stamp = next(iter(self._last.items()))
            if now - stamp < self.interval:
                break
            self._last.popitem(last=False)
            self._suppressed.pop(oldest, None)
        return len(self._last) < self.max_keys

    def _overflowing(self, source: str, kind: str, detail: str, now: float) -> bool:
        last, held = self._overflow.get(kind, (None, 0))
        if last is not None and now - last < self.interval:
            self._overflow[kind] = (last, held + 1)
            return False
        self._overflow[kind] = (now, 0)
        self._write(source, kind, detail, held, f"; {self.max_keys} sources are already being rate-limited")
        return True

    def _write(self, source: str, kind: str, detail: str, more: int, note: str = "") -> None:
        suffix = f" (and {more} more in the last {self.interval:g} s{note})" if more or note else ""
        self.logger.warning("%s: %s: %s%s", _bounded(source, self.max_chars), kind,
                            _bounded(detail, self.max_chars), suffix)
